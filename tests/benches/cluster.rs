//! Cluster throughput, everything in one process over loopback TCP with a
//! `MemoryStore` (issue 5 item 9).
//!
//! 1. Dispatch ceiling: the real coordinator and K fake workers that answer
//!    every batch at once (cost = sum of the parameters, no metrics), so only
//!    leasing, the wire, applying results and the commits are timed.
//! 2. Overhead on a real plant, 1000 control iterations per evaluation, on a
//!    compact surrogate of the default crystal (collected and trained here in
//!    about a second) and on the simulated crystal itself:
//!    (a) evaluated in-process through the worker's batch path
//!    (`twintune_worker::evaluate_batch`) on batches composed as the
//!    coordinator composes them, (b) through the coordinator and one real
//!    worker (`twintune_worker::run`, threads 1), (c) two real workers,
//!    (d) one and two `twintune worker --threads 1` processes of the release
//!    binary (`cargo build --release -p twintune` first, or `TWINTUNE_BIN`).
//!
//! `cargo bench -p twintune-tests --bench cluster` prints markdown tables.
//! Env: `BENCH_QUICK=1` (smaller campaigns, ~30 s in all),
//! `BENCH_PARTS=dispatch,surrogate,crystal`, `BENCH_DISPATCH_CHAINS`,
//! `BENCH_DISPATCH_EVALS` (per chain), `BENCH_PROPOSALS` (random-walk
//! proposals per step), `BENCH_CREDITS` (fake worker credits),
//! `BENCH_REAL_CHAINS`, `BENCH_REAL_EVALS`, `BENCH_TRAIN_EPOCHS`,
//! `BENCH_REPEAT` (interleaved rounds of the real-plant paths, medians),
//! `BENCH_NODELAY=off|on|both` (TCP_NODELAY on the coordinator's
//! connections; `off` is how `twintune coordinator` runs today).
//!
//! 3. `BENCH_PARTS=dashboard`: the dispatch ceiling (2 fake workers, batch
//!    256) with and without the web dashboard open, interleaved
//!    `BENCH_REPEAT` rounds (default 5): `BENCH_VIEWERS` (default 3) event
//!    streams read all the while (the index, the rigs page and the running
//!    campaign's page), so every change the coordinator makes is drawn.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use twintune_campaign::{CampaignSpec, PlantSpec};
use twintune_control::{Dataset, ReferenceSpec, Sample};
use twintune_crystal::{Crystal, CrystalParams};
use twintune_optim::{Evaluation, RandomWalkConfig};
use twintune_proto::pb::campaign_service_client::CampaignServiceClient;
use twintune_proto::pb::model_service_client::ModelServiceClient;
use twintune_proto::pb::worker_service_client::WorkerServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_store::{MemoryStore, Store};
use twintune_surrogate::{ModelSet, Preset, TrainConfig};
use twintune_tests::{Proc, twintune_bin_of};
use twintune_worker::{PlantSource, WorkerConfig, evaluate_batch};

/// Long enough that no lease expires during a run: a requeued batch would
/// be work done twice and the figures would lie.
const LEASE: Duration = Duration::from_secs(60);

/// Batch of the real-plant runs. At most 64 candidates the surrogate steps a
/// batch on one thread (its rayon split starts above 64), so "threads 1" holds
/// for (a), (b) and each worker of (c).
const REAL_BATCH: usize = 64;

/// Wall and process CPU time (all threads: coordinator, workers, client)
/// since it was started; CPU from /proc/self/stat, in 10 ms ticks.
struct Stopwatch {
    wall: Instant,
    cpu: f64,
}

#[derive(Clone, Copy)]
struct Elapsed {
    wall: f64,
    cpu: f64,
}

impl Stopwatch {
    fn start() -> Stopwatch {
        Stopwatch {
            wall: Instant::now(),
            cpu: process_cpu_seconds(),
        }
    }

    fn elapsed(&self) -> Elapsed {
        Elapsed {
            wall: self.wall.elapsed().as_secs_f64(),
            cpu: process_cpu_seconds() - self.cpu,
        }
    }
}

/// utime + stime of this process; NaN where /proc is not there.
fn process_cpu_seconds() -> f64 {
    cpu_seconds_of("self")
}

/// utime + stime of process `pid` ("self" for this one), from /proc.
fn cpu_seconds_of(pid: &str) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return f64::NAN;
    };
    // The fields after the parenthesised command name; utime and stime are
    // the 14th and 15th of the line, in USER_HZ (100 on Linux) ticks.
    let Some(rest) = stat.rfind(')').map(|i| &stat[i + 1..]) else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (tick(11) + tick(12)) / 100.0
}

/// Crystal samples the bench's surrogate is trained on.
const TRAIN_SAMPLES: usize = 4000;

/// Random pulses in (-399, 399) V, 3000 ms apart, as a rig collects them
/// (the surrogate crate's crystal_accuracy example does the same).
fn collect(params: &CrystalParams, seed: u64, n: usize) -> Dataset {
    let mut c = Crystal::new(params, seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xda7a);
    let samples = (0..n as u64)
        .map(|i| {
            let v = rng.random_range(-399.0..399.0);
            c.fire(v).expect("pulse within the crystal's limits");
            c.wait_ms(3000);
            Sample {
                voltage_v: v,
                position_um: c.measure(),
                t_ms: 3000 * (i + 1),
            }
        })
        .collect();
    Dataset { samples }
}

fn env_usize(name: &str, default: usize) -> usize {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a whole number")),
        Err(_) => default,
    }
}

/// `BENCH_NODELAY`: `off` (the coordinator as `twintune coordinator` binds
/// it), `on` (Nagle off on its connections), `both` (default).
fn nodelay_variants() -> Vec<bool> {
    match std::env::var("BENCH_NODELAY").as_deref() {
        Ok("off") => vec![false],
        Ok("on") => vec![true],
        Ok("both") | Err(_) => vec![false, true],
        Ok(other) => panic!("BENCH_NODELAY={other:?}: expected off, on or both"),
    }
}

fn on_off(b: bool) -> &'static str {
    if b { "on" } else { "off" }
}

fn quick() -> bool {
    std::env::var("BENCH_QUICK").is_ok_and(|v| v != "0" && !v.is_empty())
}

fn spec(
    name: &str,
    plant: PlantSpec,
    chains: u32,
    evals: u64,
    proposals: u32,
    iterations: usize,
) -> CampaignSpec {
    CampaignSpec {
        name: name.into(),
        reference: ReferenceSpec::default(),
        iterations,
        chains,
        populations: 0,
        random_walk: RandomWalkConfig {
            budget: evals,
            // Budget only, so every run does exactly chains x evals.
            patience: None,
            proposals_per_step: proposals,
            ..RandomWalkConfig::default()
        },
        ga: Default::default(),
        plant,
        seed: 7,
        ..CampaignSpec::example()
    }
}

/// A coordinator on a loopback port over a fresh MemoryStore.
struct Cluster {
    url: String,
    /// The dashboard's port, when it serves one.
    dashboard: Option<u16>,
    store: MemoryStore,
    stop: CancellationToken,
    server: tokio::task::JoinHandle<()>,
}

impl Cluster {
    /// `nodelay`: TCP_NODELAY on the listening socket, which Linux copies to
    /// every accepted connection. `serve` takes the listener as it is (tonic
    /// sets no socket options on a caller's incoming stream), so this is how
    /// the bench measures the coordinator with Nagle's algorithm off.
    async fn start(batch_size: usize, nodelay: bool) -> Cluster {
        Self::start_with(batch_size, nodelay, false).await
    }

    async fn start_with(batch_size: usize, nodelay: bool, dashboard: bool) -> Cluster {
        let socket = tokio::net::TcpSocket::new_v4().expect("a tcp socket");
        socket.set_nodelay(nodelay).expect("setting TCP_NODELAY");
        socket
            .bind("127.0.0.1:0".parse().unwrap())
            .expect("binding a loopback port");
        let listener = socket.listen(1024).expect("listening on the loopback port");
        let url = format!("http://{}", listener.local_addr().unwrap());
        let store = MemoryStore::new();
        let stop = CancellationToken::new();
        let mut opts = twintune_coordinator::ServeOptions::new(batch_size, LEASE);
        let mut dash = None;
        if dashboard {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("binding the dashboard port");
            dash = Some(l.local_addr().unwrap().port());
            opts.companions
                .push(twintune_coordinator::dashboard::companion(
                    l,
                    None,
                    Default::default(),
                ));
        }
        let server = tokio::spawn({
            let serve = twintune_coordinator::serve(
                listener,
                store.clone(),
                opts,
                stop.clone().cancelled_owned(),
            );
            async move { serve.await.expect("coordinator serves and drains") }
        });
        Cluster {
            url,
            dashboard: dash,
            store,
            stop,
            server,
        }
    }

    /// A new connection (the listener is bound, so this needs no retry).
    async fn channel(&self) -> tonic::transport::Channel {
        tonic::transport::Endpoint::from_shared(self.url.clone())
            .expect("loopback url")
            .connect()
            .await
            .unwrap_or_else(|e| panic!("connecting to the coordinator at {}: {e}", self.url))
    }

    /// Waits until `n` workers have registered (their Hello was handled).
    async fn wait_workers(&self, n: usize) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.store.workers().await.expect("memory store").len() < n {
            assert!(
                Instant::now() < deadline,
                "timed out waiting for {n} workers to register"
            );
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }

    async fn stop(self) {
        self.stop.cancel();
        self.server.await.expect("coordinator task");
    }
}

/// Submits `spec`, follows its Watch stream to a terminal state and returns
/// the final status and the time from submit to that state.
async fn run_campaign(
    channel: tonic::transport::Channel,
    spec: &CampaignSpec,
) -> (pb::CampaignStatus, Elapsed) {
    let mut client = CampaignServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let wire = pb::CampaignSpec::try_from(spec).expect("spec goes on the wire");
    let start = Stopwatch::start();
    let id = client
        .submit(pb::SubmitCampaignRequest { spec: Some(wire) })
        .await
        .expect("campaign accepted")
        .into_inner()
        .campaign_id;
    let mut watch = client
        .watch(pb::WatchCampaignRequest {
            campaign_id: id.clone(),
        })
        .await
        .expect("watch")
        .into_inner();
    while let Some(s) = watch.message().await.expect("watch stream") {
        let state = pb::CampaignState::try_from(s.state).expect("known state");
        if state.is_terminal() {
            let took = start.elapsed();
            assert_eq!(
                state,
                pb::CampaignState::Done,
                "campaign {id} ended {state:?}: {}",
                s.message
            );
            assert_eq!(
                s.evaluations, s.budget,
                "campaign {id}: every evaluation applied"
            );
            return (s, took);
        }
    }
    panic!("watch of campaign {id} ended before the campaign did");
}

/// The worker side of `WorkerService.Session`, answering every batch at
/// once: Hello, Ready{credits}, then per Batch a BatchResult and Ready{1}.
async fn fake_worker(
    channel: tonic::transport::Channel,
    id: String,
    credits: u32,
    welcomed: oneshot::Sender<()>,
    batches: Arc<AtomicU64>,
) {
    use pb::worker_message::Msg;
    let (tx, rx) = mpsc::channel::<pb::WorkerMessage>(64);
    let send = |msg| pb::WorkerMessage { msg: Some(msg) };
    tx.send(send(Msg::Hello(pb::WorkerHello {
        worker_id: id.clone(),
        hostname: "bench".into(),
        threads: credits,
    })))
    .await
    .unwrap();
    tx.send(send(Msg::Ready(pb::WorkerReady { credits })))
        .await
        .unwrap();
    let mut client = WorkerServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut inbound = client
        .session(ReceiverStream::new(rx))
        .await
        .unwrap_or_else(|s| panic!("{id}: session refused: {s}"))
        .into_inner();
    let mut welcomed = Some(welcomed);
    // Ends when the coordinator stops and closes the stream.
    while let Ok(Some(msg)) = inbound.message().await {
        match msg.msg {
            Some(pb::coordinator_message::Msg::Welcome(_)) => {
                if let Some(w) = welcomed.take() {
                    let _ = w.send(());
                }
            }
            Some(pb::coordinator_message::Msg::Batch(b)) => {
                let results = b
                    .tasks
                    .iter()
                    .map(|t| pb::CandidateResult {
                        task: t.task,
                        cost: t.params.iter().sum(),
                        metrics: None,
                        error: String::new(),
                        pruned: false,
                        members: 1,
                    })
                    .collect();
                let result = pb::BatchResult {
                    batch_id: b.batch_id,
                    results,
                };
                if tx.send(send(Msg::Result(result))).await.is_err()
                    || tx
                        .send(send(Msg::Ready(pb::WorkerReady { credits: 1 })))
                        .await
                        .is_err()
                {
                    return;
                }
                batches.fetch_add(1, Ordering::Relaxed);
            }
            Some(pb::coordinator_message::Msg::Train(j)) => {
                panic!("{id}: unexpected training job {}", j.job_id)
            }
            None => {}
        }
    }
}

struct DispatchRow {
    nodelay: bool,
    workers: usize,
    batch: usize,
    evaluations: u64,
    batches: u64,
    took: Elapsed,
}

async fn dispatch_run(
    spec: &CampaignSpec,
    credits: u32,
    nodelay: bool,
    workers: usize,
    batch: usize,
) -> DispatchRow {
    dispatch_run_with(spec, credits, nodelay, workers, batch, 0)
        .await
        .0
}

/// Reads one page's event stream until `stop`; the bytes it got.
async fn viewer(port: u16, path: String, stop: CancellationToken) -> u64 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut sock = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .expect("connecting to the dashboard");
    let req = format!(
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n"
    );
    sock.write_all(req.as_bytes()).await.unwrap();
    let mut buf = vec![0u8; 64 * 1024];
    let mut got = 0;
    loop {
        tokio::select! {
            _ = stop.cancelled() => return got,
            r = sock.read(&mut buf) => match r {
                Ok(0) | Err(_) => return got,
                Ok(n) => got += n as u64,
            },
        }
    }
}

/// [`dispatch_run`] with `viewers` dashboard event streams open all the
/// while (0: no dashboard); also the bytes they read.
async fn dispatch_run_with(
    spec: &CampaignSpec,
    credits: u32,
    nodelay: bool,
    workers: usize,
    batch: usize,
    viewers: usize,
) -> (DispatchRow, u64) {
    let cluster = Cluster::start_with(batch, nodelay, viewers > 0).await;
    let watching = CancellationToken::new();
    let mut streams = Vec::new();
    if let Some(port) = cluster.dashboard {
        for k in 0..viewers {
            let stop = watching.clone();
            let store = cluster.store.clone();
            streams.push(tokio::spawn(async move {
                let path = match k % 3 {
                    0 => "/events?page=index".to_string(),
                    1 => "/events?page=rigs".to_string(),
                    _ => loop {
                        // the campaign's page, once it is submitted
                        if let Some(c) = store.campaigns().await.unwrap().first() {
                            break format!("/events?page=campaign&id={}", c.id);
                        }
                        tokio::time::sleep(Duration::from_millis(5)).await;
                    },
                };
                viewer(port, path, stop).await
            }));
        }
    }
    let batches = Arc::new(AtomicU64::new(0));
    let mut fakes = Vec::new();
    for k in 0..workers {
        let (tx, rx) = oneshot::channel();
        fakes.push(tokio::spawn(fake_worker(
            cluster.channel().await,
            format!("fake-{k}"),
            credits,
            tx,
            batches.clone(),
        )));
        rx.await.expect("fake worker welcomed");
    }
    let (status, took) = run_campaign(cluster.channel().await, spec).await;
    watching.cancel();
    let mut read = 0;
    for s in streams {
        read += s.await.expect("viewer task");
    }
    cluster.stop().await;
    for f in fakes {
        f.await.expect("fake worker task");
    }
    let row = DispatchRow {
        nodelay,
        workers,
        batch,
        evaluations: status.evaluations,
        batches: batches.load(Ordering::Relaxed),
        took,
    };
    (row, read)
}

/// The dispatch ceiling with the dashboard open against without, paired.
async fn dashboard_part() {
    let DispatchSetup {
        spec: s,
        chains,
        evals,
        credits,
        ..
    } = dispatch_setup();
    let rounds = env_usize("BENCH_REPEAT", 5);
    let viewers = env_usize("BENCH_VIEWERS", 3).max(1);
    println!(
        "\n## dispatch with the dashboard open: 2 fake workers, batch 256, {chains} chains x {evals} evaluations, {rounds} interleaved rounds, {viewers} event streams\n"
    );
    println!(
        "| round | evaluations/s without | evaluations/s with | with / without | cpu s without | cpu s with | event bytes read |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let (mut off, mut on) = (Vec::new(), Vec::new());
    for round in 1..=rounds {
        let (a, _) = dispatch_run_with(&s, credits, false, 2, 256, 0).await;
        let (b, bytes) = dispatch_run_with(&s, credits, false, 2, 256, viewers).await;
        let (ra, rb) = (
            a.evaluations as f64 / a.took.wall,
            b.evaluations as f64 / b.took.wall,
        );
        println!(
            "| {round} | {ra:.0} | {rb:.0} | {:.3} | {:.2} | {:.2} | {bytes} |",
            rb / ra,
            a.took.cpu,
            b.took.cpu
        );
        off.push(ra);
        on.push(rb);
    }
    let (mo, mn) = (median(off), median(on));
    println!(
        "\nmedian evaluations/s: without {mo:.0}, with {mn:.0} (ratio {:.3})",
        mn / mo
    );
}

/// The dispatch ceiling's campaign, sized by the environment.
struct DispatchSetup {
    spec: CampaignSpec,
    chains: u32,
    evals: u64,
    proposals: u32,
    credits: u32,
}

fn dispatch_setup() -> DispatchSetup {
    let q = quick();
    let chains = env_usize("BENCH_DISPATCH_CHAINS", if q { 128 } else { 256 }) as u32;
    let evals = env_usize("BENCH_DISPATCH_EVALS", if q { 100 } else { 400 }) as u64;
    let proposals = env_usize("BENCH_PROPOSALS", 4) as u32;
    let spec = spec(
        "dispatch",
        PlantSpec::Crystal {
            toml: read_crystal(),
        },
        chains,
        evals,
        proposals,
        // Nothing is simulated; the context still carries it.
        10,
    );
    DispatchSetup {
        spec,
        chains,
        evals,
        proposals,
        credits: env_usize("BENCH_CREDITS", 4) as u32,
    }
}

async fn dispatch_part() {
    let DispatchSetup {
        spec: s,
        chains,
        evals,
        proposals,
        credits,
    } = dispatch_setup();
    println!(
        "\n## dispatch ceiling: coordinator + K fake workers (answer at once), MemoryStore\n\
         campaign: {chains} chains x {evals} evaluations, {proposals} proposals per step \
         ({} candidates in flight at most), {credits} credits per worker\n",
        chains * proposals
    );
    println!(
        "| coordinator TCP_NODELAY | workers | batch | evaluations | wall s | cpu s | batches/s | evaluations/s | mean batch |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for nodelay in nodelay_variants() {
        for workers in [1, 2, 4] {
            for batch in [64, 256, 1024] {
                let r = dispatch_run(&s, credits, nodelay, workers, batch).await;
                println!(
                    "| {} | {} | {} | {} | {:.2} | {:.2} | {:.0} | {:.0} | {:.1} |",
                    on_off(r.nodelay),
                    r.workers,
                    r.batch,
                    r.evaluations,
                    r.took.wall,
                    r.took.cpu,
                    r.batches as f64 / r.took.wall,
                    r.evaluations as f64 / r.took.wall,
                    r.evaluations as f64 / r.batches.max(1) as f64
                );
            }
        }
    }
}

/// The plant of a real-plant run, as the worker would hold it.
#[derive(Clone)]
enum RealPlant {
    Surrogate(Arc<ModelSet>),
    Crystal {
        toml: String,
        params: Arc<CrystalParams>,
    },
}

impl RealPlant {
    fn spec(&self) -> PlantSpec {
        match self {
            RealPlant::Surrogate(m) => PlantSpec::Model {
                id: m.id().to_string(),
            },
            RealPlant::Crystal { toml, .. } => PlantSpec::Crystal { toml: toml.clone() },
        }
    }

    fn source(&self) -> PlantSource {
        match self {
            RealPlant::Surrogate(m) => PlantSource::Model(m.clone()),
            RealPlant::Crystal { params, .. } => PlantSource::Crystal((**params).clone()),
        }
    }
}

/// (a): the campaign's optimisers driven here, each batch made as the
/// coordinator makes it for a single one-credit worker (the first `batch`
/// pending candidates, chains in order) and evaluated by the worker's batch
/// path; returns evaluations told, the time taken and the fraction of
/// iterations that fired a pulse.
fn in_process(spec: &CampaignSpec, plant: &RealPlant, batch: usize) -> (u64, Elapsed, f64) {
    let mut opts = spec.optimizers().expect("valid spec");
    // the context as the coordinator sends it (scenarios and constraints too)
    let context =
        pb::EvalContext::try_from(&twintune_campaign::EvalContext::of("in-process", spec))
            .expect("wire context");
    let start = Stopwatch::start();
    let mut told = 0u64;
    let (mut events, mut iterations) = (0u64, 0u64);
    for n in 0.. {
        let mut tasks = Vec::new();
        'fill: for (oi, o) in opts.iter_mut().enumerate() {
            if o.is_done() {
                continue;
            }
            for c in o.ask() {
                if tasks.len() >= batch {
                    break 'fill;
                }
                tasks.push((oi, c));
            }
        }
        if tasks.is_empty() {
            break;
        }
        let b = pb::Batch {
            batch_id: format!("local-{n}"),
            deadline_unix_ms: 0,
            contexts: vec![context.clone()],
            tasks: tasks
                .iter()
                .enumerate()
                .map(|(i, (_, c))| pb::EvalTask {
                    context: 0,
                    task: i as u64,
                    params: c.params.clone(),
                    prune: None,
                })
                .collect(),
            trace_context: Default::default(),
            lease_epoch: 0,
        };
        let results = evaluate_batch(&b, &[Ok(plant.source())]);
        let mut per: BTreeMap<usize, Vec<Evaluation>> = BTreeMap::new();
        for r in results {
            assert!(
                r.error.is_empty(),
                "in-process evaluation failed: {}",
                r.error
            );
            if let Some(m) = &r.metrics {
                events += m.events;
                iterations += m.iterations;
            }
            let (oi, c) = &tasks[r.task as usize];
            per.entry(*oi)
                .or_default()
                .push(Evaluation::new(c.id, r.cost));
        }
        for (oi, evals) in per {
            told += opts[oi].tell(&evals).applied as u64;
        }
    }
    (
        told,
        start.elapsed(),
        events as f64 / iterations.max(1) as f64,
    )
}

/// The plant of a batch context, found as the worker finds it: a crystal
/// parsed from the context's TOML, a model from the cache (here: the one
/// model of the run).
fn source_for(ctx: &pb::EvalContext, plant: &RealPlant) -> Result<PlantSource, String> {
    use pb::plant_spec::Plant;
    match (ctx.plant.as_ref().and_then(|p| p.plant.as_ref()), plant) {
        (Some(Plant::CrystalToml(t)), _) => CrystalParams::from_toml_str(t, "campaign crystal")
            .map(PlantSource::Crystal)
            .map_err(|e| e.to_string()),
        (Some(Plant::ModelId(id)), RealPlant::Surrogate(m)) if id == m.id() => {
            Ok(PlantSource::Model(m.clone()))
        }
        (other, _) => Err(format!("prefetching worker: no plant for {other:?}")),
    }
}

/// What `twintune_worker` would do with one batch prefetched: it holds 2
/// credits but evaluates one batch at a time (`evaluate_batch` on a blocking
/// thread, as the worker does), so the next batch is already here when one
/// finishes and the round trip to the coordinator leaves the critical path.
/// Not the real worker; the figure a change to it would buy.
async fn prefetching_worker(
    channel: tonic::transport::Channel,
    plant: RealPlant,
    welcomed: oneshot::Sender<()>,
) {
    use pb::worker_message::Msg;
    let (tx, rx) = mpsc::channel::<pb::WorkerMessage>(64);
    let send = |msg| pb::WorkerMessage { msg: Some(msg) };
    tx.send(send(Msg::Hello(pb::WorkerHello {
        worker_id: "prefetching".into(),
        hostname: "bench".into(),
        threads: 1,
    })))
    .await
    .unwrap();
    tx.send(send(Msg::Ready(pb::WorkerReady { credits: 2 })))
        .await
        .unwrap();
    let mut inbound = WorkerServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .session(ReceiverStream::new(rx))
        .await
        .unwrap_or_else(|s| panic!("prefetching worker: session refused: {s}"))
        .into_inner();
    // At most the two credited batches wait here; one is evaluated at a time.
    let (queue, mut queued) = mpsc::channel::<pb::Batch>(2);
    let evaluator = tokio::spawn(async move {
        while let Some(b) = queued.recv().await {
            let plant = plant.clone();
            let batch_id = b.batch_id.clone();
            let results = tokio::task::spawn_blocking(move || {
                let sources: Vec<_> = b.contexts.iter().map(|c| source_for(c, &plant)).collect();
                evaluate_batch(&b, &sources)
            })
            .await
            .expect("evaluation");
            let result = pb::BatchResult { batch_id, results };
            if tx.send(send(Msg::Result(result))).await.is_err()
                || tx
                    .send(send(Msg::Ready(pb::WorkerReady { credits: 1 })))
                    .await
                    .is_err()
            {
                return;
            }
        }
    });
    let mut welcomed = Some(welcomed);
    while let Ok(Some(msg)) = inbound.message().await {
        match msg.msg {
            Some(pb::coordinator_message::Msg::Welcome(_)) => {
                if let Some(w) = welcomed.take() {
                    let _ = w.send(());
                }
            }
            Some(pb::coordinator_message::Msg::Batch(b)) => {
                // Closed only when the evaluator could not answer: the
                // session is over.
                let Ok(()) = queue.send(b).await else { break };
            }
            Some(pb::coordinator_message::Msg::Train(j)) => {
                panic!("prefetching worker: unexpected training job {}", j.job_id)
            }
            None => {}
        }
    }
    drop(queue);
    evaluator.await.expect("evaluator task");
}

#[derive(Clone, Copy, PartialEq)]
enum Workers {
    /// `twintune_worker::run`, threads 1 each.
    Real(usize),
    /// `twintune worker --threads 1` processes of the release binary, as a
    /// cluster runs them: the worker has its own runtime and threads.
    Process(usize),
    /// One [`prefetching_worker`].
    Prefetching,
}

/// (b), (c), (b'): the campaign through a coordinator and `workers`.
async fn through_cluster(
    spec: &CampaignSpec,
    plant: &RealPlant,
    workers: Workers,
    nodelay: bool,
) -> (u64, Elapsed) {
    let cluster = Cluster::start(REAL_BATCH, nodelay).await;
    if let RealPlant::Surrogate(model) = plant {
        ModelServiceClient::new(cluster.channel().await)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
            .upload(pb::UploadArtifactRequest {
                kind: pb::ArtifactKind::Model as i32,
                id: model.id().to_string(),
                name: "bench-compact".into(),
                data: model.as_bytes().to_vec(),
                labels: Default::default(),
            })
            .await
            .expect("model upload");
    }
    let n = match workers {
        Workers::Real(n) => n,
        Workers::Process(_) | Workers::Prefetching => 0,
    };
    let mut procs = Vec::new();
    if let Workers::Process(k) = workers {
        let bin = twintune_bin_of("release", "cargo build --release -p twintune");
        for i in 0..k {
            let id = format!("bench-proc-{i}");
            procs.push(Proc::spawn(
                &id,
                std::process::Command::new(&bin)
                    .args(["worker", "--coordinator", &cluster.url, "--id", &id])
                    .args(["--threads", "1"])
                    .env("RUST_LOG", "warn"),
            ));
        }
        cluster.wait_workers(k).await;
    }
    let stop = CancellationToken::new();
    let mut tasks = Vec::new();
    for k in 0..n {
        let mut cfg = WorkerConfig::new(cluster.url.clone());
        cfg.threads = 1;
        cfg.worker_id = format!("bench-{k}");
        tasks.push(tokio::spawn(twintune_worker::run(
            cfg,
            stop.clone().cancelled_owned(),
        )));
    }
    cluster.wait_workers(n).await;
    let prefetching = if workers == Workers::Prefetching {
        let (tx, rx) = oneshot::channel();
        let t = tokio::spawn(prefetching_worker(
            cluster.channel().await,
            plant.clone(),
            tx,
        ));
        rx.await.expect("prefetching worker welcomed");
        Some(t)
    } else {
        None
    };
    let (status, mut took) = run_campaign(cluster.channel().await, spec).await;
    // The worker processes' CPU counts too (they were idle before submit).
    for p in &procs {
        took.cpu += cpu_seconds_of(&p.pid().to_string());
    }
    for mut p in procs {
        let code = p.terminate(Duration::from_secs(30));
        assert_eq!(code, Some(0), "{} exits cleanly on SIGTERM", p.name);
    }
    stop.cancel();
    for t in tasks {
        t.await.expect("worker task").expect("worker stops cleanly");
    }
    cluster.stop().await;
    if let Some(t) = prefetching {
        t.await.expect("prefetching worker task");
    }
    (status.evaluations, took)
}

/// A compact surrogate of the default crystal, trained here.
fn surrogate() -> RealPlant {
    let epochs = env_usize("BENCH_TRAIN_EPOCHS", if quick() { 3 } else { 10 });
    let started = Instant::now();
    let data = collect(&CrystalParams::default_crystal(), 1, TRAIN_SAMPLES);
    let cfg = TrainConfig {
        preset: Preset::Compact,
        epochs,
        ..TrainConfig::default()
    };
    let model = twintune_surrogate::train(&data, &cfg, |_| {}).expect("training the surrogate");
    eprintln!(
        "collected {TRAIN_SAMPLES} samples of the default crystal and trained a compact \
         surrogate ({epochs} epochs) in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    RealPlant::Surrogate(Arc::new(ModelSet::single(model)))
}

/// The simulated crystal of `examples/crystal.toml`.
fn crystal() -> RealPlant {
    let toml = read_crystal();
    let params = CrystalParams::from_toml_str(&toml, "examples/crystal.toml")
        .expect("examples/crystal.toml parses");
    RealPlant::Crystal {
        toml,
        params: Arc::new(params),
    }
}

fn read_crystal() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/crystal.toml"
    ))
    .expect("reading examples/crystal.toml")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn path_name(workers: Workers, nodelay: bool) -> String {
    let nd = on_off(nodelay);
    match workers {
        Workers::Real(1) => format!("(b) coordinator (TCP_NODELAY {nd}) + 1 worker (threads 1)"),
        Workers::Real(k) => format!("(c) coordinator (TCP_NODELAY {nd}) + {k} workers (threads 1)"),
        Workers::Process(k) => format!(
            "(d) coordinator (TCP_NODELAY {nd}) + {k} `twintune worker --threads 1` process{}",
            if k == 1 { "" } else { "es" }
        ),
        Workers::Prefetching => format!(
            "(b') coordinator (TCP_NODELAY {nd}) + 1 prefetching bench worker (2 credits, 1 batch at a time)"
        ),
    }
}

/// `BENCH_REPEAT` rounds (default 1), each running (a) and then every
/// cluster path once, so that a slow spell of this shared machine hits
/// every path alike; each path's ratio is taken against the (a) of its own
/// round, and the table shows the median and the range over rounds.
async fn real_part(name: &str, plant: RealPlant, evals_default: u64) {
    let chains = env_usize("BENCH_REAL_CHAINS", 128) as u32;
    let evals = env_usize("BENCH_REAL_EVALS", evals_default as usize) as u64;
    let repeats = env_usize("BENCH_REPEAT", 1).max(1);
    let s = spec("real", plant.spec(), chains, evals, 1, 1000);
    let variants: Vec<(Workers, bool)> = nodelay_variants()
        .into_iter()
        .flat_map(|nd| {
            [
                Workers::Real(1),
                Workers::Real(2),
                Workers::Prefetching,
                Workers::Process(1),
                Workers::Process(2),
            ]
            .map(|w| (w, nd))
        })
        .collect();
    // rows[0] is (a); per row, per round: (evaluations, elapsed, ratio to that round's (a))
    let mut rows: Vec<(String, Vec<(u64, Elapsed, f64)>)> = vec![(
        "(a) in-process, evaluate_batch, 1 thread".to_string(),
        vec![],
    )];
    rows.extend(variants.iter().map(|&(w, nd)| (path_name(w, nd), vec![])));
    let mut fired = 0.0;
    let mut a_batch_ms = Vec::new();
    for _ in 0..repeats {
        let (a_n, a, f) = tokio::task::spawn_blocking({
            let s = s.clone();
            let plant = plant.clone();
            move || in_process(&s, &plant, REAL_BATCH)
        })
        .await
        .expect("in-process run");
        fired = f;
        let a_rate = a_n as f64 / a.wall;
        a_batch_ms.push(a.wall / a_n.div_ceil(REAL_BATCH as u64) as f64 * 1e3);
        rows[0].1.push((a_n, a, 1.0));
        for (i, &(workers, nodelay)) in variants.iter().enumerate() {
            let (n, took) = through_cluster(&s, &plant, workers, nodelay).await;
            rows[i + 1].1.push((n, took, n as f64 / took.wall / a_rate));
        }
    }
    println!(
        "\n## overhead on a real plant: {name}, 1000 iterations per evaluation \
         ({:.0} % fired in (a)), batch {REAL_BATCH}\n\
         campaign: {chains} chains x {evals} evaluations, 1 proposal per step; \
         (a) takes {:.2} ms per batch (median); {repeats} round(s), medians, ratio range over rounds in brackets\n",
        fired * 100.0,
        median(a_batch_ms),
    );
    println!(
        "| path | evaluations | wall s | cpu s | evaluations/s | vs (a) | wall, cpu ms per batch over (a) |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let a_wall = median(rows[0].1.iter().map(|r| r.1.wall).collect());
    let a_cpu = median(rows[0].1.iter().map(|r| r.1.cpu).collect());
    let batches = rows[0].1[0].0.div_ceil(REAL_BATCH as u64) as f64;
    for (path, runs) in &rows {
        let wall = median(runs.iter().map(|r| r.1.wall).collect());
        let cpu = median(runs.iter().map(|r| r.1.cpu).collect());
        let rate = median(runs.iter().map(|r| r.0 as f64 / r.1.wall).collect());
        let ratios: Vec<f64> = runs.iter().map(|r| r.2 * 100.0).collect();
        let lo = ratios.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = ratios.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let ratio = median(ratios);
        // Per batch only where batches run one at a time, as in (a).
        let over = if path.starts_with("(c)") || path.contains("2 `twintune worker") {
            "-".to_string()
        } else {
            format!(
                "{:.2}, {:.2}",
                (wall - a_wall) / batches * 1e3,
                (cpu - a_cpu) / batches * 1e3
            )
        };
        let range = if runs.len() > 1 {
            format!(" [{lo:.1}-{hi:.1}]")
        } else {
            String::new()
        };
        println!(
            "| {path} | {} | {wall:.2} | {cpu:.2} | {rate:.0} | {ratio:.1} %{range} | {over} |",
            runs[0].0,
        );
    }
}

#[tokio::main]
async fn main() {
    let parts =
        std::env::var("BENCH_PARTS").unwrap_or_else(|_| "dispatch,surrogate,crystal".into());
    let q = quick();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("# cluster throughput ({cores} cores, one process, loopback TCP, MemoryStore)");
    for part in parts.split(',').map(str::trim) {
        match part {
            "dispatch" => dispatch_part().await,
            "dashboard" => dashboard_part().await,
            "surrogate" => {
                let plant = surrogate();
                real_part(
                    "compact surrogate of the default crystal",
                    plant,
                    if q { 40 } else { 1600 },
                )
                .await
            }
            "crystal" => {
                real_part(
                    "simulated crystal (examples/crystal.toml)",
                    crystal(),
                    if q { 8 } else { 400 },
                )
                .await
            }
            other => panic!(
                "BENCH_PARTS: unknown part {other:?}, expected dispatch, dashboard, surrogate or crystal"
            ),
        }
    }
}

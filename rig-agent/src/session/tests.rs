//! Unit tests of `session.rs`, beside it so the module reads as the code.

use super::*;
use crate::jobs::tests::{Sim, limits, paper, trial_pb};
use pb::rig_message::Msg;
use rand::{Rng, SeedableRng};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use tokio::sync::oneshot;
use twintune_proto::fake_rig::{self, Peer, WAIT};

/// A TCP forwarder whose connections the test can cut, like a network
/// failure between agent and coordinator.
struct Proxy {
    addr: SocketAddr,
    conns: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
}

impl Proxy {
    async fn start(upstream: SocketAddr) -> Proxy {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let conns: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>> = Arc::default();
        let list = conns.clone();
        tokio::spawn(async move {
            while let Ok((mut a, _)) = listener.accept().await {
                let h = tokio::spawn(async move {
                    if let Ok(mut b) = tokio::net::TcpStream::connect(upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut a, &mut b).await;
                    }
                });
                list.lock().unwrap().push(h);
            }
        });
        Proxy { addr, conns }
    }

    /// Drops every open connection; new ones are still forwarded.
    fn cut(&self) {
        for h in self.conns.lock().unwrap().drain(..) {
            h.abort();
        }
    }
}

struct Coordinator {
    url: String,
    sessions: mpsc::UnboundedReceiver<Peer>,
    proxy: Proxy,
    _stop: oneshot::Sender<()>,
}

impl Coordinator {
    async fn start() -> Coordinator {
        let (stop, rx) = oneshot::channel::<()>();
        let (upstream, sessions) = fake_rig::start(async {
            let _ = rx.await;
        })
        .await;
        let proxy = Proxy::start(upstream).await;
        Coordinator {
            url: format!("http://{}", proxy.addr),
            sessions,
            proxy,
            _stop: stop,
        }
    }

    async fn session(&mut self) -> Peer {
        tokio::time::timeout(WAIT, self.sessions.recv())
            .await
            .expect("the agent connects")
            .unwrap()
    }
}

fn agent(
    url: &str,
    sim: &Sim,
    vmax: f64,
    cooling: Duration,
) -> (
    tokio::task::JoinHandle<anyhow::Result<()>>,
    oneshot::Sender<()>,
) {
    let mut config = AgentConfig::new(url, "rig-a", sim.url());
    config.limits = limits(vmax);
    config.cooling = cooling;
    let (stop, rx) = oneshot::channel::<()>();
    let task = tokio::spawn(run(config, async {
        let _ = rx.await;
    }));
    (task, stop)
}

fn collect(samples: u64, vmax_volts: f64, seed: u64) -> pb::rig_job::Job {
    pb::rig_job::Job::Collect(pb::CollectJob {
        samples,
        vmax_volts,
        seed,
        design: String::new(),
    })
}

async fn stop(task: tokio::task::JoinHandle<anyhow::Result<()>>, stop: oneshot::Sender<()>) {
    stop.send(()).unwrap();
    tokio::time::timeout(WAIT, task)
        .await
        .expect("the agent stops")
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agent_registers_then_streams_a_collection_and_a_trial_in_chunks() {
    let sim = Sim::start().await;
    let mut coord = Coordinator::start().await;
    let (task, stopper) = agent(&coord.url, &sim, 400.0, Duration::ZERO);
    let mut peer = coord.session().await;
    let hello = peer.welcome(50).await;
    assert_eq!(hello.rig_id, "rig-a");
    assert!(hello.device_id.starts_with("sim-default-"), "{hello:?}");
    assert_eq!(hello.firmware, twintune_rig_sim::FIRMWARE);
    assert_eq!(
        hello.crystal, hello.device_id,
        "a wire device's default label"
    );
    assert_eq!(
        hello.limits,
        Some(pb::RigLimits {
            vmax_volts: 400.0,
            min_interval_ms: 0,
            max_pulses_per_trial: 5_000
        })
    );
    assert_eq!(hello.iteration_ms, 0);
    let t = peer.telemetry_where(|_| true).await;
    assert!(!t.estopped);
    assert_eq!(t.job_id, "");

    peer.job("c1", collect(120, 300.0, 5)).await;
    let (chunks, rows, result) = peer.until_result("c1").await;
    assert_eq!(result.error, "");
    assert!(rows.is_empty());
    assert!(
        chunks
            .iter()
            .all(|c| !c.is_empty() && c.len() <= COLLECT_CHUNK),
        "{:?}",
        chunks.iter().map(Vec::len).collect::<Vec<_>>()
    );
    assert_eq!(chunks[0].len(), 1, "the first sample goes out alone");
    let volts: Vec<f64> = chunks.concat().iter().map(|s| s.voltage_v).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let expected: Vec<f64> = (0..120).map(|_| rng.random_range(-300.0..300.0)).collect();
    assert_eq!(volts, expected, "exactly the samples, in order");

    peer.job("t1", trial_pb(paper(), 90, 350.0)).await;
    let (chunks, rows, result) = peer.until_result("t1").await;
    assert_eq!(result.error, "");
    assert!(chunks.is_empty());
    assert!(rows.iter().all(|c| !c.is_empty() && c.len() <= TRIAL_CHUNK));
    assert_eq!(rows[0].len(), 1, "the first row goes out alone");
    let rows = rows.concat();
    assert_eq!(rows.len(), 90);
    let m = result.metrics.unwrap();
    assert_eq!(m.iterations, 90);
    assert_eq!(m.events as usize, rows.iter().filter(|r| r.event).count());
    assert!(result.cost > 0.0);
    assert_eq!(sim.pulses().len(), 120 + m.events as usize);
    let t = peer
        .telemetry_where(|t| t.pulses_fired == 120 + m.events)
        .await;
    assert_eq!(t.job_id, "");
    stop(task, stopper).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_and_busy_jobs_send_nothing_and_shutdown_aborts_the_running_trial_without_a_result()
{
    let sim = Sim::start().await;
    let mut coord = Coordinator::start().await;
    let (task, stopper) = agent(&coord.url, &sim, 300.0, Duration::from_millis(2));
    let mut peer = coord.session().await;
    peer.welcome(1000).await;

    peer.job("t-vmax", trial_pb(paper(), 50, 1000.0)).await;
    let (_, _, r) = peer.until_result("t-vmax").await;
    assert_eq!(r.error, "trial asks for vmax 1000 V, rig limit is 300 V");
    let mut nan = paper();
    nan[0] = f64::NAN;
    peer.job("t-nan", trial_pb(nan, 50, 300.0)).await;
    let (_, _, r) = peer.until_result("t-nan").await;
    assert_eq!(r.error, "trial params: parameter kp_c is not finite (NaN)");
    assert!(sim.pulses().is_empty(), "no pulse reached the device");

    peer.job("t-long", trial_pb(paper(), 4_000, 300.0)).await;
    let mut rows = 0;
    while rows == 0 {
        if let Msg::TrialProgress(p) = peer.recv().await {
            rows += p.rows.len();
        }
    }
    peer.job("c-busy", collect(10, 100.0, 0)).await;
    let busy = loop {
        match peer.recv().await {
            Msg::TrialProgress(p) => rows += p.rows.len(),
            Msg::Result(r) => break r,
            _ => {}
        }
    };
    assert_eq!(busy.job_id, "c-busy");
    assert_eq!(busy.error, "rig busy with job t-long");

    stopper.send(()).unwrap();
    // Progress up to the abort, no result, then the end of the stream.
    loop {
        let m = tokio::time::timeout(WAIT, peer.from_agent.recv())
            .await
            .expect("the agent ends its stream");
        match m.and_then(|m| m.msg) {
            Some(Msg::TrialProgress(p)) => rows += p.rows.len(),
            Some(Msg::Telemetry(_)) => {}
            Some(other) => panic!("after the stop: {other:?}"),
            None => break,
        }
    }
    assert!(rows < 4_000);
    tokio::time::timeout(WAIT, task)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    // The abort's ESTOP was the agent's own: leaving, it sent RESET before
    // BYE, so the next agent finds the device as this one did. The probe's
    // FIRE 1 is the only pulse after the stop.
    let fired = sim.pulses().len();
    assert!(
        !sim.estopped().await,
        "the agent left the device as it found it"
    );
    assert_eq!(sim.pulses().len(), fired + 1);
}

/// A trial index already run here, or a job of an older coordinator lease
/// epoch than one already taken, is refused before the wire: the hardware
/// never runs a trial twice (the nemesis found one sent again after the
/// store lost its record) nor takes orders from a coordinator that lost
/// its lease.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trial_run_before_or_a_job_of_an_older_lease_epoch_is_refused_and_fires_nothing() {
    let sim = Sim::start().await;
    let mut coord = Coordinator::start().await;
    let (task, stopper) = agent(&coord.url, &sim, 400.0, Duration::ZERO);
    let mut peer = coord.session().await;
    peer.welcome(1000).await;
    let job = |id: &str, index: u64, epoch: u64| {
        let pb::rig_job::Job::Trial(mut t) = trial_pb(paper(), 20, 400.0) else {
            unreachable!()
        };
        t.trial_index = index;
        pb::rig_command::Msg::Job(pb::RigJob {
            job_id: id.into(),
            campaign_id: "camp".into(),
            job: Some(pb::rig_job::Job::Trial(t)),
            lease_epoch: epoch,
            lease_generation: if epoch == 1 && index == 9 { "g2" } else { "g1" }.into(),
        })
    };
    peer.send(job("a", 3, 2)).await;
    let (_, _, r) = peer.until_result("a").await;
    assert_eq!(r.error, "");
    let fired = sim.pulses().len();
    peer.send(job("b", 3, 2)).await;
    let (_, _, r) = peer.until_result("b").await;
    assert_eq!(
        r.error,
        "trial 3 of campaign camp already ran on this rig (job a); a trial is never run twice"
    );
    peer.send(job("c", 4, 1)).await;
    let (_, _, r) = peer.until_result("c").await;
    assert!(
        r.error.contains("lease epoch 1, older than epoch 2"),
        "{}",
        r.error
    );
    assert_eq!(sim.pulses().len(), fired, "neither reached the device");
    peer.send(job("d", 4, 3)).await;
    let (_, _, r) = peer.until_result("d").await;
    assert_eq!(r.error, "", "a newer epoch and a new trial run");
    // A store restarted empty counts epochs from 1 again, under another
    // generation: not a lost lease.
    peer.send(job("e", 9, 1)).await;
    let (_, _, r) = peer.until_result("e").await;
    assert_eq!(r.error, "", "epoch 1 of a new generation runs");
    stop(task, stopper).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connection_loss_mid_trial_estops_then_the_agent_registers_again_and_resets() {
    let sim = Sim::start().await;
    let mut coord = Coordinator::start().await;
    let (task, stopper) = agent(&coord.url, &sim, 400.0, Duration::from_millis(3));
    let mut peer = coord.session().await;
    peer.welcome(50).await;
    peer.job("t1", trial_pb(paper(), 4_000, 400.0)).await;
    loop {
        if let Msg::TrialProgress(_) = peer.recv().await {
            break;
        }
    }
    coord.proxy.cut();

    let mut peer = coord.session().await;
    let hello = peer.welcome(50).await;
    assert_eq!(hello.rig_id, "rig-a");
    let t = peer.telemetry_where(|t| t.job_id.is_empty()).await;
    assert!(t.estopped, "{t:?}");
    let fired = sim.pulses().len();
    assert_eq!(t.pulses_fired, fired as u64, "no pulse after the e-stop");
    assert!(fired < 4_000);
    assert!(sim.estopped().await, "ESTOP reached the device");

    // The next job resets the device first and runs.
    peer.job("c2", collect(4, 100.0, 1)).await;
    let (chunks, _, r) = peer.until_result("c2").await;
    assert_eq!(r.error, "");
    assert_eq!(chunks.concat().len(), 4);
    assert_eq!(sim.pulses().len(), fired + 4);
    let t = peer.telemetry_where(|_| true).await;
    assert!(!t.estopped);
    stop(task, stopper).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_operator_estop_stops_the_trial_at_once_and_holds_until_a_reset_restart() {
    let sim = Sim::start().await;
    let mut coord = Coordinator::start().await;
    let (task, stopper) = agent(&coord.url, &sim, 400.0, Duration::from_millis(3));
    let mut peer = coord.session().await;
    assert_eq!(
        peer.welcome(50).await.hold,
        "",
        "a fresh agent holds nothing"
    );
    peer.job("t1", trial_pb(paper(), 4_000, 400.0)).await;
    loop {
        if let Msg::TrialProgress(_) = peer.recv().await {
            break;
        }
    }
    peer.send(pb::rig_command::Msg::Estop(pb::RigEstop {
        reason: "smoke at the rig".into(),
    }))
    .await;
    let t = peer
        .telemetry_where(|t| t.job_id.is_empty() && !t.hold.is_empty())
        .await;
    assert!(t.estopped, "{t:?}");
    assert!(t.hold.contains("smoke at the rig"), "{}", t.hold);
    let fired = sim.pulses().len();
    assert_eq!(t.pulses_fired, fired as u64);
    assert!(fired < 4_000, "the trial stopped early");
    // no result for the written-off trial, and every later job is refused
    // with nothing sent to the device
    peer.job("c2", collect(4, 100.0, 1)).await;
    let (chunks, _, r) = peer.until_result("c2").await;
    assert!(chunks.is_empty());
    assert!(r.error.contains("--reset-estop"), "{}", r.error);
    assert_eq!(sim.pulses().len(), fired, "no pulse after the e-stop");
    assert!(sim.estopped().await, "ESTOP reached the device");
    // a new session still reports the hold in its hello
    coord.proxy.cut();
    let mut peer = coord.session().await;
    assert!(peer.welcome(50).await.hold.contains("smoke at the rig"));
    stop(task, stopper).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_rig_id_or_missing_device_fails_before_connecting() {
    let sim = Sim::start().await;
    let mut config = AgentConfig::new("http://127.0.0.1:1", "rig a", sim.url());
    let e = run(config.clone(), std::future::pending())
        .await
        .unwrap_err();
    assert_eq!(
        e.to_string(),
        "rig id \"rig a\" is not a label (1-64 of letters, digits, '-', '_', '.')"
    );
    config.rig_id = "rig-a".into();
    config.device = DeviceUrl::Sim {
        crystal: "/nonexistent/crystal.toml".into(),
    };
    let e = format!(
        "{:#}",
        run(config, std::future::pending()).await.unwrap_err()
    );
    assert!(
        e.starts_with("opening device sim:/nonexistent/crystal.toml: ")
            && e.contains("/nonexistent/crystal.toml"),
        "{e}"
    );
}

#[test]
fn chunker_sends_the_first_at_once_then_when_full_or_old() {
    let mut c = Chunker::new(3);
    assert_eq!(c.deadline(), None);
    assert_eq!(c.push(0), Some(vec![0]));
    assert_eq!(c.deadline(), None);
    assert_eq!(c.push(1), None);
    let d = c.deadline().unwrap();
    assert!(d > Instant::now() && d <= Instant::now() + CHUNK_AGE);
    assert_eq!(c.push(2), None);
    assert_eq!(c.push(3), Some(vec![1, 2, 3]));
    assert_eq!(c.deadline(), None);
    c.first_at = Some(Instant::now() - CHUNK_AGE);
    c.items.push(4);
    assert_eq!(c.push(5), Some(vec![4, 5]), "a chunk a second old goes out");
}

//! Unit tests of `jobs.rs`, beside it so the module reads as the code.

use super::*;
use twintune_crystal::CrystalParams;

/// A rig-sim (virtual clock) on loopback logging every fired pulse;
/// stops when dropped.
pub(crate) struct Sim {
    pub port: u16,
    pub log: std::path::PathBuf,
    _dir: tempfile::TempDir,
    stop: oneshot::Sender<()>,
    task: tokio::task::JoinHandle<()>,
}

impl Sim {
    pub async fn start() -> Sim {
        Sim::start_on(0).await
    }

    /// On `port` (0: any free one).
    pub async fn start_on(port: u16) -> Sim {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("pulses.log");
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", port))
            .await
            .unwrap();
        let port = listener.local_addr().unwrap().port();
        let (stop, rx) = oneshot::channel::<()>();
        let serve = twintune_rig_sim::serve_with(
            listener,
            CrystalParams::default_crystal(),
            7,
            twintune_rig_sim::ClockMode::default(),
            twintune_rig_sim::ServeOptions {
                pulse_log: Some(log.clone()),
            },
            async {
                let _ = rx.await;
            },
        );
        let task = tokio::spawn(async move { serve.await.unwrap() });
        Sim {
            port,
            log,
            _dir: dir,
            stop,
            task,
        }
    }

    /// Stops the device and waits until its port is free.
    pub async fn stop(self) {
        let _ = self.stop.send(());
        self.task.await.unwrap();
    }

    pub fn url(&self) -> DeviceUrl {
        DeviceUrl::Tcp {
            host: "127.0.0.1".into(),
            port: self.port,
        }
    }

    /// The volts of every pulse the device fired, in order.
    pub fn pulses(&self) -> Vec<f64> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .map(|l| l.split_once(' ').unwrap().1.parse().unwrap())
            .collect()
    }

    /// Asks the device directly, on a connection of its own, whether it
    /// is e-stopped. Fires one pulse when it is not.
    pub async fn estopped(&self) -> bool {
        use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
        let stream = tokio::net::TcpStream::connect(("127.0.0.1", self.port))
            .await
            .unwrap();
        let (rd, mut wr) = stream.into_split();
        let mut rd = BufReader::new(rd);
        let mut line = String::new();
        wr.write_all(b"HELLO 1\nFIRE 1\nBYE\n").await.unwrap();
        rd.read_line(&mut line).await.unwrap();
        line.clear();
        rd.read_line(&mut line).await.unwrap();
        line.starts_with("ERR ESTOP")
    }
}

pub(crate) fn limits(vmax: f64) -> SafetyLimits {
    SafetyLimits {
        vmax_volts: vmax,
        min_interval: Duration::ZERO,
        max_pulses_per_trial: 5_000,
    }
}

pub(crate) fn config(vmax: f64, cooling: Duration) -> RigConfig {
    RigConfig {
        limits: limits(vmax),
        cooling,
        timeout: Duration::from_secs(5),
        sim_seed: 0,
    }
}

pub(crate) fn trial_pb(params: Vec<f64>, iterations: u64, vmax: f64) -> pb::rig_job::Job {
    pb::rig_job::Job::Trial(pb::TrialJob {
        params,
        reference: Some(pb::ReferenceSpec {
            kind: Some(pb::reference_spec::Kind::PulseTrain(pb::PulseTrain {
                low_um: 40.0,
                high_um: 100.0,
                period: 40,
            })),
        }),
        iterations,
        r#loop: Some(pb::LoopConfig::from(&LoopConfig {
            law: twintune_control::ControlLaw {
                vmax_volts: vmax,
                ..Default::default()
            },
            ..Default::default()
        })),
        prune_above: None,
        trial_index: 0,
    })
}

pub(crate) fn paper() -> Vec<f64> {
    ControllerParams::paper_simulated().values().to_vec()
}

/// Runs one job to its end; its samples or rows and its result.
async fn run_job(
    device: &DeviceHandle,
    id: &str,
    job: Job,
) -> (Vec<pb::Sample>, Vec<pb::TraceRow>, pb::JobResult) {
    let mut rx = device.run(id, job, device.new_abort());
    let (mut samples, mut rows) = (Vec::new(), Vec::new());
    loop {
        match rx.recv().await.expect("Done comes last") {
            JobEvent::Sample(s) => samples.push(s),
            JobEvent::Row(r) => rows.push(r),
            JobEvent::Done { result, .. } => return (samples, rows, result),
        }
    }
}

fn check_refused(job: pb::rig_job::Job, vmax: f64, expect: &str) {
    match Job::from_pb(Some(job), &limits(vmax)) {
        Err(e) => assert_eq!(e, expect),
        Ok(j) => panic!("accepted {j:?}, expected {expect:?}"),
    }
}

#[test]
fn trials_beyond_the_limits_or_malformed_are_refused_with_the_reason() {
    check_refused(
        trial_pb(paper(), 100, 1000.0),
        400.0,
        "trial asks for vmax 1000 V, rig limit is 400 V",
    );
    let mut nan = paper();
    nan[1] = f64::NAN;
    check_refused(
        trial_pb(nan, 100, 300.0),
        400.0,
        "trial params: parameter ki_c is not finite (NaN)",
    );
    check_refused(
        trial_pb(paper()[..7].to_vec(), 100, 300.0),
        400.0,
        "trial params: the paper law has 8 parameters (kp_c, ki_c, kp_e, ki_e, eps_c, eps_e, sigma_c, sigma_e), got 7 values",
    );
    check_refused(
        trial_pb(paper(), 5_001, 300.0),
        400.0,
        "trial asks for 5001 iterations, the rig allows at most 5000 pulses per trial",
    );
    check_refused(
        trial_pb(paper(), 0, 300.0),
        400.0,
        "trial reference: iterations must be at least 1",
    );
    let pb::rig_job::Job::Trial(mut t) = trial_pb(paper(), 10, 300.0) else {
        unreachable!()
    };
    t.reference = None;
    check_refused(
        pb::rig_job::Job::Trial(t.clone()),
        400.0,
        "trial reference: missing",
    );
    t.reference = Some(pb::ReferenceSpec { kind: None });
    check_refused(
        pb::rig_job::Job::Trial(t.clone()),
        400.0,
        "trial reference: missing",
    );
    let pb::rig_job::Job::Trial(mut t) = trial_pb(paper(), 10, 300.0) else {
        unreachable!()
    };
    t.r#loop = None;
    check_refused(
        pb::rig_job::Job::Trial(t.clone()),
        400.0,
        "trial loop: missing",
    );
    t.r#loop = Some(pb::LoopConfig {
        law: "pid".into(),
        ..pb::LoopConfig::from(&LoopConfig::default())
    });
    check_refused(
        pb::rig_job::Job::Trial(t.clone()),
        400.0,
        "trial loop.law: unknown law \"pid\" (expected one of: paper, threshold, thermal)",
    );
    t.r#loop = Some(pb::LoopConfig {
        e_min_um: f64::NAN,
        ..pb::LoopConfig::from(&LoopConfig::default())
    });
    check_refused(
        pb::rig_job::Job::Trial(t),
        400.0,
        "trial loop config: e_min_um must be finite, got NaN",
    );
    assert!(matches!(
        Job::from_pb(Some(trial_pb(paper(), 10, 400.0)), &limits(400.0)),
        Ok(Job::Trial { .. })
    ));
    assert_eq!(
        Job::from_pb(None, &limits(400.0)).unwrap_err(),
        "job has neither collect nor trial"
    );
}

#[test]
fn collections_are_checked_and_clamped_to_the_rig_vmax() {
    let collect = |samples, vmax_volts| {
        pb::rig_job::Job::Collect(pb::CollectJob {
            samples,
            vmax_volts,
            seed: 1,
            design: String::new(),
        })
    };
    check_refused(
        collect(0, 100.0),
        400.0,
        "collect asks for 0 samples, at least 1 is needed",
    );
    check_refused(
        collect(5_001, 100.0),
        400.0,
        "collect asks for 5001 samples, the rig allows at most 5000 pulses per job",
    );
    check_refused(
        collect(10, f64::INFINITY),
        400.0,
        "collect vmax_volts must be finite and > 0, got inf",
    );
    match Job::from_pb(Some(collect(10, 1000.0)), &limits(300.0)) {
        Ok(Job::Collect {
            vmax_volts, design, ..
        }) => {
            assert_eq!(vmax_volts, 300.0);
            assert_eq!(design, CollectDesign::Uniform, "no design: the uniform one");
        }
        other => panic!("{other:?}"),
    }
    let named = |design: &str| {
        pb::rig_job::Job::Collect(pb::CollectJob {
            samples: 10,
            vmax_volts: 100.0,
            seed: 1,
            design: design.into(),
        })
    };
    match Job::from_pb(Some(named("ramps")), &limits(300.0)) {
        Ok(Job::Collect { design, .. }) => assert_eq!(design, CollectDesign::Ramps),
        other => panic!("{other:?}"),
    }
    check_refused(
        named("sobol"),
        400.0,
        "collect design: unknown collection design \"sobol\", expected \"uniform\", \"ramps\", \"rests\" or \"ramps_rests\"",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn collect_streams_exactly_n_samples_in_order() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    let job = Job::Collect {
        samples: 137,
        vmax_volts: 250.0,
        seed: 11,
        design: CollectDesign::Uniform,
    };
    let (samples, rows, result) = run_job(&device, "c1", job).await;
    assert_eq!(result.error, "");
    assert_eq!(result.job_id, "c1");
    assert!(rows.is_empty());
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let expected: Vec<f64> = (0..137).map(|_| rng.random_range(-250.0..250.0)).collect();
    let sent: Vec<f64> = samples.iter().map(|s| s.voltage_v).collect();
    assert_eq!(sent, expected, "the seeded stream, in order");
    assert_eq!(sim.pulses(), expected, "what the device fired, in order");
    assert!(samples.windows(2).all(|w| w[0].t_ms <= w[1].t_ms));
    assert_eq!(device.snapshot().pulses_fired, 137);
    assert_eq!(
        device.snapshot().position_um,
        samples.last().unwrap().position_um
    );
    device.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ramps_collection_fires_its_design_stream_within_the_rig_limit() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    // The job asks for 1000 V; the rig allows 300 V: the stream is drawn
    // within the tighter limit.
    let job = Job::from_pb(
        Some(pb::rig_job::Job::Collect(pb::CollectJob {
            samples: 300,
            vmax_volts: 1000.0,
            seed: 5,
            design: "ramps".into(),
        })),
        &limits(300.0),
    )
    .unwrap();
    let (samples, _, result) = run_job(&device, "c1", job).await;
    assert_eq!(result.error, "");
    let expected: Vec<f64> = CollectDesign::Ramps.pulses(5, 300.0).take(300).collect();
    assert_eq!(sim.pulses(), expected, "what the device fired, in order");
    assert_eq!(
        samples.iter().map(|s| s.voltage_v).collect::<Vec<_>>(),
        expected
    );
    assert!(expected.iter().all(|v| v.abs() <= 300.0));
    device.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rests_collection_reads_without_firing_in_its_rests() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    let job = Job::from_pb(
        Some(pb::rig_job::Job::Collect(pb::CollectJob {
            samples: 120,
            vmax_volts: 300.0,
            seed: 8,
            design: "rests".into(),
        })),
        &limits(300.0),
    )
    .unwrap();
    let (samples, _, result) = run_job(&device, "c1", job).await;
    assert_eq!(result.error, "");
    let stream: Vec<f64> = CollectDesign::Rests.pulses(8, 300.0).take(120).collect();
    let fired: Vec<f64> = stream.iter().copied().filter(|v| *v != 0.0).collect();
    assert!(fired.len() < stream.len(), "the stream has rests");
    assert_eq!(
        sim.pulses(),
        fired,
        "the device fired the pulses and nothing in the rests"
    );
    assert_eq!(
        samples.iter().map(|s| s.voltage_v).collect::<Vec<_>>(),
        stream,
        "a row per iteration, 0 V for a rest"
    );
    // a rest only reads: the crystal holds (its reading moves by drift
    // and noise alone, well under a pulse's step)
    for (w, v) in samples.windows(2).zip(&stream[1..]) {
        if *v == 0.0 {
            assert!((w[1].position_um - w[0].position_um).abs() < 1.0, "{w:?}");
        }
    }
    device.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trial_streams_every_row_and_its_cost() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    let job = Job::from_pb(Some(trial_pb(paper(), 120, 400.0)), &device.opened().limits).unwrap();
    let (samples, rows, result) = run_job(&device, "t1", job).await;
    assert_eq!(result.error, "");
    assert!(samples.is_empty());
    assert_eq!(rows.len(), 120);
    let m = result.metrics.unwrap();
    assert_eq!(m.iterations, 120);
    let fired: Vec<f64> = rows.iter().filter(|r| r.event).map(|r| r.u_volts).collect();
    assert_eq!(m.events as usize, fired.len());
    assert!(!fired.is_empty());
    assert_eq!(sim.pulses(), fired, "every event row fired once, in order");
    assert!(result.cost.is_finite() && result.cost > 0.0);
    device.close().await;
}

#[tokio::test]
async fn a_trial_past_its_prune_limit_stops_and_fires_nothing_more() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    let full = Job::from_pb(Some(trial_pb(paper(), 120, 400.0)), &device.opened().limits).unwrap();
    let (_, _, whole) = run_job(&device, "t0", full).await;
    assert!(!whole.pruned, "no limit, no pruning");
    let before = sim.pulses().len();
    // a limit of a third of what the whole trial costs
    let limit = whole.cost / 3.0;
    let pb::rig_job::Job::Trial(mut t) = trial_pb(paper(), 120, 400.0) else {
        panic!()
    };
    t.prune_above = Some(limit);
    let job = Job::from_pb(Some(pb::rig_job::Job::Trial(t)), &device.opened().limits).unwrap();
    let (_, rows, result) = run_job(&device, "t1", job).await;
    assert_eq!(result.error, "");
    assert!(result.pruned);
    let m = result.metrics.unwrap();
    assert!(m.iterations < 120, "stopped early: {m:?}");
    assert_eq!(
        rows.len() as u64,
        m.iterations,
        "every row run was streamed"
    );
    assert!(result.cost > limit, "it stops only once past the limit");
    let fired: Vec<f64> = rows.iter().filter(|r| r.event).map(|r| r.u_volts).collect();
    assert_eq!(m.events as usize, fired.len());
    assert_eq!(
        sim.pulses()[before..],
        fired[..],
        "exactly the counted events were fired, nothing after the stop"
    );
    // NaN is no limit
    let pb::rig_job::Job::Trial(mut t) = trial_pb(paper(), 10, 400.0) else {
        panic!()
    };
    t.prune_above = Some(f64::NAN);
    let err = Job::from_pb(Some(pb::rig_job::Job::Trial(t)), &device.opened().limits).unwrap_err();
    assert!(err.contains("prune_above"), "{err}");
    device.close().await;
}

/// Found by the nemesis: an agent drained mid-trial left the device
/// e-stopped, so its successor (no --reset-estop) failed its first two
/// trials on `ERR ESTOP` and held the rig for good. Closing the device now
/// clears the agent's own e-stop; an operator's stays.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closing_the_device_clears_the_agents_own_estop_but_never_an_operators() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::from_millis(5)), false)
        .await
        .unwrap();
    let job = Job::from_pb(
        Some(trial_pb(paper(), 2_000, 400.0)),
        &device.opened().limits,
    )
    .unwrap();
    let abort = device.new_abort();
    let mut rx = device.run("t1", job, abort.clone());
    let mut rows = 0;
    loop {
        match rx.recv().await.unwrap() {
            JobEvent::Row(_) => {
                rows += 1;
                if rows == 10 {
                    abort.abort("agent shutting down");
                }
            }
            JobEvent::Done { aborted, .. } => {
                assert!(aborted);
                break;
            }
            JobEvent::Sample(_) => unreachable!(),
        }
    }
    assert!(sim.estopped().await, "the abort e-stopped the device");
    device.close().await;
    assert!(
        !sim.estopped().await,
        "closed, the agent cleared its own e-stop"
    );

    // An operator's e-stop survives the close.
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    device.estop("from the dashboard");
    let collect = Job::Collect {
        samples: 2,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c1", collect).await;
    assert!(
        samples.is_empty() && result.error.contains("--reset-estop"),
        "{}",
        result.error
    );
    device.close().await;
    assert!(
        sim.estopped().await,
        "an operator's e-stop is never cleared by a close"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abort_mid_trial_stops_before_the_next_pulse_estops_and_resets_before_the_next_job() {
    let sim = Sim::start().await;
    // Cooling makes the device thread wait between iterations, where the
    // abort finds it.
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::from_millis(5)), false)
        .await
        .unwrap();
    let job = Job::from_pb(
        Some(trial_pb(paper(), 2_000, 400.0)),
        &device.opened().limits,
    )
    .unwrap();
    let abort = device.new_abort();
    let mut rx = device.run("t1", job, abort.clone());
    let mut rows = 0;
    let result = loop {
        match rx.recv().await.unwrap() {
            JobEvent::Row(_) => {
                rows += 1;
                if rows == 30 {
                    abort.abort("test cut the coordinator");
                }
            }
            JobEvent::Done { result, aborted } => {
                assert!(aborted);
                break result;
            }
            JobEvent::Sample(_) => unreachable!(),
        }
    };
    assert_eq!(result.error, "aborted: test cut the coordinator");
    assert!(rows < 2_000, "the trial stopped");
    let fired = sim.pulses().len() as u64;
    assert_eq!(
        fired,
        device.snapshot().pulses_fired,
        "every pulse on the device is one the agent counted"
    );
    assert!(device.snapshot().estopped);
    assert!(sim.estopped().await, "ESTOP reached the device");
    assert_eq!(sim.pulses().len() as u64, fired, "the probe fired nothing");

    // The next job sends RESET before its first pulse.
    let collect = Job::Collect {
        samples: 3,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c2", collect).await;
    assert_eq!(result.error, "");
    assert_eq!(samples.len(), 3);
    assert_eq!(sim.pulses().len() as u64, fired + 3);
    assert!(!device.snapshot().estopped);
    device.close().await;
}

/// No timing involved: the abort is set right after the k-th pulse, on
/// the device thread itself, and not one pulse follows.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_pulse_reaches_the_device_once_the_abort_is_set() {
    let sim = Sim::start().await;
    let url = sim.url();
    let log = sim.log.clone();
    let fired = tokio::task::spawn_blocking(move || {
        let mut plant = RigPlant::open(&url, &config(400.0, Duration::ZERO)).unwrap();
        let abort = Abort::new(thread::current());
        let mut pacer = Pacer::new(Duration::ZERO, Duration::ZERO);
        let mut own_estop = None;
        let snapshot = Mutex::new(Snapshot::default());
        let mut steps = 0;
        let trigger = abort.clone();
        let mut after = || {
            steps += 1;
            if steps == 4 {
                trigger.abort("k-th pulse");
            }
        };
        let mut guarded = Guarded {
            plant: &mut plant,
            pacer: &mut pacer,
            abort: &abort,
            own_estop: &mut own_estop,
            job_id: "c",
            snapshot: &snapshot,
            after_step: &mut after,
        };
        let r = collect(
            &mut guarded,
            10,
            CollectDesign::Uniform.pulses(3, 100.0),
            &mut |_| {},
        );
        assert!(
            matches!(r, Err(PlantError::Device(ref m)) if m == "job aborted"),
            "{r:?}"
        );
        std::fs::read_to_string(&log).unwrap().lines().count()
    })
    .await
    .unwrap();
    assert_eq!(fired, 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_estop_the_agent_did_not_set_is_never_cleared() {
    let sim = Sim::start().await;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    // Someone else e-stops the device.
    assert!(!sim.estopped().await);
    {
        use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
        let stream = tokio::net::TcpStream::connect(("127.0.0.1", sim.port))
            .await
            .unwrap();
        let (rd, mut wr) = stream.into_split();
        wr.write_all(b"ESTOP\n").await.unwrap();
        let mut line = String::new();
        BufReader::new(rd).read_line(&mut line).await.unwrap();
        assert_eq!(line, "OK\n");
    }
    let before = sim.pulses().len();
    let collect = Job::Collect {
        samples: 5,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c1", collect.clone()).await;
    assert!(samples.is_empty());
    assert!(result.error.contains("ERR ESTOP"), "{}", result.error);
    let (_, _, result) = run_job(&device, "c2", collect).await;
    assert!(
        result.error.starts_with("rig is e-stopped (") && result.error.contains("--reset-estop"),
        "{}",
        result.error
    );
    assert_eq!(sim.pulses().len(), before);
    assert!(device.snapshot().estopped);
    device.close().await;
}

/// Found by the nemesis: an abort that races the device's loss kept the
/// dead connection, so the next job's RESET failed on it and the job failed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_lost_as_its_job_is_aborted_is_opened_again_for_the_next_job() {
    let sim = Sim::start().await;
    let port = sim.port;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::from_millis(5)), false)
        .await
        .unwrap();
    let job = Job::from_pb(
        Some(trial_pb(paper(), 2_000, 400.0)),
        &device.opened().limits,
    )
    .unwrap();
    let abort = device.new_abort();
    let mut rx = device.run("t1", job, abort.clone());
    let mut rows = 0;
    let mut sim = Some(sim);
    loop {
        match rx.recv().await.unwrap() {
            JobEvent::Row(_) => {
                rows += 1;
                if rows == 10 {
                    // The device goes away, and the coordinator with it.
                    sim.take().unwrap().stop().await;
                    abort.abort("connection to the coordinator lost");
                }
            }
            JobEvent::Done { aborted, .. } => {
                assert!(aborted);
                break;
            }
            JobEvent::Sample(_) => unreachable!(),
        }
    }
    let sim = Sim::start_on(port).await;
    let collect = Job::Collect {
        samples: 3,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c1", collect).await;
    assert_eq!((samples.len(), result.error.as_str()), (3, ""));
    assert_eq!(sim.pulses().len(), 3);
    device.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_lost_mid_job_is_opened_again_and_reset_before_the_next_job() {
    let sim = Sim::start().await;
    let port = sim.port;
    let device = DeviceHandle::open(sim.url(), config(400.0, Duration::ZERO), false)
        .await
        .unwrap();
    let collect = |samples| Job::Collect {
        samples,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c1", collect(2)).await;
    assert_eq!((samples.len(), result.error.as_str()), (2, ""));
    sim.stop().await;
    let (_, _, result) = run_job(&device, "c2", collect(2)).await;
    assert!(
        result.error.starts_with("device: ") && result.error.ends_with("; rig e-stopped"),
        "{}",
        result.error
    );
    assert!(device.snapshot().estopped);
    // The same device comes back on the same address.
    let sim = Sim::start_on(port).await;
    let (samples, _, result) = run_job(&device, "c3", collect(3)).await;
    assert_eq!((samples.len(), result.error.as_str()), (3, ""));
    assert_eq!(sim.pulses().len(), 3);
    assert!(!device.snapshot().estopped);
    device.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sim_device_runs_on_the_paced_wall_clock() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crystal.toml");
    std::fs::write(&path, CrystalParams::default_crystal().to_toml_string()).unwrap();
    let mut cfg = config(400.0, Duration::from_millis(20));
    cfg.limits.min_interval = Duration::from_millis(10);
    let device = DeviceHandle::open(DeviceUrl::Sim { crystal: path }, cfg, false)
        .await
        .unwrap();
    assert_eq!(device.iteration(), Duration::from_millis(30));
    assert_eq!(device.opened().default_crystal, "default");
    assert_eq!(device.opened().info.firmware, "sim");
    let job = Job::Collect {
        samples: 5,
        vmax_volts: 100.0,
        seed: 0,
        design: CollectDesign::Uniform,
    };
    let (samples, _, result) = run_job(&device, "c1", job).await;
    assert_eq!(result.error, "");
    for (k, s) in samples.iter().enumerate() {
        assert!(s.t_ms >= 30 * k as u64, "sample {k} at {} ms", s.t_ms);
    }
    assert!(device.snapshot().temperature_c.is_some());
    device.close().await;
}

#[test]
fn pacer_spaces_steps_by_the_iteration_and_pulses_by_the_min_interval() {
    let t0 = Instant::now();
    let ms = Duration::from_millis;
    let mut p = Pacer::new(ms(500), ms(2500));
    assert_eq!(p.iteration(), ms(3000));
    assert_eq!(
        p.ready_at(None, ms(500), true),
        None,
        "the first step waits for nothing"
    );
    // A device that took 800 ms to settle: cooling counts from the end.
    p.record(t0, t0 + ms(800));
    assert_eq!(p.ready_at(Some(t0), ms(500), true), Some(t0 + ms(3300)));
    // A fast device: the iteration counts from the start.
    p.record(t0, t0);
    assert_eq!(p.ready_at(Some(t0), ms(500), false), Some(t0 + ms(3000)));
    let mut fast = Pacer::new(ms(500), Duration::ZERO);
    fast.record(t0, t0);
    assert_eq!(
        fast.ready_at(Some(t0 + ms(100)), ms(500), true),
        Some(t0 + ms(600)),
        "a pulse waits the min interval after the last pulse"
    );
}

//! The fault-injection suite: each test names its fault and what must hold
//! afterwards. Real redis-server, coordinator, workers, rig-sim devices and
//! rig agents, each a process; faults are signals (SIGKILL, SIGSTOP, SIGTERM),
//! a killed Redis and a black-holed link. Needs `cargo build -p twintune`.
//! RELIABILITY.md lists the guarantees these tests prove.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use twintune_tests::*;

fn evaluations(url: &str, id: &str) -> Option<u64> {
    status(url, id).and_then(|s| s["evaluations"].as_u64())
}

fn wait_done(url: &str, id: &str, timeout: Duration) -> serde_json::Value {
    let mut last = serde_json::Value::Null;
    wait_until(&format!("campaign {id} to finish"), timeout, || {
        if let Some(s) = status(url, id) {
            assert!(
                s["state"] == "running" || s["state"] == "done",
                "campaign {id} ended as {}: {}",
                s["state"],
                s["message"]
            );
            let done = s["state"] == "done";
            last = s;
            return done;
        }
        false
    });
    last
}

/// Every history entry's evaluation number, in stream order.
fn history_evaluations(redis: &Redis, id: &str) -> Vec<u64> {
    let out = Command::new("redis-cli")
        .args(["-p", &redis.port.to_string(), "--no-raw"])
        .args([
            "XRANGE",
            &format!("twintune:campaign:{id}:history"),
            "-",
            "+",
        ])
        .output()
        .expect("redis-cli");
    // --no-raw prints `N) "evaluation"` then `N) "7"`.
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let vals: Vec<String> = text
        .lines()
        .filter_map(|l| {
            l.split_once('"')
                .map(|(_, r)| r.trim_end_matches('"').to_string())
        })
        .collect();
    vals.windows(2)
        .filter(|w| w[0] == "evaluation")
        .map(|w| w[1].parse().unwrap())
        .collect()
}

/// Exactly once: the campaign applied `applied` results (the callers pass
/// the undisturbed run's count, or chains x budget for random walks that
/// run to their budget), and the stored history holds evaluations
/// 0..applied, each once.
fn assert_each_evaluation_applied_once(redis: &Redis, url: &str, id: &str, applied: u64) {
    let s = status(url, id).unwrap();
    assert_eq!(s["evaluations"].as_u64(), Some(applied), "{s}");
    // Status comes from the coordinator's memory; the store may lag by the
    // commits still queued (after a Redis outage, many).
    wait_until(
        "every applied result to be persisted",
        Duration::from_secs(60),
        || history_evaluations(redis, id).len() as u64 >= applied,
    );
    let mut seen = history_evaluations(redis, id);
    assert_eq!(seen.len() as u64, applied, "history length");
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(
        seen,
        (0..applied).collect::<Vec<_>>(),
        "each evaluation once"
    );
}

/// The fault must land while the campaign runs.
fn assert_running(url: &str, id: &str) {
    let s = status(url, id).unwrap();
    assert_eq!(s["state"], "running", "the fault must land mid-run: {s}");
}

fn metric(port: u16, name: &str) -> f64 {
    metric_sample(&scrape_metrics(port), name)
}

#[test]
fn fault_worker_sigkilled_mid_batch_three_times_every_evaluation_applied_exactly_once() {
    let redis = Redis::start();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &["--batch-size", "2", "--lease-ms", "1000"],
    );
    let url = coord.url();
    let dir = tempfile::tempdir().unwrap();
    // 4 chains x 20: 80 evaluations.
    let id = submit(&url, &slow_campaign(dir.path(), 4, 20));
    let mut w = worker(&url, "w0");
    for (i, at) in [8u64, 24, 44].into_iter().enumerate() {
        wait_until(
            &format!("{at} evaluations"),
            Duration::from_secs(60),
            || evaluations(&url, &id).is_some_and(|n| n >= at),
        );
        // Killed with batches in flight: the coordinator re-leases them.
        assert_running(&url, &id);
        w.kill();
        w = worker(&url, &format!("w{}", i + 1));
    }
    wait_done(&url, &id, Duration::from_secs(120));
    assert_each_evaluation_applied_once(&redis, &url, &id, 80);
}

#[test]
fn fault_worker_sigstopped_past_its_lease_then_continued_its_late_result_counts_nothing() {
    let redis = Redis::start();
    let metrics = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--batch-size",
            "2",
            "--lease-ms",
            "800",
            "--metrics",
            &format!("127.0.0.1:{metrics}"),
        ],
    );
    let url = coord.url();
    let dir = tempfile::tempdir().unwrap();
    // Long closed loops (2000 iterations), so batches are still in flight
    // when the worker is frozen.
    let file = small_campaign(dir.path(), 4, 20);
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("iterations = 100", "iterations = 2000");
    std::fs::write(&file, text).unwrap();
    let id = submit(&url, &file);
    let stopped = worker(&url, "stopped");
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&url, &id).is_some_and(|n| n >= 4)
    });
    // Frozen with its batches leased: they expire and go to the other worker.
    assert_running(&url, &id);
    stopped.signal("STOP");
    let expired_before = metric(metrics, "twintune_leases_expired_total");
    let _other = worker(&url, "other");
    wait_until(
        "the frozen worker's leases to expire",
        Duration::from_secs(30),
        || metric(metrics, "twintune_leases_expired_total") > expired_before,
    );
    let at = evaluations(&url, &id).unwrap();
    wait_until(
        "the other worker to make progress",
        Duration::from_secs(60),
        || evaluations(&url, &id).is_some_and(|n| n >= at + 4),
    );
    // Woken past its lease: whatever it sends now is late.
    stopped.signal("CONT");
    wait_done(&url, &id, Duration::from_secs(120));
    assert_each_evaluation_applied_once(&redis, &url, &id, 80);
    assert_eq!(metric(metrics, "twintune_evaluations_total"), 80.0);
}

/// The result of one campaign: overall best and per optimiser best, as the
/// CLI prints them (JSON), without timing fields.
fn outcome(url: &str, id: &str) -> serde_json::Value {
    let r = result(url, id);
    serde_json::json!({ "overall": r["overall"], "optimizers": r["optimizers"] })
}

/// A campaign with chains and a population, for the determinism check, on
/// the threshold law (whose controllers keep a memory per lane: the resumed
/// optimisers must still end where the undisturbed run did).
fn mixed_campaign(dir: &Path) -> std::path::PathBuf {
    let p = small_campaign(dir, 8, 100);
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("populations = 0", "populations = 1")
        // Long closed loops, so the run lasts long enough to be cut into.
        .replace("iterations = 100", "iterations = 2000")
        + "[ga]\npopulation_size = 10\ngenerations = 20\nbudget = 200\ntournament_size = 2\nelitism = 1\n"
        + "[loop]\nlaw = \"threshold\"\n";
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn fault_coordinator_sigkilled_three_times_gives_the_undisturbed_runs_result() {
    let dir = tempfile::tempdir().unwrap();
    let file = mixed_campaign(dir.path());
    let args = ["--batch-size", "3", "--lease-ms", "2000"];

    // The undisturbed run.
    let calm = {
        let redis = Redis::start();
        let coord = Coordinator::start(&redis, free_port(), &args);
        let _w = worker(&coord.url(), "w");
        let id = submit(&coord.url(), &file);
        let s = wait_done(&coord.url(), &id, Duration::from_secs(120));
        // The GA re-evaluates no elite, so it ends below its budget.
        let n = s["evaluations"].as_u64().unwrap();
        assert_each_evaluation_applied_once(&redis, &coord.url(), &id, n);
        (n, outcome(&coord.url(), &id))
    };
    let (budget, calm) = calm;

    // The same campaign, its coordinator killed at three points chosen at
    // random (seeded by the clock, printed so a failure can be replayed).
    let redis = Redis::start();
    let port = free_port();
    let mut coord = Coordinator::start(&redis, port, &args);
    let url = coord.url();
    let _w = worker(&url, "w");
    let id = submit(&url, &file);
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let mut points: Vec<u64> = (0..3)
        .map(|i| 1 + (seed.rotate_left(i * 21) % (budget * 4 / 5)))
        .collect();
    points.sort_unstable();
    eprintln!("killing the coordinator after {points:?} evaluations (seed {seed})");
    for at in points {
        wait_until(
            &format!("{at} evaluations"),
            Duration::from_secs(60),
            || evaluations(&url, &id).is_some_and(|n| n >= at),
        );
        let s = status(&url, &id).unwrap();
        eprintln!("killed at {} evaluations", s["evaluations"]);
        assert_eq!(s["state"], "running", "the kill must land mid-run: {s}");
        coord.proc.kill();
        coord = Coordinator::start(&redis, port, &args);
    }
    wait_done(&url, &id, Duration::from_secs(120));
    assert_each_evaluation_applied_once(&redis, &url, &id, budget);
    assert_eq!(
        outcome(&url, &id),
        calm,
        "a disturbed run must end where the undisturbed one did"
    );
}

#[test]
fn fault_redis_sigkilled_and_restarted_with_the_deployed_aof_the_campaign_completes_with_nothing_lost()
 {
    let aof = tempfile::tempdir().unwrap();
    let mut redis = Redis::start_aof_as_deployed(aof.path());
    let metrics = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--batch-size",
            "2",
            "--lease-ms",
            "2000",
            "--metrics",
            &format!("127.0.0.1:{metrics}"),
        ],
    );
    let url = coord.url();
    let _w = worker(&url, "w");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&url, &slow_campaign(dir.path(), 4, 20));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&url, &id).is_some_and(|n| n >= 10)
    });
    assert_running(&url, &id);
    redis.kill();
    let down = Instant::now();
    // Held down for seconds, not one CLI call: the coordinator goes on from
    // memory, and its commits fail, queue and are retried.
    let at_kill = evaluations(&url, &id).expect("status while redis is down");
    let mut queued = 0.0;
    wait_until(
        "progress from memory and queued commits while redis is down",
        Duration::from_secs(30),
        || {
            queued = metric(metrics, "twintune_unpersisted_commits");
            down.elapsed() >= Duration::from_secs(3)
                && queued > 0.0
                && metric(metrics, "twintune_store_failing_seconds") > 0.0
                && evaluations(&url, &id).is_some_and(|n| n > at_kill)
        },
    );
    let during = evaluations(&url, &id).unwrap();
    eprintln!(
        "redis down {:?}: evaluations {at_kill} -> {during}, {queued} commits queued",
        down.elapsed()
    );
    redis.restart();
    // Under the deployed `appendfsync always` Redis fsyncs before it
    // replies, so a SIGKILL of the server loses nothing it acknowledged:
    // no halt. (Under `everysec` a write postponed behind a slow fsync was
    // lost and the coordinator halted on "older snapshot"; the nemesis
    // found a rig trial run twice that way.)
    wait_until(
        "the queued commits to land",
        Duration::from_secs(30),
        || {
            assert_eq!(
                metric(metrics, "twintune_halted"),
                0.0,
                "the restarted store lost acknowledged writes"
            );
            metric(metrics, "twintune_unpersisted_commits") == 0.0
        },
    );
    wait_done(&url, &id, Duration::from_secs(120));
    assert_each_evaluation_applied_once(&redis, &url, &id, 80);
    assert_eq!(metric(metrics, "twintune_halted"), 0.0);
}

#[test]
fn fault_sigterm_on_worker_rig_agent_rig_sim_and_coordinator_each_drains_within_its_deadline() {
    // The stated deadlines: worker 30 s (its DRAIN_TIMEOUT), rig agent 5 s,
    // rig-sim 5 s, coordinator 15 s; measured figures are far below.
    let redis = Redis::start();
    let mport = free_port();
    let mut coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--batch-size",
            "64",
            "--lease-ms",
            "30000",
            "--metrics",
            &format!("127.0.0.1:{mport}"),
        ],
    );
    let url = coord.url();
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&url, &small_campaign(dir.path(), 64, 400));
    let mut w = worker(&url, "w");
    wait_until("the worker busy", Duration::from_secs(60), || {
        evaluations(&url, &id).is_some_and(|n| n >= 64)
    });
    let t = Instant::now();
    assert_eq!(
        w.terminate(Duration::from_secs(30)),
        Some(0),
        "worker exit code"
    );
    eprintln!("worker drained in {:?}", t.elapsed());
    // Its batches came back, answered or released, well inside their
    // 30 s lease: none is left to expire.
    wait_until("the worker's batches back", Duration::from_secs(5), || {
        metric(mport, "twintune_batches_leased_total")
            == metric(mport, "twintune_batches_completed_total")
                + metric(mport, "twintune_batches_released_total")
    });
    assert!(metric(mport, "twintune_batches_completed_total") > 0.0);
    assert_eq!(metric(mport, "twintune_leases_expired_total"), 0.0);
    // Training and the rig's optimisation need a worker.
    let _w2 = worker(&url, "w2");

    let port = free_port();
    let log = dir.path().join("pulses.log");
    let mut sim = rig_sim("examples/crystal.toml", port, &log);
    let mut agent = Proc::spawn(
        "rig-agent",
        Command::new(twintune_bin()).args([
            "rig-agent",
            "--coordinator",
            &url,
            "--rig-id",
            "rig-t",
            "--device",
            &format!("tcp://127.0.0.1:{port}"),
            "--min-interval-ms",
            "0",
            "--sleep-ms",
            "5",
        ]),
    );
    let rig_file = dir.path().join("rig.toml");
    // 2000 iterations at 5 ms: the first trial (P[0], as long as a
    // refinement trial, here the whole run) lasts about 10 s.
    std::fs::write(
        &rig_file,
        "name = \"sigterm\"\niterations = 2000\nchains = 1\n[random_walk]\nbudget = 2\npatience = 2\n[rig]\nid = \"rig-t\"\n[rig.collect]\nsamples = 200\nseed = 1\n[rig.train]\nepochs = 3\nseed = 1\n[rig.refine]\niterations = 2000\n",
    )
    .unwrap();
    let rid = submit(&url, &rig_file);
    wait_until(
        "the rig's first trial to fire",
        Duration::from_secs(120),
        || {
            let s = status(&url, &rid).unwrap();
            s["phase"] == "validate" && pulses(&log).len() > 200 + 5
        },
    );
    let t = Instant::now();
    let signalled = pulses(&log).len();
    assert_eq!(
        agent.terminate(Duration::from_secs(5)),
        Some(0),
        "rig agent exit code"
    );
    eprintln!("rig agent stopped in {:?}", t.elapsed());
    // The agent aborts before its next pulse: it does not finish the trial
    // (some 1800 pulses to go) inside its 5 s deadline. A few may land
    // between reading the log and the signal.
    let after = pulses(&log).len() - signalled;
    assert!(after <= 5, "{after} pulses fired after the SIGTERM");
    // Its own e-stop (the aborted job's) guarded its own pulses; leaving,
    // it cleared it, so the next agent works without --reset-estop (the
    // nemesis found a drained agent's successor failing its trials on it).
    assert!(
        !device_estopped(port),
        "the agent cleared its own e-stop before BYE"
    );
    assert_eq!(
        sim.terminate(Duration::from_secs(5)),
        Some(0),
        "rig-sim exit code"
    );
    // A client watching health (as gRPC load balancers do) sees the drain
    // as NOT_SERVING, and its open stream does not hold the exit back.
    let watch = health_watch(&url);
    let t = Instant::now();
    assert_eq!(
        coord.proc.terminate(Duration::from_secs(15)),
        Some(0),
        "coordinator exit code"
    );
    eprintln!("coordinator drained in {:?}", t.elapsed());
    let seen = watch.join().unwrap();
    assert_eq!(
        seen.first(),
        Some(&tonic_health::ServingStatus::Serving),
        "{seen:?}"
    );
    assert!(
        seen.contains(&tonic_health::ServingStatus::NotServing),
        "the watcher never saw the drain: {seen:?}"
    );
    let applied: u64 = redis
        .cli(&["HGET", &format!("twintune:campaign:{id}:counts"), "applied"])
        .parse()
        .unwrap();
    assert_eq!(history_evaluations(&redis, &id).len() as u64, applied);
    // The trial the agent was running is stored aborted, not half-applied
    // as done: a new coordinator finds it so (it stands by until the
    // drained one's lease lapses).
    let again = Coordinator::start(&redis, free_port(), &[]);
    wait_until_some(
        "the new coordinator to serve",
        Duration::from_secs(20),
        || status(&again.url(), &rid),
    );
    let trials = result(&again.url(), &rid)["rig"]["trial_log"].clone();
    let first = &trials[0];
    assert_eq!(first["phase"], "initial", "{trials}");
    assert_eq!(first["state"], "aborted", "{trials}");
    assert!(first["iterations_run"].as_u64().unwrap() > 0, "{first}");
}

/// Watches the coordinator's health on a thread of its own, from SERVING
/// until the stream ends: every status it was sent.
fn health_watch(url: &str) -> std::thread::JoinHandle<Vec<tonic_health::ServingStatus>> {
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let url = url.to_string();
    let (tx, rx) = std::sync::mpsc::channel();
    let h = std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            let ch = tonic::transport::Endpoint::from_shared(url)
                .unwrap()
                .connect()
                .await
                .unwrap();
            let mut stream = HealthClient::new(ch)
                .watch(HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .unwrap()
                .into_inner();
            let mut seen = Vec::new();
            while let Ok(Some(r)) = stream.message().await {
                let status = match r.status {
                    1 => tonic_health::ServingStatus::Serving,
                    2 => tonic_health::ServingStatus::NotServing,
                    _ => tonic_health::ServingStatus::Unknown,
                };
                if seen.is_empty() {
                    let _ = tx.send(());
                }
                seen.push(status);
            }
            seen
        })
    });
    rx.recv_timeout(Duration::from_secs(10))
        .expect("the health watch's first status");
    h
}

/// Asks a rig-sim directly, on a connection of its own, whether it is
/// e-stopped (fires one pulse when it is not).
fn device_estopped(port: u16) -> bool {
    use std::io::{BufRead, BufReader, Write};
    let s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut r = BufReader::new(s.try_clone().unwrap());
    (&s).write_all(b"HELLO 1\nFIRE 1\nBYE\n").unwrap();
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    line.clear();
    r.read_line(&mut line).unwrap();
    line.starts_with("ERR ESTOP")
}

#[test]
fn fault_a_flood_of_jobs_at_a_rig_is_refused_by_the_agents_own_limits() {
    use twintune_proto::pb;
    let rt = tokio::runtime::Runtime::new().unwrap();
    // A stand-in coordinator: the test pushes the jobs to the agent that
    // connects and reads everything it sends back.
    let (coord, mut peers) = rt.block_on(twintune_proto::fake_rig::start(std::future::pending()));
    let coord_port = coord.port();
    let dir = tempfile::tempdir().unwrap();
    let device = free_port();
    let log = dir.path().join("pulses.log");
    let _sim = rig_sim("examples/crystal.toml", device, &log);
    // The agent's limits: 100 V, 20 ms between pulses, 120 pulses a job.
    let _agent = Proc::spawn(
        "rig-agent",
        Command::new(twintune_bin()).args([
            "rig-agent",
            "--coordinator",
            &format!("http://127.0.0.1:{coord_port}"),
            "--rig-id",
            "flooded",
            "--device",
            &format!("tcp://127.0.0.1:{device}"),
            "--vmax",
            "100",
            "--min-interval-ms",
            "20",
            "--sleep-ms",
            "0",
            "--max-pulses",
            "120",
        ]),
    );
    let mut peer = rt
        .block_on(async { tokio::time::timeout(Duration::from_secs(30), peers.recv()).await })
        .expect("the agent connects")
        .unwrap();
    let reference =
        pb::ReferenceSpec::try_from(&twintune_control::ReferenceSpec::default()).unwrap();
    // Each trial an index of its own: an agent refuses one it already ran.
    let next_trial = std::sync::atomic::AtomicU64::new(0);
    let trial = |id: &str, iterations: u64, vmax: f64, kp: f64| pb::RigCommand {
        msg: Some(pb::rig_command::Msg::Job(pb::RigJob {
            lease_epoch: 0,
            lease_generation: String::new(),
            job_id: id.to_string(),
            campaign_id: "flood".into(),
            job: Some(pb::rig_job::Job::Trial(pb::TrialJob {
                params: {
                    let mut p = twintune_control::ControllerParams::paper_simulated()
                        .values()
                        .to_vec();
                    p[0] = kp;
                    p
                },
                reference: Some(reference.clone()),
                iterations,
                r#loop: Some(pb::LoopConfig {
                    e_min_um: 0.5,
                    vmax_volts: vmax,
                    integral_dt_s: 3.0,
                    ke: 20.0,
                    ku: 0.1,
                    kn: 2.0,
                    clear_integral_in_deadband: false,
                    restart_integral_from_zero: false,
                    settle_in_half_band: false,
                    no_overshoot_bracket: false,
                    // as a sender that predates laws: the paper's
                    law: String::new(),
                    still_um: 0.0,
                    drift_decay: 0.0,
                    drift_um_per_v2: 0.0,
                }),
                prune_above: None,
                trial_index: next_trial.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            })),
        })),
    };
    let collect = |id: &str, samples: u64| pb::RigCommand {
        msg: Some(pb::rig_command::Msg::Job(pb::RigJob {
            job_id: id.to_string(),
            campaign_id: "flood".into(),
            job: Some(pb::rig_job::Job::Collect(pb::CollectJob {
                samples,
                vmax_volts: 400.0,
                seed: 1,
                design: String::new(),
            })),
            lease_epoch: 0,
            lease_generation: String::new(),
        })),
    };
    let results = rt.block_on(async {
        let send = |c| peer.to_agent.send(Ok(c));
        send(pb::RigCommand {
            msg: Some(pb::rig_command::Msg::Welcome(pb::RigWelcome {
                coordinator_id: "fake".into(),
                heartbeat_ms: 1000,
            })),
        })
        .await
        .unwrap();
        // One legitimate job (a collection of 100 pulses asking for 400 V:
        // clamped to the agent's 100 V), then a flood while it runs.
        send(collect("c-ok", 100)).await.unwrap();
        for i in 0..30 {
            send(trial(&format!("t-{i}"), 100, 100.0, 5.0))
                .await
                .unwrap();
        }
        send(collect("c-more", 100)).await.unwrap();
        let mut results: Vec<pb::JobResult> = Vec::new();
        let want = 32;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        while results.len() < want {
            let m = tokio::time::timeout_at(deadline, peer.from_agent.recv())
                .await
                .expect("results within 60 s")
                .expect("agent connected");
            if let Some(pb::rig_message::Msg::Result(r)) = m.msg {
                results.push(r);
            }
        }
        // Now idle: jobs beyond the limits, each refused before the wire.
        let before = std::fs::read_to_string(&log)
            .unwrap_or_default()
            .lines()
            .count();
        send(trial("t-too-long", 121, 100.0, 5.0)).await.unwrap();
        send(trial("t-too-hot", 50, 400.0, 5.0)).await.unwrap();
        send(trial("t-nan", 50, 100.0, f64::NAN)).await.unwrap();
        send(collect("c-too-many", 121)).await.unwrap();
        while results.len() < want + 4 {
            let m = tokio::time::timeout_at(deadline, peer.from_agent.recv())
                .await
                .expect("refusals within 60 s")
                .expect("agent connected");
            if let Some(pb::rig_message::Msg::Result(r)) = m.msg {
                results.push(r);
            }
        }
        let after = std::fs::read_to_string(&log)
            .unwrap_or_default()
            .lines()
            .count();
        assert_eq!(after, before, "a refused job fires no pulse");
        results
    });
    let by_id = |id: &str| {
        results
            .iter()
            .find(|r| r.job_id == id)
            .unwrap_or_else(|| panic!("no result for {id}: {results:?}"))
    };
    assert_eq!(by_id("c-ok").error, "", "the first job runs");
    for i in 0..30 {
        let r = by_id(&format!("t-{i}"));
        assert!(r.error.contains("busy"), "t-{i}: {}", r.error);
    }
    assert!(by_id("c-more").error.contains("busy"));
    assert!(
        by_id("t-too-long").error.contains("at most 120"),
        "{}",
        by_id("t-too-long").error
    );
    assert!(
        by_id("t-too-hot").error.contains("100"),
        "{}",
        by_id("t-too-hot").error
    );
    assert!(!by_id("t-nan").error.is_empty());
    assert!(
        by_id("c-too-many").error.contains("at most 120"),
        "{}",
        by_id("c-too-many").error
    );

    let pulses = pulses(&log);
    assert_eq!(pulses.len(), 100, "only the one accepted job fired");
    assert!(
        pulses.iter().all(|(_, v)| v.abs() <= 100.0 + 1e-9),
        "clamped to 100 V"
    );
    // The agent spaces its commands 20 ms apart; the device stamps their
    // arrival, which network and scheduling jitter can move by a few ms
    // either way, but never bunch into a burst.
    let span = pulses.last().unwrap().0 - pulses[0].0;
    assert!(
        span >= 99 * 20 - 50,
        "100 pulses within {span} ms, limit 20 ms apart"
    );
    // One late arrival shortens one gap (seen: under a loaded machine a
    // single gap fell below 10 ms); a burst would bunch several pulses, so
    // every five consecutive pulses must span at least four intervals less
    // one interval of jitter.
    let tightest = pulses.windows(5).map(|w| w[4].0 - w[0].0).min().unwrap();
    assert!(
        tightest >= 3 * 20,
        "5 pulses within {tightest} ms, limit 20 ms apart"
    );
}

/// Fault: the store goes silent (its link black-holed) while a campaign of
/// one-candidate batches runs. What must hold: commits queue, and once 1024
/// wait no further batch is leased (a few already out may still come back),
/// so the coordinator's memory stays bounded; once the link heals the queue
/// drains and every evaluation is applied once.
#[test]
fn fault_a_silent_store_stops_leasing_at_1024_queued_commits_and_loses_nothing() {
    let redis = Redis::start();
    let link = Proxy::start(redis.port);
    let store = format!("redis://127.0.0.1:{}/", link.port);
    let mport = free_port();
    let coord = Coordinator::start_on(
        &store,
        free_port(),
        &[
            "--batch-size",
            "1",
            "--lease-ms",
            "120000",
            "--metrics",
            &format!("127.0.0.1:{mport}"),
        ],
    );
    let url = coord.url();
    let _w = worker(&url, "w");
    let dir = tempfile::tempdir().unwrap();
    let budget = 16 * 150;
    let id = submit(&url, &small_campaign(dir.path(), 16, 150));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&url, &id).is_some_and(|n| n >= 16)
    });
    link.blackhole();
    wait_until("1024 commits queued", Duration::from_secs(120), || {
        metric(mport, "twintune_unpersisted_commits") >= 1024.0
    });
    let leased = metric(mport, "twintune_batches_leased_total");
    let since = Instant::now();
    while since.elapsed() < Duration::from_secs(2) {
        assert_eq!(
            metric(mport, "twintune_batches_leased_total"),
            leased,
            "a batch was leased with 1024 commits waiting"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let queued = metric(mport, "twintune_unpersisted_commits");
    // the worker's credits: batches already out when the cap was reached
    assert!(queued <= 1024.0 + 8.0, "{queued} commits queued");
    let s = status(&url, &id).unwrap();
    assert!(
        s["state"] == "running" && s["evaluations"].as_u64().unwrap() < budget,
        "the cap must bite mid-run: {s}"
    );
    eprintln!("{queued} commits queued, {leased} batches leased, nothing more for 2 s");
    link.heal();
    wait_until("the queue to drain", Duration::from_secs(60), || {
        metric(mport, "twintune_unpersisted_commits") == 0.0
    });
    wait_done(&url, &id, Duration::from_secs(120));
    assert_each_evaluation_applied_once(&redis, &url, &id, budget);
}

//! Cross-process tests of the hardware phases: real redis-server,
//! coordinator, worker, `twintune rig-sim` devices (each with its own crystal
//! file and a pulse log) and `twintune rig-agent`s attached to them over TCP.
//! Needs `cargo build -p twintune` first (see twintune_tests::twintune_bin).

use std::path::Path;
use std::time::Duration;
use twintune_tests::*;

fn wait_state(url: &str, id: &str, state: &str, timeout: Duration) -> serde_json::Value {
    let mut last = serde_json::Value::Null;
    wait_until(&format!("campaign {id} to be {state}"), timeout, || {
        if let Some(s) = status(url, id) {
            let hit = s["state"] == state;
            assert!(
                hit || s["state"] == "running",
                "campaign {id} ended as {}: {}",
                s["state"],
                s["message"]
            );
            last = s;
            return hit;
        }
        false
    });
    last
}

fn rigs(url: &str) -> Vec<serde_json::Value> {
    let out = cli(url, &["rig", "list", "--json"]);
    assert!(
        out.status.success(),
        "rig list failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<serde_json::Value>(&out.stdout)
        .unwrap()
        .as_array()
        .unwrap()
        .clone()
}

fn rig<'a>(all: &'a [serde_json::Value], id: &str) -> &'a serde_json::Value {
    all.iter()
        .find(|r| r["rig_id"] == id)
        .unwrap_or_else(|| panic!("rig {id} not listed: {all:?}"))
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

#[test]
fn two_rigs_each_collect_train_optimise_and_refine_their_own_campaign() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "8"]);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let rig_a = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-a",
        &["--sleep-ms", "0"],
    );
    let rig_b = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal-b.toml",
        "rig-b",
        &["--sleep-ms", "0"],
    );
    let (log_a, log_b) = (rig_a.log.clone(), rig_b.log.clone());
    wait_until("both rigs to register", Duration::from_secs(20), || {
        let all = rigs(&url);
        all.len() == 2 && all.iter().all(|r| r["state"] == "idle")
    });
    let samples = 600;
    let a = submit(&url, &rig_campaign(dir.path(), "rig-a", samples, 100, 2));
    // rig-b's campaign runs the thermal law (the threshold law on the
    // reading less its learned drift): the workers' evaluations and the rig
    // agent's trials take it from the campaign's [loop]
    let b = submit(
        &url,
        &rig_campaign_with(
            dir.path(),
            "rig-b",
            samples,
            100,
            2,
            "method = \"bo\"\n[rig.confirm]\nrepeats = 1\nmax_repeats = 1\n[loop]\nlaw = \"thermal\"\n",
        ),
    );
    let sa = wait_state(&url, &a, "done", Duration::from_secs(300));
    let sb = wait_state(&url, &b, "done", Duration::from_secs(300));
    assert_eq!(sa["law"], "paper", "a campaign without [loop] law: {sa}");
    assert_eq!(sb["law"], "thermal", "{sb}");
    let (ra, rb) = (&sa["rig"], &sb["rig"]);
    for (r, id) in [(ra, "rig-a"), (rb, "rig-b")] {
        assert_eq!(r["rig_id"], id);
        assert_eq!(r["samples_collected"], samples);
        assert!(r["free_run_error_pct"].as_f64().unwrap().is_finite());
        assert_eq!(r["final_runs"], 1, "one confirmation re-run: {r}");
    }
    assert_ne!(
        ra["crystal"], rb["crystal"],
        "each rig reports its own crystal"
    );
    assert_ne!(ra["dataset_id"], rb["dataset_id"]);
    assert_ne!(ra["model_id"], rb["model_id"]);
    // The datasets are stored with the rig and crystal they came from.
    for r in [ra, rb] {
        let info = redis.cli(&[
            "HGET",
            &format!(
                "twintune:artifact:dataset:{}",
                r["dataset_id"].as_str().unwrap()
            ),
            "info",
        ]);
        let info: serde_json::Value = serde_json::from_str(&info).unwrap();
        assert_eq!(info["labels"]["rig"], r["rig_id"]);
        assert_eq!(info["labels"]["crystal"], r["crystal"]);
    }
    // Each device fired exactly its own campaign's pulses: the collection,
    // then one pulse per event of each of its 5 trials.
    for (log, res) in [(&log_a, result(&url, &a)), (&log_b, result(&url, &b))] {
        let fired = pulses(log);
        let trials = res["rig"]["trial_log"].as_array().unwrap();
        assert_eq!(res["rig"]["trials_done"], trials.len());
        let phases: Vec<(String, String)> = trials
            .iter()
            .map(|t| {
                (
                    t["phase"].as_str().unwrap().to_string(),
                    t["state"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        assert_rig_phases(&phases, "done", 2);
        // every pulse fired is one the trials counted, pruned ones included
        let events: u64 = trials.iter().map(|t| t["events"].as_u64().unwrap()).sum();
        assert_eq!(fired.len() as u64, samples + events);
        // the final cost is the mean of the final parameters' re-runs
        let fin = &res["rig"]["final_params"];
        let reruns: Vec<f64> = trials
            .iter()
            .filter(|t| t["phase"] == "confirm" && &t["params"] == fin)
            .map(|t| t["cost"].as_f64().unwrap())
            .collect();
        assert_eq!(reruns.len(), 1);
        assert_eq!(res["rig"]["final_cost"].as_f64(), Some(reruns[0]));
    }
    let all = rigs(&url);
    for id in ["rig-a", "rig-b"] {
        let r = rig(&all, id);
        assert_eq!(r["state"], "idle");
        assert!(!r["device_id"].as_str().unwrap().is_empty());
    }
}

#[test]
fn a_rig_campaign_prunes_confirms_interleaved_and_a_restart_mid_confirm_repeats_nothing() {
    let redis = Redis::start();
    let port = free_port();
    let args = ["--batch-size", "8"];
    let mut coord = Coordinator::start(&redis, port, &args);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    // 5 ms after each iteration: a trial of 100 lasts about half a second.
    let _sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal-b.toml",
        "rig-p",
        &["--sleep-ms", "5"],
    );
    // margin 0: a refinement trial stops as soon as it cannot beat the
    // incumbent; the Bo's first points, spread over +-10 % of Lambda, do not
    let campaign = rig_campaign_with(
        dir.path(),
        "rig-p",
        400,
        100,
        4,
        "method = \"bo\"\nprune_margin = 0.0\n[rig.confirm]\nrepeats = 2\nmax_repeats = 3\ncandidates = 2\n",
    );
    // a bound on the rig iterations: the trials plan 1300 at most (P[0],
    // the validation, 4 refinements, 2 x 3 confirmations and the check of
    // 100), so the collection's cap of 400 comes down to 300
    let text = std::fs::read_to_string(&campaign).unwrap();
    std::fs::write(
        &campaign,
        text.replace("[rig.collect]", "max_iterations = 1600\n[rig.collect]"),
    )
    .unwrap();
    let id = submit(&url, &campaign);
    let before = wait_until_value("a confirmation to finish", || {
        let r = result(&url, &id);
        let log = r["rig"]["trial_log"].as_array()?.clone();
        let done = log
            .iter()
            .filter(|t| t["phase"] == "confirm" && t["state"] == "done")
            .count();
        (done >= 1).then_some(log)
    });
    coord.proc.kill();
    coord = Coordinator::start(&redis, port, &args);
    let s = wait_state(&coord.url(), &id, "done", Duration::from_secs(300));
    let r = result(&coord.url(), &id);
    let trials = r["rig"]["trial_log"].as_array().unwrap().clone();
    // what was finished before the kill is stored as it was, never re-run
    for t in before.iter().filter(|t| t["state"] != "running") {
        assert_eq!(&trials[t["index"].as_u64().unwrap() as usize], t);
    }
    let refines: Vec<&serde_json::Value> =
        trials.iter().filter(|t| t["phase"] == "refine").collect();
    assert_eq!(refines.len(), 4);
    let pruned: Vec<&&serde_json::Value> =
        refines.iter().filter(|t| t["state"] == "pruned").collect();
    assert!(
        !pruned.is_empty(),
        "no refinement trial was pruned: {trials:?}"
    );
    for t in &pruned {
        assert!(
            t["iterations_run"].as_u64().unwrap() < 100,
            "a pruned trial stops early and keeps its partial trace: {t}"
        );
        assert!(t["cost"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(
        s["rig"]["time"]["pruned_trials"].as_u64(),
        Some(pruned.len() as u64)
    );
    // confirmations: two candidates, two rounds, a third only where the
    // first two leave them within one standard error, in turn; at most the
    // one on the rig at the kill aborted, none repeated
    let confirms: Vec<&serde_json::Value> =
        trials.iter().filter(|t| t["phase"] == "confirm").collect();
    let mut candidates: Vec<&serde_json::Value> = Vec::new();
    for c in &confirms {
        if !candidates.contains(&&c["params"]) {
            candidates.push(&c["params"]);
        }
    }
    assert!((1..=2).contains(&candidates.len()), "{confirms:?}");
    let rounds = confirms.len() / candidates.len();
    assert_eq!(confirms.len(), candidates.len() * rounds, "{confirms:?}");
    assert!((2..=3).contains(&rounds), "{confirms:?}");
    if candidates.len() == 2 {
        // mean and squared standard error of candidate k's finished re-runs
        // in the first two rounds
        let stats = |k: usize| {
            let x: Vec<f64> = confirms[..4]
                .iter()
                .skip(k)
                .step_by(2)
                .filter(|c| c["state"] == "done")
                .map(|c| c["cost"].as_f64().unwrap())
                .collect();
            let n = x.len() as f64;
            let mean = x.iter().sum::<f64>() / n;
            let var = if x.len() > 1 {
                x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
            } else {
                0.0
            };
            (mean, var / n)
        };
        let ((ma, va), (mb, vb)) = (stats(0), stats(1));
        let separated = (ma - mb).abs() > (va + vb).sqrt();
        assert_eq!(
            rounds == 2,
            separated,
            "a third round exactly when the first two do not separate the candidates: {confirms:?}"
        );
    } else {
        assert_eq!(rounds, 2, "one candidate: nothing to separate");
    }
    for (k, c) in confirms.iter().enumerate() {
        assert_eq!(
            &c["params"],
            candidates[k % candidates.len()],
            "interleaved: {confirms:?}"
        );
        assert_ne!(c["state"], "pruned", "confirmations are never pruned");
    }
    assert!(confirms.iter().filter(|c| c["state"] == "aborted").count() <= 1);
    for t in &pruned {
        assert!(
            !candidates.contains(&&t["params"]),
            "a pruned point is never confirmed"
        );
    }
    // the final cost is the mean of the final parameters' finished re-runs
    let fin = &r["rig"]["final_params"];
    let reruns: Vec<f64> = confirms
        .iter()
        .filter(|t| &t["params"] == fin && t["state"] == "done")
        .map(|t| t["cost"].as_f64().unwrap())
        .collect();
    assert!(!reruns.is_empty());
    let mean = reruns.iter().sum::<f64>() / reruns.len() as f64;
    let reported = r["rig"]["final_cost"].as_f64().unwrap();
    assert!(
        (reported - mean).abs() < 1e-6 * mean,
        "{reported} vs {mean}"
    );
    assert_eq!(r["rig"]["final_runs"].as_u64(), Some(reruns.len() as u64));
    // rig time: every collection pulse and trial iteration, partial ones too
    let time = &r["rig"]["time"];
    assert_eq!(time["collection_pulses"], 300);
    let iterations: u64 = trials
        .iter()
        .map(|t| t["iterations_run"].as_u64().unwrap())
        .sum();
    assert!(
        time["trial_iterations"].as_u64().unwrap() >= iterations,
        "{time} against {iterations} rows stored"
    );
    assert!(
        time["rig_iterations"].as_u64().unwrap() <= 1600,
        "within rig.max_iterations: {time}"
    );
    assert_eq!(s["phase"], "done");
}

#[test]
fn a_rig_agent_killed_mid_trial_leaves_an_aborted_trial_and_the_campaign_resumes() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "8"]);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    // 10 ms per iteration: a 400-iteration trial lasts about 4 s.
    let mut sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-k",
        &["--sleep-ms", "10"],
    );
    let log = sim.log.clone();
    let id = submit(&url, &rig_campaign(dir.path(), "rig-k", 300, 400, 1));
    wait_first_trial_firing(&url, &id, &log, 300);
    sim.agent.kill();
    let killed = unix_ms();
    let aborted = first_trial_aborted(&url, &id);
    assert_eq!(aborted["phase"], "initial");
    assert!(
        aborted["iterations_run"].as_u64().unwrap() > 0,
        "partial trace kept: {aborted}"
    );
    let stalled = pulses(&log).len();
    std::thread::sleep(Duration::from_millis(500));
    let fired = pulses(&log);
    assert_eq!(fired.len(), stalled, "no pulse while the agent is away");
    // A pulse already on the wire when the agent died may land a few ms later.
    assert!(
        fired.iter().all(|(t, _)| *t <= killed + 100),
        "pulse after the agent was killed"
    );
    let s = status(&url, &id).unwrap();
    assert_eq!(s["state"], "running", "the campaign waits for its rig: {s}");
    let _agent = rig_agent(&url, "rig-k", sim.port, &["--sleep-ms", "0"]);
    wait_state(&url, &id, "done", Duration::from_secs(120));
    assert_only_the_initial_trial_aborted(&url, &id);
}

/// Fault: the coordinator is SIGKILLed in the middle of a data collection.
/// What must hold: the collection goes on from the samples already stored
/// in Redis when a new coordinator starts, so the device fires only the
/// pulses still missing (plus at most the few whose samples were in flight
/// when it died), not the whole collection again; the dataset has exactly
/// the planned number of samples and the campaign finishes.
#[test]
fn a_coordinator_killed_mid_collection_resumes_it_from_the_stored_samples() {
    let redis = Redis::start();
    let port = free_port();
    let args = ["--batch-size", "8"];
    let mut coord = Coordinator::start(&redis, port, &args);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    // 5 ms after each pulse: the collection of 600 lasts a few seconds.
    let sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-c",
        &["--sleep-ms", "5"],
    );
    let log = sim.log.clone();
    let samples = 600u64;
    let id = submit(&url, &rig_campaign(dir.path(), "rig-c", samples, 100, 1));
    let at_kill = wait_until_value("200 samples collected", || {
        let s = status(&url, &id)?;
        let n = s["rig"]["samples_collected"].as_u64()?;
        (s["phase"] == "collect" && n >= 200).then_some(n)
    });
    coord.proc.kill();
    coord = Coordinator::start(&redis, port, &args);
    let s = wait_state(&coord.url(), &id, "done", Duration::from_secs(300));
    assert_eq!(s["rig"]["samples_collected"], samples, "{s}");
    let events: u64 = result(&url, &id)["rig"]["trial_log"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["events"].as_u64().unwrap())
        .sum();
    let collection_pulses = pulses(&log).len() as u64 - events;
    let lost = collection_pulses - samples;
    eprintln!("{at_kill} samples seen before the kill, {lost} pulses whose samples were lost");
    // Starting again from zero would have re-fired every one of the
    // `at_kill` samples seen before the kill.
    assert!(
        lost < 150 && lost < at_kill,
        "{collection_pulses} collection pulses for {samples} samples \
         ({at_kill} seen before the kill): the collection was not resumed"
    );
}

/// Fault: the link between a rig agent and the coordinator goes silent
/// mid-trial (no FIN, no RST: a partition). What must hold: the agent
/// notices within its keepalive (2 s ping + 3 s timeout) and fires no pulse
/// after that; the coordinator stores the trial as aborted; once the link
/// heals the agent reconnects and the campaign completes without running
/// the aborted trial again (abort_policy = skip).
#[test]
fn a_rig_agent_cut_off_mid_trial_fires_no_pulse_once_it_notices_and_nothing_is_repeated() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "8"]);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let link = Proxy::start(coord.port);
    let via = format!("http://127.0.0.1:{}", link.port);
    // 10 ms per iteration: a 1000-iteration trial lasts about 10 s.
    let sim = SimRig::start(
        &via,
        dir.path(),
        "examples/crystal.toml",
        "rig-c",
        &["--sleep-ms", "10"],
    );
    let log = sim.log.clone();
    let id = submit(&url, &rig_campaign(dir.path(), "rig-c", 300, 1000, 1));
    wait_first_trial_firing(&url, &id, &log, 300);
    link.blackhole();
    let cut = unix_ms();
    let aborted = first_trial_aborted(&url, &id);
    assert_eq!(aborted["phase"], "initial");
    // Noticed within the keepalive: 5 s, plus scheduling slack.
    let bound = cut + 5_000 + 1_000;
    wait_until(
        "the agent to notice the cut",
        Duration::from_secs(10),
        || unix_ms() > bound,
    );
    // Silent from the bound on, watched for 3 s more while the link stays
    // cut (the agent lives: only its session is gone).
    let watched = std::time::Instant::now();
    let mut last = 0;
    while watched.elapsed() < Duration::from_secs(3) {
        last = pulses(&log).last().unwrap().0;
        assert!(
            last <= bound,
            "a pulse {} ms after the cut (bound {} ms)",
            last - cut,
            bound - cut
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!("last pulse {} ms after the cut", last.saturating_sub(cut));
    link.heal();
    wait_state(&url, &id, "done", Duration::from_secs(240));
    assert_only_the_initial_trial_aborted(&url, &id);
}

/// Fault: the store goes silent (a black-holed link to redis-server) as the
/// collection ends, so training and optimisation run on and the first trial
/// is made with none of it stored; then the coordinator is SIGKILLed. What must
/// hold: the trial job is held back until its record is in the store (the
/// metrics say one job waits), the device fires nothing while it waits, and
/// after the restart every trial runs once, none aborted or repeated.
#[test]
fn a_trial_waits_for_its_record_in_the_store_so_a_stall_and_a_kill_repeat_nothing() {
    let redis = Redis::start();
    let link = Proxy::start(redis.port);
    let store = format!("redis://127.0.0.1:{}/", link.port);
    let (port, mport) = (free_port(), free_port());
    let metrics = format!("127.0.0.1:{mport}");
    let args = ["--batch-size", "8", "--metrics", &metrics];
    let mut coord = Coordinator::start_on(&store, port, &args);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-c",
        &["--cooling-ms", "0"],
    );
    let log = sim.log.clone();
    let samples = 300u64;
    let id = submit(&url, &rig_campaign(dir.path(), "rig-c", samples, 100, 1));
    wait_until("the collection to end", Duration::from_secs(120), || {
        pulses(&log).len() as u64 >= samples
    });
    link.blackhole();
    let fired_before = pulses(&log).len();
    // The coordinator goes on from memory up to the validation trial and
    // sends it no sooner than its record is in the store: the job waits for
    // its commit (`twintune_rig_jobs_awaiting_store` 1) or, once the
    // unreachable store has let the lease lapse by the coordinator's own
    // clock, is not even made (no hardware job without a sure lease).
    wait_until(
        "the validation trial held back for the store",
        Duration::from_secs(120),
        || status(&url, &id).is_some_and(|s| s["phase"] == "validate"),
    );
    let held = metric_sample(&scrape_metrics(mport), "twintune_rig_jobs_awaiting_store");
    assert!(held <= 1.0, "at most the one job waits: {held}");
    // What the old coordinator did here: send the trial at once; 100
    // iterations with no pacing fire within milliseconds. Give it ample time.
    let held_since = unix_ms();
    wait_until("two seconds of a held job", Duration::from_secs(5), || {
        unix_ms() > held_since + 2_000
    });
    assert_eq!(
        pulses(&log).len(),
        fired_before,
        "the device fired while the trial's record was not in the store"
    );
    coord.proc.kill();
    link.heal();
    coord = Coordinator::start_on(&store, port, &args);
    wait_state(&coord.url(), &id, "done", Duration::from_secs(300));
    let phases = trial_phases(&url, &id);
    assert_rig_phases(&phases, "done", 1);
    assert!(
        phases.iter().all(|(_, state)| state != "aborted"),
        "a trial was aborted: {phases:?}"
    );
}

/// `rig.refine.method = "sim_to_real"` across processes: each round a
/// worker trains the surrogate again on the collection and the trials'
/// traces, searches it, and the rig runs what it found.
#[test]
fn a_sim_to_real_campaign_trains_on_its_trials_traces_round_by_round() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "8"]);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let _sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-s",
        &["--cooling-ms", "0"],
    );
    let extra = "method = \"sim_to_real\"\nrounds = 2\nsearch_evaluations = 8\n[rig.confirm]\nrepeats = 1\nmax_repeats = 1\n";
    let file = rig_campaign_with(dir.path(), "rig-s", 300, 100, 2, extra);
    let id = submit(&url, &file);
    wait_state(&url, &id, "done", Duration::from_secs(300));
    assert_rig_phases(&trial_phases(&url, &id), "done", 2);
    let r = result(&url, &id);
    let rounds = r["rig"]["sim_to_real"]
        .as_array()
        .unwrap_or_else(|| panic!("no rounds reported: {r}"));
    assert_eq!(rounds.len(), 2, "{rounds:?}");
    let samples: Vec<u64> = rounds
        .iter()
        .map(|x| x["samples"].as_u64().unwrap())
        .collect();
    // the collection, then the fired iterations of P[0]'s and the
    // validation's traces; then the first round's trial's
    assert!(samples[0] > 300 && samples[1] > samples[0], "{samples:?}");
    for x in rounds {
        assert_eq!(x["candidates"], 1, "{x}");
        assert!(
            x["predicted_cost"].as_f64().is_some_and(f64::is_finite),
            "{x}"
        );
    }
    assert_eq!(
        r["rig"]["samples_collected"], 300,
        "the model of Table 1 stays the collection's"
    );
}

/// Fault: redis-server stopped (SIGKILL; its append-only file keeps what it
/// acknowledged) for 10 s in the middle of a collection. What must hold:
/// once commits have failed for 1 s (`STORE_DOWN_STOPS_COLLECTION`, seen on
/// the rig session's next 200 ms poll) the collection stops, so no pulse is
/// fired later than 3 s into the outage until the store is back; then it
/// resumes from the samples it had and completes, nothing collected lost
/// (only the pulses in flight when it stopped are fired again).
#[test]
fn a_store_outage_stops_the_collection_until_the_store_is_back() {
    let dir = tempfile::tempdir().unwrap();
    let mut redis = Redis::start_aof(dir.path());
    let mport = free_port();
    let metrics = format!("127.0.0.1:{mport}");
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &["--batch-size", "8", "--metrics", &metrics],
    );
    let url = coord.url();
    let _w = worker(&url, "w1");
    // 5 ms after each pulse: the 2000 pulses would take 10 s and more.
    let sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-o",
        &["--cooling-ms", "5"],
    );
    let log = sim.log.clone();
    let samples = 2000u64;
    let id = submit(&url, &rig_campaign(dir.path(), "rig-o", samples, 100, 1));
    wait_until("200 collection pulses", Duration::from_secs(120), || {
        pulses(&log).len() >= 200
    });
    redis.kill();
    let stopped = unix_ms();
    wait_until(
        "the collection to be stopped",
        Duration::from_secs(10),
        || {
            metric_sample(
                &scrape_metrics(mport),
                "twintune_collections_stopped_for_store_total",
            ) >= 1.0
        },
    );
    let bound = stopped + 3_000;
    wait_until("ten seconds of outage", Duration::from_secs(15), || {
        unix_ms() > stopped + 10_000
    });
    let fired = pulses(&log);
    let late = fired.iter().filter(|(t, _)| *t > bound).count();
    let last = fired.last().map_or(0, |p| p.0);
    assert_eq!(
        late,
        0,
        "{late} pulses more than 3 s into the outage, the last {} ms after it began",
        last.saturating_sub(stopped)
    );
    eprintln!(
        "{} pulses before the outage stopped the collection, the last {} ms into it",
        fired.len(),
        last.saturating_sub(stopped)
    );
    redis.restart();
    let s = wait_state(&url, &id, "done", Duration::from_secs(300));
    assert_eq!(s["rig"]["samples_collected"], samples, "{s}");
    let events: u64 = result(&url, &id)["rig"]["trial_log"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["events"].as_u64().unwrap_or(0))
        .sum();
    let again = pulses(&log).len() as u64 - events - samples;
    assert!(
        again < 150,
        "{again} collection pulses beyond the {samples} samples: more than those in flight"
    );
}

#[test]
fn a_rig_below_the_campaigns_voltage_never_sees_a_pulse_above_its_limit() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &[]);
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-v",
        &["--sleep-ms", "0", "--vmax", "150"],
    );
    let log = sim.log.clone();
    let id = submit(&url, &rig_campaign(dir.path(), "rig-v", 200, 50, 1));
    let s = wait_state(&url, &id, "failed", Duration::from_secs(240));
    assert!(
        s["message"].as_str().unwrap().contains("limit of 150 V"),
        "{s}"
    );
    let fired = pulses(&log);
    assert_eq!(
        fired.len(),
        200,
        "the collection ran, clamped; no trial did"
    );
    assert!(fired.iter().all(|(_, v)| v.abs() <= 150.0 + 1e-9));
}

/// Polls `f` until it gives a value (60 s at most).
fn wait_until_value<T>(what: &str, f: impl FnMut() -> Option<T>) -> T {
    wait_until_some(what, Duration::from_secs(60), f)
}

/// Waits until the campaign is validating on the rig and its first trial
/// has fired past the `samples` of the collection.
fn wait_first_trial_firing(url: &str, id: &str, log: &Path, samples: usize) {
    wait_until(
        "the first trial to fire pulses",
        Duration::from_secs(240),
        || {
            let s = status(url, id).unwrap();
            assert_eq!(s["state"], "running", "{s}");
            s["phase"] == "validate" && pulses(log).len() > samples + 5
        },
    );
}

/// The first trial of the campaign once it is stored as aborted.
fn first_trial_aborted(url: &str, id: &str) -> serde_json::Value {
    wait_until_value("the trial to be stored as aborted", || {
        let r = result(url, id);
        let t = r["rig"]["trial_log"].as_array()?.first()?.clone();
        (t["state"] == "aborted").then_some(t)
    })
}

/// The campaign's trials once it is done: the initial one aborted and, under
/// abort_policy = skip, not run again; the others done.
fn assert_only_the_initial_trial_aborted(url: &str, id: &str) {
    assert_rig_phases(&trial_phases(url, id), "aborted", 1);
}

/// The trials of a campaign with `refines` refinement trials and one
/// confirmation re-run per candidate: the initial one in `initial_state`,
/// validate, the refinements (done or pruned), one or two confirmations
/// (the refined best and the simulated optimum, one when refinement kept
/// the optimum), the check; nothing repeated.
fn assert_rig_phases(phases: &[(String, String)], initial_state: &str, refines: usize) {
    let p: Vec<(&str, &str)> = phases
        .iter()
        .map(|(p, s)| (p.as_str(), s.as_str()))
        .collect();
    let confirms = p.len().saturating_sub(3 + refines);
    assert!((1..=2).contains(&confirms), "{p:?}");
    assert_eq!(p[0], ("initial", initial_state), "{p:?}");
    assert_eq!(p[1], ("validate", "done"), "{p:?}");
    for r in &p[2..2 + refines] {
        assert!(
            r.0 == "refine" && (r.1 == "done" || r.1 == "pruned"),
            "{p:?}"
        );
    }
    for c in &p[2 + refines..2 + refines + confirms] {
        assert_eq!(
            *c,
            ("confirm", "done"),
            "confirmations are never pruned: {p:?}"
        );
    }
    assert_eq!(p[p.len() - 1], ("check", "done"), "{p:?}");
}

/// (phase, state) of every trial of the campaign, in order.
fn trial_phases(url: &str, id: &str) -> Vec<(String, String)> {
    result(url, id)["rig"]["trial_log"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t["phase"].as_str().unwrap().to_string(),
                t["state"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

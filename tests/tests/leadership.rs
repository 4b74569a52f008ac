//! One active coordinator and a standby on one Redis; a store that comes
//! back with less, refuses a commit for good, or is away at shutdown.
//! Real processes: redis-server, two coordinators, a worker.
//! Needs `cargo build -p twintune` first (see twintune_tests::twintune_bin).

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use twintune_tests::*;

/// A short lease so the takeover is quick to test; the defaults (5 s / 1 s)
/// take over within about 6 s.
const LEADER: [&str; 4] = ["--leader-lease-ms", "2000", "--leader-renew-ms", "400"];

fn args(metrics: &str) -> Vec<&str> {
    let mut a = vec![
        "--batch-size",
        "3",
        "--lease-ms",
        "2000",
        "--metrics",
        metrics,
    ];
    a.extend(LEADER);
    a
}

/// grpc.health.v1 of the whole server: SERVING (1), NOT_SERVING (2), or
/// `None` when it cannot be asked.
fn health(url: &str) -> Option<i32> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let ch = tonic::transport::Endpoint::from_shared(url.to_string())
            .ok()?
            .connect_timeout(Duration::from_secs(2))
            .connect()
            .await
            .ok()?;
        let r = tonic_health::pb::health_client::HealthClient::new(ch)
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .ok()?;
        Some(r.into_inner().status)
    })
}

const SERVING: Option<i32> = Some(1);
const NOT_SERVING: Option<i32> = Some(2);

fn evaluations(url: &str, id: &str) -> Option<u64> {
    status(url, id).and_then(|s| s["evaluations"].as_u64())
}

/// Every evaluation of the campaign in the history exactly once, and as
/// many as it counts.
fn assert_applied_once(redis: &Redis, id: &str, n: u64) {
    let key = format!("twintune:campaign:{id}:history");
    assert_eq!(redis.cli(&["XLEN", &key]), n.to_string(), "history length");
    let applied = redis.cli(&["HGET", &format!("twintune:campaign:{id}:counts"), "applied"]);
    assert_eq!(applied, n.to_string(), "applied count");
}

/// The result as the CLI prints it, without timing fields.
fn outcome(url: &str, id: &str) -> serde_json::Value {
    let r = result(url, id);
    serde_json::json!({ "overall": r["overall"], "optimizers": r["optimizers"] })
}

/// Long closed loops, so the run lasts long enough to be cut into.
fn campaign(dir: &Path) -> std::path::PathBuf {
    let p = small_campaign(dir, 6, 30);
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("iterations = 100", "iterations = 2000");
    std::fs::write(&p, text).unwrap();
    p
}

fn pair(url_a: &str, url_b: &str) -> String {
    format!("{url_a},{url_b}")
}

#[test]
fn a_standby_takes_over_within_seconds_of_the_actives_kill_and_ends_where_an_undisturbed_run_does()
{
    let dir = tempfile::tempdir().unwrap();
    let file = campaign(dir.path());
    let m = format!("127.0.0.1:{}", free_port());
    let calm = {
        let redis = Redis::start();
        let coord = Coordinator::start(&redis, free_port(), &args(&m));
        let _w = worker(&coord.url(), "w");
        let id = submit(&coord.url(), &file);
        wait_done(&coord.url(), &id, Duration::from_secs(120));
        outcome(&coord.url(), &id)
    };

    let redis = Redis::start();
    let (ma, mb) = (free_port(), free_port());
    let mut a = Coordinator::start(&redis, free_port(), &args(&format!("127.0.0.1:{ma}")));
    wait_until(
        "the first coordinator to serve",
        Duration::from_secs(20),
        || health(&a.url()) == SERVING,
    );
    let b = Coordinator::start(&redis, free_port(), &args(&format!("127.0.0.1:{mb}")));
    wait_until(
        "the standby to answer health",
        Duration::from_secs(20),
        || health(&b.url()).is_some(),
    );
    assert_eq!(
        health(&b.url()),
        NOT_SERVING,
        "a second coordinator must stand by"
    );
    assert_eq!(metric_sample(&scrape_metrics(mb), "twintune_leader"), 0.0);
    assert_eq!(metric_sample(&scrape_metrics(ma), "twintune_leader"), 1.0);
    let refused = cli(&b.url(), &["campaign", "list"]);
    assert!(!refused.status.success());
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("standby"), "{err}");

    let _w = worker(&pair(&a.url(), &b.url()), "w");
    let id = submit(&a.url(), &file);
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&a.url(), &id).is_some_and(|n| n >= 6)
    });
    let s = status(&a.url(), &id).unwrap();
    assert_eq!(s["state"], "running", "the kill must land mid-run: {s}");
    assert!(s["evaluations"].as_u64().unwrap() < 180, "{s}");
    a.proc.kill();
    let killed = Instant::now();
    wait_until("the standby to take over", Duration::from_secs(20), || {
        health(&b.url()) == SERVING
    });
    let takeover = killed.elapsed();
    eprintln!(
        "the standby served {:.1} s after the kill",
        takeover.as_secs_f64()
    );
    assert!(
        takeover < Duration::from_secs(10),
        "took over after {takeover:?}"
    );
    let done = wait_done(&b.url(), &id, Duration::from_secs(120));
    assert_applied_once(&redis, &id, done["evaluations"].as_u64().unwrap());
    assert_eq!(
        outcome(&b.url(), &id),
        calm,
        "a takeover must end where the undisturbed run did"
    );
}

#[test]
fn a_paused_active_is_fenced_when_it_wakes_and_steps_down() {
    let redis = Redis::start();
    let dir = tempfile::tempdir().unwrap();
    let ma = free_port();
    let mut a = Coordinator::start(&redis, free_port(), &args(&format!("127.0.0.1:{ma}")));
    wait_until(
        "the first coordinator to serve",
        Duration::from_secs(20),
        || health(&a.url()) == SERVING,
    );
    let b = Coordinator::start(
        &redis,
        free_port(),
        &args(&format!("127.0.0.1:{}", free_port())),
    );
    let _w = worker(&pair(&a.url(), &b.url()), "w");
    let id = submit(&a.url(), &campaign(dir.path()));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&a.url(), &id).is_some_and(|n| n >= 6)
    });
    let epoch_a = metric_sample(&scrape_metrics(ma), "twintune_leader_epoch");
    // Frozen past its lease (2 s): the standby takes over and goes on.
    a.proc.signal("STOP");
    wait_until("the standby to take over", Duration::from_secs(20), || {
        health(&b.url()) == SERVING
    });
    let at = wait_until_some(&b.url(), &id);
    wait_until(
        "the new active to make progress",
        Duration::from_secs(60),
        || evaluations(&b.url(), &id).is_some_and(|n| n >= at + 3),
    );
    let writes_before = redis.cli(&["GET", "twintune:writes"]);
    // Woken: it still believes it leads until its renewal or its next
    // commit is refused; then it steps down and exits non-zero.
    a.proc.signal("CONT");
    let mut code = None;
    wait_until(
        "the old active to step down",
        Duration::from_secs(20),
        || {
            code = a.proc.exited();
            code.is_some()
        },
    );
    assert_ne!(code.unwrap(), Some(0), "stepping down is an error exit");
    assert_eq!(
        redis.cli(&["GET", "twintune:epoch"]),
        format!("{}", epoch_a as u64 + 1)
    );
    let done = wait_done(&b.url(), &id, Duration::from_secs(120));
    assert_eq!(done["state"], "done");
    assert_applied_once(&redis, &id, 180);
    let writes_after: u64 = redis.cli(&["GET", "twintune:writes"]).parse().unwrap();
    assert!(writes_after > writes_before.parse::<u64>().unwrap());
}

/// The campaign's evaluations as the given coordinator reports them, once
/// it answers.
fn wait_until_some(url: &str, id: &str) -> u64 {
    let mut n = 0;
    wait_until(
        "the coordinator to report the campaign",
        Duration::from_secs(20),
        || evaluations(url, id).map(|e| n = e).is_some(),
    );
    n
}

#[test]
fn a_store_restarted_empty_stops_the_coordinator_and_it_says_what_it_found() {
    let mut redis = Redis::start();
    let m = free_port();
    let mut coord = Coordinator::start(&redis, free_port(), &args(&format!("127.0.0.1:{m}")));
    let _w = worker(&coord.url(), "w");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &campaign(dir.path()));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&coord.url(), &id).is_some_and(|n| n >= 3)
    });
    // No persistence: it comes back with nothing.
    redis.restart();
    wait_until(
        "the coordinator to stop serving",
        Duration::from_secs(20),
        || health(&coord.url()) == NOT_SERVING,
    );
    let out = cli(&coord.url(), &["campaign", "status", &id]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("lost writes") && err.contains("restarted empty"),
        "{err}"
    );
    assert_eq!(metric_sample(&scrape_metrics(m), "twintune_halted"), 1.0);
    // Nothing written on top of the hole.
    assert_eq!(
        redis.cli(&["KEYS", &format!("twintune:campaign:{id}*")]),
        ""
    );
    // It exits non-zero on SIGTERM, naming the campaign it could not persist.
    assert_eq!(coord.proc.terminate(Duration::from_secs(20)), Some(1));
}

#[test]
fn a_store_restored_from_an_older_snapshot_stops_the_coordinator() {
    let data = tempfile::tempdir().unwrap();
    let port = free_port();
    let start = || {
        let p = Proc::spawn(
            "redis-server",
            Command::new("redis-server").args([
                "--port",
                &port.to_string(),
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                data.path().to_str().unwrap(),
            ]),
        );
        wait_until("redis-server", Duration::from_secs(10), || {
            std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
        });
        p
    };
    let redis_cli = |a: &[&str]| {
        let out = Command::new("redis-cli")
            .args(["-p", &port.to_string()])
            .args(a)
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    };
    let mut redis = start();
    let url = format!("redis://127.0.0.1:{port}/");
    let coord = Coordinator::start_on(&url, free_port(), &LEADER);
    let _w = worker(&coord.url(), "w");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &campaign(dir.path()));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&coord.url(), &id).is_some_and(|n| n >= 3)
    });
    assert_eq!(redis_cli(&["SAVE"]), "OK");
    // Read after the SAVE: the snapshot holds at most this many (a write
    // may land between the two commands).
    let saved: u64 = redis_cli(&["GET", "twintune:writes"]).parse().unwrap();
    wait_until("writes after the snapshot", Duration::from_secs(60), || {
        redis_cli(&["GET", "twintune:writes"])
            .parse::<u64>()
            .unwrap_or(0)
            >= saved + 3
    });
    redis.kill();
    redis = start();
    let loaded: u64 = redis_cli(&["GET", "twintune:writes"]).parse().unwrap();
    assert!(
        loaded <= saved,
        "the snapshot loaded: {loaded} writes, {saved} at the SAVE"
    );
    wait_until(
        "the coordinator to stop serving",
        Duration::from_secs(20),
        || health(&coord.url()) == NOT_SERVING,
    );
    let out = cli(&coord.url(), &["campaign", "status", &id]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("older snapshot"), "{err}");
    assert_eq!(
        redis_cli(&["GET", "twintune:writes"]),
        loaded.to_string(),
        "wrote on the old snapshot"
    );
    drop(redis);
}

#[test]
fn a_commit_the_store_refuses_for_good_fails_its_campaign_and_turns_health_not_serving() {
    let redis = Redis::start();
    let user = |rules: &[&str]| {
        let mut a = vec!["ACL", "SETUSER", "tt"];
        a.extend(rules);
        assert_eq!(redis.cli(&a), "OK");
    };
    user(&["on", ">pw-for-the-test", "~twintune:*", "+@all"]);
    let url = format!("redis://tt:pw-for-the-test@127.0.0.1:{}/", redis.port);
    let m = free_port();
    let mut extra = vec!["--metrics".to_string(), format!("127.0.0.1:{m}")];
    extra.extend(LEADER.iter().map(|s| s.to_string()));
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let coord = Coordinator::start_on(&url, free_port(), &extra);
    let _w = worker(&coord.url(), "w");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &campaign(dir.path()));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&coord.url(), &id).is_some_and(|n| n >= 3)
    });
    assert_eq!(health(&coord.url()), SERVING);
    // An ACL change takes the script commands away: every commit from now
    // on is refused for good.
    user(&["-evalsha", "-eval"]);
    let mut last = serde_json::Value::Null;
    wait_until("the campaign to fail", Duration::from_secs(30), || {
        last = status(&coord.url(), &id).unwrap_or_default();
        last["state"] == "failed"
    });
    let msg = last["message"].as_str().unwrap_or_default().to_lowercase();
    assert!(msg.contains("refused") && msg.contains("noperm"), "{last}");
    assert_eq!(health(&coord.url()), NOT_SERVING);
    let text = scrape_metrics(m);
    assert!(
        metric_sample(&text, "twintune_store_refused_commits_total") >= 1.0,
        "{text}"
    );
    // The queue is not blocked behind the refused commit.
    wait_until("the queue to empty", Duration::from_secs(20), || {
        metric_sample(&scrape_metrics(m), "twintune_unpersisted_commits") == 0.0
    });
}

/// A coordinator whose log goes to a file, for the tests that read what it
/// said; killed on drop.
struct Logged {
    child: Option<std::process::Child>,
    log: std::path::PathBuf,
    port: u16,
}

impl Logged {
    fn start(redis_url: &str, extra: &[&str], log: std::path::PathBuf) -> Logged {
        let port = free_port();
        let child = Command::new(twintune_bin())
            .args([
                "coordinator",
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--redis",
                redis_url,
            ])
            .args(extra)
            .env("NO_COLOR", "1")
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        wait_until("the coordinator to listen", Duration::from_secs(20), || {
            std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
        });
        Logged {
            child: Some(child),
            log,
            port,
        }
    }

    fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGTERM; the exit code, if it exits within `timeout`.
    fn terminate(&mut self, timeout: Duration) -> Option<Option<i32>> {
        let mut c = self.child.take()?;
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let deadline = Instant::now() + timeout;
        let mut code = None;
        wait_until(
            "the coordinator to exit",
            timeout + Duration::from_secs(1),
            || {
                if let Ok(Some(s)) = c.try_wait() {
                    code = Some(s.code());
                }
                code.is_some() || Instant::now() > deadline
            },
        );
        if code.is_none() {
            let _ = c.kill();
            let _ = c.wait();
        }
        code
    }
}

impl Drop for Logged {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn sigterm_with_the_store_away_exits_within_its_deadline_naming_what_was_not_persisted() {
    let mut redis = Redis::start();
    let m = free_port();
    let logs = tempfile::tempdir().unwrap();
    let mut coord = Logged::start(
        &redis.url(),
        &args(&format!("127.0.0.1:{m}")),
        logs.path().join("c.log"),
    );
    let _w = worker(&coord.url(), "w");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &campaign(dir.path()));
    wait_until("some evaluations", Duration::from_secs(60), || {
        evaluations(&coord.url(), &id).is_some_and(|n| n >= 3)
    });
    redis.kill();
    wait_until("commits to queue up", Duration::from_secs(30), || {
        metric_sample(&scrape_metrics(m), "twintune_unpersisted_commits") > 0.0
    });
    let t = Instant::now();
    // The batch lease (2 s) plus the store deadline (10 s), and a margin.
    let code = coord.terminate(Duration::from_secs(16));
    let took = t.elapsed();
    eprintln!("exited {code:?} {:.1} s after SIGTERM", took.as_secs_f64());
    assert!(code.is_some(), "no exit within 16 s of SIGTERM");
    assert_eq!(
        code.unwrap(),
        Some(1),
        "a drain that could not persist must not exit 0"
    );
    let log = coord.log();
    assert!(
        log.contains("not persisted") && log.contains(&id),
        "the exit must name the campaign: {log}"
    );
}

#[test]
fn a_lease_below_a_second_or_not_above_its_renewal_is_refused_at_start_naming_the_flag() {
    for (flags, named) in [
        (
            ["--leader-lease-ms", "500", "--leader-renew-ms", "100"],
            "--leader-lease-ms",
        ),
        (
            ["--leader-lease-ms", "2000", "--leader-renew-ms", "2000"],
            "--leader-renew-ms",
        ),
        (
            ["--leader-lease-ms", "2000", "--leader-renew-ms", "0"],
            "--leader-renew-ms",
        ),
    ] {
        let out = Command::new(twintune_bin())
            .args([
                "coordinator",
                "--listen",
                &format!("127.0.0.1:{}", free_port()),
            ])
            .args(["--redis", "redis://127.0.0.1:1/"])
            .args(flags)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {err}");
        assert!(err.contains(named), "{flags:?}: {err}");
    }
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

/// A rig trial running when the active coordinator is SIGKILLed: the agent
/// stops firing at once (its session is gone), the standby takes over,
/// stores that trial as aborted (its record was in the store before it was
/// sent) and, under `abort_policy = "skip"`, never runs it again; the agent
/// moves to the standby by its address list and the campaign finishes there.
#[test]
fn a_rig_trial_running_at_the_actives_kill_is_aborted_by_the_standby_and_never_run_again() {
    let redis = Redis::start();
    let mut a = Coordinator::start(&redis, free_port(), &LEADER);
    wait_until(
        "the first coordinator to serve",
        Duration::from_secs(20),
        || health(&a.url()) == SERVING,
    );
    let b = Coordinator::start(&redis, free_port(), &LEADER);
    wait_until(
        "the standby to answer health",
        Duration::from_secs(20),
        || health(&b.url()).is_some(),
    );
    let both = pair(&a.url(), &b.url());
    let _w = worker(&both, "w");
    let dir = tempfile::tempdir().unwrap();
    // 10 ms per iteration: a 600-iteration trial lasts about 6 s.
    let sim = SimRig::start(
        &both,
        dir.path(),
        "examples/crystal.toml",
        "rig-t",
        &["--cooling-ms", "10"],
    );
    let log = sim.log.clone();
    let id = submit(&a.url(), &rig_campaign(dir.path(), "rig-t", 300, 600, 1));
    wait_until("the first trial to fire", Duration::from_secs(240), || {
        let s = status(&a.url(), &id).unwrap();
        assert_eq!(s["state"], "running", "{s}");
        s["phase"] == "validate" && pulses(&log).len() > 300 + 5
    });
    a.proc.kill();
    let killed = unix_ms();
    wait_until("the standby to serve", Duration::from_secs(15), || {
        health(&b.url()) == SERVING
    });
    let serving = unix_ms();
    let fired: Vec<u64> = pulses(&log).into_iter().map(|(t, _)| t).collect();
    assert!(
        fired.iter().all(|&t| t <= killed + 100 || t >= serving),
        "a pulse while no coordinator served: killed at {killed}, the standby served at {serving}, pulses {:?}",
        fired.iter().filter(|&&t| t > killed).collect::<Vec<_>>()
    );
    let s = wait_done(&b.url(), &id, Duration::from_secs(240));
    assert_eq!(s["state"], "done", "{s}");
    let trials = result(&b.url(), &id)["rig"]["trial_log"].clone();
    let initial: Vec<&serde_json::Value> = trials
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["phase"] == "initial")
        .collect();
    assert_eq!(initial.len(), 1, "P[0] is never run again: {trials}");
    assert_eq!(initial[0]["state"], "aborted", "{}", initial[0]);
    assert!(
        initial[0]["message"]
            .as_str()
            .unwrap()
            .contains("restarted mid-trial"),
        "{}",
        initial[0]
    );
    let aborted = trials
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["state"] == "aborted")
        .count();
    assert_eq!(aborted, 1, "only the trial cut by the kill: {trials}");
}

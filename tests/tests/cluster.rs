//! Cross-process tests: real redis-server, coordinator and workers.
//! Needs `cargo build -p twintune` first (see twintune_tests::twintune_bin).

use std::time::Duration;
use twintune_tests::*;

/// A CLI call's stdout, after asserting it succeeded.
fn ok(o: std::process::Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

/// A small campaign on stored model `id` instead of a crystal, `extra`
/// appended (tables of its own).
fn model_campaign(
    dir: &std::path::Path,
    chains: u32,
    budget: u64,
    id: &str,
    extra: &str,
) -> std::path::PathBuf {
    let campaign = small_campaign(dir, chains, budget);
    let text = std::fs::read_to_string(&campaign).unwrap();
    let crystal_line = text.lines().find(|l| l.starts_with("crystal = ")).unwrap();
    let text = text.replace(crystal_line, &format!("model = \"{}\"", id.trim()));
    std::fs::write(&campaign, format!("{text}{extra}")).unwrap();
    campaign
}

/// `campaign result --json` of `cid`.
fn campaign_result(url: &str, cid: &str) -> serde_json::Value {
    serde_json::from_str(&ok(cli(url, &["campaign", "result", cid, "--json"]))).unwrap()
}

fn field(v: &serde_json::Value, name: &str) -> u64 {
    v[name]
        .as_u64()
        .unwrap_or_else(|| panic!("status lacks {name}: {v}"))
}

fn history_len(redis: &Redis, id: &str) -> u64 {
    redis
        .cli(&["XLEN", &format!("twintune:campaign:{id}:history")])
        .parse()
        .unwrap()
}

#[test]
fn campaign_runs_from_submit_to_result_on_two_workers() {
    let redis = Redis::start();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &["--batch-size", "4", "--lease-ms", "5000"],
    );
    let _w1 = worker(&coord.url(), "w1");
    let _w2 = worker(&coord.url(), "w2");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &small_campaign(dir.path(), 4, 10));
    let s = wait_done(&coord.url(), &id, Duration::from_secs(60));
    assert_eq!(field(&s, "evaluations"), 40);
    assert_eq!(field(&s, "budget"), 40);
    assert_eq!(history_len(&redis, &id), 40);
    let out = cli(&coord.url(), &["campaign", "result", &id, "--json"]);
    assert!(out.status.success());
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["optimizers"].as_array().unwrap().len(), 4);
    assert!(r["overall"]["best_cost"].as_f64().unwrap().is_finite());
    assert_eq!(r["overall"]["best_params"].as_object().unwrap().len(), 8);
}

#[test]
fn invalid_campaign_is_refused_with_its_field_and_exit_code_2() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &[]);
    let dir = tempfile::tempdir().unwrap();
    let p = small_campaign(dir.path(), 2, 5);
    let text = std::fs::read_to_string(&p).unwrap() + "[bounds]\nkp_c = [5.0, 1.0]\n";
    std::fs::write(&p, text).unwrap();
    let out = cli(&coord.url(), &["campaign", "submit", p.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("bounds"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(redis.cli(&["KEYS", "twintune:campaign:*"]), "");
}

#[test]
fn killed_worker_loses_nothing_and_nothing_is_counted_twice() {
    let redis = Redis::start();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &["--batch-size", "2", "--lease-ms", "1000"],
    );
    let mut w1 = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &slow_campaign(dir.path(), 4, 100));
    wait_until("some evaluations", Duration::from_secs(30), || {
        status(&coord.url(), &id).is_some_and(|s| field(&s, "evaluations") >= 4)
    });
    let s = status(&coord.url(), &id).unwrap();
    assert!(
        s["state"] == "running" && field(&s, "evaluations") < 400,
        "the kill must land mid-run: {s}"
    );
    w1.kill();
    let _w2 = worker(&coord.url(), "w2");
    let s = wait_done(&coord.url(), &id, Duration::from_secs(120));
    assert_eq!(field(&s, "evaluations"), 400);
    assert_eq!(history_len(&redis, &id), 400);
}

#[test]
fn killed_coordinator_resumes_from_redis_and_applies_every_result_once() {
    let redis = Redis::start();
    let port = free_port();
    let mut coord = Coordinator::start(&redis, port, &["--batch-size", "2", "--lease-ms", "2000"]);
    let _w = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &slow_campaign(dir.path(), 3, 100));
    wait_until("some evaluations", Duration::from_secs(30), || {
        status(&coord.url(), &id).is_some_and(|s| field(&s, "evaluations") >= 6)
    });
    let s = status(&coord.url(), &id).unwrap();
    assert!(
        s["state"] == "running" && field(&s, "evaluations") < 300,
        "the kill must land mid-run: {s}"
    );
    coord.proc.kill();
    let coord = Coordinator::start(&redis, port, &["--batch-size", "2", "--lease-ms", "2000"]);
    let s = wait_done(&coord.url(), &id, Duration::from_secs(120));
    assert_eq!(field(&s, "evaluations"), 300);
    assert_eq!(history_len(&redis, &id), 300);
}

#[test]
fn sigterm_drains_and_exits_cleanly() {
    let redis = Redis::start();
    let mut coord = Coordinator::start(&redis, free_port(), &["--lease-ms", "2000"]);
    let _w = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&coord.url(), &small_campaign(dir.path(), 2, 200));
    wait_until("some evaluations", Duration::from_secs(30), || {
        status(&coord.url(), &id).is_some_and(|s| field(&s, "evaluations") >= 2)
    });
    assert_eq!(coord.proc.terminate(Duration::from_secs(10)), Some(0));
    let applied: u64 = redis
        .cli(&["HGET", &format!("twintune:campaign:{id}:counts"), "applied"])
        .parse()
        .unwrap();
    assert_eq!(history_len(&redis, &id), applied);
}

/// A campaign on an uploaded ensemble: every candidate is scored on both
/// members by the workers and the coordinator takes their costs (it checks
/// a cost against metrics pooled over every member's runs).
#[test]
fn a_campaign_on_an_uploaded_ensemble_scores_every_candidate() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "4"]);
    let _w = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = (dir.path().join("d.csv"), dir.path().join("e.model"));
    let (d, m) = (data.to_str().unwrap(), model.to_str().unwrap());
    ok(cli(
        &coord.url(),
        &["dataset", "collect", "--samples", "600", "--out", d],
    ));
    ok(cli(
        &coord.url(),
        &[
            "model",
            "train",
            "--data",
            d,
            "--epochs",
            "2",
            "--ensemble",
            "2",
            "--out",
            m,
        ],
    ));
    let id = ok(cli(&coord.url(), &["model", "upload", m]));
    let campaign = model_campaign(dir.path(), 2, 5, &id, "");
    let cid = submit(&coord.url(), &campaign);
    let s = wait_done(&coord.url(), &cid, Duration::from_secs(60));
    assert_eq!(field(&s, "evaluations"), 10);
    let r = campaign_result(&coord.url(), &cid);
    assert!(
        r["overall"]["best_cost"].as_f64().unwrap().is_finite(),
        "every cost was refused: {r}"
    );
}

/// A thermal campaign on an uploaded model runs the drift the model fitted
/// on its data's rests (`model train` prints it; `model upload` labels the
/// model with it), recorded in the campaign's spec; one without the thermal
/// law runs none.
#[test]
fn a_thermal_campaign_on_an_uploaded_model_runs_the_drift_it_fitted() {
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "4"]);
    let _w = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = (dir.path().join("d.csv"), dir.path().join("m.twsm"));
    let (d, m) = (data.to_str().unwrap(), model.to_str().unwrap());
    ok(cli(
        &coord.url(),
        &[
            "dataset",
            "collect",
            "--samples",
            "800",
            "--design",
            "rests",
            "--out",
            d,
        ],
    ));
    let trained = ok(cli(
        &coord.url(),
        &["model", "train", "--data", d, "--epochs", "1", "--out", m],
    ));
    let info: serde_json::Value =
        serde_json::from_str(&trained[trained.find('{').expect("train prints JSON")..]).unwrap();
    let fitted = &info["drift"];
    assert!(
        fitted["um_per_v2"].as_f64().unwrap() != 0.0,
        "the rests show a drift: {info}"
    );
    let id = ok(cli(&coord.url(), &["model", "upload", m]));
    let run = |law: &str| {
        let extra = format!("[loop]\nlaw = \"{law}\"\n");
        let campaign = model_campaign(dir.path(), 1, 4, &id, &extra);
        let cid = submit(&coord.url(), &campaign);
        wait_done(&coord.url(), &cid, Duration::from_secs(60));
        let r = campaign_result(&coord.url(), &cid);
        assert!(
            r["overall"]["best_cost"].as_f64().unwrap().is_finite(),
            "{r}"
        );
        r["drift"].clone()
    };
    let ran = run("thermal");
    assert_eq!(
        ran["decay"], fitted["decay"],
        "{ran} against the fit {fitted}"
    );
    assert_eq!(
        ran["um_per_v2"], fitted["um_per_v2"],
        "{ran} against the fit {fitted}"
    );
    assert!(
        run("threshold").is_null(),
        "only the thermal law takes a drift"
    );
}

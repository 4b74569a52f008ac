//! The coordinator's Prometheus endpoint, scraped while a campaign runs on a
//! real worker.

use std::time::Duration;
use twintune_tests::*;

fn scrape(port: u16) -> String {
    scrape_metrics(port)
}

fn sample(text: &str, name: &str) -> f64 {
    metric_sample(text, name)
}

#[test]
fn metrics_count_evaluations_batches_workers_and_phases() {
    let redis = Redis::start();
    let mport = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--batch-size",
            "4",
            "--metrics",
            &format!("127.0.0.1:{mport}"),
        ],
    );
    let _w = worker(&coord.url(), "w1");
    let dir = tempfile::tempdir().unwrap();
    let file = small_campaign(dir.path(), 2, 6);
    let out = cli(
        &coord.url(),
        &["campaign", "submit", file.to_str().unwrap()],
    );
    assert!(out.status.success());
    let id = String::from_utf8(out.stdout).unwrap().trim().to_string();
    wait_until("the campaign to finish", Duration::from_secs(60), || {
        status(&coord.url(), &id).is_some_and(|s| s["state"] == "done")
    });
    let text = scrape(mport);
    assert_eq!(sample(&text, "twintune_evaluations_total"), 12.0);
    assert_eq!(sample(&text, "twintune_campaigns_submitted_total"), 1.0);
    assert_eq!(sample(&text, "twintune_workers"), 1.0);
    assert!(
        sample(&text, "twintune_batches_leased_total") >= 3.0,
        "12 evaluations in batches of at most 4"
    );
    assert_eq!(
        sample(&text, "twintune_batches_completed_total"),
        sample(&text, "twintune_batches_leased_total")
    );
    assert_eq!(sample(&text, "twintune_leases_expired_total"), 0.0);
    assert_eq!(sample(&text, "twintune_campaigns{state=\"done\"}"), 1.0);
    assert_eq!(
        sample(&text, "twintune_phase_seconds_count{phase=\"optimize\"}"),
        1.0
    );
}

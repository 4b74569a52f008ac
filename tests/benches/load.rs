//! Load: 20 campaigns of 16 random-walk chains and 2 GA populations each,
//! submitted at once to one coordinator process with 4 worker processes, a
//! real redis-server underneath. Reports submit latency (p50, p99, max),
//! time to complete all, and the coordinator's and workers' resident memory
//! (peak and at the end) sampled from /proc every 100 ms.
//!
//! `cargo build --release -p twintune && TWINTUNE_BIN=target/release/twintune \
//!   cargo bench -p twintune-tests --bench load`
//! Env: LOAD_CAMPAIGNS (20), LOAD_WORKERS (4), LOAD_BUDGET (chain budget, 400),
//! LOAD_ITERATIONS (closed-loop iterations per evaluation, 1000).

use std::time::{Duration, Instant};
use twintune_proto::pb;
use twintune_proto::pb::campaign_service_client::CampaignServiceClient;
use twintune_tests::*;

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Resident set size of `pid` in KiB (VmRSS), 0 once it is gone.
fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn main() {
    let campaigns = env("LOAD_CAMPAIGNS", 20) as usize;
    let workers = env("LOAD_WORKERS", 4) as usize;
    let budget = env("LOAD_BUDGET", 400);
    let iterations = env("LOAD_ITERATIONS", 1000);
    let dir = tempfile::tempdir().unwrap();
    let crystal = workspace_file("examples/crystal.toml");
    let file = dir.path().join("load.toml");
    std::fs::write(
        &file,
        format!(
            r#"name = "load"
iterations = {iterations}
seed = 11
chains = 16
populations = 2
crystal = "{}"
[reference]
kind = "pulse_train"
low_um = 40.0
high_um = 100.0
period = 50
[random_walk]
budget = {budget}
patience = {budget}
[ga]
population_size = 8
generations = 5
budget = 40
tournament_size = 2
elitism = 1
"#,
            crystal.display()
        ),
    )
    .unwrap();
    let spec = twintune_campaign::CampaignSpec::from_toml_file(&file).unwrap();
    spec.validate().unwrap();
    let wire = pb::CampaignSpec::try_from(&spec).unwrap();
    let per_campaign = 16 * budget + 2 * 40;

    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &["--batch-size", "64"]);
    let url = coord.url();
    let procs: Vec<Proc> = (0..workers)
        .map(|i| worker(&url, &format!("load-{i}")))
        .collect();
    let coord_pid = coord.proc.pid();
    let worker_pids: Vec<u32> = procs.iter().map(|p| p.pid()).collect();
    let idle_rss = rss_kib(coord_pid);

    let rt = tokio::runtime::Runtime::new().unwrap();
    let sampling = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let sampler = {
        let sampling = sampling.clone();
        let worker_pids = worker_pids.clone();
        std::thread::spawn(move || {
            let (mut coord_peak, mut worker_peak) = (0u64, 0u64);
            while sampling.load(std::sync::atomic::Ordering::Relaxed) {
                coord_peak = coord_peak.max(rss_kib(coord_pid));
                for &p in &worker_pids {
                    worker_peak = worker_peak.max(rss_kib(p));
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            (coord_peak, worker_peak)
        })
    };
    let started = Instant::now();
    let (ids, mut latencies) = rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let submits = (0..campaigns).map(|_| {
            let mut c = CampaignServiceClient::new(channel.clone());
            let wire = wire.clone();
            async move {
                let t = Instant::now();
                let id = c
                    .submit(pb::SubmitCampaignRequest { spec: Some(wire) })
                    .await
                    .expect("submit")
                    .into_inner()
                    .campaign_id;
                (id, t.elapsed())
            }
        });
        let all = futures::future::join_all(submits).await;
        all.into_iter().unzip::<_, _, Vec<String>, Vec<Duration>>()
    });
    let mut total = 0u64;
    for id in &ids {
        wait_until(
            "every campaign to finish",
            Duration::from_secs(3600),
            || {
                status(&url, id).is_some_and(|s| {
                    assert!(s["state"] == "running" || s["state"] == "done", "{s}");
                    s["state"] == "done"
                })
            },
        );
        // The GA re-evaluates no elite, so a campaign ends a little below
        // its budget; what it applied is what the status says.
        let s = status(&url, id).unwrap();
        let n = s["evaluations"].as_u64().unwrap();
        assert!(n > 16 * budget && n <= per_campaign, "{s}");
        total += n;
    }
    let elapsed = started.elapsed();
    let end_rss = rss_kib(coord_pid);
    sampling.store(false, std::sync::atomic::Ordering::Relaxed);
    let (coord_peak, worker_peak) = sampler.join().unwrap();
    latencies.sort();
    let pct = |q: f64| {
        latencies[((latencies.len() as f64 * q).ceil() as usize).clamp(1, latencies.len()) - 1]
    };
    println!(
        "load: {campaigns} campaigns x (16 chains + 2 GA populations), {workers} workers, {iterations} iterations per evaluation"
    );
    println!("  evaluations      {total} applied (budget {per_campaign} per campaign)");
    println!(
        "  all complete in  {:.1} s ({:.0} evaluations/s)",
        elapsed.as_secs_f64(),
        total as f64 / elapsed.as_secs_f64()
    );
    println!(
        "  submit latency   p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} concurrent submits)",
        pct(0.50).as_secs_f64() * 1e3,
        pct(0.99).as_secs_f64() * 1e3,
        latencies.last().unwrap().as_secs_f64() * 1e3,
        latencies.len()
    );
    println!(
        "  coordinator RSS  idle {} MiB, peak {} MiB, at the end {} MiB",
        idle_rss / 1024,
        coord_peak / 1024,
        end_rss / 1024
    );
    println!("  worker RSS peak  {} MiB", worker_peak / 1024);
    drop(procs);
}

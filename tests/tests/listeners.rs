//! The listeners under a flood of connections, in a test binary of its own:
//! its 1000 client sockets take ephemeral ports, and a test running beside
//! it could pick one of them as its "free" port. Needs `cargo build -p
//! twintune`.

use std::process::Command;
use std::time::Duration;
use twintune_tests::*;

/// The coordinator's resident memory, from /proc.
fn rss_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status")
}

/// What must hold: 500 connections on the gRPC port and 500 on the metrics
/// port that never finish a request (half idle, half slow-loris: a partial
/// HTTP/2 preface or request head, then nothing) starve nobody: a worker
/// and the CLI still get in, a campaign completes, a scrape is answered,
/// and the coordinator's memory stays bounded. The gRPC cap holds too:
/// beyond `--max-connections` a client waits until one closes.
#[test]
fn a_flood_of_idle_and_slow_connections_starves_nobody_and_memory_stays_bounded() {
    use std::io::Write;
    let redis = Redis::start();
    let metrics = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--metrics",
            &format!("127.0.0.1:{metrics}"),
            "--max-connections",
            "600",
        ],
    );
    let url = coord.url();
    let pid = coord.proc.pid();
    let before = rss_kib(pid);
    let mut flood = Vec::new();
    for (port, partial) in [
        (coord.port, &b"PRI * HTTP/2.0\r\n"[..]),
        (metrics, &b"GET /metr"[..]),
    ] {
        for i in 0..500 {
            let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
            if i % 2 == 1 {
                s.write_all(partial).unwrap();
            }
            flood.push(s);
        }
    }
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&url, &small_campaign(dir.path(), 2, 40));
    wait_done(&url, &id, Duration::from_secs(120));
    let text = scrape_metrics(metrics);
    assert!(text.contains("twintune_evaluations_total 80"), "{text}");
    let during = rss_kib(pid);
    eprintln!(
        "coordinator RSS: {before} KiB before, {during} KiB with 1000 idle or slow connections and a campaign"
    );
    assert!(
        during < before + 256 * 1024,
        "memory grew from {before} KiB to {during} KiB"
    );
    // 500 held + the worker's and the CLI's: the rest of the 600 are free;
    // 100 more fill the cap and the next client waits
    for _ in 0..100 {
        flood.push(std::net::TcpStream::connect(("127.0.0.1", coord.port)).unwrap());
    }
    let mut waiting = Proc::spawn(
        "campaign list",
        Command::new(twintune_bin())
            .args(["campaign", "list", "--json"])
            .env("TWINTUNE_COORDINATOR", &url),
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(waiting.exited(), None, "a client beyond the cap got in");
    flood.clear();
    wait_until(
        "the waiting client to be served",
        Duration::from_secs(30),
        || waiting.exited().is_some(),
    );
    assert_eq!(waiting.exited(), Some(Some(0)));
}

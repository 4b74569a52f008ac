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

/// Whether the server closed this client socket by now: a read that ends
/// (EOF or reset) rather than finding nothing more to read.
fn closed_by_server(mut s: &std::net::TcpStream) -> bool {
    use std::io::Read;
    s.set_nonblocking(true).unwrap();
    let mut buf = [0u8; 256];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            // The server's own HTTP/2 settings, sent before it reads.
            Ok(_) => continue,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return false,
            Err(_) => return true,
        }
    }
}

/// What must hold: 500 connections on the gRPC port and 500 on the metrics
/// port that never finish a request (half idle, half slow-loris: a partial
/// HTTP/2 preface or request head, then nothing) starve nobody: a worker
/// and the CLI still get in, a campaign completes, a scrape is answered,
/// and the coordinator's memory stays bounded. The gRPC cap holds too:
/// beyond `--max-connections` a client waits, and the opening deadline
/// (10 s for the HTTP/2 preface) frees the cap from silent clients without
/// their closing anything.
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
    // Before the first connect: each one's deadline runs from later.
    let flooded = std::time::Instant::now();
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
    // Past their opening deadline the server closes every one of the
    // flood's gRPC connections, and none before it.
    let mut open = 0;
    wait_until(
        "the server to close the gRPC flood",
        Duration::from_secs(30),
        || {
            open = flood[..500].iter().filter(|s| !closed_by_server(s)).count();
            open == 0 || (open < 500 && flooded.elapsed() < Duration::from_millis(9500))
        },
    );
    assert_eq!(
        open,
        0,
        "{} of the flood closed {:?} after it connected, before the 10 s deadline",
        500 - open,
        flooded.elapsed()
    );
    eprintln!("the gRPC flood closed by {:?}", flooded.elapsed());
    flood.clear();
    // The worker holds one connection: 599 more fill the cap of 600, and
    // the next client waits until their deadline frees the cap.
    // Before the first connect, as above.
    let filled = std::time::Instant::now();
    for _ in 0..599 {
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
    wait_until(
        "the waiting client to be served",
        Duration::from_secs(30),
        || waiting.exited().is_some(),
    );
    eprintln!(
        "a client beyond the cap was served {:?} after the cap filled",
        filled.elapsed()
    );
    assert_eq!(waiting.exited(), Some(Some(0)));
    assert!(
        filled.elapsed() >= Duration::from_millis(9500),
        "served before the silent connections' deadline: {:?}",
        filled.elapsed()
    );
    // They were opened over about a second, and each has its own 10 s.
    wait_until(
        "every silent connection closed by the server",
        Duration::from_secs(5),
        || flood.iter().all(closed_by_server),
    );
}

/// What must hold: the server's deadline (`--request-timeout-ms`) ends a
/// unary call whose request never arrives, CANCELLED, while streams that
/// live far longer than it (a worker's session through a campaign) are
/// not cut.
#[test]
fn a_unary_call_whose_request_never_arrives_is_ended_by_the_servers_deadline() {
    use twintune_proto::pb;
    let redis = Redis::start();
    let metrics = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--request-timeout-ms",
            "1000",
            "--metrics",
            &format!("127.0.0.1:{metrics}"),
        ],
    );
    let url = coord.url();
    // The worker's session opens first and must outlive the deadline many
    // times over.
    let _w = worker(&url, "w1");
    let session = std::time::Instant::now();
    wait_until("the worker's session", Duration::from_secs(30), || {
        metric_sample(&scrape_metrics(metrics), "twintune_workers") == 1.0
    });
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (status, took) = rt.block_on(async {
        let ch = tonic::transport::Endpoint::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut grpc = tonic::client::Grpc::new(ch);
        grpc.ready().await.unwrap();
        // The upload's request stream opens and never sends its message.
        let never = futures::stream::pending::<pb::UploadArtifactRequest>();
        let t = std::time::Instant::now();
        let call = grpc.client_streaming(
            tonic::Request::new(never),
            "/twintune.v1.ModelService/Upload".parse().unwrap(),
            tonic_prost::ProstCodec::<pb::UploadArtifactRequest, pb::ArtifactInfo>::default(),
        );
        let r = tokio::time::timeout(Duration::from_secs(20), call)
            .await
            .expect("the server never ended the call");
        (r.unwrap_err(), t.elapsed())
    });
    eprintln!("the stalled upload ended after {took:?}: {status}");
    assert_eq!(status.code(), tonic::Code::Cancelled, "{status}");
    assert!(took >= Duration::from_millis(900), "ended early: {took:?}");
    let dir = tempfile::tempdir().unwrap();
    let id = submit(&url, &slow_campaign(dir.path(), 2, 20));
    wait_done(&url, &id, Duration::from_secs(120));
    // What is waited for here is time itself: the session open for three
    // deadlines.
    std::thread::sleep(Duration::from_secs(3).saturating_sub(session.elapsed()));
    let text = scrape_metrics(metrics);
    assert_eq!(
        metric_sample(&text, "twintune_worker_sessions_total"),
        1.0,
        "the worker's session was cut and opened again: {text}"
    );
    assert_eq!(metric_sample(&text, "twintune_workers"), 1.0, "{text}");
}

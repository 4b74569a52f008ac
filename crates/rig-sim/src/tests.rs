//! Unit tests of `lib.rs`, beside it so the module reads as the code.

use super::*;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::sync::oneshot;

const SEED: u64 = 42;

/// A running rig-sim on an ephemeral port; dropping `stop` shuts it down.
struct Sim {
    addr: std::net::SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), RigSimError>>,
}

impl Sim {
    async fn start(mode: ClockMode) -> Sim {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(
            listener,
            CrystalParams::default_crystal(),
            SEED,
            mode,
            async {
                let _ = rx.await;
            },
        ));
        Sim {
            addr,
            stop: Some(tx),
            task,
        }
    }

    async fn connect(&self) -> Client {
        let (rd, wr) = TcpStream::connect(self.addr).await.unwrap().into_split();
        Client {
            rd: BufReader::new(rd),
            wr,
        }
    }

    async fn session(&self) -> Client {
        let mut c = self.connect().await;
        assert!(c.ask("HELLO 1").await.starts_with("HELLO 1 sim-"));
        c
    }

    async fn shutdown(mut self) {
        drop(self.stop.take());
        self.task.await.unwrap().unwrap();
    }
}

struct Client {
    rd: BufReader<OwnedReadHalf>,
    wr: OwnedWriteHalf,
}

impl Client {
    async fn send_raw(&mut self, bytes: &[u8]) {
        self.wr.write_all(bytes).await.unwrap();
    }

    async fn read_line(&mut self) -> String {
        let mut line = String::new();
        let n = self.rd.read_line(&mut line).await.unwrap();
        assert!(n > 0, "device closed the connection");
        line.trim_end_matches('\n').to_string()
    }

    async fn ask(&mut self, line: &str) -> String {
        self.send_raw(format!("{line}\n").as_bytes()).await;
        self.read_line().await
    }

    async fn reply(&mut self, line: &str) -> Reply {
        let text = self.ask(line).await;
        Reply::parse(&text).unwrap_or_else(|e| panic!("device sent {text:?}: {e}"))
    }

    async fn position(&mut self, line: &str) -> (f64, u64) {
        match self.reply(line).await {
            Reply::Pos { position_um, t_ms } | Reply::Fired { position_um, t_ms } => {
                (position_um, t_ms)
            }
            other => panic!("{line}: expected a position, got {other:?}"),
        }
    }
}

#[tokio::test]
async fn malformed_lines_get_err_syntax_and_the_session_continues() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut c = sim.session().await;
    for line in [
        "pos?", "FIRE abc", "FIRE NaN", "FIRE inf", "FIRE 1 2", "POS? now", "", "HELLO",
    ] {
        let reply = c.ask(line).await;
        assert!(reply.starts_with("ERR SYNTAX "), "{line:?} -> {reply:?}");
    }
    c.send_raw(&[b'X'; 300]).await;
    c.send_raw(b"\n").await;
    assert!(
        c.read_line()
            .await
            .starts_with("ERR SYNTAX line is 301 bytes")
    );
    c.send_raw(b"FI\xffRE 1\n").await;
    assert!(c.read_line().await.starts_with("ERR SYNTAX "));
    let (_, t_ms) = c.position("POS?").await;
    assert_eq!(t_ms, 3000, "malformed lines took no device time");
    sim.shutdown().await;
}

#[tokio::test]
async fn requests_before_hello_get_err_version_but_estop_is_honoured() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut c = sim.connect().await;
    for line in ["POS?", "FIRE 100", "LIMITS?", "RESET"] {
        assert!(
            c.ask(line).await.starts_with("ERR VERSION no session"),
            "{line}"
        );
    }
    assert_eq!(c.ask("ESTOP").await, "OK");
    assert!(c.ask("HELLO 1").await.starts_with("HELLO 1 "));
    assert!(c.ask("FIRE 100").await.starts_with("ERR ESTOP"));
    assert_eq!(c.ask("BYE").await, "OK");
    sim.shutdown().await;
}

#[tokio::test]
async fn hello_with_another_version_gets_err_version() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut c = sim.connect().await;
    assert_eq!(
        c.ask("HELLO 2").await,
        "ERR VERSION this device speaks protocol 1, got 2"
    );
    assert!(c.ask("POS?").await.starts_with("ERR VERSION no session"));
    match c.reply("HELLO 1").await {
        Reply::Hello {
            version: 1,
            device_id,
            firmware,
        } => {
            assert_eq!(
                device_id,
                Crystal::new(&CrystalParams::default_crystal(), 0).device_id()
            );
            assert_eq!(firmware, FIRMWARE);
        }
        other => panic!("{other:?}"),
    }
    sim.shutdown().await;
}

#[tokio::test]
async fn over_vmax_pulse_gets_err_limit_and_changes_nothing() {
    // Same seed, same readings: a refused pulse must leave no trace at all
    // (no movement, no heat, no noise draw, no time).
    let refused = Sim::start(ClockMode::default()).await;
    let mut c = refused.session().await;
    let before = c.position("POS?").await;
    for line in ["FIRE 400.5", "FIRE -1000"] {
        assert!(c.ask(line).await.starts_with("ERR LIMIT "), "{line}");
    }
    let after = c.position("POS?").await;
    refused.shutdown().await;

    let plain = Sim::start(ClockMode::default()).await;
    let mut c = plain.session().await;
    assert_eq!(c.position("POS?").await, before);
    assert_eq!(c.position("POS?").await, after);
    plain.shutdown().await;
}

#[tokio::test]
async fn pulse_at_vmax_is_fired_and_moves_the_crystal() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut c = sim.session().await;
    let (p0, _) = c.position("POS?").await;
    let (p1, t1) = c.position("FIRE 400").await;
    assert!(
        p1 > p0 + 1.0,
        "contraction raises the position: {p0} -> {p1}"
    );
    assert_eq!(t1, 6000);
    sim.shutdown().await;
}

#[tokio::test]
async fn estop_refuses_pulses_until_reset_across_connections() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut a = sim.session().await;
    assert_eq!(a.ask("ESTOP").await, "OK");
    assert!(a.ask("FIRE 100").await.starts_with("ERR ESTOP"));
    drop(a);
    let mut b = sim.session().await;
    assert!(
        b.ask("FIRE -100").await.starts_with("ERR ESTOP"),
        "the e-stop outlives its session"
    );
    assert!(
        matches!(b.reply("POS?").await, Reply::Pos { .. }),
        "measuring is still allowed"
    );
    assert_eq!(b.ask("RESET").await, "OK");
    assert!(matches!(b.reply("FIRE 100").await, Reply::Fired { .. }));
    sim.shutdown().await;
}

#[tokio::test]
async fn fast_clock_advances_one_iteration_per_measurement_only() {
    let sim = Sim::start(ClockMode::Fast { iteration_ms: 1000 }).await;
    let mut c = sim.session().await;
    assert_eq!(
        c.reply("LIMITS?").await,
        Reply::Limits {
            vmax_volts: 400.0,
            min_interval_ms: 0
        }
    );
    assert!(matches!(c.reply("TEMP?").await, Reply::Temp { .. }));
    assert_eq!(c.position("POS?").await.1, 1000);
    assert_eq!(c.position("FIRE 200").await.1, 2000);
    assert_eq!(
        c.position("FIRE -200").await.1,
        3000,
        "back-to-back pulses are fine on the virtual clock"
    );
    match c.reply("TEMP?").await {
        Reply::Temp { celsius } => {
            assert!(celsius > CrystalParams::default_crystal().thermal.ambient_c)
        }
        other => panic!("{other:?}"),
    }
    sim.shutdown().await;
}

#[tokio::test]
async fn crystal_keeps_its_state_when_a_connection_drops() {
    let split = Sim::start(ClockMode::default()).await;
    let mut a = split.session().await;
    let fired = a.position("FIRE 350").await;
    drop(a);
    let mut b = split.session().await;
    let later = b.position("POS?").await;
    split.shutdown().await;

    let one = Sim::start(ClockMode::default()).await;
    let mut c = one.session().await;
    assert_eq!(c.position("FIRE 350").await, fired);
    assert_eq!(c.position("POS?").await, later);
    one.shutdown().await;
}

#[tokio::test]
async fn realtime_mode_answers_busy_to_a_pulse_within_the_min_interval() {
    let sim = Sim::start(ClockMode::Realtime {
        settle: Duration::from_millis(5),
    })
    .await;
    let mut c = sim.session().await;
    assert_eq!(
        c.reply("LIMITS?").await,
        Reply::Limits {
            vmax_volts: 400.0,
            min_interval_ms: 500
        }
    );
    let started = Instant::now();
    let (_, t_fired) = c.position("FIRE 200").await;
    assert!(
        started.elapsed() >= Duration::from_millis(5),
        "the reply waits for the settle"
    );
    let busy = c.ask("FIRE 200").await;
    assert!(busy.starts_with("ERR BUSY "), "{busy}");
    let (_, t_pos) = c.position("POS?").await;
    assert!(t_pos >= t_fired, "the device clock follows the wall clock");
    assert!(
        t_pos < t_fired + 500,
        "no pulse was fired, no time invented"
    );
    sim.shutdown().await;
}

#[tokio::test]
async fn pulse_log_has_one_line_per_fired_pulse_and_none_for_refused_ones() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pulses.log");
    // An existing log is appended to, not truncated.
    std::fs::write(&path, "1 0\n").unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = oneshot::channel::<()>();
    let task = tokio::spawn(serve_with(
        listener,
        CrystalParams::default_crystal(),
        SEED,
        ClockMode::default(),
        ServeOptions {
            pulse_log: Some(path.clone()),
        },
        async {
            let _ = rx.await;
        },
    ));
    let (rd, wr) = TcpStream::connect(addr).await.unwrap().into_split();
    let mut c = Client {
        rd: BufReader::new(rd),
        wr,
    };
    assert!(c.ask("HELLO 1").await.starts_with("HELLO 1 "));
    let before = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_millis();
    assert!(matches!(c.reply("FIRE 120.5").await, Reply::Fired { .. }));
    assert!(c.ask("FIRE 401").await.starts_with("ERR LIMIT"));
    assert!(matches!(c.reply("POS?").await, Reply::Pos { .. }));
    assert_eq!(c.ask("ESTOP").await, "OK");
    assert!(c.ask("FIRE 10").await.starts_with("ERR ESTOP"));
    assert_eq!(c.ask("RESET").await, "OK");
    assert!(matches!(c.reply("FIRE -300").await, Reply::Fired { .. }));
    // Written before the reply was sent: readable now, without shutdown.
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "{text:?}");
    assert_eq!(lines[0], "1 0");
    for (line, volts) in lines[1..].iter().zip(["120.5", "-300"]) {
        let (ms, v) = line.split_once(' ').unwrap();
        assert!(ms.parse::<u128>().unwrap() >= before, "{line}");
        assert_eq!(v, volts);
    }
    drop(tx);
    task.await.unwrap().unwrap();
}

#[tokio::test]
async fn unwritable_pulse_log_is_an_error_naming_the_path() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = serve_with(
        listener,
        CrystalParams::default_crystal(),
        SEED,
        ClockMode::default(),
        ServeOptions {
            pulse_log: Some("/nonexistent-dir/pulses.log".into()),
        },
        std::future::pending(),
    )
    .await
    .unwrap_err();
    assert!(
        err.to_string()
            .starts_with("opening pulse log /nonexistent-dir/pulses.log: "),
        "{err}"
    );
}

#[tokio::test]
async fn shutdown_ends_open_sessions() {
    let sim = Sim::start(ClockMode::default()).await;
    let mut c = sim.session().await;
    sim.shutdown().await;
    let mut line = String::new();
    assert_eq!(
        c.rd.read_line(&mut line).await.unwrap(),
        0,
        "the session was closed"
    );
}

#[tokio::test]
async fn fast_iteration_shorter_than_min_interval_is_refused() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let err = serve(
        listener,
        CrystalParams::default_crystal(),
        SEED,
        ClockMode::Fast { iteration_ms: 100 },
        std::future::pending(),
    )
    .await
    .unwrap_err();
    assert!(
        matches!(
            err,
            RigSimError::IterationTooShort {
                iteration_ms: 100,
                min_interval_ms: 500
            }
        ),
        "{err}"
    );
}

//! The cross-process test sandbox: a real `redis-server` on a free port and
//! real `twintune` processes (coordinator, workers, CLI), each killed on drop,
//! and polling helpers so tests wait on conditions, never on bare sleeps.
//!
//! The binary is `$TWINTUNE_BIN` or `target/debug/twintune` of this
//! workspace; build it first (`cargo build -p twintune`).

pub mod browser;
pub mod deploy;
pub mod nemesis;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free local port")
}

/// Polls `cond` every 20 ms until it holds or `timeout` passes.
pub fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !cond() {
        assert!(
            Instant::now() < deadline,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Polls `f` until it gives a value (at most `timeout`) and returns it.
pub fn wait_until_some<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let mut out = None;
    wait_until(what, timeout, || {
        out = f();
        out.is_some()
    });
    out.expect("wait_until returned, so the value is there")
}

pub fn twintune_bin() -> PathBuf {
    twintune_bin_of("debug", "cargo build -p twintune")
}

/// `$TWINTUNE_BIN`, else the binary of build profile `profile` (`debug`,
/// `release`) under the target directory; `build` is the command that makes it.
pub fn twintune_bin_of(profile: &str, build: &str) -> PathBuf {
    if let Ok(p) = std::env::var("TWINTUNE_BIN") {
        return PathBuf::from(p);
    }
    // `cargo build` put it under CARGO_TARGET_DIR when that is set.
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"));
    let p = target.join(profile).join("twintune");
    assert!(p.exists(), "{} missing: run `{build}` first", p.display());
    p
}

pub fn workspace_file(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(rel)
}

/// A child process killed (SIGKILL) and reaped on drop.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command) -> Proc {
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc {
            name: name.to_string(),
            child: Some(child),
        }
    }

    /// As [`Proc::spawn`], with stdout and stderr appended to `log`.
    pub fn spawn_logged(name: &str, cmd: &mut Command, log: &Path) -> Proc {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .unwrap_or_else(|e| panic!("opening {}: {e}", log.display()));
        let err = file.try_clone().expect("a file handle clones");
        let child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::from(file))
            .stderr(Stdio::from(err))
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc {
            name: name.to_string(),
            child: Some(child),
        }
    }

    /// SIGTERM, then SIGKILL if it has not exited within `timeout`; its exit
    /// code (`None` when killed or never running).
    pub fn terminate_or_kill(&mut self, timeout: Duration) -> Option<i32> {
        self.term_within(timeout).ok().flatten()
    }

    /// SIGTERM and a wait of up to `timeout`: `Ok` with its exit code (`None`
    /// when it was not running), `Err` when it had to be SIGKILLed.
    fn term_within(&mut self, timeout: Duration) -> Result<Option<i32>, ()> {
        let Some(mut c) = self.child.take() else {
            return Ok(None);
        };
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(s)) = c.try_wait() {
                return Ok(s.code());
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return Err(());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn pid(&self) -> u32 {
        self.child
            .as_ref()
            .map(|c| c.id())
            .expect("process running")
    }

    /// Sends `signal` (`STOP`, `CONT`, `TERM`, ...) without waiting.
    pub fn signal(&self, signal: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{signal}"), &self.pid().to_string()])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill -{signal} {} ({})", self.pid(), self.name);
    }

    /// Whether the process has exited, and with what code.
    pub fn exited(&mut self) -> Option<Option<i32>> {
        let c = self.child.as_mut()?;
        match c.try_wait() {
            Ok(Some(s)) => Some(s.code()),
            _ => None,
        }
    }

    /// SIGKILL, no chance to clean up.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits up to `timeout` for a clean exit; returns its status code.
    pub fn terminate(&mut self, timeout: Duration) -> Option<i32> {
        self.term_within(timeout)
            .unwrap_or_else(|()| panic!("{} did not exit within {timeout:?} of SIGTERM", self.name))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

pub struct Redis {
    pub port: u16,
    proc: Proc,
    /// With AOF: the directory its files live in, and its fsync policy.
    aof: Option<(PathBuf, String)>,
}

impl Redis {
    pub fn start() -> Redis {
        let port = free_port();
        let proc = Self::spawn(port, None);
        Redis {
            port,
            proc,
            aof: None,
        }
    }

    /// With the append-only file in `dir`, fsynced on every write
    /// (`appendfsync always`): what Redis acknowledged is on disk.
    pub fn start_aof(dir: &std::path::Path) -> Redis {
        Self::start_aof_fsync(dir, "always")
    }

    /// With the append-only file in `dir`, fsynced as deployed
    /// (`appendfsync` of deploy/k8s/redis/redis.conf, `always`): what Redis
    /// acknowledged is on disk.
    pub fn start_aof_as_deployed(dir: &std::path::Path) -> Redis {
        let conf = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../deploy/k8s/redis/redis.conf"
        );
        let text = std::fs::read_to_string(conf).unwrap_or_else(|e| panic!("{conf}: {e}"));
        let fsync = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("appendfsync "))
            .unwrap_or_else(|| panic!("{conf}: no appendfsync"))
            .trim()
            .to_string();
        Self::start_aof_fsync(dir, &fsync)
    }

    fn start_aof_fsync(dir: &std::path::Path, fsync: &str) -> Redis {
        let port = free_port();
        let aof = Some((dir.to_path_buf(), fsync.to_string()));
        let proc = Self::spawn(port, aof.as_ref());
        Redis { port, proc, aof }
    }

    fn spawn(port: u16, aof: Option<&(PathBuf, String)>) -> Proc {
        let mut cmd = Command::new("redis-server");
        cmd.args(["--port", &port.to_string(), "--save", ""]);
        match aof {
            Some((dir, fsync)) => cmd.args([
                "--appendonly",
                "yes",
                "--appendfsync",
                fsync,
                "--dir",
                dir.to_str().expect("utf-8 dir"),
            ]),
            None => cmd.args(["--appendonly", "no"]),
        };
        let p = Proc::spawn("redis-server", &mut cmd);
        wait_until(
            "redis-server to accept connections",
            Duration::from_secs(10),
            || {
                Command::new("redis-cli")
                    .args(["-p", &port.to_string(), "PING"])
                    .output()
                    .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "PONG")
            },
        );
        p
    }

    /// SIGKILL: no shutdown save, only what the AOF already holds survives.
    pub fn kill(&mut self) {
        self.proc.kill();
    }

    /// Starts it again on the same port (and AOF directory).
    pub fn restart(&mut self) {
        self.proc.kill();
        self.proc = Self::spawn(self.port, self.aof.as_ref());
    }

    pub fn url(&self) -> String {
        format!("redis://127.0.0.1:{}/", self.port)
    }

    /// Runs `redis-cli` against this server; its trimmed stdout.
    pub fn cli(&self, args: &[&str]) -> String {
        let out = Command::new("redis-cli")
            .args(["-p", &self.port.to_string()])
            .args(args)
            .output()
            .expect("redis-cli on PATH");
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    }
}

/// A coordinator process on its own port.
pub struct Coordinator {
    pub port: u16,
    pub proc: Proc,
}

impl Coordinator {
    pub fn start(redis: &Redis, port: u16, extra: &[&str]) -> Coordinator {
        Self::start_with_env(redis, port, extra, &[])
    }

    /// As [`Coordinator::start`], with the store at `redis_url` (a proxy in
    /// front of a [`Redis`], say).
    pub fn start_on(redis_url: &str, port: u16, extra: &[&str]) -> Coordinator {
        Self::spawn(redis_url, port, extra, &[])
    }

    /// As [`Coordinator::start`], with `env` added to the process's environment.
    pub fn start_with_env(
        redis: &Redis,
        port: u16,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Coordinator {
        Self::spawn(&redis.url(), port, extra, env)
    }

    fn spawn(redis_url: &str, port: u16, extra: &[&str], env: &[(&str, &str)]) -> Coordinator {
        let proc = Proc::spawn(
            "coordinator",
            Command::new(twintune_bin())
                .args([
                    "coordinator",
                    "--listen",
                    &format!("127.0.0.1:{port}"),
                    "--redis",
                    redis_url,
                ])
                .args(extra)
                .envs(env.iter().copied()),
        );
        wait_until("the coordinator to listen", Duration::from_secs(20), || {
            std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
        });
        Coordinator { port, proc }
    }

    pub fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }
}

pub fn worker(coordinator_url: &str, id: &str) -> Proc {
    worker_with_env(coordinator_url, id, &[])
}

/// As [`worker`], with `env` added to the process's environment.
pub fn worker_with_env(coordinator_url: &str, id: &str, env: &[(&str, &str)]) -> Proc {
    Proc::spawn(
        id,
        Command::new(twintune_bin())
            .args(["worker", "--coordinator", coordinator_url, "--id", id])
            .envs(env.iter().copied()),
    )
}

/// Runs the CLI to completion.
pub fn cli(coordinator_url: &str, args: &[&str]) -> Output {
    Command::new(twintune_bin())
        .args(args)
        .env("TWINTUNE_COORDINATOR", coordinator_url)
        .output()
        .expect("running twintune")
}

/// `campaign status ID --json`, parsed.
pub fn status(coordinator_url: &str, id: &str) -> Option<serde_json::Value> {
    let out = cli(coordinator_url, &["campaign", "status", id, "--json"]);
    if !out.status.success() {
        return None;
    }
    serde_json::from_slice(&out.stdout).ok()
}

/// Waits until campaign `id` is done; its last status.
pub fn wait_done(url: &str, id: &str, timeout: Duration) -> serde_json::Value {
    let mut last = serde_json::Value::Null;
    wait_until("the campaign to finish", timeout, || {
        if let Some(s) = status(url, id) {
            let done = s["state"] == "done";
            last = s;
            return done;
        }
        false
    });
    last
}

/// Writes a small campaign (crystal plant, short reference, small budget)
/// into `dir` and returns its path.
/// [`small_campaign`] with 2000 control iterations per evaluation, so that
/// a run lasts long enough for a fault to land in it.
pub fn slow_campaign(dir: &std::path::Path, chains: u32, budget: u64) -> PathBuf {
    let file = small_campaign(dir, chains, budget);
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("iterations = 100", "iterations = 2000");
    std::fs::write(&file, text).unwrap();
    file
}

pub fn small_campaign(dir: &std::path::Path, chains: u32, budget: u64) -> PathBuf {
    let crystal = workspace_file("examples/crystal.toml");
    let text = format!(
        r#"name = "test"
iterations = 100
seed = 5
chains = {chains}
populations = 0
crystal = "{}"
[reference]
kind = "pulse_train"
low_um = 40.0
high_um = 100.0
period = 50
[random_walk]
budget = {budget}
patience = {budget}
"#,
        crystal.display()
    );
    let p = dir.join("campaign.toml");
    std::fs::write(&p, text).expect("writing campaign file");
    p
}

/// `GET /metrics` on a coordinator's metrics port: the exposition text.
pub fn scrape_metrics(port: u16) -> String {
    let r = browser::http(port, "GET", "/metrics", &[], "");
    assert_eq!(r.status, 200, "{}", r.body);
    r.body
}

/// The value of the unlabelled sample `name` in a metrics exposition.
pub fn metric_sample(text: &str, name: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no sample {name} in:\n{text}"))
}

/// A TCP proxy on a free port in front of `upstream`, for cutting a link
/// without killing either end: [`Proxy::blackhole`] keeps the sockets open
/// and drops every byte (a silent partition), [`Proxy::heal`] forwards again
/// and closes the black-holed connections so both ends reconnect afresh.
pub struct Proxy {
    pub port: u16,
    state: std::sync::Arc<ProxyState>,
}

#[derive(Default)]
struct ProxyState {
    /// Bumped by every blackhole: a connection of an older generation is dead.
    generation: std::sync::atomic::AtomicU64,
    blackholed: std::sync::atomic::AtomicBool,
    conns: std::sync::Mutex<Vec<(u64, std::net::TcpStream)>>,
}

impl Proxy {
    pub fn start(upstream: u16) -> Proxy {
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("binding the proxy");
        let port = listener.local_addr().unwrap().port();
        let state = std::sync::Arc::new(ProxyState::default());
        let st = state.clone();
        std::thread::spawn(move || {
            for down in listener.incoming() {
                let Ok(down) = down else { continue };
                if st.blackholed.load(Ordering::SeqCst) {
                    // Accept and say nothing, like a dead link.
                    st.conns.lock().unwrap().push((u64::MAX, down));
                    continue;
                }
                let Ok(up) = std::net::TcpStream::connect(("127.0.0.1", upstream)) else {
                    continue;
                };
                let _ = down.set_nodelay(true);
                let _ = up.set_nodelay(true);
                let generation = st.generation.load(Ordering::SeqCst);
                {
                    let mut conns = st.conns.lock().unwrap();
                    conns.push((generation, down.try_clone().unwrap()));
                    conns.push((generation, up.try_clone().unwrap()));
                }
                for (mut from, mut to) in [
                    (down.try_clone().unwrap(), up.try_clone().unwrap()),
                    (up, down),
                ] {
                    let st = st.clone();
                    std::thread::spawn(move || {
                        use std::io::{Read, Write};
                        let mut buf = [0u8; 16384];
                        loop {
                            let n = match from.read(&mut buf) {
                                Ok(0) | Err(_) => break,
                                Ok(n) => n,
                            };
                            // Black-holed (now or since): swallow the bytes.
                            if st.generation.load(Ordering::SeqCst) != generation {
                                continue;
                            }
                            if to.write_all(&buf[..n]).is_err() {
                                break;
                            }
                        }
                        // A close passes only on a live link: through a
                        // black hole nothing does, not even a FIN.
                        if st.generation.load(Ordering::SeqCst) == generation {
                            let _ = to.shutdown(std::net::Shutdown::Write);
                        }
                    });
                }
            }
        });
        Proxy { port, state }
    }

    /// From now on nothing passes, and nothing is closed either.
    pub fn blackhole(&self) {
        use std::sync::atomic::Ordering;
        self.state.blackholed.store(true, Ordering::SeqCst);
        self.state.generation.fetch_add(1, Ordering::SeqCst);
    }

    /// Forwards new connections again and resets the dead ones.
    pub fn heal(&self) {
        use std::sync::atomic::Ordering;
        self.state.blackholed.store(false, Ordering::SeqCst);
        let current = self.state.generation.load(Ordering::SeqCst);
        let mut conns = self.state.conns.lock().unwrap();
        conns.retain(|(g, c)| {
            if *g != current {
                let _ = c.shutdown(std::net::Shutdown::Both);
                false
            } else {
                true
            }
        });
    }
}

/// `campaign submit FILE`; the campaign id (the submit must succeed).
pub fn submit(url: &str, file: &std::path::Path) -> String {
    let out = cli(url, &["campaign", "submit", file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "submit failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

/// `campaign result ID --json`, parsed.
pub fn result(url: &str, id: &str) -> serde_json::Value {
    let out = cli(url, &["campaign", "result", id, "--json"]);
    assert!(
        out.status.success(),
        "result failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A `twintune rig-sim` on `port` with crystal file `crystal` (workspace
/// relative), logging every pulse to `log`; returns once it listens.
pub fn rig_sim(crystal: &str, port: u16, log: &std::path::Path) -> Proc {
    let p = Proc::spawn(
        &format!("rig-sim-{port}"),
        Command::new(twintune_bin()).args([
            "rig-sim",
            "--listen",
            &format!("127.0.0.1:{port}"),
            "--crystal",
            workspace_file(crystal).to_str().unwrap(),
            "--pulse-log",
            log.to_str().unwrap(),
        ]),
    );
    wait_until("the rig-sim to listen", Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    p
}

/// One simulated rig as the rig tests attach it: a [`rig_sim`] of
/// `crystal` on a free port, logging every pulse to `{dir}/{rig}.pulses.log`,
/// and a [`rig_agent`] for `rig` on it (`extra` as there), connected to
/// `coord`. Dropped, the agent stops before the device.
pub struct SimRig {
    pub agent: Proc,
    pub device: Proc,
    pub port: u16,
    pub log: PathBuf,
}

impl SimRig {
    pub fn start(coord: &str, dir: &Path, crystal: &str, rig: &str, extra: &[&str]) -> SimRig {
        let port = free_port();
        let log = dir.join(format!("{rig}.pulses.log"));
        let device = rig_sim(crystal, port, &log);
        let agent = rig_agent(coord, rig, port, extra);
        SimRig {
            agent,
            device,
            port,
            log,
        }
    }
}

/// (unix ms, volts) of every pulse the device fired.
pub fn pulses(log: &std::path::Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .map(|l| {
            let mut it = l.split_whitespace();
            let t = it.next().unwrap().parse().unwrap();
            let v = it.next().unwrap().parse().unwrap();
            (t, v)
        })
        .collect()
}

/// A `twintune rig-agent` for rig `rig` on the rig-sim at `device_port`,
/// unpaced (`--min-interval-ms 0`) unless `extra` says otherwise.
pub fn rig_agent(coord: &str, rig: &str, device_port: u16, extra: &[&str]) -> Proc {
    Proc::spawn(
        rig,
        Command::new(twintune_bin())
            .args([
                "rig-agent",
                "--coordinator",
                coord,
                "--rig-id",
                rig,
                "--device",
                &format!("tcp://127.0.0.1:{device_port}"),
                "--min-interval-ms",
                "0",
            ])
            .args(extra),
    )
}

/// A small rig campaign: collect, train a few epochs, optimise a little,
/// then P[0], the simulated optimum and `trials` refinement trials on the
/// rig, one confirmation re-run of each leading candidate, and the check.
/// Every trial runs the whole reference (P[0] too, which otherwise runs
/// as long as a refinement trial), so the first trial lasts as long as the
/// timings of the tests that stop it assume.
/// It refines with `bo`, whose trials follow the validation at once; the
/// default `sim_to_real` trains and searches before each round (its own
/// test, `a_sim_to_real_campaign_trains_on_its_trials_traces_round_by_round`).
pub fn rig_campaign(dir: &Path, rig: &str, samples: u64, iterations: u64, trials: u64) -> PathBuf {
    rig_campaign_with(
        dir,
        rig,
        samples,
        iterations,
        trials,
        "method = \"bo\"\n[rig.confirm]\nrepeats = 1\nmax_repeats = 1\n",
    )
}

/// [`rig_campaign`] with `extra` after `[rig.refine]`'s `trials` (it
/// names the refinement method, if not the default).
pub fn rig_campaign_with(
    dir: &Path,
    rig: &str,
    samples: u64,
    iterations: u64,
    trials: u64,
    extra: &str,
) -> PathBuf {
    let text = format!(
        r#"name = "on {rig}"
iterations = {iterations}
seed = 3
chains = 2
populations = 1
[reference]
kind = "pulse_train"
low_um = 40.0
high_um = 100.0
period = 50
[random_walk]
budget = 10
patience = 10
[ga]
population_size = 4
generations = 2
budget = 8
tournament_size = 2
elitism = 1
[rig]
id = "{rig}"
[rig.collect]
samples = {samples}
seed = 1
[rig.train]
epochs = 3
seed = 1
[rig.refine]
trials = {trials}
iterations = {iterations}
{extra}"#
    );
    let p = dir.join(format!("{rig}.toml"));
    std::fs::write(&p, text).expect("writing campaign file");
    p
}

//! The cluster a schedule runs on: redis-server (AOF as deployed) behind a
//! proxy per coordinator, an active and a standby coordinator, two workers,
//! two `rig-sim` devices (different crystals) each behind a proxy, and a rig
//! agent on each. A supervisor restarts what exits, as Kubernetes would;
//! faults stop, pause, cut or restart one part at a time.

use super::schedule::{Fault, FaultKind};
use crate::{Proc, Proxy, Redis, free_port, twintune_bin, wait_until, workspace_file};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Leader lease and renewal of the coordinators (ms): short, so a takeover
/// lands inside a schedule.
pub const LEADER_LEASE_MS: u64 = 2000;
pub const LEADER_RENEW_MS: u64 = 400;
/// The batch lease of a worker (ms).
pub const BATCH_LEASE_MS: u64 = 2000;
/// The agents' own voltage limit: tighter than the campaigns' 400 V, so a
/// pulse above it would be the agent's fault.
pub const AGENT_VMAX: f64 = 300.0;
pub const RIGS: [&str; 2] = ["rig-a", "rig-b"];
pub const CRYSTALS: [&str; 2] = ["examples/crystal.toml", "examples/crystal-b.toml"];

/// Log lines the checker reads: `info` everywhere, and the workers'
/// per-batch receipts (debug, target `twintune_worker::lease`).
const RUST_LOG: &str = "info,twintune_worker::lease=debug";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    Coordinator(usize),
    Worker(usize),
    Agent(usize),
}

/// One supervised process.
struct Slot {
    role: Role,
    name: String,
    log: PathBuf,
    proc: Option<Proc>,
    /// Kept down (by a kill fault) until then.
    down_until: Option<Instant>,
    /// Restart with --reset-estop (the operator's, after an e-stop).
    reset_estop: bool,
    paused: bool,
}

pub struct Cluster {
    pub dir: PathBuf,
    pub redis: Redis,
    store_proxies: [Proxy; 2],
    pub coord_ports: [u16; 2],
    pub dash_ports: [u16; 2],
    pub devices: Vec<Proc>,
    device_proxies: [Proxy; 2],
    device_ports: [u16; 2],
    pub pulse_logs: [PathBuf; 2],
    slots: Vec<Slot>,
    /// The rig's state (`collecting 300/800`, `trial 3 of 9`, `idle`) at
    /// each agent kill, as the coordinators listed it: where kills landed.
    pub agent_kills: Vec<String>,
    journal: std::fs::File,
    started: Instant,
}

impl Cluster {
    /// Starts everything under `dir` and waits until both rigs are
    /// registered with the active coordinator.
    pub fn start(dir: &Path) -> Cluster {
        std::fs::create_dir_all(dir.join("redis")).expect("creating the schedule's directory");
        let redis = Redis::start_aof_as_deployed(&dir.join("redis"));
        let store_proxies = [Proxy::start(redis.port), Proxy::start(redis.port)];
        let mut devices = vec![];
        let mut device_ports = [0u16; 2];
        let pulse_logs = [0, 1].map(|i| dir.join(format!("{}.pulses.log", RIGS[i])));
        for i in 0..2 {
            device_ports[i] = free_port();
            let port = device_ports[i];
            let p = Proc::spawn_logged(
                &format!("device-{}", RIGS[i]),
                Command::new(twintune_bin()).args([
                    "rig-sim",
                    "--listen",
                    &format!("127.0.0.1:{port}"),
                    "--crystal",
                    workspace_file(CRYSTALS[i]).to_str().unwrap(),
                    "--pulse-log",
                    pulse_logs[i].to_str().unwrap(),
                ]),
                &dir.join(format!("device-{}.log", RIGS[i])),
            );
            wait_until("the rig-sim to listen", Duration::from_secs(20), || {
                std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
            });
            devices.push(p);
        }
        let device_proxies = [Proxy::start(device_ports[0]), Proxy::start(device_ports[1])];
        let journal = std::fs::File::create(dir.join("nemesis.log")).expect("nemesis.log");
        let mut c = Cluster {
            dir: dir.to_path_buf(),
            redis,
            store_proxies,
            coord_ports: [free_port(), free_port()],
            dash_ports: [free_port(), free_port()],
            devices,
            device_proxies,
            device_ports,
            pulse_logs,
            slots: vec![],
            agent_kills: vec![],
            journal,
            started: Instant::now(),
        };
        let roles = [
            (Role::Coordinator(0), "coordinator-a"),
            (Role::Coordinator(1), "coordinator-b"),
            (Role::Worker(0), "worker-1"),
            (Role::Worker(1), "worker-2"),
            (Role::Agent(0), "agent-rig-a"),
            (Role::Agent(1), "agent-rig-b"),
        ];
        for (role, name) in roles {
            c.slots.push(Slot {
                role,
                name: name.to_string(),
                log: dir.join(format!("{name}.log")),
                proc: None,
                down_until: None,
                reset_estop: false,
                paused: false,
            });
        }
        // The active first, so that coordinator-a starts as the leader.
        c.spawn(0);
        let url = c.coord_url(0);
        wait_until("coordinator-a to serve", Duration::from_secs(20), || {
            crate::cli(&url, &["rig", "list"]).status.success()
        });
        for i in 1..c.slots.len() {
            c.spawn(i);
        }
        c
    }

    /// The device's own port, past its proxy and its agent.
    pub fn device_port(&self, rig: usize) -> u16 {
        self.device_ports[rig]
    }

    pub fn coord_url(&self, i: usize) -> String {
        format!("http://127.0.0.1:{}", self.coord_ports[i])
    }

    /// Both coordinators, as workers, agents and the CLI take them.
    pub fn urls(&self) -> String {
        format!("{},{}", self.coord_url(0), self.coord_url(1))
    }

    /// The other order: worker-2 and rig-b's agent try coordinator-b first
    /// (as a load balancer might send them), so that after a takeover the
    /// receivers are split between the two and two coordinators
    /// dispatching at once would show in their logs.
    fn urls_b_first(&self) -> String {
        format!("{},{}", self.coord_url(1), self.coord_url(0))
    }

    pub fn note(&mut self, what: &str) {
        let _ = writeln!(
            self.journal,
            "{:>7} ms {what}",
            self.started.elapsed().as_millis()
        );
    }

    fn spawn(&mut self, i: usize) {
        let slot = &self.slots[i];
        let urls = match slot.role {
            Role::Worker(1) | Role::Agent(1) => self.urls_b_first(),
            _ => self.urls(),
        };
        let mut cmd = Command::new(twintune_bin());
        cmd.env("NO_COLOR", "1").env("RUST_LOG", RUST_LOG);
        match slot.role {
            Role::Coordinator(k) => {
                cmd.args([
                    "coordinator",
                    "--listen",
                    &format!("127.0.0.1:{}", self.coord_ports[k]),
                    "--redis",
                    &format!("redis://127.0.0.1:{}/", self.store_proxies[k].port),
                    "--dashboard",
                    &format!("127.0.0.1:{}", self.dash_ports[k]),
                    "--batch-size",
                    "3",
                    "--lease-ms",
                    &BATCH_LEASE_MS.to_string(),
                    "--leader-lease-ms",
                    &LEADER_LEASE_MS.to_string(),
                    "--leader-renew-ms",
                    &LEADER_RENEW_MS.to_string(),
                ]);
            }
            Role::Worker(_) => {
                cmd.args(["worker", "--coordinator", &urls, "--id", &slot.name]);
            }
            Role::Agent(k) => {
                cmd.args([
                    "rig-agent",
                    "--coordinator",
                    &urls,
                    "--rig-id",
                    RIGS[k],
                    "--device",
                    &format!("tcp://127.0.0.1:{}", self.device_proxies[k].port),
                    "--min-interval-ms",
                    "0",
                    "--sleep-ms",
                    "10",
                    "--vmax",
                    &AGENT_VMAX.to_string(),
                ]);
                if slot.reset_estop {
                    cmd.arg("--reset-estop");
                }
            }
        }
        let p = Proc::spawn_logged(&slot.name, &mut cmd, &slot.log);
        let what = format!(
            "started {} (pid {}){}",
            slot.name,
            p.pid(),
            if slot.reset_estop {
                " with --reset-estop"
            } else {
                ""
            }
        );
        let slot = &mut self.slots[i];
        slot.proc = Some(p);
        slot.reset_estop = false;
        slot.paused = false;
        slot.down_until = None;
        self.note(&what);
    }

    fn slot_of(&self, kind: FaultKind, target: u32) -> usize {
        let t = target as usize;
        match kind {
            FaultKind::KillCoordinator | FaultKind::PauseCoordinator => t,
            FaultKind::KillWorker | FaultKind::PauseWorker => 2 + t,
            FaultKind::KillAgent | FaultKind::Estop => 4 + t,
            FaultKind::Drain => t,
            FaultKind::KillRedis | FaultKind::CutDevice | FaultKind::CutStore => usize::MAX,
        }
    }

    /// Restarts what exited (after 300 ms, as a supervisor's backoff) and
    /// what a kill kept down once its hold is over.
    pub fn supervise(&mut self) {
        for i in 0..self.slots.len() {
            let exited = {
                let s = &mut self.slots[i];
                match s.proc.as_mut() {
                    Some(p) => p.exited(),
                    None => None,
                }
            };
            if let Some(code) = exited {
                let name = self.slots[i].name.clone();
                self.slots[i].proc = None;
                self.slots[i].down_until = Some(Instant::now() + Duration::from_millis(300));
                self.note(&format!("{name} exited ({code:?})"));
            }
            let s = &self.slots[i];
            if s.proc.is_none() && s.down_until.is_none_or(|t| Instant::now() >= t) {
                self.spawn(i);
            }
        }
    }

    /// Starts fault `f`; false when it could not land (its target was down
    /// already, or an e-stop on a rig no coordinator had online).
    pub fn begin(&mut self, f: &Fault) -> bool {
        let slot = self.slot_of(f.kind, f.target);
        let hold = Duration::from_millis(f.hold_ms);
        if f.kind == FaultKind::KillAgent && self.slots[slot].proc.is_some() {
            let state = self.rig_state(RIGS[f.target as usize]);
            self.note(&format!(
                "{} is {state} at the kill",
                RIGS[f.target as usize]
            ));
            self.agent_kills.push(state);
        }
        let landed = match f.kind {
            FaultKind::KillCoordinator | FaultKind::KillWorker | FaultKind::KillAgent => {
                match self.slots[slot].proc.as_mut() {
                    Some(p) => {
                        p.kill();
                        self.slots[slot].proc = None;
                        self.slots[slot].down_until = Some(Instant::now() + hold);
                        true
                    }
                    None => false,
                }
            }
            FaultKind::PauseCoordinator | FaultKind::PauseWorker => {
                let s = &mut self.slots[slot];
                match &s.proc {
                    Some(p) if !s.paused => {
                        p.signal("STOP");
                        s.paused = true;
                        true
                    }
                    _ => false,
                }
            }
            FaultKind::Drain => match &self.slots[slot].proc {
                Some(p) if !self.slots[slot].paused => {
                    p.signal("TERM");
                    true
                }
                _ => false,
            },
            FaultKind::KillRedis => {
                self.redis.kill();
                true
            }
            FaultKind::CutDevice => {
                self.device_proxies[f.target as usize].blackhole();
                true
            }
            FaultKind::CutStore => {
                self.store_proxies[f.target as usize].blackhole();
                true
            }
            FaultKind::Estop => self.estop(RIGS[f.target as usize]),
        };
        self.note(&format!(
            "fault {} {}",
            f,
            if landed { "began" } else { "did not land" }
        ));
        landed
    }

    /// Undoes fault `f` (begun and landed).
    pub fn end(&mut self, f: &Fault) {
        let slot = self.slot_of(f.kind, f.target);
        match f.kind {
            // The supervisor restarts them once their hold is over.
            FaultKind::KillCoordinator
            | FaultKind::KillWorker
            | FaultKind::KillAgent
            | FaultKind::Drain => {}
            FaultKind::PauseCoordinator | FaultKind::PauseWorker => {
                let s = &mut self.slots[slot];
                if let (Some(p), true) = (&s.proc, s.paused) {
                    p.signal("CONT");
                }
                s.paused = false;
            }
            FaultKind::KillRedis => self.redis.restart(),
            FaultKind::CutDevice => self.device_proxies[f.target as usize].heal(),
            FaultKind::CutStore => self.store_proxies[f.target as usize].heal(),
            // The operator restarts the agent with --reset-estop.
            FaultKind::Estop => self.reset_agent(f.target as usize),
        }
        self.note(&format!("fault {f} ended"));
    }

    /// The rig's state as the coordinators list it (`unknown` when none answers).
    fn rig_state(&self, rig: &str) -> String {
        let out = crate::cli(&self.urls(), &["rig", "list", "--json"]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout)
            .ok()
            .and_then(|v| {
                v.as_array()?
                    .iter()
                    .find(|r| r["rig_id"] == rig)
                    .and_then(|r| r["state"].as_str().map(str::to_string))
            })
            .unwrap_or_else(|| "unknown".into())
    }

    /// What an operator does for a rig that holds an e-stop: restart its
    /// agent with --reset-estop.
    pub fn reset_agent(&mut self, rig: usize) {
        let slot = 4 + rig;
        let s = &mut self.slots[slot];
        s.reset_estop = true;
        if let Some(mut p) = s.proc.take() {
            if s.paused {
                p.signal("CONT");
            }
            let _ = p.terminate_or_kill(Duration::from_secs(15));
        }
        s.down_until = None;
        self.spawn(slot);
    }

    /// The dashboard's E-STOP on whichever coordinator serves the page.
    fn estop(&mut self, rig: &str) -> bool {
        for port in self.dash_ports {
            // A coordinator down or paused answers nothing: try the other.
            let Some((200, body)) = http(port, "GET", "/rigs", "") else {
                continue;
            };
            let Some(csrf) = csrf_of(&body) else {
                continue;
            };
            let form = format!("csrf={csrf}&reason=nemesis");
            if let Some((status, _)) = http(port, "POST", &format!("/rigs/{rig}/estop"), &form) {
                self.note(&format!("e-stop POST on dashboard {port}: {status}"));
                return (300..400).contains(&status);
            }
        }
        false
    }

    /// Heals every link, resumes every paused process, brings redis and
    /// every process back: the cluster as it was before the faults.
    pub fn heal_all(&mut self) {
        for p in &self.store_proxies {
            p.heal();
        }
        for p in &self.device_proxies {
            p.heal();
        }
        for s in &mut self.slots {
            if let (Some(p), true) = (&s.proc, s.paused) {
                p.signal("CONT");
            }
            s.paused = false;
            s.down_until = None;
        }
        if std::process::Command::new("redis-cli")
            .args(["-p", &self.redis.port.to_string(), "PING"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim() != "PONG")
            .unwrap_or(true)
        {
            self.redis.restart();
        }
        self.supervise();
        self.note("healed");
    }

    /// SIGTERM to every process (agents first, then workers, then the
    /// coordinators), SIGKILL to what is still up after 15 s.
    pub fn stop(&mut self) {
        for i in [4, 5, 2, 3, 1, 0] {
            if let Some(mut p) = self.slots[i].proc.take() {
                let code = p.terminate_or_kill(Duration::from_secs(15));
                let name = self.slots[i].name.clone();
                self.note(&format!("stopped {name} ({code:?})"));
            }
        }
    }

    /// Every log the processes of `role` wrote.
    pub fn logs(&self, prefix: &str) -> Vec<PathBuf> {
        self.slots
            .iter()
            .filter(|s| s.name.starts_with(prefix))
            .map(|s| s.log.clone())
            .collect()
    }
}

/// One HTTP/1.1 request over loopback with a 5 s timeout: status and body,
/// `None` when nothing answered.
fn http(port: u16, method: &str, path: &str, form: &str) -> Option<(u16, String)> {
    use std::io::Read;
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let mut s = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\nContent-Type: application/x-www-form-urlencoded\r\nContent-Length: {}\r\n\r\n{form}",
        form.len()
    )
    .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let status = text.split_whitespace().nth(1)?.parse().ok()?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    Some((status, body))
}

fn csrf_of(html: &str) -> Option<String> {
    let key = "name=\"csrf\" value=\"";
    let at = html.find(key)? + key.len();
    let rest = &html[at..];
    Some(rest[..rest.find('"')?].to_string())
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.stop();
        self.devices.clear();
    }
}

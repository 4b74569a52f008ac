//! The nemesis: seeded schedules of overlapping faults over a whole cluster
//! (an active and a standby coordinator, two workers, two rigs on `rig-sim`
//! devices, redis-server with AOF as deployed) running three campaigns at
//! once, and a checker that reads what happened from the history they left.
//! `scripts/nemesis.sh` runs it; RELIABILITY.md records what it found.

pub mod check;
pub mod cluster;
pub mod logs;
pub mod schedule;

use crate::{Proc, Redis, cli, rig_campaign_with, small_campaign};
use check::{Evidence, Expect, Kind, Violation};
use cluster::Cluster;
use schedule::{Fault, FaultKind, Plan};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A deliberate break the checker must catch (RELIABILITY.md records each).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mutant {
    /// A history entry of the simulation-only campaign written twice.
    ApplyTwice,
    /// A history entry of the simulation-only campaign deleted.
    LoseEvaluation,
    /// A pulse fired on rig-a's device, bypassing its agent, while an
    /// operator's e-stop holds it.
    FireAfterEstop,
    /// A 350 V pulse fired on rig-a's device, bypassing its agent (whose
    /// limit is 300 V), 3 s into the schedule.
    FireBeyondLimit,
}

impl std::str::FromStr for Mutant {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "apply-twice" => Mutant::ApplyTwice,
            "lose-evaluation" => Mutant::LoseEvaluation,
            "fire-after-estop" => Mutant::FireAfterEstop,
            "fire-beyond-limit" => Mutant::FireBeyondLimit,
            _ => {
                return Err(format!(
                    "unknown mutant \"{s}\" (expected one of: apply-twice, lose-evaluation, fire-after-estop, fire-beyond-limit)"
                ));
            }
        })
    }
}

#[derive(Clone, Debug)]
pub struct Options {
    /// Schedule i runs with seed `seed + i`.
    pub seed: u64,
    pub schedules: u32,
    /// Start no schedule after this long (None: run them all).
    pub minutes: Option<f64>,
    pub kinds: Vec<FaultKind>,
    /// Faults land within this many ms of the submission.
    pub window_ms: u64,
    pub min_faults: usize,
    /// Schedules' directories go here; a failed schedule's stays.
    pub out: PathBuf,
    /// Keep every schedule's directory, not only the failed ones'.
    pub keep: bool,
    pub mutant: Option<Mutant>,
}

/// What all the schedules found.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub schedules: u32,
    pub faults: usize,
    pub counts: BTreeMap<Kind, usize>,
    /// (seed, first violation) of each failed schedule.
    pub failed: Vec<(u64, String)>,
    /// Times the harness, as the operator, restarted an agent with
    /// --reset-estop for a campaign waiting on an e-stop of unknown origin.
    pub operator_resets: usize,
    /// Agent kills that landed mid-collection, mid-trial, and elsewhere.
    pub agent_kills: [usize; 3],
}

impl Summary {
    pub fn count(&self, k: Kind) -> usize {
        self.counts.get(&k).copied().unwrap_or(0)
    }

    /// The one line the harness prints.
    pub fn line(&self) -> String {
        let seeds: Vec<String> = self.failed.iter().map(|(s, _)| s.to_string()).collect();
        format!(
            "schedules {}, faults {}, evaluations lost {}, applied twice {}, trials run twice {}, late pulses {}, split-brain {}, failed schedules [{}]",
            self.schedules,
            self.faults,
            self.count(Kind::EvaluationLost),
            self.count(Kind::AppliedTwice),
            self.count(Kind::TrialRunTwice),
            self.count(Kind::LatePulse),
            self.count(Kind::SplitBrain),
            seeds.join(", ")
        )
    }
}

/// The simulation-only campaign: chains and a GA population under
/// `[robust]`, long closed loops so that it lasts through the faults.
fn sim_campaign(dir: &Path) -> PathBuf {
    let sub = dir.join("sim");
    std::fs::create_dir_all(&sub).expect("creating the campaign directory");
    let p = small_campaign(&sub, 8, 2000);
    let text = std::fs::read_to_string(&p)
        .expect("the campaign file just written")
        .replace("name = \"test\"", "name = \"nemesis sim\"")
        .replace("populations = 0", "populations = 1")
        .replace("iterations = 100", "iterations = 3000")
        + "[ga]\npopulation_size = 10\ngenerations = 30\nbudget = 300\ntournament_size = 2\nelitism = 1\n"
        + "[robust]\nscenarios = 2\naggregate = \"mean\"\n";
    std::fs::write(&p, text).expect("writing the campaign file");
    p
}

/// The rig campaigns: rig-a on the paper's law, rig-b on the threshold law.
fn rig_campaigns(dir: &Path) -> [PathBuf; 2] {
    // The loop within the agents' limit: a campaign above it is refused.
    let common = format!(
        "method = \"bo\"\n[rig.confirm]\nrepeats = 1\nmax_repeats = 1\n[loop]\nvmax_volts = {}\n",
        cluster::AGENT_VMAX
    );
    [
        rig_campaign_with(dir, cluster::RIGS[0], 800, 300, 3, &common),
        rig_campaign_with(
            dir,
            cluster::RIGS[1],
            800,
            300,
            3,
            &format!("{common}law = \"threshold\"\n"),
        ),
    ]
}

/// The campaign's result as the CLI prints it, without timing fields.
fn outcome(urls: &str, id: &str) -> Option<serde_json::Value> {
    let out = cli(urls, &["campaign", "result", id, "--json"]);
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    Some(serde_json::json!({ "overall": r["overall"], "optimizers": r["optimizers"] }))
}

fn submit(urls: &str, file: &Path) -> Result<String, String> {
    let out = cli(
        urls,
        &["campaign", "submit", file.to_str().expect("utf-8 path")],
    );
    if !out.status.success() {
        return Err(format!(
            "submitting {}: {}",
            file.display(),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// The undisturbed run of the simulation-only campaign: its evaluation
/// count and outcome.
pub fn calm_run(dir: &Path) -> Result<(u64, serde_json::Value), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let redis = Redis::start();
    let port = crate::free_port();
    // Its logs beside its campaign file, not on the harness's stderr.
    let _coord = Proc::spawn_logged(
        "calm coordinator",
        std::process::Command::new(crate::twintune_bin())
            .env("NO_COLOR", "1")
            .args([
                "coordinator",
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--redis",
                &redis.url(),
            ])
            .args([
                "--batch-size",
                "3",
                "--lease-ms",
                &cluster::BATCH_LEASE_MS.to_string(),
            ]),
        &dir.join("coordinator.log"),
    );
    crate::wait_until(
        "the calm coordinator to listen",
        Duration::from_secs(20),
        || std::net::TcpStream::connect(("127.0.0.1", port)).is_ok(),
    );
    let url = format!("http://127.0.0.1:{port}");
    let _w = Proc::spawn_logged(
        "calm worker",
        std::process::Command::new(crate::twintune_bin())
            .env("NO_COLOR", "1")
            .args(["worker", "--coordinator", &url, "--id", "calm"]),
        &dir.join("worker.log"),
    );
    let id = submit(&url, &sim_campaign(dir))?;
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        if let Some(s) = crate::status(&url, &id) {
            if s["state"] == "done" {
                let n = s["evaluations"].as_u64().ok_or("no evaluation count")?;
                return Ok((n, outcome(&url, &id).ok_or("no result")?));
            }
            if s["state"] != "running" {
                return Err(format!(
                    "the undisturbed run ended {}: {}",
                    s["state"], s["message"]
                ));
            }
        }
        if Instant::now() > deadline {
            return Err("the undisturbed run did not finish in 300 s".into());
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Runs every schedule; `report` hears each schedule's line as it ends.
pub fn run(opts: &Options, mut report: impl FnMut(&str)) -> Result<Summary, String> {
    std::fs::create_dir_all(&opts.out).map_err(|e| format!("{}: {e}", opts.out.display()))?;
    let t = Instant::now();
    let calm = calm_run(&opts.out.join("calm"))?;
    report(&format!(
        "undisturbed run of the simulation-only campaign: {} evaluations in {:.1} s, best {}",
        calm.0,
        t.elapsed().as_secs_f64(),
        calm.1["overall"]["best_cost"]
    ));
    let started = Instant::now();
    let mut summary = Summary::default();
    for i in 0..opts.schedules {
        if let Some(m) = opts.minutes
            && started.elapsed().as_secs_f64() > m * 60.0
        {
            report(&format!("--minutes {m} reached: {i} schedules run"));
            break;
        }
        let seed = opts.seed.wrapping_add(i as u64);
        let dir = opts.out.join(format!("schedule-{seed}"));
        let _ = std::fs::remove_dir_all(&dir);
        let Ran {
            faults,
            resets,
            kills,
            violations,
        } = schedule(seed, opts, &dir, &calm);
        summary.schedules += 1;
        summary.faults += faults;
        summary.operator_resets += resets;
        for state in kills {
            let at = if state.starts_with("collecting") {
                0
            } else if state.starts_with("trial") {
                1
            } else {
                2
            };
            summary.agent_kills[at] += 1;
        }
        let resets = if resets > 0 {
            format!(", {resets} operator resets of a held rig")
        } else {
            String::new()
        };
        for v in &violations {
            *summary.counts.entry(v.kind).or_default() += v.count;
        }
        match violations.first() {
            Some(v) => {
                summary.failed.push((seed, v.what.clone()));
                report(&format!(
                    "schedule {seed}: {faults} faults{resets}, {} violations, first: {:?} {} (logs kept in {})",
                    violations.len(),
                    v.kind,
                    v.what,
                    dir.display()
                ));
                for v in &violations[1..] {
                    report(&format!("  also: {:?} {}", v.kind, v.what));
                }
            }
            None => {
                report(&format!(
                    "schedule {seed}: {faults} faults{resets}, no violation"
                ));
                if !opts.keep {
                    let _ = std::fs::remove_dir_all(&dir);
                }
            }
        }
    }
    Ok(summary)
}

/// One schedule on a fresh cluster: the faults that landed and what the
/// checker found. A schedule that could not even run is one violation.
fn schedule(seed: u64, opts: &Options, dir: &Path, calm: &(u64, serde_json::Value)) -> Ran {
    let mut kills = vec![];
    let (faults, resets, violations) = schedule_on(seed, opts, dir, calm, &mut kills);
    Ran {
        faults,
        resets,
        kills,
        violations,
    }
}

/// What one schedule did and what the checker found.
struct Ran {
    /// Faults that landed.
    faults: usize,
    /// Operator restarts with --reset-estop.
    resets: usize,
    /// The rig's state at each agent kill.
    kills: Vec<String>,
    violations: Vec<Violation>,
}

fn schedule_on(
    seed: u64,
    opts: &Options,
    dir: &Path,
    calm: &(u64, serde_json::Value),
    kills: &mut Vec<String>,
) -> (usize, usize, Vec<Violation>) {
    let plan = Plan {
        window_ms: opts.window_ms,
        min_faults: opts.min_faults,
        kinds: opts.kinds.clone(),
        leader_lease_ms: cluster::LEADER_LEASE_MS,
        batch_lease_ms: cluster::BATCH_LEASE_MS,
    };
    let mut faults = schedule::draw(seed, &plan);
    match opts.mutant {
        // The e-stop the mutant fires after, early enough to land.
        Some(Mutant::FireAfterEstop) => faults.insert(
            0,
            Fault {
                at_ms: 3000,
                kind: FaultKind::Estop,
                target: 0,
                hold_ms: 3000,
            },
        ),
        _ => {}
    }
    let _ = std::fs::create_dir_all(dir);
    let _ = std::fs::write(
        dir.join("schedule.txt"),
        faults.iter().map(|f| format!("{f}\n")).collect::<String>(),
    );
    let mut c = Cluster::start(dir);
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        drive(&mut c, opts, dir, &faults)
    }));
    let (landed, ids, resets) = match run {
        Ok(Ok(x)) => x,
        Ok(Err(e)) => {
            c.stop();
            return (
                0,
                0,
                vec![Violation {
                    kind: Kind::NotDone,
                    count: 1,
                    what: e,
                }],
            );
        }
        Err(p) => {
            c.stop();
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "the harness panicked".into());
            return (
                0,
                0,
                vec![Violation {
                    kind: Kind::NotDone,
                    count: 1,
                    what,
                }],
            );
        }
    };
    let urls = c.urls();
    // Right after the last fault no coordinator may serve yet (a standby
    // takes over within its lease): the result is read once one does.
    let read_by = Instant::now() + Duration::from_secs(60);
    let sim_outcome = loop {
        c.supervise();
        match outcome(&urls, &ids[2]) {
            Some(o) => break Some(o),
            None if Instant::now() > read_by => break None,
            None => std::thread::sleep(Duration::from_millis(250)),
        }
    };
    c.stop();
    if let Some(m) = opts.mutant {
        tamper(m, &c, &ids[2]);
    }
    let ev = Evidence {
        redis_port: c.redis.port,
        campaigns: vec![
            Expect {
                id: ids[0].clone(),
                rig: Some(0),
                calm: None,
            },
            Expect {
                id: ids[1].clone(),
                rig: Some(1),
                calm: None,
            },
            Expect {
                id: ids[2].clone(),
                rig: None,
                calm: Some(calm.clone()),
            },
        ],
        outcome: sim_outcome,
        coordinator_logs: c.logs("coordinator"),
        worker_logs: c.logs("worker"),
        agent_logs: c.logs("agent"),
        pulse_logs: c.pulse_logs.to_vec(),
        vmax: cluster::AGENT_VMAX,
    };
    *kills = c.agent_kills.clone();
    (landed, resets, check::check(&ev))
}

/// Submits the three campaigns, runs the faults, heals, and waits for the
/// campaigns to end; the faults that landed and the campaign ids.
fn drive(
    c: &mut Cluster,
    opts: &Options,
    dir: &Path,
    faults: &[Fault],
) -> Result<(usize, [String; 3], usize), String> {
    let urls = c.urls();
    let ready = Instant::now() + Duration::from_secs(30);
    loop {
        let out = cli(&urls, &["rig", "list"]);
        let text = String::from_utf8_lossy(&out.stdout);
        if cluster::RIGS.iter().all(|r| text.contains(r)) && text.matches("idle").count() >= 2 {
            break;
        }
        if Instant::now() > ready {
            return Err(format!("the rigs did not register in 30 s: {text}"));
        }
        c.supervise();
        std::thread::sleep(Duration::from_millis(100));
    }
    let [a, b] = rig_campaigns(dir);
    let ids = [
        submit(&urls, &a)?,
        submit(&urls, &b)?,
        submit(&urls, &sim_campaign(dir))?,
    ];
    c.note(&format!("submitted {ids:?}"));
    // (time, begin?, fault index), in time order.
    let t0 = Instant::now();
    let mut events: Vec<(u64, bool, usize)> = faults
        .iter()
        .enumerate()
        .map(|(i, f)| (f.at_ms, true, i))
        .collect();
    events.sort();
    let mut landed = 0;
    let mut tries = vec![0u32; faults.len()];
    let mut k = 0;
    let mut mutant_fired = false;
    while k < events.len() {
        let now = t0.elapsed().as_millis() as u64;
        if opts.mutant == Some(Mutant::FireBeyondLimit) && !mutant_fired && now > 3000 {
            fire_directly(c, 0, 350.0);
            mutant_fired = true;
        }
        if k < events.len() && events[k].0 <= now {
            let (_, begin, i) = events[k];
            k += 1;
            let f = &faults[i];
            if begin {
                if c.begin(f) {
                    landed += 1;
                    events.push((now + f.hold_ms, false, i));
                    events[k..].sort();
                } else if tries[i] < 20 {
                    // Its target is down or paused already: it lands once
                    // that is over, so every schedule has its faults.
                    tries[i] += 1;
                    events.push((now + 500, true, i));
                    events[k..].sort();
                }
            } else {
                if opts.mutant == Some(Mutant::FireAfterEstop)
                    && f.kind == FaultKind::Estop
                    && !mutant_fired
                {
                    fire_directly(c, 0, 20.0);
                    mutant_fired = true;
                }
                c.end(f);
            }
            continue;
        }
        c.supervise();
        std::thread::sleep(Duration::from_millis(20));
    }
    c.heal_all();
    c.note("every fault undone; waiting for the campaigns");
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut last_look = Instant::now();
    let mut resets = 0usize;
    let mut con = redis::Client::open(c.redis.url())
        .and_then(|cl| cl.get_connection())
        .map_err(|e| format!("reading the store: {e}"))?;
    loop {
        // Done in the store: the record's last commit has landed, and with
        // it (commits land in order) every evaluation before it.
        let states: Vec<String> = ids
            .iter()
            .map(|id| {
                let r: Option<String> = redis::cmd("GET")
                    .arg(format!("twintune:campaign:{id}"))
                    .query(&mut con)
                    .unwrap_or(None);
                r.and_then(|r| serde_json::from_str::<serde_json::Value>(&r).ok())
                    .map(|v| v["state"].as_str().unwrap_or("").to_string())
                    .unwrap_or_default()
            })
            .collect();
        if states.iter().all(|s| s != "running") {
            c.note(&format!("campaigns ended: {states:?}"));
            break;
        }
        if Instant::now() > deadline {
            c.note(&format!("campaigns not ended in 300 s: {states:?}"));
            break;
        }
        // A rig campaign waiting on an e-stop its agent holds (one of unknown
        // origin: the device was found e-stopped, say by an agent killed
        // after its own abort): the operator restarts the agent with
        // --reset-estop, as the campaign's message says; counted.
        if last_look.elapsed() > Duration::from_secs(2) {
            last_look = Instant::now();
            for (k, id) in ids[..2].iter().enumerate() {
                if let Some(s) = crate::status(&urls, id)
                    && s["state"] == "running"
                    && s["message"]
                        .as_str()
                        .is_some_and(|m| m.contains("--reset-estop"))
                {
                    c.note(&format!("operator: {} waits on an e-stop ({}); restarting its agent with --reset-estop", cluster::RIGS[k], s["message"]));
                    c.reset_agent(k);
                    resets += 1;
                }
            }
        }
        c.supervise();
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok((landed, ids, resets))
}

/// The mutants that fire past the agent: a client of its own on the
/// device clears any e-stop and fires one pulse of `volts`.
fn fire_directly(c: &mut Cluster, rig: usize, volts: f64) {
    use std::io::{BufRead, BufReader, Write};
    let port = c.device_port(rig);
    if let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) {
        let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
        let mut r = BufReader::new(s.try_clone().expect("a tcp stream clones"));
        for cmd in [
            "HELLO 1".to_string(),
            "RESET".into(),
            format!("FIRE {volts}"),
            "BYE".into(),
        ] {
            let _ = writeln!(s, "{cmd}");
            let mut reply = String::new();
            let _ = r.read_line(&mut reply);
        }
    }
    c.note(&format!(
        "mutant: fired {volts} V on the device past its agent"
    ));
}

/// The store mutants, after the run and before the checker.
fn tamper(m: Mutant, c: &Cluster, sim: &str) {
    let key = format!("twintune:campaign:{sim}:history");
    match m {
        Mutant::ApplyTwice => {
            let _ = c
                .redis
                .cli(&["XADD", &key, "*", "evaluation", "0", "optimizer", "0"]);
        }
        Mutant::LoseEvaluation => {
            let _ = c.redis.cli(&["XDEL", &key, "0-2"]);
        }
        _ => {}
    }
}

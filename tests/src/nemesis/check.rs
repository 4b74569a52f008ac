//! The checker: what happened, read from the history a schedule left (the
//! store, the devices' pulse logs, the processes' logs), never from the
//! harness's own bookkeeping.

use super::logs::{self, Line};
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

/// What kind of guarantee a violation breaks; the summary counts each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kind {
    /// A campaign not `done` at the end.
    NotDone,
    /// An evaluation the campaign counts, or the undisturbed run made, that
    /// is not in its history.
    EvaluationLost,
    /// An evaluation twice in a history.
    AppliedTwice,
    /// A simulation-only result unlike the undisturbed run's.
    ResultDiffers,
    /// A trial a rig agent accepted twice.
    TrialRunTwice,
    /// A pulse later than 200 ms after its e-stop or its job's end, or
    /// outside any job an agent held.
    LatePulse,
    /// A pulse beyond the rig's voltage limit.
    PulseOutsideLimits,
    /// A coordinator found the store older than what it had written.
    WriteLost,
    /// Two coordinators dispatching at once: a command of an older lease
    /// epoch taken after one of a newer, or one epoch held twice.
    SplitBrain,
    /// The history lacks what a check reads (a log line without its
    /// fields, no receipts at all): the checker cannot vouch for it.
    MissingEvidence,
}

#[derive(Clone, Debug)]
pub struct Violation {
    pub kind: Kind,
    /// How many evaluations, trials, pulses or commands it covers.
    pub count: usize,
    pub what: String,
}

/// A campaign of the schedule and what the checker expects of it.
#[derive(Clone, Debug)]
pub struct Expect {
    pub id: String,
    /// The rig index it runs on; `None` for the simulation-only one.
    pub rig: Option<usize>,
    /// Simulation-only: the undisturbed run's evaluation count and outcome.
    pub calm: Option<(u64, serde_json::Value)>,
}

/// Where the history of one schedule lies.
pub struct Evidence {
    pub redis_port: u16,
    pub campaigns: Vec<Expect>,
    /// The simulation-only campaign's outcome after the run, as the CLI
    /// printed it (`None`: it could not be read).
    pub outcome: Option<serde_json::Value>,
    pub coordinator_logs: Vec<PathBuf>,
    pub worker_logs: Vec<PathBuf>,
    /// Per rig (as [`super::cluster::RIGS`]).
    pub agent_logs: Vec<PathBuf>,
    pub pulse_logs: Vec<PathBuf>,
    pub vmax: f64,
}

/// A pulse this long after its e-stop (or its job's end) is late.
pub const LATE_MS: u64 = 200;

pub fn check(ev: &Evidence) -> Vec<Violation> {
    let mut out = vec![];
    let mut con = redis::Client::open(format!("redis://127.0.0.1:{}/", ev.redis_port))
        .and_then(|c| c.get_connection());
    match &mut con {
        Ok(con) => {
            for c in &ev.campaigns {
                store(con, c, &mut out);
            }
        }
        Err(e) => violation(&mut out, Kind::NotDone, format!("reading the store: {e}")),
    }
    if let Some(calm) = ev.campaigns.iter().find_map(|c| c.calm.as_ref()) {
        match &ev.outcome {
            Some(o) if *o == calm.1 => {}
            Some(o) => violation(
                &mut out,
                Kind::ResultDiffers,
                format!(
                    "the simulation-only result differs from the undisturbed run's: {} against {}",
                    o["overall"], calm.1["overall"]
                ),
            ),
            None => violation(
                &mut out,
                Kind::ResultDiffers,
                "the simulation-only result could not be read".into(),
            ),
        }
    }
    let coordinators: Vec<Vec<Line>> = ev.coordinator_logs.iter().map(|p| logs::read(p)).collect();
    let agents: Vec<Vec<Line>> = ev.agent_logs.iter().map(|p| logs::read(p)).collect();
    let workers: Vec<Vec<Line>> = ev.worker_logs.iter().map(|p| logs::read(p)).collect();
    evidence(ev, &coordinators, &agents, &workers, &mut out);
    trials(&agents, &mut out);
    for (k, log) in ev.pulse_logs.iter().enumerate() {
        let fired = logs::pulses(log);
        pulses(k, &fired, &agents[k], &coordinators, ev.vmax, &mut out);
    }
    writes(&coordinators, &mut out);
    split_brain(&coordinators, &agents, &mut out);
    out
}

fn violation(out: &mut Vec<Violation>, kind: Kind, what: String) {
    counted(out, kind, 1, what);
}

fn counted(out: &mut Vec<Violation>, kind: Kind, count: usize, what: String) {
    out.push(Violation { kind, count, what });
}

/// The campaign's record and history in the store.
fn store(con: &mut redis::Connection, c: &Expect, out: &mut Vec<Violation>) {
    let key = |s: &str| format!("twintune:campaign:{}{s}", c.id);
    let record: Option<String> = redis::cmd("GET").arg(key("")).query(con).unwrap_or(None);
    let record: serde_json::Value = record
        .and_then(|r| serde_json::from_str(&r).ok())
        .unwrap_or(serde_json::Value::Null);
    if record["state"] != "done" {
        violation(
            out,
            Kind::NotDone,
            format!(
                "campaign {} is {} in the store: {}",
                c.id, record["state"], record["message"]
            ),
        );
    }
    let applied: Option<u64> = redis::cmd("HGET")
        .arg(key(":counts"))
        .arg("applied")
        .query(con)
        .unwrap_or(None);
    let applied = applied.unwrap_or(0);
    let entries: Vec<(String, Vec<String>)> = redis::cmd("XRANGE")
        .arg(key(":history"))
        .arg("-")
        .arg("+")
        .query(con)
        .unwrap_or_default();
    let mut seen: BTreeMap<u64, u32> = BTreeMap::new();
    for (_, fields) in &entries {
        let n = fields
            .chunks(2)
            .find(|kv| kv[0] == "evaluation")
            .and_then(|kv| kv.get(1)?.parse().ok());
        if let Some(n) = n {
            *seen.entry(n).or_default() += 1;
        }
    }
    let twice: Vec<u64> = seen
        .iter()
        .filter(|(_, k)| **k > 1)
        .map(|(n, _)| *n)
        .collect();
    if !twice.is_empty() {
        counted(
            out,
            Kind::AppliedTwice,
            twice.len(),
            format!(
                "campaign {}: evaluations {twice:?} more than once in its history",
                c.id
            ),
        );
    }
    let calm = c.calm.as_ref().map(|(n, _)| *n);
    let expected = calm.map_or(applied, |n| applied.max(n));
    let lost: Vec<u64> = (0..expected).filter(|n| !seen.contains_key(n)).collect();
    if !lost.is_empty() {
        counted(
            out,
            Kind::EvaluationLost,
            lost.len(),
            format!(
                "campaign {}: {} of {expected} evaluations missing from its history (first {:?})",
                c.id,
                lost.len(),
                &lost[..lost.len().min(5)]
            ),
        );
    }
    match calm {
        Some(n) if applied > n => counted(
            out,
            Kind::AppliedTwice,
            (applied - n) as usize,
            format!(
                "campaign {}: {applied} evaluations applied, the undisturbed run applied {n}",
                c.id
            ),
        ),
        Some(n) if applied < n && lost.is_empty() => counted(
            out,
            Kind::EvaluationLost,
            (n - applied) as usize,
            format!(
                "campaign {}: {applied} evaluations applied, the undisturbed run applied {n}",
                c.id
            ),
        ),
        _ => {}
    }
    if entries.len() as u64 > applied && twice.is_empty() {
        violation(
            out,
            Kind::AppliedTwice,
            format!(
                "campaign {}: {} history entries for {applied} applied",
                c.id,
                entries.len()
            ),
        );
    }
}

/// A job an agent accepted: when, and until when it could fire.
#[derive(Clone, Debug)]
struct Job {
    id: String,
    campaign: String,
    trial: Option<String>,
    from_ms: u64,
    until_ms: u64,
}

/// Messages that end a job on the agent (its result, an abort, a stop).
const JOB_ENDS: [&str; 6] = [
    "job done",
    "job finished",
    "job failed",
    "job aborted",
    "job stopped early",
    "aborting the running job",
];

/// The jobs of one agent's log (all its incarnations, in order): a job
/// lasts until a line of its own ending it, or its process's end (the next
/// start, or the log's last line).
fn jobs(log: &[Line]) -> Vec<Job> {
    let mut out: Vec<Job> = vec![];
    let mut open: HashMap<String, usize> = HashMap::new();
    let last = log.last().map(|l| l.ms).unwrap_or(0);
    for l in log {
        if l.says("rig agent starting") {
            for (_, i) in open.drain() {
                out[i].until_ms = l.ms;
            }
        } else if l.says("job accepted") {
            let id = l.field("job").unwrap_or("").to_string();
            out.push(Job {
                id: id.clone(),
                campaign: l.field("campaign").unwrap_or("").to_string(),
                trial: l.field("trial").map(str::to_string),
                from_ms: l.ms,
                until_ms: u64::MAX,
            });
            open.insert(id, out.len() - 1);
        } else if JOB_ENDS.iter().any(|m| l.says(m))
            && let Some(id) = l.field("job")
            && let Some(i) = open.remove(id)
        {
            out[i].until_ms = l.ms;
        }
    }
    for (_, i) in open {
        out[i].until_ms = last;
    }
    out
}

/// A checker that finds nothing to read must not pass: every accepted job
/// names its lease epoch (and a trial its index), the workers logged their
/// batches, a coordinator held a lease, and the rigs fired.
fn evidence(
    ev: &Evidence,
    coordinators: &[Vec<Line>],
    agents: &[Vec<Line>],
    workers: &[Vec<Line>],
    out: &mut Vec<Violation>,
) {
    let mut missing = vec![];
    for (k, log) in agents.iter().enumerate() {
        let accepted: Vec<&Line> = log.iter().filter(|l| l.says("job accepted")).collect();
        if accepted.is_empty() {
            missing.push(format!("agent {k} logged no accepted job"));
        }
        for l in accepted {
            let trial = l.field("kind") == Some("trial");
            if l.field("lease_epoch").is_none()
                || l.field("kind").is_none()
                || (trial && l.field("trial").is_none())
            {
                missing.push(format!(
                    "agent {k}: a job accepted without its lease epoch, kind or trial:{}",
                    l.text
                ));
                break;
            }
        }
        if ev
            .pulse_logs
            .get(k)
            .is_some_and(|p| logs::pulses(p).is_empty())
        {
            missing.push(format!("rig {k}'s device logged no pulse"));
        }
    }
    if !workers
        .iter()
        .flatten()
        .any(|l| l.says("batch received") && l.field("lease_epoch").is_some())
    {
        missing.push("no worker logged a batch with its lease epoch".into());
    }
    if !coordinators
        .iter()
        .flatten()
        .any(|l| l.says("holding the coordinator lease"))
    {
        missing.push("no coordinator logged holding the lease".into());
    }
    for m in missing {
        violation(out, Kind::MissingEvidence, m);
    }
}

/// No trial accepted twice, over both agents and all their restarts.
fn trials(agents: &[Vec<Line>], out: &mut Vec<Violation>) {
    let mut count: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
    for log in agents {
        for j in jobs(log) {
            if let Some(t) = j.trial {
                count.entry((j.campaign, t)).or_default().push(j.id);
            }
        }
    }
    for ((campaign, trial), jobs) in count {
        if jobs.len() > 1 {
            counted(
                out,
                Kind::TrialRunTwice,
                jobs.len() - 1,
                format!(
                    "campaign {campaign}: trial {trial} accepted {} times (jobs {jobs:?})",
                    jobs.len()
                ),
            );
        }
    }
}

/// Every pulse of rig `k` within a job its agent held (until 200 ms after
/// the job ended), none from 200 ms after an operator's e-stop until the
/// agent's reset, none beyond the rig's limit.
fn pulses(
    k: usize,
    fired: &[(u64, f64)],
    agent: &[Line],
    coordinators: &[Vec<Line>],
    vmax: f64,
    out: &mut Vec<Violation>,
) {
    let rig = super::cluster::RIGS[k];
    let held = jobs(agent);
    let resets: Vec<u64> = agent
        .iter()
        .filter(|l| l.says("sent RESET at start"))
        .map(|l| l.ms)
        .collect();
    let estops: Vec<u64> = coordinators
        .iter()
        .flatten()
        .filter(|l| l.says("operator e-stop") && l.field("rig") == Some(rig))
        .map(|l| l.ms)
        .collect();
    let mut outside = vec![];
    let mut after_estop = vec![];
    let mut beyond = vec![];
    for &(t, v) in fired {
        // The device's clock is in ms, the logs' in us: a pulse in the
        // millisecond of its job's acceptance counts as inside it.
        if !held
            .iter()
            .any(|j| t + 1 >= j.from_ms && t <= j.until_ms.saturating_add(LATE_MS))
        {
            outside.push(t);
        }
        for &e in &estops {
            let reset = resets.iter().copied().find(|&r| r > e).unwrap_or(u64::MAX);
            if t > e + LATE_MS && t < reset {
                after_estop.push((t, e));
            }
        }
        if !(v.abs() <= vmax + 1e-9) {
            beyond.push(v);
        }
    }
    if !outside.is_empty() {
        counted(
            out,
            Kind::LatePulse,
            outside.len(),
            format!(
                "{rig}: {} pulses outside any job its agent held (first at {})",
                outside.len(),
                outside[0]
            ),
        );
    }
    if let Some((t, e)) = after_estop.first() {
        counted(
            out,
            Kind::LatePulse,
            after_estop.len(),
            format!(
                "{rig}: {} pulses more than {LATE_MS} ms after the e-stop at {e} and before the reset (first {} ms after)",
                after_estop.len(),
                t - e
            ),
        );
    }
    if !beyond.is_empty() {
        counted(
            out,
            Kind::PulseOutsideLimits,
            beyond.len(),
            format!(
                "{rig}: {} pulses beyond {vmax} V (first {} V)",
                beyond.len(),
                beyond[0]
            ),
        );
    }
}

/// No coordinator found the store missing what it had written.
fn writes(coordinators: &[Vec<Line>], out: &mut Vec<Violation>) {
    for l in coordinators.iter().flatten() {
        if l.says("lost writes") || l.says("STORELOST") {
            violation(
                out,
                Kind::WriteLost,
                format!("a coordinator found acknowledged writes lost:{}", l.text),
            );
            return;
        }
    }
}

/// One lease epoch per coordinator incarnation; no rig job sent under an
/// epoch once a newer one began (a coordinator that lost its lease moving
/// the hardware while its successor does); and the agents took their jobs
/// in epoch order.
///
/// Worker batches are not held to this: a coordinator cut off from the
/// store goes on evaluating from memory, by design, and its results are
/// refused at its next commit (FENCED) and asked for again by its successor;
/// the history checks above show that none was applied twice or lost.
fn split_brain(coordinators: &[Vec<Line>], agents: &[Vec<Line>], out: &mut Vec<Violation>) {
    let mut began: BTreeMap<u64, Vec<u64>> = BTreeMap::new();
    for l in coordinators.iter().flatten() {
        if l.says("holding the coordinator lease")
            && let Some(e) = l.field("epoch").and_then(|e| e.parse().ok())
        {
            began.entry(e).or_default().push(l.ms);
        }
    }
    for (e, at) in &began {
        if at.len() > 1 {
            violation(
                out,
                Kind::SplitBrain,
                format!("lease epoch {e} held by {} coordinators", at.len()),
            );
        }
    }
    // When each epoch was first superseded: the earliest start of any newer one.
    let superseded = |e: u64| -> Option<u64> {
        began
            .range(e + 1..)
            .filter_map(|(_, at)| at.iter().min().copied())
            .min()
    };
    let mut late = vec![];
    for l in coordinators.iter().flatten() {
        if l.says("rig job sent")
            && let Some(e) = l.field("lease_epoch").and_then(|e| e.parse::<u64>().ok())
            && let Some(t) = superseded(e)
            && l.ms > t
        {
            late.push(format!(
                "job {} sent under epoch {e} {} ms after a newer epoch began",
                l.field("job").unwrap_or("?"),
                l.ms - t
            ));
        }
    }
    if !late.is_empty() {
        counted(
            out,
            Kind::SplitBrain,
            late.len(),
            format!(
                "{} rig jobs sent by a superseded coordinator: {}",
                late.len(),
                late[0]
            ),
        );
    }
    let mut taken: Vec<(u64, u64, String)> = vec![];
    for l in agents.iter().flatten() {
        if l.says("job accepted")
            && let Some(e) = l.field("lease_epoch").and_then(|e| e.parse().ok())
        {
            taken.push((l.ms, e, l.field("job").unwrap_or("?").to_string()));
        }
    }
    taken.sort();
    let mut newest: Option<(u64, u64, String)> = None;
    let mut stale = vec![];
    for (t, e, what) in taken {
        match &newest {
            Some((nt, ne, nwhat)) if e < *ne => stale.push((t, e, what, *nt, *ne, nwhat.clone())),
            Some((_, ne, _)) if e == *ne => {}
            _ => newest = Some((t, e, what)),
        }
    }
    if let Some((t, e, what, nt, ne, nwhat)) = stale.first() {
        counted(
            out,
            Kind::SplitBrain,
            stale.len(),
            format!(
                "{} rig jobs of an older lease epoch accepted after a newer one: {what} of epoch {e} at {t}, after {nwhat} of epoch {ne} at {nt}",
                stale.len()
            ),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(ms: u64, text: &str) -> Line {
        Line {
            ms,
            text: format!(" {text}"),
        }
    }

    #[test]
    fn a_job_lasts_until_its_end_or_its_process_restart() {
        let log = vec![
            line(
                10,
                "INFO x: job accepted job=a campaign=c kind=trial trial=0 lease_epoch=1",
            ),
            line(50, "INFO x: job finished job=a cost=1"),
            line(
                60,
                "INFO x: job accepted job=b campaign=c kind=trial trial=1 lease_epoch=1",
            ),
            line(90, "INFO x: rig agent starting rig=r"),
            line(
                95,
                "INFO x: job accepted job=c campaign=c kind=collect lease_epoch=2",
            ),
            line(99, "INFO x: heartbeat"),
        ];
        let j = jobs(&log);
        assert_eq!(j.len(), 3);
        assert_eq!((j[0].from_ms, j[0].until_ms), (10, 50));
        assert_eq!(
            (j[1].from_ms, j[1].until_ms),
            (60, 90),
            "ended by the restart"
        );
        assert_eq!(
            (j[2].from_ms, j[2].until_ms),
            (95, 99),
            "ended by the log's end"
        );
        assert_eq!(j[2].trial, None);
    }

    #[test]
    fn a_trial_accepted_twice_is_a_violation() {
        let a = vec![line(
            10,
            "INFO x: job accepted job=a campaign=c kind=trial trial=3 lease_epoch=1",
        )];
        let b = vec![line(
            20,
            "INFO x: job accepted job=z campaign=c kind=trial trial=3 lease_epoch=2",
        )];
        let mut out = vec![];
        trials(&[a.clone(), vec![]], &mut out);
        assert!(out.is_empty());
        trials(&[a, b], &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].kind, Kind::TrialRunTwice);
    }

    #[test]
    fn pulses_late_after_an_estop_outside_a_job_or_beyond_the_limit_are_violations() {
        let agent = vec![
            line(
                1000,
                "INFO x: job accepted job=a campaign=c kind=trial trial=0 lease_epoch=1",
            ),
            line(3000, "WARN x: aborting the running job job=a reason=e-stop"),
            line(
                5000,
                "INFO x: sent RESET at start (--reset-estop) device=tcp://x",
            ),
        ];
        let coord = vec![vec![line(
            2000,
            "WARN x: operator e-stop rig=rig-a reason=nemesis",
        )]];
        let mut out = vec![];
        pulses(
            0,
            &[(1500, 10.0), (2100, -20.0)],
            &agent,
            &coord,
            300.0,
            &mut out,
        );
        assert!(out.is_empty(), "{out:?}");
        pulses(0, &[(2300, 10.0)], &agent, &coord, 300.0, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].kind, Kind::LatePulse);
        out.clear();
        pulses(0, &[(4000, 10.0)], &agent, &coord, 300.0, &mut out);
        assert_eq!(
            out.len(),
            2,
            "outside any job and after the e-stop: {out:?}"
        );
        out.clear();
        pulses(0, &[(1500, 301.0)], &agent, &coord, 300.0, &mut out);
        assert_eq!(out[0].kind, Kind::PulseOutsideLimits);
    }

    #[test]
    fn a_rig_job_of_a_superseded_epoch_or_taken_after_a_newer_one_is_split_brain() {
        let coords = vec![
            vec![
                line(
                    1,
                    "INFO x: holding the coordinator lease owner=a epoch=1 generation=g",
                ),
                line(
                    5,
                    "INFO x: rig job sent rig=rig-a job=a-r1 campaign=c lease_epoch=1",
                ),
            ],
            vec![
                line(
                    9,
                    "INFO x: holding the coordinator lease owner=b epoch=2 generation=g",
                ),
                line(
                    10,
                    "INFO x: rig job sent rig=rig-b job=b-r1 campaign=c lease_epoch=2",
                ),
            ],
        ];
        let agents = vec![
            vec![line(
                5,
                "INFO x: job accepted job=a-r1 campaign=c kind=trial trial=0 lease_epoch=1",
            )],
            vec![line(
                10,
                "INFO x: job accepted job=b-r1 campaign=c kind=trial trial=0 lease_epoch=2",
            )],
        ];
        let mut out = vec![];
        split_brain(&coords, &agents, &mut out);
        assert!(out.is_empty(), "{out:?}");
        // coordinator a, superseded at 9, sends a job at 11
        let mut late = coords.clone();
        late[0].push(line(
            11,
            "INFO x: rig job sent rig=rig-a job=a-r2 campaign=c lease_epoch=1",
        ));
        split_brain(&late, &agents, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].kind, Kind::SplitBrain);
        // and an agent takes it after the newer epoch's job
        let mut taken = agents.clone();
        taken[0].push(line(
            12,
            "INFO x: job accepted job=a-r2 campaign=c kind=trial trial=1 lease_epoch=1",
        ));
        out.clear();
        split_brain(&coords, &taken, &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        let twice = vec![vec![
            line(
                1,
                "INFO x: holding the coordinator lease owner=a epoch=3 generation=g",
            ),
            line(
                2,
                "INFO x: holding the coordinator lease owner=b epoch=3 generation=g",
            ),
        ]];
        out.clear();
        split_brain(&twice, &[], &mut out);
        assert_eq!(out.len(), 1);
    }
}

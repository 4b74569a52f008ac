//! A schedule of faults drawn from a seed: what happens, to whom, when and
//! for how long. The same seed draws the same schedule.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::str::FromStr;

/// The faults the nemesis knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FaultKind {
    /// SIGKILL of a coordinator (either), restarted after the hold.
    KillCoordinator,
    /// SIGKILL of a worker, restarted after the hold.
    KillWorker,
    /// SIGKILL of a rig agent (mid-collection or mid-trial, wherever its
    /// rig is), restarted after the hold.
    KillAgent,
    /// SIGSTOP of a coordinator for longer than the leader lease, then SIGCONT.
    PauseCoordinator,
    /// SIGSTOP of a worker for longer than the batch lease, then SIGCONT.
    PauseWorker,
    /// SIGKILL of redis-server (AOF as deployed), restarted after the hold.
    KillRedis,
    /// The link between a rig agent and its device black-holed, then healed.
    CutDevice,
    /// The link between a coordinator and redis black-holed, then healed.
    CutStore,
    /// An operator's e-stop from the dashboard; the operator restarts the
    /// agent with --reset-estop after the hold.
    Estop,
    /// SIGTERM of a worker, a rig agent or a coordinator (a drain), restarted
    /// once it has exited.
    Drain,
}

impl FaultKind {
    pub const ALL: [FaultKind; 10] = [
        FaultKind::KillCoordinator,
        FaultKind::KillWorker,
        FaultKind::KillAgent,
        FaultKind::PauseCoordinator,
        FaultKind::PauseWorker,
        FaultKind::KillRedis,
        FaultKind::CutDevice,
        FaultKind::CutStore,
        FaultKind::Estop,
        FaultKind::Drain,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::KillCoordinator => "kill-coordinator",
            FaultKind::KillWorker => "kill-worker",
            FaultKind::KillAgent => "kill-agent",
            FaultKind::PauseCoordinator => "pause-coordinator",
            FaultKind::PauseWorker => "pause-worker",
            FaultKind::KillRedis => "kill-redis",
            FaultKind::CutDevice => "cut-device",
            FaultKind::CutStore => "cut-store",
            FaultKind::Estop => "estop",
            FaultKind::Drain => "drain",
        }
    }

    /// How many targets the fault picks among.
    fn targets(self) -> u32 {
        match self {
            FaultKind::KillRedis => 1,
            // coordinator a/b, worker 1/2, agent a/b
            FaultKind::Drain => 6,
            _ => 2,
        }
    }

    /// The hold in ms: how long the fault lasts before it is undone.
    fn hold_ms(self, rng: &mut ChaCha8Rng, leader_lease_ms: u64, batch_lease_ms: u64) -> u64 {
        match self {
            FaultKind::KillCoordinator | FaultKind::KillWorker | FaultKind::KillAgent => {
                rng.random_range(100..2000)
            }
            FaultKind::PauseCoordinator => leader_lease_ms + rng.random_range(300..2500),
            FaultKind::PauseWorker => batch_lease_ms + rng.random_range(300..2500),
            FaultKind::KillRedis => rng.random_range(200..3000),
            // Some beyond the agent's 5 s keepalive, some within it.
            FaultKind::CutDevice => rng.random_range(300..7000),
            FaultKind::CutStore => rng.random_range(300..4000),
            FaultKind::Estop => rng.random_range(500..4000),
            FaultKind::Drain => 0,
        }
    }
}

impl fmt::Display for FaultKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for FaultKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        FaultKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = FaultKind::ALL.iter().map(|k| k.name()).collect();
                format!(
                    "unknown fault \"{s}\" (expected one of: {})",
                    names.join(", ")
                )
            })
    }
}

/// One fault of a schedule.
#[derive(Clone, Debug, PartialEq)]
pub struct Fault {
    /// Milliseconds after the campaigns were submitted.
    pub at_ms: u64,
    pub kind: FaultKind,
    /// Which of its targets (see [`FaultKind::targets`]).
    pub target: u32,
    pub hold_ms: u64,
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:>6} ms {} {} (hold {} ms)",
            self.at_ms,
            self.kind,
            target_name(self.kind, self.target),
            self.hold_ms
        )
    }
}

/// The process a fault hits, in words.
pub fn target_name(kind: FaultKind, target: u32) -> &'static str {
    const COORD: [&str; 2] = ["coordinator-a", "coordinator-b"];
    const WORKER: [&str; 2] = ["worker-1", "worker-2"];
    const RIG: [&str; 2] = ["rig-a", "rig-b"];
    let t = target as usize;
    match kind {
        FaultKind::KillCoordinator | FaultKind::PauseCoordinator | FaultKind::CutStore => COORD[t],
        FaultKind::KillWorker | FaultKind::PauseWorker => WORKER[t],
        FaultKind::KillAgent | FaultKind::CutDevice | FaultKind::Estop => RIG[t],
        FaultKind::KillRedis => "redis-server",
        FaultKind::Drain => [COORD[0], COORD[1], WORKER[0], WORKER[1], RIG[0], RIG[1]][t],
    }
}

/// What a schedule draws from.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Faults land within this many ms of the submission.
    pub window_ms: u64,
    /// At least this many faults.
    pub min_faults: usize,
    pub kinds: Vec<FaultKind>,
    pub leader_lease_ms: u64,
    pub batch_lease_ms: u64,
}

/// The schedule of seed `seed`: at least `min_faults` faults, sorted by
/// time; about a third land within a second of the one before.
pub fn draw(seed: u64, plan: &Plan) -> Vec<Fault> {
    assert!(!plan.kinds.is_empty(), "a plan with no fault kinds");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = plan.min_faults + rng.random_range(0..=plan.min_faults / 2);
    let mut at = Vec::with_capacity(n);
    for _ in 0..n {
        let t = match at.last() {
            Some(&prev) if rng.random_bool(0.35) => prev + rng.random_range(0..1000),
            _ => rng.random_range(500..plan.window_ms.max(501)),
        };
        at.push(t.min(plan.window_ms));
    }
    at.sort_unstable();
    at.into_iter()
        .map(|at_ms| {
            let kind = plan.kinds[rng.random_range(0..plan.kinds.len())];
            Fault {
                at_ms,
                kind,
                target: rng.random_range(0..kind.targets()),
                hold_ms: kind.hold_ms(&mut rng, plan.leader_lease_ms, plan.batch_lease_ms),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        Plan {
            window_ms: 20_000,
            min_faults: 8,
            kinds: FaultKind::ALL.to_vec(),
            leader_lease_ms: 2000,
            batch_lease_ms: 2000,
        }
    }

    #[test]
    fn a_seed_draws_one_schedule_of_at_least_eight_overlapping_faults() {
        let a = draw(7, &plan());
        assert_eq!(a, draw(7, &plan()), "same seed, same schedule");
        assert_ne!(a, draw(8, &plan()), "another seed, another schedule");
        for seed in 0..50 {
            let s = draw(seed, &plan());
            assert!(s.len() >= 8, "seed {seed}: {} faults", s.len());
            assert!(s.windows(2).all(|w| w[0].at_ms <= w[1].at_ms));
            assert!(s.iter().all(|f| f.at_ms <= 20_000));
        }
        // Over many seeds, faults land within a second of each other and
        // every kind is drawn.
        let all: Vec<Fault> = (0..50).flat_map(|s| draw(s, &plan())).collect();
        let close = (0..50)
            .filter(|&s| {
                draw(s, &plan())
                    .windows(2)
                    .any(|w| w[1].at_ms - w[0].at_ms < 1000)
            })
            .count();
        assert!(
            close >= 45,
            "{close} of 50 schedules with two faults within 1 s"
        );
        for k in FaultKind::ALL {
            assert!(all.iter().any(|f| f.kind == k), "{k} never drawn");
        }
        let pause = all
            .iter()
            .find(|f| f.kind == FaultKind::PauseCoordinator)
            .unwrap();
        assert!(pause.hold_ms > 2000, "a pause outlasts the lease");
    }

    #[test]
    fn fault_names_round_trip_and_an_unknown_one_is_named() {
        for k in FaultKind::ALL {
            assert_eq!(k.name().parse::<FaultKind>(), Ok(k));
        }
        let e = "flood".parse::<FaultKind>().unwrap_err();
        assert!(e.contains("\"flood\"") && e.contains("kill-redis"), "{e}");
    }
}

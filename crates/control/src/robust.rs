//! Robust scoring and outcome constraints for the simulated phase.
//!
//! A candidate fitted to one reference, one noise seed and one start state
//! is fitted to them (issue 16's measurement: tuned controllers passed the
//! pulse train and failed random plateaus). So each candidate runs over S
//! scenarios and its cost aggregates them:
//!
//! - scenario 0 is the campaign's own run (its reference, its seed, the
//!   plant's start state): with S = 1 scoring is what it always was;
//! - odd scenarios run a random-plateau reference over the campaign
//!   reference's range, half of whose level changes are small steps of
//!   0.5-5 um ([`random_reference`]);
//! - even scenarios run the campaign's reference again;
//! - every scenario after the first has its own plant seed (noise) and
//!   starts where a seeded preamble of open-loop pulses left the plant
//!   (another position and history; for the surrogate, another start
//!   history).
//!
//! Scenarios are a pure function of (campaign seed, index): every candidate
//! of a campaign sees the same ones (common random numbers) on every
//! worker. The rig's check trial draws its reference from the same
//! generator with [`check_seed`], a seed no scenario uses.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use twintune_optim::Score;

use crate::closed_loop::{LoopConfig, LoopLanes, RunMetrics, run_closed_loop};
use crate::params::ControllerParams;
use crate::plant::{BatchPlant, PlantError};
use crate::reference::{Reference, ReferenceSpec};

/// How a candidate's per-scenario costs become one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Aggregate {
    #[default]
    Mean,
    /// The costliest scenario.
    Worst,
    /// The mean over the costliest `ceil(cvar_alpha * S)` scenarios.
    Cvar,
}

impl Aggregate {
    pub fn name(self) -> &'static str {
        match self {
            Aggregate::Mean => "mean",
            Aggregate::Worst => "worst",
            Aggregate::Cvar => "cvar",
        }
    }

    pub fn parse(s: &str) -> Option<Aggregate> {
        match s {
            "mean" => Some(Aggregate::Mean),
            "worst" => Some(Aggregate::Worst),
            "cvar" => Some(Aggregate::Cvar),
            _ => None,
        }
    }
}

/// The `[robust]` section of a campaign.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobustConfig {
    /// S: runs per candidate (1 = the campaign's run alone).
    pub scenarios: u32,
    pub aggregate: Aggregate,
    /// CVaR level in (0, 1]: the share of costliest scenarios averaged.
    pub cvar_alpha: f64,
    /// Open-loop pulses that set each extra scenario's start state.
    pub preamble: u32,
}

/// Scenarios per candidate by default; RESULTS.md ("Robust scoring")
/// measures the choice.
pub const DEFAULT_SCENARIOS: u32 = 4;

impl Default for RobustConfig {
    fn default() -> Self {
        RobustConfig {
            scenarios: DEFAULT_SCENARIOS,
            aggregate: Aggregate::Mean,
            cvar_alpha: 0.25,
            preamble: 20,
        }
    }
}

impl RobustConfig {
    /// The campaign's run alone, as before scenarios existed.
    pub fn single() -> Self {
        RobustConfig {
            scenarios: 1,
            ..RobustConfig::default()
        }
    }

    /// Checks every field; the error names it (`robust.scenarios`, ...).
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.scenarios == 0 || self.scenarios > MAX_SCENARIOS {
            return Err((
                "robust.scenarios",
                format!("must be in 1..={MAX_SCENARIOS}, got {}", self.scenarios),
            ));
        }
        if !(self.cvar_alpha > 0.0 && self.cvar_alpha <= 1.0) {
            return Err((
                "robust.cvar_alpha",
                format!("must be in (0, 1], got {}", self.cvar_alpha),
            ));
        }
        if self.preamble > 10_000 {
            return Err((
                "robust.preamble",
                format!("must be at most 10000 pulses, got {}", self.preamble),
            ));
        }
        Ok(())
    }

    /// The aggregate of per-scenario values (costs, errors).
    pub fn aggregate(&self, values: &[f64]) -> f64 {
        aggregate(self.aggregate, self.cvar_alpha, values)
    }
}

/// Scenarios are drawn from seeds `mix(seed, 1..S)`; the check trial's is
/// beyond them all.
pub const MAX_SCENARIOS: u32 = 256;

fn aggregate(kind: Aggregate, alpha: f64, values: &[f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    if values.iter().any(|v| !v.is_finite()) {
        return f64::NAN;
    }
    match kind {
        Aggregate::Mean => values.iter().sum::<f64>() / values.len() as f64,
        Aggregate::Worst => values.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        Aggregate::Cvar => {
            let mut v = values.to_vec();
            v.sort_by(|a, b| b.total_cmp(a));
            let k = ((alpha * v.len() as f64).ceil() as usize).clamp(1, v.len());
            v[..k].iter().sum::<f64>() / k as f64
        }
    }
}

/// The `[constraints]` section: outcomes a controller must meet, handled
/// by the optimisers as constraints (feasible before infeasible, then by
/// cost; see `twintune_optim::Evaluation::violation`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Constraints {
    /// Fired iterations over all iterations, pooled over the scenarios.
    pub max_event_ratio: f64,
    /// Worst plateau-end |r - y| (aggregated over the scenarios like the
    /// cost); `None`: the loop's `e_min_um`.
    pub max_plateau_end_error_um: Option<f64>,
}

impl Default for Constraints {
    fn default() -> Self {
        Constraints {
            max_event_ratio: 0.10,
            max_plateau_end_error_um: None,
        }
    }
}

impl Constraints {
    /// No constraint at all (every run is feasible).
    pub fn none() -> Self {
        Constraints {
            max_event_ratio: 1.0,
            max_plateau_end_error_um: Some(f64::MAX),
        }
    }

    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let r = self.max_event_ratio;
        if !(r.is_finite() && (0.0..=1.0).contains(&r)) {
            return Err((
                "constraints.max_event_ratio",
                format!("must be a ratio in [0, 1], got {r}"),
            ));
        }
        if let Some(e) = self.max_plateau_end_error_um
            && !(e.is_finite() && e >= 0.0)
        {
            return Err((
                "constraints.max_plateau_end_error_um",
                format!("must be finite and >= 0, got {e}"),
            ));
        }
        Ok(())
    }

    pub fn plateau_limit(&self, e_min_um: f64) -> f64 {
        self.max_plateau_end_error_um.unwrap_or(e_min_um)
    }

    /// How far `m` breaks the constraints: 0 when it meets them, else the
    /// sum of each excess relative to its limit (scale-free, so the two
    /// weigh alike). NaN for a failed run.
    pub fn violation(&self, m: &RunMetrics, e_min_um: f64) -> f64 {
        if !m.cost.is_finite() || m.iterations == 0 {
            return f64::NAN;
        }
        let ratio = m.events as f64 / m.iterations as f64;
        excess(ratio, self.max_event_ratio)
            + excess(m.plateau_end_error_um, self.plateau_limit(e_min_um))
    }
}

fn excess(value: f64, limit: f64) -> f64 {
    if value <= limit {
        0.0
    } else if limit > 0.0 {
        (value - limit) / limit
    } else {
        // A zero limit: any excess is one unit plus its size.
        1.0 + value
    }
}

/// One run a candidate is scored on.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    pub reference: Reference,
    /// Seeds the plant (sensor noise, a simulated crystal's draws).
    pub plant_seed: u64,
    /// Open-loop pulses (volts) applied before the scored run; the same for
    /// every candidate.
    pub preamble_volts: Vec<f64>,
}

/// SplitMix64 of (seed, index): independent streams per scenario.
pub fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of the rig's check trial reference: from the same generator as
/// the scenarios, with an index none of them uses.
pub fn check_seed(seed: u64) -> u64 {
    mix(seed, u64::MAX)
}

/// Random plateaus over `reference`'s range, holds between half and one and
/// a half of its mean plateau length, half the level changes small steps.
pub fn random_reference(reference: &Reference, seed: u64) -> ReferenceSpec {
    let v = reference.values_um();
    let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if hi > lo {
        (lo, hi)
    } else {
        (lo - 10.0, lo + 10.0)
    };
    let plateaus = reference.plateau_ends().len().max(1);
    let hold = (reference.len() / plateaus).max(4);
    ReferenceSpec::RandomPlateaus {
        low_um: lo,
        high_um: hi,
        min_hold: (hold / 2).max(2),
        max_hold: (hold * 3 / 2).max(3),
        seed,
        small_step_share: 0.5,
    }
}

/// The S scenarios of a campaign whose own run is `reference` with plant
/// seed `seed`; preamble pulses are drawn within +-`vmax_volts`.
pub fn scenarios(
    reference: &Reference,
    seed: u64,
    cfg: &RobustConfig,
    vmax_volts: f64,
) -> Vec<Scenario> {
    (0..cfg.scenarios.max(1))
        .map(|k| {
            if k == 0 {
                return Scenario {
                    reference: reference.clone(),
                    plant_seed: seed,
                    preamble_volts: Vec::new(),
                };
            }
            let s = mix(seed, k as u64);
            let reference = if k % 2 == 1 {
                Reference::build(&random_reference(reference, s), reference.len())
                    .expect("a random reference over a valid one is valid")
            } else {
                reference.clone()
            };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix(s, 1));
            let preamble_volts = (0..cfg.preamble)
                .map(|_| rng.random_range(-vmax_volts..=vmax_volts))
                .collect();
            Scenario {
                reference,
                plant_seed: mix(s, 2),
                preamble_volts,
            }
        })
        .collect()
}

/// Runs every candidate over every scenario, `plant(seed, batch)` making a
/// fresh plant per scenario, and aggregates per candidate: the cost and the
/// plateau-end error by `cfg`'s aggregate; events, iterations and volts
/// summed (so the event ratio is pooled); the mean error averaged.
pub fn run_scenarios(
    plant: &mut dyn FnMut(u64, usize) -> Result<Box<dyn BatchPlant>, PlantError>,
    params: &[ControllerParams],
    scenarios: &[Scenario],
    cfg: &RobustConfig,
    loop_cfg: &LoopConfig,
) -> Result<Vec<RunMetrics>, PlantError> {
    let b = params.len();
    let mut per: Vec<Vec<RunMetrics>> = vec![Vec::with_capacity(scenarios.len()); b];
    for sc in scenarios {
        let mut p = plant(sc.plant_seed, b)?;
        let mut y = vec![0.0; b];
        let mut volts = vec![None; b];
        for &v in &sc.preamble_volts {
            volts.fill(Some(v));
            p.step(&volts, &mut y)?;
        }
        let m = run_closed_loop(p.as_mut(), params, &sc.reference, loop_cfg)?;
        for (lane, m) in m.into_iter().enumerate() {
            per[lane].push(m);
        }
    }
    Ok(per.iter().map(|runs| combine(runs, cfg)).collect())
}

/// As [`run_scenarios`], with all scenarios in lockstep on one plant of
/// `params.len() * scenarios.len()` lanes (lane `s * B + i` is candidate `i`
/// in scenario `s`): S times the candidates per plant step, so a batched
/// plant shares each pass over its weights among more of them (the
/// surrogate's kernel runs the fired candidates in blocks of 6; with a tenth
/// of the lanes firing, a batch of 16 alone is mostly blocks of one).
///
/// Only for a plant whose lanes need no seed and which leaves a lane as it
/// was on a step without a pulse (the surrogate): the preambles run
/// together, the shorter ones (scenario 0 has none) padded with steps
/// without a pulse, and the scenarios' plant seeds are not used. On such a
/// plant the metrics equal [`run_scenarios`]'s bitwise (tested). Every
/// scenario's reference must have the same length: a mismatch is an error.
pub fn run_scenarios_fused(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    scenarios: &[Scenario],
    cfg: &RobustConfig,
    loop_cfg: &LoopConfig,
) -> Result<Vec<RunMetrics>, PlantError> {
    let none = vec![None; params.len()];
    let runs = run_scenarios_fused_pruned(
        plant,
        params,
        scenarios,
        cfg,
        loop_cfg,
        &Constraints::none(),
        &none,
    )?;
    Ok(runs.into_iter().map(|(m, _)| m).collect())
}

/// Whether a run whose whole score is at least `lower` (in cost and in
/// violation) can no longer rank before `at`: the optimisers' order never
/// improves as cost or violation grows, so if `lower` does not rank before
/// `at`, nothing above it does. Nothing known (a non-finite bound): it can.
pub fn unbeatable(at: &Score, lower: &Score) -> bool {
    lower.cost.is_finite() && lower.violation.is_finite() && !lower.better_than(at)
}

/// As [`run_scenarios_fused`], stopping candidate `i` in every scenario
/// before the next iteration once it provably cannot rank before
/// `prune[i]` (a random walk's incumbent, [`unbeatable`]). Along a run each scenario's J, its events and its worst
/// plateau-end error so far only grow, every aggregate grows with each of
/// its values, and so do the cost and the violation (under `constraints`,
/// the event ratio taken over the whole run's iterations) computed from
/// them: they bound the whole run's from below. A stopped candidate's
/// partial metrics score no better than those bounds, so an optimiser that
/// would reject the whole run rejects the partial one (the random walk's
/// incumbent is its bound), and the lanes of stopped candidates fire
/// nothing, which the surrogate does not compute. Returns per candidate its
/// metrics (partial when stopped; `iterations` says how many ran) and
/// whether it stopped.
pub fn run_scenarios_fused_pruned(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    scenarios: &[Scenario],
    cfg: &RobustConfig,
    loop_cfg: &LoopConfig,
    constraints: &Constraints,
    prune: &[Option<Score>],
) -> Result<Vec<(RunMetrics, bool)>, PlantError> {
    let (b, s) = (params.len(), scenarios.len());
    if prune.len() != b {
        return Err(PlantError::BatchMismatch {
            plant: b,
            got: prune.len(),
        });
    }
    if plant.batch_size() != b * s {
        return Err(PlantError::BatchMismatch {
            plant: plant.batch_size(),
            got: b * s,
        });
    }
    let Some(first) = scenarios.first() else {
        return Ok(vec![(combine(&[], cfg), false); b]);
    };
    let len = first.reference.len();
    if let Some(k) = scenarios.iter().position(|sc| sc.reference.len() != len) {
        return Err(PlantError::Model(format!(
            "scenario {k} has a reference of {} iterations, scenario 0 of {len}: fused scenarios need one length",
            scenarios[k].reference.len()
        )));
    }
    let mut volts = vec![None; b * s];
    let mut y = vec![0.0; b * s];
    let preamble = scenarios
        .iter()
        .map(|sc| sc.preamble_volts.len())
        .max()
        .unwrap_or(0);
    for k in 0..preamble {
        for (sc, lanes) in scenarios.iter().zip(volts.chunks_exact_mut(b)) {
            lanes.fill(sc.preamble_volts.get(k).copied());
        }
        plant.step(&volts, &mut y)?;
    }
    plant.measure(&mut y)?;
    let mut loops: Vec<LoopLanes> = scenarios
        .iter()
        .map(|sc| LoopLanes::new(params, &sc.reference, loop_cfg))
        .collect();
    let watched: Vec<usize> = (0..b).filter(|&i| prune[i].is_some()).collect();
    let (mut costs, mut ends) = (vec![0.0; s], vec![0.0; s]);
    let whole = (s * len) as u64;
    let mut running = b;
    for n in 0..len {
        // Checked before the controllers act, as in a pruned single run;
        // never before the first iteration (a run of none has no metrics).
        if n > 0 {
            for &i in &watched {
                let (Some(at), false) = (prune[i], loops[0].is_stopped(i)) else {
                    continue;
                };
                let mut events = 0;
                for ((c, e), l) in costs.iter_mut().zip(&mut ends).zip(&loops) {
                    let m = l.so_far(i);
                    (*c, *e) = (m.cost, m.plateau_end_error_um);
                    events += m.events;
                }
                let bound = RunMetrics {
                    cost: cfg.aggregate(&costs),
                    events,
                    iterations: whole,
                    plateau_end_error_um: cfg.aggregate(&ends),
                    ..RunMetrics::default()
                };
                let lower = Score {
                    cost: bound.cost,
                    violation: constraints.violation(&bound, loop_cfg.law.e_min_um),
                };
                if unbeatable(&at, &lower) {
                    for l in &mut loops {
                        l.stop(i, n);
                    }
                    running -= 1;
                }
            }
            if running == 0 {
                // every candidate stopped: nothing left to step
                break;
            }
        }
        for ((l, ys), vs) in loops
            .iter_mut()
            .zip(y.chunks_exact(b))
            .zip(volts.chunks_exact_mut(b))
        {
            l.act(n, ys, vs, &mut |_, _| {});
        }
        plant.step(&volts, &mut y)?;
    }
    let stopped: Vec<bool> = (0..b).map(|i| loops[0].is_stopped(i)).collect();
    let per_scenario: Vec<Vec<RunMetrics>> =
        loops.into_iter().map(|l| l.finish(len as u64)).collect();
    Ok((0..b)
        .map(|i| {
            let runs: Vec<RunMetrics> = per_scenario.iter().map(|m| m[i]).collect();
            (combine(&runs, cfg), stopped[i])
        })
        .collect())
}

/// One candidate's scenario runs as one [`RunMetrics`].
pub fn combine(runs: &[RunMetrics], cfg: &RobustConfig) -> RunMetrics {
    if runs.len() == 1 {
        return runs[0];
    }
    let costs: Vec<f64> = runs.iter().map(|m| m.cost).collect();
    let ends: Vec<f64> = runs.iter().map(|m| m.plateau_end_error_um).collect();
    let n = runs.len() as f64;
    RunMetrics {
        cost: cfg.aggregate(&costs),
        events: runs.iter().map(|m| m.events).sum(),
        iterations: runs.iter().map(|m| m.iterations).sum(),
        mean_abs_error_um: runs.iter().map(|m| m.mean_abs_error_um).sum::<f64>() / n,
        plateau_end_error_um: cfg.aggregate(&ends),
        sum_abs_u: runs.iter().map(|m| m.sum_abs_u).sum(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn train() -> Reference {
        Reference::build(&ReferenceSpec::paper(), 1000).unwrap()
    }

    #[test]
    fn aggregates_match_hand_computed_values() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(aggregate(Aggregate::Mean, 0.25, &v), 2.5);
        assert_eq!(aggregate(Aggregate::Worst, 0.25, &v), 4.0);
        // the costliest ceil(0.25 * 4) = 1 scenario
        assert_eq!(aggregate(Aggregate::Cvar, 0.25, &v), 4.0);
        // the costliest ceil(0.5 * 4) = 2: (4 + 3) / 2
        assert_eq!(aggregate(Aggregate::Cvar, 0.5, &v), 3.5);
        // ceil(0.3 * 4) = 2 as well
        assert_eq!(aggregate(Aggregate::Cvar, 0.3, &v), 3.5);
        // alpha 1 is the mean
        assert_eq!(aggregate(Aggregate::Cvar, 1.0, &v), 2.5);
        assert!(aggregate(Aggregate::Mean, 0.5, &[1.0, f64::NAN]).is_nan());
    }

    #[test]
    fn scenarios_are_a_function_of_the_seed() {
        let cfg = RobustConfig {
            scenarios: 6,
            ..RobustConfig::default()
        };
        let a = scenarios(&train(), 7, &cfg, 400.0);
        let b = scenarios(&train(), 7, &cfg, 400.0);
        assert_eq!(a, b);
        assert_eq!(a.len(), 6);
        // the first is the campaign's own run
        assert_eq!(a[0].reference, train());
        assert_eq!(a[0].plant_seed, 7);
        assert!(a[0].preamble_volts.is_empty());
        // odd ones random, even ones the reference again, all seeded apart
        assert_ne!(a[1].reference, train());
        assert_eq!(a[2].reference, train());
        assert_ne!(a[1].reference, a[3].reference);
        let seeds: std::collections::HashSet<u64> = a.iter().map(|s| s.plant_seed).collect();
        assert_eq!(seeds.len(), 6);
        assert!(
            a[1..].iter().all(|s| s.preamble_volts.len() == 20
                && s.preamble_volts.iter().all(|v| v.abs() <= 400.0))
        );
        assert_ne!(a[1].preamble_volts, a[2].preamble_volts);
        // another seed, other scenarios
        let c = scenarios(&train(), 8, &cfg, 400.0);
        assert_ne!(a[1], c[1]);
        // the check trial's seed is none of them
        assert!(!(0..MAX_SCENARIOS as u64).any(|k| mix(7, k) == check_seed(7)));
    }

    #[test]
    fn random_references_take_small_and_large_steps_in_range() {
        let r = Reference::build(&random_reference(&train(), 3), 1000).unwrap();
        let v = r.values_um();
        assert!(v.iter().all(|x| (40.0..=100.0).contains(x)));
        let steps: Vec<f64> = v
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .filter(|d| *d > 0.0)
            .collect();
        assert!(steps.len() >= 5, "{steps:?}");
        assert!(steps.iter().any(|d| (0.5..=5.0).contains(d)), "{steps:?}");
        assert!(steps.iter().any(|d| *d > 5.0), "{steps:?}");
    }

    #[test]
    fn violation_is_zero_when_met_and_relative_when_not() {
        let c = Constraints::default();
        let m = |events, pe| RunMetrics {
            cost: 1.0,
            events,
            iterations: 1000,
            plateau_end_error_um: pe,
            ..RunMetrics::default()
        };
        assert_eq!(c.violation(&m(100, 0.5), 0.5), 0.0);
        // 20 % events against 10 %: one limit over
        assert!((c.violation(&m(200, 0.2), 0.5) - 1.0).abs() < 1e-12);
        // and a plateau end of 0.75 against 0.5: half a limit more
        assert!((c.violation(&m(200, 0.75), 0.5) - 1.5).abs() < 1e-12);
        let failed = RunMetrics {
            cost: f64::NAN,
            ..m(0, 0.0)
        };
        assert!(c.violation(&failed, 0.5).is_nan());
        assert_eq!(Constraints::none().violation(&m(1000, 50.0), 0.5), 0.0);
    }

    #[test]
    fn bad_sections_name_their_field() {
        let bad = |r: RobustConfig| r.validate().unwrap_err().0;
        assert_eq!(
            bad(RobustConfig {
                scenarios: 0,
                ..Default::default()
            }),
            "robust.scenarios"
        );
        for a in [0.0, -0.1, 1.5, f64::NAN] {
            assert_eq!(
                bad(RobustConfig {
                    cvar_alpha: a,
                    ..Default::default()
                }),
                "robust.cvar_alpha"
            );
        }
        let bad = |c: Constraints| c.validate().unwrap_err().0;
        for r in [-0.1, 1.1, f64::NAN] {
            assert_eq!(
                bad(Constraints {
                    max_event_ratio: r,
                    ..Default::default()
                }),
                "constraints.max_event_ratio"
            );
        }
        for e in [-1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(
                bad(Constraints {
                    max_plateau_end_error_um: Some(e),
                    ..Default::default()
                }),
                "constraints.max_plateau_end_error_um"
            );
        }
    }

    /// A seedless toy whose lanes hold still without a pulse: each pulse
    /// moves a lane by a saturating step that shrinks with the lane's count
    /// of pulses so far (a memory, like the surrogate's state).
    struct Toy {
        pos: Vec<f64>,
        pulses: Vec<f64>,
    }

    impl Toy {
        fn new(n: usize) -> Toy {
            Toy {
                pos: vec![50.0; n],
                pulses: vec![0.0; n],
            }
        }
    }

    impl BatchPlant for Toy {
        fn batch_size(&self) -> usize {
            self.pos.len()
        }
        fn measure(&mut self, out: &mut [f64]) -> Result<(), PlantError> {
            out.copy_from_slice(&self.pos);
            Ok(())
        }
        fn step(&mut self, volts: &[Option<f64>], out: &mut [f64]) -> Result<(), PlantError> {
            for ((p, k), v) in self.pos.iter_mut().zip(&mut self.pulses).zip(volts) {
                if let Some(v) = v {
                    *p += 8.0 * (v / 200.0).tanh() / (1.0 + 0.01 * *k);
                    *k += 1.0;
                }
            }
            out.copy_from_slice(&self.pos);
            Ok(())
        }
    }

    fn candidates() -> Vec<ControllerParams> {
        [0.5, 2.0, 6.0]
            .iter()
            .map(|&kp| ControllerParams {
                kp_c: kp,
                ki_c: 10.0 * kp,
                kp_e: kp,
                ki_e: 5.0 * kp,
                eps_c: 0.3,
                eps_e: 0.3,
                sigma_c: 0.0,
                sigma_e: 0.0,
            })
            .collect()
    }

    #[test]
    fn fused_scenarios_equal_the_scenarios_run_one_by_one_bitwise() {
        let params = candidates();
        let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
        for aggregate in [Aggregate::Mean, Aggregate::Worst, Aggregate::Cvar] {
            let cfg = RobustConfig {
                scenarios: 5,
                aggregate,
                ..RobustConfig::default()
            };
            let runs = scenarios(&reference, 3, &cfg, 400.0);
            let loop_cfg = LoopConfig::default();
            let mut make = |_seed: u64, n: usize| -> Result<Box<dyn BatchPlant>, PlantError> {
                Ok(Box::new(Toy::new(n)))
            };
            let one_by_one = run_scenarios(&mut make, &params, &runs, &cfg, &loop_cfg).unwrap();
            let mut plant = Toy::new(params.len() * runs.len());
            let fused = run_scenarios_fused(&mut plant, &params, &runs, &cfg, &loop_cfg).unwrap();
            assert_eq!(fused, one_by_one, "{aggregate:?}");
            // The scenarios differ, or the test would prove little.
            assert!(one_by_one.iter().all(|m| m.events > 0));
            assert_ne!(one_by_one[0].cost, one_by_one[2].cost);
        }
    }

    #[test]
    fn fused_scenarios_refuse_a_wrong_batch_or_unequal_lengths() {
        let params = candidates();
        let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
        let cfg = RobustConfig {
            scenarios: 3,
            ..RobustConfig::default()
        };
        let mut runs = scenarios(&reference, 3, &cfg, 400.0);
        let loop_cfg = LoopConfig::default();
        let err = run_scenarios_fused(&mut Toy::new(3), &params, &runs, &cfg, &loop_cfg);
        assert!(
            matches!(err, Err(PlantError::BatchMismatch { plant: 3, got: 9 })),
            "{err:?}"
        );
        runs[2].reference = Reference::build(&ReferenceSpec::paper(), 300).unwrap();
        let err = run_scenarios_fused(&mut Toy::new(9), &params, &runs, &cfg, &loop_cfg)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("scenario 2 has a reference of 300 iterations"),
            "{err}"
        );
    }

    /// The three candidates, `cfg`'s scenarios of a 400-iteration pulse
    /// train, and the candidates' whole fused runs on the toy.
    fn whole_runs(cfg: &RobustConfig) -> (Vec<ControllerParams>, Vec<Scenario>, Vec<RunMetrics>) {
        let params = candidates();
        let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
        let runs = scenarios(&reference, 3, cfg, 400.0);
        let mut plant = Toy::new(params.len() * runs.len());
        let full =
            run_scenarios_fused(&mut plant, &params, &runs, cfg, &LoopConfig::default()).unwrap();
        (params, runs, full)
    }

    #[test]
    fn a_pruned_candidate_stops_at_its_limit_and_the_others_are_untouched() {
        let loop_cfg = LoopConfig::default();
        for aggregate in [Aggregate::Mean, Aggregate::Worst, Aggregate::Cvar] {
            let cfg = RobustConfig {
                scenarios: 4,
                aggregate,
                ..RobustConfig::default()
            };
            let (params, runs, full) = whole_runs(&cfg);
            let lanes = params.len() * runs.len();
            // candidate 0: a feasible score at half its cost; 1: one it
            // stays under; 2: none
            let feasible = |cost| {
                Some(Score {
                    cost,
                    violation: 0.0,
                })
            };
            let limits = [
                feasible(full[0].cost / 2.0),
                feasible(full[1].cost * 1.01),
                None,
            ];
            let pruned = run_scenarios_fused_pruned(
                &mut Toy::new(lanes),
                &params,
                &runs,
                &cfg,
                &loop_cfg,
                &Constraints::none(),
                &limits,
            )
            .unwrap();
            let (m0, stopped0) = pruned[0];
            assert!(stopped0, "{aggregate:?}");
            // it cannot end below its limit, and reports no more than it ran
            assert!(m0.cost >= full[0].cost / 2.0, "{aggregate:?} {m0:?}");
            assert!(m0.cost <= full[0].cost, "{aggregate:?} {m0:?}");
            assert!(m0.iterations < full[0].iterations, "{aggregate:?}");
            assert!(m0.events < full[0].events, "{aggregate:?}");
            assert_eq!(
                m0.iterations % runs.len() as u64,
                0,
                "all scenarios stop together"
            );
            // the others are what they are alone, bitwise
            assert_eq!(pruned[1], (full[1], false), "{aggregate:?}");
            assert_eq!(pruned[2], (full[2], false), "{aggregate:?}");
        }
        // a limit per candidate or an error
        let cfg = RobustConfig::default();
        let (params, runs, _) = whole_runs(&cfg);
        let err = run_scenarios_fused_pruned(
            &mut Toy::new(params.len() * runs.len()),
            &params,
            &runs,
            &cfg,
            &loop_cfg,
            &Constraints::none(),
            &[None],
        );
        assert!(
            matches!(err, Err(PlantError::BatchMismatch { plant: 3, got: 1 })),
            "{err:?}"
        );
    }

    #[test]
    fn against_an_infeasible_score_a_run_stops_once_its_violation_so_far_is_larger() {
        let loop_cfg = LoopConfig::default();
        let cfg = RobustConfig {
            scenarios: 3,
            ..RobustConfig::default()
        };
        let (params, runs, full) = whole_runs(&cfg);
        let lanes = params.len() * runs.len();
        let ratio = |m: &RunMetrics| m.events as f64 / m.iterations as f64;
        // an event ratio limit a quarter of candidate 0's: its whole run
        // breaks it by 3 (the plateau limit is out of reach)
        let constraints = Constraints {
            max_event_ratio: ratio(&full[0]) / 4.0,
            max_plateau_end_error_um: Some(1e9),
        };
        let v = |m: &RunMetrics| constraints.violation(m, loop_cfg.law.e_min_um);
        assert!((v(&full[0]) - 3.0).abs() < 1e-9, "{}", v(&full[0]));
        // an incumbent that breaks it by 1, at any cost: once candidate 0 has
        // fired half its events, no end can break it by less
        let at = Score {
            cost: f64::MAX,
            violation: 1.0,
        };
        // candidate 1 against its own whole score: it ties, so it stops
        // only once its cost has caught up too
        let own = Score {
            cost: full[1].cost,
            violation: v(&full[1]),
        };
        let pruned = run_scenarios_fused_pruned(
            &mut Toy::new(lanes),
            &params,
            &runs,
            &cfg,
            &loop_cfg,
            &constraints,
            &[Some(at), Some(own), None],
        )
        .unwrap();
        let (m0, stopped) = pruned[0];
        assert!(stopped);
        assert!(m0.iterations < full[0].iterations);
        // partial metrics score no better than the bound
        let score = |m: &RunMetrics| Score {
            cost: m.cost,
            violation: v(m),
        };
        assert!(v(&m0) > 1.0, "{}", v(&m0));
        assert!(unbeatable(&at, &score(&m0)));
        let (m1, _) = pruned[1];
        assert!(unbeatable(&own, &score(&m1)), "{m1:?}");
        assert_eq!(pruned[2], (full[2], false));
    }

    #[test]
    fn a_score_is_unbeatable_as_the_optimisers_rank() {
        let s = |cost, violation| Score { cost, violation };
        let feasible = s(10.0, 0.0);
        assert!(unbeatable(&feasible, &s(10.0, 0.0)), "a tie is no better");
        assert!(!unbeatable(&feasible, &s(9.0, 0.0)));
        assert!(
            unbeatable(&feasible, &s(1.0, 0.1)),
            "infeasible never beats feasible"
        );
        let infeasible = s(10.0, 0.5);
        assert!(
            !unbeatable(&infeasible, &s(1e9, 0.0)),
            "feasible beats it at any cost"
        );
        assert!(!unbeatable(&infeasible, &s(1e9, 0.4)));
        assert!(unbeatable(&infeasible, &s(1.0, 0.6)));
        assert!(!unbeatable(&infeasible, &s(9.0, 0.5)));
        assert!(unbeatable(&infeasible, &s(10.0, 0.5)));
        assert!(
            !unbeatable(&feasible, &s(f64::NAN, 1.0)),
            "nothing known: run on"
        );
    }
}

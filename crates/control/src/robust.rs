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
    // Scenario-major lanes: each scenario's block reads with its own seed.
    let seeds: Vec<u64> = scenarios
        .iter()
        .flat_map(|sc| std::iter::repeat_n(sc.plant_seed, b))
        .collect();
    plant.seed_lanes(&seeds)?;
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
mod tests;

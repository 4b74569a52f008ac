//! The closed loop: controller and cost run vectorised over the batch beside
//! any [`BatchPlant`], one control iteration per plant call.

use serde::{Deserialize, Serialize};

use crate::controller::{BatchController, ControlLaw};
use crate::params::ControllerParams;
use crate::plant::{BatchPlant, PlantError};
use crate::reference::Reference;

/// Gains of the cost, paper eq. 3: J = sum_n Ke |r_n - y_n| + Ku |u_n| + Kn n_n,
/// with |u_n| the fired voltage and n_n = 1 when an event fired at n.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostWeights {
    pub ke: f64,
    pub ku: f64,
    pub kn: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        CostWeights {
            ke: 20.0,
            ku: 0.1,
            kn: 2.0,
        }
    }
}

/// Everything about a closed-loop run except the tuned parameters, the plant
/// and the reference.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    #[serde(flatten)]
    pub law: ControlLaw,
    pub weights: CostWeights,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("loop config: {field} {message}")]
pub struct LoopConfigError {
    pub field: &'static str,
    pub message: String,
}

impl LoopConfig {
    pub fn validate(&self) -> Result<(), LoopConfigError> {
        let check = |field: &'static str, v: f64, positive: bool| {
            if !v.is_finite() {
                return Err(LoopConfigError {
                    field,
                    message: format!("must be finite, got {v}"),
                });
            }
            if v < 0.0 || (positive && v == 0.0) {
                let what = if positive { "> 0" } else { ">= 0" };
                return Err(LoopConfigError {
                    field,
                    message: format!("must be {what}, got {v}"),
                });
            }
            Ok(())
        };
        check("e_min_um", self.law.e_min_um, true)?;
        check("vmax_volts", self.law.vmax_volts, true)?;
        check("integral_dt_s", self.law.integral_dt_s, true)?;
        check("still_um", self.law.still_um, true)?;
        if let Some(d) = &self.law.drift {
            if self.law.kind != crate::LawKind::Thermal {
                return Err(LoopConfigError {
                    field: "drift",
                    message: format!("is the thermal law's, but the law is {}", self.law.kind),
                });
            }
            if let Some((field, message)) = d.invalid() {
                return Err(LoopConfigError { field, message });
            }
        }
        check("weights.ke", self.weights.ke, false)?;
        check("weights.ku", self.weights.ku, false)?;
        check("weights.kn", self.weights.kn, false)
    }
}

/// What one candidate's run amounted to.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct RunMetrics {
    /// J of eq. 3 summed over the run.
    pub cost: f64,
    /// Fired pulses.
    pub events: u64,
    pub iterations: u64,
    pub mean_abs_error_um: f64,
    /// Largest |r - y| at the last iteration of each reference plateau.
    pub plateau_end_error_um: f64,
    /// Sum of |fired volts|.
    pub sum_abs_u: f64,
}

impl RunMetrics {
    /// An ensemble's prediction from its members' runs of one controller:
    /// the mean of each figure (events rounded), as the ensemble scores a
    /// candidate with the default mean aggregate. One run is itself.
    pub fn members_mean(runs: &[RunMetrics]) -> RunMetrics {
        assert!(!runs.is_empty(), "an ensemble has at least one member");
        let n = runs.len() as f64;
        let mean = |f: fn(&RunMetrics) -> f64| runs.iter().map(f).sum::<f64>() / n;
        RunMetrics {
            cost: mean(|r| r.cost),
            events: mean(|r| r.events as f64).round() as u64,
            iterations: runs[0].iterations,
            mean_abs_error_um: mean(|r| r.mean_abs_error_um),
            plateau_end_error_um: mean(|r| r.plateau_end_error_um),
            sum_abs_u: mean(|r| r.sum_abs_u),
        }
    }
}

/// One iteration of one candidate, for `--trace` and the report figures.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    pub iteration: u64,
    pub reference_um: f64,
    pub position_um: f64,
    /// Fired voltage, 0 when no event.
    pub u_volts: f64,
    pub event: bool,
}

/// Runs every candidate of `params` through `reference` on `plant` (whose
/// batch size must equal `params.len()`).
pub fn run_closed_loop(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    reference: &Reference,
    cfg: &LoopConfig,
) -> Result<Vec<RunMetrics>, PlantError> {
    run_closed_loop_observed(plant, params, reference, cfg, &mut |_, _| {})
}

/// As [`run_closed_loop`], also returning the trace of candidate `lane`.
pub fn run_closed_loop_traced(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    reference: &Reference,
    cfg: &LoopConfig,
    lane: usize,
) -> Result<(Vec<RunMetrics>, Vec<TraceRow>), PlantError> {
    let mut trace = Vec::with_capacity(reference.len());
    let metrics = run_closed_loop_observed(plant, params, reference, cfg, &mut |b, row| {
        if b == lane {
            trace.push(row);
        }
    })?;
    Ok((metrics, trace))
}

/// The loop itself; `observe(lane, row)` sees every iteration of every lane.
pub fn run_closed_loop_observed(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    reference: &Reference,
    cfg: &LoopConfig,
    observe: &mut dyn FnMut(usize, TraceRow),
) -> Result<Vec<RunMetrics>, PlantError> {
    run_closed_loop_pruned(plant, params, reference, cfg, observe, None).map(|(m, _)| m)
}

/// As [`run_closed_loop_observed`], stopping before the next iteration once
/// the partial J of every lane exceeds `prune_above` (J only grows along a
/// run, so such a run cannot end below it). Returns the metrics of the
/// iterations run (`iterations` says how many) and whether it stopped early.
pub fn run_closed_loop_pruned(
    plant: &mut dyn BatchPlant,
    params: &[ControllerParams],
    reference: &Reference,
    cfg: &LoopConfig,
    observe: &mut dyn FnMut(usize, TraceRow),
    prune_above: Option<f64>,
) -> Result<(Vec<RunMetrics>, bool), PlantError> {
    let b = params.len();
    if plant.batch_size() != b {
        return Err(PlantError::BatchMismatch {
            plant: plant.batch_size(),
            got: b,
        });
    }
    let mut lanes = LoopLanes::new(params, reference, cfg);
    let mut y = vec![0.0; b];
    let mut volts: Vec<Option<f64>> = vec![None; b];
    plant.measure(&mut y)?;
    for n in 0..reference.len() {
        // Checked before the controller acts, so every event counted was
        // fired and every iteration counted was stepped.
        if let Some(limit) = prune_above
            && lanes.metrics.iter().all(|m| m.cost > limit)
        {
            return Ok((lanes.finish(n as u64), true));
        }
        lanes.act(n, &y, &mut volts, observe);
        plant.step(&volts, &mut y)?;
    }
    Ok((lanes.finish(reference.len() as u64), false))
}

/// The lanes of one closed loop over one reference, apart from the plant:
/// the controller, the errors and the cost of each lane. Split from the
/// plant so several loops can drive one plant in lockstep, each on its own
/// lanes (the robust scenarios, [`crate::robust::run_scenarios_fused`]).
pub(crate) struct LoopLanes<'r> {
    ctrl: BatchController,
    errors: Vec<f64>,
    metrics: Vec<RunMetrics>,
    sum_abs_e: Vec<f64>,
    reference: &'r Reference,
    ends: Vec<usize>,
    next_end: usize,
    weights: CostWeights,
    /// Per lane: the iteration it was stopped before ([`LoopLanes::stop`]);
    /// `None` while it runs.
    stopped: Vec<Option<u64>>,
}

impl<'r> LoopLanes<'r> {
    pub(crate) fn new(
        params: &[ControllerParams],
        reference: &'r Reference,
        cfg: &LoopConfig,
    ) -> Self {
        let b = params.len();
        LoopLanes {
            ctrl: BatchController::new(params, cfg.law),
            errors: vec![0.0; b],
            metrics: vec![RunMetrics::default(); b],
            sum_abs_e: vec![0.0; b],
            reference,
            ends: reference.plateau_ends(),
            next_end: 0,
            weights: cfg.weights,
            stopped: vec![None; b],
        }
    }

    /// Lane `i`'s metrics so far (`iterations` and the mean error are only
    /// set by [`LoopLanes::finish`]).
    pub(crate) fn so_far(&self, i: usize) -> &RunMetrics {
        &self.metrics[i]
    }

    pub(crate) fn is_stopped(&self, i: usize) -> bool {
        self.stopped[i].is_some()
    }

    /// Stops lane `i` before iteration `n`: from now on it fires nothing
    /// and is charged nothing, and its metrics are those of its first `n`
    /// iterations.
    pub(crate) fn stop(&mut self, i: usize, n: usize) {
        self.stopped[i].get_or_insert(n as u64);
    }

    /// Iteration `n`: the controller reads this loop's positions `y` and
    /// writes the pulses to fire into `volts`; the cost is charged.
    pub(crate) fn act(
        &mut self,
        n: usize,
        y: &[f64],
        volts: &mut [Option<f64>],
        observe: &mut dyn FnMut(usize, TraceRow),
    ) {
        let r = self.reference.values_um()[n];
        for (e, yi) in self.errors.iter_mut().zip(y) {
            *e = r - yi;
        }
        self.ctrl.update(r, &self.errors, volts);
        let plateau_end = self.ends.get(self.next_end) == Some(&n);
        let w = self.weights;
        for i in 0..self.errors.len() {
            if self.stopped[i].is_some() {
                volts[i] = None;
                continue;
            }
            let e = self.errors[i].abs();
            let m = &mut self.metrics[i];
            self.sum_abs_e[i] += e;
            let u = volts[i].unwrap_or(0.0);
            m.cost += w.ke * e + w.ku * u.abs() + if volts[i].is_some() { w.kn } else { 0.0 };
            if volts[i].is_some() {
                m.events += 1;
                m.sum_abs_u += u.abs();
            }
            if plateau_end {
                m.plateau_end_error_um = m.plateau_end_error_um.max(e);
            }
            observe(
                i,
                TraceRow {
                    iteration: n as u64,
                    reference_um: r,
                    position_um: y[i],
                    u_volts: u,
                    event: volts[i].is_some(),
                },
            );
        }
        if plateau_end {
            self.next_end += 1;
        }
    }

    /// The metrics after `iterations` (a stopped lane's: up to its stop).
    pub(crate) fn finish(self, iterations: u64) -> Vec<RunMetrics> {
        let ran: Vec<u64> = self
            .stopped
            .iter()
            .map(|s| s.unwrap_or(iterations))
            .collect();
        finish(self.metrics, self.sum_abs_e, &ran)
    }
}

fn finish(mut metrics: Vec<RunMetrics>, sum_abs_e: Vec<f64>, ran: &[u64]) -> Vec<RunMetrics> {
    for ((m, s), &iterations) in metrics.iter_mut().zip(sum_abs_e).zip(ran) {
        m.iterations = iterations;
        m.mean_abs_error_um = s / iterations as f64;
        if !m.cost.is_finite() {
            m.cost = f64::INFINITY;
        }
    }
    metrics
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ensembles_prediction_is_the_mean_of_its_members_runs() {
        let run = |cost, events, e| RunMetrics {
            cost,
            events,
            iterations: 100,
            mean_abs_error_um: e,
            plateau_end_error_um: 2.0 * e,
            sum_abs_u: 10.0 * cost,
        };
        let m = RunMetrics::members_mean(&[run(10.0, 3, 1.0), run(20.0, 4, 3.0)]);
        assert_eq!(m, run(15.0, 4, 2.0));
        let one = run(7.0, 1, 0.5);
        assert_eq!(RunMetrics::members_mean(&[one]), one);
    }
    use crate::reference::ReferenceSpec;

    /// A toy plant: each pulse moves the position by volts / 10, exactly.
    struct Integrator {
        pos: Vec<f64>,
    }

    impl BatchPlant for Integrator {
        fn batch_size(&self) -> usize {
            self.pos.len()
        }
        fn measure(&mut self, out: &mut [f64]) -> Result<(), PlantError> {
            out.copy_from_slice(&self.pos);
            Ok(())
        }
        fn step(&mut self, volts: &[Option<f64>], out: &mut [f64]) -> Result<(), PlantError> {
            for (p, v) in self.pos.iter_mut().zip(volts) {
                *p += v.unwrap_or(0.0) / 10.0;
            }
            out.copy_from_slice(&self.pos);
            Ok(())
        }
    }

    fn p_only(kp: f64) -> ControllerParams {
        crate::PiEvent {
            kp_c: kp,
            ki_c: 0.0,
            kp_e: kp,
            ki_e: 0.0,
            eps_c: 0.0,
            eps_e: 0.0,
            sigma_c: 0.0,
            sigma_e: 0.0,
        }
        .params(crate::LawKind::Paper)
        .unwrap()
    }

    #[test]
    fn cost_sums_eq3_over_the_run() {
        // r = 10 from y = 0, kp = 10: fires 100 V once, reaches 10 exactly.
        let reference = Reference::build(&"steps:3:10".parse().unwrap(), 3).unwrap();
        let mut plant = Integrator { pos: vec![0.0] };
        let m = run_closed_loop(
            &mut plant,
            &[p_only(10.0)],
            &reference,
            &LoopConfig::default(),
        )
        .unwrap();
        // J = 20*10 + 0.1*100 + 2*1, then zero error
        assert!((m[0].cost - 212.0).abs() < 1e-9, "{:?}", m[0]);
        assert_eq!(m[0].events, 1);
        assert_eq!(m[0].iterations, 3);
        assert_eq!(m[0].plateau_end_error_um, 0.0);
        assert!((m[0].mean_abs_error_um - 10.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn lanes_are_independent_and_batched_equals_single() {
        let reference = Reference::build(&ReferenceSpec::paper(), 300).unwrap();
        let params = [p_only(2.0), p_only(5.0), p_only(0.5)];
        let mut batch = Integrator { pos: vec![0.0; 3] };
        let all = run_closed_loop(&mut batch, &params, &reference, &LoopConfig::default()).unwrap();
        for (i, p) in params.iter().enumerate() {
            let mut one = Integrator { pos: vec![0.0] };
            let single = run_closed_loop(
                &mut one,
                std::slice::from_ref(p),
                &reference,
                &LoopConfig::default(),
            )
            .unwrap();
            assert_eq!(single[0], all[i]);
        }
        assert_ne!(all[0], all[1]);
    }

    /// Counts steps, to see that a pruned run fires nothing more.
    struct Counting {
        inner: Integrator,
        steps: usize,
    }

    impl BatchPlant for Counting {
        fn batch_size(&self) -> usize {
            self.inner.batch_size()
        }
        fn measure(&mut self, out: &mut [f64]) -> Result<(), PlantError> {
            self.inner.measure(out)
        }
        fn step(&mut self, volts: &[Option<f64>], out: &mut [f64]) -> Result<(), PlantError> {
            self.steps += 1;
            self.inner.step(volts, out)
        }
    }

    #[test]
    fn a_pruned_run_stops_once_its_partial_cost_passes_the_limit() {
        // kp = 0 never moves: J grows by Ke * 10 = 200 per iteration.
        let reference = Reference::build(&"steps:100:10".parse().unwrap(), 100).unwrap();
        let cfg = LoopConfig::default();
        let mut plant = Counting {
            inner: Integrator { pos: vec![0.0] },
            steps: 0,
        };
        let mut rows = 0;
        let (m, pruned) = run_closed_loop_pruned(
            &mut plant,
            &[p_only(0.0)],
            &reference,
            &cfg,
            &mut |_, _| rows += 1,
            Some(1000.0),
        )
        .unwrap();
        assert!(pruned);
        // 200 * 6 = 1200 > 1000 after the sixth iteration: no seventh
        assert_eq!(m[0].iterations, 6);
        assert_eq!(rows, 6);
        assert_eq!(plant.steps, 6);
        assert!((m[0].cost - 1200.0).abs() < 1e-9);
        // a limit never reached changes nothing
        let mut again = Integrator { pos: vec![0.0] };
        let (full, pruned) = run_closed_loop_pruned(
            &mut again,
            &[p_only(0.0)],
            &reference,
            &cfg,
            &mut |_, _| {},
            Some(1e9),
        )
        .unwrap();
        assert!(!pruned);
        let mut plain = Integrator { pos: vec![0.0] };
        let unpruned = run_closed_loop(&mut plain, &[p_only(0.0)], &reference, &cfg).unwrap();
        assert_eq!(full, unpruned);
    }

    #[test]
    fn batch_mismatch_is_an_error() {
        let reference = Reference::build(&ReferenceSpec::paper(), 10).unwrap();
        let mut plant = Integrator { pos: vec![0.0; 2] };
        let err = run_closed_loop(
            &mut plant,
            &[p_only(1.0)],
            &reference,
            &LoopConfig::default(),
        )
        .unwrap_err();
        assert!(err.to_string().contains("mismatch"));
    }

    #[test]
    fn trace_records_reference_position_and_events() {
        let reference = Reference::build(&"steps:2:10".parse().unwrap(), 4).unwrap();
        let mut plant = Integrator { pos: vec![0.0] };
        let (_, trace) = run_closed_loop_traced(
            &mut plant,
            &[p_only(10.0)],
            &reference,
            &LoopConfig::default(),
            0,
        )
        .unwrap();
        assert_eq!(trace.len(), 4);
        assert!(trace[0].event && trace[0].u_volts == 100.0);
        assert_eq!(trace[1].position_um, 10.0);
        assert!(!trace[1].event);
    }

    #[test]
    fn config_validation_names_the_field() {
        let mut c = LoopConfig::default();
        c.law.e_min_um = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("e_min_um"));
        let mut c = LoopConfig::default();
        c.weights.ku = f64::NAN;
        assert!(c.validate().unwrap_err().to_string().contains("weights.ku"));
    }
}

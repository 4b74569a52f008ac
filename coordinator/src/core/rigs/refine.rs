//! The rig phases after validation, as pure state: the refinement
//! optimiser (`rig.refine.method`), the prune threshold it gives trials,
//! and the confirm stage that re-runs the leading candidates, interleaved,
//! and keeps the one with the best mean of those re-runs.
//!
//! Why a confirm stage: a trial's cost on a rig is noisy and depends on the
//! crystal's state, so the cheapest of 20 trials is mostly luck (the
//! winner's curse). The candidates are re-run `repeats` times each, in
//! rounds (A B A B A B, so a drift of the crystal hits all of them alike),
//! and only those re-runs count: the run that selected a candidate is left
//! out of its mean, or the selection's luck would be back in it.

use serde::{Deserialize, Serialize};
use twintune_campaign::{ConfirmPlan, RefinePlan};
use twintune_control::{Rerun, RerunStats, rerun_stats};
use twintune_optim::{
    Bo, BoConfig, Bounds, Evaluation, OptimError, Optimizer, RandomWalk, RandomWalkConfig, Shrink,
};

/// The refinement optimiser of `plan.method` from the validated optimum
/// `start`, its first point told the validation trial's cost (no repeat on
/// the hardware). Stored as any optimiser is (`Optimizer::to_json`).
pub fn start_refiner(
    plan: &RefinePlan,
    bounds: &Bounds,
    start: &[f64],
    start_cost: f64,
    seed: u64,
) -> Result<Optimizer, OptimError> {
    let start: Vec<f64> = start
        .iter()
        .enumerate()
        .map(|(i, x)| bounds.clip(i, *x))
        .collect();
    let mut r: Optimizer = match plan.method.as_str() {
        "random_walk" => {
            let scale = plan.step_scale;
            let cfg = RandomWalkConfig {
                budget: plan.trials + 1,
                step_scale: scale,
                patience: None,
                shrink: Some(Shrink {
                    after: 5,
                    factor: 0.5,
                    min_scale: (scale / 16.0).max(1e-6),
                }),
                proposals_per_step: 1,
                // trials stop by the rig plan's own margin (noise-aware)
                prune: false,
            };
            RandomWalk::new(cfg, bounds.clone(), Some(start), seed ^ 0x72_1e_f1_4e, 0)?.into()
        }
        _ => {
            let cfg = BoConfig {
                budget: plan.trials + 1,
                width: plan.width,
                ..BoConfig::default()
            };
            Bo::new(cfg, bounds.clone(), start, seed ^ 0x42_4f)?.into()
        }
    };
    if let Some(first) = r.ask().into_iter().next() {
        r.tell(&[Evaluation::new(first.id, start_cost)]);
    }
    Ok(r)
}

/// The cost the refiner is told for a pruned trial: its partial J scaled
/// to the whole trial (J accumulates over the reference's periods), and
/// never below the threshold it crossed.
pub fn pruned_estimate(partial: f64, iterations_run: u64, iterations: u64, limit: f64) -> f64 {
    let scaled = partial * iterations as f64 / iterations_run.max(1) as f64;
    scaled.max(limit).max(partial)
}

const SIMULATED: &str = "simulated optimum";

/// One candidate of the confirm stage and its re-runs so far, in order;
/// `None` for a re-run that failed or was aborted.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ConfirmCandidate {
    /// "refined", "simulated optimum", "refined #2", ...
    pub source: String,
    pub params: Vec<f64>,
    pub runs: Vec<Option<Rerun>>,
}

/// The confirm stage's stored state.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ConfirmProgress {
    pub candidates: Vec<ConfirmCandidate>,
    pub repeats: u64,
    /// Confirmation trials started so far.
    pub started: u64,
}

impl ConfirmProgress {
    /// The leading candidates, deduplicated: the refined best, the
    /// simulated optimum, then the refiner's next best tried points, up to
    /// `plan.candidates`.
    pub fn new(
        plan: &ConfirmPlan,
        refined: Option<&[f64]>,
        simulated: &[f64],
        ranking: &[Vec<f64>],
        excluded: &[Vec<f64>],
    ) -> ConfirmProgress {
        let mut out: Vec<ConfirmCandidate> = Vec::new();
        // Labels as the report gives them: "simulated optimum", and the
        // refined ones "refined", "refined #2", ... in order.
        let mut push = |refined: bool, p: &[f64]| {
            if p.is_empty()
                || out.len() as u64 >= plan.candidates
                || out.iter().any(|c| c.params == p)
                || excluded.iter().any(|x| x == p)
            {
                return;
            }
            let source = match (
                refined,
                out.iter().filter(|c| c.source != SIMULATED).count(),
            ) {
                (false, _) => SIMULATED.to_string(),
                (true, 0) => "refined".to_string(),
                (true, n) => format!("refined #{}", n + 1),
            };
            out.push(ConfirmCandidate {
                source,
                params: p.to_vec(),
                runs: Vec::new(),
            });
        };
        if let Some(r) = refined {
            push(true, r);
        }
        push(false, simulated);
        for p in ranking {
            push(true, p);
        }
        ConfirmProgress {
            candidates: out,
            repeats: plan.repeats,
            started: 0,
        }
    }

    pub fn total(&self) -> u64 {
        self.candidates.len() as u64 * self.repeats
    }

    /// The candidate the next confirmation re-runs: rounds over all
    /// candidates, so re-runs of one are never back to back.
    pub fn next(&self) -> Option<usize> {
        if self.candidates.is_empty() || self.started >= self.total() {
            return None;
        }
        Some((self.started % self.candidates.len() as u64) as usize)
    }

    pub fn record(&mut self, candidate: usize, run: Option<Rerun>) {
        if let Some(c) = self.candidates.get_mut(candidate) {
            c.runs.push(run);
        }
    }

    pub fn finished(&self) -> bool {
        self.next().is_none()
            && self
                .candidates
                .iter()
                .map(|c| c.runs.len() as u64)
                .sum::<u64>()
                >= self.started
    }

    pub fn stats(
        &self,
        candidate: usize,
        e_min_um: f64,
        max_event_ratio: f64,
    ) -> Option<RerunStats> {
        let c = self.candidates.get(candidate)?;
        let runs: Vec<Rerun> = c.runs.iter().flatten().copied().collect();
        rerun_stats(&runs, e_min_um, max_event_ratio)
    }

    /// The candidate with the lowest mean over its re-runs (lowest index on
    /// ties); `None` until one has a finished re-run.
    pub fn winner(&self) -> Option<(usize, RerunStats)> {
        (0..self.candidates.len())
            .filter_map(|i| self.stats(i, f64::INFINITY, 1.0).map(|s| (i, s)))
            .min_by(|a, b| a.1.mean_cost.total_cmp(&b.1.mean_cost))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(cost: f64) -> Option<Rerun> {
        Some(Rerun {
            cost,
            events: 10,
            iterations: 100,
            plateau_end_error_um: 0.1,
        })
    }

    fn plan(candidates: u64, repeats: u64) -> ConfirmPlan {
        ConfirmPlan {
            candidates,
            repeats,
            ..ConfirmPlan::default()
        }
    }

    #[test]
    fn confirmations_are_interleaved_round_by_round() {
        let a = vec![1.0; 8];
        let b = vec![2.0; 8];
        let c = vec![3.0; 8];
        let mut p = ConfirmProgress::new(&plan(3, 2), Some(&a), &b, &[a.clone(), c.clone()], &[]);
        assert_eq!(p.candidates.len(), 3);
        assert_eq!(p.candidates[2].params, c);
        let mut order = Vec::new();
        while let Some(i) = p.next() {
            order.push(i);
            p.started += 1;
            p.record(i, run(1.0));
        }
        assert_eq!(order, [0, 1, 2, 0, 1, 2]);
        assert!(p.finished());
    }

    #[test]
    fn duplicates_and_excluded_points_are_not_confirmed() {
        let a = vec![1.0; 8];
        let pruned = vec![5.0; 8];
        // refinement found nothing better than the simulated optimum
        let p = ConfirmProgress::new(
            &plan(3, 3),
            Some(&a),
            &a,
            &[a.clone(), pruned.clone()],
            &[pruned],
        );
        assert_eq!(p.candidates.len(), 1);
        assert_eq!(p.candidates[0].source, "refined");
        assert_eq!(p.total(), 3);
    }

    #[test]
    fn the_winner_is_the_best_mean_of_re_runs_not_the_best_single_one() {
        let mut p = ConfirmProgress::new(&plan(2, 3), Some(&[1.0; 8]), &[2.0; 8], &[], &[]);
        // A: 90 (lucky), 130, 130 -> mean 116.7; B: 110, 112, 108 -> mean 110
        for (i, c) in [
            (0, 90.0),
            (1, 110.0),
            (0, 130.0),
            (1, 112.0),
            (0, 130.0),
            (1, 108.0),
        ] {
            p.started += 1;
            p.record(i, run(c));
        }
        let (w, s) = p.winner().unwrap();
        assert_eq!(w, 1);
        assert!((s.mean_cost - 110.0).abs() < 1e-9);
        assert_eq!(s.runs, 3);
    }

    #[test]
    fn a_failed_re_run_counts_as_finished_but_not_in_the_mean() {
        let mut p = ConfirmProgress::new(&plan(1, 2), None, &[2.0; 8], &[], &[]);
        p.started = 1;
        assert!(!p.finished());
        p.record(0, None);
        assert!(!p.finished());
        p.started = 2;
        p.record(0, run(50.0));
        assert!(p.finished());
        assert_eq!(p.winner().unwrap().1.runs, 1);
    }

    #[test]
    fn a_stored_refiner_of_either_method_continues_as_it_was() {
        let bounds = Bounds::new(vec![0.0; 8], vec![10.0; 8], &[]).unwrap();
        for method in ["bo", "random_walk"] {
            let plan = RefinePlan {
                method: method.into(),
                trials: 6,
                ..RefinePlan::default()
            };
            let mut r = start_refiner(&plan, &bounds, &[5.0; 8], 100.0, 7).unwrap();
            assert_eq!(r.kind(), method);
            assert_eq!(
                r.evaluations(),
                1,
                "the validation trial answered the start"
            );
            for k in 0..3 {
                let c = r.ask().remove(0);
                r.tell(&[Evaluation::new(c.id, 90.0 + k as f64)]);
            }
            let mut back = Optimizer::from_json(&r.to_json()).unwrap();
            assert_eq!(back, r);
            assert_eq!(back.ask(), r.ask(), "{method}: the same next trial");
        }
    }

    #[test]
    fn a_pruned_trial_is_told_at_least_its_threshold() {
        assert_eq!(pruned_estimate(1200.0, 100, 1000, 1100.0), 12_000.0);
        assert_eq!(pruned_estimate(1200.0, 999, 1000, 5000.0), 5000.0);
    }
}

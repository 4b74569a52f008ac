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
//! out of its mean, or the selection's luck would be back in it. After
//! `repeats` rounds the stage goes on, one round at a time up to
//! `max_repeats`, only while the leader's mean is within `separation`
//! standard errors of another's: three re-runs at a 10 % spread do not
//! rank two candidates a few per cent apart, and where one is clearly
//! ahead more re-runs would buy nothing.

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
    /// Re-runs per candidate at least.
    pub repeats: u64,
    /// Re-runs per candidate at most (0, as stored before it existed: the
    /// same as `repeats`).
    #[serde(default)]
    pub max_repeats: u64,
    /// Standard errors the leader must be ahead by to stop before
    /// `max_repeats`.
    #[serde(default)]
    pub separation: f64,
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
            max_repeats: plan.max_repeats(),
            separation: plan.separation,
            started: 0,
        }
    }

    /// Confirmation trials planned as things stand: every candidate
    /// [`planned_repeats`](Self::planned_repeats) times.
    pub fn total(&self) -> u64 {
        self.candidates.len() as u64 * self.planned_repeats()
    }

    /// Rounds finished: re-runs recorded (failed ones too) of the
    /// candidate with the fewest.
    fn rounds_done(&self) -> u64 {
        self.candidates
            .iter()
            .map(|c| c.runs.len() as u64)
            .min()
            .unwrap_or(0)
    }

    /// Re-runs per candidate planned now: `repeats`, then one round more
    /// at a time while the finished rounds leave the leader within
    /// `separation` standard errors of another candidate, up to
    /// `max_repeats`. Decided on finished rounds only, so a round once
    /// begun is always completed.
    pub fn planned_repeats(&self) -> u64 {
        let max = self.max_repeats.max(self.repeats);
        let done = self.rounds_done();
        if done < self.repeats {
            self.repeats
        } else if done >= max || self.separated(done) {
            done.min(max)
        } else {
            done + 1
        }
    }

    /// Whether, over each candidate's first `rounds` re-runs, the cheapest
    /// mean is below every other candidate's by more than `separation`
    /// standard errors of the difference (candidates without a finished
    /// re-run do not count).
    pub fn separated(&self, rounds: u64) -> bool {
        let stats: Vec<RerunStats> = (0..self.candidates.len())
            .filter_map(|i| self.stats_over(i, rounds as usize, f64::INFINITY, 1.0))
            .collect();
        let Some(lead) =
            (0..stats.len()).min_by(|&a, &b| stats[a].mean_cost.total_cmp(&stats[b].mean_cost))
        else {
            return true;
        };
        let var = |s: &RerunStats| s.sd_cost * s.sd_cost / s.runs.max(1) as f64;
        let l = &stats[lead];
        (0..stats.len()).filter(|&i| i != lead).all(|i| {
            let s = &stats[i];
            s.mean_cost - l.mean_cost > self.separation * (var(s) + var(l)).sqrt()
        })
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
        self.stats_over(candidate, usize::MAX, e_min_um, max_event_ratio)
    }

    /// [`Self::stats`] over the candidate's first `rounds` re-runs.
    fn stats_over(
        &self,
        candidate: usize,
        rounds: usize,
        e_min_um: f64,
        max_event_ratio: f64,
    ) -> Option<RerunStats> {
        let c = self.candidates.get(candidate)?;
        let runs: Vec<Rerun> = c.runs.iter().take(rounds).flatten().copied().collect();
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

    /// A fixed number of re-runs.
    fn plan(candidates: u64, repeats: u64) -> ConfirmPlan {
        ConfirmPlan {
            candidates,
            repeats,
            max_repeats: Some(repeats),
            ..ConfirmPlan::default()
        }
    }

    /// Runs the stage to its end, candidate `i`'s `k`-th re-run costing
    /// `cost(i, k)`; returns the order of the re-runs.
    fn drive(p: &mut ConfirmProgress, cost: impl Fn(usize, usize) -> f64) -> Vec<usize> {
        let mut order = Vec::new();
        while let Some(i) = p.next() {
            p.started += 1;
            let k = p.candidates[i].runs.len();
            p.record(i, run(cost(i, k)));
            order.push(i);
            assert!(order.len() <= 100, "the stage does not end");
        }
        assert!(p.finished());
        order
    }

    fn adaptive() -> ConfirmProgress {
        let (a, b) = (vec![1.0; 8], vec![2.0; 8]);
        // 3 re-runs, up to 5, one standard error
        let plan = ConfirmPlan {
            candidates: 2,
            max_repeats: Some(5),
            ..ConfirmPlan::default()
        };
        ConfirmProgress::new(&plan, Some(&a), &b, &[], &[])
    }

    #[test]
    fn a_clear_leader_after_the_first_rounds_ends_the_stage_there() {
        let mut p = adaptive();
        let noise = [0.0, 1.0, -1.0, 0.5, -0.5];
        // 100 +- 1 against 150 +- 1: fifty standard errors apart
        let order = drive(&mut p, |i, k| 100.0 + 50.0 * i as f64 + noise[k]);
        assert_eq!(order, [0, 1, 0, 1, 0, 1]);
        assert!(p.separated(3));
        assert_eq!(p.winner().unwrap().0, 0);
    }

    #[test]
    fn candidates_within_noise_get_more_rounds_up_to_the_cap() {
        let mut p = adaptive();
        // means 1 apart at an sd of 10: never separated
        let noise = [0.0, 10.0, -10.0, 5.0, -5.0];
        let order = drive(&mut p, |i, k| 100.0 + i as f64 + noise[k]);
        assert_eq!(order, [0, 1, 0, 1, 0, 1, 0, 1, 0, 1], "interleaved, 5 each");
        assert_eq!(p.total(), 10);
        assert!(p.candidates.iter().all(|c| c.runs.len() == 5));
    }

    #[test]
    fn the_stage_stops_at_the_round_that_separates_the_candidates() {
        let mut p = adaptive();
        // three rounds close (hand-computed: means 100 and 102, sd 10 and
        // 9, se of the difference 7.77 > 2), the fourth far apart: means
        // 100 and 114, sd 8.16 and 25.10, se 13.20 < 14
        let a = [90.0, 110.0, 100.0, 100.0, 100.0];
        let b = [93.0, 111.0, 102.0, 150.0, 150.0];
        let order = drive(&mut p, |i, k| if i == 0 { a[k] } else { b[k] });
        assert!(!p.separated(3));
        assert!(p.separated(4));
        assert_eq!(order.len(), 8, "one round more than the minimum");
        assert_eq!(p.planned_repeats(), 4);
    }

    #[test]
    fn a_round_once_begun_is_completed_whatever_its_first_re_run_says() {
        let mut p = adaptive();
        for k in 0..3 {
            for (i, c) in [(0, 100.0), (1, 101.0)] {
                p.started += 1;
                p.record(i, run(c + if k == 1 { 10.0 } else { 0.0 }));
            }
        }
        assert_eq!(p.planned_repeats(), 4, "three close rounds: a fourth");
        // the fourth round's first re-run alone would separate them
        assert_eq!(p.next(), Some(0));
        p.started += 1;
        p.record(0, run(10.0));
        assert_eq!(p.next(), Some(1), "its second half still runs");
        assert!(!p.finished());
    }

    #[test]
    fn a_stage_stored_before_max_repeats_existed_keeps_its_fixed_count() {
        let json = r#"{"candidates":[{"source":"refined","params":[1.0],"runs":[]},
            {"source":"simulated optimum","params":[2.0],"runs":[]}],"repeats":2,"started":0}"#;
        let mut p: ConfirmProgress = serde_json::from_str(json).unwrap();
        let order = drive(&mut p, |i, _| 100.0 + i as f64);
        assert_eq!(order, [0, 1, 0, 1], "never separated, yet 2 each");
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

//! Monte Carlo random walk, paper eq. (4).
//!
//! From the incumbent `P[n-1]` a proposal `P^r = P[n-1] + alpha` is drawn,
//! each `alpha_i` uniform in `[-s * w_i, s * w_i]` where `w_i` is the width of
//! parameter `i`'s bounds and `s` the current step scale. A proposal past a
//! bound is reflected at it, then clipped ([`Bounds::reflect`]), so every
//! candidate lies in Lambda. The proposal is accepted when `J_r < J[n-1]`
//! (strictly). With `proposals_per_step = k > 1` a step evaluates `k`
//! proposals around the same incumbent as one batch and takes the best
//! (lowest cost, lowest index on ties).
//!
//! Step 0 evaluates the start point `P[0]` alone. If it fails (non-finite
//! cost) there is no incumbent yet and steps draw uniform points in Lambda
//! until one succeeds.

use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::error::config_err;
use crate::rng::{Stream, stream_rng, uniform_point};
use crate::{Bounds, Candidate, Evaluation, OptimError, StopReason, TellOutcome};
use rand::Rng;

/// Reduce the step scale after a stall.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shrink {
    /// Evaluations without improvement after which the scale shrinks (and
    /// this count starts again).
    pub after: u64,
    /// Factor in (0, 1) applied to the scale.
    pub factor: f64,
    /// Floor of the scale, in (0, `step_scale`].
    pub min_scale: f64,
}

/// Settings of one random-walk chain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RandomWalkConfig {
    /// Evaluations (failed ones included) the chain may use. Default 5000,
    /// the paper's simulation budget (section 5).
    pub budget: u64,
    /// Initial half-width of the proposal box, as a fraction of each
    /// parameter's bound width, in (0, 1]. Default 0.05.
    pub step_scale: f64,
    /// Stop after this many evaluations without improvement (the paper's "not
    /// more minimised after a number of iterations"); `None`: budget only.
    /// Default `Some(1000)`.
    pub patience: Option<u64>,
    /// Shrinking of the step scale on stall; `None` keeps it fixed as in the
    /// paper. Default `Some(Shrink { after: 100, factor: 0.5, min_scale: 1e-4 })`.
    pub shrink: Option<Shrink>,
    /// Proposals evaluated as one batch per step, the best one taken. Default
    /// 1 (the paper's walk).
    pub proposals_per_step: u32,
    /// Let an evaluation stop once its partial cost reaches the feasible
    /// incumbent's ([`RandomWalk::prune_bound`]): the walk is the same, its
    /// rejected proposals cost less to run, and their recorded costs are
    /// partial. `false` runs every proposal whole. Default true.
    pub prune: bool,
}

impl Default for RandomWalkConfig {
    fn default() -> Self {
        RandomWalkConfig {
            budget: 5000,
            step_scale: 0.05,
            patience: Some(1000),
            shrink: Some(Shrink {
                after: 100,
                factor: 0.5,
                min_scale: 1e-4,
            }),
            proposals_per_step: 1,
            prune: true,
        }
    }
}

impl RandomWalkConfig {
    pub fn validate(&self) -> Result<(), OptimError> {
        if self.budget == 0 {
            return Err(config_err("budget", "must be at least 1 evaluation"));
        }
        if !(self.step_scale.is_finite() && self.step_scale > 0.0 && self.step_scale <= 1.0) {
            return Err(config_err(
                "step_scale",
                format!("must be in (0, 1], got {}", self.step_scale),
            ));
        }
        if self.patience == Some(0) {
            return Err(config_err("patience", "must be at least 1 evaluation"));
        }
        if let Some(s) = &self.shrink {
            if s.after == 0 {
                return Err(config_err("shrink.after", "must be at least 1 evaluation"));
            }
            if !(s.factor > 0.0 && s.factor < 1.0) {
                return Err(config_err(
                    "shrink.factor",
                    format!("must be in (0, 1), got {}", s.factor),
                ));
            }
            if !(s.min_scale > 0.0 && s.min_scale <= self.step_scale) {
                return Err(config_err(
                    "shrink.min_scale",
                    format!(
                        "must be in (0, step_scale = {}], got {}",
                        self.step_scale, s.min_scale
                    ),
                ));
            }
        }
        if self.proposals_per_step == 0 {
            return Err(config_err("proposals_per_step", "must be at least 1"));
        }
        Ok(())
    }
}

/// A scored point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Scored {
    pub params: Vec<f64>,
    pub cost: f64,
    #[serde(default, skip_serializing_if = "crate::is_zero")]
    pub violation: f64,
}

impl Scored {
    pub fn score(&self) -> crate::Score {
        crate::Score {
            cost: self.cost,
            violation: self.violation,
        }
    }
}

/// One random-walk chain as an ask/tell state machine. Its serialised form
/// is the whole state: the random stream of each step is derived from
/// (seed, chain, step), so there is no generator state to lose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RandomWalk {
    cfg: RandomWalkConfig,
    bounds: Bounds,
    seed: u64,
    chain: u32,
    batch: Batch,
    /// `P[n-1], J[n-1]`; `None` until a finite cost has come back.
    incumbent: Option<Scored>,
    evaluations: u64,
    failed: u64,
    since_improvement: u64,
    /// Evaluations since the last improvement or shrink.
    since_shrink: u64,
    scale: f64,
    stop: Option<StopReason>,
}

impl RandomWalk {
    /// A chain starting at `start` (the manual `P[0]`), or at a uniform point
    /// of Lambda drawn from (seed, chain) when `None`. All input is checked
    /// here; see [`RandomWalk::chains`] for many chains at once.
    pub fn new(
        cfg: RandomWalkConfig,
        bounds: Bounds,
        start: Option<Vec<f64>>,
        seed: u64,
        chain: u32,
    ) -> Result<Self, OptimError> {
        cfg.validate()?;
        bounds.validate()?;
        let start = match start {
            Some(p) => {
                bounds.check_point("start", &p)?;
                p
            }
            None => uniform_point(
                &mut stream_rng(seed, Stream::Start, chain as u64, 0),
                &bounds,
            ),
        };
        Ok(RandomWalk {
            scale: cfg.step_scale,
            cfg,
            bounds,
            seed,
            chain,
            batch: Batch::new(0, vec![start]),
            incumbent: None,
            evaluations: 0,
            failed: 0,
            since_improvement: 0,
            since_shrink: 0,
            stop: None,
        })
    }

    /// `n` chains under one seed: chain 0 starts at `p0` when given, the
    /// others (all of them without `p0`) at Latin-hypercube points spread
    /// over Lambda.
    pub fn chains(
        cfg: &RandomWalkConfig,
        bounds: &Bounds,
        p0: Option<Vec<f64>>,
        seed: u64,
        n: u32,
    ) -> Result<Vec<RandomWalk>, OptimError> {
        cfg.validate()?;
        bounds.validate()?;
        if let Some(p) = &p0 {
            bounds.check_point("start", p)?;
        }
        let mut spread = crate::latin_hypercube(bounds, n as usize, seed).into_iter();
        (0..n)
            .map(|chain| {
                let start = match (&p0, chain) {
                    (Some(p), 0) => {
                        spread.next();
                        p.clone()
                    }
                    _ => spread.next().expect("one hypercube point per chain"),
                };
                RandomWalk::new(cfg.clone(), bounds.clone(), Some(start), seed, chain)
            })
            .collect()
    }

    /// The pending candidates of the current step not yet told; the same ones
    /// again until they are told.
    pub fn ask(&mut self) -> Vec<Candidate> {
        if self.stop.is_some() {
            return Vec::new();
        }
        self.batch.ask()
    }

    /// Applies results for pending ids of the current step. Others are
    /// ignored (counted). When the step is complete it is resolved in
    /// candidate-index order and the next step is drawn.
    pub fn tell(&mut self, evals: &[Evaluation]) -> TellOutcome {
        if self.stop.is_some() {
            return TellOutcome {
                ignored: evals.len(),
                ..TellOutcome::default()
            };
        }
        let a = self.batch.apply(evals);
        self.evaluations += a.applied as u64;
        self.failed += a.failed as u64;
        let mut out = TellOutcome {
            applied: a.applied,
            ignored: a.ignored,
            failed: a.failed,
            ..TellOutcome::default()
        };
        if self.batch.is_complete() {
            out.improved = self.advance();
            out.step_advanced = true;
        }
        out
    }

    fn advance(&mut self) -> bool {
        let n = self.batch.slots.len() as u64;
        let improved = match self.batch.best() {
            Some((i, score))
                if self
                    .incumbent
                    .as_ref()
                    .is_none_or(|inc| score.better_than(&inc.score())) =>
            {
                let params = std::mem::take(&mut self.batch.slots[i].params);
                self.incumbent = Some(Scored {
                    params,
                    cost: score.cost,
                    violation: score.violation,
                });
                true
            }
            _ => false,
        };
        if improved {
            self.since_improvement = 0;
            self.since_shrink = 0;
        } else {
            self.since_improvement += n;
            self.since_shrink += n;
            if let Some(s) = &self.cfg.shrink
                && self.since_shrink >= s.after
            {
                self.scale = (self.scale * s.factor).max(s.min_scale);
                self.since_shrink = 0;
            }
        }
        if self.evaluations >= self.cfg.budget {
            self.stop = Some(StopReason::Budget);
        } else if self
            .cfg
            .patience
            .is_some_and(|k| self.since_improvement >= k)
        {
            self.stop = Some(StopReason::Stalled);
        }
        if self.stop.is_some() {
            self.batch.slots.clear();
            return improved;
        }
        let step = self.batch.step + 1;
        let k = (self.cfg.proposals_per_step as u64).min(self.cfg.budget - self.evaluations);
        let mut rng = stream_rng(self.seed, Stream::Walk, self.chain as u64, step);
        let points = (0..k)
            .map(|_| match &self.incumbent {
                Some(inc) => self.propose(&mut rng, &inc.params),
                None => uniform_point(&mut rng, &self.bounds),
            })
            .collect();
        self.batch = Batch::new(step, points);
        improved
    }

    #[inline]
    fn propose(&self, rng: &mut impl Rng, from: &[f64]) -> Vec<f64> {
        from.iter()
            .enumerate()
            .map(|(i, &x)| {
                let alpha = (2.0 * rng.random::<f64>() - 1.0) * self.scale * self.bounds.width(i);
                self.bounds.reflect(i, x + alpha)
            })
            .collect()
    }

    pub fn is_done(&self) -> bool {
        self.stop.is_some()
    }

    /// Why the chain stopped; `None` while it runs.
    pub fn stop_reason(&self) -> Option<StopReason> {
        self.stop
    }

    /// The incumbent `(P[n], J[n])`: the lowest finite cost seen.
    pub fn best(&self) -> Option<(Vec<f64>, f64)> {
        self.incumbent.as_ref().map(|s| (s.params.clone(), s.cost))
    }

    /// The score a candidate of the current step must rank before to be
    /// accepted: the incumbent's (`None` before there is one, or with
    /// `prune` off). An evaluation may stop once it provably cannot, and be
    /// told its partial cost and violation, which rank no better: the walk
    /// goes on exactly as with the whole run (tested).
    pub fn prune_bound(&self) -> Option<crate::Score> {
        if !self.cfg.prune {
            return None;
        }
        self.incumbent
            .as_ref()
            .filter(|inc| inc.cost.is_finite() && inc.violation.is_finite())
            .map(|inc| inc.score())
    }

    /// The incumbent with its constraint violation.
    pub fn best_score(&self) -> Option<(Vec<f64>, crate::Score)> {
        self.incumbent
            .as_ref()
            .map(|s| (s.params.clone(), s.score()))
    }

    pub fn evaluations(&self) -> u64 {
        self.evaluations
    }

    pub fn failed_evaluations(&self) -> u64 {
        self.failed
    }

    pub fn budget(&self) -> u64 {
        self.cfg.budget
    }

    /// The current step (0 is the start point's evaluation).
    pub fn step(&self) -> u64 {
        self.batch.step
    }

    /// The current step scale (shrinks on stall when configured).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    pub fn chain(&self) -> u32 {
        self.chain
    }

    pub fn config(&self) -> &RandomWalkConfig {
        &self.cfg
    }

    pub fn bounds(&self) -> &Bounds {
        &self.bounds
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CandidateId;

    fn bounds() -> Bounds {
        Bounds::new(vec![-1.0; 3], vec![1.0; 3], &["a", "b", "c"]).unwrap()
    }

    fn tell_all(rw: &mut RandomWalk, f: impl Fn(&[f64]) -> f64) -> TellOutcome {
        let evals: Vec<Evaluation> = rw
            .ask()
            .iter()
            .map(|c| Evaluation::new(c.id, f(&c.params)))
            .collect();
        rw.tell(&evals)
    }

    #[test]
    fn first_step_evaluates_the_start_point() {
        let mut rw = RandomWalk::new(
            RandomWalkConfig::default(),
            bounds(),
            Some(vec![0.1, 0.2, 0.3]),
            1,
            0,
        )
        .unwrap();
        let c = rw.ask();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].params, vec![0.1, 0.2, 0.3]);
        assert_eq!(c[0].id, CandidateId { step: 0, index: 0 });
        assert_eq!(rw.ask(), c, "ask is idempotent");
    }

    #[test]
    fn proposals_stay_inside_a_small_box_around_the_incumbent() {
        let cfg = RandomWalkConfig {
            step_scale: 0.1,
            proposals_per_step: 50,
            ..Default::default()
        };
        let start = vec![0.95, 0.0, -0.95];
        let mut rw = RandomWalk::new(cfg, bounds(), Some(start.clone()), 3, 0).unwrap();
        tell_all(&mut rw, |_| 1.0);
        let c = rw.ask();
        assert_eq!(c.len(), 50);
        for cand in &c {
            for (i, (&x, &s)) in cand.params.iter().zip(&start).enumerate() {
                assert!((-1.0..=1.0).contains(&x), "inside Lambda");
                // half-width 0.1 * width 2 = 0.2
                assert!((x - s).abs() <= 0.2 + 1e-12, "param {i}: {x} vs {s}");
            }
        }
    }

    #[test]
    fn accepts_only_strict_improvements() {
        let cfg = RandomWalkConfig {
            proposals_per_step: 1,
            ..Default::default()
        };
        let mut rw = RandomWalk::new(cfg, bounds(), Some(vec![0.0; 3]), 5, 0).unwrap();
        assert!(tell_all(&mut rw, |_| 10.0).improved);
        let out = tell_all(&mut rw, |_| 10.0);
        assert!(out.step_advanced && !out.improved);
        assert_eq!(rw.best().unwrap().0, vec![0.0; 3]);
        let proposal = rw.ask()[0].params.clone();
        assert!(tell_all(&mut rw, |_| 9.0).improved);
        assert_eq!(rw.best(), Some((proposal, 9.0)));
    }

    #[test]
    fn batch_of_proposals_takes_the_best_one() {
        let cfg = RandomWalkConfig {
            proposals_per_step: 8,
            ..Default::default()
        };
        let mut rw = RandomWalk::new(cfg, bounds(), Some(vec![0.0; 3]), 5, 0).unwrap();
        tell_all(&mut rw, |_| 100.0);
        let cands = rw.ask();
        let best = cands
            .iter()
            .map(|c| c.params[0])
            .fold(f64::INFINITY, f64::min);
        tell_all(&mut rw, |p| p[0] + 50.0);
        assert_eq!(rw.best().unwrap().1, best + 50.0);
    }

    #[test]
    fn stops_after_patience_without_improvement() {
        let cfg = RandomWalkConfig {
            patience: Some(10),
            shrink: None,
            budget: 1000,
            ..Default::default()
        };
        let mut rw = RandomWalk::new(cfg, bounds(), Some(vec![0.0; 3]), 5, 0).unwrap();
        while !rw.is_done() {
            tell_all(&mut rw, |_| 1.0);
        }
        assert_eq!(rw.stop_reason(), Some(StopReason::Stalled));
        assert_eq!(rw.evaluations(), 11);
        assert!(rw.ask().is_empty());
    }

    #[test]
    fn stops_exactly_at_the_budget_with_batched_proposals() {
        let cfg = RandomWalkConfig {
            budget: 10,
            proposals_per_step: 4,
            patience: None,
            ..Default::default()
        };
        let mut rw = RandomWalk::new(cfg, bounds(), None, 5, 2).unwrap();
        let mut sizes = vec![];
        while !rw.is_done() {
            sizes.push(rw.ask().len());
            tell_all(&mut rw, |p| p.iter().map(|x| x * x).sum());
        }
        assert_eq!(sizes, vec![1, 4, 4, 1]);
        assert_eq!(rw.evaluations(), 10);
        assert_eq!(rw.stop_reason(), Some(StopReason::Budget));
    }

    #[test]
    fn scale_shrinks_on_stall_down_to_the_floor() {
        let cfg = RandomWalkConfig {
            step_scale: 0.1,
            shrink: Some(Shrink {
                after: 2,
                factor: 0.5,
                min_scale: 0.03,
            }),
            patience: None,
            budget: 100,
            ..Default::default()
        };
        let mut rw = RandomWalk::new(cfg, bounds(), Some(vec![0.0; 3]), 5, 0).unwrap();
        tell_all(&mut rw, |_| 1.0); // start: improvement
        tell_all(&mut rw, |_| 1.0);
        assert_eq!(rw.scale(), 0.1);
        tell_all(&mut rw, |_| 1.0);
        assert_eq!(rw.scale(), 0.05);
        tell_all(&mut rw, |_| 1.0);
        tell_all(&mut rw, |_| 1.0);
        assert_eq!(rw.scale(), 0.03);
    }

    #[test]
    fn failed_start_is_counted_and_walk_restarts_from_uniform_points() {
        let mut rw = RandomWalk::new(
            RandomWalkConfig::default(),
            bounds(),
            Some(vec![0.0; 3]),
            5,
            0,
        )
        .unwrap();
        let out = tell_all(&mut rw, |_| f64::NAN);
        assert_eq!((out.failed, out.improved), (1, false));
        assert_eq!(rw.best(), None);
        assert_eq!(rw.failed_evaluations(), 1);
        tell_all(&mut rw, |_| f64::INFINITY);
        assert_eq!(rw.best(), None);
        assert!(tell_all(&mut rw, |_| 3.0).improved);
        assert_eq!(rw.best().unwrap().1, 3.0);
        assert_eq!((rw.evaluations(), rw.failed_evaluations()), (3, 2));
    }

    #[test]
    fn invalid_config_is_rejected_naming_the_field() {
        let check = |cfg: RandomWalkConfig, field: &str| {
            let err = RandomWalk::new(cfg, bounds(), None, 0, 0).unwrap_err();
            assert!(err.to_string().contains(field), "{err} should name {field}");
        };
        check(
            RandomWalkConfig {
                budget: 0,
                ..Default::default()
            },
            "budget",
        );
        check(
            RandomWalkConfig {
                step_scale: f64::NAN,
                ..Default::default()
            },
            "step_scale",
        );
        check(
            RandomWalkConfig {
                patience: Some(0),
                ..Default::default()
            },
            "patience",
        );
        check(
            RandomWalkConfig {
                proposals_per_step: 0,
                ..Default::default()
            },
            "proposals_per_step",
        );
        check(
            RandomWalkConfig {
                shrink: Some(Shrink {
                    after: 5,
                    factor: f64::NAN,
                    min_scale: 0.01,
                }),
                ..Default::default()
            },
            "shrink.factor",
        );
    }

    #[test]
    fn start_outside_lambda_is_rejected() {
        let err = RandomWalk::new(
            RandomWalkConfig::default(),
            bounds(),
            Some(vec![0.0, 2.0, 0.0]),
            0,
            0,
        )
        .unwrap_err();
        assert!(err.to_string().contains("start") && err.to_string().contains('b'));
    }

    #[test]
    fn chains_start_at_p0_then_spread_over_lambda() {
        let chains = RandomWalk::chains(
            &RandomWalkConfig::default(),
            &bounds(),
            Some(vec![0.5; 3]),
            9,
            4,
        )
        .unwrap();
        assert_eq!(chains.len(), 4);
        let mut starts: Vec<Vec<f64>> = chains
            .into_iter()
            .map(|mut c| c.ask()[0].params.clone())
            .collect();
        assert_eq!(starts[0], vec![0.5; 3]);
        starts.dedup();
        assert_eq!(starts.len(), 4, "distinct starts");
    }

    #[test]
    fn telling_a_partial_score_no_better_than_the_prune_bound_changes_nothing() {
        // a constrained bowl: feasible where a + b <= 0.5
        let cost = |p: &[f64]| p.iter().map(|x| (x - 0.2) * (x - 0.2)).sum::<f64>();
        let violation = |p: &[f64]| (p[0] + p[1] - 0.5).max(0.0);
        let cfg = RandomWalkConfig {
            proposals_per_step: 3,
            ..Default::default()
        };
        let mut whole = RandomWalk::new(cfg.clone(), bounds(), Some(vec![0.9; 3]), 4, 0).unwrap();
        let mut partial = whole.clone();
        let (mut pruned, mut unbounded) = (0, 0);
        for _ in 0..400 {
            let bound = partial.prune_bound();
            if bound.is_none() {
                unbounded += 1;
            }
            let evals = |rw: &mut RandomWalk, prune: bool| -> Vec<Evaluation> {
                rw.ask()
                    .iter()
                    .map(|c| {
                        let (j, v) = (cost(&c.params), violation(&c.params));
                        let whole = crate::Score {
                            cost: j,
                            violation: v,
                        };
                        match bound {
                            // stopped on the way: a partial score between
                            // the bound and the whole one
                            Some(b) if prune && !whole.better_than(&b) => {
                                // each no more than the whole run's, and
                                // together no better than the bound
                                let (pc, pv) = if v > b.violation {
                                    (0.5 * j, b.violation + 0.3 * (v - b.violation))
                                } else {
                                    // as feasible or as infeasible: the
                                    // cost decides
                                    (b.cost + 0.3 * (j - b.cost), v)
                                };
                                let partial = crate::Score {
                                    cost: pc,
                                    violation: pv,
                                };
                                assert!(!partial.better_than(&b), "{partial:?} {b:?}");
                                Evaluation::constrained(c.id, pc, pv)
                            }
                            _ => Evaluation::constrained(c.id, j, v),
                        }
                    })
                    .collect()
            };
            let a = evals(&mut whole, false);
            let b = evals(&mut partial, true);
            pruned += a.iter().zip(&b).filter(|(x, y)| x != y).count();
            assert_eq!(whole.tell(&a), partial.tell(&b));
            assert_eq!(whole, partial, "the walks part");
        }
        assert_eq!(whole.prune_bound(), partial.prune_bound());
        // the test proves something: many runs stopped, from the start (the
        // infeasible 0.9, 0.9) on
        assert!(pruned > 300, "{pruned}");
        assert_eq!(unbounded, 1, "only the start has no incumbent");
        assert!(whole.best_score().unwrap().1.feasible());
    }
}

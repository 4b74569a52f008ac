//! Real-coded genetic algorithm with BLX-alpha crossover (the paper's
//! comparison method, section 5).
//!
//! Generation 0 is the initial population: the seed point (when given) and
//! Latin-hypercube points over Lambda. Each later generation keeps the
//! `elitism` best members of the last one unevaluated and breeds the rest:
//! two parents by tournament selection, BLX-alpha crossover with probability
//! `crossover_rate` (else a copy of the first parent), then per-gene Gaussian
//! mutation with probability `mutation_rate`. BLX-alpha draws each gene
//! uniformly from `[min - alpha*I, max + alpha*I]`, `I = max - min` of the two
//! parents' genes; children are clipped to Lambda (mutations are reflected,
//! then clipped). A failed evaluation ranks below every finite cost.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::batch::{Batch, Told};
use crate::error::config_err;
use crate::rng::{Stream, standard_normal, stream_rng};
use crate::rw::Scored;
use crate::{Bounds, Candidate, Evaluation, OptimError, Score, StopReason, TellOutcome};

/// Settings of one GA population.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GaConfig {
    /// Members per generation, at least 2. Default 100.
    pub population_size: u32,
    /// Generations to evaluate, the initial population included; at least 1.
    /// Default 50.
    pub generations: u64,
    /// Evaluations (failed ones included) the population may use; the last
    /// generation is cut short to fit. Default 5000.
    pub budget: u64,
    /// Members drawn (with replacement) per tournament, 1..=population_size.
    /// Default 3.
    pub tournament_size: u32,
    /// BLX-alpha's extension of the parents' interval, >= 0. Default 0.5.
    pub blx_alpha: f64,
    /// Probability in [0, 1] that a child is a crossover (else a copy of its
    /// first parent). Default 0.9.
    pub crossover_rate: f64,
    /// Per-gene mutation probability in [0, 1]; 0 disables mutation. Default
    /// 0.05.
    pub mutation_rate: f64,
    /// Standard deviation of a mutation, as a fraction of the gene's bound
    /// width, >= 0. Default 0.1.
    pub mutation_scale: f64,
    /// Best members carried unchanged into the next generation, below
    /// population_size. Default 2.
    pub elitism: u32,
}

impl Default for GaConfig {
    fn default() -> Self {
        GaConfig {
            population_size: 100,
            generations: 50,
            budget: 5000,
            tournament_size: 3,
            blx_alpha: 0.5,
            crossover_rate: 0.9,
            mutation_rate: 0.05,
            mutation_scale: 0.1,
            elitism: 2,
        }
    }
}

fn check_unit(field: &'static str, v: f64) -> Result<(), OptimError> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(config_err(field, format!("must be in [0, 1], got {v}")))
    }
}

/// Largest GA population accepted.
pub const MAX_POPULATION: u32 = 10_000;

impl GaConfig {
    pub fn validate(&self) -> Result<(), OptimError> {
        if self.population_size < 2 {
            return Err(config_err(
                "population_size",
                format!("must be at least 2, got {}", self.population_size),
            ));
        }
        // The first generation is drawn whole: an unbounded size would be an
        // unbounded allocation (found by fuzz/campaign_spec: 4e9 members).
        if self.population_size > MAX_POPULATION {
            return Err(config_err(
                "population_size",
                format!(
                    "must be at most {MAX_POPULATION}, got {}",
                    self.population_size
                ),
            ));
        }
        if self.generations == 0 {
            return Err(config_err("generations", "must be at least 1"));
        }
        if self.budget == 0 {
            return Err(config_err("budget", "must be at least 1 evaluation"));
        }
        if self.tournament_size == 0 || self.tournament_size > self.population_size {
            return Err(config_err(
                "tournament_size",
                format!(
                    "must be in 1..={}, got {}",
                    self.population_size, self.tournament_size
                ),
            ));
        }
        if !(self.blx_alpha.is_finite() && self.blx_alpha >= 0.0) {
            return Err(config_err(
                "blx_alpha",
                format!("must be finite and >= 0, got {}", self.blx_alpha),
            ));
        }
        check_unit("crossover_rate", self.crossover_rate)?;
        check_unit("mutation_rate", self.mutation_rate)?;
        if !(self.mutation_scale.is_finite() && self.mutation_scale >= 0.0) {
            return Err(config_err(
                "mutation_scale",
                format!("must be finite and >= 0, got {}", self.mutation_scale),
            ));
        }
        if self.elitism >= self.population_size {
            return Err(config_err(
                "elitism",
                format!(
                    "must be below population_size = {}, got {}",
                    self.population_size, self.elitism
                ),
            ));
        }
        Ok(())
    }
}

/// An evaluated member; `cost: None` is a failed evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Member {
    params: Vec<f64>,
    cost: Option<f64>,
    #[serde(default, skip_serializing_if = "crate::is_zero")]
    violation: f64,
}

impl Member {
    /// Feasibility first, then cost; a failure is worse than any result.
    fn rank(&self) -> Score {
        match self.cost {
            Some(cost) => Score {
                cost,
                violation: self.violation,
            },
            None => Score {
                cost: f64::INFINITY,
                violation: f64::INFINITY,
            },
        }
    }
}

/// One GA population as an ask/tell state machine; a generation is one step.
/// The serialised form is the whole state (the last evaluated generation,
/// the pending one, counters); random streams derive from
/// (seed, population index, generation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ga {
    cfg: GaConfig,
    bounds: Bounds,
    seed: u64,
    population: u32,
    /// The last complete generation, elites first; empty during generation 0.
    parents: Vec<Member>,
    batch: Batch,
    best: Option<Scored>,
    evaluations: u64,
    failed: u64,
    stop: Option<StopReason>,
}

impl Ga {
    /// A population seeded with `seed_point` (e.g. the manual `P[0]`) when
    /// given; `population` is this population's index among those run under
    /// the same seed (it keys the random streams).
    pub fn new(
        cfg: GaConfig,
        bounds: Bounds,
        seed_point: Option<Vec<f64>>,
        seed: u64,
        population: u32,
    ) -> Result<Self, OptimError> {
        cfg.validate()?;
        bounds.validate()?;
        if let Some(p) = &seed_point {
            bounds.check_point("seed_point", p)?;
        }
        let n = (cfg.population_size as u64).min(cfg.budget) as usize;
        let mut points = crate::rng::latin_hypercube_from(
            &mut stream_rng(seed, Stream::Start, population as u64, 0),
            &bounds,
            cfg.population_size as usize,
        );
        if let Some(p) = seed_point {
            points[0] = p;
        }
        points.truncate(n);
        Ok(Ga {
            cfg,
            bounds,
            seed,
            population,
            parents: Vec::new(),
            batch: Batch::new(0, points),
            best: None,
            evaluations: 0,
            failed: 0,
            stop: None,
        })
    }

    /// The untold members of the current generation; the same ones again
    /// until they are told.
    pub fn ask(&mut self) -> Vec<Candidate> {
        if self.stop.is_some() {
            return Vec::new();
        }
        self.batch.ask()
    }

    /// Applies results for pending ids of the current generation; others are
    /// ignored (counted). A complete generation is resolved in index order
    /// and the next one bred.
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
        let improved = match self.batch.best() {
            Some((i, score))
                if self
                    .best
                    .as_ref()
                    .is_none_or(|b| score.better_than(&b.score())) =>
            {
                self.best = Some(Scored {
                    params: self.batch.slots[i].params.clone(),
                    cost: score.cost,
                    violation: score.violation,
                });
                true
            }
            _ => false,
        };
        let children = std::mem::take(&mut self.batch.slots)
            .into_iter()
            .map(|s| Member {
                params: s.params,
                cost: match s.told {
                    Told::Cost(c) => Some(c),
                    _ => None,
                },
                violation: s.violation,
            });
        // Elites of the previous generation, best first (stable: lower index
        // wins ties), then the children in index order.
        let mut order: Vec<usize> = (0..self.parents.len()).collect();
        order.sort_by(|&a, &b| self.parents[a].rank().order(&self.parents[b].rank()));
        order.truncate(self.cfg.elitism as usize);
        let mut next: Vec<Member> = order.iter().map(|&i| self.parents[i].clone()).collect();
        next.extend(children);
        self.parents = next;

        let generation = self.batch.step + 1;
        if self.evaluations >= self.cfg.budget {
            self.stop = Some(StopReason::Budget);
        } else if generation >= self.cfg.generations {
            self.stop = Some(StopReason::Generations);
        }
        if self.stop.is_some() {
            return improved;
        }
        let n_children = (self.cfg.population_size - self.cfg.elitism) as u64;
        let n = n_children.min(self.cfg.budget - self.evaluations) as usize;
        let mut rng = stream_rng(
            self.seed,
            Stream::Genetic,
            self.population as u64,
            generation,
        );
        let points = (0..n).map(|_| self.breed(&mut rng)).collect();
        self.batch = Batch::new(generation, points);
        improved
    }

    fn tournament(&self, rng: &mut impl Rng) -> usize {
        let mut best = rng.random_range(0..self.parents.len());
        for _ in 1..self.cfg.tournament_size {
            let c = rng.random_range(0..self.parents.len());
            if self.parents[c]
                .rank()
                .better_than(&self.parents[best].rank())
            {
                best = c;
            }
        }
        best
    }

    fn breed(&self, rng: &mut impl Rng) -> Vec<f64> {
        let a = &self.parents[self.tournament(rng)].params;
        let b = &self.parents[self.tournament(rng)].params;
        // Always draw the crossover coin so the stream's layout does not
        // depend on the rate.
        let cross = rng.random::<f64>() < self.cfg.crossover_rate;
        let mut child: Vec<f64> = (0..a.len())
            .map(|i| {
                if !cross {
                    return a[i];
                }
                let (lo, hi) = if a[i] <= b[i] {
                    (a[i], b[i])
                } else {
                    (b[i], a[i])
                };
                let ext = self.cfg.blx_alpha * (hi - lo);
                let x = (lo - ext) + rng.random::<f64>() * (hi - lo + 2.0 * ext);
                self.bounds.clip(i, x)
            })
            .collect();
        if self.cfg.mutation_rate > 0.0 {
            for (i, x) in child.iter_mut().enumerate() {
                if rng.random::<f64>() < self.cfg.mutation_rate {
                    let sd = self.cfg.mutation_scale * self.bounds.width(i);
                    *x = self.bounds.reflect(i, *x + sd * standard_normal(rng));
                }
            }
        }
        child
    }

    pub fn is_done(&self) -> bool {
        self.stop.is_some()
    }

    /// Why the population stopped; `None` while it runs.
    pub fn stop_reason(&self) -> Option<StopReason> {
        self.stop
    }

    /// The best result seen (feasible first, then the lowest cost) and its
    /// parameters.
    pub fn best(&self) -> Option<(Vec<f64>, f64)> {
        self.best.as_ref().map(|s| (s.params.clone(), s.cost))
    }

    /// The best result with its constraint violation.
    pub fn best_score(&self) -> Option<(Vec<f64>, Score)> {
        self.best.as_ref().map(|s| (s.params.clone(), s.score()))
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

    /// The current generation (0 is the initial population).
    pub fn step(&self) -> u64 {
        self.batch.step
    }

    pub fn population(&self) -> u32 {
        self.population
    }

    pub fn config(&self) -> &GaConfig {
        &self.cfg
    }

    pub fn bounds(&self) -> &Bounds {
        &self.bounds
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> Bounds {
        Bounds::new(vec![0.0; 4], vec![10.0; 4], &["a", "b", "c", "d"]).unwrap()
    }

    fn tell_all(ga: &mut Ga, f: impl Fn(&[f64]) -> f64) -> TellOutcome {
        let evals: Vec<Evaluation> = ga
            .ask()
            .iter()
            .map(|c| Evaluation::new(c.id, f(&c.params)))
            .collect();
        ga.tell(&evals)
    }

    fn sum(p: &[f64]) -> f64 {
        p.iter().sum()
    }

    #[test]
    fn initial_population_holds_the_seed_point_and_spreads_over_lambda() {
        let cfg = GaConfig {
            population_size: 10,
            ..Default::default()
        };
        let mut ga = Ga::new(cfg, bounds(), Some(vec![1.0; 4]), 3, 0).unwrap();
        let c = ga.ask();
        assert_eq!(c.len(), 10);
        assert_eq!(c[0].params, vec![1.0; 4]);
        let mut firsts: Vec<u32> = c[1..].iter().map(|c| c.params[0] as u32).collect();
        firsts.sort();
        firsts.dedup();
        assert!(firsts.len() >= 8, "hypercube spread: {firsts:?}");
        assert_eq!(ga.ask(), c, "ask is idempotent");
    }

    #[test]
    fn elites_survive_and_children_fill_the_generation() {
        let cfg = GaConfig {
            population_size: 10,
            elitism: 2,
            ..Default::default()
        };
        let mut ga = Ga::new(cfg, bounds(), Some(vec![0.0; 4]), 3, 0).unwrap();
        let first = ga.ask();
        assert!(tell_all(&mut ga, sum).improved);
        assert_eq!(ga.best(), Some((vec![0.0; 4], 0.0)));
        assert_eq!(ga.ask().len(), 8, "population minus elites");
        tell_all(&mut ga, |_| 50.0);
        // the parents of generation 2 start with generation 0's two best
        let mut by_cost: Vec<&Candidate> = first.iter().collect();
        by_cost.sort_by(|a, b| sum(&a.params).total_cmp(&sum(&b.params)));
        assert_eq!(ga.parents[0].params, by_cost[0].params);
        assert_eq!(ga.parents[1].params, by_cost[1].params);
        assert_eq!(ga.parents.len(), 10);
        assert_eq!(ga.best().unwrap().1, 0.0, "worse children keep the best");
    }

    #[test]
    fn ranking_is_feasibility_first() {
        let m = |cost: Option<f64>, violation: f64| Member {
            params: vec![],
            cost,
            violation,
        };
        // feasible dear < infeasible cheap < more infeasible < failed
        let order = [
            m(Some(9.0), 0.0),
            m(Some(1.0), 0.2),
            m(Some(0.5), 0.7),
            m(None, 0.0),
        ];
        for (i, a) in order.iter().enumerate() {
            for (j, b) in order.iter().enumerate() {
                assert_eq!(a.rank().better_than(&b.rank()), i < j, "{i} vs {j}");
            }
        }
    }

    #[test]
    fn a_constrained_population_keeps_a_feasible_best() {
        // cost: the sum of the genes; feasible only where gene 0 >= 5, so
        // the unconstrained optimum (all zero) is out
        let cfg = GaConfig {
            population_size: 20,
            generations: 30,
            budget: 600,
            ..Default::default()
        };
        let mut ga = Ga::new(cfg, bounds(), None, 3, 0).unwrap();
        while !ga.is_done() {
            let evals: Vec<Evaluation> = ga
                .ask()
                .iter()
                .map(|c| {
                    let v = (5.0 - c.params[0]).max(0.0);
                    Evaluation::constrained(c.id, c.params.iter().sum(), v)
                })
                .collect();
            ga.tell(&evals);
        }
        let (p, score) = ga.best_score().unwrap();
        assert!(score.feasible(), "{score:?}");
        assert!(p[0] >= 5.0 && p[0] < 6.5, "{p:?}");
        let mut free = Ga::new(ga.cfg.clone(), bounds(), None, 3, 0).unwrap();
        while !free.is_done() {
            let evals: Vec<Evaluation> = free
                .ask()
                .iter()
                .map(|c| Evaluation::new(c.id, c.params.iter().sum()))
                .collect();
            free.tell(&evals);
        }
        assert!(free.best().unwrap().0[0] < 2.0);
    }

    #[test]
    fn blx_children_stay_in_the_extended_parent_box_and_in_lambda() {
        let cfg = GaConfig {
            crossover_rate: 1.0,
            mutation_rate: 0.0,
            blx_alpha: 0.5,
            ..Default::default()
        };
        let mut ga = Ga::new(cfg, bounds(), None, 4, 0).unwrap();
        let (a, b) = (vec![2.0, 4.0, 9.0, 5.0], vec![4.0, 2.0, 9.5, 5.0]);
        ga.parents = vec![
            Member {
                params: a.clone(),
                cost: Some(1.0),
                violation: 0.0,
            },
            Member {
                params: b.clone(),
                cost: Some(1.0),
                violation: 0.0,
            },
        ];
        let mut rng = stream_rng(1, Stream::Genetic, 0, 1);
        let mut outside = 0;
        for _ in 0..2000 {
            let c = ga.breed(&mut rng);
            for i in 0..4 {
                let (lo, hi) = (a[i].min(b[i]), a[i].max(b[i]));
                let ext = 0.5 * (hi - lo);
                let x = c[i];
                assert!(x >= lo - ext && x <= (hi + ext).min(10.0), "gene {i}: {x}");
                if x < lo || x > hi {
                    outside += 1;
                }
            }
            assert_eq!(c[3], 5.0, "equal parents give the same gene");
        }
        // the alpha extension is used (about half the draws on genes 0-2
        // for a crossover of a and b)
        assert!(outside > 1000, "{outside}");
    }

    #[test]
    fn stops_at_generations_or_budget() {
        let cfg = GaConfig {
            population_size: 10,
            generations: 3,
            elitism: 1,
            ..Default::default()
        };
        let mut ga = Ga::new(cfg.clone(), bounds(), None, 1, 0).unwrap();
        let mut sizes = vec![];
        while !ga.is_done() {
            sizes.push(ga.ask().len());
            tell_all(&mut ga, sum);
        }
        assert_eq!(sizes, vec![10, 9, 9]);
        assert_eq!(ga.stop_reason(), Some(StopReason::Generations));

        let cfg = GaConfig {
            budget: 25,
            generations: 100,
            ..cfg
        };
        let mut ga = Ga::new(cfg, bounds(), None, 1, 0).unwrap();
        let mut sizes = vec![];
        while !ga.is_done() {
            sizes.push(ga.ask().len());
            tell_all(&mut ga, sum);
        }
        assert_eq!(sizes, vec![10, 9, 6]);
        assert_eq!(ga.evaluations(), 25);
        assert_eq!(ga.stop_reason(), Some(StopReason::Budget));
    }

    #[test]
    fn invalid_config_is_rejected_naming_the_field() {
        let check = |cfg: GaConfig, field: &str| {
            let err = Ga::new(cfg, bounds(), None, 0, 0).unwrap_err();
            assert!(err.to_string().contains(field), "{err} should name {field}");
        };
        let d = GaConfig::default;
        check(
            GaConfig {
                population_size: 1,
                ..d()
            },
            "population_size",
        );
        check(
            GaConfig {
                population_size: 4_000_000_000,
                ..d()
            },
            "population_size",
        );
        check(GaConfig { budget: 0, ..d() }, "budget");
        check(
            GaConfig {
                generations: 0,
                ..d()
            },
            "generations",
        );
        check(
            GaConfig {
                blx_alpha: f64::NAN,
                ..d()
            },
            "blx_alpha",
        );
        check(
            GaConfig {
                crossover_rate: 1.5,
                ..d()
            },
            "crossover_rate",
        );
        check(
            GaConfig {
                mutation_rate: f64::NAN,
                ..d()
            },
            "mutation_rate",
        );
        check(
            GaConfig {
                mutation_scale: -1.0,
                ..d()
            },
            "mutation_scale",
        );
        check(
            GaConfig {
                tournament_size: 0,
                ..d()
            },
            "tournament_size",
        );
        check(
            GaConfig {
                elitism: 100,
                ..d()
            },
            "elitism",
        );
    }

    #[test]
    fn seed_point_outside_lambda_is_rejected() {
        let err = Ga::new(
            GaConfig::default(),
            bounds(),
            Some(vec![1.0, 1.0, 11.0, 1.0]),
            0,
            0,
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("seed_point") && msg.contains(" c "), "{msg}");
    }
}

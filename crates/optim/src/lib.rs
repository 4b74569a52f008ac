//! Optimisers for the controller parameters: the paper's Monte Carlo random
//! walk (eq. 4) and a BLX-alpha real-coded GA, both as deterministic,
//! serialisable ask/tell state machines.
//!
//! - [`RandomWalk`], [`Ga`]: `ask()` returns the pending candidates of the
//!   current step, `tell()` applies costs by [`CandidateId`]; a step advances
//!   only when all its candidates are told, and is resolved in candidate-index
//!   order. Random streams are derived per (seed, chain or population, step),
//!   so a run depends neither on the order results arrive in nor on how they
//!   were split into `tell` calls, and a state restored from JSON continues
//!   bit-identically ([`Optimizer::to_json`]).
//! - [`Bo`]: noise-aware Bayesian optimisation (a GP on log cost, noisy
//!   expected improvement in a trust region around the start) for a few
//!   expensive rig trials; its own state machine, one candidate per step,
//!   not an [`Optimizer`] kind.
//! - [`Optimizer`]: any of them, as the coordinator stores it.
//! - [`run_to_completion`]: a synchronous driver for single-process runs.
//!
//! Costs: lower is better; a NaN or infinite cost is a failed evaluation
//! (counted, never best). `evaluations()` counts every applied result,
//! failed ones included, and the budget is in those units.
//!
//! ```
//! use twintune_optim::*;
//! let bounds = Bounds::new(vec![0.0; 2], vec![1.0; 2], &["kp_c", "ki_c"])?;
//! let cfg = RandomWalkConfig { budget: 200, ..Default::default() };
//! let mut opts: Vec<Optimizer> = RandomWalk::chains(&cfg, &bounds, Some(vec![0.9, 0.9]), 7, 4)?
//!     .into_iter()
//!     .map(Optimizer::from)
//!     .collect();
//! let sphere = |p: &[f64]| p.iter().map(|x| (x - 0.5).powi(2)).sum::<f64>();
//! run_to_completion(
//!     &mut opts,
//!     |batch| batch.iter().map(|c| sphere(&c.params)).collect(),
//!     |_chain, _cand, _cost, _best| {},
//! )?;
//! assert!(opts.iter().all(|o| o.is_done()));
//! let state = opts[0].to_json(); // what the coordinator persists
//! assert_eq!(Optimizer::from_json(&state)?, opts[0]);
//! # Ok::<(), OptimError>(())
//! ```
//!
//! Tested on 8-dimensional functions with bounds (`tests/known_functions.rs`,
//! fixed seeds; optimum 0 for all):
//!
//! | function, bounds          | random walk                                   | GA (defaults otherwise)                   |
//! |---------------------------|-----------------------------------------------|-------------------------------------------|
//! | sphere, [-5, 5]           | 1 chain, 3000 evals: f < 1e-2                 | pop 50, 5000 evals: f < 1e-2              |
//! | Rosenbrock, [-2.048, 2.048] | 4 chains x 20000 evals: f < 1                | pop 100, 40000 evals: f < 10              |
//! | Rastrigin, [-5.12, 5.12]  | 32 chains x 2500, step_scale 0.3: f < 10      | pop 100, 20000 evals: f < 5               |
//!
//! The walk is local (as in the paper): on Rastrigin it relies on many
//! chains spread over Lambda.

mod batch;
mod bo;
mod bounds;
mod error;
mod ga;
mod rng;
mod rw;

pub use bo::{Bo, BoConfig};
pub use bounds::Bounds;
pub use error::OptimError;
pub use ga::{Ga, GaConfig};
pub use rng::latin_hypercube;
pub use rw::{RandomWalk, RandomWalkConfig, Shrink};

use serde::{Deserialize, Serialize};

/// Identifies a candidate within one optimiser instance: the step (random
/// walk step or GA generation) and the candidate's index in it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct CandidateId {
    pub step: u64,
    pub index: u32,
}

/// A parameter vector to evaluate, in the bounds' parameter order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub id: CandidateId,
    pub params: Vec<f64>,
}

/// The cost of one candidate; non-finite means the evaluation failed.
/// `violation` says how far its outcome breaks the campaign's constraints
/// (0: feasible); a NaN or negative one fails the evaluation too.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub id: CandidateId,
    pub cost: f64,
    #[serde(default)]
    pub violation: f64,
}

impl Evaluation {
    /// An unconstrained result.
    pub fn new(id: CandidateId, cost: f64) -> Self {
        Evaluation {
            id,
            cost,
            violation: 0.0,
        }
    }

    pub fn constrained(id: CandidateId, cost: f64, violation: f64) -> Self {
        Evaluation {
            id,
            cost,
            violation,
        }
    }
}

/// A violation of 0 is left out of stored states, so states written before
/// constraints existed, and unconstrained ones, keep their bytes.
pub(crate) fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// A told result as the optimisers rank it: feasibility first (Deb's
/// rules): a feasible point beats an infeasible one, two infeasible ones
/// rank by violation, two feasible ones by cost. Without constraints every
/// violation is 0 and this is the plain order on cost.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub cost: f64,
    pub violation: f64,
}

impl Score {
    pub fn better_than(&self, other: &Score) -> bool {
        self.order(other) == std::cmp::Ordering::Less
    }

    pub fn order(&self, other: &Score) -> std::cmp::Ordering {
        let feasible = |s: &Score| s.violation <= 0.0;
        match (feasible(self), feasible(other)) {
            (true, true) => self.cost.total_cmp(&other.cost),
            (true, false) => std::cmp::Ordering::Less,
            (false, true) => std::cmp::Ordering::Greater,
            (false, false) => self
                .violation
                .total_cmp(&other.violation)
                .then(self.cost.total_cmp(&other.cost)),
        }
    }

    pub fn feasible(&self) -> bool {
        self.violation <= 0.0
    }
}

/// What one `tell` call did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TellOutcome {
    /// Results applied to pending candidates (failed ones included).
    pub applied: usize,
    /// Results ignored: unknown, stale (another step) or duplicate ids, or
    /// any result once the optimiser is done.
    pub ignored: usize,
    /// Applied results with a non-finite cost.
    pub failed: usize,
    /// The step completed with a new best.
    pub improved: bool,
    /// The step completed (the next one, if any, is ready to ask).
    pub step_advanced: bool,
}

/// Why an optimiser stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopReason {
    /// The evaluation budget is spent.
    Budget,
    /// Random walk: `patience` evaluations without improvement.
    Stalled,
    /// GA: the configured number of generations is done.
    Generations,
}

/// Any kind, as the coordinator stores it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Optimizer {
    RandomWalk(RandomWalk),
    Ga(Ga),
    Bo(Bo),
}

macro_rules! delegate {
    ($self:ident, $o:ident => $e:expr) => {
        match $self {
            Optimizer::RandomWalk($o) => $e,
            Optimizer::Ga($o) => $e,
            Optimizer::Bo($o) => $e,
        }
    };
}

impl Optimizer {
    pub fn ask(&mut self) -> Vec<Candidate> {
        delegate!(self, o => o.ask())
    }
    pub fn tell(&mut self, evals: &[Evaluation]) -> TellOutcome {
        delegate!(self, o => o.tell(evals))
    }
    pub fn is_done(&self) -> bool {
        delegate!(self, o => o.is_done())
    }
    pub fn stop_reason(&self) -> Option<StopReason> {
        delegate!(self, o => o.stop_reason())
    }
    pub fn best(&self) -> Option<(Vec<f64>, f64)> {
        delegate!(self, o => o.best())
    }
    /// The incumbent with its violation (0 for `Bo`, which ranks by cost).
    pub fn best_score(&self) -> Option<(Vec<f64>, Score)> {
        match self {
            Optimizer::RandomWalk(o) => o.best_score(),
            Optimizer::Ga(o) => o.best_score(),
            Optimizer::Bo(o) => o.best().map(|(p, cost)| {
                (
                    p,
                    Score {
                        cost,
                        violation: 0.0,
                    },
                )
            }),
        }
    }
    /// A score a pending candidate must rank before to change what the
    /// optimiser does, so its evaluation may stop once it provably cannot
    /// and report its partial score: the random walk's incumbent
    /// ([`RandomWalk::prune_bound`]). The GA ranks its whole population and
    /// BO models every cost: `None`.
    pub fn prune_bound(&self) -> Option<Score> {
        match self {
            Optimizer::RandomWalk(o) => o.prune_bound(),
            Optimizer::Ga(_) | Optimizer::Bo(_) => None,
        }
    }
    pub fn evaluations(&self) -> u64 {
        delegate!(self, o => o.evaluations())
    }
    pub fn failed_evaluations(&self) -> u64 {
        delegate!(self, o => o.failed_evaluations())
    }
    pub fn budget(&self) -> u64 {
        delegate!(self, o => o.budget())
    }
    pub fn step(&self) -> u64 {
        delegate!(self, o => o.step())
    }
    pub fn bounds(&self) -> &Bounds {
        delegate!(self, o => o.bounds())
    }
    /// "random_walk", "ga" or "bo".
    pub fn kind(&self) -> &'static str {
        match self {
            Optimizer::RandomWalk(_) => "random_walk",
            Optimizer::Ga(_) => "ga",
            Optimizer::Bo(_) => "bo",
        }
    }

    /// Tried points, most promising first: the Gaussian process's posterior
    /// ranking for `Bo`; the incumbent alone for the others.
    pub fn ranking(&self) -> Vec<Vec<f64>> {
        match self {
            Optimizer::Bo(o) => o.posterior_ranking().into_iter().map(|p| p.0).collect(),
            _ => self.best().map(|b| vec![b.0]).unwrap_or_default(),
        }
    }

    /// The whole state as JSON. Floats are written in shortest round-trip
    /// form and this crate enables serde_json's `float_roundtrip` parsing, so
    /// [`Optimizer::from_json`] restores every bit.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self)
            .expect("optimizer state serialises: no maps with non-string keys")
    }

    /// Restores a state written by [`Optimizer::to_json`], re-checking its
    /// bounds and config.
    pub fn from_json(json: &str) -> Result<Optimizer, OptimError> {
        let o: Optimizer =
            serde_json::from_str(json).map_err(|e| OptimError::State(e.to_string()))?;
        o.bounds().validate()?;
        match &o {
            Optimizer::RandomWalk(w) => w.config().validate()?,
            Optimizer::Ga(g) => g.config().validate()?,
            Optimizer::Bo(b) => b.validate()?,
        }
        Ok(o)
    }
}

impl From<RandomWalk> for Optimizer {
    fn from(o: RandomWalk) -> Self {
        Optimizer::RandomWalk(o)
    }
}

impl From<Ga> for Optimizer {
    fn from(o: Ga) -> Self {
        Optimizer::Ga(o)
    }
}

impl From<Bo> for Optimizer {
    fn from(o: Bo) -> Self {
        Optimizer::Bo(o)
    }
}

/// Runs optimisers to completion in one process: each round gathers the
/// pending candidates of all running optimisers into one batch, calls `eval`
/// once with it (costs in the same order; non-finite = failed), tells the
/// results back, and calls `on_eval(optimizer index, candidate, cost, best so
/// far of that optimizer)` per candidate in batch order. Returns an error,
/// with nothing told for that round, if `eval` returns the wrong number of
/// costs.
pub fn run_to_completion<F, G>(
    opts: &mut [Optimizer],
    mut eval: F,
    mut on_eval: G,
) -> Result<(), OptimError>
where
    F: FnMut(&[Candidate]) -> Vec<f64>,
    G: FnMut(usize, &Candidate, f64, f64),
{
    let mut batch: Vec<Candidate> = Vec::new();
    // (optimizer index, start, end) of each optimizer's slice of the batch
    let mut spans: Vec<(usize, usize, usize)> = Vec::new();
    let mut evals: Vec<Evaluation> = Vec::new();
    loop {
        batch.clear();
        spans.clear();
        for (i, o) in opts.iter_mut().enumerate() {
            let start = batch.len();
            batch.extend(o.ask());
            if batch.len() > start {
                spans.push((i, start, batch.len()));
            }
        }
        if batch.is_empty() {
            return Ok(());
        }
        let costs = eval(&batch);
        if costs.len() != batch.len() {
            return Err(OptimError::EvalLength {
                expected: batch.len(),
                got: costs.len(),
            });
        }
        for &(i, start, end) in &spans {
            // Best so far as the optimizer will report it: the lowest finite
            // cost seen, taken in candidate order.
            let mut best = opts[i].best().map_or(f64::INFINITY, |b| b.1);
            for (c, &cost) in batch[start..end].iter().zip(&costs[start..end]) {
                if cost.is_finite() && cost < best {
                    best = cost;
                }
                on_eval(i, c, cost, best);
            }
            evals.clear();
            evals.extend(
                batch[start..end]
                    .iter()
                    .zip(&costs[start..end])
                    .map(|(c, &cost)| Evaluation::new(c.id, cost)),
            );
            opts[i].tell(&evals);
        }
    }
}

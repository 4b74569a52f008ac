//! A batch of candidates scored over their scenarios, split over threads:
//! the one batch evaluation `twintune optimize` and the workers share (each
//! brings its own plants through [`PlantFactory`]).

use twintune_optim::Score;

use crate::closed_loop::{LoopConfig, RunMetrics, run_closed_loop};
use crate::params::ControllerParams;
use crate::plant::{BatchPlant, PlantError, SplitPlant};
use crate::reference::Reference;
use crate::robust::{
    Constraints, RobustConfig, Scenario, run_scenarios, run_scenarios_fused_pruned,
};

/// Where a batch's plants come from.
pub trait PlantFactory: Sync {
    /// A plant of `lanes` candidates whose run noise comes from `seed`.
    fn open(&self, seed: u64, lanes: usize) -> Result<Box<dyn BatchPlant>, PlantError>;

    /// Whether the plant has no run noise (the surrogate): its lanes ignore
    /// the seed, so all scenarios can share one plant.
    fn seedless(&self) -> bool;

    /// Plants a candidate is scored on beside each other (an ensemble of
    /// models; 1: the plant alone). Only a seedless factory has more than
    /// one.
    fn members(&self) -> usize {
        1
    }

    /// As [`PlantFactory::open`], of member `member` (< `members()`).
    fn open_member(
        &self,
        member: usize,
        seed: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, PlantError> {
        debug_assert_eq!(member, 0, "a factory of one member");
        self.open(seed, lanes)
    }
}

/// One controller's runs on every member of `factory`: `first`, its run on
/// member 0 (which the caller ran, traced), then each other member's run
/// (`[first]` for a plant of one member). An ensemble predicts by their
/// mean ([`RunMetrics::members_mean`]).
pub fn member_runs(
    factory: &dyn PlantFactory,
    first: RunMetrics,
    params: &ControllerParams,
    reference: &Reference,
    cfg: &LoopConfig,
    seed: u64,
) -> Result<Vec<RunMetrics>, PlantError> {
    let mut runs = vec![first];
    for k in 1..factory.members() {
        let mut plant = factory.open_member(k, seed, 1)?;
        runs.push(
            run_closed_loop(plant.as_mut(), std::slice::from_ref(params), reference, cfg)?[0],
        );
    }
    Ok(runs)
}

/// Candidates below which a chunk is not split further: a candidate is a
/// thousand iterations per scenario (a tenth of a millisecond and more), a
/// thread's start and join a few microseconds.
pub const MIN_CHUNK: usize = 4;

/// Every candidate of `params` over `runs`, aggregated by `robust`, on up to
/// `threads` threads, a plant per chunk. A candidate with a bound in
/// `limits` (missing entries: none) may stop once it cannot rank before it
/// (`true` beside its partial metrics). A candidate's metrics do not depend
/// on the others sharing its plant (the surrogate's kernel sums each element
/// in one order; a crystal batch is clones of one crystal), so the split
/// changes no result.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    factory: &dyn PlantFactory,
    params: &[ControllerParams],
    limits: &[Option<Score>],
    runs: &[Scenario],
    robust: &RobustConfig,
    cfg: &LoopConfig,
    constraints: &Constraints,
    threads: usize,
) -> Result<Vec<(RunMetrics, bool)>, PlantError> {
    if params.is_empty() {
        return Ok(Vec::new());
    }
    let limits: Vec<Option<Score>> = (0..params.len())
        .map(|i| limits.get(i).copied().flatten())
        .collect();
    let chunk = params.len().div_ceil(threads.max(1)).max(MIN_CHUNK);
    let parts: Vec<Result<Vec<(RunMetrics, bool)>, PlantError>> = std::thread::scope(|s| {
        let handles: Vec<_> = params
            .chunks(chunk)
            .zip(limits.chunks(chunk))
            .map(|(p, l)| s.spawn(move || run_chunk(factory, p, l, runs, robust, cfg, constraints)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("simulation thread panicked"))
            .collect()
    });
    let mut out = Vec::with_capacity(params.len());
    for part in parts {
        out.extend(part?);
    }
    Ok(out)
}

fn run_chunk(
    factory: &dyn PlantFactory,
    params: &[ControllerParams],
    limits: &[Option<Score>],
    runs: &[Scenario],
    robust: &RobustConfig,
    cfg: &LoopConfig,
    constraints: &Constraints,
) -> Result<Vec<(RunMetrics, bool)>, PlantError> {
    let members = factory.members();
    if members > 1 {
        // An ensemble: every scenario on every member, member-major, so
        // member k's lanes are one block of a split plant; the aggregate
        // runs over all of them, a member being one more scenario.
        let lanes = params.len() * runs.len();
        let seed = runs.first().map_or(0, |r| r.plant_seed);
        let plants = (0..members)
            .map(|k| factory.open_member(k, seed, lanes))
            .collect::<Result<Vec<_>, _>>()?;
        let mut plant = SplitPlant::new(plants);
        let all: Vec<Scenario> = (0..members).flat_map(|_| runs.iter().cloned()).collect();
        return run_scenarios_fused_pruned(
            &mut plant,
            params,
            &all,
            robust,
            cfg,
            constraints,
            limits,
        );
    }
    if factory.seedless() || runs.len() == 1 {
        // One plant for every scenario: S times the candidates per step for
        // the surrogate's blocked kernel, the same metrics bitwise; a lone
        // scenario of a noisy plant is its plant with that scenario's seed.
        // A stopped candidate fires no more.
        let seed = runs.first().map_or(0, |r| r.plant_seed);
        let mut plant = factory.open(seed, params.len() * runs.len())?;
        return run_scenarios_fused_pruned(
            plant.as_mut(),
            params,
            runs,
            robust,
            cfg,
            constraints,
            limits,
        );
    }
    // Each scenario of a noisy plant has its own seed: one plant each, run
    // whole (a crystal steps every lane, pulse or not, so stopping one would
    // save little).
    let mut plant = |seed: u64, n: usize| factory.open(seed, n);
    let m = run_scenarios(&mut plant, params, runs, robust, cfg)?;
    Ok(m.into_iter().map(|m| (m, false)).collect())
}

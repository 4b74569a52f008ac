//! What the examples that tune on the crystal itself share: the default
//! Lambda and the tuning they run (a BLX-alpha GA of 60 x 40 seeded with
//! P[0], then a random walk of 600 from its best), each evaluation done by
//! the example's own `drive`.

use twintune_control::{ControllerParams, DEFAULT_LAMBDA, PARAM_NAMES};
use twintune_optim::{Bounds, Ga, GaConfig, Optimizer, RandomWalk, RandomWalkConfig};

/// The default Lambda (examples/tune.toml's too).
pub fn lambda() -> Bounds {
    Bounds::new(
        DEFAULT_LAMBDA.iter().map(|b| b[0]).collect(),
        DEFAULT_LAMBDA.iter().map(|b| b[1]).collect(),
        &PARAM_NAMES,
    )
    .expect("valid bounds")
}

/// The GA then the walk with optimiser seed `seed`; `drive` runs an
/// optimiser to its end. Returns the walk's best and its cost.
pub fn ga_then_walk(seed: u64, mut drive: impl FnMut(&mut Optimizer)) -> (ControllerParams, f64) {
    let bounds = lambda();
    let p0 = ControllerParams::PAPER_SIMULATED.to_array().to_vec();
    let ga = GaConfig {
        population_size: 60,
        generations: 40,
        budget: 2400,
        ..GaConfig::default()
    };
    let mut opt = Optimizer::Ga(Ga::new(ga, bounds.clone(), Some(p0), seed, 0).expect("valid GA"));
    drive(&mut opt);
    let (best, _) = opt.best().expect("a best after the budget");
    let rw = RandomWalkConfig {
        budget: 600,
        ..RandomWalkConfig::default()
    };
    let mut opt = Optimizer::RandomWalk(
        RandomWalk::new(rw, bounds, Some(best), seed, 0).expect("valid walk"),
    );
    drive(&mut opt);
    let (best, cost) = opt.best().expect("a best after the budget");
    (
        ControllerParams::from_slice(&best).expect("inside Lambda"),
        cost,
    )
}

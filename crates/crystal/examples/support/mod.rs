//! What the examples that tune on the crystal itself share: the law's
//! default Lambda and the tuning they run (a BLX-alpha GA of 60 x 40 seeded with
//! P[0], then a random walk of 600 from its best), each evaluation done by
//! the example's own `drive`.

use twintune_control::{ControllerParams, LawKind};
use twintune_optim::{Bounds, Ga, GaConfig, Optimizer, RandomWalk, RandomWalkConfig};

/// The law's default Lambda (examples/tune.toml's too).
pub fn lambda(law: LawKind) -> Bounds {
    let b = law.lambda();
    Bounds::new(
        b.iter().map(|b| b[0]).collect(),
        b.iter().map(|b| b[1]).collect(),
        &law.param_names(),
    )
    .expect("valid bounds")
}

/// The GA then the walk with optimiser seed `seed`; `drive` runs an
/// optimiser to its end. Returns the walk's best and its cost, from the
/// law's P[0] in its Lambda.
pub fn ga_then_walk(
    law: LawKind,
    seed: u64,
    mut drive: impl FnMut(&mut Optimizer),
) -> (ControllerParams, f64) {
    let bounds = lambda(law);
    let p0 = law.start().values().to_vec();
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
        ControllerParams::new(law, best).expect("inside Lambda"),
        cost,
    )
}

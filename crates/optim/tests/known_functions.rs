//! Each optimiser on known 8-dimensional functions with bounds must reach a
//! stated tolerance of the known optimum (0 for all three) within a stated
//! budget. Seeds are fixed, so the runs are reproducible; the tolerances
//! leave margin over what these seeds reach.

use twintune_optim::*;

const D: usize = 8;

fn sphere(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum()
}

fn rosenbrock(x: &[f64]) -> f64 {
    x.windows(2)
        .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
        .sum()
}

fn rastrigin(x: &[f64]) -> f64 {
    10.0 * x.len() as f64
        + x.iter()
            .map(|v| v * v - 10.0 * (std::f64::consts::TAU * v).cos())
            .sum::<f64>()
}

fn bounds(half: f64) -> Bounds {
    Bounds::new(vec![-half; D], vec![half; D], &[]).unwrap()
}

/// Runs the optimisers to completion on `f`; returns (best cost over all,
/// total evaluations).
fn run(mut opts: Vec<Optimizer>, f: fn(&[f64]) -> f64) -> (f64, u64) {
    run_to_completion(
        &mut opts,
        |batch| batch.iter().map(|c| f(&c.params)).collect(),
        |_, _, _, _| {},
    )
    .unwrap();
    let best = opts
        .iter()
        .filter_map(|o| o.best())
        .map(|b| b.1)
        .fold(f64::INFINITY, f64::min);
    (best, opts.iter().map(|o| o.evaluations()).sum())
}

fn walks(cfg: RandomWalkConfig, b: &Bounds, chains: u32, seed: u64) -> Vec<Optimizer> {
    RandomWalk::chains(&cfg, b, None, seed, chains)
        .unwrap()
        .into_iter()
        .map(Optimizer::from)
        .collect()
}

fn gas(cfg: GaConfig, b: &Bounds, pops: u32, seed: u64) -> Vec<Optimizer> {
    (0..pops)
        .map(|p| {
            Ga::new(cfg.clone(), b.clone(), None, seed, p)
                .unwrap()
                .into()
        })
        .collect()
}

fn check(name: &str, (best, evals): (f64, u64), tol: f64, budget: u64) {
    eprintln!(
        "{name}: best {best:.3e} after {evals} evaluations (tolerance {tol}, budget {budget})"
    );
    assert!(
        evals <= budget,
        "{name}: {evals} evaluations > budget {budget}"
    );
    assert!(best < tol, "{name}: best {best} not below {tol}");
}

#[test]
fn random_walk_reaches_sphere_optimum() {
    let cfg = RandomWalkConfig {
        budget: 3000,
        ..Default::default()
    };
    check(
        "rw sphere",
        run(walks(cfg, &bounds(5.0), 1, 1), sphere),
        1e-2,
        3000,
    );
}

#[test]
fn random_walk_reaches_rosenbrock_optimum() {
    let cfg = RandomWalkConfig {
        budget: 20_000,
        patience: Some(5000),
        ..Default::default()
    };
    check(
        "rw rosenbrock",
        run(walks(cfg, &bounds(2.048), 4, 2), rosenbrock),
        1.0,
        80_000,
    );
}

/// The walk is a local method and Rastrigin has a local minimum at every
/// integer point, so this checks the many-chain spread: 32 chains with wide
/// steps get within 10 of the optimum (a random point costs ~130).
#[test]
fn random_walk_reaches_rastrigin_optimum() {
    let cfg = RandomWalkConfig {
        budget: 2500,
        step_scale: 0.3,
        patience: Some(2000),
        ..Default::default()
    };
    check(
        "rw rastrigin",
        run(walks(cfg, &bounds(5.12), 32, 1), rastrigin),
        10.0,
        80_000,
    );
}

#[test]
fn ga_reaches_sphere_optimum() {
    let cfg = GaConfig {
        population_size: 50,
        generations: 100,
        budget: 5000,
        ..Default::default()
    };
    check(
        "ga sphere",
        run(gas(cfg, &bounds(5.0), 1, 1), sphere),
        1e-2,
        5000,
    );
}

#[test]
fn ga_reaches_rosenbrock_optimum() {
    let cfg = GaConfig {
        population_size: 100,
        generations: 400,
        budget: 40_000,
        ..Default::default()
    };
    check(
        "ga rosenbrock",
        run(gas(cfg, &bounds(2.048), 1, 2), rosenbrock),
        10.0,
        40_000,
    );
}

#[test]
fn ga_reaches_rastrigin_optimum() {
    let cfg = GaConfig {
        population_size: 100,
        generations: 200,
        budget: 20_000,
        ..Default::default()
    };
    check(
        "ga rastrigin",
        run(gas(cfg, &bounds(5.12), 1, 3), rastrigin),
        5.0,
        20_000,
    );
}

//! One optimiser step, excluding the simulation: ask + tell for one
//! candidate, for the random walk (one proposal per step) and the GA
//! (per-candidate cost of whole generations: breeding, ask, tell, selection).
//! Plain std::time; run with `cargo bench -p twintune-optim --bench ask_tell`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use twintune_optim::*;

fn cost(p: &[f64]) -> f64 {
    p.iter().map(|x| x * x).sum()
}

fn bounds() -> Bounds {
    Bounds::new(vec![-5.0; 8], vec![5.0; 8], &[]).unwrap()
}

/// Nanoseconds per evaluated candidate over `evals` candidates, best of
/// `repeats` runs (best-of damps noise from other load on the machine).
fn measure(name: &str, repeats: usize, mut run: impl FnMut() -> u64) {
    let mut best = Duration::MAX;
    let mut per = 0.0;
    for _ in 0..repeats {
        let t = Instant::now();
        let n = run();
        let d = t.elapsed();
        if d < best {
            best = d;
            per = d.as_nanos() as f64 / n as f64;
        }
    }
    println!("{name:<40} {per:>9.0} ns per candidate (ask + tell)");
}

fn drive(o: &mut Optimizer) -> u64 {
    let mut evals = Vec::new();
    while !o.is_done() {
        let cands = o.ask();
        evals.clear();
        evals.extend(cands.iter().map(|c| Evaluation {
            id: c.id,
            cost: cost(&c.params),
        }));
        black_box(o.tell(&evals));
    }
    o.evaluations()
}

fn main() {
    let rw_cfg = |k| RandomWalkConfig {
        budget: 200_000,
        patience: None,
        proposals_per_step: k,
        ..Default::default()
    };
    for k in [1, 8] {
        measure(&format!("random walk, 8 params, k = {k}"), 5, || {
            let mut o: Optimizer = RandomWalk::new(rw_cfg(k), bounds(), None, 1, 0)
                .unwrap()
                .into();
            drive(&mut o)
        });
    }
    for pop in [100u32, 1000] {
        let cfg = GaConfig {
            population_size: pop,
            generations: u64::MAX,
            budget: 200_000,
            ..Default::default()
        };
        measure(&format!("ga, 8 params, population {pop}"), 5, || {
            let mut o: Optimizer = Ga::new(cfg.clone(), bounds(), None, 1, 0).unwrap().into();
            drive(&mut o)
        });
    }
    // Persisting a state (what the coordinator does per step, outside the
    // optimiser's hot path).
    let mut o: Optimizer = RandomWalk::new(rw_cfg(1), bounds(), None, 1, 0)
        .unwrap()
        .into();
    for _ in 0..100 {
        let c = o.ask();
        o.tell(&[Evaluation {
            id: c[0].id,
            cost: cost(&c[0].params),
        }]);
    }
    let json = o.to_json();
    let t = Instant::now();
    let n = 20_000;
    for _ in 0..n {
        black_box(Optimizer::from_json(black_box(&o.to_json())).unwrap());
    }
    println!(
        "random walk state json round trip         {:>9.0} ns ({} bytes)",
        t.elapsed().as_nanos() as f64 / n as f64,
        json.len()
    );
}

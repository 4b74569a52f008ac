//! One optimiser step, excluding the simulation: ask + tell for one
//! candidate, for the random walk (one and eight proposals per step) and
//! the GA (per-candidate cost of whole generations: breeding, ask, tell,
//! selection), and the state JSON round trip the coordinator does per step.
//! Criterion reports the time per candidate (throughput in candidates).
//!
//! `cargo bench -p twintune-optim --bench ask_tell`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use twintune_optim::*;

/// Candidates per measured run: small enough for many samples, large enough
/// that the GA runs several generations.
const EVALS: u64 = 20_000;

fn cost(p: &[f64]) -> f64 {
    p.iter().map(|x| x * x).sum()
}

fn bounds() -> Bounds {
    Bounds::new(vec![-5.0; 8], vec![5.0; 8], &[]).unwrap()
}

fn drive(o: &mut Optimizer) -> u64 {
    let mut evals = Vec::new();
    while !o.is_done() {
        let cands = o.ask();
        evals.clear();
        evals.extend(cands.iter().map(|c| Evaluation::new(c.id, cost(&c.params))));
        black_box(o.tell(&evals));
    }
    o.evaluations()
}

fn random_walk(k: u32) -> Optimizer {
    let cfg = RandomWalkConfig {
        budget: EVALS,
        patience: None,
        proposals_per_step: k,
        ..Default::default()
    };
    RandomWalk::new(cfg, bounds(), None, 1, 0).unwrap().into()
}

fn ask_tell(c: &mut Criterion) {
    let mut g = c.benchmark_group("ask_tell, 8 params");
    g.throughput(Throughput::Elements(EVALS));
    for k in [1u32, 8] {
        g.bench_with_input(BenchmarkId::new("random walk, k", k), &k, |b, &k| {
            b.iter_batched(
                || random_walk(k),
                |mut o| drive(&mut o),
                criterion::BatchSize::LargeInput,
            )
        });
    }
    for pop in [100u32, 1000] {
        let cfg = GaConfig {
            population_size: pop,
            generations: u64::MAX,
            budget: EVALS,
            ..Default::default()
        };
        g.bench_with_input(BenchmarkId::new("ga, population", pop), &cfg, |b, cfg| {
            b.iter_batched(
                || Optimizer::from(Ga::new(cfg.clone(), bounds(), None, 1, 0).unwrap()),
                |mut o| drive(&mut o),
                criterion::BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

/// Persisting a state: what the coordinator does per step, outside the
/// optimiser's hot path.
fn state_json(c: &mut Criterion) {
    let mut o = random_walk(1);
    for _ in 0..100 {
        let cand = o.ask();
        o.tell(&[Evaluation::new(cand[0].id, cost(&cand[0].params))]);
    }
    let bytes = o.to_json().len();
    c.bench_function(
        &format!("random walk state json round trip ({bytes} bytes)"),
        |b| b.iter(|| Optimizer::from_json(black_box(&o.to_json())).unwrap()),
    );
}

criterion_group!(benches, ask_tell, state_json);
criterion_main!(benches);

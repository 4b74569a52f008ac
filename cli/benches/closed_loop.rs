//! Closed-loop evaluations per second (1000 iterations each, the paper's pulse
//! train) on the simulated crystal at several batch sizes, one thread.
//! Criterion reports the time of one batch and evaluations per second.
//!
//! `cargo bench -p twintune --bench closed_loop`

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use twintune_control::{ControllerParams, LoopConfig, Reference, ReferenceSpec, run_closed_loop};
use twintune_crystal::{CrystalBatch, CrystalParams};

fn closed_loop(c: &mut Criterion) {
    let params = CrystalParams::default_crystal();
    let reference = Reference::build(&ReferenceSpec::paper(), 1000).expect("paper reference");
    let cfg = LoopConfig::default();
    let mut g = c.benchmark_group("closed loop, crystal, 1000 iterations");
    g.sample_size(10);
    for batch in [1usize, 64, 256] {
        // Spread the candidates a little so lanes do different work.
        let cands: Vec<ControllerParams> = (0..batch)
            .map(|i| {
                let p = ControllerParams::paper_simulated();
                let kp = p.get("kp_c").expect("a parameter of the paper's law");
                p.with("kp_c", kp * (1.0 + 0.001 * i as f64))
                    .expect("a positive gain")
            })
            .collect();
        g.throughput(Throughput::Elements(batch as u64));
        let mut seed = 0u64;
        g.bench_with_input(BenchmarkId::new("batch", batch), &cands, |b, cands| {
            b.iter_batched(
                || {
                    seed += 1;
                    CrystalBatch::new(&params, seed, cands.len())
                },
                |mut plant| {
                    let m =
                        run_closed_loop(&mut plant, cands, &reference, &cfg).expect("closed loop");
                    black_box(m[0].cost)
                },
                criterion::BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, closed_loop);
criterion_main!(benches);

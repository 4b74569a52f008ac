//! Surrogate throughput and training time.
//!
//! `cargo bench -p twintune-surrogate` prints: closed-loop evaluations/s (1000
//! iterations, P controller with set-and-forget dead band) at batch 1, 64,
//! 256, 1024 for both presets, FLOPs per evaluation, achieved GFLOP/s, this
//! machine's dense f32 matmul GFLOP/s (burn flex, and the `gemm` crate as the
//! BLAS-class reference the batch-256 rate is given against), and training time on 13,000
//! toy-actuator samples. Env: `BENCH_PAPER_EPOCHS` (default 1),
//! `BENCH_COMPACT_EPOCHS` (default 150), `BENCH_PRESETS` (default `compact,paper`), `BENCH_PAPER_ITERS` (default 20:
//! the paper preset is timed over fewer iterations and scaled to 1000),
//! `BENCH_PAPER_TRAIN_SAMPLES` (default 13000: the paper preset may train on a
//! prefix of the set; its time per epoch is then also scaled to 13,000).

use std::time::Instant;

use burn::tensor::{Device, Tensor};
use twintune_control::BatchPlant;
use twintune_surrogate::{Preset, SurrogatePlant, TrainConfig, evaluate, toy, train};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Runs `iters` closed-loop iterations of a P controller on `batch` candidates
/// tracking a 40/100 um pulse train; returns seconds and the fraction of
/// candidate-iterations that fired (only those run the network).
fn closed_loop(plant: &mut SurrogatePlant, iters: usize) -> (f64, f64) {
    let mut fired = 0usize;
    let b = plant.batch_size();
    let mut y = vec![0.0; b];
    let mut v = vec![None; b];
    plant.measure(&mut y).unwrap();
    let start = Instant::now();
    for n in 0..iters {
        let r = if (n / 50) % 2 == 0 { 40.0 } else { 100.0 };
        for (i, (vi, yi)) in v.iter_mut().zip(&y).enumerate() {
            let e = r - yi;
            let kp = 8.0 + i as f64 * 0.01;
            *vi = if e.abs() < 0.5 {
                None
            } else {
                Some((kp * e).clamp(-400.0, 400.0))
            };
        }
        fired += v.iter().filter(|v| v.is_some()).count();
        plant.step(&v, &mut y).unwrap();
    }
    (
        start.elapsed().as_secs_f64(),
        fired as f64 / (iters * b) as f64,
    )
}

fn matmul_gflops() -> f64 {
    let device = Device::flex();
    let n: usize = 1024;
    let a = Tensor::<2>::ones([n, n], &device);
    let b = Tensor::<2>::ones([n, n], &device);
    let _ = a.clone().matmul(b.clone()).into_data();
    let reps = 5;
    let start = Instant::now();
    for _ in 0..reps {
        let _ = a.clone().matmul(b.clone()).into_data();
    }
    2.0 * (n * n * n * reps) as f64 / start.elapsed().as_secs_f64() / 1e9
}

/// The BLAS-class reference: the `gemm` crate's f32 product at 1024^3 on all
/// of rayon's threads (as fast as OpenBLAS on this machine, BENCHMARKS.md),
/// the best of `reps` runs.
fn gemm_gflops(threads: usize) -> f64 {
    let n: usize = 1024;
    let (a, b) = (vec![1.0f32; n * n], vec![0.5f32; n * n]);
    let mut c = vec![0.0f32; n * n];
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let mut best = 0.0f64;
    for _ in 0..6 {
        let start = Instant::now();
        // SAFETY: a, b and c are n x n row-major buffers that outlive the
        // call, and c aliases neither input.
        unsafe {
            gemm::gemm(
                n,
                n,
                n,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                n as isize,
                b.as_ptr(),
                1,
                n as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                par,
            );
        }
        best = best.max(2.0 * (n * n * n) as f64 / start.elapsed().as_secs_f64() / 1e9);
    }
    assert_eq!(c[0], 512.0, "the reference product is wrong");
    best
}

fn main() {
    println!(
        "dense f32 matmul 1024^3 (burn flex): {:.1} GFLOP/s",
        matmul_gflops()
    );
    let threads = rayon::current_num_threads();
    let blas_one = gemm_gflops(1);
    let blas = gemm_gflops(threads);
    println!(
        "dense f32 matmul 1024^3 (gemm crate, best of 6): {blas_one:.1} GFLOP/s on 1 thread, \
         {blas:.1} GFLOP/s on {threads}"
    );
    let data = toy::dataset(13_000, 11);
    let fresh = toy::dataset(13_000, 12);
    let presets = std::env::var("BENCH_PRESETS").unwrap_or_else(|_| "compact,paper".into());
    for preset in presets
        .split(',')
        .map(|p| p.parse::<Preset>().expect("BENCH_PRESETS"))
    {
        let epochs = match preset {
            Preset::Compact => env("BENCH_COMPACT_EPOCHS", 150),
            Preset::Paper => env("BENCH_PAPER_EPOCHS", 1),
        };
        let cfg = TrainConfig {
            preset,
            epochs,
            ..TrainConfig::default()
        };
        let samples = match preset {
            Preset::Compact => data.len(),
            Preset::Paper => env("BENCH_PAPER_TRAIN_SAMPLES", data.len()).clamp(200, data.len()),
        };
        let subset = twintune_control::Dataset {
            samples: data.samples[..samples].to_vec(),
        };
        let start = Instant::now();
        let mut per_epoch = Vec::new();
        let mut last = Instant::now();
        let model = train(&subset, &cfg, |r| {
            per_epoch.push(last.elapsed().as_secs_f64());
            last = Instant::now();
            if r.epoch % 10 == 0 || r.epoch == 1 {
                eprintln!("  {preset} epoch {} valid mae {:.4}", r.epoch, r.valid_mae);
            }
        })
        .unwrap();
        let secs = start.elapsed().as_secs_f64();
        let m = model.metrics();
        let per = per_epoch.iter().sum::<f64>() / per_epoch.len().max(1) as f64;
        println!(
            "{preset}: trained {} epochs (best {}) on {samples} samples in {secs:.1} s, {per:.2} s/epoch \
             ({:.1} s/epoch scaled to 13000 samples)",
            m.epochs_run,
            m.best_epoch,
            per * 13_000.0 / samples as f64
        );
        let r = evaluate(&model, &fresh).unwrap();
        println!(
            "{preset}: fresh 13000-sample toy set: teacher forced {:.2} %, free run {:.2} %",
            r.teacher_forced_error_pct, r.free_run_error_pct
        );
        let iters = match preset {
            Preset::Compact => 1000,
            Preset::Paper => env("BENCH_PAPER_ITERS", 20),
        };
        let flops_per_eval = 2.0 * model.shape().macs_per_step() as f64 * 1000.0;
        for batch in [1, 64, 256, 1024] {
            let mut plant = SurrogatePlant::new(&model, batch).unwrap();
            let (secs, fired) = closed_loop(&mut plant, iters);
            let evals = batch as f64 / (secs * 1000.0 / iters as f64);
            println!(
                "{preset} batch {batch:>4}: {evals:>10.1} evaluations/s (1000 iterations), \
                 {:.3e} FLOP/evaluation at {:.0} % fired, {:.2} GFLOP/s",
                flops_per_eval * fired,
                fired * 100.0,
                evals * flops_per_eval * fired / 1e9
            );
            if batch == 256 {
                // Issue 16's measure: the closed loop against the BLAS-class
                // rate of the same run. A compact plant runs on one thread,
                // so against one thread's GEMM here, and below all threads,
                // one batch each, against the GEMM on all of them.
                println!(
                    "{preset} batch  256: {:.0} % of the gemm crate's 1-thread 1024^3 rate",
                    100.0 * evals * flops_per_eval * fired / 1e9 / blas_one
                );
            }
        }
        if preset == Preset::Compact {
            // What a worker with `threads` threads (or tune's workers) does:
            // that many batches of 256 at once, one per thread.
            let start = Instant::now();
            let fired: f64 = std::thread::scope(|s| {
                let runs: Vec<_> = (0..threads)
                    .map(|_| {
                        s.spawn(|| {
                            let mut plant = SurrogatePlant::new(&model, 256).unwrap();
                            closed_loop(&mut plant, iters).1
                        })
                    })
                    .collect();
                runs.into_iter().map(|r| r.join().unwrap()).sum::<f64>() / threads as f64
            });
            let secs = start.elapsed().as_secs_f64();
            let evals = (256 * threads) as f64 / (secs * 1000.0 / iters as f64);
            let gflops = evals * flops_per_eval * fired / 1e9;
            println!(
                "{preset} {threads} batches of 256 at once: {evals:.1} evaluations/s, {gflops:.2} GFLOP/s, \
                 {:.0} % of the gemm crate's {threads}-thread 1024^3 rate",
                100.0 * gflops / blas
            );
        }
    }
}

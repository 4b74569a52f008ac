//! Table 1 on the simulated crystal: collect 13,000 samples (random pulse in
//! (-400, 400) V, wait 3000 ms, measure), train, and evaluate on a fresh
//! 13,000-sample set from the same crystal file with another seed.
//!
//! `cargo run --release -p twintune-surrogate --example crystal_accuracy --
//!  [crystal.toml] [preset] [epochs] [out_dir]`

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use twintune_control::{Dataset, Sample};
use twintune_crystal::{Crystal, CrystalParams};
use twintune_surrogate::{TrainConfig, evaluate, plot_validation, train};

fn collect(params: &CrystalParams, seed: u64, n: usize) -> Dataset {
    let mut c = Crystal::new(params, seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xda7a);
    let mut t = 0;
    let samples = (0..n)
        .map(|_| {
            let v = rng.random_range(-399.0..399.0);
            c.fire(v).expect("pulse within the crystal's limits");
            c.wait_ms(3000);
            t += 3000;
            Sample {
                voltage_v: v,
                position_um: c.measure(),
                t_ms: t,
            }
        })
        .collect();
    Dataset { samples }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let params = match args.get(1).filter(|a| a.as_str() != "default") {
        Some(p) => CrystalParams::load(Path::new(p)).expect("crystal file"),
        None => CrystalParams::default_crystal(),
    };
    let preset = args
        .get(2)
        .map(|p| p.parse().expect("preset"))
        .unwrap_or(twintune_surrogate::Preset::Compact);
    let epochs = args
        .get(3)
        .map(|e| e.parse().expect("epochs"))
        .unwrap_or(150);
    let out = PathBuf::from(args.get(4).cloned().unwrap_or_else(|| "/tmp".into()));
    let train_data = collect(&params, 1, 13_000);
    let fresh = collect(&params, 2, 13_000);
    let cfg = TrainConfig {
        preset,
        epochs,
        ..TrainConfig::default()
    };
    let start = Instant::now();
    let model = train(&train_data, &cfg, |r| {
        if r.epoch % 10 == 0 || r.epoch == 1 {
            eprintln!(
                "epoch {} train mae {:.4} valid mae {:.4}",
                r.epoch, r.train_mae, r.valid_mae
            );
        }
    })
    .expect("training");
    println!(
        "trained {preset} in {:.1} s: {:?}",
        start.elapsed().as_secs_f64(),
        model.metrics()
    );
    let r = evaluate(&model, &fresh).expect("evaluation");
    println!(
        "fresh crystal set: teacher forced {:.2} %, free run {:.2} % ({} samples)",
        r.teacher_forced_error_pct, r.free_run_error_pct, r.samples
    );
    model
        .save(&out.join("crystal_surrogate.twsm"))
        .expect("save");
    plot_validation(&r, &out.join("crystal_fig6.svg"), 500).expect("plot");
}

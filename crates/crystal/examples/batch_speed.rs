//! Times the closed-loop benchmark's plant side: 1000 iterations x batch 256
//! on the default crystal, with a pulse on most steps (the worst case).
//! `cargo run -p twintune-crystal --example batch_speed --release`

use std::time::Instant;

use twintune_control::BatchPlant;
use twintune_crystal::{CrystalBatch, CrystalParams};

fn main() {
    let batch = 256;
    let iterations = 1000;
    let mut plant = CrystalBatch::new(&CrystalParams::default_crystal(), 1, batch);
    let mut ys = vec![0.0; batch];
    let mut volts = vec![None; batch];
    plant.measure(&mut ys).expect("measure");
    let t0 = Instant::now();
    for k in 0..iterations {
        for (b, v) in volts.iter_mut().enumerate() {
            // a crude proportional push toward a 40/100 um square wave
            let r = if (k / 100) % 2 == 0 { 40.0 } else { 100.0 };
            let e = r - ys[b];
            *v = if e.abs() < 0.5 {
                None
            } else {
                Some((e * 4.0 + e.signum() * 150.0).clamp(-400.0, 400.0))
            };
        }
        plant.step(&volts, &mut ys).expect("step");
    }
    let dt = t0.elapsed();
    let fired: u64 = plant.crystals().iter().map(|c| c.pulses_fired()).sum();
    println!(
        "{iterations} iterations x batch {batch}: {:.1} ms, {:.0} ns per crystal step, {fired} pulses fired",
        dt.as_secs_f64() * 1e3,
        dt.as_secs_f64() * 1e9 / (iterations * batch) as f64
    );
}

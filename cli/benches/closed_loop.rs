//! Closed-loop evaluations per second (1000 iterations each, the paper's pulse
//! train) on the simulated crystal at several batch sizes, one thread.
//!
//! `cargo bench -p twintune --bench closed_loop`

use std::time::Instant;

use twintune_control::{ControllerParams, LoopConfig, Reference, ReferenceSpec, run_closed_loop};
use twintune_crystal::{CrystalBatch, CrystalParams};

fn main() {
    let params = CrystalParams::default_crystal();
    let reference = Reference::build(&ReferenceSpec::paper(), 1000).expect("paper reference");
    let cfg = LoopConfig::default();
    println!("closed loop on the simulated crystal, 1000 iterations per evaluation, 1 thread");
    println!(
        "{:>6} {:>12} {:>14} {:>12}",
        "batch", "evals", "seconds", "evals/s"
    );
    for &batch in &[1usize, 64, 256] {
        // Spread the candidates a little so lanes do different work.
        let cands: Vec<ControllerParams> = (0..batch)
            .map(|i| {
                let mut p = ControllerParams::PAPER_SIMULATED;
                p.kp_c *= 1.0 + 0.001 * i as f64;
                p
            })
            .collect();
        let rounds = (512 / batch).max(2);
        let mut plant = CrystalBatch::new(&params, 0, batch);
        run_closed_loop(&mut plant, &cands, &reference, &cfg).expect("warm-up");
        let t = Instant::now();
        let mut sink = 0.0;
        for r in 0..rounds {
            let mut plant = CrystalBatch::new(&params, r as u64, batch);
            let m = run_closed_loop(&mut plant, &cands, &reference, &cfg).expect("closed loop");
            sink += m[0].cost;
        }
        let secs = t.elapsed().as_secs_f64();
        let evals = rounds * batch;
        println!(
            "{:>6} {:>12} {:>14.3} {:>12.0}",
            batch,
            evals,
            secs,
            evals as f64 / secs
        );
        std::hint::black_box(sink);
    }
}

//! Which law ends plateaus in the band with the fewest events? The four laws
//! this project has had, measured on the simulated crystal itself (no
//! surrogate, no rig), so the answer is about the control law alone:
//! `Clear/Zero/None` (the integral cleared in the deadband and restarted at
//! zero on a reversal), `Freeze/Zero/None` (frozen in the deadband),
//! `Freeze/Bisect/None` (also resumed at half the new direction's memory on
//! a reversal and restarted on a reference step, the default) and
//! `Freeze/Bisect/Half` (also acting until inside half the deadband, an
//! option).
//!
//! For each crystal file, each law and each of three optimiser seeds: a BLX-alpha GA (60 x 40) and a random walk (600) tune the
//! eight parameters on the crystal with the paper's J, Lambda and reference;
//! the tuned controller then runs on 12 noise seeds it was not tuned on.
//! Printed per run: how many of the 12 runs end every plateau within 0.5 um
//! with at most 25 % of iterations firing, and the median plateau-end error
//! and events.
//!
//! `cargo run --release -p twintune-crystal --example control_law -- examples/crystal.toml examples/crystal-b.toml`

use rayon::prelude::*;
use twintune_control::{
    ControlLaw, ControllerParams, DeadbandIntegral, IntegralRestart, LoopConfig, Overshoot,
    Reference, ReferenceSpec, Rerun, RunMetrics, SettleBand, run_closed_loop,
};
use twintune_crystal::{CrystalBatch, CrystalParams};
use twintune_optim::{Evaluation, Optimizer};

mod support;

const FRESH_SEEDS: std::ops::Range<u64> = 1000..1012;

fn run(
    cp: &CrystalParams,
    seed: u64,
    params: &[ControllerParams],
    r: &Reference,
    cfg: &LoopConfig,
) -> Vec<RunMetrics> {
    let mut plant = CrystalBatch::new(cp, seed, params.len());
    run_closed_loop(&mut plant, params, r, cfg).expect("the crystal accepts every clamped pulse")
}

/// Drives one optimiser to its end; every candidate runs on noise seed `seed`.
fn drive(opt: &mut Optimizer, cp: &CrystalParams, seed: u64, r: &Reference, cfg: &LoopConfig) {
    while !opt.is_done() {
        let cands = opt.ask();
        let params: Vec<ControllerParams> = cands
            .iter()
            .map(|c| ControllerParams::new(cfg.law.kind, c.params.clone()).expect("inside Lambda"))
            .collect();
        let metrics: Vec<RunMetrics> = params
            .par_chunks(16)
            .flat_map_iter(|c| run(cp, seed, c, r, cfg))
            .collect();
        let evals: Vec<Evaluation> = cands
            .iter()
            .zip(&metrics)
            .map(|(c, m)| Evaluation::new(c.id, m.cost))
            .collect();
        opt.tell(&evals);
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let files: Vec<String> = std::env::args().skip(1).collect();
    if files.is_empty() {
        eprintln!("usage: control_law CRYSTAL.toml [CRYSTAL.toml ...]");
        std::process::exit(2);
    }
    let r = Reference::build(&ReferenceSpec::paper(), 1000).expect("the paper's reference");
    println!(
        "crystal | law | seed | J (tuning seed) | pass of 12 | median plateau-end um | median events | median mean abs error um | median J"
    );
    for file in &files {
        let cp = match CrystalParams::load(std::path::Path::new(file)) {
            Ok(cp) => cp,
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(2);
            }
        };
        let laws = [
            (
                DeadbandIntegral::Clear,
                IntegralRestart::Zero,
                SettleBand::None,
            ),
            (
                DeadbandIntegral::Freeze,
                IntegralRestart::Zero,
                SettleBand::None,
            ),
            (
                DeadbandIntegral::Freeze,
                IntegralRestart::Bisect,
                SettleBand::None,
            ),
            (
                DeadbandIntegral::Freeze,
                IntegralRestart::Bisect,
                SettleBand::Half,
            ),
        ];
        for (deadband, restart, settle) in laws {
            let mode = format!("{deadband:?}/{restart:?}/{settle:?}");
            let cfg = LoopConfig {
                law: ControlLaw {
                    deadband_integral: deadband,
                    integral_restart: restart,
                    settle_band: settle,
                    // the four laws as RESULTS.md measured them, before the
                    // overshoot bracket (robust_ceiling measures that)
                    overshoot: Overshoot::None,
                    ..ControlLaw::default()
                },
                ..LoopConfig::default()
            };
            for seed in 1..=3u64 {
                let (p, cost) = support::ga_then_walk(cfg.law.kind, seed, |opt| {
                    drive(opt, &cp, seed, &r, &cfg)
                });
                let fresh: Vec<RunMetrics> = FRESH_SEEDS
                    .into_par_iter()
                    .map(|s| run(&cp, s, std::slice::from_ref(&p), &r, &cfg)[0])
                    .collect();
                let pass = fresh
                    .iter()
                    .filter(|m| Rerun::from(*m).passes(0.5, 0.25))
                    .count();
                println!(
                    "{file} | {mode} | {seed} | {cost:.0} | {pass} | {:.2} | {:.0} | {:.2} | {:.0}",
                    median(fresh.iter().map(|m| m.plateau_end_error_um).collect()),
                    median(fresh.iter().map(|m| m.events as f64).collect()),
                    median(fresh.iter().map(|m| m.mean_abs_error_um).collect()),
                    median(fresh.iter().map(|m| m.cost).collect()),
                );
            }
        }
    }
}

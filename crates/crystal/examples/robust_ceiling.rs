//! How far can the control law go on random plateaus when the model is
//! perfect? The simulated phase of `twintune tune` (S scenarios, the
//! default constraints, feasibility first) run on the crystal itself instead
//! of a surrogate, then the tuned controller re-run on unseen random-plateau
//! references (the check trial's generator, seeds no scenario uses) and on
//! the paper's pulse train, from a fresh crystal, several noise seeds each.
//!
//! It separates the law's limit from the model's: if controllers tuned on
//! the true crystal fail the check trial's target (every plateau within
//! 0.5 um, at most 15 % of iterations firing), no better surrogate makes
//! them pass.
//!
//! `--drift DECAY,UM_PER_V2` hands the thermal law a measured drift (a
//! model's fit, the `drift` that `twintune model train` prints) instead of
//! learning it.
//!
//! `cargo run --release -p twintune-crystal --example robust_ceiling -- [--no-overshoot-bracket] [--law paper|threshold|thermal] [--drift DECAY,UM_PER_V2] [--still-um U] [--settle-half] [--scenarios S] [--max-event-ratio R] [--seed N] CRYSTAL.toml ...`

use rayon::prelude::*;
use twintune_control::robust::{check_seed, random_reference};
use twintune_control::{
    Constraints, ControllerParams, LawKind, LoopConfig, Overshoot, Reference, ReferenceSpec, Rerun,
    RobustConfig, RunMetrics, Scenario, run_closed_loop, run_scenarios, scenarios,
};
use twintune_crystal::{CrystalBatch, CrystalParams};
use twintune_optim::{Evaluation, Optimizer};

mod support;

const NOISE_SEEDS: std::ops::Range<u64> = 500..504;
const CHECK_REFERENCES: u64 = 3;

struct Setup<'a> {
    cp: &'a CrystalParams,
    scenarios: Vec<Scenario>,
    robust: RobustConfig,
    constraints: Constraints,
    cfg: LoopConfig,
}

impl Setup<'_> {
    fn score(&self, params: &[ControllerParams]) -> Vec<RunMetrics> {
        let mut plant = |seed: u64, b: usize| -> Result<Box<dyn twintune_control::BatchPlant>, _> {
            Ok(Box::new(CrystalBatch::new(self.cp, seed, b)))
        };
        run_scenarios(&mut plant, params, &self.scenarios, &self.robust, &self.cfg)
            .expect("the crystal accepts every clamped pulse")
    }

    fn drive(&self, opt: &mut Optimizer) {
        while !opt.is_done() {
            let cands = opt.ask();
            let params: Vec<ControllerParams> = cands
                .iter()
                .map(|c| {
                    ControllerParams::new(self.cfg.law.kind, c.params.clone())
                        .expect("inside Lambda")
                })
                .collect();
            let metrics: Vec<RunMetrics> = params
                .par_chunks(8)
                .flat_map_iter(|c| self.score(c))
                .collect();
            let evals: Vec<Evaluation> = cands
                .iter()
                .zip(&metrics)
                .map(|(c, m)| {
                    let v = self.constraints.violation(m, self.cfg.law.e_min_um);
                    Evaluation::constrained(c.id, m.cost, v)
                })
                .collect();
            opt.tell(&evals);
        }
    }
}

fn fresh(
    cp: &CrystalParams,
    p: &ControllerParams,
    r: &Reference,
    cfg: &LoopConfig,
) -> Vec<RunMetrics> {
    NOISE_SEEDS
        .into_par_iter()
        .map(|s| {
            let mut plant = CrystalBatch::new(cp, s, 1);
            run_closed_loop(&mut plant, std::slice::from_ref(p), r, cfg).expect("clamped pulses")[0]
        })
        .collect()
}

fn summary(runs: &[RunMetrics]) -> String {
    let n = runs.len() as f64;
    let j = runs.iter().map(|m| m.cost).sum::<f64>() / n;
    let ev = runs
        .iter()
        .map(|m| m.events as f64 / m.iterations as f64)
        .sum::<f64>()
        / n;
    let end = runs
        .iter()
        .map(|m| m.plateau_end_error_um)
        .fold(0.0, f64::max);
    let pass = runs
        .iter()
        .filter(|m| Rerun::from(*m).passes(0.5, 0.15))
        .count();
    format!("{j:.0}, {ev:.3}, {end:.2}, {pass}/{}", runs.len())
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut robust = RobustConfig::default();
    let mut constraints = Constraints::default();
    let mut cfg = LoopConfig::default();
    let mut seed = 1u64;
    while args.first().is_some_and(|a| a.starts_with("--")) {
        let flag = args.remove(0);
        if flag == "--no-overshoot-bracket" {
            cfg.law.overshoot = Overshoot::None;
            continue;
        }
        if flag == "--settle-half" {
            cfg.law.settle_band = twintune_control::SettleBand::Half;
            continue;
        }
        if flag == "--drift" {
            let pair: Option<Vec<f64>> = args
                .first()
                .and_then(|v| v.split(',').map(|x| x.trim().parse().ok()).collect());
            let Some([decay, um_per_v2]) =
                pair.as_deref().and_then(|p| <[f64; 2]>::try_from(p).ok())
            else {
                eprintln!("error: --drift needs DECAY,UM_PER_V2");
                std::process::exit(2)
            };
            args.remove(0);
            cfg.law.drift = Some(twintune_control::ThermalDrift { decay, um_per_v2 });
            continue;
        }
        if flag == "--law" {
            let name = if args.is_empty() {
                String::new()
            } else {
                args.remove(0)
            };
            cfg.law.kind = name.parse().unwrap_or_else(|e| {
                eprintln!("error: --law: {e}");
                std::process::exit(2)
            });
            continue;
        }
        let value: f64 = args
            .first()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| {
                eprintln!("error: {flag} needs a number");
                std::process::exit(2)
            });
        args.remove(0);
        match flag.as_str() {
            "--scenarios" => robust.scenarios = value as u32,
            "--max-event-ratio" => constraints.max_event_ratio = value,
            "--seed" => seed = value as u64,
            "--still-um" => cfg.law.still_um = value,
            _ => {
                eprintln!("error: unknown flag {flag}");
                std::process::exit(2)
            }
        }
    }
    if args.is_empty() {
        eprintln!(
            "usage: robust_ceiling [--no-overshoot-bracket] [--law paper|threshold|thermal] [--drift DECAY,UM_PER_V2] [--still-um U] [--settle-half] [--scenarios S] [--max-event-ratio R] [--seed N] CRYSTAL.toml ..."
        );
        std::process::exit(2);
    }
    let paper = Reference::build(&ReferenceSpec::paper(), 1000).expect("the paper's reference");
    println!(
        "law = {}, drift = {:?}, overshoot = {:?}, S = {}, max_event_ratio = {}; per reference: mean J, mean event ratio, worst plateau end um, passing",
        cfg.law.kind,
        cfg.law.drift,
        cfg.law.overshoot,
        robust.scenarios,
        constraints.max_event_ratio
    );
    println!("crystal | tuned J (viol) | pulse train | random A | random B | random C");
    for file in &args {
        let cp = CrystalParams::load(std::path::Path::new(file)).unwrap_or_else(|e| {
            eprintln!("error: {e}");
            std::process::exit(2)
        });
        let setup = Setup {
            cp: &cp,
            scenarios: scenarios(&paper, seed, &robust, cfg.law.vmax_volts),
            robust,
            constraints,
            cfg,
        };
        let (p, cost) = support::ga_then_walk(setup.cfg.law.kind, seed, |opt| setup.drive(opt));
        let m = setup.score(std::slice::from_ref(&p))[0];
        let viol = constraints.violation(&m, cfg.law.e_min_um);
        // the check references: the check trial's generator, seeds no
        // scenario uses
        let checks: Vec<Reference> = (0..CHECK_REFERENCES)
            .map(|k| {
                let spec = random_reference(&paper, check_seed(seed + 100 + k));
                Reference::build(&spec, 1000).expect("valid random reference")
            })
            .collect();
        let cells = |cfg: &LoopConfig| -> String {
            std::iter::once(&paper)
                .chain(&checks)
                .map(|r| summary(&fresh(&cp, &p, r, cfg)))
                .collect::<Vec<_>>()
                .join(" | ")
        };
        println!("{file} | {cost:.0} ({viol:.2}) | {}", cells(&cfg));
        // the same controller under the other law (the other overshoot
        // rule under the paper's law), untuned for it
        let mut other = cfg;
        match cfg.law.kind {
            LawKind::Paper => {
                other.law.overshoot = match cfg.law.overshoot {
                    Overshoot::None => Overshoot::Bisect,
                    Overshoot::Bisect => Overshoot::None,
                }
            }
            LawKind::Threshold => other.law.kind = LawKind::Paper,
            // with a measured drift: the same law learning it
            LawKind::Thermal if cfg.law.drift.is_some() => other.law.drift = None,
            LawKind::Thermal => other.law.kind = LawKind::Threshold,
        }
        println!(
            "  same params, law = {}, drift = {:?}, overshoot = {:?} | | {}",
            other.law.kind,
            other.law.drift,
            other.law.overshoot,
            cells(&other)
        );
        println!("  params {:?}", p.values());
    }
}

//! A fully populated, made-up campaign, shaped like the paper's: for the
//! tests and for `cargo run -p twintune-report --example synthetic`, which
//! includes this file (hence `crate::` paths that the example re-exports).

use crate::{
    ClosedLoop, ClosedLoopRun, Comparison, ModelValidation, OptimizerHistory, ReportData, Run,
    Series, TradeoffPoint,
};

/// A tiny deterministic generator: the report crate needs no `rand`.
struct Lcg(u64);

impl Lcg {
    /// Uniform in [0, 1).
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [-1, 1).
    fn signed(&mut self) -> f64 {
        2.0 * self.next() - 1.0
    }
}

/// The paper's pulse train, 40 to 100 µm, or random plateaus.
fn reference(iterations: usize, random: bool, rng: &mut Lcg) -> Vec<f64> {
    let mut level = 40.0;
    (0..iterations)
        .map(|k| {
            if k % 100 == 0 {
                level = if random {
                    30.0 + 80.0 * rng.next()
                } else if (k / 100) % 2 == 0 {
                    40.0
                } else {
                    100.0
                };
            }
            level
        })
        .collect()
}

/// A crude event-based loop: fire when the error exceeds 0.5 µm, move part
/// of the way, a little noise; enough to look like Fig. 10-12.
fn run(label: &str, cost: f64, iterations: usize, random: bool, seed: u64) -> Run {
    let mut rng = Lcg(seed);
    let reference_um = reference(iterations, random, &mut rng);
    let (mut y, mut position_um, mut u_volts, mut event) =
        (40.0, Vec::new(), Vec::new(), Vec::new());
    for &r in &reference_um {
        let e: f64 = r - y;
        let fire = e.abs() > 0.5;
        let u = if fire {
            (e * 12.0).clamp(-400.0, 400.0)
        } else {
            0.0
        };
        if fire {
            y += 0.12 * e + 0.2 * rng.signed();
        }
        position_um.push(y);
        u_volts.push(u);
        event.push(fire);
    }
    Run {
        label: label.to_owned(),
        cost: Some(cost),
        reference_um,
        position_um,
        u_volts,
        event,
    }
}

/// `optimizers` histories of `evaluations` each over `params` parameters,
/// every cost and parameter changing at every evaluation: the worst case
/// for the report's size (real incumbents change only on improvement).
pub(crate) fn campaign(optimizers: usize, evaluations: usize, params: usize) -> ReportData {
    let mut rng = Lcg(7);
    let param_names: Vec<String> = [
        "Kp,E", "Ki,E", "Kp,C", "Ki,C", "εu,C", "εu,E", "σu,C", "σu,E",
    ]
    .iter()
    .cycle()
    .take(params)
    .map(|s| s.to_string())
    .collect();
    let histories: Vec<OptimizerHistory> = (0..optimizers)
        .map(|i| {
            let floor = 1.0e5 * (1.0 + 0.5 * rng.next());
            let mut best = 5.0e7 * (1.0 + rng.next());
            let mut p: Vec<f64> = (0..params).map(|j| 1.0 + j as f64 + rng.next()).collect();
            let (mut best_cost, mut best_params) = (Vec::new(), Vec::new());
            for _ in 0..evaluations {
                best = floor + (best - floor) * (0.999 - 0.002 * rng.next());
                p.iter_mut().for_each(|v| *v += 0.01 * rng.signed());
                best_cost.push(best);
                best_params.push(p.clone());
            }
            let name = if i + 1 == optimizers {
                "refine (rig)".to_owned()
            } else {
                format!("chain-{i}")
            };
            OptimizerHistory {
                name,
                best_cost,
                best_params,
            }
        })
        .collect();
    let crystal_curves = [-400.0, -300.0, -200.0, 200.0, 300.0, 400.0]
        .iter()
        .map(|&v: &f64| Series {
            label: format!("{v:+.0} V"),
            points: (0..12)
                .map(|k| {
                    (
                        k as f64,
                        v.signum() * v.abs() / 20.0 * (1.0 - (-(k as f64) / 3.0).exp()),
                    )
                })
                .collect(),
        })
        .collect();
    let measured: Vec<f64> = (0..3000)
        .map(|k| 60.0 + 30.0 * ((k as f64) / 150.0).sin() + 3.0 * rng.signed())
        .collect();
    let teacher: Vec<f64> = measured.iter().map(|m| m + 0.8 * rng.signed()).collect();
    let free: Vec<f64> = measured
        .iter()
        .enumerate()
        .map(|(k, m)| m + 4.0 * ((k as f64) / 400.0).sin())
        .collect();
    ReportData {
        title: "twintune campaign c-0042: sim-rig-1".to_owned(),
        summary: vec![
            "campaign c-0042, rig sim-rig-1 (simulated), crystal ni-mn-ga-5x5x23".to_owned(),
            "started 2025-01-01 10:00 UTC, finished 11:42 UTC".to_owned(),
        ],
        crystal_curves,
        model: Some(ModelValidation {
            model_id: "m-7f3a".to_owned(),
            preset: "paper".to_owned(),
            twin: "network".to_owned(),
            sensor: false,
            training_samples: 14_988,
            teacher_forced_error_pct: 1.61,
            free_run_error_pct: 5.87,
            check: None,
            closed_loop: Some(ClosedLoop {
                cost_ratio: Some(20887.0 / 19950.0),
                device: ClosedLoopRun {
                    cost: 20887.0,
                    dead_zone_share: Some(0.31),
                    events: 91,
                    plateau_end_error_um: 0.42,
                },
                event_ratio: Some(91.0 / 88.0),
                iterations: 1000,
                model: ClosedLoopRun {
                    cost: 19950.0,
                    dead_zone_share: Some(0.58),
                    events: 88,
                    plateau_end_error_um: 0.31,
                },
                reference: "pulse:40,100,200".to_owned(),
                trial: 1,
            }),
            measured_um: measured,
            teacher_forced_um: teacher,
            free_run_um: free,
        }),
        param_names,
        tradeoff: histories
            .iter()
            .enumerate()
            .map(|(i, h)| TradeoffPoint {
                name: h.name.clone(),
                cost: h.best_cost.last().copied().unwrap_or(f64::NAN),
                event_ratio: 0.04 + 0.03 * i as f64,
                plateau_end_error_um: 0.2 + 0.1 * i as f64,
                feasible: 0.04 + 0.03 * i as f64 <= 0.10,
            })
            .collect(),
        max_event_ratio: Some(0.10),
        optimizers: histories,
        surrogate_run: Some(run(
            "simulated optimum on the surrogate",
            107_486.0,
            1000,
            false,
            1,
        )),
        rig_runs: vec![
            run(
                "simulated optimum on the rig (before refinement)",
                151_230.0,
                1000,
                false,
                2,
            ),
            run(
                "refined parameters on the rig (after)",
                98_410.0,
                1000,
                false,
                3,
            ),
        ],
        random_reference_run: Some(run(
            "refined parameters, random plateaus",
            120_004.0,
            1000,
            true,
            4,
        )),
        comparison: vec![
            Comparison {
                quantity: "free-run model error".into(),
                this_run: "5.87 %".into(),
                paper: "5.13 %".into(),
            },
            Comparison {
                quantity: "cost after the simulated phase".into(),
                this_run: "107486".into(),
                paper: "107486".into(),
            },
            Comparison {
                quantity: "events in 1000 iterations".into(),
                this_run: "231".into(),
                paper: "230".into(),
            },
        ],
        phase_seconds: vec![
            ("collect".into(), 812.0),
            ("train".into(), 3_300.5),
            ("optimise".into(), 1_204.2),
            ("validate".into(), 95.0),
            ("refine".into(), 2_410.0),
        ],
    }
}

use super::*;

fn train() -> Reference {
    Reference::build(&ReferenceSpec::paper(), 1000).unwrap()
}

#[test]
fn aggregates_match_hand_computed_values() {
    let v = [4.0, 1.0, 3.0, 2.0];
    assert_eq!(aggregate(Aggregate::Mean, 0.25, &v), 2.5);
    assert_eq!(aggregate(Aggregate::Worst, 0.25, &v), 4.0);
    // the costliest ceil(0.25 * 4) = 1 scenario
    assert_eq!(aggregate(Aggregate::Cvar, 0.25, &v), 4.0);
    // the costliest ceil(0.5 * 4) = 2: (4 + 3) / 2
    assert_eq!(aggregate(Aggregate::Cvar, 0.5, &v), 3.5);
    // ceil(0.3 * 4) = 2 as well
    assert_eq!(aggregate(Aggregate::Cvar, 0.3, &v), 3.5);
    // alpha 1 is the mean
    assert_eq!(aggregate(Aggregate::Cvar, 1.0, &v), 2.5);
    assert!(aggregate(Aggregate::Mean, 0.5, &[1.0, f64::NAN]).is_nan());
}

#[test]
fn scenarios_are_a_function_of_the_seed() {
    let cfg = RobustConfig {
        scenarios: 6,
        ..RobustConfig::default()
    };
    let a = scenarios(&train(), 7, &cfg, 400.0);
    let b = scenarios(&train(), 7, &cfg, 400.0);
    assert_eq!(a, b);
    assert_eq!(a.len(), 6);
    // the first is the campaign's own run
    assert_eq!(a[0].reference, train());
    assert_eq!(a[0].plant_seed, 7);
    assert!(a[0].preamble_volts.is_empty());
    // odd ones random, even ones the reference again, all seeded apart
    assert_ne!(a[1].reference, train());
    assert_eq!(a[2].reference, train());
    assert_ne!(a[1].reference, a[3].reference);
    let seeds: std::collections::HashSet<u64> = a.iter().map(|s| s.plant_seed).collect();
    assert_eq!(seeds.len(), 6);
    assert!(
        a[1..]
            .iter()
            .all(|s| s.preamble_volts.len() == 20
                && s.preamble_volts.iter().all(|v| v.abs() <= 400.0))
    );
    assert_ne!(a[1].preamble_volts, a[2].preamble_volts);
    // another seed, other scenarios
    let c = scenarios(&train(), 8, &cfg, 400.0);
    assert_ne!(a[1], c[1]);
    // the check trial's seed is none of them
    assert!(!(0..MAX_SCENARIOS as u64).any(|k| mix(7, k) == check_seed(7)));
}

#[test]
fn random_references_take_small_and_large_steps_in_range() {
    let r = Reference::build(&random_reference(&train(), 3), 1000).unwrap();
    let v = r.values_um();
    assert!(v.iter().all(|x| (40.0..=100.0).contains(x)));
    let steps: Vec<f64> = v
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .filter(|d| *d > 0.0)
        .collect();
    assert!(steps.len() >= 5, "{steps:?}");
    assert!(steps.iter().any(|d| (0.5..=5.0).contains(d)), "{steps:?}");
    assert!(steps.iter().any(|d| *d > 5.0), "{steps:?}");
}

#[test]
fn violation_is_zero_when_met_and_relative_when_not() {
    let c = Constraints::default();
    let m = |events, pe| RunMetrics {
        cost: 1.0,
        events,
        iterations: 1000,
        plateau_end_error_um: pe,
        ..RunMetrics::default()
    };
    assert_eq!(c.violation(&m(100, 0.5), 0.5), 0.0);
    // 20 % events against 10 %: one limit over
    assert!((c.violation(&m(200, 0.2), 0.5) - 1.0).abs() < 1e-12);
    // and a plateau end of 0.75 against 0.5: half a limit more
    assert!((c.violation(&m(200, 0.75), 0.5) - 1.5).abs() < 1e-12);
    let failed = RunMetrics {
        cost: f64::NAN,
        ..m(0, 0.0)
    };
    assert!(c.violation(&failed, 0.5).is_nan());
    assert_eq!(Constraints::none().violation(&m(1000, 50.0), 0.5), 0.0);
}

#[test]
fn bad_sections_name_their_field() {
    let bad = |r: RobustConfig| r.validate().unwrap_err().0;
    assert_eq!(
        bad(RobustConfig {
            scenarios: 0,
            ..Default::default()
        }),
        "robust.scenarios"
    );
    for a in [0.0, -0.1, 1.5, f64::NAN] {
        assert_eq!(
            bad(RobustConfig {
                cvar_alpha: a,
                ..Default::default()
            }),
            "robust.cvar_alpha"
        );
    }
    let bad = |c: Constraints| c.validate().unwrap_err().0;
    for r in [-0.1, 1.1, f64::NAN] {
        assert_eq!(
            bad(Constraints {
                max_event_ratio: r,
                ..Default::default()
            }),
            "constraints.max_event_ratio"
        );
    }
    for e in [-1.0, f64::NAN, f64::INFINITY] {
        assert_eq!(
            bad(Constraints {
                max_plateau_end_error_um: Some(e),
                ..Default::default()
            }),
            "constraints.max_plateau_end_error_um"
        );
    }
}

/// A seedless toy whose lanes hold still without a pulse: each pulse
/// moves a lane by a saturating step that shrinks with the lane's count
/// of pulses so far (a memory, like the surrogate's state).
struct Toy {
    pos: Vec<f64>,
    pulses: Vec<f64>,
    gain: f64,
}

impl Toy {
    fn new(n: usize) -> Toy {
        Toy::with_gain(n, 8.0)
    }

    fn with_gain(n: usize, gain: f64) -> Toy {
        Toy {
            pos: vec![50.0; n],
            pulses: vec![0.0; n],
            gain,
        }
    }
}

impl BatchPlant for Toy {
    fn batch_size(&self) -> usize {
        self.pos.len()
    }
    fn measure(&mut self, out: &mut [f64]) -> Result<(), PlantError> {
        out.copy_from_slice(&self.pos);
        Ok(())
    }
    fn step(&mut self, volts: &[Option<f64>], out: &mut [f64]) -> Result<(), PlantError> {
        for ((p, k), v) in self.pos.iter_mut().zip(&mut self.pulses).zip(volts) {
            if let Some(v) = v {
                *p += self.gain * (v / 200.0).tanh() / (1.0 + 0.01 * *k);
                *k += 1.0;
            }
        }
        out.copy_from_slice(&self.pos);
        Ok(())
    }
}

fn candidates() -> Vec<ControllerParams> {
    [0.5, 2.0, 6.0]
        .iter()
        .map(|&kp| {
            crate::PiEvent {
                kp_c: kp,
                ki_c: 10.0 * kp,
                kp_e: kp,
                ki_e: 5.0 * kp,
                eps_c: 0.3,
                eps_e: 0.3,
                sigma_c: 0.0,
                sigma_e: 0.0,
            }
            .params(crate::LawKind::Paper)
            .unwrap()
        })
        .collect()
}

#[test]
fn fused_scenarios_equal_the_scenarios_run_one_by_one_bitwise() {
    let params = candidates();
    let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
    for aggregate in [Aggregate::Mean, Aggregate::Worst, Aggregate::Cvar] {
        let cfg = RobustConfig {
            scenarios: 5,
            aggregate,
            ..RobustConfig::default()
        };
        let runs = scenarios(&reference, 3, &cfg, 400.0);
        let loop_cfg = LoopConfig::default();
        let mut make = |_seed: u64, n: usize| -> Result<Box<dyn BatchPlant>, PlantError> {
            Ok(Box::new(Toy::new(n)))
        };
        let one_by_one = run_scenarios(&mut make, &params, &runs, &cfg, &loop_cfg).unwrap();
        let mut plant = Toy::new(params.len() * runs.len());
        let fused = run_scenarios_fused(&mut plant, &params, &runs, &cfg, &loop_cfg).unwrap();
        assert_eq!(fused, one_by_one, "{aggregate:?}");
        // The scenarios differ, or the test would prove little.
        assert!(one_by_one.iter().all(|m| m.events > 0));
        assert_ne!(one_by_one[0].cost, one_by_one[2].cost);
    }
}

#[test]
fn fused_scenarios_refuse_a_wrong_batch_or_unequal_lengths() {
    let params = candidates();
    let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
    let cfg = RobustConfig {
        scenarios: 3,
        ..RobustConfig::default()
    };
    let mut runs = scenarios(&reference, 3, &cfg, 400.0);
    let loop_cfg = LoopConfig::default();
    let err = run_scenarios_fused(&mut Toy::new(3), &params, &runs, &cfg, &loop_cfg);
    assert!(
        matches!(err, Err(PlantError::BatchMismatch { plant: 3, got: 9 })),
        "{err:?}"
    );
    runs[2].reference = Reference::build(&ReferenceSpec::paper(), 300).unwrap();
    let err = run_scenarios_fused(&mut Toy::new(9), &params, &runs, &cfg, &loop_cfg)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scenario 2 has a reference of 300 iterations"),
        "{err}"
    );
}

/// The three candidates, `cfg`'s scenarios of a 400-iteration pulse
/// train, and the candidates' whole fused runs on the toy.
fn whole_runs(cfg: &RobustConfig) -> (Vec<ControllerParams>, Vec<Scenario>, Vec<RunMetrics>) {
    let params = candidates();
    let reference = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
    let runs = scenarios(&reference, 3, cfg, 400.0);
    let mut plant = Toy::new(params.len() * runs.len());
    let full =
        run_scenarios_fused(&mut plant, &params, &runs, cfg, &LoopConfig::default()).unwrap();
    (params, runs, full)
}

#[test]
fn a_pruned_candidate_stops_at_its_limit_and_the_others_are_untouched() {
    let loop_cfg = LoopConfig::default();
    for aggregate in [Aggregate::Mean, Aggregate::Worst, Aggregate::Cvar] {
        let cfg = RobustConfig {
            scenarios: 4,
            aggregate,
            ..RobustConfig::default()
        };
        let (params, runs, full) = whole_runs(&cfg);
        let lanes = params.len() * runs.len();
        // candidate 0: a feasible score at half its cost; 1: one it
        // stays under; 2: none
        let feasible = |cost| {
            Some(Score {
                cost,
                violation: 0.0,
            })
        };
        let limits = [
            feasible(full[0].cost / 2.0),
            feasible(full[1].cost * 1.01),
            None,
        ];
        let pruned = run_scenarios_fused_pruned(
            &mut Toy::new(lanes),
            &params,
            &runs,
            &cfg,
            &loop_cfg,
            &Constraints::none(),
            &limits,
        )
        .unwrap();
        let (m0, stopped0) = pruned[0];
        assert!(stopped0, "{aggregate:?}");
        // it cannot end below its limit, and reports no more than it ran
        assert!(m0.cost >= full[0].cost / 2.0, "{aggregate:?} {m0:?}");
        assert!(m0.cost <= full[0].cost, "{aggregate:?} {m0:?}");
        assert!(m0.iterations < full[0].iterations, "{aggregate:?}");
        assert!(m0.events < full[0].events, "{aggregate:?}");
        assert_eq!(
            m0.iterations % runs.len() as u64,
            0,
            "all scenarios stop together"
        );
        // the others are what they are alone, bitwise
        assert_eq!(pruned[1], (full[1], false), "{aggregate:?}");
        assert_eq!(pruned[2], (full[2], false), "{aggregate:?}");
    }
    // a limit per candidate or an error
    let cfg = RobustConfig::default();
    let (params, runs, _) = whole_runs(&cfg);
    let err = run_scenarios_fused_pruned(
        &mut Toy::new(params.len() * runs.len()),
        &params,
        &runs,
        &cfg,
        &loop_cfg,
        &Constraints::none(),
        &[None],
    );
    assert!(
        matches!(err, Err(PlantError::BatchMismatch { plant: 3, got: 1 })),
        "{err:?}"
    );
}

#[test]
fn against_an_infeasible_score_a_run_stops_once_its_violation_so_far_is_larger() {
    let loop_cfg = LoopConfig::default();
    let cfg = RobustConfig {
        scenarios: 3,
        ..RobustConfig::default()
    };
    let (params, runs, full) = whole_runs(&cfg);
    let lanes = params.len() * runs.len();
    let ratio = |m: &RunMetrics| m.events as f64 / m.iterations as f64;
    // an event ratio limit a quarter of candidate 0's: its whole run
    // breaks it by 3 (the plateau limit is out of reach)
    let constraints = Constraints {
        max_event_ratio: ratio(&full[0]) / 4.0,
        max_plateau_end_error_um: Some(1e9),
    };
    let v = |m: &RunMetrics| constraints.violation(m, loop_cfg.law.e_min_um);
    assert!((v(&full[0]) - 3.0).abs() < 1e-9, "{}", v(&full[0]));
    // an incumbent that breaks it by 1, at any cost: once candidate 0 has
    // fired half its events, no end can break it by less
    let at = Score {
        cost: f64::MAX,
        violation: 1.0,
    };
    // candidate 1 against its own whole score: it ties, so it stops
    // only once its cost has caught up too
    let own = Score {
        cost: full[1].cost,
        violation: v(&full[1]),
    };
    let pruned = run_scenarios_fused_pruned(
        &mut Toy::new(lanes),
        &params,
        &runs,
        &cfg,
        &loop_cfg,
        &constraints,
        &[Some(at), Some(own), None],
    )
    .unwrap();
    let (m0, stopped) = pruned[0];
    assert!(stopped);
    assert!(m0.iterations < full[0].iterations);
    // partial metrics score no better than the bound
    let score = |m: &RunMetrics| Score {
        cost: m.cost,
        violation: v(m),
    };
    assert!(v(&m0) > 1.0, "{}", v(&m0));
    assert!(unbeatable(&at, &score(&m0)));
    let (m1, _) = pruned[1];
    assert!(unbeatable(&own, &score(&m1)), "{m1:?}");
    assert_eq!(pruned[2], (full[2], false));
}

#[test]
fn a_score_is_unbeatable_as_the_optimisers_rank() {
    let s = |cost, violation| Score { cost, violation };
    let feasible = s(10.0, 0.0);
    assert!(unbeatable(&feasible, &s(10.0, 0.0)), "a tie is no better");
    assert!(!unbeatable(&feasible, &s(9.0, 0.0)));
    assert!(
        unbeatable(&feasible, &s(1.0, 0.1)),
        "infeasible never beats feasible"
    );
    let infeasible = s(10.0, 0.5);
    assert!(
        !unbeatable(&infeasible, &s(1e9, 0.0)),
        "feasible beats it at any cost"
    );
    assert!(!unbeatable(&infeasible, &s(1e9, 0.4)));
    assert!(unbeatable(&infeasible, &s(1.0, 0.6)));
    assert!(!unbeatable(&infeasible, &s(9.0, 0.5)));
    assert!(unbeatable(&infeasible, &s(10.0, 0.5)));
    assert!(
        !unbeatable(&feasible, &s(f64::NAN, 1.0)),
        "nothing known: run on"
    );
}

/// Toys of the given gains, as the members of an ensemble.
struct Members(Vec<f64>);

impl crate::PlantFactory for Members {
    fn open(&self, seed: u64, lanes: usize) -> Result<Box<dyn BatchPlant>, PlantError> {
        self.open_member(0, seed, lanes)
    }
    fn seedless(&self) -> bool {
        true
    }
    fn members(&self) -> usize {
        self.0.len()
    }
    fn open_member(
        &self,
        k: usize,
        _: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, PlantError> {
        Ok(Box::new(Toy::with_gain(lanes, self.0[k])))
    }
}

#[test]
fn an_ensemble_scores_a_candidate_by_the_mean_over_its_members() {
    let params = candidates();
    let reference = Reference::build(&ReferenceSpec::paper(), 300).unwrap();
    let cfg = RobustConfig {
        scenarios: 3,
        ..RobustConfig::default()
    };
    let runs = scenarios(&reference, 5, &cfg, 400.0);
    let (loop_cfg, none) = (LoopConfig::default(), Constraints::none());
    let eval = |f: &Members, threads| {
        crate::evaluate(f, &params, &[], &runs, &cfg, &loop_cfg, &none, threads).unwrap()
    };
    let both = eval(&Members(vec![8.0, 3.0]), 1);
    let (a, b) = (eval(&Members(vec![8.0]), 1), eval(&Members(vec![3.0]), 1));
    for ((e, a), b) in both.iter().zip(&a).zip(&b) {
        let (e, a, b) = (e.0, a.0, b.0);
        assert_ne!(
            a.cost, b.cost,
            "the members must disagree for the test to mean anything"
        );
        let mean = (a.cost + b.cost) / 2.0;
        assert!((e.cost - mean).abs() <= 1e-9 * mean, "{} vs {mean}", e.cost);
        assert_eq!(e.events, a.events + b.events);
        assert_eq!(e.iterations, a.iterations + b.iterations);
    }
}

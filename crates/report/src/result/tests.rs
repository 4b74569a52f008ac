//! `result.json` reads what it writes, and reads the files written before
//! it was a struct.

use super::*;

fn params(base: f64) -> NamedParams {
    [
        "eps_c", "eps_e", "ki_c", "ki_e", "kp_c", "kp_e", "sigma_c", "sigma_e",
    ]
    .iter()
    .enumerate()
    .map(|(i, n)| (n.to_string(), base + i as f64 * 0.25))
    .collect()
}

/// A model check of two controllers, one rig run each (the figures are
/// control's own, as the CLI forms them).
fn panel_check() -> PanelCheck {
    use twintune_control::ControllerParams;
    use twintune_control::check::{controller_check, summarise};
    let run = |cost: f64, dead: u64| crate::check_run(cost, dead, 8);
    let controllers = vec![
        controller_check(
            0,
            ControllerParams::paper_simulated(),
            run(20000.0, 1),
            vec![run(21000.0, 3)],
            0.5,
        ),
        controller_check(
            1,
            ControllerParams::paper_simulated(),
            run(25000.0, 0),
            vec![run(24000.0, 4)],
            0.5,
        ),
    ];
    PanelCheck {
        center: "optimum".into(),
        summary: Some(summarise(&controllers)),
        controllers,
        iterations: 1000,
        reference: "pulse:40,100,200".into(),
        repeats: 1,
        resolution_um: 0.1,
        runs_finished: 2,
        runs_planned: 3,
        width: 0.25,
    }
}

/// Every field set, every list non-empty, every option both ways somewhere.
fn filled() -> ResultJson {
    let trial = |cost: f64| TrialResult {
        cost: Some(cost),
        events: Some(101),
        iterations: Some(1000),
        mean_abs_error_um: Some(1.25),
        plateau_end_error_um: Some(0.45),
    };
    ResultJson {
        campaign_id: "c-1".into(),
        message: "rig campaign done".into(),
        model: ModelResult {
            check: Some(panel_check()),
            closed_loop: Some(ClosedLoop {
                cost_ratio: Some(1.05),
                device: ClosedLoopRun {
                    cost: 20947.5,
                    dead_zone_share: Some(0.3125),
                    events: 84,
                    plateau_end_error_um: 0.45,
                },
                event_ratio: Some(1.05),
                iterations: 1000,
                model: ClosedLoopRun {
                    cost: 19950.0,
                    dead_zone_share: None,
                    events: 80,
                    plateau_end_error_um: 0.25,
                },
                reference: "pulse:40,100,200".into(),
                trial: 1,
            }),
            dataset_id: "d-1".into(),
            free_run_error_pct: Some(2.7),
            id: "m-1".into(),
            learning_curve: vec![
                LearningPoint {
                    free_run_error_pct: 3.5,
                    free_run_error_se_pct: 0.2,
                    gain_pct: None,
                    gain_se_pct: None,
                    kept_earlier: false,
                    samples: 1000,
                },
                LearningPoint {
                    free_run_error_pct: 2.7,
                    free_run_error_se_pct: 0.1,
                    gain_pct: Some(0.8),
                    gain_se_pct: Some(0.22),
                    kept_earlier: true,
                    samples: 2000,
                },
            ],
            samples: 2000,
            sensor: Some(true),
            teacher_forced_error_pct: Some(1.31),
            twin: "preisach".into(),
        },
        optimize: OptimizeResult {
            best_params: Some(params(0.5)),
            ga: OptimizerSummary {
                best_cost: Some(14238.9),
                evaluations: 9804,
                pruned: 0,
            },
            random_walk: OptimizerSummary {
                best_cost: None,
                evaluations: 0,
                pruned: 0,
            },
            scenarios: 4,
            aggregate: "mean".into(),
            law: "threshold".into(),
            drift: None,
            max_event_ratio: 0.1,
            max_plateau_end_error_um: 0.5,
            feasible: Some(true),
            optimizers: vec![crate::TradeoffPoint {
                name: "population-0".into(),
                cost: 14238.9,
                event_ratio: 0.08,
                plateau_end_error_um: 0.3,
                feasible: true,
            }],
        },
        rig: RigResult {
            check: TrialResult::default(),
            confirm: vec![ConfirmCandidate {
                chosen: true,
                costs: vec![Some(19567.7), None],
                events: vec![Some(101), None],
                mean: Some(19567.7),
                params: Some(params(1.0)),
                passes: 1,
                plateau_end_error_um: vec![Some(0.45), None],
                runs: 1,
                sd: None,
                source: "simulated optimum".into(),
            }],
            crystal: "default".into(),
            events: Some(101),
            final_trial: trial(19567.7),
            final_cost: Some(19567.7),
            final_cost_sd: Some(401.7),
            final_params: Some(params(1.0)),
            final_passes: Some(1),
            final_runs: 1,
            initial: trial(230021.0),
            initial_cost: Some(230021.0),
            iterations: Some(1000),
            plateau_end_error_um: Some(0.45),
            pruned_trials: 4,
            rig_id: "local".into(),
            sim_to_real: vec![],
            time: RigTime::new(4000, 16692, 4, 3000),
            trials: 29,
            validated: trial(21245.5),
            validated_cost: Some(21245.5),
        },
        seconds: [("collect".to_string(), 1.5), ("train".to_string(), 20.25)].into(),
        state: "done".into(),
    }
}

#[test]
fn a_result_round_trips() {
    for r in [filled(), ResultJson::default()] {
        let text = serde_json::to_string_pretty(&r).unwrap();
        let back: ResultJson = serde_json::from_str(&text).unwrap();
        assert_eq!(back, r, "{text}");
    }
}

#[test]
fn fields_are_written_in_the_order_result_json_has_always_had() {
    // The untyped result.json was a serde_json::Value: keys sorted at every
    // level. The struct must write the same bytes.
    for r in [filled(), ResultJson::default()] {
        let typed = serde_json::to_string_pretty(&r).unwrap();
        let sorted = serde_json::to_string_pretty(&serde_json::to_value(&r).unwrap()).unwrap();
        assert_eq!(typed, sorted);
    }
}

#[test]
fn what_a_campaign_did_not_reach_is_null_never_left_out() {
    let v = serde_json::to_value(ResultJson::default()).unwrap();
    for (path, want) in [
        ("/model/free_run_error_pct", serde_json::Value::Null),
        ("/model/closed_loop", serde_json::Value::Null),
        ("/model/check", serde_json::Value::Null),
        ("/model/sensor", serde_json::Value::Null),
        ("/model/twin", serde_json::json!("")),
        ("/optimize/best_params", serde_json::Value::Null),
        ("/optimize/ga/best_cost", serde_json::Value::Null),
        ("/rig/final_params", serde_json::Value::Null),
        ("/rig/final_passes", serde_json::Value::Null),
        ("/rig/final/cost", serde_json::Value::Null),
        ("/rig/check/events", serde_json::Value::Null),
        ("/rig/trials", serde_json::json!(0)),
        ("/rig/confirm", serde_json::json!([])),
        ("/seconds", serde_json::json!({})),
    ] {
        assert_eq!(v.pointer(path), Some(&want), "{path}");
    }
}

#[test]
fn a_result_json_of_the_current_format_parses_with_every_field() {
    let text = include_str!("fixture.json");
    let r: ResultJson = serde_json::from_str(text).unwrap();
    assert_eq!(r.state, "done");
    assert_eq!(r.optimize.law, "paper");
    assert_eq!(
        (r.model.twin.as_str(), r.model.sensor),
        ("preisach", Some(true))
    );
    assert_eq!(r.model.learning_curve.len(), 2);
    assert!(r.model.free_run_error_pct.is_some_and(f64::is_finite));
    let cl = r.model.closed_loop.as_ref().unwrap();
    assert_eq!((cl.trial, cl.iterations), (1, 1000));
    let mc = r.model.check.as_ref().unwrap();
    assert_eq!(mc.controllers.len(), 2);
    assert_eq!(mc.summary.map(|s| s.device_runs), Some(2));
    assert_eq!(cl.cost_ratio, Some(cl.device.cost / cl.model.cost));
    assert_eq!(r.rig.confirm.len(), 2);
    assert_eq!(r.rig.confirm.iter().filter(|c| c.chosen).count(), 1);
    assert_eq!(r.rig.final_params.as_ref().map(|p| p.len()), Some(8));
    assert_eq!(
        r.rig.final_cost,
        r.rig.confirm.iter().find(|c| c.chosen).unwrap().mean
    );
    assert_eq!(
        r.rig.time.rig_iterations,
        r.rig.time.collection_pulses + r.rig.time.trial_iterations
    );
    // Against the same file read untyped (the same float parser, which may
    // be one ulp off the text: serde_json without float_roundtrip): the
    // same fields, nesting, nulls and number kinds, written as the same bytes.
    let untyped: serde_json::Value = serde_json::from_str(text).unwrap();
    assert_eq!(serde_json::to_value(&r).unwrap(), untyped);
    assert_eq!(
        serde_json::to_string_pretty(&r).unwrap(),
        serde_json::to_string_pretty(&untyped).unwrap()
    );
}

#[test]
fn a_result_json_from_before_a_field_existed_parses() {
    // an older file: no learning curve, confirm stage or rig time yet
    let r: ResultJson = serde_json::from_str(
        r#"{"campaign_id": "c-0", "state": "done", "message": "",
            "model": {"id": "m", "samples": 13000, "free_run_error_pct": 5.1},
            "rig": {"final_cost": 20000.0, "trials": 22, "final": {"cost": 20000.0}}}"#,
    )
    .unwrap();
    assert_eq!(r.model.free_run_error_pct, Some(5.1));
    assert!(r.model.learning_curve.is_empty());
    assert_eq!(r.model.closed_loop, None);
    assert_eq!(r.model.check, None);
    // which twin an older file's model was is not known from the file
    assert_eq!((r.model.twin.as_str(), r.model.sensor), ("", None));
    assert_eq!(
        r.optimize.law, "paper",
        "a file from before laws ran the paper's"
    );
    let o: ResultJson = serde_json::from_str(r#"{"optimize": {"scenarios": 4}}"#).unwrap();
    assert_eq!(
        (o.optimize.law.as_str(), o.optimize.scenarios),
        ("paper", 4)
    );
    assert_eq!(r.rig.final_cost, Some(20000.0));
    assert_eq!(r.rig.final_trial.cost, Some(20000.0));
    assert_eq!(r.rig.time, RigTime::default());
    assert!(r.seconds.is_empty());
}

#[test]
fn rig_time_counts_pulses_and_iterations_at_both_paces() {
    let t = RigTime::new(4000, 16692, 4, 3000);
    assert_eq!(t.rig_iterations, 20692);
    assert_eq!(t.seconds_at_pace, 20692.0 * 3.0);
    assert!((t.hours_at_paper_pace - 17.2).abs() < 0.05);
}

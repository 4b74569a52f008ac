//! Unit tests of `cluster.rs`, beside it so the module reads as the code.

use super::*;

#[test]
fn a_refused_call_is_an_input_error_only_when_the_caller_was_wrong() {
    let is_input = |e: &anyhow::Error| e.chain().any(|c| c.is::<crate::exit::InputError>());
    let bad = refused(
        tonic::Status::invalid_argument("bounds.kp_c: min > max"),
        "campaign c.toml",
    );
    assert!(is_input(&bad));
    assert_eq!(
        format!("{bad:#}"),
        "campaign c.toml: bounds.kp_c: min > max"
    );
    let unknown = refused(tonic::Status::not_found("no campaign x"), "campaign x");
    assert!(!is_input(&unknown));
    assert_eq!(format!("{unknown:#}"), "campaign x: no campaign x");
    let down = refused(
        tonic::Status::unavailable("connection refused"),
        "campaign list",
    );
    assert!(!is_input(&down));
    assert!(format!("{down:#}").contains("(Unavailable)"), "{down:#}");
}

#[test]
fn the_status_json_names_the_twin_the_campaign_trains() {
    let r = pb::RigProgress {
        twin: "preisach".into(),
        sensor: true,
        ..Default::default()
    };
    let v = rig_json(&r, Some(LawKind::Thermal));
    assert_eq!(
        (&v["twin"], &v["sensor"]),
        (&serde_json::json!("preisach"), &serde_json::json!(true))
    );
    // a coordinator from before the fields
    let v = rig_json(&pb::RigProgress::default(), Some(LawKind::Thermal));
    assert_eq!(
        (&v["twin"], &v["sensor"]),
        (&serde_json::json!(""), &serde_json::json!(false))
    );
}

#[test]
fn rig_phases_say_how_long_they_take_at_the_rigs_and_the_papers_pace() {
    let r = pb::RigProgress {
        rig_id: "rig-a".into(),
        samples_wanted: 13_000,
        samples_collected: 1000,
        trials_planned: 29,
        trials_done: 9,
        iteration_ms: 3000,
        ..Default::default()
    };
    let line = rig_time_estimate("collect", &r, 1000).unwrap();
    // 12,000 pulses at 3 s: 10 h both ways
    assert!(line.contains("up to 12000 pulses"), "{line}");
    assert!(line.ends_with("no longer improve the model"), "{line}");
    assert!(
        line.contains("10.0 h at this rig's pace (3000 ms"),
        "{line}"
    );
    assert!(line.contains("10.0 h at the paper's 3 s"), "{line}");
    let line = rig_time_estimate("refine", &r, 1000).unwrap();
    assert!(
        line.contains("up to 20 trials of 1000 iterations"),
        "an older coordinator's progress: {line}"
    );
    assert!(line.contains("16.7 h"), "{line}");
    // P[0], the validation and 7 refinements of 400 done (3800); the plan
    // is 21 x 400 + 8 x 1000
    let planned = pb::RigProgress {
        trial_iterations_planned: 16_400,
        trial_iterations: 3_800,
        ..r.clone()
    };
    let line = rig_time_estimate("refine", &planned, 1000).unwrap();
    assert!(line.contains("up to 20 trials, 12600 iterations"), "{line}");
    assert!(line.contains("10.5 h at the paper's 3 s"), "{line}");
    let virtual_clock = pb::RigProgress {
        iteration_ms: 0,
        ..r.clone()
    };
    let line = rig_time_estimate("confirm", &virtual_clock, 1000).unwrap();
    assert!(line.contains("its own clock"), "{line}");
    assert_eq!(rig_time_estimate("optimize", &r, 1000), None);
    let finished = pb::RigProgress {
        trials_done: 29,
        ..r
    };
    assert_eq!(rig_time_estimate("check", &finished, 1000), None);
}

#[test]
fn parameters_are_named_by_the_campaigns_law_and_null_under_an_unknown_one() {
    let p = twintune_control::ControllerParams::paper_simulated();
    let t = pb::Trial {
        params: p.values().to_vec(),
        ..Default::default()
    };
    let r = pb::RigProgress {
        final_params: p.values().to_vec(),
        ..Default::default()
    };
    let status = |law: &str| pb::CampaignStatus {
        law: law.into(),
        ..Default::default()
    };
    // a status without a law is the paper's
    for law in ["", "threshold"] {
        let law = status_law(&status(law));
        assert!(law.is_some());
        assert_eq!(trial_json(&t, law)["params"]["ki_c"], 266.78);
        assert_eq!(rig_json(&r, law)["final_params"]["kp_e"], 2.075);
    }
    // a newer coordinator's law: its parameters cannot be named here
    let law = status_law(&status("adaptive"));
    assert_eq!(law, None);
    assert!(trial_json(&t, law)["params"].is_null());
    assert!(rig_json(&r, law)["final_params"].is_null());
}

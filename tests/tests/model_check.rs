//! Cross-process tests of `twintune model check`: the real binary (built by
//! `cargo build -p twintune`) on a tiny model, against a `rig-sim` over tcp
//! and against the in-process crystal.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;
use twintune_tests::{free_port, pulses, rig_sim, twintune_bin, workspace_file};

fn twintune() -> Command {
    let mut c = Command::new(twintune_bin());
    c.current_dir(workspace_file("."));
    c
}

fn run(args: &[&str]) -> Output {
    twintune().args(args).output().expect("running twintune")
}

fn ok(out: &Output) -> &Output {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A scratch folder for this test binary, under cargo's test tmp dir.
fn scratch() -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("model_check");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A tiny model of the default crystal, trained once per test binary (600
/// pulses, 3 epochs: seconds, and enough for the check to run).
fn model() -> &'static str {
    static MODEL: OnceLock<String> = OnceLock::new();
    MODEL.get_or_init(|| {
        let dir = scratch();
        let data = dir.join("d.csv");
        let model = dir.join("m.json");
        ok(&run(&[
            "dataset",
            "collect",
            "--crystal",
            "examples/crystal.toml",
            "--samples",
            "600",
            "--out",
            data.to_str().unwrap(),
        ]));
        ok(&run(&[
            "model",
            "train",
            "--data",
            data.to_str().unwrap(),
            "--epochs",
            "3",
            "--out",
            model.to_str().unwrap(),
        ]));
        model.display().to_string()
    })
}

/// A start other than the default, so controller 0 shows it was read.
const START: &str = "kp_c = 2.5\nki_c = 150.0\nkp_e = 1.5\nki_e = 40.0\neps_c = 0.8\neps_e = 0.5\nsigma_c = 0.05\nsigma_e = 0.02\n";

fn start_file() -> PathBuf {
    let p = scratch().join("start.toml");
    std::fs::write(&p, START).unwrap();
    p
}

/// `model check --panel 3 --repeats 1 --iterations 200 --json` on `target`.
fn check(target: &[&str]) -> Value {
    let start = start_file();
    let out = run(&[
        &[
            "model",
            "check",
            "--model",
            model(),
            "--panel",
            "3",
            "--repeats",
            "1",
            "--iterations",
            "200",
            "--start",
            start.to_str().unwrap(),
            "--json",
        ][..],
        target,
    ]
    .concat());
    let err = String::from_utf8_lossy(&ok(&out).stderr).to_string();
    assert!(
        err.contains("600 device iterations") && err.contains("at the paper's 3 s per iteration"),
        "the rig time goes to stderr first: {err}"
    );
    serde_json::from_slice(&out.stdout).expect("json on stdout")
}

fn share(v: &Value, what: &str) {
    assert!(
        v.is_null() || (0.0..=1.0).contains(&v.as_f64().expect(what)),
        "{what} = {v}"
    );
}

/// The documented fields, the counts of a 3 x 1 check and the start as
/// controller 0.
fn assert_well_formed(out: &Value) {
    for key in [
        "model",
        "device",
        "reference",
        "iterations",
        "repeats",
        "seed",
    ] {
        assert!(!out[key].is_null(), "{key} missing in {out}");
    }
    let cs = out["controllers"].as_array().expect("controllers");
    assert_eq!(cs.len(), 3);
    for (i, c) in cs.iter().enumerate() {
        assert_eq!(c["index"], i);
        for key in [
            "model_cost",
            "device_cost",
            "model_events",
            "device_events",
            "model_plateau_end_error_um",
            "device_plateau_end_error_um",
            "device_passes",
        ] {
            assert!(c[key].is_number(), "{key} of controller {i}: {c}");
        }
        for key in ["cost_ratio", "event_ratio"] {
            assert!(c[key].is_number() || c[key].is_null(), "{key}: {c}");
        }
        share(&c["model_dead_zone_share"], "model_dead_zone_share");
        share(&c["device_dead_zone_share"], "device_dead_zone_share");
        let runs = c["device_runs"].as_array().expect("device_runs");
        assert_eq!(runs.len(), 1, "one repeat");
        assert_eq!(runs[0]["iterations"], 200);
        assert_eq!(c["model_run"]["iterations"], 200);
        assert!(c["device_passes"].as_u64().unwrap() <= 1);
        let dz = &runs[0]["dead_zone"];
        assert!(dz["dead"].as_u64().unwrap() <= dz["firings"].as_u64().unwrap());
        assert!(dz["firings"].as_u64().unwrap() <= runs[0]["events"].as_u64().unwrap());
        assert_eq!(c["device_events"], runs[0]["events"].as_f64().unwrap());
        assert_eq!(c["device_cost"], runs[0]["cost"]);
    }
    for line in START.lines() {
        let (name, v) = line.split_once(" = ").unwrap();
        assert_eq!(
            cs[0]["params"][name].as_f64(),
            Some(v.parse::<f64>().unwrap()),
            "controller 0 is the start: {name}"
        );
    }
    assert_ne!(cs[1]["params"], cs[0]["params"]);
    let s = &out["summary"];
    assert_eq!(s["controllers"], 3);
    assert_eq!(s["device_runs"], 3);
    for key in [
        "median_model_dead_zone_share",
        "median_device_dead_zone_share",
    ] {
        share(&s[key], key);
    }
    let rho = &s["cost_rank_correlation"];
    assert!(
        rho.is_null() || (-1.0..=1.0).contains(&rho.as_f64().unwrap()),
        "{rho}"
    );
    assert!(s["median_cost_ratio"].is_number(), "{s}");
}

#[test]
fn a_check_over_tcp_runs_each_controller_on_the_model_and_the_device() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let log = dir.path().join("pulses.log");
    let _sim = rig_sim("examples/crystal.toml", port, &log);
    let out = check(&["--device", &format!("tcp://127.0.0.1:{port}")]);
    assert_well_formed(&out);
    // every event the check counted was a pulse the device fired
    let events: u64 = out["controllers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["device_runs"][0]["events"].as_u64().unwrap())
        .sum();
    assert!(events > 0);
    assert_eq!(pulses(&log).len() as u64, events);
}

#[test]
fn a_check_on_the_crystal_holds_the_same_fields() {
    let out = check(&["--crystal", "examples/crystal.toml"]);
    assert_well_formed(&out);
    assert!(out["device"].as_str().unwrap().contains("crystal"));
}

#[test]
fn the_same_seed_on_a_freshly_started_device_gives_the_same_check() {
    let dir = tempfile::tempdir().unwrap();
    let mut outs = Vec::new();
    for k in 0..2 {
        let port = free_port();
        let log = dir.path().join(format!("pulses-{k}.log"));
        let sim = rig_sim("examples/crystal.toml", port, &log);
        let mut out = check(&["--device", &format!("tcp://127.0.0.1:{port}")]);
        drop(sim);
        // the address differs, nothing else may
        out.as_object_mut().unwrap().remove("device");
        outs.push(out);
    }
    assert_eq!(outs[0], outs[1]);
    // the in-process crystal is fresh in every process
    assert_eq!(
        check(&["--crystal", "examples/crystal.toml"]),
        check(&["--crystal", "examples/crystal.toml"])
    );
}

#[test]
fn bad_input_exits_2_naming_the_flag_before_any_pulse() {
    let dir = tempfile::tempdir().unwrap();
    let crystal = std::fs::read_to_string(workspace_file("examples/crystal.toml")).unwrap();
    assert!(crystal.contains("stroke_um = 150.0"));
    assert!(crystal.contains("initial_contracted_fraction = 0.0"));
    // a crystal far longer than the one the model was trained on
    let long = dir.path().join("long.toml");
    std::fs::write(
        &long,
        crystal.replace("stroke_um = 150.0", "stroke_um = 3000.0"),
    )
    .unwrap();
    // and one that starts at the end of that stroke, far from the model's
    let far = dir.path().join("far.toml");
    std::fs::write(
        &far,
        crystal
            .replace("stroke_um = 150.0", "stroke_um = 3000.0")
            .replace(
                "initial_contracted_fraction = 0.0",
                "initial_contracted_fraction = 1.0",
            ),
    )
    .unwrap();
    let bad_start = dir.path().join("bad.toml");
    std::fs::write(&bad_start, START.replace("kp_c = 2.5", "kp_c = -1.0")).unwrap();
    let missing = dir.path().join("missing.toml");
    let s = |p: &Path| p.display().to_string();
    let crystal_flags = ["--crystal", "examples/crystal.toml"];
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--panel".into(), "2".into()], "--panel"),
        (vec!["--repeats".into(), "0".into()], "--repeats"),
        (
            vec!["--resolution-um".into(), "0".into()],
            "--resolution-um",
        ),
        (
            vec!["--resolution-um".into(), "NaN".into()],
            "--resolution-um",
        ),
        (vec!["--width".into(), "0".into()], "--width"),
        (vec!["--width".into(), "1.5".into()], "--width"),
        (vec!["--start".into(), s(&missing)], "--start"),
        (vec!["--start".into(), s(&bad_start)], "kp_c"),
        (vec!["--config".into(), s(&missing)], "--config"),
        (
            vec!["--reference".into(), "pulse:40,200,200".into()],
            "--reference",
        ),
    ];
    let mut all: Vec<(Vec<String>, &str)> = cases
        .into_iter()
        .map(|(extra, needle)| {
            let mut args: Vec<String> = ["model", "check", "--model", model()]
                .iter()
                .chain(&crystal_flags)
                .map(|a| a.to_string())
                .collect();
            args.extend(extra);
            (args, needle)
        })
        .collect();
    let base = |target: [String; 2]| -> Vec<String> {
        let mut v: Vec<String> = ["model", "check", "--model", model()]
            .iter()
            .map(|a| a.to_string())
            .collect();
        v.extend(target);
        v
    };
    all.push((
        vec![
            "model".into(),
            "check".into(),
            "--model".into(),
            s(&missing),
            "--crystal".into(),
            "examples/crystal.toml".into(),
        ],
        "--model",
    ));
    all.push((base(["--crystal".into(), s(&missing)]), "--crystal"));
    all.push((base(["--device".into(), "udp://x".into()]), "--device"));
    // within the long crystal's stroke, outside what the model was trained on
    let mut outside = base(["--crystal".into(), s(&long)]);
    outside.extend(["--reference".into(), "pulse:1500,2500,200".into()]);
    all.push((outside, "--model"));
    for (args, needle) in all {
        let o = twintune().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: must name {needle:?}: {err}"
        );
    }
    // a device whose first reading is far from the model's positions: refused
    // naming --model, and the device fired nothing
    let port = free_port();
    let log = dir.path().join("pulses.log");
    let _sim = rig_sim(&s(&far), port, &log);
    let o = run(&[
        "model",
        "check",
        "--model",
        model(),
        "--device",
        &format!("tcp://127.0.0.1:{port}"),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--model") && err.contains("reads"), "{err}");
    assert!(pulses(&log).is_empty(), "no pulse before the refusal");
}

/// `model train --ensemble 2` is the ensemble `model ensemble` joins from
/// the two seeds' models; `simulate` and `model eval` read it and report
/// the members' mean; bad counts and an ensemble of ensembles exit 2.
#[test]
fn an_ensemble_is_its_members_trained_alone_and_predicts_their_mean() {
    let dir = scratch().join("ensemble");
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("d.csv");
    ok(&run(&[
        "dataset",
        "collect",
        "--crystal",
        "examples/crystal.toml",
        "--samples",
        "600",
        "--out",
        data.to_str().unwrap(),
    ]));
    let train = |extra: &[&str], out: &Path| {
        ok(&run(&[
            &[
                "model",
                "train",
                "--data",
                data.to_str().unwrap(),
                "--epochs",
                "2",
                "--out",
                out.to_str().unwrap(),
            ][..],
            extra,
        ]
        .concat()));
    };
    let (m5, m6, both, joined) = (
        dir.join("m5.json"),
        dir.join("m6.json"),
        dir.join("both.model"),
        dir.join("joined.model"),
    );
    train(&["--seed", "5"], &m5);
    train(&["--seed", "6"], &m6);
    train(&["--seed", "5", "--ensemble", "2"], &both);
    let id = String::from_utf8(
        ok(&run(&[
            "model",
            "ensemble",
            m5.to_str().unwrap(),
            m6.to_str().unwrap(),
            "--out",
            joined.to_str().unwrap(),
        ]))
        .stdout
        .clone(),
    )
    .unwrap();
    let eval_json = |m: &Path| -> Value {
        serde_json::from_slice(
            &ok(&run(&[
                "model",
                "eval",
                "--model",
                m.to_str().unwrap(),
                "--data",
                data.to_str().unwrap(),
                "--json",
            ]))
            .stdout,
        )
        .unwrap()
    };
    let eval = eval_json(&both);
    assert_eq!(eval["members"], 2);
    let sim = |m: &Path| -> Value {
        serde_json::from_slice(
            &ok(&run(&[
                "simulate",
                "--params",
                "examples/params.toml",
                "--model",
                m.to_str().unwrap(),
                "--iterations",
                "200",
                "--json",
            ]))
            .stdout,
        )
        .unwrap()
    };
    let (a, b, e) = (sim(&m5), sim(&m6), sim(&both));
    let want = (a["cost"].as_f64().unwrap() + b["cost"].as_f64().unwrap()) / 2.0;
    let got = e["cost"].as_f64().unwrap();
    assert!(
        (got - want).abs() <= 1e-9 * want,
        "{got} vs the members' mean {want}"
    );
    assert_eq!(e["member_costs"][0], a["cost"]);
    assert_eq!(e["member_costs"][1], b["cost"]);
    assert!(
        a.get("member_costs").is_none(),
        "a lone model has no members"
    );
    // the file holds its training time, so compare what the members do:
    // training seeds 5 and 6 together is joining them
    assert_eq!(sim(&joined)["member_costs"], e["member_costs"]);
    let joined_eval = eval_json(&joined);
    assert_eq!(
        joined_eval["model"].as_str().unwrap(),
        id.trim(),
        "model ensemble prints the id"
    );
    let (d, m5s, bs) = (
        data.to_str().unwrap(),
        m5.to_str().unwrap(),
        both.to_str().unwrap(),
    );
    let train_with = |k| {
        vec![
            "model",
            "train",
            "--data",
            d,
            "--out",
            "x.model",
            "--ensemble",
            k,
        ]
    };
    let join = |a, b| vec!["model", "ensemble", a, b, "--out", "x.model"];
    for (args, needle) in [
        (train_with("0"), "--ensemble"),
        (train_with("17"), "--ensemble"),
        (join(m5s, m5s), "the same model"),
        (join(bs, m5s), "already an ensemble"),
    ] {
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

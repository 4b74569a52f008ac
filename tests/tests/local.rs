//! Cross-process tests of the local commands: the real `twintune` binary
//! (built by `cargo build -p twintune`, as scripts/test.sh does first).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn twintune() -> Command {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("target"));
    let bin = target.join("debug").join("twintune");
    assert!(
        bin.exists(),
        "{} missing: run `cargo build -p twintune` first (scripts/test.sh does)",
        bin.display()
    );
    let mut c = Command::new(bin);
    c.current_dir(repo());
    c
}

fn run(args: &[&str]) -> Output {
    twintune().args(args).output().expect("running twintune")
}

fn json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json on stdout")
}

/// A `twintune rig-sim` on a free port, killed on drop.
struct RigSim {
    child: Child,
    addr: String,
}

impl RigSim {
    fn start(extra: &[&str]) -> RigSim {
        let mut child = twintune()
            .args(["rig-sim", "--listen", "127.0.0.1:0"])
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawning rig-sim");
        // The first stdout line names the bound address; reading it is the wait.
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("reading rig-sim banner");
        let addr = line.trim().rsplit(' ').next().expect("address").to_string();
        assert!(addr.contains(':'), "unexpected banner {line:?}");
        RigSim { child, addr }
    }
}

impl Drop for RigSim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn same_seed_gives_the_same_closed_loop_in_process_and_over_tcp() {
    let sim = RigSim::start(&["--seed", "7", "--crystal", "examples/crystal-b.toml"]);
    let common = [
        "--params",
        "examples/params.toml",
        "--iterations",
        "300",
        "--seed",
        "7",
        "--json",
    ];
    let over_tcp = json(&run(&[
        &["simulate", "--device", &format!("tcp://{}", sim.addr)][..],
        &common[..],
    ]
    .concat()));
    let in_process = json(&run(&[
        &["simulate", "--crystal", "examples/crystal-b.toml"][..],
        &common[..],
    ]
    .concat()));
    for key in [
        "cost",
        "events",
        "iterations",
        "mean_abs_error_um",
        "plateau_end_error_um",
    ] {
        assert_eq!(
            over_tcp[key], in_process[key],
            "{key} differs: tcp {over_tcp} vs in-process {in_process}"
        );
    }
    assert!(over_tcp["events"].as_u64().unwrap() > 0);
}

#[test]
fn simulate_json_and_trace_hold_the_documented_fields() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.csv");
    let out = json(&run(&[
        "simulate",
        "--params",
        "examples/params.toml",
        "--iterations",
        "200",
        "--json",
        "--trace",
        trace.to_str().unwrap(),
    ]));
    for key in [
        "cost",
        "events",
        "iterations",
        "mean_abs_error_um",
        "plateau_end_error_um",
    ] {
        assert!(out[key].is_number(), "{key} missing in {out}");
    }
    assert_eq!(out["iterations"], 200);
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("iteration,reference_um,position_um,u_volts,event")
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 200);
    let events = rows.iter().filter(|r| r.ends_with(",1")).count() as u64;
    assert_eq!(events, out["events"].as_u64().unwrap());
}

#[test]
fn dataset_collect_over_tcp_matches_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let sim = RigSim::start(&["--seed", "3"]);
    let a = dir.path().join("tcp.csv");
    let b = dir.path().join("local.csv");
    let url = format!("tcp://{}", sim.addr);
    let o = run(&[
        "dataset",
        "collect",
        "--device",
        &url,
        "--samples",
        "50",
        "--seed",
        "3",
        "--out",
        a.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&[
        "dataset",
        "collect",
        "--samples",
        "50",
        "--seed",
        "3",
        "--out",
        b.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cols = |p: &Path| -> Vec<(String, String)> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f[0].to_string(), f[1].to_string())
            })
            .collect()
    };
    let (ta, tb) = (cols(&a), cols(&b));
    assert_eq!(ta.len(), 51);
    assert_eq!(ta[0], ("voltage_v".to_string(), "position_um".to_string()));
    assert_eq!(ta, tb, "voltages and positions must agree");
}

#[test]
fn bad_input_exits_2_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let bad_params = dir.path().join("p.toml");
    std::fs::write(&bad_params, "kp_c = 1.0\nki_c = nan\nkp_e = 1\nki_e = 1\neps_c = 1\neps_e = 1\nsigma_c = 0\nsigma_e = 0\n").unwrap();
    let unknown = dir.path().join("u.toml");
    std::fs::write(&unknown, "kp_c = 1.0\nki_c = 1\nkp_e = 1\nki_e = 1\neps_c = 1\neps_e = 1\nsigma_c = 0\nsigma_e = 0\nkd = 3\n").unwrap();
    // [start] and [bounds] of `optimize --config` are the law's parameters
    let all_bounds = "kp_c = [0.0, 10.0]\nki_c = [0.0, 600.0]\nkp_e = [0.0, 10.0]\n\
        ki_e = [0.0, 400.0]\neps_c = [0.0, 5.0]\neps_e = [0.0, 5.0]\n\
        sigma_c = [0.0, 0.5]\nsigma_e = [0.0, 0.5]\n";
    let optimize_config = |name: &str, text: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        vec![
            "optimize".to_string(),
            "--algo".into(),
            "rw".into(),
            "--config".into(),
            path.display().to_string(),
            "--budget".into(),
            "2".into(),
        ]
    };
    let start_unknown = optimize_config(
        "start-unknown.toml",
        "[loop]\nlaw = \"threshold\"\n[start]\nkp_c = 1.0\nkd = 3.0\n",
    );
    let bounds_missing = optimize_config(
        "bounds-missing.toml",
        &format!(
            "[bounds]\n{}",
            all_bounds.replace("eps_e = [0.0, 5.0]\n", "")
        ),
    );
    let bounds_inverted = optimize_config(
        "bounds-inverted.toml",
        &format!(
            "[bounds]\n{}",
            all_bounds.replace("ki_e = [0.0, 400.0]", "ki_e = [400.0, 0.0]")
        ),
    );
    let bounds_outside = optimize_config(
        "bounds-outside.toml",
        &format!(
            "[bounds]\n{}",
            all_bounds.replace("sigma_c = [0.0, 0.5]", "sigma_c = [-0.5, 0.5]")
        ),
    );
    let bad_crystal = dir.path().join("c.toml");
    std::fs::write(
        &bad_crystal,
        std::fs::read_to_string(repo().join("examples/crystal.toml"))
            .unwrap()
            .replace("stroke_um = 150.0", "stroke_um = -150.0"),
    )
    .unwrap();
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            start_unknown,
            "start.kd: the threshold law has no parameter \"kd\"",
        ),
        (bounds_missing, "bounds.eps_e: missing"),
        (bounds_inverted, "bounds.ki_e: min 400 must be below max 0"),
        (bounds_outside, "bounds.sigma_c: min -0.5 must be >= 0"),
        (
            vec![
                "simulate".into(),
                "--params".into(),
                bad_params.display().to_string(),
            ],
            "ki_c",
        ),
        (
            vec![
                "simulate".into(),
                "--params".into(),
                unknown.display().to_string(),
            ],
            "kd",
        ),
        (
            vec![
                "simulate".into(),
                "--params".into(),
                "examples/params.toml".into(),
                "--crystal".into(),
                bad_crystal.display().to_string(),
            ],
            "stroke_um",
        ),
        (
            vec![
                "simulate".into(),
                "--params".into(),
                "examples/params.toml".into(),
                "--reference".into(),
                "pulse:40,900,200".into(),
            ],
            "outside the stroke",
        ),
        (
            vec![
                "simulate".into(),
                "--params".into(),
                "examples/params.toml".into(),
                "--device".into(),
                "udp://x".into(),
            ],
            "udp://x",
        ),
        (
            vec![
                "dataset".into(),
                "collect".into(),
                "--samples".into(),
                "0".into(),
                "--out".into(),
                "x.csv".into(),
            ],
            "--samples",
        ),
        (
            vec![
                "dataset".into(),
                "collect".into(),
                "--samples".into(),
                "5".into(),
                "--design".into(),
                "sobol".into(),
                "--out".into(),
                "x.csv".into(),
            ],
            "--design",
        ),
        (
            vec![
                "model".into(),
                "train".into(),
                "--data".into(),
                "x.csv".into(),
                "--gate".into(),
                "--dead-zone-um=-1".into(),
                "--out".into(),
                "m.twsm".into(),
            ],
            "--dead-zone-um",
        ),
        (
            vec![
                "model".into(),
                "train".into(),
                "--data".into(),
                "x.csv".into(),
                "--relays".into(),
                "33".into(),
                "--out".into(),
                "m.twsm".into(),
            ],
            "--relays",
        ),
    ];
    // Bad rig-phase settings of `tune` are refused before anything runs
    // (no device is opened: the in-process crystal is never built).
    let tune_config = std::fs::read_to_string(repo().join("examples/tune.toml")).unwrap();
    let mut cases = cases;
    for (line, bad, field) in [
        (
            "method = \"sim_to_real\"",
            "method = \"hill_climb\"",
            "rig.refine.method",
        ),
        (
            "prune_margin = 0.25",
            "prune_margin = -0.5",
            "rig.refine.prune_margin",
        ),
        ("repeats = 3", "repeats = 0", "rig.confirm.repeats"),
        (
            "repeats = 3\n",
            "repeats = 3\nmax_repeats = 2\n",
            "rig.confirm.max_repeats",
        ),
        (
            "separation = 1.0",
            "separation = -1.0",
            "rig.confirm.separation",
        ),
        // serde's message quotes the line, which names the field
        (
            "design = \"rests\"",
            "design = \"sobol\"",
            "design = \"sobol\"",
        ),
        ("panel = 0", "panel = 2", "rig.model_check.panel"),
        ("relays = 0", "relays = 33", "rig.train.relays"),
        ("twin = \"preisach\"", "twin = \"lstm\"", "rig.train.twin"),
        ("gate = false", "gate = true", "rig.train.twin"),
        // the trials alone plan 16,400 rig iterations at most
        (
            "# max_iterations = 18000",
            "max_iterations = 16000",
            "rig.max_iterations",
        ),
    ] {
        assert!(tune_config.contains(line), "examples/tune.toml has {line}");
        let text = tune_config.replace(line, bad);
        let f = dir.path().join(format!("{}.toml", field.replace('.', "_")));
        std::fs::write(&f, text).unwrap();
        cases.push((
            vec![
                "tune".into(),
                "--config".into(),
                f.display().to_string(),
                "--out".into(),
                dir.path().join("out").display().to_string(),
            ],
            field,
        ));
    }
    for (args, needle) in cases {
        let o = twintune().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: error must name {needle:?}: {err}"
        );
    }
}

/// `optimize --algo rw`: pruned runs leave every chain's walk as it was.
#[test]
fn optimize_with_pruned_runs_walks_as_without_them() {
    let dir = tempfile::tempdir().unwrap();
    let walk = |prune: bool| {
        let tag = if prune { "on" } else { "off" };
        let cfg = dir.path().join(format!("{tag}.toml"));
        std::fs::write(
            &cfg,
            format!("iterations = 300\n[random_walk]\nbudget = 60\nprune = {prune}\n"),
        )
        .unwrap();
        let history = dir.path().join(format!("{tag}.csv"));
        let out = json(&run(&[
            "optimize",
            "--crystal",
            "examples/crystal.toml",
            "--algo",
            "rw",
            "--chains",
            "3",
            "--config",
            cfg.to_str().unwrap(),
            "--json",
            "--history",
            history.to_str().unwrap(),
        ]));
        let rows: Vec<Vec<String>> = std::fs::read_to_string(&history)
            .unwrap()
            .lines()
            .map(|l| l.split(',').map(String::from).collect())
            .collect();
        (out, rows)
    };
    let (off, rows_off) = walk(false);
    let (on, rows_on) = walk(true);
    assert_eq!(off["pruned_evaluations"], 0);
    let pruned = on["pruned_evaluations"].as_u64().unwrap();
    assert!(pruned > 60, "most of 180 proposals stop early: {pruned}");
    for key in ["best_cost", "best_params", "evaluations", "initial_cost"] {
        assert_eq!(on[key], off[key], "{key}");
    }
    assert_eq!(rows_on[0][4], "pruned");
    assert_eq!(rows_on.len(), rows_off.len());
    let marked = rows_on.iter().skip(1).filter(|r| r[4] == "1").count();
    assert_eq!(marked as u64, pruned);
    // the same evaluations, chains, best-so-far curves and parameters; only
    // a pruned run's own cost is partial, never above its whole cost
    for (a, b) in rows_on.iter().zip(&rows_off).skip(1) {
        let skip_cost = |r: &[String]| [&r[..2], &r[3..4], &r[5..]].concat();
        assert_eq!(skip_cost(a), skip_cost(b));
        let (part, whole): (f64, f64) = (a[2].parse().unwrap(), b[2].parse().unwrap());
        assert!(part <= whole, "{part} > {whole}");
    }
}

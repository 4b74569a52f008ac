//! The nemesis's short form: two seeded schedules of overlapping faults over
//! the whole cluster, checked by history (RELIABILITY.md, "Faults at
//! random"; `scripts/nemesis.sh` runs the long form). Needs
//! `cargo build -p twintune`.

use twintune_tests::nemesis::{self, Options, check::Kind, schedule::FaultKind};

/// What must hold: on both schedules every campaign ends done, every
/// evaluation is applied exactly once and the simulation-only result equals
/// the undisturbed run's, no trial runs twice, no pulse lands late or beyond
/// the rig's limit, no acknowledged write is lost and no two coordinators
/// dispatch at once.
#[test]
fn two_seeded_schedules_of_overlapping_faults_lose_nothing_and_repeat_nothing() {
    // Under the target directory: a failed schedule's logs stay for replay.
    let out = twintune_tests::workspace_file("target/nemesis-suite");
    let opts = Options {
        // Fixed seeds: the suite replays the same two schedules every run.
        seed: 11,
        schedules: 2,
        minutes: None,
        kinds: FaultKind::ALL.to_vec(),
        window_ms: 20_000,
        min_faults: 8,
        out,
        keep: false,
        mutant: None,
    };
    let summary = nemesis::run(&opts, |l| eprintln!("{l}")).expect("the nemesis runs");
    eprintln!("{}", summary.line());
    assert_eq!(summary.schedules, 2);
    assert!(summary.faults >= 16, "{} faults landed", summary.faults);
    assert!(
        summary.failed.is_empty(),
        "{}\nfirst: {:?}",
        summary.line(),
        summary.failed
    );
    assert_eq!(summary.count(Kind::EvaluationLost), 0);
}

/// Bad input exits 2 naming the flag, before any process starts.
#[test]
fn a_zero_schedule_count_a_negative_duration_or_an_unknown_fault_exits_2_naming_the_flag() {
    let out = twintune_tests::workspace_file("target/nemesis-bad-input");
    for (args, flag) in [
        (&["--schedules", "0"][..], "--schedules"),
        (&["--minutes", "-1"][..], "--minutes"),
        (&["--minutes", "soon"][..], "--minutes"),
        (&["--faults", "kill-worker,flood"][..], "--faults"),
        (&["--mutant", "nothing"][..], "--mutant"),
    ] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_nemesis"))
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(flag), "{args:?} must name {flag}: {err}");
        if flag == "--faults" {
            assert!(err.contains("\"flood\""), "names the unknown fault: {err}");
        }
    }
    assert!(!out.join("calm").exists(), "nothing ran");
}

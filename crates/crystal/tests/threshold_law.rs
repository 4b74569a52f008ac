//! The threshold law on every shipped crystal: read back from the trace, no
//! fired pulse is one the crystal's history already showed cannot move it.

use std::path::Path;
use twintune_control::robust::{check_seed, random_reference};
use twintune_control::{
    ControllerParams, LawKind, LoopConfig, Reference, ReferenceSpec, TraceRow, dead_zone,
    run_closed_loop_traced,
};
use twintune_crystal::{CrystalBatch, CrystalParams};

fn crystals() -> Vec<CrystalParams> {
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
    [
        "crystal.toml",
        "crystal-b.toml",
        "heldout/c1.toml",
        "heldout/c2.toml",
    ]
    .into_iter()
    .chain(["heldout/c3.toml", "heldout/c4.toml", "heldout/c5.toml"])
    .map(|f| CrystalParams::load(&examples.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")))
    .collect()
}

/// Fired pulses at or below the largest pulse of their direction that moved
/// the reading less than `still_um` that way since the crystal last moved
/// the other way (judged, as the law judges, by the next reading), other
/// than the safety limit itself.
fn repeats_of_what_moved_nothing(trace: &[TraceRow], still_um: f64, vmax: f64) -> usize {
    let mut floor = [0.0f64; 2];
    let mut repeats = 0;
    for w in trace.windows(2) {
        let (now, next) = (&w[0], &w[1]);
        if !now.event {
            continue;
        }
        let d = usize::from(now.u_volts <= 0.0);
        let v = now.u_volts.abs();
        if v <= floor[d] && v < vmax {
            repeats += 1;
        }
        let moved = next.position_um - now.position_um;
        let along = if d == 0 { moved } else { -moved };
        if along >= still_um {
            floor[1 - d] = 0.0;
        } else {
            floor[d] = floor[d].max(v);
        }
    }
    repeats
}

#[test]
fn the_threshold_law_never_repeats_a_pulse_that_moved_nothing() {
    let paper = Reference::build(&ReferenceSpec::paper(), 600).unwrap();
    let random = Reference::build(&random_reference(&paper, check_seed(7)), 600).unwrap();
    let p = ControllerParams::paper_simulated();
    let (mut paper_repeats, mut paper_dead, mut threshold_dead) = (0, 0.0, 0.0);
    for cp in crystals() {
        for r in [&paper, &random] {
            let by_law = |kind: LawKind| {
                let mut cfg = LoopConfig::default();
                cfg.law.kind = kind;
                let mut plant = CrystalBatch::new(&cp, 3, 1);
                let (_, trace) =
                    run_closed_loop_traced(&mut plant, std::slice::from_ref(&p), r, &cfg, 0)
                        .unwrap();
                let repeats =
                    repeats_of_what_moved_nothing(&trace, cfg.law.still_um, cfg.law.vmax_volts);
                let share = dead_zone(&trace, cfg.law.still_um).share().unwrap_or(0.0);
                (repeats, share)
            };
            let (repeats, share) = by_law(LawKind::Threshold);
            assert_eq!(
                repeats, 0,
                "{}: the threshold law fired what moved nothing",
                cp.name
            );
            threshold_dead += share;
            let (repeats, share) = by_law(LawKind::Paper);
            paper_repeats += repeats;
            paper_dead += share;
        }
    }
    // the check can fail: the paper's law does repeat such pulses
    assert!(paper_repeats > 0);
    assert!(
        threshold_dead < paper_dead,
        "summed dead-zone shares: threshold {threshold_dead:.2}, paper {paper_dead:.2}"
    );
}

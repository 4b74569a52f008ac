//! Unit tests of `crystal.rs`, beside it so the module reads as the code.

use super::*;
use crate::CONTROL_ITERATION_MS;

fn crystal() -> Crystal {
    Crystal::new(&CrystalParams::default_crystal(), 1)
}

/// A crystal without sensor noise, jitter or ageing, for exact shapes.
fn quiet() -> Crystal {
    let mut p = CrystalParams::default_crystal();
    p.pulse.jitter_fraction = 0.0;
    p.sensor.noise_sd_um = 0.0;
    p.ageing.pin_probability_per_v2 = 0.0;
    Crystal::new(&p, 1)
}

/// Fires `volts` and waits one control iteration.
fn pulse(c: &mut Crystal, volts: f64) -> f64 {
    c.fire(volts).unwrap();
    c.wait_ms(CONTROL_ITERATION_MS);
    c.true_position_um()
}

fn pulses(c: &mut Crystal, volts: f64, n: usize) -> f64 {
    for _ in 0..n {
        pulse(c, volts);
    }
    c.true_position_um()
}

#[test]
fn set_and_forget_position_holds_without_pulses() {
    let mut c = quiet();
    let y = pulses(&mut c, 220.0, 3);
    assert!(y > 10.0);
    c.wait_ms(3_600_000);
    assert_eq!(c.true_position_um(), y);
    // once cooled, the reading equals the held position
    assert!((c.measure() - y).abs() <= c.params().sensor.resolution_um);
}

#[test]
fn contraction_raises_and_expansion_lowers_the_position() {
    let mut c = quiet();
    let y0 = c.true_position_um();
    let y1 = pulse(&mut c, 250.0);
    assert!(y1 > y0 + 10.0, "{y0} -> {y1}");
    let y2 = pulse(&mut c, -350.0);
    assert!(y2 < y1 - 10.0, "{y1} -> {y2}");
}

#[test]
fn expansion_needs_higher_voltage_than_contraction() {
    // same |V|, saturated: contraction from fully expanded moves more than
    // expansion from fully contracted
    for v in [200.0, 250.0, 300.0] {
        let mut up = quiet();
        let gained = pulses(&mut up, v, 30);
        let mut p = up.params().clone();
        p.initial_contracted_fraction = 1.0;
        let mut down = Crystal::new(&p, 1);
        let lost = p.stroke_um - pulses(&mut down, -v, 30);
        assert!(
            gained > lost + 10.0,
            "at {v} V: contraction {gained}, expansion {lost}"
        );
    }
}

#[test]
fn hysteresis_same_voltage_from_below_and_above_differs() {
    let mut c = quiet();
    // from below: contract at 200 V
    let from_below = pulses(&mut c, 200.0, 20);
    // go above, then return to the same command
    pulses(&mut c, 320.0, 20);
    let from_above = pulses(&mut c, 200.0, 20);
    assert!(
        from_above > from_below + 20.0,
        "below {from_below}, above {from_above}"
    );
    // and on the way down: a moderate expansion barely undoes a contraction
    let after_small_expansion = pulses(&mut c, -150.0, 20);
    assert!(from_above - after_small_expansion < 0.3 * (from_above - from_below));
}

#[test]
fn return_point_memory_after_a_minor_loop() {
    let mut c = quiet();
    pulses(&mut c, -400.0, 30);
    let reversal = pulses(&mut c, 260.0, 40);
    let inside = pulses(&mut c, -280.0, 40);
    assert!(
        reversal - inside > 15.0,
        "minor loop too small: {reversal} -> {inside}"
    );
    let back = pulses(&mut c, 260.0, 40);
    assert!(
        (back - reversal).abs() < 0.02 * (reversal - inside),
        "reversal {reversal}, inside {inside}, back {back}"
    );
}

#[test]
fn non_saturation_repeated_pulses_add_less_each_time() {
    let mut c = quiet();
    let mut last = c.true_position_um();
    let mut last_inc = f64::INFINITY;
    for k in 0..8 {
        let y = pulse(&mut c, 210.0);
        let inc = y - last;
        assert!(inc > 0.0, "pulse {k}: no increase");
        assert!(
            inc < last_inc,
            "pulse {k}: increment {inc} not below {last_inc}"
        );
        last = y;
        last_inc = inc;
    }
    // the second pulse still adds a visible amount (not a relay model)
    let mut d = quiet();
    let first = pulse(&mut d, 210.0);
    let second = pulse(&mut d, 210.0) - first;
    assert!(second > 0.1 * first, "first {first}, second {second}");
    // and it does saturate
    let sat = pulses(&mut d, 210.0, 200);
    let more = pulse(&mut d, 210.0) - sat;
    assert!(more < 1e-3, "{more}");
}

#[test]
fn fig3_saturated_deformation_grows_with_voltage_in_both_directions() {
    // each voltage repeated to saturation on a fresh crystal, as in Fig. 3
    let mut last_c = -1.0;
    let mut last_e = -1.0;
    let full = CrystalParams::default_crystal().stroke_um;
    for v in [80.0, 140.0, 200.0, 260.0, 320.0, 380.0] {
        let c = pulses(&mut quiet(), v, 40);
        let mut p = quiet().params().clone();
        p.initial_contracted_fraction = 1.0;
        let e = full - pulses(&mut Crystal::new(&p, 1), -v, 40);
        assert!(
            c > last_c && e >= last_e,
            "at {v} V: contraction {c}, expansion {e}"
        );
        last_c = c;
        last_e = e;
    }
    // the whole stroke is within the power system's range
    assert!(
        last_c > 0.97 * full && last_e > 0.9 * full,
        "{last_c} {last_e}"
    );
}

#[test]
fn sub_threshold_pulses_move_almost_nothing() {
    let mut c = quiet();
    // fresh crystal: below every contraction threshold
    let y = pulses(&mut c, 50.0, 10);
    assert!(y.abs() < 0.01, "{y}");
    // below the thresholds of the current state: after saturating at 260 V,
    // 150 V pulses only reach domains that are already contracted
    let held = pulses(&mut c, 260.0, 40);
    let after = pulses(&mut c, 150.0, 10);
    assert!((after - held).abs() < 0.05, "{held} -> {after}");
    // same for an expansion weaker than every expansion threshold
    let after_e = pulses(&mut c, -80.0, 10);
    assert!((after_e - held).abs() < 0.05, "{held} -> {after_e}");
}

#[test]
fn sensor_noise_and_resolution_readings_are_quantised_and_vary() {
    let mut c = crystal();
    pulses(&mut c, 230.0, 5);
    c.wait_ms(3_600_000);
    let res = c.params().sensor.resolution_um;
    let readings: Vec<f64> = (0..200).map(|_| c.measure()).collect();
    for r in &readings {
        let steps = r / res;
        assert!(
            (steps - steps.round()).abs() < 1e-6,
            "{r} not a multiple of {res}"
        );
    }
    let distinct = {
        let mut v: Vec<i64> = readings.iter().map(|r| (r / res).round() as i64).collect();
        v.sort();
        v.dedup();
        v.len()
    };
    assert!(
        distinct >= 3,
        "readings do not vary: {distinct} distinct values"
    );
    let mean = readings.iter().sum::<f64>() / readings.len() as f64;
    let sd =
        (readings.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / readings.len() as f64).sqrt();
    assert!((mean - c.true_position_um()).abs() < 0.05, "mean {mean}");
    let want = c.params().sensor.noise_sd_um;
    assert!(
        sd > 0.5 * want && sd < 2.0 * want,
        "sd {sd}, configured {want}"
    );
}

#[test]
fn thermal_shift_follows_heating_and_cooling() {
    let mut p = CrystalParams::default_crystal();
    p.sensor.noise_sd_um = 0.0;
    let mut c = Crystal::new(&p, 3);
    let amb = p.thermal.ambient_c;
    // strong pulses that move nothing more once saturated: only heat remains
    pulses(&mut c, -400.0, 10);
    c.wait_ms(3_600_000);
    let cold = c.measure();
    let y = c.true_position_um();
    for _ in 0..5 {
        c.fire(-400.0).unwrap();
        c.wait_ms(p.min_interval_ms);
    }
    let dt = c.temperature_c() - amb;
    let expect_dt = 5.0 * p.thermal.heating_k_per_v2 * 400.0 * 400.0;
    assert!(
        dt > 0.5 * expect_dt && dt < 1.1 * expect_dt,
        "dT {dt}, about {expect_dt}"
    );
    let hot = c.measure();
    let shift = p.thermal.shift_um_per_k * dt;
    assert!(shift.abs() > 1.0, "shift too small to test: {shift}");
    let moved = c.true_position_um() - y;
    assert!(
        (hot - cold - moved - shift).abs() <= 2.0 * p.sensor.resolution_um,
        "cold {cold}, hot {hot}, expected shift {shift}"
    );
    // the fan brings it back
    c.wait_ms((10.0 * 1000.0 * p.thermal.cooling_tau_s) as u64);
    assert!((c.temperature_c() - amb).abs() < 1e-3 * dt.max(1.0));
    assert!((c.measure() - c.true_position_um()).abs() <= p.sensor.resolution_um);
}

#[test]
fn cooling_is_first_order_and_split_waits_agree() {
    let mut a = quiet();
    a.fire(400.0).unwrap();
    let mut b = a.clone();
    let t0 = a.temperature_c() - a.params().thermal.ambient_c;
    let tau_ms = 1000.0 * a.params().thermal.cooling_tau_s;
    a.wait_ms(tau_ms as u64);
    for _ in 0..10 {
        b.wait_ms(tau_ms as u64 / 10);
    }
    let amb = a.params().thermal.ambient_c;
    assert!(((a.temperature_c() - amb) / t0 - (-1.0f64).exp()).abs() < 1e-3);
    assert!((a.temperature_c() - b.temperature_c()).abs() < 1e-9);
}

#[test]
fn ageing_shrinks_the_stroke() {
    let mut p = CrystalParams::default_crystal();
    p.pulse.jitter_fraction = 0.0;
    p.sensor.noise_sd_um = 0.0;
    // strong ageing so a test sees months of micro-fractures in 400 pulses
    p.ageing.pin_probability_per_v2 = 1.0e-6;
    // measured on a copy that does not age during the measurement itself
    let stroke = |c: &mut Crystal| {
        let mut probe = c.clone();
        probe.params.ageing.pin_probability_per_v2 = 0.0;
        let lo = pulses(&mut probe, -400.0, 30);
        let hi = pulses(&mut probe, 400.0, 30);
        hi - lo
    };
    let mut fresh = Crystal::new(&p, 5);
    let mut aged = fresh.clone();
    let before = stroke(&mut fresh);
    for k in 0..400 {
        pulse(&mut aged, if k % 2 == 0 { 380.0 } else { -380.0 });
    }
    assert!(aged.pinned_domains() > 0);
    let after = stroke(&mut aged);
    assert!(after < before - 5.0, "stroke {before} -> {after}");
    assert!(aged.movable_stroke_um() < p.stroke_um);
    // without ageing the same history leaves the stroke as it was
    p.ageing.pin_probability_per_v2 = 0.0;
    let mut ageless = Crystal::new(&p, 5);
    for k in 0..400 {
        pulse(&mut ageless, if k % 2 == 0 { 380.0 } else { -380.0 });
    }
    // (a little residue of the history stays in the highest thresholds)
    let ageless_stroke = stroke(&mut ageless);
    assert!(
        (ageless_stroke - before).abs() < 0.02 * before,
        "{before} -> {ageless_stroke}"
    );
}

#[test]
fn default_crystal_ages_slowly() {
    // the paper rebuilds the model every 6 months: one data collection of
    // 13,000 random pulses must not wreck the crystal
    let mut c = crystal();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..13_000 {
        c.fire(rng.random_range(-400.0..400.0)).unwrap();
        c.wait_ms(CONTROL_ITERATION_MS);
    }
    let lost = 1.0 - c.movable_stroke_um() / c.params().stroke_um;
    assert!(lost > 0.0 && lost < 0.15, "lost {lost} of the stroke");
}

#[test]
fn capacitor_jitter_varies_the_effect_of_equal_pulses() {
    let p = CrystalParams::default_crystal();
    let moved = |seed: u64| {
        let mut c = Crystal::new(&p, seed);
        pulse(&mut c, 200.0)
    };
    let ys: Vec<f64> = (0..20).map(moved).collect();
    let mean = ys.iter().sum::<f64>() / 20.0;
    let spread = ys.iter().map(|y| (y - mean).abs()).fold(0.0, f64::max);
    assert!(spread > 0.01, "no jitter: {ys:?}");
    // about 1 % on the amplitude, not a different pulse
    assert!(spread < 0.2 * mean, "jitter too large: {ys:?}");
    let mut q = p.clone();
    q.pulse.jitter_fraction = 0.0;
    let a = pulse(&mut Crystal::new(&q, 1), 200.0);
    let b = pulse(&mut Crystal::new(&q, 2), 200.0);
    assert_eq!(a, b);
}

#[test]
fn clock_and_min_interval_refuse_early_pulses() {
    let mut c = crystal();
    assert_eq!(c.now_ms(), 0);
    c.fire(100.0).unwrap();
    c.wait_ms(499);
    assert_eq!(
        c.fire(100.0),
        Err(FireError::Busy {
            since_last_ms: 499,
            min_interval_ms: 500
        })
    );
    assert_eq!(c.pulses_fired(), 1);
    assert_eq!(c.ready_in_ms(), 1);
    c.wait_ms(1);
    assert_eq!(c.now_ms(), 500);
    c.fire(100.0).unwrap();
    assert_eq!(c.pulses_fired(), 2);
}

#[test]
fn limit_refuses_out_of_range_and_non_finite_pulses_without_effect() {
    let mut c = crystal();
    let before = c.clone();
    for v in [400.5, -401.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(c.fire(v), Err(FireError::Limit { .. })), "{v}");
    }
    assert_eq!(c.pulses_fired(), 0);
    assert_eq!(c.temperature_c(), before.temperature_c());
    // no RNG was consumed: the next pulse matches an untouched crystal's
    let mut d = before;
    c.fire(300.0).unwrap();
    d.fire(300.0).unwrap();
    assert_eq!(c.true_position_um(), d.true_position_um());
    assert_eq!(c.measure(), d.measure());
    c.wait_ms(500);
    assert!(c.fire(-400.0).is_ok());
}

#[test]
fn seed_reproducibility_same_seed_same_run_other_seed_other_noise() {
    let run = |seed: u64| {
        let mut c = Crystal::new(&CrystalParams::default_crystal(), seed);
        let mut out = Vec::new();
        for k in 0..50 {
            let v = if k % 3 == 0 { -330.0 } else { 240.0 };
            c.fire(v).unwrap();
            c.wait_ms(CONTROL_ITERATION_MS);
            out.push(c.measure());
        }
        out
    };
    assert_eq!(run(11), run(11));
    assert_ne!(run(11), run(12));
}

#[test]
fn domain_seed_fixes_the_crystal_independently_of_the_run_seed() {
    let p = CrystalParams::default_crystal();
    let a = Crystal::new(&p, 1);
    let b = Crystal::new(&p, 2);
    assert_eq!(a.domains.a, b.domains.a);
    assert_eq!(a.device_id(), b.device_id());
    let mut q = p.clone();
    q.domain_seed += 1;
    let c = Crystal::new(&q, 1);
    assert_ne!(a.domains.a, c.domains.a);
    assert_ne!(a.device_id(), c.device_id());
}

#[test]
fn extra_readings_do_not_change_the_physics() {
    let mut a = crystal();
    let mut b = crystal();
    for k in 0..20 {
        let v = if k % 2 == 0 { 250.0 } else { -300.0 };
        a.fire(v).unwrap();
        b.fire(v).unwrap();
        for _ in 0..5 {
            b.measure();
        }
        a.wait_ms(3000);
        b.wait_ms(3000);
    }
    assert_eq!(a.true_position_um(), b.true_position_um());
}

#[test]
fn initial_fraction_sets_the_start_position() {
    let mut p = CrystalParams::default_crystal();
    assert_eq!(Crystal::new(&p, 1).true_position_um(), 0.0);
    p.initial_contracted_fraction = 0.4;
    let y = Crystal::new(&p, 1).true_position_um();
    assert!((y - 0.4 * p.stroke_um).abs() < 1e-9, "{y}");
}

#[test]
fn device_id_is_one_token_naming_the_crystal() {
    let id = crystal().device_id();
    assert!(id.starts_with("sim-default-"), "{id}");
    assert!(!id.contains(char::is_whitespace));
    assert_eq!(id.len(), "sim-default-".len() + 16);
}

#[test]
fn paper_reference_40_and_100_um_reachable_open_loop() {
    for p in [
        CrystalParams::default_crystal(),
        CrystalParams::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/crystal-b.toml"),
        )
        .unwrap(),
    ] {
        let mut c = Crystal::new(&p, 7);
        for target in [40.0, 100.0, 40.0, 100.0] {
            let y = staircase(&mut c, target);
            assert!(
                (y - target).abs() < 1.0,
                "{}: aimed at {target}, got {y}",
                p.name
            );
        }
    }
}

#[test]
fn ready_time_does_not_overflow_on_a_late_clock() {
    // fuzz (crystal_file): a long interval fired late overflowed
    // last + min_interval in ready_in_ms
    let mut p = CrystalParams::default_crystal();
    p.min_interval_ms = 1_000_000_000;
    let mut c = Crystal::new(&p, 1);
    c.wait_ms(u64::MAX - 10);
    c.fire(100.0).unwrap();
    assert_eq!(c.ready_in_ms(), 1_000_000_000);
    assert!(matches!(c.fire(100.0), Err(FireError::Busy { .. })));
    c.wait_ms(5);
    assert_eq!(c.ready_in_ms(), 1_000_000_000 - 5);
}

#[test]
fn largest_allowed_magnitudes_keep_every_reading_finite() {
    let mut p = CrystalParams::default_crystal();
    let m = crate::MAX_MAGNITUDE;
    p.stroke_um = m;
    p.vmax_volts = m;
    p.min_interval_ms = 1;
    p.contraction.threshold_max_volts = m;
    p.expansion.threshold_max_volts = m;
    p.contraction.kappa_volts = m;
    p.pulse.jitter_fraction = 0.2;
    p.thermal.ambient_c = -m;
    p.thermal.heating_k_per_v2 = m;
    p.thermal.cooling_tau_s = m;
    p.thermal.shift_um_per_k = -m;
    p.sensor.noise_sd_um = m;
    p.sensor.resolution_um = crate::MIN_RESOLUTION_UM;
    p.ageing.pin_probability_per_v2 = m;
    let mut c = Crystal::new(&p, 3);
    for k in 0..2000 {
        c.fire(if k % 3 == 0 { -m } else { m }).unwrap();
        c.wait_ms(1);
        let y = c.measure();
        assert!(y.is_finite(), "pulse {k}: reading {y}");
        assert!(c.temperature_c().is_finite(), "pulse {k}");
        assert!(c.true_position_um().is_finite(), "pulse {k}");
    }
}

/// Open-loop staircase: repeat a pulse until it stops moving the reading
/// (non-saturation), then 1 V more; stop at the first reading past the
/// target.
fn staircase(c: &mut Crystal, target: f64) -> f64 {
    let up = target > c.measure();
    let mut v: f64 = 40.0;
    let mut last = c.measure();
    for _ in 0..5000 {
        let y = c.measure();
        if (up && y >= target - 0.4) || (!up && y <= target + 0.4) {
            return y;
        }
        c.fire(if up { v } else { -v }).unwrap();
        c.wait_ms(CONTROL_ITERATION_MS);
        let moved = (c.measure() - last).abs();
        last = c.measure();
        if moved < 0.3 {
            v = (v + 1.0).min(c.vmax());
        }
    }
    c.measure()
}

//! Unit tests of `bo.rs`, beside it so the module reads as the code.

use super::*;

fn bounds(dim: usize) -> Bounds {
    Bounds::new(vec![0.0; dim], vec![1.0; dim], &[]).unwrap()
}

/// A 1-D run whose region is all of [0, 1], so raw = normalised.
fn unit_bo() -> Bo {
    let cfg = BoConfig {
        width: 1.0,
        ..Default::default()
    };
    Bo::new(cfg, bounds(1), vec![0.5], 1).unwrap()
}

#[test]
fn erfc_matches_known_values() {
    // erfc(0) = 1, erfc(1) = 0.157299207..., erfc(-1) = 1.842700792...
    for (x, want) in [
        (0.0, 1.0),
        (1.0, 0.157_299_207_050_285),
        (-1.0, 1.842_700_792_949_715),
        (3.0, 2.209_049_699_858_544e-5),
    ] {
        let got = erfc(x);
        assert!(((got - want) / want).abs() < 2e-7, "erfc({x}) = {got}");
    }
}

#[test]
fn expected_improvement_is_positive_and_grows_with_spread() {
    assert!(expected_improvement(0.0, 1.0, 0.0) == 0.0);
    assert!(expected_improvement(1.0, 0.0, 0.0) == 1.0);
    let narrow = expected_improvement(0.0, 0.5, 0.1);
    let wide = expected_improvement(0.0, 0.5, 1.0);
    assert!(narrow > 0.0 && wide > narrow, "{narrow} {wide}");
    // at the incumbent: sd * pdf(0)
    let at = expected_improvement(0.0, 0.0, 1.0);
    assert!((at - 1.0 / std::f64::consts::TAU.sqrt()).abs() < 1e-7);
}

#[test]
fn cholesky_solves_a_positive_definite_system() {
    let a0 = [4.0, 2.0, 0.4, 2.0, 5.0, 1.0, 0.4, 1.0, 3.0];
    let mut a = a0;
    assert!(cholesky(&mut a, 3));
    let b = [1.0, -2.0, 0.5];
    let mut x = b;
    forward(&a, 3, &mut x);
    backward(&a, 3, &mut x);
    for i in 0..3 {
        let ax: f64 = (0..3).map(|j| a0[i * 3 + j] * x[j]).sum();
        assert!((ax - b[i]).abs() < 1e-12, "row {i}: {ax} vs {}", b[i]);
    }
    let mut singular = [1.0, 1.0, 1.0, 1.0];
    assert!(!cholesky(&mut singular, 2));
}

#[test]
fn gp_fits_a_smooth_function_and_picks_a_small_noise_share() {
    // noise-free log costs: the fit must interpolate closely and put
    // little of the variance into noise
    let f = |x: f64| (3.0 * x).sin();
    let z: Vec<Vec<f64>> = (0..12).map(|i| vec![i as f64 / 11.0]).collect();
    let y: Vec<f64> = z.iter().map(|p| f(p[0])).collect();
    let gp = Gp::fit(z, &y);
    assert_eq!(gp.noise_fraction, NOISE_FRACTIONS[0]);
    for x in [0.05, 0.33, 0.71] {
        let (m, v) = gp.predict(&[x]);
        assert!((m - f(x)).abs() < 0.05, "x {x}: {m} vs {}", f(x));
        assert!(v >= 0.0);
    }
}

#[test]
fn gp_puts_pure_noise_into_the_noise_term() {
    // alternating values at neighbouring points: no smooth function
    // explains them, so the noise share must be the largest
    let z: Vec<Vec<f64>> = (0..16).map(|i| vec![i as f64 / 15.0]).collect();
    let y: Vec<f64> = (0..16)
        .map(|i| if i % 2 == 0 { 0.1 } else { -0.1 })
        .collect();
    let gp = Gp::fit(z, &y);
    assert_eq!(gp.noise_fraction, NOISE_FRACTIONS[3]);
}

#[test]
fn best_is_the_lowest_posterior_mean_not_the_luckiest_trial() {
    // A (x = 0.1) is reliably good, B (x = 0.9) worse but had one lucky
    // draw, the lowest observed cost. best() must be A, with a cost
    // estimate near A's typical cost.
    let mut bo = unit_bo();
    for ln_cost in [0.15, 0.25, 0.18, 0.22] {
        bo.observations.push((vec![0.1], f64::exp(ln_cost)));
    }
    for ln_cost in [-0.1, 0.6, 0.5, 0.55] {
        bo.observations.push((vec![0.9], f64::exp(ln_cost)));
    }
    let lowest_observed = bo
        .observations
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert_eq!(lowest_observed.0, vec![0.9]);
    let (p, cost) = bo.best().unwrap();
    assert_eq!(p, vec![0.1]);
    assert!((cost.ln() - 0.2).abs() < 0.1, "estimate {cost}");
    let ranking = bo.posterior_ranking();
    assert_eq!(ranking.len(), 8);
    assert!(ranking[..4].iter().all(|r| r.0 == vec![0.1]));
    assert!(ranking.windows(2).all(|w| w[0].1 <= w[1].1));
}

#[test]
fn best_uses_the_lowest_observed_cost_below_three_observations() {
    let mut bo = unit_bo();
    assert_eq!(bo.best(), None);
    bo.observations.push((vec![0.2], 3.0));
    bo.observations.push((vec![0.7], 2.0));
    assert_eq!(bo.best(), Some((vec![0.7], 2.0)));
}

#[test]
fn first_step_is_the_start_then_the_design_then_the_model() {
    let b = Bounds::new(vec![-1.0; 3], vec![1.0; 3], &[]).unwrap();
    let start = vec![0.95, 0.0, -0.5];
    let mut bo = Bo::new(BoConfig::default(), b, start.clone(), 3).unwrap();
    let region = bo.region();
    // clipped at the upper bound on the first parameter
    assert_eq!(region.lo, vec![0.75, -0.2, -0.7]);
    assert_eq!(region.hi, vec![1.0, 0.2, -0.3]);
    let c = bo.ask();
    assert_eq!(c.len(), 1);
    assert_eq!(c[0].params, start);
    assert_eq!(c[0].id, CandidateId { step: 0, index: 0 });
    assert_eq!(bo.ask(), c, "ask is idempotent");
    let mut design = Vec::new();
    for step in 0..8u64 {
        let c = bo.ask();
        assert_eq!(c[0].id.step, step);
        if (1..=4).contains(&step) {
            design.push(c[0].params.clone());
        }
        for (i, &x) in c[0].params.iter().enumerate() {
            assert!(x >= region.lo[i] && x <= region.hi[i], "in the region");
        }
        let cost = 1.0 + c[0].params.iter().map(|x| x * x).sum::<f64>();
        let out = bo.tell(&[Evaluation::new(c[0].id, cost)]);
        assert!(out.step_advanced && out.applied == 1);
    }
    // the 4 design points are one Latin hypercube over the region
    let mut rng = stream_rng(3, Stream::Bo, 1, 0);
    assert_eq!(design, latin_hypercube_from(&mut rng, &region, 4));
}

#[test]
fn non_positive_cost_is_a_failed_evaluation() {
    let mut bo = unit_bo();
    let id = bo.ask()[0].id;
    let out = bo.tell(&[Evaluation::new(id, 0.0)]);
    assert_eq!((out.applied, out.failed, out.improved), (1, 1, false));
    let id = bo.ask()[0].id;
    bo.tell(&[Evaluation::new(id, -2.0)]);
    assert_eq!(bo.failed_evaluations(), 2);
    assert!(bo.observations().is_empty() && bo.best().is_none());
}

#[test]
fn from_json_rejects_an_inconsistent_state() {
    let bo = unit_bo();
    let bad = bo
        .to_json()
        .replace("\"evaluations\":0", "\"evaluations\":3");
    let err = Bo::from_json(&bad).unwrap_err();
    assert!(matches!(err, OptimError::State(_)), "{err}");
    let bad = bo.to_json().replace("\"width\":1.0", "\"width\":2.0");
    let err = Bo::from_json(&bad).unwrap_err();
    assert!(err.to_string().contains("width"), "{err}");
}

//! Bayesian optimisation as the rig refinement phase uses it: about 20
//! noisy trials in 8 parameters from a measured start. What must hold: it
//! improves on the start and beats random search in the same box on a noisy
//! function, its result is not a lucky draw, and its trajectory depends only
//! on (config, bounds, start, seed) and the costs, never on how results were
//! delivered or whether the state went through JSON.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use twintune_optim::*;

const DIM: usize = 8;

fn bounds() -> Bounds {
    Bounds::new(vec![-5.0; DIM], vec![5.0; DIM], &[]).unwrap()
}

/// The optimum, inside the default box `0 +- 1` around the start 0.
const OPT: [f64; DIM] = [0.5, -0.4, 0.3, -0.6, 0.45, -0.35, 0.55, -0.5];

fn true_cost(p: &[f64]) -> f64 {
    1.0 + p.iter().zip(OPT).map(|(x, o)| (x - o).powi(2)).sum::<f64>()
}

fn normal(rng: &mut impl Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `true_cost * exp(0.1 N(0, 1))`: multiplicative noise of about 10%, as on
/// the rig.
fn noisy(p: &[f64], rng: &mut impl Rng) -> f64 {
    true_cost(p) * (0.1 * normal(rng)).exp()
}

fn start() -> Vec<f64> {
    vec![0.0; DIM]
}

/// A full default run (start + 20 trials) on the noisy sphere; returns the
/// finished optimiser.
fn run_bo(seed: u64) -> Bo {
    let mut noise = ChaCha8Rng::seed_from_u64(1000 + seed);
    let mut bo = Bo::new(BoConfig::default(), bounds(), start(), seed).unwrap();
    while !bo.is_done() {
        let c = bo.ask();
        assert_eq!(c.len(), 1);
        let cost = noisy(&c[0].params, &mut noise);
        let out = bo.tell(&[Evaluation::new(c[0].id, cost)]);
        assert_eq!((out.applied, out.ignored), (1, 0));
    }
    bo
}

/// Random search with the same budget in the same box (start included as
/// its first trial), reporting what it would: the lowest observed cost's
/// point. Returns that point's true cost.
fn random_search(seed: u64, region: &Bounds, budget: u64) -> f64 {
    let mut noise = ChaCha8Rng::seed_from_u64(1000 + seed);
    let mut draw = ChaCha8Rng::seed_from_u64(5000 + seed);
    let mut best = (start(), noisy(&start(), &mut noise));
    for _ in 1..budget {
        let p: Vec<f64> = (0..DIM)
            .map(|i| region.lo[i] + draw.random::<f64>() * region.width(i))
            .collect();
        let c = noisy(&p, &mut noise);
        if c < best.1 {
            best = (p, c);
        }
    }
    true_cost(&best.0)
}

/// Noise-free costs are compared: BO's `best()` must be lower than the
/// start's on every seed, lower on the mean of 10 seeds than random search
/// reporting its lowest observed cost, and no worse on that mean than BO's
/// own lowest observed cost (the noise-aware pick is not a lucky draw).
#[test]
fn beats_the_start_and_random_search_on_a_noisy_sphere() {
    let seeds = 0..10u64;
    let start_cost = true_cost(&start());
    let (mut bo_sum, mut lucky_sum, mut rs_sum) = (0.0, 0.0, 0.0);
    for seed in seeds.clone() {
        let bo = run_bo(seed);
        assert_eq!(bo.evaluations(), 21);
        assert_eq!(bo.stop_reason(), Some(StopReason::Budget));
        let (p, estimate) = bo.best().unwrap();
        let bo_cost = true_cost(&p);
        let lucky = bo
            .observations()
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let lucky_cost = true_cost(&lucky.0);
        let rs_cost = random_search(seed, &bo.region(), bo.budget());
        eprintln!(
            "seed {seed}: bo {bo_cost:.4} (estimate {estimate:.4}), \
             bo's lowest observed {lucky_cost:.4}, random search {rs_cost:.4}"
        );
        assert!(
            bo_cost < start_cost,
            "seed {seed}: {bo_cost} vs start {start_cost}"
        );
        bo_sum += bo_cost;
        lucky_sum += lucky_cost;
        rs_sum += rs_cost;
    }
    let n = seeds.count() as f64;
    let (bo_mean, lucky_mean, rs_mean) = (bo_sum / n, lucky_sum / n, rs_sum / n);
    eprintln!(
        "true costs: start {start_cost:.4}, mean over {n} seeds: bo {bo_mean:.4}, \
         bo's lowest observed {lucky_mean:.4}, random search {rs_mean:.4}"
    );
    assert!(bo_mean < rs_mean, "bo {bo_mean} vs random search {rs_mean}");
    assert!(
        bo_mean <= lucky_mean,
        "bo {bo_mean} vs lowest observed {lucky_mean}"
    );
}

/// One step's candidate, told with a noisy cost drawn from `noise`; returns
/// the candidate.
fn step(bo: &mut Bo, noise: &mut ChaCha8Rng) -> Candidate {
    let c = bo.ask().pop().expect("a pending candidate");
    let cost = noisy(&c.params, noise);
    bo.tell(&[Evaluation::new(c.id, cost)]);
    c
}

/// The bit patterns of a candidate's parameters, for exact comparison.
fn bits(c: &Candidate) -> Vec<u64> {
    c.params.iter().map(|x| x.to_bits()).collect()
}

/// A state restored from JSON mid-run equals the original and continues
/// with bit-identical candidates and the same best.
#[test]
fn json_round_trip_mid_run_continues_bit_identically() {
    let mut noise = ChaCha8Rng::seed_from_u64(3);
    let mut bo = Bo::new(BoConfig::default(), bounds(), start(), 42).unwrap();
    for _ in 0..8 {
        step(&mut bo, &mut noise);
    }
    let json = bo.to_json();
    let mut restored = Bo::from_json(&json).unwrap();
    assert_eq!(restored, bo);
    assert_eq!(restored.to_json(), json);
    let mut noise2 = noise.clone();
    while !bo.is_done() {
        let a = step(&mut bo, &mut noise);
        let b = step(&mut restored, &mut noise2);
        assert_eq!((a.id, bits(&a)), (b.id, bits(&b)));
    }
    assert!(restored.is_done());
    assert_eq!(restored, bo);
    assert_eq!(restored.best(), bo.best());
    assert_eq!(restored.posterior_ranking(), bo.posterior_ranking());
}

/// Same seed, same costs: the same candidates; another seed: others.
#[test]
fn same_seed_gives_the_same_sequence() {
    let trace = |seed: u64| -> Vec<Vec<u64>> {
        let mut noise = ChaCha8Rng::seed_from_u64(9);
        let mut bo = Bo::new(BoConfig::default(), bounds(), start(), seed).unwrap();
        let mut t = Vec::new();
        while !bo.is_done() {
            t.push(bits(&step(&mut bo, &mut noise)));
        }
        t
    };
    let a = trace(5);
    assert_eq!(a.len(), 21);
    assert_eq!(a, trace(5));
    let b = trace(6);
    assert_eq!(a[0], b[0], "both start at the start point");
    assert_ne!(a[1..], b[1..]);
}

/// Unknown, stale and duplicate ids are ignored and counted; how the
/// results are split into `tell` calls and ordered does not change the
/// state.
#[test]
fn unknown_stale_and_duplicate_ids_are_ignored() {
    let new = || Bo::new(BoConfig::default(), bounds(), start(), 1).unwrap();
    let (mut plain, mut messy) = (new(), new());
    let mut noise = ChaCha8Rng::seed_from_u64(4);
    for k in 0..12u64 {
        let c = plain.ask().pop().unwrap();
        assert_eq!(messy.ask(), vec![c.clone()]);
        let cost = noisy(&c.params, &mut noise);
        let good = Evaluation::new(c.id, cost);
        plain.tell(&[good]);

        let unknown = Evaluation {
            id: CandidateId { step: k, index: 1 },
            cost: 0.5,
            violation: 0.0,
        };
        let future = Evaluation {
            id: CandidateId {
                step: k + 1,
                index: 0,
            },
            cost: 0.5,
            violation: 0.0,
        };
        let stale = Evaluation {
            id: CandidateId {
                step: k.wrapping_sub(1),
                index: 0,
            },
            cost: 0.5,
            violation: 0.0,
        };
        assert_eq!(messy.tell(&[]), TellOutcome::default());
        let out = messy.tell(&[unknown, future, stale]);
        assert_eq!((out.applied, out.ignored, out.step_advanced), (0, 3, false));
        let out = messy.tell(&[stale, good, Evaluation::new(c.id, 0.1)]);
        assert_eq!((out.applied, out.ignored, out.step_advanced), (1, 2, true));
        // the same result again, now stale
        assert_eq!(messy.tell(&[good]).ignored, 1);
        assert_eq!(messy, plain);
    }
}

/// NaN, infinite and non-positive costs are failed evaluations: counted,
/// spent from the budget, never in the model or best.
#[test]
fn failed_evaluations_count_and_never_become_best() {
    let cfg = BoConfig {
        budget: 15,
        ..Default::default()
    };
    let mut bo = Bo::new(cfg, bounds(), start(), 8).unwrap();
    let mut noise = ChaCha8Rng::seed_from_u64(8);
    let mut failed_points = Vec::new();
    // the start fails first: nothing is best yet
    let c = bo.ask().pop().unwrap();
    let out = bo.tell(&[Evaluation::new(c.id, f64::NAN)]);
    assert_eq!((out.applied, out.failed, out.improved), (1, 1, false));
    assert_eq!(bo.best(), None);
    failed_points.push(c.params);
    let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -1.0];
    let mut k = 0;
    while !bo.is_done() {
        let c = bo.ask().pop().unwrap();
        if bo.step().is_multiple_of(3) {
            let cost = bad[k % bad.len()];
            k += 1;
            let out = bo.tell(&[Evaluation::new(c.id, cost)]);
            assert_eq!(out.failed, 1, "cost {cost}");
            failed_points.push(c.params);
        } else {
            let cost = noisy(&c.params, &mut noise);
            assert_eq!(bo.tell(&[Evaluation::new(c.id, cost)]).failed, 0);
        }
    }
    assert_eq!(bo.evaluations(), 15);
    assert_eq!(bo.failed_evaluations(), failed_points.len() as u64);
    assert_eq!(bo.observations().len() as u64, 15 - bo.failed_evaluations());
    assert!(
        bo.observations()
            .iter()
            .all(|o| o.1.is_finite() && o.1 > 0.0)
    );
    let (best, estimate) = bo.best().unwrap();
    assert!(estimate.is_finite() && estimate > 0.0);
    assert!(!failed_points.contains(&best));
    assert!(
        bo.posterior_ranking()
            .iter()
            .all(|r| !failed_points.contains(&r.0))
    );
    // the state with failures still round-trips (JSON has no NaN)
    assert_eq!(Bo::from_json(&bo.to_json()).unwrap(), bo);
}

/// Once the budget is spent: done, nothing to ask, every result ignored.
#[test]
fn stops_at_the_budget() {
    let cfg = BoConfig {
        budget: 1,
        ..Default::default()
    };
    let mut bo = Bo::new(cfg, bounds(), start(), 0).unwrap();
    let c = bo.ask().pop().unwrap();
    assert_eq!(c.params, start());
    let out = bo.tell(&[Evaluation::new(c.id, 2.0)]);
    assert!(out.step_advanced && out.improved);
    assert!(bo.is_done());
    assert_eq!(bo.stop_reason(), Some(StopReason::Budget));
    assert!(bo.ask().is_empty());
    assert_eq!(bo.tell(&[Evaluation::new(c.id, 1.0)]).ignored, 1);
    assert_eq!(bo.best(), Some((start(), 2.0)));
    assert_eq!((bo.evaluations(), bo.budget(), bo.step()), (1, 1, 1));
}

/// Rejected configs name the field at fault; so do a bad start and an
/// unknown config field.
#[test]
fn invalid_config_is_rejected_naming_the_field() {
    let check = |cfg: BoConfig, field: &str| {
        let err = Bo::new(cfg, bounds(), start(), 0).unwrap_err();
        assert!(err.to_string().contains(field), "{err} should name {field}");
    };
    let d = BoConfig::default;
    check(BoConfig { budget: 0, ..d() }, "budget");
    check(
        BoConfig {
            budget: BoConfig::MAX_BUDGET + 1,
            ..d()
        },
        "budget",
    );
    check(BoConfig { width: 0.0, ..d() }, "width");
    check(BoConfig { width: 1.5, ..d() }, "width");
    check(
        BoConfig {
            width: f64::NAN,
            ..d()
        },
        "width",
    );
    check(
        BoConfig {
            candidates: 0,
            ..d()
        },
        "candidates",
    );

    let mut outside = start();
    outside[3] = 7.0;
    let err = Bo::new(d(), bounds(), outside, 0).unwrap_err();
    assert!(
        err.to_string().contains("start") && err.to_string().contains("p3"),
        "{err}"
    );
    let err = Bo::new(d(), bounds(), vec![0.0; 3], 0).unwrap_err();
    assert!(
        matches!(err, OptimError::PointLength { what: "start", .. }),
        "{err}"
    );

    let err = serde_json::from_str::<BoConfig>(r#"{"budget": 5, "widht": 0.2}"#).unwrap_err();
    assert!(err.to_string().contains("widht"), "{err}");
    let cfg: BoConfig = serde_json::from_str(r#"{"budget": 5}"#).unwrap();
    assert_eq!(cfg, BoConfig { budget: 5, ..d() });
}

/// Every candidate lies in the trust region, which lies in Lambda.
#[test]
fn candidates_stay_in_the_trust_region() {
    let b = bounds();
    let mut near_wall = start();
    near_wall[0] = 4.5;
    let mut bo = Bo::new(BoConfig::default(), b.clone(), near_wall, 2).unwrap();
    let region = bo.region();
    assert_eq!((region.lo[0], region.hi[0]), (3.5, 5.0));
    assert_eq!((region.lo[1], region.hi[1]), (-1.0, 1.0));
    let mut noise = ChaCha8Rng::seed_from_u64(2);
    while !bo.is_done() {
        let c = step(&mut bo, &mut noise);
        for (i, &x) in c.params.iter().enumerate() {
            assert!(x >= region.lo[i] && x <= region.hi[i], "p{i} = {x}");
        }
    }
}

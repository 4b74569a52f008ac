//! Resume from JSON, order independence, partial tells, duplicate and stale
//! results: a run's trajectory depends only on (config, bounds, start, seed,
//! index) and the costs, never on how results were delivered.

use twintune_optim::*;

fn bounds() -> Bounds {
    Bounds::new(vec![-3.0; 8], vec![3.0; 8], &[]).unwrap()
}

/// A cost with some failures sprinkled in, so failed handling is covered.
fn cost(p: &[f64]) -> f64 {
    let s: f64 = p
        .iter()
        .enumerate()
        .map(|(i, x)| (x - 0.1 * i as f64).powi(2))
        .sum();
    if ((s * 1e6) as u64).is_multiple_of(17) {
        f64::NAN
    } else {
        s
    }
}

fn walk() -> Optimizer {
    let cfg = RandomWalkConfig {
        budget: 400,
        proposals_per_step: 3,
        ..Default::default()
    };
    RandomWalk::new(cfg, bounds(), Some(vec![1.0; 8]), 11, 2)
        .unwrap()
        .into()
}

fn ga() -> Optimizer {
    let cfg = GaConfig {
        population_size: 20,
        generations: 15,
        budget: 10_000,
        ..Default::default()
    };
    Ga::new(cfg, bounds(), Some(vec![1.0; 8]), 11, 1)
        .unwrap()
        .into()
}

/// Every (id, params, cost bits) told, in telling order; bits so that NaN
/// costs compare equal.
type Trace = Vec<(CandidateId, Vec<f64>, u64)>;

fn evals(cands: &[Candidate]) -> Vec<Evaluation> {
    cands
        .iter()
        .map(|c| Evaluation::new(c.id, cost(&c.params)))
        .collect()
}

/// Plain run: ask, tell all in order.
fn step_plain(o: &mut Optimizer, trace: &mut Trace) {
    let cands = o.ask();
    for c in &cands {
        trace.push((c.id, c.params.clone(), cost(&c.params).to_bits()));
    }
    let out = o.tell(&evals(&cands));
    assert_eq!(out.applied, cands.len());
    assert!(out.step_advanced);
}

fn run_plain(mut o: Optimizer) -> (Trace, Optimizer) {
    let mut trace = Trace::new();
    while !o.is_done() {
        step_plain(&mut o, &mut trace);
    }
    (trace, o)
}

fn check_resume(make: fn() -> Optimizer) {
    let (want_trace, want) = run_plain(make());
    // Interrupt at several points, including mid-step (some candidates told).
    for stop_after in [1usize, 3, 7] {
        let mut o = make();
        let mut trace = Trace::new();
        for _ in 0..stop_after {
            step_plain(&mut o, &mut trace);
        }
        let cands = o.ask();
        let half = cands.len() / 2;
        for c in &cands[..half] {
            trace.push((c.id, c.params.clone(), cost(&c.params).to_bits()));
        }
        o.tell(&evals(&cands[..half]));
        let json = o.to_json();
        drop(o);
        let mut o = Optimizer::from_json(&json).unwrap();
        assert_eq!(
            o.ask(),
            cands[half..].to_vec(),
            "restored state asks the rest"
        );
        // The traces are compared in candidate order within a step.
        while !o.is_done() {
            step_plain(&mut o, &mut trace);
        }
        assert_eq!(
            trace,
            want_trace,
            "{} resumed after {stop_after} steps",
            o.kind()
        );
        assert_eq!(o, want);
        assert_eq!(o.to_json(), want.to_json());
    }
}

#[test]
fn random_walk_resumed_from_json_continues_identically() {
    check_resume(walk);
}

#[test]
fn ga_resumed_from_json_continues_identically() {
    check_resume(ga);
}

/// Tells each step's results shuffled, split into several calls, with
/// duplicates and stale ids mixed in.
fn run_scrambled(mut o: Optimizer, seed: u64) -> (Trace, Optimizer, usize) {
    let mut trace = Trace::new();
    let mut ignored = 0;
    let mut rng = seed;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let mut previous: Vec<Evaluation> = Vec::new();
    while !o.is_done() {
        let cands = o.ask();
        for c in &cands {
            trace.push((c.id, c.params.clone(), cost(&c.params).to_bits()));
        }
        let mut ev = evals(&cands);
        for i in (1..ev.len()).rev() {
            ev.swap(i, (next() % (i as u64 + 1)) as usize);
        }
        // a stale result from the previous step and a duplicate of this one
        let mut extra = previous.first().copied().into_iter().collect::<Vec<_>>();
        extra.push(Evaluation::new(ev[0].id, -1e9));
        let mut told = 0;
        let mut chunks = Vec::new();
        while told < ev.len() {
            let n = 1 + (next() % 3) as usize;
            let end = (told + n).min(ev.len());
            chunks.push(ev[told..end].to_vec());
            told = end;
        }
        // the duplicate goes after the original but before the step ends
        let dup = extra.pop().unwrap();
        chunks[0].push(dup);
        if let Some(stale) = extra.pop() {
            chunks[0].insert(0, stale);
        }
        let n_chunks = chunks.len();
        for (k, chunk) in chunks.iter().enumerate() {
            let before = o.ask().len();
            let out = o.tell(chunk);
            ignored += out.ignored;
            assert_eq!(out.step_advanced, k + 1 == n_chunks);
            if k + 1 < n_chunks {
                assert_eq!(
                    o.ask().len(),
                    before - out.applied,
                    "ask shrinks by the told ones"
                );
            }
        }
        previous = ev;
    }
    (trace, o, ignored)
}

fn check_order_independence(make: fn() -> Optimizer) {
    let (want_trace, want) = run_plain(make());
    for seed in [1u64, 99, 12345] {
        let (trace, got, ignored) = run_scrambled(make(), seed);
        assert_eq!(trace, want_trace, "{} seed {seed}", got.kind());
        assert_eq!(got, want);
        let steps = got.step() as usize + 1;
        // one duplicate per step, one stale result per step after the first
        assert_eq!(ignored, 2 * steps - 1);
        assert_eq!(got.best(), want.best());
    }
}

#[test]
fn random_walk_ignores_result_order_and_split() {
    check_order_independence(walk);
}

#[test]
fn ga_ignores_result_order_and_split() {
    check_order_independence(ga);
}

#[test]
fn failed_costs_are_counted_and_never_best() {
    for make in [walk as fn() -> Optimizer, ga] {
        let (trace, o) = run_plain(make());
        let costs: Vec<f64> = trace.iter().map(|t| f64::from_bits(t.2)).collect();
        let failed = costs.iter().filter(|c| !c.is_finite()).count() as u64;
        assert!(failed > 0, "the test cost fails sometimes");
        assert_eq!(o.failed_evaluations(), failed);
        assert_eq!(o.evaluations(), trace.len() as u64);
        let min = costs
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .fold(f64::INFINITY, f64::min);
        assert_eq!(o.best().unwrap().1, min);
    }
}

#[test]
fn results_after_done_are_ignored() {
    let (trace, mut o) = run_plain(walk());
    let (id, _, _) = trace.last().unwrap();
    assert!(o.is_done());
    let out = o.tell(&[Evaluation::new(*id, -5.0)]);
    assert_eq!((out.applied, out.ignored), (0, 1));
    assert!(o.ask().is_empty());
}

#[test]
fn driver_reports_running_best_and_rejects_short_cost_vectors() {
    let mut opts = vec![walk(), ga()];
    let mut seen = [Vec::new(), Vec::new()];
    run_to_completion(
        &mut opts,
        |b| b.iter().map(|c| cost(&c.params)).collect(),
        |i, _, cost, best| seen[i].push((cost, best)),
    )
    .unwrap();
    for (i, s) in seen.iter().enumerate() {
        assert_eq!(s.len() as u64, opts[i].evaluations());
        let mut running = f64::INFINITY;
        for &(c, best) in s {
            if c.is_finite() {
                running = running.min(c);
            }
            assert_eq!(best, running);
        }
        assert_eq!(opts[i].best().unwrap().1, running);
    }
    // the same run as driving each optimiser alone
    assert_eq!(opts[0], run_plain(walk()).1);
    assert_eq!(opts[1], run_plain(ga()).1);

    let mut opts = vec![walk()];
    let err = run_to_completion(&mut opts, |_| vec![], |_, _, _, _| {}).unwrap_err();
    assert_eq!(
        err,
        OptimError::EvalLength {
            expected: 1,
            got: 0
        }
    );
    assert_eq!(opts[0].evaluations(), 0, "nothing told");
}

#[test]
fn corrupt_state_json_is_an_error() {
    let err = Optimizer::from_json("{\"Ga\": 3}").unwrap_err();
    assert!(err.to_string().starts_with("optimizer state"), "{err}");
    let mut json = walk().to_json();
    json = json.replacen("\"hi\":[3.0", "\"hi\":[-4.0", 1);
    let err = Optimizer::from_json(&json).unwrap_err();
    assert!(matches!(err, OptimError::EmptyRange { .. }), "{err}");
}

#[test]
fn state_json_stays_compact() {
    let (_, o) = run_plain(walk());
    let len = o.to_json().len();
    assert!(len < 1500, "random walk state is {len} bytes");
}

use super::*;
use std::time::Duration;
use twintune_campaign::CampaignSpec;
use twintune_campaign::PlantSpec;
use twintune_control::RunMetrics;
use twintune_optim::{GaConfig, Optimizer, RandomWalkConfig};
use twintune_store::CampaignRecord;

/// The shared example with `chains` random walks of `budget` each.
pub(crate) fn spec(chains: u32, budget: u64) -> CampaignSpec {
    CampaignSpec {
        iterations: 40,
        chains,
        populations: 0,
        random_walk: RandomWalkConfig {
            budget,
            patience: None,
            ..RandomWalkConfig::default()
        },
        ga: GaConfig::default(),
        plant: PlantSpec::Crystal { toml: "x".into() },
        seed: 3,
        ..CampaignSpec::example()
    }
}

fn campaign(id: &str, chains: u32, budget: u64) -> Campaign {
    let s = spec(chains, budget);
    let opts = s.optimizers().unwrap();
    let budget = opts.iter().map(|o| o.budget()).sum();
    let record = CampaignRecord {
        id: id.into(),
        name: "t".into(),
        state: CampaignState::Running,
        spec: serde_json::to_value(&s).unwrap(),
        budget,
        created_unix_ms: 0,
        updated_unix_ms: 0,
        message: String::new(),
        trace_context: Default::default(),
        rig: None,
    };
    Campaign::new(record, s, opts, 0, 0).unwrap()
}

/// A worker's answer for `task`.
fn result(task: u64, cost: f64, metrics: Option<RunMetrics>) -> EvalResult {
    EvalResult {
        task,
        outcome: Ok(Measured {
            cost,
            metrics: metrics.map(|m| RunMetrics { cost, ..m }),
            pruned: false,
            members: 1,
        }),
    }
}

/// `r`, stopped at its prune bound.
fn pruned(mut r: EvalResult) -> EvalResult {
    r.outcome.as_mut().expect("a measurement").pruned = true;
    r
}

/// Eq. 3's J of `m` at the default weights (Ke 20, Ku 0.1, Kn 2).
fn j(m: &RunMetrics) -> f64 {
    20.0 * m.mean_abs_error_um * m.iterations as f64 + 0.1 * m.sum_abs_u + 2.0 * m.events as f64
}

fn answer(b: &EvalBatch) -> Vec<EvalResult> {
    b.tasks
        .iter()
        .map(|t| result(t.task, t.params.iter().sum(), None))
        .collect()
}

#[test]
fn batches_gather_candidates_across_campaigns_without_duplicates() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 3, 5));
    core.insert(campaign("b", 2, 5));
    let now = Instant::now();
    let b = core.lease(1, now).unwrap();
    assert_eq!(b.tasks.len(), 5, "one pending candidate per chain");
    assert_eq!(b.contexts.len(), 2);
    assert!(
        core.lease(2, now).is_none(),
        "every pending candidate is already leased"
    );
}

#[test]
fn duplicate_and_late_results_are_applied_once() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 2, 5));
    let b = core.lease(1, Instant::now()).unwrap();
    let r = answer(&b);
    let first = core.complete(&b.id, &r);
    assert_eq!(first.applied, 2);
    assert_eq!(first.commit.campaigns[0].history.len(), 2);
    let again = core.complete(&b.id, &r);
    assert_eq!(again.applied, 0);
    assert!(again.commit.campaigns.is_empty());
    assert_eq!(core.campaigns["a"].applied, 2);
}

#[test]
fn expired_lease_is_redispatched_and_answered_once() {
    let mut core = Core::new(64, Duration::from_millis(10));
    core.insert(campaign("a", 2, 5));
    let t0 = Instant::now();
    let b = core.lease(1, t0).unwrap();
    assert!(core.lease(2, t0).is_none());
    assert_eq!(
        core.expire(t0 + Duration::from_millis(20)),
        vec![b.id.clone()]
    );
    let again = core.lease(2, t0 + Duration::from_millis(20)).unwrap();
    assert_eq!(again.id, b.id);
    assert_eq!(core.complete(&again.id, &answer(&again)).applied, 2);
    // The first worker's late answer is harmless.
    assert_eq!(core.complete(&b.id, &answer(&b)).applied, 0);
    assert_eq!(core.campaigns["a"].applied, 2);
}

#[test]
fn a_late_result_for_an_expired_batch_is_applied_at_most_once_in_either_order() {
    // The late (first) worker answers before the batch's new holder.
    let mut core = Core::new(64, Duration::from_millis(10));
    core.insert(campaign("a", 2, 5));
    let t0 = Instant::now();
    let late = core.lease(1, t0).unwrap();
    let t1 = t0 + Duration::from_millis(20);
    assert_eq!(core.expire(t1), vec![late.id.clone()]);
    let again = core.lease(2, t1).unwrap();
    assert_eq!(again.id, late.id, "re-leased as the same batch");
    let first = core.complete(&late.id, &answer(&late));
    assert_eq!(first.applied, 2);
    let second = core.complete(&again.id, &answer(&again));
    assert_eq!((second.applied, second.ignored), (0, 2));
    assert!(second.commit.campaigns.is_empty(), "nothing to persist");
    assert_eq!(core.campaigns["a"].applied, 2);

    // Expired and answered late before anyone leased it again: applied
    // once, and the requeued id is not handed out a second time.
    let mut core = Core::new(64, Duration::from_millis(10));
    core.insert(campaign("a", 2, 5));
    let late = core.lease(1, t0).unwrap();
    core.expire(t1);
    assert_eq!(core.complete(&late.id, &answer(&late)).applied, 2);
    let next = core.lease(2, t1).unwrap();
    assert_ne!(next.id, late.id, "the answered batch is gone");
    let asked: Vec<u64> = next.tasks.iter().map(|t| t.task).collect();
    assert_eq!(asked, vec![0, 1], "the chains' next candidates, once each");
    assert_eq!(core.complete(&late.id, &answer(&late)).applied, 0);
    assert_eq!(core.campaigns["a"].applied, 2);
}

#[test]
fn out_of_range_task_indices_are_refused_and_their_candidates_asked_again() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 2, 5));
    let b = core.lease(1, Instant::now()).unwrap();
    assert_eq!(b.tasks.len(), 2);
    let bogus = |task: u64| result(task, 1.0, None);
    // Past the end, far past it, and u64::MAX (beyond usize on 32 bits).
    let r = vec![bogus(2), bogus(1 << 40), bogus(u64::MAX)];
    let a = core.complete(&b.id, &r);
    assert_eq!((a.applied, a.ignored), (0, 3));
    assert!(a.commit.campaigns.is_empty(), "nothing to persist");
    assert_eq!(core.campaigns["a"].applied, 0);
    assert!(core.campaigns["a"].inflight.is_empty());
    // Nothing was told to the optimisers: the same candidates go out again.
    let again = core.lease(2, Instant::now()).unwrap();
    let params = |b: &EvalBatch| b.tasks.iter().map(|t| t.params.clone()).collect::<Vec<_>>();
    assert_eq!(params(&again), params(&b));
    // In range beside out of range: only the valid one counts.
    let mut r = answer(&again);
    r.truncate(1);
    r.push(bogus(7));
    let a = core.complete(&again.id, &r);
    assert_eq!((a.applied, a.ignored), (1, 1));
    assert_eq!(core.campaigns["a"].applied, 1);
}

#[test]
fn released_worker_batches_go_to_the_next_worker() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 2, 5));
    let now = Instant::now();
    let b = core.lease(7, now).unwrap();
    assert_eq!(core.release(7), vec![b.id.clone()]);
    assert_eq!(core.lease(8, now).unwrap().id, b.id);
}

#[test]
fn campaign_runs_to_budget_exactly_and_is_done() {
    let mut core = Core::new(4, Duration::from_secs(5));
    core.insert(campaign("a", 3, 7));
    let mut history = 0;
    let mut guard = 0;
    while let Some(b) = core.lease(1, Instant::now()) {
        let a = core.complete(&b.id, &answer(&b));
        history += a
            .commit
            .campaigns
            .iter()
            .map(|c| c.history.len())
            .sum::<usize>();
        guard += 1;
        assert!(guard < 1000);
    }
    let c = &core.campaigns["a"];
    assert_eq!(c.applied, 21);
    assert_eq!(history, 21);
    assert_eq!(c.record.state, CampaignState::Done);
    assert_eq!(c.optimizers().len(), 3);
}

#[test]
fn draining_core_leases_nothing_and_cancelled_results_are_ignored() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 2, 5));
    let b = core.lease(1, Instant::now()).unwrap();
    core.cancel("a").unwrap();
    assert_eq!(core.complete(&b.id, &answer(&b)).applied, 0);
    core.insert(campaign("b", 2, 5));
    core.draining = true;
    assert!(core.lease(1, Instant::now()).is_none());
}

/// Metrics of runs pooled together whose J (eq. 3) is 4070 in all.
fn pooled_metrics() -> RunMetrics {
    RunMetrics {
        cost: 0.0,
        events: 10,
        iterations: 100,
        mean_abs_error_um: 2.0,
        plateau_end_error_um: 0.1,
        sum_abs_u: 500.0,
    }
}

#[test]
fn over_scenarios_a_cost_must_agree_with_its_aggregate() {
    // metrics pooled over 4 scenarios: their J is 4070, the sum
    let m = pooled_metrics();
    let ok = |aggregate, cost: f64| {
        let mut s = spec(1, 5);
        s.robust = twintune_control::RobustConfig {
            scenarios: 4,
            aggregate,
            ..Default::default()
        };
        plausible_cost(result(0, cost, Some(m)).outcome.as_ref().unwrap(), &s)
    };
    assert!(ok(Aggregate::Mean, 4070.0 / 4.0));
    assert!(!ok(Aggregate::Mean, 4070.0));
    // the worst of four lies between their mean and their sum
    assert!(ok(Aggregate::Worst, 2000.0));
    assert!(!ok(Aggregate::Worst, 1000.0));
    assert!(!ok(Aggregate::Cvar, 5000.0));
}

#[test]
fn over_an_ensembles_members_a_cost_is_the_mean_of_every_members_runs() {
    // metrics pooled over 2 scenarios on each of 3 members: J 4070 in all
    let m = pooled_metrics();
    let mut s = spec(1, 5);
    s.robust = twintune_control::RobustConfig {
        scenarios: 2,
        ..Default::default()
    };
    let ok = |cost: f64, members: u32| {
        let mut r = result(0, cost, Some(m));
        r.outcome.as_mut().unwrap().members = members;
        plausible_cost(r.outcome.as_ref().unwrap(), &s)
    };
    assert!(ok(4070.0 / 6.0, 3));
    // the same cost from one model would hide runs
    assert!(!ok(4070.0 / 6.0, 1));
    assert!(ok(4070.0 / 2.0, 1));
    // more members than a model holds is not believed
    assert!(!ok(4070.0 / 34.0, 17));
}

#[test]
fn a_result_that_breaks_the_constraints_is_never_best_over_a_feasible_one() {
    let mut core = Core::new(64, Duration::from_secs(5));
    let mut c = campaign("a", 1, 5);
    c.spec.constraints = twintune_control::Constraints::default();
    core.insert(c);
    let b = core.lease(1, Instant::now()).unwrap();
    assert_eq!(b.tasks.len(), 1);
    // P[0] fires on half the iterations: infeasible, though cheap
    let m = RunMetrics {
        cost: 0.0,
        events: 50,
        iterations: 100,
        mean_abs_error_um: 0.1,
        plateau_end_error_um: 0.1,
        sum_abs_u: 500.0,
    };
    let r = vec![result(b.tasks[0].task, j(&m), Some(m))];
    let a = core.complete(&b.id, &r);
    let h = &a.commit.campaigns[0].history[0];
    // 50 % events against a 10 % limit: four limits over
    assert!((h.violation - 4.0).abs() < 1e-9, "{h:?}");
    assert_eq!(h.event_ratio, 0.5);
    assert!(!h.failed);
    // the next one costs ten times more but meets the constraints
    let b = core.lease(1, Instant::now()).unwrap();
    let m = RunMetrics {
        cost: 0.0,
        events: 5,
        iterations: 100,
        mean_abs_error_um: 1.0,
        plateau_end_error_um: 0.3,
        sum_abs_u: 5000.0,
    };
    let r = vec![result(b.tasks[0].task, j(&m), Some(m))];
    let a = core.complete(&b.id, &r);
    let h = &a.commit.campaigns[0].history[0];
    assert_eq!(h.violation, 0.0);
    assert_eq!(h.best_cost, h.cost, "the feasible one is the new best");
    let best = core.campaigns["a"].overall_best().unwrap();
    assert!(best.1.feasible() && best.1.cost == h.cost, "{best:?}");
}

#[test]
fn a_robust_constrained_campaign_resumes_bit_identically_from_its_stored_state() {
    // four scenarios, mean, the default constraints; a made-up plant
    // whose event count depends on the parameters, so some results
    // are feasible and some are not
    let robust_spec = || {
        let mut s = spec(2, 24);
        s.robust = twintune_control::RobustConfig::default();
        s.constraints = twintune_control::Constraints::default();
        s
    };
    let answer = |b: &EvalBatch| -> Vec<EvalResult> {
        b.tasks
            .iter()
            .map(|t| {
                let events = (t.params[0] * 1000.0) as u64 % 80;
                let m = RunMetrics {
                    cost: 0.0,
                    events,
                    iterations: 400,
                    mean_abs_error_um: t.params.iter().sum::<f64>() / 100.0,
                    plateau_end_error_um: t.params[1] / 20.0,
                    sum_abs_u: 1000.0,
                };
                // pooled over the four scenarios, the cost is their mean
                result(t.task, j(&m) / 4.0, Some(m))
            })
            .collect()
    };
    let new_campaign = |opts: Vec<Optimizer>, applied, failed| {
        let s = robust_spec();
        let budget = opts.iter().map(|o| o.budget()).sum();
        let record = CampaignRecord {
            id: "a".into(),
            name: "t".into(),
            state: CampaignState::Running,
            spec: serde_json::to_value(&s).unwrap(),
            budget,
            created_unix_ms: 0,
            updated_unix_ms: 0,
            message: String::new(),
            trace_context: Default::default(),
            rig: None,
        };
        Campaign::new(record, s, opts, applied, failed).unwrap()
    };
    let run = |core: &mut Core, steps: usize| {
        for _ in 0..steps {
            let Some(b) = core.lease(64, Instant::now()) else {
                break;
            };
            assert_eq!(b.contexts[0].robust.scenarios, 4);
            core.complete(&b.id, &answer(&b));
        }
    };
    let mut straight = Core::new(64, Duration::from_secs(5));
    straight.insert(new_campaign(robust_spec().optimizers().unwrap(), 0, 0));
    run(&mut straight, 1000);
    let mut first = Core::new(64, Duration::from_secs(5));
    first.insert(new_campaign(robust_spec().optimizers().unwrap(), 0, 0));
    run(&mut first, 5);
    // what the store holds: the optimiser states as JSON and the counts
    let c = &first.campaigns["a"];
    let states: Vec<Optimizer> = c
        .optimizers
        .iter()
        .map(|o| Optimizer::from_json(&o.to_json()).unwrap())
        .collect();
    let mut resumed = Core::new(64, Duration::from_secs(5));
    resumed.insert(new_campaign(states, c.applied, c.failed));
    run(&mut resumed, 1000);
    let (a, b) = (&straight.campaigns["a"], &resumed.campaigns["a"]);
    assert!(a.optimizers.iter().all(|o| o.is_done()));
    assert_eq!(a.optimizers, b.optimizers);
    assert_eq!(a.overall_best(), b.overall_best());
    // constraints were in play: both kinds of result were told
    let best = a.overall_best().unwrap();
    assert!(best.1.feasible(), "{best:?}");
}

#[test]
fn failed_evaluations_are_counted() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 1, 5));
    let b = core.lease(1, Instant::now()).unwrap();
    let mut r = answer(&b);
    r[0].outcome = Err("plant: model exploded".into());
    let a = core.complete(&b.id, &r);
    assert_eq!(a.applied, 1);
    assert!(a.commit.campaigns[0].history[0].failed);
    assert_eq!(core.campaigns["a"].failed, 1);
}

#[test]
fn a_negative_or_inconsistent_cost_is_a_failed_evaluation_never_the_best() {
    let one = spec(1, 5);
    let ok = |cost: f64, metrics: Option<RunMetrics>| {
        plausible_cost(result(0, cost, metrics).outcome.as_ref().unwrap(), &one)
    };
    let m = pooled_metrics();
    // 20 * 2 * 100 + 0.1 * 500 + 2 * 10 = 4070
    assert!(ok(4070.0, Some(m)));
    assert!(!ok(4000.0, Some(m)), "disagrees with its own metrics");
    assert!(!ok(-1e300, None));
    assert!(!ok(f64::INFINITY, None));
    assert!(ok(12.0, None));
    // through complete(): a finite -1e300 counts as failed, not best
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 1, 5));
    let b = core.lease(1, Instant::now()).unwrap();
    let mut r = answer(&b);
    r[0].outcome.as_mut().unwrap().cost = -1e300;
    core.complete(&b.id, &r);
    assert_eq!(core.campaigns["a"].failed, 1);
    assert!(
        core.campaigns["a"].optimizers[0]
            .best()
            .is_none_or(|b| b.1 >= 0.0),
        "a negative cost never becomes the best"
    );
}

#[test]
fn a_walk_sends_its_incumbent_as_prune_bound_and_refuses_a_pruned_score_better_than_it() {
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(campaign("a", 1, 10));
    let t0 = Instant::now();
    let b = core.lease(1, t0).unwrap();
    assert_eq!(b.tasks[0].prune, None, "no incumbent yet");
    let start: f64 = b.tasks[0].params.iter().sum();
    core.complete(&b.id, &answer(&b));
    // stopped at the bound: applied, not the best, marked in the history
    let b = core.lease(1, t0).unwrap();
    let bound = Score {
        cost: start,
        violation: 0.0,
    };
    assert_eq!(b.tasks[0].prune, Some(bound));
    let stopped = pruned(result(0, start + 1.0, None));
    let a = core.complete(&b.id, &[stopped]);
    let h = &a.commit.campaigns[0].history[0];
    assert!(h.pruned && !h.failed, "{h:?}");
    assert_eq!((h.cost, h.best_cost), (start + 1.0, start));
    // a "stopped" cost below the bound is a broken worker's: failed, so
    // its partial cost never becomes the incumbent
    let b = core.lease(1, t0).unwrap();
    assert_eq!(b.tasks[0].prune, Some(bound));
    let bogus = pruned(result(0, start / 2.0, None));
    let a = core.complete(&b.id, &[bogus]);
    let h = &a.commit.campaigns[0].history[0];
    assert!(h.failed && !h.pruned, "{h:?}");
    assert_eq!(core.campaigns["a"].optimizers[0].best().unwrap().1, start);
    assert_eq!(core.campaigns["a"].failed, 1);
}

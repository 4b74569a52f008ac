//! The hardware phases end to end through the state machine.

use super::phases::recover;
use super::*;
use crate::core::Campaign;
use crate::core::rigs::run::TrialKind;
use std::time::{Duration, Instant};
use twintune_campaign::{AbortPolicy, RigPlan};
use twintune_campaign::{CampaignSpec, CollectPlan, PlantSpec, RefinePlan};
use twintune_campaign::{
    EvalResult, Measured, RigJob, RigWork, SearchCandidate, TrainResult, TrainedModel, TrialJob,
};
use twintune_control::{LawKind, RunMetrics, ThermalDrift};
use twintune_store::CampaignRecord;
use twintune_store::{ArtifactKind, CollectedSample, SampleChunk, TraceRow, TrialState};

impl Next {
    /// The job (none for a phase move) and the commit.
    fn split(self) -> (Option<RigJob>, Commit) {
        match self {
            Next::Job(j, c) => (Some(j), c),
            Next::Changed(c) => (None, c),
        }
    }
}

/// A trace row at zero.
fn row() -> TraceRow {
    TraceRow {
        r_um: 0.0,
        y_um: 0.0,
        u_volts: 0.0,
        event: false,
    }
}

/// Job `job_id` finished with `cost` (a collection: 0).
fn done(job_id: &str, cost: f64) -> JobResult {
    JobResult {
        job_id: job_id.to_string(),
        outcome: Ok(Measured {
            cost,
            metrics: None,
            pruned: false,
            members: 1,
        }),
    }
}

/// Training job `job_id` returned model `model_id` with these held-out errors.
fn trained(job_id: &str, model_id: &str, model: Vec<u8>, free_run: (f64, f64)) -> TrainResult {
    TrainResult {
        job_id: job_id.to_string(),
        outcome: Ok(TrainedModel {
            model,
            model_id: model_id.to_string(),
            teacher_forced_error_pct: 0.5,
            free_run_error_pct: free_run.0,
            free_run_error_se_pct: free_run.1,
            gain: None,
            kept_earlier: false,
            candidates: vec![],
            drift: None,
        }),
    }
}

fn spec(policy: AbortPolicy) -> CampaignSpec {
    CampaignSpec {
        plant: PlantSpec::FromRig,
        seed: 5,
        rig: Some(RigPlan {
            id: "rig-a".into(),
            abort_policy: policy,
            collect: CollectPlan {
                samples: 120,
                ..CollectPlan::default()
            },
            refine: RefinePlan {
                trials: 3,
                method: "random_walk".into(),
                ..RefinePlan::default()
            },
            ..RigPlan::default()
        }),
        ..crate::core::tests::spec(2, 3)
    }
}

/// The phase of campaign "c"'s trial on the rig.
fn running_phase(core: &Core) -> String {
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    run.progress
        .running
        .as_ref()
        .unwrap()
        .phase
        .label()
        .to_string()
}

fn core_with(spec: CampaignSpec) -> Core {
    let opts = spec.optimizers().unwrap();
    let record = CampaignRecord {
        id: "c".into(),
        name: "rig".into(),
        state: CampaignState::Running,
        spec: serde_json::to_value(&spec).unwrap(),
        budget: opts.iter().map(|o| o.budget()).sum(),
        created_unix_ms: 1,
        updated_unix_ms: 1,
        message: String::new(),
        trace_context: Default::default(),
        rig: None,
    };
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(Campaign::new(record, spec, opts, 0, 0).unwrap());
    core.rig_connected(rig_info(), 9, None);
    core
}

fn rig_info() -> RigInfo {
    RigInfo {
        id: "rig-a".into(),
        device_id: "dev-a".into(),
        firmware: "1".into(),
        crystal: "xtal-a".into(),
        vmax_volts: 400.0,
        min_interval_ms: 500,
        max_pulses_per_trial: 5000,
        iteration_ms: 3000,
        last_seen_unix_ms: 0,
    }
}

fn job(core: &mut Core) -> RigJob {
    job_on(core, 9)
}

fn samples(n: usize) -> Vec<CollectedSample> {
    (0..n)
        .map(|i| CollectedSample {
            voltage_v: 100.0,
            position_um: i as f64,
            t_ms: i as u64,
        })
        .collect()
}

/// Collect and train, ending in the optimize phase.
fn collect_and_train(core: &mut Core) {
    collect_and_train_drifting(core, None)
}

/// Collect and train a model that fitted `drift` on the collection's rests.
fn collect_and_train_drifting(core: &mut Core, drift: Option<ThermalDrift>) {
    let j = job(core);
    let RigWork::Collect(cj) = &j.work else {
        panic!("first job is the collection: {j:?}")
    };
    assert_eq!(cj.samples, 120);
    core.rig_collect_progress("rig-a", &j.job_id, &samples(120));
    let (_, commit) = core.rig_result("rig-a", &done(&j.job_id, 0.0)).unwrap();
    let (info, data) = &commit.artifacts[0];
    assert_eq!(info.kind, ArtifactKind::Dataset);
    assert_eq!(info.labels["rig"], "rig-a");
    assert_eq!(info.labels["crystal"], "xtal-a");
    assert_eq!(data.iter().filter(|b| **b == b'\n').count(), 121);
    assert!(
        commit.campaigns.iter().all(|c| c.drop_samples),
        "the commit that stores the dataset deletes its samples"
    );
    assert_eq!(core.campaigns["c"].phase(), Phase::Train);
    assert!(
        core.lease(1, Instant::now()).is_none(),
        "no simulation before a model"
    );
    let t = core.train_job(1).expect("training job");
    assert!(core.train_job(2).is_none(), "one training job per campaign");
    let mut r = trained(&t.job_id, "m1", vec![1, 2, 3], (1.5, 0.1));
    r.outcome.as_mut().unwrap().drift = drift;
    let (_, commit) = core.train_result(&r).unwrap();
    assert_eq!(commit.crystal_models[0].crystal, "xtal-a");
    assert_eq!(commit.crystal_models[0].drift, drift);
    // the stored model records its fit, for a campaign on it later
    let (info, _) = &commit.artifacts[0];
    assert_eq!(info.kind, ArtifactKind::Model);
    assert_eq!(info.drift(), Ok(drift), "{:?}", info.labels);
    assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
}

fn optimize(core: &mut Core) {
    while let Some(b) = core.lease(1, Instant::now()) {
        assert_eq!(b.contexts[0].plant, PlantSpec::Model { id: "m1".into() });
        assert_eq!(
            b.contexts[0].loop_config,
            *core.campaigns["c"].loop_config(),
            "the model runs the loop the rig runs"
        );
        let r: Vec<EvalResult> = b
            .tasks
            .iter()
            .map(|t| EvalResult {
                task: t.task,
                outcome: Ok(Measured {
                    cost: 100.0 + t.params[0],
                    metrics: None,
                    pruned: false,
                    members: 1,
                }),
            })
            .collect();
        core.complete(&b.id, &r);
    }
    assert_eq!(core.campaigns["c"].phase(), Phase::Validate);
}

fn trial_result(core: &mut Core, j: &RigJob, cost: f64) -> Commit {
    trial_result_pruned(core, j, cost, false)
}

fn trial_result_pruned(core: &mut Core, j: &RigJob, cost: f64, pruned: bool) -> Commit {
    // Every iteration fires: a sim-to-real round's dataset takes fired rows only.
    let fired = TraceRow {
        u_volts: 50.0,
        event: true,
        ..row()
    };
    core.rig_trial_progress("rig-a", &j.job_id, &[fired; 4]);
    core.rig_result(
        "rig-a",
        &JobResult {
            job_id: j.job_id.clone(),
            outcome: Ok(Measured {
                cost,
                metrics: Some(RunMetrics {
                    cost,
                    iterations: if pruned { 4 } else { 40 },
                    events: 2,
                    plateau_end_error_um: 0.1,
                    ..Default::default()
                }),
                pruned,
                members: 1,
            }),
        },
    )
    .unwrap()
    .1
}

fn trial_of(j: &RigJob) -> Option<&TrialJob> {
    match &j.work {
        RigWork::Trial(t) => Some(t),
        RigWork::Collect(_) => None,
    }
}

/// The next trial job, skipping phase moves that dispatch nothing.
fn next_trial_job(core: &mut Core) -> Option<RigJob> {
    loop {
        let (j, _) = core.rig_job("rig-a", 9)?.split();
        if let Some(j) = j.filter(|j| trial_of(j).is_some()) {
            return Some(j);
        }
    }
}

#[test]
fn non_finite_rows_are_dropped_and_a_non_finite_cost_fails_the_trial() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    let (j, _) = core.rig_job("rig-a", 9).map(Next::split).expect("a move");
    let j = j.expect("the first trial");
    let nan_row = TraceRow {
        y_um: f64::NAN,
        ..row()
    };
    core.rig_trial_progress("rig-a", &j.job_id, &[row(), nan_row, row()]);
    let (_, commit) = core
        .rig_result("rig-a", &done(&j.job_id, f64::NAN))
        .unwrap();
    let stored = &commit.campaigns[0].trials[0];
    assert_eq!(stored.state, TrialState::Failed);
    assert!(stored.message.contains("non-finite"), "{}", stored.message);
    assert_eq!(stored.trace.len(), 2, "the NaN row is not stored");
    // What is stored loads again (JSON has no NaN).
    let json = serde_json::to_string(stored).unwrap();
    let back: twintune_store::TrialRecord = serde_json::from_str(&json).unwrap();
    assert_eq!(&back, stored);
}

#[test]
fn campaign_runs_every_phase_and_keeps_the_best_confirmed_mean() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    let mut phases = Vec::new();
    let mut sent: Vec<(String, Vec<f64>, Option<f64>)> = Vec::new();
    // initial, validate, three refine trials (250 and 200 accepted), then
    // re-runs: the refined point (luckily 200 in refinement) costs 260,
    // 270, 280 when it runs again, the simulated optimum 250, 255, 245.
    let mut costs = [
        500.0, 300.0, 250.0, 400.0, 200.0, 260.0, 250.0, 270.0, 255.0, 280.0, 245.0, 900.0,
    ]
    .into_iter();
    while let Some(j) = next_trial_job(&mut core) {
        let t = trial_of(&j).unwrap();
        assert_eq!(t.params.len(), 8);
        assert!(
            core.rig_job("rig-a", 9).is_none(),
            "one job at a time per rig"
        );
        let commit = trial_result(&mut core, &j, costs.next().unwrap());
        let stored = &commit.campaigns[0].trials[0];
        assert_eq!(stored.state, TrialState::Done);
        assert_eq!(stored.trace.len(), 4);
        phases.push(stored.phase.clone());
        sent.push((stored.phase.clone(), t.params.clone(), t.prune_above));
    }
    assert_eq!(
        phases,
        [
            "initial", "validate", "refine", "refine", "refine", "confirm", "confirm", "confirm",
            "confirm", "confirm", "confirm", "check"
        ]
    );
    let validated = sent[1].1.clone();
    let refined = sent[4].1.clone();
    let confirms: Vec<&Vec<f64>> = sent
        .iter()
        .filter(|s| s.0 == "confirm")
        .map(|s| &s.1)
        .collect();
    assert_eq!(
        confirms,
        [
            &refined, &validated, &refined, &validated, &refined, &validated
        ],
        "interleaved, the refined best first"
    );
    assert!(
        sent.iter()
            .filter(|s| s.0 == "refine")
            .all(|s| s.2.is_some()),
        "refinement trials carry a prune limit"
    );
    assert!(
        sent.iter()
            .filter(|s| s.0 != "refine")
            .all(|s| s.2.is_none()),
        "confirmations and the other trials are never pruned"
    );
    // the first refine trial is limited by the validated cost, + 25 %
    assert_eq!(sent[2].2, Some(300.0 * 1.25));
    let c = &core.campaigns["c"];
    assert_eq!(c.record.state, CampaignState::Done);
    let run = c.rig.as_ref().unwrap();
    let p = &run.progress;
    assert_eq!(p.initial_cost, Some(500.0));
    assert_eq!(p.validated_cost, Some(300.0));
    let (final_cost, final_params) = run.final_best();
    assert_eq!(
        final_cost,
        Some(250.0),
        "the best mean of re-runs, not the luckiest refinement trial (200)"
    );
    assert_eq!(final_params, validated);
    let confirmed = run.confirmed().unwrap();
    assert_eq!(confirmed.runs, 3);
    assert!((confirmed.sd_cost - 5.0).abs() < 1e-9);
    assert_eq!(sent[11].1, validated, "the check runs the confirmed winner");
    assert_eq!(p.trials_done, 12);
    assert_eq!(run.plan.trials_planned(), 12);
    assert_eq!(run.trials_planned(), 12);
    assert_eq!(p.collection_pulses, 120);
    assert_eq!(p.trial_iterations, 12 * 40);
    assert_eq!(p.iteration_ms, 3000);
    let check = &c.rig.as_ref().unwrap().progress;
    assert_eq!(
        check.check_cost,
        Some(900.0),
        "the check does not change the final cost"
    );
}

#[test]
fn candidates_within_noise_are_confirmed_in_more_rounds_and_the_count_follows() {
    let mut spec = spec(AbortPolicy::Skip);
    spec.rig.as_mut().unwrap().confirm.max_repeats = Some(5);
    let mut core = core_with(spec);
    collect_and_train(&mut core);
    optimize(&mut core);
    // initial, validate, three refine trials, then confirmations 1 apart at
    // a spread of 20: never separated, so 5 rounds of 2, then the check
    let mut costs = [500.0, 300.0, 250.0, 400.0, 200.0].into_iter();
    let mut phases = Vec::new();
    let mut planned = Vec::new();
    while let Some(j) = next_trial_job(&mut core) {
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        let phase = running_phase(&core);
        planned.push(run.trials_planned());
        let cost = match (phase.as_str(), costs.next()) {
            (_, Some(c)) => c,
            ("confirm", None) => {
                let confirm = run.progress.confirm.as_ref().unwrap();
                let i = run.progress.running.as_ref().unwrap().confirm.unwrap();
                let k = confirm.candidates[i].runs.len();
                250.0 + i as f64 + [0.0, 20.0, -20.0, 10.0, -10.0][k]
            }
            _ => 900.0,
        };
        trial_result(&mut core, &j, cost);
        phases.push(phase);
    }
    let confirms = phases.iter().filter(|p| *p == "confirm").count();
    assert_eq!(confirms, 10, "5 re-runs each, the cap");
    assert_eq!(phases.last().map(String::as_str), Some("check"));
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(run.trials_planned(), 16);
    assert_eq!(run.progress.trials_done, 16);
    // the plan's bound before the confirm stage, then 3 rounds, then one
    // more each time the finished rounds leave them within noise
    let mut want = vec![16; 5];
    want.extend([12; 6]);
    want.extend([14; 2]);
    want.extend([16; 3]);
    assert_eq!(planned, want, "trials planned as each trial started");
    assert_eq!(run.confirmed().unwrap().runs, 5);
}

#[test]
fn adaptive_collection_collects_in_chunks_until_the_model_stops_improving() {
    let mut sp = spec(AbortPolicy::Skip);
    let plan = sp.rig.as_mut().unwrap();
    plan.collect.samples = 400;
    plan.collect.chunk = Some(100);
    let mut core = core_with(sp);
    // held-out errors at 100, 200, 300 samples: the third chunk gains
    // 0.05 against a standard error of 0.14: stop there
    let mut errors = [(8.0, 0.1), (4.0, 0.1), (3.95, 0.1)].into_iter();
    let mut asked = Vec::new();
    loop {
        let j = job(&mut core);
        let RigWork::Collect(cj) = &j.work else {
            break;
        };
        asked.push(cj.samples);
        let have = core.campaigns["c"].rig.as_ref().unwrap().samples.len();
        let mut chunk = samples(cj.samples as usize);
        for (k, s) in chunk.iter_mut().enumerate() {
            s.position_um = (have + k) as f64;
        }
        core.rig_collect_progress("rig-a", &j.job_id, &chunk)
            .unwrap();
        let (_, commit) = core.rig_result("rig-a", &done(&j.job_id, 0.0)).unwrap();
        let (info, data) = &commit.artifacts[0];
        assert_eq!(info.kind, ArtifactKind::Dataset);
        assert_eq!(
            data.iter().filter(|b| **b == b'\n').count(),
            have + cj.samples as usize + 1,
            "each checkpoint's dataset holds everything collected so far"
        );
        assert!(
            commit.campaigns.iter().all(|c| !c.drop_samples),
            "the samples stay stored while more may be collected"
        );
        let t = core.train_job(1).expect("training after each chunk");
        let (err, se) = errors.next().unwrap();
        let (_, commit) = core
            .train_result(&trained(
                &t.job_id,
                &format!("m{}", asked.len()),
                vec![1, 2, 3, asked.len() as u8],
                (err, se),
            ))
            .unwrap();
        let phase = core.campaigns["c"].phase();
        if phase == Phase::Optimize {
            assert_eq!(commit.artifacts.len(), 1, "only the final model is stored");
            assert_eq!(commit.crystal_models.len(), 1);
            assert!(commit.campaigns.iter().all(|c| c.drop_samples));
            break;
        }
        assert_eq!(phase, Phase::Collect);
        assert!(commit.artifacts.is_empty() && commit.crystal_models.is_empty());
    }
    assert_eq!(asked, [100, 100, 100], "stopped below the cap of 400");
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(run.samples_collected(), 300);
    let p = &run.progress;
    assert_eq!(p.collection_pulses, 300);
    assert_eq!(p.model_id, "m3");
    assert_eq!(
        p.learning_curve
            .iter()
            .map(|l| l.samples)
            .collect::<Vec<_>>(),
        [100, 200, 300]
    );
}

#[test]
fn a_pruned_trial_is_stored_as_pruned_and_never_confirmed_or_completed() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    let mut pruned_params = None;
    let mut n = 0;
    while let Some(j) = next_trial_job(&mut core) {
        let t = trial_of(&j).unwrap().clone();
        n += 1;
        // the first refinement trial stops at its limit
        let prune = n == 3;
        if prune {
            assert!(t.prune_above.is_some());
            pruned_params = Some(t.params.clone());
        }
        let cost = if prune { 380.0 } else { 300.0 };
        let commit = trial_result_pruned(&mut core, &j, cost, prune);
        let stored = &commit.campaigns[0].trials[0];
        if prune {
            assert_eq!(stored.state, TrialState::Pruned);
            assert_eq!(stored.trace.len(), 4, "the partial trace is kept");
            assert_eq!(stored.cost, Some(380.0), "the partial cost is kept");
        } else {
            assert_eq!(stored.state, TrialState::Done);
            assert_ne!(
                Some(&stored.params),
                pruned_params.as_ref().filter(|_| stored.phase == "confirm")
            );
        }
    }
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(run.progress.pruned_params.len(), 1);
    let confirm = run.progress.confirm.as_ref().unwrap();
    assert!(
        confirm
            .candidates
            .iter()
            .all(|c| Some(&c.params) != pruned_params.as_ref()),
        "a pruned point is never a candidate"
    );
    // its partial iterations count as rig time
    assert_eq!(run.progress.trial_iterations, (n - 1) * 40 + 4);
}

#[test]
fn refinement_trials_run_two_periods_and_are_scored_at_the_whole_length() {
    let mut sp = spec(AbortPolicy::Skip);
    sp.iterations = 100; // five periods of 20
    let mut core = core_with(sp);
    collect_and_train(&mut core);
    optimize(&mut core);
    let mut sent = Vec::new();
    // initial 200 over 40 iterations (500 over the run), validate 300
    // over 100; a refinement trial of 40 iterations costing 100 is 250
    // over the whole run: accepted
    let mut costs = [200.0, 300.0, 100.0, 200.0, 200.0].into_iter();
    while let Some(j) = next_trial_job(&mut core) {
        let t = trial_of(&j).unwrap().clone();
        let phase = running_phase(&core);
        trial_result(&mut core, &j, costs.next().unwrap_or(280.0));
        sent.push((phase, t.iterations, t.prune_above));
    }
    for (phase, iterations, limit) in &sent {
        if phase == "refine" {
            assert_eq!(*iterations, 40, "two periods");
            assert!(limit.is_some());
        } else if phase == "initial" {
            assert_eq!(*iterations, 40, "P[0] runs as long as a refinement");
            assert!(limit.is_none(), "P[0] is not pruned");
        } else {
            assert_eq!(*iterations, 100, "{phase} runs the whole reference");
        }
    }
    let p = &core.campaigns["c"].rig.as_ref().unwrap().progress;
    assert_eq!(p.initial_cost, Some(500.0), "P[0] in whole-run units");
    // the first refinement's limit: 300 * 1.25 over 40 of 100 iterations
    assert!((sent[2].2.unwrap() - 300.0 * 1.25 * 0.4).abs() < 1e-9);
    // the second's: the accepted 250 (100 scaled), + 25 %, scaled back
    assert!((sent[3].2.unwrap() - 250.0 * 1.25 * 0.4).abs() < 1e-9);
}

#[test]
fn a_pruned_result_for_a_trial_sent_without_a_limit_fails_it() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    let j = next_trial_job(&mut core).unwrap();
    assert_eq!(
        trial_of(&j).unwrap().prune_above,
        None,
        "P[0] is not pruned"
    );
    let commit = trial_result_pruned(&mut core, &j, 10.0, true);
    let stored = &commit.campaigns[0].trials[0];
    assert_eq!(stored.state, TrialState::Failed);
    assert!(
        stored.message.contains("without a prune limit"),
        "{}",
        stored.message
    );
}

#[test]
fn a_restart_during_confirm_resumes_without_re_running_a_finished_confirmation() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    let mut sent: Vec<(u64, String)> = Vec::new();
    let mut confirms_done = 0;
    // run until two confirmations are done and a third is on the rig
    loop {
        let j = next_trial_job(&mut core).unwrap();
        let phase = running_phase(&core);
        if phase == "confirm" && confirms_done == 2 {
            break;
        }
        // each trial cheaper than the last: refinement moves, two candidates
        let t = trial_result(&mut core, &j, 400.0 - sent.len() as f64);
        sent.push((t.campaigns[0].trials[0].index, phase.clone()));
        if phase == "confirm" {
            confirms_done += 1;
        }
    }
    // A new coordinator from what was stored (the record is what every
    // commit wrote), the running confirmation left aborted.
    let old = &core.campaigns["c"];
    let (record, spec) = (old.record.clone(), old.spec.clone());
    let opts = old.optimizers.clone();
    let mut c = Campaign::new(record, spec, opts, old.applied, old.failed).unwrap();
    let commit = recover(&mut c).expect("the running trial is aborted");
    let aborted = &commit.campaigns[0].trials[0];
    assert_eq!(aborted.state, TrialState::Aborted);
    assert_eq!(aborted.phase, "confirm");
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(c);
    core.rig_connected(rig_info(), 9, None);
    let mut after = Vec::new();
    while let Some(j) = next_trial_job(&mut core) {
        let phase = running_phase(&core);
        let t = trial_result(&mut core, &j, 300.0);
        after.push((t.campaigns[0].trials[0].index, phase));
    }
    let confirms_after = after.iter().filter(|a| a.1 == "confirm").count();
    assert_eq!(
        confirms_after, 3,
        "of six confirmations two were done and one aborted: three are left"
    );
    assert!(
        after.iter().all(|a| a.0 > sent.last().unwrap().0 + 1),
        "new trial indices only"
    );
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    let confirm = run.progress.confirm.as_ref().unwrap();
    assert_eq!(confirm.started, 6);
    assert_eq!(
        confirm
            .candidates
            .iter()
            .map(|c| c.runs.len())
            .sum::<usize>(),
        6
    );
    assert_eq!(
        confirm
            .candidates
            .iter()
            .flat_map(|c| &c.runs)
            .filter(|r| r.is_none())
            .count(),
        1,
        "the aborted confirmation is recorded as such, not run again"
    );
    assert_eq!(core.campaigns["c"].record.state, CampaignState::Done);
}

/// Collection, training and optimisation, then the first rig trial with
/// `rows` of its trace streamed.
fn first_trial_with_rows(core: &mut Core, rows: usize) -> RigJob {
    collect_and_train(core);
    optimize(core);
    let j = job(core);
    core.rig_trial_progress("rig-a", &j.job_id, &vec![row(); rows]);
    j
}

/// A result of job `job_id` arriving now changes nothing.
fn late_result_is_ignored(core: &mut Core, job_id: &str) -> bool {
    let r = done(job_id, 0.0);
    core.rig_result("rig-a", &r).is_none()
}

#[test]
fn a_lost_rig_aborts_its_trial_once_and_the_campaign_waits_for_it() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    let j = first_trial_with_rows(&mut core, 3);
    let (_, commit) = core.rig_lost("rig-a", 9).unwrap();
    let t = &commit.campaigns[0].trials[0];
    assert_eq!(t.state, TrialState::Aborted);
    assert_eq!(t.phase, "initial");
    assert_eq!(t.trace.len(), 3, "the partial trace is kept");
    assert!(
        core.rig_job("rig-a", 9).is_none(),
        "offline rig gets nothing"
    );
    // Its late result is ignored.
    assert!(late_result_is_ignored(&mut core, &j.job_id));
    core.rig_connected(rig_info(), 10, None);
    let (next, _) = core.rig_job("rig-a", 10).map(Next::split).unwrap();
    let Some(RigWork::Trial(_)) = next.map(|j| j.work) else {
        panic!("a trial")
    };
    let p = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(
        p.progress.running.as_ref().unwrap().phase,
        TrialKind::Validate,
        "skip: not re-run"
    );
    assert_eq!(p.progress.initial_cost, None);
}

#[test]
fn an_operator_estop_aborts_the_trial_holds_the_rig_and_the_campaign_waits() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    assert_eq!(
        core.rig_estop("rig-x", "test"),
        Err(EstopError::UnknownRig("rig-x".into()))
    );
    let j = first_trial_with_rows(&mut core, 4);
    let running = core.running_trial_of("c").expect("a trial runs");
    assert_eq!((running.rig.as_str(), running.rows.len()), ("rig-a", 4));
    let (cid, commit) = core
        .rig_estop("rig-a", "smoke")
        .unwrap()
        .expect("a trial ended");
    assert_eq!(cid, "c");
    let t = &commit.campaigns[0].trials[0];
    assert_eq!(t.state, TrialState::Aborted);
    assert_eq!(t.trace.len(), 4, "the partial trace is kept");
    assert!(
        t.message.contains("e-stopped by the operator: smoke"),
        "{}",
        t.message
    );
    assert!(core.running_trial_of("c").is_none());
    // the agent is told once, on its own session only
    assert_eq!(core.take_estop("rig-a", 8), None);
    assert_eq!(core.take_estop("rig-a", 9).as_deref(), Some("smoke"));
    assert_eq!(core.take_estop("rig-a", 9), None);
    // nothing more goes to the rig, its late result changes nothing
    assert!(core.rig_job("rig-a", 9).is_none(), "a held rig gets no job");
    assert!(late_result_is_ignored(&mut core, &j.job_id));
    let waiting = core.waiting_message(&core.campaigns["c"]).unwrap();
    assert!(waiting.starts_with("waiting: rig rig-a"), "{waiting}");
    assert_eq!(core.rig_state_labels(), ["e-stopped"]);
    // telemetry from before the stop does not lift it
    core.rig_telemetry("rig-a", 9, twintune_campaign::RigTelemetry::default());
    assert!(core.rig_job("rig-a", 9).is_none());
    // an agent that still holds it comes back held
    core.rig_connected(
        rig_info(),
        10,
        Some("e-stopped by the operator: smoke".into()),
    );
    assert!(core.rig_job("rig-a", 10).is_none());
    // restarted with --reset-estop: the campaign goes on where it was
    core.rig_connected(rig_info(), 11, None);
    let (next, _) = core.rig_job("rig-a", 11).map(Next::split).unwrap();
    assert!(matches!(next.map(|j| j.work), Some(RigWork::Trial(_))));
    assert_eq!(core.waiting_message(&core.campaigns["c"]), None);
    // an offline rig cannot be stopped from here
    core.rig_lost("rig-a", 11).unwrap();
    assert_eq!(
        core.rig_estop("rig-a", "late"),
        Err(EstopError::Offline("rig-a".into()))
    );
}

#[test]
fn collected_samples_are_committed_as_they_arrive_and_a_restart_resumes_from_them() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    let j = job(&mut core);
    // (a store overwrites the counts with those of any commit)
    core.campaigns.get_mut("c").unwrap().applied = 7;
    let mut stored: Vec<SampleChunk> = Vec::new();
    for k in 0..2 {
        let mut chunk = samples(30);
        chunk[0].position_um = f64::NAN; // dropped, never stored
        let commit = core
            .rig_collect_progress("rig-a", &j.job_id, &chunk)
            .expect("samples to store");
        let c = &commit.campaigns[0];
        assert_eq!(c.id, "c");
        assert_eq!(
            (c.applied, c.failed),
            (7, 0),
            "the counts a store writes with every commit are the campaign's"
        );
        assert!(c.record.is_none());
        assert_eq!(c.samples.len(), 1);
        assert_eq!(c.samples[0].start, 29 * k, "absolute start index");
        assert_eq!(c.samples[0].samples.len(), 29);
        assert!(!c.drop_samples, "a chunk mid-collection keeps the rest");
        stored.extend(c.samples.iter().cloned());
    }
    // a stale job id stores nothing
    assert!(
        core.rig_collect_progress("rig-a", "old", &samples(5))
            .is_none()
    );
    // A new coordinator: the campaign as stored, its samples from the store.
    let mut core = core_with(spec(AbortPolicy::Skip));
    let all: Vec<CollectedSample> = stored.iter().flat_map(|c| c.samples.clone()).collect();
    core.campaigns
        .get_mut("c")
        .unwrap()
        .rig
        .as_mut()
        .unwrap()
        .set_samples(&all);
    let j = job(&mut core);
    let RigWork::Collect(cj) = &j.work else {
        panic!("the collection goes on: {j:?}")
    };
    assert_eq!(cj.samples, 120 - 58, "only what is missing");
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(run.samples_collected(), 58);
}

/// Found by the nemesis: a device link cut and healed mid-collection (or
/// just before its first pulse) ended the job with a device error, and the
/// campaign failed with its samples.
#[test]
fn a_collection_stopped_by_device_errors_resumes_until_three_in_a_row_collect_nothing() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    let j = job(&mut core);
    core.rig_collect_progress("rig-a", &j.job_id, &samples(40))
        .unwrap();
    let lost = |id: &str| JobResult {
        job_id: id.to_string(),
        outcome: Err("device: device closed the connection before answering FIRE 10".into()),
    };
    core.rig_result("rig-a", &lost(&j.job_id)).unwrap();
    assert_eq!(core.campaigns["c"].record.state, CampaignState::Running);
    let j = job(&mut core);
    let RigWork::Collect(cj) = &j.work else {
        panic!("the collection goes on: {j:?}")
    };
    assert_eq!(cj.samples, 120 - 40, "only what is missing");
    // Jobs that collect nothing before their error: tried again twice...
    let mut j = j;
    for _ in 0..2 {
        core.rig_result("rig-a", &lost(&j.job_id)).unwrap();
        assert_eq!(core.campaigns["c"].record.state, CampaignState::Running);
        j = job(&mut core);
    }
    // ...and the third in a row fails the campaign: the device is broken.
    core.rig_result("rig-a", &lost(&j.job_id)).unwrap();
    let c = &core.campaigns["c"];
    assert_eq!(c.record.state, CampaignState::Failed);
    assert!(
        c.record.message.contains("collection on rig rig-a failed"),
        "{}",
        c.record.message
    );
}

/// Found by the nemesis: a job that ended on the device's own e-stop (one a
/// drained agent could not clear) failed, and with it the collection's
/// campaign. With the hold in the telemetry before the result, the job is
/// written off as held and the campaign waits for --reset-estop.
#[test]
fn a_job_ended_by_an_estop_its_agent_holds_is_written_off_and_the_campaign_waits() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    let j = job(&mut core);
    core.rig_collect_progress("rig-a", &j.job_id, &samples(10))
        .unwrap();
    let hold = "pulse of 10 V refused: device answered FIRE 10: ERR ESTOP";
    core.rig_telemetry(
        "rig-a",
        9,
        twintune_campaign::RigTelemetry {
            hold: hold.into(),
            ..Default::default()
        },
    );
    let refused = JobResult {
        job_id: j.job_id.clone(),
        outcome: Err(format!("{hold}; rig e-stopped")),
    };
    core.rig_result("rig-a", &refused).unwrap();
    let c = &core.campaigns["c"];
    assert_eq!(
        c.record.state,
        CampaignState::Running,
        "{}",
        c.record.message
    );
    assert_eq!(
        c.rig.as_ref().unwrap().samples_collected(),
        10,
        "the samples stay"
    );
    let waiting = core.waiting_message(c).unwrap();
    assert!(waiting.contains("--reset-estop"), "{waiting}");
    assert!(core.rig_job("rig-a", 9).is_none(), "a held rig gets no job");
    // the agent restarted with --reset-estop: the collection goes on
    core.rig_connected(rig_info(), 10, None);
    let j = job_on(&mut core, 10);
    let RigWork::Collect(cj) = &j.work else {
        panic!("the collection goes on: {j:?}")
    };
    assert_eq!(cj.samples, 120 - 10);
}

/// Found by the nemesis: with the store away, an agent's hello waited past
/// its 10 s welcome timeout; it connected again, and when the store came
/// back both sessions registered, the stale one last: the rig was its, and
/// once it closed, offline, while the live session waited for ever.
#[test]
fn a_stale_session_registering_after_a_newer_one_does_not_take_the_rig() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    // core_with registered conn 9; the agent's older, abandoned session is 5
    assert!(!core.rig_connected(rig_info(), 5, None), "refused");
    assert!(
        core.rig_lost("rig-a", 5).is_none(),
        "its end changes nothing"
    );
    let j = job(&mut core);
    assert!(
        matches!(j.work, RigWork::Collect(_)),
        "the live session works"
    );
}

/// The next job for rig-a on connection `conn` (phase changes applied).
fn job_on(core: &mut Core, conn: u64) -> RigJob {
    loop {
        let (job, _) = core.rig_job("rig-a", conn).map(Next::split).expect("a job");
        if let Some(job) = job {
            return job;
        }
    }
}

#[test]
fn rerun_policy_tries_the_aborted_parameters_again_as_a_new_trial() {
    let mut core = core_with(spec(AbortPolicy::Rerun));
    collect_and_train(&mut core);
    optimize(&mut core);
    let j = job(&mut core);
    core.rig_lost("rig-a", 9).unwrap();
    core.rig_connected(rig_info(), 10, None);
    let (_, commit) = core.rig_job("rig-a", 10).map(Next::split).unwrap();
    let t = &commit.campaigns[0].trials[0];
    assert_eq!(t.index, 1, "a new trial, the aborted one stays as it was");
    assert_eq!(t.phase, "initial");
    let RigWork::Trial(first) = j.work else {
        panic!()
    };
    assert_eq!(t.params, first.params);
}

#[test]
fn a_fresh_model_of_the_crystal_skips_collection_and_training() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    core.crystal_models.insert(
        "xtal-a".into(),
        CrystalModel {
            crystal: "xtal-a".into(),
            model_id: "old".into(),
            dataset_id: "d".into(),
            rig_id: "rig-a".into(),
            trained_unix_ms: now_ms() - 1000,
            teacher_forced_error_pct: 1.0,
            free_run_error_pct: 2.0,
            drift: None,
        },
    );
    let (j, _) = core.rig_job("rig-a", 9).map(Next::split).unwrap();
    assert!(j.is_none());
    assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
    assert_eq!(
        core.campaigns["c"].rig.as_ref().unwrap().progress.model_id,
        "old"
    );
    // Too old for a campaign that rebuilds after 0 days.
    let mut s = spec(AbortPolicy::Skip);
    s.rig.as_mut().unwrap().rebuild_after_days = 0.0;
    let mut core2 = core_with(s);
    core2.crystal_models = core.crystal_models.clone();
    let j = job(&mut core2);
    assert!(matches!(j.work, RigWork::Collect(_)));
}

#[test]
fn a_rig_below_the_loops_vmax_fails_the_campaign_with_a_clear_message() {
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train(&mut core);
    optimize(&mut core);
    core.rig_connected(
        RigInfo {
            vmax_volts: 100.0,
            ..rig_info()
        },
        11,
        None,
    );
    let (j, _) = core.rig_job("rig-a", 11).map(Next::split).unwrap();
    assert!(j.is_none());
    let c = &core.campaigns["c"];
    assert_eq!(c.record.state, CampaignState::Failed);
    assert!(
        c.record
            .message
            .contains("above rig rig-a's limit of 100 V"),
        "{}",
        c.record.message
    );
}

fn sim_to_real_spec() -> CampaignSpec {
    let mut s = spec(AbortPolicy::Skip);
    s.iterations = 100; // five periods of 20: refinement trials run 40
    let refine = &mut s.rig.as_mut().unwrap().refine;
    refine.method = "sim_to_real".into();
    refine.trials = 4;
    refine.rounds = Some(2);
    refine.search_evaluations = 8;
    s.validate().unwrap();
    s
}

/// A sim-to-real round's model (free-run error 2 %) and its search's finds.
fn searched(
    job_id: &str,
    model_id: &str,
    model: Vec<u8>,
    found: Vec<SearchCandidate>,
) -> TrainResult {
    let mut r = trained(job_id, model_id, model, (2.0, 0.0));
    r.outcome.as_mut().unwrap().candidates = found;
    r
}

fn found(params: Vec<f64>, cost: f64) -> SearchCandidate {
    SearchCandidate { params, cost }
}

/// Lines of a dataset CSV, its header included.
fn lines(csv: &[u8]) -> usize {
    csv.iter().filter(|b| **b == b'\n').count()
}

#[test]
fn sim_to_real_rounds_train_on_the_trials_traces_and_trial_what_the_search_found() {
    let mut core = core_with(sim_to_real_spec());
    collect_and_train(&mut core);
    optimize(&mut core);
    // P[0] and the validation, each streaming 4 rows: 3 pulse/after pairs.
    let j = next_trial_job(&mut core).unwrap();
    trial_result(&mut core, &j, 500.0);
    let j = next_trial_job(&mut core).unwrap();
    let validated = trial_of(&j).unwrap().params.clone();
    trial_result(&mut core, &j, 400.0);
    let mut datasets = Vec::new();
    let mut sent = Vec::new();
    for round in 1..=2u64 {
        // The round begins: the dataset grows by the traces, is stored,
        // and a worker gets it with a search around the incumbent.
        let (j, commit) = core.rig_job("rig-a", 9).map(Next::split).unwrap();
        assert!(j.is_none(), "a round starts with no rig job");
        let (info, data) = &commit.artifacts[0];
        assert_eq!(info.kind, ArtifactKind::Dataset);
        datasets.push(lines(data));
        assert_eq!(core.campaigns["c"].phase(), Phase::Train);
        let t = core.train_job(1).expect("the round's training job");
        assert_eq!(t.compare_samples, 0);
        let s = t.search.clone().expect("a round's job searches");
        assert_eq!((s.chains, s.budget), (4, 2), "two chains per candidate");
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        let (incumbent, _) = run.refine_best().unwrap();
        assert_eq!(s.center, incumbent);
        for i in 0..8 {
            assert!(s.lower[i] <= s.center[i] && s.center[i] <= s.upper[i]);
        }
        // The search comes back with the incumbent itself (already
        // measured, skipped) and three new points; two are trialled.
        let new = |k: f64| {
            let mut p = s.center.clone();
            p[0] = (p[0] + 0.01 * k).min(s.upper[0]);
            p[1] = s.lower[1] + 0.1 * k;
            p
        };
        let (_, commit) = core
            .train_result(&searched(
                &t.job_id,
                &format!("corrected{round}"),
                vec![round as u8],
                vec![
                    found(s.center.clone(), 300.0),
                    found(new(1.0), 310.0),
                    found(new(2.0), 320.0),
                    found(new(3.0), 330.0),
                ],
            ))
            .unwrap();
        assert!(
            commit.crystal_models.is_empty(),
            "the crystal's model stays the collection's"
        );
        assert_eq!(commit.artifacts[0].0.kind, ArtifactKind::Model);
        assert_eq!(core.campaigns["c"].phase(), Phase::Refine);
        for k in 1..=2 {
            let j = next_trial_job(&mut core).unwrap();
            let trial = trial_of(&j).unwrap();
            assert_eq!(trial.params, new(k as f64), "the search's order");
            assert_eq!(trial.iterations, 40, "refinement trials are short");
            sent.push(trial.params.clone());
            trial_result(&mut core, &j, 100.0 * round as f64 + k as f64);
        }
    }
    // The collection (121 lines), then 2 x 3 pairs; then 2 x 3 more.
    assert_eq!(datasets, vec![127, 133]);
    // Four refinement trials, then the confirm stage: the best measured
    // (round 1's first) and the simulated optimum.
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    assert_eq!(run.progress.sim_to_real.as_ref().unwrap().trials, 4);
    let j = next_trial_job(&mut core).unwrap();
    let running = core.campaigns["c"]
        .rig
        .as_ref()
        .unwrap()
        .progress
        .running
        .clone();
    assert_eq!(running.unwrap().phase, TrialKind::Confirm);
    let confirm = core.campaigns["c"]
        .rig
        .as_ref()
        .unwrap()
        .progress
        .confirm
        .clone()
        .unwrap();
    let sources: Vec<&[f64]> = confirm
        .candidates
        .iter()
        .map(|c| c.params.as_slice())
        .collect();
    assert_eq!(sources, vec![sent[0].as_slice(), validated.as_slice()]);
    assert!(trial_of(&j).unwrap().prune_above.is_none());
}

#[test]
fn a_restart_mid_round_keeps_the_rounds_queue_and_needs_the_dataset_again() {
    let mut core = core_with(sim_to_real_spec());
    collect_and_train(&mut core);
    optimize(&mut core);
    for cost in [500.0, 400.0] {
        let j = next_trial_job(&mut core).unwrap();
        trial_result(&mut core, &j, cost);
    }
    core.rig_job("rig-a", 9).unwrap();
    let t = core.train_job(1).unwrap();
    let s = t.search.unwrap();
    let mut a = s.center.clone();
    a[1] = s.lower[1];
    let mut b = s.center.clone();
    b[1] = s.upper[1];
    core.train_result(&searched(
        &t.job_id,
        "corrected1",
        vec![1],
        vec![found(a.clone(), 1.0), found(b.clone(), 2.0)],
    ))
    .unwrap();
    let j = next_trial_job(&mut core).unwrap();
    assert_eq!(trial_of(&j).unwrap().params, a);
    trial_result(&mut core, &j, 350.0);
    // A new coordinator from the stored record.
    let old = &core.campaigns["c"];
    let (record, spec) = (old.record.clone(), old.spec.clone());
    let mut c = Campaign::new(
        record,
        spec,
        old.optimizers.clone(),
        old.applied,
        old.failed,
    )
    .unwrap();
    assert!(recover(&mut c).is_none(), "no trial was running");
    let run = c.rig_mut().unwrap();
    assert!(run.needs_dataset(), "a round to come extends the dataset");
    run.set_dataset(b"voltage_v,position_um,t_ms\n1,2,3\n".to_vec());
    let mut core = Core::new(64, Duration::from_secs(5));
    core.insert(c);
    core.rig_connected(rig_info(), 9, None);
    let j = next_trial_job(&mut core).unwrap();
    assert_eq!(trial_of(&j).unwrap().params, b, "the queue survived");
    trial_result(&mut core, &j, 360.0);
    let (j, commit) = core.rig_job("rig-a", 9).map(Next::split).unwrap();
    assert!(j.is_none());
    // the stored dataset, then the traces of the two trials of round 1
    assert_eq!(lines(&commit.artifacts[0].1), 2 + 6);
}

/// A coordinator that starts from a stored record whose trial was left
/// running (it died mid-trial): [`recover`] stores that trial as aborted,
/// clears it from the record, and the campaign goes on without sending it
/// again under `skip`, or sends its parameters again as a new trial under
/// `rerun`.
#[test]
fn recover_stores_a_trial_left_running_as_aborted_and_never_resends_it_under_skip() {
    for policy in [AbortPolicy::Skip, AbortPolicy::Rerun] {
        let mut core = core_with(spec(policy));
        collect_and_train(&mut core);
        optimize(&mut core);
        let j = next_trial_job(&mut core).unwrap();
        let sent = trial_of(&j).unwrap().params.clone();
        // What the store holds: the record the dispatching commit wrote.
        let old = &core.campaigns["c"];
        let stored = old.record.clone();
        let running: serde_json::Value = stored.rig.clone().unwrap()["running"].clone();
        assert!(!running.is_null(), "the record has the trial as running");
        let mut c = Campaign::new(
            stored,
            old.spec.clone(),
            old.optimizers.clone(),
            old.applied,
            old.failed,
        )
        .unwrap();
        let commit = recover(&mut c).expect("the running trial is aborted");
        let cc = &commit.campaigns[0];
        assert_eq!(cc.trials.len(), 1, "{policy:?}");
        let t = &cc.trials[0];
        assert_eq!(t.state, TrialState::Aborted);
        assert_eq!(t.phase, "initial");
        assert_eq!(t.params, sent);
        assert!(t.message.contains("restarted"), "{}", t.message);
        let rig = cc
            .record
            .as_ref()
            .expect("the record is rewritten")
            .rig
            .clone();
        assert!(
            rig.unwrap()["running"].is_null(),
            "{policy:?}: the stored record no longer has a trial running"
        );
        assert!(
            recover(&mut c).is_none(),
            "recovering twice aborts nothing more"
        );

        let mut core = Core::new(64, Duration::from_secs(5));
        core.insert(c);
        core.rig_connected(rig_info(), 9, None);
        let next = next_trial_job(&mut core).unwrap();
        assert_ne!(next.job_id, j.job_id, "a new job, never the old one resent");
        let phase = core.campaigns["c"]
            .rig
            .as_ref()
            .unwrap()
            .progress
            .running
            .as_ref()
            .unwrap()
            .phase;
        match policy {
            AbortPolicy::Skip => assert_eq!(phase, TrialKind::Validate, "skip: not run again"),
            AbortPolicy::Rerun => {
                assert_eq!(phase, TrialKind::Initial, "rerun: run again");
                assert_eq!(trial_of(&next).unwrap().params, sent);
            }
        }
    }
}

fn model_check_spec(center: twintune_campaign::PanelCenter, repeats: u64) -> CampaignSpec {
    let mut s = spec(AbortPolicy::Skip);
    s.rig.as_mut().unwrap().model_check = twintune_campaign::ModelCheckPlan {
        panel: 3,
        repeats,
        center,
        ..Default::default()
    };
    s
}

/// Campaign "c"'s model check as it stands.
fn panel_progress(core: &Core) -> super::run::PanelProgress {
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    run.progress.model_check.clone().expect("a drawn panel")
}

/// The phases of the trials that follow, to the end, with their parameters.
fn trials_to_the_end(core: &mut Core) -> Vec<(String, Vec<f64>)> {
    let mut out = Vec::new();
    while let Some(j) = next_trial_job(core) {
        let params = trial_of(&j).unwrap().params.clone();
        let commit = trial_result(core, &j, 300.0);
        out.push((commit.campaigns[0].trials[0].phase.clone(), params));
    }
    out
}

#[test]
fn a_model_check_around_the_optimum_runs_its_interleaved_panel_before_validation() {
    let mut core = core_with(model_check_spec(twintune_campaign::PanelCenter::Optimum, 2));
    let planned = core.campaigns["c"].rig.as_ref().unwrap().trials_planned();
    assert_eq!(
        planned,
        1 + 1 + 3 + 2 * 3 + 1 + 6,
        "the panel's runs are planned"
    );
    collect_and_train(&mut core);
    assert!(
        core.rig_job("rig-a", 9).is_none(),
        "no optimum to check around before the simulated phase ends"
    );
    optimize(&mut core);
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    let optimum = run.progress.validated_params.clone();
    let iterations_before = run.progress.trial_iterations;
    let trials = trials_to_the_end(&mut core);
    let phases: Vec<&str> = trials.iter().map(|t| t.0.as_str()).collect();
    assert_eq!(
        &phases[..8],
        ["model_check"; 6]
            .iter()
            .chain(&["initial", "validate"])
            .copied()
            .collect::<Vec<_>>()
    );
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    let panel = &run.progress.model_check.as_ref().unwrap().controllers;
    assert_eq!(panel.len(), 3);
    assert_eq!(panel[0], optimum, "controller 0 is the simulated optimum");
    assert_ne!(panel[1], panel[2], "the others are drawn around it");
    let sent: Vec<&Vec<f64>> = trials[..6].iter().map(|t| &t.1).collect();
    assert_eq!(
        sent,
        [
            &panel[0], &panel[1], &panel[2], &panel[0], &panel[1], &panel[2]
        ],
        "the repeats interleave"
    );
    assert_eq!(trials[7].1, optimum, "the validation trial runs as before");
    let mc = run.progress.model_check.as_ref().unwrap();
    assert_eq!((mc.started, mc.finished, mc.runs()), (6, 6, 6));
    assert_eq!(
        run.progress.trial_iterations - iterations_before,
        40 * trials.len() as u64,
        "the panel's runs count in the rig time"
    );
    assert_eq!(core.campaigns["c"].record.state, CampaignState::Done);
}

#[test]
fn a_model_check_around_the_start_runs_on_the_rig_while_the_workers_search() {
    let mut core = core_with(model_check_spec(twintune_campaign::PanelCenter::Start, 1));
    collect_and_train(&mut core);
    let start = core.campaigns["c"].spec.start.values().to_vec();
    let first = next_trial_job(&mut core).expect("a panel run during the simulated phase");
    assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
    assert_eq!(running_phase(&core), "model_check");
    assert_eq!(
        trial_of(&first).unwrap().params,
        start,
        "controller 0 is P[0]"
    );
    trial_result(&mut core, &first, 300.0);
    let second = next_trial_job(&mut core).unwrap();
    assert_eq!(running_phase(&core), "model_check");
    // the simulated phase ends while a panel run is out: it finishes first
    optimize(&mut core);
    trial_result(&mut core, &second, 300.0);
    // stored and restored, the panel goes on where it was
    let run = core.campaigns["c"].rig.as_ref().unwrap();
    let json = serde_json::to_value(&run.progress).unwrap();
    let back: super::run::RigProgress = serde_json::from_value(json).unwrap();
    assert_eq!(back, run.progress);
    let trials = trials_to_the_end(&mut core);
    let phases: Vec<&str> = trials.iter().map(|t| t.0.as_str()).collect();
    assert_eq!(&phases[..3], ["model_check", "initial", "validate"]);
    let mc = panel_progress(&core);
    assert_eq!((mc.started, mc.finished), (3, 3));
    assert_eq!(trials[0].1, mc.controllers[2]);
    assert_eq!(core.campaigns["c"].record.state, CampaignState::Done);
}

#[test]
fn with_its_panel_done_a_campaign_in_the_simulated_phase_waits_and_is_not_finished() {
    let mut core = core_with(model_check_spec(twintune_campaign::PanelCenter::Start, 1));
    collect_and_train(&mut core);
    for _ in 0..3 {
        let j = next_trial_job(&mut core).unwrap();
        trial_result(&mut core, &j, 300.0);
    }
    assert!(
        core.rig_job("rig-a", 9).is_none(),
        "nothing more for the rig"
    );
    assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
    assert_eq!(core.campaigns["c"].record.state, CampaignState::Running);
    optimize(&mut core);
    assert_eq!(trials_to_the_end(&mut core)[0].0, "initial");
}

#[test]
fn an_aborted_panel_run_is_written_off_under_skip_and_run_again_under_rerun() {
    for policy in [AbortPolicy::Skip, AbortPolicy::Rerun] {
        let mut s = model_check_spec(twintune_campaign::PanelCenter::Start, 1);
        s.rig.as_mut().unwrap().abort_policy = policy;
        let mut core = core_with(s);
        collect_and_train(&mut core);
        let first = next_trial_job(&mut core).unwrap();
        core.rig_lost("rig-a", 9).unwrap();
        core.rig_connected(rig_info(), 10, None);
        let (again, commit) = core.rig_job("rig-a", 10).map(Next::split).unwrap();
        let sent = trial_of(again.as_ref().unwrap()).unwrap().params.clone();
        let t = &commit.campaigns[0].trials[0];
        assert_eq!((t.index, t.phase.as_str()), (1, "model_check"));
        let mc = panel_progress(&core);
        match policy {
            AbortPolicy::Skip => {
                assert_eq!(sent, mc.controllers[1], "the next controller");
                assert_eq!((mc.started, mc.finished), (2, 1));
            }
            AbortPolicy::Rerun => {
                assert_eq!(sent, trial_of(&first).unwrap().params, "the same run again");
                assert_eq!((mc.started, mc.finished), (1, 0));
            }
        }
        let mut j = again.unwrap();
        loop {
            trial_result(&mut core, &j, 300.0);
            if core.campaigns["c"].phase() != Phase::Optimize {
                break;
            }
            match core.rig_job("rig-a", 10).map(Next::split) {
                Some((Some(next), _)) => j = next,
                _ => break,
            }
        }
        let mc = panel_progress(&core);
        assert!(mc.finished(), "{policy:?}: {mc:?}");
        assert_eq!(core.campaigns["c"].phase(), Phase::Optimize, "{policy:?}");
    }
}

#[test]
fn a_thermal_campaign_runs_the_drift_its_model_fitted_on_the_model_and_the_rig() {
    let fitted = ThermalDrift {
        decay: 0.86,
        um_per_v2: -3.8e-6,
    };
    let mut thermal = spec(AbortPolicy::Skip);
    thermal.loop_config.law.kind = LawKind::Thermal;
    let mut core = core_with(thermal.clone());
    assert_eq!(core.campaigns["c"].loop_config().law.drift, None);
    collect_and_train_drifting(&mut core, Some(fitted));
    assert_eq!(core.campaigns["c"].loop_config().law.drift, Some(fitted));
    optimize(&mut core);
    let j = next_trial_job(&mut core).unwrap();
    assert_eq!(trial_of(&j).unwrap().loop_config.law.drift, Some(fitted));
    // a restarted coordinator runs it too (the stored progress keeps it)
    let old = &core.campaigns["c"];
    let c = Campaign::new(
        old.record.clone(),
        old.spec.clone(),
        old.optimizers.clone(),
        old.applied,
        old.failed,
    )
    .unwrap();
    assert_eq!(c.loop_config().law.drift, Some(fitted));

    // a spec's own drift wins over the model's
    let own = ThermalDrift {
        decay: 0.5,
        um_per_v2: -1e-6,
    };
    let mut pinned = thermal.clone();
    pinned.loop_config.law.drift = Some(own);
    let mut core = core_with(pinned);
    collect_and_train_drifting(&mut core, Some(fitted));
    assert_eq!(core.campaigns["c"].loop_config().law.drift, Some(own));

    // the other laws take none
    let mut core = core_with(spec(AbortPolicy::Skip));
    collect_and_train_drifting(&mut core, Some(fitted));
    assert_eq!(core.campaigns["c"].loop_config().law.drift, None);
    optimize(&mut core);
    let j = next_trial_job(&mut core).unwrap();
    assert_eq!(trial_of(&j).unwrap().loop_config.law.drift, None);
}

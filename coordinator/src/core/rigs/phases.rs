//! The transitions of the hardware phases: which job a campaign wants of
//! its rig next, what a finished job changes, and what a restart leaves.

use twintune_campaign::{AbortPolicy, CollectJob, RigJob, RigWork, TrialJob};
use twintune_control::{Rerun, RunMetrics};
use twintune_optim::Evaluation;
use twintune_store::{
    CampaignState, Commit, CrystalModel, RigInfo, TraceRow, TrialRecord, TrialState,
};

use super::refine::{ConfirmProgress, pruned_estimate, start_refiner};
use super::run::{InFlight, JobState, PanelProgress, PendingTrial, Phase, RigRun, Step, TrialKind};
use super::{dataset_artifact, dataset_csv};
use crate::core::campaign::{Campaign, commit_progress};
use crate::core::now_ms;

/// What a campaign wants of a rig now.
pub enum Next {
    /// A job to send, with the commit that records it (a trial is stored
    /// as running before it is sent).
    Job(RigJob, Commit),
    /// A phase moved on without a job (a fresh model was found, the
    /// campaign failed): persist it and ask again.
    Changed(Commit),
}

pub(super) fn fail(c: &mut Campaign, message: String) -> Commit {
    tracing::warn!(campaign = %c.record.id, %message, "campaign failed");
    c.record.state = CampaignState::Failed;
    c.record.message = message;
    commit_progress(c, vec![])
}

pub(super) fn next_rig_job(
    c: &mut Campaign,
    rig: &RigInfo,
    job_id: &str,
    fresh: Option<CrystalModel>,
) -> Option<Next> {
    let run = c.rig.as_mut()?;
    if run.job.is_some() {
        return None;
    }
    run.progress.iteration_ms = rig.iteration_ms;
    if run.progress.crystal.is_empty() || run.progress.phase == Phase::Collect {
        run.progress.crystal = rig.crystal.clone();
    }
    if run.plan.collect.vmax_volts > rig.vmax_volts + 1e-9 && run.progress.phase == Phase::Collect {
        // The agent would clamp; say so rather than collect a narrower range silently.
        tracing::info!(rig = %rig.id, wanted = run.plan.collect.vmax_volts, limit = rig.vmax_volts, "collection voltage clamped to the rig's limit");
    }
    let job = match run.progress.phase {
        Phase::Collect => {
            // (a collection under way keeps going: its own model comes)
            if let Some(m) = fresh.filter(|_| run.progress.learning_curve.is_empty()) {
                tracing::info!(campaign = %c.record.id, crystal = %m.crystal, model = %m.model_id, "fresh model for the rig's crystal, skipping collect and train");
                run.progress.model_id = m.model_id.clone();
                run.progress.dataset_id = m.dataset_id.clone();
                run.progress.teacher_forced_error_pct = Some(m.teacher_forced_error_pct);
                run.progress.free_run_error_pct = Some(m.free_run_error_pct);
                run.progress.model_drift = m.drift;
                run.progress.step(Step::FreshModel);
                c.set_model(&m.model_id, m.drift);
                return Some(Next::Changed(commit_progress(c, vec![])));
            }
            let have = run.samples.len() as u64;
            let target = run.collect_target();
            run.progress.collect_target = target;
            run.job = Some(InFlight {
                job_id: job_id.to_string(),
                state: JobState::Collect,
            });
            RigWork::Collect(CollectJob {
                samples: target.saturating_sub(have).max(1),
                vmax_volts: run.plan.collect.vmax_volts.min(rig.vmax_volts),
                // A resumed collection draws new voltages, not the same ones again.
                seed: run.plan.collect.seed.wrapping_add(have),
                design: run.plan.collect.design,
            })
        }
        Phase::Optimize | Phase::Validate | Phase::Refine | Phase::Confirm | Phase::Check => {
            if c.spec.loop_config.law.vmax_volts > rig.vmax_volts + 1e-9 {
                let msg = format!(
                    "loop.vmax_volts {} V is above rig {}'s limit of {} V",
                    c.spec.loop_config.law.vmax_volts, rig.id, rig.vmax_volts
                );
                return Some(Next::Changed(fail(c, msg)));
            }
            let run = c.rig.as_mut().expect("checked");
            let Some(trial) = next_trial(run, &c.spec, c.spec.seed) else {
                if run.progress.phase == Phase::Optimize {
                    // the model check's runs (centre: the start) are over;
                    // the simulated phase goes on without the rig
                    return None;
                }
                if run.progress.phase == Phase::Train {
                    // A sim-to-real round: a worker trains and searches first.
                    return Some(Next::Changed(begin_round(c)));
                }
                // Nothing left to try: the campaign is done.
                run.progress.step(Step::Finished);
                c.record.state = CampaignState::Done;
                return Some(Next::Changed(commit_progress(c, vec![])));
            };
            let params = trial.params.clone();
            let index = trial.index;
            let prune_above = trial.prune_above;
            let iterations = trial.iterations.unwrap_or(c.spec.iterations as u64);
            let reference = trial
                .reference
                .clone()
                .unwrap_or_else(|| c.spec.reference.clone());
            let record = TrialRecord {
                index: trial.index,
                phase: trial.phase.label().to_string(),
                rig_id: rig.id.clone(),
                params: params.clone(),
                state: TrialState::Running,
                cost: None,
                metrics: None,
                message: String::new(),
                started_unix_ms: now_ms(),
                finished_unix_ms: 0,
                trace: vec![],
            };
            run.progress.trials_started = trial.index + 1;
            run.progress.running = Some(trial);
            run.job = Some(InFlight {
                job_id: job_id.to_string(),
                state: JobState::Trial {
                    rows: vec![],
                    started_unix_ms: record.started_unix_ms,
                },
            });
            let commit = commit_progress(c, vec![record]);
            let job = RigJob {
                job_id: job_id.to_string(),
                campaign_id: c.record.id.clone(),
                work: RigWork::Trial(TrialJob {
                    params,
                    reference,
                    iterations,
                    loop_config: *c.loop_config(),
                    prune_above,
                    index,
                }),
            };
            return Some(Next::Job(job, commit));
        }
        _ => return None,
    };
    let commit = commit_progress(c, vec![]);
    Some(Next::Job(
        RigJob {
            job_id: job_id.to_string(),
            campaign_id: c.record.id.clone(),
            work: job,
        },
        commit,
    ))
}

/// Starts a sim-to-real round: the dataset grows by the pending traces, is
/// stored, and the campaign waits for a worker to train and search.
fn begin_round(c: &mut Campaign) -> Commit {
    let cid = c.record.id.clone();
    let run = c.rig.as_mut().expect("rig campaign");
    let prev = run.dataset_csv.clone().unwrap_or_default();
    let s = run.progress.sim_to_real.as_mut().expect("sim_to_real");
    let (info, csv) = s.next_dataset(&prev, &cid, &run.plan.id, &run.progress.crystal);
    run.dataset_csv = Some(std::sync::Arc::new(csv.clone()));
    let mut commit = commit_progress(c, vec![]);
    commit.artifacts.push((info, csv));
    commit
}

/// The next trial of the rig phases, or None when they are over; moves
/// the phase on as each one ends (validate -> refine -> confirm -> check).
fn next_trial(
    run: &mut RigRun,
    spec: &twintune_campaign::CampaignSpec,
    seed: u64,
) -> Option<PendingTrial> {
    let index = run.progress.trials_started;
    if let Some(mut t) = run.progress.rerun.take() {
        t.index = index;
        return Some(t);
    }
    // a refinement-length trial's iterations, when shorter than the run
    let short = spec.refine_iterations() as u64;
    let short_iterations = (short < spec.iterations as u64).then_some(short);
    let trial = |phase: TrialKind, params: Vec<f64>| PendingTrial {
        index,
        phase,
        params,
        candidate: None,
        reference: None,
        confirm: None,
        prune_above: None,
        iterations: None,
    };
    if let Some(params) = panel_run(run, spec) {
        return Some(trial(TrialKind::ModelCheck, params));
    }
    if run.progress.phase == Phase::Validate {
        if run.plan.initial_trial && !run.progress.initial_done {
            // P[0] is run for the figure of what tuning gained, not to
            // choose anything: a refinement-length trial, scaled as those
            // are, gives it at a fraction of the rig time.
            return Some(PendingTrial {
                iterations: short_iterations,
                ..trial(TrialKind::Initial, spec.start.values().to_vec())
            });
        }
        if !run.progress.validate_done {
            return Some(trial(
                TrialKind::Validate,
                run.progress.validated_params.clone(),
            ));
        }
        start_refine(run, spec, seed);
    }
    if run.progress.phase == Phase::Refine {
        // The refiner's costs are in whole-run units; a shorter trial's J
        // is compared after scaling by its share of the run.
        let (whole, short) = (spec.iterations as f64, short as f64);
        let limit = match run.refine_best() {
            Some((_, best)) if run.plan.refine.prune => {
                Some(best * (1.0 + run.plan.refine.prune_margin) * short / whole)
            }
            _ => None,
        };
        let trials = run.plan.refine.trials;
        if let Some(s) = run.progress.sim_to_real.as_mut()
            && s.trials < trials
        {
            if s.queue.is_empty() {
                // The round is over: the next one trains on its traces.
                run.progress.step(Step::RoundOver);
                return None;
            }
            s.trials += 1;
            let params = s.queue.remove(0);
            return Some(PendingTrial {
                prune_above: limit.filter(|l| l.is_finite()),
                iterations: short_iterations,
                ..trial(TrialKind::Refine, params)
            });
        }
        if let Some(r) = run.refine.as_mut()
            && !r.is_done()
            && let Some(cand) = r.ask().into_iter().next()
        {
            return Some(PendingTrial {
                candidate: Some(cand.id),
                prune_above: limit.filter(|l| l.is_finite()),
                iterations: short_iterations,
                ..trial(TrialKind::Refine, cand.params)
            });
        }
        start_confirm(run);
    }
    if run.progress.phase == Phase::Confirm {
        if let Some(confirm) = run.progress.confirm.as_mut()
            && let Some(i) = confirm.next()
        {
            confirm.started += 1;
            let params = confirm.candidates[i].params.clone();
            return Some(PendingTrial {
                confirm: Some(i),
                ..trial(TrialKind::Confirm, params)
            });
        }
        if run.progress.confirm.as_ref().is_some_and(|c| !c.finished()) {
            // A confirmation is still out (cannot happen with one trial at a
            // time, but never move on past an unrecorded re-run).
            return None;
        }
        run.progress.step(Step::Confirmed);
    }
    if run.progress.phase == Phase::Check && run.plan.check_trial && !run.progress.check_done {
        let (_, params) = run.final_best();
        if params.is_empty() {
            return None;
        }
        return Some(PendingTrial {
            reference: Some(check_reference(spec)),
            ..trial(TrialKind::Check, params)
        });
    }
    None
}

/// The parameters of the model check's next run, drawing the panel at its
/// first run: around the start, from
/// the simulated phase on; around the simulated optimum, once validation
/// begins. None when no run of it is left to send now.
fn panel_run(run: &mut RigRun, spec: &twintune_campaign::CampaignSpec) -> Option<Vec<f64>> {
    use twintune_campaign::PanelCenter;
    let plan = &run.plan.model_check;
    if plan.panel == 0 {
        return None;
    }
    if run.progress.model_check.is_none() {
        let center = match (plan.center, run.progress.phase) {
            (PanelCenter::Start, Phase::Optimize | Phase::Validate) => spec.start.clone(),
            (PanelCenter::Optimum, Phase::Validate) => twintune_control::ControllerParams::new(
                spec.loop_config.law.kind,
                run.progress.validated_params.clone(),
            )
            .ok()?,
            _ => return None,
        };
        let controllers = twintune_control::check::panel(
            &center,
            spec.bounds.as_slice(),
            plan.width,
            plan.panel as usize,
            plan.seed,
        );
        tracing::info!(
            rig = %run.plan.id,
            controllers = controllers.len(),
            repeats = plan.repeats,
            center = ?plan.center,
            "model check: its panel on the rig"
        );
        run.progress.model_check = Some(PanelProgress {
            controllers: controllers.iter().map(|p| p.values().to_vec()).collect(),
            repeats: plan.repeats,
            ..PanelProgress::default()
        });
    }
    let mc = run.progress.model_check.as_mut().expect("drawn above");
    let i = mc.next()?;
    Some(mc.controllers[i].clone())
}

/// The confirm stage's candidates, once refinement is over.
fn start_confirm(run: &mut RigRun) {
    run.progress.step(Step::Refined);
    let refined = run.refine_best().map(|b| b.0);
    let ranking = run.refine_ranking();
    let simulated = if run.progress.validated_cost.is_some() {
        run.progress.validated_params.clone()
    } else {
        Vec::new()
    };
    let confirm = ConfirmProgress::new(
        &run.plan.confirm,
        refined.as_deref(),
        &simulated,
        &ranking,
        &run.progress.pruned_params,
    );
    tracing::info!(
        rig = %run.plan.id,
        candidates = confirm.candidates.len(),
        repeats = confirm.repeats,
        "refinement over, confirming the leading candidates"
    );
    run.progress.confirm = Some(confirm);
}

/// Random plateaus over the campaign reference's range, from the generator
/// of the simulated phase's scenarios with a seed none of them used (the
/// optimiser never saw this reference).
fn check_reference(spec: &twintune_campaign::CampaignSpec) -> twintune_control::ReferenceSpec {
    use twintune_control::robust::{check_seed, random_reference};
    use twintune_control::{Reference, ReferenceSpec};
    // a validated spec always builds; the paper's train keeps it defined
    let base = Reference::build(&spec.reference, spec.iterations)
        .or_else(|_| Reference::build(&ReferenceSpec::paper(), 1000))
        .expect("the paper's reference builds");
    random_reference(&base, check_seed(spec.seed))
}

/// The refiner from the validated optimum, its first point answered by the
/// validation trial itself (no repeat on the hardware).
fn start_refine(run: &mut RigRun, spec: &twintune_campaign::CampaignSpec, seed: u64) {
    run.progress.step(Step::Validated);
    let Some(cost) = run.progress.validated_cost else {
        // Validation gave no cost (failed or aborted under `skip`): refining
        // from an unmeasured point would re-run it, so refinement is skipped.
        tracing::warn!(rig = %run.plan.id, "no validated cost, refinement skipped");
        run.refine = None;
        run.progress.sim_to_real = None;
        return;
    };
    if run.plan.refine.trials == 0 {
        run.refine = None;
        run.progress.sim_to_real = None;
        return;
    }
    if run.plan.refine.sim_to_real() {
        // the rounds start from the validated optimum; the traces of P[0]
        // and the validation are pending already
        let s = run
            .progress
            .sim_to_real
            .get_or_insert_with(Default::default);
        s.tried = vec![(run.progress.validated_params.clone(), cost)];
        run.refine = None;
        return;
    }
    let bounds = spec.bounds.to_bounds().expect("validated bounds");
    match start_refiner(
        &run.plan.refine,
        &bounds,
        &run.progress.validated_params,
        cost,
        seed,
    ) {
        Ok(r) => run.refine = Some(r),
        Err(e) => tracing::warn!(error = %e, "refinement could not start"),
    }
}

pub(super) fn finish_collect(c: &mut Campaign) -> Commit {
    let run = c.rig.as_mut().expect("rig campaign");
    let csv = dataset_csv(&run.samples);
    let info = dataset_artifact(
        &csv,
        format!(
            "{} samples from rig {} ({})",
            run.samples.len(),
            run.plan.id,
            run.progress.crystal
        ),
        &run.plan.id,
        &run.progress.crystal,
        &c.record.id,
    );
    let id = info.id.clone();
    run.progress.dataset_id = id;
    run.progress.samples_collected = run.samples.len() as u64;
    run.progress.step(Step::Collected);
    // The last checkpoint: nothing more will be collected.
    let last = run.collect_target() >= run.plan.collect.samples;
    if last {
        run.samples = Vec::new();
    }
    let csv = std::sync::Arc::new(csv);
    run.dataset_csv = Some(csv.clone());
    let mut commit = commit_progress(c, vec![]);
    // the dataset is stored with this same commit, so the samples it was
    // made of can go (loaded only while collecting, see service.rs); an
    // adaptive collection keeps them until its model is good enough
    for cc in &mut commit.campaigns {
        cc.drop_samples = last;
    }
    commit.artifacts.push((info, csv.as_ref().clone()));
    commit
}

pub(super) fn finish_trial(
    c: &mut Campaign,
    state: TrialState,
    cost: Option<f64>,
    metrics: Option<RunMetrics>,
    message: String,
    rows: Vec<TraceRow>,
    started_unix_ms: u64,
) -> Commit {
    let run = c.rig.as_mut().expect("rig campaign");
    let Some(trial) = run.progress.running.take() else {
        return Commit::default();
    };
    run.progress.trials_done += 1;
    let ran = metrics
        .as_ref()
        .map_or(0, |m| m.iterations)
        .max(rows.len() as u64);
    run.progress.trial_iterations += ran;
    if run.plan.refine.sim_to_real()
        && matches!(
            trial.phase,
            TrialKind::Initial | TrialKind::Validate | TrialKind::Refine
        )
    {
        // Every run of P[0], the validation and refinement is data for the
        // next round's model, aborted and pruned ones too (the model
        // check's runs measure the model and are left out: not measured
        // whether they would help).
        run.progress
            .sim_to_real
            .get_or_insert_with(Default::default)
            .add_trace(&rows);
    }
    let aborted = state == TrialState::Aborted;
    let rerun = aborted && run.plan.abort_policy == AbortPolicy::Rerun;
    if rerun {
        run.progress.rerun = Some(trial.clone());
    } else {
        match trial.phase {
            TrialKind::Initial => {
                // in whole-run units (a refinement-length trial, scaled)
                let scale = trial.whole_run_scale(c.spec.iterations as u64);
                run.progress.initial_done = true;
                run.progress.initial_cost = cost.map(|c| c * scale);
            }
            TrialKind::Validate => {
                run.progress.validate_done = true;
                run.progress.validated_cost = cost;
            }
            TrialKind::Check => {
                run.progress.check_done = true;
                run.progress.check_cost = cost;
            }
            TrialKind::ModelCheck => {
                if let Some(mc) = run.progress.model_check.as_mut() {
                    mc.finished += 1;
                }
            }
            TrialKind::Confirm => {
                let rerun = match (state, cost, &metrics) {
                    (TrialState::Done, Some(_), Some(m)) => Some(Rerun::from(m)),
                    _ => None,
                };
                if let (Some(confirm), Some(i)) = (run.progress.confirm.as_mut(), trial.confirm) {
                    confirm.record(i, rerun);
                }
            }
            TrialKind::Refine => {
                // in whole-run units, like the validation trial it started from
                let whole = c.spec.iterations as u64;
                let scale = trial.whole_run_scale(whole);
                let told = match (state, cost, trial.prune_above) {
                    (TrialState::Pruned, Some(partial), Some(limit)) => {
                        run.progress.pruned_params.push(trial.params.clone());
                        pruned_estimate(partial, ran, whole, limit * scale)
                    }
                    (TrialState::Done, Some(c), _) => c * scale,
                    _ => f64::NAN,
                };
                if let (Some(r), Some(id)) = (run.refine.as_mut(), trial.candidate) {
                    r.tell(&[Evaluation::new(id, told)]);
                }
                if let Some(s) = run.progress.sim_to_real.as_mut()
                    && told.is_finite()
                {
                    s.tried.push((trial.params.clone(), told));
                }
            }
        }
    }
    tracing::info!(
        campaign = %c.record.id,
        trial = trial.index,
        phase = trial.phase.label(),
        ?state,
        cost,
        "rig trial finished"
    );
    let record = TrialRecord {
        index: trial.index,
        phase: trial.phase.label().to_string(),
        rig_id: run.plan.id.clone(),
        params: trial.params,
        state,
        cost,
        metrics: metrics.map(|m| serde_json::to_value(m).expect("metrics serialise")),
        message,
        started_unix_ms,
        finished_unix_ms: now_ms(),
        trace: rows,
    };
    commit_progress(c, vec![record])
}

/// Aborts a trial left running by a coordinator that crashed: it is stored
/// aborted (its trace was in that coordinator's memory) and, like any
/// aborted trial, run again only if the policy says so.
pub(crate) fn recover(c: &mut Campaign) -> Option<Commit> {
    let run = c.rig.as_mut()?;
    run.progress.running.as_ref()?;
    let started = now_ms();
    Some(finish_trial(
        c,
        TrialState::Aborted,
        None,
        None,
        "the coordinator restarted mid-trial; the trial was stopped".into(),
        vec![],
        started,
    ))
}

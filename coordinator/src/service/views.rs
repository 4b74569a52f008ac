//! The read side: campaigns, rigs and their progress as the API shows
//! them, shaped here from the state machine's domain state. [`Core`] knows
//! no wire types; a field users see is added to the proto and here.

use std::collections::BTreeMap;
use twintune_campaign::CampaignSpec;
use twintune_proto::pb;
use twintune_store::RigInfo;

use crate::core::{Campaign, Core, RigEntry, RigRun};

/// Campaign `id` as this coordinator runs it; a running campaign whose rig
/// holds an e-stop says that it waits.
pub fn status(core: &Core, id: &str) -> Option<pb::CampaignStatus> {
    let c = core.campaign(id)?;
    let mut s = campaign_status(c);
    if let Some(waiting) = core.waiting_message(c) {
        s.message = waiting;
    }
    Some(s)
}

pub fn campaign_status(c: &Campaign) -> pb::CampaignStatus {
    let r = c.record();
    pb::CampaignStatus {
        campaign_id: r.id.clone(),
        name: r.name.clone(),
        state: pb::CampaignState::from(r.state) as i32,
        evaluations: c.applied(),
        budget: r.budget,
        failed_evaluations: c.failed(),
        best_cost: c.best(),
        created_unix_ms: r.created_unix_ms,
        updated_unix_ms: r.updated_unix_ms,
        message: r.message.clone(),
        phase: c.phase().label().to_string(),
        rig: c.rig().map(|r| rig_progress(r, c.spec())),
        law: c.spec().loop_config.law.kind.name().to_string(),
    }
}

pub fn campaign_result(c: &Campaign) -> pb::CampaignResult {
    let best = c.overall_best();
    let overall = pb::OptimizerBest {
        optimizer: "overall".into(),
        evaluations: c.applied(),
        best_cost: best.as_ref().map(|b| b.1.cost),
        best_violation: best.as_ref().map(|b| b.1.violation),
        best_params: best.map(|b| b.0).unwrap_or_default(),
    };
    let optimizers = c
        .optimizers()
        .iter()
        .enumerate()
        .map(|(i, o)| {
            let best = o.best_score();
            pb::OptimizerBest {
                optimizer: c.spec().optimizer_name(i),
                evaluations: o.evaluations(),
                best_cost: best.as_ref().map(|b| b.1.cost),
                best_violation: best.as_ref().map(|b| b.1.violation),
                best_params: best.map(|b| b.0).unwrap_or_default(),
            }
        })
        .collect();
    pb::CampaignResult {
        status: Some(campaign_status(c)),
        param_names: c.spec().param_names(),
        optimizers,
        overall: Some(overall),
        spec: pb::CampaignSpec::try_from(c.spec()).ok(),
        run_loop: Some(pb::LoopConfig::from(c.loop_config())),
    }
}

pub fn rig_progress(run: &RigRun, spec: &CampaignSpec) -> pb::RigProgress {
    let p = &run.progress;
    let (final_cost, final_params) = run.final_best();
    let confirmed = run.confirmed();
    pb::RigProgress {
        rig_id: run.plan.id.clone(),
        crystal: p.crystal.clone(),
        dataset_id: p.dataset_id.clone(),
        model_id: p.model_id.clone(),
        samples_collected: run.samples_collected(),
        samples_wanted: run.plan.collect.samples,
        teacher_forced_error_pct: p.teacher_forced_error_pct,
        free_run_error_pct: p.free_run_error_pct,
        trials_done: p.trials_done,
        trials_planned: run.trials_planned(),
        initial_cost: p.initial_cost,
        validated_cost: p.validated_cost,
        final_cost,
        final_params,
        check_cost: p.check_cost,
        learning_curve: p
            .learning_curve
            .iter()
            .map(twintune_proto::learning_point_to_pb)
            .collect(),
        final_cost_sd: confirmed.map(|s| s.sd_cost),
        final_runs: confirmed.map_or(0, |s| s.runs),
        collection_pulses: p.collection_pulses,
        trial_iterations: p.trial_iterations,
        trial_iterations_planned: run
            .trial_iterations_planned(spec.iterations as u64, spec.refine_iterations() as u64),
        pruned_trials: p.pruned_params.len() as u64,
        iteration_ms: p.iteration_ms,
        sim_to_real: p.sim_to_real.as_ref().map_or_else(Vec::new, |s| {
            s.models
                .iter()
                .zip(1..)
                .map(|(m, round)| pb::SimToRealRound {
                    round,
                    model_id: m.model_id.clone(),
                    samples: m.samples,
                    free_run_error_pct: m.free_run_error_pct,
                    predicted_cost: m.predicted_cost,
                    candidates: m.candidates,
                })
                .collect()
        }),
        model_check: p.model_check.as_ref().map_or_else(Vec::new, |m| {
            m.controllers
                .iter()
                .map(|c| pb::PanelController { params: c.clone() })
                .collect()
        }),
        model_check_runs: p.model_check.as_ref().map_or(0, |m| m.runs()),
        model_check_finished: p.model_check.as_ref().map_or(0, |m| m.finished),
        twin: run.plan.train.twin.clone(),
        sensor: run.plan.train.sensor,
        confirm: p.confirm.as_ref().map_or_else(Vec::new, |c| {
            c.candidates
                .iter()
                .map(|c| pb::ConfirmCandidate {
                    source: c.source.clone(),
                    params: c.params.clone(),
                    runs: c
                        .runs
                        .iter()
                        .map(|r| twintune_proto::rerun_to_pb(r.as_ref()))
                        .collect(),
                })
                .collect()
        }),
    }
}

/// `campaign`: the one it is busy for, if any.
pub fn rig_status(e: &RigEntry, campaign: Option<&Campaign>) -> pb::RigStatus {
    pb::RigStatus {
        rig_id: e.info.id.clone(),
        device_id: e.info.device_id.clone(),
        firmware: e.info.firmware.clone(),
        crystal: e.info.crystal.clone(),
        limits: Some(pb::RigLimits {
            vmax_volts: e.info.vmax_volts,
            min_interval_ms: e.info.min_interval_ms,
            max_pulses_per_trial: e.info.max_pulses_per_trial,
        }),
        state: e.state_label(campaign),
        campaign_id: e.busy.as_ref().map(|b| b.0.clone()).unwrap_or_default(),
        last_seen_unix_ms: e.info.last_seen_unix_ms,
        telemetry: e.telemetry.as_ref().map(pb::RigTelemetry::from),
        online: e.conn.is_some(),
        hold: e.hold.clone().unwrap_or_default(),
    }
}

/// Every rig: those the store knows (offline unless connected here) and
/// those connected to this coordinator, by id.
pub fn rigs(core: &Core, stored: Vec<RigInfo>) -> Vec<pb::RigStatus> {
    let mut out: BTreeMap<String, pb::RigStatus> = BTreeMap::new();
    for info in stored {
        let e = RigEntry::offline(info);
        out.insert(e.info.id.clone(), rig_status(&e, None));
    }
    for (e, busy) in core.rig_entries() {
        out.insert(e.info.id.clone(), rig_status(e, busy));
    }
    out.into_values().collect()
}

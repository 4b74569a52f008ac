//! `result.json` and `report.html` for one campaign, gathered over gRPC from
//! its coordinator: the same code for `twintune tune` (an in-process
//! coordinator on loopback) and `twintune campaign report ID` (a cluster).

use anyhow::Context;
use std::path::Path;
use twintune_campaign::CampaignSpec;
use twintune_control::{
    ControllerParams, Dataset, LawKind, LoopConfig, Reference, RunMetrics, TraceRow, ratio,
    run_closed_loop_traced,
};
use twintune_crystal::{Crystal, CrystalParams};
use twintune_proto::pb::campaign_service_client::CampaignServiceClient;
use twintune_proto::pb::model_service_client::ModelServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_report::{
    ClosedLoop, ClosedLoopRun, Comparison, ConfirmCandidate, ModelResult, ModelValidation,
    NamedParams, OptimizeResult, OptimizerHistory, OptimizerSummary, PAPER_ITERATION_S, PanelCheck,
    ReportData, ResultJson, RigResult, RigTime, Run, Series, TrialResult, write_report,
};
use twintune_surrogate::{ModelSet, SurrogatePlant, evaluate};

/// Everything the coordinator holds about one campaign.
pub struct Gathered {
    pub status: pb::CampaignStatus,
    pub result: pb::CampaignResult,
    pub spec: CampaignSpec,
    pub trials: Vec<pb::Trial>,
    pub history: Vec<pb::HistoryEntry>,
    /// Of an ensemble the set; its figures are its first member's.
    pub model: Option<std::sync::Arc<ModelSet>>,
    pub dataset: Option<Dataset>,
}

pub async fn gather(channel: twintune_security::AuthChannel, id: &str) -> anyhow::Result<Gathered> {
    let mut c = CampaignServiceClient::new(channel.clone())
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let result = c
        .result(pb::CampaignResultRequest {
            campaign_id: id.to_string(),
        })
        .await
        .with_context(|| format!("campaign {id}: result"))?
        .into_inner();
    let status = result.status.clone().unwrap_or_default();
    let mut spec = CampaignSpec::try_from(
        result
            .spec
            .clone()
            .with_context(|| format!("campaign {id}: the coordinator sent no spec"))?,
    )
    .with_context(|| format!("campaign {id}: stored spec"))?;
    // the report re-runs what the rig ran: the loop with the model's drift
    if let Some(l) = result.run_loop.clone() {
        spec.loop_config =
            LoopConfig::try_from(l).with_context(|| format!("campaign {id}: the loop it runs"))?;
    }
    let trials = c
        .trials(pb::CampaignTrialsRequest {
            campaign_id: id.to_string(),
            with_trace: true,
        })
        .await
        .with_context(|| format!("campaign {id}: trials"))?
        .into_inner()
        .trials;
    let mut history = Vec::new();
    loop {
        let page = c
            .history(pb::CampaignHistoryRequest {
                campaign_id: id.to_string(),
                start: history.len() as u64,
                count: 10_000,
            })
            .await
            .with_context(|| format!("campaign {id}: history"))?
            .into_inner();
        let n = page.entries.len();
        history.extend(page.entries);
        if n == 0 || history.len() as u64 >= page.total {
            break;
        }
    }
    let mut models = ModelServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut download = async |kind: pb::ArtifactKind, aid: &str| -> anyhow::Result<Vec<u8>> {
        Ok(models
            .download(pb::DownloadArtifactRequest {
                kind: kind as i32,
                id: aid.to_string(),
            })
            .await
            .with_context(|| format!("downloading {} {aid}", kind.as_str_name()))?
            .into_inner()
            .data)
    };
    let rig = status.rig.clone().unwrap_or_default();
    let model_id = match &spec.plant {
        twintune_campaign::PlantSpec::Model { id } => id.clone(),
        _ => rig.model_id.clone(),
    };
    let model = if model_id.is_empty() {
        None
    } else {
        let bytes = download(pb::ArtifactKind::Model, &model_id).await?;
        Some(std::sync::Arc::new(ModelSet::from_bytes(
            &bytes,
            &format!("model {model_id}"),
        )?))
    };
    let dataset = if rig.dataset_id.is_empty() {
        None
    } else {
        let bytes = download(pb::ArtifactKind::Dataset, &rig.dataset_id).await?;
        Some(Dataset::from_reader(
            bytes.as_slice(),
            &format!("dataset {}", rig.dataset_id),
        )?)
    };
    Ok(Gathered {
        status,
        result,
        spec,
        trials,
        history,
        model,
        dataset,
    })
}

fn params_of(g: &Gathered, v: &[f64]) -> Option<ControllerParams> {
    ControllerParams::new(g.spec.loop_config.law.kind, v.to_vec()).ok()
}

/// Parameters of `law` by name; None (null) unless there are all it has.
pub fn named(law: LawKind, v: &[f64]) -> Option<NamedParams> {
    (v.len() == law.params().len()).then(|| {
        law.param_names()
            .iter()
            .zip(v)
            .map(|(n, x)| (n.to_string(), *x))
            .collect()
    })
}

fn trial_run(t: &pb::Trial, label: &str) -> Run {
    Run {
        label: label.to_string(),
        cost: t.cost,
        reference_um: t.trace.iter().map(|r| r.r_um).collect(),
        position_um: t.trace.iter().map(|r| r.y_um).collect(),
        u_volts: t.trace.iter().map(|r| r.u_volts).collect(),
        event: t.trace.iter().map(|r| r.event).collect(),
    }
}

fn done(t: &pb::Trial) -> bool {
    t.state == pb::TrialState::Done as i32 && t.cost.is_some()
}

/// A rig trial that stands for the final parameters: the median-cost
/// confirmation re-run of them (a re-run, not the lucky trial that selected
/// them); without confirmations, the cheapest finished validate/refine
/// trial.
pub fn final_trial<'a>(trials: &'a [pb::Trial], final_params: &[f64]) -> Option<&'a pb::Trial> {
    let mut reruns: Vec<&pb::Trial> = trials
        .iter()
        .filter(|t| t.phase == "confirm" && t.params == final_params && done(t))
        .collect();
    if !reruns.is_empty() {
        reruns.sort_by(|a, b| a.cost.unwrap().total_cmp(&b.cost.unwrap()));
        return Some(reruns[(reruns.len() - 1) / 2]);
    }
    trials
        .iter()
        .filter(|t| matches!(t.phase.as_str(), "validate" | "refine") && done(t))
        .min_by(|a, b| a.cost.unwrap().total_cmp(&b.cost.unwrap()))
}

/// What makes a re-run pass: every plateau ends within `loop.e_min_um`, at
/// most `rig.confirm.max_event_ratio` of the iterations fire.
fn pass_rule(g: &Gathered) -> (f64, f64) {
    (
        g.spec.loop_config.law.e_min_um,
        g.spec
            .rig
            .as_ref()
            .map_or(0.25, |r| r.confirm.max_event_ratio),
    )
}

/// The confirm stage as the coordinator keeps it (`RigProgress.confirm`,
/// the state that chose the final parameters), each candidate with the
/// statistics of its re-runs under the campaign's pass rule; `chosen` is
/// the one whose parameters are the coordinator's final ones.
fn confirm_candidates(
    g: &Gathered,
) -> Vec<(ConfirmCandidate, Option<twintune_control::RerunStats>)> {
    let (e_min, ratio) = pass_rule(g);
    let Some(rig) = g.status.rig.as_ref() else {
        return Vec::new();
    };
    rig.confirm
        .iter()
        .map(|c| {
            let runs: Vec<Option<twintune_control::Rerun>> =
                c.runs.iter().map(twintune_proto::rerun_from_pb).collect();
            let reruns: Vec<twintune_control::Rerun> = runs.iter().flatten().copied().collect();
            let stats = twintune_control::rerun_stats(&reruns, e_min, ratio);
            let candidate = ConfirmCandidate {
                source: c.source.clone(),
                params: named(g.spec.loop_config.law.kind, &c.params),
                costs: runs.iter().map(|r| r.map(|r| r.cost)).collect(),
                events: runs.iter().map(|r| r.map(|r| r.events)).collect(),
                plateau_end_error_um: runs
                    .iter()
                    .map(|r| r.map(|r| r.plateau_end_error_um))
                    .collect(),
                mean: stats.map(|s| s.mean_cost),
                sd: stats.map(|s| s.sd_cost),
                passes: stats.map_or(0, |s| s.passes),
                runs: stats.map_or(0, |s| s.runs),
                chosen: c.params == rig.final_params,
            };
            (candidate, stats)
        })
        .collect()
}

/// The rig phase's progress from the wire, as every JSON output shows it.
pub fn rig_progress_view(r: &pb::RigProgress, law: LawKind) -> twintune_report::RigProgressView {
    twintune_report::RigProgressView {
        check_cost: r.check_cost,
        crystal: r.crystal.clone(),
        dataset_id: r.dataset_id.clone(),
        final_cost: r.final_cost,
        final_cost_sd: r.final_cost_sd,
        final_params: named(law, &r.final_params),
        final_runs: r.final_runs,
        free_run_error_pct: r.free_run_error_pct,
        initial_cost: r.initial_cost,
        model_id: r.model_id.clone(),
        pruned_trials: r.pruned_trials,
        rig_id: r.rig_id.clone(),
        samples_collected: r.samples_collected,
        samples_wanted: r.samples_wanted,
        sensor: r.sensor,
        sim_to_real: sim_to_real_rounds(r),
        teacher_forced_error_pct: r.teacher_forced_error_pct,
        time: rig_time(r),
        trials_done: r.trials_done,
        trials_planned: r.trials_planned,
        trial_iterations_planned: r.trial_iterations_planned,
        twin: r.twin.clone(),
        validated_cost: r.validated_cost,
    }
}

/// `rig.time`: what the campaign spent of the rig.
pub fn rig_time(rig: &pb::RigProgress) -> RigTime {
    RigTime::new(
        rig.collection_pulses,
        rig.trial_iterations,
        rig.pruned_trials,
        rig.iteration_ms,
    )
}

/// Table 1: the model on the held-out tail of its own dataset.
fn validation(g: &Gathered) -> Option<ModelValidation> {
    let model = g.model.as_ref()?;
    let data = g.dataset.as_ref()?;
    let holdout = g
        .spec
        .rig
        .as_ref()
        .map_or(0.15, |r| r.train.holdout_fraction);
    let n = data.len();
    let k = ((n as f64) * holdout).round() as usize;
    if k < 2 || k >= n {
        return None;
    }
    let test = Dataset {
        samples: data.samples[n - k..].to_vec(),
    };
    let r = evaluate(model.first(), &test).ok()?;
    let show = r.measured.len().min(600);
    Some(ModelValidation {
        model_id: model.id().to_string(),
        preset: model.first().preset().to_string(),
        twin: model.first().train_config().twin.to_string(),
        sensor: model.first().train_config().sensor,
        training_samples: (n - k) as u64,
        teacher_forced_error_pct: r.teacher_forced_error_pct,
        free_run_error_pct: r.free_run_error_pct,
        closed_loop: None,
        check: None,
        measured_um: r.measured[..show].to_vec(),
        teacher_forced_um: r.teacher_forced[..show].to_vec(),
        free_run_um: r.free_run[..show].to_vec(),
    })
}

/// `params` run on the campaign's model, on its reference, iterations and
/// loop (what the coordinator sends the rig's validation trial); `None`
/// without a model or for parameters it cannot run. Of an ensemble: the
/// members' mean figures and the first member's trace (so a dead-zone share
/// read from the trace is that member's).
fn model_run(g: &Gathered, params: &[f64]) -> Option<(RunMetrics, Vec<TraceRow>)> {
    let model = g.model.as_ref()?;
    let p = params_of(g, params)?;
    let reference = Reference::build(&g.spec.reference, g.spec.iterations).ok()?;
    // of an ensemble, the members' mean (its prediction, as `simulate`
    // gives it) and the first member's trace: one trace is one model's
    let mut plant = SurrogatePlant::new(model.first(), 1).ok()?;
    let (m, trace) = run_closed_loop_traced(
        &mut plant,
        std::slice::from_ref(&p),
        &reference,
        &g.spec.loop_config,
        0,
    )
    .ok()?;
    let source = twintune_plants::SimPlant::Model(model.clone());
    let runs =
        twintune_control::member_runs(&source, *m.first()?, &p, &reference, &g.spec.loop_config, 0)
            .ok()?;
    Some((RunMetrics::members_mean(&runs), trace))
}

/// Fig. 9: the simulated optimum run on the surrogate.
fn surrogate_run(g: &Gathered, params: &[f64]) -> Option<Run> {
    let (m, trace) = model_run(g, params)?;
    Some(Run {
        label: "simulated optimum on the surrogate".into(),
        cost: Some(m.cost),
        reference_um: trace.iter().map(|r| r.reference_um).collect(),
        position_um: trace.iter().map(|r| r.position_um).collect(),
        u_volts: trace.iter().map(|r| r.u_volts).collect(),
        event: trace.iter().map(|r| r.event).collect(),
    })
}

/// A rig trial's trace as the closed loop writes one.
fn device_trace(t: &pb::Trial) -> Vec<TraceRow> {
    t.trace
        .iter()
        .enumerate()
        .map(|(i, r)| TraceRow {
            iteration: i as u64,
            reference_um: r.r_um,
            position_um: r.y_um,
            u_volts: r.u_volts,
            event: r.event,
        })
        .collect()
}

/// A finished rig trial's figures as the check keeps a run; `None` for
/// one without a cost or metrics.
fn trial_check_run(t: &pb::Trial) -> Option<twintune_control::check::CheckRun> {
    let m = t.metrics.as_ref()?;
    Some(twintune_control::check::CheckRun {
        cost: t.cost?,
        events: m.events,
        iterations: m.iterations,
        plateau_end_error_um: m.plateau_end_error_um,
        dead_zone: twintune_control::dead_zone(
            &device_trace(t),
            twintune_control::check::DEAD_ZONE_RESOLUTION_UM,
        ),
    })
}

/// `model.check`: `[rig.model_check]`'s panel, each controller's finished
/// rig runs beside its run on the campaign's model (the one the campaign
/// trained, as the coordinator sent the runs: its reference, iterations
/// and loop); `None` without a drawn panel or a model.
fn panel_check(g: &Gathered) -> Option<PanelCheck> {
    use twintune_control::check::{self, CheckRun, DEAD_ZONE_RESOLUTION_UM};
    let rig = g.status.rig.as_ref()?;
    let plan = &g.spec.rig.as_ref()?.model_check;
    if rig.model_check.is_empty() || g.model.is_none() {
        return None;
    }
    let mut controllers = Vec::new();
    for (i, c) in rig.model_check.iter().enumerate() {
        if rig.model_check[..i].iter().any(|d| d.params == c.params) {
            // drawn twice (degenerate bounds): its runs are the first's
            continue;
        }
        let device: Vec<CheckRun> = g
            .trials
            .iter()
            .filter(|t| t.phase == "model_check" && done(t) && t.params == c.params)
            .filter_map(trial_check_run)
            .collect();
        if device.is_empty() {
            continue;
        }
        let params = params_of(g, &c.params)?;
        let (m, trace) = model_run(g, &c.params)?;
        controllers.push(check::controller_check(
            i,
            params,
            CheckRun::new(&m, &trace, DEAD_ZONE_RESOLUTION_UM),
            device,
            g.spec.loop_config.law.e_min_um,
        ));
    }
    Some(PanelCheck {
        center: match plan.center {
            twintune_campaign::PanelCenter::Optimum => "optimum",
            twintune_campaign::PanelCenter::Start => "start",
        }
        .to_string(),
        summary: (!controllers.is_empty()).then(|| check::summarise(&controllers)),
        controllers,
        iterations: g.spec.iterations as u64,
        reference: g.spec.reference.to_string(),
        repeats: plan.repeats,
        resolution_um: DEAD_ZONE_RESOLUTION_UM,
        runs_finished: rig.model_check_finished,
        runs_planned: rig.model_check_runs,
        width: plan.width,
    })
}

/// `model.closed_loop`: the finished validation trial (the simulated
/// optimum on the rig, on the campaign's reference, iterations and loop,
/// as the coordinator sent it) beside the same controller run on the
/// model; `None` without either.
fn closed_loop(g: &Gathered) -> Option<ClosedLoop> {
    let t = g.trials.iter().find(|t| t.phase == "validate" && done(t))?;
    let device = ClosedLoopRun::from(&trial_check_run(t)?);
    let (m, model_trace) = model_run(g, &t.params)?;
    let model = ClosedLoopRun::from(&twintune_control::check::CheckRun::new(
        &m,
        &model_trace,
        twintune_control::check::DEAD_ZONE_RESOLUTION_UM,
    ));
    Some(ClosedLoop {
        cost_ratio: ratio(device.cost, model.cost),
        event_ratio: ratio(device.events as f64, model.events as f64),
        iterations: g.spec.iterations as u64,
        reference: g.spec.reference.to_string(),
        trial: t.index,
        device,
        model,
    })
}

/// Fig. 3: repeated pulses at several voltages on a fresh copy of the crystal
/// (only when the crystal's file is known: an in-process simulated rig).
pub fn crystal_curves(params: &CrystalParams) -> Vec<Series> {
    const PULSES: usize = 25;
    let settle = |c: &mut Crystal, v: f64| {
        let fired = c.fire(v).is_ok();
        c.wait_ms(twintune_crystal::CONTROL_ITERATION_MS);
        fired
    };
    // Position after each of PULSES pulses at `v`, from the crystal as given.
    let curve = |mut c: Crystal, v: f64, label: String| {
        let mut points = vec![(0.0, c.noise_free_reading_um())];
        for k in 1..=PULSES {
            if !settle(&mut c, v) {
                break;
            }
            points.push((k as f64, c.noise_free_reading_um()));
        }
        Series { label, points }
    };
    let mut out = Vec::new();
    for v in [200.0, 250.0, 300.0, 350.0, 400.0] {
        out.push(curve(Crystal::new(params, 0), v, format!("+{v:.0} V")));
    }
    for v in [-250.0, -300.0, -350.0, -400.0] {
        let mut c = Crystal::new(params, 0);
        for _ in 0..40 {
            settle(&mut c, 400.0);
        }
        out.push(curve(c, v, format!("{v:.0} V after full contraction")));
    }
    out
}

fn histories(g: &Gathered) -> Vec<OptimizerHistory> {
    let mut b = twintune_report::HistoryBuilder::default();
    for e in &g.history {
        b.push(&e.optimizer, e.best_cost, &e.params);
    }
    let mut out = b.into_histories();
    // The refinement walk on the rig, from the validated optimum.
    let mut rig = OptimizerHistory {
        name: "refine (rig)".into(),
        ..Default::default()
    };
    for t in g
        .trials
        .iter()
        .filter(|t| matches!(t.phase.as_str(), "validate" | "refine"))
    {
        // a shorter refinement trial in whole-run units; pruned and failed
        // ones have no whole cost
        let whole = g.spec.iterations as f64;
        let ran = t
            .metrics
            .as_ref()
            .map_or(whole, |m| m.iterations.max(1) as f64);
        let cost = if done(t) {
            t.cost.unwrap_or(f64::INFINITY) * whole / ran
        } else {
            f64::INFINITY
        };
        let best = rig.best_cost.last().copied().unwrap_or(f64::INFINITY);
        if cost < best {
            rig.best_cost.push(cost);
            rig.best_params.push(t.params.clone());
        } else if let Some(p) = rig.best_params.last().cloned() {
            rig.best_cost.push(best);
            rig.best_params.push(p);
        }
    }
    if !rig.best_cost.is_empty() {
        out.push(rig);
    }
    out
}

fn trial_result(t: Option<&pb::Trial>) -> TrialResult {
    let m = t.and_then(|t| t.metrics);
    TrialResult {
        cost: t.and_then(|t| t.cost),
        plateau_end_error_um: m.as_ref().map(|m| m.plateau_end_error_um),
        mean_abs_error_um: m.as_ref().map(|m| m.mean_abs_error_um),
        events: m.as_ref().map(|m| m.events),
        iterations: m.as_ref().map(|m| m.iterations),
    }
}

/// Every chain's and population's best with the outcome its history
/// entry recorded.
fn tradeoff_points(g: &Gathered) -> Vec<twintune_report::TradeoffPoint> {
    g.result
        .optimizers
        .iter()
        .filter_map(|o| {
            let cost = o.best_cost?;
            let e = g
                .history
                .iter()
                .rev()
                .find(|e| e.optimizer == o.optimizer && e.params == o.best_params && !e.pruned)
                // JSON has no NaN: an entry without its outcome is left out
                .filter(|e| e.event_ratio.is_finite() && e.plateau_end_error_um.is_finite())?;
            Some(twintune_report::TradeoffPoint {
                name: o.optimizer.clone(),
                cost,
                event_ratio: e.event_ratio,
                plateau_end_error_um: e.plateau_end_error_um,
                feasible: o.best_violation.unwrap_or(e.violation) <= 0.0,
            })
        })
        .collect()
}

/// The summary of one kind of optimiser: the best cost and the evaluations
/// of every optimiser whose name starts with `prefix`.
fn optimizer_summary(g: &Gathered, prefix: &str) -> OptimizerSummary {
    let mut s = OptimizerSummary::default();
    for o in g
        .result
        .optimizers
        .iter()
        .filter(|o| o.optimizer.starts_with(prefix))
    {
        s.evaluations += o.evaluations;
        if let Some(c) = o.best_cost {
            s.best_cost = Some(s.best_cost.map_or(c, |b| b.min(c)));
        }
    }
    s.pruned = g
        .history
        .iter()
        .filter(|e| e.pruned && e.optimizer.starts_with(prefix))
        .count() as u64;
    s
}

/// The sim-to-real rounds of `rig`, as result.json and `--json` give them.
pub fn sim_to_real_rounds(rig: &pb::RigProgress) -> Vec<twintune_report::SimToRealRound> {
    rig.sim_to_real
        .iter()
        .map(|r| twintune_report::SimToRealRound {
            round: r.round,
            model_id: r.model_id.clone(),
            samples: r.samples,
            free_run_error_pct: r.free_run_error_pct,
            predicted_cost: r.predicted_cost,
            candidates: r.candidates,
        })
        .collect()
}

/// `result.json` from the campaign; `model_val` is Table 1 recomputed here
/// (its errors win over the ones the coordinator recorded).
fn result_json(
    g: &Gathered,
    model_val: Option<&ModelValidation>,
    closed_loop: Option<ClosedLoop>,
    check: Option<PanelCheck>,
    phase_seconds: &[(String, f64)],
) -> ResultJson {
    let rig = g.status.rig.clone().unwrap_or_default();
    let fin = final_trial(&g.trials, &rig.final_params);
    let fm = fin.and_then(|t| t.metrics);
    let (confirm, stats): (Vec<_>, Vec<_>) = confirm_candidates(g).into_iter().unzip();
    let winner_stats = confirm
        .iter()
        .zip(&stats)
        .find(|(c, _)| c.chosen)
        .and_then(|(_, s)| *s);
    let trial = |phase: &str| trial_result(g.trials.iter().find(|t| t.phase == phase && done(t)));
    // the model's own training configuration, which names its twin
    let trained = g.model.as_ref().map(|m| m.first().train_config());
    ResultJson {
        campaign_id: g.status.campaign_id.clone(),
        state: pb::CampaignState::try_from(g.status.state)
            .map(|s| s.label())
            .unwrap_or("unknown")
            .to_string(),
        message: g.status.message.clone(),
        model: ModelResult {
            check,
            closed_loop,
            id: rig.model_id.clone(),
            dataset_id: rig.dataset_id.clone(),
            samples: rig.samples_collected,
            sensor: trained.map(|c| c.sensor),
            twin: trained.map(|c| c.twin.to_string()).unwrap_or_default(),
            teacher_forced_error_pct: model_val
                .map(|m| m.teacher_forced_error_pct)
                .or(rig.teacher_forced_error_pct),
            free_run_error_pct: model_val
                .map(|m| m.free_run_error_pct)
                .or(rig.free_run_error_pct),
            learning_curve: rig
                .learning_curve
                .iter()
                .map(twintune_proto::learning_point_from_pb)
                .collect(),
        },
        optimize: OptimizeResult {
            random_walk: optimizer_summary(g, "chain-"),
            ga: optimizer_summary(g, "population-"),
            best_params: named(g.spec.loop_config.law.kind, &simulated_optimum(g)),
            scenarios: g.spec.robust.scenarios,
            aggregate: g.spec.robust.aggregate.name().to_string(),
            law: g.spec.loop_config.law.kind.name().to_string(),
            drift: g.spec.loop_config.law.drift,
            max_event_ratio: g.spec.constraints.max_event_ratio,
            max_plateau_end_error_um: g
                .spec
                .constraints
                .plateau_limit(g.spec.loop_config.law.e_min_um),
            feasible: g
                .result
                .overall
                .as_ref()
                .and_then(|o| o.best_violation)
                .map(|v| v <= 0.0),
            optimizers: tradeoff_points(g),
        },
        rig: RigResult {
            final_passes: winner_stats.map(|s| s.passes),
            trials: g.trials.len() as u64,
            plateau_end_error_um: winner_stats
                .map(|s| s.median_plateau_end_error_um)
                .or(fm.as_ref().map(|m| m.plateau_end_error_um)),
            events: winner_stats
                .map(|s| s.median_events.round() as u64)
                .or(fm.as_ref().map(|m| m.events)),
            iterations: fm.as_ref().map(|m| m.iterations),
            confirm,
            initial: trial("initial"),
            validated: trial("validate"),
            final_trial: trial_result(fin),
            check: trial("check"),
            ..RigResult::from_progress(rig_progress_view(&rig, g.spec.loop_config.law.kind))
        },
        // a phase entered twice (adaptive collection) keeps its last time
        seconds: phase_seconds.iter().cloned().collect(),
    }
}

/// `result.json` and the report's data.
pub fn build(
    g: &Gathered,
    crystal: Option<&CrystalParams>,
    phase_seconds: &[(String, f64)],
    title: &str,
) -> (ResultJson, ReportData) {
    let rig = g.status.rig.clone().unwrap_or_default();
    let optimum = simulated_optimum(g);
    let validated = g.trials.iter().find(|t| t.phase == "validate" && done(t));
    let initial = g.trials.iter().find(|t| t.phase == "initial" && done(t));
    let check = g.trials.iter().find(|t| t.phase == "check" && done(t));
    let fin = final_trial(&g.trials, &rig.final_params);
    let loop_figures = closed_loop(g);
    let panel = panel_check(g);
    let model_val = validation(g).map(|m| ModelValidation {
        closed_loop: loop_figures.clone(),
        check: panel.clone(),
        ..m
    });
    let result = result_json(g, model_val.as_ref(), loop_figures, panel, phase_seconds);
    let fm = fin.and_then(|t| t.metrics);

    let mut rig_runs = Vec::new();
    if let Some(t) = initial {
        rig_runs.push(trial_run(t, "P[0] on the rig"));
    }
    if let Some(t) = validated {
        rig_runs.push(trial_run(
            t,
            "simulated optimum on the rig (before refinement)",
        ));
    }
    if let Some(t) = fin
        && Some(t.index) != validated.map(|v| v.index)
    {
        rig_runs.push(trial_run(
            t,
            if t.phase == "confirm" {
                "final parameters on the rig (the median of their confirmation re-runs)"
            } else {
                "refined parameters on the rig (after refinement)"
            },
        ));
    }
    let events_per_1000 = fm
        .as_ref()
        .map(|m| {
            format!(
                "{:.0}",
                1000.0 * m.events as f64 / m.iterations.max(1) as f64
            )
        })
        .unwrap_or_else(|| "-".into());
    let opt =
        |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |x| format!("{x:.digits$}"));
    let comparison = vec![
        Comparison {
            quantity: "model free-run error (Table 1)".into(),
            this_run: format!("{} %", opt(result.model.free_run_error_pct, 2)),
            paper: "5.13 %".into(),
        },
        Comparison {
            quantity: "training samples".into(),
            this_run: rig.samples_collected.to_string(),
            paper: "13,000".into(),
        },
        Comparison {
            quantity: "simulated evaluations".into(),
            this_run: g.status.evaluations.to_string(),
            paper: "5,000 (random walk)".into(),
        },
        Comparison {
            quantity: "refinement trials on the rig".into(),
            this_run: g
                .trials
                .iter()
                .filter(|t| t.phase == "refine")
                .count()
                .to_string(),
            paper: "about 20".into(),
        },
        Comparison {
            quantity: "events per 1000 iterations, final controller".into(),
            this_run: events_per_1000,
            paper: "230".into(),
        },
        Comparison {
            quantity: "plateau-end error, final controller".into(),
            this_run: format!("{} um", opt(fm.as_ref().map(|m| m.plateau_end_error_um), 2)),
            paper: "within the 0.5 um deadband".into(),
        },
        Comparison {
            quantity: "rig cost J: P[0] / simulated optimum / final (mean of re-runs)".into(),
            this_run: format!(
                "{} / {} / {}{}",
                opt(rig.initial_cost, 0),
                opt(rig.validated_cost, 0),
                opt(rig.final_cost, 0),
                match rig.final_cost_sd {
                    Some(sd) if rig.final_runs > 0 =>
                        format!(" +- {sd:.0} (sd of {} re-runs)", rig.final_runs),
                    _ => String::new(),
                }
            ),
            paper: "refinement lowers J of the simulated optimum".into(),
        },
        Comparison {
            quantity: "rig time: collection pulses + trial iterations".into(),
            this_run: format!(
                "{} + {} = {:.1} h at 3 s per iteration",
                rig.collection_pulses,
                rig.trial_iterations,
                (rig.collection_pulses + rig.trial_iterations) as f64 * PAPER_ITERATION_S / 3600.0
            ),
            paper: "13,000 pulses + about 22 trials".into(),
        },
    ];
    let report = ReportData {
        title: title.to_string(),
        summary: vec![
            format!("campaign {} ({})", g.status.campaign_id, g.status.name),
            format!("control law: {}", g.spec.loop_config.law.kind),
            format!("rig {} with crystal {}", rig.rig_id, rig.crystal),
            format!(
                "model {} trained on {} samples",
                if rig.model_id.is_empty() {
                    "-"
                } else {
                    &rig.model_id
                },
                rig.samples_collected
            ),
            format!("state: {} {}", result.state, g.status.message),
        ],
        crystal_curves: crystal.map(crystal_curves).unwrap_or_default(),
        model: model_val,
        param_names: g.spec.param_names(),
        optimizers: histories(g),
        tradeoff: tradeoff_points(g),
        max_event_ratio: Some(g.spec.constraints.max_event_ratio),
        surrogate_run: surrogate_run(g, &optimum),
        rig_runs,
        random_reference_run: check.map(|t| trial_run(t, "final parameters, random plateaus")),
        comparison,
        phase_seconds: phase_seconds.to_vec(),
    };
    (result, report)
}

/// The simulated optimum: what validation ran (or the overall best).
fn simulated_optimum(g: &Gathered) -> Vec<f64> {
    if let Some(t) = g.trials.iter().find(|t| t.phase == "validate") {
        return t.params.clone();
    }
    g.result
        .overall
        .as_ref()
        .map(|o| o.best_params.clone())
        .unwrap_or_default()
}

/// Writes `DIR/result.json`, `DIR/report.html` and, once the campaign has
/// delivered a controller, `DIR/controller.toml` (a stale one is removed
/// where it has not: it would be taken for this campaign's). Says what it
/// wrote, for the command's last line.
pub fn write(dir: &Path, result: &ResultJson, report: &ReportData) -> anyhow::Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let json = dir.join("result.json");
    twintune_control::write_atomic(&json, serde_json::to_string_pretty(result)?.as_bytes())
        .with_context(|| format!("writing {}", json.display()))?;
    let html = dir.join("report.html");
    write_report(report, &html).with_context(|| format!("writing {}", html.display()))?;
    let controller = dir.join(CONTROLLER_FILE);
    let mut wrote = vec![json.display().to_string(), html.display().to_string()];
    match delivered_controller(result) {
        Some(text) => {
            twintune_control::write_atomic(&controller, text.as_bytes())
                .with_context(|| format!("writing {}", controller.display()))?;
            wrote.push(format!(
                "{} (the delivered controller)",
                controller.display()
            ));
        }
        None => match std::fs::remove_file(&controller) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(e).with_context(|| format!("removing stale {}", controller.display()));
            }
        },
    }
    Ok(format!("wrote {}", wrote.join(", ")))
}

/// The delivered controller's file in a result directory.
pub const CONTROLLER_FILE: &str = "controller.toml";

/// `rig.final_params` as a params file naming the law it was tuned and
/// confirmed under, headed by what its re-runs measured; `None` before the
/// campaign delivered one, or for a law this build does not know.
pub fn delivered_controller(result: &ResultJson) -> Option<String> {
    let table = result.rig.final_params.as_ref()?;
    let law: twintune_control::LawKind = result.optimize.law.parse().ok()?;
    let params = ControllerParams::from_table(law, table).ok()?;
    let rig = &result.rig;
    let measured = match (rig.final_cost, rig.final_cost_sd) {
        (Some(j), Some(sd)) => format!(
            "confirmed on rig {} ({}): J {j:.0} +- {sd:.0} over {} re-runs, {} passing",
            rig.rig_id,
            rig.crystal,
            rig.final_runs,
            rig.final_passes.map_or("?".to_string(), |p| p.to_string())
        ),
        (Some(j), None) => format!("J {j:.0} on rig {} ({})", rig.rig_id, rig.crystal),
        _ => format!("from rig {} ({})", rig.rig_id, rig.crystal),
    };
    let header = format!(
        "The controller campaign {} delivered, under the {law} law (result.json rig.final_params);\n\
         {measured}.\n\
         Re-run it: twintune simulate --params THIS_FILE --device URL",
        result.campaign_id
    );
    Some(crate::params_file::controller_toml(
        &header,
        &params,
        result.optimize.drift,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(cost: f64) -> pb::ConfirmRun {
        twintune_proto::rerun_to_pb(Some(&twintune_control::Rerun {
            cost,
            events: 10,
            iterations: 1000,
            plateau_end_error_um: 0.2,
        }))
    }

    /// What must hold: the report's confirm stage is the coordinator's
    /// (its candidates, order, labels and re-runs), never regrouped from
    /// the trial log, whose trials it cannot tell apart.
    #[test]
    fn the_confirm_stage_is_read_from_the_coordinator_not_rebuilt_from_trials() {
        let (a, b) = (vec![1.0; 8], vec![2.0; 8]);
        let confirm = vec![
            pb::ConfirmCandidate {
                source: "refined".into(),
                params: a.clone(),
                runs: vec![run(100.0), twintune_proto::rerun_to_pb(None), run(120.0)],
            },
            pb::ConfirmCandidate {
                source: "simulated optimum".into(),
                params: b.clone(),
                runs: vec![run(150.0)],
            },
        ];
        // A confirm trial in the log that the coordinator did not count
        // (aborted and run again under "rerun") must not show up.
        let stray = pb::Trial {
            phase: "confirm".into(),
            params: vec![3.0; 8],
            state: pb::TrialState::Done as i32,
            cost: Some(1.0),
            ..Default::default()
        };
        let g = Gathered {
            status: pb::CampaignStatus {
                rig: Some(pb::RigProgress {
                    final_params: a.clone(),
                    confirm,
                    ..Default::default()
                }),
                ..Default::default()
            },
            result: Default::default(),
            spec: CampaignSpec {
                rig: Some(Default::default()),
                ..CampaignSpec::example()
            },
            trials: vec![stray],
            history: vec![],
            model: None,
            dataset: None,
        };
        let got = confirm_candidates(&g);
        assert_eq!(got.len(), 2);
        let (refined, stats) = &got[0];
        assert_eq!(refined.source, "refined");
        assert!(refined.chosen);
        assert_eq!(refined.costs, vec![Some(100.0), None, Some(120.0)]);
        assert_eq!(refined.events, vec![Some(10), None, Some(10)]);
        assert_eq!(refined.runs, 2);
        assert_eq!(refined.mean, Some(110.0));
        assert_eq!(stats.map(|s| s.runs), Some(2));
        assert_eq!(refined.passes, 2, "0.2 um and 1 % events pass");
        let (simulated, _) = &got[1];
        assert_eq!(simulated.source, "simulated optimum");
        assert!(!simulated.chosen);
        assert_eq!(simulated.costs, vec![Some(150.0)]);
    }
}

//! The coordinator's work on the wire: jobs out (domain -> wire) and their
//! results in (wire -> domain), so its state machine speaks only
//! `twintune-campaign`'s [`EvalBatch`], [`RigJob`], [`TrainJob`] and results.
//! Jobs fail to encode only with a reference the wire cannot carry (a CSV
//! file not read into its values), which a validated spec never holds.

use crate::convert::{metrics_from_pb, robust_json};
use crate::pb;
use twintune_campaign::{
    EvalBatch, EvalContext, EvalResult, JobResult, Measured, RefineSearch, RigJob, RigTelemetry,
    RigWork, SearchCandidate, SpecError, TrainJob, TrainResult, TrainedModel,
};

impl TryFrom<&EvalContext> for pb::EvalContext {
    type Error = SpecError;

    fn try_from(c: &EvalContext) -> Result<Self, SpecError> {
        Ok(pb::EvalContext {
            campaign_id: c.campaign_id.clone(),
            plant: Some((&c.plant).into()),
            reference: Some((&c.reference).try_into()?),
            iterations: c.iterations,
            r#loop: Some((&c.loop_config).into()),
            seed: c.seed,
            robust_json: robust_json(&c.robust),
            constraints_json: serde_json::to_string(&c.constraints).expect("constraints serialise"),
        })
    }
}

impl TryFrom<&EvalBatch> for pb::Batch {
    type Error = SpecError;

    fn try_from(b: &EvalBatch) -> Result<Self, SpecError> {
        Ok(pb::Batch {
            batch_id: b.id.clone(),
            deadline_unix_ms: b.deadline_unix_ms,
            contexts: b
                .contexts
                .iter()
                .map(pb::EvalContext::try_from)
                .collect::<Result<_, _>>()?,
            tasks: b
                .tasks
                .iter()
                .map(|t| pb::EvalTask {
                    context: t.context,
                    task: t.task,
                    params: t.params.clone(),
                    prune: t.prune.map(pb::PruneBound::from),
                })
                .collect(),
            trace_context: b.trace_context.clone().into_iter().collect(),
            // Stamped by the service that leases it (the domain has no lease).
            lease_epoch: 0,
        })
    }
}

/// A cost and its metrics as a sender reports them.
fn measured(
    cost: f64,
    metrics: Option<&pb::CandidateMetrics>,
    pruned: bool,
    members: u32,
) -> Measured {
    Measured {
        cost,
        metrics: metrics.map(|m| metrics_from_pb(cost, m)),
        pruned,
        members: members.max(1),
    }
}

/// A non-empty error is the outcome; otherwise the measurement.
fn outcome<T>(error: &str, ok: impl FnOnce() -> T) -> Result<T, String> {
    if error.is_empty() {
        Ok(ok())
    } else {
        Err(error.to_string())
    }
}

impl From<&pb::CandidateResult> for EvalResult {
    fn from(r: &pb::CandidateResult) -> Self {
        EvalResult {
            task: r.task,
            outcome: outcome(&r.error, || {
                measured(r.cost, r.metrics.as_ref(), r.pruned, r.members)
            }),
        }
    }
}

impl TryFrom<&RigJob> for pb::RigJob {
    type Error = SpecError;

    fn try_from(j: &RigJob) -> Result<Self, SpecError> {
        use pb::rig_job::Job;
        let job = match &j.work {
            RigWork::Collect(c) => Job::Collect(pb::CollectJob {
                samples: c.samples,
                vmax_volts: c.vmax_volts,
                seed: c.seed,
                design: c.design.name().to_string(),
            }),
            RigWork::Trial(t) => Job::Trial(pb::TrialJob {
                params: t.params.clone(),
                reference: Some((&t.reference).try_into()?),
                iterations: t.iterations,
                r#loop: Some((&t.loop_config).into()),
                prune_above: t.prune_above,
                trial_index: t.index,
            }),
        };
        Ok(pb::RigJob {
            job_id: j.job_id.clone(),
            campaign_id: j.campaign_id.clone(),
            job: Some(job),
            // Stamped by the service that sends it (the domain has no lease).
            lease_epoch: 0,
            lease_generation: String::new(),
        })
    }
}

impl From<&pb::JobResult> for JobResult {
    fn from(r: &pb::JobResult) -> Self {
        JobResult {
            job_id: r.job_id.clone(),
            // a rig trial runs one plant
            outcome: outcome(&r.error, || {
                measured(r.cost, r.metrics.as_ref(), r.pruned, 1)
            }),
        }
    }
}

impl TryFrom<&RefineSearch> for pb::RefineSearch {
    type Error = SpecError;

    fn try_from(s: &RefineSearch) -> Result<Self, SpecError> {
        Ok(pb::RefineSearch {
            center: s.center.clone(),
            lower: s.lower.clone(),
            upper: s.upper.clone(),
            reference: Some((&s.reference).try_into()?),
            iterations: s.iterations,
            r#loop: Some((&s.loop_config).into()),
            seed: s.seed,
            chains: s.chains,
            budget: s.budget,
            step_scale: s.step_scale,
        })
    }
}

impl TryFrom<&TrainJob> for pb::TrainJob {
    type Error = SpecError;

    fn try_from(j: &TrainJob) -> Result<Self, SpecError> {
        Ok(pb::TrainJob {
            job_id: j.job_id.clone(),
            campaign_id: j.campaign_id.clone(),
            dataset_csv: j.dataset_csv.clone(),
            preset: j.preset.clone(),
            epochs: j.epochs,
            seed: j.seed,
            holdout_fraction: j.holdout_fraction,
            compare_samples: j.compare_samples,
            search: j.search.as_ref().map(TryInto::try_into).transpose()?,
            gate: j.gate,
            sensor: j.sensor,
            twin: j.twin.clone(),
            relays: u32::try_from(j.relays).map_err(|_| {
                SpecError::new("rig.train.relays", format!("{} is too large", j.relays))
            })?,
        })
    }
}

impl From<&pb::TrainResult> for TrainResult {
    fn from(r: &pb::TrainResult) -> Self {
        TrainResult {
            job_id: r.job_id.clone(),
            outcome: outcome(&r.error, || TrainedModel {
                model: r.model.clone(),
                model_id: r.model_id.clone(),
                teacher_forced_error_pct: r.teacher_forced_error_pct,
                free_run_error_pct: r.free_run_error_pct,
                free_run_error_se_pct: r.free_run_error_se_pct,
                gain: r.compared.then_some((r.gain_pct, r.gain_se_pct)),
                kept_earlier: r.kept_earlier,
                candidates: r
                    .candidates
                    .iter()
                    .map(|c| SearchCandidate {
                        params: c.params.clone(),
                        cost: c.cost,
                    })
                    .collect(),
                drift: crate::drift_from_pb(r.drift_decay, r.drift_um_per_v2),
            }),
        }
    }
}

impl From<&pb::RigTelemetry> for RigTelemetry {
    fn from(t: &pb::RigTelemetry) -> Self {
        RigTelemetry {
            position_um: t.position_um,
            temperature_c: t.temperature_c,
            pulses_fired: t.pulses_fired,
            estopped: t.estopped,
            job_id: t.job_id.clone(),
            job_done: t.job_done,
            job_total: t.job_total,
            hold: t.hold.clone(),
        }
    }
}

impl From<&RigTelemetry> for pb::RigTelemetry {
    fn from(t: &RigTelemetry) -> Self {
        pb::RigTelemetry {
            position_um: t.position_um,
            temperature_c: t.temperature_c,
            pulses_fired: t.pulses_fired,
            estopped: t.estopped,
            job_id: t.job_id.clone(),
            job_done: t.job_done,
            job_total: t.job_total,
            hold: t.hold.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use twintune_campaign::{CampaignSpec, CollectJob, EvalTask, TrialJob};
    use twintune_control::{LoopConfig, ReferenceSpec};
    use twintune_optim::Score;

    #[test]
    fn a_batch_goes_on_the_wire_as_the_worker_decodes_it() {
        let spec = CampaignSpec::example();
        let batch = EvalBatch {
            id: "e-7".into(),
            deadline_unix_ms: 99,
            contexts: vec![EvalContext::of("c-1", &spec)],
            tasks: vec![
                EvalTask {
                    context: 0,
                    task: 0,
                    params: vec![1.0, 2.0],
                    prune: Some(Score {
                        cost: 5.0,
                        violation: 0.25,
                    }),
                },
                EvalTask {
                    context: 0,
                    task: 1,
                    params: vec![3.0],
                    prune: None,
                },
            ],
            trace_context: [("traceparent".to_string(), "00-ab".to_string())].into(),
        };
        let w = pb::Batch::try_from(&batch).unwrap();
        assert_eq!((w.batch_id.as_str(), w.deadline_unix_ms), ("e-7", 99));
        assert_eq!(w.trace_context["traceparent"], "00-ab");
        let ctx = &w.contexts[0];
        assert_eq!(ctx.campaign_id, "c-1");
        assert_eq!(ctx.iterations, spec.iterations as u64);
        let reference = ReferenceSpec::try_from(ctx.reference.clone().unwrap()).unwrap();
        assert_eq!(reference, spec.reference);
        assert_eq!(
            LoopConfig::try_from(ctx.r#loop.clone().unwrap()).unwrap(),
            spec.loop_config
        );
        assert_eq!(crate::context_robust(ctx).unwrap(), spec.robust);
        assert_eq!(crate::context_constraints(ctx).unwrap(), spec.constraints);
        assert_eq!(w.tasks[0].prune.map(Score::from), batch.tasks[0].prune);
        assert_eq!(w.tasks[1].prune, None);
        assert_eq!(w.tasks[1].params, vec![3.0]);
    }

    #[test]
    fn a_context_with_an_unread_csv_reference_names_the_field() {
        let mut c = EvalContext::of("c-1", &CampaignSpec::example());
        c.reference = ReferenceSpec::Csv {
            path: "r.csv".into(),
        };
        assert_eq!(
            pb::EvalContext::try_from(&c).unwrap_err().field,
            "reference.kind"
        );
    }

    #[test]
    fn results_come_in_as_a_measurement_or_an_error() {
        let ok = pb::CandidateResult {
            task: 3,
            cost: 12.0,
            metrics: Some(pb::CandidateMetrics {
                events: 4,
                iterations: 10,
                ..Default::default()
            }),
            error: String::new(),
            pruned: true,
            members: 0,
        };
        let r = EvalResult::from(&ok);
        assert_eq!(r.task, 3);
        let m = r.outcome.unwrap();
        // an older worker's 0: one model
        assert_eq!((m.cost, m.pruned, m.members), (12.0, true, 1));
        let three = EvalResult::from(&pb::CandidateResult {
            members: 3,
            ..ok.clone()
        });
        assert_eq!(three.outcome.unwrap().members, 3);
        let metrics = m.metrics.unwrap();
        assert_eq!(
            (metrics.cost, metrics.events, metrics.iterations),
            (12.0, 4, 10)
        );
        let failed = pb::JobResult {
            job_id: "j".into(),
            error: "refused: vmax".into(),
            cost: 1.0,
            ..Default::default()
        };
        assert_eq!(
            JobResult::from(&failed).outcome,
            Err("refused: vmax".into())
        );
        let bare = pb::JobResult {
            job_id: "j".into(),
            cost: 7.0,
            ..Default::default()
        };
        let m = JobResult::from(&bare).outcome.unwrap();
        assert_eq!((m.cost, m.metrics, m.pruned), (7.0, None, false));
    }

    #[test]
    fn a_rig_job_and_a_train_job_go_on_the_wire_whole() {
        let spec = CampaignSpec::example();
        let trial = RigJob {
            job_id: "j-1".into(),
            campaign_id: "c-1".into(),
            work: RigWork::Trial(TrialJob {
                params: vec![1.0],
                reference: spec.reference.clone(),
                iterations: 40,
                loop_config: spec.loop_config,
                prune_above: Some(9.5),
                index: 3,
            }),
        };
        let w = pb::RigJob::try_from(&trial).unwrap();
        let Some(pb::rig_job::Job::Trial(t)) = &w.job else {
            panic!("a trial job: {w:?}")
        };
        assert_eq!((t.iterations, t.prune_above), (40, Some(9.5)));
        assert_eq!(t.trial_index, 3, "the trial's index goes with it");
        let collect = RigJob {
            work: RigWork::Collect(CollectJob {
                samples: 5,
                vmax_volts: 80.0,
                seed: 2,
                design: twintune_control::CollectDesign::Ramps,
            }),
            ..trial
        };
        let w = pb::RigJob::try_from(&collect).unwrap();
        assert_eq!(
            w.job,
            Some(pb::rig_job::Job::Collect(pb::CollectJob {
                samples: 5,
                vmax_volts: 80.0,
                seed: 2,
                design: "ramps".into(),
            }))
        );
        let search = RefineSearch {
            center: vec![1.0],
            lower: vec![0.5],
            upper: vec![1.5],
            reference: spec.reference.clone(),
            iterations: 40,
            loop_config: spec.loop_config,
            seed: 3,
            chains: 4,
            budget: 50,
            step_scale: 0.25,
        };
        let job = TrainJob {
            job_id: "t-1".into(),
            campaign_id: "c-1".into(),
            dataset_csv: b"voltage_v,position_um,t_ms\n".to_vec(),
            preset: "compact".into(),
            epochs: 2,
            seed: 1,
            holdout_fraction: 0.2,
            compare_samples: 0,
            gate: true,
            relays: 8,
            sensor: true,
            twin: "preisach".into(),
            search: Some(search),
        };
        let w = pb::TrainJob::try_from(&job).unwrap();
        let s = w.search.unwrap();
        assert_eq!((s.chains, s.budget, s.step_scale), (4, 50, 0.25));
        assert_eq!((w.epochs, w.preset.as_str()), (2, "compact"));
        assert_eq!((w.gate, w.relays, w.sensor), (true, 8, true));
        assert_eq!(w.twin, "preisach");
    }

    #[test]
    fn telemetry_round_trips_through_the_wire() {
        let t = pb::RigTelemetry {
            position_um: 3.5,
            temperature_c: Some(31.0),
            pulses_fired: 12,
            estopped: true,
            job_id: "j".into(),
            job_done: 4,
            job_total: 9,
            hold: "smoke".into(),
        };
        assert_eq!(pb::RigTelemetry::from(&RigTelemetry::from(&t)), t);
    }

    #[test]
    fn a_train_result_keeps_the_gain_only_when_compared() {
        let r = pb::TrainResult {
            job_id: "t".into(),
            model: vec![1, 2],
            model_id: "m-1".into(),
            free_run_error_pct: 2.0,
            gain_pct: 0.4,
            gain_se_pct: 0.1,
            compared: false,
            candidates: vec![pb::SearchCandidate {
                params: vec![1.0],
                cost: 3.0,
            }],
            ..Default::default()
        };
        let m = TrainResult::from(&r).outcome.unwrap();
        assert_eq!(m.gain, None);
        assert_eq!(m.candidates[0].cost, 3.0);
        assert_eq!(m.drift, None, "a gain of 0 is none fitted");
        let m = TrainResult::from(&pb::TrainResult {
            compared: true,
            ..r.clone()
        })
        .outcome
        .unwrap();
        assert_eq!(m.gain, Some((0.4, 0.1)));
        let m = TrainResult::from(&pb::TrainResult {
            drift_decay: 0.86,
            drift_um_per_v2: -3.8e-6,
            ..r.clone()
        })
        .outcome
        .unwrap();
        let drift = twintune_control::ThermalDrift {
            decay: 0.86,
            um_per_v2: -3.8e-6,
        };
        assert_eq!(m.drift, Some(drift));
        let e = TrainResult::from(&pb::TrainResult {
            error: "out of memory".into(),
            ..r
        });
        assert_eq!(e.outcome, Err("out of memory".into()));
    }
}

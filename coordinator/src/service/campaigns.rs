//! The campaign service: submit, status, watch, cancel, results, history
//! and trials.

use std::future::Future;
use std::sync::atomic::Ordering;
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};
use tracing::Instrument;
use twintune_campaign::{CampaignSpec, PlantSpec};
use twintune_control::LawKind;
use twintune_optim::Optimizer;
use twintune_proto::pb::campaign_service_server::CampaignService;
use twintune_proto::{ServiceError, pb};
use twintune_store::{ArtifactKind, CampaignRecord, CampaignState, Store};
use twintune_telemetry::FutureExt as _;

use super::{BoxStream, Coordinator, Handle, store_unavailable, views};
use crate::core::{Campaign, Phase, RigProgress, now_ms};

impl<S: Store + Clone> Coordinator<S> {
    /// Stores and starts a campaign. Its `campaign` span begins the
    /// campaign's trace (a child of the caller's, when the caller runs this
    /// in a traced context), and every batch lease, evaluation and state
    /// write of the campaign joins that trace.
    #[tracing::instrument(name = "campaign", skip_all, fields(campaign = tracing::field::Empty))]
    pub async fn submit(&self, spec: pb::CampaignSpec) -> Result<String, ServiceError> {
        let mut spec = CampaignSpec::try_from(spec)?;
        // a spec from the wire may not have been parsed from a file here
        spec.apply_rig_budget();
        spec.validate()?;
        match &spec.plant {
            PlantSpec::Crystal { toml } => {
                twintune_crystal::CrystalParams::from_toml_str(toml, "crystal")
                    .map_err(|e| ServiceError::invalid("crystal", e.to_string()))?;
            }
            PlantSpec::Model { id } => {
                let found = self
                    .store
                    .artifact(ArtifactKind::Model, id)
                    .await
                    .map_err(store_unavailable)?;
                let Some((info, _)) = found else {
                    return Err(ServiceError::invalid(
                        "model",
                        format!("no model {id}; upload it with `twintune model upload`"),
                    ));
                };
                // the thermal law runs the drift the model fitted on its
                // data, recorded in the stored spec, unless the spec pins one
                let law = &mut spec.loop_config.law;
                if law.kind == LawKind::Thermal && law.drift.is_none() {
                    law.drift = info
                        .drift()
                        .map_err(|e| ServiceError::invalid("model", format!("model {id}: {e}")))?;
                }
            }
            // The rig's crystal is known once the rig registers.
            PlantSpec::FromRig => {}
        }
        // A rig campaign given a model starts at optimize.
        let rig_progress = match (&spec.rig, &spec.plant) {
            (Some(_), PlantSpec::Model { id }) => Some(
                serde_json::to_value(RigProgress {
                    phase: Phase::Optimize,
                    model_id: id.clone(),
                    ..Default::default()
                })
                .map_err(|e| ServiceError::Internal(e.to_string()))?,
            ),
            _ => None,
        };
        // Chains and populations first: building the optimisers allocates
        // them (and each population's first generation).
        self.limits.check(&spec, 0)?;
        let opts = spec.optimizers()?;
        self.limits
            .check(&spec, opts.iter().map(|o| o.budget()).sum())?;
        let running = self.core().running_campaigns();
        if running >= self.limits.max_running_campaigns {
            return Err(ServiceError::ResourceExhausted(format!(
                "{running} campaigns are running, this coordinator's limit (--max-campaigns); wait for one to end or cancel one"
            )));
        }
        let id = uuid::Uuid::new_v4().to_string();
        tracing::Span::current().record("campaign", id.as_str());
        let now = now_ms();
        let record = CampaignRecord {
            id: id.clone(),
            name: spec.name.clone(),
            state: CampaignState::Running,
            spec: serde_json::to_value(&spec).map_err(|e| ServiceError::Internal(e.to_string()))?,
            budget: opts.iter().map(|o| o.budget()).sum(),
            created_unix_ms: now,
            updated_unix_ms: now,
            message: String::new(),
            trace_context: twintune_telemetry::inject_current().into_iter().collect(),
            rig: rig_progress,
        };
        let states: Vec<String> = opts.iter().map(|o| o.to_json()).collect();
        self.store
            .create_campaign(&record, &states)
            .instrument(tracing::info_span!("state_write", campaigns = 1))
            .await
            .map_err(store_unavailable)?;
        tracing::info!(campaign = %id, budget = record.budget, "campaign submitted");
        self.metrics
            .campaigns_submitted
            .fetch_add(1, Ordering::Relaxed);
        let status = {
            let c = Campaign::new(record, spec, opts, 0, 0).map_err(ServiceError::Internal)?;
            let s = views::campaign_status(&c);
            self.core().insert(c);
            s
        };
        self.publish(status);
        self.work.notify_waiters();
        Ok(id)
    }

    /// Status from memory for campaigns this coordinator runs, else from the store.
    pub async fn status(&self, id: &str) -> Result<pb::CampaignStatus, ServiceError> {
        if let Some(s) = views::status(&self.core(), id) {
            return Ok(s);
        }
        let snap = self
            .store
            .campaign_snapshot(id)
            .await
            .map_err(store_unavailable)?
            .ok_or(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            })?;
        let c = self.load(snap)?;
        Ok(views::campaign_status(&c))
    }

    fn load(&self, snap: twintune_store::CampaignSnapshot) -> Result<Campaign, ServiceError> {
        let spec: CampaignSpec = serde_json::from_value(snap.record.spec.clone())
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        let opts = snap
            .optimizers
            .iter()
            .map(|s| Optimizer::from_json(s))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        Campaign::new(snap.record, spec, opts, snap.applied, snap.failed)
            .map_err(ServiceError::Internal)
    }

    pub async fn result(&self, id: &str) -> Result<pb::CampaignResult, ServiceError> {
        if let Some(r) = self.core().campaign(id).map(views::campaign_result) {
            return Ok(r);
        }
        let snap = self
            .store
            .campaign_snapshot(id)
            .await
            .map_err(store_unavailable)?
            .ok_or(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            })?;
        Ok(views::campaign_result(&self.load(snap)?))
    }

    pub async fn list(&self) -> Result<Vec<pb::CampaignStatus>, ServiceError> {
        let records = self.store.campaigns().await.map_err(store_unavailable)?;
        let mut out = Vec::with_capacity(records.len());
        for r in records {
            out.push(self.status(&r.id).await?);
        }
        Ok(out)
    }

    pub fn cancel(&self, id: &str) -> Result<pb::CampaignStatus, ServiceError> {
        let status = {
            let mut core = self.core();
            let commit = core.cancel(id).ok_or(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            })?;
            self.queue_commit(commit);
            views::status(&core, id).expect("just cancelled")
        };
        self.publish(status.clone());
        Ok(status)
    }

    pub async fn trials(&self, id: &str, with_trace: bool) -> Result<Vec<pb::Trial>, ServiceError> {
        let trials = self.store.trials(id).await.map_err(store_unavailable)?;
        if trials.is_empty()
            && self
                .store
                .campaign(id)
                .await
                .map_err(store_unavailable)?
                .is_none()
        {
            return Err(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            });
        }
        Ok(trials
            .into_iter()
            .map(|t| trial_pb(t, with_trace))
            .collect())
    }
}

fn trial_pb(t: twintune_store::TrialRecord, with_trace: bool) -> pb::Trial {
    use twintune_store::TrialState as S;
    let metrics = t
        .metrics
        .and_then(|m| serde_json::from_value::<twintune_control::RunMetrics>(m).ok());
    pb::Trial {
        index: t.index,
        phase: t.phase,
        rig_id: t.rig_id,
        params: t.params,
        state: match t.state {
            S::Running => pb::TrialState::Running,
            S::Done => pb::TrialState::Done,
            S::Failed => pb::TrialState::Failed,
            S::Aborted => pb::TrialState::Aborted,
            S::Pruned => pb::TrialState::Pruned,
        } as i32,
        cost: t.cost,
        metrics: metrics.as_ref().map(twintune_proto::metrics_to_pb),
        message: t.message,
        started_unix_ms: t.started_unix_ms,
        finished_unix_ms: t.finished_unix_ms,
        iterations_run: t.trace.len() as u64,
        trace: if with_trace {
            t.trace
                .iter()
                .map(|r| pb::TraceRow {
                    r_um: r.r_um,
                    y_um: r.y_um,
                    u_volts: r.u_volts,
                    event: r.event,
                })
                .collect()
        } else {
            Vec::new()
        },
    }
}

fn id_field(id: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(ServiceError::invalid("campaign_id", "must not be empty").into());
    }
    Ok(())
}

#[tonic::async_trait]
impl<S: Store + Clone> CampaignService for Handle<S> {
    async fn submit(
        &self,
        req: Request<pb::SubmitCampaignRequest>,
    ) -> Result<Response<pb::SubmitCampaignResponse>, Status> {
        // The campaign's trace continues the caller's when it sent a traceparent.
        let caller = twintune_telemetry::request_context(&req);
        let spec = req
            .into_inner()
            .spec
            .ok_or_else(|| ServiceError::invalid("spec", "missing"))?;
        let campaign_id = self.c()?.submit(spec).with_context(caller).await?;
        Ok(Response::new(pb::SubmitCampaignResponse { campaign_id }))
    }

    async fn get(
        &self,
        req: Request<pb::GetCampaignRequest>,
    ) -> Result<Response<pb::CampaignStatus>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        Ok(Response::new(self.c()?.status(&id).await?))
    }

    async fn list(
        &self,
        _: Request<pb::ListCampaignsRequest>,
    ) -> Result<Response<pb::ListCampaignsResponse>, Status> {
        Ok(Response::new(pb::ListCampaignsResponse {
            campaigns: self.c()?.list().await?,
        }))
    }

    type WatchStream = BoxStream<pb::CampaignStatus>;

    async fn watch(
        &self,
        req: Request<pb::WatchCampaignRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        let mut rx = self.c()?.progress.subscribe();
        let first = self.c()?.status(&id).await?;
        let me = self.c()?.clone();
        let stream = async_stream_like(first, move |tx| async move {
            loop {
                tokio::select! {
                    _ = me.stop.cancelled() => return,
                    m = rx.recv() => match m {
                        Ok(s) if s.campaign_id == id => {
                            let done = pb::CampaignState::try_from(s.state).is_ok_and(|s| s.is_terminal());
                            if tx.send(Ok(s)).await.is_err() || done {
                                return;
                            }
                        }
                        Ok(_) => {}
                        Err(broadcast::error::RecvError::Lagged(_)) => {
                            // Fell behind: the latest status says it all.
                            match me.status(&id).await {
                                Ok(s) => if tx.send(Ok(s)).await.is_err() { return },
                                Err(e) => { let _ = tx.send(Err(e.into())).await; return }
                            }
                        }
                        Err(broadcast::error::RecvError::Closed) => return,
                    }
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn cancel(
        &self,
        req: Request<pb::CancelCampaignRequest>,
    ) -> Result<Response<pb::CampaignStatus>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        Ok(Response::new(self.c()?.cancel(&id)?))
    }

    async fn result(
        &self,
        req: Request<pb::CampaignResultRequest>,
    ) -> Result<Response<pb::CampaignResult>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        Ok(Response::new(self.c()?.result(&id).await?))
    }

    async fn history(
        &self,
        req: Request<pb::CampaignHistoryRequest>,
    ) -> Result<Response<pb::CampaignHistory>, Status> {
        let r = req.into_inner();
        id_field(&r.campaign_id)?;
        let count = match r.count {
            0 => 10_000,
            n if n > 10_000 => {
                return Err(
                    ServiceError::invalid("count", format!("at most 10000, got {n}")).into(),
                );
            }
            n => n as usize,
        };
        let store = &self.c()?.store;
        if store
            .campaign(&r.campaign_id)
            .await
            .map_err(store_unavailable)?
            .is_none()
        {
            return Err(ServiceError::NotFound {
                what: "campaign",
                id: r.campaign_id,
            }
            .into());
        }
        let total = store
            .history_len(&r.campaign_id)
            .await
            .map_err(store_unavailable)?;
        let entries = store
            .history(&r.campaign_id, r.start, count)
            .await
            .map_err(store_unavailable)?
            .into_iter()
            .map(|e| pb::HistoryEntry {
                evaluation: e.evaluation,
                optimizer: e.optimizer,
                cost: e.cost,
                best_cost: e.best_cost,
                params: e.params,
                failed: e.failed,
                violation: e.violation,
                event_ratio: e.event_ratio,
                plateau_end_error_um: e.plateau_end_error_um,
                pruned: e.pruned,
            })
            .collect();
        Ok(Response::new(pb::CampaignHistory { entries, total }))
    }

    async fn trials(
        &self,
        req: Request<pb::CampaignTrialsRequest>,
    ) -> Result<Response<pb::CampaignTrials>, Status> {
        let r = req.into_inner();
        id_field(&r.campaign_id)?;
        Ok(Response::new(pb::CampaignTrials {
            trials: self.c()?.trials(&r.campaign_id, r.with_trace).await?,
        }))
    }
}

/// A stream that yields `first`, then whatever `body` sends, ending when the
/// body returns.
fn async_stream_like<T, F, Fut>(first: T, body: F) -> BoxStream<T>
where
    T: Send + 'static,
    F: FnOnce(mpsc::Sender<Result<T, Status>>) -> Fut,
    Fut: Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = mpsc::channel(64);
    let fut = body(tx.clone());
    tokio::spawn(async move {
        if tx.send(Ok(first)).await.is_ok() {
            fut.await;
        }
    });
    Box::pin(ReceiverStream::new(rx))
}

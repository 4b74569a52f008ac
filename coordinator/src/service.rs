//! gRPC adapters over [`Core`]: thin handlers, one committer task that
//! persists commits in the order the core produced them, a lease reaper, and
//! the drain on shutdown.

use crate::core::{Campaign, ConnId, Core, now_ms};
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};
use tracing::Instrument;
use twintune_campaign::{CampaignSpec, PlantSpec};
use twintune_optim::Optimizer;
use twintune_proto::pb::campaign_service_server::{CampaignService, CampaignServiceServer};
use twintune_proto::pb::model_service_server::{ModelService, ModelServiceServer};
use twintune_proto::pb::rig_service_server::{RigService, RigServiceServer};
use twintune_proto::pb::worker_service_server::{WorkerService, WorkerServiceServer};
use twintune_proto::{MAX_MESSAGE_BYTES, ServiceError, pb};
use twintune_store::{
    ArtifactInfo, ArtifactKind, CampaignRecord, CampaignState, Commit, Store, WorkerInfo,
};
use twintune_telemetry::FutureExt as _;

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// Everything the handlers share. The core sits behind a std Mutex: nothing
/// async happens while it is held, and commits are queued while holding it so
/// the committer sees them in the order they were made.
pub struct Coordinator<S: Store> {
    core: Mutex<Core>,
    store: S,
    commits: mpsc::UnboundedSender<Commit>,
    /// Commits queued and not yet persisted, for the drain.
    unpersisted: Arc<AtomicU64>,
    work: Notify,
    progress: broadcast::Sender<pb::CampaignStatus>,
    next_conn: AtomicU64,
    lease: Duration,
    limits: Limits,
    stop: CancellationToken,
    pub metrics: crate::metrics::Metrics,
}

/// Commits queued for the store beyond which no new batch is leased.
pub const MAX_UNPERSISTED_COMMITS: u64 = 1024;

/// What one coordinator accepts, so one submitter cannot exhaust it. Checked
/// on submit, before anything is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Campaigns running at once (ended ones do not count).
    pub max_running_campaigns: usize,
    pub max_chains: u32,
    pub max_populations: u32,
    /// Evaluations one campaign may ask for (all budgets together).
    pub max_evaluations: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_running_campaigns: 100,
            max_chains: 1024,
            max_populations: 64,
            max_evaluations: 10_000_000,
        }
    }
}

impl Limits {
    /// The spec against the per-campaign limits; `budget` is the sum of its
    /// optimisers' budgets.
    pub fn check(&self, spec: &CampaignSpec, budget: u64) -> Result<(), ServiceError> {
        if spec.chains > self.max_chains {
            return Err(ServiceError::invalid(
                "chains",
                format!(
                    "{} is above this coordinator's limit of {} (--max-chains)",
                    spec.chains, self.max_chains
                ),
            ));
        }
        if spec.populations > self.max_populations {
            return Err(ServiceError::invalid(
                "populations",
                format!(
                    "{} is above this coordinator's limit of {} (--max-populations)",
                    spec.populations, self.max_populations
                ),
            ));
        }
        if budget > self.max_evaluations {
            return Err(ServiceError::invalid(
                "random_walk.budget",
                format!(
                    "the campaign asks for {budget} evaluations, above this coordinator's limit of {} (--max-evaluations)",
                    self.max_evaluations
                ),
            ));
        }
        Ok(())
    }
}

fn store_err(e: twintune_store::StoreError) -> Status {
    ServiceError::Unavailable(format!("state store: {e}")).into()
}

impl<S: Store + Clone> Coordinator<S> {
    /// Loads every running campaign from `store` and starts the committer.
    pub async fn start(
        store: S,
        batch_size: usize,
        lease: Duration,
        limits: Limits,
    ) -> anyhow::Result<Arc<Self>> {
        let mut core = Core::new(batch_size, lease);
        let mut recovered: Vec<Commit> = Vec::new();
        for rec in store.campaigns().await? {
            if rec.state != CampaignState::Running {
                continue;
            }
            let Some(snap) = store.campaign_snapshot(&rec.id).await? else {
                continue;
            };
            let spec: CampaignSpec = serde_json::from_value(snap.record.spec.clone())
                .map_err(|e| anyhow::anyhow!("campaign {}: stored spec: {e}", rec.id))?;
            let opts = snap
                .optimizers
                .iter()
                .map(|s| Optimizer::from_json(s))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| anyhow::anyhow!("campaign {}: stored optimizer: {e}", rec.id))?;
            tracing::info!(campaign = %rec.id, applied = snap.applied, "resuming campaign");
            let mut c = Campaign::new(snap.record, spec, opts, snap.applied, snap.failed)
                .map_err(|e| anyhow::anyhow!("campaign {}: {e}", rec.id))?;
            if let Some(commit) = crate::rigs::recover(&mut c) {
                tracing::warn!(campaign = %rec.id, "a rig trial was running when the last coordinator stopped; stored as aborted");
                recovered.push(commit);
            }
            if let Some(run) = c.rig.as_mut()
                && run.progress.phase == crate::rigs::Phase::Train
            {
                let id = run.progress.dataset_id.clone();
                let (_, data) = store
                    .artifact(ArtifactKind::Dataset, &id)
                    .await?
                    .ok_or_else(|| {
                        anyhow::anyhow!("campaign {}: dataset {id} is missing", rec.id)
                    })?;
                run.set_dataset(data);
                // An adaptive collection may go on after this training: its
                // samples so far stay stored until its model is final.
                let stored = store.samples(&rec.id).await?;
                if !stored.is_empty() {
                    run.set_samples(&stored);
                }
            }
            if let Some(run) = c.rig.as_mut()
                && run.progress.phase == crate::rigs::Phase::Collect
            {
                let stored = store.samples(&rec.id).await?;
                if !stored.is_empty() {
                    tracing::info!(campaign = %rec.id, samples = stored.len(), "resuming the collection from its stored samples");
                }
                run.set_samples(&stored);
            }
            core.insert(c);
        }
        for m in store.crystal_models().await? {
            core.crystal_models.insert(m.crystal.clone(), m);
        }
        for commit in &recovered {
            store.commit(commit).await?;
        }
        let (tx, mut rx) = mpsc::unbounded_channel::<Commit>();
        let unpersisted = Arc::new(AtomicU64::new(0));
        let (progress, _) = broadcast::channel(1024);
        let me = Arc::new(Coordinator {
            core: Mutex::new(core),
            store: store.clone(),
            commits: tx,
            unpersisted: unpersisted.clone(),
            work: Notify::new(),
            progress,
            next_conn: AtomicU64::new(1),
            lease,
            limits,
            stop: CancellationToken::new(),
            metrics: crate::metrics::Metrics::default(),
        });
        // Weak: the committer must not keep the coordinator (and so its own
        // channel) alive.
        let coord = Arc::downgrade(&me);
        tokio::spawn(async move {
            while let Some(commit) = rx.recv().await {
                let span = Self::state_write_span(&coord, &commit);
                async {
                    let mut backoff = Duration::from_millis(20);
                    // Retried until it lands: commits are absolute and idempotent,
                    // and dropping one would lose applied results.
                    while let Err(e) = store.commit(&commit).await {
                        tracing::warn!(error = %e, "persisting commit failed, retrying");
                        tokio::time::sleep(backoff).await;
                        backoff = (backoff * 2).min(Duration::from_secs(2));
                    }
                }
                .instrument(span)
                .await;
                unpersisted.fetch_sub(1, Ordering::SeqCst);
            }
        });
        Ok(me)
    }

    /// The span of persisting `commit`, in the trace of its first campaign.
    fn state_write_span(coord: &std::sync::Weak<Self>, commit: &Commit) -> tracing::Span {
        let span = tracing::info_span!("state_write", campaigns = commit.campaigns.len());
        if span.is_disabled() {
            return span;
        }
        let Some(first) = commit.campaigns.first() else {
            return span;
        };
        let carrier: std::collections::HashMap<String, String> = match &first.record {
            Some(r) => r.trace_context.clone().into_iter().collect(),
            None => coord
                .upgrade()
                .and_then(|me| {
                    me.core()
                        .campaigns
                        .get(&first.id)
                        .map(|c| c.record.trace_context.clone().into_iter().collect())
                })
                .unwrap_or_default(),
        };
        twintune_telemetry::set_parent_from(&span, &carrier);
        span
    }

    fn core(&self) -> std::sync::MutexGuard<'_, Core> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Tells watchers (and the phase timers) about a campaign's new status.
    fn publish(&self, s: pb::CampaignStatus) {
        let terminal = pb::CampaignState::try_from(s.state).is_ok_and(|st| st.is_terminal());
        self.metrics.phase(&s.campaign_id, &s.phase, terminal);
        let _ = self.progress.send(s);
    }

    /// The Prometheus exposition of this coordinator.
    pub fn metrics_text(&self) -> String {
        let (rigs, campaigns) = {
            let core = self.core();
            let mut rigs: std::collections::BTreeMap<String, u64> = Default::default();
            for e in core.rigs.values() {
                let label = e.state_label(&core);
                // "trial 3 of 22" -> "trial": states, not progress, as labels.
                let state = label.split_whitespace().next().unwrap_or("").to_string();
                *rigs.entry(state).or_default() += 1;
            }
            let mut campaigns: std::collections::BTreeMap<String, u64> = Default::default();
            for c in core.campaigns.values() {
                let st = pb::CampaignState::from(c.record.state).label().to_string();
                *campaigns.entry(st).or_default() += 1;
            }
            (
                rigs.into_iter().collect::<Vec<_>>(),
                campaigns.into_iter().collect::<Vec<_>>(),
            )
        };
        self.metrics.render(&rigs, &campaigns)
    }

    fn queue_commit(&self, commit: Commit) {
        if commit.is_empty() {
            return;
        }
        self.unpersisted.fetch_add(1, Ordering::SeqCst);
        let _ = self.commits.send(commit);
    }

    /// Stores and starts a campaign. Its `campaign` span begins the
    /// campaign's trace (a child of the caller's, when the caller runs this
    /// in a traced context), and every batch lease, evaluation and state
    /// write of the campaign joins that trace.
    #[tracing::instrument(name = "campaign", skip_all, fields(campaign = tracing::field::Empty))]
    pub async fn submit(&self, spec: pb::CampaignSpec) -> Result<String, ServiceError> {
        let spec = CampaignSpec::try_from(spec)?;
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
                    .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
                if found.is_none() {
                    return Err(ServiceError::invalid(
                        "model",
                        format!("no model {id}; upload it with `twintune model upload`"),
                    ));
                }
            }
            // The rig's crystal is known once the rig registers.
            PlantSpec::FromRig => {}
        }
        // A rig campaign given a model starts at optimize.
        let rig_progress = match (&spec.rig, &spec.plant) {
            (Some(_), PlantSpec::Model { id }) => Some(
                serde_json::to_value(crate::rigs::RigProgress {
                    phase: crate::rigs::Phase::Optimize,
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
        let running = self
            .core()
            .campaigns
            .values()
            .filter(|c| c.record.state == CampaignState::Running)
            .count();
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
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
        tracing::info!(campaign = %id, budget = record.budget, "campaign submitted");
        self.metrics
            .campaigns_submitted
            .fetch_add(1, Ordering::Relaxed);
        let status = {
            let c = Campaign::new(record, spec, opts, 0, 0).map_err(ServiceError::Internal)?;
            let s = c.status();
            self.core().insert(c);
            s
        };
        self.publish(status);
        self.work.notify_waiters();
        Ok(id)
    }

    /// Status from memory for campaigns this coordinator runs, else from the store.
    pub async fn status(&self, id: &str) -> Result<pb::CampaignStatus, ServiceError> {
        if let Some(s) = self.core().campaigns.get(id).map(|c| c.status()) {
            return Ok(s);
        }
        let snap = self
            .store
            .campaign_snapshot(id)
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?
            .ok_or(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            })?;
        let c = self.load(snap)?;
        Ok(c.status())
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
        if let Some(r) = self.core().campaigns.get(id).map(|c| c.result()) {
            return Ok(r);
        }
        let snap = self
            .store
            .campaign_snapshot(id)
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?
            .ok_or(ServiceError::NotFound {
                what: "campaign",
                id: id.to_string(),
            })?;
        Ok(self.load(snap)?.result())
    }

    pub async fn list(&self) -> Result<Vec<pb::CampaignStatus>, ServiceError> {
        let records = self
            .store
            .campaigns()
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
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
            core.campaigns[id].status()
        };
        self.publish(status.clone());
        Ok(status)
    }

    /// Applies a worker's answer and queues its commit.
    pub fn complete(&self, result: &pb::BatchResult) {
        let statuses: Vec<pb::CampaignStatus> = {
            let mut core = self.core();
            let applied = core.complete(&result.batch_id, &result.results);
            let m = &self.metrics;
            m.batches_completed.fetch_add(1, Ordering::Relaxed);
            m.evaluations
                .fetch_add(applied.applied as u64, Ordering::Relaxed);
            m.ignored_results
                .fetch_add(applied.ignored as u64, Ordering::Relaxed);
            let failed = applied
                .commit
                .campaigns
                .iter()
                .flat_map(|c| c.history.iter())
                .filter(|h| h.failed)
                .count();
            m.failed_evaluations
                .fetch_add(failed as u64, Ordering::Relaxed);
            if applied.ignored > 0 {
                tracing::debug!(batch = %result.batch_id, ignored = applied.ignored, "ignored stale results");
            }
            let touched = applied.touched.clone();
            self.queue_commit(applied.commit);
            touched
                .iter()
                .filter_map(|id| core.campaigns.get(id).map(|c| c.status()))
                .collect()
        };
        for s in statuses {
            self.publish(s);
        }
        self.work.notify_waiters();
    }

    /// Persists a phase change and tells watchers.
    fn changed(&self, cid: &str, commit: Commit) {
        let status = {
            let core = self.core();
            self.queue_commit(commit);
            core.campaigns.get(cid).map(|c| c.status())
        };
        if let Some(s) = status {
            self.publish(s);
        }
        self.work.notify_waiters();
    }

    fn train_done(&self, r: &pb::TrainResult) {
        let out = {
            let mut core = self.core();
            let out = core.train_result(r);
            if let Some((_, commit)) = &out {
                self.queue_commit(commit.clone());
            }
            out.map(|(cid, _)| (core.campaigns.get(&cid).map(|c| c.status()), cid))
        };
        match out {
            Some((status, cid)) => {
                tracing::info!(campaign = %cid, job = %r.job_id, model = %r.model_id, error = %r.error, "training finished");
                if let Some(s) = status {
                    self.publish(s);
                }
                self.work.notify_waiters();
            }
            None => tracing::debug!(job = %r.job_id, "ignored a stale training result"),
        }
    }

    pub fn lease(&self, conn: ConnId) -> Option<pb::Batch> {
        // Backpressure: while the store is away, commits queue in memory;
        // past this many no batch goes out, so an outage costs bounded memory
        // and the workers idle until the queue drains.
        if self.unpersisted.load(Ordering::SeqCst) >= MAX_UNPERSISTED_COMMITS {
            return None;
        }
        let mut batch = self.core().lease(conn, Instant::now())?;
        // Opened only once there is a batch: a span closed unused would still
        // be exported, once per idle poll of every worker.
        let span = tracing::info_span!("lease_batch", batch = %batch.batch_id, candidates = batch.tasks.len());
        if !span.is_disabled() {
            // The core fills in the stored trace context of the batch's first
            // campaign; the worker's evaluation continues this lease instead.
            twintune_telemetry::set_parent_from(&span, &batch.trace_context);
            batch.trace_context = twintune_telemetry::inject(&span);
        }
        Some(batch)
    }

    fn release(&self, conn: ConnId) {
        let trains = self.core().release_train(conn);
        if trains > 0 {
            tracing::warn!(
                conn,
                "worker left mid-training, the job goes back to the queue"
            );
            self.work.notify_waiters();
        }
        let ids = self.core().release(conn);
        self.metrics
            .batches_released
            .fetch_add(ids.len() as u64, Ordering::Relaxed);
        if !ids.is_empty() {
            tracing::warn!(
                conn,
                batches = ids.len(),
                "worker left, its batches go back to the queue"
            );
            self.work.notify_waiters();
        }
    }

    /// One worker session: Hello, then Ready credits and results in, batches out.
    async fn session(
        self: Arc<Self>,
        mut inbound: tonic::Streaming<pb::WorkerMessage>,
        out: mpsc::Sender<Result<pb::CoordinatorMessage, Status>>,
    ) {
        let conn = self.next_conn.fetch_add(1, Ordering::Relaxed);
        let mut credits: u64 = 0;
        let mut worker = String::new();
        let mut counted = false;
        let mut poll = tokio::time::interval(Duration::from_millis(100));
        loop {
            // Hand out what we can before waiting again.
            while credits > 0 && !worker.is_empty() {
                let job = self.core().train_job(conn);
                if let Some(job) = job {
                    tracing::info!(worker = %worker, job = %job.job_id, campaign = %job.campaign_id, "training job leased");
                    self.metrics.training_jobs.fetch_add(1, Ordering::Relaxed);
                    credits -= 1;
                    let msg = pb::CoordinatorMessage {
                        msg: Some(pb::coordinator_message::Msg::Train(job)),
                    };
                    if out.send(Ok(msg)).await.is_err() {
                        break;
                    }
                    continue;
                }
                let Some(batch) = self.lease(conn) else { break };
                self.metrics.batches_leased.fetch_add(1, Ordering::Relaxed);
                credits -= 1;
                let msg = pb::CoordinatorMessage {
                    msg: Some(pb::coordinator_message::Msg::Batch(batch)),
                };
                if out.send(Ok(msg)).await.is_err() {
                    break;
                }
            }
            let notified = self.work.notified();
            tokio::select! {
                _ = self.stop.cancelled() => break,
                _ = notified => {}
                _ = poll.tick() => {}
                msg = inbound.next() => {
                    use pb::worker_message::Msg;
                    match msg {
                        None | Some(Err(_)) => break,
                        Some(Ok(pb::WorkerMessage { msg: None })) => {}
                        Some(Ok(pb::WorkerMessage { msg: Some(Msg::Hello(h)) })) => {
                            worker = if h.worker_id.is_empty() { format!("conn-{conn}") } else { h.worker_id.clone() };
                            tracing::info!(worker = %worker, threads = h.threads, "worker connected");
                            if !counted {
                                counted = true;
                                self.metrics.workers_connected.fetch_add(1, Ordering::Relaxed);
                                self.metrics.worker_sessions.fetch_add(1, Ordering::Relaxed);
                            }
                            let info = WorkerInfo {
                                id: worker.clone(),
                                hostname: h.hostname,
                                threads: h.threads,
                                registered_unix_ms: now_ms(),
                            };
                            if let Err(e) = self.store.register_worker(&info, self.lease * 2).await {
                                tracing::warn!(error = %e, "registering worker failed");
                            }
                            let welcome = pb::CoordinatorMessage {
                                msg: Some(pb::coordinator_message::Msg::Welcome(pb::CoordinatorWelcome {
                                    coordinator_id: String::new(),
                                    lease_ms: self.lease.as_millis() as u64,
                                })),
                            };
                            if out.send(Ok(welcome)).await.is_err() {
                                break;
                            }
                        }
                        Some(Ok(pb::WorkerMessage { msg: Some(Msg::Ready(r)) })) => credits += r.credits as u64,
                        Some(Ok(pb::WorkerMessage { msg: Some(Msg::Result(r)) })) => self.complete(&r),
                        Some(Ok(pb::WorkerMessage { msg: Some(Msg::TrainResult(r)) })) => self.train_done(&r),
                    }
                }
            }
        }
        self.release(conn);
        if counted {
            self.metrics
                .workers_connected
                .fetch_sub(1, Ordering::Relaxed);
        }
        tracing::info!(worker = %worker, "worker session ended");
    }

    /// Requeues expired leases until stopped.
    async fn reaper(self: Arc<Self>) {
        let period = (self.lease / 4).max(Duration::from_millis(10));
        let mut tick = tokio::time::interval(period);
        loop {
            tokio::select! {
                _ = self.stop.cancelled() => return,
                _ = tick.tick() => {}
            }
            let expired = self.core().expire(Instant::now());
            self.metrics
                .leases_expired
                .fetch_add(expired.len() as u64, Ordering::Relaxed);
            if !expired.is_empty() {
                tracing::warn!(batches = ?expired, "leases expired, batches go back to the queue");
                self.work.notify_waiters();
            }
        }
    }

    /// Stops leasing, waits for the leased batches to come back (at most one
    /// lease period) and for every commit to be persisted.
    pub async fn drain(&self) {
        self.core().draining = true;
        let deadline = Instant::now() + self.lease;
        while self.core().leased() > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        while self.unpersisted.load(Ordering::SeqCst) > 0 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

impl<S: Store + Clone> Coordinator<S> {
    /// How often rig agents send telemetry; three missed beats end the session.
    const RIG_HEARTBEAT: Duration = Duration::from_millis(1000);

    /// One rig agent session: RigHello, then telemetry, job progress and
    /// results in; at most one job at a time out.
    async fn rig_session(
        self: Arc<Self>,
        mut inbound: tonic::Streaming<pb::RigMessage>,
        out: mpsc::Sender<Result<pb::RigCommand, Status>>,
    ) {
        use pb::rig_message::Msg;
        let conn = self.next_conn.fetch_add(1, Ordering::Relaxed);
        // The first message must be the hello.
        let hello = match tokio::time::timeout(Duration::from_secs(10), inbound.next()).await {
            Ok(Some(Ok(pb::RigMessage {
                msg: Some(Msg::Hello(h)),
            }))) => h,
            _ => {
                let _ = out
                    .send(Err(Status::invalid_argument(
                        "rig session must start with RigHello",
                    )))
                    .await;
                return;
            }
        };
        if !twintune_campaign::rig::valid_label(&hello.rig_id) {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "rig_id {:?} is not a valid rig id",
                    hello.rig_id
                ))))
                .await;
            return;
        }
        let limits = hello.limits.unwrap_or_default();
        if !(limits.vmax_volts.is_finite() && limits.vmax_volts >= 0.0) {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "rig {}: limits.vmax_volts {} is not a valid limit",
                    hello.rig_id, limits.vmax_volts
                ))))
                .await;
            return;
        }
        let rig = hello.rig_id.clone();
        let info = twintune_store::RigInfo {
            id: rig.clone(),
            device_id: hello.device_id.clone(),
            firmware: hello.firmware.clone(),
            crystal: if hello.crystal.is_empty() {
                hello.device_id.clone()
            } else {
                hello.crystal.clone()
            },
            vmax_volts: limits.vmax_volts,
            min_interval_ms: limits.min_interval_ms,
            max_pulses_per_trial: limits.max_pulses_per_trial,
            iteration_ms: hello.iteration_ms,
            last_seen_unix_ms: now_ms(),
        };
        if let Err(e) = self.store.put_rig(&info).await {
            tracing::warn!(rig = %rig, error = %e, "recording the rig failed");
        }
        tracing::info!(rig = %rig, device = %info.device_id, crystal = %info.crystal, vmax = info.vmax_volts, "rig connected");
        self.core().rig_connected(info, conn);
        let welcome = pb::RigCommand {
            msg: Some(pb::rig_command::Msg::Welcome(pb::RigWelcome {
                coordinator_id: String::new(),
                heartbeat_ms: Self::RIG_HEARTBEAT.as_millis() as u64,
            })),
        };
        if out.send(Ok(welcome)).await.is_err() {
            self.rig_gone(&rig, conn);
            return;
        }
        self.work.notify_waiters();
        let mut poll = tokio::time::interval(Duration::from_millis(200));
        let mut last_heard = Instant::now();
        loop {
            // Hand out the next job (or apply phase changes that need none).
            loop {
                let next = self.core().rig_job(&rig, conn);
                let Some((job, commit)) = next else { break };
                let cid = if job.campaign_id.is_empty() {
                    commit
                        .campaigns
                        .first()
                        .map(|c| c.id.clone())
                        .unwrap_or_default()
                } else {
                    job.campaign_id.clone()
                };
                self.changed(&cid, commit);
                if job.job.is_none() {
                    continue;
                }
                tracing::info!(rig = %rig, job = %job.job_id, campaign = %job.campaign_id, "rig job sent");
                self.metrics.rig_jobs.fetch_add(1, Ordering::Relaxed);
                let msg = pb::RigCommand {
                    msg: Some(pb::rig_command::Msg::Job(job)),
                };
                if out.send(Ok(msg)).await.is_err() {
                    break;
                }
                break;
            }
            let notified = self.work.notified();
            tokio::select! {
                _ = self.stop.cancelled() => break,
                _ = notified => {}
                _ = poll.tick() => {
                    if last_heard.elapsed() > Self::RIG_HEARTBEAT * 3 {
                        tracing::warn!(rig = %rig, "rig agent missed its heartbeats, ending its session");
                        break;
                    }
                }
                msg = inbound.next() => {
                    last_heard = Instant::now();
                    match msg {
                        None | Some(Err(_)) => break,
                        Some(Ok(pb::RigMessage { msg: None })) => {}
                        Some(Ok(pb::RigMessage { msg: Some(Msg::Hello(_)) })) => {
                            tracing::warn!(rig = %rig, "second RigHello ignored");
                        }
                        Some(Ok(pb::RigMessage { msg: Some(Msg::Telemetry(t)) })) => {
                            self.core().rig_telemetry(&rig, conn, t);
                        }
                        Some(Ok(pb::RigMessage { msg: Some(Msg::CollectProgress(p)) })) => {
                            let status = {
                                let mut core = self.core();
                                if let Some(commit) = core.rig_collect_progress(&rig, &p) {
                                    self.queue_commit(commit);
                                }
                                core.rigs.get(&rig).and_then(|e| e.busy.as_ref()).and_then(|(cid, _)| core.campaigns.get(cid)).map(|c| c.status())
                            };
                            if let Some(s) = status {
                                self.publish(s);
                            }
                        }
                        Some(Ok(pb::RigMessage { msg: Some(Msg::TrialProgress(p)) })) => {
                            self.core().rig_trial_progress(&rig, &p);
                        }
                        Some(Ok(pb::RigMessage { msg: Some(Msg::Result(r)) })) => {
                            let out = self.core().rig_result(&rig, &r);
                            match out {
                                Some((cid, commit)) => {
                                    tracing::info!(rig = %rig, job = %r.job_id, error = %r.error, "rig job finished");
                                    self.changed(&cid, commit);
                                }
                                None => tracing::debug!(rig = %rig, job = %r.job_id, "ignored a stale rig result"),
                            }
                        }
                    }
                }
            }
        }
        self.rig_gone(&rig, conn);
    }

    fn rig_gone(&self, rig: &str, conn: ConnId) {
        let out = self.core().rig_lost(rig, conn);
        if let Some((cid, commit)) = out {
            tracing::warn!(rig = %rig, campaign = %cid, "rig lost mid-job; the job is aborted");
            self.metrics
                .rig_trials_aborted
                .fetch_add(1, Ordering::Relaxed);
            self.changed(&cid, commit);
        }
        tracing::info!(rig = %rig, "rig session ended");
    }

    pub async fn rigs(&self) -> Result<Vec<pb::RigStatus>, ServiceError> {
        let stored = self
            .store
            .rigs()
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
        Ok(self.core().rigs_pb(stored))
    }

    pub async fn trials(&self, id: &str, with_trace: bool) -> Result<Vec<pb::Trial>, ServiceError> {
        let trials = self
            .store
            .trials(id)
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
        if trials.is_empty()
            && self
                .store
                .campaign(id)
                .await
                .map_err(|e| ServiceError::Unavailable(e.to_string()))?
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

#[tonic::async_trait]
impl<S: Store + Clone> RigService for Handle<S> {
    type SessionStream = BoxStream<pb::RigCommand>;

    async fn session(
        &self,
        req: Request<tonic::Streaming<pb::RigMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        if self.0.core().draining {
            return Err(ServiceError::Unavailable("coordinator is draining".into()).into());
        }
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(self.0.clone().rig_session(req.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list(
        &self,
        _: Request<pb::ListRigsRequest>,
    ) -> Result<Response<pb::ListRigsResponse>, Status> {
        Ok(Response::new(pb::ListRigsResponse {
            rigs: self.0.rigs().await?,
        }))
    }
}

/// The gRPC face; a cheap handle over the shared coordinator.
pub struct Handle<S: Store>(Arc<Coordinator<S>>);

impl<S: Store> Clone for Handle<S> {
    fn clone(&self) -> Self {
        Handle(self.0.clone())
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
        let campaign_id = self.0.submit(spec).with_context(caller).await?;
        Ok(Response::new(pb::SubmitCampaignResponse { campaign_id }))
    }

    async fn get(
        &self,
        req: Request<pb::GetCampaignRequest>,
    ) -> Result<Response<pb::CampaignStatus>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        Ok(Response::new(self.0.status(&id).await?))
    }

    async fn list(
        &self,
        _: Request<pb::ListCampaignsRequest>,
    ) -> Result<Response<pb::ListCampaignsResponse>, Status> {
        Ok(Response::new(pb::ListCampaignsResponse {
            campaigns: self.0.list().await?,
        }))
    }

    type WatchStream = BoxStream<pb::CampaignStatus>;

    async fn watch(
        &self,
        req: Request<pb::WatchCampaignRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        let mut rx = self.0.progress.subscribe();
        let first = self.0.status(&id).await?;
        let me = self.0.clone();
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
        Ok(Response::new(self.0.cancel(&id)?))
    }

    async fn result(
        &self,
        req: Request<pb::CampaignResultRequest>,
    ) -> Result<Response<pb::CampaignResult>, Status> {
        let id = req.into_inner().campaign_id;
        id_field(&id)?;
        Ok(Response::new(self.0.result(&id).await?))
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
        let store = &self.0.store;
        if store
            .campaign(&r.campaign_id)
            .await
            .map_err(store_err)?
            .is_none()
        {
            return Err(ServiceError::NotFound {
                what: "campaign",
                id: r.campaign_id,
            }
            .into());
        }
        let total = store.history_len(&r.campaign_id).await.map_err(store_err)?;
        let entries = store
            .history(&r.campaign_id, r.start, count)
            .await
            .map_err(store_err)?
            .into_iter()
            .map(|e| pb::HistoryEntry {
                evaluation: e.evaluation,
                optimizer: e.optimizer,
                cost: e.cost,
                best_cost: e.best_cost,
                params: e.params,
                failed: e.failed,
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
            trials: self.0.trials(&r.campaign_id, r.with_trace).await?,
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

#[tonic::async_trait]
impl<S: Store + Clone> WorkerService for Handle<S> {
    type SessionStream = BoxStream<pb::CoordinatorMessage>;

    async fn session(
        &self,
        req: Request<tonic::Streaming<pb::WorkerMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        if self.0.core().draining {
            return Err(ServiceError::Unavailable("coordinator is draining".into()).into());
        }
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(self.0.clone().session(req.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

fn kind_of(k: i32) -> Result<ArtifactKind, Status> {
    let k = pb::ArtifactKind::try_from(k)
        .map_err(|_| ServiceError::invalid("kind", format!("unknown kind {k}")))?;
    Ok(ArtifactKind::try_from(k).map_err(ServiceError::from)?)
}

#[tonic::async_trait]
impl<S: Store + Clone> ModelService for Handle<S> {
    async fn upload(
        &self,
        req: Request<pb::UploadArtifactRequest>,
    ) -> Result<Response<pb::ArtifactInfo>, Status> {
        let r = req.into_inner();
        let kind = kind_of(r.kind)?;
        if r.id.is_empty()
            || !r
                .id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(
                ServiceError::invalid("id", format!("{:?} is not a content id", r.id)).into(),
            );
        }
        if r.data.is_empty() {
            return Err(ServiceError::invalid("data", "empty artifact").into());
        }
        let info = ArtifactInfo {
            kind,
            id: r.id,
            size: r.data.len() as u64,
            name: r.name,
            created_unix_ms: now_ms(),
            labels: r.labels.into_iter().collect(),
        };
        self.0
            .store
            .put_artifact(&info, &r.data)
            .await
            .map_err(store_err)?;
        Ok(Response::new((&info).into()))
    }

    async fn download(
        &self,
        req: Request<pb::DownloadArtifactRequest>,
    ) -> Result<Response<pb::Artifact>, Status> {
        let r = req.into_inner();
        let kind = kind_of(r.kind)?;
        let (info, data) = self
            .0
            .store
            .artifact(kind, &r.id)
            .await
            .map_err(store_err)?
            .ok_or(ServiceError::NotFound {
                what: kind.as_str(),
                id: r.id,
            })?;
        Ok(Response::new(pb::Artifact {
            info: Some((&info).into()),
            data,
        }))
    }

    async fn list(
        &self,
        req: Request<pb::ListArtifactsRequest>,
    ) -> Result<Response<pb::ListArtifactsResponse>, Status> {
        let kind = kind_of(req.into_inner().kind)?;
        let all = self.0.store.artifacts(kind).await.map_err(store_err)?;
        Ok(Response::new(pb::ListArtifactsResponse {
            artifacts: all.iter().map(pb::ArtifactInfo::from).collect(),
        }))
    }
}

/// How [`serve`] runs: batching, leases, limits, metrics and security.
pub struct ServeOptions {
    /// Most candidates per batch.
    pub batch_size: usize,
    /// How long a worker has to answer a batch before it is handed out again.
    pub lease: Duration,
    pub limits: Limits,
    /// Where to serve Prometheus text on `GET /metrics`.
    pub metrics: Option<tokio::net::TcpListener>,
    pub security: twintune_security::ServerSecurity,
}

impl ServeOptions {
    pub fn new(batch_size: usize, lease: Duration) -> ServeOptions {
        ServeOptions {
            batch_size,
            lease,
            limits: Limits::default(),
            metrics: None,
            security: Default::default(),
        }
    }
}

/// Serves every service (plus health, and reflection when enabled) on
/// `listener` until `shutdown`, then drains and returns. Every call passes
/// the token check first (none when no tokens are configured).
pub async fn serve<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    store: S,
    opts: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let ServeOptions {
        batch_size,
        lease,
        limits,
        metrics,
        security,
    } = opts;
    let coord = Coordinator::start(store, batch_size, lease, limits).await?;
    tokio::spawn(coord.clone().reaper());
    if let Some(l) = metrics {
        let c = coord.clone();
        tokio::spawn(crate::metrics::serve_metrics(
            l,
            security.metrics_tls.clone(),
            move || c.metrics_text(),
            coord.stop.clone(),
        ));
    }
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<CampaignServiceServer<Handle<S>>>()
        .await;
    health.set_serving::<WorkerServiceServer<Handle<S>>>().await;
    health.set_serving::<RigServiceServer<Handle<S>>>().await;
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let reflection = if security.reflection {
        Some(
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
                .build_v1()?,
        )
    } else {
        None
    };
    let h = Handle(coord.clone());
    let server_stop = CancellationToken::new();
    let drain = {
        let coord = coord.clone();
        let server_stop = server_stop.clone();
        async move {
            shutdown.await;
            tracing::info!("draining: no new leases, waiting for in-flight batches");
            health
                .set_not_serving::<CampaignServiceServer<Handle<S>>>()
                .await;
            health
                .set_not_serving::<WorkerServiceServer<Handle<S>>>()
                .await;
            health
                .set_not_serving::<RigServiceServer<Handle<S>>>()
                .await;
            health
                .set_service_status("", tonic_health::ServingStatus::NotServing)
                .await;
            coord.drain().await;
            // Ends worker sessions and watches so the server can stop.
            coord.stop.cancel();
            server_stop.cancel();
        }
    };
    tokio::spawn(drain);
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = security.tls {
        server = server
            .tls_config(tls)
            .map_err(|e| anyhow::anyhow!("tls: {}", twintune_security::error_chain(&e)))?;
    }
    server
        .layer(twintune_security::AuthLayer::new(security.tokens))
        .add_service(health_service)
        .add_optional_service(reflection)
        .add_service(
            CampaignServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            WorkerServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            RigServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            ModelServiceServer::new(h)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .serve_with_incoming_shutdown(
            // Nagle would hold each small stream message back for the peer's
            // delayed ack (10-40 ms per batch, measured); tonic sets no socket
            // options on a listener it did not bind, so ask for it here.
            tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
            server_stop.cancelled_owned(),
        )
        .await?;
    tracing::info!("coordinator stopped");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Limits;
    use twintune_proto::ServiceError;

    #[test]
    fn limits_name_the_field_and_the_flag_that_raises_them() {
        let limits = Limits {
            max_running_campaigns: 1,
            max_chains: 4,
            max_populations: 1,
            max_evaluations: 100,
        };
        let mut spec = crate::core::tests::spec(4, 25);
        assert_eq!(limits.check(&spec, 100), Ok(()));
        let e = limits.check(&spec, 101).unwrap_err();
        assert!(
            e.to_string().contains("101 evaluations")
                && e.to_string().contains("--max-evaluations"),
            "{e}"
        );
        spec.chains = 5;
        match limits.check(&spec, 10).unwrap_err() {
            ServiceError::InvalidArgument { field, message } => {
                assert_eq!(field, "chains");
                assert!(message.contains("--max-chains"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        spec.chains = 1;
        spec.populations = 2;
        assert!(matches!(
            limits.check(&spec, 10),
            Err(ServiceError::InvalidArgument { field, .. }) if field == "populations"
        ));
    }
}

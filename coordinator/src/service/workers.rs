//! The worker side: batches of candidates out, results in, applied once;
//! training jobs; leases that expire; a worker that leaves.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tonic::{Request, Response, Status};
use twintune_campaign::{EvalResult, TrainResult};
use twintune_proto::pb;
use twintune_proto::pb::worker_service_server::WorkerService;
use twintune_store::{Store, WorkerInfo};

use super::session::{self, Flow, Outbox, Session};
use super::{BoxStream, Coordinator, Handle, MAX_UNPERSISTED_COMMITS, WIRE_REFERENCE, views};
use crate::core::{ConnId, now_ms};

impl<S: Store + Clone> Coordinator<S> {
    /// Applies a worker's answer and queues its commit.
    pub fn complete(&self, result: &pb::BatchResult) {
        let statuses: Vec<pb::CampaignStatus> = {
            let mut core = self.core();
            let results: Vec<EvalResult> = result.results.iter().map(EvalResult::from).collect();
            let applied = core.complete(&result.batch_id, &results);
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
                .filter_map(|id| views::status(&core, id))
                .collect()
        };
        for s in statuses {
            self.publish(s);
        }
        self.work.notify_waiters();
    }

    fn train_done(&self, r: &pb::TrainResult) {
        let out = {
            let mut core = self.core();
            let out = core.train_result(&TrainResult::from(r));
            if let Some((_, commit)) = &out {
                self.queue_commit(commit.clone());
            }
            out.map(|(cid, _)| (views::status(&core, &cid), cid))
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
        let batch = self.core().lease(conn, Instant::now())?;
        let mut batch = pb::Batch::try_from(&batch).expect(WIRE_REFERENCE);
        batch.lease_epoch = self.metrics.leader_epoch.load(Ordering::Relaxed);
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

    /// Requeues expired leases until stopped.
    pub(super) async fn reaper(self: Arc<Self>) {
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
}

/// One worker's session: Hello, then Ready credits and results in, batches
/// and training jobs out.
struct WorkerSession<S: Store> {
    coord: Arc<Coordinator<S>>,
    conn: ConnId,
    credits: u64,
    worker: String,
    counted: bool,
}

impl<S: Store + Clone> Session for WorkerSession<S> {
    type In = pb::WorkerMessage;
    type Out = pb::CoordinatorMessage;

    fn poll_every(&self) -> Duration {
        Duration::from_millis(100)
    }

    /// Hands out what the credits allow before waiting again.
    async fn dispatch(&mut self, out: &Outbox<Self::Out>) {
        let me = &self.coord;
        while self.credits > 0 && !self.worker.is_empty() {
            let job = me.core().train_job(self.conn);
            if let Some(job) = job {
                tracing::info!(worker = %self.worker, job = %job.job_id, campaign = %job.campaign_id, "training job leased");
                me.metrics.training_jobs.fetch_add(1, Ordering::Relaxed);
                self.credits -= 1;
                let job = pb::TrainJob::try_from(&job).expect(WIRE_REFERENCE);
                let msg = pb::CoordinatorMessage {
                    msg: Some(pb::coordinator_message::Msg::Train(job)),
                };
                if out.send(Ok(msg)).await.is_err() {
                    break;
                }
                continue;
            }
            let Some(batch) = me.lease(self.conn) else {
                break;
            };
            me.metrics.batches_leased.fetch_add(1, Ordering::Relaxed);
            self.credits -= 1;
            let msg = pb::CoordinatorMessage {
                msg: Some(pb::coordinator_message::Msg::Batch(batch)),
            };
            if out.send(Ok(msg)).await.is_err() {
                break;
            }
        }
    }

    async fn receive(&mut self, msg: pb::WorkerMessage, out: &Outbox<Self::Out>) -> Flow {
        use pb::worker_message::Msg;
        let me = &self.coord;
        match msg.msg {
            None => {}
            Some(Msg::Hello(h)) => {
                self.worker = if h.worker_id.is_empty() {
                    format!("conn-{}", self.conn)
                } else {
                    h.worker_id.clone()
                };
                tracing::info!(worker = %self.worker, threads = h.threads, "worker connected");
                if !self.counted {
                    self.counted = true;
                    me.metrics.workers_connected.fetch_add(1, Ordering::Relaxed);
                    me.metrics.worker_sessions.fetch_add(1, Ordering::Relaxed);
                }
                let info = WorkerInfo {
                    id: self.worker.clone(),
                    hostname: h.hostname,
                    threads: h.threads,
                    registered_unix_ms: now_ms(),
                };
                if let Err(e) = me.store.register_worker(&info, me.lease * 2).await {
                    tracing::warn!(error = %e, "registering worker failed");
                }
                let welcome = pb::CoordinatorMessage {
                    msg: Some(pb::coordinator_message::Msg::Welcome(
                        pb::CoordinatorWelcome {
                            coordinator_id: String::new(),
                            lease_ms: me.lease.as_millis() as u64,
                        },
                    )),
                };
                if out.send(Ok(welcome)).await.is_err() {
                    return Flow::End;
                }
            }
            Some(Msg::Ready(r)) => self.credits += r.credits as u64,
            Some(Msg::Result(r)) => me.complete(&r),
            Some(Msg::TrainResult(r)) => me.train_done(&r),
        }
        Flow::Continue
    }

    fn end(self) {
        self.coord.release(self.conn);
        if self.counted {
            self.coord
                .metrics
                .workers_connected
                .fetch_sub(1, Ordering::Relaxed);
        }
        tracing::info!(worker = %self.worker, "worker session ended");
    }
}

#[tonic::async_trait]
impl<S: Store + Clone> WorkerService for Handle<S> {
    type SessionStream = BoxStream<pb::CoordinatorMessage>;

    async fn session(
        &self,
        req: Request<tonic::Streaming<pb::WorkerMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let coord = self.c()?.clone();
        self.c()?
            .open_session(req.into_inner(), move |inbound, out| async move {
                let conn = coord.next_conn.fetch_add(1, Ordering::Relaxed);
                let s = WorkerSession {
                    coord: coord.clone(),
                    conn,
                    credits: 0,
                    worker: String::new(),
                    counted: false,
                };
                session::run(s, &coord.stop, &coord.work, inbound, out).await;
            })
    }
}

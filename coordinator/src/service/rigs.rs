//! The rig side: one session per rig agent, at most one job at a time out,
//! telemetry, progress and results in; a rig that goes away.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status};
use twintune_campaign::{CollectedSample, JobResult, RigJob, RigTelemetry};
use twintune_proto::pb::rig_service_server::RigService;
use twintune_proto::{ServiceError, pb};
use twintune_store::{Store, TraceRow};

use super::session::{self, Flow, Outbox, Session};
use super::{BoxStream, Coordinator, Handle, WIRE_REFERENCE, store_unavailable, views};
use crate::core::{ConnId, RigNext, now_ms};

/// How often rig agents send telemetry; three missed beats end the session.
const RIG_HEARTBEAT: Duration = Duration::from_millis(1000);

/// A job's record not in the store after this long is logged (once).
const STORE_WAIT_WARN: Duration = Duration::from_secs(2);

/// Commits failing this long stop a running collection (noticed on the
/// session's next poll, 200 ms).
pub const STORE_DOWN_STOPS_COLLECTION: Duration = Duration::from_secs(1);

impl<S: Store + Clone> Coordinator<S> {
    /// The session's first message, which must be a valid RigHello; the rig
    /// is recorded and welcomed. `None`: refused (the agent was told why) or
    /// gone.
    async fn rig_hello(
        &self,
        conn: ConnId,
        inbound: &mut tonic::Streaming<pb::RigMessage>,
        out: &Outbox<pb::RigCommand>,
    ) -> Option<String> {
        use pb::rig_message::Msg;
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
                return None;
            }
        };
        if !twintune_control::Label::is_valid(&hello.rig_id) {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "rig_id {:?} is not a valid rig id",
                    hello.rig_id
                ))))
                .await;
            return None;
        }
        let limits = hello.limits.unwrap_or_default();
        if !(limits.vmax_volts.is_finite() && limits.vmax_volts >= 0.0) {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "rig {}: limits.vmax_volts {} is not a valid limit",
                    hello.rig_id, limits.vmax_volts
                ))))
                .await;
            return None;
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
        // Best effort, and briefly: a store that is away must not hold the
        // agent's welcome (it gives up after 10 s and connects again).
        match tokio::time::timeout(Duration::from_secs(2), self.store.put_rig(&info)).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!(rig = %rig, error = %e, "recording the rig failed"),
            Err(_) => {
                tracing::warn!(rig = %rig, "recording the rig timed out; the rig is served without it")
            }
        }
        tracing::info!(rig = %rig, device = %info.device_id, crystal = %info.crystal, vmax = info.vmax_volts, "rig connected");
        let hold = (!hello.hold.is_empty()).then(|| hello.hold.clone());
        if let Some(h) = &hold {
            tracing::warn!(rig = %rig, hold = %h, "the rig holds an e-stop: no job goes to it until its agent is restarted with --reset-estop");
        }
        if !self.core().rig_connected(info, conn, hold) {
            tracing::warn!(rig = %rig, conn, "a rig session registered after a newer one of the same rig; closing it");
            return None;
        }
        let welcome = pb::RigCommand {
            msg: Some(pb::rig_command::Msg::Welcome(pb::RigWelcome {
                coordinator_id: String::new(),
                heartbeat_ms: RIG_HEARTBEAT.as_millis() as u64,
            })),
        };
        if out.send(Ok(welcome)).await.is_err() {
            self.rig_gone(&rig, conn);
            return None;
        }
        self.work.notify_waiters();
        Some(rig)
    }

    fn rig_gone(&self, rig: &str, conn: ConnId) {
        let lost = self.change(|core| {
            let (cid, commit) = core.rig_lost(rig, conn)?;
            Some((cid.clone(), cid, commit))
        });
        if let Some(cid) = lost {
            tracing::warn!(rig = %rig, campaign = %cid, "rig lost mid-job; the job is aborted");
            self.metrics
                .rig_trials_aborted
                .fetch_add(1, Ordering::Relaxed);
        }
        tracing::info!(rig = %rig, "rig session ended");
    }

    /// An operator's e-stop of rig `rig` (the dashboard's control): the rig
    /// gets no job from now on, its running job is written off and its
    /// session is woken to send the agent `RigEstop` at once.
    pub fn estop(&self, rig: &str, reason: &str) -> Result<(), ServiceError> {
        let mut refused = None;
        let ended = self.change(|core| match core.rig_estop(rig, reason) {
            Ok(ended) => ended.map(|(cid, commit)| ((), cid, commit)),
            Err(e) => {
                refused = Some(e);
                None
            }
        });
        if let Some(e) = refused {
            return Err(match e {
                crate::core::EstopError::UnknownRig(id) => {
                    ServiceError::NotFound { what: "rig", id }
                }
                crate::core::EstopError::Offline(_) => {
                    ServiceError::FailedPrecondition(e.to_string())
                }
            });
        }
        tracing::warn!(rig = %rig, %reason, "operator e-stop");
        match ended {
            Some(()) => {
                self.metrics
                    .rig_trials_aborted
                    .fetch_add(1, Ordering::Relaxed);
            }
            None => self.work.notify_waiters(),
        }
        Ok(())
    }

    pub async fn rigs(&self) -> Result<Vec<pb::RigStatus>, ServiceError> {
        let stored = self.store.rigs().await.map_err(store_unavailable)?;
        Ok(views::rigs(&self.core(), stored))
    }
}

/// One rig agent's session after its hello: at most one job out at a time;
/// telemetry, job progress and results in; ends after three missed beats.
struct RigSession<S: Store> {
    coord: Arc<Coordinator<S>>,
    conn: ConnId,
    rig: String,
    last_heard: Instant,
    /// A job made and not yet sent: its record is on its way to the store.
    unacked: Option<(RigJob, oneshot::Receiver<()>)>,
    waiting_since: Instant,
    warned: bool,
}

impl<S: Store + Clone> RigSession<S> {
    async fn send_job(&self, job: RigJob, out: &Outbox<pb::RigCommand>) {
        let lease_epoch = self.coord.metrics.leader_epoch.load(Ordering::Relaxed);
        tracing::info!(rig = %self.rig, job = %job.job_id, campaign = %job.campaign_id, lease_epoch, "rig job sent");
        self.coord.metrics.rig_jobs.fetch_add(1, Ordering::Relaxed);
        let mut job = pb::RigJob::try_from(&job).expect(WIRE_REFERENCE);
        job.lease_epoch = lease_epoch;
        job.lease_generation = self
            .coord
            .lease_generation
            .get()
            .cloned()
            .unwrap_or_default();
        let msg = pb::RigCommand {
            msg: Some(pb::rig_command::Msg::Job(job)),
        };
        let _ = out.send(Ok(msg)).await;
    }
}

impl<S: Store + Clone> Session for RigSession<S> {
    type In = pb::RigMessage;
    type Out = pb::RigCommand;

    fn poll_every(&self) -> Duration {
        Duration::from_millis(200)
    }

    /// Hands out the next job (or applies phase changes that need none).
    /// A job goes out only once the commit that records it is in the store:
    /// a coordinator that dies before then restarts without the job and
    /// makes it again, one that dies after finds it recorded as running and
    /// aborts it; either way the hardware never runs it twice. Until then
    /// the session keeps reading the agent (heartbeats) and starts nothing.
    async fn dispatch(&mut self, out: &Outbox<Self::Out>) {
        let estop = self.coord.core().take_estop(&self.rig, self.conn);
        if let Some(reason) = estop {
            tracing::warn!(rig = %self.rig, %reason, "e-stop sent to the rig agent");
            let msg = pb::RigCommand {
                msg: Some(pb::rig_command::Msg::Estop(pb::RigEstop { reason })),
            };
            let _ = out.send(Ok(msg)).await;
            // A job still waiting for its record was written off with the
            // e-stop: it never goes out.
            if let Some((job, _)) = self.unacked.take() {
                self.coord
                    .metrics
                    .rig_jobs_awaiting_store
                    .fetch_sub(1, Ordering::Relaxed);
                tracing::info!(rig = %self.rig, job = %job.job_id, "job held for the store dropped: the rig was e-stopped");
            }
        }
        // Jobs only while the lease surely holds: a coordinator paused past
        // it (the nemesis's SIGSTOP) may wake after a standby took over, and
        // must not move the hardware in the moment before it finds out.
        // E-stops (above) always go.
        if !self.coord.lease_sure() {
            return;
        }
        if let Some((job, mut ack)) = self.unacked.take() {
            let held = &self.coord.metrics.rig_jobs_awaiting_store;
            match ack.try_recv() {
                Ok(()) => {
                    held.fetch_sub(1, Ordering::Relaxed);
                    self.send_job(job, out).await
                }
                Err(oneshot::error::TryRecvError::Empty) => {
                    if self.waiting_since.elapsed() > STORE_WAIT_WARN && !self.warned {
                        self.warned = true;
                        tracing::warn!(rig = %self.rig, job = %job.job_id, waited_ms = self.waiting_since.elapsed().as_millis() as u64, "the state store has not confirmed the job's record; the rig waits");
                    }
                    self.unacked = Some((job, ack));
                }
                Err(oneshot::error::TryRecvError::Closed) => {
                    held.fetch_sub(1, Ordering::Relaxed);
                    tracing::error!(rig = %self.rig, job = %job.job_id, "the committer is gone; the job is not sent");
                }
            }
            return;
        }
        let (me, rig) = (&self.coord, &self.rig);
        let conn = self.conn;
        loop {
            let next = me.change_acked(|core| match core.rig_job(rig, conn)? {
                RigNext::Changed(commit) => {
                    let cid = commit.campaigns.first().map(|c| c.id.clone());
                    Some((None, cid.unwrap_or_default(), commit))
                }
                RigNext::Job(job, commit) => {
                    let cid = job.campaign_id.clone();
                    Some((Some(job), cid, commit))
                }
            });
            let (job, mut ack) = match next {
                None => break,
                // a phase moved on: ask again
                Some((None, _)) => continue,
                Some((Some(job), ack)) => (job, ack),
            };
            if ack.try_recv().is_ok() {
                self.send_job(job, out).await;
            } else {
                me.metrics
                    .rig_jobs_awaiting_store
                    .fetch_add(1, Ordering::Relaxed);
                self.waiting_since = Instant::now();
                self.warned = false;
                self.unacked = Some((job, ack));
            }
            break;
        }
    }

    fn tick(&mut self) -> Flow {
        if self.last_heard.elapsed() > RIG_HEARTBEAT * 3 {
            tracing::warn!(rig = %self.rig, "rig agent missed its heartbeats, ending its session");
            return Flow::End;
        }
        // The store is away: the pulses of a running collection could only
        // pile up in memory (lost with this process), so the collection
        // stops. Ending the session stops it at once (the agent aborts its
        // job and sends ESTOP); the samples so far are kept, and the rest is
        // collected once the store has the job's record again (the next job
        // waits for that like any other). A running trial goes on: its
        // record is stored, and stopping it would waste its rig time.
        let down = self.coord.store_failing_for();
        if down >= STORE_DOWN_STOPS_COLLECTION
            && self.unacked.is_none()
            && self.coord.core().rig_collecting(&self.rig)
        {
            tracing::warn!(rig = %self.rig, down_ms = down.as_millis() as u64, "the state store is away: stopping the collection until it is back");
            self.coord
                .metrics
                .collections_stopped_for_store
                .fetch_add(1, Ordering::Relaxed);
            return Flow::End;
        }
        Flow::Continue
    }

    async fn receive(&mut self, msg: pb::RigMessage, _: &Outbox<Self::Out>) -> Flow {
        use pb::rig_message::Msg;
        self.last_heard = Instant::now();
        self.coord.touch();
        let (me, rig, conn) = (&self.coord, self.rig.as_str(), self.conn);
        match msg.msg {
            None => {}
            Some(Msg::Hello(_)) => tracing::warn!(rig = %rig, "second RigHello ignored"),
            Some(Msg::Telemetry(t)) => me.core().rig_telemetry(rig, conn, RigTelemetry::from(&t)),
            Some(Msg::CollectProgress(p)) => {
                let status = {
                    let mut core = me.core();
                    let samples: Vec<CollectedSample> =
                        p.samples.iter().map(CollectedSample::from).collect();
                    if let Some(commit) = core.rig_collect_progress(rig, &p.job_id, &samples) {
                        me.queue_commit(commit);
                    }
                    core.busy_campaign(rig).map(views::campaign_status)
                };
                if let Some(s) = status {
                    me.publish(s);
                }
            }
            Some(Msg::TrialProgress(p)) => {
                let rows: Vec<TraceRow> = p.rows.iter().map(trace_row).collect();
                me.core().rig_trial_progress(rig, &p.job_id, &rows)
            }
            Some(Msg::Result(r)) => {
                let finished = me.change(|core| {
                    let (cid, commit) = core.rig_result(rig, &JobResult::from(&r))?;
                    Some(((), cid, commit))
                });
                match finished {
                    Some(()) => {
                        tracing::info!(rig = %rig, job = %r.job_id, error = %r.error, "rig job finished");
                    }
                    None => {
                        tracing::debug!(rig = %rig, job = %r.job_id, "ignored a stale rig result")
                    }
                }
            }
        }
        Flow::Continue
    }

    fn end(self) {
        if self.unacked.is_some() {
            self.coord
                .metrics
                .rig_jobs_awaiting_store
                .fetch_sub(1, Ordering::Relaxed);
        }
        self.coord.rig_gone(&self.rig, self.conn);
    }
}

#[tonic::async_trait]
impl<S: Store + Clone> RigService for Handle<S> {
    type SessionStream = BoxStream<pb::RigCommand>;

    async fn session(
        &self,
        req: Request<tonic::Streaming<pb::RigMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        let coord = self.c()?.clone();
        self.c()?
            .open_session(req.into_inner(), move |mut inbound, out| async move {
                let conn = coord.next_conn.fetch_add(1, Ordering::Relaxed);
                let Some(rig) = coord.rig_hello(conn, &mut inbound, &out).await else {
                    return;
                };
                let s = RigSession {
                    coord: coord.clone(),
                    conn,
                    rig,
                    last_heard: Instant::now(),
                    unacked: None,
                    waiting_since: Instant::now(),
                    warned: false,
                };
                session::run(s, &coord.stop, &coord.work, inbound, out).await;
            })
    }

    async fn list(
        &self,
        _: Request<pb::ListRigsRequest>,
    ) -> Result<Response<pb::ListRigsResponse>, Status> {
        Ok(Response::new(pb::ListRigsResponse {
            rigs: self.c()?.rigs().await?,
        }))
    }
}

/// A streamed trace row as the store keeps it.
fn trace_row(r: &pb::TraceRow) -> TraceRow {
    TraceRow {
        r_um: r.r_um,
        y_um: r.y_um,
        u_volts: r.u_volts,
        event: r.event,
    }
}

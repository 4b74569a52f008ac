//! The agent's session with the coordinator: connects out, registers the
//! rig (`RigHello`), sends telemetry as its heartbeat, runs one job at a time
//! on the device thread ([`crate::jobs`]) and streams its progress.
//!
//! - Telemetry goes out right after the welcome and then every `heartbeat_ms`
//!   (the coordinator's; 1 s when it sends 0). Between jobs each heartbeat
//!   also asks the device thread to read `POS?` and `TEMP?`.
//! - Progress is sent in chunks: a job's first sample or row at once, then
//!   collection samples every 50 samples or 1 s after the chunk's first
//!   sample, whichever comes first; trial rows every 20 rows or 1 s. The rest
//!   goes right before the `JobResult`.
//! - A job that arrives while another runs is answered at once with
//!   `JobResult{error: "rig busy with job X"}`; one refused by the limits with
//!   its reason, before anything reaches the wire.
//! - Connection lost (stream error or end, HTTP/2 keep-alive timeout): the
//!   running job is aborted at once (no further pulse, `ESTOP` to the
//!   device); its remaining progress and result are dropped, since the
//!   coordinator has already written the job off. Then the agent reconnects
//!   with jittered backoff (200 ms doubling to 5 s), trying the next
//!   coordinator address after a failed one (a standby answers UNAVAILABLE),
//!   and registers again.
//! - Shutdown: the running job is aborted likewise; if the session is up,
//!   the progress it made is still sent, its result is not (the coordinator
//!   records the job as aborted when the session ends, as for a lost rig).
//!   Then the agent ends its half of the stream, waits up to 2 s for the
//!   coordinator to end its own, and sends `BYE` to the device.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::{mpsc, watch};
use tracing::{info, warn};
use twintune_control::Label;
use twintune_proto::pb::rig_service_client::RigServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_rig_client::{DeviceUrl, RigConfig, SafetyLimits};

use crate::jobs::{Abort, DeviceHandle, Job, JobEvent};

/// Samples per `CollectProgress`, at most.
pub const COLLECT_CHUNK: usize = 50;
/// Rows per `TrialProgress`, at most.
pub const TRIAL_CHUNK: usize = 20;
/// Longest a sample or row waits before it is sent.
pub const CHUNK_AGE: Duration = Duration::from_secs(1);
/// First reconnect delay; doubles (plus jitter) up to [`BACKOFF_MAX`].
pub const BACKOFF_START: Duration = Duration::from_millis(200);
pub const BACKOFF_MAX: Duration = Duration::from_secs(5);
/// Heartbeat when the coordinator's welcome gives none.
pub const DEFAULT_HEARTBEAT: Duration = Duration::from_secs(1);
/// HTTP/2 ping period on the coordinator connection.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(2);
/// How long a ping may go unanswered before the connection counts as lost.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(3);
/// How long the agent waits for the welcome after opening the session.
const WELCOME_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a stopping agent waits for the coordinator to end the session.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(2);

#[derive(Clone, Debug)]
pub struct AgentConfig {
    /// `http://host:port` of the coordinator.
    pub coordinator: String,
    pub rig_id: String,
    pub device: DeviceUrl,
    /// Label of the mounted crystal; `None`: the crystal file's `name` for
    /// `sim:`, the device id for a wire device.
    pub crystal: Option<String>,
    /// The agent's own limits; the device's may be tighter.
    pub limits: SafetyLimits,
    /// Cooling: the pause after each control iteration.
    pub cooling: Duration,
    /// Connect, read and write timeout of a wire device.
    pub device_timeout: Duration,
    /// Run noise seed of a `sim:` crystal.
    pub sim_seed: u64,
    /// Send `RESET` when opening the device, clearing an e-stop left by an
    /// earlier session.
    pub reset_estop: bool,
    /// Token and TLS for the coordinator connection.
    pub security: twintune_security::ClientSecurity,
}

impl AgentConfig {
    /// The real rig's defaults: 400 V, 500 ms minimum interval, 2.5 s
    /// cooling (a 3 s control iteration), 20,000 pulses per job.
    pub fn new(
        coordinator: impl Into<String>,
        rig_id: impl Into<String>,
        device: DeviceUrl,
    ) -> Self {
        AgentConfig {
            coordinator: coordinator.into(),
            rig_id: rig_id.into(),
            device,
            crystal: None,
            limits: SafetyLimits {
                vmax_volts: 400.0,
                min_interval: Duration::from_millis(500),
                max_pulses_per_trial: 20_000,
            },
            cooling: Duration::from_millis(2500),
            device_timeout: Duration::from_secs(10),
            sim_seed: 0,
            reset_estop: false,
            security: twintune_security::ClientSecurity::none(),
        }
    }
}

/// Serves the coordinator until `shutdown` completes, reconnecting when the
/// connection drops. Fails only when the configuration or the device is bad.
pub async fn run(config: AgentConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<()> {
    let rig_id: Label = config
        .rig_id
        .parse()
        .map_err(|e| anyhow::anyhow!("rig id {e}"))?;
    // The active coordinator and its standbys, tried in turn; every
    // address checked before the device is opened.
    let coordinators = twintune_security::Coordinators::parse(&config.coordinator)?;
    let endpoints = coordinators
        .urls()
        .iter()
        .map(|url| {
            Ok(config
                .security
                .endpoint(url)?
                // A coordinator that vanished without closing the connection (a
                // silent partition) is noticed within KEEPALIVE_DETECT: at the rig's
                // 3 s control iteration, at most two more pulses.
                .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
                .keep_alive_timeout(KEEPALIVE_TIMEOUT)
                .keep_alive_while_idle(true))
        })
        .collect::<Result<Vec<_>, twintune_security::SecurityError>>()?;
    let rig_config = RigConfig {
        limits: config.limits,
        cooling: config.cooling,
        timeout: config.device_timeout,
        sim_seed: config.sim_seed,
    };
    let device = DeviceHandle::open(config.device.clone(), rig_config, config.reset_estop)
        .await
        .with_context(|| format!("opening device {}", config.device))?;
    let opened = device.opened().clone();
    let crystal: Label = match config
        .crystal
        .clone()
        .unwrap_or_else(|| opened.default_crystal.clone())
        .try_into()
    {
        Ok(c) => c,
        Err(e) => {
            device.close().await;
            anyhow::bail!("crystal label {e}; name it with --crystal");
        }
    };
    let hello = pb::RigHello {
        rig_id: rig_id.into(),
        device_id: opened.info.device_id.clone(),
        firmware: opened.info.firmware.clone(),
        crystal: crystal.into(),
        limits: Some(pb::RigLimits {
            vmax_volts: opened.limits.vmax_volts,
            min_interval_ms: millis(opened.limits.min_interval),
            max_pulses_per_trial: opened.limits.max_pulses_per_trial,
        }),
        iteration_ms: millis(device.iteration()),
        // filled from the device thread's snapshot on every session
        hold: String::new(),
    };
    info!(rig = %hello.rig_id, device = %hello.device_id, crystal = %hello.crystal, iteration_ms = hello.iteration_ms, "rig agent starting");
    let mut agent = Agent {
        security: config.security.clone(),
        device,
        hello,
        running: None,
        newest_epoch: 0,
        epoch_generation: String::new(),
        ran: Default::default(),
    };
    let (stop_tx, stop_rx) = watch::channel(false);
    let served = {
        let main = agent.serve(coordinators, endpoints, stop_rx);
        tokio::pin!(main, shutdown);
        tokio::select! {
            _ = &mut shutdown => {
                let _ = stop_tx.send(true);
                main.await
            }
            r = &mut main => r,
        }
    };
    agent.device.close().await;
    info!("rig agent stopped");
    served.with_context(|| {
        format!(
            "the coordinator {} refused this rig agent",
            config.coordinator
        )
    })
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// Items waiting to be sent as one progress message, per job.
struct Chunker<T> {
    items: Vec<T>,
    first_at: Option<Instant>,
    max_items: usize,
    /// The job's first item goes out alone, at once: the coordinator sees
    /// the job under way (and keeps it) however early the rig is lost.
    started: bool,
}

impl<T> Chunker<T> {
    fn new(max_items: usize) -> Self {
        Chunker {
            items: Vec::new(),
            first_at: None,
            max_items,
            started: false,
        }
    }

    /// Adds an item; returns the chunk when it is due.
    fn push(&mut self, item: T) -> Option<Vec<T>> {
        let first = *self.first_at.get_or_insert_with(Instant::now);
        self.items.push(item);
        let due =
            !self.started || self.items.len() >= self.max_items || first.elapsed() >= CHUNK_AGE;
        self.started = true;
        due.then(|| self.take())
    }

    fn take(&mut self) -> Vec<T> {
        self.first_at = None;
        std::mem::take(&mut self.items)
    }

    fn deadline(&self) -> Option<Instant> {
        self.first_at.map(|t| t + CHUNK_AGE)
    }
}

struct RunningJob {
    id: String,
    total: u64,
    done: u64,
    abort: Abort,
    /// False once the session the job came from is gone: what it still
    /// reports is dropped.
    forward: bool,
    events: mpsc::UnboundedReceiver<JobEvent>,
    samples: Chunker<pb::Sample>,
    rows: Chunker<pb::TraceRow>,
}

impl RunningJob {
    fn deadline(&self) -> Option<Instant> {
        match (self.samples.deadline(), self.rows.deadline()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// The chunks due now (or all of them, with `all`), as messages.
    fn flush(&mut self, all: bool) -> Vec<pb::RigMessage> {
        use pb::rig_message::Msg;
        let now = Instant::now();
        let due = |d: Option<Instant>| d.is_some_and(|d| all || d <= now);
        let mut out = Vec::new();
        if due(self.samples.deadline()) {
            out.push(Msg::CollectProgress(pb::CollectProgress {
                job_id: self.id.clone(),
                samples: self.samples.take(),
            }));
        }
        if due(self.rows.deadline()) {
            out.push(Msg::TrialProgress(pb::TrialProgress {
                job_id: self.id.clone(),
                rows: self.rows.take(),
            }));
        }
        out.into_iter()
            .map(|m| pb::RigMessage { msg: Some(m) })
            .collect()
    }
}

enum SessionEnd {
    /// The coordinator ended the stream.
    Closed,
    /// Shutdown was asked for.
    Stopped,
}

struct Agent {
    security: twintune_security::ClientSecurity,
    device: DeviceHandle,
    hello: pb::RigHello,
    running: Option<RunningJob>,
    /// The newest coordinator lease epoch a job came with, and the store
    /// generation it counts in: a job of an older epoch of that generation
    /// comes from a coordinator that has lost its lease.
    newest_epoch: u64,
    epoch_generation: String,
    /// (campaign, trial index) -> job id of the trials this agent accepted,
    /// the newest [`RAN_KEPT`]: a trial sent again (a store that lost the
    /// commit recording it, as the nemesis found) is refused, never rerun.
    ran: std::collections::VecDeque<((String, u64), String)>,
}

/// How many accepted trials an agent remembers (a campaign has tens).
const RAN_KEPT: usize = 4096;

/// What woke the session loop.
enum Wake {
    Stop,
    Tick,
    Inbound(Result<Option<pb::RigCommand>, tonic::Status>),
    Job(Option<JobEvent>),
    Flush,
}

async fn next_event(running: &mut Option<RunningJob>) -> Option<JobEvent> {
    match running {
        Some(r) => r.events.recv().await,
        None => std::future::pending().await,
    }
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(tokio::time::Instant::from_std(d)).await,
        None => std::future::pending().await,
    }
}

fn result_msg(result: pb::JobResult) -> pb::RigMessage {
    pb::RigMessage {
        msg: Some(pb::rig_message::Msg::Result(result)),
    }
}

impl Agent {
    /// Sessions until stopped; an error only when the coordinator refuses
    /// the agent's token.
    async fn serve(
        &mut self,
        mut coordinators: twintune_security::Coordinators,
        endpoints: Vec<tonic::transport::Endpoint>,
        mut stop: watch::Receiver<bool>,
    ) -> anyhow::Result<()> {
        let mut backoff = twintune_security::Backoff::new(BACKOFF_START, BACKOFF_MAX);
        let mut refusal = None;
        loop {
            let url = coordinators.next_url().to_string();
            let endpoint = &endpoints[coordinators
                .urls()
                .iter()
                .position(|u| *u == url)
                .unwrap_or(0)];
            let mut welcomed = false;
            let ended = self.session(endpoint, &mut stop, &mut welcomed).await;
            if welcomed {
                // It served this agent: after a drop, try it again first.
                backoff.reset();
                coordinators.stay();
            }
            let retry = backoff.next_delay();
            match ended {
                Ok(SessionEnd::Stopped) => break,
                Ok(SessionEnd::Closed) => {
                    info!(coordinator = %endpoint.uri(), "coordinator closed the session");
                }
                Err(e) if twintune_proto::refused(e.as_ref()) => {
                    refusal = Some(e);
                    break;
                }
                Err(e) => {
                    // A standby answers UNAVAILABLE: on to the next address.
                    warn!(coordinator = %endpoint.uri(), error = %format!("{e:#}"), retry_ms = millis(retry), "coordinator session failed");
                }
            }
            self.abort_running("connection to the coordinator lost", false);
            // The next session starts idle: a job offered right after the
            // reconnect must not be refused as busy with the aborted one.
            self.wait_job_end().await;
            if *stop.borrow() {
                break;
            }
            tokio::select! {
                _ = stop.changed() => break,
                _ = tokio::time::sleep(retry) => {}
            }
        }
        // Shutdown with no session: stop the job and wait for its end.
        self.abort_running("agent shutting down", false);
        self.wait_job_end().await;
        refusal.map_or(Ok(()), Err)
    }

    /// Waits for the running job (already told to abort) to end on the
    /// device thread: it stops before its next pulse.
    async fn wait_job_end(&mut self) {
        while let Some(r) = &mut self.running {
            match r.events.recv().await {
                Some(JobEvent::Done { result, .. }) => {
                    info!(job = %result.job_id, error = %result.error, "job ended");
                    self.running = None;
                }
                Some(_) => {}
                None => self.running = None,
            }
        }
    }

    /// Aborts the running job (no further pulse; the device thread e-stops).
    fn abort_running(&mut self, reason: &str, forward: bool) {
        if let Some(r) = &mut self.running {
            if !r.abort.is_set() {
                warn!(job = %r.id, reason, "aborting the running job");
            }
            r.abort.abort(reason);
            r.forward &= forward;
        }
    }

    fn telemetry(&self) -> pb::RigMessage {
        let s = self.device.snapshot();
        let (job_id, job_done, job_total) = match &self.running {
            Some(r) => (r.id.clone(), r.done, r.total),
            None => (String::new(), 0, 0),
        };
        pb::RigMessage {
            msg: Some(pb::rig_message::Msg::Telemetry(pb::RigTelemetry {
                position_um: s.position_um,
                temperature_c: s.temperature_c,
                pulses_fired: s.pulses_fired,
                estopped: s.estopped,
                job_id,
                job_done,
                job_total,
                hold: s.hold.unwrap_or_default(),
            })),
        }
    }

    async fn session(
        &mut self,
        endpoint: &tonic::transport::Endpoint,
        stop: &mut watch::Receiver<bool>,
        welcomed: &mut bool,
    ) -> anyhow::Result<SessionEnd> {
        let channel = tokio::select! {
            c = endpoint.connect() => c.with_context(|| format!("connecting to {}", endpoint.uri()))?,
            _ = stop.changed() => return Ok(SessionEnd::Stopped),
        };
        let (tx, rx) = mpsc::channel::<pb::RigMessage>(256);
        // A hold outlives the session: the coordinator must not send a job
        // that the agent would refuse.
        let hello = pb::RigHello {
            hold: self.device.snapshot().hold.unwrap_or_default(),
            ..self.hello.clone()
        };
        tx.send(pb::RigMessage {
            msg: Some(pb::rig_message::Msg::Hello(hello)),
        })
        .await?;
        let mut client = RigServiceClient::new(self.security.wrap(channel))
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let opened = async {
            let mut inbound = client
                .session(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .context("opening the rig session")?
                .into_inner();
            let first = inbound.message().await.context("waiting for the welcome")?;
            anyhow::Ok((inbound, first))
        };
        let (mut inbound, first) = tokio::select! {
            r = tokio::time::timeout(WELCOME_TIMEOUT, opened) => {
                r.map_err(|_| anyhow::anyhow!("no welcome within {WELCOME_TIMEOUT:?}"))??
            }
            _ = stop.changed() => return Ok(SessionEnd::Stopped),
        };
        let welcome = match first.and_then(|c| c.msg) {
            Some(pb::rig_command::Msg::Welcome(w)) => w,
            Some(other) => anyhow::bail!("expected a welcome first, got {other:?}"),
            None => return Ok(SessionEnd::Closed),
        };
        *welcomed = true;
        let heartbeat = match welcome.heartbeat_ms {
            0 => DEFAULT_HEARTBEAT,
            ms => Duration::from_millis(ms.max(10)),
        };
        info!(coordinator = %welcome.coordinator_id, heartbeat_ms = millis(heartbeat), rig = %self.hello.rig_id, "registered with the coordinator");
        let mut tick = tokio::time::interval(heartbeat);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut stopping = *stop.borrow();
        if stopping {
            return Ok(SessionEnd::Stopped);
        }
        loop {
            let deadline = self.running.as_ref().and_then(RunningJob::deadline);
            let wake = tokio::select! {
                r = stop.changed(), if !stopping => { let _ = r; Wake::Stop }
                _ = tick.tick() => Wake::Tick,
                m = inbound.message() => Wake::Inbound(m),
                e = next_event(&mut self.running) => Wake::Job(e),
                () = sleep_until(deadline) => Wake::Flush,
            };
            match wake {
                Wake::Stop => {
                    stopping = true;
                    if self.running.is_none() {
                        break;
                    }
                    self.abort_running("agent shutting down", true);
                }
                Wake::Tick => {
                    if self.running.is_none() {
                        self.device.poll();
                    }
                    tx.send(self.telemetry()).await?;
                }
                Wake::Inbound(m) => match m.context("coordinator stream")? {
                    None => return Ok(SessionEnd::Closed),
                    Some(cmd) => self.command(cmd, &tx).await?,
                },
                Wake::Job(e) => {
                    self.job_event(e, &tx).await?;
                    if stopping && self.running.is_none() {
                        break;
                    }
                }
                Wake::Flush => {
                    if let Some(r) = &mut self.running {
                        for m in r.flush(false) {
                            if r.forward {
                                tx.send(m).await?;
                            }
                        }
                    }
                }
            }
        }
        // Ending our half of the stream sends what is queued; dropping the
        // response stream first could reset the call and lose the result.
        drop(tx);
        let drained = tokio::time::timeout(CLOSE_TIMEOUT, async {
            while let Ok(Some(_)) = inbound.message().await {}
        })
        .await;
        if drained.is_err() {
            info!("the coordinator kept the session open after our end; closing it");
        }
        Ok(SessionEnd::Stopped)
    }

    async fn command(
        &mut self,
        cmd: pb::RigCommand,
        tx: &mpsc::Sender<pb::RigMessage>,
    ) -> anyhow::Result<()> {
        let job = match cmd.msg {
            Some(pb::rig_command::Msg::Job(job)) => job,
            Some(pb::rig_command::Msg::Welcome(w)) => {
                info!(coordinator = %w.coordinator_id, "welcome again, ignored");
                return Ok(());
            }
            Some(pb::rig_command::Msg::Estop(e)) => {
                let reason = if e.reason.trim().is_empty() {
                    "no reason given".to_string()
                } else {
                    e.reason
                };
                warn!(reason = %reason, "e-stop from the coordinator");
                // No further pulse of the running job, then ESTOP on the
                // device thread; the job's result is not sent (the
                // coordinator has written it off).
                self.abort_running(&format!("e-stopped by the operator: {reason}"), true);
                self.device.estop(&reason);
                return Ok(tx.send(self.telemetry()).await?);
            }
            None => return Ok(()),
        };
        let refuse = |error: String| pb::JobResult {
            job_id: job.job_id.clone(),
            error,
            ..Default::default()
        };
        if let Some(r) = &self.running {
            warn!(job = %job.job_id, running = %r.id, "job refused, rig busy");
            return Ok(tx
                .send(result_msg(refuse(format!("rig busy with job {}", r.id))))
                .await?);
        }
        if job.lease_epoch != 0
            && job.lease_epoch < self.newest_epoch
            && job.lease_generation == self.epoch_generation
        {
            warn!(job = %job.job_id, campaign = %job.campaign_id, lease_epoch = job.lease_epoch, newest_epoch = self.newest_epoch, "job refused, its coordinator lost the lease");
            return Ok(tx
                .send(result_msg(refuse(format!(
                    "job {} was sent under coordinator lease epoch {}, older than epoch {} this agent has taken jobs from: its coordinator has lost the lease",
                    job.job_id, job.lease_epoch, self.newest_epoch
                ))))
                .await?);
        }
        let trial_key = match &job.job {
            Some(pb::rig_job::Job::Trial(t)) => Some((job.campaign_id.clone(), t.trial_index)),
            _ => None,
        };
        if let Some(key) = &trial_key
            && let Some((_, before)) = self.ran.iter().find(|(k, _)| k == key)
        {
            warn!(job = %job.job_id, campaign = %job.campaign_id, trial = key.1, before = %before, "job refused, this trial already ran here");
            return Ok(tx
                .send(result_msg(refuse(format!(
                    "trial {} of campaign {} already ran on this rig (job {before}); a trial is never run twice",
                    key.1, job.campaign_id
                ))))
                .await?);
        }
        let checked = Job::from_pb(job.job.clone(), &self.device.opened().limits);
        let checked = match checked {
            Ok(j) => j,
            Err(e) => {
                warn!(job = %job.job_id, campaign = %job.campaign_id, error = %e, "job refused before the wire");
                return Ok(tx.send(result_msg(refuse(e))).await?);
            }
        };
        if job.lease_generation != self.epoch_generation {
            // Another store (one restarted empty counts from 1 again).
            self.epoch_generation = job.lease_generation.clone();
            self.newest_epoch = job.lease_epoch;
        } else {
            self.newest_epoch = self.newest_epoch.max(job.lease_epoch);
        }
        let trial = trial_key.as_ref().map(|(_, index)| *index);
        let kind = if trial.is_some() { "trial" } else { "collect" };
        if let Some(key) = trial_key {
            if self.ran.len() == RAN_KEPT {
                self.ran.pop_front();
            }
            self.ran.push_back((key, job.job_id.clone()));
        }
        // The nemesis's checker reads this line: one trial index, one run.
        info!(job = %job.job_id, campaign = %job.campaign_id, kind = %kind, trial, lease_epoch = job.lease_epoch, total = checked.total(), "job accepted");
        let abort = self.device.new_abort();
        let total = checked.total();
        let events = self.device.run(&job.job_id, checked, abort.clone());
        self.running = Some(RunningJob {
            id: job.job_id,
            total,
            done: 0,
            abort,
            forward: true,
            events,
            samples: Chunker::new(COLLECT_CHUNK),
            rows: Chunker::new(TRIAL_CHUNK),
        });
        Ok(())
    }

    async fn job_event(
        &mut self,
        event: Option<JobEvent>,
        tx: &mpsc::Sender<pb::RigMessage>,
    ) -> anyhow::Result<()> {
        use pb::rig_message::Msg;
        let Some(r) = &mut self.running else {
            return Ok(());
        };
        let event = event.unwrap_or_else(|| JobEvent::Done {
            result: pb::JobResult {
                job_id: r.id.clone(),
                error: "the rig device thread has ended".into(),
                ..Default::default()
            },
            aborted: false,
        });
        let mut out = Vec::new();
        match event {
            JobEvent::Sample(s) => {
                r.done += 1;
                if let Some(samples) = r.samples.push(s) {
                    out.push(Msg::CollectProgress(pb::CollectProgress {
                        job_id: r.id.clone(),
                        samples,
                    }));
                }
            }
            JobEvent::Row(row) => {
                r.done += 1;
                if let Some(rows) = r.rows.push(row) {
                    out.push(Msg::TrialProgress(pb::TrialProgress {
                        job_id: r.id.clone(),
                        rows,
                    }));
                }
            }
            JobEvent::Done { result, aborted } => {
                let forward = r.forward;
                let mut msgs = r.flush(true);
                self.running = None;
                if aborted {
                    // The coordinator records the job as aborted when the
                    // session ends, as for a lost rig; a result would say failed.
                    warn!(job = %result.job_id, error = %result.error, "job aborted, its result is not sent");
                } else {
                    // A job that ended on an e-stop the agent now holds (the
                    // device's own ERR ESTOP): the hold goes first, so the
                    // coordinator writes the job off as held (the campaign
                    // waits for --reset-estop) instead of failing it.
                    if !result.error.is_empty() && self.device.snapshot().hold.is_some() {
                        msgs.push(self.telemetry());
                    }
                    msgs.push(result_msg(result.clone()));
                }
                if result.error.is_empty() {
                    info!(job = %result.job_id, cost = result.cost, "job finished");
                } else if !aborted {
                    warn!(job = %result.job_id, error = %result.error, "job failed");
                }
                if forward {
                    for m in msgs {
                        tx.send(m).await?;
                    }
                }
                return Ok(());
            }
        }
        if r.forward {
            for m in out {
                tx.send(pb::RigMessage { msg: Some(m) }).await?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;

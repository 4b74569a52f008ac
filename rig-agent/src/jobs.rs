//! The device thread and the jobs it runs.
//!
//! The plant lives on one dedicated std thread for the agent's whole life:
//! the driver is blocking, and only this thread ever talks to the hardware.
//! The async session hands it jobs over a channel and gets one [`JobEvent`]
//! per sample or trace row, then the result.
//!
//! Semantics the session and the coordinator rely on:
//! - A job is checked against the rig's limits before anything reaches the
//!   wire ([`Job::from_pb`]); a refused job sends nothing to the device.
//! - Every control iteration is paced on the wall clock ([`Pacer`]): it starts
//!   no sooner than `iteration = min_interval + cooling` after the previous
//!   one started and `cooling` after it ended, and a pulse no sooner than the
//!   minimum interval after the last pulse. The waits are interruptible.
//! - Each job has its own [`Abort`]. The device thread checks it before every
//!   pulse (and wakes from a pacing wait when it is set); once set, no further
//!   request but `ESTOP` reaches the device. A request already on the wire
//!   (a `FIRE` waiting for its settle) is answered first: the line protocol
//!   answers in order, one request at a time.
//! - A job that ends early (abort, refusal, device error) e-stops the rig:
//!   locally first, then `ESTOP` on the device. Before the first pulse of the
//!   next job the agent sends `RESET` when the e-stop was its own, and so it
//!   does before `BYE` when it closes the device (a drain mid-job), so that
//!   the next agent finds the device as this one found it. When the
//!   device itself refused a pulse with `ERR ESTOP` (an e-stop the agent did
//!   not set), the agent never clears it: every later job is refused until
//!   the agent is restarted with `--reset-estop`. An operator's e-stop
//!   ([`DeviceHandle::estop`], the coordinator's `RigEstop`) holds the same
//!   way: `ESTOP` at once, and every later job refused until that restart.
//! - Pulse budget: one job is one trial of [`Safety`](twintune_rig_client::Safety); a
//!   collection needs `samples <= max_pulses_per_trial` and a closed-loop
//!   trial `iterations <= max_pulses_per_trial`, so the budget never ends a
//!   job half-way.
//! - After a device error (timeout, closed connection, a reply out of step)
//!   the plant is dropped and opened again before the next job.

mod pacing;

use pacing::wait_until;
pub use pacing::{Abort, Pacer};

use std::cell::Cell;
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tracing::{info, warn};
use twintune_control::{
    BatchPlant, CollectDesign, ControllerParams, LoopConfig, PlantError, Pulses, Reference,
    ReferenceSpec, RunMetrics, TraceRow, UnknownDesign, run_closed_loop_pruned,
};
use twintune_line_protocol::ErrorCode;
use twintune_proto::{metrics_to_pb, pb};
use twintune_rig_client::{DeviceInfo, DeviceUrl, OpenError, RigConfig, RigPlant, SafetyLimits};

/// What the device thread last knew, for telemetry.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    pub position_um: f64,
    pub temperature_c: Option<f64>,
    /// Pulses the device answered `FIRED` to since the agent started.
    pub pulses_fired: u64,
    pub estopped: bool,
    /// Why every job is refused (an e-stop the agent will not clear itself).
    pub hold: Option<String>,
}

/// A job checked against the rig's limits, ready for the device thread.
#[derive(Clone, Debug)]
pub enum Job {
    Collect {
        samples: u64,
        /// Already the tighter of the job's and the rig's vmax.
        vmax_volts: f64,
        seed: u64,
        design: CollectDesign,
    },
    Trial {
        params: ControllerParams,
        reference: Reference,
        cfg: LoopConfig,
        /// Stop once the partial J exceeds this (the coordinator's prune rule).
        prune_above: Option<f64>,
    },
}

impl Job {
    /// Checks a job from the coordinator before anything reaches the wire;
    /// the error is the `JobResult.error` text.
    pub fn from_pb(job: Option<pb::rig_job::Job>, limits: &SafetyLimits) -> Result<Job, String> {
        let max = limits.max_pulses_per_trial;
        match job {
            None => Err("job has neither collect nor trial".into()),
            Some(pb::rig_job::Job::Collect(c)) => {
                if c.samples == 0 {
                    return Err("collect asks for 0 samples, at least 1 is needed".into());
                }
                if c.samples > max {
                    return Err(format!(
                        "collect asks for {} samples, the rig allows at most {max} pulses per job",
                        c.samples
                    ));
                }
                if !(c.vmax_volts.is_finite() && c.vmax_volts > 0.0) {
                    return Err(format!(
                        "collect vmax_volts must be finite and > 0, got {}",
                        c.vmax_volts
                    ));
                }
                let design = if c.design.is_empty() {
                    CollectDesign::Uniform
                } else {
                    c.design
                        .parse()
                        .map_err(|e: UnknownDesign| format!("collect design: {e}"))?
                };
                Ok(Job::Collect {
                    samples: c.samples,
                    vmax_volts: c.vmax_volts.min(limits.vmax_volts),
                    seed: c.seed,
                    design,
                })
            }
            Some(pb::rig_job::Job::Trial(t)) => {
                if t.iterations > max {
                    return Err(format!(
                        "trial asks for {} iterations, the rig allows at most {max} pulses per trial",
                        t.iterations
                    ));
                }
                let iterations = usize::try_from(t.iterations)
                    .map_err(|_| format!("trial iterations {} is too large", t.iterations))?;
                let spec: ReferenceSpec = t
                    .reference
                    .ok_or("trial reference: missing")?
                    .try_into()
                    .map_err(|e| format!("trial {e}"))?;
                let reference =
                    Reference::build(&spec, iterations).map_err(|e| format!("trial {e}"))?;
                let cfg: LoopConfig = t
                    .r#loop
                    .ok_or("trial loop: missing")?
                    .try_into()
                    .map_err(|e| format!("trial {e}"))?;
                cfg.validate().map_err(|e| format!("trial {e}"))?;
                // the values are the parameters of the law the trial runs
                let params = ControllerParams::new(cfg.law.kind, t.params)
                    .map_err(|e| format!("trial params: {e}"))?;
                if cfg.law.vmax_volts > limits.vmax_volts {
                    return Err(format!(
                        "trial asks for vmax {} V, rig limit is {} V",
                        cfg.law.vmax_volts, limits.vmax_volts
                    ));
                }
                if let Some(limit) = t.prune_above
                    && limit.is_nan()
                {
                    return Err(format!("trial prune_above must be a number, got {limit}"));
                }
                Ok(Job::Trial {
                    params,
                    reference,
                    cfg,
                    prune_above: t.prune_above,
                })
            }
        }
    }

    /// Samples or iterations the job runs.
    pub fn total(&self) -> u64 {
        match self {
            Job::Collect { samples, .. } => *samples,
            Job::Trial { reference, .. } => reference.len() as u64,
        }
    }
}

/// What the device thread reports about the job it runs, in order; `Done`
/// is always last.
#[derive(Clone, Debug, PartialEq)]
pub enum JobEvent {
    Sample(pb::Sample),
    /// Sent once the iteration's step succeeded: a row whose pulse was never
    /// fired is never reported.
    Row(pb::TraceRow),
    /// `aborted`: the job was stopped by its [`Abort`]; the result says why.
    Done {
        result: pb::JobResult,
        aborted: bool,
    },
}

const ABORTED: &str = "job aborted";

fn aborted_error() -> PlantError {
    PlantError::Device(ABORTED.into())
}

/// The rig as the closed loop and the collection see it during one job:
/// checks the job's abort before every request, paces every step, sends
/// `RESET` before the job's first pulse when the agent had e-stopped the rig.
pub(crate) struct Guarded<'a> {
    plant: &'a mut RigPlant,
    pacer: &'a mut Pacer,
    abort: &'a Abort,
    /// Why the agent e-stopped the rig, while that e-stop is in force.
    own_estop: &'a mut Option<String>,
    job_id: &'a str,
    snapshot: &'a Mutex<Snapshot>,
    /// Called after every successful step.
    after_step: &'a mut dyn FnMut(),
}

impl Guarded<'_> {
    fn check_abort(&self) -> Result<(), PlantError> {
        if self.abort.is_set() {
            return Err(aborted_error());
        }
        Ok(())
    }

    fn note(&self, position_um: f64, fired: bool) {
        let mut s = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
        s.position_um = position_um;
        if fired {
            s.pulses_fired += 1;
        }
        if let Some(c) = self.plant.sim_crystal() {
            s.temperature_c = Some(c.temperature_c());
        }
        s.estopped = self.plant.safety().is_estopped();
    }
}

impl BatchPlant for Guarded<'_> {
    fn batch_size(&self) -> usize {
        1
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.check_abort()?;
        self.plant.measure(positions_um)?;
        self.note(positions_um[0], false);
        Ok(())
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.check_abort()?;
        let pulse = volts.first().copied().flatten().is_some();
        let safety = self.plant.safety();
        if let Some(at) =
            self.pacer
                .ready_at(safety.last_fire(), safety.limits().min_interval, pulse)
            && !wait_until(at, self.abort)
        {
            return Err(aborted_error());
        }
        if pulse && let Some(why) = self.own_estop.as_deref() {
            info!(job = %self.job_id, estop = %why, "sending RESET before the job's first pulse");
            self.plant
                .reset()
                .map_err(|e| PlantError::Device(format!("RESET before the first pulse: {e}")))?;
            *self.own_estop = None;
        }
        // The last check before the wire.
        self.check_abort()?;
        let start = Instant::now();
        let result = self.plant.step(volts, positions_um);
        self.pacer.record(start, Instant::now());
        result?;
        self.note(positions_um[0], pulse);
        (self.after_step)();
        Ok(())
    }
}

/// Runs the first `samples` pulses of a collection design's stream (the
/// stream `twintune dataset collect` draws for the same design and seed).
pub(crate) fn collect(
    plant: &mut dyn BatchPlant,
    samples: u64,
    pulses: Pulses,
    emit: &mut dyn FnMut(pb::Sample),
) -> Result<(), PlantError> {
    let started = Instant::now();
    let mut y = [0.0];
    for v in pulses.take(usize::try_from(samples).unwrap_or(usize::MAX)) {
        // a 0 V entry is a rest: an iteration that only reads
        plant.step(&[(v != 0.0).then_some(v)], &mut y)?;
        emit(pb::Sample {
            voltage_v: v,
            position_um: y[0],
            t_ms: u64::try_from(started.elapsed().as_millis()).unwrap_or(u64::MAX),
        });
    }
    Ok(())
}

fn row_to_pb(r: &TraceRow) -> pb::TraceRow {
    pb::TraceRow {
        r_um: r.reference_um,
        y_um: r.position_um,
        u_volts: r.u_volts,
        event: r.event,
    }
}

/// What [`DeviceHandle::open`] learned from the device.
#[derive(Clone, Debug, PartialEq)]
pub struct OpenedDevice {
    pub info: DeviceInfo,
    /// The crystal label when none is configured: the crystal file's `name`
    /// for `sim:`, the device id for a wire device.
    pub default_crystal: String,
    /// The limits in force (the tighter of device and agent).
    pub limits: SafetyLimits,
}

enum Cmd {
    Run {
        job_id: String,
        job: Job,
        abort: Abort,
        events: mpsc::UnboundedSender<JobEvent>,
    },
    /// Refresh position and temperature for telemetry (between jobs).
    Poll,
    /// An operator's e-stop: `ESTOP` now, every later job refused.
    Estop { reason: String },
}

/// The async side's handle on the device thread. Dropping it ends the
/// thread after the job it runs (`BYE` to the device).
pub struct DeviceHandle {
    cmds: Option<std::sync::mpsc::Sender<Cmd>>,
    snapshot: Arc<Mutex<Snapshot>>,
    opened: OpenedDevice,
    thread: Option<thread::JoinHandle<()>>,
    iteration: Duration,
}

impl DeviceHandle {
    /// Starts the device thread and opens the device on it. `config.cooling`
    /// is the agent's cooling: the thread paces it itself (interruptibly), so
    /// the plant is opened with no sleep of its own.
    pub async fn open(
        url: DeviceUrl,
        config: RigConfig,
        reset_estop: bool,
    ) -> Result<DeviceHandle, OpenError> {
        let (opened_tx, opened_rx) = oneshot::channel();
        let (cmd_tx, cmd_rx) = std::sync::mpsc::channel();
        let snapshot = Arc::new(Mutex::new(Snapshot::default()));
        let shared = snapshot.clone();
        let thread = thread::Builder::new()
            .name("rig-device".into())
            .spawn(move || {
                let cooling = config.cooling;
                let config = RigConfig {
                    cooling: Duration::ZERO,
                    ..config
                };
                let plant = match open_plant(&url, &config, reset_estop) {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = opened_tx.send(Err(e));
                        return;
                    }
                };
                let limits = plant.safety().limits();
                let info = plant.info();
                let default_crystal = match plant.sim_crystal() {
                    Some(c) => c.params().name.clone(),
                    None => info.device_id.clone(),
                };
                let pacer = Pacer::new(limits.min_interval, cooling);
                let opened = OpenedDevice {
                    info,
                    default_crystal,
                    limits,
                };
                if opened_tx.send(Ok((opened, pacer.iteration()))).is_err() {
                    return;
                }
                let mut device = DeviceThread {
                    url,
                    config,
                    plant: Some(plant),
                    pacer,
                    own_estop: None,
                    foreign_estop: None,
                    snapshot: shared,
                };
                device.poll();
                while let Ok(cmd) = cmd_rx.recv() {
                    match cmd {
                        Cmd::Run {
                            job_id,
                            job,
                            abort,
                            events,
                        } => {
                            let result = device.execute(&job_id, job, &abort, &events);
                            let aborted = abort.is_set() && !result.error.is_empty();
                            let _ = events.send(JobEvent::Done { result, aborted });
                        }
                        Cmd::Poll => device.poll(),
                        Cmd::Estop { reason } => device.hold(&reason),
                    }
                }
                device.close();
            })
            .expect("spawning the rig device thread");
        match opened_rx.await {
            Ok(Ok((opened, iteration))) => Ok(DeviceHandle {
                cmds: Some(cmd_tx),
                snapshot,
                opened,
                thread: Some(thread),
                iteration,
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => panic!("the rig device thread ended while opening the device"),
        }
    }

    pub fn opened(&self) -> &OpenedDevice {
        &self.opened
    }

    /// Wall time of one control iteration: effective min interval + cooling.
    pub fn iteration(&self) -> Duration {
        self.iteration
    }

    pub fn snapshot(&self) -> Snapshot {
        self.snapshot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// A fresh abort for the next job.
    pub fn new_abort(&self) -> Abort {
        Abort::new(
            self.thread
                .as_ref()
                .expect("device thread runs")
                .thread()
                .clone(),
        )
    }

    /// Queues a job; its events arrive on the returned channel, `Done` last.
    pub fn run(&self, job_id: &str, job: Job, abort: Abort) -> mpsc::UnboundedReceiver<JobEvent> {
        let (tx, rx) = mpsc::unbounded_channel();
        let cmd = Cmd::Run {
            job_id: job_id.to_string(),
            job,
            abort,
            events: tx,
        };
        if let Some(cmds) = &self.cmds
            && let Err(std::sync::mpsc::SendError(Cmd::Run { events, job_id, .. })) = cmds.send(cmd)
        {
            let _ = events.send(JobEvent::Done {
                result: pb::JobResult {
                    job_id,
                    error: "the rig device thread has ended".into(),
                    ..Default::default()
                },
                aborted: false,
            });
        }
        rx
    }

    /// An operator's e-stop. Abort the running job first (its [`Abort`]):
    /// this runs on the device thread after it. The hold shows in the
    /// snapshot at once, so telemetry and later jobs see it.
    pub fn estop(&self, reason: &str) {
        self.snapshot
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .hold
            .get_or_insert_with(|| operator_hold(reason));
        if let Some(cmds) = &self.cmds {
            let _ = cmds.send(Cmd::Estop {
                reason: reason.to_string(),
            });
        }
    }

    /// Asks the device thread to refresh the telemetry snapshot.
    pub fn poll(&self) {
        if let Some(cmds) = &self.cmds {
            let _ = cmds.send(Cmd::Poll);
        }
    }

    /// Ends the device thread once its job is over (`BYE`) and waits for it.
    pub async fn close(mut self) {
        self.cmds = None;
        if let Some(thread) = self.thread.take() {
            let _ = tokio::task::spawn_blocking(move || thread.join()).await;
        }
    }
}

fn open_plant(url: &DeviceUrl, config: &RigConfig, reset: bool) -> Result<RigPlant, OpenError> {
    let mut plant = RigPlant::open(url, config)?;
    if reset {
        plant.reset()?;
        info!(device = %url, "sent RESET at start (--reset-estop)");
    }
    info!(device = %url, limits = ?plant.safety().limits(), "device open");
    Ok(plant)
}

fn operator_hold(reason: &str) -> String {
    format!("e-stopped by the operator: {reason}")
}

/// The device thread's state: the plant it owns and what it knows of the
/// rig's e-stop between jobs.
struct DeviceThread {
    url: DeviceUrl,
    config: RigConfig,
    /// `None` after a device error, until reopened before the next job.
    plant: Option<RigPlant>,
    pacer: Pacer,
    own_estop: Option<String>,
    /// An e-stop the device reported that the agent did not set.
    foreign_estop: Option<String>,
    snapshot: Arc<Mutex<Snapshot>>,
}

impl DeviceThread {
    fn set_estopped(&self, estopped: bool) {
        let mut s = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
        s.estopped = estopped;
        if let Some(why) = &self.foreign_estop {
            s.hold.get_or_insert_with(|| why.clone());
        }
    }

    /// An operator's e-stop: held like one the device reported, so nothing
    /// but a restart with `--reset-estop` clears it. `ESTOP` goes to the
    /// device even when the plant must be opened for it (after a device
    /// error); the local e-stop holds whether or not the wire answers.
    fn hold(&mut self, reason: &str) {
        let why = operator_hold(reason);
        if self.plant.is_none() {
            match open_plant(&self.url, &self.config, false) {
                Ok(p) => self.plant = Some(p),
                Err(e) => {
                    warn!(device = %self.url, error = %e, "opening the device for the operator's ESTOP failed; the agent refuses every job")
                }
            }
        }
        if let Some(plant) = &mut self.plant {
            match plant.estop() {
                Ok(()) => warn!(device = %self.url, reason = %why, "ESTOP sent to the device"),
                Err(e) => {
                    warn!(device = %self.url, reason = %why, error = %e, "ESTOP to the device failed; the agent refuses every job")
                }
            }
        }
        self.foreign_estop.get_or_insert(why);
        self.own_estop = None;
        self.set_estopped(true);
    }

    fn poll(&mut self) {
        let Some(plant) = &mut self.plant else {
            return;
        };
        match plant.read_telemetry() {
            Ok(Some((reading, celsius))) => {
                let mut s = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
                s.position_um = reading.position_um;
                s.temperature_c = Some(celsius);
            }
            Ok(None) => {
                if let Some(c) = plant.sim_crystal() {
                    let celsius = c.temperature_c();
                    self.snapshot
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .temperature_c = Some(celsius);
                }
            }
            Err(e) => {
                warn!(device = %self.url, error = %e, "reading telemetry; the device is opened again before the next job");
                self.plant = None;
            }
        }
    }

    fn close(&mut self) {
        // The agent's own e-stop (a job it stopped early, a shutdown mid-job)
        // only guarded its own pulses: with the job over and the agent
        // leaving, the device is left as found, so the next agent (a
        // restart, a rolling update) can work without an operator. An
        // operator's e-stop or one the device reported is never cleared here
        // (they are not `own_estop`).
        if let Some(why) = self.own_estop.take() {
            let reset = self.plant.as_mut().map(|p| p.reset());
            if !matches!(reset, Some(Ok(()))) {
                // The connection is gone or broken (a device error, a link
                // cut as the agent stops): one fresh connection, briefly.
                self.plant = None;
                let config = RigConfig {
                    timeout: self.config.timeout.min(Duration::from_secs(2)),
                    ..self.config.clone()
                };
                let fresh = RigPlant::open(&self.url, &config)
                    .map_err(|e| e.to_string())
                    .and_then(|mut p| p.reset().map(|()| p).map_err(|e| e.to_string()));
                match fresh {
                    Ok(p) => self.plant = Some(p),
                    Err(e) => {
                        warn!(device = %self.url, estop = %why, error = %e, "RESET before BYE failed; the device stays e-stopped")
                    }
                }
            }
            if self.plant.is_some() {
                info!(device = %self.url, estop = %why, "RESET before BYE: the e-stop was this agent's own");
            }
        }
        if let Some(plant) = self.plant.take() {
            match plant.close() {
                Ok(()) => info!(device = %self.url, "device session closed (BYE)"),
                Err(e) => warn!(device = %self.url, error = %e, "BYE to the device"),
            }
        }
    }

    fn execute(
        &mut self,
        job_id: &str,
        job: Job,
        abort: &Abort,
        events: &mpsc::UnboundedSender<JobEvent>,
    ) -> pb::JobResult {
        let fail = |error: String| pb::JobResult {
            job_id: job_id.to_string(),
            error,
            ..Default::default()
        };
        if let Some(why) = &self.foreign_estop {
            return fail(format!(
                "rig is e-stopped ({why}), nothing sent; restart the agent with --reset-estop to clear it"
            ));
        }
        if abort.is_set() {
            return fail(format!("aborted before the start: {}", abort.reason()));
        }
        if self.plant.is_none() {
            match open_plant(&self.url, &self.config, false) {
                Ok(p) => self.plant = Some(p),
                Err(e) => return fail(format!("device {} unavailable: {e}", self.url)),
            }
        }
        let plant = self.plant.as_mut().expect("opened above");
        plant.start_trial();
        let pending: Cell<Option<TraceRow>> = Cell::new(None);
        let mut emit_row = || {
            if let Some(row) = pending.take() {
                let _ = events.send(JobEvent::Row(row_to_pb(&row)));
            }
        };
        let mut guarded = Guarded {
            plant,
            pacer: &mut self.pacer,
            abort,
            own_estop: &mut self.own_estop,
            job_id,
            snapshot: &self.snapshot,
            after_step: &mut emit_row,
        };
        info!(job = %job_id, total = job.total(), "job started");
        let outcome: Result<Option<(RunMetrics, bool)>, PlantError> = match job {
            Job::Collect {
                samples,
                vmax_volts,
                seed,
                design,
            } => collect(
                &mut guarded,
                samples,
                design.pulses(seed, vmax_volts),
                &mut |s| {
                    let _ = events.send(JobEvent::Sample(s));
                },
            )
            .map(|()| None),
            Job::Trial {
                params,
                reference,
                cfg,
                prune_above,
            } => run_closed_loop_pruned(
                &mut guarded,
                &[params],
                &reference,
                &cfg,
                &mut |_, row| pending.set(Some(row)),
                prune_above,
            )
            .map(|(m, pruned)| Some((m[0], pruned))),
        };
        match outcome {
            Ok(metrics) => {
                info!(job = %job_id, "job done");
                let mut result = fail(String::new());
                if let Some((m, pruned)) = metrics {
                    if pruned {
                        info!(job = %job_id, iterations = m.iterations, cost = m.cost, "trial pruned");
                    }
                    result.cost = m.cost;
                    result.metrics = Some(metrics_to_pb(&m));
                    result.pruned = pruned;
                }
                result
            }
            Err(e) => fail(self.stop_early(job_id, e, abort)),
        }
    }

    /// E-stops the rig after a job ended early; returns the job's error.
    fn stop_early(&mut self, job_id: &str, e: PlantError, abort: &Abort) -> String {
        let plant = self.plant.as_mut().expect("a job ran on it");
        let (message, foreign, device_error) = if abort.is_set() {
            (format!("aborted: {}", abort.reason()), false, false)
        } else {
            match &e {
                PlantError::Refused { .. } => (
                    format!("{e}; rig e-stopped"),
                    plant.device_refusal() == Some(ErrorCode::Estop),
                    false,
                ),
                _ => (format!("{e}; rig e-stopped"), false, true),
            }
        };
        // Locally first (nothing more can be sent even if the wire fails).
        let estop_failed = match plant.estop() {
            Ok(()) => {
                warn!(job = %job_id, reason = %message, "job stopped early, ESTOP sent to the device");
                false
            }
            Err(err) => {
                warn!(job = %job_id, reason = %message, error = %err, "job stopped early, ESTOP to the device failed; the local e-stop holds");
                true
            }
        };
        if foreign {
            self.foreign_estop = Some(e.to_string());
        } else {
            self.own_estop = Some(message.clone());
        }
        self.set_estopped(true);
        // A reply may be in flight, or the connection is gone: never reuse
        // it. An abort can race a device error (the nemesis cut the link as
        // the coordinator went away): the plant was kept and the next job's
        // RESET failed on it, failing the job.
        let wire_error = matches!(&e, PlantError::Device(m) if m != ABORTED);
        if device_error || estop_failed || wire_error {
            self.plant = None;
        }
        message
    }
}

#[cfg(test)]
pub(crate) mod tests;

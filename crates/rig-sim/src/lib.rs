//! The simulated crystal as a device speaking the rig line protocol v1 over
//! TCP, so the driver that real hardware uses is the one every test exercises.
//!
//! One crystal stands for one physical device: every connection talks to the
//! same crystal, one request at a time (a mutex), and the crystal keeps its
//! position, clock and e-stop when a connection drops.
//!
//! Session rules the protocol text leaves open:
//! - Every request but `ESTOP` and `BYE` needs a session opened with `HELLO 1`
//!   first and is otherwise answered `ERR VERSION`. `ESTOP` is honoured at any
//!   time: an e-stop must never wait for a handshake.
//! - A malformed line is answered `ERR SYNTAX <why>` and the session goes on.
//! - The e-stop belongs to the device, not to the session: it outlives the
//!   connection that set it, until some session sends `RESET`.
//!
//! With [`ServeOptions::pulse_log`] every pulse the device actually fires is
//! appended to a file as `<unix_ms> <volts>`, one line per pulse written with
//! one unbuffered write, so a test can prove what reached the crystal even
//! after the agent was killed.

use std::fs::File;
use std::future::Future;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;
use tokio::task::JoinSet;
use tracing::{debug, info, warn};
use twintune_crystal::{Crystal, CrystalError, CrystalParams, FireError};
use twintune_line_protocol::{ErrorCode, Frame, LineFramer, PROTOCOL_VERSION, Reply, Request};

/// What the device answers in `HELLO` as its firmware.
pub const FIRMWARE: &str = concat!("twintune-rig-sim-", env!("CARGO_PKG_VERSION"));

/// How long a real pulse takes to fire and settle before it is measured.
pub const PULSE_SETTLE: Duration = Duration::from_millis(500);

/// How the crystal's clock relates to the wall clock. Fixed semantics, because
/// a run in process must be bit-identical to one over TCP with the same seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ClockMode {
    /// A virtual clock: every measurement closes one control iteration.
    /// `POS?` = `wait_ms(iteration_ms)` then `measure()`; `FIRE v` = `fire(v)`,
    /// `wait_ms(iteration_ms)`, `measure()`. `TEMP?`, `LIMITS?` and `HELLO`
    /// take no time. Pulses may come as fast as the client sends them, so
    /// `LIMITS?` reports a wall-clock minimum interval of 0 (the crystal's own
    /// interval is met by the iteration, which must be at least that long).
    Fast { iteration_ms: u64 },
    /// The crystal's clock follows the wall clock: before each request the
    /// crystal waits the wall time elapsed since the last one. A `FIRE` sooner
    /// than the crystal's min interval after the last pulse is `ERR BUSY`; a
    /// fired pulse is measured after `settle` (500 ms on a real rig, shorter in tests).
    Realtime { settle: Duration },
}

impl ClockMode {
    /// Realtime with the real rig's 500 ms pulse settle.
    pub fn realtime() -> ClockMode {
        ClockMode::Realtime {
            settle: PULSE_SETTLE,
        }
    }
}

impl Default for ClockMode {
    /// Fast, with the paper's 3 s control iteration.
    fn default() -> ClockMode {
        ClockMode::Fast {
            iteration_ms: twintune_crystal::CONTROL_ITERATION_MS,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RigSimError {
    #[error("simulated device crystal: {0}")]
    Crystal(#[from] CrystalError),
    #[error(
        "fast clock iteration of {iteration_ms} ms is shorter than the crystal's minimum pulse interval of {min_interval_ms} ms"
    )]
    IterationTooShort {
        iteration_ms: u64,
        min_interval_ms: u64,
    },
    #[error("opening pulse log {path}: {source}")]
    PulseLog {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Options of [`serve_with`] beyond the crystal and its clock.
#[derive(Clone, Debug, Default)]
pub struct ServeOptions {
    /// Append `<unix_ms> <volts>` per fired pulse to this file.
    pub pulse_log: Option<PathBuf>,
}

/// The one physical device every session shares.
struct Device {
    crystal: Crystal,
    device_id: String,
    estopped: bool,
    mode: ClockMode,
    /// Wall instant of crystal time 0 (Realtime only).
    epoch: Instant,
    /// A std File is unbuffered: each line reaches the OS with its own write.
    pulse_log: Option<(PathBuf, File)>,
}

impl Device {
    /// Realtime: lets the crystal catch up with the wall clock.
    fn sync(&mut self) {
        if let ClockMode::Realtime { .. } = self.mode {
            let wall_ms = u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX);
            let behind = wall_ms.saturating_sub(self.crystal.now_ms());
            if behind > 0 {
                self.crystal.wait_ms(behind);
            }
        }
    }

    /// Fast: one control iteration passes before each measurement.
    fn iterate(&mut self) {
        if let ClockMode::Fast { iteration_ms } = self.mode {
            self.crystal.wait_ms(iteration_ms);
        }
    }

    fn position(&mut self) -> (f64, u64) {
        (self.crystal.measure(), self.crystal.now_ms())
    }

    /// Records a fired pulse. A failed write is logged, never fatal: the
    /// pulse has fired either way.
    fn log_pulse(&mut self, volts: f64) {
        if let Some((path, file)) = &mut self.pulse_log {
            let unix_ms = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_millis());
            if let Err(e) = file.write_all(format!("{unix_ms} {volts}\n").as_bytes()) {
                warn!(path = %path.display(), error = %e, "writing the pulse log");
            }
        }
    }
}

/// A device behind a std mutex: nothing async happens while it is held (the
/// realtime settle sleeps with the lock released), and a poisoned lock only
/// means a session panicked mid-request, which leaves the crystal consistent.
#[derive(Clone)]
struct SharedDevice(Arc<Mutex<Device>>);

impl SharedDevice {
    fn lock(&self) -> MutexGuard<'_, Device> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Serves the crystal `params` (run noise from `seed`) on `listener` until
/// `shutdown` completes; then stops accepting, ends every session and returns.
pub async fn serve(
    listener: TcpListener,
    params: CrystalParams,
    seed: u64,
    mode: ClockMode,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RigSimError> {
    serve_with(
        listener,
        params,
        seed,
        mode,
        ServeOptions::default(),
        shutdown,
    )
    .await
}

/// As [`serve`], with [`ServeOptions`].
pub async fn serve_with(
    listener: TcpListener,
    params: CrystalParams,
    seed: u64,
    mode: ClockMode,
    options: ServeOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RigSimError> {
    let pulse_log = match options.pulse_log {
        Some(path) => {
            let file = File::options()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(|source| RigSimError::PulseLog {
                    path: path.clone(),
                    source,
                })?;
            Some((path, file))
        }
        None => None,
    };
    let crystal = Crystal::try_new(&params, seed)?;
    if let ClockMode::Fast { iteration_ms } = mode
        && iteration_ms < crystal.min_interval_ms()
    {
        return Err(RigSimError::IterationTooShort {
            iteration_ms,
            min_interval_ms: crystal.min_interval_ms(),
        });
    }
    let device_id = crystal.device_id();
    info!(device = %device_id, ?mode, addr = ?listener.local_addr().ok(), "rig-sim serving");
    let device = SharedDevice(Arc::new(Mutex::new(Device {
        crystal,
        device_id,
        estopped: false,
        mode,
        epoch: Instant::now(),
        pulse_log,
    })));

    let (stop_tx, stop_rx) = watch::channel(false);
    let mut sessions = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let device = device.clone();
                    let stop = stop_rx.clone();
                    sessions.spawn(async move {
                        info!(%peer, "session opened");
                        match run_session(stream, device, stop).await {
                            Ok(()) => info!(%peer, "session closed"),
                            Err(e) => warn!(%peer, error = %e, "session ended by io error"),
                        }
                    });
                }
                // Accept errors (out of file descriptors, a reset before accept)
                // are transient for a listener: back off instead of spinning.
                Err(e) => {
                    warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
            // Reap finished sessions so the set does not grow without bound.
            Some(_) = sessions.join_next(), if !sessions.is_empty() => {}
        }
    }
    let _ = stop_tx.send(true);
    while sessions.join_next().await.is_some() {}
    info!("rig-sim stopped");
    Ok(())
}

/// Per-connection state; everything else lives in the shared device.
struct Session {
    hello: bool,
}

/// What a request needs done after the first locked step.
enum Step {
    Reply(Reply),
    /// Answer, then close the connection.
    Close(Reply),
    /// A realtime pulse was fired: measure after the settle.
    Settle(Duration),
}

async fn run_session(
    stream: TcpStream,
    device: SharedDevice,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let (mut rd, mut wr) = stream.into_split();
    let mut framer = LineFramer::new();
    let mut session = Session { hello: false };
    let mut buf = [0u8; 1024];
    loop {
        while let Some(frame) = framer.next_frame() {
            let step = match frame {
                Frame::Line(line) => match Request::parse(&line) {
                    Ok(request) => {
                        debug!(request = %request, "request");
                        respond(&device, &mut session, request)
                    }
                    Err(e) => Step::Reply(Reply::err(ErrorCode::Syntax, e.to_string())),
                },
                Frame::Invalid(e) => Step::Reply(Reply::err(ErrorCode::Syntax, e.to_string())),
            };
            let (reply, close) = match step {
                Step::Reply(r) => (r, false),
                Step::Close(r) => (r, true),
                Step::Settle(settle) => {
                    tokio::time::sleep(settle).await;
                    let mut d = device.lock();
                    d.sync();
                    let (position_um, t_ms) = d.position();
                    (Reply::Fired { position_um, t_ms }, false)
                }
            };
            debug!(reply = %reply, "reply");
            wr.write_all(format!("{reply}\n").as_bytes()).await?;
            if close {
                return Ok(());
            }
        }
        let n = tokio::select! {
            n = rd.read(&mut buf) => n?,
            _ = stop.changed() => return Ok(()),
        };
        if n == 0 {
            return Ok(());
        }
        framer.push(&buf[..n]);
    }
}

fn respond(device: &SharedDevice, session: &mut Session, request: Request) -> Step {
    let mut d = device.lock();
    let needs_session = !matches!(
        request,
        Request::Hello { .. } | Request::Estop | Request::Bye
    );
    if needs_session && !session.hello {
        return Step::Reply(Reply::err(
            ErrorCode::Version,
            format!("no session: send HELLO {PROTOCOL_VERSION} first"),
        ));
    }
    d.sync();
    let reply = match request {
        Request::Hello { version } if version != PROTOCOL_VERSION => Reply::err(
            ErrorCode::Version,
            format!("this device speaks protocol {PROTOCOL_VERSION}, got {version}"),
        ),
        Request::Hello { .. } => {
            session.hello = true;
            Reply::Hello {
                version: PROTOCOL_VERSION,
                device_id: d.device_id.clone(),
                firmware: FIRMWARE.to_string(),
            }
        }
        Request::Bye => return Step::Close(Reply::Ok),
        Request::Estop => {
            d.estopped = true;
            Reply::Ok
        }
        Request::Reset => {
            d.estopped = false;
            Reply::Ok
        }
        Request::Limits => Reply::Limits {
            vmax_volts: d.crystal.vmax(),
            min_interval_ms: match d.mode {
                ClockMode::Fast { .. } => 0,
                ClockMode::Realtime { .. } => d.crystal.min_interval_ms(),
            },
        },
        Request::Temp => Reply::Temp {
            celsius: d.crystal.temperature_c(),
        },
        Request::Pos => {
            d.iterate();
            let (position_um, t_ms) = d.position();
            Reply::Pos { position_um, t_ms }
        }
        Request::Fire { .. } if d.estopped => {
            Reply::err(ErrorCode::Estop, "e-stopped: send RESET to allow pulses")
        }
        Request::Fire { volts } => match d.crystal.fire(volts) {
            Ok(()) => {
                d.log_pulse(volts);
                match d.mode {
                    ClockMode::Realtime { settle } => return Step::Settle(settle),
                    ClockMode::Fast { .. } => {
                        d.iterate();
                        let (position_um, t_ms) = d.position();
                        Reply::Fired { position_um, t_ms }
                    }
                }
            }
            Err(e @ FireError::Limit { .. }) => {
                Reply::err(ErrorCode::Limit, format!("{e}, not fired"))
            }
            Err(e @ FireError::Busy { .. }) => {
                Reply::err(ErrorCode::Busy, format!("{e}, not fired"))
            }
        },
    };
    Step::Reply(reply)
}

#[cfg(test)]
mod tests;

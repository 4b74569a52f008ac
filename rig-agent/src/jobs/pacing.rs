//! Stopping and pacing one job on the device thread: the job's [`Abort`]
//! (set once, checked before every pulse, waking a pacing wait) and the
//! wall-clock [`Pacer`] of control iterations (see the parent's docs).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

/// Stops one job. Set once and never cleared, so an abort that arrives late
/// can never stop the job after it.
#[derive(Clone, Debug)]
pub struct Abort {
    flag: Arc<AtomicBool>,
    reason: Arc<Mutex<Option<String>>>,
    /// The device thread, woken from a pacing wait by [`Abort::abort`].
    thread: Thread,
}

impl Abort {
    pub fn new(device_thread: Thread) -> Abort {
        Abort {
            flag: Arc::default(),
            reason: Arc::default(),
            thread: device_thread,
        }
    }

    /// Stops the job before its next pulse; the first reason given is kept.
    pub fn abort(&self, reason: &str) {
        self.reason
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert_with(|| reason.to_string());
        self.flag.store(true, Ordering::SeqCst);
        self.thread.unpark();
    }

    pub fn is_set(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }

    pub fn reason(&self) -> String {
        self.reason
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .unwrap_or_default()
    }
}

/// Wall-clock pacing of control iterations; see the module docs.
#[derive(Clone, Debug)]
pub struct Pacer {
    cooling: Duration,
    iteration: Duration,
    last_start: Option<Instant>,
    last_end: Option<Instant>,
}

impl Pacer {
    /// `min_interval` is the effective one (the tighter of device and agent).
    pub fn new(min_interval: Duration, cooling: Duration) -> Pacer {
        Pacer {
            cooling,
            iteration: min_interval + cooling,
            last_start: None,
            last_end: None,
        }
    }

    /// Wall time of one control iteration.
    pub fn iteration(&self) -> Duration {
        self.iteration
    }

    /// When the next step may start.
    pub(super) fn ready_at(
        &self,
        last_fire: Option<Instant>,
        min_interval: Duration,
        pulse: bool,
    ) -> Option<Instant> {
        [
            self.last_start.map(|t| t + self.iteration),
            self.last_end.map(|t| t + self.cooling),
            last_fire.filter(|_| pulse).map(|t| t + min_interval),
        ]
        .into_iter()
        .flatten()
        .max()
    }

    pub(super) fn record(&mut self, start: Instant, end: Instant) {
        self.last_start = Some(start);
        self.last_end = Some(end);
    }
}

/// Parks the device thread until `deadline`; `false` when aborted first.
pub(super) fn wait_until(deadline: Instant, abort: &Abort) -> bool {
    loop {
        if abort.is_set() {
            return false;
        }
        let now = Instant::now();
        if now >= deadline {
            return true;
        }
        // Spurious wake-ups are fine: the loop checks again.
        thread::park_timeout(deadline - now);
    }
}

//! gRPC adapters over [`Core`], split by concern: the campaign and model
//! services, the worker and rig sessions (one skeleton, [`session`]), the
//! startup that resumes from the store, and [`serve`]. Handlers are thin:
//! unpack, call the coordinator, wrap. One committer task persists commits
//! in the order the core produced them.

mod bootstrap;
mod campaigns;
mod incoming;
mod limits;
mod models;
mod rigs;
mod session;
mod startup;
mod views;
mod workers;

use crate::core::Core;
use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, broadcast, mpsc, oneshot};
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::Status;
use twintune_proto::{ServiceError, pb};
use twintune_store::{Commit, Store};

pub use bootstrap::{Companion, Leadership, ServeOptions, Slot, serve};
pub use incoming::ListenerLimits;
pub use limits::Limits;

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// Everything the handlers share. The core sits behind a std Mutex: nothing
/// async happens while it is held, and commits are queued while holding it so
/// the committer sees them in the order they were made.
pub struct Coordinator<S: Store> {
    core: Mutex<Core>,
    store: S,
    /// To the committer, in order; a sender, where given, is told once the
    /// commit (and so every one before it) is in the store.
    commits: mpsc::UnboundedSender<(Commit, Option<oneshot::Sender<()>>)>,
    /// Commits queued and not yet persisted, for the drain.
    unpersisted: Arc<AtomicU64>,
    /// Per campaign, commits queued and not yet persisted; and campaigns
    /// with a commit that never will be (dropped after a halt): what a
    /// drain that cannot finish names.
    pending: Mutex<Pending>,
    /// Unix ms of the first failed commit since the last one that landed;
    /// 0 while the store takes commits.
    store_failing_since_ms: Arc<AtomicU64>,
    work: Notify,
    progress: broadcast::Sender<pb::CampaignStatus>,
    next_conn: AtomicU64,
    lease: Duration,
    limits: Limits,
    stop: CancellationToken,
    /// Why this coordinator stopped serving (the store refused it for
    /// good, or lost its writes); set once.
    halted: OnceLock<String>,
    /// Cancelled on a halt or a commit refused for good: health turns
    /// NOT_SERVING.
    unhealthy: CancellationToken,
    /// Cancelled when another coordinator took the lease: this one exits.
    step_down: CancellationToken,
    pub metrics: crate::metrics::Metrics,
    /// Bumped on every change a watcher could see (status, rig messages):
    /// the dashboard's streams draw again only when it moved.
    changes: AtomicU64,
    /// Until when this coordinator's lease surely holds, by its own clock:
    /// a quarter of the lease short of what the store granted from the
    /// renewal it last sent. Hardware jobs go out only before it, so a
    /// coordinator paused past its lease wakes sending the rigs nothing,
    /// even before its next renewal tells it the lease is another's.
    lease_until: Mutex<Option<Instant>>,
    /// The store generation the lease epoch counts in (set once held).
    pub(crate) lease_generation: OnceLock<String>,
}

/// What the committer has not persisted, by campaign.
#[derive(Default)]
struct Pending {
    queued: BTreeMap<String, u64>,
    dropped: std::collections::BTreeSet<String>,
}

/// Longest a drain waits for the store to take the last commits.
pub const STORE_DRAIN_DEADLINE: Duration = Duration::from_secs(10);

/// Commits queued for the store beyond which no new batch is leased.
pub const MAX_UNPERSISTED_COMMITS: u64 = 1024;

/// Why encoding a job cannot fail: its reference came in over the wire (a
/// CSV file arrives read into its values), so it goes back out.
const WIRE_REFERENCE: &str = "a campaign's reference came over the wire and goes back on it";

/// The one mapping of a store failure: the store is away, so the call may
/// succeed later (UNAVAILABLE), never a client error.
fn store_unavailable(e: twintune_store::StoreError) -> ServiceError {
    ServiceError::Unavailable(format!("state store: {e}"))
}

impl<S: Store + Clone> Coordinator<S> {
    fn core(&self) -> std::sync::MutexGuard<'_, Core> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Tells watchers (and the phase timers) about a campaign's new status.
    fn publish(&self, s: pb::CampaignStatus) {
        self.touch();
        let terminal = pb::CampaignState::try_from(s.state).is_ok_and(|st| st.is_terminal());
        self.metrics.phase(&s.campaign_id, &s.phase, terminal);
        let _ = self.progress.send(s);
    }

    fn touch(&self) {
        self.changes.fetch_add(1, Ordering::Relaxed);
    }

    /// A counter that moves whenever something a page shows may have changed.
    pub fn changes(&self) -> u64 {
        self.changes.load(Ordering::Relaxed)
    }

    /// The trial a rig runs now for campaign `id`, with its rows so far.
    pub fn running_trial(&self, id: &str) -> Option<crate::core::RunningTrial> {
        self.core().running_trial_of(id)
    }

    /// Up to `count` history entries of campaign `id` from `start`.
    pub async fn history_page(
        &self,
        id: &str,
        start: u64,
        count: usize,
    ) -> Result<Vec<twintune_store::HistoryEntry>, ServiceError> {
        self.store
            .history(id, start, count)
            .await
            .map_err(store_unavailable)
    }

    /// The Prometheus exposition of this coordinator.
    pub fn metrics_text(&self) -> String {
        let (rigs, campaigns) = {
            let core = self.core();
            let mut rigs: std::collections::BTreeMap<String, u64> = Default::default();
            for label in core.rig_state_labels() {
                // "trial 3 of 22" -> "trial": states, not progress, as labels.
                let state = label.split_whitespace().next().unwrap_or("").to_string();
                *rigs.entry(state).or_default() += 1;
            }
            let mut campaigns: std::collections::BTreeMap<String, u64> = Default::default();
            for c in core.campaigns() {
                let st = pb::CampaignState::from(c.state()).label().to_string();
                *campaigns.entry(st).or_default() += 1;
            }
            (
                rigs.into_iter().collect::<Vec<_>>(),
                campaigns.into_iter().collect::<Vec<_>>(),
            )
        };
        self.metrics.render(
            &rigs,
            &campaigns,
            self.unpersisted.load(Ordering::SeqCst),
            self.store_failing_for(),
        )
    }

    /// How long commits have been failing (zero while they land).
    fn store_failing_for(&self) -> Duration {
        match self.store_failing_since_ms.load(Ordering::SeqCst) {
            0 => Duration::ZERO,
            since => Duration::from_millis(crate::core::now_ms().saturating_sub(since)),
        }
    }

    fn queue_commit(&self, commit: Commit) {
        self.enqueue(commit, None);
    }

    /// Queues `commit` like [`Self::queue_commit`]; the receiver hears once
    /// it is in the store (an empty commit: at once). Dropped unheard when
    /// the committer is gone: the commit may never land.
    fn queue_commit_acked(&self, commit: Commit) -> oneshot::Receiver<()> {
        let (tx, rx) = oneshot::channel();
        self.enqueue(commit, Some(tx));
        rx
    }

    fn enqueue(&self, commit: Commit, ack: Option<oneshot::Sender<()>>) {
        if commit.is_empty() {
            if let Some(ack) = ack {
                let _ = ack.send(());
            }
            return;
        }
        self.unpersisted.fetch_add(1, Ordering::SeqCst);
        {
            let mut p = self.pending.lock().unwrap_or_else(|p| p.into_inner());
            for c in &commit.campaigns {
                *p.queued.entry(c.id.clone()).or_default() += 1;
            }
        }
        let _ = self.commits.send((commit, ack));
    }

    /// The committer is done with `commit`: persisted, or dropped.
    fn settled(&self, commit: &Commit, persisted: bool) {
        let mut p = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        for c in &commit.campaigns {
            if let Some(n) = p.queued.get_mut(&c.id) {
                *n -= 1;
                if *n == 0 {
                    p.queued.remove(&c.id);
                }
            }
            if !persisted {
                p.dropped.insert(c.id.clone());
            }
        }
        drop(p);
        self.unpersisted.fetch_sub(1, Ordering::SeqCst);
    }

    /// Why this coordinator no longer serves, once it has stopped.
    pub fn halted(&self) -> Option<&str> {
        self.halted.get().map(String::as_str)
    }

    /// Stops serving for good: every call UNAVAILABLE with `reason`, health
    /// NOT_SERVING, worker and rig sessions closed (an agent ESTOPs a
    /// running job when its session ends), no further write to the store.
    fn halt_with(&self, reason: String) {
        if self.halted.set(reason.clone()).is_ok() {
            tracing::error!(%reason, "coordinator stopped serving");
            self.metrics.halted();
            self.unhealthy.cancel();
            self.stop.cancel();
            self.work.notify_waiters();
        }
    }

    /// The store no longer holds what this coordinator wrote.
    fn store_lost(&self, why: &str) {
        self.halt_with(format!(
            "the state store lost writes this coordinator made ({why}); not writing on top of it: check the store, then restart the coordinator"
        ));
    }

    /// The store granted the lease on a request sent at `sent`.
    pub(crate) fn lease_granted(&self, sent: Instant, lease: Duration) {
        *self.lease_until.lock().unwrap_or_else(|p| p.into_inner()) = Some(sent + lease * 3 / 4);
    }

    /// Whether the lease surely still holds (see `lease_until`).
    pub(crate) fn lease_sure(&self) -> bool {
        self.lease_until
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some_and(|t| Instant::now() < t)
    }

    /// Renews the coordinator lease until stopped; steps down when another
    /// coordinator holds it, halts when the store lost its state. While the
    /// store is away the lease is not renewed but this coordinator goes on:
    /// its writes are fenced, so a standby that took over meanwhile makes
    /// them fail and this one step down.
    async fn keep_lease(self: Arc<Self>, l: bootstrap::Leadership) {
        loop {
            tokio::select! {
                _ = self.stop.cancelled() => return,
                _ = tokio::time::sleep(l.renew) => {}
            }
            let sent = Instant::now();
            match self.store.renew_leadership(l.lease).await {
                Ok(true) => self.lease_granted(sent, l.lease),
                Ok(false) => {
                    self.step_down("another coordinator took the lease".into());
                    return;
                }
                Err(twintune_store::StoreError::Lost(why)) => {
                    self.store_lost(&why);
                    return;
                }
                Err(e) => tracing::warn!(error = %e, "renewing the coordinator lease failed"),
            }
        }
    }

    /// Another coordinator holds the lease: stop, and let `serve` exit.
    fn step_down(&self, reason: String) {
        self.halt_with(format!("stepped down: {reason}"));
        self.step_down.cancel();
    }

    /// Runs `f` on the core and persists the change it makes (its value,
    /// the campaign and the commit), then tells watchers. The commit is
    /// queued under the same lock as it was made: a campaign's commits
    /// (each carries its whole record and counts) must reach the store in
    /// the order the core made them, or an older one (a rig trial's, made
    /// while a batch's was being applied) would overwrite a newer one.
    fn change<T>(&self, f: impl FnOnce(&mut Core) -> Option<(T, String, Commit)>) -> Option<T> {
        let (value, status) = {
            let mut core = self.core();
            let (value, cid, commit) = f(&mut core)?;
            self.queue_commit(commit);
            (value, views::status(&core, &cid))
        };
        self.after_change(status);
        Some(value)
    }

    /// [`Self::change`] for a change whose effect must wait for the store
    /// (a job for hardware): the receiver hears once it has landed.
    fn change_acked<T>(
        &self,
        f: impl FnOnce(&mut Core) -> Option<(T, String, Commit)>,
    ) -> Option<(T, oneshot::Receiver<()>)> {
        let (value, ack, status) = {
            let mut core = self.core();
            let (value, cid, commit) = f(&mut core)?;
            let ack = self.queue_commit_acked(commit);
            (value, ack, views::status(&core, &cid))
        };
        self.after_change(status);
        Some((value, ack))
    }

    fn after_change(&self, status: Option<pb::CampaignStatus>) {
        match status {
            Some(s) => self.publish(s),
            None => self.touch(),
        }
        self.work.notify_waiters();
    }

    /// Stops leasing, waits for the leased batches to come back (at most one
    /// lease period) and for every commit to be persisted (at most
    /// [`STORE_DRAIN_DEADLINE`]). An error names the campaigns whose
    /// progress is not in the store.
    pub async fn drain(&self) -> Result<(), String> {
        self.core().start_draining();
        let deadline = Instant::now() + self.lease;
        while self.core().leased() > 0 && Instant::now() < deadline && self.halted().is_none() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let deadline = Instant::now() + STORE_DRAIN_DEADLINE;
        while self.unpersisted.load(Ordering::SeqCst) > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let p = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        let mut lost: std::collections::BTreeSet<&str> =
            p.dropped.iter().map(String::as_str).collect();
        lost.extend(p.queued.keys().map(String::as_str));
        if lost.is_empty() {
            return Ok(());
        }
        let n = self.unpersisted.load(Ordering::SeqCst);
        let why = match self.halted() {
            Some(h) => h.to_string(),
            None => format!(
                "the state store took no commit for {} s",
                STORE_DRAIN_DEADLINE.as_secs()
            ),
        };
        Err(format!(
            "not persisted: the latest progress of campaign(s) {} ({n} commit(s) still queued); {why}",
            lost.into_iter().collect::<Vec<_>>().join(", ")
        ))
    }
}

/// The gRPC face: a cheap handle over the coordinator once this process
/// holds the lease. Until then (a standby) and after a halt, every call is
/// UNAVAILABLE, so clients move on to the coordinator that serves.
pub struct Handle<S: Store>(Arc<OnceLock<Arc<Coordinator<S>>>>);

impl<S: Store> Clone for Handle<S> {
    fn clone(&self) -> Self {
        Handle(self.0.clone())
    }
}

impl<S: Store + Clone> Handle<S> {
    fn c(&self) -> Result<&Arc<Coordinator<S>>, Status> {
        let Some(c) = self.0.get() else {
            return Err(Status::unavailable(
                "standby: another coordinator holds the lease",
            ));
        };
        match c.halted() {
            Some(why) => Err(Status::unavailable(format!(
                "coordinator stopped serving: {why}"
            ))),
            None => Ok(c),
        }
    }
}

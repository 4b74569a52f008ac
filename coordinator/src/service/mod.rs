//! gRPC adapters over [`Core`], split by concern: the campaign and model
//! services, the worker and rig sessions (one skeleton, [`session`]), the
//! startup that resumes from the store, and [`serve`]. Handlers are thin:
//! unpack, call the coordinator, wrap. One committer task persists commits
//! in the order the core produced them.

mod bootstrap;
mod campaigns;
mod limits;
mod models;
mod rigs;
mod session;
mod startup;
mod workers;

use crate::core::Core;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, broadcast, mpsc, oneshot};
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::Status;
use twintune_proto::{ServiceError, pb};
use twintune_store::{Commit, Store};

pub use bootstrap::{ServeOptions, serve};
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
    /// Unix ms of the first failed commit since the last one that landed;
    /// 0 while the store takes commits.
    store_failing_since_ms: Arc<AtomicU64>,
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
        let terminal = pb::CampaignState::try_from(s.state).is_ok_and(|st| st.is_terminal());
        self.metrics.phase(&s.campaign_id, &s.phase, terminal);
        let _ = self.progress.send(s);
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
        let _ = self.commits.send((commit, ack));
    }

    /// Persists a phase change and tells watchers.
    fn changed(&self, cid: &str, commit: Commit) {
        let status = {
            let core = self.core();
            self.queue_commit(commit);
            core.status(cid)
        };
        self.after_change(status);
    }

    /// [`Self::changed`] for a change whose effect must wait for the store
    /// (a job for hardware): the receiver hears once it has landed.
    fn changed_acked(&self, cid: &str, commit: Commit) -> oneshot::Receiver<()> {
        let (status, ack) = {
            let core = self.core();
            let ack = self.queue_commit_acked(commit);
            (core.status(cid), ack)
        };
        self.after_change(status);
        ack
    }

    fn after_change(&self, status: Option<pb::CampaignStatus>) {
        if let Some(s) = status {
            self.publish(s);
        }
        self.work.notify_waiters();
    }

    /// Stops leasing, waits for the leased batches to come back (at most one
    /// lease period) and for every commit to be persisted.
    pub async fn drain(&self) {
        self.core().start_draining();
        let deadline = Instant::now() + self.lease;
        while self.core().leased() > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        while self.unpersisted.load(Ordering::SeqCst) > 0 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

/// The gRPC face; a cheap handle over the shared coordinator.
pub struct Handle<S: Store>(Arc<Coordinator<S>>);

impl<S: Store> Clone for Handle<S> {
    fn clone(&self) -> Self {
        Handle(self.0.clone())
    }
}

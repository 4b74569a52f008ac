//! Startup: every running campaign loaded from the store (a trial left
//! running by a crashed coordinator stored as aborted), then the committer
//! that persists commits in order.

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::{Notify, broadcast, mpsc, oneshot};
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use twintune_campaign::CampaignSpec;
use twintune_optim::Optimizer;
use twintune_store::{ArtifactKind, CampaignState, Commit, Store};

use super::{Coordinator, Limits, views};
use crate::core::{Campaign, Core, Phase};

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
            if let Some(commit) = crate::core::recover(&mut c) {
                tracing::warn!(campaign = %rec.id, "a rig trial was running when the last coordinator stopped; stored as aborted");
                recovered.push(commit);
            }
            if let Some(run) = c.rig_mut()
                && (run.phase() == Phase::Train || run.needs_dataset())
            {
                let id = run.training_dataset_id().to_string();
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
            if let Some(run) = c.rig_mut()
                && run.phase() == Phase::Collect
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
            core.add_crystal_model(m);
        }
        for commit in &recovered {
            store.commit(commit).await?;
        }
        let (tx, mut rx) = mpsc::unbounded_channel::<(Commit, Option<oneshot::Sender<()>>)>();
        let unpersisted = Arc::new(AtomicU64::new(0));
        let failing_since = Arc::new(AtomicU64::new(0));
        let (progress, _) = broadcast::channel(1024);
        let me = Arc::new(Coordinator {
            core: Mutex::new(core),
            store: store.clone(),
            commits: tx,
            unpersisted,
            pending: Default::default(),
            store_failing_since_ms: failing_since.clone(),
            work: Notify::new(),
            progress,
            next_conn: AtomicU64::new(1),
            lease,
            limits,
            stop: CancellationToken::new(),
            halted: Default::default(),
            unhealthy: CancellationToken::new(),
            step_down: CancellationToken::new(),
            metrics: crate::metrics::Metrics::default(),
            changes: AtomicU64::new(0),
            lease_until: Default::default(),
            lease_generation: Default::default(),
        });
        // Weak: the committer must not keep the coordinator (and so its own
        // channel) alive.
        let coord = Arc::downgrade(&me);
        tokio::spawn(async move {
            while let Some((commit, ack)) = rx.recv().await {
                let Some(me) = coord.upgrade() else { break };
                // A halted coordinator writes nothing more: what it would
                // write rests on state the store no longer agrees with.
                if me.halted().is_some() {
                    me.settled(&commit, false);
                    continue;
                }
                let span = Self::state_write_span(&coord, &commit);
                let landed = async {
                    // Retried until it lands or is refused for good: commits
                    // are absolute and idempotent, and dropping one would
                    // lose applied results.
                    let mut backoff = twintune_security::Backoff::new(
                        Duration::from_millis(20),
                        Duration::from_secs(2),
                    );
                    loop {
                        match store.commit(&commit).await {
                            Ok(()) => return Ok(()),
                            Err(e) if e.is_permanent() => return Err(e),
                            Err(e) => {
                                let _ = failing_since.compare_exchange(
                                    0,
                                    crate::core::now_ms().max(1),
                                    Ordering::SeqCst,
                                    Ordering::SeqCst,
                                );
                                tracing::warn!(error = %e, "persisting commit failed, retrying");
                                tokio::time::sleep(backoff.next_delay()).await;
                            }
                        }
                    }
                }
                .instrument(span)
                .await;
                match landed {
                    Ok(()) => {
                        if failing_since.swap(0, Ordering::SeqCst) != 0 {
                            tracing::info!("the state store takes commits again");
                        }
                        me.settled(&commit, true);
                        if let Some(ack) = ack {
                            let _ = ack.send(());
                            // the session waiting on it sends its job on its next wake
                            me.work.notify_waiters();
                        }
                    }
                    Err(e) => {
                        me.settled(&commit, false);
                        me.refused(&commit, e);
                    }
                }
            }
        });
        Ok(me)
    }

    /// The store refused `commit` for good: nothing of it will land. Fenced
    /// or lost state: this coordinator stops serving rather than carry on
    /// over a hole. Any other refusal (a permission the store's ACL lacks)
    /// fails the campaigns it was for, with the store's reason, and turns
    /// health NOT_SERVING; the queue goes on with the next commit, and the
    /// failed campaigns stay readable.
    fn refused(&self, commit: &Commit, e: twintune_store::StoreError) {
        use twintune_store::StoreError;
        self.metrics.commit_refused();
        match e {
            StoreError::Fenced(why) => {
                self.step_down(format!("the state store refused a commit: {why}"))
            }
            StoreError::Lost(why) => self.store_lost(&why),
            e => {
                let reason = format!("the state store refused a commit for good: {e}");
                let statuses: Vec<_> = {
                    let mut core = self.core();
                    commit
                        .campaigns
                        .iter()
                        .filter_map(|c| {
                            core.fail(&c.id, reason.clone());
                            views::status(&core, &c.id)
                        })
                        .collect()
                };
                tracing::error!(%reason, "a commit was refused for good; its campaigns failed");
                self.unhealthy.cancel();
                for s in statuses {
                    self.publish(s);
                }
                self.work.notify_waiters();
            }
        }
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
                        .campaign(&first.id)
                        .map(|c| c.trace_context().clone().into_iter().collect())
                })
                .unwrap_or_default(),
        };
        twintune_telemetry::set_parent_from(&span, &carrier);
        span
    }
}

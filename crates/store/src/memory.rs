//! In-memory [`Store`] for the single-process `twintune tune` and for tests.

use crate::*;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

#[derive(Default)]
struct Campaign {
    record: Option<CampaignRecord>,
    optimizers: Vec<String>,
    applied: u64,
    failed: u64,
    history: Vec<HistoryEntry>,
    trials: std::collections::BTreeMap<u64, TrialRecord>,
    samples: std::collections::BTreeMap<u64, Vec<CollectedSample>>,
}

#[derive(Default)]
struct Inner {
    rigs: std::collections::BTreeMap<String, RigInfo>,
    crystal_models: std::collections::BTreeMap<String, CrystalModel>,
    campaigns: HashMap<String, Campaign>,
    artifacts: HashMap<(ArtifactKind, String), (ArtifactInfo, Vec<u8>)>,
    workers: HashMap<String, (WorkerInfo, Instant)>,
}

/// A std Mutex, not a tokio one: nothing async happens while it is held, and
/// holding it for the whole of a commit is what makes the commit atomic.
/// Clones share one state, as clients of one Redis would.
#[derive(Default, Clone)]
pub struct MemoryStore {
    inner: std::sync::Arc<Mutex<Inner>>,
}

impl MemoryStore {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Store for MemoryStore {
    async fn create_campaign(
        &self,
        record: &CampaignRecord,
        optimizers: &[String],
    ) -> StoreResult<()> {
        let mut g = self.lock();
        if g.campaigns.contains_key(&record.id) {
            return Err(StoreError::CampaignExists(record.id.clone()));
        }
        g.campaigns.insert(
            record.id.clone(),
            Campaign {
                record: Some(record.clone()),
                optimizers: optimizers.to_vec(),
                ..Campaign::default()
            },
        );
        Ok(())
    }

    async fn campaign(&self, id: &str) -> StoreResult<Option<CampaignRecord>> {
        Ok(self.lock().campaigns.get(id).and_then(|c| c.record.clone()))
    }

    async fn campaigns(&self) -> StoreResult<Vec<CampaignRecord>> {
        let mut all: Vec<CampaignRecord> = self
            .lock()
            .campaigns
            .values()
            .filter_map(|c| c.record.clone())
            .collect();
        all.sort_by(|a, b| (a.created_unix_ms, &a.id).cmp(&(b.created_unix_ms, &b.id)));
        Ok(all)
    }

    async fn campaign_snapshot(&self, id: &str) -> StoreResult<Option<CampaignSnapshot>> {
        let g = self.lock();
        Ok(g.campaigns.get(id).and_then(|c| {
            c.record.clone().map(|record| CampaignSnapshot {
                record,
                optimizers: c.optimizers.clone(),
                applied: c.applied,
                failed: c.failed,
            })
        }))
    }

    async fn commit(&self, commit: &Commit) -> StoreResult<()> {
        let mut g = self.lock();
        // Check first, then apply: a commit is all or nothing.
        for c in &commit.campaigns {
            let Some(stored) = g.campaigns.get(&c.id) else {
                return Err(StoreError::CampaignNotFound(c.id.clone()));
            };
            if let Some((idx, _)) = c
                .optimizers
                .iter()
                .find(|(i, _)| *i >= stored.optimizers.len())
            {
                return Err(StoreError::Corrupt(format!(
                    "campaign {} has no optimizer {idx}",
                    c.id
                )));
            }
        }
        for (info, data) in &commit.artifacts {
            g.artifacts
                .entry((info.kind, info.id.clone()))
                .or_insert_with(|| (info.clone(), data.clone()));
        }
        for m in &commit.crystal_models {
            g.crystal_models.insert(m.crystal.clone(), m.clone());
        }
        for c in &commit.campaigns {
            let stored = g.campaigns.get_mut(&c.id).expect("checked above");
            if let Some(r) = &c.record {
                stored.record = Some(r.clone());
            }
            for (i, s) in &c.optimizers {
                stored.optimizers[*i] = s.clone();
            }
            stored.applied = c.applied;
            stored.failed = c.failed;
            stored.history.extend(c.history.iter().cloned());
            for t in &c.trials {
                stored.trials.insert(t.index, t.clone());
            }
            for chunk in &c.samples {
                stored.samples.insert(chunk.start, chunk.samples.clone());
            }
            if c.drop_samples {
                stored.samples.clear();
            }
        }
        Ok(())
    }

    async fn samples(&self, campaign: &str) -> StoreResult<Vec<CollectedSample>> {
        let chunks = self
            .lock()
            .campaigns
            .get(campaign)
            .map(|c| {
                c.samples
                    .iter()
                    .map(|(&start, samples)| SampleChunk {
                        start,
                        samples: samples.clone(),
                    })
                    .collect()
            })
            .unwrap_or_default();
        Ok(crate::contiguous(chunks))
    }

    async fn trials(&self, campaign: &str) -> StoreResult<Vec<TrialRecord>> {
        Ok(self
            .lock()
            .campaigns
            .get(campaign)
            .map(|c| c.trials.values().cloned().collect())
            .unwrap_or_default())
    }

    async fn put_rig(&self, info: &RigInfo) -> StoreResult<()> {
        self.lock().rigs.insert(info.id.clone(), info.clone());
        Ok(())
    }

    async fn rigs(&self) -> StoreResult<Vec<RigInfo>> {
        Ok(self.lock().rigs.values().cloned().collect())
    }

    async fn put_crystal_model(&self, model: &CrystalModel) -> StoreResult<()> {
        self.lock()
            .crystal_models
            .insert(model.crystal.clone(), model.clone());
        Ok(())
    }

    async fn crystal_models(&self) -> StoreResult<Vec<CrystalModel>> {
        Ok(self.lock().crystal_models.values().cloned().collect())
    }

    /// One process, one coordinator: the lease is always this one's.
    async fn acquire_leadership(
        &self,
        _owner: &str,
        _ttl: Duration,
    ) -> StoreResult<Option<Leadership>> {
        Ok(Some(Leadership {
            epoch: 1,
            generation: "memory".into(),
            writes: 0,
        }))
    }

    async fn renew_leadership(&self, _ttl: Duration) -> StoreResult<bool> {
        Ok(true)
    }

    async fn history(&self, id: &str, start: u64, count: usize) -> StoreResult<Vec<HistoryEntry>> {
        let g = self.lock();
        Ok(g.campaigns
            .get(id)
            .map(|c| {
                c.history
                    .iter()
                    .skip(start as usize)
                    .take(count)
                    .cloned()
                    .collect()
            })
            .unwrap_or_default())
    }

    async fn history_len(&self, id: &str) -> StoreResult<u64> {
        Ok(self
            .lock()
            .campaigns
            .get(id)
            .map(|c| c.history.len() as u64)
            .unwrap_or(0))
    }

    async fn put_artifact(&self, info: &ArtifactInfo, data: &[u8]) -> StoreResult<()> {
        self.lock()
            .artifacts
            .entry((info.kind, info.id.clone()))
            .or_insert_with(|| (info.clone(), data.to_vec()));
        Ok(())
    }

    async fn artifact(
        &self,
        kind: ArtifactKind,
        id: &str,
    ) -> StoreResult<Option<(ArtifactInfo, Vec<u8>)>> {
        Ok(self.lock().artifacts.get(&(kind, id.to_string())).cloned())
    }

    async fn artifacts(&self, kind: ArtifactKind) -> StoreResult<Vec<ArtifactInfo>> {
        let mut v: Vec<ArtifactInfo> = self
            .lock()
            .artifacts
            .values()
            .filter(|(i, _)| i.kind == kind)
            .map(|(i, _)| i.clone())
            .collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(v)
    }

    async fn register_worker(&self, info: &WorkerInfo, ttl: Duration) -> StoreResult<()> {
        self.lock()
            .workers
            .insert(info.id.clone(), (info.clone(), Instant::now() + ttl));
        Ok(())
    }

    async fn workers(&self) -> StoreResult<Vec<WorkerInfo>> {
        let now = Instant::now();
        let mut g = self.lock();
        g.workers.retain(|_, (_, until)| *until > now);
        let mut v: Vec<WorkerInfo> = g.workers.values().map(|(w, _)| w.clone()).collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract;

    #[tokio::test]
    async fn commit_applies_states_count_and_history_together() {
        contract::commit_applies_states_count_and_history_together(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn create_twice_is_refused_and_list_is_ordered() {
        contract::create_twice_is_refused_and_list_is_ordered(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn artifacts_round_trip_by_kind() {
        contract::artifacts_round_trip_by_kind(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn trials_rigs_and_crystal_models_round_trip() {
        contract::trials_rigs_and_crystal_models_round_trip(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn samples_load_in_order_and_replays_add_nothing() {
        contract::samples_load_in_order_and_replays_add_nothing(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn workers_expire_after_ttl() {
        contract::workers_expire_after_ttl(&MemoryStore::new()).await;
    }

    #[tokio::test]
    async fn commit_to_unknown_campaign_changes_nothing() {
        let s = MemoryStore::new();
        s.create_campaign(&contract::record("c1", 1), &["{}".into()])
            .await
            .unwrap();
        let commit = Commit {
            campaigns: vec![
                CampaignCommit {
                    id: "c1".into(),
                    record: None,
                    optimizers: vec![],
                    applied: 5,
                    failed: 0,
                    history: vec![contract::entry(0, 1.0)],
                    trials: vec![],
                    samples: vec![],
                    drop_samples: false,
                },
                CampaignCommit {
                    id: "nope".into(),
                    record: None,
                    optimizers: vec![],
                    applied: 1,
                    failed: 0,
                    history: vec![],
                    trials: vec![],
                    samples: vec![],
                    drop_samples: false,
                },
            ],
            ..Default::default()
        };
        assert!(matches!(
            s.commit(&commit).await,
            Err(StoreError::CampaignNotFound(_))
        ));
        assert_eq!(s.campaign_snapshot("c1").await.unwrap().unwrap().applied, 0);
        assert_eq!(s.history_len("c1").await.unwrap(), 0);
    }
}

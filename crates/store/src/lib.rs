//! The cluster's shared state: campaigns, optimiser states, evaluation
//! history, artifacts (models, datasets) and the worker registry.
//!
//! [`Store`] is the one interface; [`RedisStore`] backs the cluster and
//! [`MemoryStore`] the single-process `twintune tune`. The store knows nothing
//! of optimisers or gRPC: specs and optimiser states are opaque JSON to it.

mod memory;
mod redis_store;
mod types;

pub use memory::MemoryStore;
pub use redis_store::{DEFAULT_PREFIX, RedisStore};
pub use types::*;

use std::future::Future;
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("redis: {0}")]
    Redis(#[from] redis::RedisError),
    #[error("decoding {what}: {source}")]
    Decode {
        what: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("campaign {0} already exists")]
    CampaignExists(String),
    #[error("campaign {0} not found")]
    CampaignNotFound(String),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// Another coordinator took the lease: this one's writes are refused.
    #[error("fenced: another coordinator holds the lease ({0})")]
    Fenced(String),
    /// The store no longer holds what this coordinator wrote: restarted
    /// empty, or restored from an older snapshot.
    #[error("the state store lost writes: {0}")]
    Lost(String),
}

impl StoreError {
    /// Whether retrying cannot help: the store refuses this client for good
    /// (an ACL without the command, a key of the wrong type), or it is
    /// fenced out, or the store lost state. Anything else (connection lost,
    /// timeouts, a loading or busy server) may pass on a retry.
    pub fn is_permanent(&self) -> bool {
        match self {
            StoreError::Fenced(_) | StoreError::Lost(_) => true,
            StoreError::Redis(e) => matches!(
                e.code(),
                Some("NOPERM" | "WRONGTYPE" | "NOAUTH" | "WRONGPASS")
            ),
            _ => false,
        }
    }
}

/// This coordinator's hold on the store: the epoch it took the lease at and
/// the store generation it found (or started). Writes carry both, so a
/// coordinator whose lease another one took, or a store that came back
/// without this coordinator's writes, refuses them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Leadership {
    pub epoch: u64,
    pub generation: String,
    /// The store's write count when the lease was taken.
    pub writes: u64,
}

pub type StoreResult<T> = Result<T, StoreError>;

/// Every operation the coordinator needs from its state store. Each method is
/// atomic on its own; [`Store::commit`] is the one that applies a whole batch of
/// results (optimiser states, applied count, history) at once, so a crash
/// never leaves a result half applied.
pub trait Store: Send + Sync + 'static {
    /// Stores a new campaign with its initial optimiser states.
    fn create_campaign(
        &self,
        record: &CampaignRecord,
        optimizers: &[String],
    ) -> impl Future<Output = StoreResult<()>> + Send;

    fn campaign(
        &self,
        id: &str,
    ) -> impl Future<Output = StoreResult<Option<CampaignRecord>>> + Send;

    /// All campaigns, oldest first.
    fn campaigns(&self) -> impl Future<Output = StoreResult<Vec<CampaignRecord>>> + Send;

    /// A campaign with everything needed to resume it.
    fn campaign_snapshot(
        &self,
        id: &str,
    ) -> impl Future<Output = StoreResult<Option<CampaignSnapshot>>> + Send;

    /// Applies every part of `commit` atomically (one MULTI/EXEC on Redis).
    fn commit(&self, commit: &Commit) -> impl Future<Output = StoreResult<()>> + Send;

    /// History entries of a campaign in order, starting at entry `start`.
    fn history(
        &self,
        id: &str,
        start: u64,
        count: usize,
    ) -> impl Future<Output = StoreResult<Vec<HistoryEntry>>> + Send;

    fn history_len(&self, id: &str) -> impl Future<Output = StoreResult<u64>> + Send;

    /// Stores an artifact under its content id; storing the same id twice keeps one copy.
    fn put_artifact(
        &self,
        info: &ArtifactInfo,
        data: &[u8],
    ) -> impl Future<Output = StoreResult<()>> + Send;

    fn artifact(
        &self,
        kind: ArtifactKind,
        id: &str,
    ) -> impl Future<Output = StoreResult<Option<(ArtifactInfo, Vec<u8>)>>> + Send;

    fn artifacts(
        &self,
        kind: ArtifactKind,
    ) -> impl Future<Output = StoreResult<Vec<ArtifactInfo>>> + Send;

    /// Registers (or refreshes) a worker; it disappears `ttl` after the last refresh.
    fn register_worker(
        &self,
        info: &WorkerInfo,
        ttl: Duration,
    ) -> impl Future<Output = StoreResult<()>> + Send;

    fn workers(&self) -> impl Future<Output = StoreResult<Vec<WorkerInfo>>> + Send;

    /// A campaign's rig trials by index.
    fn trials(&self, campaign: &str) -> impl Future<Output = StoreResult<Vec<TrialRecord>>> + Send;

    /// The samples a campaign's collection has stored so far, in order: the
    /// chunks from the first one on for as long as they follow each other.
    fn samples(
        &self,
        campaign: &str,
    ) -> impl Future<Output = StoreResult<Vec<CollectedSample>>> + Send;

    /// Records a rig's registration (kept without expiry).
    fn put_rig(&self, info: &RigInfo) -> impl Future<Output = StoreResult<()>> + Send;

    fn rigs(&self) -> impl Future<Output = StoreResult<Vec<RigInfo>>> + Send;

    /// Makes `model` the crystal's current model.
    fn put_crystal_model(
        &self,
        model: &CrystalModel,
    ) -> impl Future<Output = StoreResult<()>> + Send;

    fn crystal_models(&self) -> impl Future<Output = StoreResult<Vec<CrystalModel>>> + Send;

    /// Takes the coordinator lease for `ttl` if nobody holds it (`None`
    /// when another owner does). From then on this handle's writes (and its
    /// clones') are fenced: refused once another coordinator takes over or
    /// the store loses what was written.
    fn acquire_leadership(
        &self,
        owner: &str,
        ttl: Duration,
    ) -> impl Future<Output = StoreResult<Option<Leadership>>> + Send;

    /// Extends the lease taken by [`Store::acquire_leadership`]; `false`
    /// when another coordinator holds it now.
    fn renew_leadership(&self, ttl: Duration) -> impl Future<Output = StoreResult<bool>> + Send;
}

/// Chunks in any order (replays included) to the samples they hold from
/// index 0 on, up to the first gap.
pub(crate) fn contiguous(mut chunks: Vec<SampleChunk>) -> Vec<CollectedSample> {
    chunks.sort_by_key(|c| c.start);
    let mut out: Vec<CollectedSample> = Vec::new();
    for c in chunks {
        let have = out.len() as u64;
        if c.start > have {
            break;
        }
        let skip = (have - c.start) as usize;
        out.extend(c.samples.iter().skip(skip).copied());
    }
    out
}

pub(crate) fn decode<T: serde::de::DeserializeOwned>(what: &str, text: &str) -> StoreResult<T> {
    serde_json::from_str(text).map_err(|source| StoreError::Decode {
        what: what.to_string(),
        source,
    })
}

pub(crate) fn encode<T: serde::Serialize>(value: &T) -> String {
    // Serialising plain data structs with string keys cannot fail.
    serde_json::to_string(value).expect("store records serialise to json")
}

#[cfg(test)]
pub(crate) mod contract {
    //! Behaviour every [`Store`] implementation must show; run against the
    //! memory store here and against a real redis-server in `redis_store`.
    use super::*;
    use std::collections::BTreeMap;

    pub fn record(id: &str, created: u64) -> CampaignRecord {
        CampaignRecord {
            id: id.to_string(),
            name: format!("campaign {id}"),
            state: CampaignState::Running,
            spec: serde_json::json!({"iterations": 100}),
            budget: 10,
            created_unix_ms: created,
            updated_unix_ms: created,
            message: String::new(),
            trace_context: BTreeMap::new(),
            rig: None,
        }
    }

    pub fn entry(n: u64, cost: f64) -> HistoryEntry {
        HistoryEntry {
            evaluation: n,
            optimizer: "chain-0".into(),
            cost,
            best_cost: cost,
            params: vec![1.0, 2.0],
            failed: false,
            violation: 0.0,
            event_ratio: 0.05,
            plateau_end_error_um: 0.25,
            pruned: n % 3 == 1,
        }
    }

    fn sample(i: u64) -> CollectedSample {
        CollectedSample {
            voltage_v: i as f64,
            position_um: 0.5 * i as f64,
            t_ms: 3000 * i,
        }
    }

    fn chunk(start: u64, len: u64) -> SampleChunk {
        SampleChunk {
            start,
            samples: (start..start + len).map(sample).collect(),
        }
    }

    pub async fn samples_load_in_order_and_replays_add_nothing(s: &impl Store) {
        s.create_campaign(&record("c1", 1), &[]).await.unwrap();
        let with = |chunks: Vec<SampleChunk>| Commit {
            campaigns: vec![CampaignCommit {
                id: "c1".into(),
                samples: chunks,
                ..Default::default()
            }],
            ..Default::default()
        };
        assert!(s.samples("c1").await.unwrap().is_empty());
        s.commit(&with(vec![chunk(0, 50), chunk(50, 50)]))
            .await
            .unwrap();
        s.commit(&with(vec![chunk(100, 7)])).await.unwrap();
        // a replayed commit (the committer retries after an outage)
        s.commit(&with(vec![chunk(50, 50)])).await.unwrap();
        let got = s.samples("c1").await.unwrap();
        assert_eq!(got, (0..107).map(sample).collect::<Vec<_>>());
        // a chunk past a gap is not part of the collection
        s.commit(&with(vec![chunk(200, 5)])).await.unwrap();
        assert_eq!(s.samples("c1").await.unwrap().len(), 107);
        assert!(s.samples("unknown").await.unwrap().is_empty());
        // the collection ends: its samples go with the commit that stores
        // the dataset, and a replay of that commit deletes nothing more
        let end = Commit {
            campaigns: vec![CampaignCommit {
                id: "c1".into(),
                drop_samples: true,
                ..Default::default()
            }],
            ..Default::default()
        };
        s.commit(&end).await.unwrap();
        assert!(s.samples("c1").await.unwrap().is_empty());
        s.commit(&end).await.unwrap();
        assert!(s.samples("c1").await.unwrap().is_empty());
    }

    pub async fn commit_applies_states_count_and_history_together(s: &impl Store) {
        s.create_campaign(&record("c1", 1), &["{\"a\":0}".into(), "{\"b\":0}".into()])
            .await
            .unwrap();
        let mut done = record("c1", 1);
        done.state = CampaignState::Done;
        let commit = Commit {
            campaigns: vec![CampaignCommit {
                id: "c1".into(),
                record: Some(done.clone()),
                optimizers: vec![(1, "{\"b\":1}".into())],
                applied: 2,
                failed: 0,
                history: vec![entry(0, 5.0), entry(1, 4.0)],
                trials: vec![],
                samples: vec![],
                drop_samples: false,
            }],
            ..Default::default()
        };
        s.commit(&commit).await.unwrap();
        let snap = s.campaign_snapshot("c1").await.unwrap().unwrap();
        assert_eq!(snap.record.state, CampaignState::Done);
        assert_eq!(
            snap.optimizers,
            vec!["{\"a\":0}".to_string(), "{\"b\":1}".to_string()]
        );
        assert_eq!(snap.applied, 2);
        assert_eq!(s.history_len("c1").await.unwrap(), 2);
        let h = s.history("c1", 1, 10).await.unwrap();
        assert_eq!(h, vec![entry(1, 4.0)]);
    }

    pub async fn create_twice_is_refused_and_list_is_ordered(s: &impl Store) {
        s.create_campaign(&record("b", 20), &[]).await.unwrap();
        s.create_campaign(&record("a", 10), &[]).await.unwrap();
        let err = s.create_campaign(&record("a", 30), &[]).await.unwrap_err();
        assert!(
            matches!(err, StoreError::CampaignExists(ref id) if id == "a"),
            "{err}"
        );
        let ids: Vec<String> = s
            .campaigns()
            .await
            .unwrap()
            .into_iter()
            .map(|r| r.id)
            .collect();
        assert_eq!(ids, vec!["a".to_string(), "b".to_string()]);
        assert!(s.campaign("missing").await.unwrap().is_none());
        assert!(s.campaign_snapshot("missing").await.unwrap().is_none());
    }

    pub async fn artifacts_round_trip_by_kind(s: &impl Store) {
        let info = ArtifactInfo {
            kind: ArtifactKind::Model,
            id: "abc123".into(),
            size: 3,
            name: "m.bin".into(),
            created_unix_ms: 7,
            labels: BTreeMap::from([("crystal".to_string(), "b".to_string())]),
        };
        s.put_artifact(&info, &[1, 2, 3]).await.unwrap();
        let (got, data) = s
            .artifact(ArtifactKind::Model, "abc123")
            .await
            .unwrap()
            .unwrap();
        assert_eq!(got, info);
        assert_eq!(data, vec![1, 2, 3]);
        assert!(
            s.artifact(ArtifactKind::Dataset, "abc123")
                .await
                .unwrap()
                .is_none()
        );
        assert_eq!(s.artifacts(ArtifactKind::Model).await.unwrap(), vec![info]);
        assert!(s.artifacts(ArtifactKind::Dataset).await.unwrap().is_empty());
    }

    pub async fn trials_rigs_and_crystal_models_round_trip(s: &impl Store) {
        s.create_campaign(&record("c1", 1), &["{}".into()])
            .await
            .unwrap();
        let trial = |index: u64, state: TrialState| TrialRecord {
            index,
            phase: "refine".into(),
            rig_id: "rig-a".into(),
            params: vec![1.0, 2.0],
            state,
            cost: Some(3.0),
            metrics: Some(serde_json::json!({"events": 4})),
            message: String::new(),
            started_unix_ms: 1,
            finished_unix_ms: 2,
            trace: vec![TraceRow {
                r_um: 40.0,
                y_um: 39.5,
                u_volts: 0.0,
                event: false,
            }],
        };
        let commit = |t: TrialRecord| Commit {
            campaigns: vec![CampaignCommit {
                id: "c1".into(),
                trials: vec![t],
                ..CampaignCommit::default()
            }],
            ..Default::default()
        };
        s.commit(&commit(trial(1, TrialState::Done))).await.unwrap();
        s.commit(&commit(trial(0, TrialState::Running)))
            .await
            .unwrap();
        // Rewriting a trial by index replaces it.
        s.commit(&commit(trial(0, TrialState::Aborted)))
            .await
            .unwrap();
        let got = s.trials("c1").await.unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].index, 0);
        assert_eq!(got[0].state, TrialState::Aborted);
        assert_eq!(got[1], trial(1, TrialState::Done));
        assert!(s.trials("missing").await.unwrap().is_empty());

        let rig = RigInfo {
            id: "rig-a".into(),
            device_id: "dev".into(),
            firmware: "1".into(),
            crystal: "xtal".into(),
            vmax_volts: 400.0,
            min_interval_ms: 500,
            max_pulses_per_trial: 2000,
            iteration_ms: 3000,
            last_seen_unix_ms: 5,
        };
        s.put_rig(&rig).await.unwrap();
        s.put_rig(&RigInfo {
            last_seen_unix_ms: 9,
            ..rig.clone()
        })
        .await
        .unwrap();
        let rigs = s.rigs().await.unwrap();
        assert_eq!(rigs.len(), 1);
        assert_eq!(rigs[0].last_seen_unix_ms, 9);

        let m = CrystalModel {
            crystal: "xtal".into(),
            model_id: "m1".into(),
            dataset_id: "d1".into(),
            rig_id: "rig-a".into(),
            trained_unix_ms: 10,
            teacher_forced_error_pct: 0.5,
            free_run_error_pct: 1.5,
            drift: None,
        };
        s.put_crystal_model(&m).await.unwrap();
        s.put_crystal_model(&CrystalModel {
            model_id: "m2".into(),
            ..m.clone()
        })
        .await
        .unwrap();
        let models = s.crystal_models().await.unwrap();
        assert_eq!(models.len(), 1);
        assert_eq!(models[0].model_id, "m2");
    }

    pub async fn workers_expire_after_ttl(s: &impl Store) {
        let w = WorkerInfo {
            id: "w1".into(),
            hostname: "h".into(),
            threads: 2,
            registered_unix_ms: 1,
        };
        s.register_worker(&w, Duration::from_millis(150))
            .await
            .unwrap();
        assert_eq!(s.workers().await.unwrap(), vec![w]);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(s.workers().await.unwrap().is_empty());
    }
}

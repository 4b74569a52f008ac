use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
// The campaign's own records, kept here as they are; the wire converts the
// same types (twintune-proto), so store and wire never need each other.
pub use twintune_campaign::{ArtifactInfo, ArtifactKind, CampaignState, CollectedSample};

/// A campaign as stored: its spec (opaque JSON, owned by the coordinator) and
/// its lifecycle. Counts live beside it ([`CampaignSnapshot::applied`]) so a
/// result commit does not rewrite the record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CampaignRecord {
    pub id: String,
    pub name: String,
    pub state: CampaignState,
    pub spec: serde_json::Value,
    /// Total evaluations over all chains and populations.
    pub budget: u64,
    pub created_unix_ms: u64,
    pub updated_unix_ms: u64,
    /// Why the campaign failed or was cancelled; empty otherwise.
    pub message: String,
    /// W3C trace context of the campaign's root span, so a restarted
    /// coordinator keeps adding to the same trace.
    pub trace_context: BTreeMap<String, String>,
    /// Progress of the hardware phases (opaque JSON owned by the
    /// coordinator); `None` for a simulation-only campaign.
    #[serde(default)]
    pub rig: Option<serde_json::Value>,
}

/// Everything needed to resume a campaign.
#[derive(Clone, Debug, PartialEq)]
pub struct CampaignSnapshot {
    pub record: CampaignRecord,
    /// Optimiser states in optimiser order (chains, then populations).
    pub optimizers: Vec<String>,
    pub applied: u64,
    pub failed: u64,
}

fn nan() -> f64 {
    f64::NAN
}

/// One applied evaluation, enough to draw cost and parameter evolution.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    /// 0-based order of application within the campaign.
    pub evaluation: u64,
    /// "chain-3" or "population-1".
    pub optimizer: String,
    pub cost: f64,
    /// Best cost of that optimiser after this evaluation.
    pub best_cost: f64,
    pub params: Vec<f64>,
    pub failed: bool,
    /// How far the outcome broke the campaign's constraints (0: feasible).
    #[serde(default)]
    pub violation: f64,
    /// Fired iterations over all iterations (pooled over the scenarios);
    /// NaN when unknown (a failed run, or an entry from before).
    #[serde(default = "nan")]
    pub event_ratio: f64,
    /// Worst plateau-end |r - y| (aggregated like the cost); NaN when unknown.
    #[serde(default = "nan")]
    pub plateau_end_error_um: f64,
    /// The run was stopped once it could no longer beat its chain's
    /// incumbent: cost and outcome are of the iterations it ran.
    #[serde(default)]
    pub pruned: bool,
}

/// What one applied batch (or one finished rig trial) changes in one campaign.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct CampaignCommit {
    pub id: String,
    /// The record, when its state changed (done, cancelled).
    pub record: Option<CampaignRecord>,
    /// (optimiser index, new state json) for every optimiser told a result.
    pub optimizers: Vec<(usize, String)>,
    /// Absolute applied-evaluation count after this commit (absolute, not a
    /// delta, so replaying a commit is harmless).
    pub applied: u64,
    pub failed: u64,
    pub history: Vec<HistoryEntry>,
    /// Rig trials written (or rewritten, by index) with this commit.
    pub trials: Vec<TrialRecord>,
    /// Collected samples, each chunk written at its absolute start index (so
    /// replaying a commit rewrites the same chunk instead of adding one).
    pub samples: Vec<SampleChunk>,
    /// The collection is over and its dataset is an artifact of this same
    /// commit: the campaign's samples are deleted (after any written above).
    pub drop_samples: bool,
}

/// Samples `start..start + samples.len()` of a campaign's collection.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleChunk {
    pub start: u64,
    pub samples: Vec<CollectedSample>,
}

/// One iteration of a rig trial's trace.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    pub r_um: f64,
    pub y_um: f64,
    pub u_volts: f64,
    pub event: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrialState {
    Running,
    Done,
    Failed,
    Aborted,
    /// Stopped early by the prune rule; cost and trace are partial.
    Pruned,
}

/// One closed-loop experiment on a rig, kept whatever its outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrialRecord {
    /// 0-based, in the order the campaign started them.
    pub index: u64,
    /// "initial", "validate", "refine", "confirm" or "check".
    pub phase: String,
    pub rig_id: String,
    pub params: Vec<f64>,
    pub state: TrialState,
    pub cost: Option<f64>,
    /// `RunMetrics` as JSON (the store does not know the control crate).
    pub metrics: Option<serde_json::Value>,
    pub message: String,
    pub started_unix_ms: u64,
    pub finished_unix_ms: u64,
    pub trace: Vec<TraceRow>,
}

/// The last registration of a rig agent; kept after it leaves, so `rig list`
/// can show it offline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigInfo {
    pub id: String,
    pub device_id: String,
    pub firmware: String,
    pub crystal: String,
    pub vmax_volts: f64,
    pub min_interval_ms: u64,
    pub max_pulses_per_trial: u64,
    pub iteration_ms: u64,
    pub last_seen_unix_ms: u64,
}

/// The newest model trained on a crystal's data, for reuse by later campaigns.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CrystalModel {
    pub crystal: String,
    pub model_id: String,
    pub dataset_id: String,
    pub rig_id: String,
    pub trained_unix_ms: u64,
    pub teacher_forced_error_pct: f64,
    pub free_run_error_pct: f64,
    /// The reading's drift the model fitted on the dataset's rests (the
    /// thermal law's, step 9); none fitted, or stored before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<twintune_control::ThermalDrift>,
}

/// The unit of atomicity: every campaign touched by one batch, and the
/// artifacts (a collected dataset, a trained model) a phase change produced,
/// so a campaign never points at an artifact that was not stored.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Commit {
    pub campaigns: Vec<CampaignCommit>,
    pub artifacts: Vec<(ArtifactInfo, Vec<u8>)>,
    pub crystal_models: Vec<CrystalModel>,
}

impl Commit {
    pub fn is_empty(&self) -> bool {
        self.campaigns.is_empty() && self.artifacts.is_empty() && self.crystal_models.is_empty()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkerInfo {
    pub id: String,
    pub hostname: String,
    pub threads: u32,
    pub registered_unix_ms: u64,
}

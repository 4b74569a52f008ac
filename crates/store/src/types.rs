use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CampaignState {
    Running,
    Done,
    Cancelled,
    Failed,
}

impl CampaignState {
    pub fn is_terminal(self) -> bool {
        !matches!(self, CampaignState::Running)
    }
}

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
}

/// What one applied batch changes in one campaign.
#[derive(Clone, Debug, PartialEq)]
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
}

/// The unit of atomicity: every campaign touched by one batch.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Commit {
    pub campaigns: Vec<CampaignCommit>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArtifactKind {
    Model,
    Dataset,
}

impl ArtifactKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ArtifactKind::Model => "model",
            ArtifactKind::Dataset => "dataset",
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArtifactInfo {
    pub kind: ArtifactKind,
    /// Content hash id.
    pub id: String,
    pub size: u64,
    pub name: String,
    pub created_unix_ms: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorkerInfo {
    pub id: String,
    pub hostname: String,
    pub threads: u32,
    pub registered_unix_ms: u64,
}

//! What a campaign keeps beside its spec, as the store persists it and the
//! wire carries it: its lifecycle state, the artifacts (models, datasets) it
//! made or uses, and the samples a rig collected for it.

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

/// One checkpoint of a rig's adaptive collection: the model trained on the
/// samples so far, measured on the held-out tail. Stored in the campaign
/// record, carried on the wire, written to result.json (fields in
/// alphabetical order, as result.json has them).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LearningPoint {
    /// Held-out free-run error, % of the observed range.
    pub free_run_error_pct: f64,
    /// Its standard error over five blocks of the held-out data.
    pub free_run_error_se_pct: f64,
    /// Free-run error the added data took off (the checkpoint before minus
    /// this one, same held-out blocks); absent at the first checkpoint.
    pub gain_pct: Option<f64>,
    pub gain_se_pct: Option<f64>,
    /// This checkpoint's model did worse than the one before: that one is kept.
    pub kept_earlier: bool,
    /// Samples the model was trained on.
    pub samples: u64,
}

/// One pulse of a rig's data collection and the position it gave.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollectedSample {
    pub voltage_v: f64,
    pub position_um: f64,
    pub t_ms: u64,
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
    /// Provenance (`rig`, `crystal`, `campaign`, `dataset`).
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
}

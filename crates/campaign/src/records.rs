//! What a campaign keeps beside its spec, as the store persists it and the
//! wire carries it: its lifecycle state, the artifacts (models, datasets) it
//! made or uses, and the samples a rig collected for it.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use twintune_control::ThermalDrift;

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
    /// Provenance (`rig`, `crystal`, `campaign`, `dataset`) and, of a
    /// model, the reading's drift it fitted ([`DRIFT_DECAY`],
    /// [`DRIFT_UM_PER_V2`]).
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
}

/// The label of a model's fitted drift decay (per control iteration).
pub const DRIFT_DECAY: &str = "drift.decay";
/// The label of a model's fitted drift gain (um per V^2).
pub const DRIFT_UM_PER_V2: &str = "drift.um_per_v2";

/// The labels that record a model's fitted drift (none for none); `{:?}`
/// keeps every digit.
pub fn drift_labels(drift: Option<ThermalDrift>) -> Vec<(String, String)> {
    drift.map_or_else(Vec::new, |d| {
        vec![
            (DRIFT_DECAY.to_string(), format!("{:?}", d.decay)),
            (DRIFT_UM_PER_V2.to_string(), format!("{:?}", d.um_per_v2)),
        ]
    })
}

impl ArtifactInfo {
    /// The drift a model's labels record: none without them, an error
    /// naming the label where one is missing, unreadable or out of range.
    pub fn drift(&self) -> Result<Option<ThermalDrift>, String> {
        let get = |k: &str| self.labels.get(k);
        let (decay, gain) = match (get(DRIFT_DECAY), get(DRIFT_UM_PER_V2)) {
            (None, None) => return Ok(None),
            (Some(d), Some(g)) => (d, g),
            (Some(_), None) => return Err(format!("label {DRIFT_UM_PER_V2} is missing")),
            (None, Some(_)) => return Err(format!("label {DRIFT_DECAY} is missing")),
        };
        let num = |k: &str, v: &str| {
            v.parse::<f64>()
                .map_err(|e| format!("label {k} = {v:?}: {e}"))
        };
        let d = ThermalDrift {
            decay: num(DRIFT_DECAY, decay)?,
            um_per_v2: num(DRIFT_UM_PER_V2, gain)?,
        };
        match d.invalid() {
            Some((field, message)) => Err(format!("label {field} {message}")),
            None => Ok(Some(d)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(labels: Vec<(String, String)>) -> ArtifactInfo {
        ArtifactInfo {
            kind: ArtifactKind::Model,
            id: "m".into(),
            size: 1,
            name: "m.twsm".into(),
            created_unix_ms: 0,
            labels: labels.into_iter().collect(),
        }
    }

    /// What must hold: a drift written as labels reads back bit for bit,
    /// no labels read as none, and a broken label is refused naming it.
    #[test]
    fn a_models_drift_round_trips_through_its_labels() {
        let d = ThermalDrift {
            decay: 0.8560201579673418,
            um_per_v2: -3.842651062808165e-6,
        };
        assert_eq!(model(drift_labels(Some(d))).drift(), Ok(Some(d)));
        assert_eq!(model(drift_labels(None)).drift(), Ok(None));
        let mut half = drift_labels(Some(d));
        half.pop();
        assert!(model(half).drift().unwrap_err().contains(DRIFT_UM_PER_V2));
        let mut bad = drift_labels(Some(d));
        bad[0].1 = "fast".into();
        assert!(model(bad).drift().unwrap_err().contains(DRIFT_DECAY));
        let mut out = drift_labels(Some(d));
        out[0].1 = "1.5".into();
        assert!(model(out).drift().unwrap_err().contains("drift.decay"));
    }
}

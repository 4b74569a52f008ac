//! The work the coordinator hands out and what comes back, in domain terms:
//! simulated evaluations for workers, collections and trials for rigs,
//! training jobs. The coordinator's state machine speaks these and knows no
//! wire types; `twintune-proto` converts them at the service edge. A new
//! field of a job is added here, in its conversion and where it is used.

use std::collections::BTreeMap;
use twintune_control::{
    Constraints, LoopConfig, ReferenceSpec, RobustConfig, RunMetrics, ThermalDrift,
};
use twintune_optim::Score;

use crate::{CampaignSpec, LearningPoint, PlantSpec};

/// What every candidate of one campaign runs: the plant, the reference, the
/// loop and the scenarios its cost aggregates.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalContext {
    pub campaign_id: String,
    pub plant: PlantSpec,
    pub reference: ReferenceSpec,
    pub iterations: u64,
    pub loop_config: LoopConfig,
    pub seed: u64,
    pub robust: RobustConfig,
    /// What a stopped run is judged by ([`EvalTask::prune`]).
    pub constraints: Constraints,
}

impl EvalContext {
    /// The context of campaign `campaign_id` under `spec`.
    pub fn of(campaign_id: &str, spec: &CampaignSpec) -> Self {
        EvalContext {
            campaign_id: campaign_id.to_string(),
            plant: spec.plant.clone(),
            reference: spec.reference.clone(),
            iterations: spec.iterations as u64,
            loop_config: spec.loop_config,
            seed: spec.seed,
            robust: spec.robust,
            constraints: spec.constraints,
        }
    }
}

/// One candidate to evaluate.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalTask {
    /// Index of its context in [`EvalBatch::contexts`].
    pub context: u32,
    /// Unique within the batch; [`EvalResult::task`] echoes it.
    pub task: u64,
    pub params: Vec<f64>,
    /// Stop the run once it provably cannot rank before this score (a
    /// walk's incumbent); `None`: run it all.
    pub prune: Option<Score>,
}

/// Candidates leased to one worker until `deadline_unix_ms`.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalBatch {
    pub id: String,
    pub deadline_unix_ms: u64,
    pub contexts: Vec<EvalContext>,
    pub tasks: Vec<EvalTask>,
    /// W3C trace context of the campaign, so the worker's span joins it.
    pub trace_context: BTreeMap<String, String>,
}

/// A run's cost as measured (in simulation or on a rig).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measured {
    pub cost: f64,
    /// `None` from a sender that reports costs only.
    pub metrics: Option<RunMetrics>,
    /// Stopped at its prune bound or limit: cost and metrics are partial.
    pub pruned: bool,
    /// Models the metrics pool runs over (an ensemble's members, each
    /// running every scenario; 1: one model, a crystal, a rig).
    pub members: u32,
}

/// The most members an ensemble model holds (`twintune_surrogate`'s bound,
/// restated here because the coordinator links no model): a sender claiming
/// more is not believed.
pub const MAX_MEMBERS: u32 = 16;

/// What a worker sent back for one task: the measurement, or why it failed.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    pub task: u64,
    pub outcome: Result<Measured, String>,
}

/// Open-loop pulses for the surrogate's dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectJob {
    pub samples: u64,
    /// Voltages are drawn by `design` within [-vmax_volts, vmax_volts].
    pub vmax_volts: f64,
    pub seed: u64,
    pub design: twintune_control::CollectDesign,
}

/// One closed-loop trial on the rig.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialJob {
    pub params: Vec<f64>,
    pub reference: ReferenceSpec,
    pub iterations: u64,
    pub loop_config: LoopConfig,
    /// Stop before the next pulse once the partial J exceeds this.
    pub prune_above: Option<f64>,
    /// The trial's index in its campaign's trial log.
    pub index: u64,
}

/// What a rig is asked to run.
#[derive(Clone, Debug, PartialEq)]
pub enum RigWork {
    Collect(CollectJob),
    Trial(TrialJob),
}

#[derive(Clone, Debug, PartialEq)]
pub struct RigJob {
    pub job_id: String,
    pub campaign_id: String,
    pub work: RigWork,
}

/// A rig job's end: a trial's measurement (a collection's carries cost 0
/// and no metrics), or why it was refused or failed on the device.
#[derive(Clone, Debug, PartialEq)]
pub struct JobResult {
    pub job_id: String,
    pub outcome: Result<Measured, String>,
}

/// A sim-to-real round's search on the corrected model, around the rig's
/// incumbent.
#[derive(Clone, Debug, PartialEq)]
pub struct RefineSearch {
    pub center: Vec<f64>,
    /// The box, one bound per parameter.
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub reference: ReferenceSpec,
    pub iterations: u64,
    pub loop_config: LoopConfig,
    pub seed: u64,
    pub chains: u32,
    /// Evaluations per chain.
    pub budget: u64,
    /// Proposal half-width, a fraction of each box width.
    pub step_scale: f64,
}

/// Training the surrogate on a campaign's collected data.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainJob {
    pub job_id: String,
    pub campaign_id: String,
    /// `voltage_v,position_um,t_ms` CSV.
    pub dataset_csv: Vec<u8>,
    pub preset: String,
    /// 0: the preset's default.
    pub epochs: u64,
    pub seed: u64,
    pub holdout_fraction: f64,
    /// Also train on the first this many samples and compare (0: no).
    pub compare_samples: u64,
    /// Train the surrogate's move gate (`rig.train.gate`).
    pub gate: bool,
    /// The Preisach operator's grid (`rig.train.relays`; 0: none).
    pub relays: u64,
    /// The model reads through its data's sensor (`rig.train.sensor`).
    pub sensor: bool,
    /// What predicts a pulse's move (`rig.train.twin`): "network" or
    /// "preisach".
    pub twin: String,
    pub search: Option<RefineSearch>,
}

/// A point the search found, with its cost on the corrected model.
#[derive(Clone, Debug, PartialEq)]
pub struct SearchCandidate {
    pub params: Vec<f64>,
    pub cost: f64,
}

/// A trained model and how well it predicts held-out data.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainedModel {
    /// The model file and its own content id.
    pub model: Vec<u8>,
    pub model_id: String,
    pub teacher_forced_error_pct: f64,
    /// Free-run error on the held-out blocks and its standard error.
    pub free_run_error_pct: f64,
    pub free_run_error_se_pct: f64,
    /// With `compare_samples`: the free-run error the added data took off
    /// and its standard error.
    pub gain: Option<(f64, f64)>,
    /// The gain was negative: this is the earlier model.
    pub kept_earlier: bool,
    /// With a search: each chain's best, cheapest first.
    pub candidates: Vec<SearchCandidate>,
    /// The reading's drift the model fitted on its data's rests, which the
    /// thermal law takes instead of learning it; none where the rests show
    /// none (or the data has too few).
    pub drift: Option<ThermalDrift>,
}

impl TrainedModel {
    /// The learning curve's point for a model trained on `samples`.
    pub fn learning_point(&self, samples: u64) -> LearningPoint {
        LearningPoint {
            samples,
            free_run_error_pct: self.free_run_error_pct,
            free_run_error_se_pct: self.free_run_error_se_pct,
            gain_pct: self.gain.map(|g| g.0),
            gain_se_pct: self.gain.map(|g| g.1),
            kept_earlier: self.kept_earlier,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct TrainResult {
    pub job_id: String,
    pub outcome: Result<TrainedModel, String>,
}

/// A rig agent's latest beat: where the crystal is and what it runs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RigTelemetry {
    pub position_um: f64,
    pub temperature_c: Option<f64>,
    /// Pulses fired since the agent started.
    pub pulses_fired: u64,
    pub estopped: bool,
    /// The job running (empty when idle); samples or iterations done of total.
    pub job_id: String,
    pub job_done: u64,
    pub job_total: u64,
    /// The e-stop the agent holds, empty when none.
    pub hold: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_context_carries_the_spec_it_was_made_of() {
        let spec = CampaignSpec::example();
        let c = EvalContext::of("c-1", &spec);
        assert_eq!(c.campaign_id, "c-1");
        assert_eq!(c.reference, spec.reference);
        assert_eq!(c.iterations, spec.iterations as u64);
        assert_eq!(c.robust, spec.robust);
        assert_eq!(c.constraints, spec.constraints);
        assert_eq!(c.seed, spec.seed);
    }

    #[test]
    fn a_learning_point_takes_the_gain_only_when_compared() {
        let m = TrainedModel {
            model: vec![1],
            model_id: "m".into(),
            teacher_forced_error_pct: 0.5,
            free_run_error_pct: 2.0,
            free_run_error_se_pct: 0.1,
            gain: None,
            kept_earlier: false,
            candidates: vec![],
            drift: None,
        };
        let p = m.learning_point(4000);
        assert_eq!((p.samples, p.free_run_error_pct), (4000, 2.0));
        assert_eq!((p.gain_pct, p.gain_se_pct), (None, None));
        let p = TrainedModel {
            gain: Some((0.3, 0.05)),
            ..m
        }
        .learning_point(5000);
        assert_eq!((p.gain_pct, p.gain_se_pct), (Some(0.3), Some(0.05)));
    }
}

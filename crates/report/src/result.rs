//! `result.json`: what one campaign produced, as numbers. `twintune tune`
//! and `twintune campaign report` both build a [`ResultJson`] and write it;
//! the summary line `tune` prints reads the same struct. README.md's section
//! "result.json" documents every field.
//!
//! Fields are declared in alphabetical order, the order the file has always
//! had (it was built as `serde_json::Value`, whose maps sort their keys), so a
//! file written from this struct is byte for byte what the untyped one was.
//! Every field a campaign may not have reached is `Option` and written as
//! `null`, never left out. Each struct reads with `serde(default)`, so files
//! from before a field existed still parse.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The eight controller parameters by name (`kp_c`, `ki_c`, ...), in
/// alphabetical order; `null` in the file unless all eight are known.
pub type NamedParams = BTreeMap<String, f64>;

/// The whole of `result.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ResultJson {
    pub campaign_id: String,
    /// The coordinator's last message about the campaign (why it failed, ...).
    pub message: String,
    pub model: ModelResult,
    pub optimize: OptimizeResult,
    pub rig: RigResult,
    /// Wall seconds per phase (`collect`, `train`, ...); empty for
    /// `campaign report`, which did not watch the phases.
    pub seconds: BTreeMap<String, f64>,
    /// "done", "failed", "cancelled", "running", ... or "unknown".
    pub state: String,
}

/// The surrogate the campaign trained (or reused) and its Table 1 errors.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ModelResult {
    /// `[rig.model_check]`'s panel on the rig beside each controller's run
    /// on the model; `null` without the check or a model.
    pub check: Option<PanelCheck>,
    /// The validation trial (the simulated optimum on the rig) beside the
    /// model's run of the same controller on the same reference; `null`
    /// without a finished validation trial or a model.
    pub closed_loop: Option<ClosedLoop>,
    pub dataset_id: String,
    /// Table 1's prediction error (previous positions fed back from the
    /// model), in % of the observed range, on the held-out tail.
    pub free_run_error_pct: Option<f64>,
    pub id: String,
    /// Adaptive collection: the held-out error at each checkpoint.
    pub learning_curve: Vec<LearningPoint>,
    /// Pulses collected on the rig.
    pub samples: u64,
    /// Whether the model reads through the sensor its data shows
    /// (`[rig.train] sensor`); `null` without a model.
    pub sensor: Option<bool>,
    /// Table 1's training error (measured previous positions fed in), in %.
    pub teacher_forced_error_pct: Option<f64>,
    /// What predicts a pulse's move (`[rig.train] twin`): "network" or
    /// "preisach"; empty without a model (and in a file from before it).
    pub twin: String,
}

/// `model.check`: `twintune model check`'s figures inside a campaign, on
/// the model it trained and the rig it ran on.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PanelCheck {
    /// "optimum" (the simulated optimum) or "start" (P[0]).
    pub center: String,
    /// Per controller with at least one finished rig run, in panel order
    /// (`index` 0: the centre): the model's run, the rig's runs, and
    /// their ratios. Runs are matched to controllers by their parameters;
    /// a controller drawn twice (degenerate bounds) is listed once.
    pub controllers: Vec<twintune_control::check::ControllerCheck>,
    /// Iterations of every run.
    pub iterations: u64,
    /// The reference every run followed, in the CLI's form.
    pub reference: String,
    /// Rig runs per controller asked for.
    pub repeats: u64,
    /// A firing whose next reading moved less than this (um) moved nothing.
    pub resolution_um: f64,
    /// Rig runs planned (controllers x repeats) and finished so far (done,
    /// failed, or aborted under `abort_policy = "skip"`; under `"rerun"`
    /// an aborted run runs again; only done ones enter the figures).
    pub runs_finished: u64,
    pub runs_planned: u64,
    /// Medians over `controllers` and the Spearman correlation of J;
    /// `null` until a controller has a finished run.
    pub summary: Option<twintune_control::check::CheckSummary>,
    /// The panel's spread around the centre, a fraction of each bound.
    pub width: f64,
}

/// One controller in closed loop on the rig and on the model: how far the
/// model's prediction of a run is from the run (`twintune model check`'s
/// figures for the one controller the campaign validated).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ClosedLoop {
    /// device J / model J; `null` when the model's J is 0 or either is not
    /// finite.
    pub cost_ratio: Option<f64>,
    /// The validation trial's run on the rig.
    pub device: ClosedLoopRun,
    /// device events / model events; `null` when the model never fired.
    pub event_ratio: Option<f64>,
    /// Iterations of both runs.
    pub iterations: u64,
    /// The same controller on the model (one run: it has no run noise).
    pub model: ClosedLoopRun,
    /// The reference both ran, in the CLI's form (`pulse:40,100,200`, ...).
    pub reference: String,
    /// The validation trial's index in the campaign's trials.
    pub trial: u64,
}

impl From<&twintune_control::check::CheckRun> for ClosedLoopRun {
    fn from(r: &twintune_control::check::CheckRun) -> Self {
        ClosedLoopRun {
            cost: r.cost,
            dead_zone_share: r.dead_zone.share(),
            events: r.events,
            plateau_end_error_um: r.plateau_end_error_um,
        }
    }
}

/// One closed-loop run's figures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ClosedLoopRun {
    /// J of eq. 3.
    pub cost: f64,
    /// Of the firings with a reading after them, the share after which the
    /// reading moved less than 0.1 um (`twintune_control::dead_zone`);
    /// `null` for a run that never fired.
    pub dead_zone_share: Option<f64>,
    /// Fired pulses.
    pub events: u64,
    /// Largest |r - y| at a plateau's last iteration, um.
    pub plateau_end_error_um: f64,
}

/// One checkpoint of the adaptive collection (the domain record itself).
pub use twintune_campaign::LearningPoint;

/// Empty but for the law: a file from before laws ran the paper's.
impl Default for OptimizeResult {
    fn default() -> Self {
        OptimizeResult {
            aggregate: String::new(),
            best_params: None,
            feasible: None,
            ga: OptimizerSummary::default(),
            law: "paper".to_string(),
            drift: None,
            max_event_ratio: 0.0,
            max_plateau_end_error_um: 0.0,
            optimizers: Vec::new(),
            random_walk: OptimizerSummary::default(),
            scenarios: 0,
        }
    }
}

/// The simulation phase on the surrogate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimizeResult {
    /// How the scenarios' costs became one: "mean", "worst" or "cvar".
    pub aggregate: String,
    /// The simulated optimum: what validation ran on the rig.
    pub best_params: Option<NamedParams>,
    /// Whether the simulated optimum meets the constraints (on the surrogate).
    pub feasible: Option<bool>,
    /// Every GA population together.
    pub ga: OptimizerSummary,
    /// The event law every candidate ran (`[loop] law`: "paper",
    /// "threshold"); a file from before laws reads as "paper".
    pub law: String,
    /// The rig's drift the thermal law ran with (its model's fit of the
    /// collection's rests, or the spec's); none for the other laws or
    /// where none was measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift: Option<twintune_control::ThermalDrift>,
    /// The campaign's outcome constraints.
    pub max_event_ratio: f64,
    pub max_plateau_end_error_um: f64,
    /// Every chain's and population's best with its outcome.
    pub optimizers: Vec<crate::TradeoffPoint>,
    /// Every random-walk chain together.
    pub random_walk: OptimizerSummary,
    /// The scenarios each candidate was scored over.
    pub scenarios: u32,
}

/// The best surrogate cost of one kind of optimiser and its evaluations.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimizerSummary {
    pub best_cost: Option<f64>,
    pub evaluations: u64,
    /// Evaluations stopped once they could no longer beat their chain's
    /// incumbent (`[random_walk] prune`); their costs are partial.
    pub pruned: u64,
}

/// The rig phase as the coordinator reports it: `rig` in `campaign status
/// --json` and `campaign result --json`; result.json's `rig` takes its
/// shared fields from it ([`RigResult::from_progress`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigProgressView {
    /// The final parameters' J on the random-plateau check reference.
    pub check_cost: Option<f64>,
    /// The crystal label the rig reported.
    pub crystal: String,
    pub dataset_id: String,
    /// The mean of the confirmation re-runs of `final_params`, not one trial.
    pub final_cost: Option<f64>,
    pub final_cost_sd: Option<f64>,
    pub final_params: Option<NamedParams>,
    pub final_runs: u64,
    /// The model's held-out free-run error, % of the observed range.
    pub free_run_error_pct: Option<f64>,
    pub initial_cost: Option<f64>,
    pub model_id: String,
    pub pruned_trials: u64,
    pub rig_id: String,
    pub samples_collected: u64,
    pub samples_wanted: u64,
    /// Whether the campaign's model reads through the sensor its data shows
    /// (`rig.train.sensor`).
    pub sensor: bool,
    /// `rig.refine.method = "sim_to_real"`: each round's corrected model;
    /// empty for the other methods.
    pub sim_to_real: Vec<SimToRealRound>,
    pub teacher_forced_error_pct: Option<f64>,
    pub time: RigTime,
    /// What the campaign's training fits (`rig.train.twin`): "network" or
    /// "preisach"; empty from a coordinator that does not say.
    pub twin: String,
    /// Trials finished (done, failed, pruned or aborted) and planned.
    pub trials_done: u64,
    pub trials_planned: u64,
    /// The trial iterations planned, at most (pruning only shortens it);
    /// `time.trial_iterations` is what has run.
    pub trial_iterations_planned: u64,
    /// The simulated optimum's J on the rig, before refinement.
    pub validated_cost: Option<f64>,
}

/// The rig phases: validation, refinement, confirmation, the check.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigResult {
    /// The final parameters on the random-plateau reference.
    pub check: TrialResult,
    /// The confirm stage's candidates, in the order the coordinator chose
    /// them.
    pub confirm: Vec<ConfirmCandidate>,
    pub crystal: String,
    /// Median events of the chosen candidate's re-runs (else the final trial's).
    pub events: Option<u64>,
    /// The median confirmation re-run of the final parameters (else the
    /// cheapest validate or refine trial).
    #[serde(rename = "final")]
    pub final_trial: TrialResult,
    /// The mean of the confirmation re-runs of `final_params`, not one trial.
    pub final_cost: Option<f64>,
    pub final_cost_sd: Option<f64>,
    pub final_params: Option<NamedParams>,
    /// Re-runs of the chosen candidate that passed the pass rule.
    pub final_passes: Option<u64>,
    pub final_runs: u64,
    /// P[0] on the rig.
    pub initial: TrialResult,
    pub initial_cost: Option<f64>,
    /// Iterations of the final trial.
    pub iterations: Option<u64>,
    /// Median plateau-end error of the chosen candidate's re-runs (else the
    /// final trial's), um.
    pub plateau_end_error_um: Option<f64>,
    pub pruned_trials: u64,
    pub rig_id: String,
    /// `rig.refine.method = "sim_to_real"`: each round's corrected model;
    /// empty for the other methods.
    pub sim_to_real: Vec<SimToRealRound>,
    pub time: RigTime,
    /// Rig trials of every phase.
    pub trials: u64,
    /// The simulated optimum on the rig, before refinement.
    pub validated: TrialResult,
    pub validated_cost: Option<f64>,
}

impl RigResult {
    /// The fields result.json's `rig` shares with the coordinator's view,
    /// taken from it; the trials' results are the caller's to fill.
    pub fn from_progress(v: RigProgressView) -> RigResult {
        RigResult {
            crystal: v.crystal,
            final_cost: v.final_cost,
            final_cost_sd: v.final_cost_sd,
            final_params: v.final_params,
            final_runs: v.final_runs,
            initial_cost: v.initial_cost,
            pruned_trials: v.pruned_trials,
            rig_id: v.rig_id,
            sim_to_real: v.sim_to_real,
            time: v.time,
            validated_cost: v.validated_cost,
            ..Default::default()
        }
    }
}

/// One rig trial's cost and metrics; all `null` when it did not run or
/// did not finish.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrialResult {
    pub cost: Option<f64>,
    pub events: Option<u64>,
    pub iterations: Option<u64>,
    pub mean_abs_error_um: Option<f64>,
    pub plateau_end_error_um: Option<f64>,
}

/// One candidate of the confirm stage and its re-runs.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ConfirmCandidate {
    /// The campaign kept this one (the best mean).
    pub chosen: bool,
    /// Per re-run, in order; null for one that failed, or was aborted
    /// under `abort_policy = "skip"` (under "rerun" it ran again).
    pub costs: Vec<Option<f64>>,
    pub events: Vec<Option<u64>>,
    pub mean: Option<f64>,
    pub params: Option<NamedParams>,
    /// Re-runs that ended every plateau within `loop.e_min_um` with at most
    /// `rig.confirm.max_event_ratio` of the iterations firing.
    pub passes: u64,
    pub plateau_end_error_um: Vec<Option<f64>>,
    /// Re-runs that finished.
    pub runs: u64,
    pub sd: Option<f64>,
    /// "refined", "simulated optimum", "refined #2", ...
    pub source: String,
}

/// One sim-to-real round: the surrogate trained again on the collection
/// and the rig trials' closed-loop traces so far, then searched.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimToRealRound {
    /// Candidates it sent to the rig.
    pub candidates: u64,
    /// Free-run error on the newest closed-loop data, %.
    pub free_run_error_pct: f64,
    pub model_id: String,
    /// The search's best J as the corrected model predicts it.
    pub predicted_cost: Option<f64>,
    pub round: u64,
    /// Dataset rows it was trained on.
    pub samples: u64,
}

/// What the campaign spent of the rig.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigTime {
    pub collection_pulses: u64,
    /// `rig_iterations` at the paper's 3 s per iteration.
    pub hours_at_paper_pace: f64,
    /// The rig's wall milliseconds per iteration (0: its own virtual clock).
    pub iteration_ms: u64,
    pub pruned_trials: u64,
    /// Collection pulses plus trial iterations.
    pub rig_iterations: u64,
    pub seconds_at_pace: f64,
    /// Iterations of every trial, partial ones of pruned and aborted trials
    /// included.
    pub trial_iterations: u64,
}

/// The paper's rig: about 3 s per control iteration (pulse, then cooling).
pub const PAPER_ITERATION_S: f64 = 3.0;

impl RigTime {
    /// The time of `collection_pulses` pulses and `trial_iterations`
    /// iterations on a rig of `iteration_ms` per iteration.
    pub fn new(
        collection_pulses: u64,
        trial_iterations: u64,
        pruned_trials: u64,
        iteration_ms: u64,
    ) -> Self {
        let iterations = collection_pulses + trial_iterations;
        RigTime {
            collection_pulses,
            trial_iterations,
            pruned_trials,
            rig_iterations: iterations,
            iteration_ms,
            seconds_at_pace: iterations as f64 * iteration_ms as f64 / 1000.0,
            hours_at_paper_pace: iterations as f64 * PAPER_ITERATION_S / 3600.0,
        }
    }
}

#[cfg(test)]
mod tests;

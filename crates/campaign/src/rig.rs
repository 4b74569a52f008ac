//! The rig part of a campaign spec (`[rig]` in the TOML): which rig runs the
//! campaign's hardware phases, and how collection, training, validation and
//! refinement go (the paper's phases 1, 5 and 6).

use serde::{Deserialize, Serialize};

use crate::SpecError;
/// Rig ids and crystal labels: checked once, on parse.
pub use twintune_control::{Label, LabelError};

/// What happens to a trial interrupted by a rig loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AbortPolicy {
    /// The aborted trial is stored and counts as a failed trial; the campaign
    /// goes on with the next one. Nothing runs twice on the hardware.
    #[default]
    Skip,
    /// The aborted trial is stored, and the same parameters are tried again as
    /// a new trial once the rig is back.
    Rerun,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CollectPlan {
    /// Random-voltage pulses to collect at most (the paper: 13,000).
    pub samples: u64,
    /// Adaptive collection: collect in chunks of this many pulses, train
    /// after each, and stop once a chunk no longer improves the held-out
    /// free-run error beyond its standard error (`samples` is the cap).
    /// 0 collects all `samples` at once. Default: 1000 pulses, or all of
    /// `samples` when fewer.
    pub chunk: Option<u64>,
    /// Voltages within [-vmax_volts, vmax_volts]; must be within the
    /// rig's own limit.
    pub vmax_volts: f64,
    pub seed: u64,
    /// How the pulses are drawn: "uniform" (the paper's), "ramps", "rests"
    /// or "ramps_rests" (`twintune_control::CollectDesign`).
    pub design: twintune_control::CollectDesign,
}

impl Default for CollectPlan {
    fn default() -> Self {
        CollectPlan {
            samples: 13_000,
            chunk: None,
            vmax_volts: 400.0,
            seed: 0,
            design: twintune_control::CollectDesign::default(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainPlan {
    /// "compact" or "paper".
    pub preset: String,
    /// Most epochs; 0 keeps the trainer's default (early stopping ends sooner).
    pub epochs: u64,
    pub seed: u64,
    /// Trailing fraction of the collected data kept out of training, on which
    /// the Table 1 errors are measured.
    pub holdout_fraction: f64,
    /// Train the surrogate's move gate too (whether a pulse moves the
    /// crystal at all; `twintune_surrogate::TrainConfig::gate`). Default
    /// false, as measured (RESULTS.md, "A twin with a dead zone").
    pub gate: bool,
    /// A Preisach relay operator beside the network, `relays` x `relays`
    /// relays whose move under each pulse is the network's fifth input
    /// (`twintune_surrogate::TrainConfig::relays`); 0 (the default, as
    /// measured: RESULTS.md "A Preisach memory") for none, at most
    /// [`MAX_RELAYS`]; only with the compact preset, not with `gate`.
    /// Written only when set, so a spec without it still reads where the
    /// field is unknown (an older CLI or coordinator).
    #[serde(skip_serializing_if = "is_zero")]
    pub relays: u64,
    /// Give the model the sensor its data shows, the rests' noise and the
    /// readings' step (`twintune_surrogate::TrainConfig::sensor`). Default
    /// false, as measured (RESULTS.md, "The sensor on the model": nearer the
    /// crystal at the validation trial, dearer delivered controllers).
    /// Written only when on, so a spec without it reads as before.
    #[serde(skip_serializing_if = "is_false")]
    pub sensor: bool,
    /// What predicts a pulse's move (`twintune_surrogate::Twin`): "network"
    /// (the default) or "preisach", the relay operator alone, its grid
    /// `relays` (16 where that is 0); the compact preset, not with `gate`.
    /// Written only when not the network, so a spec without it reads as
    /// before.
    #[serde(skip_serializing_if = "is_network")]
    pub twin: String,
}

fn is_network(t: &String) -> bool {
    t == "network"
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// The largest relay grid `rig.train.relays` may ask for: the surrogate's
/// own `MAX_RELAYS` (a worker test holds the two equal).
pub const MAX_RELAYS: u64 = 32;

impl Default for TrainPlan {
    fn default() -> Self {
        TrainPlan {
            preset: "compact".into(),
            epochs: 0,
            seed: 0,
            holdout_fraction: 0.15,
            gate: false,
            relays: 0,
            sensor: false,
            twin: "network".into(),
        }
    }
}

/// sim_to_real's rounds when `rig.refine.rounds` is unset: four rounds of
/// five at the paper's 20 trials, measured against ten of two (RESULTS.md,
/// "Sim-to-real rounds").
pub const DEFAULT_ROUNDS: u64 = 4;

/// The fewest pulses a collection takes (`rig.collect.samples`).
pub const MIN_COLLECTION: u64 = 100;

/// The refinement methods `rig.refine.method` names.
pub const REFINE_METHODS: [&str; 3] = ["bo", "random_walk", "sim_to_real"];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefinePlan {
    /// Trials on the rig after validation (the paper: ~20), confirmations
    /// not counted.
    pub trials: u64,
    /// "bo" (a noise-aware Gaussian-process optimiser in a trust region
    /// around the simulated optimum, `twintune_optim::Bo`), "random_walk"
    /// (the paper's walk continued on the rig, kept as the baseline) or
    /// "sim_to_real" (rounds of: train the surrogate again on the collection
    /// and every trial's closed-loop trace so far, search it in the trust
    /// region around the rig's incumbent, trial its best few on the rig).
    pub method: String,
    /// sim_to_real: the rounds the trials are split into (each round
    /// trains once and trials `trials / rounds` candidates, rounded up);
    /// unset, [`DEFAULT_ROUNDS`] or one per trial when there are fewer.
    pub rounds: Option<u64>,
    /// sim_to_real: simulated evaluations of each round's search on the
    /// corrected model (split over two chains per candidate of the round).
    pub search_evaluations: u64,
    /// Random walk: proposal half-width as a fraction of each bound's
    /// width. Smaller than in simulation: the walk starts at the simulated
    /// optimum.
    pub step_scale: f64,
    /// Bo: half-width of the trust region around the simulated optimum, as
    /// a fraction of each bound's width (the box stock samplers are given).
    pub width: f64,
    /// Stop a refinement trial once its partial J (which only grows along
    /// a trial) exceeds the incumbent's J by this fraction; the trial is
    /// stored as pruned with its partial trace. Confirmations are never
    /// pruned. Negative is refused; pruning is off with `prune = false`.
    pub prune: bool,
    pub prune_margin: f64,
    /// Iterations of a refinement trial (its J is scaled to the campaign's
    /// iterations); default: two periods of a pulse train, else the whole
    /// run (`CampaignSpec::refine_iterations`). Confirmations and the other
    /// trials always run the whole reference.
    pub iterations: Option<u64>,
}

impl RefinePlan {
    /// Whether refinement runs sim-to-real rounds.
    pub fn sim_to_real(&self) -> bool {
        self.method == "sim_to_real"
    }

    /// sim_to_real: the rounds the trials run in.
    pub fn rounds(&self) -> u64 {
        self.rounds
            .unwrap_or(DEFAULT_ROUNDS.min(self.trials))
            .max(1)
    }

    /// sim_to_real: the candidates each round trials.
    pub fn per_round(&self) -> u64 {
        self.trials.div_ceil(self.rounds()).max(1)
    }
}

impl Default for RefinePlan {
    fn default() -> Self {
        RefinePlan {
            trials: 20,
            method: "sim_to_real".into(),
            rounds: None,
            search_evaluations: 3000,
            step_scale: 0.02,
            width: 0.1,
            prune: true,
            prune_margin: 0.25,
            iterations: None,
        }
    }
}

/// `[rig.confirm]`: after refinement the leading candidates (the refined
/// best and the simulated optimum at least) are re-run `repeats` times
/// each, interleaved, and the campaign keeps the one with the best mean of
/// those re-runs; the minimum of noisy trials is luck, the mean of re-runs
/// is what the controller costs. Where the leader is not yet ahead of the
/// others by `separation` standard errors, one more round is run, up to
/// `max_repeats`: re-runs are spent where the choice is still noise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConfirmPlan {
    /// Re-runs per candidate, at least 1.
    pub repeats: u64,
    /// Re-runs per candidate at most, while the leader is within
    /// `separation` standard errors of another candidate; unset: `repeats`
    /// (a fixed number of re-runs: the extra rounds did not pay for their
    /// rig time on seven crystals, RESULTS.md).
    pub max_repeats: Option<u64>,
    /// How far ahead the leader's mean must be, in standard errors of the
    /// difference of two means, for the confirm stage to stop at
    /// `repeats` (or at any later round).
    pub separation: f64,
    /// Candidates re-run: the refined best, the simulated optimum, then the
    /// next best refinement trials; 1 to 10.
    pub candidates: u64,
    /// A re-run passes when every plateau ends within `loop.e_min_um` and at
    /// most this fraction of its iterations fire (the project's target).
    pub max_event_ratio: f64,
}

impl Default for ConfirmPlan {
    fn default() -> Self {
        ConfirmPlan {
            repeats: 3,
            max_repeats: None,
            separation: 1.0,
            candidates: 2,
            max_event_ratio: 0.25,
        }
    }
}

impl ConfirmPlan {
    /// Re-runs per candidate at most (`max_repeats`, unset: `repeats`).
    pub fn max_repeats(&self) -> u64 {
        self.max_repeats.unwrap_or(self.repeats)
    }
}

/// Where the panel of `[rig.model_check]` is drawn around.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PanelCenter {
    /// The simulated optimum, once the simulated phase found it: the
    /// panel runs after it, before the rig's other trials (P[0] and the
    /// validation). The model is
    /// judged where the campaign's controller will live (a panel around
    /// the start can agree with the rig while the optimum does not,
    /// RESULTS.md "A twin with a dead zone").
    #[default]
    Optimum,
    /// P[0], the campaign's start: the panel runs on the rig while the
    /// workers search the model (rig time that overlaps the simulated
    /// phase; what the search leaves of it runs first in validation).
    Start,
}

/// `[rig.model_check]`: `twintune model check` inside the campaign, on the
/// model it trained: a seeded panel of controllers, each run `repeats`
/// times on the rig (interleaved) and once on the model, compared in
/// `result.json`'s `model.check`. Its trials count in `rig.time`. Off
/// (`panel = 0`) by default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelCheckPlan {
    /// Controllers in the panel: 0 (no check), or 3 to 100 (the centre
    /// and N - 1 drawn around it).
    pub panel: u64,
    /// Rig runs per controller, 1 to 20.
    pub repeats: u64,
    /// The others draw each parameter uniformly within +- width of its
    /// span in the campaign's bounds around the centre; in (0, 1].
    pub width: f64,
    pub center: PanelCenter,
    /// Seed of the panel's draw.
    pub seed: u64,
}

impl Default for ModelCheckPlan {
    fn default() -> Self {
        ModelCheckPlan {
            panel: 0,
            repeats: 3,
            width: 0.25,
            center: PanelCenter::Optimum,
            seed: 0,
        }
    }
}

impl ModelCheckPlan {
    pub fn is_off(&self) -> bool {
        self.panel == 0
    }

    /// Rig trials the check runs (panel x repeats; 0 when off).
    pub fn trials(&self) -> u64 {
        self.panel * self.repeats
    }

    fn validate(&self) -> Result<(), SpecError> {
        if self.panel != 0 && !(3..=100).contains(&self.panel) {
            return Err(SpecError::new(
                "rig.model_check.panel",
                format!(
                    "must be 0 (no check) or 3..=100 (a rank correlation needs three), got {}",
                    self.panel
                ),
            ));
        }
        if !(1..=20).contains(&self.repeats) {
            return Err(SpecError::new(
                "rig.model_check.repeats",
                format!("must be in 1..=20, got {}", self.repeats),
            ));
        }
        if !(self.width > 0.0 && self.width <= 1.0) {
            return Err(SpecError::new(
                "rig.model_check.width",
                format!("must be in (0, 1], got {}", self.width),
            ));
        }
        Ok(())
    }
}

/// `[rig]`: the campaign's hardware phases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigPlan {
    /// The rig agent's `--rig-id`.
    pub id: String,
    /// A model of the rig's crystal older than this is rebuilt (the paper
    /// rebuilt its model every 6 months).
    pub rebuild_after_days: f64,
    pub abort_policy: AbortPolicy,
    /// Also run P[0] on the rig first, so the result shows what tuning
    /// gained; it runs as long as a refinement trial (`refine.iterations`)
    /// and is scored, as those are, in whole-run units.
    pub initial_trial: bool,
    /// After refinement, one more trial of the final parameters on a
    /// reference they were not tuned on (the paper's Fig. 13): random
    /// plateaus over the campaign reference's range.
    pub check_trial: bool,
    /// A bound on the whole procedure's rig iterations: collection pulses
    /// plus trial iterations, the planned trials counted at most
    /// ([`Self::trial_iterations_planned`]). The collection's cap becomes
    /// what the trials leave, where that is below `collect.samples`
    /// ([`crate::CampaignSpec::apply_rig_budget`]). Unset: no bound.
    pub max_iterations: Option<u64>,
    pub collect: CollectPlan,
    pub train: TrainPlan,
    pub refine: RefinePlan,
    pub confirm: ConfirmPlan,
    /// Written only when on, as `train.relays`.
    #[serde(skip_serializing_if = "ModelCheckPlan::is_off")]
    pub model_check: ModelCheckPlan,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl Default for RigPlan {
    fn default() -> Self {
        RigPlan {
            id: String::new(),
            rebuild_after_days: 182.0,
            abort_policy: AbortPolicy::Skip,
            initial_trial: true,
            check_trial: true,
            max_iterations: None,
            collect: CollectPlan::default(),
            train: TrainPlan::default(),
            refine: RefinePlan::default(),
            confirm: ConfirmPlan::default(),
            model_check: ModelCheckPlan::default(),
        }
    }
}

impl CollectPlan {
    /// Pulses per chunk; 0 for one collection of everything.
    pub fn chunk(&self) -> u64 {
        self.chunk.unwrap_or(1000.min(self.samples))
    }
}

impl RigPlan {
    pub fn validate(&self) -> Result<(), SpecError> {
        if !Label::is_valid(&self.id) {
            return Err(SpecError::new(
                "rig.id",
                format!(
                    "{:?} is not a rig id (1-64 of letters, digits, '-', '_', '.')",
                    self.id
                ),
            ));
        }
        if !(self.rebuild_after_days.is_finite() && self.rebuild_after_days >= 0.0) {
            return Err(SpecError::new(
                "rig.rebuild_after_days",
                format!("must be finite and >= 0, got {}", self.rebuild_after_days),
            ));
        }
        if !(MIN_COLLECTION..=1_000_000).contains(&self.collect.samples) {
            return Err(SpecError::new(
                "rig.collect.samples",
                format!(
                    "must be in {MIN_COLLECTION}..=1000000, got {}",
                    self.collect.samples
                ),
            ));
        }
        if let Some(chunk) = self.collect.chunk
            && chunk > self.collect.samples
        {
            return Err(SpecError::new(
                "rig.collect.chunk",
                format!(
                    "{chunk} is above rig.collect.samples = {}, the cap of the collection{}",
                    self.collect.samples,
                    if self.max_iterations.is_some() {
                        " (what rig.max_iterations leaves after the trials)"
                    } else {
                        ""
                    }
                ),
            ));
        }
        if let Some(chunk) = self.collect.chunk
            && chunk > 0
            && chunk < 100
        {
            return Err(SpecError::new(
                "rig.collect.chunk",
                format!("must be 0 (all at once) or at least 100 pulses, got {chunk}"),
            ));
        }
        if !(self.collect.vmax_volts.is_finite() && self.collect.vmax_volts > 0.0) {
            return Err(SpecError::new(
                "rig.collect.vmax_volts",
                format!("must be finite and > 0, got {}", self.collect.vmax_volts),
            ));
        }
        if !matches!(self.train.preset.as_str(), "compact" | "paper") {
            return Err(SpecError::new(
                "rig.train.preset",
                format!(
                    "unknown preset {:?}, expected \"compact\" or \"paper\"",
                    self.train.preset
                ),
            ));
        }
        if self.train.epochs > 100_000 {
            return Err(SpecError::new(
                "rig.train.epochs",
                format!("must be at most 100000, got {}", self.train.epochs),
            ));
        }
        if !(self.train.holdout_fraction.is_finite()
            && self.train.holdout_fraction > 0.0
            && self.train.holdout_fraction < 0.5)
        {
            return Err(SpecError::new(
                "rig.train.holdout_fraction",
                format!("must be in (0, 0.5), got {}", self.train.holdout_fraction),
            ));
        }
        if self.train.relays > MAX_RELAYS {
            return Err(SpecError::new(
                "rig.train.relays",
                format!("must be at most {MAX_RELAYS}, got {}", self.train.relays),
            ));
        }
        if self.train.relays > 0 && self.train.preset != "compact" {
            return Err(SpecError::new(
                "rig.train.relays",
                format!(
                    "needs rig.train.preset = \"compact\" (the {:?} preset is the paper's network, without the operator)",
                    self.train.preset
                ),
            ));
        }
        if !matches!(self.train.twin.as_str(), "network" | "preisach") {
            return Err(SpecError::new(
                "rig.train.twin",
                format!(
                    "unknown twin {:?}, expected \"network\" or \"preisach\"",
                    self.train.twin
                ),
            ));
        }
        if self.train.twin == "preisach" && self.train.preset != "compact" {
            return Err(SpecError::new(
                "rig.train.twin",
                format!(
                    "\"preisach\" needs rig.train.preset = \"compact\" (the {:?} preset is the paper's network)",
                    self.train.preset
                ),
            ));
        }
        if self.train.twin == "preisach" && self.train.gate {
            return Err(SpecError::new(
                "rig.train.twin",
                "\"preisach\" does not go with rig.train.gate: the operator is the whole model",
            ));
        }
        if self.train.relays > 0 && self.train.gate {
            return Err(SpecError::new(
                "rig.train.relays",
                "does not go with rig.train.gate: the gate's shut output is no move, whatever the operator says",
            ));
        }
        if self.refine.trials > 10_000 {
            return Err(SpecError::new(
                "rig.refine.trials",
                format!("must be at most 10000, got {}", self.refine.trials),
            ));
        }
        if !(self.refine.step_scale.is_finite()
            && self.refine.step_scale > 0.0
            && self.refine.step_scale <= 1.0)
        {
            return Err(SpecError::new(
                "rig.refine.step_scale",
                format!("must be in (0, 1], got {}", self.refine.step_scale),
            ));
        }
        if !REFINE_METHODS.contains(&self.refine.method.as_str()) {
            return Err(SpecError::new(
                "rig.refine.method",
                format!(
                    "unknown method {:?}, expected one of {}",
                    self.refine.method,
                    REFINE_METHODS.map(|m| format!("{m:?}")).join(", ")
                ),
            ));
        }
        if self.refine.sim_to_real() {
            if let Some(rounds) = self.refine.rounds
                && !(1..=self.refine.trials.max(1)).contains(&rounds)
            {
                return Err(SpecError::new(
                    "rig.refine.rounds",
                    format!(
                        "must be in 1..={} (rig.refine.trials), got {rounds}",
                        self.refine.trials.max(1),
                    ),
                ));
            }
            let chains = 2 * self.refine.per_round();
            if !(chains..=10_000_000).contains(&self.refine.search_evaluations) {
                return Err(SpecError::new(
                    "rig.refine.search_evaluations",
                    format!(
                        "must be in {chains}..=10000000 (two chains per candidate of a round), got {}",
                        self.refine.search_evaluations
                    ),
                ));
            }
        }
        if !(self.refine.width.is_finite() && self.refine.width > 0.0 && self.refine.width <= 1.0) {
            return Err(SpecError::new(
                "rig.refine.width",
                format!("must be in (0, 1], got {}", self.refine.width),
            ));
        }
        if !(self.refine.prune_margin.is_finite() && self.refine.prune_margin >= 0.0) {
            return Err(SpecError::new(
                "rig.refine.prune_margin",
                format!("must be finite and >= 0, got {}", self.refine.prune_margin),
            ));
        }
        if !(1..=100).contains(&self.confirm.repeats) {
            return Err(SpecError::new(
                "rig.confirm.repeats",
                format!("must be in 1..=100, got {}", self.confirm.repeats),
            ));
        }
        if let Some(m) = self.confirm.max_repeats
            && !(self.confirm.repeats..=100).contains(&m)
        {
            return Err(SpecError::new(
                "rig.confirm.max_repeats",
                format!(
                    "must be in rig.confirm.repeats..=100 ({}..=100), got {m}",
                    self.confirm.repeats
                ),
            ));
        }
        let z = self.confirm.separation;
        if !(z.is_finite() && z >= 0.0) {
            return Err(SpecError::new(
                "rig.confirm.separation",
                format!("must be finite and >= 0 (standard errors), got {z}"),
            ));
        }
        if !(1..=10).contains(&self.confirm.candidates) {
            return Err(SpecError::new(
                "rig.confirm.candidates",
                format!("must be in 1..=10, got {}", self.confirm.candidates),
            ));
        }
        let r = self.confirm.max_event_ratio;
        if !(r.is_finite() && r > 0.0 && r <= 1.0) {
            return Err(SpecError::new(
                "rig.confirm.max_event_ratio",
                format!("must be in (0, 1], got {r}"),
            ));
        }
        self.model_check.validate()
    }

    /// Trials the campaign plans on the rig: P[0] (if asked), the simulated
    /// optimum, the refinement, the confirmations (at most; fewer when
    /// refinement found fewer distinct candidates), the check, and the
    /// model check's panel runs.
    pub fn trials_planned(&self) -> u64 {
        u64::from(self.initial_trial)
            + 1
            + self.refine.trials
            + self.confirm.candidates * self.confirm.max_repeats()
            + u64::from(self.check_trial)
            + self.model_check.trials()
    }

    /// The rig iterations those trials run, at most: P[0] and the
    /// refinement trials at `short` (`CampaignSpec::refine_iterations`),
    /// the others the whole reference (`whole`); pruning only shortens it.
    pub fn trial_iterations_planned(&self, whole: u64, short: u64) -> u64 {
        let short = short.min(whole);
        u64::from(self.initial_trial) * short
            + whole
            + self.refine.trials * short
            + self.confirm.candidates * self.confirm.max_repeats() * whole
            + u64::from(self.check_trial) * whole
            + self.model_check.trials() * whole
    }

    /// Collection pulses `max_iterations` leaves after the trials' planned
    /// iterations (at most; `whole` and `short` as there); None without a
    /// bound.
    pub fn collection_budget(&self, whole: u64, short: u64) -> Option<u64> {
        self.max_iterations
            .map(|m| m.saturating_sub(self.trial_iterations_planned(whole, short)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `sensor` is written only when on, so a stored plan without
    /// it (or an older reader) sees the sensor default, and it reads back.
    #[test]
    fn sensor_is_written_only_when_on_and_reads_back() {
        let plain = TrainPlan::default();
        let text = toml::to_string(&plain).unwrap();
        assert!(!text.contains("sensor"), "{text}");
        assert!(!toml::from_str::<TrainPlan>(&text).unwrap().sensor);
        let on = TrainPlan {
            sensor: true,
            ..TrainPlan::default()
        };
        let text = toml::to_string(&on).unwrap();
        assert!(text.contains("sensor = true"), "{text}");
        assert_eq!(toml::from_str::<TrainPlan>(&text).unwrap(), on);
        let old = "preset = \"compact\"\nseed = 1\n";
        assert!(!toml::from_str::<TrainPlan>(old).unwrap().sensor);
    }

    /// `twin` is written only when not the network, reads back, and is
    /// checked against the preset and the gate.
    #[test]
    fn twin_is_written_only_when_not_the_network_and_checked() {
        let text = toml::to_string(&TrainPlan::default()).unwrap();
        assert!(!text.contains("twin"), "{text}");
        let old = "preset = \"compact\"\nseed = 1\n";
        assert_eq!(toml::from_str::<TrainPlan>(old).unwrap().twin, "network");
        let twin = TrainPlan {
            twin: "preisach".into(),
            ..TrainPlan::default()
        };
        let text = toml::to_string(&twin).unwrap();
        assert!(text.contains("twin = \"preisach\""), "{text}");
        assert_eq!(toml::from_str::<TrainPlan>(&text).unwrap(), twin);
        let plan = |train: TrainPlan| RigPlan {
            id: "rig-a".into(),
            train,
            ..RigPlan::default()
        };
        plan(twin.clone()).validate().unwrap();
        for (bad, what) in [
            (
                TrainPlan {
                    twin: "lstm".into(),
                    ..TrainPlan::default()
                },
                "lstm",
            ),
            (
                TrainPlan {
                    preset: "paper".into(),
                    ..twin.clone()
                },
                "compact",
            ),
            (
                TrainPlan {
                    gate: true,
                    ..twin.clone()
                },
                "gate",
            ),
        ] {
            let e = plan(bad).validate().unwrap_err();
            assert_eq!(e.field, "rig.train.twin");
            assert!(e.to_string().contains(what), "{e}");
        }
    }

    #[test]
    fn defaults_are_the_papers_and_need_only_an_id() {
        let mut p = RigPlan::default();
        assert_eq!(p.validate().unwrap_err().field, "rig.id");
        p.id = "rig-a".into();
        p.validate().unwrap();
        assert_eq!(p.collect.samples, 13_000);
        assert_eq!(p.trials_planned(), 29);
        // P[0] and 20 refinements of 400, the validation, 2 x 3
        // confirmations and the check of 1000
        assert_eq!(p.trial_iterations_planned(1000, 400), 21 * 400 + 8 * 1000);
        assert_eq!(p.trial_iterations_planned(1000, 5000), 29 * 1000);
        // up to 5 re-runs each: the bound counts them all
        p.confirm.max_repeats = Some(5);
        assert_eq!(p.trials_planned(), 33);
    }

    #[test]
    fn bad_fields_are_named() {
        let ok = RigPlan {
            id: "r".into(),
            ..RigPlan::default()
        };
        let mut p = ok.clone();
        p.collect.samples = 5;
        assert_eq!(p.validate().unwrap_err().field, "rig.collect.samples");
        let mut p = ok.clone();
        p.train.preset = "huge".into();
        assert_eq!(p.validate().unwrap_err().field, "rig.train.preset");
        let mut p = ok.clone();
        p.refine.step_scale = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.step_scale");
        let mut p = ok.clone();
        p.collect.chunk = Some(20_000);
        assert_eq!(p.validate().unwrap_err().field, "rig.collect.chunk");
        p.collect.chunk = Some(10);
        assert_eq!(p.validate().unwrap_err().field, "rig.collect.chunk");
        p.collect.chunk = Some(0);
        p.validate().unwrap();
        assert_eq!(p.collect.chunk(), 0);
        p.collect.chunk = None;
        assert_eq!(p.collect.chunk(), 1000);
        p.collect.samples = 300;
        assert_eq!(p.collect.chunk(), 300, "a short collection is one chunk");
        let mut p = ok.clone();
        p.refine.method = "hill_climb".into();
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.method");
        let mut p = ok.clone();
        assert!(p.refine.sim_to_real(), "the default refinement");
        p.validate().unwrap();
        assert_eq!(p.refine.per_round(), 5, "20 trials in 4 rounds");
        p.refine.trials = 2;
        p.validate().unwrap();
        assert_eq!(
            (p.refine.rounds(), p.refine.per_round()),
            (2, 1),
            "fewer trials than the default rounds: a round per trial"
        );
        p.refine.trials = 20;
        p.refine.rounds = Some(0);
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.rounds");
        p.refine.rounds = Some(p.refine.trials + 1);
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.rounds");
        p.refine.rounds = Some(4);
        p.refine.search_evaluations = 9;
        assert_eq!(
            p.validate().unwrap_err().field,
            "rig.refine.search_evaluations"
        );
        let mut p = ok.clone();
        p.refine.prune_margin = -0.1;
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.prune_margin");
        let mut p = ok.clone();
        p.confirm.repeats = 0;
        assert_eq!(p.validate().unwrap_err().field, "rig.confirm.repeats");
        let mut p = ok.clone();
        p.confirm.candidates = 0;
        assert_eq!(p.validate().unwrap_err().field, "rig.confirm.candidates");
        let mut p = ok.clone();
        p.confirm.max_repeats = Some(2);
        assert_eq!(p.validate().unwrap_err().field, "rig.confirm.max_repeats");
        p.confirm.max_repeats = Some(3);
        p.validate().unwrap();
        p.confirm.separation = -0.5;
        assert_eq!(p.validate().unwrap_err().field, "rig.confirm.separation");
        p.confirm.separation = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "rig.confirm.separation");
        let mut p = ok.clone();
        p.refine.width = 0.0;
        assert_eq!(p.validate().unwrap_err().field, "rig.refine.width");
        let mut p = ok.clone();
        p.train.relays = MAX_RELAYS + 1;
        assert_eq!(p.validate().unwrap_err().field, "rig.train.relays");
        p.train.relays = 8;
        p.validate().unwrap();
        p.train.gate = true;
        assert_eq!(p.validate().unwrap_err().field, "rig.train.relays");
        p.train.gate = false;
        p.train.preset = "paper".into();
        assert_eq!(p.validate().unwrap_err().field, "rig.train.relays");
        let mut p = ok.clone();
        p.model_check.panel = 2;
        assert_eq!(p.validate().unwrap_err().field, "rig.model_check.panel");
        p.model_check.panel = 101;
        assert_eq!(p.validate().unwrap_err().field, "rig.model_check.panel");
        p.model_check.panel = 3;
        p.model_check.repeats = 0;
        assert_eq!(p.validate().unwrap_err().field, "rig.model_check.repeats");
        p.model_check.repeats = 2;
        p.model_check.width = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "rig.model_check.width");
        p.model_check.width = 0.25;
        p.validate().unwrap();
        // the panel's 3 x 2 whole-reference runs are planned rig time
        assert_eq!(p.trials_planned(), 29 + 6);
        assert_eq!(p.trial_iterations_planned(1000, 400), 21 * 400 + 14 * 1000);
        let mut p = ok;
        p.id = "a b".into();
        assert_eq!(p.validate().unwrap_err().field, "rig.id");
    }
}

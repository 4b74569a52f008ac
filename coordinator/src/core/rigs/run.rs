//! A campaign's hardware side as stored and in memory: the phase, the
//! stored progress, the trial in flight.

use serde::{Deserialize, Serialize};
use twintune_campaign::RigPlan;
use twintune_optim::Optimizer;
use twintune_store::{CollectedSample, TraceRow};

use super::collect::{LearningPoint, first_target};
use super::refine::ConfirmProgress;
use crate::core::ConnId;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    #[default]
    Collect,
    Train,
    Optimize,
    Validate,
    Refine,
    Confirm,
    Check,
    Done,
}

/// What moves a rig campaign on. [`Phase::after`] is the one table of the
/// moves, and every change of phase goes through [`RigProgress::step`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// collect -> train: the collection (or a chunk of it) is stored.
    Collected,
    /// collect -> optimize: the rig's crystal has a fresh model already.
    FreshModel,
    /// train -> collect: the model still improves with more data.
    MoreData,
    /// train -> optimize: the model is trained.
    Trained,
    /// optimize -> validate: the simulated optimisers are done.
    Optimized,
    /// validate -> refine: the start and the simulated optimum are measured.
    Validated,
    /// refine -> train: a sim-to-real round's trials are over; the next
    /// round trains on their traces.
    RoundOver,
    /// train -> refine: a round's model and search came back.
    RoundSearched,
    /// refine -> confirm: refinement is over.
    Refined,
    /// confirm -> check: the leading candidates are re-run.
    Confirmed,
    /// validate, refine, confirm or check -> done: no trial is left.
    Finished,
}

impl Phase {
    /// Where `step` moves a campaign from `self`; `None`: it does not apply.
    pub fn after(self, step: Step) -> Option<Phase> {
        use Phase as P;
        use Step as S;
        Some(match (self, step) {
            (P::Collect, S::Collected) => P::Train,
            (P::Collect, S::FreshModel) => P::Optimize,
            (P::Train, S::MoreData) => P::Collect,
            (P::Train, S::Trained) => P::Optimize,
            (P::Optimize, S::Optimized) => P::Validate,
            (P::Validate, S::Validated) => P::Refine,
            (P::Refine, S::RoundOver) => P::Train,
            (P::Train, S::RoundSearched) => P::Refine,
            (P::Refine, S::Refined) => P::Confirm,
            (P::Confirm, S::Confirmed) => P::Check,
            (P::Validate | P::Refine | P::Confirm | P::Check, S::Finished) => P::Done,
            _ => return None,
        })
    }

    pub fn label(self) -> &'static str {
        match self {
            Phase::Collect => "collect",
            Phase::Train => "train",
            Phase::Optimize => "optimize",
            Phase::Validate => "validate",
            Phase::Refine => "refine",
            Phase::Confirm => "confirm",
            Phase::Check => "check",
            Phase::Done => "done",
        }
    }
}

/// What a rig trial is for; stored as its snake-case name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrialKind {
    /// P[0], the campaign's start, on the rig.
    Initial,
    /// The simulated optimum on the rig.
    Validate,
    /// A refinement candidate.
    Refine,
    /// A re-run of a leading candidate.
    Confirm,
    /// The winner on random plateaus.
    Check,
    /// A run of a controller of `[rig.model_check]`'s panel.
    ModelCheck,
}

impl TrialKind {
    pub fn label(self) -> &'static str {
        match self {
            TrialKind::Initial => "initial",
            TrialKind::Validate => "validate",
            TrialKind::Refine => "refine",
            TrialKind::Confirm => "confirm",
            TrialKind::Check => "check",
            TrialKind::ModelCheck => "model_check",
        }
    }
}

/// A trial dispatched and not yet answered, persisted at dispatch so that a
/// coordinator crash still leaves it recorded (as aborted) and never re-run
/// unasked.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PendingTrial {
    pub index: u64,
    pub phase: TrialKind,
    pub params: Vec<f64>,
    /// Refinement candidate id in the walk, to tell it the result.
    pub candidate: Option<twintune_optim::CandidateId>,
    /// A reference other than the campaign's (the check trial).
    #[serde(default)]
    pub reference: Option<twintune_control::ReferenceSpec>,
    /// The confirm stage's candidate this trial re-runs.
    #[serde(default)]
    pub confirm: Option<usize>,
    /// The agent stops the trial once its partial J exceeds this.
    #[serde(default)]
    pub prune_above: Option<f64>,
    /// Iterations when shorter than the campaign's (refinement trials).
    #[serde(default)]
    pub iterations: Option<u64>,
}

impl PendingTrial {
    /// The factor that puts this trial's J in whole-run units (`whole`
    /// iterations): J accumulates over the reference's periods.
    pub fn whole_run_scale(&self, whole: u64) -> f64 {
        whole as f64 / self.iterations.unwrap_or(whole) as f64
    }
}

/// The stored progress of the hardware phases (`CampaignRecord::rig`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigProgress {
    pub phase: Phase,
    pub crystal: String,
    pub dataset_id: String,
    pub model_id: String,
    /// The drift `model_id` fitted on the collection's rests, which the
    /// thermal law's trials take (a spec's own `drift` wins); none fitted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_drift: Option<twintune_control::ThermalDrift>,
    pub samples_collected: u64,
    /// The collection's current checkpoint (adaptive collection); 0 until
    /// the first one is set.
    pub collect_target: u64,
    /// The held-out error at each checkpoint so far.
    pub learning_curve: Vec<LearningPoint>,
    pub teacher_forced_error_pct: Option<f64>,
    pub free_run_error_pct: Option<f64>,
    /// Trials started so far; the next trial's index.
    pub trials_started: u64,
    pub trials_done: u64,
    pub initial_done: bool,
    pub validate_done: bool,
    pub check_done: bool,
    pub check_cost: Option<f64>,
    pub initial_cost: Option<f64>,
    pub validated_cost: Option<f64>,
    /// The simulated optimum the validation ran.
    pub validated_params: Vec<f64>,
    /// The refinement optimiser's state (`Optimizer` JSON).
    pub refine: Option<String>,
    /// `rig.refine.method = "sim_to_real"`: its rounds.
    pub sim_to_real: Option<super::sim_to_real::SimToReal>,
    pub running: Option<PendingTrial>,
    /// A trial to run again (abort policy `rerun`).
    pub rerun: Option<PendingTrial>,
    /// The confirm stage, once refinement is over.
    pub confirm: Option<ConfirmProgress>,
    /// `[rig.model_check]`: its panel, once drawn, and its runs.
    pub model_check: Option<PanelProgress>,
    /// Parameters of pruned trials: their cost is partial, they are never
    /// a candidate for confirmation.
    pub pruned_params: Vec<Vec<f64>>,
    /// Rig time spent: pulses of collection and iterations of trials
    /// (partial ones included; the pruned ones are `pruned_params`), and
    /// the rig's wall ms per iteration.
    pub collection_pulses: u64,
    pub trial_iterations: u64,
    pub iteration_ms: u64,
}

/// The model check's panel on the rig: the controllers (in panel order,
/// 0 the centre) and its runs so far. The runs themselves are trial
/// records of phase `model_check`; what the model predicts for the same
/// controllers, and the comparison, are the report's (the coordinator
/// does not link the model).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PanelProgress {
    pub controllers: Vec<Vec<f64>>,
    pub repeats: u64,
    /// Runs sent to the rig; run k is controller k mod N, so the repeats
    /// interleave (the rig meets each controller in several states).
    pub started: u64,
    /// Runs that ended, any way (done, failed, aborted).
    pub finished: u64,
}

impl PanelProgress {
    pub fn runs(&self) -> u64 {
        self.controllers.len() as u64 * self.repeats
    }

    /// The controller of the next run, counted as started; None when every
    /// run was sent.
    pub fn next(&mut self) -> Option<usize> {
        let n = self.controllers.len() as u64;
        if n == 0 || self.started >= self.runs() {
            return None;
        }
        let i = (self.started % n) as usize;
        self.started += 1;
        Some(i)
    }

    pub fn finished(&self) -> bool {
        self.finished >= self.runs()
    }
}

impl RigProgress {
    /// Moves the phase by `step`. A step that does not apply is a bug of
    /// the state machine: the phase stays, it is logged, and tests fail.
    pub fn step(&mut self, step: Step) {
        match self.phase.after(step) {
            Some(p) => self.phase = p,
            None => {
                debug_assert!(false, "no move {step:?} from {:?}", self.phase);
                tracing::error!(phase = ?self.phase, ?step, "a phase move that does not apply; the phase stays");
            }
        }
    }
}

/// A rig job in flight, in memory only: what it streamed so far.
pub(crate) enum JobState {
    Collect,
    Trial {
        rows: Vec<TraceRow>,
        started_unix_ms: u64,
    },
}

pub(crate) struct InFlight {
    pub job_id: String,
    pub state: JobState,
}

/// A campaign's hardware side, beside its optimisers.
pub struct RigRun {
    pub(crate) plan: RigPlan,
    pub(crate) progress: RigProgress,
    /// Samples collected so far (kept in memory until the collection ends).
    pub(crate) samples: Vec<CollectedSample>,
    /// The collected data, once stored, for the training job.
    pub(crate) dataset_csv: Option<std::sync::Arc<Vec<u8>>>,
    pub(crate) job: Option<InFlight>,
    /// Training job id and the worker connection holding it.
    pub(crate) train: Option<(String, ConnId)>,
    pub(crate) refine: Option<Optimizer>,
    /// Collection jobs in a row that a device error ended before any sample
    /// arrived (in memory: a restart starts counting again).
    pub(crate) collect_errors: u32,
}

/// Collection jobs in a row a device error may end with no sample before
/// the campaign fails: a link that drops for a moment is tried again, a
/// device that never answers is not tried for ever.
pub const MAX_COLLECT_ERRORS: u32 = 3;

impl RigRun {
    pub fn new(plan: RigPlan, progress: RigProgress) -> Result<RigRun, String> {
        let refine = match &progress.refine {
            Some(s) => {
                Some(Optimizer::from_json(s).map_err(|e| format!("stored refinement: {e}"))?)
            }
            None => None,
        };
        Ok(RigRun {
            plan,
            progress,
            samples: Vec::new(),
            dataset_csv: None,
            job: None,
            train: None,
            refine,
            collect_errors: 0,
        })
    }

    /// Whether the model check runs on the rig during the simulated phase
    /// (its panel around the start) and has runs left to send.
    pub fn panel_runs_now(&self) -> bool {
        let plan = &self.plan.model_check;
        self.progress.phase == Phase::Optimize
            && plan.panel > 0
            && plan.center == twintune_campaign::PanelCenter::Start
            && (self.progress.rerun.is_some()
                || self
                    .progress
                    .model_check
                    .as_ref()
                    .is_none_or(|m| m.started < m.runs()))
    }

    /// Samples collected, those stored and those still in memory.
    pub fn samples_collected(&self) -> u64 {
        self.progress
            .samples_collected
            .max(self.samples.len() as u64)
    }

    pub fn phase(&self) -> Phase {
        self.progress.phase
    }

    /// The collected dataset's artifact id ("" before the collection ends).
    pub fn dataset_id(&self) -> &str {
        &self.progress.dataset_id
    }

    /// The dataset a training job of this phase is given: the collection's,
    /// or the last sim-to-real round's.
    pub fn training_dataset_id(&self) -> &str {
        match &self.progress.sim_to_real {
            Some(s) if !s.dataset_id.is_empty() => &s.dataset_id,
            _ => &self.progress.dataset_id,
        }
    }

    /// The sample count the collection runs to now: its current checkpoint.
    pub fn collect_target(&self) -> u64 {
        match self.progress.collect_target {
            0 => first_target(self.plan.collect.chunk(), self.plan.collect.samples),
            t => t,
        }
    }

    /// Trials planned: the plan's upper bound until the confirm stage
    /// begins, then with the stage's own count (fewer candidates when
    /// refinement found fewer, and fewer rounds once its leader is clear).
    pub fn trials_planned(&self) -> u64 {
        self.plan.trials_planned() - self.unplanned_confirmations()
    }

    /// The rig iterations those trials run, at most (see
    /// [`RigPlan::trial_iterations_planned`]).
    pub fn trial_iterations_planned(&self, whole: u64, short: u64) -> u64 {
        self.plan.trial_iterations_planned(whole, short) - self.unplanned_confirmations() * whole
    }

    /// Confirmations in the plan's bound that the confirm stage, once it
    /// began, does not plan (any more).
    fn unplanned_confirmations(&self) -> u64 {
        let bound = self.plan.confirm.candidates * self.plan.confirm.max_repeats();
        self.progress
            .confirm
            .as_ref()
            .map_or(0, |c| bound.saturating_sub(c.total()))
    }

    /// The confirm stage's winner and the statistics of its re-runs.
    fn confirm_winner(&self) -> Option<(usize, twintune_control::RerunStats)> {
        self.progress.confirm.as_ref()?.winner()
    }

    pub fn confirmed(&self) -> Option<twintune_control::RerunStats> {
        self.confirm_winner().map(|w| w.1)
    }

    /// The best rig cost so far and its parameters: once confirmations
    /// finished, the confirmed winner with the mean of its re-runs; before,
    /// the refiner's incumbent (which starts at the validated optimum).
    pub fn final_best(&self) -> (Option<f64>, Vec<f64>) {
        if let (Some(confirm), Some((w, stats))) = (&self.progress.confirm, self.confirm_winner()) {
            return (Some(stats.mean_cost), confirm.candidates[w].params.clone());
        }
        if let Some((p, c)) = self.refine_best() {
            return (Some(c), p);
        }
        match self.progress.validated_cost {
            Some(c) => (Some(c), self.progress.validated_params.clone()),
            None => (None, Vec::new()),
        }
    }

    /// The stored dataset, for a training job after a coordinator restart.
    pub fn set_dataset(&mut self, csv: Vec<u8>) {
        self.dataset_csv = Some(std::sync::Arc::new(csv));
    }

    /// The samples stored by an unfinished collection, after a coordinator
    /// restart; the collection goes on from there.
    pub fn set_samples(&mut self, stored: &[CollectedSample]) {
        let wanted = self.plan.collect.samples as usize;
        self.samples = stored.iter().take(wanted).copied().collect();
        self.progress.samples_collected = self.samples.len() as u64;
    }

    /// The refinement's incumbent, whichever method runs it.
    pub(crate) fn refine_best(&self) -> Option<(Vec<f64>, f64)> {
        match &self.progress.sim_to_real {
            Some(s) => s.best(),
            None => self.refine.as_ref().and_then(|r| r.best()),
        }
    }

    /// The refinement's measured points, best first.
    pub(crate) fn refine_ranking(&self) -> Vec<Vec<f64>> {
        match &self.progress.sim_to_real {
            Some(s) => s.ranking(),
            None => self
                .refine
                .as_ref()
                .map(Optimizer::ranking)
                .unwrap_or_default(),
        }
    }

    /// Whether the refinement keeps the campaign's dataset in memory (its
    /// rounds extend it), so a restart must load it.
    pub fn needs_dataset(&self) -> bool {
        self.plan.refine.sim_to_real()
            && matches!(
                self.progress.phase,
                Phase::Train | Phase::Optimize | Phase::Validate | Phase::Refine
            )
    }

    pub(crate) fn save_refine(&mut self) {
        self.progress.refine = self.refine.as_ref().map(Optimizer::to_json);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STEPS: [Step; 11] = [
        Step::Collected,
        Step::FreshModel,
        Step::MoreData,
        Step::Trained,
        Step::Optimized,
        Step::Validated,
        Step::RoundOver,
        Step::RoundSearched,
        Step::Refined,
        Step::Confirmed,
        Step::Finished,
    ];

    #[test]
    fn a_campaign_moves_through_every_phase_only_as_the_table_says() {
        use Step::*;
        // adaptive collection, then a sim-to-real round, to the end
        let path = [
            Collected,
            MoreData,
            Collected,
            Trained,
            Optimized,
            Validated,
            RoundOver,
            RoundSearched,
            Refined,
            Confirmed,
            Finished,
        ];
        let mut p = Phase::Collect;
        for s in path {
            p = p
                .after(s)
                .unwrap_or_else(|| panic!("{s:?} does not apply in {p:?}"));
        }
        assert_eq!(p, Phase::Done);
        for s in STEPS {
            assert_eq!(
                Phase::Done.after(s),
                None,
                "{s:?} moved a finished campaign"
            );
        }
        assert_eq!(
            Phase::Collect.after(Optimized),
            None,
            "no step skips training"
        );
        assert_eq!(
            Phase::Optimize.after(Finished),
            None,
            "a rig campaign is done only after its rig trials"
        );
        let mut progress = RigProgress::default();
        progress.step(FreshModel);
        assert_eq!(progress.phase, Phase::Optimize);
    }
}

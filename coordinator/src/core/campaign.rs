//! One campaign as the state machine holds it: its stored record, spec and
//! optimisers, the candidates it has out, and its hardware side; and the
//! commits that write it back.

use std::collections::HashSet;
use twintune_campaign::{CampaignSpec, EvalContext, PlantSpec};
use twintune_control::{LawKind, LoopConfig, ThermalDrift};
use twintune_optim::{CandidateId, Optimizer, Score};
use twintune_store::{CampaignCommit, CampaignRecord, CampaignState, Commit, TrialRecord};

use super::now_ms;
use super::rigs::run::{Phase, RigProgress, RigRun};

pub struct Campaign {
    pub(super) record: CampaignRecord,
    pub(super) spec: CampaignSpec,
    pub(super) optimizers: Vec<Optimizer>,
    pub(super) applied: u64,
    pub(super) failed: u64,
    pub(super) context: EvalContext,
    /// Candidates in some batch, so they are not handed out twice.
    pub(super) inflight: HashSet<(usize, CandidateId)>,
    /// The hardware phases, for a campaign with a rig.
    pub(super) rig: Option<RigRun>,
}

impl Campaign {
    pub fn new(
        record: CampaignRecord,
        spec: CampaignSpec,
        optimizers: Vec<Optimizer>,
        applied: u64,
        failed: u64,
    ) -> Result<Self, String> {
        let rig = match &spec.rig {
            Some(plan) => {
                let progress: RigProgress = match &record.rig {
                    Some(v) => serde_json::from_value(v.clone())
                        .map_err(|e| format!("stored rig progress: {e}"))?,
                    None => RigProgress::default(),
                };
                Some(RigRun::new(plan.clone(), progress)?)
            }
            None => None,
        };
        let context = EvalContext::of(&record.id, &spec);
        let mut c = Campaign {
            record,
            spec,
            optimizers,
            applied,
            failed,
            context,
            inflight: HashSet::new(),
            rig,
        };
        if let Some((id, drift)) = c
            .rig
            .as_ref()
            .map(|r| (r.progress.model_id.clone(), r.progress.model_drift))
            .filter(|(id, _)| !id.is_empty())
        {
            c.set_model(&id, drift);
        }
        Ok(c)
    }

    pub fn state(&self) -> CampaignState {
        self.record.state
    }

    /// The stored trace context the campaign's spans join.
    pub fn trace_context(&self) -> &std::collections::BTreeMap<String, String> {
        &self.record.trace_context
    }

    pub fn rig_mut(&mut self) -> Option<&mut RigRun> {
        self.rig.as_mut()
    }

    /// Optimise on model `id` (the rig crystal's surrogate), and run the
    /// thermal law with the drift it fitted on the collection's rests (a
    /// calibration of the rig: the law takes it from its first reading,
    /// RESULTS.md "A measured drift in the law"), unless the spec gave one.
    pub fn set_model(&mut self, id: &str, drift: Option<ThermalDrift>) {
        if matches!(self.spec.plant, PlantSpec::FromRig) {
            self.context.plant = PlantSpec::Model { id: id.to_string() };
        }
        let law = &mut self.context.loop_config.law;
        if law.kind == LawKind::Thermal && self.spec.loop_config.law.drift.is_none() {
            law.drift = drift;
        }
    }

    /// The loop every evaluation and rig trial of the campaign runs: the
    /// spec's, with the model's drift where [`Self::set_model`] set one.
    pub fn loop_config(&self) -> &LoopConfig {
        &self.context.loop_config
    }

    pub fn phase(&self) -> Phase {
        match &self.rig {
            Some(r) => r.progress.phase,
            None if self.record.state == CampaignState::Running => Phase::Optimize,
            None => Phase::Done,
        }
    }

    pub fn budget(&self) -> u64 {
        self.optimizers.iter().map(|o| o.budget()).sum()
    }

    pub fn best(&self) -> Option<f64> {
        self.overall_best().map(|b| b.1.cost)
    }

    /// The best of all optimisers as they rank (feasible first, then cost;
    /// the lowest optimiser index on ties).
    pub fn overall_best(&self) -> Option<(Vec<f64>, Score)> {
        let mut best: Option<(Vec<f64>, Score)> = None;
        for b in self.optimizers.iter().filter_map(|o| o.best_score()) {
            if best.as_ref().is_none_or(|o| b.1.better_than(&o.1)) {
                best = Some(b);
            }
        }
        best
    }

    pub fn record(&self) -> &CampaignRecord {
        &self.record
    }

    pub fn spec(&self) -> &CampaignSpec {
        &self.spec
    }

    pub fn optimizers(&self) -> &[Optimizer] {
        &self.optimizers
    }

    /// Evaluations applied so far, failed ones included.
    pub fn applied(&self) -> u64 {
        self.applied
    }

    pub fn failed(&self) -> u64 {
        self.failed
    }

    /// The hardware side, for a campaign with a rig.
    pub fn rig(&self) -> Option<&RigRun> {
        self.rig.as_ref()
    }

    pub(super) fn running(&self) -> bool {
        self.record.state == CampaignState::Running
    }

    /// Whether its simulated candidates may be handed out now.
    pub(super) fn simulating(&self) -> bool {
        self.running() && self.phase() == Phase::Optimize
    }
}

pub(super) fn campaign_commit(c: &Campaign) -> CampaignCommit {
    CampaignCommit {
        record: Some(c.record.clone()),
        ..campaign_counts(c)
    }
}

/// A commit of the campaign that changes nothing but what is added to it;
/// it carries the counts because a store writes them with every commit.
pub(super) fn campaign_counts(c: &Campaign) -> CampaignCommit {
    CampaignCommit {
        id: c.record.id.clone(),
        applied: c.applied,
        failed: c.failed,
        ..CampaignCommit::default()
    }
}

/// Writes the campaign's rig progress into its record and returns the commit.
pub(super) fn commit_progress(c: &mut Campaign, trials: Vec<TrialRecord>) -> Commit {
    if let Some(run) = &mut c.rig {
        run.save_refine();
        c.record.rig = Some(serde_json::to_value(&run.progress).expect("progress serialises"));
    }
    c.record.updated_unix_ms = now_ms();
    let mut cc = campaign_commit(c);
    cc.trials = trials;
    Commit {
        campaigns: vec![cc],
        ..Commit::default()
    }
}

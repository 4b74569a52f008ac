//! The hardware phases of a campaign (the paper's phases 1, 5 and 6) as part
//! of the scheduling state machine: which job a rig runs next, what a job's
//! result changes, and what a lost rig leaves behind. Free of network and
//! storage like the rest of [`crate::core`]; every change comes back as a
//! [`Commit`] for the server to persist in order.
//!
//! Phases: `collect` (skipped when the rig's crystal has a fresh model) ->
//! `train` (a worker job) -> `optimize` (the simulated chains and
//! populations) -> `validate` (P[0], then the simulated optimum, on the rig)
//! -> `refine` (`rig.refine.method` on the rig, trials pruned once they
//! cannot win) -> `confirm` (the leading candidates re-run, interleaved; the
//! best mean wins) -> `check` (the winner on random plateaus) -> `done`.
//! The transitions are in [`next_trial`]; the refiner and the confirm
//! stage's bookkeeping in [`crate::refine`].

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use twintune_campaign::{AbortPolicy, RigPlan};
use twintune_control::Rerun;
use twintune_control::RunMetrics;
use twintune_optim::{Evaluation, Optimizer};
use twintune_proto::pb;
use twintune_store::{
    ArtifactInfo, ArtifactKind, CampaignCommit, CampaignState, CollectedSample, Commit,
    CrystalModel, RigInfo, SampleChunk, TraceRow, TrialRecord, TrialState,
};

use crate::collect::{LearningPoint, first_target, next_target};
use crate::core::{Campaign, ConnId, Core, now_ms};
use crate::refine::{ConfirmProgress, pruned_estimate, start_refiner};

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

impl Phase {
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

/// A trial dispatched and not yet answered, persisted at dispatch so that a
/// coordinator crash still leaves it recorded (as aborted) and never re-run
/// unasked.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PendingTrial {
    pub index: u64,
    /// "initial", "validate", "refine", "confirm", "check".
    pub phase: String,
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

/// The stored progress of the hardware phases (`CampaignRecord::rig`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RigProgress {
    pub phase: Phase,
    pub crystal: String,
    pub dataset_id: String,
    pub model_id: String,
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
    pub running: Option<PendingTrial>,
    /// A trial to run again (abort policy `rerun`).
    pub rerun: Option<PendingTrial>,
    /// The confirm stage, once refinement is over.
    pub confirm: Option<ConfirmProgress>,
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
    pub plan: RigPlan,
    pub progress: RigProgress,
    /// Samples collected so far (kept in memory until the collection ends).
    pub(crate) samples: Vec<CollectedSample>,
    /// The collected data, once stored, for the training job.
    pub(crate) dataset_csv: Option<std::sync::Arc<Vec<u8>>>,
    pub(crate) job: Option<InFlight>,
    /// Training job id and the worker connection holding it.
    pub(crate) train: Option<(String, ConnId)>,
    pub(crate) refine: Option<Optimizer>,
}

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
        })
    }

    pub fn to_pb(&self) -> pb::RigProgress {
        let p = &self.progress;
        let (final_cost, final_params) = self.final_best();
        let confirmed = self.confirmed();
        pb::RigProgress {
            rig_id: self.plan.id.clone(),
            crystal: p.crystal.clone(),
            dataset_id: p.dataset_id.clone(),
            model_id: p.model_id.clone(),
            samples_collected: p.samples_collected.max(self.samples.len() as u64),
            samples_wanted: self.plan.collect.samples,
            teacher_forced_error_pct: p.teacher_forced_error_pct,
            free_run_error_pct: p.free_run_error_pct,
            trials_done: p.trials_done,
            trials_planned: self.plan.trials_planned(),
            initial_cost: p.initial_cost,
            validated_cost: p.validated_cost,
            final_cost,
            final_params,
            check_cost: p.check_cost,
            learning_curve: p
                .learning_curve
                .iter()
                .map(|l| pb::LearningPoint {
                    samples: l.samples,
                    free_run_error_pct: l.free_run_error_pct,
                    free_run_error_se_pct: l.free_run_error_se_pct,
                    gain_pct: l.gain_pct,
                    gain_se_pct: l.gain_se_pct,
                    kept_earlier: l.kept_earlier,
                })
                .collect(),
            final_cost_sd: confirmed.map(|s| s.sd_cost),
            final_runs: confirmed.map_or(0, |s| s.runs),
            collection_pulses: p.collection_pulses,
            trial_iterations: p.trial_iterations,
            pruned_trials: p.pruned_params.len() as u64,
            iteration_ms: p.iteration_ms,
        }
    }

    /// The sample count the collection runs to now: its current checkpoint.
    pub fn collect_target(&self) -> u64 {
        match self.progress.collect_target {
            0 => first_target(self.plan.collect.chunk(), self.plan.collect.samples),
            t => t,
        }
    }

    /// The confirm stage's winner and the statistics of its re-runs.
    fn confirm_winner(&self) -> Option<(usize, twintune_control::RerunStats)> {
        self.progress.confirm.as_ref()?.winner()
    }

    fn confirmed(&self) -> Option<twintune_control::RerunStats> {
        self.confirm_winner().map(|w| w.1)
    }

    /// The best rig cost so far and its parameters: once confirmations
    /// finished, the confirmed winner with the mean of its re-runs; before,
    /// the refiner's incumbent (which starts at the validated optimum).
    pub fn final_best(&self) -> (Option<f64>, Vec<f64>) {
        if let (Some(confirm), Some((w, stats))) = (&self.progress.confirm, self.confirm_winner()) {
            return (Some(stats.mean_cost), confirm.candidates[w].params.clone());
        }
        if let Some((p, c)) = self.refine.as_ref().and_then(|r| r.best()) {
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

    fn save_refine(&mut self) {
        self.progress.refine = self.refine.as_ref().map(Optimizer::to_json);
    }
}

/// A rig agent known to the coordinator.
pub struct RigEntry {
    pub info: RigInfo,
    /// The live session, if connected.
    pub conn: Option<ConnId>,
    pub telemetry: Option<pb::RigTelemetry>,
    /// (campaign, job id) of the job the rig runs.
    pub busy: Option<(String, String)>,
}

impl RigEntry {
    pub fn state_label(&self, core: &Core) -> String {
        if self.conn.is_none() {
            return "offline".into();
        }
        if self.telemetry.as_ref().is_some_and(|t| t.estopped) && self.busy.is_none() {
            return "e-stopped".into();
        }
        let Some((cid, _)) = &self.busy else {
            return "idle".into();
        };
        let Some(run) = core.campaigns.get(cid).and_then(|c| c.rig.as_ref()) else {
            return "idle".into();
        };
        match run.progress.phase {
            Phase::Collect => format!(
                "collecting {}/{}",
                run.samples.len(),
                run.plan.collect.samples
            ),
            _ => format!(
                "trial {} of {}",
                run.progress.trials_started,
                run.plan.trials_planned()
            ),
        }
    }

    pub fn to_pb(&self, core: &Core) -> pb::RigStatus {
        pb::RigStatus {
            rig_id: self.info.id.clone(),
            device_id: self.info.device_id.clone(),
            firmware: self.info.firmware.clone(),
            crystal: self.info.crystal.clone(),
            limits: Some(pb::RigLimits {
                vmax_volts: self.info.vmax_volts,
                min_interval_ms: self.info.min_interval_ms,
                max_pulses_per_trial: self.info.max_pulses_per_trial,
            }),
            state: self.state_label(core),
            campaign_id: self.busy.as_ref().map(|b| b.0.clone()).unwrap_or_default(),
            last_seen_unix_ms: self.info.last_seen_unix_ms,
            telemetry: self.telemetry.clone(),
            online: self.conn.is_some(),
        }
    }
}

fn campaign_commit(c: &Campaign) -> CampaignCommit {
    CampaignCommit {
        record: Some(c.record.clone()),
        ..campaign_counts(c)
    }
}

/// A commit of the campaign that changes nothing but what is added to it;
/// it carries the counts because a store writes them with every commit.
fn campaign_counts(c: &Campaign) -> CampaignCommit {
    CampaignCommit {
        id: c.record.id.clone(),
        applied: c.applied,
        failed: c.failed,
        ..CampaignCommit::default()
    }
}

/// Writes the campaign's rig progress into its record and returns the commit.
fn commit_progress(c: &mut Campaign, trials: Vec<TrialRecord>) -> Commit {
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

fn dataset_csv(samples: &[CollectedSample]) -> Vec<u8> {
    let mut out = String::from("voltage_v,position_um,t_ms\n");
    for s in samples {
        out.push_str(&format!("{},{},{}\n", s.voltage_v, s.position_um, s.t_ms));
    }
    out.into_bytes()
}

/// The rows as stored; a row with a non-finite value (a broken sensor, a bad
/// agent) is dropped: JSON has no NaN, and the trace must load again.
fn trace_rows(rows: &[pb::TraceRow]) -> impl Iterator<Item = TraceRow> + '_ {
    rows.iter()
        .filter(|r| r.r_um.is_finite() && r.y_um.is_finite() && r.u_volts.is_finite())
        .map(|r| TraceRow {
            r_um: r.r_um,
            y_um: r.y_um,
            u_volts: r.u_volts,
            event: r.event,
        })
}

impl Core {
    /// The campaigns waiting on rig `rig`, oldest first: trials for one rig
    /// queue in campaign order.
    fn rig_queue(&self, rig: &str) -> Vec<String> {
        let mut ids: Vec<(&u64, &String)> = self
            .campaigns
            .values()
            .filter(|c| {
                c.record.state == CampaignState::Running
                    && c.rig.as_ref().is_some_and(|r| {
                        r.plan.id == rig
                            && matches!(
                                r.progress.phase,
                                Phase::Collect
                                    | Phase::Validate
                                    | Phase::Refine
                                    | Phase::Confirm
                                    | Phase::Check
                            )
                    })
            })
            .map(|c| (&c.record.created_unix_ms, &c.record.id))
            .collect();
        ids.sort();
        ids.into_iter().map(|(_, id)| id.clone()).collect()
    }

    /// A rig agent registered on connection `conn` (a returning rig replaces
    /// its old session).
    pub fn rig_connected(&mut self, info: RigInfo, conn: ConnId) {
        let id = info.id.clone();
        let entry = self.rigs.entry(id).or_insert(RigEntry {
            info: info.clone(),
            conn: None,
            telemetry: None,
            busy: None,
        });
        entry.info = info;
        entry.conn = Some(conn);
        entry.telemetry = None;
        entry.busy = None;
    }

    pub fn rig_telemetry(&mut self, rig: &str, conn: ConnId, t: pb::RigTelemetry) {
        if let Some(e) = self.rigs.get_mut(rig)
            && e.conn == Some(conn)
        {
            e.telemetry = Some(t);
            e.info.last_seen_unix_ms = now_ms();
        }
    }

    /// The next job for rig `rig` on connection `conn`, with the commit that
    /// records it (a trial is stored as running before it is sent).
    pub fn rig_job(&mut self, rig: &str, conn: ConnId) -> Option<(pb::RigJob, Commit)> {
        if self.draining {
            return None;
        }
        let entry = self.rigs.get(rig)?;
        if entry.conn != Some(conn) || entry.busy.is_some() {
            return None;
        }
        let info = entry.info.clone();
        for cid in self.rig_queue(rig) {
            let job_id = format!("{}-r{}", self.epoch, self.next_batch);
            let fresh = self.fresh_model(&info.crystal, &cid);
            let c = self.campaigns.get_mut(&cid).expect("queued");
            let Some(out) = next_rig_job(c, &info, &job_id, fresh) else {
                continue;
            };
            self.next_batch += 1;
            match out {
                Next::Job(job, commit) => {
                    self.rigs.get_mut(rig).expect("checked").busy = Some((cid, job_id));
                    return Some((job, commit));
                }
                Next::Changed(commit) => {
                    // A phase moved on without a job (a fresh model was found,
                    // the campaign failed); the caller persists it and asks again.
                    return Some((pb::RigJob::default(), commit));
                }
            }
        }
        None
    }

    fn fresh_model(&self, crystal: &str, campaign: &str) -> Option<CrystalModel> {
        let c = self.campaigns.get(campaign)?;
        let plan = &c.rig.as_ref()?.plan;
        let m = self.crystal_models.get(crystal)?;
        let max_age_ms = plan.rebuild_after_days * 86_400_000.0;
        let age_ms = now_ms().saturating_sub(m.trained_unix_ms) as f64;
        (age_ms <= max_age_ms).then(|| m.clone())
    }

    /// Samples a collection streamed; returns the commit that stores them
    /// (a collection is hours of pulses on a real rig: a coordinator restart
    /// resumes it from what is stored instead of starting again).
    pub fn rig_collect_progress(&mut self, rig: &str, p: &pb::CollectProgress) -> Option<Commit> {
        let cid = self.rigs.get(rig)?.busy.as_ref()?.0.clone();
        let run = self.job_run(rig, &p.job_id)?;
        if !matches!(run.job.as_ref().map(|j| &j.state), Some(JobState::Collect)) {
            return None;
        }
        let room = (run.collect_target() as usize).saturating_sub(run.samples.len());
        // A non-finite sample would poison the dataset and the model.
        let finite: Vec<CollectedSample> = p
            .samples
            .iter()
            .filter(|x| x.voltage_v.is_finite() && x.position_um.is_finite())
            .take(room)
            .map(CollectedSample::from)
            .collect();
        if finite.is_empty() {
            return None;
        }
        let chunk = SampleChunk {
            start: run.samples.len() as u64,
            samples: finite.clone(),
        };
        run.progress.collection_pulses += finite.len() as u64;
        run.samples.extend(finite);
        // The counts go with every campaign commit (they are absolute).
        let c = self.campaigns.get(&cid)?;
        Some(Commit {
            campaigns: vec![CampaignCommit {
                samples: vec![chunk],
                ..campaign_counts(c)
            }],
            ..Commit::default()
        })
    }

    pub fn rig_trial_progress(&mut self, rig: &str, p: &pb::TrialProgress) {
        if let Some(run) = self.job_run(rig, &p.job_id)
            && let Some(InFlight {
                state: JobState::Trial { rows, .. },
                ..
            }) = &mut run.job
        {
            rows.extend(trace_rows(&p.rows));
        }
    }

    fn job_run(&mut self, rig: &str, job_id: &str) -> Option<&mut RigRun> {
        let (cid, jid) = self.rigs.get(rig)?.busy.clone()?;
        if jid != job_id {
            return None;
        }
        let run = self.campaigns.get_mut(&cid)?.rig.as_mut()?;
        run.job
            .as_ref()
            .is_some_and(|j| j.job_id == job_id)
            .then_some(run)
    }

    /// Applies a job's result; an unknown or stale job id changes nothing.
    pub fn rig_result(&mut self, rig: &str, r: &pb::JobResult) -> Option<(String, Commit)> {
        self.job_run(rig, &r.job_id)?;
        let (cid, _) = self.rigs.get_mut(rig)?.busy.take()?;
        let c = self.campaigns.get_mut(&cid)?;
        let run = c.rig.as_mut()?;
        let job = run.job.take()?;
        let commit = match job.state {
            JobState::Collect => {
                if !r.error.is_empty() {
                    fail(c, format!("collection on rig {rig} failed: {}", r.error))
                } else {
                    finish_collect(c)
                }
            }
            JobState::Trial {
                rows,
                started_unix_ms,
            } => {
                let finite = r.cost.is_finite()
                    && r.metrics.as_ref().is_none_or(|m| {
                        m.mean_abs_error_um.is_finite()
                            && m.plateau_end_error_um.is_finite()
                            && m.sum_abs_u.is_finite()
                    });
                let prunable = run
                    .progress
                    .running
                    .as_ref()
                    .is_some_and(|t| t.prune_above.is_some());
                let error = if r.error.is_empty() && !finite {
                    format!("rig {rig} reported a non-finite cost or metric")
                } else if r.error.is_empty() && r.pruned && !prunable {
                    format!("rig {rig} pruned a trial that was sent without a prune limit")
                } else {
                    r.error.clone()
                };
                let (state, cost, metrics) = if error.is_empty() {
                    let m = r
                        .metrics
                        .as_ref()
                        .map(|m| twintune_proto::metrics_from_pb(r.cost, m));
                    let state = if r.pruned {
                        TrialState::Pruned
                    } else {
                        TrialState::Done
                    };
                    (state, Some(r.cost), m)
                } else {
                    (TrialState::Failed, None, None)
                };
                finish_trial(c, state, cost, metrics, error, rows, started_unix_ms)
            }
        };
        Some((cid, commit))
    }

    /// A rig's session ended: its job is aborted (a trial is stored with its
    /// partial trace; a collection keeps what arrived and resumes later).
    pub fn rig_lost(&mut self, rig: &str, conn: ConnId) -> Option<(String, Commit)> {
        let entry = self.rigs.get_mut(rig)?;
        if entry.conn != Some(conn) {
            return None;
        }
        entry.conn = None;
        entry.info.last_seen_unix_ms = now_ms();
        let (cid, _) = entry.busy.take()?;
        let c = self.campaigns.get_mut(&cid)?;
        let run = c.rig.as_mut()?;
        let job = run.job.take()?;
        let commit = match job.state {
            JobState::Collect => {
                run.progress.samples_collected = run.samples.len() as u64;
                commit_progress(c, vec![])
            }
            JobState::Trial {
                rows,
                started_unix_ms,
            } => finish_trial(
                c,
                TrialState::Aborted,
                None,
                None,
                format!("rig {rig} was lost mid-trial; the trial was stopped"),
                rows,
                started_unix_ms,
            ),
        };
        Some((cid, commit))
    }

    /// A training job for a worker on `conn`, if a campaign waits for one.
    pub fn train_job(&mut self, conn: ConnId) -> Option<pb::TrainJob> {
        if self.draining {
            return None;
        }
        let epoch = self.epoch.clone();
        for c in self.campaigns.values_mut() {
            if c.record.state != CampaignState::Running {
                continue;
            }
            let Some(run) = c.rig.as_mut() else { continue };
            if run.progress.phase != Phase::Train || run.train.is_some() {
                continue;
            }
            let Some(csv) = run.dataset_csv.clone() else {
                continue;
            };
            let job_id = format!("{epoch}-t{}", self.next_batch);
            self.next_batch += 1;
            run.train = Some((job_id.clone(), conn));
            let plan = &run.plan.train;
            return Some(pb::TrainJob {
                job_id,
                campaign_id: c.record.id.clone(),
                dataset_csv: csv.as_ref().clone(),
                preset: plan.preset.clone(),
                epochs: plan.epochs,
                seed: plan.seed,
                holdout_fraction: plan.holdout_fraction,
                // what the last chunk bought, against the checkpoint before
                compare_samples: run.progress.learning_curve.last().map_or(0, |l| l.samples),
            });
        }
        None
    }

    /// Training jobs held by a worker that left go back to the queue.
    pub fn release_train(&mut self, conn: ConnId) -> usize {
        let mut n = 0;
        for c in self.campaigns.values_mut() {
            if let Some(run) = c.rig.as_mut()
                && run.train.as_ref().is_some_and(|(_, k)| *k == conn)
            {
                run.train = None;
                n += 1;
            }
        }
        n
    }

    /// Applies a training result: the model is stored, becomes the crystal's
    /// current model, and the campaign optimises on it.
    pub fn train_result(&mut self, r: &pb::TrainResult) -> Option<(String, Commit)> {
        let (cid, c) = self.campaigns.iter_mut().find(|(_, c)| {
            c.rig
                .as_ref()
                .and_then(|run| run.train.as_ref())
                .is_some_and(|(j, _)| *j == r.job_id)
        })?;
        let cid = cid.clone();
        let run = c.rig.as_mut().expect("found by its rig run");
        run.train = None;
        if !r.error.is_empty() {
            return Some((cid, fail(c, format!("training failed: {}", r.error))));
        }
        if r.model.is_empty() || !twintune_campaign::rig::valid_label(&r.model_id) {
            let msg = format!("training returned no usable model (id {:?})", r.model_id);
            return Some((cid, fail(c, msg)));
        }
        let run = c.rig.as_mut().expect("checked");
        run.progress.learning_curve.push(LearningPoint {
            samples: run.progress.samples_collected,
            free_run_error_pct: r.free_run_error_pct,
            free_run_error_se_pct: r.free_run_error_se_pct,
            gain_pct: r.compared.then_some(r.gain_pct),
            gain_se_pct: r.compared.then_some(r.gain_se_pct),
            kept_earlier: r.kept_earlier,
        });
        if let Some(next) = next_target(
            &run.progress.learning_curve,
            run.plan.collect.chunk(),
            run.plan.collect.samples,
        ) {
            tracing::info!(
                campaign = %cid,
                samples = run.progress.samples_collected,
                free_run_error_pct = r.free_run_error_pct,
                se = r.free_run_error_se_pct,
                next,
                "the model still improves with more data: collecting more"
            );
            run.progress.collect_target = next;
            run.progress.phase = Phase::Collect;
            run.dataset_csv = None;
            return Some((cid, commit_progress(c, vec![])));
        }
        let id = r.model_id.clone();
        let now = now_ms();
        let run = c.rig.as_mut().expect("checked");
        // kept for more chunks until now; the dataset artifact holds them
        let adaptive_samples = !run.samples.is_empty();
        run.samples = Vec::new();
        run.progress.model_id = id.clone();
        run.progress.teacher_forced_error_pct = Some(r.teacher_forced_error_pct);
        run.progress.free_run_error_pct = Some(r.free_run_error_pct);
        run.progress.phase = Phase::Optimize;
        run.dataset_csv = None;
        let crystal = run.progress.crystal.clone();
        let labels = BTreeMap::from([
            ("crystal".to_string(), crystal.clone()),
            ("rig".to_string(), run.plan.id.clone()),
            ("campaign".to_string(), cid.clone()),
            ("dataset".to_string(), run.progress.dataset_id.clone()),
        ]);
        let model = CrystalModel {
            crystal: crystal.clone(),
            model_id: id.clone(),
            dataset_id: run.progress.dataset_id.clone(),
            rig_id: run.plan.id.clone(),
            trained_unix_ms: now,
            teacher_forced_error_pct: r.teacher_forced_error_pct,
            free_run_error_pct: r.free_run_error_pct,
        };
        self.crystal_models.insert(crystal.clone(), model.clone());
        c.set_model(&id);
        let mut commit = commit_progress(c, vec![]);
        if adaptive_samples {
            for cc in &mut commit.campaigns {
                cc.drop_samples = true;
            }
        }
        commit.artifacts.push((
            ArtifactInfo {
                kind: ArtifactKind::Model,
                id,
                size: r.model.len() as u64,
                name: format!("{crystal} (rig {})", model.rig_id),
                created_unix_ms: now,
                labels,
            },
            r.model.clone(),
        ));
        commit.crystal_models.push(model);
        Some((cid, commit))
    }

    /// The optimisers of campaign `cid` are all done: a rig campaign goes on
    /// to validation instead of finishing.
    pub(crate) fn optimizers_done(&mut self, cid: &str) -> bool {
        let Some(c) = self.campaigns.get_mut(cid) else {
            return false;
        };
        let Some(run) = c.rig.as_mut() else {
            return false;
        };
        if run.progress.phase == Phase::Optimize {
            run.progress.phase = Phase::Validate;
            run.progress.validated_params = c
                .optimizers
                .iter()
                .filter_map(|o| o.best())
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|b| b.0)
                .unwrap_or_else(|| c.spec.start.to_array().to_vec());
            c.record.rig = Some(serde_json::to_value(&run.progress).expect("progress serialises"));
        }
        true
    }

    pub fn rigs_pb(&self, stored: Vec<RigInfo>) -> Vec<pb::RigStatus> {
        let mut out: BTreeMap<String, pb::RigStatus> = BTreeMap::new();
        for info in stored {
            let e = RigEntry {
                info,
                conn: None,
                telemetry: None,
                busy: None,
            };
            out.insert(e.info.id.clone(), e.to_pb(self));
        }
        for (id, e) in &self.rigs {
            out.insert(id.clone(), e.to_pb(self));
        }
        out.into_values().collect()
    }
}

/// What a campaign wants of a rig now.
enum Next {
    Job(pb::RigJob, Commit),
    Changed(Commit),
}

fn fail(c: &mut Campaign, message: String) -> Commit {
    tracing::warn!(campaign = %c.record.id, %message, "campaign failed");
    c.record.state = CampaignState::Failed;
    c.record.message = message;
    commit_progress(c, vec![])
}

fn next_rig_job(
    c: &mut Campaign,
    rig: &RigInfo,
    job_id: &str,
    fresh: Option<CrystalModel>,
) -> Option<Next> {
    let run = c.rig.as_mut()?;
    if run.job.is_some() {
        return None;
    }
    run.progress.iteration_ms = rig.iteration_ms;
    if run.progress.crystal.is_empty() || run.progress.phase == Phase::Collect {
        run.progress.crystal = rig.crystal.clone();
    }
    if run.plan.collect.vmax_volts > rig.vmax_volts + 1e-9 && run.progress.phase == Phase::Collect {
        // The agent would clamp; say so rather than collect a narrower range silently.
        tracing::info!(rig = %rig.id, wanted = run.plan.collect.vmax_volts, limit = rig.vmax_volts, "collection voltage clamped to the rig's limit");
    }
    let job = match run.progress.phase {
        Phase::Collect => {
            // (a collection under way keeps going: its own model comes)
            if let Some(m) = fresh.filter(|_| run.progress.learning_curve.is_empty()) {
                tracing::info!(campaign = %c.record.id, crystal = %m.crystal, model = %m.model_id, "fresh model for the rig's crystal, skipping collect and train");
                run.progress.model_id = m.model_id.clone();
                run.progress.dataset_id = m.dataset_id.clone();
                run.progress.teacher_forced_error_pct = Some(m.teacher_forced_error_pct);
                run.progress.free_run_error_pct = Some(m.free_run_error_pct);
                run.progress.phase = Phase::Optimize;
                c.set_model(&m.model_id);
                return Some(Next::Changed(commit_progress(c, vec![])));
            }
            let have = run.samples.len() as u64;
            let target = run.collect_target();
            run.progress.collect_target = target;
            run.job = Some(InFlight {
                job_id: job_id.to_string(),
                state: JobState::Collect,
            });
            pb::rig_job::Job::Collect(pb::CollectJob {
                samples: target.saturating_sub(have).max(1),
                vmax_volts: run.plan.collect.vmax_volts.min(rig.vmax_volts),
                // A resumed collection draws new voltages, not the same ones again.
                seed: run.plan.collect.seed.wrapping_add(have),
            })
        }
        Phase::Validate | Phase::Refine | Phase::Confirm | Phase::Check => {
            if c.spec.loop_config.law.vmax_volts > rig.vmax_volts + 1e-9 {
                let msg = format!(
                    "loop.vmax_volts {} V is above rig {}'s limit of {} V",
                    c.spec.loop_config.law.vmax_volts, rig.id, rig.vmax_volts
                );
                return Some(Next::Changed(fail(c, msg)));
            }
            let run = c.rig.as_mut().expect("checked");
            let Some(trial) = next_trial(run, &c.spec, c.spec.seed) else {
                // Nothing left to try: the campaign is done.
                run.progress.phase = Phase::Done;
                c.record.state = CampaignState::Done;
                return Some(Next::Changed(commit_progress(c, vec![])));
            };
            let params = trial.params.clone();
            let prune_above = trial.prune_above;
            let iterations = trial.iterations.unwrap_or(c.spec.iterations as u64);
            let reference = trial
                .reference
                .clone()
                .unwrap_or_else(|| c.spec.reference.clone());
            let record = TrialRecord {
                index: trial.index,
                phase: trial.phase.clone(),
                rig_id: rig.id.clone(),
                params: params.clone(),
                state: TrialState::Running,
                cost: None,
                metrics: None,
                message: String::new(),
                started_unix_ms: now_ms(),
                finished_unix_ms: 0,
                trace: vec![],
            };
            run.progress.trials_started = trial.index + 1;
            run.progress.running = Some(trial);
            run.job = Some(InFlight {
                job_id: job_id.to_string(),
                state: JobState::Trial {
                    rows: vec![],
                    started_unix_ms: record.started_unix_ms,
                },
            });
            let commit = commit_progress(c, vec![record]);
            let job = pb::RigJob {
                job_id: job_id.to_string(),
                campaign_id: c.record.id.clone(),
                job: Some(pb::rig_job::Job::Trial(pb::TrialJob {
                    params,
                    reference: Some(
                        (&reference)
                            .try_into()
                            .expect("validated spec has a wire reference"),
                    ),
                    iterations,
                    r#loop: Some((&c.spec.loop_config).into()),
                    prune_above,
                })),
            };
            return Some(Next::Job(job, commit));
        }
        _ => return None,
    };
    let commit = commit_progress(c, vec![]);
    Some(Next::Job(
        pb::RigJob {
            job_id: job_id.to_string(),
            campaign_id: c.record.id.clone(),
            job: Some(job),
        },
        commit,
    ))
}

/// The next trial of the rig phases, or None when they are over; moves
/// the phase on as each one ends (validate -> refine -> confirm -> check).
fn next_trial(
    run: &mut RigRun,
    spec: &twintune_campaign::CampaignSpec,
    seed: u64,
) -> Option<PendingTrial> {
    let index = run.progress.trials_started;
    if let Some(mut t) = run.progress.rerun.take() {
        t.index = index;
        return Some(t);
    }
    let trial = |phase: &str, params: Vec<f64>| PendingTrial {
        index,
        phase: phase.into(),
        params,
        candidate: None,
        reference: None,
        confirm: None,
        prune_above: None,
        iterations: None,
    };
    if run.progress.phase == Phase::Validate {
        if run.plan.initial_trial && !run.progress.initial_done {
            return Some(trial("initial", spec.start.to_array().to_vec()));
        }
        if !run.progress.validate_done {
            return Some(trial("validate", run.progress.validated_params.clone()));
        }
        start_refine(run, spec, seed);
    }
    if run.progress.phase == Phase::Refine {
        // The refiner's costs are in whole-run units; a shorter trial's J
        // is compared after scaling by its share of the run.
        let (whole, short) = (spec.iterations as f64, spec.refine_iterations() as f64);
        let limit = match run.refine.as_ref().and_then(|r| r.best()) {
            Some((_, best)) if run.plan.refine.prune => {
                Some(best * (1.0 + run.plan.refine.prune_margin) * short / whole)
            }
            _ => None,
        };
        if let Some(r) = run.refine.as_mut()
            && !r.is_done()
            && let Some(cand) = r.ask().into_iter().next()
        {
            return Some(PendingTrial {
                candidate: Some(cand.id),
                prune_above: limit.filter(|l| l.is_finite()),
                iterations: (short < whole).then_some(short as u64),
                ..trial("refine", cand.params)
            });
        }
        start_confirm(run);
    }
    if run.progress.phase == Phase::Confirm {
        if let Some(confirm) = run.progress.confirm.as_mut()
            && let Some(i) = confirm.next()
        {
            confirm.started += 1;
            let params = confirm.candidates[i].params.clone();
            return Some(PendingTrial {
                confirm: Some(i),
                ..trial("confirm", params)
            });
        }
        if run.progress.confirm.as_ref().is_some_and(|c| !c.finished()) {
            // A confirmation is still out (cannot happen with one trial at a
            // time, but never move on past an unrecorded re-run).
            return None;
        }
        run.progress.phase = Phase::Check;
    }
    if run.progress.phase == Phase::Check && run.plan.check_trial && !run.progress.check_done {
        let (_, params) = run.final_best();
        if params.is_empty() {
            return None;
        }
        return Some(PendingTrial {
            reference: Some(check_reference(spec)),
            ..trial("check", params)
        });
    }
    None
}

/// The confirm stage's candidates, once refinement is over.
fn start_confirm(run: &mut RigRun) {
    run.progress.phase = Phase::Confirm;
    let refined = run.refine.as_ref().and_then(|r| r.best()).map(|b| b.0);
    let ranking = run
        .refine
        .as_ref()
        .map(Optimizer::ranking)
        .unwrap_or_default();
    let simulated = if run.progress.validated_cost.is_some() {
        run.progress.validated_params.clone()
    } else {
        Vec::new()
    };
    let confirm = ConfirmProgress::new(
        &run.plan.confirm,
        refined.as_deref(),
        &simulated,
        &ranking,
        &run.progress.pruned_params,
    );
    tracing::info!(
        rig = %run.plan.id,
        candidates = confirm.candidates.len(),
        repeats = confirm.repeats,
        "refinement over, confirming the leading candidates"
    );
    run.progress.confirm = Some(confirm);
}

/// Random plateaus over the campaign reference's range, holds between a
/// tenth and a half of the reference's own plateau length.
fn check_reference(spec: &twintune_campaign::CampaignSpec) -> twintune_control::ReferenceSpec {
    use twintune_control::{Reference, ReferenceSpec};
    let (lo, hi, hold) = match Reference::build(&spec.reference, spec.iterations) {
        Ok(r) => {
            let v = r.values_um();
            let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let plateaus = r.plateau_ends().len().max(1);
            (lo, hi, (spec.iterations / plateaus).max(4))
        }
        Err(_) => (40.0, 100.0, 100),
    };
    let (lo, hi) = if hi > lo {
        (lo, hi)
    } else {
        (lo - 10.0, lo + 10.0)
    };
    ReferenceSpec::RandomPlateaus {
        low_um: lo,
        high_um: hi,
        min_hold: (hold / 2).max(2),
        max_hold: (hold * 3 / 2).max(3),
        seed: spec.seed ^ 0x13,
    }
}

/// The refiner from the validated optimum, its first point answered by the
/// validation trial itself (no repeat on the hardware).
fn start_refine(run: &mut RigRun, spec: &twintune_campaign::CampaignSpec, seed: u64) {
    run.progress.phase = Phase::Refine;
    let Some(cost) = run.progress.validated_cost else {
        // Validation gave no cost (failed or aborted under `skip`): refining
        // from an unmeasured point would re-run it, so refinement is skipped.
        tracing::warn!(rig = %run.plan.id, "no validated cost, refinement skipped");
        run.refine = None;
        return;
    };
    if run.plan.refine.trials == 0 {
        run.refine = None;
        return;
    }
    let bounds = spec.bounds.to_bounds().expect("validated bounds");
    match start_refiner(
        &run.plan.refine,
        &bounds,
        &run.progress.validated_params,
        cost,
        seed,
    ) {
        Ok(r) => run.refine = Some(r),
        Err(e) => tracing::warn!(error = %e, "refinement could not start"),
    }
}

fn finish_collect(c: &mut Campaign) -> Commit {
    let run = c.rig.as_mut().expect("rig campaign");
    let csv = dataset_csv(&run.samples);
    let id = hex::encode(Sha256::digest(&csv));
    let now = now_ms();
    let info = ArtifactInfo {
        kind: ArtifactKind::Dataset,
        id: id.clone(),
        size: csv.len() as u64,
        name: format!(
            "{} samples from rig {} ({})",
            run.samples.len(),
            run.plan.id,
            run.progress.crystal
        ),
        created_unix_ms: now,
        labels: BTreeMap::from([
            ("rig".to_string(), run.plan.id.clone()),
            ("crystal".to_string(), run.progress.crystal.clone()),
            ("campaign".to_string(), c.record.id.clone()),
        ]),
    };
    run.progress.dataset_id = id;
    run.progress.samples_collected = run.samples.len() as u64;
    run.progress.phase = Phase::Train;
    // The last checkpoint: nothing more will be collected.
    let last = run.collect_target() >= run.plan.collect.samples;
    if last {
        run.samples = Vec::new();
    }
    let csv = std::sync::Arc::new(csv);
    run.dataset_csv = Some(csv.clone());
    let mut commit = commit_progress(c, vec![]);
    // the dataset is stored with this same commit, so the samples it was
    // made of can go (loaded only while collecting, see service.rs); an
    // adaptive collection keeps them until its model is good enough
    for cc in &mut commit.campaigns {
        cc.drop_samples = last;
    }
    commit.artifacts.push((info, csv.as_ref().clone()));
    commit
}

fn finish_trial(
    c: &mut Campaign,
    state: TrialState,
    cost: Option<f64>,
    metrics: Option<RunMetrics>,
    message: String,
    rows: Vec<TraceRow>,
    started_unix_ms: u64,
) -> Commit {
    let run = c.rig.as_mut().expect("rig campaign");
    let Some(trial) = run.progress.running.take() else {
        return Commit::default();
    };
    run.progress.trials_done += 1;
    let ran = metrics
        .as_ref()
        .map_or(0, |m| m.iterations)
        .max(rows.len() as u64);
    run.progress.trial_iterations += ran;
    let aborted = state == TrialState::Aborted;
    let rerun = aborted && run.plan.abort_policy == AbortPolicy::Rerun;
    if rerun {
        run.progress.rerun = Some(trial.clone());
    } else {
        match trial.phase.as_str() {
            "initial" => {
                run.progress.initial_done = true;
                run.progress.initial_cost = cost;
            }
            "validate" => {
                run.progress.validate_done = true;
                run.progress.validated_cost = cost;
            }
            "check" => {
                run.progress.check_done = true;
                run.progress.check_cost = cost;
            }
            "confirm" => {
                let rerun = match (state, cost, &metrics) {
                    (TrialState::Done, Some(_), Some(m)) => Some(Rerun::from(m)),
                    _ => None,
                };
                if let (Some(confirm), Some(i)) = (run.progress.confirm.as_mut(), trial.confirm) {
                    confirm.record(i, rerun);
                }
            }
            _ => {
                // in whole-run units, like the validation trial it started from
                let whole = c.spec.iterations as u64;
                let scale = whole as f64 / trial.iterations.unwrap_or(whole) as f64;
                let told = match (state, cost, trial.prune_above) {
                    (TrialState::Pruned, Some(partial), Some(limit)) => {
                        run.progress.pruned_params.push(trial.params.clone());
                        pruned_estimate(partial, ran, whole, limit * scale)
                    }
                    (TrialState::Done, Some(c), _) => c * scale,
                    _ => f64::NAN,
                };
                if let (Some(r), Some(id)) = (run.refine.as_mut(), trial.candidate) {
                    r.tell(&[Evaluation { id, cost: told }]);
                }
            }
        }
    }
    tracing::info!(
        campaign = %c.record.id,
        trial = trial.index,
        phase = %trial.phase,
        ?state,
        cost,
        "rig trial finished"
    );
    let record = TrialRecord {
        index: trial.index,
        phase: trial.phase,
        rig_id: run.plan.id.clone(),
        params: trial.params,
        state,
        cost,
        metrics: metrics.map(|m| serde_json::to_value(m).expect("metrics serialise")),
        message,
        started_unix_ms,
        finished_unix_ms: now_ms(),
        trace: rows,
    };
    commit_progress(c, vec![record])
}

/// Aborts a trial left running by a coordinator that crashed: it is stored
/// aborted (its trace was in that coordinator's memory) and, like any
/// aborted trial, run again only if the policy says so.
pub(crate) fn recover(c: &mut Campaign) -> Option<Commit> {
    let run = c.rig.as_mut()?;
    run.progress.running.as_ref()?;
    let started = now_ms();
    Some(finish_trial(
        c,
        TrialState::Aborted,
        None,
        None,
        "the coordinator restarted mid-trial; the trial was stopped".into(),
        vec![],
        started,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};
    use twintune_campaign::{CampaignSpec, CollectPlan, PlantSpec, RefinePlan};
    use twintune_store::CampaignRecord;

    fn spec(policy: AbortPolicy) -> CampaignSpec {
        CampaignSpec {
            plant: PlantSpec::FromRig,
            seed: 5,
            rig: Some(RigPlan {
                id: "rig-a".into(),
                abort_policy: policy,
                collect: CollectPlan {
                    samples: 120,
                    ..CollectPlan::default()
                },
                refine: RefinePlan {
                    trials: 3,
                    method: "random_walk".into(),
                    ..RefinePlan::default()
                },
                ..RigPlan::default()
            }),
            ..crate::core::tests::spec(2, 3)
        }
    }

    fn core_with(spec: CampaignSpec) -> Core {
        let opts = spec.optimizers().unwrap();
        let record = CampaignRecord {
            id: "c".into(),
            name: "rig".into(),
            state: CampaignState::Running,
            spec: serde_json::to_value(&spec).unwrap(),
            budget: opts.iter().map(|o| o.budget()).sum(),
            created_unix_ms: 1,
            updated_unix_ms: 1,
            message: String::new(),
            trace_context: Default::default(),
            rig: None,
        };
        let mut core = Core::new(64, Duration::from_secs(5));
        core.insert(Campaign::new(record, spec, opts, 0, 0).unwrap());
        core.rig_connected(rig_info(), 9);
        core
    }

    fn rig_info() -> RigInfo {
        RigInfo {
            id: "rig-a".into(),
            device_id: "dev-a".into(),
            firmware: "1".into(),
            crystal: "xtal-a".into(),
            vmax_volts: 400.0,
            min_interval_ms: 500,
            max_pulses_per_trial: 5000,
            iteration_ms: 3000,
            last_seen_unix_ms: 0,
        }
    }

    fn job(core: &mut Core) -> pb::RigJob {
        loop {
            let (job, _) = core.rig_job("rig-a", 9).expect("a job");
            if job.job.is_some() {
                return job;
            }
        }
    }

    fn samples(n: usize) -> Vec<pb::Sample> {
        (0..n)
            .map(|i| pb::Sample {
                voltage_v: 100.0,
                position_um: i as f64,
                t_ms: i as u64,
            })
            .collect()
    }

    /// Collect and train, ending in the optimize phase.
    fn collect_and_train(core: &mut Core) {
        let j = job(core);
        let Some(pb::rig_job::Job::Collect(cj)) = &j.job else {
            panic!("first job is the collection: {j:?}")
        };
        assert_eq!(cj.samples, 120);
        core.rig_collect_progress(
            "rig-a",
            &pb::CollectProgress {
                job_id: j.job_id.clone(),
                samples: samples(120),
            },
        );
        let (_, commit) = core
            .rig_result(
                "rig-a",
                &pb::JobResult {
                    job_id: j.job_id.clone(),
                    ..Default::default()
                },
            )
            .unwrap();
        let (info, data) = &commit.artifacts[0];
        assert_eq!(info.kind, ArtifactKind::Dataset);
        assert_eq!(info.labels["rig"], "rig-a");
        assert_eq!(info.labels["crystal"], "xtal-a");
        assert_eq!(data.iter().filter(|b| **b == b'\n').count(), 121);
        assert!(
            commit.campaigns.iter().all(|c| c.drop_samples),
            "the commit that stores the dataset deletes its samples"
        );
        assert_eq!(core.campaigns["c"].phase(), Phase::Train);
        assert!(
            core.lease(1, Instant::now()).is_none(),
            "no simulation before a model"
        );
        let t = core.train_job(1).expect("training job");
        assert!(core.train_job(2).is_none(), "one training job per campaign");
        let (_, commit) = core
            .train_result(&pb::TrainResult {
                job_id: t.job_id,
                model: vec![1, 2, 3],
                model_id: "m1".into(),
                teacher_forced_error_pct: 0.5,
                free_run_error_pct: 1.5,
                free_run_error_se_pct: 0.1,
                error: String::new(),
                ..Default::default()
            })
            .unwrap();
        assert_eq!(commit.crystal_models[0].crystal, "xtal-a");
        assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
    }

    fn optimize(core: &mut Core) {
        while let Some(b) = core.lease(1, Instant::now()) {
            assert_eq!(
                b.contexts[0].plant.as_ref().unwrap().plant,
                Some(pb::plant_spec::Plant::ModelId("m1".into()))
            );
            let r: Vec<pb::CandidateResult> = b
                .tasks
                .iter()
                .map(|t| pb::CandidateResult {
                    task: t.task,
                    cost: 100.0 + t.params[0],
                    ..Default::default()
                })
                .collect();
            core.complete(&b.batch_id, &r);
        }
        assert_eq!(core.campaigns["c"].phase(), Phase::Validate);
    }

    fn trial_result(core: &mut Core, j: &pb::RigJob, cost: f64) -> Commit {
        trial_result_pruned(core, j, cost, false)
    }

    fn trial_result_pruned(core: &mut Core, j: &pb::RigJob, cost: f64, pruned: bool) -> Commit {
        core.rig_trial_progress(
            "rig-a",
            &pb::TrialProgress {
                job_id: j.job_id.clone(),
                rows: vec![pb::TraceRow::default(); 4],
            },
        );
        core.rig_result(
            "rig-a",
            &pb::JobResult {
                job_id: j.job_id.clone(),
                cost,
                metrics: Some(pb::CandidateMetrics {
                    iterations: if pruned { 4 } else { 40 },
                    events: 2,
                    plateau_end_error_um: 0.1,
                    ..Default::default()
                }),
                error: String::new(),
                pruned,
            },
        )
        .unwrap()
        .1
    }

    fn trial_of(j: &pb::RigJob) -> Option<&pb::TrialJob> {
        match &j.job {
            Some(pb::rig_job::Job::Trial(t)) => Some(t),
            _ => None,
        }
    }

    /// The next trial job, skipping phase moves that dispatch nothing.
    fn next_trial_job(core: &mut Core) -> Option<pb::RigJob> {
        loop {
            let (j, _) = core.rig_job("rig-a", 9)?;
            if trial_of(&j).is_some() {
                return Some(j);
            }
        }
    }

    #[test]
    fn non_finite_rows_are_dropped_and_a_non_finite_cost_fails_the_trial() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let (j, _) = core.rig_job("rig-a", 9).expect("the first trial");
        let nan_row = pb::TraceRow {
            y_um: f64::NAN,
            ..Default::default()
        };
        core.rig_trial_progress(
            "rig-a",
            &pb::TrialProgress {
                job_id: j.job_id.clone(),
                rows: vec![pb::TraceRow::default(), nan_row, pb::TraceRow::default()],
            },
        );
        let (_, commit) = core
            .rig_result(
                "rig-a",
                &pb::JobResult {
                    job_id: j.job_id.clone(),
                    cost: f64::NAN,
                    ..Default::default()
                },
            )
            .unwrap();
        let stored = &commit.campaigns[0].trials[0];
        assert_eq!(stored.state, TrialState::Failed);
        assert!(stored.message.contains("non-finite"), "{}", stored.message);
        assert_eq!(stored.trace.len(), 2, "the NaN row is not stored");
        // What is stored loads again (JSON has no NaN).
        let json = serde_json::to_string(stored).unwrap();
        let back: twintune_store::TrialRecord = serde_json::from_str(&json).unwrap();
        assert_eq!(&back, stored);
    }

    #[test]
    fn campaign_runs_every_phase_and_keeps_the_best_confirmed_mean() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let mut phases = Vec::new();
        let mut sent: Vec<(String, Vec<f64>, Option<f64>)> = Vec::new();
        // initial, validate, three refine trials (250 and 200 accepted), then
        // re-runs: the refined point (luckily 200 in refinement) costs 260,
        // 270, 280 when it runs again, the simulated optimum 250, 255, 245.
        let mut costs = [
            500.0, 300.0, 250.0, 400.0, 200.0, 260.0, 250.0, 270.0, 255.0, 280.0, 245.0, 900.0,
        ]
        .into_iter();
        while let Some(j) = next_trial_job(&mut core) {
            let t = trial_of(&j).unwrap();
            assert_eq!(t.params.len(), 8);
            assert!(
                core.rig_job("rig-a", 9).is_none(),
                "one job at a time per rig"
            );
            let commit = trial_result(&mut core, &j, costs.next().unwrap());
            let stored = &commit.campaigns[0].trials[0];
            assert_eq!(stored.state, TrialState::Done);
            assert_eq!(stored.trace.len(), 4);
            phases.push(stored.phase.clone());
            sent.push((stored.phase.clone(), t.params.clone(), t.prune_above));
        }
        assert_eq!(
            phases,
            [
                "initial", "validate", "refine", "refine", "refine", "confirm", "confirm",
                "confirm", "confirm", "confirm", "confirm", "check"
            ]
        );
        let validated = sent[1].1.clone();
        let refined = sent[4].1.clone();
        let confirms: Vec<&Vec<f64>> = sent
            .iter()
            .filter(|s| s.0 == "confirm")
            .map(|s| &s.1)
            .collect();
        assert_eq!(
            confirms,
            [
                &refined, &validated, &refined, &validated, &refined, &validated
            ],
            "interleaved, the refined best first"
        );
        assert!(
            sent.iter()
                .filter(|s| s.0 == "refine")
                .all(|s| s.2.is_some()),
            "refinement trials carry a prune limit"
        );
        assert!(
            sent.iter()
                .filter(|s| s.0 != "refine")
                .all(|s| s.2.is_none()),
            "confirmations and the other trials are never pruned"
        );
        // the first refine trial is limited by the validated cost, + 25 %
        assert_eq!(sent[2].2, Some(300.0 * 1.25));
        let c = &core.campaigns["c"];
        assert_eq!(c.record.state, CampaignState::Done);
        let p = c.rig.as_ref().unwrap().to_pb();
        assert_eq!(p.initial_cost, Some(500.0));
        assert_eq!(p.validated_cost, Some(300.0));
        assert_eq!(
            p.final_cost,
            Some(250.0),
            "the best mean of re-runs, not the luckiest refinement trial (200)"
        );
        assert_eq!(p.final_params, validated);
        assert_eq!(p.final_runs, 3);
        assert!((p.final_cost_sd.unwrap() - 5.0).abs() < 1e-9);
        assert_eq!(sent[11].1, validated, "the check runs the confirmed winner");
        assert_eq!(p.trials_done, 12);
        assert_eq!(p.trials_planned, 12);
        assert_eq!(p.collection_pulses, 120);
        assert_eq!(p.trial_iterations, 12 * 40);
        assert_eq!(p.iteration_ms, 3000);
        let check = &c.rig.as_ref().unwrap().progress;
        assert_eq!(
            check.check_cost,
            Some(900.0),
            "the check does not change the final cost"
        );
    }

    #[test]
    fn adaptive_collection_collects_in_chunks_until_the_model_stops_improving() {
        let mut sp = spec(AbortPolicy::Skip);
        let plan = sp.rig.as_mut().unwrap();
        plan.collect.samples = 400;
        plan.collect.chunk = Some(100);
        let mut core = core_with(sp);
        // held-out errors at 100, 200, 300 samples: the third chunk gains
        // 0.05 against a standard error of 0.14: stop there
        let mut errors = [(8.0, 0.1), (4.0, 0.1), (3.95, 0.1)].into_iter();
        let mut asked = Vec::new();
        loop {
            let j = job(&mut core);
            let Some(pb::rig_job::Job::Collect(cj)) = &j.job else {
                break;
            };
            asked.push(cj.samples);
            let have = core.campaigns["c"].rig.as_ref().unwrap().samples.len();
            let mut chunk = samples(cj.samples as usize);
            for (k, s) in chunk.iter_mut().enumerate() {
                s.position_um = (have + k) as f64;
            }
            core.rig_collect_progress(
                "rig-a",
                &pb::CollectProgress {
                    job_id: j.job_id.clone(),
                    samples: chunk,
                },
            )
            .unwrap();
            let (_, commit) = core
                .rig_result(
                    "rig-a",
                    &pb::JobResult {
                        job_id: j.job_id.clone(),
                        ..Default::default()
                    },
                )
                .unwrap();
            let (info, data) = &commit.artifacts[0];
            assert_eq!(info.kind, ArtifactKind::Dataset);
            assert_eq!(
                data.iter().filter(|b| **b == b'\n').count(),
                have + cj.samples as usize + 1,
                "each checkpoint's dataset holds everything collected so far"
            );
            assert!(
                commit.campaigns.iter().all(|c| !c.drop_samples),
                "the samples stay stored while more may be collected"
            );
            let t = core.train_job(1).expect("training after each chunk");
            let (err, se) = errors.next().unwrap();
            let (_, commit) = core
                .train_result(&pb::TrainResult {
                    job_id: t.job_id,
                    model: vec![1, 2, 3, asked.len() as u8],
                    model_id: format!("m{}", asked.len()),
                    teacher_forced_error_pct: 0.5,
                    free_run_error_pct: err,
                    free_run_error_se_pct: se,
                    error: String::new(),
                    ..Default::default()
                })
                .unwrap();
            let phase = core.campaigns["c"].phase();
            if phase == Phase::Optimize {
                assert_eq!(commit.artifacts.len(), 1, "only the final model is stored");
                assert_eq!(commit.crystal_models.len(), 1);
                assert!(commit.campaigns.iter().all(|c| c.drop_samples));
                break;
            }
            assert_eq!(phase, Phase::Collect);
            assert!(commit.artifacts.is_empty() && commit.crystal_models.is_empty());
        }
        assert_eq!(asked, [100, 100, 100], "stopped below the cap of 400");
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        let p = run.to_pb();
        assert_eq!(p.samples_collected, 300);
        assert_eq!(p.collection_pulses, 300);
        assert_eq!(p.model_id, "m3");
        assert_eq!(
            p.learning_curve
                .iter()
                .map(|l| l.samples)
                .collect::<Vec<_>>(),
            [100, 200, 300]
        );
    }

    #[test]
    fn a_pruned_trial_is_stored_as_pruned_and_never_confirmed_or_completed() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let mut pruned_params = None;
        let mut n = 0;
        while let Some(j) = next_trial_job(&mut core) {
            let t = trial_of(&j).unwrap().clone();
            n += 1;
            // the first refinement trial stops at its limit
            let prune = n == 3;
            if prune {
                assert!(t.prune_above.is_some());
                pruned_params = Some(t.params.clone());
            }
            let cost = if prune { 380.0 } else { 300.0 };
            let commit = trial_result_pruned(&mut core, &j, cost, prune);
            let stored = &commit.campaigns[0].trials[0];
            if prune {
                assert_eq!(stored.state, TrialState::Pruned);
                assert_eq!(stored.trace.len(), 4, "the partial trace is kept");
                assert_eq!(stored.cost, Some(380.0), "the partial cost is kept");
            } else {
                assert_eq!(stored.state, TrialState::Done);
                assert_ne!(
                    Some(&stored.params),
                    pruned_params.as_ref().filter(|_| stored.phase == "confirm")
                );
            }
        }
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        assert_eq!(run.to_pb().pruned_trials, 1);
        let confirm = run.progress.confirm.as_ref().unwrap();
        assert!(
            confirm
                .candidates
                .iter()
                .all(|c| Some(&c.params) != pruned_params.as_ref()),
            "a pruned point is never a candidate"
        );
        // its partial iterations count as rig time
        let p = run.to_pb();
        assert_eq!(p.trial_iterations, (n - 1) * 40 + 4);
    }

    #[test]
    fn refinement_trials_run_two_periods_and_are_scored_at_the_whole_length() {
        let mut sp = spec(AbortPolicy::Skip);
        sp.iterations = 100; // five periods of 20
        let mut core = core_with(sp);
        collect_and_train(&mut core);
        optimize(&mut core);
        let mut sent = Vec::new();
        // initial 500, validate 300 over 100 iterations; a refinement trial
        // of 40 iterations costing 100 is 250 over the whole run: accepted
        let mut costs = [500.0, 300.0, 100.0, 200.0, 200.0].into_iter();
        while let Some(j) = next_trial_job(&mut core) {
            let t = trial_of(&j).unwrap().clone();
            let phase = core.campaigns["c"]
                .rig
                .as_ref()
                .unwrap()
                .progress
                .running
                .as_ref()
                .unwrap()
                .phase
                .clone();
            trial_result(&mut core, &j, costs.next().unwrap_or(280.0));
            sent.push((phase, t.iterations, t.prune_above));
        }
        for (phase, iterations, limit) in &sent {
            if phase == "refine" {
                assert_eq!(*iterations, 40, "two periods");
                assert!(limit.is_some());
            } else {
                assert_eq!(*iterations, 100, "{phase} runs the whole reference");
            }
        }
        // the first refinement's limit: 300 * 1.25 over 40 of 100 iterations
        assert!((sent[2].2.unwrap() - 300.0 * 1.25 * 0.4).abs() < 1e-9);
        // the second's: the accepted 250 (100 scaled), + 25 %, scaled back
        assert!((sent[3].2.unwrap() - 250.0 * 1.25 * 0.4).abs() < 1e-9);
    }

    #[test]
    fn a_pruned_result_for_a_trial_sent_without_a_limit_fails_it() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let j = next_trial_job(&mut core).unwrap();
        assert_eq!(
            trial_of(&j).unwrap().prune_above,
            None,
            "P[0] is not pruned"
        );
        let commit = trial_result_pruned(&mut core, &j, 10.0, true);
        let stored = &commit.campaigns[0].trials[0];
        assert_eq!(stored.state, TrialState::Failed);
        assert!(
            stored.message.contains("without a prune limit"),
            "{}",
            stored.message
        );
    }

    #[test]
    fn a_restart_during_confirm_resumes_without_re_running_a_finished_confirmation() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let mut sent: Vec<(u64, String)> = Vec::new();
        let mut confirms_done = 0;
        // run until two confirmations are done and a third is on the rig
        loop {
            let j = next_trial_job(&mut core).unwrap();
            let phase = core.campaigns["c"]
                .rig
                .as_ref()
                .unwrap()
                .progress
                .running
                .as_ref()
                .unwrap()
                .phase
                .clone();
            if phase == "confirm" && confirms_done == 2 {
                break;
            }
            // each trial cheaper than the last: refinement moves, two candidates
            let t = trial_result(&mut core, &j, 400.0 - sent.len() as f64);
            sent.push((t.campaigns[0].trials[0].index, phase.clone()));
            if phase == "confirm" {
                confirms_done += 1;
            }
        }
        // A new coordinator from what was stored (the record is what every
        // commit wrote), the running confirmation left aborted.
        let old = &core.campaigns["c"];
        let (record, spec) = (old.record.clone(), old.spec.clone());
        let opts = old.optimizers.clone();
        let mut c = Campaign::new(record, spec, opts, old.applied, old.failed).unwrap();
        let commit = recover(&mut c).expect("the running trial is aborted");
        let aborted = &commit.campaigns[0].trials[0];
        assert_eq!(aborted.state, TrialState::Aborted);
        assert_eq!(aborted.phase, "confirm");
        let mut core = Core::new(64, Duration::from_secs(5));
        core.insert(c);
        core.rig_connected(rig_info(), 9);
        let mut after = Vec::new();
        while let Some(j) = next_trial_job(&mut core) {
            let phase = core.campaigns["c"]
                .rig
                .as_ref()
                .unwrap()
                .progress
                .running
                .as_ref()
                .unwrap()
                .phase
                .clone();
            let t = trial_result(&mut core, &j, 300.0);
            after.push((t.campaigns[0].trials[0].index, phase));
        }
        let confirms_after = after.iter().filter(|a| a.1 == "confirm").count();
        assert_eq!(
            confirms_after, 3,
            "of six confirmations two were done and one aborted: three are left"
        );
        assert!(
            after.iter().all(|a| a.0 > sent.last().unwrap().0 + 1),
            "new trial indices only"
        );
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        let confirm = run.progress.confirm.as_ref().unwrap();
        assert_eq!(confirm.started, 6);
        assert_eq!(
            confirm
                .candidates
                .iter()
                .map(|c| c.runs.len())
                .sum::<usize>(),
            6
        );
        assert_eq!(
            confirm
                .candidates
                .iter()
                .flat_map(|c| &c.runs)
                .filter(|r| r.is_none())
                .count(),
            1,
            "the aborted confirmation is recorded as such, not run again"
        );
        assert_eq!(core.campaigns["c"].record.state, CampaignState::Done);
    }

    #[test]
    fn a_lost_rig_aborts_its_trial_once_and_the_campaign_waits_for_it() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        let j = job(&mut core);
        core.rig_trial_progress(
            "rig-a",
            &pb::TrialProgress {
                job_id: j.job_id.clone(),
                rows: vec![pb::TraceRow::default(); 3],
            },
        );
        let (_, commit) = core.rig_lost("rig-a", 9).unwrap();
        let t = &commit.campaigns[0].trials[0];
        assert_eq!(t.state, TrialState::Aborted);
        assert_eq!(t.phase, "initial");
        assert_eq!(t.trace.len(), 3, "the partial trace is kept");
        assert!(
            core.rig_job("rig-a", 9).is_none(),
            "offline rig gets nothing"
        );
        // Its late result is ignored.
        assert!(
            core.rig_result(
                "rig-a",
                &pb::JobResult {
                    job_id: j.job_id,
                    ..Default::default()
                }
            )
            .is_none()
        );
        core.rig_connected(rig_info(), 10);
        let (next, _) = core.rig_job("rig-a", 10).unwrap();
        let Some(pb::rig_job::Job::Trial(_)) = &next.job else {
            panic!("a trial")
        };
        let p = core.campaigns["c"].rig.as_ref().unwrap();
        assert_eq!(
            p.progress.running.as_ref().unwrap().phase,
            "validate",
            "skip: not re-run"
        );
        assert_eq!(p.progress.initial_cost, None);
    }

    #[test]
    fn collected_samples_are_committed_as_they_arrive_and_a_restart_resumes_from_them() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        let j = job(&mut core);
        // (a store overwrites the counts with those of any commit)
        core.campaigns.get_mut("c").unwrap().applied = 7;
        let mut stored: Vec<SampleChunk> = Vec::new();
        for k in 0..2 {
            let mut chunk = samples(30);
            chunk[0].position_um = f64::NAN; // dropped, never stored
            let commit = core
                .rig_collect_progress(
                    "rig-a",
                    &pb::CollectProgress {
                        job_id: j.job_id.clone(),
                        samples: chunk,
                    },
                )
                .expect("samples to store");
            let c = &commit.campaigns[0];
            assert_eq!(c.id, "c");
            assert_eq!(
                (c.applied, c.failed),
                (7, 0),
                "the counts a store writes with every commit are the campaign's"
            );
            assert!(c.record.is_none());
            assert_eq!(c.samples.len(), 1);
            assert_eq!(c.samples[0].start, 29 * k, "absolute start index");
            assert_eq!(c.samples[0].samples.len(), 29);
            assert!(!c.drop_samples, "a chunk mid-collection keeps the rest");
            stored.extend(c.samples.iter().cloned());
        }
        // a stale job id stores nothing
        assert!(
            core.rig_collect_progress(
                "rig-a",
                &pb::CollectProgress {
                    job_id: "old".into(),
                    samples: samples(5),
                },
            )
            .is_none()
        );
        // A new coordinator: the campaign as stored, its samples from the store.
        let mut core = core_with(spec(AbortPolicy::Skip));
        let all: Vec<CollectedSample> = stored.iter().flat_map(|c| c.samples.clone()).collect();
        core.campaigns
            .get_mut("c")
            .unwrap()
            .rig
            .as_mut()
            .unwrap()
            .set_samples(&all);
        let j = job(&mut core);
        let Some(pb::rig_job::Job::Collect(cj)) = &j.job else {
            panic!("the collection goes on: {j:?}")
        };
        assert_eq!(cj.samples, 120 - 58, "only what is missing");
        let run = core.campaigns["c"].rig.as_ref().unwrap();
        assert_eq!(run.to_pb().samples_collected, 58);
    }

    #[test]
    fn rerun_policy_tries_the_aborted_parameters_again_as_a_new_trial() {
        let mut core = core_with(spec(AbortPolicy::Rerun));
        collect_and_train(&mut core);
        optimize(&mut core);
        let j = job(&mut core);
        core.rig_lost("rig-a", 9).unwrap();
        core.rig_connected(rig_info(), 10);
        let (_, commit) = core.rig_job("rig-a", 10).unwrap();
        let t = &commit.campaigns[0].trials[0];
        assert_eq!(t.index, 1, "a new trial, the aborted one stays as it was");
        assert_eq!(t.phase, "initial");
        let Some(pb::rig_job::Job::Trial(first)) = j.job else {
            panic!()
        };
        assert_eq!(t.params, first.params);
    }

    #[test]
    fn a_fresh_model_of_the_crystal_skips_collection_and_training() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        core.crystal_models.insert(
            "xtal-a".into(),
            CrystalModel {
                crystal: "xtal-a".into(),
                model_id: "old".into(),
                dataset_id: "d".into(),
                rig_id: "rig-a".into(),
                trained_unix_ms: now_ms() - 1000,
                teacher_forced_error_pct: 1.0,
                free_run_error_pct: 2.0,
            },
        );
        let (j, _) = core.rig_job("rig-a", 9).unwrap();
        assert!(j.job.is_none());
        assert_eq!(core.campaigns["c"].phase(), Phase::Optimize);
        assert_eq!(
            core.campaigns["c"].rig.as_ref().unwrap().progress.model_id,
            "old"
        );
        // Too old for a campaign that rebuilds after 0 days.
        let mut s = spec(AbortPolicy::Skip);
        s.rig.as_mut().unwrap().rebuild_after_days = 0.0;
        let mut core2 = core_with(s);
        core2.crystal_models = core.crystal_models.clone();
        let j = job(&mut core2);
        assert!(matches!(j.job, Some(pb::rig_job::Job::Collect(_))));
    }

    #[test]
    fn a_rig_below_the_loops_vmax_fails_the_campaign_with_a_clear_message() {
        let mut core = core_with(spec(AbortPolicy::Skip));
        collect_and_train(&mut core);
        optimize(&mut core);
        core.rig_connected(
            RigInfo {
                vmax_volts: 100.0,
                ..rig_info()
            },
            11,
        );
        let (j, _) = core.rig_job("rig-a", 11).unwrap();
        assert!(j.job.is_none());
        let c = &core.campaigns["c"];
        assert_eq!(c.record.state, CampaignState::Failed);
        assert!(
            c.record
                .message
                .contains("above rig rig-a's limit of 100 V"),
            "{}",
            c.record.message
        );
    }
}

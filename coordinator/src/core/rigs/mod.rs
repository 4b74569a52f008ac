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
//! The transitions are in [`phases`]; the refiner and the confirm
//! stage's bookkeeping in [`refine`], the sim-to-real rounds (`refine`
//! as train -> search -> trials, repeated) in [`sim_to_real`], the adaptive collection's rule in
//! [`collect`], the training job in [`training`].

pub(crate) mod collect;
pub(crate) mod entry;
pub(crate) mod phases;
pub(crate) mod refine;
pub(crate) mod run;
pub(crate) mod sim_to_real;
#[cfg(test)]
mod tests;
mod training;

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use twintune_campaign::{JobResult, RigTelemetry};
use twintune_store::{
    ArtifactInfo, ArtifactKind, CampaignCommit, CampaignState, CollectedSample, Commit,
    CrystalModel, RigInfo, SampleChunk, TraceRow, TrialState,
};

use super::campaign::{campaign_counts, commit_progress};
use super::{ConnId, Core, now_ms};
use entry::RigEntry;
use phases::{Next, fail, finish_collect, finish_trial, next_rig_job};
use run::{InFlight, JobState, Phase, RigRun, Step};

/// Why an operator's e-stop could not be sent.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EstopError {
    #[error("no rig {0:?} is known")]
    UnknownRig(String),
    #[error(
        "rig {0} is offline: its agent is not connected, so nothing can be sent to it; stop it at the rig"
    )]
    Offline(String),
}

/// A trial running on a rig, as the dashboard draws it.
#[derive(Clone, Debug)]
pub struct RunningTrial {
    pub campaign: String,
    pub rig: String,
    pub index: u64,
    pub phase: String,
    pub params: Vec<f64>,
    pub iterations: u64,
    pub rows: Vec<TraceRow>,
}

/// A dataset's artifact record: its content hash is its id, its labels
/// name the rig, the crystal and the campaign it came from.
fn dataset_artifact(
    csv: &[u8],
    name: String,
    rig: &str,
    crystal: &str,
    campaign: &str,
) -> ArtifactInfo {
    ArtifactInfo {
        kind: ArtifactKind::Dataset,
        id: hex::encode(Sha256::digest(csv)),
        size: csv.len() as u64,
        name,
        created_unix_ms: now_ms(),
        labels: BTreeMap::from([
            ("rig".to_string(), rig.to_string()),
            ("crystal".to_string(), crystal.to_string()),
            ("campaign".to_string(), campaign.to_string()),
        ]),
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
fn trace_rows(rows: &[TraceRow]) -> impl Iterator<Item = TraceRow> + '_ {
    rows.iter()
        .filter(|r| r.r_um.is_finite() && r.y_um.is_finite() && r.u_volts.is_finite())
        .copied()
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
                            && (matches!(
                                r.progress.phase,
                                Phase::Collect
                                    | Phase::Validate
                                    | Phase::Refine
                                    | Phase::Confirm
                                    | Phase::Check
                            ) || r.panel_runs_now())
                    })
            })
            .map(|c| (&c.record.created_unix_ms, &c.record.id))
            .collect();
        ids.sort();
        ids.into_iter().map(|(_, id)| id.clone()).collect()
    }

    /// A rig agent registered on connection `conn` (a returning rig replaces
    /// its old session). `hold`: the e-stop its agent holds, if any. False,
    /// and nothing changes, for a session older than the one that holds the
    /// rig: one that registered late (its hello waited on a store that was
    /// away) after its agent had given up on it and connected again. The
    /// nemesis found such a stale session taking the rig from the live one,
    /// whose campaign then waited for ever.
    pub fn rig_connected(&mut self, info: RigInfo, conn: ConnId, hold: Option<String>) -> bool {
        let id = info.id.clone();
        let entry = self
            .rigs
            .entry(id)
            .or_insert_with(|| RigEntry::offline(info.clone()));
        if entry.conn.is_some_and(|newer| newer > conn) {
            return false;
        }
        entry.info = info;
        entry.conn = Some(conn);
        entry.telemetry = None;
        entry.busy = None;
        entry.hold = hold;
        entry.estop_pending = None;
        true
    }

    pub fn rig_telemetry(&mut self, rig: &str, conn: ConnId, t: RigTelemetry) {
        if let Some(e) = self.rigs.get_mut(rig)
            && e.conn == Some(conn)
        {
            // Telemetry sets a hold, never clears one: a beat sent before the
            // agent heard of an e-stop must not lift it.
            if !t.hold.is_empty() {
                e.hold.get_or_insert_with(|| t.hold.clone());
            }
            e.telemetry = Some(t);
            e.info.last_seen_unix_ms = now_ms();
        }
    }

    /// An operator's e-stop of rig `rig`: from now on it gets no job, its
    /// running job is written off at once (a trial stored aborted with its
    /// partial trace, under the campaign's abort policy; a collection keeps
    /// what arrived), and the agent is told to stop
    /// ([`Self::take_estop`]). Its campaign waits until the agent is
    /// restarted with `--reset-estop`.
    pub fn rig_estop(
        &mut self,
        rig: &str,
        reason: &str,
    ) -> Result<Option<(String, Commit)>, EstopError> {
        let entry = self
            .rigs
            .get_mut(rig)
            .ok_or_else(|| EstopError::UnknownRig(rig.to_string()))?;
        if entry.conn.is_none() {
            return Err(EstopError::Offline(rig.to_string()));
        }
        let why = format!("e-stopped by the operator: {reason}");
        entry.hold.get_or_insert_with(|| why.clone());
        entry.estop_pending = Some(reason.to_string());
        Ok(self.end_job(rig, why))
    }

    /// The e-stop to send the agent of `rig` on connection `conn`, once.
    pub fn take_estop(&mut self, rig: &str, conn: ConnId) -> Option<String> {
        let e = self.rigs.get_mut(rig)?;
        if e.conn != Some(conn) {
            return None;
        }
        e.estop_pending.take()
    }

    /// The trial rig `rig` runs now: its campaign, index, kind and the rows
    /// streamed so far.
    pub fn running_trial(&self, rig: &str) -> Option<RunningTrial> {
        let (cid, _) = self.rigs.get(rig)?.busy.as_ref()?;
        let c = self.campaigns.get(cid)?;
        let run = c.rig.as_ref()?;
        let t = run.progress.running.as_ref()?;
        let JobState::Trial { rows, .. } = &run.job.as_ref()?.state else {
            return None;
        };
        Some(RunningTrial {
            campaign: cid.clone(),
            rig: rig.to_string(),
            index: t.index,
            phase: t.phase.label().to_string(),
            params: t.params.clone(),
            iterations: t.iterations.unwrap_or(c.spec.iterations as u64),
            rows: rows.clone(),
        })
    }

    /// What rig `rig` on connection `conn` does next: a job with the commit
    /// that records it, or a phase change to persist before asking again.
    pub fn rig_job(&mut self, rig: &str, conn: ConnId) -> Option<Next> {
        if self.draining {
            return None;
        }
        let entry = self.rigs.get(rig)?;
        if entry.conn != Some(conn) || entry.busy.is_some() || entry.hold.is_some() {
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
            if let Next::Job(..) = out {
                self.rigs.get_mut(rig).expect("checked").busy = Some((cid, job_id));
            }
            return Some(out);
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
    pub fn rig_collect_progress(
        &mut self,
        rig: &str,
        job_id: &str,
        samples: &[CollectedSample],
    ) -> Option<Commit> {
        let cid = self.rigs.get(rig)?.busy.as_ref()?.0.clone();
        let run = self.job_run(rig, job_id)?;
        if !matches!(run.job.as_ref().map(|j| &j.state), Some(JobState::Collect)) {
            return None;
        }
        let room = (run.collect_target() as usize).saturating_sub(run.samples.len());
        // A non-finite sample would poison the dataset and the model.
        let finite: Vec<CollectedSample> = samples
            .iter()
            .filter(|x| x.voltage_v.is_finite() && x.position_um.is_finite())
            .take(room)
            .copied()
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

    pub fn rig_trial_progress(&mut self, rig: &str, job_id: &str, rows: &[TraceRow]) {
        if let Some(run) = self.job_run(rig, job_id)
            && let Some(InFlight {
                state: JobState::Trial {
                    rows: rows_so_far, ..
                },
                ..
            }) = &mut run.job
        {
            rows_so_far.extend(trace_rows(rows));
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
    pub fn rig_result(&mut self, rig: &str, r: &JobResult) -> Option<(String, Commit)> {
        self.job_run(rig, &r.job_id)?;
        // A job that failed on an e-stop its agent holds (the device's own,
        // reported in the telemetry sent before this result) did not fail:
        // the rig stopped it. It is written off as for an operator's e-stop
        // (a trial aborted, a collection keeping its samples) and the
        // campaign waits for the agent's restart with --reset-estop. The
        // nemesis found collections and trials failed, and campaigns
        // failed or stuck, on an e-stop a drained agent could not clear.
        if let Err(e) = &r.outcome
            && let Some(hold) = self.rigs.get(rig).and_then(|x| x.hold.clone())
        {
            tracing::warn!(rig = %rig, job = %r.job_id, error = %e, %hold, "a job ended on the rig's e-stop; written off, the campaign waits for --reset-estop");
            return self.end_job(rig, format!("rig {rig} e-stopped ({hold}): {e}"));
        }
        let (cid, _) = self.rigs.get_mut(rig)?.busy.take()?;
        let c = self.campaigns.get_mut(&cid)?;
        let run = c.rig.as_mut()?;
        let job = run.job.take()?;
        let commit = match job.state {
            JobState::Collect => match &r.outcome {
                // A device error (a connection lost mid-pulse or before the
                // first, found by the nemesis): hours of pulses are not
                // thrown away; the samples stay and the next job asks for
                // the rest, as after a lost rig. Only MAX_COLLECT_ERRORS
                // jobs in a row that add nothing fail the campaign, so a
                // broken device cannot loop.
                Err(e)
                    if {
                        let progressed = run.samples.len() as u64 > run.progress.samples_collected;
                        run.collect_errors = if progressed {
                            0
                        } else {
                            run.collect_errors + 1
                        };
                        run.collect_errors < run::MAX_COLLECT_ERRORS
                    } =>
                {
                    tracing::warn!(rig = %rig, campaign = %cid, collected = run.samples.len(), in_a_row = run.collect_errors, error = %e, "collection stopped by a device error; the next job collects the rest");
                    run.progress.samples_collected = run.samples.len() as u64;
                    commit_progress(c, vec![])
                }
                Err(e) => fail(c, format!("collection on rig {rig} failed: {e}")),
                Ok(_) => finish_collect(c),
            },
            JobState::Trial {
                rows,
                started_unix_ms,
            } => {
                let prunable = run
                    .progress
                    .running
                    .as_ref()
                    .is_some_and(|t| t.prune_above.is_some());
                let judged = r.outcome.clone().and_then(|m| {
                    let finite = m.cost.is_finite()
                        && m.metrics.as_ref().is_none_or(|m| {
                            m.mean_abs_error_um.is_finite()
                                && m.plateau_end_error_um.is_finite()
                                && m.sum_abs_u.is_finite()
                        });
                    if !finite {
                        Err(format!("rig {rig} reported a non-finite cost or metric"))
                    } else if m.pruned && !prunable {
                        Err(format!(
                            "rig {rig} pruned a trial that was sent without a prune limit"
                        ))
                    } else {
                        Ok(m)
                    }
                });
                let (state, cost, metrics, error) = match judged {
                    Ok(m) if m.pruned => {
                        (TrialState::Pruned, Some(m.cost), m.metrics, String::new())
                    }
                    Ok(m) => (TrialState::Done, Some(m.cost), m.metrics, String::new()),
                    Err(e) => (TrialState::Failed, None, None, e),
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
        self.end_job(
            rig,
            format!("rig {rig} was lost mid-trial; the trial was stopped"),
        )
    }

    /// Writes off the job rig `rig` runs: a trial is stored aborted with
    /// `message` and its partial trace; a collection keeps what arrived.
    fn end_job(&mut self, rig: &str, message: String) -> Option<(String, Commit)> {
        let (cid, _) = self.rigs.get_mut(rig)?.busy.take()?;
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
                message,
                rows,
                started_unix_ms,
            ),
        };
        Some((cid, commit))
    }

    /// A training job for a worker on `conn`, if a campaign waits for one.
    /// The optimisers of campaign `cid` are all done: a rig campaign goes on
    /// to validation instead of finishing.
    pub(crate) fn optimizers_done(&mut self, cid: &str) -> bool {
        let Some(c) = self.campaigns.get_mut(cid) else {
            return false;
        };
        let best = c.overall_best().map(|b| b.0);
        let Some(run) = c.rig.as_mut() else {
            return false;
        };
        if run.progress.phase == Phase::Optimize {
            run.progress.step(Step::Optimized);
            run.progress.validated_params = best.unwrap_or_else(|| c.spec.start.values().to_vec());
            c.record.rig = Some(serde_json::to_value(&run.progress).expect("progress serialises"));
        }
        true
    }
}

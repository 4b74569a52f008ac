//! The training job: the collected data goes to a worker, its model comes
//! back and the campaign moves on (or collects more).

use std::collections::BTreeMap;
use twintune_campaign::{TrainJob, TrainResult, TrainedModel};
use twintune_store::{ArtifactInfo, ArtifactKind, CampaignState, Commit, CrystalModel};

use super::collect::next_target;
use super::phases::fail;
use super::run::{Phase, Step};
use super::sim_to_real::RoundModel;
use crate::core::campaign::{Campaign, commit_progress};
use crate::core::{ConnId, Core, now_ms};

impl Core {
    pub fn train_job(&mut self, conn: ConnId) -> Option<TrainJob> {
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
            let search = run
                .progress
                .sim_to_real
                .as_ref()
                .and_then(|s| s.search(&run.plan.refine, &c.spec, &c.context));
            let plan = &run.plan.train;
            return Some(TrainJob {
                job_id,
                campaign_id: c.record.id.clone(),
                dataset_csv: csv.as_ref().clone(),
                preset: plan.preset.clone(),
                epochs: plan.epochs,
                seed: plan.seed,
                holdout_fraction: plan.holdout_fraction,
                gate: plan.gate,
                relays: plan.relays,
                sensor: plan.sensor,
                twin: plan.twin.clone(),
                // what the last chunk bought, against the checkpoint before
                compare_samples: match search {
                    Some(_) => 0,
                    None => run.progress.learning_curve.last().map_or(0, |l| l.samples),
                },
                search,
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
    pub fn train_result(&mut self, result: &TrainResult) -> Option<(String, Commit)> {
        let (cid, c) = self.campaigns.iter_mut().find(|(_, c)| {
            c.rig
                .as_ref()
                .and_then(|run| run.train.as_ref())
                .is_some_and(|(j, _)| *j == result.job_id)
        })?;
        let cid = cid.clone();
        let run = c.rig.as_mut().expect("found by its rig run");
        run.train = None;
        let r = match &result.outcome {
            Ok(r) => r,
            Err(e) => return Some((cid, fail(c, format!("training failed: {e}")))),
        };
        if r.model.is_empty() || !twintune_control::Label::is_valid(&r.model_id) {
            let msg = format!("training returned no usable model (id {:?})", r.model_id);
            return Some((cid, fail(c, msg)));
        }
        let run = c.rig.as_mut().expect("checked");
        if run.progress.sim_to_real.is_some() {
            return Some((cid, round_result(c, r)));
        }
        run.progress
            .learning_curve
            .push(r.learning_point(run.progress.samples_collected));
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
            run.progress.step(Step::MoreData);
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
        run.progress.model_drift = r.drift;
        run.progress.teacher_forced_error_pct = Some(r.teacher_forced_error_pct);
        run.progress.free_run_error_pct = Some(r.free_run_error_pct);
        run.progress.step(Step::Trained);
        if !run.plan.refine.sim_to_real() {
            // (sim_to_real's rounds extend it)
            run.dataset_csv = None;
        }
        let crystal = run.progress.crystal.clone();
        let mut labels = BTreeMap::from([
            ("crystal".to_string(), crystal.clone()),
            ("rig".to_string(), run.plan.id.clone()),
            ("campaign".to_string(), cid.clone()),
            ("dataset".to_string(), run.progress.dataset_id.clone()),
        ]);
        labels.extend(twintune_campaign::drift_labels(r.drift));
        let model = CrystalModel {
            crystal: crystal.clone(),
            model_id: id.clone(),
            dataset_id: run.progress.dataset_id.clone(),
            rig_id: run.plan.id.clone(),
            trained_unix_ms: now,
            teacher_forced_error_pct: r.teacher_forced_error_pct,
            free_run_error_pct: r.free_run_error_pct,
            drift: r.drift,
        };
        self.crystal_models.insert(crystal.clone(), model.clone());
        c.set_model(&id, r.drift);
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
}

/// A sim-to-real round's model and search: its candidates are queued for
/// the rig and refinement goes on; the model is stored for the record (the
/// crystal's model stays the one of the collection: these traces are of
/// this campaign's controllers).
fn round_result(c: &mut Campaign, r: &TrainedModel) -> Commit {
    let cid = c.record.id.clone();
    let run = c.rig.as_mut().expect("rig campaign");
    let per_round = run.plan.refine.per_round();
    let left = run
        .plan
        .refine
        .trials
        .saturating_sub(run.progress.sim_to_real.as_ref().map_or(0, |s| s.trials));
    let crystal = run.progress.crystal.clone();
    let rig_id = run.plan.id.clone();
    let s = run.progress.sim_to_real.as_mut().expect("checked");
    let dataset = s.dataset_id.clone();
    s.queue_found(&r.candidates, per_round.min(left));
    s.models.push(RoundModel {
        model_id: r.model_id.clone(),
        samples: s.dataset_samples,
        free_run_error_pct: r.free_run_error_pct,
        predicted_cost: r.candidates.first().map(|c| c.cost),
        candidates: s.queue.len() as u64,
    });
    if s.queue.is_empty() {
        // Nothing new to try (every chain came back to a measured point):
        // refinement ends here, with the trials it had.
        tracing::info!(campaign = %cid, round = s.round, "sim-to-real round found nothing new; refinement ends");
        s.trials = run.plan.refine.trials;
    }
    tracing::info!(
        campaign = %cid,
        round = s.round,
        queued = s.queue.len(),
        predicted = r.candidates.first().map(|c| c.cost),
        free_run_error_pct = r.free_run_error_pct,
        "sim-to-real round: candidates for the rig"
    );
    run.progress.step(Step::RoundSearched);
    let now = now_ms();
    // its own fit, for a campaign on it later; this campaign keeps running
    // the collection's drift (one loop for all its trials)
    let name = format!("{crystal} (rig {rig_id}), corrected by campaign {cid}'s trials");
    let mut labels = BTreeMap::from([
        ("crystal".to_string(), crystal),
        ("rig".to_string(), rig_id),
        ("campaign".to_string(), cid),
        ("dataset".to_string(), dataset),
    ]);
    labels.extend(twintune_campaign::drift_labels(r.drift));
    let mut commit = commit_progress(c, vec![]);
    commit.artifacts.push((
        ArtifactInfo {
            kind: ArtifactKind::Model,
            id: r.model_id.clone(),
            size: r.model.len() as u64,
            name,
            created_unix_ms: now,
            labels,
        },
        r.model.clone(),
    ));
    commit
}

//! `rig.refine.method = "sim_to_real"`: the loop the paper closed by hand.
//! A rig trial's trace is closed-loop data exactly where the controller
//! lives, which the random pulses of the collection are not (the model
//! trained on them misjudges a controller's rig cost by 1.2x to 2x). So
//! refinement runs in rounds: the surrogate is trained again on the
//! collection followed by every trial's trace so far, a worker searches
//! that corrected model in the trust region around the rig's incumbent,
//! and the round's best few candidates are trialled on the rig; their
//! traces correct the next round's model where the search went (a model
//! is trusted only where it has seen the controller run).
//!
//! Pure state, stored in the campaign's rig progress (the phase moves are
//! in [`super::phases`]); the worker does the training and the search (one
//! `TrainJob` with a `RefineSearch`).

use serde::{Deserialize, Serialize};
use twintune_campaign::{CampaignSpec, EvalContext, RefinePlan, RefineSearch, SearchCandidate};
use twintune_store::{ArtifactInfo, TraceRow};

use super::dataset_artifact;

/// One round's model, for the report.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundModel {
    pub model_id: String,
    pub samples: u64,
    /// Free-run error on the newest closed-loop data (the trainer's
    /// validation split).
    pub free_run_error_pct: f64,
    /// The search's best, as the corrected model predicts it.
    pub predicted_cost: Option<f64>,
    /// Candidates it sent to the rig.
    pub candidates: u64,
}

/// The stored state of the rounds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimToReal {
    /// Rounds started so far.
    pub round: u64,
    /// This round's candidates not yet trialled, in the order given.
    pub queue: Vec<Vec<f64>>,
    /// Every point measured on the rig from the validation on, with its
    /// cost in whole-run units (a pruned trial's is its estimate).
    pub tried: Vec<(Vec<f64>, f64)>,
    /// Refinement trials started.
    pub trials: u64,
    /// (volts, um after the pulse) of trials not yet in a dataset.
    pub pending: Vec<(f64, f64)>,
    /// The last round's dataset (the collection's stays the campaign's
    /// `dataset_id`, which Table 1 is of) and its rows.
    pub dataset_id: String,
    pub dataset_samples: u64,
    pub models: Vec<RoundModel>,
}

impl SimToReal {
    /// The cheapest point measured so far.
    pub fn best(&self) -> Option<(Vec<f64>, f64)> {
        self.tried
            .iter()
            .filter(|t| t.1.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .cloned()
    }

    /// Measured points, cheapest first.
    pub fn ranking(&self) -> Vec<Vec<f64>> {
        let mut t: Vec<&(Vec<f64>, f64)> = self.tried.iter().filter(|t| t.1.is_finite()).collect();
        t.sort_by(|a, b| a.1.total_cmp(&b.1));
        t.into_iter().map(|t| t.0.clone()).collect()
    }

    /// A finished trial's trace: as dataset rows, one per iteration from
    /// its first pulse, the pulse fired (0 V for none) beside the position
    /// measured after it (the trace holds the position measured before each
    /// iteration's pulse; the last one has no after). The surrogate's
    /// network steps only on the pulses (set-and-forget); the rows that
    /// fired nothing are where it fits the reading's drift. Idle iterations
    /// before the first pulse are left out: the dataset's row before them
    /// is another trial's, and the jump between the two is no drift.
    pub fn add_trace(&mut self, rows: &[TraceRow]) {
        self.pending.extend(
            rows.windows(2)
                .skip_while(|w| !w[0].event)
                .map(|w| (if w[0].event { w[0].u_volts } else { 0.0 }, w[1].y_um)),
        );
    }

    /// The round's candidates from the search's (cheapest first): those
    /// not measured or queued already, at most `n`.
    pub fn queue_found(&mut self, found: &[SearchCandidate], n: u64) {
        for c in found {
            if self.queue.len() as u64 >= n {
                break;
            }
            let seen = self.tried.iter().any(|t| t.0 == c.params) || self.queue.contains(&c.params);
            if !seen && c.cost.is_finite() {
                self.queue.push(c.params.clone());
            }
        }
    }
}

/// `prev` (a dataset CSV) followed by `rows`, timestamps going on from its
/// last one.
pub fn extend_dataset(prev: &[u8], rows: &[(f64, f64)]) -> Vec<u8> {
    let mut out = prev.to_vec();
    if out.is_empty() {
        // no collection in memory (a stored model of the crystal was
        // reused): the traces alone
        out.extend_from_slice(b"voltage_v,position_um,t_ms\n");
    } else if !out.ends_with(b"\n") {
        out.push(b'\n');
    }
    let text = String::from_utf8_lossy(prev);
    let last_t: u64 = text
        .lines()
        .last()
        .and_then(|l| l.rsplit(',').next())
        .and_then(|t| t.trim().parse().ok())
        .unwrap_or(0);
    for (i, (v, y)) in rows.iter().enumerate() {
        out.extend_from_slice(format!("{v},{y},{}\n", last_t + 1 + i as u64).as_bytes());
    }
    out
}

impl SimToReal {
    /// Starts the next round's dataset: `prev` (the collection, or the last
    /// round's) grown by the pending traces; returns its artifact and
    /// contents for the store, the round's id and size kept here.
    pub fn next_dataset(
        &mut self,
        prev: &[u8],
        campaign: &str,
        rig: &str,
        crystal: &str,
    ) -> (ArtifactInfo, Vec<u8>) {
        if prev.is_empty() {
            tracing::warn!(%rig, "sim-to-real round without the collection's data in memory (the crystal's stored model was reused): training on the trials' traces alone");
        }
        let csv = extend_dataset(prev, &self.pending);
        self.pending.clear();
        self.round += 1;
        let info = dataset_artifact(
            &csv,
            format!(
                "sim-to-real round {} of campaign {campaign}: the collection and the rig trials' traces",
                self.round
            ),
            rig,
            crystal,
            campaign,
        );
        let id = info.id.clone();
        tracing::info!(%rig, round = self.round, dataset = %self.dataset_id, samples = self.dataset_samples, "sim-to-real round: training on the rig's traces");
        self.dataset_id = id;
        self.dataset_samples =
            (csv.iter().filter(|b| **b == b'\n').count() as u64).saturating_sub(1);
        (info, csv)
    }

    /// The search a round's training job carries: around the incumbent, in
    /// a box of +-`plan.width` of Lambda, on what the campaign's simulated
    /// candidates run (`context`: its whole reference, iterations and loop).
    pub fn search(
        &self,
        plan: &RefinePlan,
        spec: &CampaignSpec,
        context: &EvalContext,
    ) -> Option<RefineSearch> {
        let (center, _) = self.best()?;
        let bounds = spec.bounds.to_bounds().ok()?;
        let (mut lower, mut upper) = (Vec::new(), Vec::new());
        for (i, x) in center.iter().enumerate() {
            let w = plan.width * bounds.width(i);
            lower.push(bounds.clip(i, x - w));
            upper.push(bounds.clip(i, x + w));
        }
        let chains = (2 * plan.per_round()) as u32;
        Some(RefineSearch {
            center,
            lower,
            upper,
            reference: context.reference.clone(),
            iterations: context.iterations,
            loop_config: context.loop_config,
            seed: spec.seed ^ (0x5172_0000 + self.round),
            chains,
            budget: (plan.search_evaluations / chains as u64).max(1),
            // the refinement's step, relative to the box instead of Lambda
            step_scale: (plan.step_scale / (2.0 * plan.width)).min(1.0),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Started from `validated` at rig cost `cost`.
    fn started(validated: &[f64], cost: f64) -> SimToReal {
        SimToReal {
            tried: vec![(validated.to_vec(), cost)],
            ..SimToReal::default()
        }
    }

    fn row(y: f64, u: f64, event: bool) -> TraceRow {
        TraceRow {
            r_um: 0.0,
            y_um: y,
            u_volts: u,
            event,
        }
    }

    #[test]
    fn a_trace_pairs_each_pulse_with_the_position_after_it() {
        let mut s = started(&[1.0], 10.0);
        s.add_trace(&[
            row(0.5, 0.0, false),
            row(1.0, 50.0, true),
            row(2.0, 9.0, false),
            row(3.0, -20.0, true),
            row(2.5, 0.0, false),
        ]);
        assert_eq!(
            s.pending,
            vec![(50.0, 2.0), (0.0, 3.0), (-20.0, 2.5)],
            "every iteration from the first pulse, 0 V where none fired, each with the reading after it"
        );
    }

    #[test]
    fn the_dataset_grows_with_timestamps_going_on() {
        let prev = b"voltage_v,position_um,t_ms\n1,2,7\n3,4,9\n";
        let out = extend_dataset(prev, &[(5.0, 6.0), (0.0, 6.5)]);
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "voltage_v,position_um,t_ms\n1,2,7\n3,4,9\n5,6,10\n0,6.5,11\n"
        );
        assert_eq!(
            String::from_utf8(extend_dataset(b"", &[(5.0, 6.0)])).unwrap(),
            "voltage_v,position_um,t_ms\n5,6,1\n",
            "without a collection, the traces under the header"
        );
    }

    #[test]
    fn the_incumbent_is_the_cheapest_measured_and_found_points_are_new_ones() {
        let mut s = started(&[1.0, 1.0], 10.0);
        s.tried.push((vec![2.0, 2.0], 8.0));
        s.tried.push((vec![3.0, 3.0], f64::NAN));
        assert_eq!(s.best(), Some((vec![2.0, 2.0], 8.0)));
        assert_eq!(s.ranking(), vec![vec![2.0, 2.0], vec![1.0, 1.0]]);
        let found = |p: Vec<f64>, cost: f64| SearchCandidate { params: p, cost };
        s.queue_found(
            &[
                found(vec![2.0, 2.0], 1.0),
                found(vec![4.0, 4.0], 2.0),
                found(vec![5.0, 5.0], f64::INFINITY),
                found(vec![6.0, 6.0], 3.0),
                found(vec![7.0, 7.0], 4.0),
            ],
            2,
        );
        assert_eq!(s.queue, vec![vec![4.0, 4.0], vec![6.0, 6.0]]);
    }
}

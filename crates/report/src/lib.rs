//! The tuning report: everything one campaign produced (the crystal's
//! curves, the model's validation, the optimisers' histories, the rig's
//! trials) as one self-contained `report.html` with SVG figures, laid out as
//! the paper's figures (Fig. 3, 6-13, Table 1) beside the paper's numbers.
//!
//! [`ReportData`] is the contract: `twintune tune` and `twintune campaign
//! report` fill it from the same campaign state, [`render_html`] draws it.
//! Beside it, [`ResultJson`] is `result.json`, the same campaign as numbers.
//! This crate knows nothing of gRPC, Redis or the optimisers.

use serde::{Deserialize, Serialize};

mod render;
mod result;

pub use render::{ReportError, live, panel_check_line, render_html, write_report};
pub use result::{
    ClosedLoop, ClosedLoopRun, ConfirmCandidate, LearningPoint, ModelResult, NamedParams,
    OptimizeResult, OptimizerSummary, PAPER_ITERATION_S, PanelCheck, ResultJson, RigProgressView,
    RigResult, RigTime, SimToRealRound, TrialResult,
};

/// One (x, y) series of a figure.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// One closed-loop run: reference, position, fired voltage and events per
/// iteration (the rig trial traces, or a surrogate simulation).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Run {
    /// "P[0] on the rig", "simulated optimum on the surrogate", ...
    pub label: String,
    pub cost: Option<f64>,
    pub reference_um: Vec<f64>,
    pub position_um: Vec<f64>,
    /// 0 when no pulse fired.
    pub u_volts: Vec<f64>,
    pub event: Vec<bool>,
}

/// Table 1 and Fig. 6: the model against held-out measured data.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelValidation {
    pub model_id: String,
    pub preset: String,
    /// "network" or "preisach" (`twintune_surrogate::Twin`); empty in data
    /// from before it, shown as the network's preset alone.
    #[serde(default)]
    pub twin: String,
    /// Whether the model reads through the sensor its data shows.
    #[serde(default)]
    pub sensor: bool,
    pub training_samples: u64,
    pub teacher_forced_error_pct: f64,
    pub free_run_error_pct: f64,
    /// The validation trial on the rig beside the model's run of it.
    #[serde(default)]
    pub closed_loop: Option<ClosedLoop>,
    /// `[rig.model_check]`'s panel on the rig and on the model.
    #[serde(default)]
    pub check: Option<PanelCheck>,
    /// The held-out positions, and the model's teacher-forced and free-run
    /// predictions of them (same length; may be a prefix of the held-out set).
    pub measured_um: Vec<f64>,
    pub teacher_forced_um: Vec<f64>,
    pub free_run_um: Vec<f64>,
}

/// One optimiser's history (Fig. 7 and Fig. 8).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct OptimizerHistory {
    /// "chain-0", "population-1", "refine (rig)".
    pub name: String,
    /// Best cost so far after each of its evaluations, in order.
    pub best_cost: Vec<f64>,
    /// The incumbent parameters after each evaluation (same length as
    /// `best_cost`), in `param_names` order.
    pub best_params: Vec<Vec<f64>>,
}

/// Every optimiser's history, in the order each first appears, built one
/// history entry at a time (the report at the end, the dashboard as the
/// entries arrive).
#[derive(Clone, Debug, Default)]
pub struct HistoryBuilder {
    histories: Vec<OptimizerHistory>,
    index: std::collections::HashMap<String, usize>,
}

impl HistoryBuilder {
    /// One evaluation of `optimizer`: its best cost so far after it, and
    /// the parameters it evaluated.
    pub fn push(&mut self, optimizer: &str, best_cost: f64, params: &[f64]) {
        let i = match self.index.get(optimizer) {
            Some(&i) => i,
            None => {
                self.index
                    .insert(optimizer.to_string(), self.histories.len());
                self.histories.push(OptimizerHistory {
                    name: optimizer.to_string(),
                    ..Default::default()
                });
                self.histories.len() - 1
            }
        };
        let h = &mut self.histories[i];
        // under constraints a feasible best can cost more than the
        // infeasible one it replaces: any change is a new incumbent
        let improved = h.best_cost.last().is_none_or(|b| best_cost != *b);
        let incumbent = if improved || h.best_params.is_empty() {
            params.to_vec()
        } else {
            h.best_params.last().cloned().unwrap_or_default()
        };
        h.best_cost.push(best_cost);
        h.best_params.push(incumbent);
    }

    pub fn histories(&self) -> &[OptimizerHistory] {
        &self.histories
    }

    pub fn into_histories(self) -> Vec<OptimizerHistory> {
        self.histories
    }
}

/// The best of one chain or population with its outcome: a point of the
/// trade-off between cost and events a designer chooses from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TradeoffPoint {
    pub cost: f64,
    pub event_ratio: f64,
    /// Meets the campaign's `[constraints]`.
    pub feasible: bool,
    /// "chain-0", "population-1".
    pub name: String,
    pub plateau_end_error_um: f64,
}

/// One row of the comparison with the paper.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub quantity: String,
    pub this_run: String,
    pub paper: String,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ReportData {
    pub title: String,
    /// Free text lines under the title: campaign id, rig, crystal, date.
    pub summary: Vec<String>,
    /// Fig. 3: position against pulse number for repeated pulses at several
    /// voltages (one series per voltage), from the rig's crystal.
    pub crystal_curves: Vec<Series>,
    pub model: Option<ModelValidation>,
    pub param_names: Vec<String>,
    /// Fig. 7 and 8: every chain and population, then the refinement on the rig.
    pub optimizers: Vec<OptimizerHistory>,
    /// Cost against event ratio of every chain's and population's best.
    #[serde(default)]
    pub tradeoff: Vec<TradeoffPoint>,
    /// The campaign's `constraints.max_event_ratio`, drawn as a limit.
    #[serde(default)]
    pub max_event_ratio: Option<f64>,
    /// Fig. 9: the simulated optimum tracking on the surrogate.
    pub surrogate_run: Option<Run>,
    /// Fig. 10-12: on the rig before refinement (the simulated optimum) and
    /// after (the final parameters); P[0] too when it was run.
    pub rig_runs: Vec<Run>,
    /// Fig. 13: the final parameters on a random-plateau reference.
    pub random_reference_run: Option<Run>,
    pub comparison: Vec<Comparison>,
    /// Seconds per phase, in order.
    pub phase_seconds: Vec<(String, f64)>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histories_keep_first_seen_order_and_the_incumbent_between_improvements() {
        let mut b = HistoryBuilder::default();
        b.push("chain-1", 5.0, &[1.0]);
        b.push("chain-0", 7.0, &[2.0]);
        b.push("chain-1", 5.0, &[3.0]);
        b.push("chain-1", 4.0, &[4.0]);
        let h = b.into_histories();
        assert_eq!(h.len(), 2);
        assert_eq!(h[0].name, "chain-1");
        assert_eq!(h[0].best_cost, vec![5.0, 5.0, 4.0]);
        assert_eq!(h[0].best_params, vec![vec![1.0], vec![1.0], vec![4.0]]);
        assert_eq!(h[1].best_cost, vec![7.0]);
    }
}

/// A run as the check keeps one, for the tests of result.json and the
/// report: `dead` of `firings` firings moved nothing.
#[cfg(test)]
pub(crate) fn check_run(cost: f64, dead: u64, firings: u64) -> twintune_control::check::CheckRun {
    twintune_control::check::CheckRun {
        cost,
        dead_zone: twintune_control::check::DeadZone { dead, firings },
        events: 9,
        iterations: 1000,
        plateau_end_error_um: 0.25,
    }
}

//! What repeated runs of one controller amount to: the figures a
//! controller is judged by (mean, spread, passes), never its best single
//! run. The minimum of a few noisy trials is luck; the mean of re-runs is
//! what the controller costs when it runs again.

use serde::{Deserialize, Serialize};

use crate::RunMetrics;

/// One run's outcome as the statistics need it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rerun {
    pub cost: f64,
    pub events: u64,
    pub iterations: u64,
    pub plateau_end_error_um: f64,
}

impl From<&RunMetrics> for Rerun {
    fn from(m: &RunMetrics) -> Self {
        Rerun {
            cost: m.cost,
            events: m.events,
            iterations: m.iterations,
            plateau_end_error_um: m.plateau_end_error_um,
        }
    }
}

impl Rerun {
    pub fn event_ratio(&self) -> f64 {
        self.events as f64 / self.iterations.max(1) as f64
    }

    /// Every plateau ended within `e_min_um` and at most `max_event_ratio`
    /// of the iterations fired.
    pub fn passes(&self, e_min_um: f64, max_event_ratio: f64) -> bool {
        self.plateau_end_error_um < e_min_um && self.event_ratio() <= max_event_ratio
    }
}

/// Mean, spread and passes of a set of runs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RerunStats {
    pub runs: u64,
    pub mean_cost: f64,
    /// Sample standard deviation (n - 1); 0 for one run.
    pub sd_cost: f64,
    pub passes: u64,
    pub median_events: f64,
    pub median_event_ratio: f64,
    pub median_plateau_end_error_um: f64,
}

/// The median (the mean of the middle two for an even count); NaN for none.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Statistics of `runs` (finite costs only); `None` for no finite run.
pub fn rerun_stats(runs: &[Rerun], e_min_um: f64, max_event_ratio: f64) -> Option<RerunStats> {
    let ok: Vec<&Rerun> = runs.iter().filter(|r| r.cost.is_finite()).collect();
    if ok.is_empty() {
        return None;
    }
    let n = ok.len() as f64;
    let mean = ok.iter().map(|r| r.cost).sum::<f64>() / n;
    let sd = if ok.len() > 1 {
        (ok.iter().map(|r| (r.cost - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    Some(RerunStats {
        runs: ok.len() as u64,
        mean_cost: mean,
        sd_cost: sd,
        passes: ok
            .iter()
            .filter(|r| r.passes(e_min_um, max_event_ratio))
            .count() as u64,
        median_events: median(ok.iter().map(|r| r.events as f64).collect()),
        median_event_ratio: median(ok.iter().map(|r| r.event_ratio()).collect()),
        median_plateau_end_error_um: median(ok.iter().map(|r| r.plateau_end_error_um).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(cost: f64, events: u64, end: f64) -> Rerun {
        Rerun {
            cost,
            events,
            iterations: 1000,
            plateau_end_error_um: end,
        }
    }

    #[test]
    fn stats_match_a_hand_computed_case() {
        let runs = [
            run(100.0, 50, 0.3),
            run(110.0, 300, 0.2),
            run(120.0, 80, 0.6),
        ];
        let s = rerun_stats(&runs, 0.5, 0.25).unwrap();
        assert_eq!(s.runs, 3);
        assert!((s.mean_cost - 110.0).abs() < 1e-12);
        // sqrt(((-10)^2 + 0 + 10^2) / 2) = 10
        assert!((s.sd_cost - 10.0).abs() < 1e-12);
        // the second fires on 30 % (> 25 %), the third ends a plateau at 0.6 um
        assert_eq!(s.passes, 1);
        assert_eq!(s.median_events, 80.0);
        assert!((s.median_event_ratio - 0.08).abs() < 1e-12);
        assert_eq!(s.median_plateau_end_error_um, 0.3);
    }

    #[test]
    fn failed_runs_are_left_out_and_none_means_no_figure() {
        let runs = [run(f64::NAN, 0, 0.0), run(200.0, 10, 0.1)];
        let s = rerun_stats(&runs, 0.5, 0.25).unwrap();
        assert_eq!(
            (s.runs, s.mean_cost, s.sd_cost, s.passes),
            (1, 200.0, 0.0, 1)
        );
        assert_eq!(rerun_stats(&[run(f64::INFINITY, 0, 0.0)], 0.5, 0.25), None);
        assert_eq!(rerun_stats(&[], 0.5, 0.25), None);
    }
}

//! Pieces of the report for a page that draws a campaign while it runs (the
//! coordinator's dashboard): the same figures, style and number formatting
//! as `report.html`, one at a time.

use super::{ReportError, cost_evolution, html, rig_tracking, rig_voltage};
use crate::{OptimizerHistory, Run};

/// The report's style sheet.
pub const STYLE: &str = html::STYLE;

/// Text safe inside an element or a quoted attribute.
pub fn escape(text: &str) -> String {
    html::escape(text)
}

/// A number as the report prints it (four significant figures, no noise).
pub fn number(v: f64) -> String {
    super::format::number(v)
}

/// A duration as the report prints it ("12.3 s", "243 s (4 min 03 s)").
pub fn seconds(s: f64) -> String {
    super::format::seconds(s)
}

/// Fig. 7: the best cost so far of every chain and population.
pub fn cost_figure(optimizers: &[OptimizerHistory]) -> Result<String, ReportError> {
    cost_evolution(optimizers)
}

/// Fig. 10 and 11 for one rig run: reference and position, then the fired
/// voltage, with the run's statistics.
pub fn trial_figure(run: &Run) -> Result<String, ReportError> {
    let runs = std::slice::from_ref(run);
    Ok(rig_tracking(runs)? + &rig_voltage(runs)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_trial_draws_as_two_figures_and_a_table() {
        let run = Run {
            label: "trial 3 <refine>".into(),
            cost: None,
            reference_um: vec![0.0, 10.0, 10.0],
            position_um: vec![0.0, 4.0, 9.0],
            u_volts: vec![0.0, 120.0, 0.0],
            event: vec![false, true, false],
        };
        let html = trial_figure(&run).unwrap();
        assert_eq!(html.matches("<svg").count(), 2, "{html}");
        assert!(html.contains("<table>"));
        assert!(html.contains("trial 3 &lt;refine&gt;"));
    }

    #[test]
    fn no_optimiser_yet_says_so_instead_of_an_empty_plot() {
        let html = cost_figure(&[]).unwrap();
        assert!(html.contains("not available"), "{html}");
        assert!(!html.contains("<svg"));
    }
}

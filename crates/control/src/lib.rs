//! The controlled system of the paper (section 2): the event-based asymmetric PI
//! controller, the cost of eq. 3, the references, and the batched closed loop.
//!
//! Knows nothing of gRPC, Redis or burn: plants plug in through [`BatchPlant`].

pub mod check;
pub mod closed_loop;
pub mod collection;
pub mod controller;
pub mod dataset;
pub mod evaluate;
pub mod label;
pub mod params;
pub mod plant;
pub mod reference;
pub mod rerun;
pub mod robust;
pub mod thermal;

pub use check::{
    CheckRun, CheckSummary, ControllerCheck, DeadZone, controller_check, dead_zone, ratio,
    spearman, summarise,
};
pub use closed_loop::{
    CostWeights, LoopConfig, LoopConfigError, RunMetrics, TraceRow, run_closed_loop,
    run_closed_loop_observed, run_closed_loop_pruned, run_closed_loop_traced,
};
pub use collection::{CollectDesign, Pulses, UnknownDesign};
pub use controller::{
    BatchController, ControlLaw, DeadbandIntegral, IntegralRestart, LawKind, Overshoot, SettleBand,
    UnknownLaw,
};
pub use dataset::{Dataset, DatasetError, Sample};
pub use evaluate::{PlantFactory, evaluate, member_runs};
pub use label::{LABEL_MAX, Label, LabelError};
pub use params::{ControllerParams, ParamDef, ParamTable, ParamsError, PiEvent};
pub use plant::{BatchPlant, PlantError, SplitPlant};
pub use reference::{Reference, ReferenceError, ReferenceSpec};
pub use rerun::{Rerun, RerunStats, rerun_stats};
pub use robust::{
    Aggregate, Constraints, RobustConfig, Scenario, run_scenarios, run_scenarios_fused,
    run_scenarios_fused_pruned, scenarios, unbeatable,
};
pub use thermal::ThermalDrift;

/// Writes `bytes` to `path` through a sibling temporary file and a rename, so
/// readers never see a half-written file.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

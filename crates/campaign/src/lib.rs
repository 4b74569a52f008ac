//! The campaign as the cluster's domain: the spec ([`CampaignSpec`], read from
//! TOML by the CLI and validated field by field), Lambda ([`ParamBounds`]),
//! the hardware phases ([`RigPlan`], the `[rig]` section), and the records a
//! campaign keeps (lifecycle state, artifacts, collected samples) that the
//! store persists and the wire carries. Knows nothing of gRPC or Redis:
//! `twintune-proto` converts these to and from the wire, `twintune-store`
//! keeps them.

mod bounds;
mod error;
mod records;
pub mod rig;
mod spec;
mod work;

pub use bounds::{BoundsTable, ParamBounds};
pub use error::SpecError;
pub use records::{
    ArtifactInfo, ArtifactKind, CampaignState, CollectedSample, DRIFT_DECAY, DRIFT_UM_PER_V2,
    LearningPoint, drift_labels,
};
pub use rig::{
    AbortPolicy, CollectPlan, ConfirmPlan, MAX_RELAYS, ModelCheckPlan, PanelCenter, REFINE_METHODS,
    RefinePlan, RigPlan, TrainPlan,
};
pub use spec::{CampaignSpec, PlantSpec, start_error, start_of};
pub use work::{
    CollectJob, EvalBatch, EvalContext, EvalResult, EvalTask, JobResult, MAX_MEMBERS, Measured,
    RefineSearch, RigJob, RigTelemetry, RigWork, SearchCandidate, TrainJob, TrainResult,
    TrainedModel, TrialJob,
};

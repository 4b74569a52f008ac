//! The twintune wire (package `twintune.v1`): generated messages and services
//! behind [`pb`], the campaign spec as the cluster's domain type
//! ([`campaign::CampaignSpec`], read from TOML by the CLI), conversions
//! between the two, and the one table mapping service errors to gRPC codes
//! ([`ServiceError`]).

pub mod campaign;
mod convert;
mod error;
#[cfg(feature = "test-support")]
pub mod fake_rig;
pub mod rig;

pub use campaign::{CampaignSpec, ParamBounds, PlantSpec, SpecError};
pub use convert::{metrics_from_pb, metrics_to_pb};
pub use error::{ServiceError, refused};
pub use rig::{
    AbortPolicy, CollectPlan, ConfirmPlan, REFINE_METHODS, RefinePlan, RigPlan, TrainPlan,
};

/// Generated code; nothing else in the workspace names prost or tonic types
/// for these messages except through here.
pub mod pb {
    #![allow(clippy::all)]
    tonic::include_proto!("twintune.v1");

    /// The encoded FileDescriptorSet of every twintune .proto, for gRPC
    /// reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/twintune_descriptor.bin"));
}

/// Largest gRPC message either side accepts: models travel whole in one
/// message, well above tonic's 4 MiB default.
pub const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

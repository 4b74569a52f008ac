//! The twintune wire (package `twintune.v1`): generated messages and services
//! behind [`pb`], conversions between them and the domain types
//! (`twintune-campaign`'s spec and records, `twintune-control`'s reference,
//! loop and metrics), and the one table mapping service errors to gRPC codes
//! ([`ServiceError`]).

mod convert;
mod error;
#[cfg(feature = "test-support")]
pub mod fake_rig;
mod work;

pub use convert::{
    campaign_law, context_constraints, context_robust, drift_from_pb, learning_point_from_pb,
    learning_point_to_pb, metrics_from_pb, metrics_to_pb, rerun_from_pb, rerun_to_pb, robust_json,
};
pub use error::{ServiceError, refused};
// Decoding fails with the domain's error, naming the field at fault.
use twintune_campaign::SpecError;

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

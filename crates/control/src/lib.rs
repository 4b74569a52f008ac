//! The controlled system of the paper (section 2): the event-based asymmetric PI
//! controller, the cost of eq. 3, the references, and the batched closed loop.
//!
//! Knows nothing of gRPC, Redis or burn: plants plug in through [`BatchPlant`].

pub mod params;
pub mod plant;

pub use params::{ControllerParams, ParamsError, PARAM_NAMES};
pub use plant::{BatchPlant, PlantError};

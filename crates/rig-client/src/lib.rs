//! The rig client: everything that talks to an actuator's electronics, and
//! nothing of gRPC or Redis. A rig agent runs jobs on it; the CLI's local
//! commands open a device with it directly.
//!
//! - [`url`]: where a device is ([`DeviceUrl`]: `tcp://`, `serial:`, `sim:`).
//! - [`driver`]: the line protocol's blocking request/reply [`LineDriver`].
//! - [`safety`]: the agent's own limits ([`Safety`]), checked before the wire.
//! - [`wire`]: a device over the line protocol as a plant ([`DevicePlant`]).
//! - [`sim`]: the simulated crystal in process as a plant ([`SimPlant`]).
//! - [`rig`]: any of the two behind one type, opened from its URL ([`RigPlant`]).

pub mod driver;
pub mod rig;
pub mod safety;
pub mod sim;
pub mod url;
pub mod wire;

#[cfg(test)]
mod testing;

pub use driver::{DeviceInfo, DeviceLimits, DriverError, LineDriver, Reading};
pub use rig::{RigConfig, RigPlant, Transport};
pub use safety::{Refusal, Safety, SafetyError, SafetyLimits};
pub use sim::SimPlant;
pub use url::{DEFAULT_BAUD, DeviceUrl, DeviceUrlError};
pub use wire::{DevicePlant, OpenError};

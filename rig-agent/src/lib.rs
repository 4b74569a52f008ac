//! The rig agent: attached to one physical actuator, it runs data collection
//! and trials for the coordinator and enforces the hardware limits itself.

pub mod device;
pub mod driver;

pub use device::{DeviceUrl, DeviceUrlError};
pub use driver::{
    DeviceInfo, DeviceLimits, DevicePlant, DriverError, LineDriver, OpenError, Reading, Refusal,
    RigConfig, RigPlant, Safety, SafetyError, SafetyLimits, SimPlant, Transport,
};

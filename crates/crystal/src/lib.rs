//! The simulated Ni-Mn-Ga crystal: the "real actuator" of every test, demo and
//! benchmark (PLANT.md). A hysteron ensemble with pulsed set-and-forget
//! actuation, asymmetric thresholds, non-saturation, thermal drift, sensor
//! noise, ageing and its own clock, all set by a crystal file (TOML).
//!
//! Knows nothing of networks: the TCP device (`twintune rig-sim`) wraps
//! [`Crystal`], the closed loop drives [`CrystalBatch`] through
//! [`twintune_control::BatchPlant`].

mod batch;
mod crystal;
mod params;

pub use batch::CrystalBatch;
pub use crystal::{Crystal, FireError};
pub use params::{
    AgeingParams, CrystalError, CrystalParams, MAX_DOMAINS, MAX_MAGNITUDE, MIN_KAPPA_VOLTS,
    MIN_RESOLUTION_UM, PulseParams, SensorParams, SwitchParams, ThermalParams,
};

/// One control iteration on the paper's rig: 500 ms for the power system to
/// fire the pulse plus a 2.5 s sleep for the crystal to cool.
pub const CONTROL_ITERATION_MS: u64 = 3000;

//! The rig agent: attached to one physical actuator, it runs data collection
//! and trials for the coordinator and enforces the hardware limits itself.
//!
//! [`run`] is the role: it opens the device (through `twintune-rig-client`)
//! on a dedicated thread (`jobs`), connects out to the coordinator and
//! serves it (`session`).

mod jobs;
mod session;

pub use session::{AgentConfig, run};

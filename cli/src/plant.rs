//! Which plant a local command runs on: the simulated crystal in process, a
//! surrogate model, or a device over the rig line protocol.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use twintune_control::BatchPlant;
use twintune_crystal::{CrystalBatch, CrystalParams};
use twintune_rig_client::{DeviceUrl, RigConfig, RigPlant, SafetyLimits};

use crate::exit::InputContext;

#[derive(clap::Args, Clone, Debug, Default)]
#[group(multiple = false)]
pub struct PlantArgs {
    /// Crystal file (TOML) of the simulated crystal [default: the shipped examples/crystal.toml].
    #[arg(long, value_name = "FILE")]
    pub crystal: Option<PathBuf>,
    /// Surrogate model file written by `twintune model train`.
    #[arg(long, value_name = "MODEL")]
    pub model: Option<PathBuf>,
    /// Device speaking the rig line protocol: tcp://HOST:PORT, serial:PATH[?baud=N] or sim:CRYSTAL.toml.
    #[arg(long, value_name = "URL")]
    pub device: Option<String>,
}

/// A plant resolved from the flags, able to make batches of any size.
pub enum PlantSource {
    Crystal {
        params: CrystalParams,
        origin: String,
    },
    /// Loaded once here: `optimize` opens a plant per batch of a few
    /// candidates, thousands of times.
    Model {
        path: PathBuf,
        model: std::sync::Arc<twintune_surrogate::ModelSet>,
    },
    Device {
        url: DeviceUrl,
        text: String,
    },
}

impl PlantArgs {
    pub fn resolve(&self) -> anyhow::Result<PlantSource> {
        if let Some(path) = &self.model {
            let model = twintune_surrogate::ModelSet::load(path)
                .input(format!("model file {}", path.display()))?;
            return Ok(PlantSource::Model {
                path: path.clone(),
                model: std::sync::Arc::new(model),
            });
        }
        if let Some(text) = &self.device {
            let url: DeviceUrl = text.parse().input("--device")?;
            return Ok(PlantSource::Device {
                url,
                text: text.clone(),
            });
        }
        match &self.crystal {
            Some(path) => {
                let params =
                    CrystalParams::load(path).input(format!("crystal file {}", path.display()))?;
                Ok(PlantSource::Crystal {
                    params,
                    origin: path.display().to_string(),
                })
            }
            None => Ok(PlantSource::Crystal {
                params: CrystalParams::default_crystal(),
                origin: "default crystal".into(),
            }),
        }
    }
}

impl PlantSource {
    pub fn describe(&self) -> String {
        match self {
            PlantSource::Crystal { origin, .. } => format!("crystal ({origin})"),
            PlantSource::Model { path, model } if model.is_ensemble() => format!(
                "ensemble {} of {} models",
                path.display(),
                model.members().len()
            ),
            PlantSource::Model { path, .. } => format!("model {}", path.display()),
            PlantSource::Device { text, .. } => format!("device {text}"),
        }
    }

    /// The range a reference must stay within, where the plant knows one.
    pub fn stroke_um(&self) -> Option<(f64, f64)> {
        match self {
            PlantSource::Crystal { params, .. } => Some((0.0, params.stroke_um())),
            _ => None,
        }
    }

    /// A plant of `batch` candidates; `seed` drives the simulated run noise.
    /// Of an ensemble, its first member: one run is one model's (the
    /// ensemble's score is [`twintune_control::evaluate`]'s, over all).
    pub fn open(&self, batch: usize, seed: u64) -> anyhow::Result<Box<dyn BatchPlant>> {
        match self {
            PlantSource::Crystal { params, .. } => {
                Ok(Box::new(CrystalBatch::new(params, seed, batch)))
            }
            PlantSource::Model { model, .. } => Ok(Box::new(
                twintune_surrogate::SurrogatePlant::new(model.first(), batch)?,
            )),
            PlantSource::Device { url, text } => {
                anyhow::ensure!(
                    batch == 1,
                    "a device runs one candidate at a time, {batch} asked"
                );
                let plant = RigPlant::open(url, &rig_config(seed, u64::MAX))
                    .with_context(|| format!("opening device {text}"))?;
                Ok(Box::new(plant))
            }
        }
    }
}

/// `optimize`'s batches through the evaluation the workers run.
impl twintune_control::PlantFactory for PlantSource {
    fn open(
        &self,
        seed: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, twintune_control::PlantError> {
        PlantSource::open(self, lanes, seed).map_err(|e| match self {
            PlantSource::Model { .. } => twintune_control::PlantError::Model(format!("{e:#}")),
            _ => twintune_control::PlantError::Device(format!("{e:#}")),
        })
    }

    fn seedless(&self) -> bool {
        matches!(self, PlantSource::Model { .. })
    }

    fn members(&self) -> usize {
        match self {
            PlantSource::Model { model, .. } => model.members().len(),
            _ => 1,
        }
    }

    fn open_member(
        &self,
        member: usize,
        seed: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, twintune_control::PlantError> {
        match self {
            PlantSource::Model { model, .. } => Ok(Box::new(
                twintune_surrogate::SurrogatePlant::new(&model.members()[member], lanes)
                    .map_err(|e| twintune_control::PlantError::Model(e.to_string()))?,
            )),
            _ => twintune_control::PlantFactory::open(self, seed, lanes),
        }
    }
}

/// Limits for a local command on a device: the device's own (the agent takes
/// the tighter), the paper's 400 V; no cooling sleep on a fast simulated device.
pub fn rig_config(seed: u64, max_pulses: u64) -> RigConfig {
    RigConfig {
        limits: SafetyLimits {
            vmax_volts: 400.0,
            min_interval: Duration::ZERO,
            max_pulses_per_trial: max_pulses,
        },
        cooling: Duration::ZERO,
        timeout: Duration::from_secs(30),
        sim_seed: seed,
    }
}

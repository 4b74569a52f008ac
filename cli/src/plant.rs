//! Which plant a local command runs on: the simulated crystal in process, a
//! surrogate model, or a device over the rig line protocol.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use twintune_control::{BatchPlant, PlantError, PlantFactory};
use twintune_crystal::CrystalParams;
use twintune_plants::SimPlant;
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
    /// The crystal in process or a surrogate: the source the cluster's
    /// workers score on too (`twintune_plants`). A model is loaded once
    /// here: `optimize` opens a plant per batch of a few candidates,
    /// thousands of times.
    Sim {
        plant: SimPlant,
        /// How `describe` names it: the crystal's origin, the model's path.
        label: String,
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
            let label = if model.is_ensemble() {
                format!(
                    "ensemble {} of {} models",
                    path.display(),
                    model.members().len()
                )
            } else {
                format!("model {}", path.display())
            };
            return Ok(PlantSource::Sim {
                plant: SimPlant::Model(std::sync::Arc::new(model)),
                label,
            });
        }
        if let Some(text) = &self.device {
            let url: DeviceUrl = text.parse().input("--device")?;
            return Ok(PlantSource::Device {
                url,
                text: text.clone(),
            });
        }
        let (params, origin) = match &self.crystal {
            Some(path) => (
                CrystalParams::load(path).input(format!("crystal file {}", path.display()))?,
                path.display().to_string(),
            ),
            None => (CrystalParams::default_crystal(), "default crystal".into()),
        };
        Ok(PlantSource::Sim {
            plant: SimPlant::Crystal(params),
            label: format!("crystal ({origin})"),
        })
    }
}

impl PlantSource {
    pub fn describe(&self) -> String {
        match self {
            PlantSource::Sim { label, .. } => label.clone(),
            PlantSource::Device { text, .. } => format!("device {text}"),
        }
    }

    /// The surrogate, where the plant is one.
    pub fn model(&self) -> Option<&std::sync::Arc<twintune_surrogate::ModelSet>> {
        match self {
            PlantSource::Sim {
                plant: SimPlant::Model(m),
                ..
            } => Some(m),
            _ => None,
        }
    }

    /// The range a reference must stay within, where the plant knows one.
    pub fn stroke_um(&self) -> Option<(f64, f64)> {
        match self {
            PlantSource::Sim {
                plant: SimPlant::Crystal(params),
                ..
            } => Some((0.0, params.stroke_um())),
            _ => None,
        }
    }

    /// A plant of `batch` candidates; `seed` drives the simulated run noise.
    /// Of an ensemble, its first member: one run is one model's (the
    /// ensemble's score is [`twintune_control::evaluate`]'s, over all).
    pub fn open(&self, batch: usize, seed: u64) -> anyhow::Result<Box<dyn BatchPlant>> {
        match self {
            PlantSource::Sim { plant, label } => plant
                .open(seed, batch)
                .with_context(|| format!("opening {label}")),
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

/// `optimize`'s batches through the evaluation the workers run, on the
/// workers' plant source.
impl PlantFactory for PlantSource {
    fn open(&self, seed: u64, lanes: usize) -> Result<Box<dyn BatchPlant>, PlantError> {
        match self {
            PlantSource::Sim { plant, .. } => PlantFactory::open(plant, seed, lanes),
            PlantSource::Device { .. } => PlantSource::open(self, lanes, seed)
                .map_err(|e| PlantError::Device(format!("{e:#}"))),
        }
    }

    fn seedless(&self) -> bool {
        match self {
            PlantSource::Sim { plant, .. } => plant.seedless(),
            PlantSource::Device { .. } => false,
        }
    }

    fn members(&self) -> usize {
        match self {
            PlantSource::Sim { plant, .. } => plant.members(),
            PlantSource::Device { .. } => 1,
        }
    }

    fn open_member(
        &self,
        member: usize,
        seed: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, PlantError> {
        match self {
            PlantSource::Sim { plant, .. } => plant.open_member(member, seed, lanes),
            PlantSource::Device { .. } => PlantFactory::open(self, seed, lanes),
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

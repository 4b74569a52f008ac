//! The simulated crystal in process (`sim:CRYSTAL.toml`) as a rig plant,
//! behind the same [`Safety`] as a wire device.

use std::path::Path;
use std::time::{Duration, Instant};

use twintune_control::{BatchPlant, PlantError};
use twintune_crystal::{CrystalBatch, CrystalParams};

use crate::safety::refused;
use crate::{DeviceLimits, OpenError, Safety, SafetyLimits};

/// The simulated crystal in process (`sim:CRYSTAL.toml`), behind the same
/// [`Safety`] as a wire device: one `CrystalBatch` of one member. Its clock is
/// virtual (one control iteration per step); like [`DevicePlant`] it sleeps
/// `cooling` of wall time after each step, zero unless set with
/// [`SimPlant::with_cooling`].
pub struct SimPlant {
    batch: CrystalBatch,
    safety: Safety,
    cooling: Duration,
}

impl SimPlant {
    pub fn new(
        params: &CrystalParams,
        seed: u64,
        agent: SafetyLimits,
    ) -> Result<SimPlant, OpenError> {
        // CrystalBatch::new panics on invalid parameters; report them instead.
        params.validate(&format!("crystal {}", params.name))?;
        let batch = CrystalBatch::new(params, seed, 1);
        // The crystal's own interval is met on its virtual clock by every
        // iteration; the wall-clock interval is the agent's alone.
        let device = DeviceLimits {
            vmax_volts: batch.crystal(0).vmax(),
            min_interval: Duration::ZERO,
        };
        Ok(SimPlant {
            batch,
            safety: Safety::new(agent, device)?,
            cooling: Duration::ZERO,
        })
    }

    /// Sleeps `cooling` of wall time after each step.
    pub fn with_cooling(mut self, cooling: Duration) -> SimPlant {
        self.cooling = cooling;
        self
    }

    /// Loads the crystal file and builds the plant.
    pub fn open(crystal: &Path, seed: u64, agent: SafetyLimits) -> Result<SimPlant, OpenError> {
        SimPlant::new(&CrystalParams::load(crystal)?, seed, agent)
    }

    pub fn batch(&self) -> &CrystalBatch {
        &self.batch
    }

    pub fn safety(&self) -> &Safety {
        &self.safety
    }

    pub fn start_trial(&mut self) {
        self.safety.start_trial();
    }

    pub fn estop(&mut self) {
        self.safety.set_estopped(true);
    }

    pub fn reset(&mut self) {
        self.safety.set_estopped(false);
    }
}

impl BatchPlant for SimPlant {
    fn batch_size(&self) -> usize {
        1
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.batch.measure(positions_um)
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        if volts.len() != 1 {
            return Err(PlantError::BatchMismatch {
                plant: 1,
                got: volts.len(),
            });
        }
        if let Some(v) = volts[0] {
            let now = Instant::now();
            self.safety.check(v, now).map_err(|r| refused(v, r))?;
            self.safety.record_fire(now);
        }
        self.batch.step(volts, positions_um)?;
        if !self.cooling.is_zero() {
            std::thread::sleep(self.cooling);
        }
        Ok(())
    }
}

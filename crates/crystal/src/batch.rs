//! B identical crystals behind [`BatchPlant`]: the candidates of one batch are
//! compared on the same crystal with common random numbers.

use twintune_control::{BatchPlant, PlantError};

use crate::{CONTROL_ITERATION_MS, Crystal, CrystalParams};

/// B clones of one `Crystal::new(params, seed)`. Each member keeps its own
/// RNG, so member b behaves exactly like a lone crystal driven by the same
/// commands, whatever the other members do.
#[derive(Debug, Clone)]
pub struct CrystalBatch {
    crystals: Vec<Crystal>,
    iteration_ms: u64,
}

impl CrystalBatch {
    /// Panics if `params` fail validation (see [`Crystal::new`]).
    pub fn new(params: &CrystalParams, seed: u64, batch: usize) -> Self {
        let one = Crystal::new(params, seed);
        CrystalBatch {
            crystals: vec![one; batch],
            iteration_ms: CONTROL_ITERATION_MS,
        }
    }

    /// Simulated time that each measurement closes (default
    /// [`CONTROL_ITERATION_MS`]). Below the crystal's minimum pulse interval,
    /// consecutive pulses are refused as busy.
    pub fn with_iteration_ms(mut self, ms: u64) -> Self {
        self.iteration_ms = ms;
        self
    }

    pub fn iteration_ms(&self) -> u64 {
        self.iteration_ms
    }

    pub fn crystals(&self) -> &[Crystal] {
        &self.crystals
    }

    pub fn crystal(&self, b: usize) -> &Crystal {
        &self.crystals[b]
    }

    fn check_len(&self, got: usize) -> Result<(), PlantError> {
        if got != self.crystals.len() {
            return Err(PlantError::BatchMismatch {
                plant: self.crystals.len(),
                got,
            });
        }
        Ok(())
    }
}

impl BatchPlant for CrystalBatch {
    fn batch_size(&self) -> usize {
        self.crystals.len()
    }

    /// For each crystal: `wait_ms(iteration_ms)` then `measure()` (the fast
    /// clock: every measurement closes one control iteration).
    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.check_len(positions_um.len())?;
        for (c, y) in self.crystals.iter_mut().zip(positions_um.iter_mut()) {
            c.wait_ms(self.iteration_ms);
            *y = c.measure();
        }
        Ok(())
    }

    /// For each crystal b: `fire(v)` when `volts[b]` is `Some(v)`, then
    /// `wait_ms(iteration_ms)`, then `measure()`. Every pulse is checked
    /// before any is fired, so a refused one leaves the whole batch untouched.
    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.check_len(volts.len())?;
        self.check_len(positions_um.len())?;
        for (c, v) in self.crystals.iter().zip(volts) {
            if let Some(v) = *v {
                c.check_fire(v).map_err(|e| PlantError::Refused {
                    volts: v,
                    reason: e.to_string(),
                })?;
            }
        }
        for ((c, v), y) in self
            .crystals
            .iter_mut()
            .zip(volts)
            .zip(positions_um.iter_mut())
        {
            if let Some(v) = *v {
                // checked above; fire() re-checks and cannot fail here
                c.fire(v).map_err(|e| PlantError::Refused {
                    volts: v,
                    reason: e.to_string(),
                })?;
            }
            c.wait_ms(self.iteration_ms);
            *y = c.measure();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn commands(b: usize, k: usize) -> Option<f64> {
        // a different, deterministic command stream per member, some idle steps
        match (b * 7 + k * 3) % 5 {
            0 => None,
            1 => Some(150.0 + (b as f64) * 10.0),
            2 => Some(-250.0 - (k % 7) as f64 * 15.0),
            3 => Some(300.0),
            _ => Some(-380.0),
        }
    }

    #[test]
    fn crystal_batch_member_equals_lone_crystal() {
        let p = CrystalParams::default_crystal();
        let mut batch = CrystalBatch::new(&p, 42, 4);
        let mut lone: Vec<Crystal> = (0..4).map(|_| Crystal::new(&p, 42)).collect();
        let mut ys = vec![0.0; 4];
        batch.measure(&mut ys).unwrap();
        for (b, c) in lone.iter_mut().enumerate() {
            c.wait_ms(CONTROL_ITERATION_MS);
            assert_eq!(ys[b], c.measure());
        }
        for k in 0..60 {
            let volts: Vec<Option<f64>> = (0..4).map(|b| commands(b, k)).collect();
            batch.step(&volts, &mut ys).unwrap();
            for (b, c) in lone.iter_mut().enumerate() {
                if let Some(v) = volts[b] {
                    c.fire(v).unwrap();
                }
                c.wait_ms(CONTROL_ITERATION_MS);
                assert_eq!(
                    ys[b].to_bits(),
                    c.measure().to_bits(),
                    "member {b} at step {k}"
                );
            }
        }
        for (b, c) in lone.iter().enumerate() {
            assert_eq!(batch.crystal(b).now_ms(), c.now_ms());
            assert_eq!(batch.crystal(b).pulses_fired(), c.pulses_fired());
        }
    }

    #[test]
    fn batch_members_start_identical_common_random_numbers() {
        let mut batch = CrystalBatch::new(&CrystalParams::default_crystal(), 3, 3);
        let mut ys = vec![0.0; 3];
        batch.step(&[Some(260.0); 3], &mut ys).unwrap();
        assert_eq!(ys[0], ys[1]);
        assert_eq!(ys[1], ys[2]);
    }

    #[test]
    fn limit_becomes_refused_and_leaves_the_batch_untouched() {
        let mut batch = CrystalBatch::new(&CrystalParams::default_crystal(), 3, 2);
        let before: Vec<u64> = batch.crystals().iter().map(|c| c.now_ms()).collect();
        let mut ys = vec![0.0; 2];
        let err = batch
            .step(&[Some(100.0), Some(450.0)], &mut ys)
            .unwrap_err();
        match &err {
            PlantError::Refused { volts, reason } => {
                assert_eq!(*volts, 450.0);
                assert!(reason.contains("limit"), "{reason}");
            }
            other => panic!("expected refused, got {other:?}"),
        }
        assert_eq!(batch.crystal(0).pulses_fired(), 0);
        let after: Vec<u64> = batch.crystals().iter().map(|c| c.now_ms()).collect();
        assert_eq!(before, after);
    }

    #[test]
    fn short_iteration_makes_consecutive_pulses_busy() {
        let mut batch =
            CrystalBatch::new(&CrystalParams::default_crystal(), 3, 1).with_iteration_ms(200);
        let mut ys = vec![0.0; 1];
        batch.step(&[Some(100.0)], &mut ys).unwrap();
        let err = batch.step(&[Some(100.0)], &mut ys).unwrap_err();
        assert!(err.to_string().contains("minimum interval"), "{err}");
    }

    #[test]
    fn batch_size_mismatch_is_an_error() {
        let mut batch = CrystalBatch::new(&CrystalParams::default_crystal(), 3, 2);
        let mut ys = vec![0.0; 3];
        assert!(matches!(
            batch.measure(&mut ys),
            Err(PlantError::BatchMismatch { plant: 2, got: 3 })
        ));
        let mut ys = vec![0.0; 2];
        assert!(matches!(
            batch.step(&[None], &mut ys),
            Err(PlantError::BatchMismatch { plant: 2, got: 1 })
        ));
    }
}

//! The batched plant interface every actuator stand-in implements: the
//! simulated crystal, the burn surrogate and a real rig over the line protocol.

/// A plant that advances `batch_size()` independent candidates (closed loops)
/// by one control iteration per call. Candidate `b` only ever sees `volts[b]`.
///
/// One control iteration is: fire the pulse (if any), let the power system
/// recover and the crystal cool (the paper: 500 ms + 2.5 s), then measure.
pub trait BatchPlant {
    /// Number of candidates advanced per call.
    fn batch_size(&self) -> usize;

    /// Measured positions (um) of every candidate before the first iteration.
    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError>;

    /// One control iteration. `volts[b]` is `Some(v)` when candidate b fires a
    /// pulse of `v` volts (+ contraction, - expansion) and `None` when its
    /// controller fired no event. Writes the positions measured afterwards.
    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError>;

    /// Gives lane b the run-noise seed `seeds[b]`, before its first
    /// reading: scenarios sharing one plant each keep their own noise. A
    /// plant whose noise is its own (a device, a crystal batch opened with
    /// its seed) ignores it.
    fn seed_lanes(&mut self, seeds: &[u64]) -> Result<(), PlantError> {
        let _ = seeds;
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("batch size mismatch: plant holds {plant} candidates, got {got}")]
    BatchMismatch { plant: usize, got: usize },
    #[error("pulse of {volts} V refused: {reason}")]
    Refused { volts: f64, reason: String },
    #[error("device: {0}")]
    Device(String),
    #[error("model: {0}")]
    Model(String),
}

/// Several plants side by side as one: lanes `0..n0` are the first part's,
/// the next `n1` the second's, and so on. An ensemble of models scores a
/// batch this way, each member a block of lanes, in one closed loop.
pub struct SplitPlant {
    parts: Vec<Box<dyn BatchPlant>>,
    lanes: usize,
}

impl SplitPlant {
    pub fn new(parts: Vec<Box<dyn BatchPlant>>) -> SplitPlant {
        let lanes = parts.iter().map(|p| p.batch_size()).sum();
        SplitPlant { parts, lanes }
    }

    /// Refuses a call for `got` lanes where the parts hold another number.
    fn check_lanes(&self, got: usize) -> Result<(), PlantError> {
        if got != self.lanes {
            return Err(PlantError::BatchMismatch {
                plant: self.lanes,
                got,
            });
        }
        Ok(())
    }
}

impl BatchPlant for SplitPlant {
    fn batch_size(&self) -> usize {
        self.lanes
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        self.check_lanes(positions_um.len())?;
        let mut rest = positions_um;
        for p in &mut self.parts {
            let (mine, tail) = rest.split_at_mut(p.batch_size());
            p.measure(mine)?;
            rest = tail;
        }
        Ok(())
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        if volts.len() != self.lanes || positions_um.len() != self.lanes {
            return Err(PlantError::BatchMismatch {
                plant: self.lanes,
                got: volts.len().max(positions_um.len()),
            });
        }
        let (mut v, mut y) = (volts, positions_um);
        for p in &mut self.parts {
            let n = p.batch_size();
            let (mine_v, tail_v) = v.split_at(n);
            let (mine_y, tail_y) = y.split_at_mut(n);
            p.step(mine_v, mine_y)?;
            (v, y) = (tail_v, tail_y);
        }
        Ok(())
    }

    fn seed_lanes(&mut self, seeds: &[u64]) -> Result<(), PlantError> {
        self.check_lanes(seeds.len())?;
        let mut rest = seeds;
        for p in &mut self.parts {
            let (mine, tail) = rest.split_at(p.batch_size());
            p.seed_lanes(mine)?;
            rest = tail;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lane b sits at `offset + b` and adds every pulse's volts.
    struct Adder {
        y: Vec<f64>,
    }

    impl BatchPlant for Adder {
        fn batch_size(&self) -> usize {
            self.y.len()
        }
        fn measure(&mut self, p: &mut [f64]) -> Result<(), PlantError> {
            p.copy_from_slice(&self.y);
            Ok(())
        }
        fn step(&mut self, v: &[Option<f64>], p: &mut [f64]) -> Result<(), PlantError> {
            for ((y, v), p) in self.y.iter_mut().zip(v).zip(p) {
                *y += v.unwrap_or(0.0);
                *p = *y;
            }
            Ok(())
        }
    }

    #[test]
    fn a_split_plant_hands_each_part_its_own_lanes() {
        let adder = |offset: f64, n: usize| -> Box<dyn BatchPlant> {
            Box::new(Adder {
                y: (0..n).map(|b| offset + b as f64).collect(),
            })
        };
        let mut p = SplitPlant::new(vec![adder(0.0, 2), adder(100.0, 3)]);
        assert_eq!(p.batch_size(), 5);
        let mut y = vec![0.0; 5];
        p.measure(&mut y).unwrap();
        assert_eq!(y, [0.0, 1.0, 100.0, 101.0, 102.0]);
        p.step(&[Some(1.0), None, None, Some(-2.0), Some(3.0)], &mut y)
            .unwrap();
        assert_eq!(y, [1.0, 1.0, 100.0, 99.0, 105.0]);
        assert!(p.step(&[None; 4], &mut [0.0; 4]).is_err());
    }
}

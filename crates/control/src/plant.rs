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

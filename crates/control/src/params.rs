//! The eight tuned parameters of the controller (paper eq. 1 and 2).

use serde::{Deserialize, Serialize};

/// Parameter names in their canonical order; every vector form of
/// [`ControllerParams`] (optimisers, wire, CSV columns) uses this order.
pub const PARAM_NAMES: [&str; 8] = [
    "kp_c", "ki_c", "kp_e", "ki_e", "eps_c", "eps_e", "sigma_c", "sigma_e",
];

/// Gains of the asymmetric PI (eq. 2) and thresholds of the event law (eq. 1),
/// one set for contraction (`_c`, u > 0) and one for expansion (`_e`, u <= 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerParams {
    pub kp_c: f64,
    pub ki_c: f64,
    pub kp_e: f64,
    pub ki_e: f64,
    pub eps_c: f64,
    pub eps_e: f64,
    pub sigma_c: f64,
    pub sigma_e: f64,
}

/// The default Lambda, `[min, max]` per parameter in [`PARAM_NAMES`] order:
/// a designer's box around the paper's gains, wide enough to hold both of
/// the paper's optima (simulated, and refined on the rig: ki_e 197.71) with
/// room for the walk to move.
pub const DEFAULT_LAMBDA: [[f64; 2]; 8] = [
    [0.0, 10.0],  // kp_c
    [0.0, 600.0], // ki_c
    [0.0, 10.0],  // kp_e
    [0.0, 400.0], // ki_e
    [0.0, 5.0],   // eps_c
    [0.0, 5.0],   // eps_e
    [0.0, 0.5],   // sigma_c
    [0.0, 0.5],   // sigma_e
];

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ParamsError {
    #[error("parameter {name} is not finite ({value})")]
    NotFinite { name: &'static str, value: f64 },
    #[error("parameter {name} must be >= 0, got {value}")]
    Negative { name: &'static str, value: f64 },
    #[error("expected {expected} parameter values, got {got}")]
    WrongLength { expected: usize, got: usize },
}

impl ControllerParams {
    /// The paper's simulated optimum (section 5), a sensible manual P[0].
    pub const PAPER_SIMULATED: ControllerParams = ControllerParams {
        kp_c: 1.8,
        ki_c: 266.78,
        kp_e: 2.075,
        ki_e: 22.165,
        eps_c: 0.66,
        eps_e: 0.43,
        sigma_c: 0.0,
        sigma_e: 0.0,
    };

    pub fn to_array(&self) -> [f64; 8] {
        [
            self.kp_c,
            self.ki_c,
            self.kp_e,
            self.ki_e,
            self.eps_c,
            self.eps_e,
            self.sigma_c,
            self.sigma_e,
        ]
    }

    pub fn from_array(v: [f64; 8]) -> Self {
        ControllerParams {
            kp_c: v[0],
            ki_c: v[1],
            kp_e: v[2],
            ki_e: v[3],
            eps_c: v[4],
            eps_e: v[5],
            sigma_c: v[6],
            sigma_e: v[7],
        }
    }

    /// From a slice in [`PARAM_NAMES`] order, checked with [`Self::validate`].
    pub fn from_slice(v: &[f64]) -> Result<Self, ParamsError> {
        let arr: [f64; 8] = v.try_into().map_err(|_| ParamsError::WrongLength {
            expected: 8,
            got: v.len(),
        })?;
        let p = Self::from_array(arr);
        p.validate()?;
        Ok(p)
    }

    /// Every parameter finite and non-negative (gains and thresholds are
    /// magnitudes; the sign of the action comes from the error).
    pub fn validate(&self) -> Result<(), ParamsError> {
        for (name, value) in PARAM_NAMES.iter().zip(self.to_array()) {
            if !value.is_finite() {
                return Err(ParamsError::NotFinite { name, value });
            }
            if value < 0.0 {
                return Err(ParamsError::Negative { name, value });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_round_trip_keeps_canonical_order() {
        let p = ControllerParams::PAPER_SIMULATED;
        assert_eq!(ControllerParams::from_array(p.to_array()), p);
        assert_eq!(p.to_array()[1], p.ki_c);
    }

    #[test]
    fn validate_names_the_bad_parameter() {
        let mut p = ControllerParams::PAPER_SIMULATED;
        p.eps_e = f64::NAN;
        let err = p.validate().unwrap_err().to_string();
        assert!(err.contains("eps_e"), "{err}");
        p.eps_e = -1.0;
        assert!(p.validate().unwrap_err().to_string().contains("eps_e"));
    }
}

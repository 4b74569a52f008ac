//! The constraint set Lambda: one closed interval per parameter.

use serde::{Deserialize, Serialize};

use crate::OptimError;

/// Per-parameter box constraints `lo[i] < hi[i]`.
///
/// Build with [`Bounds::new`]; a deserialised value is checked again by the
/// optimisers' constructors ([`Bounds::validate`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    /// Parameter names, used only in error messages; empty means `p0, p1, ..`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    names: Vec<String>,
}

impl Bounds {
    /// Checked bounds. `names` may be empty (then `p0, p1, ..` are used) or
    /// must have one name per parameter.
    pub fn new(lo: Vec<f64>, hi: Vec<f64>, names: &[&str]) -> Result<Bounds, OptimError> {
        let b = Bounds {
            lo,
            hi,
            names: names.iter().map(|s| s.to_string()).collect(),
        };
        b.validate()?;
        Ok(b)
    }

    /// Every interval finite and non-empty, lengths consistent.
    pub fn validate(&self) -> Result<(), OptimError> {
        if self.lo.len() != self.hi.len()
            || (!self.names.is_empty() && self.names.len() != self.lo.len())
        {
            return Err(OptimError::BoundsLength {
                lo: self.lo.len(),
                hi: self.hi.len(),
                names: self.names.len(),
            });
        }
        if self.lo.is_empty() {
            return Err(OptimError::NoParameters);
        }
        for i in 0..self.lo.len() {
            let (lo, hi) = (self.lo[i], self.hi[i]);
            for (which, value) in [("min", lo), ("max", hi)] {
                if !value.is_finite() {
                    return Err(OptimError::BoundNotFinite {
                        name: self.name(i),
                        which,
                        value,
                    });
                }
            }
            if lo >= hi {
                return Err(OptimError::EmptyRange {
                    name: self.name(i),
                    lo,
                    hi,
                });
            }
        }
        Ok(())
    }

    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Name of parameter `i`, for messages.
    pub fn name(&self, i: usize) -> String {
        self.names
            .get(i)
            .cloned()
            .unwrap_or_else(|| format!("p{i}"))
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn width(&self, i: usize) -> f64 {
        self.hi[i] - self.lo[i]
    }

    /// Checks a user-given point (`what` names it in the error): right
    /// length, finite, inside Lambda.
    pub fn check_point(&self, what: &'static str, p: &[f64]) -> Result<(), OptimError> {
        if p.len() != self.dim() {
            return Err(OptimError::PointLength {
                what,
                expected: self.dim(),
                got: p.len(),
            });
        }
        for (i, &value) in p.iter().enumerate() {
            if !value.is_finite() {
                return Err(OptimError::PointNotFinite {
                    what,
                    name: self.name(i),
                    value,
                });
            }
            if value < self.lo[i] || value > self.hi[i] {
                return Err(OptimError::PointOutside {
                    what,
                    name: self.name(i),
                    value,
                    lo: self.lo[i],
                    hi: self.hi[i],
                });
            }
        }
        Ok(())
    }

    /// Brings `x` back into `[lo, hi]`: a value past a bound is reflected at
    /// that bound (so proposals near a wall are not piled up on it), and what
    /// is still outside after one reflection (a step wider than the box) is
    /// clipped. A non-finite value goes to the interval's middle so it never
    /// escapes.
    #[inline]
    pub fn reflect(&self, i: usize, x: f64) -> f64 {
        let (lo, hi) = (self.lo[i], self.hi[i]);
        let y = if x > hi {
            hi - (x - hi)
        } else if x < lo {
            lo + (lo - x)
        } else {
            return x;
        };
        if !y.is_finite() {
            0.5 * (lo + hi)
        } else {
            y.clamp(lo, hi)
        }
    }

    /// Clips `x` into `[lo, hi]` (NaN becomes the middle).
    #[inline]
    pub fn clip(&self, i: usize, x: f64) -> f64 {
        if x.is_nan() {
            0.5 * (self.lo[i] + self.hi[i])
        } else {
            x.clamp(self.lo[i], self.hi[i])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b() -> Bounds {
        Bounds::new(vec![0.0, -1.0], vec![1.0, 1.0], &["kp_c", "ki_c"]).unwrap()
    }

    #[test]
    fn empty_range_error_names_the_parameter() {
        let err = Bounds::new(vec![0.0, 2.0], vec![1.0, 2.0], &["kp_c", "ki_c"]).unwrap_err();
        assert_eq!(
            err,
            OptimError::EmptyRange {
                name: "ki_c".into(),
                lo: 2.0,
                hi: 2.0
            }
        );
        assert!(err.to_string().contains("ki_c"));
    }

    #[test]
    fn nan_bound_is_rejected_with_its_name() {
        let err = Bounds::new(vec![0.0, f64::NAN], vec![1.0, 2.0], &[]).unwrap_err();
        assert!(err.to_string().contains("p1"), "{err}");
        assert!(err.to_string().contains("min"), "{err}");
    }

    #[test]
    fn mismatched_lengths_are_rejected() {
        let err = Bounds::new(vec![0.0], vec![1.0, 2.0], &[]).unwrap_err();
        assert!(matches!(err, OptimError::BoundsLength { lo: 1, hi: 2, .. }));
        let err = Bounds::new(vec![], vec![], &[]).unwrap_err();
        assert_eq!(err, OptimError::NoParameters);
    }

    #[test]
    fn point_outside_names_the_parameter_and_what() {
        let err = b().check_point("start", &[0.5, 3.0]).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("start") && msg.contains("ki_c"), "{msg}");
        let err = b().check_point("start", &[f64::NAN, 0.0]).unwrap_err();
        assert!(err.to_string().contains("kp_c"));
    }

    #[test]
    fn reflect_mirrors_at_the_bound_then_clips() {
        let b = b();
        assert_eq!(b.reflect(0, 1.25), 0.75);
        assert_eq!(b.reflect(0, -0.25), 0.25);
        assert_eq!(b.reflect(0, 5.0), 0.0); // reflected to -3, clipped
        assert_eq!(b.reflect(0, 0.3), 0.3);
        assert_eq!(b.reflect(1, f64::INFINITY), 0.0);
    }

    #[test]
    fn serde_round_trip_keeps_names() {
        let b = b();
        let json = serde_json::to_string(&b).unwrap();
        let back: Bounds = serde_json::from_str(&json).unwrap();
        assert_eq!(back, b);
        assert_eq!(back.name(1), "ki_c");
    }
}

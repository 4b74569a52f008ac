//! Errors of the optimisers; every message names the field at fault.

/// Rejected input, found before any work is done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OptimError {
    #[error("bounds: no parameters given")]
    NoParameters,
    #[error("bounds: {lo} lower values, {hi} upper values and {names} names; they must match")]
    BoundsLength { lo: usize, hi: usize, names: usize },
    #[error("bounds of {name}: {which} is not finite ({value})")]
    BoundNotFinite {
        name: String,
        which: &'static str,
        value: f64,
    },
    #[error("bounds of {name}: min {lo} must be below max {hi}")]
    EmptyRange { name: String, lo: f64, hi: f64 },
    #[error("{what}: expected {expected} values (one per parameter), got {got}")]
    PointLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what}: {name} is not finite ({value})")]
    PointNotFinite {
        what: &'static str,
        name: String,
        value: f64,
    },
    #[error("{what}: {name} = {value} is outside its bounds [{lo}, {hi}]")]
    PointOutside {
        what: &'static str,
        name: String,
        value: f64,
        lo: f64,
        hi: f64,
    },
    #[error("config field {field}: {reason}")]
    Config { field: &'static str, reason: String },
    #[error("optimizer state: {0}")]
    State(String),
    #[error("evaluator returned {got} costs for a batch of {expected} candidates")]
    EvalLength { expected: usize, got: usize },
}

pub(crate) fn config_err(field: &'static str, reason: impl Into<String>) -> OptimError {
    OptimError::Config {
        field,
        reason: reason.into(),
    }
}

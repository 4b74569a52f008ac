//! The one error of a rejected spec, naming the field at fault.

/// A rejected spec; `field` is the TOML path of the culprit (`bounds.kp_c`,
/// `random_walk.budget`, `reference`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SpecError {
    pub field: String,
    pub message: String,
}

impl SpecError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        SpecError {
            field: field.into(),
            message: message.into(),
        }
    }
}

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SurrogateError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: not a twintune surrogate model file (bad magic)")]
    NotAModel { origin: String },
    #[error("{origin}: truncated model file: {what} needs {needed} bytes, file has {got}")]
    Truncated {
        origin: String,
        what: &'static str,
        needed: usize,
        got: usize,
    },
    #[error(
        "{origin}: model file format version {found}, this build reads versions 1 to {expected}"
    )]
    Version {
        origin: String,
        found: u32,
        expected: u32,
    },
    #[error("{origin}: corrupted model file: content hash {found} does not match stored {stored}")]
    Corrupted {
        origin: String,
        stored: String,
        found: String,
    },
    #[error("{origin}: bad model header: {message}")]
    Header { origin: String, message: String },
    #[error("invalid config {field}: {message}")]
    Config {
        field: &'static str,
        message: String,
    },
    #[error("dataset: {0}")]
    Data(String),
    #[error("plot {path}: {message}")]
    Plot { path: PathBuf, message: String },
}

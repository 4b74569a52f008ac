//! Who may talk to the coordinator, and how privately.
//!
//! - [`Tokens`]: one bearer token per [`Role`] (operator, worker, rig) from a
//!   file or `TWINTUNE_*_TOKEN`, compared in constant time.
//! - [`policy`]: the path-to-role rule and [`AuthLayer`], the tower layer
//!   that answers UNAUTHENTICATED (no or unknown token) or
//!   PERMISSION_DENIED (a known token of the wrong role) before any handler.
//! - [`tls`]: rustls settings from PEM files, mutual TLS as an option.
//! - [`ClientSecurity`]: what every client (CLI, worker, rig agent) uses to
//!   connect: TLS for `https://`, the token on every call.
//!
//! - [`reach`]: the coordinators a client may use (active and standby) and
//!   the jittered backoff between tries.
//!
//! Knows gRPC transport, nothing of campaigns or Redis.

pub mod client;
pub mod policy;
pub mod reach;
pub mod tls;
pub mod tokens;

pub use client::{AuthChannel, BearerToken, ClientSecurity, error_chain};
pub use policy::{Access, AuthLayer, Caller, access, authorize};
pub use reach::{Backoff, Coordinators};
pub use tokens::{Role, Secret, Tokens, client_token};

/// The coordinator's listener settings.
#[derive(Clone, Debug, Default)]
pub struct ServerSecurity {
    pub tokens: Tokens,
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// The same TLS for the metrics listener.
    pub metrics_tls: Option<std::sync::Arc<rustls::ServerConfig>>,
    /// Serve gRPC reflection (operators only, like everything not named in
    /// the policy).
    pub reflection: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error("reading {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Token { origin: String, message: String },
    #[error("tls: {path} {message}")]
    Tls { path: String, message: String },
    #[error("coordinator url {url}: {message}")]
    Url { url: String, message: String },
    #[error("connecting to coordinator {url}: {message}")]
    Connect { url: String, message: String },
}

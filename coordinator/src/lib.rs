//! The coordinator: accepts campaigns, runs their chains and populations,
//! leases batches of candidates to workers, applies each result exactly once
//! and keeps every piece of state in the [`Store`] so a restarted coordinator
//! resumes where the last one stopped.
//!
//! [`core::Core`] is the plain state machine; [`service`] holds the gRPC
//! adapters over it; [`run`] wires them to a listener and a store.

pub mod core;
pub mod dashboard;
pub mod http;
pub mod metrics;
pub mod service;

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

pub use service::{Coordinator, Leadership, Limits, ListenerLimits, ServeOptions, serve};
use twintune_store::{DEFAULT_PREFIX, RedisStore};

#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    pub listen: SocketAddr,
    /// `redis://[user:password@]host:port[/db]`.
    pub redis_url: String,
    pub key_prefix: String,
    /// Most candidates per batch.
    pub batch_size: usize,
    /// How long a worker has to answer a batch before it is handed out again.
    pub lease: Duration,
    /// Where to serve Prometheus text on `GET /metrics`; `None`: nowhere.
    pub metrics: Option<SocketAddr>,
    /// A metrics scrape must send the operator token (when tokens are on).
    pub metrics_token: bool,
    /// Where to serve the web dashboard; `None`: nowhere.
    pub dashboard: Option<SocketAddr>,
    pub listener_limits: ListenerLimits,
    pub limits: Limits,
    pub security: twintune_security::ServerSecurity,
    /// Serve a non-loopback address without tokens (a trusted network only).
    pub allow_unauthenticated: bool,
    pub leadership: Leadership,
}

impl CoordinatorConfig {
    pub fn new(listen: SocketAddr, redis_url: impl Into<String>) -> Self {
        CoordinatorConfig {
            listen,
            redis_url: redis_url.into(),
            key_prefix: DEFAULT_PREFIX.to_string(),
            batch_size: 256,
            lease: Duration::from_secs(30),
            metrics: None,
            metrics_token: false,
            dashboard: None,
            listener_limits: ListenerLimits::default(),
            limits: Limits::default(),
            security: Default::default(),
            allow_unauthenticated: false,
            leadership: Leadership::default(),
        }
    }
}

/// Connects to Redis, resumes every running campaign, serves until
/// `shutdown` resolves, then drains (health NOT_SERVING, no new leases,
/// in-flight results applied and persisted) and returns.
pub async fn run(
    config: CoordinatorConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    use anyhow::Context;
    if config.security.tokens.is_empty() {
        if !config.listen.ip().is_loopback() && !config.allow_unauthenticated {
            anyhow::bail!(
                "refusing to serve {} without authentication: set TWINTUNE_OPERATOR_TOKEN, TWINTUNE_WORKER_TOKEN and TWINTUNE_RIG_TOKEN (or --tokens-file), or pass --allow-unauthenticated on a trusted network",
                config.listen
            );
        }
        tracing::warn!(listen = %config.listen, "authentication is off: no tokens configured");
    } else {
        let missing: Vec<&str> = twintune_security::Role::ALL
            .into_iter()
            .filter(|r| !config.security.tokens.roles().contains(r))
            .map(|r| r.as_str())
            .collect();
        if !missing.is_empty() {
            tracing::warn!(roles = ?missing, "no token for these roles: nobody can act as them");
        }
    }
    let store = RedisStore::connect(&config.redis_url, &config.key_prefix)
        .await
        .with_context(|| format!("connecting to redis at {}", redact(&config.redis_url)))?;
    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding {}", config.listen))?;
    tracing::info!(addr = %listener.local_addr()?, "coordinator listening");
    let metrics = match config.metrics {
        Some(addr) => {
            let l = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding the metrics address {addr}"))?;
            tracing::info!(addr = %l.local_addr()?, "serving prometheus metrics on /metrics");
            Some(l)
        }
        None => None,
    };
    let dashboard = match config.dashboard {
        Some(addr) => {
            if !addr.ip().is_loopback()
                && config.security.tokens.is_empty()
                && !config.allow_unauthenticated
            {
                anyhow::bail!(
                    "refusing to serve the dashboard on {addr} without authentication: set TWINTUNE_OPERATOR_TOKEN (or --tokens-file), or pass --allow-unauthenticated on a trusted network"
                );
            }
            let l = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding the dashboard address {addr}"))?;
            let scheme = if config.security.metrics_tls.is_some() {
                "https"
            } else {
                "http"
            };
            tracing::info!(url = %format!("{scheme}://{}/", l.local_addr()?), "serving the dashboard");
            Some(l)
        }
        None => None,
    };
    let companions = dashboard
        .map(|l| {
            dashboard::companion(
                l,
                config.security.metrics_tls.clone(),
                config.security.tokens.clone(),
            )
        })
        .into_iter()
        .collect();
    let opts = ServeOptions {
        batch_size: config.batch_size,
        lease: config.lease,
        limits: config.limits,
        metrics,
        metrics_token: config.metrics_token,
        companions,
        listener: config.listener_limits,
        security: config.security,
        leadership: config.leadership,
    };
    serve(listener, store, opts, shutdown).await
}

/// The URL without its password, for logs and errors.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let creds = &url[s + 3..at];
            let user = creds.split(':').next().unwrap_or("");
            format!("{}{user}:***{}", &url[..s + 3], &url[at..])
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn redact_hides_the_password_only() {
        assert_eq!(
            super::redact("redis://u:secret@h:1/0"),
            "redis://u:***@h:1/0"
        );
        assert_eq!(super::redact("redis://h:1"), "redis://h:1");
    }
}

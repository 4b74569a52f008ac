//! [`serve`]: the coordinator started from the store, every service (plus
//! health, and reflection when enabled) on one listener, and the drain on
//! shutdown.

use std::future::Future;
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use tonic::server::NamedService;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;
use twintune_proto::pb::campaign_service_server::CampaignServiceServer;
use twintune_proto::pb::model_service_server::ModelServiceServer;
use twintune_proto::pb::rig_service_server::RigServiceServer;
use twintune_proto::pb::worker_service_server::WorkerServiceServer;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_store::Store;

use super::{Coordinator, Handle, Limits};

/// How [`serve`] runs: batching, leases, limits, metrics and security.
pub struct ServeOptions {
    /// Most candidates per batch.
    pub batch_size: usize,
    /// How long a worker has to answer a batch before it is handed out again.
    pub lease: Duration,
    pub limits: Limits,
    /// Where to serve Prometheus text on `GET /metrics`.
    pub metrics: Option<tokio::net::TcpListener>,
    pub security: twintune_security::ServerSecurity,
}

impl ServeOptions {
    pub fn new(batch_size: usize, lease: Duration) -> ServeOptions {
        ServeOptions {
            batch_size,
            lease,
            limits: Limits::default(),
            metrics: None,
            security: Default::default(),
        }
    }
}

/// Every service this coordinator serves, by its gRPC name, and "" (the
/// server as a whole): one list for serving and for the drain.
fn served<S: Store + Clone>() -> [&'static str; 5] {
    [
        "",
        <CampaignServiceServer<Handle<S>> as NamedService>::NAME,
        <WorkerServiceServer<Handle<S>> as NamedService>::NAME,
        <RigServiceServer<Handle<S>> as NamedService>::NAME,
        <ModelServiceServer<Handle<S>> as NamedService>::NAME,
    ]
}

async fn set_health<S: Store + Clone>(health: &HealthReporter, status: ServingStatus) {
    for name in served::<S>() {
        health.set_service_status(name, status).await;
    }
}

/// Serves every service (plus health, and reflection when enabled) on
/// `listener` until `shutdown`, then drains and returns. Every call passes
/// the token check first (none when no tokens are configured).
pub async fn serve<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    store: S,
    opts: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let ServeOptions {
        batch_size,
        lease,
        limits,
        metrics,
        security,
    } = opts;
    let coord = Coordinator::start(store, batch_size, lease, limits).await?;
    tokio::spawn(coord.clone().reaper());
    if let Some(l) = metrics {
        let c = coord.clone();
        tokio::spawn(crate::metrics::serve_metrics(
            l,
            security.metrics_tls.clone(),
            move || c.metrics_text(),
            coord.stop.clone(),
        ));
    }
    let (health, health_service) = tonic_health::server::health_reporter();
    set_health::<S>(&health, ServingStatus::Serving).await;
    let reflection = if security.reflection {
        Some(
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
                .build_v1()?,
        )
    } else {
        None
    };
    let h = Handle(coord.clone());
    let server_stop = CancellationToken::new();
    let drain = {
        let coord = coord.clone();
        let server_stop = server_stop.clone();
        async move {
            shutdown.await;
            tracing::info!("draining: no new leases, waiting for in-flight batches");
            set_health::<S>(&health, ServingStatus::NotServing).await;
            coord.drain().await;
            // Ends worker sessions and watches so the server can stop.
            coord.stop.cancel();
            server_stop.cancel();
        }
    };
    tokio::spawn(drain);
    let mut server = tonic::transport::Server::builder();
    if let Some(tls) = security.tls {
        server = server
            .tls_config(tls)
            .map_err(|e| anyhow::anyhow!("tls: {}", twintune_security::error_chain(&e)))?;
    }
    server
        .layer(twintune_security::AuthLayer::new(security.tokens))
        .add_service(health_service)
        .add_optional_service(reflection)
        .add_service(
            CampaignServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            WorkerServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            RigServiceServer::new(h.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_service(
            ModelServiceServer::new(h)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .serve_with_incoming_shutdown(
            // Nagle would hold each small stream message back for the peer's
            // delayed ack (10-40 ms per batch, measured); tonic sets no socket
            // options on a listener it did not bind, so ask for it here.
            tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
            server_stop.cancelled_owned(),
        )
        .await?;
    tracing::info!("coordinator stopped");
    Ok(())
}

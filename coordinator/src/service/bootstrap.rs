//! [`serve`]: every service (plus health, and reflection when enabled) on
//! one listener; the coordinator lease taken (a standby until then), the
//! coordinator started from the store and the lease renewed; the drain on
//! shutdown, and the step-down when another coordinator took the lease.

use std::future::Future;
use std::sync::{Arc, OnceLock};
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

/// Where the coordinator lands once this process holds the lease; empty
/// while it is a standby. What is served beside the gRPC listener reads it.
pub type Slot<S> = Arc<OnceLock<Arc<Coordinator<S>>>>;

/// A listener served beside the gRPC one (the web dashboard), given by the
/// caller so that the service knows nothing of it: started with the slot
/// and the token that stops it with the server.
pub type Companion<S> = Box<dyn FnOnce(Slot<S>, CancellationToken) + Send>;

/// How [`serve`] runs: batching, leases, limits, metrics and security.
pub struct ServeOptions<S: Store> {
    /// Most candidates per batch.
    pub batch_size: usize,
    /// How long a worker has to answer a batch before it is handed out again.
    pub lease: Duration,
    pub limits: Limits,
    /// Where to serve Prometheus text on `GET /metrics`.
    pub metrics: Option<tokio::net::TcpListener>,
    /// With tokens on, a metrics scrape must send the operator token.
    pub metrics_token: bool,
    /// Started beside the gRPC listener (`crate::dashboard::companion`).
    pub companions: Vec<Companion<S>>,
    /// Caps on the gRPC listener.
    pub listener: super::ListenerLimits,
    pub security: twintune_security::ServerSecurity,
    pub leadership: Leadership,
}

/// HTTP/2 pings to every client of the gRPC listener, and how long one may
/// go unanswered before the connection is closed.
pub const SERVER_KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
pub const SERVER_KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// How long the gRPC server's graceful stop may wait for clients to close
/// their streams (a health Watch, a campaign watch) after the drain.
pub const SERVER_STOP_GRACE: Duration = Duration::from_secs(3);

/// The coordinator lease: how long it lasts without renewal (a standby
/// takes over within about that long after the active one dies) and how
/// often it is renewed (and a standby tries to take it).
#[derive(Clone, Copy, Debug)]
pub struct Leadership {
    pub lease: Duration,
    pub renew: Duration,
}

impl Default for Leadership {
    fn default() -> Self {
        Leadership {
            lease: Duration::from_secs(5),
            renew: Duration::from_secs(1),
        }
    }
}

impl Leadership {
    /// A lease the holder can keep: at least a second, and longer than the
    /// renew interval (else it lapses between renewals).
    pub fn validate(&self) -> Result<(), String> {
        if self.lease < Duration::from_secs(1) {
            return Err(format!(
                "--leader-lease-ms: {} ms is below the 1000 ms minimum",
                self.lease.as_millis()
            ));
        }
        if self.renew.is_zero() || self.renew >= self.lease {
            return Err(format!(
                "--leader-renew-ms: {} ms must be above 0 and below the lease ({} ms)",
                self.renew.as_millis(),
                self.lease.as_millis()
            ));
        }
        Ok(())
    }
}

impl<S: Store> ServeOptions<S> {
    pub fn new(batch_size: usize, lease: Duration) -> ServeOptions<S> {
        ServeOptions {
            batch_size,
            lease,
            limits: Limits::default(),
            metrics: None,
            metrics_token: false,
            companions: Vec::new(),
            listener: super::ListenerLimits::default(),
            security: Default::default(),
            leadership: Leadership::default(),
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

/// The gRPC server on `listener`, not yet running: the four services over
/// `slot`, health (its reporter returned), reflection when enabled, the
/// token check, keepalive, the listener's caps and TLS; it stops at `stop`.
fn grpc_server<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    slot: &Slot<S>,
    caps: &super::ListenerLimits,
    security: twintune_security::ServerSecurity,
    stop: CancellationToken,
) -> anyhow::Result<(
    HealthReporter,
    impl Future<Output = Result<(), tonic::transport::Error>> + Send + use<S>,
)> {
    let (health, health_service) = tonic_health::server::health_reporter();
    // Both versions: grpcurl and Postman speak v1, evans, grpcio's own
    // reflection client and older grpcurl only v1alpha.
    let reflection = |on: bool| {
        on.then(|| {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        })
    };
    let reflection_v1 = reflection(security.reflection)
        .map(|b| b.build_v1())
        .transpose()?;
    let reflection_v1alpha = reflection(security.reflection)
        .map(|b| b.build_v1alpha())
        .transpose()?;
    let h = Handle(slot.clone());
    // Keepalive from the server too: a client that vanished without a FIN
    // (power cut, partition) frees its connection and its streams.
    let mut server = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(SERVER_KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(SERVER_KEEPALIVE_TIMEOUT))
        .max_concurrent_streams(Some(caps.max_streams))
        .timeout(caps.request_timeout);
    if let Some(tls) = security.tls {
        server = server
            .tls_config(tls.timeout(super::incoming::OPENING_DEADLINE))
            .map_err(|e| anyhow::anyhow!("tls: {}", twintune_security::error_chain(&e)))?;
    }
    let server = server
        .layer(twintune_security::AuthLayer::new(security.tokens))
        .add_service(health_service)
        .add_optional_service(reflection_v1)
        .add_optional_service(reflection_v1alpha)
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
            super::incoming::capped(
                tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
                caps.max_connections,
                super::incoming::OPENING_DEADLINE,
            ),
            stop.cancelled_owned(),
        );
    Ok((health, server))
}

/// This coordinator's name in the lease: host, process and a random part.
fn owner_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "host".into());
    let tag = uuid::Uuid::new_v4().simple().to_string();
    format!("{host}-{}-{}", std::process::id(), &tag[..8])
}

/// Serves every service (plus health, and reflection when enabled) on
/// `listener` until `shutdown`, then drains and returns. Every call passes
/// the token check first (none when no tokens are configured). Until this
/// process holds the coordinator lease it is a standby: health NOT_SERVING,
/// every call UNAVAILABLE. An error: it stepped down (another coordinator
/// took the lease) or the drain could not persist everything.
pub async fn serve<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    store: S,
    opts: ServeOptions<S>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let ServeOptions {
        batch_size,
        lease,
        limits,
        metrics,
        metrics_token,
        companions,
        listener: caps,
        security,
        leadership,
    } = opts;
    leadership.validate().map_err(|e| anyhow::anyhow!(e))?;
    caps.validate().map_err(|e| anyhow::anyhow!(e))?;
    let slot: Slot<S> = Arc::default();
    let server_stop = CancellationToken::new();
    if let Some(l) = metrics {
        let slot = slot.clone();
        tokio::spawn(crate::metrics::serve_metrics(
            l,
            security.metrics_tls.clone(),
            move || match slot.get() {
                Some(c) => c.metrics_text(),
                None => crate::metrics::standby_text(),
            },
            (metrics_token && !security.tokens.is_empty()).then(|| security.tokens.clone()),
            server_stop.clone(),
        ));
    }
    for start in companions {
        start(slot.clone(), server_stop.clone());
    }
    let (health, server) = grpc_server(listener, &slot, &caps, security, server_stop.clone())?;
    set_health::<S>(&health, ServingStatus::NotServing).await;
    tokio::pin!(shutdown);
    let owner = owner_id();
    // The usual case, one coordinator: the lease is free, and the campaigns
    // are loaded before the first call is answered (a client that connected
    // early waits in the accept queue, as it would without a lease).
    let mut asked = std::time::Instant::now();
    let first = match store.acquire_leadership(&owner, leadership.lease).await {
        Ok(l) => l,
        Err(e) => {
            tracing::warn!(error = %e, "taking the coordinator lease failed, retrying");
            None
        }
    };
    let early = match &first {
        Some(_) => {
            let c = Coordinator::start(store.clone(), batch_size, lease, limits).await?;
            let _ = slot.set(c.clone());
            set_health::<S>(&health, ServingStatus::Serving).await;
            Some(c)
        }
        None => None,
    };
    let server = tokio::spawn(server);
    let stop_server = async |server: tokio::task::JoinHandle<
        Result<(), tonic::transport::Error>,
    >|
           -> anyhow::Result<()> {
        server_stop.cancel();
        // A graceful stop waits for every open stream, and a client's
        // health Watch never ends by itself: past the grace, the rest are
        // cut (everything that mattered was drained before this).
        let abort = server.abort_handle();
        match tokio::time::timeout(SERVER_STOP_GRACE, server).await {
            Ok(r) => r??,
            Err(_) => {
                tracing::warn!(
                    grace_s = SERVER_STOP_GRACE.as_secs(),
                    "streams still open after the grace; closing them"
                );
                abort.abort();
            }
        }
        tracing::info!("coordinator stopped");
        Ok(())
    };

    let (held, coord) = match (first, early) {
        (Some(held), Some(coord)) => (held, coord),
        _ => {
            tracing::info!(%owner, "standby: another coordinator holds the lease; taking over when it lapses");
            let held = loop {
                tokio::select! {
                    _ = &mut shutdown => return stop_server(server).await,
                    _ = tokio::time::sleep(leadership.renew) => {}
                }
                asked = std::time::Instant::now();
                tokio::select! {
                    _ = &mut shutdown => return stop_server(server).await,
                    r = store.acquire_leadership(&owner, leadership.lease) => match r {
                        Ok(Some(l)) => break l,
                        Ok(None) => {}
                        Err(e) => tracing::warn!(error = %e, "taking the coordinator lease failed, retrying"),
                    },
                }
            };
            let coord = Coordinator::start(store.clone(), batch_size, lease, limits).await?;
            let _ = slot.set(coord.clone());
            (held, coord)
        }
    };
    tracing::info!(%owner, epoch = held.epoch, generation = %held.generation, "holding the coordinator lease");
    coord.metrics.leader(held.epoch);
    coord.lease_granted(asked, leadership.lease);
    let _ = coord.lease_generation.set(held.generation.clone());
    let _ = slot.set(coord.clone());
    tokio::spawn(coord.clone().reaper());
    tokio::spawn(coord.clone().keep_lease(leadership));
    {
        let coord = coord.clone();
        let health = health.clone();
        tokio::spawn(async move {
            coord.unhealthy.cancelled().await;
            set_health::<S>(&health, ServingStatus::NotServing).await;
        });
    }
    set_health::<S>(&health, ServingStatus::Serving).await;

    let stepped_down = tokio::select! {
        _ = &mut shutdown => false,
        _ = coord.step_down.cancelled() => true,
    };
    set_health::<S>(&health, ServingStatus::NotServing).await;
    let drained = if stepped_down {
        // The lease is another's: nothing more may be written or sent.
        Ok(())
    } else {
        tracing::info!("draining: no new leases, waiting for in-flight batches");
        coord.drain().await
    };
    // Ends worker sessions and watches so the server can stop.
    coord.stop.cancel();
    stop_server(server).await?;
    if stepped_down {
        anyhow::bail!("{}", coord.halted().unwrap_or("stepped down"));
    }
    drained.map_err(|e| anyhow::anyhow!("drain: {e}"))
}

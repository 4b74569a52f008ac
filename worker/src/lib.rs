//! The worker: connects out to the coordinator, takes batches of candidates,
//! simulates the closed loop for each campaign's candidates as one batch on
//! that campaign's plant, and returns cost and metrics per candidate.
//!
//! It holds no state that matters: a model cache (by content id, verified on
//! download) and nothing else. Stopping it loses nothing; the coordinator
//! hands its leased batches to another worker.

mod eval;
mod search;
mod train;

pub use eval::{PlantSource, evaluate_batch};

use std::collections::HashMap;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use twintune_proto::pb::model_service_client::ModelServiceClient;
use twintune_proto::pb::worker_service_client::WorkerServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_surrogate::ModelSet;

#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// `http://host:port` of the coordinator.
    pub coordinator: String,
    /// Batches evaluated at once.
    pub threads: usize,
    pub worker_id: String,
    /// Token and TLS for the coordinator connection.
    pub security: twintune_security::ClientSecurity,
}

impl WorkerConfig {
    pub fn new(coordinator: impl Into<String>) -> Self {
        WorkerConfig {
            coordinator: coordinator.into(),
            threads: 1,
            worker_id: format!("worker-{}", &uuid::Uuid::new_v4().simple().to_string()[..8]),
            security: twintune_security::ClientSecurity::none(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("model {id}: {message}")]
    Model { id: String, message: String },
}

/// Models by content id, fetched once from the coordinator.
#[derive(Clone)]
struct ModelCache {
    channel: twintune_security::AuthChannel,
    models: Arc<Mutex<HashMap<String, Arc<ModelSet>>>>,
}

impl ModelCache {
    async fn get(&self, id: &str) -> Result<Arc<ModelSet>, WorkerError> {
        if let Some(m) = self
            .models
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
        {
            return Ok(m.clone());
        }
        let err = |message: String| WorkerError::Model {
            id: id.to_string(),
            message,
        };
        let mut client = ModelServiceClient::new(self.channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES);
        let a = client
            .download(pb::DownloadArtifactRequest {
                kind: pb::ArtifactKind::Model as i32,
                id: id.to_string(),
            })
            .await
            .map_err(|s| err(format!("download: {}", s.message())))?
            .into_inner();
        let model = ModelSet::from_bytes(&a.data, &format!("model {id}"))
            .map_err(|e| err(e.to_string()))?;
        // The id is a content hash: a mismatch means corruption, never use it.
        if model.id() != id {
            return Err(err(format!("downloaded bytes hash to {}", model.id())));
        }
        let model = Arc::new(model);
        self.models
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.to_string(), model.clone());
        tracing::info!(model = %id, "model cached");
        Ok(model)
    }
}

/// Serves the coordinator until `shutdown`, reconnecting with backoff when
/// the connection drops.
pub async fn run(
    config: WorkerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    // Every address checked up front: a typo fails now, not at failover.
    let mut coordinators = twintune_security::Coordinators::parse(&config.coordinator)?;
    for url in coordinators.urls() {
        config.security.endpoint(url)?;
    }
    let models: Arc<Mutex<HashMap<String, Arc<ModelSet>>>> = Arc::default();
    let mut backoff =
        twintune_security::Backoff::new(Duration::from_millis(50), Duration::from_secs(2));
    tokio::pin!(shutdown);
    let stop = tokio_util::sync::CancellationToken::new();
    loop {
        let url = coordinators.next_url().to_string();
        // A coordinator frozen or cut off without closing the connection
        // is noticed by HTTP/2 pings, so the worker moves on to the one
        // that took over instead of waiting on a silent stream.
        let endpoint = config
            .security
            .endpoint(&url)?
            .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
            .keep_alive_timeout(KEEPALIVE_TIMEOUT)
            .keep_alive_while_idle(true);
        let mut connected = false;
        let mut attempt = Box::pin(async {
            let channel = config.security.wrap(endpoint.connect().await?);
            connected = true;
            session(&config, channel, models.clone(), &stop).await
        });
        let r = tokio::select! {
            r = &mut attempt => r,
            _ = &mut shutdown => {
                // Drain: take no new batch, finish and send the running ones;
                // batches that were only queued go back to the coordinator
                // when the session closes.
                tracing::info!("worker draining");
                stop.cancel();
                match tokio::time::timeout(DRAIN_TIMEOUT, attempt).await {
                    Ok(_) => tracing::info!("worker drained"),
                    Err(_) => tracing::warn!(timeout_s = DRAIN_TIMEOUT.as_secs(), "drain timed out; the coordinator re-leases what was running"),
                }
                return Ok(());
            }
        };
        drop(attempt);
        let served = connected && r.is_ok();
        if served {
            // It served until now (it may come back): try it again first.
            backoff.reset();
            coordinators.stay();
        }
        match r {
            Ok(()) => {
                tracing::info!(coordinator = %url, "coordinator closed the session, reconnecting")
            }
            // A refused token does not get better by retrying.
            Err(e) if twintune_proto::refused(e.as_ref()) => {
                return Err(e.context(format!("the coordinator {url} refused this worker")));
            }
            // A standby answers UNAVAILABLE: on to the next address.
            Err(e) => {
                tracing::warn!(coordinator = %url, error = %e, "coordinator session failed, trying the next address")
            }
        }
        tokio::select! {
            _ = &mut shutdown => return Ok(()),
            _ = tokio::time::sleep(backoff.next_delay()) => {}
        }
    }
}

/// HTTP/2 ping period on the coordinator connection.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(2);
/// How long a ping may go unanswered before the connection counts as lost.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(3);

/// Longest a stopping worker waits for its running batches.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(30);

async fn session(
    config: &WorkerConfig,
    channel: twintune_security::AuthChannel,
    models: Arc<Mutex<HashMap<String, Arc<ModelSet>>>>,
    stop: &tokio_util::sync::CancellationToken,
) -> anyhow::Result<()> {
    let cache = ModelCache {
        channel: channel.clone(),
        models,
    };
    let (tx, rx) = mpsc::channel::<pb::WorkerMessage>(64);
    use pb::worker_message::Msg;
    let threads = config.threads.max(1);
    tx.send(pb::WorkerMessage {
        msg: Some(Msg::Hello(pb::WorkerHello {
            worker_id: config.worker_id.clone(),
            hostname: std::env::var("HOSTNAME").unwrap_or_default(),
            threads: threads as u32,
        })),
    })
    .await?;
    // One credit more than threads: the next batch is already here when a
    // thread frees up, instead of a round trip later (measured: one worker
    // went from 70 % to 76-84 % of in-process throughput at batch 64). The
    // semaphore keeps the work itself at `threads` at a time.
    let slots = Arc::new(tokio::sync::Semaphore::new(threads));
    tx.send(pb::WorkerMessage {
        msg: Some(Msg::Ready(pb::WorkerReady {
            credits: threads as u32 + 1,
        })),
    })
    .await?;
    let mut client = WorkerServiceClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut inbound = client
        .session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut running = tokio::task::JoinSet::new();
    loop {
        let msg = tokio::select! {
            biased;
            _ = stop.cancelled() => break,
            m = inbound.next() => match m {
                Some(m) => m?,
                None => return Ok(()),
            },
        };
        // Reap finished tasks so the set stays small.
        while running.try_join_next().is_some() {}
        match msg.msg {
            Some(pb::coordinator_message::Msg::Batch(batch)) => {
                // Per batch, so debug; the nemesis's checker reads it
                // (RUST_LOG=twintune_worker::lease=debug) to see which
                // coordinator dispatched what, and when.
                tracing::debug!(target: "twintune_worker::lease", batch = %batch.batch_id, lease_epoch = batch.lease_epoch, tasks = batch.tasks.len(), "batch received");
                let tx = tx.clone();
                let cache = cache.clone();
                let slots = slots.clone();
                running.spawn(async move {
                    let batch_id = batch.batch_id.clone();
                    // Closed: the worker is stopping and this batch had not
                    // started; the coordinator re-leases it.
                    let Ok(permit) = slots.acquire_owned().await else {
                        return;
                    };
                    let results = evaluate(batch, &cache).await;
                    drop(permit);
                    let _ = tx
                        .send(pb::WorkerMessage {
                            msg: Some(Msg::Result(pb::BatchResult { batch_id, results })),
                        })
                        .await;
                    let _ = tx
                        .send(pb::WorkerMessage {
                            msg: Some(Msg::Ready(pb::WorkerReady { credits: 1 })),
                        })
                        .await;
                });
            }
            Some(pb::coordinator_message::Msg::Train(job)) => {
                let tx = tx.clone();
                let slots = slots.clone();
                running.spawn(async move {
                    let Ok(_permit) = slots.acquire_owned().await else {
                        return;
                    };
                    tracing::info!(job = %job.job_id, campaign = %job.campaign_id, "training job");
                    let job_id = job.job_id.clone();
                    let result = tokio::task::spawn_blocking(move || train::run_train_job(&job))
                        .await
                        .unwrap_or_else(|e| pb::TrainResult {
                            job_id,
                            error: format!("training panicked: {e}"),
                            ..Default::default()
                        });
                    let _ = tx
                        .send(pb::WorkerMessage {
                            msg: Some(Msg::TrainResult(result)),
                        })
                        .await;
                    let _ = tx
                        .send(pb::WorkerMessage {
                            msg: Some(Msg::Ready(pb::WorkerReady { credits: 1 })),
                        })
                        .await;
                });
            }
            Some(pb::coordinator_message::Msg::Welcome(w)) => {
                tracing::info!(lease_ms = w.lease_ms, "connected to coordinator");
            }
            None => {}
        }
    }
    // Stopping: the batches already running finish and their results go
    // out; then our side of the stream ends and the coordinator closes its
    // side once it has read everything.
    slots.close();
    while running.join_next().await.is_some() {}
    drop(tx);
    while let Some(Ok(_)) = inbound.next().await {}
    Ok(())
}

/// Fetches the batch's models, then runs the closed loops off the async threads.
async fn evaluate(batch: pb::Batch, cache: &ModelCache) -> Vec<pb::CandidateResult> {
    let mut sources: Vec<Result<PlantSource, String>> = Vec::with_capacity(batch.contexts.len());
    for ctx in &batch.contexts {
        use pb::plant_spec::Plant;
        sources.push(match ctx.plant.as_ref().and_then(|p| p.plant.as_ref()) {
            Some(Plant::CrystalToml(t)) => {
                twintune_crystal::CrystalParams::from_toml_str(t, "campaign crystal")
                    .map(PlantSource::Crystal)
                    .map_err(|e| e.to_string())
            }
            Some(Plant::ModelId(id)) => cache
                .get(id)
                .await
                .map(PlantSource::Model)
                .map_err(|e| e.to_string()),
            // The coordinator resolves a rig campaign's plant to its model
            // before leasing; seeing this is a coordinator bug, not ours to guess.
            Some(Plant::FromRig(_)) => {
                Err("batch context names the rig's model but no model id".to_string())
            }
            None => Err("batch context has no plant".to_string()),
        });
    }
    let span = tracing::info_span!("evaluate_batch", batch = %batch.batch_id, candidates = batch.tasks.len());
    // A child of the coordinator's lease of this batch, in its campaign's trace.
    twintune_telemetry::set_parent_from(&span, &batch.trace_context);
    tokio::task::spawn_blocking(move || span.in_scope(|| evaluate_batch(&batch, &sources)))
        .await
        .unwrap_or_else(|e| {
            tracing::error!(error = %e, "evaluation panicked");
            Vec::new()
        })
}

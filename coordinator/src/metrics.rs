//! Prometheus text exposition of the coordinator's counters on `GET /metrics`
//! (`twintune coordinator --metrics ADDR`). Counters are atomics bumped by
//! the handlers; gauges (workers, rigs by state) are read when scraped.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

#[derive(Default)]
pub struct Metrics {
    pub evaluations: AtomicU64,
    pub failed_evaluations: AtomicU64,
    pub ignored_results: AtomicU64,
    pub batches_leased: AtomicU64,
    pub batches_completed: AtomicU64,
    pub leases_expired: AtomicU64,
    pub batches_released: AtomicU64,
    pub workers_connected: AtomicU64,
    pub worker_sessions: AtomicU64,
    pub campaigns_submitted: AtomicU64,
    pub rig_jobs: AtomicU64,
    pub rig_trials_aborted: AtomicU64,
    pub training_jobs: AtomicU64,
    /// Rig jobs made and held back until their record is in the store.
    pub rig_jobs_awaiting_store: AtomicU64,
    /// Collections stopped because the store was away.
    pub collections_stopped_for_store: AtomicU64,
    /// Commits the store refused for good (nothing of them landed).
    pub store_refused_commits: AtomicU64,
    /// 1 once this coordinator stopped serving (a halt or a step-down).
    pub halted: AtomicU64,
    /// The lease epoch this coordinator serves under.
    pub leader_epoch: AtomicU64,
    /// Per campaign: the phase it is in and since when.
    phases: Mutex<BTreeMap<String, (String, Instant)>>,
    /// Seconds spent in each finished phase, summed over campaigns, and counts.
    phase_seconds: Mutex<BTreeMap<String, (f64, u64)>>,
}

const LEADER_HELP: &str = "# HELP twintune_leader 1 while this coordinator holds the lease and serves, 0 for a standby.\n# TYPE twintune_leader gauge\n";

/// What a standby exposes: that it is one.
pub fn standby_text() -> String {
    format!("{LEADER_HELP}twintune_leader 0\n")
}

impl Metrics {
    pub fn commit_refused(&self) {
        self.store_refused_commits.fetch_add(1, Ordering::Relaxed);
    }

    pub fn leader(&self, epoch: u64) {
        self.leader_epoch.store(epoch, Ordering::Relaxed);
    }

    pub fn halted(&self) {
        self.halted.store(1, Ordering::Relaxed);
    }

    /// Notes campaign `id`'s phase; a change closes the previous phase's time.
    pub fn phase(&self, id: &str, phase: &str, terminal: bool) {
        let mut phases = self.phases.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        let closed = match phases.get(id) {
            Some((p, _)) if p == phase && !terminal => None,
            Some((p, since)) => Some((p.clone(), now.duration_since(*since).as_secs_f64())),
            None => None,
        };
        if let Some((p, secs)) = closed {
            let mut sums = self.phase_seconds.lock().unwrap_or_else(|p| p.into_inner());
            let e = sums.entry(p).or_insert((0.0, 0));
            e.0 += secs;
            e.1 += 1;
        }
        if terminal {
            phases.remove(id);
        } else if phases.get(id).is_none_or(|(p, _)| p != phase) {
            phases.insert(id.to_string(), (phase.to_string(), now));
        }
    }

    /// The exposition text; `rigs` is (state, count), `campaigns` (state,
    /// count), `unpersisted` the commits queued for the store, `store_down`
    /// how long commits have been failing.
    pub fn render(
        &self,
        rigs: &[(String, u64)],
        campaigns: &[(String, u64)],
        unpersisted: u64,
        store_down: std::time::Duration,
    ) -> String {
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, v: &AtomicU64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}",
                v.load(Ordering::Relaxed)
            );
        };
        counter(
            &mut out,
            "twintune_evaluations_total",
            "Simulated evaluations applied to an optimiser.",
            &self.evaluations,
        );
        counter(
            &mut out,
            "twintune_failed_evaluations_total",
            "Applied evaluations whose plant failed.",
            &self.failed_evaluations,
        );
        counter(
            &mut out,
            "twintune_ignored_results_total",
            "Duplicate or late candidate results ignored.",
            &self.ignored_results,
        );
        counter(
            &mut out,
            "twintune_batches_leased_total",
            "Batches leased to workers.",
            &self.batches_leased,
        );
        counter(
            &mut out,
            "twintune_batches_completed_total",
            "Batch results received.",
            &self.batches_completed,
        );
        counter(
            &mut out,
            "twintune_leases_expired_total",
            "Leases that passed their deadline.",
            &self.leases_expired,
        );
        counter(
            &mut out,
            "twintune_batches_released_total",
            "Batches requeued because their worker left.",
            &self.batches_released,
        );
        counter(
            &mut out,
            "twintune_worker_sessions_total",
            "Worker sessions opened.",
            &self.worker_sessions,
        );
        counter(
            &mut out,
            "twintune_campaigns_submitted_total",
            "Campaigns accepted.",
            &self.campaigns_submitted,
        );
        counter(
            &mut out,
            "twintune_rig_jobs_total",
            "Jobs sent to rig agents.",
            &self.rig_jobs,
        );
        counter(
            &mut out,
            "twintune_rig_trials_aborted_total",
            "Rig jobs aborted by a lost rig.",
            &self.rig_trials_aborted,
        );
        counter(
            &mut out,
            "twintune_training_jobs_total",
            "Training jobs leased to workers.",
            &self.training_jobs,
        );
        let _ = writeln!(
            out,
            "# HELP twintune_workers Worker sessions open now.\n# TYPE twintune_workers gauge\ntwintune_workers {}",
            self.workers_connected.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP twintune_unpersisted_commits State changes queued for the store and not yet in it.\n# TYPE twintune_unpersisted_commits gauge\ntwintune_unpersisted_commits {unpersisted}"
        );
        counter(
            &mut out,
            "twintune_collections_stopped_for_store_total",
            "Rig collections stopped because the state store was away.",
            &self.collections_stopped_for_store,
        );
        counter(
            &mut out,
            "twintune_store_refused_commits_total",
            "Commits the state store refused for good (fenced, lost state, or a permission).",
            &self.store_refused_commits,
        );
        let _ = writeln!(
            out,
            "{LEADER_HELP}twintune_leader 1\n# HELP twintune_leader_epoch The coordinator lease epoch it serves under.\n# TYPE twintune_leader_epoch gauge\ntwintune_leader_epoch {}",
            self.leader_epoch.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP twintune_halted 1 once this coordinator stopped serving (the store refused it, lost state, or another coordinator took the lease).\n# TYPE twintune_halted gauge\ntwintune_halted {}",
            self.halted.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP twintune_store_failing_seconds How long commits to the state store have been failing (0: they land).\n# TYPE twintune_store_failing_seconds gauge\ntwintune_store_failing_seconds {}",
            store_down.as_secs_f64()
        );
        let _ = writeln!(
            out,
            "# HELP twintune_rig_jobs_awaiting_store Rig jobs held back until their record is in the store.\n# TYPE twintune_rig_jobs_awaiting_store gauge\ntwintune_rig_jobs_awaiting_store {}",
            self.rig_jobs_awaiting_store.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP twintune_rigs Rigs known, by state.\n# TYPE twintune_rigs gauge"
        );
        for (state, n) in rigs {
            let _ = writeln!(out, "twintune_rigs{{state=\"{}\"}} {n}", escape(state));
        }
        let _ = writeln!(
            out,
            "# HELP twintune_campaigns Campaigns by state.\n# TYPE twintune_campaigns gauge"
        );
        for (state, n) in campaigns {
            let _ = writeln!(out, "twintune_campaigns{{state=\"{}\"}} {n}", escape(state));
        }
        let _ = writeln!(
            out,
            "# HELP twintune_phase_seconds Time campaigns spent in each finished phase.\n# TYPE twintune_phase_seconds summary"
        );
        let sums = self.phase_seconds.lock().unwrap_or_else(|p| p.into_inner());
        for (phase, (secs, n)) in sums.iter() {
            let _ = writeln!(
                out,
                "twintune_phase_seconds_sum{{phase=\"{}\"}} {secs}",
                escape(phase)
            );
            let _ = writeln!(
                out,
                "twintune_phase_seconds_count{{phase=\"{}\"}} {n}",
                escape(phase)
            );
        }
        out
    }
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// Most connections the metrics listener holds at once.
pub const MAX_METRICS_CONNECTIONS: usize = 1024;

/// Serves `GET /metrics` with `body()` on `listener` until `stop`, over TLS
/// when `tls` is given. With `token` set, a scrape must send the operator
/// token (`Authorization: Bearer`); anything else is 401.
pub async fn serve_metrics<F>(
    listener: tokio::net::TcpListener,
    tls: Option<std::sync::Arc<tokio_rustls::rustls::ServerConfig>>,
    body: F,
    token: Option<twintune_security::Tokens>,
    stop: tokio_util::sync::CancellationToken,
) where
    F: Fn() -> String + Send + Sync + 'static,
{
    use axum::http::{HeaderMap, StatusCode, header};
    use axum::response::IntoResponse;
    let body = std::sync::Arc::new(body);
    let token = std::sync::Arc::new(token);
    let scrape = move |headers: HeaderMap| {
        let body = body.clone();
        let token = token.clone();
        async move {
            if let Some(tokens) = token.as_ref() {
                let role = crate::http::bearer(&headers)
                    .and_then(Result::ok)
                    .and_then(|t| tokens.role_of(t.as_bytes()));
                if role != Some(twintune_security::Role::Operator) {
                    return (
                        StatusCode::UNAUTHORIZED,
                        [(header::WWW_AUTHENTICATE, "Bearer")],
                        "metrics need the operator token (Authorization: Bearer)\n",
                    )
                        .into_response();
                }
            }
            (
                [(
                    header::CONTENT_TYPE,
                    "text/plain; version=0.0.4; charset=utf-8",
                )],
                body(),
            )
                .into_response()
        }
    };
    let app = axum::Router::new()
        .route("/metrics", axum::routing::get(scrape))
        .fallback(|| async {
            (StatusCode::NOT_FOUND, "only GET /metrics is served\n").into_response()
        });
    crate::http::serve(listener, tls, app, MAX_METRICS_CONNECTIONS, "metrics", stop).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_are_timed_when_they_change_and_render_as_prometheus_text() {
        let m = Metrics::default();
        m.evaluations.fetch_add(7, Ordering::Relaxed);
        m.phase("c", "collect", false);
        m.phase("c", "collect", false);
        m.phase("c", "train", false);
        m.phase("c", "done", true);
        let text = m.render(
            &[("idle".into(), 2)],
            &[("running".into(), 1)],
            3,
            std::time::Duration::from_millis(1500),
        );
        assert!(text.contains("twintune_evaluations_total 7"));
        assert!(text.contains("twintune_rigs{state=\"idle\"} 2"));
        assert!(text.contains("twintune_unpersisted_commits 3"));
        assert!(text.contains("twintune_store_failing_seconds 1.5"));
        assert!(text.contains("twintune_phase_seconds_count{phase=\"collect\"} 1"));
        assert!(text.contains("twintune_phase_seconds_count{phase=\"train\"} 1"));
        // Every sample line is `name{labels} value` with a numeric value.
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let v = line.rsplit(' ').next().unwrap();
            assert!(v.parse::<f64>().is_ok(), "bad sample line {line:?}");
        }
    }

    #[tokio::test]
    async fn serves_get_metrics_and_404_otherwise_and_the_token_when_asked() {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let start = |token: Option<twintune_security::Tokens>| async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let addr = l.local_addr().unwrap();
            let stop = tokio_util::sync::CancellationToken::new();
            tokio::spawn(serve_metrics(
                l,
                None,
                || "x 1\n".to_string(),
                token,
                stop.clone(),
            ));
            (addr, stop)
        };
        let get = |addr: std::net::SocketAddr, path: &'static str, auth: &'static str| async move {
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            s.write_all(
                format!("GET {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n")
                    .as_bytes(),
            )
            .await
            .unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).await.unwrap();
            out
        };
        let (open, stop) = start(None).await;
        let ok = get(open, "/metrics", "").await;
        assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
        assert!(ok.ends_with("x 1\n"));
        assert!(get(open, "/other", "").await.starts_with("HTTP/1.1 404"));
        stop.cancel();

        let tokens = twintune_security::Tokens::from_pairs([
            (
                twintune_security::Role::Operator,
                "operator-token-0123456789",
                "test",
            ),
            (
                twintune_security::Role::Worker,
                "worker-token-0123456789ab",
                "test",
            ),
        ])
        .unwrap();
        let (closed, stop) = start(Some(tokens)).await;
        assert!(
            get(closed, "/metrics", "")
                .await
                .starts_with("HTTP/1.1 401")
        );
        let worker = get(
            closed,
            "/metrics",
            "Authorization: Bearer worker-token-0123456789ab\r\n",
        );
        assert!(worker.await.starts_with("HTTP/1.1 401"));
        let op = get(
            closed,
            "/metrics",
            "Authorization: Bearer operator-token-0123456789\r\n",
        )
        .await;
        assert!(
            op.starts_with("HTTP/1.1 200") && op.ends_with("x 1\n"),
            "{op}"
        );
        stop.cancel();
    }
}

//! Cluster commands: `coordinator`, `worker` and `campaign ...`, one small
//! function per campaign subcommand. Each returns the process exit code (0,
//! or 1 for a watched campaign that did not finish); a bad campaign file or
//! a call the coordinator refused is an error, which `main` maps to its exit
//! code (`crate::exit`).

use anyhow::Context;
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use twintune_campaign::CampaignSpec;
use twintune_control::LawKind;
use twintune_proto::pb;
use twintune_proto::pb::campaign_service_client::CampaignServiceClient;

use crate::exit::input_error;

pub const DEFAULT_COORDINATOR: &str = "http://127.0.0.1:50051";

#[derive(Args, Debug, Clone)]
pub struct CoordinatorAddr {
    /// Coordinator URL.
    #[arg(long, env = "TWINTUNE_COORDINATOR", default_value = DEFAULT_COORDINATOR, global = true)]
    pub coordinator: String,
    #[command(flatten)]
    pub auth: crate::auth::ClientAuthArgs,
}

impl CoordinatorAddr {
    pub async fn channel(&self) -> anyhow::Result<twintune_security::AuthChannel> {
        self.auth.connect(&self.coordinator).await
    }
}

#[derive(Args, Debug)]
pub struct CoordinatorArgs {
    /// Address to serve gRPC on (a non-loopback one needs tokens; see --tokens-file).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: std::net::SocketAddr,
    /// Redis URL, `redis://[user:password@]host:port[/db]`.
    #[arg(long, env = "TWINTUNE_REDIS", default_value = "redis://127.0.0.1:6379")]
    pub redis: String,
    /// Prefix of every Redis key.
    #[arg(long, default_value = twintune_store::DEFAULT_PREFIX)]
    pub key_prefix: String,
    /// Most candidates per batch leased to a worker.
    #[arg(long, default_value_t = 256)]
    pub batch_size: usize,
    /// Milliseconds a worker has to answer a batch before it is handed out again.
    #[arg(long, default_value_t = 30_000)]
    pub lease_ms: u64,
    /// Milliseconds the coordinator lease lasts unrenewed: a standby on the
    /// same Redis takes over about this long after the active one dies.
    #[arg(long, default_value_t = 5_000)]
    pub leader_lease_ms: u64,
    /// Milliseconds between lease renewals (and a standby's tries).
    #[arg(long, default_value_t = 1_000)]
    pub leader_renew_ms: u64,
    /// Serve Prometheus metrics on http://ADDR/metrics (default: off).
    #[arg(long, value_name = "ADDR")]
    pub metrics: Option<std::net::SocketAddr>,
    /// With tokens on, a metrics scrape must send the operator token
    /// (Authorization: Bearer); default: metrics are open to whoever reaches ADDR.
    #[arg(long)]
    pub metrics_token: bool,
    /// Most gRPC connections open at once; more wait until one closes.
    #[arg(long, default_value_t = twintune_coordinator::ListenerLimits::default().max_connections)]
    pub max_connections: usize,
    /// Most concurrent calls (HTTP/2 streams) on one gRPC connection.
    #[arg(long, default_value_t = twintune_coordinator::ListenerLimits::default().max_streams)]
    pub max_streams: u32,
    /// Milliseconds the server gives one call: a unary request received,
    /// handled and answered, or a stream opened (a client's shorter
    /// deadline wins); past it the call ends CANCELLED.
    #[arg(long, default_value_t = twintune_coordinator::ListenerLimits::default().request_timeout.as_millis() as u64)]
    pub request_timeout_ms: u64,
    /// Serve the web dashboard on http://ADDR/ (https with --tls-cert); it
    /// needs the operator token when tokens are on (default: off).
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<std::net::SocketAddr>,
    /// Most campaigns running at once; a submit beyond it gets RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = twintune_coordinator::Limits::default().max_running_campaigns)]
    pub max_campaigns: usize,
    /// Most random-walk chains in one campaign.
    #[arg(long, default_value_t = twintune_coordinator::Limits::default().max_chains)]
    pub max_chains: u32,
    /// Most GA populations in one campaign.
    #[arg(long, default_value_t = twintune_coordinator::Limits::default().max_populations)]
    pub max_populations: u32,
    /// Most evaluations (all budgets together) in one campaign.
    #[arg(long, default_value_t = twintune_coordinator::Limits::default().max_evaluations)]
    pub max_evaluations: u64,
    #[command(flatten)]
    pub auth: crate::auth::ServerAuthArgs,
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// Coordinator URL.
    #[arg(long, env = "TWINTUNE_COORDINATOR", default_value = DEFAULT_COORDINATOR)]
    pub coordinator: String,
    /// Batches evaluated at once.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Name in the worker registry (default: random).
    #[arg(long)]
    pub id: Option<String>,
    #[command(flatten)]
    pub auth: crate::auth::ClientAuthArgs,
}

#[derive(Args, Debug)]
pub struct CampaignArgs {
    #[command(flatten)]
    pub addr: CoordinatorAddr,
    #[command(subcommand)]
    pub command: CampaignCommand,
}

#[derive(Subcommand, Debug)]
pub enum CampaignCommand {
    /// Submit a campaign file (see examples/campaign.toml); prints its id.
    Submit {
        file: PathBuf,
        /// Follow its progress until it ends.
        #[arg(long)]
        watch: bool,
    },
    /// Progress bars until the campaign ends.
    Watch {
        id: String,
    },
    /// State, evaluations and best cost.
    Status {
        id: String,
        #[arg(long)]
        json: bool,
    },
    /// Every campaign.
    List {
        #[arg(long)]
        json: bool,
    },
    Cancel {
        id: String,
    },
    /// Best parameters and cost per chain, population and overall.
    Result {
        id: String,
        #[arg(long)]
        json: bool,
    },
    /// Write result.json and report.html (the paper's figures) for a campaign.
    Report {
        id: String,
        #[arg(long, default_value = "report")]
        out: PathBuf,
        /// The rig's crystal file, when known, for the crystal's curves (Fig. 3)
        #[arg(long, value_name = "FILE")]
        crystal: Option<PathBuf>,
    },
}

/// SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing SIGTERM handler");
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

pub async fn coordinator(args: CoordinatorArgs) -> anyhow::Result<i32> {
    let mut cfg = twintune_coordinator::CoordinatorConfig::new(args.listen, args.redis);
    cfg.key_prefix = args.key_prefix;
    cfg.batch_size = args.batch_size.max(1);
    cfg.lease = Duration::from_millis(args.lease_ms.max(1));
    cfg.metrics = args.metrics;
    cfg.dashboard = args.dashboard;
    cfg.metrics_token = args.metrics_token;
    cfg.listener_limits = twintune_coordinator::ListenerLimits {
        max_connections: args.max_connections,
        max_streams: args.max_streams,
        request_timeout: Duration::from_millis(args.request_timeout_ms),
    };
    cfg.listener_limits.validate().map_err(input_error)?;
    cfg.limits = twintune_coordinator::Limits {
        max_running_campaigns: args.max_campaigns,
        max_chains: args.max_chains,
        max_populations: args.max_populations,
        max_evaluations: args.max_evaluations,
    };
    cfg.leadership = twintune_coordinator::Leadership {
        lease: Duration::from_millis(args.leader_lease_ms),
        renew: Duration::from_millis(args.leader_renew_ms),
    };
    cfg.leadership.validate().map_err(input_error)?;
    cfg.security = args.auth.security()?;
    cfg.allow_unauthenticated = args.auth.allow_unauthenticated;
    twintune_coordinator::run(cfg, shutdown_signal()).await?;
    Ok(0)
}

pub async fn worker(args: WorkerArgs) -> anyhow::Result<i32> {
    let mut cfg = twintune_worker::WorkerConfig::new(args.coordinator);
    cfg.threads = args.threads.max(1);
    cfg.security = args.auth.security()?;
    if let Some(id) = args.id {
        cfg.worker_id = id;
    }
    twintune_worker::run(cfg, shutdown_signal()).await?;
    Ok(0)
}

async fn campaigns(
    addr: &CoordinatorAddr,
) -> anyhow::Result<CampaignServiceClient<twintune_security::AuthChannel>> {
    Ok(CampaignServiceClient::new(addr.channel().await?))
}

/// A call the coordinator refused, as the error `main` reports: the
/// caller's mistake is an input error (exit 2), an unknown id or anything
/// else a failure (exit 1).
pub fn refused(s: tonic::Status, what: &str) -> anyhow::Error {
    match s.code() {
        tonic::Code::InvalidArgument => input_error(format!("{what}: {}", s.message())),
        tonic::Code::NotFound => anyhow::anyhow!("{what}: {}", s.message()),
        _ => anyhow::anyhow!("{what}: {} ({:?})", s.message(), s.code()),
    }
}

fn state_of(s: &pb::CampaignStatus) -> pb::CampaignState {
    pb::CampaignState::try_from(s.state).unwrap_or(pb::CampaignState::Unspecified)
}

fn status_json(s: &pb::CampaignStatus) -> serde_json::Value {
    serde_json::json!({
        "campaign_id": s.campaign_id,
        "name": s.name,
        "state": state_of(s).label(),
        "evaluations": s.evaluations,
        "budget": s.budget,
        "failed_evaluations": s.failed_evaluations,
        "best_cost": s.best_cost,
        "created_unix_ms": s.created_unix_ms,
        "updated_unix_ms": s.updated_unix_ms,
        "message": s.message,
        "phase": s.phase,
        "law": twintune_proto::campaign_law(s),
        "rig": s.rig.as_ref().map(|r| rig_json(r, status_law(s))),
    })
}

fn rig_json(r: &pb::RigProgress, law: Option<LawKind>) -> serde_json::Value {
    let view = crate::report::rig_progress_view(r, law.unwrap_or_default());
    let mut v = serde_json::to_value(view).expect("plain data serialises");
    if law.is_none() {
        v["final_params"] = serde_json::Value::Null;
    }
    v
}

/// The campaign's law; `None` for one this CLI does not know (a newer
/// coordinator's), whose parameters it cannot name: they show as null.
fn status_law(s: &pb::CampaignStatus) -> Option<LawKind> {
    twintune_proto::campaign_law(s).parse().ok()
}

fn trial_state(t: &pb::Trial) -> &'static str {
    match pb::TrialState::try_from(t.state).unwrap_or(pb::TrialState::Unspecified) {
        pb::TrialState::Running => "running",
        pb::TrialState::Done => "done",
        pb::TrialState::Failed => "failed",
        pb::TrialState::Aborted => "aborted",
        pb::TrialState::Pruned => "pruned",
        pb::TrialState::Unspecified => "unknown",
    }
}

fn trial_json(t: &pb::Trial, law: Option<LawKind>) -> serde_json::Value {
    serde_json::json!({
        "index": t.index,
        "phase": t.phase,
        "rig_id": t.rig_id,
        "state": trial_state(t),
        "cost": t.cost,
        "params": law.and_then(|law| crate::report::named(law, &t.params)),
        "events": t.metrics.as_ref().map(|m| m.events),
        "iterations": t.metrics.as_ref().map(|m| m.iterations),
        "plateau_end_error_um": t.metrics.as_ref().map(|m| m.plateau_end_error_um),
        "mean_abs_error_um": t.metrics.as_ref().map(|m| m.mean_abs_error_um),
        "iterations_run": t.iterations_run,
        "message": t.message,
    })
}

fn trial_line(t: &pb::Trial) -> String {
    let m = t.metrics.unwrap_or_default();
    format!(
        "trial {:>3} {:<8} {:<8} J {:>12}  events {:>4}/{:<5} plateau-end error {:.3} um{}",
        t.index,
        t.phase,
        trial_state(t),
        t.cost.map_or("-".into(), |c| format!("{c:.3}")),
        m.events,
        m.iterations,
        m.plateau_end_error_um,
        if t.message.is_empty() {
            String::new()
        } else {
            format!("  ({})", t.message)
        }
    )
}

/// How long the rig work left in `phase` takes: at the rig's own pace
/// (its minimum interval plus cooling) and at the paper's 3 s per
/// iteration. None outside the rig phases.
fn rig_time_estimate(phase: &str, r: &pb::RigProgress, iterations: u64) -> Option<String> {
    let (what, units) = match phase {
        "collect" => {
            // the cap: the adaptive rule usually stops well before it
            let left = r.samples_wanted.saturating_sub(r.samples_collected);
            (format!("up to {left} pulses"), left)
        }
        "validate" | "refine" | "confirm" | "check" => {
            let left = r.trials_planned.saturating_sub(r.trials_done);
            if left == 0 {
                return None;
            }
            if r.trial_iterations_planned > 0 {
                // P[0] and the refinement trials are shorter than the rest
                let units = r
                    .trial_iterations_planned
                    .saturating_sub(r.trial_iterations);
                (format!("up to {left} trials, {units} iterations"), units)
            } else {
                // an older coordinator: every trial at its longest
                (
                    format!("up to {left} trials of {iterations} iterations"),
                    left * iterations,
                )
            }
        }
        _ => return None,
    };
    if units == 0 {
        return None;
    }
    let hours = |ms_per: f64| units as f64 * ms_per / 3_600_000.0;
    let pace = if r.iteration_ms > 0 {
        format!(
            "{:.1} h at this rig's pace ({} ms per iteration)",
            hours(r.iteration_ms as f64),
            r.iteration_ms
        )
    } else {
        "the rig runs on its own clock".to_string()
    };
    let note = if phase == "collect" {
        "; it stops earlier once more pulses no longer improve the model"
    } else {
        ""
    };
    Some(format!(
        "{phase}: {what} left on rig {}: {pace}, {:.1} h at the paper's 3 s per iteration{note}",
        r.rig_id,
        hours(twintune_report::PAPER_ITERATION_S * 1000.0)
    ))
}

fn status_line(s: &pb::CampaignStatus) -> String {
    format!(
        "{}  {:<9} {:<8} {:>8}/{:<8} best J {}  {}",
        s.campaign_id,
        state_of(s).label(),
        s.phase,
        s.evaluations,
        s.budget,
        s.best_cost.map_or("-".to_string(), |c| format!("{c:.3}")),
        s.name
    )
}

pub async fn campaign(args: CampaignArgs) -> anyhow::Result<i32> {
    let addr = &args.addr;
    match args.command {
        CampaignCommand::Submit { file, watch } => submit(addr, &file, watch).await,
        CampaignCommand::Watch { id } => watch_campaign(&mut campaigns(addr).await?, &id).await,
        CampaignCommand::Report { id, out, crystal } => {
            report(addr, &id, &out, crystal.as_deref()).await
        }
        CampaignCommand::Status { id, json } => status(addr, &id, json).await,
        CampaignCommand::List { json } => list(addr, json).await,
        CampaignCommand::Cancel { id } => cancel(addr, &id).await,
        CampaignCommand::Result { id, json } => result(addr, &id, json).await,
    }
}

/// A campaign file, validated here so a mistake names its field before
/// anything is sent.
fn load_campaign(file: &Path) -> anyhow::Result<pb::CampaignSpec> {
    let bad = |e: &dyn std::fmt::Display| input_error(format!("campaign {}: {e}", file.display()));
    let spec = CampaignSpec::from_toml_file(file)
        .and_then(|s| s.validate().map(|_| s))
        .map_err(|e| bad(&e))?;
    pb::CampaignSpec::try_from(&spec).map_err(|e| bad(&e))
}

async fn submit(addr: &CoordinatorAddr, file: &Path, follow: bool) -> anyhow::Result<i32> {
    let wire = load_campaign(file)?;
    let ch = addr.channel().await?;
    // The campaign's trace continues ours when this process is traced:
    // the W3C context goes in the request's metadata (the token is
    // added by the channel).
    let mut c = CampaignServiceClient::new(ch.clone());
    let (metadata, _, ()) = tonic::service::Interceptor::call(
        &mut twintune_telemetry::InjectTraceContext,
        tonic::Request::new(()),
    )?
    .into_parts();
    let req = tonic::Request::from_parts(
        metadata,
        Default::default(),
        pb::SubmitCampaignRequest { spec: Some(wire) },
    );
    let id = c
        .submit(req)
        .await
        .map_err(|s| refused(s, &format!("campaign {}", file.display())))?
        .into_inner()
        .campaign_id;
    println!("{id}");
    if follow {
        return watch_campaign(&mut CampaignServiceClient::new(ch), &id).await;
    }
    Ok(0)
}

async fn report(
    addr: &CoordinatorAddr,
    id: &str,
    out: &Path,
    crystal: Option<&Path>,
) -> anyhow::Result<i32> {
    let crystal = crystal
        .map(|p| {
            twintune_crystal::CrystalParams::load(p)
                .map_err(|e| input_error(format!("--crystal {}: {e}", p.display())))
        })
        .transpose()?;
    let g = crate::report::gather(addr.channel().await?, id)
        .await
        .map_err(|e| match e.downcast_ref::<tonic::Status>() {
            Some(s) => refused(s.clone(), &format!("campaign {id}")),
            None => e,
        })?;
    let (result, report) = crate::report::build(
        &g,
        crystal.as_ref(),
        &[],
        &format!("twintune campaign {}", g.status.name),
    );
    println!("{}", crate::report::write(out, &result, &report)?);
    Ok(0)
}

async fn status(addr: &CoordinatorAddr, id: &str, json: bool) -> anyhow::Result<i32> {
    let s = campaigns(addr)
        .await?
        .get(pb::GetCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| refused(s, &format!("campaign {id}")))?
        .into_inner();
    if json {
        println!("{}", serde_json::to_string_pretty(&status_json(&s))?);
    } else {
        println!("{}", status_line(&s));
    }
    Ok(0)
}

async fn list(addr: &CoordinatorAddr, json: bool) -> anyhow::Result<i32> {
    let all = campaigns(addr)
        .await?
        .list(pb::ListCampaignsRequest {})
        .await
        .map_err(|s| refused(s, "campaign list"))?
        .into_inner()
        .campaigns;
    if json {
        let v: Vec<serde_json::Value> = all.iter().map(status_json).collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for s in &all {
            println!("{}", status_line(s));
        }
    }
    Ok(0)
}

async fn cancel(addr: &CoordinatorAddr, id: &str) -> anyhow::Result<i32> {
    let s = campaigns(addr)
        .await?
        .cancel(pb::CancelCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| refused(s, &format!("campaign {id}")))?
        .into_inner();
    println!("{}", status_line(&s));
    Ok(0)
}

async fn result(addr: &CoordinatorAddr, id: &str, json: bool) -> anyhow::Result<i32> {
    let r = campaigns(addr)
        .await?
        .result(pb::CampaignResultRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| refused(s, &format!("campaign {id}")))?
        .into_inner();
    let trials = campaigns(addr)
        .await?
        .trials(pb::CampaignTrialsRequest {
            campaign_id: id.to_string(),
            with_trace: false,
        })
        .await
        .map_err(|s| refused(s, &format!("campaign {id}")))?
        .into_inner()
        .trials;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&result_json(&r, &trials))?
        );
    } else {
        print_result(&r, &trials);
    }
    Ok(0)
}

/// One optimiser's best, its parameters named as the coordinator names them.
fn best_json(r: &pb::CampaignResult, b: &pb::OptimizerBest) -> serde_json::Value {
    let params: serde_json::Map<String, serde_json::Value> = r
        .param_names
        .iter()
        .zip(&b.best_params)
        .map(|(n, v)| (n.clone(), serde_json::json!(v)))
        .collect();
    serde_json::json!({
        "optimizer": b.optimizer,
        "evaluations": b.evaluations,
        "best_cost": b.best_cost,
        "best_params": params,
    })
}

/// `campaign result --json`: the status, every optimiser's best and the
/// rig's progress with the trial log.
fn result_json(r: &pb::CampaignResult, trials: &[pb::Trial]) -> serde_json::Value {
    let law = r.status.as_ref().and_then(status_law);
    let rig = r.status.as_ref().and_then(|s| s.rig.as_ref()).map(|p| {
        let mut v = rig_json(p, law);
        let fin = crate::report::final_trial(trials, &p.final_params);
        let m = fin.and_then(|t| t.metrics);
        v["trials"] = serde_json::json!(trials.len());
        v["plateau_end_error_um"] = serde_json::json!(m.as_ref().map(|m| m.plateau_end_error_um));
        v["events"] = serde_json::json!(m.as_ref().map(|m| m.events));
        v["iterations"] = serde_json::json!(m.as_ref().map(|m| m.iterations));
        v["trial_log"] = trials.iter().map(|t| trial_json(t, law)).collect();
        v
    });
    serde_json::json!({
        "status": r.status.as_ref().map(status_json),
        "optimizers": r.optimizers.iter().map(|b| best_json(r, b)).collect::<Vec<_>>(),
        "overall": r.overall.as_ref().map(|b| best_json(r, b)),
        // the thermal law's drift every evaluation and trial ran (the
        // model's fit or the spec's), null where the law learns it
        "drift": r
            .run_loop
            .as_ref()
            .and_then(|l| twintune_proto::drift_from_pb(l.drift_decay, l.drift_um_per_v2)),
        "rig": rig,
    })
}

/// `campaign result`: the trial log, the status line and one line per
/// optimiser.
fn print_result(r: &pb::CampaignResult, trials: &[pb::Trial]) {
    for t in trials {
        println!("{}", trial_line(t));
    }
    if let Some(s) = &r.status {
        println!("{}", status_line(s));
    }
    for b in r.optimizers.iter().chain(r.overall.iter()) {
        let p: Vec<String> = r
            .param_names
            .iter()
            .zip(&b.best_params)
            .map(|(n, v)| format!("{n}={v:.4}"))
            .collect();
        println!(
            "{:<14} {:>8} evals  J {}  {}",
            b.optimizer,
            b.evaluations,
            b.best_cost.map_or("-".into(), |c| format!("{c:.3}")),
            p.join(" ")
        );
    }
}

/// Progress bar (evaluations done/budget, evals/s, best J) until the
/// campaign ends; exit code 0 when done, 1 when cancelled or failed.
async fn watch_campaign(
    c: &mut CampaignServiceClient<twintune_security::AuthChannel>,
    id: &str,
) -> anyhow::Result<i32> {
    Ok(watch_phases(c, id).await?.0)
}

/// As `watch`, also returning the seconds each phase took, in order.
pub async fn watch_phases(
    c: &mut CampaignServiceClient<twintune_security::AuthChannel>,
    id: &str,
) -> anyhow::Result<(i32, Vec<(String, f64)>)> {
    let mut stream = match c
        .watch(pb::WatchCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
    {
        Ok(s) => s.into_inner(),
        Err(s) => return Err(refused(s, &format!("campaign {id}"))),
    };
    // Iterations per trial, for the rig-time estimates.
    let iterations = c
        .result(pb::CampaignResultRequest {
            campaign_id: id.to_string(),
        })
        .await
        .ok()
        .and_then(|r| r.into_inner().spec)
        .map_or(0, |s| s.iterations);
    let mut phases: Vec<(String, f64)> = Vec::new();
    let mut phase_started = Instant::now();
    // The phase whose rig-time estimate was printed, and where it started.
    let mut estimated = String::new();
    let mut phase_from = (0u64, 0u64);
    let bar = indicatif::ProgressBar::new(0);
    let plain = indicatif::ProgressStyle::with_template("{prefix:>9} {bar:40} {pos}/{len} {msg}")
        .expect("static template")
        .progress_chars("=> ");
    // Rig phases: the rate and the time left, from the bar's own clock.
    let paced = indicatif::ProgressStyle::with_template(
        "{prefix:>9} {bar:40} {pos}/{len} {per_sec} left {eta} {msg}",
    )
    .expect("static template")
    .progress_chars("=> ");
    bar.set_style(plain.clone());
    let started = Instant::now();
    let mut first: Option<u64> = None;
    let mut last: Option<pb::CampaignStatus> = None;
    let mut phase = String::new();
    let mut trials_seen = 0u64;
    while let Some(s) = stream
        .message()
        .await
        .with_context(|| format!("watching campaign {id}"))?
    {
        if s.phase != phase {
            if !phase.is_empty() {
                let secs = phase_started.elapsed().as_secs_f64();
                bar.println(format!("phase {phase} done in {secs:.1} s"));
                phases.push((phase.clone(), secs));
            }
            phase_started = Instant::now();
            phase = s.phase.clone();
            bar.reset();
            phase_from = s
                .rig
                .as_ref()
                .map_or((0, 0), |r| (r.samples_collected, r.trials_done));
            bar.set_style(
                if matches!(
                    phase.as_str(),
                    "collect" | "validate" | "refine" | "confirm" | "check"
                ) {
                    paced.clone()
                } else {
                    plain.clone()
                },
            );
        }
        bar.set_prefix(phase.clone());
        // Once per rig phase, when the rig's pace is known: it registered a
        // pace with its first job, or it moved on its own clock.
        if let Some(r) = s.rig.as_ref()
            && estimated != s.phase
            && (r.iteration_ms > 0 || (r.samples_collected, r.trials_done) != phase_from)
            && let Some(line) = rig_time_estimate(&s.phase, r, iterations)
        {
            // said even when no bar is drawn (stderr not a terminal): an
            // hours-long phase should never start silently
            if bar.is_hidden() {
                eprintln!("{line}");
            } else {
                bar.println(line);
            }
            estimated = s.phase.clone();
        }
        let best = s.best_cost.map_or("-".into(), |c| format!("{c:.3}"));
        match (phase.as_str(), s.rig.as_ref()) {
            ("collect", Some(r)) => {
                bar.set_length(r.samples_wanted);
                bar.set_position(r.samples_collected);
                bar.set_message(format!("pulses on rig {} ({})", r.rig_id, r.crystal));
            }
            ("train", Some(r)) => {
                bar.set_length(1);
                bar.set_position(0);
                bar.set_message(format!("training on {} samples", r.samples_collected));
            }
            ("validate" | "refine" | "confirm" | "check" | "done", Some(r)) => {
                bar.set_length(r.trials_planned);
                bar.set_position(r.trials_done);
                bar.set_message(format!(
                    "trials  rig J initial {} validated {} best {}",
                    r.initial_cost.map_or("-".into(), |c| format!("{c:.1}")),
                    r.validated_cost.map_or("-".into(), |c| format!("{c:.1}")),
                    r.final_cost.map_or("-".into(), |c| format!("{c:.1}")),
                ));
                if r.trials_done > trials_seen {
                    if let Ok(t) = c
                        .trials(pb::CampaignTrialsRequest {
                            campaign_id: id.to_string(),
                            with_trace: false,
                        })
                        .await
                    {
                        for t in t
                            .into_inner()
                            .trials
                            .iter()
                            .filter(|t| t.index >= trials_seen && trial_state(t) != "running")
                        {
                            bar.println(trial_line(t));
                        }
                    }
                    trials_seen = r.trials_done;
                }
            }
            _ => {
                bar.set_length(s.budget);
                bar.set_position(s.evaluations);
                let base = *first.get_or_insert(s.evaluations);
                let rate =
                    (s.evaluations - base) as f64 / started.elapsed().as_secs_f64().max(1e-3);
                bar.set_message(format!("evals  {rate:.1} evals/s  best J {best}"));
            }
        }
        let done = state_of(&s).is_terminal();
        last = Some(s);
        if done {
            break;
        }
    }
    bar.finish();
    let Some(s) = last else {
        anyhow::bail!("campaign {id}: the coordinator closed the watch before any status")
    };
    println!("{}", status_line(&s));
    if !s.message.is_empty() {
        println!("{}", s.message);
    }
    let code = match state_of(&s) {
        pb::CampaignState::Done => 0,
        pb::CampaignState::Running => {
            eprintln!(
                "error: campaign {id}: the coordinator closed the watch while it was running"
            );
            1
        }
        _ => 1,
    };
    Ok((code, phases))
}

#[cfg(test)]
mod tests;

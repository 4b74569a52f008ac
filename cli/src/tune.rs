//! `twintune tune`: the paper's whole procedure in one process, with no
//! server to set up. It runs the cluster's own parts (the coordinator, one
//! worker per core and a rig agent) on loopback gRPC, with the in-memory
//! store in place of Redis, submits one rig campaign, follows it phase by
//! phase and writes `DIR/result.json` and `DIR/report.html`.

use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::time::Duration;
use tokio_util::sync::CancellationToken;
use twintune_campaign::CampaignSpec;
use twintune_crystal::CrystalParams;
use twintune_proto::pb::campaign_service_client::CampaignServiceClient;
use twintune_proto::pb::rig_service_client::RigServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_rig_agent::AgentConfig;
use twintune_rig_client::DeviceUrl;
use twintune_security::{ClientSecurity, Role, Secret, Tokens};

use crate::exit::input_error;

/// The built-in configuration: the paper's setup.
pub const DEFAULT_CONFIG: &str = include_str!("../../examples/tune.toml");
const DEFAULT_CRYSTAL: &str = include_str!("../../examples/crystal.toml");

#[derive(Args, Debug)]
pub struct TuneArgs {
    /// Campaign file with a [rig] section [default: the built-in examples/tune.toml, the paper's setup]
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Device speaking the rig line protocol: tcp://HOST:PORT, serial:PATH[?baud=N] or sim:CRYSTAL.toml [default: the shipped simulated crystal, in process]
    #[arg(long, value_name = "URL")]
    pub device: Option<String>,
    /// Simulated crystal file for the in-process rig (ignored with --device)
    #[arg(long, value_name = "FILE")]
    pub crystal: Option<PathBuf>,
    /// Where result.json and report.html go
    #[arg(long, default_value = "tune-out")]
    pub out: PathBuf,
    /// Workers [default: one per core]
    #[arg(long)]
    pub workers: Option<usize>,
    /// Rig pacing: divides the 500 ms pulse interval and the 2.5 s cooling.
    /// A --device runs at real time (1) unless it reports no minimum interval
    /// of its own (a simulator on a virtual clock); the in-process crystal
    /// needs no pacing
    #[arg(long)]
    pub time_scale: Option<f64>,
    /// Serve the web dashboard of this run on http://ADDR/ (loopback only);
    /// log in with the token written to OUT/dashboard-token
    #[arg(long, value_name = "ADDR")]
    pub dashboard: Option<std::net::SocketAddr>,
}

fn load_spec(args: &TuneArgs) -> anyhow::Result<CampaignSpec> {
    let spec = match &args.config {
        Some(p) => CampaignSpec::from_toml_file(p)
            .map_err(|e| input_error(format!("config {}: {e}", p.display())))?,
        None => CampaignSpec::from_toml_str(
            DEFAULT_CONFIG,
            "built-in tune config",
            &std::env::current_dir().unwrap_or_default(),
        )
        .map_err(|e| anyhow::anyhow!("built-in tune config: {e}"))?,
    };
    let origin = args
        .config
        .as_ref()
        .map_or("built-in tune config".to_string(), |p| {
            p.display().to_string()
        });
    spec.validate()
        .map_err(|e| input_error(format!("config {origin}: {e}")))?;
    if spec.rig.is_none() {
        return Err(input_error(format!(
            "config {origin}: tune needs a [rig] section (see examples/tune.toml)"
        )));
    }
    Ok(spec)
}

pub fn tune(args: TuneArgs) -> anyhow::Result<i32> {
    let spec = load_spec(&args)?;
    if let Some(addr) = args.dashboard
        && !addr.ip().is_loopback()
    {
        return Err(input_error(format!(
            "--dashboard {addr}: tune serves its dashboard on loopback only (127.0.0.1 or [::1]); run a coordinator for a shared one"
        )));
    }
    if let Some(x) = args.time_scale
        && !(x.is_finite() && x > 0.0)
    {
        return Err(input_error(format!("--time-scale must be > 0, got {x}")));
    }
    std::fs::create_dir_all(&args.out)
        .map_err(|e| input_error(format!("--out {}: {e}", args.out.display())))?;
    // The rig's device, and the crystal file when we know it (for Fig. 3).
    let (device, crystal): (DeviceUrl, Option<CrystalParams>) = match &args.device {
        Some(text) => {
            let url: DeviceUrl = text
                .parse()
                .map_err(|e| input_error(format!("--device {text}: {e}")))?;
            let crystal = match &url {
                DeviceUrl::Sim { crystal } => Some(
                    CrystalParams::load(crystal)
                        .map_err(|e| input_error(format!("--device {text}: {e}")))?,
                ),
                _ => None,
            };
            (url, crystal)
        }
        None => {
            let (path, params) = match &args.crystal {
                Some(p) => (
                    p.clone(),
                    CrystalParams::load(p)
                        .map_err(|e| input_error(format!("--crystal {}: {e}", p.display())))?,
                ),
                None => {
                    let p = args.out.join("crystal.toml");
                    twintune_control::write_atomic(&p, DEFAULT_CRYSTAL.as_bytes())
                        .with_context(|| format!("writing {}", p.display()))?;
                    (p, CrystalParams::default_crystal())
                }
            };
            (DeviceUrl::Sim { crystal: path }, Some(params))
        }
    };
    let workers = args
        .workers
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(run(args, spec, device, crystal, workers))
}

/// A file only its owner can read.
fn write_secret(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, 0o600);
    let mut f = o.open(path)?;
    #[cfg(unix)]
    f.set_permissions(std::os::unix::fs::PermissionsExt::from_mode(0o600))?;
    f.write_all(text.as_bytes())?;
    f.write_all(b"\n")
}

async fn run(
    args: TuneArgs,
    spec: CampaignSpec,
    device: DeviceUrl,
    crystal: Option<CrystalParams>,
    workers: usize,
) -> anyhow::Result<i32> {
    let stop = CancellationToken::new();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .context("binding a loopback port for the in-process coordinator")?;
    let url = format!("http://{}", listener.local_addr()?);
    let store = twintune_store::MemoryStore::new();
    // Fresh tokens per run: the in-process pieces authenticate to each other
    // exactly as a cluster's do, and nothing else on this machine can join.
    let token = |_| format!("{:032x}", rand::Rng::random::<u128>(&mut rand::rng()));
    let (op, wk, rg): (String, String, String) = (token(0), token(1), token(2));
    let tokens = Tokens::from_pairs([
        (Role::Operator, op.as_str(), "tune"),
        (Role::Worker, wk.as_str(), "tune"),
        (Role::Rig, rg.as_str(), "tune"),
    ])?;
    let client = |t: &str| ClientSecurity::new(Some(Secret::from(t)), None);
    let mut opts = twintune_coordinator::ServeOptions::new(256, Duration::from_secs(300));
    opts.security.tokens = tokens;
    if let Some(addr) = args.dashboard {
        let l = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| input_error(format!("--dashboard {addr}: {e}")))?;
        let path = args.out.join("dashboard-token");
        write_secret(&path, &op).with_context(|| format!("writing {}", path.display()))?;
        eprintln!(
            "dashboard: http://{}/ (log in with the token in {})",
            l.local_addr()?,
            path.display()
        );
        let tokens = opts.security.tokens.clone();
        opts.companions
            .push(twintune_coordinator::dashboard::companion(l, None, tokens));
    }
    let coordinator = tokio::spawn({
        let stop = stop.clone();
        twintune_coordinator::serve(listener, store, opts, async move { stop.cancelled().await })
    });
    let mut tasks = Vec::new();
    for i in 0..workers {
        let mut cfg = twintune_worker::WorkerConfig::new(url.clone());
        cfg.threads = 1;
        cfg.worker_id = format!("local-{i}");
        cfg.security = client(&wk)?;
        let stop = stop.clone();
        tasks.push(tokio::spawn(async move {
            twintune_worker::run(cfg, stop.cancelled_owned()).await
        }));
    }
    let rig_id = spec.rig.as_ref().expect("checked").id.clone();
    let mut agent_cfg = AgentConfig::new(url.clone(), rig_id.clone(), device.clone());
    agent_cfg.security = client(&rg)?;
    let pacing = match (&device, args.time_scale) {
        (DeviceUrl::Sim { .. }, None) if args.device.is_none() => Some(0.0),
        (_, Some(x)) => Some(1.0 / x),
        (_, None) => None,
    };
    let pacing = match pacing {
        Some(f) => f,
        None => {
            let d = device.clone();
            let virtual_clock = tokio::task::spawn_blocking(move || device_paces_itself(&d))
                .await
                .unwrap_or(false);
            if virtual_clock {
                eprintln!(
                    "device {device} reports no minimum pulse interval (a simulator on its own clock): no wall-clock pacing"
                );
                0.0
            } else {
                eprintln!(
                    "device {device}: real-time pacing, 3 s per control iteration (--time-scale to change)"
                );
                1.0
            }
        }
    };
    agent_cfg.limits.min_interval = agent_cfg.limits.min_interval.mul_f64(pacing);
    agent_cfg.cooling = agent_cfg.cooling.mul_f64(pacing);
    let mut agent = tokio::spawn({
        let stop = stop.clone();
        twintune_rig_agent::run(agent_cfg, stop.cancelled_owned())
    });
    let outcome = async {
        // The rig must be there before the campaign is worth submitting.
        let channel = client(&op)?.connect(&url).await?;
        let mut rigs = RigServiceClient::new(channel.clone());
        let registered = async {
            loop {
                let list = rigs.list(pb::ListRigsRequest {}).await?.into_inner();
                if list.rigs.iter().any(|r| r.rig_id == rig_id && r.online) {
                    return anyhow::Ok(());
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        };
        tokio::select! {
            r = &mut agent => {
                r.context("rig agent task")?.context("rig agent")?;
                anyhow::bail!("the rig agent stopped before registering");
            }
            r = tokio::time::timeout(Duration::from_secs(60), registered) => {
                r.context("the rig agent did not register within 60 s")??;
            }
        }
        let mut c = CampaignServiceClient::new(channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let wire = pb::CampaignSpec::try_from(&spec)?;
        let id = c
            .submit(pb::SubmitCampaignRequest { spec: Some(wire) })
            .await
            .context("submitting the campaign")?
            .into_inner()
            .campaign_id;
        eprintln!("campaign {id}: {} on rig {rig_id} ({device})", spec.name);
        let (code, phases) = crate::cluster::watch_phases(&mut c, &id).await?;
        let g = crate::report::gather(channel, &id).await?;
        let (result, report) = crate::report::build(
            &g,
            crystal.as_ref(),
            &phases,
            "twintune: tuning an FSMA actuator controller by numerical optimisation",
        );
        let wrote = crate::report::write(&args.out, &result, &report)?;
        print_summary(&result);
        println!("{wrote}");
        anyhow::Ok(code)
    }
    .await;
    stop.cancel();
    let _ = tokio::time::timeout(Duration::from_secs(10), coordinator).await;
    for t in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(5), t).await;
    }
    if !agent.is_finished() {
        let _ = tokio::time::timeout(Duration::from_secs(5), agent).await;
    }
    outcome
}

/// Whether a wire device reports no minimum interval of its own: the rig
/// protocol's simulator on its virtual clock, which advances one control
/// iteration per pulse by itself. Real power electronics need >= 500 ms.
fn device_paces_itself(url: &DeviceUrl) -> bool {
    let DeviceUrl::Tcp { host, port } = url else {
        return false;
    };
    let probe = || -> Result<bool, twintune_rig_client::DriverError> {
        let mut d =
            twintune_rig_client::LineDriver::connect_tcp(host, *port, Duration::from_secs(5))?;
        d.hello()?;
        let limits = d.limits()?;
        let _ = d.bye();
        Ok(limits.min_interval.is_zero())
    };
    probe().unwrap_or(false)
}

/// A number as the summary shows it: `digits` decimals, "-" when absent.
fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

/// A count as the summary shows it: "null" when absent (as the summary has
/// always printed the JSON value).
fn count(v: Option<u64>) -> String {
    v.map_or("null".to_string(), |n| n.to_string())
}

fn print_summary(r: &twintune_report::ResultJson) {
    println!();
    // which twin, so the errors beside it read as that model's
    let twin = match (r.model.twin.as_str(), r.model.sensor) {
        ("", _) => String::new(),
        (t, Some(true)) => format!("{t} twin with the sensor: "),
        (t, _) => format!("{t} twin: "),
    };
    println!(
        "model       {twin}teacher-forced error {} %, free-run error {} % (paper: 5.13 %)",
        num(r.model.teacher_forced_error_pct, 2),
        num(r.model.free_run_error_pct, 2)
    );
    println!(
        "optimize    {} law: random walk best J {} ({} evals, {} stopped early), GA best J {} ({} evals)",
        r.optimize.law,
        num(r.optimize.random_walk.best_cost, 1),
        r.optimize.random_walk.evaluations,
        r.optimize.random_walk.pruned,
        num(r.optimize.ga.best_cost, 1),
        r.optimize.ga.evaluations
    );
    if let Some(c) = &r.model.closed_loop {
        let ratio = |v: Option<f64>| v.map_or(String::new(), |x| format!(" ({x:.2})"));
        let share = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.0} %", 100.0 * x));
        println!(
            "closed loop validation trial J {} on the rig, {} on the model{}; events {} / {}{}; dead zone {} / {}",
            num(Some(c.device.cost), 0),
            num(Some(c.model.cost), 0),
            ratio(c.cost_ratio),
            c.device.events,
            c.model.events,
            ratio(c.event_ratio),
            share(c.device.dead_zone_share),
            share(c.model.dead_zone_share)
        );
    }
    if let Some(c) = &r.model.check {
        println!("model check {}", twintune_report::panel_check_line(c));
    }
    let rig = &r.rig;
    println!(
        "rig         J of P[0] {}, of the simulated optimum {} ({} trials, {} pruned)",
        num(rig.initial_cost, 1),
        num(rig.validated_cost, 1),
        rig.trials,
        rig.pruned_trials
    );
    if !rig.confirm.is_empty() {
        let each: Vec<String> = rig
            .confirm
            .iter()
            .map(|c| {
                format!(
                    "{} {} +- {} ({}/{} pass)",
                    c.source,
                    num(c.mean, 1),
                    num(c.sd, 1),
                    c.passes,
                    c.runs
                )
            })
            .collect();
        println!("confirm     mean J +- sd of re-runs: {}", each.join("; "));
    }
    println!(
        "final       J {} +- {} (mean +- sd of {} re-runs), plateau-end error {} um, {} events in {} iterations (medians)",
        num(rig.final_cost, 1),
        num(rig.final_cost_sd, 1),
        rig.final_runs,
        num(rig.plateau_end_error_um, 2),
        count(rig.events),
        count(rig.iterations)
    );
    let t = &rig.time;
    println!(
        "rig time    {} pulses + {} trial iterations = {} h at the paper's 3 s per iteration",
        t.collection_pulses,
        t.trial_iterations,
        num(Some(t.hours_at_paper_pace), 1)
    );
}

//! Commands that run in this one process: simulate, rig-sim, dataset collect.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;
use twintune_control::{
    CollectDesign, ControllerParams, Dataset, LawKind, LoopConfig, Reference, ReferenceSpec,
    RunMetrics, Sample, TraceRow, run_closed_loop_traced,
};
use twintune_crystal::{CONTROL_ITERATION_MS, Crystal, CrystalParams};

use crate::exit::{InputContext, input_error};
use crate::params_file::read_params;
use crate::plant::{PlantArgs, PlantSource, rig_config};

#[derive(clap::Args)]
pub struct SimulateArgs {
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Controller parameters (TOML with every parameter of the law by name, as
    /// examples/params.toml; a `law = ".."` line, as in the controller.toml
    /// `tune` writes, runs that law unless --law or the config asks for one).
    #[arg(long, value_name = "FILE")]
    pub params: PathBuf,
    /// Reference: pulse:LOW,HIGH,PERIOD | steps:HOLD:L1,L2,.. | random:LOW,HIGH,MIN_HOLD,MAX_HOLD,SEED[,SMALL_STEP_SHARE] | csv:PATH.
    #[arg(long, value_name = "SPEC", default_value = "pulse:40,100,200")]
    pub reference: String,
    /// Control iterations (about 3 s each on a real rig).
    #[arg(long, default_value_t = 1000)]
    pub iterations: usize,
    /// Seed of the simulated crystal's run noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Loop settings (TOML: law, e_min_um, vmax_volts, integral_dt_s, deadband_integral, integral_restart, settle_band, overshoot, still_um, [drift] decay, um_per_v2 (the thermal law's measured drift), [weights] ke, ku, kn).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The event law, over the config's and the params file's: paper | threshold (the paper's law with a threshold memory) | thermal (the threshold law on the reading less its thermal drift, measured or learned from its run); RESULTS.md.
    #[arg(long, value_name = "LAW")]
    pub law: Option<LawKind>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write the per-iteration trace as CSV.
    #[arg(long, value_name = "FILE.csv")]
    pub trace: Option<PathBuf>,
}

#[derive(Serialize)]
struct SimulateOutput<'a> {
    plant: String,
    /// The law the loop ran.
    law: LawKind,
    cost: f64,
    events: u64,
    iterations: u64,
    mean_abs_error_um: f64,
    plateau_end_error_um: f64,
    sum_abs_u_volts: f64,
    /// Of an ensemble, each member's J (the figures above are their
    /// means, the trace the first member's).
    #[serde(skip_serializing_if = "Option::is_none")]
    member_costs: Option<Vec<f64>>,
    params: &'a ControllerParams,
}

/// The loop settings of `--config` (the defaults without one), with `--law`
/// over the file's law, and what asked for a law (`--law`, or the config
/// file where it names one): a params file's own law must agree with it.
pub fn read_loop_config(
    path: Option<&Path>,
    law: Option<LawKind>,
) -> anyhow::Result<(LoopConfig, Option<String>)> {
    let mut asked = None;
    let mut cfg = match path {
        None => LoopConfig::default(),
        Some(path) => {
            let what = || format!("loop config {}", path.display());
            let text = std::fs::read_to_string(path).input(what())?;
            let cfg: LoopConfig = toml::from_str(&text).input(what())?;
            cfg.validate().input(what())?;
            let names_law = text
                .parse::<toml::Table>()
                .is_ok_and(|t| t.contains_key("law"));
            if names_law {
                asked = Some(format!("`law` of {}", what()));
            }
            cfg
        }
    };
    if let Some(law) = law {
        cfg.law.kind = law;
        asked = Some("--law".to_string());
    }
    Ok((cfg, asked))
}

pub fn build_reference(
    spec: &str,
    iterations: usize,
    source: &PlantSource,
) -> anyhow::Result<Reference> {
    let spec: ReferenceSpec = spec.parse().input("--reference")?;
    let reference = Reference::build(&spec, iterations).input("--reference")?;
    if let Some((lo, hi)) = source.stroke_um() {
        reference
            .check_within(lo, hi)
            .input(format!("--reference on {}", source.describe()))?;
    }
    Ok(reference)
}

pub fn simulate(args: SimulateArgs) -> anyhow::Result<i32> {
    let (mut cfg, asked) = read_loop_config(args.config.as_deref(), args.law)?;
    let params = read_params(&args.params, &mut cfg, asked.as_deref())?;
    let source = args.plant.resolve()?;
    let reference = build_reference(&args.reference, args.iterations, &source)?;
    let mut plant = source.open(1, args.seed)?;
    let (metrics, trace) = run_closed_loop_traced(
        plant.as_mut(),
        std::slice::from_ref(&params),
        &reference,
        &cfg,
        0,
    )
    .with_context(|| format!("closed loop on {}", source.describe()))?;
    let mut m: RunMetrics = metrics[0];
    // An ensemble predicts by the mean over its members, as `optimize`
    // scores: the figures are the means, the trace the first member's.
    let mut member_costs = None;
    if twintune_control::PlantFactory::members(&source) > 1 {
        let all =
            twintune_control::member_runs(&source, m, &params, &reference, &cfg, args.seed)
                .with_context(|| format!("closed loop on the members of {}", source.describe()))?;
        member_costs = Some(all.iter().map(|r| r.cost).collect());
        m = RunMetrics::members_mean(&all);
    }
    if let Some(path) = &args.trace {
        write_trace(path, &trace).with_context(|| format!("writing trace {}", path.display()))?;
    }
    let out = SimulateOutput {
        plant: source.describe(),
        law: cfg.law.kind,
        cost: m.cost,
        events: m.events,
        iterations: m.iterations,
        mean_abs_error_um: m.mean_abs_error_um,
        plateau_end_error_um: m.plateau_end_error_um,
        sum_abs_u_volts: m.sum_abs_u,
        member_costs,
        params: &params,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("plant                 {}", out.plant);
        println!("law                   {}", out.law);
        println!("cost J                {:.1}", out.cost);
        if let Some(c) = &out.member_costs {
            let each: Vec<String> = c.iter().map(|j| format!("{j:.1}")).collect();
            println!(
                "  of the members      {} (J and the figures below: their means)",
                each.join(", ")
            );
        }
        println!(
            "events                {} of {} iterations ({:.1} %)",
            out.events,
            out.iterations,
            100.0 * out.events as f64 / out.iterations as f64
        );
        println!("mean |r - y|          {:.3} um", out.mean_abs_error_um);
        println!(
            "plateau-end |r - y|   {:.3} um (largest)",
            out.plateau_end_error_um
        );
    }
    Ok(0)
}

pub fn write_trace(path: &Path, trace: &[TraceRow]) -> anyhow::Result<()> {
    let mut out = Vec::with_capacity(trace.len() * 40);
    writeln!(out, "iteration,reference_um,position_um,u_volts,event")?;
    for r in trace {
        writeln!(
            out,
            "{},{},{},{},{}",
            r.iteration, r.reference_um, r.position_um, r.u_volts, r.event as u8
        )?;
    }
    twintune_control::write_atomic(path, &out)?;
    Ok(())
}

#[derive(clap::Args)]
pub struct RigSimArgs {
    /// Address to listen on (port 0 picks a free one; the bound address is printed).
    #[arg(long, default_value = "127.0.0.1:7878")]
    pub listen: String,
    /// Crystal file [default: the shipped examples/crystal.toml].
    #[arg(long, value_name = "FILE")]
    pub crystal: Option<PathBuf>,
    /// Seed of the crystal's run noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Enforce the minimum pulse interval on the wall clock (otherwise a virtual clock).
    #[arg(long)]
    pub realtime: bool,
    /// Append `<unix_ms> <volts>` for every pulse the device fires to this file.
    #[arg(long, value_name = "FILE")]
    pub pulse_log: Option<PathBuf>,
}

pub fn rig_sim(args: RigSimArgs) -> anyhow::Result<i32> {
    let params = match &args.crystal {
        Some(p) => CrystalParams::load(p).input(format!("crystal file {}", p.display()))?,
        None => CrystalParams::default_crystal(),
    };
    let mode = if args.realtime {
        twintune_rig_sim::ClockMode::realtime()
    } else {
        Default::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .input(format!("--listen {}", args.listen))?;
        // Tests and scripts read this line to find the port.
        println!("rig-sim listening on {}", listener.local_addr()?);
        std::io::stdout().flush()?;
        let options = twintune_rig_sim::ServeOptions {
            pulse_log: args.pulse_log,
        };
        let served = twintune_rig_sim::serve_with(
            listener,
            params,
            args.seed,
            mode,
            options,
            shutdown_signal(),
        )
        .await;
        match served {
            Err(e @ twintune_rig_sim::RigSimError::PulseLog { .. }) => Err(input_error(e)),
            other => other.map_err(anyhow::Error::from),
        }?;
        Ok(0)
    })
}

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).expect("installing the SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

#[derive(clap::Subcommand)]
pub enum DatasetCommand {
    /// Fire N pulses of a collection design within (-400, 400) V and record the positions.
    Collect(CollectArgs),
}

#[derive(clap::Args)]
pub struct CollectArgs {
    /// Device speaking the rig line protocol (tcp://HOST:PORT, serial:PATH, sim:CRYSTAL.toml).
    #[arg(long, value_name = "URL", conflicts_with = "crystal")]
    pub device: Option<String>,
    /// Crystal file of the simulated crystal, in process [default: the shipped crystal].
    #[arg(long, value_name = "FILE")]
    pub crystal: Option<PathBuf>,
    /// Number of pulses (the paper: 12,000 to 15,000).
    #[arg(long)]
    pub samples: usize,
    /// Seed of the random voltages (and of the simulated crystal's noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// uniform (independent voltages, the paper's), ramps (uniform segments
    /// alternating with runs of one sign growing from small amplitudes through
    /// the current state's threshold, where the closed loop lives) or rests
    /// (uniform with 2-3 iterations that only read after every 16-32 pulses,
    /// 0 V rows: where `model train` fits the reading's drift) or
    /// ramps_rests (ramps with those rests).
    #[arg(long, default_value = "uniform")]
    pub design: String,
    /// Output CSV: voltage_v,position_um,t_ms.
    #[arg(long, value_name = "FILE.csv")]
    pub out: PathBuf,
}

pub fn dataset(cmd: DatasetCommand) -> anyhow::Result<i32> {
    match cmd {
        DatasetCommand::Collect(args) => collect(args),
    }
}

/// Half-width of the random voltage range of the paper's training data.
pub const COLLECT_VOLTS: f64 = 400.0;

fn collect(args: CollectArgs) -> anyhow::Result<i32> {
    if args.samples == 0 {
        return Err(input_error("--samples must be at least 1"));
    }
    let design: CollectDesign = args.design.parse().input("--design")?;
    let bar = indicatif::ProgressBar::new(args.samples as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "collect {bar:40} {pos}/{len} pulses {per_sec} eta {eta}",
        )
        .expect("valid template"),
    );
    let mut samples = Vec::with_capacity(args.samples);
    match &args.device {
        None => {
            let params = match &args.crystal {
                Some(p) => CrystalParams::load(p).input(format!("crystal file {}", p.display()))?,
                None => CrystalParams::default_crystal(),
            };
            let mut crystal = Crystal::new(&params, args.seed);
            let vmax = COLLECT_VOLTS.min(crystal.vmax());
            for v in design.pulses(args.seed, vmax).take(args.samples) {
                // a 0 V entry is a rest: an iteration that only reads
                if v != 0.0 {
                    crystal.fire(v).context("firing the simulated crystal")?;
                }
                crystal.wait_ms(CONTROL_ITERATION_MS);
                let position_um = crystal.measure();
                samples.push(Sample {
                    voltage_v: v,
                    position_um,
                    t_ms: crystal.now_ms(),
                });
                bar.inc(1);
            }
        }
        Some(text) => {
            let source = PlantArgs {
                device: Some(text.clone()),
                ..Default::default()
            }
            .resolve()?;
            let PlantSource::Device { url, .. } = source else {
                unreachable!("resolve of --device")
            };
            let mut plant = twintune_rig_client::RigPlant::open(
                &url,
                &rig_config(args.seed, args.samples as u64),
            )
            .with_context(|| format!("opening device {text}"))?;
            let started = std::time::Instant::now();
            let mut y = [0.0];
            for v in design.pulses(args.seed, COLLECT_VOLTS).take(args.samples) {
                twintune_control::BatchPlant::step(&mut plant, &[(v != 0.0).then_some(v)], &mut y)
                    .with_context(|| format!("firing {v} V on {text}"))?;
                samples.push(Sample {
                    voltage_v: v,
                    position_um: y[0],
                    t_ms: started.elapsed().as_millis() as u64,
                });
                bar.inc(1);
            }
        }
    }
    bar.finish_and_clear();
    let data = Dataset { samples };
    data.write_csv(&args.out)
        .with_context(|| format!("writing dataset {}", args.out.display()))?;
    let (lo, hi) = data.position_range();
    eprintln!(
        "wrote {} samples to {} (positions {lo:.1} to {hi:.1} um)",
        data.len(),
        args.out.display()
    );
    Ok(0)
}

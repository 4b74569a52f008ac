//! `twintune model check`: a panel of controllers in closed loop on a
//! surrogate and on a device, side by side. This file only orchestrates:
//! the panel and every statistic come from `twintune_control::check`.

use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;
use twintune_control::check::{self, CheckRun, CheckSummary, ControllerCheck};
use twintune_control::{
    ControllerParams, LawKind, Reference, TraceRow, run_closed_loop_observed,
    run_closed_loop_traced,
};
use twintune_surrogate::Normalisation;

use crate::exit::{InputContext, input_error};
use crate::local::{build_reference, read_loop_config};
use crate::params_file::read_params;
use crate::plant::{PlantArgs, PlantSource};

/// How many training-data standard deviations around the mean the model is
/// taken to have seen (the file records the mean and spread of the
/// training positions, not their extremes; a uniform spread spans
/// +-1.7 sd, so 3 sd only refuses a clear mismatch).
const MODEL_RANGE_SD: f64 = 3.0;

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("target").required(true).args(["device", "crystal"])))]
pub struct CheckArgs {
    /// Surrogate model file written by `twintune model train`. Refused (exit 2) when the
    /// positions it was trained on clearly do not match the device's: the reference or the
    /// device's first reading outside mean +- 3 sd of the training positions (as the model
    /// file records them; widened to the training data's first position, then by a tenth of
    /// that span each side).
    #[arg(long, value_name = "MODEL")]
    pub model: PathBuf,
    /// The device to compare it with, speaking the rig line protocol: tcp://HOST:PORT,
    /// serial:PATH[?baud=N] or sim:CRYSTAL.toml. Kept open for the whole check.
    #[arg(long, value_name = "URL")]
    pub device: Option<String>,
    /// Or the simulated crystal in process (crystal file, TOML): one crystal for the whole check.
    #[arg(long, value_name = "FILE")]
    pub crystal: Option<PathBuf>,
    /// Controllers in the panel (at least 3): the start and N - 1 drawn around it.
    #[arg(long, default_value_t = 20)]
    pub panel: usize,
    /// Device runs per controller (the model, which has no run noise, runs each once).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Reference: pulse:LOW,HIGH,PERIOD | steps:HOLD:L1,L2,.. | random:LOW,HIGH,MIN_HOLD,MAX_HOLD,SEED[,SMALL_STEP_SHARE] | csv:PATH.
    #[arg(long, value_name = "SPEC", default_value = "pulse:40,100,200")]
    pub reference: String,
    /// Control iterations per run (about 3 s each on a real rig).
    #[arg(long, default_value_t = 1000)]
    pub iterations: usize,
    /// Controller 0 of the panel (TOML with every parameter of the law by name, as
    /// examples/params.toml; a `law` line, as in tune's controller.toml, sets the
    /// law unless --law or --config names one) [default: the law's P[0]].
    #[arg(long, value_name = "PARAMS.toml")]
    pub start: Option<PathBuf>,
    /// The others draw each parameter uniformly within +- WIDTH of its span in the default
    /// Lambda around the start, clamped into Lambda; in (0, 1].
    #[arg(long, default_value_t = 0.25)]
    pub width: f64,
    /// A firing whose next reading moved less than this (um) counts as dead (moved nothing).
    #[arg(long, default_value_t = twintune_control::check::DEAD_ZONE_RESOLUTION_UM)]
    pub resolution_um: f64,
    /// Loop settings (TOML: law, e_min_um, vmax_volts, integral_dt_s, deadband_integral, integral_restart, settle_band, overshoot, still_um, [drift] decay, um_per_v2 (the thermal law's measured drift), [weights] ke, ku, kn).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The event law, over the config's: paper | threshold (the paper's law with a threshold memory) | thermal (the threshold law on the reading less its thermal drift, measured or learned from its run); RESULTS.md.
    #[arg(long, value_name = "LAW")]
    pub law: Option<LawKind>,
    /// Seed of the panel's draw (ChaCha8) and of the run noise of --crystal and sim: (a tcp device has its own).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// What `--json` prints.
#[derive(Serialize)]
struct CheckOutput<'a> {
    /// The model's id (content hash).
    model: &'a str,
    /// The device as named on the command line.
    device: String,
    reference: &'a str,
    iterations: usize,
    repeats: usize,
    width: f64,
    resolution_um: f64,
    seed: u64,
    /// Per controller, in panel order (0: the start).
    controllers: &'a [ControllerCheck],
    summary: CheckSummary,
}

pub fn check(args: CheckArgs) -> anyhow::Result<i32> {
    // Every input is checked here, before the device is opened.
    if args.panel < 3 {
        return Err(input_error(format!(
            "--panel must be at least 3 (a rank correlation needs a panel), got {}",
            args.panel
        )));
    }
    if args.repeats < 1 {
        return Err(input_error("--repeats must be at least 1"));
    }
    if args.iterations < 1 {
        return Err(input_error("--iterations must be at least 1"));
    }
    if !(args.resolution_um.is_finite() && args.resolution_um > 0.0) {
        return Err(input_error(format!(
            "--resolution-um must be positive and finite, got {}",
            args.resolution_um
        )));
    }
    if !(args.width > 0.0 && args.width <= 1.0) {
        return Err(input_error(format!(
            "--width must be in (0, 1], got {}",
            args.width
        )));
    }
    let (mut cfg, asked) = read_loop_config(args.config.as_deref(), args.law).input("--config")?;
    let start = match &args.start {
        Some(path) => read_params(path, &mut cfg, asked.as_deref()).input("--start")?,
        None => cfg.law.kind.start(),
    };
    let law = cfg.law.kind;
    let model_source = PlantArgs {
        model: Some(args.model.clone()),
        ..Default::default()
    }
    .resolve()
    .input("--model")?;
    let model = model_source.model().expect("resolve of --model is a model");
    let device_source = PlantArgs {
        device: args.device.clone(),
        crystal: args.crystal.clone(),
        model: None,
    }
    .resolve();
    // a bad URL already names --device
    let device_source = match &args.crystal {
        Some(_) => device_source.input("--crystal")?,
        None => device_source?,
    };
    let reference = build_reference(&args.reference, args.iterations, &device_source)?;
    let seen = model_range(model.first().normalisation());
    if let Some((n, r)) = reference
        .values_um()
        .iter()
        .enumerate()
        .find(|(_, r)| **r < seen.0 || **r > seen.1)
    {
        return Err(input_error(format!(
            "--model: the reference reaches {r} um at iteration {n}, outside the positions the model was trained on ({})",
            show(seen)
        )));
    }
    let params = check::panel(&start, &law.lambda(), args.width, args.panel, args.seed);

    // One device plant for the whole check: a real crystal's state carries
    // over from run to run, and the repeats are interleaved so each
    // controller meets it in several states.
    let mut plant = device_source.open(1, args.seed)?;
    let mut first = [0.0];
    plant
        .measure(&mut first)
        .with_context(|| format!("reading {}", device_source.describe()))?;
    if first[0] < seen.0 || first[0] > seen.1 {
        return Err(input_error(format!(
            "--model: {} reads {:.2} um, outside the positions the model was trained on ({})",
            device_source.describe(),
            first[0],
            show(seen)
        )));
    }

    let device_runs = args.panel * args.repeats;
    let iterations = device_runs * args.iterations;
    eprintln!(
        "model check: {} controllers x {} x {} iterations = {iterations} device iterations, {:.1} h at the paper's 3 s per iteration",
        args.panel,
        plural(args.repeats, "repeat"),
        args.iterations,
        iterations as f64 * twintune_report::PAPER_ITERATION_S / 3600.0
    );
    let model_runs = run_model(&model_source, &params, &reference, &args, &cfg)?;
    let bar = indicatif::ProgressBar::new(device_runs as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "check {bar:40} {pos}/{len} device runs {per_sec} eta {eta}",
        )
        .expect("valid template"),
    );
    let mut device: Vec<Vec<CheckRun>> = vec![Vec::with_capacity(args.repeats); args.panel];
    for repeat in 0..args.repeats {
        for (i, p) in params.iter().enumerate() {
            let (metrics, trace) = run_closed_loop_traced(
                plant.as_mut(),
                std::slice::from_ref(p),
                &reference,
                &cfg,
                0,
            )
            .with_context(|| {
                format!(
                    "controller {i}, repeat {repeat} on {}",
                    device_source.describe()
                )
            })?;
            device[i].push(CheckRun::new(&metrics[0], &trace, args.resolution_um));
            bar.inc(1);
        }
    }
    bar.finish_and_clear();

    let controllers: Vec<ControllerCheck> = params
        .iter()
        .zip(model_runs)
        .zip(device)
        .enumerate()
        .map(|(i, ((p, m), d))| check::controller_check(i, p.clone(), m, d, cfg.law.e_min_um))
        .collect();
    let summary = check::summarise(&controllers);
    if args.json {
        let out = CheckOutput {
            model: model.id(),
            device: device_source.describe(),
            reference: &args.reference,
            iterations: args.iterations,
            repeats: args.repeats,
            width: args.width,
            resolution_um: args.resolution_um,
            seed: args.seed,
            controllers: &controllers,
            summary,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_table(&controllers, &summary, args.repeats);
    }
    Ok(0)
}

/// Every controller once on the model, in one batch (a lane's result does
/// not depend on its batch mates), with every lane's trace; on an ensemble,
/// once on each member, and the members' mean (`CheckRun::members_mean`).
fn run_model(
    source: &PlantSource,
    params: &[ControllerParams],
    reference: &Reference,
    args: &CheckArgs,
    cfg: &twintune_control::LoopConfig,
) -> anyhow::Result<Vec<CheckRun>> {
    use twintune_control::PlantFactory;
    let mut per_member: Vec<Vec<CheckRun>> = Vec::new();
    for k in 0..source.members() {
        let mut plant = source.open_member(k, args.seed, params.len())?;
        let mut traces: Vec<Vec<TraceRow>> =
            vec![Vec::with_capacity(reference.len()); params.len()];
        let metrics =
            run_closed_loop_observed(plant.as_mut(), params, reference, cfg, &mut |b, r| {
                traces[b].push(r)
            })
            .with_context(|| format!("closed loop on {}", source.describe()))?;
        per_member.push(
            metrics
                .iter()
                .zip(&traces)
                .map(|(m, t)| CheckRun::new(m, t, args.resolution_um))
                .collect(),
        );
    }
    Ok((0..params.len())
        .map(|i| {
            let runs: Vec<CheckRun> = per_member.iter().map(|m| m[i]).collect();
            CheckRun::members_mean(&runs)
        })
        .collect())
}

/// The positions the model is taken to have been trained on: mean +- 3 sd
/// of the training positions, widened to their first one (where the
/// device stood when the data began, and where the model's runs start),
/// then by a tenth of that span on each side, so that only a clear
/// mismatch is refused (a reading of 0 um against a first position of
/// 0.3 um is no mismatch).
fn model_range(n: &Normalisation) -> (f64, f64) {
    let lo = (n.y_mean - MODEL_RANGE_SD * n.y_std).min(n.y_initial);
    let hi = (n.y_mean + MODEL_RANGE_SD * n.y_std).max(n.y_initial);
    let margin = 0.1 * (hi - lo);
    (lo - margin, hi + margin)
}

fn show((lo, hi): (f64, f64)) -> String {
    format!("about [{lo:.1}, {hi:.1}] um")
}

fn plural(n: usize, what: &str) -> String {
    if n == 1 {
        format!("1 {what}")
    } else {
        format!("{n} {what}s")
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |x| format!("{:.0} %", 100.0 * x))
}

fn print_table(controllers: &[ControllerCheck], s: &CheckSummary, repeats: usize) {
    println!(
        "{:>3} {:>10} {:>10} {:>6} {:>7} {:>7} {:>6} {:>8} {:>8} {:>8} {:>8} {:>6}",
        "#",
        "model J",
        "device J",
        "ratio",
        "m ev",
        "d ev",
        "ratio",
        "m dead",
        "d dead",
        "m end",
        "d end",
        "passes"
    );
    for c in controllers {
        println!(
            "{:>3} {:>10.1} {:>10.1} {:>6} {:>7} {:>7.1} {:>6} {:>8} {:>8} {:>8.2} {:>8.2} {:>4}/{}",
            c.index,
            c.model_cost,
            c.device_cost,
            opt(c.cost_ratio, 2),
            c.model_events,
            c.device_events,
            opt(c.event_ratio, 2),
            pct(c.model_dead_zone_share),
            pct(c.device_dead_zone_share),
            c.model_plateau_end_error_um,
            c.device_plateau_end_error_um,
            c.device_passes,
            repeats
        );
    }
    println!(
        "summary: {} controllers x {}; medians device/model J {}, events {}; dead-zone share model {}, device {}; Spearman rho of J {}; {}/{} device runs pass",
        s.controllers,
        plural(repeats, "device run"),
        opt(s.median_cost_ratio, 2),
        opt(s.median_event_ratio, 2),
        pct(s.median_model_dead_zone_share),
        pct(s.median_device_dead_zone_share),
        opt(s.cost_rank_correlation, 2),
        s.device_passes,
        s.device_runs
    );
}

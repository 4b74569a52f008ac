//! `twintune model train | eval | upload | list`: the burn surrogate from
//! measured data, and the models a coordinator stores.

use std::path::PathBuf;

use anyhow::Context;
use twintune_control::Dataset;
use twintune_proto::pb::model_service_client::ModelServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_surrogate::{ModelSet, Preset, TrainConfig};

use crate::cluster::{CoordinatorAddr, refused};
use crate::exit::{InputContext, input_error};

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Training data (voltage_v,position_um,t_ms), e.g. from `twintune dataset collect`.
    #[arg(long, value_name = "FILE.csv")]
    pub data: PathBuf,
    /// compact (fast, the default) or paper (dense 1000, bidirectional LSTM 200).
    #[arg(long, default_value = "compact")]
    pub preset: String,
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    #[arg(long)]
    pub seq_len: Option<usize>,
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Also train the move gate: a second head that learns whether a pulse
    /// moves the crystal at all, so the model has the crystal's dead zone
    /// (RESULTS.md, "A twin with a dead zone": nearer the crystal in closed
    /// loop around a tuned controller, dearer through the whole procedure).
    #[arg(long)]
    pub gate: bool,
    /// The move gate's threshold (um): a step below it counts as a pulse that
    /// moved nothing [default: the data's floor of noise and drift, the 90th
    /// percentile step of its smallest fifth of pulses].
    #[arg(long, value_name = "UM", requires = "gate")]
    pub dead_zone_um: Option<f64>,
    /// Thresholds per direction of a Preisach relay operator fitted to the
    /// data, whose move under each pulse the network reads beside V and the
    /// positions: the memory of which thresholds the pulses since the last
    /// reversal already passed (0: none, the default; 16 is the size
    /// RESULTS.md measured, "A Preisach memory"; at most 32; the compact
    /// preset only, and not with --gate).
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub relays: usize,
    /// Give the model the sensor the data shows: the noise of its rests and
    /// the step its readings are multiples of, on every reading, so a
    /// controller that wakes on noise wakes on the model too (data without
    /// rests has no measured noise and gets none). Off by default: nearer
    /// the crystal at the validation trial, but through `tune` it delivered
    /// dearer controllers (RESULTS.md, "The sensor on the model").
    #[arg(long)]
    pub sensor: bool,
    /// What predicts a pulse's move: network (the preset's network, the default) or preisach
    /// (the relay operator alone, a grid of --relays cells a direction, 16 where --relays is 0;
    /// pulses below the thresholds of its current state move it exactly nothing, as the
    /// crystal's do; no network is trained; the compact preset only, not with --gate;
    /// RESULTS.md, "A Preisach twin").
    #[arg(long, value_name = "TWIN", default_value = "network")]
    pub twin: String,
    /// Train K models with seeds SEED..SEED+K-1 on the same data and write
    /// them as one ensemble: `optimize`, `simulate` and `model check` score
    /// a candidate by the mean over the members (each member's runs are
    /// more scenarios of the robust aggregate, so `worst` and `cvar` take
    /// them pooled with the scenarios). Measured: less optimistic
    /// than one model, but its optimum no cheaper on the crystal (RESULTS.md,
    /// "An ensemble objective"). 1 (the default): one model.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub ensemble: usize,
    /// Output model file.
    #[arg(long, value_name = "MODEL")]
    pub out: PathBuf,
}

#[derive(clap::Args)]
pub struct EnsembleArgs {
    /// Model files, each from `twintune model train` (the first is the
    /// ensemble's first member: its errors and traces are the ensemble's).
    #[arg(required = true, num_args = 2.., value_name = "MODEL")]
    pub models: Vec<PathBuf>,
    /// Output ensemble file.
    #[arg(long, value_name = "MODEL")]
    pub out: PathBuf,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long, value_name = "MODEL")]
    pub model: PathBuf,
    /// Held-out data the model has not seen.
    #[arg(long, value_name = "FILE.csv")]
    pub data: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Draw Fig. 6 (measured, teacher-forced and free-run positions) as SVG.
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct UploadArgs {
    #[command(flatten)]
    pub addr: CoordinatorAddr,
    /// A model file written by `twintune model train`.
    pub file: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct ListArgs {
    #[command(flatten)]
    pub addr: CoordinatorAddr,
    #[arg(long)]
    pub json: bool,
}

pub fn train(args: TrainArgs) -> anyhow::Result<i32> {
    // Flags first: a bad one is named before the data is read.
    let dead_zone = match args.dead_zone_um {
        Some(v) if !(v.is_finite() && v >= 0.0) => {
            return Err(input_error(format!(
                "--dead-zone-um must be finite and >= 0, got {v}"
            )));
        }
        other => other,
    };
    if args.relays > twintune_surrogate::MAX_RELAYS {
        return Err(input_error(format!(
            "--relays must be at most {}, got {}",
            twintune_surrogate::MAX_RELAYS,
            args.relays
        )));
    }
    if args.relays > 0 && args.gate {
        return Err(input_error(
            "--relays and --gate do not go together: the gate's shut output is no move, whatever the operator says".to_string(),
        ));
    }
    if args.relays > 0 && args.preset != "compact" {
        return Err(input_error(format!(
            "--relays needs --preset compact: the {:?} preset is the paper's network, without the operator",
            args.preset
        )));
    }
    let twin: twintune_surrogate::Twin = args.twin.parse().input("--twin")?;
    if twin == twintune_surrogate::Twin::Preisach && args.gate {
        return Err(input_error(
            "--twin preisach and --gate do not go together: the operator is the whole model",
        ));
    }
    if twin == twintune_surrogate::Twin::Preisach && args.preset != "compact" {
        return Err(input_error(format!(
            "--twin preisach needs --preset compact: the {:?} preset is the paper's network",
            args.preset
        )));
    }
    if args.ensemble == 0 || args.ensemble > twintune_surrogate::MAX_MEMBERS {
        return Err(input_error(format!(
            "--ensemble must be in 1..={}, got {}",
            twintune_surrogate::MAX_MEMBERS,
            args.ensemble
        )));
    }
    let data =
        Dataset::read_csv(&args.data).input(format!("training data {}", args.data.display()))?;
    let preset: Preset = args.preset.parse().input("--preset")?;
    let mut cfg = TrainConfig {
        preset,
        ..TrainConfig::default()
    };
    if let Some(v) = args.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = args.seed {
        cfg.seed = v;
    }
    if let Some(v) = args.batch_size {
        cfg.batch_size = v;
    }
    if let Some(v) = args.seq_len {
        cfg.seq_len = v;
    }
    if let Some(v) = args.learning_rate {
        cfg.learning_rate = v;
    }
    cfg.gate = args.gate;
    cfg.dead_zone_um = dead_zone;
    cfg.relays = args.relays;
    cfg.sensor = args.sensor;
    cfg.twin = twin;
    let mut members = Vec::with_capacity(args.ensemble);
    for k in 0..args.ensemble {
        let cfg = TrainConfig {
            seed: cfg.seed.wrapping_add(k as u64),
            ..cfg.clone()
        };
        if args.ensemble > 1 {
            eprintln!("member {} of {} (seed {})", k + 1, args.ensemble, cfg.seed);
        }
        members.push(
            twintune_surrogate::train_with_progress(&data, &cfg).input("training configuration")?,
        );
    }
    let set = ModelSet::ensemble(members).context("assembling the ensemble")?;
    set.save(&args.out)
        .with_context(|| format!("writing model {}", args.out.display()))?;
    let model = set.first();
    let m = model.metrics();
    eprintln!("wrote model {} to {}", set.id(), args.out.display());
    let mut out = serde_json::json!({
        "id": set.id(),
        "twin": model.train_config().twin,
        "metrics": m,
        // the reading's drift between pulses, fitted from the rows that
        // fired nothing (none: um_per_v2 0)
        "drift": model.normalisation().drift,
        // the relay grid (memory.rs); null: none
        "relays": model.normalisation().relays,
        // the sensor on the model's readings (null: exact readings)
        "reading": model.normalisation().reading,
    });
    if set.is_ensemble() {
        // the first member's figures above; each member's here
        out["members"] = set
            .members()
            .iter()
            .map(|m| serde_json::json!({"id": m.id(), "seed": m.train_config().seed, "metrics": m.metrics()}))
            .collect();
    }
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(0)
}

pub fn ensemble(args: EnsembleArgs) -> anyhow::Result<i32> {
    if args.models.len() > twintune_surrogate::MAX_MEMBERS {
        return Err(input_error(format!(
            "an ensemble holds at most {} models, got {}",
            twintune_surrogate::MAX_MEMBERS,
            args.models.len()
        )));
    }
    let mut members = Vec::with_capacity(args.models.len());
    for path in &args.models {
        let set = ModelSet::load(path).input(format!("model file {}", path.display()))?;
        if set.is_ensemble() {
            return Err(input_error(format!(
                "model file {} is already an ensemble: join its members' files",
                path.display()
            )));
        }
        if let Some(k) = members
            .iter()
            .position(|m: &twintune_surrogate::ModelFile| m.id() == set.id())
        {
            return Err(input_error(format!(
                "model file {} is the same model as {} (id {}): an ensemble's members must differ",
                path.display(),
                args.models[k].display(),
                set.id()
            )));
        }
        members.push(set.first().clone());
    }
    let set = ModelSet::ensemble(members).context("assembling the ensemble")?;
    set.save(&args.out)
        .with_context(|| format!("writing ensemble {}", args.out.display()))?;
    println!("{}", set.id());
    Ok(0)
}

pub fn eval(args: EvalArgs) -> anyhow::Result<i32> {
    let set = ModelSet::load(&args.model).input(format!("model file {}", args.model.display()))?;
    let data =
        Dataset::read_csv(&args.data).input(format!("evaluation data {}", args.data.display()))?;
    // An ensemble's errors are its first member's (the one its figures and
    // traces run on); `model train` prints each member's.
    let model = set.first();
    let report = twintune_surrogate::evaluate(model, &data).context("evaluating the model")?;
    if let Some(path) = &args.plot {
        twintune_surrogate::plot_validation(&report, path, 2000)
            .with_context(|| format!("drawing {}", path.display()))?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "model": set.id(),
                "members": set.members().len(),
                "samples": report.samples,
                "teacher_forced_error_pct": report.teacher_forced_error_pct,
                "free_run_error_pct": report.free_run_error_pct,
            }))?
        );
    } else {
        println!("model                      {}", set.id());
        if set.is_ensemble() {
            println!(
                "members                    {} (errors of the first)",
                set.members().len()
            );
        }
        println!("samples                    {}", report.samples);
        println!(
            "teacher-forced error       {:.2} %",
            report.teacher_forced_error_pct
        );
        println!(
            "free-run prediction error  {:.2} %",
            report.free_run_error_pct
        );
    }
    Ok(0)
}

/// Uploads a model file, checked here first (a file that is no model is an
/// input error); prints the id the coordinator stored it under.
pub async fn upload(args: UploadArgs) -> anyhow::Result<i32> {
    let bytes = std::fs::read(&args.file)
        .with_context(|| format!("reading model file {}", args.file.display()))?;
    let model =
        ModelSet::from_bytes(&bytes, &args.file.display().to_string()).map_err(input_error)?;
    let mut c = ModelServiceClient::new(args.addr.channel().await?)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .max_decoding_message_size(MAX_MESSAGE_BYTES);
    let name = args
        .file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let info = c
        .upload(pb::UploadArtifactRequest {
            kind: pb::ArtifactKind::Model as i32,
            id: model.id().to_string(),
            name,
            data: bytes,
            // a campaign on it runs the thermal law with this drift
            labels: twintune_campaign::drift_labels(model.drift())
                .into_iter()
                .collect(),
        })
        .await
        .map_err(|s| refused(s, &format!("model {}", args.file.display())))?
        .into_inner();
    println!("{}", info.id);
    Ok(0)
}

pub async fn list(args: ListArgs) -> anyhow::Result<i32> {
    let all = ModelServiceClient::new(args.addr.channel().await?)
        .list(pb::ListArtifactsRequest {
            kind: pb::ArtifactKind::Model as i32,
        })
        .await
        .map_err(|s| refused(s, "model list"))?
        .into_inner()
        .artifacts;
    if args.json {
        let v: Vec<serde_json::Value> = all
            .iter()
            .map(|a| serde_json::json!({"id": a.id, "name": a.name, "size": a.size, "created_unix_ms": a.created_unix_ms}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for a in &all {
            println!("{}  {:>10} bytes  {}", a.id, a.size, a.name);
        }
    }
    Ok(0)
}

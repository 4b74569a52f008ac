//! `twintune model train | eval`: the burn surrogate from measured data.

use std::path::PathBuf;

use anyhow::Context;
use twintune_control::Dataset;
use twintune_surrogate::{ModelFile, Preset, TrainConfig};

use crate::exit::InputContext;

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
    /// Output model file.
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

pub fn train(args: TrainArgs) -> anyhow::Result<i32> {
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
    let model =
        twintune_surrogate::train_with_progress(&data, &cfg).input("training configuration")?;
    model
        .save(&args.out)
        .with_context(|| format!("writing model {}", args.out.display()))?;
    let m = model.metrics();
    eprintln!("wrote model {} to {}", model.id(), args.out.display());
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({ "id": model.id(), "metrics": m }))?
    );
    Ok(0)
}

pub fn eval(args: EvalArgs) -> anyhow::Result<i32> {
    let model =
        ModelFile::load(&args.model).input(format!("model file {}", args.model.display()))?;
    let data =
        Dataset::read_csv(&args.data).input(format!("evaluation data {}", args.data.display()))?;
    let report = twintune_surrogate::evaluate(&model, &data).context("evaluating the model")?;
    if let Some(path) = &args.plot {
        twintune_surrogate::plot_validation(&report, path, 2000)
            .with_context(|| format!("drawing {}", path.display()))?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "model": model.id(),
                "samples": report.samples,
                "teacher_forced_error_pct": report.teacher_forced_error_pct,
                "free_run_error_pct": report.free_run_error_pct,
            }))?
        );
    } else {
        println!("model                      {}", model.id());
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

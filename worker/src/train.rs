//! Training jobs: a rig campaign's collected data in, a model file and its
//! Table 1 errors on the held-out tail out. The worker keeps nothing: the
//! model goes back to the coordinator, which stores it.

use twintune_control::Dataset;
use twintune_proto::pb;
use twintune_surrogate::{Preset, TrainConfig, evaluate, train};

/// Trains and evaluates; every failure becomes `TrainResult.error`.
pub fn run_train_job(job: &pb::TrainJob) -> pb::TrainResult {
    match train_job(job) {
        Ok(r) => r,
        Err(e) => pb::TrainResult {
            job_id: job.job_id.clone(),
            error: e,
            ..Default::default()
        },
    }
}

fn train_job(job: &pb::TrainJob) -> Result<pb::TrainResult, String> {
    let origin = format!("dataset of campaign {}", job.campaign_id);
    let data =
        Dataset::from_reader(job.dataset_csv.as_slice(), &origin).map_err(|e| e.to_string())?;
    let preset: Preset = job
        .preset
        .parse()
        .map_err(|e: twintune_surrogate::SurrogateError| e.to_string())?;
    if !(job.holdout_fraction > 0.0 && job.holdout_fraction < 0.5) {
        return Err(format!(
            "holdout_fraction must be in (0, 0.5), got {}",
            job.holdout_fraction
        ));
    }
    let n = data.len();
    let holdout = ((n as f64) * job.holdout_fraction).round() as usize;
    if holdout < 2 || n - holdout < 2 {
        return Err(format!(
            "{origin}: {n} samples are too few to train and hold out"
        ));
    }
    let (train_part, test_part) = data.samples.split_at(n - holdout);
    let train_data = Dataset {
        samples: train_part.to_vec(),
    };
    let test_data = Dataset {
        samples: test_part.to_vec(),
    };
    let mut cfg = TrainConfig {
        preset,
        seed: job.seed,
        ..TrainConfig::default()
    };
    if job.epochs > 0 {
        cfg.epochs = job.epochs as usize;
    }
    // A short collection (a test rig, a quick campaign) still trains: fewer
    // parallel streams rather than a refusal, as long as one chunk fits.
    let steps = ((train_data.len() as f64) * (1.0 - cfg.validation_fraction)) as usize;
    let fit = steps.saturating_sub(2) / cfg.seq_len.max(1);
    if fit == 0 {
        return Err(format!(
            "{origin}: {} training samples are fewer than one sequence of {}",
            train_data.len(),
            cfg.seq_len
        ));
    }
    cfg.batch_size = cfg.batch_size.min(fit);
    let span = tracing::info_span!("train", campaign = %job.campaign_id, job = %job.job_id, samples = train_data.len(), preset = %preset);
    let _g = span.enter();
    let model = train(&train_data, &cfg, |e| {
        tracing::info!(
            epoch = e.epoch,
            train_loss = e.train_loss,
            valid_loss = e.valid_loss,
            "epoch"
        );
    })
    .map_err(|e| format!("training on {origin}: {e}"))?;
    let report =
        evaluate(&model, &test_data).map_err(|e| format!("evaluating on {origin}: {e}"))?;
    // How precise that figure is: the two halves of the held-out data are
    // two estimates of it; their mean's standard error is half their gap.
    let half = test_data.len() / 2;
    let se = if half >= 2 {
        let (a, b) = test_data.samples.split_at(half);
        let ea = evaluate(
            &model,
            &Dataset {
                samples: a.to_vec(),
            },
        );
        let eb = evaluate(
            &model,
            &Dataset {
                samples: b.to_vec(),
            },
        );
        match (ea, eb) {
            (Ok(a), Ok(b)) => (a.free_run_error_pct - b.free_run_error_pct).abs() / 2.0,
            _ => 0.0,
        }
    } else {
        0.0
    };
    tracing::info!(
        model = %model.id(),
        teacher_forced = report.teacher_forced_error_pct,
        free_run = report.free_run_error_pct,
        "trained"
    );
    Ok(pb::TrainResult {
        job_id: job.job_id.clone(),
        model_id: model.id().to_string(),
        model: model.to_bytes(),
        teacher_forced_error_pct: report.teacher_forced_error_pct,
        free_run_error_pct: report.free_run_error_pct,
        free_run_error_se_pct: se,
        error: String::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_dataset_or_preset_is_an_error_naming_it() {
        let job = pb::TrainJob {
            job_id: "j".into(),
            campaign_id: "c".into(),
            dataset_csv: b"nope\n1,2\n".to_vec(),
            preset: "compact".into(),
            epochs: 1,
            seed: 0,
            holdout_fraction: 0.2,
        };
        let r = run_train_job(&job);
        assert!(r.model.is_empty());
        assert!(r.error.contains("campaign c"), "{}", r.error);
        let r = run_train_job(&pb::TrainJob {
            preset: "huge".into(),
            dataset_csv: twintune_surrogate::toy::dataset(200, 1).to_csv_bytes(),
            ..job
        });
        assert!(r.error.contains("huge"), "{}", r.error);
    }

    #[test]
    fn trains_and_reports_holdout_errors() {
        let job = pb::TrainJob {
            job_id: "j".into(),
            campaign_id: "c".into(),
            dataset_csv: twintune_surrogate::toy::dataset(400, 1).to_csv_bytes(),
            preset: "compact".into(),
            epochs: 2,
            seed: 0,
            holdout_fraction: 0.2,
        };
        let r = run_train_job(&job);
        assert!(r.error.is_empty(), "{}", r.error);
        let model = twintune_surrogate::ModelFile::from_bytes(&r.model, "result").unwrap();
        assert_eq!(model.id(), r.model_id);
        assert!(r.free_run_error_pct.is_finite() && r.free_run_error_pct > 0.0);
    }
}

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

/// Blocks the held-out tail is cut into for the error's uncertainty.
const BLOCKS: usize = 5;

/// Free-run error of `model` on each of `BLOCKS` consecutive blocks of
/// `data` (each block free-runs from its own first measured position).
fn block_errors(model: &twintune_surrogate::ModelFile, data: &Dataset) -> Option<Vec<f64>> {
    let len = data.len() / BLOCKS;
    if len < 2 {
        return None;
    }
    (0..BLOCKS)
        .map(|b| {
            let block = Dataset {
                samples: data.samples[b * len..(b + 1) * len].to_vec(),
            };
            evaluate(model, &block).ok().map(|r| r.free_run_error_pct)
        })
        .collect()
}

/// Mean and standard error of the mean.
fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}

/// The trainer's configuration a job asks for, to train on `samples`
/// samples. A short series (a test rig, a quick campaign) still trains:
/// fewer parallel streams rather than a refusal, as long as one chunk fits.
fn train_config(job: &pb::TrainJob, samples: usize, origin: &str) -> Result<TrainConfig, String> {
    let preset: Preset = job
        .preset
        .parse()
        .map_err(|e: twintune_surrogate::SurrogateError| e.to_string())?;
    let mut cfg = TrainConfig {
        preset,
        seed: job.seed,
        gate: job.gate,
        relays: job.relays as usize,
        sensor: job.sensor,
        // unset: an older coordinator's job, the network
        twin: match job.twin.as_str() {
            "" => twintune_surrogate::Twin::Network,
            t => t
                .parse()
                .map_err(|e: twintune_surrogate::SurrogateError| e.to_string())?,
        },
        ..TrainConfig::default()
    };
    if job.epochs > 0 {
        cfg.epochs = job.epochs as usize;
    }
    let steps = ((samples as f64) * (1.0 - cfg.validation_fraction)) as usize;
    let fit = steps.saturating_sub(2) / cfg.seq_len.max(1);
    if fit == 0 {
        return Err(format!(
            "{origin}: {samples} training samples are fewer than one sequence of {}",
            cfg.seq_len
        ));
    }
    cfg.batch_size = cfg.batch_size.min(fit);
    Ok(cfg)
}

/// The model trained on the first `n` samples of `data` (its own trailing
/// holdout left out) and that holdout.
fn fit(
    job: &pb::TrainJob,
    data: &Dataset,
    n: usize,
    origin: &str,
) -> Result<(twintune_surrogate::ModelFile, Dataset), String> {
    let holdout = ((n as f64) * job.holdout_fraction).round() as usize;
    if holdout < 2 || n - holdout < 2 {
        return Err(format!(
            "{origin}: {n} samples are too few to train and hold out"
        ));
    }
    let (train_part, test_part) = data.samples[..n].split_at(n - holdout);
    let train_data = Dataset {
        samples: train_part.to_vec(),
    };
    let test_data = Dataset {
        samples: test_part.to_vec(),
    };
    // sized by the rows the network steps on: a collection's rests and a
    // trial's idle iterations are rows the network skips
    let cfg = train_config(
        job,
        twintune_surrogate::pulse_row_count(&train_data),
        origin,
    )?;
    let span = tracing::info_span!("train", campaign = %job.campaign_id, job = %job.job_id, samples = train_data.len(), preset = %cfg.preset);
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
    Ok((model, test_data))
}

fn train_job(job: &pb::TrainJob) -> Result<pb::TrainResult, String> {
    let origin = format!("dataset of campaign {}", job.campaign_id);
    let data =
        Dataset::from_reader(job.dataset_csv.as_slice(), &origin).map_err(|e| e.to_string())?;
    if let Some(search) = &job.search {
        if search.chains == 0 || search.budget == 0 {
            return Err("search needs at least one chain and one evaluation".into());
        }
        return correct_and_search(job, &data, search, &origin);
    }
    if !(job.holdout_fraction > 0.0 && job.holdout_fraction < 0.5) {
        return Err(format!(
            "holdout_fraction must be in (0, 0.5), got {}",
            job.holdout_fraction
        ));
    }
    let n = data.len();
    let (mut model, test_data) = fit(job, &data, n, &origin)?;
    let mut report =
        evaluate(&model, &test_data).map_err(|e| format!("evaluating on {origin}: {e}"))?;
    // How precise that figure is: the standard error over blocks of the
    // held-out data.
    let blocks = block_errors(&model, &test_data);
    let mut se = blocks.as_deref().map_or(0.0, |b| mean_se(b).1);
    // Adaptive collection: what the data added since the last checkpoint
    // bought, measured paired, on this held-out tail that neither model saw.
    // The earlier model is trained again (same seed, same data: the same
    // model), so the worker needs no state.
    let (mut gain, mut gain_se, mut compared, mut kept_earlier) = (0.0, 0.0, false, false);
    let prev = job.compare_samples as usize;
    if prev > 0 && prev < n - test_data.len() {
        let (earlier, _) = fit(job, &data, prev, &origin)?;
        if let (Some(new), Some(old)) = (blocks.as_deref(), block_errors(&earlier, &test_data)) {
            let d: Vec<f64> = old.iter().zip(new).map(|(o, n)| o - n).collect();
            (gain, gain_se) = mean_se(&d);
            compared = true;
            if gain < 0.0 {
                // The earlier model does better on data neither saw: it is
                // the one to keep (the collection stops here).
                report = evaluate(&earlier, &test_data)
                    .map_err(|e| format!("evaluating on {origin}: {e}"))?;
                se = mean_se(&old).1;
                model = earlier;
                kept_earlier = true;
            }
        }
    }
    tracing::info!(
        model = %model.id(),
        teacher_forced = report.teacher_forced_error_pct,
        free_run = report.free_run_error_pct,
        compared,
        gain,
        gain_se,
        kept_earlier,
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
        compared,
        gain_pct: gain,
        gain_se_pct: gain_se,
        kept_earlier,
        candidates: Vec::new(),
        drift_decay: model.normalisation().drift.decay,
        drift_um_per_v2: model.normalisation().drift.um_per_v2,
    })
}

/// A sim-to-real round: the model trained on all of `data` (random pulses
/// then the rig trials' closed-loop traces; the trainer's own trailing
/// validation split, the newest closed-loop data, stops it), its errors on
/// that split, and the search on it near the rig's incumbent.
fn correct_and_search(
    job: &pb::TrainJob,
    data: &Dataset,
    search: &pb::RefineSearch,
    origin: &str,
) -> Result<pb::TrainResult, String> {
    let cfg = train_config(job, twintune_surrogate::pulse_row_count(data), origin)?;
    let valid = ((data.len() as f64) * cfg.validation_fraction) as usize;
    if valid < 2 {
        return Err(format!(
            "{origin}: {} samples are too few for a sim-to-real round",
            data.len()
        ));
    }
    let model = {
        let span = tracing::info_span!("train", campaign = %job.campaign_id, job = %job.job_id, samples = data.len(), preset = %cfg.preset, sim_to_real = true);
        let _g = span.enter();
        train(data, &cfg, |_| {}).map_err(|e| format!("training on {origin}: {e}"))?
    };
    let tail = Dataset {
        samples: data.samples[data.len() - valid..].to_vec(),
    };
    let report = evaluate(&model, &tail).map_err(|e| format!("evaluating on {origin}: {e}"))?;
    let se = block_errors(&model, &tail).map_or(0.0, |b| mean_se(&b).1);
    let drift = model.normalisation().drift;
    let model = std::sync::Arc::new(twintune_surrogate::ModelSet::single(model));
    let candidates = {
        let span = tracing::info_span!("search", campaign = %job.campaign_id, job = %job.job_id, chains = search.chains, budget = search.budget);
        let _g = span.enter();
        crate::search::search(&crate::eval::PlantSource::Model(model.clone()), search)?
    };
    tracing::info!(
        model = %model.id(),
        free_run_closed_loop = report.free_run_error_pct,
        best = candidates.first().map(|c| c.cost),
        "sim-to-real round: trained and searched"
    );
    Ok(pb::TrainResult {
        job_id: job.job_id.clone(),
        model_id: model.id().to_string(),
        model: model.as_bytes().to_vec(),
        teacher_forced_error_pct: report.teacher_forced_error_pct,
        free_run_error_pct: report.free_run_error_pct,
        free_run_error_se_pct: se,
        candidates,
        drift_decay: drift.decay,
        drift_um_per_v2: drift.um_per_v2,
        ..Default::default()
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
            compare_samples: 0,
            gate: false,
            relays: 0,
            sensor: false,
            twin: String::new(),
            search: None,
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

    /// A job training on 400 samples of the toy series, `epochs` long.
    fn toy_job(epochs: u64) -> pb::TrainJob {
        pb::TrainJob {
            job_id: "j".into(),
            campaign_id: "c".into(),
            dataset_csv: twintune_surrogate::toy::dataset(400, 1).to_csv_bytes(),
            preset: "compact".into(),
            epochs,
            seed: 0,
            holdout_fraction: 0.2,
            compare_samples: 0,
            gate: false,
            relays: 0,
            sensor: false,
            twin: String::new(),
            search: None,
        }
    }

    #[test]
    fn trains_and_reports_holdout_errors() {
        let job = pb::TrainJob {
            compare_samples: 200,
            ..toy_job(2)
        };
        let r = run_train_job(&job);
        assert!(r.error.is_empty(), "{}", r.error);
        assert!(
            r.compared,
            "the model of the first 200 samples was compared"
        );
        assert!(r.gain_pct.is_finite() && r.gain_se_pct.is_finite() && r.gain_se_pct >= 0.0);
        assert!(r.free_run_error_se_pct > 0.0);
        let model = twintune_surrogate::ModelFile::from_bytes(&r.model, "result").unwrap();
        assert_eq!(model.id(), r.model_id);
        assert!(r.free_run_error_pct.is_finite() && r.free_run_error_pct > 0.0);
        // the drift the coordinator hands the thermal law is the model's
        let drift = model.normalisation().drift;
        assert_eq!(
            (r.drift_decay, r.drift_um_per_v2),
            (drift.decay, drift.um_per_v2)
        );
    }

    #[test]
    fn a_job_asking_for_relays_trains_the_operator_beside_the_network() {
        assert_eq!(
            twintune_campaign::MAX_RELAYS,
            twintune_surrogate::MAX_RELAYS as u64,
            "rig.train.relays is bounded as the trainer bounds it"
        );
        let job = pb::TrainJob {
            relays: 4,
            ..toy_job(1)
        };
        let r = run_train_job(&job);
        assert!(r.error.is_empty(), "{}", r.error);
        let model = twintune_surrogate::ModelFile::from_bytes(&r.model, "result").unwrap();
        assert!(
            model.normalisation().relays.is_some(),
            "the model has its operator"
        );
        let r = run_train_job(&pb::TrainJob {
            relays: 0,
            ..job.clone()
        });
        let model = twintune_surrogate::ModelFile::from_bytes(&r.model, "result").unwrap();
        assert!(model.normalisation().relays.is_none());
        let r = run_train_job(&pb::TrainJob { relays: 33, ..job });
        assert!(
            r.model.is_empty() && r.error.contains("relays"),
            "{}",
            r.error
        );
    }

    #[test]
    fn a_job_asking_for_the_sensor_trains_a_model_that_reads_through_it() {
        let rests = twintune_surrogate::toy::dataset_with_rests(400, 2, 0.06).to_csv_bytes();
        let job = pb::TrainJob {
            dataset_csv: rests,
            ..toy_job(1)
        };
        let sensor = |job: &pb::TrainJob| {
            let r = run_train_job(job);
            assert!(r.error.is_empty(), "{}", r.error);
            twintune_surrogate::ModelFile::from_bytes(&r.model, "result")
                .unwrap()
                .normalisation()
                .reading
        };
        assert_eq!(sensor(&job), None, "by default the model reads exactly");
        let on = pb::TrainJob {
            sensor: true,
            ..job
        };
        assert!(sensor(&on).is_some());
    }

    #[test]
    fn a_job_asking_for_the_preisach_twin_trains_one_and_an_unknown_twin_is_named() {
        let job = pb::TrainJob {
            dataset_csv: twintune_surrogate::toy::dataset(1200, 2).to_csv_bytes(),
            ..toy_job(1)
        };
        let twin = |job: &pb::TrainJob| {
            let r = run_train_job(job);
            assert!(r.error.is_empty(), "{}", r.error);
            twintune_surrogate::ModelFile::from_bytes(&r.model, "result")
                .unwrap()
                .train_config()
                .twin
        };
        assert_eq!(twin(&job), twintune_surrogate::Twin::Network, "unset");
        let preisach = pb::TrainJob {
            twin: "preisach".into(),
            ..job.clone()
        };
        assert_eq!(twin(&preisach), twintune_surrogate::Twin::Preisach);
        let r = run_train_job(&pb::TrainJob {
            twin: "lstm".into(),
            ..job
        });
        assert!(
            r.model.is_empty() && r.error.contains("lstm"),
            "{}",
            r.error
        );
    }

    fn search_job(chains: u32) -> pb::TrainJob {
        let center = twintune_control::ControllerParams::paper_simulated()
            .values()
            .to_vec();
        let (lower, upper): (Vec<f64>, Vec<f64>) = center
            .iter()
            .map(|x| ((x * 0.8).max(0.0), x * 1.2 + 0.01))
            .unzip();
        let reference = twintune_control::ReferenceSpec::PulseTrain {
            low_um: 40.0,
            high_um: 100.0,
            period: 50,
        };
        pb::TrainJob {
            job_id: "j".into(),
            campaign_id: "c".into(),
            dataset_csv: twintune_surrogate::toy::dataset(400, 1).to_csv_bytes(),
            preset: "compact".into(),
            epochs: 2,
            seed: 0,
            holdout_fraction: 0.15,
            compare_samples: 0,
            gate: false,
            relays: 0,
            sensor: false,
            twin: String::new(),
            search: Some(pb::RefineSearch {
                center,
                lower,
                upper,
                reference: Some((&reference).try_into().unwrap()),
                iterations: 100,
                r#loop: Some((&twintune_control::LoopConfig::default()).into()),
                seed: 7,
                chains,
                budget: 6,
                step_scale: 0.2,
            }),
        }
    }

    #[test]
    fn a_sim_to_real_round_trains_then_gives_each_chains_best_in_the_box() {
        let job = search_job(3);
        let r = run_train_job(&job);
        assert!(r.error.is_empty(), "{}", r.error);
        assert!(!r.model.is_empty() && r.free_run_error_pct.is_finite());
        assert_eq!(r.candidates.len(), 3, "one best per chain");
        let s = job.search.as_ref().unwrap();
        for c in &r.candidates {
            assert!(c.cost.is_finite());
            for (i, x) in c.params.iter().enumerate() {
                assert!(
                    (s.lower[i]..=s.upper[i]).contains(x),
                    "parameter {i} = {x} outside the box"
                );
            }
        }
        assert!(
            r.candidates.windows(2).all(|w| w[0].cost <= w[1].cost),
            "cheapest first"
        );
        // The worker holds nothing: the same job gives the same answer
        // (the model's id differs: its file records the training's time).
        let again = run_train_job(&job);
        assert_eq!(again.free_run_error_pct, r.free_run_error_pct);
        assert_eq!(again.candidates, r.candidates);
    }

    #[test]
    fn a_search_with_no_chain_is_an_error() {
        let r = run_train_job(&search_job(0));
        assert!(r.model.is_empty());
        assert!(r.error.contains("chain"), "{}", r.error);
    }
}

//! Training with burn: RMSprop on the MSE of the normalised increment, MAE as
//! the metric, a trailing held-out validation split and early stopping. A
//! gated net adds the binary cross-entropy of its move gate, and its MSE is
//! taken over the rows that moved (the increment given a move).
//!
//! Compact (stateful) models train by truncated BPTT: the training series is
//! cut into `batch_size` contiguous streams, each walked in chunks of
//! `seq_len` steps with the LSTM state carried (detached) from chunk to chunk,
//! which is how the plant runs the model: state carried across iterations.
//! Windowed (paper) models train on shuffled windows of the preset's length.

use std::time::Instant;

use burn::optim::{GradientsParams, RmsPropConfig};
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use twintune_control::Dataset;

use crate::drift::Drift;
use crate::file::{ModelFile, Normalisation, TrainingMetrics};
use crate::memory::RelayGrid;
use crate::model::SurrogateNet;
use crate::net::{N_INPUTS, NetShape, NetWeights};
use crate::reading::ReadingNoise;
use crate::{SurrogateError, TrainConfig, Twin};

/// The largest relay grid `TrainConfig::relays` may ask for.
pub const MAX_RELAYS: usize = 32;

/// One epoch's numbers, on the normalised increment.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpochReport {
    pub epoch: usize,
    pub train_loss: f64,
    pub train_mae: f64,
    pub valid_loss: f64,
    pub valid_mae: f64,
}

/// Normalised model inputs and targets of a dataset, one per step n >= 1
/// (sample 0 gives the initial position; positions before it repeat it).
pub(crate) struct Steps {
    pub x: Vec<[f32; N_INPUTS]>,
    pub t: Vec<f32>,
    /// 1 where the step moved the crystal by more than the dead-zone
    /// threshold, else 0 (all 1 for an ungated net's threshold of 0 where
    /// the data moves at all).
    pub moved: Vec<f32>,
}

pub(crate) fn history(data: &Dataset, n: usize, k: usize) -> f64 {
    data.samples[n.saturating_sub(k)].position_um
}

/// The relay operator's move under every row of `data` (row 0 none), as
/// the plant computes it: from every relay expanded and `data`'s first
/// pulse (on the training data, the plant's fresh memory), in order.
pub(crate) fn relay_moves(data: &Dataset, relays: Option<&RelayGrid>) -> Vec<f64> {
    let Some(g) = relays else {
        return vec![0.0; data.samples.len()];
    };
    let mut mem = g.fresh_after(data.samples.first().map_or(0.0, |s| s.voltage_v));
    let mut out = vec![0.0];
    out.extend(
        data.samples
            .iter()
            .skip(1)
            .map(|s| g.step(&mut mem, s.voltage_v)),
    );
    out
}

pub(crate) fn steps(data: &Dataset, norm: &Normalisation) -> Steps {
    let n = data.samples.len();
    let mut x = Vec::with_capacity(n);
    let mut t = Vec::with_capacity(n);
    let mut moved = Vec::with_capacity(n);
    let relay = relay_moves(data, norm.relays.as_ref());
    for (i, (s, &m)) in data.samples.iter().zip(&relay).enumerate().skip(1) {
        x.push(norm.inputs(
            s.voltage_v,
            history(data, i, 1),
            history(data, i, 2),
            history(data, i, 3),
            m,
        ));
        t.push(norm.target(s.position_um, history(data, i, 1)));
        let step = (s.position_um - history(data, i, 1)).abs();
        moved.push(if step > norm.dead_zone_um { 1.0 } else { 0.0 });
    }
    Steps { x, t, moved }
}

/// The dead-zone threshold of a dataset: the 90th percentile of |y_n -
/// y_{n-1}| over the fifth of its pulses with the smallest |V|.
///
/// Those pulses are the likeliest to be below every threshold, so their
/// steps are the reading's noise (and its quantisation); the 90th percentile
/// of a still step's |noise| is 1.6 of its standard deviation, and "moved" is
/// a step strictly above it, so some 5-10 % of still rows are labelled moved
/// (a gate trained on them still shuts). Estimated, not fixed, because the
/// noise differs per rig (0.06 um on one crystal file, 0.1 um on another
/// with a 0.1 um resolution): a fixed 0.1 um would call most still steps of
/// the second "moved".
pub fn estimate_dead_zone_um(data: &Dataset) -> f64 {
    let s = &data.samples;
    let mut rows: Vec<(f64, f64)> = s
        .windows(2)
        .map(|w| {
            (
                w[1].voltage_v.abs(),
                (w[1].position_um - w[0].position_um).abs(),
            )
        })
        .collect();
    if rows.is_empty() {
        return 0.0;
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let quiet = rows.len().div_ceil(5);
    let mut steps: Vec<f64> = rows[..quiet].iter().map(|r| r.1).collect();
    steps.sort_by(f64::total_cmp);
    let at = ((steps.len() as f64 * 0.9).ceil() as usize).clamp(1, steps.len()) - 1;
    steps[at]
}

fn mean_std(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let mean = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    // A constant column (e.g. a toy that never moves) must not divide by zero.
    (mean, var.sqrt().max(1e-6))
}

/// `dead_zone_um`: Some for a gated net, whose increment is not centred (a
/// shut gate outputs 0, which must be the zero step).
/// `relays`: the operator beside the network.
pub(crate) fn normalisation(
    data: &Dataset,
    dead_zone_um: Option<f64>,
    relays: Option<RelayGrid>,
) -> Normalisation {
    let s = &data.samples;
    let (v_mean, v_std) = mean_std(s.iter().map(|s| s.voltage_v));
    let (y_mean, y_std) = mean_std(s.iter().map(|s| s.position_um));
    let (dy_mean, dy_std) = mean_std(s.windows(2).map(|w| w[1].position_um - w[0].position_um));
    Normalisation {
        v_mean,
        v_std,
        y_mean,
        y_std,
        dy_mean: if dead_zone_um.is_some() { 0.0 } else { dy_mean },
        dy_std,
        y_initial: s[0].position_um,
        dead_zone_um: dead_zone_um.unwrap_or(0.0),
        drift: Drift::default(),
        relays,
        reading: None,
    }
}

fn check(cfg: &TrainConfig, data: &Dataset) -> Result<(), SurrogateError> {
    let bad = |field, message: String| Err(SurrogateError::Config { field, message });
    if cfg.epochs == 0 {
        return bad("epochs", "must be at least 1".into());
    }
    if cfg.batch_size == 0 {
        return bad("batch_size", "must be at least 1".into());
    }
    if cfg.seq_len == 0 {
        return bad("seq_len", "must be at least 1".into());
    }
    if cfg.twin == Twin::Preisach && cfg.preset != crate::Preset::Compact {
        return bad(
            "twin",
            format!(
                "\"preisach\" needs the compact preset (the {} preset is the paper's network)",
                cfg.preset
            ),
        );
    }
    if cfg.twin == Twin::Preisach && cfg.gate {
        return bad(
            "twin",
            "\"preisach\" does not go with the gate: the operator is the whole model".into(),
        );
    }
    if cfg.relays > MAX_RELAYS {
        // the fit solves for relays^2 weights (a Gram matrix of relays^4)
        return bad(
            "relays",
            format!("must be at most {MAX_RELAYS}, got {}", cfg.relays),
        );
    }
    if !(cfg.learning_rate.is_finite() && cfg.learning_rate > 0.0) {
        return bad(
            "learning_rate",
            format!("must be positive, got {}", cfg.learning_rate),
        );
    }
    if let Some(d) = cfg.dead_zone_um
        && !(d.is_finite() && d >= 0.0)
    {
        return bad("dead_zone_um", format!("must be finite and >= 0, got {d}"));
    }
    if !(cfg.validation_fraction > 0.0 && cfg.validation_fraction < 1.0) {
        return bad(
            "validation_fraction",
            format!("must be in (0, 1), got {}", cfg.validation_fraction),
        );
    }
    let shape = cfg.preset.shape();
    let need = (cfg.batch_size * cfg.seq_len).max(shape.window + cfg.batch_size);
    let have = ((data.len().saturating_sub(1)) as f64 * (1.0 - cfg.validation_fraction)) as usize;
    if have < need || data.len() < 20 {
        return Err(SurrogateError::Data(format!(
            "{} samples that fired a pulse leave {have} training steps, batch_size x seq_len needs {need}",
            data.len()
        )));
    }
    Ok(())
}

/// The Preisach twin's training figures, on the normalised increment as a
/// network's are: its move under each pulse against the measured step, over
/// the rows before `n_train` and after.
fn operator_metrics(
    data: &Dataset,
    norm: &Normalisation,
    st: &Steps,
    n_train: usize,
    started: Instant,
) -> TrainingMetrics {
    let moves = relay_moves(data, norm.relays.as_ref());
    // st.t[i] is row i + 1's normalised step
    let err: Vec<f64> = moves[1..]
        .iter()
        .zip(&st.t)
        .map(|(m, t)| (m - norm.dy_mean) / norm.dy_std - *t as f64)
        .collect();
    let mse_mae = |e: &[f64]| {
        let n = e.len().max(1) as f64;
        (
            e.iter().map(|x| x * x).sum::<f64>() / n,
            e.iter().map(|x| x.abs()).sum::<f64>() / n,
        )
    };
    let (train_loss, train_mae) = mse_mae(&err[..n_train]);
    let (valid_loss, valid_mae) = mse_mae(&err[n_train..]);
    TrainingMetrics {
        epochs_run: 0,
        best_epoch: 0,
        train_loss,
        train_mae,
        valid_loss,
        valid_mae,
        train_samples: n_train,
        valid_samples: st.x.len() - n_train,
        seconds: started.elapsed().as_secs_f64(),
    }
}

/// Teacher-forced loss and MAE of the inference path over `steps[from..]`,
/// the state warmed up on everything before `from`: the training loss (MSE;
/// gated, the MSE over moved rows plus the gate's cross-entropy) and the MAE
/// of the output the plant uses (gate applied).
pub(crate) fn valid_metrics(w: &NetWeights, st: &Steps, from: usize) -> (f64, f64) {
    let mut state = w.new_state();
    let mut sc = w.new_scratch();
    let (mut se, mut ae, mut n) = (0.0, 0.0, 0usize);
    let (mut bce, mut n_moved) = (0.0, 0.0);
    for (i, x) in st.x.iter().enumerate() {
        let heads = w.step_heads(&mut state, x, &mut sc);
        let out = heads.output(w.shape.gated, i as u64);
        if i >= from {
            ae += (out - st.t[i]).abs() as f64;
            n += 1;
            if w.shape.gated {
                let (inc, logit) = (heads.increment, heads.logit);
                let (z, m) = (logit as f64, st.moved[i] as f64);
                // softplus(z) - m z, written stably.
                bce += z.max(0.0) - m * z + (-z.abs()).exp().ln_1p();
                se += m * ((inc - st.t[i]) as f64).powi(2);
                n_moved += m;
            } else {
                se += ((out - st.t[i]) as f64).powi(2);
            }
        }
    }
    let n = n.max(1) as f64;
    let loss = if w.shape.gated {
        se / n_moved.max(1.0) + bce / n
    } else {
        se / n
    };
    (loss, ae / n)
}

/// The training loss of one batch: the MSE of the increment, or for a gated
/// net the MSE over the rows that moved plus the gate's cross-entropy; and
/// the MAE of the increment.
fn batch_loss<const D: usize>(
    y: Tensor<D>,
    logits: Option<Tensor<D>>,
    t: Tensor<D>,
    moved: Tensor<D>,
) -> (Tensor<1>, Tensor<1>) {
    let err = y - t;
    let mae = err.clone().abs().mean();
    let loss = match logits {
        None => err.square().mean(),
        Some(z) => {
            let moved_rows = moved.clone().sum().clamp_min(1.0);
            let mse = (err.square() * moved.clone()).sum() / moved_rows;
            let bce = (burn::tensor::activation::softplus(z.clone(), 1.0) - z * moved).mean();
            mse + bce
        }
    };
    (loss, mae)
}

fn device() -> Device {
    #[cfg(feature = "cuda")]
    {
        return Device::cuda(0).autodiff();
    }
    #[cfg(all(feature = "wgpu", not(feature = "cuda")))]
    {
        return Device::wgpu(Default::default()).autodiff();
    }
    #[allow(unreachable_code)]
    Device::flex().autodiff()
}

/// Trains a surrogate on `data`; `on_epoch` is called after every epoch.
pub fn train(
    data: &Dataset,
    cfg: &TrainConfig,
    mut on_epoch: impl FnMut(&EpochReport),
) -> Result<ModelFile, SurrogateError> {
    let started = Instant::now();
    // The network learns the pulses; the drift between them is fitted
    // apart, from the rows that fired nothing (drift.rs).
    let drift = Drift::fit(data);
    let reading = cfg
        .sensor
        .then(|| {
            let positions: Vec<f64> = data.samples.iter().map(|r| r.position_um).collect();
            ReadingNoise::measured(&drift, &positions)
        })
        .flatten();
    let data = &drift.pulse_rows(data);
    check(cfg, data)?;
    let compact = cfg.preset == crate::Preset::Compact;
    let gated = cfg.gate && compact;
    // The gate's shut output is no move at all, which an operator's move
    // beside it would contradict: a gated net has none.
    let relays = if compact && !gated {
        RelayGrid::fit(data, cfg.relay_cells(), cfg.validation_fraction)
    } else {
        None
    };
    if cfg.twin == Twin::Preisach && relays.is_none() {
        return Err(SurrogateError::Data(
            "the preisach twin needs pulses of both signs and enough of them to hold some out"
                .into(),
        ));
    }
    let shape = NetShape {
        gated,
        memory: relays.is_some(),
        ..cfg.preset.shape()
    };
    let dead_zone = gated.then(|| {
        cfg.dead_zone_um
            .unwrap_or_else(|| estimate_dead_zone_um(data))
    });
    let mut norm = Normalisation {
        drift,
        reading,
        ..normalisation(data, dead_zone, relays)
    };
    if let (Twin::Preisach, Some(g)) = (cfg.twin, &norm.relays) {
        // The twin starts where its own level puts the data's first state,
        // so its position is always `offset + sum w r`.
        norm.y_initial = g.position(&g.fresh());
    }
    let st = steps(data, &norm);
    let n_train = ((st.x.len() as f64) * (1.0 - cfg.validation_fraction)) as usize;
    let device = device();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    // Its own stream, so the batch order does not depend on the net's size.
    let mut init_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x1417_0000_0000_0001);
    let mut model = SurrogateNet::init(&shape, &device, &mut init_rng);
    if cfg.twin == Twin::Preisach {
        // The operator is the model: no epoch to run. The file still holds
        // a network of the preset's shape (its layout has one), unused.
        let metrics = operator_metrics(data, &norm, &st, n_train, started);
        return Ok(ModelFile::new(
            cfg.preset,
            cfg.clone(),
            norm,
            metrics,
            model.to_weights(shape),
        ));
    }
    let mut optim = RmsPropConfig::new().with_momentum(0.0).init();
    let mut best: Option<(f64, NetWeights, EpochReport)> = None;
    let mut since_best = 0;
    let mut last = None;
    for epoch in 1..=cfg.epochs {
        let (loss, mae);
        (model, loss, mae) = if shape.window == 0 {
            epoch_stateful(
                model,
                &mut optim,
                &st.x[..n_train],
                &st.t[..n_train],
                &st.moved[..n_train],
                cfg,
                &shape,
                &device,
                &mut rng,
            )
        } else {
            epoch_windowed(
                model, &mut optim, &st, n_train, cfg, &shape, &device, &mut rng,
            )
        };
        let w = model.to_weights(shape);
        let (valid_loss, valid_mae) = valid_metrics(&w, &st, n_train);
        let report = EpochReport {
            epoch,
            train_loss: loss,
            train_mae: mae,
            valid_loss,
            valid_mae,
        };
        on_epoch(&report);
        last = Some(report.clone());
        if valid_loss.is_finite() && best.as_ref().is_none_or(|(b, _, _)| valid_loss < *b) {
            best = Some((valid_loss, w, report));
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= cfg.patience {
                break;
            }
        }
    }
    let last = last.expect("at least one epoch");
    let (_, weights, best_report) = best.ok_or_else(|| {
        SurrogateError::Data("training diverged: validation loss never finite".to_string())
    })?;
    let metrics = TrainingMetrics {
        epochs_run: last.epoch,
        best_epoch: best_report.epoch,
        train_loss: best_report.train_loss,
        train_mae: best_report.train_mae,
        valid_loss: best_report.valid_loss,
        valid_mae: best_report.valid_mae,
        train_samples: n_train,
        valid_samples: st.x.len() - n_train,
        seconds: started.elapsed().as_secs_f64(),
    };
    Ok(ModelFile::new(
        cfg.preset,
        cfg.clone(),
        norm,
        metrics,
        weights,
    ))
}

/// [`train`] with an indicatif bar showing epoch, loss and MAE.
pub fn train_with_progress(data: &Dataset, cfg: &TrainConfig) -> Result<ModelFile, SurrogateError> {
    let bar = indicatif::ProgressBar::new(cfg.epochs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} epoch {pos}/{len} {msg} [{elapsed_precise}, eta {eta}]",
        )
        .expect("valid template"),
    );
    let out = train(data, cfg, |r| {
        bar.set_position(r.epoch as u64);
        bar.set_message(format!(
            "loss {:.4} mae {:.4} | valid loss {:.4} mae {:.4}",
            r.train_loss, r.train_mae, r.valid_loss, r.valid_mae
        ));
    });
    bar.finish();
    out
}

type Optim = burn::optim::ModuleOptimizer;

fn scalar(t: Tensor<1>) -> f64 {
    t.into_scalar::<f32>() as f64
}

#[allow(clippy::too_many_arguments)]
fn epoch_stateful(
    mut model: SurrogateNet,
    optim: &mut Optim,
    x: &[[f32; N_INPUTS]],
    t: &[f32],
    moved: &[f32],
    cfg: &TrainConfig,
    shape: &NetShape,
    device: &Device,
    rng: &mut ChaCha8Rng,
) -> (SurrogateNet, f64, f64) {
    use rand::Rng;
    let (b, l, h) = (cfg.batch_size, cfg.seq_len, shape.hidden);
    // A random shift per epoch so chunk boundaries fall elsewhere each time.
    let shift = rng.random_range(0..l.min(x.len() / b - l).max(1));
    let stream = (x.len() - shift) / b;
    let chunks = stream / l;
    let mut state = (
        Tensor::<2>::zeros([b, h], device),
        Tensor::<2>::zeros([b, h], device),
    );
    let (mut loss_sum, mut mae_sum) = (0.0, 0.0);
    let mut xs = vec![0f32; b * l * N_INPUTS];
    let mut ts = vec![0f32; b * l];
    let mut ms = vec![0f32; b * l];
    for c in 0..chunks {
        for s in 0..b {
            for k in 0..l {
                let i = shift + s * stream + c * l + k;
                xs[(s * l + k) * N_INPUTS..(s * l + k + 1) * N_INPUTS].copy_from_slice(&x[i]);
                ts[s * l + k] = t[i];
                ms[s * l + k] = moved[i];
            }
        }
        let xt = Tensor::<3>::from_data(TensorData::new(xs.clone(), [b, l, N_INPUTS]), device);
        let tt = Tensor::<2>::from_data(TensorData::new(ts.clone(), [b, l]), device);
        let mt = Tensor::<2>::from_data(TensorData::new(ms.clone(), [b, l]), device);
        let (y, logits, (hn, cn)) = model.forward_seq(xt, state, h);
        let (loss, mae) = batch_loss(y, logits, tt, mt);
        mae_sum += scalar(mae.detach());
        loss_sum += scalar(loss.clone().detach());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.learning_rate, model, grads);
        state = (hn.detach(), cn.detach());
    }
    let n = chunks.max(1) as f64;
    (model, loss_sum / n, mae_sum / n)
}

#[allow(clippy::too_many_arguments)]
fn epoch_windowed(
    mut model: SurrogateNet,
    optim: &mut Optim,
    st: &Steps,
    n_train: usize,
    cfg: &TrainConfig,
    shape: &NetShape,
    device: &Device,
    rng: &mut ChaCha8Rng,
) -> (SurrogateNet, f64, f64) {
    let (b, w) = (cfg.batch_size, shape.window);
    // Window ending at step i covers steps i+1-w ..= i.
    let mut ends: Vec<usize> = (w - 1..n_train).collect();
    ends.shuffle(rng);
    let (mut loss_sum, mut mae_sum, mut n) = (0.0, 0.0, 0usize);
    for batch in ends.chunks(b) {
        let bs = batch.len();
        let mut xs = Vec::with_capacity(bs * w * N_INPUTS);
        let mut ts = Vec::with_capacity(bs);
        let mut ms = Vec::with_capacity(bs);
        for &e in batch {
            for i in e + 1 - w..=e {
                xs.extend_from_slice(&st.x[i]);
            }
            ts.push(st.t[e]);
            ms.push(st.moved[e]);
        }
        let xt = Tensor::<3>::from_data(TensorData::new(xs, [bs, w, N_INPUTS]), device);
        let tt = Tensor::<1>::from_data(TensorData::new(ts, [bs]), device);
        let mt = Tensor::<1>::from_data(TensorData::new(ms, [bs]), device);
        let (y, logits) = model.forward_window(xt, shape.hidden);
        let (loss, mae) = batch_loss(y, logits, tt, mt);
        mae_sum += scalar(mae.detach());
        loss_sum += scalar(loss.clone().detach());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(cfg.learning_rate, model, grads);
        n += 1;
    }
    (model, loss_sum / n.max(1) as f64, mae_sum / n.max(1) as f64)
}

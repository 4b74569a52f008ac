//! Behaviour tests across modules: training, evaluation, the plant.

use burn::tensor::{Device, Tensor, TensorData};
use twintune_control::{BatchPlant, Dataset, Sample};

use crate::model::SurrogateNet;
use crate::net::{Heads, N_INPUTS, NetShape, NetWeights};
use crate::*;

fn quick_cfg() -> TrainConfig {
    TrainConfig {
        epochs: 2,
        batch_size: 4,
        seq_len: 8,
        patience: 5,
        // the gate's paths (an ungated net is the same with one head fewer)
        gate: true,
        ..TrainConfig::default()
    }
}

fn trained() -> ModelFile {
    train(&toy::dataset(300, 1), &quick_cfg(), |_| {}).unwrap()
}

#[test]
fn training_reports_every_epoch_and_stores_metrics() {
    let mut reports = Vec::new();
    let m = train(&toy::dataset(300, 1), &quick_cfg(), |r| {
        reports.push(r.clone())
    })
    .unwrap();
    assert_eq!(
        reports.iter().map(|r| r.epoch).collect::<Vec<_>>(),
        vec![1, 2]
    );
    assert!(
        reports
            .iter()
            .all(|r| r.train_loss.is_finite() && r.valid_mae.is_finite())
    );
    assert_eq!(m.metrics().epochs_run, 2);
    assert!(m.metrics().valid_samples > 0 && m.metrics().train_samples > m.metrics().valid_samples);
    assert_eq!(m.preset(), Preset::Compact);
}

#[test]
fn training_is_reproducible_for_a_seed() {
    // Weights, not ids: the id also covers the measured training time.
    assert_eq!(trained().weights(), trained().weights());
}

#[test]
fn concurrent_trainings_are_each_reproducible_for_their_seed() {
    // Four at once on threads: a process-wide generator would interleave
    // their draws and make them differ.
    let alone = trained().weights().clone();
    let together: Vec<NetWeights> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|_| s.spawn(|| trained().weights().clone()))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for w in &together {
        assert_eq!(w, &alone);
    }
}

#[test]
fn the_dead_zone_threshold_is_the_90th_percentile_step_of_the_smallest_fifth_of_pulses() {
    // Ten steps at 10..100 V: the two smallest pulses stepped 0.1 and 0.3 um,
    // the rest 5 um. The smallest fifth is those two; its 90th percentile 0.3.
    let mut y = 0.0;
    let mut samples = vec![Sample {
        voltage_v: 0.0,
        position_um: 0.0,
        t_ms: 0,
    }];
    for (i, step) in [0.3, 0.1, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]
        .iter()
        .enumerate()
    {
        y += step;
        samples.push(Sample {
            // signs alternate: |V| orders the rows, not V
            voltage_v: if i % 2 == 0 { 20.0 } else { -10.0 } * (1.0 + (i / 2) as f64 * 10.0),
            position_um: y,
            t_ms: i as u64 + 1,
        });
    }
    let d = estimate_dead_zone_um(&Dataset { samples });
    assert!((d - 0.3).abs() < 1e-12, "{d}");
    // noise-free data whose small pulses never move: exactly 0
    assert_eq!(estimate_dead_zone_um(&toy::dataset(500, 3)), 0.0);
}

#[test]
fn a_gated_model_predicts_no_move_below_the_thresholds_where_an_ungated_one_drifts() {
    // The toy's thresholds are all above 60 V: 25 V pulses never move it.
    let data = toy::dataset(3000, 4);
    let cfg = |gate| TrainConfig {
        epochs: 80,
        patience: 80,
        gate,
        ..TrainConfig::default()
    };
    let still_after = |m: &ModelFile| {
        let mut p = SurrogatePlant::new(m, 1).unwrap();
        let mut y = [0.0];
        p.step(&[Some(300.0)], &mut y).unwrap();
        let mut still = 0;
        for _ in 0..10 {
            let before = y[0];
            p.step(&[Some(25.0)], &mut y).unwrap();
            still += usize::from((y[0] - before).abs() < 1e-9);
        }
        still
    };
    let gated = train(&data, &cfg(true), |_| {}).unwrap();
    let ungated = train(&data, &cfg(false), |_| {}).unwrap();
    assert!(gated.shape().gated && !ungated.shape().gated);
    let (g, u) = (still_after(&gated), still_after(&ungated));
    // the gate opens on a share of pulses equal to its probability (the
    // Weyl sequence): most, not all, of them stay
    assert!(
        g >= 7,
        "gated: {g} of 10 sub-threshold pulses predicted still"
    );
    assert_eq!(u, 0, "ungated: every pulse moves a little");
}

#[test]
fn too_little_data_is_refused() {
    let err = train(&toy::dataset(30, 1), &TrainConfig::default(), |_| {}).unwrap_err();
    assert!(matches!(err, SurrogateError::Data(_)), "{err}");
}

#[test]
fn preset_parses_and_rejects_unknown_names() {
    assert_eq!("paper".parse::<Preset>().unwrap(), Preset::Paper);
    assert_eq!("compact".parse::<Preset>().unwrap(), Preset::Compact);
    assert!(
        "huge"
            .parse::<Preset>()
            .unwrap_err()
            .to_string()
            .contains("huge")
    );
}

/// burn's two heads, flattened: (increment, logit; 0 for an ungated net).
fn burn_heads<const D: usize>(y: Tensor<D>, logits: Option<Tensor<D>>) -> Vec<Heads> {
    let y = y.into_data().try_to_vec::<f32>().unwrap();
    let z = match logits {
        Some(z) => z.into_data().try_to_vec::<f32>().unwrap(),
        None => vec![0.0; y.len()],
    };
    y.into_iter()
        .zip(z)
        .map(|(increment, logit)| Heads { increment, logit })
        .collect()
}

fn worst_gap(a: &Heads, b: &Heads) -> f32 {
    (a.increment - b.increment)
        .abs()
        .max((a.logit - b.logit).abs())
}

#[test]
fn burn_forward_matches_the_f32_inference_path() {
    let m = trained();
    assert!(m.shape().gated, "quick_cfg trains the move gate");
    let w = m.weights();
    let device = Device::flex();
    let net = SurrogateNet::from_weights(w, &device);
    let xs: Vec<[f32; N_INPUTS]> = (0..12)
        .map(|i| [(i as f32 * 0.7).sin(), 0.1 * i as f32, -0.2, 0.3, 0.0])
        .collect();
    let flat: Vec<f32> = xs.iter().flatten().copied().collect();
    let h = w.shape.hidden;
    let zeros = || Tensor::<2>::zeros([1, h], &device);
    let (y, logits, _) = net.forward_seq(
        Tensor::<3>::from_data(TensorData::new(flat, [1, xs.len(), N_INPUTS]), &device),
        (zeros(), zeros()),
        h,
    );
    let burn_out = burn_heads(y, logits);
    let mut st = w.new_state();
    let mut sc = w.new_scratch();
    for (x, b) in xs.iter().zip(&burn_out) {
        let o = w.step_heads(&mut st, x, &mut sc);
        assert!(worst_gap(&o, b) < 1e-4, "{o:?} vs {b:?}");
    }
}

#[test]
fn batched_fast_path_matches_burn_to_1e_5_on_random_weights_and_inputs() {
    use rand::{Rng, SeedableRng};
    // The compact preset's shape: the blocked kernel (blocks of 6, 4, 2 and
    // 1 over 13 candidates) against burn's own LSTM, the reference; with and
    // without the move gate.
    for (gate, memory) in [(false, false), (true, false), (false, true)] {
        let shape = NetShape {
            dense: 16,
            hidden: 32,
            bidirectional: false,
            window: 0,
            gated: gate,
            memory,
        };
        let w = crate::net::tests_support::random_weights(shape, 21);
        let device = Device::flex();
        let net = SurrogateNet::from_weights(&w, &device);
        let (n, steps, h) = (13usize, 10usize, shape.hidden);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let xs: Vec<Vec<[f32; N_INPUTS]>> = (0..steps)
            .map(|_| {
                (0..n)
                    .map(|_| std::array::from_fn(|_| rng.random_range(-1.0f32..1.0)))
                    .collect()
            })
            .collect();
        // burn: [n, steps, 4], candidate-major.
        let flat: Vec<f32> = (0..n)
            .flat_map(|k| xs.iter().flat_map(move |step| step[k]))
            .collect();
        let zeros = || Tensor::<2>::zeros([n, h], &device);
        let (y, logits, _) = net.forward_seq(
            Tensor::<3>::from_data(TensorData::new(flat, [n, steps, N_INPUTS]), &device),
            (zeros(), zeros()),
            h,
        );
        let burn_out = burn_heads(y, logits);
        assert_eq!(burn_out.len(), n * steps);
        let (mut hs, mut cs) = (vec![0.0; n * h], vec![0.0; n * h]);
        let mut sc = w.new_scratch();
        let idx: Vec<u32> = (0..n as u32).collect();
        let mut worst = 0.0f32;
        for (t, step) in xs.iter().enumerate() {
            let mut out = vec![Heads::default(); n];
            w.advance_stateful(&idx, step, &mut hs, &mut cs, &mut out, &mut sc);
            for (k, o) in out.iter().enumerate() {
                worst = worst.max(worst_gap(o, &burn_out[k * steps + t]));
            }
        }
        assert!(worst < 1e-5, "gated {gate}: largest difference {worst}");
    }
}

#[test]
fn burn_window_forward_matches_the_f32_inference_path() {
    for gate in [false, true] {
        let shape = NetShape {
            dense: 3,
            hidden: 4,
            bidirectional: true,
            window: 3,
            gated: gate,
            memory: false,
        };
        let w = crate::net::tests_support::random_weights(shape, 9);
        let device = Device::flex();
        let net = SurrogateNet::from_weights(&w, &device);
        let xs: Vec<[f32; N_INPUTS]> = (0..5)
            .map(|i| [0.3 * i as f32, -0.1, 0.2 * i as f32, 0.5, 0.0])
            .collect();
        let mut st = w.new_state();
        let mut sc = w.new_scratch();
        let outs: Vec<Heads> = xs
            .iter()
            .map(|x| w.step_heads(&mut st, x, &mut sc))
            .collect();
        let window: Vec<f32> = xs[2..5].iter().flatten().copied().collect();
        let (y, logit) = net.forward_window(
            Tensor::<3>::from_data(TensorData::new(window, [1, 3, N_INPUTS]), &device),
            4,
        );
        let b = burn_heads(y, logit)[0];
        assert!(
            worst_gap(&outs[4], &b) < 1e-4,
            "gated {gate}: {:?} vs {b:?}",
            outs[4]
        );
    }
}

#[test]
fn evaluation_reports_both_errors_and_series_and_plots_svg() {
    let m = trained();
    let data = toy::dataset(120, 2);
    let r = evaluate(&m, &data).unwrap();
    assert_eq!(r.samples, 119);
    assert_eq!(
        (r.measured.len(), r.teacher_forced.len(), r.free_run.len()),
        (119, 119, 119)
    );
    assert_eq!(r.measured[0], data.samples[1].position_um);
    assert!(r.teacher_forced_error_pct.is_finite() && r.free_run_error_pct.is_finite());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fig6.svg");
    plot_validation(&r, &path, 50).unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("free run"),
        "{}",
        &svg[..100]
    );
}

#[test]
fn plant_starts_at_initial_position_and_holds_on_no_event() {
    let m = trained();
    let mut p = SurrogatePlant::new(&m, 2).unwrap();
    let mut y = [0.0; 2];
    p.measure(&mut y).unwrap();
    assert_eq!(y, [m.normalisation().y_initial; 2]);
    p.step(&[Some(300.0), Some(300.0)], &mut y).unwrap();
    let after = y;
    assert_ne!(after[0], m.normalisation().y_initial);
    // Candidate 1 fires no event for a few iterations: it must not move, and
    // its state must not advance, so its next pulse matches candidate 0's.
    for _ in 0..3 {
        p.step(&[Some(-250.0), None], &mut y).unwrap();
        assert_eq!(y[1], after[1]);
    }
    let mut q = SurrogatePlant::new(&m, 1).unwrap();
    let mut z = [0.0];
    q.step(&[Some(300.0)], &mut z).unwrap();
    q.step(&[Some(-250.0)], &mut z).unwrap();
    p.step(&[None, Some(-250.0)], &mut y).unwrap();
    assert_eq!(y[1], z[0]);
}

/// The toy's pulses with a rest of 2 reads after every 8 pulses, and a
/// reading that drifts as `truth` says.
fn with_rests_and_drift(truth: Drift, n: usize) -> Dataset {
    let pulses = toy::dataset(n, 6);
    let mut samples = Vec::new();
    let mut theta = 0.0;
    let mut push = |v: f64, h: f64, samples: &mut Vec<Sample>| {
        theta = truth.advance(theta, v);
        samples.push(Sample {
            voltage_v: v,
            position_um: h + truth.shift_um(theta),
            t_ms: 3000 * (samples.len() as u64 + 1),
        });
    };
    for (i, s) in pulses.samples.iter().enumerate() {
        push(s.voltage_v, s.position_um, &mut samples);
        if i % 8 == 7 {
            push(0.0, s.position_um, &mut samples);
            push(0.0, s.position_um, &mut samples);
        }
    }
    Dataset { samples }
}

#[test]
fn training_fits_the_drift_of_the_rests_and_the_plant_drifts_between_pulses() {
    let truth = Drift {
        um_per_v2: -4e-6,
        decay: 0.85,
        ..Drift::default()
    };
    let data = with_rests_and_drift(truth, 800);
    let m = train(&data, &quick_cfg(), |_| {}).unwrap();
    let d = m.normalisation().drift;
    assert!((d.um_per_v2 / truth.um_per_v2 - 1.0).abs() < 0.02, "{d:?}");
    assert!((d.decay - truth.decay).abs() < 0.01, "{d:?}");
    // the network trained on the pulses alone
    assert_eq!(
        m.metrics().train_samples + m.metrics().valid_samples,
        800 - 1
    );
    // Candidate 1 rests while candidate 0 fires: its reading decays back
    // toward where its pulse left it, by the fitted decay, and its next
    // pulse's step is the one a plant without the rest takes.
    let mut p = SurrogatePlant::new(&m, 2).unwrap();
    let mut y = [0.0; 2];
    p.step(&[Some(300.0), Some(300.0)], &mut y).unwrap();
    let shift0 = d.shift_um(300.0 * 300.0);
    let h = y[1] - shift0;
    for k in 1..=3 {
        p.step(&[Some(-250.0), None], &mut y).unwrap();
        let want = h + shift0 * d.decay.powi(k);
        assert!(
            (y[1] - want).abs() < 1e-9,
            "rest {k}: {} against {want}",
            y[1]
        );
    }
    let mut q = SurrogatePlant::new(&m, 1).unwrap();
    let mut z = [0.0];
    q.step(&[Some(300.0)], &mut z).unwrap();
    q.step(&[Some(-250.0)], &mut z).unwrap();
    p.step(&[None, Some(-250.0)], &mut y).unwrap();
    let theta_p = 300.0f64.powi(2) * d.decay.powi(4) + 250.0f64.powi(2);
    let theta_q = 300.0f64.powi(2) * d.decay + 250.0f64.powi(2);
    assert!(
        ((y[1] - d.shift_um(theta_p)) - (z[0] - d.shift_um(theta_q))).abs() < 1e-9,
        "the same hysteretic position after the same pulses"
    );
    // free run over the data: the rests' readings come from the drift
    let r = evaluate(&m, &data).unwrap();
    assert_eq!(r.samples, data.len() - 1);
}

/// Runs `b` lanes of `m` for `steps` iterations in one batch, each lane
/// firing `volts(iteration, lane)`, and checks every lane in `lanes` bit for
/// bit against a lone plant fed the same pulses; returns the batch and its
/// positions per lane.
fn assert_lanes_run_alone(
    m: &ModelFile,
    b: usize,
    steps: usize,
    lanes: &[usize],
    volts: impl Fn(usize, usize) -> Option<f64>,
) -> (SurrogatePlant, Vec<Vec<f64>>) {
    let mut batch = SurrogatePlant::new(m, b).unwrap();
    let mut y = vec![0.0; b];
    let mut hist = vec![Vec::new(); b];
    for k in 0..steps {
        let v: Vec<_> = (0..b).map(|i| volts(k, i)).collect();
        batch.step(&v, &mut y).unwrap();
        for i in 0..b {
            hist[i].push(y[i]);
        }
    }
    for &i in lanes {
        let mut single = SurrogatePlant::new(m, 1).unwrap();
        let mut z = [0.0];
        for k in 0..steps {
            single.step(&[volts(k, i)], &mut z).unwrap();
            assert_eq!(z[0], hist[i][k], "candidate {i} iteration {k}");
        }
    }
    (batch, hist)
}

#[test]
fn batched_plant_equals_per_candidate_runs() {
    // blocks of 6 and a tail, fired or not by lane
    assert_lanes_run_alone(&trained(), 70, 20, &[0, 33, 69], |k, i| {
        if (k + i) % 5 == 0 {
            None
        } else {
            Some(((k * 37 + i * 101) % 800) as f64 - 400.0)
        }
    });
}

/// An ungated net with a relay operator of 16 thresholds a direction.
fn trained_with_relays() -> ModelFile {
    let cfg = TrainConfig {
        gate: false,
        relays: 16,
        ..quick_cfg()
    };
    train(&toy::dataset(300, 1), &cfg, |_| {}).unwrap()
}

#[test]
fn a_model_with_relays_reads_a_fitted_operator_and_keeps_it_in_its_file() {
    let m = trained_with_relays();
    assert!(m.shape().memory && !m.shape().gated);
    let g = m.normalisation().relays.as_ref().expect("a relay grid");
    assert_eq!(g.cells, 16);
    assert!(g.weights_um.iter().all(|w| *w >= 0.0));
    // the toy is a Preisach ensemble: the operator alone explains most of
    // its pulses
    assert!(
        g.holdout_rmse_um < 0.5 * g.holdout_rms_um,
        "{} of {}",
        g.holdout_rmse_um,
        g.holdout_rms_um
    );
    let back = ModelFile::from_bytes(&m.to_bytes(), "r.twsm").unwrap();
    assert_eq!(back.normalisation(), m.normalisation());
    assert_eq!(back.id(), m.id());
    // none asked for (the default), none fitted; nor beside the gate
    for cfg in [
        TrainConfig {
            gate: false,
            ..quick_cfg()
        },
        TrainConfig {
            relays: 16,
            ..quick_cfg()
        },
    ] {
        let none = train(&toy::dataset(300, 1), &cfg, |_| {}).unwrap();
        assert!(!none.shape().memory && none.normalisation().relays.is_none());
    }
    let e = train(
        &toy::dataset(300, 1),
        &TrainConfig {
            relays: crate::training::MAX_RELAYS + 1,
            ..quick_cfg()
        },
        |_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("relays"), "{e}");
}

#[test]
fn a_batched_plant_with_the_relay_operator_equals_per_candidate_runs() {
    let m = trained_with_relays();
    let b = 9;
    // lanes fire different pulses, some lanes skip iterations: each lane's
    // relay memory is its own
    let volts = |k: usize, i: usize| -> Option<f64> {
        if (k * 3 + i) % 4 == 0 {
            None
        } else {
            Some(((k * 53 + i * 97) % 800) as f64 - 400.0)
        }
    };
    let lanes: Vec<usize> = (0..b).collect();
    let (mut batch, hist) = assert_lanes_run_alone(&m, b, 30, &lanes, volts);
    // a reset forgets the pulses: the same run again, bit for bit
    batch.reset();
    let mut y = vec![0.0; b];
    for k in 0..30 {
        let v: Vec<_> = (0..b).map(|i| volts(k, i)).collect();
        batch.step(&v, &mut y).unwrap();
        assert_eq!(y[0], hist[0][k], "after reset, iteration {k}");
    }
}

#[test]
fn a_windowed_batched_plant_split_over_the_pool_equals_per_candidate_runs() {
    let m = crate::file::tests::model_of(NetShape {
        dense: 3,
        hidden: 4,
        bidirectional: true,
        window: 3,
        gated: false,
        memory: false,
    });
    let b = 7; // an odd count: the last chunk is short
    let volts = |k: usize, i: usize| -> Option<f64> {
        ((k + i) % 3 != 0).then(|| ((k * 37 + i * 101) % 800) as f64 - 400.0)
    };
    let mut batch = SurrogatePlant::new(&m, b).unwrap();
    let mut y = vec![0.0; b];
    let mut hist = vec![Vec::new(); b];
    for k in 0..8 {
        let v: Vec<_> = (0..b).map(|i| volts(k, i)).collect();
        batch.step(&v, &mut y).unwrap();
        for i in 0..b {
            hist[i].push(y[i]);
        }
    }
    for i in 0..b {
        let mut single = SurrogatePlant::new(&m, 1).unwrap();
        let mut z = [0.0];
        for k in 0..8 {
            single.step(&[volts(k, i)], &mut z).unwrap();
            assert_eq!(z[0], hist[i][k], "candidate {i} iteration {k}");
        }
        assert_ne!(hist[i][7], hist[i][0], "candidate {i} never moved");
    }
}

#[test]
fn plant_refuses_wrong_batch_length() {
    let m = trained();
    let mut p = SurrogatePlant::new(&m, 3).unwrap();
    let err = p.step(&[Some(1.0)], &mut [0.0; 3]).unwrap_err();
    assert!(err.to_string().contains("3"), "{err}");
}

/// A model with a sensor reads noisy positions, each lane from its own seed
/// and reading index alone: a lane in a batch of mixed seeds reads what a
/// lone plant of its seed reads, two seeds read differently, and the reading
/// is on the sensor's grid.
#[test]
fn a_sensor_reads_by_seed_whatever_the_batch() {
    let m = crate::file::tests::tiny_model_with_sensor();
    let seeds = [5u64, 5, 9, 5, 9, 12, 5];
    let b = seeds.len();
    let volts = |k: usize, i: usize| {
        (!k.is_multiple_of(3)).then(|| (((k * 53 + i * 17) % 600) as f64) - 300.0)
    };
    let mut batch = SurrogatePlant::new(&m, b).unwrap();
    batch.seed_lanes(&seeds).unwrap();
    let mut y = vec![0.0; b];
    let mut runs = vec![Vec::new(); b];
    batch.measure(&mut y).unwrap();
    runs.iter_mut().zip(&y).for_each(|(r, y)| r.push(*y));
    for k in 0..40 {
        let v: Vec<_> = (0..b).map(|i| volts(k, i)).collect();
        batch.step(&v, &mut y).unwrap();
        runs.iter_mut().zip(&y).for_each(|(r, y)| r.push(*y));
    }
    for (i, &seed) in seeds.iter().enumerate() {
        let mut lone = SurrogatePlant::with_seed(&m, 1, seed).unwrap();
        let mut z = [0.0];
        lone.measure(&mut z).unwrap();
        let mut got = vec![z[0]];
        for k in 0..40 {
            lone.step(&[volts(k, i)], &mut z).unwrap();
            got.push(z[0]);
        }
        assert_eq!(got, runs[i], "lane {i} of seed {seed}");
    }
    assert!(
        runs.iter()
            .flatten()
            .all(|y| ((y / 0.05) - (y / 0.05).round()).abs() < 1e-6)
    );
    // another seed on lane 0's pulses reads other noise
    let mut other = SurrogatePlant::with_seed(&m, 1, 6).unwrap();
    let mut z = [0.0];
    other.measure(&mut z).unwrap();
    let mut differs = z[0] != runs[0][0];
    for k in 0..40 {
        other.step(&[volts(k, 0)], &mut z).unwrap();
        differs |= z[0] != runs[0][k + 1];
    }
    assert!(differs, "another seed reads other noise");
    // reset starts the readings over
    batch.reset();
    batch.measure(&mut y).unwrap();
    assert_eq!(y[0], runs[0][0]);
}

/// Without a sensor the readings are the positions exactly, whatever the
/// seeds: a model trained without `sensor` (the default), and every file
/// before format version 5.
#[test]
fn a_model_without_a_sensor_ignores_the_seeds() {
    let m = crate::file::tests::tiny_model();
    assert_eq!(m.normalisation().reading, None);
    let mut a = SurrogatePlant::with_seed(&m, 2, 1).unwrap();
    let mut b = SurrogatePlant::with_seed(&m, 2, 2).unwrap();
    b.seed_lanes(&[7, 8]).unwrap();
    let (mut ya, mut yb) = ([0.0; 2], [0.0; 2]);
    for k in 0..20 {
        let v = [Some(k as f64 * 20.0 - 200.0), None];
        a.step(&v, &mut ya).unwrap();
        b.step(&v, &mut yb).unwrap();
        assert_eq!(ya, yb);
    }
    assert!(b.seed_lanes(&[1]).is_err(), "one seed per lane");
}

/// Training with `sensor` measures the sensor from the data's rests: the
/// noise it was given (less the rounding's share) and the step its readings
/// are on; the default configuration, or data without rests, gets none.
#[test]
fn training_gives_the_model_the_sensor_its_data_shows() {
    let data = toy::dataset_with_rests(400, 3, 0.08);
    let cfg = TrainConfig {
        gate: false,
        sensor: true,
        ..quick_cfg()
    };
    let m = train(&data, &cfg, |_| {}).unwrap();
    let sensor = m.normalisation().reading.expect("a sensor from the rests");
    assert_eq!(
        sensor.resolution_um.map(|r| (r * 1e6).round()),
        Some(50_000.0)
    );
    assert!(
        (sensor.noise_sd_um - 0.08).abs() < 0.02,
        "noise {} against 0.08",
        sensor.noise_sd_um
    );
    let exact = train(
        &data,
        &TrainConfig {
            sensor: false,
            ..cfg.clone()
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(exact.normalisation().reading, None);
    assert_eq!(
        exact.weights(),
        m.weights(),
        "the sensor is beside the net, not in it"
    );
    let no_rests = train(&toy::dataset(300, 1), &cfg, |_| {}).unwrap();
    assert_eq!(
        no_rests.normalisation().reading,
        None,
        "no rests, no measured noise"
    );
}

/// The Preisach twin of the toy (a Preisach ensemble): the operator alone.
fn trained_preisach() -> ModelFile {
    let cfg = TrainConfig {
        twin: Twin::Preisach,
        ..quick_cfg()
    };
    let cfg = TrainConfig { gate: false, ..cfg };
    train(&toy::dataset(1500, 1), &cfg, |_| {}).unwrap()
}

#[test]
fn the_preisach_twin_trains_no_network_and_free_runs_on_its_own_level() {
    let mut epochs = 0;
    let cfg = TrainConfig {
        twin: Twin::Preisach,
        gate: false,
        ..quick_cfg()
    };
    let m = train(&toy::dataset(1500, 1), &cfg, |_| epochs += 1).unwrap();
    assert_eq!(epochs, 0, "no epoch: the operator is the model");
    assert_eq!(m.metrics().epochs_run, 0);
    assert!(m.metrics().valid_loss.is_finite() && m.metrics().valid_mae > 0.0);
    let n = m.normalisation();
    assert_eq!(m.train_config().twin, Twin::Preisach);
    let g = n.relays.as_ref().expect("its operator");
    assert_eq!(
        g.cells, PREISACH_CELLS,
        "relays 0 takes the twin's own size"
    );
    // it starts at its own level: every relay expanded, then the data's
    // first pulse (the toy starts half contracted, which no pulse from
    // the expanded state gives, so not at the toy's first position)
    assert_eq!(n.y_initial, g.position(&g.fresh()));
    // on another series of the same toy, its free run stays on the toy:
    // the level is its state's, so errors do not pile up
    let held = toy::dataset(1500, 1);
    let r = evaluate(&m, &held).unwrap();
    assert!(r.free_run_error_pct < 3.0, "{}", r.free_run_error_pct);
    let back = ModelFile::from_bytes(&m.to_bytes(), "p.twsm").unwrap();
    assert_eq!(back.normalisation(), m.normalisation());
}

#[test]
fn the_preisach_twin_moves_exactly_nothing_below_its_open_thresholds() {
    let m = trained_preisach();
    let mut p = SurrogatePlant::new(&m, 1).unwrap();
    let mut y = [0.0];
    // drive it up hard, then the same pulse again until it is spent
    for _ in 0..40 {
        p.step(&[Some(390.0)], &mut y).unwrap();
    }
    let top = y[0];
    // a smaller contraction pulse passes no threshold the last ones left open
    p.step(&[Some(150.0)], &mut y).unwrap();
    assert!((y[0] - top).abs() < 1e-6, "{} vs {top}", y[0]);
    // and a weak expansion pulse, below every expansion threshold of the
    // data's range that holds weight, moves nothing either
    p.step(&[Some(-10.0)], &mut y).unwrap();
    assert!((y[0] - top).abs() < 1e-6, "{} vs {top}", y[0]);
    // a strong one moves it down
    p.step(&[Some(-390.0)], &mut y).unwrap();
    assert!(y[0] < top - 1.0, "{} vs {top}", y[0]);
}

#[test]
fn a_batched_preisach_twin_equals_per_candidate_runs() {
    let m = trained_preisach();
    let lanes: Vec<usize> = (0..7).collect();
    assert_lanes_run_alone(&m, 7, 40, &lanes, |k, i| {
        if (k + 2 * i) % 3 == 0 {
            None
        } else {
            Some(((k * 61 + i * 89) % 800) as f64 - 400.0)
        }
    });
}

#[test]
fn the_preisach_twin_refuses_the_paper_preset_and_the_gate() {
    let data = toy::dataset(300, 1);
    for (cfg, what) in [
        (
            TrainConfig {
                twin: Twin::Preisach,
                preset: Preset::Paper,
                gate: false,
                ..quick_cfg()
            },
            "compact",
        ),
        (
            TrainConfig {
                twin: Twin::Preisach,
                ..quick_cfg()
            },
            "gate",
        ),
    ] {
        let e = train(&data, &cfg, |_| {}).unwrap_err().to_string();
        assert!(e.contains("twin") && e.contains(what), "{e}");
    }
    assert_eq!("preisach".parse::<Twin>().unwrap(), Twin::Preisach);
    let e = "lstm".parse::<Twin>().unwrap_err().to_string();
    assert!(e.contains("lstm") && e.contains("preisach"), "{e}");
}

//! Table 1's two errors and Fig. 6's plot.

use std::path::Path;

use plotters::prelude::*;
use twintune_control::Dataset;

use crate::drift::idle;
use crate::training::history;
use crate::{ModelFile, SurrogateError, Twin};

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// Mean |pred - meas| / observed range * 100, previous positions measured.
    pub teacher_forced_error_pct: f64,
    /// The same with previous positions fed back from the model's own outputs.
    pub free_run_error_pct: f64,
    /// Steps evaluated (samples - 1: the first sample is the initial position).
    pub samples: usize,
    pub measured: Vec<f64>,
    pub teacher_forced: Vec<f64>,
    pub free_run: Vec<f64>,
}

/// Runs the model over `data` both teacher-forced and free-running, starting
/// from the data's first position.
pub fn evaluate(model: &ModelFile, data: &Dataset) -> Result<EvalReport, SurrogateError> {
    if data.len() < 2 {
        return Err(SurrogateError::Data(format!(
            "evaluation needs at least 2 samples, got {}",
            data.len()
        )));
    }
    let w = model.weights();
    let norm = model.normalisation();
    let drift = norm.drift;
    // The network steps on the pulses, over the hysteretic positions; every
    // row's reading adds the drift at that row (drift.rs). Rows that fired
    // nothing keep the position of the pulse before.
    let theta = drift.loads(data);
    let pulses = drift.pulse_rows(data);
    // the relay memory depends on the pulses alone, so teacher-forced and
    // free run share it
    let relay = crate::training::relay_moves(&pulses, norm.relays.as_ref());
    let (mut st_tf, mut st_fr) = (w.new_state(), w.new_state());
    let mut sc = w.new_scratch();
    // The Preisach twin's free run is its own level, from every relay
    // expanded and the data's first pulse (a fresh crystal's series);
    // a network's starts at the measured first position.
    let twin = model.train_config().twin;
    let y0 = match (twin, &norm.relays) {
        (Twin::Preisach, Some(g)) => g.position(&g.fresh_after(pulses.samples[0].voltage_v)),
        _ => pulses.samples[0].position_um,
    };
    let mut fr_hist = [y0; 3]; // y_{n-1}, y_{n-2}, y_{n-3} of the free run
    let n = data.len() - 1;
    let (mut measured, mut tf, mut fr) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    let mut j = 0; // the pulse row at or before row i, in `pulses`
    let mut tf_h;
    for i in 1..data.len() {
        let s = &data.samples[i];
        if !idle(s) {
            j += 1;
            let (y1, y2, y3) = (
                history(&pulses, j, 1),
                history(&pulses, j, 2),
                history(&pulses, j, 3),
            );
            let y = if twin == Twin::Preisach {
                // the operator alone: its move from the measured position,
                // and from its own
                tf_h = y1 + relay[j];
                fr_hist[0] + relay[j]
            } else {
                let out = w.step(
                    &mut st_tf,
                    &norm.inputs(s.voltage_v, y1, y2, y3, relay[j]),
                    &mut sc,
                );
                tf_h = norm.position(y1, out);
                let x = norm.inputs(s.voltage_v, fr_hist[0], fr_hist[1], fr_hist[2], relay[j]);
                let out = w.step(&mut st_fr, &x, &mut sc);
                norm.position(fr_hist[0], out)
            };
            fr_hist = [y, fr_hist[0], fr_hist[1]];
        } else {
            // teacher forced: the measured position of the pulse before
            tf_h = pulses.samples[j].position_um;
        }
        let shift = drift.shift_um(theta[i]);
        tf.push(tf_h + shift);
        fr.push(fr_hist[0] + shift);
        measured.push(s.position_um);
    }
    let (lo, hi) = data.position_range();
    let range = (hi - lo).max(1e-9);
    let err = |p: &[f64]| {
        p.iter()
            .zip(&measured)
            .map(|(a, b)| (a - b).abs())
            .sum::<f64>()
            / n as f64
            / range
            * 100.0
    };
    Ok(EvalReport {
        teacher_forced_error_pct: err(&tf),
        free_run_error_pct: err(&fr),
        samples: n,
        measured,
        teacher_forced: tf,
        free_run: fr,
    })
}

/// Draws measured, teacher-forced and free-run positions (Fig. 6) as SVG,
/// the first `max_points` steps.
pub fn plot_validation(
    report: &EvalReport,
    path: &Path,
    max_points: usize,
) -> Result<(), SurrogateError> {
    let perr = |e: &dyn std::fmt::Display| SurrogateError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let n = report.measured.len().min(max_points.max(1));
    if n == 0 {
        return Err(perr(&"report has no samples"));
    }
    let series = [
        ("measured", &report.measured[..n], BLACK),
        ("teacher forced", &report.teacher_forced[..n], BLUE),
        ("free run", &report.free_run[..n], RED),
    ];
    let (lo, hi) = series
        .iter()
        .flat_map(|s| s.1.iter())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let pad = ((hi - lo) * 0.05).max(1e-3);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1000, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| perr(&e))?;
        let title = format!(
            "surrogate validation: teacher forced {:.2} %, free run {:.2} %",
            report.teacher_forced_error_pct, report.free_run_error_pct
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0..n, (lo - pad)..(hi + pad))
            .map_err(|e| perr(&e))?;
        chart
            .configure_mesh()
            .x_desc("control iteration")
            .y_desc("position (um)")
            .draw()
            .map_err(|e| perr(&e))?;
        for (name, ys, color) in series {
            chart
                .draw_series(LineSeries::new(
                    ys.iter().enumerate().map(|(i, &y)| (i, y)),
                    color,
                ))
                .map_err(|e| perr(&e))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| perr(&e))?;
        root.present().map_err(|e| perr(&e))?;
    }
    twintune_control::write_atomic(path, svg.as_bytes()).map_err(|source| SurrogateError::Io {
        path: path.to_path_buf(),
        source,
    })
}

//! A Preisach operator of the pulse history, fitted from the data, beside
//! the network.
//!
//! Below the thresholds of its current state a crystal moves nothing
//! (PLANT.md): whether and how far a pulse moves it depends on which of its
//! domains the pulses since the last reversal already switched, a memory of
//! past extremes that an LSTM fed with V and three positions has to rebuild
//! from scratch, and did not: in closed loop the model moved on 93-97 % of
//! its firings where the crystal moved on 69-90 % (RESULTS.md), and a
//! repeated pulse kept moving the model by a slowly decaying amount where
//! the crystal had stopped.
//!
//! So the memory is computed, as a grid of Preisach relays (Mayergoyz) with
//! partial switching: relay (j, l) has a contraction threshold `a_j` and an
//! expansion threshold `b_l`, spread evenly over the data's own contraction
//! and expansion ranges (the rig's limits, not a crystal's thresholds), and
//! a state `r` in [0, 1]. A pulse `V > a_j` moves it up by `(1 - r) (1 -
//! exp(-(V - a_j) / kappa_c))`, an expansion pulse `|V| > b_l` down by
//! `r (1 - exp(-(|V| - b_l) / kappa_e))`: one pulse is too short to switch a
//! relay whole, so a repeated pulse moves less each time (the paper's Fig.
//! 3), and a pulse below every open threshold moves nothing. The operator's
//! move under a pulse is the weighted sum of its relays' changes; the
//! weights (um, not negative) are fitted by least squares over the data's
//! pulses, the two rates on a grid relative to the voltage range by the
//! trailing rows' error.
//!
//! The operator's move is the network's fifth input, and the network still
//! predicts the whole increment from it, V and the positions. Two other
//! uses were measured and dropped (RESULTS.md, "A Preisach memory"): the
//! network learning only what the operator leaves (the operator's state
//! and the network's level drift apart in closed loop: the model stuck
//! tens of um from the reference), and the operator gating the network's
//! move (a model still on half its firings, against the crystal's 31 %).

use serde::{Deserialize, Serialize};
use twintune_control::Dataset;

/// The rates tried, as fractions of a direction's voltage range.
const KAPPA_FRACTIONS: [f64; 4] = [0.025, 0.05, 0.1, 0.2];

/// Coordinate-descent sweeps of the non-negative least squares.
const NNLS_SWEEPS: usize = 100;

/// The fitted operator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RelayGrid {
    /// Thresholds per direction; `cells^2` relays.
    pub cells: usize,
    /// The data's largest contraction and expansion pulses (V): threshold
    /// `j` of a direction sits at `(j + 1/2) / cells` of its range.
    pub contraction_v: f64,
    pub expansion_v: f64,
    /// Partial-switching rates (V).
    pub kappa_c_v: f64,
    pub kappa_e_v: f64,
    /// um per unit of relay state, `[cells * cells]`, contraction threshold
    /// major.
    pub weights_um: Vec<f64>,
    /// The operator alone, on the data's trailing rows: RMS error of a
    /// pulse's increment (um), beside the increments' own RMS.
    pub holdout_rmse_um: f64,
    pub holdout_rms_um: f64,
    /// The network's fifth input is the operator's move over this (um).
    pub scale_um: f64,
    /// The data's first row's pulse (V, 0 for none): its position is the
    /// plant's starting position, so a fresh lane's relays have seen it.
    #[serde(default)]
    pub initial_v: f64,
    /// The position (um) of every relay expanded: the data's positions less
    /// the operator's weighted states, averaged over the pulses after the
    /// first tenth (where the data's unknown start has worn off). The
    /// Preisach twin reads `offset_um + sum w r`; 0 in files before it.
    #[serde(default)]
    pub offset_um: f64,
}

/// A lane's relay states. From all 0 (expanded: a fresh crystal starts at
/// the bottom of its stroke), a fresh lane has seen the data's first pulse,
/// whose position the plant starts from.
#[derive(Clone, Debug, PartialEq)]
pub struct RelayMemory {
    r: Vec<f64>,
}

/// The thresholds of one direction (V).
fn thresholds(cells: usize, range: f64) -> Vec<f64> {
    (0..cells)
        .map(|j| (j as f64 + 0.5) / cells as f64 * range)
        .collect()
}

/// Per threshold, the share of what is left that a pulse of `volts` (> 0)
/// switches.
fn switched(thresholds: &[f64], volts: f64, kappa: f64, out: &mut [f64]) {
    for (o, &t) in out.iter_mut().zip(thresholds) {
        *o = if volts > t {
            1.0 - (-(volts - t) / kappa).exp()
        } else {
            0.0
        };
    }
}

/// A grid's thresholds and rates, as the fit walks it.
struct Axes<'a> {
    cells: usize,
    a: &'a [f64],
    b: &'a [f64],
    kappa: (f64, f64),
}

/// The change of every relay under a pulse, and the states updated.
fn apply(ax: &Axes, r: &mut [f64], volts: f64, frac: &mut [f64], delta: &mut [f64]) {
    let (cells, a, b, kappa) = (ax.cells, ax.a, ax.b, ax.kappa);
    delta.fill(0.0);
    if volts > 0.0 {
        switched(a, volts, kappa.0, frac);
        for (j, &f) in frac.iter().enumerate() {
            if f == 0.0 {
                continue;
            }
            for l in 0..cells {
                let k = j * cells + l;
                delta[k] = (1.0 - r[k]) * f;
                r[k] += delta[k];
            }
        }
    } else if volts < 0.0 {
        switched(b, -volts, kappa.1, frac);
        for (l, &f) in frac.iter().enumerate() {
            if f == 0.0 {
                continue;
            }
            for j in 0..cells {
                let k = j * cells + l;
                delta[k] = -r[k] * f;
                r[k] += delta[k];
            }
        }
    }
}

/// `min ||F w - y||^2 + lambda ||w||^2` over `w >= 0` from the Gram matrix
/// `g = F'F` and `c = F'y`, by coordinate descent.
fn nnls(g: &[f64], c: &[f64], lambda: f64) -> Vec<f64> {
    let n = c.len();
    let mut w = vec![0.0; n];
    let mut grad: Vec<f64> = c.iter().map(|x| -x).collect();
    for _ in 0..NNLS_SWEEPS {
        let mut moved = 0.0f64;
        for i in 0..n {
            let gii = g[i * n + i] + lambda;
            if gii <= 0.0 {
                continue;
            }
            let wi = (w[i] - (grad[i] + lambda * w[i]) / gii).max(0.0);
            let d = wi - w[i];
            if d != 0.0 {
                for (gk, &gik) in grad.iter_mut().zip(&g[i * n..(i + 1) * n]) {
                    *gk += d * gik;
                }
                w[i] = wi;
                moved = moved.max(d.abs());
            }
        }
        if moved < 1e-9 {
            break;
        }
    }
    w
}

impl RelayGrid {
    /// The operator fitted to `data`'s pulses (row 0 the starting position,
    /// rows of 0 V skipped), its rates chosen by the error on the trailing
    /// `holdout` share of them; None for `cells == 0` or data that never
    /// fired in one of the directions, or too few pulses to hold any out.
    pub fn fit(data: &Dataset, cells: usize, holdout: f64) -> Option<RelayGrid> {
        if cells == 0 {
            return None;
        }
        let s = &data.samples;
        let mut volts = Vec::with_capacity(s.len());
        let mut dy = Vec::with_capacity(s.len());
        let first = s.first()?;
        let mut last = first.position_um;
        let initial_v = first.voltage_v;
        for row in s.iter().skip(1) {
            if row.voltage_v != 0.0 {
                volts.push(row.voltage_v);
                dy.push(row.position_um - last);
                last = row.position_um;
            }
        }
        let contraction_v = volts.iter().copied().fold(0.0f64, f64::max);
        let expansion_v = volts.iter().copied().fold(0.0f64, |m, v| m.max(-v));
        let n = volts.len();
        let n_fit = ((n as f64) * (1.0 - holdout)) as usize;
        if !(contraction_v > 0.0 && expansion_v > 0.0) || n_fit < 2 || n_fit >= n {
            return None;
        }
        let (a, b) = (
            thresholds(cells, contraction_v),
            thresholds(cells, expansion_v),
        );
        let nn = cells * cells;
        let fit_rows = |kappa: (f64, f64), rows: usize| {
            // Gram matrix and right-hand side over the first `rows` pulses,
            // and every pulse's relay changes (for the holdout)
            let mut g = vec![0.0; nn * nn];
            let mut c = vec![0.0; nn];
            let mut r = vec![0.0; nn];
            let (mut frac, mut delta) = (vec![0.0; cells], vec![0.0; nn]);
            let ax = Axes {
                cells,
                a: &a,
                b: &b,
                kappa,
            };
            apply(&ax, &mut r, initial_v, &mut frac, &mut delta);
            let mut all = Vec::with_capacity(n * nn);
            let mut nz = Vec::with_capacity(nn);
            for (i, (&v, &y)) in volts.iter().zip(&dy).enumerate() {
                apply(&ax, &mut r, v, &mut frac, &mut delta);
                all.extend_from_slice(&delta);
                if i >= rows {
                    continue;
                }
                nz.clear();
                nz.extend((0..nn).filter(|&k| delta[k] != 0.0));
                for &p in &nz {
                    c[p] += delta[p] * y;
                    let row = &mut g[p * nn..(p + 1) * nn];
                    for &q in &nz {
                        row[q] += delta[p] * delta[q];
                    }
                }
            }
            let trace: f64 = (0..nn).map(|k| g[k * nn + k]).sum();
            let lambda = 1e-3 * trace / nn as f64;
            (nnls(&g, &c, lambda), all)
        };
        let mut best: Option<(f64, (f64, f64))> = None;
        let rms = (dy[n_fit..].iter().map(|y| y * y).sum::<f64>() / (n - n_fit) as f64).sqrt();
        for fc in KAPPA_FRACTIONS {
            for fe in KAPPA_FRACTIONS {
                let kappa = (fc * contraction_v, fe * expansion_v);
                let (w, all) = fit_rows(kappa, n_fit);
                let se: f64 = (n_fit..n)
                    .map(|i| {
                        let p: f64 = all[i * nn..(i + 1) * nn]
                            .iter()
                            .zip(&w)
                            .map(|(d, w)| d * w)
                            .sum();
                        (p - dy[i]).powi(2)
                    })
                    .sum();
                let rmse = (se / (n - n_fit) as f64).sqrt();
                if best.is_none_or(|(e, _)| rmse < e) {
                    best = Some((rmse, kappa));
                }
            }
        }
        let (holdout_rmse_um, kappa) = best?;
        let (weights_um, all) = fit_rows(kappa, n);
        let moves: Vec<f64> = all
            .chunks_exact(nn)
            .map(|d| d.iter().zip(&weights_um).map(|(d, w)| d * w).sum())
            .collect();
        let scale_um = (moves.iter().map(|m| m * m).sum::<f64>() / n as f64)
            .sqrt()
            .max(1e-6);
        let mut grid = RelayGrid {
            cells,
            contraction_v,
            expansion_v,
            kappa_c_v: kappa.0,
            kappa_e_v: kappa.1,
            weights_um,
            holdout_rmse_um,
            holdout_rms_um: rms,
            scale_um,
            initial_v,
            offset_um: 0.0,
        };
        // The operator's level: y_i - sum w r_i, where r_i is the state
        // after pulse i, from the fresh state (which saw the first row's).
        let mut level = grid.position(&grid.fresh());
        let mut y = first.position_um;
        let skip = n / 10;
        let mut offsets = Vec::with_capacity(n - skip);
        for (i, (m, d)) in moves.iter().zip(&dy).enumerate() {
            level += m;
            y += d;
            if i >= skip {
                offsets.push(y - level);
            }
        }
        grid.offset_um = offsets.iter().sum::<f64>() / offsets.len().max(1) as f64;
        Some(grid)
    }

    pub fn fresh(&self) -> RelayMemory {
        self.fresh_after(self.initial_v)
    }

    /// Every relay expanded, then one pulse of `volts` (0: none): the
    /// state of a series whose first row fired it.
    pub fn fresh_after(&self, volts: f64) -> RelayMemory {
        let mut mem = RelayMemory {
            r: vec![0.0; self.cells * self.cells],
        };
        self.step(&mut mem, volts);
        mem
    }

    /// The operator's position (um) in state `mem`: `offset_um + sum w r`.
    pub fn position(&self, mem: &RelayMemory) -> f64 {
        self.offset_um
            + mem
                .r
                .iter()
                .zip(&self.weights_um)
                .map(|(r, w)| r * w)
                .sum::<f64>()
    }

    /// The operator's move (um) under a pulse of `volts` (0: none), the
    /// lane's states updated.
    pub fn step(&self, mem: &mut RelayMemory, volts: f64) -> f64 {
        let m = self.cells;
        let mut moved = 0.0;
        if volts > 0.0 {
            for j in 0..m {
                let t = (j as f64 + 0.5) / m as f64 * self.contraction_v;
                if volts <= t {
                    break;
                }
                let f = 1.0 - (-(volts - t) / self.kappa_c_v).exp();
                let (r, w) = (
                    &mut mem.r[j * m..(j + 1) * m],
                    &self.weights_um[j * m..(j + 1) * m],
                );
                for (rk, wk) in r.iter_mut().zip(w) {
                    let d = (1.0 - *rk) * f;
                    *rk += d;
                    moved += wk * d;
                }
            }
        } else if volts < 0.0 {
            for l in 0..m {
                let t = (l as f64 + 0.5) / m as f64 * self.expansion_v;
                if -volts <= t {
                    break;
                }
                let f = 1.0 - (-(-volts - t) / self.kappa_e_v).exp();
                for j in 0..m {
                    let k = j * m + l;
                    let d = -mem.r[k] * f;
                    mem.r[k] += d;
                    moved += self.weights_um[k] * d;
                }
            }
        }
        moved
    }

    /// Checks a grid read from a file; the message names what is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if self.cells == 0 || self.weights_um.len() != self.cells * self.cells {
            return Err(format!(
                "relays has {} weights for {} cells",
                self.weights_um.len(),
                self.cells
            ));
        }
        for (name, v) in [
            ("contraction_v", self.contraction_v),
            ("expansion_v", self.expansion_v),
            ("kappa_c_v", self.kappa_c_v),
            ("kappa_e_v", self.kappa_e_v),
            ("scale_um", self.scale_um),
        ] {
            if !pos(v) {
                return Err(format!("relays {name} must be positive, got {v}"));
            }
        }
        if !self.offset_um.is_finite() {
            return Err(format!("relays offset_um {} is not finite", self.offset_um));
        }
        if !self.initial_v.is_finite() {
            return Err(format!("relays initial_v {} is not finite", self.initial_v));
        }
        if let Some(w) = self.weights_um.iter().find(|w| !w.is_finite()) {
            return Err(format!("relays weight {w} is not finite"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use twintune_control::Sample;

    fn grid(cells: usize, w: f64) -> RelayGrid {
        RelayGrid {
            cells,
            contraction_v: 400.0,
            expansion_v: 400.0,
            kappa_c_v: 20.0,
            kappa_e_v: 20.0,
            weights_um: vec![w; cells * cells],
            holdout_rmse_um: 0.0,
            holdout_rms_um: 0.0,
            scale_um: 1.0,
            initial_v: 0.0,
            offset_um: 0.0,
        }
    }

    #[test]
    fn a_pulse_below_every_open_threshold_moves_nothing_and_a_repeat_moves_less() {
        let g = grid(8, 1.0);
        let mut m = g.fresh();
        assert_eq!(g.step(&mut m, 20.0), 0.0, "below the first threshold");
        assert_eq!(g.step(&mut m, -390.0), 0.0, "fresh: nothing to expand");
        let first = g.step(&mut m, 200.0);
        let second = g.step(&mut m, 200.0);
        assert!(
            first > 0.0 && second > 0.0 && second < first,
            "{first} {second}"
        );
        // after many repeats the thresholds below 200 V are spent
        for _ in 0..50 {
            g.step(&mut m, 200.0);
        }
        assert!(g.step(&mut m, 200.0) < 1e-9);
        assert!(g.step(&mut m, 150.0) < 1e-9, "so is a smaller pulse");
        assert!(g.step(&mut m, 300.0) > 1.0, "a larger one moves");
        // a reversal: an expansion pulse moves it back down
        assert!(g.step(&mut m, -300.0) < -1.0);
    }

    #[test]
    fn return_point_memory_a_small_reversal_is_undone_by_the_extreme_it_left() {
        let g = grid(8, 1.0);
        let mut m = g.fresh();
        for _ in 0..60 {
            g.step(&mut m, 400.0); // everything contracted
        }
        let down: f64 = (0..60).map(|_| g.step(&mut m, -100.0)).sum();
        assert!(down < -1.0, "{down}");
        // a contraction below every threshold the reversal reopened moves
        // nothing back; back at the extreme, all of it comes back
        assert_eq!(g.step(&mut m, 20.0), 0.0);
        let back: f64 = (0..60).map(|_| g.step(&mut m, 400.0)).sum();
        assert!((back + down).abs() < 1e-6, "{back} {down}");
    }

    /// A Preisach crystal in the grid's own form with known weights: the
    /// fit recovers its moves.
    #[test]
    fn the_fit_recovers_an_operator_of_its_own_form() {
        use rand::{Rng, SeedableRng};
        let mut truth = grid(6, 0.0);
        truth.kappa_c_v = 40.0;
        truth.kappa_e_v = 80.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for w in truth.weights_um.iter_mut() {
            *w = if rng.random_bool(0.5) {
                rng.random_range(0.0..8.0)
            } else {
                0.0
            };
        }
        let mut mem = truth.fresh();
        let mut y = 0.0;
        let mut samples = vec![Sample {
            voltage_v: 0.0,
            position_um: 0.0,
            t_ms: 0,
        }];
        for i in 0..1500 {
            let v = rng.random_range(-400.0..400.0);
            y += truth.step(&mut mem, v);
            samples.push(Sample {
                voltage_v: v,
                position_um: y,
                t_ms: i,
            });
        }
        let data = Dataset { samples };
        let g = RelayGrid::fit(&data, 6, 0.1).expect("both directions fired");
        // the level: positions are offset + sum w r, the truth's offset 0
        assert!(g.offset_um.abs() < 1.0, "{}", g.offset_um);
        let shifted = Dataset {
            samples: data
                .samples
                .iter()
                .map(|s| Sample {
                    position_um: s.position_um + 12.5,
                    ..*s
                })
                .collect(),
        };
        let up = RelayGrid::fit(&shifted, 6, 0.1).unwrap();
        assert!((up.offset_um - g.offset_um - 12.5).abs() < 1e-6);
        let mut m = up.fresh();
        let mut level = up.position(&m);
        for s in shifted.samples.iter().skip(1).take(200) {
            level += up.step(&mut m, s.voltage_v);
            assert!(
                (level - up.position(&m)).abs() < 1e-6,
                "moves add up to the level"
            );
        }
        assert!(
            g.holdout_rmse_um < 0.05 * g.holdout_rms_um,
            "{} of {}",
            g.holdout_rmse_um,
            g.holdout_rms_um
        );
        assert!(g.weights_um.iter().all(|w| *w >= 0.0));
        assert!(g.validate().is_ok());
        // one direction only, or no cells: none
        let one_way = Dataset {
            samples: data
                .samples
                .iter()
                .filter(|s| s.voltage_v >= 0.0)
                .cloned()
                .collect(),
        };
        assert_eq!(RelayGrid::fit(&one_way, 6, 0.1), None);
        assert_eq!(RelayGrid::fit(&data, 0, 0.1), None);
    }
}

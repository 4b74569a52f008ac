//! The reading's drift between pulses, beside the network.
//!
//! A set-and-forget crystal does not move between pulses, yet its reading
//! does: each pulse heats it (by about V^2), the fan cools it with a first
//! time constant, and thermal expansion shifts the reading (PLANT.md). That
//! drift is what wakes a set-and-forget controller, and a surrogate that
//! steps only on pulses froze it: on the default crystal, taking the thermal
//! shift out of the crystal took the device/model J of `model check` from
//! 1.15 to 1.07 (RESULTS.md, "The reading's drift").
//!
//! The drift is identified from the rows of a dataset that fired nothing
//! (voltage 0: a collection's rests, a trial's idle iterations): there the
//! reading moves only by drift and noise. One row is one control
//! iteration, so with a thermal load `theta_n = d * theta_{n-1} + V_n^2`
//! the reading is `h_n + q * theta_n`, `h` the hysteretic position the
//! network models; `q` (um per V^2) and `d` (the decay per iteration) are
//! fitted by least squares over the idle rows' increments
//! `q * (theta_n - theta_{n-1})`. A dataset without enough idle rows, or
//! whose idle rows show no drift beyond their noise, gets none (`q = 0`),
//! the surrogate as before.

use serde::{Deserialize, Serialize};
use twintune_control::{Dataset, Sample};

/// Idle rows below which no drift is fitted (the thermal law's own fit asks
/// as many readings).
pub const MIN_IDLE_ROWS: usize = twintune_control::thermal::MIN_IDLE_READINGS;

/// The log-likelihood gain (in units of `n/2 ln(SSE0/SSE)`) a fitted drift
/// must bring over none, as the thermal law's fit asks.
const MIN_EVIDENCE: f64 = twintune_control::thermal::MIN_EVIDENCE;

/// `reading = h + um_per_v2 * theta`, `theta` decaying by `decay` per
/// iteration; `um_per_v2 == 0` is no drift.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Drift {
    pub um_per_v2: f64,
    /// Of the thermal load, per control iteration, in [0, 1).
    pub decay: f64,
    /// Idle rows the fit used (0 for none).
    pub idle_rows: usize,
    /// The reading's noise the idle rows show once the drift is taken out
    /// (an idle step is the difference of two readings: its variance is
    /// twice the noise's); 0 without idle rows. A check on the fit: it
    /// should be the sensor's, not more.
    #[serde(default)]
    pub noise_um: f64,
}

/// Rows of `data` the network steps on: the first (the starting position)
/// and every one that fired. A dataset's length counts its rests too.
pub fn pulse_row_count(data: &Dataset) -> usize {
    let s = &data.samples;
    usize::from(!s.is_empty()) + s.iter().skip(1).filter(|r| !idle(r)).count()
}

/// Whether a row fired nothing.
#[inline]
pub fn idle(s: &Sample) -> bool {
    s.voltage_v == 0.0
}

impl Drift {
    pub fn is_none(&self) -> bool {
        self.um_per_v2 == 0.0
    }

    /// As the thermal law takes a measured drift (none for none).
    pub fn measured(&self) -> Option<twintune_control::ThermalDrift> {
        (!self.is_none()).then_some(twintune_control::ThermalDrift {
            decay: self.decay,
            um_per_v2: self.um_per_v2,
        })
    }

    /// The thermal load after one iteration that fired `volts` (0 for none).
    #[inline]
    pub fn advance(&self, theta: f64, volts: f64) -> f64 {
        self.decay * theta + volts * volts
    }

    /// The reading's shift at load `theta`.
    #[inline]
    pub fn shift_um(&self, theta: f64) -> f64 {
        self.um_per_v2 * theta
    }

    /// The load after each row of `data`, from none before the first.
    pub fn loads(&self, data: &Dataset) -> Vec<f64> {
        let mut theta = 0.0;
        data.samples
            .iter()
            .map(|s| {
                theta = self.advance(theta, s.voltage_v);
                theta
            })
            .collect()
    }

    /// The drift of `data`'s idle rows; none where they are fewer than
    /// [`MIN_IDLE_ROWS`] or show no drift beyond their noise.
    pub fn fit(data: &Dataset) -> Drift {
        let s = &data.samples;
        let step = |i: usize| s[i].position_um - s[i - 1].position_um;
        // A dataset joins collections and trials: an idle row right after
        // a join jumps by whatever lies between them, which is no drift.
        // Rows beyond 20 times the 90th percentile idle step are left out
        // (a percentile, not the median: on a coarse sensor most idle steps
        // read exactly 0).
        let mut steps: Vec<f64> = (1..s.len())
            .filter(|&i| idle(&s[i]))
            .map(|i| step(i).abs())
            .collect();
        steps.sort_by(f64::total_cmp);
        let Some(&p90) = steps.get(steps.len() * 9 / 10) else {
            return Drift::default();
        };
        let cut = 20.0 * p90.max(1e-9);
        let rows: Vec<usize> = (1..s.len())
            .filter(|&i| idle(&s[i]) && step(i).abs() <= cut)
            .collect();
        let idle_rows = rows.len();
        if idle_rows < MIN_IDLE_ROWS {
            return Drift::default();
        }
        let sse0: f64 = rows.iter().map(|&i| step(i).powi(2)).sum();
        // The fit for one decay: q in closed form, and its squared error.
        let fit_at = |decay: f64| -> (f64, f64) {
            let probe = Drift {
                um_per_v2: 1.0,
                decay,
                ..Drift::default()
            };
            let theta = probe.loads(data);
            let (mut xy, mut xx) = (0.0, 0.0);
            for &i in &rows {
                let dx = theta[i] - theta[i - 1];
                let dy = step(i);
                xy += dx * dy;
                xx += dx * dx;
            }
            if xx <= 0.0 {
                return (0.0, sse0);
            }
            let q = xy / xx;
            (q, (sse0 - q * xy).max(0.0))
        };
        // Time constants from a third of an iteration to 300 iterations, on
        // a log grid, then a golden-section refinement around the best.
        let decay_of = |tau_iters: f64| (-1.0 / tau_iters).exp();
        let grid: Vec<f64> = (0..=60)
            .map(|k| (1.0f64 / 3.0).ln() + k as f64 * (900.0f64).ln() / 60.0)
            .collect();
        // one fit per grid point (a comparator calling the fit would refit
        // both sides of every comparison)
        let (best, _) = grid
            .iter()
            .map(|&x| (x, fit_at(decay_of(x.exp())).1))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("a non-empty grid");
        let step = (900.0f64).ln() / 60.0;
        let (mut lo, mut hi) = (best - step, best + step);
        let g = (5.0f64.sqrt() - 1.0) / 2.0;
        for _ in 0..40 {
            let (a, b) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if fit_at(decay_of(a.exp())).1 < fit_at(decay_of(b.exp())).1 {
                hi = b;
            } else {
                lo = a;
            }
        }
        let decay = decay_of(((lo + hi) / 2.0).exp());
        let (q, sse) = fit_at(decay);
        let evidence = idle_rows as f64 / 2.0 * (sse0.max(1e-300) / sse.max(1e-300)).ln();
        let noise = |sse: f64| (sse / (2.0 * idle_rows as f64)).sqrt();
        if !q.is_finite() || evidence < MIN_EVIDENCE {
            return Drift {
                idle_rows,
                noise_um: noise(sse0),
                ..Drift::default()
            };
        }
        Drift {
            um_per_v2: q,
            decay,
            idle_rows,
            noise_um: noise(sse),
        }
    }

    /// `data` as the network sees it: the rows that fired (and the first,
    /// the starting position), each reading less the drift at its row, so a
    /// step of the network is one pulse and its history the hysteretic
    /// positions of the pulses before, as the plant runs it.
    pub fn pulse_rows(&self, data: &Dataset) -> Dataset {
        let theta = self.loads(data);
        Dataset {
            samples: data
                .samples
                .iter()
                .zip(&theta)
                .enumerate()
                .filter(|(i, (s, _))| *i == 0 || !idle(s))
                .map(|(_, (s, th))| Sample {
                    position_um: s.position_um - self.shift_um(*th),
                    ..*s
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A toy: a pulse moves h by V / 100; the reading carries a known drift
    /// and a noise; every fifth row is idle.
    fn toy(q: f64, decay: f64, noise: f64, n: usize) -> Dataset {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth = Drift {
            um_per_v2: q,
            decay,
            ..Drift::default()
        };
        let (mut h, mut theta) = (0.0, 0.0);
        let samples = (0..n)
            .map(|i| {
                let v = if i % 5 == 4 {
                    0.0
                } else {
                    rng.random_range(-400.0..400.0)
                };
                h += v / 100.0;
                theta = truth.advance(theta, v);
                Sample {
                    voltage_v: v,
                    position_um: h + truth.shift_um(theta) + noise * rng.random_range(-1.0..1.0),
                    t_ms: 3000 * i as u64,
                }
            })
            .collect();
        Dataset { samples }
    }

    #[test]
    fn the_drift_of_the_idle_rows_is_found() {
        let d = Drift::fit(&toy(-4.5e-6, 0.86, 0.05, 2000));
        assert_eq!(d.idle_rows, 400);
        assert!((d.um_per_v2 / -4.5e-6 - 1.0).abs() < 0.1, "{d:?}");
        assert!((d.decay - 0.86).abs() < 0.03, "{d:?}");
        // uniform in (-0.05, 0.05): a standard deviation of 0.05 / sqrt(3)
        assert!(
            (d.noise_um / (0.05 / 3f64.sqrt()) - 1.0).abs() < 0.15,
            "{d:?}"
        );
    }

    #[test]
    fn no_idle_rows_or_no_drift_gives_none() {
        let mut no_idle = toy(-4.5e-6, 0.86, 0.05, 2000);
        no_idle.samples.retain(|s| !idle(s));
        assert!(Drift::fit(&no_idle).is_none());
        assert_eq!(Drift::fit(&no_idle).idle_rows, 0);
        let still = Drift::fit(&toy(0.0, 0.86, 0.05, 2000));
        assert!(still.is_none());
        assert_eq!(
            still.idle_rows, 400,
            "the rows were there, the drift was not"
        );
    }

    #[test]
    fn pulse_rows_drop_the_idle_rows_and_the_drift() {
        let truth = Drift {
            um_per_v2: -4.5e-6,
            decay: 0.86,
            ..Drift::default()
        };
        let data = toy(truth.um_per_v2, truth.decay, 0.0, 50);
        let rows = truth.pulse_rows(&data);
        assert_eq!(rows.len(), 40);
        assert_eq!(pulse_row_count(&data), 40);
        assert!(rows.samples.iter().all(|s| !idle(s)));
        // Without noise what is left is h: a step of V / 100 per pulse.
        for w in rows.samples.windows(2) {
            assert!((w[1].position_um - w[0].position_um - w[1].voltage_v / 100.0).abs() < 1e-9);
        }
    }
}

//! The sensor on the model: the reading's noise and resolution, as the data
//! measured them.
//!
//! The crystal's reading is its position plus the thermal shift plus a
//! Gaussian noise, rounded to the sensor's resolution (PLANT.md). A model
//! that reads its position exactly gives a controller a quiet sensor: a
//! controller whose band edge sits near where a plateau settles never wakes
//! on the model, and on the crystal the noise carries the reading over the
//! edge and it fires. RESULTS.md ("The model check inside the campaign")
//! found the crystal firing 1.8-3.6 times as often as the model at the
//! optimiser's pick: the search found that quiet.
//!
//! Both figures come from the data, never from a crystal file: the noise is
//! the drift fit's (the idle rows' increments once the drift is out), the
//! resolution the step every reading is a multiple of (none for a sensor
//! whose readings show none). A reading's noise is a standard normal drawn
//! from a hash of the lane's seed and the reading's index in the run (0 is
//! the run's first measurement, before its first iteration), so a candidate's
//! run depends on its scenario's seed and not on the batch it shares, and
//! candidates of one seed see the same noise (common random numbers, as the
//! crystal's clones do).

use serde::{Deserialize, Serialize};

use crate::drift::Drift;

/// Readings below which no resolution is inferred: a quantised sensor shows
/// its step in far fewer, a continuous one never.
const MIN_READINGS: usize = 100;

/// How close to a multiple of the step every reading must be, as a share of
/// the step (readings written as decimal text carry rounding of their own).
const GRID_TOLERANCE: f64 = 1e-3;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReadingNoise {
    /// The Gaussian part's standard deviation (um), the quantisation's own
    /// share of the measured noise taken out.
    pub noise_sd_um: f64,
    /// The step readings are multiples of (um); none for a continuous
    /// sensor.
    pub resolution_um: Option<f64>,
}

impl ReadingNoise {
    /// The sensor the data shows: the drift fit's noise (none where it had
    /// no idle rows: no noise was measured) and the readings' grid.
    pub fn measured(drift: &Drift, positions_um: &[f64]) -> Option<ReadingNoise> {
        if drift.idle_rows == 0 || drift.noise_um.is_nan() || drift.noise_um <= 0.0 {
            return None;
        }
        let resolution_um = grid_step(positions_um);
        // A uniform rounding error of step r has variance r^2 / 12, already
        // part of what the idle rows measured.
        let q = resolution_um.map_or(0.0, |r| r * r / 12.0);
        let noise_sd_um = (drift.noise_um * drift.noise_um - q).max(0.0).sqrt();
        Some(ReadingNoise {
            noise_sd_um,
            resolution_um,
        })
    }

    /// The reading of a position `y` at reading `index` of a lane seeded
    /// `seed`.
    #[inline]
    pub fn read(&self, y: f64, seed: u64, index: u64) -> f64 {
        let y = y + self.noise_sd_um * standard_normal(seed, index);
        match self.resolution_um {
            Some(r) => (y / r).round() * r,
            None => y,
        }
    }
}

/// The step every reading is an integer multiple of, if the readings show
/// one: the smallest gap between distinct readings, checked on all of them.
pub fn grid_step(positions_um: &[f64]) -> Option<f64> {
    if positions_um.len() < MIN_READINGS || positions_um.iter().any(|p| !p.is_finite()) {
        return None;
    }
    let mut sorted = positions_um.to_vec();
    sorted.sort_by(f64::total_cmp);
    let span = sorted[sorted.len() - 1] - sorted[0];
    let step = sorted
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 1e-9 * span.max(1.0))
        .fold(f64::INFINITY, f64::min);
    if !step.is_finite() {
        return None;
    }
    let on_grid = |p: &f64| {
        let k = p / step;
        (k - k.round()).abs() < GRID_TOLERANCE
    };
    positions_um.iter().all(on_grid).then_some(step)
}

/// splitmix64's finaliser: a well-mixed 64-bit hash.
#[inline]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A uniform in (0, 1) from 53 bits of a hash.
#[inline]
fn unit(h: u64) -> f64 {
    ((h >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal that is a function of `(seed, index)` alone
/// (Box-Muller over two hashed uniforms).
#[inline]
pub fn standard_normal(seed: u64, index: u64) -> f64 {
    let base =
        mix(seed ^ 0x9e37_79b9_7f4a_7c15).wrapping_add(index.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let (u1, u2) = (unit(mix(base)), unit(mix(base ^ 0xd1b5_4a32_d192_ed03)));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_normal_is_a_function_of_seed_and_index_and_standard() {
        assert_eq!(standard_normal(7, 3), standard_normal(7, 3));
        assert_ne!(standard_normal(7, 3), standard_normal(8, 3));
        assert_ne!(standard_normal(7, 3), standard_normal(7, 4));
        let n = 20_000;
        let z: Vec<f64> = (0..n).map(|i| standard_normal(11, i)).collect();
        let mean = z.iter().sum::<f64>() / n as f64;
        let var = z.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }

    #[test]
    fn a_quantised_sensor_shows_its_step_and_a_continuous_one_none() {
        let quantised: Vec<f64> = (0..500)
            .map(|i| ((i * 37) % 400) as f64 * 0.05 + 40.0)
            .collect();
        let step = grid_step(&quantised).expect("a grid");
        assert!((step - 0.05).abs() < 1e-9, "step {step}");
        let continuous: Vec<f64> = (0..500).map(|i| 40.0 + standard_normal(1, i)).collect();
        assert_eq!(grid_step(&continuous), None);
        assert_eq!(
            grid_step(&quantised[..50]),
            None,
            "too few readings to tell"
        );
    }

    #[test]
    fn the_measured_noise_leaves_out_the_quantisation_and_needs_idle_rows() {
        let readings: Vec<f64> = (0..500).map(|i| (i % 200) as f64 * 0.05).collect();
        let drift = Drift {
            idle_rows: 800,
            noise_um: 0.06,
            ..Drift::default()
        };
        let s = ReadingNoise::measured(&drift, &readings).unwrap();
        assert_eq!(s.resolution_um.map(|r| (r * 1e6).round()), Some(50_000.0));
        let want = (0.06f64 * 0.06 - 0.05 * 0.05 / 12.0).sqrt();
        assert!((s.noise_sd_um - want).abs() < 1e-12);
        let no_idle = Drift {
            idle_rows: 0,
            ..drift
        };
        assert_eq!(ReadingNoise::measured(&no_idle, &readings), None);
    }

    #[test]
    fn a_reading_is_on_the_grid_and_noisy_around_the_position() {
        let s = ReadingNoise {
            noise_sd_um: 0.06,
            resolution_um: Some(0.05),
        };
        let r: Vec<f64> = (0..4000).map(|i| s.read(50.0, 3, i)).collect();
        assert!(
            r.iter()
                .all(|y| ((y / 0.05) - (y / 0.05).round()).abs() < 1e-9)
        );
        let mean = r.iter().sum::<f64>() / r.len() as f64;
        let sd = (r.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
        assert!((mean - 50.0).abs() < 0.01, "mean {mean}");
        assert!(
            (sd - (0.06f64.powi(2) + 0.05f64.powi(2) / 12.0).sqrt()).abs() < 0.005,
            "sd {sd}"
        );
    }
}

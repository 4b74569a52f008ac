//! One simulated Ni-Mn-Ga crystal: an ensemble of twin domains (hysterons)
//! driven by pulses, with its own clock, temperature, sensor and ageing.
//!
//! Model (PLANT.md): domain i has weight w_i, contraction threshold a_i,
//! expansion threshold b_i and contracted fraction s_i in [0, 1].
//! - V > 0: every unpinned domain with a_i < V gets
//!   s_i += (1 - s_i) * (1 - exp(-(V - a_i) / kappa_C)).
//! - V < 0: every unpinned domain with b_i < |V| gets
//!   s_i *= exp(-(|V| - b_i) / kappa_E).
//! - reading = stroke * sum(w_i s_i) + shift * (T - ambient) + noise, quantised.
//!
//! The per-pulse fractions give non-saturation (Fig. 3), the thresholds give
//! hysteresis with return-point memory, b > a and kappa_E > kappa_C give the
//! asymmetry. The reading is calibrated at ambient: the thermal shift is zero
//! when the crystal is at the fan's temperature.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::params::{CrystalError, CrystalParams, SwitchParams};

/// Stream of the run RNG that draws pulse jitter and pinning; the sensor has
/// its own stream so that extra readings never change the physics.
const PULSE_STREAM: u64 = 0;
const SENSOR_STREAM: u64 = 1;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FireError {
    #[error("{volts} V is beyond the voltage limit of +-{vmax} V")]
    Limit { volts: f64, vmax: f64 },
    #[error(
        "{since_last_ms} ms since the last pulse, the minimum interval is {min_interval_ms} ms"
    )]
    Busy {
        since_last_ms: u64,
        min_interval_ms: u64,
    },
}

/// What is fixed by the crystal file: the domains, shared by every run (and
/// every member of a batch) through an `Arc`, so cloning a crystal is cheap.
#[derive(Debug)]
struct Domains {
    /// Contraction thresholds, ascending; every per-domain vector uses this order.
    a: Vec<f64>,
    /// Weights, sum 1.
    w: Vec<f64>,
    /// Domain indices sorted by ascending expansion threshold b (on |V|), and
    /// the b values in that order, so an expansion pulse only walks the
    /// domains it reaches.
    b_order: Vec<u32>,
    b_sorted: Vec<f64>,
}

impl Domains {
    fn draw(p: &CrystalParams) -> Domains {
        let mut rng = ChaCha8Rng::seed_from_u64(p.domain_seed);
        let n = p.domains;
        let mut rows: Vec<(f64, f64, f64)> = Vec::with_capacity(n);
        for _ in 0..n {
            let a = truncated_normal(&mut rng, &p.contraction);
            let b = truncated_normal(&mut rng, &p.expansion);
            let u: f64 = rng.random();
            let w = 1.0 + p.weight_spread * (2.0 * u - 1.0);
            rows.push((a, b, w));
        }
        rows.sort_by(|x, y| x.0.total_cmp(&y.0));
        let total: f64 = rows.iter().map(|r| r.2).sum();
        let a: Vec<f64> = rows.iter().map(|r| r.0).collect();
        let b: Vec<f64> = rows.iter().map(|r| r.1).collect();
        let w: Vec<f64> = rows.iter().map(|r| r.2 / total).collect();
        let mut b_order: Vec<u32> = (0..n as u32).collect();
        b_order.sort_by(|&i, &j| b[i as usize].total_cmp(&b[j as usize]));
        let b_sorted = b_order.iter().map(|&i| b[i as usize]).collect();
        Domains {
            a,
            w,
            b_order,
            b_sorted,
        }
    }
}

/// Normal(mean, sd) restricted to [min, max] by rejection; validation keeps the
/// mean inside the interval, so acceptance is at least about a third and the
/// uniform fallback is only a guard against an endless loop.
fn truncated_normal(rng: &mut ChaCha8Rng, sw: &SwitchParams) -> f64 {
    let (lo, hi) = (sw.threshold_min_volts, sw.threshold_max_volts);
    if sw.threshold_sd_volts == 0.0 {
        return sw.threshold_mean_volts.clamp(lo, hi);
    }
    for _ in 0..1000 {
        let z: f64 = rng.sample(StandardNormal);
        let x = sw.threshold_mean_volts + sw.threshold_sd_volts * z;
        if (lo..=hi).contains(&x) {
            return x;
        }
    }
    lo + (hi - lo) * rng.random::<f64>()
}

/// A simulated crystal with its own virtual clock (ms since creation). Time
/// only passes in [`Crystal::wait_ms`]; a pulse itself is instantaneous.
#[derive(Debug, Clone)]
pub struct Crystal {
    params: CrystalParams,
    domains: Arc<Domains>,
    /// Contracted fraction per domain, in domain order.
    s: Vec<f64>,
    /// Pinned (micro-fractured) domains keep their s forever.
    pinned: Vec<bool>,
    pinned_count: usize,
    /// Cached sum of w_i s_i, recomputed after every pulse.
    fraction: f64,
    temperature_c: f64,
    now_ms: u64,
    last_fire_ms: Option<u64>,
    pulses_fired: u64,
    pulse_rng: ChaCha8Rng,
    sensor_rng: ChaCha8Rng,
}

impl Crystal {
    /// A fresh crystal of the file `params`; `seed` drives the run noise
    /// (sensor, capacitor jitter, pinning). Panics if `params` fail
    /// [`CrystalParams::validate`]; use [`Crystal::try_new`] to get the error.
    pub fn new(params: &CrystalParams, seed: u64) -> Crystal {
        match Crystal::try_new(params, seed) {
            Ok(c) => c,
            Err(e) => panic!("invalid crystal parameters: {e}"),
        }
    }

    pub fn try_new(params: &CrystalParams, seed: u64) -> Result<Crystal, CrystalError> {
        params.validate(&format!("crystal {}", params.name))?;
        let domains = Arc::new(Domains::draw(params));
        let n = params.domains;
        let mut pulse_rng = ChaCha8Rng::seed_from_u64(seed);
        pulse_rng.set_stream(PULSE_STREAM);
        let mut sensor_rng = ChaCha8Rng::seed_from_u64(seed);
        sensor_rng.set_stream(SENSOR_STREAM);
        let mut c = Crystal {
            params: params.clone(),
            domains,
            s: vec![params.initial_contracted_fraction; n],
            pinned: vec![false; n],
            pinned_count: 0,
            fraction: 0.0,
            temperature_c: params.thermal.ambient_c,
            now_ms: 0,
            last_fire_ms: None,
            pulses_fired: 0,
            pulse_rng,
            sensor_rng,
        };
        c.fraction = c.sum_fraction();
        Ok(c)
    }

    pub fn params(&self) -> &CrystalParams {
        &self.params
    }

    /// `sim-<name>-<16 hex digits of a hash of the crystal file>`: one token,
    /// stable across runs and builds, different for any parameter change.
    pub fn device_id(&self) -> String {
        format!(
            "sim-{}-{:016x}",
            self.params.name,
            fnv1a64(self.params.to_toml_string().as_bytes())
        )
    }

    pub fn vmax(&self) -> f64 {
        self.params.vmax_volts
    }

    pub fn min_interval_ms(&self) -> u64 {
        self.params.min_interval_ms
    }

    /// Virtual clock, ms since the crystal was created.
    pub fn now_ms(&self) -> u64 {
        self.now_ms
    }

    /// Milliseconds until a pulse is allowed (0: ready now).
    pub fn ready_in_ms(&self) -> u64 {
        // from the time since the last pulse, as check_fire counts it: the
        // sum last + interval overflowed for a late pulse and a long interval
        match self.last_fire_ms {
            Some(last) => self
                .params
                .min_interval_ms
                .saturating_sub(self.now_ms - last),
            None => 0,
        }
    }

    /// Checks a pulse against the hard limits without firing it.
    pub fn check_fire(&self, volts: f64) -> Result<(), FireError> {
        if !volts.is_finite() || volts.abs() > self.params.vmax_volts {
            return Err(FireError::Limit {
                volts,
                vmax: self.params.vmax_volts,
            });
        }
        if let Some(last) = self.last_fire_ms {
            let since = self.now_ms - last;
            if since < self.params.min_interval_ms {
                return Err(FireError::Busy {
                    since_last_ms: since,
                    min_interval_ms: self.params.min_interval_ms,
                });
            }
        }
        Ok(())
    }

    /// Fires one pulse of `volts` (+ contraction, - expansion). On error
    /// nothing happens: no movement, no heat, no RNG draw.
    pub fn fire(&mut self, volts: f64) -> Result<(), FireError> {
        self.check_fire(volts)?;
        // exactly two pulse-stream draws per pulse (plus one when a domain
        // gets pinned), so the noise depends only on this crystal's history
        let z: f64 = self.pulse_rng.sample(StandardNormal);
        let u: f64 = self.pulse_rng.random();
        let v = volts * (1.0 + self.params.pulse.jitter_fraction * z);
        let d = &*self.domains;
        if v > 0.0 {
            let inv_kappa = 1.0 / self.params.contraction.kappa_volts;
            // a is ascending: stop at the first domain the pulse does not reach
            for i in 0..d.a.len() {
                let a = d.a[i];
                if a >= v {
                    break;
                }
                if !self.pinned[i] {
                    let s = self.s[i];
                    self.s[i] = s + (1.0 - s) * (1.0 - (-(v - a) * inv_kappa).exp());
                }
            }
        } else if v < 0.0 {
            let m = -v;
            let inv_kappa = 1.0 / self.params.expansion.kappa_volts;
            for k in 0..d.b_sorted.len() {
                let b = d.b_sorted[k];
                if b >= m {
                    break;
                }
                let i = d.b_order[k] as usize;
                if !self.pinned[i] {
                    self.s[i] *= (-(m - b) * inv_kappa).exp();
                }
            }
        }
        let p_pin = (self.params.ageing.pin_probability_per_v2 * v * v).min(1.0);
        if u < p_pin {
            self.pin_one();
        }
        self.fraction = self.sum_fraction();
        self.temperature_c += self.params.thermal.heating_k_per_v2 * v * v;
        self.last_fire_ms = Some(self.now_ms);
        self.pulses_fired += 1;
        Ok(())
    }

    /// Pins one unpinned domain, uniformly chosen: a micro-fracture.
    fn pin_one(&mut self) {
        let free = self.pinned.len() - self.pinned_count;
        if free == 0 {
            return;
        }
        let k = self.pulse_rng.random_range(0..free);
        if let Some(p) = self.pinned.iter_mut().filter(|p| !**p).nth(k) {
            *p = true;
            self.pinned_count += 1;
        }
    }

    fn sum_fraction(&self) -> f64 {
        self.domains.w.iter().zip(&self.s).map(|(w, s)| w * s).sum()
    }

    /// Lets `ms` pass: the fan cools the crystal toward ambient (exact
    /// first-order decay, so many short waits equal one long one).
    pub fn wait_ms(&mut self, ms: u64) {
        self.now_ms = self.now_ms.saturating_add(ms);
        let th = &self.params.thermal;
        let decay = (-(ms as f64) / (1000.0 * th.cooling_tau_s)).exp();
        self.temperature_c = th.ambient_c + (self.temperature_c - th.ambient_c) * decay;
    }

    /// One sensor reading in um: position plus thermal shift plus gaussian
    /// noise, quantised to the sensor resolution. Takes no time.
    pub fn measure(&mut self) -> f64 {
        let z: f64 = self.sensor_rng.sample(StandardNormal);
        let sensor = &self.params.sensor;
        let y = self.noise_free_reading_um() + sensor.noise_sd_um * z;
        (y / sensor.resolution_um).round() * sensor.resolution_um
    }

    /// Mechanical position in um (twin state only): no noise, no thermal shift.
    pub fn true_position_um(&self) -> f64 {
        self.params.stroke_um * self.fraction
    }

    /// What a perfect sensor would read: position plus thermal shift.
    pub fn noise_free_reading_um(&self) -> f64 {
        self.true_position_um() + self.thermal_shift_um()
    }

    /// Shift of the reading from thermal expansion (0 at ambient).
    pub fn thermal_shift_um(&self) -> f64 {
        self.params.thermal.shift_um_per_k * (self.temperature_c - self.params.thermal.ambient_c)
    }

    pub fn temperature_c(&self) -> f64 {
        self.temperature_c
    }

    pub fn pulses_fired(&self) -> u64 {
        self.pulses_fired
    }

    /// Number of domains frozen by ageing.
    pub fn pinned_domains(&self) -> usize {
        self.pinned_count
    }

    /// Stroke still movable: the weight of the unpinned domains times stroke.
    pub fn movable_stroke_um(&self) -> f64 {
        let free: f64 = self
            .domains
            .w
            .iter()
            .zip(&self.pinned)
            .filter(|(_, p)| !**p)
            .map(|(w, _)| w)
            .sum();
        self.params.stroke_um * free
    }
}

/// FNV-1a, 64 bit: tiny, stable across Rust versions (unlike `DefaultHasher`).
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests;

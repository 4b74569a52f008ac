//! Collection designs: the pulse voltages a rig fires to gather training data
//! for the surrogate, as a pure function of (design, seed, vmax).
//!
//! `uniform` is the paper's: independent voltages uniform in [-vmax, vmax).
//! Few of those land where the closed loop lives: a run of small pulses in
//! one direction that grow (the integral ramping) until one crosses the
//! threshold of the crystal's current state and moves it. `ramps` spends half
//! its pulses on such runs: segments alternate between a few uniform pulses
//! (which scatter the crystal's state, as the paper's data does) and a ramp,
//! pulses of one sign growing from a small amplitude by a fixed step, so
//! every ramp walks through the current state's dead zone up to its
//! threshold. It needs no reading of the position (it is open loop), so it is
//! the same stream on every rig and on every resumption from the same seed.
//!
//! `rests` is `uniform` with rests: after every 16 to 32 pulses, 2 or 3
//! iterations that fire nothing and only read the position (a 0 V entry of
//! the stream, a 0 V row of the dataset). A crystal does not move between
//! pulses, so what its reading does in a rest is the drift of heating and
//! cooling (PLANT.md), which the surrogate fits beside its network
//! (twintune-surrogate's drift.rs); uniform pulses alone cannot tell the
//! drift from a move. A rest costs an iteration of rig time like a pulse,
//! so the same sample count is the same rig time, about a tenth fewer
//! pulses.
//!
//! `ramps_rests` is `ramps` with the rests of `rests`: the ramps' threshold
//! crossings and the rests' drift in one collection (RESULTS.md, "A
//! Preisach memory": ramps rank controllers better around a tuned optimum,
//! but without rests no drift is fitted).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How a collection draws its pulses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollectDesign {
    /// Independent voltages uniform in [-vmax, vmax) (the paper's).
    #[default]
    Uniform,
    /// Uniform segments alternating with ramps of one sign growing from a
    /// small amplitude through the current state's threshold.
    Ramps,
    /// Uniform pulses with a rest (iterations that only read) of 2 or 3
    /// after every 16 to 32 pulses.
    Rests,
    /// `Ramps` with the rests of `Rests`.
    RampsRests,
}

impl CollectDesign {
    pub const NAMES: [&'static str; 4] = ["uniform", "ramps", "rests", "ramps_rests"];

    pub fn name(self) -> &'static str {
        match self {
            CollectDesign::Uniform => "uniform",
            CollectDesign::Ramps => "ramps",
            CollectDesign::Rests => "rests",
            CollectDesign::RampsRests => "ramps_rests",
        }
    }

    /// The pulse stream of this design; every voltage lies in [-vmax, vmax],
    /// and a 0 V entry (a rest) fires nothing.
    pub fn pulses(self, seed: u64, vmax_volts: f64) -> Pulses {
        Pulses {
            design: self,
            rng: ChaCha8Rng::seed_from_u64(seed),
            vmax: vmax_volts,
            ramp: None,
            uniform_left: 0,
            next_is_ramp: false,
            block_left: 0,
            rest_left: 0,
            // its own stream, so the pulses are the `ramps` stream's
            rests_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7e57_0000_0000_0001),
        }
    }
}

impl std::fmt::Display for CollectDesign {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown design name.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error(
    "unknown collection design {0:?}, expected \"uniform\", \"ramps\", \"rests\" or \"ramps_rests\""
)]
pub struct UnknownDesign(pub String);

impl std::str::FromStr for CollectDesign {
    type Err = UnknownDesign;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "uniform" => Ok(CollectDesign::Uniform),
            "ramps" => Ok(CollectDesign::Ramps),
            "rests" => Ok(CollectDesign::Rests),
            "ramps_rests" => Ok(CollectDesign::RampsRests),
            other => Err(UnknownDesign(other.to_string())),
        }
    }
}

/// A ramp under way: the sign, the next amplitude, the step and the pulses left.
#[derive(Clone, Debug)]
struct Ramp {
    sign: f64,
    amplitude: f64,
    step: f64,
    left: u32,
}

/// The endless pulse stream of a design (take as many as the collection wants).
#[derive(Clone, Debug)]
pub struct Pulses {
    design: CollectDesign,
    rng: ChaCha8Rng,
    vmax: f64,
    ramp: Option<Ramp>,
    uniform_left: u32,
    next_is_ramp: bool,
    /// `RampsRests`: pulses left before the next rest, and reads left in it.
    block_left: u32,
    rest_left: u32,
    rests_rng: ChaCha8Rng,
}

impl Iterator for Pulses {
    type Item = f64;

    fn next(&mut self) -> Option<f64> {
        let vmax = self.vmax;
        if self.design == CollectDesign::Uniform {
            // The stream `dataset collect` and the rig agent always drew.
            return Some(self.rng.random_range(-vmax..vmax));
        }
        if self.design == CollectDesign::Rests {
            // `uniform_left` counts the block's pulses, `ramp.left` its rest
            if let Some(r) = &mut self.ramp
                && r.left > 0
            {
                r.left -= 1;
                return Some(0.0);
            }
            if self.uniform_left == 0 {
                self.uniform_left = self.rng.random_range(16..=32);
            }
            self.uniform_left -= 1;
            let v = self.rng.random_range(-vmax..vmax);
            self.ramp = (self.uniform_left == 0).then(|| Ramp {
                sign: 0.0,
                amplitude: 0.0,
                step: 0.0,
                left: self.rng.random_range(2..=3),
            });
            return Some(v);
        }
        if self.design == CollectDesign::RampsRests {
            if self.rest_left > 0 {
                self.rest_left -= 1;
                return Some(0.0);
            }
            if self.block_left == 0 {
                self.block_left = self.rests_rng.random_range(16..=32);
            }
            self.block_left -= 1;
            if self.block_left == 0 {
                self.rest_left = self.rests_rng.random_range(2..=3);
            }
        }
        loop {
            if let Some(r) = &mut self.ramp {
                if r.left > 0 {
                    r.left -= 1;
                    let v = r.sign * r.amplitude.min(vmax);
                    r.amplitude += r.step;
                    return Some(v);
                }
                self.ramp = None;
            }
            if self.uniform_left > 0 {
                self.uniform_left -= 1;
                return Some(self.rng.random_range(-vmax..vmax));
            }
            if self.next_is_ramp {
                // From a tenth of vmax or less, by 1/40 to 1/10 of vmax a
                // pulse, 4 to 16 pulses: ramps end anywhere from a quarter
                // of vmax to all of it, so the thresholds of every state are
                // crossed by some of them.
                let sign = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                self.ramp = Some(Ramp {
                    sign,
                    amplitude: self.rng.random_range(0.0..0.1 * vmax),
                    step: self.rng.random_range(0.025 * vmax..0.1 * vmax),
                    left: self.rng.random_range(4..=16),
                });
            } else {
                // About as many uniform pulses as a ramp has, on average.
                self.uniform_left = self.rng.random_range(4..=16);
            }
            self.next_is_ramp = !self.next_is_ramp;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_is_the_stream_collections_always_drew() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let old: Vec<f64> = (0..50).map(|_| rng.random_range(-400.0..400.0)).collect();
        let new: Vec<f64> = CollectDesign::Uniform.pulses(9, 400.0).take(50).collect();
        assert_eq!(old, new);
    }

    #[test]
    fn every_design_is_deterministic_from_its_seed_and_within_vmax() {
        for design in [
            CollectDesign::Uniform,
            CollectDesign::Ramps,
            CollectDesign::Rests,
            CollectDesign::RampsRests,
        ] {
            let a: Vec<f64> = design.pulses(3, 250.0).take(5000).collect();
            let b: Vec<f64> = design.pulses(3, 250.0).take(5000).collect();
            let c: Vec<f64> = design.pulses(4, 250.0).take(5000).collect();
            assert_eq!(a, b, "{design}");
            assert_ne!(a, c, "{design}");
            assert!(
                a.iter().all(|v| v.is_finite() && v.abs() <= 250.0),
                "{design}: a pulse beyond vmax"
            );
        }
    }

    #[test]
    fn ramps_grow_in_one_direction_and_reach_small_amplitudes() {
        let v: Vec<f64> = CollectDesign::Ramps.pulses(1, 400.0).take(4000).collect();
        // Runs of at least 4 same-sign pulses, each larger than the last.
        let mut longest = 0;
        let mut run = 1;
        for w in v.windows(2) {
            if w[0].signum() == w[1].signum() && w[1].abs() > w[0].abs() {
                run += 1;
                longest = longest.max(run);
            } else {
                run = 1;
            }
        }
        assert!(longest >= 4, "longest growing run {longest}");
        // The point of the design: small steps from the last pulse, in its
        // direction (a pulse near the threshold the last one found), far
        // more often than uniform pulses give them (about 1 in 10).
        let near = |p: &[f64]| {
            p.windows(2)
                .filter(|w| w[0].signum() == w[1].signum() && (w[1] - w[0]).abs() < 40.0)
                .count() as f64
                / (p.len() - 1) as f64
        };
        let uniform: Vec<f64> = CollectDesign::Uniform.pulses(1, 400.0).take(4000).collect();
        assert!(near(&uniform) < 0.15, "{}", near(&uniform));
        assert!(near(&v) > 0.35, "{}", near(&v));
    }

    /// Every run of pulses (but the unfinished last one) is 16 to 32 long
    /// and every run of rests (0 V) 2 or 3.
    fn assert_blocks_of_16_to_32_and_rests_of_2_or_3(v: &[f64]) {
        let mut runs = Vec::new(); // (fired, pulses in the run)
        for &x in v {
            let fired = x != 0.0;
            match runs.last_mut() {
                Some((f, n)) if *f == fired => *n += 1,
                _ => runs.push((fired, 1)),
            }
        }
        for &(fired, n) in &runs[..runs.len() - 1] {
            if fired {
                assert!((16..=32).contains(&n), "a block of {n} pulses");
            } else {
                assert!((2..=3).contains(&n), "a rest of {n}");
            }
        }
    }

    #[test]
    fn ramps_rests_is_ramps_with_the_rests_of_rests() {
        let v: Vec<f64> = CollectDesign::RampsRests
            .pulses(5, 400.0)
            .take(4000)
            .collect();
        assert_blocks_of_16_to_32_and_rests_of_2_or_3(&v);
        // the pulses between the rests are a ramps stream: growing runs
        let fired: Vec<f64> = v.iter().copied().filter(|x| *x != 0.0).collect();
        let ramps: Vec<f64> = CollectDesign::Ramps
            .pulses(5, 400.0)
            .take(fired.len())
            .collect();
        assert_eq!(fired, ramps, "the same draws, rests aside");
    }

    #[test]
    fn rests_are_two_or_three_reads_after_16_to_32_pulses() {
        let v: Vec<f64> = CollectDesign::Rests.pulses(2, 400.0).take(4000).collect();
        assert_blocks_of_16_to_32_and_rests_of_2_or_3(&v);
        let rests = v.iter().filter(|x| **x == 0.0).count();
        assert!((200..=500).contains(&rests), "{rests} rests in 4000");
    }

    #[test]
    fn names_parse_and_unknown_ones_are_refused() {
        for n in CollectDesign::NAMES {
            assert_eq!(n.parse::<CollectDesign>().unwrap().name(), n);
        }
        let e = "sobol".parse::<CollectDesign>().unwrap_err();
        assert!(e.to_string().contains("\"sobol\""), "{e}");
    }
}

//! The burn surrogate of the FSMA actuator (paper, Fig. 5 and Table 1).
//!
//! Inputs per control iteration n: the pulse voltage V_n and the three previous
//! positions y_{n-1}, y_{n-2}, y_{n-3}; a dense branch (tanh) per input,
//! concatenated; an LSTM; a dense output of dim 1. The output is the position
//! increment y_n - y_{n-1} in normalised units (predicting y_n itself makes a
//! free run drift much faster: an error in the level is fed straight back).
//!
//! A gated model (`TrainConfig::gate`, format version 2) has a second head, the
//! logit of "this pulse moves the crystal at all", trained with a binary
//! cross-entropy beside the increment's MSE (which is then taken over the
//! rows that moved: a hurdle model). Where the logit is not positive the
//! model predicts no move. A crystal below the thresholds of its current
//! state either stays or jumps; a regression alone predicts a small move for
//! every pulse (an increment of 0.1 um is a few thousandths of its scale),
//! so the closed loop settled on the model while the crystal kept firing.
//! The gate is deterministic (the likelier outcome), so a candidate's run
//! needs no random stream and does not depend on its batch.
//!
//! A Preisach twin (`TrainConfig::twin`, format version 6) is the relay
//! operator of memory.rs alone, with the drift and the sensor: no network.
//! Its pulses below the thresholds of the current state move exactly
//! nothing, as the crystal's do, where a regression moves a little on every
//! pulse (RESULTS.md, "A Preisach twin").
//!
//! burn trains the network (`model.rs`, `training.rs`); inference runs on a
//! hand-written f32 path over the trained weights (`net.rs`), which the plant
//! and the evaluation share. The model file carries the configuration, the
//! normalisation, the weights and the training metrics, and its content hash is
//! the model id.

mod drift;
mod ensemble;
mod error;
mod eval;
mod file;
mod memory;
mod model;
mod net;
mod plant;
mod reading;
mod training;

pub use drift::{Drift, pulse_row_count};
pub use ensemble::{ENSEMBLE_MAGIC, MAX_MEMBERS, ModelSet};
pub use error::SurrogateError;
pub use eval::{EvalReport, evaluate, plot_validation};
pub use file::{FORMAT_VERSION, ModelFile, Normalisation, TrainingMetrics};
pub use memory::{RelayGrid, RelayMemory};
pub use net::NetShape;
pub use plant::SurrogatePlant;
pub use reading::ReadingNoise;
pub use training::{EpochReport, MAX_RELAYS, estimate_dead_zone_um, train, train_with_progress};

use serde::{Deserialize, Serialize};

/// Model size presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Small and stateful, for fast batched simulation (dense 16 per branch,
    /// LSTM 32, state carried across control iterations).
    Compact,
    /// The paper's sizes: dense 1000 per branch, bidirectional LSTM 200, run
    /// over a causal window of the last 8 steps.
    Paper,
}

impl Preset {
    pub fn shape(self) -> NetShape {
        match self {
            Preset::Compact => NetShape {
                dense: 16,
                hidden: 32,
                bidirectional: false,
                window: 0,
                gated: false,
                memory: false,
            },
            Preset::Paper => NetShape {
                dense: 1000,
                hidden: 200,
                bidirectional: true,
                window: 8,
                gated: false,
                memory: false,
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Preset::Compact => "compact",
            Preset::Paper => "paper",
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Preset {
    type Err = SurrogateError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "compact" => Ok(Preset::Compact),
            "paper" => Ok(Preset::Paper),
            other => Err(SurrogateError::Config {
                field: "preset",
                message: format!("unknown preset {other:?}, expected \"compact\" or \"paper\""),
            }),
        }
    }
}

/// What predicts a pulse's move.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Twin {
    /// The network of the preset (with the relay operator's move as its
    /// fifth input where `relays` asks for one).
    #[default]
    Network,
    /// The relay operator alone (memory.rs), its grid `relays` cells a
    /// direction ([`PREISACH_CELLS`] where `relays` is 0); the compact
    /// preset, no gate. No network is trained.
    Preisach,
}

/// The Preisach twin's grid where `TrainConfig::relays` leaves it at 0:
/// the size measured (RESULTS.md, "A Preisach twin").
pub const PREISACH_CELLS: usize = 16;

impl Twin {
    pub fn name(self) -> &'static str {
        match self {
            Twin::Network => "network",
            Twin::Preisach => "preisach",
        }
    }
}

impl std::fmt::Display for Twin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Twin {
    type Err = SurrogateError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "network" => Ok(Twin::Network),
            "preisach" => Ok(Twin::Preisach),
            other => Err(SurrogateError::Config {
                field: "twin",
                message: format!("unknown twin {other:?}, expected \"network\" or \"preisach\""),
            }),
        }
    }
}

/// Training configuration. `Default` gives the documented defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Default `Compact`.
    pub preset: Preset,
    /// Maximum epochs (early stopping may end sooner). Default 150.
    pub epochs: usize,
    /// Compact: parallel streams of truncated BPTT; paper: windows per batch.
    /// Default 16.
    pub batch_size: usize,
    /// Compact: steps per truncated-BPTT chunk (the state carries across
    /// chunks, as it does across control iterations). Ignored by the paper
    /// preset, whose window is fixed by the preset. Default 32.
    pub seq_len: usize,
    /// RMSprop learning rate. Default 2e-3.
    pub learning_rate: f64,
    /// Seeds weight init and batch order. Default 0.
    pub seed: u64,
    /// Trailing fraction of the data held out for validation. Default 0.1.
    pub validation_fraction: f64,
    /// Epochs without validation improvement before stopping. Default 20.
    pub patience: usize,
    /// Train the move gate (a second head: does this pulse move the crystal
    /// at all?) beside the increment. Default false: the gate brings the
    /// model's closed loop nearer the crystal's around a tuned controller,
    /// but the whole procedure delivered a dearer controller with it
    /// (RESULTS.md, "A twin with a dead zone"). The compact preset only: the
    /// paper preset stays the paper's network, for the paper's comparison.
    #[serde(default)]
    pub gate: bool,
    /// The gate's threshold: a training row whose |y_n - y_{n-1}| is below it
    /// counts as a pulse that moved nothing. None (the default): twice the
    /// reading noise of a still step, estimated from the data
    /// ([`estimate_dead_zone_um`]).
    #[serde(default)]
    pub dead_zone_um: Option<f64>,
    /// Thresholds per direction of the Preisach relay operator whose move is
    /// the network's fifth input (memory.rs); 0 for none, the default: on
    /// five crystals it brought the model's dead zone and events nearer the
    /// crystal's but its free-run error up on three (RESULTS.md, "A
    /// Preisach memory"). 16 is the size measured. The compact preset only,
    /// and not with the gate. A configuration stored before it reads 0.
    #[serde(default)]
    pub relays: usize,
    /// Give the model the sensor the data shows (reading.rs): the drift
    /// fit's noise and the readings' resolution on every reading. Default
    /// false: it brought the model's closed loop nearer the crystal's, but
    /// through `tune` the delivered controllers cost more (RESULTS.md, "The
    /// sensor on the model"). A configuration stored before it reads false.
    #[serde(default)]
    pub sensor: bool,
    /// What predicts a pulse's move: the network (the default) or the
    /// Preisach operator alone. A configuration stored before it reads
    /// the network.
    #[serde(default)]
    pub twin: Twin,
}

impl TrainConfig {
    /// The relay grid this configuration fits: `relays`, or the Preisach
    /// twin's own size where that is 0.
    pub fn relay_cells(&self) -> usize {
        match (self.twin, self.relays) {
            (Twin::Preisach, 0) => PREISACH_CELLS,
            (_, n) => n,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            preset: Preset::Compact,
            epochs: 150,
            batch_size: 16,
            seq_len: 32,
            learning_rate: 2e-3,
            seed: 0,
            validation_fraction: 0.1,
            patience: 20,
            gate: false,
            dead_zone_um: None,
            relays: 0,
            sensor: false,
            twin: Twin::Network,
        }
    }
}

/// A small hysteretic toy actuator (a Preisach-like ensemble of hysterons) for
/// tests and the benchmark until, and beside, the simulated crystal.
#[doc(hidden)]
pub mod toy {
    use rand::{Rng, SeedableRng};
    use twintune_control::{Dataset, Sample};

    pub struct ToyActuator {
        a: Vec<f64>,
        b: Vec<f64>,
        s: Vec<f64>,
        stroke: f64,
    }

    impl ToyActuator {
        pub fn new(seed: u64) -> ToyActuator {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = 40;
            let a = (0..n).map(|_| rng.random_range(60.0..300.0)).collect();
            let b = (0..n).map(|_| rng.random_range(90.0..380.0)).collect();
            ToyActuator {
                a,
                b,
                s: vec![0.5; n],
                stroke: 150.0,
            }
        }

        /// Fires a pulse and returns the position after it (um).
        pub fn fire(&mut self, v: f64) -> f64 {
            for i in 0..self.s.len() {
                if v > self.a[i] {
                    self.s[i] += (1.0 - self.s[i]) * (1.0 - (-(v - self.a[i]) / 80.0).exp());
                } else if -v > self.b[i] {
                    self.s[i] *= (-(-v - self.b[i]) / 110.0).exp();
                }
            }
            self.position()
        }

        /// The position now (um).
        pub fn position(&self) -> f64 {
            self.stroke * self.s.iter().sum::<f64>() / self.s.len() as f64
        }
    }

    /// `n` random pulses in (-400, 400) V, one row each.
    pub fn dataset(n: usize, seed: u64) -> Dataset {
        let mut toy = ToyActuator::new(seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let samples = (0..n)
            .map(|i| {
                let v = rng.random_range(-400.0..400.0);
                Sample {
                    voltage_v: v,
                    position_um: toy.fire(v),
                    t_ms: 3000 * (i as u64 + 1),
                }
            })
            .collect();
        Dataset { samples }
    }

    /// As [`dataset`], every fourth row a rest (no pulse), each reading
    /// with a Gaussian noise of `noise_um` rounded to 0.05 um: a sensor
    /// training can measure.
    pub fn dataset_with_rests(n: usize, seed: u64, noise_um: f64) -> Dataset {
        let mut toy = ToyActuator::new(seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut y = toy.position();
        let samples = (0..n)
            .map(|i| {
                let v = if i % 4 == 3 {
                    0.0
                } else {
                    rng.random_range(-400.0..400.0)
                };
                if v != 0.0 {
                    y = toy.fire(v);
                }
                let z = crate::reading::standard_normal(seed, i as u64);
                Sample {
                    voltage_v: v,
                    position_um: ((y + noise_um * z) / 0.05).round() * 0.05,
                    t_ms: 3000 * (i as u64 + 1),
                }
            })
            .collect();
        Dataset { samples }
    }
}

#[cfg(test)]
mod tests;

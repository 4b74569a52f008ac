//! The self-describing model file:
//! `MAGIC (8) | format version u32 LE | header length u64 LE | JSON header |
//! weights (f32 LE, the tensors listed in the header) | SHA-256 of all before (32)`.
//! The hex SHA-256 is the model id, so two identical models share an id and a
//! flipped bit anywhere is caught on load.

use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::drift::Drift;
use crate::memory::RelayGrid;
use crate::net::{N_INPUTS, NetShape, NetWeights};
use crate::reading::ReadingNoise;
use crate::{Preset, SurrogateError, TrainConfig, Twin};

pub const MAGIC: &[u8; 8] = b"TWTSURRO";
/// Version 2 added the move gate (`NetShape::gated`, the `gate_w` and
/// `gate_b` tensors, `Normalisation::dead_zone_um`); version 1 files still
/// load, as ungated models. Version 3 added the reading's drift
/// (`Normalisation::drift`); files before it load without one. Version 4
/// added the relay memory (`NetShape::memory`, `Normalisation::relays`);
/// files before it load without one. Version 5 added the sensor
/// (`Normalisation::reading`); files before it read exactly. Version 6
/// added the Preisach twin (`TrainConfig::twin`, then `relays` is its grid
/// and the weights are unused); files before it load as networks.
pub const FORMAT_VERSION: u32 = 6;
/// The oldest format version this build reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;
const HASH_LEN: usize = 32;

/// Affine normalisation of inputs and output; travels with the model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub v_mean: f64,
    pub v_std: f64,
    pub y_mean: f64,
    pub y_std: f64,
    /// Of the increment y_n - y_{n-1}, the network's output.
    pub dy_mean: f64,
    pub dy_std: f64,
    /// The training data's first position: the plant's position before its
    /// first iteration.
    pub y_initial: f64,
    /// Gated models: a step smaller than this (um) was labelled "moved
    /// nothing" in training; 0 for ungated models (and files before version 2).
    #[serde(default)]
    pub dead_zone_um: f64,
    /// The reading's drift between pulses, beside the network (none in
    /// files before version 3, and where the data showed none).
    #[serde(default)]
    pub drift: Drift,
    /// The Preisach operator whose move under the pulse is the network's
    /// fifth input (memory.rs); none in files before version 4 and for
    /// models trained without one.
    #[serde(default)]
    pub relays: Option<RelayGrid>,
    /// The sensor on the model's readings (reading.rs); none in files
    /// before version 5, for data without idle rows and for models trained
    /// without it.
    #[serde(default)]
    pub reading: Option<ReadingNoise>,
}

impl Normalisation {
    /// Normalised inputs of one step; `relay_um` is the relay operator's
    /// move under the pulse (`RelayGrid::step`), ignored by a model without
    /// one.
    #[inline]
    pub fn inputs(&self, v: f64, y1: f64, y2: f64, y3: f64, relay_um: f64) -> [f32; N_INPUTS] {
        let ny = |y: f64| ((y - self.y_mean) / self.y_std) as f32;
        [
            ((v - self.v_mean) / self.v_std) as f32,
            ny(y1),
            ny(y2),
            ny(y3),
            self.relays
                .as_ref()
                .map_or(0.0, |g| (relay_um / g.scale_um) as f32),
        ]
    }

    /// Position after a step from the previous position and the network output.
    #[inline]
    pub fn position(&self, y_prev: f64, out: f32) -> f64 {
        y_prev + self.dy_mean + out as f64 * self.dy_std
    }

    pub fn target(&self, y: f64, y_prev: f64) -> f32 {
        ((y - y_prev - self.dy_mean) / self.dy_std) as f32
    }
}

/// What training measured, stored in the model file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingMetrics {
    pub epochs_run: usize,
    pub best_epoch: usize,
    /// MSE and MAE of the normalised increment.
    pub train_loss: f64,
    pub train_mae: f64,
    pub valid_loss: f64,
    pub valid_mae: f64,
    pub train_samples: usize,
    pub valid_samples: usize,
    pub seconds: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Header {
    format_version: u32,
    preset: Preset,
    shape: NetShape,
    train_config: TrainConfig,
    normalisation: Normalisation,
    metrics: TrainingMetrics,
    /// (name, number of f32) of each weight tensor in payload order.
    tensors: Vec<(String, usize)>,
}

/// The file's bytes: the module's layout, the hash last.
fn layout(version: u32, header_json: &[u8], weights: &NetWeights) -> Vec<u8> {
    let mut bytes = Vec::new();
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&version.to_le_bytes());
    bytes.extend_from_slice(&(header_json.len() as u64).to_le_bytes());
    bytes.extend_from_slice(header_json);
    for (_, t) in weights.tensors() {
        for x in t {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
    }
    let hash = Sha256::digest(&bytes);
    bytes.extend_from_slice(&hash);
    bytes
}

#[derive(Clone, Debug)]
pub struct ModelFile {
    header: Header,
    weights: NetWeights,
    bytes: Vec<u8>,
    id: String,
}

impl ModelFile {
    pub(crate) fn new(
        preset: Preset,
        train_config: TrainConfig,
        normalisation: Normalisation,
        metrics: TrainingMetrics,
        weights: NetWeights,
    ) -> ModelFile {
        let tensors = weights
            .tensors()
            .iter()
            .map(|(n, t)| (n.to_string(), t.len()))
            .collect();
        let header = Header {
            format_version: FORMAT_VERSION,
            preset,
            shape: weights.shape,
            train_config,
            normalisation,
            metrics,
            tensors,
        };
        let json = serde_json::to_vec(&header).expect("header serialises");
        let bytes = layout(FORMAT_VERSION, &json, &weights);
        let id = hex::encode(&bytes[bytes.len() - HASH_LEN..]);
        ModelFile {
            header,
            weights,
            bytes,
            id,
        }
    }

    /// The model id: hex SHA-256 of the file contents.
    pub fn id(&self) -> &str {
        &self.id
    }
    pub fn to_bytes(&self) -> Vec<u8> {
        self.bytes.clone()
    }
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }
    pub fn metrics(&self) -> &TrainingMetrics {
        &self.header.metrics
    }
    pub fn preset(&self) -> Preset {
        self.header.preset
    }
    pub fn shape(&self) -> NetShape {
        self.header.shape
    }
    pub fn train_config(&self) -> &TrainConfig {
        &self.header.train_config
    }
    pub fn normalisation(&self) -> &Normalisation {
        &self.header.normalisation
    }
    pub(crate) fn weights(&self) -> &NetWeights {
        &self.weights
    }

    /// Parses and checks a model file; `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str) -> Result<Self, SurrogateError> {
        let truncated = |what, needed| SurrogateError::Truncated {
            origin: origin.to_string(),
            what,
            needed,
            got: bytes.len(),
        };
        let fixed = MAGIC.len() + 4 + 8;
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            if bytes.len() < MAGIC.len() && MAGIC.starts_with(bytes) {
                return Err(truncated("the magic", MAGIC.len()));
            }
            return Err(SurrogateError::NotAModel {
                origin: origin.to_string(),
            });
        }
        if bytes.len() < fixed {
            return Err(truncated("the fixed preamble", fixed));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
            return Err(SurrogateError::Version {
                origin: origin.to_string(),
                found: version,
                expected: FORMAT_VERSION,
            });
        }
        let header_len = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
        let header_end = (fixed as u64).saturating_add(header_len);
        if header_end.saturating_add(HASH_LEN as u64) > bytes.len() as u64 {
            return Err(truncated(
                "the header",
                header_end.saturating_add(32) as usize,
            ));
        }
        let header_end = header_end as usize;
        // Check the hash before trusting anything the header says.
        let body = &bytes[..bytes.len() - HASH_LEN];
        let stored = hex::encode(&bytes[bytes.len() - HASH_LEN..]);
        let found = hex::encode(Sha256::digest(body));
        let header: Option<Header> = serde_json::from_slice(&bytes[fixed..header_end]).ok();
        if let Some(h) = &header {
            let payload: usize = h.tensors.iter().map(|(_, n)| n * 4).sum();
            let needed = header_end + payload + HASH_LEN;
            if needed > bytes.len() {
                return Err(truncated("the weights", needed));
            }
        }
        if stored != found {
            return Err(SurrogateError::Corrupted {
                origin: origin.to_string(),
                stored,
                found,
            });
        }
        let header = header.ok_or_else(|| SurrogateError::Header {
            origin: origin.to_string(),
            message: "header is not valid json".to_string(),
        })?;
        let bad = |message: String| SurrogateError::Header {
            origin: origin.to_string(),
            message,
        };
        let expected = NetWeights::expected_lengths(&header.shape);
        let listed: Vec<usize> = header.tensors.iter().map(|(_, n)| *n).collect();
        if listed != expected {
            return Err(bad(format!(
                "tensor lengths {listed:?} do not fit shape {:?} (expected {expected:?})",
                header.shape
            )));
        }
        let payload = &bytes[header_end..bytes.len() - HASH_LEN];
        if payload.len() != expected.iter().sum::<usize>() * 4 {
            return Err(bad(format!(
                "weights payload is {} bytes, header lists {}",
                payload.len(),
                expected.iter().sum::<usize>() * 4
            )));
        }
        let flat: Vec<f32> = payload
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
            return Err(bad(format!("weight {i} is not finite")));
        }
        let n = &header.normalisation;
        for (name, v) in [("v_std", n.v_std), ("y_std", n.y_std), ("dy_std", n.dy_std)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(format!(
                    "normalisation {name} must be positive, got {v}"
                )));
            }
        }
        match (header.shape.memory, &n.relays) {
            (false, None) => {}
            (true, Some(g)) => g.validate().map_err(bad)?,
            (memory, _) => {
                return Err(bad(format!(
                    "shape memory {memory} does not match normalisation relays {:?}",
                    n.relays
                )));
            }
        }
        if header.train_config.twin == Twin::Preisach && n.relays.is_none() {
            return Err(bad("twin \"preisach\" has no relay grid".into()));
        }
        let weights = NetWeights::from_flat(header.shape, &flat);
        Ok(ModelFile {
            header,
            weights,
            bytes: bytes.to_vec(),
            id: found,
        })
    }

    /// Writes through a temporary file and a rename.
    pub fn save(&self, path: &Path) -> Result<(), SurrogateError> {
        twintune_control::write_atomic(path, &self.bytes).map_err(|source| SurrogateError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    pub fn load(path: &Path) -> Result<Self, SurrogateError> {
        let bytes = std::fs::read(path).map_err(|source| SurrogateError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::net::tests_support::random_weights;

    pub(crate) fn tiny_model() -> ModelFile {
        model_of(NetShape {
            dense: 2,
            hidden: 3,
            bidirectional: false,
            window: 0,
            gated: false,
            memory: false,
        })
    }

    /// A model of `shape` with random weights.
    pub(crate) fn model_of(shape: NetShape) -> ModelFile {
        model_of_seeded(shape, 1)
    }

    /// The tiny model reading through a sensor of the default crystal's
    /// size.
    pub(crate) fn tiny_model_with_sensor() -> ModelFile {
        let m = tiny_model();
        let norm = Normalisation {
            reading: Some(ReadingNoise {
                noise_sd_um: 0.06,
                resolution_um: Some(0.05),
            }),
            ..m.normalisation().clone()
        };
        ModelFile::new(
            m.preset(),
            TrainConfig {
                sensor: true,
                ..m.train_config().clone()
            },
            norm,
            m.metrics().clone(),
            m.weights().clone(),
        )
    }

    /// The tiny model with the weights of `seed`.
    pub(crate) fn tiny_model_seeded(seed: u64) -> ModelFile {
        model_of_seeded(tiny_model().shape(), seed)
    }

    fn model_of_seeded(shape: NetShape, seed: u64) -> ModelFile {
        let preset = if shape.window > 0 {
            Preset::Paper
        } else {
            Preset::Compact
        };
        let norm = Normalisation {
            v_mean: 0.0,
            v_std: 200.0,
            y_mean: 50.0,
            y_std: 20.0,
            dy_mean: 0.0,
            dy_std: 2.0,
            y_initial: 42.0,
            dead_zone_um: if shape.gated { 0.1 } else { 0.0 },
            drift: Drift {
                um_per_v2: -4e-6,
                decay: 0.85,
                idle_rows: 40,
                noise_um: 0.06,
            },
            relays: None,
            reading: None,
        };
        ModelFile::new(
            preset,
            TrainConfig::default(),
            norm,
            TrainingMetrics::default(),
            random_weights(shape, seed),
        )
    }

    #[test]
    fn save_and_load_round_trip_keeps_id_and_weights() {
        let m = tiny_model();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.twsm");
        m.save(&path).unwrap();
        let back = ModelFile::load(&path).unwrap();
        assert_eq!(back.id(), m.id());
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.normalisation(), m.normalisation());
        assert_eq!(back.id().len(), 64);
    }

    #[test]
    fn missing_file_error_names_the_path() {
        let err = ModelFile::load(Path::new("/nonexistent/dir/m.twsm"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/dir/m.twsm"), "{err}");
    }

    #[test]
    fn truncated_file_is_refused_as_truncated() {
        let b = tiny_model().to_bytes();
        for cut in [4, 15, 40, b.len() - 10] {
            let err = ModelFile::from_bytes(&b[..cut], "m.twsm").unwrap_err();
            assert!(
                matches!(
                    err,
                    SurrogateError::Truncated { .. } | SurrogateError::Corrupted { .. }
                ),
                "cut {cut}: {err}"
            );
            assert!(err.to_string().contains("m.twsm"));
        }
        let err = ModelFile::from_bytes(&b[..b.len() - 40], "m.twsm").unwrap_err();
        assert!(matches!(err, SurrogateError::Truncated { .. }), "{err}");
    }

    #[test]
    fn flipped_byte_is_refused_as_corrupted() {
        let mut b = tiny_model().to_bytes();
        let at = b.len() - 40;
        b[at] ^= 0x40;
        let err = ModelFile::from_bytes(&b, "m.twsm").unwrap_err();
        assert!(matches!(err, SurrogateError::Corrupted { .. }), "{err}");
        assert!(err.to_string().contains("m.twsm"));
    }

    #[test]
    fn other_format_version_is_refused_naming_both_versions() {
        let mut b = tiny_model().to_bytes();
        b[8..12].copy_from_slice(&7u32.to_le_bytes());
        let err = ModelFile::from_bytes(&b, "old.twsm")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("old.twsm") && err.contains("version 7"),
            "{err}"
        );
    }

    /// A version 1 file as that build wrote it: no gate fields anywhere.
    fn version_1_bytes(m: &ModelFile) -> Vec<u8> {
        older_bytes(
            m,
            1,
            &[
                ("shape", "gated"),
                ("train_config", "gate"),
                ("train_config", "dead_zone_um"),
                ("normalisation", "dead_zone_um"),
                ("shape", "memory"),
                ("train_config", "relays"),
                ("normalisation", "relays"),
                ("train_config", "sensor"),
                ("normalisation", "reading"),
                ("train_config", "twin"),
            ],
        )
    }

    /// `m` as a file of format `version`, its header without `keys`
    /// (object, key): the fields that version did not have.
    fn older_bytes(m: &ModelFile, version: u32, keys: &[(&str, &str)]) -> Vec<u8> {
        let mut header = serde_json::to_value(&m.header).unwrap();
        header["format_version"] = version.into();
        for (obj, key) in keys {
            header[obj].as_object_mut().unwrap().remove(*key).unwrap();
        }
        layout(version, &serde_json::to_vec(&header).unwrap(), &m.weights)
    }

    #[test]
    fn a_version_1_file_loads_as_an_ungated_model_with_its_own_id() {
        let m = tiny_model();
        let old = version_1_bytes(&m);
        let back = ModelFile::from_bytes(&old, "v1.twsm").unwrap();
        assert!(!back.shape().gated && !back.train_config().gate);
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.normalisation().dead_zone_um, 0.0);
        assert_eq!(
            back.to_bytes(),
            old,
            "kept byte for byte: the id is its hash"
        );
        assert_ne!(back.id(), m.id());
    }

    #[test]
    fn a_version_2_file_loads_without_a_drift() {
        let m = tiny_model();
        let old = older_bytes(&m, 2, &[("normalisation", "drift")]);
        let back = ModelFile::from_bytes(&old, "v2.twsm").unwrap();
        assert!(back.normalisation().drift.is_none());
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.to_bytes(), old, "kept byte for byte");
    }

    #[test]
    fn a_version_4_file_loads_reading_exactly() {
        let m = tiny_model_with_sensor();
        let old = older_bytes(
            &m,
            4,
            &[("normalisation", "reading"), ("train_config", "sensor")],
        );
        let back = ModelFile::from_bytes(&old, "v4.twsm").unwrap();
        assert_eq!(back.normalisation().reading, None);
        assert!(
            !back.train_config().sensor,
            "a stored configuration reads the default"
        );
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.to_bytes(), old, "kept byte for byte");
        // and the new file keeps its sensor through a save and load
        let again = ModelFile::from_bytes(&m.to_bytes(), "v5.twsm").unwrap();
        assert_eq!(again.normalisation().reading, m.normalisation().reading);
    }

    #[test]
    fn a_version_5_file_loads_as_a_network_and_a_twin_without_its_operator_is_refused() {
        let m = tiny_model_with_sensor();
        let old = older_bytes(&m, 5, &[("train_config", "twin")]);
        let back = ModelFile::from_bytes(&old, "v5.twsm").unwrap();
        assert_eq!(back.train_config().twin, Twin::Network);
        assert_eq!(back.to_bytes(), old, "kept byte for byte");
        // a Preisach twin's file must carry the operator it runs on
        let mut header = serde_json::to_value(&m.header).unwrap();
        header["train_config"]["twin"] = "preisach".into();
        let bytes = layout(
            FORMAT_VERSION,
            &serde_json::to_vec(&header).unwrap(),
            &m.weights,
        );
        let e = ModelFile::from_bytes(&bytes, "p.twsm")
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.twsm") && e.contains("relay grid"), "{e}");
    }

    /// A version 3 file as that build wrote it: no relay grid anywhere.
    #[test]
    fn a_version_3_file_loads_without_a_relay_grid() {
        let m = tiny_model();
        let old = older_bytes(
            &m,
            3,
            &[
                ("shape", "memory"),
                ("train_config", "relays"),
                ("normalisation", "relays"),
            ],
        );
        let back = ModelFile::from_bytes(&old, "v3.twsm").unwrap();
        assert!(!back.shape().memory && back.normalisation().relays.is_none());
        assert_eq!(
            back.train_config().relays,
            0,
            "stored before the grid: none"
        );
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.to_bytes(), old, "kept byte for byte");
    }

    #[test]
    fn a_shape_with_memory_but_no_relay_grid_is_refused() {
        let m = tiny_model();
        let mut header = serde_json::to_value(&m.header).unwrap();
        header["shape"]["memory"] = true.into();
        // the branch weights of a fifth input, so only the grid is missing
        let shape: NetShape = serde_json::from_value(header["shape"].clone()).unwrap();
        let lens = NetWeights::expected_lengths(&shape);
        header["tensors"] = serde_json::to_value(
            m.weights
                .tensors()
                .iter()
                .zip(&lens)
                .map(|((n, _), l)| (n.to_string(), *l))
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let flat: Vec<f32> = vec![0.1; lens.iter().sum()];
        let w = NetWeights::from_flat(shape, &flat);
        let bytes = layout(FORMAT_VERSION, &serde_json::to_vec(&header).unwrap(), &w);
        let err = ModelFile::from_bytes(&bytes, "odd.twsm")
            .unwrap_err()
            .to_string();
        assert!(err.contains("odd.twsm") && err.contains("relays"), "{err}");
    }

    #[test]
    fn a_gated_model_round_trips_with_its_gate() {
        let m = model_of(NetShape {
            dense: 2,
            hidden: 3,
            bidirectional: false,
            window: 0,
            gated: true,
            memory: false,
        });
        let back = ModelFile::from_bytes(&m.to_bytes(), "g.twsm").unwrap();
        assert!(back.shape().gated);
        assert_eq!(back.weights().gate_w.len(), 3);
        assert_eq!(back.weights(), m.weights());
        assert_eq!(back.normalisation().dead_zone_um, 0.1);
    }

    #[test]
    fn other_file_is_not_a_model() {
        let err = ModelFile::from_bytes(b"voltage_v,position_um,t_ms\n", "d.csv").unwrap_err();
        assert!(matches!(err, SurrogateError::NotAModel { .. }), "{err}");
    }
}

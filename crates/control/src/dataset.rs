//! Measured actuator data (the paper's training data): one row per control
//! iteration, `voltage_v,position_um,t_ms`, the pulse fired and the position
//! measured after it settled. A 0 V row fired nothing (a collection's rest,
//! a trial's idle iteration): the surrogate fits the reading's drift there
//! and its network skips it.

use std::io::{Read, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

pub const DATASET_HEADER: [&str; 3] = ["voltage_v", "position_um", "t_ms"];

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub voltage_v: f64,
    pub position_um: f64,
    pub t_ms: u64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    pub samples: Vec<Sample>,
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{origin}: {source}")]
    Io {
        origin: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: wrong header {found:?}, expected {expected}")]
    Header {
        origin: String,
        found: Vec<String>,
        expected: String,
    },
    #[error("{origin} line {line}: {message}")]
    Row {
        origin: String,
        line: u64,
        message: String,
    },
    #[error("{origin}: no samples")]
    Empty { origin: String },
}

/// Largest |voltage| accepted in a dataset: the paper's (-400, 400) V range
/// with head-room for capacitor jitter; anything beyond is a corrupt file.
pub const MAX_DATASET_VOLTS: f64 = 1000.0;

impl Dataset {
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Reads and checks a dataset; `origin` names the source in errors.
    pub fn from_reader<R: Read>(reader: R, origin: &str) -> Result<Dataset, DatasetError> {
        let mut rdr = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .from_reader(reader);
        let header = rdr.headers().map_err(|e| DatasetError::Row {
            origin: origin.to_string(),
            line: 1,
            message: e.to_string(),
        })?;
        let found: Vec<String> = header.iter().map(str::to_string).collect();
        if found != DATASET_HEADER {
            return Err(DatasetError::Header {
                origin: origin.to_string(),
                found,
                expected: DATASET_HEADER.join(","),
            });
        }
        let mut samples = Vec::new();
        for (i, rec) in rdr.records().enumerate() {
            let line = i as u64 + 2;
            let row_err = |message: String| DatasetError::Row {
                origin: origin.to_string(),
                line,
                message,
            };
            let rec = rec.map_err(|e| row_err(e.to_string()))?;
            if rec.len() != 3 {
                return Err(row_err(format!("expected 3 fields, got {}", rec.len())));
            }
            let num = |idx: usize| -> Result<f64, DatasetError> {
                let field = DATASET_HEADER[idx];
                let v: f64 = rec[idx]
                    .parse()
                    .map_err(|_| row_err(format!("{field} is not a number: {:?}", &rec[idx])))?;
                if !v.is_finite() {
                    return Err(row_err(format!("{field} is not finite: {v}")));
                }
                Ok(v)
            };
            let voltage_v = num(0)?;
            if voltage_v.abs() > MAX_DATASET_VOLTS {
                return Err(row_err(format!(
                    "voltage_v {voltage_v} outside +-{MAX_DATASET_VOLTS} V"
                )));
            }
            let position_um = num(1)?;
            let t_ms: u64 = rec[2].parse().map_err(|_| {
                row_err(format!("t_ms is not a non-negative integer: {:?}", &rec[2]))
            })?;
            samples.push(Sample {
                voltage_v,
                position_um,
                t_ms,
            });
        }
        if samples.is_empty() {
            return Err(DatasetError::Empty {
                origin: origin.to_string(),
            });
        }
        Ok(Dataset { samples })
    }

    pub fn read_csv(path: &Path) -> Result<Dataset, DatasetError> {
        let origin = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|source| DatasetError::Io {
            origin: origin.clone(),
            source,
        })?;
        Self::from_reader(std::io::BufReader::new(file), &origin)
    }

    pub fn to_csv_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.samples.len() * 24 + 32);
        writeln!(out, "{}", DATASET_HEADER.join(",")).expect("write to vec");
        for s in &self.samples {
            writeln!(out, "{},{},{}", s.voltage_v, s.position_um, s.t_ms).expect("write to vec");
        }
        out
    }

    /// Writes through a temporary file and a rename, so a crash never leaves
    /// a half-written dataset under the final name.
    pub fn write_csv(&self, path: &Path) -> Result<(), DatasetError> {
        crate::write_atomic(path, &self.to_csv_bytes()).map_err(|source| DatasetError::Io {
            origin: path.display().to_string(),
            source,
        })
    }

    /// Observed (min, max) position, the range Table 1 normalises by.
    pub fn position_range(&self) -> (f64, f64) {
        self.samples
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                (lo.min(s.position_um), hi.max(s.position_um))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Dataset, DatasetError> {
        Dataset::from_reader(text.as_bytes(), "test.csv")
    }

    #[test]
    fn round_trips_through_csv() {
        let d = Dataset {
            samples: vec![
                Sample {
                    voltage_v: 120.5,
                    position_um: 3.25,
                    t_ms: 3000,
                },
                Sample {
                    voltage_v: -300.0,
                    position_um: 1.0,
                    t_ms: 6000,
                },
            ],
        };
        let back = parse(std::str::from_utf8(&d.to_csv_bytes()).unwrap()).unwrap();
        assert_eq!(back, d);
    }

    #[test]
    fn wrong_header_is_refused() {
        let err = parse("volts,pos,t\n1,2,3\n").unwrap_err().to_string();
        assert!(err.contains("test.csv") && err.contains("header"), "{err}");
    }

    #[test]
    fn nan_and_out_of_range_voltage_name_the_line() {
        let err = parse("voltage_v,position_um,t_ms\n1,2,3\nNaN,2,6\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("line 3") && err.contains("voltage_v"), "{err}");
        let err = parse("voltage_v,position_um,t_ms\n5000,2,3\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("line 2") && err.contains("outside"), "{err}");
    }
}

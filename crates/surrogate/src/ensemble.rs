//! A model or an ensemble of them, as one file and one id.
//!
//! An ensemble is K model files trained on the same data with seeds
//! `seed..seed + K`. Scored by the mean over its members, a candidate no
//! longer profits from one network's own error: at one model's optimum its
//! own model predicts a third to a half fewer firings than the crystal
//! makes, the other seeds' models about as many (RESULTS.md, "The curse is
//! each model's own").
//!
//! The ensemble file:
//! `ENSEMBLE_MAGIC (8) | version u32 LE | members u32 LE |
//! (length u64 LE | model file)* | SHA-256 of all before (32)`; the hex
//! SHA-256 is its id. A lone model file reads as an ensemble of one whose
//! bytes and id are the model's own, so everything that takes a model file
//! takes an ensemble and nothing stored before changes.

use std::path::Path;
use std::sync::Arc;

use sha2::{Digest, Sha256};

use crate::{ModelFile, SurrogateError};

pub const ENSEMBLE_MAGIC: &[u8; 8] = b"TWTENSMB";
const ENSEMBLE_VERSION: u32 = 1;
/// Members an ensemble may hold: each one is a closed loop per candidate
/// and scenario.
pub const MAX_MEMBERS: usize = 16;
const HASH_LEN: usize = 32;

/// One model file or several, scored together.
#[derive(Clone, Debug)]
pub struct ModelSet {
    members: Vec<Arc<ModelFile>>,
    bytes: Vec<u8>,
    id: String,
}

impl ModelSet {
    /// A lone model: its bytes and id are the model's.
    pub fn single(model: ModelFile) -> ModelSet {
        ModelSet {
            bytes: model.to_bytes(),
            id: model.id().to_string(),
            members: vec![Arc::new(model)],
        }
    }

    /// The ensemble of `members` (one member: the model itself).
    pub fn ensemble(members: Vec<ModelFile>) -> Result<ModelSet, SurrogateError> {
        check_count(members.len(), "ensemble")?;
        if members.len() == 1 {
            return Ok(ModelSet::single(members.into_iter().next().expect("one")));
        }
        let mut bytes = Vec::new();
        bytes.extend_from_slice(ENSEMBLE_MAGIC);
        bytes.extend_from_slice(&ENSEMBLE_VERSION.to_le_bytes());
        bytes.extend_from_slice(&(members.len() as u32).to_le_bytes());
        for m in &members {
            bytes.extend_from_slice(&(m.as_bytes().len() as u64).to_le_bytes());
            bytes.extend_from_slice(m.as_bytes());
        }
        let hash = Sha256::digest(&bytes);
        bytes.extend_from_slice(&hash);
        Ok(ModelSet {
            id: hex::encode(hash),
            bytes,
            members: members.into_iter().map(Arc::new).collect(),
        })
    }

    /// Parses a model file or an ensemble file; `origin` names it in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str) -> Result<ModelSet, SurrogateError> {
        if !bytes.starts_with(ENSEMBLE_MAGIC) {
            return ModelFile::from_bytes(bytes, origin).map(ModelSet::single);
        }
        let truncated = |what, needed| SurrogateError::Truncated {
            origin: origin.to_string(),
            what,
            needed,
            got: bytes.len(),
        };
        let fixed = ENSEMBLE_MAGIC.len() + 4 + 4;
        if bytes.len() < fixed + HASH_LEN {
            return Err(truncated("the ensemble preamble", fixed + HASH_LEN));
        }
        let body = &bytes[..bytes.len() - HASH_LEN];
        let stored = hex::encode(&bytes[bytes.len() - HASH_LEN..]);
        let found = hex::encode(Sha256::digest(body));
        if stored != found {
            return Err(SurrogateError::Corrupted {
                origin: origin.to_string(),
                stored,
                found,
            });
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != ENSEMBLE_VERSION {
            return Err(SurrogateError::Header {
                origin: origin.to_string(),
                message: format!(
                    "ensemble format version {version}, this build reads version {ENSEMBLE_VERSION}"
                ),
            });
        }
        let count = u32::from_le_bytes(bytes[12..16].try_into().expect("4 bytes")) as usize;
        check_count(count, origin)?;
        // one model is its own file (and id): an ensemble file of one would
        // give that model a second id
        if count == 1 {
            return Err(SurrogateError::Header {
                origin: origin.to_string(),
                message: "an ensemble file of 1 member: a lone model is written as its own file"
                    .into(),
            });
        }
        let mut at = fixed;
        let mut members = Vec::with_capacity(count);
        for k in 0..count {
            if at + 8 > body.len() {
                return Err(truncated("a member's length", at + 8 + HASH_LEN));
            }
            let len = u64::from_le_bytes(body[at..at + 8].try_into().expect("8 bytes"));
            at += 8;
            let end = (at as u64).saturating_add(len);
            if end > body.len() as u64 {
                return Err(truncated(
                    "a member",
                    end.saturating_add(HASH_LEN as u64) as usize,
                ));
            }
            let end = end as usize;
            members.push(Arc::new(ModelFile::from_bytes(
                &body[at..end],
                &format!("{origin} member {k}"),
            )?));
            at = end;
        }
        if at != body.len() {
            return Err(SurrogateError::Header {
                origin: origin.to_string(),
                message: format!(
                    "{} bytes after the last of {count} members",
                    body.len() - at
                ),
            });
        }
        Ok(ModelSet {
            members,
            bytes: bytes.to_vec(),
            id: found,
        })
    }

    pub fn load(path: &Path) -> Result<ModelSet, SurrogateError> {
        let bytes = std::fs::read(path).map_err(|source| SurrogateError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        ModelSet::from_bytes(&bytes, &path.display().to_string())
    }

    /// Writes through a temporary file and a rename.
    pub fn save(&self, path: &Path) -> Result<(), SurrogateError> {
        twintune_control::write_atomic(path, &self.bytes).map_err(|source| SurrogateError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The id: the hex SHA-256 the file ends with (a lone model's own id).
    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes
    }

    pub fn members(&self) -> &[Arc<ModelFile>] {
        &self.members
    }

    /// The first member: trained with the set's own seed, the model a
    /// campaign without an ensemble trains. Its held-out errors are the
    /// set's, and what needs one trace (a figure) runs on it.
    pub fn first(&self) -> &ModelFile {
        &self.members[0]
    }

    /// The reading's drift the model fitted, which the thermal law takes
    /// as measured: an ensemble's where all its members fitted the same
    /// (members trained on one dataset do), none otherwise.
    pub fn drift(&self) -> Option<twintune_control::ThermalDrift> {
        let d = self.first().normalisation().drift.measured();
        self.members
            .iter()
            .all(|m| m.normalisation().drift.measured() == d)
            .then_some(d)
            .flatten()
    }

    pub fn is_ensemble(&self) -> bool {
        self.members.len() > 1
    }
}

fn check_count(count: usize, origin: &str) -> Result<(), SurrogateError> {
    if count == 0 || count > MAX_MEMBERS {
        return Err(SurrogateError::Header {
            origin: origin.to_string(),
            message: format!("an ensemble holds 1 to {MAX_MEMBERS} members, got {count}"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::file::tests::tiny_model;

    fn two() -> ModelSet {
        let a = tiny_model();
        let b = crate::file::tests::tiny_model_seeded(7);
        assert_ne!(a.id(), b.id(), "the fixture's two models must differ");
        ModelSet::ensemble(vec![a, b]).unwrap()
    }

    #[test]
    fn an_ensemble_round_trips_with_its_members_and_id() {
        let set = two();
        let back = ModelSet::from_bytes(set.as_bytes(), "e.twsm").unwrap();
        assert_eq!(back.id(), set.id());
        assert_eq!(back.members().len(), 2);
        for (a, b) in back.members().iter().zip(set.members()) {
            assert_eq!(a.id(), b.id());
        }
        assert!(back.is_ensemble());
        assert_eq!(back.first().id(), set.first().id());
    }

    #[test]
    fn a_lone_model_reads_as_itself() {
        let m = tiny_model();
        let set = ModelSet::from_bytes(m.as_bytes(), "m.twsm").unwrap();
        assert_eq!(set.id(), m.id());
        assert_eq!(set.as_bytes(), m.as_bytes());
        assert!(!set.is_ensemble());
        let one = ModelSet::ensemble(vec![tiny_model()]).unwrap();
        assert_eq!(
            one.as_bytes(),
            m.as_bytes(),
            "an ensemble of one is the model"
        );
    }

    #[test]
    fn a_damaged_ensemble_is_refused_naming_it() {
        let set = two();
        let b = set.as_bytes();
        let mut flipped = b.to_vec();
        flipped[30] ^= 1;
        let e = ModelSet::from_bytes(&flipped, "e.twsm")
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.twsm") && e.contains("corrupted"), "{e}");
        let e = ModelSet::from_bytes(&b[..20], "e.twsm")
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.twsm") && e.contains("truncated"), "{e}");
        assert!(ModelSet::ensemble(Vec::new()).is_err());
    }

    #[test]
    fn a_member_that_is_not_a_model_is_named() {
        // a well-formed ensemble wrapper around bytes that are no model
        let mut bytes = Vec::new();
        bytes.extend_from_slice(ENSEMBLE_MAGIC);
        bytes.extend_from_slice(&ENSEMBLE_VERSION.to_le_bytes());
        bytes.extend_from_slice(&2u32.to_le_bytes());
        for _ in 0..2 {
            bytes.extend_from_slice(&4u64.to_le_bytes());
            bytes.extend_from_slice(b"nope");
        }
        let hash = Sha256::digest(&bytes);
        bytes.extend_from_slice(&hash);
        let e = ModelSet::from_bytes(&bytes, "e.twsm")
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.twsm member 0"), "{e}");
    }

    #[test]
    fn an_ensemble_file_of_one_member_is_refused() {
        let m = tiny_model();
        let mut bytes = Vec::new();
        bytes.extend_from_slice(ENSEMBLE_MAGIC);
        bytes.extend_from_slice(&ENSEMBLE_VERSION.to_le_bytes());
        bytes.extend_from_slice(&1u32.to_le_bytes());
        bytes.extend_from_slice(&(m.as_bytes().len() as u64).to_le_bytes());
        bytes.extend_from_slice(m.as_bytes());
        let hash = Sha256::digest(&bytes);
        bytes.extend_from_slice(&hash);
        let e = ModelSet::from_bytes(&bytes, "e.twsm")
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.twsm") && e.contains("1 member"), "{e}");
    }
}

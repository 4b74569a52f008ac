//! Lambda, the box the optimisers search: `[min, max]` for each parameter of
//! the controller's list ([`PARAM_NAMES`]), in that order. In TOML and JSON a
//! table keyed by those names, exactly as a struct with one field per name
//! would be, but derived from the list itself so the two cannot drift apart.

use crate::SpecError;
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::ser::{SerializeStruct, Serializer};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::{Index, IndexMut};
use twintune_control::{DEFAULT_LAMBDA, PARAM_NAMES};
use twintune_optim::Bounds;

const N: usize = PARAM_NAMES.len();

/// Lambda: `[min, max]` per parameter, in [`PARAM_NAMES`] order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamBounds([[f64; 2]; N]);

impl ParamBounds {
    /// In [`PARAM_NAMES`] order.
    pub fn to_array(&self) -> [[f64; 2]; N] {
        self.0
    }

    pub fn from_array(a: [[f64; 2]; N]) -> Self {
        ParamBounds(a)
    }

    /// `(name, [min, max])` in [`PARAM_NAMES`] order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, [f64; 2])> + '_ {
        PARAM_NAMES.iter().copied().zip(self.0)
    }

    /// The bound of parameter `name`; `None` for a name not in [`PARAM_NAMES`].
    pub fn get(&self, name: &str) -> Option<&[f64; 2]> {
        index_of(name).map(|i| &self.0[i])
    }

    pub fn get_mut(&mut self, name: &str) -> Option<&mut [f64; 2]> {
        index_of(name).map(|i| &mut self.0[i])
    }

    pub fn to_bounds(&self) -> Result<Bounds, SpecError> {
        Bounds::new(
            self.0.iter().map(|b| b[0]).collect(),
            self.0.iter().map(|b| b[1]).collect(),
            &PARAM_NAMES,
        )
        .map_err(|e| SpecError::new("bounds", e.to_string()))
    }
}

impl Default for ParamBounds {
    fn default() -> Self {
        ParamBounds::from_array(DEFAULT_LAMBDA)
    }
}

fn index_of(name: &str) -> Option<usize> {
    PARAM_NAMES.iter().position(|n| *n == name)
}

/// Panics on a name not in [`PARAM_NAMES`], like a map's index; use
/// [`ParamBounds::get`] for names from outside.
impl Index<&str> for ParamBounds {
    type Output = [f64; 2];

    fn index(&self, name: &str) -> &[f64; 2] {
        self.get(name)
            .unwrap_or_else(|| panic!("no parameter {name:?} in {PARAM_NAMES:?}"))
    }
}

impl IndexMut<&str> for ParamBounds {
    fn index_mut(&mut self, name: &str) -> &mut [f64; 2] {
        self.get_mut(name)
            .unwrap_or_else(|| panic!("no parameter {name:?} in {PARAM_NAMES:?}"))
    }
}

// Serialised and parsed as serde's derive does a struct with
// `deny_unknown_fields` and one `[f64; 2]` field per name, so files and stored
// specs read as before and every error reads the same.

impl Serialize for ParamBounds {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("ParamBounds", N)?;
        for (name, b) in self.iter() {
            st.serialize_field(name, &b)?;
        }
        st.end()
    }
}

impl<'de> Deserialize<'de> for ParamBounds {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_struct("ParamBounds", &PARAM_NAMES, BoundsVisitor)
    }
}

/// A key of the table: the index of its name in [`PARAM_NAMES`].
struct Field(usize);

impl<'de> Deserialize<'de> for Field {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_identifier(FieldVisitor)
    }
}

struct FieldVisitor;

impl Visitor<'_> for FieldVisitor {
    type Value = Field;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("field identifier")
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Field, E> {
        usize::try_from(v)
            .ok()
            .filter(|i| *i < N)
            .map(Field)
            .ok_or_else(|| {
                E::invalid_value(
                    de::Unexpected::Unsigned(v),
                    &format!("field index 0 <= i < {N}").as_str(),
                )
            })
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Field, E> {
        index_of(v)
            .map(Field)
            .ok_or_else(|| E::unknown_field(v, &PARAM_NAMES))
    }

    fn visit_bytes<E: de::Error>(self, v: &[u8]) -> Result<Field, E> {
        self.visit_str(&String::from_utf8_lossy(v))
    }
}

struct BoundsVisitor;

impl<'de> Visitor<'de> for BoundsVisitor {
    type Value = ParamBounds;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("struct ParamBounds")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<ParamBounds, A::Error> {
        let mut out = [[0.0; 2]; N];
        for (i, b) in out.iter_mut().enumerate() {
            *b = seq.next_element()?.ok_or_else(|| {
                de::Error::invalid_length(
                    i,
                    &format!("struct ParamBounds with {N} elements").as_str(),
                )
            })?;
        }
        Ok(ParamBounds(out))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ParamBounds, A::Error> {
        let mut got: [Option<[f64; 2]>; N] = [None; N];
        while let Some(Field(i)) = map.next_key()? {
            if got[i].is_some() {
                return Err(de::Error::duplicate_field(PARAM_NAMES[i]));
            }
            got[i] = Some(map.next_value()?);
        }
        let mut out = [[0.0; 2]; N];
        for (i, b) in got.into_iter().enumerate() {
            out[i] = b.ok_or_else(|| de::Error::missing_field(PARAM_NAMES[i]))?;
        }
        Ok(ParamBounds(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The struct the bounds were before they were derived from the list:
    /// the format must not change.
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Fields {
        kp_c: [f64; 2],
        ki_c: [f64; 2],
        kp_e: [f64; 2],
        ki_e: [f64; 2],
        eps_c: [f64; 2],
        eps_e: [f64; 2],
        sigma_c: [f64; 2],
        sigma_e: [f64; 2],
    }

    const TOML: &str = "kp_c = [0.0, 10.0]\nki_c = [0.0, 600.0]\nkp_e = [0.0, 10.0]\n\
        ki_e = [0.0, 400.0]\neps_c = [0.0, 5.0]\neps_e = [0.0, 5.0]\n\
        sigma_c = [0.0, 0.5]\nsigma_e = [0.0, 0.5]\n";

    #[test]
    fn reads_and_writes_as_one_field_per_parameter() {
        let b: ParamBounds = toml::from_str(TOML).unwrap();
        assert_eq!(b, ParamBounds::default());
        assert_eq!(b["ki_e"], [0.0, 400.0]);
        let f: Fields = toml::from_str(TOML).unwrap();
        assert_eq!(
            serde_json::to_string(&b).unwrap(),
            serde_json::to_string(&f).unwrap()
        );
        assert_eq!(toml::to_string(&b).unwrap(), toml::to_string(&f).unwrap());
        let json = serde_json::to_string(&f).unwrap();
        assert_eq!(serde_json::from_str::<ParamBounds>(&json).unwrap(), b);
    }

    #[test]
    fn bad_tables_fail_as_the_struct_did() {
        let missing = TOML.replace("sigma_e = [0.0, 0.5]\n", "");
        let unknown = format!("{TOML}kp_x = [0.0, 1.0]\n");
        let twice = r#"{"kp_c": [0.0, 1.0], "kp_c": [0.0, 2.0]}"#;
        for text in [missing.as_str(), unknown.as_str()] {
            let ours = toml::from_str::<ParamBounds>(text).unwrap_err().to_string();
            let theirs = toml::from_str::<Fields>(text).unwrap_err().to_string();
            assert_eq!(ours.replace("ParamBounds", "Fields"), theirs);
        }
        assert_eq!(
            serde_json::from_str::<ParamBounds>(twice)
                .unwrap_err()
                .to_string(),
            serde_json::from_str::<Fields>(twice)
                .unwrap_err()
                .to_string()
        );
    }

    #[test]
    fn names_index_in_list_order() {
        let mut b = ParamBounds::default();
        b["eps_e"] = [1.0, 2.0];
        assert_eq!(b.to_array()[5], [1.0, 2.0]);
        assert_eq!(b.get("nope"), None);
        let names: Vec<_> = b.iter().map(|(n, _)| n).collect();
        assert_eq!(names, PARAM_NAMES);
    }
}

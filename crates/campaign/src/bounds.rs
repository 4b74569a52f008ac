//! Lambda, the box the optimisers search: `[min, max]` for each parameter
//! the campaign's law declares ([`LawKind::params`]), in that order. In TOML
//! and JSON a table keyed by those names; read as a [`BoundsTable`] and
//! checked against the law ([`ParamBounds::from_table`]), because which
//! names a table may hold depends on the law named beside it.

use std::collections::BTreeMap;
use std::ops::{Index, IndexMut};

use serde::Serialize;
use serde::ser::{SerializeMap, Serializer};
use twintune_control::{LawKind, ParamsError};
use twintune_optim::Bounds;

use crate::SpecError;

/// Bounds as written: a table by name, not yet checked against a law.
pub type BoundsTable = BTreeMap<String, [f64; 2]>;

/// Lambda: `[min, max]` per parameter of one law, in its declared order.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamBounds {
    law: LawKind,
    b: Vec<[f64; 2]>,
}

impl ParamBounds {
    /// The law's default Lambda.
    pub fn default_for(law: LawKind) -> Self {
        ParamBounds {
            law,
            b: law.lambda(),
        }
    }

    /// A table with every parameter of `law` and nothing else; errors name
    /// `bounds.<parameter>`. The values are checked by [`Self::validate`].
    pub fn from_table(law: LawKind, table: &BoundsTable) -> Result<Self, SpecError> {
        let b = law.values_of(table).map_err(|e| {
            let field = format!("bounds.{}", e.param().unwrap_or_default());
            match e {
                ParamsError::Missing { .. } => SpecError::new(
                    field,
                    format!("missing (the {law} law's bounds name every parameter)"),
                ),
                other => SpecError::new(field, other.to_string()),
            }
        })?;
        Ok(ParamBounds { law, b })
    }

    pub fn to_table(&self) -> BoundsTable {
        self.iter().map(|(n, b)| (n.to_string(), b)).collect()
    }

    pub fn law(&self) -> LawKind {
        self.law
    }

    /// In the law's order.
    pub fn as_slice(&self) -> &[[f64; 2]] {
        &self.b
    }

    /// `(name, [min, max])` in the law's order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, [f64; 2])> + '_ {
        self.law
            .params()
            .iter()
            .map(|d| d.name)
            .zip(self.b.iter().copied())
    }

    /// The bound of parameter `name`; `None` for a name the law lacks.
    pub fn get(&self, name: &str) -> Option<&[f64; 2]> {
        self.law.param_index(name).map(|i| &self.b[i])
    }

    pub fn get_mut(&mut self, name: &str) -> Option<&mut [f64; 2]> {
        self.law.param_index(name).map(|i| &mut self.b[i])
    }

    /// Every bound finite, `min < max`, and `min` at least what the law
    /// allows; errors name `bounds.<parameter>`.
    pub fn validate(&self) -> Result<(), SpecError> {
        for (d, &[lo, hi]) in self.law.params().iter().zip(&self.b) {
            let field = || format!("bounds.{}", d.name);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(SpecError::new(
                    field(),
                    format!("[{lo}, {hi}] is not finite"),
                ));
            }
            if lo >= hi {
                return Err(SpecError::new(
                    field(),
                    format!("min {lo} must be below max {hi}"),
                ));
            }
            if lo < d.min {
                return Err(SpecError::new(
                    field(),
                    format!(
                        "min {lo} must be >= {} (the {} law's limit)",
                        d.min, self.law
                    ),
                ));
            }
        }
        Ok(())
    }

    pub fn to_bounds(&self) -> Result<Bounds, SpecError> {
        Bounds::new(
            self.b.iter().map(|b| b[0]).collect(),
            self.b.iter().map(|b| b[1]).collect(),
            &self.law.param_names(),
        )
        .map_err(|e| SpecError::new("bounds", e.to_string()))
    }
}

impl Default for ParamBounds {
    fn default() -> Self {
        ParamBounds::default_for(LawKind::default())
    }
}

/// Panics on a name the law lacks, like a map's index; use
/// [`ParamBounds::get`] for names from outside.
impl Index<&str> for ParamBounds {
    type Output = [f64; 2];

    fn index(&self, name: &str) -> &[f64; 2] {
        let law = self.law;
        self.get(name)
            .unwrap_or_else(|| panic!("the {law} law has no parameter {name:?}"))
    }
}

impl IndexMut<&str> for ParamBounds {
    fn index_mut(&mut self, name: &str) -> &mut [f64; 2] {
        let law = self.law;
        self.get_mut(name)
            .unwrap_or_else(|| panic!("the {law} law has no parameter {name:?}"))
    }
}

/// A table by name in the law's order: what a struct with one `[f64; 2]`
/// field per name wrote, so files and stored specs read as before.
impl Serialize for ParamBounds {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.b.len()))?;
        for (name, b) in self.iter() {
            m.serialize_entry(name, &b)?;
        }
        m.end()
    }
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    use super::*;

    /// The struct the bounds were before they came from the law: the
    /// format must not change.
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

    fn read(text: &str, law: LawKind) -> Result<ParamBounds, SpecError> {
        ParamBounds::from_table(law, &toml::from_str(text).unwrap())
    }

    #[test]
    fn reads_and_writes_as_one_field_per_parameter() {
        let b = read(TOML, LawKind::Paper).unwrap();
        assert_eq!(b, ParamBounds::default());
        assert_eq!(b["ki_e"], [0.0, 400.0]);
        let f: Fields = toml::from_str(TOML).unwrap();
        assert_eq!(
            serde_json::to_string(&b).unwrap(),
            serde_json::to_string(&f).unwrap()
        );
        assert_eq!(toml::to_string(&b).unwrap(), toml::to_string(&f).unwrap());
        let t = read(TOML, LawKind::Threshold).unwrap();
        assert_eq!((t.law(), t.as_slice()), (LawKind::Threshold, b.as_slice()));
        assert_eq!(
            ParamBounds::from_table(LawKind::Paper, &b.to_table()),
            Ok(b)
        );
    }

    #[test]
    fn bad_tables_name_the_parameter() {
        let missing = TOML.replace("sigma_e = [0.0, 0.5]\n", "");
        let err = read(&missing, LawKind::Paper).unwrap_err();
        assert_eq!(err.field, "bounds.sigma_e");
        assert!(err.message.contains("missing"), "{err}");
        let unknown = format!("{TOML}kp_x = [0.0, 1.0]\n");
        let err = read(&unknown, LawKind::Threshold).unwrap_err();
        assert_eq!(err.field, "bounds.kp_x");
        assert!(
            err.message.contains("threshold law has no parameter"),
            "{err}"
        );
    }

    #[test]
    fn values_outside_what_the_law_allows_are_refused() {
        for (b, want) in [
            ([1.0, f64::NAN], "not finite"),
            ([2.0, 1.0], "below max"),
            ([-1.0, 1.0], ">= 0"),
        ] {
            let mut p = ParamBounds::default();
            p["eps_e"] = b;
            let err = p.validate().unwrap_err();
            assert_eq!(err.field, "bounds.eps_e", "{b:?}");
            assert!(err.message.contains(want), "{err}");
        }
        assert!(ParamBounds::default().validate().is_ok());
    }

    #[test]
    fn names_index_in_the_law_order() {
        let mut b = ParamBounds::default();
        b["eps_e"] = [1.0, 2.0];
        assert_eq!(b.as_slice()[5], [1.0, 2.0]);
        assert_eq!(b.get("nope"), None);
        let names: Vec<_> = b.iter().map(|(n, _)| n).collect();
        assert_eq!(names, LawKind::Paper.param_names());
    }
}

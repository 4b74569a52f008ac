//! The tuned parameters of a control law. Each law declares its own
//! ([`LawKind::params`]: the names, the default Lambda, P[0] and the least
//! value each may take), and every vector form of them (the optimisers, the
//! wire, CSV columns, stored records) is in the order the law declares.
//! Outside this module and the law's own step nothing names a parameter:
//! a new law with other parameters is a declaration here and its step in
//! [`crate::controller`].

use std::collections::BTreeMap;

use serde::ser::{SerializeMap, Serializer};
use serde::{Deserialize, Serialize};

use crate::controller::LawKind;

/// One parameter a law tunes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamDef {
    pub name: &'static str,
    /// The default Lambda, `[min, max]`: what the optimisers search when a
    /// campaign gives no `[bounds]`.
    pub lambda: [f64; 2],
    /// The paper-style default P[0].
    pub start: f64,
    /// The least value the law accepts (bounds below it are refused).
    pub min: f64,
}

/// The paper's eight (eq. 1 and 2), tuned by the paper's law and by the
/// threshold law: the gains of the asymmetric PI and the thresholds of the
/// event law, one set for contraction (`_c`, u > 0) and one for expansion
/// (`_e`, u <= 0). Every one is a magnitude (the sign of the action comes
/// from the error), so none is below 0.
///
/// Lambda is a designer's box around the paper's gains, wide enough to hold
/// both of the paper's optima (simulated, and refined on the rig: ki_e
/// 197.71) with room for the walk to move; P[0] is the paper's simulated
/// optimum (section 5).
const PI_EVENT: [ParamDef; 8] = [
    def("kp_c", [0.0, 10.0], 1.8),
    def("ki_c", [0.0, 600.0], 266.78),
    def("kp_e", [0.0, 10.0], 2.075),
    def("ki_e", [0.0, 400.0], 22.165),
    def("eps_c", [0.0, 5.0], 0.66),
    def("eps_e", [0.0, 5.0], 0.43),
    def("sigma_c", [0.0, 0.5], 0.0),
    def("sigma_e", [0.0, 0.5], 0.0),
];

const fn def(name: &'static str, lambda: [f64; 2], start: f64) -> ParamDef {
    ParamDef {
        name,
        lambda,
        start,
        min: 0.0,
    }
}

impl LawKind {
    /// The parameters this law tunes, in the order of every vector form.
    pub fn params(self) -> &'static [ParamDef] {
        match self {
            LawKind::Paper | LawKind::Threshold | LawKind::Thermal => &PI_EVENT,
        }
    }

    pub fn param_names(self) -> Vec<&'static str> {
        self.params().iter().map(|d| d.name).collect()
    }

    /// The position of `name` in [`Self::params`].
    pub fn param_index(self, name: &str) -> Option<usize> {
        self.params().iter().position(|d| d.name == name)
    }

    /// The default Lambda, in [`Self::params`] order.
    pub fn lambda(self) -> Vec<[f64; 2]> {
        self.params().iter().map(|d| d.lambda).collect()
    }

    /// The values of a table by name in this law's order: every parameter
    /// of the law and nothing else (the values themselves unchecked).
    pub fn values_of<T: Copy>(self, table: &BTreeMap<String, T>) -> Result<Vec<T>, ParamsError> {
        if let Some(name) = table.keys().find(|n| self.param_index(n).is_none()) {
            return Err(ParamsError::Unknown {
                law: self,
                name: name.clone(),
            });
        }
        self.params()
            .iter()
            .map(|d| {
                table.get(d.name).copied().ok_or(ParamsError::Missing {
                    law: self,
                    name: d.name,
                })
            })
            .collect()
    }

    /// The paper-style default P[0].
    pub fn start(self) -> ControllerParams {
        ControllerParams {
            law: self,
            values: self.params().iter().map(|d| d.start).collect(),
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ParamsError {
    #[error("parameter {name} is not finite ({value})")]
    NotFinite { name: &'static str, value: f64 },
    #[error("parameter {name} must be >= {min}, got {value}")]
    BelowMin {
        name: &'static str,
        min: f64,
        value: f64,
    },
    #[error(
        "the {law} law has {} parameters ({}), got {got} values",
        .law.params().len(),
        .law.param_names().join(", ")
    )]
    WrongLength { law: LawKind, got: usize },
    #[error(
        "the {law} law has no parameter {name:?} (its parameters: {})",
        .law.param_names().join(", ")
    )]
    Unknown { law: LawKind, name: String },
    #[error("parameter {name} of the {law} law is missing")]
    Missing { law: LawKind, name: &'static str },
}

impl ParamsError {
    /// The parameter the error is about, where it is about one (for a
    /// field path such as `start.kp_c`).
    pub fn param(&self) -> Option<&str> {
        match self {
            ParamsError::NotFinite { name, .. }
            | ParamsError::BelowMin { name, .. }
            | ParamsError::Missing { name, .. } => Some(name),
            ParamsError::Unknown { name, .. } => Some(name),
            ParamsError::WrongLength { .. } => None,
        }
    }
}

/// Parameters as written in a file or a record: a table by name, not yet
/// checked against a law ([`ControllerParams::from_table`] does that).
pub type ParamTable = BTreeMap<String, f64>;

/// Values of the parameters of one law, in the order it declares; always
/// as many as it declares, each finite and at least its least value.
/// Serialised as a table by name in that order.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerParams {
    law: LawKind,
    values: Vec<f64>,
}

impl ControllerParams {
    /// `values` in [`LawKind::params`] order, checked.
    pub fn new(law: LawKind, values: Vec<f64>) -> Result<Self, ParamsError> {
        let defs = law.params();
        if values.len() != defs.len() {
            return Err(ParamsError::WrongLength {
                law,
                got: values.len(),
            });
        }
        for (d, &value) in defs.iter().zip(&values) {
            if !value.is_finite() {
                return Err(ParamsError::NotFinite {
                    name: d.name,
                    value,
                });
            }
            if value < d.min {
                return Err(ParamsError::BelowMin {
                    name: d.name,
                    min: d.min,
                    value,
                });
            }
        }
        Ok(ControllerParams { law, values })
    }

    /// The paper's simulated optimum (section 5) under the paper's law, a
    /// sensible manual P[0].
    pub fn paper_simulated() -> Self {
        LawKind::Paper.start()
    }

    /// A table by name with every parameter of `law` and nothing else.
    pub fn from_table(law: LawKind, table: &ParamTable) -> Result<Self, ParamsError> {
        Self::new(law, law.values_of(table)?)
    }

    pub fn to_table(&self) -> ParamTable {
        self.iter().map(|(n, v)| (n.to_string(), v)).collect()
    }

    pub fn law(&self) -> LawKind {
        self.law
    }

    /// In [`LawKind::params`] order.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    pub fn get(&self, name: &str) -> Option<f64> {
        self.law.param_index(name).map(|i| self.values[i])
    }

    /// The same with `name` set to `value`, checked.
    pub fn with(&self, name: &str, value: f64) -> Result<Self, ParamsError> {
        let i = self
            .law
            .param_index(name)
            .ok_or_else(|| ParamsError::Unknown {
                law: self.law,
                name: name.to_string(),
            })?;
        let mut values = self.values.clone();
        values[i] = value;
        Self::new(self.law, values)
    }

    /// The same values read as parameters of `law`, which must declare the
    /// same parameters (the paper's and the threshold law do).
    pub fn under(&self, law: LawKind) -> Result<Self, ParamsError> {
        if law.params() == self.law.params() {
            return Ok(ControllerParams {
                law,
                values: self.values.clone(),
            });
        }
        Self::from_table(law, &self.to_table())
    }

    /// `(name, value)` in [`LawKind::params`] order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        self.law
            .params()
            .iter()
            .map(|d| d.name)
            .zip(self.values.iter().copied())
    }
}

impl Serialize for ControllerParams {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.values.len()))?;
        for (name, v) in self.iter() {
            m.serialize_entry(name, &v)?;
        }
        m.end()
    }
}

/// The decoded parameters of a law of the PI-event family (the paper's and
/// the threshold law), as its step reads them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiEvent {
    pub kp_c: f64,
    pub ki_c: f64,
    pub kp_e: f64,
    pub ki_e: f64,
    pub eps_c: f64,
    pub eps_e: f64,
    pub sigma_c: f64,
    pub sigma_e: f64,
}

impl PiEvent {
    /// From parameters of a PI-event law.
    pub fn of(p: &ControllerParams) -> PiEvent {
        assert_eq!(
            p.law.params(),
            &PI_EVENT[..],
            "the {} law is not of the PI-event family",
            p.law
        );
        let v = &p.values;
        PiEvent {
            kp_c: v[0],
            ki_c: v[1],
            kp_e: v[2],
            ki_e: v[3],
            eps_c: v[4],
            eps_e: v[5],
            sigma_c: v[6],
            sigma_e: v[7],
        }
    }

    /// As parameters of `law` (of the PI-event family), checked.
    pub fn params(&self, law: LawKind) -> Result<ControllerParams, ParamsError> {
        ControllerParams::new(
            law,
            vec![
                self.kp_c,
                self.ki_c,
                self.kp_e,
                self.ki_e,
                self.eps_c,
                self.eps_e,
                self.sigma_c,
                self.sigma_e,
            ],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_law_declares_distinct_names_inside_their_lambda() {
        for law in LawKind::ALL {
            let defs = law.params();
            let names = law.param_names();
            let mut sorted = names.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), names.len(), "{law}: duplicate names");
            for d in defs {
                let [lo, hi] = d.lambda;
                assert!(d.min <= lo && lo < hi, "{law}.{}: {:?}", d.name, d.lambda);
                assert!((lo..=hi).contains(&d.start), "{law}.{}", d.name);
            }
            assert!(ControllerParams::new(law, law.start().values().to_vec()).is_ok());
        }
    }

    #[test]
    fn the_pi_event_declaration_is_the_decoded_struct() {
        // the decoded struct's serde field names are the declaration's, in order
        let p = ControllerParams::paper_simulated();
        let json = serde_json::to_value(PiEvent::of(&p)).unwrap();
        let from_struct: ParamTable = serde_json::from_value(json).unwrap();
        assert_eq!(from_struct, p.to_table());
        assert_eq!(PiEvent::of(&p).params(LawKind::Paper).unwrap(), p);
        assert_eq!(p.get("ki_c"), Some(266.78));
        assert_eq!(p.values()[1], 266.78);
    }

    #[test]
    fn serialises_as_a_table_in_declared_order() {
        let p = ControllerParams::paper_simulated();
        let s = serde_json::to_string(&p).unwrap();
        assert!(s.starts_with("{\"kp_c\":1.8,\"ki_c\":266.78,"), "{s}");
        let back: ParamTable = serde_json::from_str(&s).unwrap();
        assert_eq!(
            ControllerParams::from_table(LawKind::Paper, &back).unwrap(),
            p
        );
    }

    #[test]
    fn bad_values_name_the_parameter_and_the_law() {
        let p = ControllerParams::paper_simulated();
        let err = p.with("eps_e", f64::NAN).unwrap_err();
        assert_eq!(err.param(), Some("eps_e"));
        assert!(err.to_string().contains("eps_e"), "{err}");
        let err = p.with("eps_e", -1.0).unwrap_err().to_string();
        assert!(err.contains("eps_e") && err.contains(">= 0"), "{err}");
        let err = ControllerParams::new(LawKind::Threshold, vec![1.0; 7]).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("threshold law has 8") && msg.contains("kp_c"),
            "{msg}"
        );

        let mut t = p.to_table();
        t.insert("gain".into(), 1.0);
        let err = ControllerParams::from_table(LawKind::Paper, &t).unwrap_err();
        assert_eq!(err.param(), Some("gain"));
        assert!(err.to_string().contains("no parameter \"gain\""), "{err}");
        let mut t = p.to_table();
        t.remove("sigma_e");
        let err = ControllerParams::from_table(LawKind::Paper, &t).unwrap_err();
        assert_eq!(err.param(), Some("sigma_e"));
        assert!(err.to_string().contains("missing"), "{err}");
    }

    #[test]
    fn under_another_law_of_the_same_family_keeps_the_values() {
        let p = ControllerParams::paper_simulated();
        let t = p.under(LawKind::Threshold).unwrap();
        assert_eq!((t.law(), t.values()), (LawKind::Threshold, p.values()));
    }
}

//! [`Label`]: the name of a rig or a crystal, checked once when it is made.
//!
//! Labels end up in store keys, file names and log lines, so they are short
//! and printable and hold no separator: 1-64 of ASCII letters, digits, `-`,
//! `_` and `.`.

use std::fmt;
use std::ops::Deref;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Longest label, in bytes (all ASCII).
pub const LABEL_MAX: usize = 64;

/// A rig id or a crystal label, valid by construction.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Label(String);

/// A string that is not a [`Label`]; names the bad value.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0:?} is not a label (1-64 of letters, digits, '-', '_', '.')")]
pub struct LabelError(pub String);

impl Label {
    /// Whether `s` would parse as a label.
    pub fn is_valid(s: &str) -> bool {
        !s.is_empty()
            && s.len() <= LABEL_MAX
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for Label {
    type Error = LabelError;

    fn try_from(s: String) -> Result<Label, LabelError> {
        if Label::is_valid(&s) {
            Ok(Label(s))
        } else {
            Err(LabelError(s))
        }
    }
}

impl FromStr for Label {
    type Err = LabelError;

    fn from_str(s: &str) -> Result<Label, LabelError> {
        Label::try_from(s.to_string())
    }
}

impl From<Label> for String {
    fn from(label: Label) -> String {
        label.0
    }
}

impl Deref for Label {
    type Target = str;

    fn deref(&self) -> &str {
        &self.0
    }
}

impl AsRef<str> for Label {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Label {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::de::IntoDeserializer;
    use serde::de::value::{Error as DeError, StrDeserializer};

    #[test]
    fn labels_are_1_to_64_of_letters_digits_dash_underscore_dot() {
        for ok in ["r", "rig-a", "Crystal_2.b", &"x".repeat(64)] {
            assert!(Label::is_valid(ok), "{ok}");
            assert_eq!(ok.parse::<Label>().unwrap().as_str(), ok);
        }
        for bad in ["", "rig a", "r/1", "a:b", "ü", &"x".repeat(65)] {
            assert!(!Label::is_valid(bad), "{bad}");
            assert_eq!(bad.parse::<Label>(), Err(LabelError(bad.to_string())));
        }
    }

    #[test]
    fn the_error_names_the_bad_value() {
        assert_eq!(
            "rig a".parse::<Label>().unwrap_err().to_string(),
            "\"rig a\" is not a label (1-64 of letters, digits, '-', '_', '.')"
        );
    }

    #[test]
    fn a_label_reads_as_its_str_and_deserializes_only_when_valid() {
        let label: Label = "rig-a".parse().unwrap();
        assert_eq!(&*label, "rig-a");
        assert_eq!(label.to_string(), "rig-a");
        assert_eq!(String::from(label.clone()), "rig-a");
        let de: StrDeserializer<DeError> = "rig-a".into_deserializer();
        assert_eq!(Label::deserialize(de).unwrap(), label);
        let de: StrDeserializer<DeError> = "rig a".into_deserializer();
        let e = Label::deserialize(de).unwrap_err().to_string();
        assert!(e.contains("\"rig a\" is not a label"), "{e}");
    }
}

//! The crystal file: every parameter of one simulated crystal, read from TOML
//! and checked field by field. The crystal itself (its domains) is fixed by the
//! file through `domain_seed`; run noise comes from the seed given to
//! [`crate::Crystal::new`].

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The shipped default crystal, documented field by field.
const DEFAULT_CRYSTAL_TOML: &str = include_str!("../../../examples/crystal.toml");
const DEFAULT_CRYSTAL_ORIGIN: &str = "examples/crystal.toml";

/// Most domains a crystal may have: a step is O(domains), and beyond this the
/// ensemble only costs time without changing the curves.
pub const MAX_DOMAINS: usize = 100_000;

/// Kappas below this make every pulse above threshold a full switch (and
/// `exp` underflows); the model needs a smooth per-pulse fraction.
pub const MIN_KAPPA_VOLTS: f64 = 0.1;

/// Largest magnitude of any number in a crystal file (volts, um, kelvin,
/// seconds, ms). Within it the model's arithmetic stays finite over any run:
/// `V^2`, heating, thermal shift and the quantised reading are all far below
/// f64 overflow (a 1e200 V limit made `V^2` infinite, and with it the
/// temperature, or NaN as `0 * inf` without heating).
pub const MAX_MAGNITUDE: f64 = 1e9;

/// Finest sensor resolution: the reading is divided by it before rounding,
/// and a subnormal step turned every reading into infinity.
pub const MIN_RESOLUTION_UM: f64 = 1e-9;

/// All parameters of one simulated crystal (see `examples/crystal.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrystalParams {
    /// Short name, part of the device id: ASCII letters, digits, `-`, `_`, `.`.
    pub name: String,
    /// Seed of the domain draw (thresholds, weights): the crystal's identity.
    pub domain_seed: u64,
    /// Number of twin domains (hysterons).
    pub domains: usize,
    /// Full stroke in um when every domain is contracted.
    pub stroke_um: f64,
    /// Hard voltage limit of the power system (|V| <= vmax).
    #[serde(default = "default_vmax_volts")]
    pub vmax_volts: f64,
    /// Minimum time between two pulses (power system recovery).
    #[serde(default = "default_min_interval_ms")]
    pub min_interval_ms: u64,
    /// Initial contracted fraction s of every domain (0: fully expanded).
    #[serde(default)]
    pub initial_contracted_fraction: f64,
    /// Domain weights are 1 + spread * U(-1, 1), normalised; in [0, 1).
    pub weight_spread: f64,
    /// Contraction (V > 0) thresholds and per-pulse softness.
    pub contraction: SwitchParams,
    /// Expansion (V < 0) thresholds (on |V|) and per-pulse softness.
    pub expansion: SwitchParams,
    pub pulse: PulseParams,
    pub thermal: ThermalParams,
    pub sensor: SensorParams,
    pub ageing: AgeingParams,
}

/// Threshold distribution and per-pulse fraction of one switching direction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwitchParams {
    /// Thresholds are drawn from a normal(mean, sd) truncated to [min, max].
    pub threshold_mean_volts: f64,
    pub threshold_sd_volts: f64,
    pub threshold_min_volts: f64,
    pub threshold_max_volts: f64,
    /// A pulse `kappa` volts above a domain's threshold moves 63 % of what is
    /// left of it; larger kappa, more pulses to saturate (Fig. 3).
    pub kappa_volts: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PulseParams {
    /// Relative standard deviation of the fired amplitude (capacitor bank).
    pub jitter_fraction: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThermalParams {
    /// Ambient (fan air) temperature, also the initial crystal temperature.
    pub ambient_c: f64,
    /// Temperature rise per pulse per volt squared of the fired amplitude.
    pub heating_k_per_v2: f64,
    /// Time constant of the first-order cooling toward ambient.
    pub cooling_tau_s: f64,
    /// Shift of the reading per kelvin above ambient (thermal expansion).
    pub shift_um_per_k: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorParams {
    /// Standard deviation of the gaussian reading noise.
    pub noise_sd_um: f64,
    /// Quantisation step of the reading.
    pub resolution_um: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgeingParams {
    /// Probability per pulse per volt squared that one more domain gets pinned.
    pub pin_probability_per_v2: f64,
}

fn default_vmax_volts() -> f64 {
    400.0
}

fn default_min_interval_ms() -> u64 {
    500
}

#[derive(Debug, thiserror::Error)]
pub enum CrystalError {
    #[error("reading crystal file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("{origin}: field {field}: {reason}")]
    Invalid {
        origin: String,
        field: &'static str,
        reason: String,
    },
}

impl CrystalParams {
    /// Parses and validates a crystal file; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, CrystalError> {
        let params: CrystalParams = toml::from_str(text).map_err(|e| CrystalError::Parse {
            origin: origin.to_string(),
            // toml's message is multi-line with a source excerpt; keep it whole,
            // it names the unknown or mistyped key and its line
            message: e.to_string().trim_end().to_string(),
        })?;
        params.validate(origin)?;
        Ok(params)
    }

    pub fn load(path: &Path) -> Result<Self, CrystalError> {
        let text = std::fs::read_to_string(path).map_err(|source| CrystalError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The shipped `examples/crystal.toml`.
    pub fn default_crystal() -> Self {
        match Self::from_toml_str(DEFAULT_CRYSTAL_TOML, DEFAULT_CRYSTAL_ORIGIN) {
            Ok(p) => p,
            // a test parses the shipped file, so this only fires on a broken build
            Err(e) => panic!("shipped default crystal is invalid: {e}"),
        }
    }

    /// Nominal full stroke in um (all domains contracted, none pinned).
    pub fn stroke_um(&self) -> f64 {
        self.stroke_um
    }

    /// TOML text that [`Self::from_toml_str`] reads back to an equal value.
    pub fn to_toml_string(&self) -> String {
        match toml::to_string(self) {
            Ok(s) => s,
            // only a domain_seed above i64::MAX (TOML integers are i64) fails,
            // which validate() rejects
            Err(e) => panic!("crystal {}: not representable as toml: {e}", self.name),
        }
    }

    /// Checks every field; the error names `origin` and the field.
    pub fn validate(&self, origin: &str) -> Result<(), CrystalError> {
        let bad = |field: &'static str, reason: String| CrystalError::Invalid {
            origin: origin.to_string(),
            field,
            reason,
        };
        let finite = |field: &'static str, v: f64| check_magnitude(field, v, &bad);
        let positive = |field: &'static str, v: f64| {
            finite(field, v)?;
            if v > 0.0 {
                Ok(())
            } else {
                Err(bad(field, format!("must be > 0, got {v}")))
            }
        };
        let non_negative = |field: &'static str, v: f64| {
            finite(field, v)?;
            if v >= 0.0 {
                Ok(())
            } else {
                Err(bad(field, format!("must be >= 0, got {v}")))
            }
        };

        if self.name.is_empty() || self.name.len() > 64 {
            return Err(bad(
                "name",
                format!("must be 1 to 64 characters, got {:?}", self.name),
            ));
        }
        if !self
            .name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        {
            // the name goes into the device id, a single token on the line protocol
            return Err(bad(
                "name",
                format!(
                    "only ascii letters, digits, '-', '_', '.' allowed, got {:?}",
                    self.name
                ),
            ));
        }
        if self.domain_seed > i64::MAX as u64 {
            return Err(bad(
                "domain_seed",
                format!(
                    "must be <= {} (toml integer), got {}",
                    i64::MAX,
                    self.domain_seed
                ),
            ));
        }
        if self.domains == 0 || self.domains > MAX_DOMAINS {
            return Err(bad(
                "domains",
                format!("must be 1 to {MAX_DOMAINS}, got {}", self.domains),
            ));
        }
        positive("stroke_um", self.stroke_um)?;
        positive("vmax_volts", self.vmax_volts)?;
        if self.min_interval_ms == 0 || self.min_interval_ms as f64 > MAX_MAGNITUDE {
            return Err(bad(
                "min_interval_ms",
                format!(
                    "must be in 1..={MAX_MAGNITUDE:e}, got {}",
                    self.min_interval_ms
                ),
            ));
        }
        non_negative(
            "initial_contracted_fraction",
            self.initial_contracted_fraction,
        )?;
        if self.initial_contracted_fraction > 1.0 {
            return Err(bad(
                "initial_contracted_fraction",
                format!(
                    "must be in [0, 1], got {}",
                    self.initial_contracted_fraction
                ),
            ));
        }
        non_negative("weight_spread", self.weight_spread)?;
        if self.weight_spread >= 1.0 {
            return Err(bad(
                "weight_spread",
                format!("must be in [0, 1), got {}", self.weight_spread),
            ));
        }

        for (dir, sw) in [
            ("contraction", &self.contraction),
            ("expansion", &self.expansion),
        ] {
            sw.validate(dir, self.vmax_volts, &bad)?;
        }

        non_negative("pulse.jitter_fraction", self.pulse.jitter_fraction)?;
        if self.pulse.jitter_fraction > 0.2 {
            return Err(bad(
                "pulse.jitter_fraction",
                format!(
                    "must be <= 0.2 (a capacitor bank, not a dice), got {}",
                    self.pulse.jitter_fraction
                ),
            ));
        }
        finite("thermal.ambient_c", self.thermal.ambient_c)?;
        non_negative("thermal.heating_k_per_v2", self.thermal.heating_k_per_v2)?;
        positive("thermal.cooling_tau_s", self.thermal.cooling_tau_s)?;
        finite("thermal.shift_um_per_k", self.thermal.shift_um_per_k)?;
        non_negative("sensor.noise_sd_um", self.sensor.noise_sd_um)?;
        positive("sensor.resolution_um", self.sensor.resolution_um)?;
        if self.sensor.resolution_um < MIN_RESOLUTION_UM {
            return Err(bad(
                "sensor.resolution_um",
                format!(
                    "must be >= {MIN_RESOLUTION_UM:e}, got {}",
                    self.sensor.resolution_um
                ),
            ));
        }
        non_negative(
            "ageing.pin_probability_per_v2",
            self.ageing.pin_probability_per_v2,
        )?;
        Ok(())
    }
}

/// Finite and within [`MAX_MAGNITUDE`].
fn check_magnitude(
    field: &'static str,
    v: f64,
    bad: &dyn Fn(&'static str, String) -> CrystalError,
) -> Result<(), CrystalError> {
    if v.is_finite() && v.abs() <= MAX_MAGNITUDE {
        Ok(())
    } else {
        Err(bad(
            field,
            format!("must be finite and within +-{MAX_MAGNITUDE:e}, got {v}"),
        ))
    }
}

impl SwitchParams {
    fn validate(
        &self,
        dir: &'static str,
        vmax: f64,
        bad: &dyn Fn(&'static str, String) -> CrystalError,
    ) -> Result<(), CrystalError> {
        // field names are static strings so that errors stay cheap and exact
        let (mean_f, sd_f, min_f, max_f, kappa_f) = match dir {
            "contraction" => (
                "contraction.threshold_mean_volts",
                "contraction.threshold_sd_volts",
                "contraction.threshold_min_volts",
                "contraction.threshold_max_volts",
                "contraction.kappa_volts",
            ),
            _ => (
                "expansion.threshold_mean_volts",
                "expansion.threshold_sd_volts",
                "expansion.threshold_min_volts",
                "expansion.threshold_max_volts",
                "expansion.kappa_volts",
            ),
        };
        for (field, v) in [
            (mean_f, self.threshold_mean_volts),
            (sd_f, self.threshold_sd_volts),
            (min_f, self.threshold_min_volts),
            (max_f, self.threshold_max_volts),
            (kappa_f, self.kappa_volts),
        ] {
            check_magnitude(field, v, bad)?;
        }
        let in_range = |field: &'static str, v: f64| {
            if v > 0.0 && v <= vmax {
                Ok(())
            } else {
                Err(bad(
                    field,
                    format!("must be in (0, vmax_volts = {vmax}], got {v}"),
                ))
            }
        };
        in_range(min_f, self.threshold_min_volts)?;
        in_range(max_f, self.threshold_max_volts)?;
        if self.threshold_max_volts < self.threshold_min_volts {
            return Err(bad(
                max_f,
                format!(
                    "must be >= threshold_min_volts ({}), got {}",
                    self.threshold_min_volts, self.threshold_max_volts
                ),
            ));
        }
        if self.threshold_mean_volts < self.threshold_min_volts
            || self.threshold_mean_volts > self.threshold_max_volts
        {
            return Err(bad(
                mean_f,
                format!(
                    "must be within [threshold_min_volts, threshold_max_volts] = [{}, {}], got {}",
                    self.threshold_min_volts, self.threshold_max_volts, self.threshold_mean_volts
                ),
            ));
        }
        if self.threshold_sd_volts < 0.0 {
            return Err(bad(
                sd_f,
                format!("must be >= 0, got {}", self.threshold_sd_volts),
            ));
        }
        if self.kappa_volts < MIN_KAPPA_VOLTS {
            return Err(bad(
                kappa_f,
                format!("must be >= {MIN_KAPPA_VOLTS}, got {}", self.kappa_volts),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_text() -> &'static str {
        DEFAULT_CRYSTAL_TOML
    }

    /// Replaces the line starting with `key =` (first match after `section`).
    fn with_line(section: &str, key: &str, value: &str) -> String {
        let mut out = String::new();
        let mut in_section = section.is_empty();
        let mut done = false;
        for line in default_text().lines() {
            let t = line.trim_start();
            if t.starts_with('[') {
                in_section = t == format!("[{section}]");
            }
            if !done && in_section && t.starts_with(&format!("{key} =")) {
                out.push_str(&format!("{key} = {value}\n"));
                done = true;
            } else {
                out.push_str(line);
                out.push('\n');
            }
        }
        assert!(done, "key {key} not found in section [{section}]");
        out
    }

    fn invalid_field(text: &str) -> (String, &'static str, String) {
        match CrystalParams::from_toml_str(text, "test.toml") {
            Err(CrystalError::Invalid {
                origin,
                field,
                reason,
            }) => (origin, field, reason),
            other => panic!("expected an invalid field, got {other:?}"),
        }
    }

    #[test]
    fn both_example_files_parse() {
        let a = CrystalParams::default_crystal();
        let b = CrystalParams::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/crystal-b.toml"),
        )
        .unwrap();
        assert_eq!(a.name, "default");
        assert_ne!(a, b);
        // crystal-b is meant to be clearly different in every group
        assert_ne!(a.stroke_um, b.stroke_um);
        assert_ne!(a.contraction, b.contraction);
        assert_ne!(a.expansion, b.expansion);
        assert_ne!(a.thermal, b.thermal);
        assert_ne!(a.sensor, b.sensor);
        assert_ne!(a.domain_seed, b.domain_seed);
    }

    #[test]
    fn example_crystals_put_the_paper_reference_inside_the_stroke() {
        let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
        let files = ["crystal-b.toml", "heldout/c1.toml", "heldout/c2.toml"]
            .into_iter()
            .chain(["heldout/c3.toml", "heldout/c4.toml", "heldout/c5.toml"]);
        let loaded = files
            .map(|f| CrystalParams::load(&examples.join(f)).unwrap_or_else(|e| panic!("{f}: {e}")));
        let all: Vec<CrystalParams> = std::iter::once(CrystalParams::default_crystal())
            .chain(loaded)
            .collect();
        // the held-out files are other crystals, not copies of one another
        for (i, a) in all.iter().enumerate() {
            for b in &all[i + 1..] {
                assert_ne!(a.name, b.name);
                assert_ne!(a.domain_seed, b.domain_seed, "{} and {}", a.name, b.name);
            }
        }
        for p in all {
            assert!(
                p.stroke_um() > 100.0 * 1.2,
                "{}: stroke {}",
                p.name,
                p.stroke_um()
            );
            assert!(p.expansion.threshold_mean_volts > p.contraction.threshold_mean_volts);
        }
    }

    #[test]
    fn toml_round_trips() {
        let p = CrystalParams::default_crystal();
        let text = p.to_toml_string();
        let q = CrystalParams::from_toml_str(&text, "roundtrip.toml").unwrap();
        assert_eq!(p, q);
    }

    #[test]
    fn defaults_apply_for_vmax_interval_and_initial_fraction() {
        let text: String = default_text()
            .lines()
            .filter(|l| {
                !l.starts_with("vmax_volts")
                    && !l.starts_with("min_interval_ms")
                    && !l.starts_with("initial_contracted_fraction")
            })
            .map(|l| format!("{l}\n"))
            .collect();
        let p = CrystalParams::from_toml_str(&text, "t.toml").unwrap();
        assert_eq!(p.vmax_volts, 400.0);
        assert_eq!(p.min_interval_ms, 500);
        assert_eq!(p.initial_contracted_fraction, 0.0);
    }

    #[test]
    fn unknown_key_is_rejected_naming_key_and_file() {
        let text = with_line("thermal", "ambient_c", "25.0\nfan_rpm = 3000");
        match CrystalParams::from_toml_str(&text, "lab.toml") {
            Err(CrystalError::Parse { origin, message }) => {
                assert_eq!(origin, "lab.toml");
                assert!(message.contains("fan_rpm"), "{message}");
            }
            other => panic!("expected parse error, got {other:?}"),
        }
    }

    #[test]
    fn validation_errors_name_file_and_field() {
        let cases: &[(&str, &str, &str, &str)] = &[
            ("", "stroke_um", "-150.0", "stroke_um"),
            ("", "stroke_um", "nan", "stroke_um"),
            ("", "vmax_volts", "inf", "vmax_volts"),
            ("", "min_interval_ms", "0", "min_interval_ms"),
            ("", "domains", "0", "domains"),
            ("", "name", "\"two words\"", "name"),
            (
                "",
                "initial_contracted_fraction",
                "1.5",
                "initial_contracted_fraction",
            ),
            ("", "weight_spread", "1.0", "weight_spread"),
            (
                "contraction",
                "threshold_min_volts",
                "0.0",
                "contraction.threshold_min_volts",
            ),
            (
                "contraction",
                "threshold_max_volts",
                "450.0",
                "contraction.threshold_max_volts",
            ),
            (
                "expansion",
                "threshold_max_volts",
                "401.0",
                "expansion.threshold_max_volts",
            ),
            (
                "expansion",
                "threshold_mean_volts",
                "-inf",
                "expansion.threshold_mean_volts",
            ),
            (
                "expansion",
                "threshold_sd_volts",
                "-1.0",
                "expansion.threshold_sd_volts",
            ),
            ("expansion", "kappa_volts", "0.0", "expansion.kappa_volts"),
            ("pulse", "jitter_fraction", "-0.01", "pulse.jitter_fraction"),
            ("thermal", "cooling_tau_s", "0.0", "thermal.cooling_tau_s"),
            ("thermal", "shift_um_per_k", "nan", "thermal.shift_um_per_k"),
            ("sensor", "resolution_um", "0.0", "sensor.resolution_um"),
            ("sensor", "noise_sd_um", "-0.1", "sensor.noise_sd_um"),
            (
                "ageing",
                "pin_probability_per_v2",
                "-1e-9",
                "ageing.pin_probability_per_v2",
            ),
        ];
        for (section, key, value, field) in cases {
            let (origin, got, reason) = invalid_field(&with_line(section, key, value));
            assert_eq!(origin, "test.toml");
            assert_eq!(got, *field, "{key} = {value}: {reason}");
            let msg = CrystalParams::from_toml_str(&with_line(section, key, value), "test.toml")
                .unwrap_err()
                .to_string();
            assert!(msg.starts_with("test.toml: field "), "{msg}");
            assert!(msg.contains(field), "{msg}");
        }
    }

    #[test]
    fn negative_interval_is_a_parse_error_naming_the_key() {
        let text = with_line("", "min_interval_ms", "-500");
        let msg = CrystalParams::from_toml_str(&text, "lab.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.starts_with("lab.toml: "), "{msg}");
        assert!(msg.contains("min_interval_ms"), "{msg}");
    }

    #[test]
    fn magnitudes_that_overflow_the_model_are_rejected() {
        // inputs of the crystal_file fuzz target (fuzz/) that validated and
        // then gave an infinite or NaN reading, temperature or clock
        let cases: &[(&str, &str, &str, &str)] = &[
            // V^2 overflows: infinite temperature and reading
            ("", "vmax_volts", "1e200", "vmax_volts"),
            ("", "stroke_um", "1.7e308", "stroke_um"),
            ("sensor", "noise_sd_um", "1e308", "sensor.noise_sd_um"),
            // the reading is divided by the resolution before rounding
            ("sensor", "resolution_um", "5e-324", "sensor.resolution_um"),
            ("sensor", "resolution_um", "1e-10", "sensor.resolution_um"),
            (
                "thermal",
                "heating_k_per_v2",
                "1e305",
                "thermal.heating_k_per_v2",
            ),
            (
                "thermal",
                "shift_um_per_k",
                "-1e300",
                "thermal.shift_um_per_k",
            ),
            ("thermal", "ambient_c", "1.7e308", "thermal.ambient_c"),
            ("expansion", "kappa_volts", "1e10", "expansion.kappa_volts"),
            // the ready time overflowed u64 after three pulses
            (
                "",
                "min_interval_ms",
                "9223372036854775807",
                "min_interval_ms",
            ),
        ];
        for (section, key, value, field) in cases {
            let (_, got, reason) = invalid_field(&with_line(section, key, value));
            assert_eq!(got, *field, "{key} = {value}: {reason}");
        }
        // the bounds themselves are allowed
        let text = with_line("", "min_interval_ms", "1000000000");
        let text = text.replace("resolution_um = 0.05", "resolution_um = 1e-9");
        CrystalParams::from_toml_str(&text, "t.toml").unwrap();
    }

    #[test]
    fn load_of_missing_file_names_the_path() {
        let msg = CrystalParams::load(Path::new("/nonexistent/crystal-x.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("/nonexistent/crystal-x.toml"), "{msg}");
    }
}

//! A controller as a file holds it: its parameters by name and, optionally,
//! the law they were tuned under (`law = "threshold"`). `tune` and
//! `campaign report` write the delivered controller this way
//! (`DIR/controller.toml`), so a lab that re-runs it with `simulate --params`
//! runs the law it was tuned under: the parameters of every law have the
//! same names, and without the law a threshold-tuned controller ran under
//! the paper's law and cost 1.01-1.30x what the report said (RESULTS.md,
//! "Under the peer protocol, with the threshold law"). A thermal-law
//! controller tuned on a rig also carries the drift the rig's model fitted
//! (`drift = { decay = .., um_per_v2 = .. }`): its confirmed re-runs ran
//! with it, and a re-run reproduces them only with it.

use std::path::Path;

use anyhow::Context;
use twintune_control::{ControllerParams, LawKind, LoopConfig, ParamTable, ThermalDrift};

use crate::exit::InputContext;

/// A params file, read: the law it names (none in a file written by hand
/// or before laws), the rig's drift it was confirmed with (thermal law
/// only) and its values by name.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamsFile {
    pub law: Option<LawKind>,
    pub drift: Option<ThermalDrift>,
    pub table: ParamTable,
}

impl ParamsFile {
    /// Parses the TOML text of a params file; errors name the key.
    pub fn parse(text: &str) -> anyhow::Result<ParamsFile> {
        let doc: toml::Table = text.parse()?;
        let mut law = None;
        let mut drift = None;
        let mut table = ParamTable::new();
        for (key, value) in doc {
            if key == "drift" {
                let d: ThermalDrift = value.try_into().context(
                    "drift must be a table { decay = .., um_per_v2 = .. } (the rig's measured drift)",
                )?;
                if let Some((field, message)) = d.invalid() {
                    anyhow::bail!("{field} {message}");
                }
                drift = Some(d);
                continue;
            }
            if key == "law" {
                let name = value
                    .as_str()
                    .with_context(|| format!("law must be a string (a law's name), got {value}"))?;
                law = Some(name.parse::<LawKind>().context("law")?);
                continue;
            }
            let v = match &value {
                toml::Value::Float(f) => *f,
                toml::Value::Integer(i) => *i as f64,
                other => anyhow::bail!("{key} must be a number, got {other}"),
            };
            table.insert(key, v);
        }
        if drift.is_some() && law != Some(LawKind::Thermal) {
            anyhow::bail!("drift is the thermal law's: the file must say law = \"thermal\"");
        }
        Ok(ParamsFile { law, drift, table })
    }

    /// The parameters under the law of `cfg`, after settling that law with
    /// the file's: a file's law is taken where the command was given none
    /// (`asked` is `None`), and one that contradicts the law asked for is
    /// refused rather than silently run under the other law. The file's
    /// drift is taken where the command's loop has none.
    pub fn params_for(
        &self,
        cfg: &mut LoopConfig,
        asked: Option<&str>,
    ) -> anyhow::Result<ControllerParams> {
        if let Some(law) = self.law {
            match asked {
                Some(by) if law != cfg.law.kind => anyhow::bail!(
                    "the file's parameters were tuned under the {law} law, but {by} asks for \
                     the {} law: make them agree, or drop the file's `law` line to run these \
                     values under the {} law",
                    cfg.law.kind,
                    cfg.law.kind
                ),
                _ => cfg.law.kind = law,
            }
        }
        if cfg.law.kind == LawKind::Thermal && cfg.law.drift.is_none() {
            cfg.law.drift = self.drift;
        }
        Ok(ControllerParams::from_table(cfg.law.kind, &self.table)?)
    }
}

/// Reads `path` and settles the law with [`ParamsFile::params_for`]; errors
/// name the file.
pub fn read_params(
    path: &Path,
    cfg: &mut LoopConfig,
    asked: Option<&str>,
) -> anyhow::Result<ControllerParams> {
    let what = || format!("params file {}", path.display());
    let text = std::fs::read_to_string(path).input(what())?;
    ParamsFile::parse(&text)
        .and_then(|f| f.params_for(cfg, asked))
        .input(what())
}

/// The TOML of a params file that names its law: `header` as comment lines,
/// then `law`, the drift the controller ran with (if any), and the values
/// in the law's order (`{:?}` keeps every digit, so the file reads back to
/// the same values).
pub fn controller_toml(
    header: &str,
    params: &ControllerParams,
    drift: Option<ThermalDrift>,
) -> String {
    let mut s = String::new();
    for line in header.lines() {
        s.push_str("# ");
        s.push_str(line);
        s.push('\n');
    }
    s.push_str(&format!("law = \"{}\"\n", params.law()));
    if let Some(d) = drift.filter(|_| params.law() == LawKind::Thermal) {
        s.push_str(&format!(
            "drift = {{ decay = {:?}, um_per_v2 = {:?} }}\n",
            d.decay, d.um_per_v2
        ));
    }
    for (name, v) in params.iter() {
        s.push_str(&format!("{name} = {v:?}\n"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(text: &str) -> ParamsFile {
        ParamsFile::parse(text).unwrap()
    }

    const PAPER: &str = "kp_c = 1.8\nki_c = 266.78\nkp_e = 2.075\nki_e = 22.165\n\
                         eps_c = 0.66\neps_e = 0.43\nsigma_c = 0\nsigma_e = 0.0\n";

    /// What must hold: a file without `law` runs the law the command was
    /// given (the paper's by default), as every params file before laws did.
    #[test]
    fn a_file_without_a_law_runs_the_commands_law() {
        let f = file(PAPER);
        assert_eq!(f.law, None);
        let mut cfg = LoopConfig::default();
        let p = f.params_for(&mut cfg, None).unwrap();
        assert_eq!((p.law(), cfg.law.kind), (LawKind::Paper, LawKind::Paper));
        cfg.law.kind = LawKind::Threshold;
        let p = f.params_for(&mut cfg, Some("--law")).unwrap();
        assert_eq!(p.law(), LawKind::Threshold);
        assert_eq!(p.get("sigma_c"), Some(0.0));
    }

    /// What must hold: a file's law is run where the command names none,
    /// and a contradiction is refused naming both laws and what asked.
    #[test]
    fn a_files_law_is_taken_unless_contradicted() {
        let f = file(&format!("law = \"threshold\"\n{PAPER}"));
        let mut cfg = LoopConfig::default();
        let p = f.params_for(&mut cfg, None).unwrap();
        assert_eq!(
            (p.law(), cfg.law.kind),
            (LawKind::Threshold, LawKind::Threshold)
        );
        // the same law asked for explicitly agrees
        let mut cfg = LoopConfig::default();
        cfg.law.kind = LawKind::Threshold;
        assert!(f.params_for(&mut cfg, Some("--law")).is_ok());
        let mut cfg = LoopConfig::default();
        let e = f
            .params_for(&mut cfg, Some("--law"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("threshold law") && e.contains("--law asks for the paper law"),
            "{e}"
        );
        assert_eq!(
            cfg.law.kind,
            LawKind::Paper,
            "a refused file changes nothing"
        );
    }

    /// What must hold: a bad `law` or a non-number names the key.
    #[test]
    fn bad_entries_name_their_key() {
        let e = format!(
            "{:#}",
            ParamsFile::parse(&format!("law = \"pid\"\n{PAPER}")).unwrap_err()
        );
        assert!(e.starts_with("law") && e.contains("pid"), "{e}");
        let e = ParamsFile::parse(&format!("law = 3\n{PAPER}"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("law must be a string"), "{e}");
        let e = ParamsFile::parse("kp_c = \"big\"").unwrap_err().to_string();
        assert!(e.contains("kp_c must be a number"), "{e}");
        // a parameter the law lacks is the law's to refuse, by name
        let f = file(&format!("law = \"threshold\"\n{PAPER}gain = 1.0\n"));
        let e = f
            .params_for(&mut LoopConfig::default(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gain"), "{e}");
    }

    /// What must hold: what `controller_toml` writes reads back to the same
    /// law and the same values, bit for bit.
    #[test]
    fn a_written_controller_reads_back_exactly() {
        let values = vec![1.0 / 3.0, 266.78, 2.075, 22.165, 0.66, 0.43, 1e-17, 0.0];
        let p = ControllerParams::new(LawKind::Threshold, values).unwrap();
        let text = controller_toml("campaign c1\nJ 20000", &p, None);
        assert!(
            text.starts_with("# campaign c1\n# J 20000\nlaw = \"threshold\"\n"),
            "{text}"
        );
        let back = file(&text);
        assert_eq!(back.law, Some(LawKind::Threshold));
        let q = back.params_for(&mut LoopConfig::default(), None).unwrap();
        assert_eq!(q, p);
    }

    /// What must hold: a thermal controller's drift is written, read back
    /// bit for bit and run; the command's own drift wins; a drift under
    /// another law, or out of range, is refused naming it.
    #[test]
    fn a_thermal_controllers_drift_travels_with_it() {
        let p = ControllerParams::new(
            LawKind::Thermal,
            vec![1.8, 266.78, 2.075, 22.165, 0.66, 0.43, 0.0, 0.0],
        )
        .unwrap();
        let d = ThermalDrift {
            decay: 0.8561,
            um_per_v2: -1.0 / 3.0 * 1e-5,
        };
        let text = controller_toml("c", &p, Some(d));
        let back = file(&text);
        assert_eq!(back.drift, Some(d), "{text}");
        let mut cfg = LoopConfig::default();
        assert_eq!(back.params_for(&mut cfg, None).unwrap(), p);
        assert_eq!(cfg.law.drift, Some(d), "the file's drift is run");
        let own = ThermalDrift {
            decay: 0.5,
            um_per_v2: -1e-6,
        };
        let mut cfg = LoopConfig::default();
        cfg.law.drift = Some(own);
        back.params_for(&mut cfg, None).unwrap();
        assert_eq!(cfg.law.drift, Some(own), "the command's drift wins");
        // a paper-law controller has none to write
        let paper = ControllerParams::new(LawKind::Paper, p.values().to_vec()).unwrap();
        assert!(!controller_toml("c", &paper, Some(d)).contains("drift"));
        let refused = |text: &str| format!("{:#}", ParamsFile::parse(text).unwrap_err());
        let e = refused(&format!(
            "drift = {{ decay = 0.5, um_per_v2 = 1e-6 }}\n{PAPER}"
        ));
        assert!(e.contains("drift is the thermal law's"), "{e}");
        let e = refused(&format!(
            "law = \"thermal\"\ndrift = {{ decay = 1.5, um_per_v2 = 1e-6 }}\n{PAPER}"
        ));
        assert!(e.contains("drift.decay"), "{e}");
        let e = refused(&format!("law = \"thermal\"\ndrift = 3\n{PAPER}"));
        assert!(e.contains("drift must be a table"), "{e}");
    }
}

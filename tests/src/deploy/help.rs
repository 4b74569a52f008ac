//! `twintune ... --help` parsed into its flags (and whether each takes a
//! value), subcommands and the env vars it names; each run once and cached.

use crate::twintune_bin;
use std::collections::{BTreeSet, HashMap};
use std::process::Command;
use std::sync::{Arc, Mutex, OnceLock};

#[derive(Default)]
pub struct Help {
    /// `--flag` (and `-x`) -> whether it takes a value.
    pub flags: HashMap<String, bool>,
    pub subcommands: BTreeSet<String>,
    pub envs: BTreeSet<String>,
}

pub fn parse_help(text: &str) -> Help {
    let mut h = Help::default();
    let mut section = "";
    for line in text.lines() {
        if !line.starts_with(' ') && line.ends_with(':') {
            section = line.trim_end_matches(':');
            continue;
        }
        let indent = line.len() - line.trim_start().len();
        let t = line.trim_start();
        if section == "Commands"
            && indent == 2
            && let Some(name) = t.split_whitespace().next()
        {
            h.subcommands.insert(name.to_string());
        }
        // Option lines are indented 2 (`-h, --help`) or 6 (`--listen <LISTEN>`);
        // wrapped descriptions are indented further.
        if section.ends_with("Options") && indent <= 6 && t.starts_with('-') {
            for spec in t.split("  ").next().unwrap_or("").split(", ") {
                let mut words = spec.split_whitespace();
                let Some(flag) = words.next() else { continue };
                let (flag, inline) = match flag.split_once('=') {
                    Some((f, _)) => (f, true),
                    None => (flag, false),
                };
                let takes = inline
                    || words
                        .next()
                        .is_some_and(|w| w.starts_with('<') || w.starts_with('['));
                h.flags.insert(flag.to_string(), takes);
            }
        }
    }
    let mut rest = text;
    while let Some(i) = rest.find("[env: ") {
        rest = &rest[i + 6..];
        let end = rest.find(['=', ']']).unwrap_or(rest.len());
        h.envs.insert(rest[..end].trim().to_string());
    }
    h
}

/// Subcommand path -> its parsed --help (None: no such subcommand).
pub type HelpCache = Mutex<HashMap<Vec<String>, Option<Arc<Help>>>>;

/// `twintune <path> --help`, parsed; None when the subcommand does not exist.
pub fn help(path: &[String]) -> Option<Arc<Help>> {
    static CACHE: OnceLock<HelpCache> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(h) = cache.lock().unwrap().get(path) {
        return h.clone();
    }
    let out = Command::new(twintune_bin())
        .args(path)
        .arg("--help")
        .output()
        .expect("running twintune --help");
    let h = out
        .status
        .success()
        .then(|| Arc::new(parse_help(&String::from_utf8_lossy(&out.stdout))));
    cache.lock().unwrap().insert(path.to_vec(), h.clone());
    h
}

pub fn top_help() -> Arc<Help> {
    help(&[]).expect("`twintune --help` runs")
}

/// Every env var any subcommand's --help names.
pub fn binary_envs() -> BTreeSet<String> {
    let mut envs = top_help().envs.clone();
    for sub in &top_help().subcommands {
        if let Some(h) = help(std::slice::from_ref(sub)) {
            envs.extend(h.envs.iter().cloned());
        }
    }
    envs
}

//! A home-made reader of the deployment files under deploy/ for
//! `tests/deploy.rs`: the YAML documents, the kustomizations followed by hand
//! ([`k8s`]), the binary's `--help` parsed into flags, subcommands and env vars
//! ([`help`]), and every run of the binary the files describe
//! ([`invocations`]). No docker or kubectl. Paths are relative to the
//! repository root, with `/` separators.

pub mod help;
pub mod invocations;
pub mod k8s;

use crate::workspace_file;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use yaml_rust2::{Yaml, YamlLoader};

pub use help::*;
pub use invocations::*;
pub use k8s::*;

/// The repository name (last path segment) of the project's own image.
pub const PROJECT_IMAGE: &str = "twintune";
pub const COMPOSE: &str = "deploy/compose.yaml";
pub const UNIT: &str = "deploy/systemd/twintune-rig-agent.service";
pub const UNIT_ENV: &str = "deploy/systemd/twintune-rig-agent.env";

// ---------------------------------------------------------------- loading

pub struct Doc {
    /// Relative to the repository root, e.g. `deploy/k8s/base/worker.yaml`.
    pub file: String,
    pub yaml: Yaml,
}

pub struct Deploy {
    pub docs: Vec<Doc>,
    pub parse_errors: Vec<String>,
    /// Every file under deploy/, relative to the repository root.
    pub files: BTreeSet<String>,
}

pub fn repo_root() -> PathBuf {
    workspace_file("")
}

pub fn rel(p: &Path) -> String {
    p.strip_prefix(repo_root())
        .unwrap_or(p)
        .to_string_lossy()
        .replace('\\', "/")
}

pub fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out);
        } else {
            out.push(p);
        }
    }
}

pub fn is_yaml(f: &str) -> bool {
    f.ends_with(".yaml") || f.ends_with(".yml")
}

pub fn deploy() -> &'static Deploy {
    static D: OnceLock<Deploy> = OnceLock::new();
    D.get_or_init(|| {
        let mut paths = Vec::new();
        walk(&workspace_file("deploy"), &mut paths);
        let mut docs = Vec::new();
        let mut parse_errors = Vec::new();
        let mut files = BTreeSet::new();
        for p in paths {
            let file = rel(&p);
            files.insert(file.clone());
            if !is_yaml(&file) {
                continue;
            }
            let text =
                std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("reading {file}: {e}"));
            match YamlLoader::load_from_str(&text) {
                Ok(ys) => docs.extend(ys.into_iter().filter(|y| !y.is_null()).map(|yaml| Doc {
                    file: file.clone(),
                    yaml,
                })),
                Err(e) => parse_errors.push(format!("{file}: not YAML: {e}")),
            }
        }
        Deploy {
            docs,
            parse_errors,
            files,
        }
    })
}

pub fn read(file: &str) -> String {
    std::fs::read_to_string(repo_root().join(file))
        .unwrap_or_else(|e| panic!("reading {file}: {e}"))
}

pub fn exists(file: &str) -> bool {
    deploy().files.contains(file) || repo_root().join(file).exists()
}

/// `a/b/../c` -> `a/c`, on the relative paths used throughout.
pub fn normalize(p: &str) -> String {
    let mut parts: Vec<&str> = Vec::new();
    for seg in p.split('/') {
        match seg {
            "" | "." => {}
            ".." => {
                parts.pop();
            }
            s => parts.push(s),
        }
    }
    parts.join("/")
}

pub fn join(dir: &str, p: &str) -> String {
    normalize(&format!("{dir}/{p}"))
}

pub fn dir_of(file: &str) -> String {
    file.rsplit_once('/')
        .map(|(d, _)| d.to_string())
        .unwrap_or_default()
}

pub fn problems_empty(what: &str, mut problems: Vec<String>) {
    // the same base seen from two kustomizations reports the same line twice
    problems.sort();
    problems.dedup();
    assert!(
        problems.is_empty(),
        "{what}: {} problem(s):\n  {}",
        problems.len(),
        problems.join("\n  ")
    );
}

// ---------------------------------------------------------------- yaml helpers

pub fn scalar(y: &Yaml) -> Option<String> {
    match y {
        Yaml::String(s) | Yaml::Real(s) => Some(s.clone()),
        Yaml::Integer(i) => Some(i.to_string()),
        Yaml::Boolean(b) => Some(b.to_string()),
        _ => None,
    }
}

pub fn items(y: &Yaml) -> &[Yaml] {
    y.as_vec().map(|v| v.as_slice()).unwrap_or(&[])
}

pub fn entries(y: &Yaml) -> Vec<(String, &Yaml)> {
    y.as_hash()
        .map(|h| {
            h.iter()
                .filter_map(|(k, v)| scalar(k).map(|k| (k, v)))
                .collect()
        })
        .unwrap_or_default()
}

pub fn str_list(y: &Yaml) -> Vec<String> {
    match y {
        Yaml::Array(v) => v.iter().filter_map(scalar).collect(),
        Yaml::String(s) => s.split_whitespace().map(str::to_string).collect(),
        _ => Vec::new(),
    }
}

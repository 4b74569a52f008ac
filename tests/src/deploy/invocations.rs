//! Every run of the binary the deployment files describe (container args and
//! exec probes, compose commands and healthchecks, the systemd unit's
//! ExecStart with its env file), and the check of one argv against the
//! binary's `--help`.

use super::help::{help, top_help};
use super::k8s::objects;
use super::{
    COMPOSE, PROJECT_IMAGE, UNIT, UNIT_ENV, deploy, entries, exists, read, scalar, str_list,
};
use std::collections::BTreeMap;
use yaml_rust2::Yaml;

/// One run of the binary named in a manifest: where, and its arguments after
/// the binary (the subcommand first).
pub struct Invocation {
    pub loc: String,
    pub argv: Vec<String>,
}

impl Invocation {
    /// Values of `--flag V` / `--flag=V`.
    pub fn flag_values(&self, flag: &str) -> Vec<String> {
        let mut out = Vec::new();
        for (i, a) in self.argv.iter().enumerate() {
            if a == flag {
                if let Some(v) = self.argv.get(i + 1) {
                    out.push(v.clone());
                }
            } else if let Some(v) = a.strip_prefix(&format!("{flag}=")) {
                out.push(v.to_string());
            }
        }
        out
    }

    /// Ports this invocation listens on (`--listen` / `--metrics` `HOST:PORT`).
    pub fn listen_ports(&self) -> Vec<u16> {
        ["--listen", "--metrics"]
            .iter()
            .flat_map(|f| self.flag_values(f))
            .filter_map(|v| v.rsplit_once(':').and_then(|(_, p)| p.parse().ok()))
            .collect()
    }
}

pub fn is_project_image(image: &str) -> bool {
    image_repo(image).rsplit('/').next() == Some(PROJECT_IMAGE)
}

/// `registry/repo:tag@digest` -> (`registry/repo`, tag, has digest).
pub fn split_image(image: &str) -> (String, Option<String>, bool) {
    let (name, digest) = match image.split_once('@') {
        Some((n, _)) => (n, true),
        None => (image, false),
    };
    let slash = name.rfind('/').map(|i| i + 1).unwrap_or(0);
    match name[slash..].rfind(':') {
        Some(c) => (
            name[..slash + c].to_string(),
            Some(name[slash + c + 1..].to_string()),
            digest,
        ),
        None => (name.to_string(), None, digest),
    }
}

pub fn image_repo(image: &str) -> String {
    let repo = split_image(image).0;
    let repo = repo.strip_prefix("docker.io/").unwrap_or(&repo);
    repo.strip_prefix("library/").unwrap_or(repo).to_string()
}

/// The argv after the binary when `cmd` runs twintune: the container's args
/// when the image's ENTRYPOINT (twintune) is kept, or a command that names it.
pub fn twintune_argv(cmd: &[String], project: bool) -> Option<Vec<String>> {
    match cmd.first() {
        Some(first) if first == "twintune" || first.ends_with("/twintune") => {
            Some(cmd[1..].to_vec())
        }
        _ if project => Some(cmd.to_vec()),
        _ => None,
    }
}

pub fn compose() -> Option<&'static Yaml> {
    deploy()
        .docs
        .iter()
        .find(|d| d.file == COMPOSE)
        .map(|d| &d.yaml)
}

pub fn compose_services() -> Vec<(String, &'static Yaml)> {
    compose()
        .map(|c| entries(&c["services"]))
        .unwrap_or_default()
}

/// `KEY=VALUE` lines of an env file (quotes around the value removed).
pub fn env_file(path: &str) -> BTreeMap<String, String> {
    read(path)
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().trim_matches('"').to_string()))
        .collect()
}

/// `Key=Value` lines of the systemd unit, every value of repeated keys.
pub fn unit_directives() -> Vec<(String, String)> {
    read(UNIT)
        .lines()
        .map(str::trim)
        .filter(|l| {
            !l.is_empty() && !l.starts_with('#') && !l.starts_with(';') && !l.starts_with('[')
        })
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

pub fn unit_value(key: &str) -> Vec<String> {
    unit_directives()
        .into_iter()
        .filter(|(k, _)| k == key)
        .map(|(_, v)| v)
        .collect()
}

/// Names in `${NAME}` and whole-word `$NAME` of an ExecStart line.
pub fn unit_vars(line: &str) -> Vec<String> {
    line.split_whitespace()
        .filter_map(|w| {
            w.strip_prefix("${")
                .and_then(|r| r.strip_suffix('}'))
                .or_else(|| w.strip_prefix('$'))
                .map(str::to_string)
        })
        .collect()
}

/// Every run of the binary the deployment files describe.
pub fn invocations() -> Vec<Invocation> {
    let mut out = Vec::new();
    for o in objects() {
        for (path, c) in o.containers() {
            let image = scalar(&c["image"]).unwrap_or_default();
            let project = is_project_image(&image);
            let mut cmd = str_list(&c["command"]);
            cmd.extend(str_list(&c["args"]));
            let loc = format!("{}: {path}", o.loc());
            if let Some(argv) = twintune_argv(&cmd, project) {
                out.push(Invocation {
                    loc: format!("{loc}.args"),
                    argv,
                });
            }
            for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
                let cmd = str_list(&c[probe]["exec"]["command"]);
                if let Some(argv) = twintune_argv(&cmd, false) {
                    out.push(Invocation {
                        loc: format!("{loc}.{probe}.exec.command"),
                        argv,
                    });
                }
            }
        }
    }
    for (name, s) in compose_services() {
        let image = scalar(&s["image"]).unwrap_or_default();
        let project = is_project_image(&image);
        let mut cmd = str_list(&s["entrypoint"]);
        cmd.extend(str_list(&s["command"]));
        if let Some(argv) = twintune_argv(&cmd, project) {
            out.push(Invocation {
                loc: format!("{COMPOSE}: services.{name}.command"),
                argv,
            });
        }
        let test = str_list(&s["healthcheck"]["test"]);
        if test.first().map(String::as_str) == Some("CMD")
            && let Some(argv) = twintune_argv(&test[1..], false)
        {
            out.push(Invocation {
                loc: format!("{COMPOSE}: services.{name}.healthcheck.test"),
                argv,
            });
        }
    }
    if exists(UNIT) {
        let env = if exists(UNIT_ENV) {
            env_file(UNIT_ENV)
        } else {
            BTreeMap::new()
        };
        for line in unit_value("ExecStart") {
            let words: Vec<String> = line.split_whitespace().map(str::to_string).collect();
            let Some(argv) = twintune_argv(&words, false) else {
                continue;
            };
            // An unbraced $VAR alone is split into words by systemd: the
            // example env file's value is part of the command line.
            let argv = argv
                .into_iter()
                .flat_map(
                    |w| match w.strip_prefix('$').filter(|r| !r.starts_with('{')) {
                        Some(var) => env
                            .get(var)
                            .map(|v| v.split_whitespace().map(str::to_string).collect())
                            .unwrap_or_default(),
                        None => vec![w],
                    },
                )
                .collect();
            out.push(Invocation {
                loc: format!("{UNIT}: ExecStart (with {UNIT_ENV})"),
                argv,
            });
        }
    }
    out
}

/// Checks one argv against `twintune <subcommand...> --help`.
pub fn check_argv(inv: &Invocation, problems: &mut Vec<String>) {
    let Some(first) = inv.argv.first() else {
        problems.push(format!("{}: runs twintune with no subcommand", inv.loc));
        return;
    };
    let top = top_help();
    if !top.subcommands.contains(first) {
        problems.push(format!(
            "{}: `{first}` is not a twintune subcommand (`twintune --help` lists {:?})",
            inv.loc, top.subcommands
        ));
        return;
    }
    let mut path = vec![first.clone()];
    let mut i = 1;
    while i < inv.argv.len() {
        let tok = &inv.argv[i];
        let h = help(&path).expect("a listed subcommand has --help");
        if tok == "--" {
            break;
        }
        if tok.starts_with('-') && tok.len() > 1 {
            let (name, inline) = match tok.split_once('=') {
                Some((n, _)) => (n, true),
                None => (tok.as_str(), false),
            };
            match h.flags.get(name) {
                None => problems.push(format!(
                    "{}: `twintune {}` has no flag `{name}` (see `twintune {} --help`)",
                    inv.loc,
                    path.join(" "),
                    path.join(" ")
                )),
                Some(true) if !inline => {
                    if inv.argv.get(i + 1).is_none() {
                        problems.push(format!("{}: `{name}` needs a value", inv.loc));
                    }
                    i += 1;
                }
                Some(false) if inline => problems.push(format!(
                    "{}: `{name}` takes no value, given `{tok}`",
                    inv.loc
                )),
                _ => {}
            }
        } else if h.subcommands.contains(tok) {
            path.push(tok.clone());
        }
        i += 1;
    }
    // `campaign` and the like do nothing without a further subcommand.
    let h = help(&path).expect("a listed subcommand has --help");
    if !h.subcommands.is_empty() {
        problems.push(format!(
            "{}: `twintune {}` needs one of {:?}",
            inv.loc,
            path.join(" "),
            h.subcommands
        ));
    }
}

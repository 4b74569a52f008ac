//! The Kubernetes side of deploy/k8s: objects outside the kustomizations,
//! and what each kustomization root builds (objects through every base, the
//! Secrets and ConfigMaps its generators make), followed by hand.

use super::{Doc, deploy, dir_of, entries, exists, items, join, read, scalar, str_list};
use std::collections::{BTreeMap, BTreeSet};
use yaml_rust2::Yaml;

/// A Kubernetes object (a document with apiVersion and kind) outside any
/// kustomization.yaml.
pub struct Obj<'a> {
    pub file: &'a str,
    pub kind: String,
    pub name: String,
    pub y: &'a Yaml,
}

impl Obj<'_> {
    pub fn loc(&self) -> String {
        format!("{}: {} {}", self.file, self.kind, self.name)
    }

    /// The pod template of a workload.
    pub fn pod(&self) -> Option<&Yaml> {
        let t = match self.kind.as_str() {
            "Deployment" | "StatefulSet" | "DaemonSet" | "ReplicaSet" | "Job" => {
                &self.y["spec"]["template"]
            }
            "CronJob" => &self.y["spec"]["jobTemplate"]["spec"]["template"],
            "Pod" => self.y,
            _ => return None,
        };
        (!t.is_badvalue()).then_some(t)
    }

    pub fn pod_labels(&self) -> BTreeMap<String, String> {
        let Some(pod) = self.pod() else {
            return BTreeMap::new();
        };
        entries(&pod["metadata"]["labels"])
            .into_iter()
            .filter_map(|(k, v)| scalar(v).map(|v| (k, v)))
            .collect()
    }

    /// (field path, container) for every container and init container.
    pub fn containers(&self) -> Vec<(String, &Yaml)> {
        let Some(pod) = self.pod() else {
            return Vec::new();
        };
        let mut out = Vec::new();
        for list in ["initContainers", "containers"] {
            for c in items(&pod["spec"][list]) {
                let name = scalar(&c["name"]).unwrap_or_else(|| "?".into());
                out.push((format!("{list}[{name}]"), c));
            }
        }
        out
    }
}

pub fn is_kustomization(file: &str) -> bool {
    matches!(
        file.rsplit('/').next(),
        Some("kustomization.yaml" | "kustomization.yml" | "Kustomization")
    )
}

pub fn objects() -> Vec<Obj<'static>> {
    deploy()
        .docs
        .iter()
        .filter(|d| d.file.starts_with("deploy/k8s/") && !is_kustomization(&d.file))
        .filter_map(|d| {
            let kind = scalar(&d.yaml["kind"])?;
            scalar(&d.yaml["apiVersion"])?;
            Some(Obj {
                file: &d.file,
                kind,
                name: scalar(&d.yaml["metadata"]["name"]).unwrap_or_else(|| "?".into()),
                y: &d.yaml,
            })
        })
        .collect()
}

pub fn kustomizations() -> Vec<&'static Doc> {
    deploy()
        .docs
        .iter()
        .filter(|d| is_kustomization(&d.file))
        .collect()
}

pub fn kustomization_in(dir: &str) -> Option<&'static Doc> {
    kustomizations()
        .into_iter()
        .find(|d| dir_of(&d.file) == dir)
}

/// `name=path` or `path` of a generator's `files`.
pub fn generator_file(entry: &str) -> (&str, &str) {
    match entry.split_once('=') {
        Some((k, p)) => (k, p),
        None => (entry.rsplit('/').next().unwrap_or(entry), entry),
    }
}

/// A secretGenerator's `envs` file, or its committed `.example` template when
/// the real one holds secrets and is not in git.
pub fn env_file_or_example(path: &str) -> Option<String> {
    [path.to_string(), format!("{path}.example")]
        .into_iter()
        .find(|p| exists(p))
}

pub fn env_file_keys(path: &str) -> BTreeSet<String> {
    read(path)
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .filter_map(|l| l.split_once('=').map(|(k, _)| k.trim().to_string()))
        .collect()
}

/// What one kustomization root builds: its objects (through every base it
/// includes) and the Secrets and ConfigMaps its generators make.
pub struct Build {
    pub root: String,
    pub objects: Vec<Obj<'static>>,
    /// Secret name -> keys (None when they cannot be known).
    pub secrets: BTreeMap<String, Option<BTreeSet<String>>>,
    pub configmaps: BTreeSet<String>,
}

pub fn build(dir: &str) -> Build {
    let mut b = Build {
        root: dir.to_string(),
        objects: Vec::new(),
        secrets: BTreeMap::new(),
        configmaps: BTreeSet::new(),
    };
    let mut files = BTreeSet::new();
    collect(dir, &mut files, &mut b, &mut BTreeSet::new());
    b.objects = objects()
        .into_iter()
        .filter(|o| files.contains(o.file))
        .collect();
    for o in &b.objects {
        match o.kind.as_str() {
            "Secret" => {
                let keys = ["data", "stringData"]
                    .iter()
                    .flat_map(|f| entries(&o.y[*f]).into_iter().map(|(k, _)| k))
                    .collect();
                b.secrets.insert(o.name.clone(), Some(keys));
            }
            "ConfigMap" => {
                b.configmaps.insert(o.name.clone());
            }
            _ => {}
        }
    }
    b
}

pub fn collect(
    dir: &str,
    files: &mut BTreeSet<String>,
    b: &mut Build,
    seen: &mut BTreeSet<String>,
) {
    if !seen.insert(dir.to_string()) {
        return;
    }
    let Some(k) = kustomization_in(dir) else {
        return;
    };
    for r in str_list(&k.yaml["resources"]) {
        let p = join(dir, &r);
        if kustomization_in(&p).is_some() {
            collect(&p, files, b, seen);
        } else {
            files.insert(p);
        }
    }
    for g in items(&k.yaml["secretGenerator"]) {
        let Some(name) = scalar(&g["name"]) else {
            continue;
        };
        let mut keys = BTreeSet::new();
        for e in str_list(&g["envs"]) {
            if let Some(f) = env_file_or_example(&join(dir, &e)) {
                keys.extend(env_file_keys(&f));
            }
        }
        for f in str_list(&g["files"]) {
            keys.insert(generator_file(&f).0.to_string());
        }
        for l in str_list(&g["literals"]) {
            keys.insert(l.split_once('=').map(|(k, _)| k).unwrap_or(&l).to_string());
        }
        b.secrets.insert(name, Some(keys));
    }
    for g in items(&k.yaml["configMapGenerator"]) {
        if let Some(name) = scalar(&g["name"]) {
            b.configmaps.insert(name);
        }
    }
}

/// Kustomizations that no other kustomization includes: what a person applies.
pub fn roots() -> Vec<String> {
    let all: Vec<String> = kustomizations().iter().map(|d| dir_of(&d.file)).collect();
    let included: BTreeSet<String> = kustomizations()
        .iter()
        .flat_map(|d| {
            let dir = dir_of(&d.file);
            str_list(&d.yaml["resources"])
                .into_iter()
                .chain(str_list(&d.yaml["components"]))
                .map(move |r| join(&dir, &r))
        })
        .collect();
    all.into_iter().filter(|d| !included.contains(d)).collect()
}

/// A container's ports: numbers and names.
pub fn container_ports(c: &Yaml) -> (BTreeSet<i64>, BTreeMap<String, i64>) {
    let mut nums = BTreeSet::new();
    let mut names = BTreeMap::new();
    for p in items(&c["ports"]) {
        if let Some(n) = p["containerPort"].as_i64() {
            nums.insert(n);
            if let Some(name) = scalar(&p["name"]) {
                names.insert(name, n);
            }
        }
    }
    (nums, names)
}

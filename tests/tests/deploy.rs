//! The deployment files under deploy/ (Kubernetes kustomizations, compose,
//! the systemd unit, the Dockerfile) checked against each other and against
//! the real binary's `--help`, so that a renamed flag, a moved port or a typo
//! in a Secret key fails here rather than in a cluster. No docker or kubectl:
//! the YAML is parsed and the kustomizations are followed by hand
//! (`twintune_tests::deploy`). Needs `cargo build -p twintune` first (see twintune_tests::twintune_bin).

use std::collections::{BTreeMap, BTreeSet};
use twintune_tests::deploy::*;
use yaml_rust2::Yaml;

/// Third-party images allowed, by repository; each must carry a version tag.
const THIRD_PARTY: &[&str] = &[
    "redis",
    "otel/opentelemetry-collector",
    "otel/opentelemetry-collector-contrib",
    "jaegertracing/all-in-one",
    "jaegertracing/jaeger",
];
/// Read by the OpenTelemetry SDK rather than declared in clap, so not in --help.
const STANDARD_OTEL: &[&str] = &["OTEL_EXPORTER_OTLP_ENDPOINT", "OTEL_SERVICE_NAME"];
const DOCKERFILE: &str = "deploy/Dockerfile";

// ---------------------------------------------------------------- tests

#[test]
fn every_yaml_file_under_deploy_parses() {
    let d = deploy();
    let mut problems = d.parse_errors.clone();
    for f in d.files.iter().filter(|f| is_yaml(f)) {
        if !d.docs.iter().any(|doc| &doc.file == f)
            && !d.parse_errors.iter().any(|e| e.starts_with(f.as_str()))
        {
            problems.push(format!("{f}: holds no YAML document"));
        }
    }
    for must in [
        COMPOSE,
        "deploy/k8s/kustomization.yaml",
        "deploy/k8s/overlays/external-redis/kustomization.yaml",
    ] {
        if !d.files.contains(must) {
            problems.push(format!("{must}: missing"));
        }
    }
    problems_empty("YAML under deploy/", problems);
}

#[test]
fn images_are_the_project_image_or_pinned_third_party_ones() {
    let mut problems = Vec::new();
    // (location, image)
    let mut refs: Vec<(String, String)> = Vec::new();
    for o in objects() {
        for (path, c) in o.containers() {
            match scalar(&c["image"]) {
                Some(i) => refs.push((format!("{}: {path}.image", o.loc()), i)),
                None => problems.push(format!("{}: {path}.image: missing", o.loc())),
            }
        }
    }
    for (name, s) in compose_services() {
        match scalar(&s["image"]) {
            Some(i) => refs.push((format!("{COMPOSE}: services.{name}.image"), i)),
            None => problems.push(format!(
                "{COMPOSE}: services.{name}.image: missing (name the image, built or pulled)"
            )),
        }
    }
    let mut project: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for (loc, image) in &refs {
        let (_, tag, digest) = split_image(image);
        if is_project_image(image) {
            project.entry(image.clone()).or_default().push(loc.clone());
            continue;
        }
        let repo = image_repo(image);
        if !THIRD_PARTY.contains(&repo.as_str()) {
            problems.push(format!(
                "{loc}: `{image}` is neither the project image `{PROJECT_IMAGE}` nor one of {THIRD_PARTY:?}"
            ));
        }
        match tag.as_deref() {
            _ if digest => {}
            None => problems.push(format!("{loc}: `{image}` has no tag: pin a version")),
            Some("latest") => problems.push(format!(
                "{loc}: `{image}`: `latest` is not a pinned version"
            )),
            Some(t) if !t.chars().any(|c| c.is_ascii_digit()) => {
                problems.push(format!("{loc}: `{image}`: tag `{t}` is not a version"))
            }
            _ => {}
        }
    }
    match project.len() {
        0 => problems.push(format!(
            "no manifest uses the project image `{PROJECT_IMAGE}`"
        )),
        1 => {
            let (image, locs) = project.iter().next().unwrap();
            if matches!(split_image(image).1.as_deref(), None | Some("latest")) {
                problems.push(format!(
                    "{}: `{image}`: give the project image a version tag",
                    locs[0]
                ));
            }
        }
        _ => problems.push(format!(
            "the project image is named differently across files, use one: {:?}",
            project
        )),
    }
    // compose builds the project image from deploy/Dockerfile, context the repository root.
    for (name, s) in compose_services() {
        let image = scalar(&s["image"]).unwrap_or_default();
        let b = &s["build"];
        let loc = format!("{COMPOSE}: services.{name}.build");
        if !is_project_image(&image) {
            if !b.is_badvalue() {
                problems.push(format!(
                    "{loc}: builds `{image}`, which is not the project image"
                ));
            }
            continue;
        }
        let (context, dockerfile) = match b {
            Yaml::String(c) => (c.clone(), "Dockerfile".to_string()),
            _ => (
                scalar(&b["context"]).unwrap_or_default(),
                scalar(&b["dockerfile"]).unwrap_or_else(|| "Dockerfile".into()),
            ),
        };
        if b.is_badvalue() {
            problems.push(format!(
                "{loc}: missing: the project image is built here, not pulled"
            ));
            continue;
        }
        let ctx = join(&dir_of(COMPOSE), &context);
        if !ctx.is_empty() {
            problems.push(format!(
                "{loc}.context: `{context}` is `{ctx}/`, not the repository root"
            ));
        }
        if join(&ctx, &dockerfile) != DOCKERFILE {
            problems.push(format!(
                "{loc}.dockerfile: `{dockerfile}` is not {DOCKERFILE}"
            ));
        }
    }
    // a kustomize `images:` override must rename the project image or pin another.
    for k in kustomizations() {
        for (i, e) in items(&k.yaml["images"]).iter().enumerate() {
            let name = scalar(&e["name"]).unwrap_or_default();
            if !is_project_image(&name) && !THIRD_PARTY.contains(&image_repo(&name).as_str()) {
                problems.push(format!(
                    "{}: images[{i}].name `{name}` is no image the manifests use",
                    k.file
                ));
            }
            if scalar(&e["newTag"]).as_deref() == Some("latest") {
                problems.push(format!(
                    "{}: images[{i}].newTag: `latest` is not a pinned version",
                    k.file
                ));
            }
        }
    }
    problems_empty("container images", problems);
}

#[test]
fn dockerfile_builds_the_one_binary_into_a_slim_non_root_image() {
    let text = read(DOCKERFILE);
    let mut problems = Vec::new();
    let froms: Vec<&str> = text
        .lines()
        .filter_map(|l| l.trim().strip_prefix("FROM "))
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    if froms.len() < 2 {
        problems.push(format!(
            "{DOCKERFILE}: FROM: want a builder and a runtime stage, found {froms:?}"
        ));
    }
    for f in &froms {
        let (_, tag, _) = split_image(f);
        if matches!(tag.as_deref(), None | Some("latest")) {
            problems.push(format!("{DOCKERFILE}: FROM {f}: pin a version tag"));
        }
    }
    if froms.first().is_some_and(|f| !f.starts_with("rust:")) {
        problems.push(format!(
            "{DOCKERFILE}: the builder stage is {}, not rust:",
            froms[0]
        ));
    }
    if froms
        .last()
        .is_some_and(|f| !f.starts_with("debian:") || !f.ends_with("-slim"))
    {
        problems.push(format!(
            "{DOCKERFILE}: the runtime stage is {}, not a debian:*-slim",
            froms[froms.len() - 1]
        ));
    }
    for (what, needle) in [
        (
            "the release build of the one binary",
            "cargo build --release --locked -p twintune",
        ),
        ("ca-certificates in the runtime", "ca-certificates"),
        (
            "the binary at /usr/local/bin/twintune",
            "/usr/local/bin/twintune",
        ),
        ("ENTRYPOINT twintune", r#"ENTRYPOINT ["twintune"]"#),
    ] {
        if !text.contains(needle) {
            problems.push(format!("{DOCKERFILE}: lacks {what} (`{needle}`)"));
        }
    }
    match text
        .lines()
        .filter_map(|l| l.trim().strip_prefix("USER "))
        .next_back()
    {
        None => problems.push(format!(
            "{DOCKERFILE}: USER: missing, the image would run as root"
        )),
        Some(u) if u.trim().starts_with("root") || u.trim().starts_with("0") => {
            problems.push(format!("{DOCKERFILE}: USER {u}: runs as root"))
        }
        _ => {}
    }
    let ignore = "deploy/Dockerfile.dockerignore";
    if !exists(ignore)
        || !read(ignore)
            .lines()
            .any(|l| l.trim().trim_start_matches('/') == "target/" || l.trim() == "target")
    {
        problems.push(format!(
            "{ignore}: must keep target/ out of the build context"
        ));
    }
    problems_empty("deploy/Dockerfile", problems);
}

#[test]
fn every_subcommand_and_flag_used_exists_in_the_binary() {
    let invs = invocations();
    let mut problems = Vec::new();
    for want in ["coordinator", "worker", "rig-agent", "rig-sim"] {
        if !invs
            .iter()
            .any(|i| i.argv.first().map(String::as_str) == Some(want))
        {
            problems.push(format!(
                "no manifest, compose service or unit runs `twintune {want}`"
            ));
        }
    }
    if !invs.iter().any(|i| i.loc.starts_with(UNIT)) {
        problems.push(format!(
            "{UNIT}: ExecStart: no `/usr/local/bin/twintune rig-agent ...` line"
        ));
    }
    for inv in &invs {
        check_argv(inv, &mut problems);
    }
    problems_empty("twintune command lines in deploy/", problems);
}

#[test]
fn twintune_and_otel_env_vars_are_ones_the_binary_reads() {
    let known = binary_envs();
    // (location, name)
    let mut used: Vec<(String, String)> = Vec::new();
    let mut problems = Vec::new();
    for o in objects() {
        for (path, c) in o.containers() {
            let defined: BTreeSet<String> = items(&c["env"])
                .iter()
                .filter_map(|e| scalar(&e["name"]))
                .collect();
            for n in &defined {
                used.push((format!("{}: {path}.env", o.loc()), n.clone()));
            }
            // $(VAR) in command/args expands only from the container's own env.
            let mut cmd = str_list(&c["command"]);
            cmd.extend(str_list(&c["args"]));
            for a in cmd {
                let mut rest = a.as_str();
                while let Some(i) = rest.find("$(") {
                    let after = &rest[i + 2..];
                    let Some(end) = after.find(')') else { break };
                    let var = &after[..end];
                    if !defined.contains(var) {
                        problems.push(format!(
                            "{}: {path}.args: `$({var})` is not in the container's env",
                            o.loc()
                        ));
                    }
                    rest = &after[end..];
                }
            }
        }
    }
    for (name, s) in compose_services() {
        let env = &s["environment"];
        let names: Vec<String> = match env {
            Yaml::Array(v) => v
                .iter()
                .filter_map(scalar)
                .map(|kv| kv.split_once('=').map(|(k, _)| k.to_string()).unwrap_or(kv))
                .collect(),
            _ => entries(env).into_iter().map(|(k, _)| k).collect(),
        };
        for n in names {
            used.push((format!("{COMPOSE}: services.{name}.environment"), n));
        }
    }
    if exists(UNIT_ENV) {
        let env = env_file(UNIT_ENV);
        for k in env.keys() {
            used.push((UNIT_ENV.to_string(), k.clone()));
        }
        // the commented-out settings a person is invited to enable count too
        for l in read(UNIT_ENV).lines() {
            if let Some((k, _)) = l.trim().trim_start_matches('#').split_once('=') {
                let k = k.trim();
                if !k.is_empty()
                    && k.chars()
                        .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
                {
                    used.push((format!("{UNIT_ENV} (commented)"), k.to_string()));
                }
            }
        }
        for line in unit_value("ExecStart") {
            for var in unit_vars(&line) {
                used.push((format!("{UNIT}: ExecStart"), var.clone()));
                if !env.contains_key(&var) {
                    problems.push(format!(
                        "{UNIT}: ExecStart uses `{var}`, which {UNIT_ENV} does not set"
                    ));
                }
            }
        }
        for e in unit_value("Environment") {
            for kv in e.split_whitespace() {
                if let Some((k, _)) = kv.trim_matches('"').split_once('=') {
                    used.push((format!("{UNIT}: Environment"), k.to_string()));
                }
            }
        }
    }
    for (loc, name) in used {
        let ours = name.starts_with("TWINTUNE_") || name.starts_with("OTEL_");
        if ours && !known.contains(&name) && !STANDARD_OTEL.contains(&name.as_str()) {
            problems.push(format!(
                "{loc}: `{name}` is read by no twintune subcommand (--help names {known:?}) and is not one of {STANDARD_OTEL:?}"
            ));
        }
    }
    problems_empty("environment variables in deploy/", problems);
}

#[test]
fn service_target_ports_probes_and_listen_flags_match_container_ports() {
    let mut problems = Vec::new();
    for root in roots() {
        let b = build(&root);
        for svc in b.objects.iter().filter(|o| o.kind == "Service") {
            let selector: BTreeMap<String, String> = entries(&svc.y["spec"]["selector"])
                .into_iter()
                .filter_map(|(k, v)| scalar(v).map(|v| (k, v)))
                .collect();
            if selector.is_empty() {
                problems.push(format!("{}: spec.selector: missing", svc.loc()));
                continue;
            }
            let pods: Vec<&Obj> = b
                .objects
                .iter()
                .filter(|o| o.pod().is_some())
                .filter(|o| {
                    let l = o.pod_labels();
                    selector.iter().all(|(k, v)| l.get(k) == Some(v))
                })
                .collect();
            if pods.is_empty() {
                problems.push(format!(
                    "{}: spec.selector {selector:?} selects no pod template (in the build of {root})",
                    svc.loc()
                ));
                continue;
            }
            for (i, p) in items(&svc.y["spec"]["ports"]).iter().enumerate() {
                let pname = scalar(&p["name"]).unwrap_or_else(|| i.to_string());
                let target = if p["targetPort"].is_badvalue() {
                    &p["port"]
                } else {
                    &p["targetPort"]
                };
                for pod in &pods {
                    let found = pod.containers().iter().any(|(_, c)| {
                        let (nums, names) = container_ports(c);
                        match target {
                            Yaml::Integer(n) => nums.contains(n),
                            Yaml::String(s) => names.contains_key(s),
                            _ => false,
                        }
                    });
                    if !found {
                        problems.push(format!(
                            "{}: spec.ports[{pname}].targetPort {}: {} {} has no such containerPort",
                            svc.loc(),
                            scalar(target).unwrap_or_else(|| "?".into()),
                            pod.kind,
                            pod.name
                        ));
                    }
                }
            }
        }
    }
    for o in objects() {
        for (path, c) in o.containers() {
            let (nums, names) = container_ports(c);
            for probe in ["startupProbe", "readinessProbe", "livenessProbe"] {
                for kind in ["grpc", "httpGet", "tcpSocket"] {
                    let port = &c[probe][kind]["port"];
                    let ok = match port {
                        Yaml::BadValue => true,
                        Yaml::Integer(n) => nums.contains(n),
                        Yaml::String(s) => names.contains_key(s),
                        _ => false,
                    };
                    if !ok {
                        problems.push(format!(
                            "{}: {path}.{probe}.{kind}.port {}: not a containerPort of the container",
                            o.loc(),
                            scalar(port).unwrap_or_else(|| "?".into())
                        ));
                    }
                }
            }
            let image = scalar(&c["image"]).unwrap_or_default();
            let mut cmd = str_list(&c["command"]);
            cmd.extend(str_list(&c["args"]));
            if let Some(argv) = twintune_argv(&cmd, is_project_image(&image)) {
                let inv = Invocation {
                    loc: String::new(),
                    argv,
                };
                for port in inv.listen_ports() {
                    if !nums.contains(&i64::from(port)) {
                        problems.push(format!(
                            "{}: {path}.args listen on {port}, which is not in {path}.ports",
                            o.loc()
                        ));
                    }
                }
            }
        }
    }
    // compose: a published port of a twintune service is one its command listens on.
    for (name, s) in compose_services() {
        let image = scalar(&s["image"]).unwrap_or_default();
        if !is_project_image(&image) {
            continue;
        }
        let mut cmd = str_list(&s["command"]);
        cmd.splice(0..0, str_list(&s["entrypoint"]));
        let Some(argv) = twintune_argv(&cmd, true) else {
            continue;
        };
        let listens = Invocation {
            loc: String::new(),
            argv,
        }
        .listen_ports();
        for p in str_list(&s["ports"]) {
            let container = p
                .rsplit(':')
                .next()
                .unwrap_or(&p)
                .split('/')
                .next()
                .unwrap_or("");
            if !container.parse::<u16>().is_ok_and(|c| listens.contains(&c)) {
                problems.push(format!(
                    "{COMPOSE}: services.{name}.ports `{p}`: the command listens on {listens:?}"
                ));
            }
        }
    }
    problems_empty("ports", problems);
}

#[test]
fn kustomizations_list_files_that_exist_and_every_manifest_is_listed() {
    let mut problems = Vec::new();
    let mut used: BTreeSet<String> = BTreeSet::new();
    for k in kustomizations() {
        let dir = dir_of(&k.file);
        used.insert(k.file.clone());
        for field in ["resources", "components"] {
            for (i, r) in str_list(&k.yaml[field]).iter().enumerate() {
                let p = join(&dir, r);
                if kustomization_in(&p).is_some() {
                    continue;
                }
                if !exists(&p) {
                    problems.push(format!(
                        "{}: {field}[{i}] `{r}`: {p} does not exist",
                        k.file
                    ));
                } else if repo_root().join(&p).is_dir() {
                    problems.push(format!(
                        "{}: {field}[{i}] `{r}`: {p} has no kustomization.yaml",
                        k.file
                    ));
                }
                used.insert(p);
            }
        }
        for generator in ["configMapGenerator", "secretGenerator"] {
            for g in items(&k.yaml[generator]) {
                let name = scalar(&g["name"]).unwrap_or_else(|| "?".into());
                if scalar(&g["name"]).is_none() {
                    problems.push(format!("{}: {generator}: an entry has no name", k.file));
                }
                for f in str_list(&g["files"]) {
                    let p = join(&dir, generator_file(&f).1);
                    if !exists(&p) {
                        problems.push(format!(
                            "{}: {generator}[{name}].files `{f}`: {p} does not exist",
                            k.file
                        ));
                    }
                    used.insert(p);
                }
                for e in str_list(&g["envs"]) {
                    let p = join(&dir, &e);
                    match env_file_or_example(&p) {
                        Some(f) => {
                            used.insert(f);
                        }
                        None => problems.push(format!(
                            "{}: {generator}[{name}].envs `{e}`: neither {p} nor its template {p}.example exists",
                            k.file
                        )),
                    }
                }
            }
        }
        for (i, p) in items(&k.yaml["patches"]).iter().enumerate() {
            if let Some(path) = scalar(&p["path"]) {
                let f = join(&dir, &path);
                if !exists(&f) {
                    problems.push(format!(
                        "{}: patches[{i}].path `{path}`: {f} does not exist",
                        k.file
                    ));
                }
                used.insert(f);
            }
        }
    }
    for f in deploy()
        .files
        .iter()
        .filter(|f| f.starts_with("deploy/k8s/") && is_yaml(f))
    {
        if !used.contains(f) {
            problems.push(format!(
                "{f}: no kustomization lists it, so kubectl apply -k never applies it"
            ));
        }
    }
    if roots().is_empty() {
        problems.push("deploy/k8s: no kustomization to apply".to_string());
    }
    problems_empty("kustomizations", problems);
}

#[test]
fn secret_and_configmap_references_resolve_in_every_kustomization() {
    let mut problems = Vec::new();
    for root in roots() {
        let b = build(&root);
        for o in &b.objects {
            let Some(pod) = o.pod() else { continue };
            for (path, c) in o.containers() {
                for e in items(&c["env"]) {
                    let var = scalar(&e["name"]).unwrap_or_default();
                    let r = &e["valueFrom"]["secretKeyRef"];
                    if r.is_badvalue() {
                        continue;
                    }
                    let name = scalar(&r["name"]).unwrap_or_default();
                    let key = scalar(&r["key"]).unwrap_or_default();
                    match b.secrets.get(&name) {
                        None => problems.push(format!(
                            "{}: {path}.env[{var}].valueFrom.secretKeyRef: no Secret `{name}` in the build of {}",
                            o.loc(),
                            b.root
                        )),
                        Some(Some(keys)) if !keys.contains(&key) => problems.push(format!(
                            "{}: {path}.env[{var}].valueFrom.secretKeyRef: Secret `{name}` of {} has no key `{key}` (has {keys:?})",
                            o.loc(),
                            b.root
                        )),
                        _ => {}
                    }
                }
            }
            for v in items(&pod["spec"]["volumes"]) {
                let vname = scalar(&v["name"]).unwrap_or_default();
                if let Some(cm) = scalar(&v["configMap"]["name"])
                    && !b.configmaps.contains(&cm)
                {
                    problems.push(format!(
                            "{}: volumes[{vname}].configMap.name: no ConfigMap `{cm}` in the build of {}",
                            o.loc(),
                            b.root
                        ));
                }
                if let Some(s) = scalar(&v["secret"]["secretName"])
                    && !b.secrets.contains_key(&s)
                {
                    problems.push(format!(
                            "{}: volumes[{vname}].secret.secretName: no Secret `{s}` in the build of {}",
                            o.loc(),
                            b.root
                        ));
                }
            }
        }
    }
    problems_empty("Secret and ConfigMap references", problems);
}

#[test]
fn the_autoscaler_targets_the_worker_deployment_by_name() {
    let mut problems = Vec::new();
    let mut hpas = 0;
    for root in roots() {
        let b = build(&root);
        for hpa in b
            .objects
            .iter()
            .filter(|o| o.kind == "HorizontalPodAutoscaler")
        {
            hpas += 1;
            if scalar(&hpa.y["apiVersion"]).as_deref() != Some("autoscaling/v2") {
                problems.push(format!("{}: apiVersion: want autoscaling/v2", hpa.loc()));
            }
            let t = &hpa.y["spec"]["scaleTargetRef"];
            let (kind, name) = (
                scalar(&t["kind"]).unwrap_or_default(),
                scalar(&t["name"]).unwrap_or_default(),
            );
            let Some(target) = b.objects.iter().find(|o| o.kind == kind && o.name == name) else {
                problems.push(format!(
                    "{}: spec.scaleTargetRef: no {kind} `{name}` in the build of {root}",
                    hpa.loc()
                ));
                continue;
            };
            if kind != "Deployment" {
                problems.push(format!(
                    "{}: spec.scaleTargetRef.kind {kind}: want the worker Deployment",
                    hpa.loc()
                ));
            }
            let workers: Vec<(String, &Yaml)> = target
                .containers()
                .into_iter()
                .filter(|(_, c)| {
                    let mut cmd = str_list(&c["command"]);
                    cmd.extend(str_list(&c["args"]));
                    let image = scalar(&c["image"]).unwrap_or_default();
                    twintune_argv(&cmd, is_project_image(&image))
                        .is_some_and(|a| a.first().map(String::as_str) == Some("worker"))
                })
                .collect();
            if workers.is_empty() {
                problems.push(format!(
                    "{}: spec.scaleTargetRef names {}, which runs no `twintune worker`",
                    hpa.loc(),
                    target.loc()
                ));
            }
            let cpu = items(&hpa.y["spec"]["metrics"])
                .iter()
                .any(|m| scalar(&m["resource"]["name"]).as_deref() == Some("cpu"));
            if !cpu {
                problems.push(format!(
                    "{}: spec.metrics: no cpu utilisation target",
                    hpa.loc()
                ));
            }
            for (path, c) in workers {
                if cpu && c["resources"]["requests"]["cpu"].is_badvalue() {
                    problems.push(format!(
                        "{}: {path}.resources.requests.cpu: missing, so {} cannot measure utilisation",
                        target.loc(),
                        hpa.name
                    ));
                }
                if c["resources"]["limits"].is_badvalue() {
                    problems.push(format!(
                        "{}: {path}.resources.limits: missing",
                        target.loc()
                    ));
                }
            }
        }
    }
    if hpas == 0 {
        problems.push("deploy/k8s: no HorizontalPodAutoscaler for the workers".to_string());
    }
    problems_empty("autoscaler", problems);
}

#[test]
fn compose_services_depend_on_services_and_mount_files_that_exist() {
    let mut problems = Vec::new();
    let services = compose_services();
    let names: BTreeSet<&str> = services.iter().map(|(n, _)| n.as_str()).collect();
    let volumes: BTreeSet<String> = compose()
        .map(|c| entries(&c["volumes"]).into_iter().map(|(k, _)| k).collect())
        .unwrap_or_default();
    for (name, s) in &services {
        let deps: Vec<String> = match &s["depends_on"] {
            Yaml::Array(v) => v.iter().filter_map(scalar).collect(),
            d => entries(d).into_iter().map(|(k, _)| k).collect(),
        };
        for d in deps {
            if !names.contains(d.as_str()) {
                problems.push(format!(
                    "{COMPOSE}: services.{name}.depends_on: no service `{d}`"
                ));
            }
        }
        for v in str_list(&s["volumes"]) {
            let source = v.split(':').next().unwrap_or("");
            if source.starts_with('.') || source.starts_with('/') {
                let p = join(&dir_of(COMPOSE), source);
                if !exists(&p) {
                    problems.push(format!(
                        "{COMPOSE}: services.{name}.volumes `{v}`: {p} does not exist"
                    ));
                }
            } else if !volumes.contains(source) {
                problems.push(format!(
                    "{COMPOSE}: services.{name}.volumes `{v}`: no top-level volume `{source}`"
                ));
            }
        }
    }
    for want in [
        "redis",
        "coordinator",
        "worker",
        "rig-sim",
        "rig-agent",
        "otel-collector",
        "jaeger",
    ] {
        if !names.contains(want) {
            problems.push(format!("{COMPOSE}: services.{want}: missing"));
        }
    }
    problems_empty("compose.yaml", problems);
}

#[test]
fn the_rig_agent_unit_restarts_on_failure_and_is_hardened() {
    let mut problems = Vec::new();
    let want = [
        ("Restart", "on-failure"),
        ("KillSignal", "SIGTERM"),
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
        ("PrivateTmp", "yes"),
    ];
    for (k, v) in want {
        if !unit_value(k).iter().any(|x| x == v) {
            problems.push(format!(
                "{UNIT}: {k}={v}: missing (has {:?})",
                unit_value(k)
            ));
        }
    }
    for k in ["User", "EnvironmentFile", "TimeoutStopSec", "ExecStart"] {
        if unit_value(k).is_empty() {
            problems.push(format!("{UNIT}: {k}=: missing"));
        }
    }
    if unit_value("User").iter().any(|u| u == "root" || u == "0") {
        problems.push(format!("{UNIT}: User=root: run as a dedicated user"));
    }
    if !unit_value("SupplementaryGroups")
        .iter()
        .any(|g| g.split_whitespace().any(|g| g == "dialout"))
    {
        problems.push(format!(
            "{UNIT}: SupplementaryGroups=dialout: missing, serial devices would be unreadable"
        ));
    }
    let exec = unit_value("ExecStart").join(" ");
    for part in [
        "/usr/local/bin/twintune rig-agent",
        "--coordinator ${TWINTUNE_COORDINATOR}",
        "--rig-id ${RIG_ID}",
        "--device ${RIG_DEVICE}",
    ] {
        if !exec.contains(part) {
            problems.push(format!("{UNIT}: ExecStart: lacks `{part}`"));
        }
    }
    if !exists(UNIT_ENV) {
        problems.push(format!(
            "{UNIT_ENV}: missing, the unit's example EnvironmentFile"
        ));
    }
    problems_empty("the rig agent's systemd unit", problems);
}

// ---------------------------------------------------------------- the checker itself

#[test]
fn help_parsing_reads_flags_values_subcommands_and_envs() {
    let h = parse_help(
        "Run it\n\nUsage: twintune x [OPTIONS] <COMMAND>\n\nCommands:\n  go    Go\n  help  Print\n\nOptions:\n      --listen <LISTEN>  Address [env: TWINTUNE_X=] [default: a]\n      --realtime         Enforce\n                         --not-a-flag wrapped\n  -h, --help             Print help\n",
    );
    assert_eq!(h.flags.get("--listen"), Some(&true));
    assert_eq!(h.flags.get("--realtime"), Some(&false));
    assert_eq!(h.flags.get("-h"), Some(&false));
    assert_eq!(h.flags.get("--help"), Some(&false));
    assert!(!h.flags.contains_key("--not-a-flag"));
    assert!(h.subcommands.contains("go") && h.subcommands.contains("help"));
    assert_eq!(h.envs, BTreeSet::from(["TWINTUNE_X".to_string()]));
}

#[test]
fn image_names_split_into_repository_and_tag() {
    assert_eq!(
        split_image("redis:7.4.2"),
        ("redis".into(), Some("7.4.2".into()), false)
    );
    assert_eq!(
        split_image("registry.example:5000/team/twintune:0.1.0"),
        (
            "registry.example:5000/team/twintune".into(),
            Some("0.1.0".into()),
            false
        )
    );
    assert_eq!(split_image("twintune"), ("twintune".into(), None, false));
    assert!(split_image("redis@sha256:abc").2);
    assert_eq!(image_repo("docker.io/library/redis:7"), "redis");
    assert!(is_project_image(
        "registry.example:5000/team/twintune:0.1.0"
    ));
    assert!(!is_project_image(
        "otel/opentelemetry-collector-contrib:0.149.0"
    ));
}

#[test]
fn a_misspelt_flag_or_subcommand_is_reported_with_its_location() {
    let mut problems = Vec::new();
    for argv in [
        &["coordinator", "--listn", "0.0.0.0:1"][..],
        &["cordinator"][..],
        &["campaign", "--coordinator", "http://x:1"][..],
    ] {
        check_argv(
            &Invocation {
                loc: "here".into(),
                argv: argv.iter().map(|s| s.to_string()).collect(),
            },
            &mut problems,
        );
    }
    assert_eq!(problems.len(), 3, "{problems:#?}");
    assert!(
        problems[0].contains("here") && problems[0].contains("--listn"),
        "{}",
        problems[0]
    );
    assert!(problems[1].contains("cordinator"), "{}", problems[1]);
    assert!(problems[2].contains("needs one of"), "{}", problems[2]);
    let mut ok = Vec::new();
    check_argv(
        &Invocation {
            loc: "here".into(),
            argv: ["campaign", "--coordinator", "http://x:1", "list"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        },
        &mut ok,
    );
    assert!(ok.is_empty(), "{ok:#?}");
}

//! Authentication, roles, TLS, reflection and limits, across processes: a
//! real coordinator, workers and the CLI. Needs `cargo build -p twintune`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;
use twintune_tests::*;

const OPERATOR: &str = "operator-token-0123456789";
const WORKER: &str = "worker-token-0123456789ab";
const RIG: &str = "rig-token-0123456789abcdef";

fn tokens_env() -> Vec<(&'static str, &'static str)> {
    vec![
        ("TWINTUNE_OPERATOR_TOKEN", OPERATOR),
        ("TWINTUNE_WORKER_TOKEN", WORKER),
        ("TWINTUNE_RIG_TOKEN", RIG),
    ]
}

/// The CLI with `token` (or none) in TWINTUNE_TOKEN.
fn cli_as(url: &str, token: Option<&str>, args: &[&str]) -> Output {
    let mut c = Command::new(twintune_bin());
    c.args(args).env("TWINTUNE_COORDINATOR", url);
    match token {
        Some(t) => c.env("TWINTUNE_TOKEN", t),
        None => c.env_remove("TWINTUNE_TOKEN"),
    };
    c.output().expect("running twintune")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn submit_as(url: &str, token: &str, file: &Path, extra: &[&str]) -> String {
    let mut args = vec!["campaign", "submit", file.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = cli_as(url, Some(token), &args);
    assert!(out.status.success(), "submit failed: {}", stderr(&out));
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

fn done_as(url: &str, token: &str, id: &str, extra: &[&str]) {
    wait_until("the campaign to finish", Duration::from_secs(90), || {
        let mut args = vec!["campaign", "status", id, "--json"];
        args.extend_from_slice(extra);
        let out = cli_as(url, Some(token), &args);
        out.status.success()
            && serde_json::from_slice::<serde_json::Value>(&out.stdout)
                .is_ok_and(|s| s["state"] == "done")
    });
}

#[test]
fn each_role_token_opens_its_own_services_and_no_other() {
    let redis = Redis::start();
    let coord = Coordinator::start_with_env(&redis, free_port(), &[], &tokens_env());
    let url = coord.url();
    let list = ["campaign", "list", "--json"];

    let none = cli_as(&url, None, &list);
    assert_eq!(none.status.code(), Some(1));
    assert!(
        stderr(&none).contains("no bearer token"),
        "{}",
        stderr(&none)
    );
    assert!(
        stderr(&none).contains("Unauthenticated"),
        "{}",
        stderr(&none)
    );

    let wrong = cli_as(&url, Some("not-a-token-of-this-cluster"), &list);
    assert_eq!(wrong.status.code(), Some(1));
    assert!(
        stderr(&wrong).contains("Unauthenticated"),
        "{}",
        stderr(&wrong)
    );

    for t in [WORKER, RIG] {
        let denied = cli_as(&url, Some(t), &list);
        assert_eq!(denied.status.code(), Some(1));
        assert!(
            stderr(&denied).contains("PermissionDenied"),
            "{}",
            stderr(&denied)
        );
    }
    let rigs = cli_as(&url, Some(RIG), &["rig", "list"]);
    assert!(
        stderr(&rigs).contains("PermissionDenied"),
        "{}",
        stderr(&rigs)
    );

    let ok = cli_as(&url, Some(OPERATOR), &list);
    assert!(ok.status.success(), "{}", stderr(&ok));

    // A worker holding the rig token is refused and stops, naming why.
    let mut wrong_worker = Proc::spawn(
        "wrong-worker",
        Command::new(twintune_bin())
            .args(["worker", "--coordinator", &url])
            .env("TWINTUNE_TOKEN", RIG),
    );
    wait_until(
        "the refused worker to exit",
        Duration::from_secs(20),
        || wrong_worker.exited().is_some(),
    );
    assert_eq!(wrong_worker.exited(), Some(Some(1)));

    // So is a rig agent holding the worker token (it sends its device ESTOP
    // and closes it first; it never gets a job).
    let dir = tempfile::tempdir().unwrap();
    let dev = free_port();
    let _sim = rig_sim("examples/crystal.toml", dev, &dir.path().join("pulses.log"));
    let mut wrong_agent = Proc::spawn(
        "wrong-agent",
        Command::new(twintune_bin())
            .args(["rig-agent", "--coordinator", &url, "--rig-id", "r1"])
            .args(["--device", &format!("tcp://127.0.0.1:{dev}")])
            .env("TWINTUNE_TOKEN", WORKER),
    );
    wait_until(
        "the refused rig agent to exit",
        Duration::from_secs(20),
        || wrong_agent.exited().is_some(),
    );
    assert_eq!(wrong_agent.exited(), Some(Some(1)));

    // With the right tokens the whole path works.
    let _w = worker_with_env(&url, "w", &[("TWINTUNE_TOKEN", WORKER)]);
    let dir = tempfile::tempdir().unwrap();
    let id = submit_as(&url, OPERATOR, &small_campaign(dir.path(), 2, 5), &[]);
    done_as(&url, OPERATOR, &id, &[]);
}

#[test]
fn health_is_open_and_reflection_is_off_unless_enabled() {
    let redis = Redis::start();
    let off = Coordinator::start_with_env(&redis, free_port(), &[], &tokens_env());
    let on = Coordinator::start_with_env(
        &redis,
        free_port(),
        &["--enable-reflection", "--key-prefix", "on:"],
        &tokens_env(),
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::{
            ServerReflectionRequest, server_reflection_request::MessageRequest,
        };
        let channel = |url: String| async move {
            tonic::transport::Endpoint::from_shared(url)
                .unwrap()
                .connect()
                .await
                .unwrap()
        };
        let mut health =
            tonic_health::pb::health_client::HealthClient::new(channel(off.url()).await);
        let h = health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .expect("health needs no token");
        assert_eq!(h.into_inner().status, 1, "SERVING");

        let list = || ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let ask = |ch: tonic::transport::Channel, token: Option<&'static str>| async move {
            let mut req = tonic::Request::new(tokio_stream::iter([list()]));
            if let Some(t) = token {
                req.metadata_mut()
                    .insert("authorization", format!("Bearer {t}").parse().unwrap());
            }
            let mut c = ServerReflectionClient::new(ch);
            match c.server_reflection_info(req).await {
                Ok(r) => r.into_inner().message().await.map(|m| m.is_some()),
                Err(s) => Err(s),
            }
        };
        let code = ask(channel(off.url()).await, Some(OPERATOR))
            .await
            .unwrap_err()
            .code();
        assert_eq!(
            code,
            tonic::Code::Unimplemented,
            "reflection is off by default"
        );
        let code = ask(channel(on.url()).await, Some(WORKER))
            .await
            .unwrap_err()
            .code();
        assert_eq!(
            code,
            tonic::Code::PermissionDenied,
            "reflection is for operators"
        );
        assert!(ask(channel(on.url()).await, Some(OPERATOR)).await.unwrap());
    });
    // A client nobody here wrote: grpcio's own reflection client, which
    // speaks only v1alpha (so do evans and older grpcurl).
    let python = |url: &str, token: &str| {
        const CLIENT: &str = "\
import sys, grpc
from grpc_reflection.v1alpha import reflection_pb2 as r, reflection_pb2_grpc as rg
stub = rg.ServerReflectionStub(grpc.insecure_channel(sys.argv[1]))
try:
    reply = next(stub.ServerReflectionInfo(iter([r.ServerReflectionRequest(list_services='')]),
        metadata=[('authorization', 'Bearer ' + sys.argv[2])], timeout=10))
    print('\\n'.join(s.name for s in reply.list_services_response.service))
except grpc.RpcError as e:
    print(e.code().name)
";
        let out = Command::new("python3")
            .args(["-c", CLIENT, url.trim_start_matches("http://"), token])
            .output()
            .expect("python3 on PATH");
        assert!(
            out.status.success(),
            "the python grpcio reflection client (scripts/test.sh installs grpcio-reflection): {}",
            stderr(&out)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let listed = python(&on.url(), OPERATOR);
    for service in [
        "twintune.v1.CampaignService",
        "twintune.v1.WorkerService",
        "twintune.v1.RigService",
        "twintune.v1.ModelService",
    ] {
        assert!(
            listed.lines().any(|l| l == service),
            "{service} in {listed}"
        );
    }
    assert_eq!(python(&on.url(), WORKER).trim(), "PERMISSION_DENIED");
    assert_eq!(python(&off.url(), OPERATOR).trim(), "UNIMPLEMENTED");
}

struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    /// A CA, a server certificate for 127.0.0.1 and a client certificate,
    /// all signed by the CA; and a second CA nobody trusts.
    fn new() -> Pki {
        use rcgen::{
            BasicConstraints, CertificateParams, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
            KeyUsagePurpose,
        };
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: String| std::fs::write(dir.path().join(name), text).unwrap();
        let ca = |name: &str| {
            let key = KeyPair::generate().unwrap();
            let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
            // Distinct names: OpenSSL (curl) takes a leaf whose subject equals
            // its issuer for self-signed.
            p.distinguished_name
                .push(rcgen::DnType::CommonName, format!("twintune test {name}"));
            p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
            let cert = p.self_signed(&key).unwrap();
            write(&format!("{name}.pem"), cert.pem());
            Issuer::new(p, key)
        };
        let issuer = ca("ca");
        let rogue = ca("rogue-ca");
        let leaf = |name: &str, san: &str, usage: ExtendedKeyUsagePurpose, by: &Issuer<KeyPair>| {
            let key = KeyPair::generate().unwrap();
            let mut p = CertificateParams::new(vec![san.to_string()]).unwrap();
            p.distinguished_name
                .push(rcgen::DnType::CommonName, format!("twintune test {name}"));
            p.extended_key_usages = vec![usage];
            let cert = p.signed_by(&key, by).unwrap();
            write(&format!("{name}.pem"), cert.pem());
            write(&format!("{name}.key"), key.serialize_pem());
        };
        leaf(
            "server",
            "127.0.0.1",
            ExtendedKeyUsagePurpose::ServerAuth,
            &issuer,
        );
        leaf(
            "client",
            "worker-1",
            ExtendedKeyUsagePurpose::ClientAuth,
            &issuer,
        );
        leaf(
            "rogue-client",
            "intruder",
            ExtendedKeyUsagePurpose::ClientAuth,
            &rogue,
        );
        Pki { dir }
    }

    fn path(&self, name: &str) -> String {
        let p: PathBuf = self.dir.path().join(name);
        p.to_str().unwrap().to_string()
    }
}

#[test]
fn mutual_tls_lets_in_only_clients_with_a_certificate_from_the_ca() {
    let pki = Pki::new();
    let redis = Redis::start();
    let port = free_port();
    let metrics = free_port();
    let metrics_addr = format!("127.0.0.1:{metrics}");
    let dashboard = free_port();
    let dashboard_addr = format!("127.0.0.1:{dashboard}");
    let coord = Coordinator::start_with_env(
        &redis,
        port,
        &[
            "--metrics",
            &metrics_addr,
            "--dashboard",
            &dashboard_addr,
            "--tls-cert",
            &pki.path("server.pem"),
            "--tls-key",
            &pki.path("server.key"),
            "--tls-client-ca",
            &pki.path("ca.pem"),
        ],
        &tokens_env(),
    );
    let https = format!("https://127.0.0.1:{}", coord.port);
    let client_tls = |cert: &str| {
        vec![
            "--tls-ca".to_string(),
            pki.path("ca.pem"),
            "--tls-cert".to_string(),
            pki.path(&format!("{cert}.pem")),
            "--tls-key".to_string(),
            pki.path(&format!("{cert}.key")),
        ]
    };
    let good = client_tls("client");
    let good: Vec<&str> = good.iter().map(|s| s.as_str()).collect();

    // A worker over mutual TLS runs a whole campaign.
    let mut wargs = vec!["worker", "--coordinator", https.as_str(), "--id", "tls-w"];
    wargs.extend_from_slice(&good);
    let _w = Proc::spawn(
        "tls-worker",
        Command::new(twintune_bin())
            .args(&wargs)
            .env("TWINTUNE_TOKEN", WORKER),
    );
    let dir = tempfile::tempdir().unwrap();
    let id = submit_as(&https, OPERATOR, &small_campaign(dir.path(), 2, 5), &good);
    done_as(&https, OPERATOR, &id, &good);

    // No client certificate, one from another CA, or plain text: no way in.
    let mut list = vec!["campaign", "list"];
    let no_cert = cli_as(
        &https,
        Some(OPERATOR),
        &[&list[..], &["--tls-ca", &pki.path("ca.pem")]].concat(),
    );
    assert!(!no_cert.status.success(), "no client certificate got in");
    let rogue = client_tls("rogue-client");
    let rogue: Vec<&str> = rogue.iter().map(|s| s.as_str()).collect();
    let out = cli_as(&https, Some(OPERATOR), &[&list[..], &rogue[..]].concat());
    assert!(
        !out.status.success(),
        "a certificate from another CA got in"
    );
    let plain = cli_as(&coord.url(), Some(OPERATOR), &list);
    assert!(!plain.status.success(), "plain text reached a TLS listener");
    // A server certificate not signed by the CA the client trusts.
    list.extend_from_slice(&["--tls-ca", ""]);
    let untrusted_ca = pki.path("rogue-ca.pem");
    let n = list.len();
    list[n - 1] = &untrusted_ca;
    let out = cli_as(&https, Some(OPERATOR), &list);
    assert!(
        !out.status.success(),
        "a server the client cannot verify was trusted"
    );

    // The metrics listener has the same TLS, client certificate included.
    let curl = |args: &[&str]| {
        Command::new("curl")
            .args(["-sS", "--max-time", "10"])
            .args(args)
            .output()
            .expect("curl on PATH")
    };
    let mtls = [
        "--cacert",
        &pki.path("ca.pem"),
        "--cert",
        &pki.path("client.pem"),
        "--key",
        &pki.path("client.key"),
    ];
    let url = format!("https://127.0.0.1:{metrics}/metrics");
    let scraped = curl(&[&mtls[..], &[url.as_str()]].concat());
    let text = String::from_utf8_lossy(&scraped.stdout);
    assert!(
        text.contains("twintune_evaluations_total"),
        "{text} {}",
        stderr(&scraped)
    );
    let no_cert = curl(&["--cacert", &pki.path("ca.pem"), &url]);
    assert!(
        !String::from_utf8_lossy(&no_cert.stdout).contains("twintune_"),
        "metrics without a client certificate"
    );
    let plain = curl(&[&format!("http://127.0.0.1:{metrics}/metrics")]);
    assert!(
        !String::from_utf8_lossy(&plain.stdout).contains("twintune_"),
        "metrics in plain text"
    );

    // So has the dashboard: HTTPS with the client certificate, the
    // operator's token, and a Secure cookie from its login.
    let page = format!("https://127.0.0.1:{dashboard}/rigs");
    let bearer = format!("Authorization: Bearer {OPERATOR}");
    let served = curl(&[&mtls[..], &["-H", &bearer, &page]].concat());
    let html = String::from_utf8_lossy(&served.stdout);
    assert!(html.contains("<h1>Rigs</h1>"), "{html} {}", stderr(&served));
    let login = curl(
        &[
            &mtls[..],
            &[
                "-i",
                "--data",
                &format!("token={OPERATOR}"),
                &format!("https://127.0.0.1:{dashboard}/login"),
            ],
        ]
        .concat(),
    );
    let head = String::from_utf8_lossy(&login.stdout).to_lowercase();
    assert!(
        head.contains("set-cookie: twintune_token=") && head.contains("; secure"),
        "{head}"
    );
    let no_cert = curl(&["--cacert", &pki.path("ca.pem"), "-H", &bearer, &page]);
    assert!(
        !String::from_utf8_lossy(&no_cert.stdout).contains("<h1>"),
        "the dashboard without a client certificate"
    );
    let plain = curl(&["-H", &bearer, &format!("http://127.0.0.1:{dashboard}/rigs")]);
    assert!(
        !String::from_utf8_lossy(&plain.stdout).contains("<h1>"),
        "the dashboard in plain text"
    );
}

#[test]
fn limits_refuse_too_big_campaigns_and_too_many_at_once_storing_nothing() {
    let redis = Redis::start();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--max-campaigns",
            "1",
            "--max-chains",
            "3",
            "--max-evaluations",
            "40",
        ],
    );
    let url = coord.url();
    let dir = tempfile::tempdir().unwrap();

    let wide = cli(
        &url,
        &[
            "campaign",
            "submit",
            small_campaign(dir.path(), 4, 5).to_str().unwrap(),
        ],
    );
    assert_eq!(wide.status.code(), Some(2));
    assert!(
        stderr(&wide).contains("chains") && stderr(&wide).contains("--max-chains"),
        "{}",
        stderr(&wide)
    );

    let long = cli(
        &url,
        &[
            "campaign",
            "submit",
            small_campaign(dir.path(), 3, 20).to_str().unwrap(),
        ],
    );
    assert_eq!(long.status.code(), Some(2));
    assert!(
        stderr(&long).contains("60 evaluations"),
        "{}",
        stderr(&long)
    );
    assert_eq!(
        redis.cli(&["KEYS", "twintune:campaign:*"]),
        "",
        "nothing stored"
    );

    // No worker: the first stays running, the second finds the limit.
    let first = cli(
        &url,
        &[
            "campaign",
            "submit",
            small_campaign(dir.path(), 2, 5).to_str().unwrap(),
        ],
    );
    assert!(first.status.success(), "{}", stderr(&first));
    let second = cli(
        &url,
        &[
            "campaign",
            "submit",
            small_campaign(dir.path(), 2, 5).to_str().unwrap(),
        ],
    );
    assert_eq!(second.status.code(), Some(1));
    assert!(
        stderr(&second).contains("ResourceExhausted"),
        "{}",
        stderr(&second)
    );
}

#[test]
fn a_coordinator_on_a_public_address_without_tokens_refuses_to_start() {
    let redis = Redis::start();
    let out = Command::new(twintune_bin())
        .args([
            "coordinator",
            "--listen",
            &format!("0.0.0.0:{}", free_port()),
            "--redis",
            &redis.url(),
        ])
        .env_remove("TWINTUNE_OPERATOR_TOKEN")
        .env_remove("TWINTUNE_WORKER_TOKEN")
        .env_remove("TWINTUNE_RIG_TOKEN")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("without authentication"),
        "{}",
        stderr(&out)
    );
    let short = Command::new(twintune_bin())
        .args(["coordinator", "--redis", &redis.url()])
        .env("TWINTUNE_OPERATOR_TOKEN", "short")
        .output()
        .unwrap();
    assert_eq!(short.status.code(), Some(2));
    assert!(
        stderr(&short).contains("TWINTUNE_OPERATOR_TOKEN"),
        "{}",
        stderr(&short)
    );
}

/// A connection or stream cap of 0 would refuse everyone, and a request
/// deadline under a second every upload: exit 2 at start, naming the flag,
/// before anything is bound or stored.
#[test]
fn a_zero_cap_or_a_sub_second_request_deadline_is_refused_at_start_naming_the_flag() {
    for (flag, value) in [
        ("--max-connections", "0"),
        ("--max-streams", "0"),
        ("--request-timeout-ms", "999"),
    ] {
        let out = Command::new(twintune_bin())
            .args([
                "coordinator",
                "--listen",
                &format!("127.0.0.1:{}", free_port()),
            ])
            .args(["--redis", "redis://127.0.0.1:1/", flag, value])
            .output()
            .unwrap();
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{flag}: {err}");
        assert!(err.contains(flag), "{flag}: {err}");
    }
}

/// A message over the 256 MiB cap is refused with OUT_OF_RANGE before any
/// handler runs, and nothing of it is stored.
#[test]
fn a_message_over_the_256_mib_cap_is_refused_out_of_range_and_stores_nothing() {
    use twintune_proto::pb;
    let redis = Redis::start();
    let coord = Coordinator::start(&redis, free_port(), &[]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let status = rt.block_on(async {
        let ch = tonic::transport::Endpoint::from_shared(coord.url())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut c = pb::campaign_service_client::CampaignServiceClient::new(ch)
            .max_encoding_message_size(usize::MAX);
        let spec = pb::CampaignSpec {
            name: "x".repeat(twintune_proto::MAX_MESSAGE_BYTES + 1),
            ..Default::default()
        };
        c.submit(pb::SubmitCampaignRequest { spec: Some(spec) })
            .await
            .unwrap_err()
    });
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status}");
    assert_eq!(redis.cli(&["KEYS", "twintune:campaign:*"]), "");
    // and the coordinator still serves
    let out = cli(&coord.url(), &["campaign", "list", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
}

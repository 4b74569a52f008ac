//! The token and TLS flags every client command shares, and the
//! coordinator's own.

use crate::exit::InputContext;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use twintune_security::{AuthChannel, ClientSecurity, ServerSecurity, Tokens};

/// How a client proves who it is and checks the coordinator.
#[derive(Args, Debug, Clone, Default)]
pub struct ClientAuthArgs {
    /// This client's bearer token; prefer the environment or --token-file (a
    /// flag's value shows in the process list).
    #[arg(
        long,
        value_name = "TOKEN",
        env = "TWINTUNE_TOKEN",
        hide_env_values = true,
        global = true
    )]
    pub token: Option<String>,
    /// File holding this client's bearer token (instead of TWINTUNE_TOKEN).
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TOKEN_FILE", global = true)]
    pub token_file: Option<PathBuf>,
    /// CA certificate (PEM) to trust for an https:// coordinator (default: the system roots).
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_CA", global = true)]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS; needs --tls-key.
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_CERT", global = true)]
    pub tls_cert: Option<PathBuf>,
    /// Client private key (PEM) for mutual TLS.
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_KEY", global = true)]
    pub tls_key: Option<PathBuf>,
    /// Name expected in the coordinator's certificate, when not the URL's host.
    #[arg(long, value_name = "NAME", env = "TWINTUNE_TLS_DOMAIN", global = true)]
    pub tls_domain: Option<String>,
}

impl ClientAuthArgs {
    pub fn security(&self) -> anyhow::Result<ClientSecurity> {
        let token = twintune_security::client_token(self.token_file.as_deref(), |k| {
            (k == "TWINTUNE_TOKEN")
                .then(|| self.token.clone())
                .flatten()
        })
        .input("client token")?;
        let any_tls = self.tls_ca.is_some()
            || self.tls_cert.is_some()
            || self.tls_key.is_some()
            || self.tls_domain.is_some();
        let tls = if any_tls {
            Some(
                twintune_security::tls::client_tls(
                    self.tls_ca.as_deref(),
                    self.tls_cert.as_deref(),
                    self.tls_key.as_deref(),
                    self.tls_domain.as_deref(),
                )
                .input("client tls")?,
            )
        } else {
            None
        };
        ClientSecurity::new(token, tls).input("client token")
    }

    /// Connects to `url`; a comma-separated list (an active coordinator
    /// and its standbys) gives the first that serves (grpc.health.v1
    /// SERVING), so the CLI follows a takeover.
    pub async fn connect(&self, url: &str) -> anyhow::Result<AuthChannel> {
        let sec = self.security()?;
        let coordinators = twintune_security::Coordinators::parse(url).input("--coordinator")?;
        if let [one] = coordinators.urls() {
            return sec
                .connect(one)
                .await
                .with_context(|| "reaching the coordinator".to_string());
        }
        let mut tried = Vec::new();
        for u in coordinators.urls() {
            let ch = match sec.connect(u).await {
                Ok(ch) => ch,
                Err(e) => {
                    tried.push(format!("{u}: {e}"));
                    continue;
                }
            };
            let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
            match health
                .check(tonic_health::pb::HealthCheckRequest::default())
                .await
            {
                Ok(r)
                    if r.get_ref().status
                        == tonic_health::pb::health_check_response::ServingStatus::Serving
                            as i32 =>
                {
                    return Ok(ch);
                }
                Ok(_) => tried.push(format!("{u}: not serving (a standby?)")),
                Err(s) => tried.push(format!("{u}: health check: {}", s.message())),
            }
        }
        anyhow::bail!("no coordinator serves: {}", tried.join("; "))
    }
}

/// The coordinator's listener: tokens per role, TLS, reflection.
#[derive(Args, Debug, Clone, Default)]
pub struct ServerAuthArgs {
    /// The operator role's token (campaigns, models, rig listings).
    #[arg(
        long,
        value_name = "TOKEN",
        env = "TWINTUNE_OPERATOR_TOKEN",
        hide_env_values = true
    )]
    pub operator_token: Option<String>,
    /// The worker role's token (worker sessions, model downloads).
    #[arg(
        long,
        value_name = "TOKEN",
        env = "TWINTUNE_WORKER_TOKEN",
        hide_env_values = true
    )]
    pub worker_token: Option<String>,
    /// The rig role's token (rig sessions).
    #[arg(
        long,
        value_name = "TOKEN",
        env = "TWINTUNE_RIG_TOKEN",
        hide_env_values = true
    )]
    pub rig_token: Option<String>,
    /// TOML file with `operator`, `worker` and `rig` tokens (instead of the
    /// three token variables; a role set in both is refused).
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,
    /// Serve a non-loopback address without tokens (a trusted network only).
    #[arg(long)]
    pub allow_unauthenticated: bool,
    /// Server certificate chain (PEM): serve gRPC over TLS; needs --tls-key.
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Server private key (PEM).
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// CA (PEM) that signs client certificates: mutual TLS, every client must present one.
    #[arg(long, value_name = "FILE", env = "TWINTUNE_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Serve gRPC reflection (operator token required when tokens are set).
    #[arg(long)]
    pub enable_reflection: bool,
}

impl ServerAuthArgs {
    pub fn security(&self) -> anyhow::Result<ServerSecurity> {
        let tokens = Tokens::load(self.tokens_file.as_deref(), |k| match k {
            "TWINTUNE_OPERATOR_TOKEN" => self.operator_token.clone(),
            "TWINTUNE_WORKER_TOKEN" => self.worker_token.clone(),
            "TWINTUNE_RIG_TOKEN" => self.rig_token.clone(),
            _ => None,
        })
        .input("tokens")?;
        let (tls, metrics_tls) = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => (
                Some(
                    twintune_security::tls::server_tls(c, k, self.tls_client_ca.as_deref())
                        .input("tls")?,
                ),
                Some(
                    twintune_security::tls::rustls_server(c, k, self.tls_client_ca.as_deref())
                        .input("tls")?,
                ),
            ),
            (None, None) if self.tls_client_ca.is_some() => {
                return Err(crate::exit::input_error(
                    "--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS first)",
                ));
            }
            (None, None) => (None, None),
            _ => {
                return Err(crate::exit::input_error(
                    "give --tls-cert and --tls-key together",
                ));
            }
        };
        Ok(ServerSecurity {
            tokens,
            tls,
            metrics_tls,
            reflection: self.enable_reflection,
        })
    }
}

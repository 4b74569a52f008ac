//! The client side: every call carries the bearer token, over TLS when the
//! URL is `https://`.

use crate::SecurityError;
use crate::tokens::Secret;
use std::time::Duration;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};

/// Adds `authorization: Bearer TOKEN` to every request (nothing without a
/// token). The value is marked sensitive so it stays out of debug output.
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A channel to the coordinator whose calls carry the token.
pub type AuthChannel = InterceptedService<Channel, BearerToken>;

/// How a process reaches the coordinator: its token and its TLS settings.
#[derive(Clone, Default)]
pub struct ClientSecurity {
    token: BearerToken,
    tls: Option<ClientTlsConfig>,
}

impl std::fmt::Debug for ClientSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientSecurity")
            .field("token", &self.token.0.as_ref().map(|_| "***"))
            .field("tls", &self.tls.is_some())
            .finish()
    }
}

impl ClientSecurity {
    /// No token, and TLS only with the system roots for `https://` URLs.
    pub fn none() -> ClientSecurity {
        ClientSecurity::default()
    }

    pub fn new(
        token: Option<Secret>,
        tls: Option<ClientTlsConfig>,
    ) -> Result<ClientSecurity, SecurityError> {
        let token = match token {
            Some(s) => {
                let text = std::str::from_utf8(s.expose()).map_err(|_| SecurityError::Token {
                    origin: "client token".into(),
                    message: "is not UTF-8".into(),
                })?;
                let mut v: MetadataValue<Ascii> =
                    format!("Bearer {text}")
                        .parse()
                        .map_err(|_| SecurityError::Token {
                            origin: "client token".into(),
                            message: "cannot be sent in a header".into(),
                        })?;
                v.set_sensitive(true);
                BearerToken(Some(v))
            }
            None => BearerToken(None),
        };
        Ok(ClientSecurity { token, tls })
    }

    pub fn has_token(&self) -> bool {
        self.token.0.is_some()
    }

    /// An endpoint for `url`: TLS for `https://` (with the configured CA,
    /// else the system roots); TLS settings with an `http://` URL are an
    /// error rather than a silent plain-text connection.
    pub fn endpoint(&self, url: &str) -> Result<Endpoint, SecurityError> {
        let bad = |message: String| SecurityError::Url {
            url: url.to_string(),
            message,
        };
        let mut ep = Endpoint::from_shared(url.to_string()).map_err(|e| bad(e.to_string()))?;
        match url.split("://").next() {
            Some("https") => {
                let tls = self
                    .tls
                    .clone()
                    .unwrap_or_else(|| ClientTlsConfig::new().with_native_roots());
                ep = ep.tls_config(tls).map_err(|e| bad(e.to_string()))?;
            }
            Some("http") if self.tls.is_some() => {
                return Err(bad(
                    "TLS options are set but the URL is http://; use https://".into(),
                ));
            }
            Some("http") => {}
            _ => return Err(bad("use http:// or https://".into())),
        }
        Ok(ep.connect_timeout(Duration::from_secs(5)))
    }

    /// Wraps a connected channel so its calls carry the token.
    pub fn wrap(&self, channel: Channel) -> AuthChannel {
        InterceptedService::new(channel, self.token.clone())
    }

    /// Connects to `url` and wraps the channel.
    pub async fn connect(&self, url: &str) -> Result<AuthChannel, SecurityError> {
        let ep = self.endpoint(url)?;
        let ch = ep.connect().await.map_err(|e| SecurityError::Connect {
            url: url.to_string(),
            message: error_chain(&e),
        })?;
        Ok(self.wrap(ch))
    }
}

/// An error with its sources, since tonic's top level says only
/// "transport error".
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

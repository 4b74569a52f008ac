//! TLS settings from PEM files, for the coordinator's listener and every
//! client. rustls (ring) underneath, through tonic.

use crate::SecurityError;
use std::path::Path;
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

fn read_pem(path: &Path, what: &str) -> Result<Vec<u8>, SecurityError> {
    let data = std::fs::read(path).map_err(|e| SecurityError::Read {
        path: path.display().to_string(),
        source: e,
    })?;
    // tonic only finds out at the first handshake; say it at start-up.
    if !data.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(SecurityError::Tls {
            path: path.display().to_string(),
            message: format!("is not PEM; expected the {what} as `-----BEGIN ...`"),
        });
    }
    Ok(data)
}

/// The server's certificate chain and key; with `client_ca`, mutual TLS:
/// every client must present a certificate signed by it.
pub fn server_tls(
    cert: &Path,
    key: &Path,
    client_ca: Option<&Path>,
) -> Result<ServerTlsConfig, SecurityError> {
    let identity = Identity::from_pem(
        read_pem(cert, "certificate chain")?,
        read_pem(key, "private key")?,
    );
    let mut tls = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read_pem(
            ca,
            "client CA certificate",
        )?));
    }
    Ok(tls)
}

/// A client's TLS: the CA to trust (else the system roots), an identity
/// for mutual TLS (certificate and key both or neither), and the name to
/// expect in the server's certificate when it differs from the URL's host.
pub fn client_tls(
    ca: Option<&Path>,
    cert: Option<&Path>,
    key: Option<&Path>,
    domain: Option<&str>,
) -> Result<ClientTlsConfig, SecurityError> {
    let mut tls = ClientTlsConfig::new();
    tls = match ca {
        Some(ca) => tls.ca_certificate(Certificate::from_pem(read_pem(ca, "CA certificate")?)),
        None => tls.with_native_roots(),
    };
    match (cert, key) {
        (Some(c), Some(k)) => {
            tls = tls.identity(Identity::from_pem(
                read_pem(c, "client certificate")?,
                read_pem(k, "client private key")?,
            ))
        }
        (None, None) => {}
        (Some(c), None) | (None, Some(c)) => {
            return Err(SecurityError::Tls {
                path: c.display().to_string(),
                message: "a client certificate needs its key and a key its certificate: give --tls-cert and --tls-key together".into(),
            });
        }
    }
    if let Some(d) = domain {
        tls = tls.domain_name(d);
    }
    Ok(tls)
}

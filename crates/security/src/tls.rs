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

/// The same certificate, key and client CA as a rustls server config, for
/// listeners tonic does not own (the Prometheus metrics endpoint).
pub fn rustls_server(
    cert: &Path,
    key: &Path,
    client_ca: Option<&Path>,
) -> Result<std::sync::Arc<rustls::ServerConfig>, SecurityError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let bad = |path: &Path, message: String| SecurityError::Tls {
        path: path.display().to_string(),
        message,
    };
    let certs: Vec<CertificateDer<'static>> =
        CertificateDer::pem_slice_iter(&read_pem(cert, "certificate chain")?)
            .collect::<Result<_, _>>()
            .map_err(|e| bad(cert, format!("certificate chain: {e}")))?;
    let key_der = PrivateKeyDer::from_pem_slice(&read_pem(key, "private key")?)
        .map_err(|e| bad(key, format!("private key: {e}")))?;
    // ring, as tonic's `tls-ring` uses for gRPC: deprecated in rustls for
    // lacking post-quantum key exchange, but aws-lc-rs needs a C toolchain
    // (cmake) this project does not ask for; both listeners stay alike.
    #[allow(deprecated)]
    let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
    let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| bad(cert, e.to_string()))?;
    let builder = match client_ca {
        Some(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for c in CertificateDer::pem_slice_iter(&read_pem(ca, "client CA certificate")?) {
                let c = c.map_err(|e| bad(ca, e.to_string()))?;
                roots.add(c).map_err(|e| bad(ca, e.to_string()))?;
            }
            let verifier =
                rustls::server::WebPkiClientVerifier::builder_with_provider(roots.into(), provider)
                    .build()
                    .map_err(|e| bad(ca, e.to_string()))?;
            builder.with_client_cert_verifier(verifier)
        }
        None => builder.with_no_client_auth(),
    };
    let mut config = builder
        .with_single_cert(certs, key_der)
        .map_err(|e| bad(key, format!("does not match the certificate: {e}")))?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(std::sync::Arc::new(config))
}

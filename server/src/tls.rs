//! TLS (rustls, ring provider) and mutual TLS for the gRPC port.
//!
//! `tls.cert` + `tls.key` turn TLS on; `tls.client_ca` additionally requires every client to
//! present a certificate signed by that CA (mutual TLS). Without a CA, clients are anonymous at
//! the TLS level (use the bearer token then).

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::config::TlsConfig;

#[derive(Debug, thiserror::Error)]
pub enum TlsSetupError {
    #[error("cannot read TLS {what} {path}: {source}")]
    Read { what: &'static str, path: PathBuf, source: std::io::Error },
    #[error("TLS {what} {path} holds no PEM block (-----BEGIN ...-----)")]
    NotPem { what: &'static str, path: PathBuf },
}

fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsSetupError> {
    let bytes = std::fs::read(path).map_err(|source| TlsSetupError::Read { what, path: path.to_owned(), source })?;
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(TlsSetupError::NotPem { what, path: path.to_owned() });
    }
    Ok(bytes)
}

/// The rustls server configuration, or `None` when TLS is off. Certificates and keys that parse
/// as PEM but are unusable are reported by tonic when the server is built.
pub fn server_tls(config: &TlsConfig, handshake_timeout: Duration) -> Result<Option<ServerTlsConfig>, TlsSetupError> {
    let (Some(cert), Some(key)) = (&config.cert, &config.key) else {
        return Ok(None);
    };
    let identity = Identity::from_pem(read_pem("certificate", cert)?, read_pem("key", key)?);
    let mut tls = ServerTlsConfig::new().identity(identity).timeout(handshake_timeout);
    if let Some(ca) = &config.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read_pem("client CA", ca)?)).client_auth_optional(false);
    }
    Ok(Some(tls))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_without_cert_and_key_and_clear_errors_otherwise() {
        assert!(server_tls(&TlsConfig::default(), Duration::from_secs(1)).unwrap().is_none());
        let dir = tempfile::tempdir().unwrap();
        let missing = TlsConfig {
            cert: Some(dir.path().join("cert.pem")),
            key: Some(dir.path().join("key.pem")),
            client_ca: None,
        };
        let err = server_tls(&missing, Duration::from_secs(1)).unwrap_err();
        assert!(matches!(err, TlsSetupError::Read { what: "certificate", .. }), "{err}");
        std::fs::write(dir.path().join("cert.pem"), "not pem").unwrap();
        let err = server_tls(&missing, Duration::from_secs(1)).unwrap_err();
        assert!(err.to_string().contains("no PEM block"), "{err}");
    }
}

//! TLS for the gRPC servers and their clients (rustls through tonic).
//!
//! A server given a certificate chain and its private key (PEM files: `--tls-cert`,
//! `--tls-key`) accepts TLS only; a plain-text client is turned away at the handshake. A
//! client reaches it with an `https://` address and checks the server's certificate against
//! the CA of `--tls-ca FILE` (PEM) when given, else against the system's roots. A token (see
//! [`crate::auth`]) then crosses the network encrypted. The Prometheus endpoints stay plain
//! HTTP (read-only, no tokens).
//!
//! Mutual TLS: a server also given `--tls-client-ca FILE` accepts only clients that show a
//! certificate that CA signed; a client shows the one of `--tls-client-cert FILE
//! --tls-client-key FILE`. A client without one is turned away at the handshake, before any
//! call (tokens still decide what an admitted client may do).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Errors of loading TLS material.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A file cannot be read.
    #[error("TLS {what} {path}: {source}")]
    Read {
        /// certificate, key or CA.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file holds no PEM block of the kind needed.
    #[error("TLS {what} {path}: no PEM `{marker}` block in the file")]
    NotPem {
        /// certificate, key or CA.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The block expected, e.g. `BEGIN CERTIFICATE`.
        marker: &'static str,
    },
    /// A certificate without its key, a key without its certificate, or a client CA
    /// without the server's own certificate.
    #[error("TLS needs both a certificate and its key: {given} given, {missing} missing")]
    Incomplete {
        /// The option given.
        given: &'static str,
        /// The one missing.
        missing: &'static str,
    },
    /// rustls refused the certificate and key.
    #[error("TLS certificate {cert} with key {key}: {reason}")]
    Refused {
        /// The certificate file.
        cert: PathBuf,
        /// The key file.
        key: PathBuf,
        /// rustls' words.
        reason: String,
    },
}

/// A server's certificate chain and private key, PEM files, and the CA its clients'
/// certificates must be signed by (mutual TLS), if any.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerTlsFiles {
    /// The certificate chain, leaf first.
    pub cert: PathBuf,
    /// Its private key (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// The CA of the clients' certificates: with it, a client without one is refused.
    pub client_ca: Option<PathBuf>,
}

fn read_pem(what: &'static str, path: &Path, marker: &'static str) -> Result<Vec<u8>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_path_buf(),
        source,
    })?;
    let text = String::from_utf8_lossy(&bytes);
    let found = text.lines().any(|l| l.starts_with("-----BEGIN ") && l.contains(marker));
    if !found {
        return Err(TlsError::NotPem { what, path: path.to_path_buf(), marker });
    }
    Ok(bytes)
}

impl ServerTlsFiles {
    /// From a configuration's two optional paths: TLS when both are given, plain text when
    /// neither, an error when one is.
    pub fn from_options(
        cert: Option<&Path>,
        key: Option<&Path>,
        client_ca: Option<&Path>,
    ) -> Result<Option<ServerTlsFiles>, TlsError> {
        match (cert, key) {
            (Some(c), Some(k)) => Ok(Some(ServerTlsFiles {
                cert: c.to_path_buf(),
                key: k.to_path_buf(),
                client_ca: client_ca.map(Path::to_path_buf),
            })),
            (None, None) if client_ca.is_some() => Err(TlsError::Incomplete {
                given: "tls_client_ca",
                missing: "tls_cert and tls_key",
            }),
            (None, None) => Ok(None),
            (Some(_), None) => Err(TlsError::Incomplete { given: "tls_cert", missing: "tls_key" }),
            (None, Some(_)) => Err(TlsError::Incomplete { given: "tls_key", missing: "tls_cert" }),
        }
    }

    /// Both files as a server configuration; the errors name the file and what is wrong.
    pub fn load(&self) -> Result<ServerTlsConfig, TlsError> {
        let cert = read_pem("certificate", &self.cert, "CERTIFICATE")?;
        let key = read_pem("key", &self.key, "PRIVATE KEY")?;
        let config = ServerTlsConfig::new().identity(Identity::from_pem(cert, key));
        Ok(match &self.client_ca {
            Some(ca) => config.client_ca_root(Certificate::from_pem(read_pem(
                "client CA",
                ca,
                "CERTIFICATE",
            )?)),
            None => config,
        })
    }

    /// The error of a configuration rustls refused (a key that is not the certificate's, a
    /// damaged block), with both files named.
    pub fn refused(&self, e: &(dyn std::error::Error + 'static)) -> TlsError {
        TlsError::Refused {
            cert: self.cert.clone(),
            key: self.key.clone(),
            reason: crate::client::error_chain(e),
        }
    }
}

/// A tonic server builder: with TLS from a configuration's certificate and key paths when
/// both are given (and client certificates required when `client_ca` is), plain text when
/// neither is, an error when only one is.
pub fn server_builder(
    cert: Option<&Path>,
    key: Option<&Path>,
    client_ca: Option<&Path>,
) -> Result<tonic::transport::Server, TlsError> {
    let b = tonic::transport::Server::builder().max_frame_size(crate::MAX_FRAME_BYTES);
    match ServerTlsFiles::from_options(cert, key, client_ca)? {
        None => Ok(b),
        Some(files) => b.tls_config(files.load()?).map_err(|e| files.refused(&e)),
    }
}

static CLIENT_CA: OnceLock<Certificate> = OnceLock::new();
static CLIENT_IDENTITY: OnceLock<Identity> = OnceLock::new();

/// Sets the certificate and key this process's clients show to `https://` servers that
/// require one (`--tls-client-cert`, `--tls-client-key`); call before any client is made.
pub fn set_client_identity_files(cert: &Path, key: &Path) -> Result<(), TlsError> {
    let c = read_pem("client certificate", cert, "CERTIFICATE")?;
    let k = read_pem("client key", key, "PRIVATE KEY")?;
    let _ = CLIENT_IDENTITY.set(Identity::from_pem(c, k));
    Ok(())
}

/// Sets the CA that this process's clients check `https://` servers against (the `--tls-ca`
/// option); call before any client is made.
pub fn set_client_ca_file(path: &Path) -> Result<(), TlsError> {
    let pem = read_pem("CA", path, "CERTIFICATE")?;
    let _ = CLIENT_CA.set(Certificate::from_pem(pem));
    Ok(())
}

/// The client TLS configuration of an `https://` address: the process's CA, else the
/// system's roots.
pub fn client_config() -> ClientTlsConfig {
    let c = match CLIENT_CA.get() {
        Some(ca) => ClientTlsConfig::new().ca_certificate(ca.clone()),
        None => ClientTlsConfig::new().with_native_roots(),
    };
    match CLIENT_IDENTITY.get() {
        Some(id) => c.identity(id.clone()),
        None => c,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_that_are_missing_or_not_pem_are_named() {
        let dir = std::env::temp_dir().join(format!("pmp-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate\n").unwrap();
        let missing = dir.join("missing.pem");
        let files = |cert: &Path, key: &Path, client_ca: Option<&Path>| ServerTlsFiles {
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            client_ca: client_ca.map(Path::to_path_buf),
        };
        let e = files(&missing, &junk, None).load().unwrap_err();
        assert!(e.to_string().contains("TLS certificate") && e.to_string().contains("missing.pem"));
        let e = files(&junk, &junk, None).load().unwrap_err();
        assert!(matches!(e, TlsError::NotPem { marker: "CERTIFICATE", .. }), "{e}");
        // A client CA without the server's own certificate is half a set-up.
        let e = ServerTlsFiles::from_options(None, None, Some(&junk)).unwrap_err();
        assert!(e.to_string().contains("tls_client_ca given"), "{e}");
        assert!(
            set_client_identity_files(&junk, &junk).unwrap_err().to_string().contains("junk.pem")
        );
        assert!(set_client_ca_file(&junk).unwrap_err().to_string().contains("junk.pem"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

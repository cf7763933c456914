//! Development certificates: a private CA with one server and one client certificate, for
//! TLS and mutual TLS between machines of one deployment (`pmp certs`, and a server's
//! `--tls-init`, which the compose file uses).
//!
//! [`CertificateSet::create`] writes into one directory, under fixed names ([`CA_CERT`],
//! [`SERVER_CERT`], …): the CA's certificate and key, a server certificate valid for the given
//! host names and addresses (every server of the deployment shows the same one), and a client
//! certificate for `--tls-client-cert`. Keys are ECDSA P-256, readable by the owner only.
//! Several processes may race to create the same set (the replay and the learner of one
//! compose project start together): one set wins whole, the others wait for it and use it.
//!
//! This is a development CA: whoever can read the directory can issue themselves a
//! certificate. A production deployment brings certificates from its own CA (SECURITY.md).

use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};

/// The CA's certificate: what clients pass as `--tls-ca` and servers as `--tls-client-ca`.
pub const CA_CERT: &str = "ca.pem";
/// The CA's private key (kept so that more certificates can be issued by hand).
pub const CA_KEY: &str = "ca.key";
/// The servers' certificate (`--tls-cert`).
pub const SERVER_CERT: &str = "server.pem";
/// The servers' private key (`--tls-key`).
pub const SERVER_KEY: &str = "server.key";
/// The clients' certificate (`--tls-client-cert`, mutual TLS).
pub const CLIENT_CERT: &str = "client.pem";
/// The clients' private key (`--tls-client-key`).
pub const CLIENT_KEY: &str = "client.key";

/// The names a server certificate is valid for by default: this machine, and the service
/// names of the compose file and the Kubernetes manifests.
pub const DEFAULT_HOSTS: [&str; 7] =
    ["localhost", "127.0.0.1", "::1", "replay", "learner", "pmp-replay", "pmp-learner"];

/// Days a set is valid unless told otherwise (`pmp certs --days`; `--tls-init` always).
pub const DEFAULT_DAYS: u32 = 365;

/// How long a process that lost the race waits for the winner's last file.
const RACE_WAIT: Duration = Duration::from_secs(60);

/// Errors of making development certificates.
#[derive(Debug, thiserror::Error)]
pub enum CertsError {
    /// A file or the directory cannot be written or read.
    #[error("certificates {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A host name that cannot go into a certificate.
    #[error("certificate host `{host}`: {reason}")]
    Host {
        /// The name given.
        host: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The key or certificate generation failed.
    #[error("certificate generation: {0}")]
    Generate(String),
    /// Part of a set is in the directory, so a new one would not match it.
    #[error(
        "{dir} holds {present} but not {missing}: remove the directory's certificates or pick another one"
    )]
    Partial {
        /// The directory.
        dir: PathBuf,
        /// A file that is there.
        present: &'static str,
        /// A file that is not.
        missing: &'static str,
    },
    /// Another process started the set and did not finish it in time.
    #[error(
        "{dir}: another process began writing the certificates {wait_s} s ago and has not written {missing}; remove the directory's files and start again"
    )]
    Unfinished {
        /// The directory.
        dir: PathBuf,
        /// Seconds waited.
        wait_s: u64,
        /// The file still missing.
        missing: &'static str,
    },
}

impl From<rcgen::Error> for CertsError {
    fn from(e: rcgen::Error) -> Self {
        CertsError::Generate(e.to_string())
    }
}

/// The files of one set, in the order they are written (the server certificate last, so that
/// its presence means the set is whole).
const FILES: [&str; 6] = [CA_CERT, CA_KEY, CLIENT_KEY, CLIENT_CERT, SERVER_KEY, SERVER_CERT];

/// A CA with one server and one client certificate, as PEM text.
#[derive(Clone)]
pub struct CertificateSet {
    /// [`CA_CERT`].
    pub ca_cert: String,
    /// [`CA_KEY`].
    pub ca_key: String,
    /// [`SERVER_CERT`].
    pub server_cert: String,
    /// [`SERVER_KEY`].
    pub server_key: String,
    /// [`CLIENT_CERT`].
    pub client_cert: String,
    /// [`CLIENT_KEY`].
    pub client_key: String,
}

impl std::fmt::Debug for CertificateSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CertificateSet").finish_non_exhaustive()
    }
}

/// What [`CertificateSet::create`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Created {
    /// This call wrote the set.
    Written,
    /// A whole set was there already (or another process wrote it meanwhile); it is kept.
    Kept,
}

/// A host of a certificate: an IP address or a DNS name.
fn check_host(host: &str) -> Result<(), CertsError> {
    if host.parse::<IpAddr>().is_ok() {
        return Ok(());
    }
    let bad = |reason: &str| CertsError::Host { host: host.to_string(), reason: reason.into() };
    if host.is_empty() || host.len() > 253 {
        return Err(bad("a DNS name has 1 to 253 characters"));
    }
    let ok = host.split('.').all(|label| {
        !label.is_empty()
            && label.len() <= 63
            && !label.starts_with('-')
            && !label.ends_with('-')
            && label.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '*')
    });
    if !ok {
        return Err(bad("not an IP address nor a DNS name (letters, digits, `-` and `.`)"));
    }
    Ok(())
}

/// A certificate's validity from now: a day back (clocks of a deployment differ) to `days`
/// ahead.
fn validity(params: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    params.not_before = now - time::Duration::days(1);
    params.not_after = now + time::Duration::days(i64::from(days));
}

impl CertificateSet {
    /// A fresh CA ("PMP-DRL development CA") and, signed by it, a server certificate for
    /// `hosts` (IP addresses and DNS names) and a client certificate, all valid for `days`.
    pub fn generate(hosts: &[String], days: u32) -> Result<CertificateSet, CertsError> {
        if hosts.is_empty() {
            return Err(CertsError::Host {
                host: String::new(),
                reason: "a server certificate needs at least one host".into(),
            });
        }
        for h in hosts {
            check_host(h)?;
        }
        let ca_key = KeyPair::generate()?;
        let mut ca = CertificateParams::new(Vec::<String>::new())?;
        ca.distinguished_name.push(DnType::CommonName, "PMP-DRL development CA");
        ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        validity(&mut ca, days);
        let ca_key_pem = ca_key.serialize_pem();
        let ca = CertifiedIssuer::self_signed(ca, ca_key)?;

        let leaf = |names: Vec<String>, cn: &str, eku: ExtendedKeyUsagePurpose| {
            let key = KeyPair::generate()?;
            let mut p = CertificateParams::new(names)?;
            p.distinguished_name.push(DnType::CommonName, cn);
            p.is_ca = IsCa::ExplicitNoCa;
            p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
            p.extended_key_usages = vec![eku];
            p.use_authority_key_identifier_extension = true;
            validity(&mut p, days);
            let cert = p.signed_by(&key, &ca)?;
            Ok::<_, CertsError>((cert.pem(), key.serialize_pem()))
        };
        let (server_cert, server_key) =
            leaf(hosts.to_vec(), "PMP-DRL server", ExtendedKeyUsagePurpose::ServerAuth)?;
        let (client_cert, client_key) = leaf(
            vec!["pmp-client".to_string()],
            "PMP-DRL client",
            ExtendedKeyUsagePurpose::ClientAuth,
        )?;
        Ok(CertificateSet {
            ca_cert: ca.pem(),
            ca_key: ca_key_pem,
            server_cert,
            server_key,
            client_cert,
            client_key,
        })
    }

    fn text(&self, file: &str) -> &str {
        match file {
            CA_CERT => &self.ca_cert,
            CA_KEY => &self.ca_key,
            SERVER_CERT => &self.server_cert,
            SERVER_KEY => &self.server_key,
            CLIENT_CERT => &self.client_cert,
            _ => &self.client_key,
        }
    }

    /// Makes a set (as [`Self::generate`]) in `dir` unless a whole one is there: returns
    /// whether this call wrote it. Part of a set in `dir` is an error (it would not match a
    /// new one). When processes race, the first to write [`CA_CERT`] writes the rest; the
    /// others wait (up to a minute) for its [`SERVER_CERT`], the last file.
    pub fn create(dir: &Path, hosts: &[String], days: u32) -> Result<Created, CertsError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CertsError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let present: Vec<&'static str> =
            FILES.into_iter().filter(|f| dir.join(f).exists()).collect();
        if present.len() == FILES.len() {
            return Ok(Created::Kept);
        }
        if let Some(&first) = present.first() {
            // Another process may be writing the set right now: its CA comes first.
            if dir.join(CA_CERT).exists() {
                return wait_for_set(dir);
            }
            let missing = FILES.into_iter().find(|f| !present.contains(f)).unwrap_or(CA_CERT);
            return Err(CertsError::Partial { dir: dir.to_path_buf(), present: first, missing });
        }
        let set = CertificateSet::generate(hosts, days)?;
        let write = |file: &str| {
            crate::auth::write_file_once(&dir.join(file), set.text(file).as_bytes())
                .map_err(|(path, source)| CertsError::Io { path, source })
        };
        if !write(CA_CERT)? {
            return wait_for_set(dir);
        }
        for &file in &FILES[1..] {
            if !write(file)? {
                return Err(CertsError::Partial {
                    dir: dir.to_path_buf(),
                    present: file,
                    missing: SERVER_CERT,
                });
            }
        }
        Ok(Created::Written)
    }
}

/// Waits for another process's set in `dir` to be whole.
fn wait_for_set(dir: &Path) -> Result<Created, CertsError> {
    let t0 = Instant::now();
    while t0.elapsed() < RACE_WAIT {
        if FILES.iter().all(|f| dir.join(f).exists()) {
            return Ok(Created::Kept);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let missing = FILES.into_iter().find(|f| !dir.join(f).exists()).unwrap_or(SERVER_CERT);
    Err(CertsError::Unfinished { dir: dir.to_path_buf(), wait_s: RACE_WAIT.as_secs(), missing })
}

/// [`DEFAULT_HOSTS`] as owned strings.
pub fn default_hosts() -> Vec<String> {
    DEFAULT_HOSTS.iter().map(|h| h.to_string()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("pmp-certs-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_set_is_written_once_and_kept_after() {
        let dir = temp_dir("once");
        let hosts = default_hosts();
        assert_eq!(CertificateSet::create(&dir, &hosts, 30).unwrap(), Created::Written);
        let ca = std::fs::read_to_string(dir.join(CA_CERT)).unwrap();
        assert!(ca.starts_with("-----BEGIN CERTIFICATE-----"), "{ca}");
        let key = std::fs::read_to_string(dir.join(SERVER_KEY)).unwrap();
        assert!(key.contains("PRIVATE KEY"), "{key}");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join(CA_KEY)).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "keys are the owner's only: {mode:o}");
        assert_eq!(CertificateSet::create(&dir, &hosts, 30).unwrap(), Created::Kept);
        assert_eq!(std::fs::read_to_string(dir.join(CA_CERT)).unwrap(), ca, "kept as it was");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn racing_processes_end_with_one_whole_set() {
        let dir = temp_dir("race");
        let hosts = default_hosts();
        let results: Vec<Created> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4)
                .map(|_| s.spawn(|| CertificateSet::create(&dir, &hosts, 30).unwrap()))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(results.iter().filter(|r| **r == Created::Written).count(), 1, "{results:?}");
        assert!(FILES.iter().all(|f| dir.join(f).exists()));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn part_of_a_set_and_bad_hosts_are_refused_by_name() {
        let dir = temp_dir("partial");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(SERVER_KEY), "x").unwrap();
        let e = CertificateSet::create(&dir, &default_hosts(), 30).unwrap_err();
        assert!(matches!(e, CertsError::Partial { present: SERVER_KEY, .. }), "{e}");
        assert!(e.to_string().contains("server.key"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        for bad in ["", "bad host", "a..b", "-x.example"] {
            let e = CertificateSet::generate(&[bad.to_string()], 1).unwrap_err();
            assert!(matches!(e, CertsError::Host { .. }), "{bad:?}: {e}");
        }
        assert!(CertificateSet::generate(&[], 1).is_err());
    }
}

//! Client side: endpoints with sane limits, connecting with exponential backoff.

use std::time::Duration;

use tonic::transport::{Channel, Endpoint};

/// Errors of connecting.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The address is not a valid URI.
    #[error("bad server address `{addr}`: {reason}")]
    Address {
        /// The address given.
        addr: String,
        /// What is wrong.
        reason: String,
    },
    /// No connection within the allotted attempts.
    #[error("cannot connect to {addr} after {attempts} attempts: {last}")]
    Unreachable {
        /// The address.
        addr: String,
        /// Attempts made.
        attempts: u32,
        /// The last error.
        last: String,
    },
}

/// Normalises `addr` (`host:port` gets `http://`) into an endpoint with keep-alive and
/// connect timeouts; an `https://` address speaks TLS and checks the server's certificate
/// ([`crate::tls::client_config`]: the `--tls-ca` CA, else the system's roots).
pub fn endpoint(addr: &str) -> Result<Endpoint, ConnectError> {
    let uri = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
    let bad = |reason: String| ConnectError::Address { addr: addr.to_string(), reason };
    let tls = uri.starts_with("https://");
    let mut ep = Endpoint::from_shared(uri)
        .map_err(|e| bad(e.to_string()))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .max_frame_size(crate::MAX_FRAME_BYTES)
        .http2_keep_alive_interval(Duration::from_secs(20))
        .keep_alive_timeout(Duration::from_secs(20));
    if tls {
        ep = ep.tls_config(crate::tls::client_config()).map_err(|e| bad(error_chain(&e)))?;
    }
    Ok(ep)
}

/// Backoff between attempts: starts at `initial`, doubles up to `max`.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    /// First wait.
    pub initial: Duration,
    /// Longest wait.
    pub max: Duration,
    /// Attempts before giving up (`None`: forever).
    pub attempts: Option<u32>,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(5),
            attempts: Some(60),
        }
    }
}

impl Backoff {
    /// The wait before attempt `n` (0-based, so attempt 0 waits nothing).
    pub fn delay(&self, n: u32) -> Duration {
        if n == 0 {
            return Duration::ZERO;
        }
        let factor = 1u32.checked_shl(n.saturating_sub(1).min(20)).unwrap_or(u32::MAX);
        self.initial.saturating_mul(factor).min(self.max)
    }
}

/// Connects to `addr`, retrying with `backoff` (a server that is still starting, or
/// restarting, is waited for).
pub async fn connect(addr: &str, backoff: Backoff) -> Result<Channel, ConnectError> {
    let ep = endpoint(addr)?;
    let mut n = 0u32;
    loop {
        tokio::time::sleep(backoff.delay(n)).await;
        match ep.connect().await {
            Ok(ch) => return Ok(ch),
            Err(e) => {
                n += 1;
                if backoff.attempts.is_some_and(|a| n >= a) {
                    return Err(ConnectError::Unreachable {
                        addr: addr.to_string(),
                        attempts: n,
                        last: error_chain(&e),
                    });
                }
                tracing::debug!(addr, attempt = n, error = %error_chain(&e), "connect failed; retrying");
            }
        }
    }
}

/// An error with its sources, `a: b: c`.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let m = c.to_string();
        if !s.contains(&m) {
            s.push_str(": ");
            s.push_str(&m);
        }
        cur = c.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_the_maximum() {
        let b = Backoff {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(1),
            attempts: None,
        };
        let d: Vec<u128> = (0..7).map(|n| b.delay(n).as_millis()).collect();
        assert_eq!(d, vec![0, 100, 200, 400, 800, 1000, 1000]);
        assert_eq!(b.delay(200), Duration::from_secs(1));
    }

    #[test]
    fn addresses_without_a_scheme_get_http() {
        assert!(endpoint("127.0.0.1:1").is_ok());
        assert!(endpoint("http://127.0.0.1:1").is_ok());
        assert!(matches!(endpoint("http://bad host:1"), Err(ConnectError::Address { .. })));
    }
}

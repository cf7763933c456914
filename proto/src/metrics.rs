//! A small Prometheus registry (counters, gauges, gauges computed at scrape time) and the HTTP
//! endpoint that serves it in the text exposition format at `/metrics`.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

/// A monotonically increasing count.
#[derive(Debug, Clone, Default)]
pub struct Counter(Arc<AtomicU64>);

impl Counter {
    /// Adds `n`.
    pub fn add(&self, n: u64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }

    /// Adds 1.
    pub fn inc(&self) {
        self.add(1);
    }

    /// The count.
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A value that goes up and down.
#[derive(Debug, Clone, Default)]
pub struct Gauge(Arc<AtomicU64>);

impl Gauge {
    /// Sets the value.
    pub fn set(&self, v: f64) {
        self.0.store(v.to_bits(), Ordering::Relaxed);
    }

    /// The value.
    pub fn get(&self) -> f64 {
        f64::from_bits(self.0.load(Ordering::Relaxed))
    }
}

type GaugeFn = Box<dyn Fn() -> f64 + Send + Sync>;

enum Value {
    Counter(Counter),
    Gauge(Gauge),
    Computed(GaugeFn),
}

struct Metric {
    name: String,
    help: String,
    value: Value,
}

/// Named metrics of one process; cheap to clone (shared).
#[derive(Clone, Default)]
pub struct Registry {
    metrics: Arc<Mutex<Vec<Metric>>>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registry").finish_non_exhaustive()
    }
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Registry {
        Registry::default()
    }

    fn push(&self, name: &str, help: &str, value: Value) {
        if let Ok(mut m) = self.metrics.lock() {
            m.push(Metric { name: name.to_string(), help: help.to_string(), value });
        }
    }

    /// Registers a counter (`name` should end in `_total`).
    pub fn counter(&self, name: &str, help: &str) -> Counter {
        let c = Counter::default();
        self.push(name, help, Value::Counter(c.clone()));
        c
    }

    /// Registers a gauge.
    pub fn gauge(&self, name: &str, help: &str) -> Gauge {
        let g = Gauge::default();
        self.push(name, help, Value::Gauge(g.clone()));
        g
    }

    /// Registers a gauge whose value `f` computes at every scrape.
    pub fn gauge_fn(&self, name: &str, help: &str, f: impl Fn() -> f64 + Send + Sync + 'static) {
        self.push(name, help, Value::Computed(Box::new(f)));
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let Ok(m) = self.metrics.lock() else { return out };
        for metric in m.iter() {
            let (kind, v) = match &metric.value {
                Value::Counter(c) => ("counter", c.get() as f64),
                Value::Gauge(g) => ("gauge", g.get()),
                Value::Computed(f) => ("gauge", f()),
            };
            let _ = writeln!(out, "# HELP {} {}", metric.name, metric.help);
            let _ = writeln!(out, "# TYPE {} {kind}", metric.name);
            if v.is_finite() {
                let _ = writeln!(out, "{} {v}", metric.name);
            } else {
                let _ = writeln!(out, "{} NaN", metric.name);
            }
        }
        out
    }
}

/// Serves `registry` over HTTP/1.1 on `listener` (`GET /metrics`; anything else is 404)
/// until `shutdown` resolves.
pub async fn serve(
    listener: TcpListener,
    registry: Registry,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) {
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => return,
            accepted = listener.accept() => {
                let Ok((mut sock, _)) = accepted else { continue };
                let registry = registry.clone();
                tokio::spawn(async move {
                    let mut buf = vec![0u8; 4096];
                    let mut n = 0;
                    // Read until the end of the request head (or 4 KiB).
                    while n < buf.len() {
                        match tokio::time::timeout(
                            std::time::Duration::from_secs(5),
                            sock.read(&mut buf[n..]),
                        )
                        .await
                        {
                            Ok(Ok(0)) | Err(_) | Ok(Err(_)) => break,
                            Ok(Ok(k)) => {
                                n += k;
                                if buf[..n].windows(4).any(|w| w == b"\r\n\r\n") {
                                    break;
                                }
                            }
                        }
                    }
                    let head = String::from_utf8_lossy(&buf[..n]);
                    let path = head.split_whitespace().nth(1).unwrap_or("");
                    let (status, ctype, body) = if path == "/metrics" || path.starts_with("/metrics?") {
                        ("200 OK", "text/plain; version=0.0.4", registry.render())
                    } else {
                        ("404 Not Found", "text/plain", "not found: try /metrics\n".to_string())
                    };
                    let resp = format!(
                        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                        body.len()
                    );
                    let _ = sock.write_all(resp.as_bytes()).await;
                    let _ = sock.shutdown().await;
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_uses_the_exposition_format() {
        let r = Registry::new();
        let c = r.counter("pmp_test_total", "A test counter.");
        let g = r.gauge("pmp_test_gauge", "A test gauge.");
        r.gauge_fn("pmp_test_computed", "Computed.", || 2.5);
        c.add(3);
        g.set(-1.5);
        let text = r.render();
        assert!(text.contains("# TYPE pmp_test_total counter\npmp_test_total 3\n"), "{text}");
        assert!(text.contains("pmp_test_gauge -1.5\n"), "{text}");
        assert!(text.contains("# TYPE pmp_test_computed gauge\npmp_test_computed 2.5\n"), "{text}");
    }
}

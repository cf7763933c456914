//! What every server does the same way: bind (port 0 allowed), health checking, reflection,
//! graceful shutdown on SIGTERM or Ctrl-C.

use std::net::SocketAddr;

use tokio::net::TcpListener;

/// Errors of the server plumbing.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Binding a listening address failed.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The address does not parse or resolve.
    #[error("bad listen address `{addr}`: {reason}")]
    Address {
        /// The address given.
        addr: String,
        /// What is wrong.
        reason: String,
    },
    /// Building the reflection service failed.
    #[error("reflection: {0}")]
    Reflection(String),
}

/// Binds `addr` (`HOST:PORT`, port 0 picks a free one) and returns the listener with the
/// address it got.
pub async fn bind(addr: &str) -> Result<(TcpListener, SocketAddr), ServeError> {
    let l = TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind { addr: addr.to_string(), source })?;
    let local =
        l.local_addr().map_err(|source| ServeError::Bind { addr: addr.to_string(), source })?;
    Ok((l, local))
}

/// The incoming-connection stream tonic serves from a bound listener, with TCP_NODELAY on
/// every accepted socket (tonic applies its own `tcp_nodelay` only to listeners it binds;
/// with Nagle's algorithm on, small responses wait for delayed ACKs, about 40 ms each).
pub fn incoming(
    l: TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use tokio_stream::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(l).map(|s| {
        let s = s?;
        s.set_nodelay(true)?;
        Ok(s)
    })
}

/// The standard gRPC health service (`grpc.health.v1.Health`) with `services` marked serving
/// (and the server as a whole, the empty name).
pub async fn health(
    services: &[&str],
) -> (
    tonic_health::server::HealthReporter,
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
) {
    let (reporter, service) = tonic_health::server::health_reporter();
    for s in services {
        reporter.set_service_status(*s, tonic_health::ServingStatus::Serving).await;
    }
    reporter.set_service_status("", tonic_health::ServingStatus::Serving).await;
    (reporter, service)
}

/// Marks `services` and the server as a whole NOT_SERVING (a server whose work stopped
/// but whose port is still open).
pub async fn set_not_serving(reporter: &tonic_health::server::HealthReporter, services: &[&str]) {
    for s in services {
        reporter.set_service_status(*s, tonic_health::ServingStatus::NotServing).await;
    }
    reporter.set_service_status("", tonic_health::ServingStatus::NotServing).await;
}

/// gRPC server reflection (v1) over the `pmp.v1` descriptors and the health service, so that
/// stock clients (`grpcurl`, Python `grpcio`) can list and call the services.
pub fn reflection() -> Result<
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
    ServeError,
> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServeError::Reflection(e.to_string()))
}

/// Resolves when the process gets SIGTERM or Ctrl-C (SIGINT).
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("Ctrl-C: shutting down"),
        _ = term => tracing::info!("SIGTERM: shutting down"),
    }
}

/// Seconds open connections get to finish after shutdown starts.
pub const GRACE: std::time::Duration = std::time::Duration::from_secs(3);

/// Runs `serve` (a server future with graceful shutdown) until it ends, or until [`GRACE`]
/// after `started` fires: clients that keep streams open (actors, weight subscribers) then
/// have their connections closed instead of holding the process.
pub async fn with_grace<F, T>(
    serve: F,
    started: tokio::sync::oneshot::Receiver<()>,
) -> Result<T, tonic::transport::Error>
where
    F: std::future::Future<Output = Result<T, tonic::transport::Error>>,
    T: Default,
{
    tokio::pin!(serve);
    let grace = async {
        if started.await.is_ok() {
            tokio::time::sleep(GRACE).await;
        } else {
            std::future::pending::<()>().await;
        }
    };
    tokio::select! {
        r = &mut serve => r,
        _ = grace => {
            tracing::info!(grace_s = GRACE.as_secs(), "closing connections still open after the grace period");
            Ok(T::default())
        }
    }
}

/// The tracing span of one gRPC request (`grpc` with the method path), for
/// `Server::builder().trace_fn(…)`: log lines of a handler carry the call they belong to.
pub fn request_span(req: &http::Request<()>) -> tracing::Span {
    tracing::debug_span!("grpc", method = %req.uri().path())
}

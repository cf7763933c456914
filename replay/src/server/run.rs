//! Running a replay server: [`spawn`] binds it (gRPC, health, reflection, metrics), takes
//! periodic snapshots, and on shutdown drains the streams and writes the final snapshot.

use super::*;

/// A running replay server.
#[derive(Debug)]
pub struct ReplayHandle {
    /// The gRPC address it listens on.
    pub addr: SocketAddr,
    /// The metrics address, when enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// The table state.
    pub shared: Arc<Shared>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ReplayError>>,
}

impl ReplayHandle {
    /// Stops the server (snapshot written when configured) and waits for it.
    pub async fn shutdown(mut self) -> Result<(), ReplayError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.wait().await
    }

    /// Waits for the server to end by itself (e.g. on a signal).
    pub async fn wait(self) -> Result<(), ReplayError> {
        match self.task.await {
            Ok(r) => r,
            Err(e) => Err(ReplayError::Config(format!("server task failed: {e}"))),
        }
    }
}

/// Starts a replay server on the current tokio runtime. It stops on [`ReplayHandle::shutdown`]
/// or, with `on_signal`, on SIGTERM / Ctrl-C.
pub async fn spawn(cfg: ReplayConfig, on_signal: bool) -> Result<ReplayHandle, ReplayError> {
    let registry = Registry::new();
    let auth = pmp_proto::auth::AuthLayer::from_file(cfg.auth_tokens.as_deref())
        .map_err(|e| ReplayError::Config(e.to_string()))?;
    let builder = pmp_proto::tls::server_builder(
        cfg.tls_cert.as_deref(),
        cfg.tls_key.as_deref(),
        cfg.tls_client_ca.as_deref(),
    )
    .map_err(|e| ReplayError::Config(e.to_string()))?;
    let svc = ReplayService::new(cfg.clone(), &registry)?;
    let shared = svc.shared();
    let (listener, addr) = pmp_proto::serve::bind(&cfg.listen).await?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (mstop_tx, mstop_rx) = tokio::sync::oneshot::channel::<()>();
    let metrics_addr = match &cfg.metrics_listen {
        Some(m) => {
            let (ml, maddr) = pmp_proto::serve::bind(m).await?;
            tokio::spawn(pmp_proto::metrics::serve(ml, registry.clone(), async move {
                let _ = mstop_rx.await;
            }));
            Some(maddr)
        }
        None => None,
    };
    let (_reporter, health) = pmp_proto::serve::health(&["pmp.v1.Replay"]).await;
    let reflection = pmp_proto::serve::reflection()?;
    let snap_shared = Arc::clone(&shared);
    let every = cfg.snapshot_every_s;
    let periodic = (cfg.snapshot.is_some() && every > 0).then(|| {
        let sh = Arc::clone(&shared);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(every));
            tick.tick().await;
            loop {
                tick.tick().await;
                let sh = Arc::clone(&sh);
                match tokio::task::spawn_blocking(move || sh.save_snapshot()).await {
                    Ok(Err(e)) => tracing::error!(error = %e, "periodic snapshot failed"),
                    Err(e) => tracing::error!(error = %e, "periodic snapshot task failed"),
                    Ok(Ok(())) => tracing::debug!("periodic snapshot written"),
                }
            }
        })
    });
    tracing::info!(%addr, metrics = ?metrics_addr, capacity = cfg.capacity, sampler = cfg.sampler.name(), tls = cfg.tls_cert.is_some(), "replay server listening");
    let task = tokio::spawn(async move {
        let (fired_tx, fired_rx) = tokio::sync::oneshot::channel::<()>();
        let closing = Arc::clone(&snap_shared);
        let stop = async move {
            if on_signal {
                tokio::select! {
                    _ = stop_rx => {}
                    _ = pmp_proto::serve::shutdown_signal() => {}
                }
            } else {
                let _ = stop_rx.await;
            }
            // End the open streams and waiting calls so that the server can drain.
            closing.closing.send_replace(true);
            closing.changed.notify_waiters();
            let _ = fired_tx.send(());
        };
        let serve = builder
            .trace_fn(pmp_proto::serve::request_span)
            .layer(auth)
            .add_service(health)
            .add_service(reflection)
            .add_service(svc.into_server())
            .serve_with_incoming_shutdown(pmp_proto::serve::incoming(listener), stop);
        let served = pmp_proto::serve::with_grace(serve, fired_rx).await;
        let _ = mstop_tx.send(());
        if let Some(p) = periodic {
            p.abort();
        }
        // Blocked calls end with the server; the snapshot records what was stored.
        let saved = tokio::task::spawn_blocking(move || snap_shared.save_snapshot())
            .await
            .map_err(|e| ReplayError::Config(format!("snapshot task failed: {e}")))?;
        if let Err(e) = &saved {
            tracing::error!(error = %e, "final snapshot failed");
        }
        served?;
        saved?;
        tracing::info!("replay server stopped");
        Ok(())
    });
    Ok(ReplayHandle { addr, metrics_addr, shared, stop: Some(stop_tx), task })
}

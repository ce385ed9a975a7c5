//! The HTTP server over the running service: starts the service (`service::runtime`), works
//! out the API keys, binds the socket and serves [`router`]. [`start`] returns a
//! [`RunningServer`] (address, API key, shutdown); `gonio serve` and the integration tests
//! both use it.
//!
//! Graceful shutdown order: stop accepting connections, let the service's workers reach a
//! safe point and stop the motor (`service::runtime::Running::stop`), wait for the HTTP server,
//! close the database.

use super::{AppState, metrics::Metrics, router};
use crate::config::Config;
use crate::service::Service;
use crate::service::runtime::{self, Running, StartError};
use crate::store::StoreError;
use rand::TryRng;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::task::JoinHandle;

/// Name of the generated key file in the data dir.
pub const KEY_FILE: &str = "api-key";

#[derive(Debug, Error)]
pub enum ServerError {
    #[error(transparent)]
    Start(#[from] StartError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error(transparent)]
    Key(#[from] super::auth::KeyError),
    #[error("API key file {path}: {source}")]
    KeyFile {
        path: String,
        source: std::io::Error,
    },
}

pub struct RunningServer {
    pub addr: SocketAddr,
    /// The first accepted key entry (the generated key when none is configured; a configured
    /// `sha256:` entry stays a hash). Never logged.
    pub api_key: String,
    /// True when the key was generated (and stored in the data dir) rather than configured.
    pub key_generated: bool,
    pub state: AppState,
    running: Running,
    http: JoinHandle<()>,
}

/// Configured keys, or the key stored in the data dir, or a new one (saved with mode 0600).
fn api_keys(cfg: &Config, service: &Service) -> Result<(Vec<String>, bool), ServerError> {
    if !cfg.api.keys.is_empty() {
        return Ok((cfg.api.keys.clone(), false));
    }
    let data = service.store().data_dir();
    let path = data.path(KEY_FILE);
    let err = |source| ServerError::KeyFile {
        path: path.display().to_string(),
        source,
    };
    if let Ok(text) = std::fs::read_to_string(&path) {
        let key = text.trim().to_string();
        if key.len() >= 16 {
            return Ok((vec![key], true));
        }
    }
    let mut raw = [0u8; 24];
    rand::rngs::SysRng.try_fill_bytes(&mut raw).map_err(|e| {
        err(std::io::Error::other(format!(
            "the system random source failed: {e}"
        )))
    })?;
    let key: String = raw.iter().map(|b| format!("{b:02x}")).collect();
    data.write_atomic(KEY_FILE, format!("{key}\n").as_bytes())
        .map_err(|e| match e {
            StoreError::File { source, .. } => err(source),
            other => err(std::io::Error::other(other.to_string())),
        })?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).map_err(err)?;
    }
    Ok((vec![key], true))
}

/// Starts the service and the HTTP server; returns once the socket is bound.
pub async fn start(config: Config) -> Result<RunningServer, ServerError> {
    let listen = config.listen;
    let data_dir = config.data_dir.clone();
    let running = runtime::start(config).await?;
    let service = running.service.clone();
    let (keys, key_generated) = api_keys(service.config(), &service)?;
    let fail_limit = service.config().api.auth_failures_per_minute;
    let state = AppState {
        service,
        keys: Arc::new(super::auth::Keys::new(&keys, fail_limit)?),
        metrics: Arc::new(Metrics::default()),
    };
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(|source| ServerError::Bind {
            addr: listen,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| ServerError::Bind {
        addr: listen,
        source,
    })?;
    let app = router(state.clone());
    let mut stop_http = running.stopping();
    let http = tokio::spawn(async move {
        let graceful = async move {
            let _ = stop_http.wait_for(|s| *s).await;
        };
        // Connection info: the failed-key limit counts per client address.
        if let Err(e) = axum::serve(
            listener,
            app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(graceful)
        .await
        {
            tracing::error!(error = %e, "HTTP server failed");
        }
    });
    tracing::info!(%addr, data_dir = %data_dir.display(), "gonio serving");
    Ok(RunningServer {
        addr,
        api_key: keys[0].clone(),
        key_generated,
        state,
        running,
        http,
    })
}

impl RunningServer {
    /// Graceful shutdown (see the module doc), bounded.
    pub async fn shutdown(self) {
        let service = self.running.stop().await;
        let _ = tokio::time::timeout(Duration::from_secs(10), self.http).await;
        service.close().await;
    }
}

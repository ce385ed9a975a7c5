//! The running service: opens the store, recovers the queue, opens the instruments, starts the
//! workers and serves the router on a socket. [`start`] returns a [`RunningServer`] (address,
//! API key, shutdown); `gonio serve` and the integration tests both use it.
//!
//! Graceful shutdown order: stop accepting connections and work, tell running jobs to reach a
//! safe point (a sweep finishes its current point, stores it, stops the motor and is marked
//! interrupted), wait for the workers, stop the motor, close the database.

use super::{AppState, metrics::Metrics, router};
use crate::config::Config;
use crate::queue::compute::ComputeRunner;
use crate::queue::worker::run_lane;
use crate::queue::{Control, JobSpec, Lane, Queue, QueueError};
use crate::store::sweeps::SweepState;
use crate::store::{Store, StoreError};
use crate::sweep::Instruments;
use crate::sweep::executor::InstrumentRunner;
use crate::sweep::rig::{self, RigError};
use rand::TryRng;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// Name of the generated key file in the data dir.
pub const KEY_FILE: &str = "api-key";

/// How long shutdown waits for running jobs to reach a safe point.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(60);

#[derive(Debug, Error)]
pub enum ServerError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Queue(#[from] QueueError),
    #[error(transparent)]
    Instruments(#[from] RigError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("API key file {path}: {source}")]
    KeyFile {
        path: String,
        source: std::io::Error,
    },
}

pub struct RunningServer {
    pub addr: SocketAddr,
    /// The first accepted API key (the generated one when none is configured).
    pub api_key: String,
    /// True when the key was generated (and stored in the data dir) rather than configured.
    pub key_generated: bool,
    pub state: AppState,
    shutdown: watch::Sender<bool>,
    http: JoinHandle<()>,
    workers: Vec<JoinHandle<()>>,
}

/// Configured keys, or the key stored in the data dir, or a new one (saved with mode 0600).
fn api_keys(cfg: &Config, store: &Store) -> Result<(Vec<String>, bool), ServerError> {
    if !cfg.api.keys.is_empty() {
        return Ok((cfg.api.keys.clone(), false));
    }
    let path = store.data_dir().path(KEY_FILE);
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
    store
        .data_dir()
        .write_atomic(KEY_FILE, format!("{key}\n").as_bytes())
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

/// Marks sweeps whose jobs the previous process left running as interrupted.
async fn recover(queue: &Queue, store: &Store) -> Result<(), ServerError> {
    for job in queue.recover().await? {
        tracing::warn!(
            job = job.id,
            kind = job.spec.kind(),
            "job was running when the server stopped; now interrupted"
        );
        if let JobSpec::Sweep { sweep_id } = job.spec {
            store
                .sweep_set_state(
                    sweep_id,
                    SweepState::Interrupted,
                    Some("server stopped mid-sweep; resume to continue"),
                )
                .await?;
        }
    }
    Ok(())
}

/// Starts everything; returns once the socket is bound.
pub async fn start(config: Config) -> Result<RunningServer, ServerError> {
    let config = Arc::new(config);
    let store = Store::open(&config.data_dir).await?;
    let (keys, key_generated) = api_keys(&config, &store)?;
    let queue = Queue::new(
        store.clone(),
        config.workers.max_attempts,
        Duration::from_secs_f64(config.workers.retry_backoff_s),
    );
    recover(&queue, &store).await?;
    let instruments: Instruments = rig::open(&config).await?;
    let metrics = Arc::new(Metrics::default());
    let state = AppState {
        config: config.clone(),
        store: store.clone(),
        queue: queue.clone(),
        instruments: instruments.clone(),
        keys: Arc::new(keys.clone()),
        metrics,
    };

    let (shutdown, shutdown_rx) = watch::channel(false);
    let mut workers = Vec::new();
    let instrument_runner = Arc::new(InstrumentRunner {
        store: store.clone(),
        queue: queue.clone(),
        instruments,
        config: config.clone(),
    });
    workers.push(tokio::spawn(run_lane(
        queue.clone(),
        Lane::Instrument,
        instrument_runner,
        shutdown_rx.clone(),
    )));
    let compute_runner = Arc::new(ComputeRunner {
        store: store.clone(),
    });
    for _ in 0..config.workers.compute {
        workers.push(tokio::spawn(run_lane(
            queue.clone(),
            Lane::Compute,
            compute_runner.clone(),
            shutdown_rx.clone(),
        )));
    }

    let listener = tokio::net::TcpListener::bind(config.listen)
        .await
        .map_err(|source| ServerError::Bind {
            addr: config.listen,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| ServerError::Bind {
        addr: config.listen,
        source,
    })?;
    let app = router(state.clone());
    let mut stop_http = shutdown_rx.clone();
    let http = tokio::spawn(async move {
        let graceful = async move {
            let _ = stop_http.wait_for(|s| *s).await;
        };
        if let Err(e) = axum::serve(listener, app)
            .with_graceful_shutdown(graceful)
            .await
        {
            tracing::error!(error = %e, "HTTP server failed");
        }
    });
    tracing::info!(%addr, data_dir = %config.data_dir.display(), "gonio serving");
    Ok(RunningServer {
        addr,
        api_key: keys[0].clone(),
        key_generated,
        state,
        shutdown,
        http,
        workers,
    })
}

impl RunningServer {
    /// Graceful shutdown (see the module doc). Bounded: jobs that do not reach a safe point
    /// within the grace period are left for start-up recovery to mark interrupted.
    pub async fn shutdown(self) {
        tracing::info!("shutting down: no new work; running jobs checkpoint");
        let _ = self.shutdown.send(true);
        self.state.queue.signal_all(Control::Shutdown);
        let wait = async {
            for w in self.workers {
                let _ = w.await;
            }
        };
        if tokio::time::timeout(SHUTDOWN_GRACE, wait).await.is_err() {
            tracing::warn!(
                "some jobs did not reach a safe point in time; they will be marked interrupted at the next start"
            );
        }
        self.state.instruments.stop_motor().await;
        let _ = tokio::time::timeout(Duration::from_secs(10), self.http).await;
        self.state.store.close().await;
        tracing::info!("stopped");
    }
}

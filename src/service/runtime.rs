//! The running service: opens the store, recovers the queue (through `lifecycle`, so sweeps
//! left running are interrupted with their jobs), opens the instruments and starts the
//! workers. [`start`] returns a [`Running`] service; `api::server` serves HTTP on top of it.
//!
//! Graceful shutdown order ([`Running::stop`], then [`Service::close`] once nothing else uses
//! the database): tell running jobs to reach a safe point (a sweep finishes its current point,
//! stores it, stops the motor and is marked interrupted), wait for the workers, stop the motor;
//! then close the database.

use super::compute::ComputePool;
use super::{Service, workers};
use crate::config::Config;
use crate::queue::{Control, Lane};
use crate::store::{Store, StoreError};
use crate::sweep::rig::{self, RigError};
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// How long shutdown waits for running jobs to reach a safe point.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(60);

#[derive(Debug, Error)]
pub enum StartError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("start-up recovery: {0}")]
    Recover(#[from] super::ServiceError),
    #[error(transparent)]
    Instruments(#[from] RigError),
    #[error("cannot start the compute pool: {0}")]
    ComputePool(#[from] rayon::ThreadPoolBuildError),
}

/// The service with its workers running.
pub struct Running {
    pub service: Service,
    shutdown: watch::Sender<bool>,
    workers: Vec<JoinHandle<()>>,
}

/// Opens everything and starts one instrument worker and `workers.compute` compute workers,
/// which share one [`ComputePool`] of `workers.compute_threads` low-priority threads.
pub async fn start(config: Config) -> Result<Running, StartError> {
    let config = Arc::new(config);
    let store = Store::open(&config.data_dir).await?;
    let instruments = rig::open(&config.rig_settings()).await?;
    let service = Service::new(config.clone(), store, instruments);
    service.recover().await?;
    let pool = ComputePool::new(config.workers.compute_threads, config.workers.compute_nice)?;
    tracing::info!(
        threads = pool.threads(),
        nice = config.workers.compute_nice,
        "compute pool"
    );
    let (shutdown, shutdown_rx) = watch::channel(false);
    let mut workers = vec![tokio::spawn(workers::run_lane(
        service.clone(),
        Lane::Instrument,
        pool.clone(),
        shutdown_rx.clone(),
    ))];
    for _ in 0..config.workers.compute {
        workers.push(tokio::spawn(workers::run_lane(
            service.clone(),
            Lane::Compute,
            pool.clone(),
            shutdown_rx.clone(),
        )));
    }
    Ok(Running {
        service,
        shutdown,
        workers,
    })
}

impl Running {
    /// A receiver that turns true when shutdown begins (for the HTTP server).
    pub fn stopping(&self) -> watch::Receiver<bool> {
        self.shutdown.subscribe()
    }

    /// Stops the workers gracefully (see the module doc) and returns the service for the last
    /// steps. Bounded: jobs that do not reach a safe point within the grace period are left for
    /// start-up recovery to mark interrupted.
    pub async fn stop(self) -> Service {
        tracing::info!("shutting down: no new work; running jobs checkpoint");
        let _ = self.shutdown.send(true);
        self.service.queue().signal_all(Control::Shutdown);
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
        self.service.instruments().stop_motor().await;
        self.service
    }
}

impl Service {
    /// Closes the database (after the workers and the HTTP server have stopped).
    pub async fn close(&self) {
        self.store.close().await;
        tracing::info!("stopped");
    }
}

//! The running service: opens the store, recovers the queue (through `lifecycle`, so sweeps
//! left running are interrupted with their jobs), opens the instruments and starts the
//! workers. [`start`] returns a [`Running`] service; `api::server` serves HTTP on top of it.
//! [`start_worker`] is the same without instruments and recovery, for `gonio worker` on a
//! shared PostgreSQL database. Both register the process in the `workers` table and run the
//! heartbeat (leases renewed, expired ones reaped: [`workers::heartbeat`]).
//!
//! Graceful shutdown order ([`Running::stop`], then [`Service::close`] once nothing else uses
//! the database): tell running jobs to reach a safe point (a sweep finishes its current point,
//! stores it, stops the motor and is marked interrupted), wait for the workers, stop the motor;
//! then close the database.

use super::compute::ComputePool;
use super::{Service, workers};
use crate::config::Config;
use crate::queue::{Control, Lane, QueueError, Role};
use crate::store::{DbUrl, Store, StoreError};
use crate::sweep::Instruments;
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
    #[error("cannot register this process in the workers table: {0}")]
    Register(#[from] QueueError),
    #[error(
        "gonio worker needs a database that other hosts share: database_url must be postgres://… (it is {0:?})"
    )]
    NotShared(String),
}

/// The service with its workers running.
pub struct Running {
    pub service: Service,
    shutdown: watch::Sender<bool>,
    workers: Vec<JoinHandle<()>>,
    heartbeat: JoinHandle<Option<String>>,
    role: Role,
}

/// Opens everything and starts one instrument worker and `workers.compute` compute workers,
/// which share one [`ComputePool`] of `workers.compute_threads` low-priority threads.
pub async fn start(config: Config) -> Result<Running, StartError> {
    let config = Arc::new(config);
    let store = Store::connect(&config.database_url, &config.data_dir, &config.database).await?;
    let instruments = rig::open(&config.rig_settings()).await?;
    let service = Service::new(config.clone(), store, instruments);
    service.recover().await?;
    let pool = ComputePool::new(
        config.workers.compute_threads,
        config.workers.compute_nice,
        config.workers.compute_policy,
    )?;
    tracing::info!(
        threads = pool.threads(),
        nice = config.workers.compute_nice,
        policy = ?config.workers.compute_policy,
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
    service
        .queue()
        .register(Role::Serve, config.workers.compute)
        .await?;
    let heartbeat = tokio::spawn(workers::heartbeat(service.clone(), shutdown_rx, None));
    Ok(Running {
        service,
        shutdown,
        workers,
        heartbeat,
        role: Role::Serve,
    })
}

/// A compute worker (`gonio worker`): the shared PostgreSQL store, no instruments, no
/// start-up recovery (that is the serve's, which owns the instrument lane),
/// `workers.compute` compute loops and the heartbeat, which gives up after
/// `database.connect_attempts` failed beats in a row ([`Running::database_lost`]).
pub async fn start_worker(config: Config) -> Result<Running, StartError> {
    if !matches!(DbUrl::parse(&config.database_url)?, DbUrl::Postgres(_)) {
        return Err(StartError::NotShared(config.database_url.clone()));
    }
    let config = Arc::new(config);
    let store = Store::connect(&config.database_url, &config.data_dir, &config.database).await?;
    let service = Service::new(config.clone(), store, Instruments::absent());
    let pool = ComputePool::new(
        config.workers.compute_threads,
        config.workers.compute_nice,
        config.workers.compute_policy,
    )?;
    tracing::info!(
        threads = pool.threads(),
        slots = config.workers.compute,
        worker = service.queue().holder(),
        "compute worker"
    );
    service
        .queue()
        .register(Role::Worker, config.workers.compute)
        .await?;
    let (shutdown, shutdown_rx) = watch::channel(false);
    let workers = (0..config.workers.compute)
        .map(|_| {
            tokio::spawn(workers::run_lane(
                service.clone(),
                Lane::Compute,
                pool.clone(),
                shutdown_rx.clone(),
            ))
        })
        .collect();
    let heartbeat = tokio::spawn(workers::heartbeat(
        service.clone(),
        shutdown_rx,
        Some(config.database.connect_attempts),
    ));
    Ok(Running {
        service,
        shutdown,
        workers,
        heartbeat,
        role: Role::Worker,
    })
}

impl Running {
    /// This process's worker id.
    pub fn id(&self) -> &str {
        self.service.queue().holder()
    }

    /// Resolves with the reason when the heartbeat gave up on the database (workers only;
    /// for `gonio serve` it never resolves: the API keeps answering and reports the
    /// database in `/healthz`).
    pub async fn database_lost(&mut self) -> String {
        if self.heartbeat.is_finished() || self.role == Role::Worker {
            match (&mut self.heartbeat).await {
                Ok(Some(why)) => return why,
                Ok(None) => {}
                Err(e) => return format!("heartbeat task failed: {e}"),
            }
        }
        std::future::pending().await
    }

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
        if !self.heartbeat.is_finished() {
            let _ = self.heartbeat.await;
        }
        if self.role == Role::Serve {
            self.service.instruments().stop_motor().await;
        }
        if let Err(e) = self.service.queue().unregister().await {
            tracing::warn!(error = %e, "could not mark this process stopped in the workers table");
        }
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

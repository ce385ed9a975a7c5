//! Durable job queue on a hand-written SQLite table (`jobs`, `job_history`).
//!
//! Core types: [`JobSpec`] (what to do, stored as JSON, with the sweep or prediction it runs in
//! the indexed `sweep_id` / `prediction_id` columns), [`Job`] (a row), [`JobState`] with its
//! transition table in [`state`], [`Queue`] (enqueue, claim, finish, cancel, resume, reorder,
//! recover) and [`Control`], the cooperative signal a running job polls between safe points.
//! Jobs run per [`Lane`]: instrument jobs one at a time, compute jobs on N blocking threads (the
//! worker loops are the service layer's).
//!
//! Flow: `enqueue` (queued) → `claim` (running; a control channel is opened) → the runner
//! reports a [`JobOutcome`] → `finish` (succeeded | failed | cancelled | interrupted, or back to
//! queued with backoff for a transient failure). On start-up [`Queue::recover`] marks jobs left
//! running as interrupted; [`Queue::resume`] puts them back in the queue. State-changing
//! operations run inside the caller's [`crate::store::Tx`], so the service commits a job's
//! change together with its sweep's or prediction's, and publishes it as one event.
//!
//! A claim leases the job to this process ([`Queue::holder`]) until a heartbeat renews it;
//! [`lease`] holds the heartbeat, the search for expired leases (queued again by the
//! service's reaper) and the registry of worker processes, so compute workers on other hosts
//! can share a PostgreSQL queue without losing or duplicating a job.
//!
//! Files: `job.rs` (the job types and their row mapping), `control.rs` (control channels),
//! `ops.rs` (the [`Queue`] operations), `transition.rs` (the one state-change writer, taking a
//! typed [`Change`], and the history rows).

mod control;
mod job;
pub mod lease;
mod ops;
pub mod state;
mod transition;

pub use control::{Control, ControlRx};
pub use job::{HistoryEntry, Job, JobOutcome, JobSpec, Lane, Progress};
pub use lease::{Role, WorkerInfo};
pub use ops::{Cancelled, Finished, JobFilter};
pub use state::{ExitStatus, JobState};
pub use transition::Change;

use crate::store::{Store, StoreError};
use control::Controls;
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::sync::Notify;

#[derive(Debug, Error)]
pub enum QueueError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("job {id} is {state}; it cannot go to {to}")]
    Transition {
        id: i64,
        state: JobState,
        to: JobState,
    },
    #[error("job {id} does not exist")]
    NotFound { id: i64 },
    #[error("job {id}: {message}")]
    Invalid { id: i64, message: String },
    /// The job's lease ran out and it was queued again (or taken by another worker): this
    /// process's outcome is refused, so the job ends once.
    #[error(
        "job {id} is no longer held by this worker (lease expired; now {state}, held by {holder})"
    )]
    LeaseLost {
        id: i64,
        state: JobState,
        holder: String,
    },
}

/// Shared queue handle (cheap to clone).
#[derive(Clone)]
pub struct Queue {
    store: Store,
    wake: Arc<Notify>,
    controls: Controls,
    max_attempts: u32,
    backoff: Duration,
    /// This process's worker id, stamped on the jobs it claims ([`lease`]).
    holder: Arc<str>,
    lease: Duration,
}

/// The lease of a claimed job when the configuration does not say (`workers.lease_s`).
pub const DEFAULT_LEASE: Duration = Duration::from_secs(30);

impl Queue {
    pub fn new(store: Store, max_attempts: u32, backoff: Duration) -> Queue {
        Queue {
            store,
            wake: Arc::new(Notify::new()),
            controls: Controls::default(),
            max_attempts: max_attempts.max(1),
            backoff,
            holder: lease::process_worker_id().into(),
            lease: DEFAULT_LEASE,
        }
    }

    /// The same queue with leases of `lease` for the jobs it claims.
    pub fn with_lease(mut self, lease: Duration) -> Queue {
        self.lease = lease;
        self
    }

    /// This process's worker id (`jobs.worker_id`, `workers.id`).
    pub fn holder(&self) -> &str {
        &self.holder
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Resolves when a job may have become ready (enqueue, resume, retry).
    pub async fn woken(&self) {
        self.wake.notified().await
    }

    /// Tells idle workers to look for a ready job (after committing an enqueue or resume).
    pub fn wake_workers(&self) {
        self.wake.notify_waiters();
    }
}

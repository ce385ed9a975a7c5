//! The service layer: every workflow of the lab, between `api` (HTTP) and `store` / `queue` /
//! `sweep`. The API extracts a request, calls one [`Service`] method and maps the result or the
//! [`ServiceError`]; the CLI and the tests can call the same methods without HTTP.
//!
//! Core types: [`Service`] (a cheap handle: configuration, store, queue, instruments, the one
//! [`Limits`] of the stage and the [`events::Events`] bus), [`ServiceError`], and per workflow:
//! [`samples`] (samples, AFM uploads), [`sweeps`] (dry run, create, pause / resume / cancel),
//! [`predictions`] (create, results, comparison, calibration), [`jobs`], [`instrument`]
//! (home, move, stop, status). [`lifecycle`] is THE place where job, sweep and prediction
//! states change: each change of a job and of the sweep or prediction it runs is one
//! transaction ([`crate::store::Tx`]) through both transition tables, followed by one
//! [`events::Event`]. [`workers`] runs the lanes (claim → run → finish through `lifecycle`),
//! [`compute`] the prediction jobs, [`plot`] the SVG/PNG plots, and [`runtime`] wires it all (open the store, recover,
//! open the instruments, start the workers) and shuts it down gracefully.
//!
//! Flow of a sweep: [`Service::sweep_create`] (plan = defaults + typed overrides → steps →
//! limit check; sweep and job inserted in one transaction) → a worker claims the job (job and
//! sweep running, one transaction) → `sweep::executor` measures, reporting each point and any
//! pause to this layer's recorder → the outcome finishes the job and the sweep together.

pub mod brdf;
pub mod compute;
pub mod events;
pub mod instrument;
pub mod jobs;
pub mod lifecycle;
pub mod plot;
pub mod predictions;
pub mod runtime;
pub mod samples;
pub mod sweeps;
pub mod workers;

pub use events::{Event, Events};

use crate::afm::AfmError;
use crate::config::Config;
use crate::instrument::motor::Limits;
use crate::physics::PhysicsError;
use crate::queue::{Queue, QueueError};
use crate::store::{Store, StoreError};
use crate::sweep::Instruments;
use crate::sweep::devices::DeviceError;
use crate::sweep::plan::{PlanError, Violation};
use std::sync::Arc;
use thiserror::Error;

/// Why a workflow did not happen. User mistakes name what to change; the rest is internal.
#[derive(Debug, Error)]
pub enum ServiceError {
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: i64 },
    /// Well-formed, but in conflict with what is stored or running (a job that already ended,
    /// a prediction not done yet, a sample without AFM data, a name taken).
    #[error("{0}")]
    Conflict(String),
    /// A value of the request cannot be used; `field` names it.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    /// The sweep plan asks the stage for what its configured limits forbid.
    #[error(
        "the plan has {} limit violation(s) with the configured stage limits; see details, or ask for a dry run",
        violations.len()
    )]
    Limits { violations: Vec<Violation> },
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// An uploaded file is not a usable AFM scan; nothing was stored.
    #[error("upload rejected, nothing stored: {0}")]
    Upload(#[from] AfmError),
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error(transparent)]
    Store(StoreError),
    #[error(transparent)]
    Queue(QueueError),
    #[error("{0}")]
    Internal(String),
}

impl ServiceError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ServiceError {
        ServiceError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { what, id } => ServiceError::NotFound { what, id },
            StoreError::Conflict(m) => ServiceError::Conflict(m),
            e @ StoreError::Transition { .. } => ServiceError::Conflict(e.to_string()),
            other => ServiceError::Store(other),
        }
    }
}

impl From<QueueError> for ServiceError {
    fn from(e: QueueError) -> Self {
        match e {
            QueueError::Store(s) => s.into(),
            QueueError::NotFound { id } => ServiceError::NotFound { what: "job", id },
            e @ (QueueError::Transition { .. }
            | QueueError::Invalid { .. }
            | QueueError::LeaseLost { .. }) => ServiceError::Conflict(e.to_string()),
        }
    }
}

pub type Result<T, E = ServiceError> = std::result::Result<T, E>;

/// The lab's workflows (cheap to clone; every clone shares the same store, queue, instruments
/// and event bus).
#[derive(Clone)]
pub struct Service {
    config: Arc<Config>,
    store: Store,
    queue: Queue,
    instruments: Instruments,
    limits: Arc<Limits>,
    events: Events,
}

impl Service {
    /// A service over an open store and instruments (see [`runtime::start`] for the whole
    /// running service with workers).
    pub fn new(config: Arc<Config>, store: Store, instruments: Instruments) -> Service {
        let queue = Queue::new(
            store.clone(),
            config.workers.max_attempts,
            std::time::Duration::from_secs_f64(config.workers.retry_backoff_s),
        )
        .with_lease(std::time::Duration::from_secs_f64(config.workers.lease_s));
        let limits = Arc::new(config.motor.driver.limits());
        Service {
            config,
            store,
            queue,
            instruments,
            limits,
            events: Events::new(),
        }
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn queue(&self) -> &Queue {
        &self.queue
    }

    pub fn instruments(&self) -> &Instruments {
        &self.instruments
    }

    /// The stage's travel limits (the same value the motor driver enforces).
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The event bus: subscribe for job, sweep, prediction and instrument events.
    pub fn events(&self) -> &Events {
        &self.events
    }
}

/// A page of a list: at most `limit` items with ids below `before` (newest first).
#[derive(Clone, Copy, Debug)]
pub struct Page {
    pub limit: u32,
    pub before: Option<i64>,
}

impl Page {
    /// The largest page a list returns.
    pub const MAX_LIMIT: u32 = 500;
    pub const DEFAULT_LIMIT: u32 = 100;
}

impl Default for Page {
    fn default() -> Self {
        Page {
            limit: Page::DEFAULT_LIMIT,
            before: None,
        }
    }
}

/// One page of items and the cursor of the next (`None`: this was the last page).
#[derive(Clone, Debug)]
pub struct Paged<T> {
    pub items: Vec<T>,
    pub next_before: Option<i64>,
}

impl<T> Paged<T> {
    /// Builds a page from `limit + 1` fetched items, newest first: the extra one only says
    /// that there is more.
    pub fn from_fetched(mut items: Vec<T>, limit: u32, id: impl Fn(&T) -> i64) -> Paged<T> {
        let more = items.len() > limit as usize;
        items.truncate(limit as usize);
        let next_before = if more { items.last().map(&id) } else { None };
        Paged { items, next_before }
    }
}

#[cfg(test)]
pub(crate) mod testutil {
    use super::*;
    use crate::sweep::devices::fakes::{Log, fake_instruments};

    /// A service on a fresh store with fake devices (no workers running).
    pub async fn service() -> (Service, Arc<Log>, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let log = Arc::new(Log::default());
        let mut cfg = Config {
            data_dir: dir.path().to_path_buf(),
            ..Default::default()
        };
        cfg.workers.retry_backoff_s = 0.0;
        let svc = Service::new(Arc::new(cfg), store, fake_instruments(&log));
        (svc, log, dir)
    }
}

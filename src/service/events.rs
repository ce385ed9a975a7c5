//! Typed events of the running service, on a `tokio::sync::broadcast` bus. The service
//! publishes one event after every committed state change of a job, sweep or prediction
//! (from [`super::lifecycle`], the one place those states change), on every progress report
//! and stored sweep point, and when the instrument is homed, moved or stopped.
//!
//! For a consumer (a server-sent-events stream for the dashboard, say): call
//! [`Events::subscribe`] and read; each [`Event`] serialises to JSON with a `type` tag, e.g.
//! `{"type":"sweep_state","sweep_id":3,"job_id":7,"from":"running","to":"paused",...}`.
//! The bus keeps the last [`CAPACITY`] events per subscriber; a subscriber that falls further
//! behind gets `RecvError::Lagged` and should re-read the current state over the API. Events
//! are published after the commit, so a subscriber never sees a change that was rolled back;
//! they are not stored (the database is the record).

use crate::queue::{JobState, Progress};
use crate::store::SweepState;
use crate::store::predictions::PredictionState;
use serde::Serialize;
use tokio::sync::broadcast;

/// How many events a slow subscriber may fall behind before it lags.
pub const CAPACITY: usize = 1024;

/// Something that happened in the service.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    /// A job changed state (`from` is `None` when it was created).
    JobState {
        job_id: i64,
        kind: &'static str,
        from: Option<JobState>,
        to: JobState,
        message: String,
        at_ms: i64,
    },
    /// A running job reported progress.
    JobProgress {
        job_id: i64,
        progress: Progress,
        at_ms: i64,
    },
    /// A sweep changed state, with the job that runs it (`from` is `None` when created).
    SweepState {
        sweep_id: i64,
        job_id: i64,
        from: Option<SweepState>,
        to: SweepState,
        error: Option<String>,
        at_ms: i64,
    },
    /// A sweep stored a measured point.
    SweepPoint {
        sweep_id: i64,
        step_index: i64,
        theta_l_deg: f64,
        position_deg: f64,
        flux: f64,
        sigma: f64,
        at_ms: i64,
    },
    /// A prediction changed state (`from` is `None` when created).
    PredictionState {
        prediction_id: i64,
        job_id: i64,
        from: Option<PredictionState>,
        to: PredictionState,
        at_ms: i64,
    },
    /// The stage ended a home, a move or a stop at this position (`None`: unreadable).
    Instrument {
        action: &'static str,
        position_deg: Option<f64>,
        homed: bool,
        error: Option<String>,
        at_ms: i64,
    },
}

/// The bus (cheap to clone).
#[derive(Clone)]
pub struct Events {
    tx: broadcast::Sender<Event>,
}

impl Events {
    pub fn new() -> Events {
        let (tx, _) = broadcast::channel(CAPACITY);
        Events { tx }
    }

    /// A receiver of every event published from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.tx.subscribe()
    }

    /// Publishes to the current subscribers (none is fine).
    pub fn publish(&self, e: Event) {
        let _ = self.tx.send(e);
    }
}

impl Default for Events {
    fn default() -> Self {
        Events::new()
    }
}

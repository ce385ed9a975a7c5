//! What the queue stores: [`JobSpec`] (what to do, the `payload` JSON), its [`Lane`], a
//! [`Job`] row with its [`Progress`], [`HistoryEntry`] rows of `job_history`, and the
//! [`JobOutcome`] a runner reports; plus the mapping of SQLite rows onto these types.

use super::QueueError;
use super::state::{ExitStatus, JobState};
use crate::store::db::Row;
use crate::store::{StoreError, from_json};
use serde::{Deserialize, Serialize};

/// Which worker runs a job.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lane {
    /// Owns the motor and camera: one job at a time.
    Instrument,
    /// CPU work on a pool of blocking threads.
    Compute,
}

impl Lane {
    pub fn as_str(self) -> &'static str {
        match self {
            Lane::Instrument => "instrument",
            Lane::Compute => "compute",
        }
    }
}

/// What a job does. Stored as the `payload` JSON; the kind column mirrors the tag for queries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpec {
    Sweep { sweep_id: i64 },
    Home,
    Move { position_deg: f64 },
    Predict { prediction_id: i64 },
}

impl JobSpec {
    pub fn lane(&self) -> Lane {
        match self {
            JobSpec::Sweep { .. } | JobSpec::Home | JobSpec::Move { .. } => Lane::Instrument,
            JobSpec::Predict { .. } => Lane::Compute,
        }
    }
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::Sweep { .. } => "sweep",
            JobSpec::Home => "home",
            JobSpec::Move { .. } => "move",
            JobSpec::Predict { .. } => "predict",
        }
    }
}

/// Progress a running job reports (stored on the row, shown by the API).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Done fraction in [0, 1].
    pub fraction: f64,
    pub step: u64,
    pub total_steps: u64,
    /// Estimated seconds to completion.
    pub eta_s: Option<f64>,
    pub message: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct Job {
    pub id: i64,
    pub spec: JobSpec,
    pub lane: Lane,
    pub state: JobState,
    pub priority: i64,
    pub position: i64,
    pub attempts: i64,
    pub max_attempts: i64,
    pub not_before: Option<i64>,
    pub cancel_requested: bool,
    pub progress: Option<Progress>,
    pub exit_status: Option<ExitStatus>,
    pub error: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// The process that claimed it last ([`super::Queue::holder`]).
    pub worker_id: Option<String>,
    /// While running: until when its worker holds it, ms since the epoch.
    pub leased_until: Option<i64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct HistoryEntry {
    pub from_state: Option<JobState>,
    pub to_state: JobState,
    pub at: i64,
    pub message: Option<String>,
}

/// What a runner reports when a job stops.
#[derive(Clone, Debug, PartialEq)]
pub enum JobOutcome {
    Succeeded,
    /// `transient`: worth retrying (a serial timeout, a busy camera); otherwise final.
    Failed {
        error: String,
        transient: bool,
    },
    /// The job saw [`Control::Cancel`] and stopped at a safe point.
    Cancelled,
    /// The server is shutting down; the job reached a safe point and can be resumed.
    Interrupted,
}

pub(super) fn row_to_job(r: &Row) -> Result<Job, QueueError> {
    let state: String = r.get("state");
    let lane: String = r.get("lane");
    let exit: Option<String> = r.get("exit_status");
    let bad =
        |what: &str, v: &str| StoreError::Conflict(format!("job row has unknown {what} {v:?}"));
    Ok(Job {
        id: r.get("id"),
        spec: from_json("job payload", r.get::<&str, _>("payload"))?,
        lane: match lane.as_str() {
            "instrument" => Lane::Instrument,
            "compute" => Lane::Compute,
            other => return Err(bad("lane", other).into()),
        },
        state: JobState::parse(&state).ok_or_else(|| bad("state", &state))?,
        priority: r.get("priority"),
        position: r.get("position"),
        attempts: r.get("attempts"),
        max_attempts: r.get("max_attempts"),
        not_before: r.get("not_before"),
        cancel_requested: r.get::<i64, _>("cancel_requested") != 0,
        progress: r
            .get::<Option<&str>, _>("progress")
            .map(|t| from_json("job progress", t))
            .transpose()?,
        exit_status: match exit.as_deref() {
            None => None,
            Some("success") => Some(ExitStatus::Success),
            Some("aborted") => Some(ExitStatus::Aborted),
            Some("failed") => Some(ExitStatus::Failed),
            Some(other) => return Err(bad("exit status", other).into()),
        },
        error: r.get("error"),
        created_at: r.get("created_at"),
        started_at: r.get("started_at"),
        finished_at: r.get("finished_at"),
        worker_id: r.get("worker_id"),
        leased_until: r.get("leased_until"),
    })
}

pub(super) fn row_to_history(r: &Row) -> HistoryEntry {
    HistoryEntry {
        from_state: r
            .get::<Option<&str>, _>("from_state")
            .and_then(JobState::parse),
        to_state: JobState::parse(r.get::<&str, _>("to_state")).unwrap_or(JobState::Failed),
        at: r.get("at"),
        message: r.get("message"),
    }
}

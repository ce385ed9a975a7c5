//! Leases and the worker registry: what lets compute workers on several hosts share one
//! queue. A claim stamps the job with the claiming process ([`Queue::holder`]) and a lease
//! (`leased_until`); [`Queue::renew_leases`] is the heartbeat that extends them (and brings a
//! cancel asked on another host to the job's own control channel); [`Queue::expired`] finds
//! the jobs whose holder stopped renewing, for the service's reaper to queue again through
//! the transition table. A finish from a process that no longer holds the job is refused
//! ([`super::Change::holder`]), so a late worker cannot add a second result.
//!
//! `workers` rows describe the processes (`gonio serve` and every `gonio worker`): host, pid,
//! version, slots, load and last heartbeat, for `GET /api/v1/workers`.

use super::job::{Job, row_to_job};
use super::{Control, Queue, QueueError};
use crate::store::db::{self, Row};
use crate::store::{Backend, StoreError, Tx, now_ms};
use serde::Serialize;

/// What kind of process a worker row describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// `gonio serve`: the instrument lane and `workers.compute` compute slots.
    Serve,
    /// `gonio worker`: compute slots only.
    Worker,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Serve => "serve",
            Role::Worker => "worker",
        }
    }
}

/// One process that runs jobs, as its heartbeats left it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WorkerInfo {
    pub id: String,
    pub role: String,
    pub host: String,
    pub pid: i64,
    pub version: String,
    /// Compute jobs it runs at once.
    pub slots: i64,
    /// The host's 1-minute load average at the last heartbeat.
    pub load1: Option<f64>,
    pub started_at: i64,
    pub heartbeat_at: i64,
    /// Set when the process stopped cleanly.
    pub stopped_at: Option<i64>,
    /// Jobs it holds now (running, lease not expired).
    pub current_jobs: Vec<i64>,
}

/// This process's identity in `jobs.worker_id` and `workers.id`: host, pid, start time and a
/// sequence number (several services in one test process stay apart).
pub fn process_worker_id() -> String {
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("{}:{}:{}:{n}", host_name(), std::process::id(), now_ms())
}

/// The machine's host name (`gethostname`), or "unknown".
pub fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname writes at most that many bytes.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    if rc != 0 {
        return "unknown".into();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// The 1-minute load average (`/proc/loadavg`), when the system has one.
pub fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn row_to_worker(r: &Row) -> WorkerInfo {
    WorkerInfo {
        id: r.get("id"),
        role: r.get("role"),
        host: r.get("host"),
        pid: r.get("pid"),
        version: r.get("version"),
        slots: r.get("slots"),
        load1: r.get("load1"),
        started_at: r.get("started_at"),
        heartbeat_at: r.get("heartbeat_at"),
        stopped_at: r.get("stopped_at"),
        current_jobs: Vec::new(),
    }
}

impl Queue {
    /// The lease length in ms.
    pub(super) fn lease_ms(&self) -> i64 {
        self.lease.as_millis() as i64
    }

    /// The heartbeat: extends the lease of every job this process holds; a job whose cancel
    /// was asked elsewhere (another host's API) gets [`Control::Cancel`] on its channel here.
    /// Returns how many leases were renewed.
    pub async fn renew_leases(&self) -> Result<usize, QueueError> {
        let rows = db::query(
            "UPDATE jobs SET leased_until = ? WHERE worker_id = ? AND state = 'running'
             RETURNING id, cancel_requested",
        )
        .bind(now_ms() + self.lease_ms())
        .bind(&*self.holder)
        .fetch_all(self.store.pool())
        .await
        .map_err(StoreError::db("renew leases"))?;
        for r in &rows {
            if r.get::<i64, _>("cancel_requested") != 0 {
                self.controls.signal(r.get("id"), Control::Cancel);
            }
        }
        Ok(rows.len())
    }

    /// Running compute jobs whose lease ran out, inside `tx` (locked on PostgreSQL, skipping
    /// rows another reaper holds, so two reapers never handle the same job).
    pub async fn expired(&self, tx: &mut Tx) -> Result<Vec<Job>, QueueError> {
        let sql = match tx.backend() {
            Backend::Sqlite => {
                "SELECT * FROM jobs WHERE state = 'running' AND lane = 'compute'
                   AND leased_until IS NOT NULL AND leased_until < ? ORDER BY id"
            }
            Backend::Postgres => {
                "SELECT * FROM jobs WHERE state = 'running' AND lane = 'compute'
                   AND leased_until IS NOT NULL AND leased_until < ? ORDER BY id
                 FOR UPDATE SKIP LOCKED"
            }
        };
        let rows = db::query(sql)
            .bind(now_ms())
            .fetch_all(tx.conn())
            .await
            .map_err(StoreError::db("find expired leases"))?;
        rows.iter().map(row_to_job).collect()
    }

    /// Announces this process (a row in `workers`).
    pub async fn register(&self, role: Role, slots: usize) -> Result<(), QueueError> {
        let now = now_ms();
        db::query(
            "INSERT INTO workers (id, role, host, pid, version, slots, load1, started_at, heartbeat_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&*self.holder)
        .bind(role.as_str())
        .bind(host_name())
        .bind(i64::from(std::process::id()))
        .bind(env!("CARGO_PKG_VERSION"))
        .bind(slots as i64)
        .bind(load_average())
        .bind(now)
        .bind(now)
        .execute(self.store.pool())
        .await
        .map_err(StoreError::db("register worker"))?;
        Ok(())
    }

    /// Stamps this process's heartbeat and load.
    pub async fn beat(&self) -> Result<(), QueueError> {
        db::query("UPDATE workers SET heartbeat_at = ?, load1 = ? WHERE id = ?")
            .bind(now_ms())
            .bind(load_average())
            .bind(&*self.holder)
            .execute(self.store.pool())
            .await
            .map_err(StoreError::db("worker heartbeat"))?;
        Ok(())
    }

    /// Marks this process stopped (a clean exit).
    pub async fn unregister(&self) -> Result<(), QueueError> {
        db::query("UPDATE workers SET stopped_at = ? WHERE id = ?")
            .bind(now_ms())
            .bind(&*self.holder)
            .execute(self.store.pool())
            .await
            .map_err(StoreError::db("unregister worker"))?;
        Ok(())
    }

    /// The processes that ran jobs within the last `within_ms` (still running, or stopped or
    /// silent since less than that), oldest first, each with the jobs it holds now.
    pub async fn workers(&self, within_ms: i64) -> Result<Vec<WorkerInfo>, QueueError> {
        let since = now_ms() - within_ms;
        let rows = db::query(
            "SELECT * FROM workers WHERE coalesce(stopped_at, heartbeat_at) >= ?
             ORDER BY started_at, id",
        )
        .bind(since)
        .fetch_all(self.store.pool())
        .await
        .map_err(StoreError::db("list workers"))?;
        let mut out: Vec<WorkerInfo> = rows.iter().map(row_to_worker).collect();
        let held = db::query(
            "SELECT id, worker_id FROM jobs WHERE state = 'running' AND worker_id IS NOT NULL
             AND leased_until >= ? ORDER BY id",
        )
        .bind(now_ms())
        .fetch_all(self.store.pool())
        .await
        .map_err(StoreError::db("list worker jobs"))?;
        for r in &held {
            let w: String = r.get("worker_id");
            if let Some(info) = out.iter_mut().find(|i| i.id == w) {
                info.current_jobs.push(r.get("id"));
            }
        }
        Ok(out)
    }
}

//! SQLite store (sqlx, `migrations/`): samples, AFM batches and profiles, sweeps and their
//! points, predictions, calibrations. The job table belongs to [`crate::queue`], which uses
//! the same database through [`Store::pool`].
//!
//! Core types: [`Store`] (two pools on one WAL database plus the data directory),
//! [`files::DataDir`] (atomic file writes), and one row type per table in [`samples`], [`afm`],
//! [`sweeps`] (with [`SweepState`] and its transition table in [`sweep_state`]),
//! [`predictions`] and [`calibrations`]. Callers validate first, then insert in one
//! transaction, so a rejected request leaves nothing behind.
//!
//! [`Tx`] is a write transaction on the general pool: store operations that must commit together
//! with others (a sweep and its job, a sweep's state and its job's) take `&mut Tx`, and the
//! service layer composes them without writing SQL itself. Only `service` calls the state
//! writers ([`Store::sweep_transition`], the prediction finishers), always inside such a
//! transaction together with the job's change.

pub mod afm;
pub mod calibrations;
pub mod files;
pub mod predictions;
pub mod samples;
pub mod sweep_state;
pub mod sweeps;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use thiserror::Error;

pub use files::DataDir;
pub use sweep_state::SweepState;

/// File name of the database inside the data directory.
pub const DB_FILE: &str = "gonio.sqlite";

/// How long a connection waits for another writer before giving up (SQLite busy timeout).
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// Why a store operation failed; `op` names the operation, for logs.
#[derive(Debug, Error)]
pub enum StoreError {
    #[error("database error in {op}: {source}")]
    Db {
        op: &'static str,
        source: sqlx::Error,
    },
    #[error("database migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: i64 },
    #[error("{0}")]
    Conflict(String),
    #[error("{what} {id} is {from}; it cannot go to {to}")]
    Transition {
        what: &'static str,
        id: i64,
        from: &'static str,
        to: &'static str,
    },
    #[error("file {path}: {source}")]
    File {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("stored JSON in {what} is unreadable: {source}")]
    Json {
        what: &'static str,
        source: serde_json::Error,
    },
}

impl StoreError {
    pub(crate) fn db(op: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError {
        move |source| match &source {
            sqlx::Error::Database(e) if e.is_unique_violation() => {
                StoreError::Conflict(format!("{op}: {}", e.message()))
            }
            _ => StoreError::Db { op, source },
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// The database and the data directory it refers into.
#[derive(Clone, Debug)]
pub struct Store {
    pool: SqlitePool,
    measure: SqlitePool,
    data: DataDir,
}

impl Store {
    /// Opens (creating if needed) `<data_dir>/gonio.sqlite`, applies migrations.
    pub async fn open(data_dir: &Path) -> Result<Store> {
        let data = DataDir::create(data_dir)?;
        let base = SqliteConnectOptions::new()
            .filename(data_dir.join(DB_FILE))
            .create_if_missing(true)
            // WAL: readers (the API) never block the writer (the executor) and vice versa.
            .journal_mode(SqliteJournalMode::Wal)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT);
        // General rows (samples, jobs, predictions): NORMAL is safe in WAL mode against
        // corruption; a power cut may lose the last commits, which the queue recovers from.
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(base.clone().synchronous(SqliteSynchronous::Normal))
            .await
            .map_err(StoreError::db("open database"))?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        // Measurement rows: FULL fsyncs the WAL at every commit, so a captured point is on disk
        // before the executor commands the next move. A point lost after the stage moved on
        // could only be re-measured by going back, and a resumed sweep trusts what is stored.
        let measure = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(base.synchronous(SqliteSynchronous::Full))
            .await
            .map_err(StoreError::db("open measurement connection"))?;
        Ok(Store {
            pool,
            measure,
            data,
        })
    }

    /// The general pool (the queue keeps its table here).
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The single `synchronous=FULL` connection for measurement rows.
    pub(crate) fn measure_pool(&self) -> &SqlitePool {
        &self.measure
    }

    pub fn data_dir(&self) -> &DataDir {
        &self.data
    }

    /// Starts a write transaction (`BEGIN IMMEDIATE`: the write lock is taken at once, so a
    /// transaction that reads a state and then changes it cannot fail half-way on a concurrent
    /// writer; it waits for the busy timeout instead).
    pub async fn begin(&self) -> Result<Tx> {
        let tx = self
            .pool
            .begin_with("BEGIN IMMEDIATE")
            .await
            .map_err(StoreError::db("begin transaction"))?;
        Ok(Tx(tx))
    }

    /// Checks that the database answers (for `/healthz`).
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1")
            .execute(&self.pool)
            .await
            .map_err(StoreError::db("ping"))?;
        Ok(())
    }

    pub async fn close(&self) {
        self.measure.close().await;
        self.pool.close().await;
    }
}

/// A write transaction on the general pool (see the module doc). Dropping it without
/// [`Tx::commit`] rolls everything back.
pub struct Tx(sqlx::Transaction<'static, sqlx::Sqlite>);

impl Tx {
    pub async fn commit(self) -> Result<()> {
        self.0
            .commit()
            .await
            .map_err(StoreError::db("commit transaction"))
    }

    /// The connection, for the store's and the queue's statements.
    pub(crate) fn conn(&mut self) -> &mut sqlx::SqliteConnection {
        &mut self.0
    }
}

/// Milliseconds since the Unix epoch, the time format of every row.
pub fn now_ms() -> i64 {
    to_ms(SystemTime::now())
}

pub fn to_ms(t: SystemTime) -> i64 {
    match t.duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_millis() as i64,
        Err(e) => -(e.duration().as_millis() as i64),
    }
}

pub(crate) fn from_json<T: serde::de::DeserializeOwned>(
    what: &'static str,
    text: &str,
) -> Result<T> {
    serde_json::from_str(text).map_err(|source| StoreError::Json { what, source })
}

pub(crate) fn to_json<T: serde::Serialize>(what: &'static str, v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|source| StoreError::Json { what, source })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::{JobSpec, JobState, Queue};

    /// A database made by the first schema, with rows in it, upgrades in place: every row is
    /// kept and jobs get their sweep / prediction links from their payloads.
    #[tokio::test]
    async fn a_0001_database_with_rows_migrates_in_place_and_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let opts = SqliteConnectOptions::new()
            .filename(dir.path().join(DB_FILE))
            .create_if_missing(true)
            .foreign_keys(true);
        let old = SqlitePool::connect_with(opts).await.unwrap();
        sqlx::migrate!("./migrations")
            .run_to(1, &old)
            .await
            .unwrap();
        let exec = |sql: &'static str| {
            let old = old.clone();
            async move { sqlx::query(sql).execute(&old).await.unwrap() }
        };
        exec("INSERT INTO samples (id, name, material, notes, created_at, updated_at) VALUES (1, 'Al-1', 'Al', '', 1, 1)").await;
        exec("INSERT INTO sweeps (id, sample_id, plan, theta_v_deg, azimuths_deg, total_steps, state, created_at)
              VALUES (4, 1, '{}', 24.6, '[0.0]', 3, 'interrupted', 2)").await;
        exec(
            "INSERT INTO predictions (id, sample_id, method, params, batch_ids, state, created_at)
              VALUES (6, 1, 'macf', '{}', '[]', 'pending', 3)",
        )
        .await;
        exec("INSERT INTO jobs (id, kind, lane, state, priority, position, payload, created_at) VALUES
              (10, 'sweep', 'instrument', 'interrupted', 0, 1, '{\"kind\":\"sweep\",\"sweep_id\":4}', 4),
              (11, 'predict', 'compute', 'queued', 0, 2, '{\"kind\":\"predict\",\"prediction_id\":6}', 5),
              (12, 'home', 'instrument', 'succeeded', 100, 3, '{\"kind\":\"home\"}', 6),
              (13, 'sweep', 'instrument', 'cancelled', 0, 4, '{\"kind\":\"sweep\",\"sweep_id\":99}', 7)").await;
        exec(
            "INSERT INTO job_history (job_id, from_state, to_state, at, message) VALUES
              (10, NULL, 'queued', 4, 'enqueued'), (10, 'queued', 'running', 5, 'claimed'),
              (10, 'running', 'interrupted', 6, 'server stopped')",
        )
        .await;
        old.close().await;

        let store = Store::open(dir.path()).await.unwrap();
        assert_eq!(store.sample_get(1).await.unwrap().name, "Al-1");
        assert_eq!(
            store.sweep_get(4).await.unwrap().state,
            SweepState::Interrupted
        );
        assert_eq!(store.prediction_get(6).await.unwrap().method, "macf");
        let q = Queue::new(store.clone(), 3, Duration::ZERO);
        let j = q.job_for_sweep(4).await.unwrap().unwrap();
        assert_eq!((j.id, j.state), (10, JobState::Interrupted));
        assert_eq!(q.job_for_prediction(6).await.unwrap().unwrap().id, 11);
        assert_eq!(q.history(10).await.unwrap().len(), 3);
        assert_eq!(q.get(12).await.unwrap().spec, JobSpec::Home);
        // A job naming a sweep that no longer exists keeps its row, unlinked.
        assert_eq!(
            q.get(13).await.unwrap().spec,
            JobSpec::Sweep { sweep_id: 99 }
        );
        let links: (Option<i64>, Option<i64>) =
            sqlx::query_as("SELECT sweep_id, prediction_id FROM jobs WHERE id = 13")
                .fetch_one(store.pool())
                .await
                .unwrap();
        assert_eq!(links, (None, None));
        // The lookup is an index search, not a scan of the table.
        let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(
            "EXPLAIN QUERY PLAN SELECT * FROM jobs WHERE sweep_id = 4 ORDER BY id DESC LIMIT 1",
        )
        .fetch_all(store.pool())
        .await
        .unwrap();
        assert!(
            plan.iter().any(|(_, _, _, d)| d.contains("jobs_by_sweep")),
            "{plan:?}"
        );
    }
}

#[cfg(test)]
pub(crate) mod testutil {
    use super::*;

    /// A store in a fresh temporary directory (kept alive by the returned guard).
    pub async fn temp_store() -> (Store, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        (store, dir)
    }
}

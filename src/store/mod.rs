//! SQLite store (sqlx, `migrations/`): samples, AFM batches and profiles, sweeps and their
//! points, predictions, calibrations. The job table belongs to [`crate::queue`], which uses
//! the same database through [`Store::pool`].
//!
//! Core types: [`Store`] (two pools on one WAL database plus the data directory),
//! [`files::DataDir`] (atomic file writes), and one row type per table in [`samples`], [`afm`],
//! [`sweeps`], [`predictions`] and [`calibrations`]. Callers validate first, then insert in one
//! transaction, so a rejected request leaves nothing behind.

pub mod afm;
pub mod calibrations;
pub mod files;
pub mod predictions;
pub mod samples;
pub mod sweeps;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use thiserror::Error;

pub use files::DataDir;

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
pub(crate) mod testutil {
    use super::*;

    /// A store in a fresh temporary directory (kept alive by the returned guard).
    pub async fn temp_store() -> (Store, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        (store, dir)
    }
}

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
pub mod db;
pub mod files;
pub mod predictions;
pub mod samples;
pub mod sweep_state;
pub mod sweeps;

use serde::{Deserialize, Serialize};
use sqlx::postgres::{PgConnectOptions, PgPoolOptions, PgSslMode};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use thiserror::Error;

pub use db::{Backend, Conn, Db};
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
    #[error(
        "database {file} is locked by another process (still busy after {waited_s} s; is another gonio serve using this data dir?): {source}"
    )]
    Locked {
        file: PathBuf,
        waited_s: f64,
        source: sqlx::Error,
    },
    #[error("cannot open database {file} for writing: {source}")]
    Open { file: PathBuf, source: sqlx::Error },
    #[error(
        "data dir {path} is not writable ({source}); gonio keeps its database, uploads and measurements there"
    )]
    NotWritable {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("database_url {url:?}: {message}")]
    Url { url: String, message: String },
    #[error(
        "cannot reach the database at {url} after {attempts} attempt(s) over {waited_s:.1} s: {source}"
    )]
    Unreachable {
        url: String,
        attempts: u32,
        waited_s: f64,
        source: sqlx::Error,
    },
    #[error(
        "TLS to the database at {url} failed with ssl_mode {ssl_mode} ({source}); the server may not offer TLS (set database.ssl_mode = \"disable\" or \"prefer\" for such a server) or its certificate did not verify against database.ssl_root_cert"
    )]
    Tls {
        url: String,
        ssl_mode: String,
        source: sqlx::Error,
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

    /// True when the error says the database could not be reached or went away (as opposed
    /// to a statement it refused): worth retrying after a pause.
    pub fn is_connection(&self) -> bool {
        match self {
            StoreError::Unreachable { .. } => true,
            StoreError::Db { source, .. } => is_connection_error(source),
            _ => false,
        }
    }
}

/// Errors of the connection rather than of the statement.
pub fn is_connection_error(e: &sqlx::Error) -> bool {
    matches!(
        e,
        sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::WorkerCrashed
            | sqlx::Error::Protocol(_)
    ) || matches!(e, sqlx::Error::Database(d) if d.code().is_some_and(|c| c.starts_with("08") || c.starts_with("57P")))
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// TLS for the PostgreSQL connection (libpq's `sslmode` names).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SslMode {
    Disable,
    Allow,
    #[default]
    Prefer,
    Require,
    VerifyCa,
    VerifyFull,
}

/// Connection settings of the `[database]` section (the URL itself is `database_url`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DbOptions {
    /// Connections per process (PostgreSQL; SQLite keeps its own four).
    pub max_connections: u32,
    /// Connections kept open while idle (PostgreSQL).
    pub min_connections: u32,
    /// How long a statement waits for a free connection, s.
    pub acquire_timeout_s: f64,
    /// Connection attempts at start-up before giving up (1 = no retry).
    pub connect_attempts: u32,
    /// First pause between connection attempts, s; doubled each time, at most 30 s.
    pub connect_backoff_s: f64,
    pub ssl_mode: SslMode,
    /// PEM file of the CA that signed the server's certificate (verify-ca / verify-full).
    /// Empty in the configuration (the default, so that `GONIO_DATABASE__SSL_ROOT_CERT` has a
    /// key to set) means none.
    #[serde(deserialize_with = "empty_path_is_none")]
    pub ssl_root_cert: Option<PathBuf>,
}

fn empty_path_is_none<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<PathBuf>, D::Error> {
    let p: Option<PathBuf> = Option::deserialize(d)?;
    Ok(p.filter(|p| !p.as_os_str().is_empty()))
}

impl Default for DbOptions {
    fn default() -> Self {
        DbOptions {
            max_connections: 8,
            min_connections: 0,
            acquire_timeout_s: 30.0,
            connect_attempts: 5,
            connect_backoff_s: 1.0,
            ssl_mode: SslMode::Prefer,
            ssl_root_cert: None,
        }
    }
}

/// Where the database is, from `database_url`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DbUrl {
    /// `sqlite://<path>`; an empty path is `<data_dir>/gonio.sqlite`.
    Sqlite(Option<PathBuf>),
    /// `postgres://…` / `postgresql://…`, passed to the driver as given.
    Postgres(String),
}

impl DbUrl {
    pub fn parse(url: &str) -> Result<DbUrl> {
        let url = url.trim();
        if url.is_empty() {
            return Ok(DbUrl::Sqlite(None));
        }
        if let Some(path) = url
            .strip_prefix("sqlite://")
            .or(url.strip_prefix("sqlite:"))
        {
            return Ok(DbUrl::Sqlite(
                (!path.is_empty()).then(|| PathBuf::from(path)),
            ));
        }
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            return Ok(DbUrl::Postgres(url.to_string()));
        }
        Err(StoreError::Url {
            url: redact(url),
            message: "expected sqlite://<file> (or empty for the data directory's file) or postgres://user@host/db".into(),
        })
    }
}

/// The URL without its password, for messages and logs.
pub fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => {
            let cred = &url[s + 3..at];
            match cred.find(':') {
                Some(c) => format!("{}{}:***{}", &url[..s + 3], &cred[..c], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

/// The database and the data directory it refers into.
#[derive(Clone, Debug)]
pub struct Store {
    pool: Db,
    measure: Db,
    data: DataDir,
}

/// Takes and releases the write lock of the SQLite file `file` once on a single connection,
/// so that a database another process holds (another `gonio serve` on the same data dir, a
/// backup tool, an open `sqlite3` shell in a transaction) is reported in one busy timeout as
/// locked, naming the file, instead of behind the pool's connection retries and every
/// migration's own wait.
async fn probe_write_lock(file: &Path, base: &SqliteConnectOptions) -> Result<()> {
    use sqlx::Connection;
    let locked = |source: sqlx::Error| StoreError::Locked {
        file: file.to_path_buf(),
        waited_s: BUSY_TIMEOUT.as_secs_f64(),
        source,
    };
    let mut conn = sqlx::sqlite::SqliteConnection::connect_with(base)
        .await
        .map_err(|e| {
            if is_busy(&e) {
                locked(e)
            } else {
                StoreError::Open {
                    file: file.to_path_buf(),
                    source: e,
                }
            }
        })?;
    let probe = async {
        sqlx::query("BEGIN IMMEDIATE").execute(&mut conn).await?;
        sqlx::query("ROLLBACK").execute(&mut conn).await
    };
    let r = probe.await;
    let _ = conn.close().await;
    match r {
        Ok(_) => Ok(()),
        Err(e) if is_busy(&e) => Err(locked(e)),
        Err(e) => Err(StoreError::Open {
            file: file.to_path_buf(),
            source: e,
        }),
    }
}

/// SQLITE_BUSY or SQLITE_LOCKED (primary codes 5 and 6, any extended code).
fn is_busy(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(d) => d
            .code()
            .and_then(|c| c.parse::<i64>().ok())
            .is_some_and(|c| matches!(c & 0xff, 5 | 6)),
        _ => false,
    }
}

impl Store {
    /// Opens (creating if needed) `<data_dir>/gonio.sqlite`, applies migrations.
    pub async fn open(data_dir: &Path) -> Result<Store> {
        let data = DataDir::create(data_dir)?;
        Self::open_sqlite(&data_dir.join(DB_FILE), data).await
    }

    /// Opens the database `url` names ([`DbUrl`]) with `opts`, applying migrations; files
    /// live in `data_dir`. A PostgreSQL server that does not answer is retried
    /// `opts.connect_attempts` times with doubling pauses, then reported as
    /// [`StoreError::Unreachable`].
    pub async fn connect(url: &str, data_dir: &Path, opts: &DbOptions) -> Result<Store> {
        match DbUrl::parse(url)? {
            DbUrl::Sqlite(None) => Self::open(data_dir).await,
            DbUrl::Sqlite(Some(file)) => {
                let data = DataDir::create(data_dir)?;
                Self::open_sqlite(&file, data).await
            }
            DbUrl::Postgres(url) => {
                let data = DataDir::create(data_dir)?;
                let pool = connect_pg(&url, opts).await?;
                migrate_pg(&pool).await?;
                let db = Db::Postgres(pool);
                Ok(Store {
                    pool: db.clone(),
                    measure: db,
                    data,
                })
            }
        }
    }

    async fn open_sqlite(file: &Path, data: DataDir) -> Result<Store> {
        let base = SqliteConnectOptions::new()
            .filename(file)
            .create_if_missing(true)
            // WAL: readers (the API) never block the writer (the executor) and vice versa.
            .journal_mode(SqliteJournalMode::Wal)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT);
        probe_write_lock(file, &base).await?;
        // General rows (samples, jobs, predictions): NORMAL is safe in WAL mode against
        // corruption; a power cut may lose the last commits, which the queue recovers from.
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(base.clone().synchronous(SqliteSynchronous::Normal))
            .await
            .map_err(StoreError::db("open database"))?;
        sqlx::migrate!("./migrations/sqlite").run(&pool).await?;
        // Measurement rows: FULL fsyncs the WAL at every commit, so a captured point is on disk
        // before the executor commands the next move. A point lost after the stage moved on
        // could only be re-measured by going back, and a resumed sweep trusts what is stored.
        let measure = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(base.synchronous(SqliteSynchronous::Full))
            .await
            .map_err(StoreError::db("open measurement connection"))?;
        Ok(Store {
            pool: Db::Sqlite(pool),
            measure: Db::Sqlite(measure),
            data,
        })
    }

    pub fn backend(&self) -> Backend {
        self.pool.backend()
    }

    /// The general pool as a statement target (the queue keeps its table here).
    pub fn pool(&self) -> Conn<'_> {
        self.pool.conn()
    }

    /// The pool itself.
    pub fn db(&self) -> &Db {
        &self.pool
    }

    /// The measurement connection: on SQLite the single `synchronous=FULL` connection; on
    /// PostgreSQL the general pool (every commit is durable there with the default
    /// `synchronous_commit = on`).
    pub(crate) fn measure_pool(&self) -> Conn<'_> {
        self.measure.conn()
    }

    pub fn data_dir(&self) -> &DataDir {
        &self.data
    }

    /// Starts a write transaction. SQLite: `BEGIN IMMEDIATE` (the write lock is taken at
    /// once, so a transaction that reads a state and then changes it cannot fail half-way on a
    /// concurrent writer; it waits for the busy timeout instead). PostgreSQL: a READ COMMITTED
    /// transaction; the state writers update optimistically (`WHERE state = <as read>`) and
    /// check the row count, so a concurrent change makes them fail cleanly, never overwrite.
    pub async fn begin(&self) -> Result<Tx> {
        match &self.pool {
            Db::Sqlite(p) => Ok(Tx::Sqlite(
                p.begin_with("BEGIN IMMEDIATE")
                    .await
                    .map_err(StoreError::db("begin transaction"))?,
            )),
            Db::Postgres(p) => Ok(Tx::Postgres(
                p.begin()
                    .await
                    .map_err(StoreError::db("begin transaction"))?,
            )),
        }
    }

    /// Checks that the database answers (for `/healthz`).
    pub async fn ping(&self) -> Result<()> {
        db::query("SELECT 1")
            .execute(self.pool())
            .await
            .map_err(StoreError::db("ping"))?;
        Ok(())
    }

    pub async fn close(&self) {
        self.measure.close().await;
        self.pool.close().await;
    }
}

/// The driver's settings for `url` and the `[database]` section: TLS (`ssl_mode`, unless the
/// URL names its own `sslmode`; `ssl_root_cert`), the application name the server shows, and
/// the pool limits. A CA file that cannot be read is an error here, before any connection.
pub(crate) fn pg_options(url: &str, opts: &DbOptions) -> Result<(PgConnectOptions, PgPoolOptions)> {
    let bad = |message: String| StoreError::Url {
        url: redact(url),
        message,
    };
    let mut conn = PgConnectOptions::from_str(url).map_err(|e| bad(e.to_string()))?;
    // The URL's own sslmode wins; otherwise the configured one.
    if !url.contains("sslmode=") {
        conn = conn.ssl_mode(match opts.ssl_mode {
            SslMode::Disable => PgSslMode::Disable,
            SslMode::Allow => PgSslMode::Allow,
            SslMode::Prefer => PgSslMode::Prefer,
            SslMode::Require => PgSslMode::Require,
            SslMode::VerifyCa => PgSslMode::VerifyCa,
            SslMode::VerifyFull => PgSslMode::VerifyFull,
        });
    }
    if let Some(ca) = &opts.ssl_root_cert {
        if !ca.is_file() {
            return Err(bad(format!(
                "database.ssl_root_cert {} is not a readable file",
                ca.display()
            )));
        }
        conn = conn.ssl_root_cert(ca);
    }
    conn = conn.application_name("gonio");
    let pool = PgPoolOptions::new()
        .max_connections(opts.max_connections.max(1))
        .min_connections(opts.min_connections.min(opts.max_connections))
        .acquire_timeout(Duration::from_secs_f64(opts.acquire_timeout_s.max(0.1)));
    Ok((conn, pool))
}

/// A TLS failure rather than an unreachable server: the driver's own TLS error (e.g. a server
/// without TLS under `require`), or, with TLS in use, an I/O error of kind `InvalidData`,
/// which is how rustls reports a certificate that does not verify during the handshake.
fn is_tls_failure(e: &sqlx::Error, mode: PgSslMode) -> bool {
    match e {
        sqlx::Error::Tls(_) => true,
        sqlx::Error::Io(io) => {
            !matches!(mode, PgSslMode::Disable) && io.kind() == std::io::ErrorKind::InvalidData
        }
        _ => false,
    }
}

/// libpq's name of an `sslmode` (the spelling of `database.ssl_mode`).
fn ssl_mode_name(m: PgSslMode) -> &'static str {
    match m {
        PgSslMode::Disable => "disable",
        PgSslMode::Allow => "allow",
        PgSslMode::Prefer => "prefer",
        PgSslMode::Require => "require",
        PgSslMode::VerifyCa => "verify-ca",
        PgSslMode::VerifyFull => "verify-full",
    }
}

/// Connects to PostgreSQL with bounded retries (see [`Store::connect`]). A TLS failure (the
/// server offers no TLS, or its certificate does not verify) is not retried: it is a setting
/// to change, not a server that is still starting.
async fn connect_pg(url: &str, opts: &DbOptions) -> Result<sqlx::PgPool> {
    let shown = redact(url);
    let (conn, pool_opts) = pg_options(url, opts)?;
    let attempts = opts.connect_attempts.max(1);
    let started = std::time::Instant::now();
    let mut pause = Duration::from_secs_f64(opts.connect_backoff_s.max(0.0));
    let mut n = 0;
    loop {
        n += 1;
        match pool_opts.clone().connect_with(conn.clone()).await {
            Ok(pool) => return Ok(pool),
            Err(source) if is_tls_failure(&source, conn.get_ssl_mode()) => {
                return Err(StoreError::Tls {
                    url: shown,
                    ssl_mode: ssl_mode_name(conn.get_ssl_mode()).to_string(),
                    source,
                });
            }
            Err(source) if n < attempts && is_connection_error(&source) => {
                tracing::warn!(url = %shown, attempt = n, of = attempts, error = %source,
                    retry_in_s = pause.as_secs_f64(), "database not reachable; retrying");
                tokio::time::sleep(pause).await;
                pause = (pause * 2).min(Duration::from_secs(30));
            }
            Err(source) if is_connection_error(&source) => {
                return Err(StoreError::Unreachable {
                    url: shown,
                    attempts: n,
                    waited_s: started.elapsed().as_secs_f64(),
                    source,
                });
            }
            Err(source) => {
                return Err(StoreError::Db {
                    op: "connect to database",
                    source,
                });
            }
        }
    }
}

/// Applies `migrations/postgres`. sqlx's migrator holds a PostgreSQL advisory lock while it
/// runs, so processes that start together (serve and its workers) apply each migration once.
async fn migrate_pg(pool: &sqlx::PgPool) -> Result<()> {
    sqlx::migrate!("./migrations/postgres").run(pool).await?;
    Ok(())
}

/// A write transaction on the general pool (see the module doc). Dropping it without
/// [`Tx::commit`] rolls everything back.
pub enum Tx {
    Sqlite(sqlx::Transaction<'static, sqlx::Sqlite>),
    Postgres(sqlx::Transaction<'static, sqlx::Postgres>),
}

impl Tx {
    pub async fn commit(self) -> Result<()> {
        match self {
            Tx::Sqlite(t) => t.commit().await,
            Tx::Postgres(t) => t.commit().await,
        }
        .map_err(StoreError::db("commit transaction"))
    }

    /// The connection, for the store's and the queue's statements.
    pub(crate) fn conn(&mut self) -> Conn<'_> {
        match self {
            Tx::Sqlite(t) => Conn::Sqlite(t),
            Tx::Postgres(t) => Conn::Postgres(t),
        }
    }

    pub fn backend(&self) -> Backend {
        match self {
            Tx::Sqlite(_) => Backend::Sqlite,
            Tx::Postgres(_) => Backend::Postgres,
        }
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
    use sqlx::sqlite::SqlitePool;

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
        sqlx::migrate!("./migrations/sqlite")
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
                .fetch_one(store.db().as_sqlite().unwrap())
                .await
                .unwrap();
        assert_eq!(links, (None, None));
        // The lookup is an index search, not a scan of the table.
        let plan: Vec<(i64, i64, i64, String)> = sqlx::query_as(
            "EXPLAIN QUERY PLAN SELECT * FROM jobs WHERE sweep_id = 4 ORDER BY id DESC LIMIT 1",
        )
        .fetch_all(store.db().as_sqlite().unwrap())
        .await
        .unwrap();
        assert!(
            plan.iter().any(|(_, _, _, d)| d.contains("jobs_by_sweep")),
            "{plan:?}"
        );
    }
}

#[cfg(test)]
mod connect_tests {
    use super::*;

    /// Every `[database]` key reaches the driver: TLS mode and CA file on the connect options,
    /// the limits on the pool.
    #[test]
    fn the_database_section_reaches_the_driver_options() {
        let ca = tempfile::NamedTempFile::new().unwrap();
        let opts = DbOptions {
            max_connections: 3,
            min_connections: 1,
            acquire_timeout_s: 2.5,
            ssl_mode: SslMode::VerifyFull,
            ssl_root_cert: Some(ca.path().to_path_buf()),
            ..DbOptions::default()
        };
        let (c, p) = pg_options("postgres://gonio:pw@db.example:6543/lab", &opts).unwrap();
        assert_eq!(ssl_mode_name(c.get_ssl_mode()), "verify-full");
        assert_eq!(
            (c.get_host(), c.get_port(), c.get_database()),
            ("db.example", 6543, Some("lab"))
        );
        assert_eq!(c.get_application_name(), Some("gonio"));
        // The driver has no getter for the CA; its Debug form names the file.
        let shown = format!("{c:?}");
        assert!(shown.contains(&format!("File({:?})", ca.path())), "{shown}");
        assert_eq!(p.get_max_connections(), 3);
        assert_eq!(p.get_min_connections(), 1);
        assert_eq!(p.get_acquire_timeout(), Duration::from_millis(2500));
        // Each configured mode maps onto libpq's mode of the same name.
        for (mode, name) in [
            (SslMode::Disable, "disable"),
            (SslMode::Allow, "allow"),
            (SslMode::Prefer, "prefer"),
            (SslMode::Require, "require"),
            (SslMode::VerifyCa, "verify-ca"),
        ] {
            let o = DbOptions {
                ssl_mode: mode,
                ..DbOptions::default()
            };
            let (c, _) = pg_options("postgres://gonio@h/db", &o).unwrap();
            assert_eq!(ssl_mode_name(c.get_ssl_mode()), name);
        }
    }

    #[test]
    fn an_sslmode_in_the_url_wins_and_a_missing_ca_file_is_named() {
        let o = DbOptions {
            ssl_mode: SslMode::Require,
            ..DbOptions::default()
        };
        let (c, _) = pg_options("postgres://gonio@h/db?sslmode=disable", &o).unwrap();
        assert_eq!(ssl_mode_name(c.get_ssl_mode()), "disable");
        let o = DbOptions {
            ssl_root_cert: Some("/nonexistent/gonio-ca.pem".into()),
            ..DbOptions::default()
        };
        let e = pg_options("postgres://gonio:secret@h/db", &o).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("database.ssl_root_cert /nonexistent/gonio-ca.pem"),
            "{msg}"
        );
        assert!(!msg.contains("secret"), "{msg}");
    }

    /// A port nobody listens on: every attempt is made, with the doubling pauses between, and
    /// the error names the URL (without its password) and the count.
    #[tokio::test]
    async fn an_unreachable_server_is_retried_a_bounded_number_of_times() {
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let url = format!("postgres://gonio:hunter2@127.0.0.1:{port}/gonio");
        let o = DbOptions {
            connect_attempts: 3,
            connect_backoff_s: 0.1,
            // Each attempt: the driver's own retries of a refused connection, for this long.
            acquire_timeout_s: 0.5,
            ..DbOptions::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let t0 = std::time::Instant::now();
        let e = Store::connect(&url, dir.path(), &o).await.unwrap_err();
        let took = t0.elapsed();
        match &e {
            StoreError::Unreachable {
                attempts, waited_s, ..
            } => {
                assert_eq!(*attempts, 3);
                // Three attempts of 0.5 s, pauses of 0.1 s and 0.2 s between them.
                assert!(*waited_s >= 1.8, "{waited_s}");
            }
            other => panic!("expected Unreachable, got {other:?}"),
        }
        assert!(took < Duration::from_secs(20), "{took:?}");
        let msg = e.to_string();
        assert!(
            msg.contains(&format!("postgres://gonio:***@127.0.0.1:{port}/gonio"))
                && msg.contains("after 3 attempt(s)"),
            "{msg}"
        );
        assert!(!msg.contains("hunter2"), "{msg}");
        assert!(e.is_connection());
    }

    /// `ssl_mode = "require"` against a server without TLS (the test server on loopback has
    /// none): one attempt, and an error that says what to change.
    #[tokio::test]
    async fn requiring_tls_of_a_server_without_it_fails_at_once_with_a_clear_error() {
        let Ok(url) = std::env::var(testutil::PG_ENV) else {
            eprintln!("{} is unset: skipped", testutil::PG_ENV);
            return;
        };
        let o = DbOptions {
            ssl_mode: SslMode::Require,
            connect_attempts: 5,
            connect_backoff_s: 1.0,
            ..DbOptions::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let t0 = std::time::Instant::now();
        let e = Store::connect(&url, dir.path(), &o).await.unwrap_err();
        // Not retried: five attempts would have paused 1 + 2 + 4 + 8 s.
        assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
        let msg = e.to_string();
        assert!(matches!(e, StoreError::Tls { .. }), "{e:?}");
        assert!(
            msg.contains("ssl_mode require") && msg.contains("does not support TLS"),
            "{msg}"
        );
        // And the same server with TLS left to "prefer" connects in clear.
        let o = DbOptions {
            ssl_mode: SslMode::Prefer,
            ..DbOptions::default()
        };
        let (c, p) = pg_options(&url, &o).unwrap();
        let pool = p.connect_with(c).await.unwrap();
        pool.close().await;
    }

    /// Against a server with TLS (`GONIO_TEST_POSTGRES_TLS_URL`, its certificate signed by the
    /// CA in the PEM file `GONIO_TEST_POSTGRES_TLS_CA`, for the URL's host name): verify-full
    /// with that CA connects over TLS, as the server itself reports; without the CA the
    /// certificate does not verify and the connection is refused with the TLS error.
    #[tokio::test]
    async fn verify_full_checks_the_certificate_against_ssl_root_cert() {
        let (Ok(url), Ok(ca)) = (
            std::env::var("GONIO_TEST_POSTGRES_TLS_URL"),
            std::env::var("GONIO_TEST_POSTGRES_TLS_CA"),
        ) else {
            // CI starts that server (.ci/pg-cluster start-tls); there a missing one is a fault.
            assert!(
                !std::env::var("GONIO_CI").is_ok_and(|v| !v.is_empty() && v != "0"),
                "GONIO_CI is set but GONIO_TEST_POSTGRES_TLS_URL / _CA are not"
            );
            eprintln!("GONIO_TEST_POSTGRES_TLS_URL / _CA are unset: the TLS test is skipped");
            return;
        };
        let o = DbOptions {
            ssl_mode: SslMode::VerifyFull,
            ssl_root_cert: Some(ca.into()),
            ..DbOptions::default()
        };
        let pool = connect_pg(&url, &o).await.unwrap();
        let ssl: bool =
            sqlx::query_scalar("SELECT ssl FROM pg_stat_ssl WHERE pid = pg_backend_pid()")
                .fetch_one(&pool)
                .await
                .unwrap();
        assert!(ssl, "the server says this connection is not encrypted");
        pool.close().await;
        let o = DbOptions {
            ssl_mode: SslMode::VerifyFull,
            ..DbOptions::default()
        };
        let e = connect_pg(&url, &o).await.unwrap_err();
        assert!(matches!(e, StoreError::Tls { .. }), "{e:?}");
        assert!(e.to_string().contains("ssl_mode verify-full"), "{e}");
    }
}

#[cfg(test)]
pub(crate) mod testutil {
    use super::*;

    /// The environment variable naming a PostgreSQL server for the tests (a throwaway one:
    /// every test makes a schema of its own there and leaves it behind). `.ci/run` starts one.
    pub const PG_ENV: &str = "GONIO_TEST_POSTGRES_URL";

    /// A fresh, empty store of one backend, with what is needed to open it again.
    pub struct TestDb {
        pub store: Store,
        pub dir: tempfile::TempDir,
        pub url: String,
    }

    impl TestDb {
        /// Opens the same database again, as a second process would.
        pub async fn reopen(&self) -> Store {
            Store::connect(&self.url, self.dir.path(), &DbOptions::default())
                .await
                .unwrap()
        }
    }

    /// A fresh SQLite store, and a fresh PostgreSQL one when [`PG_ENV`] names a server (a
    /// message on stderr says the PostgreSQL half is skipped when it does not).
    pub async fn test_dbs() -> Vec<TestDb> {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let mut out = vec![TestDb {
            store,
            dir,
            url: String::new(),
        }];
        match std::env::var(PG_ENV) {
            Ok(url) if !url.is_empty() => out.push(pg_test_db(&url).await),
            _ => eprintln!("{PG_ENV} is unset: the PostgreSQL half of this test is skipped"),
        }
        out
    }

    /// A store in a new schema of the server at `url`.
    pub async fn pg_test_db(url: &str) -> TestDb {
        static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let schema = format!("gonio_test_{}_{}_{n}", std::process::id(), now_ms());
        let admin = sqlx::PgPool::connect(url).await.unwrap();
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
            .execute(&admin)
            .await
            .unwrap();
        admin.close().await;
        let sep = if url.contains('?') { '&' } else { '?' };
        let url = format!("{url}{sep}options=-c%20search_path%3D{schema}");
        let dir = tempfile::tempdir().unwrap();
        let store = Store::connect(&url, dir.path(), &DbOptions::default())
            .await
            .unwrap();
        TestDb { store, dir, url }
    }
}

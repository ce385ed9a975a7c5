//! `gonio backup DEST`: a consistent copy of the database while the service runs.
//!
//! SQLite's `VACUUM INTO` writes a transactionally consistent snapshot (one read transaction,
//! so a sweep committing points meanwhile is either in the copy or not, never half) into a
//! temporary file next to DEST, which is checked (`PRAGMA integrity_check`), fsynced and
//! renamed into place: DEST is either the complete backup or untouched. The live database is
//! opened read-only (WAL readers do not block the service's writer). Stored files (`afm/`,
//! `sweeps/`) are immutable once written; copy them with rsync alongside (deploy/README.md).

use crate::store::DB_FILE;
use anyhow::{Context, bail};
use clap::Args;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode};
use sqlx::{ConnectOptions, Connection, Row};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

#[derive(Debug, Args)]
pub struct BackupArgs {
    /// The backup file to write (must not exist, unless --force).
    pub dest: PathBuf,
    /// The service's data directory (default: from the configuration, like `gonio serve`).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Configuration file to take `data_dir` from.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Replace DEST if it exists (for a timer writing the same name every night).
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: BackupArgs) -> anyhow::Result<ExitCode> {
    let (cfg, _) = crate::config::Config::load(args.config.as_deref(), std::env::vars())?;
    let db = match crate::store::DbUrl::parse(&cfg.database_url)? {
        crate::store::DbUrl::Postgres(url) => anyhow::bail!(
            "database_url names a PostgreSQL server ({}); back it up with the server's own tools (pg_dump), not gonio backup",
            crate::store::redact(&url)
        ),
        crate::store::DbUrl::Sqlite(file) => file,
    };
    let data_dir = args.data_dir.clone().unwrap_or(cfg.data_dir);
    let db = db.unwrap_or_else(|| data_dir.join(DB_FILE));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let tables = rt.block_on(backup(&db, &args.dest, args.force))?;
    println!(
        "backup of {} written to {} ({})",
        db.display(),
        args.dest.display(),
        tables
            .iter()
            .map(|(t, n)| format!("{t}: {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ExitCode::SUCCESS)
}

/// Writes the backup of `db` to `dest`; returns the row count of each table in the copy.
pub async fn backup(db: &Path, dest: &Path, force: bool) -> anyhow::Result<Vec<(String, i64)>> {
    if !db.is_file() {
        bail!("no database at {}", db.display());
    }
    if dest.exists() && !force {
        bail!(
            "{} exists; choose a new name or pass --force",
            dest.display()
        );
    }
    let parent = dest
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = dest
        .file_name()
        .with_context(|| format!("{} names no file", dest.display()))?;
    let tmp = parent.join(format!(
        ".{}.partial-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let _ = std::fs::remove_file(&tmp);
    let result = async {
        let mut live = SqliteConnectOptions::new()
            .filename(db)
            .read_only(true)
            .busy_timeout(Duration::from_secs(30))
            .connect()
            .await
            .with_context(|| format!("opening {}", db.display()))?;
        sqlx::query("VACUUM INTO ?")
            .bind(tmp.to_string_lossy().into_owned())
            .execute(&mut live)
            .await
            .with_context(|| format!("VACUUM INTO {}", tmp.display()))?;
        live.close().await?;
        let mut copy = SqliteConnectOptions::new()
            .filename(&tmp)
            .journal_mode(SqliteJournalMode::Delete)
            .connect()
            .await
            .with_context(|| format!("opening the copy {}", tmp.display()))?;
        let check: String = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&mut copy)
            .await?;
        if check != "ok" {
            bail!("the copy fails its integrity check: {check}");
        }
        let names: Vec<String> = sqlx::query(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name",
        )
        .fetch_all(&mut copy)
        .await?
        .into_iter()
        .map(|r| r.get::<String, _>(0))
        .collect();
        let mut counts = Vec::new();
        for t in names {
            // The names come from the copy's own schema; quoted as identifiers all the same.
            let sql = format!("SELECT COUNT(*) FROM \"{}\"", t.replace('"', "\"\""));
            let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
                .fetch_one(&mut copy)
                .await?;
            counts.push((t, n));
        }
        copy.close().await?;
        std::fs::File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, dest)
            .with_context(|| format!("renaming {} to {}", tmp.display(), dest.display()))?;
        std::fs::File::open(parent)?.sync_all()?;
        anyhow::Ok(counts)
    }
    .await;
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

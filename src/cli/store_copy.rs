//! `gonio store copy --from sqlite://… --to postgres://…`: moves a SQLite store onto a
//! PostgreSQL server, for the switch the README describes.
//!
//! Both ends are opened as `gonio serve` opens them (migrations applied, so an older SQLite
//! file is brought up to date first, and the PostgreSQL schema is created). Every table of the
//! target schema is copied, parents before children ([`TABLE_ORDER`]), with its ids, in ONE
//! transaction on the target: the copy lands whole or not at all. A target with any row in it
//! is refused before anything is written (copying into a live store would mix two histories).
//! After the rows, each identity column's sequence is moved past the highest copied id, so
//! new rows on PostgreSQL do not collide with copied ones.
//!
//! Values are read from SQLite with the type of the target column (BIGINT as `i64`, DOUBLE
//! PRECISION as `f64`, TEXT, BYTEA): a stored value that does not fit is an error naming the
//! table, row and column, not a silent conversion. The uploaded heights and every result live
//! in the database and are copied with it; raw upload files, frames and intensity maps stay in
//! the data directory, which the serve on PostgreSQL keeps using (their paths in the rows are
//! relative to it).

use crate::config::Config;
use crate::store::{Db, DbUrl, Store, redact};
use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use sqlx::{AssertSqlSafe, Row as _};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct StoreArgs {
    #[command(subcommand)]
    pub command: StoreCommand,
}

#[derive(Debug, Subcommand)]
pub enum StoreCommand {
    /// Copy every table of a SQLite store into an empty PostgreSQL database (one transaction).
    Copy(CopyArgs),
}

#[derive(Debug, Args)]
pub struct CopyArgs {
    /// The SQLite store: sqlite://<file>, or sqlite:// for <data_dir>/gonio.sqlite.
    #[arg(long, value_name = "URL")]
    pub from: String,
    /// The PostgreSQL database, postgres://user@host/db; must hold no gonio rows yet.
    #[arg(long, value_name = "URL")]
    pub to: String,
    /// The data directory (default: data_dir of the configuration).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Configuration file (for data_dir and the [database] connection settings).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// The tables in an order that inserts every referenced row before the rows that reference
/// it (the foreign keys of `migrations/`). A table of the target schema missing here is an
/// error, so a new migration's table cannot be left behind silently.
pub const TABLE_ORDER: &[&str] = &[
    "samples",
    "afm_batches",
    "afm_profiles",
    "sweeps",
    "sweep_points",
    "predictions",
    "prediction_tables",
    "calibrations",
    "jobs",
    "job_history",
    "workers",
];

/// Rows read from SQLite per statement.
const PAGE: i64 = 256;

pub fn run(args: StoreArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        StoreCommand::Copy(a) => copy_cli(a),
    }
}

fn copy_cli(args: CopyArgs) -> anyhow::Result<ExitCode> {
    let (cfg, _) = Config::load(args.config.as_deref(), std::env::vars())?;
    let data_dir = args.data_dir.clone().unwrap_or(cfg.data_dir.clone());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let copied = rt.block_on(async {
        let (from, to) = open_both(&args.from, &args.to, &data_dir, &cfg).await?;
        let r = copy(&from, &to).await;
        from.close().await;
        to.close().await;
        r
    })?;
    println!(
        "copied {} to {} ({})",
        redact(&args.from),
        redact(&args.to),
        copied
            .iter()
            .map(|(t, n)| format!("{t}: {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(ExitCode::SUCCESS)
}

/// Opens the SQLite source and the PostgreSQL target (each migrated, as serve opens them).
pub async fn open_both(
    from: &str,
    to: &str,
    data_dir: &std::path::Path,
    cfg: &Config,
) -> anyhow::Result<(Store, Store)> {
    if !matches!(DbUrl::parse(from)?, DbUrl::Sqlite(_)) {
        bail!(
            "--from must be a SQLite store (sqlite://<file>); it is {}",
            redact(from)
        );
    }
    if !matches!(DbUrl::parse(to)?, DbUrl::Postgres(_)) {
        bail!(
            "--to must be a PostgreSQL database (postgres://user@host/db); it is {}",
            redact(to)
        );
    }
    let src = Store::connect(from, data_dir, &cfg.database)
        .await
        .with_context(|| format!("cannot open the source {}", redact(from)))?;
    let dst = Store::connect(to, data_dir, &cfg.database)
        .await
        .with_context(|| format!("cannot open the target {}", redact(to)))?;
    Ok((src, dst))
}

/// The SQL type of a target column, as the copy reads and binds it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ColType {
    I64,
    F64,
    Text,
    Bytes,
}

struct Column {
    name: String,
    ty: ColType,
    identity: bool,
}

/// Copies every row of `from` (SQLite) into `to` (PostgreSQL, empty) in one transaction;
/// returns the rows copied per table, in [`TABLE_ORDER`].
pub async fn copy(from: &Store, to: &Store) -> anyhow::Result<Vec<(&'static str, u64)>> {
    let (Db::Sqlite(src), Db::Postgres(dst)) = (from.db(), to.db()) else {
        bail!("the copy goes from a SQLite store to a PostgreSQL database");
    };
    let mut tx = dst
        .begin()
        .await
        .context("cannot begin the target transaction")?;
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT table_name::text FROM information_schema.tables
         WHERE table_schema = current_schema() AND table_type = 'BASE TABLE'
           AND table_name <> '_sqlx_migrations' ORDER BY table_name",
    )
    .fetch_all(&mut *tx)
    .await
    .context("cannot list the target's tables")?;
    if let Some(t) = tables.iter().find(|t| !TABLE_ORDER.contains(&t.as_str())) {
        bail!("the target has a table {t} that gonio store copy does not know; not copying");
    }
    if let Some(t) = TABLE_ORDER.iter().find(|t| !tables.iter().any(|x| x == *t)) {
        bail!("the target has no table {t}; is it a gonio database?");
    }
    // Refuse a target that holds anything, before writing a row.
    for t in TABLE_ORDER {
        let n: i64 = sqlx::query_scalar(AssertSqlSafe(format!("SELECT count(*) FROM {t}")))
            .fetch_one(&mut *tx)
            .await
            .with_context(|| format!("cannot count the target's {t}"))?;
        if n > 0 {
            bail!(
                "the target is not empty ({t} has {n} row(s)); gonio store copy only fills a new database"
            );
        }
    }
    let mut out = Vec::new();
    for t in TABLE_ORDER {
        let cols = target_columns(&mut tx, t).await?;
        let n = copy_table(src, &mut tx, t, &cols).await?;
        let expected: i64 = sqlx::query_scalar(AssertSqlSafe(format!("SELECT count(*) FROM {t}")))
            .fetch_one(src)
            .await
            .with_context(|| format!("cannot count the source's {t}"))?;
        if n != expected as u64 {
            bail!("{t}: copied {n} row(s) but the source has {expected}; nothing was committed");
        }
        for c in cols.iter().filter(|c| c.identity) {
            // The next id after the highest copied (or 1 in an empty table).
            sqlx::query(AssertSqlSafe(format!(
                "SELECT setval(pg_get_serial_sequence('{t}', '{c}'), coalesce(max({c}), 0) + 1, false) FROM {t}",
                c = c.name
            )))
            .execute(&mut *tx)
            .await
            .with_context(|| format!("cannot move the id sequence of {t}.{}", c.name))?;
        }
        out.push((*t, n));
    }
    tx.commit()
        .await
        .context("cannot commit the copy; nothing was written")?;
    Ok(out)
}

async fn target_columns(tx: &mut sqlx::PgConnection, table: &str) -> anyhow::Result<Vec<Column>> {
    let rows = sqlx::query(
        "SELECT column_name::text, data_type::text, is_identity::text
         FROM information_schema.columns
         WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
    )
    .bind(table)
    .fetch_all(&mut *tx)
    .await
    .with_context(|| format!("cannot read the columns of the target's {table}"))?;
    rows.iter()
        .map(|r| {
            let name: String = r.get(0);
            let ty: String = r.get(1);
            let identity: String = r.get(2);
            let ty = match ty.as_str() {
                "bigint" => ColType::I64,
                "double precision" => ColType::F64,
                "text" => ColType::Text,
                "bytea" => ColType::Bytes,
                other => bail!("{table}.{name} has type {other}, which the copy does not handle"),
            };
            Ok(Column {
                name,
                ty,
                identity: identity == "YES",
            })
        })
        .collect()
}

/// One value read from SQLite with the target column's type.
enum Value {
    I64(Option<i64>),
    F64(Option<f64>),
    Text(Option<String>),
    Bytes(Option<Vec<u8>>),
}

async fn copy_table(
    src: &sqlx::SqlitePool,
    tx: &mut sqlx::PgConnection,
    table: &str,
    cols: &[Column],
) -> anyhow::Result<u64> {
    let names: Vec<String> = cols.iter().map(|c| format!("\"{}\"", c.name)).collect();
    let select = format!(
        "SELECT rowid AS gonio_copy_rowid, {} FROM {table} WHERE rowid > ? ORDER BY rowid LIMIT {PAGE}",
        names.join(", ")
    );
    let placeholders: Vec<String> = (1..=cols.len()).map(|i| format!("${i}")).collect();
    let insert = format!(
        "INSERT INTO {table} ({}) VALUES ({})",
        names.join(", "),
        placeholders.join(", ")
    );
    let mut after = i64::MIN;
    let mut copied = 0u64;
    loop {
        let rows = sqlx::query(AssertSqlSafe(select.clone()))
            .bind(after)
            .fetch_all(src)
            .await
            .with_context(|| format!("cannot read the source's {table}"))?;
        let Some(last) = rows.last() else {
            break;
        };
        after = last.get(0);
        for r in &rows {
            let rowid: i64 = r.get(0);
            let mut values = Vec::with_capacity(cols.len());
            for (i, c) in cols.iter().enumerate() {
                let at = || format!("{table} row {rowid}, column {}", c.name);
                values.push(match c.ty {
                    ColType::I64 => Value::I64(r.try_get(i + 1).with_context(at)?),
                    ColType::F64 => Value::F64(r.try_get(i + 1).with_context(at)?),
                    ColType::Text => Value::Text(r.try_get(i + 1).with_context(at)?),
                    ColType::Bytes => Value::Bytes(r.try_get(i + 1).with_context(at)?),
                });
            }
            let mut q = sqlx::query(AssertSqlSafe(insert.clone()));
            for v in values {
                q = match v {
                    Value::I64(v) => q.bind(v),
                    Value::F64(v) => q.bind(v),
                    Value::Text(v) => q.bind(v),
                    Value::Bytes(v) => q.bind(v),
                };
            }
            q.execute(&mut *tx)
                .await
                .with_context(|| format!("cannot write {table} row {rowid} to the target"))?;
            copied += 1;
        }
    }
    Ok(copied)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::ProfileSet;
    use crate::queue::{JobOutcome, JobSpec, JobState, Lane, Queue, Role};
    use crate::store::afm::{NewAfmBatch, NewAfmFile};
    use crate::store::calibrations::NewCalibration;
    use crate::store::predictions::{PredictedCurve, PredictedCurves};
    use crate::store::samples::NewSample;
    use crate::store::sweeps::{NewSweep, SweepPoint};
    use crate::store::testutil::{PG_ENV, pg_test_db};
    use serde_json::json;
    use std::time::Duration;

    /// A SQLite store with a row in every table, made through the store and queue APIs.
    struct Filled {
        store: Store,
        _dir: tempfile::TempDir,
        sample: i64,
        batch: i64,
        sweep: i64,
        prediction: i64,
        calibration: i64,
        job: i64,
        worker: String,
    }

    async fn filled_sqlite() -> Filled {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let sample = store
            .sample_create(NewSample {
                name: "Al-1".into(),
                material: "Al".into(),
                notes: "polished, 'quoted'".into(),
            })
            .await
            .unwrap()
            .id;
        // Two lines of 32 heights (um), irrational-looking values that must survive bit for bit.
        let heights: Vec<f64> = (0..64)
            .map(|i| (f64::from(i) * 0.37).sin() * 1e-2)
            .collect();
        let profiles = ProfileSet::from_rows("f.gsf", 0.0, "b1", 0.25, 32, heights).unwrap();
        let batch = store
            .afm_batch_insert(NewAfmBatch {
                sample_id: sample,
                name: "b1".into(),
                azimuth_deg: 0.0,
                channel: Some("Height".into()),
                stats: json!({"rq_um": 0.007}),
                files: vec![NewAfmFile {
                    file_name: "f.gsf".into(),
                    raw: b"raw upload bytes".to_vec(),
                    format: "gsf".into(),
                    channel: "Height".into(),
                    profiles,
                }],
            })
            .await
            .unwrap()
            .id;
        let plan = json!({"theta_l_deg": [-30.0]});
        let mut tx = store.begin().await.unwrap();
        let sweep = store
            .sweep_insert(
                &mut tx,
                &NewSweep {
                    sample_id: sample,
                    plan: &plan,
                    theta_v_deg: 24.6,
                    azimuths_deg: &[0.0],
                    total_steps: 1,
                },
            )
            .await
            .unwrap();
        let prediction = store
            .prediction_insert(&mut tx, sample, "macf", &json!({"k": 1}), &[batch])
            .await
            .unwrap();
        tx.commit().await.unwrap();
        store
            .sweep_point_insert(
                sweep,
                &SweepPoint {
                    step_index: 0,
                    azimuth_deg: 0.0,
                    repeat_index: 0,
                    theta_l_deg: -30.0,
                    position_deg: 27.3,
                    exposures_s: vec![0.01, 0.1],
                    flux: 1234.5,
                    sigma: 6.7,
                    valid_pixels: 900,
                    roi: crate::instrument::camera::hdr::Roi {
                        x: 1,
                        y: 2,
                        w: 30,
                        h: 30,
                    },
                    frame_paths: vec!["sweeps/1/step-00000/a.nef".into()],
                    map_path: None,
                    moved_at: 10,
                    captured_at: 11,
                },
            )
            .await
            .unwrap();
        // A prediction job that ran: queued, running, succeeded, with its result.
        let q = Queue::new(store.clone(), 3, Duration::ZERO);
        q.register(Role::Worker, 2).await.unwrap();
        let job = q
            .enqueue_now(
                JobSpec::Predict {
                    prediction_id: prediction,
                },
                0,
            )
            .await
            .unwrap()
            .id;
        let mut tx = store.begin().await.unwrap();
        let running = q.claim(&mut tx, Lane::Compute).await.unwrap().unwrap();
        let curves = PredictedCurves {
            theta_l_deg: vec![-30.0],
            curves: vec![PredictedCurve {
                azimuth_deg: 0.0,
                intensity: vec![0.125],
                diffuse: vec![0.1],
                coherent: vec![0.025],
                intensity_std: None,
            }],
        };
        store
            .prediction_finish(
                &mut tx,
                prediction,
                &curves,
                &json!({}),
                "a,b\n1,2\n",
                "c\n3\n",
            )
            .await
            .unwrap();
        q.finish(&mut tx, &running, JobOutcome::Succeeded)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        store
            .prediction_npy_put(prediction, &[0x93, b'N', b'U', 0, 255])
            .await
            .unwrap();
        let calibration = store
            .calibration_create(NewCalibration {
                material: "Al".into(),
                setup: "bench".into(),
                g: 0.93,
                reference_sweep: sweep,
                reference_prediction: prediction,
                nrmse: 0.04,
                peak_ratio_error: 0.02,
                points: 1,
            })
            .await
            .unwrap()
            .id;
        Filled {
            worker: q.holder().to_string(),
            store,
            _dir: dir,
            sample,
            batch,
            sweep,
            prediction,
            calibration,
            job,
        }
    }

    /// Rows per table, counted by SQLite itself.
    async fn sqlite_counts(s: &Store) -> Vec<(&'static str, u64)> {
        let mut out = Vec::new();
        for t in TABLE_ORDER {
            let n: i64 = sqlx::query_scalar(AssertSqlSafe(format!("SELECT count(*) FROM {t}")))
                .fetch_one(s.db().as_sqlite().unwrap())
                .await
                .unwrap();
            out.push((*t, n as u64));
        }
        out
    }

    /// A populated SQLite store copied to PostgreSQL reads back the same through the store
    /// and queue APIs; new rows there get fresh ids; a failing copy writes nothing; a second
    /// copy into the filled target is refused.
    #[tokio::test]
    async fn a_sqlite_store_copied_to_postgres_reads_back_the_same_and_only_once() {
        let Ok(url) = std::env::var(PG_ENV) else {
            eprintln!("{PG_ENV} is unset: the store copy test is skipped");
            return;
        };
        let f = filled_sqlite().await;
        let counts = sqlite_counts(&f.store).await;
        // Every table holds something, so the copy of each one is checked.
        assert!(counts.iter().all(|(_, n)| *n > 0), "{counts:?}");
        let target = pg_test_db(&url).await;

        // A value that does not fit its column (SQLite keeps text in an INTEGER column) makes
        // the copy fail at the last table; the transaction leaves the target empty.
        let pool = f.store.db().as_sqlite().unwrap();
        sqlx::query(
            "INSERT INTO workers (id, role, host, pid, version, slots, started_at, heartbeat_at)
             VALUES ('bad', 'worker', 'h', 'not a number', 'v', 1, 0, 0)",
        )
        .execute(pool)
        .await
        .unwrap();
        let e = copy(&f.store, &target.store).await.unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("workers row") && msg.contains("column pid"),
            "{msg}"
        );
        let left: i64 = sqlx::query_scalar("SELECT count(*) FROM samples")
            .fetch_one(target_pool(&target.store))
            .await
            .unwrap();
        assert_eq!(left, 0, "a failed copy left rows behind");
        sqlx::query("DELETE FROM workers WHERE id = 'bad'")
            .execute(pool)
            .await
            .unwrap();

        let copied = copy(&f.store, &target.store).await.unwrap();
        assert_eq!(copied, counts);

        // Read back through a fresh connection, as a serve on PostgreSQL would.
        let (src, dst) = (&f.store, target.reopen().await);
        assert_eq!(
            dst.sample_get(f.sample).await.unwrap(),
            src.sample_get(f.sample).await.unwrap()
        );
        assert_eq!(
            dst.afm_batch_get(f.batch).await.unwrap(),
            src.afm_batch_get(f.batch).await.unwrap()
        );
        let (a, b) = (
            src.afm_profile_sets(&[f.batch]).await.unwrap(),
            dst.afm_profile_sets(&[f.batch]).await.unwrap(),
        );
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            let (hx, hy): (Vec<f64>, Vec<f64>) = (
                x.lines().flatten().copied().collect(),
                y.lines().flatten().copied().collect(),
            );
            assert_eq!(
                hx.iter().map(|h| h.to_bits()).collect::<Vec<_>>(),
                hy.iter().map(|h| h.to_bits()).collect::<Vec<_>>()
            );
        }
        assert_eq!(
            dst.sweep_get(f.sweep).await.unwrap().plan,
            src.sweep_get(f.sweep).await.unwrap().plan
        );
        assert_eq!(
            dst.sweep_points(f.sweep).await.unwrap(),
            src.sweep_points(f.sweep).await.unwrap()
        );
        let (pa, pb) = (
            src.prediction_get(f.prediction).await.unwrap(),
            dst.prediction_get(f.prediction).await.unwrap(),
        );
        assert_eq!(
            (&pb.result, &pb.state, &pb.batch_ids, pb.finished_at),
            (&pa.result, &pa.state, &pa.batch_ids, pa.finished_at)
        );
        assert_eq!(
            dst.prediction_npy(f.prediction).await.unwrap(),
            Some(vec![0x93, b'N', b'U', 0, 255])
        );
        assert_eq!(
            dst.calibration_get(f.calibration).await.unwrap(),
            src.calibration_get(f.calibration).await.unwrap()
        );
        let (qa, qb) = (
            Queue::new(src.clone(), 3, Duration::ZERO),
            Queue::new(dst.clone(), 3, Duration::ZERO),
        );
        let (ja, jb) = (qa.get(f.job).await.unwrap(), qb.get(f.job).await.unwrap());
        assert_eq!(jb.state, JobState::Succeeded);
        assert_eq!(
            (&jb.worker_id, jb.attempts, jb.position, jb.finished_at),
            (&ja.worker_id, ja.attempts, ja.position, ja.finished_at)
        );
        let states = |h: Vec<crate::queue::HistoryEntry>| {
            h.into_iter()
                .map(|e| (e.from_state, e.to_state, e.at, e.message))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            states(qb.history(f.job).await.unwrap()),
            states(qa.history(f.job).await.unwrap())
        );
        assert!(
            qb.workers(i64::MAX / 2)
                .await
                .unwrap()
                .iter()
                .any(|w| w.id == f.worker)
        );
        // The id sequences moved past the copied rows.
        let next = dst
            .sample_create(NewSample {
                name: "Al-2".into(),
                material: "Al".into(),
                notes: String::new(),
            })
            .await
            .unwrap();
        assert_eq!(next.id, f.sample + 1);
        let next_job = qb.enqueue_now(JobSpec::Home, 0).await.unwrap();
        assert_eq!(next_job.id, f.job + 1);

        // Into a database that already holds rows: refused, nothing added.
        let e = copy(&f.store, &dst).await.unwrap_err();
        assert!(
            e.to_string().contains("not empty (samples has 2 row(s))"),
            "{e:#}"
        );
        dst.close().await;
    }

    fn target_pool(s: &Store) -> &sqlx::PgPool {
        match s.db() {
            Db::Postgres(p) => p,
            Db::Sqlite(_) => unreachable!("the target is PostgreSQL"),
        }
    }

    #[tokio::test]
    async fn only_sqlite_to_postgres_is_offered() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = Config::load(None, std::iter::empty()).unwrap().0;
        let e = open_both(
            "postgres://gonio:pw@h/db",
            "postgres://gonio:pw@h/db2",
            dir.path(),
            &cfg,
        )
        .await
        .unwrap_err();
        assert!(
            e.to_string().contains("--from must be a SQLite store"),
            "{e}"
        );
        assert!(!e.to_string().contains("pw@"), "{e}");
        let e = open_both("sqlite://", "sqlite://other.sqlite", dir.path(), &cfg)
            .await
            .unwrap_err();
        assert!(
            e.to_string().contains("--to must be a PostgreSQL database"),
            "{e}"
        );
    }
}

//! `gonio bench workers`: what compute workers on a shared PostgreSQL queue buy.
//!
//! Throughput: the same batch of predictions (one synthetic scan, `--predictions` requests)
//! through (1) the SQLite single-process baseline, `gonio serve` with one compute slot; (2)
//! `gonio serve` with no local compute plus one `gonio worker`; (3) plus two workers. Every
//! process is this binary as a child; each compute slot gets one pool thread
//! (`workers.compute_threads = 1`), so a worker stands for one core of one host. Reported:
//! wall time from the first queued to the last finished prediction, and predictions per
//! second.
//!
//! Claim latency: `--claimers` tasks in this process, each a queue with its own worker id (as
//! separate hosts would be), claim `--claims` ready compute jobs as fast as they can, on
//! PostgreSQL (`FOR UPDATE SKIP LOCKED`) and on SQLite (one writer at a time); p50 / p99 / max
//! of the claim transaction. Output is a Markdown table for BENCHMARKS.md. PostgreSQL comes
//! from `--database-url` (a throwaway server: the bench makes schemas there and drops them).

use super::client::{Conn, multipart};
use super::load::Daemon;
use crate::afm::{self, Channel};
use crate::physics::synth;
use crate::queue::{JobSpec, Lane, Queue};
use crate::store::{DbOptions, Store, now_ms};
use anyhow::{Context, bail};
use clap::Args;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct WorkersBench {
    /// A PostgreSQL server to use (the bench creates and drops schemas there).
    #[arg(long, env = "GONIO_TEST_POSTGRES_URL", value_name = "URL")]
    pub database_url: String,
    /// Predictions per throughput run.
    #[arg(long, default_value_t = 24)]
    pub predictions: usize,
    /// Scan lines of the synthetic surface.
    #[arg(long, default_value_t = 128)]
    pub lines: usize,
    /// Points per line.
    #[arg(long, default_value_t = 2048)]
    pub points: usize,
    /// Concurrent claimers of the latency run.
    #[arg(long, default_value_t = 10)]
    pub claimers: usize,
    /// Jobs claimed in the latency run.
    #[arg(long, default_value_t = 2000)]
    pub claims: usize,
    /// The gonio binary to run as serve and workers (default: this one).
    #[arg(long)]
    pub binary: Option<PathBuf>,
}

const KEY: &str = "bench-workers-key-3a9c";
const ANGLES: [f64; 9] = [-44.6, -34.6, -29.6, -26.6, -24.6, -22.6, -19.6, -14.6, -4.6];

pub fn run(b: WorkersBench) -> anyhow::Result<ExitCode> {
    let binary = match &b.binary {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("locating this binary")?,
    };
    let dir = tempfile_dir()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let result = rt.block_on(run_in(&b, &binary, &dir));
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("gonio-bench-workers-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

async fn run_in(b: &WorkersBench, binary: &Path, dir: &Path) -> anyhow::Result<ExitCode> {
    let gsf = surface(b.lines, b.points);
    let mut rows = Vec::new();
    // (1) SQLite, one process, one compute slot.
    let env = vec![
        ("GONIO_WORKERS__COMPUTE", "1".to_string()),
        ("GONIO_WORKERS__COMPUTE_THREADS", "1".to_string()),
    ];
    let serve = spawn_serve(binary, &dir.join("sqlite"), &env)?;
    let t = throughput(serve.addr, &gsf, b.predictions, || Ok(Vec::new())).await?;
    drop(serve);
    rows.push(("SQLite, gonio serve, 1 compute slot".to_string(), t));
    // (2), (3): PostgreSQL, serve without compute, n workers of one slot.
    let mut schemas = Vec::new();
    for n in [1usize, 2] {
        let (url, schema) = fresh_schema(&b.database_url).await?;
        schemas.push(schema);
        let env = vec![
            ("GONIO_DATABASE_URL", url.clone()),
            ("GONIO_WORKERS__COMPUTE", "0".to_string()),
            ("GONIO_WORKERS__COMPUTE_THREADS", "1".to_string()),
        ];
        let serve = spawn_serve(binary, &dir.join(format!("pg{n}")), &env)?;
        let t = throughput(serve.addr, &gsf, b.predictions, || {
            (0..n)
                .map(|_| spawn_worker(binary, &url))
                .collect::<anyhow::Result<Vec<_>>>()
        })
        .await?;
        drop(serve);
        rows.push((
            format!("PostgreSQL, serve (0 slots) + {n} worker(s) of 1 slot"),
            t,
        ));
    }
    println!("| run | predictions | wall s | predictions/s |");
    println!("|---|---|---|---|");
    for (name, t) in &rows {
        println!(
            "| {name} | {} | {:.2} | {:.3} |",
            b.predictions,
            t,
            b.predictions as f64 / t
        );
    }
    println!();
    println!(
        "| claim latency, {} concurrent claimers | claims | p50 ms | p99 ms | max ms |",
        b.claimers
    );
    println!("|---|---|---|---|---|");
    for pg in [false, true] {
        let (store, _keep) = if pg {
            let (url, schema) = fresh_schema(&b.database_url).await?;
            schemas.push(schema);
            let s = Store::connect(
                &url,
                &dir.join("claims-pg"),
                &DbOptions {
                    max_connections: b.claimers as u32 + 2,
                    ..DbOptions::default()
                },
            )
            .await?;
            (s, ())
        } else {
            (Store::open(&dir.join("claims-sqlite")).await?, ())
        };
        let mut lat = claim_latency(&store, b.claimers, b.claims).await?;
        store.close().await;
        lat.sort();
        let q = |f: f64| lat[((lat.len() - 1) as f64 * f).round() as usize].as_secs_f64() * 1e3;
        println!(
            "| {} | {} | {:.2} | {:.2} | {:.2} |",
            if pg {
                "PostgreSQL (SKIP LOCKED)"
            } else {
                "SQLite (BEGIN IMMEDIATE)"
            },
            lat.len(),
            q(0.5),
            q(0.99),
            q(1.0)
        );
    }
    let admin = sqlx::PgPool::connect(&b.database_url).await?;
    for s in schemas {
        sqlx::query(sqlx::AssertSqlSafe(format!("DROP SCHEMA {s} CASCADE")))
            .execute(&admin)
            .await?;
    }
    admin.close().await;
    Ok(ExitCode::SUCCESS)
}

/// A synthetic rough surface as GSF bytes.
fn surface(lines: usize, points: usize) -> Vec<u8> {
    let length = 64.0;
    let z = synth::gaussian_profiles(0.2, 2.0, lines, points, length, 2026);
    let ch = Channel {
        name: "Height".into(),
        unit: "um".into(),
        nx: points,
        ny: lines,
        size_x: length,
        size_y: lines as f64 * length / points as f64,
        xy_unit: "um".into(),
        data: z.concat(),
    };
    let mut out = Vec::new();
    afm::gsf::write(&mut out, &ch).expect("writing to memory");
    out
}

/// A schema of its own on the server; returns the URL selecting it and its name.
async fn fresh_schema(base: &str) -> anyhow::Result<(String, String)> {
    let schema = format!("gonio_bench_{}_{}", std::process::id(), now_ms());
    let admin = sqlx::PgPool::connect(base)
        .await
        .with_context(|| format!("connecting to {}", crate::store::redact(base)))?;
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&admin)
        .await?;
    admin.close().await;
    let sep = if base.contains('?') { '&' } else { '?' };
    Ok((
        format!("{base}{sep}options=-c%20search_path%3D{schema}"),
        schema,
    ))
}

fn spawn_serve(binary: &Path, data: &Path, env: &[(&str, String)]) -> anyhow::Result<Daemon> {
    super::load::spawn_daemon(binary, data, KEY, env)
}

/// A worker process, killed when dropped.
struct Worker(Child);

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_worker(binary: &Path, url: &str) -> anyhow::Result<Worker> {
    let child = Command::new(binary)
        .args([
            "worker",
            "--slots",
            "1",
            "--threads",
            "1",
            "--database-url",
            url,
        ])
        .env(
            "GONIO_LOG",
            std::env::var("GONIO_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} worker", binary.display()))?;
    Ok(Worker(child))
}

/// Uploads the surface, queues `n` predictions, then starts the workers `start` makes and
/// waits for all; returns seconds from the first queued to the last finished.
async fn throughput(
    addr: SocketAddr,
    gsf: &[u8],
    n: usize,
    start: impl FnOnce() -> anyhow::Result<Vec<Worker>>,
) -> anyhow::Result<f64> {
    let mut conn = Conn::new(addr, KEY);
    let v = conn
        .post_json(
            "/api/v1/samples",
            &serde_json::json!({"name": "bench workers", "material": "Al"}),
        )
        .await?
        .json()?;
    let sample = v["id"].as_i64().with_context(|| format!("sample: {v}"))?;
    let (ct, body) = multipart(
        &[("azimuth_deg", "0"), ("batch", "b1")],
        ("file", "surface.gsf", gsf),
    );
    let r = conn
        .request(
            "POST",
            &format!("/api/v1/samples/{sample}/afm"),
            Some(&ct),
            &body,
        )
        .await?;
    if r.status >= 300 {
        bail!(
            "upload: HTTP {} {}",
            r.status,
            String::from_utf8_lossy(&r.body)
        );
    }
    let mut ids = Vec::new();
    for _ in 0..n {
        let v = conn
            .post_json(
                "/api/v1/predictions",
                &serde_json::json!({"sample_id": sample, "theta_l_deg": ANGLES, "azimuths_deg": [0.0]}),
            )
            .await?
            .json()?;
        ids.push(
            v["prediction"]["id"]
                .as_i64()
                .with_context(|| format!("prediction: {v}"))?,
        );
    }
    let t0 = Instant::now();
    let _workers = start()?;
    for id in ids {
        loop {
            let v = conn
                .get(&format!("/api/v1/predictions/{id}"))
                .await?
                .json()?;
            match v["state"].as_str() {
                Some("done") => break,
                Some("pending") => tokio::time::sleep(Duration::from_millis(50)).await,
                _ => bail!("prediction {id}: {v}"),
            }
            if t0.elapsed() > Duration::from_secs(3600) {
                bail!("prediction {id} still pending after an hour");
            }
        }
    }
    Ok(t0.elapsed().as_secs_f64())
}

/// `claimers` queues with their own worker ids claim `claims` ready jobs concurrently;
/// returns the latency of every successful claim transaction.
async fn claim_latency(
    store: &Store,
    claimers: usize,
    claims: usize,
) -> anyhow::Result<Vec<Duration>> {
    let sample = store
        .sample_create(crate::store::samples::NewSample {
            name: "claims".into(),
            material: "Al".into(),
            notes: String::new(),
        })
        .await?;
    let q = Queue::new(store.clone(), 1, Duration::ZERO);
    for _ in 0..claims {
        let mut tx = store.begin().await?;
        let p = store
            .prediction_insert(&mut tx, sample.id, "macf", &serde_json::json!({}), &[])
            .await?;
        q.enqueue(&mut tx, &JobSpec::Predict { prediction_id: p }, 0)
            .await?;
        tx.commit().await?;
    }
    let mut tasks = Vec::new();
    for _ in 0..claimers.max(1) {
        let q = Queue::new(store.clone(), 1, Duration::ZERO);
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            loop {
                let t0 = Instant::now();
                let mut tx = q.store().begin().await?;
                let got = q.claim(&mut tx, Lane::Compute).await?;
                tx.commit().await?;
                if got.is_none() {
                    return Ok::<_, anyhow::Error>(lat);
                }
                lat.push(t0.elapsed());
            }
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await??);
    }
    if all.len() != claims {
        bail!(
            "{} claims for {claims} jobs: a job was claimed twice or lost",
            all.len()
        );
    }
    Ok(all)
}

//! Compute workers on a shared PostgreSQL database: one `gonio serve` (no local compute) and
//! two `gonio worker` processes, the real binaries as child processes, on the server named by
//! `GONIO_TEST_POSTGRES_URL` (skipped with a message when it is unset; `.ci/run` starts one).
//! 40 queued predictions must each finish exactly once while one worker is SIGKILLed in the
//! middle of a job: its job is queued again when the lease runs out and finished by the other
//! worker. The checks read the database directly (sqlx), independently of the API.

use gonio::afm::{self, Channel};
use gonio::physics::synth;
use reqwest::multipart::{Form, Part};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

const KEY: &str = "workers-key-0123456789";
const ENV: &str = "GONIO_TEST_POSTGRES_URL";

/// A child process killed when dropped, with its stdout lines.
struct Proc {
    child: Child,
    lines: Receiver<String>,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    fn spawn(args: &[&str], env: &[(&str, String)]) -> Proc {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_gonio"));
        cmd.args(args)
            .env("GONIO_LOG", "warn")
            .env("GONIO_API__KEYS", format!("[\"{KEY}\"]"))
            .env_remove("NOTIFY_SOCKET")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("spawn gonio");
        let out = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Proc { child, lines: rx }
    }

    /// The rest of the first stdout line starting with `prefix` (bounded wait).
    fn line_after(&self, prefix: &str, secs: u64) -> String {
        let deadline = Instant::now() + Duration::from_secs(secs);
        let mut seen = Vec::new();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self
                .lines
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("no line {prefix:?} within {secs} s; stdout: {seen:?}"));
            if let Some(rest) = line.strip_prefix(prefix) {
                return rest.to_string();
            }
            seen.push(line);
        }
    }
}

/// A schema of its own on the test server; returns the URL that selects it.
async fn fresh_schema(base: &str) -> String {
    let schema = format!(
        "gonio_it_workers_{}_{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_millis()
    );
    let admin = sqlx::PgPool::connect(base).await.unwrap();
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&admin)
        .await
        .unwrap();
    admin.close().await;
    let sep = if base.contains('?') { '&' } else { '?' };
    format!("{base}{sep}options=-c%20search_path%3D{schema}")
}

/// Synthetic Gaussian profiles as a GSF file (heights in metres).
fn gsf(seed: u64) -> Vec<u8> {
    let (lines, points, length) = (96, 2048, 64.0);
    let rows = synth::gaussian_profiles(0.2, 2.0, lines, points, length, seed);
    let ch = Channel {
        name: "Height".into(),
        unit: "m".into(),
        nx: points,
        ny: lines,
        size_x: length * 1e-6,
        size_y: lines as f64 * length / points as f64 * 1e-6,
        xy_unit: "m".into(),
        data: rows.iter().flatten().map(|h| h * 1e-6).collect(),
    };
    let mut out = Vec::new();
    afm::gsf::write(&mut out, &ch).unwrap();
    out
}

struct Api {
    base: String,
    http: reqwest::Client,
}

impl Api {
    async fn get(&self, path: &str) -> Value {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .header("x-api-key", KEY)
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "GET {path}: {}", r.status());
        r.json().await.unwrap()
    }
    async fn post(&self, path: &str, body: Value) -> Value {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .header("x-api-key", KEY)
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = r.status();
        let v: Value = r.json().await.unwrap();
        assert!(status.is_success(), "POST {path}: {status} {v}");
        v
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_finish_forty_predictions_once_each_though_one_is_killed_mid_job() {
    let Ok(base) = std::env::var(ENV) else {
        eprintln!("{ENV} is unset: the multi-process PostgreSQL worker test is skipped");
        return;
    };
    let url = fresh_schema(&base).await;
    let dir = tempfile::tempdir().unwrap();
    let env = vec![
        ("GONIO_DATABASE_URL", url.clone()),
        ("GONIO_WORKERS__LEASE_S", "3".to_string()),
        ("GONIO_WORKERS__HEARTBEAT_S", "0.5".to_string()),
        ("GONIO_WORKERS__COMPUTE_THREADS", "1".to_string()),
    ];
    // Workers keep nothing in their data directory, but it must not be the current one.
    let worker_dir = tempfile::tempdir().unwrap();
    let mut env = env;
    env.push((
        "GONIO_DATA_DIR",
        worker_dir.path().to_str().unwrap().to_string(),
    ));
    let mut serve_env = env.clone();
    serve_env.push(("GONIO_WORKERS__COMPUTE", "0".to_string()));
    let data = dir.path().to_str().unwrap();
    let serve = Proc::spawn(
        &[
            "serve",
            "--sim",
            "--listen",
            "127.0.0.1:0",
            "--data-dir",
            data,
        ],
        &serve_env,
    );
    let addr = serve.line_after("gonio listening on http://", 120);
    let api = Api {
        base: format!("http://{}", addr.trim()),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap(),
    };
    let sample = api
        .post("/api/v1/samples", json!({"name": "w-al", "material": "Al"}))
        .await["id"]
        .as_i64()
        .unwrap();
    let form = Form::new()
        .text("azimuth_deg", "0")
        .text("batch", "b1")
        .part("file", Part::bytes(gsf(7)).file_name("w.gsf"));
    let r = api
        .http
        .post(format!("{}/api/v1/samples/{sample}/afm", api.base))
        .header("x-api-key", KEY)
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success(), "upload: {}", r.status());
    // 40 predictions queued before any worker runs: nothing computes in serve.
    let angles = [-44.6, -34.6, -29.6, -26.6, -24.6, -22.6, -19.6, -14.6, -4.6];
    let mut predictions = Vec::new();
    for _ in 0..40 {
        let p = api
            .post(
                "/api/v1/predictions",
                json!({"sample_id": sample, "theta_l_deg": angles, "azimuths_deg": [0.0]}),
            )
            .await;
        predictions.push(p["prediction"]["id"].as_i64().unwrap());
    }
    let worker_args = ["worker", "--slots", "1"];
    let mut a = Proc::spawn(&worker_args, &env);
    let b = Proc::spawn(&worker_args, &env);
    let a_id = a.line_after("gonio worker ", 120);
    let a_id = a_id.split_whitespace().next().unwrap().to_string();
    let b_id = b.line_after("gonio worker ", 120);
    let b_id = b_id.split_whitespace().next().unwrap().to_string();

    // Kill a while it holds a job (it claims again at once after each, so this comes soon).
    let deadline = Instant::now() + Duration::from_secs(300);
    let killed_job = loop {
        assert!(Instant::now() < deadline, "worker a never held a job");
        let w = api.get("/api/v1/workers").await;
        let items = w["items"].as_array().unwrap();
        let held = items
            .iter()
            .find(|i| i["id"] == a_id.as_str())
            .and_then(|i| i["current_jobs"].as_array().and_then(|j| j.first()))
            .and_then(Value::as_i64);
        if let Some(job) = held {
            // Listed with the fields an operator needs.
            let roles: Vec<&str> = items.iter().filter_map(|i| i["role"].as_str()).collect();
            assert_eq!(roles.iter().filter(|r| **r == "worker").count(), 2, "{w}");
            assert_eq!(roles.iter().filter(|r| **r == "serve").count(), 1, "{w}");
            for i in items {
                assert!(
                    i["host"].is_string() && i["pid"].is_i64() && i["version"].is_string(),
                    "{i}"
                );
                assert!(i["heartbeat_at"].is_i64(), "{i}");
            }
            nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(a.child.id() as i32),
                nix::sys::signal::Signal::SIGKILL,
            )
            .unwrap();
            let _ = a.child.wait();
            break job;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    // What a held when it died (frozen until the lease runs out, 3 s from its last beat).
    let db = sqlx::PgPool::connect(&url).await.unwrap();
    let held: Vec<i64> =
        sqlx::query_scalar("SELECT id FROM jobs WHERE state = 'running' AND worker_id = $1")
            .bind(&a_id)
            .fetch_all(&db)
            .await
            .unwrap();
    assert_eq!(
        held.len(),
        1,
        "a was listed with job {killed_job} and held {held:?} when killed (it finished between the two looks)"
    );
    let killed_job = held[0];

    // Everything finishes (b alone from now on).
    let deadline = Instant::now() + Duration::from_secs(600);
    for &p in &predictions {
        loop {
            let v = api.get(&format!("/api/v1/predictions/{p}")).await;
            if v["state"] != "pending" {
                assert_eq!(v["state"], "done", "prediction {p}: {v}");
                assert_eq!(
                    v["result"]["theta_l_deg"].as_array().map(Vec::len),
                    Some(angles.len()),
                    "{v}"
                );
                break;
            }
            assert!(
                Instant::now() < deadline,
                "prediction {p} still pending: {v}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    // The database's own account: every job ran to success exactly once; the killed one was
    // queued again by a lease expiry and finished by b.
    let per_job: Vec<(i64, i64, i64, String)> = sqlx::query_as(
        "SELECT j.id,
                (SELECT count(*) FROM job_history h WHERE h.job_id = j.id AND h.to_state = 'succeeded'),
                (SELECT count(*) FROM job_history h WHERE h.job_id = j.id AND h.to_state = 'queued'
                    AND h.message LIKE 'lease of %expired%'),
                j.state
         FROM jobs j WHERE j.kind = 'predict' ORDER BY j.id",
    )
    .fetch_all(&db)
    .await
    .unwrap();
    assert_eq!(per_job.len(), 40);
    for (id, succeeded, _, state) in &per_job {
        assert_eq!((state.as_str(), *succeeded), ("succeeded", 1), "job {id}");
    }
    let reaped: Vec<i64> = per_job
        .iter()
        .filter(|(_, _, lease, _)| *lease > 0)
        .map(|(id, ..)| *id)
        .collect();
    assert_eq!(
        reaped,
        vec![killed_job],
        "only the killed worker's job was reaped"
    );
    let (worker, attempts): (Option<String>, i64) =
        sqlx::query_as("SELECT worker_id, attempts FROM jobs WHERE id = $1")
            .bind(killed_job)
            .fetch_one(&db)
            .await
            .unwrap();
    assert_eq!(worker.as_deref(), Some(b_id.as_str()));
    assert_eq!(attempts, 2);
    let results: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM predictions WHERE state = 'done' AND result IS NOT NULL AND csv IS NOT NULL",
    )
    .fetch_one(&db)
    .await
    .unwrap();
    assert_eq!(results, 40);
    // The same input and request give the same curves, whichever worker computed them.
    let csvs: Vec<String> = sqlx::query_scalar("SELECT csv FROM predictions ORDER BY id")
        .fetch_all(&db)
        .await
        .unwrap();
    assert!(
        csvs.iter().all(|c| *c == csvs[0]),
        "results differ between workers"
    );
    db.close().await;
    drop(b);
    drop(serve);
}

//! Compute workers on a shared PostgreSQL database: one `gonio serve` (no local compute) and
//! two `gonio worker` processes, the real binaries as child processes, on the server named by
//! `GONIO_TEST_POSTGRES_URL` (skipped with a message when it is unset; `.ci/run` starts one).
//! 40 queued predictions must each finish exactly once while one worker is SIGKILLed in the
//! middle of a job: its job is queued again when the lease runs out and finished by the other
//! worker. The checks read the database directly (sqlx), independently of the API. The
//! database also goes away under a running serve and worker (a TCP proxy cut), and is missing
//! at start-up.

use gonio::afm::{self, Channel};
use gonio::physics::synth;
use reqwest::multipart::{Form, Part};
use serde_json::{Value, json};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

const KEY: &str = "workers-key-0123456789";
const ENV: &str = "GONIO_TEST_POSTGRES_URL";

/// A child process killed when dropped, with its stdout lines and its stderr lines (which are
/// also passed on to the test's stderr, so a failing test shows the logs).
struct Proc {
    child: Child,
    lines: Receiver<String>,
    errs: Receiver<String>,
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
            .stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("spawn gonio");
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let (etx, erx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("{line}");
                let _ = etx.send(line);
            }
        });
        Proc {
            child,
            lines: rx,
            errs: erx,
        }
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

    /// Waits (at most `secs`) for the process to exit on its own; its exit status and all it
    /// wrote to stderr.
    fn exit_within(&mut self, secs: u64) -> (std::process::ExitStatus, String) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(Instant::now() < deadline, "still running after {secs} s");
            std::thread::sleep(Duration::from_millis(50));
        };
        // The reader thread ends at the pipe's end of file.
        let mut err = String::new();
        while let Ok(line) = self.errs.recv_timeout(Duration::from_secs(10)) {
            err.push_str(&line);
            err.push('\n');
        }
        (status, err)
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
    /// The sample the predictions are of.
    sample: i64,
}

impl Api {
    /// The status and body of a GET, whatever the status.
    async fn status(&self, path: &str) -> (reqwest::StatusCode, Value) {
        let r = self
            .http
            .get(format!("{}{path}", self.base))
            .header("x-api-key", KEY)
            .send()
            .await
            .unwrap();
        let status = r.status();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    async fn get(&self, path: &str) -> Value {
        let (status, body) = self.status(path).await;
        assert!(status.is_success(), "GET {path}: {status} {body}");
        body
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

/// The prediction's angles: nine reflection angles at one azimuth.
const ANGLES: [f64; 9] = [-44.6, -34.6, -29.6, -26.6, -24.6, -22.6, -19.6, -14.6, -4.6];

/// The environment of every process of a test on the database `url`: short leases and
/// heartbeats, one compute thread, and a data directory that is not the current one.
fn worker_env(url: &str, data: &tempfile::TempDir) -> Vec<(&'static str, String)> {
    vec![
        ("GONIO_DATABASE_URL", url.to_string()),
        ("GONIO_WORKERS__LEASE_S", "3".to_string()),
        ("GONIO_WORKERS__HEARTBEAT_S", "0.5".to_string()),
        ("GONIO_WORKERS__COMPUTE_THREADS", "1".to_string()),
        ("GONIO_DATA_DIR", data.path().to_str().unwrap().to_string()),
    ]
}

/// `gonio serve --sim` with `workers.compute = 0` (no local compute) and its API, after one
/// sample with one uploaded AFM batch was made; the data directory lives as long as the
/// returned guard.
async fn serve_without_compute(env: &[(&'static str, String)]) -> (Proc, Api, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let mut serve_env = env.to_vec();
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
    // Blocking wait: off the runtime's threads, which may be running a test's proxy.
    let addr = tokio::task::block_in_place(|| serve.line_after("gonio listening on http://", 120));
    let api = Api {
        base: format!("http://{}", addr.trim()),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap(),
        sample: 0,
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
    (serve, Api { sample, ..api }, dir)
}

/// Queues `n` identical predictions of the sample; their ids.
async fn queue_predictions(api: &Api, n: usize) -> Vec<i64> {
    let mut out = Vec::new();
    for _ in 0..n {
        let p = api
            .post(
                "/api/v1/predictions",
                json!({"sample_id": api.sample, "theta_l_deg": ANGLES, "azimuths_deg": [0.0]}),
            )
            .await;
        out.push(p["prediction"]["id"].as_i64().unwrap());
    }
    out
}

/// Waits (at most `secs` in all) until every prediction left pending; each must be done with
/// a curve at every angle.
async fn wait_done(api: &Api, predictions: &[i64], secs: u64) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    for &p in predictions {
        loop {
            let v = api.get(&format!("/api/v1/predictions/{p}")).await;
            if v["state"] != "pending" {
                assert_eq!(v["state"], "done", "prediction {p}: {v}");
                assert_eq!(
                    v["result"]["theta_l_deg"].as_array().map(Vec::len),
                    Some(ANGLES.len()),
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
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_finish_forty_predictions_once_each_though_one_is_killed_mid_job() {
    let Ok(base) = std::env::var(ENV) else {
        eprintln!("{ENV} is unset: the multi-process PostgreSQL worker test is skipped");
        return;
    };
    let url = fresh_schema(&base).await;
    let worker_dir = tempfile::tempdir().unwrap();
    let env = worker_env(&url, &worker_dir);
    let (serve, api, _serve_dir) = serve_without_compute(&env).await;
    // 40 predictions queued before any worker runs: nothing computes in serve.
    let predictions = queue_predictions(&api, 40).await;
    // serve alone (two heartbeats' time): every job still queued, none claimed.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let page = api.get("/api/v1/jobs?state=queued&limit=100").await;
    assert_eq!(page["items"].as_array().map(Vec::len), Some(40), "{page}");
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
    wait_done(&api, &predictions, 600).await;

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
    // The last attempt of every job ran on one of the workers, none on serve
    // (workers.compute = 0; it claimed nothing while it was alone, above).
    let elsewhere: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM jobs WHERE kind = 'predict'
           AND (worker_id IS NULL OR worker_id NOT IN ($1, $2))",
    )
    .bind(&a_id)
    .bind(&b_id)
    .fetch_one(&db)
    .await
    .unwrap();
    assert_eq!(elsewhere, 0);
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
    // The jobs API says the same: the job ran last on b, and holds no lease now.
    let j = api.get(&format!("/api/v1/jobs/{killed_job}")).await;
    assert_eq!(
        (&j["worker_id"], &j["lease_expires_at"]),
        (&json!(b_id), &Value::Null),
        "{j}"
    );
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

/// A TCP forwarder in front of the PostgreSQL server, so that a test can take the database
/// away from the processes connected through it (every connection cut, new ones refused: what
/// a crashed server or a broken network looks like to a client) and bring it back on the same
/// port.
struct Proxy {
    addr: SocketAddr,
    up: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Proxy {
    async fn start(target: SocketAddr) -> Proxy {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (up, rx) = tokio::sync::watch::channel(true);
        let task = tokio::spawn(forward(listener, target, rx));
        Proxy { addr, up, task }
    }
    fn cut(&self) {
        self.up.send_replace(false);
    }
    fn restore(&self) {
        self.up.send_replace(true);
    }
}

async fn forward(
    first: tokio::net::TcpListener,
    target: SocketAddr,
    up: tokio::sync::watch::Receiver<bool>,
) {
    let addr = first.local_addr().unwrap();
    let mut gate = up.clone();
    let mut listener = Some(first);
    loop {
        let l = match listener.take() {
            Some(l) => l,
            None => {
                if gate.wait_for(|u| *u).await.is_err() {
                    return;
                }
                rebind(addr).await
            }
        };
        loop {
            tokio::select! {
                a = l.accept() => {
                    let Ok((mut inbound, _)) = a else { continue };
                    let mut down = up.clone();
                    tokio::spawn(async move {
                        let Ok(mut out) = tokio::net::TcpStream::connect(target).await else {
                            return;
                        };
                        tokio::select! {
                            _ = tokio::io::copy_bidirectional(&mut inbound, &mut out) => {}
                            _ = down.wait_for(|u| !*u) => {}
                        }
                    });
                }
                r = gate.wait_for(|u| !*u) => {
                    if r.is_err() {
                        return;
                    }
                    break;
                }
            }
        }
    }
}

/// Listens on `addr` again (the port was ours a moment ago; retried while the kernel lets go).
async fn rebind(addr: SocketAddr) -> tokio::net::TcpListener {
    for _ in 0..100 {
        if let Ok(l) = tokio::net::TcpListener::bind(addr).await {
            return l;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("cannot listen on {addr} again");
}

/// `url` with its host and port replaced by `addr`.
fn via(url: &str, addr: SocketAddr) -> String {
    let mut u = reqwest::Url::parse(url).unwrap();
    u.set_ip_host(addr.ip()).unwrap();
    u.set_port(Some(addr.port())).unwrap();
    u.to_string()
}

/// The server `url` names, as a socket address.
fn server_addr(url: &str) -> SocketAddr {
    let u = reqwest::Url::parse(url).unwrap();
    format!("{}:{}", u.host_str().unwrap(), u.port().unwrap_or(5432))
        .parse()
        .unwrap()
}

/// Unix ms now, the time format of the API.
fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

/// The database goes away under a running serve and worker (the proxy between them and the
/// server cuts every connection): serve keeps answering and says so at `/healthz` (503), the
/// worker gives up after `database.connect_attempts` failed heartbeats and exits non-zero with
/// the reason. Once the database is back, serve answers again, and a second worker finishes
/// every prediction, the one the first worker held included (after its lease), each exactly
/// once. On the way, the jobs API shows who holds a running job and until when.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_goes_away_stops_the_worker_with_a_clear_error_and_loses_nothing() {
    let Ok(base) = std::env::var(ENV) else {
        eprintln!("{ENV} is unset: the database-outage worker test is skipped");
        return;
    };
    let url = fresh_schema(&base).await;
    let proxy = Proxy::start(server_addr(&url)).await;
    let proxied = via(&url, proxy.addr);
    let worker_dir = tempfile::tempdir().unwrap();
    let mut env = worker_env(&proxied, &worker_dir);
    env.extend([
        ("GONIO_DATABASE__CONNECT_ATTEMPTS", "3".to_string()),
        ("GONIO_DATABASE__CONNECT_BACKOFF_S", "0.2".to_string()),
        ("GONIO_DATABASE__ACQUIRE_TIMEOUT_S", "2".to_string()),
    ]);
    let (_serve, api, _serve_dir) = serve_without_compute(&env).await;
    let predictions = queue_predictions(&api, 4).await;
    let mut a = Proc::spawn(&["worker", "--slots", "1"], &env);
    let a_id = tokio::task::block_in_place(|| a.line_after("gonio worker ", 120));
    let a_id = a_id.split_whitespace().next().unwrap().to_string();

    // The running job, as the jobs API shows it: held by a, under a lease a few seconds out.
    let deadline = Instant::now() + Duration::from_secs(120);
    let held = loop {
        assert!(Instant::now() < deadline, "worker a never held a job");
        let page = api.get("/api/v1/jobs?state=running").await;
        let compute = page["items"]
            .as_array()
            .and_then(|i| i.iter().find(|j| j["lane"] == "compute"));
        if let Some(j) = compute {
            break j.clone();
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(held["worker_id"], json!(a_id), "{held}");
    let lease = held["lease_expires_at"].as_i64().unwrap() - now_ms();
    // Lease 3 s, renewed every 0.5 s; the look may be up to a heartbeat old.
    assert!(
        (0..=3_000).contains(&lease),
        "lease ends in {lease} ms: {held}"
    );
    let queued = api.get("/api/v1/jobs?state=queued").await;
    for j in queued["items"].as_array().unwrap() {
        assert_eq!(
            (&j["worker_id"], &j["lease_expires_at"]),
            (&Value::Null, &Value::Null),
            "{j}"
        );
    }
    let doc = api.get("/api/openapi.json").await;
    let props = &doc["components"]["schemas"]["JobBody"]["properties"];
    assert_eq!(
        props["worker_id"]["type"],
        json!(["string", "null"]),
        "{props}"
    );
    assert_eq!(
        props["lease_expires_at"]["type"],
        json!(["integer", "null"]),
        "{props}"
    );

    proxy.cut();
    let cut_at = Instant::now();

    // serve: still answering, and saying the database is unavailable.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (status, body) = api.status("/healthz").await;
        if status == reqwest::StatusCode::SERVICE_UNAVAILABLE {
            assert_eq!(body["error"]["message"], "database unavailable", "{body}");
            break;
        }
        assert!(Instant::now() < deadline, "/healthz still {status} {body}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Every other endpoint that needs the database says the same as a 503 (retry later),
    // not a 500 (a broken request), and names nothing of the server.
    let (status, body) = api.status("/api/v1/jobs").await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (
            reqwest::StatusCode::SERVICE_UNAVAILABLE,
            Some("unavailable")
        ),
        "{body}"
    );
    assert!(!body.to_string().contains("127.0.0.1"), "{body}");
    // The worker: three failed heartbeats (each at most 2 s), then out with the reason.
    let (status, stderr) = tokio::task::block_in_place(|| a.exit_within(120));
    assert!(!status.success(), "worker a exited with {status}");
    assert!(
        stderr.contains("gonio worker: the database") && stderr.contains("3 heartbeats in a row"),
        "{stderr}"
    );
    eprintln!(
        "worker a exited {:.1} s after the database went away",
        cut_at.elapsed().as_secs_f64()
    );
    // What a held is still running under its (now stale) lease: nothing was half-ended.
    let db = sqlx::PgPool::connect(&url).await.unwrap();
    let held_id = held["id"].as_i64().unwrap();
    let (state, worker): (String, Option<String>) =
        sqlx::query_as("SELECT state, worker_id FROM jobs WHERE id = $1")
            .bind(held_id)
            .fetch_one(&db)
            .await
            .unwrap();
    assert!(
        (state.as_str(), worker.as_deref()) == ("running", Some(a_id.as_str()))
            || state == "succeeded",
        "job {held_id}: {state} by {worker:?}"
    );

    proxy.restore();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (status, body) = api.status("/healthz").await;
        if status.is_success() {
            break;
        }
        assert!(Instant::now() < deadline, "/healthz still {status} {body}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // b, straight to the server, finishes the rest.
    let mut b_env = worker_env(&url, &worker_dir);
    b_env.push(("GONIO_DATABASE__ACQUIRE_TIMEOUT_S", "2".to_string()));
    let b = Proc::spawn(&["worker", "--slots", "1"], &b_env);
    let b_id = b.line_after("gonio worker ", 120);
    let b_id = b_id.split_whitespace().next().unwrap().to_string();
    wait_done(&api, &predictions, 300).await;

    let per_job: Vec<(i64, i64, String, Option<String>)> = sqlx::query_as(
        "SELECT j.id,
                (SELECT count(*) FROM job_history h WHERE h.job_id = j.id AND h.to_state = 'succeeded'),
                j.state, j.worker_id
         FROM jobs j WHERE j.kind = 'predict' ORDER BY j.id",
    )
    .fetch_all(&db)
    .await
    .unwrap();
    assert_eq!(per_job.len(), predictions.len());
    for (id, succeeded, state, _) in &per_job {
        assert_eq!((state.as_str(), *succeeded), ("succeeded", 1), "job {id}");
    }
    if state == "running" {
        // a's job went back to the queue when its lease ran out, and b ran it.
        let requeued: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM job_history WHERE job_id = $1 AND to_state = 'queued'
               AND message LIKE 'lease of %expired%'",
        )
        .bind(held_id)
        .fetch_one(&db)
        .await
        .unwrap();
        assert_eq!(requeued, 1, "job {held_id}");
        let by = per_job.iter().find(|j| j.0 == held_id).unwrap();
        assert_eq!(by.3.as_deref(), Some(b_id.as_str()));
    }
    let results: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM predictions WHERE state = 'done' AND result IS NOT NULL AND csv IS NOT NULL",
    )
    .fetch_one(&db)
    .await
    .unwrap();
    assert_eq!(results, predictions.len() as i64);
    db.close().await;
}

/// No database at the configured address: `gonio worker` and `gonio serve` each try
/// `database.connect_attempts` times, pausing `connect_backoff_s` and then twice that, and exit
/// non-zero with an error that names the server (never its password) and the attempts.
#[test]
fn worker_and_serve_retry_an_unreachable_database_then_exit_non_zero() {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let url = format!("postgres://gonio:hunter2@127.0.0.1:{port}/gonio");
    let data = tempfile::tempdir().unwrap();
    let d = data.path().to_str().unwrap().to_string();
    let env = [
        ("GONIO_DATABASE_URL", url),
        ("GONIO_DATABASE__CONNECT_ATTEMPTS", "3".to_string()),
        ("GONIO_DATABASE__CONNECT_BACKOFF_S", "0.2".to_string()),
        // Each attempt: the driver's own retries of a refused connection, for this long.
        ("GONIO_DATABASE__ACQUIRE_TIMEOUT_S", "0.5".to_string()),
        ("GONIO_DATA_DIR", d.clone()),
    ];
    let serve_args = [
        "serve",
        "--sim",
        "--listen",
        "127.0.0.1:0",
        "--data-dir",
        d.as_str(),
    ];
    for args in [&["worker"][..], &serve_args[..]] {
        let t0 = Instant::now();
        let mut p = Proc::spawn(args, &env);
        let (status, stderr) = p.exit_within(60);
        let took = t0.elapsed();
        assert!(!status.success(), "{args:?}: {status}");
        assert!(
            stderr.contains(&format!(
                "cannot reach the database at postgres://gonio:***@127.0.0.1:{port}/gonio after 3 attempt(s)"
            )),
            "{args:?}: {stderr}"
        );
        assert!(!stderr.contains("hunter2"), "{args:?}: {stderr}");
        // Three attempts of 0.5 s and the two pauses, 0.2 s and 0.4 s, between them.
        assert!(took >= Duration::from_millis(2100), "{args:?}: {took:?}");
    }
}

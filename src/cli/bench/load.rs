//! `gonio bench load`: is the API still responsive while predictions compute?
//!
//! Flow: time the prediction's physics in this process on rayon's global pool; then start the
//! real daemon as a child process (`gonio serve --sim`, this same binary, a temporary data dir,
//! a free port, a generated key), create a sample, upload a synthetic rough-surface scan, time
//! one prediction through the service with no other load, and hammer `GET /api/v1/jobs` and
//! `GET /api/v1/instrument` from `--clients` client tasks (one keep-alive connection each) for
//! `--seconds`, first idle, then while predictions run back to back. All of that for two
//! daemons: with the compute pool as configured, and with the same pool at normal priority
//! (`workers.compute_nice = 0`, `compute_policy = "batch"`: the scheduling predictions had
//! before the priority change), so the prediction's slowdown is measured under the same HTTP
//! load; then `--rounds` − 1 more pairs of fresh daemons, in alternating order, with the loaded
//! phase only, so the slowdown is a mean over paired rounds with an error bar
//! ([`paired_slowdown`]) and the latency targets hold over every round's requests. Reports
//! p50 / p99 / max latency and throughput and the predictions' own times (job started →
//! finished), as a Markdown table for BENCHMARKS.md.
//!
//! The children inherit the environment, so `GONIO_WORKERS__COMPUTE_NICE=…`,
//! `GONIO_WORKERS__COMPUTE_POLICY=idle` or `GONIO_WORKERS__COMPUTE_THREADS=…` change the
//! configured pool without rebuilding.

use super::client::{Conn, multipart};
use crate::afm::{self, Channel};
use crate::cli::predict::{InputSpec, load, parse_sweep};
use crate::physics::{self, Method, PredictRequest, synth};
use anyhow::{Context, bail};
use clap::Args;
use num_complex::Complex64;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct LoadBench {
    /// Client tasks hammering the status endpoints.
    #[arg(long, default_value_t = 2)]
    pub clients: usize,
    /// Seconds of each phase (idle, under compute).
    #[arg(long, default_value_t = 15.0)]
    pub seconds: f64,
    /// Scan lines of the uploaded synthetic surface.
    #[arg(long, default_value_t = 512)]
    pub lines: usize,
    /// Points per line.
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Light angles FROM:TO:STEP, degrees.
    #[arg(long, default_value = "-60:10:0.5", allow_hyphen_values = true)]
    pub theta_l: String,
    /// Requests per second of all clients together, paced (each client sends on a fixed
    /// schedule, latency counted from when a request was due); default: as fast as each client
    /// gets its answers (closed loop), which makes the HTTP side take whatever the compute
    /// leaves and so differs between pool settings.
    #[arg(long, value_name = "REQ_PER_S")]
    pub rate: Option<f64>,
    /// Repetitions of the in-process reference prediction (the median is reported).
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Rounds of the slowdown comparison: each round starts a fresh daemon of each setting (the
    /// order alternating, ABBA…) and times their predictions under the same HTTP load; the
    /// slowdown is the geometric mean of the rounds' paired ratios, with a one-sided 95 %
    /// bound from their spread. One round cannot tell the priority change from the 30 %
    /// daemon-to-daemon swing seen between single runs.
    #[arg(long, default_value_t = 6)]
    pub rounds: usize,
    /// The gonio binary to run as the daemon (default: this one).
    #[arg(long)]
    pub binary: Option<PathBuf>,
    /// Scheduler slice for the bench's own client threads, us (0: the kernel's default). The
    /// clients share the cores with the daemon's compute pool, so their own wake-ups are part
    /// of every latency; the daemon's HTTP threads ask for `workers.http_slice_us`. Setting
    /// both tells the client's share of a tail from the server's.
    #[arg(long, default_value_t = 0, value_name = "US")]
    pub client_slice_us: u64,
}

const KEY: &str = "bench-load-key-5f1e2d3c";
const THETA_V_DEG: f64 = 24.6;
const LENGTH_UM: f64 = 80.0;

/// The daemon as a child process; killed when dropped.
pub struct Daemon {
    pub child: Child,
    pub addr: SocketAddr,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A `/proc/<pid>/status` memory line in KiB (`VmRSS`: resident now; `VmHWM`: the peak).
pub fn proc_status_kib(pid: u32, key: &str) -> anyhow::Result<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .with_context(|| format!("reading /proc/{pid}/status"))?;
    status
        .lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("no {key} in /proc/{pid}/status"))
}

/// Starts `binary serve --sim` on a free loopback port with `data_dir`, the key `key` and the
/// extra environment `env` (configuration overrides); returns once it prints its address
/// (bounded: 120 s). The one way the benches start a daemon.
pub fn spawn_daemon(
    binary: &Path,
    data_dir: &Path,
    key: &str,
    env: &[(&str, String)],
) -> anyhow::Result<Daemon> {
    let mut cmd = Command::new(binary);
    cmd.args(["serve", "--sim", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(data_dir)
        .env("GONIO_API__KEYS", format!("[\"{key}\"]"))
        .env(
            "GONIO_LOG",
            std::env::var("GONIO_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {}", binary.display()))?;
    let stdout = child.stdout.take().context("child stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(a) = line.strip_prefix("gonio listening on http://") {
                let _ = tx.send(a.trim().to_string());
            }
        }
    });
    let mut d = Daemon {
        child,
        addr: "127.0.0.1:0".parse().expect("literal address"),
    };
    let addr = rx
        .recv_timeout(Duration::from_secs(120))
        .context("the daemon did not print its address within 120 s")?;
    d.addr = addr.parse().with_context(|| format!("address {addr:?}"))?;
    Ok(d)
}

fn synthetic_gsf(b: &LoadBench, path: &Path) -> anyhow::Result<Vec<u8>> {
    let mut z = synth::gaussian_profiles(0.25, 2.5, b.lines, b.points, LENGTH_UM, 2026);
    synth::add_drift(&mut z, 0.3, 2027);
    let ch = Channel {
        name: "Height".into(),
        unit: "um".into(),
        nx: b.points,
        ny: b.lines,
        size_x: LENGTH_UM,
        size_y: LENGTH_UM,
        xy_unit: "um".into(),
        data: z.concat(),
    };
    afm::gsf::save(path, &ch).with_context(|| format!("writing {}", path.display()))?;
    Ok(std::fs::read(path)?)
}

/// Latency figures of one phase.
struct Phase {
    latencies: Vec<Duration>,
    /// The same latencies split by endpoint ([`PATHS`] order), each sorted.
    by_path: [Vec<Duration>; 2],
    seconds: f64,
    errors: usize,
    /// Each request's latency in three hops, sorted each: how late the client sent it (due →
    /// written: the client task's own wake-up, or, paced, its previous request on the same
    /// connection still out; 0 closed loop), the server's handling
    /// (`Server-Timing`), and the rest of the round trip (loopback, the server's socket
    /// wake-up before the router and its write after, the client's wake-up on the answer).
    hops: [Vec<Duration>; 3],
}

/// The hops of [`Phase::hops`], as the table names them.
const HOPS: [&str; 3] = [
    "wait before sending (the client's wake-up, or its previous request still out)",
    "server's handling (`Server-Timing`)",
    "rest of the round trip (loopback, wake-ups)",
];

/// The two status endpoints the clients alternate.
const PATHS: [&str; 2] = ["/api/v1/jobs?limit=20", "/api/v1/instrument"];

/// Quantile `q` of sorted latencies, ms.
fn quantile(sorted: &[Duration], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

impl Phase {
    fn q(&self, q: f64) -> f64 {
        quantile(&self.latencies, q)
    }
    fn over(&self, ms: f64) -> usize {
        self.latencies
            .iter()
            .filter(|d| d.as_secs_f64() * 1e3 > ms)
            .count()
    }
}

/// `clients` clients, each on its own connection and its own OS thread (a current-thread
/// runtime of its own), alternate the two status GETs until `stop`.
///
/// Paced, a client sleeps with `std::thread::sleep` (nanosleep: tens of microseconds late)
/// until each request is due; tokio's timer has a millisecond's granularity, which alone made
/// the idle p50 1.2–1.8 ms paced against 0.3 ms closed loop. A late request goes at once
/// (burst) and its latency counts from when it was due, so a stall is charged to every
/// request it delayed (no coordinated omission).
async fn hammer(
    addr: SocketAddr,
    clients: usize,
    seconds: f64,
    rate: Option<f64>,
    slice_us: u64,
) -> anyhow::Result<Phase> {
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for c in 0..clients {
        let stop = stop.clone();
        let interval = rate.map(|r| Duration::from_secs_f64(clients as f64 / r));
        tasks.push(std::thread::spawn(move || {
            crate::service::compute::request_slice(slice_us);
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(async move {
                let mut conn = Conn::new(addr, KEY);
                let (mut lat, mut errors) = (Vec::new(), 0usize);
                let mut by_path: [Vec<Duration>; 2] = [Vec::new(), Vec::new()];
                let mut hops: [Vec<Duration>; 3] = [Vec::new(), Vec::new(), Vec::new()];
                let begin = Instant::now();
                let mut i = c;
                let mut n = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    let which = i % 2;
                    let path = PATHS[which];
                    i += 1;
                    let t0 = match interval {
                        Some(dt) => {
                            let due = begin + dt * n;
                            n += 1;
                            let now = Instant::now();
                            if due > now {
                                std::thread::sleep(due - now);
                            }
                            due
                        }
                        None => Instant::now(),
                    };
                    let sent = Instant::now();
                    match conn.get(path).await {
                        Ok(r) if r.status == 200 => {
                            let d = t0.elapsed();
                            lat.push(d);
                            by_path[which].push(d);
                            let trip = sent.elapsed();
                            let server = Duration::from_secs_f64(r.server_ms.unwrap_or(0.0) / 1e3);
                            hops[0].push(sent.saturating_duration_since(t0));
                            hops[1].push(server);
                            hops[2].push(trip.saturating_sub(server));
                        }
                        _ => errors += 1,
                    }
                }
                anyhow::Ok((lat, by_path, hops, errors))
            })
        }));
    }
    let t0 = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    stop.store(true, Ordering::Relaxed);
    let mut phase = Phase {
        latencies: Vec::new(),
        by_path: [Vec::new(), Vec::new()],
        seconds: 0.0,
        errors: 0,
        hops: [Vec::new(), Vec::new(), Vec::new()],
    };
    for t in tasks {
        let joined = tokio::task::spawn_blocking(move || t.join()).await?;
        let (lat, by_path, hops, errors) =
            joined.map_err(|_| anyhow::anyhow!("a client thread panicked"))??;
        phase.latencies.extend(lat);
        for (all, one) in phase.by_path.iter_mut().zip(by_path) {
            all.extend(one);
        }
        for (all, one) in phase.hops.iter_mut().zip(hops) {
            all.extend(one);
        }
        phase.errors += errors;
    }
    phase.seconds = t0.elapsed().as_secs_f64();
    phase.latencies.sort();
    for l in phase.by_path.iter_mut().chain(phase.hops.iter_mut()) {
        l.sort();
    }
    Ok(phase)
}

/// Creates one prediction and waits for its job; returns the job's own run time, s.
async fn predict_once(conn: &mut Conn, sample: i64, theta_l: &[f64]) -> anyhow::Result<f64> {
    let r = conn
        .post_json(
            "/api/v1/predictions",
            &serde_json::json!({"sample_id": sample, "theta_v_deg": THETA_V_DEG,
                "theta_l_deg": theta_l, "wavelength_um": 0.5, "index": "0.8126+6.0481i"}),
        )
        .await?;
    let v = r.json()?;
    if r.status != 202 {
        bail!("POST /api/v1/predictions: HTTP {}: {v}", r.status);
    }
    let job = v["job"]["id"].as_i64().context("job id")?;
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let j = conn.get(&format!("/api/v1/jobs/{job}")).await?.json()?;
        match j["state"].as_str() {
            Some("succeeded") => {
                let (s, f) = (j["started_at"].as_i64(), j["finished_at"].as_i64());
                return Ok((f.context("finished_at")? - s.context("started_at")?) as f64 / 1e3);
            }
            Some("queued" | "running") if Instant::now() < deadline => {}
            other => bail!("prediction job {job} ended {other:?}: {j}"),
        }
    }
}

/// What one daemon gives: its idle prediction, then the two hammered phases.
struct ServiceFigures {
    service_idle_s: f64,
    /// The status requests with no prediction running (the first round only).
    idle: Option<Phase>,
    loaded: Phase,
    /// Job times of the predictions run during the loaded phase, s.
    times: Vec<f64>,
    /// The daemon's resident memory after its first prediction, after the middle one and the
    /// last one of the loaded phase, and its peak, KiB (a freed prediction's memory is kept for
    /// reuse, `service::compute::keep_freed_memory`: this says whether it levels off).
    rss_kib: (u64, u64, u64, u64),
}

/// Starts a daemon with `env`, uploads `gsf`, times one prediction with no load, then hammers
/// the status endpoints idle and while predictions run back to back.
fn service_phases(
    b: &LoadBench,
    binary: &Path,
    data: &Path,
    gsf: &[u8],
    theta_l: &[f64],
    env: &[(&str, String)],
    with_idle_phase: bool,
) -> anyhow::Result<ServiceFigures> {
    let daemon = spawn_daemon(binary, data, KEY, env)?;
    let addr = daemon.addr;
    let label: Vec<String> = env.iter().map(|(k, v)| format!("{k}={v}")).collect();
    eprintln!(
        "daemon pid {} on {addr} ({})",
        daemon.child.id(),
        if label.is_empty() {
            "configured pool".into()
        } else {
            label.join(" ")
        }
    );
    let client_slice = b.client_slice_us;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(b.clients.max(1))
        .enable_all()
        .on_thread_start(move || crate::service::compute::request_slice(client_slice))
        .build()?;
    rt.block_on(async {
        let mut conn = Conn::new(addr, KEY);
        let v = conn
            .post_json(
                "/api/v1/samples",
                &serde_json::json!({"name": "bench load", "material": "Al"}),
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
        if r.status != 201 {
            bail!(
                "upload: HTTP {}: {}",
                r.status,
                String::from_utf8_lossy(&r.body)
            );
        }
        let service_idle_s = predict_once(&mut conn, sample, theta_l).await?;
        eprintln!("service prediction, no HTTP load: {service_idle_s:.3} s");
        let rss_first = proc_status_kib(daemon.child.id(), "VmRSS")?;

        let idle = if with_idle_phase {
            eprintln!("phase 1: {} clients, idle, {} s", b.clients, b.seconds);
            Some(hammer(addr, b.clients, b.seconds, b.rate, client_slice).await?)
        } else {
            None
        };

        eprintln!(
            "phase 2: {} clients while predictions run, {} s",
            b.clients, b.seconds
        );
        let busy = Arc::new(AtomicBool::new(true));
        let pid = daemon.child.id();
        let driver = {
            let busy = busy.clone();
            let theta_l = theta_l.to_vec();
            tokio::spawn(async move {
                let mut conn = Conn::new(addr, KEY);
                let (mut times, mut rss) = (Vec::new(), Vec::new());
                while busy.load(Ordering::Relaxed) {
                    times.push(predict_once(&mut conn, sample, &theta_l).await?);
                    rss.push(proc_status_kib(pid, "VmRSS")?);
                }
                anyhow::Ok((times, rss))
            })
        };
        // Let the first prediction start before measuring.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let loaded = hammer(addr, b.clients, b.seconds, b.rate, client_slice).await?;
        busy.store(false, Ordering::Relaxed);
        let (times, rss) = driver.await??;
        let rss_kib = (
            rss_first,
            rss.get(rss.len() / 2).copied().unwrap_or(rss_first),
            rss.last().copied().unwrap_or(rss_first),
            proc_status_kib(pid, "VmHWM")?,
        );
        Ok(ServiceFigures {
            service_idle_s,
            idle,
            loaded,
            times,
            rss_kib,
        })
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

pub fn run(b: LoadBench) -> anyhow::Result<ExitCode> {
    if let Some(r) = b.rate
        && !(r.is_finite() && r > 0.0)
    {
        bail!("--rate: must be a positive number of requests per second, got {r}");
    }
    if b.client_slice_us != 0
        && !crate::service::compute::SLICE_US_RANGE.contains(&b.client_slice_us)
    {
        bail!(
            "--client-slice-us: {} us is outside the scheduler's 100..=100000 us (or 0 for its default)",
            b.client_slice_us
        );
    }
    let theta_l = parse_sweep(&b.theta_l)?;
    let dir = std::env::temp_dir().join(format!("gonio-bench-load-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let result = run_in(&b, &theta_l, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_in(b: &LoadBench, theta_l: &[f64], dir: &Path) -> anyhow::Result<ExitCode> {
    let gsf_path = dir.join("surface.gsf");
    let gsf = synthetic_gsf(b, &gsf_path)?;

    // The physics alone (no store read, no results written), on rayon's global pool here.
    let inputs = [InputSpec {
        path: gsf_path.clone(),
        azimuth_deg: Some(0.0),
        batch: Some("bench".into()),
    }];
    let (sets, _) = load(&inputs, None, &crate::cli::predict::TermProgress::new())?;
    let req = PredictRequest {
        method: Method::Macf,
        theta_v: THETA_V_DEG.to_radians(),
        theta_l: theta_l.iter().map(|d| d.to_radians()).collect(),
        wavelength: 0.5,
        index: Complex64::new(0.8126, 6.0481),
        azimuths: vec![0.0],
        interpolation: crate::physics::Interpolation::Auto,
        accuracy: Default::default(),
        microfacet: Default::default(),
    };
    let mut global = Vec::new();
    for _ in 0..b.repeat.max(1) {
        let t0 = Instant::now();
        physics::predict(&sets, &req)?;
        global.push(t0.elapsed().as_secs_f64());
    }
    drop(sets);
    let global_s = median(global);
    eprintln!("in-process prediction on rayon's global pool: {global_s:.3} s (median)");

    let binary = match &b.binary {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("locating this binary")?,
    };
    // The pool as configured (the environment's settings) against the same pool at normal
    // priority: the scheduling predictions had before the priority change (rayon's global pool
    // has the same one thread per core), under the same HTTP load, so the slowdown the target
    // bounds is the change's own and not the load's. Single pairs of daemons swung by ±30 %
    // between runs (BENCHMARKS.md), so each round starts a fresh daemon of each setting, in
    // alternating order (the first of a pair is not always the same setting), and the
    // slowdown comes from the rounds' paired ratios.
    let nice0 = [
        ("GONIO_WORKERS__COMPUTE_NICE", "0".to_string()),
        ("GONIO_WORKERS__COMPUTE_POLICY", "batch".to_string()),
    ];
    let rounds = b.rounds.max(1);
    let (mut news, mut refs) = (Vec::new(), Vec::new());
    for r in 0..rounds {
        let first = r == 0;
        let run = |configured: bool| {
            eprintln!(
                "round {}/{rounds}: {}",
                r + 1,
                if configured {
                    "the configured pool"
                } else {
                    "the pool at normal priority"
                }
            );
            let data = dir.join(format!(
                "data-{r}-{}",
                if configured { "new" } else { "ref" }
            ));
            let env: &[(&str, String)] = if configured { &[] } else { &nice0 };
            let f = service_phases(b, &binary, &data, &gsf, theta_l, env, first);
            let _ = std::fs::remove_dir_all(&data);
            f
        };
        let (new, reference) = if r % 2 == 0 {
            let n = run(true)?;
            (n, run(false)?)
        } else {
            let f = run(false)?;
            (run(true)?, f)
        };
        if new.times.is_empty() || reference.times.is_empty() {
            bail!(
                "round {}: no prediction finished within the {} s phase; give --seconds more time",
                r + 1,
                b.seconds
            );
        }
        news.push(new);
        refs.push(reference);
    }
    let (new, reference) = (&news[0], &refs[0]);
    let Some(idle) = new.idle.as_ref() else {
        bail!("the first round has no idle phase");
    };

    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("| quantity | idle | under compute | under compute, pool at normal priority |");
    println!("|---|---|---|---|");
    println!(
        "| setup | {cores} cores, {} clients {}{}, {} s per phase | {} lines × {} points, {} angles | same |",
        b.clients,
        match b.rate {
            Some(r) => format!("paced at {r} req/s together"),
            None => "closed loop".to_string(),
        },
        match b.client_slice_us {
            0 => String::new(),
            us => format!(", client threads at a {us} us slice"),
        },
        b.seconds,
        b.lines,
        b.points,
        theta_l.len()
    );
    let row = |name: &str, f: &dyn Fn(&Phase) -> String| {
        println!(
            "| {name} | {} | {} | {} |",
            f(idle),
            f(&new.loaded),
            f(&reference.loaded)
        );
    };
    row("requests", &|p| p.latencies.len().to_string());
    row("errors", &|p| p.errors.to_string());
    row("throughput", &|p| {
        format!("{:.0} req/s", p.latencies.len() as f64 / p.seconds)
    });
    row("p50", &|p| format!("{:.2} ms", p.q(0.5)));
    row("p99", &|p| format!("{:.2} ms", p.q(0.99)));
    row("max", &|p| format!("{:.2} ms", p.q(1.0)));
    for (k, path) in PATHS.iter().enumerate() {
        row(&format!("p99 / max of `GET {path}`"), &|p| {
            format!(
                "{:.2} / {:.2} ms",
                quantile(&p.by_path[k], 0.99),
                quantile(&p.by_path[k], 1.0)
            )
        });
    }
    for (k, hop) in HOPS.iter().enumerate() {
        row(&format!("p99 / max of the {hop}"), &|p| {
            format!(
                "{:.2} / {:.2} ms",
                quantile(&p.hops[k], 0.99),
                quantile(&p.hops[k], 1.0)
            )
        });
    }
    row("requests over 50 ms", &|p| p.over(50.0).to_string());
    println!(
        "| prediction, physics only, in-process on rayon's global pool (median of {}) | {global_s:.3} s | | |",
        b.repeat.max(1)
    );
    let (new_s, ref_s) = (median(new.times.clone()), median(reference.times.clone()));
    println!(
        "| prediction through the service (job time: store read, physics, results) | {:.3} s | {new_s:.3} s (median of {}) | {ref_s:.3} s (median of {}) |",
        new.service_idle_s,
        new.times.len(),
        reference.times.len()
    );
    let mib = |f: &ServiceFigures| {
        let (first, mid, end, peak) = f.rss_kib;
        format!(
            "{:.0} → {:.0} → {:.0} MiB over {} more, peak {:.0} MiB",
            first as f64 / 1024.0,
            mid as f64 / 1024.0,
            end as f64 / 1024.0,
            f.times.len(),
            peak as f64 / 1024.0
        )
    };
    println!(
        "| daemon resident memory: after its first prediction → the middle → the last one under load | | {} | {} |",
        mib(new),
        mib(reference)
    );

    // Every round's loaded phase together: the latency targets over all of them.
    let pooled = |figs: &[ServiceFigures]| {
        let mut all: Vec<Duration> = figs
            .iter()
            .flat_map(|f| f.loaded.latencies.iter().copied())
            .collect();
        all.sort();
        let errors: usize = figs.iter().map(|f| f.loaded.errors).sum();
        (all, errors)
    };
    let (all_new, err_new) = pooled(&news);
    let (all_ref, err_ref) = pooled(&refs);
    let over = |v: &[Duration]| v.iter().filter(|d| d.as_secs_f64() * 1e3 > 50.0).count();
    println!(
        "| all {rounds} rounds' loaded phases: requests, errors, p99, max, over 50 ms | | {}, {err_new}, {:.2} ms, {:.2} ms, {} | {}, {err_ref}, {:.2} ms, {:.2} ms, {} |",
        all_new.len(),
        quantile(&all_new, 0.99),
        quantile(&all_new, 1.0),
        over(&all_new),
        all_ref.len(),
        quantile(&all_ref, 0.99),
        quantile(&all_ref, 1.0),
        over(&all_ref)
    );
    let pairs: Vec<(f64, f64)> = news
        .iter()
        .zip(&refs)
        .map(|(n, r)| (median(n.times.clone()), median(r.times.clone())))
        .collect();
    for (k, (n, r)) in pairs.iter().enumerate() {
        println!(
            "| round {} ({}): median prediction, configured / normal priority | | {n:.3} s / {r:.3} s ({} / {}) | {:+.1} % |",
            k + 1,
            if k % 2 == 0 {
                "configured first"
            } else {
                "normal priority first"
            },
            news[k].times.len(),
            refs[k].times.len(),
            100.0 * (n / r - 1.0)
        );
    }
    let sd = paired_slowdown(&pairs);
    println!(
        "| prediction slowdown from the priority change, under the same load ({rounds} rounds, geometric mean ± se; one-sided 95 % bounds) | | {:+.1} % ± {:.1} % [{:+.1} %, {:+.1} %] | |",
        100.0 * sd.estimate,
        100.0 * sd.se,
        100.0 * sd.lower,
        100.0 * sd.upper
    );
    let latency_ok = quantile(&all_new, 0.99) < 5.0 && over(&all_new) == 0;
    let slowdown = if sd.upper <= 0.2 {
        "met"
    } else if sd.lower > 0.2 {
        "NOT met"
    } else {
        "undecided at this number of rounds"
    };
    println!(
        "| targets: p99 < 5 ms and none over 50 ms (all rounds); ≤ 20 % slower (upper bound) | | latency {}; slowdown {slowdown} | |",
        if latency_ok { "met" } else { "NOT met" },
    );
    Ok(ExitCode::SUCCESS)
}

/// The slowdown of one setting against another from paired rounds `(configured, reference)`
/// of prediction times, s: the geometric mean of the ratios, exp(mean ln(n/r)) − 1, with the
/// standard error of the mean log ratio over the rounds (mapped through exp at the estimate)
/// and one-sided 95 % bounds from Student's t with rounds − 1 degrees of freedom. Log ratios,
/// because a ratio's noise is multiplicative and a round at half the speed must weigh what a
/// round at twice it does. With one round the bounds are infinite.
pub struct Slowdown {
    pub estimate: f64,
    pub se: f64,
    pub lower: f64,
    pub upper: f64,
}

pub fn paired_slowdown(pairs: &[(f64, f64)]) -> Slowdown {
    let logs: Vec<f64> = pairs.iter().map(|(n, r)| (n / r).ln()).collect();
    let n = logs.len() as f64;
    let mean = logs.iter().sum::<f64>() / n;
    let estimate = mean.exp() - 1.0;
    if logs.len() < 2 {
        return Slowdown {
            estimate,
            se: f64::INFINITY,
            lower: -1.0,
            upper: f64::INFINITY,
        };
    }
    let var = logs.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let se_log = (var / n).sqrt();
    let t = super::validate::t95(logs.len() - 1);
    Slowdown {
        estimate,
        se: mean.exp() * se_log,
        lower: (mean - t * se_log).exp() - 1.0,
        upper: (mean + t * se_log).exp() - 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn equal_ratios_give_that_slowdown_with_no_spread() {
        let s = paired_slowdown(&[(1.1, 1.0), (2.2, 2.0), (0.55, 0.5), (3.3, 3.0)]);
        assert!((s.estimate - 0.1).abs() < 1e-12, "{}", s.estimate);
        assert!(s.se.abs() < 1e-12);
        assert!((s.lower - 0.1).abs() < 1e-12 && (s.upper - 0.1).abs() < 1e-12);
    }

    #[test]
    fn two_rounds_give_the_geometric_mean_and_t_with_one_degree_of_freedom() {
        // ln ratios 0 and 2 ln 1.1: mean ln 1.1, sample sd √2 ln 1.1, se ln 1.1; t₀.₉₅(1) = 6.3138.
        let s = paired_slowdown(&[(1.0, 1.0), (1.21, 1.0)]);
        let l = 1.1f64.ln();
        assert!((s.estimate - 0.1).abs() < 1e-12);
        assert!((s.se - 1.1 * l).abs() < 1e-12);
        assert!((s.upper - ((1.0 + 6.3138) * l).exp() + 1.0).abs() < 1e-9);
        assert!((s.lower - ((1.0 - 6.3138) * l).exp() + 1.0).abs() < 1e-9);
        let one = paired_slowdown(&[(1.2, 1.0)]);
        assert!((one.estimate - 0.2).abs() < 1e-12 && one.upper.is_infinite());
    }

    /// Rounds whose log ratios scatter normally about ln 1.15 (sd 0.2, the ±30 % swing seen):
    /// the one-sided 95 % upper bound falls below the true slowdown in 5 % of 4000 benches of
    /// 6 rounds (binomial sd 0.34 %), and the lower bound above it as often.
    #[test]
    fn the_bounds_cover_the_true_slowdown_at_their_stated_rate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
        let noise = Normal::new(0.0, 0.2).unwrap();
        let truth = 0.15f64;
        let (mut above, mut below) = (0, 0);
        let trials = 4000;
        for _ in 0..trials {
            let pairs: Vec<(f64, f64)> = (0..6)
                .map(|_| ((truth.ln_1p() + noise.sample(&mut rng)).exp(), 1.0))
                .collect();
            let s = paired_slowdown(&pairs);
            above += usize::from(s.upper < truth);
            below += usize::from(s.lower > truth);
        }
        for (name, k) in [("upper below truth", above), ("lower above truth", below)] {
            let rate = k as f64 / trials as f64;
            assert!((rate - 0.05).abs() < 0.0125, "{name}: {rate}");
        }
    }
}

//! `gonio bench soak`: an overnight sweep in minutes. Does the daemon stay flat in memory and
//! file descriptors over thousands of points, with clients polling and the event stream open,
//! and is every point stored once?
//!
//! Flow: start the real daemon as a child process (`gonio serve --sim`, this binary, a
//! temporary data dir, a free port, the stage at `--time-scale` times its real speed), create
//! a sample and one sweep of `--points` explicit angles with no settling; while it runs,
//! `--clients` tasks poll the sweep, the job list and the instrument status, and one task
//! holds `GET /api/v1/events` open and counts the `sweep_point` events. The daemon's resident
//! memory (VmRSS) and open descriptors (`/proc/<pid>/fd`) are sampled every `--sample-s`
//! seconds from `/proc/<pid>`. At the end every step index must be stored exactly once. Prints
//! a Markdown table for BENCHMARKS.md; exits 1 when a point is missing or doubled.

use super::client::Conn;
use super::load::Daemon;
use anyhow::{Context, bail};
use clap::Args;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[derive(Debug, Args)]
pub struct SoakBench {
    /// Points of the sweep.
    #[arg(long, default_value_t = 3000)]
    pub points: usize,
    /// Simulated seconds per wall second of the emulated stage.
    #[arg(long, default_value_t = 1000.0)]
    pub time_scale: f64,
    /// Client tasks polling the status endpoints.
    #[arg(long, default_value_t = 2)]
    pub clients: usize,
    /// Pause between one client's polls, ms.
    #[arg(long, default_value_t = 50)]
    pub poll_ms: u64,
    /// Seconds between samples of the daemon's memory and descriptors.
    #[arg(long, default_value_t = 5.0)]
    pub sample_s: f64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3600.0)]
    pub limit_s: f64,
    /// The gonio binary to run as the daemon (default: this one).
    #[arg(long)]
    pub binary: Option<PathBuf>,
}

const KEY: &str = "bench-soak-key-7a6b5c4d";

fn spawn(binary: &Path, data_dir: &Path, time_scale: f64) -> anyhow::Result<Daemon> {
    let env = [("GONIO_SIM__TIME_SCALE", time_scale.to_string())];
    super::load::spawn_daemon(binary, data_dir, KEY, &env)
}

/// Resident memory (KiB) and open descriptors of process `pid`, from `/proc`.
#[derive(Debug, Clone, Copy)]
struct Usage {
    at_s: f64,
    rss_kib: u64,
    fds: usize,
    points: i64,
}

fn usage(pid: u32, at_s: f64, points: i64) -> anyhow::Result<Usage> {
    let rss_kib = super::load::proc_status_kib(pid, "VmRSS")?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .with_context(|| format!("listing /proc/{pid}/fd"))?
        .count();
    Ok(Usage {
        at_s,
        rss_kib,
        fds,
        points,
    })
}

/// Holds the event stream open and counts `sweep_point` events until `stop`.
async fn follow_events(
    addr: SocketAddr,
    points: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<u64> {
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(
        format!(
            "GET /api/v1/events HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {KEY}\r\nAccept: text/event-stream\r\n\r\n"
        )
        .as_bytes(),
    )
    .await?;
    let mut buf = vec![0u8; 64 * 1024];
    let mut carry = String::new();
    let mut lagged = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let n = match tokio::time::timeout(Duration::from_millis(500), s.read(&mut buf)).await {
            Err(_) => continue,
            Ok(r) => r?,
        };
        if n == 0 {
            bail!("the event stream ended");
        }
        carry.push_str(&String::from_utf8_lossy(&buf[..n]));
        // Count complete lines only; keep the tail for the next read.
        let cut = carry.rfind('\n').map_or(0, |i| i + 1);
        for line in carry[..cut].lines() {
            if line.starts_with("event: sweep_point") {
                points.fetch_add(1, Ordering::Relaxed);
            } else if line.starts_with("event: lagged") {
                lagged += 1;
            }
        }
        carry.drain(..cut);
    }
    Ok(lagged)
}

pub fn run(b: SoakBench) -> anyhow::Result<ExitCode> {
    if !(1..=9001).contains(&b.points) {
        bail!(
            "--points: {} is outside [1, 9001] (distinct angles at least 0.01° apart over −80° … 10°)",
            b.points
        );
    }
    let dir = std::env::temp_dir().join(format!("gonio-bench-soak-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let result = run_in(&b, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_in(b: &SoakBench, dir: &Path) -> anyhow::Result<ExitCode> {
    let binary = match &b.binary {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("locating this binary")?,
    };
    let daemon = spawn(&binary, &dir.join("data"), b.time_scale)?;
    let (addr, pid) = (daemon.addr, daemon.child.id());
    eprintln!("daemon pid {pid} on {addr}");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    // The angles: evenly over −80° … 10° (clear of the blocked range) on a 0.001° grid. A
    // sweep's steps are its distinct angles in order (the plan sorts them and merges repeats),
    // so every point needs an angle of its own; at most 9001 keeps them ≥ 0.01° apart. The
    // stage moves at every step.
    let n = b.points;
    let angles: Vec<f64> = (0..n)
        .map(|i| {
            let f = if n == 1 {
                0.0
            } else {
                i as f64 / (n - 1) as f64
            };
            ((-80.0 + 90.0 * f) * 1000.0).round() / 1000.0
        })
        .collect();
    let out = rt.block_on(async {
        let mut conn = Conn::new(addr, KEY);
        let v = conn
            .post_json(
                "/api/v1/samples",
                &serde_json::json!({"name": "bench soak", "material": "Al"}),
            )
            .await?
            .json()?;
        let sample = v["id"].as_i64().with_context(|| format!("sample: {v}"))?;
        let stop = Arc::new(AtomicBool::new(false));
        let seen = Arc::new(AtomicU64::new(0));
        let events = tokio::spawn(follow_events(addr, seen.clone(), stop.clone()));
        let r = conn
            .post_json(
                "/api/v1/sweeps",
                &serde_json::json!({"sample_id": sample,
                    "plan": {"theta_l_deg": angles, "settle_s": 0.0}}),
            )
            .await?;
        let v = r.json()?;
        if r.status != 202 && r.status != 201 {
            bail!("POST /api/v1/sweeps: HTTP {}: {v}", r.status);
        }
        let sweep = v["sweep"]["id"].as_i64().context("sweep id")?;
        let polls = Arc::new(AtomicU64::new(0));
        let poll_errors = Arc::new(AtomicU64::new(0));
        let mut clients = Vec::new();
        for c in 0..b.clients {
            let (stop, polls, errors) = (stop.clone(), polls.clone(), poll_errors.clone());
            let pause = Duration::from_millis(b.poll_ms);
            clients.push(tokio::spawn(async move {
                let mut conn = Conn::new(addr, KEY);
                let paths = [
                    format!("/api/v1/sweeps/{sweep}"),
                    "/api/v1/jobs?limit=20".to_string(),
                    "/api/v1/instrument".to_string(),
                ];
                let mut i = c;
                while !stop.load(Ordering::Relaxed) {
                    match conn.get(&paths[i % paths.len()]).await {
                        Ok(r) if r.status == 200 => polls.fetch_add(1, Ordering::Relaxed),
                        _ => errors.fetch_add(1, Ordering::Relaxed),
                    };
                    i += 1;
                    tokio::time::sleep(pause).await;
                }
            }));
        }
        let t0 = Instant::now();
        let mut samples = vec![usage(pid, 0.0, 0)?];
        let mut next_sample = Duration::from_secs_f64(b.sample_s);
        let final_state = loop {
            tokio::time::sleep(Duration::from_millis(250)).await;
            let v = conn.get(&format!("/api/v1/sweeps/{sweep}")).await?.json()?;
            let stored = v["points_stored"].as_i64().unwrap_or(0);
            if t0.elapsed() >= next_sample {
                samples.push(usage(pid, t0.elapsed().as_secs_f64(), stored)?);
                next_sample += Duration::from_secs_f64(b.sample_s);
            }
            let state = v["state"].as_str().unwrap_or("").to_string();
            if !["queued", "running"].contains(&state.as_str()) {
                samples.push(usage(pid, t0.elapsed().as_secs_f64(), stored)?);
                break state;
            }
            if t0.elapsed().as_secs_f64() > b.limit_s {
                bail!("the sweep did not end within {} s: {v}", b.limit_s);
            }
        };
        let wall_s = t0.elapsed().as_secs_f64();
        // Let the last events arrive before closing the stream.
        tokio::time::sleep(Duration::from_millis(500)).await;
        stop.store(true, Ordering::Relaxed);
        for c in clients {
            c.await?;
        }
        let lagged = events.await??;
        // Every step index once: the stored points, paged.
        let mut steps = Vec::with_capacity(angles.len());
        let mut after: Option<i64> = None;
        loop {
            let q = after.map_or(String::new(), |a| format!("&after={a}"));
            let page = conn
                .get(&format!("/api/v1/sweeps/{sweep}/points?limit=5000{q}"))
                .await?
                .json()?;
            for p in page["items"].as_array().context("points page")? {
                steps.push(p["step_index"].as_i64().context("step_index")?);
            }
            match page["next_after"].as_i64() {
                Some(a) => after = Some(a),
                None => break,
            }
        }
        anyhow::Ok((
            final_state,
            wall_s,
            samples,
            steps,
            seen.load(Ordering::Relaxed),
            lagged,
            polls.load(Ordering::Relaxed),
            poll_errors.load(Ordering::Relaxed),
        ))
    });
    drop(daemon);
    let (state, wall_s, samples, steps, events, lagged, polls, poll_errors) = out?;
    let expected: Vec<i64> = (0..angles.len() as i64).collect();
    let once = steps == expected;
    let first = samples[0];
    let last = *samples.last().expect("at least two samples");
    let peak_rss = samples.iter().map(|s| s.rss_kib).max().unwrap_or(0);
    let (min_fds, max_fds) = samples.iter().fold((usize::MAX, 0), |(lo, hi), s| {
        (lo.min(s.fds), hi.max(s.fds))
    });
    // The warm state: the first sample after a tenth of the points (caches, pools and the
    // bracket policy settled), against the last.
    let warm = samples
        .iter()
        .find(|s| s.points as usize >= angles.len() / 10)
        .copied()
        .unwrap_or(first);
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("| quantity | value |");
    println!("|---|---|");
    println!(
        "| setup | {cores} cores, {} points, time scale {}, {} polling clients every {} ms, event stream open |",
        angles.len(),
        b.time_scale,
        b.clients,
        b.poll_ms
    );
    println!(
        "| sweep | {state} in {wall_s:.0} s ({:.1} points/s) |",
        steps.len() as f64 / wall_s
    );
    println!(
        "| points stored | {} of {}; every step once: {} |",
        steps.len(),
        angles.len(),
        if once { "yes" } else { "NO" }
    );
    println!("| sweep_point events seen | {events} (lagged notices: {lagged}) |");
    println!("| status polls | {polls} answered, {poll_errors} failed |");
    println!(
        "| RSS start / warm (≥ 10 % of points) / end / peak | {:.1} / {:.1} / {:.1} / {:.1} MiB |",
        first.rss_kib as f64 / 1024.0,
        warm.rss_kib as f64 / 1024.0,
        last.rss_kib as f64 / 1024.0,
        peak_rss as f64 / 1024.0
    );
    println!(
        "| open fds start / warm / end (min–max over {} samples) | {} / {} / {} ({min_fds}–{max_fds}) |",
        samples.len(),
        first.fds,
        warm.fds,
        last.fds
    );
    eprintln!("samples (s, points, RSS KiB, fds):");
    for s in &samples {
        eprintln!(
            "  {:7.1} {:6} {:8} {:4}",
            s.at_s, s.points, s.rss_kib, s.fds
        );
    }
    Ok(if once && state == "completed" {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

//! `gonio worker`: a compute worker on any host that reaches the shared PostgreSQL database.
//! It runs compute-lane jobs only (predictions), `--slots` at a time (default
//! `workers.compute`), holding each under a lease it renews every `workers.heartbeat_s`, and
//! reaps the leases of workers that died. The instrument lane stays with the `gonio serve` that
//! owns the devices. Stops gracefully on SIGINT or SIGTERM (running predictions are
//! interrupted at a safe point and queued again); exits non-zero when the database stays
//! unreachable for `database.connect_attempts` heartbeats in a row.

use crate::config::Config;
use crate::service::runtime;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// Configuration file (TOML); keys missing from it keep the defaults of config/default.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The shared database, postgres://user@host/db (default: database_url of the
    /// configuration; GONIO_DATABASE_URL works too).
    #[arg(long, value_name = "URL")]
    pub database_url: Option<String>,
    /// Compute jobs run at once (default: workers.compute).
    #[arg(long, value_name = "N")]
    pub slots: Option<usize>,
    /// Threads of the compute pool (default: workers.compute_threads; 0 = one per core).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

pub fn load_config(args: &WorkerArgs) -> anyhow::Result<Config> {
    let (mut cfg, ignored) = Config::load(args.config.as_deref(), std::env::vars())?;
    for name in ignored {
        tracing::warn!(variable = %name, "environment variable names no configuration key; ignored");
    }
    if let Some(u) = &args.database_url {
        cfg.database_url = u.clone();
    }
    if let Some(n) = args.slots {
        anyhow::ensure!(n > 0, "--slots must be at least 1");
        cfg.workers.compute = n;
    }
    if let Some(t) = args.threads {
        cfg.workers.compute_threads = t;
    }
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(args: WorkerArgs) -> anyhow::Result<ExitCode> {
    let cfg = load_config(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        let slots = cfg.workers.compute;
        let mut w = runtime::start_worker(cfg)
            .await
            .context("cannot start the worker")?;
        // stdout, so scripts (and the tests) can read who this is.
        println!("gonio worker {} running {slots} compute slot(s)", w.id());
        let failed = tokio::select! {
            r = super::serve::wait_for_signal() => { r?; None }
            why = w.database_lost() => Some(why),
        };
        let service = w.stop().await;
        service.close().await;
        match failed {
            None => Ok(ExitCode::SUCCESS),
            Some(why) => {
                eprintln!("gonio worker: {why}");
                Ok(ExitCode::FAILURE)
            }
        }
    })
}

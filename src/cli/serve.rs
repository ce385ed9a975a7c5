//! `gonio serve`: the service. Loads `config/default.toml` defaults, then `--config FILE`, then
//! `GONIO_*` environment variables, then these flags; starts the store, queue, workers,
//! instruments and HTTP API; stops gracefully on SIGINT or SIGTERM.

use crate::api::server;
use crate::config::{CameraBackendKind, Config};
use anyhow::Context;
use clap::Args;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Configuration file (TOML); keys missing from it keep the defaults of config/default.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run on the emulated motor (PTY) and the simulated camera, whatever the config says.
    #[arg(long)]
    pub sim: bool,
    /// Address to listen on, e.g. 127.0.0.1:8620 (port 0: any free port).
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Directory for the database and stored files.
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
}

/// The configuration these arguments and the environment give.
pub fn load_config(args: &ServeArgs) -> anyhow::Result<Config> {
    let (mut cfg, ignored) = Config::load(args.config.as_deref(), std::env::vars())?;
    for name in ignored {
        tracing::warn!(variable = %name, "environment variable names no configuration key; ignored");
    }
    if args.sim {
        cfg.motor.port = "sim".into();
        cfg.camera.backend = CameraBackendKind::Sim;
    }
    if let Some(l) = args.listen {
        cfg.listen = l;
    }
    if let Some(d) = &args.data_dir {
        cfg.data_dir = d.clone();
    }
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(args: ServeArgs) -> anyhow::Result<ExitCode> {
    let cfg = load_config(&args)?;
    let kept = crate::service::compute::keep_freed_memory();
    let slice_us = cfg.workers.http_slice_us;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        // Every runtime thread (the HTTP workers and the blocking pool) asks for a short
        // scheduler slice, so a request that wakes one preempts a compute thread at once.
        .on_thread_start(move || crate::service::compute::request_slice(slice_us))
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(async move {
        if kept {
            tracing::debug!("allocator: freed memory kept for reuse (service::compute::keep_freed_memory)");
        }
        let data_dir = cfg.data_dir.clone();
        let simulated = cfg.motor.is_sim();
        let srv = server::start(cfg)
            .await
            .context("cannot start the service")?;
        // stdout, so scripts (and the crash test) can read where to connect.
        println!("gonio listening on http://{}", srv.addr);
        println!("API docs: http://{}/api/docs", srv.addr);
        // The key itself never goes to stdout (under systemd: the journal), only its file.
        if srv.key_generated {
            println!(
                "API key: generated, in {} (mode 0600; read it from there)",
                data_dir.join(server::KEY_FILE).display()
            );
        }
        if simulated {
            println!("instruments: emulated motor on a pseudo-terminal, simulated camera");
        }
        let notifier = super::notify::Notifier::from_env()
            .context("NOTIFY_SOCKET is set but unusable")?
            .map(std::sync::Arc::new);
        let mut watchdog = None;
        if let Some(n) = &notifier {
            n.notify("READY=1").context("cannot notify the service manager")?;
            if let Some(every) = super::notify::watchdog_from_env() {
                let (n, store) = (n.clone(), srv.state.service.store().clone());
                watchdog = Some(tokio::spawn(async move {
                    let mut tick = tokio::time::interval(every);
                    loop {
                        tick.tick().await;
                        match tokio::time::timeout(every, store.ping()).await {
                            Ok(Ok(())) => {
                                if let Err(e) = n.notify("WATCHDOG=1") {
                                    tracing::warn!(error = %e, "watchdog ping failed");
                                }
                            }
                            Ok(Err(e)) => tracing::error!(error = %e, "watchdog: database does not answer; not pinging"),
                            Err(_) => tracing::error!("watchdog: database check timed out; not pinging"),
                        }
                    }
                }));
            }
        }
        wait_for_signal().await?;
        if let Some(n) = &notifier {
            let _ = n.notify("STOPPING=1");
        }
        if let Some(w) = watchdog {
            w.abort();
        }
        srv.shutdown().await;
        Ok(ExitCode::SUCCESS)
    })
}

pub(crate) async fn wait_for_signal() -> anyhow::Result<()> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).context("cannot listen for SIGTERM")?;
    tokio::select! {
        r = tokio::signal::ctrl_c() => r.context("cannot listen for SIGINT")?,
        _ = term.recv() => {}
    }
    tracing::info!("signal received");
    Ok(())
}

//! `gonio motor` (bench commands at the instrument) and `gonio emulate-motor`.
//!
//! `gonio motor` exits 0 only when the controller confirmed the action (HW_GET_INFO for
//! identify, MOVE_HOMED for home, MOVE_COMPLETED at the target for move, MOVE_STOPPED for stop,
//! a status frame for status); any failure is printed and gives a non-zero exit code.
//! `gonio motor list` needs no port: it lists the machine's serial ports with their USB ids and
//! marks the TDC001s ([`crate::instrument::motor::ports`]).

use crate::instrument::motor::emulator::{Emulator, EmulatorConfig};
use crate::instrument::motor::{MotorConfig, MotorHandle, MotorStatus, ports};
use anyhow::Context;
use clap::{Args, Subcommand};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Debug, Args)]
pub struct MotorArgs {
    /// Serial port of the TDC001 (e.g. /dev/ttyUSB0, or the path `gonio emulate-motor` printed;
    /// `gonio motor list` shows the candidates). Needed by every action but `list`.
    #[arg(long, env = "GONIO_MOTOR_PORT")]
    pub port: Option<String>,
    /// Encoder counts per degree of the stage (CR1-Z7: 1638.4; see the bench check in the docs).
    #[arg(long)]
    pub counts_per_degree: Option<f64>,
    /// Cruise velocity, deg/s.
    #[arg(long)]
    pub velocity: Option<f64>,
    /// Acceleration, deg/s².
    #[arg(long)]
    pub acceleration: Option<f64>,
    /// Lower soft limit for `move`, degrees.
    #[arg(long, allow_negative_numbers = true)]
    pub soft_min: Option<f64>,
    /// Upper soft limit for `move`, degrees (e.g. 370 to check one full turn).
    #[arg(long, allow_negative_numbers = true)]
    pub soft_max: Option<f64>,
    /// Allow `move` before the stage has been homed.
    #[arg(long)]
    pub allow_unhomed: bool,
    /// Print the result as JSON instead of text.
    #[arg(long)]
    pub json: bool,
    #[command(subcommand)]
    pub action: MotorAction,
}

#[derive(Debug, Subcommand)]
pub enum MotorAction {
    /// Serial ports of this machine with USB vendor/product ids and serial numbers; the
    /// TDC001 (0403:faf0) is marked and listed first.
    List,
    /// Serial number, model and firmware of the controller.
    Identify,
    /// Home the stage (returns when the controller reports MOVE_HOMED).
    Home,
    /// Move to an absolute angle in degrees (returns on MOVE_COMPLETED).
    Move {
        #[arg(allow_negative_numbers = true)]
        deg: f64,
    },
    /// Position and status bits.
    Status,
    /// Profiled stop.
    Stop,
}

#[derive(Debug, Args)]
pub struct EmulateMotorArgs {
    /// Simulated seconds per wall second for motion.
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Counts per degree of the emulated stage.
    #[arg(long, default_value_t = 1638.4)]
    pub counts_per_degree: f64,
    /// Milliseconds between status updates.
    #[arg(long, default_value_t = 100)]
    pub status_interval_ms: u64,
    /// Physical angle above the home switch at power-up, degrees.
    #[arg(long, default_value_t = 37.0, allow_negative_numbers = true)]
    pub start_angle: f64,
    /// Publish the PTY under this path (a symlink) instead of a temporary one.
    #[arg(long)]
    pub link: Option<PathBuf>,
    /// Answer with source address 0x00 instead of 0x50, as some real units do.
    #[arg(long)]
    pub source_zero: bool,
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

fn describe(s: &MotorStatus) -> String {
    format!(
        "position {:.4} deg ({} counts), {}, {}, status 0x{:08x}",
        s.position_deg,
        s.position_counts,
        if s.homed { "homed" } else { "not homed" },
        if s.moving { "moving" } else { "at rest" },
        s.flags
    )
}

/// `gonio motor list`: one line per port, or a JSON array with `--json`.
fn list(json: bool) -> anyhow::Result<ExitCode> {
    let found = ports::list()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&found)?);
    } else if found.is_empty() {
        println!("no serial ports found (is the TDC001 plugged in and powered?)");
    } else {
        for p in &found {
            println!("{}", p.describe());
        }
        if !found.iter().any(|p| p.tdc001) {
            println!(
                "no TDC001 among them (looking for USB id {:04x}:{:04x})",
                ports::TDC001_VID,
                ports::TDC001_PID
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run(args: MotorArgs) -> anyhow::Result<ExitCode> {
    if let MotorAction::List = args.action {
        return list(args.json);
    }
    let port = args.port.clone().context(
        "--port (or GONIO_MOTOR_PORT) is required; `gonio motor list` shows the serial ports",
    )?;
    let mut cfg = MotorConfig::default();
    if let Some(c) = args.counts_per_degree {
        cfg.counts_per_degree = c;
    }
    if let Some(v) = args.velocity {
        cfg.velocity_deg_s = v;
    }
    if let Some(a) = args.acceleration {
        cfg.acceleration_deg_s2 = a;
    }
    if let Some(lo) = args.soft_min {
        cfg.soft_limits_deg.0 = lo;
    }
    if let Some(hi) = args.soft_max {
        cfg.soft_limits_deg.1 = hi;
    }
    cfg.require_homed = !args.allow_unhomed;
    let json = args.json;
    runtime()?.block_on(async move {
        let motor = MotorHandle::connect(&port, cfg)
            .await
            .with_context(|| format!("connecting to the controller on {port}"))?;
        let show = |what: &str, r: Result<MotorStatus, _>| -> anyhow::Result<String> {
            let status = r.with_context(|| what.to_string())?;
            Ok(if json {
                serde_json::to_string(&status)?
            } else {
                describe(&status)
            })
        };
        let out = match args.action {
            MotorAction::List => unreachable!("handled before connecting"),
            MotorAction::Identify => {
                let info = motor.identify().await.context("identify")?;
                if json {
                    serde_json::to_string(&info)?
                } else {
                    format!(
                        "{} serial {} firmware {} (hardware {}, {} channel(s)): {}",
                        info.model,
                        info.serial,
                        info.firmware,
                        info.hw_version,
                        info.channels,
                        info.notes
                    )
                }
            }
            MotorAction::Home => show("home", motor.home().await)?,
            MotorAction::Move { deg } => {
                show(&format!("move to {deg}°"), motor.move_to(deg).await)?
            }
            MotorAction::Status => show("status", motor.status().await)?,
            MotorAction::Stop => show("stop", motor.stop().await)?,
        };
        println!("{out}");
        Ok(ExitCode::SUCCESS)
    })
}

pub fn run_emulator(args: EmulateMotorArgs) -> anyhow::Result<ExitCode> {
    let cfg = EmulatorConfig {
        time_scale: args.time_scale,
        counts_per_degree: args.counts_per_degree,
        status_interval: Duration::from_millis(args.status_interval_ms.max(1)),
        start_angle_deg: args.start_angle,
        link_path: args.link,
        source_address: if args.source_zero { 0x00 } else { 0x50 },
        ..EmulatorConfig::default()
    };
    let emulator = Emulator::spawn(cfg).context("starting the TDC001 emulator")?;
    println!("{}", emulator.pty_path().display());
    std::io::stdout().flush()?;
    eprintln!("TDC001 emulator running; Ctrl-C to stop");
    runtime()?
        .block_on(tokio::signal::ctrl_c())
        .context("waiting for Ctrl-C")?;
    drop(emulator);
    Ok(ExitCode::SUCCESS)
}

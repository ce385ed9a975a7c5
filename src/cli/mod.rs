//! Command-line front end: one module per subcommand, each with its clap `Args` and a `run`
//! returning the process exit code. `src/main.rs` only parses and dispatches. This is the one
//! library module that uses `anyhow`: it is the binary's edge.

pub mod backup;
pub mod bench;
pub mod brdf;
pub mod formats;
pub mod hdr;
pub mod inspect;
pub mod kirchhoff2d;
pub mod motor;
pub mod notify;
pub mod predict;
pub mod serve;
pub mod store_copy;
pub mod synth;
pub mod worker;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(
    name = "gonio",
    version,
    about = "Reflectance lab: AFM-based reflectance prediction and gonioreflectometer control"
)]
pub struct Cli {
    /// Log as JSON lines instead of human-readable text.
    #[arg(long, global = true)]
    pub log_json: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Predict in-plane reflectance from AFM profile files (MACF route).
    Predict(predict::PredictArgs),
    /// The full BRDF for any light and view directions, per wavelength or RGB, as CSV and .npy.
    Brdf(brdf::BrdfArgs),
    /// Show the detected format and the channels of an AFM file.
    Inspect(inspect::InspectArgs),
    /// List the AFM and profilometer file formats gonio reads.
    Formats(formats::FormatsArgs),
    /// Bench commands for the TDC001 rotation stage: identify, home, move, status, stop.
    Motor(motor::MotorArgs),
    /// Run the TDC001 emulator on a pseudo-terminal and print its path.
    EmulateMotor(motor::EmulateMotorArgs),
    /// Combine raw frames (NEF or DNG) at several exposures into a flux over a region of interest.
    Hdr(hdr::HdrArgs),
    /// Run the service: job queue, instruments, HTTP API.
    Serve(serve::ServeArgs),
    /// Run prediction jobs from a shared PostgreSQL queue (a compute host beside gonio serve).
    Worker(worker::WorkerArgs),
    /// Benchmarks whose numbers go into BENCHMARKS.md.
    Bench(bench::BenchArgs),
    /// In-plane reflectance straight from 2D height maps (Stam's formula, thesis Eq. 3.28).
    Kirchhoff2d(kirchhoff2d::Kirchhoff2dArgs),
    /// Write a consistent copy of the database (safe while the service runs).
    Backup(backup::BackupArgs),
    /// Store maintenance: `gonio store copy` moves a SQLite store onto PostgreSQL.
    Store(store_copy::StoreArgs),
    /// Synthetic height maps (random surfaces, flake paint) and simulated AFM scans, as .gsf.
    Synth(synth::SynthArgs),
}

/// Runs one parsed command line; errors are printed to stderr and give exit code 2.
pub fn run(cli: Cli) -> ExitCode {
    let result = match cli.command {
        Command::Predict(a) => predict::run(a),
        Command::Brdf(a) => brdf::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Formats(a) => formats::run(a),
        Command::Motor(a) => motor::run(a),
        Command::EmulateMotor(a) => motor::run_emulator(a),
        Command::Hdr(a) => hdr::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Worker(a) => worker::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Backup(a) => backup::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Store(a) => store_copy::run(a),
        Command::Kirchhoff2d(a) => kirchhoff2d::run(a),
    };
    result.unwrap_or_else(|e| {
        eprintln!("error: {e:#}");
        ExitCode::from(2)
    })
}

//! `gonio motor` (bench commands at the instrument) and `gonio emulate-motor`.

use clap::Args;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct MotorArgs {}

#[derive(Debug, Args)]
pub struct EmulateMotorArgs {}

pub fn run(_args: MotorArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`gonio motor` is not built yet")
}

pub fn run_emulator(_args: EmulateMotorArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`gonio emulate-motor` is not built yet")
}

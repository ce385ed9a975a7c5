//! `gonio predict`.

use clap::Args;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct PredictArgs {}

pub fn run(_args: PredictArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`gonio predict` is not built yet")
}

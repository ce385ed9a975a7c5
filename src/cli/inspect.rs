//! `gonio inspect`.

use clap::Args;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct InspectArgs {}

pub fn run(_args: InspectArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`gonio inspect` is not built yet")
}

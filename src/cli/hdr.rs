//! `gonio hdr`.

use clap::Args;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct HdrArgs {}

pub fn run(_args: HdrArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`gonio hdr` is not built yet")
}

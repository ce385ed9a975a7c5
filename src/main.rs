//! Thin binary: parse the command line, set up logging, hand over to the library.

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = gonio::cli::Cli::parse();
    init_tracing(cli.log_json);
    gonio::cli::run(cli)
}

/// Logs go to stderr so that command output on stdout (CSV, JSON) stays clean.
fn init_tracing(json: bool) {
    use tracing_subscriber::{EnvFilter, fmt};
    let filter = EnvFilter::try_from_env("GONIO_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

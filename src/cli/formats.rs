//! `gonio formats [--json]`: every file format `afm` reads, with its extensions, what in the
//! content identifies it, and the independent reader its values were checked against. The
//! list is [`Format::ALL`] and [`Format::info`], so it cannot drift from the readers.

use crate::afm::Format;
use clap::Args;
use std::io::Write;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct FormatsArgs {
    /// Print a JSON array instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: FormatsArgs) -> anyhow::Result<ExitCode> {
    let mut out = std::io::stdout().lock();
    match write_list(args.json, &mut out).and_then(|()| out.flush()) {
        // A closed pipe (`gonio formats | head`) is the reader's choice, not an error.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(ExitCode::SUCCESS),
        other => {
            other?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The table (or with `json` the JSON array) of readable formats.
pub fn write_list(json: bool, w: &mut impl Write) -> std::io::Result<()> {
    let infos: Vec<_> = Format::ALL.iter().map(|f| f.info()).collect();
    if json {
        let doc = serde_json::to_string_pretty(&infos).map_err(std::io::Error::other)?;
        return writeln!(w, "{doc}");
    }
    for i in &infos {
        let ext: Vec<String> = i.extensions.iter().map(|e| format!(".{e}")).collect();
        writeln!(w, "{}  ({})", i.name, ext.join(" "))?;
        writeln!(w, "    detected by: {}", i.detection)?;
        writeln!(w, "    checked against: {}", i.checked_against)?;
    }
    writeln!(
        w,
        "The format is detected from the content; the extension only breaks ties."
    )
}

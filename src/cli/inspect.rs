//! `gonio inspect FILE... [--json]`: for each file, the detected format and, per channel, its
//! name, unit, grid, physical size, statistics and count of missing (NaN) points, plus which
//! channel `predict` and uploads take as heights by default and why, and the scan angle the
//! file records (the azimuth `predict` and uploads take when none is given). Where the
//! independent readers of a format would scale this file differently (an Olympus LEXT
//! calibration Gwyddion ignores), the table says so in a `note:` line, and with `--json` it is
//! a warning on stderr. `gonio formats` lists the formats this reads.
//!
//! Figures are in the channel's own unit: for a height channel the physical size is given in
//! the height unit too (as SurfaceTopography reports it); for other channels (phase, volts)
//! in the lateral unit, and `unit` is then the pair `[lateral unit, value unit]`.

use crate::afm::{self, Channel, ChannelSelector, units};
use anyhow::Context;
use clap::Args;
use serde_json::{Value, json};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// AFM or profilometer files (any format `gonio formats` lists).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Print one JSON object per file (an array for several files) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Say which channel would be used as heights when selected by this name or index.
    #[arg(long)]
    pub channel: Option<String>,
}

/// `(unit as printed, physical size x, y)` in the channel's own unit.
fn sizes(c: &Channel) -> (Value, f64, f64) {
    match units::length_factor(&c.xy_unit, &c.unit) {
        Some(f) => (json!(c.unit), c.size_x * f, c.size_y * f),
        None => {
            let z = if c.unit.is_empty() {
                Value::Null
            } else {
                json!(c.unit)
            };
            (json!([c.xy_unit, z]), c.size_x, c.size_y)
        }
    }
}

/// The `--json` document: exactly `format`, `channels` and `scan_angle_deg` (degrees, null
/// when the file records none); `missing` counts NaN points.
pub fn to_json(scan: &afm::Scan) -> Value {
    let channels: Vec<Value> = scan
        .channels
        .iter()
        .map(|c| {
            let s = c.stats();
            let (unit, x, y) = sizes(c);
            json!({
                "name": c.name, "unit": unit, "nb_grid_pts": [c.nx, c.ny], "physical_sizes": [x, y],
                "mean": s.mean, "rms": s.rms, "min": s.min, "max": s.max, "missing": s.non_finite,
            })
        })
        .collect();
    json!({
        "format": scan.format.to_string(),
        "channels": channels,
        "scan_angle_deg": scan.scan_angle_deg,
    })
}

/// A selector from the command line: a number is an index, anything else a name.
pub fn parse_selector(s: &str) -> ChannelSelector {
    match s.trim().parse::<usize>() {
        Ok(i) => ChannelSelector::Index(i),
        Err(_) => ChannelSelector::Name(s.trim().to_string()),
    }
}

/// Ten significant digits without trailing zeros (20.07843137, not 20.078431372549020).
fn sig(v: f64) -> String {
    let s = format!(
        "{:.*}",
        (9 - v.abs().log10().floor().clamp(-300.0, 9.0) as i32).max(0) as usize,
        v
    );
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

pub fn run(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let selector = args.channel.as_deref().map(parse_selector);
    let mut out = std::io::stdout().lock();
    let mut failed = false;
    let mut docs = Vec::new();
    let mut result = Ok(());
    for (k, path) in args.files.iter().enumerate() {
        // One unreadable file does not hide what the others hold.
        let scan = match afm::open(path) {
            Ok(scan) => scan,
            Err(e) => {
                eprintln!("error: {e}");
                failed = true;
                continue;
            }
        };
        let note = std::fs::read(path)
            .ok()
            .and_then(|b| afm::scale_note(scan.format, &b));
        if args.json {
            if let Some(n) = &note {
                eprintln!("warning: {}: {n}", scan.file);
            }
            docs.push(to_json(&scan));
            continue;
        }
        if k > 0 {
            result = writeln!(out);
        }
        result = result.and_then(|()| write_report(&scan, false, selector.as_ref(), &mut out));
        if let Some(n) = &note {
            result = result.and_then(|()| writeln!(out, "note: {n}"));
        }
        if result.is_err() {
            break;
        }
    }
    if args.json && result.is_ok() && !(docs.is_empty() && failed) {
        let doc = match <[Value; 1]>::try_from(docs) {
            Ok([one]) if args.files.len() == 1 => one,
            Ok([one]) => Value::Array(vec![one]),
            Err(all) => Value::Array(all),
        };
        result = serde_json::to_string_pretty(&doc)
            .map_err(std::io::Error::other)
            .and_then(|d| writeln!(out, "{d}"));
    }
    match result.and_then(|()| out.flush()) {
        // A closed pipe (`gonio inspect f | head`) is the reader's choice, not an error.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
        other => other.context("writing to stdout")?,
    }
    Ok(if failed {
        ExitCode::from(2)
    } else {
        ExitCode::SUCCESS
    })
}

/// The table (or with `json` the JSON document) for `scan`.
pub fn write_report(
    scan: &afm::Scan,
    json: bool,
    selector: Option<&ChannelSelector>,
    w: &mut impl Write,
) -> std::io::Result<()> {
    if json {
        let doc = serde_json::to_string_pretty(&to_json(scan)).map_err(std::io::Error::other)?;
        return writeln!(w, "{doc}");
    }
    writeln!(w, "{}: {}", scan.file, scan.format)?;
    for (k, c) in scan.channels.iter().enumerate() {
        let s = c.stats();
        // Lateral sizes read best in micrometres whenever they are lengths.
        let (sx, sy, su) = match units::length_factor(&c.xy_unit, "um") {
            Some(f) => (c.size_x * f, c.size_y * f, "\u{b5}m"),
            None => (c.size_x, c.size_y, c.xy_unit.as_str()),
        };
        let unit = if c.unit.is_empty() {
            "(no unit)"
        } else {
            c.unit.as_str()
        };
        let non_finite = if s.non_finite > 0 {
            format!("  ({} missing points)", s.non_finite)
        } else {
            String::new()
        };
        writeln!(
            w,
            "  {k}: {:<28} {:>4}  {} x {} points  {} x {} {su}  mean {:.6e}  rms {:.6e}  min {:.6e}  max {:.6e}{non_finite}",
            c.name,
            unit,
            c.nx,
            c.ny,
            sig(sx),
            sig(sy),
            s.mean,
            s.rms,
            s.min,
            s.max,
        )?;
    }
    match scan.choose_height_channel(selector) {
        Ok(choice) => writeln!(w, "heights: {choice}")?,
        Err(e) => writeln!(w, "heights: none ({e})")?,
    }
    match scan.scan_angle_deg {
        Some(deg) => writeln!(
            w,
            "scan angle: {}° (the azimuth taken when none is given)",
            sig(deg)
        ),
        None => writeln!(w, "scan angle: not recorded (azimuth 0° unless given)"),
    }
}

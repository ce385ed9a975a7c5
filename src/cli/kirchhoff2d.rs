//! `gonio kirchhoff2d`: in-plane reflectance Φ(θl) straight from 2D height maps by Stam's
//! formula (thesis Eq. 3.28), with the output contract of `gonio predict` (CSV on stdout or
//! `--out`, `--components`, a JSON report on `--report`).
//!
//! Flow: open each file (`afm::open`, any format `predict` reads) → its height channel as a
//! `physics::Heightfield` (`afm::map::heightfield`; NaN points become masked points) →
//! [`physics::kirchhoff2d::kirchhoff2d`] (one plane removed per map, windows, per-hz FFTs) →
//! CSV and report. Progress and warnings on stderr.

use crate::afm::{self, ChannelSelector};
use crate::physics::kirchhoff2d::{self, Kirchhoff2dOptions};
use crate::physics::{Method, PredictRequest, material};
use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct Kirchhoff2dArgs {
    /// Camera polar angle θv, degrees.
    #[arg(long, default_value_t = 24.6, allow_hyphen_values = true)]
    pub theta_v: f64,
    /// Light angles FROM:TO:STEP in degrees, inclusive (or a single angle).
    #[arg(long, default_value = "-60:10:0.5", allow_hyphen_values = true)]
    pub theta_l: String,
    /// Wavelength, um.
    #[arg(long, default_value_t = 0.5)]
    pub wavelength: f64,
    /// Complex refractive index n+κi (default: aluminium at the wavelength).
    #[arg(long, conflicts_with = "material", allow_hyphen_values = true)]
    pub index: Option<String>,
    /// Material by name (al, ag, au, cu, cr, ni, ti) instead of --index.
    #[arg(long)]
    pub material: Option<String>,
    /// Sample azimuth of the plane of incidence, degrees; repeat for several curves.
    #[arg(long = "azimuth", allow_hyphen_values = true)]
    pub azimuths: Vec<String>,
    /// Window side, um (default: a quarter of the smallest map side).
    #[arg(long)]
    pub window: Option<f64>,
    /// Radius of the frequency disk the periodogram is averaged over, in DFT cells.
    #[arg(long, default_value_t = kirchhoff2d::DEFAULT_SMOOTHING_CELLS)]
    pub smooth: f64,
    /// Keep each map's mean plane (default: remove one least-squares plane per map).
    #[arg(long)]
    pub keep_plane: bool,
    /// Add diffuse and coherent columns (intensity = diffuse + coherent).
    #[arg(long)]
    pub components: bool,
    /// CSV output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// JSON report file: maps, windows, masked points, coherent fractions, phase sampling,
    /// timings.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Height channel by name or 0-based index (default: the topography channel).
    #[arg(long)]
    pub channel: Option<String>,
    /// 2D height-map files (any format `gonio predict` reads).
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
}

#[derive(Debug, Serialize)]
struct CliReport<'a> {
    files: Vec<String>,
    /// Reading the files, seconds.
    read_s: f64,
    #[serde(flatten)]
    prediction: &'a kirchhoff2d::Kirchhoff2dReport,
}

pub fn run(args: Kirchhoff2dArgs) -> anyhow::Result<ExitCode> {
    let theta_l_deg = super::predict::parse_sweep(&args.theta_l)?;
    let index = match (&args.index, &args.material) {
        (Some(text), _) => material::parse_index(text)?,
        (None, Some(name)) => material::lookup(name)
            .with_context(|| {
                let known: Vec<&str> = material::all().iter().map(|m| m.name).collect();
                format!(
                    "--material {name:?} is not known (known: {}); give --index n+κi",
                    known.join(", ")
                )
            })?
            .index_at(args.wavelength)?,
        (None, None) => material::lookup("al")
            .expect("aluminium is built in")
            .index_at(args.wavelength)?,
    };
    let labels: Vec<String> = if args.azimuths.is_empty() {
        vec!["0".into()]
    } else {
        args.azimuths.clone()
    };
    let mut azimuths = Vec::with_capacity(labels.len());
    for a in &labels {
        let v: f64 = a
            .trim()
            .parse()
            .with_context(|| format!("--azimuth {a:?} is not a number of degrees"))?;
        if !v.is_finite() {
            bail!("--azimuth {a:?} is not finite");
        }
        azimuths.push(v.to_radians());
    }
    let selector = args.channel.as_deref().map(|t| match t.trim().parse() {
        Ok(i) => ChannelSelector::Index(i),
        Err(_) => ChannelSelector::Name(t.trim().to_string()),
    });
    let t0 = std::time::Instant::now();
    let mut maps = Vec::with_capacity(args.files.len());
    for path in &args.files {
        let name = path.display().to_string();
        let scan = afm::open(path).with_context(|| format!("reading {name}"))?;
        let ch = scan
            .height_channel(selector.as_ref())
            .with_context(|| format!("{name}: choosing the height channel"))?;
        let map = afm::map::heightfield(ch, &name)
            .with_context(|| format!("{name}: channel `{}` as a height map", ch.name))?;
        eprintln!(
            "read {name}: {}, channel `{}`, {} × {} points, dx = {:.4} um, dy = {:.4} um, {} missing",
            scan.format,
            ch.name,
            map.nx(),
            map.ny(),
            map.dx(),
            map.dy(),
            map.missing_count()
        );
        maps.push(map);
    }
    let read_s = t0.elapsed().as_secs_f64();
    let req = PredictRequest {
        method: Method::default(),
        theta_v: args.theta_v.to_radians(),
        theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
        wavelength: args.wavelength,
        index,
        azimuths,
        interpolation: Default::default(),
        accuracy: Default::default(),
        microfacet: Default::default(),
    };
    let opt = Kirchhoff2dOptions {
        window_um: args.window,
        smoothing_cells: args.smooth,
        remove_plane: !args.keep_plane,
    };
    let p = kirchhoff2d::kirchhoff2d(&maps, &req, &opt)?;
    for w in &p.report.warnings {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "{} windows of {} × {} points ({:.3} × {:.3} um), {} hz values, {:.3} s per hz",
        p.report.windows,
        p.report.window_points[0],
        p.report.window_points[1],
        p.report.window_um[0],
        p.report.window_um[1],
        p.report.hz.len(),
        p.report.timings.per_hz_s
    );
    match &args.out {
        Some(path) => {
            let mut f = std::io::BufWriter::new(
                std::fs::File::create(path)
                    .with_context(|| format!("creating {}", path.display()))?,
            );
            p.write_csv(&mut f, args.components, &labels)?;
            f.flush()?;
        }
        None => {
            let stdout = std::io::stdout();
            let mut lock = stdout.lock();
            p.write_csv(&mut lock, args.components, &labels)?;
        }
    }
    if let Some(path) = &args.report {
        let report = CliReport {
            files: args.files.iter().map(|f| f.display().to_string()).collect(),
            read_s,
            prediction: &p.report,
        };
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

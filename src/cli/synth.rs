//! `gonio synth`: synthetic surfaces and simulated AFM scans as .gsf files (afm's writer).
//!
//! - `surface`: a Gaussian random surface (Gaussian or exponential ACF, isotropic or
//!   anisotropic) by 2D spectral synthesis ([`synth::surface`]).
//! - `flakes`: the leafing-flake paint model ([`synth::flakes`]); `--stats` writes the
//!   measured coverage and slants as JSON.
//! - `afm`: scans of any height map (every format `afm::open` reads) by the AFM simulator
//!   ([`synth::scanner`]), one .gsf per scan, ready for `gonio predict FILE@AZIMUTH:BATCH`.
//!
//! Lengths in um, angles in degrees. Deterministic with `--seed`.

use crate::afm::{self, ChannelSelector};
use crate::physics::Heightfield;
use crate::physics::synth::{
    self, Acf, AfmSimulator, FlakePaint, RandomSurface, flakes::FlakeSurface,
};
use anyhow::{Context, bail};
use clap::{Args, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct SynthArgs {
    #[command(subcommand)]
    pub what: SynthWhat,
}

#[derive(Debug, Subcommand)]
pub enum SynthWhat {
    /// A Gaussian random surface by 2D spectral synthesis (periodic over the map).
    Surface(SurfaceArgs),
    /// Leafing-flake paint: tilted planar flakes stacked over a rough binder.
    Flakes(FlakesArgs),
    /// Simulated AFM scans of a height map (tip, noise, drift, one head tilt per batch).
    Afm(AfmArgs),
}

/// Grid of a generated map.
#[derive(Debug, Args)]
pub struct GridArgs {
    /// Points along x.
    #[arg(long, default_value_t = 2048)]
    pub points: usize,
    /// Points along y (default: as along x).
    #[arg(long)]
    pub points_y: Option<usize>,
    /// Sample spacing, um (the same along y).
    #[arg(long, default_value_t = 0.078125)]
    pub dx: f64,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output .gsf file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AcfArg {
    /// σ² exp(−r²/T²).
    Gaussian,
    /// σ² exp(−r/T).
    Exponential,
}

#[derive(Debug, Args)]
pub struct SurfaceArgs {
    #[arg(long, value_enum, default_value = "gaussian")]
    pub acf: AcfArg,
    /// Height standard deviation σ, um.
    #[arg(long)]
    pub sigma: f64,
    /// Correlation length T, um (along the first principal axis).
    #[arg(long)]
    pub corr: f64,
    /// Correlation length along the second principal axis, um (default: isotropic).
    #[arg(long)]
    pub corr_y: Option<f64>,
    /// Angle of the first principal axis from the map's x axis, degrees.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub angle: f64,
    #[command(flatten)]
    pub grid: GridArgs,
}

#[derive(Debug, Args)]
pub struct FlakesArgs {
    /// Flake diameters MIN:MAX, um (uniform).
    #[arg(long, default_value = "5:20")]
    pub diameter: String,
    /// RMS slant of the flakes, degrees.
    #[arg(long, default_value_t = 3.0)]
    pub slant: f64,
    /// Expected fraction of the area under at least one flake.
    #[arg(long, default_value_t = 0.9)]
    pub coverage: f64,
    /// Flake thickness, um.
    #[arg(long, default_value_t = 0.2)]
    pub thickness: f64,
    /// Outline roughness of the flakes (0: disks, at most 0.5).
    #[arg(long, default_value_t = 0.2)]
    pub jagged: f64,
    /// Binder height standard deviation, um.
    #[arg(long, default_value_t = 0.05)]
    pub binder_sigma: f64,
    /// Binder correlation length, um.
    #[arg(long, default_value_t = 3.0)]
    pub binder_corr: f64,
    /// Write the measured statistics (coverage, slants, height rms) as JSON here.
    #[arg(long)]
    pub stats: Option<PathBuf>,
    #[command(flatten)]
    pub grid: GridArgs,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AxisArg {
    /// Scan lines along the map's x axis (sample azimuth 0°).
    X,
    /// Scan lines along the map's y axis (sample azimuth 90°).
    Y,
}

#[derive(Debug, Args)]
pub struct AfmArgs {
    /// Height map to scan (any format `gonio predict` reads).
    pub map: PathBuf,
    /// Height channel by name or 0-based index (default: the topography channel).
    #[arg(long)]
    pub channel: Option<String>,
    /// Samples per scan line.
    #[arg(long, default_value_t = 256)]
    pub points: usize,
    /// Lines per scan.
    #[arg(long, default_value_t = 64)]
    pub lines: usize,
    /// Map points between samples along a line.
    #[arg(long, default_value_t = 1)]
    pub step: usize,
    /// Map points between lines.
    #[arg(long, default_value_t = 4)]
    pub line_step: usize,
    /// Number of scans (one batch: one head tilt).
    #[arg(long, default_value_t = 16)]
    pub scans: usize,
    /// Direction of the scan lines on the map.
    #[arg(long, value_enum, default_value = "x")]
    pub along: AxisArg,
    /// Tip radius, um (0: ideal tip).
    #[arg(long, default_value_t = 0.01)]
    pub tip_radius: f64,
    /// RMS noise per sample, um.
    #[arg(long, default_value_t = 0.001)]
    pub noise: f64,
    /// RMS step of the line-offset random walk, um.
    #[arg(long, default_value_t = 0.05)]
    pub drift: f64,
    /// Head tilt of the batch ALONG,ACROSS (um/um, along and across the lines).
    #[arg(long, default_value = "0.002,0.001", allow_hyphen_values = true)]
    pub tilt: String,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Directory for the scans (created if needed).
    #[arg(long)]
    pub out_dir: PathBuf,
    /// File name prefix: PREFIX-NN.gsf.
    #[arg(long, default_value = "scan")]
    pub prefix: String,
}

pub fn run(args: SynthArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        SynthWhat::Surface(a) => surface(a),
        SynthWhat::Flakes(a) => flakes(a),
        SynthWhat::Afm(a) => scans(a),
    }
}

/// Parses `A:B` into two numbers.
fn pair(text: &str, flag: &str, sep: char) -> anyhow::Result<[f64; 2]> {
    let Some((a, b)) = text.split_once(sep) else {
        bail!("{flag} {text:?}: expected two numbers separated by '{sep}'");
    };
    let num = |s: &str| -> anyhow::Result<f64> {
        let v: f64 = s
            .trim()
            .parse()
            .with_context(|| format!("{flag} {text:?}: {s:?} is not a number"))?;
        anyhow::ensure!(v.is_finite(), "{flag} {text:?}: {s} is not finite");
        Ok(v)
    };
    Ok([num(a)?, num(b)?])
}

fn save(field: &Heightfield, path: &Path) -> anyhow::Result<()> {
    let channel = afm::map::channel(field, "Height");
    afm::gsf::save(path, &channel).with_context(|| format!("writing {}", path.display()))
}

fn grid(g: &GridArgs) -> (usize, usize) {
    (g.points, g.points_y.unwrap_or(g.points))
}

fn surface(a: SurfaceArgs) -> anyhow::Result<ExitCode> {
    let spec = RandomSurface {
        acf: match a.acf {
            AcfArg::Gaussian => Acf::Gaussian,
            AcfArg::Exponential => Acf::Exponential,
        },
        sigma: a.sigma,
        tx: a.corr,
        ty: a.corr_y.unwrap_or(a.corr),
        angle: a.angle.to_radians(),
    };
    let (nx, ny) = grid(&a.grid);
    let field = synth::random_surface(
        "random surface",
        &spec,
        nx,
        ny,
        a.grid.dx,
        a.grid.dx,
        a.grid.seed,
    )?;
    save(&field, &a.grid.out)?;
    eprintln!(
        "wrote {}: {nx} × {ny} points over {:.3} × {:.3} um, σ = {} um, T = {} × {} um",
        a.grid.out.display(),
        field.size_x(),
        field.size_y(),
        spec.sigma,
        spec.tx,
        spec.ty
    );
    Ok(ExitCode::SUCCESS)
}

fn flakes(a: FlakesArgs) -> anyhow::Result<ExitCode> {
    let paint = FlakePaint {
        diameter: pair(&a.diameter, "--diameter", ':')?,
        slant_rms: a.slant.to_radians(),
        coverage: a.coverage,
        thickness: a.thickness,
        jagged: a.jagged,
        binder: RandomSurface::isotropic(Acf::Gaussian, a.binder_sigma, a.binder_corr),
    };
    let (nx, ny) = grid(&a.grid);
    let s: FlakeSurface = paint.generate(nx, ny, a.grid.dx, a.grid.dx, a.grid.seed)?;
    save(&s.heights, &a.grid.out)?;
    let stats = s.stats();
    eprintln!(
        "wrote {}: {nx} × {ny} points over {:.3} × {:.3} um; {} flakes ({} visible), coverage {:.3} (expected {:.3}), rms slant {:.2}°, height rms {:.3} um",
        a.grid.out.display(),
        s.heights.size_x(),
        s.heights.size_y(),
        stats.flakes,
        stats.visible_flakes,
        stats.coverage,
        stats.expected_coverage,
        stats.slant_rms_deg,
        stats.height_rms_um
    );
    if let Some(path) = &a.stats {
        let json = serde_json::to_string_pretty(&stats).context("encoding the statistics")?;
        std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn scans(a: AfmArgs) -> anyhow::Result<ExitCode> {
    let name = a.map.display().to_string();
    let scan = afm::open(&a.map).with_context(|| format!("reading {name}"))?;
    let selector = a
        .channel
        .as_deref()
        .map(|t| match t.trim().parse::<usize>() {
            Ok(i) => ChannelSelector::Index(i),
            Err(_) => ChannelSelector::Name(t.trim().to_string()),
        });
    let ch = scan
        .height_channel(selector.as_ref())
        .with_context(|| format!("{name}: choosing the height channel"))?;
    let field = afm::map::heightfield(ch, &name)?;
    let sim = AfmSimulator {
        points: a.points,
        lines: a.lines,
        step: a.step,
        line_step: a.line_step,
        along_y: matches!(a.along, AxisArg::Y),
        tip_radius: a.tip_radius,
        noise: a.noise,
        drift: a.drift,
        tilt: pair(&a.tilt, "--tilt", ',')?,
    };
    let batch = sim.batch(&field, a.scans, a.seed)?;
    std::fs::create_dir_all(&a.out_dir)
        .with_context(|| format!("creating {}", a.out_dir.display()))?;
    let azimuth = batch.azimuth.to_degrees();
    for (k, s) in batch.scans.iter().enumerate() {
        let channel = afm::Channel {
            name: "Height".into(),
            unit: "um".into(),
            nx: a.points,
            ny: a.lines,
            size_x: a.points as f64 * s.dx,
            size_y: a.lines as f64 * s.line_spacing,
            xy_unit: "um".into(),
            data: s.lines.concat(),
        };
        let path = a.out_dir.join(format!("{}-{k:02}.gsf", a.prefix));
        afm::gsf::save(&path, &channel).with_context(|| format!("writing {}", path.display()))?;
        println!("{}@{azimuth}:{}", path.display(), a.prefix);
    }
    eprintln!(
        "wrote {} scan(s) of {} lines × {} points (dx = {} um, lines {} um apart) from {name}; lines along azimuth {azimuth}°",
        batch.scans.len(),
        a.lines,
        a.points,
        batch.scans[0].dx,
        batch.scans[0].line_spacing
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_parse_or_say_what_is_wrong() {
        assert_eq!(pair("5:20", "--diameter", ':').unwrap(), [5.0, 20.0]);
        assert_eq!(
            pair("-0.002,0.001", "--tilt", ',').unwrap(),
            [-0.002, 0.001]
        );
        let e = pair("5", "--diameter", ':').unwrap_err().to_string();
        assert!(e.contains("--diameter") && e.contains("two numbers"), "{e}");
        assert!(pair("a:1", "--diameter", ':').is_err());
    }
}

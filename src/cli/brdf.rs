//! `gonio brdf`: the full BRDF f(l, v) in sr⁻¹ from AFM files (MACF route), for any light and
//! view directions, per wavelength or RGB channel.
//!
//! Flow: parse the direction grid (`--theta-l --phi-l --theta-v --phi-v`, each FROM:TO:STEP, a
//! comma list or one value; their Cartesian product) or a `--directions` CSV (the grammar,
//! grid and layout are `service::brdf`'s, which the API's `brdf` request shares), and the channels
//! → refuse a table beyond [`brdf::MAX_VALUES`] before reading anything → read the inputs as
//! `gonio predict` does (`FILE[@AZIMUTH_DEG[:BATCH]]`, one tilt per batch) →
//! [`brdf::brdf`] → CSV on stdout or `--out`, the renderer table on `--npy`, JSON report on
//! `--report`.
//!
//! The renderer table is a NumPy `.npy` array of float64, shape `[θl, φl, θv, φv, channel]`
//! for a grid (`[pair, channel]` for a directions file), axes as in the report. Not MERL's
//! binary: MERL tabulates isotropic BRDFs only (θh, θd, φd), and the point of this command
//! is the anisotropic surface; a regular grid over both directions holds any BRDF, `.npy` is
//! one documented header plus raw little-endian doubles that NumPy, and any renderer plugin
//! with a dozen lines of loader, read exactly.

use super::predict::{InputSpec, InterpolationArg, load, parse_input, selector};
use crate::physics::brdf::{self, Channel, FresnelAngle};
use crate::physics::material;
use crate::service::brdf::{self as spec, Grid, Layout, parse_angles, parse_directions};
use anyhow::{Context, ensure};
use clap::{Args, ValueEnum};
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

/// `--fresnel`: where the Fresnel reflectance is evaluated.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FresnelArg {
    /// At the local incidence angle on the facet h/|h| (reciprocal in l and v).
    Half,
    /// At the angle of l to the mean normal, as `gonio predict` (thesis Eq. 4.6).
    MeanNormal,
}

#[derive(Debug, Args)]
pub struct BrdfArgs {
    /// Light polar angle(s) θl from the normal, degrees: FROM:TO:STEP, a comma list or one value.
    #[arg(long, default_value = "30", allow_hyphen_values = true)]
    pub theta_l: String,
    /// Light azimuth(s) φl from the sample's x axis (the fast-scan direction of 0° files), degrees.
    #[arg(long, default_value = "0", allow_hyphen_values = true)]
    pub phi_l: String,
    /// View polar angle(s) θv, degrees.
    #[arg(long, default_value = "0:80:5", allow_hyphen_values = true)]
    pub theta_v: String,
    /// View azimuth(s) φv, degrees.
    #[arg(long, default_value = "0:350:10", allow_hyphen_values = true)]
    pub phi_v: String,
    /// Instead of the grid: a CSV file of `theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg` rows
    /// (a header line is allowed).
    #[arg(long)]
    pub directions: Option<PathBuf>,
    /// Wavelength(s) in um, comma-separated: one channel each.
    #[arg(long, default_value = "0.5", conflicts_with = "rgb")]
    pub wavelength: String,
    /// Three channels r, g, b at 612, 549 and 465 nm (dominant wavelengths of the sRGB primaries).
    #[arg(long)]
    pub rgb: bool,
    /// Complex refractive index n+κi for every channel (default: aluminium per wavelength).
    #[arg(long, conflicts_with = "material", allow_hyphen_values = true)]
    pub index: Option<String>,
    /// Material by name (al, ag, au, cu, cr, ni, ti; 0.35–1.0 um), its index per wavelength.
    #[arg(long)]
    pub material: Option<String>,
    /// MACF interpolation between profile directions (the report says which ran and why).
    #[arg(long, value_enum, default_value = "auto")]
    pub interpolation: InterpolationArg,
    /// Fresnel angle: half (reciprocal, default) or mean-normal (as `gonio predict`).
    #[arg(long, value_enum, default_value = "half")]
    pub fresnel: FresnelArg,
    /// Add diffuse and coherent columns per channel.
    #[arg(long)]
    pub components: bool,
    /// CSV output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Renderer table: the BRDF as a float64 .npy array (see the command's docs for its axes).
    #[arg(long)]
    pub npy: Option<PathBuf>,
    /// JSON report file: grid axes, channels, interpolation, MACFs and projections, timings.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Height channel by name or 0-based index (default: the topography channel).
    #[arg(long)]
    pub channel: Option<String>,
    /// AFM files, each optionally FILE@AZIMUTH_DEG or FILE@AZIMUTH_DEG:BATCH.
    #[arg(required = true, value_name = "FILE[@AZIMUTH_DEG[:BATCH]]")]
    pub files: Vec<String>,
}

#[derive(Debug, Serialize)]
struct CliReport<'a> {
    files: Vec<String>,
    batches: Vec<super::predict::BatchReport>,
    read_and_tilt_s: f64,
    layout: Layout,
    #[serde(flatten)]
    brdf: &'a brdf::BrdfReport,
}

fn channels(args: &BrdfArgs) -> anyhow::Result<Vec<Channel>> {
    let waves: Vec<(String, f64)> = if args.rgb {
        ["r", "g", "b"]
            .into_iter()
            .zip(material::RGB_WAVELENGTHS_UM)
            .map(|(l, w)| (l.to_string(), w))
            .collect()
    } else {
        args.wavelength
            .split(',')
            .map(|s| {
                let w: f64 = s
                    .trim()
                    .parse()
                    .with_context(|| format!("--wavelength {s:?} is not a number of um"))?;
                ensure!(
                    w.is_finite() && w > 0.0,
                    "--wavelength {s:?} must be a positive number of um"
                );
                Ok((format!("{}um", s.trim()), w))
            })
            .collect::<anyhow::Result<_>>()?
    };
    let fixed = args
        .index
        .as_deref()
        .map(material::parse_index)
        .transpose()?;
    let mat = match (&args.material, fixed) {
        (Some(name), None) => material::lookup(name).with_context(|| {
            let known: Vec<&str> = material::all().iter().map(|m| m.name).collect();
            format!(
                "--material {name:?} is not known (known: {}); give --index n+κi",
                known.join(", ")
            )
        })?,
        // A fixed index does not read the material; aluminium is the default one.
        _ => material::lookup("al").expect("aluminium is built in"),
    };
    Ok(spec::channels(waves, fixed, mat)?)
}

pub fn run(args: BrdfArgs) -> anyhow::Result<ExitCode> {
    let inputs: Vec<InputSpec> = args
        .files
        .iter()
        .map(|f| parse_input(f))
        .collect::<anyhow::Result<_>>()?;
    let channels = channels(&args)?;
    // The directions, and the table size checked before anything is read.
    let limit = brdf::MAX_VALUES;
    let (rows, layout): (Vec<[f64; 4]>, Layout) = match &args.directions {
        Some(path) => {
            let name = path.display().to_string();
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {name}"))?;
            let rows = parse_directions(&name, &text)?;
            let layout = Layout::of_directions(rows.len(), channels.len(), Some(name));
            (rows, layout)
        }
        None => {
            let grid = Grid {
                theta_l: parse_angles("--theta-l", &args.theta_l, limit)?,
                phi_l: parse_angles("--phi-l", &args.phi_l, limit)?,
                theta_v: parse_angles("--theta-v", &args.theta_v, limit)?,
                phi_v: parse_angles("--phi-v", &args.phi_v, limit)?,
            };
            grid.check_size("grid", channels.len(), limit)?;
            (
                spec::grid_rows(&grid),
                Layout::of_grid(&grid, channels.len()),
            )
        }
    };
    let req = spec::request(
        &rows,
        channels,
        args.interpolation.into(),
        match args.fresnel {
            FresnelArg::Half => FresnelAngle::Half,
            FresnelArg::MeanNormal => FresnelAngle::MeanNormal,
        },
    );
    // Every angle and channel checked before the files are read.
    brdf::validate_request(&req)?;

    let channel = args.channel.as_deref().map(selector);
    let t0 = std::time::Instant::now();
    let progress = crate::cli::predict::TermProgress::new();
    let loaded = load(&inputs, channel.as_ref(), &progress);
    progress.clear();
    let (sets, batches) = loaded?;
    let read_and_tilt = t0.elapsed().as_secs_f64();
    eprintln!(
        "evaluating the BRDF at {} direction pair(s) × {} channel(s) from {} line(s)",
        req.pairs.len(),
        req.channels.len(),
        sets.iter().map(|s| s.len()).sum::<usize>()
    );
    let result = brdf::brdf(&sets, &req)?;
    let r = &result.report;
    eprintln!(
        "interpolation: {} ({})",
        r.interpolation.used, r.interpolation.reason
    );
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "done in {:.2} s: {} MACF(s), {} projection(s) (reading and tilt {:.2} s)",
        r.timings.total_s, r.q_values, r.projections, read_and_tilt
    );

    match &args.out {
        Some(path) => {
            let file = std::fs::File::create(path)
                .with_context(|| format!("creating {}", path.display()))?;
            let mut w = std::io::BufWriter::new(file);
            result
                .write_csv(&mut w, &req, args.components)
                .and_then(|_| w.flush())
                .with_context(|| format!("writing {}", path.display()))?;
        }
        None => {
            let stdout = std::io::stdout();
            let mut w = stdout.lock();
            result
                .write_csv(&mut w, &req, args.components)
                .and_then(|_| w.flush())
                .context("writing CSV to stdout")?;
        }
    }
    if let Some(path) = &args.npy {
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        let shape = &layout.npy_shape[..layout.npy_shape.len() - 1];
        result
            .write_npy(&mut w, shape)
            .and_then(|_| w.flush())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.report {
        let report = CliReport {
            files: inputs
                .iter()
                .map(|i| i.path.display().to_string())
                .collect(),
            batches,
            read_and_tilt_s: read_and_tilt,
            layout,
            brdf: r,
        };
        let json = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

//! `gonio predict`: in-plane reflectance Φ(θl) from AFM files (MACF or microfacet route;
//! [`MicrofacetArgs`] holds the latter's flags).
//!
//! Flow: parse `FILE[@AZIMUTH_DEG[:BATCH]]` inputs → open each file (`afm::open`), resolve its
//! azimuth β (`@DEG` if given, else the file's scan angle, else 0°: [`afm::Azimuth`]), take its
//! height channel as a [`ProfileSet`] → remove one tilt per batch (`afm::batch::remove_tilt`;
//! files sharing a resolved azimuth, or an explicit `:BATCH`, form a batch) →
//! [`physics::predict`] → CSV on stdout or `--out`, JSON report on `--report`. Progress and
//! warnings (an `@DEG` that disagrees with the file's scan angle) on stderr.

use crate::afm::{self, ChannelSelector};
use crate::physics::microfacet::{self, Choice, FitHz};
use crate::physics::{self, Method, PredictRequest, ProfileSet, material};
use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MethodArg {
    /// Modulated autocorrelation, circumferential interpolation (thesis ch. 8).
    Macf,
    /// Shaped microfacets fitted by dictionary least squares (thesis ch. 6–7).
    Microfacet,
}

/// `--interpolation`: how the 2D MACF is interpolated between profile directions.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum InterpolationArg {
    /// Values linear in angle between neighbouring directions (thesis Eq. 8.18).
    Linear,
    /// Level radii as quadratic forms: exact for elliptical anisotropy.
    Elliptic,
    /// Elliptic when the MACF slices admit it, else linear (reported with the reason).
    Auto,
}

impl From<InterpolationArg> for physics::Interpolation {
    fn from(a: InterpolationArg) -> Self {
        match a {
            InterpolationArg::Linear => physics::Interpolation::Linear,
            InterpolationArg::Elliptic => physics::Interpolation::Elliptic,
            InterpolationArg::Auto => physics::Interpolation::Auto,
        }
    }
}

#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Prediction method.
    #[arg(long, value_enum, default_value = "macf")]
    pub method: MethodArg,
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
    /// Material by name (al, ag, au, cu, cr, ni, ti; Rakić 1998 models, 0.35–1.0 um) instead of
    /// --index.
    #[arg(long)]
    pub material: Option<String>,
    /// Sample azimuth of the plane of incidence, degrees; repeat for several curves.
    #[arg(long = "azimuth", allow_hyphen_values = true)]
    pub azimuths: Vec<String>,
    /// MACF interpolation between profile directions (the report says which ran and why).
    #[arg(long, value_enum, default_value = "auto")]
    pub interpolation: InterpolationArg,
    /// Add diffuse and coherent columns (intensity = diffuse + coherent).
    #[arg(long)]
    pub components: bool,
    /// CSV output file (default: stdout).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// JSON report file: profiles, bandlimits, coherent fractions, phase sampling, timings.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Height channel by name or 0-based index (default: the topography channel).
    #[arg(long)]
    pub channel: Option<String>,
    #[command(flatten)]
    pub microfacet: Box<MicrofacetArgs>,
    #[command(flatten)]
    pub accuracy: AccuracyArgs,
    /// AFM files, each optionally FILE@AZIMUTH_DEG or FILE@AZIMUTH_DEG:BATCH; without
    /// @AZIMUTH_DEG the azimuth is the scan angle the file records, else 0.
    #[arg(required = true, value_name = "FILE[@AZIMUTH_DEG[:BATCH]]")]
    pub files: Vec<String>,
}

/// Knobs of `--method microfacet` (thesis §7.1–7.3, §8.5.2); unset ones take the thesis
/// defaults of [`microfacet::Params`].
#[derive(Debug, Default, Args)]
#[command(next_help_heading = "Microfacet route (--method microfacet)")]
pub struct MicrofacetArgs {
    /// Smoothness weight κs (Eq. 7.5), or `auto` (stabilising window of the peak, §7.3.2)
    /// [default: 5000].
    #[arg(long, value_name = "NUMBER|auto")]
    pub kappa_s: Option<Choice>,
    /// Anisotropy weight κa (Eq. 7.6) [default: 0].
    #[arg(long)]
    pub kappa_a: Option<f64>,
    /// Largest facet radius r_max, um, or `auto` (half the longest straight segment of the
    /// profiles, §7.3.3) [default: 3].
    #[arg(long, value_name = "UM|auto")]
    pub r_max: Option<Choice>,
    /// Azimuthal hats N_α (1: isotropic) [default: 2].
    #[arg(long)]
    pub n_alpha: Option<usize>,
    /// Disk radii N_Ω [default: 16].
    #[arg(long)]
    pub n_shape: Option<usize>,
    /// Slant angles N_θ [default: 16].
    #[arg(long)]
    pub n_slant: Option<usize>,
    /// Frequency bins per direction: |n| < N at ω_n = 2πn/W [default: 256].
    #[arg(long)]
    pub freq_cutoff: Option<usize>,
    /// hz values fitted jointly [default: 8].
    #[arg(long)]
    pub n_hz: Option<usize>,
    /// Where the fitted hz lie: `span` (over the hz the angles need) or `unit` (i/n_hz, the
    /// thesis) [default: span].
    #[arg(long, value_enum)]
    pub fit_hz: Option<FitHzArg>,
    /// Non-negative coefficients (Lawson–Hanson).
    #[arg(long)]
    pub nonneg: bool,
    /// Fit the MACF-bandlimited projections (§8.5.2); works with --kappa-s 0.
    #[arg(long)]
    pub bandlimited: bool,
    /// Put the fitted facet distribution (weights by radius, slant, azimuth) in --report.
    #[arg(long)]
    pub facet_distribution: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FitHzArg {
    Span,
    Unit,
}

impl MicrofacetArgs {
    /// Flags the user gave, by name (to refuse them with another method).
    pub fn given(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        let mut flag = |set: bool, name| {
            if set {
                v.push(name)
            }
        };
        flag(self.kappa_s.is_some(), "--kappa-s");
        flag(self.kappa_a.is_some(), "--kappa-a");
        flag(self.r_max.is_some(), "--r-max");
        flag(self.n_alpha.is_some(), "--n-alpha");
        flag(self.n_shape.is_some(), "--n-shape");
        flag(self.n_slant.is_some(), "--n-slant");
        flag(self.freq_cutoff.is_some(), "--freq-cutoff");
        flag(self.n_hz.is_some(), "--n-hz");
        flag(self.fit_hz.is_some(), "--fit-hz");
        flag(self.nonneg, "--nonneg");
        flag(self.bandlimited, "--bandlimited");
        flag(self.facet_distribution, "--facet-distribution");
        v
    }

    /// The route's parameters: the defaults with every given flag applied.
    pub fn params(&self) -> microfacet::Params {
        let d = microfacet::Params::default();
        microfacet::Params {
            kappa_s: self.kappa_s.unwrap_or(d.kappa_s),
            kappa_a: self.kappa_a.unwrap_or(d.kappa_a),
            r_max: self.r_max.unwrap_or(d.r_max),
            n_alpha: self.n_alpha.unwrap_or(d.n_alpha),
            n_shape: self.n_shape.unwrap_or(d.n_shape),
            n_slant: self.n_slant.unwrap_or(d.n_slant),
            freq_cutoff: self.freq_cutoff.unwrap_or(d.freq_cutoff),
            n_hz: self.n_hz.unwrap_or(d.n_hz),
            fit_hz: match self.fit_hz {
                Some(FitHzArg::Span) => FitHz::Span,
                Some(FitHzArg::Unit) => FitHz::Unit,
                None => d.fit_hz,
            },
            nonneg: self.nonneg,
            bandlimited: self.bandlimited,
            facet_distribution: self.facet_distribution,
        }
    }
}

/// The discretisation knobs (`physics::Accuracy`); every default is automatic.
#[derive(Debug, Clone, Args)]
pub struct AccuracyArgs {
    /// Use this many lines in total (an evenly spaced subset) instead of all.
    #[arg(long)]
    pub lines: Option<usize>,
    /// Resampling along the lines: auto (decimate when the phase and MACF allow), native, or
    /// a spacing in um.
    #[arg(long, default_value = "auto")]
    pub dx: physics::Resample,
    /// hz sampling: an interpolation bound on every MACF value, or per-hz transforms.
    #[arg(long, default_value = "1e-9")]
    pub hz_tolerance: physics::HzSampling,
    /// Zero padding: FFT length ≥ this × points (≥ 2).
    #[arg(long, default_value_t = 2.0)]
    pub padding: f64,
    /// Bandlimit: auto (§8.4.2), a length like 3.5um, or a factor on auto like x1.5.
    #[arg(long, default_value = "auto")]
    pub bandlimit: physics::Bandlimit,
    /// Precision of the line transforms: auto, f64 or f32.
    #[arg(long, default_value = "auto")]
    pub precision: physics::Precision,
    /// Cheapest settings whose estimated error (relative NRMSE) stays below this percentage.
    #[arg(long, value_name = "PCT")]
    pub tolerance: Option<f64>,
    /// Today's full computation: every shortcut off.
    #[arg(long, conflicts_with_all = ["lines", "tolerance"])]
    pub exact: bool,
    /// Blocks of lines for the jackknife error estimate (0: none).
    #[arg(long, default_value_t = physics::predict::accuracy::DEFAULT_ERROR_BLOCKS)]
    pub error_blocks: usize,
}

impl AccuracyArgs {
    pub fn accuracy(&self) -> physics::Accuracy {
        let a = physics::Accuracy {
            lines: self.lines,
            dx: self.dx,
            hz: self.hz_tolerance,
            padding: self.padding,
            bandlimit: self.bandlimit,
            precision: self.precision,
            tolerance_pct: self.tolerance,
            exact: false,
            error_blocks: self.error_blocks,
        };
        if self.exact {
            physics::Accuracy {
                error_blocks: self.error_blocks,
                hz: self.hz_tolerance,
                ..physics::Accuracy::exact()
            }
        } else {
            a
        }
    }
}

/// One input as the user wrote it.
#[derive(Debug, Clone, PartialEq)]
pub struct InputSpec {
    pub path: PathBuf,
    /// `@DEG`; `None` takes the file's scan angle, or 0° without one.
    pub azimuth_deg: Option<f64>,
    /// `:BATCH`; `None` puts the file in the batch of its resolved azimuth.
    pub batch: Option<String>,
}

impl InputSpec {
    /// The tilt batch of this input once its azimuth is known: the explicit name, or one per
    /// azimuth (`azimuth 90`).
    pub fn batch_for(&self, azimuth: &afm::Azimuth) -> String {
        self.batch
            .clone()
            .unwrap_or_else(|| format!("azimuth {}", azimuth.deg))
    }
}

/// Parses `FILE[@AZIMUTH_DEG[:BATCH]]`. A file name that itself contains `@` is kept whole
/// when what follows the last `@` is not an angle.
pub fn parse_input(spec: &str) -> anyhow::Result<InputSpec> {
    if let Some((file, rest)) = spec.rsplit_once('@') {
        let (angle, batch) = match rest.split_once(':') {
            Some((a, b)) => (a, Some(b)),
            None => (rest, None),
        };
        if let Ok(deg) = angle.trim().parse::<f64>() {
            if !deg.is_finite() {
                bail!("{spec}: azimuth {angle} is not a finite angle");
            }
            if file.is_empty() {
                bail!("{spec}: no file name before '@'");
            }
            let batch = match batch {
                Some("") => bail!("{spec}: empty batch name after ':'"),
                Some(b) => Some(b.to_string()),
                None => None,
            };
            return Ok(InputSpec {
                path: file.into(),
                azimuth_deg: Some(deg),
                batch,
            });
        }
    }
    Ok(InputSpec {
        path: spec.into(),
        azimuth_deg: None,
        batch: None,
    })
}

/// Parses `FROM:TO:STEP` (degrees, inclusive) or a single angle into degrees.
pub fn parse_sweep(text: &str) -> anyhow::Result<Vec<f64>> {
    let parts: Vec<&str> = text.split(':').map(str::trim).collect();
    let num = |s: &str| -> anyhow::Result<f64> {
        let v: f64 = s
            .parse()
            .with_context(|| format!("--theta-l {text:?}: {s:?} is not a number"))?;
        if !v.is_finite() {
            bail!("--theta-l {text:?}: {s} is not finite");
        }
        Ok(v)
    };
    match parts.as_slice() {
        [one] => Ok(vec![num(one)?]),
        [from, to, step] => {
            let (from, to, step) = (num(from)?, num(to)?, num(step)?);
            if step == 0.0 || (to - from) * step < 0.0 {
                bail!("--theta-l {text:?}: step {step} does not lead from {from} to {to}");
            }
            let n = ((to - from) / step + 1e-9).floor() as usize + 1;
            if n > 1_000_000 {
                bail!("--theta-l {text:?}: {n} angles is too many");
            }
            // Computed from the index, not accumulated, so -60 + 120·0.5 is exactly 0.
            Ok((0..n).map(|i| from + i as f64 * step).collect())
        }
        _ => bail!("--theta-l {text:?}: expected FROM:TO:STEP in degrees, e.g. -60:10:0.5"),
    }
}

pub(crate) fn selector(text: &str) -> ChannelSelector {
    match text.trim().parse::<usize>() {
        Ok(i) => ChannelSelector::Index(i),
        Err(_) => ChannelSelector::Name(text.trim().to_string()),
    }
}

/// One file's azimuth and where it came from, for the report.
#[derive(Debug, Serialize)]
pub(crate) struct FileAzimuth {
    file: String,
    #[serde(flatten)]
    azimuth: afm::Azimuth,
    /// The same in words, e.g. "azimuth 30° from the file's scan angle".
    text: String,
}

/// A batch and the tilt removed from it, for the report.
#[derive(Debug, Serialize)]
pub(crate) struct BatchReport {
    batch: String,
    files: Vec<String>,
    /// Per file of the batch: β in degrees and its source (`given`, `scan_angle`, `default`).
    azimuths: Vec<FileAzimuth>,
    tilt: afm::batch::TiltEstimate,
    description: String,
    /// Lines used and offered, rejections with reasons, roughness figures: as for uploads.
    stats: afm::batch::BatchStats,
}

#[derive(Debug, Serialize)]
struct CliReport<'a> {
    files: Vec<String>,
    batches: Vec<BatchReport>,
    /// Reading the files and removing the batch tilts, seconds.
    read_and_tilt_s: f64,
    #[serde(flatten)]
    prediction: &'a physics::PredictionReport,
}

/// Progress on stderr when it is a terminal (one rewritten line), nothing otherwise.
pub(crate) struct TermProgress {
    on: bool,
    last: std::sync::Mutex<(String, std::time::Instant)>,
}

impl TermProgress {
    pub fn new() -> Self {
        use std::io::IsTerminal;
        TermProgress {
            on: std::io::stderr().is_terminal(),
            last: std::sync::Mutex::new((String::new(), std::time::Instant::now())),
        }
    }
    /// Clears the progress line (before ordinary messages).
    pub fn clear(&self) {
        if self.on {
            eprint!("\r\x1b[2K");
        }
    }
}

impl physics::Progress for TermProgress {
    fn update(&self, what: &str, done: usize, total: usize) {
        if !self.on {
            return;
        }
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        // At most ten redraws a second, but always the first of a new stage and the last.
        if last.0 == what && last.1.elapsed().as_millis() < 100 && done < total {
            return;
        }
        *last = (what.to_string(), std::time::Instant::now());
        let pct = 100.0 * done as f64 / total.max(1) as f64;
        eprint!("\r\x1b[2K{what}: {done}/{total} ({pct:.0} %)");
    }
}

/// A file's azimuth in words, for the log and the report: "azimuth 30° from the file's scan
/// angle", "azimuth 90° from FILE@DEG", "azimuth default 0°, the file records no scan angle".
fn describe(azimuth: &afm::Azimuth) -> String {
    match azimuth.source {
        afm::AzimuthSource::Given => format!("azimuth {}° from FILE@DEG", azimuth.deg),
        _ => azimuth.to_string(),
    }
}

/// Reads every input and prepares each batch exactly as uploads are prepared
/// (`afm::batch::screen_scan` per file: channel, line screening; then
/// `afm::batch::finish_batch`: one tilt per batch, statistics). A file's batch depends on its
/// resolved azimuth, which for an input without `@DEG` is only known once the file is read, so
/// every file is screened first and the batches are formed after. The files are read and
/// screened in parallel on the current rayon pool (the service's compute pool when it runs
/// there); each file's height channel becomes its profile set's buffer
/// (`afm::batch::screen_channel`) and the rest of the scan is dropped, so besides the profile
/// sets only the files in flight (one per thread) hold raw data. Messages and the first error
/// come in input order, as from a sequential loop. Returns the sets (in input order) and what
/// was done per batch, with every statistic ([`load_with`] may leave some out).
pub(crate) fn load(
    inputs: &[InputSpec],
    channel: Option<&ChannelSelector>,
    progress: &TermProgress,
) -> anyhow::Result<(Vec<ProfileSet>, Vec<BatchReport>)> {
    load_with(inputs, channel, progress, afm::batch::Detail::Full)
}

/// [`load`] computing the batch statistics `detail` asks for: a run that writes no report
/// needs no autocorrelation length.
pub(crate) fn load_with(
    inputs: &[InputSpec],
    channel: Option<&ChannelSelector>,
    progress: &TermProgress,
    detail: afm::batch::Detail,
) -> anyhow::Result<(Vec<ProfileSet>, Vec<BatchReport>)> {
    if rayon::current_thread_index().is_some() {
        load_on_pool(inputs, channel, progress, detail)
    } else {
        // Called from the CLI's main thread: read on rayon's global pool, the one the
        // prediction then runs on, so the per-file and per-line work is spread over its
        // threads (`afm::batch` stays on the calling thread off a pool).
        rayon::scope(|_| load_on_pool(inputs, channel, progress, detail))
    }
}

/// [`load_with`] on the current rayon pool.
fn load_on_pool(
    inputs: &[InputSpec],
    channel: Option<&ChannelSelector>,
    progress: &TermProgress,
    detail: afm::batch::Detail,
) -> anyhow::Result<(Vec<ProfileSet>, Vec<BatchReport>)> {
    use physics::Progress;
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    /// One file read and screened, with what its log line needs.
    struct Read {
        name: String,
        format: afm::Format,
        channel_name: String,
        azimuth: afm::Azimuth,
        batch: String,
        screened: afm::batch::ScreenedScan,
    }
    let done = AtomicUsize::new(0);
    let read_one = |input: &InputSpec| -> anyhow::Result<Read> {
        let name = input.path.display().to_string();
        let scan = afm::open(&input.path).with_context(|| format!("reading {name}"))?;
        let azimuth = afm::Azimuth::resolve(input.azimuth_deg, scan.scan_angle_deg);
        let batch = input.batch_for(&azimuth);
        let format = scan.format;
        let ch = scan
            .into_height_channel(channel)
            .with_context(|| format!("{name}: choosing the height channel"))?;
        let channel_name = ch.name.clone();
        let screened =
            afm::batch::screen_channel(&batch, name.clone(), azimuth.deg.to_radians(), ch)
                .with_context(|| format!("{name}: channel `{channel_name}`"))?;
        progress.update(
            "reading files",
            done.fetch_add(1, Ordering::Relaxed) + 1,
            inputs.len(),
        );
        Ok(Read {
            name,
            format,
            channel_name,
            azimuth,
            batch,
            screened,
        })
    };
    progress.update("reading files", 0, inputs.len());
    let read: Vec<anyhow::Result<Read>> = inputs.par_iter().map(read_one).collect();
    progress.clear();
    let mut by_batch: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    let mut screened = Vec::with_capacity(inputs.len());
    let mut azimuths = Vec::with_capacity(inputs.len());
    for (i, r) in read.into_iter().enumerate() {
        let Read {
            name,
            format,
            channel_name,
            azimuth,
            batch,
            screened: s,
        } = r?;
        if let Some(file_deg) = azimuth.disagreement() {
            eprintln!(
                "warning: {name}: azimuth {}° from FILE@DEG disagrees with the file's scan angle {file_deg}°; using {}°",
                azimuth.deg, azimuth.deg
            );
        }
        let set = &s.set;
        eprintln!(
            "read {name}: {format}, channel `{channel_name}`, {} lines × {} points, dx = {:.4} um, {}, batch {:?}{}",
            set.len(),
            set.points(),
            set.dx(),
            describe(&azimuth),
            batch,
            if s.rejected.is_empty() {
                String::new()
            } else {
                format!(", {} line(s) rejected", s.rejected.len())
            }
        );
        by_batch.entry(batch).or_default().push(i);
        screened.push(Some(s));
        azimuths.push(FileAzimuth {
            file: name,
            azimuth,
            text: describe(&azimuth),
        });
    }
    let mut sets: Vec<Option<ProfileSet>> = vec![None; inputs.len()];
    let mut azimuths: Vec<Option<FileAzimuth>> = azimuths.into_iter().map(Some).collect();
    let mut reports = Vec::new();
    for (batch, idx) in by_batch {
        let scans = idx
            .iter()
            .map(|&i| screened[i].take().expect("each input is in one batch"))
            .collect();
        let prepared = afm::batch::finish_batch_with(&batch, scans, detail);
        let tilt = prepared.stats.tilt.clone();
        let description = tilt.describe();
        eprintln!("batch {batch:?}: {description}");
        for r in &prepared.stats.rejected {
            eprintln!(
                "batch {batch:?}: {} line(s) rejected as {:?}, e.g. {}",
                r.lines,
                r.reason,
                r.examples
                    .iter()
                    .map(|(f, row)| format!("{f} row {row}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        for (&i, s) in idx.iter().zip(prepared.sets) {
            sets[i] = Some(s);
        }
        reports.push(BatchReport {
            batch,
            files: idx
                .iter()
                .map(|&i| inputs[i].path.display().to_string())
                .collect(),
            azimuths: idx
                .iter()
                .map(|&i| azimuths[i].take().expect("each input is in one batch"))
                .collect(),
            tilt,
            description,
            stats: prepared.stats,
        });
    }
    let sets = sets
        .into_iter()
        .map(|s| s.expect("every input belongs to one batch"))
        .collect();
    Ok((sets, reports))
}

pub fn run(args: PredictArgs) -> anyhow::Result<ExitCode> {
    let inputs: Vec<InputSpec> = args
        .files
        .iter()
        .map(|f| parse_input(f))
        .collect::<anyhow::Result<_>>()?;
    let theta_l_deg = parse_sweep(&args.theta_l)?;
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
    let azimuths: Vec<f64> = labels
        .iter()
        .map(|a| {
            let v: f64 = a
                .trim()
                .parse()
                .with_context(|| format!("--azimuth {a:?} is not a number of degrees"))?;
            anyhow::ensure!(v.is_finite(), "--azimuth {a:?} is not finite");
            Ok(v.to_radians())
        })
        .collect::<anyhow::Result<_>>()?;
    let channel = args.channel.as_deref().map(selector);
    let method = match args.method {
        MethodArg::Macf => Method::Macf,
        MethodArg::Microfacet => Method::Microfacet,
    };
    let given = args.microfacet.given();
    if method != Method::Microfacet && !given.is_empty() {
        bail!(
            "{} appl{} to --method microfacet only",
            given.join(", "),
            if given.len() == 1 { "ies" } else { "y" }
        );
    }

    let progress = TermProgress::new();
    let t0 = std::time::Instant::now();
    // The batch statistics go only into the report; without one the autocorrelation
    // length is not computed.
    let detail = if args.report.is_some() {
        afm::batch::Detail::Full
    } else {
        afm::batch::Detail::WithoutAutocorrelation
    };
    let (sets, batches) = load_with(&inputs, channel.as_ref(), &progress, detail)?;
    let read_and_tilt = t0.elapsed().as_secs_f64();
    let req = PredictRequest {
        method,
        theta_v: args.theta_v.to_radians(),
        theta_l: theta_l_deg.iter().map(|d| d.to_radians()).collect(),
        wavelength: args.wavelength,
        index,
        azimuths,
        interpolation: args.interpolation.into(),
        microfacet: args.microfacet.params(),
        accuracy: args.accuracy.accuracy(),
    };
    eprintln!(
        "predicting {} angle(s) × {} azimuth(s) from {} line(s), index {}",
        req.theta_l.len(),
        req.azimuths.len(),
        sets.iter().map(ProfileSet::len).sum::<usize>(),
        index
    );
    let prediction = physics::predict_observed(&sets, &req, &progress);
    progress.clear();
    let prediction = prediction?;
    let interp = &prediction.report.interpolation;
    eprintln!("interpolation: {} ({})", interp.used, interp.reason);
    for w in &prediction.report.warnings {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "done in {:.2} s (reading and tilt {:.2} s); estimated error {:.2} % of the peak (statistical {}){}",
        prediction.report.timings.total_s,
        read_and_tilt,
        100.0 * prediction.report.error.total,
        prediction
            .report
            .error
            .statistical
            .map_or("not estimated".to_string(), |s| format!(
                "{:.2} %",
                100.0 * s
            )),
        prediction
            .report
            .settings
            .as_ref()
            .map_or(String::new(), |s| format!(
                "; {} lines, dx {:.4} um, {}",
                s.lines, s.dx_um, s.precision
            ))
    );

    match &args.out {
        Some(path) => {
            let file = std::fs::File::create(path)
                .with_context(|| format!("creating {}", path.display()))?;
            let mut w = std::io::BufWriter::new(file);
            prediction
                .write_csv(&mut w, args.components, &labels)
                .with_context(|| format!("writing {}", path.display()))?;
            w.flush()
                .with_context(|| format!("writing {}", path.display()))?;
        }
        None => {
            let stdout = std::io::stdout();
            let mut w = stdout.lock();
            prediction
                .write_csv(&mut w, args.components, &labels)
                .context("writing CSV to stdout")?;
            w.flush().context("writing CSV to stdout")?;
        }
    }
    if let Some(path) = &args.report {
        let report = CliReport {
            files: inputs
                .iter()
                .map(|i| i.path.display().to_string())
                .collect(),
            batches,
            read_and_tilt_s: read_and_tilt,
            prediction: &prediction.report,
        };
        let json = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_carry_azimuth_and_batch() {
        assert_eq!(
            parse_input("a.gsf").unwrap(),
            InputSpec {
                path: "a.gsf".into(),
                azimuth_deg: None,
                batch: None
            }
        );
        let s = parse_input("dir/b.gsf@90").unwrap();
        assert_eq!(
            (s.path, s.azimuth_deg, s.batch),
            (PathBuf::from("dir/b.gsf"), Some(90.0), None)
        );
        let s = parse_input("c@x.gsf@-45:head2").unwrap();
        assert_eq!(
            (s.path, s.azimuth_deg, s.batch.as_deref()),
            (PathBuf::from("c@x.gsf"), Some(-45.0), Some("head2"))
        );
        assert_eq!(
            parse_input("me@home.gsf").unwrap().path,
            PathBuf::from("me@home.gsf")
        );
        assert!(parse_input("@90").is_err());
        assert!(parse_input("a.gsf@90:").is_err());
        // The batch of an input without `:BATCH` is its resolved azimuth's.
        let given = afm::Azimuth::resolve(Some(90.0), Some(30.0));
        assert_eq!(
            parse_input("b.gsf@90").unwrap().batch_for(&given),
            "azimuth 90"
        );
        let file = afm::Azimuth::resolve(None, Some(30.0));
        assert_eq!(parse_input("b.gsf").unwrap().batch_for(&file), "azimuth 30");
        assert_eq!(parse_input("b.gsf@9:h").unwrap().batch_for(&file), "h");
    }

    /// Two NID files of one anisotropic surface, as a real instrument would record it: `a.nid`
    /// scanned along x (correlation length 1 um, `Rotation=0 °`) and `b.nid` scanned along y
    /// (3 um, `Rotation=90 °`), and `c.nid` with no rotation recorded.
    fn anisotropic_pair(dir: &std::path::Path) -> (String, String, String) {
        use crate::afm::nid::tests::image;
        use crate::physics::synth::gaussian_profiles;
        let (lines, points, length) = (24, 256, 20.0);
        let a = gaussian_profiles(0.03, 1.0, lines, points, length, 11);
        let b = gaussian_profiles(0.03, 3.0, lines, points, length, 12);
        let path = |n: &str| dir.join(n).display().to_string();
        std::fs::write(path("a.nid"), image(&a, length, Some(0.0))).unwrap();
        std::fs::write(path("b.nid"), image(&b, length, Some(90.0))).unwrap();
        std::fs::write(path("c.nid"), image(&b, length, None)).unwrap();
        (path("a.nid"), path("b.nid"), path("c.nid"))
    }

    fn inputs(specs: &[String]) -> Vec<InputSpec> {
        specs.iter().map(|s| parse_input(s).unwrap()).collect()
    }

    /// Φ(θl) at sample azimuth 0 as CSV text, for comparing whole predictions.
    fn predicted(sets: &[ProfileSet]) -> String {
        let req = PredictRequest {
            method: Method::Macf,
            theta_v: 24.6f64.to_radians(),
            theta_l: [-40.0f64, -24.6, -10.0, 5.0]
                .iter()
                .map(|d| d.to_radians())
                .collect(),
            wavelength: 0.5,
            index: material::lookup("al").unwrap().index_at(0.5).unwrap(),
            azimuths: vec![0.0],
            interpolation: physics::Interpolation::Linear,
            microfacet: microfacet::Params::default(),
            accuracy: physics::Accuracy::exact(),
        };
        let p = physics::predict(sets, &req).unwrap();
        let mut out = Vec::new();
        p.write_csv(&mut out, true, &["0".to_string()]).unwrap();
        String::from_utf8(out).unwrap()
    }

    /// A file recording a 90° scan angle, given without `@DEG`, is read exactly as the same
    /// file given as `FILE@90` (same profile sets: azimuth, batch and heights; so the same
    /// prediction), and differently from `FILE@0`: there its lines join the x-direction
    /// file's batch and azimuth, and the prediction at φ = 0 changes (the two directions of
    /// this anisotropic surface are 1 um and 3 um correlation lengths).
    #[test]
    fn an_input_without_azimuth_takes_the_files_scan_angle() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, _) = anisotropic_pair(dir.path());
        let progress = TermProgress::new();
        let (meta, meta_batches) = load(&inputs(&[a.clone(), b.clone()]), None, &progress).unwrap();
        let (at90, _) = load(&inputs(&[a.clone(), format!("{b}@90")]), None, &progress).unwrap();
        let (at0, at0_batches) =
            load(&inputs(&[a.clone(), format!("{b}@0")]), None, &progress).unwrap();
        assert_eq!(meta, at90);
        assert_eq!(
            (meta[1].azimuth, meta[1].batch.as_str()),
            (90f64.to_radians(), "azimuth 90")
        );
        assert_eq!(
            (meta[0].azimuth, meta[0].batch.as_str()),
            (0.0, "azimuth 0")
        );
        assert_eq!((at0[1].azimuth, at0[1].batch.as_str()), (0.0, "azimuth 0"));
        // One batch per resolved azimuth: two with the metadata, one when both are at 0.
        assert_eq!(meta_batches.len(), 2);
        assert_eq!(at0_batches.len(), 1);
        let b_report = &meta_batches
            .iter()
            .find(|r| r.batch == "azimuth 90")
            .unwrap()
            .azimuths[0];
        assert_eq!(b_report.azimuth.source, afm::AzimuthSource::ScanAngle);
        assert_eq!(b_report.text, "azimuth 90° from the file's scan angle");
        let (from_meta, from_at90, from_at0) =
            (predicted(&meta), predicted(&at90), predicted(&at0));
        assert_eq!(from_meta, from_at90);
        assert_ne!(from_meta, from_at0);
    }

    /// `@DEG` wins over the recorded angle (and is reported as given, with the file's angle
    /// kept for the warning); a file without a recorded angle takes 0°, said so.
    #[test]
    fn an_explicit_azimuth_overrides_the_scan_angle() {
        let dir = tempfile::tempdir().unwrap();
        let (_, b, c) = anisotropic_pair(dir.path());
        let progress = TermProgress::new();
        let (sets, batches) =
            load(&inputs(&[format!("{b}@45"), c.clone()]), None, &progress).unwrap();
        assert_eq!(
            (sets[0].azimuth, sets[0].batch.as_str()),
            (45f64.to_radians(), "azimuth 45")
        );
        assert_eq!(
            (sets[1].azimuth, sets[1].batch.as_str()),
            (0.0, "azimuth 0")
        );
        let by_file = |f: &str| {
            batches
                .iter()
                .flat_map(|r| &r.azimuths)
                .find(|a| a.file == f)
                .unwrap()
        };
        let given = by_file(&b);
        assert_eq!(given.azimuth.source, afm::AzimuthSource::Given);
        assert_eq!(given.azimuth.disagreement(), Some(90.0));
        assert_eq!(given.text, "azimuth 45° from FILE@DEG");
        let none = by_file(&c);
        assert_eq!(none.azimuth.source, afm::AzimuthSource::Default);
        assert_eq!(
            none.text,
            "azimuth default 0°, the file records no scan angle"
        );
    }

    /// Several files read in parallel (a 3-thread pool, files owning their buffers) give the
    /// same profile sets and batch statistics, bit for bit, as the one-file-at-a-time path
    /// (`afm::open`, the borrowed `screen_scan` that copies the heights, `finish_batch` per
    /// batch); and of two unreadable files the first in input order is the error.
    #[test]
    fn parallel_reading_gives_the_sequential_batches() {
        use crate::physics::synth;
        let dir = tempfile::tempdir().unwrap();
        let (rows, points, length) = (24, 128, 10.0);
        let mut specs = Vec::new();
        for f in 0..5u64 {
            let mut z = synth::gaussian_profiles(0.05, 0.8, rows, points, length, 40 + f);
            synth::add_drift(&mut z, 0.1, 50 + f);
            synth::add_tilt(&mut z, 0.003, length / points as f64);
            // Heights in nm (so the conversion to um scales them); file 1 has a masked point,
            // file 3 a row clipped at the scan's maximum.
            let mut data: Vec<f64> = z.concat().iter().map(|v| v * 1000.0).collect();
            if f == 1 {
                data[5 * points + 7] = f64::NAN;
            }
            if f == 3 {
                let top = data.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 1.0;
                data[9 * points..9 * points + 4].fill(top);
            }
            let ch = afm::Channel {
                name: "Height".into(),
                unit: "nm".into(),
                nx: points,
                ny: rows,
                size_x: length,
                size_y: 2.0,
                xy_unit: "um".into(),
                data,
            };
            let path = dir.path().join(format!("s{f}.gsf"));
            afm::gsf::save(&path, &ch).unwrap();
            // Files 0–2 at azimuth 0 (one batch), 3–4 in a batch of their own at 90°.
            let az = if f < 3 { "@0" } else { "@90:other" };
            specs.push(format!("{}{az}", path.display()));
        }
        let files = inputs(&specs);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let (sets, reports) = pool
            .install(|| load(&files, None, &TermProgress::new()))
            .unwrap();
        // The sequential reference.
        let mut by_batch: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        let mut scans = Vec::new();
        for (i, input) in files.iter().enumerate() {
            let name = input.path.display().to_string();
            let scan = afm::open(&input.path).unwrap();
            let azimuth = afm::Azimuth::resolve(input.azimuth_deg, scan.scan_angle_deg);
            let batch = input.batch_for(&azimuth);
            let input = afm::batch::BatchInput {
                label: name,
                azimuth_rad: azimuth.deg.to_radians(),
                channel: scan.height_channel(None).unwrap(),
            };
            scans.push(Some(afm::batch::screen_scan(&batch, &input).unwrap()));
            by_batch.entry(batch).or_default().push(i);
        }
        assert_eq!(reports.len(), 2);
        for ((batch, idx), report) in by_batch.into_iter().zip(&reports) {
            let want = afm::batch::finish_batch(
                &batch,
                idx.iter().map(|&i| scans[i].take().unwrap()).collect(),
            );
            assert_eq!(report.batch, batch);
            assert_eq!(report.stats, want.stats);
            for (&i, set) in idx.iter().zip(&want.sets) {
                assert_eq!(&sets[i], set);
            }
        }
        assert_eq!(reports[0].stats.lines_total, 3 * rows);
        assert_eq!(reports[0].stats.lines, 3 * rows - 1);
        assert_eq!(reports[1].stats.lines, 2 * rows - 1);
        // Errors: the first unreadable file in input order is named.
        let bad = inputs(&[
            specs[0].clone(),
            dir.path().join("missing-a.gsf").display().to_string(),
            dir.path().join("missing-b.gsf").display().to_string(),
        ]);
        let e = pool
            .install(|| load(&bad, None, &TermProgress::new()))
            .unwrap_err();
        assert!(format!("{e:#}").contains("missing-a.gsf"), "{e:#}");
    }

    #[test]
    fn sweeps_are_inclusive_and_exact() {
        let v = parse_sweep("-60:10:0.5").unwrap();
        assert_eq!(v.len(), 141);
        assert_eq!((v[0], v[120], v[140]), (-60.0, 0.0, 10.0));
        assert_eq!(parse_sweep("5").unwrap(), vec![5.0]);
        assert_eq!(parse_sweep("10:0:-5").unwrap(), vec![10.0, 5.0, 0.0]);
        assert!(parse_sweep("0:10:-1").is_err());
        assert!(parse_sweep("0:10").is_err());
        assert!(parse_sweep("a:1:1").is_err());
    }
}

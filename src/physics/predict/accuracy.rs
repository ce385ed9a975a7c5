//! The discretisation choices of a prediction ([`Accuracy`], one serde-able struct carried
//! whole by the CLI, the API and the queue), their resolution against the data into concrete
//! [`Settings`] ([`resolve`]), and what the report says about error and omissions
//! ([`ErrorEstimate`], [`LeftOut`]).
//!
//! Every knob has an `auto` default that leaves out what the scene does not need; `exact`
//! turns every shortcut off (native spacing, every line, f64, the automatic bandlimit, hz
//! sampling under today's proven 1e-9 bound). The automatic choices are a-priori (from the
//! heights, before any transform); the report's error figures are a-posteriori
//! (jackknife and Richardson, see [`super::error`]).

use super::request::PhysicsError;
use crate::physics::ProfileSet;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// How the lines are resampled along their length before the transforms.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Resample {
    /// Keep every `f`-th sample, with the largest `f` the phase sampling and the MACF decay at
    /// the highest requested hz allow (see [`auto_stride`]).
    #[default]
    Auto,
    /// The measured spacing.
    Native,
    /// The integer stride whose spacing is closest to (not above, unless the native spacing
    /// already is) this many um.
    Um(f64),
}

/// How the autocorrelation sums are sampled in hz.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum HzSampling {
    /// Chebyshev nodes in q = 2k hz, interpolated under this proven bound on every MACF value
    /// (per-hz transforms when they are fewer).
    Tolerance(f64),
    /// One set of line transforms per distinct hz.
    PerHz,
}

impl Default for HzSampling {
    fn default() -> Self {
        HzSampling::Tolerance(DEFAULT_HZ_TOLERANCE)
    }
}

/// Today's interpolation bound in hz, far below the MACF's estimation noise (~1e-3).
pub const DEFAULT_HZ_TOLERANCE: f64 = 1e-9;

/// Where the diffuse MACF slices are truncated.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Bandlimit {
    /// The first lag where |r − c| increases (thesis §8.4.2).
    #[default]
    Auto,
    /// A fixed support radius, um.
    Um(f64),
    /// A factor on the automatic bandlimit.
    Factor(f64),
}

/// Floating-point precision of the line transforms (the sums are always accumulated in f64).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 when its rounding stays far below the error budget (see [`resolve`]), else f64.
    #[default]
    Auto,
    F64,
    F32,
}

/// The discretisation knobs of a prediction (issue "error against run time"). `Default` is the
/// automatic choice of each; [`Accuracy::exact`] is today's full computation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Accuracy {
    /// Lines used in total: all (`None`) or this many, an evenly spaced deterministic subset
    /// spread over the sets in proportion to their lines.
    pub lines: Option<usize>,
    /// Resampling along the lines: `"auto"`, `"native"` or a spacing in um.
    pub dx: Resample,
    /// hz sampling: a bound (number) or `"per-hz"`.
    pub hz: HzSampling,
    /// Zero padding: FFT length ≥ `padding` × points (≥ 2, so the correlation is linear).
    pub padding: f64,
    /// `"auto"`, `{"um": R}` or `{"factor": F}`.
    pub bandlimit: Bandlimit,
    pub precision: Precision,
    /// Cheapest settings whose estimated relative NRMSE stays below this percentage.
    pub tolerance_pct: Option<f64>,
    /// Every shortcut off; the other knobs are ignored except `error_blocks`.
    pub exact: bool,
    /// Blocks of lines for the jackknife error estimate (0: no statistical error estimate).
    /// The plateau decision jackknifes its tail levels over the same blocks (over the default
    /// count when this is 0; with fewer than `macf::MIN_JACKKNIFE_BLOCKS` it uses the tails'
    /// own standard errors).
    pub error_blocks: usize,
}

impl Default for Accuracy {
    fn default() -> Self {
        Accuracy {
            lines: None,
            dx: Resample::Auto,
            hz: HzSampling::default(),
            padding: 2.0,
            bandlimit: Bandlimit::Auto,
            precision: Precision::Auto,
            tolerance_pct: None,
            exact: false,
            error_blocks: DEFAULT_ERROR_BLOCKS,
        }
    }
}

/// Jackknife blocks by default: 16 leave-one-out replicates give a standard error with 15
/// degrees of freedom (a ±2σ band then covers ~94 % of a normal estimate, not ~91 % as with 8),
/// and the replicates cost only the cheap later stages.
pub const DEFAULT_ERROR_BLOCKS: usize = 16;

impl Accuracy {
    /// Today's full computation: every shortcut off.
    pub fn exact() -> Self {
        Accuracy {
            exact: true,
            dx: Resample::Native,
            precision: Precision::F64,
            ..Accuracy::default()
        }
    }

    /// Checks the numbers; the CLI and the API report the field by name.
    pub(crate) fn validate(&self) -> Result<(), PhysicsError> {
        let bad = |field, why: String| Err(PhysicsError::BadRequest { field, why });
        if self.lines == Some(0) {
            return bad("accuracy.lines", "must be at least 1".into());
        }
        if let Resample::Um(v) = self.dx
            && !(v.is_finite() && v > 0.0)
        {
            return bad(
                "accuracy.dx",
                format!("must be a positive spacing in um, got {v}"),
            );
        }
        if let HzSampling::Tolerance(v) = self.hz
            && !(v.is_finite() && v > 0.0 && v < 1.0)
        {
            return bad(
                "accuracy.hz",
                format!(
                    "tolerance must lie in (0, 1), got {v} (use \"per-hz\" for direct transforms)"
                ),
            );
        }
        if !(self.padding.is_finite() && (2.0..=64.0).contains(&self.padding)) {
            return bad(
                "accuracy.padding",
                format!(
                    "must lie in [2, 64] (below 2 the correlation wraps around), got {}",
                    self.padding
                ),
            );
        }
        match self.bandlimit {
            Bandlimit::Um(v) if !(v.is_finite() && v > 0.0) => {
                return bad(
                    "accuracy.bandlimit",
                    format!("length must be positive, got {v}"),
                );
            }
            Bandlimit::Factor(v) if !(v.is_finite() && v > 0.0 && v <= 100.0) => {
                return bad(
                    "accuracy.bandlimit",
                    format!("factor must lie in (0, 100], got {v}"),
                );
            }
            _ => {}
        }
        if let Some(t) = self.tolerance_pct
            && !(t.is_finite() && t > 0.0 && t <= 100.0)
        {
            return bad(
                "accuracy.tolerance_pct",
                format!("must be a percentage in (0, 100], got {t}"),
            );
        }
        if self.error_blocks == 1 || self.error_blocks > 1024 {
            return bad(
                "accuracy.error_blocks",
                format!("must be 0 (off) or 2..=1024, got {}", self.error_blocks),
            );
        }
        Ok(())
    }
}

/// The concrete choices of one run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Settings {
    /// Lines analysed (after the subset).
    pub lines: usize,
    /// Stride along the lines (1: native spacing).
    pub stride: usize,
    /// Spacing analysed, um (the finest over the sets).
    pub dx_um: f64,
    /// `None`: per-hz transforms; else the hz interpolation bound.
    pub hz_tolerance: Option<f64>,
    pub padding: f64,
    #[serde(serialize_with = "ser_display")]
    pub bandlimit: Bandlimit,
    /// "f64" or "f32".
    pub precision: &'static str,
    pub error_blocks: usize,
}

/// One shortcut taken or term left out, for the report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LeftOut {
    /// Short name: `resampling`, `lines`, `hz_interpolation`, `precision`, `coherent_term`,
    /// `hz_not_requested`, `modulated_lines`.
    pub what: String,
    /// What was done, in words with the numbers.
    pub detail: String,
    /// Estimated relative NRMSE it adds (fraction of the curve's peak), when known.
    pub error: Option<f64>,
    /// Estimated wall time it saved, s.
    pub saved_s: Option<f64>,
}

/// The error estimate of a prediction, as relative NRMSE (RMS over the predicted angles and
/// azimuths, divided by the curve's peak).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ErrorEstimate {
    /// Statistical part: jackknife over blocks of lines (`None` when it could not be formed).
    pub statistical: Option<f64>,
    /// How the statistical part was formed (blocks, replicates).
    pub statistical_method: String,
    /// Discretisation parts, one per shortcut or approximation that can be estimated.
    pub discretisation: Vec<DiscretisationPart>,
    /// Root-sum-square of all parts.
    pub total: f64,
}

/// One estimated discretisation error.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DiscretisationPart {
    /// `lag_sampling`, `bandlimit`, `cusp_model`, `hz_interpolation`, `precision`, `coherent_term`.
    pub what: String,
    /// Relative NRMSE.
    pub error: f64,
    /// How it was estimated.
    pub method: String,
}

/// Largest stride considered by [`auto_stride`].
const MAX_STRIDE: usize = 64;
/// Fewest points a resampled line keeps: the MACF needs lags up to half the line and a tail.
const MIN_RESAMPLED_POINTS: usize = 128;
/// `auto` resampling keeps the MACF above `exp(−MAX_DECAY_PER_SAMPLE)` at one resampled lag
/// at the highest hz (its decay spans ≥ ~2 samples), so the piecewise-linear MACF and the
/// trapezoid projection keep their second-order accuracy; calibrated by `gonio bench accuracy`.
const MAX_DECAY_PER_SAMPLE: f64 = 0.125;
/// ... and no more than this fraction of resampled steps may change the phase by > π/2.
const MAX_FRACTION_ABOVE_HALF_PI: f64 = 1e-4;
/// ... and the highest requested |u| stays below this fraction of the resampled Nyquist π/dx.
const MAX_NYQUIST_FRACTION: f64 = 0.5;
/// Lines examined for the a-priori choice (evenly spaced; the choice is a statistic).
const PILOT_LINES: usize = 64;

/// The stride `auto` resampling chooses: the largest `f ≤ MAX_STRIDE` with, at spacing
/// `f·dx` and the highest requested `q = 2k hz`, (1) the mean phase-increment variance
/// `q² E[Δz²]/2 ≤ MAX_DECAY_PER_SAMPLE` (for a Gaussian-increment surface
/// `|r(f dx)| = exp(−q² D(f dx)/2)` with D the height structure function), (2) at most
/// `MAX_FRACTION_ABOVE_HALF_PI` of the increments turning the phase by more than π/2, (3)
/// the highest requested |u| below `MAX_NYQUIST_FRACTION · π/(f dx)`, and (4) at least
/// `MIN_RESAMPLED_POINTS` points per line. Returns 1 when nothing coarser qualifies.
pub(crate) fn auto_stride(sets: &[ProfileSet], q_max: f64, u_max: f64) -> usize {
    let Some(min_points) = sets.iter().map(ProfileSet::points).min() else {
        return 1;
    };
    let dx = sets.iter().map(ProfileSet::dx).fold(0.0, f64::max);
    let total: usize = sets.iter().map(ProfileSet::len).sum();
    let every = (total / PILOT_LINES).max(1);
    let pilot: Vec<&[f64]> = sets
        .iter()
        .flat_map(ProfileSet::lines)
        .step_by(every)
        .collect();
    let ok = |f: usize| -> bool {
        if min_points / f < MIN_RESAMPLED_POINTS {
            return false;
        }
        if u_max * f as f64 * dx > MAX_NYQUIST_FRACTION * std::f64::consts::PI {
            return false;
        }
        let (mut sum_sq, mut above, mut n) = (0.0, 0usize, 0usize);
        let limit = std::f64::consts::FRAC_PI_2 / q_max;
        for line in &pilot {
            for i in (f..line.len()).step_by(f) {
                let d = line[i] - line[i - f];
                sum_sq += d * d;
                above += usize::from(d.abs() > limit);
                n += 1;
            }
        }
        if n == 0 {
            return false;
        }
        let decay = q_max * q_max * (sum_sq / n as f64) / 2.0;
        decay <= MAX_DECAY_PER_SAMPLE && (above as f64) <= MAX_FRACTION_ABOVE_HALF_PI * n as f64
    };
    // The criteria grow monotonically with f for any realistic surface; take the largest
    // qualifying stride below the first failure.
    let mut best = 1;
    for f in 2..=MAX_STRIDE {
        if ok(f) {
            best = f;
        } else {
            break;
        }
    }
    best
}

/// The integer stride whose spacing is closest to `target` um from below (1 when `target`
/// is finer than the native spacing).
pub(crate) fn stride_for(dx: f64, target: f64) -> usize {
    ((target / dx) * (1.0 + 1e-9)).floor().max(1.0) as usize
}

/// The rounding of an f32 line transform relative to r(0) = 1: a few units of f32 epsilon
/// times log2 of the FFT length (rustfft's error growth), with a safety factor of 4.
pub(crate) fn f32_macf_error(fft_len: usize) -> f64 {
    4.0 * f32::EPSILON as f64 * (fft_len.max(2) as f64).log2()
}

/// f32 is used under `auto` only if its MACF rounding, relative to the diffuse part (1 − c),
/// stays below this: far below the estimation noise of any realistic scan.
pub(crate) const F32_MAX_RELATIVE: f64 = 1e-4;

// ---- text forms (CLI flags, JSON) ----

impl fmt::Display for Resample {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Resample::Auto => write!(f, "auto"),
            Resample::Native => write!(f, "native"),
            Resample::Um(v) => write!(f, "{v}"),
        }
    }
}

impl FromStr for Resample {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "auto" => Ok(Resample::Auto),
            "native" | "exact" => Ok(Resample::Native),
            t => t
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0)
                .map(Resample::Um)
                .ok_or_else(|| format!("{t:?}: expected auto, native or a spacing in um")),
        }
    }
}

impl fmt::Display for HzSampling {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            HzSampling::Tolerance(v) => write!(f, "{v:e}"),
            HzSampling::PerHz => write!(f, "per-hz"),
        }
    }
}

impl FromStr for HzSampling {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "per-hz" | "direct" | "0" => Ok(HzSampling::PerHz),
            t => t
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0 && *v < 1.0)
                .map(HzSampling::Tolerance)
                .ok_or_else(|| format!("{t:?}: expected per-hz or a tolerance in (0, 1)")),
        }
    }
}

impl fmt::Display for Bandlimit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Bandlimit::Auto => write!(f, "auto"),
            Bandlimit::Um(v) => write!(f, "{v}um"),
            Bandlimit::Factor(v) => write!(f, "x{v}"),
        }
    }
}

impl FromStr for Bandlimit {
    type Err = String;
    /// `auto`, `3.5um` (a length), `x1.5` (a factor on the automatic one).
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let num = |v: &str| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v > 0.0)
        };
        if t == "auto" {
            return Ok(Bandlimit::Auto);
        }
        if let Some(v) = t.strip_suffix("um").and_then(num) {
            return Ok(Bandlimit::Um(v));
        }
        if let Some(v) = t.strip_prefix('x').and_then(num) {
            return Ok(Bandlimit::Factor(v));
        }
        Err(format!(
            "{t:?}: expected auto, a length like 3.5um or a factor like x1.5"
        ))
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Precision::Auto => "auto",
            Precision::F64 => "f64",
            Precision::F32 => "f32",
        })
    }
}

impl FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "auto" => Ok(Precision::Auto),
            "f64" => Ok(Precision::F64),
            "f32" => Ok(Precision::F32),
            t => Err(format!("{t:?}: expected auto, f64 or f32")),
        }
    }
}

fn ser_display<T: fmt::Display, S: Serializer>(v: &T, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(v)
}

/// JSON form of a knob that is a keyword or a number: strings go through `FromStr`, numbers
/// through `from_number`.
#[derive(Deserialize)]
#[serde(untagged)]
enum KeywordOrNumber {
    Number(f64),
    Text(String),
}

impl Serialize for Resample {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Resample::Um(v) => s.serialize_f64(*v),
            other => s.collect_str(other),
        }
    }
}

impl<'de> Deserialize<'de> for Resample {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match KeywordOrNumber::deserialize(d)? {
            KeywordOrNumber::Number(v) => Ok(Resample::Um(v)),
            // JSON spells a spacing as a number; strings are the keywords, exactly (the API
            // schema says so, and a lenient parse would accept what the schema refuses).
            KeywordOrNumber::Text(t) => match t.as_str() {
                "auto" => Ok(Resample::Auto),
                "native" | "exact" => Ok(Resample::Native),
                _ => Err(serde::de::Error::custom(format!(
                    "dx {t:?}: expected \"auto\", \"native\" or a spacing in um as a number"
                ))),
            },
        }
    }
}

impl Serialize for HzSampling {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            HzSampling::Tolerance(v) => s.serialize_f64(*v),
            HzSampling::PerHz => s.serialize_str("per-hz"),
        }
    }
}

impl<'de> Deserialize<'de> for HzSampling {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match KeywordOrNumber::deserialize(d)? {
            KeywordOrNumber::Number(0.0) => Ok(HzSampling::PerHz),
            KeywordOrNumber::Number(v) => Ok(HzSampling::Tolerance(v)),
            KeywordOrNumber::Text(t) => match t.as_str() {
                "per-hz" | "direct" => Ok(HzSampling::PerHz),
                _ => Err(serde::de::Error::custom(format!(
                    "hz {t:?}: expected \"per-hz\" or a tolerance in (0, 1) as a number"
                ))),
            },
        }
    }
}

impl Serialize for Bandlimit {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Bandlimit {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match KeywordOrNumber::deserialize(d)? {
            KeywordOrNumber::Number(v) => Ok(Bandlimit::Um(v)),
            KeywordOrNumber::Text(t) => bandlimit_json(&t).map_err(serde::de::Error::custom),
        }
    }
}

/// The JSON string form of a bandlimit, exactly: `auto`, `<decimal>um` or `x<decimal>` with a
/// plain decimal (digits and at most one point; no sign, exponent or spaces), as the API
/// schema's pattern states; the CLI's parse ([`Bandlimit::from_str`]) is more forgiving.
fn bandlimit_json(t: &str) -> Result<Bandlimit, String> {
    let decimal = |v: &str| {
        let digits = v.chars().filter(char::is_ascii_digit).count();
        let points = v.chars().filter(|&c| c == '.').count();
        (digits > 0 && digits + points == v.len() && points <= 1)
            .then(|| v.parse::<f64>().ok())
            .flatten()
    };
    if t == "auto" {
        return Ok(Bandlimit::Auto);
    }
    if let Some(v) = t.strip_suffix("um").and_then(decimal) {
        return Ok(Bandlimit::Um(v));
    }
    if let Some(v) = t.strip_prefix('x').and_then(decimal) {
        return Ok(Bandlimit::Factor(v));
    }
    Err(format!(
        "bandlimit {t:?}: expected \"auto\", a length like \"3.5um\", a factor like \"x1.5\", or a length in um as a number"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_strings_are_the_documented_forms_exactly() {
        let a = |j: &str| serde_json::from_str::<Accuracy>(j);
        assert_eq!(a(r#"{"dx": "native"}"#).unwrap().dx, Resample::Native);
        assert_eq!(a(r#"{"dx": 0.25}"#).unwrap().dx, Resample::Um(0.25));
        assert!(
            a(r#"{"dx": "0.25"}"#).is_err(),
            "a spacing is a number in JSON"
        );
        assert!(a(r#"{"dx": " auto"}"#).is_err());
        assert_eq!(a(r#"{"hz": "per-hz"}"#).unwrap().hz, HzSampling::PerHz);
        assert!(a(r#"{"hz": "1e-6"}"#).is_err());
        assert_eq!(
            a(r#"{"bandlimit": ".5um"}"#).unwrap().bandlimit,
            Bandlimit::Um(0.5)
        );
        assert_eq!(
            a(r#"{"bandlimit": "x2."}"#).unwrap().bandlimit,
            Bandlimit::Factor(2.0)
        );
        for bad in [
            "3e2um", "x 2", "-1um", "x+2", "um", "x", "3.5 um", "1.2.3um", "AUTO",
        ] {
            assert!(a(&format!(r#"{{"bandlimit": "{bad}"}}"#)).is_err(), "{bad}");
        }
    }

    #[test]
    fn knobs_round_trip_through_json_and_text() {
        let a = Accuracy {
            lines: Some(256),
            dx: Resample::Um(0.1),
            hz: HzSampling::PerHz,
            padding: 4.0,
            bandlimit: Bandlimit::Factor(1.5),
            precision: Precision::F32,
            tolerance_pct: Some(2.0),
            exact: false,
            error_blocks: 8,
        };
        let json = serde_json::to_string(&a).unwrap();
        let back: Accuracy = serde_json::from_str(&json).unwrap();
        assert_eq!(back, a, "{json}");
        let partial: Accuracy =
            serde_json::from_str(r#"{"dx": "auto", "bandlimit": "3um", "hz": 1e-6}"#).unwrap();
        assert_eq!(partial.bandlimit, Bandlimit::Um(3.0));
        assert_eq!(partial.hz, HzSampling::Tolerance(1e-6));
        assert_eq!(partial.error_blocks, DEFAULT_ERROR_BLOCKS);
        assert!(serde_json::from_str::<Accuracy>(r#"{"dx": "coarse"}"#).is_err());
        assert!(serde_json::from_str::<Accuracy>(r#"{"speed": 1}"#).is_err());
        assert_eq!("x2".parse::<Bandlimit>().unwrap(), Bandlimit::Factor(2.0));
        assert!("2".parse::<Bandlimit>().is_err());
        assert_eq!("native".parse::<Resample>().unwrap(), Resample::Native);
        assert_eq!("per-hz".parse::<HzSampling>().unwrap(), HzSampling::PerHz);
    }

    #[test]
    fn bad_knobs_name_their_field() {
        let cases = [
            (
                Accuracy {
                    padding: 1.5,
                    ..Accuracy::default()
                },
                "accuracy.padding",
            ),
            (
                Accuracy {
                    lines: Some(0),
                    ..Accuracy::default()
                },
                "accuracy.lines",
            ),
            (
                Accuracy {
                    error_blocks: 1,
                    ..Accuracy::default()
                },
                "accuracy.error_blocks",
            ),
            (
                Accuracy {
                    tolerance_pct: Some(-1.0),
                    ..Accuracy::default()
                },
                "accuracy.tolerance_pct",
            ),
            (
                Accuracy {
                    bandlimit: Bandlimit::Factor(0.0),
                    ..Accuracy::default()
                },
                "accuracy.bandlimit",
            ),
        ];
        for (a, field) in cases {
            match a.validate() {
                Err(PhysicsError::BadRequest { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        assert!(Accuracy::default().validate().is_ok());
        assert!(Accuracy::exact().validate().is_ok());
    }

    #[test]
    fn auto_stride_follows_the_phase_decay() {
        // Gaussian surface σ = 0.25, T = 2.5 (rms slope s = √2 σ/T = 0.141) at dx = 80/4096
        // um: q² s² (f dx)²/2 ≤ 1/8 at q = 24 rad/um gives f dx ≤ 0.147 um, f = 7.
        let (points, length) = (4096, 80.0);
        let lines = crate::physics::synth::gaussian_profiles(0.25, 2.5, 64, points, length, 3);
        let set = ProfileSet::new("g", 0.0, "b", length / points as f64, &lines).unwrap();
        let f = auto_stride(std::slice::from_ref(&set), 24.0, 3.0);
        assert!((6..=8).contains(&f), "stride {f}");
        // A coarse requested |u| caps it at the Nyquist margin: u f dx ≤ π/2.
        let capped = auto_stride(std::slice::from_ref(&set), 24.0, 40.0);
        assert_eq!(capped, 2);
        // Steep: no resampling.
        assert_eq!(auto_stride(std::slice::from_ref(&set), 200.0, 3.0), 1);
        assert_eq!(stride_for(0.02, 0.1), 5);
        assert_eq!(stride_for(0.02, 0.01), 1);
    }
}

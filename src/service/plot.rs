//! Plots of predicted and measured flux versus θl, as SVG or PNG (plotters, with the bundled
//! DejaVu Sans so output is the same on every machine).
//!
//! The y axis is logarithmic by default ([`Scale::Log`]: in-plane reflectance spans decades
//! between the specular peak and the wings) or linear. A log axis is drawn as a linear axis of
//! log10(y), so its ticks are exactly the ones [`log_ticks`] picks: whole decades (every
//! second or third decade on a very tall range, so labels never crowd), with 2× and 5× added
//! when the range is under two decades; labels are `10ⁿ` ([`tick_label`]). A linear axis takes
//! 1-2-5 steps ([`linear_ticks`]). Both draw a light grid at the ticks (and at the 2…9
//! multiples of a log axis); a series may carry an error band (measured points: Φ ± σ), shaded
//! and named in the legend. The dashboard's in-page plots use the same tick rules.

use super::{Result as ServiceResult, ServiceError};
use crate::instrument::camera::hdr::{IntensityMap, Roi, Site};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::sync::Once;

/// Licence: `fonts/LICENSE-DejaVu.txt` (Bitstream Vera licence, DejaVu changes public domain).
static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");
/// The family name the bundled font is registered under (shared with other plot writers).
pub(crate) const FAMILY: &str = "sans-serif";

/// Registers the bundled font once per process (shared with other plot writers).
pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            tracing::error!("bundled plot font failed to load; plot labels will be missing");
        }
    });
}

/// One curve or point set, θl in degrees.
pub struct Series {
    pub label: String,
    pub theta_l_deg: Vec<f64>,
    pub values: Vec<f64>,
    /// Drawn as markers (measurements) instead of a line (predictions).
    pub points: bool,
    /// Lower and upper edge of an error band at each angle (same length as `values`).
    pub band: Option<(Vec<f64>, Vec<f64>)>,
}

pub struct PlotSpec {
    pub title: String,
    /// Quantity and unit of the y axis, e.g. "Φ (counts/s)".
    pub y_label: String,
    pub series: Vec<Series>,
    pub scale: Scale,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlotFormat {
    Svg,
    Png,
}

/// How the y axis maps values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Scale {
    #[default]
    Log,
    Linear,
}

const SIZE: (u32, u32) = (900, 600);
/// At most this many labelled ticks on an axis.
const MAX_TICKS: usize = 8;
/// A log axis shows at most this many decades below the highest value (the far wings are noise).
const MAX_DECADES: f64 = 10.0;

#[derive(Debug, thiserror::Error)]
#[error("plot: {0}")]
pub struct PlotError(String);

fn err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError(e.to_string())
}

/// Labelled ticks of a log axis over `[lo, hi]` (0 < lo ≤ hi): the powers of ten in range,
/// every `n`-th decade when there are more than [`MAX_TICKS`]; under two decades, the 2× and
/// 5× multiples too; and where those still give fewer than three labels (a factor of about 2.5
/// or less), the 1-2-5 ticks of a linear axis instead. Ascending.
pub fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    if !(lo > 0.0 && hi >= lo && hi.is_finite()) {
        return Vec::new();
    }
    let eps = 1e-9;
    let k0 = (lo.log10() - eps).ceil() as i32;
    let k1 = (hi.log10() + eps).floor() as i32;
    let decades = (k1 - k0 + 1).max(0) as usize;
    let step = decades.div_ceil(MAX_TICKS).max(1);
    let mut out: Vec<f64> = (k0..=k1)
        .filter(|k| ((k - k0) as usize).is_multiple_of(step))
        .map(|k| 10f64.powi(k))
        .collect();
    if k1 - k0 < 2 {
        for k in (k0 - 1)..=k1 {
            for m in [2.0, 5.0] {
                let v = m * 10f64.powi(k);
                if v >= lo * (1.0 - eps) && v <= hi * (1.0 + eps) {
                    out.push(v);
                }
            }
        }
        out.sort_by(f64::total_cmp);
    }
    if out.len() < 3 {
        // Narrower than the 2× and 5× multiples can label (a factor of about 2.5 or less):
        // the 1-2-5 ticks of a linear axis over the same range, which on so short a log axis
        // are as evenly spaced to the eye.
        let lin: Vec<f64> = linear_ticks(lo, hi, 4)
            .into_iter()
            .filter(|v| *v > 0.0 && *v >= lo * (1.0 - eps) && *v <= hi * (1.0 + eps))
            .collect();
        if lin.len() > out.len() {
            out = lin;
        }
    }
    out
}

/// Minor grid lines of a log axis: 2…9 × 10ⁿ inside `[lo, hi]`, when the axis spans at most
/// six decades (more would be a grey wash).
pub fn log_minor(lo: f64, hi: f64) -> Vec<f64> {
    if !(lo > 0.0 && hi > lo) || (hi / lo).log10() > 6.0 {
        return Vec::new();
    }
    let k0 = lo.log10().floor() as i32;
    let k1 = hi.log10().ceil() as i32;
    (k0..=k1)
        .flat_map(|k| (2..10).map(move |m| f64::from(m) * 10f64.powi(k)))
        .filter(|v| *v >= lo && *v <= hi)
        .collect()
}

/// About `n` ticks of a linear axis over `[lo, hi]` at the 1, 2 or 5 × 10ⁿ step nearest
/// `(hi − lo) / n`, ascending.
pub fn linear_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = hi - lo;
    if !(span > 0.0 && span.is_finite()) || n == 0 {
        return if lo.is_finite() { vec![lo] } else { Vec::new() };
    }
    let raw = span / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    // The 1, 2, 5 or 10 × 10ⁿ step nearest the raw one (by ratio).
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .min_by(|a, b| (a / raw).ln().abs().total_cmp(&(b / raw).ln().abs()))
        .unwrap_or(mag);
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last)
        .map(|i| {
            let v = i as f64 * step;
            if v.abs() < step * 1e-9 { 0.0 } else { v }
        })
        .collect()
}

fn superscript(n: i32) -> String {
    n.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '0' => '⁰',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            '4' => '⁴',
            '5' => '⁵',
            '6' => '⁶',
            '7' => '⁷',
            '8' => '⁸',
            _ => '⁹',
        })
        .collect()
}

/// Label of a tick value: `10ⁿ` or `m×10ⁿ` on a log axis; on a linear axis plain digits
/// (at most four significant), and `m×10ⁿ` beyond 10⁵ or below 10⁻³.
pub fn tick_label(v: f64, scale: Scale) -> String {
    if v == 0.0 {
        return "0".into();
    }
    // The exponent of v; the nudge keeps log10(1e-3) = -2.9999… from landing a decade low.
    let k = (v.abs().log10() + 1e-12).floor() as i32;
    let m = v / 10f64.powi(k);
    let exp = |m: f64| {
        let m = (m * 1000.0).round() / 1000.0;
        if scale == Scale::Linear {
            format!("{m}×10{}", superscript(k)).replace('-', "−")
        } else if (m - 1.0).abs() < 1e-9 {
            format!("10{}", superscript(k))
        } else if (m + 1.0).abs() < 1e-9 {
            format!("−10{}", superscript(k))
        } else {
            format!("{m}×10{}", superscript(k))
        }
    };
    match scale {
        Scale::Log => exp(m),
        Scale::Linear if !(-3..5).contains(&k) => exp(m),
        Scale::Linear => {
            let digits = (3 - k).max(0) as usize;
            let s = format!("{v:.digits$}");
            let s = if s.contains('.') {
                s.trim_end_matches('0').trim_end_matches('.').to_string()
            } else {
                s
            };
            s.replace('-', "−")
        }
    }
}

/// The y range shown: a log axis from the decade below the lowest positive value (at most
/// [`MAX_DECADES`] below the highest) to the decade above the highest; a linear one from 0
/// (or the lowest value, if negative) to 5 % above the highest.
fn y_range(values: &[f64], scale: Scale) -> (f64, f64) {
    match scale {
        Scale::Log => {
            let pos = values.iter().copied().filter(|v| *v > 0.0 && v.is_finite());
            let hi = pos.clone().fold(f64::MIN_POSITIVE, f64::max);
            let lo = pos.fold(hi, f64::min).max(hi * 10f64.powf(-MAX_DECADES));
            let (mut lo, mut hi) = (
                10f64.powf(lo.log10().floor()),
                10f64.powf(hi.log10().ceil()),
            );
            if hi <= lo {
                lo /= 10.0;
                hi *= 10.0;
            }
            (lo, hi)
        }
        Scale::Linear => {
            let fin = values.iter().copied().filter(|v| v.is_finite());
            let hi = fin.clone().fold(f64::NEG_INFINITY, f64::max);
            let lo = fin.fold(0.0, f64::min);
            if hi > lo {
                (lo, hi * 1.05)
            } else {
                (lo, lo + 1.0)
            }
        }
    }
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, spec: &PlotSpec) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let scale = spec.scale;
    let all: Vec<f64> = spec
        .series
        .iter()
        .flat_map(|s| {
            let band = s.band.iter().flat_map(|(lo, hi)| lo.iter().chain(hi));
            s.values.iter().chain(band).copied()
        })
        .collect();
    let (ylo, yhi) = y_range(&all, scale);
    // A log axis is a linear axis of log10(y): ticks and data are mapped the same way.
    let to_axis = move |v: f64| match scale {
        Scale::Log => v.max(ylo).log10(),
        Scale::Linear => v,
    };
    let (major, minor) = match scale {
        Scale::Log => (log_ticks(ylo, yhi), log_minor(ylo, yhi)),
        Scale::Linear => (linear_ticks(ylo, yhi, MAX_TICKS - 2), Vec::new()),
    };
    let xs = || {
        spec.series
            .iter()
            .flat_map(|s| s.theta_l_deg.iter().copied())
    };
    let xmin = xs().fold(f64::INFINITY, f64::min);
    let xmax = xs().fold(f64::NEG_INFINITY, f64::max);
    let (xlo, xhi) = if xmin < xmax {
        (xmin, xmax)
    } else {
        (-90.0, 90.0)
    };
    let x_ticks = linear_ticks(xlo, xhi, MAX_TICKS + 2);
    let mut chart = ChartBuilder::on(&root)
        .caption(&spec.title, (FAMILY, 22))
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(85)
        .build_cartesian_2d(xlo..xhi, to_axis(ylo)..to_axis(yhi))
        .map_err(err)?;
    let y_desc = match scale {
        Scale::Log => format!("{} — log scale", spec.y_label),
        Scale::Linear => spec.y_label.clone(),
    };
    // Axes and their descriptions from plotters; grid lines and tick labels are ours, at the
    // ticks chosen above (plotters' own log labels crowd at the top of a tall range).
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(0)
        .y_labels(0)
        .x_desc("θl, source angle (degrees)")
        .y_desc(y_desc)
        .axis_desc_style((FAMILY, 16))
        .draw()
        .map_err(err)?;
    let light = RGBColor(236, 239, 242);
    let bold = RGBColor(205, 210, 216);
    let (ya, yb) = (to_axis(ylo), to_axis(yhi));
    let lines = minor
        .iter()
        .map(|v| (vec![(xlo, to_axis(*v)), (xhi, to_axis(*v))], light))
        .chain(
            major
                .iter()
                .map(|v| (vec![(xlo, to_axis(*v)), (xhi, to_axis(*v))], bold)),
        )
        .chain(x_ticks.iter().map(|x| (vec![(*x, ya), (*x, yb)], bold)));
    chart
        .draw_series(lines.map(|(pts, c)| PathElement::new(pts, c.stroke_width(1))))
        .map_err(err)?;
    let tick_font = (FAMILY, 15).into_font().color(&BLACK);
    for v in &major {
        let (px, py) = chart.backend_coord(&(xlo, to_axis(*v)));
        let style = tick_font.pos(Pos::new(HPos::Right, VPos::Center));
        root.draw(&Text::new(tick_label(*v, scale), (px - 8, py), style))
            .map_err(err)?;
        root.draw(&PathElement::new(vec![(px - 5, py), (px, py)], BLACK))
            .map_err(err)?;
    }
    for x in &x_ticks {
        let (px, py) = chart.backend_coord(&(*x, ya));
        let style = tick_font.pos(Pos::new(HPos::Center, VPos::Top));
        root.draw(&Text::new(
            tick_label(*x, Scale::Linear),
            (px, py + 8),
            style,
        ))
        .map_err(err)?;
        root.draw(&PathElement::new(vec![(px, py), (px, py + 5)], BLACK))
            .map_err(err)?;
    }
    let colours = [
        RGBColor(31, 95, 168),
        RGBColor(184, 50, 42),
        RGBColor(43, 122, 43),
        RGBColor(106, 61, 154),
    ];
    let shown = |v: f64| v.is_finite() && (scale == Scale::Linear || v > 0.0);
    for (i, s) in spec.series.iter().enumerate() {
        let colour = colours[i % colours.len()];
        if let Some((lo, hi)) = &s.band {
            let upper: Vec<(f64, f64)> = s
                .theta_l_deg
                .iter()
                .zip(hi)
                .filter(|(_, v)| shown(**v))
                .map(|(x, y)| (*x, to_axis(*y)))
                .collect();
            let lower: Vec<(f64, f64)> = s
                .theta_l_deg
                .iter()
                .zip(lo)
                .rev()
                .filter(|(_, v)| v.is_finite())
                .map(|(x, y)| (*x, to_axis(*y)))
                .collect();
            if s.points {
                // Error bars at each measured point.
                for ((x, l), h) in s.theta_l_deg.iter().zip(lo).zip(hi) {
                    if shown(*h) && l.is_finite() {
                        chart
                            .draw_series(std::iter::once(PathElement::new(
                                vec![(*x, to_axis(*l)), (*x, to_axis(*h))],
                                colour.mix(0.6).stroke_width(1),
                            )))
                            .map_err(err)?;
                    }
                }
            } else if !upper.is_empty() {
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        upper.into_iter().chain(lower).collect::<Vec<_>>(),
                        colour.mix(0.18).filled(),
                    )))
                    .map_err(err)?
                    .label(format!("{} (error band)", s.label))
                    .legend(move |(x, y)| {
                        Rectangle::new([(x, y - 5), (x + 20, y + 5)], colour.mix(0.18).filled())
                    });
            }
        }
        let data: Vec<(f64, f64)> = s
            .theta_l_deg
            .iter()
            .zip(&s.values)
            .filter(|(_, v)| shown(**v))
            .map(|(x, y)| (*x, to_axis(*y)))
            .collect();
        // Shapes as well as colours tell the series apart (readable in grey).
        if s.points {
            let label = match s.band {
                Some(_) => format!("{} (bars: ±σ)", s.label),
                None => s.label.clone(),
            };
            if i % 2 == 1 {
                chart
                    .draw_series(data.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| Circle::new((x + 10, y), 3, colour.filled()));
            } else {
                chart
                    .draw_series(
                        data.iter()
                            .map(|&p| TriangleMarker::new(p, 4, colour.filled())),
                    )
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| TriangleMarker::new((x + 10, y), 4, colour.filled()));
            }
        } else {
            let style = colour.stroke_width(2);
            if i == 0 {
                chart
                    .draw_series(LineSeries::new(data, style))
                    .map_err(err)?
                    .label(s.label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
            } else {
                chart
                    .draw_series(DashedLineSeries::new(data, 8, 5, style))
                    .map_err(err)?
                    .label(s.label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 8, y)], style));
            }
        }
    }
    chart
        .configure_series_labels()
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Renders the plot; SVG text or PNG bytes.
pub fn render(spec: &PlotSpec, format: PlotFormat) -> Result<Vec<u8>, PlotError> {
    register_font();
    match format {
        PlotFormat::Svg => {
            let mut s = String::new();
            draw(
                SVGBackend::with_string(&mut s, SIZE).into_drawing_area(),
                spec,
            )?;
            Ok(s.into_bytes())
        }
        PlotFormat::Png => {
            let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
            draw(
                BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(),
                spec,
            )?;
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, SIZE.0, SIZE.1);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(err)?;
            w.write_image_data(&rgb).map_err(err)?;
            w.finish().map_err(err)?;
            Ok(out)
        }
    }
}

/// Longest side, in blocks, of an intensity-map preview.
pub const MAP_PREVIEW_SIDE: usize = 256;

/// Reads an intensity map as a sweep stores it ([`IntensityMap::write_npy`]: NumPy `.npy`
/// version 1–3, little-endian float32 `<f4`, C order, shape (height, width), DN/s; NaN at
/// non-green sites, +inf where every exposure saturated). Only that layout is accepted: the
/// map is the project's own file, so anything else means a damaged or foreign file.
pub fn map_from_npy(bytes: &[u8]) -> Result<IntensityMap, PlotError> {
    let bad = |what: String| PlotError(format!("intensity map: {what}"));
    if !bytes.starts_with(b"\x93NUMPY") || bytes.len() < 10 {
        return Err(bad("no `\\x93NUMPY` magic at byte 0".into()));
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("format version {v} at byte 6"))),
    };
    let header = bytes
        .get(start..start + len)
        .ok_or_else(|| bad(format!("header of {len} bytes runs past the end")))?;
    let header = String::from_utf8_lossy(header);
    if !header.contains("'descr': '<f4'") {
        return Err(bad(format!(
            "dtype is not '<f4' (header {})",
            header.trim()
        )));
    }
    if !header.contains("'fortran_order': False") {
        return Err(bad("not in C order".into()));
    }
    let shape = header
        .split("'shape':")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .map(|r| r.trim().trim_start_matches('('))
        .ok_or_else(|| bad("no 'shape' in the header".into()))?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse().map_err(|_| bad(format!("shape entry {d:?}"))))
        .collect::<Result<_, _>>()?;
    let [height, width] = dims[..] else {
        return Err(bad(format!("shape ({shape}) is not two-dimensional")));
    };
    let data = &bytes[start + len..];
    let n = height
        .checked_mul(width)
        .filter(|n| n.checked_mul(4) == Some(data.len()))
        .ok_or_else(|| {
            bad(format!(
                "{} data bytes for shape ({height}, {width}) of float32",
                data.len()
            ))
        })?;
    let mut rate = Vec::with_capacity(n);
    let mut site = Vec::with_capacity(n);
    for c in data.chunks_exact(4) {
        let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        site.push(if v.is_nan() {
            Site::NotGreen
        } else if v.is_infinite() {
            Site::Saturated
        } else {
            Site::Valid
        });
        rate.push(if v.is_finite() { v } else { f32::NAN });
    }
    Ok(IntensityMap {
        width,
        height,
        rate,
        variance: Vec::new(),
        site,
        exposures: Vec::new(),
        range_dn: 0.0,
    })
}

/// A preview PNG of a stored intensity map: block means, square-root scaled, saturated
/// sites in red and the ROI outlined ([`IntensityMap::write_preview_png`], the same picture
/// `gonio hdr` saves), longest side at most [`MAP_PREVIEW_SIDE`].
pub fn map_preview_png(npy: &[u8], roi: Option<&Roi>) -> Result<Vec<u8>, PlotError> {
    let map = map_from_npy(npy)?;
    let mut out = Vec::new();
    map.write_preview_png(&mut out, MAP_PREVIEW_SIDE, roi)
        .map_err(err)?;
    Ok(out)
}

impl super::Service {
    /// The preview PNG of the intensity map stored with one point of a sweep (the dashboard's
    /// live view of what the camera sees). Not found when the sweep, the point, or the point's
    /// map (a point stored without one) does not exist.
    pub async fn sweep_point_map_png(
        &self,
        sweep_id: i64,
        step_index: i64,
    ) -> ServiceResult<Vec<u8>> {
        // Steps count from 0: a negative index names no point (and `step_index - 1` would
        // overflow at i64::MIN).
        let not_found = ServiceError::NotFound {
            what: "sweep point",
            id: step_index,
        };
        let Some(after) = step_index.checked_sub(1).filter(|_| step_index >= 0) else {
            return Err(not_found);
        };
        let (points, _) = self.sweep_points(sweep_id, Some(after), 1).await?;
        let p = points
            .into_iter()
            .find(|p| p.step_index == step_index)
            .ok_or(not_found)?;
        let rel = p.map_path.ok_or(ServiceError::NotFound {
            what: "intensity map of sweep point",
            id: step_index,
        })?;
        let path = self.store.data_dir().path(&rel);
        let roi = p.roi;
        tokio::task::spawn_blocking(move || {
            let bytes = std::fs::read(&path)
                .map_err(|e| ServiceError::Internal(format!("{}: {e}", path.display())))?;
            map_preview_png(&bytes, Some(&roi))
                .map_err(|e| ServiceError::Internal(format!("{}: {e}", path.display())))
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("map preview worker: {e}")))?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> PlotSpec {
        PlotSpec {
            title: "Al-1".into(),
            y_label: "flux".into(),
            series: vec![
                Series {
                    label: "predicted".into(),
                    theta_l_deg: vec![-40.0, -25.0, -10.0],
                    values: vec![1.0, 100.0, 1.0],
                    points: false,
                    band: None,
                },
                Series {
                    label: "measured".into(),
                    theta_l_deg: vec![-40.0, -25.0],
                    values: vec![1.2, 90.0],
                    points: true,
                    band: Some((vec![1.0, 80.0], vec![1.4, 100.0])),
                },
            ],
            scale: Scale::Log,
        }
    }

    #[test]
    fn svg_has_labels_and_one_marker_per_measured_point() {
        let svg = String::from_utf8(render(&spec(), PlotFormat::Svg).unwrap()).unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("predicted") && svg.contains("measured") && svg.contains("Al-1"));
        // two data markers plus one legend marker
        assert_eq!(svg.matches("<circle").count(), 3, "{}", &svg[..200]);
        assert!(
            svg.contains("(bars: ±σ)"),
            "the error bars are named in the legend"
        );
    }

    fn decades(v: &[f64]) -> Vec<i32> {
        v.iter().map(|t| t.log10().round() as i32).collect()
    }

    #[test]
    fn log_ticks_are_whole_decades_and_never_crowd() {
        // The old PNG: ~1e3 … 1e12, labels crowded at the top and none below 1e8.
        let t = log_ticks(1e3, 1e12);
        assert_eq!(decades(&t), vec![3, 5, 7, 9, 11]);
        for v in &t {
            assert!(
                (v / 10f64.powf(v.log10().round()) - 1.0).abs() < 1e-12,
                "{v}"
            );
        }
        // Eight decades or fewer: every decade.
        assert_eq!(decades(&log_ticks(1e-2, 1e5)), (-2..=5).collect::<Vec<_>>());
        // Ends that are not decades: only the decades inside.
        assert_eq!(decades(&log_ticks(3e-4, 7e2)), (-3..=2).collect::<Vec<_>>());
        // Under two decades: 2× and 5× join so there are several labels.
        assert_eq!(log_ticks(1.0, 10.0), vec![1.0, 2.0, 5.0, 10.0]);
        let narrow = log_ticks(3.0, 40.0);
        assert_eq!(narrow.len(), 3, "{narrow:?}");
        assert!((narrow[0] - 5.0).abs() < 1e-12 && (narrow[1] - 10.0).abs() < 1e-12);
        assert!((narrow[2] - 20.0).abs() < 1e-12);
        // Labels never crowd: at most MAX_TICKS over any range up to 300 decades.
        for span in 1..300 {
            let t = log_ticks(1e-150, 10f64.powi(span - 150));
            assert!(
                !t.is_empty() && t.len() <= MAX_TICKS,
                "span {span}: {}",
                t.len()
            );
        }
        assert!(log_ticks(0.0, 1.0).is_empty() && log_ticks(2.0, 1.0).is_empty());
        // Narrower than a factor of 2.5 (a flat curve with the plot's 1.6× margins): the
        // 1-2-5 ticks of a linear axis, at least three, all inside and ascending.
        for (lo, hi) in [
            (1.31, 3.68),
            (2.1 / 1.6, 2.3 * 1.6),
            (611.0, 640.0),
            (7.2e-5, 9.9e-5),
        ] {
            let t = log_ticks(lo, hi);
            assert!(t.len() >= 3 && t.len() <= MAX_TICKS, "[{lo}, {hi}]: {t:?}");
            assert!(
                t.iter().all(|v| *v >= lo && *v <= hi),
                "[{lo}, {hi}]: {t:?}"
            );
            assert!(t.windows(2).all(|w| w[0] < w[1]), "[{lo}, {hi}]: {t:?}");
        }
        assert_eq!(log_ticks(1.31, 3.68), vec![1.5, 2.0, 2.5, 3.0, 3.5]);
    }

    #[test]
    fn minor_log_lines_are_the_two_to_nine_multiples() {
        let m = log_minor(1.0, 100.0);
        assert_eq!(m.len(), 16);
        assert_eq!(m[0], 2.0);
        assert_eq!(m[8], 20.0);
        assert!(
            log_minor(1.0, 1e9).is_empty(),
            "no grey wash on a tall axis"
        );
    }

    #[test]
    fn linear_ticks_take_one_two_five_steps_inside_the_range() {
        assert_eq!(
            linear_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        assert_eq!(
            linear_ticks(-90.0, 90.0, 8),
            vec![-80.0, -60.0, -40.0, -20.0, 0.0, 20.0, 40.0, 60.0, 80.0]
        );
        let t = linear_ticks(0.013, 0.058, 4);
        assert_eq!(t.len(), 4, "{t:?}");
        assert!(
            (t[0] - 0.02).abs() < 1e-12 && (t[3] - 0.05).abs() < 1e-12,
            "{t:?}"
        );
        assert_eq!(linear_ticks(3.0, 3.0, 5), vec![3.0]);
    }

    #[test]
    fn tick_labels_are_powers_of_ten_or_plain_numbers() {
        assert_eq!(tick_label(1e8, Scale::Log), "10⁸");
        assert_eq!(tick_label(1e-3, Scale::Log), "10⁻³");
        assert_eq!(tick_label(1.0, Scale::Log), "10⁰");
        assert_eq!(tick_label(5e-2, Scale::Log), "5×10⁻²");
        assert_eq!(tick_label(0.0, Scale::Linear), "0");
        assert_eq!(tick_label(-40.0, Scale::Linear), "−40");
        assert_eq!(tick_label(2.5, Scale::Linear), "2.5");
        assert_eq!(tick_label(12000.0, Scale::Linear), "12000");
        assert_eq!(tick_label(0.05, Scale::Linear), "0.05");
        assert_eq!(tick_label(2e6, Scale::Linear), "2×10⁶");
    }

    #[test]
    fn log_svg_labels_every_chosen_decade_and_linear_svg_has_plain_ticks() {
        let mut s = spec();
        s.series[0].values = vec![1e3, 1e12, 1e3];
        s.series[1].values = vec![1e4, 1e5];
        s.series[1].band = None;
        let svg = String::from_utf8(render(&s, PlotFormat::Svg).unwrap()).unwrap();
        for k in ["10³", "10⁵", "10⁷", "10⁹", "10¹¹"] {
            assert!(svg.contains(k), "{k} missing");
        }
        assert!(
            !svg.contains("10⁴") && !svg.contains("10⁸"),
            "only every second decade"
        );
        assert!(svg.contains("log scale"));
        s.scale = Scale::Linear;
        let svg = String::from_utf8(render(&s, PlotFormat::Svg).unwrap()).unwrap();
        assert!(svg.contains("1×10¹²") && !svg.contains("log scale"));
    }

    #[test]
    fn png_is_a_valid_image_of_the_stated_size() {
        let bytes = render(&spec(), PlotFormat::Png).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let reader = dec.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), SIZE);
    }

    /// A 40×30 map with every kind of site: valid values, NaN (not green), +inf (saturated).
    fn sample_map() -> IntensityMap {
        let (width, height) = (40, 30);
        let mut rate = Vec::new();
        let mut site = Vec::new();
        for y in 0..height {
            for x in 0..width {
                let (r, s) = match (x, y) {
                    (0, 0) => (f32::NAN, Site::NotGreen),
                    (39, 29) => (f32::NAN, Site::Saturated),
                    _ => ((x * y) as f32 * 0.5, Site::Valid),
                };
                rate.push(r);
                site.push(s);
            }
        }
        IntensityMap {
            width,
            height,
            rate,
            variance: Vec::new(),
            site,
            exposures: Vec::new(),
            range_dn: 0.0,
        }
    }

    #[test]
    fn a_stored_intensity_map_reads_back_site_by_site() {
        let m = sample_map();
        let mut npy = Vec::new();
        m.write_npy(&mut npy).unwrap();
        let back = map_from_npy(&npy).unwrap();
        assert_eq!((back.width, back.height), (40, 30));
        assert_eq!(back.site, m.site);
        for (a, b) in back.rate.iter().zip(&m.rate) {
            assert!(a == b || (a.is_nan() && b.is_nan()), "{a} != {b}");
        }
    }

    #[test]
    fn a_map_preview_is_a_png_with_the_roi_outlined_and_saturation_marked() {
        let mut npy = Vec::new();
        sample_map().write_npy(&mut npy).unwrap();
        let roi = Roi {
            x: 10,
            y: 10,
            w: 10,
            h: 10,
        };
        let png_bytes = map_preview_png(&npy, Some(&roi)).unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(png_bytes))
            .read_info()
            .unwrap();
        // 40 px wide, blocks of 2 (the smallest block): 20 × 15 blocks.
        let (w, h) = (reader.info().width as usize, reader.info().height as usize);
        assert_eq!((w, h), (20, 15));
        let mut rgb = vec![0u8; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut rgb).unwrap();
        let px = |x: usize, y: usize| &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
        assert_eq!(px(5, 5), [0, 255, 0], "ROI corner outlined");
        assert_eq!(px(19, 14), [255, 0, 0], "saturated block in red");
        let inside = px(7, 7);
        assert!(
            inside[0] == inside[1] && inside[1] == inside[2],
            "grey inside the ROI"
        );
        // The brightest block (bottom right but one, away from the saturated site) is near white.
        assert!(px(18, 14)[0] > 240, "{:?}", px(18, 14));
    }

    #[test]
    fn a_map_that_is_not_the_stored_layout_is_refused_with_the_reason() {
        let mut npy = Vec::new();
        sample_map().write_npy(&mut npy).unwrap();
        let e = map_from_npy(&npy[..npy.len() - 3]).unwrap_err().to_string();
        assert!(e.contains("data bytes for shape (30, 40)"), "{e}");
        let mut f8 = npy.clone();
        let at = f8.windows(3).position(|w| w == b"<f4").unwrap();
        f8[at + 2] = b'8';
        let e = map_from_npy(&f8).unwrap_err().to_string();
        assert!(e.contains("'<f4'"), "{e}");
        let e = map_from_npy(b"PK\x03\x04 not a map")
            .unwrap_err()
            .to_string();
        assert!(e.contains("magic"), "{e}");
    }
}

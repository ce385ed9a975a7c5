//! HDR radiometry (thesis §5.2.1): raw frames of one incident angle at several exposures → a
//! linear intensity map → the flux Φ from a fixed square region of interest.
//!
//! Flow: [`decode_green`] (rawler decode of NEF/DNG → [`GreenFrame`]: green CFA sites only, the
//! pattern read from the file, black level subtracted, sites at or above
//! `saturation_fraction` × (white − black) marked near-saturated) → [`combine`] (per green site,
//! Σ valid values / Σ their exposure times, DN/s → [`IntensityMap`]) → [`find_roi`] (once per
//! sweep, on the specular map) or a given [`Roi`] → [`flux`] (Φ = Σ over the ROI's valid green
//! sites, with its uncertainty → [`FluxEstimate`]). [`measure`] chains them.
//!
//! Units: raw levels in DN above black, exposure in s, intensity in DN/s, Φ in DN/s summed over
//! the ROI's green sites. Uncertainty: shot noise (Poisson in electrons, `gain_e_per_dn`) plus read
//! noise (`read_noise_dn`) plus quantisation (1/12 DN²), propagated per site from the measured
//! values through the Σv/Σt combination. Speckle and surface inhomogeneity are not counted: they
//! are part of the ROI's true flux, which is why the ROI averages over many sites.

use super::RawFrame;
use super::raw::{self, CFA_GREEN, Mosaic, RawError};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum HdrError {
    #[error(transparent)]
    Raw(#[from] RawError),
    #[error("no frames given")]
    NoFrames,
    #[error(
        "{file}: exposure time {exposure_s} s is not a positive number of seconds (give FILE@SECONDS)"
    )]
    Exposure { file: String, exposure_s: f64 },
    /// Frames of one angle must come from the same sensor layout.
    #[error("{file} is {found}, but {first_file} is {expected}")]
    Mismatch {
        file: String,
        found: String,
        first_file: String,
        expected: String,
    },
    #[error("{file}: the CFA pattern {cfa} has no green sites")]
    NoGreen { file: String, cfa: String },
    #[error("ROI {roi} does not fit the {width}×{height} image")]
    RoiOutOfBounds {
        roi: Roi,
        width: usize,
        height: usize,
    },
    #[error("ROI size {size} px does not fit the {width}×{height} image")]
    RoiTooLarge {
        size: usize,
        width: usize,
        height: usize,
    },
    #[error("no beam highlight found: the intensity map has no positive value")]
    NoHighlight,
    #[error(
        "ROI {roi}: none of its green sites has a value ({saturated} saturated in every exposure); add shorter exposures"
    )]
    NoValidPixels { roi: Roi, saturated: usize },
    #[error("invalid HDR option `{field}`: {reason}")]
    Options { field: String, reason: String },
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Camera noise model for the uncertainty of Φ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseModel {
    /// Electrons per DN (shot-noise variance in DN² is signal / gain).
    pub gain_e_per_dn: f64,
    /// Read noise, DN rms.
    pub read_noise_dn: f64,
}

/// Settings of the HDR pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HdrOptions {
    /// A site is near-saturated when its value above black reaches this fraction of
    /// (white − black); near-saturated sites are dropped from that exposure.
    pub saturation_fraction: f64,
    /// Side of the square ROI that [`find_roi`] places, pixels.
    pub roi_size: usize,
    pub noise: NoiseModel,
}

impl Default for HdrOptions {
    fn default() -> Self {
        super::CameraConfig::default().hdr_options()
    }
}

impl HdrOptions {
    fn validate(&self) -> Result<(), HdrError> {
        let bad = |field: &str, reason: String| {
            Err(HdrError::Options {
                field: field.into(),
                reason,
            })
        };
        if !(self.saturation_fraction > 0.0 && self.saturation_fraction <= 1.0) {
            return bad(
                "saturation_fraction",
                format!("{} is not in (0, 1]", self.saturation_fraction),
            );
        }
        if self.roi_size < 2 {
            return bad(
                "roi_size",
                format!("{} is smaller than 2 px", self.roi_size),
            );
        }
        if !(self.noise.gain_e_per_dn > 0.0 && self.noise.gain_e_per_dn.is_finite()) {
            return bad(
                "gain_e_per_dn",
                format!("{} must be positive", self.noise.gain_e_per_dn),
            );
        }
        if !(self.noise.read_noise_dn >= 0.0 && self.noise.read_noise_dn.is_finite()) {
            return bad(
                "read_noise_dn",
                format!("{} must be non-negative", self.noise.read_noise_dn),
            );
        }
        Ok(())
    }
}

/// Square (or rectangular) region of interest in raw pixel coordinates of the active area.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Roi {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl std::fmt::Display for Roi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{},{},{},{}", self.x, self.y, self.w, self.h)
    }
}

impl std::str::FromStr for Roi {
    type Err = String;
    /// Parses `X,Y,W,H` (pixels).
    fn from_str(s: &str) -> Result<Roi, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 4 {
            return Err(format!("ROI {s:?} is not X,Y,W,H"));
        }
        let mut v = [0usize; 4];
        for (slot, (p, name)) in v.iter_mut().zip(parts.iter().zip(["X", "Y", "W", "H"])) {
            *slot = p.parse().map_err(|_| {
                format!("ROI {s:?}: {name} = {p:?} is not a whole number of pixels")
            })?;
        }
        if v[2] == 0 || v[3] == 0 {
            return Err(format!("ROI {s:?}: width and height must be positive"));
        }
        Ok(Roi {
            x: v[0],
            y: v[1],
            w: v[2],
            h: v[3],
        })
    }
}

/// The green sites of one raw frame, black subtracted, with their saturation state.
#[derive(Debug, Clone)]
pub struct GreenFrame {
    pub file_name: String,
    pub width: usize,
    pub height: usize,
    pub exposure_s: f64,
    /// DN above black at green sites; NaN at other sites.
    pub signal: Vec<f32>,
    /// Near-saturated green sites (dropped from this exposure).
    pub saturated: Vec<bool>,
    /// White minus the largest black level, DN: the usable range.
    pub range_dn: f64,
    pub cfa: String,
}

/// Decodes one raw file's green CFA sites. `exposure_s` overrides the file's EXIF exposure time.
pub fn decode_green(
    bytes: &[u8],
    file_name: &str,
    exposure_s: Option<f64>,
    opts: &HdrOptions,
) -> Result<GreenFrame, HdrError> {
    opts.validate()?;
    let m = raw::decode(bytes, file_name)?;
    let t = exposure_s.or(m.exposure_s).unwrap_or(f64::NAN);
    if !(t.is_finite() && t > 0.0) {
        return Err(HdrError::Exposure {
            file: file_name.into(),
            exposure_s: t,
        });
    }
    Ok(green_of(&m, file_name, t, opts))
}

fn green_of(m: &Mosaic, file_name: &str, exposure_s: f64, opts: &HdrOptions) -> GreenFrame {
    let n = m.width * m.height;
    let mut signal = vec![f32::NAN; n];
    let mut saturated = vec![false; n];
    let max_black = m.black.iter().copied().fold(0.0f32, f32::max);
    for y in 0..m.height {
        for x in 0..m.width {
            if m.color_at(x, y) != CFA_GREEN {
                continue;
            }
            let i = y * m.width + x;
            let black = m.black_at(x, y);
            let limit = black + opts.saturation_fraction as f32 * (m.white - black);
            let v = m.data[i];
            signal[i] = v - black;
            // `>=` on the white level too: a clipped site reads exactly white.
            saturated[i] = v >= limit || v >= m.white;
        }
    }
    GreenFrame {
        file_name: file_name.into(),
        width: m.width,
        height: m.height,
        exposure_s,
        signal,
        saturated,
        range_dn: (m.white - max_black) as f64,
        cfa: m.cfa_name(),
    }
}

/// State of one site of an [`IntensityMap`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Site {
    /// Not a green filter site.
    NotGreen = 0,
    /// Green, with a value from at least one unsaturated exposure.
    Valid = 1,
    /// Green, but near-saturated in every exposure: no value.
    Saturated = 2,
}

/// Linear intensity map (DN/s) at raw resolution; only green sites carry values.
#[derive(Debug, Clone)]
pub struct IntensityMap {
    pub width: usize,
    pub height: usize,
    /// Σ valid values / Σ their exposure times, DN/s; NaN where `site` is not `Valid`.
    pub rate: Vec<f32>,
    /// Variance of `rate`, (DN/s)², from the noise model.
    pub variance: Vec<f32>,
    pub site: Vec<Site>,
    /// Exposure times combined, ascending, s.
    pub exposures: Vec<f64>,
    /// Usable raw range (white − black), DN, smallest over the frames.
    pub range_dn: f64,
}

/// Combines the green frames of one angle: per site Σ valid values / Σ their exposure times.
pub fn combine(frames: &[GreenFrame], noise: &NoiseModel) -> Result<IntensityMap, HdrError> {
    let first = frames.first().ok_or(HdrError::NoFrames)?;
    for f in frames {
        if f.width != first.width || f.height != first.height || f.cfa != first.cfa {
            return Err(HdrError::Mismatch {
                file: f.file_name.clone(),
                found: format!("{}×{} {}", f.width, f.height, f.cfa),
                first_file: first.file_name.clone(),
                expected: format!("{}×{} {}", first.width, first.height, first.cfa),
            });
        }
    }
    let n = first.width * first.height;
    if first.signal.iter().all(|v| v.is_nan()) {
        return Err(HdrError::NoGreen {
            file: first.file_name.clone(),
            cfa: first.cfa.clone(),
        });
    }
    let inv_gain = 1.0 / noise.gain_e_per_dn;
    // Read noise plus uniform quantisation of the integer raw value.
    let floor_var = noise.read_noise_dn * noise.read_noise_dn + 1.0 / 12.0;
    let mut rate = vec![f32::NAN; n];
    let mut variance = vec![f32::NAN; n];
    let mut site = vec![Site::NotGreen; n];
    for i in 0..n {
        if first.signal[i].is_nan() {
            continue;
        }
        let (mut sv, mut st, mut var) = (0.0f64, 0.0f64, 0.0f64);
        for f in frames {
            if f.saturated[i] {
                continue;
            }
            let v = f.signal[i] as f64;
            sv += v;
            st += f.exposure_s;
            var += v.max(0.0) * inv_gain + floor_var;
        }
        if st > 0.0 {
            rate[i] = (sv / st) as f32;
            variance[i] = (var / (st * st)) as f32;
            site[i] = Site::Valid;
        } else {
            site[i] = Site::Saturated;
        }
    }
    let mut exposures: Vec<f64> = frames.iter().map(|f| f.exposure_s).collect();
    exposures.sort_by(f64::total_cmp);
    let range_dn = frames
        .iter()
        .map(|f| f.range_dn)
        .fold(f64::INFINITY, f64::min);
    Ok(IntensityMap {
        width: first.width,
        height: first.height,
        rate,
        variance,
        site,
        exposures,
        range_dn,
    })
}

/// Φ over a ROI, its uncertainty, and what bracketing needs to know.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FluxEstimate {
    /// Σ of the intensity over the ROI's valid green sites, DN/s.
    pub phi: f64,
    /// One standard deviation of `phi` (shot + read + quantisation noise), DN/s.
    pub sigma: f64,
    /// Green sites of the ROI that have a value.
    pub valid_pixels: usize,
    /// Green sites of the ROI.
    pub roi_pixels: usize,
    /// Green sites of the ROI saturated in every exposure (Φ misses them; shorten exposures).
    pub saturated_pixels: usize,
    /// Largest valid intensity in the ROI, DN/s.
    pub peak_rate: f64,
    /// Mean valid intensity in the ROI, DN/s.
    pub mean_rate: f64,
    /// Usable raw range (white − black), DN.
    pub range_dn: f64,
}

impl FluxEstimate {
    /// Fraction of the ROI's green sites saturated in every exposure.
    pub fn saturated_fraction(&self) -> f64 {
        if self.roi_pixels == 0 {
            0.0
        } else {
            self.saturated_pixels as f64 / self.roi_pixels as f64
        }
    }
}

fn check_roi(map: &IntensityMap, roi: &Roi) -> Result<(), HdrError> {
    if roi.w == 0 || roi.h == 0 || roi.x + roi.w > map.width || roi.y + roi.h > map.height {
        return Err(HdrError::RoiOutOfBounds {
            roi: *roi,
            width: map.width,
            height: map.height,
        });
    }
    Ok(())
}

/// Φ = Σ over the ROI's valid green sites of the intensity (thesis §5.2.1).
pub fn flux(map: &IntensityMap, roi: &Roi) -> Result<FluxEstimate, HdrError> {
    check_roi(map, roi)?;
    let (mut phi, mut var, mut valid, mut green, mut sat, mut peak) =
        (0.0f64, 0.0f64, 0, 0, 0, f64::NEG_INFINITY);
    for y in roi.y..roi.y + roi.h {
        for x in roi.x..roi.x + roi.w {
            let i = y * map.width + x;
            match map.site[i] {
                Site::NotGreen => {}
                Site::Saturated => {
                    green += 1;
                    sat += 1;
                }
                Site::Valid => {
                    green += 1;
                    valid += 1;
                    let r = map.rate[i] as f64;
                    phi += r;
                    var += map.variance[i] as f64;
                    peak = peak.max(r);
                }
            }
        }
    }
    if valid == 0 {
        return Err(HdrError::NoValidPixels {
            roi: *roi,
            saturated: sat,
        });
    }
    Ok(FluxEstimate {
        phi,
        sigma: var.sqrt(),
        valid_pixels: valid,
        roi_pixels: green,
        saturated_pixels: sat,
        peak_rate: peak,
        mean_rate: phi / valid as f64,
        range_dn: map.range_dn,
    })
}

/// Places a `size`×`size` ROI at the centre of the beam highlight.
///
/// The centre is the intensity-weighted centroid of the blocks brighter than half the brightest
/// block (blocks of about size/4 pixels average out speckle and single hot sites); sites saturated
/// in every exposure count as bright as the brightest valid site. The ROI's corner is aligned to
/// the 2-site CFA period so it always holds the same number of green sites.
pub fn find_roi(map: &IntensityMap, size: usize) -> Result<Roi, HdrError> {
    if size < 2 || size > map.width || size > map.height {
        return Err(HdrError::RoiTooLarge {
            size,
            width: map.width,
            height: map.height,
        });
    }
    let max_valid = map
        .rate
        .iter()
        .copied()
        .filter(|r| r.is_finite())
        .fold(f32::NEG_INFINITY, f32::max);
    if max_valid <= 0.0 && !map.site.contains(&Site::Saturated) {
        return Err(HdrError::NoHighlight);
    }
    let bright = if max_valid.is_finite() {
        max_valid.max(1.0)
    } else {
        1.0
    };
    let block = ((size / 4).max(2) + 1) & !1;
    let (bw, bh) = (map.width.div_ceil(block), map.height.div_ceil(block));
    let mut means = vec![0.0f64; bw * bh];
    for by in 0..bh {
        for bx in 0..bw {
            let (mut s, mut c) = (0.0f64, 0usize);
            for y in by * block..((by + 1) * block).min(map.height) {
                for x in bx * block..((bx + 1) * block).min(map.width) {
                    let i = y * map.width + x;
                    match map.site[i] {
                        Site::Valid => {
                            s += map.rate[i] as f64;
                            c += 1;
                        }
                        Site::Saturated => {
                            s += bright as f64;
                            c += 1;
                        }
                        Site::NotGreen => {}
                    }
                }
            }
            means[by * bw + bx] = if c > 0 { s / c as f64 } else { 0.0 };
        }
    }
    let top = means.iter().copied().fold(0.0f64, f64::max);
    if top <= 0.0 {
        return Err(HdrError::NoHighlight);
    }
    let (mut sw, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
    for by in 0..bh {
        for bx in 0..bw {
            let w = means[by * bw + bx] - 0.5 * top;
            if w > 0.0 {
                let cx = ((bx * block) as f64 + ((bx + 1) * block).min(map.width) as f64) / 2.0;
                let cy = ((by * block) as f64 + ((by + 1) * block).min(map.height) as f64) / 2.0;
                sw += w;
                sx += w * cx;
                sy += w * cy;
            }
        }
    }
    let (cx, cy) = (sx / sw, sy / sw);
    let place = |c: f64, extent: usize| -> usize {
        let start = (c - size as f64 / 2.0).round().max(0.0) as usize;
        (start.min(extent - size)) & !1
    };
    Ok(Roi {
        x: place(cx, map.width),
        y: place(cy, map.height),
        w: size,
        h: size,
    })
}

/// Decodes, combines and integrates the frames of one angle. Without a `roi`, one is placed on
/// the highlight with [`find_roi`] (`opts.roi_size`); the ROI used is returned so a sweep can
/// keep it for every other angle.
pub fn measure_with(
    frames: &[RawFrame],
    roi: Option<Roi>,
    opts: &HdrOptions,
) -> Result<(FluxEstimate, IntensityMap, Roi), HdrError> {
    if frames.is_empty() {
        return Err(HdrError::NoFrames);
    }
    let greens = frames
        .iter()
        .map(|f| decode_green(&f.bytes, &f.file_name, Some(f.exposure_s), opts))
        .collect::<Result<Vec<_>, _>>()?;
    measure_green(&greens, roi, opts)
}

/// [`measure_with`] on frames already decoded.
pub fn measure_green(
    greens: &[GreenFrame],
    roi: Option<Roi>,
    opts: &HdrOptions,
) -> Result<(FluxEstimate, IntensityMap, Roi), HdrError> {
    let map = combine(greens, &opts.noise)?;
    let roi = match roi {
        Some(r) => r,
        None => find_roi(&map, opts.roi_size)?,
    };
    let est = flux(&map, &roi)?;
    Ok((est, map, roi))
}

/// [`measure_with`] with the default options.
pub fn measure(
    frames: &[RawFrame],
    roi: Option<Roi>,
) -> Result<(FluxEstimate, IntensityMap, Roi), HdrError> {
    measure_with(frames, roi, &HdrOptions::default())
}

impl IntensityMap {
    /// Writes the map as a NumPy `.npy` array: little-endian float32, shape (height, width),
    /// values in DN/s; NaN at non-green sites, +inf at green sites saturated in every exposure.
    pub fn write_npy(&self, w: &mut impl Write) -> std::io::Result<()> {
        let dict = format!(
            "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
            self.height, self.width
        );
        // Magic (6) + version (2) + header length (2) + header, padded with spaces to a
        // multiple of 64 and ended by a newline (format version 1.0).
        let unpadded = 10 + dict.len() + 1;
        let padding = (64 - unpadded % 64) % 64;
        let header_len = dict.len() + padding + 1;
        w.write_all(b"\x93NUMPY\x01\x00")?;
        w.write_all(&(header_len as u16).to_le_bytes())?;
        w.write_all(dict.as_bytes())?;
        w.write_all(&vec![b' '; padding])?;
        w.write_all(b"\n")?;
        let mut buf = Vec::with_capacity(self.rate.len() * 4);
        for (r, s) in self.rate.iter().zip(&self.site) {
            let v = if *s == Site::Saturated {
                f32::INFINITY
            } else {
                *r
            };
            buf.extend_from_slice(&v.to_le_bytes());
        }
        w.write_all(&buf)
    }

    /// Writes a small 8-bit RGB preview PNG (longest side ≤ `max_side`): block means of the
    /// green intensity, square-root scaled to the brightest block (display only, not
    /// radiometric); sites saturated in every exposure in red, the ROI outlined in green.
    pub fn write_preview_png(
        &self,
        w: impl Write,
        max_side: usize,
        roi: Option<&Roi>,
    ) -> std::io::Result<()> {
        let block = self.width.max(self.height).div_ceil(max_side.max(1)).max(2);
        let (pw, ph) = (self.width.div_ceil(block), self.height.div_ceil(block));
        let mut mean = vec![0.0f64; pw * ph];
        let mut sat = vec![false; pw * ph];
        for y in 0..self.height {
            for x in 0..self.width {
                let i = y * self.width + x;
                let b = (y / block) * pw + x / block;
                match self.site[i] {
                    Site::Valid => mean[b] += self.rate[i].max(0.0) as f64,
                    Site::Saturated => sat[b] = true,
                    Site::NotGreen => {}
                }
            }
        }
        let top = mean
            .iter()
            .copied()
            .fold(0.0f64, f64::max)
            .max(f64::MIN_POSITIVE);
        let mut rgb = vec![0u8; pw * ph * 3];
        for (b, m) in mean.iter().enumerate() {
            let g = ((m / top).sqrt() * 255.0).round().clamp(0.0, 255.0) as u8;
            let px = &mut rgb[b * 3..b * 3 + 3];
            if sat[b] {
                px.copy_from_slice(&[255, 0, 0]);
            } else {
                px.copy_from_slice(&[g, g, g]);
            }
        }
        if let Some(r) = roi {
            let (x0, y0) = (r.x / block, r.y / block);
            let (x1, y1) = (
                ((r.x + r.w).saturating_sub(1) / block).min(pw - 1),
                ((r.y + r.h).saturating_sub(1) / block).min(ph - 1),
            );
            for y in y0..=y1 {
                for x in x0..=x1 {
                    if y == y0 || y == y1 || x == x0 || x == x1 {
                        rgb[(y * pw + x) * 3..(y * pw + x) * 3 + 3].copy_from_slice(&[0, 255, 0]);
                    }
                }
            }
        }
        let mut enc = png::Encoder::new(w, pw as u32, ph as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(&rgb)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)
    }

    /// Saves `<stem>.npy` (the exact map) and `<stem>.preview.png` into `dir`.
    pub fn save(
        &self,
        dir: &Path,
        stem: &str,
        roi: Option<&Roi>,
    ) -> Result<(PathBuf, PathBuf), HdrError> {
        let npy = dir.join(format!("{stem}.npy"));
        let png_path = dir.join(format!("{stem}.preview.png"));
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| HdrError::Io { path, source }
        };
        let mut f = std::io::BufWriter::new(std::fs::File::create(&npy).map_err(io(&npy))?);
        self.write_npy(&mut f)
            .and_then(|_| f.flush())
            .map_err(io(&npy))?;
        let f = std::io::BufWriter::new(std::fs::File::create(&png_path).map_err(io(&png_path))?);
        self.write_preview_png(f, 256, roi).map_err(io(&png_path))?;
        Ok((npy, png_path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(values: &[f32], sat: &[bool], t: f64) -> GreenFrame {
        GreenFrame {
            file_name: format!("t{t}"),
            width: values.len(),
            height: 1,
            exposure_s: t,
            signal: values.to_vec(),
            saturated: sat.to_vec(),
            range_dn: 1000.0,
            cfa: "RGGB".into(),
        }
    }

    #[test]
    fn combine_sums_valid_values_over_their_exposure_times() {
        let nan = f32::NAN;
        // Site 0 not green; site 1 valid in both; site 2 saturated in the long one; site 3 in both.
        let short = frame(
            &[nan, 10.0, 200.0, 900.0],
            &[false, false, false, true],
            0.01,
        );
        let long = frame(
            &[nan, 41.0, 950.0, 950.0],
            &[false, false, true, true],
            0.04,
        );
        let noise = NoiseModel {
            gain_e_per_dn: 2.0,
            read_noise_dn: 3.0,
        };
        let m = combine(&[short, long], &noise).unwrap();
        assert_eq!(
            m.site,
            vec![Site::NotGreen, Site::Valid, Site::Valid, Site::Saturated]
        );
        assert!((m.rate[1] as f64 - 51.0 / 0.05).abs() < 1e-3);
        assert!((m.rate[2] as f64 - 200.0 / 0.01).abs() < 1e-2);
        let var1 =
            (10.0 / 2.0 + 9.0 + 1.0 / 12.0 + 41.0 / 2.0 + 9.0 + 1.0 / 12.0) / (0.05f64 * 0.05);
        assert!((m.variance[1] as f64 / var1 - 1.0).abs() < 1e-5);
        let roi = Roi {
            x: 0,
            y: 0,
            w: 4,
            h: 1,
        };
        let e = flux(&m, &roi).unwrap();
        assert_eq!(
            (e.valid_pixels, e.roi_pixels, e.saturated_pixels),
            (2, 3, 1)
        );
        assert!((e.phi - (1020.0 + 20000.0)).abs() < 0.1);
    }

    #[test]
    fn roi_parses_and_rejects_with_reasons() {
        assert_eq!(
            "10, 20,30,40".parse::<Roi>().unwrap(),
            Roi {
                x: 10,
                y: 20,
                w: 30,
                h: 40
            }
        );
        assert!("1,2,3".parse::<Roi>().unwrap_err().contains("X,Y,W,H"));
        assert!("1,2,x,4".parse::<Roi>().unwrap_err().contains("W"));
        assert!("1,2,0,4".parse::<Roi>().is_err());
    }

    #[test]
    fn npy_header_is_aligned_and_describes_the_array() {
        let m = IntensityMap {
            width: 3,
            height: 2,
            rate: vec![1.0, f32::NAN, 2.0, 3.0, 4.0, f32::NAN],
            variance: vec![0.0; 6],
            site: vec![
                Site::Valid,
                Site::NotGreen,
                Site::Valid,
                Site::Valid,
                Site::Valid,
                Site::Saturated,
            ],
            exposures: vec![1.0],
            range_dn: 1.0,
        };
        let mut out = Vec::new();
        m.write_npy(&mut out).unwrap();
        let hl = u16::from_le_bytes([out[8], out[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let header = std::str::from_utf8(&out[10..10 + hl]).unwrap();
        assert!(header.contains("'shape': (2, 3)") && header.ends_with('\n'));
        let data: Vec<f32> = out[10 + hl..]
            .chunks(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        assert_eq!(data.len(), 6);
        assert_eq!(data[3], 3.0);
        assert!(data[1].is_nan() && data[5].is_infinite());
    }
}

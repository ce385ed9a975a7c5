//! `gonio hdr`: combines raw frames (NEF or DNG) of one angle at several exposures into the flux
//! Φ over a region of interest, so the HDR pipeline can be checked on real frames.

use crate::instrument::camera::bracket::apex_seconds;
use crate::instrument::camera::hdr::{self, HdrOptions, NoiseModel, Roi};
use crate::instrument::camera::{CameraConfig, RawFormat};
use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct HdrArgs {
    /// Raw files, each optionally with its exposure time: `FILE@SECONDS` (e.g. `a.nef@1/250`,
    /// `b.dng@0.004`). Without `@`, the file's EXIF exposure time is used.
    #[arg(required = true, value_name = "FILE[@EXPOSURE_S]")]
    pub frames: Vec<String>,
    /// Region of interest `X,Y,W,H` in raw pixels; without it a square ROI is placed on the beam
    /// highlight and printed.
    #[arg(long, value_name = "X,Y,W,H")]
    pub roi: Option<Roi>,
    /// Side of the ROI placed on the highlight when `--roi` is not given, pixels.
    #[arg(long, default_value_t = CameraConfig::default().roi_size)]
    pub roi_size: usize,
    /// Near-saturation threshold as a fraction of (white − black).
    #[arg(long, default_value_t = CameraConfig::default().saturation_fraction)]
    pub saturation: f64,
    /// Sensor gain, electrons per DN, for the shot-noise part of the uncertainty.
    #[arg(long, default_value_t = CameraConfig::default().gain_e_per_dn)]
    pub gain: f64,
    /// Read noise, DN rms, for the read-noise part of the uncertainty.
    #[arg(long, default_value_t = CameraConfig::default().read_noise_dn)]
    pub read_noise: f64,
    /// Write the intensity map (`hdr.npy`, float32 DN/s) and a preview (`hdr.preview.png`) here.
    #[arg(long, value_name = "DIR")]
    pub save: Option<PathBuf>,
    /// Treat the given exposure times as nominal shutter speed names ("1/125") and use the exact
    /// 1/3-stop powers of two behind them (1/128 s), as a real camera's shutter runs.
    #[arg(long)]
    pub apex: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct FrameReport {
    file: String,
    exposure_s: f64,
    format: Option<RawFormat>,
}

#[derive(Serialize)]
struct Report {
    phi: f64,
    sigma: f64,
    sigma_model: &'static str,
    valid_pixels: usize,
    roi_pixels: usize,
    saturated_pixels: usize,
    peak_rate: f64,
    mean_rate: f64,
    roi: Roi,
    roi_found: bool,
    unit: &'static str,
    frames: Vec<FrameReport>,
    saved: Vec<String>,
}

/// Splits `FILE@SECONDS`; seconds may be a decimal or a fraction like `1/250`.
fn parse_frame_arg(arg: &str) -> anyhow::Result<(PathBuf, Option<f64>)> {
    let Some((file, t)) = arg.rsplit_once('@') else {
        return Ok((PathBuf::from(arg), None));
    };
    let seconds = match t.split_once('/') {
        Some((n, d)) => {
            let n: f64 = n
                .trim()
                .parse()
                .with_context(|| format!("{arg}: exposure numerator {n:?}"))?;
            let d: f64 = d
                .trim()
                .parse()
                .with_context(|| format!("{arg}: exposure denominator {d:?}"))?;
            n / d
        }
        None => t
            .trim()
            .parse()
            .with_context(|| format!("{arg}: exposure {t:?} is not a number of seconds"))?,
    };
    if !(seconds.is_finite() && seconds > 0.0) {
        bail!("{arg}: exposure {t:?} must be a positive number of seconds");
    }
    Ok((PathBuf::from(file), Some(seconds)))
}

pub fn run(args: HdrArgs) -> anyhow::Result<ExitCode> {
    let opts = HdrOptions {
        saturation_fraction: args.saturation,
        roi_size: args.roi_size,
        noise: NoiseModel {
            gain_e_per_dn: args.gain,
            read_noise_dn: args.read_noise,
        },
    };
    let mut greens = Vec::with_capacity(args.frames.len());
    let mut frames = Vec::with_capacity(args.frames.len());
    for arg in &args.frames {
        let (path, exposure) = parse_frame_arg(arg)?;
        let exposure = if args.apex {
            exposure.map(apex_seconds)
        } else {
            exposure
        };
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let name = path.display().to_string();
        let mut g = hdr::decode_green(&bytes, &name, exposure, &opts)?;
        if args.apex && exposure.is_none() {
            // The EXIF time is the nominal name too.
            g.exposure_s = apex_seconds(g.exposure_s);
        }
        frames.push(FrameReport {
            file: name.clone(),
            exposure_s: g.exposure_s,
            format: RawFormat::from_file_name(&name),
        });
        greens.push(g);
    }
    let (est, map, roi) = hdr::measure_green(&greens, args.roi, &opts)?;
    let mut saved = Vec::new();
    if let Some(dir) = &args.save {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (npy, png) = map.save(dir, "hdr", Some(&roi))?;
        saved = vec![npy.display().to_string(), png.display().to_string()];
    }
    let report = Report {
        phi: est.phi,
        sigma: est.sigma,
        sigma_model: "shot + read + quantisation noise",
        valid_pixels: est.valid_pixels,
        roi_pixels: est.roi_pixels,
        saturated_pixels: est.saturated_pixels,
        peak_rate: est.peak_rate,
        mean_rate: est.mean_rate,
        roi,
        roi_found: args.roi.is_none(),
        unit: "DN/s summed over the ROI's green sites",
        frames,
        saved,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("phi    {:.6e} DN/s", report.phi);
        println!("sigma  {:.3e} DN/s ({})", report.sigma, report.sigma_model);
        println!(
            "valid  {} of {} green sites in the ROI ({} saturated in every exposure)",
            report.valid_pixels, report.roi_pixels, report.saturated_pixels
        );
        let how = if report.roi_found {
            "placed on the beam highlight"
        } else {
            "given"
        };
        println!("roi    {} ({how})", report.roi);
        for p in &report.saved {
            println!("saved  {p}");
        }
    }
    if est.saturated_pixels > 0 {
        eprintln!(
            "warning: {} ROI sites are saturated in every exposure; Φ misses them, add a shorter exposure",
            est.saturated_pixels
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_arguments_take_decimal_or_fraction_seconds() {
        assert_eq!(
            parse_frame_arg("a.nef").unwrap(),
            (PathBuf::from("a.nef"), None)
        );
        let (p, t) = parse_frame_arg("dir@x/b.dng@1/250").unwrap();
        assert_eq!(p, PathBuf::from("dir@x/b.dng"));
        assert!((t.unwrap() - 0.004).abs() < 1e-15);
        assert_eq!(parse_frame_arg("c.dng@0.5").unwrap().1, Some(0.5));
        assert!(
            parse_frame_arg("c.dng@fast")
                .unwrap_err()
                .to_string()
                .contains("c.dng@fast")
        );
        assert!(parse_frame_arg("c.dng@-1").is_err());
        assert!(parse_frame_arg("c.dng@1/0").is_err());
    }
}

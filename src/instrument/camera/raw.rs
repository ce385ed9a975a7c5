//! Raw files ⇄ [`Mosaic`]: decoding NEF and DNG with rawler (the production path) and writing
//! DNG with rawler's DNG writer (the simulated camera and tests).
//!
//! A [`Mosaic`] is the sensor's active area as recorded: one value per photosite in DN, the
//! colour filter pattern, black level per pattern position and the white level, all read from
//! the file, never assumed. Coordinates are relative to the active area's top-left corner.
//! Black-level patterns follow rawler's convention (phase relative to the full sensor origin) and
//! are re-phased to the active area here.

use super::RawFormat;
use rawler::decoders::RawDecodeParams;
use rawler::rawimage::RawPhotometricInterpretation;
use rawler::rawsource::RawSource;
use std::panic::{AssertUnwindSafe, catch_unwind};
use thiserror::Error;

/// A raw file that could not be read, with the file it came from.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("raw file {file}: {reason}")]
pub struct RawError {
    pub file: String,
    pub reason: String,
}

fn raw_err(file: &str, reason: impl Into<String>) -> RawError {
    RawError {
        file: file.to_string(),
        reason: reason.into(),
    }
}

/// Colour of one filter site, as rawler numbers them (0 R, 1 G, 2 B, 3 C, 4 M, 5 Y, 6 W).
pub const CFA_GREEN: u8 = 1;

/// The active area of a colour-filter-array raw frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Mosaic {
    pub width: usize,
    pub height: usize,
    /// Raw values in DN, row-major: `data[y * width + x]`.
    pub data: Vec<f32>,
    /// Period of the filter pattern, sites.
    pub cfa_width: usize,
    pub cfa_height: usize,
    /// Colour of pattern site `(y % cfa_height) * cfa_width + (x % cfa_width)`.
    pub cfa: Vec<u8>,
    /// Black level (DN) per position of a `black_width` × `black_height` repeat pattern.
    pub black: Vec<f32>,
    pub black_width: usize,
    pub black_height: usize,
    /// White level (DN): values at or above it are clipped.
    pub white: f32,
    pub make: String,
    pub model: String,
    /// Exposure time from the file's EXIF, seconds.
    pub exposure_s: Option<f64>,
    pub format: RawFormat,
}

impl Mosaic {
    /// Filter colour at site `(x, y)`.
    pub fn color_at(&self, x: usize, y: usize) -> u8 {
        self.cfa[(y % self.cfa_height) * self.cfa_width + (x % self.cfa_width)]
    }

    /// Black level at site `(x, y)`, DN.
    pub fn black_at(&self, x: usize, y: usize) -> f32 {
        self.black[(y % self.black_height) * self.black_width + (x % self.black_width)]
    }

    /// The filter pattern as letters, row by row (e.g. "RGGB").
    pub fn cfa_name(&self) -> String {
        self.cfa
            .iter()
            .map(|c| match c {
                0 => 'R',
                1 => 'G',
                2 => 'B',
                3 => 'C',
                4 => 'M',
                5 => 'Y',
                _ => '?',
            })
            .collect()
    }
}

/// Decodes a NEF or DNG file (format detected from content by rawler) into its [`Mosaic`].
pub fn decode(bytes: &[u8], file_name: &str) -> Result<Mosaic, RawError> {
    if bytes.is_empty() {
        return Err(raw_err(file_name, "file is empty"));
    }
    let source = RawSource::new_from_slice(bytes);
    let params = RawDecodeParams::default();
    // rawler asserts on some malformed input; a bad file must be an error, not a crash.
    let decoded = catch_unwind(AssertUnwindSafe(|| {
        let decoder = rawler::get_decoder(&source)?;
        let image = decoder.raw_image(&source, &params, false)?;
        let meta = decoder.raw_metadata(&source, &params).ok();
        let hint = format!("{:?}", decoder.format_hint());
        Ok::<_, rawler::RawlerError>((image, meta, hint))
    }));
    let (image, meta, hint) = match decoded {
        Ok(Ok(v)) => v,
        Ok(Err(e)) => return Err(raw_err(file_name, format!("not a readable raw file: {e}"))),
        Err(_) => {
            return Err(raw_err(
                file_name,
                "rawler failed on this file (corrupt or unsupported)",
            ));
        }
    };
    let format = match hint.as_str() {
        "DNG" => RawFormat::Dng,
        "NEF" | "NRW" => RawFormat::Nef,
        other => {
            return Err(raw_err(
                file_name,
                format!("{other} raw files are not supported (NEF or DNG only)"),
            ));
        }
    };
    let cfa = match &image.photometric {
        RawPhotometricInterpretation::Cfa(config) if image.cpp == 1 => config.cfa.clone(),
        _ => {
            return Err(raw_err(
                file_name,
                "image is not a colour-filter-array mosaic (linear or demosaiced raw data)",
            ));
        }
    };
    if cfa.width == 0 || cfa.height == 0 {
        return Err(raw_err(file_name, "file has no CFA pattern"));
    }
    let full_w = image.width;
    let full_h = image.height;
    let (x0, y0, w, h) = match image.active_area {
        Some(r) if r.d.w > 0 && r.d.h > 0 && r.p.x + r.d.w <= full_w && r.p.y + r.d.h <= full_h => {
            (r.p.x, r.p.y, r.d.w, r.d.h)
        }
        _ => (0, 0, full_w, full_h),
    };
    let all = image.data.as_f32();
    if all.len() < full_w * full_h {
        return Err(raw_err(
            file_name,
            format!("{} samples for a {full_w}×{full_h} image", all.len()),
        ));
    }
    let mut data = Vec::with_capacity(w * h);
    for row in y0..y0 + h {
        data.extend_from_slice(&all[row * full_w + x0..row * full_w + x0 + w]);
    }
    let mut pattern = Vec::with_capacity(cfa.width * cfa.height);
    for r in 0..cfa.height {
        for c in 0..cfa.width {
            pattern.push(cfa.color_at(r + y0, c + x0) as u8);
        }
    }
    let bl = &image.blacklevel;
    let (bw, bh) = (bl.width.max(1), bl.height.max(1));
    let levels = bl.as_vec();
    if levels.len() < bw * bh * bl.cpp.max(1) {
        return Err(raw_err(
            file_name,
            "black level pattern is shorter than its repeat size",
        ));
    }
    let cpp = bl.cpp.max(1);
    let mut black = Vec::with_capacity(bw * bh);
    for r in 0..bh {
        for c in 0..bw {
            black.push(levels[(((r + y0) % bh) * bw + (c + x0) % bw) * cpp]);
        }
    }
    let white = image
        .whitelevel
        .0
        .first()
        .copied()
        .unwrap_or(u16::MAX as u32) as f32;
    if black.iter().any(|b| !b.is_finite() || *b >= white) {
        return Err(raw_err(
            file_name,
            format!("black level {black:?} is not below the white level {white}"),
        ));
    }
    let exposure_s = meta
        .as_ref()
        .and_then(|m| m.exif.exposure_time)
        .filter(|r| r.d != 0 && r.n != 0)
        .map(|r| r.n as f64 / r.d as f64);
    Ok(Mosaic {
        width: w,
        height: h,
        data,
        cfa_width: cfa.width,
        cfa_height: cfa.height,
        cfa: pattern,
        black,
        black_width: bw,
        black_height: bh,
        white,
        make: image.make.clone(),
        model: image.model.clone(),
        exposure_s,
        format,
    })
}

/// What to put into a DNG file (one 16-bit CFA raw image, uncompressed).
#[derive(Debug, Clone)]
pub struct DngSpec<'a> {
    pub width: usize,
    pub height: usize,
    /// Raw values, row-major.
    pub data: &'a [u16],
    /// Filter pattern as letters row by row, 2×2: "RGGB", "GRBG", "GBRG" or "BGGR".
    pub cfa: &'a str,
    pub black: u16,
    pub white: u16,
    pub make: &'a str,
    pub model: &'a str,
    /// Written as EXIF ExposureTime when given.
    pub exposure_s: Option<f64>,
}

/// Writes `spec` as a DNG file with rawler's DNG writer.
///
/// # Panics
/// If `data.len() != width * height` or `cfa` is not a 2×2 pattern of R, G, B (programmer errors).
pub fn write_dng(spec: &DngSpec) -> Result<Vec<u8>, RawError> {
    use rawler::cfa::{CFA, PlaneColor};
    use rawler::decoders::Camera;
    use rawler::dng::writer::DngWriter;
    use rawler::dng::{CropMode, DNG_VERSION_V1_4, DngCompression, DngPhotometricConversion};
    use rawler::pixarray::PixU16;
    use rawler::rawimage::{BlackLevel, CFAConfig, RawImage, WhiteLevel};
    use rawler::tags::ExifTag;

    assert_eq!(spec.data.len(), spec.width * spec.height, "DNG data size");
    assert!(
        spec.cfa.len() == 4 && spec.cfa.chars().all(|c| matches!(c, 'R' | 'G' | 'B')),
        "DNG CFA pattern {:?}",
        spec.cfa
    );
    let name = "simulated.dng";
    let cfa = CFA::new(spec.cfa);
    let mut cam = Camera::new();
    cam.make = spec.make.to_string();
    cam.model = spec.model.to_string();
    cam.clean_make = spec.make.to_string();
    cam.clean_model = spec.model.to_string();
    cam.cfa = cfa.clone();
    cam.real_bps = 16;
    let photometric =
        RawPhotometricInterpretation::Cfa(CFAConfig::new(&cfa, &PlaneColor::new("RGB")));
    let image = RawImage::new(
        cam,
        PixU16::new_with(spec.data.to_vec(), spec.width, spec.height),
        1,
        [1.0, 1.0, 1.0, f32::NAN],
        photometric,
        Some(BlackLevel::new(&[spec.black as u32], 1, 1, 1)),
        Some(WhiteLevel::new(vec![spec.white as u32])),
        false,
    );
    let mut buf = std::io::Cursor::new(Vec::new());
    let fail = |e: rawler::dng::writer::DngError| raw_err(name, format!("DNG writer: {e}"));
    let mut dng = DngWriter::new(&mut buf, DNG_VERSION_V1_4).map_err(fail)?;
    let mut raw = dng.subframe(0);
    raw.raw_image(
        &image,
        CropMode::None,
        DngCompression::Uncompressed,
        DngPhotometricConversion::Original,
        1,
    )
    .map_err(fail)?;
    raw.finalize().map_err(fail)?;
    dng.load_base_tags(&image).map_err(fail)?;
    if let Some(t) = spec.exposure_s {
        dng.exif_ifd_mut()
            .add_tag(ExifTag::ExposureTime, exposure_rational(t));
    }
    dng.close().map_err(fail)?;
    Ok(buf.into_inner())
}

/// An exposure time as the rational EXIF stores: 1/n below a second, n/10 above.
fn exposure_rational(t: f64) -> rawler::formats::tiff::Rational {
    use rawler::formats::tiff::Rational;
    if t < 1.0 {
        // Enough denominator resolution that 1/3 stop steps survive exactly to 1e-6.
        let d = 1_000_000u32;
        Rational::new((t * d as f64).round().max(1.0) as u32, d)
    } else {
        Rational::new((t * 1000.0).round() as u32, 1000)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A minimal little-endian DNG written byte by byte (TIFF 6 + DNG tags), independent of
    /// rawler's writer, so decoding is checked against values we put there ourselves.
    fn handmade_dng(w: u16, h: u16, data: &[u16], cfa: [u8; 4], black: u16, white: u16) -> Vec<u8> {
        struct Tag(u16, u16, u32, Vec<u8>); // tag, type, count, value bytes
        let short = |v: &[u16]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let long = |v: u32| v.to_le_bytes().to_vec();
        let pixels: Vec<u8> = short(data);
        let mut tags = vec![
            Tag(254, 4, 1, long(0)),                   // NewSubfileType: main image
            Tag(256, 3, 1, short(&[w])),               // ImageWidth
            Tag(257, 3, 1, short(&[h])),               // ImageLength
            Tag(258, 3, 1, short(&[16])),              // BitsPerSample
            Tag(259, 3, 1, short(&[1])),               // Compression: none
            Tag(262, 3, 1, short(&[32803])),           // Photometric: CFA
            Tag(273, 4, 1, long(0)),                   // StripOffsets (patched)
            Tag(277, 3, 1, short(&[1])),               // SamplesPerPixel
            Tag(278, 3, 1, short(&[h])),               // RowsPerStrip
            Tag(279, 4, 1, long(pixels.len() as u32)), // StripByteCounts
            Tag(33421, 3, 2, short(&[2, 2])),          // CFARepeatPatternDim
            Tag(33422, 1, 4, cfa.to_vec()),            // CFAPattern
            Tag(50706, 1, 4, vec![1, 4, 0, 0]),        // DNGVersion
            Tag(50714, 3, 1, short(&[black])),         // BlackLevel
            Tag(50717, 3, 1, short(&[white])),         // WhiteLevel
        ];
        tags.sort_by_key(|t| t.0);
        let ifd_offset = 8u32;
        let ifd_len = 2 + 12 * tags.len() as u32 + 4;
        let mut extra: Vec<u8> = Vec::new(); // out-of-line values
        let extra_base = ifd_offset + ifd_len;
        let mut entries = Vec::new();
        for t in &tags {
            let mut e = Vec::new();
            e.extend(t.0.to_le_bytes());
            e.extend(t.1.to_le_bytes());
            e.extend(t.2.to_le_bytes());
            if t.3.len() <= 4 {
                let mut v = t.3.clone();
                v.resize(4, 0);
                e.extend(v);
            } else {
                e.extend((extra_base + extra.len() as u32).to_le_bytes());
                extra.extend(&t.3);
            }
            entries.push(e);
        }
        let pixel_offset = extra_base + extra.len() as u32;
        let strip = tags.iter().position(|t| t.0 == 273).unwrap();
        entries[strip][8..12].copy_from_slice(&pixel_offset.to_le_bytes());
        let mut out = vec![b'I', b'I', 42, 0];
        out.extend(ifd_offset.to_le_bytes());
        out.extend((tags.len() as u16).to_le_bytes());
        for e in entries {
            out.extend(e);
        }
        out.extend(0u32.to_le_bytes());
        out.extend(extra);
        out.extend(pixels);
        out
    }

    fn ramp(w: usize, h: usize) -> Vec<u16> {
        (0..w * h).map(|i| (100 + (i * 37) % 4000) as u16).collect()
    }

    #[test]
    fn rawler_decodes_a_handmade_dng_exactly_with_its_cfa_black_and_white() {
        let (w, h) = (10usize, 6usize);
        let data = ramp(w, h);
        // GRBG, not the RGGB the simulator writes: the pattern must come from the file.
        let bytes = handmade_dng(w as u16, h as u16, &data, [1, 0, 2, 1], 64, 4095);
        let m = decode(&bytes, "hand.dng").unwrap();
        assert_eq!((m.width, m.height), (w, h));
        assert_eq!(m.format, RawFormat::Dng);
        assert_eq!(m.cfa_name(), "GRBG");
        assert_eq!(m.color_at(0, 0), CFA_GREEN);
        assert_eq!(m.color_at(1, 0), 0);
        assert_eq!(m.color_at(0, 1), 2);
        assert_eq!(m.black_at(3, 3), 64.0);
        assert_eq!(m.white, 4095.0);
        let want: Vec<f32> = data.iter().map(|&v| v as f32).collect();
        assert_eq!(m.data, want);
    }

    #[test]
    fn rawler_writer_round_trips_pixels_pattern_levels_and_exposure() {
        let (w, h) = (40usize, 18usize);
        let data = ramp(w, h);
        let spec = DngSpec {
            width: w,
            height: h,
            data: &data,
            cfa: "RGGB",
            black: 512,
            white: 16383,
            make: "gonio",
            model: "test",
            exposure_s: Some(1.0 / 250.0),
        };
        let bytes = write_dng(&spec).unwrap();
        let m = decode(&bytes, "w.dng").unwrap();
        assert_eq!((m.width, m.height), (w, h));
        assert_eq!(m.cfa_name(), "RGGB");
        assert_eq!(m.black_at(0, 0), 512.0);
        assert_eq!(m.white, 16383.0);
        assert_eq!(m.data, data.iter().map(|&v| v as f32).collect::<Vec<_>>());
        let t = m.exposure_s.expect("exposure time in EXIF");
        assert!((t - 0.004).abs() < 1e-9, "{t}");
    }

    #[test]
    fn garbage_and_truncated_files_are_errors_naming_the_file() {
        let e = decode(b"definitely not a raw file", "junk.nef").unwrap_err();
        assert_eq!(e.file, "junk.nef");
        let data = ramp(8, 8);
        let bytes = handmade_dng(8, 8, &data, [0, 1, 1, 2], 0, 4095);
        let cut = &bytes[..bytes.len() - 50];
        let e = decode(cut, "cut.dng").unwrap_err();
        assert!(e.to_string().contains("cut.dng"), "{e}");
        assert!(decode(&[], "empty.dng").is_err());
    }
}

//! BCR-STM / BCRF (`.bcr`, `.bcrf`; Image Metrology SPIP and instruments that export through
//! it): a text header of `key = value` lines (`%` and `#` lines are comments) of `headersize`
//! characters, in Latin-1 or, for the `_unicode` variants, UTF-16LE (then the header takes
//! `2 · headersize` bytes); the image follows, `xpixels` × `ypixels` values, x fastest, rows in
//! file order: i16 for `bcrstm`, f32 for `bcrf`, little-endian unless `intelmode = 0`.
//!
//! A value is `raw · bit2nm` in `zunit` (SurfaceTopography's reading; `bit2nm` is a scale despite
//! its name); lateral sizes `xlength`/`ylength` in `xunit`/`yunit`. Points equal to
//! `voidpixels` are missing and become NaN.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;
use super::units;

/// Whether `bytes` start with `fileformat = bcrstm`/`bcrf`, in Latin-1 or UTF-16LE.
pub fn detect(bytes: &[u8]) -> bool {
    let head = decode(&bytes[..bytes.len().min(128)], is_utf16(bytes));
    let head = head.trim_start_matches('\u{feff}');
    head.starts_with("fileformat = bcrstm") || head.starts_with("fileformat = bcrf")
}

fn is_utf16(bytes: &[u8]) -> bool {
    bytes.len() >= 4 && bytes[1] == 0 && bytes[3] == 0
}

fn decode(bytes: &[u8], utf16: bool) -> String {
    if utf16 {
        let units: Vec<u16> = bytes
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        String::from_utf16_lossy(&units)
    } else {
        bytes.iter().map(|&b| b as char).collect()
    }
}

/// Parses the one image of a BCR-STM or BCRF file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(
            0,
            "no `fileformat = bcrstm` or `bcrf` line",
        ));
    }
    let utf16 = is_utf16(bytes);
    let width = if utf16 { 2 } else { 1 };
    // The header size is itself in the header; read up to the smallest header first.
    let probe = decode(&bytes[..bytes.len().min(2048 * width)], utf16);
    let header_chars = probe
        .lines()
        .enumerate()
        .find_map(|(k, l)| {
            let (key, v) = l.split_once('=')?;
            (key.trim() == "headersize").then(|| (k, v.trim().to_string()))
        })
        .ok_or_else(|| Malformed::field("headersize", "missing in the first 2048 characters"))?;
    let header_size = header_chars
        .1
        .parse::<usize>()
        .ok()
        .and_then(|n| n.checked_mul(width))
        .ok_or_else(|| {
            Malformed::at_line(
                header_chars.0 + 1,
                format!("headersize `{}` is not a count", header_chars.1),
            )
        })?;
    let head = Bytes::le(bytes).slice(0, header_size, "header")?;
    let text = decode(head, utf16);
    let mut fields: Vec<(String, String, usize)> = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let line = line.trim_matches(|c: char| c.is_whitespace() || c == '\0' || c == '\u{feff}');
        if line.is_empty() || line.starts_with('%') || line.starts_with('#') {
            continue;
        }
        if let Some((key, v)) = line.split_once('=') {
            fields.push((key.trim().to_string(), v.trim().to_string(), k + 1));
        }
    }
    let get = |key: &str| {
        fields
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, l)| (v.as_str(), *l))
            .ok_or_else(|| Malformed::field(key, "missing in the header"))
    };
    let number = |key: &str| -> Result<f64, Malformed> {
        let (v, l) = get(key)?;
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| Malformed::at_line(l, format!("`{key} = {v}` is not a number")))
    };
    let count = |key: &str| -> Result<usize, Malformed> {
        let (v, l) = get(key)?;
        v.parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| {
            Malformed::at_line(l, format!("`{key} = {v}` is not a positive integer"))
        })
    };
    let (format, _) = get("fileformat")?;
    let num = if format.starts_with("bcrf") {
        Num::F32
    } else {
        Num::I16
    };
    let (nx, ny) = (count("xpixels")?, count("ypixels")?);
    let big_endian = get("intelmode").is_ok_and(|(v, _)| v == "0");
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| Malformed::field("ypixels", "grid is too large"))?;
    let b = Bytes {
        data: bytes,
        big_endian,
    };
    let raw = num.read_all(b, header_size, n, "image data")?;
    let scale = number("bit2nm").unwrap_or(1.0);
    let void = number("voidpixels").ok();
    let (size_x, size_y) = (number("xlength")?, number("ylength")?);
    let xy_unit = get("xunit").map_or("nm", |(v, _)| v).to_string();
    let y_unit = get("yunit").map_or(xy_unit.as_str(), |(v, _)| v);
    let size_y = size_y * units::length_factor(y_unit, &xy_unit).unwrap_or(1.0);
    let unit = get("zunit").map_or("nm", |(v, _)| v).to_string();
    // The void marker is printed rounded (`3.402823E+38` for f32::MAX): compare to 1e-6.
    let is_void = |r: f64| void.is_some_and(|v| r == v || (r - v).abs() <= 1e-6 * v.abs());
    let data = raw
        .into_iter()
        .map(|r| {
            if is_void(r) || !r.is_finite() {
                f64::NAN
            } else {
                r * scale
            }
        })
        .collect();
    Ok(vec![Channel {
        name: "Topography".into(),
        unit: units::canonical(&unit),
        nx,
        ny,
        size_x,
        size_y,
        xy_unit: units::canonical(&xy_unit),
        data,
    }])
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn header(format: &str) -> String {
        let mut h = format!(
            "fileformat = {format}\n%\nheadersize = 256\nxpixels = 3\nypixels = 2\nxlength = 300\n\
             ylength = 200\nxunit = nm\nyunit = nm\nzunit = um\nbit2nm = 0.5\nvoidpixels = 3.402823E+38\n"
        );
        while h.len() < 256 {
            h.push(' ');
        }
        h
    }

    pub(crate) fn bcrf_unicode() -> Vec<u8> {
        let mut b: Vec<u8> = header("bcrf_unicode")
            .encode_utf16()
            .flat_map(u16::to_le_bytes)
            .collect();
        for v in [1.0f32, 2.0, f32::MAX, 4.0, 5.0, 6.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn unicode_float_image_scales_and_masks_void_points() {
        let c = &parse(&bcrf_unicode()).unwrap()[0];
        assert_eq!((c.nx, c.ny, c.size_x, c.size_y), (3, 2, 300.0, 200.0));
        assert_eq!((c.unit.as_str(), c.xy_unit.as_str()), ("\u{b5}m", "nm"));
        assert_eq!((c.at(1, 0), c.at(2, 1)), (1.0, 3.0));
        assert!(c.at(2, 0).is_nan());
    }

    #[test]
    fn latin1_integer_image_reads_big_endian_when_told() {
        let mut b = header("bcrstm")
            .replace("bit2nm", "intelmode = 0\nbit2nm")
            .into_bytes();
        b.truncate(256);
        for v in [1i16, -2, 3, 4, 5, 6] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        let c = &parse(&b).unwrap()[0];
        assert_eq!(c.at(1, 0), -1.0);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&bcrf_unicode(), parse, true);
    }
}

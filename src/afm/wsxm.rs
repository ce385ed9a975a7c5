//! WSxM (Nanotec/UAM; `.top` topography, `.stp` processed, `.f.top`/`.b.top` forward and
//! backward scans, also `.ch1`, `.cur`): three fixed Latin-1 lines (`WSxM file copyright …`,
//! `SxM Image file`, `Image header size: N`), then `[Section]` blocks of `Key: value` up to
//! `[Header end]`; the image starts at byte N, `Number of columns` × `Number of rows` values
//! of `Image Data Type` (`short`/`integer` i16, `float` f32, `double` f64), little-endian,
//! x fastest, rows in file order (as Gwyddion and SurfaceTopography show them).
//!
//! Scaling, as WSxM defines it and Gwyddion, AFMReader and SurfaceTopography apply it: the data
//! span exactly `General Info: Z Amplitude` (e.g. `18.8851 nm`), so a value is
//! `raw · amplitude / (max − min)` over the image. (SurfaceTopography takes max and min from the
//! header's rounded `Miscellaneous: Maximum/Minimum`; this reader from the data, so the two
//! agree to the header's six significant digits.) Lateral sizes are `Control: X Amplitude` and
//! `Y Amplitude`. The channel is named by `Acquisition channel` and, when present, the
//! `X scanning direction` (`Topography (Forward)`), which is what tells the two files of a
//! `.f.top`/`.b.top` pair apart; [`super::open`] reads such a pair as one scan.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;
use std::collections::HashMap;

const MAGIC: &[u8] = b"WSxM file copyright";

/// Whether `bytes` start with the WSxM copyright line and the image-file line.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC) && bytes.windows(14).take(200).any(|w| w == b"SxM Image file")
}

fn latin1(bytes: &[u8]) -> String {
    bytes.iter().map(|&b| b as char).collect()
}

/// `(value, unit)` from `600 nm`; the unit may be empty.
fn quantity(
    fields: &HashMap<String, (String, usize)>,
    key: &str,
) -> Result<(f64, String), Malformed> {
    let (v, line) = fields
        .get(key)
        .ok_or_else(|| Malformed::field(key, "missing in the header"))?;
    let mut words = v.split_whitespace();
    let x = words
        .next()
        .and_then(|w| w.replace(',', ".").parse::<f64>().ok())
        .filter(|x| x.is_finite())
        .ok_or_else(|| Malformed::at_line(*line, format!("`{key}: {v}` is not a number")))?;
    Ok((x, words.collect::<Vec<_>>().join(" ")))
}

/// Parses the one image of a WSxM file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(
            0,
            "no `WSxM file copyright` / `SxM Image file` lines",
        ));
    }
    let head = latin1(&bytes[..bytes.len().min(512)]);
    let size_line = head
        .lines()
        .position(|l| l.trim_start().starts_with("Image header size:"))
        .ok_or_else(|| Malformed::at_line(3, "no `Image header size:` line"))?;
    let header_size: usize = head
        .lines()
        .nth(size_line)
        .and_then(|l| l.split(':').nth(1))
        .and_then(|v| v.trim().parse().ok())
        .ok_or_else(|| Malformed::at_line(size_line + 1, "`Image header size` is not a number"))?;
    if header_size > bytes.len() {
        return Err(Malformed::at_line(
            size_line + 1,
            format!(
                "header size {header_size} is past the end of the file ({} bytes)",
                bytes.len()
            ),
        ));
    }
    let text = latin1(&bytes[..header_size]);
    // `Section: Key` → (value, 1-based line).
    let mut fields: HashMap<String, (String, usize)> = HashMap::new();
    let mut section: Option<String> = None;
    let mut ended = false;
    for (k, raw) in text.lines().enumerate().skip(size_line + 1) {
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with('[') && line.ends_with(']') {
            let name = line[1..line.len() - 1].trim().to_string();
            if name.eq_ignore_ascii_case("Header end") {
                ended = true;
                break;
            }
            section = Some(name);
            continue;
        }
        let Some(s) = &section else {
            return Err(Malformed::at_line(
                k + 1,
                "header entry before any `[Section]`",
            ));
        };
        if let Some((key, value)) = line.split_once(':') {
            fields.insert(
                format!("{s}: {}", key.trim()),
                (value.trim().to_string(), k + 1),
            );
        }
    }
    if !ended {
        return Err(Malformed::at_offset(
            header_size,
            "no `[Header end]` within the declared header size",
        ));
    }
    let count = |key: &str| -> Result<usize, Malformed> {
        let (v, line) = fields
            .get(key)
            .ok_or_else(|| Malformed::field(key, "missing in the header"))?;
        v.parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| {
            Malformed::at_line(*line, format!("`{key}: {v}` is not a positive integer"))
        })
    };
    let nx = count("General Info: Number of columns")?;
    let ny = count("General Info: Number of rows")?;
    let num = match fields.get("General Info: Image Data Type") {
        None => Num::I16,
        Some((t, line)) => match t.to_ascii_lowercase().as_str() {
            "short" | "integer" => Num::I16,
            "float" => Num::F32,
            "double" => Num::F64,
            other => {
                return Err(Malformed::at_line(
                    *line,
                    format!("image data type `{other}`; known are short, integer, float, double"),
                ));
            }
        },
    };
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| Malformed::field("General Info: Number of rows", "grid is too large"))?;
    let raw = num.read_all(Bytes::le(bytes), header_size, n, "image data")?;
    let (amplitude, unit) = quantity(&fields, "General Info: Z Amplitude")?;
    let scale = if num == Num::I16 {
        let (lo, hi) = raw
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if hi > lo { amplitude / (hi - lo) } else { 1.0 }
    } else {
        1.0
    };
    let (size_x, xy_unit) = quantity(&fields, "Control: X Amplitude")?;
    let (size_y, y_unit) = quantity(&fields, "Control: Y Amplitude")?;
    // Lateral sizes share one unit here; convert y if the file spells it differently.
    let size_y = match super::units::length_factor(&y_unit, &xy_unit) {
        Some(f) => size_y * f,
        None => size_y,
    };
    let mut name = fields
        .get("General Info: Acquisition channel")
        .map(|(v, _)| v.clone())
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| "Topography".to_string());
    if let Some((dir, _)) = fields.get("General Info: X scanning direction") {
        name = format!("{name} ({dir})");
    }
    let unit = if unit == "a.u." { String::new() } else { unit };
    Ok(vec![Channel {
        name,
        unit,
        nx,
        ny,
        size_x,
        size_y,
        xy_unit: super::units::canonical(&xy_unit),
        // Rotated by 180°: reversing the whole grid reverses both axes.
        data: raw.into_iter().rev().map(|v| v * scale).collect(),
    }])
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A 3 × 2 `short` image spanning 7.5 nm over a 600 nm × 300 nm scan.
    pub(crate) fn file() -> Vec<u8> {
        let body = "\r\n[Control]\r\n\r\n    X Amplitude: 600 nm\r\n    Y Amplitude: 0.3 \u{b5}m\r\n\r\n\
                    [General Info]\r\n\r\n    Acquisition channel: Topography\r\n    Image Data Type: short\r\n\
                    \x20   Number of columns: 3\r\n    Number of rows: 2\r\n    X scanning direction: Backward\r\n\
                    \x20   Z Amplitude: 7.5 nm\r\n\r\n[Header end]\r\n";
        let first = "WSxM file copyright UAM\r\nSxM Image file\r\nImage header size: ";
        let len = first.len() + 4 + 2 + body.chars().count();
        let h = format!("{first}{len:04}\r\n{body}");
        let mut b: Vec<u8> = h.chars().map(|c| c as u8).collect();
        assert_eq!(b.len(), len);
        for v in [-5i16, 0, 10, 5, 1, 2] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn scales_the_data_range_to_the_z_amplitude() {
        let ch = parse(&file()).unwrap();
        let c = &ch[0];
        assert_eq!(
            (c.name.as_str(), c.unit.as_str(), c.nx, c.ny),
            ("Topography (Backward)", "nm", 3, 2)
        );
        assert_eq!(
            (c.size_x, c.size_y, c.xy_unit.as_str()),
            (600.0, 300.0, "nm")
        );
        // Range −5..10 is 15 counts for 7.5 nm: 0.5 nm per count; stored rotated by 180°.
        assert_eq!(c.data, vec![1.0, 0.5, 2.5, 5.0, 0.0, -2.5]);
    }

    #[test]
    fn float_data_are_already_heights() {
        let f = file();
        let text: Vec<u8> = f[..f.len() - 12].to_vec();
        let at = text.windows(5).position(|w| w == b"short").unwrap();
        let mut b = text[..at].to_vec();
        b.extend_from_slice(b"float");
        b.extend_from_slice(&text[at + 5..]);
        for v in [1.5f32, -2.0, 0.0, 4.0, 8.0, 16.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        let c = &parse(&b).unwrap()[0];
        assert_eq!(c.data, vec![16.0, 8.0, 4.0, 0.0, -2.0, 1.5]);
    }

    #[test]
    fn short_data_and_a_missing_end_are_located() {
        let f = file();
        let e = parse(&f[..f.len() - 1]).unwrap_err();
        assert!(e.what.contains("image data"), "{}", e.what);
        let cut = String::from_utf8_lossy(&f).replace("[Header end]", "[Header mid]");
        let e = parse(cut.as_bytes()).unwrap_err();
        assert!(e.what.contains("Header end"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}

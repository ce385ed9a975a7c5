//! Gwyddion Simple Field (`.gsf`): the text header `Gwyddion Simple Field 1.0\n`, lines
//! `Key = Value` (`XRes`, `YRes`, `XReal`, `YReal`, `XYUnits`, `ZUnits`, optional `Title`,
//! `XOffset`, `YOffset`), 1 to 4 NUL bytes padding the header to a multiple of 4, then
//! `XRes × YRes` little-endian `f32` values, x fastest. `XReal`/`YReal` are the full widths.
//! Gwyddion lets `XReal`/`YReal` default to 1 (m) when absent; here they are required, since a
//! defaulted size would turn into a plausible but wrong sample spacing. A missing `ZUnits`
//! leaves the unit empty, so the channel cannot be taken as heights.

use super::error::{AfmError, Malformed};
use super::scan::Channel;
use std::io::Write;
use std::path::Path;

/// The magic line every file starts with.
pub const MAGIC: &[u8] = b"Gwyddion Simple Field 1.0\n";

/// Whether `bytes` start like a GSF file.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
}

/// Parses one GSF file into its single channel.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(
            0,
            "missing the `Gwyddion Simple Field 1.0` magic line",
        ));
    }
    let Some(nul) = bytes.iter().position(|&b| b == 0) else {
        return Err(Malformed::at_offset(
            bytes.len(),
            "header is not terminated by NUL padding",
        ));
    };
    let header = std::str::from_utf8(&bytes[MAGIC.len()..nul]).map_err(|e| {
        Malformed::at_offset(MAGIC.len() + e.valid_up_to(), "header is not UTF-8 text")
    })?;
    let mut fields: Vec<(&str, &str)> = Vec::new();
    for (k, line) in header.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((key, value)) = line.split_once('=') else {
            return Err(Malformed::at_line(
                k + 2,
                format!("expected `Key = Value`, found `{line}`"),
            ));
        };
        fields.push((key.trim(), value.trim()));
    }
    let get = |key: &str| fields.iter().find(|(k, _)| *k == key).map(|(_, v)| *v);
    let res = |key: &str| -> Result<usize, Malformed> {
        let v = get(key).ok_or_else(|| Malformed::field(key, "missing"))?;
        match v.parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(Malformed::field(
                key,
                format!("`{v}` is not a positive integer"),
            )),
        }
    };
    let real = |key: &str| -> Result<f64, Malformed> {
        let v = get(key)
            .ok_or_else(|| Malformed::field(key, "missing (the physical size is needed)"))?;
        match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
            _ => Err(Malformed::field(
                key,
                format!("`{v}` is not a positive number"),
            )),
        }
    };
    let (nx, ny) = (res("XRes")?, res("YRes")?);
    let (size_x, size_y) = (real("XReal")?, real("YReal")?);
    // 1 to 4 NULs: the data start at the first multiple of 4 after the first NUL.
    let start = (nul / 4 + 1) * 4;
    if let Some(&b) = bytes[nul..start.min(bytes.len())].iter().find(|&&b| b != 0) {
        return Err(Malformed::at_offset(
            nul,
            format!("padding contains byte {b:#04x}, expected NULs"),
        ));
    }
    let expected = nx
        .checked_mul(ny)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| Malformed::field("XRes", format!("{nx} × {ny} points is too large")))?;
    let available = bytes.len().saturating_sub(start);
    if available != expected {
        return Err(Malformed::at_offset(
            start,
            format!(
                "{nx} × {ny} f32 values need {expected} bytes of data, the file has {available}"
            ),
        ));
    }
    let data = bytes[start..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
        .collect();
    Ok(vec![Channel {
        name: get("Title").unwrap_or("Data").to_string(),
        unit: get("ZUnits").unwrap_or("").to_string(),
        nx,
        ny,
        size_x,
        size_y,
        xy_unit: get("XYUnits").unwrap_or("").to_string(),
        data,
    }])
}

/// Unit spelled in ASCII for the header (readers such as NumPy scripts expect `um`).
fn ascii_unit(unit: &str) -> &str {
    match unit {
        "\u{b5}m" | "\u{3bc}m" | "~m" => "um",
        other => other,
    }
}

/// Writes `channel` as GSF the way Gwyddion does: header, NUL padding to a multiple of 4
/// (1 to 4 bytes), values as little-endian `f32` (so heights keep ~7 significant digits).
pub fn write(w: &mut impl Write, channel: &Channel) -> std::io::Result<()> {
    let mut header = String::from_utf8_lossy(MAGIC).into_owned();
    // Newlines in a title would break the line-based header.
    let title: String = channel
        .name
        .chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect();
    header.push_str(&format!(
        "XRes = {}\nYRes = {}\nXReal = {}\nYReal = {}\nXYUnits = {}\nZUnits = {}\nTitle = {}\n",
        channel.nx,
        channel.ny,
        channel.size_x,
        channel.size_y,
        ascii_unit(&channel.xy_unit),
        ascii_unit(&channel.unit),
        title
    ));
    let mut bytes = header.into_bytes();
    let pad = 4 - bytes.len() % 4;
    bytes.resize(bytes.len() + pad, 0);
    bytes.reserve(channel.data.len() * 4);
    for v in &channel.data {
        bytes.extend_from_slice(&(*v as f32).to_le_bytes());
    }
    w.write_all(&bytes)
}

/// Writes `channel` to a `.gsf` file at `path`.
pub fn save(path: impl AsRef<Path>, channel: &Channel) -> Result<(), AfmError> {
    let path = path.as_ref();
    let io = |source| AfmError::Io {
        file: path.display().to_string(),
        source,
    };
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    write(&mut f, channel).map_err(io)?;
    f.flush().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channel(nx: usize, ny: usize) -> Channel {
        Channel {
            name: "Height".into(),
            unit: "nm".into(),
            nx,
            ny,
            size_x: 80.0,
            size_y: 1.25,
            xy_unit: "\u{b5}m".into(),
            data: (0..nx * ny)
                .map(|k| (k as f64 * 0.37).sin() * 100.0)
                .collect(),
        }
    }

    #[test]
    fn round_trip_keeps_grid_units_and_f32_values() {
        for nx in 1..=6 {
            // Varying widths move the header length through every padding case.
            let c = channel(nx, 3);
            let mut buf = Vec::new();
            write(&mut buf, &c).unwrap();
            let header_end = buf.len() - nx * 3 * 4;
            assert_eq!(header_end % 4, 0);
            assert_eq!(buf[header_end - 1], 0);
            let back = parse(&buf).unwrap().remove(0);
            assert_eq!(
                (back.nx, back.ny, back.size_x, back.size_y),
                (nx, 3, 80.0, 1.25)
            );
            assert_eq!(
                (
                    back.unit.as_str(),
                    back.xy_unit.as_str(),
                    back.name.as_str()
                ),
                ("nm", "um", "Height")
            );
            for (a, b) in c.data.iter().zip(&back.data) {
                assert_eq!(*b, *a as f32 as f64);
            }
        }
    }

    #[test]
    fn reads_a_hand_made_file() {
        // Built byte by byte as the Gwyddion documentation describes it.
        let mut f = b"Gwyddion Simple Field 1.0\nXRes = 2\nYRes = 1\nXReal = 1e-6\nYReal = 5e-7\nZUnits = m\nXYUnits = m\n".to_vec();
        while !f.len().is_multiple_of(4) || f.last() != Some(&0) {
            f.push(0);
        }
        f.extend_from_slice(&1.5f32.to_le_bytes());
        f.extend_from_slice(&(-2.0f32).to_le_bytes());
        let c = parse(&f).unwrap().remove(0);
        assert_eq!(c.data, vec![1.5, -2.0]);
        assert_eq!(c.dx_um().unwrap(), 0.5);
        assert_eq!(c.heights_um().unwrap(), vec![1.5e6, -2.0e6]);
    }

    #[test]
    fn truncated_data_is_an_error_with_sizes() {
        let mut buf = Vec::new();
        write(&mut buf, &channel(4, 4)).unwrap();
        buf.truncate(buf.len() - 3);
        let e = parse(&buf).unwrap_err();
        assert!(
            e.what.contains("need 64 bytes of data, the file has 61"),
            "{}",
            e.what
        );
    }

    #[test]
    fn absurd_declared_size_is_refused_before_allocating() {
        let mut f = b"Gwyddion Simple Field 1.0\nXRes = 4000000000\nYRes = 4000000000\nXReal = 1\nYReal = 1\n".to_vec();
        f.resize(f.len() + 4 - f.len() % 4, 0);
        assert!(parse(&f).is_err());
    }

    #[test]
    fn missing_field_is_named() {
        let mut f = b"Gwyddion Simple Field 1.0\nXRes = 1\nYRes = 1\nXReal = 1\n".to_vec();
        f.resize(f.len() + 4 - f.len() % 4, 0);
        f.extend_from_slice(&[0; 4]);
        let e = parse(&f).unwrap_err();
        assert_eq!(e.at, super::super::error::Location::Field("YReal".into()));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        let mut buf = Vec::new();
        write(&mut buf, &channel(5, 4)).unwrap();
        crate::afm::bin::fuzz(&buf, parse, true);
    }
}

//! ISO 25178-71 / Surfstand SDF (`.sdf`), text (`aISO-1.0`) and binary (`bISO-1.0`).
//!
//! Text: `Key = value` lines (`NumPoints`, `NumProfiles`, `Xscale`, `Yscale`, `Zscale` in
//! metres, `DataType`, `Compression`), a `*` line, the `NumPoints × NumProfiles` values
//! (profile after profile, x fastest), another `*`, optional trailer, `*`. Binary: an 81-byte
//! little-endian header (`bISO-1.0`, `ManufacID` 10 bytes, two 12-byte dates, `NumPoints`
//! u16, `NumProfiles` u16, `Xscale`, `Yscale`, `Zscale`, `Zresolution` f64, `Compression`,
//! `DataType`, `CheckType` u8) and the values of `DataType` (0 u8, 1 u16, 2 u32, 3 f32, 4 i8,
//! 5 i16, 6 i32, 7 f64, as Gwyddion numbers them). Heights are `value · Zscale` in metres,
//! the spacings `Xscale` and `Yscale`; profile 0 is row 0. Compressed files (`Compression` ≠ 0)
//! are refused by name. Non-finite values (a float NaN) are missing points.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;

/// Whether `bytes` start with the SDF magic of either variant.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(b"aISO-1.0") || bytes.starts_with(b"bISO-1.0")
}

struct Header {
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    dz: f64,
}

fn channel(h: Header, data: Vec<f64>) -> Vec<Channel> {
    vec![Channel {
        name: "Default".into(),
        unit: "m".into(),
        nx: h.nx,
        ny: h.ny,
        size_x: h.dx * h.nx as f64,
        size_y: h.dy * h.ny as f64,
        xy_unit: "m".into(),
        data: data.into_iter().map(|v| v * h.dz).collect(),
    }]
}

fn check_scales(h: &Header) -> Result<(), Malformed> {
    for (name, v) in [("Xscale", h.dx), ("Yscale", h.dy), ("Zscale", h.dz)] {
        if !(v.is_finite() && v != 0.0) || (name != "Zscale" && v < 0.0) {
            return Err(Malformed::field(name, format!("{v} is not a usable scale")));
        }
    }
    Ok(())
}

fn num_for(code: u32, field_at: Malformed) -> Result<Num, Malformed> {
    Ok(match code {
        0 => Num::U8,
        1 => Num::U16,
        2 => Num::U32,
        3 => Num::F32,
        4 => Num::I8,
        5 => Num::I16,
        6 => Num::I32,
        7 => Num::F64,
        _ => return Err(field_at),
    })
}

/// Parses an SDF file of either variant.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if bytes.starts_with(b"bISO-1.0") {
        return parse_binary(bytes);
    }
    if !bytes.starts_with(b"aISO-1.0") {
        return Err(Malformed::at_offset(0, "no `aISO-1.0` or `bISO-1.0` magic"));
    }
    let text = String::from_utf8_lossy(bytes);
    let mut lines = text.lines().enumerate().skip(1);
    let mut keys: Vec<(String, String, usize)> = Vec::new();
    for (k, raw) in lines.by_ref() {
        let line = raw.trim();
        if line == "*" {
            break;
        }
        if line.is_empty() {
            continue;
        }
        let (key, value) = line
            .split_once('=')
            .ok_or_else(|| Malformed::at_line(k + 1, format!("`{line}` is not `Key = value`")))?;
        keys.push((key.trim().to_string(), value.trim().to_string(), k + 1));
    }
    let get = |key: &str| -> Result<(&str, usize), Malformed> {
        keys.iter()
            .find(|(k, _, _)| k.eq_ignore_ascii_case(key))
            .map(|(_, v, l)| (v.as_str(), *l))
            .ok_or_else(|| Malformed::field(key, "missing before the first `*`"))
    };
    let number = |key: &str| -> Result<f64, Malformed> {
        let (v, line) = get(key)?;
        v.parse::<f64>()
            .map_err(|_| Malformed::at_line(line, format!("`{key} = {v}` is not a number")))
    };
    let count = |key: &str| -> Result<usize, Malformed> {
        let (v, line) = get(key)?;
        v.parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| {
            Malformed::at_line(line, format!("`{key} = {v}` is not a positive integer"))
        })
    };
    let h = Header {
        nx: count("NumPoints")?,
        ny: count("NumProfiles")?,
        dx: number("Xscale")?,
        dy: number("Yscale")?,
        dz: number("Zscale")?,
    };
    check_scales(&h)?;
    if let Ok((c, line)) = get("Compression")
        && c != "0"
    {
        return Err(Malformed::at_line(
            line,
            format!("compression {c} is not supported"),
        ));
    }
    let n =
        h.nx.checked_mul(h.ny)
            .ok_or_else(|| Malformed::field("NumProfiles", "grid is too large"))?;
    // Each value takes at least two bytes of text: refuse impossible grids before allocating.
    if n > bytes.len() / 2 {
        return Err(Malformed::field(
            "NumPoints",
            format!(
                "{} × {} values cannot fit in {} bytes",
                h.nx,
                h.ny,
                bytes.len()
            ),
        ));
    }
    let mut data = Vec::with_capacity(n);
    let mut closed = false;
    let mut last_line = 0;
    for (k, raw) in lines {
        last_line = k + 1;
        let line = raw.trim();
        if line == "*" {
            closed = true;
            break;
        }
        for w in line.split_whitespace() {
            let v: f64 = w
                .parse()
                .map_err(|_| Malformed::at_line(k + 1, format!("`{w}` is not a number")))?;
            data.push(if v.is_finite() { v } else { f64::NAN });
        }
    }
    if !closed || data.len() != n {
        return Err(Malformed::at_line(
            last_line,
            format!(
                "{} values {}, but NumPoints × NumProfiles is {n}",
                data.len(),
                if closed {
                    "before the closing `*`"
                } else {
                    "and no closing `*`"
                }
            ),
        ));
    }
    Ok(channel(h, data))
}

fn parse_binary(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let b = Bytes::le(bytes);
    let h = Header {
        nx: b.u16(42)? as usize,
        ny: b.u16(44)? as usize,
        dx: b.f64(46)?,
        dy: b.f64(54)?,
        dz: b.f64(62)?,
    };
    if h.nx == 0 || h.ny == 0 {
        return Err(Malformed::at_offset(42, "NumPoints or NumProfiles is 0"));
    }
    check_scales(&h)?;
    let compression = b.u8(78)?;
    if compression != 0 {
        return Err(Malformed::at_offset(
            78,
            format!("compression {compression} is not supported"),
        ));
    }
    let code = b.u8(79)?;
    let num = num_for(
        code as u32,
        Malformed::at_offset(79, format!("data type {code}; 0 to 7 are defined")),
    )?;
    let data = num
        .read_all(b, 81, h.nx * h.ny, "height data")?
        .into_iter()
        .map(|v| if v.is_finite() { v } else { f64::NAN })
        .collect();
    Ok(channel(h, data))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const TEXT: &str = "aISO-1.0\nManufacID = ISOTC213\nNumPoints = 3\nNumProfiles = 2\n\
        Xscale = 2.0E-6\nYscale = 1.0E-6\nZscale = 1.0E-9\nCompression = 0\nDataType = 7\n*\n\
        1 2 3\n4 nan 6\n*\n*\n";

    pub(crate) fn binary() -> Vec<u8> {
        let mut b = b"bISO-1.0".to_vec();
        b.extend_from_slice(&[b' '; 34]);
        b.extend_from_slice(&3u16.to_le_bytes());
        b.extend_from_slice(&2u16.to_le_bytes());
        for v in [2e-6f64, 1e-6, 1e-9, 1e-10] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&[0, 5, 0]);
        assert_eq!(b.len(), 81);
        for v in [1i16, 2, 3, 4, -5, 6] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn text_and_binary_give_metres_with_profiles_as_rows() {
        let t = &parse(TEXT.as_bytes()).unwrap()[0];
        assert_eq!((t.nx, t.ny, t.unit.as_str()), (3, 2, "m"));
        assert!((t.size_x - 6e-6).abs() < 1e-18 && (t.size_y - 2e-6).abs() < 1e-18);
        assert!((t.at(0, 1) - 4e-9).abs() < 1e-20 && t.at(1, 1).is_nan());
        assert_eq!(t.stats().non_finite, 1);
        let b = &parse(&binary()).unwrap()[0];
        assert!((b.at(1, 1) + 5e-9).abs() < 1e-20);
        assert_eq!((b.nx, b.ny), (3, 2));
    }

    #[test]
    fn a_short_value_list_names_its_line() {
        let e = parse(TEXT.replace("4 nan 6", "4 5").as_bytes()).unwrap_err();
        assert!(e.what.contains("5 values before the closing"), "{}", e.what);
        assert_eq!(e.at, crate::afm::Location::Line(13));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(TEXT.as_bytes(), parse, false);
        crate::afm::bin::fuzz(&binary(), parse, true);
    }
}

//! NumPy arrays (`.npy`, format versions 1–3): the magic `\x93NUMPY`, a version, a header length
//! (`u16` in version 1, `u32` after), a Python-literal header
//! `{'descr': '<f8', 'fortran_order': False, 'shape': (NX, NY), }`, then the values.
//!
//! A 2D array of integers or floats of either byte order is one channel. Following
//! SurfaceTopography (the reader whose exports these files usually are), the first axis is x:
//! `a[i, j]` is the point `i` along x, `j` along y. The file carries no physical size or unit:
//! the channel has one unit of length per pixel in an empty lateral unit and an empty value
//! unit, so `inspect` shows it while `predict`, which needs lengths, refuses it and says why.
//! A 1D array is one line (`ny = 1`).

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;

const MAGIC: &[u8] = b"\x93NUMPY";

/// Whether `bytes` start with the NumPy magic.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
}

/// The value of `'key':` in the header dict, up to the next top-level comma or brace.
fn entry<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    if rest.starts_with('(') {
        return rest.find(')').map(|e| &rest[..=e]);
    }
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Some(rest[..end].trim())
}

/// Parses a 1D or 2D array.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let b = Bytes::le(bytes);
    if !detect(bytes) {
        return Err(Malformed::at_offset(0, "no `\\x93NUMPY` magic"));
    }
    let major = b.u8(6)?;
    let (len, start) = match major {
        1 => (b.u16(8)? as usize, 10),
        2 | 3 => (b.u32(8)? as usize, 12),
        v => {
            return Err(Malformed::at_offset(
                6,
                format!("format version {v}; versions 1 to 3 are defined"),
            ));
        }
    };
    let header = b.slice(start, len, "array header")?;
    let header = String::from_utf8_lossy(header);
    let field = |key: &str| {
        entry(&header, key).ok_or_else(|| {
            Malformed::field(key, format!("missing in the header `{}`", header.trim()))
        })
    };
    let descr = field("descr")?.trim_matches(|c| c == '\'' || c == '"');
    let (big_endian, code) = match descr.as_bytes().first() {
        Some(b'<' | b'|' | b'=') => (false, &descr[1..]),
        Some(b'>') => (true, &descr[1..]),
        _ => (false, descr),
    };
    let num = match code {
        "f8" => Num::F64,
        "f4" => Num::F32,
        "i1" => Num::I8,
        "u1" => Num::U8,
        "i2" => Num::I16,
        "u2" => Num::U16,
        "i4" => Num::I32,
        "u4" => Num::U32,
        other => {
            return Err(Malformed::field(
                "descr",
                format!("element type `{other}`; readable are f8 f4 i1 u1 i2 u2 i4 u4"),
            ));
        }
    };
    let fortran = match field("fortran_order")? {
        "False" => false,
        "True" => true,
        other => {
            return Err(Malformed::field(
                "fortran_order",
                format!("`{other}` is not True/False"),
            ));
        }
    };
    let shape: Vec<usize> = field("shape")?
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().ok().filter(|&n| n > 0))
        .collect::<Option<_>>()
        .ok_or_else(|| Malformed::field("shape", "is not a tuple of positive integers"))?;
    let (nx, ny) = match shape[..] {
        [n] => (n, 1),
        [a, c] => (a, c),
        _ => {
            return Err(Malformed::field(
                "shape",
                format!(
                    "{} dimensions; only 1D and 2D arrays are images",
                    shape.len()
                ),
            ));
        }
    };
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| Malformed::field("shape", "is too large"))?;
    let data = Bytes {
        data: bytes,
        big_endian,
    };
    let values = num.read_all(data, start + len, n, "array data")?;
    // C order stores a[i, j] at i·ny + j; our grid wants x fastest, i.e. j·nx + i.
    let grid: Vec<f64> = if fortran || ny == 1 {
        values
    } else {
        let mut g = vec![0.0; n];
        for i in 0..nx {
            for j in 0..ny {
                g[j * nx + i] = values[i * ny + j];
            }
        }
        g
    };
    Ok(vec![Channel {
        name: "Default".into(),
        unit: String::new(),
        nx,
        ny,
        size_x: nx as f64,
        size_y: ny as f64,
        xy_unit: String::new(),
        data: grid,
    }])
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn file(descr: &str, shape: &str, fortran: bool, data: &[u8]) -> Vec<u8> {
        let mut h = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
            if fortran { "True" } else { "False" }
        );
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn first_axis_is_x_in_either_order() {
        // a = [[0, 1, 2], [3, 4, 5]]: shape (2, 3), so nx = 2, ny = 3 and a[i, j] at (i, j).
        let c_order: Vec<u8> = (0..6i16).flat_map(|v| v.to_le_bytes()).collect();
        let c = &parse(&file("<i2", "(2, 3)", false, &c_order)).unwrap()[0];
        assert_eq!((c.nx, c.ny), (2, 3));
        assert_eq!((c.at(1, 0), c.at(0, 2), c.at(1, 2)), (3.0, 2.0, 5.0));
        // The same array in Fortran order: a[i, j] at i + 2·j.
        let f_order: Vec<u8> = [0i16, 3, 1, 4, 2, 5]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let f = &parse(&file("<i2", "(2, 3)", true, &f_order)).unwrap()[0];
        assert_eq!(f.data, c.data);
        let be: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let l = &parse(&file(">f8", "(2,)", false, &be)).unwrap()[0];
        assert_eq!((l.nx, l.ny, l.data.clone()), (2, 1, vec![1.5, -2.0]));
        assert!(!l.is_height());
    }

    #[test]
    fn objects_and_3d_arrays_are_refused_by_field() {
        let e = parse(&file("|O", "(2, 2)", false, &[0; 32])).unwrap_err();
        assert!(e.what.contains("element type `O`"), "{}", e.what);
        let e = parse(&file("<f8", "(1, 2, 2)", false, &[0; 32])).unwrap_err();
        assert!(e.what.contains("3 dimensions"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        let data: Vec<u8> = (0..12).flat_map(|v| (v as f64).to_le_bytes()).collect();
        crate::afm::bin::fuzz(&file("<f8", "(4, 3)", false, &data), parse, true);
    }
}

//! Wyko / Bruker Vision OPD (`.opd`, white-light interferometers): a two-byte prelude, then a
//! directory of 24-byte block headers (name 16 bytes, type i16, length i32, attribute u16;
//! little-endian), the first one the `Directory` itself whose length covers all headers. The
//! blocks' payloads follow in directory order, each exactly its declared length.
//!
//! Type 3 blocks named `RAW DATA`, `RAW_DATA`, `OPD`, `Raw` or `SAMPLE_DATA` are height rasters:
//! `nx`, `ny`, bytes per value (u16 each; 1 u8, 2 i16, 4 f32), then the values with x as the
//! slow index (`a[i][j]` at `i·ny + j`); y is flipped, as Gwyddion and SurfaceTopography do.
//! Other blocks are metadata: text (5), short (6), float (7), double (8), long (12). A height is
//! `value · Wavelength / Mult` in nm, given here in mm (`· 1e-6`, the unit of `Pixel_size`), and
//! the physical size `nx · Pixel_size` by `ny · Pixel_size · Aspect`. Points at or above 32766
//! (i16) or 1e38 (f32), or non-finite, were not measured and become NaN.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};
use super::scan::Channel;
use std::collections::HashMap;

const BLOCK: usize = 24;
const HEIGHT_ARRAYS: [&str; 5] = ["RAW DATA", "RAW_DATA", "OPD", "Raw", "SAMPLE_DATA"];

/// Whether `bytes` hold the `Directory` block name after the two-byte prelude.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.get(2..11) == Some(b"Directory")
}

struct Block {
    name: String,
    kind: i16,
    start: usize,
    len: usize,
}

/// Parses every height raster.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(2, "no `Directory` block"));
    }
    let b = Bytes::le(bytes);
    let header = |at: usize| -> Result<(String, i16, i32), Malformed> {
        let raw = b.slice(at, 16, "block name")?;
        let end = raw.iter().position(|&c| c == 0).unwrap_or(16);
        let name: String = raw[..end].iter().map(|&c| c as char).collect();
        Ok((name.trim().to_string(), b.i16(at + 16)?, b.i32(at + 18)?))
    };
    let (_, _, dir_len) = header(2)?;
    let dir_len = usize::try_from(dir_len)
        .ok()
        .filter(|&l| l >= BLOCK && l % BLOCK == 0)
        .ok_or_else(|| {
            Malformed::at_offset(
                18,
                format!("directory length {dir_len} is not a multiple of {BLOCK}"),
            )
        })?;
    b.slice(2, dir_len, "directory")?;
    let mut blocks = Vec::new();
    let mut at = 2 + dir_len;
    for k in 1..dir_len / BLOCK {
        let (name, kind, len) = header(2 + k * BLOCK)?;
        let len = usize::try_from(len).unwrap_or(0);
        if len == 0 {
            continue;
        }
        blocks.push(Block {
            name,
            kind,
            start: at,
            len,
        });
        at = at
            .checked_add(len)
            .ok_or_else(|| Malformed::at_offset(2 + k * BLOCK, "block too long"))?;
    }
    // Metadata values by block name.
    let mut meta: HashMap<String, f64> = HashMap::new();
    for bl in &blocks {
        let v = match (bl.kind, bl.len) {
            (6, 2) | (7, 2) => b.i16(bl.start).map(f64::from),
            (6, 4) | (12, 4..) => b.i32(bl.start).map(f64::from),
            (7, 4..) => b.u32(bl.start).map(|u| f32::from_bits(u) as f64),
            (8, 8..) => b.f64(bl.start),
            _ => continue,
        };
        // A metadata block past the end is reported where the file is cut.
        meta.insert(bl.name.clone(), v?);
    }
    let field = |name: &str| -> Result<f64, Malformed> {
        meta.get(name)
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .ok_or_else(|| {
                Malformed::new(
                    Location::Member(format!("block `{name}`")),
                    "missing or not positive",
                )
            })
    };
    let wavelength = field("Wavelength")?;
    let mult = field("Mult").unwrap_or(1.0);
    let aspect = field("Aspect").unwrap_or(1.0);
    let pixel = field("Pixel_size")?;
    let scale = wavelength / mult * 1e-6;
    let mut channels = Vec::new();
    for bl in blocks
        .iter()
        .filter(|bl| bl.kind == 3 && HEIGHT_ARRAYS.contains(&bl.name.as_str()))
    {
        let where_ =
            |what: String| Malformed::new(Location::Member(format!("block `{}`", bl.name)), what);
        let nx = b.u16(bl.start)? as usize;
        let ny = b.u16(bl.start + 2)? as usize;
        let size = b.u16(bl.start + 4)? as usize;
        if nx == 0 || ny == 0 {
            return Err(where_(format!("{nx} × {ny} raster")));
        }
        let (num, invalid) = match size {
            1 => (Num::U8, f64::INFINITY),
            2 => (Num::I16, 32766.0),
            4 => (Num::F32, 1e38),
            s => {
                return Err(where_(format!(
                    "{s} bytes per value; 1, 2 and 4 are defined"
                )));
            }
        };
        let n = nx * ny;
        if 6 + n * size > bl.len {
            return Err(where_(format!(
                "{nx} × {ny} values of {size} bytes exceed the block's {} bytes",
                bl.len
            )));
        }
        let raw = num.read_all(b, bl.start + 6, n, &format!("block `{}`", bl.name))?;
        let mut data = vec![f64::NAN; n];
        for i in 0..nx {
            for j in 0..ny {
                let v = raw[i * ny + j];
                // Flip y: stored j = 0 is the bottom line.
                data[(ny - 1 - j) * nx + i] = if v.is_finite() && v < invalid {
                    v * scale
                } else {
                    f64::NAN
                };
            }
        }
        channels.push(Channel {
            name: bl.name.clone(),
            unit: "mm".into(),
            nx,
            ny,
            size_x: nx as f64 * pixel,
            size_y: ny as f64 * pixel * aspect,
            xy_unit: "mm".into(),
            data,
        });
    }
    if channels.is_empty() {
        return Err(Malformed::new(
            Location::Member("Directory".into()),
            format!("no height raster (one of {})", HEIGHT_ARRAYS.join(", ")),
        ));
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn header(name: &str, kind: i16, len: i32) -> Vec<u8> {
        let mut v = name.as_bytes().to_vec();
        v.resize(16, 0);
        v.extend_from_slice(&kind.to_le_bytes());
        v.extend_from_slice(&len.to_le_bytes());
        v.extend_from_slice(&0u16.to_le_bytes());
        v
    }

    /// A 3 × 2 i16 raster (x slow) with one unmeasured point, 632.8 nm light, Mult 2.
    pub(crate) fn file() -> Vec<u8> {
        let mut raster = Vec::new();
        for v in [3u16, 2, 2] {
            raster.extend_from_slice(&v.to_le_bytes());
        }
        for v in [1i16, 2, 3, 4, 32767, 6] {
            raster.extend_from_slice(&v.to_le_bytes());
        }
        let blocks: Vec<(&str, i16, Vec<u8>)> = vec![
            ("RAW DATA", 3, raster),
            ("Wavelength", 7, 632.8f32.to_le_bytes().to_vec()),
            ("Mult", 6, 2i16.to_le_bytes().to_vec()),
            ("Pixel_size", 7, 0.001f32.to_le_bytes().to_vec()),
            ("Title", 5, b"demo".to_vec()),
        ];
        let mut b = vec![0u8, 0];
        b.extend(header("Directory", 0, (BLOCK * (blocks.len() + 1)) as i32));
        for (n, k, p) in &blocks {
            b.extend(header(n, *k, p.len() as i32));
        }
        for (_, _, p) in blocks {
            b.extend(p);
        }
        b
    }

    #[test]
    fn rasters_are_x_slow_flipped_and_scaled_by_the_wavelength() {
        let c = &parse(&file()).unwrap()[0];
        assert_eq!(
            (c.name.as_str(), c.nx, c.ny, c.unit.as_str()),
            ("RAW DATA", 3, 2, "mm")
        );
        assert!((c.size_x - 0.003).abs() < 1e-9 && (c.size_y - 0.002).abs() < 1e-9);
        let q = 632.8f32 as f64 / 2.0 * 1e-6;
        // a[i][j] = 1 + 2i + j; j = 1 is the top line after the flip; a[2][0] is not measured.
        assert!((c.at(0, 0) - 2.0 * q).abs() < 1e-15);
        assert!((c.at(1, 1) - 3.0 * q).abs() < 1e-15);
        assert!(c.at(2, 1).is_nan());
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, false);
    }
}

//! Digital Surf (`.sur`, MountainsMap and the profilometers that export through it): one or
//! more objects, each a 512-byte header (magic `DIGITAL SURF`, little-endian; `format` 257
//! means big-endian) followed by its comment, private zone and points.
//!
//! Header fields used (byte offsets): 12 `format` u16, 14 `nb_objects` u16, 18 `type` u16
//! (1 profile, 2 surface), 86 `special_points` u16, 98 `itemsize` u16 (16 or 32 bits),
//! 100 `zmin` i32, 108/112 `nx`/`ny` i32, 116 `nb_points` u32, 120/124 spacings `dx`/`dy`
//! f32, 128 the height per count f32, 164 the data name, 180/196/212 the units of the
//! spacings and of the heights (16 bytes each), 334/336 comment and private sizes.
//! A height is `count · scale` in the height unit; the header's z offset (474) is a display
//! offset and is not added, as SurfaceTopography does not add it. With `special_points` set,
//! counts below `zmin` are the instrument's "not measured" code (`zmin − 2` in practice) and
//! become NaN. Rows are stored in file order, x fastest. A profile (`ny = 1`) is one line.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;
use super::units;

const HEADER: usize = 512;

/// Whether `bytes` start with the Digital Surf magic.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(b"DIGITAL SURF")
}

/// Parses every object of the file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(0, "no `DIGITAL SURF` magic"));
    }
    let first = Bytes::le(bytes);
    let objects = first.u16(14)?.max(1) as usize;
    let mut at = 0;
    let mut channels = Vec::with_capacity(objects.min(64));
    for k in 0..objects {
        let b = Bytes {
            data: bytes,
            big_endian: Bytes::le(bytes).u16(at + 12)? == 257,
        };
        let magic = b.slice(at, 12, "object header")?;
        if magic != b"DIGITAL SURF" {
            return Err(Malformed::at_offset(
                at,
                format!("object {k} does not start with `DIGITAL SURF`"),
            ));
        }
        let bits = b.u16(at + 98)?;
        let num = match bits {
            16 => Num::I16,
            32 => Num::I32,
            _ => {
                return Err(Malformed::at_offset(
                    at + 98,
                    format!("{bits} bits per point; 16 and 32 are defined"),
                ));
            }
        };
        let zmin = b.i32(at + 100)? as f64;
        let dims = |o: usize, what: &str| -> Result<usize, Malformed> {
            let v = b.i32(at + o)?;
            usize::try_from(v).ok().filter(|&n| n > 0).ok_or_else(|| {
                Malformed::at_offset(at + o, format!("{what} {v} is not a positive count"))
            })
        };
        let (nx, ny) = (dims(108, "points per line")?, dims(112, "number of lines")?);
        let n = nx
            .checked_mul(ny)
            .ok_or_else(|| Malformed::at_offset(at + 108, "grid is too large"))?;
        let declared = b.u32(at + 116)? as usize;
        if declared != n {
            return Err(Malformed::at_offset(
                at + 116,
                format!("{declared} points declared for a {nx} × {ny} grid"),
            ));
        }
        let f32_at =
            |o: usize| -> Result<f64, Malformed> { Ok(f32::from_bits(b.u32(at + o)?) as f64) };
        let (dx, dy, scale) = (f32_at(120)?, f32_at(124)?, f32_at(128)?);
        for (o, v, what) in [(120, dx, "x spacing"), (124, dy, "y spacing")] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Malformed::at_offset(
                    at + o,
                    format!("{what} {v} is not positive"),
                ));
            }
        }
        if !(scale.is_finite() && scale != 0.0) {
            return Err(Malformed::at_offset(
                at + 128,
                format!("height per count {scale} is not usable"),
            ));
        }
        // Names and units are Latin-1 (`\xb5m`), NUL- or blank-padded.
        let text = |o: usize, what: &str| -> Result<String, Malformed> {
            let s = b.slice(at + o, 16, what)?;
            let end = s.iter().position(|&c| c == 0).unwrap_or(s.len());
            Ok(s[..end]
                .iter()
                .map(|&c| c as char)
                .collect::<String>()
                .trim()
                .to_string())
        };
        let name = text(164, "data name")?;
        let x_unit = text(180, "x spacing unit")?;
        let y_unit = text(196, "y spacing unit")?;
        let z_unit = text(212, "height unit")?;
        let special = b.u16(at + 86)? != 0;
        let comment = b.u16(at + 334)? as usize;
        let private = b.u16(at + 336)? as usize;
        let start = at + HEADER + comment + private;
        let raw = num.read_all(b, start, n, &format!("points of object {k}"))?;
        let data = raw
            .into_iter()
            .map(|c| {
                if special && c < zmin {
                    f64::NAN
                } else {
                    c * scale
                }
            })
            .collect();
        // The y spacing may be given in its own unit; sizes share the x unit.
        let size_y = dy * ny as f64 * units::length_factor(&y_unit, &x_unit).unwrap_or(1.0);
        channels.push(Channel {
            name: if name.is_empty() {
                "Default".into()
            } else {
                name
            },
            unit: units::canonical(&z_unit),
            nx,
            ny,
            size_x: dx * nx as f64,
            size_y,
            xy_unit: units::canonical(&x_unit),
            data,
        });
        at = start + n * num.size();
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One 3 × 2 surface, 32-bit, 2 µm × 1 µm spacing, 10 nm per count, one point not measured.
    pub(crate) fn file() -> Vec<u8> {
        let mut h = vec![0u8; HEADER];
        h[..12].copy_from_slice(b"DIGITAL SURF");
        let put = |h: &mut Vec<u8>, o: usize, v: &[u8]| h[o..o + v.len()].copy_from_slice(v);
        put(&mut h, 14, &1u16.to_le_bytes());
        put(&mut h, 18, &2u16.to_le_bytes());
        put(&mut h, 86, &1u16.to_le_bytes());
        put(&mut h, 98, &32u16.to_le_bytes());
        put(&mut h, 100, &(-10i32).to_le_bytes());
        put(&mut h, 104, &100i32.to_le_bytes());
        put(&mut h, 108, &3i32.to_le_bytes());
        put(&mut h, 112, &2i32.to_le_bytes());
        put(&mut h, 116, &6u32.to_le_bytes());
        put(&mut h, 120, &2.0f32.to_le_bytes());
        put(&mut h, 124, &1.0f32.to_le_bytes());
        put(&mut h, 128, &10.0f32.to_le_bytes());
        put(&mut h, 164, b"Height");
        put(&mut h, 180, b"\xb5m");
        put(&mut h, 196, b"\xb5m");
        put(&mut h, 212, b"nm");
        for v in [1i32, 2, 3, -12, 5, 100] {
            h.extend_from_slice(&v.to_le_bytes());
        }
        h
    }

    #[test]
    fn scales_counts_and_marks_unmeasured_points() {
        let c = &parse(&file()).unwrap()[0];
        assert_eq!(
            (c.name.as_str(), c.unit.as_str(), c.nx, c.ny),
            ("Height", "nm", 3, 2)
        );
        assert_eq!((c.size_x, c.size_y), (6.0, 2.0));
        assert!(units::um_per(&c.xy_unit).is_some(), "{}", c.xy_unit);
        assert_eq!(c.at(2, 1), 1000.0);
        assert!(c.at(0, 1).is_nan());
        assert_eq!(c.stats().non_finite, 1);
    }

    #[test]
    fn a_point_count_that_disagrees_with_the_grid_is_located() {
        let mut f = file();
        f[116] = 7;
        let e = parse(&f).unwrap_err();
        assert_eq!(e.at, crate::afm::Location::Offset(116));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}

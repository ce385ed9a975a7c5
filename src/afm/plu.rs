//! Sensofar PLu (`.plu`, `.apx`; PLu neox, S neox confocal/interferometric profilers): a
//! fixed little-endian header, then layers of f32 heights in micrometres.
//!
//! Header (byte offsets): 0 date (128 bytes), 128 time, 132 comment (256); calibration at 388:
//! rows `ny` u32, columns `nx` u32, …, 404/408 µm per pixel along x/y f32; measurement
//! configuration at 428: `type` u32 (1 profile, 3 topography), algorithm, method, objective,
//! area type; 40 bytes of scan settings at 448; at 488 restore, `num_layers`, version, …
//! (12 bytes). From 500 each layer is `ny` u32, `nx` u32, `ny × nx` f32 (rows of x, in file
//! order) and its min and max f32. The value 1000001 marks a point the instrument could not
//! measure; it becomes NaN. Layers are named `Topography` (the first) and `Layer N`.
//! What may follow the layers (an RGB image in some versions) is not read.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;

const UNDEFINED: f64 = 1_000_001.0;
const LAYERS_AT: usize = 500;

/// Whether `bytes` look like a PLu file: a printable date field, a known measurement type,
/// and a first layer whose grid repeats the calibration's.
pub fn detect(bytes: &[u8]) -> bool {
    let b = Bytes::le(bytes);
    let (Ok(ny), Ok(nx), Ok(kind), Ok(ly), Ok(lx)) = (
        b.u32(388),
        b.u32(392),
        b.u32(428),
        b.u32(LAYERS_AT),
        b.u32(LAYERS_AT + 4),
    ) else {
        return false;
    };
    let date_ok = bytes[..128]
        .iter()
        .take_while(|&&c| c != 0)
        .all(|&c| (0x20..0x7f).contains(&c));
    date_ok && matches!(kind, 1 | 3) && nx > 0 && ny > 0 && (ly, lx) == (ny, nx)
}

/// Parses every layer.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let b = Bytes::le(bytes);
    let kind = b.u32(428)?;
    if !matches!(kind, 1 | 3) {
        return Err(Malformed::at_offset(
            428,
            format!("measurement type {kind}; 1 (profile) and 3 (topography) are read"),
        ));
    }
    let px = |o: usize, what: &str| -> Result<f64, Malformed> {
        let v = f32::from_bits(b.u32(o)?) as f64;
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(Malformed::at_offset(
                o,
                format!("{what} {v} is not positive"),
            ))
        }
    };
    let (dx, dy) = (
        px(404, "µm per pixel along x")?,
        px(408, "µm per pixel along y")?,
    );
    let layers = b.u8(489)? as usize;
    if layers == 0 {
        return Err(Malformed::at_offset(489, "the file declares no layer"));
    }
    let mut at = LAYERS_AT;
    let mut channels = Vec::with_capacity(layers);
    for k in 0..layers {
        let ny = b.u32(at)? as usize;
        let nx = b.u32(at + 4)? as usize;
        if nx == 0 || ny == 0 {
            return Err(Malformed::at_offset(
                at,
                format!("layer {k} has a {nx} × {ny} grid"),
            ));
        }
        let n = nx
            .checked_mul(ny)
            .ok_or_else(|| Malformed::at_offset(at, "grid is too large"))?;
        let raw = Num::F32.read_all(b, at + 8, n, &format!("layer {k}"))?;
        let data = raw
            .into_iter()
            .map(|v| {
                if v == UNDEFINED || !v.is_finite() {
                    f64::NAN
                } else {
                    v
                }
            })
            .collect();
        channels.push(Channel {
            name: if k == 0 {
                "Topography".into()
            } else {
                format!("Layer {k}")
            },
            unit: "\u{b5}m".into(),
            nx,
            ny,
            size_x: dx * nx as f64,
            size_y: dy * ny as f64,
            xy_unit: "\u{b5}m".into(),
            data,
        });
        // Skip the layer's min and max.
        at = at + 8 + 4 * n + 8;
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn file() -> Vec<u8> {
        let mut b = vec![0u8; LAYERS_AT];
        b[..10].copy_from_slice(b"2024-01-02");
        let put = |b: &mut Vec<u8>, o: usize, v: &[u8]| b[o..o + v.len()].copy_from_slice(v);
        put(&mut b, 388, &2u32.to_le_bytes());
        put(&mut b, 392, &3u32.to_le_bytes());
        put(&mut b, 404, &0.5f32.to_le_bytes());
        put(&mut b, 408, &0.25f32.to_le_bytes());
        put(&mut b, 428, &3u32.to_le_bytes());
        b[489] = 1;
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&3u32.to_le_bytes());
        for v in [1.0f32, 2.0, 3.0, 1_000_001.0, -5.0, 6.0, -5.0, 6.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn reads_heights_in_micrometres_and_masks_undefined_points() {
        let f = file();
        assert!(detect(&f));
        let c = &parse(&f).unwrap()[0];
        assert_eq!(
            (c.name.as_str(), c.nx, c.ny, c.size_x, c.size_y),
            ("Topography", 3, 2, 1.5, 0.5)
        );
        assert_eq!((c.at(2, 0), c.at(1, 1)), (3.0, -5.0));
        assert!(c.at(0, 1).is_nan());
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, false);
    }
}

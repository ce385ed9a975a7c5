//! 2D height maps from scans: [`heightfield`] turns one [`Channel`] into a
//! [`Heightfield`](crate::physics::Heightfield) in micrometres for the 2D Kirchhoff route, and
//! [`channel`] goes back (to write synthetic maps with the format writers).
//!
//! Grid and units follow the channel (`data[j * nx + i]`, `i` along x; spacings
//! `size_x / nx`, `size_y / ny` in `xy_unit`; values in `unit`). Readers store points an
//! instrument could not measure as NaN; here they become the heightfield's missing points
//! (masked, never passed on as NaN), which the 2D route counts and keeps out of every window.

use super::error::AfmError;
use super::scan::Channel;
use super::units;
use crate::physics::Heightfield;

/// The channel's heights as a heightfield in um labelled `label`; errors if the height or
/// lateral unit is not a length, or the grid is unusable (under 2 × 2, all points missing).
pub fn heightfield(channel: &Channel, label: impl Into<String>) -> Result<Heightfield, AfmError> {
    let z = channel.heights_um()?;
    let dx = channel.dx_um()?;
    let f = units::um_per(&channel.xy_unit).ok_or_else(|| AfmError::LateralNotALength {
        channel: channel.name.clone(),
        unit: channel.xy_unit.clone(),
    })?;
    let dy = channel.size_y * f / channel.ny as f64;
    Ok(Heightfield::new(label, channel.nx, channel.ny, dx, dy, z)?)
}

/// A channel named `name` holding the heightfield in um (missing points as NaN).
pub fn channel(field: &Heightfield, name: &str) -> Channel {
    let mut data = field.z().to_vec();
    if field.missing_count() > 0 {
        for j in 0..field.ny() {
            for i in 0..field.nx() {
                if field.is_missing(i, j) {
                    data[j * field.nx() + i] = f64::NAN;
                }
            }
        }
    }
    Channel {
        name: name.to_string(),
        unit: "um".into(),
        nx: field.nx(),
        ny: field.ny(),
        size_x: field.size_x(),
        size_y: field.size_y(),
        xy_unit: "um".into(),
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_points_become_masked_and_units_convert() {
        let c = Channel {
            name: "Height".into(),
            unit: "nm".into(),
            nx: 4,
            ny: 3,
            size_x: 0.002,
            size_y: 0.003,
            xy_unit: "mm".into(),
            data: vec![
                1.0,
                2.0,
                f64::NAN,
                4.0,
                5.0,
                6.0,
                7.0,
                8.0,
                9.0,
                10.0,
                11.0,
                12.0,
            ],
        };
        let h = heightfield(&c, "x.gsf").unwrap();
        assert_eq!((h.nx(), h.ny()), (4, 3));
        assert!((h.dx() - 0.5).abs() < 1e-15 && (h.dy() - 1.0).abs() < 1e-12);
        assert_eq!(h.missing_count(), 1);
        assert_eq!(h.at(2, 0), None);
        assert!((h.at(3, 2).unwrap() - 0.012).abs() < 1e-15);
        let back = channel(&h, "Height");
        assert!(back.data[2].is_nan() && (back.data[11] - 0.012).abs() < 1e-15);
        assert!((back.size_x - 2.0).abs() < 1e-12 && (back.size_y - 3.0).abs() < 1e-12);
        let volts = Channel {
            unit: "V".into(),
            ..c.clone()
        };
        assert!(matches!(
            heightfield(&volts, "v"),
            Err(AfmError::NotALength { .. })
        ));
        let holes = Channel {
            data: vec![f64::NAN; 12],
            ..c
        };
        assert!(heightfield(&holes, "h").is_err());
    }
}

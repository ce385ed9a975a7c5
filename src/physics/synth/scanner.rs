//! An AFM simulator: turns a 2D surface into the scan lines an AFM would return (thesis §5.3,
//! PHYSICS.md §3), for the end-to-end validation and for tests.
//!
//! [`AfmSimulator`] describes the instrument and the scan; [`AfmSimulator::batch`] takes
//! `scans` scans of one map without remounting the head and returns a [`SimulatedBatch`]:
//!
//! - *Placement*: the scan footprints lie on a regular grid of positions spread over the map
//!   (they may overlap if the map is too small for them to be apart). Scan lines run along the
//!   map's x axis (sample azimuth 0) or y axis (azimuth 90°); samples are map points `step`
//!   apart, lines `line_step` apart, so no interpolation enters.
//! - *Tip*: a paraboloid tip of radius R (`tip_radius`) touches the surface where it first
//!   meets it: the reading at p is `max_q [z(q) − |q − p|²/(2R)]` over the map points q (morphological
//!   dilation, the lateral resolution limit of a real tip). R = 0 is an ideal tip.
//! - *Drift*: every line carries an offset; offsets follow a random walk from line to line
//!   (steps N(0, drift²)), starting from an N(0, 1 um²) engagement height per scan.
//! - *Head tilt*: one plane gradient per batch, `tilt = (along the lines, across the lines)`
//!   in the scan's own frame, added to every scan of the batch.
//! - *Noise*: independent N(0, noise²) per sample.
//!
//! Missing map points under a footprint (or within reach of the tip) are refused, as an AFM
//! cannot invent them. Lengths in um.

use super::SynthError;
use crate::physics::Heightfield;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Instrument and scan settings (see the module docs). Lengths in um.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AfmSimulator {
    /// Samples per scan line.
    pub points: usize,
    /// Lines per scan.
    pub lines: usize,
    /// Map points between samples along a line (≥ 1).
    pub step: usize,
    /// Map points between lines (≥ 1).
    pub line_step: usize,
    /// Scan lines along the map's y axis (sample azimuth 90°) instead of x (0°).
    pub along_y: bool,
    /// Tip radius R, um (0: ideal tip).
    pub tip_radius: f64,
    /// RMS noise per sample, um.
    pub noise: f64,
    /// RMS step of the line-offset random walk, um.
    pub drift: f64,
    /// Head tilt gradient of the batch (along the lines, across the lines), um/um.
    pub tilt: [f64; 2],
}

/// One simulated scan: `lines` profiles of `points` samples.
#[derive(Clone, Debug, PartialEq)]
pub struct SimulatedScan {
    /// Map point of the first sample of the first line, `(i, j)`.
    pub origin: [usize; 2],
    /// Sample spacing along the lines, um.
    pub dx: f64,
    /// Distance between lines, um.
    pub line_spacing: f64,
    /// Heights as read, um.
    pub lines: Vec<Vec<f64>>,
}

/// The scans of one batch (one head mount).
#[derive(Clone, Debug, PartialEq)]
pub struct SimulatedBatch {
    pub scans: Vec<SimulatedScan>,
    /// Azimuth of the scan lines on the sample, rad (0 or π/2).
    pub azimuth: f64,
}

impl AfmSimulator {
    fn check(&self) -> Result<(), SynthError> {
        if self.points < 4 {
            return Err(SynthError::bad(
                "points per line",
                "must be at least 4",
                self.points as f64,
            ));
        }
        if self.lines == 0 || self.step == 0 || self.line_step == 0 {
            return Err(SynthError::bad(
                "lines, step and line step",
                "must be at least 1",
                0.0,
            ));
        }
        for (what, v) in [
            ("tip radius", self.tip_radius),
            ("noise", self.noise),
            ("drift", self.drift),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SynthError::bad(what, "must be ≥ 0 um", v));
            }
        }
        if !self.tilt.iter().all(|t| t.is_finite()) {
            return Err(SynthError::bad("tilt", "must be finite", self.tilt[0]));
        }
        Ok(())
    }

    /// Footprint in map points, (along x, along y).
    fn footprint(&self) -> (usize, usize) {
        let along = (self.points - 1) * self.step + 1;
        let across = (self.lines - 1) * self.line_step + 1;
        if self.along_y {
            (across, along)
        } else {
            (along, across)
        }
    }

    /// Takes `scans` scans of `map` in one batch (see the module docs).
    pub fn batch(
        &self,
        map: &Heightfield,
        scans: usize,
        seed: u64,
    ) -> Result<SimulatedBatch, SynthError> {
        self.check()?;
        if scans == 0 {
            return Err(SynthError::bad("scans", "must be at least 1", 0.0));
        }
        let (fx, fy) = self.footprint();
        let (nx, ny) = (map.nx(), map.ny());
        if fx > nx || fy > ny {
            return Err(SynthError::Unusable(format!(
                "{}: a scan covers {fx} × {fy} map points, the map has {nx} × {ny}",
                map.label
            )));
        }
        let tip = Tip::new(map, self.tip_radius);
        let cols = (scans as f64).sqrt().ceil() as usize;
        let rows = scans.div_ceil(cols);
        let spread = |k: usize, n: usize, room: usize| {
            if n == 1 {
                room / 2
            } else {
                (k * room) / (n - 1)
            }
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (dx_line, line_spacing) = if self.along_y {
            (
                self.step as f64 * map.dy(),
                self.line_step as f64 * map.dx(),
            )
        } else {
            (
                self.step as f64 * map.dx(),
                self.line_step as f64 * map.dy(),
            )
        };
        let mut out = Vec::with_capacity(scans);
        for s in 0..scans {
            let origin = [
                spread(s % cols, cols, nx - fx),
                spread(s / cols, rows, ny - fy),
            ];
            let reach = tip.reach;
            let (i0, j0) = (
                origin[0].saturating_sub(reach),
                origin[1].saturating_sub(reach),
            );
            let (i1, j1) = (
                (origin[0] + fx + reach).min(nx),
                (origin[1] + fy + reach).min(ny),
            );
            let missing = map.missing_in(i0, j0, i1 - i0, j1 - j0);
            if missing > 0 {
                return Err(SynthError::Unusable(format!(
                    "{}: scan {s} at map point {origin:?} would cross {missing} missing point(s)",
                    map.label
                )));
            }
            let mut offset: f64 = StandardNormal.sample(&mut rng);
            let mut lines = Vec::with_capacity(self.lines);
            for l in 0..self.lines {
                if l > 0 {
                    let d: f64 = StandardNormal.sample(&mut rng);
                    offset += self.drift * d;
                }
                let line: Vec<f64> = (0..self.points)
                    .map(|p| {
                        let (i, j) = if self.along_y {
                            (origin[0] + l * self.line_step, origin[1] + p * self.step)
                        } else {
                            (origin[0] + p * self.step, origin[1] + l * self.line_step)
                        };
                        let e: f64 = StandardNormal.sample(&mut rng);
                        tip.read(map, i, j)
                            + self.tilt[0] * p as f64 * dx_line
                            + self.tilt[1] * l as f64 * line_spacing
                            + offset
                            + self.noise * e
                    })
                    .collect();
                lines.push(line);
            }
            out.push(SimulatedScan {
                origin,
                dx: dx_line,
                line_spacing,
                lines,
            });
        }
        Ok(SimulatedBatch {
            scans: out,
            azimuth: if self.along_y {
                std::f64::consts::FRAC_PI_2
            } else {
                0.0
            },
        })
    }
}

/// The paraboloid tip: map-point offsets it can touch, in increasing order of the penalty
/// `d²/(2R)`, so the dilation can stop once the penalty exceeds the map's height range.
struct Tip {
    offsets: Vec<(i64, i64, f64)>,
    /// Largest offset in map points along either axis.
    reach: usize,
    z_max: f64,
}

impl Tip {
    fn new(map: &Heightfield, radius: f64) -> Tip {
        let z_max = (0..map.ny())
            .flat_map(|j| (0..map.nx()).filter_map(move |i| map.at(i, j)))
            .fold(f64::NEG_INFINITY, f64::max);
        if radius <= 0.0 {
            return Tip {
                offsets: vec![(0, 0, 0.0)],
                reach: 0,
                z_max,
            };
        }
        let z_min = (0..map.ny())
            .flat_map(|j| (0..map.nx()).filter_map(move |i| map.at(i, j)))
            .fold(f64::INFINITY, f64::min);
        // Beyond √(2R·range) the penalty exceeds any height difference on the map.
        let r_c = (2.0 * radius * (z_max - z_min)).sqrt();
        let (ri, rj) = (
            (r_c / map.dx()).ceil() as i64,
            (r_c / map.dy()).ceil() as i64,
        );
        let mut offsets = Vec::new();
        for dj in -rj..=rj {
            for di in -ri..=ri {
                let d2 = (di as f64 * map.dx()).powi(2) + (dj as f64 * map.dy()).powi(2);
                if d2 <= r_c * r_c {
                    offsets.push((di, dj, d2 / (2.0 * radius)));
                }
            }
        }
        offsets.sort_by(|a, b| a.2.total_cmp(&b.2));
        Tip {
            offsets,
            reach: ri.max(rj) as usize,
            z_max,
        }
    }

    /// The tip's reading over map point `(i, j)` (neighbours outside the map are absent).
    fn read(&self, map: &Heightfield, i: usize, j: usize) -> f64 {
        let mut best = f64::NEG_INFINITY;
        for &(di, dj, penalty) in &self.offsets {
            if self.z_max - penalty <= best {
                break;
            }
            let (ii, jj) = (i as i64 + di, j as i64 + dj);
            if ii < 0 || jj < 0 || ii >= map.nx() as i64 || jj >= map.ny() as i64 {
                continue;
            }
            if let Some(z) = map.at(ii as usize, jj as usize) {
                best = best.max(z - penalty);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp_map() -> Heightfield {
        let (nx, ny) = (64, 48);
        let z = (0..nx * ny)
            .map(|k| 0.01 * (k % nx) as f64 + 0.02 * (k / nx) as f64)
            .collect();
        Heightfield::new("ramp", nx, ny, 0.1, 0.1, z).unwrap()
    }

    fn ideal() -> AfmSimulator {
        AfmSimulator {
            points: 16,
            lines: 4,
            step: 2,
            line_step: 3,
            along_y: false,
            tip_radius: 0.0,
            noise: 0.0,
            drift: 0.0,
            tilt: [0.0, 0.0],
        }
    }

    #[test]
    fn an_ideal_scan_reads_the_map_plus_one_offset_per_scan() {
        let map = ramp_map();
        let b = ideal().batch(&map, 4, 1).unwrap();
        assert_eq!(b.scans.len(), 4);
        for s in &b.scans {
            let [i0, j0] = s.origin;
            let off = s.lines[0][0] - map.at(i0, j0).unwrap();
            for (l, line) in s.lines.iter().enumerate() {
                for (p, v) in line.iter().enumerate() {
                    let want = map.at(i0 + 2 * p, j0 + 3 * l).unwrap() + off;
                    assert!((v - want).abs() < 1e-12);
                }
            }
            assert!((s.dx - 0.2).abs() < 1e-15 && (s.line_spacing - 0.3).abs() < 1e-15);
        }
        // Scans spread over the map.
        assert_ne!(b.scans[0].origin, b.scans[3].origin);
    }

    #[test]
    fn tilt_drift_and_noise_do_what_they_say() {
        let map = ramp_map();
        let sim = AfmSimulator {
            tilt: [0.005, -0.01],
            ..ideal()
        };
        let a = ideal().batch(&map, 1, 3).unwrap();
        let b = sim.batch(&map, 1, 3).unwrap();
        for l in 0..4 {
            for p in 0..16 {
                let d = b.scans[0].lines[l][p] - a.scans[0].lines[l][p];
                let want = 0.005 * p as f64 * 0.2 - 0.01 * l as f64 * 0.3;
                assert!((d - want).abs() < 1e-12);
            }
        }
        // Drift: the difference between lines of one scan is the map's plus a random walk;
        // noise: point-to-point scatter of about the given rms.
        let sim = AfmSimulator {
            noise: 0.01,
            drift: 0.5,
            points: 400,
            step: 1,
            lines: 40,
            line_step: 1,
            ..ideal()
        };
        let flat = Heightfield::new("flat", 400, 40, 0.1, 0.1, vec![0.0; 16000]).unwrap();
        let s = &sim.batch(&flat, 1, 4).unwrap().scans[0];
        let means: Vec<f64> = s
            .lines
            .iter()
            .map(|l| l.iter().sum::<f64>() / 400.0)
            .collect();
        let steps: f64 = means.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum::<f64>() / 39.0;
        assert!((steps.sqrt() / 0.5 - 1.0).abs() < 0.3, "{}", steps.sqrt());
        let resid: f64 = s
            .lines
            .iter()
            .zip(&means)
            .flat_map(|(l, m)| l.iter().map(move |v| (v - m).powi(2)))
            .sum::<f64>()
            / 16000.0;
        assert!((resid.sqrt() / 0.01 - 1.0).abs() < 0.05, "{}", resid.sqrt());
    }

    #[test]
    fn a_round_tip_widens_a_spike_into_a_parabola() {
        let (n, d) = (41, 0.05);
        let mut z = vec![0.0; n * n];
        z[20 * n + 20] = 1.0;
        let map = Heightfield::new("spike", n, n, d, d, z).unwrap();
        let sim = AfmSimulator {
            points: 41,
            lines: 1,
            step: 1,
            line_step: 1,
            tip_radius: 0.1,
            ..ideal()
        };
        let s = &sim.batch(&map, 1, 5).unwrap().scans[0];
        // Centred line through the spike: reading = max(0, 1 − x²/(2R)), up to the offset.
        let line = &s.lines[0];
        let off = line[0];
        for (p, v) in line.iter().enumerate() {
            let x = (p as f64 - 20.0) * d;
            let want = (1.0 - x * x / 0.2).max(0.0);
            assert!(
                (v - off - want).abs() < 1e-12,
                "p {p}: {} vs {want}",
                v - off
            );
        }
    }

    #[test]
    fn missing_points_and_oversized_scans_are_refused() {
        let mut z = vec![0.0; 64 * 48];
        z[24 * 64 + 32] = f64::NAN;
        let map = Heightfield::new("holes", 64, 48, 0.1, 0.1, z).unwrap();
        let sim = AfmSimulator {
            points: 64,
            lines: 48,
            step: 1,
            line_step: 1,
            ..ideal()
        };
        let e = sim.batch(&map, 1, 1).unwrap_err();
        assert!(e.to_string().contains("1 missing point"), "{e}");
        let big = AfmSimulator {
            points: 65,
            step: 1,
            ..ideal()
        };
        assert!(big.batch(&ramp_map(), 1, 1).is_err());
        assert!(
            AfmSimulator {
                points: 2,
                ..ideal()
            }
            .batch(&ramp_map(), 1, 1)
            .is_err()
        );
    }
}

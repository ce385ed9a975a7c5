//! Gwyddion XYZ text export: one point per line, `x y z` separated by blanks, tabs or commas,
//! in base SI units (metres), rows of constant y with x running fastest, as Gwyddion writes a
//! regular field. Optional `#` comment lines are skipped.
//!
//! The reader only accepts a regular grid: every row must have the same x positions and equal
//! spacing, rows equally spaced in y. Scattered XYZ data would need resampling, which would
//! invent heights, so it is refused with the offending line.

use super::error::Malformed;
use super::scan::Channel;

/// Whether `bytes` look like XYZ text: the first data lines have exactly three numbers.
pub fn detect(bytes: &[u8]) -> bool {
    let head = String::from_utf8_lossy(&bytes[..bytes.len().min(4096)]);
    let mut lines = head
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .take(4)
        .peekable();
    lines.peek().is_some()
        && lines.all(|l| {
            let w: Vec<&str> = split(l).collect();
            w.len() == 3 && w.iter().all(|x| x.parse::<f64>().is_ok())
        })
}

fn split(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c.is_whitespace() || c == ',' || c == ';')
        .filter(|w| !w.is_empty())
}

fn regular(step: f64, expected: f64) -> bool {
    (step - expected).abs() <= 1e-6 * expected.abs()
}

/// Parses a regular grid of XYZ points.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        Malformed::at_line(
            bytes[..e.valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count()
                + 1,
            "not UTF-8 text",
        )
    })?;
    let mut pts: Vec<([f64; 3], usize)> = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let w: Vec<&str> = split(t).collect();
        if w.len() != 3 {
            return Err(Malformed::at_line(
                k + 1,
                format!("{} values, expected `x y z`", w.len()),
            ));
        }
        let mut p = [0.0; 3];
        for (i, s) in w.iter().enumerate() {
            p[i] = s
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| {
                    Malformed::at_line(
                        k + 1,
                        format!("column {}: `{s}` is not a finite number", i + 1),
                    )
                })?;
        }
        pts.push((p, k + 1));
    }
    let Some(&(first, _)) = pts.first() else {
        return Err(Malformed::at_line(1, "no points"));
    };
    let nx = pts.iter().take_while(|(p, _)| p[1] == first[1]).count();
    if nx < 2 || !pts.len().is_multiple_of(nx) || pts.len() / nx < 2 {
        return Err(Malformed::at_line(
            pts.get(nx).map_or(1, |p| p.1),
            format!(
                "{} points with {nx} in the first row do not form a regular grid of at least 2 × 2",
                pts.len()
            ),
        ));
    }
    let ny = pts.len() / nx;
    let dx = pts[1].0[0] - first[0];
    let dy = pts[nx].0[1] - first[1];
    if dx <= 0.0 || dy == 0.0 {
        return Err(Malformed::at_line(
            pts[1].1,
            "x must increase along a row and y change between rows",
        ));
    }
    for (k, (p, line)) in pts.iter().enumerate() {
        let (i, j) = (k % nx, k / nx);
        let x_ok = regular(p[0] - first[0], i as f64 * dx) || (i == 0 && p[0] == first[0]);
        let y_ok = regular(p[1] - first[1], j as f64 * dy) || (j == 0 && p[1] == first[1]);
        if !x_ok || !y_ok {
            return Err(Malformed::at_line(
                *line,
                format!(
                    "point ({}, {}) is off the grid (row {}, column {}; spacing {dx} × {dy}): rows must have equal length and spacing",
                    p[0],
                    p[1],
                    j + 1,
                    i + 1
                ),
            ));
        }
    }
    // Rows running towards smaller y are stored top-down; keep row 0 at the smallest y.
    let mut data: Vec<f64> = pts.iter().map(|(p, _)| p[2]).collect();
    if dy < 0.0 {
        let rows: Vec<Vec<f64>> = data.chunks_exact(nx).rev().map(<[f64]>::to_vec).collect();
        data = rows.concat();
    }
    Ok(vec![Channel {
        name: "XYZ".to_string(),
        unit: "m".to_string(),
        nx,
        ny,
        size_x: dx * nx as f64,
        size_y: dy.abs() * ny as f64,
        xy_unit: "m".to_string(),
        data,
    }])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_regular_grid() {
        let mut f = String::from("# exported\n");
        for j in 0..3 {
            for i in 0..4 {
                f += &format!(
                    "{:e}\t{:e}\t{:e}\n",
                    0.5e-6 + i as f64 * 1e-6,
                    j as f64 * 2e-6,
                    (i + 10 * j) as f64 * 1e-9
                );
            }
        }
        assert!(detect(f.as_bytes()));
        let c = parse(f.as_bytes()).unwrap().remove(0);
        assert_eq!((c.nx, c.ny), (4, 3));
        assert!((c.size_x - 4e-6).abs() < 1e-18 && (c.size_y - 6e-6).abs() < 1e-18);
        assert!((c.at(3, 2) - 23e-9).abs() < 1e-20);
    }

    #[test]
    fn uneven_spacing_names_the_line() {
        let f = "0 0 1\n1 0 1\n2.5 0 1\n0 1 1\n1 1 1\n2 1 1\n";
        let e = parse(f.as_bytes()).unwrap_err();
        assert_eq!(e.at, super::super::error::Location::Line(3));
        assert!(e.what.contains("off the grid"));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        let f: String = (0..12)
            .map(|k| format!("{} {} {}\n", k % 4, k / 4, k))
            .collect();
        // A cut at a line end is a smaller grid, so cuts may be accepted.
        crate::afm::bin::fuzz(f.as_bytes(), parse, false);
    }
}

//! Gwyddion/SPIP-style ASCII matrix: `#` header lines (`# Channel: name`, `# Width: 12.34 µm`,
//! `# Height: 5678.9 nm`, `# Value units: m`), then one text row per scan line (y), values
//! separated by blanks or tabs, x along the row.
//!
//! The lateral size must be given by the header: a matrix without it has no physical scale, and
//! guessing one would give a plausible but wrong spacing. A row cut short is an error; a file
//! cut exactly at a line end cannot be told from a complete one (the format has no row count).

use super::error::Malformed;
use super::scan::Channel;
use super::units;

/// Whether `bytes` look like an ASCII matrix with a Gwyddion header.
pub fn detect(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(4096)];
    let text = String::from_utf8_lossy(head);
    let text = text.trim_start_matches('\u{feff}').trim_start();
    text.starts_with('#')
        && text
            .lines()
            .take_while(|l| l.trim_start().starts_with('#'))
            .any(|l| header_key(l).is_some())
}

/// `(key, value)` of a `# Key: value` header line, with the key lower-cased.
fn header_key(line: &str) -> Option<(String, &str)> {
    let rest = line.trim_start().strip_prefix('#')?;
    let (k, v) = rest.split_once(':').or_else(|| rest.split_once('='))?;
    Some((k.trim().to_lowercase(), v.trim()))
}

/// `"12.34 µm"` → `(12.34, "µm")`.
fn quantity(field: &str, value: &str, line: usize) -> Result<(f64, String), Malformed> {
    let mut parts = value.split_whitespace();
    let number = parts.next().unwrap_or("");
    let unit = parts.collect::<Vec<_>>().join(" ");
    match number.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok((x, unit)),
        _ => Err(Malformed::at_line(
            line,
            format!("{field} `{value}` is not a positive number with a unit"),
        )),
    }
}

/// Parses the matrix and its header into one channel.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1;
        Malformed::at_line(line, "not UTF-8 text")
    })?;
    let text = text.trim_start_matches('\u{feff}');
    let mut name = String::from("Data");
    let mut unit = String::new();
    let mut width: Option<((f64, String), usize)> = None;
    let mut height: Option<((f64, String), usize)> = None;
    let mut nx = 0;
    let mut data = Vec::new();
    let mut rows = 0;
    for (k, line) in text.lines().enumerate() {
        let lineno = k + 1;
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        if t.starts_with('#') {
            if rows > 0 {
                return Err(Malformed::at_line(
                    lineno,
                    "header line after the data started",
                ));
            }
            if let Some((key, value)) = header_key(t) {
                match key.as_str() {
                    "channel" => name = value.to_string(),
                    "width" => width = Some((quantity("Width", value, lineno)?, lineno)),
                    "height" => height = Some((quantity("Height", value, lineno)?, lineno)),
                    "value units" | "z unit" | "z-unit" => unit = value.to_string(),
                    _ => {}
                }
            }
            continue;
        }
        let before = data.len();
        for (col, word) in t.split_whitespace().enumerate() {
            let v: f64 = word.parse().map_err(|_| {
                Malformed::at_line(
                    lineno,
                    format!("column {}: `{word}` is not a number", col + 1),
                )
            })?;
            if !v.is_finite() {
                return Err(Malformed::at_line(
                    lineno,
                    format!("column {}: value `{word}` is not finite", col + 1),
                ));
            }
            data.push(v);
        }
        let got = data.len() - before;
        if rows == 0 {
            nx = got;
        } else if got != nx {
            return Err(Malformed::at_line(
                lineno,
                format!(
                    "row {} has {got} values, the first row has {nx} (rows must have equal length)",
                    rows + 1
                ),
            ));
        }
        rows += 1;
    }
    if rows < 2 || nx < 2 {
        return Err(Malformed::at_line(
            text.lines().count().max(1),
            format!(
                "{rows} rows of {nx} values; a surface needs at least 2 × 2 (is the file truncated?)"
            ),
        ));
    }
    let ((size_x, xy_unit), _) =
        width.ok_or_else(|| Malformed::field("Width", "missing: the physical size is unknown"))?;
    let ((size_y, y_unit), yline) = height
        .ok_or_else(|| Malformed::field("Height", "missing: the physical size is unknown"))?;
    // Both lateral sizes are kept in the unit of the width.
    let size_y = size_y
        * units::length_factor(&y_unit, &xy_unit).ok_or_else(|| {
            Malformed::at_line(
                yline,
                format!("Height unit `{y_unit}` and Width unit `{xy_unit}` are not both lengths"),
            )
        })?;
    Ok(vec![Channel {
        name,
        unit,
        nx,
        ny: rows,
        size_x,
        size_y,
        xy_unit,
        data,
    }])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_header_and_rows() {
        let f =
            "# Channel: Z\n# Width: 2 um\n# Height: 500 nm\n# Value units: nm\n1 2\t3\n4 5 6\n\n";
        let c = parse(f.as_bytes()).unwrap().remove(0);
        assert_eq!((c.nx, c.ny, c.size_x, c.size_y), (3, 2, 2.0, 0.5));
        assert_eq!(c.at(2, 1), 6.0);
        assert_eq!(c.name, "Z");
        assert!(detect(f.as_bytes()));
    }

    #[test]
    fn unequal_rows_name_the_line() {
        let f = "# Width: 2 um\n# Height: 1 um\n1 2 3\n4 5\n";
        let e = parse(f.as_bytes()).unwrap_err();
        assert_eq!(e.at, super::super::error::Location::Line(4));
        assert!(e.what.contains("row 2 has 2 values"), "{}", e.what);
    }

    #[test]
    fn nan_and_garbage_name_line_and_column() {
        let e = parse(b"# Width: 2 um\n# Height: 1 um\n1 NaN\n").unwrap_err();
        assert!(e.what.contains("column 2") && e.at == super::super::error::Location::Line(3));
        let e = parse(b"# Width: 2 um\n# Height: 1 um\n1 2\n3 x\n").unwrap_err();
        assert!(e.what.contains("`x` is not a number"));
    }

    #[test]
    fn missing_size_is_an_error_not_a_guess() {
        let e = parse(b"# Channel: a\n1 2\n3 4\n").unwrap_err();
        assert!(e.what.contains("physical size"));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        let f =
            "# Channel: Z\n# Width: 2 um\n# Height: 1 um\n# Value units: nm\n1 2 3\n4 5 6\n7 8 9\n";
        crate::afm::bin::fuzz(f.as_bytes(), parse, false);
    }
}

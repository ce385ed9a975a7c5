//! Length units as AFM files spell them, and conversion to micrometres.

/// Micrometres per one `unit`, or `None` if `unit` is not a length.
///
/// Accepts SI prefixes on `m` in the spellings files use: `µm` (micro sign U+00B5), `μm`
/// (Greek mu U+03BC), `um`, `~m` (NanoScope's ASCII micro), `Å`/`A`/`angstrom`.
pub fn um_per(unit: &str) -> Option<f64> {
    let u = unit.trim();
    let factor = match u {
        "m" | "meter" | "metre" | "meters" | "metres" => 1e6,
        "mm" => 1e3,
        "cm" => 1e4,
        "um" | "\u{b5}m" | "\u{3bc}m" | "~m" | "micron" | "microns" | "micrometer"
        | "micrometre" => 1.0,
        "nm" | "nanometer" | "nanometre" => 1e-3,
        "pm" => 1e-6,
        "\u{c5}" | "\u{212b}" | "A" | "angstrom" | "Angstrom" => 1e-4,
        _ => return None,
    };
    Some(factor)
}

/// Factor that converts values in `from` to values in `to`, both lengths.
pub fn length_factor(from: &str, to: &str) -> Option<f64> {
    Some(um_per(from)? / um_per(to)?)
}

/// The unit spelled the way the project prints it (`µm` for all micro spellings).
pub fn canonical(unit: &str) -> String {
    match unit.trim() {
        "um" | "\u{3bc}m" | "~m" => "\u{b5}m".to_string(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converts_prefixed_lengths() {
        assert_eq!(um_per("m"), Some(1e6));
        assert_eq!(um_per("nm"), Some(1e-3));
        assert_eq!(um_per("\u{b5}m"), Some(1.0));
        assert_eq!(um_per("~m"), Some(1.0));
        assert!((length_factor("nm", "m").unwrap() / 1e-9 - 1.0).abs() < 1e-15);
        assert_eq!(um_per("V"), None);
        assert_eq!(um_per("deg"), None);
    }
}

//! Optical constants of the materials gonio knows by name, and parsing of user-given indices.
//!
//! Each [`Material`] states its source and the wavelength range its table covers; asking
//! outside that range is an error ([`MaterialError::OutOfRange`]), never an extrapolation: the
//! noble metals have interband edges near 0.5 um (gold especially) where a guess is badly wrong.
//! The built-in entries hold the value at λ = 0.5 um (the green channel the lab uses) as listed
//! by the refractiveindex.info database; other wavelengths need `--index n+iκ`.

use num_complex::Complex64;
use thiserror::Error;

/// Why an index or material request cannot be served.
#[derive(Debug, Error, PartialEq)]
pub enum MaterialError {
    #[error(
        "{material}: no optical constants at {wavelength} um (table covers {min}–{max} um, source: {source_name}); give --index n+iκ instead"
    )]
    OutOfRange {
        material: &'static str,
        wavelength: f64,
        min: f64,
        max: f64,
        source_name: &'static str,
    },
    #[error("cannot read refractive index {text:?}: {why} (expected e.g. 0.8126+6.0481i)")]
    BadIndex { text: String, why: &'static str },
}

/// A tabulated material: (wavelength um, n, κ) rows, sorted by wavelength.
#[derive(Debug)]
pub struct Material {
    /// Short lookup name, e.g. "al".
    pub name: &'static str,
    /// Human-readable name.
    pub full_name: &'static str,
    /// Where the numbers come from.
    pub source: &'static str,
    table: &'static [(f64, f64, f64)],
}

/// Half-width of the wavelength window accepted around a single tabulated point, um: enough
/// for decimal input like 0.5 or 0.500, far below any dispersion that matters.
const POINT_TOLERANCE: f64 = 5e-4;

impl Material {
    /// Valid wavelength range (um), inclusive.
    pub fn range(&self) -> (f64, f64) {
        let first = self.table[0].0;
        let last = self.table[self.table.len() - 1].0;
        if self.table.len() == 1 {
            (first - POINT_TOLERANCE, last + POINT_TOLERANCE)
        } else {
            (first, last)
        }
    }

    /// Complex relative index `n + iκ` at `wavelength` (um); linear interpolation between rows.
    pub fn index_at(&self, wavelength: f64) -> Result<Complex64, MaterialError> {
        let (min, max) = self.range();
        if !(wavelength >= min && wavelength <= max) {
            return Err(MaterialError::OutOfRange {
                material: self.name,
                wavelength,
                min,
                max,
                source_name: self.source,
            });
        }
        if self.table.len() == 1 {
            let (_, n, k) = self.table[0];
            return Ok(Complex64::new(n, k));
        }
        let i = self
            .table
            .partition_point(|row| row.0 <= wavelength)
            .clamp(1, self.table.len() - 1);
        let (w0, n0, k0) = self.table[i - 1];
        let (w1, n1, k1) = self.table[i];
        let t = (wavelength - w0) / (w1 - w0);
        Ok(Complex64::new(n0 + t * (n1 - n0), k0 + t * (k1 - k0)))
    }
}

static MATERIALS: [Material; 3] = [
    Material {
        name: "al",
        full_name: "aluminium",
        source: "Rakić 1995 (refractiveindex.info), value at 0.5 um",
        table: &[(0.5, 0.8126, 6.0481)],
    },
    Material {
        name: "ag",
        full_name: "silver",
        source: "Johnson & Christy 1972 (refractiveindex.info), value at 0.5 um",
        table: &[(0.5, 0.050, 3.131)],
    },
    Material {
        name: "au",
        full_name: "gold",
        source: "Johnson & Christy 1972 (refractiveindex.info), value at 0.5 um",
        table: &[(0.5, 0.971, 1.874)],
    },
];

/// All built-in materials.
pub fn all() -> &'static [Material] {
    &MATERIALS
}

/// The material called `name` (case-insensitive; chemical symbol or English name).
pub fn lookup(name: &str) -> Option<&'static Material> {
    let name = name.trim().to_ascii_lowercase();
    MATERIALS
        .iter()
        .find(|m| m.name == name || m.full_name == name || (m.name == "al" && name == "aluminum"))
}

/// Parses a complex index written `n+κi`, `n+κj`, `n-κi` or a plain real `n`, e.g.
/// "0.8126+6.0481i". κ must be ≥ 0 (absorbing, not amplifying) and n > 0.
pub fn parse_index(text: &str) -> Result<Complex64, MaterialError> {
    let bad = |why| MaterialError::BadIndex {
        text: text.to_string(),
        why,
    };
    let s: String = text.chars().filter(|c| !c.is_whitespace()).collect();
    if s.is_empty() {
        return Err(bad("empty"));
    }
    let (re, im) = match s.strip_suffix(['i', 'j', 'I', 'J']) {
        None => (s.as_str(), "0"),
        Some(body) => {
            // The sign separating the parts is the last + or - not starting an exponent.
            let bytes = body.as_bytes();
            let split = (1..bytes.len())
                .rev()
                .find(|&i| {
                    (bytes[i] == b'+' || bytes[i] == b'-') && !matches!(bytes[i - 1], b'e' | b'E')
                })
                .ok_or_else(|| bad("no real part before the imaginary part"))?;
            let im = &body[split..];
            (
                &body[..split],
                if im == "+" || im == "-" {
                    return Err(bad("imaginary part has no digits"));
                } else {
                    im
                },
            )
        }
    };
    let n: f64 = re.parse().map_err(|_| bad("real part is not a number"))?;
    let k: f64 = im
        .trim_start_matches('+')
        .parse()
        .map_err(|_| bad("imaginary part is not a number"))?;
    if !(n.is_finite() && k.is_finite()) {
        return Err(bad("not finite"));
    }
    if n <= 0.0 {
        return Err(bad("real part n must be > 0"));
    }
    if k < 0.0 {
        return Err(bad("extinction κ must be ≥ 0"));
    }
    Ok(Complex64::new(n, k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_values_at_half_a_micron() {
        assert_eq!(
            lookup("Al").unwrap().index_at(0.5).unwrap(),
            Complex64::new(0.8126, 6.0481)
        );
        assert_eq!(
            lookup("silver").unwrap().index_at(0.5).unwrap(),
            Complex64::new(0.050, 3.131)
        );
        assert_eq!(
            lookup("au").unwrap().index_at(0.5).unwrap(),
            Complex64::new(0.971, 1.874)
        );
        assert!(lookup("unobtainium").is_none());
    }

    #[test]
    fn outside_the_table_is_an_error_not_a_guess() {
        let err = lookup("au").unwrap().index_at(0.6).unwrap_err();
        assert!(matches!(
            err,
            MaterialError::OutOfRange { material: "au", .. }
        ));
        assert!(err.to_string().contains("Johnson & Christy"));
        assert!(lookup("al").unwrap().index_at(f64::NAN).is_err());
    }

    #[test]
    fn parses_user_indices() {
        assert_eq!(
            parse_index("0.8126+6.0481i").unwrap(),
            Complex64::new(0.8126, 6.0481)
        );
        assert_eq!(
            parse_index("0.8126+6.0481j").unwrap(),
            Complex64::new(0.8126, 6.0481)
        );
        assert_eq!(parse_index(" 1.5 ").unwrap(), Complex64::new(1.5, 0.0));
        assert_eq!(
            parse_index("1e-1+1.2e+1i").unwrap(),
            Complex64::new(0.1, 12.0)
        );
        assert!(parse_index("0.8-6i").is_err(), "gain media are refused");
        assert!(parse_index("-1+2i").is_err());
        assert!(parse_index("abc").is_err());
        assert!(parse_index("1+i").is_err());
        assert!(parse_index("").is_err());
    }
}

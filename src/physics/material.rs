//! Optical constants of the materials gonio knows by name, and parsing of user-given indices.
//!
//! Each built-in [`Material`] is the Brendel–Bormann (BB) dielectric model of Rakić, Djurišić,
//! Elazar & Majewski, "Optical properties of metallic films for vertical-cavity optoelectronic
//! devices", Appl. Opt. 37, 5271–5283 (1998), Eq. 11 with the parameters of their Table 3,
//! written out here from the publication: a Drude term plus Gaussian-broadened Lorentz
//! oscillators,
//!
//! `ε(ω) = 1 − Ωp²/(ω(ω + iΓ0)) + Σ_j i√π f_j ωp² / (2√2 a_j σ_j) · [w(x_j⁻) + w(x_j⁺)]`,
//! `Ωp = √f0 ωp`, `a_j = √(ω² + iωΓ_j)` (Re, Im > 0), `x_j^± = (a_j ± ω_j)/(√2 σ_j)`,
//!
//! with ω the photon energy in eV (`1.239842 eV·um / λ`), [`faddeeva`] `w` the Faddeeva
//! function and `n + iκ = √ε` (κ ≥ 0: the `e^{−iωt}` convention, absorbing). The paper fits
//! the models to measured data over roughly 0.1–6 eV; gonio accepts 0.35–1.0 um (1.24–3.54 eV,
//! the visible and near infrared its renderers and camera need), where the values were checked,
//! and refuses other wavelengths ([`MaterialError::OutOfRange`]) instead of extrapolating.
//! BB rather than the paper's simpler Lorentz–Drude (LD) fit: BB follows the interband edges of
//! Au and Cu near 0.5 um and the visible reflectance of Ag far better (LD puts Au's normal
//! reflectance at 0.5 um 13 % above the measured value, BB 5 %).
//!
//! Differences from the single 0.5 um values gonio used before (refractiveindex.info: Al from
//! Rakić 1995, Ag and Au from Johnson & Christy 1972), all at λ = 0.5 um:
//! - Al: 0.788 + 5.866i against 0.8126 + 6.0481i; normal reflectance 0.916 against 0.9185
//!   (−0.3 %): the 1998 model is one smooth fit over 0.1–20 eV of several data sets.
//! - Ag: 0.139 + 2.800i against 0.050 + 3.131i; 0.939 against 0.9817 (−4.3 %): the data the
//!   1998 fit follows (Palik's compilation) have a lower κ in the visible than Johnson &
//!   Christy's films, whose reflectance is the higher of the published ones.
//! - Au: 0.865 + 1.849i against 0.971 + 1.874i; 0.498 against 0.4748 (+4.9 %): 0.5 um lies on
//!   the steep interband edge of gold, where data sets (and fits) differ most.
//!
//! A prediction compared with a measurement absorbs a constant reflectance factor into `G`
//! (PHYSICS.md §2); for another source, pass `--index n+iκ`.

use num_complex::Complex64;
use std::f64::consts::PI;
use std::sync::OnceLock;
use thiserror::Error;

/// Why an index or material request cannot be served.
#[derive(Debug, Error, PartialEq)]
pub enum MaterialError {
    #[error(
        "{material}: no optical constants at {wavelength} um (the model covers {min}–{max} um, source: {source_name}); give --index n+iκ instead"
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

/// `hc` in eV·um: photon energy (eV) = `HC_EV_UM / λ` (um).
pub const HC_EV_UM: f64 = 1.239_841_984;

/// Wavelengths (um) at which the RGB channels of an exported BRDF are evaluated: the dominant
/// wavelengths of the sRGB primaries (red 612 nm, green 549 nm, blue 465 nm).
pub const RGB_WAVELENGTHS_UM: [f64; 3] = [0.612, 0.549, 0.465];

/// The wavelength range (um, inclusive) over which the built-in models are offered.
pub const SPECTRAL_RANGE_UM: (f64, f64) = (0.35, 1.0);

/// One Gaussian-broadened Lorentz oscillator of the BB model (energies in eV).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Oscillator {
    /// Strength f_j (dimensionless).
    pub f: f64,
    /// Damping Γ_j, eV.
    pub gamma: f64,
    /// Resonance ω_j, eV.
    pub omega: f64,
    /// Gaussian broadening σ_j, eV.
    pub sigma: f64,
}

/// Brendel–Bormann dielectric model (Rakić et al. 1998, Eq. 11), energies in eV.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BrendelBormann {
    /// Plasma frequency ωp, eV.
    pub plasma: f64,
    /// Drude strength f0 and damping Γ0 (eV).
    pub f0: f64,
    pub gamma0: f64,
    pub oscillators: &'static [Oscillator],
}

impl BrendelBormann {
    /// Relative permittivity at photon energy `omega` (eV, > 0).
    pub fn permittivity(&self, omega: f64) -> Complex64 {
        let i = Complex64::i();
        let wp2 = self.plasma * self.plasma;
        let mut eps =
            Complex64::new(1.0, 0.0) - self.f0 * wp2 / (omega * Complex64::new(omega, self.gamma0));
        for o in self.oscillators {
            let mut a = Complex64::new(omega * omega, omega * o.gamma).sqrt();
            if a.re < 0.0 {
                a = -a;
            }
            let s = std::f64::consts::SQRT_2 * o.sigma;
            let (xm, xp) = ((a - o.omega) / s, (a + o.omega) / s);
            eps += i * PI.sqrt() * o.f * wp2 / (2.0 * std::f64::consts::SQRT_2 * a * o.sigma)
                * (faddeeva(xm) + faddeeva(xp));
        }
        eps
    }
}

/// Complex index `n + iκ = √ε` with κ ≥ 0.
pub fn index_from_permittivity(eps: Complex64) -> Complex64 {
    let r = eps.sqrt();
    if r.im < 0.0 { -r } else { r }
}

/// Terms of Weideman's rational expansion of the Faddeeva function.
const WEIDEMAN_N: usize = 32;

/// Weideman's coefficients `a_1 … a_N` (highest power first) and the scale `L`.
fn weideman() -> &'static (Vec<f64>, f64) {
    static COEFFS: OnceLock<(Vec<f64>, f64)> = OnceLock::new();
    COEFFS.get_or_init(|| {
        let n = WEIDEMAN_N;
        let m = 2 * n;
        let m2 = 2 * m;
        let l = (n as f64 / std::f64::consts::SQRT_2).sqrt();
        // f(t) = e^{−t²}(L² + t²) at t = L tan(θ/2), θ = kπ/M, k = −M+1 … M−1, with a leading
        // 0 (θ = −π), then the discrete Fourier coefficients of that 2M-periodic sequence.
        let mut f = vec![0.0; m2];
        for (j, k) in (-(m as i64) + 1..m as i64).enumerate() {
            let t = l * (k as f64 * PI / m as f64 / 2.0).tan();
            f[j + 1] = (-t * t).exp() * (l * l + t * t);
        }
        // fftshift: the sample at θ = 0 first.
        f.rotate_left(m);
        let coeff = |k: usize| -> f64 {
            f.iter()
                .enumerate()
                .map(|(j, v)| v * (2.0 * PI * (k * j) as f64 / m2 as f64).cos())
                .sum::<f64>()
                / m2 as f64
        };
        let a: Vec<f64> = (1..=n).rev().map(coeff).collect();
        (a, l)
    })
}

/// Faddeeva function `w(z) = e^{−z²} erfc(−iz)` for `Im z ≥ 0`, by Weideman's rational
/// approximation with N = 32 (J. A. C. Weideman, SIAM J. Numer. Anal. 31, 1497 (1994)):
/// relative error near 1e-13 in the upper half plane, which is all the BB model needs.
///
/// # Panics
/// Never; for `Im z < 0` the result is not the Faddeeva function (callers stay above the axis).
pub fn faddeeva(z: Complex64) -> Complex64 {
    let (a, l) = weideman();
    let i = Complex64::i();
    let lz = Complex64::new(*l, 0.0) - i * z;
    let zz = (Complex64::new(*l, 0.0) + i * z) / lz;
    let mut p = Complex64::new(0.0, 0.0);
    for c in a {
        p = p * zz + c;
    }
    2.0 * p / (lz * lz) + (1.0 / PI.sqrt()) / lz
}

/// A built-in material: its names, its source and its dielectric model.
#[derive(Debug)]
pub struct Material {
    /// Short lookup name (chemical symbol, lower case), e.g. "al".
    pub name: &'static str,
    /// English name, e.g. "aluminium".
    pub full_name: &'static str,
    /// Where the numbers come from.
    pub source: &'static str,
    pub model: BrendelBormann,
}

impl Material {
    /// Valid wavelength range (um), inclusive.
    pub fn range(&self) -> (f64, f64) {
        SPECTRAL_RANGE_UM
    }

    /// Complex relative index `n + iκ` at `wavelength` (um).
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
        Ok(index_from_permittivity(
            self.model.permittivity(HC_EV_UM / wavelength),
        ))
    }
}

const RAKIC_BB: &str = "Rakić et al., Appl. Opt. 37, 5271 (1998), Brendel–Bormann model (Table 3)";

const fn osc(f: f64, gamma: f64, omega: f64, sigma: f64) -> Oscillator {
    Oscillator {
        f,
        gamma,
        omega,
        sigma,
    }
}

// Rakić et al. 1998, Table 3 (BB): ωp, f0, Γ0, then (f_j, Γ_j, ω_j, σ_j) in eV.
static MATERIALS: [Material; 7] = [
    Material {
        name: "al",
        full_name: "aluminium",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 14.98,
            f0: 0.526,
            gamma0: 0.047,
            oscillators: &[
                osc(0.213, 0.312, 0.163, 0.013),
                osc(0.060, 0.315, 1.561, 0.042),
                osc(0.182, 1.587, 1.827, 0.256),
                osc(0.014, 2.145, 4.495, 1.735),
            ],
        },
    },
    Material {
        name: "ag",
        full_name: "silver",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 9.01,
            f0: 0.821,
            gamma0: 0.049,
            oscillators: &[
                osc(0.050, 0.189, 2.025, 1.894),
                osc(0.133, 0.067, 5.185, 0.665),
                osc(0.051, 0.019, 4.343, 0.189),
                osc(0.467, 0.117, 9.809, 1.170),
                osc(4.000, 0.052, 18.56, 0.516),
            ],
        },
    },
    Material {
        name: "au",
        full_name: "gold",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 9.03,
            f0: 0.770,
            gamma0: 0.050,
            oscillators: &[
                osc(0.054, 0.074, 0.218, 0.742),
                osc(0.050, 0.035, 2.885, 0.349),
                osc(0.312, 0.083, 4.069, 0.830),
                osc(0.719, 0.125, 6.137, 1.246),
                osc(1.648, 0.179, 27.97, 1.795),
            ],
        },
    },
    Material {
        name: "cu",
        full_name: "copper",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 10.83,
            f0: 0.562,
            gamma0: 0.030,
            oscillators: &[
                osc(0.076, 0.056, 0.416, 0.562),
                osc(0.081, 0.047, 2.849, 0.469),
                osc(0.324, 0.113, 4.819, 1.131),
                osc(0.726, 0.172, 8.136, 1.719),
            ],
        },
    },
    Material {
        name: "cr",
        full_name: "chromium",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 10.75,
            f0: 0.154,
            gamma0: 0.048,
            oscillators: &[
                osc(0.338, 4.256, 0.281, 0.115),
                osc(0.261, 3.957, 0.584, 0.252),
                osc(0.817, 2.218, 1.919, 0.225),
                osc(0.105, 6.983, 6.997, 4.903),
            ],
        },
    },
    Material {
        name: "ni",
        full_name: "nickel",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 15.92,
            f0: 0.083,
            gamma0: 0.022,
            oscillators: &[
                osc(0.357, 2.820, 0.317, 0.606),
                osc(0.039, 0.120, 1.059, 1.454),
                osc(0.127, 1.822, 4.583, 0.379),
                osc(0.654, 6.637, 8.825, 0.510),
            ],
        },
    },
    Material {
        name: "ti",
        full_name: "titanium",
        source: RAKIC_BB,
        model: BrendelBormann {
            plasma: 7.29,
            f0: 0.126,
            gamma0: 0.067,
            oscillators: &[
                osc(0.427, 1.877, 1.459, 0.463),
                osc(0.218, 0.100, 2.661, 0.506),
                osc(0.513, 0.615, 0.805, 0.799),
                osc(0.0002, 4.109, 19.86, 2.854),
            ],
        },
    },
];

/// All built-in materials.
pub fn all() -> &'static [Material] {
    &MATERIALS
}

/// The material called `name` (case-insensitive; chemical symbol or English name, also
/// "aluminum").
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

    fn normal_reflectance(m: Complex64) -> f64 {
        ((m - 1.0) / (m + 1.0)).norm_sqr()
    }

    /// The Lorentz–Drude fit of the same paper (Table 2): an independent transcription of the
    /// same measurements, for cross-checking Table 3. (ωp, f0, Γ0, [(f_j, Γ_j, ω_j)]) in eV.
    fn lorentz_drude(name: &str) -> (f64, f64, f64, Vec<(f64, f64, f64)>) {
        match name {
            "al" => (
                14.98,
                0.523,
                0.047,
                vec![
                    (0.227, 0.333, 0.162),
                    (0.050, 0.312, 1.544),
                    (0.166, 1.351, 1.808),
                    (0.030, 3.382, 3.473),
                ],
            ),
            "ag" => (
                9.01,
                0.845,
                0.048,
                vec![
                    (0.065, 3.886, 0.816),
                    (0.124, 0.452, 4.481),
                    (0.011, 0.065, 8.185),
                    (0.840, 0.916, 9.083),
                    (5.646, 2.419, 20.29),
                ],
            ),
            "au" => (
                9.03,
                0.760,
                0.053,
                vec![
                    (0.024, 0.241, 0.415),
                    (0.010, 0.345, 0.830),
                    (0.071, 0.870, 2.969),
                    (0.601, 2.494, 4.304),
                    (4.384, 2.214, 13.32),
                ],
            ),
            "cu" => (
                10.83,
                0.575,
                0.030,
                vec![
                    (0.061, 0.378, 0.291),
                    (0.104, 1.056, 2.957),
                    (0.723, 3.213, 5.300),
                    (0.638, 4.305, 11.18),
                ],
            ),
            "cr" => (
                10.75,
                0.168,
                0.047,
                vec![
                    (0.151, 3.175, 0.121),
                    (0.150, 1.305, 0.543),
                    (1.149, 2.676, 1.970),
                    (0.825, 1.335, 8.775),
                ],
            ),
            "ni" => (
                15.92,
                0.096,
                0.048,
                vec![
                    (0.100, 4.511, 0.174),
                    (0.135, 1.334, 0.582),
                    (0.106, 2.178, 1.597),
                    (0.729, 6.292, 6.089),
                ],
            ),
            "ti" => (
                7.29,
                0.148,
                0.082,
                vec![
                    (0.899, 2.276, 0.777),
                    (0.393, 2.518, 1.545),
                    (0.187, 1.663, 2.509),
                    (0.001, 1.762, 19.43),
                ],
            ),
            _ => unreachable!("no LD parameters for {name}"),
        }
    }

    /// LD permittivity, `1 − f0 ωp²/(ω(ω + iΓ0)) + Σ f_j ωp²/(ω_j² − ω² − iωΓ_j)`.
    fn ld_permittivity(p: &(f64, f64, f64, Vec<(f64, f64, f64)>), omega: f64) -> Complex64 {
        let (wp, f0, g0, osc) = p;
        let mut eps =
            Complex64::new(1.0, 0.0) - f0 * wp * wp / (omega * Complex64::new(omega, *g0));
        for &(f, g, w) in osc {
            eps += f * wp * wp / Complex64::new(w * w - omega * omega, -omega * g);
        }
        eps
    }

    /// `w(z)` by the trapezoid rule on `(i/π) ∫ e^{−t²}/(z − t) dt` (Im z > 0): slow and plain.
    fn faddeeva_by_quadrature(z: Complex64) -> Complex64 {
        let (n, t_max) = (400_000, 12.0);
        let h = 2.0 * t_max / n as f64;
        let mut sum = Complex64::new(0.0, 0.0);
        for k in 0..=n {
            let t = -t_max + k as f64 * h;
            let w = if k == 0 || k == n { 0.5 } else { 1.0 };
            sum += w * (-t * t).exp() / (z - t);
        }
        Complex64::i() / PI * sum * h
    }

    #[test]
    fn faddeeva_matches_erfc_on_the_axis_and_the_integral_elsewhere() {
        assert!((faddeeva(Complex64::new(0.0, 0.0)) - 1.0).norm() < 1e-13);
        // w(iy) = e^{y²} erfc(y), real.
        for y in [0.01_f64, 0.3, 1.0, 2.5, 6.0] {
            let want = (y * y).exp() * libm::erfc(y);
            let got = faddeeva(Complex64::new(0.0, y));
            assert!((got - want).norm() < 1e-12 * want, "y={y}: {got} vs {want}");
        }
        for z in [
            Complex64::new(0.5, 0.5),
            Complex64::new(3.0, 0.1),
            Complex64::new(-2.0, 0.3),
            Complex64::new(10.0, 0.05),
            Complex64::new(0.01, 0.01),
        ] {
            let want = faddeeva_by_quadrature(z);
            let got = faddeeva(z);
            assert!(
                (got - want).norm() < 1e-10 * want.norm(),
                "{z}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn brendel_bormann_tends_to_lorentz_drude_as_the_broadening_vanishes() {
        // σ_j → 0 turns each Gaussian-broadened oscillator into a plain Lorentzian: an
        // independent check of Eq. 11 as implemented (branch of a_j, the w(x⁻) + w(x⁺) pair).
        static NARROW: [Oscillator; 3] = [
            osc(0.2, 0.3, 0.8, 1e-4),
            osc(0.1, 1.2, 2.2, 1e-4),
            osc(0.6, 2.5, 5.0, 1e-4),
        ];
        let bb = BrendelBormann {
            plasma: 9.0,
            f0: 0.7,
            gamma0: 0.05,
            oscillators: &NARROW,
        };
        let ld = (
            9.0,
            0.7,
            0.05,
            NARROW.iter().map(|o| (o.f, o.gamma, o.omega)).collect(),
        );
        for e in [1.24, 2.0, 2.2, 3.54] {
            let (a, b) = (bb.permittivity(e), ld_permittivity(&ld, e));
            assert!((a - b).norm() < 1e-6 * b.norm(), "{e} eV: {a} vs {b}");
        }
    }

    #[test]
    fn every_metal_agrees_with_the_papers_lorentz_drude_fit_across_the_band() {
        // Two fits of one data set by one paper, so a mistyped parameter in either shows as a
        // disagreement. Normal reflectance over 0.35–1.0 um and over 0.45–1.0 um: the simpler
        // LD fit strays most near Ag's plasma edge (3.8 eV) and Ti's 0.35 um end, and at the
        // interband edges of Cu and Au, as the paper's own figures show.
        let names: Vec<&str> = all().iter().map(|m| m.name).collect();
        assert_eq!(names, ["al", "ag", "au", "cu", "cr", "ni", "ti"]);
        for m in all() {
            let ld = lorentz_drude(m.name);
            let (mut full, mut visible): (f64, f64) = (0.0, 0.0);
            for i in 0..=130 {
                let lambda = 0.35 + 0.005 * i as f64;
                let bb = m.index_at(lambda).unwrap();
                assert!(bb.re > 0.0 && bb.im > 0.0, "{}: {bb} at {lambda}", m.name);
                let r_ld = normal_reflectance(index_from_permittivity(ld_permittivity(
                    &ld,
                    HC_EV_UM / lambda,
                )));
                let d = (normal_reflectance(bb) / r_ld - 1.0).abs();
                full = full.max(d);
                if lambda >= 0.45 {
                    visible = visible.max(d);
                }
            }
            let (allowed_full, allowed_visible) = match m.name {
                "al" => (0.01, 0.01),
                "ni" => (0.02, 0.02),
                "cr" => (0.04, 0.02),
                "au" => (0.09, 0.08),
                "cu" => (0.11, 0.11),
                "ag" => (0.15, 0.01),
                "ti" => (0.25, 0.05),
                other => unreachable!("{other}"),
            };
            assert!(
                full < allowed_full && visible < allowed_visible,
                "{}: BB and LD differ by {full:.4} (≥ 0.45 um: {visible:.4})",
                m.name
            );
        }
    }

    #[test]
    fn half_a_micron_agrees_with_the_reference_values() {
        // PHYSICS.md §2 (refractiveindex.info: Al Rakić 1995, Ag and Au Johnson & Christy),
        // within the differences the module docs state and explain.
        let al = lookup("Al").unwrap().index_at(0.5).unwrap();
        assert!((al - Complex64::new(0.8126, 6.0481)).norm() < 0.2, "{al}");
        assert!((normal_reflectance(al) - 0.9185).abs() < 0.004);
        let ag = lookup("silver").unwrap().index_at(0.5).unwrap();
        assert!((normal_reflectance(ag) / 0.9817 - 1.0).abs() < 0.05, "{ag}");
        let au = lookup("au").unwrap().index_at(0.5).unwrap();
        assert!((normal_reflectance(au) / 0.4748 - 1.0).abs() < 0.06, "{au}");
        assert!((au - Complex64::new(0.971, 1.874)).norm() < 0.15, "{au}");
        assert!(lookup("unobtainium").is_none());
        assert!(lookup("aluminum").is_some() && lookup(" Copper ").is_some());
    }

    #[test]
    fn the_interband_edges_are_where_the_metals_have_them() {
        // Au and Cu turn from dull to bright between 0.5 and 0.65 um; Ag is bright from 0.45
        // um on; Al has its 1.5 eV (0.8 um) interband dip below its visible reflectance.
        let r = |name: &str, lambda: f64| {
            normal_reflectance(lookup(name).unwrap().index_at(lambda).unwrap())
        };
        for name in ["au", "cu"] {
            assert!(r(name, 0.45) < 0.6 && r(name, 0.65) > 0.9, "{name}");
        }
        assert!(r("ag", 0.45) > 0.9 && r("ag", 0.35) < 0.8);
        assert!(r("al", 0.8) < r("al", 0.5) && r("al", 0.8) < r("al", 1.0));
    }

    #[test]
    fn outside_the_range_is_an_error_not_a_guess() {
        let err = lookup("au").unwrap().index_at(1.2).unwrap_err();
        assert!(matches!(
            err,
            MaterialError::OutOfRange { material: "au", .. }
        ));
        assert!(err.to_string().contains("Rakić"));
        assert!(lookup("al").unwrap().index_at(0.3).is_err());
        assert!(lookup("al").unwrap().index_at(f64::NAN).is_err());
        assert!(
            lookup("ti").unwrap().index_at(0.35).is_ok()
                && lookup("ti").unwrap().index_at(1.0).is_ok()
        );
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

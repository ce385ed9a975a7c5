//! Gauss–Legendre rules for the azimuthal integrals of the dictionary (see
//! [`super::dictionary::Dictionary::azimuthal_transforms`]).
//!
//! Nodes by Newton's method on the three-term recurrence of the Legendre polynomials, started
//! from Tricomi's approximation; accurate to ~1e-15 for the sizes used here (≤ 1024).

use std::sync::OnceLock;

/// An n-point rule on [−1, 1]: `∫ f ≈ Σ w_i f(x_i)`.
#[derive(Clone, Debug)]
pub struct Rule {
    pub nodes: Vec<f64>,
    pub weights: Vec<f64>,
}

impl Rule {
    /// The n-point Gauss–Legendre rule.
    ///
    /// # Panics
    /// If `n == 0`.
    pub fn gauss_legendre(n: usize) -> Rule {
        assert!(n > 0, "a quadrature rule needs at least one node");
        let mut nodes = vec![0.0; n];
        let mut weights = vec![0.0; n];
        let nf = n as f64;
        for i in 0..n.div_ceil(2) {
            let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (nf + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                let (p, d) = legendre(n, x);
                dp = d;
                let step = p / d;
                x -= step;
                if step.abs() < 1e-16 {
                    break;
                }
            }
            let (_, d) = legendre(n, x);
            dp = if d.is_finite() { d } else { dp };
            let w = 2.0 / ((1.0 - x * x) * dp * dp);
            nodes[i] = -x;
            nodes[n - 1 - i] = x;
            weights[i] = w;
            weights[n - 1 - i] = w;
        }
        if n % 2 == 1 {
            nodes[n / 2] = 0.0;
        }
        Rule { nodes, weights }
    }
}

/// `(P_n(x), P_n'(x))` by the three-term recurrence.
fn legendre(n: usize, x: f64) -> (f64, f64) {
    let (mut p0, mut p1) = (1.0, x);
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    if n == 0 {
        return (1.0, 0.0);
    }
    let d = n as f64 * (x * p1 - p0) / (x * x - 1.0);
    (p1, d)
}

/// Rule sizes kept ready; a request gets the smallest that is large enough.
const SIZES: [usize; 16] = [
    8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024, 1536,
];

/// The smallest cached Gauss–Legendre rule with at least `n` nodes (the largest if none is).
pub fn rule_with_at_least(n: usize) -> &'static Rule {
    static RULES: OnceLock<Vec<Rule>> = OnceLock::new();
    let rules = RULES.get_or_init(|| SIZES.iter().map(|&s| Rule::gauss_legendre(s)).collect());
    let i = SIZES.partition_point(|&s| s < n).min(SIZES.len() - 1);
    &rules[i]
}

/// Nodes a Gauss–Legendre rule needs for `∫ e^{iφ(x)} g(x) dx` over [−1, 1] with g linear and
/// |φ'| ≤ `c`: the Legendre coefficients of e^{icx} are spherical Bessel values j_m(c), which
/// fall off super-exponentially for m > c + O(c^{1/3}); n nodes integrate degree 2n − 1 exactly.
pub fn nodes_for_bandwidth(c: f64) -> usize {
    let c = c.abs();
    ((c + 8.0 * c.cbrt()) / 2.0).ceil() as usize + 16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_integrate_polynomials_and_oscillations() {
        for n in [1usize, 2, 5, 8, 33, 256, 1024] {
            let r = Rule::gauss_legendre(n);
            let sum: f64 = r.weights.iter().sum();
            assert!((sum - 2.0).abs() < 1e-13, "n {n}: weights sum {sum}");
            // Degree 2n − 1 exactly: ∫ x^{2m} = 2/(2m+1).
            let m = (2 * n - 1) / 2;
            let got: f64 = r
                .nodes
                .iter()
                .zip(&r.weights)
                .map(|(x, w)| w * x.powi(2 * m as i32))
                .sum();
            let want = 2.0 / (2 * m + 1) as f64;
            assert!((got - want).abs() < 1e-12, "n {n}: {got} vs {want}");
        }
        // ∫ cos(c x) dx = 2 sin(c)/c with the node count of `nodes_for_bandwidth`.
        for c in [0.0, 1.0, 30.0, 400.0, 1500.0] {
            let r = rule_with_at_least(nodes_for_bandwidth(c));
            let got: f64 = r
                .nodes
                .iter()
                .zip(&r.weights)
                .map(|(x, w)| w * (c * x).cos())
                .sum();
            let want = if c == 0.0 { 2.0 } else { 2.0 * c.sin() / c };
            assert!((got - want).abs() < 1e-12, "c {c}: {got} vs {want}");
        }
    }
}

//! Orthogonal polynomial dictionaries on the state box: `z(x) = [x, g(x)]` with
//! `g_α(x) = Π_i p_{α_i}(u_i)`, `u_i = 2 (x_i − lo_i) / (hi_i − lo_i) − 1 ∈ [−1, 1]`.
//!
//! `p_n` is the Legendre polynomial `P_n` scaled to unit norm under the uniform weight on
//! `[−1, 1]` (`√(2n + 1) P_n`, so `∫ p_m p_n du / 2 = δ_mn`), or the Chebyshev polynomial
//! `T_n` (orthogonal under `1/√(1 − u²)`). Either makes the columns far better conditioned
//! than monomials of the same degree: on the pendulum's samples at total degree 17,
//! cond(Z) is 1.7e7 with Legendre polynomials where monomials of the raw states give 8.5e14
//! (measured; docs/results/accuracy.md).
//!
//! A coordinate that is an angle (`PolynomialSpec::angles`) takes the trigonometric family
//! instead, on the angle itself rather than the box: `t_0 = 1`, `t_{2j−1} = √2 cos(j θ)`,
//! `t_{2j} = √2 sin(j θ)`, orthonormal under the uniform weight on a period, so the lift is
//! `2π`-periodic in that coordinate (a pendulum that swings over the top stays in the
//! dictionary's domain). Its index `k` counts the functions, and the total degree counts
//! them like polynomial degrees.
//!
//! The multi-indices `α` are those of total degree `|α| ≤ p` or of the hyperbolic cross
//! `Π (α_i + 1) ≤ p + 1`, less the `d` of degree one in a single coordinate: those are
//! affine in `x`, which the dictionary already holds with the constant `α = 0`, so keeping
//! them would make `Z` exactly rank deficient (an angle's `t_1 = √2 cos θ` is kept: it is
//! not affine). Total degree `p` in `d` states gives
//! `C(p + d, d)` observables in all, as a monomial EDMD of degree `p` with the constant.

use serde_json::json;

use crate::error::{Error, Result};
use crate::observables::{Observables, MAX_STATE_DIM};
use crate::system::Interval;

/// Largest degree a [`PolynomialDictionary`] accepts (the recurrences stay exact to
/// rounding far beyond it; the limit keeps the dictionary's size sane).
pub const MAX_DEGREE: usize = 64;

/// Largest number of observables a [`PolynomialDictionary`] builds.
pub const MAX_TERMS: usize = 20_000;

// The error messages spell these limits out.
const _: () = assert!(MAX_DEGREE == 64 && MAX_TERMS == 20_000 && MAX_STATE_DIM == 32);

/// The univariate family of a polynomial dictionary (defined with the lifts' vocabulary,
/// [`crate::observables::ShaderLift`], which names it).
pub use crate::observables::PolyBasis;

crate::choice! {
    /// Which multi-indices of degree up to `p` a polynomial dictionary holds.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum IndexSet: "index set" {
        /// Total degree: |alpha| <= p.
        #[default]
        Total = "total",
        /// Hyperbolic cross: prod (alpha_i + 1) <= p + 1 (few mixed terms, high pure degrees).
        Hyperbolic = "hyperbolic",
    }
}

/// A polynomial dictionary as a command describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct PolynomialSpec {
    pub basis: PolyBasis,
    pub degree: usize,
    pub index_set: IndexSet,
    /// The coordinates that are angles, bit `i` for coordinate `i` (module docs).
    #[serde(serialize_with = "serialize_angles")]
    pub angles: u32,
}

/// The angle coordinates as the list of their indices.
fn serialize_angles<S: serde::Serializer>(
    bits: &u32,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    use serde::Serialize;
    angle_list(*bits).serialize(s)
}

/// The indices of the set bits of `bits`.
pub fn angle_list(bits: u32) -> Vec<usize> {
    (0..32).filter(|i| bits >> i & 1 == 1).collect()
}

impl PolynomialSpec {
    /// Legendre polynomials of total degree up to `degree`.
    pub fn legendre(degree: usize) -> Self {
        Self {
            basis: PolyBasis::Legendre,
            degree,
            index_set: IndexSet::Total,
            angles: 0,
        }
    }

    /// The same with the coordinates `angles` (indices) taken as angles.
    pub fn with_angles(self, angles: &[usize]) -> Result<Self> {
        let mut bits = 0u32;
        for &i in angles {
            if i >= MAX_STATE_DIM {
                return Err(Error::invalid("angle coordinate", i, "0 to 31"));
            }
            bits |= 1 << i;
        }
        Ok(Self {
            angles: bits,
            ..self
        })
    }
}

/// `z(x) = [x, g_α(x) for α in the index set]` (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PolynomialDictionary {
    spec: PolynomialSpec,
    lo: Vec<f64>,
    /// `2 / (hi − lo)`.
    scale: Vec<f64>,
    /// Multi-indices, row-major (`d` per term), in graded order.
    alphas: Vec<u8>,
}

impl PolynomialDictionary {
    /// The dictionary of `spec` on the box `bounds`.
    pub fn new(bounds: &[Interval], spec: PolynomialSpec) -> Result<Self> {
        let d = bounds.len();
        if d == 0 || d > MAX_STATE_DIM {
            return Err(Error::invalid(
                "polynomial dictionary state dimension",
                d,
                "1 to 32",
            ));
        }
        if spec.degree < 2 || spec.degree > MAX_DEGREE {
            return Err(Error::invalid(
                "polynomial degree",
                spec.degree,
                "2 to 64 (degree 1 is the state itself)",
            ));
        }
        if let Some(b) = bounds
            .iter()
            .find(|b| !(b.lo.is_finite() && b.hi.is_finite() && b.hi > b.lo))
        {
            return Err(Error::invalid(
                "polynomial dictionary box",
                format!("[{}, {}]", b.lo, b.hi),
                "finite bounds with lo < hi",
            ));
        }
        if spec.angles >> d != 0 {
            return Err(Error::Config(format!(
                "angle coordinates {:?}: the state has {d} coordinates (0 to {})",
                angle_list(spec.angles),
                d - 1
            )));
        }
        let alphas = multi_indices(d, spec)?;
        Ok(Self {
            spec,
            lo: bounds.iter().map(|b| b.lo).collect(),
            scale: bounds.iter().map(|b| 2.0 / b.width()).collect(),
            alphas,
        })
    }

    /// What it was built from.
    pub fn spec(&self) -> PolynomialSpec {
        self.spec
    }

    /// Lower box corner and `2 / (hi − lo)` per coordinate (the map onto [-1, 1]).
    pub fn normalisation(&self) -> (&[f64], &[f64]) {
        (&self.lo, &self.scale)
    }

    /// The dictionary of a saved model: `spec` with the normalisation as it was
    /// ([`PolynomialDictionary::normalisation`]), so that it lifts bit for bit as the one
    /// saved.
    pub fn from_normalisation(spec: PolynomialSpec, lo: Vec<f64>, scale: Vec<f64>) -> Result<Self> {
        if lo.len() != scale.len()
            || lo.iter().chain(&scale).any(|v| !v.is_finite())
            || scale.iter().any(|s| *s <= 0.0)
        {
            return Err(Error::invalid(
                "polynomial normalisation",
                format!("{} lower corners and {} scales", lo.len(), scale.len()),
                "as many of each, finite, scales > 0",
            ));
        }
        // The checks of `new` (dimension, degree, angles) on a box of the same dimension.
        let unit = vec![Interval { lo: -1.0, hi: 1.0 }; lo.len()];
        let alphas = Self::new(&unit, spec)?.alphas;
        Ok(Self {
            spec,
            lo,
            scale,
            alphas,
        })
    }

    /// Number of polynomial observables (the constant included, the state excluded).
    pub fn count(&self) -> usize {
        self.alphas.len() / self.lo.len()
    }

    /// The multi-indices, one slice of `d` per polynomial observable, in order.
    pub fn multi_indices(&self) -> impl Iterator<Item = &[u8]> {
        self.alphas.chunks_exact(self.lo.len())
    }
}

/// The multi-indices of `spec` in `d` variables, graded (by total degree, then the first
/// entries largest first), without the `d` unit vectors.
fn multi_indices(d: usize, spec: PolynomialSpec) -> Result<Vec<u8>> {
    let p = spec.degree;
    // Total degree p in d variables has C(p + d, d) multi-indices (the count is checked
    // before any is listed); the hyperbolic cross is a subset of it, far smaller, and
    // its enumeration is pruned by the product bound.
    let total_count = (1..=d).fold(1.0f64, |acc, i| acc * (p + i) as f64 / i as f64);
    if spec.index_set == IndexSet::Total && total_count - d as f64 > MAX_TERMS as f64 {
        return Err(Error::invalid(
            "polynomial dictionary size",
            format!("{total_count:.0} terms (total degree {p} in {d} states)"),
            "at most 20000 terms: a lower degree, or the hyperbolic cross",
        ));
    }
    let mut out: Vec<Vec<usize>> = Vec::new();
    let mut a = vec![0usize; d];
    visit(spec, &mut a, 0, 0, 1, &mut out);
    // Degree one in a single coordinate is affine in it, unless the coordinate is an angle.
    out.retain(|a| {
        a.iter().sum::<usize>() != 1
            || a.iter()
                .enumerate()
                .any(|(i, &k)| k == 1 && spec.angles >> i & 1 == 1)
    });
    out.sort_by(|x, y| {
        let (sx, sy) = (x.iter().sum::<usize>(), y.iter().sum::<usize>());
        sx.cmp(&sy).then_with(|| y.cmp(x))
    });
    if out.len() > MAX_TERMS {
        return Err(Error::invalid(
            "polynomial dictionary size",
            format!("{} terms (degree {p} in {d} states)", out.len()),
            "at most 20000 terms: a lower degree",
        ));
    }
    Ok(out
        .into_iter()
        .flat_map(|a| a.into_iter().map(|k| k as u8))
        .collect())
}

/// Every multi-index of `spec` from coordinate `at` on, given the sum and the product of
/// `Π (α_i + 1)` of the coordinates before it.
fn visit(
    spec: PolynomialSpec,
    a: &mut [usize],
    at: usize,
    sum: usize,
    prod: usize,
    out: &mut Vec<Vec<usize>>,
) {
    if at == a.len() {
        out.push(a.to_vec());
        return;
    }
    let p = spec.degree;
    for k in 0..=p - sum {
        let fits = match spec.index_set {
            IndexSet::Total => true,
            IndexSet::Hyperbolic => prod * (k + 1) <= p + 1,
        };
        if !fits {
            break;
        }
        a[at] = k;
        visit(spec, a, at + 1, sum + k, prod * (k + 1), out);
    }
    a[at] = 0;
}

/// `t_0(θ) .. t_n(θ)` of the trigonometric family into `out` (`n + 1` values): `1, √2 cos θ,
/// √2 sin θ, √2 cos 2θ, …`, by the angle-addition recurrence.
#[inline]
fn trigonometric(theta: f64, out: &mut [f64]) {
    out[0] = 1.0;
    let (s1, c1) = theta.sin_cos();
    let (mut s, mut c) = (0.0f64, 1.0f64);
    let mut k = 1;
    while k < out.len() {
        (s, c) = (s * c1 + c * s1, c * c1 - s * s1);
        out[k] = std::f64::consts::SQRT_2 * c;
        if k + 1 < out.len() {
            out[k + 1] = std::f64::consts::SQRT_2 * s;
        }
        k += 2;
    }
}

/// `p_0(u) .. p_n(u)` of `basis` into `out` (`n + 1` values).
#[inline]
fn univariate(basis: PolyBasis, u: f64, out: &mut [f64]) {
    let n = out.len();
    out[0] = 1.0;
    if n == 1 {
        return;
    }
    out[1] = u;
    match basis {
        PolyBasis::Legendre => {
            // (k + 1) P_{k+1} = (2k + 1) u P_k − k P_{k−1}, then scaled by √(2k + 1).
            for k in 1..n - 1 {
                let kf = k as f64;
                out[k + 1] = ((2.0 * kf + 1.0) * u * out[k] - kf * out[k - 1]) / (kf + 1.0);
            }
            for (k, v) in out.iter_mut().enumerate().skip(1) {
                *v *= (2.0 * k as f64 + 1.0).sqrt();
            }
        }
        PolyBasis::Chebyshev => {
            for k in 1..n - 1 {
                out[k + 1] = 2.0 * u * out[k] - out[k - 1];
            }
        }
    }
}

impl Observables for PolynomialDictionary {
    fn state_dim(&self) -> usize {
        self.lo.len()
    }
    fn dim(&self) -> usize {
        self.lo.len() + self.count()
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        let d = self.lo.len();
        let width = self.spec.degree + 1;
        let mut table = [0.0f64; MAX_STATE_DIM * (MAX_DEGREE + 1)];
        for i in 0..d {
            let row = &mut table[i * width..(i + 1) * width];
            if self.spec.angles >> i & 1 == 1 {
                trigonometric(x[i], row);
            } else {
                let u = (x[i] - self.lo[i]) * self.scale[i] - 1.0;
                univariate(self.spec.basis, u, row);
            }
        }
        z[..d].copy_from_slice(x);
        for (zj, a) in z[d..].iter_mut().zip(self.alphas.chunks_exact(d)) {
            let mut v = 1.0;
            for (i, &k) in a.iter().enumerate() {
                if k > 0 {
                    v *= table[i * width + k as usize];
                }
            }
            *zj = v;
        }
    }
    fn describe(&self) -> serde_json::Value {
        json!({
            "kind": "polynomial",
            "basis": self.spec.basis,
            "degree": self.spec.degree,
            "index_set": self.spec.index_set,
            "angles": angle_list(self.spec.angles),
            "count": self.count(),
        })
    }
    fn shader_lift(&self) -> Option<crate::observables::ShaderLift<'_>> {
        Some(crate::observables::ShaderLift::Polynomial {
            basis: self.spec.basis,
            lo: &self.lo,
            scale: &self.scale,
            angles: self.spec.angles,
            alphas: &self.alphas,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dict(d: usize, spec: PolynomialSpec) -> PolynomialDictionary {
        let bounds = vec![Interval::new(-1.0, 1.0); d];
        PolynomialDictionary::new(&bounds, spec).unwrap()
    }

    fn binomial(n: usize, k: usize) -> usize {
        (0..k).fold(1, |acc, i| acc * (n - i) / (i + 1))
    }

    /// An angle coordinate takes 1, √2 cos kθ, √2 sin kθ: orthonormal under the uniform
    /// weight on a period (the rectangle rule on N points integrates trigonometric
    /// polynomials of degree < N exactly: to rounding, 1e-14), 2π-periodic, and its first
    /// function kept (not affine).
    #[test]
    fn angle_coordinates_take_an_orthonormal_periodic_trigonometric_family() {
        let spec = PolynomialSpec::legendre(6).with_angles(&[0]).unwrap();
        let bounds = [Interval::new(-3.1, 3.1), Interval::new(-2.0, 2.0)];
        let dct = PolynomialDictionary::new(&bounds, spec).unwrap();
        // Total degree 6 in 2 coordinates, less only the θ̇ unit index: C(8, 2) − 1.
        assert_eq!(dct.count(), binomial(8, 2) - 1);
        let mut t = [0.0; 7];
        let n = 64;
        let mut gram = [[0.0f64; 7]; 7];
        for j in 0..n {
            let theta = -std::f64::consts::PI + 2.0 * std::f64::consts::PI * j as f64 / n as f64;
            trigonometric(theta, &mut t);
            for a in 0..7 {
                for b in 0..7 {
                    gram[a][b] += t[a] * t[b] / n as f64;
                }
            }
        }
        for (a, row) in gram.iter().enumerate() {
            for (b, &g) in row.iter().enumerate() {
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((g - want).abs() < 1e-14, "<t_{a}, t_{b}> = {g}");
            }
        }
        trigonometric(0.7, &mut t);
        let s2 = std::f64::consts::SQRT_2;
        for (k, want) in [
            (1, (0.7f64).cos()),
            (2, (0.7f64).sin()),
            (5, (2.1f64).cos()),
            (6, (2.1f64).sin()),
        ] {
            assert!((t[k] - s2 * want).abs() < 1e-15, "t_{k}");
        }
        // The lift is periodic in θ (the state itself, z's first rows, is not).
        let (mut z1, mut z2) = (vec![0.0; dct.dim()], vec![0.0; dct.dim()]);
        dct.lift(&[1.2, 0.4], &mut z1);
        dct.lift(&[1.2 + 2.0 * std::f64::consts::PI, 0.4], &mut z2);
        let off = z1[2..]
            .iter()
            .zip(&z2[2..])
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(off < 1e-13, "{off:e}");
        // cos θ alone is kept; θ̇'s degree-one term is not (it is the state).
        assert!(dct.multi_indices().any(|a| a == [1, 0]));
        assert!(!dct.multi_indices().any(|a| a == [0, 1]));
        // An angle outside the state is an error.
        let bad = PolynomialSpec::legendre(4).with_angles(&[2]).unwrap();
        assert!(PolynomialDictionary::new(&bounds, bad).is_err());
        assert!(PolynomialSpec::legendre(4).with_angles(&[40]).is_err());
    }

    #[test]
    fn total_degree_has_the_monomial_count_less_the_linear_terms() {
        for (d, p) in [(1, 5), (2, 17), (3, 6), (6, 3)] {
            let dct = dict(d, PolynomialSpec::legendre(p));
            assert_eq!(dct.dim(), binomial(p + d, d), "d {d} p {p}");
            assert!(dct
                .multi_indices()
                .all(|a| a.iter().map(|&k| k as usize).sum::<usize>() != 1));
        }
        // The hyperbolic cross of 2 variables at p = 3: (0,0), (2,0), (3,0), (1,1), (0,2), (0,3).
        let h = dict(
            2,
            PolynomialSpec {
                index_set: IndexSet::Hyperbolic,
                ..PolynomialSpec::legendre(3)
            },
        );
        assert_eq!(h.count(), 6);
    }

    /// Gauss–Legendre quadrature with enough nodes to be exact for the products: the
    /// scaled Legendre polynomials are orthonormal under `du / 2`, the Chebyshev ones
    /// orthogonal under `du / (π √(1 − u²))` (Gauss–Chebyshev nodes), to 1e-13.
    #[test]
    fn the_univariate_bases_are_orthogonal_under_their_weights() {
        let n = 12;
        // Gauss–Legendre nodes by Newton on P_40 (exact for degree ≤ 79).
        let q = 40;
        // (P_q(u), P_q'(u)) by the three-term recurrence.
        let p_q = |u: f64| {
            let (mut p0, mut p1) = (1.0, u);
            for k in 1..q {
                let kf = k as f64;
                let p2 = ((2.0 * kf + 1.0) * u * p1 - kf * p0) / (kf + 1.0);
                p0 = p1;
                p1 = p2;
            }
            (p1, q as f64 * (u * p1 - p0) / (u * u - 1.0))
        };
        let mut nodes = Vec::new();
        for i in 0..q {
            let mut u = (std::f64::consts::PI * (i as f64 + 0.75) / (q as f64 + 0.5)).cos();
            for _ in 0..100 {
                let (p, dp) = p_q(u);
                u -= p / dp;
            }
            let (_, dp) = p_q(u);
            nodes.push((u, 2.0 / ((1.0 - u * u) * dp * dp)));
        }
        let mut v = vec![0.0; n];
        let mut gram = vec![0.0; n * n];
        for &(u, w) in &nodes {
            univariate(PolyBasis::Legendre, u, &mut v);
            for i in 0..n {
                for j in 0..n {
                    gram[i * n + j] += 0.5 * w * v[i] * v[j];
                }
            }
        }
        for i in 0..n {
            for j in 0..n {
                let e = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (gram[i * n + j] - e).abs() < 1e-13,
                    "legendre ({i},{j}) {}",
                    gram[i * n + j]
                );
            }
        }
        // Gauss–Chebyshev: nodes cos((2k + 1) π / 2q), equal weights 1/q.
        gram.iter_mut().for_each(|g| *g = 0.0);
        for k in 0..q {
            let u = (std::f64::consts::PI * (2 * k + 1) as f64 / (2 * q) as f64).cos();
            univariate(PolyBasis::Chebyshev, u, &mut v);
            for i in 0..n {
                for j in 0..n {
                    gram[i * n + j] += v[i] * v[j] / q as f64;
                }
            }
        }
        for i in 0..n {
            for j in 0..n {
                let e = match (i, j) {
                    (0, 0) => 1.0,
                    _ if i == j => 0.5,
                    _ => 0.0,
                };
                assert!(
                    (gram[i * n + j] - e).abs() < 1e-13,
                    "chebyshev ({i},{j}) {}",
                    gram[i * n + j]
                );
            }
        }
    }

    #[test]
    fn the_lift_is_the_product_of_univariate_polynomials_on_the_scaled_box() {
        let bounds = [Interval::new(0.0, 4.0), Interval::new(-3.0, -1.0)];
        let dct = PolynomialDictionary::new(&bounds, PolynomialSpec::legendre(4)).unwrap();
        let x = [3.0, -2.5];
        let u = [0.5, -0.5];
        let p = |n: usize, u: f64| -> f64 {
            let raw = match n {
                0 => 1.0,
                1 => u,
                2 => 0.5 * (3.0 * u * u - 1.0),
                3 => 0.5 * (5.0 * u * u * u - 3.0 * u),
                4 => (35.0 * u.powi(4) - 30.0 * u * u + 3.0) / 8.0,
                _ => unreachable!(),
            };
            raw * (2.0 * n as f64 + 1.0).sqrt()
        };
        let mut z = vec![0.0; dct.dim()];
        dct.lift(&x, &mut z);
        assert_eq!(&z[..2], &x);
        for (zj, a) in z[2..].iter().zip(dct.multi_indices()) {
            let want = p(a[0] as usize, u[0]) * p(a[1] as usize, u[1]);
            assert!((zj - want).abs() < 1e-14, "{a:?}: {zj} vs {want}");
        }
    }

    #[test]
    fn bad_specs_are_clear_errors() {
        let b = [Interval::new(-1.0, 1.0)];
        for p in [0, 1, MAX_DEGREE + 1] {
            assert!(PolynomialDictionary::new(&b, PolynomialSpec::legendre(p)).is_err());
        }
        let flat = [Interval::new(1.0, 1.0)];
        assert!(PolynomialDictionary::new(&flat, PolynomialSpec::legendre(3)).is_err());
        let wide = vec![Interval::new(-1.0, 1.0); 12];
        let err = PolynomialDictionary::new(&wide, PolynomialSpec::legendre(20)).unwrap_err();
        assert!(err.to_string().contains("hyperbolic"), "{err}");
    }
}

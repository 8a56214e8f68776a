//! Stable Koopman matrices: `ρ(A) ≤ ρ_max`, so that linear rollouts `z_t = A^t z_0` (the
//! ones model-predictive control uses) cannot diverge.
//!
//! - [`Stabilize::Schur`]: the projection in the real Schur form. `A = U T Uᵀ` with `U`
//!   orthogonal and `T` quasi-upper-triangular (1×1 blocks for real eigenvalues, 2×2 for
//!   complex pairs); every diagonal block whose eigenvalues exceed `ρ_max` in modulus is
//!   scaled back to `ρ_max` (a 1×1 block to `±ρ_max`, a 2×2 block by `ρ_max / |λ|`), the
//!   rest of `T` is kept, and `A' = U T' Uᵀ`. Only orthogonal transforms, so it is as well
//!   conditioned as the eigenvalue problem allows, and a stable `A` is returned unchanged.
//! - [`Stabilize::Lstsq`]: the least-squares fit under the constraint — `min_A Σ_j |T a_j −
//!   c_j|²` (Eq. 15 on the training pairs, exact from the factor) over `ρ(A) ≤ ρ_max` — by
//!   accelerated projected gradient with the Schur projection as the projection (the
//!   constraint set is not convex, so the iterate of lowest error is kept, the projected
//!   solve itself included). A projected-gradient equivalent of the stable least squares of
//!   Mamakoukas, Abraham & Murphey (T-RO 2023, the paper's \[18\]).
//! - [`Stabilize::Norm`]: the same least squares over `‖A‖₂ ≤ ρ_max`, a convex set (its
//!   projection clips the singular values), so the projected gradient converges to the
//!   constrained optimum. A contraction has no transient growth either (`‖A^t‖ ≤ ρ^t`),
//!   which bounds what spectral stability does not: exact least-squares Koopman matrices
//!   are strongly non-normal (docs/results/varpro.md: `‖A^10‖₂ = 4e5` at `ρ = 1`).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::factor::{Factor, OneStep};
use super::spectral_radius;
use crate::error::{ensure_finite, Error, Result};

crate::choice! {
    /// How a fitted `A` is made stable.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum Stabilize: "stabilisation" {
        /// Leave `A` as fitted.
        #[default]
        None = "none",
        /// The real-Schur projection.
        Schur = "schur",
        /// Constrained least squares (projected gradient from the Schur projection).
        Lstsq = "lstsq",
        /// Least squares under `‖A‖₂ ≤ rho_max` (a contraction: `|A^t z| ≤ rho_max^t |z|`,
        /// so no transient growth either); convex, projected gradient onto the norm ball.
        Norm = "norm",
    }
}

/// Settings of [`stabilize`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StabilizeOptions {
    pub method: Stabilize,
    /// Largest eigenvalue modulus allowed.
    pub rho_max: f64,
    /// Projected-gradient iterations of `lstsq`.
    pub iterations: usize,
}

impl Default for StabilizeOptions {
    fn default() -> Self {
        Self {
            method: Stabilize::None,
            rho_max: 1.0,
            iterations: 100,
        }
    }
}

impl StabilizeOptions {
    /// Checks `0 < rho_max` (finite).
    pub fn check(&self) -> Result<()> {
        if !(self.rho_max.is_finite() && self.rho_max > 0.0) {
            return Err(Error::invalid(
                "stabilize.rho_max",
                self.rho_max,
                "a finite number > 0",
            ));
        }
        Ok(())
    }
}

/// A stabilised `A` and what it cost.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Stabilized {
    #[serde(skip)]
    pub a: DMatrix<f64>,
    pub method: Stabilize,
    pub rho_max: f64,
    pub rho_before: f64,
    pub rho_after: f64,
    /// Eigenvalues moved onto the circle `ρ_max` (counted with multiplicity); for
    /// [`Stabilize::Norm`], the singular values clipped.
    pub moved: usize,
    /// One-step training errors (exact from the factor) of the fitted and the stable `A`.
    pub before: OneStep,
    pub after: OneStep,
    /// Projected-gradient iterations run (0 for `schur`).
    pub iterations: usize,
}

/// Relative slack allowed above `ρ_max` after the reconstruction `U T' Uᵀ` (rounding of
/// an eigenvalue problem of condition κ moves eigenvalues by ≈ κ ε ‖A‖); beyond it the
/// projection is repeated with a slightly smaller target.
const RHO_SLACK: f64 = 1e-9;

/// Margins below `ρ_max` tried in turn when the reconstruction of a projection lands
/// outside the slack: each projects the previous result again at `ρ_max (1 − margin)`.
const MARGINS: [f64; 8] = [0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3];

/// The real-Schur projection of `a` onto `ρ ≤ rho_max` and the number of eigenvalues
/// moved; `a` itself when it is stable already (to the slack `RHO_SLACK`, so that a
/// projected matrix projects to itself).
///
/// The eigenvalues of `U T' Uᵀ` are those of `T'` only up to `κ ε ‖A‖`, and for a Koopman
/// matrix with large, cancelling coefficients (an RBF dictionary's `‖A‖` is ~1e5) the
/// condition numbers `κ` of its eigenvalues are large enough that one projection can land
/// at `ρ = 1.007`. The projection is then repeated on its own result with the targets of
/// `MARGINS`; if none lands inside, the result of lowest `ρ` is returned and said
/// (`log` warning), and [`Stabilized::rho_after`] reports it as it is.
pub fn schur_project(a: &DMatrix<f64>, rho_max: f64) -> Result<(DMatrix<f64>, usize)> {
    ensure_finite(a.as_slice(), || "the Koopman matrix A".into())?;
    if spectral_radius(a)? <= rho_max * (1.0 + RHO_SLACK) {
        return Ok((a.clone(), 0));
    }
    let mut current = a.clone();
    let mut moved_first = None;
    let mut best: Option<(f64, DMatrix<f64>)> = None;
    for margin in MARGINS {
        let (next, moved) = project_once(&current, rho_max * (1.0 - margin))?;
        moved_first.get_or_insert(moved);
        let reached = spectral_radius(&next)?;
        if reached <= rho_max * (1.0 + RHO_SLACK) {
            return Ok((next, moved_first.unwrap_or(0)));
        }
        if best.as_ref().is_none_or(|b| reached < b.0) {
            best = Some((reached, next.clone()));
        }
        current = next;
    }
    let (reached, a) = best.expect("at least one margin");
    log::warn!(
        "the Schur projection reached spectral radius {reached:.6}, not {rho_max}: A's eigenvalues are too ill-conditioned for the projection to place them exactly"
    );
    Ok((a, moved_first.unwrap_or(0)))
}

fn project_once(a: &DMatrix<f64>, target: f64) -> Result<(DMatrix<f64>, usize)> {
    let n = a.nrows();
    let schur = nalgebra::linalg::Schur::try_new(a.clone(), f64::EPSILON, 100 * n.max(10))
        .ok_or_else(|| Error::LinearAlgebra("the real Schur form of A did not converge".into()))?;
    let (u, mut t) = schur.unpack();
    let mut moved = 0;
    let mut i = 0;
    while i < n {
        if i + 1 < n && t[(i + 1, i)] != 0.0 {
            let (p, q, r, s) = (t[(i, i)], t[(i, i + 1)], t[(i + 1, i)], t[(i + 1, i + 1)]);
            let half = 0.5 * (p + s);
            let det = p * s - q * r;
            let disc = half * half - det;
            let modulus = if disc < 0.0 {
                det.max(0.0).sqrt()
            } else {
                let root = disc.sqrt();
                (half + root).abs().max((half - root).abs())
            };
            if modulus > target {
                let k = target / modulus;
                for (ri, ci) in [(i, i), (i, i + 1), (i + 1, i), (i + 1, i + 1)] {
                    t[(ri, ci)] *= k;
                }
                moved += 2;
            }
            i += 2;
        } else {
            let v = t[(i, i)];
            if v.abs() > target {
                t[(i, i)] = target.copysign(v);
                moved += 1;
            }
            i += 1;
        }
    }
    Ok((&u * t * u.transpose(), moved))
}

/// `a` made stable with `opts`; `factor` (the least-squares problem `a` was solved from)
/// measures the one-step errors and is the objective of `lstsq` and `norm`. `None` keeps `a`
/// as it is (with the report).
pub fn stabilize(a: &DMatrix<f64>, factor: &Factor, opts: StabilizeOptions) -> Result<Stabilized> {
    opts.check()?;
    let rho_before = spectral_radius(a)?;
    let before = factor.one_step(a)?;
    let (stable, moved, iterations) = match opts.method {
        Stabilize::None => (a.clone(), 0, 0),
        Stabilize::Schur => {
            let (s, moved) = schur_project(a, opts.rho_max)?;
            (s, moved, 0)
        }
        Stabilize::Lstsq => {
            let project = |m: &DMatrix<f64>| schur_project(m, opts.rho_max);
            constrained_fit(a, factor, &project, opts.iterations)?
        }
        Stabilize::Norm => {
            let project = |m: &DMatrix<f64>| norm_project(m, opts.rho_max);
            constrained_fit(a, factor, &project, opts.iterations)?
        }
    };
    let after = factor.one_step(&stable)?;
    Ok(Stabilized {
        rho_after: spectral_radius(&stable)?,
        a: stable,
        method: opts.method,
        rho_max: opts.rho_max,
        rho_before,
        moved,
        before,
        after,
        iterations,
    })
}

/// The nearest matrix (Frobenius and 2-norm) with `‖A‖₂ ≤ rho_max`: the singular values
/// above it clipped to it; and how many were. `a` itself when it is within the ball.
pub fn norm_project(a: &DMatrix<f64>, rho_max: f64) -> Result<(DMatrix<f64>, usize)> {
    let svd = super::dense::svd(a, "A")?;
    let moved = svd.s.iter().filter(|&&s| s > rho_max).count();
    if moved == 0 {
        return Ok((a.clone(), 0));
    }
    let mut us = svd.u.clone();
    for (j, &sj) in svd.s.iter().enumerate() {
        us.column_mut(j).scale_mut(sj.min(rho_max));
    }
    Ok((us * svd.v.transpose(), moved))
}

/// A projection onto a constraint set: the projected matrix and how many eigenvalues or
/// singular values it moved (0: the input was feasible, and is returned as it is).
type Projection<'a> = dyn Fn(&DMatrix<f64>) -> Result<(DMatrix<f64>, usize)> + 'a;

/// The least-squares fit of `factor` over the set `project` projects onto, from the
/// projection of `a`: `(A, moved, iterations)`; `a` itself when it is feasible.
fn constrained_fit(
    a: &DMatrix<f64>,
    factor: &Factor,
    project: &Projection<'_>,
    iterations: usize,
) -> Result<(DMatrix<f64>, usize, usize)> {
    let (start, moved) = project(a)?;
    if moved == 0 {
        return Ok((start, 0, 0));
    }
    let (best, its) = projected_gradient(factor, start, project, iterations)?;
    Ok((best, moved, its))
}

/// FISTA with adaptive restart on `E(A) = |T Aᵀ − C|²_F` (the factor's Eq. 15 up to
/// constants), projected by `project`, from the feasible `start`; the feasible iterate of
/// lowest `E` and the iterations run.
fn projected_gradient(
    factor: &Factor,
    start: DMatrix<f64>,
    project: &Projection<'_>,
    iterations: usize,
) -> Result<(DMatrix<f64>, usize)> {
    let t = factor.t().into_owned();
    let c = factor.c().into_owned();
    // ∇E = 2 (A R − Cᵀ T), R = Tᵀ T; Lipschitz constant 2 σ_max(T)².
    let r = t.transpose() * &t;
    let ct_t = c.transpose() * &t;
    let sigma = super::dense::svd(&t, "T (the triangular factor of Z)")?
        .s
        .first()
        .copied()
        .unwrap_or(0.0);
    if !(sigma > 0.0) {
        return Ok((start, 0));
    }
    let step = 1.0 / (2.0 * sigma * sigma);
    let energy = |a: &DMatrix<f64>| (&t * a.transpose() - &c).norm_squared();
    let mut x = start.clone();
    let mut x_prev = start.clone();
    let mut fx = energy(&x);
    let (mut best, mut best_e) = (start, fx);
    let mut momentum = 1.0f64;
    let mut done = 0;
    for _ in 0..iterations {
        let next_m = 0.5 * (1.0 + (1.0 + 4.0 * momentum * momentum).sqrt());
        let y = &x + (&x - &x_prev) * ((momentum - 1.0) / next_m);
        let grad = (&y * &r - &ct_t) * 2.0;
        let (candidate, _) = project(&(y - grad * step))?;
        let fc = energy(&candidate);
        done += 1;
        if fc > fx {
            // Adaptive restart: drop the momentum, step from x itself.
            momentum = 1.0;
            let grad = (&x * &r - &ct_t) * 2.0;
            let (plain, _) = project(&(&x - grad * step))?;
            let fp = energy(&plain);
            x_prev = x.clone();
            if fp < fx {
                x = plain;
                fx = fp;
            }
        } else {
            x_prev = std::mem::replace(&mut x, candidate);
            fx = fc;
            momentum = next_m;
        }
        if fx < best_e {
            best_e = fx;
            best = x.clone();
        }
    }
    Ok((best, done))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `V B V⁻¹` with known eigenvalues: 1.3, −1.1 and 0.75 ± 1i (modulus 1.25) outside
    /// the unit circle, 0.5 and 0.3 ± 0.4i (modulus 0.5) inside.
    fn with_eigenvalues(seed: u64) -> DMatrix<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = 7;
        let mut d = DMatrix::<f64>::zeros(n, n);
        d[(0, 0)] = 1.3;
        d[(1, 1)] = -1.1;
        d[(2, 2)] = 0.5;
        // 0.75 ± 1.0i: modulus 1.25.
        d[(3, 3)] = 0.75;
        d[(3, 4)] = 1.0;
        d[(4, 3)] = -1.0;
        d[(4, 4)] = 0.75;
        // 0.3 ± 0.4i: modulus 0.5.
        d[(5, 5)] = 0.3;
        d[(5, 6)] = 0.4;
        d[(6, 5)] = -0.4;
        d[(6, 6)] = 0.3;
        let v = DMatrix::<f64>::from_fn(n, n, |i, j| {
            rng.random_range(-1.0..1.0) + if i == j { 2.0 } else { 0.0 }
        });
        &v * d * v.try_inverse().unwrap()
    }

    fn sorted_moduli(a: &DMatrix<f64>) -> Vec<f64> {
        let mut m: Vec<f64> = crate::kde::eigenvalues(a)
            .unwrap()
            .iter()
            .map(|e| e[0].hypot(e[1]))
            .collect();
        m.sort_by(|a, b| b.total_cmp(a));
        m
    }

    /// The projection puts the four unstable eigenvalues (1.3, −1.1, a pair of 1.25) on the
    /// circle and leaves the stable ones (0.5, a pair of 0.5) where they were. Tolerance:
    /// the eigenvalues of a 7×7 matrix with a condition-number-10 basis are known to ~1e-12
    /// after the `U T Uᵀ` round trip; 1e-9 is the slack `RHO_SLACK` allows.
    #[test]
    fn the_schur_projection_moves_exactly_the_unstable_eigenvalues() {
        for seed in 0..5 {
            let a = with_eigenvalues(seed);
            let (p, moved) = schur_project(&a, 1.0).unwrap();
            assert_eq!(moved, 4);
            let m = sorted_moduli(&p);
            assert!(m[0] <= 1.0 + 1e-9, "{m:?}");
            for v in &m[..4] {
                assert!((v - 1.0).abs() < 1e-8, "{m:?}");
            }
            for v in &m[4..] {
                assert!((v - 0.5).abs() < 1e-8, "{m:?}");
            }
            // A stable matrix is returned unchanged, bit for bit.
            let (q, moved) = schur_project(&p, 1.0).unwrap();
            assert_eq!(moved, 0);
            assert_eq!(q, p);
            let stable = &a * (0.4 / sorted_moduli(&a)[0]);
            assert_eq!(schur_project(&stable, 1.0).unwrap().0, stable);
        }
    }

    /// On a least-squares problem whose solution is unstable, both methods give ρ ≤ ρ_max,
    /// `lstsq` never costs more one-step error than the projection it starts from, and a
    /// stable solution is left alone.
    #[test]
    fn the_constrained_fit_is_stable_and_no_worse_than_the_projection() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let a_true = with_eigenvalues(2);
        let m = a_true.nrows();
        let n = 500;
        let z = DMatrix::<f64>::from_fn(m, n, |_, _| rng.random_range(-1.0..1.0));
        let noise = DMatrix::<f64>::from_fn(m, n, |_, _| 1e-3 * rng.random_range(-1.0..1.0));
        let zf = &a_true * &z + noise;
        let mut red = crate::kde::QrReducer::new(m, 2, 64).unwrap();
        // Columns are samples: the column-major data are the row-major rows.
        red.push(z.as_slice(), zf.as_slice()).unwrap();
        let factor = red.finish().unwrap();
        let fitted = crate::kde::solve(&factor, crate::kde::KdeOptions::default()).unwrap();
        assert!((fitted.a.clone() - &a_true).amax() < 1e-2);
        let opts = |method| StabilizeOptions {
            method,
            rho_max: 1.0,
            iterations: 200,
        };
        let schur = stabilize(&fitted.a, &factor, opts(Stabilize::Schur)).unwrap();
        let lstsq = stabilize(&fitted.a, &factor, opts(Stabilize::Lstsq)).unwrap();
        for s in [&schur, &lstsq] {
            assert!(s.rho_before > 1.29);
            assert!(s.rho_after <= 1.0 + 1e-9, "{}", s.rho_after);
            assert!(s.after.loss >= s.before.loss);
        }
        assert!(lstsq.after.loss <= schur.after.loss);
        assert!(lstsq.iterations > 0);
        // The norm ball: a contraction (so ρ ≤ ‖A‖₂ ≤ 1 as well), no worse than the plain
        // clipping it starts from, and a costlier constraint than the spectral one.
        let norm = stabilize(&fitted.a, &factor, opts(Stabilize::Norm)).unwrap();
        let s_max = crate::kde::dense::svd(&norm.a, "A").unwrap().s[0];
        assert!(s_max <= 1.0 + 1e-12, "{s_max}");
        assert!(norm.rho_after <= 1.0 + 1e-12);
        let clipped = norm_project(&fitted.a, 1.0).unwrap().0;
        assert!(norm.after.loss <= factor.one_step(&clipped).unwrap().loss);
        assert!(norm.after.loss >= lstsq.after.loss * (1.0 - 1e-9));
        let none = stabilize(&fitted.a, &factor, opts(Stabilize::None)).unwrap();
        assert_eq!(none.a, fitted.a);
        assert_eq!(none.after, none.before);
        // Already stable: unchanged by either method.
        let small = &fitted.a * 0.5;
        let kept = stabilize(&small, &factor, opts(Stabilize::Lstsq)).unwrap();
        assert_eq!(kept.a, small);
        assert_eq!(kept.moved, 0);
        assert!(StabilizeOptions {
            rho_max: 0.0,
            ..opts(Stabilize::Schur)
        }
        .check()
        .is_err());
    }
}

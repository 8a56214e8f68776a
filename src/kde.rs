//! Koopman Direct Encoding with Quasi-Monte Carlo inner products (paper Eqs. 13–14).
//!
//! With `N` pairs `(x_n, F(x_n))` and the lifting `z`,
//!
//! ```text
//! R = (1/N) Σ_n z(x_n) z(x_n)^T,     Q = (1/N) Σ_n z(F(x_n)) z(x_n)^T,     A = Q R^+.
//! ```
//!
//! The box volume of Eqs. 13–14 multiplies `R` and `Q` alike and cancels in `A`. `R` is
//! symmetric positive semi-definite and badly conditioned (cond ~1e9 for 100 RBFs, ~1e14
//! for learned observables), so `R^+` comes from its symmetric eigendecomposition with a
//! cut-off *relative* to the largest eigenvalue: directions with `λ <= rcond · λ_max` are
//! dropped. Machine-epsilon cut-offs give unstable `A` on these problems.

use nalgebra::{DMatrix, DMatrixView, Schur, SymmetricEigen};
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{ensure_finite, Error, Result};
use crate::observables::Observables;

/// Rows lifted and reduced at a time per thread: memory stays `O(chunk · m)`, not `O(N m)`.
const GRAM_CHUNK: usize = 1024;
/// Eigenvalues of `A` reported in the diagnostics (largest modulus first).
const LEADING_EIGENVALUES: usize = 10;

/// QMC Gram matrices `R` and `Q` (means over the samples), with the sample count.
#[derive(Debug, Clone, PartialEq)]
pub struct Gram {
    pub r: DMatrix<f64>,
    pub q: DMatrix<f64>,
    pub n: usize,
}

impl Gram {
    /// Builds a Gram pair from *sums* over `n` samples (divides by `n`).
    pub fn from_sums(r_sum: DMatrix<f64>, q_sum: DMatrix<f64>, n: usize) -> Result<Self> {
        if n == 0 {
            return Err(Error::EmptySampleSet(
                "Gram matrices of zero samples".into(),
            ));
        }
        let inv = 1.0 / n as f64;
        let g = Self {
            r: r_sum * inv,
            q: q_sum * inv,
            n,
        };
        ensure_finite(g.r.as_slice(), || {
            "Gram matrix R (non-finite observables?)".into()
        })?;
        ensure_finite(g.q.as_slice(), || {
            "Gram matrix Q (non-finite observables?)".into()
        })?;
        Ok(g)
    }

    /// Number of observables `m`.
    pub fn dim(&self) -> usize {
        self.r.nrows()
    }
}

struct GramAcc {
    r: DMatrix<f64>,
    q: DMatrix<f64>,
    z: Vec<f64>,
    zf: Vec<f64>,
}

/// Checks that `x` and `fx` are equally many states of `obs`'s dimension, at least one;
/// returns their count. Every [`crate::Compute::gram`] starts here.
pub(crate) fn check_gram_inputs(obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<usize> {
    let d = obs.state_dim();
    if x.len() != fx.len() || !x.len().is_multiple_of(d) {
        return Err(Error::Dimension(format!(
            "Gram inputs: {} and {} values for states of dimension {d}",
            x.len(),
            fx.len()
        )));
    }
    if x.is_empty() {
        return Err(Error::EmptySampleSet(
            "no sample pairs for the Gram matrices".into(),
        ));
    }
    Ok(x.len() / d)
}

/// The CPU reference of the Gram reduction, f64, parallel over chunks of rows.
///
/// `x` and `fx` are row-major states of equal count; each chunk is lifted into
/// `Z^T` (`m × c`, a column per sample) and added as `R += Z^T Z`, `Q += Z'^T Z`.
pub fn gram_cpu(obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
    let (d, m) = (obs.state_dim(), obs.dim());
    let n = check_gram_inputs(obs, x, fx)?;
    let init = || GramAcc {
        r: DMatrix::zeros(m, m),
        q: DMatrix::zeros(m, m),
        z: vec![0.0; GRAM_CHUNK * m],
        zf: vec![0.0; GRAM_CHUNK * m],
    };
    let acc = x
        .par_chunks(GRAM_CHUNK * d)
        .zip(fx.par_chunks(GRAM_CHUNK * d))
        .try_fold(init, |mut acc, (xc, fc)| -> Result<GramAcc> {
            let c = xc.len() / d;
            obs.lift_batch(xc, &mut acc.z[..c * m])?;
            obs.lift_batch(fc, &mut acc.zf[..c * m])?;
            add_rows(&mut acc.r, &mut acc.q, &acc.z[..c * m], &acc.zf[..c * m], m);
            Ok(acc)
        })
        .try_reduce(init, |mut a, b| {
            a.r += b.r;
            a.q += b.q;
            Ok(a)
        })?;
    Gram::from_sums(acc.r, acc.q, n)
}

/// `R += Z^T Z`, `Q += Z'^T Z` for `c` lifted rows stored row-major (`c × m`), i.e. the
/// column-major `Z^T`.
fn add_rows(r: &mut DMatrix<f64>, q: &mut DMatrix<f64>, z: &[f64], zf: &[f64], m: usize) {
    let c = z.len() / m;
    let zt = DMatrixView::from_slice(z, m, c);
    let zft = DMatrixView::from_slice(zf, m, c);
    let zr = zt.transpose();
    r.gemm(1.0, &zt, &zr, 1.0);
    q.gemm(1.0, &zft, &zr, 1.0);
}

/// Checks lifted rows: `z` and `zf` equally many rows of `m` values, at least one, all
/// finite; returns the row count. Every [`crate::Compute::gram_lifted`] starts here.
pub(crate) fn check_lifted_inputs(m: usize, z: &[f64], zf: &[f64]) -> Result<usize> {
    if m == 0 || z.len() != zf.len() || !z.len().is_multiple_of(m) {
        return Err(Error::Dimension(format!(
            "gram_lifted: {} and {} lifted values do not form equal rows of {m}",
            z.len(),
            zf.len()
        )));
    }
    if z.is_empty() {
        return Err(Error::EmptySampleSet(
            "Gram matrices of zero samples".into(),
        ));
    }
    ensure_finite(z, || "lifted states".into())?;
    ensure_finite(zf, || "lifted successor states".into())?;
    Ok(z.len() / m)
}

/// The CPU reference of the Gram reduction of rows lifted already (`z`, `zf`: row-major,
/// `m` values per sample), in the same chunks as [`gram_cpu`].
pub fn gram_lifted_cpu(m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
    let n = check_lifted_inputs(m, z, zf)?;
    let init = || (DMatrix::zeros(m, m), DMatrix::zeros(m, m));
    let (r, q) = z
        .par_chunks(GRAM_CHUNK * m)
        .zip(zf.par_chunks(GRAM_CHUNK * m))
        .fold(init, |(mut r, mut q), (zc, fc)| {
            add_rows(&mut r, &mut q, zc, fc, m);
            (r, q)
        })
        .reduce(init, |(r, q), (r2, q2)| (r + r2, q + q2));
    Gram::from_sums(r, q, n)
}

/// Settings of the KDE solve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KdeOptions {
    /// Relative eigenvalue cut-off of `R^+`, in `[0, 1)`; 0 keeps every positive eigenvalue.
    pub rcond: f64,
}

/// Default relative cut-off.
pub const DEFAULT_RCOND: f64 = 1e-12;

impl Default for KdeOptions {
    fn default() -> Self {
        Self {
            rcond: DEFAULT_RCOND,
        }
    }
}

impl KdeOptions {
    /// Checks `0 <= rcond < 1`.
    pub fn validated(self) -> Result<Self> {
        if self.rcond.is_finite() && (0.0..1.0).contains(&self.rcond) {
            Ok(self)
        } else {
            Err(Error::invalid("rcond", self.rcond, "a number in [0, 1)"))
        }
    }
}

/// What the solve saw and produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diagnostics {
    pub n_samples: usize,
    pub n_observables: usize,
    /// `max |λ(R)| / min |λ(R)|` (infinite when `R` is exactly singular).
    pub cond_r: f64,
    /// Eigen-directions of `R` kept by the cut-off.
    pub rank: usize,
    pub rcond: f64,
    /// Largest and smallest eigenvalue of `R`.
    pub r_eigenvalue_max: f64,
    pub r_eigenvalue_min: f64,
    /// Largest `|λ(A)|`.
    pub spectral_radius: f64,
    /// Eigenvalues of `A` of largest modulus, as `[re, im]`.
    pub leading_eigenvalues: Vec<[f64; 2]>,
}

/// A linear Koopman model `z_{t+1} = A z_t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Koopman {
    pub a: DMatrix<f64>,
    pub diagnostics: Diagnostics,
}

/// `A = Q R^+` with the relative cut-off of `opts`, and its diagnostics.
pub fn solve(gram: &Gram, opts: KdeOptions) -> Result<Koopman> {
    let opts = opts.validated()?;
    let m = gram.dim();
    if gram.q.shape() != (m, m) {
        return Err(Error::Dimension(format!(
            "R is {m}x{m} but Q is {:?}",
            gram.q.shape()
        )));
    }
    let r_sym = (&gram.r + gram.r.transpose()) * 0.5;
    let eig = SymmetricEigen::try_new(r_sym, f64::EPSILON, 0).ok_or_else(|| {
        Error::LinearAlgebra("symmetric eigendecomposition of R did not converge".into())
    })?;
    let lambda = &eig.eigenvalues;
    let l_max = lambda.max();
    let l_min = lambda.min();
    let abs_max = lambda.iter().fold(0.0f64, |a, l| a.max(l.abs()));
    let abs_min = lambda.iter().fold(f64::INFINITY, |a, l| a.min(l.abs()));
    if l_max.is_nan() || l_max <= 0.0 {
        return Err(Error::LinearAlgebra(
            "R has no positive eigenvalue: the observables vanish on the samples".into(),
        ));
    }
    let cut = opts.rcond * l_max;
    let keep: Vec<usize> = (0..m).filter(|&i| lambda[i] > cut).collect();
    // R^+ = V_k diag(1/λ_k) V_k^T, applied as A = (Q V_k) diag(1/λ_k) V_k^T.
    let vk = eig.eigenvectors.select_columns(&keep);
    let mut qv = &gram.q * &vk;
    for (j, &i) in keep.iter().enumerate() {
        qv.column_mut(j).scale_mut(1.0 / lambda[i]);
    }
    let a = qv * vk.transpose();
    ensure_finite(a.as_slice(), || "Koopman matrix A".into())?;
    let eigenvalues = eigenvalues(&a)?;
    let spectral_radius = eigenvalues.first().map_or(0.0, |e| e[0].hypot(e[1]));
    Ok(Koopman {
        diagnostics: Diagnostics {
            n_samples: gram.n,
            n_observables: m,
            cond_r: abs_max / abs_min,
            rank: keep.len(),
            rcond: opts.rcond,
            r_eigenvalue_max: l_max,
            r_eigenvalue_min: l_min,
            spectral_radius,
            leading_eigenvalues: eigenvalues.into_iter().take(LEADING_EIGENVALUES).collect(),
        },
        a,
    })
}

/// Eigenvalues of a square matrix (real Schur form), largest modulus first.
pub fn eigenvalues(a: &DMatrix<f64>) -> Result<Vec<[f64; 2]>> {
    let schur = Schur::try_new(a.clone(), f64::EPSILON, 0)
        .ok_or_else(|| Error::LinearAlgebra("Schur decomposition of A did not converge".into()))?;
    let mut ev: Vec<[f64; 2]> = schur
        .complex_eigenvalues()
        .iter()
        .map(|c| [c.re, c.im])
        .collect();
    ev.sort_by(|x, y| y[0].hypot(y[1]).total_cmp(&x[0].hypot(x[1])));
    Ok(ev)
}

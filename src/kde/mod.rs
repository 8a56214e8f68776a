//! Koopman Direct Encoding with Quasi-Monte Carlo inner products (paper Eqs. 13–14), and
//! the least-squares solve behind every Koopman matrix bkde fits.
//!
//! With `N` pairs `(x_n, F(x_n))` and the lifting `z`, KDE's matrix is the least-squares
//! fit `A = argmin (1/N) Σ_n |A z(x_n) − z(F(x_n))|²`. The paper writes it through the
//! QMC inner products
//!
//! ```text
//! R = (1/N) Σ_n z(x_n) z(x_n)ᵀ,     Q = (1/N) Σ_n z(F(x_n)) z(x_n)ᵀ,     A = Q R⁺
//! ```
//!
//! (the box volume of Eqs. 13–14 multiplies `R` and `Q` alike and cancels). These are the
//! normal equations of the fit: `R = ZᵀZ/N` has the condition number of the lifted data
//! `Z` *squared* (cond(Z) ~1e6–1e15 here, so cond(R) ~1e12–1e30, beyond f64). Two solvers
//! ([`Solver`]) work from the same [`Factor`] of the rows:
//!
//! - [`Solver::Qr`] (default): `Aᵀ = T⁺ C` from a Householder QR of the rows and an SVD of
//!   the triangular `T`, with singular values `σ <= rcond · σ_max` dropped (default
//!   `rcond = max(N, m) ε`, as LAPACK's `gelsd`). Only cond(Z) enters, never its square.
//! - [`Solver::Gram`]: the paper's `A = Q R⁺`, `R⁺` from the symmetric eigendecomposition of
//!   `R` with eigenvalues `λ <= rcond · λ_max` dropped (default `rcond = 1e-12`).
//!
//! Every solve reports what it saw ([`Diagnostics`]): the singular values of `Z`, the cut,
//! the rank kept, cond(Z), the spectral radius of `A`, and the exact one-step training
//! error of `A` from the factor. [`stable`] makes a fitted `A` stable (`ρ(A) ≤ ρ_max`).

pub(crate) mod dense;
mod factor;
pub mod factor_file;
pub mod stable;

use nalgebra::DMatrix;
use serde::Serialize;

pub use dense::{eigenvalues, spectral_radius};
pub use factor::{
    default_block, merge_plan, Factor, MergePlan, OneStep, Partial, QrReducer, Reduced, RowSource,
    Sums, FEWER_OBSERVABLES, MIN_BLOCK,
};

pub use stable::{stabilize, Stabilize, StabilizeOptions, Stabilized};

use crate::error::{ensure_finite, Error, Result};

/// Eigenvalues of `A` reported in the diagnostics (largest modulus first).
const LEADING_EIGENVALUES: usize = 10;

/// Default relative eigenvalue cut-off of the Gram solver.
pub const DEFAULT_GRAM_RCOND: f64 = 1e-12;

crate::choice! {
    /// How `A` is solved from the pairs.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum Solver: "solver" {
        /// Least squares on the rows: QR of `[Z | Z']`, SVD of `T` (conditioning cond(Z)).
        #[default]
        Qr = "qr",
        /// The paper's normal equations `A = Q R⁺` (conditioning cond(Z)²).
        Gram = "gram",
    }
}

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
        Self::from_means(r_sum * inv, q_sum * inv, n)
    }

    /// A Gram pair from the means themselves.
    pub fn from_means(r: DMatrix<f64>, q: DMatrix<f64>, n: usize) -> Result<Self> {
        if n == 0 {
            return Err(Error::EmptySampleSet(
                "Gram matrices of zero samples".into(),
            ));
        }
        // With inputs `R` is `(m + p)²` and `Q` is `m x (m + p)`.
        if !r.is_square() || q.ncols() != r.ncols() || q.nrows() > r.nrows() {
            return Err(crate::error::shape(
                "Gram matrices",
                "R and Q square of one size",
                format!("R {:?}, Q {:?}", r.shape(), q.shape()),
            ));
        }
        ensure_finite(r.as_slice(), || {
            "Gram matrix R (non-finite observables?)".into()
        })?;
        ensure_finite(q.as_slice(), || {
            "Gram matrix Q (non-finite observables?)".into()
        })?;
        Ok(Self { r, q, n })
    }

    /// Number of observables `m`.
    pub fn dim(&self) -> usize {
        self.r.nrows()
    }
}

/// Settings of the KDE solve.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct KdeOptions {
    pub solver: Solver,
    /// Relative cut-off in `[0, 1)`: on the singular values of `Z` for [`Solver::Qr`], on
    /// the eigenvalues of `R` for [`Solver::Gram`]; `None`: the solver's default
    /// ([`KdeOptions::cutoff`]). 0 keeps every non-zero direction.
    pub rcond: Option<f64>,
}

impl KdeOptions {
    /// The default of a solver.
    pub fn new(solver: Solver) -> Self {
        Self {
            solver,
            rcond: None,
        }
    }

    /// Checks `0 <= rcond < 1`.
    pub fn check(&self) -> Result<()> {
        match self.rcond {
            Some(r) if !(r.is_finite() && (0.0..1.0).contains(&r)) => {
                Err(Error::invalid("rcond", r, "a number in [0, 1)"))
            }
            _ => Ok(()),
        }
    }

    /// The relative cut-off for `n` samples of `m` observables: the configured one, else
    /// `max(n, m) ε` for QR (LAPACK `gelsd`'s default) and `1e-12` for the Gram solver.
    pub fn cutoff(&self, n: usize, m: usize) -> f64 {
        self.rcond.unwrap_or(match self.solver {
            Solver::Qr => n.max(m) as f64 * f64::EPSILON,
            Solver::Gram => DEFAULT_GRAM_RCOND,
        })
    }
}

/// What a solve saw and produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diagnostics {
    pub solver: Solver,
    /// How the rows were reduced ([`Factor::reduction`]).
    pub reduction: Reduced,
    pub n_samples: usize,
    pub n_observables: usize,
    /// State dimension `d` (the first `d` observables).
    #[serde(skip)]
    pub n_states: usize,
    /// Inputs `p` of a model `z' = A z + B u` (0: autonomous); the regressors are
    /// `n_observables + n_inputs` and `rank` counts among them.
    pub n_inputs: usize,
    /// The relative cut-off used (qr: on σ(Z); gram: on λ(R)).
    pub rcond: f64,
    /// Directions kept by the cut-off.
    pub rank: usize,
    /// Largest and smallest singular value of `Z / √N` (gram: `√λ(R)`, negative rounding
    /// noise read as 0) and the absolute cut on them.
    pub sigma_max: f64,
    pub sigma_min: f64,
    pub sigma_cut: f64,
    /// `σ_max / σ_min` (infinite when `Z` is exactly rank deficient).
    pub cond_z: f64,
    /// cond(R) as the normal equations see it (qr: `cond(Z)²`; gram: `|λ|_max / |λ|_min`).
    pub cond_r: f64,
    /// Largest `|λ(A)|`.
    pub spectral_radius: f64,
    /// Eigenvalues of `A` of largest modulus, as `[re, im]`.
    pub leading_eigenvalues: Vec<[f64; 2]>,
    /// One-step error of `A` on the training pairs, exact from the factor.
    pub train: OneStep,
}

impl Diagnostics {
    /// What the user should know about this fit (also written to `metrics.json`).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        // With inputs the regressors are [z | u]: m + p unknowns per row.
        let regressors = self.n_observables + self.n_inputs;
        if self.n_samples < regressors {
            let what = if self.n_inputs == 0 {
                format!("{} observables", self.n_observables)
            } else {
                format!(
                    "{} regressors ({} observables and {} input{})",
                    regressors,
                    self.n_observables,
                    self.n_inputs,
                    if self.n_inputs == 1 { "" } else { "s" }
                )
            };
            w.push(format!(
                "under-determined fit: {} samples for {what}, so the data do not determine A (rank {} of {regressors}); raise the sample count",
                self.n_samples, self.rank
            ));
        } else if self.rank < regressors.min(self.n_states + 1) {
            // Enough rows, but they span fewer directions than the state and a constant:
            // repeated or degenerate pairs (200 copies of one pair: rank 1).
            w.push(format!(
                "rank-deficient fit: the {} samples span only {} of the {regressors} regressors' directions at rcond {:.1e}, fewer than the {} state variables and a constant, so the data do not determine A (are the pairs repeated or degenerate?)",
                self.n_samples, self.rank, self.rcond, self.n_states
            ));
        }
        w
    }
}

/// A linear Koopman model `z_{t+1} = A z_t` (`+ B u_t` with inputs) and how it was solved.
#[derive(Debug, Clone, PartialEq)]
pub struct Koopman {
    pub a: DMatrix<f64>,
    /// `m x p`; no columns for an autonomous model.
    pub b: DMatrix<f64>,
    pub diagnostics: Diagnostics,
    /// All singular values of `Z / √N`, non-increasing.
    pub singular_values: Vec<f64>,
}

/// A factor decomposed once for one solver, to be solved at any cut-off (the swap's sweep
/// solves the same problem at several).
pub struct Decomposition<'a> {
    factor: &'a Factor,
    solver: Solver,
    inner: Inner,
}

enum Inner {
    /// `T = U diag(s) Vᵀ`, and `Cᵀ U`.
    Qr {
        s: Vec<f64>,
        v: DMatrix<f64>,
        ct_u: DMatrix<f64>,
    },
    /// `R = V diag(λ) Vᵀ` (λ non-increasing), and `Q V`.
    Gram {
        lambda: Vec<f64>,
        v: DMatrix<f64>,
        q_v: DMatrix<f64>,
    },
}

impl<'a> Decomposition<'a> {
    /// Decomposes `factor` for `solver`.
    pub fn new(factor: &'a Factor, solver: Solver) -> Result<Self> {
        let inner = match solver {
            Solver::Qr => {
                let t = factor.t().into_owned();
                let svd = dense::svd(&t, "T (the triangular factor of Z)")?;
                let ct_u = factor.c().transpose() * &svd.u;
                Inner::Qr {
                    s: svd.s,
                    v: svd.v,
                    ct_u,
                }
            }
            Solver::Gram => {
                let g = factor.gram()?;
                let r_sym = (&g.r + g.r.transpose()) * 0.5;
                let (lambda, v) = dense::symmetric_eigen(&r_sym, "R")?;
                // Non-increasing, as the singular values.
                let order: Vec<usize> = (0..lambda.len()).rev().collect();
                let v = v.select_columns(&order);
                let lambda: Vec<f64> = order.iter().map(|&i| lambda[i]).collect();
                let q_v = &g.q * &v;
                Inner::Gram { lambda, v, q_v }
            }
        };
        Ok(Self {
            factor,
            solver,
            inner,
        })
    }

    /// Singular values of `Z / √N`, non-increasing (gram: from the eigenvalues of `R`).
    pub fn singular_values(&self) -> Vec<f64> {
        match &self.inner {
            Inner::Qr { s, .. } => s.clone(),
            Inner::Gram { lambda, .. } => lambda.iter().map(|l| l.max(0.0).sqrt()).collect(),
        }
    }

    /// `A` with relative cut-off `rcond` (`[0, 1)`).
    pub fn solve(&self, rcond: f64) -> Result<Koopman> {
        KdeOptions {
            solver: self.solver,
            rcond: Some(rcond),
        }
        .check()?;
        let (m, p) = (self.factor.dim(), self.factor.inputs());
        let sv = self.singular_values();
        let sigma_max = sv.first().copied().unwrap_or(0.0);
        let sigma_min = sv.last().copied().unwrap_or(0.0);
        if !(sigma_max > 0.0) {
            return Err(Error::LinearAlgebra(
                "the lifted data Z is zero: the observables vanish on the samples".into(),
            ));
        }
        let (ab, rank, sigma_cut, cond_r) = match &self.inner {
            Inner::Qr { s, v, ct_u } => {
                let cut = rcond * s[0];
                let k = s.iter().take_while(|&&x| x > cut && x > 0.0).count();
                // A = Cᵀ U_k Σ_k⁻¹ V_kᵀ.
                let mut w = ct_u.columns(0, k).into_owned();
                for (j, &sj) in s.iter().take(k).enumerate() {
                    w.column_mut(j).scale_mut(1.0 / sj);
                }
                let a = w * v.columns(0, k).transpose();
                let cond_z = sigma_max / sigma_min;
                (a, k, cut, cond_z * cond_z)
            }
            Inner::Gram { lambda, v, q_v } => {
                let l_max = lambda[0];
                let cut = rcond * l_max;
                let k = lambda.iter().take_while(|&&l| l > cut).count();
                // A = (Q V_k) diag(1/λ_k) V_kᵀ.
                let mut w = q_v.columns(0, k).into_owned();
                for (j, &l) in lambda.iter().take(k).enumerate() {
                    w.column_mut(j).scale_mut(1.0 / l);
                }
                let a = w * v.columns(0, k).transpose();
                let abs_max = lambda.iter().fold(0.0f64, |a, l| a.max(l.abs()));
                let abs_min = lambda.iter().fold(f64::INFINITY, |a, l| a.min(l.abs()));
                (a, k, cut.max(0.0).sqrt(), abs_max / abs_min)
            }
        };
        ensure_finite(ab.as_slice(), || "Koopman matrix A".into())?;
        debug_assert_eq!(ab.shape(), (m, m + p));
        let train = self.factor.one_step(&ab)?;
        let (a, b) = (ab.columns(0, m).into_owned(), ab.columns(m, p).into_owned());
        let eigenvalues = eigenvalues(&a)?;
        let spectral_radius = eigenvalues.first().map_or(0.0, |e| e[0].hypot(e[1]));
        Ok(Koopman {
            diagnostics: Diagnostics {
                solver: self.solver,
                reduction: self.factor.reduction(),
                n_samples: self.factor.n_samples(),
                n_observables: m,
                n_states: self.factor.state_dim(),
                n_inputs: p,
                rcond,
                rank,
                sigma_max,
                sigma_min,
                sigma_cut,
                cond_z: sigma_max / sigma_min,
                cond_r,
                spectral_radius,
                leading_eigenvalues: eigenvalues.into_iter().take(LEADING_EIGENVALUES).collect(),
                train,
            },
            a,
            b,
            singular_values: sv,
        })
    }
}

/// `A` from the factor with the solver and cut-off of `opts`.
pub fn solve(factor: &Factor, opts: KdeOptions) -> Result<Koopman> {
    opts.check()?;
    Decomposition::new(factor, opts.solver)?
        .solve(opts.cutoff(factor.n_samples(), factor.regressors()))
}

//! The least-squares problem of KDE in factored form, and the streamed QR that builds it.
//!
//! KDE fits `A` to the QMC pairs: `min_A (1/N) Σ_n |A z(x_n) − z(F(x_n))|²`. With the
//! lifted rows `Z` (`N x m`, row `n` = `z(x_n)ᵀ`) and `Z'` (row `n` = `z(F(x_n))ᵀ`), the
//! whole problem is captured by the upper-triangular factor of the weighted rows
//!
//! ```text
//! [Z | Z'] / √N = Q_F F,        F = [ T  C ]      (2m x 2m, T and S upper triangular)
//!                                   [ 0  S ]
//! ```
//!
//! From `F` alone: `Aᵀ = T⁺ C` (the least-squares solution, [`super::solve`]); the Gram
//! matrices `R = TᵀT`, `Q = CᵀT` of the normal equations; and the exact one-step error of
//! *any* `A`, column by column, without cancellation:
//!
//! ```text
//! (1/N) Σ_n (A z_n − z'_n)_j² = |T a_j − c_j|² + |s_j|²      (a_j = row j of A)
//! ```
//!
//! The factor is built without forming `ZᵀZ` (whose condition number is cond(Z)², 1e14–1e30
//! here): blocks of rows are factored by Householder QR and the block factors are merged
//! pairwise (stacked and factored again, TSQR) in a fixed binary tree over the global block
//! index, so memory stays `O(m² log N + block · m)` and the result depends only on the rows
//! and the block size, never on the thread count or on how the rows were streamed in.

use faer::Mat;
use nalgebra::{DMatrix, DMatrixView};
use rayon::prelude::*;

use super::dense::{r_factor, to_nalgebra};
use super::Gram;
use crate::error::{ensure_finite, Error, Result};

/// The hint of an out-of-memory error on a factor.
pub const FEWER_OBSERVABLES: &str = " (fewer observables: a smaller dictionary)";

/// Fewest rows per leaf block of the streamed QR ([`default_block`]).
pub const MIN_BLOCK: usize = 4096;

/// Rows per leaf block for `m` observables: `max(4096, 8 m)`. Each merge of two leaves
/// costs a QR of `4m x 2m` (≈ 27 m³ flops) against a leaf's `2 b (2m)²`, so the merges add
/// `3.3 m / b` of the leaves' work (40 % for m = 506 at 4096 rows); larger leaves merge less
/// but leave threads idle when N is small (measured on 2 cores, 36,074 x 506: 1.6–1.75 s
/// at 4096 rows, 1.85 s at 8096; at N = 1e5, 4.5 s against 4.2 s).
pub fn default_block(m: usize) -> usize {
    MIN_BLOCK.max(8 * m)
}

/// The triangular factor `F` of `[Z | Z'] / √N` (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Factor {
    /// `2m x 2m`, upper triangular.
    f: DMatrix<f64>,
    /// Observables `m`.
    m: usize,
    /// Inputs `p`: the regressors are `[z | u]`, `m + p` columns ([`Factor::with_inputs`]).
    p: usize,
    /// State dimension `d` (the first `d` observables are the state).
    d: usize,
    /// Samples `N`.
    n: usize,
    /// How the rows were reduced ([`Factor::reduction`]).
    reduction: Reduced,
}

crate::choice! {
    /// How a [`Factor`]'s rows were reduced, and so how exact it is (`metrics.json`'s
    /// `reduction`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Reduced: "reduction" {
        /// Given as it is ([`Factor::from_matrix`], [`Factor::with_inputs`]).
        Given = "given",
        /// [`QrReducer`]: Householder QR of the f64 rows (exact to rounding).
        Qr = "householder qr of the f64 rows",
        /// [`Factor::from_gram`]: Cholesky of the Gram sums (the normal equations).
        Gram = "cholesky of the augmented gram sums",
        /// The GPU's Gram sums of f32 rows (`--gpu-precision f32` or `df64`), accumulated
        /// in f64 or double-f32, then Cholesky.
        GpuGram = "gram sums of f32 rows on the gpu, cholesky",
        /// The GPU's Gram sums of f64 rows in f64 (`--gpu-precision f64`), then Cholesky:
        /// [`Reduced::Gram`] up to the order of the sums.
        GpuGramF64 = "gram sums of f64 rows on the gpu, cholesky",
    }
}

/// The one-step training errors of a Koopman matrix, from the factor.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct OneStep {
    /// Eq. 15: the mean over samples and all `m` rows of the squared error.
    pub loss: f64,
    /// The same over the `d` state rows only (the re-encoded rollout's one-step error).
    pub state_mse: f64,
}

impl Factor {
    /// A factor from its matrix (`2m x 2m`; the strictly lower triangle must be zero).
    pub fn from_matrix(f: DMatrix<f64>, m: usize, d: usize, n: usize) -> Result<Self> {
        Self::with_inputs(f, m, 0, d, n)
    }

    /// The factor of a model with `p` inputs, `z' = A z + B u`: the regressor rows are
    /// `[z | u]` (`m + p` columns), so `F` is `(2m + p) x (2m + p)`, `T` is
    /// `(m + p) x (m + p)`, `C` is `(m + p) x m` and `[A B]ᵀ = T⁺ C`. `p = 0` is
    /// [`Factor::from_matrix`].
    pub fn with_inputs(f: DMatrix<f64>, m: usize, p: usize, d: usize, n: usize) -> Result<Self> {
        let w = 2 * m + p;
        if f.shape() != (w, w) || m == 0 || d == 0 || d > m {
            return Err(crate::error::shape(
                "least-squares factor",
                format!("{w} x {w} ({m} observables, {d} states, {p} inputs)"),
                format!("{} x {}", f.nrows(), f.ncols()),
            ));
        }
        if n == 0 {
            return Err(Error::EmptySampleSet(
                "a least-squares factor of zero samples".into(),
            ));
        }
        ensure_finite(f.as_slice(), || "the least-squares factor".into())?;
        if (0..w).any(|j| (j + 1..w).any(|i| f[(i, j)] != 0.0)) {
            return Err(Error::LinearAlgebra(
                "a least-squares factor must be upper triangular".into(),
            ));
        }
        Ok(Self {
            f,
            m,
            p,
            d,
            n,
            reduction: Reduced::Given,
        })
    }

    /// The same factor, labelled with how it was reduced.
    pub fn with_reduction(mut self, reduction: Reduced) -> Self {
        self.reduction = reduction;
        self
    }

    /// The factor of this factor's samples and `other`'s together: `[Z | Z']` of both sets
    /// of rows over `√(N₁ + N₂)`, as the QR of `[√N₁ F₁; √N₂ F₂]` (the stacked factors carry
    /// the same Gram sums as the rows: `FᵀF = [Z | Z']ᵀ[Z | Z'] / N`). This is how a streamed
    /// fit grows by appending samples instead of fitting again. Both must be of one shape
    /// and reduced alike.
    pub fn merge(&self, other: &Factor) -> Result<Factor> {
        check_joins(
            "factor to merge",
            (self.m, self.p, self.d, self.reduction),
            (other.m, other.p, other.d, other.reduction),
        )?;
        let n = self.n + other.n;
        let w = self.f.nrows();
        let (a, b) = ((self.n as f64).sqrt(), (other.n as f64).sqrt());
        let stacked = Mat::from_fn(2 * w, w, |i, j| {
            if i < w {
                a * self.f[(i, j)]
            } else {
                b * other.f[(i - w, j)]
            }
        });
        let top = to_nalgebra(r_factor(stacked).as_ref());
        let mut f = DMatrix::<f64>::zeros(w, w);
        let rows = top.nrows().min(w);
        f.view_mut((0, 0), (rows, w))
            .copy_from(&(top.rows(0, rows) / (n as f64).sqrt()));
        Ok(Factor::with_inputs(f, self.m, self.p, self.d, n)?.with_reduction(self.reduction))
    }

    /// How the rows were reduced into this factor (reported with every solve).
    pub fn reduction(&self) -> Reduced {
        self.reduction
    }

    /// The factor of an augmented Gram matrix `G = [Z | Z']ᵀ[Z | Z'] / N` (`2m x 2m`, the
    /// means), by a Cholesky factorisation `G = FᵀF` that gives a zero row for every pivot
    /// below `4 (2m) ε max_i G_ii` (a column dependent on the previous ones, to the
    /// precision of `G`). This is how statistics reduced as sums (a GPU) reach the same
    /// solver; its accuracy is that of `G`, i.e. of the normal equations.
    pub fn from_gram(g: &DMatrix<f64>, m: usize, d: usize, n: usize) -> Result<Self> {
        Self::from_gram_with_inputs(g, m, 0, d, n)
    }

    /// [`Factor::from_gram`] of a model with `p` inputs: `G = [Z | U | Z']ᵀ[Z | U | Z'] / N`
    /// (`2m + p` square).
    pub fn from_gram_with_inputs(
        g: &DMatrix<f64>,
        m: usize,
        p: usize,
        d: usize,
        n: usize,
    ) -> Result<Self> {
        let w = 2 * m + p;
        if g.shape() != (w, w) {
            return Err(crate::error::shape(
                "augmented Gram matrix",
                format!("{w} x {w} ({m} observables, {p} inputs)"),
                format!("{} x {}", g.nrows(), g.ncols()),
            ));
        }
        ensure_finite(g.as_slice(), || "the augmented Gram matrix".into())?;
        let scale = (0..w).map(|i| g[(i, i)]).fold(0.0f64, f64::max);
        let tol = 4.0 * w as f64 * f64::EPSILON * scale;
        let mut f = DMatrix::<f64>::zeros(w, w);
        for k in 0..w {
            let pivot = g[(k, k)] - (0..k).map(|i| f[(i, k)] * f[(i, k)]).sum::<f64>();
            if pivot <= tol {
                continue;
            }
            let r = pivot.sqrt();
            f[(k, k)] = r;
            for j in k + 1..w {
                let dot: f64 = (0..k).map(|i| f[(i, k)] * f[(i, j)]).sum();
                f[(k, j)] = (0.5 * (g[(k, j)] + g[(j, k)]) - dot) / r;
            }
        }
        Ok(Self::with_inputs(f, m, p, d, n)?.with_reduction(Reduced::Gram))
    }

    /// Number of observables `m`.
    pub fn dim(&self) -> usize {
        self.m
    }
    /// Inputs `p` (0 for an autonomous model).
    pub fn inputs(&self) -> usize {
        self.p
    }
    /// Regressor columns `m + p`.
    pub fn regressors(&self) -> usize {
        self.m + self.p
    }
    /// State dimension `d`.
    pub fn state_dim(&self) -> usize {
        self.d
    }
    /// Number of samples `N`.
    pub fn n_samples(&self) -> usize {
        self.n
    }
    /// The whole `2m x 2m` factor `F` (`(2m + p)²` with inputs).
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.f
    }
    /// `T`: `Z / √N = Q_Z T` (with inputs, of `[Z | U] / √N`).
    pub fn t(&self) -> DMatrixView<'_, f64> {
        let r = self.regressors();
        self.f.view((0, 0), (r, r))
    }
    /// `C = Q_Zᵀ Z' / √N`.
    pub fn c(&self) -> DMatrixView<'_, f64> {
        self.f
            .view((0, self.regressors()), (self.regressors(), self.m))
    }
    /// `S`: the part of `Z' / √N` outside the column space of `Z`.
    pub fn s(&self) -> DMatrixView<'_, f64> {
        let r = self.regressors();
        self.f.view((r, r), (self.m, self.m))
    }

    /// The Gram matrices of the same rows: `R = ZᵀZ/N = TᵀT`, `Q = Z'ᵀZ/N = CᵀT`
    /// (what the normal equations `A = Q R⁺` work with; with inputs `Z` is `[Z | U]` and
    /// `Q` is `m x (m + p)`).
    pub fn gram(&self) -> Result<Gram> {
        let t = self.t();
        let r = t.transpose() * t;
        let q = self.c().transpose() * t;
        Gram::from_means(r, q, self.n)
    }

    /// The mean squared one-step error of `A` per target observable `j`:
    /// `(1/N) Σ_n ((A z_n)_j − z'_{n,j})² = |T a_j − c_j|² + |s_j|²`. With inputs `a` is
    /// `[A B]` (`m x (m + p)`).
    pub fn residuals(&self, a: &DMatrix<f64>) -> Result<Vec<f64>> {
        let m = self.m;
        if a.shape() != (m, self.regressors()) {
            return Err(crate::error::shape(
                "A",
                format!("{m} x {} ({m} observables, {} inputs)", m + self.p, self.p),
                format!("{} x {}", a.nrows(), a.ncols()),
            ));
        }
        let fit = self.t() * a.transpose() - self.c();
        let s = self.s();
        Ok((0..m)
            .map(|j| fit.column(j).norm_squared() + s.column(j).norm_squared())
            .collect())
    }

    /// Eq. 15 and the state-row MSE of `A` on the training pairs.
    pub fn one_step(&self, a: &DMatrix<f64>) -> Result<OneStep> {
        let r = self.residuals(a)?;
        Ok(OneStep {
            loss: r.iter().sum::<f64>() / self.m as f64,
            state_mse: r[..self.d].iter().sum::<f64>() / self.d as f64,
        })
    }
}

/// An error unless a factor of `(observables, inputs, states, reduction)` `b` can join one
/// of `a`: one shape, reduced alike (`what`: the error's subject).
fn check_joins(
    what: &'static str,
    a: (usize, usize, usize, Reduced),
    b: (usize, usize, usize, Reduced),
) -> Result<()> {
    let shape = |(m, p, d, _): (usize, usize, usize, Reduced)| {
        format!("{m} observables, {p} inputs, {d} states")
    };
    if (a.0, a.1, a.2) != (b.0, b.1, b.2) {
        return Err(crate::error::shape(what, shape(a), shape(b)));
    }
    if a.3 != b.3 {
        return Err(Error::Conflict {
            given: format!(
                "a {} reduced by {}",
                what.trim_end_matches(" to merge"),
                b.3
            ),
            expected: format!("one reduced by {}, as the factor it joins", a.3),
        });
    }
    Ok(())
}

/// What a [`Partial`] holds of its rows `[Z | Z']` (`w = 2m + p` columns).
#[derive(Debug, Clone, PartialEq)]
pub enum Sums {
    /// The triangular factor of the rows themselves (not over `√N`): `k x w` upper
    /// trapezoidal, `k = min(N, w)`. Merging is the QR of two stacked ([`Reduced::Qr`]).
    Rows(DMatrix<f64>),
    /// The Gram sums `[Z | Z']ᵀ[Z | Z']` (`w x w`, not over `N`). Merging adds them (a GPU's
    /// [`Reduced::GpuGram`] and [`Reduced::GpuGramF64`]).
    Gram(DMatrix<f64>),
}

impl Sums {
    /// `rows`, or `gram`: what a factor file names them.
    pub fn kind(&self) -> &'static str {
        match self {
            Sums::Rows(_) => "rows",
            Sums::Gram(_) => "gram",
        }
    }

    /// The matrix.
    pub fn matrix(&self) -> &DMatrix<f64> {
        match self {
            Sums::Rows(r) | Sums::Gram(r) => r,
        }
    }
}

/// The least-squares factor of some rows before it is scaled by their count: what one shard
/// of a run computes, merged exactly with the other shards' ([`Partial::merge`], in the
/// fixed tree of [`merge_plan`]) and then made the run's [`Factor`]
/// ([`Partial::into_factor`]). A [`QrReducer`]'s partial factor of the rows of `2^j`
/// whole leaves is the node of its tree over those leaves, so shards of equal power-of-two
/// leaf counts merge to the one-process factor bit for bit.
#[derive(Debug, Clone, PartialEq)]
pub struct Partial {
    sums: Sums,
    m: usize,
    p: usize,
    d: usize,
    /// Rows `N`.
    n: u64,
    reduction: Reduced,
}

impl Partial {
    /// A partial factor from its parts, checked: shape, finite, triangular where it is a
    /// factor of rows, at least one row.
    pub fn new(
        sums: Sums,
        m: usize,
        p: usize,
        d: usize,
        n: u64,
        reduction: Reduced,
    ) -> Result<Self> {
        let w = 2 * m + p;
        let a = sums.matrix();
        let rows_ok = match &sums {
            Sums::Rows(r) => r.nrows() == (n.min(w as u64) as usize) && r.ncols() == w,
            Sums::Gram(g) => g.shape() == (w, w),
        };
        if m == 0 || d == 0 || d > m || !rows_ok {
            return Err(crate::error::shape(
                "partial least-squares factor",
                format!(
                    "{} x {w} ({m} observables, {d} states, {p} inputs, {n} rows)",
                    match &sums {
                        Sums::Rows(_) => n.min(w as u64) as usize,
                        Sums::Gram(_) => w,
                    }
                ),
                format!("{} x {}", a.nrows(), a.ncols()),
            ));
        }
        if n == 0 {
            return Err(Error::EmptySampleSet(
                "a partial least-squares factor of zero rows".into(),
            ));
        }
        ensure_finite(a.as_slice(), || "the partial least-squares factor".into())?;
        if let Sums::Rows(r) = &sums {
            if (0..r.ncols()).any(|j| (j + 1..r.nrows()).any(|i| r[(i, j)] != 0.0)) {
                return Err(Error::LinearAlgebra(
                    "a partial factor of rows must be upper trapezoidal".into(),
                ));
            }
        }
        Ok(Self {
            sums,
            m,
            p,
            d,
            n,
            reduction,
        })
    }

    /// The Gram sums of `n` rows reduced as `reduction` (a GPU's).
    pub fn gram(g: DMatrix<f64>, m: usize, d: usize, n: u64, reduction: Reduced) -> Result<Self> {
        Self::new(Sums::Gram(g), m, 0, d, n, reduction)
    }

    /// What it holds.
    pub fn sums(&self) -> &Sums {
        &self.sums
    }
    /// Observables `m`.
    pub fn dim(&self) -> usize {
        self.m
    }
    /// Inputs `p`.
    pub fn inputs(&self) -> usize {
        self.p
    }
    /// State dimension `d`.
    pub fn state_dim(&self) -> usize {
        self.d
    }
    /// Rows `N`.
    pub fn rows(&self) -> u64 {
        self.n
    }
    /// How its rows were reduced.
    pub fn reduction(&self) -> Reduced {
        self.reduction
    }

    /// The partial factor of this one's rows followed by `later`'s: the QR of the two
    /// factors stacked (this one on top), or the sum of the Gram sums. Both must be of one
    /// shape and reduced alike.
    pub fn merge(&self, later: &Partial) -> Result<Partial> {
        check_joins(
            "partial factor to merge",
            (self.m, self.p, self.d, self.reduction),
            (later.m, later.p, later.d, later.reduction),
        )?;
        let sums = match (&self.sums, &later.sums) {
            (Sums::Rows(a), Sums::Rows(b)) => Sums::Rows(to_nalgebra(
                merge(&super::dense::to_faer(a), &super::dense::to_faer(b)).as_ref(),
            )),
            (Sums::Gram(a), Sums::Gram(b)) => Sums::Gram(a + b),
            _ => {
                return Err(Error::Conflict {
                    given: format!("a partial factor of {}", later.sums.kind()),
                    expected: format!("one of {}, as the factor it joins", self.sums.kind()),
                })
            }
        };
        Ok(Partial {
            sums,
            n: self.n + later.n,
            ..*self
        })
    }

    /// The factor of the rows: the triangular factor over `√N`, or the Cholesky factor of
    /// the Gram sums over `N` ([`Factor::from_gram`]).
    pub fn into_factor(self) -> Result<Factor> {
        let (m, p, d, w) = (self.m, self.p, self.d, 2 * self.m + self.p);
        let n = usize::try_from(self.n)
            .map_err(|_| Error::invalid("rows of a factor", self.n, "at most usize::MAX"))?;
        let factor = match self.sums {
            Sums::Rows(top) => {
                let scale = 1.0 / (self.n as f64).sqrt();
                let mut f = DMatrix::<f64>::zeros(w, w);
                let rows = top.nrows().min(w);
                f.view_mut((0, 0), (rows, w))
                    .copy_from(&(top.rows(0, rows) * scale));
                Factor::with_inputs(f, m, p, d, n)?
            }
            Sums::Gram(g) => Factor::from_gram_with_inputs(&(g / self.n as f64), m, p, d, n)?,
        };
        Ok(factor.with_reduction(self.reduction))
    }
}

/// The order in which [`Partial`]s of consecutive rows merge ([`merge_plan`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MergePlan {
    /// The `k`-th part.
    Part(usize),
    /// The merge of the earlier rows' (on top) and the later rows'.
    Merge(Box<MergePlan>, Box<MergePlan>),
}

impl MergePlan {
    /// The parts it merges, in order.
    pub fn parts(&self) -> Vec<usize> {
        match self {
            MergePlan::Part(k) => vec![*k],
            MergePlan::Merge(a, b) => [a.parts(), b.parts()].concat(),
        }
    }

    /// Merges `parts` (consecutive rows, in order) along the plan.
    pub fn merge(&self, parts: &[Partial]) -> Result<Partial> {
        self.fold(parts, &|a, b| a.merge(b))
    }

    /// Combines `parts` along the plan with `merge(earlier, later)`.
    pub fn fold<T: Clone>(&self, parts: &[T], merge: &dyn Fn(&T, &T) -> Result<T>) -> Result<T> {
        match self {
            MergePlan::Part(k) => parts
                .get(*k)
                .cloned()
                .ok_or_else(|| Error::Internal(format!("merge plan part {k} of {}", parts.len()))),
            MergePlan::Merge(a, b) => merge(&a.fold(parts, merge)?, &b.fold(parts, merge)?),
        }
    }
}

/// The fixed tree that merges `count` parts of consecutive rows: the [`QrReducer`]'s own
/// over its leaves (maximal aligned power-of-two blocks, each a balanced tree, folded from
/// the last), so that `2^j` parts of equally many whole leaves merge as the one-process
/// tree does. The tree depends on `count` alone, never on which part finished first.
pub fn merge_plan(count: usize) -> Result<MergePlan> {
    fn balanced(start: usize, len: usize) -> MergePlan {
        if len == 1 {
            return MergePlan::Part(start);
        }
        let half = len / 2;
        MergePlan::Merge(
            Box::new(balanced(start, half)),
            Box::new(balanced(start + half, half)),
        )
    }
    if count == 0 {
        return Err(Error::EmptySampleSet("no partial factors to merge".into()));
    }
    let blocks = dyadic_blocks(0, count as u64);
    let mut acc: Option<MergePlan> = None;
    for &(start, len) in blocks.iter().rev() {
        let node = balanced(start as usize, len as usize);
        acc = Some(match acc {
            None => node,
            Some(later) => MergePlan::Merge(Box::new(node), Box::new(later)),
        });
    }
    acc.ok_or_else(|| Error::Internal("an empty merge plan".into()))
}

/// The streamed QR: feed lifted rows in any chunks with [`QrReducer::push`], get the
/// [`Factor`] with [`QrReducer::finish`] (module docs for the tree).
#[derive(Debug)]
pub struct QrReducer {
    m: usize,
    /// Inputs: each row's regressors are `[z | u]`, `m + p` values.
    p: usize,
    d: usize,
    block: usize,
    /// Rows waiting to be factored (at most `QrReducer::batch_leaves` leaves), row-major
    /// `[z | z']` (`2m + p` values each, `z` with its inputs).
    pending: Vec<f64>,
    /// `levels[j]`: the factor of 2^j consecutive leaves waiting for its right neighbour.
    levels: Vec<Option<Mat<f64>>>,
    /// Complete leaves pushed so far.
    leaves: u64,
    rows: u64,
}

impl QrReducer {
    /// A reducer of rows of `m` observables whose first `d` are the state, factoring leaf
    /// blocks of `block` rows.
    pub fn new(m: usize, d: usize, block: usize) -> Result<Self> {
        Self::with_inputs(m, 0, d, block)
    }

    /// A reducer of rows `[z | u | z']` of a model with `p` inputs ([`Factor::with_inputs`]):
    /// [`QrReducer::push`] and [`RowSource::fill`] then take `m + p` regressor values a row.
    pub fn with_inputs(m: usize, p: usize, d: usize, block: usize) -> Result<Self> {
        if m == 0 || d == 0 || d > m {
            return Err(crate::error::shape(
                "observables",
                format!("at least the {d} state variables, and at least one"),
                format!("{m}"),
            ));
        }
        if block == 0 {
            return Err(Error::invalid("QR block size", block, "at least 1 row"));
        }
        let reducer = Self {
            m,
            p,
            d,
            block,
            pending: Vec::new(),
            levels: Vec::new(),
            leaves: 0,
            rows: 0,
        };
        reducer.check_fits(0)?;
        Ok(reducer)
    }

    /// An error unless the factors the tree holds, a merge's (four `w x w`: the two
    /// factors, their stack of `2w` rows) and `rows` more rows of the width (lifted and
    /// copied for the QR: three times) fit in memory. Checked when the reducer is made
    /// (no rows) and before rows are read, so 10^5 observables (a 2·10^5-wide factor,
    /// 320 GB) are refused at the start instead of aborting on the allocation.
    fn check_fits(&self, rows: usize) -> Result<()> {
        let w = self.width() as f64;
        let held = self.levels.iter().flatten().count() as f64 + 4.0;
        crate::util::memory::check_fits(
            || {
                format!(
                    "the least-squares factor of {} observables ({} columns)",
                    self.m,
                    self.width()
                )
            },
            8.0 * w * (held * w + 3.0 * rows as f64),
            FEWER_OBSERVABLES,
        )
    }

    /// Adds lifted rows: `z`, `zf` row-major, `m` values per sample (`z` with its `p`
    /// inputs appended: `m + p`), all finite.
    pub fn push(&mut self, z: &[f64], zf: &[f64]) -> Result<()> {
        let (m, r) = (self.m, self.m + self.p);
        if !z.len().is_multiple_of(r) || !zf.len().is_multiple_of(m) || z.len() / r != zf.len() / m
        {
            return Err(crate::error::shape(
                "least-squares rows",
                format!("equally many rows of {r} regressors and {m} targets"),
                format!("{} and {} values", z.len(), zf.len()),
            ));
        }
        self.push_source(&SliceRows { r, m, z, zf })
    }

    /// Columns of a row `[z | u | z']`.
    fn width(&self) -> usize {
        2 * self.m + self.p
    }

    /// Adds the rows of `source`, read a leaf at a time where they are factored: a source
    /// that lifts states on demand (the CPU reduction's) never has more rows lifted than
    /// the leaves in flight.
    ///
    /// Whole leaves are factored straight from the source, in parallel; rows short of a
    /// leaf wait in a buffer of up to `QrReducer::batch_leaves` leaves, factored together
    /// when it is full, so rows streamed in small blocks still use every thread. When a leaf
    /// is factored never changes which rows it holds or where it sits in the tree.
    pub fn push_source(&mut self, source: &dyn RowSource) -> Result<()> {
        let (m, r, w) = (self.m, self.m + self.p, self.width());
        let rows = source.len();
        let buffer_rows = self.batch_leaves() * self.block;
        let mut at = 0;
        while at < rows {
            let pending = self.pending.len() / w;
            if pending == 0 && rows - at >= self.block {
                // At a leaf boundary: whole leaves straight from the source, a leaf per
                // thread at a time.
                let full = (rows - at) / self.block;
                self.check_fits(full.min(rayon::current_num_threads()) * self.block)?;
                self.push_leaves(source, at, full as u64)?;
                at += full * self.block;
                continue;
            }
            let take = (buffer_rows - pending).min(rows - at);
            self.check_fits(pending + take)?;
            let (z, zf) = read_rows(source, r, m, at, take)?;
            for i in 0..take {
                self.pending.extend_from_slice(&z[i * r..(i + 1) * r]);
                self.pending.extend_from_slice(&zf[i * m..(i + 1) * m]);
            }
            at += take;
            if pending + take == buffer_rows {
                self.flush_pending()?;
            }
        }
        self.rows += rows as u64;
        Ok(())
    }

    /// Leaves buffered before they are factored together: twice the threads, at most
    /// [`BUFFER_BYTES`] of rows.
    fn batch_leaves(&self) -> usize {
        let leaf_bytes = self.block * self.width() * 8;
        (2 * rayon::current_num_threads()).clamp(1, (BUFFER_BYTES / leaf_bytes).max(1))
    }

    /// Factors the buffered rows: their whole leaves, and a partial one if any is left.
    fn flush_pending(&mut self) -> Result<()> {
        let w = self.width();
        let pending = std::mem::take(&mut self.pending);
        let rows = pending.len() / w;
        let full = rows / self.block;
        let source = JoinedRows {
            r: self.m + self.p,
            m: self.m,
            rows: &pending,
        };
        if full > 0 {
            self.push_leaves(&source, 0, full as u64)?;
        }
        if rows > full * self.block {
            // Only at the end (finish): the last, partial leaf.
            let start = full * self.block;
            let leaf = leaf_factor(&source, self.m + self.p, self.m, start, rows - start)?;
            self.push_node(leaf, 0);
        }
        Ok(())
    }

    /// Factors `count` whole leaves of `source` from its row `at` (they start at leaf
    /// `self.leaves`) as maximal aligned subtrees, in parallel, and adds them to the tree.
    fn push_leaves(&mut self, source: &dyn RowSource, at: usize, count: u64) -> Result<()> {
        let blocks = dyadic_blocks(self.leaves, count);
        let first = self.leaves;
        let nodes: Vec<Mat<f64>> = blocks
            .par_iter()
            .map(|&(start, len)| {
                self.subtree(source, at + (start - first) as usize * self.block, len)
            })
            .collect::<Result<_>>()?;
        for ((_, len), node) in blocks.iter().zip(nodes) {
            self.push_node(node, len.trailing_zeros() as usize);
        }
        Ok(())
    }

    /// The factor of every row pushed (an error if there were none).
    pub fn finish(self) -> Result<Factor> {
        self.finish_partial()?.into_factor()
    }

    /// The unscaled factor of every row pushed, which merges with the partial factors of
    /// other rows ([`Partial`]; an error if there were none).
    pub fn finish_partial(mut self) -> Result<Partial> {
        if self.rows == 0 {
            return Err(Error::EmptySampleSet(
                "no sample pairs for the least-squares factor".into(),
            ));
        }
        if !self.pending.is_empty() {
            self.flush_pending()?;
        }
        let w = self.width();
        // Higher levels hold earlier rows: fold them on top, lowest level first.
        let mut acc: Option<Mat<f64>> = None;
        for node in self.levels.into_iter().flatten() {
            acc = Some(match acc {
                None => node,
                Some(later) => merge(&node, &later),
            });
        }
        let top = acc.ok_or_else(|| Error::EmptySampleSet("no rows".into()))?;
        debug_assert_eq!(top.ncols(), w);
        Ok(Partial {
            sums: Sums::Rows(to_nalgebra(top.as_ref())),
            m: self.m,
            p: self.p,
            d: self.d,
            n: self.rows,
            reduction: Reduced::Qr,
        })
    }

    /// The factor of `leaves` (a power of two) whole leaves from row `row0` of `source`.
    fn subtree(&self, source: &dyn RowSource, row0: usize, leaves: u64) -> Result<Mat<f64>> {
        if leaves == 1 {
            return leaf_factor(source, self.m + self.p, self.m, row0, self.block);
        }
        let half = leaves / 2;
        let rows_half = half as usize * self.block;
        let (a, b) = rayon::join(
            || self.subtree(source, row0, half),
            || self.subtree(source, row0 + rows_half, half),
        );
        Ok(merge(&a?, &b?))
    }

    /// Adds the factor of 2^`level` leaves that start at leaf `self.leaves` (aligned), carrying
    /// merges upward like a binary counter.
    fn push_node(&mut self, mut node: Mat<f64>, level: usize) {
        debug_assert!(self.leaves.is_multiple_of(1 << level));
        self.leaves += 1 << level;
        let mut j = level;
        loop {
            if self.levels.len() <= j {
                self.levels.resize_with(j + 1, || None);
            }
            match self.levels[j].take() {
                Some(earlier) => {
                    node = merge(&earlier, &node);
                    j += 1;
                }
                None => {
                    self.levels[j] = Some(node);
                    return;
                }
            }
        }
    }
}

/// Bytes of buffered rows a [`QrReducer`] holds at most (besides its tree).
const BUFFER_BYTES: usize = 256 << 20;

/// Lifted rows `[z | z']` a [`QrReducer`] reads a leaf at a time.
pub trait RowSource: Sync {
    /// Number of rows.
    fn len(&self) -> usize;
    /// Whether there are none.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Writes rows `start .. start + zf.len() / m` into `z` and `zf` (row-major, `m` values
    /// per row; with `p` inputs `z` holds `m + p` a row, the inputs last).
    fn fill(&self, start: usize, z: &mut [f64], zf: &mut [f64]) -> Result<()>;
}

/// Rows lifted already: `z`, `zf` row-major.
struct SliceRows<'a> {
    /// Regressor values a row (`m + p`).
    r: usize,
    m: usize,
    z: &'a [f64],
    zf: &'a [f64],
}

impl RowSource for SliceRows<'_> {
    fn len(&self) -> usize {
        self.zf.len() / self.m
    }
    fn fill(&self, start: usize, z: &mut [f64], zf: &mut [f64]) -> Result<()> {
        let (at, atf) = (start * self.r, start * self.m);
        z.copy_from_slice(&self.z[at..at + z.len()]);
        zf.copy_from_slice(&self.zf[atf..atf + zf.len()]);
        Ok(())
    }
}

/// The reducer's buffer: rows of `[z | z']` joined, `r + m` values each.
struct JoinedRows<'a> {
    r: usize,
    m: usize,
    rows: &'a [f64],
}

impl RowSource for JoinedRows<'_> {
    fn len(&self) -> usize {
        self.rows.len() / (self.r + self.m)
    }
    fn fill(&self, start: usize, z: &mut [f64], zf: &mut [f64]) -> Result<()> {
        let (r, w) = (self.r, self.r + self.m);
        for (i, (zr, fr)) in z
            .chunks_exact_mut(r)
            .zip(zf.chunks_exact_mut(self.m))
            .enumerate()
        {
            let row = &self.rows[(start + i) * w..(start + i + 1) * w];
            zr.copy_from_slice(&row[..r]);
            fr.copy_from_slice(&row[r..]);
        }
        Ok(())
    }
}

/// Rows `start .. start + count` of `source` (`r` regressors, `m` targets), checked finite.
fn read_rows(
    source: &dyn RowSource,
    r: usize,
    m: usize,
    start: usize,
    count: usize,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let (mut z, mut zf) = (vec![0.0; count * r], vec![0.0; count * m]);
    source.fill(start, &mut z, &mut zf)?;
    ensure_finite(&z, || "lifted states".into())?;
    ensure_finite(&zf, || "lifted successor states".into())?;
    Ok((z, zf))
}

/// The factor of rows `start .. start + count` of `source`.
fn leaf_factor(
    source: &dyn RowSource,
    r: usize,
    m: usize,
    start: usize,
    count: usize,
) -> Result<Mat<f64>> {
    let (z, zf) = read_rows(source, r, m, start, count)?;
    Ok(r_factor(Mat::from_fn(count, r + m, |i, j| {
        if j < r {
            z[i * r + j]
        } else {
            zf[i * m + j - r]
        }
    })))
}

/// The factor of `top` stacked on `bottom` (both upper trapezoidal, same columns).
fn merge(top: &Mat<f64>, bottom: &Mat<f64>) -> Mat<f64> {
    let (k1, w) = (top.nrows(), top.ncols());
    r_factor(Mat::from_fn(k1 + bottom.nrows(), w, |i, j| {
        if i < k1 {
            top[(i, j)]
        } else {
            bottom[(i - k1, j)]
        }
    }))
}

/// `[start, start + count)` cut into maximal aligned power-of-two blocks, in order:
/// `(first leaf, leaves)` with `first leaf` a multiple of `leaves`.
fn dyadic_blocks(start: u64, count: u64) -> Vec<(u64, u64)> {
    let end = start + count;
    let mut out = Vec::new();
    let mut pos = start;
    while pos < end {
        let mut size = if pos == 0 {
            1u64 << (63 - (end - pos).leading_zeros())
        } else {
            1u64 << pos.trailing_zeros()
        };
        while size > end - pos {
            size >>= 1;
        }
        out.push((pos, size));
        pos += size;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dyadic_blocks_are_aligned_and_cover_the_range() {
        for start in 0..40u64 {
            for count in 1..40u64 {
                let blocks = dyadic_blocks(start, count);
                let mut pos = start;
                for &(s, len) in &blocks {
                    assert_eq!(s, pos);
                    assert!(
                        len.is_power_of_two() && s % len == 0,
                        "{start} {count}: {blocks:?}"
                    );
                    pos += len;
                }
                assert_eq!(pos, start + count);
            }
        }
        assert_eq!(dyadic_blocks(0, 6), vec![(0, 4), (4, 2)]);
        assert_eq!(dyadic_blocks(3, 6), vec![(3, 1), (4, 4), (8, 1)]);
    }

    /// Two factors merged are the factor of their rows together (compared through the
    /// Gram matrix `FᵀF`, which the row signs of a QR factor leave unchanged), and a
    /// factor of another shape or reduction is refused.
    #[test]
    fn merged_factors_are_the_factor_of_all_the_rows() {
        let (m, n1, n2) = (4, 70, 45);
        let row = |k: usize| ((k * 7 % 17) as f64 * 0.37).cos() + 0.1 * (k as f64 * 0.01).sin();
        let z: Vec<f64> = (0..(n1 + n2) * m).map(row).collect();
        let zf: Vec<f64> = (0..(n1 + n2) * m).map(|k| row(k + 3) * 0.9).collect();
        let reduce = |z: &[f64], zf: &[f64]| {
            let mut r = QrReducer::new(m, 2, 16).unwrap();
            r.push(z, zf).unwrap();
            r.finish().unwrap()
        };
        let split = n1 * m;
        let merged = reduce(&z[..split], &zf[..split])
            .merge(&reduce(&z[split..], &zf[split..]))
            .unwrap();
        let whole = reduce(&z, &zf);
        assert_eq!(merged.n_samples(), n1 + n2);
        let gram = |f: &Factor| f.matrix().transpose() * f.matrix();
        let d = (gram(&merged) - gram(&whole)).abs().max();
        assert!(d < 1e-14, "{d}");
        let other = reduce(&z[..split], &zf[..split]).with_reduction(Reduced::Gram);
        assert!(matches!(merged.merge(&other), Err(Error::Conflict { .. })));
        let mut small = QrReducer::new(3, 2, 16).unwrap();
        small.push(&z[..30], &zf[..30]).unwrap();
        assert!(merged.merge(&small.finish().unwrap()).is_err());
    }

    #[test]
    fn a_cholesky_factor_of_the_gram_equals_the_qr_factor_up_to_row_signs() {
        let (m, n) = (3, 50);
        let z: Vec<f64> = (0..n * m)
            .map(|k| ((k * 7 % 13) as f64 * 0.3).cos())
            .collect();
        let zf: Vec<f64> = (0..n * m)
            .map(|k| ((k * 5 % 11) as f64 * 0.2).sin())
            .collect();
        let mut red = QrReducer::new(m, 1, 16).unwrap();
        red.push(&z, &zf).unwrap();
        let qr = red.finish().unwrap();
        let rows = DMatrix::from_fn(n, 2 * m, |i, j| {
            if j < m {
                z[i * m + j]
            } else {
                zf[i * m + j - m]
            }
        });
        let g = rows.transpose() * &rows / n as f64;
        let ch = Factor::from_gram(&g, m, 1, n).unwrap();
        for i in 0..2 * m {
            let sign = qr.matrix()[(i, i)].signum();
            for j in 0..2 * m {
                let d = (sign * qr.matrix()[(i, j)] - ch.matrix()[(i, j)]).abs();
                assert!(d < 1e-12, "({i},{j}): {d}");
            }
        }
    }
}

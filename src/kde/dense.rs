//! Dense factorisations behind the KDE solve, through faer, always sequential
//! (`Par::Seq`): the result of a call depends on its input only, never on the thread count,
//! which the bit-for-bit reproducibility of the streamed QR relies on. Parallelism comes
//! from the callers (independent blocks of rows).
//!
//! Every function checks that its input is finite first and reports a decomposition that
//! does not converge as an error (faer's iterations are bounded), so a NaN can neither hang
//! a solve nor come out of it.

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::{evd, svd};
use faer::{Mat, MatRef, Par};
use nalgebra::DMatrix;
use std::ops::Range;

use crate::error::{ensure_finite, Error, Result};

/// Clears the upper halves of the vector registers after a faer call. faer's x86 matrix
/// kernels (the `private-gemm-x86` crate, generated assembly on AVX-512 registers) return
/// without `vzeroupper`, and on this thread every legacy-SSE instruction afterwards —
/// glibc's `exp`, most scalar f64 code — then runs many times slower: measured on the
/// 2-core Xeon (AVX-512), an RBF lift of 36,074 states x 500 centres took 0.06 s before any
/// QR and 1.4 s after one, until this was added.
#[inline]
fn clear_upper_registers() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX (checked at run time), and `vzeroupper` only zeroes
            // the upper halves of the ymm/zmm registers, which hold no value across a call.
            unsafe { std::arch::x86_64::_mm256_zeroupper() }
        }
    }
}

/// `dst (rows x cols) = op(a) op(b)` (or `+=` with `accumulate`), all row-major f32: `a`
/// is stored with `a_cols` columns and `op(a)` is it or its transpose (`ta`), `b` likewise.
/// Sequential (the caller parallelises over independent products), and the AVX state is
/// cleared after it as after every faer kernel.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_f32(
    dst: &mut [f32],
    rows: usize,
    cols: usize,
    a: &[f32],
    a_cols: usize,
    ta: bool,
    b: &[f32],
    b_cols: usize,
    tb: bool,
    accumulate: bool,
) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, MatMut};
    let am = MatRef::from_row_major_slice(a, a.len() / a_cols, a_cols);
    let am = if ta { am.transpose() } else { am };
    let bm = MatRef::from_row_major_slice(b, b.len() / b_cols, b_cols);
    let bm = if tb { bm.transpose() } else { bm };
    matmul(
        MatMut::from_row_major_slice_mut(dst, rows, cols),
        if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        },
        am,
        bm,
        1.0f32,
        Par::Seq,
    );
    clear_upper_registers();
}

/// A faer copy of a nalgebra matrix (both are column-major).
pub(crate) fn to_faer(a: &DMatrix<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)])
}

/// A nalgebra copy of a faer matrix.
pub(crate) fn to_nalgebra(a: MatRef<'_, f64>) -> DMatrix<f64> {
    DMatrix::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)])
}

/// Columns per panel of [`r_factor`]'s blocked QR, and per sub-panel inside a panel: a
/// sub-panel is factored column by column and the rest of its panel updated with its block
/// reflector; each whole panel's block reflector updates the columns right of it in three
/// matrix products. On 2 cores a 4096-row leaf takes ~1.5x faer's QR at 1012 columns and
/// ~2x at 204 (panels of 32 to 256 and sub-panels of 8 to 32 are within the noise).
const QR_PANEL: usize = 128;
const QR_SUBPANEL: usize = 16;

/// The upper-trapezoidal factor `R` (`min(rows, cols) x cols`) of a Householder QR of
/// `a`, the Householder vectors discarded. `R` is unique up to the signs of its rows.
///
/// A blocked Householder QR of its own (compact WY, LAPACK's `geqrf`/`larft`/`larfb`, the
/// products through faer's kernels) rather than faer's `qr_in_place`: faer's panel
/// factorisation skips every column whose remaining norm is below `16 · rows · ε` of the
/// column's norm, and the rows of `R` then no longer line up with its columns (zeros on
/// the diagonal, the last rows empty). On the pendulum's RBF rows that left four zeros on
/// `T`'s diagonal and its smallest singular values wrong (no cut-off: rank 98 and
/// a fit worse than the truncated one), where the SVD of `Z` itself finds all 102
/// (σ_min ≈ 2.8e-15 · σ_max, docs/numerics.md, "The triangular factor"). Here every column
/// is reflected, whatever its norm; a column that is exactly zero below the diagonal is
/// left as it is.
pub(crate) fn r_factor(mut a: Mat<f64>) -> Mat<f64> {
    let (rows, cols) = (a.nrows(), a.ncols());
    let size = rows.min(cols);
    if size == 0 {
        return Mat::zeros(0, cols);
    }
    let mut tau = vec![0.0f64; size];
    let mut k0 = 0;
    while k0 < size {
        let nb = QR_PANEL.min(size - k0);
        let mut k1 = k0;
        while k1 < k0 + nb {
            let b = QR_SUBPANEL.min(k0 + nb - k1);
            reflect_columns(&mut a, k1, &mut tau[k1..k1 + b]);
            apply_block_reflector(&mut a, k1, &tau[k1..k1 + b], k1 + b..k0 + nb);
            k1 += b;
        }
        apply_block_reflector(&mut a, k0, &tau[k0..k0 + nb], k0 + nb..cols);
        k0 += nb;
    }
    clear_upper_registers();
    Mat::from_fn(size, cols, |i, j| if j >= i { a[(i, j)] } else { 0.0 })
}

/// Householder reflections of the columns `k0 .. k0 + tau.len()` of `a`, one at a time,
/// each applied to the later columns of that range only (`geqr2`): column `k` keeps `R`'s
/// entries on and above the diagonal and the tail of its `v` (`v[0] = 1`) below it.
fn reflect_columns(a: &mut Mat<f64>, k0: usize, tau: &mut [f64]) {
    let rows = a.nrows();
    let end = k0 + tau.len();
    let mut v = vec![0.0; rows - k0];
    for (i, t) in tau.iter_mut().enumerate() {
        let k = k0 + i;
        let n = rows - k;
        *t = householder(&mut a.col_as_slice_mut(k)[k..]);
        if *t == 0.0 {
            continue;
        }
        v[..n].copy_from_slice(&a.col_as_slice(k)[k..]);
        v[0] = 1.0;
        for j in k + 1..end {
            let c = &mut a.col_as_slice_mut(j)[k..];
            let w = -*t * dot(&v[..n], c);
            c.iter_mut().zip(&v[..n]).for_each(|(c, v)| *c += w * v);
        }
    }
}

/// Applies `H_{b-1} ⋯ H_0` — the reflectors stored in the columns `k0 .. k0 + b` of `a`
/// (`b = tau.len()`) — to the columns `targets` of `a`, rows `k0..`, as one block
/// reflector: `H_0 ⋯ H_{b-1} = I - V T Vᵀ` with `T` upper triangular (`larft`), and
/// `C <- (I - V Tᵀ Vᵀ) C` in three products (`larfb`).
fn apply_block_reflector(a: &mut Mat<f64>, k0: usize, tau: &[f64], targets: Range<usize>) {
    use faer::linalg::matmul::matmul;
    use faer::Accum;
    let (b, h) = (tau.len(), a.nrows() - k0);
    if targets.is_empty() || b == 0 {
        return;
    }
    let vm = Mat::<f64>::from_fn(h, b, |i, j| match i.cmp(&j) {
        std::cmp::Ordering::Less => 0.0,
        std::cmp::Ordering::Equal => 1.0,
        std::cmp::Ordering::Greater => a[(k0 + i, k0 + j)],
    });
    let mut vtv = Mat::<f64>::zeros(b, b);
    matmul(
        vtv.as_mut(),
        Accum::Replace,
        vm.transpose(),
        vm.as_ref(),
        1.0,
        Par::Seq,
    );
    // T[i, i] = tau_i, T[..i, i] = -tau_i T[..i, ..i] (Vᵀ v_i)[..i].
    let mut t = Mat::<f64>::zeros(b, b);
    for i in 0..b {
        t[(i, i)] = tau[i];
        for r in 0..i {
            let s: f64 = (r..i).map(|c| t[(r, c)] * vtv[(c, i)]).sum();
            t[(r, i)] = -tau[i] * s;
        }
    }
    let n = targets.len();
    let mut c = a.as_mut().submatrix_mut(k0, targets.start, h, n);
    let mut w = Mat::<f64>::zeros(b, n);
    matmul(
        w.as_mut(),
        Accum::Replace,
        vm.transpose(),
        c.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut tw = Mat::<f64>::zeros(b, n);
    matmul(
        tw.as_mut(),
        Accum::Replace,
        t.transpose(),
        w.as_ref(),
        1.0,
        Par::Seq,
    );
    matmul(
        c.as_mut(),
        Accum::Add,
        vm.as_ref(),
        tw.as_ref(),
        -1.0,
        Par::Seq,
    );
}

/// Makes `x` the Householder reflection of itself (`larfg`): `x[0] = β`, `x[1..]` the
/// tail of `v` (`v[0] = 1`) with `(I - τ v vᵀ) x = β e_0`; returns `τ` (0 when the tail is
/// exactly zero: nothing to reflect).
fn householder(x: &mut [f64]) -> f64 {
    let (head, tail) = match x.split_first_mut() {
        Some(s) => s,
        None => return 0.0,
    };
    // Scaled by the largest entry, so neither tiny nor huge columns under- or overflow.
    let scale = tail.iter().fold(head.abs(), |m, x| m.max(x.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return 0.0;
    }
    let tail_sq: f64 = tail.iter().map(|x| (x / scale) * (x / scale)).sum();
    if tail_sq == 0.0 {
        return 0.0;
    }
    let alpha = *head;
    let norm = scale * ((alpha / scale) * (alpha / scale) + tail_sq).sqrt();
    let beta = if alpha >= 0.0 { -norm } else { norm };
    // The reciprocal overflows when the column is subnormal (the tail of a rank-deficient
    // block shrinks by ~ε a column: 200 copies of one row reach 1e-310 by column 20); divide
    // then, so the reflector stays finite.
    let denominator = alpha - beta;
    let inv = 1.0 / denominator;
    if inv.is_finite() {
        tail.iter_mut().for_each(|x| *x *= inv);
    } else {
        tail.iter_mut().for_each(|x| *x /= denominator);
    }
    *head = beta;
    (beta - alpha) / beta
}

/// `Σ a_i b_i`, in four running sums (vectorises; the order is fixed by the lengths).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            s[l] += x[l] * y[l];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// `R += Zᵀ Z` (lower triangle only) and `Q += Z'ᵀ Z` for `c` lifted rows stored row-major
/// (`c x m`, i.e. the column-major `Zᵀ`), where `r` and `q` are column-major `m x m`. The
/// Gram reductions' inner update: faer's kernels, sequential (the callers split the rows
/// over threads); call [`mirror_lower`] on `R` once all rows are in.
pub(crate) fn add_gram(r: &mut [f64], q: &mut [f64], z: &[f64], zf: &[f64], m: usize) {
    use faer::linalg::matmul::{self, triangular, triangular::BlockStructure};
    use faer::{Accum, MatMut};
    let c = z.len() / m;
    let zt = MatRef::from_column_major_slice(z, m, c);
    let zft = MatRef::from_column_major_slice(zf, m, c);
    triangular::matmul(
        MatMut::from_column_major_slice_mut(r, m, m),
        BlockStructure::TriangularLower,
        Accum::Add,
        zt,
        BlockStructure::Rectangular,
        zt.transpose(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    matmul::matmul(
        MatMut::from_column_major_slice_mut(q, m, m),
        Accum::Add,
        zft,
        zt.transpose(),
        1.0,
        Par::Seq,
    );
    clear_upper_registers();
}

/// Copies the lower triangle of a square matrix onto its upper one.
pub(crate) fn mirror_lower(r: &mut DMatrix<f64>) {
    for j in 0..r.ncols() {
        for i in 0..j {
            r[(i, j)] = r[(j, i)];
        }
    }
}

/// A thin singular value decomposition `a = U diag(s) Vᵀ`, `s` non-increasing.
pub(crate) struct Svd {
    pub u: DMatrix<f64>,
    pub s: Vec<f64>,
    pub v: DMatrix<f64>,
}

/// The thin SVD of `a`.
pub(crate) fn svd(a: &DMatrix<f64>, what: &str) -> Result<Svd> {
    ensure_finite(a.as_slice(), || format!("{what} (SVD input)"))?;
    let (rows, cols) = a.shape();
    let size = rows.min(cols);
    let fa = to_faer(a);
    let mut s = Diag::<f64>::zeros(size);
    let mut u = Mat::<f64>::zeros(rows, size);
    let mut v = Mat::<f64>::zeros(cols, size);
    let mut mem = MemBuffer::new(svd::svd_scratch::<f64>(
        rows,
        cols,
        svd::ComputeSvdVectors::Thin,
        svd::ComputeSvdVectors::Thin,
        Par::Seq,
        Default::default(),
    ));
    let res = svd::svd(
        fa.as_ref(),
        s.as_mut(),
        Some(u.as_mut()),
        Some(v.as_mut()),
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    );
    clear_upper_registers();
    res.map_err(|_| Error::LinearAlgebra(format!("the SVD of {what} did not converge")))?;
    Ok(Svd {
        u: to_nalgebra(u.as_ref()),
        s: s.column_vector().iter().copied().collect(),
        v: to_nalgebra(v.as_ref()),
    })
}

/// Eigenvalues (non-decreasing) and orthonormal eigenvectors of the symmetric `a` (its
/// lower triangle is read).
pub(crate) fn symmetric_eigen(a: &DMatrix<f64>, what: &str) -> Result<(Vec<f64>, DMatrix<f64>)> {
    ensure_finite(a.as_slice(), || {
        format!("{what} (eigendecomposition input)")
    })?;
    let n = a.nrows();
    let fa = to_faer(a);
    let mut s = Diag::<f64>::zeros(n);
    let mut u = Mat::<f64>::zeros(n, n);
    let mut mem = MemBuffer::new(evd::self_adjoint_evd_scratch::<f64>(
        n,
        evd::ComputeEigenvectors::Yes,
        Par::Seq,
        Default::default(),
    ));
    let res = evd::self_adjoint_evd(
        fa.as_ref(),
        s.as_mut(),
        Some(u.as_mut()),
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    );
    clear_upper_registers();
    res.map_err(|_| {
        Error::LinearAlgebra(format!(
            "the symmetric eigendecomposition of {what} did not converge"
        ))
    })?;
    Ok((
        s.column_vector().iter().copied().collect(),
        to_nalgebra(u.as_ref()),
    ))
}

/// Eigenvalues of a square matrix as `[re, im]`, largest modulus first.
pub fn eigenvalues(a: &DMatrix<f64>) -> Result<Vec<[f64; 2]>> {
    if !a.is_square() {
        return Err(crate::error::shape(
            "eigenvalues",
            "a square matrix",
            format!("{} x {}", a.nrows(), a.ncols()),
        ));
    }
    ensure_finite(a.as_slice(), || "the Koopman matrix A".into())?;
    let n = a.nrows();
    if n == 0 {
        return Ok(Vec::new());
    }
    let fa = to_faer(a);
    let mut re = Diag::<f64>::zeros(n);
    let mut im = Diag::<f64>::zeros(n);
    let mut mem = MemBuffer::new(evd::evd_scratch::<f64>(
        n,
        evd::ComputeEigenvectors::No,
        evd::ComputeEigenvectors::No,
        Par::Seq,
        Default::default(),
    ));
    let res = evd::evd_real(
        fa.as_ref(),
        re.as_mut(),
        im.as_mut(),
        None,
        None,
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    );
    clear_upper_registers();
    res.map_err(|_| Error::LinearAlgebra("the eigenvalues of A did not converge".into()))?;
    let mut ev: Vec<[f64; 2]> = re
        .column_vector()
        .iter()
        .zip(im.column_vector().iter())
        .map(|(&r, &i)| [r, i])
        .collect();
    ev.sort_by(|x, y| y[0].hypot(y[1]).total_cmp(&x[0].hypot(x[1])));
    Ok(ev)
}

/// Largest `|λ(A)|` (0 for an empty matrix).
pub fn spectral_radius(a: &DMatrix<f64>) -> Result<f64> {
    Ok(eigenvalues(a)?.first().map_or(0.0, |e| e[0].hypot(e[1])))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 200 copies of one row of 102 columns (rank 1): each reflection leaves the next
    /// column's tail ~ε smaller, subnormal by column ~20, where the reflector's reciprocal
    /// overflowed and the factor filled with inf. It is finite, and `RᵀR = AᵀA`.
    #[test]
    fn r_factor_of_repeated_rows_is_finite() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for trial in 0..20 {
            let row: Vec<f64> = (0..132).map(|_| rng.random_range(-1.0..1.0)).collect();
            let a = Mat::from_fn(200, 132, |_, j| row[j]);
            let r = r_factor(a.clone());
            assert!(
                (0..r.nrows()).all(|i| (0..132).all(|j| r[(i, j)].is_finite())),
                "trial {trial}: the factor of a rank-1 block is not finite"
            );
            let (an, rn) = (to_nalgebra(a.as_ref()), to_nalgebra(r.as_ref()));
            let diff = an.transpose() * &an - rn.transpose() * &rn;
            // Entries of AᵀA are at most 200: a few roundings of each.
            assert!(diff.amax() < 1e-11, "trial {trial}: {}", diff.amax());
        }
    }

    #[test]
    fn r_factor_reproduces_the_gram_matrix() {
        let a = Mat::from_fn(7, 3, |i, j| {
            ((i * 3 + j) as f64).sin() + if i == j { 2.0 } else { 0.0 }
        });
        let r = r_factor(a.clone());
        assert_eq!((r.nrows(), r.ncols()), (3, 3));
        let (an, rn) = (to_nalgebra(a.as_ref()), to_nalgebra(r.as_ref()));
        let diff = an.transpose() * &an - rn.transpose() * &rn;
        assert!(diff.amax() < 1e-13, "{diff}");
        assert_eq!(rn[(1, 0)], 0.0);
    }

    /// Across panels and sub-panels (300 columns: three panels of up to 128, sub-panels
    /// of 16), tall and wide: `RᵀR = AᵀA` to rounding, `R` upper trapezoidal.
    #[test]
    fn the_blocked_qr_reproduces_the_gram_matrix_across_panels() {
        for (rows, cols) in [(600, 300), (50, 80), (129, 129)] {
            let a = Mat::from_fn(rows, cols, |i, j| {
                ((i * 31 + j * 17) as f64 * 0.37).sin() + if i == j { 0.5 } else { 0.0 }
            });
            let r = r_factor(a.clone());
            assert_eq!((r.nrows(), r.ncols()), (rows.min(cols), cols));
            let (an, rn) = (to_nalgebra(a.as_ref()), to_nalgebra(r.as_ref()));
            let g = an.transpose() * &an;
            let diff = &g - rn.transpose() * &rn;
            assert!(
                diff.amax() < 1e-12 * g.amax(),
                "{rows}x{cols}: {:e}",
                diff.amax()
            );
            for j in 0..cols {
                for i in j + 1..rows.min(cols) {
                    assert_eq!(rn[(i, j)], 0.0);
                }
            }
        }
    }

    #[test]
    fn decompositions_refuse_non_finite_input() {
        let mut a = DMatrix::<f64>::identity(3, 3);
        a[(1, 2)] = f64::NAN;
        assert!(matches!(svd(&a, "T"), Err(Error::NonFinite { .. })));
        assert!(matches!(eigenvalues(&a), Err(Error::NonFinite { .. })));
        assert!(matches!(
            symmetric_eigen(&a, "R"),
            Err(Error::NonFinite { .. })
        ));
    }

    #[test]
    fn eigenvalues_of_a_rotation_have_unit_modulus() {
        let (c, s) = (0.6f64, 0.8f64);
        let a = DMatrix::from_row_slice(3, 3, &[c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 0.5]);
        let ev = eigenvalues(&a).unwrap();
        assert!((ev[0][0].hypot(ev[0][1]) - 1.0).abs() < 1e-14);
        assert!((ev[2][0] - 0.5).abs() < 1e-14);
        assert!((spectral_radius(&a).unwrap() - 1.0).abs() < 1e-14);
    }
}

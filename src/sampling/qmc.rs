//! Low-discrepancy sequences: the unscrambled Halton sequence.
//!
//! The `j`-th coordinate of Halton point `i` is the radical inverse of `i` in the `j`-th
//! prime `b`: writing `i = Σ_k d_k b^k` with digits `0 <= d_k < b`,
//!
//! ```text
//! φ_b(i) = Σ_k d_k b^(-k-1) = N / b^K,   N = Σ_k d_k b^(K-1-k),   K = number of digits.
//! ```
//!
//! Both `N` and `b^K` are computed exactly as integers and divided once, so the result is
//! the correctly rounded f64 of the exact rational whenever `b^K < 2^53` (every index below
//! `2^53 / b`; for the first six primes, indices up to at least `2^48`). Index 0 is the
//! origin of the unit cube. Indices up to [`MAX_INDEX`] are accepted.
//!
//! ```
//! let h = bkde::sampling::qmc::Halton::new(2)?;
//! assert_eq!(h.points(1, 2)?, [0.5, 1.0 / 3.0, 0.25, 2.0 / 3.0]);
//! # Ok::<(), bkde::Error>(())
//! ```

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Primes used as bases, in order; the dimension of a [`Halton`] sequence is at most their number.
pub const PRIMES: [u32; 32] = [
    2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97,
    101, 103, 107, 109, 113, 127, 131,
];

/// Largest index (exclusive) the generator accepts: keeps `b^K` inside `u64` for every base.
pub const MAX_INDEX: u64 = 1 << 53;

/// Indices handled by one parallel task of [`Halton::fill`].
const FILL_CHUNK: usize = 4096;
/// [`Halton::fill_indices`] steps a counter through a chunk's index range when it spans
/// fewer than this many indices per point (a counter step costs a few ns, a radical
/// inverse per coordinate a division per digit).
const SPARSE_SPAN: u64 = 8;

/// Radical inverse `φ_b(i)` of `index` in `base`, correctly rounded (see the module docs).
///
/// `index` must be below [`MAX_INDEX`] and `base` at most 131 for `b^K` to fit a `u64`;
/// [`Halton`] checks both.
#[inline]
pub fn radical_inverse(index: u64, base: u32) -> f64 {
    let b = u64::from(base);
    let (mut i, mut num, mut den) = (index, 0u64, 1u64);
    while i > 0 {
        num = num * b + i % b;
        den *= b;
        i /= b;
    }
    num as f64 / den as f64
}

/// Number of base-`b` digits of `i` (at least 1).
fn digit_count(mut i: u64, b: u64) -> usize {
    let mut k = 1;
    while i >= b {
        i /= b;
        k += 1;
    }
    k
}

/// An incremental radical inverse over consecutive indices: one exact integer update per
/// step (amortised `O(1)` digit carries) instead of `K` divisions per index.
///
/// It pads every index of a range to the same `K` digits; `N / b^K` is then the same
/// rational as [`radical_inverse`]'s, so the two give bit-identical f64 values.
struct RadicalCounter {
    base: u64,
    digits: Vec<u64>,
    weights: Vec<u64>,
    num: u64,
    den: f64,
}

impl RadicalCounter {
    /// A counter positioned at `start`, valid for indices below `end`.
    fn new(start: u64, end: u64, base: u32) -> Self {
        let b = u64::from(base);
        let k = digit_count(end.saturating_sub(1).max(start), b);
        let mut weights = vec![0u64; k];
        let mut w = 1u64;
        for slot in weights.iter_mut().rev() {
            *slot = w;
            w *= b;
        }
        let den = w as f64;
        let mut digits = vec![0u64; k];
        let mut i = start;
        let mut num = 0u64;
        for (d, wk) in digits.iter_mut().zip(&weights) {
            *d = i % b;
            num += *d * wk;
            i /= b;
        }
        Self {
            base: b,
            digits,
            weights,
            num,
            den,
        }
    }

    #[inline]
    fn value(&self) -> f64 {
        self.num as f64 / self.den
    }

    /// Moves to the next index (carrying in base `b`).
    #[inline]
    fn advance(&mut self) {
        for (d, w) in self.digits.iter_mut().zip(&self.weights) {
            if *d + 1 < self.base {
                *d += 1;
                self.num += w;
                return;
            }
            self.num -= (self.base - 1) * w;
            *d = 0;
        }
    }
}

/// The unscrambled Halton sequence in the first `dim` primes.
#[derive(Debug, Clone)]
pub struct Halton {
    bases: Vec<u32>,
}

impl Halton {
    /// A `dim`-dimensional sequence (`1 <= dim <= PRIMES.len()`).
    pub fn new(dim: usize) -> Result<Self> {
        if dim == 0 || dim > PRIMES.len() {
            return Err(Error::invalid(
                "halton dimension",
                dim,
                "1 to 32 (the number of tabulated prime bases)",
            ));
        }
        Ok(Self {
            bases: PRIMES[..dim].to_vec(),
        })
    }

    /// Dimension of each point.
    pub fn dim(&self) -> usize {
        self.bases.len()
    }

    /// Prime bases, one per coordinate.
    pub fn bases(&self) -> &[u32] {
        &self.bases
    }

    fn check_range(&self, start: u64, count: u64) -> Result<()> {
        match start.checked_add(count) {
            Some(end) if end <= MAX_INDEX => Ok(()),
            _ => Err(Error::invalid(
                "halton index range",
                format!("{start}..{start}+{count}"),
                "indices below 2^53",
            )),
        }
    }

    /// Writes point `index` into `out` (`out.len() == dim`).
    pub fn point(&self, index: u64, out: &mut [f64]) -> Result<()> {
        self.check_range(index, 1)?;
        for (o, &b) in out.iter_mut().zip(&self.bases) {
            *o = radical_inverse(index, b);
        }
        Ok(())
    }

    /// Fills `out` (row-major, `out.len() / dim` points) with the points of indices
    /// `start, start + 1, ...`, in parallel. Bit-identical to calling [`Halton::point`].
    pub fn fill(&self, start: u64, out: &mut [f64]) -> Result<()> {
        let d = self.dim();
        if !out.len().is_multiple_of(d) {
            return Err(crate::error::shape(
                "Halton output",
                format!("a multiple of the dimension {d}"),
                format!("{} values", out.len()),
            ));
        }
        let count = (out.len() / d) as u64;
        self.check_range(start, count)?;
        out.par_chunks_mut(FILL_CHUNK * d)
            .enumerate()
            .for_each(|(c, chunk)| {
                let first = start + (c * FILL_CHUNK) as u64;
                let n = (chunk.len() / d) as u64;
                for (j, &b) in self.bases.iter().enumerate() {
                    let mut counter = RadicalCounter::new(first, first + n, b);
                    for row in chunk.chunks_exact_mut(d) {
                        row[j] = counter.value();
                        counter.advance();
                    }
                }
            });
        Ok(())
    }

    /// The points of `indices` (strictly increasing) into `out`, row-major, in parallel:
    /// where a chunk's indices are dense (their range at most `SPARSE_SPAN` times their
    /// number) a digit counter steps through the range, elsewhere each index gets its own
    /// radical inverses. Bit-identical to calling [`Halton::point`] on each index.
    pub fn fill_indices(&self, indices: &[u64], out: &mut [f64]) -> Result<()> {
        let d = self.dim();
        if out.len() != indices.len() * d {
            return Err(crate::error::shape(
                "Halton output",
                format!(
                    "{} values ({} {d}-D points)",
                    indices.len() * d,
                    indices.len()
                ),
                format!("{}", out.len()),
            ));
        }
        let (Some(&first), Some(&last)) = (indices.first(), indices.last()) else {
            return Ok(());
        };
        if let Some(w) = indices.windows(2).find(|w| w[1] <= w[0]) {
            return Err(Error::invalid(
                "halton indices",
                format!("{} after {}", w[1], w[0]),
                "strictly increasing",
            ));
        }
        self.check_range(first, last - first + 1)?;
        out.par_chunks_mut(FILL_CHUNK * d)
            .zip(indices.par_chunks(FILL_CHUNK))
            .for_each(|(chunk, idx)| {
                let (lo, hi) = (idx[0], idx[idx.len() - 1]);
                if hi - lo >= SPARSE_SPAN * idx.len() as u64 {
                    for (row, &i) in chunk.chunks_exact_mut(d).zip(idx) {
                        for (o, &b) in row.iter_mut().zip(&self.bases) {
                            *o = radical_inverse(i, b);
                        }
                    }
                    return;
                }
                for (j, &b) in self.bases.iter().enumerate() {
                    let mut counter = RadicalCounter::new(lo, hi + 1, b);
                    let mut at = lo;
                    for (row, &i) in chunk.chunks_exact_mut(d).zip(idx) {
                        while at < i {
                            counter.advance();
                            at += 1;
                        }
                        row[j] = counter.value();
                    }
                }
            });
        Ok(())
    }

    /// `count` points from index `start`, row-major.
    pub fn points(&self, start: u64, count: usize) -> Result<Vec<f64>> {
        let mut out = vec![0.0; count * self.dim()];
        self.fill(start, &mut out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counter_matches_direct_radical_inverse() {
        for &b in &PRIMES[..6] {
            for &(start, end) in &[(0u64, 300u64), (1, 2), (999_999, 1_000_777), (8, 9)] {
                let mut c = RadicalCounter::new(start, end, b);
                for i in start..end {
                    assert_eq!(
                        c.value().to_bits(),
                        radical_inverse(i, b).to_bits(),
                        "b={b} i={i}"
                    );
                    c.advance();
                }
            }
        }
    }

    /// `fill_indices` on dense runs, sparse jumps and both in one set, against `point` bit
    /// for bit; unordered indices are refused.
    #[test]
    fn fill_indices_is_point_bit_for_bit() {
        let h = Halton::new(6).unwrap();
        let mut indices: Vec<u64> = (5..9_000).filter(|i| i % 3 != 0).collect();
        indices.extend((0..3_000u64).map(|k| 1_000_000 + 997 * k));
        indices.extend(123_456_789..123_460_000);
        let mut out = vec![0.0; indices.len() * 6];
        h.fill_indices(&indices, &mut out).unwrap();
        let mut p = [0.0; 6];
        for (row, &i) in out.chunks(6).zip(&indices) {
            h.point(i, &mut p).unwrap();
            for (a, b) in row.iter().zip(&p) {
                assert_eq!(a.to_bits(), b.to_bits(), "index {i}");
            }
        }
        assert!(h.fill_indices(&[3, 3], &mut [0.0; 12]).is_err());
        assert!(h.fill_indices(&[4, 2], &mut [0.0; 12]).is_err());
        assert!(h.fill_indices(&[1], &mut [0.0; 5]).is_err());
        h.fill_indices(&[], &mut []).unwrap();
    }

    #[test]
    fn rejects_bad_dimension_and_range() {
        assert!(Halton::new(0).is_err());
        assert!(Halton::new(33).is_err());
        let h = Halton::new(2).unwrap();
        assert!(h.points(MAX_INDEX - 1, 2).is_err());
        let mut odd = vec![0.0; 3];
        assert!(h.fill(0, &mut odd).is_err());
    }
}

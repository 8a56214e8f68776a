//! The sampler seam: which point set the inner products are averages over.
//!
//! - [`SamplerKind::Halton`]: the unscrambled Halton sequence of the paper ([`Halton`]), the
//!   default, unchanged bit for bit.
//! - [`SamplerKind::ScrambledHalton`]: Halton with **random digit permutations** (Owen,
//!   "A randomized Halton algorithm in R", 2017; what `scipy.stats.qmc.Halton(scramble=True)`
//!   does): digit `k` of coordinate `j` goes through its own uniformly random permutation
//!   `π_{j,k}` of `0..b_j`, the same for every point. Each point is then uniform on the unit
//!   cube, and the first `b^m` points of a coordinate still fall one in each interval
//!   `[i/b^m, (i+1)/b^m)` (the permutations map intervals onto intervals), so the
//!   stratification that gives QMC its rate is kept. Chosen over Owen's nested scrambling
//!   for Halton because one table lookup per digit is all it costs (nested scrambling
//!   needs a permutation per digit prefix, thousands of them per point in base 131).
//! - [`SamplerKind::Sobol`]: Sobol points with the Joe–Kuo direction numbers
//!   (`new-joe-kuo-6.21201`, S. Joe and F. Y. Kuo, "Constructing Sobol sequences with better
//!   two-dimensional projections", SIAM J. Sci. Comput. 30, 2008; the first 32 dimensions,
//!   [`JOE_KUO`]) and **Owen's nested uniform scrambling** in base 2: bit `k` of a
//!   coordinate is flipped by a random bit drawn from a hash of the coordinate, `k` and the
//!   point's `k` leading bits, so every elementary interval is permuted independently of
//!   the others (Owen 1995). The 32 bits of the direction numbers are followed by 21
//!   random bits (Owen's scramble of the point's zero tail), so points have f64
//!   resolution. Indices below 2^32.
//! - [`SamplerKind::Random`]: plain Monte Carlo, independent uniform points from a
//!   counter-based hash of (seed, index, coordinate): the `1/√N` baseline.
//!
//! Any of them takes a **Cranley–Patterson random shift** (`shift`): every coordinate moved
//! by its own uniform offset modulo 1, which makes even the unscrambled Halton set an
//! unbiased estimator.
//!
//! A randomised sampler is a pure function of its seed and the index: replicates are the
//! same sampler with seeds `seed, seed + 1, …`, and a shard of an index range is the same
//! points wherever it is computed. Coordinates are randomised independently, so the first
//! `d` coordinates of a `(d + p)`-dimensional point are the `d`-dimensional point (the
//! states of state × input pairs are the states' own samples). The hash is SplitMix64's finaliser (Steele, Lea and
//! Flood, 2014), the permutations are drawn by ChaCha8 seeded from it.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::qmc::{Halton, MAX_INDEX, PRIMES};
use crate::error::{Error, Result};

crate::choice! {
    /// Which point set the QMC inner products average over.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum SamplerKind: "sampler" {
        /// The unscrambled Halton sequence of the paper (the default).
        #[default]
        Halton = "halton",
        /// Halton with random digit permutations (Owen 2017), one per digit and coordinate.
        ScrambledHalton = "scrambled-halton",
        /// Sobol points (Joe–Kuo direction numbers) with Owen's nested uniform scrambling.
        Sobol = "sobol",
        /// Plain Monte Carlo: independent uniform points.
        Random = "random",
    }
}

/// Largest dimension of the Sobol sampler: the direction numbers tabulated in [`JOE_KUO`].
pub const SOBOL_MAX_DIM: usize = 32;

/// Sobol indices are 32-bit: the direction numbers have 32 bits.
pub const SOBOL_MAX_INDEX: u64 = 1 << 32;

/// Joe and Kuo's `new-joe-kuo-6.21201`, dimensions 2 to 32: the degree `s` of the primitive
/// polynomial, its middle coefficients `a`, and the initial direction numbers `m_1..m_s`.
/// Dimension 1 is the van der Corput sequence (every `m_k = 1`).
pub const JOE_KUO: [(u32, u32, &[u32]); 31] = [
    (1, 0, &[1]),
    (2, 1, &[1, 3]),
    (3, 1, &[1, 3, 1]),
    (3, 2, &[1, 1, 1]),
    (4, 1, &[1, 1, 3, 3]),
    (4, 4, &[1, 3, 5, 13]),
    (5, 2, &[1, 1, 5, 5, 17]),
    (5, 4, &[1, 1, 5, 5, 5]),
    (5, 7, &[1, 1, 7, 11, 19]),
    (5, 11, &[1, 1, 5, 1, 1]),
    (5, 13, &[1, 1, 1, 3, 11]),
    (5, 14, &[1, 3, 5, 5, 31]),
    (6, 1, &[1, 3, 3, 9, 7, 49]),
    (6, 13, &[1, 1, 1, 15, 21, 21]),
    (6, 16, &[1, 3, 1, 13, 27, 49]),
    (6, 19, &[1, 1, 1, 15, 7, 5]),
    (6, 22, &[1, 3, 1, 15, 13, 25]),
    (6, 25, &[1, 1, 5, 5, 19, 61]),
    (7, 1, &[1, 3, 7, 11, 23, 15, 103]),
    (7, 4, &[1, 3, 7, 13, 13, 15, 69]),
    (7, 7, &[1, 1, 3, 13, 7, 35, 63]),
    (7, 8, &[1, 3, 5, 9, 1, 25, 53]),
    (7, 14, &[1, 3, 1, 13, 9, 35, 107]),
    (7, 19, &[1, 3, 1, 5, 27, 61, 31]),
    (7, 21, &[1, 1, 5, 11, 19, 41, 61]),
    (7, 28, &[1, 3, 5, 3, 3, 13, 69]),
    (7, 31, &[1, 1, 7, 13, 1, 19, 1]),
    (7, 32, &[1, 3, 7, 5, 13, 19, 59]),
    (7, 37, &[1, 1, 3, 9, 25, 29, 41]),
    (7, 41, &[1, 3, 5, 13, 23, 1, 55]),
    (7, 42, &[1, 3, 7, 3, 13, 59, 17]),
];

/// Points per parallel task of [`PreparedSampler::fill`].
const FILL_CHUNK: usize = 4096;

/// 2^-53: the spacing of the f64 values the randomised samplers produce.
const ULP53: f64 = 1.0 / (1u64 << 53) as f64;

/// Domain tags of the hash, so the streams of different uses never coincide.
const TAG_SHIFT: u64 = 0x5348_4946_5400_0001;
const TAG_RANDOM: u64 = 0x5241_4e44_4f4d_0002;
const TAG_OWEN: u64 = 0x4f57_454e_0000_0003;
const TAG_PERM: u64 = 0x5045_524d_0000_0004;

/// A sampler: the kind, the seed of its randomisation and whether a random shift follows.
/// `Default` is the paper's unscrambled Halton sequence.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sampler {
    #[serde(default)]
    pub kind: SamplerKind,
    /// Seed of the scrambling, the random points or the shift (unused by the plain Halton
    /// sequence without a shift).
    #[serde(default)]
    pub seed: u64,
    /// A Cranley–Patterson random shift after the points are made.
    #[serde(default)]
    pub shift: bool,
}

impl Sampler {
    /// `kind` with `seed`, no shift.
    pub fn new(kind: SamplerKind, seed: u64) -> Self {
        Self {
            kind,
            seed,
            shift: false,
        }
    }

    /// Whether this is the default (written configurations leave it out).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Whether this is the paper's sequence, unrandomised (what the GPU kernels generate).
    pub fn is_plain_halton(&self) -> bool {
        self.kind == SamplerKind::Halton && !self.shift
    }

    /// What a device kernel of the sampler is compiled for: the kind and the shift (the
    /// seed is data, [`PreparedSampler::device_words`]).
    pub fn shape(&self) -> Sampler {
        Sampler { seed: 0, ..*self }
    }

    /// The shape's name in kernel labels: `sobol`, `halton+shift`.
    pub fn shape_key(&self) -> String {
        if self.shift {
            format!("{}+shift", self.kind.key())
        } else {
            self.kind.key().to_string()
        }
    }

    /// Whether the points depend on the seed (replicates differ).
    pub fn is_randomised(&self) -> bool {
        !self.is_plain_halton()
    }

    /// The same sampler with the seed of replicate `r` (`seed + r`).
    pub fn replicate(self, r: u64) -> Self {
        Self {
            seed: self.seed.wrapping_add(r),
            ..self
        }
    }

    /// How the sampler is written in summaries: `sobol (seed 3, shifted)`.
    pub fn label(&self) -> String {
        match (self.is_randomised(), self.shift) {
            (false, _) => self.kind.key().to_string(),
            (true, false) => format!("{} (seed {})", self.kind, self.seed),
            (true, true) => format!("{} (seed {}, shifted)", self.kind, self.seed),
        }
    }

    /// The largest index (exclusive) the sampler takes in `dim` dimensions.
    pub fn max_index(&self, dim: usize) -> u64 {
        match self.kind {
            SamplerKind::Halton | SamplerKind::Random => MAX_INDEX,
            SamplerKind::Sobol => SOBOL_MAX_INDEX,
            SamplerKind::ScrambledHalton => PRIMES[..dim.min(PRIMES.len())]
                .iter()
                .map(|&b| scramble_digits(b).1)
                .min()
                .unwrap_or(MAX_INDEX),
        }
    }

    /// The sampler ready for `dim`-dimensional points: its tables built, `dim` checked.
    pub fn prepare(&self, dim: usize) -> Result<PreparedSampler> {
        let max = match self.kind {
            SamplerKind::Sobol => SOBOL_MAX_DIM,
            _ => PRIMES.len(),
        };
        if dim == 0 || dim > max {
            return Err(Error::invalid(
                "sampler dimension",
                dim,
                if self.kind == SamplerKind::Sobol {
                    "1 to 32 (the tabulated Joe-Kuo direction numbers)"
                } else {
                    "1 to 32 (the number of tabulated prime bases)"
                },
            ));
        }
        let points = match self.kind {
            SamplerKind::Halton => Points::Halton(Halton::new(dim)?),
            SamplerKind::ScrambledHalton => Points::Scrambled(ScrambledHalton::new(dim, self.seed)),
            SamplerKind::Sobol => Points::Sobol(OwenSobol::new(dim, self.seed)),
            SamplerKind::Random => Points::Random { seed: self.seed },
        };
        let shift = self.shift.then(|| {
            (0..dim as u64)
                .map(|j| unit(hash3(self.seed, TAG_SHIFT, j)))
                .collect()
        });
        Ok(PreparedSampler {
            sampler: *self,
            dim,
            max_index: self.max_index(dim),
            points,
            shift,
        })
    }
}

impl std::fmt::Display for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

/// A sampler with its tables, for one dimension.
#[derive(Debug, Clone)]
pub struct PreparedSampler {
    sampler: Sampler,
    dim: usize,
    max_index: u64,
    points: Points,
    shift: Option<Vec<f64>>,
}

#[derive(Debug, Clone)]
enum Points {
    Halton(Halton),
    Scrambled(ScrambledHalton),
    Sobol(OwenSobol),
    Random { seed: u64 },
}

impl PreparedSampler {
    /// The sampler it was made from.
    pub fn sampler(&self) -> Sampler {
        self.sampler
    }

    /// Dimension of each point.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The largest index (exclusive) it takes.
    pub fn max_index(&self) -> u64 {
        self.max_index
    }

    /// The shift's offsets, one per coordinate, where the sampler shifts.
    pub fn shift_values(&self) -> Option<&[f64]> {
        self.shift.as_deref()
    }

    /// The tables the GPU kernels read (`sampler_u32` in `shaders/sampler.wgsl`), the
    /// 64-bit words low word first:
    /// - scrambled Halton: each coordinate's permutations, digit by digit, `b` entries each
    ///   (offsets in [`scrambled_layout`]);
    /// - Sobol: each coordinate's 32 direction numbers, then each coordinate's seed;
    /// - Monte Carlo: `seed ^ tag`, then each coordinate's inner hash `mix64(j + GOLDEN)`;
    /// - Halton: one unread word (a binding is never empty).
    pub fn device_words(&self) -> Vec<u32> {
        let split = |w: u64| [w as u32, (w >> 32) as u32];
        match &self.points {
            Points::Halton(_) => vec![0],
            Points::Scrambled(s) => s.perms.iter().flatten().flatten().copied().collect(),
            Points::Sobol(s) => {
                s.v.iter()
                    .flatten()
                    .copied()
                    .chain(s.seeds.iter().flat_map(|&w| split(w)))
                    .collect()
            }
            Points::Random { seed } => std::iter::once(*seed ^ TAG_RANDOM)
                .chain((0..self.dim as u64).map(|j| mix64(j.wrapping_add(GOLDEN))))
                .flat_map(split)
                .collect(),
        }
    }

    fn check_range(&self, start: u64, count: u64) -> Result<()> {
        match start.checked_add(count) {
            Some(end) if end <= self.max_index => Ok(()),
            _ => Err(Error::invalid(
                "sampler index range",
                format!("{start}..{start}+{count}"),
                match self.sampler.kind {
                    SamplerKind::Sobol => "indices below 2^32 (32-bit direction numbers)",
                    SamplerKind::ScrambledHalton => {
                        "indices below the scrambled digits' reach (b^K <= 2^53 in every base)"
                    }
                    _ => "indices below 2^53",
                },
            )),
        }
    }

    /// Coordinate `j` of point `index` before the shift.
    #[inline]
    fn coordinate(&self, index: u64, j: usize) -> f64 {
        match &self.points {
            Points::Halton(h) => super::qmc::radical_inverse(index, h.bases()[j]),
            Points::Scrambled(s) => s.coordinate(index, j),
            Points::Sobol(s) => s.coordinate(index, j),
            Points::Random { seed } => unit(hash3(*seed ^ TAG_RANDOM, index, j as u64)),
        }
    }

    /// Writes point `index` into `out` (`out.len() == dim`).
    pub fn point(&self, index: u64, out: &mut [f64]) -> Result<()> {
        self.check_range(index, 1)?;
        for (j, o) in out.iter_mut().enumerate().take(self.dim) {
            *o = self.coordinate(index, j);
        }
        self.apply_shift(out);
        Ok(())
    }

    fn apply_shift(&self, row: &mut [f64]) {
        if let Some(u) = &self.shift {
            for (v, s) in row.iter_mut().zip(u) {
                let x = *v + s;
                *v = if x >= 1.0 { x - 1.0 } else { x };
            }
        }
    }

    /// Fills `out` (row-major) with the points of indices `start, start + 1, …`, in
    /// parallel; bit-identical to [`PreparedSampler::point`] (the plain Halton sequence
    /// through [`Halton::fill`]'s digit counters).
    pub fn fill(&self, start: u64, out: &mut [f64]) -> Result<()> {
        let d = self.dim;
        if !out.len().is_multiple_of(d) {
            return Err(crate::error::shape(
                "sampler output",
                format!("a multiple of the dimension {d}"),
                format!("{} values", out.len()),
            ));
        }
        self.check_range(start, (out.len() / d) as u64)?;
        if let Points::Halton(h) = &self.points {
            h.fill(start, out)?;
        } else if let Points::Scrambled(s) = &self.points {
            // A digit counter per coordinate: one exact integer update per point.
            out.par_chunks_mut(FILL_CHUNK * d)
                .enumerate()
                .for_each(|(c, chunk)| {
                    let first = start + (c * FILL_CHUNK) as u64;
                    for j in 0..d {
                        s.fill_column(j, first, chunk, d);
                    }
                });
        } else {
            out.par_chunks_mut(FILL_CHUNK * d)
                .enumerate()
                .for_each(|(c, chunk)| {
                    let first = start + (c * FILL_CHUNK) as u64;
                    for (k, row) in chunk.chunks_exact_mut(d).enumerate() {
                        for (j, v) in row.iter_mut().enumerate() {
                            *v = self.coordinate(first + k as u64, j);
                        }
                    }
                });
        }
        if self.shift.is_some() {
            out.par_chunks_mut(d).for_each(|row| self.apply_shift(row));
        }
        Ok(())
    }

    /// The points of `indices` into `out`, row-major; bit-identical to
    /// [`PreparedSampler::point`] on each.
    pub fn fill_indices(&self, indices: &[u64], out: &mut [f64]) -> Result<()> {
        let d = self.dim;
        if out.len() != indices.len() * d {
            return Err(crate::error::shape(
                "sampler output",
                format!("{} values", indices.len() * d),
                format!("{}", out.len()),
            ));
        }
        if let Some(&max) = indices.iter().max() {
            self.check_range(max, 1)?;
        }
        if let Points::Halton(h) = &self.points {
            h.fill_indices(indices, out)?;
        } else {
            out.par_chunks_mut(d).zip(indices).for_each(|(row, &i)| {
                for (j, v) in row.iter_mut().enumerate() {
                    *v = self.coordinate(i, j);
                }
            });
        }
        if self.shift.is_some() {
            out.par_chunks_mut(d).for_each(|row| self.apply_shift(row));
        }
        Ok(())
    }

    /// `count` points from index `start`, row-major.
    pub fn points(&self, start: u64, count: usize) -> Result<Vec<f64>> {
        let mut out = vec![0.0; count * self.dim];
        self.fill(start, &mut out)?;
        Ok(out)
    }
}

/// SplitMix64's finaliser: a bijection of `u64` whose output bits each depend on every
/// input bit.
#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The golden-ratio increment of SplitMix64 (odd: multiplying by it is a bijection).
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// A hash of three words.
#[inline]
fn hash3(a: u64, b: u64, c: u64) -> u64 {
    mix64(a ^ mix64(b ^ mix64(c.wrapping_add(GOLDEN))))
}

/// The top 53 bits of `h` as a number in `[0, 1)`.
#[inline]
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * ULP53
}

/// Digits `K` of a scrambled base-`b` coordinate and `b^K`: the most digits whose weights
/// keep the numerator an exact f64 integer (`b^K <= 2^53`), so the value has the spacing
/// `b^-K` (at most `b · 2^-53`) and indices below `b^K` keep all their digits.
fn scramble_digits(b: u32) -> (usize, u64) {
    let b = u64::from(b);
    let (mut k, mut p) = (0usize, 1u64);
    while p <= (1u64 << 53) / b {
        p *= b;
        k += 1;
    }
    (k, p)
}

/// Where the scrambled Halton coordinates' permutations lie in
/// [`PreparedSampler::device_words`]: per coordinate, its base `b`, the offset of its
/// first table, its digits `K` and `b^K`.
pub fn scrambled_layout(dim: usize) -> Vec<(u32, usize, usize, u64)> {
    let mut at = 0;
    PRIMES
        .iter()
        .take(dim)
        .map(|&b| {
            let (k, p) = scramble_digits(b);
            let entry = (b, at, k, p);
            at += k * b as usize;
            entry
        })
        .collect()
}

/// Halton with random digit permutations: `perms[j][k]` permutes digit `k` of coordinate
/// `j`.
#[derive(Debug, Clone)]
struct ScrambledHalton {
    bases: Vec<u64>,
    digits: Vec<usize>,
    den: Vec<f64>,
    perms: Vec<Vec<Vec<u32>>>,
}

impl ScrambledHalton {
    fn new(dim: usize, seed: u64) -> Self {
        let (mut bases, mut digits, mut den, mut perms) = (vec![], vec![], vec![], vec![]);
        for (j, &b) in PRIMES[..dim].iter().enumerate() {
            // Each coordinate's tables from its own stream: the first coordinates of a
            // longer point are the shorter point's.
            let mut rng = ChaCha8Rng::seed_from_u64(hash3(seed, TAG_PERM, j as u64));
            let (k, p) = scramble_digits(b);
            let tables = (0..k)
                .map(|_| {
                    let mut t: Vec<u32> = (0..b).collect();
                    t.shuffle(&mut rng);
                    t
                })
                .collect();
            bases.push(u64::from(b));
            digits.push(k);
            den.push(p as f64);
            perms.push(tables);
        }
        Self {
            bases,
            digits,
            den,
            perms,
        }
    }

    /// Coordinate `j` of the points `first, first + 1, …` into every `d`-th value of
    /// `rows` (row-major): a counter of the index's digits whose exact numerator changes by
    /// one permuted digit per step (and a carry), so every value is
    /// [`ScrambledHalton::coordinate`]'s bit for bit.
    fn fill_column(&self, j: usize, first: u64, rows: &mut [f64], d: usize) {
        let (b, perms, k_max) = (self.bases[j], &self.perms[j], self.digits[j]);
        let mut weights = vec![0u64; k_max];
        let mut w = 1u64;
        for slot in weights.iter_mut().rev() {
            *slot = w;
            w *= b;
        }
        let mut digits = vec![0u64; k_max];
        let (mut i, mut num) = (first, 0u64);
        for k in 0..k_max {
            digits[k] = i % b;
            i /= b;
            num += u64::from(perms[k][digits[k] as usize]) * weights[k];
        }
        for row in rows.chunks_exact_mut(d) {
            row[j] = num as f64 / self.den[j];
            for k in 0..k_max {
                let (dk, wk, table) = (digits[k], weights[k], &perms[k]);
                let next = if dk + 1 < b { dk + 1 } else { 0 };
                num =
                    num - u64::from(table[dk as usize]) * wk + u64::from(table[next as usize]) * wk;
                digits[k] = next;
                if next != 0 {
                    break;
                }
            }
        }
    }

    /// `Σ_k π_k(d_k) b^(K-1-k) / b^K`: an exact integer over an exact power, divided once.
    #[inline]
    fn coordinate(&self, index: u64, j: usize) -> f64 {
        let (b, perms) = (self.bases[j], &self.perms[j]);
        let (mut i, mut num) = (index, 0u64);
        for table in perms.iter().take(self.digits[j]) {
            num = num * b + u64::from(table[(i % b) as usize]);
            i /= b;
        }
        num as f64 / self.den[j]
    }
}

/// Sobol points with Owen's nested uniform scrambling.
#[derive(Debug, Clone)]
struct OwenSobol {
    /// Direction numbers `v[j][k]` (32-bit, bit 31 the first binary digit).
    v: Vec<[u32; 32]>,
    /// Per-coordinate seeds of the scrambling.
    seeds: Vec<u64>,
}

impl OwenSobol {
    fn new(dim: usize, seed: u64) -> Self {
        let v = (0..dim).map(direction_numbers).collect();
        let seeds = (0..dim as u64).map(|j| hash3(seed, TAG_OWEN, j)).collect();
        Self { v, seeds }
    }

    /// The unscrambled 32-bit Sobol integer of coordinate `j` (natural index order).
    #[inline]
    fn integer(&self, index: u64, j: usize) -> u32 {
        let (mut i, mut x, mut k) = (index, 0u32, 0usize);
        while i > 0 {
            if i & 1 == 1 {
                x ^= self.v[j][k];
            }
            i >>= 1;
            k += 1;
        }
        x
    }

    #[inline]
    fn coordinate(&self, index: u64, j: usize) -> f64 {
        let x = self.integer(index, j);
        let s = self.seeds[j];
        // Bit k (from the top) flipped by a hash of its k leading bits of the original: one
        // mix of the seed and the injective key (prefix, k) per bit.
        let mut flips = 0u32;
        for k in 0..32u32 {
            let prefix = if k == 0 { 0 } else { u64::from(x >> (32 - k)) };
            let key = ((prefix << 6) | u64::from(k)).wrapping_mul(GOLDEN);
            let bit = mix64(s ^ key) >> 63;
            flips |= (bit as u32) << (31 - k);
        }
        let head = u64::from(x ^ flips);
        // The zero tail, scrambled: 21 uniform bits that depend on all 32 leading bits.
        let tail = hash3(s, 32, u64::from(x)) >> 43;
        ((head << 21) | tail) as f64 * ULP53
    }
}

/// The 32 direction numbers of Sobol coordinate `j` (0-based) from [`JOE_KUO`] (Bratley and
/// Fox's recurrence, as Joe and Kuo's own generator computes them).
pub fn direction_numbers(j: usize) -> [u32; 32] {
    let mut v = [0u32; 32];
    if j == 0 {
        for (k, slot) in v.iter_mut().enumerate() {
            *slot = 1u32 << (31 - k);
        }
        return v;
    }
    let (s, a, m) = JOE_KUO[j - 1];
    let s = s as usize;
    for k in 0..s.min(32) {
        v[k] = m[k] << (31 - k);
    }
    for k in s..32 {
        let mut x = v[k - s] ^ (v[k - s] >> s);
        for i in 1..s {
            if (a >> (s - 1 - i)) & 1 == 1 {
                x ^= v[k - i];
            }
        }
        v[k] = x;
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::choice::Choice;

    /// The first Sobol points as Joe and Kuo's generator gives them (natural order agrees
    /// with the Gray-code order on the first point of each power of two and, as a set, on
    /// each first `2^m`).
    #[test]
    fn unscrambled_sobol_integers_are_joe_kuos() {
        let s = OwenSobol::new(3, 0);
        let value = |i: u64, j: usize| f64::from(s.integer(i, j)) / 2f64.powi(32);
        assert_eq!([value(1, 0), value(1, 1), value(1, 2)], [0.5, 0.5, 0.5]);
        // Natural index 2 is Gray-code point 3 (0.25, 0.75, 0.75); index 3 is point 2.
        assert_eq!([value(2, 0), value(2, 1), value(2, 2)], [0.25, 0.75, 0.75]);
        assert_eq!([value(3, 0), value(3, 1), value(3, 2)], [0.75, 0.25, 0.25]);
    }

    #[test]
    fn the_default_is_the_plain_halton_sequence_bit_for_bit() {
        let p = Sampler::default().prepare(6).unwrap();
        let h = Halton::new(6).unwrap();
        let (a, b) = (
            p.points(12_345, 3_000).unwrap(),
            h.points(12_345, 3_000).unwrap(),
        );
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    }

    #[test]
    fn fill_and_fill_indices_are_point_bit_for_bit() {
        for kind in SamplerKind::ALL.iter().copied() {
            for shift in [false, true] {
                let s = Sampler {
                    kind,
                    seed: 7,
                    shift,
                }
                .prepare(5)
                .unwrap();
                let pts = s.points(1_000, 500).unwrap();
                let idx: Vec<u64> = (1_000..1_500).collect();
                let mut again = vec![0.0; pts.len()];
                s.fill_indices(&idx, &mut again).unwrap();
                let mut one = [0.0; 5];
                for (k, row) in pts.chunks(5).enumerate() {
                    s.point(1_000 + k as u64, &mut one).unwrap();
                    assert_eq!(row, one, "{kind} shift {shift} index {}", 1_000 + k);
                    assert!(row.iter().all(|v| (0.0..1.0).contains(v)), "{row:?}");
                }
                assert_eq!(pts, again, "{kind} shift {shift}");
            }
        }
    }

    /// The scrambled Halton counter over chunk boundaries and long carries, at a large
    /// index, against each point's own digits.
    #[test]
    fn the_scrambled_counter_is_each_points_digits() {
        let s = Sampler::new(SamplerKind::ScrambledHalton, 3)
            .prepare(6)
            .unwrap();
        let start = (1u64 << 40) - 5_000;
        let pts = s.points(start, 10_000).unwrap();
        let mut one = [0.0; 6];
        for (k, row) in pts.chunks(6).enumerate() {
            s.point(start + k as u64, &mut one).unwrap();
            assert_eq!(row, one, "index {}", start + k as u64);
        }
    }

    /// The first coordinates of a longer point are the shorter point, for every sampler.
    #[test]
    fn points_of_more_dimensions_extend_the_shorter_ones() {
        for kind in SamplerKind::ALL.iter().copied() {
            let mut s = Sampler::new(kind, 11);
            s.shift = true;
            let (short, long) = (s.prepare(2).unwrap(), s.prepare(5).unwrap());
            let (a, b) = (
                short.points(77, 300).unwrap(),
                long.points(77, 300).unwrap(),
            );
            for (x, y) in a.chunks(2).zip(b.chunks(5)) {
                assert_eq!(x, &y[..2], "{kind}");
            }
        }
    }

    #[test]
    fn bad_dimensions_and_ranges_are_errors() {
        assert!(Sampler::new(SamplerKind::Sobol, 0).prepare(33).is_err());
        assert!(Sampler::new(SamplerKind::Random, 0).prepare(0).is_err());
        let s = Sampler::new(SamplerKind::Sobol, 0).prepare(2).unwrap();
        assert!(s.points(SOBOL_MAX_INDEX - 1, 1).is_ok());
        assert!(s.points(SOBOL_MAX_INDEX - 1, 2).is_err());
        let s = Sampler::new(SamplerKind::ScrambledHalton, 0);
        let max = s.max_index(32);
        assert!(max > 1 << 40, "{max}");
        assert!(s.prepare(32).unwrap().points(max, 1).is_err());
    }
}

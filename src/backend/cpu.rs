//! The CPU backend: the f64, rayon-parallel reference of every [`Compute`] operation. The
//! GPU kernels (`crate::backend::gpu`) follow these functions step for step and are tested against
//! them.

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::backend::{check_lifted, check_pairs, Compute, Reduction, SampleBlock};
use crate::error::{Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::Integrator;
use crate::kde::dense::{add_gram, mirror_lower};
use crate::kde::{default_block, Gram, QrReducer, RowSource, Solver};
use crate::observables::Observables;
use crate::sampling::sampler::{PreparedSampler, Sampler};
use crate::system::System;

/// Rows lifted and reduced at a time per thread by the Gram reduction: memory stays
/// `O(chunk · m)`, not `O(N m)`.
const GRAM_CHUNK: usize = 1024;

/// The CPU reference: f64, rayon-parallel.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cpu;

impl Compute for Cpu {
    fn name(&self) -> String {
        format!("cpu ({} threads, f64)", rayon::current_num_threads())
    }

    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock> {
        sample_block(sys, start, count)
    }

    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>> {
        integrator.flow_map(sys, states)
    }

    fn forced_flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: &[f64],
    ) -> Result<Vec<f64>> {
        integrator.forced_flow_map(sys, states, inputs)
    }

    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
        gram(obs, x, fx)
    }

    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
        gram_lifted(m, z, zf)
    }

    fn reduction<'a>(
        &'a self,
        obs: &'a dyn Observables,
        _solver: Solver,
    ) -> Result<Box<dyn Reduction + 'a>> {
        Ok(Box::new(QrReduction::new(obs, default_block(obs.dim()))?))
    }

    fn trajectories(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        x0: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        integrator.trajectories(sys, x0, steps)
    }
}

/// The CPU reference of one sample block: Halton points `start .. start + count`, scaled
/// to the box (`x_j = lo_j + (hi_j - lo_j) u_j`), filtered by `H(x) <= H_max` in f64.
pub fn sample_block<S: System + ?Sized>(sys: &S, start: u64, count: u64) -> Result<SampleBlock> {
    sample_block_with(sys, &Sampler::default(), start, count)
}

/// [`sample_block`] of the points of `sampler` (the default: the Halton sequence, the same
/// points bit for bit).
pub fn sample_block_with<S: System + ?Sized>(
    sys: &S,
    sampler: &Sampler,
    start: u64,
    count: u64,
) -> Result<SampleBlock> {
    let d = sys.dim();
    let points = sampler.prepare(d)?;
    let n = usize::try_from(count)
        .map_err(|_| Error::invalid("block size", count, "fits in memory"))?;
    let mut pts = points.points(start, n)?;
    let bounds = sys.bounds();
    let h_max = sys.h_max();
    pts.par_chunks_mut(d).for_each(|p| {
        for (v, b) in p.iter_mut().zip(bounds) {
            *v = b.lo + b.width() * *v;
        }
    });
    let mut energy = vec![0.0; n];
    sys.energies(&pts, &mut energy)?;
    let keep: Vec<bool> = energy.iter().map(|&h| h <= h_max).collect();
    let kept = keep.iter().filter(|&&k| k).count();
    let mut block = SampleBlock {
        states: Vec::with_capacity(kept * d),
        indices: Vec::with_capacity(kept),
    };
    for (i, (p, _)) in pts
        .chunks_exact(d)
        .zip(&keep)
        .enumerate()
        .filter(|(_, (_, &k))| k)
    {
        block.states.extend_from_slice(p);
        block.indices.push(start + i as u64);
    }
    Ok(block)
}

/// The box-scaled f64 Halton points of the given indices (row-major): the exact states of
/// samples whose indices are known (a GPU's accepted set; strictly increasing, as every
/// sample set's are).
pub fn states_of_indices<S: System + ?Sized>(sys: &S, indices: &[u64]) -> Result<Vec<f64>> {
    states_of_indices_with(sys, &Sampler::default().prepare(sys.dim())?, indices)
}

/// [`states_of_indices`] of the points of `sampler`: the states [`sample_block_with`] gives
/// those indices, bit for bit.
pub fn states_of_indices_with<S: System + ?Sized>(
    sys: &S,
    sampler: &PreparedSampler,
    indices: &[u64],
) -> Result<Vec<f64>> {
    let d = sys.dim();
    if sampler.dim() != d {
        return Err(crate::error::shape(
            "sampler",
            format!("{d}-D points"),
            format!("{}-D", sampler.dim()),
        ));
    }
    let bounds = sys.bounds();
    let mut out = vec![0.0; indices.len() * d];
    sampler.fill_indices(indices, &mut out)?;
    out.par_chunks_mut(d).for_each(|x| {
        for (v, b) in x.iter_mut().zip(bounds) {
            *v = b.lo + b.width() * *v;
        }
    });
    Ok(out)
}

struct GramAcc {
    r: DMatrix<f64>,
    q: DMatrix<f64>,
    z: Vec<f64>,
    zf: Vec<f64>,
}

/// The CPU reference of the Gram reduction, f64, parallel over chunks of rows.
///
/// `x` and `fx` are row-major states of equal count; each chunk is lifted into
/// `Z^T` (`m × c`, a column per sample) and added as `R += Z^T Z`, `Q += Z'^T Z`.
pub fn gram(obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
    let (d, m) = (obs.state_dim(), obs.dim());
    let n = check_pairs(obs, x, fx)?;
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
    let mut r = acc.r;
    mirror_lower(&mut r);
    Gram::from_sums(r, acc.q, n)
}

/// The CPU reference of the Gram reduction of rows lifted already (`z`, `zf`: row-major,
/// `m` values per sample), in the same chunks as [`gram`].
pub fn gram_lifted(m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
    let n = check_lifted(m, z, zf)?;
    let init = || (DMatrix::zeros(m, m), DMatrix::zeros(m, m));
    let (r, q) = z
        .par_chunks(GRAM_CHUNK * m)
        .zip(zf.par_chunks(GRAM_CHUNK * m))
        .fold(init, |(mut r, mut q), (zc, fc)| {
            add_rows(&mut r, &mut q, zc, fc, m);
            (r, q)
        })
        .reduce(init, |(r, q), (r2, q2)| (r + r2, q + q2));
    let mut r = r;
    mirror_lower(&mut r);
    Gram::from_sums(r, q, n)
}

/// `R += Z^T Z` (its lower triangle), `Q += Z'^T Z` for `c` lifted rows stored row-major
/// (`c × m`), i.e. the column-major `Z^T`.
fn add_rows(r: &mut DMatrix<f64>, q: &mut DMatrix<f64>, z: &[f64], zf: &[f64], m: usize) {
    add_gram(r.as_mut_slice(), q.as_mut_slice(), z, zf, m);
}

/// The CPU reference of [`Compute::reduction`]: the streamed QR ([`QrReducer`]) of the pairs
/// lifted in f64, each leaf of rows lifted where it is factored (so at most the leaves in
/// flight are lifted at a time), and the factor is that of the exact rows.
pub struct QrReduction<'a> {
    obs: &'a dyn Observables,
    qr: QrReducer,
}

impl<'a> QrReduction<'a> {
    /// A reduction of pairs lifted by `obs`, with leaf blocks of `block` rows.
    pub fn new(obs: &'a dyn Observables, block: usize) -> Result<Self> {
        let qr = QrReducer::new(obs.dim(), obs.state_dim(), block)?;
        Ok(Self { obs, qr })
    }
}

/// Pairs `(x, F(x))` as a row source: each range of rows lifted on demand.
struct LiftRows<'a> {
    obs: &'a dyn Observables,
    x: &'a [f64],
    fx: &'a [f64],
}

impl RowSource for LiftRows<'_> {
    fn len(&self) -> usize {
        self.x.len() / self.obs.state_dim()
    }
    fn fill(&self, start: usize, z: &mut [f64], zf: &mut [f64]) -> Result<()> {
        let d = self.obs.state_dim();
        let rows = z.len() / self.obs.dim();
        let range = start * d..(start + rows) * d;
        self.obs.lift_batch(&self.x[range.clone()], z)?;
        self.obs.lift_batch(&self.fx[range], zf)
    }
}

impl Reduction for QrReduction<'_> {
    fn push(&mut self, x: &[f64], fx: &[f64]) -> Result<()> {
        check_pairs(self.obs, x, fx)?;
        let (obs, qr) = (self.obs, &mut self.qr);
        qr.push_source(&LiftRows { obs, x, fx })
    }

    fn finish_partial(self: Box<Self>) -> Result<crate::kde::Partial> {
        self.qr.finish_partial()
    }
}

//! Streaming QMC reductions: sample → flow map → reduce, block by block, so the memory of
//! a run does not grow with N (host and device alike). This is how a high-N run (N = 1e7
//! and beyond) is done.

use std::time::Instant;

use nalgebra::DMatrix;

use crate::backend::Compute;
use crate::error::Result;
use crate::integrate::Integrator;
use crate::kde::{Factor, Gram, Partial, Solver};
use crate::observables::Observables;
use crate::sampling::{for_each_block, SampleRequest, Sampler};
use crate::system::System;

/// What a streamed reduction took.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StreamStats {
    /// Accepted samples and raw Halton indices drawn.
    pub n_samples: u64,
    pub raw_count: u64,
    pub sample_s: f64,
    pub flow_s: f64,
    pub reduce_s: f64,
}

/// Calls `each(x, F(x))` for every block of the QMC sample set of `request` (Halton indices
/// from `start`, blocks of [`crate::sampling::BLOCK`] indices) on `compute`, timing the
/// phases (`reduce_s` is the time spent in `each`). `progress` gets the raw indices drawn
/// so far.
#[allow(clippy::too_many_arguments)]
pub fn for_each_pair_block(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
    each: &mut dyn FnMut(&[f64], &[f64]) -> Result<()>,
) -> Result<StreamStats> {
    let (mut flow_s, mut reduce_s) = (0.0, 0.0);
    let t0 = Instant::now();
    let (n, raw_count) = for_each_block(
        compute,
        sys,
        sampler,
        request,
        start,
        progress,
        &mut |block| {
            let t = Instant::now();
            let fx = compute.flow_map(sys, integrator, &block.states)?;
            flow_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            each(&block.states, &fx)?;
            reduce_s += t.elapsed().as_secs_f64();
            Ok(())
        },
    )?;
    Ok(StreamStats {
        n_samples: n,
        raw_count,
        sample_s: (t0.elapsed().as_secs_f64() - flow_s - reduce_s).max(0.0),
        flow_s,
        reduce_s,
    })
}

/// The least-squares factor of the streamed QMC pairs lifted by `obs`, reduced on
/// `compute` for `solver`.
#[allow(clippy::too_many_arguments)]
pub fn qmc_factor(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    obs: &dyn Observables,
    solver: Solver,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<(Factor, StreamStats)> {
    let (partial, stats) = qmc_partial(
        compute, sys, integrator, obs, solver, sampler, request, start, progress,
    )?;
    let t = Instant::now();
    let factor = partial.into_factor()?;
    let stats = StreamStats {
        reduce_s: stats.reduce_s + t.elapsed().as_secs_f64(),
        ..stats
    };
    Ok((factor, stats))
}

/// [`qmc_factor`] before it is scaled by the number of pairs: the partial factor of one
/// index range, which merges exactly with other ranges' (a shard's, [`Partial`]).
#[allow(clippy::too_many_arguments)]
pub fn qmc_partial(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    obs: &dyn Observables,
    solver: Solver,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<(Partial, StreamStats)> {
    let mut reduction = compute.reduction(obs, solver)?;
    let stats = for_each_pair_block(
        compute,
        sys,
        integrator,
        sampler,
        request,
        start,
        progress,
        &mut |x, fx| reduction.push(x, fx),
    )?;
    let t = Instant::now();
    let partial = reduction.finish_partial()?;
    let stats = StreamStats {
        reduce_s: stats.reduce_s + t.elapsed().as_secs_f64(),
        ..stats
    };
    Ok((partial, stats))
}

/// `R = mean z(x) z(x)^T`, `Q = mean z(F(x)) z(x)^T` over the streamed QMC pairs (the
/// sums of [`Compute::gram`] block by block; equal to the Gram of the whole stored set up
/// to f64 rounding of the block sums).
#[allow(clippy::too_many_arguments)]
pub fn qmc_gram(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    obs: &dyn Observables,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<(Gram, StreamStats)> {
    let m = obs.dim();
    let mut r = DMatrix::<f64>::zeros(m, m);
    let mut q = DMatrix::<f64>::zeros(m, m);
    let stats = for_each_pair_block(
        compute,
        sys,
        integrator,
        &Sampler::default(),
        request,
        start,
        progress,
        &mut |x, fx| {
            let g = compute.gram(obs, x, fx)?;
            // Back from means to sums (exact up to one rounding).
            let w = g.n as f64;
            r += g.r * w;
            q += g.q * w;
            Ok(())
        },
    )?;
    Ok((Gram::from_sums(r, q, stats.n_samples as usize)?, stats))
}

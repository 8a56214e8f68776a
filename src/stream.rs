//! Streaming QMC inner products: sample → flow map → Gram sums, block by block, so the
//! memory of a run does not grow with N (host and device alike). This is how a high-N run
//! (N = 1e7 and beyond) is done; its result equals the Gram of the whole stored set up to
//! f64 rounding of the block sums.

use std::time::Instant;

use nalgebra::DMatrix;

use crate::compute::Compute;
use crate::error::Result;
use crate::integrate::Integrator;
use crate::kde::Gram;
use crate::observables::Observables;
use crate::sampling::{for_each_block, SampleRequest};
use crate::system::System;

/// The Gram pair of a streamed sample set and what it took.
#[derive(Debug, Clone)]
pub struct QmcGram {
    pub gram: Gram,
    /// Raw Halton indices drawn.
    pub raw_count: u64,
    pub sample_s: f64,
    pub flow_s: f64,
    pub gram_s: f64,
}

/// `R = mean z(x) z(x)^T`, `Q = mean z(F(x)) z(x)^T` over the QMC sample set of `request`
/// (Halton indices from `start`), one block of [`crate::sampling::BLOCK`] indices at a
/// time through `compute`. `progress` gets the raw indices drawn so far.
pub fn qmc_gram(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    obs: &dyn Observables,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<QmcGram> {
    let m = obs.dim();
    let mut r = DMatrix::<f64>::zeros(m, m);
    let mut q = DMatrix::<f64>::zeros(m, m);
    let (mut flow_s, mut gram_s) = (0.0, 0.0);
    let t0 = Instant::now();
    let (n, raw_count) = for_each_block(compute, sys, request, start, progress, &mut |block| {
        let t = Instant::now();
        let fx = compute.flow_map(sys, integrator, &block.states)?;
        flow_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let g = compute.gram(obs, &block.states, &fx)?;
        // Back from means to sums (exact up to one rounding).
        let w = g.n as f64;
        r += g.r * w;
        q += g.q * w;
        gram_s += t.elapsed().as_secs_f64();
        Ok(())
    })?;
    let total = t0.elapsed().as_secs_f64();
    Ok(QmcGram {
        gram: Gram::from_sums(r, q, n as usize)?,
        raw_count,
        sample_s: (total - flow_s - gram_s).max(0.0),
        flow_s,
        gram_s,
    })
}

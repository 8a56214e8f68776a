//! Stage 4 of every experiment: observables + pairs → the least-squares factor on a
//! [`Compute`] device → `A` solved in f64 on the host ([`fit`]).

pub mod eval;

use std::time::Instant;

use crate::backend::Compute;
use crate::error::{Error, Result};
use crate::integrate::Integrator;
use crate::kde::{solve, Factor, KdeOptions, Koopman};
use crate::observables::Observables;
use crate::sampling::stream::qmc_factor;
use crate::sampling::{SampleRequest, Sampler};
use crate::system::System;
use crate::util::progress::Progress;
use crate::util::timings::Timings;

/// Fewer than `d + 1` pairs cannot determine even a linear model of the state (it has
/// `d` coefficients per row, plus the data's offset); refuse them rather than report a
/// fit of noise. (Fewer pairs than observables is allowed, with a warning:
/// [`crate::kde::Diagnostics::warnings`].)
pub fn check_sample_count(n: usize, d: usize) -> Result<()> {
    check_sample_count_with_inputs(n, d, 0)
}

/// [`check_sample_count`] for a model with `p` inputs `z' = A z + B u`: its state rows have
/// `d + p` coefficients, so fewer than `d + p + 1` pairs are refused.
pub fn check_sample_count_with_inputs(n: usize, d: usize, p: usize) -> Result<()> {
    if p > 0 && n < d + p + 1 {
        return Err(Error::EmptySampleSet(format!(
            "{n} samples over state x input, fewer than the {} that a model of {d} state variables and {p} inputs needs at the very least (raise the sample count)",
            d + p + 1
        )));
    }
    if n < d + 1 {
        return Err(Error::EmptySampleSet(format!(
            "{n} samples in the energy region, fewer than the {} that a model of {d} state variables needs at the very least (raise the sample count)",
            d + 1
        )));
    }
    Ok(())
}

/// The pairs a fit reduces.
#[derive(Debug, Clone, Copy)]
pub enum FitData<'a> {
    /// Pairs in memory (row-major states).
    Pairs { x: &'a [f64], fx: &'a [f64] },
    /// The QMC set of `request` from Halton index `start`, sampled, flowed and reduced one
    /// block at a time: memory flat in N.
    Stream {
        request: SampleRequest,
        start: u64,
        sampler: Sampler,
    },
    /// The factor of the pairs, reduced already (a sharded run's, merged), of `raw_count`
    /// sampler indices.
    Factor { factor: &'a Factor, raw_count: u64 },
}

/// A fitted Koopman matrix and the factor it was solved from (which evaluates the exact
/// training error of any other `A` on the same pairs).
#[derive(Debug, Clone)]
pub struct Fit {
    pub koopman: Koopman,
    pub factor: Factor,
    /// Raw Halton indices behind a streamed fit.
    pub raw_count: Option<u64>,
}

/// The least-squares factor of `data` lifted by `obs` on `compute`, then `A` with `opts` in
/// f64 on the host. `sys` and `integrator` make the pairs of [`FitData::Stream`].
#[allow(clippy::too_many_arguments)]
pub fn fit(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    obs: &dyn Observables,
    data: FitData<'_>,
    opts: KdeOptions,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<Fit> {
    opts.check()?;
    let (factor, raw_count) = match data {
        FitData::Pairs { x, fx } => {
            let t = Instant::now();
            progress.begin("reduce the lifted pairs", None);
            let factor = crate::backend::reduce(compute, obs, opts.solver, x, fx)?;
            progress.finish();
            timings.reduce_s += t.elapsed().as_secs_f64();
            (factor, None)
        }
        FitData::Stream {
            request,
            start,
            sampler,
        } => {
            progress.begin("QMC samples -> flow map -> reduction", request.raw_total());
            let (factor, stats) = qmc_factor(
                compute,
                sys,
                integrator,
                obs,
                opts.solver,
                &sampler,
                request,
                start,
                &|done| progress.advance(done),
            )?;
            progress.finish();
            timings.sample_s += stats.sample_s;
            timings.flow_s += stats.flow_s;
            timings.reduce_s += stats.reduce_s;
            (factor, Some(stats.raw_count))
        }
        FitData::Factor { factor, raw_count } => (factor.clone(), Some(raw_count)),
    };
    check_sample_count(factor.n_samples(), sys.dim())?;
    let t = Instant::now();
    progress.begin(&format!("solve A ({})", opts.solver), None);
    let koopman = solve(&factor, opts)?;
    progress.finish();
    timings.solve_s += t.elapsed().as_secs_f64();
    Ok(Fit {
        koopman,
        factor,
        raw_count,
    })
}

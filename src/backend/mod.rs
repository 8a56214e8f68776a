//! The heavy, embarrassingly parallel operations behind one trait, so the pipeline does
//! not know whether the CPU or a GPU runs them. [`crate::backend::cpu::Cpu`] is the f64 reference
//! every other implementation is tested against; [`crate::backend::gpu::Gpu`] runs WGSL kernels.

pub mod cpu;
pub mod device;
pub mod gpu;

use crate::error::{Error, Result};
use crate::integrate::trajectory::{Stepper, Trajectories};
use crate::integrate::Integrator;
use crate::kde::{Factor, Gram, Solver};
use crate::observables::Observables;
use crate::system::System;

/// Accepted points of one contiguous block of Halton indices, in index order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleBlock {
    /// Accepted states, row-major.
    pub states: Vec<f64>,
    /// Their Halton indices.
    pub indices: Vec<u64>,
}

/// A running reduction of lifted pairs into the least-squares [`Factor`]: pairs may come
/// in any number of blocks (a streamed high-N run), memory stays bounded.
pub trait Reduction: Send {
    /// Adds the pairs `(x_n, F(x_n))`, row-major states, lifted by the reduction's
    /// observables.
    fn push(&mut self, x: &[f64], fx: &[f64]) -> Result<()>;
    /// The factor of every pair pushed.
    fn finish(self: Box<Self>) -> Result<Factor> {
        self.finish_partial()?.into_factor()
    }
    /// The same before it is scaled by the number of pairs: what merges exactly with the
    /// partial factors of other pairs (a shard's, [`crate::kde::Partial`]).
    fn finish_partial(self: Box<Self>) -> Result<crate::kde::Partial>;
}

/// Point generation, the batched flow map and the reductions of lifted pairs.
pub trait Compute: Send + Sync {
    /// Human-readable name of the device that runs the work.
    fn name(&self) -> String;

    /// The precision the work computes in: f64 on the CPU, the kernels' on a GPU
    /// (`--gpu-precision`).
    fn precision(&self) -> crate::backend::gpu::precision::Precision {
        crate::backend::gpu::precision::Precision::F64
    }

    /// Box-scaled Halton points of indices `start .. start + count` that satisfy
    /// `H <= H_max`, in index order (the same set and order on every implementation; the
    /// states in f64 from their indices).
    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock>;

    /// [`Compute::sample_block`] of the points of `sampler`: the same set and order on every
    /// implementation. The default serves the plain Halton sequence through
    /// [`Compute::sample_block`] and the randomised samplers on the host (the CPU
    /// reference); the GPU overrides it with its kernels.
    fn sample_block_with(
        &self,
        sys: &dyn System,
        sampler: &crate::sampling::sampler::Sampler,
        start: u64,
        count: u64,
    ) -> Result<SampleBlock> {
        if sampler.is_plain_halton() {
            self.sample_block(sys, start, count)
        } else {
            cpu::sample_block_with(sys, sampler, start, count)
        }
    }

    /// `F(x)` for every row-major state of `states`.
    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>>;

    /// `F(x, u)` for every row-major state of `states` with its input of `inputs` (`p`
    /// values each, held over `dt`). The same contract as [`Compute::flow_map`]; the CPU's is
    /// [`Integrator::forced_flow_map`].
    fn forced_flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: &[f64],
    ) -> Result<Vec<f64>>;

    /// The means `R = Z^T Z / N` and `Q = Z'^T Z / N` over lifted pairs `(x_n, F(x_n))`.
    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram>;
    /// The same means over rows lifted already: `z`, `zf` row-major, `m` values per sample.
    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram>;

    /// A reduction of pairs lifted by `obs` into the factor that `solver` solves from. Each
    /// implementation says in [`Factor::reduction`] how it reduced (and so how exact the
    /// factor is).
    fn reduction<'a>(
        &'a self,
        obs: &'a dyn Observables,
        solver: Solver,
    ) -> Result<Box<dyn Reduction + 'a>>;

    /// `steps` applications of the flow map from each initial state.
    fn trajectories(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        x0: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        let d = sys.dim();
        let n = x0.len() / d;
        let mut data = crate::integrate::trajectory::reserve(n, steps.saturating_add(1), d)?;
        data.resize(n * (steps + 1) * d, 0.0);
        let mut current = x0.to_vec();
        let put = |data: &mut [f64], t: usize, states: &[f64]| {
            for (k, x) in states.chunks_exact(d).enumerate() {
                let at = (k * (steps + 1) + t) * d;
                data[at..at + d].copy_from_slice(x);
            }
        };
        put(&mut data, 0, &current);
        for t in 1..=steps {
            current = self.flow_map(sys, integrator, &current)?;
            put(&mut data, t, &current);
        }
        Trajectories::from_vec(n, steps + 1, d, data)
    }
}

/// The factor of the pairs `(x, fx)` lifted by `obs`, in one reduction on `compute`.
pub fn reduce(
    compute: &dyn Compute,
    obs: &dyn Observables,
    solver: Solver,
    x: &[f64],
    fx: &[f64],
) -> Result<Factor> {
    let mut r = compute.reduction(obs, solver)?;
    r.push(x, fx)?;
    r.finish()
}

/// Checks that `x` and `fx` are equally many states of `obs`'s dimension, at least one;
/// returns their count. Every Gram reduction and every [`Reduction::push`] starts here.
pub(crate) fn check_pairs(obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<usize> {
    let d = obs.state_dim();
    if x.len() != fx.len() || !x.len().is_multiple_of(d) {
        return Err(crate::error::shape(
            "sample pairs",
            format!("equally many states of dimension {d}"),
            format!("{} and {} values", x.len(), fx.len()),
        ));
    }
    if x.is_empty() {
        return Err(Error::EmptySampleSet("no sample pairs to reduce".into()));
    }
    Ok(x.len() / d)
}

/// Checks lifted rows: `z` and `zf` equally many rows of `m` values, at least one, all
/// finite; returns the row count. Every [`Compute::gram_lifted`] starts here.
pub(crate) fn check_lifted(m: usize, z: &[f64], zf: &[f64]) -> Result<usize> {
    if m == 0 || z.len() != zf.len() || !z.len().is_multiple_of(m) {
        return Err(crate::error::shape(
            "gram_lifted",
            format!("equally many rows of {m} lifted values"),
            format!("{} and {} values", z.len(), zf.len()),
        ));
    }
    if z.is_empty() {
        return Err(Error::EmptySampleSet(
            "Gram matrices of zero samples".into(),
        ));
    }
    crate::error::ensure_finite(z, || "lifted states".into())?;
    crate::error::ensure_finite(zf, || "lifted successor states".into())?;
    Ok(z.len() / m)
}

/// The true flow as a [`Stepper`]: pieces of trajectories on any [`Compute`], for outputs
/// streamed in bounded memory (`bkde simulate`).
pub struct FlowStepper<'a> {
    pub compute: &'a dyn Compute,
    pub sys: &'a dyn System,
    pub integrator: &'a Integrator,
}

impl Stepper for FlowStepper<'_> {
    /// The current state of each trajectory, row-major.
    type Carry = Vec<f64>;

    fn state_dim(&self) -> usize {
        self.sys.dim()
    }

    fn start(&self, _first: usize, x0: &[f64]) -> Result<Vec<f64>> {
        Ok(x0.to_vec())
    }

    fn advance(&self, carry: &mut Vec<f64>, k: usize) -> Result<Vec<f64>> {
        let d = self.sys.dim();
        let traj = self
            .compute
            .trajectories(self.sys, self.integrator, carry, k)?;
        let mut out = Vec::with_capacity(traj.n_traj() * k * d);
        for j in 0..traj.n_traj() {
            out.extend_from_slice(&traj.trajectory(j)[d..]);
            carry[j * d..(j + 1) * d].copy_from_slice(traj.state(j, k));
        }
        Ok(out)
    }
}

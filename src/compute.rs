//! The heavy, embarrassingly parallel operations behind one trait, so the pipeline does
//! not know whether the CPU or a GPU runs them. [`Cpu`] is the f64 reference every other
//! implementation is tested against.

use crate::error::Result;
use crate::integrate::Integrator;
use crate::kde::{gram_cpu, gram_lifted_cpu, Gram};
use crate::observables::Observables;
use crate::sampling::{sample_block_cpu, SampleBlock};
use crate::system::System;
use crate::trajectory::Trajectories;

/// Point generation, the batched flow map and the Gram reduction.
pub trait Compute: Send + Sync {
    /// Human-readable name of the device that runs the work.
    fn name(&self) -> String;

    /// Box-scaled Halton points of indices `start .. start + count` that satisfy
    /// `H <= H_max`, in index order (the same set and order on every implementation).
    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock>;

    /// `F(x)` for every row-major state of `states`.
    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>>;

    /// The means `R = Z^T Z / N` and `Q = Z'^T Z / N` over lifted pairs `(x_n, F(x_n))`.
    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram>;
    /// The same means over rows lifted already: `z`, `zf` row-major, `m` values per
    /// sample (for callers that need the lifted rows themselves too).
    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram>;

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
        let mut data = vec![0.0; n * (steps + 1) * d];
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

/// The CPU reference: f64, rayon-parallel.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cpu;

impl Compute for Cpu {
    fn name(&self) -> String {
        format!("cpu ({} threads, f64)", rayon::current_num_threads())
    }

    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock> {
        sample_block_cpu(sys, start, count)
    }

    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>> {
        integrator.flow_map(sys, states)
    }

    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
        gram_cpu(obs, x, fx)
    }
    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
        gram_lifted_cpu(m, z, zf)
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

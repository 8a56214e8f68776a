//! [`Gpu`]: the kernels behind [`Compute`], built on first use and kept per system.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::{FlowKernel, GpuContext, GramKernel, GramPrecision, GramSource, SampleKernel};
use crate::compute::Compute;
use crate::error::{ensure_finite, Error, Result};
use crate::integrate::check_states;
use crate::integrate::Integrator;
use crate::kde::{check_gram_inputs, check_lifted_inputs, Gram};
use crate::observables::Observables;
use crate::sampling::SampleBlock;
use crate::system::System;
use crate::trajectory::Trajectories;

#[derive(Default)]
struct Cache {
    sample: HashMap<&'static str, Arc<SampleKernel>>,
    flow: HashMap<&'static str, Arc<FlowKernel>>,
    gram: HashMap<(Option<usize>, bool), Arc<GramKernel>>,
}

/// The GPU implementation of [`Compute`] on one [`GpuContext`].
pub struct Gpu {
    ctx: Arc<GpuContext>,
    cache: Mutex<Cache>,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu").field("ctx", &self.ctx).finish()
    }
}

fn to_f32(values: &[f64]) -> Vec<f32> {
    values.iter().map(|&v| v as f32).collect()
}

impl Gpu {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self {
            ctx,
            cache: Mutex::new(Cache::default()),
        }
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    fn cached<K: std::hash::Hash + Eq, V>(
        &self,
        pick: impl FnOnce(&mut Cache) -> &mut HashMap<K, Arc<V>>,
        key: K,
        build: impl FnOnce() -> Result<V>,
    ) -> Result<Arc<V>> {
        let mut cache = self
            .cache
            .lock()
            .map_err(|_| Error::Gpu("kernel cache poisoned".into()))?;
        let map = pick(&mut cache);
        if let Some(k) = map.get(&key) {
            return Ok(k.clone());
        }
        let k = Arc::new(build()?);
        map.insert(key, k.clone());
        Ok(k)
    }

    fn flow_kernel(&self, sys: &dyn System) -> Result<Arc<FlowKernel>> {
        self.cached(
            |c| &mut c.flow,
            sys.name(),
            || FlowKernel::new(&self.ctx, sys),
        )
    }

    fn gram_kernel(&self, rbf_dim: Option<usize>) -> Result<Arc<GramKernel>> {
        let precision = GramKernel::precision_for(&self.ctx);
        let source = match rbf_dim {
            Some(dim) => GramSource::Rbf { dim },
            None => GramSource::Stored,
        };
        self.cached(
            |c| &mut c.gram,
            (rbf_dim, precision == GramPrecision::F64),
            || GramKernel::new(&self.ctx, precision, source),
        )
    }

    fn flow_steps(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        steps: usize,
    ) -> Result<Vec<f64>> {
        check_states(states, sys.dim())?;
        let out = self
            .flow_kernel(sys)?
            .run(&self.ctx, sys, integrator, &to_f32(states), steps)?;
        let out: Vec<f64> = out.into_iter().map(|v| v as f64).collect();
        ensure_finite(&out, || {
            format!(
                "{} GPU flow map output (the integration blew up)",
                sys.name()
            )
        })?;
        Ok(out)
    }
}

impl Compute for Gpu {
    fn name(&self) -> String {
        format!("gpu: {}", self.ctx.summary())
    }

    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock> {
        let kernel = self.cached(
            |c| &mut c.sample,
            sys.name(),
            || SampleKernel::new(&self.ctx, sys),
        )?;
        kernel.run(&self.ctx, sys, start, count)
    }

    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>> {
        self.flow_steps(sys, integrator, states, 1)
    }

    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
        let d = obs.state_dim();
        let n = check_gram_inputs(obs, x, fx)?;
        let (r, q) = match obs.as_rbf() {
            Some(rbf) => {
                self.gram_kernel(Some(d))?
                    .sums_rbf(&self.ctx, rbf, &to_f32(x), &to_f32(fx))?
            }
            None => {
                // Any other observables: lift on the host, reduce on the device.
                let m = obs.dim();
                let mut z = vec![0.0; n * m];
                let mut zf = vec![0.0; n * m];
                obs.lift_batch(x, &mut z)?;
                obs.lift_batch(fx, &mut zf)?;
                return self.gram_lifted(m, &z, &zf);
            }
        };
        Gram::from_sums(r, q, n)
    }

    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
        let n = check_lifted_inputs(m, z, zf)?;
        let (r, q) = self
            .gram_kernel(None)?
            .sums_stored(&self.ctx, m, &to_f32(z), &to_f32(zf))?;
        Gram::from_sums(r, q, n)
    }

    fn trajectories(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        x0: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        let d = sys.dim();
        if steps == 0 {
            return Trajectories::from_vec(x0.len() / d.max(1), 1, d, x0.to_vec());
        }
        // One dispatch for all steps; the kernel writes steps 1..=steps per state.
        let flowed = self.flow_steps(sys, integrator, x0, steps)?;
        let n = x0.len() / d;
        let mut data = Vec::with_capacity(n * (steps + 1) * d);
        for (k, start) in x0.chunks_exact(d).enumerate() {
            data.extend_from_slice(start);
            data.extend_from_slice(&flowed[k * steps * d..(k + 1) * steps * d]);
        }
        Trajectories::from_vec(n, steps + 1, d, data)
    }
}

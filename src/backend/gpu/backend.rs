//! [`Gpu`]: the kernels behind [`Compute`], built on first use and kept per system.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use nalgebra::DMatrix;

use super::{FlowKernel, GpuContext, GramKernel, GramSource, Real, SampleKernel};
use crate::backend::cpu::QrReduction;
use crate::backend::{check_lifted, check_pairs, Compute, Reduction, SampleBlock};
use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::{check_dynamics, check_states};
use crate::integrate::{Integrator, RkMethod};
use crate::kde::{default_block, Gram, Solver};
use crate::observables::{Observables, ShaderLiftKind};
use crate::sampling::sampler::Sampler;
use crate::system::System;

/// What a system's kernels are built from: its name, its WGSL piece (two files of one
/// name, or a file edited and loaded again, differ only there) and its sizes. The
/// parameters are uploaded at each run, so they are not part of it.
#[derive(Clone, PartialEq, Eq, Hash)]
struct SystemKey {
    name: &'static str,
    source: Option<String>,
    dim: usize,
    inputs: usize,
}

impl SystemKey {
    fn of(sys: &dyn System) -> Self {
        Self {
            name: sys.name(),
            source: sys.wgsl().map(|w| w.source.into_owned()),
            dim: sys.dim(),
            inputs: sys.input_dim(),
        }
    }
}

#[derive(Default)]
struct Cache {
    /// Per system and sampler shape ([`crate::sampling::sampler::Sampler::shape`]).
    sample: HashMap<(SystemKey, Sampler), Arc<SampleKernel>>,
    flow: HashMap<(SystemKey, RkMethod), Arc<FlowKernel>>,
    gram: HashMap<Option<(usize, ShaderLiftKind)>, Arc<GramKernel>>,
}

/// The GPU implementation of [`Compute`] on one [`GpuContext`], every kernel in the
/// context's precision.
pub struct Gpu {
    ctx: Arc<GpuContext>,
    cache: Mutex<Cache>,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu").field("ctx", &self.ctx).finish()
    }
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
        let mut cache = self.cache.lock().map_err(|_| {
            Error::Internal("the kernel cache's lock is poisoned (a thread panicked)".into())
        })?;
        let map = pick(&mut cache);
        if let Some(k) = map.get(&key) {
            return Ok(k.clone());
        }
        let k = Arc::new(build()?);
        map.insert(key, k.clone());
        Ok(k)
    }

    fn flow_kernel(&self, sys: &dyn System, method: RkMethod) -> Result<Arc<FlowKernel>> {
        self.cached(
            |c| &mut c.flow,
            (SystemKey::of(sys), method),
            || FlowKernel::new(&self.ctx, sys, method),
        )
    }

    /// The Gram kernel of rows lifted in the shader (`lift`: the state dimension and the
    /// lift's kind) or stored (`None`).
    fn gram_kernel(&self, lift: Option<(usize, ShaderLiftKind)>) -> Result<Arc<GramKernel>> {
        let precision = self.ctx.precision();
        let source = match &lift {
            Some((dim, kind)) => GramSource::Lift {
                dim: *dim,
                kind: kind.clone(),
            },
            None => GramSource::Stored,
        };
        self.cached(
            |c| &mut c.gram,
            lift,
            || GramKernel::new(&self.ctx, precision, source),
        )
    }

    /// Sums `(R, Q)` of the pairs on the device, and `R' = Σ z' z'ᵀ` too when `with_next`:
    /// a [`crate::observables::ShaderLift`] lifted in the kernel, any other observables
    /// lifted once on the host and reduced as stored rows.
    fn sums(
        &self,
        obs: &dyn Observables,
        x: &[f64],
        fx: &[f64],
        with_next: bool,
    ) -> Result<(DMatrix<f64>, DMatrix<f64>, Option<DMatrix<f64>>)> {
        let n = check_pairs(obs, x, fx)?;
        match obs.shader_lift() {
            Some(lift) => {
                let k = self.gram_kernel(Some((obs.state_dim(), lift.kind())))?;
                let (r, q) = k.sums_lift(&self.ctx, &lift, x, fx)?;
                let next = with_next
                    .then(|| k.sums_lift(&self.ctx, &lift, fx, fx).map(|(rf, _)| rf))
                    .transpose()?;
                Ok((r, q, next))
            }
            None => {
                let m = obs.dim();
                let mut z = vec![0.0; n * m];
                let mut zf = vec![0.0; n * m];
                obs.lift_batch(x, &mut z)?;
                obs.lift_batch(fx, &mut zf)?;
                let k = self.gram_kernel(None)?;
                let (r, q) = k.sums_stored(&self.ctx, m, &z, &zf)?;
                let next = with_next
                    .then(|| k.sums_stored(&self.ctx, m, &zf, &zf).map(|(rf, _)| rf))
                    .transpose()?;
                Ok((r, q, next))
            }
        }
    }

    fn flow_steps(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        steps: usize,
    ) -> Result<Vec<f64>> {
        check_dynamics(sys)?;
        check_states(states, sys.dim())?;
        let out = self
            .flow_kernel(sys, integrator.method())?
            .run(&self.ctx, sys, integrator, states, None, steps)?;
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

    fn precision(&self) -> super::Precision {
        self.ctx.precision()
    }

    /// A system of user functions ([`System::external`]) samples and steps on the host,
    /// where its functions run: the GPU serves its dictionary's reductions only.
    fn sample_block(&self, sys: &dyn System, start: u64, count: u64) -> Result<SampleBlock> {
        self.sample_block_with(sys, &Sampler::default(), start, count)
    }

    /// Every sampler's points are made and filtered in the kernels (`sampler.wgsl` for the
    /// randomised ones); the accepted set is the CPU's.
    fn sample_block_with(
        &self,
        sys: &dyn System,
        sampler: &Sampler,
        start: u64,
        count: u64,
    ) -> Result<SampleBlock> {
        if sys.external().is_some() {
            return crate::backend::cpu::sample_block_with(sys, sampler, start, count);
        }
        let kernel = self.cached(
            |c| &mut c.sample,
            (SystemKey::of(sys), sampler.shape()),
            || SampleKernel::with_sampler(&self.ctx, sys, self.ctx.real(), sampler),
        )?;
        kernel.run_with(&self.ctx, sys, sampler, start, count)
    }

    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> Result<Vec<f64>> {
        if sys.external().is_some() {
            return integrator.flow_map(sys, states);
        }
        self.flow_steps(sys, integrator, states, 1)
    }

    /// The flow kernel with each state's input held (`held_input` in the system WGSL).
    fn forced_flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: &[f64],
    ) -> Result<Vec<f64>> {
        if sys.external().is_some() {
            return integrator.forced_flow_map(sys, states, inputs);
        }
        check_dynamics(sys)?;
        check_states(states, sys.dim())?;
        if sys.input_dim() == 0 {
            return Err(Error::NoInputs {
                system: sys.name().to_string(),
            });
        }
        ensure_finite(inputs, || "inputs".into())?;
        let out = self.flow_kernel(sys, integrator.method())?.run(
            &self.ctx,
            sys,
            integrator,
            states,
            Some(inputs),
            1,
        )?;
        ensure_finite(&out, || {
            format!(
                "{} GPU forced flow map output (the integration blew up)",
                sys.name()
            )
        })?;
        Ok(out)
    }

    fn gram(&self, obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<Gram> {
        let n = check_pairs(obs, x, fx)?;
        let (r, q, _) = self.sums(obs, x, fx, false)?;
        Gram::from_sums(r, q, n)
    }

    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> Result<Gram> {
        let n = check_lifted(m, z, zf)?;
        let (r, q) = self.gram_kernel(None)?.sums_stored(&self.ctx, m, z, zf)?;
        Gram::from_sums(r, q, n)
    }

    /// The QR solver gets the exact factor of the rows lifted on the host from the GPU's
    /// pairs (in f64 at `--gpu-precision f64`: the CPU's pairs), a streamed Householder QR no
    /// Gram kernel can give; the GPU samples and integrates. The Gram solver gets the
    /// GPU's Gram sums (rows in the context's precision, sums in f64 or double-f32),
    /// factored by Cholesky for the exact training errors.
    fn reduction<'a>(
        &'a self,
        obs: &'a dyn Observables,
        solver: Solver,
    ) -> Result<Box<dyn Reduction + 'a>> {
        Ok(match solver {
            Solver::Qr => Box::new(QrReduction::new(obs, default_block(obs.dim()))?),
            Solver::Gram => Box::new(GramReduction::new(self, obs)?),
        })
    }

    fn trajectories(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        x0: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        if sys.external().is_some() {
            return integrator.trajectories(sys, x0, steps);
        }
        let d = sys.dim();
        if steps == 0 {
            return Trajectories::from_vec(x0.len() / d.max(1), 1, d, x0.to_vec());
        }
        // One dispatch for all steps; the kernel writes steps 1..=steps per state.
        let flowed = self.flow_steps(sys, integrator, x0, steps)?;
        let n = x0.len() / d;
        let mut data = crate::integrate::trajectory::reserve(n, steps.saturating_add(1), d)?;
        for (k, start) in x0.chunks_exact(d).enumerate() {
            data.extend_from_slice(start);
            data.extend_from_slice(&flowed[k * steps * d..(k + 1) * steps * d]);
        }
        Trajectories::from_vec(n, steps + 1, d, data)
    }
}

/// The Gram solver's reduction on the GPU: the augmented Gram sums
/// `G = [Z | Z']ᵀ[Z | Z']` (`R`, `Q` from the pairs, `R' = Z'ᵀZ'` from `(F(x), F(x))`),
/// added in f64 on the host across pushes, factored by Cholesky at the end.
struct GramReduction<'a> {
    gpu: &'a Gpu,
    obs: &'a dyn Observables,
    g: DMatrix<f64>,
    n: usize,
}

impl<'a> GramReduction<'a> {
    fn new(gpu: &'a Gpu, obs: &'a dyn Observables) -> Result<Self> {
        let m = obs.dim();
        // The sums `[[R, Q^T], [Q, R']]`, a block's three `m x m` sums, and the solve's
        // factorisation of `R` (about four more).
        crate::util::memory::check_fits(
            || format!("the Gram sums of {m} observables"),
            8.0 * 11.0 * (m as f64).powi(2),
            crate::kde::FEWER_OBSERVABLES,
        )?;
        let w = 2 * m;
        Ok(Self {
            gpu,
            obs,
            g: DMatrix::zeros(w, w),
            n: 0,
        })
    }
}

impl Reduction for GramReduction<'_> {
    fn push(&mut self, x: &[f64], fx: &[f64]) -> Result<()> {
        self.n += check_pairs(self.obs, x, fx)?;
        let m = self.obs.dim();
        let (r, q, next) = self.gpu.sums(self.obs, x, fx, true)?;
        let rf = next.ok_or_else(|| Error::Internal("the Gram kernel returned no R'".into()))?;
        let mut g = self.g.view_mut((0, 0), (m, m));
        g += &r;
        let mut g = self.g.view_mut((m, 0), (m, m));
        g += &q;
        let mut g = self.g.view_mut((0, m), (m, m));
        g += q.transpose();
        let mut g = self.g.view_mut((m, m), (m, m));
        g += &rf;
        Ok(())
    }

    fn finish_partial(self: Box<Self>) -> Result<crate::kde::Partial> {
        if self.n == 0 {
            return Err(Error::EmptySampleSet("no sample pairs to reduce".into()));
        }
        let reduction = match self.gpu.ctx.real() {
            Real::F64 => crate::kde::Reduced::GpuGramF64,
            Real::F32 => crate::kde::Reduced::GpuGram,
        };
        crate::kde::Partial::gram(
            self.g,
            self.obs.dim(),
            self.obs.state_dim(),
            self.n as u64,
            reduction,
        )
    }
}

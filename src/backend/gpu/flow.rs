//! The batched flow map on the GPU: `Integrator::flow_map` in the context's precision (f64:
//! the CPU's operations in the CPU's order), RK4 or RK8, one invocation per state.

use bytemuck::{Pod, Zeroable};

use super::precision::Real;
use super::shader::{self, Access, Pipelines, WG};
use super::GpuContext;
use crate::error::{Error, Result};
use crate::integrate::{Integrator, RkMethod};
use crate::system::{System, Wgsl};

/// The values `param(i)` returns in `shaders/system.wgsl` (`sys_params`, a storage array of
/// `Real`), padded with zeros to [`Wgsl::MAX_PARAMS`]; more is an error.
pub fn sys_params(values: &[f64]) -> Result<Vec<f64>> {
    if values.len() > Wgsl::MAX_PARAMS {
        return Err(Error::invalid(
            "system WGSL parameter count",
            values.len(),
            "at most 16",
        ));
    }
    let mut p = vec![0.0; Wgsl::MAX_PARAMS];
    p[..values.len()].copy_from_slice(values);
    Ok(p)
}

/// `FlowParams` in `shaders/flow.wgsl`: eight `u32`, then the substep `h` as one `Real` at
/// byte 32 ([`Real::words`]), padded to 48 bytes (the WGSL struct is 36 or 40).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct FlowParams {
    pub n: u32,
    pub substeps: u32,
    pub locate: u32,
    pub steps: u32,
    pub t0: u32,
    pub total_steps: u32,
    /// Inputs per state held over the steps (0: the autonomous flow).
    pub n_input: u32,
    pub _pad: u32,
    /// `h` in the kernel's `Real`.
    pub h: [u32; 2],
    pub _tail: [u32; 2],
}

/// Largest number of states one submission integrates (keeps each submission short, far
/// from driver watchdogs and the context's time-out).
const MAX_STATES_PER_SUBMISSION: usize = 1 << 20;
/// RK substeps one invocation takes per dispatch (longer trajectories take several
/// dispatches): llvmpipe ends a loop after 65,535 iterations per invocation, which it
/// reaches after ~3,700 smooth pendulum substeps; 1,000 stays well inside on every adapter.
const SUBSTEPS_PER_DISPATCH: usize = 1000;

/// Inputs one invocation can hold (`held_input` in `shaders/system.wgsl`).
pub const MAX_INPUTS: usize = 4;

/// The flow-map kernel of one system and method, in one precision.
pub struct FlowKernel {
    pipelines: Pipelines,
    dim: usize,
    method: RkMethod,
    real: Real,
}

/// The system's WGSL piece, or an error saying it has none.
pub(crate) fn wgsl_of(sys: &dyn System) -> Result<Wgsl> {
    sys.wgsl().ok_or_else(|| {
        Error::Gpu(format!(
            "system `{}` has no WGSL kernel; run it with --device cpu",
            sys.name()
        ))
    })
}

impl FlowKernel {
    /// The kernel of `sys` stepping with `method`, in the context's precision.
    pub fn new(ctx: &GpuContext, sys: &dyn System, method: RkMethod) -> Result<Self> {
        Self::with_real(ctx, sys, method, ctx.real())
    }

    /// The kernel in `real` (an f64 kernel needs an adapter with `SHADER_F64`).
    pub fn with_real(
        ctx: &GpuContext,
        sys: &dyn System,
        method: RkMethod,
        real: Real,
    ) -> Result<Self> {
        let w = wgsl_of(sys)?;
        let pipelines = Pipelines::new(
            ctx,
            &format!("flow/{}/{method}/{}", sys.name(), real.wgsl()),
            &shader::flow_source(&w.source, method, real),
            &["flow"],
            &[
                (0, Access::Read),
                (1, Access::Uniform),
                (2, Access::ReadWrite),
                (3, Access::ReadWrite),
                (4, Access::ReadWrite),
                (5, Access::Read),
            ],
        )?;
        Ok(Self {
            pipelines,
            dim: sys.dim(),
            method,
            real,
        })
    }

    /// The kernels' scalar type.
    pub fn real(&self) -> Real {
        self.real
    }

    /// Checks a [`run`](Self::run)'s arguments against the kernel and the system; the
    /// number of states and of inputs per state.
    fn check(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: Option<&[f64]>,
        steps: usize,
    ) -> Result<(usize, usize)> {
        if integrator.method() != self.method {
            return Err(Error::Gpu(format!(
                "a {} flow kernel asked to integrate with {}",
                self.method,
                integrator.method()
            )));
        }
        let d = self.dim;
        let p = match inputs {
            Some(u) => {
                let p = sys.input_dim();
                if p == 0 || p > MAX_INPUTS || u.len() != states.len() / d.max(1) * p {
                    return Err(crate::error::shape(
                        "inputs",
                        format!(
                            "{p} per state for {} states (the kernel holds at most {MAX_INPUTS})",
                            states.len() / d.max(1)
                        ),
                        format!("{} values", u.len()),
                    ));
                }
                p
            }
            None => 0,
        };
        if sys.dim() != d || !states.len().is_multiple_of(d) {
            return Err(crate::error::shape(
                "flow kernel's states",
                format!("whole states of dimension {d}"),
                format!(
                    "{} values of a {}-dimensional system",
                    states.len(),
                    sys.dim()
                ),
            ));
        }
        if steps == 0 {
            return Err(Error::invalid("steps", steps, "at least 1"));
        }
        let n = states.len() / d;
        if n == 0 {
            return Err(Error::EmptySampleSet("no states to integrate".into()));
        }
        Ok((n, p))
    }

    /// `steps` flow steps of every state (row-major): returns `n x steps` states,
    /// state `k` at step `t` (1-based) at row `k * steps + t - 1`. With `inputs` (`p`
    /// values per state, row-major) each state's input is held over its steps: `F(x, u)`.
    pub fn run(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: Option<&[f64]>,
        steps: usize,
    ) -> Result<Vec<f64>> {
        let (n, p) = self.check(sys, integrator, states, inputs, steps)?;
        let d = self.dim;
        let w = wgsl_of(sys)?;
        let real = self.real;
        let sys_buf = ctx.real_buffer("flow sys", real, &sys_params(&w.params)?)?;
        let row_bytes = d as u64 * real.bytes();
        let per_chunk = (ctx.max_binding_bytes() / (row_bytes * steps as u64)) as usize;
        if per_chunk == 0 {
            ctx.check_binding(
                || format!("{steps} flow steps of one state"),
                row_bytes * steps as u64,
            )?;
        }
        let per_chunk = per_chunk.clamp(1, MAX_STATES_PER_SUBMISSION).min(n);
        let state_buf = ctx.storage_buffer("flow state", per_chunk as u64 * row_bytes, false);
        let out_buf = ctx.storage_buffer("flow out", (per_chunk * steps) as u64 * row_bytes, true);
        let done_buf = ctx.storage_buffer("flow done", per_chunk as u64 * 4, true);
        // The autonomous flow binds a small zero buffer the kernel never reads.
        let input_buf = ctx.storage_buffer(
            "flow inputs",
            (per_chunk * p).max(4) as u64 * real.bytes(),
            false,
        );
        let h = real.words(sys.dt() / integrator.substeps() as f64);
        let substeps = integrator.substeps();
        let steps_per_dispatch = (SUBSTEPS_PER_DISPATCH / substeps).clamp(1, steps);
        let mut out = Vec::with_capacity(n * steps * d);
        for (i, chunk) in states.chunks(per_chunk * d).enumerate() {
            let c = chunk.len() / d;
            ctx.queue().write_buffer(&state_buf, 0, &real.encode(chunk));
            if let Some(u) = inputs {
                let at = i * per_chunk * p;
                ctx.queue()
                    .write_buffer(&input_buf, 0, &real.encode(&u[at..at + c * p]));
            }
            let grid = ctx.grid(c.div_ceil(WG as usize) as u64)?;
            let mut enc = ctx.encoder("flow");
            enc.clear_buffer(&done_buf, 0, None);
            let mut t0 = 0;
            while t0 < steps {
                let k = steps_per_dispatch.min(steps - t0);
                let params = FlowParams {
                    n: c as u32,
                    substeps: substeps as u32,
                    locate: integrator.locates_switches() as u32,
                    steps: k as u32,
                    t0: t0 as u32,
                    total_steps: steps as u32,
                    n_input: p as u32,
                    _pad: 0,
                    h,
                    _tail: [0; 2],
                };
                let params_buf = ctx.uniform_buffer("flow params", &params)?;
                let bind = self.pipelines.bind(
                    ctx,
                    &[
                        &sys_buf,
                        &params_buf,
                        &state_buf,
                        &out_buf,
                        &done_buf,
                        &input_buf,
                    ],
                );
                shader::dispatch(&mut enc, &self.pipelines.pipelines[0], &bind, grid);
                t0 += k;
            }
            let done = ctx.read_back::<u32>(enc, &done_buf, 0, c)?;
            let expected = (steps * substeps) as u32;
            if let Some(k) = done.iter().position(|&v| v != expected) {
                return Err(Error::Gpu(format!(
                    "the flow kernel took {} of {expected} substeps for state {k}: the adapter \
                     cut a loop short (software adapters cap loop iterations); use fewer \
                     --substeps or --device cpu",
                    done[k]
                )));
            }
            out.extend(ctx.read_back_real(
                ctx.encoder("flow read"),
                &out_buf,
                real,
                c * steps * d,
            )?);
        }
        Ok(out)
    }
}

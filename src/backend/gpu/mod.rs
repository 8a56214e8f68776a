//! The GPU path: one wgpu context and the WGSL kernels, each the counterpart of a CPU
//! function it is tested against.
//!
//! | kernel | CPU reference | shader |
//! |---|---|---|
//! | [`SampleKernel`] | [`crate::backend::cpu::sample_block`] | `halton.wgsl` + the walk ([`shader::halton_walk`]) + `sample.wgsl` |
//! | [`PointsKernel`] | [`crate::sampling::qmc::Halton::points`] | `halton.wgsl` + the walk + `points.wgsl` |
//! | [`FlowKernel`] | [`crate::Integrator::flow_map`], [`crate::Integrator::forced_flow_map`] (inputs held) | system + `rk4.wgsl` + `flow.wgsl` |
//! | [`PeakKernel`] | – (the adapter's multiply-add rate, for `bkde bench`) | accumulator + `fma_peak.wgsl` |
//! | [`GramKernel`] | [`crate::backend::cpu::gram`] | `gram_reg.wgsl` (register-tiled; `gram.wgsl`: one output per invocation) + accumulator + row source |
//!
//! Work functions take a [`GpuContext`] (device and queue), so tests can hand any adapter
//! to them; [`Gpu`] puts the kernels behind [`crate::Compute`].
//!
//! Precision ([`precision`], one choice for every kernel): the kernels compute in f64 where
//! the adapter has `SHADER_F64` (the elementary functions from `shaders/math_f64.wgsl`), so
//! a GPU run gives the CPU's model; in f32 on request or where there is no f64, with the
//! Gram sums in f64 or double-f32. The accepted sample set is decided exactly (points near
//! the energy bound are re-decided in f64 on the host), and per-workgroup Gram partials are
//! summed in f64 on the host.

mod backend;
mod context;
mod flow;
mod gram;
mod peak;
pub mod precision;
mod sample;
pub mod shader;

pub use backend::Gpu;
pub use context::{AdapterSummary, GpuContext, GpuOptions, ADAPTER_ENV};
pub use flow::{sys_params, FlowKernel, FlowParams};
pub use gram::{GramKernel, GramLayout, GramParams, GramSource, REGISTER_MIN_WIDTH};
pub use peak::{PeakAcc, PeakKernel};
pub use precision::{GpuPrecision, GramPrecision, Precision, Real};
pub use sample::{
    Candidates, PointsKernel, PointsMethod, SampleKernel, SampleParams, MAX_GPU_DIM, MAX_GPU_INDEX,
};

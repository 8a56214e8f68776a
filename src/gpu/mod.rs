//! The GPU path: one wgpu context and the WGSL kernels, each the counterpart of a CPU
//! function it is tested against.
//!
//! | kernel | CPU reference | shader |
//! |---|---|---|
//! | [`SampleKernel`] | [`crate::cpu::sample_block`] | `halton.wgsl` + the walk ([`shader::halton_walk`]) + `sample.wgsl` |
//! | [`PointsKernel`] | [`crate::qmc::Halton::points`] | `halton.wgsl` + the walk + `points.wgsl` |
//! | [`FlowKernel`] | [`crate::Integrator::flow_map`], [`crate::Integrator::forced_flow_map`] (inputs held) | system + `rk4.wgsl` + `flow.wgsl` |
//! | [`PeakKernel`] | – (the adapter's multiply-add rate, for `bkde bench`) | accumulator + `fma_peak.wgsl` |
//! | [`GramKernel`] | [`crate::cpu::gram`] | `gram_reg.wgsl` (register-tiled; `gram.wgsl`: one output per invocation) + accumulator + row source |
//!
//! Work functions take a [`GpuContext`] (device and queue), so tests can hand any adapter
//! to them; [`Gpu`] puts the kernels behind [`crate::Compute`].
//!
//! Precision: kernels compute in f32. The accepted sample set is decided exactly (points
//! near the energy bound are re-decided in f64 on the host), and the Gram reduction
//! accumulates in f64 (native `SHADER_F64`) or emulated double-f32, with per-workgroup
//! partials summed in f64 on the host.

mod backend;
mod context;
mod flow;
mod gram;
mod peak;
mod sample;
pub mod shader;

pub use backend::Gpu;
pub use context::{AdapterSummary, GpuContext, GpuOptions, ADAPTER_ENV};
pub use flow::{FlowKernel, FlowParams, SysParams};
pub use gram::{GramKernel, GramLayout, GramParams, GramPrecision, GramSource, REGISTER_MIN_WIDTH};
pub use peak::{PeakAcc, PeakKernel};
pub use sample::{
    Candidates, PointsKernel, PointsMethod, SampleKernel, SampleParams, MAX_GPU_DIM, MAX_GPU_INDEX,
};

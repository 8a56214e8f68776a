//! The adapter's multiply-add peak (`shaders/fma_peak.wgsl`), measured through each Gram
//! accumulator: what `bkde bench` reports the Gram kernels' rates as a fraction of.

use super::gram::GramParams;
use super::shader::{self, Access, Pipelines, WG};
use super::GpuContext;
use crate::error::{Error, Result};

pub use super::shader::PeakAcc;

/// Independent chains per invocation (`CHAINS` in the shader).
const CHAINS: u64 = 8;
/// Iterations per invocation: far inside llvmpipe's 65,535-iteration loop cap.
const ITERATIONS: u32 = 1024;

/// The peak kernel of one accumulator.
pub struct PeakKernel {
    pipelines: Pipelines,
    acc: PeakAcc,
}

impl PeakKernel {
    pub fn new(ctx: &GpuContext, acc: PeakAcc) -> Result<Self> {
        if acc == PeakAcc::F64 && !ctx.summary().shader_f64 {
            return Err(Error::Gpu(format!(
                "{} has no SHADER_F64",
                ctx.summary().name
            )));
        }
        let pipelines = Pipelines::new(
            ctx,
            &format!("fma peak {}", acc.key()),
            &shader::peak_source(acc),
            &["peak"],
            &[(0, Access::Uniform), (4, Access::ReadWrite)],
        )?;
        Ok(Self { pipelines, acc })
    }

    pub fn acc(&self) -> PeakAcc {
        self.acc
    }

    /// Floating-point operations of one [`PeakKernel::run`] over `invocations` (a multiple
    /// of the workgroup size): 2 per multiply-add.
    pub fn flops(invocations: u64) -> f64 {
        (invocations * ITERATIONS as u64 * CHAINS * 2) as f64
    }

    /// One dispatch of `invocations`, waited for (one value read back).
    pub fn run(&self, ctx: &GpuContext, invocations: u64) -> Result<()> {
        let groups = invocations.div_ceil(WG as u64);
        let bytes = groups * WG as u64 * 8;
        ctx.check_binding(|| "the FMA-peak sink".into(), bytes)?;
        let sink = ctx.storage_buffer("fma peak sink", bytes, true);
        let params = ctx.uniform_buffer(
            "fma peak params",
            &GramParams {
                n: ITERATIONS,
                m: 0,
                rows_per_group: 0,
                tiles_per_side: 0,
                zero: 0,
                _pad: [0; 3],
            },
        )?;
        let bind = self.pipelines.bind(ctx, &[&params, &sink]);
        let mut enc = ctx.encoder("fma peak");
        shader::dispatch(
            &mut enc,
            &self.pipelines.pipelines[0],
            &bind,
            ctx.grid(groups)?,
        );
        ctx.read_back::<u32>(enc, &sink, 0, 1).map(|_| ())
    }
}

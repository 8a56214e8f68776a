//! Sampling on the GPU: the points of a sampler (the Halton sequence's digit counters, or the
//! randomised samplers' `shaders/sampler.wgsl`) at 64-bit indices, scaled to the box, the
//! energy filter, and a deterministic prefix-sum compaction (`shaders/sample.wgsl`), the
//! counterpart of [`crate::backend::cpu::sample_block_with`].
//!
//! The kernel's energy (f64, or f32) decides every point farther than [`energy_band`] from
//! `H_max`; the few inside the band come back marked undecided and are decided on the host
//! by the CPU rule in f64, so the accepted set is the CPU's set, in the CPU's order. The
//! states of the accepted indices are then computed on the host in f64 from their indices
//! (the f64 kernel's states are the same values; f32 ones are off by an f32 rounding, enough
//! to break `H <= H_max` for a point decided in f64, and to blur every fit on them).

use std::sync::{Mutex, OnceLock};

use bytemuck::{Pod, Zeroable};

use super::flow::{sys_params, wgsl_of};
use super::precision::Real;
use super::shader::{self, Access, Pipelines, HALTON_PER, WG};
use super::GpuContext;
use crate::backend::cpu::states_of_indices_with;
use crate::backend::SampleBlock;
use crate::error::{Error, Result};
use crate::sampling::qmc::MAX_INDEX;
use crate::sampling::sampler::{PreparedSampler, Sampler};
use crate::system::{Interval, System, Wgsl};

/// Largest state dimension of the GPU Halton kernels (`SampleParams` holds 8 lanes).
pub const MAX_GPU_DIM: usize = 8;
/// Sample indices on the GPU are 64-bit (two `u32` words, `shaders/u64.wgsl`), up to the
/// CPU's limit (a sampler may take fewer: Sobol's 2^32).
pub const MAX_GPU_INDEX: u64 = MAX_INDEX;
/// Indices per submission of the sampling kernel: at 2^24 the single-workgroup scan holds
/// 4,096 group offsets (16 per invocation), the kept words take 64 MiB, and a block costs
/// two read-backs.
const MAX_BLOCK: u64 = 1 << 24;
/// Points per submission of the points kernel (2^22 6-D points: 96 MiB).
const MAX_POINTS_BLOCK: u64 = 1 << 22;
/// The offset bits of a kept point's packed word (`out_kept` in `sample.wgsl`; the flag is
/// in bits 30 and 31).
const OFFSET_MASK: u32 = (1 << 30) - 1;
const _: () = assert!(MAX_BLOCK <= OFFSET_MASK as u64 + 1);

/// `SampleParams` in `shaders/halton.wgsl`: the block (its 64-bit start in two words), and
/// whether the states are written. Its real values (the bound, the band, the box and the
/// shift) go in a storage array of the kernel's `Real` ([`SampleParams::reals`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct SampleParams {
    pub start_lo: u32,
    pub start_hi: u32,
    pub n: u32,
    /// 1: the scatter pass writes the states of the kept points.
    pub states: u32,
}

/// The band around `H_max` within which the kernel leaves a point undecided, for kernels in
/// `real`: the f32 band of the system ([`Wgsl::energy_band`], which bounds the f32 energy's
/// error) scaled by 2^-26 in f64, where the energy's error is 2^-29 of f32's (a margin of
/// 8 for the elementary functions' last ulp).
pub fn energy_band(w: &Wgsl, real: Real) -> f64 {
    match real {
        Real::F32 => w.energy_band,
        Real::F64 => w.energy_band * 2f64.powi(-26),
    }
}

impl SampleParams {
    /// The block `start..start + n` (`n` below 2^32) of `sampler`'s points.
    fn new(bounds: &[Interval], sampler: &PreparedSampler, start: u64, n: u64) -> Result<Self> {
        if bounds.len() > MAX_GPU_DIM {
            return Err(Error::invalid(
                "GPU sampling dimension",
                bounds.len(),
                "at most 8",
            ));
        }
        let max = sampler.max_index().min(MAX_GPU_INDEX);
        if start.checked_add(n).is_none_or(|end| end > max) {
            return Err(Error::invalid(
                "GPU sample index range end",
                start.saturating_add(n),
                "within the sampler's indices (below 2^53; Sobol below 2^32)",
            ));
        }
        Ok(SampleParams {
            start_lo: start as u32,
            start_hi: (start >> 32) as u32,
            n: u32::try_from(n)
                .map_err(|_| Error::invalid("GPU sample block", n, "below 2^32 indices"))?,
            states: 0,
        })
    }

    /// `sample_real` of `halton.wgsl`: `[h_max, band, lo[d], width[d], shift[d]]` (the
    /// shift where the sampler has one).
    fn reals(bounds: &[Interval], sampler: &PreparedSampler, h_max: f64, band: f64) -> Vec<f64> {
        let mut v = vec![h_max, band];
        v.extend(bounds.iter().map(|b| b.lo));
        v.extend(bounds.iter().map(|b| b.width()));
        v.extend(sampler.shift_values().unwrap_or_default());
        v
    }

    /// Invocations of the block: walks of [`HALTON_PER`] indices from the multiple of it at
    /// or below `start` (`walk_count` in `halton.wgsl`).
    fn walks(&self) -> u64 {
        let per = HALTON_PER as u64;
        (self.start_lo as u64 % per + self.n as u64).div_ceil(per)
    }
}

/// How the points kernel computes its points.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointsMethod {
    /// Walks of [`HALTON_PER`] consecutive indices, a digit counter per coordinate (what
    /// the sampler uses).
    Walk,
    /// Every point from its own full radical inverses: the reference the walk equals bit
    /// for bit, and the bench's kernel without the walk.
    Direct,
}

/// The bindings of the sampling kernels' pieces (`halton.wgsl`'s parameters and reals,
/// `sampler.wgsl`'s tables where the sampler is randomised) after `others`.
fn sampler_bindings(others: &[(u32, Access)], sampler: &Sampler) -> Vec<(u32, Access)> {
    let mut b = others.to_vec();
    b.extend([(1, Access::Uniform), (7, Access::Read)]);
    if sampler.is_randomised() {
        b.push((8, Access::Read));
    }
    b.sort_by_key(|e| e.0);
    b
}

/// The pipelines of a sampling kernel: the 32-bit Halton walks, and the 64-bit ones
/// ([`shader::needs_wide`]) built on the first block that reaches past 2^32.
struct Widths {
    narrow: Pipelines,
    wide: OnceLock<Pipelines>,
}

impl Widths {
    /// The pipelines of a block of `sampler` ending at `end`, `build(wide)` making them.
    fn of(
        &self,
        sampler: &Sampler,
        end: u64,
        build: impl FnOnce(bool) -> Result<Pipelines>,
    ) -> Result<&Pipelines> {
        if !shader::needs_wide(sampler, end) {
            return Ok(&self.narrow);
        }
        if let Some(p) = self.wide.get() {
            return Ok(p);
        }
        let p = build(true)?;
        Ok(self.wide.get_or_init(|| p))
    }
}

/// Points of one sampler scaled to a box, no filter (`shaders/points.wgsl`).
pub struct PointsKernel {
    pipelines: Widths,
    dim: usize,
    real: Real,
    sampler: PreparedSampler,
    /// The sampler's tables (`sampler_u32`), where it is randomised.
    tables: Option<wgpu::Buffer>,
    /// The output buffer of the last run, reused while it is large enough: a new buffer is
    /// zero-filled by wgpu before its first use, a second full write of the points.
    out: Mutex<Option<wgpu::Buffer>>,
}

impl PointsKernel {
    /// The kernel of `dim`-D points in the context's precision.
    pub fn new(ctx: &GpuContext, dim: usize) -> Result<Self> {
        Self::with_real(ctx, dim, ctx.real())
    }

    /// The Halton kernel in `real` (f64: the CPU's values bit for bit).
    pub fn with_real(ctx: &GpuContext, dim: usize, real: Real) -> Result<Self> {
        Self::with_sampler(ctx, dim, real, &Sampler::default())
    }

    /// The kernel of `sampler`'s points in `real` (f64: the CPU's values bit for bit).
    pub fn with_sampler(
        ctx: &GpuContext,
        dim: usize,
        real: Real,
        sampler: &Sampler,
    ) -> Result<Self> {
        if dim == 0 || dim > MAX_GPU_DIM {
            return Err(Error::invalid("GPU sampling dimension", dim, "1 to 8"));
        }
        let prepared = sampler.prepare(dim)?;
        let pipelines = Widths {
            narrow: Self::build(ctx, dim, real, sampler, false)?,
            wide: OnceLock::new(),
        };
        let tables = sampler
            .is_randomised()
            .then(|| ctx.u32_buffer("sampler tables", &prepared.device_words()))
            .transpose()?;
        Ok(Self {
            pipelines,
            dim,
            real,
            sampler: prepared,
            tables,
            out: Mutex::new(None),
        })
    }

    fn build(
        ctx: &GpuContext,
        dim: usize,
        real: Real,
        sampler: &Sampler,
        wide: bool,
    ) -> Result<Pipelines> {
        Pipelines::new(
            ctx,
            &format!(
                "points/{dim}d/{}{}/{}",
                sampler.shape_key(),
                if wide { "/wide" } else { "" },
                real.wgsl()
            ),
            &shader::points_source(dim, real, sampler, wide),
            &["points_main", "points_direct"],
            &sampler_bindings(&[(2, Access::ReadWrite)], sampler),
        )
    }

    /// The kernels' scalar type.
    pub fn real(&self) -> Real {
        self.real
    }

    /// Points of indices `start..start + n` scaled to `bounds`, row-major; they stay on
    /// the device when `read` is false (benchmarks of generation alone) and an empty vector
    /// is returned.
    pub fn run(
        &self,
        ctx: &GpuContext,
        bounds: &[Interval],
        start: u64,
        n: u64,
        read: bool,
    ) -> Result<Vec<f64>> {
        self.run_with(ctx, bounds, start, n, read, PointsMethod::Walk)
    }

    /// [`PointsKernel::run`] by either method.
    pub fn run_with(
        &self,
        ctx: &GpuContext,
        bounds: &[Interval],
        start: u64,
        n: u64,
        read: bool,
        method: PointsMethod,
    ) -> Result<Vec<f64>> {
        if bounds.len() != self.dim {
            return Err(crate::error::shape(
                "points kernel's box",
                format!("{}-D", self.dim),
                format!("{}-D", bounds.len()),
            ));
        }
        let real = self.real;
        let row = self.dim as u64 * real.bytes();
        let box_buf = ctx.real_buffer(
            "points box",
            real,
            &SampleParams::reals(bounds, &self.sampler, 0.0, 0.0),
        )?;
        let per = (ctx.max_binding_bytes() / row)
            .clamp(1, MAX_POINTS_BLOCK)
            .min(n.max(1));
        // Held for the whole run: concurrent runs take turns.
        let mut slot = self.out.lock().unwrap_or_else(|e| e.into_inner());
        let out_buf = match slot.take().filter(|b| b.size() >= per * row) {
            Some(b) => b,
            None => ctx.storage_buffer("points", per * row, true),
        };
        let out_buf = &*slot.insert(out_buf);
        let mut out = Vec::new();
        let mut at = 0;
        while at < n {
            let c = per.min(n - at);
            let params = SampleParams::new(bounds, &self.sampler, start + at, c)?;
            let params_buf = ctx.uniform_buffer("points params", &params)?;
            let mut buffers = vec![&params_buf, out_buf, &box_buf];
            buffers.extend(&self.tables);
            let sampler = self.sampler.sampler();
            let pipelines = self.pipelines.of(&sampler, start + at + c, |wide| {
                Self::build(ctx, self.dim, real, &sampler, wide)
            })?;
            let bind = pipelines.bind(ctx, &buffers);
            let mut enc = ctx.encoder("points");
            let (pipeline, invocations) = match method {
                PointsMethod::Walk => (&pipelines.pipelines[0], params.walks()),
                PointsMethod::Direct => (&pipelines.pipelines[1], c),
            };
            shader::dispatch(
                &mut enc,
                pipeline,
                &bind,
                ctx.grid(invocations.div_ceil(WG as u64))?,
            );
            if read {
                out.extend(ctx.read_back_real(enc, out_buf, real, (c as usize) * self.dim)?);
            } else {
                ctx.submit(enc)?;
            }
            at += c;
        }
        Ok(out)
    }
}

/// The sampling kernel of one system and one sampler shape (kind and shift; the seed is
/// given at each run).
pub struct SampleKernel {
    pipelines: Widths,
    dim: usize,
    real: Real,
    shape: Sampler,
}

/// Accepted points of a block as the GPU returns them, before the host's decisions.
#[derive(Debug, Clone, Default)]
pub struct Candidates {
    /// Offsets from the block start, increasing.
    pub offsets: Vec<u32>,
    /// 1 accepted by the kernel's energy, 2 undecided (within the band).
    pub flags: Vec<u32>,
    /// The kernel's states, row-major (empty unless asked for: [`SampleKernel::run`]
    /// computes the f64 states from the indices on the host and reads none back).
    pub states: Vec<f64>,
}

impl SampleKernel {
    /// The Halton kernel of `sys` in the context's precision.
    pub fn new(ctx: &GpuContext, sys: &dyn System) -> Result<Self> {
        Self::with_real(ctx, sys, ctx.real())
    }

    /// The Halton kernel in `real`.
    pub fn with_real(ctx: &GpuContext, sys: &dyn System, real: Real) -> Result<Self> {
        Self::with_sampler(ctx, sys, real, &Sampler::default())
    }

    /// The kernel of the points of samplers shaped as `sampler` (its kind and shift), in
    /// `real`.
    pub fn with_sampler(
        ctx: &GpuContext,
        sys: &dyn System,
        real: Real,
        sampler: &Sampler,
    ) -> Result<Self> {
        wgsl_of(sys)?;
        if sys.dim() > MAX_GPU_DIM {
            return Err(Error::invalid(
                "GPU sampling dimension",
                sys.dim(),
                "at most 8",
            ));
        }
        let shape = sampler.shape();
        Ok(Self {
            pipelines: Widths {
                narrow: Self::build(ctx, sys, real, &shape, false)?,
                wide: OnceLock::new(),
            },
            dim: sys.dim(),
            real,
            shape,
        })
    }

    /// The kernels' scalar type.
    pub fn real(&self) -> Real {
        self.real
    }

    fn build(
        ctx: &GpuContext,
        sys: &dyn System,
        real: Real,
        shape: &Sampler,
        wide: bool,
    ) -> Result<Pipelines> {
        let w = wgsl_of(sys)?;
        Pipelines::new(
            ctx,
            &format!(
                "sample/{}/{}{}/{}",
                sys.name(),
                shape.shape_key(),
                if wide { "/wide" } else { "" },
                real.wgsl()
            ),
            &shader::sample_source(&w.source, sys.dim(), real, shape, wide),
            &["classify", "scan_groups", "scatter"],
            &sampler_bindings(
                &[
                    (0, Access::Read),
                    (2, Access::ReadWrite),
                    (3, Access::ReadWrite),
                    (4, Access::ReadWrite),
                    (5, Access::ReadWrite),
                    (6, Access::ReadWrite),
                ],
                shape,
            ),
        )
    }

    /// The sampler prepared for this kernel: `sampler` if it has the kernel's shape.
    fn prepare(&self, sampler: &Sampler) -> Result<PreparedSampler> {
        if sampler.shape() != self.shape {
            return Err(Error::Internal(format!(
                "a {} sampling kernel was given a {} sampler",
                self.shape.shape_key(),
                sampler.shape_key()
            )));
        }
        sampler.prepare(self.dim)
    }

    /// Halton candidates (accepted or undecided) of indices `start..start + n`,
    /// `n <= 2^24`, with their states read back when `with_states`.
    pub fn candidates(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        start: u64,
        n: u64,
        with_states: bool,
    ) -> Result<Candidates> {
        self.candidates_of(
            ctx,
            sys,
            &self.prepare(&Sampler::default())?,
            start,
            n,
            with_states,
        )
    }

    /// [`SampleKernel::candidates`] of the points of `sampler`.
    pub fn candidates_with(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        sampler: &Sampler,
        start: u64,
        n: u64,
        with_states: bool,
    ) -> Result<Candidates> {
        self.candidates_of(ctx, sys, &self.prepare(sampler)?, start, n, with_states)
    }

    fn candidates_of(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        sampler: &PreparedSampler,
        start: u64,
        n: u64,
        with_states: bool,
    ) -> Result<Candidates> {
        if n == 0 {
            return Ok(Candidates::default());
        }
        if n > MAX_BLOCK {
            return Err(Error::invalid(
                "GPU sample block",
                n,
                "at most 2^24 indices",
            ));
        }
        let w = wgsl_of(sys)?;
        let real = self.real;
        let d = self.dim as u64;
        ctx.check_binding(|| format!("a GPU sample block of {n} indices"), n * 4)?;
        if with_states {
            ctx.check_binding(
                || format!("a GPU sample block of {n} {d}-D states"),
                n * d * real.bytes(),
            )?;
        }
        let mut params = SampleParams::new(sys.bounds(), sampler, start, n)?;
        params.states = with_states as u32;
        let reals = SampleParams::reals(sys.bounds(), sampler, sys.h_max(), energy_band(&w, real));
        let reals_buf = ctx.real_buffer("sample reals", real, &reals)?;
        let tables = self
            .shape
            .is_randomised()
            .then(|| ctx.u32_buffer("sampler tables", &sampler.device_words()))
            .transpose()?;
        let walks = params.walks();
        let grid = ctx.grid(walks.div_ceil(WG as u64))?;
        let groups = grid.0 as u64 * grid.1 as u64;
        let sys_buf = ctx.real_buffer("sample sys", real, &sys_params(&w.params)?)?;
        let params_buf = ctx.uniform_buffer("sample params", &params)?;
        let flags = ctx.storage_buffer("flags", walks * 4, false);
        let group_counts = ctx.storage_buffer("group counts", groups * 4, false);
        let total = ctx.storage_buffer("total", 4, true);
        let out_kept = ctx.storage_buffer("out kept", n * 4, true);
        // Unwritten unless the states are asked for.
        let out_state = ctx.storage_buffer(
            "out state",
            if with_states { n * d * real.bytes() } else { 8 },
            true,
        );
        let mut buffers = vec![
            &sys_buf,
            &params_buf,
            &flags,
            &group_counts,
            &total,
            &out_kept,
            &out_state,
            &reals_buf,
        ];
        buffers.extend(&tables);
        let pipelines = self.pipelines.of(&self.shape, start + n, |wide| {
            Self::build(ctx, sys, real, &self.shape, wide)
        })?;
        let bind = pipelines.bind(ctx, &buffers);
        let mut enc = ctx.encoder("sample");
        let [classify, scan, scatter] = &pipelines.pipelines[..] else {
            unreachable!("three entry points were built")
        };
        shader::dispatch(&mut enc, classify, &bind, grid);
        shader::dispatch(&mut enc, scan, &bind, (1, 1));
        shader::dispatch(&mut enc, scatter, &bind, grid);
        let kept = ctx.read_back::<u32>(enc, &total, 0, 1)?[0] as usize;
        if kept as u64 > n {
            return Err(Error::Gpu(format!("compaction kept {kept} of {n} points")));
        }
        let packed = ctx.read_back::<u32>(ctx.encoder("read"), &out_kept, 0, kept)?;
        let offsets = packed.iter().map(|&p| p & OFFSET_MASK).collect();
        let flags = packed.iter().map(|&p| p >> 30).collect();
        let states = if with_states {
            ctx.read_back_real(ctx.encoder("read"), &out_state, real, kept * self.dim)?
        } else {
            Vec::new()
        };
        Ok(Candidates {
            offsets,
            flags,
            states,
        })
    }

    /// The accepted Halton points of indices `start..start + count`, in index order: the
    /// CPU's set (undecided points decided in f64 by the CPU rule), their states in f64 from
    /// their indices.
    pub fn run(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        start: u64,
        count: u64,
    ) -> Result<SampleBlock> {
        self.run_with(ctx, sys, &Sampler::default(), start, count)
    }

    /// [`SampleKernel::run`] of the points of `sampler` (of the kernel's shape): the set of
    /// [`crate::backend::cpu::sample_block_with`].
    pub fn run_with(
        &self,
        ctx: &GpuContext,
        sys: &dyn System,
        sampler: &Sampler,
        start: u64,
        count: u64,
    ) -> Result<SampleBlock> {
        let prepared = self.prepare(sampler)?;
        // Blocks as large as the adapter's bindings allow (one u32 per index is kept).
        let per = (ctx.max_binding_bytes() / 4).clamp(1, MAX_BLOCK);
        let mut block = SampleBlock::default();
        let mut undecided = Vec::new();
        let mut at = 0;
        while at < count {
            let n = per.min(count - at);
            let base = start + at;
            let c = self.candidates_of(ctx, sys, &prepared, base, n, false)?;
            for (&off, &flag) in c.offsets.iter().zip(&c.flags) {
                let index = base + off as u64;
                match flag {
                    1 => block.indices.push(index),
                    2 => {
                        // Decided below; its place in the order kept by a marker.
                        undecided.push((block.indices.len(), index));
                        block.indices.push(u64::MAX);
                    }
                    other => {
                        return Err(Error::Gpu(format!(
                            "sample kernel returned flag {other} for index {index}"
                        )))
                    }
                }
            }
            at += n;
        }
        if !undecided.is_empty() {
            // The CPU rule in f64 on the CPU's states of the undecided indices.
            let indices: Vec<u64> = undecided.iter().map(|u| u.1).collect();
            let states = states_of_indices_with(sys, &prepared, &indices)?;
            let mut energy = vec![0.0; indices.len()];
            sys.energies(&states, &mut energy)?;
            for (&(slot, index), &h) in undecided.iter().zip(&energy) {
                block.indices[slot] = if h <= sys.h_max() { index } else { u64::MAX };
            }
            block.indices.retain(|&i| i != u64::MAX);
        }
        block.states = states_of_indices_with(sys, &prepared, &block.indices)?;
        Ok(block)
    }
}

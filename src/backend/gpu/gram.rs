//! The Gram reduction on the GPU (`shaders/gram.wgsl`): the sums `R = Σ z zᵀ`,
//! `Q = Σ z' zᵀ` over chunks of rows, the counterpart of [`crate::kde::gram_cpu`].
//!
//! Why not f32: with cond(R) ~ 1e9 (100 RBFs) to ~1e14 (learned observables), f32 sums
//! (relative error ~1e-7 · √N per entry) give a KDE matrix `A = Q R⁺` with relative error
//! of order 1. Each workgroup therefore accumulates its products exactly and its sums in
//! f64 ([`GramPrecision::F64`], adapters with `SHADER_F64`) or in double-f32
//! ([`GramPrecision::EmulatedF64`], 48 bits, everywhere else); the partials of all
//! workgroups and chunks are added in f64 on the host. The rows are the kernel's `Real`:
//! f64 at [`Precision::F64`] (the CPU's products and sums, in another order), f32 otherwise
//! (the sums of the f32-rounded z: see the tests for what that does to `A`).
//!
//! Memory: input buffers hold one chunk of rows and the partials `G x 2 x m x m`, both
//! bounded by the adapter's binding limit, so nothing on the device grows with N.

use bytemuck::{Pod, Zeroable};
use nalgebra::DMatrix;

use super::precision::{GramPrecision, Precision, Real};
use super::shader::{self, Access, Pipelines, REG, RT, TILE};
use super::GpuContext;
use crate::error::{Error, Result};
use crate::observables::{Observables, RbfDictionary, RbfKernel, ShaderLift, ShaderLiftKind};

pub use super::shader::GramLayout;

impl GramLayout {
    /// Output tile side and rows staged per step, for rows of `real`.
    fn geometry(self, real: Real) -> (u64, u64) {
        let (rows, rrows) = shader::rows(real);
        match self {
            Self::OneOutput => (TILE as u64, rows as u64),
            Self::Register => ((RT * REG) as u64, rrows as u64),
        }
    }
}

/// Where the rows come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GramSource {
    /// Lifted states `z`, `z'` given as `n x m` arrays.
    Stored,
    /// States `x`, `F(x)` of dimension `dim`, lifted in the shader by a dictionary of the
    /// kind `kind` ([`ShaderLift`]).
    Lift { dim: usize, kind: ShaderLiftKind },
}

impl GramSource {
    /// Rows lifted in the shader by Gaussian RBFs of `dim`-D states.
    pub fn gaussian_rbf(dim: usize) -> Self {
        Self::Lift {
            dim,
            kind: ShaderLiftKind::Rbf(RbfKernel::Gaussian),
        }
    }
}

/// `GramParams` in `shaders/gram.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct GramParams {
    pub n: u32,
    pub m: u32,
    pub rows_per_group: u32,
    pub tiles_per_side: u32,
    /// Always 0 (an operand the shader compiler cannot fold, see `acc_df64.wgsl`).
    pub zero: u32,
    pub _pad: [u32; 3],
}

/// `PreParams` in `shaders/switch_pre.wgsl`: the rows of each of x and f(x), and the
/// switch part's data index in the lift's table.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct PreParams {
    n: u32,
    base: u32,
    _pad: [u32; 2],
}

/// Invocations per workgroup of the drift pass (`switch_pre.wgsl`).
const PRE_WORKGROUP: u64 = 64;

/// A lift's switch part as the drift pass needs it: the system's parameters (binding 6, in
/// the kernel's `Real`),
/// the part's data index in the table, and the values of `r` per row.
struct SwitchPass<'b> {
    params: &'b wgpu::Buffer,
    base: u32,
    per_row: usize,
}

/// Rows per submission (keeps each submission short on slow adapters).
const MAX_ROWS_PER_SUBMISSION: u64 = 1 << 18;
/// Bytes of one accumulator in the partials (an f64, or an f32 pair).
const ACC_BYTES: u64 = 8;
/// Rows one workgroup sums per dispatch: 64 staged blocks, some 10^4 loop iterations, far
/// inside llvmpipe's 65,535-iteration cap on a loop.
const MAX_ROWS_PER_GROUP: u64 = 4096;
/// Workgroups to aim for per dispatch (tiles x row groups), enough to fill a large GPU.
const TARGET_WORKGROUPS: u64 = 8192;

/// The data of `lift` as the shader reads it (`z_lift.wgsl`): two entries per part (its
/// count of observables, the index of its data), then each part's data (`z_rbf.wgsl`,
/// `z_poly.wgsl`).
fn lift_table(lift: &ShaderLift<'_>) -> Vec<f64> {
    let parts = lift.parts();
    let mut header = Vec::with_capacity(2 * parts.len());
    let mut data = Vec::new();
    for part in &parts {
        header.push(part.count() as f64);
        header.push((2 * parts.len() + data.len()) as f64);
        data.extend(part_table(part));
    }
    header.extend(data);
    header
}

/// One single lift's data.
fn part_table(lift: &ShaderLift<'_>) -> Vec<f64> {
    match *lift {
        ShaderLift::Rbf {
            lo,
            inv_width,
            centres,
            gamma,
            ..
        } => std::iter::once(gamma)
            .chain(lo.iter().copied())
            .chain(inv_width.iter().copied())
            .chain(centres.iter().copied())
            .collect(),
        ShaderLift::Polynomial {
            lo,
            scale,
            angles,
            alphas,
            ..
        } => lo
            .iter()
            .chain(scale)
            .copied()
            .chain((0..lo.len()).map(|i| (angles >> i & 1) as f64))
            .chain(alphas.iter().map(|&k| k as f64))
            .collect(),
        ShaderLift::Switch {
            dim,
            taus,
            form,
            degree,
            multipliers,
            poly,
            ..
        } => {
            let mut t = vec![
                taus.len() as f64,
                multipliers as f64,
                if degree > 0 { 1.0 } else { 0.0 },
                match form {
                    crate::observables::switching::SwitchForm::Values => 0.0,
                    crate::observables::switching::SwitchForm::Integrals => 1.0,
                },
            ];
            t.extend(taus.iter().copied());
            if let Some((lo, scale, alphas)) = poly {
                t.extend(lo.iter().chain(scale).copied());
                t.extend(std::iter::repeat_n(0.0, dim));
                t.extend(alphas.iter().map(|&k| k as f64));
            }
            t
        }
        // `ShaderLift::parts` flattens: a part is never a union.
        ShaderLift::Union(_) => Vec::new(),
    }
}

/// A lift's switch part, if it has one: its index among the parts, the system's
/// parameters (`sys_params` at binding 6) and the values of `r` per row the drift pass
/// writes (switches × times for the values, switches × 2 for the integrals). A lift has at
/// most one ([`ShaderLift::union`]).
fn switch_part(lift: &ShaderLift<'_>) -> Result<Option<(usize, Vec<f64>, usize)>> {
    lift.parts()
        .into_iter()
        .enumerate()
        .find_map(|(k, part)| match part {
            ShaderLift::Switch {
                params,
                switches,
                taus,
                form,
                ..
            } => Some(
                super::flow::sys_params(params)
                    .map(|p| (k, p, form.per_switch(taus.len()) * switches)),
            ),
            _ => None,
        })
        .transpose()
}

/// The WGSL piece of the system whose switch observables are part of `kind`, if any.
fn switch_system(kind: &ShaderLiftKind) -> Option<&str> {
    kind.parts().into_iter().find_map(|k| match k {
        ShaderLiftKind::Switch(system) => Some(system.as_str()),
        _ => None,
    })
}

pub struct GramKernel {
    /// The pipelines built, by layout.
    pipelines: Vec<(GramLayout, Pipelines)>,
    precision: Precision,
    /// The rows' scalar type and the accumulator ([`Precision::real`], [`Precision::gram`]).
    real: Real,
    acc: GramPrecision,
    source: GramSource,
    /// `None`: each call picks by width ([`GramLayout::for_width`]).
    layout: Option<GramLayout>,
    /// The drift pass of a lift with switch observables (`switch_pre.wgsl`).
    pre: Option<Pipelines>,
}

impl GramLayout {
    /// The layout for `m` observables: register-tiled above [`REGISTER_MIN_WIDTH`]; below,
    /// its 64-wide tiles would compute mostly padding (m = 6: 114 times the outputs, where
    /// 16-wide tiles compute 7 times; measured on lavapipe, a 1e7-sample m = 6 stream took
    /// 116 s register-tiled).
    pub fn for_width(m: usize) -> Self {
        if m > REGISTER_MIN_WIDTH {
            Self::Register
        } else {
            Self::OneOutput
        }
    }
}

/// Widths up to which [`GramLayout::for_width`] keeps the one-output kernel.
pub const REGISTER_MIN_WIDTH: usize = 32;

impl GramKernel {
    /// Both kernels in `precision`, each call taking the layout for its width
    /// ([`GramLayout::for_width`]).
    pub fn new(ctx: &GpuContext, precision: Precision, source: GramSource) -> Result<Self> {
        let mut k = Self::with_layout(ctx, precision, source, GramLayout::Register)?;
        // One drift pass serves both layouts.
        let other = Self::kernel(ctx, precision, &k.source, GramLayout::OneOutput)?;
        k.pipelines.push((GramLayout::OneOutput, other));
        k.layout = None;
        Ok(k)
    }

    /// The kernel of one `layout` whatever the width (`bkde bench` compares them).
    pub fn with_layout(
        ctx: &GpuContext,
        precision: Precision,
        source: GramSource,
        layout: GramLayout,
    ) -> Result<Self> {
        let pipelines = Self::kernel(ctx, precision, &source, layout)?;
        let real = precision.real();
        let pre = match &source {
            GramSource::Lift { dim, kind } => Self::drift_pass(ctx, *dim, kind, real)?,
            GramSource::Stored => None,
        };
        Ok(Self {
            pipelines: vec![(layout, pipelines)],
            precision,
            real,
            acc: precision.gram(ctx.summary().shader_f64),
            source,
            layout: Some(layout),
            pre,
        })
    }

    /// The Gram kernel's pipelines for `source` in `layout`.
    fn kernel(
        ctx: &GpuContext,
        precision: Precision,
        source: &GramSource,
        layout: GramLayout,
    ) -> Result<Pipelines> {
        let shader_f64 = ctx.summary().shader_f64;
        if precision.needs_f64() && !shader_f64 {
            return Err(Error::Gpu(format!(
                "{} has no SHADER_F64 for the {precision} Gram kernel; use df64",
                ctx.summary().name
            )));
        }
        let (real, acc) = (precision.real(), precision.gram(shader_f64));
        let (src, mut bindings) = match source {
            GramSource::Stored => (
                shader::gram_source_with(real, acc, None, layout),
                vec![(0, Access::Uniform), (1, Access::Read), (2, Access::Read)],
            ),
            GramSource::Lift { dim, kind } => (
                shader::gram_source_with(real, acc, Some((*dim, kind.clone())), layout),
                vec![
                    (0, Access::Uniform),
                    (1, Access::Read),
                    (2, Access::Read),
                    (3, Access::Read),
                ],
            ),
        };
        bindings.push((4, Access::ReadWrite));
        bindings.push((5, Access::ReadWrite));
        if let GramSource::Lift { kind, .. } = source {
            if switch_system(kind).is_some() {
                // The system's parameters, for its WGSL piece, and the rows' switch values
                // or integrals the drift pass writes (z_switch.wgsl, switch_pre.wgsl).
                bindings.push((6, Access::Read));
                bindings.push((7, Access::Read));
            }
        }
        Pipelines::new(ctx, "gram", &src, &["gram"], &bindings)
    }

    /// The drift pass (`switch_pre.wgsl`) of a lift of `dim`-D states with switch
    /// observables; `None` for a lift without them.
    fn drift_pass(
        ctx: &GpuContext,
        dim: usize,
        kind: &ShaderLiftKind,
        real: Real,
    ) -> Result<Option<Pipelines>> {
        let Some(system) = switch_system(kind) else {
            return Ok(None);
        };
        Pipelines::new(
            ctx,
            "switch drift pass",
            &shader::switch_pre_source(dim, system, real),
            &["switch_pre"],
            &[
                (0, Access::Uniform),
                (1, Access::Read),
                (2, Access::Read),
                (3, Access::Read),
                (6, Access::Read),
                (7, Access::ReadWrite),
            ],
        )
        .map(Some)
    }

    /// The precision the context's kernels run in.
    pub fn precision_for(ctx: &GpuContext) -> Precision {
        ctx.precision()
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// How the kernel accumulates.
    pub fn accumulator(&self) -> GramPrecision {
        self.acc
    }

    /// The layout a call with `m` observables runs.
    pub fn layout_for(&self, m: usize) -> GramLayout {
        self.layout.unwrap_or_else(|| GramLayout::for_width(m))
    }

    /// The pipelines of `layout`; [`GramKernel::layout_for`] only picks a layout the kernel
    /// was built with, so the error is a broken invariant, said as such.
    fn pipelines_of(&self, layout: GramLayout) -> Result<&Pipelines> {
        self.pipelines
            .iter()
            .find(|(l, _)| *l == layout)
            .map(|(_, p)| p)
            .ok_or_else(|| Error::Internal(format!("the Gram kernel has no {layout:?} pipeline")))
    }

    /// Sums over stored rows: `z`, `zf` row-major `n x m` (uploaded in the kernel's `Real`).
    pub fn sums_stored(
        &self,
        ctx: &GpuContext,
        m: usize,
        z: &[f64],
        zf: &[f64],
    ) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
        if self.source != GramSource::Stored {
            return Err(crate::error::shape(
                "Gram kernel rows",
                "states to lift (a lifting kernel)",
                "stored rows",
            ));
        }
        self.sums(ctx, m, m, z, zf, None)
    }

    /// Sums over the RBF lift of `x`, `fx` (row-major `n x d`).
    pub fn sums_rbf(
        &self,
        ctx: &GpuContext,
        rbf: &RbfDictionary,
        x: &[f64],
        fx: &[f64],
    ) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
        match rbf.shader_lift() {
            Some(lift) => self.sums_lift(ctx, &lift, x, fx),
            None => unreachable!("an RBF dictionary is a shader lift"),
        }
    }

    /// Sums over the lift `lift` of `x`, `fx` (row-major `n x d`), evaluated in the shader.
    pub fn sums_lift(
        &self,
        ctx: &GpuContext,
        lift: &ShaderLift<'_>,
        x: &[f64],
        fx: &[f64],
    ) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
        let d = match &self.source {
            GramSource::Lift { dim, kind } if kind.parts() == lift.kind().parts() => *dim,
            GramSource::Lift { kind, .. } => {
                return Err(crate::error::shape(
                    "Gram kernel rows",
                    format!("a {kind:?} lift (the kernel's)"),
                    format!("a {:?} lift", lift.kind()),
                ))
            }
            GramSource::Stored => {
                return Err(crate::error::shape(
                    "Gram kernel rows",
                    "stored rows (a stored-rows kernel)",
                    "states to lift",
                ))
            }
        };
        if lift.state_dim() != d {
            return Err(Error::Shape {
                what: "lifted dictionary",
                expected: format!("{d}-D states (the kernel's)"),
                found: format!("{}-D", lift.state_dim()),
            });
        }
        let table = lift_table(lift);
        // The shader reads the header's counts and indices as `Real`: exact below 2^24 in f32.
        if table.len() >= 1 << 24 {
            return Err(Error::invalid(
                "shader lift",
                format!("a table of {} values", table.len()),
                "fewer than 2^24 values (the shader's indices are exact f32)",
            ));
        }
        let table_buf = ctx.real_buffer("the lift's table", self.real, &table)?;
        let switch = switch_part(lift)?;
        let sys_buf = switch
            .as_ref()
            .map(|(_, p, _)| ctx.real_buffer("lift system", self.real, p))
            .transpose()?;
        let pass = match (&switch, &sys_buf) {
            (Some((k, _, per_row)), Some(params)) => Some(SwitchPass {
                params,
                base: table[2 * k + 1] as u32,
                per_row: *per_row,
            }),
            _ => None,
        };
        self.sums(ctx, lift.dim(), d, x, fx, Some((&table_buf, pass)))
    }

    fn sums(
        &self,
        ctx: &GpuContext,
        m: usize,
        row_len: usize,
        a: &[f64],
        b: &[f64],
        table: Option<(&wgpu::Buffer, Option<SwitchPass<'_>>)>,
    ) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
        if a.len() != b.len() || row_len == 0 || !a.len().is_multiple_of(row_len) {
            return Err(crate::error::shape(
                "Gram rows",
                format!("equally many rows of {row_len}"),
                format!("{} and {} values", a.len(), b.len()),
            ));
        }
        let n = (a.len() / row_len) as u64;
        if n == 0 {
            return Err(Error::EmptySampleSet(
                "no rows for the Gram matrices".into(),
            ));
        }
        let layout = self.layout_for(m);
        let pipelines = self.pipelines_of(layout)?;
        let real = self.real;
        let (tile, stage) = layout.geometry(real);
        let switch = table.as_ref().and_then(|(_, s)| s.as_ref());
        // The drift pass's values of a row of x and of f(x).
        let switch_bytes = switch.map_or(0, |s| 2 * s.per_row as u64 * real.bytes());
        let row_bytes = row_len as u64 * real.bytes();
        let ChunkPlan {
            tiles_per_side,
            tiles,
            pair_bytes,
            chunk_rows,
            groups,
        } = ChunkPlan::new(ctx, layout, real, m, n, row_bytes, switch_bytes)?;
        let a_buf = ctx.storage_buffer("gram a", chunk_rows * row_bytes, false);
        let b_buf = ctx.storage_buffer("gram b", chunk_rows * row_bytes, false);
        let partial = ctx.storage_buffer("gram partials", groups * pair_bytes, true);
        let switch_buf =
            switch.map(|_| ctx.storage_buffer("switch values", chunk_rows * switch_bytes, false));
        let done = ctx.storage_buffer("gram done", groups * tiles * 4, true);
        let mut r = DMatrix::<f64>::zeros(m, m);
        let mut q = DMatrix::<f64>::zeros(m, m);
        let step = chunk_rows as usize * row_len;
        for (ca, cb) in a.chunks(step).zip(b.chunks(step)) {
            let rows = (ca.len() / row_len) as u64;
            ctx.queue().write_buffer(&a_buf, 0, &real.encode(ca));
            ctx.queue().write_buffer(&b_buf, 0, &real.encode(cb));
            let rows_per_group = rows.div_ceil(groups).next_multiple_of(stage);
            let params = GramParams {
                n: rows as u32,
                m: m as u32,
                rows_per_group: rows_per_group as u32,
                tiles_per_side: tiles_per_side as u32,
                zero: 0,
                _pad: [0; 3],
            };
            let params_buf = ctx.uniform_buffer("gram params", &params)?;
            let mut enc = ctx.encoder("gram");
            let bind = match (&table, switch.zip(switch_buf.as_ref())) {
                (None, _) => pipelines.bind(ctx, &[&params_buf, &a_buf, &b_buf, &partial, &done]),
                (Some((t, _)), None) => {
                    pipelines.bind(ctx, &[&params_buf, &a_buf, &b_buf, t, &partial, &done])
                }
                (Some((t, _)), Some((s, values))) => {
                    self.drift_rows(ctx, &mut enc, rows, [&a_buf, &b_buf, t], s, values)?;
                    pipelines.bind(
                        ctx,
                        &[
                            &params_buf,
                            &a_buf,
                            &b_buf,
                            t,
                            &partial,
                            &done,
                            s.params,
                            values,
                        ],
                    )
                }
            };
            shader::dispatch(
                &mut enc,
                &pipelines.pipelines[0],
                &bind,
                (tiles as u32, groups as u32),
            );
            let counts = ctx.read_back::<u32>(enc, &done, 0, (groups * tiles) as usize)?;
            check_row_counts(&counts, tiles, rows, rows_per_group, stage)?;
            self.add_partials(ctx, &partial, groups as usize, &mut r, &mut q)?;
        }
        if layout == GramLayout::Register {
            // Tiles below the diagonal skipped R (and wrote zeros): mirror the upper tiles.
            let t = tile as usize;
            for i in 0..m {
                for j in 0..i {
                    if i / t > j / t {
                        r[(i, j)] = r[(j, i)];
                    }
                }
            }
        }
        if !(r.iter().all(|v| v.is_finite()) && q.iter().all(|v| v.is_finite())) {
            return Err(Error::NonFinite {
                context: "GPU Gram sums (non-finite lifted states?)".into(),
            });
        }
        Ok((r, q))
    }

    /// The drift pass of one chunk of `rows` rows into `enc`, before the Gram kernel: each
    /// row of x and of f(x) (`rows_in`: those two and the lift table) drifted once, its
    /// switch values or integrals written to `values` for every column to read.
    fn drift_rows(
        &self,
        ctx: &GpuContext,
        enc: &mut wgpu::CommandEncoder,
        rows: u64,
        rows_in: [&wgpu::Buffer; 3],
        switch: &SwitchPass<'_>,
        values: &wgpu::Buffer,
    ) -> Result<()> {
        let pre = self.pre.as_ref().ok_or_else(|| {
            Error::Internal("a switch lift's Gram kernel has no drift pass".into())
        })?;
        let params = ctx.uniform_buffer(
            "switch drift params",
            &PreParams {
                n: rows as u32,
                base: switch.base,
                _pad: [0; 2],
            },
        )?;
        let [a, b, table] = rows_in;
        let bind = pre.bind(ctx, &[&params, a, b, table, switch.params, values]);
        shader::dispatch(
            enc,
            &pre.pipelines[0],
            &bind,
            ((2 * rows).div_ceil(PRE_WORKGROUP) as u32, 1),
        );
        Ok(())
    }

    /// Adds one chunk's per-group partial sums (`groups` pairs of `m × m` matrices in
    /// `partial`) to `r` and `q`.
    fn add_partials(
        &self,
        ctx: &GpuContext,
        partial: &wgpu::Buffer,
        groups: usize,
        r: &mut DMatrix<f64>,
        q: &mut DMatrix<f64>,
    ) -> Result<()> {
        let m = r.nrows();
        let mm = m * m;
        let enc = ctx.encoder("gram read");
        let count = groups * 2 * mm;
        let sums: Vec<f64> = match self.acc {
            GramPrecision::F64 => ctx.read_back::<f64>(enc, partial, 0, count)?,
            GramPrecision::EmulatedF64 => ctx
                .read_back::<[f32; 2]>(enc, partial, 0, count)?
                .into_iter()
                .map(|[hi, lo]| hi as f64 + lo as f64)
                .collect(),
        };
        // partial[((g * 2 + {0: R, 1: Q}) * m + i) * m + j], row-major per matrix.
        for g in sums.chunks_exact(2 * mm) {
            for i in 0..m {
                for j in 0..m {
                    r[(i, j)] += g[i * m + j];
                    q[(i, j)] += g[mm + i * m + j];
                }
            }
        }
        Ok(())
    }
}

/// How the Gram sums of `n` rows are cut: the output's tiles, the chunks of rows one
/// submission takes and the workgroups that share a chunk, within the adapter's limits.
struct ChunkPlan {
    tiles_per_side: u64,
    tiles: u64,
    /// Bytes of one workgroup's partial R and Q.
    pair_bytes: u64,
    chunk_rows: u64,
    groups: u64,
}

impl ChunkPlan {
    /// The plan for `m` observables in `layout`, rows of `row_bytes` and, with switch
    /// observables, `switch_bytes` of drift-pass values per row of x and f(x); an error
    /// when one tile grid, one group's partials or one row is over the adapter's limits.
    fn new(
        ctx: &GpuContext,
        layout: GramLayout,
        real: Real,
        m: usize,
        n: u64,
        row_bytes: u64,
        switch_bytes: u64,
    ) -> Result<Self> {
        let (tile, stage) = layout.geometry(real);
        let tiles_per_side = (m as u64).div_ceil(tile);
        let tiles = tiles_per_side * tiles_per_side;
        let max_dim = ctx.limits().max_compute_workgroups_per_dimension as u64;
        if tiles > max_dim {
            return Err(Error::OverLimit {
                what: format!("the Gram tiles of {m} observables"),
                size: tiles,
                limit_name: "max_compute_workgroups_per_dimension",
                limit: max_dim,
            });
        }
        let max_bytes = ctx.max_binding_bytes();
        let pair_bytes = 2 * (m * m) as u64 * ACC_BYTES;
        let max_groups = max_bytes / pair_bytes;
        if max_groups == 0 {
            ctx.check_binding(
                || format!("the Gram partials of {m} observables"),
                pair_bytes,
            )?;
        }
        let chunk_rows = (max_bytes / row_bytes.max(switch_bytes))
            .min(MAX_ROWS_PER_SUBMISSION)
            .min(n)
            .max(1);
        if chunk_rows * row_bytes > max_bytes {
            ctx.check_binding(|| "one Gram row".into(), row_bytes)?;
        }
        if chunk_rows * switch_bytes > max_bytes {
            ctx.check_binding(|| "one row's switch observables".into(), switch_bytes)?;
        }
        let groups = TARGET_WORKGROUPS
            .div_ceil(tiles)
            .min(chunk_rows.div_ceil(stage))
            .min(max_groups)
            .min(max_dim)
            .max(1);
        Ok(Self {
            tiles_per_side,
            tiles,
            pair_bytes,
            // Few groups (wide matrices) take fewer rows per chunk.
            chunk_rows: chunk_rows.min(groups * MAX_ROWS_PER_GROUP),
            groups,
        })
    }
}

/// Every tile of every workgroup summed its share of the chunk's `rows` rows
/// (`rows_per_group` each, padded to whole stages), or the adapter cut a loop short.
fn check_row_counts(
    counts: &[u32],
    tiles: u64,
    rows: u64,
    rows_per_group: u64,
    stage: u64,
) -> Result<()> {
    for (g, per_tile) in counts.chunks_exact(tiles as usize).enumerate() {
        let begin = (g as u64 * rows_per_group).min(rows);
        let end = ((g as u64 + 1) * rows_per_group).min(rows);
        let expected = ((end - begin).div_ceil(stage) * stage) as u32;
        if let Some(&got) = per_tile.iter().find(|&&c| c != expected) {
            return Err(Error::Gpu(format!(
                "a Gram workgroup summed {got} of {expected} rows: the adapter cut a loop short"
            )));
        }
    }
    Ok(())
}

//! WGSL composition. WGSL has no `#include`: a kernel's source is a generated header (the
//! constants Rust and WGSL share) followed by the files it is built from, in order.

use super::precision::{GramPrecision, Precision, Real};
use crate::integrate::{
    ExplicitTableau, RkMethod, MAX_EVENTS_PER_SUBSTEP, MAX_ROOT_ITERATIONS, RK4, RK8, ROOT_TIME_TOL,
};
use crate::observables::polynomial::PolyBasis;
use crate::observables::{RbfKernel, ShaderLiftKind};
use crate::sampling::qmc::PRIMES;
use crate::sampling::sampler::{scrambled_layout, Sampler, SamplerKind};
use crate::system::SystemKind;

/// How the Gram kernel splits the output among invocations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GramLayout {
    /// One output per invocation, `TILE x TILE` tiles (`gram.wgsl`): 3 workgroup-memory
    /// reads per 2 products.
    OneOutput,
    /// A `REG x REG` block per invocation, `4 RT` tiles (`gram_reg.wgsl`): 12 reads per 32
    /// products, and `R` only on the tiles on and above the diagonal (mirrored on the host).
    Register,
}

impl GramLayout {
    /// Name in reports.
    pub fn key(self) -> &'static str {
        match self {
            Self::OneOutput => "one_output",
            Self::Register => "register",
        }
    }
}

/// Which accumulator the peak runs through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeakAcc {
    /// Plain f32 `acc + a * b` (the hardware's f32 FMA rate).
    F32,
    /// Native f64 (`SHADER_F64`), f64 operands: the f64 path's Gram accumulator.
    F64,
    /// Double-f32: the emulated Gram's accumulator (one `acc_add_prod` counted as 2 flops).
    Df64,
}

impl PeakAcc {
    pub fn key(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F64 => "f64",
            Self::Df64 => "df64",
        }
    }
}

/// Workgroup size of the 1-D kernels (sampling, flow map), shared with WGSL as `WG`.
pub const WG: u32 = 256;
/// Output tile side of the Gram kernel (workgroup TILE x TILE), shared as `TILE`.
pub const TILE: u32 = 16;
/// Rows staged through workgroup memory per Gram step with f32 rows, shared as `ROWS`
/// (half as many f64 rows: [`rows`]).
pub const ROWS: u32 = 64;
/// Invocations per side of the register-tiled Gram kernel's workgroup (`RT x RT`, each a
/// `REG x REG` block of outputs: a `4 RT` output tile), shared as `RT`.
pub const RT: u32 = 16;
/// Outputs per side of one invocation of the register-tiled Gram kernel (`REG` in
/// `gram_reg.wgsl`).
pub const REG: u32 = 4;
/// Rows staged per step of the register-tiled Gram kernel with f32 rows, shared as
/// `RROWS`: three staged blocks of `RROWS x 4 RT` f32 take 12 KiB of the 16 KiB of
/// workgroup memory WebGPU guarantees (half as many f64 rows, the same 12 KiB: [`rows`]).
pub const RROWS: u32 = 16;

/// Rows staged per step of the two Gram kernels (`ROWS`, `RROWS`) for rows of `real`: the
/// same bytes of workgroup memory whatever the precision (f64 rows: half as many).
pub fn rows(real: Real) -> (u32, u32) {
    let wide = (real.bytes() / Real::F32.bytes()) as u32;
    (ROWS / wide, RROWS / wide)
}

/// Consecutive Halton indices per invocation of the sampling kernels (a digit counter
/// walks them, `halton.wgsl`), shared as `PER`: a power of two, so that walks start at
/// multiples of it and their base-2 counters carry together, and 16, so that a walk's
/// 2-bit flags pack into one `u32` (`sample.wgsl`).
pub const HALTON_PER: u32 = 16;
const _: () = assert!(HALTON_PER * 2 == u32::BITS);
/// Relative time tolerance of the switch location in f32 (the CPU's, in f64, is
/// [`ROOT_TIME_TOL`]; the f64 kernels use that): about 8 ulp of the substep.
pub const ROOT_TIME_TOL_F32: f32 = 1e-6;

pub const COMMON: &str = include_str!("../../../shaders/common.wgsl");
pub const MATH_F64: &str = include_str!("../../../shaders/math_f64.wgsl");
pub const MATH_F32: &str = include_str!("../../../shaders/math_f32.wgsl");
pub const SYSTEM: &str = include_str!("../../../shaders/system.wgsl");
pub const RK4_STEPPER: &str = include_str!("../../../shaders/rk4.wgsl");
pub const FLOW: &str = include_str!("../../../shaders/flow.wgsl");
pub const U64: &str = include_str!("../../../shaders/u64.wgsl");
pub const HALTON: &str = include_str!("../../../shaders/halton.wgsl");
pub const HALTON_F32: &str = include_str!("../../../shaders/halton_f32.wgsl");
pub const HALTON_F64: &str = include_str!("../../../shaders/halton_f64.wgsl");
pub const SAMPLER: &str = include_str!("../../../shaders/sampler.wgsl");
pub const POINTS: &str = include_str!("../../../shaders/points.wgsl");
pub const SAMPLE: &str = include_str!("../../../shaders/sample.wgsl");
pub const GRAM_PARAMS: &str = include_str!("../../../shaders/gram_params.wgsl");
pub const GRAM: &str = include_str!("../../../shaders/gram.wgsl");
pub const GRAM_REG: &str = include_str!("../../../shaders/gram_reg.wgsl");
pub const ACC_F64: &str = include_str!("../../../shaders/acc_f64.wgsl");
pub const ACC_DF64: &str = include_str!("../../../shaders/acc_df64.wgsl");
pub const Z_STORED: &str = include_str!("../../../shaders/z_stored.wgsl");
pub const Z_LIFT: &str = include_str!("../../../shaders/z_lift.wgsl");
pub const Z_RBF: &str = include_str!("../../../shaders/z_rbf.wgsl");
pub const Z_POLY: &str = include_str!("../../../shaders/z_poly.wgsl");
pub const Z_SWITCH: &str = include_str!("../../../shaders/z_switch.wgsl");
pub const SWITCH_DRIFT: &str = include_str!("../../../shaders/switch_drift.wgsl");
pub const SWITCH_PRE: &str = include_str!("../../../shaders/switch_pre.wgsl");
pub const ACC_F32: &str = include_str!("../../../shaders/acc_f32.wgsl");
pub const FMA_PEAK: &str = include_str!("../../../shaders/fma_peak.wgsl");

/// The generated header for kernels in `real`: the scalar type (`alias Real`), workgroup
/// sizes, the Gram kernels' staged rows and the event constants. The tableau and the Halton
/// bases enter as literals in the generated pieces ([`rk_step_source`], [`halton_walk`]).
pub fn header(real: Real) -> String {
    let (rows, rrows) = rows(real);
    let tol = match real {
        Real::F64 => format!("{ROOT_TIME_TOL:?}"),
        Real::F32 => format!("{ROOT_TIME_TOL_F32:?}"),
    };
    format!(
        "// generated by bkde::backend::gpu::shader::header\n\
         alias Real = {ty};\n\
         const WG: u32 = {WG}u;\n\
         const TILE: u32 = {TILE}u;\n\
         const ROWS: u32 = {rows}u;\n\
         const RT: u32 = {RT}u;\n\
         const REG: u32 = {REG}u;\n\
         const RROWS: u32 = {rrows}u;\n\
         const PER: u32 = {HALTON_PER}u;\n\
         const MAX_EVENTS_PER_SUBSTEP: u32 = {MAX_EVENTS_PER_SUBSTEP}u;\n\
         const MAX_ROOT_ITERATIONS: u32 = {MAX_ROOT_ITERATIONS}u;\n\
         const ROOT_TIME_TOL: Real = {tol};\n",
        ty = real.wgsl(),
    )
}

/// Header + the elementary functions of `real` + parts, each part preceded by a comment
/// naming it.
pub fn compose(real: Real, parts: &[(&str, &str)]) -> String {
    let mut out = header(real);
    let math = match real {
        Real::F64 => ("math_f64.wgsl", MATH_F64),
        Real::F32 => ("math_f32.wgsl", MATH_F32),
    };
    for (name, src) in std::iter::once(&math).chain(parts) {
        out.push_str("\n// ---- ");
        out.push_str(name);
        out.push_str(" ----\n");
        out.push_str(src);
    }
    out
}

/// The system piece plus the shared system interface.
fn system_parts(system: &str) -> [(&'static str, &str); 3] {
    [
        ("common.wgsl", COMMON),
        ("system", system),
        ("system.wgsl", SYSTEM),
    ]
}

/// Flow-map kernel for a system's WGSL piece, stepping with `method`, in `real`.
pub fn flow_source(system: &str, method: RkMethod, real: Real) -> String {
    let [a, b, c] = system_parts(system);
    let step = rk_step_source(method, real);
    compose(
        real,
        &[
            a,
            b,
            c,
            ("rk step", &step),
            ("rk4.wgsl", RK4_STEPPER),
            ("flow.wgsl", FLOW),
        ],
    )
}

/// `rk_step` of `rk4.wgsl` from the tableau of `method` ([`RK4`], [`RK8`]): one `let` per
/// stage and the coefficients as literals of `real`, the zero ones left out (a loop over a
/// private array of stages, with the tableau in private arrays, leaves the unrolling and the
/// zeros to the driver). Each product is `h * a * k` and the terms are added left to right,
/// as in the CPU's `tableau_step`.
pub fn rk_step_source(method: RkMethod, real: Real) -> String {
    match method {
        RkMethod::Rk4 => tableau_source(&RK4, real),
        RkMethod::Rk8 => tableau_source(&RK8, real),
    }
}

fn tableau_source<const N: usize>(t: &ExplicitTableau<N>, real: Real) -> String {
    let mut body = String::new();
    for (i, row) in t.a.iter().enumerate() {
        let terms: Vec<String> = row[..i]
            .iter()
            .enumerate()
            .filter(|(_, &a)| a != 0.0)
            .map(|(j, &a)| format!(" + h * {} * k{j}[c]", real.literal(a)))
            .collect();
        if terms.is_empty() {
            body.push_str(&format!("    let k{i} = rhs(x, mode);\n"));
        } else {
            body.push_str(&format!(
                "    var s{i} = x;\n    for (var c = 0u; c < DIM; c++) {{\n        s{i}[c] = s{i}[c]{};\n    }}\n    let k{i} = rhs(s{i}, mode);\n",
                terms.join("")
            ));
        }
    }
    let out: String =
        t.b.iter()
            .enumerate()
            .filter(|(_, &b)| b != 0.0)
            .map(|(i, &b)| format!(" + h * {} * k{i}[c]", real.literal(b)))
            .collect();
    format!(
        "fn rk_step(x: State, mode: u32, h: Real) -> State {{\n{body}    var out = x;\n    for (var c = 0u; c < DIM; c++) {{\n        out[c] = out[c]{out};\n    }}\n    return out;\n}}\n"
    )
}

/// The digit counter of the Halton kernels in `real`.
fn halton_digits(real: Real) -> (&'static str, &'static str) {
    match real {
        Real::F64 => ("halton_f64.wgsl", HALTON_F64),
        Real::F32 => ("halton_f32.wgsl", HALTON_F32),
    }
}

/// Whether a sampling kernel of `sampler` over indices below `end` needs the Halton
/// counters' 64-bit paths (`WIDE` in `halton.wgsl`): a Halton walk past 2^32. The other
/// samplers compute in 64 bits throughout.
pub fn needs_wide(sampler: &Sampler, end: u64) -> bool {
    sampler.kind == SamplerKind::Halton && end > 1 << 32
}

/// The sampler's pieces: 64-bit integers, `halton.wgsl` with `WIDE` (see [`needs_wide`]),
/// the digit counter of `real`, the randomised samplers' functions where `sampler` is one,
/// and the walk ([`sampler_walk`]).
fn sampler_parts(
    dim: usize,
    real: Real,
    sampler: &Sampler,
    wide: bool,
) -> Vec<(&'static str, String)> {
    let mut parts = vec![
        ("u64.wgsl", U64.to_string()),
        ("index width", format!("const WIDE: bool = {wide};\n")),
        ("halton.wgsl", HALTON.to_string()),
        {
            let (name, src) = halton_digits(real);
            (name, src.to_string())
        },
    ];
    if sampler.is_randomised() {
        parts.push(("sampler.wgsl", SAMPLER.to_string()));
    }
    parts.push(("sampler walk", sampler_walk(dim, sampler, real)));
    parts
}

fn compose_owned(
    real: Real,
    head: &[(&str, &str)],
    owned: &[(&str, String)],
    tail: &[(&str, &str)],
) -> String {
    let owned: Vec<(&str, &str)> = owned.iter().map(|(n, s)| (*n, s.as_str())).collect();
    let parts: Vec<(&str, &str)> = head.iter().chain(&owned).chain(tail).copied().collect();
    compose(real, &parts)
}

/// Sampling (classify, scan, scatter) kernel for a system's WGSL piece of dimension `dim`,
/// its points those of `sampler` (its kind and shift; the seed is in the tables), with the
/// 64-bit Halton paths when `wide` ([`needs_wide`]).
pub fn sample_source(
    system: &str,
    dim: usize,
    real: Real,
    sampler: &Sampler,
    wide: bool,
) -> String {
    compose_owned(
        real,
        &system_parts(system),
        &sampler_parts(dim, real, sampler, wide),
        &[("sample.wgsl", SAMPLE)],
    )
}

/// The walk functions of `halton.wgsl` for `dim` coordinates, unrolled, each coordinate's
/// base (from [`PRIMES`]) a literal, so that the driver's compiler can keep the counters
/// in registers and divide by constants (a loop over a private array of counters was ×1.5
/// slower on lavapipe; callers keep `dim` within `MAX_GPU_DIM`, far below `PRIMES.len()`).
/// The box is read from `sample_real` (`[h_max, band, lo[dim], width[dim]]`).
pub fn halton_walk(dim: usize) -> String {
    sampler_walk(dim, &Sampler::default(), Real::F64)
}

/// The walk of `sampler` in `dim` coordinates: the Halton digit counters ([`halton_walk`])
/// or, for the scrambled and random samplers, the index itself with every coordinate
/// computed from it (`sampler.wgsl`, each coordinate's base, table offset and digits as
/// literals), then the shift where the sampler has one (`sample_real[2 + 2 dim + c]`) and
/// the box. `real` is the type of the literals.
pub fn sampler_walk(dim: usize, sampler: &Sampler, real: Real) -> String {
    let scale = |c: usize, value: String| {
        let value = if sampler.shift {
            format!("shifted({value}, sample_real[{}])", 2 + 2 * dim + c)
        } else {
            value
        };
        format!(
            "    x[{c}] = sample_real[{lo}] + sample_real[{width}] * {value};\n",
            lo = 2 + c,
            width = 2 + dim + c,
        )
    };
    let mut point = String::new();
    if sampler.kind == SamplerKind::Halton {
        let mut at = String::new();
        let mut next = String::new();
        for (c, base) in PRIMES.iter().take(dim).enumerate() {
            at.push_str(&format!("    w[{c}] = digits_at(index, {base}u);\n"));
            next.push_str(&format!("    n[{c}] = digits_next(w[{c}], {base}u);\n"));
            point.push_str(&scale(c, format!("digits_value(w[{c}], {base}u)")));
        }
        return format!(
            "alias Walk = array<Digits, {dim}>;\n\n\
             fn walk_at(index: U64) -> Walk {{\n    var w: Walk;\n{at}    return w;\n}}\n\n\
             fn walk_next(w: Walk) -> Walk {{\n    var n: Walk;\n{next}    return n;\n}}\n\n\
             fn walk_point(w: Walk) -> State {{\n    var x: State;\n{point}    return x;\n}}\n"
        );
    }
    let layout = scrambled_layout(dim);
    for c in 0..dim {
        let value = match sampler.kind {
            SamplerKind::ScrambledHalton => {
                let (b, at, k, den) = layout[c];
                format!(
                    "scrambled_halton(w, {b}u, {at}u, {k}u, {})",
                    real.literal(den as f64)
                )
            }
            SamplerKind::Sobol => format!("sobol_owen(w.x, {c}u, {}u)", 32 * dim),
            SamplerKind::Random => format!("random_unit(w, {c}u)"),
            SamplerKind::Halton => unreachable!("the Halton walk returned above"),
        };
        point.push_str(&scale(c, value));
    }
    format!(
        "alias Walk = U64;\n\n\
         fn walk_at(index: U64) -> Walk {{\n    return index;\n}}\n\n\
         fn walk_next(w: Walk) -> Walk {{\n    return u64_add32(w, 1u);\n}}\n\n\
         fn walk_point(w: Walk) -> State {{\n    var x: State;\n{point}    return x;\n}}\n"
    )
}

/// Points of `sampler` in dimension `dim`, no system (`wide`: as [`sample_source`]).
pub fn points_source(dim: usize, real: Real, sampler: &Sampler, wide: bool) -> String {
    let piece = format!("const DIM: u32 = {dim}u;\nalias State = array<Real, DIM>;\n");
    compose_owned(
        real,
        &[("common.wgsl", COMMON), ("dimension", &piece)],
        &sampler_parts(dim, real, sampler, wide),
        &[("points.wgsl", POINTS)],
    )
}

/// Gram kernel in `precision` on an adapter with (`shader_f64`) or without f64: rows of
/// its `Real`, sums in its accumulator; `lift` the row source (`None`: stored z; a state
/// dimension and the lift's kind: lifted in the shader); the register-tiled layout.
pub fn gram_source(
    precision: Precision,
    shader_f64: bool,
    lift: Option<(usize, ShaderLiftKind)>,
) -> String {
    gram_source_with(
        precision.real(),
        precision.gram(shader_f64),
        lift,
        GramLayout::Register,
    )
}

/// The Gram kernel of rows in `real`, sums in `acc`, rows from `lift`, in `layout`.
pub fn gram_source_with(
    real: Real,
    acc: GramPrecision,
    lift: Option<(usize, ShaderLiftKind)>,
    layout: GramLayout,
) -> String {
    let kernel = match layout {
        GramLayout::OneOutput => ("gram.wgsl", GRAM),
        GramLayout::Register => ("gram_reg.wgsl", GRAM_REG),
    };
    let acc = match acc {
        GramPrecision::F64 => ("acc_f64.wgsl", ACC_F64),
        GramPrecision::EmulatedF64 => ("acc_df64.wgsl", ACC_DF64),
    };
    let mut parts = vec![
        ("gram_params.wgsl", GRAM_PARAMS.to_string()),
        (acc.0, acc.1.to_string()),
    ];
    match lift {
        None => parts.push(("z_stored.wgsl", Z_STORED.to_string())),
        Some((d, kind)) => {
            let singles = kind.parts();
            parts.push(("lift constants", format!("const LIFT_DIM: u32 = {d}u;\n")));
            parts.push(("z_lift.wgsl", Z_LIFT.to_string()));
            let system = singles.iter().find_map(|k| match k {
                ShaderLiftKind::Switch(source) => Some(source),
                _ => None,
            });
            if let Some(source) = system {
                parts.extend(system_at_binding_6(source));
            }
            if singles.iter().any(|k| matches!(k, ShaderLiftKind::Rbf(_))) {
                parts.push(("z_rbf.wgsl", Z_RBF.to_string()));
            }
            if system.is_some()
                || singles
                    .iter()
                    .any(|k| matches!(k, ShaderLiftKind::Polynomial(_)))
            {
                parts.push(("z_poly.wgsl", Z_POLY.to_string()));
            }
            if system.is_some() {
                parts.push(("z_switch.wgsl", Z_SWITCH.to_string()));
            }
            parts.push(("load_z", load_z_source(&singles)));
        }
    }
    parts.push((kernel.0, kernel.1.to_string()));
    let refs: Vec<(&str, &str)> = parts.iter().map(|(n, s)| (*n, s.as_str())).collect();
    compose(real, &refs)
}

/// The system's piece and interface, its parameters at binding 6 (0 is the kernel's own).
fn system_at_binding_6(source: &str) -> [(&'static str, String); 2] {
    [
        ("system", source.to_string()),
        (
            "system.wgsl (parameters at binding 6)",
            SYSTEM.replace(
                "@group(0) @binding(0) var<storage, read> sys_params",
                "@group(0) @binding(6) var<storage, read> sys_params",
            ),
        ),
    ]
}

/// The drift pass of switch observables (`switch_pre.wgsl`) for `d`-D states of the system
/// whose WGSL piece `system` is, in `real`: its rows' switch values or integrals, which the
/// Gram kernel's `z_switch.wgsl` reads at binding 7.
pub fn switch_pre_source(d: usize, system: &str, real: Real) -> String {
    let mut parts = vec![
        ("lift constants", format!("const LIFT_DIM: u32 = {d}u;\n")),
        ("z_lift.wgsl", Z_LIFT.to_string()),
    ];
    parts.extend(system_at_binding_6(system));
    parts.push(("switch_drift.wgsl", SWITCH_DRIFT.to_string()));
    parts.push(("switch_pre.wgsl", SWITCH_PRE.to_string()));
    let refs: Vec<(&str, &str)> = parts.iter().map(|(n, s)| (*n, s.as_str())).collect();
    compose(real, &refs)
}

/// `load_z` over the parts `kinds` (single kinds, in order): the state's columns, then
/// each part's count of columns (`lift[2 k]`) from its data (at `lift[2 k + 1]`,
/// z_lift.wgsl).
fn load_z_source(kinds: &[&ShaderLiftKind]) -> String {
    let mut body = String::from(
        "fn load_z(which: u32, row: u32, col: u32) -> Real {\n    \
         if (col < LIFT_DIM) {\n        return state_value(which, row, col);\n    }\n    \
         var j = col - LIFT_DIM;\n",
    );
    for (k, kind) in kinds.iter().enumerate() {
        let call = match kind {
            ShaderLiftKind::Rbf(kernel) => {
                let code = match kernel {
                    RbfKernel::Gaussian => 0,
                    RbfKernel::ThinPlate => 1,
                };
                format!(
                    "rbf_value(which, row, j, u32(lift[{}]), {code}u)",
                    2 * k + 1
                )
            }
            ShaderLiftKind::Polynomial(basis) => {
                let code = match basis {
                    PolyBasis::Legendre => 0,
                    PolyBasis::Chebyshev => 1,
                };
                format!(
                    "poly_value(which, row, j, u32(lift[{}]), {code}u)",
                    2 * k + 1
                )
            }
            ShaderLiftKind::Switch(_) => {
                format!("switch_obs(which, row, j, u32(lift[{}]))", 2 * k + 1)
            }
            // `ShaderLiftKind::parts` flattens: a part is never a union.
            ShaderLiftKind::Union(_) => unreachable!("a flattened part is a union"),
        };
        if k + 1 == kinds.len() {
            body.push_str(&format!("    return {call};\n"));
        } else {
            body.push_str(&format!(
                "    if (j < u32(lift[{c}])) {{\n        return {call};\n    }}\n    \
                 j -= u32(lift[{c}]);\n",
                c = 2 * k
            ));
        }
    }
    body.push_str("}\n");
    body
}

/// Every kind of lift a Gram kernel can be specialised to, and two unions (polynomials
/// with Gaussians, with both RBF kernels after them).
pub fn lift_kinds() -> Vec<ShaderLiftKind> {
    use crate::util::choice::Choice;
    let mut kinds: Vec<ShaderLiftKind> = RbfKernel::ALL
        .iter()
        .map(|&k| ShaderLiftKind::Rbf(k))
        .chain(
            PolyBasis::ALL
                .iter()
                .map(|&b| ShaderLiftKind::Polynomial(b)),
        )
        .collect();
    kinds.push(ShaderLiftKind::Union(vec![
        ShaderLiftKind::Polynomial(PolyBasis::Legendre),
        ShaderLiftKind::Rbf(RbfKernel::Gaussian),
    ]));
    kinds.push(ShaderLiftKind::Union(vec![
        ShaderLiftKind::Polynomial(PolyBasis::Chebyshev),
        ShaderLiftKind::Rbf(RbfKernel::Gaussian),
        ShaderLiftKind::Rbf(RbfKernel::ThinPlate),
    ]));
    kinds
}

/// The FMA-peak kernel through one accumulator (operands in f64 for the f64 one: the f64
/// path's rate; in f32 for the others).
pub fn peak_source(acc: PeakAcc) -> String {
    let (real, acc) = match acc {
        PeakAcc::F32 => (Real::F32, ("acc_f32.wgsl", ACC_F32)),
        PeakAcc::F64 => (Real::F64, ("acc_f64.wgsl", ACC_F64)),
        PeakAcc::Df64 => (Real::F32, ("acc_df64.wgsl", ACC_DF64)),
    };
    compose(
        real,
        &[
            ("common.wgsl", COMMON),
            ("gram_params.wgsl", GRAM_PARAMS),
            acc,
            ("fma_peak.wgsl", FMA_PEAK),
        ],
    )
}

/// A composed source the program can build: its name, its WGSL and whether it needs
/// `SHADER_F64` (f64 rows or an f64 accumulator).
#[derive(Debug, Clone)]
pub struct Composed {
    pub name: String,
    pub source: String,
    pub needs_f64: bool,
}

/// Every sampler shape a kernel is compiled for: each kind, with and without the shift,
/// and the Halton ones with the 64-bit paths too.
fn sampler_shapes() -> Vec<(Sampler, bool)> {
    let mut out = Vec::new();
    for &kind in <SamplerKind as crate::util::choice::Choice>::ALL {
        for shift in [false, true] {
            let sampler = Sampler {
                kind,
                seed: 0,
                shift,
            };
            out.push((sampler, false));
            if kind == SamplerKind::Halton {
                out.push((sampler, true));
            }
        }
    }
    out
}

/// A kernel name's part for the sampler: nothing for the plain Halton sequence, `sobol/`,
/// `halton+shift/wide/`.
fn shape_part(sampler: &Sampler, wide: bool) -> String {
    let mut part = String::new();
    if !sampler.is_plain_halton() {
        part = format!("{}/", sampler.shape_key());
    }
    if wide {
        part.push_str("wide/");
    }
    part
}

/// Every composed source the program can build, in every precision (for validation tests).
pub fn all_sources() -> Vec<Composed> {
    let mut out = Vec::new();
    let mut push = |name: String, source: String, needs_f64: bool| {
        out.push(Composed {
            name,
            source,
            needs_f64,
        })
    };
    let systems: Vec<_> = <SystemKind as crate::util::choice::Choice>::ALL
        .iter()
        .filter_map(|kind| kind.build(Default::default()).ok().map(|s| (*kind, s)))
        .collect();
    for real in [Real::F64, Real::F32] {
        let r = real.wgsl();
        let wide = real == Real::F64;
        for (kind, sys) in &systems {
            if let Some(w) = sys.wgsl() {
                for method in <RkMethod as crate::util::choice::Choice>::ALL {
                    push(
                        format!("flow/{kind}/{method}/{r}"),
                        flow_source(&w.source, *method, real),
                        wide,
                    );
                }
                for (sampler, past_u32) in sampler_shapes() {
                    push(
                        format!("sample/{kind}/{}{r}", shape_part(&sampler, past_u32)),
                        sample_source(&w.source, sys.dim(), real, &sampler, past_u32),
                        wide,
                    );
                }
                if sys.n_switches() > 0 {
                    push(
                        format!("switch_pre/{kind}/{r}"),
                        switch_pre_source(sys.dim(), &w.source, real),
                        wide,
                    );
                }
            }
        }
        for d in [2, 6] {
            for (sampler, past_u32) in sampler_shapes() {
                push(
                    format!("points/{d}d/{}{r}", shape_part(&sampler, past_u32)),
                    points_source(d, real, &sampler, past_u32),
                    wide,
                );
            }
        }
    }
    for precision in <Precision as crate::util::choice::Choice>::ALL {
        let (real, acc) = (precision.real(), precision.gram(true));
        let p = precision.key();
        let wide = real == Real::F64 || acc == GramPrecision::F64;
        for layout in [GramLayout::Register, GramLayout::OneOutput] {
            let l = layout.key();
            push(
                format!("gram/{l}/stored/{p}"),
                gram_source_with(real, acc, None, layout),
                wide,
            );
            for kind in lift_kinds() {
                push(
                    format!("gram/{l}/{kind:?}/{p}"),
                    gram_source_with(real, acc, Some((6, kind.clone())), layout),
                    wide,
                );
            }
            // Switch observables with each switched system's piece.
            for (kind, sys) in &systems {
                if let (Some(w), true) = (sys.wgsl(), sys.n_switches() > 0) {
                    let lift = ShaderLiftKind::Union(vec![
                        ShaderLiftKind::Polynomial(PolyBasis::Legendre),
                        ShaderLiftKind::Switch(w.source.into_owned()),
                    ]);
                    push(
                        format!("gram/{l}/switch/{kind}/{p}"),
                        gram_source_with(real, acc, Some((sys.dim(), lift)), layout),
                        wide,
                    );
                }
            }
        }
    }
    for acc in [PeakAcc::F32, PeakAcc::F64, PeakAcc::Df64] {
        push(
            format!("fma_peak/{}", acc.key()),
            peak_source(acc),
            acc == PeakAcc::F64,
        );
    }
    out
}

/// Builds a shader module, turning WGSL errors into [`crate::Error::Gpu`].
pub fn module(
    ctx: &super::GpuContext,
    label: &str,
    source: &str,
) -> crate::Result<wgpu::ShaderModule> {
    let device = ctx.device();
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    match pollster::block_on(scope.pop()) {
        None => Ok(module),
        Some(e) => Err(crate::Error::Gpu(format!("shader `{label}`: {e}"))),
    }
}

/// How a kernel reads a binding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Access {
    Uniform,
    Read,
    ReadWrite,
}

/// Compute pipelines for `entries` of one module sharing one explicit bind-group layout
/// (`(binding, access)` pairs).
pub(crate) struct Pipelines {
    pub layout: wgpu::BindGroupLayout,
    pub pipelines: Vec<wgpu::ComputePipeline>,
    bindings: Vec<u32>,
}

impl Pipelines {
    pub fn new(
        ctx: &super::GpuContext,
        label: &str,
        source: &str,
        entries: &[&str],
        bindings: &[(u32, Access)],
    ) -> crate::Result<Self> {
        let device = ctx.device();
        let module = module(ctx, label, source)?;
        let layout_entries: Vec<_> = bindings
            .iter()
            .map(|&(binding, access)| wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match access {
                        Access::Uniform => wgpu::BufferBindingType::Uniform,
                        Access::Read => wgpu::BufferBindingType::Storage { read_only: true },
                        Access::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(label),
            entries: &layout_entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipelines = entries
            .iter()
            .map(|entry| {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(&pipeline_layout),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(crate::Error::Gpu(format!("pipeline `{label}`: {e}")));
        }
        Ok(Self {
            layout,
            pipelines,
            bindings: bindings.iter().map(|b| b.0).collect(),
        })
    }

    /// A bind group with `buffers` in the order of the layout's bindings.
    pub fn bind(&self, ctx: &super::GpuContext, buffers: &[&wgpu::Buffer]) -> wgpu::BindGroup {
        let entries: Vec<_> = self
            .bindings
            .iter()
            .zip(buffers)
            .map(|(&binding, buf)| wgpu::BindGroupEntry {
                binding,
                resource: buf.as_entire_binding(),
            })
            .collect();
        ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &self.layout,
            entries: &entries,
        })
    }
}

/// Records one dispatch of `pipeline` over a `grid` of workgroups.
pub(crate) fn dispatch(
    encoder: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    bind_group: &wgpu::BindGroup,
    grid: (u32, u32),
) {
    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: None,
        timestamp_writes: None,
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bind_group, &[]);
    pass.dispatch_workgroups(grid.0, grid.1, 1);
}

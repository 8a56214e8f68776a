//! `bkde bench`: throughput of the heavy kernels across sample counts, CPU and GPU side by
//! side, in the units of docs/benchmarks.md. The criterion benches (`benches/`) measure
//! the same kernels with statistics; this is the one-command version for a user's card.

pub mod fixtures;

use std::time::Instant;

use serde::Serialize;

use crate::backend::cpu::{self, Cpu, QrReduction};
use crate::backend::gpu::{
    FlowKernel, Gpu, GramKernel, GramLayout, GramPrecision, GramSource, PeakAcc, PeakKernel,
    PointsKernel, PointsMethod, Precision, Real, SampleKernel,
};
use crate::backend::{Compute, Reduction};
use crate::error::{Error, Result};
use crate::integrate::Integrator;
use crate::kde::{default_block, Decomposition, KdeOptions, QrReducer, Solver};
use crate::observables::dictionary::Dictionary;
use crate::observables::polynomial::{PolynomialDictionary, PolynomialSpec};
use crate::observables::switching::{SwitchDictionary, SwitchForm, SwitchSpec};
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::sampling::qmc::Halton;
use crate::sampling::stream;
use crate::sampling::{sample, SampleRequest};
use crate::system::{Cable3, Cable3Params, FileSystem, Pendulum, PendulumParams, System};
use crate::util::progress::Progress;

/// Substeps per dt in the flow benchmark (the numpy anchor uses 10).
pub const FLOW_SUBSTEPS: usize = 10;

/// Indices per call of the sampling kernel in `sample_kernel_pendulum` (its largest block).
const SAMPLE_KERNEL_BLOCK: u64 = 1 << 24;

/// Largest N at which the one-output Gram kernel is measured beside the register-tiled one.
const ONE_OUTPUT_MAX_N: u64 = 1_000_000;

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    /// Sample counts N.
    pub sizes: Vec<u64>,
    /// Each measurement repeats until it has run this long (at least once, at most 20 times).
    pub min_seconds: f64,
    /// RBF counts of the Gram benchmarks (columns = count + 6).
    pub rbf_counts: Vec<usize>,
    /// Largest N for reductions with more than 200 columns (their cost grows as m^2).
    pub max_n_wide: u64,
    /// Most bytes of rows lifted beforehand for the stored-rows reductions (`16 N m`).
    pub max_stored_bytes: u64,
    /// Which solvers' reductions to measure (the Gram reduction, the streamed QR).
    pub solvers: Vec<Solver>,
    /// Time a training epoch of the Table I and Table II shapes (native CPU trainer).
    pub train: bool,
    /// Measure only the kernels whose name contains one of these (empty: all).
    pub only: Vec<String>,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            sizes: vec![1_000, 10_000, 100_000, 1_000_000],
            min_seconds: 0.5,
            rbf_counts: vec![100, 500],
            max_n_wide: 100_000,
            max_stored_bytes: 2 << 30,
            solvers: vec![Solver::Gram, Solver::Qr],
            train: true,
            only: Vec::new(),
        }
    }
}

impl BenchConfig {
    /// Whether a reduction with `columns` runs at `n` (wide ones stop at `max_n_wide`).
    fn runs_gram(&self, columns: usize, n: u64) -> bool {
        columns <= 200 || n <= self.max_n_wide
    }

    fn measures(&self, solver: Solver) -> bool {
        self.solvers.contains(&solver)
    }

    /// Checks the sizes and the time per measurement.
    pub fn check(&self) -> Result<()> {
        let config = self;
        if config.sizes.is_empty() || config.sizes.contains(&0) {
            return Err(Error::invalid(
                "bench sizes",
                format!("{:?}", config.sizes),
                "positive counts",
            ));
        }
        if !(config.min_seconds.is_finite() && config.min_seconds >= 0.0) {
            return Err(Error::invalid(
                "min seconds",
                config.min_seconds,
                "a finite number >= 0",
            ));
        }
        Ok(())
    }

    /// Whether the kernel `name` is measured (`only`).
    fn selects(&self, name: &str) -> bool {
        self.only.is_empty() || self.only.iter().any(|o| name.contains(o.as_str()))
    }
}

/// One measurement.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub kernel: String,
    pub device: String,
    pub n: u64,
    /// Median seconds per run.
    pub seconds: f64,
    pub throughput: f64,
    pub unit: Unit,
    pub repeats: usize,
    /// A GPU Gram row's GFLOP/s as a fraction of the adapter's FMA peak through the same
    /// accumulator (its `fma_peak_*` row, when measured in the same run).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub of_peak: Option<f64>,
}

/// Machine and adapter the numbers came from.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub cpu: String,
    pub cpu_threads: usize,
    pub adapter: Option<crate::backend::gpu::AdapterSummary>,
    pub config: BenchConfig,
    pub results: Vec<BenchRow>,
}

impl std::fmt::Display for BenchReport {
    /// The table `bkde bench` prints: a line on the machine, then a row per case.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bkde bench | CPU: {} ({} threads) | GPU: {}",
            self.cpu,
            self.cpu_threads,
            self.adapter
                .as_ref()
                .map_or("none".to_string(), |s| s.to_string())
        )?;
        let w = self
            .results
            .iter()
            .map(|r| r.device.len())
            .fold("device".len(), usize::max);
        write!(
            f,
            "{:<24} {:<w$} {:>10} {:>11} {:>12}  {:<16} of peak",
            "kernel", "device", "N", "seconds", "throughput", "unit"
        )?;
        for r in &self.results {
            let of_peak = r
                .of_peak
                .map_or(String::new(), |p| format!("{:.1} %", 100.0 * p));
            write!(
                f,
                "\n{:<24} {:<w$} {:>10} {:>11.5} {:>12.3e}  {:<16} {of_peak}",
                r.kernel,
                r.device,
                r.n,
                r.seconds,
                r.throughput,
                r.unit.key()
            )?;
        }
        Ok(())
    }
}

/// Median wall time of `f` after one warm-up run (pipelines compile there).
fn measure(min_seconds: f64, mut f: impl FnMut() -> Result<()>) -> Result<(f64, usize)> {
    f()?;
    let mut times = Vec::new();
    let start = Instant::now();
    while times.is_empty() || (start.elapsed().as_secs_f64() < min_seconds && times.len() < 20) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], times.len()))
}

/// The CPU model name (Linux), else the architecture.
pub fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

crate::choice! {
    /// The unit of a benchmark's throughput (per second).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Unit: "unit" {
        /// Halton points (or sampled indices) per second.
        Points = "points/s",
        /// RK4 substeps per second (the flow map).
        Substeps = "RK4 substeps/s",
        /// Billions of floating-point operations per second.
        Gflops = "GFLOP/s",
        /// Solves from a factor per second.
        Solves = "solves/s",
        /// Training samples per second.
        Samples = "samples/s",
        /// MPC steps per second.
        Steps = "steps/s",
        /// Raw Halton indices per second (a whole streamed pipeline).
        Indices = "indices/s",
    }
}

impl Unit {
    /// Elements (criterion's count) in one unit of work: a GFLOP is 1e9 operations.
    pub fn elements(self, work: f64) -> u64 {
        match self {
            Unit::Gflops => (work * 1e9).round() as u64,
            _ => work.round().max(1.0) as u64,
        }
    }
}

/// One benchmark case: what, where, how much work, and the work itself. [`cases`] is the
/// one list that `bkde bench` ([`run`]) and the criterion benches (`benches/`) both measure.
pub struct Case<'a> {
    pub kernel: String,
    pub device: String,
    pub n: u64,
    /// Work per run, in `unit` · seconds.
    pub work: f64,
    pub unit: Unit,
    pub run: Box<dyn FnMut() -> Result<()> + 'a>,
    /// The adapter's multiply-add peak through this accumulator, when the case measures it.
    pub peak_of: Option<PeakAcc>,
    /// The peak this case's throughput is read against (a GPU Gram row).
    pub against: Option<PeakAcc>,
}

impl<'a> Case<'a> {
    fn new(
        kernel: impl Into<String>,
        device: impl Into<String>,
        n: u64,
        work: f64,
        unit: Unit,
        run: impl FnMut() -> Result<()> + 'a,
    ) -> Self {
        Self {
            kernel: kernel.into(),
            device: device.into(),
            n,
            work,
            unit,
            run: Box::new(run),
            peak_of: None,
            against: None,
        }
    }

    /// Read against the peak of `acc`.
    fn against(mut self, acc: PeakAcc) -> Self {
        self.against = Some(acc);
        self
    }

    /// The peak of `acc`.
    fn peak_of(mut self, acc: PeakAcc) -> Self {
        self.peak_of = Some(acc);
        self
    }
}

/// The data and kernels the cases work on, built once (pipelines compile here, outside
/// the timed runs): the largest accepted cable3 set (prefixes for smaller N), its stand-in
/// successors, the dictionaries and their rows lifted beforehand, the GPU's kernels.
pub struct Inputs {
    cable3: Cable3,
    pendulum: Pendulum,
    /// `systems/cable3.toml` and `systems/pendulum.toml`: the built-ins as system files.
    cable3_file: FileSystem,
    pendulum_file: FileSystem,
    /// Pendulum states (the accepted set, prefixes for smaller N).
    pendulum_states: Vec<f64>,
    states: Vec<f64>,
    fx: Vec<f64>,
    integ: Integrator,
    pendulum_integ: Integrator,
    pendulum_rbf: RbfDictionary,
    halton: Halton,
    /// The points kernel in each precision the adapter has (f64 first), with its label.
    points: Vec<(&'static str, PointsKernel)>,
    sampler: Option<SampleKernel>,
    /// The flow kernels of the four flow systems ([`Cases::flow`]) in f32, beside the
    /// backend's (f64 where the adapter has it): the rows `flow_* ... f32 kernel`.
    flow_f32: Vec<FlowKernel>,
    /// Per Gram precision (f64 rows and sums, f32 rows with f64 sums, double-f32) and
    /// layout: its label, the peak it is read against, the RBF and the stored-rows kernels,
    /// and one kernel per dictionary of `lifted`.
    grams: Vec<GramKernels>,
    dictionaries: Vec<RbfDictionary>,
    /// Dictionaries the Gram kernel lifts in the shader, by name: Legendre polynomials of
    /// total degree 3 on cable3's box (`poly`, m = 84) and Legendre 2 with cable3's switch
    /// values at 5 times × degree 1 (`switch`, m = 133) and integrals at 9 times × degree 2
    /// (`switch_integrals`, m = 196).
    lifted: Vec<(&'static str, Dictionary)>,
    /// Per dictionary: its rows lifted beforehand.
    stored: Vec<(Vec<f64>, Vec<f64>)>,
}

/// The Gram kernels of one precision and layout ([`Inputs::grams`]).
struct GramKernels {
    label: &'static str,
    peak: PeakAcc,
    layout: GramLayout,
    rbf: GramKernel,
    stored: GramKernel,
    /// One per dictionary of [`Inputs::lifted`].
    lifted: Vec<GramKernel>,
}

impl GramKernels {
    /// The kernels of every Gram precision the adapter has (f64 rows and sums, f32 rows
    /// with f64 sums, double-f32) in both layouts (the register-tiled kernel, and the
    /// one-output kernel it replaced, for the ratio).
    fn all(g: &Gpu, shader_f64: bool, lifted: &[(&'static str, Dictionary)]) -> Result<Vec<Self>> {
        let mut precisions = vec![Precision::Df64];
        if shader_f64 {
            precisions.splice(0..0, [Precision::F64, Precision::F32]);
        }
        let mut out = Vec::new();
        for p in precisions {
            for layout in [GramLayout::Register, GramLayout::OneOutput] {
                let label = match (p, layout) {
                    (Precision::F64, GramLayout::Register) => "f64",
                    (Precision::F32, GramLayout::Register) => "f32 rows",
                    (Precision::Df64, GramLayout::Register) => "df64",
                    (Precision::F64, GramLayout::OneOutput) => "f64, one output",
                    (Precision::F32, GramLayout::OneOutput) => "f32 rows, one output",
                    (Precision::Df64, GramLayout::OneOutput) => "df64, one output",
                };
                let peak = match p.gram(shader_f64) {
                    GramPrecision::F64 => PeakAcc::F64,
                    GramPrecision::EmulatedF64 => PeakAcc::Df64,
                };
                let lifted = lifted
                    .iter()
                    .map(|(_, dict)| {
                        let kind = dict
                            .shader_lift()
                            .ok_or_else(|| Error::Gpu("a bench lift is a shader lift".into()))?
                            .kind();
                        GramKernel::with_layout(
                            g.context(),
                            p,
                            GramSource::Lift { dim: 6, kind },
                            layout,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                out.push(Self {
                    label,
                    peak,
                    layout,
                    rbf: GramKernel::with_layout(
                        g.context(),
                        p,
                        GramSource::gaussian_rbf(6),
                        layout,
                    )?,
                    stored: GramKernel::with_layout(g.context(), p, GramSource::Stored, layout)?,
                    lifted,
                });
            }
        }
        Ok(out)
    }
}

/// The dictionaries the Gram kernel lifts in the shader ([`Inputs::lifted`]): Legendre 3 on
/// cable3's box, and Legendre 2 with cable3's switch values (5 times × degree 1) and
/// integrals (9 times × degree 2).
fn lifted_dictionaries(cable3: &Cable3) -> Result<Vec<(&'static str, Dictionary)>> {
    // Legendre 2 with cable3's switch observables.
    let switch_union = |form, times, degree| {
        Dictionary::union(vec![
            Dictionary::Polynomial(PolynomialDictionary::new(
                cable3.bounds(),
                PolynomialSpec::legendre(2),
            )?),
            Dictionary::Switch(SwitchDictionary::new(
                cable3,
                SwitchSpec {
                    times,
                    degree,
                    form,
                },
            )?),
        ])
    };
    Ok(vec![
        (
            "poly",
            Dictionary::Polynomial(PolynomialDictionary::new(
                cable3.bounds(),
                PolynomialSpec::legendre(3),
            )?),
        ),
        ("switch", switch_union(SwitchForm::Values, 5, 1)?),
        (
            "switch_integrals",
            switch_union(SwitchForm::Integrals, 9, 2)?,
        ),
    ])
}

impl Inputs {
    /// The inputs of `config`'s cases, with `gpu`'s kernels when there is one.
    pub fn new(config: &BenchConfig, gpu: Option<&Gpu>) -> Result<Self> {
        config.check()?;
        let cable3 = Cable3::new(Cable3Params::default())?;
        let pendulum = Pendulum::new(PendulumParams::default())?;
        let max_n = config.sizes.iter().copied().max().unwrap_or(0);
        // Inputs: the largest accepted cable3 set, prefixes for smaller N.
        let set = sample(&Cpu, &cable3, SampleRequest::Accepted(max_n), 0, &|_| {})?;
        let fx: Vec<f64> = set.states.iter().map(|v| 0.99 * v).collect();
        let integ = Integrator::new(FLOW_SUBSTEPS)?;
        let cable3_file = crate::system::file::shipped("cable3.toml")?;
        let pendulum_file = crate::system::file::shipped("pendulum.toml")?;
        let pendulum_states =
            sample(&Cpu, &pendulum, SampleRequest::Accepted(max_n), 0, &|_| {})?.states;
        let pendulum_integ = Integrator::for_system(&pendulum);
        let pendulum_rbf = RbfDictionary::halton(&pendulum, 100, RbfWidth::default())?;
        let halton = Halton::new(6)?;
        let lifted = lifted_dictionaries(&cable3)?;
        // Kernels built once (their pipelines compile outside the timed runs).
        let shader_f64 = gpu.is_some_and(|g| g.context().summary().shader_f64);
        let reals: &[(Real, &str)] = if shader_f64 {
            &[(Real::F64, "f64"), (Real::F32, "f32")]
        } else {
            &[(Real::F32, "f32")]
        };
        let points = match gpu {
            Some(g) => reals
                .iter()
                .map(|&(real, label)| Ok((label, PointsKernel::with_real(g.context(), 6, real)?)))
                .collect::<Result<Vec<_>>>()?,
            None => Vec::new(),
        };
        let sampler = gpu
            .map(|g| SampleKernel::new(g.context(), &pendulum))
            .transpose()?;
        let flow_f32 = match gpu.filter(|g| g.context().real() == Real::F64) {
            Some(g) => {
                let systems: [&dyn System; 4] = [&cable3, &cable3_file, &pendulum, &pendulum_file];
                systems
                    .iter()
                    .map(|sys| FlowKernel::with_real(g.context(), *sys, integ.method(), Real::F32))
                    .collect::<Result<Vec<_>>>()?
            }
            None => Vec::new(),
        };
        let grams = match gpu.filter(|_| config.measures(Solver::Gram)) {
            Some(g) => GramKernels::all(g, shader_f64, &lifted)?,
            None => Vec::new(),
        };
        let dictionaries = config
            .rbf_counts
            .iter()
            .map(|&c| RbfDictionary::halton(&cable3, c, RbfWidth::default()))
            .collect::<Result<Vec<_>>>()?;
        // Rows lifted beforehand for the stored-rows reductions.
        let stored: Vec<(Vec<f64>, Vec<f64>)> = dictionaries
            .iter()
            .map(|rbf| {
                let n = config
                    .sizes
                    .iter()
                    .copied()
                    .filter(|&n| {
                        config.runs_gram(rbf.dim(), n)
                            && n * 16 * rbf.dim() as u64 <= config.max_stored_bytes
                    })
                    .max()
                    .unwrap_or(0) as usize;
                let m = rbf.dim();
                let (mut z, mut zf) = (vec![0.0; n * m], vec![0.0; n * m]);
                rbf.lift_batch(&set.states[..n * 6], &mut z)?;
                rbf.lift_batch(&fx[..n * 6], &mut zf)?;
                Ok((z, zf))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cable3,
            pendulum,
            cable3_file,
            pendulum_file,
            pendulum_states,
            states: set.states,
            fx,
            integ,
            pendulum_integ,
            pendulum_rbf,
            halton,
            points,
            sampler,
            flow_f32,
            grams,
            dictionaries,
            stored,
            lifted,
        })
    }
}

/// The GPU's Gram rows of one RBF dictionary at `n` rows: every precision and layout of
/// `grams` from the states `(x, f)` (lifted in the shader), and from the rows lifted
/// beforehand when they are given.
fn gpu_gram_cases<'a>(
    g: &'a Gpu,
    grams: &'a [GramKernels],
    rbf: &'a RbfDictionary,
    (x, f): (&'a [f64], &'a [f64]),
    stored_rows: Option<(&'a [f64], &'a [f64])>,
    n: u64,
    out: &mut Vec<Case<'a>>,
) {
    let m = rbf.dim();
    let mf = m as f64;
    let gram_gflop = 4.0 * n as f64 * mf * mf / 1e9;
    for k in grams {
        // The one-output kernel is there for the ratio: up to 1e6 rows.
        if k.layout == GramLayout::OneOutput && n > ONE_OUTPUT_MAX_N {
            continue;
        }
        let device = format!("{} {}", gpu_name(g), k.label);
        let k_rbf = &k.rbf;
        out.push(
            Case::new(
                format!("gram_rbf_m{m}"),
                device.clone(),
                n,
                gram_gflop,
                Unit::Gflops,
                move || k_rbf.sums_rbf(g.context(), rbf, x, f).map(|_| ()),
            )
            .against(k.peak),
        );
        if let Some((zs, zfs)) = stored_rows {
            let k_stored = &k.stored;
            out.push(
                Case::new(
                    format!("gram_stored_m{m}"),
                    device,
                    n,
                    gram_gflop,
                    Unit::Gflops,
                    move || k_stored.sums_stored(g.context(), m, zs, zfs).map(|_| ()),
                )
                .against(k.peak),
            );
        }
    }
}

/// Every case of `config` on the CPU (when `cpu`) and on `gpu` (when given), on `inputs`:
/// the one list `bkde bench` and criterion measure.
///
/// Kernels: Halton points (6-D), sampling (pendulum), the flow map (cable3, 10 substeps),
/// and per RBF width (cable3, 100 and 500 RBFs: m = 106, 506) the reductions of the two
/// solvers — `gram_rbf` (lift + Gram sums, CPU and GPU), `qr_rbf` (lift + streamed QR of
/// `[Z | Z']`), the same on rows lifted beforehand (`gram_stored`, `qr_stored`), and the
/// solve from the factor (`solve_qr`, `solve_gram`); the Gram sums of Legendre polynomials
/// and of Legendre 2 with cable3's switch observables (the values 5 × 1 and the integrals
/// 9 × 2), lifted on the CPU and in the shader (`gram_poly_m84`, `gram_switch_m133`,
/// `gram_switch_integrals_m196`). FLOPs: the Gram `4 N m²` (R and Q),
/// the QR `8 N m²` (a QR of `N x 2m`, `2 N (2m)²`). With `config.train`, one training
/// epoch of the Table I and Table II shapes on the native CPU trainer (`train_epoch_*`),
/// and with a hardware GPU on burn's wgpu backend (also at 4x the mini-batch).
pub fn cases<'a>(
    config: &'a BenchConfig,
    inputs: &'a Inputs,
    cpu: bool,
    gpu: Option<&'a Gpu>,
) -> Result<Vec<Case<'a>>> {
    let mut backends: Vec<(String, &'a dyn Compute)> = Vec::new();
    if cpu {
        backends.push(("cpu".into(), &Cpu));
    }
    if let Some(g) = gpu {
        backends.push((gpu_name(g), g));
    }
    let c = Cases {
        config,
        inputs,
        cpu,
        gpu,
        backends,
    };
    let mut out: Vec<Case> = Vec::new();
    if let Some(g) = gpu {
        c.peaks(g, &mut out)?;
    }
    for (i, &n) in config.sizes.iter().enumerate() {
        c.points(n, &mut out);
        c.sampling(n, &mut out);
        c.flow(n, &mut out);
        c.stream(n, &mut out);
        c.reductions(n, i == 0, &mut out)?;
        c.lifted_grams(n, &mut out);
    }
    if cpu && config.train {
        c.training(&mut out)?;
        c.mpc(&mut out)?;
    }
    c.gpu_training(&mut out)?;
    out.retain(|j| config.selects(&j.kernel));
    if out.is_empty() {
        return Err(Error::invalid(
            "bench --only",
            format!("{:?}", config.only),
            "a part of a kernel name (halton, sample, flow, gram, qr, fma_peak, train, ...)",
        ));
    }
    Ok(out)
}

/// A GPU's name in the bench table.
fn gpu_name(g: &Gpu) -> String {
    format!("gpu ({})", g.context().summary().name)
}

/// What every family of cases needs: the configuration, the inputs, the devices.
struct Cases<'a> {
    config: &'a BenchConfig,
    inputs: &'a Inputs,
    cpu: bool,
    gpu: Option<&'a Gpu>,
    /// The CPU and the GPU as [`Compute`] devices, with their names.
    backends: Vec<(String, &'a dyn Compute)>,
}

impl<'a> Cases<'a> {
    /// The adapter's multiply-add peak through each accumulator, once: the Gram rows'
    /// GFLOP/s are read against it (f64 or emulated f64, as the row's device says).
    fn peaks(&self, g: &'a Gpu, out: &mut Vec<Case<'a>>) -> Result<()> {
        let ctx = g.context();
        let invocations: u64 = if ctx.summary().software {
            1 << 16
        } else {
            1 << 20
        };
        let mut accs = vec![PeakAcc::F32, PeakAcc::Df64];
        if ctx.summary().shader_f64 {
            accs.insert(1, PeakAcc::F64);
        }
        for acc in accs {
            let k = PeakKernel::new(ctx, acc)?;
            out.push(
                Case::new(
                    format!("fma_peak_{}", acc.key()),
                    gpu_name(g),
                    invocations,
                    PeakKernel::flops(invocations) / 1e9,
                    Unit::Gflops,
                    move || k.run(ctx, invocations),
                )
                .peak_of(acc),
            );
        }
        Ok(())
    }

    /// Halton points, 6-D: the CPU's, and the GPU's walks and every point from scratch.
    fn points(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            cable3,
            halton,
            points,
            ..
        } = self.inputs;
        let (cpu, gpu, nu) = (self.cpu, self.gpu, n as usize);
        if cpu {
            let mut buf = vec![0.0; nu * 6];
            out.push(Case::new(
                "halton_6d",
                "cpu",
                n,
                n as f64,
                Unit::Points,
                move || halton.fill(0, &mut buf),
            ));
        }
        let Some(g) = gpu else {
            return;
        };
        let bounds = cable3.bounds();
        // Per precision, the walks (what the sampler uses) and every point from scratch for
        // the ratio (in f64 the walk is the direct radical inverse of each index).
        for (real, k) in points {
            for (method, label) in [(PointsMethod::Walk, ""), (PointsMethod::Direct, " direct")] {
                out.push(Case::new(
                    "halton_6d",
                    format!("{} {real}{label}", gpu_name(g)),
                    n,
                    n as f64,
                    Unit::Points,
                    move || {
                        k.run_with(g.context(), bounds, 0, n, false, method)
                            .map(|_| ())
                    },
                ));
            }
        }
    }

    /// Sampling (Halton + energy filter + compaction, pendulum raw indices) on every
    /// device, and the GPU's sampling kernel alone.
    fn sampling(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            pendulum, sampler, ..
        } = self.inputs;
        let gpu = self.gpu;
        for (name, c) in &self.backends {
            let c = *c;
            out.push(Case::new(
                "sample_pendulum",
                name,
                n,
                n as f64,
                Unit::Points,
                move || c.sample_block(pendulum, 0, n).map(|_| ()),
            ));
        }
        // The sampling kernel alone: Halton walks, energy filter and compaction, the kept
        // offsets and flags read back, without `sample_block`'s host part (the undecided
        // points decided and every accepted state computed in f64 on the host).
        if let (Some(g), Some(k)) = (gpu, sampler) {
            out.push(Case::new(
                "sample_kernel_pendulum",
                gpu_name(g),
                n,
                n as f64,
                Unit::Points,
                move || {
                    let mut at = 0;
                    while at < n {
                        let c = (n - at).min(SAMPLE_KERNEL_BLOCK);
                        k.candidates(g.context(), pendulum, at, c, false)?;
                        at += c;
                    }
                    Ok(())
                },
            ));
        }
    }

    /// The flow map, 10 substeps, switch location on, work in RK4 substeps: cable3 and the
    /// pendulum, each as the built-in and as its system file (`*_file_*`: the compiled
    /// bytecode on the CPU, the generated kernel on the GPU), side by side.
    fn flow(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            cable3,
            pendulum,
            cable3_file,
            pendulum_file,
            states,
            pendulum_states,
            integ,
            flow_f32,
            ..
        } = self.inputs;
        let nu = n as usize;
        let systems: [(&'static str, &'a dyn System, &'a [f64]); 4] = [
            ("flow_cable3_10_substeps", cable3, &states[..nu * 6]),
            (
                "flow_cable3_file_10_substeps",
                cable3_file,
                &states[..nu * 6],
            ),
            (
                "flow_pendulum_10_substeps",
                pendulum,
                &pendulum_states[..nu * 2],
            ),
            (
                "flow_pendulum_file_10_substeps",
                pendulum_file,
                &pendulum_states[..nu * 2],
            ),
        ];
        let work = (nu * FLOW_SUBSTEPS) as f64;
        for (i, (kernel, sys, x)) in systems.into_iter().enumerate() {
            for (name, c) in &self.backends {
                let c = *c;
                out.push(Case::new(
                    kernel,
                    name,
                    n,
                    work,
                    Unit::Substeps,
                    move || c.flow_map(sys, integ, x).map(|_| ()),
                ));
            }
            // The same flow in f32 kernels beside the backend's f64 ones.
            if let (Some(g), Some(k)) = (self.gpu, flow_f32.get(i)) {
                out.push(Case::new(
                    kernel,
                    format!("{} f32 kernel", gpu_name(g)),
                    n,
                    work,
                    Unit::Substeps,
                    move || k.run(g.context(), sys, integ, x, None, 1).map(|_| ()),
                ));
            }
        }
    }

    /// The whole streamed QMC Gram of `bkde edmd` / a KDE fit: Halton blocks of
    /// `sampling::BLOCK` indices sampled, stepped and reduced one after the other
    /// (pendulum, 100 RBFs: m = 102), work in raw Halton indices. Each block costs the
    /// sampler's, the flow map's and the reduction's transfers and waits, which this row
    /// shows against the kernels' own rows. The CPU up to 1e6.
    fn stream(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            pendulum,
            pendulum_integ,
            pendulum_rbf,
            ..
        } = self.inputs;
        let config = self.config;
        if config.measures(Solver::Gram) {
            for (name, c) in &self.backends {
                if name == "cpu" && n > ONE_OUTPUT_MAX_N {
                    continue;
                }
                let (c, integ, rbf) = (*c, pendulum_integ, pendulum_rbf);
                out.push(Case::new(
                    format!("qmc_gram_pendulum_m{}", rbf.dim()),
                    name,
                    n,
                    n as f64,
                    Unit::Indices,
                    move || {
                        stream::qmc_gram(c, pendulum, integ, rbf, SampleRequest::Raw(n), 0, &|_| {})
                            .map(|_| ())
                    },
                ));
            }
        }
    }

    /// The Gram sums of each dictionary of `lifted` (Legendre 3, m = 84; Legendre 2 with
    /// cable3's switch values, m = 133, and integrals, m = 196), lifted on the CPU and in
    /// the shader
    /// (`z_poly.wgsl`, `z_switch.wgsl`).
    fn lifted_grams(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            states,
            fx,
            grams,
            lifted,
            ..
        } = self.inputs;
        let (config, nu) = (self.config, n as usize);
        if !config.measures(Solver::Gram) {
            return;
        }
        for (i, (label, dict)) in lifted.iter().enumerate() {
            let m = dict.dim() as f64;
            let gflop = 4.0 * n as f64 * m * m / 1e9;
            let name = format!("gram_{label}_m{}", dict.dim());
            let (x, f) = (&states[..nu * 6], &fx[..nu * 6]);
            if self.cpu {
                out.push(Case::new(
                    name.clone(),
                    "cpu",
                    n,
                    gflop,
                    Unit::Gflops,
                    move || cpu::gram(dict, x, f).map(|_| ()),
                ));
            }
            let (Some(g), Some(lift)) = (self.gpu, dict.shader_lift()) else {
                continue;
            };
            for k in grams {
                if k.layout == GramLayout::OneOutput && n > ONE_OUTPUT_MAX_N {
                    continue;
                }
                let device = format!("{} {}", gpu_name(g), k.label);
                let (lift, kernel) = (lift.clone(), &k.lifted[i]);
                out.push(
                    Case::new(name.clone(), device, n, gflop, Unit::Gflops, move || {
                        kernel.sums_lift(g.context(), &lift, x, f).map(|_| ())
                    })
                    .against(k.peak),
                );
            }
        }
    }

    /// The two solvers' reductions per RBF width: the Gram sums (CPU, every GPU precision
    /// and layout), the streamed QR, each from the states (lifted inside) and from rows
    /// lifted beforehand; and, at the first size, the solve from the factor.
    fn reductions(&self, n: u64, first: bool, out: &mut Vec<Case<'a>>) -> Result<()> {
        let Inputs {
            states,
            fx,
            grams,
            dictionaries,
            stored,
            ..
        } = self.inputs;
        let (config, cpu, gpu, nu) = (self.config, self.cpu, self.gpu, n as usize);
        let x = &states[..nu * 6];
        let f = &fx[..nu * 6];
        for (rbf, rows) in dictionaries.iter().zip(stored) {
            let m = rbf.dim();
            if !config.runs_gram(m, n) {
                continue;
            }
            let mf = m as f64;
            let gram_gflop = 4.0 * n as f64 * mf * mf / 1e9;
            let qr_gflop = 8.0 * n as f64 * mf * mf / 1e9;
            let fits_stored = nu * m <= rows.0.len();
            let (z, zf) = (
                &rows.0[..nu.min(rows.0.len() / m) * m],
                &rows.1[..nu.min(rows.1.len() / m) * m],
            );
            if config.measures(Solver::Gram) {
                if cpu {
                    out.push(Case::new(
                        format!("gram_rbf_m{m}"),
                        "cpu",
                        n,
                        gram_gflop,
                        Unit::Gflops,
                        move || cpu::gram(rbf, x, f).map(|_| ()),
                    ));
                    if fits_stored {
                        out.push(Case::new(
                            format!("gram_stored_m{m}"),
                            "cpu",
                            n,
                            gram_gflop,
                            Unit::Gflops,
                            move || cpu::gram_lifted(m, z, zf).map(|_| ()),
                        ));
                    }
                }
                if let Some(g) = gpu {
                    let stored_rows = fits_stored.then(|| (&rows.0[..nu * m], &rows.1[..nu * m]));
                    gpu_gram_cases(g, grams, rbf, (x, f), stored_rows, n, out);
                }
            }
            if config.measures(Solver::Qr) && cpu {
                out.push(Case::new(
                    format!("qr_rbf_m{m}"),
                    "cpu",
                    n,
                    qr_gflop,
                    Unit::Gflops,
                    move || {
                        let mut r = Box::new(QrReduction::new(rbf, default_block(m))?);
                        r.push(x, f)?;
                        r.finish().map(|_| ())
                    },
                ));
                if fits_stored {
                    out.push(Case::new(
                        format!("qr_stored_m{m}"),
                        "cpu",
                        n,
                        qr_gflop,
                        Unit::Gflops,
                        move || {
                            let mut r = QrReducer::new(m, 6, default_block(m))?;
                            r.push(z, zf)?;
                            r.finish().map(|_| ())
                        },
                    ));
                }
            }
            // The solve from a factor costs the same whatever N: once, at the first size.
            if first && cpu {
                let factor = crate::backend::reduce(&Cpu, rbf, Solver::Qr, x, f)?;
                for &solver in &config.solvers {
                    let factor = factor.clone();
                    out.push(Case::new(
                        format!("solve_{solver}_m{m}"),
                        "cpu",
                        n,
                        1.0,
                        Unit::Solves,
                        move || {
                            let opts = KdeOptions::new(solver);
                            Decomposition::new(&factor, solver)?
                                .solve(opts.cutoff(factor.n_samples(), factor.dim()))
                                .map(|_| ())
                        },
                    ));
                }
            }
        }
        Ok(())
    }

    /// One training epoch of the paper's shapes on the native CPU trainer, and one
    /// evaluation of the variable-projection objective with its gradient.
    fn training(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        for fixtures::Shape {
            name,
            d,
            hidden,
            n,
            batch,
        } in fixtures::table_shapes()
        {
            let mut epoch = fixtures::BenchEpoch::new(d, hidden, n, batch)?;
            out.push(Case::new(
                format!("train_epoch_{name}"),
                "cpu (native trainer)",
                n as u64,
                n as f64,
                Unit::Samples,
                move || epoch.run(),
            ));
            let eval = fixtures::BenchEval::new(d, hidden, n)?;
            out.push(Case::new(
                format!("varpro_eval_{name}"),
                "cpu (f64 host encoder, exact QR)",
                n as u64,
                n as f64,
                Unit::Samples,
                move || eval.run(),
            ));
        }
        Ok(())
    }

    /// The MPC step of `bkde control` at the pendulum's shape (m = 102, p = 1) and the
    /// cable3 Table II shape (m = 506, p = 3), horizon 20: a linear model's one QP, and a
    /// bilinear model's SQP.
    fn mpc(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        for (name, m, d, p) in [("pendulum", 102, 2, 1), ("cable3", 506, 6, 3)] {
            let step = fixtures::BenchMpc::new(m, d, p, 20)?;
            out.push(Case::new(
                format!("mpc_step_{name}_h20"),
                "cpu (condensed QP, clarabel)",
                m as u64,
                1.0,
                Unit::Steps,
                move || step.run(),
            ));
            use crate::control::{mpc::Prediction, ModelClass};
            for (prefix, prediction) in [
                ("nmpc", Prediction::Reencoded),
                ("nmpc_lifted", Prediction::Lifted),
            ] {
                let step =
                    fixtures::BenchMpc::of_class(m, d, p, 20, ModelClass::Bilinear, prediction)?;
                out.push(Case::new(
                    format!("{prefix}_step_{name}_h20"),
                    format!(
                        "cpu (bilinear model, {prediction} prediction, SQP: at most 3 clarabel \
                         QPs, cold start)"
                    ),
                    m as u64,
                    1.0,
                    Unit::Steps,
                    move || step.run(),
                ));
            }
        }
        Ok(())
    }

    /// burn's training epoch on the GPU (the trainer's own loop): at the paper's mini-batch
    /// and at 4x it, so that per-batch costs (launches, synchronisation) show apart from the
    /// arithmetic. Skipped on a software adapter unless asked for by name (`--only
    /// train_epoch`): on lavapipe an epoch takes 8-22 s.
    fn gpu_training(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        let (config, gpu) = (self.config, self.gpu);
        if let Some(g) = gpu.filter(|g| {
            config.train
                && config.selects("train_epoch")
                && (!g.context().summary().software
                    || config.only.iter().any(|o| o.starts_with("train_epoch")))
        }) {
            let burn = crate::encoder::burn_device(Some(g.context()))?;
            for fixtures::Shape {
                name,
                d,
                hidden,
                n,
                batch,
            } in fixtures::table_shapes()
            {
                for (suffix, b) in [("", batch), ("_batch4x", 4 * batch)] {
                    let mut epoch = fixtures::BenchBurnEpoch::new(d, hidden, n, b, &burn.device)?;
                    out.push(Case::new(
                        format!("train_epoch_{name}{suffix}"),
                        format!("{} (burn wgpu, batch {b})", gpu_name(g)),
                        n as u64,
                        n as f64,
                        Unit::Samples,
                        move || epoch.run().map(|_| ()),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Runs every case ([`cases`]) on the CPU (when `cpu`) and on `gpu` (when given): the
/// median of repeated runs after a warm-up, each GPU Gram row also as a fraction of the
/// adapter's FMA peak through its accumulator when that was measured in the same run.
pub fn run(
    config: &BenchConfig,
    cpu: bool,
    gpu: Option<&Gpu>,
    progress: &dyn Progress,
) -> Result<BenchReport> {
    if !cpu && gpu.is_none() {
        return Err(Error::invalid(
            "bench devices",
            "none",
            "the CPU, a GPU or both",
        ));
    }
    let inputs = Inputs::new(config, gpu)?;
    let jobs = cases(config, &inputs, cpu, gpu)?;
    progress.begin("benchmarks", Some(jobs.len() as u64));
    let mut rows = Vec::with_capacity(jobs.len());
    let mut peaks: Vec<(PeakAcc, f64)> = Vec::new();
    for (k, mut job) in jobs.into_iter().enumerate() {
        let (seconds, repeats) = measure(config.min_seconds, &mut job.run)?;
        log::info!(
            "{} {} N={}: {seconds:.4} s, {:.3e} {}",
            job.kernel,
            job.device,
            job.n,
            job.work / seconds,
            job.unit
        );
        let throughput = job.work / seconds;
        let of_peak = job
            .against
            .and_then(|acc| peaks.iter().find(|(a, _)| *a == acc))
            .map(|(_, peak)| throughput / peak);
        if let Some(acc) = job.peak_of {
            peaks.push((acc, throughput));
        }
        rows.push(BenchRow {
            kernel: job.kernel,
            device: job.device,
            n: job.n,
            seconds,
            throughput,
            unit: job.unit,
            repeats,
            of_peak,
        });
        progress.advance(k as u64 + 1);
    }
    progress.finish();
    Ok(BenchReport {
        cpu: cpu_name(),
        cpu_threads: rayon::current_num_threads(),
        adapter: gpu.map(|g| g.context().summary().clone()),
        config: config.clone(),
        results: rows,
    })
}

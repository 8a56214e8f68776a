//! `bkde bench`: throughput of the heavy kernels across sample counts, CPU and GPU side by
//! side, in the units of docs/benchmarks.md. The criterion benches (`benches/`) measure
//! the same kernels with statistics; this is the one-command version for a user's card.

mod case;
mod cases;
pub mod fixtures;
mod inputs;
mod report;

pub use case::{Case, Unit};
pub use cases::cases;
pub use inputs::Inputs;
pub use report::{cpu_name, BenchReport, BenchRow};

use std::time::Instant;

use serde::Serialize;

use crate::backend::gpu::{Gpu, PeakAcc};
use crate::error::{Error, Result};
use crate::kde::Solver;
use crate::util::progress::Progress;

/// Substeps per dt in the flow benchmark (the numpy anchor uses 10).
pub const FLOW_SUBSTEPS: usize = 10;

/// Indices per call of the sampling kernel in `sample_kernel_pendulum` (its largest block).
pub(crate) const SAMPLE_KERNEL_BLOCK: u64 = 1 << 24;

/// Largest N at which the one-output Gram kernel is measured beside the register-tiled one.
pub(crate) const ONE_OUTPUT_MAX_N: u64 = 1_000_000;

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

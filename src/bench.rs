//! `bkde bench`: throughput of the heavy kernels across sample counts, CPU and GPU side by
//! side, in the units the README's tables use. The criterion benches (`benches/`) measure
//! the same kernels with statistics; this is the one-command version for a user's card.

use std::time::Instant;

use serde::Serialize;

use crate::compute::{Compute, Cpu};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, GramKernel, GramPrecision, GramSource, PointsKernel};
use crate::integrate::Integrator;
use crate::kde::gram_cpu;
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::progress::Progress;
use crate::qmc::Halton;
use crate::sampling::{sample, SampleRequest};
use crate::system::{Cable3, Cable3Params, Pendulum, PendulumParams, System};

/// Substeps per dt in the flow benchmark (the numpy anchor uses 10).
pub const FLOW_SUBSTEPS: usize = 10;

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct BenchConfig {
    /// Sample counts N.
    pub sizes: Vec<u64>,
    /// Each measurement repeats until it has run this long (at least once, at most 20 times).
    pub min_seconds: f64,
    /// RBF counts of the Gram benchmarks (columns = count + 6).
    pub rbf_counts: Vec<usize>,
    /// Largest N for Gram benchmarks with more than 200 columns (their cost grows as m^2).
    pub max_n_wide_gram: u64,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            sizes: vec![1_000, 10_000, 100_000, 1_000_000],
            min_seconds: 0.5,
            rbf_counts: vec![100, 500],
            max_n_wide_gram: 100_000,
        }
    }
}

impl BenchConfig {
    /// Whether the Gram with `columns` runs at `n` (wide ones stop at `max_n_wide_gram`).
    fn runs_gram(&self, columns: usize, n: u64) -> bool {
        columns <= 200 || n <= self.max_n_wide_gram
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
    pub unit: &'static str,
    pub repeats: usize,
}

/// Machine and adapter the numbers came from.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub cpu: String,
    pub cpu_threads: usize,
    pub adapter: Option<crate::gpu::AdapterSummary>,
    pub config: BenchConfig,
    pub results: Vec<BenchRow>,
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

struct Bench<'a> {
    config: &'a BenchConfig,
    rows: Vec<BenchRow>,
    progress: &'a dyn Progress,
    done: u64,
}

impl Bench<'_> {
    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        kernel: &str,
        device: &str,
        n: u64,
        work: f64,
        unit: &'static str,
        f: impl FnMut() -> Result<()>,
    ) -> Result<()> {
        let (seconds, repeats) = measure(self.config.min_seconds, f)?;
        log::info!(
            "{kernel} {device} N={n}: {seconds:.4} s, {:.3e} {unit}",
            work / seconds
        );
        self.rows.push(BenchRow {
            kernel: kernel.into(),
            device: device.into(),
            n,
            seconds,
            throughput: work / seconds,
            unit,
            repeats,
        });
        self.done += 1;
        self.progress.advance(self.done);
        Ok(())
    }
}

/// Runs every benchmark on the CPU (when `cpu`) and on `gpu` (when given).
pub fn run(
    config: &BenchConfig,
    cpu: bool,
    gpu: Option<&Gpu>,
    progress: &dyn Progress,
) -> Result<BenchReport> {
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
    if !cpu && gpu.is_none() {
        return Err(Error::invalid(
            "bench devices",
            "none",
            "the CPU, a GPU or both",
        ));
    }
    let cable3 = Cable3::new(Cable3Params::default())?;
    let pendulum = Pendulum::new(PendulumParams::default())?;
    let max_n = config.sizes.iter().copied().max().unwrap_or(0);
    // Measurements to come: three kernels per device, the Gram once per GPU precision.
    let devices = cpu as u64 + gpu.is_some() as u64;
    let gram_devices = devices + gpu.map_or(0, |g| g.context().summary().gram_f64 as u64);
    let total: u64 = config
        .sizes
        .iter()
        .map(|&n| {
            let grams = config
                .rbf_counts
                .iter()
                .filter(|&&c| config.runs_gram(c + cable3.dim(), n))
                .count() as u64;
            3 * devices + grams * gram_devices
        })
        .sum();
    progress.begin("benchmarks", Some(total));
    let mut b = Bench {
        config,
        rows: Vec::new(),
        progress,
        done: 0,
    };
    // Inputs: the largest accepted cable3 set, prefixes for smaller N.
    let set = sample(&Cpu, &cable3, SampleRequest::Accepted(max_n), 0, &|_| {})?;
    let fx: Vec<f64> = set.states.iter().map(|v| 0.99 * v).collect();
    let integ = Integrator::new(FLOW_SUBSTEPS)?;
    let halton = Halton::new(6)?;
    // Kernels built once (their pipelines compile outside the timed runs).
    let points = gpu.map(|g| PointsKernel::new(g.context(), 6)).transpose()?;
    let mut grams = Vec::new();
    if let Some(g) = gpu {
        let mut precisions = vec![GramPrecision::EmulatedF64];
        if g.context().summary().gram_f64 {
            precisions.insert(0, GramPrecision::F64);
        }
        for p in precisions {
            grams.push((
                p,
                GramKernel::new(g.context(), p, GramSource::Rbf { dim: 6 })?,
            ));
        }
    }
    let gpu_name = |g: &Gpu| format!("gpu ({})", g.context().summary().name);
    for &n in &config.sizes {
        let x = &set.states[..n as usize * 6];
        let f = &fx[..n as usize * 6];
        // Halton points, 6-D.
        if cpu {
            let mut out = vec![0.0; n as usize * 6];
            b.record("halton_6d", "cpu", n, n as f64, "points/s", || {
                halton.fill(0, &mut out)
            })?;
        }
        if let (Some(g), Some(k)) = (gpu, &points) {
            b.record("halton_6d", &gpu_name(g), n, n as f64, "points/s", || {
                k.run(g.context(), cable3.bounds(), 0, n, false).map(|_| ())
            })?;
        }
        // Sampling: Halton + energy filter + compaction, pendulum raw indices.
        let mut backends: Vec<(String, &dyn Compute)> = Vec::new();
        if cpu {
            backends.push(("cpu".into(), &Cpu));
        }
        if let Some(g) = gpu {
            backends.push((gpu_name(g), g));
        }
        for (name, c) in &backends {
            b.record("sample_pendulum", name, n, n as f64, "points/s", || {
                c.sample_block(&pendulum, 0, n).map(|_| ())
            })?;
        }
        // Flow map: cable3, 10 substeps, switch location on; work in RK4 substeps.
        for (name, c) in &backends {
            b.record(
                "flow_cable3_10_substeps",
                name,
                n,
                (n as usize * FLOW_SUBSTEPS) as f64,
                "RK4 substeps/s",
                || c.flow_map(&cable3, &integ, x).map(|_| ()),
            )?;
        }
        // Gram R and Q with the RBF dictionary lifted in the kernel (f32 rows for the GPU).
        let (x32, f32s): (Vec<f32>, Vec<f32>) = match gpu {
            Some(_) => (
                x.iter().map(|&v| v as f32).collect(),
                f.iter().map(|&v| v as f32).collect(),
            ),
            None => Default::default(),
        };
        for &count in &config.rbf_counts {
            let rbf = RbfDictionary::halton(&cable3, count, RbfWidth::default())?;
            if !config.runs_gram(rbf.dim(), n) {
                continue;
            }
            let m = rbf.dim() as f64;
            let kernel = format!("gram_rbf_m{}", rbf.dim());
            // Two m x m products per sample (R and Q), 2 flops per multiply-add.
            let flops = 4.0 * n as f64 * m * m;
            if cpu {
                b.record(&kernel, "cpu", n, flops / 1e9, "GFLOP/s", || {
                    gram_cpu(&rbf, x, f).map(|_| ())
                })?;
            }
            if let Some(g) = gpu {
                for &(p, ref k) in &grams {
                    let label = format!(
                        "{} {}",
                        gpu_name(g),
                        if p == GramPrecision::F64 {
                            "f64"
                        } else {
                            "emulated f64"
                        }
                    );
                    b.record(&kernel, &label, n, flops / 1e9, "GFLOP/s", || {
                        k.sums_rbf(g.context(), &rbf, &x32, &f32s).map(|_| ())
                    })?;
                }
            }
        }
    }
    progress.finish();
    Ok(BenchReport {
        cpu: cpu_name(),
        cpu_threads: rayon::current_num_threads(),
        adapter: gpu.map(|g| g.context().summary().clone()),
        config: config.clone(),
        results: b.rows,
    })
}

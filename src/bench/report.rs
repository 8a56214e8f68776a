//! What a bench run measured: its rows and the machine they came from, printed as the table
//! `bkde bench` shows.

use super::{BenchConfig, Unit};
use serde::Serialize;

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

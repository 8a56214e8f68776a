//! One benchmark case and the unit of its throughput.

use crate::backend::gpu::PeakAcc;
use crate::error::Result;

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
        /// Merges of two shards' factors per second (a sharded run's tree).
        Merges = "merges/s",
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
    pub(super) fn new(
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
    pub(super) fn against(mut self, acc: PeakAcc) -> Self {
        self.against = Some(acc);
        self
    }

    /// The peak of `acc`.
    pub(super) fn peak_of(mut self, acc: PeakAcc) -> Self {
        self.peak_of = Some(acc);
        self
    }
}

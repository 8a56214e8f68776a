//! One module per command: its arguments and its `exec`.

pub mod adapters;
pub mod bench;
pub mod control;
pub mod edmd;
pub mod fit_inputs;
pub mod merge;
pub mod predict;
pub mod qmc_study;
pub mod run;
pub mod sample;
pub mod simulate;

use std::path::Path;

use anyhow::Result;

use crate::progress::Bars;
use bkde::util::progress::Progress;

/// Streams trajectories to a CSV file with a progress bar over its rows.
pub fn stream_rows<S: bkde::integrate::trajectory::Stepper>(
    path: &Path,
    names: &[&str],
    stepper: &S,
    x0: &[f64],
    steps: usize,
    phase: &str,
) -> Result<u64> {
    let n = (x0.len() / names.len().max(1)) as u64;
    let bars = Bars::new();
    bars.begin(phase, Some(n.saturating_mul(steps as u64 + 1)));
    let rows = bkde::report::csv::stream_trajectories_csv(path, names, stepper, x0, steps, &|r| {
        bars.advance(r)
    });
    bars.finish();
    Ok(rows?)
}

/// The run's warnings on stderr (they are in metrics.json too).
pub fn print_warnings(warnings: &[String]) {
    for w in warnings {
        eprintln!("warning: {w}");
    }
}

//! `bkde bench`: throughput of the heavy kernels across sample counts, CPU and GPU side by
//! side.

use std::path::PathBuf;

use anyhow::Result;

use crate::args::{choice, parse_count, DeviceArgs};
use crate::progress::Bars;
use bkde::kde::Solver;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    device: DeviceArgs,
    /// Measure the CPU too when a GPU is used (default: yes; --no-cpu to skip).
    #[arg(long)]
    no_cpu: bool,
    /// Sample counts, comma-separated, scientific notation allowed (default 1e3,1e4,1e5,1e6,
    /// and 1e7 on a hardware GPU).
    #[arg(long, value_delimiter = ',', value_parser = parse_count)]
    sizes: Option<Vec<u64>>,
    /// Minimum seconds each measurement repeats for.
    #[arg(long, default_value_t = 0.5)]
    min_seconds: f64,
    /// Measure only this solver's reduction (default: both, QR and Gram).
    #[arg(long, value_parser = choice::<Solver>())]
    solver: Option<Solver>,
    /// Skip the training-epoch rows (Table I and Table II shapes, native CPU trainer).
    #[arg(long)]
    no_train: bool,
    /// Largest N for the reductions with 506 columns (their cost grows as m^2).
    #[arg(long, value_parser = parse_count, default_value = "1e5")]
    max_n_wide: u64,
    /// Measure only the kernels whose name contains one of these, comma-separated
    /// (e.g. `halton,sample`).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Write the table as JSON here.
    #[arg(long)]
    output: Option<PathBuf>,
}

pub fn exec(a: Args) -> Result<()> {
    let dev = a.device.select()?;
    let gpu = dev
        .gpu
        .as_ref()
        .map(|ctx| bkde::backend::gpu::Gpu::new(ctx.clone()));
    let mut config = bkde::bench::BenchConfig {
        min_seconds: a.min_seconds,
        ..Default::default()
    };
    if let Some(solver) = a.solver {
        config.solvers = vec![solver];
    }
    config.max_n_wide = a.max_n_wide;
    config.train = !a.no_train;
    config.only = a.only;
    match a.sizes {
        Some(sizes) => config.sizes = sizes,
        // A hardware GPU is what N = 1e7 is for.
        None if gpu
            .as_ref()
            .is_some_and(|g| !g.context().summary().software) =>
        {
            config.sizes.push(10_000_000)
        }
        None => {}
    }
    // The output is checked before the benchmark, not after minutes of it.
    if let Some(path) = &a.output {
        bkde::report::check_command_output(path)?;
    }
    let report = bkde::bench::run(
        &config,
        gpu.is_none() || !a.no_cpu,
        gpu.as_ref(),
        &Bars::new(),
    )?;
    println!("{report}");
    if let Some(path) = &a.output {
        bkde::report::write_json(path, &report)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

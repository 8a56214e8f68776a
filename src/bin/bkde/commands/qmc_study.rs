//! `bkde qmc-study`: the error against N of every sampler, on box integrals with exact
//! values, means over energy regions and the Koopman matrix itself; the fitted rates.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{choice, parse_count, DeviceArgs};
use crate::progress::Bars;
use bkde::experiment::qmc_study::{self, StudyConfig};
use bkde::experiment::Env;
use bkde::report::qmc_study::{write_study, StudySummary};
use bkde::report::OutputDir;
use bkde::sampling::SamplerKind;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    device: DeviceArgs,
    /// The largest N (points, or raw indices of a region): N = 2^8, 2^10, ... up to it.
    #[arg(long, value_parser = parse_count, default_value = "262144")]
    max_n: u64,
    /// Replicates of each randomised sampler at each N.
    #[arg(long, default_value_t = 8)]
    replicates: usize,
    /// The samplers compared (comma-separated).
    #[arg(long, value_delimiter = ',', value_parser = choice::<SamplerKind>(),
          default_value = "random,halton,scrambled-halton,sobol")]
    samplers: Vec<SamplerKind>,
    /// Leave out the study of A itself (EDMD fits on the pendulum, the slowest part).
    #[arg(long)]
    no_fit: bool,
    /// Directory to write (metrics.json, study.csv, study.png).
    #[arg(long)]
    output_dir: PathBuf,
    /// Replace the output directory even when another command wrote it.
    #[arg(long)]
    replace: bool,
}

pub fn exec(a: Args) -> Result<()> {
    let mut config = StudyConfig::default();
    config.max_n = a.max_n;
    config.replicates = a.replicates;
    config.samplers = a.samplers;
    config.fit = !a.no_fit;
    config.check()?;
    let out = OutputDir::create_replacing(&a.output_dir, "qmc-study", a.replace)?;
    let dev = a.device.select()?;
    let bars = Bars::new();
    let t = Instant::now();
    let study = qmc_study::run(
        &config,
        &Env::new(dev.compute.as_ref()).with_progress(&bars),
    )?;
    let committed = write_study(&study, out)?;
    println!("{}", StudySummary(&study));
    println!(
        "wrote {} in {:.1} s",
        committed.path.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

//! `bkde sample`: QMC samples (Halton, or another sampler) of a system's energy region, as
//! CSV.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::args::{CountArgs, DeviceArgs, SamplerArgs, SystemArgs};
use crate::progress::Bars;
use bkde::report::csv::write_states_csv;
use bkde::sampling::{sample_with, SampleRequest};
use bkde::util::progress::Progress;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    #[command(flatten)]
    sampler: SamplerArgs,
    /// First index (index 0 of the Halton sequence is the corner of the box).
    #[arg(long, default_value_t = 0)]
    start: u64,
    /// Output CSV (header = state names).
    #[arg(long, short)]
    output: PathBuf,
}

pub fn exec(a: Args) -> Result<()> {
    let sys = a.system.system.build(a.system.options())?;
    let request = a
        .count
        .request()
        .context("give the number of points with --raw N or --accepted N")?;
    bkde::report::check_command_output(&a.output)?;
    let dev = a.device.select()?;
    let bars = Bars::new();
    let total = match request {
        SampleRequest::Raw(n) => Some(n),
        SampleRequest::Accepted(_) => None,
    };
    bars.begin("sampling", total);
    let sampler = a.sampler.sampler();
    let set = sample_with(
        dev.compute.as_ref(),
        sys.as_ref(),
        &sampler,
        request,
        a.start,
        &|d| bars.advance(d),
    )?;
    bars.finish();
    write_states_csv(&a.output, sys.state_names(), &set.states)?;
    println!(
        "{} samples accepted of {} raw {} points (indices {}..{}, {:.2} %) -> {}",
        set.len(),
        set.raw_count,
        sampler,
        set.start,
        set.start + set.raw_count,
        100.0 * set.acceptance(),
        a.output.display()
    );
    println!("device: {}", dev.compute.name());
    Ok(())
}

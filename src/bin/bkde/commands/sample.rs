//! `bkde sample`: Halton samples of a system's energy region, as CSV.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::args::{CountArgs, DeviceArgs, SystemArgs};
use crate::progress::Bars;
use bkde::report::csv::write_states_csv;
use bkde::sampling::{sample, SampleRequest};
use bkde::util::progress::Progress;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    /// First Halton index (index 0 is the corner of the box).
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
    let set = sample(dev.compute.as_ref(), sys.as_ref(), request, a.start, &|d| {
        bars.advance(d)
    })?;
    bars.finish();
    write_states_csv(&a.output, sys.state_names(), &set.states)?;
    println!(
        "{} samples accepted of {} raw Halton points (indices {}..{}, {:.2} %) -> {}",
        set.len(),
        set.raw_count,
        set.start,
        set.start + set.raw_count,
        100.0 * set.acceptance(),
        a.output.display()
    );
    println!("device: {}", dev.compute.name());
    Ok(())
}

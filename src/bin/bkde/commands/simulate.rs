//! `bkde simulate`: the true dynamics from initial states, streamed to CSV.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{parse_steps, DeviceArgs, SystemArgs};
use bkde::data::read_states_csv;
use bkde::experiment::Setup;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// Initial states, CSV with a header of state names.
    #[arg(long, short)]
    input: PathBuf,
    /// Number of time steps (at least 1).
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// Output CSV: traj,step,<state names>.
    #[arg(long, short)]
    output: PathBuf,
}

pub fn exec(a: Args) -> Result<()> {
    let setup = Setup::of(
        &a.system.system,
        a.system.options(),
        a.system.substeps,
        a.system.integrator,
    )?;
    let (sys, integ) = (&setup.sys, &setup.integrator);
    bkde::report::check_command_output(&a.output)?;
    let x0 = read_states_csv(&a.input, sys.state_names())?;
    let dev = a.device.select()?;
    let t = Instant::now();
    let stepper = bkde::backend::FlowStepper {
        compute: dev.compute.as_ref(),
        sys: sys.as_ref(),
        integrator: integ,
    };
    let n = x0.len() / sys.dim();
    let rows = super::stream_rows(
        &a.output,
        sys.state_names(),
        &stepper,
        &x0,
        a.steps,
        "simulating",
    )?;
    println!(
        "{n} trajectories x {} steps of {} (dt {}, {} {} substeps) in {:.3} s: {rows} rows -> {}",
        a.steps,
        sys.name(),
        sys.dt(),
        integ.substeps(),
        integ.method(),
        t.elapsed().as_secs_f64(),
        a.output.display()
    );
    println!("device: {}", dev.compute.name());
    Ok(())
}

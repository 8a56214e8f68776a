//! B-KDE (Algorithm 1 of the paper) on the pendulum: the quick preset's network and
//! sample set, 10 pretraining epochs, then the KDE swap and the bootstrap, evaluated
//! against EDMD on the same pairs.
//!
//! ```sh
//! cargo run --release --example bkde_pendulum
//! ```

use std::time::Instant;

use bkde::config::Preset;
use bkde::encoder::TrainDevice;
use bkde::report::summary::RunSummary;
use bkde::util::progress::Silent;

fn main() -> bkde::Result<()> {
    let mut config = Preset::PendulumQuick.config();
    config.pretrain.epochs = 10;
    let t = Instant::now();
    let run = bkde::experiment::bkde::run(
        &config,
        &bkde::Cpu,
        &TrainDevice::cpu(),
        None,
        None,
        &Silent,
    )?;
    let seconds = t.elapsed().as_secs_f64();
    println!("{}", RunSummary { run: &run, seconds });
    Ok(())
}

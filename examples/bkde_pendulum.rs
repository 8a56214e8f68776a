//! B-KDE (Algorithm 1 of the paper) on the pendulum: the quick preset's network and
//! sample set, 10 pretraining epochs, then the KDE swap and the bootstrap, evaluated
//! against EDMD on the same pairs.
//!
//! ```sh
//! cargo run --release --example bkde_pendulum
//! ```

use std::time::Instant;

use bkde::config::Preset;
use bkde::experiment::Env;
use bkde::report::summary::RunSummary;

fn main() -> bkde::Result<()> {
    let mut config = Preset::PendulumQuick.config();
    config.pretrain.epochs = 10;
    let t = Instant::now();
    // Everything on the CPU (the f64 reference), training on burn's CPU backend; a
    // progress bar or a GPU would go in the environment.
    let run = bkde::experiment::bkde::run(&config.into(), &Env::cpu())?;
    let seconds = t.elapsed().as_secs_f64();
    println!("{}", RunSummary { run: &run, seconds });
    Ok(())
}

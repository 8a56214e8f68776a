//! EDMD on a system file: the Duffing oscillator of `systems/duffing.toml` (or the file
//! given), Legendre polynomials of total degree 8 fitted on its Quasi-Monte Carlo pairs,
//! validated on 64 trajectories, its run directory written with the model, which is loaded
//! back and rolled out again.
//!
//! ```sh
//! cargo run --release --example edmd_system_file [SYSTEM.toml]
//! ```

use std::time::Instant;

use bkde::experiment::edmd::{self, EdmdConfig};
use bkde::experiment::{DictionaryArgs, DictionaryKind, Env, Validation};
use bkde::fit::eval::{predict, Model, Rollout};
use bkde::report::summary::EdmdSummary;
use bkde::report::{model, write_edmd, OutputDir};
use bkde::system::SystemSpec;
use bkde::Observables;

fn main() -> bkde::Result<()> {
    let file = std::env::args().nth(1).unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/systems/duffing.toml").to_string()
    });
    let spec = SystemSpec::File(file.into());
    let sys = spec.build(Default::default())?;
    let mut config = EdmdConfig::new(spec);
    let mut args = DictionaryArgs::default();
    args.kind = DictionaryKind::Legendre;
    args.degree = 8;
    config.dictionary = args.into_spec(sys.as_ref())?.dictionary;
    config.validation = Validation::Seeded { count: 64, seed: 1 };

    let t = Instant::now();
    let run = edmd::run(&config, &Env::cpu())?;
    let seconds = t.elapsed().as_secs_f64();
    println!("{}", EdmdSummary { run: &run, seconds });

    // The run directory, with model/ (the dictionary as data, and A).
    let dir = std::env::temp_dir().join("bkde-example-edmd");
    let committed = write_edmd(&run, OutputDir::create_replacing(&dir, "edmd", true)?)?;
    let loaded = model::load(&committed.path)?;
    let x0 = run.validation.initial_states();
    let steps = run.validation.n_states() - 1;
    let again = predict(
        Model::autonomous(&loaded.a),
        &loaded.observables,
        &x0,
        steps,
        Rollout::Reencode,
    )?;
    println!(
        "wrote {}: {} observables; the loaded model predicts what the run did: {}",
        committed.path.display(),
        loaded.observables.dim(),
        again == run.method.prediction
    );
    Ok(())
}

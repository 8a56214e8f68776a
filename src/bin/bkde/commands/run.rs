//! `bkde run`: B-KDE (Algorithm 1) from a preset, a TOML file and `--set` overrides,
//! written as a run directory with figures and the model.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::args::{choice, DataArgs, DeviceArgs};
use crate::progress::Bars;
use bkde::config::{Preset, RunConfig};
use bkde::data::read_states_csv;
use bkde::experiment::bkde::BkdeConfig;
use bkde::experiment::Env;
use bkde::kde::Solver;
use bkde::report::summary::RunSummary;
use bkde::report::OutputDir;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Starting configuration (see the presets table of the README; default: the --config
    /// file's `preset`, else pendulum-quick).
    #[arg(long, value_parser = choice::<Preset>())]
    preset: Option<Preset>,
    /// TOML file with any subset of the configuration's keys (see a run's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set pretrain.epochs=50 --set hidden=[64,64] (repeatable;
    /// applied after --config).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// How every A of the run is solved (the same as --set solver=...): qr, least squares
    /// on the rows; gram, the paper's A = Q R^+.
    #[arg(long, value_parser = choice::<Solver>())]
    solver: Option<Solver>,
    #[command(flatten)]
    device: DeviceArgs,
    /// Validation initial states, CSV with a header of state names (replaces the seeded draw).
    #[arg(long)]
    val_states: Option<PathBuf>,
    #[command(flatten)]
    data: DataArgs,
    /// Start from a saved model's encoder and A (a run directory or its model/) instead of
    /// a fresh network; pretrain.epochs (0 allowed) continue from it. One pretraining then
    /// serves several B-KDE studies.
    #[arg(long)]
    init_model: Option<PathBuf>,
    /// Print the resolved configuration and exit.
    #[arg(long)]
    print_config: bool,
    /// Run directory to write (metrics.json, figures/, model/, CSVs, .npy).
    #[arg(long, required_unless_present = "print_config")]
    output_dir: Option<PathBuf>,
    /// Replace the output directory even when another command wrote it (its own runs are
    /// always replaced).
    #[arg(long)]
    replace: bool,
}

pub fn exec(a: Args) -> Result<()> {
    let text = match &a.config {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
        }
        None => None,
    };
    let preset = RunConfig::base_preset(a.preset, text.as_deref())?;
    let mut config = RunConfig::resolve(preset, text.as_deref(), &a.sets)?;
    if let Some(solver) = a.solver {
        config.solver = solver;
    }
    // The files given on the command line are recorded in the configuration, so that the
    // run's config.toml reproduces the run.
    if let Some(file) = a.data.file() {
        config.data = Some(file);
    }
    if let Some(path) = &a.data.val_trajectories {
        config.validation.trajectories = Some(path.clone());
    }
    config.check()?;
    if a.print_config {
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    let out_path = a.output_dir.context("--output-dir is required")?;
    // The destination is checked (and staged) before any work: a bad --output-dir fails
    // now, not after hours of training.
    if let Some(model) = &a.init_model {
        bkde::report::output::check_apart(&out_path, &bkde::report::model::protected_dir(model))?;
    }
    let out = OutputDir::create_replacing(&out_path, "run", a.replace)?;
    let names = config.system.build(config.system_options())?.state_names();
    let val_states = match &a.val_states {
        Some(p) => Some(read_states_csv(p, names)?),
        None => None,
    };
    let init = match &a.init_model {
        Some(p) => {
            let loaded = bkde::report::model::load(p)?;
            anyhow::ensure!(
                loaded.info.system == config.system,
                "{} is a {} model, the configuration is for {}",
                p.display(),
                loaded.info.system,
                config.system
            );
            if let Some(f) = &loaded.info.failure {
                eprintln!("warning: starting from the model of a failed run ({f})");
            }
            match loaded.observables {
                bkde::observables::dictionary::Dictionary::Encoder(e) => Some(e),
                dict => anyhow::bail!(
                    "{} is a model of a fixed dictionary ({}): --init-model starts from a model of learned observables (bkde run, fit-inputs from one)",
                    p.display(),
                    dict.label()
                ),
            }
        }
        None => None,
    };
    let dev = a.device.select()?;
    let train = bkde::encoder::burn_device(dev.gpu.as_deref())?;
    let t = Instant::now();
    let mut job = BkdeConfig::from(config);
    job.validation_states = val_states;
    job.init = init;
    let bars = Bars::new();
    let env = Env::new(dev.compute.as_ref())
        .with_train(train)
        .with_progress(&bars);
    let run = bkde::experiment::bkde::run(&job, &env)?;
    let committed = bkde::report::bkde::write_run(&run, out)?;
    println!(
        "{}",
        RunSummary {
            run: &run,
            seconds: t.elapsed().as_secs_f64()
        }
    );
    super::print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    match (&run.failure, &committed.kept) {
        (None, _) => Ok(()),
        (Some(f), Some(kept)) => anyhow::bail!(
            "{f}; the complete run in {} was kept, this failed one is in {}",
            kept.display(),
            committed.path.display()
        ),
        (Some(f), None) => anyhow::bail!(
            "{f} (what was measured so far is in {})",
            committed.path.display()
        ),
    }
}

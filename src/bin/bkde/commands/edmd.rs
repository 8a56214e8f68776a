//! `bkde edmd`: a Gaussian RBF dictionary fitted on the QMC pairs (KDE with RBFs) or on
//! trajectory pairs (classic EDMD), validated, written as a run directory.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{choice, parse_steps, CountArgs, DeviceArgs, SystemArgs};
use crate::progress::Bars;
use bkde::data::read_states_csv;
use bkde::experiment::edmd::{self, EdmdConfig, FitOn};
use bkde::experiment::{Validation, DEFAULT_VALIDATION_SEED};
use bkde::kde::{KdeOptions, Solver, Stabilize, StabilizeOptions};
use bkde::report::summary::{linear_rollout_diverged, EdmdSummary};
use bkde::report::OutputDir;
use bkde::RbfWidth;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    /// Number of Gaussian RBFs (centres: first Halton points of the energy region).
    #[arg(long, default_value_t = 100)]
    rbf: usize,
    /// RBF centres, CSV with a header of state names (overrides --rbf).
    #[arg(long)]
    rbf_centres: Option<PathBuf>,
    /// RBF width sigma in box-normalised units (overrides --rbf-width-factor).
    #[arg(long, allow_hyphen_values = true)]
    rbf_width: Option<f64>,
    /// RBF width as a multiple of the mean centre spacing.
    #[arg(long, allow_hyphen_values = true, default_value_t = bkde::observables::DEFAULT_WIDTH_FACTOR)]
    rbf_width_factor: f64,
    /// How A is solved: qr, least squares on the rows (exact); gram, the paper's
    /// A = Q R^+ (normal equations).
    #[arg(long, value_parser = choice::<Solver>(), default_value_t = Solver::Qr)]
    solver: Solver,
    /// Relative cut-off in [0, 1): on the singular values of Z for qr (default
    /// max(N, m) eps), on the eigenvalues of R for gram (default 1e-12).
    #[arg(long, allow_hyphen_values = true)]
    rcond: Option<f64>,
    /// Fit on QMC pairs (KDE with RBFs) or on trajectory pairs (classic EDMD).
    #[arg(long, value_parser = choice::<FitOn>(), default_value_t = FitOn::Qmc)]
    fit_data: FitOn,
    /// Validation initial states, CSV with a header of state names (replaces the seeded draw).
    #[arg(long)]
    val_states: Option<PathBuf>,
    /// Number of seeded validation trajectories (default: pendulum 259, cable3 191).
    #[arg(long, conflicts_with = "val_states")]
    n_val: Option<usize>,
    /// Seed of the validation initial states.
    #[arg(long, default_value_t = DEFAULT_VALIDATION_SEED)]
    seed: u64,
    /// Steps per validation trajectory (default: pendulum 101, cable3 200).
    #[arg(long, value_parser = parse_steps)]
    steps: Option<usize>,
    /// Also evaluate A made stable: schur (the real-Schur projection onto rho(A) <=
    /// --rho-max), lstsq (the least-squares fit under that constraint) or norm (the
    /// least-squares fit under ||A||_2 <= --rho-max, a contraction).
    #[arg(long, value_parser = choice::<Stabilize>(), default_value_t = Stabilize::None)]
    stabilize: Stabilize,
    /// Largest eigenvalue modulus of the stable A.
    #[arg(long, default_value_t = 1.0)]
    rho_max: f64,
    /// Run directory to write (metrics.json, A.npy, CSVs).
    #[arg(long)]
    output_dir: PathBuf,
}

pub fn exec(a: Args) -> Result<()> {
    let kind = a.system.system.clone();
    let mut config = EdmdConfig::new(kind.clone());
    config.system_options = a.system.options();
    config.substeps = a.system.substeps;
    // Building the system also checks --dt and --damping before any file is read.
    let names = kind.build(config.system_options)?.state_names();
    if let Some(r) = a.count.request() {
        config.samples = r;
    }
    config.rbf_count = a.rbf;
    if let Some(path) = &a.rbf_centres {
        config.rbf_centres = Some(read_states_csv(path, names)?);
    }
    config.rbf_width = match a.rbf_width {
        Some(s) => RbfWidth::Absolute(s),
        None => RbfWidth::Spacing(a.rbf_width_factor),
    };
    config.kde = KdeOptions {
        solver: a.solver,
        rcond: a.rcond,
    }
    .validated()?;
    config.fit_data = a.fit_data;
    config.steps = a.steps;
    config.stabilize = StabilizeOptions {
        method: a.stabilize,
        rho_max: a.rho_max,
        ..StabilizeOptions::default()
    }
    .validated()?;
    // The destination is checked (and staged) before any work.
    let out = OutputDir::create(&a.output_dir, "edmd")?;
    config.validation = match &a.val_states {
        Some(path) => Validation::states(read_states_csv(path, names)?, names.len())?,
        None => Validation::Seeded {
            count: a
                .n_val
                .unwrap_or(bkde::config::defaults(&kind).validation.0),
            seed: a.seed,
        },
    };
    let dev = a.device.select()?;
    let t = Instant::now();
    let run = edmd::run(&config, dev.compute.as_ref(), &Bars::new())?;
    let committed = bkde::report::write_edmd(&run, out)?;
    println!(
        "{}",
        EdmdSummary {
            run: &run,
            seconds: t.elapsed().as_secs_f64()
        }
    );
    if linear_rollout_diverged(&run) {
        log::warn!(
            "the pure linear rollout diverged (spectral radius {:.4})",
            run.model.diagnostics.spectral_radius
        );
    }
    super::print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    Ok(())
}

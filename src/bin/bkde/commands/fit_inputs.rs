//! `bkde fit-inputs`: models with inputs `z' = A z + B u` from a saved encoder, written as a
//! run directory with the kept model.

use bkde::control::ModelClass;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{choice, parse_steps, CountArgs, DeviceArgs, ReplicateArgs, SamplerArgs};
use crate::progress::Bars;
use bkde::experiment::inputs::{self, InputsConfig};
use bkde::experiment::Env;
use bkde::integrate::RkMethod;
use bkde::kde::{KdeOptions, Solver};
use bkde::report::summary::InputsSummary;
use bkde::report::OutputDir;
use bkde::SystemOptions;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A saved model (a run directory of `bkde run` or `bkde edmd`, or its model/) whose
    /// observables (an encoder, or a fixed dictionary) lift the state; its A is not used.
    #[arg(long)]
    model: PathBuf,
    /// Where the sampling and the forced flow map run (the solve is the exact host QR).
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    #[command(flatten)]
    sampler: SamplerArgs,
    #[command(flatten)]
    replicates: ReplicateArgs,
    /// First Halton index.
    #[arg(long, default_value_t = 0)]
    halton_start: u64,
    /// Training pairs with inputs from a file instead of QMC samples: a 2-D .npy with the
    /// columns [x | u | y], or a CSV with the header <states>,<inputs>,<states>_next.
    #[arg(long, value_name = "FILE")]
    pairs: Option<PathBuf>,
    /// Input bound: |u_i| <= u_max (default: pendulum 10 N m, cable3 0.05 m of winch).
    #[arg(long)]
    u_max: Option<f64>,
    /// RK4 substeps per time step (default: the system's).
    #[arg(long)]
    substeps: Option<usize>,
    /// Runge–Kutta method of the flow map of the training pairs and the validation truth:
    /// rk4 (the paper's) or rk8 (the eighth-order method of DOP853).
    #[arg(long, value_parser = choice::<RkMethod>(), default_value_t = RkMethod::Rk4)]
    integrator: RkMethod,
    #[arg(long, value_parser = choice::<Solver>(), default_value_t = Solver::Qr)]
    solver: Solver,
    /// How the inputs enter: linear (z' = A z + B u), bilinear (z' = A z + sum_i u_i B_i z
    /// + B u, the input acting through the state) or quadratic (also u_i^2 C_i z + C u^2);
    /// the last two by the exact QR, for KDE and EDMD.
    #[arg(long, value_parser = choice::<ModelClass>(), default_value_t = ModelClass::Linear)]
    model_class: ModelClass,
    /// Relative cut-off of the solve (default: the solver's).
    #[arg(long)]
    rcond: Option<f64>,
    /// Variable-projection B-KDE steps with inputs (0: KDE only).
    #[arg(long, default_value_t = 0)]
    varpro_steps: usize,
    /// L-BFGS's largest parameter change per step (default: the run configuration's
    /// varpro.lr).
    #[arg(long)]
    varpro_lr: Option<f64>,
    /// Stop B-KDE after this many steps without a relative validation gain of
    /// varpro.tolerance (default: the run configuration's varpro.patience).
    #[arg(long)]
    varpro_patience: Option<usize>,
    /// RBF centres of the EDMD-with-inputs baseline (0: none).
    #[arg(long, default_value_t = 100)]
    edmd_centres: usize,
    /// RBF width as a multiple of the centre spacing.
    #[arg(long, default_value_t = bkde::observables::DEFAULT_WIDTH_FACTOR)]
    edmd_width: f64,
    /// Make every fitted pair stable, rho(A) <= RHO (real-Schur projection of A, B refitted
    /// to the same rows): what MPC horizons want. The saved model is the stable pair.
    #[arg(long, value_name = "RHO")]
    stabilize: Option<f64>,
    /// Validation trajectories under random inputs (default: pendulum 259, cable3 191).
    #[arg(long)]
    n_val: Option<usize>,
    /// Steps per validation trajectory (default: pendulum 101, cable3 200).
    #[arg(long, value_parser = parse_steps)]
    steps: Option<usize>,
    /// Seed of the validation states and input sequences.
    #[arg(long, default_value_t = bkde::experiment::DEFAULT_VALIDATION_SEED)]
    seed: u64,
    /// Run directory to write (metrics.json, A_/B_ matrices, MAE CSVs, model/).
    #[arg(long)]
    output_dir: PathBuf,
    /// Replace the output directory even when another command wrote it (its own runs are
    /// always replaced).
    #[arg(long)]
    replace: bool,
}

pub fn exec(a: Args) -> Result<()> {
    let loaded = bkde::report::model::load(&a.model)?;
    anyhow::ensure!(
        loaded.info.failure.is_none(),
        "{} comes from a failed run",
        a.model.display()
    );
    let kind = loaded.info.system.clone();
    // The plant the model was made on (dt, damping), with this command's input box.
    let base = loaded.info.system_options()?;
    let system_options = SystemOptions {
        u_max: a.u_max.or(base.u_max),
        ..base
    };
    let sys = kind.build(system_options)?;
    bkde::Integrator::for_system_or(sys.as_ref(), a.substeps)?;
    let mut config = InputsConfig::new(kind, loaded.observables);
    config.system_options = system_options;
    config.substeps = a.substeps;
    config.integrator = a.integrator;
    if let Some(r) = a.count.request() {
        config.samples = r;
    }
    config.halton_start = a.halton_start;
    config.sampler = a.sampler.sampler();
    config.target_error = a.replicates.target();
    config.replicates = a.replicates.count();
    config.data = a.pairs.clone().map(bkde::data::DataFile::Pairs);
    config.kde = KdeOptions {
        solver: a.solver,
        rcond: a.rcond,
    };
    config.varpro.steps = a.varpro_steps;
    config.varpro.lr = a.varpro_lr.unwrap_or(config.varpro.lr);
    config.varpro.patience = a.varpro_patience.unwrap_or(config.varpro.patience);
    config.edmd.rbf = a.edmd_centres;
    config.edmd.width_factor = a.edmd_width;
    config.stabilize = a.stabilize;
    config.model_class = a.model_class;
    config.n_val = a.n_val.unwrap_or(config.n_val);
    config.steps = a.steps.unwrap_or(config.steps);
    config.seed = a.seed;
    config.check()?;
    bkde::report::output::check_apart(
        &a.output_dir,
        &bkde::report::model::protected_dir(&a.model),
    )?;
    let out = OutputDir::create_replacing(&a.output_dir, "fit-inputs", a.replace)?;
    let dev = a.device.select()?;
    let t = Instant::now();
    let bars = Bars::new();
    let run = inputs::run(
        &config,
        &Env::new(dev.compute.as_ref()).with_progress(&bars),
    )?;
    let committed = bkde::report::control::write_fit(&run, sys.as_ref(), out)?;
    println!(
        "{}",
        InputsSummary {
            run: &run,
            input_names: sys.input_names(),
            input_bounds: sys.input_bounds(),
            seconds: t.elapsed().as_secs_f64(),
        }
    );
    super::print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    Ok(())
}

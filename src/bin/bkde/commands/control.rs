//! `bkde control`: MPC with a saved model with inputs, closed on the true system; the
//! closed loop as CSV and a figure.

use std::path::PathBuf;

use anyhow::Result;

use crate::args::{choice, parse_steps};
use crate::progress::Bars;
use bkde::control::mpc::{Disturbance, Prediction, SqpSettings};
use bkde::experiment::control::{self, ControlConfig, URef, Weights};
use bkde::experiment::Env;
use bkde::integrate::RkMethod;
use bkde::report::summary::ControlSummary;
use bkde::Cpu;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A model with inputs (a run directory of `bkde fit-inputs`, or its model/).
    #[arg(long)]
    model: PathBuf,
    /// Initial state, comma-separated in the model's state order.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    x0: Vec<f64>,
    /// Target state, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required_unless_present = "reference",
        conflicts_with = "reference"
    )]
    target: Vec<f64>,
    /// A reference to track instead of a target: a CSV with the model's state names as its
    /// header, row t the state wanted at step t (the last row held once passed). The
    /// baseline is linearised at its mean state.
    #[arg(long, value_name = "FILE")]
    reference: Option<PathBuf>,
    /// Prediction horizon H (steps).
    #[arg(long, default_value_t = control::DEFAULT_HORIZON)]
    horizon: usize,
    /// Closed-loop steps on the true system.
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// State weights Q, one per state or one for all (default 1 on the positions, the
    /// first half of the state, and 0.1 on the velocities).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    q: Option<Vec<f64>>,
    /// Input weights R, one per input or one for all (default 1e-2 each).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    r: Option<Vec<f64>>,
    /// Input reference of the |u - u_ref|_R term: `model` (the input that holds the target
    /// in the model with the current disturbance estimate, every step: least squares of
    /// the state rows of A z + B u + d = z at z(target)), `zero`, or comma-separated values.
    #[arg(long, default_value = "model", allow_hyphen_values = true)]
    u_ref: URef,
    /// lifted: offset-free MPC, the model's last lifted one-step error held as a
    /// disturbance over the horizon; none: the model as it is.
    #[arg(long, value_parser = choice::<Disturbance>(), default_value_t = Disturbance::Lifted)]
    disturbance: Disturbance,
    /// QPs per step at most for a bilinear or quadratic model (its SQP, warm-started from
    /// the last plan; a linear model solves one QP).
    #[arg(long, default_value_t = SqpSettings::default().iterations)]
    sqp_iterations: usize,
    /// The SQP stops when no input moves by more than this fraction of its box.
    #[arg(long, default_value_t = SqpSettings::default().tolerance)]
    sqp_tol: f64,
    /// What the MPC predicts with: lifted (z' = f(z, u), for a linear model the condensed
    /// QP), reencoded (x' = C f(z(x), u), the state lifted again every step, by SQP), or
    /// auto (lifted for a linear model, reencoded for a bilinear or quadratic one).
    #[arg(long, value_parser = choice::<Prediction>(), default_value_t = Prediction::Auto)]
    prediction: Prediction,
    /// Also run the same MPC with the true system linearised at the target (finite
    /// differences of the flow map, at the input that holds the target): the classic
    /// baseline, written to <output>_linearised.csv.
    #[arg(long)]
    baseline: bool,
    /// Settling band on the positions (the first half of the state), in state units.
    #[arg(long, default_value_t = control::DEFAULT_SETTLE_TOL)]
    settle_tol: f64,
    /// RK4 substeps of the true system (default: the system's).
    #[arg(long)]
    substeps: Option<usize>,
    /// Runge–Kutta method of the true system: rk4 (the paper's) or rk8 (the eighth-order
    /// method of DOP853).
    #[arg(long, value_parser = choice::<RkMethod>(), default_value_t = RkMethod::Rk4)]
    integrator: RkMethod,
    /// Closed-loop CSV: t,<states>,<inputs>,<target_states>,solve_ms,prediction_error.
    #[arg(long, short)]
    output: PathBuf,
    /// Figure of the closed loop (default: the output with .png).
    #[arg(long)]
    plot: Option<PathBuf>,
}

pub fn exec(a: Args) -> Result<()> {
    let loaded = bkde::report::model::load(&a.model)?;
    let (Some(_), Some(inputs)) = (&loaded.b, loaded.info.inputs.clone()) else {
        anyhow::bail!(
            "{} is a model without inputs: fit one with `bkde fit-inputs --model {}`",
            a.model.display(),
            a.model.display()
        );
    };
    let system_options = loaded.info.system_options()?;
    let sys = loaded.info.system.build(system_options)?;
    bkde::Integrator::for_system_or(sys.as_ref(), a.substeps)?;
    let names = loaded.info.state_names.clone();
    let target = match &a.reference {
        Some(path) => {
            let header: Vec<&str> = names.iter().map(String::as_str).collect();
            bkde::data::read_states_csv(path, &header)?
        }
        None => a.target,
    };
    let mut config = ControlConfig::new(
        loaded.info.system.clone(),
        loaded.control_model()?,
        a.x0,
        target,
        a.steps,
    );
    config.system_options = system_options;
    config.substeps = a.substeps;
    config.integrator = a.integrator;
    config.horizon = a.horizon;
    config.q = Weights::from_list(a.q);
    config.r = Weights::from_list(a.r);
    config.u_ref = a.u_ref;
    config.disturbance = a.disturbance;
    config.sqp = SqpSettings {
        iterations: a.sqp_iterations,
        tolerance: a.sqp_tol,
        prediction: a.prediction,
    };
    config.baseline = a.baseline;
    config.settle_tol = a.settle_tol;
    config.check()?;
    let plot = a.plot.unwrap_or_else(|| a.output.with_extension("png"));
    let baseline_csv = a.baseline.then(|| {
        let stem = a.output.file_stem().unwrap_or_default().to_string_lossy();
        a.output.with_file_name(format!("{stem}_linearised.csv"))
    });
    // Every output checked before the run: writable, outside the model's run, no two the
    // same file, the figure a PNG.
    let mut outputs = vec![
        (a.output.as_path(), "--output", None),
        (plot.as_path(), "--plot", Some("png")),
    ];
    if let Some(path) = &baseline_csv {
        outputs.push((
            path.as_path(),
            "the baseline's CSV (--output's name + _linearised)",
            None,
        ));
    }
    bkde::report::output::check_outputs(&outputs, &bkde::report::model::protected_dir(&a.model))?;
    let bars = Bars::new();
    let run = control::run(&config, &Env::new(&Cpu).with_progress(&bars))?;
    for w in &run.warnings {
        eprintln!("warning: {w}");
    }
    bkde::report::control::write_control(
        &run,
        &names,
        &inputs.names,
        &a.output,
        baseline_csv.as_deref(),
        &plot,
    )?;
    println!(
        "{}",
        ControlSummary {
            run: &run,
            system: sys.name()
        }
    );
    println!("wrote {}, {}", a.output.display(), plot.display());
    if let Some(path) = &baseline_csv {
        println!("wrote {}", path.display());
    }
    Ok(())
}

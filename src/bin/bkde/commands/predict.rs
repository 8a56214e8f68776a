//! `bkde predict`: a saved model rolled out from initial states (under an input sequence
//! for a model with inputs), streamed to CSV.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{choice, parse_steps};
use bkde::data::read_states_csv;
use bkde::fit::eval::{Inputs, Model, ModelStepper, Rollout};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A run directory of `bkde run`, `bkde edmd` or `bkde fit-inputs` (or its model/).
    #[arg(long)]
    model: PathBuf,
    /// Initial states, CSV with a header of the model's state names.
    #[arg(long, short)]
    input: PathBuf,
    /// Number of steps to predict (at least 1).
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// reencode: lift the predicted state again every step (the paper's evaluation);
    /// linear: z_t = A^t z(x_0).
    #[arg(long, value_parser = choice::<Rollout>(), default_value_t = Rollout::Reencode)]
    rollout: Rollout,
    /// Output CSV: traj,step,<state names> (not inside the model's directory).
    #[arg(long, short)]
    output: PathBuf,
    /// Use a model whose run failed (a guard stopped its training).
    #[arg(long)]
    allow_failed: bool,
    /// Roll out the model's stable A (A_stable.npy, saved by a run with stabilize) instead
    /// of the fitted one: what linear rollouts and MPC want.
    #[arg(long)]
    stable: bool,
    /// For a model with inputs: the input sequence, CSV with a header of the model's input
    /// names and one row per step (--steps rows), applied to every initial state.
    #[arg(long)]
    input_sequence: Option<PathBuf>,
}

pub fn exec(a: Args) -> Result<()> {
    let loaded = bkde::report::model::load(&a.model)?;
    if let Some(f) = &loaded.info.failure {
        anyhow::ensure!(
            a.allow_failed,
            "{} comes from a failed run ({f}); pass --allow-failed to use it anyway",
            a.model.display()
        );
        eprintln!("warning: using the model of a failed run ({f})");
    }
    bkde::report::output::check_outputs(
        &[(a.output.as_path(), "--output", None)],
        &bkde::report::model::protected_dir(&a.model),
    )?;
    let names: Vec<&str> = loaded.info.state_names.iter().map(String::as_str).collect();
    let x0 = read_states_csv(&a.input, &names)?;
    let t = Instant::now();
    let mut what = String::new();
    let u;
    let model = match (&a.input_sequence, &loaded.b, &loaded.info.inputs) {
        (Some(seq), Some(b), Some(inputs)) => {
            anyhow::ensure!(!a.stable, "--stable is for autonomous models");
            let input_names: Vec<&str> = inputs.names.iter().map(String::as_str).collect();
            u = read_states_csv(seq, &input_names)?;
            let rows = u.len() / input_names.len();
            anyhow::ensure!(
                rows == a.steps,
                "{} has {rows} input rows, --steps is {}: give one row per step",
                seq.display(),
                a.steps
            );
            // Inputs outside the box the model was fitted on are extrapolations: said,
            // not refused (a user may probe a model there on purpose).
            for (j, (name, b)) in inputs.names.iter().zip(&inputs.bounds).enumerate() {
                let outside = u
                    .iter()
                    .skip(j)
                    .step_by(input_names.len())
                    .filter(|v| !b.contains(**v))
                    .count();
                if outside > 0 {
                    eprintln!(
                        "warning: {outside} of {rows} {name} values lie outside the input box [{}, {}] the model was fitted on",
                        b.lo, b.hi
                    );
                }
            }
            what = format!(" with inputs {}", inputs.names.join(", "));
            Model::of_class(&loaded.a, b, Inputs::Shared(&u), inputs.class)
        }
        (Some(_), _, _) => anyhow::bail!(
            "{} has no inputs: --input-sequence needs a model of `bkde fit-inputs`",
            a.model.display()
        ),
        (None, Some(_), inputs) => anyhow::bail!(
            "{} is a model with inputs ({}): pass --input-sequence FILE",
            a.model.display(),
            inputs
                .as_ref()
                .map(|i| i.names.join(", "))
                .unwrap_or_default()
        ),
        (None, None, _) if a.stable => {
            let st = loaded.info.stable.as_ref().zip(loaded.stable.as_ref());
            let Some((info, m)) = st else {
                anyhow::bail!(
                    "{} has no stable A: run with --set stabilize.method=schur (or lstsq, norm) to save one",
                    a.model.display()
                );
            };
            what = format!(
                " (stable A, {}, rho {:.6})",
                info.method, info.spectral_radius
            );
            Model::autonomous(m)
        }
        (None, None, _) => Model::autonomous(&loaded.a),
    };
    let stepper = ModelStepper::new(model, &loaded.observables, a.rollout)?;
    let rows = super::stream_rows(&a.output, &names, &stepper, &x0, a.steps, "predicting")?;
    println!(
        "{} trajectories x {} steps ({} rollout, {} model of {}{what}) in {:.3} s: {rows} rows -> {}",
        x0.len() / names.len(),
        a.steps,
        a.rollout.key(),
        loaded.info.method,
        loaded.info.system,
        t.elapsed().as_secs_f64(),
        a.output.display()
    );
    Ok(())
}

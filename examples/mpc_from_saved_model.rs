//! Model predictive control from a saved model with inputs: the model directory given (a
//! run of `bkde fit-inputs`, or a model saved with inputs by the Python package), or else
//! one made here first (EDMD with inputs on the pendulum's pairs over state × torque, the
//! trigonometric Legendre polynomials of degree 3 in the angle, saved as `bkde fit-inputs`
//! saves it); then the closed loop on the true system from rest to the first state at 1.
//!
//! ```sh
//! cargo run --release --example mpc_from_saved_model [MODEL_DIR]
//! ```

use std::path::PathBuf;

use bkde::experiment::control::{self, ControlConfig};
use bkde::experiment::inputs::{fit_fixed, FixedConfig};
use bkde::experiment::{DictionaryArgs, DictionaryKind, Env};
use bkde::report::model::{self, InputInfo, Lift, ModelInfo};
use bkde::report::summary::ControlSummary;
use bkde::report::{write_model_only, OutputDir};
use bkde::sampling::SampleRequest;
use bkde::system::{SystemKind, SystemSpec};
use bkde::Observables;

/// Fits EDMD with inputs on the pendulum and saves it in `dir`.
fn fit_and_save(dir: &std::path::Path) -> bkde::Result<PathBuf> {
    let spec = SystemSpec::Builtin(SystemKind::Pendulum);
    let sys = spec.build(Default::default())?;
    let mut args = DictionaryArgs::default();
    args.kind = DictionaryKind::Legendre;
    args.degree = 3;
    args.angles = vec![0];
    let mut config = FixedConfig::new(spec.clone(), args.into_spec(sys.as_ref())?.dictionary);
    config.samples = SampleRequest::Raw(20_000);
    let fit = fit_fixed(&config, &Env::cpu())?;
    let (a, b) = fit.pair();
    let mut info = ModelInfo::of_dictionary_on(spec, sys.as_ref(), fit.dictionary.dim(), "edmd");
    info.inputs = Some(InputInfo::of_system(sys.as_ref(), config.model_class));
    let out = OutputDir::create_replacing(dir, "fit-inputs", true)?;
    let committed = write_model_only(
        out,
        &serde_json::json!({ "dictionary": config.dictionary.label() }),
        Lift::Dictionary(&fit.dictionary),
        a,
        Some(b),
        &info,
    )?;
    Ok(committed.path)
}

fn main() -> bkde::Result<()> {
    let path = match std::env::args().nth(1) {
        Some(p) => PathBuf::from(p),
        None => fit_and_save(&std::env::temp_dir().join("bkde-example-mpc"))?,
    };
    let loaded = model::load(&path)?;
    let sys = loaded.info.system.build(loaded.info.system_options()?)?;
    let mut target = vec![0.0; sys.dim()];
    target[0] = 1.0;
    let mut config = ControlConfig::new(
        loaded.info.system.clone(),
        loaded.control_model()?,
        vec![0.0; sys.dim()],
        target,
        60,
    );
    config.system_options = loaded.info.system_options()?;
    let run = control::run(&config, &Env::cpu())?;
    println!(
        "{}",
        ControlSummary {
            run: &run,
            system: sys.name()
        }
    );
    Ok(())
}

//! Outputs: atomic files and run directories ([`output`]), `.npy` matrices, JSON, CSV,
//! figures, saved models.

pub mod bkde;
pub mod control;
pub mod csv;
pub mod dictionary;
pub mod metrics;
pub mod model;
mod npy;
pub mod output;
pub mod plots;
pub mod qmc_study;
pub mod summary;

pub use crate::data::npy::read_npy;
pub use npy::write_npy;
pub use output::{
    check_command_output, check_output_file, write_atomic, AtomicFile, Committed, OutputDir,
    RunMarker, RunStatus,
};

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

/// An [`Error::File`] about `path`.
pub(crate) fn file_error(path: &Path, message: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// The values of the f64 `.npy` file `path` of a saved model, row-major: `cols` columns and,
/// when given, `rows` rows (`what_rows` says where that count comes from), every value
/// finite. Every error names the file.
pub(crate) fn read_saved_npy(
    path: &Path,
    rows: Option<usize>,
    cols: usize,
    what_rows: &str,
) -> Result<Vec<f64>> {
    let (r, c, values) = read_npy(path)?;
    if c != cols || rows.is_some_and(|n| n != r) {
        let rows = rows.map_or("n".to_string(), |n| n.to_string());
        return Err(file_error(
            path,
            format!("the array is {r}x{c}, expected {rows}x{cols}{what_rows}"),
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(file_error(
            path,
            format!("non-finite entry {i}: {}", values[i]),
        ));
    }
    Ok(values)
}

/// Writes a matrix as a row-major f64 `.npy` file.
pub fn write_matrix_npy(path: &Path, a: &nalgebra::DMatrix<f64>) -> Result<()> {
    write_npy(path, a.nrows(), a.ncols(), a.transpose().as_slice())
}

/// Writes `value` as pretty JSON (non-finite numbers become `null`).
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// Writes a complete EDMD run directory: `metrics.json`, `config.json`, `A.npy`,
/// `mae_reencode.csv`, `mae_linear.csv`, `validation_initial_states.csv`, with replicates
/// `mae_replicates.csv` and `fig_replicates_mae.png`, and `model/` (the dictionary and its
/// `A`, [`model`]), into `out`
/// (staged before the work with [`OutputDir::create`]), and commits it.
pub fn write_edmd(run: &crate::experiment::edmd::EdmdRun, out: OutputDir) -> Result<Committed> {
    write_json(&out.file("metrics.json"), &metrics::EdmdMetrics::from(run))?;
    write_json(&out.file("config.json"), &run.config)?;
    write_method_files(&out, "", &run.state_names, &run.method)?;
    write_initial_states(&out, &run.state_names, &run.validation)?;
    if let Some(r) = &run.replicates {
        write_replicates_mae(&out.file("mae_replicates.csv"), &run.state_names, &r.curve)?;
        plots::mae_replicates(
            &out.file("fig_replicates_mae.png"),
            &format!(
                "MAE per step (re-encoded rollout) over {} replicates of {}: mean, band ±2 s.e.",
                r.count, r.sampler.kind
            ),
            &r.curve,
            &run.state_names,
        )?;
    }
    let stable = run.method.stable.as_ref().map(|st| &st.report);
    let mut info = model::ModelInfo::of_dictionary(
        run.config.system.clone(),
        run.system_params.clone(),
        run.state_names.clone(),
        crate::observables::Observables::dim(&run.dictionary),
        "edmd",
    );
    info.stable = stable.map(model::StableInfo::from);
    save_model(
        &out.file("model"),
        model::Lift::Dictionary(&run.dictionary),
        &run.method.a,
        stable.map(|st| &st.a),
        None,
        &info,
    )?;
    out.commit(RunStatus::Complete)
}

/// `mae_replicates.csv`: `step`, then `<state>_mean`, `<state>_se` per state, the
/// replicates' re-encoded MAE at every step.
fn write_replicates_mae(
    path: &Path,
    names: &[String],
    curve: &crate::experiment::replicates::MaeCurveSe,
) -> Result<()> {
    use std::fmt::Write as _;
    let mut text = String::from("step");
    for n in names {
        let _ = write!(text, ",{n}_mean,{n}_se");
    }
    text.push('\n');
    for (t, (mean, se)) in curve.mean.iter().zip(&curve.se).enumerate() {
        let _ = write!(text, "{t}");
        for (m, s) in mean.iter().zip(se) {
            let _ = write!(text, ",{m:e},{s:e}");
        }
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

/// Writes a directory holding a model and the configuration it was fitted with only
/// (`model/`, [`model`]; `config.json`) and commits it: what a fit made without
/// validation (the Python package's `EDMD.save`, `EDMDc.save`) saves, read by every
/// reader of models as a run directory is.
pub fn write_model_only(
    out: OutputDir,
    config: &impl serde::Serialize,
    lift: model::Lift<'_>,
    a: &nalgebra::DMatrix<f64>,
    b: Option<&nalgebra::DMatrix<f64>>,
    info: &model::ModelInfo,
) -> Result<Committed> {
    write_json(&out.file("config.json"), config)?;
    save_model(&out.file("model"), lift, a, None, b, info)?;
    out.commit(RunStatus::Complete)
}

/// Creates the model directory `dir` (inside a staged run directory) and saves the model
/// there ([`model::save`]).
pub(crate) fn save_model(
    dir: &Path,
    lift: model::Lift<'_>,
    a: &nalgebra::DMatrix<f64>,
    stable: Option<&nalgebra::DMatrix<f64>>,
    b: Option<&nalgebra::DMatrix<f64>>,
    info: &model::ModelInfo,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    model::save(dir, lift, a, stable, b, info)
}

/// Writes `PREFIX_<rollout>.csv` for each rollout's statistics.
pub(crate) fn write_mae_csvs(
    out: &OutputDir,
    prefix: &str,
    names: &[String],
    mae: &[(crate::fit::eval::Rollout, crate::fit::eval::ErrorStats)],
) -> Result<()> {
    for (rollout, stats) in mae {
        write_mae_csv(
            &out.file(&format!("{prefix}_{}.csv", rollout.key())),
            names,
            stats,
        )?;
    }
    Ok(())
}

/// Writes the validation trajectories' initial states (`validation_initial_states.csv`).
pub(crate) fn write_initial_states(
    out: &OutputDir,
    names: &[String],
    validation: &crate::integrate::trajectory::Trajectories,
) -> Result<()> {
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    csv::write_states_csv(
        &out.file("validation_initial_states.csv"),
        &names,
        &validation.initial_states(),
    )
}

/// Writes a method's `A` and MAE files: `A<suffix>.npy`, `mae<suffix>_<rollout>.csv`, and
/// the same with `_stable` for its stable variant.
pub(crate) fn write_method_files(
    out: &OutputDir,
    suffix: &str,
    names: &[String],
    m: &crate::experiment::Method,
) -> Result<()> {
    write_matrix_npy(&out.file(&format!("A{suffix}.npy")), &m.a)?;
    write_mae_csvs(out, &format!("mae{suffix}"), names, &m.mae)?;
    if let Some(st) = &m.stable {
        write_matrix_npy(&out.file(&format!("A{suffix}_stable.npy")), &st.report.a)?;
        write_mae_csvs(out, &format!("mae{suffix}_stable"), names, &st.mae)?;
    }
    Ok(())
}

/// Writes `step,mean_<name>...,std_<name>...` rows.
pub fn write_mae_csv(
    path: &Path,
    names: &[String],
    stats: &crate::fit::eval::ErrorStats,
) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    let res = (|| -> std::io::Result<()> {
        let w = f.writer();
        let head: Vec<String> = names
            .iter()
            .map(|n| format!("mean_{n}"))
            .chain(names.iter().map(|n| format!("std_{n}")))
            .collect();
        writeln!(w, "step,{}", head.join(","))?;
        for (t, (m, s)) in stats.mean.iter().zip(&stats.std).enumerate() {
            let vals: Vec<String> = m.iter().chain(s).map(|v| format!("{v:e}")).collect();
            writeln!(w, "{t},{}", vals.join(","))?;
        }
        Ok(())
    })();
    res.map_err(|e| Error::io(path, e))?;
    f.commit()
}

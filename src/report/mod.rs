//! Outputs: atomic files and run directories ([`output`]), `.npy` matrices, JSON, CSV,
//! figures, saved models.

pub mod bkde;
pub mod control;
pub mod csv;
pub mod model;
mod npy;
pub mod output;
pub mod plots;

pub use npy::{read_npy, write_npy};
pub use output::{
    check_output_file, write_atomic, AtomicFile, Committed, OutputDir, RunMarker, RunStatus,
};

use std::io::Write;
use std::path::Path;

use crate::error::{Error, Result};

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
/// `mae_reencode.csv`, `mae_linear.csv` and `validation_initial_states.csv`, into `out`
/// (staged before the work with [`OutputDir::create`]), and commits it.
pub fn write_edmd(run: &crate::edmd::EdmdRun, out: OutputDir) -> Result<Committed> {
    write_json(&out.file("metrics.json"), &edmd_metrics(run))?;
    write_json(&out.file("config.json"), &run.config)?;
    write_method_files(&out, "", &run.state_names, &run.method)?;
    write_initial_states(&out, &run.state_names, &run.validation)?;
    out.commit(RunStatus::Complete)
}

/// Writes `PREFIX_<rollout>.csv` for each rollout's statistics.
pub(crate) fn write_mae_csvs(
    out: &OutputDir,
    prefix: &str,
    names: &[String],
    mae: &[(crate::eval::Rollout, crate::eval::ErrorStats)],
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
    validation: &crate::trajectory::Trajectories,
) -> Result<()> {
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    csv::write_states_csv(
        &out.file("validation_initial_states.csv"),
        &names,
        &validation.initial_states(),
    )
}

/// The JSON of a solve's diagnostics (`metrics.json`: the EDMD fit, the swap, every
/// recompute, the baseline).
pub fn diagnostics_json(d: &crate::kde::Diagnostics) -> serde_json::Value {
    serde_json::json!({
        "solver": d.solver,
        "reduction": d.reduction,
        "n_samples": d.n_samples,
        "n_observables": d.n_observables,
        "n_inputs": d.n_inputs,
        "rcond": d.rcond,
        "rank": d.rank,
        "sigma_max": d.sigma_max,
        "sigma_min": d.sigma_min,
        "sigma_cut": d.sigma_cut,
        "cond_z": d.cond_z,
        "cond_r": d.cond_r,
        "spectral_radius": d.spectral_radius,
        "leading_eigenvalues": d.leading_eigenvalues,
        "train_state_mse": d.train.state_mse,
        "train_loss": d.train.loss,
        "warnings": d.warnings(),
    })
}

/// MAE statistics of every rollout as `{rollout: {mean, std}}`.
pub(crate) fn mae_json(
    mae: &[(crate::eval::Rollout, crate::eval::ErrorStats)],
) -> serde_json::Value {
    mae.iter()
        .map(|(r, s)| {
            (
                r.key().to_string(),
                serde_json::json!({ "mean": s.mean, "std": s.std }),
            )
        })
        .collect::<serde_json::Map<String, serde_json::Value>>()
        .into()
}

/// The JSON of a method's stable variant (`methods.<m>.stable`, `edmd`'s `stable`): the
/// stabilisation's report (method, `rho_max`, `rho_before`, `rho_after`, `moved`, the
/// one-step errors `before` and `after`, `iterations`) and `mae` as for the method.
pub(crate) fn stable_json(m: &crate::pipeline::Method) -> serde_json::Value {
    match &m.stable {
        Some(st) => {
            let mut doc = serde_json::to_value(&st.report).unwrap_or_default();
            if let Some(map) = doc.as_object_mut() {
                map.insert("mae".into(), mae_json(&st.mae));
            }
            doc
        }
        None => serde_json::Value::Null,
    }
}

/// Writes a method's `A` and MAE files: `A<suffix>.npy`, `mae<suffix>_<rollout>.csv`, and
/// the same with `_stable` for its stable variant.
pub(crate) fn write_method_files(
    out: &OutputDir,
    suffix: &str,
    names: &[String],
    m: &crate::pipeline::Method,
) -> Result<()> {
    write_matrix_npy(&out.file(&format!("A{suffix}.npy")), &m.a)?;
    write_mae_csvs(out, &format!("mae{suffix}"), names, &m.mae)?;
    if let Some(st) = &m.stable {
        write_matrix_npy(&out.file(&format!("A{suffix}_stable.npy")), &st.report.a)?;
        write_mae_csvs(out, &format!("mae{suffix}_stable"), names, &st.mae)?;
    }
    Ok(())
}

/// The `metrics.json` document of an EDMD run (stable keys).
pub fn edmd_metrics(run: &crate::edmd::EdmdRun) -> serde_json::Value {
    let diag = &run.model.diagnostics;
    let mut doc = serde_json::json!({
        "system": run.config.system,
        "device": run.device,
        "state_names": run.state_names,
        "system_params": run.system_params,
        "substeps": run.substeps,
        "n_samples": run.n_samples,
        "raw_count": run.raw_count,
        "fit_data": run.config.fit_data,
        "rbf": { "count": run.dictionary.count(), "sigma_normalised": run.dictionary.sigma() },
        "singular_values": run.model.singular_values,
        "n_validation": run.validation.n_traj(),
        "steps": run.validation.n_states() - 1,
        "mae": mae_json(&run.method.mae),
        "stable": stable_json(&run.method),
        "timings": run.timings,
    });
    if let (Some(doc), serde_json::Value::Object(d)) = (doc.as_object_mut(), diagnostics_json(diag))
    {
        doc.extend(d);
    }
    doc
}

/// Writes `step,mean_<name>...,std_<name>...` rows.
pub fn write_mae_csv(path: &Path, names: &[String], stats: &crate::eval::ErrorStats) -> Result<()> {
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

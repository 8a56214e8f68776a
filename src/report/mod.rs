//! Outputs: atomic files and run directories, `.npy` matrices, JSON.
//!
//! Nothing half-written is ever left under a final name: files are written beside their
//! destination and renamed into place on success; a run directory is staged as
//! `.NAME.partial-PID` and renamed when the run is complete.

pub mod bkde;
pub mod csv;
pub mod model;
mod npy;
pub mod plots;

pub use npy::{read_npy, write_npy};

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The staging name beside `path`: `.NAME.partial-PID`.
fn staging_path(path: &Path) -> Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| {
        Error::invalid(
            "output path",
            path.display(),
            "a path ending in a file name",
        )
    })?;
    let staged = format!(".{}.partial-{}", name.to_string_lossy(), std::process::id());
    Ok(path.with_file_name(staged))
}

/// A file that appears under its name only when [`AtomicFile::commit`] succeeds.
#[derive(Debug)]
pub struct AtomicFile {
    target: PathBuf,
    staged: PathBuf,
    writer: BufWriter<fs::File>,
    committed: bool,
}

impl AtomicFile {
    /// Starts writing `path` (its directory must exist).
    pub fn create(path: &Path) -> Result<Self> {
        let staged = staging_path(path)?;
        let file = fs::File::create(&staged).map_err(|e| Error::io(&staged, e))?;
        Ok(Self {
            target: path.to_path_buf(),
            staged,
            writer: BufWriter::new(file),
            committed: false,
        })
    }

    /// The buffered writer.
    pub fn writer(&mut self) -> &mut BufWriter<fs::File> {
        &mut self.writer
    }

    /// Flushes, syncs and renames the file into place.
    pub fn commit(mut self) -> Result<()> {
        self.writer
            .flush()
            .map_err(|e| Error::io(&self.staged, e))?;
        self.writer
            .get_ref()
            .sync_all()
            .map_err(|e| Error::io(&self.staged, e))?;
        fs::rename(&self.staged, &self.target).map_err(|e| Error::io(&self.target, e))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.staged);
        }
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.writer()
        .write_all(bytes)
        .map_err(|e| Error::io(path, e))?;
    f.commit()
}

/// A run directory, staged until [`OutputDir::commit`].
///
/// An existing directory at the destination is replaced only if it is empty or holds a
/// previous run (`metrics.json`); anything else is an error, so a typo cannot delete a
/// user's files.
#[derive(Debug)]
pub struct OutputDir {
    target: PathBuf,
    staged: PathBuf,
    committed: bool,
}

impl OutputDir {
    /// Stages a new run directory for `path`.
    pub fn create(path: &Path) -> Result<Self> {
        Self::check_replaceable(path)?;
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let staged = staging_path(path)?;
        if staged.exists() {
            fs::remove_dir_all(&staged).map_err(|e| Error::io(&staged, e))?;
        }
        fs::create_dir(&staged).map_err(|e| Error::io(&staged, e))?;
        Ok(Self {
            target: path.to_path_buf(),
            staged,
            committed: false,
        })
    }

    fn check_replaceable(path: &Path) -> Result<()> {
        if !path.exists() {
            return Ok(());
        }
        if !path.is_dir() {
            return Err(Error::invalid(
                "output directory",
                path.display(),
                "a directory path, not a file",
            ));
        }
        let mut entries = fs::read_dir(path).map_err(|e| Error::io(path, e))?;
        if entries.next().is_none() || path.join("metrics.json").is_file() {
            Ok(())
        } else {
            Err(Error::invalid(
                "output directory",
                path.display(),
                "a new, empty, or previous bkde run directory (it holds other files)",
            ))
        }
    }

    /// Path of `name` inside the staged directory.
    pub fn file(&self, name: &str) -> PathBuf {
        self.staged.join(name)
    }

    /// Final location.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Moves the finished directory into place. A previous run there is first renamed
    /// aside (`.NAME.old-PID`), and removed only once the new one is in place; if the new
    /// one cannot be moved in, the old one is moved back. At no point is neither there
    /// under some name.
    pub fn commit(mut self) -> Result<PathBuf> {
        let aside = if self.target.exists() {
            let name = self
                .target
                .file_name()
                .unwrap_or_default()
                .to_string_lossy();
            let aside = self
                .target
                .with_file_name(format!(".{name}.old-{}", std::process::id()));
            if aside.exists() {
                fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))?;
            }
            fs::rename(&self.target, &aside).map_err(|e| Error::io(&self.target, e))?;
            Some(aside)
        } else {
            None
        };
        if let Err(e) = fs::rename(&self.staged, &self.target) {
            if let Some(aside) = &aside {
                let _ = fs::rename(aside, &self.target);
            }
            return Err(Error::io(&self.target, e));
        }
        self.committed = true;
        if let Some(aside) = aside {
            fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))?;
        }
        Ok(self.target.clone())
    }
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.staged);
        }
    }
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
/// `mae_reencode.csv`, `mae_linear.csv` and `validation_initial_states.csv`.
pub fn write_edmd(run: &crate::edmd::EdmdRun, dir: &Path) -> Result<PathBuf> {
    let out = OutputDir::create(dir)?;
    write_json(&out.file("metrics.json"), &edmd_metrics(run))?;
    write_json(&out.file("config.json"), &run.config)?;
    let a = &run.model.a;
    write_matrix_npy(&out.file("A.npy"), a)?;
    write_mae_csvs(&out, "mae", &run.state_names, &run.method.mae)?;
    write_initial_states(&out, &run.state_names, &run.validation)?;
    out.commit()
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

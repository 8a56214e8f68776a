//! Outputs: atomic files and run directories, `.npy` matrices, JSON.
//!
//! Nothing half-written is ever left under a final name: files are written beside their
//! destination and renamed into place on success; a run directory is staged as
//! `.NAME.partial-PID` and renamed when the run is complete.

pub mod bkde;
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

    /// Moves the finished directory into place (replacing a previous run).
    pub fn commit(mut self) -> Result<PathBuf> {
        if self.target.exists() {
            fs::remove_dir_all(&self.target).map_err(|e| Error::io(&self.target, e))?;
        }
        fs::rename(&self.staged, &self.target).map_err(|e| Error::io(&self.target, e))?;
        self.committed = true;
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
    write_mae_csvs(&out, "mae", &run.state_names, &run.mae)?;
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
    crate::data::write_states_csv(
        &out.file("validation_initial_states.csv"),
        &names,
        &validation.initial_states(),
    )
}

/// The `metrics.json` document of an EDMD run (stable keys).
pub fn edmd_metrics(run: &crate::edmd::EdmdRun) -> serde_json::Value {
    let diag = &run.model.diagnostics;
    let mae: serde_json::Map<String, serde_json::Value> = run
        .mae
        .iter()
        .map(|(r, s)| {
            (
                r.key().to_string(),
                serde_json::json!({ "mean": s.mean, "std": s.std }),
            )
        })
        .collect();
    serde_json::json!({
        "system": run.config.system,
        "device": run.device,
        "state_names": run.state_names,
        "system_params": run.system_params,
        "substeps": run.substeps,
        "n_samples": run.n_samples,
        "raw_count": run.raw_count,
        "fit_data": run.config.fit_data,
        "n_observables": diag.n_observables,
        "rbf": { "count": run.dictionary.count(), "sigma_normalised": run.dictionary.sigma() },
        "cond_r": diag.cond_r,
        "rank": diag.rank,
        "rcond": diag.rcond,
        "r_eigenvalue_max": diag.r_eigenvalue_max,
        "r_eigenvalue_min": diag.r_eigenvalue_min,
        "spectral_radius": diag.spectral_radius,
        "leading_eigenvalues": diag.leading_eigenvalues,
        "n_validation": run.validation.n_traj(),
        "steps": run.validation.n_states() - 1,
        "mae": mae,
        "timings": run.timings,
    })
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

//! `KoopmanModel`: a B-KDE run or a fit with inputs made here, or any saved model loaded.

use std::path::PathBuf;
use std::sync::Arc;

use bkde::config::{Preset, RunConfig};
use bkde::control::ModelClass;
use bkde::data::{ArrayData, DataFile};
use bkde::encoder::burn_device;
use bkde::experiment::bkde::{run as run_bkde, BkdeConfig, BkdeRun};
use bkde::experiment::inputs::{InputRun, InputsConfig};
use bkde::experiment::Env;
use bkde::integrate::Integrator;
use bkde::kde::KdeOptions;
use bkde::observables::dictionary::Dictionary;
use bkde::observables::Observables;
use bkde::report::bkde::{saved_model, write_run};
use bkde::report::control::write_fit;
use bkde::report::metrics::BkdeMetrics;
use bkde::report::model::ModelInfo;
use bkde::report::OutputDir;
use bkde::sampling::SampleRequest;
use bkde::system::System;
use numpy::{PyArray1, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::exceptions::{PyFileNotFoundError, PyValueError};
use pyo3::prelude::*;

use crate::{arrays::*, device::*, edmd::*, errors::*, progress::*, system::*};

/// A saved kind of Koopman model: a B-KDE run or a fit with inputs made here
/// ([`fit_bkde`], [`fit_inputs`]), or a model directory loaded from disk ([`load_model`]),
/// whose observables are an encoder or a fixed dictionary.
#[pyclass(name = "KoopmanModel", module = "bkde._bkde", frozen)]
pub(crate) struct PyKoopmanModel {
    /// The observables: an encoder ([`Dictionary::Encoder`]) or a fixed dictionary (a
    /// loaded model of `bkde edmd`, a fit with inputs on one).
    pub(crate) observables: Dictionary,
    pub(crate) a: nalgebra::DMatrix<f64>,
    pub(crate) stable: Option<nalgebra::DMatrix<f64>>,
    pub(crate) b: Option<nalgebra::DMatrix<f64>>,
    pub(crate) info: ModelInfo,
    /// The whole run, for `save`, when it was fitted here.
    pub(crate) run: Option<Box<Fitted>>,
    /// Where it was loaded from.
    pub(crate) path: Option<PathBuf>,
    /// The system it was made on, when it can be had (a loaded model of a built-in or a
    /// file rebuilds it).
    pub(crate) system: Option<Py<PySystem>>,
}

/// A run fitted in this process, kept for `save`.
pub(crate) enum Fitted {
    Bkde(BkdeRun),
    /// A fit with inputs and the system it ran on (its input box is saved).
    Inputs(InputRun, Arc<dyn System>),
}

/// Trains B-KDE (Algorithm 1) with a run configuration: a preset, then a TOML text, then
/// `key=value` overrides, exactly as `bkde run --preset P --config F --set K=V`.
#[pyfunction]
#[pyo3(signature = (system=None, x=None, y=None, *, preset=None, config=None, set=Vec::new(),
    device="cpu", progress=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit_bkde<'py>(
    py: Python<'py>,
    system: Option<Bound<'py, PySystem>>,
    x: Option<PyReadonlyArray2<'py, f64>>,
    y: Option<PyReadonlyArray2<'py, f64>>,
    preset: Option<&str>,
    config: Option<&str>,
    set: Vec<String>,
    device: &str,
    progress: Option<Py<PyAny>>,
) -> PyResult<PyKoopmanModel> {
    let preset = match preset {
        Some(p) => Some(choice::<Preset>(py, p)?),
        None => None,
    };
    let err = |e| to_py(py, e, None);
    let preset = RunConfig::base_preset(preset, config).map_err(err)?;
    let mut cfg = RunConfig::resolve(preset, config, &set).map_err(err)?;
    let stash = system.as_ref().and_then(|s| s.get().stash.clone());
    if let Some(sys) = &system {
        let sys = sys.get();
        // The system's overrides (a built-in's or a file's) are the configuration's keys.
        cfg.dt = sys.options.dt.or(cfg.dt);
        cfg.damping = sys.options.damping.or(cfg.damping);
        cfg.system = sys.spec.clone();
    }
    let d = cfg.system.build(cfg.system_options()).map_err(err)?.dim();
    cfg.data = pairs_arg(py, d, x, y)?;
    cfg.check().map_err(err)?;
    let (compute, gpu) = self::device(py, device)?;
    let watch = Watch::new(progress);
    let run = interruptible(py, stash.as_ref(), &watch, || {
        let env = Env::new(compute.as_ref())
            .with_train(burn_device(gpu.as_deref())?)
            .with_progress(&watch);
        run_bkde(&BkdeConfig::from(cfg.clone()), &env)
    })?;
    if let Some(f) = &run.failure {
        warn(
            py,
            &format!("the run stopped early: {f}; its model is the last one kept"),
        )?;
    }
    let (stable, info) = saved_model(&run);
    let stable = stable.cloned();
    let system = match system {
        Some(s) => Some(s.unbind()),
        None => Some(Py::new(
            py,
            PySystem::built(py, cfg.system.clone(), cfg.system_options())?,
        )?),
    };
    Ok(PyKoopmanModel {
        a: run.model.a.clone(),
        observables: Dictionary::Encoder(run.model.clone()),
        stable,
        b: None,
        info,
        run: Some(Box::new(Fitted::Bkde(run))),
        path: None,
        system,
    })
}

/// Fits a model with inputs `z' = A z + B u` from a learned encoder (`bkde fit-inputs`):
/// KDE with inputs on the system's QMC pairs over state × input (or given triples), then
/// B-KDE with inputs when `varpro_steps > 0`, validated under random input sequences.
#[pyfunction]
#[pyo3(signature = (model, system=None, x=None, u=None, y=None, *, samples=None, raw=true,
    start=0, solver="qr", rcond=None, model_class="linear", varpro_steps=0, edmd_rbf=0,
    stabilize=None, n_val=None,
    steps=None, seed=bkde::experiment::DEFAULT_VALIDATION_SEED, integrator="rk4",
    substeps=None, device="cpu", progress=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit_inputs<'py>(
    py: Python<'py>,
    model: &PyKoopmanModel,
    system: Option<Bound<'py, PySystem>>,
    x: Option<PyReadonlyArray2<'py, f64>>,
    u: Option<PyReadonlyArray2<'py, f64>>,
    y: Option<PyReadonlyArray2<'py, f64>>,
    samples: Option<u64>,
    raw: bool,
    start: u64,
    solver: &str,
    rcond: Option<f64>,
    model_class: &str,
    varpro_steps: usize,
    edmd_rbf: usize,
    stabilize: Option<f64>,
    n_val: Option<usize>,
    steps: Option<usize>,
    seed: u64,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
    progress: Option<Py<PyAny>>,
) -> PyResult<PyKoopmanModel> {
    if model.info.failure.is_some() {
        return Err(PyValueError::new_err("this model comes from a failed run"));
    }
    let system = match system {
        Some(s) => s.unbind(),
        None => match &model.system {
            Some(s) => s.clone_ref(py),
            None => {
                return Err(PyValueError::new_err(
                    "give the system the model was made on",
                ))
            }
        },
    };
    let s = system.get();
    let sys = s.sys.clone();
    let err = |e| to_py(py, e, None);
    let p = bkde::control::check_inputs(sys.as_ref()).map_err(err)?;
    let d = sys.dim();
    let mut config = InputsConfig::new(s.spec.clone(), model.observables.clone());
    config.system_options = s.options;
    config.substeps = substeps;
    config.integrator = choice(py, integrator)?;
    if let Some(n) = samples {
        config.samples = if raw {
            SampleRequest::Raw(n)
        } else {
            SampleRequest::Accepted(n)
        };
    }
    config.halton_start = start;
    config.kde = KdeOptions {
        solver: choice(py, solver)?,
        rcond,
    };
    config.model_class = choice(py, model_class)?;
    config.varpro.steps = varpro_steps;
    config.edmd.rbf = edmd_rbf;
    config.stabilize = stabilize;
    config.n_val = n_val.unwrap_or(config.n_val);
    config.steps = steps.unwrap_or(config.steps);
    config.seed = seed;
    config.data = match (x, u, y) {
        (None, None, None) => None,
        (Some(x), Some(u), Some(y)) => Some(DataFile::Arrays(
            ArrayData::new(
                d,
                p,
                states(&x, d, "x")?,
                states(&u, p, "u")?,
                states(&y, d, "y")?,
            )
            .map_err(err)?,
        )),
        _ => {
            return Err(PyValueError::new_err(
                "give x, u and y together, or none (QMC)",
            ))
        }
    };
    config.check().map_err(err)?;
    Integrator::for_system_or(sys.as_ref(), substeps).map_err(err)?;
    let compute = compute(py, device)?;
    let watch = Watch::new(progress);
    let run = interruptible(py, s.stash(), &watch, || {
        bkde::experiment::inputs::run(&config, &Env::new(compute.as_ref()).with_progress(&watch))
    })?;
    // What `save` will write into model/, so the model here is the one saved.
    let (observables, info) = bkde::report::control::saved_model(&run, sys.as_ref());
    let b = run.kept_method().b().clone();
    Ok(PyKoopmanModel {
        observables,
        a: run.kept_method().method.a.clone(),
        stable: None,
        b: Some(b),
        info,
        run: Some(Box::new(Fitted::Inputs(run, sys))),
        path: None,
        system: Some(system),
    })
}

/// Loads a model directory written by `bkde run` or `KoopmanModel.save` (a run directory,
/// or its `model/`), checked as `bkde predict` checks it. `system` is the system it was
/// made on when `model.json` cannot rebuild it (a system of Python functions).
#[pyfunction]
#[pyo3(signature = (path, system=None))]
pub(crate) fn load_model(
    py: Python<'_>,
    path: PathBuf,
    system: Option<Bound<'_, PySystem>>,
) -> PyResult<PyKoopmanModel> {
    if !path.exists() {
        return Err(PyFileNotFoundError::new_err(format!(
            "{}: no such model or run directory",
            path.display()
        )));
    }
    let p = path.clone();
    let spec = system.as_ref().map(|s| s.get().spec.clone());
    let loaded = detached(py, None, move || {
        bkde::report::model::load_for(&p, spec.as_ref())
    })?;
    let system = match system {
        Some(s) => s.unbind(),
        None => {
            // The plant it was made on (its dt, damping and input box, as model.json
            // records them).
            let options = loaded
                .info
                .system_options()
                .map_err(|e| to_py(py, e, None))?;
            Py::new(
                py,
                PySystem::built(py, loaded.info.system.clone(), options)?,
            )?
        }
    };
    Ok(PyKoopmanModel {
        observables: loaded.observables,
        a: loaded.a,
        stable: loaded.stable,
        b: loaded.b,
        info: loaded.info,
        run: None,
        path: Some(path),
        system: Some(system),
    })
}

impl PyKoopmanModel {
    /// How its inputs enter (`model.json`'s class; linear without inputs).
    pub(crate) fn input_class(&self) -> ModelClass {
        self.info
            .inputs
            .as_ref()
            .map(|i| i.class)
            .unwrap_or_default()
    }
}

#[pymethods]
impl PyKoopmanModel {
    /// `A` (`(d + m) x (d + m)`) in f64.
    #[getter]
    #[allow(non_snake_case)]
    fn A<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        matrix(py, &self.a)
    }

    /// The stable `A` saved beside it (a run with `stabilize`), if any.
    #[getter]
    #[allow(non_snake_case)]
    fn A_stable<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        self.stable.as_ref().map(|a| matrix(py, a)).transpose()
    }

    /// `B` of a model with inputs (`z' = A z + B u`), if any.
    #[getter]
    #[allow(non_snake_case)]
    fn B<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        self.b.as_ref().map(|b| matrix(py, b)).transpose()
    }

    /// The eigenvalues of `A` (real and imaginary parts).
    #[getter]
    fn eigenvalues<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
        eigenvalues(py, &self.a)
    }

    /// `model.json`: the system, the state names, the observables, the method.
    fn info(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.info)
    }

    /// The run's `metrics.json` (a B-KDE run fitted here), else `None`.
    fn metrics(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        match self.run.as_deref() {
            Some(Fitted::Bkde(r)) => to_python(py, &BkdeMetrics::from(r)).map(Some),
            _ => Ok(None),
        }
    }

    /// The run's configuration as TOML (a B-KDE run fitted here), else `None`.
    fn config_toml(&self, py: Python<'_>) -> PyResult<Option<String>> {
        match self.run.as_deref() {
            Some(Fitted::Bkde(r)) => r.config.to_toml().map(Some).map_err(|e| to_py(py, e, None)),
            _ => Ok(None),
        }
    }

    /// Open-loop errors of each method with inputs (`method`, MAE per step), for a fit with
    /// inputs made here.
    fn inputs(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        match self.run.as_deref() {
            Some(Fitted::Inputs(r, _)) => {
                let rows: Vec<serde_json::Value> = r
                    .methods
                    .iter()
                    .map(|m| {
                        let mae: serde_json::Map<String, serde_json::Value> = m
                            .method
                            .mae
                            .iter()
                            .map(|(r, stats)| (r.key().to_string(), serde_json::json!(stats.mean)))
                            .collect();
                        serde_json::json!({
                            "method": m.kind().key(),
                            "train_state_mse": m.diagnostics.train.state_mse,
                            "mae": mae,
                        })
                    })
                    .collect();
                to_python(py, &rows).map(Some)
            }
            _ => Ok(None),
        }
    }

    /// The system the model was made on, when it can be rebuilt.
    #[getter]
    fn system(&self, py: Python<'_>) -> Option<Py<PySystem>> {
        self.system.as_ref().map(|s| s.clone_ref(py))
    }

    /// Whether it is a model with inputs (`B`).
    #[getter]
    fn has_inputs(&self) -> bool {
        self.b.is_some()
    }

    #[getter]
    fn n_observables(&self) -> usize {
        self.observables.dim()
    }

    #[getter]
    fn state_names(&self) -> Vec<String> {
        self.info.state_names.clone()
    }

    #[getter]
    fn path(&self) -> Option<PathBuf> {
        self.path.clone()
    }

    /// The observables `z(x) = [x, g(x)]` of each state (`n x (d + m)`).
    fn lift<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        lift_rows(py, &self.observables, &x)
    }

    /// `steps` steps from each state of `x0` (`n x (steps + 1) x d`), as `bkde predict`
    /// rolls the model out (the same numbers, bit for bit); `stable` rolls out `A_stable`;
    /// a model with inputs takes the input sequences `u` (`n x steps x p`).
    #[pyo3(signature = (x0, steps, rollout="reencode", stable=false, u=None))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        x0: PyReadonlyArray2<'py, f64>,
        steps: usize,
        rollout: &str,
        stable: bool,
        u: Option<PyReadonlyArray3<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        if let Some(u) = u {
            let Some(b) = &self.b else {
                return Err(PyValueError::new_err(
                    "this model has no inputs (no B): predict without u",
                ));
            };
            if stable {
                return Err(PyValueError::new_err("a model with inputs is saved stable already (stabilize): predict without stable"));
            }
            let forcing = Some((b, self.input_class(), u));
            return rollout_rows(py, &self.observables, &x0, &self.a, forcing, steps, rollout);
        }
        if self.b.is_some() {
            return Err(PyValueError::new_err(
                "a model with inputs predicts under inputs: give u (n x steps x p)",
            ));
        }
        let a = match (stable, &self.stable) {
            (false, _) => &self.a,
            (true, Some(a)) => a,
            (true, None) => {
                return Err(PyValueError::new_err(
                    "this model has no stable A (train with stabilize set)",
                ))
            }
        };
        rollout_rows(py, &self.observables, &x0, a, None, steps, rollout)
    }

    /// Writes the run directory `path` as `bkde run --output-dir path` does (config.toml,
    /// metrics.json, the CSVs, figures, model/), atomically; returns where it is.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<PathBuf> {
        let Some(run) = &self.run else {
            return Err(PyValueError::new_err(format!(
                "this model was loaded from {}: it is saved there already",
                self.path
                    .as_deref()
                    .unwrap_or(std::path::Path::new("?"))
                    .display()
            )));
        };
        let committed = detached(py, None, || match run.as_ref() {
            Fitted::Bkde(run) => write_run(run, OutputDir::create(&path, "run")?),
            Fitted::Inputs(run, sys) => {
                write_fit(run, sys.as_ref(), OutputDir::create(&path, "fit-inputs")?)
            }
        })?;
        Ok(committed.path)
    }
}

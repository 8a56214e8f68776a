//! `bkde._bkde`: the Python package's extension module, one more thin front-end on bkde's
//! experiment layer (like the CLI). numpy arrays in and out; the GIL is released during
//! bkde's work and taken back only to call a user's function; bkde's errors become Python
//! exceptions with its messages. The package `bkde` (python/bkde) wraps it in estimators.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use bkde::backend::device::{select as select_device, DeviceChoice};
use bkde::backend::gpu::{GpuContext, GpuOptions, GpuPrecision};
use bkde::backend::Compute;
use bkde::config::{Preset, RunConfig};
use bkde::control::mpc::{closed_loop, Controller, InputModel, InputReference, Mpc, MpcSettings};
use bkde::control::ModelClass;
use bkde::data::{ArrayData, DataFile};
use bkde::encoder::burn_device;
use bkde::experiment::bkde::{run as run_bkde, BkdeRun};
use bkde::experiment::edmd::{fit_model, EdmdConfig, EdmdFit};
use bkde::experiment::inputs::{InputRun, InputsConfig};
use bkde::experiment::{DictionaryArgs, SelectArgs, SwitchArgs};
use bkde::fit::eval::{predict as rollout, Model, Rollout};
use bkde::integrate::{Integrator, RkMethod};
use bkde::kde::{KdeOptions, Solver};
use bkde::observables::dictionary::Dictionary;
use bkde::observables::Observables;
use bkde::report::bkde::{saved_model, write_run};
use bkde::report::control::write_fit;
use bkde::report::metrics::BkdeMetrics;
use bkde::report::model::{Lift, ModelInfo};
use bkde::report::OutputDir;
use bkde::sampling::{sample as draw, SampleRequest};
use bkde::system::{
    BlockFn, DynamicsKind, ExternalSpec, ExternalSystem, Interval, System, SystemKind,
    SystemOptions, SystemSpec,
};
use bkde::util::progress::Progress;
use bkde::Error;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyReadonlyArray2,
    PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::exceptions::{
    PyFileNotFoundError, PyKeyboardInterrupt, PyMemoryError, PyOSError, PyPermissionError,
    PyRuntimeError, PyTypeError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

/// Where a user function's own exception waits while bkde unwinds, to become the cause of
/// the exception bkde raises (or to be raised as it is: a `KeyboardInterrupt`).
type Stash = Arc<Mutex<Option<PyErr>>>;

fn stash_take(stash: &Stash) -> Option<PyErr> {
    stash.lock().unwrap_or_else(|e| e.into_inner()).take()
}

/// bkde's error as the Python exception a user expects: `ValueError` for bad values,
/// shapes and files, `FileNotFoundError` / `PermissionError` / `OSError` for the file
/// system, `MemoryError`, and `RuntimeError` for failures of a run (a user function, the
/// GPU, the linear algebra). A user function's exception is its `__cause__`; a
/// `KeyboardInterrupt` raised in one is raised as it is.
fn to_py(py: Python<'_>, e: Error, stash: Option<&Stash>) -> PyErr {
    let cause = stash.and_then(stash_take);
    if let Some(c) = &cause {
        if c.is_instance_of::<PyKeyboardInterrupt>(py) {
            return c.clone_ref(py);
        }
    }
    let msg = e.to_string();
    let err = match &e {
        Error::Io { err, .. } => match err.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        Error::Memory { .. } => PyMemoryError::new_err(msg),
        Error::External { .. }
        | Error::NoAdapter { .. }
        | Error::Gpu(_)
        | Error::LinearAlgebra(_)
        | Error::Training(_)
        | Error::Plot(_)
        | Error::Json(_) => PyRuntimeError::new_err(msg),
        _ => PyValueError::new_err(msg),
    };
    if let Some(c) = cause {
        err.set_cause(py, Some(c));
    }
    err
}

/// Runs `work` without the GIL; its error as a Python exception.
fn detached<T: Send>(
    py: Python<'_>,
    stash: Option<&Stash>,
    work: impl FnOnce() -> bkde::Result<T> + Send,
) -> PyResult<T> {
    py.detach(work).map_err(|e| to_py(py, e, stash))
}

fn choice<T: std::str::FromStr<Err = Error>>(py: Python<'_>, s: &str) -> PyResult<T> {
    s.parse().map_err(|e| to_py(py, e, None))
}

/// A device: the compute, and the GPU context burn trains on when it is a GPU.
type Device = (Arc<dyn Compute>, Option<Arc<GpuContext>>);

/// The device of a choice, opened once per process: `cpu`, `gpu` or `auto`, with the GPU
/// kernels' precision after a colon (`gpu:f32`; `auto` when not given, as
/// `--gpu-precision`).
fn device(py: Python<'_>, device: &str) -> PyResult<Device> {
    static OPENED: OnceLock<Mutex<Vec<((DeviceChoice, GpuPrecision), Device)>>> = OnceLock::new();
    let (name, precision) = match device.split_once(':') {
        Some((name, precision)) => (name, self::choice(py, precision)?),
        None => (device, GpuPrecision::Auto),
    };
    let choice: DeviceChoice = self::choice(py, name)?;
    let key = (choice, precision);
    let opened = OPENED.get_or_init(Default::default);
    if let Some((_, d)) = opened.lock().unwrap().iter().find(|(k, _)| *k == key) {
        return Ok(d.clone());
    }
    let opts = GpuOptions {
        precision,
        ..GpuOptions::default()
    };
    let selected = detached(py, None, || select_device(choice, &opts))?;
    if let Some(w) = &selected.warning {
        warn(py, w)?;
    }
    let d: Device = (selected.compute, selected.gpu);
    opened.lock().unwrap().push((key, d.clone()));
    Ok(d)
}

/// The compute of a device choice.
fn compute(py: Python<'_>, device: &str) -> PyResult<Arc<dyn Compute>> {
    Ok(self::device(py, device)?.0)
}

/// A Python `UserWarning`.
fn warn(py: Python<'_>, message: &str) -> PyResult<()> {
    py.import("warnings")?.call_method1("warn", (message,))?;
    Ok(())
}

/// A Python callable as a block function: called with `X` (`n x d`, and `U`, `n x p`, when
/// the system has inputs), it must return a float64 array of `n x d` (dynamics) or `n`
/// (energy) values.
struct PyBlockFn {
    func: Py<PyAny>,
    role: &'static str,
    d: usize,
    p: usize,
    /// Values per state returned: `d`, or 1 for the energy (a 1-D array).
    per: usize,
    stash: Stash,
}

impl PyBlockFn {
    fn fail(&self, message: String) -> Error {
        Error::Function(format!("`{}` {message}", self.role))
    }
}

impl BlockFn for PyBlockFn {
    fn call(&self, x: &[f64], u: &[f64], out: &mut [f64]) -> bkde::Result<()> {
        Python::attach(|py| {
            let n = x.len() / self.d;
            let array = |v: &[f64], cols: usize| {
                PyArray1::from_slice(py, v)
                    .reshape([n, cols])
                    .map_err(|e| self.fail(e.to_string()))
            };
            let xa = array(x, self.d)?;
            let args = if self.p > 0 {
                PyTuple::new(py, [xa, array(u, self.p)?])
            } else {
                PyTuple::new(py, [xa])
            }
            .map_err(|e| self.fail(e.to_string()))?;
            let result = match self.func.bind(py).call1(args) {
                Ok(r) => r,
                Err(e) => {
                    let msg = format!("raised {e}");
                    *self.stash.lock().unwrap_or_else(|e| e.into_inner()) = Some(e);
                    return Err(self.fail(msg));
                }
            };
            let Ok(arr) = result.cast::<PyArrayDyn<f64>>() else {
                let what = match result.getattr("dtype") {
                    Ok(dtype) => format!("an array of dtype {dtype}"),
                    Err(_) => format!(
                        "a {}",
                        result
                            .get_type()
                            .name()
                            .map(|n| n.to_string())
                            .unwrap_or_default()
                    ),
                };
                return Err(self.fail(format!(
                    "returned {what} (expected a numpy array of float64)"
                )));
            };
            let expected: Vec<usize> = if self.per == 1 {
                vec![n]
            } else {
                vec![n, self.per]
            };
            if arr.shape() != expected.as_slice() {
                return Err(self.fail(format!(
                    "returned shape {:?} for {n} states (expected {:?})",
                    arr.shape(),
                    expected
                )));
            }
            let view = arr.readonly();
            for (o, v) in out.iter_mut().zip(view.as_array().iter()) {
                *o = *v;
            }
            Ok(())
        })
    }
}

/// A dynamical system: a built-in, a system file, or Python functions.
#[pyclass(name = "System", module = "bkde._bkde", frozen)]
struct PySystem {
    spec: SystemSpec,
    options: SystemOptions,
    sys: Arc<dyn System>,
    /// The exceptions of its Python functions.
    stash: Option<Stash>,
}

impl PySystem {
    fn built(py: Python<'_>, spec: SystemSpec, options: SystemOptions) -> PyResult<Self> {
        let sys: Arc<dyn System> = Arc::from(spec.build(options).map_err(|e| to_py(py, e, None))?);
        Ok(Self {
            spec,
            options,
            sys,
            stash: None,
        })
    }

    fn stash(&self) -> Option<&Stash> {
        self.stash.as_ref()
    }
}

/// `(lo, hi)` pairs from any array-like of shape `(n, 2)`: a list of tuples or of lists,
/// a NumPy array (read through `numpy.asarray(..., float64)`).
fn pairs(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<(f64, f64)>> {
    let py = obj.py();
    let shape_error = || {
        PyValueError::new_err(format!(
            "{what}: expected (lo, hi) pairs, an array-like of shape (n, 2)"
        ))
    };
    let arr = py
        .import("numpy")?
        .call_method1("asarray", (obj, "float64"))
        .map_err(|_| shape_error())?;
    if arr.getattr("ndim")?.extract::<usize>()? == 1
        && arr.getattr("size")?.extract::<usize>()? == 0
    {
        return Ok(Vec::new());
    }
    let arr: PyReadonlyArray2<'_, f64> = arr.extract().map_err(|_| shape_error())?;
    let view = arr.as_array();
    if view.ncols() != 2 {
        return Err(shape_error());
    }
    Ok(view.rows().into_iter().map(|r| (r[0], r[1])).collect())
}

/// Finite `(lo, hi)` pairs as intervals (their order is checked where they are used).
fn intervals(what: &str, v: Vec<(f64, f64)>) -> PyResult<Vec<Interval>> {
    if v.iter().any(|(lo, hi)| !(lo.is_finite() && hi.is_finite())) {
        return Err(PyValueError::new_err(format!(
            "{what}: bounds must be finite"
        )));
    }
    Ok(v.into_iter()
        .map(|(lo, hi)| Interval::new(lo, hi))
        .collect())
}

fn callable(py: Python<'_>, role: &str, f: &Option<Py<PyAny>>) -> PyResult<()> {
    match f {
        Some(f) if !f.bind(py).is_callable() => {
            Err(PyTypeError::new_err(format!("{role} must be callable")))
        }
        _ => Ok(()),
    }
}

#[pymethods]
impl PySystem {
    /// A built-in system (`pendulum`, `cable3`) with optional overrides.
    #[staticmethod]
    #[pyo3(signature = (name, *, dt=None, damping=None, u_max=None))]
    fn builtin(
        py: Python<'_>,
        name: &str,
        dt: Option<f64>,
        damping: Option<f64>,
        u_max: Option<f64>,
    ) -> PyResult<Self> {
        let kind: SystemKind = choice(py, name)?;
        Self::built(py, kind.into(), SystemOptions { dt, damping, u_max })
    }

    /// A system file (`systems/*.toml`, or a user's), compiled.
    #[staticmethod]
    #[pyo3(signature = (path, *, dt=None, damping=None))]
    fn from_toml(
        py: Python<'_>,
        path: std::path::PathBuf,
        dt: Option<f64>,
        damping: Option<f64>,
    ) -> PyResult<Self> {
        if !path.is_file() {
            return Err(PyFileNotFoundError::new_err(format!(
                "{}: no such system file",
                path.display()
            )));
        }
        let options = SystemOptions {
            dt,
            damping,
            u_max: None,
        };
        Self::built(py, SystemSpec::File(path), options)
    }

    /// A system of Python functions (see the package's `System.from_function`).
    #[staticmethod]
    #[pyo3(signature = (*, states, bounds, dt, flow_map=None, rhs=None, energy=None, h_max=None,
        inputs=None, input_bounds=None, substeps=10, block_size=4096, name="python".to_string()))]
    #[allow(clippy::too_many_arguments)]
    fn from_function(
        py: Python<'_>,
        states: Vec<String>,
        bounds: Bound<'_, PyAny>,
        dt: f64,
        flow_map: Option<Py<PyAny>>,
        rhs: Option<Py<PyAny>>,
        energy: Option<Py<PyAny>>,
        h_max: Option<f64>,
        inputs: Option<Vec<String>>,
        input_bounds: Option<Bound<'_, PyAny>>,
        substeps: usize,
        block_size: usize,
        name: String,
    ) -> PyResult<Self> {
        callable(py, "flow_map", &flow_map)?;
        callable(py, "rhs", &rhs)?;
        callable(py, "energy", &energy)?;
        let input_names = inputs.unwrap_or_default();
        let spec = ExternalSpec {
            name,
            bounds: intervals("bounds", pairs("bounds", &bounds)?)?,
            input_bounds: intervals(
                "input_bounds",
                match &input_bounds {
                    Some(b) => pairs("input_bounds", b)?,
                    None => Vec::new(),
                },
            )?,
            input_names,
            dt,
            h_max,
            substeps,
            block: block_size,
            state_names: states,
        };
        let (d, p) = (spec.state_names.len(), spec.input_names.len());
        let stash: Stash = Arc::default();
        let wrap = |func: Py<PyAny>, role, per| -> Box<dyn BlockFn> {
            Box::new(PyBlockFn {
                func,
                role,
                d,
                p,
                per,
                stash: stash.clone(),
            })
        };
        let dynamics = match (flow_map, rhs) {
            (Some(_), Some(_)) => return Err(PyValueError::new_err(
                "give a flow_map (the simulator's step) or an rhs (bkde integrates it), not both",
            )),
            (Some(f), None) => Some((DynamicsKind::FlowMap, wrap(f, "flow_map", d))),
            (None, Some(f)) => Some((DynamicsKind::Rhs, wrap(f, "rhs", d))),
            (None, None) => None,
        };
        // The energy takes the states only.
        let energy = energy.map(|f| -> Box<dyn BlockFn> {
            Box::new(PyBlockFn {
                func: f,
                role: "energy",
                d,
                p: 0,
                per: 1,
                stash: stash.clone(),
            })
        });
        let ext = ExternalSystem::new(spec, dynamics, energy).map_err(|e| to_py(py, e, None))?;
        Ok(Self {
            spec: SystemSpec::External(ext.clone()),
            options: SystemOptions::default(),
            sys: Arc::new(ext),
            stash: Some(stash),
        })
    }

    /// `builtin`, `file` or `function`.
    #[getter]
    fn kind(&self) -> &'static str {
        match self.spec {
            SystemSpec::Builtin(_) => "builtin",
            SystemSpec::File(_) => "file",
            SystemSpec::External(_) => "function",
        }
    }

    #[getter]
    fn name(&self) -> &'static str {
        self.sys.name()
    }

    #[getter]
    fn state_names(&self) -> Vec<&'static str> {
        self.sys.state_names().to_vec()
    }

    #[getter]
    fn input_names(&self) -> Vec<&'static str> {
        self.sys.input_names().to_vec()
    }

    #[getter]
    fn dim(&self) -> usize {
        self.sys.dim()
    }

    #[getter]
    fn n_inputs(&self) -> usize {
        self.sys.input_dim()
    }

    #[getter]
    fn dt(&self) -> f64 {
        self.sys.dt()
    }

    #[getter]
    fn h_max(&self) -> f64 {
        self.sys.h_max()
    }

    #[getter]
    fn substeps(&self) -> usize {
        self.sys.default_substeps()
    }

    #[getter]
    fn has_dynamics(&self) -> bool {
        self.sys.has_dynamics()
    }

    /// The sampling box, `[(lo, hi), ...]` per state.
    #[getter]
    fn bounds(&self) -> Vec<(f64, f64)> {
        self.sys.bounds().iter().map(|b| (b.lo, b.hi)).collect()
    }

    #[getter]
    fn input_bounds(&self) -> Vec<(f64, f64)> {
        self.sys
            .input_bounds()
            .iter()
            .map(|b| (b.lo, b.hi))
            .collect()
    }

    /// The system's parameters as JSON (what metrics record).
    fn params_json(&self) -> String {
        self.sys.params().to_string()
    }

    /// `H(x)` of each state of `x` (`n x d`).
    fn energy<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let x = states(&x, self.sys.dim(), "x")?;
        let sys = self.sys.clone();
        let h = detached(py, self.stash(), move || {
            let mut h = vec![0.0; x.len() / sys.dim()];
            sys.energies(&x, &mut h)?;
            Ok(h)
        })?;
        Ok(h.into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        format!(
            "System({:?}, kind={:?}, states={:?}, inputs={:?}, dt={})",
            self.spec.to_string(),
            self.kind(),
            self.sys.state_names(),
            self.sys.input_names(),
            self.sys.dt()
        )
    }
}

/// The rows of a C-contiguous `n x cols` float64 array, copied out (the GIL is released
/// after).
fn states(a: &PyReadonlyArray2<'_, f64>, cols: usize, what: &str) -> PyResult<Vec<f64>> {
    let shape = a.shape();
    if shape[1] != cols {
        return Err(PyValueError::new_err(format!(
            "{what} has {} columns; the system has {cols}",
            shape[1]
        )));
    }
    Ok(a.as_array().iter().copied().collect())
}

/// An integrator for `sys`: `substeps` (default: the system's) of `method`.
fn integrator(
    py: Python<'_>,
    sys: &dyn System,
    method: &str,
    substeps: Option<usize>,
) -> PyResult<Integrator> {
    let method: RkMethod = choice(py, method)?;
    let i = Integrator::for_system_or(sys, substeps).map_err(|e| to_py(py, e, None))?;
    Ok(i.with_method(method))
}

/// `z(x)` of each state of `x` (`n x m`) by `obs`, without the GIL.
fn lift_rows<'py>(
    py: Python<'py>,
    obs: &dyn Observables,
    x: &PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (d, m) = (obs.state_dim(), obs.dim());
    let xs = states(x, d, "x")?;
    let n = xs.len() / d;
    let z = detached(py, None, || {
        let mut z = vec![0.0; n * m];
        obs.lift_batch(&xs, &mut z)?;
        Ok(z)
    })?;
    z.into_pyarray(py).reshape([n, m])
}

/// The input matrix, its class and the input sequences (`n x steps x p`) of a rollout with
/// inputs.
type Forcing<'a, 'py> = Option<(
    &'a nalgebra::DMatrix<f64>,
    ModelClass,
    PyReadonlyArray3<'py, f64>,
)>;

/// The rollout of `A` (with `forcing`'s inputs, whose sequences then set the steps; else
/// `steps`) lifted by `obs` from each state of `x0`, as bkde's one rollout makes it:
/// `(n, steps + 1, d)`, without the GIL.
fn rollout_rows<'py>(
    py: Python<'py>,
    obs: &dyn Observables,
    x0: &PyReadonlyArray2<'py, f64>,
    a: &nalgebra::DMatrix<f64>,
    forcing: Forcing<'_, 'py>,
    steps: usize,
    rollout: &str,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let how: Rollout = choice(py, rollout)?;
    let d = obs.state_dim();
    let xs = states(x0, d, "x0")?;
    let n = xs.len() / d;
    let (inputs, steps) = match forcing {
        None => (None, steps),
        Some((b, class, u)) => {
            let p = class.inputs(obs.dim(), b.ncols()).unwrap_or(0);
            let us = sequences(&u, n, p)?;
            (Some((b, class, us)), u.shape()[1])
        }
    };
    let traj = detached(py, None, || {
        let model = match &inputs {
            None => Model::autonomous(a),
            Some((b, class, us)) => {
                let inputs = bkde::fit::eval::Inputs::PerTrajectory { values: us, steps };
                Model::of_class(a, b, inputs, *class)
            }
        };
        let traj = self::rollout(model, obs, &xs, steps, how)?;
        // As `bkde predict` refuses to write a diverged rollout (a model whose A was
        // scaled by 1e200 gave NaN here in silence).
        if let Some((j, t)) =
            bkde::integrate::trajectory::first_non_finite(traj.as_slice(), d, steps + 1)
        {
            return Err(bkde::Error::NonFinite {
                context: format!("trajectory {j} at step {t} (the rollout diverged)"),
            });
        }
        Ok(traj)
    })?;
    traj.into_vec().into_pyarray(py).reshape([n, steps + 1, d])
}

/// Halton samples of the system's region (`n x d`).
#[pyfunction]
#[pyo3(signature = (system, n, *, raw=false, start=0, device="cpu"))]
fn sample<'py>(
    py: Python<'py>,
    system: &PySystem,
    n: u64,
    raw: bool,
    start: u64,
    device: &str,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let compute = compute(py, device)?;
    let sys = system.sys.clone();
    let request = if raw {
        SampleRequest::Raw(n)
    } else {
        SampleRequest::Accepted(n)
    };
    let set = detached(py, system.stash(), move || {
        draw(compute.as_ref(), sys.as_ref(), request, start, &|_| {})
    })?;
    let d = set.dim;
    let rows = set.len();
    set.states.into_pyarray(py).reshape([rows, d])
}

/// The flow map `F(x)` (or `F(x, u)`) of each state (`n x d`).
#[pyfunction]
#[pyo3(signature = (system, x, u=None, *, integrator="rk4", substeps=None, device="cpu"))]
fn flow_map<'py>(
    py: Python<'py>,
    system: &PySystem,
    x: PyReadonlyArray2<'py, f64>,
    u: Option<PyReadonlyArray2<'py, f64>>,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let sys = system.sys.clone();
    let n = x.shape()[0];
    let xs = states(&x, sys.dim(), "x")?;
    let us = u
        .map(|u| {
            if u.shape()[0] != n {
                return Err(PyValueError::new_err(format!(
                    "u has {} rows for {n} states",
                    u.shape()[0]
                )));
            }
            states(&u, sys.input_dim(), "u")
        })
        .transpose()?;
    let integ = self::integrator(py, sys.as_ref(), integrator, substeps)?;
    let compute = compute(py, device)?;
    let y = detached(py, system.stash(), move || match us {
        None => compute.flow_map(sys.as_ref(), &integ, &xs),
        Some(us) => compute.forced_flow_map(sys.as_ref(), &integ, &xs, &us),
    })?;
    let d = system.sys.dim();
    y.into_pyarray(py).reshape([n, d])
}

/// Trajectories of `steps` steps from each state of `x0` (`n x (steps + 1) x d`), under
/// input sequences `u` (`n x steps x p`) when given.
#[pyfunction]
#[pyo3(signature = (system, x0, steps, u=None, *, integrator="rk4", substeps=None, device="cpu"))]
#[allow(clippy::too_many_arguments)]
fn simulate<'py>(
    py: Python<'py>,
    system: &PySystem,
    x0: PyReadonlyArray2<'py, f64>,
    steps: usize,
    u: Option<PyReadonlyArray3<'py, f64>>,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let sys = system.sys.clone();
    let (n, d, p) = (x0.shape()[0], sys.dim(), sys.input_dim());
    let xs = states(&x0, d, "x0")?;
    let us = match u {
        None => None,
        Some(u) => {
            if u.shape() != [n, steps, p] {
                return Err(PyValueError::new_err(format!(
                    "u has shape {:?}; expected ({n}, {steps}, {p}): an input per state, step and input",
                    u.shape()
                )));
            }
            Some(u.as_array().iter().copied().collect::<Vec<f64>>())
        }
    };
    let integ = self::integrator(py, sys.as_ref(), integrator, substeps)?;
    let compute = compute(py, device)?;
    let traj = detached(py, system.stash(), move || match us {
        None => compute.trajectories(sys.as_ref(), &integ, &xs, steps),
        Some(us) => integ.forced_trajectories(sys.as_ref(), &xs, &us, steps),
    })?;
    traj.into_vec().into_pyarray(py).reshape([n, steps + 1, d])
}

/// The unwinding payload of an interrupted fit ([`Watch`]).
struct Interrupted;

/// How often the thread waiting for a fit asks Python for pending signals.
const SIGNAL_POLL: Duration = Duration::from_millis(20);

/// The stack of a fit's thread: a main thread's (8 MiB), not a spawned thread's 2 MiB, so
/// a fit runs as it would on the calling thread.
const FIT_STACK_BYTES: usize = 8 << 20;

/// The progress of a fit run from Python: reported to a callable `callback(phase, done,
/// total)` at most every 0.1 s within a phase (when there is one), and a watch for Ctrl-C.
/// The fit runs on a thread of its own while the calling thread waits and asks Python for
/// pending signals ([`interruptible`]); a `KeyboardInterrupt` raises the `interrupted`
/// flag, and the fit's next report, from whichever thread (bkde's experiments report
/// between blocks, epochs and stages, some of them from pool threads), unwinds it to
/// [`interruptible`], which raises the interrupt. The fits write no files, so nothing is
/// left half-written.
struct Watch {
    callback: Option<Py<PyAny>>,
    phase: Mutex<(String, Option<u64>, Instant)>,
    /// Set by the waiting thread when Python raised on a signal; `error` holds the raise.
    interrupted: AtomicBool,
    /// The callback's exception (raised after the fit), or the interrupt.
    error: Mutex<Option<PyErr>>,
}

impl Watch {
    fn new(callback: Option<Py<PyAny>>) -> Self {
        Self {
            callback,
            phase: Mutex::new((String::new(), None, Instant::now())),
            interrupted: AtomicBool::new(false),
            error: Mutex::new(None),
        }
    }

    /// Called by the waiting thread with what Python's signal handler raised.
    fn interrupt(&self, e: PyErr) {
        *self.error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
        self.interrupted.store(true, Ordering::SeqCst);
    }

    fn call(&self, phase: &str, done: u64, total: Option<u64>) {
        if let Some(cb) = &self.callback {
            Python::attach(|py| {
                if let Err(e) = cb.bind(py).call1((phase, done, total)) {
                    self.error.lock().unwrap().get_or_insert(e);
                }
            })
        }
        self.poll();
    }

    /// Unwinds with [`Interrupted`] once the waiting thread has seen a signal handler raise
    /// (a `KeyboardInterrupt`, or another handler's exception). Any thread may call it.
    fn poll(&self) {
        if self.interrupted.load(Ordering::SeqCst) {
            std::panic::resume_unwind(Box::new(Interrupted));
        }
    }

    /// The callback's exception or the interrupt, if any.
    fn take_error(&self) -> Option<PyErr> {
        self.error.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

impl Progress for Watch {
    fn begin(&self, phase: &str, total: Option<u64>) {
        *self.phase.lock().unwrap() = (phase.to_string(), total, Instant::now());
        self.call(phase, 0, total);
    }

    fn advance(&self, done: u64) {
        let (phase, total) = {
            let mut p = self.phase.lock().unwrap();
            if p.2.elapsed() < Duration::from_millis(100) {
                drop(p);
                self.poll();
                return;
            }
            p.2 = Instant::now();
            (p.0.clone(), p.1)
        };
        self.call(&phase, done, total);
    }

    fn finish(&self) {
        let (phase, total) = {
            let p = self.phase.lock().unwrap();
            (p.0.clone(), p.1)
        };
        self.call(&phase, total.unwrap_or(1), total);
    }

    fn message(&self, _msg: &str) {
        self.poll();
    }
}

/// Runs a fit without the GIL, watched by `watch`: a `KeyboardInterrupt` while it runs is
/// raised as it is, a callback's exception after it, bkde's error as a Python exception.
///
/// The work runs on a thread of its own (with a main thread's stack); this thread waits
/// for it and asks Python for pending signals every [`SIGNAL_POLL`], so a Ctrl-C is seen
/// whichever thread the fit reports from. Python runs signal handlers on its main thread
/// only: a fit called from another Python thread is not interrupted, as a `time.sleep`
/// there is not.
fn interruptible<T: Send>(
    py: Python<'_>,
    stash: Option<&Stash>,
    watch: &Watch,
    work: impl FnOnce() -> bkde::Result<T> + Send,
) -> PyResult<T> {
    let result = py.detach(|| {
        let waiter = std::thread::current();
        std::thread::scope(|scope| {
            let worker = std::thread::Builder::new()
                .name("bkde-fit".into())
                .stack_size(FIT_STACK_BYTES)
                .spawn_scoped(scope, move || {
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work));
                    waiter.unpark();
                    r
                })?;
            while !worker.is_finished() {
                std::thread::park_timeout(SIGNAL_POLL);
                if !watch.interrupted.load(Ordering::SeqCst) {
                    if let Some(e) = Python::attach(|py| py.check_signals().err()) {
                        watch.interrupt(e);
                    }
                }
            }
            // The work's own panics were caught inside it.
            Ok::<_, std::io::Error>(worker.join().unwrap_or_else(|p| Err(p)))
        })
    });
    let result = result
        .map_err(|e| PyRuntimeError::new_err(format!("could not start the fit's thread: {e}")))?;
    match result {
        Ok(Ok(v)) => match watch.take_error() {
            Some(e) => Err(e),
            None => Ok(v),
        },
        Ok(Err(e)) => Err(to_py(py, e, stash)),
        Err(payload) if payload.is::<Interrupted>() => Err(watch
            .take_error()
            .unwrap_or_else(|| PyKeyboardInterrupt::new_err("interrupted"))),
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

/// A fitted EDMD / KDE model with a fixed dictionary.
#[pyclass(name = "EdmdModel", module = "bkde._bkde", frozen)]
struct PyEdmdModel {
    fit: EdmdFit,
    system: Py<PySystem>,
}

fn matrix<'py>(py: Python<'py>, m: &nalgebra::DMatrix<f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (r, c) = m.shape();
    let rows: Vec<f64> = (0..r)
        .flat_map(|i| (0..c).map(move |j| m[(i, j)]))
        .collect();
    rows.into_pyarray(py).reshape([r, c])
}

/// The dictionary keywords mapped onto the experiment layer's [`DictionaryArgs`], as
/// `bkde edmd`'s flags are: the defaults, the checks and the selection's grid are its.
#[allow(clippy::too_many_arguments)]
fn dictionary_args(
    py: Python<'_>,
    kind: &str,
    n_rbf: usize,
    width_factor: f64,
    width: Option<f64>,
    centres: Option<Vec<f64>>,
    degree: usize,
    index_set: &str,
    angles: Vec<usize>,
    switch_form: Option<&str>,
    switch_times: Option<usize>,
    switch_degree: Option<usize>,
) -> PyResult<DictionaryArgs> {
    Ok(DictionaryArgs {
        kind: choice(py, kind)?,
        rbf: n_rbf,
        rbf_centres: centres,
        rbf_width: width,
        rbf_width_factor: width_factor,
        degree,
        index_set: choice(py, index_set)?,
        angles,
        switch: SwitchArgs {
            form: switch_form.map(|f| choice(py, f)).transpose()?,
            times: switch_times,
            degree: switch_degree,
        },
        encoder: None,
        select: None,
    })
}

/// The training pairs `x -> y` (`d` states each) as data, or none (QMC pairs).
fn pairs_arg(
    py: Python<'_>,
    d: usize,
    x: Option<PyReadonlyArray2<'_, f64>>,
    y: Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<Option<DataFile>> {
    match (x, y) {
        (None, None) => Ok(None),
        (Some(x), Some(y)) => {
            if x.shape() != y.shape() {
                return Err(PyValueError::new_err(format!(
                    "x has shape {:?} and y {:?}: one next state per state",
                    x.shape(),
                    y.shape()
                )));
            }
            let data = ArrayData::new(d, 0, states(&x, d, "x")?, Vec::new(), states(&y, d, "y")?)
                .map_err(|e| to_py(py, e, None))?;
            Ok(Some(DataFile::Arrays(data)))
        }
        _ => Err(PyValueError::new_err(
            "give both x and y (pairs), or neither (QMC)",
        )),
    }
}

/// Fits EDMD with a fixed dictionary on the system's QMC pairs, or on the pairs `x -> y`.
#[pyfunction]
#[pyo3(signature = (system, x=None, y=None, *, dictionary="rbf",
    n_rbf=bkde::experiment::DEFAULT_RBF_COUNT, width_factor=bkde::observables::DEFAULT_WIDTH_FACTOR,
    width=None, centres=None, degree=bkde::experiment::DEFAULT_DEGREE, index_set="total",
    angles=Vec::new(), solver="qr", rcond=None, select=false, select_degrees=None,
    select_rbf=None, select_union=None, select_rcond=None, encoder=None, encoder_seed=0,
    train_steps=0, train_lr=1e-2, switch_form=None, switch_times=None, switch_degree=None,
    samples=None, raw=true, start=0, integrator="rk4", substeps=None, device="cpu",
    progress=None))]
#[allow(clippy::too_many_arguments)]
fn fit_edmd<'py>(
    py: Python<'py>,
    system: Bound<'py, PySystem>,
    x: Option<PyReadonlyArray2<'py, f64>>,
    y: Option<PyReadonlyArray2<'py, f64>>,
    dictionary: &str,
    n_rbf: usize,
    width_factor: f64,
    width: Option<f64>,
    centres: Option<PyReadonlyArray2<'py, f64>>,
    degree: usize,
    index_set: &str,
    angles: Vec<usize>,
    solver: &str,
    rcond: Option<f64>,
    select: bool,
    select_degrees: Option<Vec<usize>>,
    select_rbf: Option<Vec<usize>>,
    select_union: Option<Vec<(usize, usize)>>,
    select_rcond: Option<Vec<f64>>,
    encoder: Option<Vec<usize>>,
    encoder_seed: u64,
    train_steps: usize,
    train_lr: f64,
    switch_form: Option<&str>,
    switch_times: Option<usize>,
    switch_degree: Option<usize>,
    samples: Option<u64>,
    raw: bool,
    start: u64,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
    progress: Option<Py<PyAny>>,
) -> PyResult<PyEdmdModel> {
    let sys_ref = system.get();
    let sys = sys_ref.sys.clone();
    let d = sys.dim();
    let mut config = EdmdConfig::new(sys_ref.spec.clone());
    config.system_options = sys_ref.options;
    config.substeps = substeps;
    config.integrator = choice(py, integrator)?;
    config.halton_start = start;
    if let Some(n) = samples {
        config.samples = if raw {
            SampleRequest::Raw(n)
        } else {
            SampleRequest::Accepted(n)
        };
    }
    let centres = centres.map(|c| states(&c, d, "centres")).transpose()?;
    let mut args = dictionary_args(
        py,
        dictionary,
        n_rbf,
        width_factor,
        width,
        centres,
        degree,
        index_set,
        angles,
        switch_form,
        switch_times,
        switch_degree,
    )?;
    args.select = select.then_some(SelectArgs {
        degrees: select_degrees,
        rbf: select_rbf,
        unions: select_union,
        rconds: select_rcond,
    });
    args.encoder = encoder.map(|hidden| bkde::experiment::EncoderSpec {
        hidden,
        seed: encoder_seed,
    });
    let chosen = args
        .into_spec(sys.as_ref())
        .map_err(|e| to_py(py, e, None))?;
    config.dictionary = chosen.dictionary;
    config.select = chosen.select;
    config.kde = KdeOptions {
        solver: choice::<Solver>(py, solver)?,
        rcond,
    };
    config.train = bkde::config::VarproConfig {
        steps: train_steps,
        lr: train_lr,
        ..Default::default()
    };
    config.train.validate().map_err(|e| to_py(py, e, None))?;
    config.data = pairs_arg(py, d, x, y)?;
    let compute = compute(py, device)?;
    let watch = Watch::new(progress);
    let fit = interruptible(py, sys_ref.stash(), &watch, || {
        fit_model(&config, compute.as_ref(), &watch)
    })?;
    Ok(PyEdmdModel {
        fit,
        system: system.unbind(),
    })
}

#[pymethods]
impl PyEdmdModel {
    /// Writes the directory `path` (`model/`: the dictionary and `A`; `config.json`: the
    /// configuration fitted), atomically, as `bkde edmd` writes its `model/`: `bkde predict
    /// --model path`, `bkde fit-inputs` and `bkde.load` read it. Returns where it is.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<PathBuf> {
        let s = self.system.get();
        let info = ModelInfo::of_dictionary(
            s.spec.clone(),
            s.sys.params(),
            s.sys.state_names().iter().map(|n| n.to_string()).collect(),
            self.fit.dictionary.dim(),
            "edmd",
        );
        let fit = &self.fit;
        let committed = detached(py, None, || {
            bkde::report::write_model_only(
                OutputDir::create(&path, "edmd")?,
                &fit.config,
                Lift::Dictionary(&fit.dictionary),
                &fit.model.a,
                None,
                &info,
            )
        })?;
        Ok(committed.path)
    }

    /// `A` (`m x m`): `z(x_{t+1}) ≈ A z(x_t)`, the state first in `z`.
    #[getter]
    #[allow(non_snake_case)]
    fn A<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        matrix(py, &self.fit.model.a)
    }

    /// The eigenvalues of `A` (complex).
    #[getter]
    fn eigenvalues<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
        eigenvalues(py, &self.fit.model.a)
    }

    /// The solve's diagnostics (JSON): rank, cut-off, condition, training error.
    fn diagnostics_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.fit.model.diagnostics)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// The selection's table and choice (JSON), when it ran.
    fn selection_json(&self) -> PyResult<Option<String>> {
        self.fit
            .selection
            .as_ref()
            .map(serde_json::to_string)
            .transpose()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// The training of the dictionary's parameters (JSON), when it ran.
    fn training_json(&self) -> PyResult<Option<String>> {
        self.fit
            .training
            .as_ref()
            .map(serde_json::to_string)
            .transpose()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// The configuration fitted (JSON), with a selection's choice.
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.fit.config).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Seconds per stage (JSON).
    fn timings_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.fit.timings).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// The dictionary, e.g. `rbf 100 x4`.
    #[getter]
    fn dictionary(&self) -> String {
        self.fit.config.dictionary.label()
    }

    #[getter]
    fn n_observables(&self) -> usize {
        self.fit.dictionary.dim()
    }

    #[getter]
    fn n_samples(&self) -> usize {
        self.fit.n_samples
    }

    #[getter]
    fn system(&self, py: Python<'_>) -> Py<PySystem> {
        self.system.clone_ref(py)
    }

    /// The observables `z(x)` of each state (`n x m`).
    fn lift<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        lift_rows(py, &self.fit.dictionary, &x)
    }

    /// `steps` steps from each state of `x0` (`n x (steps + 1) x d`): `reencode` lifts
    /// every predicted state again (the paper's evaluation), `linear` is `z_t = A^t z(x_0)`.
    #[pyo3(signature = (x0, steps, rollout="reencode"))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        x0: PyReadonlyArray2<'py, f64>,
        steps: usize,
        rollout: &str,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        rollout_rows(
            py,
            &self.fit.dictionary,
            &x0,
            &self.fit.model.a,
            None,
            steps,
            rollout,
        )
    }
}

/// A saved kind of Koopman model: a B-KDE run or a fit with inputs made here
/// ([`fit_bkde`], [`fit_inputs`]), or a model directory loaded from disk ([`load_model`]),
/// whose observables are an encoder or a fixed dictionary.
#[pyclass(name = "KoopmanModel", module = "bkde._bkde", frozen)]
struct PyKoopmanModel {
    /// The observables: an encoder ([`Dictionary::Encoder`]) or a fixed dictionary (a
    /// loaded model of `bkde edmd`, a fit with inputs on one).
    observables: Dictionary,
    a: nalgebra::DMatrix<f64>,
    stable: Option<nalgebra::DMatrix<f64>>,
    b: Option<nalgebra::DMatrix<f64>>,
    info: ModelInfo,
    /// The whole run, for `save`, when it was fitted here.
    run: Option<Box<Fitted>>,
    /// Where it was loaded from.
    path: Option<PathBuf>,
    /// The system it was made on, when it can be had (a loaded model of a built-in or a
    /// file rebuilds it).
    system: Option<Py<PySystem>>,
}

/// A run fitted in this process, kept for `save`.
enum Fitted {
    Bkde(BkdeRun),
    /// A fit with inputs and the system it ran on (its input box is saved).
    Inputs(InputRun, Arc<dyn System>),
}

/// The JSON of a serialisable value.
fn json(v: &impl serde::Serialize) -> PyResult<String> {
    serde_json::to_string(v).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// Trains B-KDE (Algorithm 1) with a run configuration: a preset, then a TOML text, then
/// `key=value` overrides, exactly as `bkde run --preset P --config F --set K=V`.
#[pyfunction]
#[pyo3(signature = (system=None, x=None, y=None, *, preset=None, config=None, set=Vec::new(),
    device="cpu", progress=None))]
#[allow(clippy::too_many_arguments)]
fn fit_bkde<'py>(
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
    cfg.validate().map_err(err)?;
    let (compute, gpu) = self::device(py, device)?;
    let watch = Watch::new(progress);
    let run = interruptible(py, stash.as_ref(), &watch, || {
        let train = burn_device(gpu.as_deref())?;
        run_bkde(&cfg, compute.as_ref(), &train, None, None, &watch)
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

/// Input sequences `n x steps x p` as values (`[trajectory][step][input]`).
fn sequences(u: &PyReadonlyArray3<'_, f64>, n: usize, p: usize) -> PyResult<Vec<f64>> {
    let shape = u.shape();
    if shape[0] != n || shape[2] != p {
        return Err(PyValueError::new_err(format!(
            "u has shape {shape:?}; expected ({n}, steps, {p})"
        )));
    }
    Ok(u.as_array().iter().copied().collect())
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
fn fit_inputs<'py>(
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
    let mut config = InputsConfig::new(&s.spec);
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
    config.validate().map_err(err)?;
    let integ = self::integrator(py, sys.as_ref(), integrator, substeps)?;
    let compute = compute(py, device)?;
    let watch = Watch::new(progress);
    let (spec, start) = (s.spec.clone(), &model.observables);
    let run = interruptible(py, s.stash(), &watch, || {
        bkde::experiment::inputs::run(
            compute.as_ref(),
            sys.as_ref(),
            spec,
            &integ,
            start,
            &config,
            &watch,
        )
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
fn load_model(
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
    fn input_class(&self) -> ModelClass {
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

    /// `model.json`: the system, the state names, the architecture, the method.
    fn info_json(&self) -> PyResult<String> {
        json(&self.info)
    }

    /// The run's `metrics.json` (a B-KDE run fitted here), else `None`.
    fn metrics_json(&self) -> PyResult<Option<String>> {
        match self.run.as_deref() {
            Some(Fitted::Bkde(r)) => json(&BkdeMetrics::from(r)).map(Some),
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

    /// Open-loop errors of each method with inputs (JSON: `method`, MAE per step), for a
    /// fit with inputs made here.
    fn inputs_json(&self) -> PyResult<Option<String>> {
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
                json(&rows).map(Some)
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

/// The eigenvalues of `a` (real and imaginary parts).
fn eigenvalues<'py>(
    py: Python<'py>,
    a: &nalgebra::DMatrix<f64>,
) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
    let a = a.clone();
    let ev = py.detach(move || a.complex_eigenvalues());
    let re: Vec<f64> = ev.iter().map(|c| c.re).collect();
    let im: Vec<f64> = ev.iter().map(|c| c.im).collect();
    Ok((re.into_pyarray(py), im.into_pyarray(py)))
}

/// A fitted model with inputs `z' = A z + B u` and its fixed dictionary (EDMD with
/// inputs, on QMC pairs over state × input or given triples).
#[pyclass(name = "InputModel", module = "bkde._bkde", frozen)]
struct PyInputModel {
    a: nalgebra::DMatrix<f64>,
    /// `B`, or `[B_0 … B_{p-1} B]` for a bilinear model.
    b: nalgebra::DMatrix<f64>,
    class: ModelClass,
    dictionary: Arc<Dictionary>,
    label: String,
    diagnostics: bkde::kde::Diagnostics,
    /// What stabilising did, when asked.
    stable: Option<bkde::control::StablePair>,
    n_samples: usize,
    system: Py<PySystem>,
}

/// Fits EDMD with inputs (`[A B]` by the exact least squares on `[z(x) | u] -> z(y)`) on
/// the system's QMC pairs over state × input, or on the triples `(x, u, y)`.
#[pyfunction]
#[pyo3(signature = (system, x=None, u=None, y=None, *, dictionary="rbf",
    n_rbf=bkde::experiment::DEFAULT_RBF_COUNT, width_factor=bkde::observables::DEFAULT_WIDTH_FACTOR,
    width=None, degree=bkde::experiment::DEFAULT_DEGREE, index_set="total", angles=Vec::new(),
    rcond=None, stabilize=None, switch_form=None, switch_times=None, switch_degree=None,
    model_class="linear", samples=None, raw=true, start=0, integrator="rk4", substeps=None,
    device="cpu"))]
#[allow(clippy::too_many_arguments)]
fn fit_edmdc<'py>(
    py: Python<'py>,
    system: Bound<'py, PySystem>,
    x: Option<PyReadonlyArray2<'py, f64>>,
    u: Option<PyReadonlyArray2<'py, f64>>,
    y: Option<PyReadonlyArray2<'py, f64>>,
    dictionary: &str,
    n_rbf: usize,
    width_factor: f64,
    width: Option<f64>,
    degree: usize,
    index_set: &str,
    angles: Vec<usize>,
    rcond: Option<f64>,
    stabilize: Option<f64>,
    switch_form: Option<&str>,
    switch_times: Option<usize>,
    switch_degree: Option<usize>,
    model_class: &str,
    samples: Option<u64>,
    raw: bool,
    start: u64,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
) -> PyResult<PyInputModel> {
    let class: ModelClass = choice(py, model_class)?;
    let sys_ref = system.get();
    let sys = sys_ref.sys.clone();
    let err = |e| to_py(py, e, None);
    let p = bkde::control::check_inputs(sys.as_ref()).map_err(err)?;
    let d = sys.dim();
    let spec = dictionary_args(
        py,
        dictionary,
        n_rbf,
        width_factor,
        width,
        None,
        degree,
        index_set,
        angles,
        switch_form,
        switch_times,
        switch_degree,
    )?
    .into_spec(sys.as_ref())
    .map_err(err)?
    .dictionary;
    let data = match (x, u, y) {
        (None, None, None) => None,
        (Some(x), Some(u), Some(y)) => {
            let n = x.shape()[0];
            if u.shape()[0] != n || y.shape()[0] != n {
                return Err(PyValueError::new_err(format!(
                    "x, u and y have {n}, {} and {} rows: one input and one next state per state",
                    u.shape()[0],
                    y.shape()[0]
                )));
            }
            let data = ArrayData::new(
                d,
                p,
                states(&x, d, "x")?,
                states(&u, p, "u")?,
                states(&y, d, "y")?,
            )
            .map_err(err)?;
            Some(DataFile::Arrays(data))
        }
        _ => {
            return Err(PyValueError::new_err(
                "give x, u and y together, or none (QMC)",
            ))
        }
    };
    let config = bkde::experiment::inputs::FixedConfig {
        dictionary: spec.clone(),
        samples: match samples {
            Some(n) if raw => SampleRequest::Raw(n),
            Some(n) => SampleRequest::Accepted(n),
            None => bkde::config::defaults(&sys_ref.spec).samples,
        },
        halton_start: start,
        data,
        rcond,
        model_class: class,
        stabilize,
    };
    let integ = self::integrator(py, sys.as_ref(), integrator, substeps)?;
    let compute = compute(py, device)?;
    let fit = detached(py, sys_ref.stash(), || {
        bkde::experiment::inputs::fit_fixed(
            compute.as_ref(),
            sys.as_ref(),
            &integ,
            &config,
            &bkde::util::progress::Silent,
        )
    })?;
    let (a, b) = fit.pair();
    Ok(PyInputModel {
        a: a.clone(),
        b: b.clone(),
        class,
        label: spec.label(),
        diagnostics: fit.koopman.diagnostics,
        stable: fit.stable,
        n_samples: fit.n_samples,
        dictionary: Arc::new(fit.dictionary),
        system: system.unbind(),
    })
}

#[pymethods]
impl PyInputModel {
    /// Writes the directory `path` (`model/`: the dictionary, `A`, `B` and the inputs'
    /// names, box and class), atomically, as `bkde fit-inputs` writes its `model/`: `bkde
    /// predict --input-sequence`, `bkde control` and `bkde.load` read it. Returns where it
    /// is.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<PathBuf> {
        let s = self.system.get();
        let (names, bounds) = bkde::control::input_box(s.sys.as_ref());
        let mut info = ModelInfo::of_dictionary(
            s.spec.clone(),
            s.sys.params(),
            s.sys.state_names().iter().map(|n| n.to_string()).collect(),
            self.dictionary.dim(),
            "edmd",
        );
        info.inputs = Some(bkde::report::model::InputInfo {
            names,
            bounds,
            class: self.class,
        });
        let config = serde_json::json!({
            "dictionary": self.label,
            "model_class": self.class,
            "n_samples": self.n_samples,
            "stable": self.stable,
        });
        let committed = detached(py, None, || {
            bkde::report::write_model_only(
                OutputDir::create(&path, "fit-inputs")?,
                &config,
                Lift::Dictionary(&self.dictionary),
                &self.a,
                Some(&self.b),
                &info,
            )
        })?;
        Ok(committed.path)
    }

    /// `A` (`m x m`), the stable one when the fit was stabilised.
    #[getter]
    #[allow(non_snake_case)]
    fn A<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        matrix(py, &self.a)
    }

    /// `B` (`m x p`); for a bilinear model `[B_0 … B_{p-1} B]` (`m x p (m + 1)`: `B_i`
    /// multiplies `u_i z`).
    #[getter]
    #[allow(non_snake_case)]
    fn B<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        matrix(py, &self.b)
    }

    #[getter]
    fn eigenvalues<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
        eigenvalues(py, &self.a)
    }

    fn diagnostics_json(&self) -> PyResult<String> {
        json(&self.diagnostics)
    }

    /// What the stabilisation did (JSON), when asked.
    fn stable_json(&self) -> PyResult<Option<String>> {
        self.stable.as_ref().map(json).transpose()
    }

    #[getter]
    fn dictionary(&self) -> String {
        self.label.clone()
    }

    /// `linear`, `bilinear` or `quadratic`.
    #[getter]
    fn model_class(&self) -> &'static str {
        self.class.key()
    }

    #[getter]
    fn n_inputs(&self) -> usize {
        self.class
            .inputs(self.dictionary.dim(), self.b.ncols())
            .unwrap_or(0)
    }

    #[getter]
    fn n_observables(&self) -> usize {
        self.dictionary.dim()
    }

    #[getter]
    fn n_samples(&self) -> usize {
        self.n_samples
    }

    #[getter]
    fn system(&self, py: Python<'_>) -> Py<PySystem> {
        self.system.clone_ref(py)
    }

    fn lift<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        lift_rows(py, self.dictionary.as_ref(), &x)
    }

    /// `steps` steps from each state of `x0` under the input sequences `u` (`n x steps x
    /// p`): `(n, steps + 1, d)`.
    #[pyo3(signature = (x0, u, rollout="reencode"))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        x0: PyReadonlyArray2<'py, f64>,
        u: PyReadonlyArray3<'py, f64>,
        rollout: &str,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let forcing = Some((&self.b, self.class, u));
        rollout_rows(
            py,
            self.dictionary.as_ref(),
            &x0,
            &self.a,
            forcing,
            0,
            rollout,
        )
    }
}

/// Offset-free model predictive control of a model with inputs: the condensed QP of each
/// step (clarabel), the input box, the lifted disturbance estimate.
#[pyclass(name = "MPC", module = "bkde._bkde")]
struct PyMpc {
    mpc: Mpc,
    lift: Arc<dyn Observables>,
    controller: Controller,
    /// The model's system: the default plant of `closed_loop`.
    system: Option<Py<PySystem>>,
    steps: usize,
}

/// The input reference of a user's choice: `model` (the input that holds the target in
/// the model), `zero`, or values.
fn input_reference(py: Python<'_>, u_ref: &Bound<'_, PyAny>, p: usize) -> PyResult<InputReference> {
    if let Ok(s) = u_ref.extract::<String>() {
        return match s.as_str() {
            "model" => Ok(InputReference::Steady),
            "zero" => Ok(InputReference::Fixed(vec![0.0; p])),
            _ => Err(PyValueError::new_err(format!(
                "u_ref: `{s}` (expected \"model\", \"zero\" or {p} numbers)"
            ))),
        };
    }
    let v: Vec<f64> = u_ref.extract()?;
    if v.len() != p || v.iter().any(|x| !x.is_finite()) {
        let _ = py;
        return Err(PyValueError::new_err(format!(
            "u_ref: {} values (expected {p} finite numbers)",
            v.len()
        )));
    }
    Ok(InputReference::Fixed(v))
}

#[pymethods]
impl PyMpc {
    /// MPC of `model` towards `target` over `horizon` steps: state weights `q` (default:
    /// 1 on the positions, 0.1 on the rest), input weights `r` (default 1e-2 each), the
    /// input box of the model's system (or `bounds`), `u_ref` and `disturbance`
    /// (`lifted`, offset-free, or `none`). `prediction`: `lifted` (`z' = f(z, u)`),
    /// `reencoded` (`x' = C f(z(x), u)`, the state lifted again each step) or `auto`
    /// (lifted for a linear model, reencoded otherwise). A nonlinear prediction is solved by
    /// SQP: at most `sqp_iterations` QPs a step, stopping when no input moves by more than
    /// `sqp_tol` of its box.
    #[new]
    #[pyo3(signature = (model, target, *, horizon=20, q=None, r=None, bounds=None,
        u_ref=None, disturbance="lifted", sqp_iterations=3, sqp_tol=1e-6, prediction="auto"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: Bound<'_, PyAny>,
        target: Vec<f64>,
        horizon: usize,
        q: Option<Vec<f64>>,
        r: Option<Vec<f64>>,
        bounds: Option<Bound<'_, PyAny>>,
        u_ref: Option<Bound<'_, PyAny>>,
        disturbance: &str,
        sqp_iterations: usize,
        sqp_tol: f64,
        prediction: &str,
    ) -> PyResult<Self> {
        type Parts = (
            nalgebra::DMatrix<f64>,
            nalgebra::DMatrix<f64>,
            ModelClass,
            Arc<dyn Observables>,
            Option<Py<PySystem>>,
        );
        let (a, b, class, lift, system): Parts = if let Ok(m) = model.cast::<PyInputModel>() {
            let m = m.get();
            (
                m.a.clone(),
                m.b.clone(),
                m.class,
                m.dictionary.clone(),
                Some(m.system.clone_ref(py)),
            )
        } else if let Ok(m) = model.cast::<PyKoopmanModel>() {
            let m = m.get();
            let Some(b) = &m.b else {
                return Err(PyValueError::new_err(
                    "this model has no inputs (no B): fit one with inputs first (fit_inputs)",
                ));
            };
            let system = m.system.as_ref().map(|s| s.clone_ref(py));
            (
                m.a.clone(),
                b.clone(),
                m.input_class(),
                Arc::new(m.observables.clone()),
                system,
            )
        } else {
            return Err(PyTypeError::new_err(
                "MPC takes a model with inputs (an InputModel or a KoopmanModel with B)",
            ));
        };
        let d = lift.state_dim();
        let err = |e| to_py(py, e, None);
        // The model checks B's width for its class; p follows from it.
        let model = InputModel::of_class(a, b, d, class).map_err(err)?;
        let p = model.inputs();
        let settings = MpcSettings {
            horizon,
            q: q.unwrap_or_else(|| bkde::experiment::control::default_q(d)),
            r: r.unwrap_or_else(|| vec![bkde::experiment::control::DEFAULT_R; p]),
            bounds: match (bounds, &system) {
                (Some(b), _) => intervals("bounds", pairs("bounds", &b)?)?,
                (None, Some(s)) => s.get().sys.input_bounds().to_vec(),
                (None, None) => {
                    return Err(PyValueError::new_err(
                        "the model's system is not known: give the input bounds",
                    ))
                }
            },
            disturbance: choice(py, disturbance)?,
            sqp: bkde::control::mpc::SqpSettings {
                iterations: sqp_iterations,
                tolerance: sqp_tol,
                prediction: choice(py, prediction)?,
            },
        };
        let mpc = Mpc::new(model, settings).map_err(err)?;
        let u_ref = match u_ref {
            None => InputReference::Steady,
            Some(v) => input_reference(py, &v, p)?,
        };
        let controller = Controller::new(&mpc, lift.as_ref(), &target, u_ref).map_err(err)?;
        Ok(Self {
            lift,
            mpc,
            controller,
            system,
            steps: 0,
        })
    }

    /// The input to apply now from the measured state `x` (`d` values), and the plan:
    /// `(u, plan)` with `plan` the dict of the horizon's inputs and predicted states, the
    /// interior-point iterations and the QP's seconds. The next call assumes `u` was applied.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        x: Vec<f64>,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, pyo3::types::PyDict>)> {
        let (mpc, lift, t) = (&self.mpc, self.lift.clone(), self.steps);
        let controller = &mut self.controller;
        let plan = detached(py, None, || controller.step(mpc, lift.as_ref(), &x, t))?;
        self.steps += 1;
        let (p, d, h) = (mpc.model().inputs(), mpc.model().d, mpc.settings().horizon);
        let out = pyo3::types::PyDict::new(py);
        out.set_item(
            "inputs",
            plan.inputs.clone().into_pyarray(py).reshape([h, p])?,
        )?;
        out.set_item(
            "predicted",
            plan.predicted.clone().into_pyarray(py).reshape([h, d])?,
        )?;
        out.set_item("iterations", plan.iterations)?;
        out.set_item("qps", plan.qps)?;
        out.set_item("seconds", plan.seconds)?;
        Ok((plan.inputs[..p].to_vec().into_pyarray(py), out))
    }

    /// Closes the loop on the true system for `steps` steps from `x0` (the model's system,
    /// or `system`): a dict of `states` (`steps + 1 x d`), `inputs`, `solve_seconds`,
    /// `iterations` and `prediction_error` per step. Starts from a fresh controller state.
    #[pyo3(signature = (x0, steps, *, system=None, integrator="rk4", substeps=None))]
    fn closed_loop<'py>(
        &mut self,
        py: Python<'py>,
        x0: Vec<f64>,
        steps: usize,
        system: Option<Bound<'py, PySystem>>,
        integrator: &str,
        substeps: Option<usize>,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let system = match (system, &self.system) {
            (Some(s), _) => s.unbind(),
            (None, Some(s)) => s.clone_ref(py),
            (None, None) => {
                return Err(PyValueError::new_err(
                    "the model's system is not known: pass system=",
                ))
            }
        };
        let s = system.get();
        let sys = s.sys.clone();
        let integ = self::integrator(py, sys.as_ref(), integrator, substeps)?;
        let target = self.controller.target().to_vec();
        let u_ref = self.controller.input_reference().clone();
        let (mpc, lift) = (&self.mpc, self.lift.clone());
        let run = detached(py, s.stash(), || {
            closed_loop(
                sys.as_ref(),
                &integ,
                lift.as_ref(),
                mpc,
                &x0,
                &target,
                &u_ref,
                steps,
                &mut |_| {},
            )
        })?;
        let (d, p) = (run.d, run.p);
        let out = pyo3::types::PyDict::new(py);
        out.set_item(
            "states",
            run.states.into_pyarray(py).reshape([steps + 1, d])?,
        )?;
        out.set_item("inputs", run.inputs.into_pyarray(py).reshape([steps, p])?)?;
        out.set_item("solve_seconds", run.solve_seconds.into_pyarray(py))?;
        out.set_item("iterations", run.iterations)?;
        out.set_item("qps", run.qps)?;
        out.set_item("prediction_error", run.prediction_error.into_pyarray(py))?;
        Ok(out)
    }

    /// Forgets the disturbance estimate and the step count (a new run).
    fn reset(&mut self, py: Python<'_>) -> PyResult<()> {
        let c = Controller::new(
            &self.mpc,
            self.lift.as_ref(),
            self.controller.target(),
            self.controller.input_reference().clone(),
        )
        .map_err(|e| to_py(py, e, None))?;
        self.controller = c;
        self.steps = 0;
        Ok(())
    }
}

#[pymodule]
fn _bkde(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySystem>()?;
    m.add_class::<PyEdmdModel>()?;
    m.add_class::<PyKoopmanModel>()?;
    m.add_class::<PyInputModel>()?;
    m.add_class::<PyMpc>()?;
    m.add_function(wrap_pyfunction!(fit_edmdc, m)?)?;
    m.add_function(wrap_pyfunction!(fit_bkde, m)?)?;
    m.add_function(wrap_pyfunction!(load_model, m)?)?;
    m.add_function(wrap_pyfunction!(fit_inputs, m)?)?;
    m.add_function(wrap_pyfunction!(sample, m)?)?;
    m.add_function(wrap_pyfunction!(flow_map, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(fit_edmd, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // The dictionary defaults, one constant each in the experiment layer (the estimators'
    // signatures show them).
    m.add("DEFAULT_N_RBF", bkde::experiment::DEFAULT_RBF_COUNT)?;
    m.add("DEFAULT_DEGREE", bkde::experiment::DEFAULT_DEGREE)?;
    m.add(
        "DEFAULT_WIDTH_FACTOR",
        bkde::observables::DEFAULT_WIDTH_FACTOR,
    )?;
    Ok(())
}

//! `System`: built-ins, system files and systems of Python functions (their blocks called
//! with the GIL taken back).

use std::sync::Arc;

use bkde::system::{
    BlockFn, DynamicsKind, ExternalSpec, ExternalSystem, Interval, System, SystemKind,
    SystemOptions, SystemSpec,
};
use bkde::Error;
use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyFileNotFoundError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::{arrays::*, errors::*};

/// A Python callable as a block function: called with `X` (`n x d`, and `U`, `n x p`, when
/// the system has inputs), it must return a float64 array of `n x d` (dynamics) or `n`
/// (energy) values.
pub(crate) struct PyBlockFn {
    pub(crate) func: Py<PyAny>,
    pub(crate) role: &'static str,
    pub(crate) d: usize,
    pub(crate) p: usize,
    /// Values per state returned: `d`, or 1 for the energy (a 1-D array).
    pub(crate) per: usize,
    pub(crate) stash: Stash,
}

impl PyBlockFn {
    pub(crate) fn fail(&self, message: String) -> Error {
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
pub(crate) struct PySystem {
    pub(crate) spec: SystemSpec,
    pub(crate) options: SystemOptions,
    pub(crate) sys: Arc<dyn System>,
    /// The exceptions of its Python functions.
    pub(crate) stash: Option<Stash>,
}

impl PySystem {
    pub(crate) fn built(
        py: Python<'_>,
        spec: SystemSpec,
        options: SystemOptions,
    ) -> PyResult<Self> {
        let sys: Arc<dyn System> = Arc::from(spec.build(options).map_err(|e| to_py(py, e, None))?);
        Ok(Self {
            spec,
            options,
            sys,
            stash: None,
        })
    }

    pub(crate) fn stash(&self) -> Option<&Stash> {
        self.stash.as_ref()
    }
}

/// `(lo, hi)` pairs from any array-like of shape `(n, 2)`: a list of tuples or of lists,
/// a NumPy array (read through `numpy.asarray(..., float64)`).
pub(crate) fn pairs(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<(f64, f64)>> {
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
pub(crate) fn intervals(what: &str, v: Vec<(f64, f64)>) -> PyResult<Vec<Interval>> {
    if v.iter().any(|(lo, hi)| !(lo.is_finite() && hi.is_finite())) {
        return Err(PyValueError::new_err(format!(
            "{what}: bounds must be finite"
        )));
    }
    Ok(v.into_iter()
        .map(|(lo, hi)| Interval::new(lo, hi))
        .collect())
}

pub(crate) fn callable(py: Python<'_>, role: &str, f: &Option<Py<PyAny>>) -> PyResult<()> {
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

    /// The system's parameters (what metrics record).
    fn params(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.sys.params())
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

    /// Pickling (a built-in or a system file, rebuilt where it is unpickled: a Dask
    /// worker's): the spec and its overrides. A system of Python functions is refused: build
    /// it on the worker instead (`bkde.dask` takes a function that returns the system).
    fn __reduce__(
        &self,
        py: Python<'_>,
    ) -> PyResult<(Py<PyAny>, (String, Option<f64>, Option<f64>, Option<f64>))> {
        let spec = match &self.spec {
            SystemSpec::Builtin(_) => self.spec.to_string(),
            SystemSpec::File(path) => std::fs::canonicalize(path)
                .unwrap_or_else(|_| path.clone())
                .display()
                .to_string(),
            SystemSpec::External(_) => {
                return Err(PyTypeError::new_err(format!(
                    "the system {:?} is made of Python functions and cannot be pickled: \
                     pass a function that builds it (bkde.dask.fit_edmd(client, lambda: \
                     System.from_function(...), ...)), so each worker builds its own",
                    self.spec.to_string()
                )))
            }
        };
        let rebuild = py.import("bkde._bkde")?.getattr("rebuild_system")?.unbind();
        let o = self.options;
        Ok((rebuild, (spec, o.dt, o.damping, o.u_max)))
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

/// A pickled [`PySystem`] rebuilt: a built-in's name or a system file's path, with its
/// overrides.
#[pyfunction]
#[pyo3(signature = (spec, dt=None, damping=None, u_max=None))]
pub(crate) fn rebuild_system(
    py: Python<'_>,
    spec: &str,
    dt: Option<f64>,
    damping: Option<f64>,
    u_max: Option<f64>,
) -> PyResult<PySystem> {
    let spec: SystemSpec = spec.parse().map_err(|e| to_py(py, e, None))?;
    PySystem::built(py, spec, SystemOptions { dt, damping, u_max })
}

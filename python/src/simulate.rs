//! `sample`, `flow_map`, `simulate`: the system's QMC states and its true dynamics.

use bkde::sampling::{sample as draw, SampleRequest};
use numpy::{
    IntoPyArray, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::{arrays::*, device::*, errors::*, system::*};

/// Halton samples of the system's region (`n x d`).
#[pyfunction]
#[pyo3(signature = (system, n, *, raw=false, start=0, device="cpu"))]
pub(crate) fn sample<'py>(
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
pub(crate) fn flow_map<'py>(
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
pub(crate) fn simulate<'py>(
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

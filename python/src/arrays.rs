//! numpy arrays in and out: states, matrices, lifts and rollouts of a model, JSON.

use bkde::control::ModelClass;
use bkde::fit::eval::{predict as rollout, Model, Rollout};
use bkde::integrate::{Integrator, RkMethod};
use bkde::observables::Observables;
use bkde::system::System;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::*;

/// The rows of a C-contiguous `n x cols` float64 array, copied out (the GIL is released
/// after).
pub(crate) fn states(a: &PyReadonlyArray2<'_, f64>, cols: usize, what: &str) -> PyResult<Vec<f64>> {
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
pub(crate) fn integrator(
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
pub(crate) fn lift_rows<'py>(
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
pub(crate) type Forcing<'a, 'py> = Option<(
    &'a nalgebra::DMatrix<f64>,
    ModelClass,
    PyReadonlyArray3<'py, f64>,
)>;

/// The rollout of `A` (with `forcing`'s inputs, whose sequences then set the steps; else
/// `steps`) lifted by `obs` from each state of `x0`, as bkde's one rollout makes it:
/// `(n, steps + 1, d)`, without the GIL.
pub(crate) fn rollout_rows<'py>(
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

pub(crate) fn matrix<'py>(
    py: Python<'py>,
    m: &nalgebra::DMatrix<f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (r, c) = m.shape();
    let rows: Vec<f64> = (0..r)
        .flat_map(|i| (0..c).map(move |j| m[(i, j)]))
        .collect();
    rows.into_pyarray(py).reshape([r, c])
}

/// A serialisable value as Python objects (dicts, lists, numbers, strings; non-finite
/// numbers as `None`): how results cross the binding.
pub(crate) fn to_python(py: Python<'_>, v: &impl serde::Serialize) -> PyResult<Py<PyAny>> {
    let text = serde_json::to_string(v).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}

/// An optional serialisable value as Python objects, `None` as `None`.
pub(crate) fn to_python_opt<T: serde::Serialize>(
    py: Python<'_>,
    v: Option<&T>,
) -> PyResult<Option<Py<PyAny>>> {
    v.map(|v| to_python(py, v)).transpose()
}

/// Input sequences `n x steps x p` as values (`[trajectory][step][input]`).
pub(crate) fn sequences(u: &PyReadonlyArray3<'_, f64>, n: usize, p: usize) -> PyResult<Vec<f64>> {
    let shape = u.shape();
    if shape[0] != n || shape[2] != p {
        return Err(PyValueError::new_err(format!(
            "u has shape {shape:?}; expected ({n}, steps, {p})"
        )));
    }
    Ok(u.as_array().iter().copied().collect())
}

/// The eigenvalues of `a` (real and imaginary parts).
pub(crate) fn eigenvalues<'py>(
    py: Python<'py>,
    a: &nalgebra::DMatrix<f64>,
) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
    let a = a.clone();
    let ev = py.detach(move || a.complex_eigenvalues());
    let re: Vec<f64> = ev.iter().map(|c| c.re).collect();
    let im: Vec<f64> = ev.iter().map(|c| c.im).collect();
    Ok((re.into_pyarray(py), im.into_pyarray(py)))
}

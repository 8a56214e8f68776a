//! `MPC`: model predictive control with a model with inputs.

use std::sync::Arc;

use bkde::control::closed_loop::closed_loop;
use bkde::control::controller::Controller;
use bkde::control::mpc::{InputModel, InputReference, Mpc, MpcSettings};
use bkde::control::ModelClass;
use std::path::PathBuf;

use bkde::observables::dictionary::Dictionary;
use bkde::observables::Observables;
use bkde::report::model::{InputInfo, Lift, ModelInfo};
use bkde::report::{write_model_only, OutputDir};
use numpy::{IntoPyArray, PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::{arrays::*, errors::*, inputs::*, koopman::*, system::*};

/// Offset-free model predictive control of a model with inputs: the condensed QP of each
/// step (clarabel), the input box, the lifted disturbance estimate.
#[pyclass(name = "MPC", module = "bkde._bkde")]
pub(crate) struct PyMpc {
    pub(crate) mpc: Mpc,
    /// The model's observables (a dictionary, or an encoder as one).
    pub(crate) lift: Arc<Dictionary>,
    /// The method that fitted the model (`edmd`, `kde`, `bkde`), for `save`.
    pub(crate) method: String,
    pub(crate) controller: Controller,
    /// The model's system: the default plant of `closed_loop`.
    pub(crate) system: Option<Py<PySystem>>,
    pub(crate) steps: usize,
}

/// The input reference of a user's choice: `model` (the input that holds the target in
/// the model), `zero`, or values.
pub(crate) fn input_reference(
    py: Python<'_>,
    u_ref: &Bound<'_, PyAny>,
    p: usize,
) -> PyResult<InputReference> {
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
            Arc<Dictionary>,
            Option<Py<PySystem>>,
            String,
            Option<Vec<bkde::system::Interval>>,
        );
        let (a, b, class, lift, system, method, fitted_box): Parts =
            if let Ok(m) = model.cast::<PyInputModel>() {
                let m = m.get();
                (
                    m.a.clone(),
                    m.b.clone(),
                    m.class,
                    m.dictionary.clone(),
                    Some(m.system.clone_ref(py)),
                    "edmd".to_string(),
                    None,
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
                    m.info.method.clone(),
                    // The box the model was fitted on (model.json), as `bkde control` takes it.
                    m.info.inputs.as_ref().map(|i| i.bounds.clone()),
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
            bounds: match (bounds, fitted_box, &system) {
                (Some(b), _, _) => intervals("bounds", pairs("bounds", &b)?)?,
                (None, Some(fitted), _) => fitted,
                (None, None, Some(s)) => s.get().sys.input_bounds().to_vec(),
                (None, None, None) => {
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
            method,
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

    /// Writes the directory `path` atomically: `model/`, the MPC's model with inputs (its
    /// observables, `A`, `B`, the class, the input box it controls in), which `bkde.load`
    /// and `bkde control --model` read, and `config.json`, the controller's settings (the
    /// horizon, the weights, the box, the target, the input reference). Returns where it
    /// is.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<PathBuf> {
        let Some(system) = &self.system else {
            return Err(PyValueError::new_err(
                "this MPC's model has no system to name (give the model's system): it cannot be saved",
            ));
        };
        let s = system.get();
        let model = self.mpc.model();
        let settings = self.mpc.settings();
        let mut info = ModelInfo::of_dictionary_on(
            s.spec.clone(),
            s.sys.as_ref(),
            self.lift.dim(),
            &self.method,
        );
        // The box it controls in, which may be narrower than the system's.
        info.inputs = Some(InputInfo {
            bounds: settings.bounds.clone(),
            ..InputInfo::of_system(s.sys.as_ref(), model.class)
        });
        let config = serde_json::json!({
            "mpc": settings,
            "target": self.controller.target(),
            "u_ref": self.controller.input_reference(),
        });
        let lift = self.lift.as_ref();
        let committed = detached(py, None, || {
            write_model_only(
                OutputDir::create(&path, "mpc")?,
                &config,
                Lift::Dictionary(lift),
                &model.a,
                Some(&model.b),
                &info,
            )
        })?;
        Ok(committed.path)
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

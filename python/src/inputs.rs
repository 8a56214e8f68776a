//! `InputModel`: EDMD with inputs on a fixed dictionary (`inputs::fit_fixed`).

use std::path::PathBuf;
use std::sync::Arc;

use bkde::control::ModelClass;
use bkde::data::{ArrayData, DataFile};
use bkde::experiment::inputs::{fit_fixed, FixedConfig};
use bkde::experiment::Env;
use bkde::integrate::Integrator;
use bkde::observables::dictionary::Dictionary;
use bkde::observables::Observables;
use bkde::report::model::{Lift, ModelInfo};
use bkde::report::OutputDir;
use bkde::sampling::SampleRequest;
use numpy::{
    PyArray1, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::{arrays::*, device::*, edmd::*, errors::*, system::*};

/// A fitted model with inputs `z' = A z + B u` and its fixed dictionary (EDMD with
/// inputs, on QMC pairs over state × input or given triples).
#[pyclass(name = "InputModel", module = "bkde._bkde", frozen)]
pub(crate) struct PyInputModel {
    pub(crate) a: nalgebra::DMatrix<f64>,
    /// `B`, or `[B_0 … B_{p-1} B]` for a bilinear model.
    pub(crate) b: nalgebra::DMatrix<f64>,
    pub(crate) class: ModelClass,
    pub(crate) dictionary: Arc<Dictionary>,
    pub(crate) label: String,
    pub(crate) diagnostics: bkde::kde::Diagnostics,
    /// What stabilising did, when asked.
    pub(crate) stable: Option<bkde::control::StablePair>,
    pub(crate) n_samples: usize,
    pub(crate) system: Py<PySystem>,
}

/// Fits EDMD with inputs (`[A B]` by the exact least squares on `[z(x) | u] -> z(y)`) on
/// the system's QMC pairs over state × input, or on the triples `(x, u, y)`.
#[pyfunction]
#[pyo3(signature = (system, x=None, u=None, y=None, *, dictionary="rbf",
    n_rbf=bkde::experiment::DEFAULT_RBF_COUNT, width_factor=bkde::observables::DEFAULT_WIDTH_FACTOR,
    width=None, degree=bkde::experiment::DEFAULT_DEGREE, index_set="total", angles=Vec::new(),
    rcond=None, stabilize=None, switch_form=None, switch_times=None, switch_degree=None,
    model_class="linear", samples=None, raw=true, start=0, sampler="halton", sampler_seed=0,
    shift=false, integrator="rk4", substeps=None, device="cpu"))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit_edmdc<'py>(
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
    sampler: &str,
    sampler_seed: u64,
    shift: bool,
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
    let mut config = FixedConfig::new(sys_ref.spec.clone(), spec.clone());
    config.system_options = sys_ref.options;
    config.substeps = substeps;
    config.integrator = choice(py, integrator)?;
    match samples {
        Some(n) if raw => config.samples = SampleRequest::Raw(n),
        Some(n) => config.samples = SampleRequest::Accepted(n),
        None => {}
    }
    config.halton_start = start;
    config.sampler = bkde::sampling::Sampler {
        kind: choice(py, sampler)?,
        seed: sampler_seed,
        shift,
    };
    config.data = data;
    config.rcond = rcond;
    config.model_class = class;
    config.stabilize = stabilize;
    Integrator::for_system_or(sys.as_ref(), substeps).map_err(err)?;
    let compute = compute(py, device)?;
    let fit = detached(py, sys_ref.stash(), || {
        fit_fixed(&config, &Env::new(compute.as_ref()))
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
        let mut info = ModelInfo::of_dictionary_on(
            s.spec.clone(),
            s.sys.as_ref(),
            self.dictionary.dim(),
            "edmd",
        );
        info.inputs = Some(bkde::report::model::InputInfo::of_system(
            s.sys.as_ref(),
            self.class,
        ));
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

    /// The solve's diagnostics: rank, cut-off, condition, training error.
    fn diagnostics(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.diagnostics)
    }

    /// What the stabilisation did, when asked.
    fn stable(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        to_python_opt(py, self.stable.as_ref())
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

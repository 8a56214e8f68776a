//! `EdmdModel`: EDMD with a fixed dictionary (the keywords mapped onto the experiment
//! layer's `DictionaryArgs`).

use std::path::PathBuf;

use bkde::data::{ArrayData, DataFile};
use bkde::experiment::edmd::{fit_model_with, EdmdConfig, EdmdFit};
use bkde::experiment::shard::{edmd_shard, merged, Merged};
use bkde::experiment::{DictionaryArgs, Env, SelectArgs};
use bkde::kde::factor_file::{FactorFile, ShardSpec};
use bkde::kde::MergePlan;
use bkde::kde::{KdeOptions, Solver};
use bkde::observables::Observables;
use bkde::report::model::{Lift, ModelInfo};
use bkde::report::OutputDir;
use bkde::sampling::SampleRequest;
use numpy::{PyArray1, PyArray2, PyArray3, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::{arrays::*, device::*, errors::*, progress::*, system::*};

/// A fitted EDMD / KDE model with a fixed dictionary.
#[pyclass(name = "EdmdModel", module = "bkde._bkde", frozen)]
pub(crate) struct PyEdmdModel {
    pub(crate) fit: EdmdFit,
    pub(crate) system: Py<PySystem>,
    /// The replicates' statistics (`replicates > 1`).
    pub(crate) replicates: Option<bkde::experiment::replicates::Replicates>,
    /// What `target_error` tried and chose.
    pub(crate) target: Option<bkde::experiment::target::TargetReport>,
}

/// The dictionary keywords mapped onto the experiment layer's [`DictionaryArgs`], as
/// `bkde edmd`'s flags are: the defaults, the checks and the selection's grid are its.
#[allow(clippy::too_many_arguments)]
pub(crate) fn dictionary_args(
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
    let mut args = DictionaryArgs::default();
    args.kind = choice(py, kind)?;
    args.rbf = n_rbf;
    args.rbf_centres = centres;
    args.rbf_width = width;
    args.rbf_width_factor = width_factor;
    args.degree = degree;
    args.index_set = choice(py, index_set)?;
    args.angles = angles;
    args.switch.form = switch_form.map(|f| choice(py, f)).transpose()?;
    args.switch.times = switch_times;
    args.switch.degree = switch_degree;
    Ok(args)
}

/// The training pairs `x -> y` (`d` states each) as data, or none (QMC pairs).
pub(crate) fn pairs_arg(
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
    samples=None, raw=true, start=0, sampler="halton", sampler_seed=0, shift=false,
    integrator="rk4", substeps=None, device="cpu", progress=None, shard=None, factors=None,
    replicates=1, target_error=None, target_on="one-step", max_raw=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit_edmd<'py>(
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
    sampler: &str,
    sampler_seed: u64,
    shift: bool,
    integrator: &str,
    substeps: Option<usize>,
    device: &str,
    progress: Option<Py<PyAny>>,
    shard: Option<(u64, u64)>,
    factors: Option<Vec<Vec<u8>>>,
    replicates: usize,
    target_error: Option<f64>,
    target_on: &str,
    max_raw: Option<u64>,
) -> PyResult<Py<PyAny>> {
    let sys_ref = system.get();
    let sys = sys_ref.sys.clone();
    let d = sys.dim();
    let mut config = EdmdConfig::new(sys_ref.spec.clone());
    config.system_options = sys_ref.options;
    config.substeps = substeps;
    config.integrator = choice(py, integrator)?;
    config.halton_start = start;
    config.sampler = bkde::sampling::Sampler {
        kind: choice(py, sampler)?,
        seed: sampler_seed,
        shift,
    };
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
    args.select = select.then(|| {
        let mut s = SelectArgs::default();
        s.degrees = select_degrees;
        s.rbf = select_rbf;
        s.unions = select_union;
        s.rconds = select_rcond;
        s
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
    config.train.check().map_err(|e| to_py(py, e, None))?;
    config.data = pairs_arg(py, d, x, y)?;
    config.replicates = replicates;
    if let Some(value) = target_error {
        let mut t = bkde::experiment::target::TargetError::new(value);
        t.on = choice(py, target_on)?;
        if let Some(max) = max_raw {
            t.max_raw = max;
        }
        config.target_error = Some(t);
        if replicates == 1 {
            // As the command line: four replicates unless told otherwise.
            config.replicates = 4;
        }
    }
    let compute = compute(py, device)?;
    let watch = Watch::new(progress);
    if let Some((index, count)) = shard {
        // One shard's factor file, as bytes (bkde.dask maps these over a cluster).
        let spec = ShardSpec::new(index, count).map_err(|e| to_py(py, e, None))?;
        let file = interruptible(py, sys_ref.stash(), &watch, || {
            edmd_shard(
                &config,
                spec,
                &Env::new(compute.as_ref()).with_progress(&watch),
                None,
            )?
            .to_bytes()
        })?;
        return Ok(PyBytes::new(py, &file).into_any().unbind());
    }
    if config.replicates > 1 {
        // Replicates are evaluated on the seeded validation trajectories, as `bkde edmd`'s.
        let run = interruptible(py, sys_ref.stash(), &watch, || {
            bkde::experiment::edmd::run(&config, &Env::new(compute.as_ref()).with_progress(&watch))
        })?;
        let fit = EdmdFit {
            config: run.config,
            dictionary: run.dictionary,
            model: run.model,
            factor: run.factor,
            n_samples: run.n_samples,
            raw_count: run.raw_count,
            data: run.data,
            selection: run.selection,
            training: run.training,
            timings: run.timings,
        };
        let model = PyEdmdModel {
            fit,
            system: system.unbind(),
            replicates: run.replicates,
            target: run.target,
        };
        return Ok(Py::new(py, model)?.into_any());
    }
    let fit = interruptible(py, sys_ref.stash(), &watch, || {
        let merged = factors
            .map(|files| -> bkde::Result<Merged> {
                let t = std::time::Instant::now();
                let file = merge_bytes(files)?;
                merged(&config, &file, "the factors", t.elapsed().as_secs_f64())
            })
            .transpose()?;
        fit_model_with(
            &config,
            &Env::new(compute.as_ref()).with_progress(&watch),
            merged.as_ref(),
        )
    })?;
    Ok(Py::new(
        py,
        PyEdmdModel {
            fit,
            system: system.unbind(),
            replicates: None,
            target: None,
        },
    )?
    .into_any())
}

/// Factor files' bytes, checked, merged along the fixed plan over their shards.
fn merge_bytes(files: Vec<Vec<u8>>) -> bkde::Result<FactorFile> {
    let files = files
        .iter()
        .enumerate()
        .map(|(k, b)| {
            let name = format!("factor {k}");
            Ok((name.clone(), FactorFile::from_bytes(b, &name)?))
        })
        .collect::<bkde::Result<Vec<_>>>()?;
    FactorFile::merge_all(files)
}

/// Merges factor files' bytes (consecutive shards of one run, any order) into the bytes of
/// one factor file: the steps of `bkde.dask`'s tree reduction.
#[pyfunction]
pub(crate) fn merge_factors<'py>(
    py: Python<'py>,
    files: Vec<Vec<u8>>,
) -> PyResult<Bound<'py, PyBytes>> {
    let bytes = detached(py, None, || merge_bytes(files)?.to_bytes())?;
    Ok(PyBytes::new(py, &bytes))
}

/// A factor file's header (a dict): its shards, rows, identity, pieces.
#[pyfunction]
pub(crate) fn factor_info(py: Python<'_>, file: Vec<u8>) -> PyResult<Py<PyAny>> {
    let f = FactorFile::from_bytes(&file, "the factor").map_err(|e| to_py(py, e, None))?;
    to_python(py, &f.header)
}

/// The fixed tree that merges `count` consecutive shards: an int (a shard) or a pair
/// `(earlier, later)` of trees. The result of merging along it does not depend on which
/// shard finished first.
#[pyfunction]
pub(crate) fn merge_plan(py: Python<'_>, count: usize) -> PyResult<Py<PyAny>> {
    fn tree(py: Python<'_>, plan: &MergePlan) -> PyResult<Py<PyAny>> {
        Ok(match plan {
            MergePlan::Part(k) => k.into_pyobject(py)?.into_any().unbind(),
            MergePlan::Merge(a, b) => (tree(py, a)?, tree(py, b)?)
                .into_pyobject(py)?
                .into_any()
                .unbind(),
        })
    }
    let plan = bkde::kde::merge_plan(count).map_err(|e| to_py(py, e, None))?;
    tree(py, &plan)
}

#[pymethods]
impl PyEdmdModel {
    /// Writes the directory `path` (`model/`: the dictionary and `A`; `config.json`: the
    /// configuration fitted), atomically, as `bkde edmd` writes its `model/`: `bkde predict
    /// --model path`, `bkde fit-inputs` and `bkde.load` read it. Returns where it is.
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<PathBuf> {
        let s = self.system.get();
        let info = ModelInfo::of_dictionary_on(
            s.spec.clone(),
            s.sys.as_ref(),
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

    /// The solve's diagnostics: rank, cut-off, condition, training error.
    fn diagnostics(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.fit.model.diagnostics)
    }

    /// The selection's table and choice, when it ran.
    fn selection(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        to_python_opt(py, self.fit.selection.as_ref())
    }

    /// The training of the dictionary's parameters, when it ran.
    fn training(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        to_python_opt(py, self.fit.training.as_ref())
    }

    /// The replicates' mean ± standard error of every headline number (`replicates > 1`;
    /// the model is replicate 0's), as `bkde edmd --replicates` reports them.
    fn replicates(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        to_python_opt(py, self.replicates.as_ref())
    }

    /// What `target_error` tried (each size's measured error) and whether it was reached.
    fn target(&self, py: Python<'_>) -> PyResult<Option<Py<PyAny>>> {
        to_python_opt(py, self.target.as_ref())
    }

    /// The configuration fitted, with a selection's choice.
    fn config(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.fit.config)
    }

    /// Seconds per stage.
    fn timings(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        to_python(py, &self.fit.timings)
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

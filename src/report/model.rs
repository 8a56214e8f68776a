//! A fitted model on disk, and back: `model/` in a run directory holds
//!
//! - `encoder.bpk`: the burn record of the [`Network`] (encoder and linear layer, f32), for
//!   a model of learned observables (`bkde run`, `fit-inputs` from one);
//! - `dictionary.json` with its `.npy` files instead, for a model of a fixed dictionary
//!   (`bkde edmd`, any dictionary or selection; [`super::dictionary`]), said by
//!   `model.json`'s `"observables": "dictionary"`;
//! - `A.npy`: the kept Koopman matrix in f64 (the linear layer holds it rounded to f32);
//! - `model.json`: what is needed to rebuild it (system, state names, architecture);
//! - `A_stable.npy`, when the run made the kept `A` stable (`stabilize`): that matrix,
//!   described by `model.json`'s `stable`; `bkde predict --stable` rolls it out.
//! - `B.npy`, for a model with inputs (`bkde fit-inputs`): `z' = A z + B u`, the inputs
//!   named and boxed in `model.json`'s `inputs` (a bilinear model's `[B_0 … B_{p-1} B]`,
//!   `inputs.class = "bilinear"`); `bkde control` and `bkde predict --inputs` use it.
//!
//! `bkde predict` loads them and rolls the f64 model out; the predictions are those the
//! run itself reports, bit for bit.

use std::path::Path;

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::{file_error, write_atomic, write_json, write_matrix_npy};
use crate::encoder::model::{HostEncoder, Network};
use crate::error::{Error, Result};
use crate::observables::dictionary::Dictionary;
use crate::observables::Observables;
use crate::system::{SystemOptions, SystemSpec};

/// Format tag of `model.json`.
pub const MODEL_FORMAT: &str = "bkde-model-1";

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub format: String,
    /// A built-in system's name or the system file's path (as the run was given it).
    pub system: SystemSpec,
    pub system_params: serde_json::Value,
    pub state_names: Vec<String>,
    /// What lifts the states: an encoder (`encoder.bpk`, the default, so that models saved
    /// before dictionaries could be still load) or a fixed dictionary (`dictionary.json`).
    #[serde(default, skip_serializing_if = "ObservablesKind::is_encoder")]
    pub observables: ObservablesKind,
    /// The encoder's hidden widths (empty for a dictionary).
    pub hidden: Vec<usize>,
    /// `d + m`.
    pub dim: usize,
    /// Which method's `A` this is (`bkde`, or `kde` when B-KDE did not run).
    pub method: String,
    /// Why the run that saved this model failed (a guard stopped it); `None` for a
    /// complete run. `bkde predict` refuses such a model unless told otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    /// The stable variant saved beside `A` (`A_stable.npy`), when there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stable: Option<StableInfo>,
    /// The model's inputs (`B.npy` beside `A.npy`), when it has any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inputs: Option<InputInfo>,
}

/// What lifts the states of a saved model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObservablesKind {
    /// A learned encoder, `encoder.bpk`.
    #[default]
    Encoder,
    /// A fixed dictionary, `dictionary.json` ([`super::dictionary`]).
    Dictionary,
}

impl ObservablesKind {
    fn is_encoder(&self) -> bool {
        *self == Self::Encoder
    }
}

/// What a saved model lifts with: the burn network of an encoder (its f32 record is what
/// `encoder.bpk` holds), or a dictionary.
#[derive(Debug, Clone, Copy)]
pub enum Lift<'a> {
    Encoder(&'a Network),
    Dictionary(&'a Dictionary),
}

impl Lift<'_> {
    fn kind(&self) -> ObservablesKind {
        match self {
            Self::Encoder(_) => ObservablesKind::Encoder,
            Self::Dictionary(_) => ObservablesKind::Dictionary,
        }
    }
}

/// The inputs of a model `z' = A z + B u`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputInfo {
    pub names: Vec<String>,
    /// The input box the model was fitted on.
    pub bounds: Vec<crate::system::Interval>,
    /// How the inputs enter: `linear` (`B.npy` is `m x p`) or `bilinear` (`B.npy` is
    /// `[B_0 … B_{p-1} B]`, `m x p (m + 1)`). Absent: linear.
    #[serde(default, skip_serializing_if = "is_linear")]
    pub class: crate::control::ModelClass,
}

impl InputInfo {
    /// The inputs of `sys` (names and box, [`crate::control::input_box`]) entering as `class`.
    pub fn of_system(sys: &dyn crate::system::System, class: crate::control::ModelClass) -> Self {
        let (names, bounds) = crate::control::input_box(sys);
        Self {
            names,
            bounds,
            class,
        }
    }
}

fn is_linear(class: &crate::control::ModelClass) -> bool {
    *class == crate::control::ModelClass::Linear
}

/// How `A_stable.npy` was made from `A.npy`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StableInfo {
    /// `schur`, `lstsq` or `norm`.
    pub method: String,
    pub rho_max: f64,
    /// Spectral radius of the stable matrix.
    pub spectral_radius: f64,
}

impl From<&crate::kde::Stabilized> for StableInfo {
    fn from(st: &crate::kde::Stabilized) -> Self {
        Self {
            method: st.method.key().into(),
            rho_max: st.rho_max,
            spectral_radius: st.rho_after,
        }
    }
}

impl ModelInfo {
    /// The description of an autonomous model of a fixed dictionary lifting to `dim`, fitted
    /// by `method` (`edmd`), complete, with no stable variant.
    pub fn of_dictionary(
        system: SystemSpec,
        system_params: serde_json::Value,
        state_names: Vec<String>,
        dim: usize,
        method: &str,
    ) -> Self {
        Self {
            format: MODEL_FORMAT.into(),
            system,
            system_params,
            state_names,
            observables: ObservablesKind::Dictionary,
            hidden: Vec::new(),
            dim,
            method: method.into(),
            failure: None,
            stable: None,
            inputs: None,
        }
    }

    /// [`ModelInfo::of_dictionary`] with the parameters and state names of `sys`, the system
    /// `system` names.
    pub fn of_dictionary_on(
        system: SystemSpec,
        sys: &dyn crate::system::System,
        dim: usize,
        method: &str,
    ) -> Self {
        let names = sys.state_names().iter().map(|n| n.to_string()).collect();
        Self::of_dictionary(system, sys.params(), names, dim, method)
    }

    /// The overrides of the system the model was made on, from `system_params` (`dt`, `b`,
    /// `u_max`; absent ones take the defaults): the commands that run the true system
    /// (`fit-inputs`, `control`) run that one, not the default plant.
    pub fn system_options(&self) -> Result<SystemOptions> {
        let get = |key: &str| -> Result<Option<f64>> {
            match self.system_params.get(key) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(v) => v.as_f64().map(Some).ok_or_else(|| {
                    Error::invalid(
                        "model.json system_params",
                        format!("{key} = {v}"),
                        "numbers",
                    )
                }),
            }
        };
        // A system file's parameters are its own; `damping` and `dt` are the two the
        // options can override, and its input box is kept in model.json's inputs.
        Ok(match self.system {
            SystemSpec::Builtin(_) => SystemOptions {
                dt: get("dt")?,
                damping: get("b")?,
                u_max: get("u_max")?,
            },
            SystemSpec::File(_) => SystemOptions {
                dt: get("dt")?,
                damping: get("damping")?,
                u_max: None,
            },
            SystemSpec::External(_) => SystemOptions::default(),
        })
    }
}

/// Writes the observables `lift` and the f64 `a` into the existing directory `dir`,
/// `stable` (`A_stable.npy`) when `info.stable` describes one and `b` (`B.npy`) when
/// `info.inputs` does.
pub fn save(
    dir: &Path,
    lift: Lift<'_>,
    a: &DMatrix<f64>,
    stable: Option<&DMatrix<f64>>,
    b: Option<&DMatrix<f64>>,
    info: &ModelInfo,
) -> Result<()> {
    if b.is_some() != info.inputs.is_some()
        || stable.is_some() != info.stable.is_some()
        || lift.kind() != info.observables
    {
        return Err(crate::error::shape(
            "model.json",
            "exactly the observables and the matrices saved beside A described",
            format!(
                "{:?} lift and {:?} observables, B {} and inputs {}, A_stable {} and stable {}",
                lift.kind(),
                info.observables,
                b.is_some(),
                info.inputs.is_some(),
                stable.is_some(),
                info.stable.is_some()
            ),
        ));
    }
    match lift {
        Lift::Encoder(network) => {
            let bytes = network
                .clone()
                .map(&mut NumberedIds(0))
                .into_record()
                .into_bytes()
                .map_err(|e| Error::File {
                    path: dir.join("encoder.bpk"),
                    message: format!("serialising the encoder: {e}"),
                })?;
            write_atomic(&dir.join("encoder.bpk"), &bytes)?;
        }
        Lift::Dictionary(dict) => super::dictionary::save(dir, dict)?,
    }
    write_matrix_npy(&dir.join("A.npy"), a)?;
    if let Some(a) = stable {
        write_matrix_npy(&dir.join("A_stable.npy"), a)?;
    }
    if let Some(b) = b {
        write_matrix_npy(&dir.join("B.npy"), b)?;
    }
    // A system file travels with the model: a copy beside it, which model.json names by
    // its file name, so the model loads from anywhere the directory is moved.
    let mut info = info.clone();
    if let SystemSpec::File(path) = &info.system {
        let name = path
            .file_name()
            .map(std::path::PathBuf::from)
            .ok_or_else(|| file_error(path, "a system file path without a file name"))?;
        let text = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        write_atomic(&dir.join(&name), &text)?;
        info.system = SystemSpec::File(name);
    }
    write_json(&dir.join("model.json"), &info)
}

/// The system file a model's `model.json` names, resolved: a relative path against the
/// model's directory (where [`save`] copies the file), else, for models saved before the
/// copy, against the working directory. Only a regular `.toml` file is read: a name
/// edited to `/etc/passwd` or a FIFO (which would block the read) is refused.
fn model_system_file(dir: &Path, info_path: &Path, named: &Path) -> Result<std::path::PathBuf> {
    let beside = dir.join(named);
    let path = if named.is_relative() && beside.exists() {
        beside
    } else {
        named.to_path_buf()
    };
    let regular = std::fs::metadata(&path).is_ok_and(|m| m.is_file());
    if !regular || path.extension().is_none_or(|e| e != "toml") {
        return Err(file_error(
            info_path,
            format!(
                "names the system file {}, which is not a regular .toml file{}",
                path.display(),
                if path.exists() {
                    ""
                } else {
                    " (it does not exist)"
                }
            ),
        ));
    }
    Ok(path)
}

/// A loaded model: its description, its observables (an encoder, [`Dictionary::Encoder`],
/// or a fixed dictionary) with its `A`, and the stable `A` when the model has one.
#[derive(Debug, Clone)]
pub struct LoadedModel {
    pub info: ModelInfo,
    pub observables: Dictionary,
    pub a: DMatrix<f64>,
    pub stable: Option<DMatrix<f64>>,
    /// `B` of a model with inputs.
    pub b: Option<DMatrix<f64>>,
}

/// The model directory of `path`: `path/model` for a run directory, else `path`.
pub fn model_dir(path: &Path) -> std::path::PathBuf {
    if path.join("model").join("model.json").is_file() {
        path.join("model")
    } else {
        path.to_path_buf()
    }
}

/// The directory a command reading the model at `path` must not write into: the run
/// directory holding it (its metrics, figures and the model itself), or the model
/// directory when it is not inside a run.
pub fn protected_dir(path: &Path) -> std::path::PathBuf {
    let dir = model_dir(path);
    match dir.parent() {
        Some(run) if run.join(super::output::RUN_MARKER).is_file() => run.to_path_buf(),
        _ => dir,
    }
}

/// Loads a model directory written by [`save`] (or a run directory holding `model/`),
/// checking the three files against each other: the system's state names, the
/// architecture, the matrix's shape. Every error names the file it is about.
pub fn load(path: &Path) -> Result<LoadedModel> {
    load_for(path, None)
}

/// [`load`] with the system given by the caller instead of rebuilt from `model.json`'s
/// name: what a model of a system of functions needs (`external:<name>` names it but
/// cannot rebuild it). The system must be the one `model.json` names, with its state
/// names; `None` is [`load`].
pub fn load_for(path: &Path, system: Option<&SystemSpec>) -> Result<LoadedModel> {
    let dir = model_dir(path);
    let info_path = dir.join("model.json");
    let (info, sys) = read_info(&info_path, system)?;
    let mut observables = match info.observables {
        ObservablesKind::Encoder => {
            Dictionary::Encoder(read_encoder(&dir.join("encoder.bpk"), &info)?)
        }
        ObservablesKind::Dictionary => super::dictionary::load(&dir, sys.as_ref())?,
    };
    let m = observables.dim();
    if m != info.dim {
        return Err(file_error(
            &info_path,
            format!("says {} observables, its dictionary lifts to {m}", info.dim),
        ));
    }
    let a = read_matrix(&dir.join("A.npy"), m, m)?;
    let stable = match &info.stable {
        Some(_) => Some(read_matrix(&dir.join("A_stable.npy"), m, m)?),
        None => None,
    };
    let b = match &info.inputs {
        Some(inputs) => {
            check_inputs(&info_path, &info, inputs, sys.as_ref())?;
            let cols = inputs.class.regressors(m, sys.input_dim());
            Some(read_matrix(&dir.join("B.npy"), m, cols)?)
        }
        None => None,
    };
    if let Dictionary::Encoder(e) = &mut observables {
        e.a = a.clone();
    }
    Ok(LoadedModel {
        info,
        observables,
        a,
        stable,
        b,
    })
}

impl LoadedModel {
    /// The model as the MPC takes it (`bkde control`): `A`, `B`, how the inputs enter, the
    /// state names and the input box it was fitted on. A model without inputs is an error.
    pub fn control_model(&self) -> Result<crate::experiment::control::ControlModel> {
        let (Some(b), Some(inputs)) = (&self.b, &self.info.inputs) else {
            return Err(Error::Config(format!(
                "this {} model has no inputs (no B): fit one with inputs first (bkde fit-inputs)",
                self.info.system
            )));
        };
        Ok(crate::experiment::control::ControlModel {
            label: match inputs.class {
                crate::control::ModelClass::Linear => format!("koopman ({})", self.info.method),
                class => format!("koopman ({}, {class})", self.info.method),
            },
            obs: self.observables.clone(),
            a: self.a.clone(),
            b: b.clone(),
            class: inputs.class,
            state_names: self.info.state_names.clone(),
            bounds: inputs.bounds.clone(),
        })
    }

    /// The encoder of a model of learned observables; `None` for a fixed dictionary.
    pub fn encoder(&self) -> Option<&HostEncoder> {
        match &self.observables {
            Dictionary::Encoder(e) => Some(e),
            _ => None,
        }
    }
}

/// `model.json`, checked: its format, and state names that are its system's (`given`, or
/// the one it names).
fn read_info(
    info_path: &Path,
    given: Option<&SystemSpec>,
) -> Result<(ModelInfo, Box<dyn crate::system::System>)> {
    let text = std::fs::read_to_string(info_path).map_err(|e| Error::io(info_path, e))?;
    let not_model =
        |e: serde_json::Error| file_error(info_path, format!("not a bkde model description ({e})"));
    let mut value: serde_json::Value = serde_json::from_str(&text).map_err(not_model)?;
    if let Some(given) = given {
        let named = value
            .get("system")
            .and_then(|s| s.as_str())
            .unwrap_or_default();
        // A system file is copied beside the model and named there by its file name.
        let same_file = match given {
            SystemSpec::File(p) => p.file_name() == Path::new(named).file_name(),
            _ => false,
        };
        if named != given.to_string() && !same_file {
            return Err(file_error(
                info_path,
                format!("a model of the {named} system, not of {given}"),
            ));
        }
        // The name is checked; the system is the caller's. A name such as
        // `external:<name>` does not parse back into a system, so the description is
        // read with a built-in's name standing in, then given the caller's system.
        value["system"] = serde_json::Value::String(SystemSpec::default().to_string());
    }
    let mut info: ModelInfo = serde_json::from_value(value).map_err(not_model)?;
    if let Some(given) = given {
        info.system = given.clone();
    }
    if let SystemSpec::File(named) = &info.system {
        let dir = info_path.parent().unwrap_or(Path::new("."));
        info.system = SystemSpec::File(model_system_file(dir, info_path, named)?);
    }
    if info.format != MODEL_FORMAT {
        return Err(file_error(
            info_path,
            format!("model format `{}` (expected `{MODEL_FORMAT}`)", info.format),
        ));
    }
    let sys = info
        .system_options()
        .and_then(|opts| info.system.build(opts))
        .map_err(|e| file_error(info_path, e.to_string()))?;
    if info.state_names != sys.state_names() {
        return Err(file_error(
            info_path,
            format!(
                "state names {:?} are not those of the {} system ({:?})",
                info.state_names,
                info.system,
                sys.state_names()
            ),
        ));
    }
    Ok((info, sys))
}

/// The encoder of `encoder.bpk` as its f64 host copy, checked against `info`'s network.
fn read_encoder(bpk: &Path, info: &ModelInfo) -> Result<HostEncoder> {
    let d = info.state_names.len();
    let device = Device::flex();
    let net = Network::new(d, &info.hidden, &device).map_err(|e| file_error(bpk, e.to_string()))?;
    let bytes = std::fs::read(bpk).map_err(|e| Error::io(bpk, e))?;
    let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| file_error(bpk, format!("not a burn record ({e})")))?;
    let net = net
        .try_load_record(record)
        .map_err(|e| file_error(bpk, format!("does not fit model.json's network ({e})")))?;
    let encoder = net.to_host().map_err(|e| file_error(bpk, e.to_string()))?;
    if encoder.state_dim() != d || encoder.hidden() != info.hidden || encoder.dim() != info.dim {
        return Err(file_error(
            bpk,
            format!(
                "the encoder is {} -> {:?} -> {}, model.json says {d} -> {:?} -> {}",
                encoder.state_dim(),
                encoder.hidden(),
                encoder.dim(),
                info.hidden,
                info.dim
            ),
        ));
    }
    Ok(encoder)
}

/// A finite `rows x cols` matrix from the `.npy` file `path` (`rows`: the observables'
/// dimension).
fn read_matrix(path: &Path, rows: usize, cols: usize) -> Result<DMatrix<f64>> {
    let hint = format!(" (the observables lift to {rows})");
    let a = super::read_saved_npy(path, Some(rows), cols, &hint)?;
    Ok(DMatrix::from_row_slice(rows, cols, &a))
}

/// `model.json`'s inputs: those of the system, in a box that is not empty.
fn check_inputs(
    info_path: &Path,
    info: &ModelInfo,
    inputs: &InputInfo,
    sys: &dyn crate::system::System,
) -> Result<()> {
    let p = sys.input_dim();
    if inputs.names.len() != p
        || inputs.bounds.len() != p
        || inputs
            .names
            .iter()
            .zip(sys.input_names())
            .any(|(a, b)| a != b)
    {
        return Err(file_error(
            info_path,
            format!(
                "inputs {:?} are not those of the {} system ({:?})",
                inputs.names,
                info.system,
                sys.input_names()
            ),
        ));
    }
    if let Some(b) = inputs
        .bounds
        .iter()
        .find(|b| !(b.lo.is_finite() && b.hi.is_finite() && b.lo <= b.hi))
    {
        return Err(file_error(
            info_path,
            format!("the input box [{}, {}] is empty", b.lo, b.hi),
        ));
    }
    let limit = crate::system::MAX_INPUT_BOUND;
    if let Some(b) = inputs
        .bounds
        .iter()
        .find(|b| b.lo.abs() > limit || b.hi.abs() > limit)
    {
        return Err(file_error(
            info_path,
            format!("the input box [{}, {}] reaches past ±{limit:e}", b.lo, b.hi),
        ));
    }
    Ok(())
}

/// Numbers the parameters in the order burn visits them (it draws their ids at random), so
/// that identical runs save identical `encoder.bpk` files; loading ignores the ids.
struct NumberedIds(u64);

impl burn::module::ModuleMapper for NumberedIds {
    fn map_float<const D: usize>(
        &mut self,
        param: burn::module::Param<burn::prelude::Tensor<D>>,
    ) -> burn::module::Param<burn::prelude::Tensor<D>> {
        self.0 += 1;
        let (_, value, _) = param.consume();
        burn::module::Param::initialized(burn::module::ParamId::from(self.0), value)
    }
}

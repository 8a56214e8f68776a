//! A trained B-KDE model on disk, and back: `model/` in a run directory holds
//!
//! - `encoder.bpk`: the burn record of the [`Network`] (encoder and linear layer, f32);
//! - `A.npy`: the kept Koopman matrix in f64 (the linear layer holds it rounded to f32);
//! - `model.json`: what is needed to rebuild it (system, state names, architecture).
//!
//! `bkde predict` loads the three and rolls the f64 model out; the predictions are those
//! the run itself reports, bit for bit.

use std::path::Path;

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::{read_npy, write_atomic, write_json, write_matrix_npy};
use crate::encoder::network::{HostEncoder, Network};
use crate::error::{Error, Result};
use crate::observables::Observables;
use crate::system::SystemKind;

/// Format tag of `model.json`.
pub const MODEL_FORMAT: &str = "bkde-model-1";

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub format: String,
    pub system: SystemKind,
    pub system_params: serde_json::Value,
    pub state_names: Vec<String>,
    pub hidden: Vec<usize>,
    /// `d + m`.
    pub dim: usize,
    /// Which method's `A` this is (`bkde`, or `kde` when B-KDE did not run).
    pub method: String,
}

/// Writes `network` and the f64 `model` into the existing directory `dir`.
pub fn save(dir: &Path, network: &Network, model: &HostEncoder, info: &ModelInfo) -> Result<()> {
    let bytes = network
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| Error::Training(format!("serialising the encoder: {e}")))?;
    write_atomic(&dir.join("encoder.bpk"), &bytes)?;
    write_matrix_npy(&dir.join("A.npy"), &model.a)?;
    write_json(&dir.join("model.json"), info)
}

/// A loaded model: its description and the f64 encoder with its `A`.
#[derive(Debug, Clone)]
pub struct LoadedModel {
    pub info: ModelInfo,
    pub encoder: HostEncoder,
}

/// Loads a model directory written by [`save`] (or a run directory holding `model/`).
pub fn load(path: &Path) -> Result<LoadedModel> {
    let dir = if path.join("model").join("model.json").is_file() {
        path.join("model")
    } else {
        path.to_path_buf()
    };
    let info_path = dir.join("model.json");
    let text = std::fs::read_to_string(&info_path).map_err(|e| Error::io(&info_path, e))?;
    let info: ModelInfo = serde_json::from_str(&text)?;
    if info.format != MODEL_FORMAT {
        return Err(Error::invalid("model format", &info.format, "bkde-model-1"));
    }
    let d = info.state_names.len();
    let device = Device::flex();
    let net = Network::new(d, &info.hidden, &device)?;
    let bpk = dir.join("encoder.bpk");
    let bytes = std::fs::read(&bpk).map_err(|e| Error::io(&bpk, e))?;
    let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| Error::Training(format!("{}: {e}", bpk.display())))?;
    let net = net
        .try_load_record(record)
        .map_err(|e| Error::Training(format!("{}: {e}", bpk.display())))?;
    let mut encoder = net.to_host()?;
    let (rows, cols, a) = read_npy(&dir.join("A.npy"))?;
    if (rows, cols) != (encoder.dim(), encoder.dim()) || info.dim != encoder.dim() {
        return Err(Error::Dimension(format!(
            "A.npy is {rows}x{cols}, the encoder lifts to {}",
            encoder.dim()
        )));
    }
    encoder.a = DMatrix::from_row_slice(rows, cols, &a);
    Ok(LoadedModel { info, encoder })
}

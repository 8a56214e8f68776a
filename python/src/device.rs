//! The device of a call (`"cpu"`, `"gpu"`, `"gpu:f64"`, `"auto"`): its compute, and the GPU
//! context burn trains on, kept once per choice.

use std::sync::{Arc, Mutex, OnceLock};

use bkde::backend::device::{select as select_device, DeviceChoice};
use bkde::backend::gpu::{GpuContext, GpuOptions, GpuPrecision};
use bkde::backend::Compute;
use pyo3::prelude::*;

use crate::errors::*;

/// A device: the compute, and the GPU context burn trains on when it is a GPU.
pub(crate) type Device = (Arc<dyn Compute>, Option<Arc<GpuContext>>);

/// The device of a choice, opened once per process: `cpu`, `gpu` or `auto`, with the GPU
/// kernels' precision after a colon (`gpu:f32`; `auto` when not given, as
/// `--gpu-precision`).
pub(crate) fn device(py: Python<'_>, device: &str) -> PyResult<Device> {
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
pub(crate) fn compute(py: Python<'_>, device: &str) -> PyResult<Arc<dyn Compute>> {
    Ok(self::device(py, device)?.0)
}

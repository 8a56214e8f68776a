//! `bkde._bkde`: the Python package's extension module, one more thin front-end on bkde's
//! experiment layer (like the CLI). numpy arrays in and out; the GIL is released during
//! bkde's work and taken back only to call a user's function; bkde's errors become Python
//! exceptions with its messages. The package `bkde` (python/bkde) wraps it in estimators.

mod arrays;
mod device;
mod edmd;
mod errors;
mod inputs;
mod koopman;
mod mpc;
mod progress;
mod simulate;
mod system;

use pyo3::prelude::*;

use crate::{edmd::*, inputs::*, koopman::*, mpc::*, system::*};

#[pymodule]
fn _bkde(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PySystem>()?;
    m.add_class::<PyEdmdModel>()?;
    m.add_class::<PyKoopmanModel>()?;
    m.add_class::<PyInputModel>()?;
    m.add_class::<PyMpc>()?;
    m.add_function(wrap_pyfunction!(inputs::fit_edmdc, m)?)?;
    m.add_function(wrap_pyfunction!(koopman::fit_bkde, m)?)?;
    m.add_function(wrap_pyfunction!(koopman::load_model, m)?)?;
    m.add_function(wrap_pyfunction!(koopman::fit_inputs, m)?)?;
    m.add_function(wrap_pyfunction!(simulate::sample, m)?)?;
    m.add_function(wrap_pyfunction!(simulate::flow_map, m)?)?;
    m.add_function(wrap_pyfunction!(simulate::simulate, m)?)?;
    m.add_function(wrap_pyfunction!(edmd::fit_edmd, m)?)?;
    m.add_function(wrap_pyfunction!(edmd::merge_factors, m)?)?;
    m.add_function(wrap_pyfunction!(edmd::merge_plan, m)?)?;
    m.add_function(wrap_pyfunction!(edmd::factor_info, m)?)?;
    m.add_function(wrap_pyfunction!(system::rebuild_system, m)?)?;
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

//! bkde's errors as Python exceptions (a user function's own exception as the cause), the
//! GIL released around bkde's work, named choices, warnings.

use std::sync::{Arc, Mutex};

use bkde::Error;
use pyo3::exceptions::{
    PyFileNotFoundError, PyKeyboardInterrupt, PyMemoryError, PyOSError, PyPermissionError,
    PyRuntimeError, PyValueError,
};
use pyo3::prelude::*;

/// Where a user function's own exception waits while bkde unwinds, to become the cause of
/// the exception bkde raises (or to be raised as it is: a `KeyboardInterrupt`).
pub(crate) type Stash = Arc<Mutex<Option<PyErr>>>;

pub(crate) fn stash_take(stash: &Stash) -> Option<PyErr> {
    stash.lock().unwrap_or_else(|e| e.into_inner()).take()
}

/// bkde's error as the Python exception a user expects: `ValueError` for bad values,
/// shapes and files, `FileNotFoundError` / `PermissionError` / `OSError` for the file
/// system, `MemoryError`, and `RuntimeError` for failures of a run (a user function, the
/// GPU, the linear algebra). A user function's exception is its `__cause__`; a
/// `KeyboardInterrupt` raised in one is raised as it is.
pub(crate) fn to_py(py: Python<'_>, e: Error, stash: Option<&Stash>) -> PyErr {
    let cause = stash.and_then(stash_take);
    if let Some(c) = &cause {
        if c.is_instance_of::<PyKeyboardInterrupt>(py) {
            return c.clone_ref(py);
        }
    }
    let msg = e.to_string();
    let err = match &e {
        Error::Io { err, .. } => match err.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        Error::Memory { .. } => PyMemoryError::new_err(msg),
        Error::External { .. }
        | Error::NoAdapter { .. }
        | Error::Gpu(_)
        | Error::Internal(_)
        | Error::LinearAlgebra(_)
        | Error::Training(_)
        | Error::Plot(_)
        | Error::Json(_) => PyRuntimeError::new_err(msg),
        _ => PyValueError::new_err(msg),
    };
    if let Some(c) = cause {
        err.set_cause(py, Some(c));
    }
    err
}

/// Runs `work` without the GIL; its error as a Python exception.
pub(crate) fn detached<T: Send>(
    py: Python<'_>,
    stash: Option<&Stash>,
    work: impl FnOnce() -> bkde::Result<T> + Send,
) -> PyResult<T> {
    py.detach(work).map_err(|e| to_py(py, e, stash))
}

pub(crate) fn choice<T: std::str::FromStr<Err = Error>>(py: Python<'_>, s: &str) -> PyResult<T> {
    s.parse().map_err(|e| to_py(py, e, None))
}

/// A Python `UserWarning`.
pub(crate) fn warn(py: Python<'_>, message: &str) -> PyResult<()> {
    py.import("warnings")?.call_method1("warn", (message,))?;
    Ok(())
}

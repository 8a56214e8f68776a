//! Progress to a Python callback and Ctrl-C: a fit runs on a thread of its own while the
//! calling thread polls for signals.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use bkde::util::progress::Progress;
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError};
use pyo3::prelude::*;

use crate::errors::*;

/// The unwinding payload of an interrupted fit ([`Watch`]).
pub(crate) struct Interrupted;

/// How often the thread waiting for a fit asks Python for pending signals.
pub(crate) const SIGNAL_POLL: Duration = Duration::from_millis(20);

/// The stack of a fit's thread: a main thread's (8 MiB), not a spawned thread's 2 MiB, so
/// a fit runs as it would on the calling thread.
pub(crate) const FIT_STACK_BYTES: usize = 8 << 20;

/// The progress of a fit run from Python: reported to a callable `callback(phase, done,
/// total)` at most every 0.1 s within a phase (when there is one), and a watch for Ctrl-C.
/// The fit runs on a thread of its own while the calling thread waits and asks Python for
/// pending signals ([`interruptible`]); a `KeyboardInterrupt` raises the `interrupted`
/// flag, and the fit's next report, from whichever thread (bkde's experiments report
/// between blocks, epochs and stages, some of them from pool threads), unwinds it to
/// [`interruptible`], which raises the interrupt. The fits write no files, so nothing is
/// left half-written.
pub(crate) struct Watch {
    pub(crate) callback: Option<Py<PyAny>>,
    pub(crate) phase: Mutex<(String, Option<u64>, Instant)>,
    /// Set by the waiting thread when Python raised on a signal; `error` holds the raise.
    pub(crate) interrupted: AtomicBool,
    /// The callback's exception (raised after the fit), or the interrupt.
    pub(crate) error: Mutex<Option<PyErr>>,
}

impl Watch {
    pub(crate) fn new(callback: Option<Py<PyAny>>) -> Self {
        Self {
            callback,
            phase: Mutex::new((String::new(), None, Instant::now())),
            interrupted: AtomicBool::new(false),
            error: Mutex::new(None),
        }
    }

    /// Called by the waiting thread with what Python's signal handler raised.
    pub(crate) fn interrupt(&self, e: PyErr) {
        *self.error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
        self.interrupted.store(true, Ordering::SeqCst);
    }

    pub(crate) fn call(&self, phase: &str, done: u64, total: Option<u64>) {
        if let Some(cb) = &self.callback {
            Python::attach(|py| {
                if let Err(e) = cb.bind(py).call1((phase, done, total)) {
                    self.error.lock().unwrap().get_or_insert(e);
                }
            })
        }
        self.poll();
    }

    /// Unwinds with [`Interrupted`] once the waiting thread has seen a signal handler raise
    /// (a `KeyboardInterrupt`, or another handler's exception). Any thread may call it.
    pub(crate) fn poll(&self) {
        if self.interrupted.load(Ordering::SeqCst) {
            std::panic::resume_unwind(Box::new(Interrupted));
        }
    }

    /// The callback's exception or the interrupt, if any.
    pub(crate) fn take_error(&self) -> Option<PyErr> {
        self.error.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

impl Progress for Watch {
    fn begin(&self, phase: &str, total: Option<u64>) {
        *self.phase.lock().unwrap() = (phase.to_string(), total, Instant::now());
        self.call(phase, 0, total);
    }

    fn advance(&self, done: u64) {
        let (phase, total) = {
            let mut p = self.phase.lock().unwrap();
            if p.2.elapsed() < Duration::from_millis(100) {
                drop(p);
                self.poll();
                return;
            }
            p.2 = Instant::now();
            (p.0.clone(), p.1)
        };
        self.call(&phase, done, total);
    }

    fn finish(&self) {
        let (phase, total) = {
            let p = self.phase.lock().unwrap();
            (p.0.clone(), p.1)
        };
        self.call(&phase, total.unwrap_or(1), total);
    }

    fn message(&self, _msg: &str) {
        self.poll();
    }
}

/// Runs a fit without the GIL, watched by `watch`: a `KeyboardInterrupt` while it runs is
/// raised as it is, a callback's exception after it, bkde's error as a Python exception.
///
/// The work runs on a thread of its own (with a main thread's stack); this thread waits
/// for it and asks Python for pending signals every [`SIGNAL_POLL`], so a Ctrl-C is seen
/// whichever thread the fit reports from. Python runs signal handlers on its main thread
/// only: a fit called from another Python thread is not interrupted, as a `time.sleep`
/// there is not.
pub(crate) fn interruptible<T: Send>(
    py: Python<'_>,
    stash: Option<&Stash>,
    watch: &Watch,
    work: impl FnOnce() -> bkde::Result<T> + Send,
) -> PyResult<T> {
    let result = py.detach(|| {
        let waiter = std::thread::current();
        std::thread::scope(|scope| {
            let worker = std::thread::Builder::new()
                .name("bkde-fit".into())
                .stack_size(FIT_STACK_BYTES)
                .spawn_scoped(scope, move || {
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work));
                    waiter.unpark();
                    r
                })?;
            while !worker.is_finished() {
                std::thread::park_timeout(SIGNAL_POLL);
                if !watch.interrupted.load(Ordering::SeqCst) {
                    if let Some(e) = Python::attach(|py| py.check_signals().err()) {
                        watch.interrupt(e);
                    }
                }
            }
            // The work's own panics were caught inside it.
            Ok::<_, std::io::Error>(worker.join().unwrap_or_else(|p| Err(p)))
        })
    });
    let result = result
        .map_err(|e| PyRuntimeError::new_err(format!("could not start the fit's thread: {e}")))?;
    match result {
        Ok(Ok(v)) => match watch.take_error() {
            Some(e) => Err(e),
            None => Ok(v),
        },
        Ok(Err(e)) => Err(to_py(py, e, stash)),
        Err(payload) if payload.is::<Interrupted>() => Err(watch
            .take_error()
            .unwrap_or_else(|| PyKeyboardInterrupt::new_err("interrupted"))),
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

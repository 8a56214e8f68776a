//! Progress reporting without printing: the library announces phases and counts, the
//! command line draws them.

/// Receives progress of long-running work.
pub trait Progress: Sync {
    /// A new phase begins; `total` is its amount of work where known.
    fn begin(&self, phase: &str, total: Option<u64>);
    /// `done` units of the current phase are finished.
    fn advance(&self, done: u64);
    /// The current phase is finished.
    fn finish(&self);
    /// A short status line for the current phase (e.g. the latest loss).
    fn message(&self, _msg: &str) {}
}

/// Progress that goes nowhere.
#[derive(Debug, Clone, Copy, Default)]
pub struct Silent;

impl Progress for Silent {
    fn begin(&self, _phase: &str, _total: Option<u64>) {}
    fn advance(&self, _done: u64) {}
    fn finish(&self) {}
}

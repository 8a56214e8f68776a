//! Whether a computation's memory fits the machine, decided before the work: an estimate
//! larger than the physical memory is refused with a message instead of aborting on an
//! allocation (or swapping for minutes) later.

use crate::error::{Error, Result};

/// Physical memory in bytes (Linux: `MemTotal` of `/proc/meminfo`); `None` where unknown.
pub fn physical_bytes() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// An error unless `bytes` (an estimate of what `what` holds at once) fits in physical
/// memory; where that is unknown, 1 TiB stands in for it.
pub fn check_fits(what: impl FnOnce() -> String, bytes: f64, hint: &'static str) -> Result<()> {
    let limit = physical_bytes().unwrap_or(1024.0 * 1024.0 * 1024.0 * 1024.0);
    if bytes.is_finite() && bytes <= limit {
        return Ok(());
    }
    Err(Error::Memory {
        what: what(),
        size: format!("{:.1} GB", bytes * 1e-9),
        hint,
    })
}

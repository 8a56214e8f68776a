//! What a run merged from shards gets instead of its pairs ([`Merged`]) and reports of them
//! ([`ShardReport`]): the data between [`super::shard`], which makes it, and
//! [`super::edmd`], which solves it.

use serde::Serialize;

use crate::kde::factor_file::Piece;
use crate::kde::Factor;

/// What a merged run reports of its shards (`metrics.json`'s `shards`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ShardReport {
    /// Shards the run was cut into.
    pub count: u64,
    /// The precision the shards computed in.
    pub precision: String,
    /// Each shard's range, rows, device and seconds.
    pub pieces: Vec<Piece>,
    /// Seconds of the merge (the files' tree of QRs or sums).
    pub merge_s: f64,
}

/// A complete merged factor, checked against a configuration: what
/// [`super::edmd::run_with`] solves instead of reducing pairs. Only
/// [`super::shard::merged`] makes one, so a `Merged` is always of its configuration's run.
#[derive(Debug, Clone)]
pub struct Merged {
    pub(crate) factor: Factor,
    /// The sampler's indices behind it.
    pub(crate) raw_count: u64,
    pub(crate) report: ShardReport,
}

impl Merged {
    /// The run's factor.
    pub fn factor(&self) -> &Factor {
        &self.factor
    }
    /// The sampler's indices behind it.
    pub fn raw_count(&self) -> u64 {
        self.raw_count
    }
    /// Its shards.
    pub fn report(&self) -> &ShardReport {
        &self.report
    }
}

impl std::fmt::Display for ShardReport {
    /// One line: the shards, their rows, the slowest and the sum of their seconds.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let rows: u64 = self.pieces.iter().map(|p| p.rows).sum();
        let total: f64 = self.pieces.iter().map(|p| p.seconds).sum();
        let slowest = self.pieces.iter().map(|p| p.seconds).fold(0.0, f64::max);
        let mut devices: Vec<&str> = self.pieces.iter().map(|p| p.device.as_str()).collect();
        devices.sort_unstable();
        devices.dedup();
        writeln!(
            f,
            "shards: {} merged ({rows} rows, {}), slowest {slowest:.2} s, all {total:.2} s, \
             merge {:.3} s; on {}",
            self.count,
            self.precision,
            self.merge_s,
            devices.join(", ")
        )
    }
}

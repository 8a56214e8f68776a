//! Quasi-Monte Carlo sample sets: Halton points scaled to a system's box and kept where
//! `H(x) <= H_max` (paper §III, Fig. 1).

pub mod qmc;
pub mod sampler;
pub mod stream;

pub use sampler::{Sampler, SamplerKind};

use serde::Serialize;

use crate::backend::Compute;
pub use crate::backend::SampleBlock;
use crate::error::{Error, Result};
use crate::sampling::qmc::MAX_INDEX;
use crate::system::System;

/// Halton indices processed per block when streaming.
pub const BLOCK: u64 = 1 << 18;
/// Most state values a sample set holds in memory (2^31 f64 = 16 GiB).
pub const MAX_SET_VALUES: u64 = 1 << 31;
/// Most raw Halton indices an `Accepted` request draws (the GPU's `u32` index range; ~90 s
/// of sampling on two CPU cores). A request that needs more is refused as soon as the
/// acceptance seen so far says so ([`for_each_block`]); `Raw` requests have no such cap.
pub const MAX_ACCEPTED_DRAW: u64 = 1 << 32;
/// Raw indices drawn before the acceptance seen so far is trusted to refuse a request.
const ACCEPTANCE_PROBE: u64 = 1 << 22;

/// How many points to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleRequest {
    /// Exactly this many raw Halton indices; keep those in the region.
    Raw(u64),
    /// Draw raw indices until this many lie in the region.
    Accepted(u64),
}

impl SampleRequest {
    /// The raw indices a request draws, when it says (for progress bars).
    pub fn raw_total(self) -> Option<u64> {
        match self {
            Self::Raw(n) => Some(n),
            Self::Accepted(_) => None,
        }
    }

    fn check(self) -> Result<Self> {
        match self {
            Self::Raw(0) | Self::Accepted(0) => Err(Error::EmptySampleSet(
                "a sample count of 0 was requested (expected at least 1)".into(),
            )),
            Self::Raw(n) | Self::Accepted(n) if n >= MAX_INDEX => {
                Err(Error::invalid("sample count", n, "below 2^53"))
            }
            r => Ok(r),
        }
    }
}

/// An energy-bounded QMC sample set.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleSet {
    /// State dimension.
    pub dim: usize,
    /// Accepted states, row-major.
    pub states: Vec<f64>,
    /// Halton index of each accepted state.
    pub indices: Vec<u64>,
    /// First Halton index drawn.
    pub start: u64,
    /// Raw indices drawn (`start .. start + raw_count`).
    pub raw_count: u64,
}

impl SampleSet {
    /// Number of accepted states.
    pub fn len(&self) -> usize {
        self.indices.len()
    }
    /// Whether no state was accepted.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }
    /// Fraction of raw points accepted.
    pub fn acceptance(&self) -> f64 {
        self.len() as f64 / self.raw_count as f64
    }
}

/// Streams the accepted points of a request block by block (blocks of [`BLOCK`] Halton
/// indices from `start`, in index order) into `each`, without holding them. For
/// `Accepted(n)` the last block is cut at the n-th point. `progress` is called with the raw
/// indices drawn so far. Returns `(accepted, raw_count)`, `raw_count` ending at the last
/// accepted index for `Accepted`.
#[allow(clippy::too_many_arguments)]
pub fn for_each_block(
    compute: &dyn Compute,
    sys: &dyn System,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
    each: &mut dyn FnMut(SampleBlock) -> Result<()>,
) -> Result<(u64, u64)> {
    let request = request.check()?;
    let d = sys.dim();
    let max_index = sampler.max_index(d).min(MAX_INDEX);
    let (limit, target) = match request {
        SampleRequest::Raw(n) => (n, u64::MAX),
        SampleRequest::Accepted(n) => (MAX_ACCEPTED_DRAW.min(max_index - start.min(max_index)), n),
    };
    let mut drawn = 0u64;
    let mut accepted = 0u64;
    let mut last_index = None;
    while drawn < limit && accepted < target {
        let count = BLOCK.min(limit - drawn);
        let mut block = compute.sample_block_with(sys, sampler, start + drawn, count)?;
        drawn += count;
        let room = (target - accepted) as usize;
        if block.indices.len() > room {
            block.indices.truncate(room);
            block.states.truncate(room * d);
        }
        accepted += block.indices.len() as u64;
        if let Some(&i) = block.indices.last() {
            last_index = Some(i);
        }
        if !block.indices.is_empty() {
            each(block)?;
        }
        progress(drawn);
        if let SampleRequest::Accepted(n) = request {
            unreachable_request(sys, n, accepted, drawn, limit)?;
        }
    }
    if accepted == 0 {
        return Err(Error::EmptySampleSet(format!(
            "none of the {drawn} raw Halton points lies in the {} energy region",
            sys.name()
        )));
    }
    let raw_count = match (request, last_index) {
        (SampleRequest::Accepted(_), Some(i)) => i + 1 - start,
        _ => drawn,
    };
    Ok((accepted, raw_count))
}

/// Refuses an `Accepted(n)` request that `accepted` points in the first `drawn` indices
/// say cannot be met within `limit` indices: the projection `n · drawn / (accepted + 1)`
/// (the `+ 1` an optimistic rate, so a reachable request is never refused) once
/// [`ACCEPTANCE_PROBE`] indices are in, and any request still short at the limit.
fn unreachable_request(
    sys: &dyn System,
    n: u64,
    accepted: u64,
    drawn: u64,
    limit: u64,
) -> Result<()> {
    if accepted >= n {
        return Ok(());
    }
    let needed = n as f64 * drawn as f64 / (accepted + 1) as f64;
    if drawn < limit && (drawn < ACCEPTANCE_PROBE || needed <= limit as f64) {
        return Ok(());
    }
    let rate = if accepted == 0 {
        format!(
            "no point of the first {drawn} Halton indices lies in the {} region",
            sys.name()
        )
    } else {
        format!(
            "the {} region accepts {accepted} of the first {drawn} Halton points (about 1 in {:.2e})",
            sys.name(),
            drawn as f64 / accepted as f64
        )
    };
    let (bound, cap) = (
        if accepted == 0 { "more than" } else { "~" },
        if limit == MAX_ACCEPTED_DRAW {
            "2^32".to_string()
        } else {
            limit.to_string()
        },
    );
    Err(Error::EmptySampleSet(format!(
        "{rate}: {n} accepted points would need {bound} {needed:.1e} raw indices, past the {cap} \
         a request for accepted points may draw (widen the region, or request raw indices)"
    )))
}

/// Draws a sample set from Halton index `start` on, streaming blocks of [`BLOCK`] indices
/// through `compute` ([`for_each_block`]). `progress` is called with the raw indices drawn
/// so far.
pub fn sample(
    compute: &dyn Compute,
    sys: &dyn System,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<SampleSet> {
    sample_with(compute, sys, &Sampler::default(), request, start, progress)
}

/// [`sample`] of the points of `sampler` (its indices from `start`).
pub fn sample_with(
    compute: &dyn Compute,
    sys: &dyn System,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Fn(u64),
) -> Result<SampleSet> {
    let d = sys.dim();
    let (SampleRequest::Raw(n) | SampleRequest::Accepted(n)) = request;
    if n.saturating_mul(d as u64) > MAX_SET_VALUES {
        return Err(Error::invalid(
            "sample count",
            n,
            "at most 2^31 state values in memory (a smaller count, or the streaming Gram path)",
        ));
    }
    let mut set = SampleSet {
        dim: d,
        states: Vec::new(),
        indices: Vec::new(),
        start,
        raw_count: 0,
    };
    let (_, raw_count) = for_each_block(
        compute,
        sys,
        sampler,
        request,
        start,
        progress,
        &mut |block| {
            set.states.extend_from_slice(&block.states);
            set.indices.extend_from_slice(&block.indices);
            Ok(())
        },
    )?;
    set.raw_count = raw_count;
    Ok(set)
}

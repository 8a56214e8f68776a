//! RBF dictionaries whose centres and widths come from the QMC sample set of a system
//! (this needs the sampler, which the plain [`RbfDictionary`] type does not).

use crate::cpu::Cpu;
use crate::error::{Error, Result};
use crate::observables::{RbfDictionary, RbfWidth};
use crate::sampling::{sample, SampleRequest};
use crate::system::System;

/// Halton points drawn to estimate a region's volume fraction for given centres.
const VOLUME_PROBE: u64 = 1 << 16;

impl RbfDictionary {
    /// `count` centres at the first `count` Halton points of the system's energy region
    /// (index 0 on), with the given width rule.
    pub fn halton(sys: &dyn System, count: usize, width: RbfWidth) -> Result<Self> {
        if count == 0 {
            return Err(Error::invalid("rbf count", count, "at least 1"));
        }
        let set = sample(&Cpu, sys, SampleRequest::Accepted(count as u64), 0, &|_| {})?;
        Self::with_centres(sys, &set.states, width, set.acceptance())
    }

    /// Centres at the given states (row-major, in state units). The region's volume
    /// fraction for [`RbfWidth::Spacing`] is estimated from 2^16 Halton points.
    pub fn from_states(sys: &dyn System, centres: &[f64], width: RbfWidth) -> Result<Self> {
        let probe = sample(&Cpu, sys, SampleRequest::Raw(VOLUME_PROBE), 0, &|_| {})?;
        Self::with_centres(sys, centres, width, probe.acceptance())
    }
}

//! Fixed dictionaries: RBF dictionaries whose centres and widths come from the QMC sample
//! set of a system (this needs the sampler, which the plain [`RbfDictionary`] type does
//! not), and [`Dictionary`], the one type over the fixed kinds.

use crate::cpu::Cpu;
use crate::error::{Error, Result};
use crate::observables::{Observables, RbfDictionary, RbfWidth, ShaderLift};
use crate::polynomial::PolynomialDictionary;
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

/// A fixed dictionary (the lifting `bkde edmd` fits), one type over the kinds so that a
/// run holds its dictionary by value and a backend still sees an RBF lift it can fuse
/// ([`Observables::shader_lift`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Dictionary {
    /// Gaussian RBFs on the box-normalised state.
    Rbf(RbfDictionary),
    /// Orthogonal polynomials on the box.
    Polynomial(PolynomialDictionary),
}

impl Dictionary {
    /// A short description for summaries.
    pub fn label(&self) -> String {
        match self {
            Self::Rbf(r) => format!("{} RBFs, sigma {:.4}", r.count(), r.sigma()),
            Self::Polynomial(p) => {
                let s = p.spec();
                format!(
                    "{} polynomials, {} degree {} ({})",
                    p.count(),
                    s.index_set,
                    s.degree,
                    s.basis
                )
            }
        }
    }

    /// The RBF dictionary, if it is one.
    pub fn as_rbf(&self) -> Option<&RbfDictionary> {
        match self {
            Self::Rbf(r) => Some(r),
            Self::Polynomial(_) => None,
        }
    }

    fn inner(&self) -> &dyn Observables {
        match self {
            Self::Rbf(r) => r,
            Self::Polynomial(p) => p,
        }
    }
}

impl Observables for Dictionary {
    fn state_dim(&self) -> usize {
        self.inner().state_dim()
    }
    fn dim(&self) -> usize {
        self.inner().dim()
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        self.inner().lift(x, z)
    }
    fn lift_batch(&self, xs: &[f64], zs: &mut [f64]) -> Result<()> {
        self.inner().lift_batch(xs, zs)
    }
    fn describe(&self) -> serde_json::Value {
        self.inner().describe()
    }
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        self.inner().shader_lift()
    }
}

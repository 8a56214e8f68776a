//! Dictionaries: RBF dictionaries whose centres and widths come from the QMC sample set of a
//! system (this needs the sampler, which the plain [`RbfDictionary`] type does not), and
//! [`Dictionary`], the one type over the kinds (RBFs, polynomials, switch observables, an
//! encoder) and their unions.

use crate::backend::cpu::Cpu;
use nalgebra::DMatrix;

use crate::encoder::trainable::{check_vjp, Trainable};
use crate::encoder::HostEncoder;
use crate::error::{shape, Error, Result};
use crate::observables::polynomial::PolynomialDictionary;
use crate::observables::switching::SwitchDictionary;
use crate::observables::{Observables, RbfDictionary, RbfWidth, ShaderLift};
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

/// A dictionary (the lifting `bkde edmd` fits), one type over the kinds so that a run
/// holds its dictionary by value and a backend still sees an RBF or polynomial lift it can
/// fuse ([`Observables::shader_lift`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Dictionary {
    /// Gaussian RBFs on the box-normalised state.
    Rbf(RbfDictionary),
    /// Orthogonal polynomials on the box.
    Polynomial(PolynomialDictionary),
    /// A switched system's switching functions at drifted states, times polynomials
    /// ([`crate::observables::switching`]).
    Switch(SwitchDictionary),
    /// A neural encoder's outputs (an MLP with Mish, [`HostEncoder`]), whose weights
    /// variable projection trains (`bkde edmd --encoder`, in a union beside the fixed
    /// dictionaries: it learns what they miss).
    Encoder(HostEncoder),
    /// The union of dictionaries of one state: `z = [x, g_1(x), g_2(x), …]`, each part's
    /// observables after the state once.
    Union(Vec<Dictionary>),
}

impl Dictionary {
    /// A short description for summaries.
    pub fn label(&self) -> String {
        match self {
            Self::Rbf(r) => match r.kernel() {
                crate::observables::RbfKernel::Gaussian => {
                    format!("{} RBFs, sigma {:.4}", r.count(), r.sigma())
                }
                crate::observables::RbfKernel::ThinPlate => {
                    format!("{} thin-plate splines", r.count())
                }
            },
            Self::Polynomial(p) => {
                let s = p.spec();
                let angles = match crate::observables::polynomial::angle_list(s.angles) {
                    a if a.is_empty() => String::new(),
                    a => format!(", trigonometric in {a:?}"),
                };
                format!(
                    "{} polynomials, {} degree {} ({}{angles})",
                    p.count(),
                    s.index_set,
                    s.degree,
                    s.basis
                )
            }
            Self::Switch(s) => format!(
                "{} switch observables ({}, {} times, degree {})",
                s.count(),
                s.spec().form,
                s.spec().times,
                s.spec().degree
            ),
            Self::Encoder(e) => format!(
                "an encoder of {} (hidden {:?}, Mish)",
                e.dim() - e.state_dim(),
                e.hidden()
            ),
            Self::Union(parts) => parts
                .iter()
                .map(Dictionary::label)
                .collect::<Vec<_>>()
                .join(" + "),
        }
    }

    /// The union of `parts` (at least two, all of one state dimension; unions inside are
    /// flattened).
    pub fn union(parts: Vec<Dictionary>) -> Result<Self> {
        let mut flat = Vec::new();
        for p in parts {
            match p {
                Self::Union(inner) => flat.extend(inner),
                other => flat.push(other),
            }
        }
        let d = flat.first().map(|p| p.state_dim());
        if flat.len() < 2 || flat.iter().any(|p| Some(p.state_dim()) != d) {
            return Err(crate::error::Error::invalid(
                "dictionary union",
                format!("{} parts", flat.len()),
                "at least two dictionaries of the same state",
            ));
        }
        Ok(Self::Union(flat))
    }

    /// The RBF dictionary, if it is one.
    pub fn as_rbf(&self) -> Option<&RbfDictionary> {
        match self {
            Self::Rbf(r) => Some(r),
            Self::Polynomial(_) | Self::Switch(_) | Self::Encoder(_) | Self::Union(_) => None,
        }
    }
}

impl Observables for Dictionary {
    fn state_dim(&self) -> usize {
        match self {
            Self::Rbf(r) => r.state_dim(),
            Self::Polynomial(p) => p.state_dim(),
            Self::Switch(s) => s.state_dim(),
            Self::Encoder(e) => e.state_dim(),
            Self::Union(parts) => parts.first().map_or(0, |p| p.state_dim()),
        }
    }
    fn dim(&self) -> usize {
        match self {
            Self::Rbf(r) => r.dim(),
            Self::Polynomial(p) => p.dim(),
            Self::Switch(s) => s.dim(),
            Self::Encoder(e) => e.dim(),
            Self::Union(parts) => {
                let d = self.state_dim();
                d + parts.iter().map(|p| p.dim() - d).sum::<usize>()
            }
        }
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        match self {
            Self::Rbf(r) => r.lift(x, z),
            Self::Polynomial(p) => p.lift(x, z),
            Self::Switch(s) => s.lift(x, z),
            Self::Encoder(e) => e.lift(x, z),
            Self::Union(parts) => {
                let d = x.len();
                z[..d].copy_from_slice(x);
                let mut at = d;
                for p in parts {
                    let mut part = vec![0.0; p.dim()];
                    p.lift(x, &mut part);
                    z[at..at + part.len() - d].copy_from_slice(&part[d..]);
                    at += part.len() - d;
                }
            }
        }
    }
    fn lift_batch(&self, xs: &[f64], zs: &mut [f64]) -> Result<()> {
        let parts = match self {
            Self::Rbf(r) => return r.lift_batch(xs, zs),
            Self::Polynomial(p) => return p.lift_batch(xs, zs),
            Self::Switch(s) => return s.lift_batch(xs, zs),
            Self::Encoder(e) => return e.lift_batch(xs, zs),
            Self::Union(parts) => parts,
        };
        let (d, m) = (self.state_dim(), self.dim());
        let n = xs.len() / d.max(1);
        if !xs.len().is_multiple_of(d) || zs.len() != n * m {
            return Err(crate::error::shape(
                "lift_batch",
                format!("whole states of {d} and {m} lifted values each"),
                format!("{} state values and {} lifted values", xs.len(), zs.len()),
            ));
        }
        for (z, x) in zs.chunks_exact_mut(m).zip(xs.chunks_exact(d)) {
            z[..d].copy_from_slice(x);
        }
        // Each part lifted in one batch, its observables copied into place.
        let mut at = d;
        for p in parts {
            let mp = p.dim();
            let mut part = vec![0.0; n * mp];
            p.lift_batch(xs, &mut part)?;
            for (z, zp) in zs.chunks_exact_mut(m).zip(part.chunks_exact(mp)) {
                z[at..at + mp - d].copy_from_slice(&zp[d..]);
            }
            at += mp - d;
        }
        Ok(())
    }
    fn describe(&self) -> serde_json::Value {
        match self {
            Self::Rbf(r) => r.describe(),
            Self::Polynomial(p) => p.describe(),
            Self::Switch(s) => s.describe(),
            Self::Encoder(e) => e.describe(),
            Self::Union(parts) => serde_json::json!({
                "kind": "union",
                "parts": parts.iter().map(Dictionary::describe).collect::<Vec<_>>(),
            }),
        }
    }
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        match self {
            Self::Rbf(r) => r.shader_lift(),
            Self::Polynomial(p) => p.shader_lift(),
            Self::Switch(s) => s.shader_lift(),
            Self::Encoder(_) => None,
            // Fused when every part is (an encoder's outputs are lifted on the host).
            Self::Union(parts) => ShaderLift::union(
                parts
                    .iter()
                    .map(|p| p.shader_lift())
                    .collect::<Option<_>>()?,
            ),
        }
    }
}

/// A dictionary's parameters are its parts' ([`crate::encoder::trainable`]): an RBF
/// dictionary's centres and width, an encoder's weights, none for polynomials and switch
/// observables; a union's are its parts' in order.
impl Trainable for Dictionary {
    fn n_params(&self) -> usize {
        match self {
            Self::Rbf(r) => r.n_params(),
            Self::Encoder(e) => Trainable::n_params(e),
            Self::Polynomial(_) | Self::Switch(_) => 0,
            Self::Union(parts) => parts.iter().map(Trainable::n_params).sum(),
        }
    }
    fn params(&self) -> Vec<f64> {
        match self {
            Self::Rbf(r) => r.params(),
            Self::Encoder(e) => Trainable::params(e),
            Self::Polynomial(_) | Self::Switch(_) => Vec::new(),
            Self::Union(parts) => parts.iter().flat_map(Trainable::params).collect(),
        }
    }
    fn with_params(&self, p: &[f64]) -> Result<Self> {
        if p.len() != self.n_params() {
            return Err(shape(
                "dictionary parameters",
                format!("{}", self.n_params()),
                format!("{}", p.len()),
            ));
        }
        Ok(match self {
            Self::Rbf(r) => Self::Rbf(r.with_params(p)?),
            Self::Encoder(e) => Self::Encoder(Trainable::with_params(e, p)?),
            Self::Polynomial(_) | Self::Switch(_) => self.clone(),
            Self::Union(parts) => {
                let mut at = 0;
                let mut out = Vec::with_capacity(parts.len());
                for part in parts {
                    let k = part.n_params();
                    out.push(part.with_params(&p[at..at + k])?);
                    at += k;
                }
                Self::Union(out)
            }
        })
    }
    fn add_vjp(&self, xs: &[f64], dg: &DMatrix<f64>, grad: &mut [f64]) -> Result<()> {
        check_vjp("dictionary gradient", self, self.n_params(), xs, dg, grad)?;
        match self {
            Self::Rbf(r) => r.add_vjp(xs, dg, grad),
            Self::Encoder(e) => Trainable::add_vjp(e, xs, dg, grad),
            Self::Polynomial(_) | Self::Switch(_) => Ok(()),
            Self::Union(parts) => {
                // Each part's rows of the cotangent, its slice of the gradient.
                let d = self.state_dim();
                let (mut row, mut at) = (0, 0);
                for part in parts {
                    let (m, k) = (part.dim() - d, part.n_params());
                    if k > 0 {
                        let rows = dg.rows(row, m).into_owned();
                        part.add_vjp(xs, &rows, &mut grad[at..at + k])?;
                    }
                    row += m;
                    at += k;
                }
                Ok(())
            }
        }
    }
}

//! Observables `z(x) = [x, g(x)]`: the lifting that the Koopman matrix acts on.
//!
//! The state always comes first, so the state rows of `A z` are the state prediction.
//! Dictionaries (Gaussian RBFs here) and learned encoders implement the same trait.

use serde_json::json;

use crate::error::{Error, Result};
use crate::system::{Interval, System};

/// A lifting `x -> z(x) = [x, g(x)]` of `state_dim()` states to `dim()` observables.
pub trait Observables: Send + Sync {
    /// Dimension `d` of the states it lifts.
    fn state_dim(&self) -> usize;
    /// Dimension of the lifted state, `d + m`.
    fn dim(&self) -> usize;
    /// Lifts one state `x` into `z` (`z.len() == dim()`).
    fn lift(&self, x: &[f64], z: &mut [f64]);
    /// Lifts the row-major states `xs` into the row-major `zs`. Learned encoders override
    /// this with one batched forward pass.
    fn lift_batch(&self, xs: &[f64], zs: &mut [f64]) -> Result<()> {
        use rayon::prelude::*;
        let (d, m) = (self.state_dim(), self.dim());
        if !xs.len().is_multiple_of(d) || zs.len() != xs.len() / d * m {
            return Err(crate::error::shape(
                "lift_batch",
                format!("whole states of {d} and {m} lifted values each"),
                format!("{} state values and {} lifted values", xs.len(), zs.len()),
            ));
        }
        zs.par_chunks_mut(m)
            .zip(xs.par_chunks(d))
            .for_each(|(z, x)| self.lift(x, z));
        Ok(())
    }
    /// A description for reports.
    fn describe(&self) -> serde_json::Value;
    /// The lifting as data a GPU kernel can evaluate itself, if it is of such a form: a
    /// backend then fuses the lift into its reduction (the rows are never stored) without
    /// knowing the concrete type. `None`: the rows are lifted on the host.
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        None
    }
}

/// A lifting described by its data, in a form the GPU's Gram kernel evaluates in the shader
/// (`shaders/z_rbf.wgsl`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShaderLift<'a> {
    /// `z = [x, g(x)]` with Gaussian RBFs on box-normalised coordinates,
    /// `g_j(x) = exp(-γ |u(x) - c_j|²)`, `u_i = (x_i - lo_i) · inv_width_i`.
    GaussianRbf {
        lo: &'a [f64],
        inv_width: &'a [f64],
        /// Normalised centres, row-major.
        centres: &'a [f64],
        gamma: f64,
    },
}

impl ShaderLift<'_> {
    /// Dimension of the states lifted.
    pub fn state_dim(&self) -> usize {
        match self {
            Self::GaussianRbf { lo, .. } => lo.len(),
        }
    }

    /// Dimension of the lifted state, `d + m`.
    pub fn dim(&self) -> usize {
        match self {
            Self::GaussianRbf { lo, centres, .. } => lo.len() + centres.len() / lo.len().max(1),
        }
    }
}

/// The identity lifting `z = x` (linear observables).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateObservables {
    pub dim: usize,
}

impl Observables for StateObservables {
    fn state_dim(&self) -> usize {
        self.dim
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z.copy_from_slice(x);
    }
    fn describe(&self) -> serde_json::Value {
        json!({ "kind": "state", "dim": self.dim })
    }
}

/// Largest state dimension an [`RbfDictionary`] accepts (its lift keeps `u` on the stack).
pub const MAX_STATE_DIM: usize = 32;

/// Width of the Gaussian RBFs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RbfWidth {
    /// `σ` in box-normalised units (each coordinate scaled to `[0, 1]`).
    Absolute(f64),
    /// `σ = factor · h`, with `h = (V / M)^(1/d)` the mean spacing of `M` centres spread
    /// over the region's volume fraction `V` of the unit box.
    Spacing(f64),
}

/// Default width factor: `σ = 4 h` (see [`RbfWidth::Spacing`]), chosen with the exact (QR)
/// solve by a sweep on data other than the validation set: the pendulum's multi-step error
/// on 259 trajectories of another seed is lowest at 4 (flat from 3 to 4), its one-step
/// training error within 6 % of its minimum (at 5); cable3's one-step error hardly moves
/// with the width (docs/numerics.md, "RBF width"). The normal equations preferred 3.
pub const DEFAULT_WIDTH_FACTOR: f64 = 4.0;

impl Default for RbfWidth {
    fn default() -> Self {
        Self::Spacing(DEFAULT_WIDTH_FACTOR)
    }
}

/// Gaussian radial basis functions on box-normalised coordinates:
/// `g_j(x) = exp(-|u(x) - c_j|^2 / (2 σ^2))`, `u_i = (x_i - lo_i) / (hi_i - lo_i)`.
#[derive(Debug, Clone, PartialEq)]
pub struct RbfDictionary {
    lo: Vec<f64>,
    inv_width: Vec<f64>,
    centres: Vec<f64>,
    sigma: f64,
}

impl RbfDictionary {
    /// A dictionary with the given normalised centres (row-major, `d` per centre) and `σ`.
    pub fn new(bounds: &[Interval], centres: Vec<f64>, sigma: f64) -> Result<Self> {
        let d = bounds.len();
        if d == 0 || d > MAX_STATE_DIM {
            return Err(Error::invalid("rbf state dimension", d, "1 to 32"));
        }
        if centres.is_empty() || !centres.len().is_multiple_of(d) {
            return Err(Error::invalid(
                "rbf centres",
                centres.len(),
                "a non-empty multiple of the state dimension",
            ));
        }
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(Error::invalid("rbf width", sigma, "a finite number > 0"));
        }
        Ok(Self {
            lo: bounds.iter().map(|b| b.lo).collect(),
            inv_width: bounds.iter().map(|b| 1.0 / b.width()).collect(),
            centres,
            sigma,
        })
    }

    /// Centres at the given states (row-major, in state units), normalised to the box;
    /// `volume` is the region's fraction of the box, for [`RbfWidth::Spacing`].
    pub fn with_centres(
        sys: &dyn System,
        states: &[f64],
        width: RbfWidth,
        volume: f64,
    ) -> Result<Self> {
        let bounds = sys.bounds();
        let d = sys.dim();
        if states.is_empty() || !states.len().is_multiple_of(d) {
            return Err(Error::invalid(
                "rbf centres",
                states.len(),
                "a non-empty list of states",
            ));
        }
        let count = states.len() / d;
        let centres: Vec<f64> = states
            .chunks_exact(d)
            .flat_map(|x| x.iter().zip(bounds).map(|(v, b)| (v - b.lo) / b.width()))
            .collect();
        let sigma = match width {
            RbfWidth::Absolute(s) => s,
            RbfWidth::Spacing(f) => {
                if !(f.is_finite() && f > 0.0) {
                    return Err(Error::invalid("rbf width factor", f, "a finite number > 0"));
                }
                f * (volume / count as f64).powf(1.0 / d as f64)
            }
        };
        Self::new(bounds, centres, sigma)
    }

    /// Number of basis functions `M`.
    pub fn count(&self) -> usize {
        self.centres.len() / self.lo.len()
    }
    /// Width `σ` in normalised units.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }
    /// Normalised centres, row-major.
    pub fn centres(&self) -> &[f64] {
        &self.centres
    }
    /// Lower box corner and inverse box widths (the normalisation).
    pub fn normalisation(&self) -> (&[f64], &[f64]) {
        (&self.lo, &self.inv_width)
    }
}

impl Observables for RbfDictionary {
    fn state_dim(&self) -> usize {
        self.lo.len()
    }
    fn dim(&self) -> usize {
        self.lo.len() + self.count()
    }
    #[inline]
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        let d = self.lo.len();
        let gamma = 0.5 / (self.sigma * self.sigma);
        let mut u = [0.0f64; MAX_STATE_DIM];
        for i in 0..d {
            u[i] = (x[i] - self.lo[i]) * self.inv_width[i];
        }
        z[..d].copy_from_slice(x);
        for (zj, c) in z[d..].iter_mut().zip(self.centres.chunks_exact(d)) {
            let r2: f64 = c
                .iter()
                .zip(&u[..d])
                .map(|(ci, ui)| (ui - ci) * (ui - ci))
                .sum();
            *zj = (-gamma * r2).exp();
        }
    }
    fn describe(&self) -> serde_json::Value {
        json!({ "kind": "rbf", "count": self.count(), "sigma_normalised": self.sigma })
    }
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        Some(ShaderLift::GaussianRbf {
            lo: &self.lo,
            inv_width: &self.inv_width,
            centres: &self.centres,
            gamma: 0.5 / (self.sigma * self.sigma),
        })
    }
}

//! Observables `z(x) = [x, g(x)]`: the lifting that the Koopman matrix acts on.
//!
//! The state always comes first, so the state rows of `A z` are the state prediction.
//! Dictionaries (Gaussian RBFs here) and learned encoders implement the same trait.

pub mod dictionary;
pub mod polynomial;
pub mod switching;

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

crate::choice! {
    /// The univariate family of a polynomial dictionary.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum PolyBasis: "polynomial basis" {
        /// Legendre, orthonormal under the uniform weight on [-1, 1].
        #[default]
        Legendre = "legendre",
        /// Chebyshev of the first kind, orthogonal under 1/sqrt(1 - u^2).
        Chebyshev = "chebyshev",
    }
}

crate::choice! {
    /// What a switch observable is made of ([`crate::observables::switching`]).
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum SwitchForm: "switch form" {
        /// The two moments of max(s_i, 0) over the step, integrated along the RK4-drifted
        /// path through the times.
        #[default]
        Integrals = "integrals",
        /// max(s_i, 0) at each midpoint-drifted time.
        Values = "values",
    }
}

/// A lifting described by its data, in a form the GPU's Gram kernel evaluates in the shader
/// (`shaders/z_lift.wgsl` with `z_rbf.wgsl`, `z_poly.wgsl`, `z_switch.wgsl`).
#[derive(Debug, Clone, PartialEq)]
pub enum ShaderLift<'a> {
    /// `z = [x, g(x)]` with radial functions of box-normalised coordinates,
    /// `g_j(x) = φ(|u(x) - c_j|²)`, `u_i = (x_i - lo_i) · inv_width_i`: `exp(-γ r²)` for
    /// Gaussians, `r² ln r` for thin-plate splines (`γ` unused).
    Rbf {
        kernel: RbfKernel,
        lo: &'a [f64],
        inv_width: &'a [f64],
        /// Normalised centres, row-major.
        centres: &'a [f64],
        gamma: f64,
    },
    /// `z = [x, g_α(x)]` with products of orthogonal polynomials (or of the trigonometric
    /// family in the `angles` coordinates) over the multi-indices `alphas` (row-major, `d`
    /// per observable), `u_i = (x_i − lo_i) · scale_i − 1` ([`crate::observables::polynomial`]).
    Polynomial {
        basis: PolyBasis,
        lo: &'a [f64],
        scale: &'a [f64],
        angles: u32,
        alphas: &'a [u8],
    },
    /// `z = [x, g(x)]` with switch observables ([`crate::observables::switching`]: the integrals of
    /// `max(s_i, 0)` over the drifted path, or its values at the drift times, times
    /// `q_k(x)`), evaluated by the system's own WGSL piece.
    Switch {
        /// The system's WGSL piece and its parameters ([`crate::system::System::wgsl`]).
        system: &'a str,
        params: &'a [f64],
        dim: usize,
        switches: usize,
        taus: &'a [f64],
        form: SwitchForm,
        /// 0: the constant; 1: `[x, 1]`; 2 and more: `[x, g_α]` with the Legendre
        /// polynomials `poly` (its box and multi-indices).
        degree: usize,
        /// Multipliers per switch and time (1, `d + 1`, or `d` + the polynomials).
        multipliers: usize,
        poly: Option<(&'a [f64], &'a [f64], &'a [u8])>,
    },
    /// `z = [x, g_1(x), g_2(x), …]`: the state once, then each part's observables (parts
    /// of one state dimension, none of them a union; [`ShaderLift::union`]).
    Union(Vec<ShaderLift<'a>>),
}

/// Which kernel source a [`ShaderLift`] needs: the shader is specialised to it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ShaderLiftKind {
    Rbf(RbfKernel),
    Polynomial(PolyBasis),
    /// Switch observables of the system whose WGSL piece this is.
    Switch(String),
    /// The parts' kinds in order (none a union).
    Union(Vec<ShaderLiftKind>),
}

impl ShaderLiftKind {
    /// The single kinds in order: the parts of a union (unions inside flattened), or the
    /// kind itself.
    pub fn parts(&self) -> Vec<&ShaderLiftKind> {
        match self {
            Self::Union(parts) => parts.iter().flat_map(Self::parts).collect(),
            single => vec![single],
        }
    }
}

impl<'a> ShaderLift<'a> {
    /// The union of `parts` (unions inside flattened), or `None` when they lift states of
    /// different dimensions, hold more than one switch part, or there are none.
    pub fn union(parts: Vec<ShaderLift<'a>>) -> Option<Self> {
        let mut flat = Vec::new();
        for p in parts {
            match p {
                Self::Union(inner) => flat.extend(inner),
                single => flat.push(single),
            }
        }
        let d = flat.first()?.state_dim();
        // The Gram kernel's drift pass writes one switch part's values.
        let switches = flat
            .iter()
            .filter(|p| matches!(p, Self::Switch { .. }))
            .count();
        (flat.iter().all(|p| p.state_dim() == d) && switches <= 1).then_some(Self::Union(flat))
    }

    /// The single lifts in order: the parts of a union (unions inside flattened), or the
    /// lift itself.
    pub fn parts(&self) -> Vec<&ShaderLift<'a>> {
        match self {
            Self::Union(parts) => parts.iter().flat_map(Self::parts).collect(),
            single => vec![single],
        }
    }

    /// Dimension of the states lifted.
    pub fn state_dim(&self) -> usize {
        match self {
            Self::Rbf { lo, .. } | Self::Polynomial { lo, .. } => lo.len(),
            Self::Switch { dim, .. } => *dim,
            Self::Union(parts) => parts.first().map_or(0, |p| p.state_dim()),
        }
    }

    /// Observables after the state: `dim() - state_dim()`.
    pub fn count(&self) -> usize {
        let d = self.state_dim().max(1);
        match self {
            Self::Rbf { centres, .. } => centres.len() / d,
            Self::Polynomial { alphas, .. } => alphas.len() / d,
            Self::Switch {
                switches,
                taus,
                form,
                multipliers,
                ..
            } => form.per_switch(taus.len()) * switches * multipliers,
            Self::Union(parts) => parts.iter().map(ShaderLift::count).sum(),
        }
    }

    /// Dimension of the lifted state, `d + m`.
    pub fn dim(&self) -> usize {
        self.state_dim() + self.count()
    }

    /// The kernel source it needs.
    pub fn kind(&self) -> ShaderLiftKind {
        match self {
            Self::Rbf { kernel, .. } => ShaderLiftKind::Rbf(*kernel),
            Self::Polynomial { basis, .. } => ShaderLiftKind::Polynomial(*basis),
            Self::Switch { system, .. } => ShaderLiftKind::Switch(system.to_string()),
            Self::Union(parts) => ShaderLiftKind::Union(parts.iter().map(Self::kind).collect()),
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

crate::choice! {
    /// The radial function of an RBF dictionary.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum RbfKernel: "rbf kernel" {
        /// exp(-r^2 / (2 sigma^2)): smooth, width set by --rbf-width-factor.
        #[default]
        Gaussian = "gaussian",
        /// Thin-plate splines r^2 ln r (polyharmonic, no width).
        ThinPlate = "thin-plate",
    }
}

/// Width of the Gaussian RBFs (thin-plate splines have none).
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

/// Radial basis functions on box-normalised coordinates, `u_i = (x_i - lo_i) / (hi_i -
/// lo_i)`, `r_j = |u(x) - c_j|`: Gaussians `g_j(x) = exp(-r_j^2 / (2 σ^2))`, or thin-plate
/// splines `g_j(x) = r_j^2 ln r_j` (0 at the centre), the polyharmonic spline of the plane
/// that needs no width (σ is kept but unused).
#[derive(Debug, Clone, PartialEq)]
pub struct RbfDictionary {
    lo: Vec<f64>,
    inv_width: Vec<f64>,
    centres: Vec<f64>,
    sigma: f64,
    kernel: RbfKernel,
}

impl RbfDictionary {
    /// A dictionary with the given normalised centres (row-major, `d` per centre) and `σ`.
    pub fn new(bounds: &[Interval], centres: Vec<f64>, sigma: f64) -> Result<Self> {
        let d = bounds.len();
        if d == 0 || d > MAX_STATE_DIM {
            return Err(Error::invalid("rbf state dimension", d, "1 to 32"));
        }
        Self::from_normalisation(
            bounds.iter().map(|b| b.lo).collect(),
            bounds.iter().map(|b| 1.0 / b.width()).collect(),
            centres,
            sigma,
            RbfKernel::Gaussian,
        )
    }

    /// The same box and kernel with other normalised centres (as many) and width `σ`.
    pub fn with_centres_and_width(&self, centres: Vec<f64>, sigma: f64) -> Result<Self> {
        if centres.len() != self.centres.len() || centres.iter().any(|c| !c.is_finite()) {
            return Err(crate::error::shape(
                "rbf centres",
                format!("{} finite values", self.centres.len()),
                format!("{} values", centres.len()),
            ));
        }
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(Error::invalid("rbf width", sigma, "a finite number > 0"));
        }
        Ok(Self {
            centres,
            sigma,
            ..self.clone()
        })
    }

    /// The same centres with the radial function `kernel`.
    pub fn with_kernel(self, kernel: RbfKernel) -> Self {
        Self { kernel, ..self }
    }

    /// The radial function.
    pub fn kernel(&self) -> RbfKernel {
        self.kernel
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

    /// The dictionary of a saved model: the normalisation ([`RbfDictionary::normalisation`])
    /// and the normalised centres as they were, so that it lifts bit for bit as the one
    /// saved.
    pub fn from_normalisation(
        lo: Vec<f64>,
        inv_width: Vec<f64>,
        centres: Vec<f64>,
        sigma: f64,
        kernel: RbfKernel,
    ) -> Result<Self> {
        let d = lo.len();
        if d == 0 || d > MAX_STATE_DIM || inv_width.len() != d {
            return Err(Error::invalid(
                "rbf normalisation",
                format!("{d} lower corners and {} inverse widths", inv_width.len()),
                "1 to 32 of each, as many",
            ));
        }
        if lo
            .iter()
            .chain(&inv_width)
            .chain(&centres)
            .any(|v| !v.is_finite())
            || inv_width.iter().any(|w| *w <= 0.0)
        {
            return Err(Error::invalid(
                "rbf normalisation and centres",
                "a non-finite value or a width <= 0",
                "finite values, widths > 0",
            ));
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
            lo,
            inv_width,
            centres,
            sigma,
            kernel,
        })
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
            *zj = match self.kernel {
                RbfKernel::Gaussian => (-gamma * r2).exp(),
                RbfKernel::ThinPlate => thin_plate(r2),
            };
        }
    }
    fn describe(&self) -> serde_json::Value {
        match self.kernel {
            RbfKernel::Gaussian => {
                json!({ "kind": "rbf", "count": self.count(), "sigma_normalised": self.sigma })
            }
            RbfKernel::ThinPlate => {
                json!({ "kind": "rbf", "kernel": "thin-plate", "count": self.count() })
            }
        }
    }
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        Some(ShaderLift::Rbf {
            kernel: self.kernel,
            lo: &self.lo,
            inv_width: &self.inv_width,
            centres: &self.centres,
            gamma: 0.5 / (self.sigma * self.sigma),
        })
    }
}

/// The thin-plate spline `r² ln r` from `r²` (`½ r² ln r²`), 0 at `r = 0` (its limit).
#[inline]
pub fn thin_plate(r2: f64) -> f64 {
    if r2 > 0.0 {
        0.5 * r2 * r2.ln()
    } else {
        0.0
    }
}

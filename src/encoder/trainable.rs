//! Liftings with parameters that variable projection trains ([`super::varpro`]): the
//! neural encoder, and the fixed dictionaries whose RBFs have centres and a width.
//!
//! Variable projection needs of a lifting `z_θ(x) = [x, g_θ(x)]` only its parameters as one
//! vector, the lifting at other parameters, and the transposed Jacobian applied to a
//! cotangent (`Σ_n (∂g_θ(x_n)/∂θ)ᵀ dg_n`); every such lifting plugs into the same
//! optimiser, objective and early stopping.
//!
//! For the RBF dictionaries the parameters are the normalised centres (row-major, `d`
//! each) and `ln σ` (one width for all: Gaussians `g_j = exp(-r_j² / (2σ²))` give
//! `∂g_j/∂c_j = g_j (u − c_j) / σ²` and `∂g_j/∂ln σ = g_j r_j² / σ²`); thin-plate splines
//! `g_j = ½ r_j² ln r_j²` give `∂g_j/∂c_j = −(u − c_j)(ln r_j² + 1)` and have no width
//! (its gradient is 0). A polynomial dictionary has no parameters, an encoder in a
//! dictionary has its weights; a union's are its parts' in order.

use nalgebra::DMatrix;

use super::model::HostEncoder;
use crate::error::{shape, Result};
use crate::observables::{Observables, RbfDictionary, RbfKernel, MAX_STATE_DIM};

/// A lifting variable projection can train (module docs).
pub trait Trainable: Observables + Clone + Sized {
    /// Number of parameters.
    fn n_params(&self) -> usize;
    /// The parameters as one vector.
    fn params(&self) -> Vec<f64>;
    /// The same lifting with the parameters `p` (as [`Trainable::params`]).
    fn with_params(&self, p: &[f64]) -> Result<Self>;
    /// For `n` row-major states `xs` and a cotangent `dg` (`m x n`, `m = dim() − d`, column
    /// `k` = `∂L/∂g(x_k)`), adds `Σ_k J_θ g(x_k)ᵀ dg_k` to `grad`.
    fn add_vjp(&self, xs: &[f64], dg: &DMatrix<f64>, grad: &mut [f64]) -> Result<()>;
    /// Takes the exact `A*` of the point it is kept at (the encoder holds it as its
    /// Koopman layer; a dictionary keeps no matrix).
    fn set_koopman(&mut self, _a: &DMatrix<f64>) {}
}

impl Trainable for HostEncoder {
    fn n_params(&self) -> usize {
        HostEncoder::n_params(self)
    }
    fn params(&self) -> Vec<f64> {
        HostEncoder::params(self)
    }
    fn with_params(&self, p: &[f64]) -> Result<Self> {
        HostEncoder::with_params(self, p)
    }
    fn add_vjp(&self, xs: &[f64], dg: &DMatrix<f64>, grad: &mut [f64]) -> Result<()> {
        HostEncoder::add_vjp(self, xs, dg, grad)
    }
    fn set_koopman(&mut self, a: &DMatrix<f64>) {
        self.a = a.clone();
    }
}

/// Checks the shapes of an [`Trainable::add_vjp`] call.
pub(crate) fn check_vjp(
    what: &'static str,
    obs: &dyn Observables,
    n_params: usize,
    xs: &[f64],
    dg: &DMatrix<f64>,
    grad: &[f64],
) -> Result<usize> {
    let d = obs.state_dim();
    let n = xs.len() / d;
    let m = obs.dim() - d;
    if xs.len() != n * d || dg.shape() != (m, n) || grad.len() != n_params {
        return Err(shape(
            what,
            format!("whole states, a {m} x N cotangent and {n_params} entries"),
            format!(
                "{} state values, a {} x {} cotangent, {} entries",
                xs.len(),
                dg.nrows(),
                dg.ncols(),
                grad.len()
            ),
        ));
    }
    Ok(n)
}

impl Trainable for RbfDictionary {
    fn n_params(&self) -> usize {
        self.centres().len() + 1
    }
    fn params(&self) -> Vec<f64> {
        let mut p = self.centres().to_vec();
        p.push(self.sigma().ln());
        p
    }
    fn with_params(&self, p: &[f64]) -> Result<Self> {
        if p.len() != self.n_params() {
            return Err(shape(
                "RBF parameters",
                format!("{}", self.n_params()),
                format!("{}", p.len()),
            ));
        }
        let (centres, log_sigma) = p.split_at(p.len() - 1);
        self.with_centres_and_width(centres.to_vec(), log_sigma[0].exp())
    }
    fn add_vjp(&self, xs: &[f64], dg: &DMatrix<f64>, grad: &mut [f64]) -> Result<()> {
        let n = check_vjp("RBF gradient", self, self.n_params(), xs, dg, grad)?;
        let d = self.state_dim();
        let (lo, inv_width) = self.normalisation();
        let sigma = self.sigma();
        let inv_s2 = 1.0 / (sigma * sigma);
        let centres = self.centres();
        let last = grad.len() - 1;
        let mut u = [0.0f64; MAX_STATE_DIM];
        for k in 0..n {
            let x = &xs[k * d..(k + 1) * d];
            for i in 0..d {
                u[i] = (x[i] - lo[i]) * inv_width[i];
            }
            for (j, c) in centres.chunks_exact(d).enumerate() {
                let w = dg[(j, k)];
                if w == 0.0 {
                    continue;
                }
                let r2: f64 = c.iter().zip(&u[..d]).map(|(c, u)| (u - c) * (u - c)).sum();
                // ∂g/∂c_i = coef (u_i − c_i); ∂g/∂ln σ (Gaussians).
                let coef = match self.kernel() {
                    RbfKernel::Gaussian => {
                        let g = (-0.5 * inv_s2 * r2).exp();
                        grad[last] += w * g * r2 * inv_s2;
                        g * inv_s2
                    }
                    RbfKernel::ThinPlate if r2 > 0.0 => -(r2.ln() + 1.0),
                    RbfKernel::ThinPlate => 0.0,
                };
                for i in 0..d {
                    grad[j * d + i] += w * coef * (u[i] - c[i]);
                }
            }
        }
        Ok(())
    }
}

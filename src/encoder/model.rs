//! The B-KDE network (paper Fig. 2): an MLP encoder with Mish activations whose last hidden
//! layer is the observables `g(x)`, the lifted state `z = [x, g(x)]`, and a bias-free linear
//! layer `A` of size `(d+m) x (d+m)` that predicts `z_{t+1}`.
//!
//! [`Network`] is the burn module that is trained (f32, on flex or wgpu). [`HostEncoder`] is
//! an f64 copy of its weights on the host: KDE, evaluation and `bkde predict` all use it, so
//! every reported number comes from the same f64 arithmetic whatever device trained.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::mish;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::error::{Error, Result};
use crate::observables::Observables;

/// Largest width of one hidden layer.
pub const MAX_WIDTH: usize = 1 << 14;

/// Checks an architecture: state dimension `d >= 1`, at least one hidden layer, every
/// width in `1..=MAX_WIDTH`.
pub fn check_architecture(d: usize, hidden: &[usize]) -> Result<()> {
    if d == 0 {
        return Err(Error::invalid("state dimension", d, "at least 1"));
    }
    if hidden.is_empty() {
        return Err(Error::invalid(
            "hidden",
            "[]",
            "at least one hidden layer (the last one is g(x))",
        ));
    }
    if let Some(w) = hidden.iter().find(|&&w| w == 0 || w > MAX_WIDTH) {
        return Err(Error::invalid("hidden layer width", w, "1 to 16384"));
    }
    Ok(())
}

/// What a phase's gradient steps minimise (a phase's `loss` in a run configuration).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Eq. 15: `||A z_t - z_{t+1}||^2` over all `d+m` rows (the paper's).
    #[default]
    Eq15,
    /// The state rows only, `||[A z_t]_x - x_{t+1}||^2`: exactly the one-step error of the
    /// re-encoded rollout. With `A` frozen to `A_KDE`, whose state rows are the
    /// least-squares fit of `x_{t+1}` on `z(x_t)`, encoder steps and recomputes are then
    /// block-coordinate descent on one objective.
    State,
}

/// The encoder and the Koopman layer.
#[derive(Module, Debug)]
pub struct Network {
    /// Hidden layers, each followed by Mish; the last one's output is `g(x)`.
    pub hidden: Vec<Linear>,
    /// `z_{t+1} = A z_t`, stored as burn stores a linear layer: `weight = A^T`.
    pub koopman: Linear,
}

impl Network {
    /// A freshly initialised network (burn's default, PyTorch-like Kaiming-uniform init;
    /// the device's seed makes it reproducible).
    pub fn new(d: usize, hidden: &[usize], device: &Device) -> Result<Self> {
        check_architecture(d, hidden)?;
        let mut layers = Vec::with_capacity(hidden.len());
        let mut width = d;
        for &w in hidden {
            layers.push(LinearConfig::new(width, w).init(device));
            width = w;
        }
        let n = d + width;
        Ok(Self {
            hidden: layers,
            koopman: LinearConfig::new(n, n).with_bias(false).init(device),
        })
    }

    /// State dimension `d`.
    pub fn state_dim(&self) -> usize {
        self.hidden[0].weight.dims()[0]
    }

    /// Lifted dimension `d + m`.
    pub fn dim(&self) -> usize {
        self.koopman.weight.dims()[0]
    }

    /// `z = [x, g(x)]` for a batch of states (rows).
    pub fn lift(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x.clone();
        for layer in &self.hidden {
            h = mish(layer.forward(h));
        }
        Tensor::cat(vec![x, h], 1)
    }

    /// `A z` for a batch of lifted states (rows).
    pub fn advance(&self, z: Tensor<2>) -> Tensor<2> {
        self.koopman.forward(z)
    }

    /// Replaces `A` (f64, `(d+m) x (d+m)`) and freezes it: the optimiser then trains the
    /// encoder only (B-KDE, Algorithm 1 lines 5-10).
    pub fn with_frozen_koopman(mut self, a: &DMatrix<f64>) -> Result<Self> {
        let n = self.dim();
        if a.shape() != (n, n) {
            return Err(crate::error::shape(
                "A",
                format!("{n} x {n} (the network's linear layer)"),
                format!("{} x {}", a.nrows(), a.ncols()),
            ));
        }
        let device = self.koopman.weight.device();
        // weight = A^T, row-major: A^T[i][j] = A[j][i], i.e. A's column-major data.
        let w: Vec<f32> = a.as_slice().iter().map(|&v| v as f32).collect();
        let weight = Tensor::<2>::from_data(TensorData::new(w, [n, n]), &device);
        self.koopman = Linear {
            weight: Param::from_tensor(weight),
            bias: None,
        }
        .no_grad();
        Ok(self)
    }

    /// The parameters in burn's layout, f32, for the native CPU trainer:
    /// `[W_1, b_1, ..., W_L, b_L, W_k]` with `W` as `[in, out]` row-major.
    pub fn params_f32(&self) -> Result<Params> {
        let mut tensors = Vec::with_capacity(2 * self.hidden.len() + 1);
        for layer in &self.hidden {
            tensors.push(read_f32(layer.weight.val())?);
            tensors.push(match &layer.bias {
                Some(b) => read_f32(b.val())?,
                None => vec![0.0; layer.weight.dims()[1]],
            });
        }
        tensors.push(read_f32(self.koopman.weight.val())?);
        let widths = self.hidden.iter().map(|l| l.weight.dims()[1]).collect();
        Params::new(self.state_dim(), widths, tensors)
    }

    /// The network with the weights of `params` (same architecture); the Koopman layer is
    /// frozen when `koopman_frozen`.
    pub fn with_params_f32(&self, params: &Params, koopman_frozen: bool) -> Result<Self> {
        if params.d != self.state_dim() || params.tensors.len() != 2 * self.hidden.len() + 1 {
            return Err(crate::error::shape(
                "network parameters",
                format!(
                    "{} states and {} tensors",
                    self.state_dim(),
                    2 * self.hidden.len() + 1
                ),
                format!("{} states and {} tensors", params.d, params.tensors.len()),
            ));
        }
        let device = self.koopman.weight.device();
        let tensor = |v: &[f32], shape: [usize; 2]| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), &device)
        };
        let mut hidden = Vec::with_capacity(self.hidden.len());
        for (l, layer) in self.hidden.iter().enumerate() {
            let [fan_in, fan_out] = layer.weight.dims();
            hidden.push(Linear {
                weight: Param::from_tensor(tensor(&params.tensors[2 * l], [fan_in, fan_out])),
                bias: Some(Param::from_tensor(Tensor::<1>::from_data(
                    TensorData::new(params.tensors[2 * l + 1].clone(), [fan_out]),
                    &device,
                ))),
            });
        }
        let n = self.dim();
        let koopman = Linear {
            weight: Param::from_tensor(tensor(&params.tensors[2 * self.hidden.len()], [n, n])),
            bias: None,
        };
        Ok(Self {
            hidden,
            koopman: if koopman_frozen {
                koopman.no_grad()
            } else {
                koopman
            },
        })
    }

    /// The f64 host copy of the weights.
    pub fn to_host(&self) -> Result<HostEncoder> {
        let d = self.state_dim();
        let mut layers = Vec::with_capacity(self.hidden.len());
        for layer in &self.hidden {
            let [fan_in, fan_out] = layer.weight.dims();
            let w = read_f32(layer.weight.val())?;
            // burn's weight is [in, out] row-major = W (out x in) in column-major order.
            let w = DMatrix::from_iterator(fan_out, fan_in, w.iter().map(|&v| v as f64));
            let b = match &layer.bias {
                Some(b) => read_f32(b.val())?.iter().map(|&v| v as f64).collect(),
                None => vec![0.0; fan_out],
            };
            layers.push(HostLayer { w, b });
        }
        let n = self.dim();
        let wk = read_f32(self.koopman.weight.val())?;
        // weight = A^T row-major = A column-major.
        let a = DMatrix::from_iterator(n, n, wk.iter().map(|&v| v as f64));
        Ok(HostEncoder { d, layers, a })
    }
}

/// The network's parameters in burn's layout, f32: hidden layer `l` has `W_l` (`in x out`,
/// row-major, `h' = mish(h W_l + b_l)`) and `b_l`; the Koopman layer `W_k = Aᵀ`
/// (`n x n`, `z' = z W_k`).
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    pub d: usize,
    pub widths: Vec<usize>,
    /// `[W_1, b_1, ..., W_L, b_L, W_k]`.
    pub tensors: Vec<Vec<f32>>,
}

impl Params {
    /// Checks the shapes of `tensors` against `d` and `widths`.
    pub fn new(d: usize, widths: Vec<usize>, tensors: Vec<Vec<f32>>) -> Result<Self> {
        let p = Self { d, widths, tensors };
        let expected = p.shapes();
        if p.tensors.len() != expected.len()
            || p.tensors.iter().zip(&expected).any(|(t, &n)| t.len() != n)
        {
            return Err(crate::error::shape(
                "network parameter sizes",
                format!("{expected:?}"),
                format!("{:?}", p.tensors.iter().map(Vec::len).collect::<Vec<_>>()),
            ));
        }
        Ok(p)
    }

    pub(crate) fn layers(&self) -> usize {
        self.widths.len()
    }

    /// Lifted dimension `n = d + m`.
    pub(crate) fn dim(&self) -> usize {
        self.d + self.widths[self.layers() - 1]
    }

    pub(crate) fn fan_in(&self, l: usize) -> usize {
        if l == 0 {
            self.d
        } else {
            self.widths[l - 1]
        }
    }

    pub(crate) fn shapes(&self) -> Vec<usize> {
        let mut s = Vec::new();
        for l in 0..self.layers() {
            s.push(self.fan_in(l) * self.widths[l]);
            s.push(self.widths[l]);
        }
        s.push(self.dim() * self.dim());
        s
    }

    pub(crate) fn koopman(&self) -> usize {
        2 * self.layers()
    }
}

/// What trains the network's weights epoch by epoch: burn's autodiff
/// ([`super::burn::BurnTrainer`], the GPU's) or the CPU's hand-written passes
/// ([`super::native::NativeBackend`]). The [`super::trainer::Trainer`] holds one and does
/// not know which.
pub trait EpochTrainer {
    /// Training pairs.
    fn rows(&self) -> usize;
    /// One epoch from `net` over mini-batches of `batch` rows taken in `order`, at `lr`, on
    /// `loss`; the Koopman layer is frozen when `koopman_frozen`. Returns the network after
    /// the epoch and the epoch means of the loss and of the state-row MSE; when a mean is not
    /// finite the caller keeps `net` (and the trainer its state from before the epoch).
    fn epoch(
        &mut self,
        net: &Network,
        order: &[i64],
        batch: usize,
        lr: f64,
        loss: Loss,
        koopman_frozen: bool,
    ) -> Result<(Network, f64, f64)>;
    /// Eq. 15 and the state-row MSE of `net` on the validation pairs (no gradients).
    fn validation_errors(&self, net: &Network) -> Result<(f64, f64)>;
    /// `net`'s weights were set outside training (a freeze, a start from a saved model):
    /// train on from them, the Koopman layer trained when `koopman_trained`.
    fn reload(&mut self, net: &Network, koopman_trained: bool) -> Result<()>;
    /// A fresh optimiser (the B-KDE phase starts one).
    fn reset_optimizer(&mut self);
}

/// Reads a tensor back to the host as f32 values.
pub fn read_f32<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.try_into_vec_as::<f32>()
        .map_err(|e| Error::Gpu(format!("reading a tensor back: {e:?}")))
}

/// One hidden layer on the host: `h' = mish(W h + b)`.
#[derive(Debug, Clone, PartialEq)]
struct HostLayer {
    /// `out x in`.
    w: DMatrix<f64>,
    b: Vec<f64>,
}

/// Mish in f64: `x tanh(softplus(x))`, with one exponential: `tanh(ln(1 + e^x)) =
/// n / (n + 2)` where `n = e^x (e^x + 2)`, exactly. Above `x = 20` the factor is 1 to within
/// `2e-17` (and `n` would overflow past 354), so Mish is `x` there, as burn takes
/// softplus as `x` above 20. No cancellation anywhere: for very negative `x` the result is
/// `≈ 2x e^x`, computed from `e^x` itself. (Three transcendentals made the host lift
/// cost a third of what it does now.)
#[inline]
pub fn mish_f64(x: f64) -> f64 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// The f64 host copy of a trained [`Network`]: the observables and the network's own `A`.
#[derive(Debug, Clone, PartialEq)]
pub struct HostEncoder {
    d: usize,
    layers: Vec<HostLayer>,
    /// The Koopman layer's matrix when the copy was taken (f32 values widened).
    pub a: DMatrix<f64>,
}

/// Rows per block of a batched lift (one matrix product per block, blocks in parallel).
const LIFT_BLOCK: usize = 2048;

impl HostEncoder {
    /// Hidden widths.
    pub fn hidden(&self) -> Vec<usize> {
        self.layers.iter().map(|l| l.w.nrows()).collect()
    }

    /// Lifts `n` row-major states into the column-major `(d+m) x n` matrix `Z^T`.
    fn lift_block(&self, xs: &[f64]) -> DMatrix<f64> {
        let d = self.d;
        let n = xs.len() / d;
        // States as columns.
        let x = DMatrix::from_column_slice(d, n, xs);
        let mut h = x.clone();
        for layer in &self.layers {
            let mut pre = &layer.w * &h;
            for mut col in pre.column_iter_mut() {
                for (v, b) in col.iter_mut().zip(&layer.b) {
                    *v = mish_f64(*v + b);
                }
            }
            h = pre;
        }
        let mut z = DMatrix::zeros(d + h.nrows(), n);
        z.rows_mut(0, d).copy_from(&x);
        z.rows_mut(d, h.nrows()).copy_from(&h);
        z
    }
}

impl HostEncoder {
    /// Number of encoder parameters (every hidden layer's `W` and `b`; not `A`).
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// The encoder's parameters as one vector: per hidden layer `W` (`out x in`,
    /// column-major, i.e. burn's `[in, out]` row-major) then `b`.
    pub fn params(&self) -> Vec<f64> {
        let mut p = Vec::with_capacity(self.n_params());
        for l in &self.layers {
            p.extend_from_slice(l.w.as_slice());
            p.extend_from_slice(&l.b);
        }
        p
    }

    /// The encoder `d -> hidden` with the parameters `p` (as [`HostEncoder::params`]) and a
    /// zero `A`: an encoder part of a saved dictionary.
    pub fn from_params(d: usize, hidden: &[usize], p: &[f64]) -> Result<Self> {
        check_architecture(d, hidden)?;
        let mut fan_in = d;
        let layers = hidden
            .iter()
            .map(|&out| {
                let layer = HostLayer {
                    w: DMatrix::zeros(out, fan_in),
                    b: vec![0.0; out],
                };
                fan_in = out;
                layer
            })
            .collect();
        let n = d + fan_in;
        let template = Self {
            d,
            layers,
            a: DMatrix::zeros(n, n),
        };
        if p.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "encoder parameters",
                "a non-finite value",
                "finite numbers",
            ));
        }
        template.with_params(p)
    }

    /// The same architecture with the parameters `p` (as [`HostEncoder::params`]) and `A`
    /// kept.
    pub fn with_params(&self, p: &[f64]) -> Result<Self> {
        if p.len() != self.n_params() {
            return Err(crate::error::shape(
                "encoder parameters",
                format!("{}", self.n_params()),
                format!("{}", p.len()),
            ));
        }
        let mut at = 0;
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let (r, c) = l.w.shape();
                let w = DMatrix::from_column_slice(r, c, &p[at..at + r * c]);
                at += r * c;
                let b = p[at..at + r].to_vec();
                at += r;
                HostLayer { w, b }
            })
            .collect();
        Ok(Self {
            d: self.d,
            layers,
            a: self.a.clone(),
        })
    }

    /// The parameters in burn's layout, f32 (rounded), with `A` as the Koopman layer: what
    /// [`Network::with_params_f32`] loads. Rounding the f64 parameters to f32 and back is
    /// exactly what the saved model (`encoder.bpk`) holds.
    pub fn params_f32(&self) -> Result<Params> {
        let mut tensors = Vec::with_capacity(2 * self.layers.len() + 1);
        for l in &self.layers {
            tensors.push(l.w.iter().map(|&v| v as f32).collect());
            tensors.push(l.b.iter().map(|&v| v as f32).collect());
        }
        tensors.push(self.a.iter().map(|&v| v as f32).collect());
        Params::new(self.d, self.hidden(), tensors)
    }

    /// The encoder's Jacobian transposed, applied: for `n` row-major states `xs` and a
    /// cotangent `dg` (`m x n`, column `k` = `∂L/∂g(x_k)`), adds `∂L/∂θ = Σ_k J_θ g(x_k)ᵀ
    /// dg_k` to `grad` (layout of [`HostEncoder::params`]). The forward pass is
    /// recomputed with its pre-activations kept, then backpropagated in f64.
    pub fn add_vjp(&self, xs: &[f64], dg: &DMatrix<f64>, grad: &mut [f64]) -> Result<()> {
        let d = self.d;
        let n = xs.len() / d;
        let m = self.layers.last().map_or(0, |l| l.w.nrows());
        if xs.len() != n * d || dg.shape() != (m, n) || grad.len() != self.n_params() {
            return Err(crate::error::shape(
                "encoder gradient",
                format!(
                    "whole states, an m x N cotangent and {} entries",
                    self.n_params()
                ),
                format!(
                    "{} state values, a {} x {} cotangent, {} entries",
                    xs.len(),
                    dg.nrows(),
                    dg.ncols(),
                    grad.len()
                ),
            ));
        }
        // Forward, keeping every layer's input and pre-activation.
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut pres = Vec::with_capacity(self.layers.len());
        let mut h = DMatrix::from_column_slice(d, n, xs);
        for layer in &self.layers {
            let mut pre = &layer.w * &h;
            for mut col in pre.column_iter_mut() {
                for (v, b) in col.iter_mut().zip(&layer.b) {
                    *v += b;
                }
            }
            let out = pre.map(mish_f64);
            inputs.push(h);
            pres.push(pre);
            h = out;
        }
        // Backward.
        let mut offsets = Vec::with_capacity(self.layers.len());
        let mut at = 0;
        for l in &self.layers {
            offsets.push(at);
            at += l.w.len() + l.b.len();
        }
        let mut delta = dg.clone();
        for (l, layer) in self.layers.iter().enumerate().rev() {
            delta.zip_apply(&pres[l], |g, p| *g *= mish_grad_f64(p));
            let dw = &delta * inputs[l].transpose();
            let off = offsets[l];
            for (g, v) in grad[off..off + dw.len()].iter_mut().zip(dw.as_slice()) {
                *g += v;
            }
            let boff = off + dw.len();
            for (i, g) in grad[boff..boff + layer.b.len()].iter_mut().enumerate() {
                *g += delta.row(i).sum();
            }
            if l > 0 {
                delta = layer.w.tr_mul(&delta);
            }
        }
        Ok(())
    }
}

/// `d/dx mish(x) = t + x σ(x) (1 - t²)` with `t = n / (n + 2)`, `1 - t² = 4 (n + 1) /
/// (n + 2)²`, `n = e^x (e^x + 2)` (no cancellation near `t = 1`); 1 above 20, where
/// [`mish_f64`] is `x`.
#[inline]
pub fn mish_grad_f64(x: f64) -> f64 {
    if x > 20.0 {
        return 1.0;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    let q = n + 2.0;
    n / q + x * (e / (1.0 + e)) * (4.0 * (n + 1.0) / (q * q))
}

impl Observables for HostEncoder {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn dim(&self) -> usize {
        self.d + self.layers.last().map_or(0, |l| l.w.nrows())
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z.copy_from_slice(self.lift_block(x).as_slice());
    }
    fn lift_batch(&self, xs: &[f64], zs: &mut [f64]) -> Result<()> {
        use rayon::prelude::*;
        let (d, m) = (self.d, self.dim());
        if !xs.len().is_multiple_of(d) || zs.len() != xs.len() / d * m {
            return Err(crate::error::shape(
                "lift_batch",
                format!("whole states of {d} and {m} lifted values each"),
                format!("{} state values and {} lifted values", xs.len(), zs.len()),
            ));
        }
        // Column-major Z^T of a block is exactly the block's row-major Z.
        zs.par_chunks_mut(LIFT_BLOCK * m)
            .zip(xs.par_chunks(LIFT_BLOCK * d))
            .for_each(|(z, x)| z.copy_from_slice(self.lift_block(x).as_slice()));
        Ok(())
    }
    fn describe(&self) -> serde_json::Value {
        json!({ "kind": "mlp-mish", "state_dim": self.d, "hidden": self.hidden(), "dim": self.dim() })
    }
}

#[cfg(test)]
mod tests {
    use super::mish_f64;

    /// The one-exponential form equals the definition `x tanh(ln(1 + e^x))` to a few ulps
    /// (1e-15 relative: both sides round a handful of operations) across the range, and is
    /// `x` past 20 where the definition's factor rounds to 1.
    #[test]
    fn mish_with_one_exponential_is_the_definition() {
        for k in -4000..=4000 {
            let x = k as f64 * 0.01;
            let reference = x * x.exp().ln_1p().tanh();
            let got = mish_f64(x);
            let tol = 1e-15 * reference.abs().max(1e-300);
            assert!(
                (got - reference).abs() <= tol,
                "x = {x}: {got:e} vs {reference:e}"
            );
        }
        assert_eq!(mish_f64(0.0), 0.0);
        assert_eq!(mish_f64(1e3), 1e3);
        assert!(mish_f64(-800.0) == 0.0 && mish_f64(-1e300).is_finite());
    }
}

//! The CPU trainer: the same network, loss and Adam as burn's, with a hand-written forward
//! and backward pass over faer's f32 matrix products.
//!
//! burn's flex backend runs each of Mish's eager ops (about nine forward, as many
//! backward) as a serial loop and most of an epoch's products below its parallel threshold,
//! so a Table I epoch took 1.9 s on 2 cores. Here one mini-batch is one parallel region:
//! the batch is cut into fixed chunks of [`CHUNK`] samples, and each chunk runs, on one
//! thread, the forward pass over its stacked `[x; F(x)]` rows (one pass for both lifts),
//! the loss, and the backward pass down to its share of every weight gradient. The shares
//! are added in chunk order, so the result does not depend on the thread count. Mish takes
//! one exponential each way (`x n / (n + 2)`, `n = e^x (e^x + 2)`).
//!
//! The weights come from burn's [`Network`] (one definition of the shape and the
//! initialisation) and go back into it after every epoch, so validation, KDE, saving and
//! everything else see one network. burn stays the trainer on wgpu; a test checks that
//! both trainers give the same loss trajectory.

use rayon::prelude::*;

use super::adam::Adam;
use super::model::EpochTrainer;
use super::model::{Network, Params};
use super::options::Loss;
use crate::error::{Error, Result};
use crate::kde::dense::gemm_f32;

/// Samples per chunk of a mini-batch (a chunk is one task; its rows are `2 CHUNK`).
pub const CHUNK: usize = 128;

/// Above this Mish is `x` (burn takes softplus as `x` there).
const MISH_LINEAR: f32 = 20.0;

#[inline]
fn mish(x: f32) -> f32 {
    if x > MISH_LINEAR {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// `d/dx x tanh(softplus(x)) = t + x σ(x) (1 - t²)`, `t = n / (n + 2)`,
/// `1 - t² = 4 (n + 1) / (n + 2)²` (no cancellation near `t = 1`).
#[inline]
fn mish_grad(x: f32) -> f32 {
    if x > MISH_LINEAR {
        return 1.0;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    let t = n / (n + 2.0);
    let sigmoid = e / (1.0 + e);
    let q = n + 2.0;
    t + x * sigmoid * (4.0 * (n + 1.0) / (q * q))
}

/// The trainer's state: the parameters, which of them are trained, Adam's moments.
#[derive(Debug, Clone)]
pub struct NativeTrainer {
    params: Params,
    koopman_trained: bool,
    adam: Adam<f32>,
}

/// One chunk's share of a step: every gradient, and its sums of squared errors.
struct Share {
    grads: Vec<Vec<f32>>,
    sum_sq: f64,
    sum_sq_state: f64,
}

impl NativeTrainer {
    /// A trainer of `params`; the Koopman layer is trained.
    pub fn new(params: Params) -> Self {
        Self {
            params,
            koopman_trained: true,
            adam: Adam::default(),
        }
    }

    /// The current parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Replaces the parameters (after a freeze in the burn network) and sets whether the
    /// Koopman layer is trained.
    pub fn load(&mut self, params: Params, koopman_trained: bool) -> Result<()> {
        if params.d != self.params.d || params.widths != self.params.widths {
            return Err(crate::error::shape(
                "native trainer's parameters",
                format!("{} -> {:?}", self.params.d, self.params.widths),
                format!("{} -> {:?}", params.d, params.widths),
            ));
        }
        self.params = params;
        self.koopman_trained = koopman_trained;
        Ok(())
    }

    /// A fresh optimiser (the B-KDE phase starts one).
    pub fn reset_optimizer(&mut self) {
        self.adam = Adam::default();
    }

    /// One epoch over the pairs `(x, fx)` (row-major f32) in mini-batches of `batch` rows
    /// taken in `order`. Returns the epoch means of Eq. 15 and of the state-row MSE, as
    /// burn's trainer reports them (each batch's mean weighted by its rows).
    pub fn epoch(
        &mut self,
        x: &[f32],
        fx: &[f32],
        order: &[usize],
        batch: usize,
        lr: f32,
        loss: Loss,
    ) -> Result<(f64, f64)> {
        let (d, n) = (self.params.d, self.params.dim());
        let rows = order.len();
        if rows == 0 || batch == 0 || x.len() != fx.len() || x.len() < rows * d {
            return Err(Error::EmptySampleSet(
                "a native epoch over no samples".into(),
            ));
        }
        let mut trained = vec![true; self.params.tensors.len()];
        trained[self.params.koopman()] = self.koopman_trained;
        let (mut sum_sq, mut sum_sq_state) = (0.0, 0.0);
        for idx in order.chunks(batch) {
            let b = idx.len();
            let scale = match loss {
                Loss::Eq15 => 2.0 / (b * n) as f32,
                Loss::State => 2.0 / (b * d) as f32,
            };
            let params = &self.params;
            let koopman_trained = self.koopman_trained;
            let shares: Vec<Share> = idx
                .par_chunks(CHUNK)
                .map(|c| chunk(params, x, fx, c, scale, loss, koopman_trained, true))
                .collect();
            let mut shares = shares.into_iter();
            let mut total = shares.next().expect("a batch has a chunk");
            for s in shares {
                for (t, g) in total.grads.iter_mut().zip(&s.grads) {
                    for (a, v) in t.iter_mut().zip(g) {
                        *a += v;
                    }
                }
                total.sum_sq += s.sum_sq;
                total.sum_sq_state += s.sum_sq_state;
            }
            sum_sq += total.sum_sq;
            sum_sq_state += total.sum_sq_state;
            self.adam
                .step(&mut self.params.tensors, &total.grads, &trained, lr);
        }
        Ok((sum_sq / (rows * n) as f64, sum_sq_state / (rows * d) as f64))
    }
}

impl NativeTrainer {
    /// The gradient of `loss` (the mean over the samples `idx`) with respect to every
    /// parameter, `[W_1, b_1, ..., W_k]`, as one step would take it (for checks).
    pub fn gradients(&self, x: &[f32], fx: &[f32], idx: &[usize], loss: Loss) -> Vec<Vec<f32>> {
        let (d, n) = (self.params.d, self.params.dim());
        let scale = match loss {
            Loss::Eq15 => 2.0 / (idx.len() * n) as f32,
            Loss::State => 2.0 / (idx.len() * d) as f32,
        };
        let mut total: Option<Vec<Vec<f32>>> = None;
        for c in idx.chunks(CHUNK) {
            let s = chunk(
                &self.params,
                x,
                fx,
                c,
                scale,
                loss,
                self.koopman_trained,
                true,
            );
            match &mut total {
                None => total = Some(s.grads),
                Some(t) => {
                    for (a, g) in t.iter_mut().zip(&s.grads) {
                        for (u, v) in a.iter_mut().zip(g) {
                            *u += v;
                        }
                    }
                }
            }
        }
        total.unwrap_or_default()
    }

    /// Eq. 15 and the state-row MSE of the current network on the pairs `(x, fx)`
    /// (row-major f32), forward only: the validation errors after an epoch.
    pub fn errors(&self, x: &[f32], fx: &[f32]) -> Result<(f64, f64)> {
        let (d, n) = (self.params.d, self.params.dim());
        let rows = x.len() / d;
        if rows == 0 || x.len() != fx.len() {
            return Err(Error::EmptySampleSet("no validation pairs".into()));
        }
        let idx: Vec<usize> = (0..rows).collect();
        let (sum_sq, sum_sq_state) = idx
            .par_chunks(CHUNK)
            .map(|c| {
                let s = chunk(&self.params, x, fx, c, 0.0, Loss::Eq15, false, false);
                (s.sum_sq, s.sum_sq_state)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        Ok((sum_sq / (rows * n) as f64, sum_sq_state / (rows * d) as f64))
    }
}

/// Forward and backward pass of one chunk of samples (`idx` into the pairs); forward and
/// the error sums only without `backward`.
#[allow(clippy::too_many_arguments)]
fn chunk(
    p: &Params,
    x: &[f32],
    fx: &[f32],
    idx: &[usize],
    scale: f32,
    loss: Loss,
    koopman_trained: bool,
    backward: bool,
) -> Share {
    let (d, n) = (p.d, p.dim());
    let c = idx.len();
    let fw = forward(p, x, fx, idx);
    let wk = &p.tensors[p.koopman()];
    // diff = z_x W_k - z_fx.
    let mut diff = fw.z[c * n..].to_vec();
    for v in diff.iter_mut() {
        *v = -*v;
    }
    gemm_f32(
        &mut diff,
        c,
        n,
        &fw.z[..c * n],
        n,
        false,
        wk,
        n,
        false,
        true,
    );
    let (mut sum_sq, mut sum_sq_state) = (0.0f64, 0.0f64);
    for row in diff.chunks_exact(n) {
        for (j, &v) in row.iter().enumerate() {
            let s = (v as f64) * (v as f64);
            sum_sq += s;
            if j < d {
                sum_sq_state += s;
            }
        }
    }
    let grads = if backward {
        // dL/d diff.
        for row in diff.chunks_exact_mut(n) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if loss == Loss::State && j >= d {
                    0.0
                } else {
                    *v * scale
                };
            }
        }
        backpropagate(p, &fw, &diff, koopman_trained)
    } else {
        Vec::new()
    };
    Share {
        grads,
        sum_sq,
        sum_sq_state,
    }
}

/// One chunk's forward pass: the stacked inputs (rows `0..c` are x, rows `c..2c` are F(x)),
/// every hidden layer's pre-activations and activations, and the lifted rows
/// `z = [input | g]`.
struct Forward {
    input: Vec<f32>,
    pre: Vec<Vec<f32>>,
    act: Vec<Vec<f32>>,
    z: Vec<f32>,
}

/// The forward pass of the samples `idx` and their images.
fn forward(p: &Params, x: &[f32], fx: &[f32], idx: &[usize]) -> Forward {
    let (d, n, layers) = (p.d, p.dim(), p.layers());
    let c = idx.len();
    let r = 2 * c;
    let mut input = vec![0.0f32; r * d];
    for (k, &i) in idx.iter().enumerate() {
        input[k * d..(k + 1) * d].copy_from_slice(&x[i * d..(i + 1) * d]);
        input[(c + k) * d..(c + k + 1) * d].copy_from_slice(&fx[i * d..(i + 1) * d]);
    }
    let mut pre: Vec<Vec<f32>> = Vec::with_capacity(layers);
    let mut act: Vec<Vec<f32>> = Vec::with_capacity(layers);
    for l in 0..layers {
        let (fin, w) = (p.fan_in(l), p.widths[l]);
        let h = if l == 0 { &input } else { &act[l - 1] };
        let mut z = vec![0.0f32; r * w];
        let bias = &p.tensors[2 * l + 1];
        for row in z.chunks_exact_mut(w) {
            row.copy_from_slice(bias);
        }
        gemm_f32(
            &mut z,
            r,
            w,
            h,
            fin,
            false,
            &p.tensors[2 * l],
            w,
            false,
            true,
        );
        let a: Vec<f32> = z.iter().map(|&v| mish(v)).collect();
        pre.push(z);
        act.push(a);
    }
    let m = p.widths[layers - 1];
    let mut z = vec![0.0f32; r * n];
    for k in 0..r {
        z[k * n..k * n + d].copy_from_slice(&input[k * d..(k + 1) * d]);
        z[k * n + d..(k + 1) * n].copy_from_slice(&act[layers - 1][k * m..(k + 1) * m]);
    }
    Forward { input, pre, act, z }
}

/// The backward pass of one chunk from `g_diff`, the loss's gradient with respect to
/// `z_x W_k - z_fx` (`c` rows): every parameter's share of the gradient, `W_k`'s left at
/// zero unless `koopman_trained`.
fn backpropagate(p: &Params, fw: &Forward, g_diff: &[f32], koopman_trained: bool) -> Vec<Vec<f32>> {
    let (d, n, layers) = (p.d, p.dim(), p.layers());
    let c = g_diff.len() / n;
    let r = 2 * c;
    let m = p.widths[layers - 1];
    let wk = &p.tensors[p.koopman()];
    let mut grads: Vec<Vec<f32>> = p.shapes().into_iter().map(|s| vec![0.0; s]).collect();
    if koopman_trained {
        // dL/dW_k = z_xᵀ g_diff.
        gemm_f32(
            &mut grads[p.koopman()],
            n,
            n,
            &fw.z[..c * n],
            n,
            true,
            g_diff,
            n,
            false,
            false,
        );
    }
    // dL/dz: rows of x get g_diff W_kᵀ, rows of F(x) get -g_diff; only g's columns go on.
    let mut g_z = vec![0.0f32; c * n];
    gemm_f32(&mut g_z, c, n, g_diff, n, false, wk, n, true, false);
    let mut g_h = vec![0.0f32; r * m];
    for k in 0..c {
        g_h[k * m..(k + 1) * m].copy_from_slice(&g_z[k * n + d..(k + 1) * n]);
        for (o, v) in g_h[(c + k) * m..(c + k + 1) * m]
            .iter_mut()
            .zip(&g_diff[k * n + d..(k + 1) * n])
        {
            *o = -v;
        }
    }
    for l in (0..layers).rev() {
        let (fin, w) = (p.fan_in(l), p.widths[l]);
        let mut g_pre = g_h;
        for (g, &z) in g_pre.iter_mut().zip(&fw.pre[l]) {
            *g *= mish_grad(z);
        }
        let h = if l == 0 { &fw.input } else { &fw.act[l - 1] };
        gemm_f32(
            &mut grads[2 * l],
            fin,
            w,
            h,
            fin,
            true,
            &g_pre,
            w,
            false,
            false,
        );
        let gb = &mut grads[2 * l + 1];
        for row in g_pre.chunks_exact(w) {
            for (b, v) in gb.iter_mut().zip(row) {
                *b += v;
            }
        }
        g_h = if l > 0 {
            let mut g = vec![0.0f32; r * fin];
            gemm_f32(
                &mut g,
                r,
                fin,
                &g_pre,
                w,
                false,
                &p.tensors[2 * l],
                w,
                true,
                false,
            );
            g
        } else {
            Vec::new()
        };
    }
    grads
}

/// The native trainer with its training and validation pairs in f32: the CPU's
/// [`EpochTrainer`].
pub struct NativeBackend {
    trainer: NativeTrainer,
    x: Vec<f32>,
    fx: Vec<f32>,
    val_x: Vec<f32>,
    val_fx: Vec<f32>,
}

impl NativeBackend {
    /// The trainer of `net`'s weights on the pairs `(x, fx)`, validated on `(val_x, val_fx)`
    /// (row-major f64, rounded to f32).
    pub fn new(
        net: &Network,
        (x, fx): (&[f64], &[f64]),
        (val_x, val_fx): (&[f64], &[f64]),
    ) -> Result<Self> {
        let f32s = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        Ok(Self {
            trainer: NativeTrainer::new(net.params_f32()?),
            x: f32s(x),
            fx: f32s(fx),
            val_x: f32s(val_x),
            val_fx: f32s(val_fx),
        })
    }
}

impl EpochTrainer for NativeBackend {
    fn rows(&self) -> usize {
        self.x.len() / self.trainer.params().d
    }

    fn epoch(
        &mut self,
        net: &Network,
        order: &[i64],
        batch: usize,
        lr: f64,
        loss: Loss,
        koopman_frozen: bool,
    ) -> Result<(Network, f64, f64)> {
        let good = self.trainer.clone();
        let order: Vec<usize> = order.iter().map(|&i| i as usize).collect();
        let (l, s) = self
            .trainer
            .epoch(&self.x, &self.fx, &order, batch, lr as f32, loss)?;
        if l.is_finite() && s.is_finite() {
            Ok((
                net.with_params_f32(self.trainer.params(), koopman_frozen)?,
                l,
                s,
            ))
        } else {
            self.trainer = good;
            Ok((net.clone(), l, s))
        }
    }

    fn validation_errors(&self, _net: &Network) -> Result<(f64, f64)> {
        self.trainer.errors(&self.val_x, &self.val_fx)
    }

    fn reload(&mut self, net: &Network, koopman_trained: bool) -> Result<()> {
        self.trainer.load(net.params_f32()?, koopman_trained)
    }

    fn reset_optimizer(&mut self) {
        self.trainer.reset_optimizer();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mish and its derivative against the definition and a central difference in f64.
    #[test]
    fn mish_and_its_derivative() {
        for k in -300..=300 {
            let x = k as f32 * 0.1;
            let xd = x as f64;
            let reference = xd * xd.exp().ln_1p().tanh();
            assert!(
                (mish(x) as f64 - reference).abs() <= 4e-7 * reference.abs().max(1e-30) + 1e-30
            );
            let h = 1e-6;
            let f = |v: f64| v * v.exp().ln_1p().tanh();
            let slope = (f(xd + h) - f(xd - h)) / (2.0 * h);
            assert!((mish_grad(x) as f64 - slope).abs() <= 2e-6, "x = {x}");
        }
    }
}

#[cfg(test)]
mod gradient_tests {
    use super::*;

    /// A small network with weights from a fixed formula.
    fn trainer() -> NativeTrainer {
        let (d, widths) = (2usize, vec![6usize, 5]);
        let shapes = [d * 6, 6, 6 * 5, 5, 7 * 7];
        let tensors = shapes
            .iter()
            .enumerate()
            .map(|(k, &s)| {
                (0..s)
                    .map(|i| (0.37 * (i as f32 + 1.0) * (k as f32 + 1.3)).sin() * 0.6)
                    .collect()
            })
            .collect();
        NativeTrainer::new(Params::new(d, widths, tensors).unwrap())
    }

    /// The loss of `t` on the samples, in f64 sums over its f32 forward pass.
    fn loss_of(t: &NativeTrainer, x: &[f32], fx: &[f32], loss: Loss) -> f64 {
        let (l, s) = t.errors(x, fx).unwrap();
        match loss {
            Loss::Eq15 => l,
            Loss::State => s,
        }
    }

    /// The hand-written backward pass against central differences of the forward pass, for
    /// every parameter of every layer, both objectives and the frozen Koopman layer. The
    /// forward is f32, so differences of step 1e-2 carry ~1e-6 of rounding: components
    /// agree to 2 % of the gradient's largest entry.
    #[test]
    fn gradients_match_finite_differences() {
        let x: Vec<f32> = (0..40).map(|i| (i as f32 * 0.77).sin() * 2.0).collect();
        let fx: Vec<f32> = x.iter().map(|v| v * 0.9 + 0.05).collect();
        let idx: Vec<usize> = (0..20).collect();
        for (loss, frozen) in [
            (Loss::Eq15, false),
            (Loss::State, false),
            (Loss::State, true),
        ] {
            let mut t = trainer();
            t.koopman_trained = !frozen;
            let g = t.gradients(&x, &fx, &idx, loss);
            let h = 1e-2f32;
            for (k, gk) in g.iter().enumerate() {
                let scale = gk.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
                for i in (0..gk.len()).step_by(3) {
                    let mut plus = t.clone();
                    plus.params.tensors[k][i] += h;
                    let mut minus = t.clone();
                    minus.params.tensors[k][i] -= h;
                    let fd = (loss_of(&plus, &x, &fx, loss) - loss_of(&minus, &x, &fx, loss))
                        / (2.0 * h as f64);
                    let expected = if frozen && k == 4 { 0.0 } else { fd };
                    assert!(
                        (gk[i] as f64 - expected).abs() <= 0.02 * scale as f64,
                        "{loss:?} frozen {frozen}: tensor {k}[{i}]: {} vs {expected}",
                        gk[i]
                    );
                }
            }
        }
    }
}

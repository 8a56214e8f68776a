//! Variable-projection B-KDE: gradient descent on the encoder with the exact solve inside.
//!
//! For observables `z_θ = [x, g_θ(x)]` the one-step error of the *best* linear model is
//!
//! ```text
//! J(θ) = min_A  L(A, θ),        A*(θ) = the least-squares solve on the rows z_θ(x_n)
//! ```
//!
//! and by the envelope theorem `∇J(θ) = ∂L/∂θ (A*(θ), θ)`: the gradient with `A` held at
//! its minimiser. So every evaluation here lifts the training pairs with the current
//! encoder, factors and solves them exactly (the same streamed Householder QR as every fit,
//! [`crate::kde::QrReducer`]), and backpropagates the residuals through the f64 host
//! encoder ([`HostEncoder::add_vjp`]). Two objectives ([`Objective`]):
//!
//! - `state`: `J = (1/d) Σ_{j<d} r_j`, `r_j = (1/N) Σ_n ([A z_n]_j − x'_{n,j})²`, the
//!   re-encoded rollout's one-step error (exact from the factor);
//! - `lifted`: `J = (1/M) Σ_j r_j / v_j` over all `M = d + m` rows, each residual scaled by
//!   the variance `v_j` of its target row `z_j(F(x))` over the samples (differentiated
//!   too): invariant to the scale of every observable, so it cannot be lowered by
//!   shrinking `g` (an unscaled lifted loss can: `g → c g`, `A_xg → A_xg / c` leaves the
//!   state rows alone and shrinks the rest by `c²`). It is the objective of linear
//!   rollouts `z_t = A^t z(x_0)`, where every row feeds back.
//!
//! Each evaluation is at the f32 rounding of the optimiser's f64 parameters, i.e. at
//! exactly the encoder a saved model holds. [`optimize`] ([`super::optimize`]) runs Adam or
//! L-BFGS on it and keeps the step with the lowest validation error.

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::model::HostEncoder;
pub use super::options::{Objective, Optimizer};
use super::trainable::Trainable;
use crate::error::Result;
use crate::kde::{default_block, solve, Factor, KdeOptions, Koopman, QrReducer};

pub use super::optimize::{
    optimize, EarlyStop, Evaluated, Outcome, Problem, StepRecord, StopReason,
};

/// The encoder at one evaluation: its exact `A*` and the factor it was solved from.
#[derive(Clone)]
pub struct EncoderPoint<E = HostEncoder> {
    /// The encoder (f32-representable weights) with `a = A*`, or another trained lifting.
    pub host: E,
    pub koopman: Koopman,
    pub factor: Factor,
    /// Per-row scale of the lifted objective, `1 / (M v_j)` (state objective: `1/d` on the
    /// state rows, 0 elsewhere).
    pub weights: Vec<f64>,
    /// Eq. 15 and the state-row MSE of `(host, A*)` on the validation pairs, set by
    /// [`Problem::validate`] (which lifts them once for the objective and these).
    pub validation: std::cell::OnceCell<(f64, f64)>,
}

/// Variable-projection B-KDE of an encoder on training pairs, with validation pairs for
/// early stopping.
pub struct EncoderProblem<'a, E = HostEncoder> {
    /// The architecture (and the start's weights).
    pub template: &'a E,
    pub x: &'a [f64],
    pub fx: &'a [f64],
    pub val_x: &'a [f64],
    pub val_fx: &'a [f64],
    /// Inputs per pair (`p` values each, held over the step) for a model `z' = A z + B W(z,
    /// u)` (`x' = F(x, u)`); `p = 0` and empty slices for an autonomous one. `B` is solved
    /// with `A`; `W` is `u` for the linear class, `[u ⊗ z, u]` (and the `u²` terms) for the
    /// bilinear and quadratic ones, whose `∂/∂z` adds `Σ u_i^q B_{q,i}` to `A` in the gradient.
    pub p: usize,
    pub u: &'a [f64],
    pub val_u: &'a [f64],
    pub class: crate::control::ModelClass,
    pub objective: Objective,
    pub options: KdeOptions,
    /// Evaluate at the f32 rounding of the parameters (what a saved model holds); off
    /// only to check the gradient against finite differences.
    pub round_f32: bool,
}

/// Rows per block of the gradient pass.
const GRAD_BLOCK: usize = 1024;

/// Variances below this fraction of the largest are floored (an observable that is
/// constant on the samples would otherwise divide by zero); the floor is a constant.
const VARIANCE_FLOOR: f64 = 1e-12;

impl EncoderProblem<'_> {
    /// The parameters rounded to f32, as the saved model holds them.
    pub fn rounded(theta: &[f64]) -> Vec<f64> {
        theta.iter().map(|&v| v as f32 as f64).collect()
    }
}

impl<E: Trainable> EncoderProblem<'_, E> {
    /// `J` on the pairs `(x, fx)` with the point's `A*` and row weights, and Eq. 15 and the
    /// state-row MSE there.
    fn objective_on(
        &self,
        p: &EncoderPoint<E>,
        x: &[f64],
        u: &[f64],
        fx: &[f64],
    ) -> Result<(f64, f64, f64)> {
        let m = p.host.dim();
        let n = x.len() / p.host.state_dim();
        let mut z = vec![0.0; n * m];
        let mut zf = vec![0.0; n * m];
        p.host.lift_batch(x, &mut z)?;
        p.host.lift_batch(fx, &mut zf)?;
        let z = DMatrix::from_vec(m, n, z);
        let zf = DMatrix::from_vec(m, n, zf);
        let mut e = &p.koopman.a * &z - zf;
        if self.p > 0 {
            e += &p.koopman.b * regressors(&z, u, self.p, self.class);
        }
        let rows: Vec<f64> = (0..m).map(|j| e.row(j).norm_squared() / n as f64).collect();
        let d = p.host.state_dim();
        Ok((
            rows.iter().zip(&p.weights).map(|(r, w)| r * w).sum(),
            rows.iter().sum::<f64>() / m as f64,
            rows[..d].iter().sum::<f64>() / d as f64,
        ))
    }
}

impl<E: Trainable> Problem for EncoderProblem<'_, E> {
    type Point = EncoderPoint<E>;

    fn eval(&self, theta: &[f64]) -> Result<Evaluated<EncoderPoint<E>>> {
        let host = if self.round_f32 {
            self.template.with_params(&EncoderProblem::rounded(theta))?
        } else {
            self.template.with_params(theta)?
        };
        let (d, m, p) = (host.state_dim(), host.dim(), self.p);
        let n = self.x.len() / d;
        if self.u.len() != n * p || self.val_u.len() != self.val_x.len() / d * p {
            return Err(crate::error::shape(
                "inputs of the pairs",
                format!(
                    "{} and {} values ({p} per pair, {n} and {} pairs)",
                    n * p,
                    self.val_x.len() / d * p,
                    self.val_x.len() / d
                ),
                format!("{} and {}", self.u.len(), self.val_u.len()),
            ));
        }
        // Pass 1: the lifted pairs, their factor and the exact A* (and B*).
        let mut z = vec![0.0; n * m];
        let mut zf = vec![0.0; n * m];
        host.lift_batch(self.x, &mut z)?;
        host.lift_batch(self.fx, &mut zf)?;
        let r_in = if p == 0 {
            0
        } else {
            self.class.regressors(m, p)
        };
        let mut reducer = QrReducer::with_inputs(m, r_in, d, default_block(m + r_in))?;
        if p == 0 {
            reducer.push(&z, &zf)?;
        } else {
            reducer.push(&rows_with_inputs(&z, m, self.u, p, self.class), &zf)?;
        }
        let factor = reducer.finish()?;
        let koopman = solve(&factor, self.options)?;
        let a = &koopman.a;
        let r = if p == 0 {
            factor.residuals(a)?
        } else {
            factor.residuals(&ab(&koopman))?
        };
        let weights: Vec<f64> = match self.objective {
            Objective::State => (0..m)
                .map(|j| if j < d { 1.0 / d as f64 } else { 0.0 })
                .collect(),
            Objective::Lifted => {
                let var = column_variances(&zf, m);
                let floor = VARIANCE_FLOOR * var.iter().fold(0.0f64, |a, &v| a.max(v));
                var.iter()
                    .map(|&v| 1.0 / (m as f64 * v.max(floor)))
                    .collect()
            }
        };
        let value: f64 = r.iter().zip(&weights).map(|(r, w)| r * w).sum();
        let means: Vec<f64> = column_means(&zf, m);
        drop((z, zf));
        // Pass 2: ∂J/∂z_n = (2/N) Aᵀ W e_n and, lifted, ∂J/∂z'_n = −(2/N) W e_n −
        // (2/N) (w_j r_j / v_j) (z'_n − μ) (the variance's own derivative; v_j = 1 / (M
        // w_j)), backpropagated through the encoder, in blocks.
        let wdiag = nalgebra::DVector::from_vec(weights.clone());
        let scale = 2.0 / n as f64;
        let var_coef: Vec<f64> = (0..m)
            .map(|j| {
                if j < d || self.objective == Objective::State {
                    0.0
                } else {
                    // w r / v = w r (M w).
                    weights[j] * r[j] * (m as f64 * weights[j])
                }
            })
            .collect();
        let blocks: Vec<(usize, usize)> = (0..n)
            .step_by(GRAD_BLOCK)
            .map(|s| (s, (s + GRAD_BLOCK).min(n)))
            .collect();
        let np = host.n_params();
        let terms = GradientTerms {
            wdiag,
            scale,
            var_coef,
            means,
        };
        let grads: Vec<Vec<f64>> = blocks
            .par_iter()
            .map(|&(s, e)| self.block_gradient(&host, &koopman, &terms, s, e))
            .collect::<Result<_>>()?;
        // Blocks added in order: the gradient does not depend on the thread count.
        let mut gradient = vec![0.0; np];
        for g in grads {
            for (a, b) in gradient.iter_mut().zip(g) {
                *a += b;
            }
        }
        let mut host = host;
        host.set_koopman(&koopman.a);
        Ok(Evaluated {
            value,
            gradient,
            point: EncoderPoint {
                host,
                koopman,
                factor,
                weights,
                validation: std::cell::OnceCell::new(),
            },
        })
    }

    fn validate(&self, p: &EncoderPoint<E>) -> Result<f64> {
        let (objective, loss, state) = self.objective_on(p, self.val_x, self.val_u, self.val_fx)?;
        let _ = p.validation.set((loss, state));
        Ok(objective)
    }
}

/// What pass 2 of [`EncoderProblem::eval`] needs of pass 1: the weights as a diagonal, `2 /
/// N`, the variance terms' coefficients and the targets' column means.
struct GradientTerms {
    wdiag: nalgebra::DVector<f64>,
    scale: f64,
    var_coef: Vec<f64>,
    means: Vec<f64>,
}

impl<E: Trainable> EncoderProblem<'_, E> {
    /// The gradient of the pairs `s..e`: `∂J/∂z` (and `∂J/∂z'`) at the exact `[A* B*]`,
    /// backpropagated through the encoder.
    fn block_gradient(
        &self,
        host: &E,
        koopman: &Koopman,
        t: &GradientTerms,
        s: usize,
        e: usize,
    ) -> Result<Vec<f64>> {
        let (d, m, p) = (host.state_dim(), host.dim(), self.p);
        let k = e - s;
        let xs = &self.x[s * d..e * d];
        let fxs = &self.fx[s * d..e * d];
        let mut zb = vec![0.0; k * m];
        host.lift_batch(xs, &mut zb)?;
        let zb = DMatrix::from_vec(m, k, zb);
        // B W of the block (zero columns without inputs).
        let ub = &self.u[s * p..e * p];
        let bu = if p == 0 {
            DMatrix::zeros(m, k)
        } else {
            &koopman.b * regressors(&zb, ub, p, self.class)
        };
        let mut grad = vec![0.0; host.n_params()];
        match self.objective {
            Objective::State => {
                // Only the state rows carry weight, and their targets are F(x).
                let ax = koopman.a.rows(0, d);
                let mut we = &ax * &zb - DMatrix::from_column_slice(d, k, fxs);
                we += bu.rows(0, d);
                we /= d as f64;
                let mut dz = ax.tr_mul(&we);
                add_input_terms(&mut dz, &koopman.b.rows(0, d), &we, ub, p, m, self.class);
                dz *= t.scale;
                host.add_vjp(xs, &dz.rows(d, m - d).into_owned(), &mut grad)?;
            }
            Objective::Lifted => {
                let mut zfb = vec![0.0; k * m];
                host.lift_batch(fxs, &mut zfb)?;
                let zfb = DMatrix::from_vec(m, k, zfb);
                let mut we = &koopman.a * &zb - &zfb + &bu;
                for mut col in we.column_iter_mut() {
                    col.component_mul_assign(&t.wdiag);
                }
                let mut dz = koopman.a.tr_mul(&we);
                add_input_terms(&mut dz, &koopman.b.rows(0, m), &we, ub, p, m, self.class);
                dz *= t.scale;
                host.add_vjp(xs, &dz.rows(d, m - d).into_owned(), &mut grad)?;
                let mut dzf = we * (-t.scale);
                for (j, &c) in t.var_coef.iter().enumerate().skip(d) {
                    if c != 0.0 {
                        for (v, &zv) in dzf.row_mut(j).iter_mut().zip(zfb.row(j).iter()) {
                            *v -= t.scale * c * (zv - t.means[j]);
                        }
                    }
                }
                host.add_vjp(fxs, &dzf.rows(d, m - d).into_owned(), &mut grad)?;
            }
        }
        Ok(grad)
    }
}

/// Rows `[z | W(z, u)]`: `m` lifted values and the class's input regressors a row, from the
/// row-major parts (`W = u` for the linear class).
pub(crate) fn rows_with_inputs(
    z: &[f64],
    m: usize,
    u: &[f64],
    p: usize,
    class: crate::control::ModelClass,
) -> Vec<f64> {
    let r = class.regressors(m, p);
    let mut out = Vec::with_capacity(z.len() / m * (m + r));
    let mut w = vec![0.0; r];
    for (zr, ur) in z.chunks_exact(m).zip(u.chunks_exact(p)) {
        out.extend_from_slice(zr);
        class.fill(zr, ur, &mut w);
        out.extend_from_slice(&w);
    }
    out
}

/// The input regressors `W(z, u)` of the columns of `z` (`m x k`), `r x k`.
fn regressors(
    z: &DMatrix<f64>,
    u: &[f64],
    p: usize,
    class: crate::control::ModelClass,
) -> DMatrix<f64> {
    let (m, k) = z.shape();
    let r = class.regressors(m, p);
    let mut w = DMatrix::zeros(r, k);
    for (j, mut col) in w.column_iter_mut().enumerate() {
        class.fill(
            z.column(j).as_slice(),
            &u[j * p..(j + 1) * p],
            col.as_mut_slice(),
        );
    }
    w
}

/// Adds the input terms of `∂(B W(z, u))/∂z` to a gradient `dz = Aᵀ we`: `Σ_{q,i} B_{q,i}ᵀ
/// (we · u_i^q)`, column by column (`b` the rows of `B` the residual `we` has; `B_{q,i}` its
/// columns `((q − 1) p + i) m .. + m`). Nothing for the linear class.
fn add_input_terms(
    dz: &mut DMatrix<f64>,
    b: &nalgebra::DMatrixView<'_, f64>,
    we: &DMatrix<f64>,
    u: &[f64],
    p: usize,
    m: usize,
    class: crate::control::ModelClass,
) {
    if p == 0 {
        return;
    }
    let degree = class.regressors(m, p) / (p * (m + 1));
    for q in 1..=degree {
        for i in 0..p {
            let mut scaled = we.clone();
            for (j, mut col) in scaled.column_iter_mut().enumerate() {
                col *= u[j * p + i].powi(q as i32);
            }
            let block = b.columns(((q - 1) * p + i) * m, m);
            dz.gemm_tr(1.0, &block, &scaled, 1.0);
        }
    }
}

/// `[A B]` of a model with inputs.
pub(crate) fn ab(k: &Koopman) -> DMatrix<f64> {
    let (m, p) = (k.a.nrows(), k.b.ncols());
    let mut out = DMatrix::zeros(m, m + p);
    out.columns_mut(0, m).copy_from(&k.a);
    out.columns_mut(m, p).copy_from(&k.b);
    out
}

/// Means of the columns (observables) of row-major rows of `m` values.
fn column_means(rows: &[f64], m: usize) -> Vec<f64> {
    let n = rows.len() / m;
    let mut s = vec![0.0; m];
    for r in rows.chunks_exact(m) {
        for (a, v) in s.iter_mut().zip(r) {
            *a += v;
        }
    }
    s.iter().map(|v| v / n as f64).collect()
}

/// Population variances of the columns (two passes, no cancellation).
fn column_variances(rows: &[f64], m: usize) -> Vec<f64> {
    let n = rows.len() / m;
    let mu = column_means(rows, m);
    let mut s = vec![0.0; m];
    for r in rows.chunks_exact(m) {
        for ((a, v), u) in s.iter_mut().zip(r).zip(&mu) {
            *a += (v - u) * (v - u);
        }
    }
    s.iter().map(|v| v / n as f64).collect()
}

#[cfg(test)]
mod tests {
    use super::super::optimize::dot;
    use super::*;
    use crate::observables::Observables;
    /// The gradient at `theta` against the five-point difference of `J` along three random
    /// directions (f64 throughout, no f32 rounding): with `h = 1e-4` the truncation error
    /// `O(h⁴)` and the rounding error `ε J / h` are both ~1e-11 relative, so 1e-6 relative is
    /// a wide margin that a wrong term (the variance's derivative, a transposed `A`, a
    /// missing input term) fails by orders of magnitude. Then the validation error on the
    /// same pairs is the objective itself.
    /// `n` random states of `[-2, 2]²` and their images under a smooth nonlinear map (a
    /// pendulum-like step).
    fn pendulum_like_pairs(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> (Vec<f64>, Vec<f64>) {
        use rand::Rng;
        let x: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-2.0..2.0)).collect();
        let fx = x
            .chunks(2)
            .flat_map(|s| [s[0] + 0.1 * s[1], s[1] - 0.1 * s[0].sin() - 0.03 * s[1]])
            .collect();
        (x, fx)
    }

    /// The autonomous problem of `template` on `(x, fx)`, validated on the same pairs, in f64
    /// (no rounding, for finite differences).
    fn autonomous<'a, E>(
        template: &'a E,
        x: &'a [f64],
        fx: &'a [f64],
        objective: Objective,
    ) -> EncoderProblem<'a, E> {
        EncoderProblem {
            template,
            x,
            fx,
            val_x: x,
            val_fx: fx,
            p: 0,
            u: &[],
            val_u: &[],
            class: crate::control::ModelClass::Linear,
            objective,
            options: KdeOptions::new(crate::kde::Solver::Qr),
            round_f32: false,
        }
    }

    fn check_gradient<E: Trainable>(
        p: &EncoderProblem<'_, E>,
        theta: &[f64],
        rng: &mut rand_chacha::ChaCha8Rng,
        what: &str,
    ) {
        use rand::Rng;
        let e = p.eval(theta).unwrap();
        assert!(e.value > 0.0 && e.value.is_finite(), "{what}");
        for _ in 0..3 {
            let v: Vec<f64> = (0..theta.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let h = 1e-4;
            let at = |s: f64| -> f64 {
                let t: Vec<f64> = theta.iter().zip(&v).map(|(a, b)| a + s * b).collect();
                p.eval(&t).unwrap().value
            };
            let fd = (8.0 * (at(h) - at(-h)) - (at(2.0 * h) - at(-2.0 * h))) / (12.0 * h);
            let an = dot(&e.gradient, &v);
            let rel = (fd - an).abs() / an.abs().max(1e-300);
            assert!(
                rel < 1e-6,
                "{what}: finite differences {fd:e}, gradient {an:e}, rel {rel:e}"
            );
        }
        let val = p.validate(&e.point).unwrap();
        assert!(
            (val - e.value).abs() <= 1e-9 * e.value,
            "{what}: {val:e} vs {:e}",
            e.value
        );
    }

    /// With inputs in each model class (`[A B]` on `[z | W(z, u)]`, whose `∂/∂z` carries
    /// `Σ u_i^q B_{q,i}`), the gradient equals finite differences too (without the input
    /// terms the bilinear check is off by 126 %).
    #[test]
    fn the_varpro_gradient_with_inputs_matches_finite_differences_in_every_class() {
        use crate::control::ModelClass;
        use crate::encoder::Network;
        use burn::prelude::Device;
        use rand::{Rng, SeedableRng};
        let device = Device::flex();
        device.seed(11);
        let host = Network::new(2, &[6, 5], &device)
            .unwrap()
            .to_host()
            .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 500;
        let x: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-2.0..2.0)).collect();
        let u: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        // A pendulum-like step whose input acts through the state.
        let fx: Vec<f64> = x
            .chunks(2)
            .zip(&u)
            .flat_map(|(s, &ui)| {
                [
                    s[0] + 0.1 * s[1],
                    s[1] - 0.1 * s[0].sin() + 0.1 * ui * s[0].cos(),
                ]
            })
            .collect();
        let theta = host.params();
        for class in [
            ModelClass::Linear,
            ModelClass::Bilinear,
            ModelClass::Quadratic,
        ] {
            for objective in [Objective::State, Objective::Lifted] {
                let p = EncoderProblem {
                    template: &host,
                    x: &x,
                    fx: &fx,
                    val_x: &x,
                    val_fx: &fx,
                    p: 1,
                    u: &u,
                    val_u: &u,
                    class,
                    objective,
                    options: KdeOptions::new(crate::kde::Solver::Qr),
                    round_f32: false,
                };
                let e = p.eval(&theta).unwrap();
                assert_eq!(e.point.koopman.b.ncols(), class.regressors(host.dim(), 1));
                check_gradient(&p, &theta, &mut rng, &format!("{class} {objective:?}"));
            }
        }
    }

    /// The variable-projection gradient (envelope theorem, exact solve inside) equals
    /// finite differences of `J` along random directions, for both objectives
    /// ([`check_gradient`]).
    #[test]
    fn the_varpro_gradient_matches_finite_differences() {
        use crate::encoder::Network;
        use burn::prelude::Device;
        use rand::SeedableRng;
        let device = Device::flex();
        device.seed(7);
        let host = Network::new(2, &[7, 5], &device)
            .unwrap()
            .to_host()
            .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 400;
        let (x, fx) = pendulum_like_pairs(&mut rng, n);
        let theta = host.params();
        for objective in [Objective::State, Objective::Lifted] {
            let p = autonomous(&host, &x, &fx, objective);
            check_gradient(&p, &theta, &mut rng, &format!("{objective:?}"));
        }
    }

    /// The fixed dictionaries' parameters train through the same objective: Gaussian RBF
    /// centres and `ln σ`, thin-plate centres, and the RBF part of a union with Legendre
    /// polynomials (whose columns have no parameters); the gradient equals finite
    /// differences ([`check_gradient`]) for both objectives.
    #[test]
    fn the_varpro_gradient_of_rbf_centres_and_width_matches_finite_differences() {
        use crate::observables::dictionary::Dictionary;
        use crate::observables::polynomial::{PolynomialDictionary, PolynomialSpec};
        use crate::observables::{RbfDictionary, RbfKernel};
        use crate::system::Interval;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let bounds = [Interval::new(-2.0, 2.0), Interval::new(-2.0, 2.0)];
        let n = 400;
        let (x, fx) = pendulum_like_pairs(&mut rng, n);
        let centres: Vec<f64> = (0..2 * 9).map(|_| rng.random_range(0.0..1.0)).collect();
        let rbf = RbfDictionary::new(&bounds, centres, 0.35).unwrap();
        let poly = PolynomialDictionary::new(&bounds, PolynomialSpec::legendre(3)).unwrap();
        let cases = [
            ("gaussian", Dictionary::Rbf(rbf.clone())),
            (
                "thin-plate",
                Dictionary::Rbf(rbf.clone().with_kernel(RbfKernel::ThinPlate)),
            ),
            (
                "legendre 3 + gaussian",
                Dictionary::union(vec![
                    Dictionary::Polynomial(poly.clone()),
                    Dictionary::Rbf(rbf),
                ])
                .unwrap(),
            ),
        ];
        for (name, dict) in &cases {
            assert_eq!(dict.n_params(), 2 * 9 + 1, "{name}");
        }
        // And an encoder added to the polynomials (its weights the parameters).
        let device = burn::prelude::Device::flex();
        device.seed(13);
        let encoder = crate::encoder::Network::new(2, &[6, 4], &device)
            .unwrap()
            .to_host()
            .unwrap();
        let with_encoder = Dictionary::union(vec![
            Dictionary::Polynomial(poly),
            Dictionary::Encoder(encoder),
        ])
        .unwrap();
        assert_eq!(with_encoder.n_params(), 2 * 6 + 6 + 6 * 4 + 4);
        let cases: Vec<(&str, Dictionary)> = cases
            .into_iter()
            .chain([("legendre 3 + encoder", with_encoder)])
            .collect();
        for (name, dict) in &cases {
            let theta = dict.params();
            let back = dict.with_params(&theta).unwrap().params();
            assert!(
                back.iter().zip(&theta).all(|(a, b)| (a - b).abs() <= 1e-15),
                "{name}: the parameters round-trip (exp and ln to an ulp)"
            );
            for objective in [Objective::State, Objective::Lifted] {
                let p = autonomous(dict, &x, &fx, objective);
                check_gradient(&p, &theta, &mut rng, &format!("{name}, {objective:?}"));
            }
        }
    }
}

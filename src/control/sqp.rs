//! Sequential quadratic programming for the MPC of a lifted model whose prediction is not
//! linear in the inputs (Bruder, Fu & Vasudevan 2021; Folkestad & Burdick 2021):
//!
//! ```text
//! f(z, u) = A z + Σ_i Σ_q u_i^q (B_{q,i} z + b_{q,i})      (q = 1 bilinear, q = 1, 2 quadratic)
//! lifted:      z_{k+1} = f(z_k, u_k) + d                    (m values a step)
//! re-encoded:  x_{k+1} = C f(z(x_k), u_k) + C d             (d values a step)
//! ```
//!
//! ([`Prediction`]). The re-encoded prediction is what bkde's re-encoded rollouts do; over a
//! horizon it is far more accurate than the lifted recursion, whose one-step errors in the
//! lifted coordinates grow through `A` (measured: docs/results/control.md). From a guess `Ū`
//! (the last plan shifted, or the input reference held) each iteration
//!
//! 1. rolls the guess out, `ȳ_k = C z̄_k` (or `x̄_k`);
//! 2. linearises along it and condenses, `Y ≈ ȳ + Γ (U − Ū)`: the sensitivities to the
//!    inputs are carried forward, `S_{k+1} = [G_k S_k | F_u,k]`, with `F_u[:, i] = Σ q
//!    u_i^{q−1} (B_{q,i} z̄ + b_{q,i})` and `G_k = F_z = A + Σ u_i^q B_{q,i}` (lifted, `m x m`:
//!    `m² p H²` flops in all) or `G_k = C F_z J_z(x̄_k)` (re-encoded, `d x d`, with the
//!    lifting's Jacobian by central differences: `d m` flops a step);
//! 3. solves the QP of that linear prediction with the same weights, box and reference as
//!    the linear MPC (Gauss–Newton: the Hessian is `2 (Γᵀ Q̄ Γ + R̄)`, always convex);
//! 4. steps towards its solution, halving the step until the cost of the *nonlinear*
//!    prediction decreases (the QP's solution is a descent direction of that cost, so
//!    some step does).
//!
//! It stops after [`SqpSettings::iterations`] QPs or when no input moves by more than
//! [`SqpSettings::tolerance`] of its box. On a linear model whose lifted prediction is exact
//! the linearisation is the model and the first QP's solution is the linear MPC's (tested).
//!
//! [`Prediction`]: super::problem::Prediction
//! [`SqpSettings::iterations`]: super::problem::SqpSettings::iterations
//! [`SqpSettings::tolerance`]: super::problem::SqpSettings::tolerance

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use clarabel::algebra::CscMatrix;

use super::problem::{hessian, linear_term, upper_csc, InputModel, MpcSettings, Plan, Prediction};
use crate::error::{ensure_finite, Error, Result};
use crate::observables::Observables;

/// Halvings of a step before the SQP gives up on decreasing the cost (a step of 1/64).
const BACKTRACKS: usize = 6;

/// Checks that the SQP's work space of horizon `h` fits in memory: the sensitivities
/// (two `n x H p`, `n = m` lifted or `d` re-encoded), the lifted state Jacobian (`m x m`),
/// the condensed `Γ` and the rollout with its products.
pub(crate) fn check_fits(model: &InputModel, h: usize, prediction: Prediction) -> Result<()> {
    let (m, p, d) = (model.dim() as f64, model.inputs() as f64, model.d as f64);
    let (hf, k) = (h as f64, degree(model) as f64);
    let (n, jac) = match prediction {
        Prediction::Reencoded => (d, m * d),
        _ => (m, m * m),
    };
    let bytes = 8.0 * (2.0 * n * hf * p + jac + hf * d * hf * p + (hf + 1.0) * m + hf * n * k * p);
    crate::util::memory::check_fits(
        || format!("the SQP of horizon {h} over {} observables", model.dim()),
        bytes,
        " (a horizon of tens of steps is usual; the default is 20)",
    )
}

/// The state rows of a model, `C A` (`d x m`) and `C B` (`d x` its columns): all that the
/// re-encoded prediction multiplies by.
#[derive(Debug, Clone)]
pub(crate) struct Rows {
    ca: DMatrix<f64>,
    cb: DMatrix<f64>,
}

impl Rows {
    pub(crate) fn new(model: &InputModel) -> Self {
        Self {
            ca: model.a.rows(0, model.d).into_owned(),
            cb: model.b.rows(0, model.d).into_owned(),
        }
    }
}

/// What a rollout predicts with.
#[derive(Clone, Copy)]
enum Predictor<'a> {
    Lifted(&'a InputModel),
    Reencoded {
        model: &'a InputModel,
        rows: &'a Rows,
        lift: &'a dyn Observables,
    },
}

/// Powers of the input that multiply `z` (0 linear, 1 bilinear, 2 quadratic).
fn degree(model: &InputModel) -> usize {
    let (m, p) = (model.dim(), model.inputs());
    model.class.regressors(m, p) / (p * (m + 1))
}

/// Powers of the input alone, `b_{q,i} u_i^q` (1 linear and bilinear, 2 quadratic).
fn powers(model: &InputModel) -> usize {
    degree(model).max(1)
}

/// `B_{q,i}` (`q = 1..=K`, input `i`): columns `((q − 1) p + i) m .. + m` of `B`,
/// contiguous in column-major storage.
fn block(model: &InputModel, q: usize, i: usize) -> &[f64] {
    let (m, p) = (model.dim(), model.inputs());
    let off = ((q - 1) * p + i) * m;
    &model.b.as_slice()[off * m..(off + m) * m]
}

/// `b_{q,i}`: the column of `u_i^q` alone, after the blocks.
fn tail(model: &InputModel, q: usize, i: usize) -> &[f64] {
    let (m, p) = (model.dim(), model.inputs());
    let col = degree(model) * p * m + (q - 1) * p + i;
    &model.b.as_slice()[col * m..(col + 1) * m]
}

/// A rollout: the predicted states (lifted `z̄_0..z̄_H`, or re-encoded `x̄_0..x̄_H`) and,
/// per step, the products `B_{q,i} z̄_k` (`n x K p`, column `(q − 1) p + i`; re-encoded:
/// their state rows), which the Jacobians reuse.
struct Rollout {
    traj: Vec<DVector<f64>>,
    products: Vec<DMatrix<f64>>,
}

/// The rollout of `u` from the lifted state `z0` (its first `d` values the state).
fn rollout(pred: Predictor<'_>, z0: &[f64], u: &[f64], dist: Option<&DVector<f64>>) -> Rollout {
    match pred {
        Predictor::Lifted(model) => lifted_rollout(model, z0, u, dist),
        Predictor::Reencoded { model, rows, lift } => {
            let d = model.d;
            let dist = dist.map(|v| v.rows(0, d).into_owned());
            reencoded_rollout(model, rows, lift, &z0[..d], u, dist.as_ref())
        }
    }
}

/// `x_{k+1} = C f(z(x_k), u_k) + C d`: each step lifts the predicted state.
fn reencoded_rollout(
    model: &InputModel,
    rows: &Rows,
    lift: &dyn Observables,
    x0: &[f64],
    u: &[f64],
    dist: Option<&DVector<f64>>,
) -> Rollout {
    let (m, p, k, d) = (model.dim(), model.inputs(), degree(model), model.d);
    let h = u.len() / p;
    let mut traj = Vec::with_capacity(h + 1);
    let mut products = Vec::with_capacity(h);
    traj.push(DVector::from_column_slice(x0));
    let mut z = DVector::zeros(m);
    for uk in u.chunks_exact(p) {
        lift.lift(
            traj.last().expect("the rollout starts with x0").as_slice(),
            z.as_mut_slice(),
        );
        let mut prod = DMatrix::zeros(d, k * p);
        for c in 0..k * p {
            prod.column_mut(c)
                .gemv(1.0, &rows.cb.columns(c * m, m), &z, 0.0);
        }
        let mut next = &rows.ca * &z;
        for q in 1..=powers(model) {
            for (i, &ui) in uk.iter().enumerate() {
                let w = ui.powi(q as i32);
                let c = (q - 1) * p + i;
                if q <= k {
                    next.axpy(w, &prod.column(c), 1.0);
                }
                next.axpy(w, &rows.cb.column(k * p * m + c), 1.0);
            }
        }
        if let Some(dv) = dist {
            next += dv;
        }
        traj.push(next);
        products.push(prod);
    }
    Rollout { traj, products }
}

/// `y = M z` for an `m x m` column-major block `M`.
fn gemv(block: &[f64], z: &DVector<f64>, y: &mut [f64]) {
    let m = z.len();
    let view = nalgebra::DMatrixView::from_slice(block, m, m);
    let mut out = nalgebra::DVectorViewMut::from_slice(y, m);
    out.gemv(1.0, &view, z, 0.0);
}

/// The lifted rollout of the inputs `u` (`H p`) from `z0`, the disturbance added each step.
/// Each step's products `A z` and `B_{q,i} z` are the `1 + K p` matrix-vector products of
/// `m x m` blocks, in parallel (at cable3's shape a step reads 8 MB of matrices).
fn lifted_rollout(
    model: &InputModel,
    z0: &[f64],
    u: &[f64],
    dist: Option<&DVector<f64>>,
) -> Rollout {
    let (m, p, k) = (model.dim(), model.inputs(), degree(model));
    let h = u.len() / p;
    let mut traj = Vec::with_capacity(h + 1);
    let mut products = Vec::with_capacity(h);
    traj.push(DVector::from_column_slice(z0));
    for uk in u.chunks_exact(p) {
        let z = traj.last().expect("the rollout starts with z0");
        let mut prod = DMatrix::zeros(m, 1 + k * p);
        let product = |(c, col): (usize, &mut [f64])| match c {
            0 => gemv(model.a.as_slice(), z, col),
            c => gemv(block(model, 1 + (c - 1) / p, (c - 1) % p), z, col),
        };
        if m >= PARALLEL_MIN_DIM {
            prod.as_mut_slice()
                .par_chunks_mut(m)
                .enumerate()
                .for_each(product);
        } else {
            prod.as_mut_slice()
                .chunks_mut(m)
                .enumerate()
                .for_each(product);
        }
        let mut next = prod.column(0).into_owned();
        for q in 1..=powers(model) {
            for (i, &ui) in uk.iter().enumerate() {
                let w = ui.powi(q as i32);
                if q <= k {
                    next.axpy(w, &prod.column(1 + (q - 1) * p + i), 1.0);
                }
                for (n, t) in next.iter_mut().zip(tail(model, q, i)) {
                    *n += w * t;
                }
            }
        }
        if let Some(d) = dist {
            next += d;
        }
        traj.push(next);
        products.push(prod.columns(1, k * p).into_owned());
    }
    Rollout { traj, products }
}

/// The predicted states `C z_k`, `k = 1..H`, of a rollout, `H x d` row-major.
fn states(traj: &[DVector<f64>], d: usize) -> Vec<f64> {
    traj[1..]
        .iter()
        .flat_map(|z| z.as_slice()[..d].iter().copied())
        .collect()
}

/// The MPC's cost of a rollout: `Σ_k |C z_k − x_ref,k|²_Q + |u_k − u_ref|²_R` (`target`: one
/// state held, or one per step).
fn cost(mpc: &dyn Problem, traj: &[DVector<f64>], u: &[f64], target: &[f64], u_ref: &[f64]) -> f64 {
    let s = mpc.settings();
    let (d, p, n) = (s.q.len(), u_ref.len(), target.len());
    let states: f64 = traj[1..]
        .iter()
        .enumerate()
        .map(|(k, z)| {
            let tk = &target[(k * d) % n..][..d];
            (0..d).map(|i| s.q[i] * (z[i] - tk[i]).powi(2)).sum::<f64>()
        })
        .sum();
    let inputs: f64 = u
        .iter()
        .enumerate()
        .map(|(j, v)| s.r[j % p] * (v - u_ref[j % p]).powi(2))
        .sum();
    states + inputs
}

/// `F_u` (`n x p`) at `(z, u)` from the products `B_{q,i} z` (`n` rows) and the input
/// columns `b_{q,i}` (`tails[(q − 1) p + i]`): `F_u[:, i] = Σ_q q u_i^{q−1} (B_{q,i} z +
/// b_{q,i})` (a linear model has no products: `F_u = B`).
fn input_jacobian(products: &DMatrix<f64>, tails: &[&[f64]], u: &[f64], fu: &mut DMatrix<f64>) {
    let p = u.len();
    fu.fill(0.0);
    for (c, t) in tails.iter().enumerate() {
        let (q, i) = (c / p + 1, c % p);
        let dq = q as f64 * u[i].powi(q as i32 - 1);
        let mut col = fu.column_mut(i);
        if c < products.ncols() {
            col.axpy(dq, &products.column(c), 1.0);
        }
        for (f, tv) in col.iter_mut().zip(t.iter()) {
            *f += dq * tv;
        }
    }
}

/// The input columns `b_{q,i}` of the lifted model, in `input_jacobian`'s order.
fn lifted_tails(model: &InputModel) -> Vec<&[f64]> {
    let p = model.inputs();
    (1..=powers(model))
        .flat_map(|q| (0..p).map(move |i| (q, i)))
        .map(|(q, i)| tail(model, q, i))
        .collect()
}

/// Below this many observables the SQP's products run on one thread: at the pendulum's
/// 102 the threads' start costs more than the work (measured in `bkde bench`).
const PARALLEL_MIN_DIM: usize = 256;

/// `F_z = A + Σ_{q,i} u_i^q B_{q,i}` into `fz`, a band of columns per thread.
fn state_jacobian(model: &InputModel, u: &[f64], fz: &mut DMatrix<f64>) {
    let (m, p, k) = (model.dim(), model.inputs(), degree(model));
    let weights: Vec<(f64, &[f64])> = (1..=k)
        .flat_map(|q| (0..p).map(move |i| (q, i)))
        .map(|(q, i)| (u[i].powi(q as i32), block(model, q, i)))
        .collect();
    const BAND: usize = 32;
    let band = |(c, out): (usize, &mut [f64])| {
        let start = c * BAND * m;
        out.copy_from_slice(&model.a.as_slice()[start..start + out.len()]);
        let len = out.len();
        for (w, b) in &weights {
            for (o, v) in out.iter_mut().zip(&b[start..start + len]) {
                *o += w * v;
            }
        }
    };
    if m >= PARALLEL_MIN_DIM {
        fz.as_mut_slice()
            .par_chunks_mut(BAND * m)
            .enumerate()
            .for_each(band);
    } else {
        fz.as_mut_slice()
            .chunks_mut(BAND * m)
            .enumerate()
            .for_each(band);
    }
}

/// The condensed sensitivities `Γ` (`H d x H p`, block `(k, j)` = `C ∂z_{k+1}/∂u_j`) of a
/// rollout of `u`.
fn sensitivities(pred: Predictor<'_>, roll: &Rollout, u: &[f64]) -> DMatrix<f64> {
    match pred {
        Predictor::Lifted(model) => lifted_sensitivities(model, roll, u),
        Predictor::Reencoded { model, rows, lift } => {
            reencoded_sensitivities(model, rows, lift, roll, u)
        }
    }
}

/// The lifting's Jacobian `∂z/∂x` (`m x d`) at `x` by central differences, each step
/// `ε^{1/3} max(1, |x_j|)` (truncation and rounding balanced: ~1e-11 relative).
fn lift_jacobian(lift: &dyn Observables, x: &[f64], jac: &mut DMatrix<f64>) {
    let m = lift.dim();
    let (mut xp, mut zp, mut zm) = (x.to_vec(), vec![0.0; m], vec![0.0; m]);
    for j in 0..x.len() {
        let h = f64::EPSILON.cbrt() * x[j].abs().max(1.0);
        xp[j] = x[j] + h;
        lift.lift(&xp, &mut zp);
        xp[j] = x[j] - h;
        lift.lift(&xp, &mut zm);
        xp[j] = x[j];
        let scale = 1.0 / (2.0 * h);
        for (o, (a, b)) in jac.column_mut(j).iter_mut().zip(zp.iter().zip(&zm)) {
            *o = (a - b) * scale;
        }
    }
}

/// Re-encoded sensitivities: `S_{k+1} = [C F_z,k J_z(x̄_k) S_k | C F_u,k]`, all `d` rows
/// outputs.
fn reencoded_sensitivities(
    model: &InputModel,
    rows: &Rows,
    lift: &dyn Observables,
    roll: &Rollout,
    u: &[f64],
) -> DMatrix<f64> {
    let (m, p, d, k) = (model.dim(), model.inputs(), model.d, degree(model));
    let h = u.len() / p;
    let tails: Vec<&[f64]> = (0..powers(model) * p)
        .map(|c| &rows.cb.as_slice()[(k * p * m + c) * d..(k * p * m + c + 1) * d])
        .collect();
    let mut s = DMatrix::zeros(d, h * p);
    let (mut gu, mut jac) = (DMatrix::zeros(d, p), DMatrix::zeros(m, d));
    let mut gamma = DMatrix::zeros(h * d, h * p);
    for step in 0..h {
        let uk = &u[step * p..(step + 1) * p];
        input_jacobian(&roll.products[step], &tails, uk, &mut gu);
        if step > 0 {
            let mut cfz = rows.ca.clone();
            for c in 0..k * p {
                let (q, i) = (c / p + 1, c % p);
                cfz += rows.cb.columns(c * m, m) * uk[i].powi(q as i32);
            }
            lift_jacobian(lift, roll.traj[step].as_slice(), &mut jac);
            let g = cfz * &jac;
            let prev = s.columns(0, step * p).into_owned();
            s.columns_mut(0, step * p).copy_from(&(g * prev));
        }
        s.columns_mut(step * p, p).copy_from(&gu);
        gamma
            .view_mut((step * d, 0), (d, (step + 1) * p))
            .copy_from(&s.columns(0, (step + 1) * p));
    }
    gamma
}

/// Lifted sensitivities: the product `F_z,k S` is split by columns over the threads.
fn lifted_sensitivities(model: &InputModel, roll: &Rollout, u: &[f64]) -> DMatrix<f64> {
    let (m, p, d) = (model.dim(), model.inputs(), model.d);
    let h = u.len() / p;
    let (mut s, mut next) = (DMatrix::zeros(m, h * p), DMatrix::zeros(m, h * p));
    let (mut fz, mut fu) = (DMatrix::zeros(m, m), DMatrix::zeros(m, p));
    let mut gamma = DMatrix::zeros(h * d, h * p);
    let tails = lifted_tails(model);
    // Columns per task: at least 8, so that each product is a real matrix product.
    let threads = if m >= PARALLEL_MIN_DIM {
        rayon::current_num_threads()
    } else {
        1
    };
    let per = |cols: usize| cols.div_ceil(threads).max(8);
    for k in 0..h {
        let uk = &u[k * p..(k + 1) * p];
        input_jacobian(&roll.products[k], &tails, uk, &mut fu);
        if k > 0 {
            state_jacobian(model, uk, &mut fz);
            let cols = k * p;
            let chunk = per(cols);
            let src = s.as_slice();
            next.as_mut_slice()[..cols * m]
                .par_chunks_mut(chunk * m)
                .enumerate()
                .for_each(|(c, out)| {
                    let n = out.len() / m;
                    let from = &src[c * chunk * m..(c * chunk + n) * m];
                    let mut out = nalgebra::DMatrixViewMut::from_slice(out, m, n);
                    out.gemm(
                        1.0,
                        &fz,
                        &nalgebra::DMatrixView::from_slice(from, m, n),
                        0.0,
                    );
                });
        }
        next.columns_mut(k * p, p).copy_from(&fu);
        std::mem::swap(&mut s, &mut next);
        gamma
            .view_mut((k * d, 0), (d, (k + 1) * p))
            .copy_from(&s.view((0, 0), (d, (k + 1) * p)));
    }
    gamma
}

/// What the SQP needs of the MPC it iterates for ([`super::mpc::Mpc`]): the model, the
/// settings, the state rows of a re-encoded prediction, and its QP solver.
pub(crate) trait Problem {
    fn model(&self) -> &InputModel;
    fn settings(&self) -> &MpcSettings;
    fn rows(&self) -> Option<&Rows>;
    /// The box-constrained QP `min ½ uᵀ P u + linᵀ u`: the inputs and the solver's
    /// iterations.
    fn qp(&self, hessian: &CscMatrix<f64>, lin: &DVector<f64>) -> Result<(Vec<f64>, u32)>;
}

/// The SQP's plan (module docs); `Mpc::solve` checked the shapes and values.
pub(crate) fn solve(
    mpc: &dyn Problem,
    z0: &[f64],
    target: &[f64],
    u_ref: &[f64],
    dist: Option<&[f64]>,
    warm: Option<&[f64]>,
    lift: Option<&dyn Observables>,
) -> Result<Plan> {
    let (model, settings) = (mpc.model(), mpc.settings());
    let pred = match (mpc.rows(), lift) {
        (Some(rows), Some(lift)) => Predictor::Reencoded { model, rows, lift },
        _ => Predictor::Lifted(model),
    };
    let (d, p, h) = (model.d, model.inputs(), settings.horizon);
    let dist = dist.map(DVector::from_column_slice);
    let clip = |j: usize, v: f64| {
        let b = &settings.bounds[j % p];
        v.clamp(b.lo, b.hi)
    };
    let mut u: Vec<f64> = match warm {
        Some(w) => w.iter().enumerate().map(|(j, &v)| clip(j, v)).collect(),
        None => (0..h * p).map(|j| clip(j, u_ref[j % p])).collect(),
    };
    let mut roll = rollout(pred, z0, &u, dist.as_ref());
    let mut best = cost(mpc, &roll.traj, &u, target, u_ref);
    if !best.is_finite() {
        return Err(Error::NonFinite {
            context: "the MPC's prediction from its first guess (the model's rollout overflows)"
                .into(),
        });
    }
    let (mut qps, mut iterations) = (0u32, 0u32);
    for _ in 0..settings.sqp.iterations {
        let gamma = sensitivities(pred, &roll, &u);
        ensure_finite(gamma.as_slice(), || {
            "the SQP's linearised predictions (the sensitivities overflow)".into()
        })?;
        let free =
            DVector::from_vec(states(&roll.traj, d)) - &gamma * DVector::from_column_slice(&u);
        let lin = linear_term(&gamma, &free, target, u_ref, settings)?;
        let hess = upper_csc(&hessian(&gamma, settings)?);
        let (x, its) = mpc.qp(&hess, &lin)?;
        qps += 1;
        iterations += its;
        // Backtracking on the nonlinear cost; the box is convex, so every step stays in it.
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..=BACKTRACKS {
            let trial: Vec<f64> = u
                .iter()
                .zip(&x)
                .enumerate()
                .map(|(j, (a, b))| clip(j, a + alpha * (b - a)))
                .collect();
            let t = rollout(pred, z0, &trial, dist.as_ref());
            let c = cost(mpc, &t.traj, &trial, target, u_ref);
            if c <= best {
                accepted = Some((trial, t, c));
                break;
            }
            alpha *= 0.5;
        }
        let Some((trial, t, c)) = accepted else { break };
        let moved = trial
            .iter()
            .zip(&u)
            .enumerate()
            .map(|(j, (a, b))| {
                (a - b).abs() / settings.bounds[j % p].width().max(f64::MIN_POSITIVE)
            })
            .fold(0.0f64, f64::max);
        (u, roll, best) = (trial, t, c);
        if moved <= settings.sqp.tolerance {
            break;
        }
    }
    let predicted = states(&roll.traj, d);
    ensure_finite(&predicted, || "the SQP's predicted states".into())?;
    Ok(Plan {
        inputs: u,
        predicted,
        iterations,
        qps,
        seconds: 0.0,
    })
}

/// The input that holds the target in the model with the disturbance estimate: least
/// squares of `C (f(z, u) + d) = x_ref` at `z = z(x_ref)` by Gauss–Newton from `u = 0`
/// (exact in one step for a bilinear model, which is affine in `u`).
pub(crate) fn holding_input(
    model: &InputModel,
    z_target: &[f64],
    target: &[f64],
    dist: Option<&[f64]>,
) -> Result<Vec<f64>> {
    let (m, p, d) = (model.dim(), model.inputs(), model.d);
    // One step at u = 0 gives A z and the products B_{q,i} z: f(z, u) and F_u follow.
    let at = lifted_rollout(model, z_target, &vec![0.0; p], None);
    let (az, products) = (&at.traj[1], &at.products[0]);
    let mut fu = DMatrix::zeros(m, p);
    let residual = |u: &[f64]| {
        let mut f = az.rows(0, d).into_owned();
        for q in 1..=powers(model) {
            for (i, &ui) in u.iter().enumerate() {
                let w = ui.powi(q as i32);
                let c = (q - 1) * p + i;
                for (r, fr) in f.iter_mut().enumerate() {
                    let product = if c < products.ncols() {
                        products[(r, c)]
                    } else {
                        0.0
                    };
                    *fr += w * (product + tail(model, q, i)[r]);
                }
            }
        }
        let mut r = f - DVector::from_column_slice(target);
        if let Some(dist) = dist {
            r += DVector::from_column_slice(&dist[..d]);
        }
        r
    };
    let mut u = vec![0.0; p];
    let mut r = residual(&u);
    for _ in 0..20 {
        input_jacobian(products, &lifted_tails(model), &u, &mut fu);
        let step = fu
            .rows(0, d)
            .into_owned()
            .svd(true, true)
            .solve(&r, 1e-12)
            .map_err(|e| Error::LinearAlgebra(format!("the holding input: {e}")))?;
        let next: Vec<f64> = u.iter().zip(step.iter()).map(|(a, s)| a - s).collect();
        let rn = residual(&next);
        if !(rn.norm() < r.norm()) {
            break;
        }
        let small = step.amax() <= 1e-12 * (1.0 + next.iter().fold(0.0f64, |a, v| a.max(v.abs())));
        (u, r) = (next, rn);
        if small {
            break;
        }
    }
    ensure_finite(&u, || "the model's holding input".into())?;
    Ok(u)
}

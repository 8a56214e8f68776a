//! Sequential quadratic programming for the MPC of a bilinear or quadratic lifted model
//! (Bruder, Fu & Vasudevan 2021; Folkestad & Burdick 2021):
//!
//! ```text
//! z_{k+1} = f(z_k, u_k) + d,    f(z, u) = A z + Σ_i Σ_q u_i^q (B_{q,i} z + b_{q,i})
//! ```
//!
//! (`q = 1` bilinear, `q = 1, 2` quadratic). From a guess `Ū` (the last plan shifted, or
//! the input reference held) each iteration
//!
//! 1. rolls the guess out through the model, `z̄_k` and `ȳ_k = C z̄_k`;
//! 2. linearises along it, `δz_{k+1} = F_z,k δz_k + F_u,k δu_k` with
//!    `F_z = A + Σ u_i^q B_{q,i}` and `F_u[:, i] = Σ q u_i^{q−1} (B_{q,i} z̄ + b_{q,i})`, and
//!    condenses it, `Y ≈ ȳ + Γ (U − Ū)`: the sensitivities `∂z_k/∂u_j` are carried forward
//!    as one `m x k p` matrix, multiplied by `F_z,k` each step (`m² p H²` flops in all);
//! 3. solves the QP of that linear prediction with the same weights, box and reference as
//!    the linear MPC (Gauss–Newton: the Hessian is `2 (Γᵀ Q̄ Γ + R̄)`, always convex);
//! 4. steps towards its solution, halving the step until the cost of the *nonlinear*
//!    prediction decreases (the QP's solution is a descent direction of that cost, so
//!    some step does).
//!
//! It stops after [`SqpSettings::iterations`] QPs or when no input moves by more than
//! [`SqpSettings::tolerance`] of its box. On a linear model (`B_{q,i} = 0`) the linearisation
//! is the model and the first QP's solution is the linear MPC's (tested).
//!
//! [`SqpSettings::iterations`]: super::mpc::SqpSettings::iterations
//! [`SqpSettings::tolerance`]: super::mpc::SqpSettings::tolerance

use nalgebra::{DMatrix, DVector};

use super::mpc::{hessian, linear_term, upper_csc, InputModel, Mpc, Plan};
use crate::error::{ensure_finite, Error, Result};

/// Halvings of a step before the SQP gives up on decreasing the cost (a step of 1/64).
const BACKTRACKS: usize = 6;

/// Checks that the SQP's work space of horizon `h` fits in memory: two sensitivity
/// matrices (`m x H p`), the state Jacobian (`m x m`), the condensed `Γ` and the rollout.
pub(crate) fn check_fits(model: &InputModel, h: usize) -> Result<()> {
    let (m, p, d) = (model.dim() as f64, model.inputs() as f64, model.d as f64);
    let hf = h as f64;
    let bytes = 8.0 * (2.0 * m * hf * p + m * m + hf * d * hf * p + (hf + 1.0) * m + hf * m * p);
    crate::memory::check_fits(
        || format!("the SQP of horizon {h} over {} observables", model.dim()),
        bytes,
        " (a horizon of tens of steps is usual; the default is 20)",
    )
}

/// The model's rollout of the inputs `u` (`H p`) from `z0`, the disturbance added each step:
/// `H + 1` lifted states.
fn rollout(
    model: &InputModel,
    z0: &[f64],
    u: &[f64],
    dist: Option<&DVector<f64>>,
) -> Vec<DVector<f64>> {
    let p = model.inputs();
    let mut traj = Vec::with_capacity(u.len() / p + 1);
    traj.push(DVector::from_column_slice(z0));
    for uk in u.chunks_exact(p) {
        let mut next = model.step(traj.last().expect("the rollout starts with z0"), uk);
        if let Some(d) = dist {
            next += d;
        }
        traj.push(next);
    }
    traj
}

/// The predicted states `C z_k`, `k = 1..H`, of a rollout, `H x d` row-major.
fn states(traj: &[DVector<f64>], d: usize) -> Vec<f64> {
    traj[1..]
        .iter()
        .flat_map(|z| z.as_slice()[..d].iter().copied())
        .collect()
}

/// The MPC's cost of a rollout: `Σ_k |C z_k − x_ref|²_Q + |u_k − u_ref|²_R`.
fn cost(mpc: &Mpc, traj: &[DVector<f64>], u: &[f64], target: &[f64], u_ref: &[f64]) -> f64 {
    let s = mpc.settings();
    let (d, p) = (target.len(), u_ref.len());
    let states: f64 = traj[1..]
        .iter()
        .map(|z| {
            (0..d)
                .map(|i| s.q[i] * (z[i] - target[i]).powi(2))
                .sum::<f64>()
        })
        .sum();
    let inputs: f64 = u
        .iter()
        .enumerate()
        .map(|(j, v)| s.r[j % p] * (v - u_ref[j % p]).powi(2))
        .sum();
    states + inputs
}

/// The Jacobians of `f` at `(z, u)`: `F_z` (`m x m`) and `F_u` (`m x p`), into `fz`, `fu`.
pub(crate) fn jacobians(
    model: &InputModel,
    z: &DVector<f64>,
    u: &[f64],
    fz: &mut DMatrix<f64>,
    fu: &mut DMatrix<f64>,
) {
    let (m, p) = (model.dim(), model.inputs());
    let k = model.class.regressors(m, p) / (p * (m + 1));
    fz.copy_from(&model.a);
    fu.fill(0.0);
    let b = model.b.as_slice();
    for q in 1..=k {
        for (i, &ui) in u.iter().enumerate() {
            // B_{q,i}: columns ((q−1) p + i) m .. + m, contiguous in column-major B.
            let off = ((q - 1) * p + i) * m;
            let block = model.b.columns(off, m);
            let w = ui.powi(q as i32);
            for (f, bv) in fz.as_mut_slice().iter_mut().zip(&b[off * m..(off + m) * m]) {
                *f += w * bv;
            }
            let dq = q as f64 * ui.powi(q as i32 - 1);
            let mut col = fu.column_mut(i);
            col.gemv(dq, &block, z, 1.0);
            col.axpy(dq, &model.b.column(k * p * m + (q - 1) * p + i), 1.0);
        }
    }
}

/// The condensed sensitivities `Γ` (`H d x H p`, block `(k, j)` = `C ∂z_{k+1}/∂u_j`) of the
/// rollout `traj` of `u`.
fn sensitivities(model: &InputModel, traj: &[DVector<f64>], u: &[f64]) -> DMatrix<f64> {
    let (m, p, d) = (model.dim(), model.inputs(), model.d);
    let h = u.len() / p;
    let (mut s, mut next) = (DMatrix::zeros(m, h * p), DMatrix::zeros(m, h * p));
    let (mut fz, mut fu) = (DMatrix::zeros(m, m), DMatrix::zeros(m, p));
    let mut gamma = DMatrix::zeros(h * d, h * p);
    for k in 0..h {
        jacobians(model, &traj[k], &u[k * p..(k + 1) * p], &mut fz, &mut fu);
        if k > 0 {
            next.columns_mut(0, k * p)
                .gemm(1.0, &fz, &s.columns(0, k * p), 0.0);
        }
        next.columns_mut(k * p, p).copy_from(&fu);
        std::mem::swap(&mut s, &mut next);
        gamma
            .view_mut((k * d, 0), (d, (k + 1) * p))
            .copy_from(&s.view((0, 0), (d, (k + 1) * p)));
    }
    gamma
}

/// The SQP's plan (module docs); `Mpc::solve` checked the shapes and values.
pub(crate) fn solve(
    mpc: &Mpc,
    z0: &[f64],
    target: &[f64],
    u_ref: &[f64],
    dist: Option<&[f64]>,
    warm: Option<&[f64]>,
) -> Result<Plan> {
    let (model, settings) = (mpc.model(), mpc.settings());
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
    let mut traj = rollout(model, z0, &u, dist.as_ref());
    let mut best = cost(mpc, &traj, &u, target, u_ref);
    if !best.is_finite() {
        return Err(Error::NonFinite {
            context: "the MPC's prediction from its first guess (the model's rollout overflows)"
                .into(),
        });
    }
    let (mut qps, mut iterations) = (0u32, 0u32);
    for _ in 0..settings.sqp.iterations {
        let gamma = sensitivities(model, &traj, &u);
        ensure_finite(gamma.as_slice(), || {
            "the SQP's linearised predictions (the sensitivities overflow)".into()
        })?;
        let free = DVector::from_vec(states(&traj, d)) - &gamma * DVector::from_column_slice(&u);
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
            let t = rollout(model, z0, &trial, dist.as_ref());
            let c = cost(mpc, &t, &trial, target, u_ref);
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
        (u, traj, best) = (trial, t, c);
        if moved <= settings.sqp.tolerance {
            break;
        }
    }
    let predicted = states(&traj, d);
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
    let z = DVector::from_column_slice(z_target);
    let (mut fz, mut fu) = (DMatrix::zeros(m, m), DMatrix::zeros(m, p));
    let residual = |u: &[f64]| {
        let mut r = model.step(&z, u).rows(0, d) - DVector::from_column_slice(target);
        if let Some(dist) = dist {
            r += DVector::from_column_slice(&dist[..d]);
        }
        r
    };
    let mut u = vec![0.0; p];
    let mut r = residual(&u);
    for _ in 0..20 {
        jacobians(model, &z, &u, &mut fz, &mut fu);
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

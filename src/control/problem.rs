//! What the MPC solves, shared by its condensed QP ([`super::mpc`]) and its SQP
//! ([`super::sqp`]): the model with inputs, the settings, a plan, and the condensed QP's
//! Hessian and linear term.

use clarabel::algebra::CscMatrix;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::ModelClass;
use crate::error::{ensure_finite, Result};
use crate::system::Interval;

crate::choice! {
    /// How the loop corrects the model's bias.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum Disturbance: "disturbance model" {
        /// The model as it is.
        None = "none",
        /// The last lifted one-step error, held over the horizon (module docs).
        #[default]
        Lifted = "lifted",
    }
}

crate::choice! {
    /// What the MPC predicts with over its horizon.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum Prediction: "prediction" {
        /// `lifted` for a linear model, `reencoded` for a bilinear or quadratic one.
        #[default]
        Auto = "auto",
        /// The lifted recursion `z_{k+1} = f(z_k, u_k) + d` (for a linear model the
        /// condensed QP, built once).
        Lifted = "lifted",
        /// The state re-encoded every step, `x_{k+1} = C f(z(x_k), u_k) + C d`, by SQP: the
        /// re-encoded rollouts that bkde evaluates, far more accurate over a horizon than
        /// the lifted recursion, whose errors grow through `A`.
        Reencoded = "reencoded",
    }
}

/// How the MPC iterates when its prediction is nonlinear ([`crate::control::sqp`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SqpSettings {
    /// QPs per control step at most (`>= 1`): each linearises about the last iterate.
    pub iterations: usize,
    /// Stop when no input moved by more than this fraction of its box's width.
    pub tolerance: f64,
    pub prediction: Prediction,
}

impl Default for SqpSettings {
    /// Three QPs, stopping at steps below 1e-6 of the box: warm-started from the last
    /// plan, the iterates of a closed loop move little after the first.
    fn default() -> Self {
        Self {
            iterations: 3,
            tolerance: 1e-6,
            prediction: Prediction::Auto,
        }
    }
}

impl Prediction {
    /// `Auto` made definite for a model of `class`.
    pub fn resolve(self, class: ModelClass) -> Self {
        match (self, class) {
            (Self::Auto, ModelClass::Linear) => Self::Lifted,
            (Self::Auto, _) => Self::Reencoded,
            (p, _) => p,
        }
    }
}

/// Weights and horizon of the MPC.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MpcSettings {
    /// Steps predicted and optimised, `H >= 1`.
    pub horizon: usize,
    /// State weights `Q = diag(q)`, one per state (`>= 0`, not all zero).
    pub q: Vec<f64>,
    /// Input weights `R = diag(r)`, one per input (`> 0`).
    pub r: Vec<f64>,
    /// The input box.
    pub bounds: Vec<Interval>,
    pub disturbance: Disturbance,
    /// The iteration of a bilinear or quadratic model (unused by a linear one).
    pub sqp: SqpSettings,
}

/// A model the MPC predicts with: `z' = A z + B W(z, u)`, the first `d` rows of `z` the
/// state, `W` the input regressors of its class ([`ModelClass::fill`]: `u` for a linear
/// model).
#[derive(Debug, Clone)]
pub struct InputModel {
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub d: usize,
    pub class: ModelClass,
    p: usize,
}

impl InputModel {
    /// `z' = A z + B u`.
    pub fn new(a: DMatrix<f64>, b: DMatrix<f64>, d: usize) -> Result<Self> {
        Self::of_class(a, b, d, ModelClass::Linear)
    }

    /// A model of `class`: `B` holds that class's input columns
    /// ([`ModelClass::regressors`]).
    pub fn of_class(a: DMatrix<f64>, b: DMatrix<f64>, d: usize, class: ModelClass) -> Result<Self> {
        let m = a.nrows();
        let p = class.inputs(m, b.ncols());
        if !a.is_square() || b.nrows() != m || p.is_none() || d == 0 || d > m {
            return Err(crate::error::shape(
                "model with inputs",
                format!(
                    "A square, B with its rows and a {class} model's columns ({} per input), \
                     0 < d <= m",
                    class.regressors(m, 1)
                ),
                format!("A {:?}, B {:?}, d = {d}", a.shape(), b.shape()),
            ));
        }
        ensure_finite(a.as_slice(), || "A".into())?;
        ensure_finite(b.as_slice(), || "B".into())?;
        Ok(Self {
            a,
            b,
            d,
            class,
            p: p.unwrap_or(0),
        })
    }

    /// Inputs `p`.
    pub fn inputs(&self) -> usize {
        self.p
    }

    /// Observables `m`.
    pub fn dim(&self) -> usize {
        self.a.nrows()
    }

    /// One step of the model, `A z + B W(z, u)`.
    pub fn step(&self, z: &DVector<f64>, u: &[f64]) -> DVector<f64> {
        let mut w = DVector::zeros(self.b.ncols());
        self.class.fill(z.as_slice(), u, w.as_mut_slice());
        &self.a * z + &self.b * w
    }
}

/// One solved QP.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The optimal inputs over the horizon, `H x p` row-major (clipped into the box).
    pub inputs: Vec<f64>,
    /// The predicted states `C z_k`, `k = 1..H`, `H x d` row-major.
    pub predicted: Vec<f64>,
    /// Interior-point iterations, summed over the QPs.
    pub iterations: u32,
    /// QPs solved: 1 for a linear model, up to [`SqpSettings::iterations`] otherwise.
    pub qps: u32,
    /// Wall time of the step (set-up and solves), seconds.
    pub seconds: f64,
}

/// `P = 2 (Γᵀ Q̄ Γ + R̄)` of the condensed QP, dense.
pub(crate) fn hessian(gamma: &DMatrix<f64>, settings: &MpcSettings) -> Result<DMatrix<f64>> {
    let (d, p) = (settings.q.len(), settings.r.len());
    let mut qg = gamma.clone();
    for (i, mut row) in qg.row_iter_mut().enumerate() {
        row *= settings.q[i % d];
    }
    let mut hess = gamma.tr_mul(&qg) * 2.0;
    for i in 0..hess.nrows() {
        hess[(i, i)] += 2.0 * settings.r[i % p];
    }
    ensure_finite(hess.as_slice(), || "the QP's Hessian".into())?;
    Ok(hess)
}

/// The upper triangle of a symmetric matrix (symmetrised) in CSC, as Clarabel takes it.
pub(crate) fn upper_csc(hess: &DMatrix<f64>) -> CscMatrix<f64> {
    let n = hess.nrows();
    let (mut ri, mut ci, mut v) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..n {
        for i in 0..=j {
            ri.push(i);
            ci.push(j);
            v.push(0.5 * (hess[(i, j)] + hess[(j, i)]));
        }
    }
    CscMatrix::new_from_triplets(n, n, ri, ci, v)
}

/// `q = 2 Γᵀ Q̄ (free − Y_ref) − 2 R̄ U_ref`: the QP's linear term for the predictions
/// `Y = free + Γ U`; `target` is one state held over the horizon or one per step.
pub(crate) fn linear_term(
    gamma: &DMatrix<f64>,
    free: &DVector<f64>,
    target: &[f64],
    u_ref: &[f64],
    settings: &MpcSettings,
) -> Result<DVector<f64>> {
    let (d, p, n) = (settings.q.len(), u_ref.len(), target.len());
    let mut err = free.clone();
    for (i, e) in err.iter_mut().enumerate() {
        *e = (*e - target[i % n]) * settings.q[i % d];
    }
    let mut lin = gamma.tr_mul(&err) * 2.0;
    for (j, l) in lin.iter_mut().enumerate() {
        *l -= 2.0 * settings.r[j % p] * u_ref[j % p];
    }
    ensure_finite(lin.as_slice(), || "the QP's linear term".into())?;
    Ok(lin)
}

//! Model predictive control with a lifted linear model `z_{t+1} = A z_t + B u_t`.
//!
//! Each step solves the condensed QP over the horizon `H` (the states eliminated):
//!
//! ```text
//! min_U  Σ_{k=1..H} |C z_k − x_ref|²_Q + Σ_{k=0..H−1} |u_k − u_ref|²_R,     u_k ∈ U
//! z_k = A^k z_0 + Σ_{j<k} A^{k−1−j} B u_j          (C picks the d state rows of z)
//! ```
//!
//! i.e. `½ Uᵀ P U + qᵀ U` with `Y = Φ z_0 + Γ U`, `P = 2 (Γᵀ Q̄ Γ + R̄)` and
//! `q = 2 Γᵀ Q̄ (Φ z_0 − Y_ref) − 2 R̄ U_ref`. `Φ`, `Γ` and `P` depend only on the model and
//! are built once; each step only `q` changes. The QP goes to Clarabel (an interior-point
//! conic solver, pure Rust) with the box as `[I; −I] U ≤ [u_hi; −u_lo]`. The first input,
//! clipped into the box (the interior point can sit 1e-9 outside it), is applied to the
//! *true* system; the measured state is lifted again; repeat ([`closed_loop`](super::closed_loop::closed_loop)).
//!
//! **Offset-free** ([`Disturbance::Lifted`], the default): a model's one-step error near the
//! target is a bias that the loop would settle on (measured: 4.8e-2 rad on the pendulum
//! at θ = 2). The loop estimates it as the last one-step error in the lifted space,
//! `d = z(x_t) − (A z(x_{t−1}) + B u_{t−1})`, and predicts with it held,
//! `z_{k+1} = A z_k + B u_k + d`, which adds `Ψ d` (`Ψ_k = C Σ_{i<k} A^i`) to the free
//! response. At a fixed point of the loop the model with `d` reproduces the plant exactly,
//! so the loop can only rest where `C z = x_ref` (Pannocchia & Rawlings' disturbance
//! model, in the lifted coordinates).
//!
//! **Bilinear and quadratic models** ([`ModelClass`]: `z' = A z + Σ_i u_i B_i z + B u`, and
//! the `u²` terms) are controlled by sequential quadratic programming ([`crate::control::sqp`]):
//! the prediction is linearised about the current guess's trajectory, the condensed QP of
//! that linearisation solved for the inputs, a step taken along it with backtracking on the
//! nonlinear cost, and repeated a few times ([`SqpSettings`]), warm-started from the last
//! step's plan shifted by one. On a linear model the first QP is the exact one. Their
//! default prediction re-encodes the state at every step, `x_{k+1} = C f(z(x_k), u_k)`
//! ([`Prediction::Reencoded`]; a linear model can use it too): over a horizon the lifted
//! recursion's errors grow through `A`.
//!
//! The target is one state held over the horizon, or a reference of one state a step
//! ([`Controller::new`](super::controller::Controller::new)) to track.

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::problem::{hessian, linear_term, upper_csc};
pub use super::problem::{Disturbance, InputModel, MpcSettings, Plan, Prediction, SqpSettings};
use super::sqp;
use super::ModelClass;
use crate::error::{ensure_finite, Error, Result};
use crate::observables::Observables;

/// The input reference `u_ref` of the `|u − u_ref|_R` term.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InputReference {
    /// A fixed input (zero penalises the inputs themselves).
    Fixed(Vec<f64>),
    /// The input that holds the target in the model with the current disturbance
    /// estimate: least squares of `C (A z + B u + d) = x_ref` at `z = z(x_ref)`, solved
    /// every step (the steady-state target of offset-free MPC). At a fixed point of the
    /// loop the model with `d` is exact, so this is the plant's holding input and the
    /// R term leaves no offset.
    Steady,
}

impl InputReference {
    /// The reference for a step: `z_target = z(x_ref)`, `dist` the disturbance estimate.
    pub fn at(
        &self,
        model: &InputModel,
        z_target: &[f64],
        target: &[f64],
        dist: Option<&[f64]>,
    ) -> Result<Vec<f64>> {
        match self {
            Self::Fixed(u) => Ok(u.clone()),
            Self::Steady if model.class != ModelClass::Linear => {
                sqp::holding_input(model, z_target, target, dist)
            }
            Self::Steady => {
                let d = model.d;
                let z = DVector::from_column_slice(z_target);
                let mut rhs = DVector::from_column_slice(target) - model.a.rows(0, d) * &z;
                if let Some(dist) = dist {
                    rhs -= DVector::from_column_slice(&dist[..d]);
                }
                let u = model
                    .b
                    .rows(0, d)
                    .into_owned()
                    .svd(true, true)
                    .solve(&rhs, 1e-12)
                    .map_err(|e| Error::LinearAlgebra(format!("the holding input: {e}")))?;
                ensure_finite(u.as_slice(), || "the model's holding input".into())?;
                Ok(u.as_slice().to_vec())
            }
        }
    }
}

/// The horizon matrices of a linear model, built once.
#[derive(Debug, Clone)]
pub(super) struct Condensed {
    /// `Φ` (`H d x m`): `Y = Φ z_0 + Γ U (+ Ψ d)`.
    pub(super) phi: DMatrix<f64>,
    /// `Ψ` (`H d x m`), `Ψ_k = C Σ_{i<k} A^i`: the response to a held disturbance.
    pub(super) psi: DMatrix<f64>,
    /// `Γ` (`H d x H p`).
    pub(super) gamma: DMatrix<f64>,
    /// `P = 2 (Γᵀ Q̄ Γ + R̄)`, upper triangle in CSC.
    pub(super) hessian: CscMatrix<f64>,
}

impl Condensed {
    pub(super) fn new(model: &InputModel, settings: &MpcSettings) -> Result<Self> {
        let (d, m, p, h) = (model.d, model.dim(), model.inputs(), settings.horizon);
        // What the condensed problem holds at once: the prediction rows (Φ, Ψ: 2 H d m),
        // the impulse matrix and its weighted copy (Γ, Q Γ: 2 H d · H p), the dense Hessian
        // and its upper triangle as triplets ((H p)^2 · 8 B + (H p)^2 / 2 · 24 B).
        let (hf, df, mf, pf) = (h as f64, d as f64, m as f64, p as f64);
        let bytes = 8.0 * (2.0 * hf * df * mf + 2.0 * hf * df * hf * pf) + 20.0 * (hf * pf).powi(2);
        crate::util::memory::check_fits(
            || {
                format!(
                    "the condensed MPC problem of horizon {h} ({} inputs to choose)",
                    h * p
                )
            },
            bytes,
            " (a horizon of tens of steps is usual; the default is 20)",
        )?;
        // Rows C A^k (k = 1..H; C A is A's first d rows) and impulse blocks C A^k B
        // (k = 0..H-1).
        let mut cak = model.a.rows(0, d).into_owned();
        let mut phi = DMatrix::zeros(h * d, m);
        let mut psi = DMatrix::zeros(h * d, m);
        let mut sum = DMatrix::zeros(d, m);
        sum.view_mut((0, 0), (d, d)).fill_with_identity();
        let mut impulse = Vec::with_capacity(h);
        impulse.push(model.b.rows(0, d).into_owned());
        // Every Hessian entry is a sum of at most H d weighted products of two impulse
        // entries: bounded by 2 q_max H d g^2 for the largest impulse entry g so far. When
        // that bound overflows, the Hessian may, and its product (seconds to minutes at
        // long horizons) is not worth forming: refused at the step it happens.
        let q_max = settings.q.iter().fold(0.0f64, |a, q| a.max(q.abs()));
        let mut g_max = impulse[0].amax();
        for k in 1..=h {
            phi.view_mut(((k - 1) * d, 0), (d, m)).copy_from(&cak);
            psi.view_mut(((k - 1) * d, 0), (d, m)).copy_from(&sum);
            sum += &cak;
            if k < h {
                let next = &cak * &model.b;
                g_max = g_max.max(next.amax());
                let bound = 2.0 * q_max * (h * d) as f64 * g_max * g_max;
                if !bound.is_finite() || !g_max.is_finite() {
                    return Err(Error::NonFinite {
                        context: format!(
                            "the QP's Hessian of horizon {h}: the model's {k}-step response to an input, C A^{k} B, reaches {g_max:.1e}, whose square overflows; a horizon of at most {k} steps avoids it"
                        ),
                    });
                }
                impulse.push(next);
                cak = &cak * &model.a;
            }
        }
        ensure_finite(phi.as_slice(), || {
            format!("the model's {h}-step predictions (A^k overflows)")
        })?;
        let mut gamma = DMatrix::zeros(h * d, h * p);
        for k in 1..=h {
            for j in 0..k {
                gamma
                    .view_mut(((k - 1) * d, j * p), (d, p))
                    .copy_from(&impulse[k - 1 - j]);
            }
        }
        let hess = hessian(&gamma, settings)?;
        let hessian = upper_csc(&hess);
        ensure_finite(psi.as_slice(), || {
            format!("the model's {h}-step disturbance response (A^k overflows)")
        })?;
        Ok(Self {
            phi,
            psi,
            gamma,
            hessian,
        })
    }
}

/// The condensed MPC of an [`InputModel`]: one QP a step for a linear model's lifted
/// prediction, SQP otherwise.
#[derive(Debug, Clone)]
pub struct Mpc {
    pub(super) model: InputModel,
    pub(super) settings: MpcSettings,
    /// The prediction, made definite.
    pub(super) prediction: Prediction,
    /// The horizon matrices of a linear model's lifted prediction (`None`: SQP, whose `Γ`
    /// changes with the trajectory).
    pub(super) condensed: Option<Condensed>,
    /// The state rows `C A`, `C B` of a re-encoded prediction.
    pub(super) rows: Option<sqp::Rows>,
    /// The box as `[I; −I]`, CSC.
    pub(super) constraints: CscMatrix<f64>,
    pub(super) rhs: Vec<f64>,
}

impl Mpc {
    /// Builds the horizon matrices; bad settings are errors here, not at a solve.
    pub fn new(model: InputModel, settings: MpcSettings) -> Result<Self> {
        let (d, p, h) = (model.d, model.inputs(), settings.horizon);
        if h == 0 {
            return Err(Error::invalid("horizon", 0, "at least 1 step"));
        }
        if settings.q.len() != d || settings.r.len() != p || settings.bounds.len() != p {
            return Err(crate::error::shape(
                "MPC weights and bounds",
                format!("{d} state weights, {p} input weights and {p} input bounds"),
                format!(
                    "{}, {} and {}",
                    settings.q.len(),
                    settings.r.len(),
                    settings.bounds.len()
                ),
            ));
        }
        if let Some(q) = settings.q.iter().find(|q| !(q.is_finite() && **q >= 0.0)) {
            return Err(Error::invalid("q", q, "finite weights >= 0"));
        }
        if settings.q.iter().all(|&q| q == 0.0) {
            return Err(Error::invalid("q", 0.0, "at least one weight > 0"));
        }
        if let Some(r) = settings.r.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
            return Err(Error::invalid("r", r, "finite weights > 0"));
        }
        for b in &settings.bounds {
            if !(b.lo.is_finite() && b.hi.is_finite() && b.lo <= b.hi) {
                return Err(Error::Config(format!(
                    "the input box [{}, {}] is empty or not finite: the QP has no feasible \
                     input",
                    b.lo, b.hi
                )));
            }
        }
        if settings.sqp.iterations == 0 {
            return Err(Error::invalid("sqp iterations", 0, "at least 1 QP a step"));
        }
        if !(settings.sqp.tolerance.is_finite() && settings.sqp.tolerance >= 0.0) {
            return Err(Error::invalid(
                "sqp tolerance",
                settings.sqp.tolerance,
                "a finite number >= 0",
            ));
        }
        let n = h * p;
        let (mut ri, mut ci, mut v) = (Vec::new(), Vec::new(), Vec::new());
        for j in 0..n {
            ri.extend([j, n + j]);
            ci.extend([j, j]);
            v.extend([1.0, -1.0]);
        }
        let constraints = CscMatrix::new_from_triplets(2 * n, n, ri, ci, v);
        let mut rhs = vec![0.0; 2 * n];
        for j in 0..n {
            rhs[j] = settings.bounds[j % p].hi;
            rhs[n + j] = -settings.bounds[j % p].lo;
        }
        let prediction = settings.sqp.prediction.resolve(model.class);
        let condensed = match (prediction, model.class) {
            (Prediction::Lifted, ModelClass::Linear) => Some(Condensed::new(&model, &settings)?),
            _ => {
                sqp::check_fits(&model, h, prediction)?;
                None
            }
        };
        let rows = (prediction == Prediction::Reencoded).then(|| sqp::Rows::new(&model));
        Ok(Self {
            model,
            settings,
            prediction,
            condensed,
            rows,
            constraints,
            rhs,
        })
    }

    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    pub fn model(&self) -> &InputModel {
        &self.model
    }

    /// The prediction it solves with ([`Prediction::Auto`] made definite).
    pub fn prediction(&self) -> Prediction {
        self.prediction
    }

    pub(crate) fn rows(&self) -> Option<&sqp::Rows> {
        self.rows.as_ref()
    }

    /// The inputs that minimise the cost from the lifted state `z0` towards the state
    /// `target` (`d` values held over the horizon, or `H d`: one state per predicted step,
    /// a reference to track), with the input reference `u_ref`
    /// (`p` values; zero penalises the inputs themselves) and a lifted disturbance held
    /// over the horizon (`m` values; `None`: zero). `warm` (`H p` values) is where the
    /// SQP starts (default: `u_ref` held); a linear model's single QP does not use it.
    /// `lift` is the lifting `z0` came from (its first `d` values the state): the
    /// re-encoded prediction lifts every predicted state with it.
    #[allow(clippy::too_many_arguments)]
    pub fn solve(
        &self,
        z0: &[f64],
        target: &[f64],
        u_ref: &[f64],
        disturbance: Option<&[f64]>,
        warm: Option<&[f64]>,
        lift: Option<&dyn Observables>,
    ) -> Result<Plan> {
        let t0 = Instant::now();
        let (d, m, p, h) = (
            self.model.d,
            self.model.dim(),
            self.model.inputs(),
            self.settings.horizon,
        );
        if z0.len() != m || (target.len() != d && target.len() != h * d) || u_ref.len() != p {
            return Err(crate::error::shape(
                "MPC step",
                format!(
                    "{m} lifted values, a target of {d} (or {h} x {d}, one per step) and an \
                     input reference of {p}"
                ),
                format!("{}, {} and {}", z0.len(), target.len(), u_ref.len()),
            ));
        }
        ensure_finite(z0, || "the lifted state given to the MPC".into())?;
        ensure_finite(target, || "the MPC target".into())?;
        ensure_finite(u_ref, || "the MPC input reference".into())?;
        if let Some(dist) = disturbance {
            if dist.len() != m {
                return Err(crate::error::shape(
                    "disturbance",
                    format!("{m} values"),
                    format!("{}", dist.len()),
                ));
            }
            ensure_finite(dist, || "the MPC's disturbance estimate".into())?;
        }
        let Some(c) = &self.condensed else {
            if let Some(w) = warm {
                if w.len() != h * p {
                    return Err(crate::error::shape(
                        "warm start",
                        format!("{} inputs ({h} steps of {p})", h * p),
                        format!("{}", w.len()),
                    ));
                }
                ensure_finite(w, || "the MPC's warm start".into())?;
            }
            let lift = match (self.prediction, lift) {
                (Prediction::Reencoded, None) => {
                    return Err(Error::Config(
                        "the re-encoded prediction lifts each predicted state: give the MPC \
                         its lifting"
                            .into(),
                    ))
                }
                (Prediction::Reencoded, Some(l)) if l.dim() != m || l.state_dim() != d => {
                    return Err(crate::error::shape(
                        "lifting",
                        format!("{d} states to {m} observables"),
                        format!("{} states to {}", l.state_dim(), l.dim()),
                    ))
                }
                (_, l) => l,
            };
            let mut plan = sqp::solve(self, z0, target, u_ref, disturbance, warm, lift)?;
            plan.seconds = t0.elapsed().as_secs_f64();
            return Ok(plan);
        };
        let mut free = &c.phi * DVector::from_column_slice(z0);
        if let Some(dist) = disturbance {
            free += &c.psi * DVector::from_column_slice(dist);
        }
        let lin = linear_term(&c.gamma, &free, target, u_ref, &self.settings)?;
        let (inputs, iterations) = self.qp(&c.hessian, &lin)?;
        let predicted = free + &c.gamma * DVector::from_column_slice(&inputs);
        Ok(Plan {
            inputs,
            predicted: predicted.as_slice().to_vec(),
            iterations,
            qps: 1,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// The box-constrained QP `min ½ Uᵀ P U + qᵀ U`: its solution clipped into the box
    /// (the interior point can sit 1e-9 outside it), and Clarabel's iterations.
    pub(crate) fn qp(
        &self,
        hessian: &CscMatrix<f64>,
        lin: &DVector<f64>,
    ) -> Result<(Vec<f64>, u32)> {
        let p = self.model.inputs();
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .build()
            .map_err(|e| Error::Config(format!("QP solver settings: {e}")))?;
        let cones = [SupportedConeT::NonnegativeConeT(self.rhs.len())];
        let mut solver = DefaultSolver::new(
            hessian,
            lin.as_slice(),
            &self.constraints,
            &self.rhs,
            &cones,
            settings,
        );
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                return Err(Error::LinearAlgebra(
                    "the MPC's QP is infeasible: no input in the box satisfies the constraints"
                        .into(),
                ))
            }
            other => {
                // A QP that fails numerically has data far out of scale: the model's
                // predictions over the horizon grow.
                let scale = hessian
                    .nzval
                    .iter()
                    .chain(lin.iter())
                    .fold(0.0f64, |a, v| a.max(v.abs()));
                let hint = match self.prediction {
                    Prediction::Reencoded => "a shorter horizon, or a model fitted nearer the task",
                    _ => "a shorter horizon or the re-encoded prediction",
                };
                return Err(Error::LinearAlgebra(format!(
                    "the MPC's QP was not solved: {other:?} after {} iterations (its largest \
                     coefficient is {scale:.1e}; if the model's predictions grow over the \
                     horizon, try {hint})",
                    solver.solution.iterations
                )));
            }
        }
        let mut inputs = solver.solution.x.clone();
        ensure_finite(&inputs, || "the QP's solution".into())?;
        for (j, u) in inputs.iter_mut().enumerate() {
            let b = &self.settings.bounds[j % p];
            *u = u.clamp(b.lo, b.hi);
        }
        Ok((inputs, solver.solution.iterations))
    }
}

impl sqp::Problem for Mpc {
    fn model(&self) -> &InputModel {
        Mpc::model(self)
    }

    fn settings(&self) -> &MpcSettings {
        Mpc::settings(self)
    }

    fn rows(&self) -> Option<&sqp::Rows> {
        Mpc::rows(self)
    }

    fn qp(&self, hessian: &CscMatrix<f64>, lin: &DVector<f64>) -> Result<(Vec<f64>, u32)> {
        Mpc::qp(self, hessian, lin)
    }
}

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
//! *true* system; the measured state is lifted again; repeat ([`closed_loop`]).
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
//! ([`Controller::new`]) to track.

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
use crate::integrate::Integrator;
use crate::observables::Observables;
use crate::system::{Interval, System};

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
struct Condensed {
    /// `Φ` (`H d x m`): `Y = Φ z_0 + Γ U (+ Ψ d)`.
    phi: DMatrix<f64>,
    /// `Ψ` (`H d x m`), `Ψ_k = C Σ_{i<k} A^i`: the response to a held disturbance.
    psi: DMatrix<f64>,
    /// `Γ` (`H d x H p`).
    gamma: DMatrix<f64>,
    /// `P = 2 (Γᵀ Q̄ Γ + R̄)`, upper triangle in CSC.
    hessian: CscMatrix<f64>,
}

impl Condensed {
    fn new(model: &InputModel, settings: &MpcSettings) -> Result<Self> {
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
    model: InputModel,
    settings: MpcSettings,
    /// The prediction, made definite.
    prediction: Prediction,
    /// The horizon matrices of a linear model's lifted prediction (`None`: SQP, whose `Γ`
    /// changes with the trajectory).
    condensed: Option<Condensed>,
    /// The state rows `C A`, `C B` of a re-encoded prediction.
    rows: Option<sqp::Rows>,
    /// The box as `[I; −I]`, CSC.
    constraints: CscMatrix<f64>,
    rhs: Vec<f64>,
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

/// A closed-loop run: the true system driven by the MPC's first inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoop {
    pub d: usize,
    pub p: usize,
    /// `steps + 1` states, row-major.
    pub states: Vec<f64>,
    /// `steps` inputs applied, row-major.
    pub inputs: Vec<f64>,
    /// QP wall time of each step, seconds.
    pub solve_seconds: Vec<f64>,
    /// Interior-point iterations of each step (summed over its QPs).
    pub iterations: Vec<u32>,
    /// QPs of each step (SQP iterations; 1 for a linear model).
    pub qps: Vec<u32>,
    /// The model's one-step prediction error of each applied step, `|C z_1 − x_{t+1}|∞`
    /// (with the disturbance estimate it predicted with).
    pub prediction_error: Vec<f64>,
}

impl ClosedLoop {
    pub fn steps(&self) -> usize {
        self.inputs.len() / self.p
    }
    pub fn state(&self, t: usize) -> &[f64] {
        &self.states[t * self.d..(t + 1) * self.d]
    }
}

/// Runs `steps` steps of MPC on the true `sys` from `x0` towards `target` (`d` values, or a
/// reference of `d` values a step: [`Controller::new`]): lift the measured state with
/// `lift`, solve, apply the first input for `dt` to the true (nonlinear) system, repeat.
/// `on_step(t)` after each step (progress).
#[allow(clippy::too_many_arguments)]
pub fn closed_loop(
    sys: &dyn System,
    integrator: &Integrator,
    lift: &dyn Observables,
    mpc: &Mpc,
    x0: &[f64],
    target: &[f64],
    u_ref: &InputReference,
    steps: usize,
    on_step: &mut dyn FnMut(usize),
) -> Result<ClosedLoop> {
    let (d, p) = (sys.dim(), sys.input_dim());
    if p == 0 || mpc.model.inputs() != p || mpc.model.d != d || lift.state_dim() != d {
        return Err(crate::error::shape(
            "model",
            format!("{d} states and {p} inputs (the {} system's)", sys.name()),
            format!("{} states and {} inputs", mpc.model.d, mpc.model.inputs()),
        ));
    }
    if lift.dim() != mpc.model.a.nrows() {
        return Err(crate::error::shape(
            "lifting",
            format!("{} observables (A's)", mpc.model.a.nrows()),
            format!("{}", lift.dim()),
        ));
    }
    if x0.len() != d {
        return Err(crate::error::shape(
            "initial state",
            format!("{d} values"),
            format!("{}", x0.len()),
        ));
    }
    ensure_finite(x0, || "the initial state".into())?;
    // The closed loop is kept whole: per step the state, the input, the solve's time,
    // iterations and prediction error.
    crate::util::memory::check_fits(
        || format!("a closed loop of {steps} steps"),
        steps as f64 * (d + p + 4) as f64 * 8.0,
        " (control keeps the whole closed loop in memory: ask for fewer steps)",
    )?;
    let mut out = ClosedLoop {
        d,
        p,
        states: x0.to_vec(),
        inputs: Vec::with_capacity(steps * p),
        solve_seconds: Vec::with_capacity(steps),
        iterations: Vec::with_capacity(steps),
        qps: Vec::with_capacity(steps),
        prediction_error: Vec::with_capacity(steps),
    };
    let mut controller = Controller::new(mpc, lift, target, u_ref.clone())?;
    let mut x = x0.to_vec();
    for t in 0..steps {
        let plan = controller.step(mpc, lift, &x, t)?;
        let u = &plan.inputs[..p];
        // Through the integrator's driver: a system of user functions steps there.
        x = integrator.forced_flow_map(sys, &x, u)?;
        ensure_finite(&x, || {
            format!(
                "the {} state at step {} (the integration blew up)",
                sys.name(),
                t + 1
            )
        })?;
        let err = x
            .iter()
            .zip(&plan.predicted[..d])
            .fold(0.0f64, |a, (x, y)| a.max((x - y).abs()));
        out.states.extend_from_slice(&x);
        out.inputs.extend_from_slice(u);
        out.solve_seconds.push(plan.seconds);
        out.iterations.push(plan.iterations);
        out.qps.push(plan.qps);
        out.prediction_error.push(err);
        on_step(t + 1);
    }
    Ok(out)
}

/// The state of an offset-free MPC between its steps: the target, its lifted value, the
/// input reference, and the model's prediction of the state it will measure next (the
/// disturbance estimate is its error). [`closed_loop`] drives one over the true system; a
/// front-end that steps the plant itself (the Python package's `MPC.step`) drives another.
#[derive(Debug, Clone)]
pub struct Controller {
    /// The reference, `d` values a step from step 0 (one row: a fixed target; the last
    /// row is held past the end).
    target: Vec<f64>,
    /// The first row lifted.
    z_target: Vec<f64>,
    u_ref: InputReference,
    /// The model's one-step lifted prediction of the next measured state.
    expected: Option<DVector<f64>>,
    dist: Vec<f64>,
    z: Vec<f64>,
    /// The last plan's inputs shifted by one step (the last held): the next SQP's start.
    warm: Option<Vec<f64>>,
}

impl Controller {
    /// A controller of `mpc` towards `target` (`d` values), or along a reference (`d`
    /// values for each step from the current one, row `t` the state wanted at step `t`; the
    /// last row is held once passed), lifting with `lift`.
    pub fn new(
        mpc: &Mpc,
        lift: &dyn Observables,
        target: &[f64],
        u_ref: InputReference,
    ) -> Result<Self> {
        let (d, m) = (mpc.model.d, mpc.model.a.nrows());
        if target.is_empty() || target.len() % d != 0 || lift.dim() != m || lift.state_dim() != d {
            return Err(crate::error::shape(
                "controller",
                format!(
                    "a target of {d} values (or {d} a step) and a lifting of {d} states to {m}"
                ),
                format!(
                    "a target of {} values and a lifting of {} states to {}",
                    target.len(),
                    lift.state_dim(),
                    lift.dim()
                ),
            ));
        }
        ensure_finite(target, || "the target".into())?;
        let mut z_target = vec![0.0; m];
        lift.lift(&target[..d], &mut z_target);
        ensure_finite(&z_target, || "the lifted target".into())?;
        Ok(Self {
            target: target.to_vec(),
            z_target,
            u_ref,
            expected: None,
            dist: vec![0.0; m],
            z: vec![0.0; m],
            warm: None,
        })
    }

    /// The target state (or the reference, `d` values a step).
    pub fn target(&self) -> &[f64] {
        &self.target
    }

    /// The input reference.
    pub fn input_reference(&self) -> &InputReference {
        &self.u_ref
    }

    /// The plan from the measured state `x` (step `t`, for messages): lift it, update the
    /// disturbance estimate from the last prediction, solve. The caller applies the plan's
    /// first input; the next call assumes it was.
    pub fn step(&mut self, mpc: &Mpc, lift: &dyn Observables, x: &[f64], t: usize) -> Result<Plan> {
        let p = mpc.model.inputs();
        if x.len() != mpc.model.d {
            return Err(crate::error::shape(
                "measured state",
                format!("{} values", mpc.model.d),
                format!("{}", x.len()),
            ));
        }
        ensure_finite(x, || format!("the measured state at step {t}"))?;
        lift.lift(x, &mut self.z);
        ensure_finite(&self.z, || format!("the lifted state at step {t}"))?;
        if let (Disturbance::Lifted, Some(e)) = (mpc.settings.disturbance, &self.expected) {
            for ((di, zi), ei) in self.dist.iter_mut().zip(&self.z).zip(e.iter()) {
                *di = zi - ei;
            }
        }
        let used = (mpc.settings.disturbance == Disturbance::Lifted).then_some(&self.dist[..]);
        let d = mpc.model.d;
        let plan = if self.target.len() == d {
            let reference = self
                .u_ref
                .at(&mpc.model, &self.z_target, &self.target, used)?;
            mpc.solve(
                &self.z,
                &self.target,
                &reference,
                used,
                self.warm.as_deref(),
                Some(lift),
            )?
        } else {
            // Tracking: the rows t + 1 .. t + H of the reference (the last held), and the
            // input reference that holds the next one.
            let rows = self.target.len() / d;
            let row = |k: usize| {
                let r = k.min(rows - 1);
                &self.target[r * d..(r + 1) * d]
            };
            let ahead: Vec<f64> = (1..=mpc.settings.horizon)
                .flat_map(|k| row(t + k).iter().copied())
                .collect();
            let mut z_next = vec![0.0; self.z.len()];
            lift.lift(row(t + 1), &mut z_next);
            ensure_finite(&z_next, || {
                format!("the lifted reference at step {}", t + 1)
            })?;
            let reference = self.u_ref.at(&mpc.model, &z_next, row(t + 1), used)?;
            mpc.solve(
                &self.z,
                &ahead,
                &reference,
                used,
                self.warm.as_deref(),
                Some(lift),
            )?
        };
        let zv = DVector::from_column_slice(&self.z);
        self.expected = Some(mpc.model.step(&zv, &plan.inputs[..p]));
        let mut warm = plan.inputs[p..].to_vec();
        warm.extend_from_slice(&plan.inputs[plan.inputs.len() - p..]);
        self.warm = Some(warm);
        Ok(plan)
    }

    /// Forgets the last plan and disturbance estimate: the next step starts afresh.
    pub fn reset(&mut self) {
        self.expected = None;
        self.dist.fill(0.0);
        self.warm = None;
    }
}

/// One step `F(x, u)` of the true system, checked finite.
fn forced_step(
    sys: &dyn System,
    integrator: &Integrator,
    x: &[f64],
    u: &[f64],
) -> Result<Vec<f64>> {
    let y = integrator.forced_flow_map(sys, x, u)?;
    ensure_finite(&y, || {
        format!("the {} flow map at {x:?}, {u:?}", sys.name())
    })?;
    Ok(y)
}

/// The true system linearised at an equilibrium `(x_ref, u_ref)` (`F(x_ref, u_ref) =
/// x_ref`) by central differences of the flow map, as an affine model in the absolute
/// state: `x' = x_ref + A (x − x_ref) + B (u − u_ref)`, written with a constant observable,
/// `z = [x, 1]`, `A_z = [[A, c], [0, 1]]`, `B_z = [B; 0]`, `c = x_ref − A x_ref − B u_ref`.
/// The classic baseline of Koopman MPC (lift: [`AffineLift`]).
pub fn linearised(
    sys: &dyn System,
    integrator: &Integrator,
    x_ref: &[f64],
    u_ref: &[f64],
) -> Result<InputModel> {
    let (d, p) = (sys.dim(), sys.input_dim());
    if x_ref.len() != d || u_ref.len() != p || p == 0 {
        return Err(crate::error::shape(
            "linearisation point",
            format!("{d} states and {p} inputs"),
            format!("{} and {}", x_ref.len(), u_ref.len()),
        ));
    }
    let flow = |x: &[f64], u: &[f64]| forced_step(sys, integrator, x, u);
    // Central differences: truncation O(h²), rounding O(ε/h); h = 1e-5 balances them for
    // O(1) states (error ~1e-10).
    const H: f64 = 1e-5;
    let mut a = DMatrix::zeros(d, d);
    for j in 0..d {
        let (mut xp, mut xm) = (x_ref.to_vec(), x_ref.to_vec());
        xp[j] += H;
        xm[j] -= H;
        let (fp, fm) = (flow(&xp, u_ref)?, flow(&xm, u_ref)?);
        for i in 0..d {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * H);
        }
    }
    let mut b = DMatrix::zeros(d, p);
    for j in 0..p {
        let (mut up, mut um) = (u_ref.to_vec(), u_ref.to_vec());
        up[j] += H;
        um[j] -= H;
        let (fp, fm) = (flow(x_ref, &up)?, flow(x_ref, &um)?);
        for i in 0..d {
            b[(i, j)] = (fp[i] - fm[i]) / (2.0 * H);
        }
    }
    let xr = DVector::from_column_slice(x_ref);
    let c = &xr - &a * &xr - &b * DVector::from_column_slice(u_ref);
    let mut az = DMatrix::zeros(d + 1, d + 1);
    az.view_mut((0, 0), (d, d)).copy_from(&a);
    az.view_mut((0, d), (d, 1)).copy_from(&c);
    az[(d, d)] = 1.0;
    let mut bz = DMatrix::zeros(d + 1, p);
    bz.view_mut((0, 0), (d, p)).copy_from(&b);
    InputModel::new(az, bz, d)
}

/// The input that holds `x_ref` at rest, `F(x_ref, u) = x_ref`, by Gauss–Newton on the
/// flow map from several starts (least squares when no input holds it exactly); with the
/// residual `|F(x_ref, u) − x_ref|∞` it leaves.
pub fn holding_input(
    sys: &dyn System,
    integrator: &Integrator,
    x_ref: &[f64],
) -> Result<(Vec<f64>, f64)> {
    let (d, p) = (sys.dim(), sys.input_dim());
    if x_ref.len() != d || p == 0 {
        return Err(crate::error::shape(
            "target state",
            format!("{d} values ({p} inputs)"),
            format!("{}", x_ref.len()),
        ));
    }
    ensure_finite(x_ref, || "the target state".into())?;
    let residual = |u: &[f64]| -> Result<DVector<f64>> {
        let y = forced_step(sys, integrator, x_ref, u)?;
        Ok(DVector::from_iterator(
            d,
            y.iter().zip(x_ref).map(|(a, b)| a - b),
        ))
    };
    // Gauss–Newton from several starts: u = 0 and the 3^p points {lo/2, 0, hi/2}^p (at most
    // 3^4): from a start where a cable is slack the flow map is flat in that winch, and
    // Newton cannot leave it. The best end point wins.
    let bounds = sys.input_bounds();
    let levels = |b: &Interval| [0.0, 0.5 * b.lo, 0.5 * b.hi];
    let starts = 3usize.pow(p.min(4) as u32);
    let mut best: Option<(Vec<f64>, DVector<f64>)> = None;
    for s in 0..starts {
        let mut code = s;
        let u0: Vec<f64> = (0..p)
            .map(|j| {
                let level = if j < 4 { code % 3 } else { 0 };
                code /= 3;
                levels(&bounds[j])[level]
            })
            .collect();
        let (u, r) = gauss_newton(&residual, u0, d, p)?;
        if best.as_ref().is_none_or(|(_, b)| r.norm() < b.norm()) {
            best = Some((u, r));
        }
    }
    let (u, r) = best.ok_or_else(|| Error::LinearAlgebra("holding input: no start".into()))?;
    Ok((u, r.amax()))
}

/// Gauss–Newton with backtracking on `residual(u)` from `u`, forward-difference Jacobian.
fn gauss_newton(
    residual: &dyn Fn(&[f64]) -> Result<DVector<f64>>,
    mut u: Vec<f64>,
    d: usize,
    p: usize,
) -> Result<(Vec<f64>, DVector<f64>)> {
    const H: f64 = 1e-6;
    let mut r = residual(&u)?;
    for _ in 0..50 {
        let mut jac = DMatrix::zeros(d, p);
        for j in 0..p {
            let mut up = u.clone();
            up[j] += H;
            let rp = residual(&up)?;
            jac.set_column(j, &((rp - &r) / H));
        }
        let step = jac
            .svd(true, true)
            .solve(&r, 1e-12)
            .map_err(|e| Error::LinearAlgebra(format!("holding input: {e}")))?;
        // Backtracking: a full step can slacken a cable, where the flow map is flat in u.
        let mut scale = 1.0;
        let mut accepted = None;
        while scale > 1e-6 {
            let trial: Vec<f64> = u
                .iter()
                .zip(step.iter())
                .map(|(v, s)| v - scale * s)
                .collect();
            let next = residual(&trial)?;
            if next.norm() < r.norm() {
                accepted = Some((trial, next));
                break;
            }
            scale *= 0.5;
        }
        let Some((trial, next)) = accepted else { break };
        let done = r.norm() - next.norm() <= 1e-12 * r.norm();
        u = trial;
        r = next;
        if done || r.amax() < 1e-14 {
            break;
        }
    }
    Ok((u, r))
}

/// `z = [x, 1]`: the lifting of [`linearised`]'s affine model.
#[derive(Debug, Clone, Copy)]
pub struct AffineLift {
    pub d: usize,
}

impl Observables for AffineLift {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn dim(&self) -> usize {
        self.d + 1
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z[..self.d].copy_from_slice(x);
        z[self.d] = 1.0;
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "affine", "dim": self.d + 1 })
    }
}

/// Settling and tracking of a closed loop against `target` (or a reference, row `t` the
/// state wanted at step `t`) on the state coordinates `tracked` (the positions).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Tracking {
    /// First time after which every tracked coordinate stays within `tolerance` of the
    /// target to the end, for at least the last 10 % of the steps (two states at the
    /// least): a loop that only ends inside the band has not settled (`None`).
    pub settle_time: Option<f64>,
    pub tolerance: f64,
    /// `max |x_i − target_i|` over the tracked coordinates at the last step.
    pub final_error: f64,
    /// The same, the largest over the last 10 % of the steps (the steady state).
    pub steady_error: f64,
    /// Largest `|u|` applied.
    pub max_input: f64,
    /// Wall time of a step's solve (all its QPs): median and largest, milliseconds.
    pub solve_ms_median: f64,
    pub solve_ms_max: f64,
    /// QPs per step, mean and largest (1 for a linear model; the SQP's iterations).
    pub qps_mean: f64,
    pub qps_max: u32,
    /// Largest one-step prediction error of the model along the loop.
    pub max_prediction_error: f64,
}

/// [`Tracking`] of a closed loop.
pub fn tracking(
    run: &ClosedLoop,
    target: &[f64],
    tracked: &[usize],
    tolerance: f64,
    dt: f64,
) -> Tracking {
    // A reference: row t is the state wanted at step t (the last held).
    let rows = (target.len() / run.d.max(1)).max(1);
    let err = |t: usize| {
        let row = &target[t.min(rows - 1) * run.d..];
        tracked
            .iter()
            .map(|&i| (run.state(t)[i] - row[i]).abs())
            .fold(0.0f64, f64::max)
    };
    let steps = run.steps();
    let tail = (steps / 10).max(1);
    let last_out = (0..=steps).rev().find(|&t| err(t) > tolerance);
    let settle_time = match last_out {
        None => Some(0.0),
        // States t+1..=steps are inside: enough of them to call it settled.
        Some(t) if steps - t >= tail.max(2) => Some((t + 1) as f64 * dt),
        Some(_) => None,
    };
    let steady_error = (steps + 1 - tail..=steps).map(err).fold(0.0, f64::max);
    let mut ms: Vec<f64> = run.solve_seconds.iter().map(|s| s * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    Tracking {
        settle_time,
        tolerance,
        final_error: err(steps),
        steady_error,
        max_input: run.inputs.iter().fold(0.0f64, |a, u| a.max(u.abs())),
        solve_ms_median: ms.get(ms.len() / 2).copied().unwrap_or(0.0),
        solve_ms_max: ms.last().copied().unwrap_or(0.0),
        qps_mean: run.qps.iter().map(|&q| q as f64).sum::<f64>() / run.qps.len().max(1) as f64,
        qps_max: run.qps.iter().copied().max().unwrap_or(0),
        max_prediction_error: run.prediction_error.iter().fold(0.0, |a: f64, &e| a.max(e)),
    }
}

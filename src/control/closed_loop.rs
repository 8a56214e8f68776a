//! The closed loop: the MPC's first input applied to the true system step after step,
//! the measured state lifted again ([`closed_loop`]), and how it tracked its target
//! ([`tracking`]).

use serde::Serialize;

use super::controller::Controller;
use super::mpc::{InputReference, Mpc};
pub use super::problem::{Disturbance, InputModel, MpcSettings, Plan, Prediction, SqpSettings};
use crate::error::{ensure_finite, Result};
use crate::integrate::Integrator;
use crate::observables::Observables;
use crate::system::System;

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

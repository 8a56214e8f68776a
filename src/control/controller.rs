//! [`Controller`]: the state an MPC carries between steps (the target or reference, the
//! input reference, the disturbance estimate, the last plan for warm starts).

use nalgebra::DVector;

use super::mpc::{InputReference, Mpc};
pub use super::problem::{Disturbance, InputModel, MpcSettings, Plan, Prediction, SqpSettings};
use crate::error::{ensure_finite, Result};
use crate::observables::Observables;

/// The state of an offset-free MPC between its steps: the target, its lifted value, the
/// input reference, and the model's prediction of the state it will measure next (the
/// disturbance estimate is its error). [`closed_loop`](super::closed_loop::closed_loop) drives one over the true system; a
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

//! `bkde control`: model predictive control of the true system with a model with inputs
//! ([`crate::control::mpc`]), and optionally the same MPC with the true system linearised
//! at the target (the classic baseline).
//!
//! The control policy is here, in [`ControlConfig`], with its defaults:
//!
//! - weights `Q = 1` on the positions and `0.1` on the velocities ([`default_q`]: the
//!   built-in systems' states are positions then velocities, the first `⌈d/2⌉` coordinates
//!   being positions), `R = 1e-2` per input ([`DEFAULT_R`]: the pendulum sweep of
//!   docs/results/control.md), horizon 20 ([`DEFAULT_HORIZON`]);
//! - the input reference of the `|u − u_ref|_R` term ([`URef`]): the input that holds the
//!   target in the model with the current disturbance estimate, solved every step;
//! - offset-free: the last lifted one-step error held as a disturbance over the horizon;
//! - settling measured on the positions in a band of `1e-2` state units.

use nalgebra::DMatrix;
use serde::Serialize;

use super::{Env, Setup};
use crate::control::baseline::{holding_input, linearised, AffineLift};
use crate::control::closed_loop::{closed_loop, tracking, ClosedLoop, Tracking};
use crate::control::mpc::{self, Disturbance, InputReference, Mpc, MpcSettings, SqpSettings};
use crate::control::ModelClass;
use crate::error::{Error, Result};
use crate::integrate::RkMethod;
use crate::observables::dictionary::Dictionary;
use crate::observables::Observables;
use crate::system::{Interval, System, SystemOptions, SystemSpec};

/// Default prediction horizon (steps).
pub const DEFAULT_HORIZON: usize = 20;
/// Default input weight, one per input.
pub const DEFAULT_R: f64 = 1e-2;
/// Default settling band on the positions, in state units.
pub const DEFAULT_SETTLE_TOL: f64 = 1e-2;
/// Above this residual `|F(x, u) − x|` the baseline's linearisation point is reported as
/// no equilibrium.
const EQUILIBRIUM_RESIDUAL: f64 = 1e-6;

/// The default state weights: 1 on the positions (the first `⌈d/2⌉` coordinates), 0.1 on
/// the velocities.
pub fn default_q(d: usize) -> Vec<f64> {
    (0..d)
        .map(|i| if i < d.div_ceil(2) { 1.0 } else { 0.1 })
        .collect()
}

/// The coordinates settling is measured on: the positions, the first `⌈d/2⌉`.
pub fn positions(d: usize) -> Vec<usize> {
    (0..d.div_ceil(2)).collect()
}

/// The input reference of the `|u − u_ref|_R` term, as a user names it: `model`, `zero`
/// or comma-separated values.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum URef {
    /// The input that holds the target in the model with the current disturbance
    /// estimate, every step ([`InputReference::Steady`]).
    Model,
    /// Zero: the inputs themselves are penalised.
    Zero,
    /// A fixed input, one value per input.
    Values(Vec<f64>),
}

impl std::str::FromStr for URef {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "model" => Ok(Self::Model),
            "zero" => Ok(Self::Zero),
            list => list
                .split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<std::result::Result<Vec<f64>, _>>()
                .map(Self::Values)
                .map_err(|_| Error::invalid("u_ref", list, "model, zero or numbers")),
        }
    }
}

/// Weights given per coordinate or one for all.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Weights {
    /// The policy's default.
    Default,
    /// One weight for every coordinate.
    All(f64),
    /// One weight per coordinate.
    Each(Vec<f64>),
}

impl Weights {
    /// From a list a user gave: none, one for all, or one each.
    pub fn from_list(v: Option<Vec<f64>>) -> Self {
        match v {
            None => Self::Default,
            Some(v) if v.len() == 1 => Self::All(v[0]),
            Some(v) => Self::Each(v),
        }
    }

    fn resolve(&self, n: usize, default: impl FnOnce() -> Vec<f64>) -> Vec<f64> {
        match self {
            Self::Default => default(),
            Self::All(w) => vec![*w; n],
            Self::Each(v) => v.clone(),
        }
    }
}

/// What `bkde control` does.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[non_exhaustive]
pub struct ControlConfig {
    /// The true system the loop is closed on (a model's own, [`ModelInfo::system`]), its
    /// overrides, and its integrator.
    ///
    /// [`ModelInfo::system`]: crate::report::model::ModelInfo
    #[serde(skip)]
    pub system: SystemSpec,
    #[serde(skip)]
    pub system_options: SystemOptions,
    #[serde(skip)]
    pub substeps: Option<usize>,
    #[serde(skip)]
    pub integrator: RkMethod,
    /// The model the MPC predicts with.
    #[serde(skip)]
    pub model: ControlModel,
    /// Initial state and target state, or a reference to track: `d` values a step, row
    /// `t` the state wanted at step `t` (the last row held once passed).
    pub x0: Vec<f64>,
    pub target: Vec<f64>,
    /// Prediction horizon `H` (steps).
    pub horizon: usize,
    /// Closed-loop steps on the true system.
    pub steps: usize,
    /// State weights `Q` (default [`default_q`]) and input weights `R` (default
    /// [`DEFAULT_R`] each).
    pub q: Weights,
    pub r: Weights,
    pub u_ref: URef,
    pub disturbance: Disturbance,
    /// The SQP of a nonlinear prediction (a bilinear or quadratic model, or re-encoded).
    pub sqp: SqpSettings,
    /// Also run the MPC on the true system linearised at the target.
    pub baseline: bool,
    /// Settling band on the positions, state units.
    pub settle_tol: f64,
}

impl ControlConfig {
    /// The policy's defaults with `model` on `system` (the system's integrator) from `x0`
    /// to `target` over `steps` steps.
    pub fn new(
        system: impl Into<SystemSpec>,
        model: ControlModel,
        x0: Vec<f64>,
        target: Vec<f64>,
        steps: usize,
    ) -> Self {
        Self {
            system: system.into(),
            system_options: SystemOptions::default(),
            substeps: None,
            integrator: RkMethod::Rk4,
            model,
            x0,
            target,
            horizon: DEFAULT_HORIZON,
            steps,
            q: Weights::Default,
            r: Weights::Default,
            u_ref: URef::Model,
            disturbance: Disturbance::default(),
            sqp: SqpSettings::default(),
            baseline: false,
            settle_tol: DEFAULT_SETTLE_TOL,
        }
    }

    /// Steps of the reference (1: a fixed target).
    pub fn reference_steps(&self) -> usize {
        self.target.len() / self.x0.len().max(1)
    }

    /// Where the baseline linearises: the target, or the mean state of a reference.
    pub fn set_point(&self) -> Vec<f64> {
        let (d, rows) = (self.x0.len(), self.reference_steps());
        (0..d)
            .map(|i| (0..rows).map(|r| self.target[r * d + i]).sum::<f64>() / rows as f64)
            .collect()
    }

    /// Checks the values against the model (its states and inputs).
    pub fn check(&self) -> Result<()> {
        self.check_resolved().map(|_| ())
    }

    /// [`ControlConfig::check`], giving the MPC's settings and the input reference.
    fn check_resolved(&self) -> Result<(MpcSettings, InputReference)> {
        let (state_names, bounds) = (&self.model.state_names, &self.model.bounds);
        let (d, p) = (state_names.len(), bounds.len());
        if self.x0.len() != d || self.target.is_empty() || self.target.len() % d != 0 {
            return Err(Error::Shape {
                what: "x0 and target",
                expected: format!(
                    "{d} values each ({}), or a reference of {d} a step",
                    state_names.join(", ")
                ),
                found: format!("{} and {}", self.x0.len(), self.target.len()),
            });
        }
        if !(self.settle_tol.is_finite() && self.settle_tol > 0.0) {
            return Err(Error::invalid(
                "settle_tol",
                self.settle_tol,
                "a finite number > 0",
            ));
        }
        let u_ref = match &self.u_ref {
            URef::Model => InputReference::Steady,
            URef::Zero => InputReference::Fixed(vec![0.0; p]),
            URef::Values(v) if v.len() == p => InputReference::Fixed(v.clone()),
            URef::Values(v) => {
                return Err(Error::Shape {
                    what: "u_ref",
                    expected: format!("{p} values (one per input)"),
                    found: format!("{}", v.len()),
                })
            }
        };
        let settings = MpcSettings {
            horizon: self.horizon,
            q: self.q.resolve(d, || default_q(d)),
            r: self.r.resolve(p, || vec![DEFAULT_R; p]),
            bounds: bounds.to_vec(),
            disturbance: self.disturbance,
            sqp: self.sqp,
        };
        Ok((settings, u_ref))
    }
}

/// A model with inputs to control with: `z' = A z + B W(z, u)` over the lifting `obs`, `W`
/// the input regressors of its class (`u` for a linear model).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlModel {
    /// Its name in reports (`koopman (kde)`).
    pub label: String,
    pub obs: Dictionary,
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub class: ModelClass,
    pub state_names: Vec<String>,
    pub bounds: Vec<Interval>,
}

/// One closed loop and how it tracked the target.
#[derive(Debug, Clone)]
pub struct Loop {
    pub label: String,
    pub run: ClosedLoop,
    pub tracking: Tracking,
}

/// What `bkde control` produced: the Koopman loop first, then the baseline's.
pub struct ControlRun {
    pub config: ControlConfig,
    pub settings: MpcSettings,
    pub u_ref: InputReference,
    pub dt: f64,
    pub loops: Vec<Loop>,
    /// What the user should know (a baseline linearised away from an equilibrium).
    pub warnings: Vec<String>,
}

/// Runs the MPC of `config` with its model on the true system (and the linearised baseline
/// when asked), the environment's progress over each loop's steps.
pub fn run(config: &ControlConfig, env: &Env) -> Result<ControlRun> {
    let (settings, u_ref) = config.check_resolved()?;
    let setup = Setup::of(
        &config.system,
        config.system_options,
        config.substeps,
        config.integrator,
    )?;
    let (sys, integrator) = (setup.sys.as_ref(), &setup.integrator);
    let (model, progress) = (&config.model, env.progress);
    let d = model.state_names.len();
    let input_model = mpc::InputModel::of_class(model.a.clone(), model.b.clone(), d, model.class)?;
    let controller = Mpc::new(input_model, settings.clone())?;
    let dt = sys.dt();
    let tracked = positions(d);
    let run_loop = |label: String, lift: &dyn Observables, ctl: &Mpc| -> Result<Loop> {
        progress.begin(&format!("MPC ({label})"), Some(config.steps as u64));
        let run = closed_loop(
            sys,
            integrator,
            lift,
            ctl,
            &config.x0,
            &config.target,
            &u_ref,
            config.steps,
            &mut |t| progress.advance(t as u64),
        );
        progress.finish();
        let run = run?;
        let tracking = tracking(&run, &config.target, &tracked, config.settle_tol, dt);
        Ok(Loop {
            label,
            run,
            tracking,
        })
    };
    // What makes a task doubtful, said whether or not the baseline runs.
    let mut warnings = outside_warnings(sys, config, &u_ref);
    let point = config.set_point();
    let (u_hold, residual) = holding_input(sys, integrator, &point)?;
    if residual > EQUILIBRIUM_RESIDUAL {
        warnings.push(if config.reference_steps() == 1 {
            format!(
                "no input holds the target at rest exactly (|F(x, u) - x| = {residual:.2e}): the target is not an equilibrium the loop can settle on"
            )
        } else {
            format!(
                "no input holds the reference's mean state at rest exactly (|F(x, u) - x| = {residual:.2e}): the baseline is linearised away from an equilibrium"
            )
        });
    }
    let mut loops = vec![run_loop(model.label.clone(), &model.obs, &controller)?];
    if config.baseline {
        let lin = linearised(sys, integrator, &point, &u_hold)?;
        let lin_ctl = Mpc::new(lin, settings.clone())?;
        loops.push(run_loop(
            if config.reference_steps() == 1 {
                "linearised at target".to_string()
            } else {
                "linearised at the mean".to_string()
            },
            &AffineLift { d },
            &lin_ctl,
        )?);
    }
    Ok(ControlRun {
        config: config.clone(),
        settings,
        u_ref,
        dt,
        loops,
        warnings,
    })
}

/// The warnings of a task that leaves the model's boxes: an initial state or a target (the
/// first step of a reference) outside the state box, an input reference outside the input
/// box.
fn outside_warnings(
    sys: &dyn System,
    config: &ControlConfig,
    u_ref: &InputReference,
) -> Vec<String> {
    let (model, d) = (&config.model, config.model.state_names.len());
    let mut warnings = Vec::new();
    let rows: Vec<(String, &[f64])> =
        std::iter::once(("initial state".to_string(), &config.x0[..]))
            .chain(config.target.chunks_exact(d).enumerate().map(|(t, x)| {
                let what = if config.reference_steps() == 1 {
                    "target".to_string()
                } else {
                    format!("reference at step {t}")
                };
                (what, x)
            }))
            .collect();
    for (what, x) in rows {
        let outside: Vec<String> = sys
            .bounds()
            .iter()
            .zip(x.iter())
            .zip(&model.state_names)
            .filter(|((b, v), _)| !b.contains(**v))
            .map(|((b, v), n)| format!("{n} = {v} not in [{}, {}]", b.lo, b.hi))
            .collect();
        if !outside.is_empty() {
            warnings.push(format!(
                "the {what} lies outside the box the model was fitted on ({}): its predictions there are extrapolations",
                outside.join(", ")
            ));
            if what != "initial state" {
                break; // the first step of a reference that leaves the box is enough
            }
        }
    }
    if let InputReference::Fixed(u) = u_ref {
        let outside: Vec<String> = model
            .bounds
            .iter()
            .zip(u)
            .filter(|(b, v)| !b.contains(**v))
            .map(|(b, v)| format!("{v} not in [{}, {}]", b.lo, b.hi))
            .collect();
        if !outside.is_empty() {
            warnings.push(format!(
                "the input reference lies outside the input box ({}): the inputs are clipped to the box",
                outside.join(", ")
            ));
        }
    }
    warnings
}

//! `bkde fit-inputs`: a model with inputs from a saved encoder.
//!
//! 1. QMC pairs over state × input ([`super::pairs`]).
//! 2. KDE with inputs: the encoder's observables, `[A B]` by the exact solve (or, with
//!    `--solver gram`, the normal equations from `compute`'s Gram sums).
//! 3. B-KDE with inputs (optional): variable projection of the encoder on the one-step
//!    error of `A z + B u` ([`crate::encoder::varpro`], `[A* B*]` exact at every step),
//!    early-stopped on the validation pairs.
//! 4. EDMD with inputs (optional): a Gaussian RBF dictionary with the same solve.
//! 5. Open-loop evaluation of each on random input sequences from random initial states
//!    (MAE per step, both rollouts).

use std::time::Instant;

use nalgebra::DMatrix;
use serde::Serialize;

use super::{forced_trajectories, pairs, predict, random_inputs, InputPairs, Rollout};
use crate::data::random_region_states;
use crate::encoder::network::HostEncoder;
use crate::encoder::varpro::{optimize, EncoderProblem, Objective, Problem, Settings, StopReason};
use crate::error::{Error, Result};
use crate::eval::{mae, ErrorStats};
use crate::integrate::Integrator;
use crate::kde::{Diagnostics, KdeOptions};
use crate::observables::{Observables, RbfWidth};
use crate::pipeline::RbfSpec;
use crate::progress::Progress;
use crate::sampling::SampleRequest;
use crate::system::System;
use crate::trajectory::Trajectories;

/// What `bkde fit-inputs` does.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitConfig {
    pub samples: SampleRequest,
    pub halton_start: u64,
    pub kde: KdeOptions,
    /// Variable-projection steps (0: no B-KDE), with its optimiser settings.
    pub varpro: Settings,
    pub objective: Objective,
    /// RBF centres of the EDMD baseline (0: none) and their width (factor of the spacing).
    pub edmd_centres: usize,
    pub edmd_width: f64,
    /// Make every fitted pair stable (`ρ(A) ≤ rho_max`, `B` refitted) before it is
    /// evaluated and saved: what horizon predictions (MPC) want. `None`: as fitted.
    pub stabilize: Option<f64>,
    /// Validation: trajectories, steps, seed (initial states and input sequences).
    pub n_val: usize,
    pub steps: usize,
    pub seed: u64,
}

/// One fitted model with inputs and its open-loop errors.
#[derive(Debug, Clone)]
pub struct InputMethod {
    /// `kde`, `bkde` or `edmd`.
    pub key: &'static str,
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub diagnostics: Diagnostics,
    /// What the stabilisation did (`a`, `b` are then the stable pair).
    pub stable: Option<super::StablePair>,
    pub mae: Vec<(Rollout, ErrorStats)>,
}

/// The B-KDE phase's record.
#[derive(Debug, Clone, Serialize)]
pub struct VarproSummary {
    pub start_value: f64,
    pub best_value: f64,
    pub best_step: usize,
    pub steps: usize,
    pub stop: StopReason,
    /// Training objective and validation error per accepted step.
    pub values: Vec<f64>,
    pub validation: Vec<f64>,
    pub seconds: f64,
}

/// Timings of the phases, seconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FitTimings {
    pub pairs_s: f64,
    pub kde_s: f64,
    pub varpro_s: f64,
    pub edmd_s: f64,
    pub validation_s: f64,
    pub evaluate_s: f64,
}

/// Everything a fit produced.
pub struct InputRun {
    pub n_samples: usize,
    pub raw_count: u64,
    /// KDE first, then B-KDE and EDMD when run.
    pub methods: Vec<InputMethod>,
    /// The encoder of the kept model (B-KDE's when it ran, else the start's) with its `A`.
    pub encoder: HostEncoder,
    /// Which method the saved model is (`bkde` or `kde`).
    pub kept: &'static str,
    pub varpro: Option<VarproSummary>,
    pub truth: Trajectories,
    pub inputs: Vec<f64>,
    pub timings: FitTimings,
}

impl InputRun {
    /// The kept method.
    pub fn kept_method(&self) -> &InputMethod {
        self.methods
            .iter()
            .find(|m| m.key == self.kept)
            .unwrap_or(&self.methods[0])
    }
}

/// Fits the models with inputs of `sys` from the encoder `start` (its `A` is not used).
pub fn run(
    compute: &dyn crate::compute::Compute,
    sys: &dyn System,
    integrator: &Integrator,
    start: &HostEncoder,
    config: &FitConfig,
    progress: &dyn Progress,
) -> Result<InputRun> {
    let p = super::check_inputs(sys)?;
    let d = sys.dim();
    if start.state_dim() != d {
        return Err(Error::Dimension(format!(
            "an encoder of {} states for the {} system ({d})",
            start.state_dim(),
            sys.name()
        )));
    }
    if config.n_val == 0 || config.steps == 0 {
        return Err(Error::invalid(
            "validation",
            format!("{} x {}", config.n_val, config.steps),
            "at least 1 trajectory of at least 1 step",
        ));
    }
    let mut timings = FitTimings::default();
    let t = Instant::now();
    progress.begin("QMC pairs over state x input", None);
    let train = pairs(
        compute,
        sys,
        integrator,
        config.samples,
        config.halton_start,
    )?;
    progress.finish();
    timings.pairs_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    progress.begin("validation trajectories under random inputs", None);
    let x0 = random_region_states(sys, config.n_val, config.seed)?;
    let inputs = random_inputs(sys, config.n_val, config.steps, config.seed ^ 0x5eed)?;
    let truth = forced_trajectories(sys, integrator, &x0, &inputs, config.steps)?;
    progress.finish();
    timings.validation_s = t.elapsed().as_secs_f64();
    let val = trajectory_pairs(&truth, &inputs, p);

    let t = Instant::now();
    progress.begin("KDE with inputs (exact solve)", None);
    let kde_factor = super::factor_on(compute, start, &train, config.kde)?;
    let kde = crate::kde::solve(&kde_factor, config.kde)?;
    progress.finish();
    timings.kde_s = t.elapsed().as_secs_f64();
    let mut fitted: Vec<Fitted> = vec![Fitted {
        key: "kde",
        a: kde.a.clone(),
        b: kde.b.clone(),
        diagnostics: kde.diagnostics.clone(),
        factor: kde_factor,
    }];
    let mut encoder = start.clone();
    encoder.a = kde.a.clone();
    let mut kept = "kde";
    let mut varpro = None;
    if config.varpro.steps > 0 {
        let t = Instant::now();
        let problem = EncoderProblem {
            template: start,
            x: &train.x,
            fx: &train.fx,
            val_x: &val.x,
            val_fx: &val.fx,
            p,
            u: &train.u,
            val_u: &val.u,
            objective: config.objective,
            options: config.kde,
            round_f32: true,
        };
        let theta = start.params();
        let first = problem.eval(&theta)?;
        let start_value = first.value;
        progress.begin(
            "B-KDE with inputs (variable projection)",
            Some(config.varpro.steps as u64),
        );
        let out = optimize(&problem, theta, first, &config.varpro, &mut |rec, _| {
            progress.advance(rec.step as u64);
            progress.message(&format!(
                "J {:.3e}, validation {:.3e}",
                rec.value, rec.validation
            ));
        })?;
        progress.finish();
        let best = out.best;
        varpro = Some(VarproSummary {
            start_value,
            best_value: out
                .records
                .iter()
                .find(|r| r.step == out.best_step)
                .map_or(start_value, |r| r.value),
            best_step: out.best_step,
            steps: out.records.len(),
            stop: out.stop,
            values: out.records.iter().map(|r| r.value).collect(),
            validation: out.records.iter().map(|r| r.validation).collect(),
            seconds: t.elapsed().as_secs_f64(),
        });
        fitted.push(Fitted {
            key: "bkde",
            a: best.koopman.a.clone(),
            b: best.koopman.b.clone(),
            diagnostics: best.koopman.diagnostics.clone(),
            factor: best.factor.clone(),
        });
        encoder = best.host;
        kept = "bkde";
        timings.varpro_s = t.elapsed().as_secs_f64();
    }
    let mut rbf = None;
    if config.edmd_centres > 0 {
        let t = Instant::now();
        progress.begin("EDMD with inputs (RBF dictionary)", None);
        let dict = RbfSpec {
            count: config.edmd_centres,
            width: RbfWidth::Spacing(config.edmd_width),
            centres: None,
        }
        .build(sys)?;
        let factor = super::factor_on(compute, &dict, &train, config.kde)?;
        let k = crate::kde::solve(&factor, config.kde)?;
        progress.finish();
        fitted.push(Fitted {
            key: "edmd",
            a: k.a,
            b: k.b,
            diagnostics: k.diagnostics,
            factor,
        });
        rbf = Some(dict);
        timings.edmd_s = t.elapsed().as_secs_f64();
    }

    let t = Instant::now();
    progress.begin("open-loop evaluation", None);
    let mut methods = Vec::with_capacity(fitted.len());
    for f in fitted {
        let (key, diagnostics) = (f.key, f.diagnostics);
        let stable = match config.stabilize {
            Some(rho) => Some(super::stabilize_pair(&f.factor, &f.a, &f.b, rho)?),
            None => None,
        };
        let (a, b) = match &stable {
            Some(s) => (s.a.clone(), s.b.clone()),
            None => (f.a, f.b),
        };
        let obs: &dyn Observables = match key {
            "kde" => start,
            "bkde" => &encoder,
            _ => rbf.as_ref().map(|r| r as &dyn Observables).unwrap_or(start),
        };
        let mut errs = Vec::with_capacity(2);
        for rollout in Rollout::ALL {
            let pred = predict(&a, &b, obs, &x0, &inputs, config.steps, rollout)?;
            errs.push((rollout, mae(&pred, &truth)?));
        }
        methods.push(InputMethod {
            key,
            a,
            b,
            diagnostics,
            stable,
            mae: errs,
        });
    }
    progress.finish();
    timings.evaluate_s = t.elapsed().as_secs_f64();
    Ok(InputRun {
        n_samples: train.len(),
        raw_count: train.raw_count,
        methods,
        encoder,
        kept,
        varpro,
        truth,
        inputs,
        timings,
    })
}

/// A fitted pair and the factor it was solved from.
struct Fitted {
    key: &'static str,
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    diagnostics: Diagnostics,
    factor: crate::kde::Factor,
}

/// The one-step pairs `(x_t, u_t, x_{t+1})` of trajectories driven by `inputs`.
fn trajectory_pairs(truth: &Trajectories, inputs: &[f64], p: usize) -> InputPairs {
    let (d, steps) = (truth.dim(), truth.n_states() - 1);
    let mut out = InputPairs {
        d,
        p,
        x: Vec::with_capacity(truth.n_traj() * steps * d),
        u: inputs.to_vec(),
        fx: Vec::with_capacity(truth.n_traj() * steps * d),
        indices: Vec::new(),
        raw_count: 0,
    };
    for k in 0..truth.n_traj() {
        for t in 0..steps {
            out.x.extend_from_slice(truth.state(k, t));
            out.fx.extend_from_slice(truth.state(k, t + 1));
        }
    }
    out.indices = (0..(truth.n_traj() * steps) as u64).collect();
    out
}

//! The one pipeline every command runs, stage by stage:
//!
//! 1. [`Setup`]: the system and its integrator;
//! 2. data: the QMC pairs `(x_n, F(x_n))` held in memory ([`qmc_pairs`]) or streamed block
//!    by block ([`FitData::Stream`]), or pairs of trajectories;
//! 3. [`validation_truth`]: the validation trajectories, always integrated on the CPU in
//!    f64 (few states; a GPU's f32 truth would blur comparisons between devices);
//! 4. [`fit`]: observables + [`KdeOptions`] → the least-squares factor on the device →
//!    `A` on the host in f64;
//! 5. [`evaluate`]: both rollouts against the truth, MAE statistics, `ρ(A)`.
//!
//! `bkde edmd` runs 1–5 with an RBF dictionary; `bkde run` runs 1–3, trains the encoder
//! ([`crate::encoder`]), whose swap and recomputes are stage 4 on the encoder's observables,
//! and evaluates every method with 5. Writing the results is [`crate::report`]'s.

use std::time::Instant;

use nalgebra::DMatrix;
use serde::Serialize;

use crate::compute::Compute;
use crate::cpu::Cpu;
use crate::data::{random_region_states, training_pairs, Pairs};
use crate::error::{Error, Result};
use crate::eval::{mae, predict, ErrorStats, Rollout};
use crate::integrate::Integrator;
use crate::kde::{
    solve, stabilize, Factor, KdeOptions, Koopman, Stabilize, StabilizeOptions, Stabilized,
};
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::progress::Progress;
use crate::sampling::{sample, SampleRequest};
use crate::stream::qmc_factor;
use crate::system::{System, SystemKind, SystemOptions};
use crate::trajectory::Trajectories;

/// Seed of the validation initial states unless told otherwise.
pub const DEFAULT_VALIDATION_SEED: u64 = 2024;

/// Steps at which summaries report errors (those a validation set has), with its last.
pub const SUMMARY_STEPS: [usize; 5] = [1, 10, 50, 100, 1000];

/// [`SUMMARY_STEPS`] below `n_states`, and the last step if it is not among them.
pub fn summary_steps(n_states: usize) -> Vec<usize> {
    let last = n_states.saturating_sub(1);
    let mut steps: Vec<usize> = SUMMARY_STEPS
        .iter()
        .copied()
        .filter(|&s| s <= last)
        .collect();
    if last > 0 && steps.last() != Some(&last) {
        steps.push(last);
    }
    steps
}

/// The paper's training sample set of a system: pendulum, raw Halton indices 0..80000
/// (51,558 samples); cable3, 36,074 accepted samples.
pub fn paper_samples(kind: SystemKind) -> SampleRequest {
    match kind {
        SystemKind::Pendulum => SampleRequest::Raw(80_000),
        SystemKind::Cable3 => SampleRequest::Accepted(36_074),
    }
}

/// Stage 1: the system and its integrator.
pub struct Setup {
    pub sys: Box<dyn System>,
    pub integrator: Integrator,
}

impl Setup {
    /// The system `kind` with `options`, integrated with `substeps` RK4 steps per `dt`
    /// (default: the system's).
    pub fn new(kind: SystemKind, options: SystemOptions, substeps: Option<usize>) -> Result<Self> {
        let sys = kind.build(options)?;
        let integrator = match substeps {
            Some(n) => Integrator::new(n)?,
            None => Integrator::for_system(sys.as_ref()),
        };
        Ok(Self { sys, integrator })
    }

    /// The state names, owned.
    pub fn state_names(&self) -> Vec<String> {
        self.sys
            .state_names()
            .iter()
            .map(|s| s.to_string())
            .collect()
    }
}

/// Where the validation trajectories start.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Validation {
    /// `count` states drawn uniformly in the energy region with `seed`.
    Seeded { count: usize, seed: u64 },
    /// Given initial states (row-major), e.g. from a CSV file.
    States {
        #[serde(skip)]
        states: Vec<f64>,
        count: usize,
    },
}

impl Validation {
    /// Given states (row-major, `d` per state), checked.
    pub fn states(states: Vec<f64>, d: usize) -> Result<Self> {
        check_initial_states(&states, d)?;
        let count = states.len() / d;
        Ok(Self::States { states, count })
    }

    /// The initial states for `sys`.
    pub fn initial_states(&self, sys: &dyn System) -> Result<Vec<f64>> {
        match self {
            Self::Seeded { count, seed } => random_region_states(sys, *count, *seed),
            Self::States { states, .. } => {
                check_initial_states(states, sys.dim())?;
                Ok(states.clone())
            }
        }
    }
}

/// At least one state of dimension `d`.
fn check_initial_states(states: &[f64], d: usize) -> Result<()> {
    if states.is_empty() || !states.len().is_multiple_of(d) {
        return Err(Error::EmptySampleSet("no validation initial states".into()));
    }
    Ok(())
}

/// Stage 3: `steps` steps of the true dynamics from every validation initial state, on the
/// CPU in f64 whatever the device.
pub fn validation_truth(setup: &Setup, spec: &Validation, steps: usize) -> Result<Trajectories> {
    if steps == 0 {
        return Err(Error::invalid("validation steps", 0, "at least 1"));
    }
    let x0 = spec.initial_states(setup.sys.as_ref())?;
    Cpu.trajectories(setup.sys.as_ref(), &setup.integrator, &x0, steps)
}

/// Wall-clock seconds of each stage (0 for a stage a command does not run).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timings {
    pub sample_s: f64,
    pub flow_s: f64,
    pub validation_s: f64,
    /// Reductions of lifted pairs into least-squares factors (every fit).
    pub reduce_s: f64,
    /// Solves from the factors (every fit).
    pub solve_s: f64,
    pub pretrain_s: f64,
    pub pretrain_epoch_mean_s: f64,
    pub bkde_s: f64,
    pub bkde_epoch_mean_s: f64,
    /// Variable-projection B-KDE, whole (its exact solves included).
    pub varpro_s: f64,
    /// The swap and the recomputes of `A_KDE`, whole (lifting, reduction, solve, errors).
    pub kde_s: f64,
    /// The EDMD-RBF baseline of `bkde run`, whole.
    pub edmd_s: f64,
    pub evaluate_s: f64,
}

/// Stage 2 held in memory: the QMC sample set and its flow map.
#[derive(Debug, Clone)]
pub struct QmcPairs {
    /// `(x_n, F(x_n))` of the accepted samples.
    pub pairs: Pairs,
    /// Raw Halton indices drawn.
    pub raw_count: u64,
}

impl QmcPairs {
    /// The pairs as [`FitData`].
    pub fn fit_data(&self) -> FitData<'_> {
        FitData::Pairs {
            x: &self.pairs.x,
            fx: &self.pairs.fx,
        }
    }
}

/// Stage 2: the QMC sample set of `request` (Halton indices from `start`) and its flow map,
/// on `compute`.
pub fn qmc_pairs(
    compute: &dyn Compute,
    setup: &Setup,
    request: SampleRequest,
    start: u64,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<QmcPairs> {
    let t = Instant::now();
    progress.begin("QMC samples (Halton + energy filter)", request.raw_total());
    let set = sample(compute, setup.sys.as_ref(), request, start, &|k| {
        progress.advance(k)
    })?;
    progress.finish();
    timings.sample_s += t.elapsed().as_secs_f64();
    check_sample_count(set.len(), setup.sys.dim())?;
    let t = Instant::now();
    progress.begin("flow map F(x)", None);
    let pairs = training_pairs(compute, setup.sys.as_ref(), &setup.integrator, &set)?;
    progress.finish();
    timings.flow_s += t.elapsed().as_secs_f64();
    Ok(QmcPairs {
        pairs,
        raw_count: set.raw_count,
    })
}

/// Fewer than `d + 1` pairs cannot determine even a linear model of the state (it has
/// `d` coefficients per row, plus the data's offset); refuse them rather than report a
/// fit of noise. (Fewer pairs than observables is allowed, with a warning:
/// [`crate::kde::Diagnostics::warnings`].)
pub fn check_sample_count(n: usize, d: usize) -> Result<()> {
    if n < d + 1 {
        return Err(Error::EmptySampleSet(format!(
            "{n} samples in the energy region, fewer than the {} that a model of {d} state              variables needs at the very least (raise the sample count)",
            d + 1
        )));
    }
    Ok(())
}

/// The pairs a fit reduces.
#[derive(Debug, Clone, Copy)]
pub enum FitData<'a> {
    /// Pairs in memory (row-major states).
    Pairs { x: &'a [f64], fx: &'a [f64] },
    /// The QMC set of `request` from Halton index `start`, sampled, flowed and reduced one
    /// block at a time: memory flat in N.
    Stream { request: SampleRequest, start: u64 },
}

/// A fitted Koopman matrix and the factor it was solved from (which evaluates the exact
/// training error of any other `A` on the same pairs).
#[derive(Debug, Clone)]
pub struct Fit {
    pub koopman: Koopman,
    pub factor: Factor,
    /// Raw Halton indices behind a streamed fit.
    pub raw_count: Option<u64>,
}

/// Stage 4: the least-squares factor of `data` lifted by `obs` on `compute`, then `A` with
/// `opts` in f64 on the host.
pub fn fit(
    compute: &dyn Compute,
    setup: &Setup,
    obs: &dyn Observables,
    data: FitData<'_>,
    opts: KdeOptions,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<Fit> {
    let opts = opts.validated()?;
    let (factor, raw_count) = match data {
        FitData::Pairs { x, fx } => {
            let t = Instant::now();
            progress.begin("reduce the lifted pairs", None);
            let factor = crate::compute::reduce(compute, obs, opts.solver, x, fx)?;
            progress.finish();
            timings.reduce_s += t.elapsed().as_secs_f64();
            (factor, None)
        }
        FitData::Stream { request, start } => {
            progress.begin("QMC samples -> flow map -> reduction", request.raw_total());
            let (factor, stats) = qmc_factor(
                compute,
                setup.sys.as_ref(),
                &setup.integrator,
                obs,
                opts.solver,
                request,
                start,
                &|done| progress.advance(done),
            )?;
            progress.finish();
            timings.sample_s += stats.sample_s;
            timings.flow_s += stats.flow_s;
            timings.reduce_s += stats.reduce_s;
            (factor, Some(stats.raw_count))
        }
    };
    check_sample_count(factor.n_samples(), setup.sys.dim())?;
    let t = Instant::now();
    progress.begin(&format!("solve A ({})", opts.solver), None);
    let koopman = solve(&factor, opts)?;
    progress.finish();
    timings.solve_s += t.elapsed().as_secs_f64();
    Ok(Fit {
        koopman,
        factor,
        raw_count,
    })
}

/// An RBF dictionary as a command describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct RbfSpec {
    pub count: usize,
    /// Centres in state units (row-major); `None`: the first `count` Halton points of the
    /// region.
    pub centres: Option<Vec<f64>>,
    pub width: RbfWidth,
}

impl RbfSpec {
    /// The dictionary for `sys`.
    pub fn build(&self, sys: &dyn System) -> Result<RbfDictionary> {
        match &self.centres {
            Some(c) => RbfDictionary::from_states(sys, c, self.width),
            None => RbfDictionary::halton(sys, self.count, self.width),
        }
    }
}

/// A method a run evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MethodKind {
    /// The encoder and `A` at the end of pretraining.
    Pretrain,
    /// The pretrained encoder with `A_KDE` (the swap).
    Kde,
    /// The (encoder, `A_KDE`) pair B-KDE kept.
    Bkde,
    /// The RBF dictionary fitted on the same pairs.
    Edmd,
}

impl MethodKind {
    /// Name in reports and file names.
    pub fn key(self) -> &'static str {
        match self {
            Self::Pretrain => "pretrain",
            Self::Kde => "kde",
            Self::Bkde => "bkde",
            Self::Edmd => "edmd",
        }
    }
}

/// A fitted method, evaluated (stage 5).
#[derive(Debug, Clone)]
pub struct Method {
    pub kind: MethodKind,
    pub a: DMatrix<f64>,
    pub spectral_radius: f64,
    /// State-row MSE of one step on the training pairs (f64).
    pub train_state_mse: f64,
    /// MAE statistics per rollout, in [`Rollout::ALL`] order.
    pub mae: Vec<(Rollout, ErrorStats)>,
    /// Re-encoded predictions of the validation trajectories (for figures).
    pub prediction: Trajectories,
    /// The same method with `A` made stable ([`evaluate_stable`]), when asked for.
    pub stable: Option<StableMethod>,
}

/// A method's stabilised `A` ([`crate::kde::stable`]), evaluated like the method.
#[derive(Debug, Clone)]
pub struct StableMethod {
    pub report: Stabilized,
    /// MAE statistics per rollout, in [`Rollout::ALL`] order.
    pub mae: Vec<(Rollout, ErrorStats)>,
}

/// The statistics of `rollout` in a list in [`Rollout::ALL`] order.
fn rollout_stats(mae: &[(Rollout, ErrorStats)], rollout: Rollout) -> &ErrorStats {
    let i = mae
        .iter()
        .position(|(r, _)| *r == rollout)
        .unwrap_or_default();
    &mae[i].1
}

impl StableMethod {
    /// The statistics of one rollout.
    pub fn stats(&self, rollout: Rollout) -> &ErrorStats {
        rollout_stats(&self.mae, rollout)
    }
}

impl Method {
    /// The statistics of one rollout.
    pub fn stats(&self, rollout: Rollout) -> &ErrorStats {
        rollout_stats(&self.mae, rollout)
    }
}

/// Stage 5: both rollouts of `(obs, a)` from the truth's initial states, their MAE
/// against it, and `ρ(A)`.
pub fn evaluate(
    kind: MethodKind,
    obs: &dyn Observables,
    a: &DMatrix<f64>,
    train_state_mse: f64,
    truth: &Trajectories,
) -> Result<Method> {
    let x0 = truth.initial_states();
    let steps = truth.n_states() - 1;
    let prediction = predict(a, obs, &x0, steps, Rollout::Reencode)?;
    let linear = predict(a, obs, &x0, steps, Rollout::Linear)?;
    let mae = vec![
        (Rollout::Reencode, mae(&prediction, truth)?),
        (Rollout::Linear, mae(&linear, truth)?),
    ];
    Ok(Method {
        kind,
        a: a.clone(),
        spectral_radius: crate::kde::spectral_radius(a)?,
        train_state_mse,
        mae,
        prediction,
        stable: None,
    })
}

/// Stage 5b: `method`'s `A` made stable with `opts` (its least-squares problem is
/// `factor`), evaluated on the same truth; nothing when `opts` asks for none.
pub fn evaluate_stable(
    method: &mut Method,
    obs: &dyn Observables,
    factor: &Factor,
    opts: StabilizeOptions,
    truth: &Trajectories,
) -> Result<()> {
    if opts.method == Stabilize::None {
        return Ok(());
    }
    let report = stabilize(&method.a, factor, opts)?;
    let x0 = truth.initial_states();
    let steps = truth.n_states() - 1;
    let mae = Rollout::ALL
        .iter()
        .map(|&r| Ok((r, mae(&predict(&report.a, obs, &x0, steps, r)?, truth)?)))
        .collect::<Result<Vec<_>>>()?;
    method.stable = Some(StableMethod { report, mae });
    Ok(())
}

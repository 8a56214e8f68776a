//! The EDMD / KDE pipeline with a Gaussian RBF dictionary: sample, step, reduce, solve,
//! validate. With QMC pairs this *is* KDE with RBF observables (the least-squares
//! `A = Q R^+` of EDMD over Halton samples of the energy region); with trajectory pairs it
//! is classic EDMD.

use std::time::Instant;

use serde::Serialize;

use crate::compute::Compute;
use crate::data::{random_region_states, trajectory_pairs};
use crate::error::{Error, Result};
use crate::eval::{mae, predict, ErrorStats, Rollout};
use crate::integrate::Integrator;
use crate::kde::{solve, KdeOptions, Koopman};
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::progress::Progress;
use crate::sampling::{sample, SampleRequest};
use crate::stream::qmc_gram;
use crate::system::{SystemKind, SystemOptions};
use crate::trajectory::Trajectories;

/// Seed of the validation initial states unless told otherwise.
pub const DEFAULT_VALIDATION_SEED: u64 = 2024;
/// Seed of trajectory-data fitting states (different from validation's).
const FIT_SEED_OFFSET: u64 = 0x5eed;

/// Which pairs the dictionary is fitted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FitData {
    /// `(x_n, F(x_n))` over the Halton samples of the energy region (KDE with RBFs).
    Qmc,
    /// Consecutive states of seeded trajectories (classic EDMD).
    Trajectories,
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

/// A complete EDMD run description.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdmdConfig {
    pub system: SystemKind,
    pub system_options: SystemOptions,
    /// RK4 substeps per `dt` (default: the system's).
    pub substeps: Option<usize>,
    pub samples: SampleRequest,
    /// First Halton index.
    pub halton_start: u64,
    pub rbf_count: usize,
    /// RBF centres in state units (row-major); `None`: the first `rbf_count` Halton points
    /// of the region.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rbf_centres: Option<Vec<f64>>,
    #[serde(serialize_with = "ser_width")]
    pub rbf_width: RbfWidth,
    pub kde: KdeOptions,
    pub fit_data: FitData,
    pub validation: Validation,
    /// Steps per validation trajectory (default: the paper's).
    pub steps: Option<usize>,
}

fn ser_width<S: serde::Serializer>(w: &RbfWidth, s: S) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut m = s.serialize_map(Some(1))?;
    match w {
        RbfWidth::Absolute(v) => m.serialize_entry("sigma", v)?,
        RbfWidth::Spacing(f) => m.serialize_entry("spacing_factor", f)?,
    }
    m.end()
}

impl EdmdConfig {
    /// The defaults for a system: the paper's sample counts (pendulum: raw Halton indices
    /// 0..80000 = 51,558 samples; cable3: 36,074 accepted samples), 100 RBFs, QMC pairs,
    /// the paper's validation set shape.
    pub fn new(system: SystemKind) -> Self {
        let (count, _) = system.validation_shape();
        Self {
            system,
            system_options: SystemOptions::default(),
            substeps: None,
            samples: match system {
                SystemKind::Pendulum => SampleRequest::Raw(80_000),
                SystemKind::Cable3 => SampleRequest::Accepted(36_074),
            },
            halton_start: 0,
            rbf_count: 100,
            rbf_centres: None,
            rbf_width: RbfWidth::default(),
            kde: KdeOptions::default(),
            fit_data: FitData::Qmc,
            validation: Validation::Seeded {
                count,
                seed: DEFAULT_VALIDATION_SEED,
            },
            steps: None,
        }
    }
}

/// Wall-clock seconds of each phase.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timings {
    pub sample_s: f64,
    pub flow_s: f64,
    pub gram_s: f64,
    pub solve_s: f64,
    pub validate_s: f64,
}

/// What an EDMD run produced.
#[derive(Debug, Clone)]
pub struct EdmdRun {
    pub config: EdmdConfig,
    pub device: String,
    pub state_names: Vec<String>,
    pub system_params: serde_json::Value,
    pub substeps: usize,
    pub n_samples: usize,
    pub raw_count: u64,
    pub dictionary: RbfDictionary,
    pub model: Koopman,
    pub validation: Trajectories,
    /// MAE statistics per rollout, in [`Rollout::ALL`] order.
    pub mae: Vec<(Rollout, ErrorStats)>,
    pub timings: Timings,
}

/// Runs the pipeline on `compute`.
pub fn run(config: &EdmdConfig, compute: &dyn Compute, progress: &dyn Progress) -> Result<EdmdRun> {
    let sys = config.system.build(config.system_options)?;
    let integrator = match config.substeps {
        Some(n) => Integrator::new(n)?,
        None => Integrator::for_system(sys.as_ref()),
    };
    let kde = config.kde.validated()?;
    let steps = config.steps.unwrap_or(config.system.validation_shape().1);
    if steps == 0 {
        return Err(Error::invalid("steps", 0, "at least 1"));
    }
    let mut timings = Timings::default();

    let total = match config.samples {
        SampleRequest::Raw(n) => Some(n),
        SampleRequest::Accepted(_) => None,
    };
    let dictionary = match &config.rbf_centres {
        Some(c) => RbfDictionary::from_states(sys.as_ref(), c, config.rbf_width)?,
        None => RbfDictionary::halton(sys.as_ref(), config.rbf_count, config.rbf_width)?,
    };
    let (gram, raw_count) = match config.fit_data {
        FitData::Qmc => {
            // Block by block: memory stays flat in N.
            progress.begin("QMC samples -> flow map -> Gram R, Q", total);
            let g = qmc_gram(
                compute,
                sys.as_ref(),
                &integrator,
                &dictionary,
                config.samples,
                config.halton_start,
                &|done| progress.advance(done),
            )?;
            progress.finish();
            timings.sample_s = g.sample_s;
            timings.flow_s = g.flow_s;
            timings.gram_s = g.gram_s;
            (g.gram, g.raw_count)
        }
        FitData::Trajectories => {
            // As many pairs as the QMC set has points, from seeded trajectories.
            let t = Instant::now();
            progress.begin("sampling (Halton + energy filter)", total);
            let samples = sample(
                compute,
                sys.as_ref(),
                config.samples,
                config.halton_start,
                &|done| progress.advance(done),
            )?;
            progress.finish();
            timings.sample_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            progress.begin("training trajectories", None);
            let seed = match config.validation {
                Validation::Seeded { seed, .. } => seed,
                Validation::States { .. } => DEFAULT_VALIDATION_SEED,
            } ^ FIT_SEED_OFFSET;
            let n_traj = samples.len().div_ceil(steps);
            let x0 = random_region_states(sys.as_ref(), n_traj, seed)?;
            let pairs =
                trajectory_pairs(&compute.trajectories(sys.as_ref(), &integrator, &x0, steps)?);
            progress.finish();
            timings.flow_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            progress.begin("Gram matrices R, Q", None);
            let gram = compute.gram(&dictionary, &pairs.x, &pairs.fx)?;
            progress.finish();
            timings.gram_s = t.elapsed().as_secs_f64();
            (gram, samples.raw_count)
        }
    };

    let t = Instant::now();
    progress.begin("solve A = Q R^+", None);
    let model = solve(&gram, kde)?;
    progress.finish();
    timings.solve_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    progress.begin("validation rollouts", None);
    let x0 = match &config.validation {
        Validation::Seeded { count, seed } => random_region_states(sys.as_ref(), *count, *seed)?,
        Validation::States { states, .. } => {
            if states.is_empty() || states.len() % sys.dim() != 0 {
                return Err(Error::EmptySampleSet("no validation initial states".into()));
            }
            states.clone()
        }
    };
    // The truth is the reference: validation trajectories are always integrated on the
    // CPU in f64 (few states; a GPU's f32 truth would blur MAE comparisons across devices).
    let validation = crate::compute::Cpu.trajectories(sys.as_ref(), &integrator, &x0, steps)?;
    let mae = evaluate(&model, &dictionary, &validation)?;
    progress.finish();
    timings.validate_s = t.elapsed().as_secs_f64();

    Ok(EdmdRun {
        config: config.clone(),
        device: compute.name(),
        state_names: sys.state_names().iter().map(|s| s.to_string()).collect(),
        system_params: sys.params(),
        substeps: integrator.substeps(),
        n_samples: gram.n,
        raw_count,
        dictionary,
        model,
        validation,
        mae,
        timings,
    })
}

/// MAE of both rollouts of `model` against the true trajectories.
pub fn evaluate(
    model: &Koopman,
    obs: &dyn Observables,
    truth: &Trajectories,
) -> Result<Vec<(Rollout, ErrorStats)>> {
    let x0 = truth.initial_states();
    let steps = truth.n_states() - 1;
    Rollout::ALL
        .iter()
        .map(|&r| Ok((r, mae(&predict(&model.a, obs, &x0, steps, r)?, truth)?)))
        .collect()
}

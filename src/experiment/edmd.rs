//! EDMD with a Gaussian RBF dictionary (`bkde edmd`). With QMC pairs this *is* KDE with RBF
//! observables (the least-squares `A` over Halton samples of the energy region); with
//! trajectory pairs it is classic EDMD.

use std::time::Instant;

use serde::Serialize;

use super::{
    evaluate, evaluate_stable, validation_truth, Method, MethodKind, RbfSpec, Setup, Truth,
    Validation, DEFAULT_VALIDATION_SEED,
};
use crate::compute::Compute;
use crate::config::defaults;
use crate::data::{random_region_states, trajectory_pairs};
use crate::error::Result;
use crate::fit::{fit, FitData};
use crate::kde::{KdeOptions, Koopman, StabilizeOptions};
use crate::observables::{RbfDictionary, RbfWidth};
use crate::progress::Progress;
use crate::sampling::{sample, SampleRequest};
use crate::system::{SystemOptions, SystemSpec};
use crate::timings::Timings;
use crate::trajectory::Trajectories;

/// Seed of trajectory-data fitting states (different from validation's).
const FIT_SEED_OFFSET: u64 = 0x5eed;

crate::choice! {
    /// Which pairs the dictionary is fitted on.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum FitOn: "fit data" {
        /// `(x_n, F(x_n))` over the Halton samples of the energy region (KDE with RBFs).
        Qmc = "qmc",
        /// Consecutive states of seeded trajectories (classic EDMD).
        Trajectories = "trajectories",
    }
}

/// A complete EDMD run description.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdmdConfig {
    /// A built-in system's name or a system file's path.
    pub system: SystemSpec,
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
    pub fit_data: FitOn,
    pub validation: Validation,
    /// Steps per validation trajectory (default: the paper's).
    pub steps: Option<usize>,
    /// A stable variant of the fitted `A`, evaluated beside it.
    pub stabilize: StabilizeOptions,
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
    /// the exact least-squares solve, the paper's validation set shape; a system file
    /// starts from [`crate::config::FILE_DEFAULTS`].
    pub fn new(system: impl Into<SystemSpec>) -> Self {
        let system = system.into();
        let defaults = defaults(&system);
        let (count, _) = defaults.validation;
        Self {
            system,
            system_options: SystemOptions::default(),
            substeps: None,
            samples: defaults.samples,
            halton_start: 0,
            rbf_count: 100,
            rbf_centres: None,
            rbf_width: RbfWidth::default(),
            kde: KdeOptions::default(),
            fit_data: FitOn::Qmc,
            validation: Validation::Seeded {
                count,
                seed: DEFAULT_VALIDATION_SEED,
            },
            steps: None,
            stabilize: StabilizeOptions::default(),
        }
    }

    /// The dictionary this configuration describes.
    pub fn rbf(&self) -> RbfSpec {
        RbfSpec {
            count: self.rbf_count,
            centres: self.rbf_centres.clone(),
            width: self.rbf_width,
        }
    }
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
    /// The evaluated model (MAE of both rollouts, ρ(A), predictions).
    pub method: Method,
    pub timings: Timings,
}

impl EdmdRun {
    /// What the user should know about the fit (printed, and in `metrics.json`).
    pub fn warnings(&self) -> Vec<String> {
        self.model.diagnostics.warnings()
    }
}

/// Runs the experiment on `compute`.
pub fn run(config: &EdmdConfig, compute: &dyn Compute, progress: &dyn Progress) -> Result<EdmdRun> {
    let setup = Setup::new(
        config.system.clone(),
        config.system_options,
        config.substeps,
    )?;
    let sys = setup.sys.as_ref();
    let kde = config.kde.validated()?;
    let steps = config
        .steps
        .unwrap_or(defaults(&config.system).validation.1);
    let mut timings = Timings::default();
    let dictionary = config.rbf().build(sys)?;

    let t = Instant::now();
    progress.begin("validation trajectories", None);
    let validation = validation_truth(&setup, &config.validation, steps)?;
    progress.finish();
    timings.validation_s = t.elapsed().as_secs_f64();

    let trajectory_data;
    let (data, raw_count) = match config.fit_data {
        FitOn::Qmc => (
            FitData::Stream {
                request: config.samples,
                start: config.halton_start,
            },
            None,
        ),
        FitOn::Trajectories => {
            // As many pairs as the QMC set has points, from seeded trajectories.
            let t = Instant::now();
            progress.begin(
                "sampling (Halton + energy filter)",
                config.samples.raw_total(),
            );
            let samples = sample(compute, sys, config.samples, config.halton_start, &|done| {
                progress.advance(done)
            })?;
            progress.finish();
            timings.sample_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            progress.begin("training trajectories", None);
            let seed = match config.validation {
                Validation::Seeded { seed, .. } => seed,
                Validation::States { .. } => DEFAULT_VALIDATION_SEED,
            } ^ FIT_SEED_OFFSET;
            let x0 = random_region_states(sys, samples.len().div_ceil(steps), seed)?;
            trajectory_data =
                trajectory_pairs(&compute.trajectories(sys, &setup.integrator, &x0, steps)?);
            progress.finish();
            timings.flow_s = t.elapsed().as_secs_f64();
            let data = FitData::Pairs {
                x: &trajectory_data.x,
                fx: &trajectory_data.fx,
            };
            (data, Some(samples.raw_count))
        }
    };
    let fit = fit(
        compute,
        sys,
        &setup.integrator,
        &dictionary,
        data,
        kde,
        progress,
        &mut timings,
    )?;
    let raw_count = raw_count.or(fit.raw_count).unwrap_or_default();

    let t = Instant::now();
    progress.begin("validation rollouts", None);
    let model = fit.koopman;
    let mut method = evaluate(
        MethodKind::Edmd,
        &dictionary,
        &model.a,
        None,
        model.diagnostics.train.state_mse,
        Truth::autonomous(&validation),
    )?;
    evaluate_stable(
        &mut method,
        &dictionary,
        &fit.factor,
        config.stabilize.validated()?,
        &validation,
    )?;
    progress.finish();
    timings.evaluate_s = t.elapsed().as_secs_f64();

    Ok(EdmdRun {
        config: config.clone(),
        device: compute.name(),
        state_names: setup.state_names(),
        system_params: sys.params(),
        substeps: setup.integrator.substeps(),
        n_samples: fit.factor.n_samples(),
        raw_count,
        dictionary,
        model,
        validation,
        method,
        timings,
    })
}

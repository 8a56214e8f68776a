//! EDMD with a fixed dictionary, Gaussian RBFs or orthogonal polynomials (`bkde edmd`).
//! With QMC pairs this *is* KDE with those observables (the least-squares `A` over Halton
//! samples of the energy region); with trajectory pairs it is classic EDMD.

use std::time::Instant;

use serde::Serialize;

use super::replicates::{ReplicateFit, Replicates};
use super::select::{select, Holdout, SelectOptions, Selection};
use super::target::{TargetError, TargetReport};
use super::{
    evaluate, evaluate_stable, validation_truth_with, DictionarySpec, Env, Method, MethodKind,
    Setup, Truth, TruthIntegrator, Validation, VarproSummary, DEFAULT_VALIDATION_SEED,
};
use crate::backend::Compute;
use crate::config::defaults;
use crate::config::VarproConfig;
use crate::data::{random_region_states, trajectory_pairs, DataFile, DataSource};
use crate::error::{Error, Result};
use crate::fit::{fit, FitData};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::{Integrator, RkMethod};
use crate::kde::{KdeOptions, Koopman, StabilizeOptions};
use crate::observables::dictionary::Dictionary;
use crate::sampling::{sample_with, SampleRequest, Sampler};
use crate::system::{SystemOptions, SystemSpec};
use crate::util::progress::Progress;
use crate::util::timings::Timings;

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
#[non_exhaustive]
pub struct EdmdConfig {
    /// A built-in system's name or a system file's path.
    pub system: SystemSpec,
    pub system_options: SystemOptions,
    /// RK substeps per `dt` (default: the system's).
    pub substeps: Option<usize>,
    /// The Runge–Kutta method of the training pairs' flow map (RK4 by default; RK8 only on
    /// the CPU).
    pub integrator: RkMethod,
    /// How the validation truth is integrated (default: as the training pairs).
    pub truth: TruthIntegrator,
    pub samples: SampleRequest,
    /// First index of the sampler.
    pub halton_start: u64,
    /// The point set of the QMC pairs (default: the paper's Halton sequence).
    pub sampler: Sampler,
    /// Fit the model on this many randomisations of the sampler (seeds `seed, seed + 1,
    /// …`) and report the mean ± standard error of its headline numbers; 1: one fit.
    pub replicates: usize,
    /// Double every replicate's samples until their standard error is below a bound
    /// ([`super::target`]; needs at least two replicates).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_error: Option<TargetError>,
    /// The dictionary fitted (with [`EdmdConfig::select`]: replaced by the chosen one).
    pub dictionary: DictionarySpec,
    /// Choose the dictionary and cut-off on held-out QMC pairs first ([`select`]).
    pub select: Option<SelectOptions>,
    pub kde: KdeOptions,
    pub fit_data: FitOn,
    /// Training pairs from a file instead ([`crate::data::files`]; `samples`,
    /// `halton_start` and `fit_data` are then unused).
    pub data: Option<DataFile>,
    pub validation: Validation,
    /// Steps per validation trajectory (default: the paper's).
    pub steps: Option<usize>,
    /// A stable variant of the fitted `A`, evaluated beside it.
    pub stabilize: StabilizeOptions,
    /// Train the dictionary's parameters (RBF centres and width, an encoder's weights) by
    /// variable projection on held-out pairs before the fit ([`train_dictionary`]; `steps`
    /// 0: off).
    pub train: VarproConfig,
}

impl EdmdConfig {
    /// The defaults for a system: the paper's sample counts (pendulum: raw Halton indices
    /// 0..80000 = 51,558 samples; cable3: 36,074 accepted samples), 100 RBFs at 4x spacing, QMC pairs,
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
            integrator: RkMethod::Rk4,
            truth: TruthIntegrator::default(),
            samples: defaults.samples,
            halton_start: 0,
            sampler: Sampler::default(),
            replicates: 1,
            target_error: None,
            dictionary: DictionarySpec::default(),
            select: None,
            kde: KdeOptions::default(),
            fit_data: FitOn::Qmc,
            data: None,
            validation: Validation::Seeded {
                count,
                seed: DEFAULT_VALIDATION_SEED,
            },
            steps: None,
            stabilize: StabilizeOptions::default(),
            train: VarproConfig::default(),
        }
    }

    /// Checks the values that need no system: the solve's cut-off, the stable variant's
    /// bound, the dictionary training's settings, the selection's grid, and the options
    /// that exclude each other. What depends on the system (the dictionary's size on its state, a data
    /// file's columns) is checked where the system is built.
    pub fn check(&self) -> Result<()> {
        self.kde.check()?;
        self.stabilize.check()?;
        self.train.check()?;
        if let Some(select) = &self.select {
            select.check()?;
            if self.data.is_none() && self.fit_data == FitOn::Trajectories {
                return Err(select_needs_qmc());
            }
        }
        self.check_replicates()
    }

    /// Replicates need a randomised sampler's QMC pairs and a dictionary that is not
    /// trained (each replicate fits the same dictionary).
    fn check_replicates(&self) -> Result<()> {
        if self.replicates == 0 {
            return Err(Error::invalid("replicates", 0, "at least 1"));
        }
        if let Some(target) = &self.target_error {
            target.check_for(self.replicates)?;
        }
        if self.replicates == 1 {
            return Ok(());
        }
        let conflict = |given: &str, expected: &str| {
            Err(Error::Conflict {
                given: format!("{} replicates {given}", self.replicates),
                expected: expected.into(),
            })
        };
        if !self.sampler.is_randomised() {
            return conflict(
                "of the unrandomised Halton sequence (every replicate the same points)",
                "a randomised sampler (--sampler scrambled-halton, sobol or random, or --shift)",
            );
        }
        if self.data.is_some() || self.fit_data == FitOn::Trajectories {
            return conflict(
                "of pairs that do not come from the sampler (a data file or trajectories)",
                "QMC pairs (--fit-data qmc, no --pairs)",
            );
        }
        if self.train.steps > 0 {
            return conflict(
                "of a trained dictionary",
                "one fixed dictionary for every replicate (--train-steps 0)",
            );
        }
        Ok(())
    }
}

/// `--select` and `--fit-data trajectories` exclude each other.
fn select_needs_qmc() -> Error {
    Error::Conflict {
        given: "--select with --fit-data trajectories".into(),
        expected:
            "--select chooses on held-out QMC pairs (or a data file's): it needs --fit-data qmc"
                .into(),
    }
}

/// What an EDMD run produced.
#[derive(Debug, Clone)]
pub struct EdmdRun {
    pub config: EdmdConfig,
    pub device: String,
    /// The precision of the sampling, flow map and reductions (f64 on the CPU).
    pub precision: crate::backend::gpu::precision::Precision,
    pub state_names: Vec<String>,
    pub system_params: serde_json::Value,
    pub substeps: usize,
    /// The integrator of the validation truth.
    pub truth_integrator: Integrator,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from.
    pub data: DataSource,
    pub dictionary: Dictionary,
    pub model: Koopman,
    /// The least-squares factor `A` was solved from (replicate 0's with replicates).
    pub factor: crate::kde::Factor,
    pub validation: Trajectories,
    /// The evaluated model (MAE of both rollouts, ρ(A), predictions).
    pub method: Method,
    /// The selection that chose the dictionary and cut-off, when it ran.
    pub selection: Option<Selection>,
    /// The training of the dictionary's parameters, when it ran.
    pub training: Option<VarproSummary>,
    /// The replicates' statistics, when more than one ran (the run's own numbers are the
    /// first replicate's).
    pub replicates: Option<Replicates>,
    /// What `--target-error` tried and chose.
    pub target: Option<TargetReport>,
    /// The shards a merged run's factor came from ([`super::shard`]).
    pub shards: Option<super::merged::ShardReport>,
    pub timings: Timings,
}

impl EdmdRun {
    /// What the user should know about the fit (printed, and in `metrics.json`).
    pub fn warnings(&self) -> Vec<String> {
        let mut out = self.data.warnings();
        out.extend(self.model.diagnostics.warnings());
        out.extend(self.target.as_ref().and_then(TargetReport::warning));
        for (rollout, stats) in &self.method.mae {
            let first = stats
                .mean
                .iter()
                .position(|row| row.iter().any(|v| !v.is_finite()));
            if let Some(step) = first {
                let why = match rollout {
                    crate::fit::eval::Rollout::Linear => format!(
                        "spectral radius {:.4}",
                        self.model.diagnostics.spectral_radius
                    ),
                    crate::fit::eval::Rollout::Reencode => {
                        "the predicted states left the region the dictionary was fitted on"
                            .to_string()
                    }
                };
                out.push(format!(
                    "the {} rollout diverged: its errors are not finite from step {step} ({why})",
                    rollout.key()
                ));
            }
        }
        out
    }
}

impl super::target::Growing for EdmdFit {
    fn size(&self) -> (u64, usize) {
        (self.raw_count, self.n_samples)
    }
}

/// A fitted EDMD model before any validation ([`fit_model`]): what a front-end that
/// evaluates on its own data (the Python package) keeps.
#[derive(Debug, Clone)]
pub struct EdmdFit {
    /// The configuration fitted, with the dictionary and cut-off a selection chose.
    pub config: EdmdConfig,
    pub dictionary: Dictionary,
    pub model: Koopman,
    /// The least-squares factor `A` was solved from (for stable variants).
    pub factor: crate::kde::Factor,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from.
    pub data: DataSource,
    pub selection: Option<Selection>,
    /// The training of the dictionary's parameters, when it ran.
    pub training: Option<VarproSummary>,
    pub timings: Timings,
}

/// The system and integrator of `config`.
pub(crate) fn setup(config: &EdmdConfig) -> Result<Setup> {
    Setup::of(
        &config.system,
        config.system_options,
        config.substeps,
        config.integrator,
    )
}

/// Fits the model of `config` on `env` (its pairs, the selection when asked, the exact
/// fit) without validating it: the first half of [`run`]. `config.validation` and
/// `config.steps` are unused.
pub fn fit_model(config: &EdmdConfig, env: &Env) -> Result<EdmdFit> {
    fit_model_with(config, env, None)
}

/// [`fit_model`], or with `merged` (the shards' factor of `config`'s pairs,
/// [`super::shard::merged`]) solved instead of reducing the pairs.
pub fn fit_model_with(
    config: &EdmdConfig,
    env: &Env,
    merged: Option<&super::merged::Merged>,
) -> Result<EdmdFit> {
    config.check()?;
    fit_on(
        config,
        &setup(config)?,
        env.compute,
        env.progress,
        Timings::default(),
        merged,
    )
}

/// Runs the experiment on `env`: the validation truth first (a bad validation file fails
/// before the fit), then [`fit_model`]'s fit, then both rollouts against the truth.
pub fn run(config: &EdmdConfig, env: &Env) -> Result<EdmdRun> {
    run_with(config, env, None)
}

/// [`run`], or with `merged` (the shards' factor, [`super::shard::merged`]) solved instead
/// of reducing the pairs: the run a one-process `bkde edmd` would have made.
pub fn run_with(
    config: &EdmdConfig,
    env: &Env,
    merged: Option<&super::merged::Merged>,
) -> Result<EdmdRun> {
    config.check()?;
    let (compute, progress) = (env.compute, env.progress);
    let setup = setup(config)?;
    let truth_integrator = config.truth.resolve(&setup.integrator)?;
    let steps = config
        .steps
        .unwrap_or(defaults(&config.system).validation.1);
    let mut timings = Timings::default();

    let t = Instant::now();
    progress.begin("validation trajectories", None);
    let validation = validation_truth_with(&setup, &truth_integrator, &config.validation, steps)?;
    progress.finish();
    timings.validation_s = t.elapsed().as_secs_f64();

    let fitted = fit_on(config, &setup, compute, progress, timings, merged)?;
    let mut timings = fitted.timings.clone();
    // The replicates, grown to the target where there is one; the run's own numbers are
    // replicate 0's.
    let (fitted, replicates, target) = match config.replicates {
        1 => (fitted, None, None),
        _ => replicate_all(fitted, &setup, env, &validation, &mut timings)?,
    };
    let config = &fitted.config;
    let dictionary = fitted.dictionary;

    let t = Instant::now();
    progress.begin("validation rollouts", None);
    let model = fitted.model;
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
        &fitted.factor,
        config.stabilize,
        &validation,
    )?;
    progress.finish();
    timings.evaluate_s += t.elapsed().as_secs_f64();

    Ok(EdmdRun {
        config: config.clone(),
        device: compute.name(),
        precision: compute.precision(),
        state_names: setup.state_names(),
        system_params: setup.sys.params(),
        substeps: setup.integrator.substeps(),
        truth_integrator,
        n_samples: fitted.n_samples,
        raw_count: fitted.raw_count,
        data: fitted.data,
        dictionary,
        model,
        factor: fitted.factor,
        validation,
        method,
        selection: fitted.selection,
        training: fitted.training,
        replicates,
        target,
        shards: merged.map(|m| m.report.clone()),
        timings,
    })
}

/// The replicates of `first` (replicate 0): replicates `1..R` fitted with the dictionary
/// and cut-off `first` chose (a selection is not repeated), their statistics against
/// `validation`, and, with a target error, every replicate grown by doubling its samples
/// until the target is met or the limit reached ([`super::target`]). Returns replicate 0
/// as grown, the statistics and the target's report.
fn replicate_all(
    first: EdmdFit,
    setup: &Setup,
    env: &Env,
    validation: &Trajectories,
    timings: &mut Timings,
) -> Result<(EdmdFit, Option<Replicates>, Option<TargetReport>)> {
    let config = first.config.clone();
    let mut fits = vec![first];
    for r in 1..config.replicates as u64 {
        let mut c = config.clone();
        c.select = None;
        c.sampler = config.sampler.replicate(r);
        let f = fit_on(
            &c,
            setup,
            env.compute,
            env.progress,
            Timings::default(),
            None,
        )?;
        timings.add(&f.timings);
        fits.push(f);
    }
    let steps = super::summary_steps(validation.n_states());
    let mut stats = replicate_stats(&config, &fits, validation, &steps, timings)?;
    let mut report = None;
    if let Some(target) = config.target_error {
        let (grown, trail) = target.grow(
            &mut fits,
            stats,
            &mut |_, f, timings| grow(f, setup, env, timings),
            &mut |fits, timings| replicate_stats(&config, fits, validation, &steps, timings),
            timings,
        )?;
        (stats, report) = (grown, Some(trail));
    }
    Ok((fits.swap_remove(0), Some(stats), report))
}

/// The statistics of the replicates `fits`, each evaluated against `validation`.
fn replicate_stats(
    config: &EdmdConfig,
    fits: &[EdmdFit],
    validation: &Trajectories,
    steps: &[usize],
    timings: &mut Timings,
) -> Result<Replicates> {
    let t = Instant::now();
    let evaluated = fits
        .iter()
        .map(|f| {
            let method = evaluate(
                MethodKind::Edmd,
                &f.dictionary,
                &f.model.a,
                None,
                f.model.diagnostics.train.state_mse,
                Truth::autonomous(validation),
            )?;
            Ok(ReplicateFit {
                seed: f.config.sampler.seed,
                n_samples: f.n_samples,
                a: f.model.a.clone(),
                diagnostics: f.model.diagnostics.clone(),
                mae: method.mae,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    timings.evaluate_s += t.elapsed().as_secs_f64();
    Replicates::of(config.sampler, &evaluated, steps)
}

/// Doubles the samples of the streamed fit `f`: the next `raw_count` indices of its sampler,
/// reduced and appended to its factor ([`crate::kde::Factor::merge`]), and `A` solved again
/// at the cut-off of its first size (the default `max(N, m) ε` would move with N, and the
/// rank with it: the doubling is to shrink the sampling error alone).
fn grow(f: &mut EdmdFit, setup: &Setup, env: &Env, timings: &mut Timings) -> Result<()> {
    if f.config.kde.rcond.is_none() {
        f.config.kde.rcond = Some(f.model.diagnostics.rcond);
    }
    let c = &f.config;
    let raw = f.raw_count;
    env.progress.begin(
        &format!("{} more samples ({})", raw, c.sampler.label()),
        Some(raw),
    );
    let (extra, stats) = crate::sampling::stream::qmc_factor(
        env.compute,
        setup.sys.as_ref(),
        &setup.integrator,
        &f.dictionary,
        c.kde.solver,
        &c.sampler,
        SampleRequest::Raw(raw),
        c.halton_start + raw,
        &|done| env.progress.advance(done),
    )?;
    env.progress.finish();
    timings.sample_s += stats.sample_s;
    timings.flow_s += stats.flow_s;
    timings.reduce_s += stats.reduce_s;
    f.factor = f.factor.merge(&extra)?;
    let t = Instant::now();
    f.model = crate::kde::solve(&f.factor, c.kde)?;
    timings.solve_s += t.elapsed().as_secs_f64();
    f.raw_count += stats.raw_count;
    f.n_samples = f.factor.n_samples();
    f.data = DataSource::qmc(f.n_samples);
    Ok(())
}

/// The pairs in memory, their raw indices and where they came from: a file's, or those the
/// selection, the dictionary's training or trajectory data need; `None` for QMC pairs
/// without them (the fit streams those).
fn held_pairs(
    config: &EdmdConfig,
    setup: &Setup,
    compute: &dyn Compute,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<Option<(Vec<f64>, Vec<f64>, u64, DataSource)>> {
    let sys = setup.sys.as_ref();
    let steps = config
        .steps
        .unwrap_or(defaults(&config.system).validation.1);
    Ok(match (&config.data, config.fit_data) {
        (Some(file), _) => {
            let data = file.read_timed(sys.state_names(), &[], sys.bounds(), progress, timings)?;
            Some((data.pairs.x, data.pairs.fx, 0, data.source))
        }
        (None, FitOn::Qmc) => match config.select.is_some() || config.train.steps > 0 {
            false => None,
            true => {
                let (samples, fx) = qmc_pairs(config, setup, compute, progress, timings)?;
                let source = DataSource::qmc(samples.len());
                Some((samples.states, fx, samples.raw_count, source))
            }
        },
        (None, FitOn::Trajectories) => {
            if config.select.is_some() {
                return Err(select_needs_qmc());
            }
            // As many pairs as the QMC set has points, from seeded trajectories.
            let samples = qmc_samples(config, setup, compute, progress, timings)?;
            let t = Instant::now();
            progress.begin("training trajectories", None);
            let seed = config.validation.seed() ^ FIT_SEED_OFFSET;
            let x0 = random_region_states(sys, samples.len().div_ceil(steps), seed)?;
            let data =
                trajectory_pairs(&compute.trajectories(sys, &setup.integrator, &x0, steps)?);
            progress.finish();
            timings.flow_s = t.elapsed().as_secs_f64();
            let source = DataSource {
                kind: "trajectories",
                path: None,
                pairs: data.len(),
                trajectories: Some(x0.len() / sys.dim()),
                warning: None,
            };
            Some((data.x, data.fx, samples.raw_count, source))
        }
    })
}

/// [`fit_model`] on a built `setup`, adding to `timings` (with `merged`: solving its factor).
fn fit_on(
    config: &EdmdConfig,
    setup: &Setup,
    compute: &dyn Compute,
    progress: &dyn Progress,
    mut timings: Timings,
    merged: Option<&super::merged::Merged>,
) -> Result<EdmdFit> {
    if let Some(m) = merged {
        // `merged` checked it against `config` ([`super::shard::merged`]).
        timings.reduce_s += m.report.merge_s;
    }
    let sys = setup.sys.as_ref();
    let (mut dictionary_spec, mut kde) = (config.dictionary.clone(), config.kde);
    let mut selection = None;
    let held = held_pairs(config, setup, compute, progress, &mut timings)?;
    if let (Some(opts), Some((x, fx, ..))) = (&config.select, &held) {
        let s = select(compute, setup, x, fx, opts, kde.solver, progress)?;
        dictionary_spec = s.choice().dictionary.clone();
        kde.rcond = Some(s.choice().rcond_used);
        selection = Some(s);
    }
    let (data, raw_count, source) = match (&held, merged) {
        (_, Some(m)) => (
            FitData::Factor {
                factor: &m.factor,
                raw_count: m.raw_count,
            },
            None,
            None,
        ),
        (Some((x, fx, raw, source)), None) => {
            (FitData::Pairs { x, fx }, Some(*raw), Some(source.clone()))
        }
        (None, None) => (
            FitData::Stream {
                request: config.samples,
                start: config.halton_start,
                sampler: config.sampler,
            },
            None,
            None,
        ),
    };
    let mut dictionary = dictionary_spec.build(sys)?;
    let mut training = None;
    if let (true, Some((x, fx, ..))) = (config.train.steps > 0, &held) {
        let (trained, summary) =
            train_dictionary(&dictionary, x, fx, sys.dim(), config, kde, progress)?;
        timings.varpro_s += summary.seconds;
        dictionary = trained;
        training = Some(summary);
    }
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
    let data = source.unwrap_or_else(|| DataSource::qmc(fit.factor.n_samples()));
    Ok(EdmdFit {
        config: EdmdConfig {
            dictionary: dictionary_spec,
            kde,
            ..config.clone()
        },
        dictionary,
        n_samples: fit.factor.n_samples(),
        model: fit.koopman,
        factor: fit.factor,
        raw_count,
        data,
        selection,
        training,
        timings,
    })
}

/// Trains the parameters of `dictionary` (its RBFs' centres and width, an encoder's
/// weights; in a union those parts, the polynomials fixed) by variable projection ([`crate::encoder::varpro`]) on the
/// pairs `(x, fx)` split as the selection splits them: the objective on four in five, early
/// stopping on the held-out fifth, the step of lowest held-out error kept. The fit then
/// uses the trained dictionary on all the pairs.
pub fn train_dictionary(
    dictionary: &Dictionary,
    x: &[f64],
    fx: &[f64],
    d: usize,
    config: &EdmdConfig,
    kde: KdeOptions,
    progress: &dyn Progress,
) -> Result<(Dictionary, VarproSummary)> {
    use crate::encoder::varpro::EncoderProblem;
    use crate::encoder::Trainable;
    config.train.check()?;
    if dictionary.n_params() == 0 {
        return Err(Error::Unsupported {
            what: format!("training the {} dictionary", dictionary.label()),
            why: "training moves RBFs' centres and width and an encoder's weights, and it has none"
                .into(),
            instead: "a dictionary with RBFs, or one with an encoder (--encoder)".into(),
        });
    }
    let h = Holdout::split(x, fx, d, "the dictionary's training")?;
    let problem = EncoderProblem {
        template: dictionary,
        x: &h.xf,
        fx: &h.yf,
        val_x: &h.xh,
        val_fx: &h.yh,
        p: 0,
        u: &[],
        val_u: &[],
        class: crate::control::ModelClass::Linear,
        objective: config.train.objective,
        options: kde,
        round_f32: false,
    };
    let (summary, best) = super::run_varpro(
        &problem,
        dictionary.params(),
        &config.train,
        "training the dictionary (variable projection)",
        progress,
    )?;
    Ok((best.host, summary))
}

/// The QMC sample set of `config`, timed into `timings`.
fn qmc_samples(
    config: &EdmdConfig,
    setup: &Setup,
    compute: &dyn Compute,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<crate::sampling::SampleSet> {
    let t = Instant::now();
    progress.begin(
        "sampling (Halton + energy filter)",
        config.samples.raw_total(),
    );
    let samples = sample_with(
        compute,
        setup.sys.as_ref(),
        &config.sampler,
        config.samples,
        config.halton_start,
        &|done| progress.advance(done),
    )?;
    progress.finish();
    timings.sample_s += t.elapsed().as_secs_f64();
    Ok(samples)
}

/// The QMC sample set of `config` and its flow map, in memory.
fn qmc_pairs(
    config: &EdmdConfig,
    setup: &Setup,
    compute: &dyn Compute,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<(crate::sampling::SampleSet, Vec<f64>)> {
    let sys = setup.sys.as_ref();
    let samples = qmc_samples(config, setup, compute, progress, timings)?;
    crate::fit::check_sample_count(samples.len(), sys.dim())?;
    let t = Instant::now();
    progress.begin("flow map", None);
    let fx = compute.flow_map(sys, &setup.integrator, &samples.states)?;
    progress.finish();
    timings.flow_s += t.elapsed().as_secs_f64();
    Ok((samples, fx))
}

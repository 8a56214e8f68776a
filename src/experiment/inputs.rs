//! `bkde fit-inputs`: models with inputs `z' = A z + B u` from a saved model's observables
//! (an encoder, or a fixed dictionary).
//!
//! 1. QMC pairs over state × input ([`crate::control::pairs`]).
//! 2. KDE with inputs: the model's observables, `[A B]` by the exact solve (or, with the
//!    Gram solver, the normal equations from the device's Gram sums).
//! 3. B-KDE with inputs (optional, an encoder): variable projection of it on the one-step
//!    error of `A z + B u` ([`crate::encoder::varpro`], `[A* B*]` exact at every step),
//!    early-stopped on the validation pairs.
//! 4. EDMD with inputs (optional): a Gaussian RBF dictionary with the same solve.
//! 5. Each model made stable when asked (`ρ(A) ≤ ρ_max`, `B` refitted), then the open-loop
//!    evaluation of each on random input sequences from random initial states: the same
//!    [`super::evaluate`] (both rollouts of [`crate::fit::eval::ModelStepper`]) as every
//!    autonomous method.

use std::time::Instant;

use super::{
    evaluate, run_varpro, DictionarySpec, Env, Method, MethodKind, RbfSpec, Setup, Truth,
    VarproSummary, DEFAULT_VALIDATION_SEED,
};
use crate::backend::Compute;
use crate::config::{defaults, EdmdBaseline, VarproConfig};
use crate::control::{pairs, random_inputs, stabilize_pair, InputPairs, ModelClass, StablePair};
use crate::data::{random_region_states, DataFile, DataSource};
use crate::encoder::model::HostEncoder;
use crate::encoder::varpro::EncoderProblem;
use crate::error::{Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::{Integrator, RkMethod};
use crate::kde::{Diagnostics, Factor, KdeOptions, Koopman};
use crate::observables::dictionary::Dictionary;
use crate::observables::{Observables, RbfWidth, DEFAULT_WIDTH_FACTOR};
use crate::sampling::{SampleRequest, Sampler};
use crate::system::{System, SystemOptions, SystemSpec};
use crate::util::progress::Progress;
use crate::util::timings::Timings;

use super::replicates::{ReplicateFit, Replicates};
use super::target::TargetReport;

/// Seed offset of the validation input sequences (from the states' seed).
const INPUT_SEED_OFFSET: u64 = 0x5eed;

/// What `bkde fit-inputs` does.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct InputsConfig {
    /// A built-in system's name, a system file's path or a system of functions, and its
    /// overrides (the input box `u_max`, `dt`).
    pub system: SystemSpec,
    pub system_options: SystemOptions,
    /// RK substeps per `dt` (default: the system's) and the Runge–Kutta method of the
    /// training pairs and the validation truth.
    pub substeps: Option<usize>,
    pub integrator: RkMethod,
    /// The observables fitted on: a saved model's (an encoder, whose `A` is not used, or a
    /// fixed dictionary; B-KDE with inputs trains an encoder only).
    pub start: Dictionary,
    pub samples: SampleRequest,
    /// The point set over state × input (default: the Halton sequence).
    pub sampler: Sampler,
    /// Fit the KDE model on this many randomisations of the sampler (seeds `seed, seed + 1,
    /// …`) and report the mean ± standard error of its headline numbers; 1: one fit.
    pub replicates: usize,
    /// Double every replicate's samples (appended to its factor) until their standard error
    /// is below a bound, as `bkde edmd --target-error` ([`super::target`]; at least two
    /// replicates). The KDE model reported and saved is replicate 0's at the N chosen.
    pub target_error: Option<super::target::TargetError>,
    pub halton_start: u64,
    /// Training pairs `(x, u, y)` from a file instead of QMC samples over state × input
    /// ([`crate::data::files`]; `samples` and `halton_start` are then unused).
    pub data: Option<DataFile>,
    pub kde: KdeOptions,
    /// Variable-projection B-KDE with inputs (`steps = 0`: KDE only).
    pub varpro: VarproConfig,
    /// The EDMD-with-inputs baseline (`rbf = 0`: none).
    pub edmd: EdmdBaseline,
    /// Make every fitted pair stable (`ρ(A) ≤ rho_max`, `B` refitted) before it is
    /// evaluated and saved: what horizon predictions (MPC) want. `None`: as fitted.
    pub stabilize: Option<f64>,
    /// How the inputs enter the models: `z' = A z + B u`, bilinear or quadratic in `u`
    /// ([`ModelClass`]).
    pub model_class: ModelClass,
    /// Validation: trajectories, steps, seed (initial states and input sequences).
    pub n_val: usize,
    pub steps: usize,
    pub seed: u64,
}

impl InputsConfig {
    /// The defaults for `system` from the observables `start`: the paper's sample set and
    /// validation shape, the system's integrator, the exact solve, no B-KDE, an EDMD
    /// baseline of 100 RBFs at the default width.
    pub fn new(system: impl Into<SystemSpec>, start: Dictionary) -> Self {
        let system = system.into();
        let p = defaults(&system);
        Self {
            system,
            system_options: SystemOptions::default(),
            substeps: None,
            integrator: RkMethod::Rk4,
            start,
            samples: p.samples,
            sampler: Sampler::default(),
            replicates: 1,
            target_error: None,
            halton_start: 0,
            data: None,
            kde: KdeOptions::default(),
            varpro: VarproConfig::default(),
            edmd: EdmdBaseline {
                rbf: super::DEFAULT_RBF_COUNT,
                width_factor: DEFAULT_WIDTH_FACTOR,
            },
            stabilize: None,
            model_class: ModelClass::Linear,
            n_val: p.validation.0,
            steps: p.validation.1,
            seed: DEFAULT_VALIDATION_SEED,
        }
    }

    /// Checks every value, and that the observables can be trained when B-KDE is asked
    /// for; the first bad one is the error.
    pub fn check(&self) -> Result<()> {
        self.kde.check()?;
        self.varpro.check()?;
        if self.n_val == 0 || self.steps == 0 {
            return Err(Error::invalid(
                "validation",
                format!("{} x {}", self.n_val, self.steps),
                "at least 1 trajectory of at least 1 step",
            ));
        }
        if !(self.edmd.width_factor.is_finite() && self.edmd.width_factor > 0.0) {
            return Err(Error::invalid(
                "edmd width factor",
                self.edmd.width_factor,
                "a finite number > 0",
            ));
        }
        check_rho_max(self.stabilize)?;
        if self.replicates == 0 {
            return Err(Error::invalid("replicates", 0, "at least 1"));
        }
        if let Some(target) = &self.target_error {
            target.check_for(self.replicates)?;
        }
        if self.replicates > 1 && !self.sampler.is_randomised() {
            return Err(Error::Conflict {
                given: format!(
                    "{} replicates of the unrandomised Halton sequence (every replicate the same points)",
                    self.replicates
                ),
                expected: "a randomised sampler (--sampler scrambled-halton, sobol or random, or --shift)"
                    .into(),
            });
        }
        if self.replicates > 1 && self.data.is_some() {
            return Err(Error::Conflict {
                given: format!("{} replicates of pairs from a file", self.replicates),
                expected: "QMC pairs over state × input (no --pairs)".into(),
            });
        }
        if self.model_class != ModelClass::Linear {
            if self.kde.solver != crate::kde::Solver::Qr {
                return Err(Error::Unsupported {
                    what: format!(
                        "the {} class with the {} solver",
                        self.model_class, self.kde.solver
                    ),
                    why: "it is fitted by the exact QR".into(),
                    instead: "--solver qr".into(),
                });
            }
        }
        if self.varpro.steps > 0 && !matches!(self.start, Dictionary::Encoder(_)) {
            return Err(Error::Unsupported {
                what: format!("B-KDE with inputs (varpro steps {})", self.varpro.steps),
                why: format!(
                    "it trains an encoder, and this model's observables are a fixed dictionary ({})",
                    self.start.label()
                ),
                instead: "0 varpro steps".into(),
            });
        }
        Ok(())
    }
}

/// A replicate's streamed fit: its factor, the raw indices behind it, the cut-off of its
/// first size (kept as it grows, as `bkde edmd --target-error` does), and its numbers.
struct Grown {
    factor: Factor,
    raw: u64,
    rcond: f64,
    fit: ReplicateFit,
}

impl super::target::Growing for Grown {
    fn size(&self) -> (u64, usize) {
        (self.raw, self.factor.n_samples())
    }
}

/// What fits a replicate of the KDE model with inputs: its pairs reduced, solved and
/// evaluated as the run's KDE model is.
struct ReplicateFitter<'a> {
    config: &'a InputsConfig,
    source: PairSource<'a>,
    setup: &'a Setup,
    env: &'a Env<'a>,
    truth: Truth<'a>,
}

impl ReplicateFitter<'_> {
    /// The factor of the pairs of `samples` of `sampler` from index `at`, and the raw
    /// indices drawn.
    fn reduce(
        &self,
        sampler: Sampler,
        samples: SampleRequest,
        at: u64,
        timings: &mut Timings,
    ) -> Result<(Factor, u64)> {
        let (sys, integrator) = (self.setup.sys.as_ref(), &self.setup.integrator);
        let source = PairSource {
            sampler,
            samples,
            halton_start: at,
            ..self.source
        };
        let env = self.env;
        let (pairs, _) =
            training_pairs(env.compute, sys, integrator, source, env.progress, timings)?;
        let t = Instant::now();
        let f = factor(env.compute, &self.config.start, &pairs, self.config)?;
        timings.kde_s += t.elapsed().as_secs_f64();
        Ok((f, pairs.raw_count))
    }

    /// `f` solved (at `rcond`, else the configuration's) and evaluated.
    fn solve(&self, f: Factor, rcond: Option<f64>, timings: &mut Timings) -> Result<InputMethod> {
        let c = self.config;
        let t = Instant::now();
        let opts = KdeOptions {
            rcond: rcond.or(c.kde.rcond),
            ..c.kde
        };
        let koopman = crate::kde::solve(&f, opts)?;
        timings.kde_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let fitted = Fitted {
            kind: MethodKind::Kde,
            obs: Box::new(c.start.clone()),
            koopman,
            factor: f,
        };
        let m = evaluate_fitted(fitted, c, self.truth)?;
        timings.evaluate_s += t.elapsed().as_secs_f64();
        Ok(m)
    }
}

/// A replicate's numbers from its evaluated method.
fn replicate_fit(seed: u64, n_samples: usize, m: &InputMethod) -> ReplicateFit {
    ReplicateFit {
        seed,
        n_samples,
        a: m.method.a.clone(),
        diagnostics: m.diagnostics.clone(),
        mae: m.method.mae.clone(),
    }
}

/// The KDE model's replicates (none with `replicates = 1`): `kde` (replicate 0, its factor
/// and raw indices `first`) and its fits on the sampler's replicates `1..R`, each evaluated
/// against the fitter's truth; with a target error every replicate grown by doubling its
/// raw indices ([`super::target::TargetError::grow`]). Returns the statistics, the
/// target's report and, when it grew, replicate 0's method with its samples and raw
/// indices.
fn kde_replicates(
    kde: &InputMethod,
    first: (Factor, u64),
    fitter: &ReplicateFitter<'_>,
    timings: &mut Timings,
) -> Result<(
    Option<Replicates>,
    Option<TargetReport>,
    Option<(InputMethod, usize, u64)>,
)> {
    let config = fitter.config;
    if config.replicates <= 1 {
        return Ok((None, None, None));
    }
    let steps = super::summary_steps(fitter.truth.trajectories.n_states());
    let (factor0, raw0) = first;
    let mut reps = vec![Grown {
        fit: replicate_fit(config.sampler.seed, factor0.n_samples(), kde),
        factor: factor0,
        raw: raw0,
        rcond: kde.diagnostics.rcond,
    }];
    for r in 1..config.replicates as u64 {
        let sampler = config.sampler.replicate(r);
        let (f, raw) = fitter.reduce(sampler, config.samples, config.halton_start, timings)?;
        let m = fitter.solve(f.clone(), None, timings)?;
        reps.push(Grown {
            fit: replicate_fit(sampler.seed, f.n_samples(), &m),
            factor: f,
            raw,
            rcond: m.diagnostics.rcond,
        });
    }
    let of = |reps: &[Grown]| {
        let fits: Vec<ReplicateFit> = reps.iter().map(|g| g.fit.clone()).collect();
        Replicates::of(config.sampler, &fits, &steps)
    };
    let stats = of(&reps)?;
    let Some(target) = config.target_error else {
        return Ok((Some(stats), None, None));
    };
    let mut zero = None;
    let (stats, report) = target.grow(
        &mut reps,
        stats,
        &mut |r, g, timings| {
            let sampler = config.sampler.replicate(r as u64);
            let at = config.halton_start + g.raw;
            let (extra, raw) = fitter.reduce(sampler, SampleRequest::Raw(g.raw), at, timings)?;
            g.factor = g.factor.merge(&extra)?;
            g.raw += raw;
            let m = fitter.solve(g.factor.clone(), Some(g.rcond), timings)?;
            g.fit = replicate_fit(sampler.seed, g.factor.n_samples(), &m);
            if r == 0 {
                zero = Some((m, g.factor.n_samples(), g.raw));
            }
            Ok(())
        },
        &mut |reps, _| of(reps),
        timings,
    )?;
    Ok((Some(stats), Some(report), zero))
}

/// The largest eigenvalue modulus a stable pair is asked for, when one is: finite, > 0.
fn check_rho_max(rho: Option<f64>) -> Result<()> {
    match rho {
        Some(rho) if !(rho.is_finite() && rho > 0.0) => {
            Err(Error::invalid("rho_max", rho, "a finite number > 0"))
        }
        _ => Ok(()),
    }
}

/// One fitted model with inputs: the method (its `A`, `B` and open-loop errors), how it was
/// solved, and what the stabilisation did (`A`, `B` are then the stable pair).
#[derive(Debug, Clone)]
pub struct InputMethod {
    pub method: Method,
    pub diagnostics: Diagnostics,
    pub stable: Option<StablePair>,
}

impl InputMethod {
    /// Which method it is.
    pub fn kind(&self) -> MethodKind {
        self.method.kind
    }

    /// `B`.
    pub fn b(&self) -> &nalgebra::DMatrix<f64> {
        match &self.method.b {
            Some(b) => b,
            None => unreachable!("a model with inputs has B"),
        }
    }
}

/// Everything a fit produced.
pub struct InputRun {
    pub config: InputsConfig,
    pub system: SystemSpec,
    pub system_params: serde_json::Value,
    pub state_names: Vec<String>,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from.
    pub data: DataSource,
    /// The integrator of the pairs and the validation truth.
    pub integrator: Integrator,
    /// KDE first, then B-KDE and EDMD when run.
    pub methods: Vec<InputMethod>,
    /// The observables of the kept model: B-KDE's encoder when it ran, else the start's
    /// (an encoder or a dictionary).
    pub observables: Dictionary,
    /// Which method the saved model is (B-KDE's when it ran, else KDE's).
    pub kept: MethodKind,
    pub varpro: Option<VarproSummary>,
    pub truth: Trajectories,
    pub inputs: Vec<f64>,
    /// The KDE model's replicates, when more than one ran (the run's own KDE model is
    /// replicate 0).
    pub replicates: Option<Replicates>,
    /// What `--target-error` tried and chose.
    pub target: Option<super::target::TargetReport>,
    pub timings: Timings,
}

impl InputRun {
    /// What the user should know about the fits (each method's solve, said once).
    pub fn warnings(&self) -> Vec<String> {
        let mut w: Vec<String> = self.data.warnings();
        for m in &self.methods {
            for line in m.diagnostics.warnings() {
                let line = format!("{}: {line}", m.kind());
                if !w.contains(&line) {
                    w.push(line);
                }
            }
        }
        w
    }

    /// The kept method.
    pub fn kept_method(&self) -> &InputMethod {
        match self.methods.iter().find(|m| m.kind() == self.kept) {
            Some(m) => m,
            None => unreachable!("the kept method is fitted"),
        }
    }
}

/// A fitted pair, the observables it lifts with and the factor it was solved from.
struct Fitted<'o> {
    kind: MethodKind,
    obs: Box<dyn Observables + 'o>,
    koopman: Koopman,
    factor: Factor,
}

/// Fits the models with inputs of `config`'s system on its observables `config.start`.
pub fn run(config: &InputsConfig, env: &Env) -> Result<InputRun> {
    config.check()?;
    let setup = Setup::of(
        &config.system,
        config.system_options,
        config.substeps,
        config.integrator,
    )?;
    let (sys, integrator, start) = (setup.sys.as_ref(), &setup.integrator, &config.start);
    let (compute, progress) = (env.compute, env.progress);
    let p = crate::control::check_inputs(sys)?;
    let d = sys.dim();
    if start.state_dim() != d {
        return Err(Error::Shape {
            what: "observables",
            expected: format!("{d} states (the {} system)", sys.name()),
            found: format!("{} states", start.state_dim()),
        });
    }
    let start_encoder = match start {
        Dictionary::Encoder(e) => Some(e),
        _ => None,
    };
    let mut timings = Timings::default();
    let source = PairSource {
        samples: config.samples,
        halton_start: config.halton_start,
        sampler: config.sampler,
        data: config.data.as_ref(),
    };
    let (train, data) = training_pairs(compute, sys, integrator, source, progress, &mut timings)?;

    let (truth, inputs) = validation(sys, integrator, config, progress, &mut timings)?;
    let val = InputPairs::from_trajectories(&truth, &inputs, p)?;

    let t = Instant::now();
    progress.begin("KDE with inputs (exact solve)", None);
    let kde_factor = factor(compute, start, &train, config)?;
    let kde = crate::kde::solve(&kde_factor, config.kde)?;
    let first = (kde_factor.clone(), train.raw_count);
    progress.finish();
    timings.kde_s = t.elapsed().as_secs_f64();
    let mut observables = start.clone();
    let mut fitted = vec![Fitted {
        kind: MethodKind::Kde,
        obs: Box::new(start.clone()),
        koopman: kde,
        factor: kde_factor,
    }];
    let mut kept = MethodKind::Kde;
    let mut varpro = None;
    if let Some(start) = start_encoder.filter(|_| config.varpro.steps > 0) {
        let (summary, point) = bootstrap(start, &train, &val, config, progress)?;
        timings.varpro_s = summary.seconds;
        varpro = Some(summary);
        observables = Dictionary::Encoder(point.host.clone());
        fitted.push(Fitted {
            kind: MethodKind::Bkde,
            obs: Box::new(point.host),
            koopman: point.koopman,
            factor: point.factor,
        });
        kept = MethodKind::Bkde;
    }
    if config.edmd.rbf > 0 {
        let t = Instant::now();
        fitted.push(edmd_baseline(compute, sys, &train, config, progress)?);
        timings.edmd_s = t.elapsed().as_secs_f64();
    }

    let t = Instant::now();
    progress.begin("open-loop evaluation", None);
    let truth_with_inputs = Truth {
        trajectories: &truth,
        inputs: Some(&inputs),
    };
    let mut methods = fitted
        .into_iter()
        .map(|f| evaluate_fitted(f, config, truth_with_inputs))
        .collect::<Result<Vec<_>>>()?;
    progress.finish();
    timings.evaluate_s = t.elapsed().as_secs_f64();
    let fitter = ReplicateFitter {
        config,
        source,
        setup: &setup,
        env,
        truth: truth_with_inputs,
    };
    let (replicates, target, grown) = kde_replicates(&methods[0], first, &fitter, &mut timings)?;
    // With a target error, the KDE model is replicate 0's at the N chosen.
    let (n_samples, raw_count) = match grown {
        Some((method, n, raw)) => {
            methods[0] = method;
            (n, raw)
        }
        None => (train.len(), train.raw_count),
    };
    Ok(InputRun {
        config: config.clone(),
        system: config.system.clone(),
        system_params: sys.params(),
        state_names: sys.state_names().iter().map(|s| s.to_string()).collect(),
        n_samples,
        raw_count,
        data,
        integrator: *integrator,
        methods,
        observables,
        kept,
        varpro,
        truth,
        inputs,
        replicates,
        target,
        timings,
    })
}

/// Where the training pairs `(x, u, y)` of a fit with inputs come from: QMC samples over
/// state × input (`samples` from `halton_start`), or the file or arrays `data`.
#[derive(Debug, Clone, Copy)]
pub struct PairSource<'a> {
    pub samples: SampleRequest,
    pub halton_start: u64,
    pub sampler: Sampler,
    pub data: Option<&'a DataFile>,
}

/// The training pairs of `source` for `sys` (checked: enough of them for the state and
/// input dimensions) and where they came from.
pub fn training_pairs(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    source: PairSource<'_>,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<(InputPairs, DataSource)> {
    let p = crate::control::check_inputs(sys)?;
    let d = sys.dim();
    let (train, data) = match source.data {
        None => {
            progress.begin("QMC pairs over state x input", None);
            let train = pairs(
                compute,
                sys,
                integrator,
                &source.sampler,
                source.samples,
                source.halton_start,
                timings,
            )?;
            progress.finish();
            let data = DataSource::qmc(train.len());
            (train, data)
        }
        Some(file) => {
            let data = file.read_timed(
                sys.state_names(),
                sys.input_names(),
                sys.bounds(),
                progress,
                timings,
            )?;
            let train = InputPairs {
                d,
                p,
                x: data.pairs.x,
                u: data.inputs,
                fx: data.pairs.fx,
                indices: Vec::new(),
                raw_count: 0,
            };
            (train, data.source)
        }
    };
    crate::fit::check_sample_count_with_inputs(train.len(), d, p)?;
    Ok((train, data))
}

/// EDMD with inputs on a fixed dictionary, fitted without validation (what a front-end
/// that evaluates on its own data keeps: the Python package's `EDMDc`).
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct FixedConfig {
    /// The system, its overrides and its integrator, as in [`InputsConfig`].
    pub system: SystemSpec,
    pub system_options: SystemOptions,
    pub substeps: Option<usize>,
    pub integrator: RkMethod,
    pub dictionary: DictionarySpec,
    pub samples: SampleRequest,
    /// The point set over state × input (default: the Halton sequence).
    pub sampler: Sampler,
    pub halton_start: u64,
    /// Training triples instead of QMC pairs.
    pub data: Option<DataFile>,
    /// The exact solve's cut-off (the solver is the exact QR, for every class).
    pub rcond: Option<f64>,
    pub model_class: ModelClass,
    /// Make the pair stable (`ρ(A) ≤ rho_max`, `B` refitted).
    pub stabilize: Option<f64>,
}

/// What [`fit_fixed`] fitted: the dictionary, `[A B]` and its solve, the stable pair when
/// asked (then the model's `A` and `B`), and the pairs it saw.
#[derive(Debug, Clone)]
pub struct FixedFit {
    pub dictionary: Dictionary,
    pub koopman: Koopman,
    pub stable: Option<StablePair>,
    pub n_samples: usize,
    pub data: DataSource,
}

impl FixedFit {
    /// The model's `(A, B)`: the stable pair when it was made stable.
    pub fn pair(&self) -> (&nalgebra::DMatrix<f64>, &nalgebra::DMatrix<f64>) {
        match &self.stable {
            Some(st) => (&st.a, &st.b),
            None => (&self.koopman.a, &self.koopman.b),
        }
    }
}

impl FixedConfig {
    /// `dictionary` on `system`'s paper sample set (or a file's default), its integrator,
    /// the exact solve's default cut-off, the linear class, as fitted.
    pub fn new(system: impl Into<SystemSpec>, dictionary: DictionarySpec) -> Self {
        let system = system.into();
        let samples = defaults(&system).samples;
        Self {
            system,
            system_options: SystemOptions::default(),
            substeps: None,
            integrator: RkMethod::Rk4,
            dictionary,
            samples,
            sampler: Sampler::default(),
            halton_start: 0,
            data: None,
            rcond: None,
            model_class: ModelClass::Linear,
            stabilize: None,
        }
    }

    /// The solve's options (the exact QR, for every class).
    fn kde(&self) -> KdeOptions {
        KdeOptions {
            solver: crate::kde::Solver::Qr,
            rcond: self.rcond,
        }
    }

    /// Checks the cut-off and the stable pair's bound.
    pub fn check(&self) -> Result<()> {
        self.kde().check()?;
        check_rho_max(self.stabilize)
    }
}

/// Fits `[A B]` of `config`'s dictionary on its system's pairs by the exact QR of its class.
pub fn fit_fixed(config: &FixedConfig, env: &Env) -> Result<FixedFit> {
    config.check()?;
    let kde = config.kde();
    let setup = Setup::of(
        &config.system,
        config.system_options,
        config.substeps,
        config.integrator,
    )?;
    let (sys, integrator) = (setup.sys.as_ref(), &setup.integrator);
    let (compute, progress) = (env.compute, env.progress);
    let source = PairSource {
        samples: config.samples,
        halton_start: config.halton_start,
        sampler: config.sampler,
        data: config.data.as_ref(),
    };
    let mut timings = Timings::default();
    let (train, data) = training_pairs(compute, sys, integrator, source, progress, &mut timings)?;
    progress.begin("EDMD with inputs (exact solve)", None);
    let dictionary = config.dictionary.build(sys)?;
    let factor = crate::control::factor_of_class(&dictionary, &train, config.model_class)?;
    let koopman = crate::kde::solve(&factor, kde)?;
    let stable = config
        .stabilize
        .map(|rho| stabilize_pair(&factor, &koopman.a, &koopman.b, rho))
        .transpose()?;
    progress.finish();
    Ok(FixedFit {
        dictionary,
        koopman,
        stable,
        n_samples: train.len(),
        data,
    })
}

/// The validation truth: `n_val` random states of the region, each driven by its own
/// random input sequence, integrated `steps` steps.
fn validation(
    sys: &dyn System,
    integrator: &Integrator,
    config: &InputsConfig,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<(Trajectories, Vec<f64>)> {
    let t = Instant::now();
    progress.begin("validation trajectories under random inputs", None);
    let x0 = random_region_states(sys, config.n_val, config.seed)?;
    let inputs = random_inputs(
        sys,
        config.n_val,
        config.steps,
        config.seed ^ INPUT_SEED_OFFSET,
    )?;
    let truth = integrator.forced_trajectories(sys, &x0, &inputs, config.steps)?;
    progress.finish();
    timings.validation_s = t.elapsed().as_secs_f64();
    Ok((truth, inputs))
}

/// The EDMD-with-inputs baseline: `config.edmd`'s Gaussian RBFs, the same solve.
fn edmd_baseline<'o>(
    compute: &dyn Compute,
    sys: &dyn System,
    train: &InputPairs,
    config: &InputsConfig,
    progress: &dyn Progress,
) -> Result<Fitted<'o>> {
    progress.begin("EDMD with inputs (RBF dictionary)", None);
    let dict = RbfSpec {
        count: config.edmd.rbf,
        width: RbfWidth::Spacing(config.edmd.width_factor),
        ..RbfSpec::halton(config.edmd.rbf)
    }
    .build(sys)?;
    let factor = factor(compute, &dict, train, config)?;
    let koopman = crate::kde::solve(&factor, config.kde)?;
    progress.finish();
    Ok(Fitted {
        kind: MethodKind::Edmd,
        obs: Box::new(dict),
        koopman,
        factor,
    })
}

/// A fitted pair made stable when asked, then evaluated open loop against the truth.
fn evaluate_fitted(f: Fitted<'_>, config: &InputsConfig, truth: Truth<'_>) -> Result<InputMethod> {
    let k = f.koopman;
    let stable = match config.stabilize {
        Some(rho) => Some(stabilize_pair(&f.factor, &k.a, &k.b, rho)?),
        None => None,
    };
    let (a, b) = match &stable {
        Some(s) => (&s.a, &s.b),
        None => (&k.a, &k.b),
    };
    let method = evaluate(
        f.kind,
        f.obs.as_ref(),
        a,
        Some((b, config.model_class)),
        k.diagnostics.train.state_mse,
        truth,
    )?;
    Ok(InputMethod {
        method,
        diagnostics: k.diagnostics,
        stable,
    })
}

/// The factor of the pairs lifted by `obs` for the configuration's class and solver: the
/// linear class on `compute` by either solver, the bilinear by the exact QR.
fn factor(
    compute: &dyn Compute,
    obs: &dyn Observables,
    train: &InputPairs,
    config: &InputsConfig,
) -> Result<Factor> {
    match config.model_class {
        ModelClass::Linear => crate::control::factor_on(compute, obs, train, config.kde),
        class => crate::control::factor_of_class(obs, train, class),
    }
}

/// B-KDE with inputs: variable projection of `start` on the training pairs, early-stopped
/// on the validation pairs; the kept point (the encoder with its exact `[A* B*]`).
fn bootstrap(
    start: &HostEncoder,
    train: &InputPairs,
    val: &InputPairs,
    config: &InputsConfig,
    progress: &dyn Progress,
) -> Result<(VarproSummary, crate::encoder::varpro::EncoderPoint)> {
    let problem = EncoderProblem {
        template: start,
        x: &train.x,
        fx: &train.fx,
        val_x: &val.x,
        val_fx: &val.fx,
        p: train.p,
        u: &train.u,
        val_u: &val.u,
        class: config.model_class,
        objective: config.varpro.objective,
        options: config.kde,
        round_f32: true,
    };
    run_varpro(
        &problem,
        start.params(),
        &config.varpro,
        "B-KDE with inputs (variable projection)",
        progress,
    )
}

//! The experiment layer: the one place where stages are composed. Every front-end (the
//! CLI, the Python package, the bench's end-to-end rows) calls an experiment here and
//! writes what it returns through [`crate::report`].
//!
//! - [`edmd`]: the QMC pairs (or trajectory pairs), an RBF dictionary, the exact fit, the
//!   evaluation: `bkde edmd`.
//! - [`bkde`]: Algorithm 1 as a value with phases (pretrain, swap, bootstrap, variable
//!   projection, evaluate, stabilise, the EDMD baseline): `bkde run`.
//! - [`inputs`]: models with inputs `z' = A z + B u` from a saved model's observables (KDE,
//!   B-KDE, EDMD with inputs): `bkde fit-inputs`.
//! - [`control`]: model predictive control closed on the true system: `bkde control`.
//! - [`select`]: which dictionary and cut-off `bkde edmd --select` fits, chosen on held-out
//!   QMC pairs.
//! - [`dictionary_args`]: the dictionary and the selection's grid as the front-ends
//!   describe them ([`DictionaryArgs`]), with the defaults and the checks they share.
//!
//! Every experiment has one shape, `run(&config, &env)`: the configuration holds all
//! that the run needs (checked by its `check()`, which `run` calls first), and [`Env`]
//! the devices and the progress.
//!
//! What they share is here: the system and its integrator ([`Setup`]), the validation truth
//! ([`validation_truth`], always on the CPU in f64: a GPU's f32 truth would blur comparisons
//! between devices), one evaluation of a fitted method ([`evaluate`]: both rollouts of
//! [`crate::fit::eval::ModelStepper`] against the truth), and one failure type ([`Failure`]).
//! The stages themselves (sampling, flow map, [`crate::fit::fit`], training) know nothing
//! of experiments.

pub mod bkde;
pub mod control;
pub mod dictionary_args;
pub mod edmd;
pub mod env;
pub mod inputs;
pub mod merged;
pub mod qmc_study;
pub mod replicates;
pub mod select;
pub mod shard;
pub mod target;

use nalgebra::DMatrix;
use serde::Serialize;

use crate::backend::cpu::Cpu;
use crate::backend::Compute;
use crate::control::ModelClass;
use crate::data::random_region_states;
use crate::error::{Error, Result};
use crate::fit::eval::{mae, predict, ErrorStats, Model, Rollout};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::{Integrator, RkMethod};
use crate::kde::{stabilize, Factor, Stabilize, StabilizeOptions, Stabilized};
use crate::observables::dictionary::Dictionary;
use crate::observables::polynomial::{PolynomialDictionary, PolynomialSpec};
use crate::observables::{Observables, RbfDictionary, RbfKernel, RbfWidth};
use crate::system::{System, SystemOptions, SystemSpec};

pub use crate::config::DEFAULT_VALIDATION_SEED;
pub use dictionary_args::{
    DictionaryArgs, DictionaryChoice, SelectArgs, SwitchArgs, DEFAULT_DEGREE, DEFAULT_RBF_COUNT,
};
pub use env::Env;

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

/// The system and its integrator.
pub struct Setup {
    pub sys: Box<dyn System>,
    pub integrator: Integrator,
}

impl Setup {
    /// The system `spec` (a built-in's name or a system file) with `options`, integrated
    /// with `substeps` RK4 steps per `dt` (default: the system's).
    pub fn new(
        spec: impl Into<SystemSpec>,
        options: SystemOptions,
        substeps: Option<usize>,
    ) -> Result<Self> {
        let sys = spec.into().build(options)?;
        let integrator = Integrator::for_system_or(sys.as_ref(), substeps)?;
        Ok(Self { sys, integrator })
    }

    /// The system `spec` with `options`, integrated by `method` with `substeps` steps per
    /// `dt` (default: the system's): what every experiment's configuration describes.
    pub fn of(
        spec: &SystemSpec,
        options: SystemOptions,
        substeps: Option<usize>,
        method: RkMethod,
    ) -> Result<Self> {
        Ok(Self::new(spec.clone(), options, substeps)?.with_method(method))
    }

    /// The same setup integrating with `method` (RK4 by default).
    pub fn with_method(mut self, method: RkMethod) -> Self {
        self.integrator = self.integrator.with_method(method);
        self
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
    /// Trajectories read from a file: the truth itself, not integrated (data from an
    /// experiment or another simulator).
    Trajectories {
        path: std::path::PathBuf,
        #[serde(skip)]
        truth: Trajectories,
        count: usize,
        steps: usize,
    },
}

impl Validation {
    /// Given states (row-major, `d` per state), checked.
    pub fn states(states: Vec<f64>, d: usize) -> Result<Self> {
        check_initial_states(&states, d)?;
        let count = states.len() / d;
        Ok(Self::States { states, count })
    }

    /// The trajectories of a trajectories file ([`crate::data::files`]) of `sys`'s states.
    pub fn trajectories(path: &std::path::Path, sys: &dyn System) -> Result<Self> {
        let truth = crate::data::read_trajectories(path, sys.state_names())?;
        Ok(Self::Trajectories {
            path: path.to_path_buf(),
            count: truth.n_traj(),
            steps: truth.n_states() - 1,
            truth,
        })
    }

    /// The initial states for `sys`.
    pub fn initial_states(&self, sys: &dyn System) -> Result<Vec<f64>> {
        match self {
            Self::Seeded { count, seed } => random_region_states(sys, *count, *seed),
            Self::States { states, .. } => {
                check_initial_states(states, sys.dim())?;
                Ok(states.clone())
            }
            Self::Trajectories { truth, .. } => Ok(truth.initial_states()),
        }
    }

    /// A seed for draws that must differ from the validation's (the seeded draw's, else the
    /// default).
    pub fn seed(&self) -> u64 {
        match self {
            Self::Seeded { seed, .. } => *seed,
            _ => DEFAULT_VALIDATION_SEED,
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

/// `steps` steps of the true dynamics from every validation initial state, on the CPU in
/// f64 whatever the device, integrated as the training pairs are.
pub fn validation_truth(setup: &Setup, spec: &Validation, steps: usize) -> Result<Trajectories> {
    validation_truth_with(setup, &setup.integrator, spec, steps)
}

/// [`validation_truth`] integrated with `integrator` (e.g. a more accurate one than the
/// training pairs', so that errors are measured against the exact flow).
pub fn validation_truth_with(
    setup: &Setup,
    integrator: &Integrator,
    spec: &Validation,
    steps: usize,
) -> Result<Trajectories> {
    if steps == 0 {
        return Err(Error::invalid("validation steps", 0, "at least 1"));
    }
    if let Validation::Trajectories { truth, .. } = spec {
        // The file's first `steps` steps (all it has when it is shorter).
        return Ok(truth.head(steps + 1));
    }
    if let Validation::Seeded { count, .. } = spec {
        // The truth and the model's predictions, each `count x (steps + 1) x d`.
        let values = *count as f64 * (steps as f64 + 1.0) * setup.sys.dim() as f64;
        crate::util::memory::check_fits(
            || format!("{count} validation trajectories of {steps} steps"),
            2.0 * 8.0 * values,
            " (fewer validation trajectories, or fewer steps)",
        )?;
    }
    let x0 = spec.initial_states(setup.sys.as_ref())?;
    Cpu.trajectories(setup.sys.as_ref(), integrator, &x0, steps)
}

/// How the validation truth is integrated, where it differs from the training pairs'
/// integrator (`None` fields: as those).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TruthIntegrator {
    pub method: Option<RkMethod>,
    pub substeps: Option<usize>,
}

impl TruthIntegrator {
    /// The integrator of the truth, given the training pairs'.
    pub fn resolve(&self, training: &Integrator) -> Result<Integrator> {
        let substeps = self.substeps.unwrap_or(training.substeps());
        Ok(Integrator::new(substeps)?
            .with_switch_location(training.locates_switches())
            .with_method(self.method.unwrap_or(training.method())))
    }
}

/// An RBF dictionary as a command describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct RbfSpec {
    pub count: usize,
    /// Centres in state units (row-major); `None`: the first `count` Halton points of the
    /// region.
    pub centres: Option<Vec<f64>>,
    pub width: RbfWidth,
    /// The radial function (thin-plate splines ignore the width).
    pub kernel: RbfKernel,
}

impl RbfSpec {
    /// `count` Gaussians at the first Halton points of the region, the default width.
    pub fn halton(count: usize) -> Self {
        Self {
            count,
            centres: None,
            width: RbfWidth::default(),
            kernel: RbfKernel::Gaussian,
        }
    }

    /// The dictionary for `sys`.
    pub fn build(&self, sys: &dyn System) -> Result<RbfDictionary> {
        let rbf = match &self.centres {
            Some(c) => RbfDictionary::from_states(sys, c, self.width),
            None => RbfDictionary::halton(sys, self.count, self.width),
        }?;
        Ok(rbf.with_kernel(self.kernel))
    }
}

crate::choice! {
    /// The kinds of fixed dictionary (`bkde edmd --dictionary`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum DictionaryKind: "dictionary" {
        /// Gaussian RBFs on the box-normalised state.
        Rbf = "rbf",
        /// Legendre polynomials on the state box.
        Legendre = "legendre",
        /// Chebyshev polynomials on the state box.
        Chebyshev = "chebyshev",
        /// Legendre polynomials and Gaussian RBFs together.
        LegendreRbf = "legendre+rbf",
        /// Thin-plate splines r^2 ln r at the RBF centres (no width).
        ThinPlate = "thin-plate",
        /// Legendre polynomials and thin-plate splines together.
        LegendreThinPlate = "legendre+thin-plate",
        /// Legendre polynomials and a switched system's switch observables together.
        LegendreSwitch = "legendre+switch",
    }
}

/// The record of a variable-projection phase (B-KDE of an encoder, or the training of a
/// dictionary's parameters).
#[derive(Debug, Clone, Serialize)]
pub struct VarproSummary {
    pub start_value: f64,
    pub best_value: f64,
    pub best_step: usize,
    pub steps: usize,
    pub stop: crate::encoder::varpro::StopReason,
    /// Training objective and validation error per accepted step.
    pub values: Vec<f64>,
    pub validation: Vec<f64>,
    pub seconds: f64,
}

impl VarproSummary {
    /// The record of `out`, which started at the objective `start_value`.
    pub fn of<P>(out: &crate::encoder::varpro::Outcome<P>, start_value: f64, seconds: f64) -> Self {
        Self {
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
            seconds,
        }
    }
}

/// Variable projection of `problem` from `theta` with `settings`, its steps shown on
/// `progress` as `label`: the record and the kept point (the step of lowest held-out
/// error). What `fit-inputs`'s B-KDE and `edmd --train-steps` share.
pub(crate) fn run_varpro<E: crate::encoder::Trainable>(
    problem: &crate::encoder::varpro::EncoderProblem<'_, E>,
    theta: Vec<f64>,
    settings: &crate::config::VarproConfig,
    label: &str,
    progress: &dyn crate::util::progress::Progress,
) -> Result<(VarproSummary, crate::encoder::varpro::EncoderPoint<E>)> {
    use crate::encoder::varpro::{optimize, Problem};
    let t = std::time::Instant::now();
    let first = problem.eval(&theta)?;
    let start_value = first.value;
    progress.begin(label, Some(settings.steps as u64));
    let out = optimize(problem, theta, first, settings, &mut |rec, _| {
        progress.advance(rec.step as u64);
        progress.message(&format!(
            "J {:.3e}, held-out {:.3e}",
            rec.value, rec.validation
        ));
    })?;
    progress.finish();
    let summary = VarproSummary::of(&out, start_value, t.elapsed().as_secs_f64());
    Ok((summary, out.best))
}

/// An encoder in a dictionary: its hidden widths (the last is its number of observables)
/// and the seed of its initial weights.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncoderSpec {
    pub hidden: Vec<usize>,
    pub seed: u64,
}

impl EncoderSpec {
    /// The encoder of `d`-D states, freshly initialised (burn's default init, seeded).
    pub fn build(&self, d: usize) -> Result<crate::encoder::HostEncoder> {
        let device = burn::prelude::Device::flex();
        device.seed(self.seed);
        crate::encoder::Network::new(d, &self.hidden, &device)?.to_host()
    }
}

/// A dictionary as a command describes it (`bkde edmd --dictionary`).
#[derive(Debug, Clone, PartialEq)]
pub enum DictionarySpec {
    Rbf(RbfSpec),
    Polynomial(PolynomialSpec),
    /// Switch observables ([`crate::observables::switching`]).
    Switch(crate::observables::switching::SwitchSpec),
    /// A freshly initialised encoder (trained with the dictionary, `EdmdConfig::train`).
    Encoder(EncoderSpec),
    /// The state once, then every part's observables.
    Union(Vec<DictionarySpec>),
    /// A saved model's observables, fixed: its encoder (learned by `bkde run`) or its
    /// dictionary.
    Saved(SavedObservables),
}

/// A saved model's observables and where they were read (`bkde edmd --observables DIR`).
#[derive(Debug, Clone, PartialEq)]
pub struct SavedObservables {
    /// The model directory, as given.
    pub path: std::path::PathBuf,
    /// The model's method (`bkde`, `edmd`, ...).
    pub method: String,
    pub dictionary: std::sync::Arc<Dictionary>,
}

impl Default for DictionarySpec {
    /// 100 Gaussian RBFs at the first Halton points of the region, 4x their spacing wide.
    fn default() -> Self {
        Self::Rbf(RbfSpec::halton(DEFAULT_RBF_COUNT))
    }
}

impl DictionarySpec {
    /// The dictionary of `kind` as a front-end describes it: `rbf` for the RBF part (its
    /// kernel replaced by the kind's), `poly` for the polynomial part (its basis replaced
    /// by the kind's; a union takes Legendre polynomials), the default switch observables
    /// ([`DictionarySpec::set_switch`] replaces them).
    pub fn of_kind(kind: DictionaryKind, rbf: RbfSpec, poly: PolynomialSpec) -> Self {
        use crate::observables::polynomial::PolyBasis;
        let poly = |basis| Self::Polynomial(PolynomialSpec { basis, ..poly });
        let radial = |kernel| {
            Self::Rbf(RbfSpec {
                kernel,
                ..rbf.clone()
            })
        };
        match kind {
            DictionaryKind::Rbf => radial(RbfKernel::Gaussian),
            DictionaryKind::ThinPlate => radial(RbfKernel::ThinPlate),
            DictionaryKind::Legendre => poly(PolyBasis::Legendre),
            DictionaryKind::Chebyshev => poly(PolyBasis::Chebyshev),
            DictionaryKind::LegendreRbf => {
                Self::Union(vec![poly(PolyBasis::Legendre), radial(RbfKernel::Gaussian)])
            }
            DictionaryKind::LegendreThinPlate => Self::Union(vec![
                poly(PolyBasis::Legendre),
                radial(RbfKernel::ThinPlate),
            ]),
            DictionaryKind::LegendreSwitch => Self::Union(vec![
                poly(PolyBasis::Legendre),
                Self::Switch(Default::default()),
            ]),
        }
    }

    /// The union of this dictionary and an encoder `encoder` (what the encoder learns is
    /// what the rest misses).
    pub fn with_encoder(self, encoder: EncoderSpec) -> Self {
        let mut parts = match self {
            Self::Union(parts) => parts,
            other => vec![other],
        };
        parts.push(Self::Encoder(encoder));
        Self::Union(parts)
    }

    /// `spec` for every switch part.
    pub fn set_switch(&mut self, spec: crate::observables::switching::SwitchSpec) {
        match self {
            Self::Switch(s) => *s = spec,
            Self::Union(parts) => parts.iter_mut().for_each(|p| p.set_switch(spec)),
            Self::Rbf(_) | Self::Polynomial(_) | Self::Encoder(_) | Self::Saved(_) => {}
        }
    }

    /// The coordinates `angles` ([`PolynomialSpec::angles`]) in every polynomial part.
    pub fn set_angles(&mut self, angles: u32) {
        match self {
            Self::Rbf(_) | Self::Switch(_) | Self::Encoder(_) | Self::Saved(_) => {}
            Self::Polynomial(p) => p.angles = angles,
            Self::Union(parts) => parts.iter_mut().for_each(|p| p.set_angles(angles)),
        }
    }

    /// A short description (`legendre total 17`, `rbf 100 x4`).
    pub fn label(&self) -> String {
        match self {
            Self::Rbf(r) => {
                let count = match &r.centres {
                    Some(_) => "given".to_string(),
                    None => r.count.to_string(),
                };
                match (r.kernel, r.width) {
                    (RbfKernel::ThinPlate, _) => format!("thin-plate {count}"),
                    (RbfKernel::Gaussian, RbfWidth::Spacing(f)) => format!("rbf {count} x{f}"),
                    (RbfKernel::Gaussian, RbfWidth::Absolute(s)) => {
                        format!("rbf {count} sigma {s}")
                    }
                }
            }
            Self::Polynomial(p) => format!("{} {} {}", p.basis, p.index_set, p.degree),
            Self::Switch(s) => format!("switch {} {}x{}", s.form, s.times, s.degree),
            Self::Encoder(e) => format!("encoder {:?}", e.hidden),
            Self::Saved(s) => format!("the {} model's {}", s.method, s.dictionary.label()),
            Self::Union(parts) => parts
                .iter()
                .map(DictionarySpec::label)
                .collect::<Vec<_>>()
                .join(" + "),
        }
    }

    /// The dictionary for `sys` (polynomials on its box).
    pub fn build(&self, sys: &dyn System) -> Result<Dictionary> {
        Ok(match self {
            Self::Rbf(r) => Dictionary::Rbf(r.build(sys)?),
            Self::Polynomial(p) => {
                Dictionary::Polynomial(PolynomialDictionary::new(sys.bounds(), *p)?)
            }
            Self::Switch(s) => Dictionary::Switch(
                crate::observables::switching::SwitchDictionary::new(sys, *s)?,
            ),
            Self::Encoder(e) => Dictionary::Encoder(e.build(sys.dim())?),
            Self::Saved(s) => {
                if s.dictionary.state_dim() != sys.dim() {
                    return Err(crate::error::shape(
                        "a saved model's observables",
                        format!("observables of the {}-D state of {}", sys.dim(), sys.name()),
                        format!("observables of a {}-D state", s.dictionary.state_dim()),
                    ));
                }
                s.dictionary.as_ref().clone()
            }
            Self::Union(parts) => Dictionary::union(
                parts
                    .iter()
                    .map(|p| p.build(sys))
                    .collect::<Result<Vec<_>>>()?,
            )?,
        })
    }
}

impl Serialize for DictionarySpec {
    /// `{"kind": "rbf", "count", "centres": "halton" | "given", "spacing_factor" | "sigma"}`
    /// or `{"kind": "polynomial", "basis", "degree", "index_set"}`.
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let v = match self {
            Self::Rbf(r) => {
                let mut v = match r.centres {
                    Some(_) => serde_json::json!({ "kind": "rbf", "centres": "given" }),
                    None => {
                        serde_json::json!({ "kind": "rbf", "centres": "halton", "count": r.count })
                    }
                };
                match (r.kernel, r.width) {
                    (RbfKernel::ThinPlate, _) => v["kernel"] = "thin-plate".into(),
                    (RbfKernel::Gaussian, RbfWidth::Absolute(sigma)) => v["sigma"] = sigma.into(),
                    (RbfKernel::Gaussian, RbfWidth::Spacing(f)) => v["spacing_factor"] = f.into(),
                }
                v
            }
            Self::Polynomial(p) => serde_json::json!({
                "kind": "polynomial",
                "basis": p.basis,
                "degree": p.degree,
                "index_set": p.index_set,
                "angles": crate::observables::polynomial::angle_list(p.angles),
            }),
            Self::Switch(w) => serde_json::json!({
                "kind": "switch",
                "form": w.form,
                "times": w.times,
                "degree": w.degree,
            }),
            Self::Encoder(e) => serde_json::json!({
                "kind": "encoder",
                "hidden": e.hidden,
                "seed": e.seed,
            }),
            Self::Saved(v) => serde_json::json!({
                "kind": "saved",
                "path": v.path,
                "method": v.method,
                "observables": v.dictionary.dim(),
                "dictionary": v.dictionary.describe(),
            }),
            Self::Union(parts) => serde_json::json!({
                "kind": "union",
                "parts": parts.iter().map(serde_json::to_value).collect::<std::result::Result<Vec<_>, _>>().map_err(serde::ser::Error::custom)?,
            }),
        };
        v.serialize(s)
    }
}

crate::choice! {
    /// A fitted method an experiment evaluates.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum MethodKind: "method" {
        /// The encoder and `A` at the end of pretraining.
        Pretrain = "pretrain",
        /// KDE: `A_KDE` of the (pretrained, or given) encoder's observables.
        Kde = "kde",
        /// The (encoder, `A_KDE`) pair B-KDE kept.
        Bkde = "bkde",
        /// A Gaussian RBF dictionary fitted on the same pairs.
        Edmd = "edmd",
    }
}

/// A fitted method, evaluated.
#[derive(Debug, Clone)]
pub struct Method {
    pub kind: MethodKind,
    pub a: DMatrix<f64>,
    /// `B` of a model with inputs, `z' = A z + B u`.
    pub b: Option<DMatrix<f64>>,
    pub spectral_radius: f64,
    /// State-row MSE of one step on the training pairs (f64).
    pub train_state_mse: f64,
    /// MAE statistics per rollout, in [`Rollout::ALL`](crate::util::choice::Choice::ALL) order.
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
    /// MAE statistics per rollout, in [`Rollout::ALL`](crate::util::choice::Choice::ALL) order.
    pub mae: Vec<(Rollout, ErrorStats)>,
}

/// The statistics of `rollout` in a list that has every rollout (the lists [`evaluate`]
/// makes).
fn rollout_stats(mae: &[(Rollout, ErrorStats)], rollout: Rollout) -> &ErrorStats {
    match mae.iter().find(|(r, _)| *r == rollout) {
        Some((_, s)) => s,
        None => unreachable!("evaluate measures every rollout"),
    }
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

/// The truth a method is evaluated on: trajectories of the true system, and the inputs
/// that drove them (`[trajectory][step][input]`) for models with inputs.
#[derive(Debug, Clone, Copy)]
pub struct Truth<'a> {
    pub trajectories: &'a Trajectories,
    pub inputs: Option<&'a [f64]>,
}

impl<'a> Truth<'a> {
    /// Trajectories of an autonomous system.
    pub fn autonomous(trajectories: &'a Trajectories) -> Self {
        Self {
            trajectories,
            inputs: None,
        }
    }

    /// The model `(a, b)` under this truth's inputs, `b` entering as its class says.
    fn model(
        &self,
        a: &'a DMatrix<f64>,
        b: Option<(&'a DMatrix<f64>, ModelClass)>,
    ) -> Result<Model<'a>> {
        let steps = self.trajectories.n_states() - 1;
        match (b, self.inputs) {
            (None, None) => Ok(Model::autonomous(a)),
            (Some((b, class)), Some(values)) => {
                let inputs = crate::fit::eval::Inputs::PerTrajectory { values, steps };
                Ok(Model::of_class(a, b, inputs, class))
            }
            (Some(_), None) => Err(Error::Shape {
                what: "validation inputs",
                expected: "the input sequences of a model with inputs".into(),
                found: "none".into(),
            }),
            (None, Some(_)) => Err(Error::Shape {
                what: "model",
                expected: "B for trajectories driven by inputs".into(),
                found: "an autonomous model".into(),
            }),
        }
    }

    /// Every rollout of `(a, b)` lifted by `obs` against the truth: the MAE statistics in
    /// [`Rollout::ALL`](crate::util::choice::Choice::ALL) order and the re-encoded prediction.
    fn errors(
        &self,
        obs: &dyn Observables,
        a: &DMatrix<f64>,
        b: Option<(&DMatrix<f64>, ModelClass)>,
    ) -> Result<(Vec<(Rollout, ErrorStats)>, Trajectories)> {
        use crate::util::choice::Choice;
        let truth = self.trajectories;
        let x0 = truth.initial_states();
        let steps = truth.n_states() - 1;
        let model = self.model(a, b)?;
        let mut mae_all = Vec::with_capacity(Rollout::ALL.len());
        let mut reencoded = None;
        for &rollout in Rollout::ALL {
            let pred = predict(model, obs, &x0, steps, rollout)?;
            mae_all.push((rollout, mae(&pred, truth)?));
            if rollout == Rollout::Reencode {
                reencoded = Some(pred);
            }
        }
        match reencoded {
            Some(p) => Ok((mae_all, p)),
            None => unreachable!("Rollout::ALL has the re-encoded rollout"),
        }
    }
}

/// Both rollouts of `(obs, a[, b])` from the truth's initial states, their MAE against it,
/// and `ρ(A)`: the one evaluation of every experiment (`b` with the class it enters by).
pub fn evaluate(
    kind: MethodKind,
    obs: &dyn Observables,
    a: &DMatrix<f64>,
    b: Option<(&DMatrix<f64>, ModelClass)>,
    train_state_mse: f64,
    truth: Truth<'_>,
) -> Result<Method> {
    let (mae, prediction) = truth.errors(obs, a, b)?;
    Ok(Method {
        kind,
        a: a.clone(),
        b: b.map(|(b, _)| b.clone()),
        spectral_radius: crate::kde::spectral_radius(a)?,
        train_state_mse,
        mae,
        prediction,
        stable: None,
    })
}

/// `method`'s `A` made stable with `opts` (its least-squares problem is `factor`),
/// evaluated on the same truth; nothing when `opts` asks for none.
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
    let (mae, _) = Truth::autonomous(truth).errors(obs, &report.a, None)?;
    method.stable = Some(StableMethod { report, mae });
    Ok(())
}

/// Why an experiment stopped before its end. The experiment still returns what it has:
/// its last good model, the history so far, the methods it could evaluate.
#[derive(Debug, Clone, PartialEq)]
pub enum Failure {
    /// A mean loss that is not finite: the network of the epoch before is kept.
    NonFiniteLoss {
        /// `pretrain` or `bkde`.
        phase: crate::encoder::trainer::Phase,
        /// 1-based epoch of the phase.
        epoch: usize,
    },
    /// `A_KDE` at the swap has `ρ(A) >` the guard.
    SwapDiverging { spectral_radius: f64, limit: f64 },
    /// `A_KDE` recomputed after a B-KDE epoch has `ρ(A) >` the guard or a non-finite
    /// training error.
    RecomputeDiverging {
        epoch: usize,
        spectral_radius: f64,
        state_mse: f64,
    },
    /// `A*` of the kept variable-projection step has `ρ(A) >` the guard.
    VarproDiverging { step: usize, spectral_radius: f64 },
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use crate::encoder::trainer::Phase;
        match self {
            Failure::NonFiniteLoss {
                phase: Phase::Pretrain,
                epoch,
            } => write!(
                f,
                "non-finite loss in pretraining epoch {epoch}; kept the network of the epoch \
                 before (try a smaller pretrain.lr or a larger batch_size)"
            ),
            Failure::NonFiniteLoss { epoch, .. } => write!(
                f,
                "non-finite loss in B-KDE epoch {epoch}; kept the last good model (try a \
                 smaller bkde.lr)"
            ),
            Failure::SwapDiverging {
                spectral_radius,
                limit,
            } => write!(
                f,
                "A_KDE at the swap is diverging: spectral radius {spectral_radius:.4} > \
                 guards.max_spectral_radius {limit} (pretrain longer, or raise rcond)"
            ),
            Failure::RecomputeDiverging {
                epoch,
                spectral_radius,
                state_mse,
            } => write!(
                f,
                "A_KDE recomputed after B-KDE epoch {epoch} is diverging (spectral radius \
                 {spectral_radius:.4}, state MSE {state_mse:.3e}); kept the last good model"
            ),
            Failure::VarproDiverging {
                step,
                spectral_radius,
            } => write!(
                f,
                "A* of the kept variable-projection step {step} is diverging (spectral radius \
                 {spectral_radius:.4} > guards.max_spectral_radius); kept the last good model"
            ),
        }
    }
}

impl Serialize for Failure {
    /// As its message (`metrics.json`'s `failure`, `model.json`'s).
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

//! `bkde run`: Algorithm 1 as a value with phases.
//!
//! [`BkdeData::prepare`] draws the QMC pairs and integrates the validation truth; a
//! [`Bkde`] over them then runs, in order,
//!
//! 1. [`Bkde::pretrain`]: Eq. 15 with the linear layer trained too;
//! 2. [`Bkde::swap`]: `A_KDE` of the pretrained observables replaces the linear layer
//!    (Algorithm 1, lines 8–10), with a sweep of the solver's cut-off;
//! 3. [`Bkde::bootstrap`]: B-KDE epochs of the encoder with `A` frozen, recomputing `A_KDE`
//!    on the [`Schedule`];
//! 4. [`Bkde::variable_projection`]: B-KDE by variable projection from the kept pair;
//! 5. [`Bkde::evaluate`]: pretraining, KDE and B-KDE on the validation trajectories;
//! 6. [`Bkde::stabilise`]: the stable variant of each fitted `A`, evaluated beside it;
//! 7. [`Bkde::edmd_baseline`]: the EDMD-RBF baseline fitted on the same pairs, solved the
//!    same way.
//!
//! A training phase that a guard stops returns [`ControlFlow::Break`] with the [`Failure`];
//! the later training phases are then skipped, the evaluation still runs, and the run
//! returns what it measured with its last good model. [`run`] is the whole sequence, on a
//! [`BkdeConfig`]: the run configuration (what a TOML file holds) with what a front-end
//! loaded for it (validation states, a starting model).

use std::ops::ControlFlow;
use std::time::Instant;

use super::{
    evaluate, evaluate_stable, validation_truth, Env, Failure, Method, MethodKind, RbfSpec, Setup,
    Truth, Validation,
};
use crate::backend::Compute;
use crate::config::{RunConfig, TrainerKind};
use crate::data::{qmc_pairs, QmcPairs};
use crate::encoder::model::{HostEncoder, Network};
use crate::encoder::trainer::{
    one_step_errors, EpochRecord, KdeEvent, Phase, RcondPoint, Schedule, Trainer,
};
use crate::encoder::varpro::StepRecord;
use crate::encoder::varpro::StopReason;
use crate::error::{Error, Result};
use crate::fit::eval::ErrorStats;
use crate::integrate::trajectory::Trajectories;
use crate::kde::{Diagnostics, Factor};
use crate::observables::{Observables, RbfWidth};
use crate::util::progress::{Progress, Silent};
use crate::util::timings::Timings;

/// A whole B-KDE run: its configuration and what the front-end loaded for it.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct BkdeConfig {
    /// What a run configuration file holds.
    pub run: RunConfig,
    /// Validation initial states (row-major, e.g. from a CSV file) instead of the
    /// configuration's seeded draw or trajectory file.
    pub validation_states: Option<Vec<f64>>,
    /// Start from this encoder and its `A` (a saved model's) instead of a fresh network;
    /// `pretrain.epochs` (0 allowed) continue from it.
    pub init: Option<HostEncoder>,
}

impl From<RunConfig> for BkdeConfig {
    fn from(run: RunConfig) -> Self {
        Self {
            run,
            validation_states: None,
            init: None,
        }
    }
}

impl BkdeConfig {
    /// Checks the run configuration and the starting model against each other: what
    /// [`Bkde::new`] refuses, before any data is drawn.
    pub fn check(&self) -> Result<()> {
        let config = &self.run;
        config.check()?;
        if self.init.is_none() && config.pretrain.epochs == 0 {
            return Err(Error::invalid(
                "pretrain.epochs",
                0,
                "at least 1 (KDE needs pretrained observables, paper §IV), or a starting model (--init-model)",
            ));
        }
        if let Some(init) = &self.init {
            let d = config.system.build(config.system_options())?.dim();
            if init.state_dim() != d || init.hidden() != config.hidden {
                return Err(Error::Config(format!(
                    "the starting model is {} -> {:?}, the configuration asks for {d} -> {:?}",
                    init.state_dim(),
                    init.hidden(),
                    config.hidden
                )));
            }
        }
        Ok(())
    }
}

/// Everything a run produced. A run stopped by a guard still returns one, with
/// `failure` set and the last good model.
pub struct BkdeRun {
    pub config: RunConfig,
    /// The device of sampling, flow map and reductions.
    pub compute_device: String,
    /// Their precision (f64 on the CPU; the GPU kernels', `--gpu-precision`).
    pub compute_precision: crate::backend::gpu::precision::Precision,
    /// The device burn trained on.
    pub train_device: String,
    pub state_names: Vec<String>,
    pub system_params: serde_json::Value,
    pub substeps: usize,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from.
    pub data: crate::data::DataSource,
    /// The QMC sample states (row-major), for the histogram.
    pub samples: Vec<f64>,
    pub history: Vec<EpochRecord>,
    /// The swap at the end of pretraining.
    pub swap: Option<KdeEvent>,
    /// Recomputes during B-KDE.
    pub rekdes: Vec<KdeEvent>,
    /// The swap's factor solved at each cut-off of
    /// [`crate::encoder::trainer::rcond_sweep`].
    pub rcond_sweep: Vec<RcondPoint>,
    /// The singular values of the swap's `Z / √N`.
    pub swap_singular_values: Vec<f64>,
    /// Global epoch of the (encoder, A) kept as B-KDE.
    pub bkde_epoch: Option<usize>,
    /// Variable-projection B-KDE, when it ran.
    pub varpro: Option<VarproReport>,
    pub methods: Vec<Method>,
    /// The equilibrium predictor `x̂_t = x_eq` ([`crate::fit::eval::equilibrium_mae`]), when
    /// the system knows its rest state.
    pub equilibrium: Option<(Vec<f64>, ErrorStats)>,
    /// How the EDMD baseline's `A` was solved.
    pub edmd: Option<Diagnostics>,
    /// The KDE step's replicates (`replicates` > 1): the mean ± standard error of its
    /// headline numbers over R randomisations of the sampler.
    pub kde_replicates: Option<super::replicates::Replicates>,
    pub validation: Trajectories,
    pub timings: Timings,
    /// The network to save (encoder + the kept A, f32), and its f64 host copy with the
    /// kept `A` in f64 (`predict` uses this one).
    pub network: Network,
    pub model: HostEncoder,
    /// Why the run stopped early, if it did.
    pub failure: Option<Failure>,
}

impl BkdeRun {
    /// The evaluated method `kind`, if the run got that far.
    pub fn method(&self, kind: MethodKind) -> Option<&Method> {
        self.methods.iter().find(|m| m.kind == kind)
    }

    /// What the user should know about the run's fits (printed, and in `metrics.json`):
    /// each distinct warning of the swap, the recomputes and the EDMD baseline, once.
    pub fn warnings(&self) -> Vec<String> {
        let fits = self
            .swap
            .iter()
            .map(|e| ("KDE", &e.diagnostics))
            .chain(
                self.rekdes
                    .iter()
                    .map(|e| ("B-KDE recompute", &e.diagnostics)),
            )
            .chain(self.edmd.iter().map(|d| ("EDMD baseline", d)));
        let mut out: Vec<String> = self.data.warnings();
        for (what, d) in fits {
            for w in d.warnings() {
                let w = format!("{what}: {w}");
                if !out.contains(&w) {
                    out.push(w);
                }
            }
        }
        out
    }

    /// Steps the summaries report: [`super::summary_steps`] of the evaluation horizon and
    /// the last step of the validation pairs (the pendulum's step 101).
    pub fn summary_steps(&self) -> Vec<usize> {
        let mut s = super::summary_steps(self.validation.n_states());
        let v = self.config.validation.steps;
        if v < self.validation.n_states() && !s.contains(&v) {
            s.push(v);
            s.sort_unstable();
        }
        s
    }

    /// The method the saved model is: B-KDE's pair, else KDE's, else pretraining's.
    pub fn saved_method(&self) -> MethodKind {
        [MethodKind::Bkde, MethodKind::Kde]
            .into_iter()
            .find(|&k| self.method(k).is_some())
            .unwrap_or(MethodKind::Pretrain)
    }
}

/// What variable-projection B-KDE did (`metrics.json` `varpro`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct VarproReport {
    pub optimizer: crate::config::Optimizer,
    pub objective: crate::config::Objective,
    /// The objective `J` and its value on the validation pairs at the start (the pair
    /// B-KDE started from) and at the kept step.
    pub start_value: f64,
    pub start_validation: f64,
    pub best_step: usize,
    pub best_validation: f64,
    pub steps: usize,
    pub stop: StopReason,
    /// Every accepted step: `J`, its validation value, the largest parameter change, the
    /// evaluations of `J` it took (line search), seconds.
    pub records: Vec<StepRecord>,
}

/// The data of a run: the system, the QMC pairs, the validation truth.
pub struct BkdeData {
    pub setup: Setup,
    pub pairs: QmcPairs,
    /// Integrated to the evaluation horizon.
    pub validation: Trajectories,
    /// Its first `validation.steps` steps: what training validates on.
    pub validation_pairs: Trajectories,
    /// Seconds of the sampling, the flow map and the validation truth.
    pub timings: Timings,
}

impl BkdeData {
    /// The QMC set of `config` and its flow map on the environment's device, and the
    /// validation truth from the given states or the configuration's seeded draw.
    pub fn prepare(job: &BkdeConfig, env: &Env) -> Result<Self> {
        // The whole job: a starting model that does not fit is refused before any data.
        job.check()?;
        let (config, compute, progress) = (&job.run, env.compute, env.progress);
        let setup = Setup::of(
            &config.system,
            config.system_options(),
            config.substeps,
            config.integrator,
        )?;
        let d = setup.sys.dim();
        let mut timings = Timings::default();
        let pairs = match &config.data {
            None => qmc_pairs(
                compute,
                setup.sys.as_ref(),
                &setup.integrator,
                &config.sampler,
                config.samples()?,
                config.halton_start,
                progress,
                &mut timings,
            )?,
            Some(file) => QmcPairs::from_file(file, setup.sys.as_ref(), progress, &mut timings)?,
        };
        let t = Instant::now();
        progress.begin("validation trajectories", None);
        let spec = match (
            job.validation_states.clone(),
            &config.validation.trajectories,
        ) {
            (Some(_), Some(path)) => {
                return Err(Error::Conflict {
                    given: format!(
                    "validation initial states and validation trajectories ({}) were both given",
                    path.display()
                ),
                    expected: "give one".into(),
                })
            }
            (Some(s), None) => Validation::states(s, d)?,
            (None, Some(path)) => Validation::trajectories(path, setup.sys.as_ref())?,
            (None, None) => Validation::Seeded {
                count: config.validation.count,
                seed: config.validation.seed,
            },
        };
        let validation = validation_truth(&setup, &spec, config.validation.horizon())?;
        let validation_pairs = validation.head(config.validation.steps + 1);
        progress.finish();
        timings.validation_s = t.elapsed().as_secs_f64();
        Ok(Self {
            setup,
            pairs,
            validation,
            validation_pairs,
            timings,
        })
    }
}

/// The (encoder, `A_KDE`) pair kept as the run's model.
struct Kept {
    /// With `A_KDE` in its linear layer (f32).
    network: Network,
    /// Its f64 host copy with `A_KDE` in f64.
    host: HostEncoder,
    /// Training one-step state MSE (f64).
    state_mse: f64,
    /// Global epoch after which it was computed.
    epoch: usize,
    /// The least-squares problem `A_KDE` was solved from (the stable variants' objective).
    factor: Factor,
}

/// What a training phase says: go on, or stop the training with a [`Failure`].
pub type Flow = ControlFlow<Failure>;

/// Algorithm 1 between its phases, on the data of a [`BkdeData`].
pub struct Bkde<'a> {
    config: &'a RunConfig,
    compute: &'a dyn Compute,
    data: &'a BkdeData,
    trainer: Trainer<'a>,
    train_device: String,
    timings: Timings,
    /// The host copy of the network at the end of pretraining, and the epochs it had.
    pretrained: Option<HostEncoder>,
    pre_epochs: usize,
    swap: Option<KdeEvent>,
    rcond_sweep: Vec<RcondPoint>,
    swap_singular_values: Vec<f64>,
    /// `A_KDE` of the swap and its factor.
    kde: Option<(nalgebra::DMatrix<f64>, Factor)>,
    rekdes: Vec<KdeEvent>,
    kept: Option<Kept>,
    varpro: Option<VarproReport>,
    methods: Vec<Method>,
    edmd: Option<Diagnostics>,
    /// The KDE step's replicates (`replicates` > 1).
    kde_replicates: Option<super::replicates::Replicates>,
    failure: Option<Failure>,
}

impl<'a> Bkde<'a> {
    /// A fresh network (or the encoder and `A` of the configuration's `init`) with its
    /// trainer on the environment's training device. Bad configuration is an error here,
    /// before any training.
    pub fn new(job: &'a BkdeConfig, data: &'a BkdeData, env: &'a Env<'a>) -> Result<Self> {
        job.check()?;
        let (config, compute, train) = (&job.run, env.compute, &env.train);
        let native = match config.trainer {
            TrainerKind::Auto => !train.gpu,
            TrainerKind::Native => {
                if train.gpu {
                    return Err(Error::invalid(
                        "trainer",
                        "native",
                        "burn on a GPU (the native trainer is the CPU's; use --device cpu)",
                    ));
                }
                true
            }
            TrainerKind::Burn => false,
        };
        let rows = data.pairs.pairs.len();
        let batch = match config.batch_size {
            0 => rows,
            b => b.min(rows),
        };
        crate::encoder::trainer::check_training_fits(
            data.setup.sys.dim(),
            &config.hidden,
            batch,
            native,
        )?;
        let mut trainer = Trainer::new(
            config.trainer_options(),
            compute,
            data.setup.sys.as_ref(),
            &data.setup.integrator,
            &data.pairs,
            &data.validation_pairs,
            &train.device,
            native,
        )?;
        if let Some(init) = &job.init {
            trainer.load(init)?;
        }
        let train_device = if native {
            format!(
                "native f32 MLP trainer, faer ({} threads)",
                rayon::current_num_threads()
            )
        } else {
            train.name.clone()
        };
        Ok(Self {
            config,
            compute,
            data,
            trainer,
            train_device,
            timings: data.timings.clone(),
            pretrained: None,
            pre_epochs: 0,
            swap: None,
            rcond_sweep: Vec::new(),
            swap_singular_values: Vec::new(),
            kde: None,
            rekdes: Vec::new(),
            kept: None,
            varpro: None,
            methods: Vec::new(),
            edmd: None,
            kde_replicates: None,
            failure: None,
        })
    }

    /// Every training phase in Algorithm 1's order, up to the first that a guard stops
    /// (its failure is kept for [`Bkde::finish`]).
    pub fn train(&mut self, progress: &dyn Progress) -> Result<()> {
        let phases: [fn(&mut Self, &dyn Progress) -> Result<Flow>; 4] = [
            Self::pretrain,
            Self::swap,
            Self::bootstrap,
            Self::variable_projection,
        ];
        for phase in phases {
            if let ControlFlow::Break(failure) = phase(self, progress)? {
                self.failure = Some(failure);
                break;
            }
        }
        Ok(())
    }

    /// Pretraining (Eq. 15 with the linear layer trained too). A non-finite loss stops it
    /// with the network of the epoch before. Either way the host copy of the network at
    /// its end is what the later phases start from.
    pub fn pretrain(&mut self, progress: &dyn Progress) -> Result<Flow> {
        let t = Instant::now();
        let epochs = self.config.pretrain.epochs;
        progress.begin("pretraining", Some(epochs as u64));
        let mut flow = Flow::Continue(());
        for e in 0..epochs {
            let Some(rec) = self.trainer.pretrain_epoch(e)? else {
                flow = Flow::Break(Failure::NonFiniteLoss {
                    phase: Phase::Pretrain,
                    epoch: e + 1,
                });
                break;
            };
            progress.advance(e as u64 + 1);
            progress.message(&format!(
                "loss {:.3e}, state MSE {:.3e}",
                rec.loss, rec.train_state_mse
            ));
        }
        progress.finish();
        self.timings.pretrain_s = t.elapsed().as_secs_f64();
        self.pretrained = Some(self.trainer.network().to_host()?);
        self.pre_epochs = self.trainer.history().len();
        Ok(flow)
    }

    /// The swap (Algorithm 1, lines 8–10): `A_KDE` of the pretrained observables, frozen
    /// into the network unless its spectral radius exceeds the guard.
    pub fn swap(&mut self, progress: &dyn Progress) -> Result<Flow> {
        let pretrained = self.pretrained()?.clone();
        progress.begin(
            &format!("KDE swap: reduce, solve A ({})", self.config.solver),
            None,
        );
        let (solved, sweep) = self.trainer.swap(&pretrained, &mut self.timings)?;
        progress.finish();
        self.rcond_sweep = sweep;
        let k = solved.koopman;
        self.swap_singular_values = k.singular_values.clone();
        let ev = &solved.event;
        log::info!(
            "KDE swap ({}): state MSE {:.3e} -> {:.3e}, cond(Z) {:.2e}, rank {}/{}, spectral radius {:.6}",
            self.config.solver,
            ev.state_mse_before,
            ev.state_mse_after,
            k.diagnostics.cond_z,
            k.diagnostics.rank,
            k.diagnostics.n_observables,
            k.diagnostics.spectral_radius
        );
        let state_after = ev.state_mse_after;
        self.swap = Some(solved.event);
        let radius = k.diagnostics.spectral_radius;
        let limit = self.config.guards.max_spectral_radius;
        if radius > limit {
            return Ok(Flow::Break(Failure::SwapDiverging {
                spectral_radius: radius,
                limit,
            }));
        }
        self.trainer.freeze(&k.a)?;
        let mut host = pretrained;
        host.a = k.a.clone();
        self.kept = Some(Kept {
            network: self.trainer.network().clone(),
            host,
            state_mse: state_after,
            epoch: self.pre_epochs,
            factor: solved.factor.clone(),
        });
        self.kde = Some((k.a, solved.factor));
        Ok(Flow::Continue(()))
    }

    /// B-KDE training (Algorithm 1, lines 5–17 of the training process): epochs of the
    /// encoder with `A` frozen, `A_KDE` recomputed on the schedule; the pair of the last
    /// recompute (or the best, `rekde.keep_best`) is kept.
    pub fn bootstrap(&mut self, progress: &dyn Progress) -> Result<Flow> {
        let t = Instant::now();
        let flow = self.bootstrap_epochs(progress);
        self.timings.bkde_s = t.elapsed().as_secs_f64();
        flow
    }

    fn bootstrap_epochs(&mut self, progress: &dyn Progress) -> Result<Flow> {
        let epochs = self.config.bkde.epochs;
        if epochs == 0 {
            return Ok(Flow::Continue(()));
        }
        let pre_epochs = self.pre_epochs;
        let limit = self.config.guards.max_spectral_radius;
        self.trainer.begin_bkde();
        let mut schedule = Schedule::new(&self.config.rekde, epochs);
        progress.begin("B-KDE training", Some(epochs as u64));
        for e in 0..epochs {
            let Some(rec) = self.trainer.step(e)? else {
                progress.finish();
                return Ok(Flow::Break(Failure::NonFiniteLoss {
                    phase: Phase::Bkde,
                    epoch: e + 1,
                }));
            };
            let epoch = e + 1;
            let due = schedule.due(epoch, rec.train_state_mse);
            if due {
                let (mut host, solved) = self.trainer.recompute(&mut self.timings)?;
                let mut event = solved.event;
                event.epoch = pre_epochs + epoch;
                let k = solved.koopman;
                let state_after = event.state_mse_after;
                self.rekdes.push(event);
                let radius = k.diagnostics.spectral_radius;
                if radius > limit || !state_after.is_finite() {
                    self.trainer.record(rec, true)?;
                    progress.finish();
                    return Ok(Flow::Break(Failure::RecomputeDiverging {
                        epoch,
                        spectral_radius: radius,
                        state_mse: state_after,
                    }));
                }
                self.trainer.freeze(&k.a)?;
                let better = self
                    .kept
                    .as_ref()
                    .is_none_or(|kp| state_after < kp.state_mse);
                if !self.config.rekde.keep_best || better {
                    host.a = k.a;
                    self.kept = Some(Kept {
                        network: self.trainer.network().clone(),
                        host,
                        state_mse: state_after,
                        epoch: pre_epochs + epoch,
                        factor: solved.factor,
                    });
                }
            }
            let rec = self.trainer.record(rec, due)?;
            progress.advance(epoch as u64);
            progress.message(&format!(
                "loss {:.3e}, state MSE {:.3e}",
                rec.loss, rec.train_state_mse
            ));
        }
        progress.finish();
        Ok(Flow::Continue(()))
    }

    /// Variable-projection B-KDE from the kept pair (`varpro.steps > 0`): its best step
    /// becomes the kept pair unless the guard refuses its `A*`.
    pub fn variable_projection(&mut self, progress: &dyn Progress) -> Result<Flow> {
        if self.config.varpro.steps == 0 {
            return Ok(Flow::Continue(()));
        }
        let Some(start) = self.kept.as_ref().map(|k| k.host.clone()) else {
            return Ok(Flow::Continue(()));
        };
        let out = self.trainer.varpro(&start, progress, &mut self.timings)?;
        let base = self.trainer.history().len() - out.records.len();
        let best = out.best;
        let radius = best.koopman.diagnostics.spectral_radius;
        log::info!(
            "variable-projection B-KDE: kept step {} of {} ({:?}), validation {:.3e} -> {:.3e}, spectral radius {radius:.6}",
            out.best_step,
            out.records.len(),
            out.stop,
            out.start_validation,
            out.best_validation
        );
        let v = &self.config.varpro;
        self.varpro = Some(VarproReport {
            optimizer: v.optimizer,
            objective: v.objective,
            start_value: out.start_value,
            start_validation: out.start_validation,
            best_step: out.best_step,
            best_validation: out.best_validation,
            steps: out.records.len(),
            stop: out.stop,
            records: out.records,
        });
        if radius > self.config.guards.max_spectral_radius {
            return Ok(Flow::Break(Failure::VarproDiverging {
                step: out.best_step,
                spectral_radius: radius,
            }));
        }
        if out.best_step > 0 {
            self.kept = Some(Kept {
                network: self.trainer.network().clone(),
                state_mse: best.koopman.diagnostics.train.state_mse,
                epoch: base + out.best_step,
                host: best.host,
                factor: best.factor,
            });
        }
        Ok(Flow::Continue(()))
    }

    /// Pretraining, KDE and B-KDE on the validation trajectories (every method the run got
    /// to), with the training errors the swap and the recomputes measured.
    pub fn evaluate(&mut self, progress: &dyn Progress) -> Result<()> {
        let t = Instant::now();
        progress.begin("evaluation rollouts", None);
        let truth = Truth::autonomous(&self.data.validation);
        let pretrained = self.pretrained()?;
        // Only a run stopped before the swap has to measure the pretrained model's error.
        let pretrain_mse = match &self.swap {
            Some(s) => s.state_mse_before,
            None => {
                let p = &self.data.pairs.pairs;
                one_step_errors(pretrained, &pretrained.a, &p.x, &p.fx)?.1
            }
        };
        let mut methods = vec![evaluate(
            MethodKind::Pretrain,
            pretrained,
            &pretrained.a,
            None,
            pretrain_mse,
            truth,
        )?];
        if let (Some((a, _)), Some(s)) = (&self.kde, &self.swap) {
            methods.push(evaluate(
                MethodKind::Kde,
                pretrained,
                a,
                None,
                s.state_mse_after,
                truth,
            )?);
        }
        if let Some(k) = self.bootstrapped() {
            methods.push(evaluate(
                MethodKind::Bkde,
                &k.host,
                &k.host.a,
                None,
                k.state_mse,
                truth,
            )?);
        }
        self.methods = methods;
        progress.finish();
        self.timings.evaluate_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// The stable variant (`stabilize`) of KDE's and B-KDE's `A`, each on its own factor,
    /// evaluated beside it.
    pub fn stabilise(&mut self, progress: &dyn Progress) -> Result<()> {
        let opts = self.config.stabilize;
        let t = Instant::now();
        progress.begin("stable variants", None);
        let truth = &self.data.validation;
        let pretrained = self.pretrained()?.clone();
        let kept = self
            .bootstrapped()
            .map(|k| (k.host.clone(), k.factor.clone()));
        for m in &mut self.methods {
            match (m.kind, &self.kde, &kept) {
                (MethodKind::Kde, Some((_, factor)), _) => {
                    evaluate_stable(m, &pretrained, factor, opts, truth)?
                }
                (MethodKind::Bkde, _, Some((host, factor))) => {
                    evaluate_stable(m, host, factor, opts, truth)?
                }
                _ => {}
            }
        }
        progress.finish();
        self.timings.evaluate_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// The EDMD-RBF baseline (`edmd.rbf > 0` centres) on the same pairs, solved the same
    /// way, evaluated and stabilised as the learned methods are.
    pub fn edmd_baseline(&mut self, progress: &dyn Progress) -> Result<()> {
        let c = self.config;
        if c.edmd.rbf == 0 {
            return Ok(());
        }
        let t = Instant::now();
        progress.begin("EDMD-RBF baseline", None);
        let setup = &self.data.setup;
        let rbf = RbfSpec {
            count: c.edmd.rbf,
            width: RbfWidth::Spacing(c.edmd.width_factor),
            ..RbfSpec::halton(c.edmd.rbf)
        }
        .build(setup.sys.as_ref())?;
        let fit = crate::fit::fit(
            self.compute,
            setup.sys.as_ref(),
            &setup.integrator,
            &rbf,
            self.data.pairs.fit_data(),
            c.kde_options(),
            &Silent,
            &mut self.timings,
        )?;
        let k = fit.koopman;
        let truth = &self.data.validation;
        let mut m = evaluate(
            MethodKind::Edmd,
            &rbf,
            &k.a,
            None,
            k.diagnostics.train.state_mse,
            Truth::autonomous(truth),
        )?;
        evaluate_stable(&mut m, &rbf, &fit.factor, c.stabilize, truth)?;
        self.methods.push(m);
        self.edmd = Some(k.diagnostics);
        progress.finish();
        self.timings.edmd_s = t.elapsed().as_secs_f64();
        Ok(())
    }

    /// The KDE step's replicates (`replicates` > 1): `A` fitted again with the pretrained
    /// encoder fixed on R randomisations of the sampler (replicate 0 the run's own pairs),
    /// each evaluated on the run's validation trajectories, as `bkde edmd --observables RUN
    /// --replicates R` does (it is that fit, on the encoder in memory).
    pub fn kde_replicates(&mut self, progress: &dyn Progress) -> Result<()> {
        let c = self.config;
        if c.replicates <= 1 || self.swap.is_none() {
            return Ok(());
        }
        let t = Instant::now();
        let encoder = self.pretrained()?.clone();
        let mut e = super::edmd::EdmdConfig::new(c.system.clone());
        e.system_options = c.system_options();
        e.substeps = c.substeps;
        e.integrator = c.integrator;
        e.samples = c.samples()?;
        e.halton_start = c.halton_start;
        e.sampler = c.sampler;
        e.replicates = c.replicates;
        e.kde = c.kde_options();
        e.dictionary = super::DictionarySpec::Saved(super::SavedObservables {
            path: "the run's pretrained encoder".into(),
            method: "kde".into(),
            dictionary: std::sync::Arc::new(crate::observables::dictionary::Dictionary::Encoder(
                encoder,
            )),
        });
        let truth = self.data.validation.clone();
        e.steps = Some(truth.n_states() - 1);
        e.validation = super::Validation::Trajectories {
            path: "the run's validation trajectories".into(),
            count: truth.n_traj(),
            steps: truth.n_states() - 1,
            truth,
        };
        let env = super::Env::new(self.compute).with_progress(progress);
        self.kde_replicates = super::edmd::run(&e, &env)?.replicates;
        self.timings.kde_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// The run's record: the kept model (else the network as it ended, with the pretrained
    /// host copy), the history, every event and method.
    pub fn finish(self) -> Result<BkdeRun> {
        let data = self.data;
        let pretrained = self.pretrained()?.clone();
        let bkde_epoch = self.kept.as_ref().map(|k| k.epoch);
        let last_network = self.trainer.network().clone();
        let history = self.trainer.into_history();
        let mut timings = self.timings;
        timings.pretrain_epoch_mean_s = mean_seconds(&history, Phase::Pretrain);
        timings.bkde_epoch_mean_s = mean_seconds(&history, Phase::Bkde);
        let (network, model) = match self.kept {
            Some(k) => (k.network, k.host),
            None => (last_network, pretrained),
        };
        let equilibrium = match data.setup.sys.equilibrium() {
            Some(x_eq) => {
                let stats = crate::fit::eval::equilibrium_mae(&x_eq, &data.validation)?;
                Some((x_eq, stats))
            }
            None => None,
        };
        Ok(BkdeRun {
            config: self.config.clone(),
            compute_device: self.compute.name(),
            compute_precision: self.compute.precision(),
            train_device: self.train_device,
            state_names: data.setup.state_names(),
            system_params: data.setup.sys.params(),
            substeps: data.setup.integrator.substeps(),
            n_samples: data.pairs.pairs.len(),
            raw_count: data.pairs.raw_count,
            data: data.pairs.source.clone(),
            samples: data.pairs.pairs.x.clone(),
            history,
            swap: self.swap,
            rekdes: self.rekdes,
            rcond_sweep: self.rcond_sweep,
            swap_singular_values: self.swap_singular_values,
            bkde_epoch,
            varpro: self.varpro,
            methods: self.methods,
            equilibrium,
            edmd: self.edmd,
            kde_replicates: self.kde_replicates,
            validation: data.validation.clone(),
            timings,
            network,
            model,
            failure: self.failure,
        })
    }

    /// The host copy of the pretrained network ([`Bkde::pretrain`] makes it).
    fn pretrained(&self) -> Result<&HostEncoder> {
        self.pretrained
            .as_ref()
            .ok_or_else(|| Error::Config("B-KDE phases before pretraining".into()))
    }

    /// The kept pair, when B-KDE made one (a recompute or variable projection ran).
    fn bootstrapped(&self) -> Option<&Kept> {
        self.kept
            .as_ref()
            .filter(|_| !self.rekdes.is_empty() || self.varpro.is_some())
    }
}

fn mean_seconds(history: &[EpochRecord], phase: Phase) -> f64 {
    let s: Vec<f64> = history
        .iter()
        .filter(|h| h.phase == phase)
        .map(|h| h.seconds)
        .collect();
    if s.is_empty() {
        0.0
    } else {
        s.iter().sum::<f64>() / s.len() as f64
    }
}

/// Runs Algorithm 1 end to end: the data, every training phase, the evaluation, the stable
/// variants and the EDMD baseline. `config.init` starts from a saved model's encoder and
/// `A` instead of a fresh network. Bad configuration and failures before training are
/// errors; a guard that stops training returns the run so far with `failure` set.
pub fn run(config: &BkdeConfig, env: &Env) -> Result<BkdeRun> {
    let progress = env.progress;
    let data = BkdeData::prepare(config, env)?;
    let mut bkde = Bkde::new(config, &data, env)?;
    bkde.train(progress)?;
    bkde.evaluate(progress)?;
    bkde.stabilise(progress)?;
    bkde.edmd_baseline(progress)?;
    bkde.kde_replicates(progress)?;
    bkde.finish()
}

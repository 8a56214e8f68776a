//! `bkde run` end to end: the pipeline's data and validation truth, the [`Trainer`]'s
//! phases in Algorithm 1's order, and the evaluation of every method (pretrain, KDE,
//! B-KDE, the EDMD-RBF baseline fitted on the same pairs with the same solver).

use std::time::Instant;

use burn::prelude::*;

use super::config::{RunConfig, TrainerKind};
use super::network::{HostEncoder, Network};
use super::train::{one_step_errors, EpochRecord, KdeEvent, Phase, RcondPoint, Schedule, Trainer};
use super::varpro::{StepRecord, StopReason};
use crate::compute::Compute;
use crate::error::{Error, Result};
use crate::kde::{Diagnostics, Factor};
use crate::observables::{Observables, RbfWidth};
use crate::pipeline::{
    self, evaluate, evaluate_stable, qmc_pairs, validation_truth, Method, MethodKind, RbfSpec,
    Setup, Timings, Validation,
};
use crate::progress::{Progress, Silent};
use crate::trajectory::Trajectories;

/// Everything a run produced. A run stopped by a guard still returns one, with
/// `failure` set and the last good model.
pub struct BkdeRun {
    pub config: RunConfig,
    /// The device of sampling, flow map and reductions.
    pub compute_device: String,
    /// The device burn trained on.
    pub train_device: String,
    pub state_names: Vec<String>,
    pub system_params: serde_json::Value,
    pub substeps: usize,
    pub n_samples: usize,
    pub raw_count: u64,
    /// The QMC sample states (row-major), for the histogram.
    pub samples: Vec<f64>,
    pub history: Vec<EpochRecord>,
    /// The swap at the end of pretraining.
    pub swap: Option<KdeEvent>,
    /// Recomputes during B-KDE.
    pub rekdes: Vec<KdeEvent>,
    /// The swap's factor solved at each cut-off of [`super::train::rcond_sweep`].
    pub rcond_sweep: Vec<RcondPoint>,
    /// The singular values of the swap's `Z / √N`.
    pub swap_singular_values: Vec<f64>,
    /// Global epoch of the (encoder, A) kept as B-KDE.
    pub bkde_epoch: Option<usize>,
    /// Variable-projection B-KDE, when it ran.
    pub varpro: Option<VarproReport>,
    pub methods: Vec<Method>,
    /// The equilibrium predictor `x̂_t = x_eq` ([`crate::eval::equilibrium_mae`]), when
    /// the system knows its rest state.
    pub equilibrium: Option<(Vec<f64>, crate::eval::ErrorStats)>,
    /// How the EDMD baseline's `A` was solved.
    pub edmd: Option<Diagnostics>,
    pub validation: Trajectories,
    pub timings: Timings,
    /// The network to save (encoder + the kept A, f32), and its f64 host copy with the
    /// kept `A` in f64 (`predict` uses this one).
    pub network: Network,
    pub model: HostEncoder,
    /// Why the run stopped early, if it did.
    pub failure: Option<String>,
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
        let mut out: Vec<String> = Vec::new();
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

    /// Steps the summaries report: [`pipeline::summary_steps`] of the evaluation horizon
    /// and the last step of the validation pairs (the pendulum's step 101).
    pub fn summary_steps(&self) -> Vec<usize> {
        let mut s = pipeline::summary_steps(self.validation.n_states());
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
    pub optimizer: super::varpro::Optimizer,
    pub objective: super::varpro::Objective,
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

/// Where a run trains: the burn device, its name for the reports, and whether it is a GPU.
#[derive(Debug, Clone)]
pub struct TrainDevice {
    pub device: Device,
    pub name: String,
    pub gpu: bool,
}

impl TrainDevice {
    /// burn's flex backend on the CPU.
    pub fn cpu() -> Self {
        Self {
            device: Device::flex(),
            name: format!("burn flex, f32 ({} threads)", rayon::current_num_threads()),
            gpu: false,
        }
    }
}

/// The burn device of a run: wgpu on the GPU context's own device when there is one,
/// else flex on the CPU.
pub fn burn_device(gpu: Option<&crate::gpu::GpuContext>) -> Result<TrainDevice> {
    match gpu {
        Some(ctx) => {
            let (instance, adapter, device, queue, backend) = ctx.setup_parts();
            let dev = Device::wgpu_options()
                .setup(burn::backend::wgpu::WgpuSetup {
                    instance,
                    adapter,
                    device,
                    queue,
                    backend,
                })
                .init()
                .map_err(|e| Error::Gpu(format!("burn could not use the adapter: {e:?}")))?;
            Ok(TrainDevice {
                device: dev,
                name: format!("burn wgpu, f32 ({})", ctx.summary()),
                gpu: true,
            })
        }
        None => Ok(TrainDevice::cpu()),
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

/// Runs Algorithm 1 end to end. Bad configuration and failures before training are
/// errors; a guard that stops training returns the run so far with `failure` set.
pub fn run(
    config: &RunConfig,
    compute: &dyn Compute,
    train: &TrainDevice,
    val_states: Option<Vec<f64>>,
    progress: &dyn Progress,
) -> Result<BkdeRun> {
    run_from(config, compute, train, val_states, None, progress)
}

/// [`run`] from the encoder (and `A`) of `init` instead of a fresh network: the
/// `pretrain.epochs` epochs (0 allowed) continue from it, and the swap, B-KDE and the
/// evaluation follow as always. `bkde run --init-model DIR` (a saved model's encoder:
/// one pretraining serves several B-KDE studies).
pub fn run_from(
    config: &RunConfig,
    compute: &dyn Compute,
    train: &TrainDevice,
    val_states: Option<Vec<f64>>,
    init: Option<&HostEncoder>,
    progress: &dyn Progress,
) -> Result<BkdeRun> {
    config.validate()?;
    if init.is_none() && config.pretrain.epochs == 0 {
        return Err(Error::invalid(
            "pretrain.epochs",
            0,
            "at least 1 (KDE needs pretrained observables, paper §IV), or a starting model (--init-model)",
        ));
    }
    let setup = Setup::new(config.system, config.system_options(), config.substeps)?;
    let d = setup.sys.dim();
    if let Some(init) = init {
        if init.state_dim() != d || init.hidden() != config.hidden {
            return Err(Error::Config(format!(
                "the starting model is {} -> {:?}, the configuration asks for {d} -> {:?}",
                init.state_dim(),
                init.hidden(),
                config.hidden
            )));
        }
    }
    let mut timings = Timings::default();

    // Data: the QMC set and its flow map; the validation truth in f64 on the CPU.
    let pairs = qmc_pairs(
        compute,
        &setup,
        config.samples()?,
        config.halton_start,
        progress,
        &mut timings,
    )?;
    let t = Instant::now();
    progress.begin("validation trajectories", None);
    let spec = match val_states {
        Some(s) => Validation::states(s, d)?,
        None => Validation::Seeded {
            count: config.validation.count,
            seed: config.validation.seed,
        },
    };
    // Integrated to the evaluation horizon; training sees the first `steps` steps.
    let validation = validation_truth(&setup, &spec, config.validation.horizon())?;
    let validation_pairs = validation.head(config.validation.steps + 1);
    progress.finish();
    timings.validation_s = t.elapsed().as_secs_f64();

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
    let mut trainer = Trainer::new(
        config,
        compute,
        &setup,
        &pairs,
        &validation_pairs,
        &train.device,
        native,
    )?;
    if let Some(init) = init {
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
    let mut failure = None;

    // Pretraining (Eq. 15 with the linear layer trained too).
    let t = Instant::now();
    progress.begin("pretraining", Some(config.pretrain.epochs as u64));
    for e in 0..config.pretrain.epochs {
        let Some(rec) = trainer.pretrain_epoch(e)? else {
            failure = Some(format!(
                "non-finite loss in pretraining epoch {}; kept the network of the epoch before (try a smaller pretrain.lr or a larger batch_size)",
                e + 1
            ));
            break;
        };
        progress.advance(e as u64 + 1);
        progress.message(&format!(
            "loss {:.3e}, state MSE {:.3e}",
            rec.loss, rec.train_state_mse
        ));
    }
    progress.finish();
    timings.pretrain_s = t.elapsed().as_secs_f64();
    let pre_epochs = trainer.history().len();

    let pretrained = trainer.network().to_host()?;
    let mut swap = None;
    let mut rcond_sweep = Vec::new();
    let mut swap_singular_values = Vec::new();
    let mut rekdes: Vec<KdeEvent> = Vec::new();
    let mut kept: Option<Kept> = None;
    let mut kde_a = None;

    if failure.is_none() {
        // The swap (Algorithm 1, lines 8-10).
        progress.begin(
            &format!("KDE swap: reduce, solve A ({})", config.solver),
            None,
        );
        let (solved, sweep) = trainer.swap(&pretrained, &mut timings)?;
        progress.finish();
        rcond_sweep = sweep;
        let swap_factor = solved.factor;
        let k = solved.koopman;
        swap_singular_values = k.singular_values.clone();
        let ev = &solved.event;
        log::info!(
            "KDE swap ({}): state MSE {:.3e} -> {:.3e}, cond(Z) {:.2e}, rank {}/{}, spectral radius {:.6}",
            config.solver,
            ev.state_mse_before,
            ev.state_mse_after,
            k.diagnostics.cond_z,
            k.diagnostics.rank,
            k.diagnostics.n_observables,
            k.diagnostics.spectral_radius
        );
        let state_after = ev.state_mse_after;
        swap = Some(solved.event);
        if k.diagnostics.spectral_radius > config.guards.max_spectral_radius {
            failure = Some(format!(
                "A_KDE at the swap is diverging: spectral radius {:.4} > guards.max_spectral_radius {} (pretrain longer, or raise rcond)",
                k.diagnostics.spectral_radius, config.guards.max_spectral_radius
            ));
        } else {
            trainer.freeze(&k.a)?;
            let mut host = pretrained.clone();
            host.a = k.a.clone();
            kept = Some(Kept {
                network: trainer.network().clone(),
                host,
                state_mse: state_after,
                epoch: pre_epochs,
                factor: swap_factor.clone(),
            });
            kde_a = Some((k.a, swap_factor));
        }
    }

    // B-KDE training (Algorithm 1, lines 5-17 of the training process).
    let t = Instant::now();
    if failure.is_none() && config.bkde.epochs > 0 {
        trainer.begin_bkde();
        let mut schedule = Schedule::new(&config.rekde, config.bkde.epochs);
        progress.begin("B-KDE training", Some(config.bkde.epochs as u64));
        for e in 0..config.bkde.epochs {
            let Some(rec) = trainer.step(e)? else {
                failure = Some(format!(
                    "non-finite loss in B-KDE epoch {}; kept the last good model (try a smaller bkde.lr)",
                    e + 1
                ));
                break;
            };
            let epoch = e + 1;
            let due = schedule.due(epoch, rec.train_state_mse);
            if due {
                let (mut host, solved) = trainer.recompute(&mut timings)?;
                let mut event = solved.event;
                event.epoch = pre_epochs + epoch;
                let k = solved.koopman;
                let factor = solved.factor;
                let state_after = event.state_mse_after;
                rekdes.push(event);
                if k.diagnostics.spectral_radius > config.guards.max_spectral_radius
                    || !state_after.is_finite()
                {
                    failure = Some(format!(
                        "A_KDE recomputed after B-KDE epoch {epoch} is diverging (spectral radius {:.4}, state MSE {state_after:.3e}); kept the last good model",
                        k.diagnostics.spectral_radius
                    ));
                    trainer.record(rec, true)?;
                    break;
                }
                trainer.freeze(&k.a)?;
                let better = kept.as_ref().is_none_or(|kp| state_after < kp.state_mse);
                if !config.rekde.keep_best || better {
                    host.a = k.a;
                    kept = Some(Kept {
                        network: trainer.network().clone(),
                        host,
                        state_mse: state_after,
                        epoch: pre_epochs + epoch,
                        factor,
                    });
                }
            }
            let rec = trainer.record(rec, due)?;
            progress.advance(epoch as u64);
            progress.message(&format!(
                "loss {:.3e}, state MSE {:.3e}",
                rec.loss, rec.train_state_mse
            ));
        }
        progress.finish();
    }
    timings.bkde_s = t.elapsed().as_secs_f64();

    // Variable-projection B-KDE from the kept pair.
    let mut varpro = None;
    if failure.is_none() && config.varpro.steps > 0 {
        if let Some(start) = kept.as_ref() {
            let out = trainer.varpro(&start.host, progress, &mut timings)?;
            let base = trainer.history().len() - out.records.len();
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
            if radius > config.guards.max_spectral_radius {
                failure = Some(format!(
                    "A* of the kept variable-projection step {} is diverging (spectral radius {radius:.4} > guards.max_spectral_radius); kept the last good model",
                    out.best_step
                ));
            } else if out.best_step > 0 {
                kept = Some(Kept {
                    network: trainer.network().clone(),
                    state_mse: best.koopman.diagnostics.train.state_mse,
                    epoch: base + out.best_step,
                    host: best.host,
                    factor: best.factor,
                });
            }
            varpro = Some(VarproReport {
                optimizer: config.varpro.optimizer,
                objective: config.varpro.objective,
                start_value: out.start_value,
                start_validation: out.start_validation,
                best_step: out.best_step,
                best_validation: out.best_validation,
                steps: out.records.len(),
                stop: out.stop,
                records: out.records,
            });
        }
    }

    // Evaluation of every method on the same validation trajectories.
    let t = Instant::now();
    progress.begin("evaluation rollouts", None);
    // Training errors are the ones the swap and the recomputes measured; only a run
    // stopped before the swap has to measure the pretrained model's.
    let pretrain_mse = match &swap {
        Some(s) => s.state_mse_before,
        None => one_step_errors(&pretrained, &pretrained.a, &pairs.pairs.x, &pairs.pairs.fx)?.1,
    };
    let mut methods = vec![evaluate(
        MethodKind::Pretrain,
        &pretrained,
        &pretrained.a,
        pretrain_mse,
        &validation,
    )?];
    let stable = config.stabilize;
    if let (Some((a, factor)), Some(s)) = (&kde_a, &swap) {
        let mut m = evaluate(
            MethodKind::Kde,
            &pretrained,
            a,
            s.state_mse_after,
            &validation,
        )?;
        evaluate_stable(&mut m, &pretrained, factor, stable, &validation)?;
        methods.push(m);
    }
    let bkde_epoch = kept.as_ref().map(|k| k.epoch);
    if let Some(k) = kept
        .as_ref()
        .filter(|_| !rekdes.is_empty() || varpro.is_some())
    {
        let mut m = evaluate(
            MethodKind::Bkde,
            &k.host,
            &k.host.a,
            k.state_mse,
            &validation,
        )?;
        evaluate_stable(&mut m, &k.host, &k.factor, stable, &validation)?;
        methods.push(m);
    }
    progress.finish();
    timings.evaluate_s = t.elapsed().as_secs_f64();

    // The EDMD-RBF baseline on the same pairs, solved the same way.
    let mut edmd = None;
    if config.edmd.rbf > 0 {
        let t = Instant::now();
        progress.begin("EDMD-RBF baseline", None);
        let rbf = RbfSpec {
            count: config.edmd.rbf,
            centres: None,
            width: RbfWidth::Spacing(config.edmd.width_factor),
        }
        .build(setup.sys.as_ref())?;
        let fit = pipeline::fit(
            compute,
            &setup,
            &rbf,
            pairs.fit_data(),
            config.kde_options(),
            &Silent,
            &mut timings,
        )?;
        let k = fit.koopman;
        let mut m = evaluate(
            MethodKind::Edmd,
            &rbf,
            &k.a,
            k.diagnostics.train.state_mse,
            &validation,
        )?;
        evaluate_stable(&mut m, &rbf, &fit.factor, stable, &validation)?;
        methods.push(m);
        edmd = Some(k.diagnostics);
        progress.finish();
        timings.edmd_s = t.elapsed().as_secs_f64();
    }

    let equilibrium = match setup.sys.equilibrium() {
        Some(x_eq) => {
            let stats = crate::eval::equilibrium_mae(&x_eq, &validation)?;
            Some((x_eq, stats))
        }
        None => None,
    };
    let last_network = trainer.network().clone();
    let history = trainer.into_history();
    timings.pretrain_epoch_mean_s = mean_seconds(&history, Phase::Pretrain);
    timings.bkde_epoch_mean_s = mean_seconds(&history, Phase::Bkde);
    let (network, model) = match kept {
        Some(k) => (k.network, k.host),
        None => (last_network, pretrained.clone()),
    };
    Ok(BkdeRun {
        config: config.clone(),
        compute_device: compute.name(),
        train_device,
        state_names: setup.state_names(),
        system_params: setup.sys.params(),
        substeps: setup.integrator.substeps(),
        n_samples: pairs.pairs.len(),
        raw_count: pairs.raw_count,
        samples: pairs.pairs.x,
        history,
        swap,
        rekdes,
        rcond_sweep,
        swap_singular_values,
        bkde_epoch,
        varpro,
        methods,
        equilibrium,
        edmd,
        validation,
        timings,
        network,
        model,
        failure,
    })
}

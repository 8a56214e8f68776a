//! Algorithm 1: pretraining (Eq. 15), the KDE swap, B-KDE training with scheduled
//! recomputes of `A_KDE`, and the evaluation of every method on the same validation set.

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::Serialize;

use super::config::{Loss, PhaseConfig, RunConfig};
use super::network::{spectral_radius, HostEncoder, Network};
use crate::compute::{Compute, Cpu};
use crate::data::random_region_states;
use crate::error::{Error, Result};
use crate::eval::{mae, predict, ErrorStats, Rollout};
use crate::integrate::Integrator;
use crate::kde::{solve, Diagnostics, Gram, KdeOptions, Koopman};
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::progress::Progress;
use crate::sampling::{sample, SampleRequest};
use crate::trajectory::Trajectories;

/// Adam's epsilon: PyTorch's default (burn's is 1e-5), as in the reference runs.
pub const ADAM_EPSILON: f32 = 1e-8;

/// Training phase of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Pretrain,
    Bkde,
}

/// One epoch of the history (`metrics.json` `history`, `history.csv`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochRecord {
    /// 1-based over both phases.
    pub epoch: usize,
    pub phase: Phase,
    pub lr: f64,
    /// Mean of Eq. 15 (all `d+m` rows) over the epoch's mini-batches.
    pub loss: f64,
    /// Mean squared one-step error of the state rows over the epoch's mini-batches.
    pub train_state_mse: f64,
    /// Eq. 15 and the state-row MSE on the validation pairs after the epoch.
    pub val_loss: f64,
    pub val_state_mse: f64,
    pub seconds: f64,
    /// `A_KDE` was recomputed after this epoch.
    pub rekde: bool,
}

/// A KDE solve during the run: the swap or a recompute.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct KdeEvent {
    /// Global epoch after which it ran.
    pub epoch: usize,
    /// Training-set state MSE (f64) with the previous `A` and with the new `A_KDE`.
    pub state_mse_before: f64,
    pub state_mse_after: f64,
    /// Eq. 15 on the training set (f64) before and after.
    pub loss_before: f64,
    pub loss_after: f64,
    pub diagnostics: Diagnostics,
    pub seconds: f64,
}

/// A fitted method, evaluated.
#[derive(Debug, Clone)]
pub struct Method {
    /// `pretrain`, `kde`, `bkde` or `edmd`.
    pub name: &'static str,
    pub a: DMatrix<f64>,
    pub spectral_radius: f64,
    /// State-row MSE of one step on the training pairs (f64).
    pub train_state_mse: f64,
    /// MAE statistics per rollout, in [`Rollout::ALL`] order.
    pub mae: Vec<(Rollout, ErrorStats)>,
    /// Re-encoded predictions of the validation trajectories (for figures).
    pub prediction: Trajectories,
}

/// Wall-clock seconds of each part.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timings {
    pub sample_s: f64,
    pub flow_s: f64,
    pub validation_truth_s: f64,
    pub pretrain_s: f64,
    pub pretrain_epoch_mean_s: f64,
    pub bkde_s: f64,
    pub bkde_epoch_mean_s: f64,
    pub kde_s: f64,
    pub edmd_s: f64,
    pub evaluate_s: f64,
}

/// Everything a run produced. A run stopped by a guard still returns one, with
/// `failure` set and the last good model.
pub struct BkdeRun {
    pub config: RunConfig,
    /// The device of sampling, flow map and Gram reductions.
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
    /// The swap's Gram matrices solved at each of [`RCOND_SWEEP`].
    pub rcond_sweep: Vec<RcondPoint>,
    /// Global epoch of the (encoder, A) kept as B-KDE.
    pub bkde_epoch: Option<usize>,
    pub methods: Vec<Method>,
    pub validation: Trajectories,
    pub timings: Timings,
    /// The network to save (encoder + the kept A, f32), and its f64 host copy with the
    /// kept `A` in f64 (`predict` uses this one).
    pub network: Network,
    pub model: HostEncoder,
    /// Why the run stopped early, if it did.
    pub failure: Option<String>,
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
}

/// Training pairs (autodiff device) and validation pairs (plain device) as f32 tensors.
struct Data {
    x: Tensor<2>,
    fx: Tensor<2>,
    n: usize,
    val_x: Tensor<2>,
    val_fx: Tensor<2>,
}

/// The burn device of a run: wgpu on the GPU context's own device when there is one,
/// else flex on the CPU.
pub fn burn_device(gpu: Option<&crate::gpu::GpuContext>) -> Result<(Device, String)> {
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
            Ok((dev, format!("burn wgpu, f32 ({})", ctx.summary())))
        }
        None => Ok((
            Device::flex(),
            format!("burn flex, f32 ({} threads)", rayon::current_num_threads()),
        )),
    }
}

/// f64 one-step errors of `(encoder, a)` on pairs `(x, fx)`: (Eq. 15 loss, state MSE).
pub fn one_step_errors(
    enc: &HostEncoder,
    a: &DMatrix<f64>,
    x: &[f64],
    fx: &[f64],
) -> Result<(f64, f64)> {
    let (z, zf) = lift_pairs(enc, x, fx)?;
    Ok(residuals(&z, &zf, a, enc.state_dim()))
}

/// The lifted pairs `Z^T`, `Z'^T` (columns are samples).
fn lift_pairs(enc: &HostEncoder, x: &[f64], fx: &[f64]) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
    let (d, m) = (enc.state_dim(), enc.dim());
    let n = x.len() / d;
    let mut z = vec![0.0; n * m];
    let mut zf = vec![0.0; n * m];
    enc.lift_batch(x, &mut z)?;
    enc.lift_batch(fx, &mut zf)?;
    Ok((DMatrix::from_vec(m, n, z), DMatrix::from_vec(m, n, zf)))
}

/// (Eq. 15 loss, state-row MSE) of `A` on lifted pairs.
fn residuals(z: &DMatrix<f64>, zf: &DMatrix<f64>, a: &DMatrix<f64>, d: usize) -> (f64, f64) {
    let (m, n) = z.shape();
    let err = a * z - zf;
    let all = err.norm_squared();
    let state = err.rows(0, d).norm_squared();
    (all / (n * m) as f64, state / (n * d) as f64)
}

/// One point of the swap's sweep over the cut-off of `R^+`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RcondPoint {
    pub rcond: f64,
    pub rank: usize,
    pub spectral_radius: f64,
    /// One-step state MSE (f64) on the training pairs and on the validation pairs.
    pub train_state_mse: f64,
    pub val_state_mse: f64,
}

/// Cut-offs the swap reports besides the configured one.
pub const RCOND_SWEEP: [f64; 7] = [0.0, 1e-15, 1e-14, 1e-13, 1e-12, 1e-11, 1e-10];

/// One training epoch over shuffled mini-batches. Returns the updated network and the
/// epoch means of the loss and of the state-row MSE (a non-finite mean is the caller's
/// to handle).
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    mut net: Network,
    optim: &mut ModuleOptimizer,
    lr: f64,
    objective: Loss,
    data: &Data,
    batch: usize,
    order: &[i64],
    device: &Device,
) -> Result<(Network, f64, f64)> {
    let d = net.state_dim();
    let n = data.n;
    let perm = Tensor::<1, Int>::from_data(TensorData::new(order.to_vec(), [n]), device);
    let mut loss_sum: Option<Tensor<1>> = None;
    let mut state_sum: Option<Tensor<1>> = None;
    let mut start = 0;
    while start < n {
        let end = (start + batch).min(n);
        let rows = end - start;
        let idx = perm.clone().slice(start..end);
        let xb = data.x.clone().select(0, idx.clone());
        let fxb = data.fx.clone().select(0, idx);
        let z = net.lift(xb);
        let zn = net.lift(fxb);
        let diff = net.advance(z) - zn;
        let sq = diff.square();
        let loss = sq.clone().mean();
        let state = sq.slice([0..rows, 0..d]).mean();
        let weighted = loss.clone().detach() * (rows as f64);
        let weighted_state = state.clone().detach() * (rows as f64);
        let objective = match objective {
            Loss::Eq15 => loss,
            Loss::State => state,
        };
        loss_sum = Some(match loss_sum {
            Some(s) => s + weighted,
            None => weighted,
        });
        state_sum = Some(match state_sum {
            Some(s) => s + weighted_state,
            None => weighted_state,
        });
        let grads = GradientsParams::from_grads(objective.backward(), &net);
        net = optim.step(lr, net, grads);
        start = end;
    }
    let read = |t: Option<Tensor<1>>| -> Result<f64> {
        let t = t.ok_or_else(|| Error::EmptySampleSet("an epoch over no samples".into()))?;
        Ok(super::network::read_f32(t)?[0] as f64 / n as f64)
    };
    Ok((net, read(loss_sum)?, read(state_sum)?))
}

/// [`train_epoch`] with the non-finite guard: the trained network and its epoch means, or
/// the network from before the epoch and `None` when a mean is not finite.
#[allow(clippy::too_many_arguments)]
fn guarded_epoch(
    net: Network,
    optim: &mut ModuleOptimizer,
    lr: f64,
    phase: &PhaseConfig,
    data: &Data,
    batch: usize,
    order: &[i64],
    device: &Device,
) -> Result<(Network, Option<(f64, f64)>)> {
    let good = net.clone();
    let (next, loss, state) = train_epoch(net, optim, lr, phase.loss, data, batch, order, device)?;
    if loss.is_finite() && state.is_finite() {
        Ok((next, Some((loss, state))))
    } else {
        log::warn!("epoch mean loss {loss}, state MSE {state}: not finite");
        Ok((good, None))
    }
}

/// Eq. 15 and the state-row MSE of the network on the validation pairs (no gradients).
fn validation_errors(net: &Network, data: &Data) -> Result<(f64, f64)> {
    let net = net.valid();
    let x = data.val_x.clone();
    let fx = data.val_fx.clone();
    let [rows, _] = x.dims();
    let d = net.state_dim();
    let sq = (net.advance(net.lift(x)) - net.lift(fx)).square();
    let loss = super::network::read_f32(sq.clone().mean())?[0] as f64;
    let state = super::network::read_f32(sq.slice([0..rows, 0..d]).mean())?[0] as f64;
    Ok((loss, state))
}

/// Learning rate of 0-based epoch `e` of a phase.
fn lr_at(p: &PhaseConfig, e: usize) -> f64 {
    p.lr * p.lr_decay.powi(e as i32)
}

/// One KDE solve on the current encoder: the Gram reduction of its lifted training pairs
/// on `compute`, `A = Q R^+` in f64, and the training errors of the encoder's own `A`
/// and of `A_KDE`.
struct Solve {
    koopman: Koopman,
    gram: Gram,
    /// The lifted training pairs, `Z^T` and `Z'^T`.
    z: DMatrix<f64>,
    zf: DMatrix<f64>,
    event: KdeEvent,
}

fn kde(
    compute: &dyn Compute,
    enc: &HostEncoder,
    x: &[f64],
    fx: &[f64],
    rcond: f64,
    epoch: usize,
) -> Result<Solve> {
    let t = Instant::now();
    let d = enc.state_dim();
    let (z, zf) = lift_pairs(enc, x, fx)?;
    let (loss_before, state_mse_before) = residuals(&z, &zf, &enc.a, d);
    // Column-major Z^T is the row-major Z that `gram_lifted` takes.
    let gram = compute.gram_lifted(enc.dim(), z.as_slice(), zf.as_slice())?;
    let koopman = solve(&gram, KdeOptions { rcond })?;
    let (loss_after, state_mse_after) = residuals(&z, &zf, &koopman.a, d);
    let event = KdeEvent {
        epoch,
        state_mse_before,
        state_mse_after,
        loss_before,
        loss_after,
        diagnostics: koopman.diagnostics.clone(),
        seconds: t.elapsed().as_secs_f64(),
    };
    Ok(Solve {
        koopman,
        gram,
        z,
        zf,
        event,
    })
}

/// Runs Algorithm 1 end to end. Bad configuration and failures before training are
/// errors; a guard that stops training returns the run so far with `failure` set.
pub fn run(
    config: &RunConfig,
    compute: &dyn Compute,
    device: &Device,
    train_device: String,
    val_states: Option<Vec<f64>>,
    progress: &dyn Progress,
) -> Result<BkdeRun> {
    config.validate()?;
    let sys = config.system.build(config.system_options())?;
    let d = sys.dim();
    let integrator = match config.substeps {
        Some(n) => Integrator::new(n)?,
        None => Integrator::for_system(sys.as_ref()),
    };
    let request = config.samples()?;
    let mut timings = Timings::default();

    // Data: the QMC set and its flow map.
    let t = Instant::now();
    progress.begin(
        "QMC samples (Halton + energy filter)",
        match request {
            SampleRequest::Raw(n) => Some(n),
            SampleRequest::Accepted(_) => None,
        },
    );
    let set = sample(compute, sys.as_ref(), request, config.halton_start, &|k| {
        progress.advance(k)
    })?;
    progress.finish();
    timings.sample_s = t.elapsed().as_secs_f64();
    if set.is_empty() {
        return Err(Error::EmptySampleSet(format!(
            "none of the {} Halton points drawn lies in the energy region (draw more)",
            set.raw_count
        )));
    }
    let t = Instant::now();
    progress.begin("flow map F(x)", None);
    let fx = compute.flow_map(sys.as_ref(), &integrator, &set.states)?;
    progress.finish();
    timings.flow_s = t.elapsed().as_secs_f64();
    let (n, raw_count) = (set.len(), set.raw_count);
    let x = set.states;

    // Validation: the truth in f64 on the CPU, whatever the device.
    let t = Instant::now();
    progress.begin("validation trajectories", None);
    let x0 = match val_states {
        Some(s) => {
            if s.is_empty() || !s.len().is_multiple_of(d) {
                return Err(Error::EmptySampleSet("no validation initial states".into()));
            }
            s
        }
        None => random_region_states(
            sys.as_ref(),
            config.validation.count,
            config.validation.seed,
        )?,
    };
    let validation = Cpu.trajectories(sys.as_ref(), &integrator, &x0, config.validation.steps)?;
    let (val_x, val_fx) = validation.pairs();
    progress.finish();
    timings.validation_truth_s = t.elapsed().as_secs_f64();

    // Training runs on the autodiff decoration of the device, validation on the plain one.
    let plain = device.clone().without_autodiff();
    let device = &device.clone().autodiff();
    let to_tensor = |v: &[f64], dev: &Device| {
        let rows = v.len() / d;
        let f: Vec<f32> = v.iter().map(|&a| a as f32).collect();
        Tensor::<2>::from_data(TensorData::new(f, [rows, d]), dev)
    };
    let data = Data {
        x: to_tensor(&x, device),
        fx: to_tensor(&fx, device),
        n,
        val_x: to_tensor(&val_x, &plain),
        val_fx: to_tensor(&val_fx, &plain),
    };
    let batch_of = |p: &PhaseConfig| match p.batch_size.unwrap_or(config.batch_size) {
        0 => n,
        b => b.min(n),
    };

    device.seed(config.seed);
    let mut net = Network::new(d, &config.hidden, device)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed);
    let mut order: Vec<i64> = (0..n as i64).collect();
    let mut history = Vec::new();
    let mut failure = None;
    let adam = AdamConfig::new().with_epsilon(ADAM_EPSILON);

    // Pretraining (Eq. 15 with the linear layer trained too).
    let t = Instant::now();
    let mut optim = adam.init();
    progress.begin("pretraining", Some(config.pretrain.epochs as u64));
    for e in 0..config.pretrain.epochs {
        let te = Instant::now();
        order.shuffle(&mut rng);
        let lr = lr_at(&config.pretrain, e);
        let p = &config.pretrain;
        let (next, stats) =
            guarded_epoch(net, &mut optim, lr, p, &data, batch_of(p), &order, device)?;
        net = next;
        let Some((loss, state)) = stats else {
            failure = Some(format!(
                "non-finite loss in pretraining epoch {}; kept the network of the epoch before (try a smaller pretrain.lr or a larger batch_size)",
                e + 1
            ));
            break;
        };
        let (val_loss, val_state_mse) = validation_errors(&net, &data)?;
        history.push(EpochRecord {
            epoch: e + 1,
            phase: Phase::Pretrain,
            lr,
            loss,
            train_state_mse: state,
            val_loss,
            val_state_mse,
            seconds: te.elapsed().as_secs_f64(),
            rekde: false,
        });
        progress.advance(e as u64 + 1);
        progress.message(&format!("loss {loss:.3e}, state MSE {state:.3e}"));
    }
    progress.finish();
    timings.pretrain_s = t.elapsed().as_secs_f64();
    timings.pretrain_epoch_mean_s = mean_seconds(&history, Phase::Pretrain);
    let pre_epochs = history.len();

    let pretrained = net.to_host()?;
    let mut swap = None;
    let mut rcond_sweep = Vec::new();
    let mut rekdes: Vec<KdeEvent> = Vec::new();
    // The kept (encoder, A_KDE) pair.
    let mut kept: Option<Kept> = None;
    let mut kde_model: Option<Koopman> = None;

    if failure.is_none() {
        // The swap (Algorithm 1, lines 8-10).
        let t = Instant::now();
        progress.begin("KDE swap: Gram R, Q and A = Q R^+", None);
        let Solve {
            koopman: k,
            gram,
            z,
            zf,
            event,
        } = kde(compute, &pretrained, &x, &fx, config.rcond, pre_epochs)?;
        // The effect of the cut-off, on the same Gram matrices.
        let (vz, vzf) = lift_pairs(&pretrained, &val_x, &val_fx)?;
        for rcond in RCOND_SWEEP {
            let ks = solve(&gram, KdeOptions { rcond })?;
            rcond_sweep.push(RcondPoint {
                rcond,
                rank: ks.diagnostics.rank,
                spectral_radius: ks.diagnostics.spectral_radius,
                train_state_mse: residuals(&z, &zf, &ks.a, d).1,
                val_state_mse: residuals(&vz, &vzf, &ks.a, d).1,
            });
        }
        progress.finish();
        timings.kde_s += t.elapsed().as_secs_f64();
        log::info!(
            "KDE swap: state MSE {:.3e} -> {:.3e}, cond(R) {:.2e}, rank {}/{}, spectral radius {:.6}",
            event.state_mse_before,
            event.state_mse_after,
            k.diagnostics.cond_r,
            k.diagnostics.rank,
            k.diagnostics.n_observables,
            k.diagnostics.spectral_radius
        );
        let state_after = event.state_mse_after;
        swap = Some(event);
        if k.diagnostics.spectral_radius > config.guards.max_spectral_radius {
            failure = Some(format!(
                "A_KDE at the swap is diverging: spectral radius {:.4} > guards.max_spectral_radius {} (pretrain longer, or raise rcond)",
                k.diagnostics.spectral_radius, config.guards.max_spectral_radius
            ));
        } else {
            net = net.with_frozen_koopman(&k.a)?;
            let mut host = pretrained.clone();
            host.a = k.a.clone();
            kept = Some(Kept {
                network: net.clone(),
                host,
                state_mse: state_after,
                epoch: pre_epochs,
            });
            kde_model = Some(k);
        }
    }

    // B-KDE training (Algorithm 1, lines 5-17 of the training process).
    let t = Instant::now();
    if failure.is_none() && config.bkde.epochs > 0 {
        let mut optim = adam.init();
        let r = &config.rekde;
        let mut best_since = f64::INFINITY;
        let mut stale = 0usize;
        progress.begin("B-KDE training", Some(config.bkde.epochs as u64));
        for e in 0..config.bkde.epochs {
            let te = Instant::now();
            order.shuffle(&mut rng);
            let lr = lr_at(&config.bkde, e);
            let p = &config.bkde;
            let (next, stats) =
                guarded_epoch(net, &mut optim, lr, p, &data, batch_of(p), &order, device)?;
            net = next;
            let Some((loss, state)) = stats else {
                failure = Some(format!(
                    "non-finite loss in B-KDE epoch {}; kept the last good model (try a smaller bkde.lr)",
                    e + 1
                ));
                break;
            };
            let epoch = e + 1;
            if state < best_since * (1.0 - r.plateau_tolerance) {
                best_since = state;
                stale = 0;
            } else {
                stale += 1;
            }
            let due = r.at.contains(&epoch)
                || (r.every > 0 && epoch % r.every == 0)
                || (r.plateau_patience > 0 && stale >= r.plateau_patience)
                || epoch == config.bkde.epochs;
            if due {
                let host = net.to_host()?;
                let Solve {
                    koopman: k, event, ..
                } = kde(compute, &host, &x, &fx, config.rcond, pre_epochs + epoch)?;
                timings.kde_s += event.seconds;
                let state_after = event.state_mse_after;
                rekdes.push(event);
                if k.diagnostics.spectral_radius > config.guards.max_spectral_radius
                    || !state_after.is_finite()
                {
                    failure = Some(format!(
                        "A_KDE recomputed after B-KDE epoch {epoch} is diverging (spectral radius {:.4}, state MSE {state_after:.3e}); kept the last good model",
                        k.diagnostics.spectral_radius
                    ));
                    break;
                }
                net = net.with_frozen_koopman(&k.a)?;
                let better = kept.as_ref().is_none_or(|kp| state_after < kp.state_mse);
                if !r.keep_best || better {
                    let mut host = host;
                    host.a = k.a;
                    kept = Some(Kept {
                        network: net.clone(),
                        host,
                        state_mse: state_after,
                        epoch: pre_epochs + epoch,
                    });
                }
                best_since = f64::INFINITY;
                stale = 0;
            }
            let (val_loss, val_state_mse) = validation_errors(&net, &data)?;
            history.push(EpochRecord {
                epoch: pre_epochs + epoch,
                phase: Phase::Bkde,
                lr,
                loss,
                train_state_mse: state,
                val_loss,
                val_state_mse,
                seconds: te.elapsed().as_secs_f64(),
                rekde: due,
            });
            progress.advance(epoch as u64);
            progress.message(&format!("loss {loss:.3e}, state MSE {state:.3e}"));
        }
        progress.finish();
    }
    timings.bkde_s = t.elapsed().as_secs_f64();
    timings.bkde_epoch_mean_s = mean_seconds(&history, Phase::Bkde);

    // Evaluation of every method on the same validation trajectories.
    let t = Instant::now();
    progress.begin("evaluation rollouts", None);
    // Training errors are the ones the swap and the recomputes measured; only a run
    // stopped before the swap has to measure the pretrained model's.
    let pretrain_mse = match &swap {
        Some(s) => s.state_mse_before,
        None => state_mse(&pretrained, &pretrained.a, &x, &fx)?,
    };
    let mut methods = vec![evaluated(
        "pretrain",
        &pretrained,
        &pretrained.a,
        pretrain_mse,
        &validation,
    )?];
    if let (Some(k), Some(s)) = (&kde_model, &swap) {
        methods.push(evaluated(
            "kde",
            &pretrained,
            &k.a,
            s.state_mse_after,
            &validation,
        )?);
    }
    let bkde_epoch = kept.as_ref().map(|k| k.epoch);
    if let Some(k) = kept.as_ref().filter(|_| !rekdes.is_empty()) {
        methods.push(evaluated(
            "bkde",
            &k.host,
            &k.host.a,
            k.state_mse,
            &validation,
        )?);
    }
    progress.finish();
    timings.evaluate_s = t.elapsed().as_secs_f64();
    if config.edmd.rbf > 0 {
        let t = Instant::now();
        progress.begin("EDMD-RBF baseline", None);
        let rbf = RbfDictionary::halton(
            sys.as_ref(),
            config.edmd.rbf,
            RbfWidth::Spacing(config.edmd.width_factor),
        )?;
        let k = solve(&compute.gram(&rbf, &x, &fx)?, KdeOptions::default())?;
        let mse = state_mse(&rbf, &k.a, &x, &fx)?;
        methods.push(evaluated("edmd", &rbf, &k.a, mse, &validation)?);
        progress.finish();
        timings.edmd_s = t.elapsed().as_secs_f64();
    }

    let (network, model) = match kept {
        Some(k) => (k.network, k.host),
        None => (net, pretrained.clone()),
    };
    Ok(BkdeRun {
        config: config.clone(),
        compute_device: compute.name(),
        train_device,
        state_names: sys.state_names().iter().map(|s| s.to_string()).collect(),
        system_params: sys.params(),
        substeps: integrator.substeps(),
        n_samples: n,
        raw_count,
        samples: x,
        history,
        swap,
        rekdes,
        rcond_sweep,
        bkde_epoch,
        methods,
        validation,
        timings,
        network,
        model,
        failure,
    })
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

/// One-step state MSE of any observables with `A` on the training pairs: only the
/// state rows of `A z(x)` are formed, and `F(x)` is compared directly.
fn state_mse(obs: &dyn Observables, a: &DMatrix<f64>, x: &[f64], fx: &[f64]) -> Result<f64> {
    let (d, m) = (obs.state_dim(), obs.dim());
    let n = x.len() / d;
    let mut z = vec![0.0; n * m];
    obs.lift_batch(x, &mut z)?;
    let pred = a.rows(0, d) * DMatrix::from_vec(m, n, z);
    let err = pred - DMatrix::from_column_slice(d, n, fx);
    Ok(err.norm_squared() / (n * d) as f64)
}

fn evaluated(
    name: &'static str,
    obs: &dyn Observables,
    a: &DMatrix<f64>,
    train_state_mse: f64,
    truth: &Trajectories,
) -> Result<Method> {
    let x0 = truth.initial_states();
    let steps = truth.n_states() - 1;
    let prediction = predict(a, obs, &x0, steps, Rollout::Reencode)?;
    let linear = predict(a, obs, &x0, steps, Rollout::Linear)?;
    let stats = vec![
        (Rollout::Reencode, mae(&prediction, truth)?),
        (Rollout::Linear, mae(&linear, truth)?),
    ];
    Ok(Method {
        name,
        a: a.clone(),
        spectral_radius: spectral_radius(a)?,
        train_state_mse,
        mae: stats,
        prediction,
    })
}

//! Algorithm 1's training as a [`Trainer`] with explicit steps: [`Trainer::pretrain_epoch`]
//! (Eq. 15, the linear layer trained too), [`Trainer::swap`] (`A_KDE` from the pretrained
//! encoder's observables replaces the linear layer, frozen), [`Trainer::step`] (one B-KDE
//! epoch of the encoder alone) and [`Trainer::recompute`] (a new `A_KDE`), with a
//! [`Schedule`] deciding when to recompute, and [`Trainer::varpro`] (variable projection).
//! The epochs run on an [`EpochTrainer`] (burn's or the native one); every KDE solve is the
//! stage [`crate::fit::fit`] on the encoder's f64 host copy.

use std::time::Instant;

use burn::prelude::*;
use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::burn::BurnTrainer;
use super::model::{EpochTrainer, HostEncoder, Network};
use super::native::NativeBackend;
use super::options::TrainerOptions;
use super::options::{PhaseConfig, RekdeConfig};
use super::varpro::{optimize, EncoderPoint, EncoderProblem, StepRecord, StopReason};
use crate::backend::Compute;
use crate::data::QmcPairs;
use crate::error::{Error, Result};
use crate::fit::fit;
use crate::integrate::trajectory::Trajectories;
use crate::integrate::Integrator;
use crate::kde::{Decomposition, Diagnostics, Factor, Koopman, Solver};
use crate::observables::Observables;
use crate::system::System;
use crate::util::progress::{Progress, Silent};
use crate::util::timings::Timings;

/// Training phase of an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Pretrain,
    Bkde,
    /// A variable-projection B-KDE step ([`super::varpro`]).
    Varpro,
}

impl Phase {
    /// Name in reports.
    pub fn key(self) -> &'static str {
        match self {
            Self::Pretrain => "pretrain",
            Self::Bkde => "bkde",
            Self::Varpro => "varpro",
        }
    }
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
    /// Training-set state MSE (f64, exact from the factor) with the network's `A` before
    /// and with the new `A_KDE`.
    pub state_mse_before: f64,
    pub state_mse_after: f64,
    /// Eq. 15 on the training set (f64) before and after.
    pub loss_before: f64,
    pub loss_after: f64,
    pub diagnostics: Diagnostics,
    pub seconds: f64,
}

/// One point of the swap's sweep over the solver's cut-off.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RcondPoint {
    pub rcond: f64,
    pub rank: usize,
    /// The absolute cut on the singular values of `Z / √N`.
    pub sigma_cut: f64,
    pub spectral_radius: f64,
    /// One-step state MSE (f64) on the training pairs and on the validation pairs.
    pub train_state_mse: f64,
    pub val_state_mse: f64,
}

/// Cut-offs the swap reports besides the configured one: relative to σ_max(Z) for the QR
/// solver, to λ_max(R) for the Gram solver (whose `1e-12` is the QR solver's `1e-6`).
pub fn rcond_sweep(solver: Solver) -> &'static [f64] {
    match solver {
        Solver::Qr => &[0.0, 1e-15, 1e-14, 1e-13, 1e-12, 1e-11, 1e-10, 1e-8, 1e-6],
        Solver::Gram => &[0.0, 1e-15, 1e-14, 1e-13, 1e-12, 1e-11, 1e-10],
    }
}

/// When the B-KDE phase recomputes `A_KDE`: after listed epochs, every `every` epochs, on a
/// plateau of the training state MSE, and always after its last epoch.
#[derive(Debug, Clone)]
pub struct Schedule {
    config: RekdeConfig,
    epochs: usize,
    best_since: f64,
    stale: usize,
}

impl Schedule {
    /// The schedule of `config` over a phase of `epochs` epochs.
    pub fn new(config: &RekdeConfig, epochs: usize) -> Self {
        Self {
            config: config.clone(),
            epochs,
            best_since: f64::INFINITY,
            stale: 0,
        }
    }

    /// Whether to recompute after B-KDE epoch `epoch` (1-based), whose training state MSE
    /// was `state_mse`.
    pub fn due(&mut self, epoch: usize, state_mse: f64) -> bool {
        let c = &self.config;
        if state_mse < self.best_since * (1.0 - c.plateau_tolerance) {
            self.best_since = state_mse;
            self.stale = 0;
        } else {
            self.stale += 1;
        }
        let due = c.at.contains(&epoch)
            || (c.every > 0 && epoch.is_multiple_of(c.every))
            || (c.plateau_patience > 0 && self.stale >= c.plateau_patience)
            || epoch == self.epochs;
        if due {
            self.best_since = f64::INFINITY;
            self.stale = 0;
        }
        due
    }
}

/// A KDE solve on the current encoder.
pub struct Solved {
    pub koopman: Koopman,
    pub factor: Factor,
    pub event: KdeEvent,
}

/// The state of Algorithm 1 between its steps.
pub struct Trainer<'a> {
    config: TrainerOptions,
    compute: &'a dyn Compute,
    sys: &'a dyn System,
    integrator: &'a Integrator,
    pairs: &'a QmcPairs,
    /// The validation pairs `(x_t, x_{t+1})`, f64.
    val: (Vec<f64>, Vec<f64>),
    backend: Box<dyn EpochTrainer>,
    net: Network,
    rng: ChaCha8Rng,
    order: Vec<i64>,
    history: Vec<EpochRecord>,
    koopman_frozen: bool,
}

impl<'a> Trainer<'a> {
    /// A freshly initialised network (seeded) on `device`, trained by the native trainer
    /// (`native`) or by burn.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        config: TrainerOptions,
        compute: &'a dyn Compute,
        sys: &'a dyn System,
        integrator: &'a Integrator,
        pairs: &'a QmcPairs,
        validation: &Trajectories,
        device: &Device,
        native: bool,
    ) -> Result<Self> {
        let d = sys.dim();
        let n = pairs.pairs.len();
        if n == 0 {
            return Err(Error::EmptySampleSet("no training pairs".into()));
        }
        let val = validation.pairs();
        let train = (&pairs.pairs.x[..], &pairs.pairs.fx[..]);
        let backend: Box<dyn EpochTrainer>;
        let net;
        if native {
            let device = device.clone().autodiff();
            device.seed(config.seed);
            net = Network::new(d, &config.hidden, &device)?;
            backend = Box::new(NativeBackend::new(&net, train, (&val.0, &val.1))?);
        } else {
            let burn = BurnTrainer::new(device, d, train, (&val.0, &val.1))?;
            burn.device().seed(config.seed);
            net = Network::new(d, &config.hidden, burn.device())?;
            backend = Box::new(burn);
        }
        Ok(Self {
            compute,
            sys,
            integrator,
            pairs,
            val,
            backend,
            net,
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            order: (0..n as i64).collect(),
            history: Vec::new(),
            koopman_frozen: false,
        })
    }

    /// The network as it is.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// The epochs trained so far.
    pub fn history(&self) -> &[EpochRecord] {
        &self.history
    }

    /// The history, handed over at the end.
    pub fn into_history(self) -> Vec<EpochRecord> {
        self.history
    }

    /// Rows per step of a phase.
    fn batch(&self, p: &PhaseConfig) -> usize {
        let n = self.backend.rows();
        match p.batch_size.unwrap_or(self.config.batch_size) {
            0 => n,
            b => b.min(n),
        }
    }

    /// One guarded epoch of `phase` (0-based epoch `e` of the phase), its validation errors
    /// not yet measured. `None` when a mean was not finite (the network is then the one from
    /// before the epoch).
    fn epoch(&mut self, phase: Phase, e: usize) -> Result<Option<EpochRecord>> {
        let p = match phase {
            Phase::Pretrain => &self.config.pretrain,
            Phase::Bkde | Phase::Varpro => &self.config.bkde,
        };
        let t = Instant::now();
        self.order.shuffle(&mut self.rng);
        let lr = p.lr * p.lr_decay.powi(e as i32);
        let batch = self.batch(p);
        // The network after the epoch, kept only when both means are finite.
        let (next, loss, state) = self.backend.epoch(
            &self.net,
            &self.order,
            batch,
            lr,
            p.loss,
            self.koopman_frozen,
        )?;
        if loss.is_finite() && state.is_finite() {
            self.net = next;
        }
        if !(loss.is_finite() && state.is_finite()) {
            log::warn!("epoch mean loss {loss}, state MSE {state}: not finite");
            return Ok(None);
        }
        Ok(Some(EpochRecord {
            epoch: self.history.len() + 1,
            phase,
            lr,
            loss,
            train_state_mse: state,
            val_loss: f64::NAN,
            val_state_mse: f64::NAN,
            seconds: t.elapsed().as_secs_f64(),
            rekde: false,
        }))
    }

    /// Measures the network's validation errors into `rec` and appends it to the history.
    fn push_record(&mut self, mut rec: EpochRecord) -> Result<&EpochRecord> {
        let (val_loss, val_state_mse) = self.backend.validation_errors(&self.net)?;
        rec.val_loss = val_loss;
        rec.val_state_mse = val_state_mse;
        self.history.push(rec);
        Ok(&self.history[self.history.len() - 1])
    }

    /// Pretraining epoch `e` (0-based): Adam on the encoder and the linear layer. `None`
    /// when its loss was not finite (the network is kept from before it).
    pub fn pretrain_epoch(&mut self, e: usize) -> Result<Option<&EpochRecord>> {
        match self.epoch(Phase::Pretrain, e)? {
            Some(rec) => self.push_record(rec).map(Some),
            None => Ok(None),
        }
    }

    /// A KDE solve on the current encoder's host copy `host`: the pipeline's fit of the
    /// training pairs on the device, the exact training errors of `host.a` and of
    /// `A_KDE` from its factor.
    pub fn kde(&self, host: &HostEncoder, timings: &mut Timings) -> Result<Solved> {
        let t = Instant::now();
        let fit = fit(
            self.compute,
            self.sys,
            self.integrator,
            host,
            self.pairs.fit_data(),
            self.config.kde,
            &Silent,
            timings,
        )?;
        let before = fit.factor.one_step(&host.a)?;
        let after = fit.koopman.diagnostics.train;
        let event = KdeEvent {
            epoch: self.history.len(),
            state_mse_before: before.state_mse,
            state_mse_after: after.state_mse,
            loss_before: before.loss,
            loss_after: after.loss,
            diagnostics: fit.koopman.diagnostics.clone(),
            seconds: t.elapsed().as_secs_f64(),
        };
        timings.kde_s += event.seconds;
        Ok(Solved {
            koopman: fit.koopman,
            factor: fit.factor,
            event,
        })
    }

    /// The swap (Algorithm 1, lines 8-10): `A_KDE` of the pretrained encoder, and the effect
    /// of the cut-off on the same factor. The caller freezes it into the network with
    /// [`Trainer::freeze`] unless a guard refuses it.
    pub fn swap(
        &self,
        pretrained: &HostEncoder,
        timings: &mut Timings,
    ) -> Result<(Solved, Vec<RcondPoint>)> {
        let solved = self.kde(pretrained, timings)?;
        let t = Instant::now();
        let solver = self.config.kde.solver;
        let dec = Decomposition::new(&solved.factor, solver)?;
        let (vz, vzf) = lift_rows(pretrained, &self.val.0, &self.val.1)?;
        let sweep = rcond_sweep(solver)
            .iter()
            .map(|&rcond| {
                let k = dec.solve(rcond)?;
                Ok(RcondPoint {
                    rcond,
                    rank: k.diagnostics.rank,
                    sigma_cut: k.diagnostics.sigma_cut,
                    spectral_radius: k.diagnostics.spectral_radius,
                    train_state_mse: k.diagnostics.train.state_mse,
                    val_state_mse: state_rows_mse(&vz, &vzf, &k.a, pretrained.state_dim()),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        timings.kde_s += t.elapsed().as_secs_f64();
        Ok((solved, sweep))
    }

    /// Puts `a` into the linear layer, frozen: later epochs train the encoder only.
    pub fn freeze(&mut self, a: &DMatrix<f64>) -> Result<()> {
        self.net = self.net.clone().with_frozen_koopman(a)?;
        self.koopman_frozen = true;
        self.backend.reload(&self.net, false)
    }

    /// Replaces the network's weights (encoder and `A`, rounded to f32) by `host`'s, to
    /// train on from there.
    pub fn load(&mut self, host: &HostEncoder) -> Result<()> {
        self.net = self.net.with_params_f32(&host.params_f32()?, false)?;
        self.koopman_frozen = false;
        self.backend.reload(&self.net, true)
    }

    /// Starts the B-KDE phase: a fresh optimiser for the encoder alone.
    pub fn begin_bkde(&mut self) {
        self.backend.reset_optimizer();
    }

    /// B-KDE epoch `e` (0-based) with `A` frozen; recorded with [`Trainer::record`] once its
    /// recompute (if due) is done. `None` when its loss was not finite.
    pub fn step(&mut self, e: usize) -> Result<Option<EpochRecord>> {
        self.epoch(Phase::Bkde, e)
    }

    /// A recompute after a B-KDE epoch: [`Trainer::kde`] on the current encoder.
    pub fn recompute(&self, timings: &mut Timings) -> Result<(HostEncoder, Solved)> {
        let host = self.net.to_host()?;
        let solved = self.kde(&host, timings)?;
        Ok((host, solved))
    }

    /// Records a B-KDE epoch after its recompute, if any: the validation errors are those of
    /// the network with the `A` it goes on with.
    pub fn record(&mut self, mut rec: EpochRecord, rekde: bool) -> Result<&EpochRecord> {
        rec.rekde = rekde;
        self.push_record(rec)
    }
}

/// What variable-projection B-KDE did ([`Trainer::varpro`]).
pub struct VarproOutcome {
    /// The kept point: the encoder with its exact `A*`, and the factor.
    pub best: EncoderPoint,
    /// Its step (0: the starting pair).
    pub best_step: usize,
    pub best_validation: f64,
    /// The objective and its validation value at the start.
    pub start_value: f64,
    pub start_validation: f64,
    pub records: Vec<StepRecord>,
    pub stop: StopReason,
}

impl Trainer<'_> {
    /// Variable-projection B-KDE from the encoder `start` (`config.varpro`): each step
    /// recomputes the exact `A*` of the training pairs; every accepted step is recorded in
    /// the history (phase `varpro`, with `A*`'s exact training errors and its validation
    /// errors). The network ends as the kept point's encoder with `A*` frozen.
    pub fn varpro(
        &mut self,
        start: &HostEncoder,
        progress: &dyn Progress,
        timings: &mut Timings,
    ) -> Result<VarproOutcome> {
        let t0 = Instant::now();
        let v = &self.config.varpro;
        let problem = EncoderProblem {
            template: start,
            x: &self.pairs.pairs.x,
            fx: &self.pairs.pairs.fx,
            val_x: &self.val.0,
            val_fx: &self.val.1,
            p: 0,
            u: &[],
            val_u: &[],
            class: crate::control::ModelClass::Linear,
            objective: v.objective,
            options: self.config.kde,
            round_f32: true,
        };
        // The start's parameters are f32 values already (the trained network's).
        let theta = start.params();
        let first = super::varpro::Problem::eval(&problem, &theta)?;
        let start_value = first.value;
        let base = self.history.len();
        let val = &self.val;
        let mut records: Vec<EpochRecord> = Vec::new();
        let mut failed: Option<Error> = None;
        progress.begin("B-KDE (variable projection)", Some(v.steps as u64));
        let out = optimize(&problem, theta, first, v, &mut |rec, point| {
            // The validation errors `optimize` measured for the step (one lift of the pairs).
            let (val_loss, val_state_mse) = match point.validation.get() {
                Some(&e) => e,
                None => match one_step_errors(&point.host, &point.koopman.a, &val.0, &val.1) {
                    Ok(e) => e,
                    Err(e) => {
                        failed.get_or_insert(e);
                        (f64::NAN, f64::NAN)
                    }
                },
            };
            let train = point.koopman.diagnostics.train;
            records.push(EpochRecord {
                epoch: base + rec.step,
                phase: Phase::Varpro,
                lr: v.lr,
                loss: train.loss,
                train_state_mse: train.state_mse,
                val_loss,
                val_state_mse,
                seconds: rec.seconds,
                rekde: true,
            });
            progress.advance(rec.step as u64);
            progress.message(&format!(
                "J {:.3e}, validation {:.3e}, state MSE {:.3e}",
                rec.value, rec.validation, train.state_mse
            ));
        })?;
        progress.finish();
        if let Some(e) = failed {
            return Err(e);
        }
        self.history.extend(records);
        // The kept encoder with its A*, frozen, in every copy of the network.
        self.net = self
            .net
            .with_params_f32(&out.best.host.params_f32()?, true)?;
        self.koopman_frozen = true;
        self.backend.reload(&self.net, false)?;
        timings.varpro_s += t0.elapsed().as_secs_f64();
        Ok(VarproOutcome {
            best: out.best,
            best_step: out.best_step,
            best_validation: out.best_validation,
            start_value,
            start_validation: out.start_validation,
            records: out.records,
            stop: out.stop,
        })
    }
}

/// The lifted rows `Zᵀ`, `Z'ᵀ` (columns are samples) of pairs.
fn lift_rows(obs: &dyn Observables, x: &[f64], fx: &[f64]) -> Result<(DMatrix<f64>, DMatrix<f64>)> {
    let (d, m) = (obs.state_dim(), obs.dim());
    let n = x.len() / d;
    let mut z = vec![0.0; n * m];
    let mut zf = vec![0.0; n * m];
    obs.lift_batch(x, &mut z)?;
    obs.lift_batch(fx, &mut zf)?;
    Ok((DMatrix::from_vec(m, n, z), DMatrix::from_vec(m, n, zf)))
}

/// State-row MSE of `A` on lifted pairs.
fn state_rows_mse(z: &DMatrix<f64>, zf: &DMatrix<f64>, a: &DMatrix<f64>, d: usize) -> f64 {
    let n = z.ncols();
    let err = a.rows(0, d) * z - zf.rows(0, d);
    err.norm_squared() / (n * d) as f64
}

/// f64 one-step errors of `(obs, a)` on pairs `(x, fx)` by a direct lift (the reference the
/// factor's exact errors are tested against): (Eq. 15 loss, state MSE).
pub fn one_step_errors(
    obs: &dyn Observables,
    a: &DMatrix<f64>,
    x: &[f64],
    fx: &[f64],
) -> Result<(f64, f64)> {
    let (z, zf) = lift_rows(obs, x, fx)?;
    let (m, n) = z.shape();
    let err = a * &z - zf;
    let d = obs.state_dim();
    Ok((
        err.norm_squared() / (n * m) as f64,
        err.rows(0, d).norm_squared() / (n * d) as f64,
    ))
}

/// Weights of the network `d -> hidden -> [x, g(x)] -> A`: every layer's matrix and bias,
/// and the Koopman layer's `(d + m)^2`.
pub fn parameter_count(d: usize, hidden: &[usize]) -> f64 {
    let mut count = 0.0;
    let mut width = d as f64;
    for &w in hidden {
        count += (width + 1.0) * w as f64;
        width = w as f64;
    }
    let n = d as f64 + width;
    count + n * n
}

/// An error unless training the network on mini-batches of `batch` rows fits in memory.
/// The weights are held about six times in f32 (burn's network, the trainer's copy, Adam's
/// two moments, the summed gradient, the copy kept to roll back a failed epoch); the native
/// trainer adds one gradient per [`super::native::CHUNK`] rows of a batch (summed after the
/// parallel pass), so `hidden = [16384] * 4` (1.1e9 weights, 4.3 GB each) is refused here
/// instead of aborting on an allocation.
pub fn check_training_fits(d: usize, hidden: &[usize], batch: usize, native: bool) -> Result<()> {
    let weights = parameter_count(d, hidden);
    let chunks = if native {
        batch.div_ceil(super::native::CHUNK).max(1) as f64
    } else {
        0.0
    };
    crate::util::memory::check_fits(
        || {
            format!(
                "training a network of hidden widths {hidden:?} on mini-batches of {batch} rows"
            )
        },
        4.0 * weights * (6.0 + chunks),
        " (narrower hidden layers, or a smaller batch_size)",
    )
}

#[cfg(test)]
mod tests {
    use super::{check_training_fits, parameter_count};

    /// The weight count is the layers' (with biases) and the Koopman layer's; a network
    /// far beyond any machine is refused as out of memory, one of the presets' size is not.
    #[test]
    fn training_memory_is_checked_from_the_architecture() {
        // 2 -> 3 -> 4: (2 + 1) 3 + (3 + 1) 4 = 25, Koopman (2 + 4)^2 = 36.
        assert_eq!(parameter_count(2, &[3, 4]), 61.0);
        let e = check_training_fits(2, &[16384; 4], 1_000_000, true).unwrap_err();
        assert!(matches!(e, crate::error::Error::Memory { .. }), "{e}");
        assert!(
            e.to_string()
                .contains("hidden widths [16384, 16384, 16384, 16384]"),
            "{e}"
        );
        check_training_fits(2, &[100, 100, 100], 51_558, true).unwrap();
    }
}

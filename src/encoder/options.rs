//! The encoder's training options, named in run configurations ([`crate::config`] holds
//! them in a [`crate::config::RunConfig`] and re-exports them): which code trains, each
//! phase's settings, when the B-KDE phase recomputes `A`, and variable projection's.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kde::KdeOptions;

pub use super::model::Loss;

/// What Algorithm 1's trainer ([`crate::encoder::trainer::Trainer`]) reads of a run
/// configuration: the network, its seed, the two phases' settings, the solve of `A`, and
/// variable projection's. The run configuration builds it
/// ([`crate::config::RunConfig::trainer_options`]); the encoder stage knows nothing of the
/// rest of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainerOptions {
    /// Seed of the network's initial weights and of the epochs' shuffles.
    pub seed: u64,
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Rows per step (0: the whole set) where a phase gives none.
    pub batch_size: usize,
    pub pretrain: PhaseConfig,
    pub bkde: PhaseConfig,
    /// The solve of `A` (the swap, the recomputes, variable projection's inner solve).
    pub kde: KdeOptions,
    pub varpro: VarproConfig,
}

/// Which code trains the network.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainerKind {
    /// The native trainer on the CPU, burn on a GPU.
    #[default]
    Auto,
    /// burn's autodiff on the run's device (flex on the CPU).
    Burn,
    /// The CPU's dedicated trainer ([`crate::encoder::native`]): the same network, loss and
    /// Adam, a hand-written backward pass over faer's products.
    Native,
}

/// Training settings of one phase (pretraining or B-KDE).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseConfig {
    /// Number of epochs (passes over the sample set).
    pub epochs: usize,
    /// Adam learning rate of the first epoch.
    pub lr: f64,
    /// Exponential decay per epoch: `lr_e = lr * lr_decay^e` (1 = constant; Table II: 0.999).
    pub lr_decay: f64,
    /// The objective of the gradient steps.
    #[serde(default)]
    pub loss: Loss,
    /// Rows per step in this phase, overriding the top-level `batch_size` (0: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<usize>,
}

/// When the B-KDE phase recomputes `A_KDE` (always at its end as well).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RekdeConfig {
    /// B-KDE epochs after which to recompute (1-based; the paper's pendulum: `[100]`).
    pub at: Vec<usize>,
    /// Also recompute every this many epochs (0: never).
    pub every: usize,
    /// Also recompute when the training state MSE has not improved on its best since the
    /// last recompute for this many epochs (0: off). The paper's open question 3.
    pub plateau_patience: usize,
    /// Relative improvement that counts for `plateau_patience`.
    pub plateau_tolerance: f64,
    /// Keep the best (encoder, A_KDE) pair by training state MSE over all recomputes,
    /// the one-shot KDE included, instead of the last.
    pub keep_best: bool,
}

/// What variable-projection B-KDE minimises ([`crate::encoder::varpro`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// The state rows' one-step error (re-encoded rollouts).
    #[default]
    State,
    /// Every row, each scaled by its target's variance (linear rollouts).
    Lifted,
}

/// The optimiser of variable-projection B-KDE.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Optimizer {
    /// Full-batch Adam (β 0.9 / 0.999, ε 1e-8) at `lr`.
    Adam,
    /// Full-batch L-BFGS with Armijo backtracking; `lr` bounds its first step.
    #[default]
    Lbfgs,
}

/// Variable-projection B-KDE ([`crate::encoder::varpro`]): after the B-KDE epochs (if any), full-batch
/// steps on `J(g) = min_A L(A, g)` with the exact solve inside every evaluation, keeping
/// the step of lowest validation error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VarproConfig {
    /// Most optimiser steps (0: off); L-BFGS may evaluate more often.
    pub steps: usize,
    pub optimizer: Optimizer,
    pub objective: Objective,
    /// Adam's step size; for L-BFGS the largest change of any parameter in one step.
    pub lr: f64,
    /// L-BFGS memory.
    pub memory: usize,
    /// Stop after this many steps without a relative validation improvement of
    /// `tolerance` (0: run every step).
    pub patience: usize,
    pub tolerance: f64,
}

impl Default for VarproConfig {
    fn default() -> Self {
        Self {
            steps: 0,
            optimizer: Optimizer::Lbfgs,
            objective: Objective::State,
            lr: 1e-3,
            memory: 10,
            patience: 20,
            tolerance: 1e-3,
        }
    }
}

impl VarproConfig {
    /// Checks every value; the first bad one is the error.
    pub fn check(&self) -> Result<()> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::invalid("varpro.lr", self.lr, "a finite number > 0"));
        }
        if self.memory == 0 {
            return Err(Error::invalid("varpro.memory", 0, "at least 1"));
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return Err(Error::invalid(
                "varpro.tolerance",
                self.tolerance,
                "a finite number >= 0",
            ));
        }
        Ok(())
    }
}

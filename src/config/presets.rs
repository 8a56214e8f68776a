//! The paper's numbers, in one table, and the presets of `bkde run` built from them.

use super::{
    EdmdBaseline, Guards, Loss, PhaseConfig, RekdeConfig, RunConfig, TrainerKind, ValidationConfig,
    VarproConfig,
};
use crate::kde::{Solver, Stabilize, StabilizeOptions};
use crate::observables::DEFAULT_WIDTH_FACTOR;
use crate::sampling::SampleRequest;
use crate::system::{SystemKind, SystemSpec};

/// Seed of the validation initial states unless told otherwise.
pub const DEFAULT_VALIDATION_SEED: u64 = 2024;

/// One of the paper's two experiments (§V-A with Table I, §V-B with Table II).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paper {
    pub system: SystemKind,
    /// Training samples `N` (accepted Halton points).
    pub n: u64,
    /// Raw Halton indices `0..raw` that give exactly `n` accepted points, where the paper's
    /// `N` was matched that way (the pendulum: 80,000 → 51,558); `None`: draw until `n`
    /// are accepted (cable3).
    pub raw: Option<u64>,
    /// Validation trajectories and the steps of each.
    pub validation: (usize, usize),
    /// Hidden widths; the last is the number of learned observables.
    pub hidden: &'static [usize],
    /// Pretraining: epochs, learning rate, decay per epoch.
    pub pretrain: (usize, f64, f64),
    /// B-KDE training: epochs, learning rate.
    pub bkde: (usize, f64),
    /// The B-KDE epoch after which `A_KDE` is recomputed (§V-A: the pendulum's at epoch 500
    /// overall, the 100th of B-KDE).
    pub rekde_at: usize,
    /// RBFs of the EDMD baseline (Figs. 6 and 10).
    pub edmd_rbf: usize,
}

impl Paper {
    /// The training sample request.
    pub fn samples(&self) -> SampleRequest {
        match self.raw {
            Some(raw) => SampleRequest::Raw(raw),
            None => SampleRequest::Accepted(self.n),
        }
    }
}

/// The paper's numbers: Table I (pendulum) and Table II (three-cable pendulum), with the
/// sample and validation counts of §V.
pub const PAPER: [Paper; 2] = [
    Paper {
        system: SystemKind::Pendulum,
        n: 51_558,
        raw: Some(80_000),
        validation: (259, 101),
        hidden: &[100, 100, 100],
        pretrain: (400, 5e-4, 1.0),
        bkde: (200, 5e-10),
        rekde_at: 100,
        edmd_rbf: 100,
    },
    Paper {
        system: SystemKind::Cable3,
        n: 36_074,
        raw: None,
        validation: (191, 200),
        hidden: &[100, 100, 100, 500],
        pretrain: (2500, 1e-2, 0.999),
        bkde: (1000, 1e-8),
        rekde_at: 500,
        edmd_rbf: 500,
    },
];

/// What a system file runs with unless told: accepted samples and validation shape.
pub const FILE_DEFAULTS: SystemDefaults = SystemDefaults {
    samples: SampleRequest::Accepted(20_000),
    validation: (100, 100),
};

/// The sample request and the validation shape (trajectories, steps) a command starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SystemDefaults {
    pub samples: SampleRequest,
    pub validation: (usize, usize),
}

/// The defaults of `system`: the paper's experiment for a built-in, [`FILE_DEFAULTS`] for
/// a system file.
pub fn defaults(system: &SystemSpec) -> SystemDefaults {
    match system.builtin() {
        Some(k) => SystemDefaults {
            samples: paper(k).samples(),
            validation: paper(k).validation,
        },
        None => FILE_DEFAULTS,
    }
}

/// The paper's experiment on `system`.
pub fn paper(system: SystemKind) -> &'static Paper {
    match system {
        SystemKind::Pendulum => &PAPER[0],
        SystemKind::Cable3 => &PAPER[1],
    }
}

crate::choice! {
    /// A starting configuration of `bkde run`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum Preset: "preset" {
        /// Table I: the paper's pendulum experiment.
        Pendulum = "pendulum",
        /// A pendulum run of seconds on a CPU (12,890 samples, 64-wide layers, variable
        /// projection).
        #[default]
        PendulumQuick = "pendulum-quick",
        /// Table I pretraining, then the B-KDE schedule that improves on KDE (variable
        /// projection).
        PendulumTuned = "pendulum-tuned",
        /// Table II: the paper's three-cable experiment.
        Cable3 = "cable3",
    }
}

/// Mini-batch rows of the paper-shaped presets (the paper gives none). cable3: 1024
/// diverged twice at lr 1e-2 in the reference run; 4096 was stable.
pub const fn paper_batch(system: SystemKind) -> usize {
    match system {
        SystemKind::Pendulum => 1024,
        SystemKind::Cable3 => 4096,
    }
}

/// The configuration of the paper's experiment on `system`, as Tables I and II give it.
fn table(preset: Preset, system: SystemKind) -> RunConfig {
    let p = paper(system);
    let phase = |(epochs, lr, lr_decay): (usize, f64, f64)| PhaseConfig {
        epochs,
        lr,
        lr_decay,
        loss: Loss::Eq15,
        batch_size: None,
    };
    RunConfig {
        preset,
        system: system.into(),
        dt: None,
        damping: None,
        substeps: None,
        integrator: Default::default(),
        raw_samples: p.raw,
        accepted_samples: p.raw.is_none().then_some(p.n),
        data: None,
        halton_start: 0,
        sampler: Default::default(),
        replicates: 1,
        seed: 1,
        hidden: p.hidden.to_vec(),
        batch_size: paper_batch(system),
        trainer: TrainerKind::Auto,
        pretrain: phase(p.pretrain),
        bkde: phase((p.bkde.0, p.bkde.1, 1.0)),
        rekde: RekdeConfig {
            at: vec![p.rekde_at],
            every: 0,
            plateau_patience: 0,
            plateau_tolerance: 1e-3,
            keep_best: false,
        },
        solver: Solver::Qr,
        rcond: None,
        edmd: EdmdBaseline {
            rbf: p.edmd_rbf,
            width_factor: DEFAULT_WIDTH_FACTOR,
        },
        validation: ValidationConfig {
            count: p.validation.0,
            seed: DEFAULT_VALIDATION_SEED,
            steps: p.validation.1,
            // The pendulum's evaluation runs to 1,000 steps, so that a model that diverges
            // slowly shows it.
            horizon: (system == SystemKind::Pendulum).then_some(1000),
            trajectories: None,
        },
        guards: Guards {
            max_spectral_radius: 2.0,
        },
        varpro: VarproConfig::default(),
        stabilize: StabilizeOptions::default(),
    }
}

/// No B-KDE epochs of the paper's kind: the presets that bootstrap do it by variable
/// projection ([`VarproConfig`]), which measured ×100–×1000 lower one-step errors than the
/// full-batch Adam schedule with a recompute after every step that it replaces
/// (docs/results/varpro.md).
fn no_epochs() -> PhaseConfig {
    PhaseConfig {
        epochs: 0,
        lr: 1e-4,
        lr_decay: 1.0,
        loss: Loss::State,
        batch_size: Some(0),
    }
}

/// Recompute after every (full-batch) step and keep the best pair.
fn tuned_rekde() -> RekdeConfig {
    RekdeConfig {
        at: vec![],
        every: 1,
        plateau_patience: 0,
        plateau_tolerance: 1e-3,
        keep_best: true,
    }
}

impl Preset {
    /// The preset's configuration.
    pub fn config(self) -> RunConfig {
        match self {
            Preset::Pendulum => table(self, SystemKind::Pendulum),
            Preset::Cable3 => table(self, SystemKind::Cable3),
            Preset::PendulumQuick => {
                let base = table(self, SystemKind::Pendulum);
                RunConfig {
                    // 12,890 samples.
                    raw_samples: Some(20_000),
                    hidden: vec![64, 64, 64],
                    batch_size: 512,
                    pretrain: PhaseConfig {
                        epochs: 40,
                        lr: 2e-3,
                        lr_decay: 0.97,
                        loss: Loss::Eq15,
                        batch_size: None,
                    },
                    bkde: no_epochs(),
                    rekde: tuned_rekde(),
                    varpro: VarproConfig {
                        steps: 30,
                        ..VarproConfig::default()
                    },
                    stabilize: StabilizeOptions {
                        method: Stabilize::Schur,
                        ..StabilizeOptions::default()
                    },
                    validation: ValidationConfig {
                        count: 64,
                        ..base.validation.clone()
                    },
                    ..base
                }
            }
            Preset::PendulumTuned => RunConfig {
                bkde: no_epochs(),
                rekde: tuned_rekde(),
                varpro: VarproConfig {
                    steps: 300,
                    patience: 40,
                    ..VarproConfig::default()
                },
                stabilize: StabilizeOptions {
                    method: Stabilize::Lstsq,
                    ..StabilizeOptions::default()
                },
                ..table(self, SystemKind::Pendulum)
            },
        }
    }
}

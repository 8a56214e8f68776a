//! Run configuration of `bkde run`: presets (the paper's Tables I and II and a quick one),
//! overridable from a TOML file and from `--set key=value` on the command line.
//!
//! Resolution order: preset, then the TOML file (any subset of the keys), then each
//! `--set`. The resolved configuration is written into the run directory as `config.toml`
//! and is itself a valid `--config` file.

use serde::{Deserialize, Serialize};

use super::varpro::{Objective, Optimizer, Settings};
use crate::error::{Error, Result};
use crate::kde::{KdeOptions, Solver, StabilizeOptions};
use crate::sampling::SampleRequest;
use crate::system::{SystemKind, SystemOptions};

/// Presets `bkde run --preset` knows, in help order.
pub const PRESETS: [&str; 4] = ["pendulum", "pendulum-quick", "pendulum-tuned", "cable3"];

/// What a phase's gradient steps minimise.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Eq. 15: `||A z_t - z_{t+1}||^2` over all `d+m` rows (the paper's).
    #[default]
    Eq15,
    /// The state rows only, `||[A z_t]_x - x_{t+1}||^2`: exactly the one-step error of the
    /// re-encoded rollout. With `A` frozen to `A_KDE`, whose state rows are the
    /// least-squares fit of `x_{t+1}` on `z(x_t)`, encoder steps and recomputes are then
    /// block-coordinate descent on one objective.
    State,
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

/// The EDMD-RBF baseline fitted on the same QMC pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdmdBaseline {
    /// Number of Gaussian RBFs (0: no baseline).
    pub rbf: usize,
    /// Width as a multiple of the mean centre spacing.
    pub width_factor: f64,
}

/// Validation trajectories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationConfig {
    /// Number of trajectories drawn uniformly in the energy region (ignored with
    /// `--val-states`).
    pub count: usize,
    pub seed: u64,
    /// Steps per trajectory of the validation pairs (the per-epoch validation errors and
    /// B-KDE's early stopping).
    pub steps: usize,
    /// Steps of the evaluation rollouts, when longer than `steps` (the pendulum presets:
    /// 1,000, so that a model that diverges slowly shows it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizon: Option<usize>,
}

impl ValidationConfig {
    /// Steps of the evaluation rollouts.
    pub fn horizon(&self) -> usize {
        self.horizon.unwrap_or(self.steps).max(self.steps)
    }
}

/// Variable-projection B-KDE ([`super::varpro`]): after the B-KDE epochs (if any), full-batch
/// steps on `J(g) = min_A L(A, g)` with the exact solve inside every evaluation, keeping
/// the step of lowest validation error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VarproConfig {
    /// Most steps (0: off).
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
    /// The optimiser settings.
    pub fn settings(&self) -> Settings {
        Settings {
            steps: self.steps,
            optimizer: self.optimizer,
            lr: self.lr,
            memory: self.memory,
            patience: self.patience,
            tolerance: self.tolerance,
        }
    }
}

/// Stops that protect a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Guards {
    /// A recomputed A_KDE with a larger spectral radius counts as diverging and stops the run.
    pub max_spectral_radius: f64,
}

/// Everything a `bkde run` does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The preset this configuration started from.
    pub preset: String,
    pub system: SystemKind,
    /// Time step (default: the system's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
    /// Damping coefficient (default 0.3).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub damping: Option<f64>,
    /// RK4 substeps per dt (default: the system's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub substeps: Option<usize>,
    /// Raw Halton indices to draw (exclusive with `accepted_samples`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub raw_samples: Option<u64>,
    /// Accepted samples to draw.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accepted_samples: Option<u64>,
    pub halton_start: u64,
    /// Seed of the weight initialisation and of the mini-batch order.
    pub seed: u64,
    /// Hidden widths; the last is the number of learned observables `m`.
    pub hidden: Vec<usize>,
    /// Rows per mini-batch (0: the whole set, one step per epoch).
    pub batch_size: usize,
    /// Who trains: `auto` (native on the CPU, burn on a GPU), `burn`, `native`.
    #[serde(default)]
    pub trainer: TrainerKind,
    pub pretrain: PhaseConfig,
    pub bkde: PhaseConfig,
    pub rekde: RekdeConfig,
    /// How every `A` of the run is solved: `qr` (least squares on the rows) or `gram` (the
    /// paper's `A = Q R^+`).
    #[serde(default)]
    pub solver: Solver,
    /// Relative cut-off of the solve, in `[0, 1)` (qr: on the singular values of `Z`,
    /// default `max(N, m) eps`; gram: on the eigenvalues of `R`, default 1e-12).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rcond: Option<f64>,
    pub edmd: EdmdBaseline,
    pub validation: ValidationConfig,
    pub guards: Guards,
    /// Variable-projection B-KDE after the B-KDE epochs (`steps = 0`: off).
    #[serde(default)]
    pub varpro: VarproConfig,
    /// Stable variants of every fitted `A` (KDE, B-KDE, EDMD), evaluated beside them.
    #[serde(default)]
    pub stabilize: StabilizeOptions,
}

impl RunConfig {
    /// A named preset.
    pub fn preset(name: &str) -> Result<Self> {
        let pendulum = || RunConfig {
            preset: "pendulum".into(),
            system: SystemKind::Pendulum,
            dt: None,
            damping: None,
            substeps: None,
            // Halton indices 0..80000: the paper's 51,558 samples.
            raw_samples: Some(80_000),
            accepted_samples: None,
            halton_start: 0,
            seed: 1,
            hidden: vec![100, 100, 100],
            batch_size: 1024,
            trainer: TrainerKind::Auto,
            pretrain: PhaseConfig {
                epochs: 400,
                lr: 5e-4,
                lr_decay: 1.0,
                loss: Loss::Eq15,
                batch_size: None,
            },
            bkde: PhaseConfig {
                epochs: 200,
                lr: 5e-10,
                lr_decay: 1.0,
                loss: Loss::Eq15,
                batch_size: None,
            },
            rekde: RekdeConfig {
                at: vec![100],
                every: 0,
                plateau_patience: 0,
                plateau_tolerance: 1e-3,
                keep_best: false,
            },
            solver: Solver::Qr,
            rcond: None,
            edmd: EdmdBaseline {
                rbf: 100,
                width_factor: crate::observables::DEFAULT_WIDTH_FACTOR,
            },
            validation: ValidationConfig {
                count: 259,
                seed: crate::pipeline::DEFAULT_VALIDATION_SEED,
                steps: 101,
                horizon: Some(1000),
            },
            guards: Guards {
                max_spectral_radius: 2.0,
            },
            varpro: VarproConfig::default(),
            stabilize: StabilizeOptions::default(),
        };
        Ok(match name {
            "pendulum" => pendulum(),
            "pendulum-quick" => RunConfig {
                preset: name.into(),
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
                    method: crate::kde::Stabilize::Schur,
                    ..StabilizeOptions::default()
                },
                edmd: EdmdBaseline {
                    rbf: 100,
                    width_factor: crate::observables::DEFAULT_WIDTH_FACTOR,
                },
                validation: ValidationConfig {
                    count: 64,
                    ..pendulum().validation
                },
                ..pendulum()
            },
            "pendulum-tuned" => RunConfig {
                preset: name.into(),
                bkde: no_epochs(),
                rekde: tuned_rekde(),
                varpro: VarproConfig {
                    steps: 300,
                    patience: 40,
                    ..VarproConfig::default()
                },
                stabilize: StabilizeOptions {
                    method: crate::kde::Stabilize::Lstsq,
                    ..StabilizeOptions::default()
                },
                ..pendulum()
            },
            "cable3" => RunConfig {
                preset: name.into(),
                system: SystemKind::Cable3,
                raw_samples: None,
                accepted_samples: Some(36_074),
                hidden: vec![100, 100, 100, 500],
                // 1024 diverged twice at lr 1e-2 in the reference run; 4096 was stable.
                batch_size: 4096,
                pretrain: PhaseConfig {
                    epochs: 2500,
                    lr: 1e-2,
                    lr_decay: 0.999,
                    loss: Loss::Eq15,
                    batch_size: None,
                },
                bkde: PhaseConfig {
                    epochs: 1000,
                    lr: 1e-8,
                    lr_decay: 1.0,
                    loss: Loss::Eq15,
                    batch_size: None,
                },
                rekde: RekdeConfig {
                    at: vec![500],
                    ..pendulum().rekde
                },
                edmd: EdmdBaseline {
                    rbf: 500,
                    width_factor: crate::observables::DEFAULT_WIDTH_FACTOR,
                },
                validation: ValidationConfig {
                    count: 191,
                    seed: crate::pipeline::DEFAULT_VALIDATION_SEED,
                    steps: 200,
                    horizon: None,
                },
                ..pendulum()
            },
            other => {
                return Err(Error::invalid(
                    "preset",
                    other,
                    "pendulum, pendulum-quick, pendulum-tuned or cable3",
                ))
            }
        })
    }

    /// The preset `name` with a TOML document's keys and then `key=value` overrides
    /// applied, validated.
    pub fn resolve(name: &str, toml_text: Option<&str>, sets: &[String]) -> Result<Self> {
        let base = Self::preset(name)?;
        let mut value = toml::Value::try_from(&base)
            .map_err(|e| Error::Config(format!("preset {name}: {e}")))?;
        if let Some(text) = toml_text {
            let file: toml::Table =
                toml::from_str(text).map_err(|e| Error::Config(format!("config file: {e}")))?;
            apply(&mut value, file);
        }
        for s in sets {
            let (key, raw) = s.split_once('=').ok_or_else(|| {
                Error::Config(format!(
                    "--set {s}: expected key=value, e.g. pretrain.epochs=50"
                ))
            })?;
            let key = key.trim();
            // A TOML value (number, bool, array); anything else is taken as a string.
            let parsed = toml::from_str::<toml::Table>(&format!("v = {}", raw.trim()))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
            let mut patch = parsed;
            for part in key.split('.').rev() {
                if part.is_empty() {
                    return Err(Error::Config(format!("--set {s}: empty key")));
                }
                let mut t = toml::Table::new();
                t.insert(part.to_string(), patch);
                patch = toml::Value::Table(t);
            }
            if let toml::Value::Table(t) = patch {
                apply(&mut value, t);
            }
        }
        let cfg: RunConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config(e.message().to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| Error::Config(e.to_string()))
    }

    /// Checks every value; the first bad one is the error.
    pub fn validate(&self) -> Result<()> {
        self.system.build(self.system_options())?;
        if let Some(n) = self.substeps {
            crate::integrate::Integrator::new(n)?;
        }
        self.samples()?;
        super::network::check_architecture(1, &self.hidden)?;
        for (name, p) in [("pretrain", &self.pretrain), ("bkde", &self.bkde)] {
            if !(p.lr.is_finite() && p.lr > 0.0) {
                return Err(Error::invalid(
                    if name == "pretrain" {
                        "pretrain.lr"
                    } else {
                        "bkde.lr"
                    },
                    p.lr,
                    "a finite number > 0",
                ));
            }
            if !(p.lr_decay.is_finite() && p.lr_decay > 0.0 && p.lr_decay <= 1.0) {
                return Err(Error::invalid(
                    if name == "pretrain" {
                        "pretrain.lr_decay"
                    } else {
                        "bkde.lr_decay"
                    },
                    p.lr_decay,
                    "a number in (0, 1]",
                ));
            }
        }
        if let Some(&e) = self
            .rekde
            .at
            .iter()
            .find(|&&e| e == 0 || e > self.bkde.epochs)
        {
            return Err(Error::invalid(
                "rekde.at",
                e,
                "epochs from 1 to bkde.epochs",
            ));
        }
        if !(self.rekde.plateau_tolerance.is_finite() && self.rekde.plateau_tolerance >= 0.0) {
            return Err(Error::invalid(
                "rekde.plateau_tolerance",
                self.rekde.plateau_tolerance,
                "a finite number >= 0",
            ));
        }
        self.kde_options().validated()?;
        if !(self.edmd.width_factor.is_finite() && self.edmd.width_factor > 0.0) {
            return Err(Error::invalid(
                "edmd.width_factor",
                self.edmd.width_factor,
                "a finite number > 0",
            ));
        }
        if self.validation.count == 0 {
            return Err(Error::invalid("validation.count", 0, "at least 1"));
        }
        if self.validation.steps == 0 {
            return Err(Error::invalid("validation.steps", 0, "at least 1"));
        }
        if let Some(0) = self.validation.horizon {
            return Err(Error::invalid("validation.horizon", 0, "at least 1"));
        }
        let v = &self.varpro;
        if !(v.lr.is_finite() && v.lr > 0.0) {
            return Err(Error::invalid("varpro.lr", v.lr, "a finite number > 0"));
        }
        if v.memory == 0 {
            return Err(Error::invalid("varpro.memory", 0, "at least 1"));
        }
        if !(v.tolerance.is_finite() && v.tolerance >= 0.0) {
            return Err(Error::invalid(
                "varpro.tolerance",
                v.tolerance,
                "a finite number >= 0",
            ));
        }
        self.stabilize.validated()?;
        if !(self.guards.max_spectral_radius.is_finite() && self.guards.max_spectral_radius > 0.0) {
            return Err(Error::invalid(
                "guards.max_spectral_radius",
                self.guards.max_spectral_radius,
                "a finite number > 0",
            ));
        }
        Ok(())
    }

    /// The KDE solve this configuration asks for.
    pub fn kde_options(&self) -> KdeOptions {
        KdeOptions {
            solver: self.solver,
            rcond: self.rcond,
        }
    }

    /// The system overrides.
    pub fn system_options(&self) -> SystemOptions {
        SystemOptions {
            dt: self.dt,
            damping: self.damping,
            u_max: None,
        }
    }

    /// The sample request (exactly one of the two counts).
    pub fn samples(&self) -> Result<SampleRequest> {
        match (self.raw_samples, self.accepted_samples) {
            (Some(n), None) => Ok(SampleRequest::Raw(n)),
            (None, Some(n)) => Ok(SampleRequest::Accepted(n)),
            (Some(_), Some(_)) => Err(Error::Config(
                "give raw_samples or accepted_samples, not both".into(),
            )),
            (None, None) => Err(Error::Config(
                "give the sample count: raw_samples or accepted_samples".into(),
            )),
        }
        .and_then(|r| match r {
            SampleRequest::Raw(0) | SampleRequest::Accepted(0) => Err(Error::EmptySampleSet(
                "a sample count of 0 was requested (expected at least 1)".into(),
            )),
            r => Ok(r),
        })
    }
}

/// No B-KDE epochs of the paper's kind: the presets that bootstrap do it by variable
/// projection ([`VarproConfig`]), which measured ×100–×1000 lower one-step errors than the
/// full-batch Adam schedule with a recompute after every step that it replaces (README,
/// "B-KDE by variable projection").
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

/// Applies one override: a patch that sets one of the two sample counts clears the other
/// (they are exclusive), then the patch is merged.
fn apply(value: &mut toml::Value, patch: toml::Table) {
    if let toml::Value::Table(t) = value {
        for (key, other) in [
            ("raw_samples", "accepted_samples"),
            ("accepted_samples", "raw_samples"),
        ] {
            if patch.contains_key(key) && !patch.contains_key(other) {
                t.remove(other);
            }
        }
    }
    merge(value, toml::Value::Table(patch));
}

/// Merges `patch` into `base`: tables key by key, anything else replaced.
fn merge(base: &mut toml::Value, patch: toml::Value) {
    match (base, patch) {
        (toml::Value::Table(b), toml::Value::Table(p)) => {
            for (k, v) in p {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_valid_and_round_trips_through_toml() {
        for name in PRESETS {
            let cfg = RunConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            let text = cfg.to_toml().unwrap();
            let back = RunConfig::resolve(name, Some(&text), &[]).unwrap();
            assert_eq!(back, cfg, "{name}");
        }
    }

    #[test]
    fn overrides_apply_in_order_and_bad_values_are_named() {
        let cfg = RunConfig::resolve(
            "pendulum",
            Some("batch_size = 256\n[pretrain]\nepochs = 7\n"),
            &["pretrain.epochs=9".into(), "hidden=[8, 8]".into()],
        )
        .unwrap();
        assert_eq!(cfg.batch_size, 256);
        assert_eq!(cfg.pretrain.epochs, 9);
        assert_eq!(cfg.pretrain.lr, 5e-4);
        assert_eq!(cfg.hidden, vec![8, 8]);
        let cfg = RunConfig::resolve("pendulum", None, &["accepted_samples=500".into()]).unwrap();
        assert_eq!(cfg.samples().unwrap(), SampleRequest::Accepted(500));

        let err = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            RunConfig::resolve("pendulum", None, &sets)
                .unwrap_err()
                .to_string()
        };
        assert!(err(&["pretrain.lr=-1"]).contains("pretrain.lr"));
        assert!(err(&["pretrain.lr_decay=1.5"]).contains("lr_decay"));
        assert!(err(&["hidden=[]"]).contains("hidden"));
        assert!(err(&["rcond=1.0"]).contains("rcond"));
        assert!(err(&["rekde.at=[500]"]).contains("rekde.at"));
        assert!(err(&["raw_samples=0"]).contains("empty sample set"));
        assert!(err(&["pretrain.epoch=3"]).contains("unknown field"));
        assert!(err(&["dt=nan"]).contains("dt"));
        assert!(err(&["batch_size"]).contains("key=value"));
        assert!(err(&["varpro.lr=0"]).contains("varpro.lr"));
        assert!(err(&["varpro.memory=0"]).contains("varpro.memory"));
        assert!(err(&["varpro.optimizer=sgd"]).contains("unknown variant"));
        assert!(err(&["stabilize.rho_max=-1"]).contains("stabilize.rho_max"));
        assert!(err(&["stabilize.method=clip"]).contains("unknown variant"));
        assert!(err(&["validation.horizon=0"]).contains("validation.horizon"));
        // A config.toml written before these keys existed parses with them off.
        let mut table: toml::Table =
            toml::from_str(&RunConfig::preset("pendulum").unwrap().to_toml().unwrap()).unwrap();
        table.remove("varpro");
        table.remove("stabilize");
        let old: RunConfig = toml::Value::Table(table).try_into().unwrap();
        assert_eq!(old.varpro, VarproConfig::default());
        assert_eq!(old.stabilize.method, crate::kde::Stabilize::None);
        assert!(RunConfig::preset("pendulum-fast").is_err());
    }
}

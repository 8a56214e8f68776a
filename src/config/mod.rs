//! Typed configurations: the B-KDE run's ([`RunConfig`]), its presets and the paper's
//! numbers ([`presets`]), and the overrides a user applies to them ([`overrides`]).
//!
//! Resolution order: preset, then a TOML file (any subset of the keys), then each `key=value`
//! (`--set` on the command line). The resolved configuration is written into the run
//! directory as `config.toml` and is itself a valid `--config` file. Code builds
//! configurations as structs (`Preset::PendulumQuick.config()` and field updates); the
//! `key=value` form is for users.

pub mod overrides;
pub mod presets;

pub use presets::{
    defaults, paper, paper_batch, Paper, Preset, SystemDefaults, DEFAULT_VALIDATION_SEED,
    FILE_DEFAULTS, PAPER,
};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::kde::{KdeOptions, Solver, StabilizeOptions};
use crate::sampling::SampleRequest;
use crate::system::{SystemOptions, SystemSpec};

/// The encoder's training options (what a phase's gradient steps minimise, each phase's
/// settings, variable projection's), named in configurations.
pub use crate::encoder::options::{
    Loss, Objective, Optimizer, PhaseConfig, RekdeConfig, TrainerKind, VarproConfig,
};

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
    /// Validation trajectories read from this file (`.npy` n x T x d or CSV
    /// `traj,step,<states>`) instead of integrated from a seeded draw (`count` and `seed`
    /// are then unused; the rollouts are as long as the file's trajectories, at most
    /// `horizon`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectories: Option<std::path::PathBuf>,
}

impl ValidationConfig {
    /// Steps of the evaluation rollouts.
    pub fn horizon(&self) -> usize {
        self.horizon.unwrap_or(self.steps).max(self.steps)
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
#[non_exhaustive]
pub struct RunConfig {
    /// The preset this configuration started from.
    pub preset: Preset,
    /// A built-in system's name or a system file's path.
    pub system: SystemSpec,
    /// Time step (default: the system's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
    /// Damping coefficient (default 0.3).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub damping: Option<f64>,
    /// RK substeps per dt (default: the system's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub substeps: Option<usize>,
    /// Runge–Kutta method of the training pairs and the validation truth: `rk4` (the
    /// paper's) or `rk8` (DOP853's eighth-order method), on the CPU and the GPU alike.
    #[serde(default)]
    pub integrator: crate::integrate::RkMethod,
    /// Raw Halton indices to draw (exclusive with `accepted_samples`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub raw_samples: Option<u64>,
    /// Accepted samples to draw.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accepted_samples: Option<u64>,
    /// Training pairs from a file instead of QMC samples of the system:
    /// `data = { pairs = "pairs.npy" }` or `{ trajectories = "runs.csv" }`
    /// ([`crate::data::files`]); the sample counts and `halton_start` are then unused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data: Option<crate::data::DataFile>,
    pub halton_start: u64,
    /// The point set of the QMC pairs: `sampler = { kind = "sobol", seed = 3 }`, or
    /// `--set sampler.kind=scrambled-halton` (default, and absent from a written
    /// configuration: the paper's Halton sequence).
    #[serde(default, skip_serializing_if = "crate::sampling::Sampler::is_default")]
    pub sampler: crate::sampling::Sampler,
    /// Fit the KDE step again on this many randomisations of the sampler (seeds `seed,
    /// seed + 1, …`, the pretrained encoder fixed) and report the mean ± standard error of
    /// its headline numbers (`kde_replicates` in metrics.json); 1: the run's fit alone.
    /// Needs a randomised sampler (`sampler.kind`, or `sampler.shift`).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub replicates: usize,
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
    /// `preset` with a TOML document's keys and then `key=value` overrides applied,
    /// validated.
    pub fn resolve(preset: Preset, toml_text: Option<&str>, sets: &[String]) -> Result<Self> {
        let cfg: RunConfig = overrides::resolve(&preset.config(), toml_text, sets)?;
        cfg.check()?;
        Ok(cfg)
    }

    /// The preset a configuration starts from: the one asked for, else the `preset` key of
    /// the TOML document (a run's `config.toml` names its own, so that it reproduces the
    /// run: the keys it leaves out are that preset's), else `pendulum-quick`. Asking for
    /// another preset than the document's is an error.
    pub fn base_preset(asked: Option<Preset>, toml_text: Option<&str>) -> Result<Preset> {
        let in_file = match toml_text {
            None => None,
            Some(text) => {
                let table: toml::Table =
                    toml::from_str(text).map_err(|e| Error::Config(format!("config file: {e}")))?;
                match table.get("preset") {
                    None => None,
                    Some(toml::Value::String(s)) => Some(s.parse::<Preset>()?),
                    Some(v) => {
                        return Err(Error::Config(format!(
                            "config file: preset = {v} is not a preset's name"
                        )))
                    }
                }
            }
        };
        match (asked, in_file) {
            (Some(a), Some(f)) if a != f => Err(Error::Config(format!(
                "--preset {a}, but the configuration file is of preset {f}: leave --preset out \
                 (the file's preset is the base) or remove the file's preset line"
            ))),
            (Some(a), _) => Ok(a),
            (None, Some(f)) => Ok(f),
            (None, None) => Ok(Preset::PendulumQuick),
        }
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| Error::Config(e.to_string()))
    }

    /// Checks every value; the first bad one is the error.
    pub fn check(&self) -> Result<()> {
        self.system.build(self.system_options())?;
        if let Some(n) = self.substeps {
            crate::integrate::Integrator::new(n)?;
        }
        self.samples()?;
        if self.replicates == 0 {
            return Err(Error::invalid("replicates", 0, "at least 1"));
        }
        if self.replicates > 1 && (!self.sampler.is_randomised() || self.data.is_some()) {
            return Err(Error::Conflict {
                given: format!(
                    "replicates = {} of {}",
                    self.replicates,
                    if self.data.is_some() {
                        "pairs from a data file"
                    } else {
                        "the unrandomised Halton sequence (every replicate the same points)"
                    }
                ),
                expected: "a randomised sampler's QMC pairs (sampler.kind = \"sobol\", \
                           \"scrambled-halton\" or \"random\", or sampler.shift = true)"
                    .into(),
            });
        }
        crate::encoder::model::check_architecture(1, &self.hidden)?;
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
        self.kde_options().check()?;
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
        self.varpro.check()?;
        self.stabilize.check()?;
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

    /// What the encoder's trainer reads of this configuration.
    pub fn trainer_options(&self) -> crate::encoder::options::TrainerOptions {
        crate::encoder::options::TrainerOptions {
            seed: self.seed,
            hidden: self.hidden.clone(),
            batch_size: self.batch_size,
            pretrain: self.pretrain.clone(),
            bkde: self.bkde.clone(),
            kde: self.kde_options(),
            varpro: self.varpro.clone(),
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
            (Some(_), Some(_)) => Err(Error::Conflict {
                given: "raw_samples and accepted_samples were both given".into(),
                expected: "give one".into(),
            }),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A value of the wrong type is an error that names its key, table included, from
    /// `--set` and from a file alike.
    #[test]
    fn type_errors_name_the_key_and_its_table() {
        for (set, key) in [
            ("pretrain.epochs=abc", "pretrain.epochs:"),
            ("hidden=5", "hidden:"),
            ("seed=-1", "seed:"),
            ("validation.horizon=x", "validation.horizon:"),
        ] {
            let e = RunConfig::resolve(Preset::Pendulum, None, &[set.into()])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{set}: {e}");
        }
        let e = RunConfig::resolve(Preset::Pendulum, Some("[bkde]\nlr = \"fast\"\n"), &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("bkde.lr:"), "{e}");
    }

    #[test]
    fn every_preset_is_valid_and_round_trips_through_toml() {
        use crate::util::choice::Choice;
        for &preset in Preset::ALL {
            let cfg = preset.config();
            cfg.check().unwrap();
            let text = cfg.to_toml().unwrap();
            assert!(text.contains(&format!("preset = \"{preset}\"")), "{text}");
            let back = RunConfig::resolve(preset, Some(&text), &[]).unwrap();
            assert_eq!(back, cfg, "{preset}");
        }
    }

    #[test]
    fn overrides_apply_in_order_and_bad_values_are_named() {
        let cfg = RunConfig::resolve(
            Preset::Pendulum,
            Some("batch_size = 256\n[pretrain]\nepochs = 7\n"),
            &["pretrain.epochs=9".into(), "hidden=[8, 8]".into()],
        )
        .unwrap();
        assert_eq!(cfg.batch_size, 256);
        assert_eq!(cfg.pretrain.epochs, 9);
        assert_eq!(cfg.pretrain.lr, 5e-4);
        assert_eq!(cfg.hidden, vec![8, 8]);
        let cfg =
            RunConfig::resolve(Preset::Pendulum, None, &["accepted_samples=500".into()]).unwrap();
        assert_eq!(cfg.samples().unwrap(), SampleRequest::Accepted(500));

        let err = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            RunConfig::resolve(Preset::Pendulum, None, &sets)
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
            toml::from_str(&Preset::Pendulum.config().to_toml().unwrap()).unwrap();
        table.remove("varpro");
        table.remove("stabilize");
        let old: RunConfig = toml::Value::Table(table).try_into().unwrap();
        assert_eq!(old.varpro, VarproConfig::default());
        assert_eq!(old.stabilize.method, crate::kde::Stabilize::None);
        assert!("pendulum-fast".parse::<Preset>().is_err());
        let err = RunConfig::resolve(Preset::Pendulum, None, &["preset=pendulum-fast".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown variant"), "{err}");
    }
}

/// `1`, serde's default of [`RunConfig::replicates`].
fn one() -> usize {
    1
}

/// Whether `n` is 1 (a configuration without replicates writes none).
fn is_one(n: &usize) -> bool {
    *n == 1
}

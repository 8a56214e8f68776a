//! `metrics.json` of each run directory, as typed documents: every key is a field of a
//! `#[derive(Serialize)]` struct here, so the keys the docs promise (docs/outputs.md) are
//! the compiler's to keep. Non-finite numbers are written as `null`, as serde_json writes
//! them; nothing else is.

use std::collections::BTreeMap;

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::encoder::trainer::{EpochRecord, KdeEvent, RcondPoint};
use crate::experiment::bkde::{BkdeRun, VarproReport};
use crate::experiment::edmd::{EdmdRun, FitOn};
use crate::experiment::inputs::{InputRun, InputsConfig};
use crate::experiment::select::Selection;
use crate::experiment::VarproSummary;
use crate::experiment::{Failure, Method};
use crate::fit::eval::{ErrorStats, Rollout};
use crate::integrate::RkMethod;
use crate::kde::{Diagnostics, Reduced, Solver, Stabilized};
use crate::observables::Observables;
use crate::sampling::SampleRequest;
use crate::system::{Interval, SystemSpec};
use crate::util::timings::Timings;

/// A solve's diagnostics (the EDMD fit, the swap, every recompute, the baselines).
#[derive(Debug, Serialize)]
pub struct DiagnosticsJson<'a> {
    pub solver: Solver,
    pub reduction: Reduced,
    pub n_samples: usize,
    pub n_observables: usize,
    pub n_inputs: usize,
    pub rcond: f64,
    pub rank: usize,
    pub sigma_max: f64,
    pub sigma_min: f64,
    pub sigma_cut: f64,
    pub cond_z: f64,
    pub cond_r: f64,
    pub spectral_radius: f64,
    pub leading_eigenvalues: &'a [[f64; 2]],
    pub train_state_mse: f64,
    pub train_loss: f64,
    pub warnings: Vec<String>,
}

impl<'a> From<&'a Diagnostics> for DiagnosticsJson<'a> {
    fn from(d: &'a Diagnostics) -> Self {
        Self {
            solver: d.solver,
            reduction: d.reduction,
            n_samples: d.n_samples,
            n_observables: d.n_observables,
            n_inputs: d.n_inputs,
            rcond: d.rcond,
            rank: d.rank,
            sigma_max: d.sigma_max,
            sigma_min: d.sigma_min,
            sigma_cut: d.sigma_cut,
            cond_z: d.cond_z,
            cond_r: d.cond_r,
            spectral_radius: d.spectral_radius,
            leading_eigenvalues: &d.leading_eigenvalues,
            train_state_mse: d.train.state_mse,
            train_loss: d.train.loss,
            warnings: d.warnings(),
        }
    }
}

/// MAE statistics of every rollout: `{rollout: {mean, std}}`.
pub struct MaeJson<'a>(pub &'a [(Rollout, ErrorStats)]);

impl Serialize for MaeJson<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (r, stats) in self.0 {
            map.serialize_entry(r.key(), &StatsJson(stats))?;
        }
        map.end()
    }
}

/// One rollout's `{mean, std}` per step and variable.
pub struct StatsJson<'a>(pub &'a ErrorStats);

impl Serialize for StatsJson<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(2))?;
        map.serialize_entry("mean", &self.0.mean)?;
        map.serialize_entry("std", &self.0.std)?;
        map.end()
    }
}

/// A method's stable variant: the stabilisation's report (method, `rho_max`, `rho_before`,
/// `rho_after`, `moved`, the one-step errors `before` and `after`, `iterations`) and `mae`
/// as for the method.
#[derive(Serialize)]
pub struct StableJson<'a> {
    #[serde(flatten)]
    pub report: &'a Stabilized,
    pub mae: MaeJson<'a>,
}

/// The stable variant of `m`, when it has one.
pub fn stable_json(m: &Method) -> Option<StableJson<'_>> {
    m.stable.as_ref().map(|st| StableJson {
        report: &st.report,
        mae: MaeJson(&st.mae),
    })
}

/// The RBF dictionary of an EDMD run.
#[derive(Serialize)]
pub struct RbfJson {
    pub count: usize,
    pub sigma_normalised: f64,
}

/// `metrics.json` of `bkde edmd`.
#[derive(Serialize)]
pub struct EdmdMetrics<'a> {
    pub system: SystemSpec,
    pub device: &'a str,
    /// The precision of the sampling, flow map and reductions: `f64` (the CPU, or a GPU at
    /// `--gpu-precision f64`), `df64` or `f32`.
    pub precision: crate::backend::gpu::precision::Precision,
    pub state_names: &'a [String],
    pub system_params: &'a serde_json::Value,
    pub substeps: usize,
    /// The training pairs' Runge–Kutta method.
    pub integrator: RkMethod,
    /// How the validation truth was integrated: `{"method", "substeps"}`.
    pub truth_integrator: serde_json::Value,
    pub n_samples: usize,
    pub raw_count: u64,
    /// The point set of the QMC pairs: its kind, seed and shift.
    pub sampler: crate::sampling::Sampler,
    pub fit_data: FitOn,
    /// Where the training pairs came from (as in `bkde run`'s metrics).
    pub data: &'a crate::data::DataSource,
    /// The dictionary as built ([`Observables::describe`]).
    pub dictionary: serde_json::Value,
    /// The RBFs, for an RBF dictionary.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rbf: Option<RbfJson>,
    pub singular_values: &'a [f64],
    pub n_validation: usize,
    pub steps: usize,
    pub mae: MaeJson<'a>,
    pub stable: Option<StableJson<'a>>,
    /// The selection that chose the dictionary and cut-off (`--select`): every
    /// candidate's held-out scores and the choice.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub selection: Option<&'a Selection>,
    /// The training of the dictionary's parameters (`--train-steps`): the objective and
    /// held-out error per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub training: Option<&'a VarproSummary>,
    /// The replicates (`--replicates R`): mean ± standard error of every headline number,
    /// and each replicate's row.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replicates: Option<&'a crate::experiment::replicates::Replicates>,
    /// `--target-error`: the bound, every size tried with its measured error, and whether
    /// the last met the bound.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_error: Option<&'a crate::experiment::target::TargetReport>,
    /// A merged run (`bkde merge`): its shards' ranges, rows, devices and seconds, and the
    /// merge's seconds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards: Option<&'a crate::experiment::shard::ShardReport>,
    pub timings: &'a Timings,
    /// The fit's diagnostics, at the top level.
    #[serde(flatten)]
    pub fit: DiagnosticsJson<'a>,
}

impl<'a> From<&'a EdmdRun> for EdmdMetrics<'a> {
    fn from(run: &'a EdmdRun) -> Self {
        Self {
            system: run.config.system.clone(),
            device: &run.device,
            precision: run.precision,
            state_names: &run.state_names,
            system_params: &run.system_params,
            substeps: run.substeps,
            integrator: run.config.integrator,
            truth_integrator: serde_json::json!({
                "method": run.truth_integrator.method(),
                "substeps": run.truth_integrator.substeps(),
            }),
            n_samples: run.n_samples,
            raw_count: run.raw_count,
            sampler: run.config.sampler,
            fit_data: run.config.fit_data,
            data: &run.data,
            dictionary: run.dictionary.describe(),
            rbf: run.dictionary.as_rbf().map(|r| RbfJson {
                count: r.count(),
                sigma_normalised: r.sigma(),
            }),
            singular_values: &run.model.singular_values,
            n_validation: run.validation.n_traj(),
            steps: run.validation.n_states() - 1,
            mae: MaeJson(&run.method.mae),
            stable: stable_json(&run.method),
            selection: run.selection.as_ref(),
            training: run.training.as_ref(),
            replicates: run.replicates.as_ref(),
            target_error: run.target.as_ref(),
            shards: run.shards.as_ref(),
            timings: &run.timings,
            fit: DiagnosticsJson {
                // The run's: the fit's, the data's and the rollouts'.
                warnings: run.warnings(),
                ..(&run.model.diagnostics).into()
            },
        }
    }
}

/// A KDE solve of a run: the swap or a recompute, its diagnostics at the same level.
#[derive(Serialize)]
pub struct EventJson<'a> {
    pub epoch: usize,
    pub state_mse_before: f64,
    pub state_mse_after: f64,
    pub loss_before: f64,
    pub loss_after: f64,
    pub seconds: f64,
    #[serde(flatten)]
    pub fit: DiagnosticsJson<'a>,
}

impl<'a> From<&'a KdeEvent> for EventJson<'a> {
    fn from(e: &'a KdeEvent) -> Self {
        Self {
            epoch: e.epoch,
            state_mse_before: e.state_mse_before,
            state_mse_after: e.state_mse_after,
            loss_before: e.loss_before,
            loss_after: e.loss_after,
            seconds: e.seconds,
            fit: (&e.diagnostics).into(),
        }
    }
}

/// One method of a run.
#[derive(Serialize)]
pub struct MethodJson<'a> {
    pub spectral_radius: f64,
    pub train_state_mse: f64,
    pub dim: usize,
    pub mae: MaeJson<'a>,
    pub stable: Option<StableJson<'a>>,
}

/// The devices of a run.
#[derive(Serialize)]
pub struct DevicesJson<'a> {
    pub compute: &'a str,
    pub train: &'a str,
}

/// The network of a run.
#[derive(Serialize)]
pub struct NetworkJson<'a> {
    pub hidden: &'a [usize],
    pub dim: usize,
}

/// The equilibrium predictor of a run.
#[derive(Serialize)]
pub struct EquilibriumJson<'a> {
    pub state: &'a [f64],
    pub mae: StatsJson<'a>,
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Complete,
    Failed,
}

/// `metrics.json` of `bkde run`.
#[derive(Serialize)]
pub struct BkdeMetrics<'a> {
    pub status: Status,
    pub failure: Option<&'a Failure>,
    pub warnings: Vec<String>,
    pub preset: crate::config::Preset,
    pub system: SystemSpec,
    pub device: DevicesJson<'a>,
    /// The precision of the sampling, flow map and reductions (as in `bkde edmd`'s).
    pub precision: crate::backend::gpu::precision::Precision,
    pub state_names: &'a [String],
    pub system_params: &'a serde_json::Value,
    pub substeps: usize,
    /// The Runge–Kutta method of the training pairs and the validation truth.
    pub integrator: crate::integrate::RkMethod,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from: `{"kind": "qmc" | "pairs" | "trajectories", "path", "pairs", "trajectories"}`.
    pub data: &'a crate::data::DataSource,
    pub network: NetworkJson<'a>,
    pub solver: Solver,
    pub history: &'a [EpochRecord],
    pub swap: Option<EventJson<'a>>,
    pub rekdes: Vec<EventJson<'a>>,
    pub rcond_sweep: &'a [RcondPoint],
    pub swap_singular_values: &'a [f64],
    pub edmd_fit: Option<DiagnosticsJson<'a>>,
    pub bkde_epoch: Option<usize>,
    pub varpro: Option<&'a VarproReport>,
    /// By method key (`pretrain`, `kde`, `bkde`, `edmd`).
    pub methods: BTreeMap<&'static str, MethodJson<'a>>,
    pub equilibrium: Option<EquilibriumJson<'a>>,
    /// The re-encoded MAE per method at the summary steps: `{method: {step: [per state]}}`.
    pub mae_reencode_at_steps: BTreeMap<&'static str, BTreeMap<String, &'a [f64]>>,
    pub n_validation: usize,
    pub steps: usize,
    pub validation_pair_steps: usize,
    /// `replicates = R`: the KDE step fitted on R randomisations of the sampler (the
    /// pretrained encoder fixed), with `edmd --replicates`'s statistics.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kde_replicates: Option<&'a crate::experiment::replicates::Replicates>,
    pub timings: &'a Timings,
}

impl<'a> From<&'a BkdeRun> for BkdeMetrics<'a> {
    fn from(run: &'a BkdeRun) -> Self {
        let methods = run
            .methods
            .iter()
            .map(|m| {
                (
                    m.kind.key(),
                    MethodJson {
                        spectral_radius: m.spectral_radius,
                        train_state_mse: m.train_state_mse,
                        dim: m.a.nrows(),
                        mae: MaeJson(&m.mae),
                        stable: stable_json(m),
                    },
                )
            })
            .collect();
        let steps = run.summary_steps();
        let mae_reencode_at_steps = run
            .methods
            .iter()
            .map(|m| {
                let at = steps
                    .iter()
                    .map(|&s| (s.to_string(), &m.stats(Rollout::Reencode).mean[s][..]))
                    .collect();
                (m.kind.key(), at)
            })
            .collect();
        Self {
            status: if run.failure.is_some() {
                Status::Failed
            } else {
                Status::Complete
            },
            failure: run.failure.as_ref(),
            warnings: run.warnings(),
            preset: run.config.preset,
            system: run.config.system.clone(),
            device: DevicesJson {
                compute: &run.compute_device,
                train: &run.train_device,
            },
            precision: run.compute_precision,
            state_names: &run.state_names,
            system_params: &run.system_params,
            substeps: run.substeps,
            integrator: run.config.integrator,
            n_samples: run.n_samples,
            raw_count: run.raw_count,
            data: &run.data,
            network: NetworkJson {
                hidden: &run.config.hidden,
                dim: crate::observables::Observables::dim(&run.model),
            },
            solver: run.config.solver,
            history: &run.history,
            swap: run.swap.as_ref().map(EventJson::from),
            rekdes: run.rekdes.iter().map(EventJson::from).collect(),
            rcond_sweep: &run.rcond_sweep,
            swap_singular_values: &run.swap_singular_values,
            edmd_fit: run.edmd.as_ref().map(DiagnosticsJson::from),
            bkde_epoch: run.bkde_epoch,
            varpro: run.varpro.as_ref(),
            methods,
            equilibrium: run.equilibrium.as_ref().map(|(x, s)| EquilibriumJson {
                state: x,
                mae: StatsJson(s),
            }),
            mae_reencode_at_steps,
            n_validation: run.validation.n_traj(),
            steps: run.validation.n_states() - 1,
            validation_pair_steps: run.config.validation.steps,
            kde_replicates: run.kde_replicates.as_ref(),
            timings: &run.timings,
        }
    }
}

/// One method of a fit with inputs.
#[derive(Serialize)]
pub struct InputMethodJson<'a> {
    pub fit: DiagnosticsJson<'a>,
    pub b_norm: f64,
    pub stable: Option<&'a crate::control::StablePair>,
    pub mae: MaeJson<'a>,
}

/// The timings of `bkde fit-inputs`: `pairs_s` is the sampling and the forced flow map.
#[derive(Serialize)]
pub struct InputTimingsJson {
    pub pairs_s: f64,
    pub kde_s: f64,
    pub varpro_s: f64,
    pub edmd_s: f64,
    pub validation_s: f64,
    pub evaluate_s: f64,
}

/// The variable-projection settings of `bkde fit-inputs`' `config`.
#[derive(Serialize)]
pub struct VarproSettingsJson {
    pub steps: usize,
    pub optimizer: crate::config::Optimizer,
    pub lr: f64,
    pub memory: usize,
    pub patience: usize,
    pub tolerance: f64,
}

/// `bkde fit-inputs`' configuration as `metrics.json` records it.
#[derive(Serialize)]
pub struct InputsConfigJson {
    pub samples: SampleRequest,
    pub halton_start: u64,
    /// The point set over state × input, when not the Halton sequence.
    #[serde(skip_serializing_if = "crate::sampling::Sampler::is_default")]
    pub sampler: crate::sampling::Sampler,
    pub kde: crate::kde::KdeOptions,
    pub varpro: VarproSettingsJson,
    pub objective: crate::config::Objective,
    pub edmd_centres: usize,
    pub edmd_width: f64,
    pub stabilize: Option<f64>,
    pub n_val: usize,
    pub steps: usize,
    pub seed: u64,
}

impl From<&InputsConfig> for InputsConfigJson {
    fn from(c: &InputsConfig) -> Self {
        let v = &c.varpro;
        Self {
            samples: c.samples,
            halton_start: c.halton_start,
            sampler: c.sampler,
            kde: c.kde,
            varpro: VarproSettingsJson {
                steps: v.steps,
                optimizer: v.optimizer,
                lr: v.lr,
                memory: v.memory,
                patience: v.patience,
                tolerance: v.tolerance,
            },
            objective: v.objective,
            edmd_centres: c.edmd.rbf,
            edmd_width: c.edmd.width_factor,
            stabilize: c.stabilize,
            n_val: c.n_val,
            steps: c.steps,
            seed: c.seed,
        }
    }
}

/// `metrics.json` of `bkde fit-inputs`.
#[derive(Serialize)]
pub struct InputsMetrics<'a> {
    pub system: SystemSpec,
    pub system_params: &'a serde_json::Value,
    pub state_names: &'a [String],
    pub input_names: Vec<String>,
    pub input_bounds: Vec<Interval>,
    /// The Runge–Kutta method and substeps of the forced flow map.
    pub integrator: crate::integrate::RkMethod,
    pub substeps: usize,
    pub n_samples: usize,
    pub raw_count: u64,
    /// Where the training pairs came from (as in `bkde run`'s metrics).
    pub data: &'a crate::data::DataSource,
    pub n_validation: usize,
    pub steps: usize,
    pub kept: crate::experiment::MethodKind,
    /// By method key (`kde`, `bkde`, `edmd`).
    pub methods: BTreeMap<&'static str, InputMethodJson<'a>>,
    pub varpro: Option<&'a VarproSummary>,
    /// The KDE model's replicates (`--replicates R`), as in `bkde edmd`'s metrics.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replicates: Option<&'a crate::experiment::replicates::Replicates>,
    /// `--target-error`: as in `bkde edmd`'s metrics.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_error: Option<&'a crate::experiment::target::TargetReport>,
    pub timings: InputTimingsJson,
    pub config: InputsConfigJson,
}

impl<'a> InputsMetrics<'a> {
    /// The document of `run`, whose system's inputs are `names` in `bounds`.
    pub fn new(run: &'a InputRun, names: Vec<String>, bounds: Vec<Interval>) -> Self {
        let t = &run.timings;
        Self {
            system: run.system.clone(),
            system_params: &run.system_params,
            state_names: &run.state_names,
            input_names: names,
            input_bounds: bounds,
            integrator: run.integrator.method(),
            substeps: run.integrator.substeps(),
            n_samples: run.n_samples,
            raw_count: run.raw_count,
            data: &run.data,
            n_validation: run.truth.n_traj(),
            steps: run.truth.n_states() - 1,
            kept: run.kept,
            methods: run
                .methods
                .iter()
                .map(|m| {
                    (
                        m.kind().key(),
                        InputMethodJson {
                            fit: (&m.diagnostics).into(),
                            b_norm: m.b().norm(),
                            stable: m.stable.as_ref(),
                            mae: MaeJson(&m.method.mae),
                        },
                    )
                })
                .collect(),
            varpro: run.varpro.as_ref(),
            replicates: run.replicates.as_ref(),
            target_error: run.target.as_ref(),
            timings: InputTimingsJson {
                pairs_s: t.sample_s + t.flow_s,
                kde_s: t.kde_s,
                varpro_s: t.varpro_s,
                edmd_s: t.edmd_s,
                validation_s: t.validation_s,
                evaluate_s: t.evaluate_s,
            },
            config: (&run.config).into(),
        }
    }
}

//! Argument groups several commands share, and the value parsers of every command.

use anyhow::Result;
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use clap::Args;

use bkde::backend::device::{DeviceChoice, Selected};
use bkde::backend::gpu::{GpuOptions, GpuPrecision};
use bkde::experiment::target::{TargetError, TargetOn};
use bkde::integrate::RkMethod;
use bkde::sampling::{SampleRequest, Sampler, SamplerKind};
use bkde::system::SystemSpec;
use bkde::util::choice::Choice;
use bkde::SystemOptions;

/// The values of a library enum as clap's possible values, each with its help.
pub fn choice<T: Choice + Clone + Send + Sync>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(
        T::ALL
            .iter()
            .map(|v| PossibleValue::new(v.key()).help(v.help())),
    )
    .map(|s| T::from_key(&s).expect("clap accepts only the possible values"))
}

/// `--steps`: one rule for every command, at least one step.
pub fn parse_steps(s: &str) -> std::result::Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        Ok(_) => Err("the number of steps must be at least 1".into()),
        Err(e) => Err(format!("`{s}`: {e}")),
    }
}

/// A count in scientific notation allowed (`1e6`), a whole number from 1 to 1e12.
pub fn parse_count(s: &str) -> std::result::Result<u64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && v >= 1.0 && v.fract() == 0.0 && v <= 1e12 {
        Ok(v as u64)
    } else {
        Err(format!("`{s}` is not a whole number from 1 to 1e12"))
    }
}

/// Replicates of a fit and the sampling error they are grown to (`edmd`, `fit-inputs`).
#[derive(Args, Debug, Clone)]
pub struct ReplicateArgs {
    /// Fit the model on R randomisations of the sampler (seeds --sampler-seed, +1, ...) and
    /// report the mean and standard error of its one-step error, MAE, eigenvalues and the
    /// spread of A (needs a randomised sampler).
    /// (Default 1; 4 with --target-error.)
    #[arg(long)]
    pub replicates: Option<usize>,
    /// Double every replicate's samples (appended to its factor, nothing refitted) until the
    /// replicates' relative standard error of the held-out one-step MAE (or of A: --target-on
    /// a) is below E, and report the N chosen; the model written is replicate 0's at that N
    /// (needs a randomised sampler).
    #[arg(long, value_name = "E")]
    pub target_error: Option<f64>,
    /// What --target-error bounds: one-step (the held-out one-step MAE, largest over the
    /// states) or a (the mean Koopman matrix, Frobenius norm).
    #[arg(long, value_parser = choice::<TargetOn>(), default_value_t = TargetOn::OneStep)]
    pub target_on: TargetOn,
    /// Raw indices per replicate past which --target-error stops doubling (default 2^24;
    /// scientific notation allowed).
    #[arg(long, value_name = "N", value_parser = parse_count)]
    pub max_raw: Option<u64>,
}

impl ReplicateArgs {
    /// The target error asked for.
    pub fn target(&self) -> Option<TargetError> {
        self.target_error.map(|value| {
            let mut t = TargetError::new(value);
            t.on = self.target_on;
            if let Some(max) = self.max_raw {
                t.max_raw = max;
            }
            t
        })
    }

    /// The replicates: as given, else 4 with a target error and 1 without.
    pub fn count(&self) -> usize {
        self.replicates
            .unwrap_or(if self.target_error.is_some() { 4 } else { 1 })
    }
}

/// The point set the QMC pairs are drawn from.
#[derive(Args, Debug, Clone)]
pub struct SamplerArgs {
    /// The points: halton (the paper's, unscrambled), scrambled-halton (random digit
    /// permutations, Owen 2017), sobol (Joe-Kuo direction numbers, Owen-scrambled), random
    /// (plain Monte Carlo). The randomised ones are made on the host on either device.
    #[arg(long, value_parser = choice::<SamplerKind>(), default_value_t = SamplerKind::Halton)]
    pub sampler: SamplerKind,
    /// Seed of the randomisation (replicate r uses seed + r).
    #[arg(long, default_value_t = 0)]
    pub sampler_seed: u64,
    /// A Cranley-Patterson random shift of every point (any sampler; the Halton sequence
    /// becomes randomised).
    #[arg(long)]
    pub shift: bool,
}

impl SamplerArgs {
    /// The sampler the flags describe.
    pub fn sampler(&self) -> Sampler {
        Sampler {
            kind: self.sampler,
            seed: self.sampler_seed,
            shift: self.shift,
        }
    }
}

/// Where the heavy work runs.
#[derive(Args, Debug, Clone)]
pub struct DeviceArgs {
    /// auto: a hardware GPU if there is one, else the CPU; gpu: any adapter, software ones
    /// included (error if none); cpu: the f64 reference path.
    #[arg(long, value_parser = choice::<DeviceChoice>(), default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
    /// Use the GPU adapter whose name contains this (case-insensitive); also BKDE_ADAPTER.
    #[arg(long)]
    pub adapter: Option<String>,
    /// The precision of every GPU kernel: auto (f64 where the adapter has it, else df64),
    /// f64, df64 or f32.
    #[arg(long, value_parser = choice::<GpuPrecision>(), default_value_t = GpuPrecision::Auto)]
    pub gpu_precision: GpuPrecision,
}

impl DeviceArgs {
    /// Opens the device, warning once when `auto` falls back to the CPU.
    pub fn select(&self) -> Result<Selected> {
        let opts = GpuOptions {
            adapter: self.adapter.clone(),
            precision: self.gpu_precision,
            ..Default::default()
        };
        let selected = bkde::backend::device::select(self.device, &opts)?;
        if let Some(w) = &selected.warning {
            eprintln!("warning: {w}");
        }
        if let Some(ctx) = &selected.gpu {
            let s = ctx.summary();
            eprintln!(
                "GPU adapter: {} ({} backend, {}; kernels in {}, --gpu-precision {})",
                s.name,
                s.backend,
                s.device_type,
                s.precision.real().wgsl(),
                s.precision
            );
            if s.software {
                eprintln!(
                    "warning: {} is a software adapter: it runs on the CPU, slower than \
                     --device cpu",
                    s.name
                );
            }
        }
        Ok(selected)
    }
}

/// The system and its adjustable parameters.
#[derive(Args, Debug)]
pub struct SystemArgs {
    /// Which system: pendulum, cable3, or a system file (e.g. systems/duffing.toml; see
    /// docs/systems.md).
    #[arg(long)]
    pub system: SystemSpec,
    /// Time step of the discrete map (default: pendulum 0.1, cable3 0.02).
    #[arg(long, allow_hyphen_values = true)]
    pub dt: Option<f64>,
    /// Viscous damping coefficient b (default 0.3).
    #[arg(long, allow_hyphen_values = true)]
    pub damping: Option<f64>,
    /// Input bound: |u_i| <= u_max (default: pendulum 10 N m, cable3 0.05 m of winch).
    #[arg(long, allow_hyphen_values = true)]
    pub u_max: Option<f64>,
    /// RK substeps per time step (default: pendulum 20, cable3 100).
    #[arg(long)]
    pub substeps: Option<usize>,
    /// Runge–Kutta method of the flow map: rk4 (the paper's) or rk8 (the eighth-order
    /// method of DOP853), on the CPU and the GPU alike.
    #[arg(long, value_parser = choice::<RkMethod>(), default_value_t = RkMethod::Rk4)]
    pub integrator: RkMethod,
}

impl SystemArgs {
    pub fn options(&self) -> SystemOptions {
        SystemOptions {
            dt: self.dt,
            damping: self.damping,
            u_max: self.u_max,
        }
    }
}

/// How many Halton points to draw.
#[derive(Args, Debug)]
#[group(multiple = false)]
pub struct CountArgs {
    /// Number of raw Halton indices to draw (those in the energy region are kept).
    #[arg(long)]
    pub raw: Option<u64>,
    /// Number of accepted samples to draw.
    #[arg(long)]
    pub accepted: Option<u64>,
}

impl CountArgs {
    pub fn request(&self) -> Option<SampleRequest> {
        self.raw
            .map(SampleRequest::Raw)
            .or(self.accepted.map(SampleRequest::Accepted))
    }
}

/// Training data and validation trajectories from files instead of sampled and integrated
/// (`.npy` or CSV; the layouts are in docs/data.md).
#[derive(Args, Debug, Clone, Default)]
pub struct DataArgs {
    /// Training pairs from a file instead of QMC samples: a 2-D .npy with the columns
    /// [x | y], or a CSV with the header <states>,<states>_next.
    #[arg(long, value_name = "FILE", conflicts_with = "trajectories")]
    pub pairs: Option<std::path::PathBuf>,
    /// Training trajectories from a file (every consecutive pair of states a training
    /// pair): a .npy of shape n x T x d, or a CSV traj,step,<states> as `bkde simulate`
    /// writes.
    #[arg(long, value_name = "FILE")]
    pub trajectories: Option<std::path::PathBuf>,
    /// Validation trajectories from a file (the same layouts as --trajectories) instead of
    /// integrated from seeded initial states.
    #[arg(long, value_name = "FILE", conflicts_with = "val_states")]
    pub val_trajectories: Option<std::path::PathBuf>,
}

impl DataArgs {
    /// The training data file, if one was given.
    pub fn file(&self) -> Option<bkde::data::DataFile> {
        use bkde::data::DataFile;
        match (&self.pairs, &self.trajectories) {
            (Some(p), _) => Some(DataFile::Pairs(p.clone())),
            (None, Some(t)) => Some(DataFile::Trajectories(t.clone())),
            (None, None) => None,
        }
    }
}

//! `bkde edmd`: a fixed dictionary (Gaussian RBFs or orthogonal polynomials) fitted on the
//! QMC pairs (KDE with that dictionary) or on trajectory pairs (classic EDMD), validated,
//! written as a run directory.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::args::{
    choice, parse_steps, CountArgs, DataArgs, DeviceArgs, ReplicateArgs, SamplerArgs, SystemArgs,
};
use crate::progress::Bars;
use bkde::data::read_states_csv;
use bkde::experiment::edmd::{self, EdmdConfig, FitOn};
use bkde::experiment::{
    DictionaryArgs, DictionaryKind, DictionarySpec, EncoderSpec, Env, SavedObservables, SelectArgs,
    TruthIntegrator, Validation, DEFAULT_DEGREE, DEFAULT_RBF_COUNT, DEFAULT_VALIDATION_SEED,
};
use bkde::integrate::RkMethod;
use bkde::kde::{KdeOptions, Solver, Stabilize, StabilizeOptions};
use bkde::observables::polynomial::IndexSet;
use bkde::observables::switching::SwitchForm;
use bkde::report::summary::EdmdSummary;
use bkde::report::OutputDir;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    #[command(flatten)]
    sampler: SamplerArgs,
    #[command(flatten)]
    replicates: ReplicateArgs,
    /// The dictionary: rbf (Gaussian RBFs, --rbf*), thin-plate (thin-plate splines r^2 ln r
    /// at the RBF centres, no width), legendre or chebyshev (orthogonal polynomials on the
    /// state box, --degree, --index-set), or legendre+rbf, legendre+thin-plate,
    /// legendre+switch (unions; switch: a switched system's switching functions along
    /// drifted states, --switch-form, --switch-times, --switch-degree); the state is always
    /// in it.
    #[arg(long, value_parser = choice::<DictionaryKind>(), default_value_t = DictionaryKind::Rbf)]
    dictionary: DictionaryKind,
    /// Fit A on a saved model's observables instead of a dictionary: DIR is a run directory
    /// or its model/ (the encoder a `bkde run` learned, or a `bkde edmd` dictionary): the
    /// KDE step of that encoder at this run's samples (--shard spreads it over machines).
    #[arg(long, value_name = "DIR", conflicts_with_all = [
        "select", "encoder", "dictionary", "rbf", "rbf_centres", "rbf_width", "degree",
    ])]
    observables: Option<PathBuf>,
    /// Largest polynomial degree (legendre, chebyshev).
    #[arg(long, default_value_t = DEFAULT_DEGREE)]
    degree: usize,
    /// Which multi-indices up to --degree: total (|alpha| <= degree) or hyperbolic
    /// (prod (alpha_i + 1) <= degree + 1).
    #[arg(long, value_parser = choice::<IndexSet>(), default_value_t = IndexSet::Total)]
    index_set: IndexSet,
    /// Coordinates that are angles (0-based, comma-separated): the polynomial dictionaries
    /// take the trigonometric family 1, cos k x, sin k x in them, 2 pi-periodic.
    #[arg(long, value_delimiter = ',')]
    angles: Vec<usize>,
    /// Choose the dictionary and cut-off on held-out QMC pairs (never the validation set)
    /// from a grid: by default Legendre total degrees and 100/200/400 RBFs (and Legendre 2
    /// with switch integrals for a switched system), each with rcond 0, 1e-13, 1e-11 and
    /// the default; --select-degrees, --select-rbf and --select-rcond replace parts of it,
    /// and --dictionary legendre+switch adds that union (--degree, --switch-*). The scores
    /// are in metrics.json.
    #[arg(long)]
    select: bool,
    /// Polynomial degrees of the selection grid, comma-separated (0: none; basis:
    /// --dictionary's if it is a polynomial one, else legendre; --index-set).
    #[arg(long, value_delimiter = ',', requires = "select")]
    select_degrees: Option<Vec<usize>>,
    /// RBF counts of the selection grid, comma-separated (0: none).
    #[arg(long, value_delimiter = ',', requires = "select")]
    select_rbf: Option<Vec<usize>>,
    /// Unions of Legendre polynomials and RBFs in the selection grid, comma-separated
    /// `DEGREE:RBFS` pairs (e.g. 11:24,12:11), with --index-set.
    #[arg(long, value_delimiter = ',', value_parser = parse_union, requires = "select")]
    select_union: Option<Vec<(usize, usize)>>,
    /// Cut-offs of the selection grid, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        requires = "select",
        allow_hyphen_values = true
    )]
    select_rcond: Option<Vec<f64>>,
    /// The switch observables (legendre+switch): integrals (the two moments of
    /// max(s_i, 0) over the step, along the RK4-drifted path through the times) or values
    /// (max(s_i, 0) at each midpoint-drifted time) [default: integrals].
    #[arg(long, value_parser = choice::<SwitchForm>())]
    switch_form: Option<SwitchForm>,
    /// Drift times of the switch observables (legendre+switch): 0, dt/(n-1), ..., dt
    /// [default: 9].
    #[arg(long)]
    switch_times: Option<usize>,
    /// Degree of the Legendre polynomials that multiply each switch observable (0: the
    /// constant alone) [default: 1].
    #[arg(long)]
    switch_degree: Option<usize>,
    /// Number of Gaussian RBFs (centres: first Halton points of the energy region).
    #[arg(long, default_value_t = DEFAULT_RBF_COUNT)]
    rbf: usize,
    /// RBF centres, CSV with a header of state names (overrides --rbf).
    #[arg(long)]
    rbf_centres: Option<PathBuf>,
    /// RBF width sigma in box-normalised units (overrides --rbf-width-factor).
    #[arg(long, allow_hyphen_values = true)]
    rbf_width: Option<f64>,
    /// RBF width as a multiple of the mean centre spacing.
    #[arg(long, allow_hyphen_values = true, default_value_t = bkde::observables::DEFAULT_WIDTH_FACTOR)]
    rbf_width_factor: f64,
    /// How A is solved: qr, least squares on the rows (exact); gram, the paper's
    /// A = Q R^+ (normal equations).
    #[arg(long, value_parser = choice::<Solver>(), default_value_t = Solver::Qr)]
    solver: Solver,
    /// Relative cut-off in [0, 1): on the singular values of Z for qr (default
    /// max(N, m) eps), on the eigenvalues of R for gram (default 1e-12).
    #[arg(long, allow_hyphen_values = true)]
    rcond: Option<f64>,
    /// Runge–Kutta method of the validation truth (default: as the training pairs, see
    /// --integrator); rk8 measures errors against the exact flow.
    #[arg(long, value_parser = choice::<RkMethod>())]
    truth_integrator: Option<RkMethod>,
    /// Substeps of the validation truth (default: as the training pairs).
    #[arg(long)]
    truth_substeps: Option<usize>,
    /// Fit on QMC pairs (KDE with RBFs) or on trajectory pairs (classic EDMD).
    #[arg(long, value_parser = choice::<FitOn>(), default_value_t = FitOn::Qmc)]
    fit_data: FitOn,
    /// Validation initial states, CSV with a header of state names (replaces the seeded draw).
    #[arg(long)]
    val_states: Option<PathBuf>,
    #[command(flatten)]
    data: DataArgs,
    /// Number of seeded validation trajectories (default: pendulum 259, cable3 191).
    #[arg(long, conflicts_with = "val_states")]
    n_val: Option<usize>,
    /// Seed of the validation initial states.
    #[arg(long, default_value_t = DEFAULT_VALIDATION_SEED)]
    seed: u64,
    /// Steps per validation trajectory (default: pendulum 101, cable3 200).
    #[arg(long, value_parser = parse_steps)]
    steps: Option<usize>,
    /// Also evaluate A made stable: schur (the real-Schur projection onto rho(A) <=
    /// --rho-max), lstsq (the least-squares fit under that constraint) or norm (the
    /// least-squares fit under ||A||_2 <= --rho-max, a contraction).
    #[arg(long, value_parser = choice::<Stabilize>(), default_value_t = Stabilize::None)]
    stabilize: Stabilize,
    /// Largest eigenvalue modulus of the stable A.
    #[arg(long, default_value_t = 1.0)]
    rho_max: f64,
    /// Train the RBFs' centres and width (of an rbf or thin-plate dictionary, or a union's
    /// RBF part) and an --encoder's weights by variable projection for at most this many
    /// L-BFGS steps before the fit:
    /// the one-step error of the exact A on four in five of the pairs, the step of lowest
    /// error on the held-out fifth kept (0: off).
    #[arg(long, default_value_t = 0)]
    train_steps: usize,
    /// Add an encoder (an MLP with Mish; hidden widths, comma-separated, the last its number
    /// of observables) to the dictionary: a union whose encoder --train-steps trains with
    /// the rest fixed, so it learns what the fixed dictionary misses.
    #[arg(long, value_delimiter = ',', conflicts_with = "select")]
    encoder: Option<Vec<usize>>,
    /// Seed of the encoder's initial weights.
    #[arg(long, default_value_t = 0, requires = "encoder")]
    encoder_seed: u64,
    /// The training's largest change of a parameter in one step (centres in box-normalised
    /// units, the width as ln sigma).
    #[arg(long, default_value_t = 1e-2)]
    train_lr: f64,
    /// Compute only shard K of N of the run (1 <= K <= N): its share of the sampler's
    /// index range, reduced into a factor file (--save-factor) that `bkde merge` merges
    /// with the other shards' into the run this command would make in one process. Needs a
    /// raw index count (--raw), no --select, --train-steps or replicates.
    #[arg(
        long,
        value_name = "K/N",
        requires = "save_factor",
        conflicts_with = "output_dir"
    )]
    shard: Option<String>,
    /// The shard's factor file to write (atomically).
    #[arg(long, value_name = "FILE", requires = "shard")]
    save_factor: Option<PathBuf>,
    /// Run directory to write (metrics.json, A.npy, CSVs).
    #[arg(long, required_unless_present = "shard")]
    output_dir: Option<PathBuf>,
    /// Replace the output directory even when another command wrote it (its own runs are
    /// always replaced).
    #[arg(long)]
    replace: bool,
}

/// `DEGREE:RBFS`, e.g. `11:24`.
fn parse_union(s: &str) -> std::result::Result<(usize, usize), String> {
    let bad = || format!("expected DEGREE:RBFS (e.g. 11:24), got {s:?}");
    let (p, m) = s.split_once(':').ok_or_else(bad)?;
    Ok((
        p.trim().parse().map_err(|_| bad())?,
        m.trim().parse().map_err(|_| bad())?,
    ))
}

/// The arguments after `edmd` on this process's command line (what a factor file keeps for
/// `bkde merge`).
fn own_args() -> Vec<String> {
    let all: Vec<String> = std::env::args().collect();
    let at = all
        .iter()
        .skip(1)
        .position(|s| s == "edmd")
        .map_or(all.len(), |i| i + 2);
    all[at.min(all.len())..].to_vec()
}

/// Parses `edmd`'s arguments as the command line does (`bkde merge` on a factor file's).
pub fn parse(args: &[String]) -> Result<Args> {
    #[derive(clap::Parser, Debug)]
    #[command(name = "edmd")]
    struct Edmd {
        #[command(flatten)]
        args: Args,
    }
    use clap::Parser;
    Ok(Edmd::try_parse_from(std::iter::once("edmd".to_string()).chain(args.iter().cloned()))?.args)
}

impl Args {
    /// This run as the one-process run that `bkde merge` makes of its shards: written to
    /// `output_dir`, on `device`.
    pub fn merged_into(mut self, output_dir: PathBuf, replace: bool, device: DeviceArgs) -> Self {
        self.shard = None;
        self.save_factor = None;
        self.output_dir = Some(output_dir);
        self.replace = replace;
        self.device = device;
        self
    }
}

pub fn exec(a: Args) -> Result<()> {
    if let Some(shard) = &a.shard {
        return exec_shard(&a, shard);
    }
    exec_with(a, None)
}

/// `--shard K/N --save-factor F`: the shard's factor file, nothing else.
fn exec_shard(a: &Args, shard: &str) -> Result<()> {
    let shard = bkde::kde::factor_file::ShardSpec::parse(shard)?;
    let path = a
        .save_factor
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("--shard needs --save-factor FILE"))?;
    let config = config_of(a)?;
    bkde::experiment::shard::shard_range(&config)?;
    bkde::report::output::check_output_file(path)?;
    let dev = a.device.select()?;
    let t = Instant::now();
    let bars = Bars::new();
    let file = bkde::experiment::shard::edmd_shard(
        &config,
        shard,
        &Env::new(dev.compute.as_ref()).with_progress(&bars),
        Some(own_args()),
    )?;
    let bytes = file.to_bytes()?;
    bkde::report::output::write_atomic(path, &bytes)?;
    let p = &file.header.pieces[0];
    println!(
        "shard {}: indices {}..{} of {}..{}, {} rows, {} factor ({} x {}, {}) in {:.2} s on {}",
        shard.label(),
        p.range[0],
        p.range[1],
        file.header.whole[0],
        file.header.whole[1],
        p.rows,
        file.header.sums,
        file.header.matrix_rows,
        2 * file.header.m + file.header.p,
        bkde::report::output::human_bytes(bytes.len() as u64),
        t.elapsed().as_secs_f64(),
        p.device
    );
    println!("wrote {}", path.display());
    Ok(())
}

/// The configuration of `a` (files it names read, values checked).
fn config_of(a: &Args) -> Result<EdmdConfig> {
    let kind = a.system.system.clone();
    let mut config = EdmdConfig::new(kind.clone());
    config.system_options = a.system.options();
    config.substeps = a.system.substeps;
    config.integrator = a.system.integrator;
    config.truth = TruthIntegrator {
        method: a.truth_integrator,
        substeps: a.truth_substeps,
    };
    // Building the system also checks --dt and --damping before any file is read.
    let names = kind.build(config.system_options)?.state_names();
    if let Some(r) = a.count.request() {
        config.samples = r;
    }
    config.sampler = a.sampler.sampler();
    config.target_error = a.replicates.target();
    config.replicates = a.replicates.count();
    let select = a.select.then(|| {
        let mut s = SelectArgs::default();
        s.degrees = a.select_degrees.clone();
        s.rbf = a.select_rbf.clone();
        s.unions = a.select_union.clone();
        s.rconds = a.select_rcond.clone();
        s
    });
    let mut args = DictionaryArgs::default();
    args.kind = a.dictionary;
    args.rbf = a.rbf;
    args.rbf_centres = a
        .rbf_centres
        .as_ref()
        .map(|path| read_states_csv(path, names))
        .transpose()?;
    args.rbf_width = a.rbf_width;
    args.rbf_width_factor = a.rbf_width_factor;
    args.degree = a.degree;
    args.index_set = a.index_set;
    args.angles = a.angles.clone();
    args.switch.form = a.switch_form;
    args.switch.times = a.switch_times;
    args.switch.degree = a.switch_degree;
    args.encoder = a.encoder.as_ref().map(|hidden| EncoderSpec {
        hidden: hidden.clone(),
        seed: a.encoder_seed,
    });
    args.select = select;
    let chosen = args.into_spec(kind.build(config.system_options)?.as_ref())?;
    config.dictionary = chosen.dictionary;
    config.select = chosen.select;
    if let Some(dir) = &a.observables {
        let model = bkde::report::model::load_for(dir, Some(&kind))?;
        config.dictionary = DictionarySpec::Saved(SavedObservables {
            path: dir.clone(),
            method: model.info.method.clone(),
            dictionary: std::sync::Arc::new(model.observables),
        });
    }
    config.kde = KdeOptions {
        solver: a.solver,
        rcond: a.rcond,
    };
    config.fit_data = a.fit_data;
    config.data = a.data.file();
    config.steps = a.steps;
    config.stabilize = StabilizeOptions {
        method: a.stabilize,
        rho_max: a.rho_max,
        ..StabilizeOptions::default()
    };
    config.train = bkde::config::VarproConfig {
        steps: a.train_steps,
        lr: a.train_lr,
        ..Default::default()
    };
    config.check()?;
    Ok(config)
}

/// A merged factor file, its name and the merge's seconds (`bkde merge`).
pub struct MergedFile<'a> {
    pub file: &'a bkde::kde::factor_file::FactorFile,
    pub name: &'a str,
    pub merge_s: f64,
}

/// The run of `a`, or with `merged` the run of its shards' merged factor (`bkde merge`).
pub fn exec_with(a: Args, merged: Option<MergedFile<'_>>) -> Result<()> {
    let mut config = config_of(&a)?;
    let kind = a.system.system.clone();
    let names = kind.build(config.system_options)?.state_names();
    // The factor checked against this configuration before any output is staged.
    let merged = merged
        .map(|m| bkde::experiment::shard::merged(&config, m.file, m.name, m.merge_s))
        .transpose()?;
    let output_dir = a
        .output_dir
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("--output-dir is required"))?;
    // The destination is checked (and staged) before any work.
    let out = OutputDir::create_replacing(output_dir, "edmd", a.replace)?;
    config.validation = match (&a.val_states, &a.data.val_trajectories) {
        (Some(path), _) => Validation::states(read_states_csv(path, names)?, names.len())?,
        (None, Some(path)) => {
            Validation::trajectories(path, kind.build(config.system_options)?.as_ref())?
        }
        (None, None) => Validation::Seeded {
            count: a
                .n_val
                .unwrap_or(bkde::config::defaults(&kind).validation.0),
            seed: a.seed,
        },
    };
    let dev = a.device.select()?;
    let t = Instant::now();
    let bars = Bars::new();
    let run = edmd::run_with(
        &config,
        &Env::new(dev.compute.as_ref()).with_progress(&bars),
        merged.as_ref(),
    )?;
    let committed = bkde::report::write_edmd(&run, out)?;
    println!(
        "{}",
        EdmdSummary {
            run: &run,
            seconds: t.elapsed().as_secs_f64()
        }
    );
    super::print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    Ok(())
}

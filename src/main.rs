//! The `bkde` command line: a thin layer over the library.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use bkde::data::read_states_csv;
use bkde::device::{DeviceChoice, Selected};
use bkde::edmd::{self, EdmdConfig, FitOn};
use bkde::encoder::RunConfig;
use bkde::eval::Rollout;
use bkde::gpu::{GpuContext, GpuOptions};
use bkde::kde::{Diagnostics, KdeOptions, Solver, Stabilize, StabilizeOptions};
use bkde::pipeline::{summary_steps, Setup, Validation};
use bkde::progress::Progress;
use bkde::report::csv::write_states_csv;
use bkde::report::OutputDir;
use bkde::sampling::{sample, SampleRequest};
use bkde::{Observables, RbfWidth, SystemKind, SystemOptions};

/// Koopman models of nonlinear systems from Quasi-Monte Carlo inner products (B-KDE).
#[derive(Parser, Debug)]
#[command(name = "bkde", version, about, long_about = None)]
struct Cli {
    /// Worker threads for the CPU path (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Draw Halton samples of a system's energy region and write them as CSV.
    Sample(SampleArgs),
    /// Integrate the true dynamics from initial states read from CSV.
    Simulate(SimulateArgs),
    /// Fit a Koopman matrix with a Gaussian RBF dictionary (EDMD / KDE) and validate it.
    Edmd(EdmdArgs),
    /// Learn neural observables with B-KDE (pretraining, KDE swap, B-KDE) and evaluate them
    /// against EDMD: the paper's experiments, with figures.
    Run(RunArgs),
    /// Roll a saved model (`bkde run`'s run directory or its model/) out from initial states.
    Predict(PredictArgs),
    /// Fit a model with inputs, z' = A z + B u, from a saved encoder: QMC pairs over
    /// state x input, KDE with inputs (exact solve), optional B-KDE and EDMD with inputs,
    /// open-loop errors under random inputs.
    FitInputs(FitInputsArgs),
    /// Model predictive control with a saved model with inputs, closed on the true system.
    Control(ControlArgs),
    /// Measure CPU and GPU throughput across sample counts (points/s, RK4 substeps/s, GFLOP/s).
    Bench(BenchArgs),
    /// List the GPU adapters wgpu can see, best first.
    Adapters,
}

/// Where the heavy work runs.
#[derive(Args, Debug, Clone)]
struct DeviceArgs {
    /// auto: a hardware GPU if there is one, else the CPU; gpu: any adapter, software ones
    /// included (error if none); cpu: the f64 reference path.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    device: DeviceChoice,
    /// Use the GPU adapter whose name contains this (case-insensitive); also BKDE_ADAPTER.
    #[arg(long)]
    adapter: Option<String>,
    /// Accumulate the GPU Gram reduction in emulated double-f32 even where the adapter has f64.
    #[arg(long)]
    emulate_f64: bool,
}

impl DeviceArgs {
    /// Opens the device, warning once when `auto` falls back to the CPU.
    fn select(&self) -> Result<Selected> {
        let opts = GpuOptions {
            adapter: self.adapter.clone(),
            force_emulated_f64: self.emulate_f64,
            ..Default::default()
        };
        let selected = bkde::device::select(self.device, &opts)?;
        if let Some(w) = &selected.warning {
            eprintln!("warning: {w}");
        }
        if let Some(ctx) = &selected.gpu {
            let s = ctx.summary();
            eprintln!(
                "GPU adapter: {} ({} backend, {})",
                s.name, s.backend, s.device_type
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

#[derive(Args, Debug)]
struct RunArgs {
    /// Starting configuration: pendulum (Table I), pendulum-quick (seconds on a CPU),
    /// pendulum-tuned (Table I pretraining, then the B-KDE schedule that improves on KDE), cable3 (Table II).
    #[arg(long, default_value = "pendulum-quick")]
    preset: String,
    /// TOML file with any subset of the configuration's keys (see a run's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set pretrain.epochs=50 --set hidden=[64,64] (repeatable;
    /// applied after --config).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// How every A of the run is solved (the same as --set solver=...): qr, least squares
    /// on the rows; gram, the paper's A = Q R^+.
    #[arg(long, value_enum)]
    solver: Option<Solver>,
    #[command(flatten)]
    device: DeviceArgs,
    /// Validation initial states, CSV with a header of state names (replaces the seeded draw).
    #[arg(long)]
    val_states: Option<PathBuf>,
    /// Start from a saved model's encoder and A (a run directory or its model/) instead of
    /// a fresh network; pretrain.epochs (0 allowed) continue from it. One pretraining then
    /// serves several B-KDE studies.
    #[arg(long)]
    init_model: Option<PathBuf>,
    /// Print the resolved configuration and exit.
    #[arg(long)]
    print_config: bool,
    /// Run directory to write (metrics.json, figures/, model/, CSVs, .npy).
    #[arg(long, required_unless_present = "print_config")]
    output_dir: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct PredictArgs {
    /// A run directory of `bkde run` (or its model/ directory).
    #[arg(long)]
    model: PathBuf,
    /// Initial states, CSV with a header of the model's state names.
    #[arg(long, short)]
    input: PathBuf,
    /// Number of steps to predict (at least 1).
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// reencode: lift the predicted state again every step (the paper's evaluation);
    /// linear: z_t = A^t z(x_0).
    #[arg(long, value_enum, default_value_t = Rollout::Reencode)]
    rollout: Rollout,
    /// Output CSV: traj,step,<state names> (not inside the model's directory).
    #[arg(long, short)]
    output: PathBuf,
    /// Use a model whose run failed (a guard stopped its training).
    #[arg(long)]
    allow_failed: bool,
    /// Roll out the model's stable A (A_stable.npy, saved by a run with stabilize) instead
    /// of the fitted one: what linear rollouts and MPC want.
    #[arg(long)]
    stable: bool,
    /// For a model with inputs: the input sequence, CSV with a header of the model's input
    /// names and one row per step (--steps rows), applied to every initial state.
    #[arg(long)]
    input_sequence: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct FitInputsArgs {
    /// A saved model (a run directory of `bkde run`, or its model/) whose encoder lifts the
    /// state; its A is not used.
    #[arg(long)]
    model: PathBuf,
    /// Where the sampling and the forced flow map run (the solve is the exact host QR).
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    /// First Halton index.
    #[arg(long, default_value_t = 0)]
    halton_start: u64,
    /// Input bound: |u_i| <= u_max (default: pendulum 10 N m, cable3 0.05 m of winch).
    #[arg(long)]
    u_max: Option<f64>,
    /// RK4 substeps per time step (default: the system's).
    #[arg(long)]
    substeps: Option<usize>,
    #[arg(long, value_enum, default_value_t = Solver::Qr)]
    solver: Solver,
    /// Relative cut-off of the solve (default: the solver's).
    #[arg(long)]
    rcond: Option<f64>,
    /// Variable-projection B-KDE steps with inputs (0: KDE only).
    #[arg(long, default_value_t = 0)]
    varpro_steps: usize,
    /// L-BFGS's largest parameter change per step.
    #[arg(long, default_value_t = 1e-3)]
    varpro_lr: f64,
    /// Stop B-KDE after this many steps without a 1e-3 relative validation gain.
    #[arg(long, default_value_t = 20)]
    varpro_patience: usize,
    /// RBF centres of the EDMD-with-inputs baseline (0: none).
    #[arg(long, default_value_t = 100)]
    edmd_centres: usize,
    /// RBF width as a multiple of the centre spacing.
    #[arg(long, default_value_t = 4.0)]
    edmd_width: f64,
    /// Make every fitted pair stable, rho(A) <= RHO (real-Schur projection of A, B refitted
    /// to the same rows): what MPC horizons want. The saved model is the stable pair.
    #[arg(long, value_name = "RHO")]
    stabilize: Option<f64>,
    /// Validation trajectories under random inputs (default: pendulum 259, cable3 191).
    #[arg(long)]
    n_val: Option<usize>,
    /// Steps per validation trajectory (default: pendulum 101, cable3 200).
    #[arg(long, value_parser = parse_steps)]
    steps: Option<usize>,
    /// Seed of the validation states and input sequences.
    #[arg(long, default_value_t = bkde::pipeline::DEFAULT_VALIDATION_SEED)]
    seed: u64,
    /// Run directory to write (metrics.json, A_/B_ matrices, MAE CSVs, model/).
    #[arg(long)]
    output_dir: PathBuf,
}

#[derive(Args, Debug)]
struct ControlArgs {
    /// A model with inputs (a run directory of `bkde fit-inputs`, or its model/).
    #[arg(long)]
    model: PathBuf,
    /// Initial state, comma-separated in the model's state order.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    x0: Vec<f64>,
    /// Target state, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    target: Vec<f64>,
    /// Prediction horizon H (steps).
    #[arg(long, default_value_t = 20)]
    horizon: usize,
    /// Closed-loop steps on the true system.
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// State weights Q, one per state or one for all (default 1 on the positions, the
    /// first half of the state, and 0.1 on the velocities).
    #[arg(long, value_delimiter = ',')]
    q: Option<Vec<f64>>,
    /// Input weights R, one per input or one for all (default 1e-2 each).
    #[arg(long, value_delimiter = ',')]
    r: Option<Vec<f64>>,
    /// Input reference of the |u - u_ref|_R term: `model` (the input that holds the target
    /// in the model with the current disturbance estimate, every step: least squares of
    /// the state rows of A z + B u + d = z at z(target)), `zero`, or comma-separated values.
    #[arg(long, default_value = "model", allow_hyphen_values = true)]
    u_ref: String,
    /// lifted: offset-free MPC, the model's last lifted one-step error held as a
    /// disturbance over the horizon; none: the model as it is.
    #[arg(long, value_enum, default_value_t = bkde::control::mpc::Disturbance::Lifted)]
    disturbance: bkde::control::mpc::Disturbance,
    /// Also run the same MPC with the true system linearised at the target (finite
    /// differences of the flow map, at the input that holds the target): the classic
    /// baseline, written to <output>_linearised.csv.
    #[arg(long)]
    baseline: bool,
    /// Settling band on the positions (the first half of the state), in state units.
    #[arg(long, default_value_t = 1e-2)]
    settle_tol: f64,
    /// RK4 substeps of the true system (default: the system's).
    #[arg(long)]
    substeps: Option<usize>,
    /// Closed-loop CSV: t,<states>,<inputs>,<target_states>,solve_ms,prediction_error.
    #[arg(long, short)]
    output: PathBuf,
    /// Figure of the closed loop (default: the output with .png).
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct BenchArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Measure the CPU too when a GPU is used (default: yes; --no-cpu to skip).
    #[arg(long)]
    no_cpu: bool,
    /// Sample counts, comma-separated, scientific notation allowed (default 1e3,1e4,1e5,1e6,
    /// and 1e7 on a hardware GPU).
    #[arg(long, value_delimiter = ',', value_parser = parse_count)]
    sizes: Option<Vec<u64>>,
    /// Minimum seconds each measurement repeats for.
    #[arg(long, default_value_t = 0.5)]
    min_seconds: f64,
    /// Measure only this solver's reduction (default: both, QR and Gram).
    #[arg(long, value_enum)]
    solver: Option<Solver>,
    /// Skip the training-epoch rows (Table I and Table II shapes, native CPU trainer).
    #[arg(long)]
    no_train: bool,
    /// Largest N for the reductions with 506 columns (their cost grows as m^2).
    #[arg(long, value_parser = parse_count, default_value = "1e5")]
    max_n_wide: u64,
    /// Measure only the kernels whose name contains one of these, comma-separated
    /// (e.g. `halton,sample`).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Write the table as JSON here.
    #[arg(long)]
    output: Option<PathBuf>,
}

/// `--steps`: one rule for every command, at least one step.
fn parse_steps(s: &str) -> std::result::Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        Ok(_) => Err("the number of steps must be at least 1".into()),
        Err(e) => Err(format!("`{s}`: {e}")),
    }
}

fn parse_count(s: &str) -> std::result::Result<u64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && v >= 1.0 && v.fract() == 0.0 && v <= 1e12 {
        Ok(v as u64)
    } else {
        Err(format!("`{s}` is not a whole number from 1 to 1e12"))
    }
}

/// The system and its adjustable parameters.
#[derive(Args, Debug)]
struct SystemArgs {
    /// Which system.
    #[arg(long, value_enum)]
    system: SystemKind,
    /// Time step of the discrete map (default: pendulum 0.1, cable3 0.02).
    #[arg(long, allow_hyphen_values = true)]
    dt: Option<f64>,
    /// Viscous damping coefficient b (default 0.3).
    #[arg(long, allow_hyphen_values = true)]
    damping: Option<f64>,
    /// Input bound: |u_i| <= u_max (default: pendulum 10 N m, cable3 0.05 m of winch).
    #[arg(long, allow_hyphen_values = true)]
    u_max: Option<f64>,
    /// RK4 substeps per time step (default: pendulum 20, cable3 100).
    #[arg(long)]
    substeps: Option<usize>,
}

impl SystemArgs {
    fn options(&self) -> SystemOptions {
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
struct CountArgs {
    /// Number of raw Halton indices to draw (those in the energy region are kept).
    #[arg(long)]
    raw: Option<u64>,
    /// Number of accepted samples to draw.
    #[arg(long)]
    accepted: Option<u64>,
}

impl CountArgs {
    fn request(&self) -> Option<SampleRequest> {
        self.raw
            .map(SampleRequest::Raw)
            .or(self.accepted.map(SampleRequest::Accepted))
    }
}

#[derive(Args, Debug)]
struct SampleArgs {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    /// First Halton index (index 0 is the corner of the box).
    #[arg(long, default_value_t = 0)]
    start: u64,
    /// Output CSV (header = state names).
    #[arg(long, short)]
    output: PathBuf,
}

#[derive(Args, Debug)]
struct SimulateArgs {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// Initial states, CSV with a header of state names.
    #[arg(long, short)]
    input: PathBuf,
    /// Number of time steps (at least 1).
    #[arg(long, value_parser = parse_steps)]
    steps: usize,
    /// Output CSV: traj,step,<state names>.
    #[arg(long, short)]
    output: PathBuf,
}

#[derive(Args, Debug)]
struct EdmdArgs {
    #[command(flatten)]
    system: SystemArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    count: CountArgs,
    /// Number of Gaussian RBFs (centres: first Halton points of the energy region).
    #[arg(long, default_value_t = 100)]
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
    #[arg(long, value_enum, default_value_t = Solver::Qr)]
    solver: Solver,
    /// Relative cut-off in [0, 1): on the singular values of Z for qr (default
    /// max(N, m) eps), on the eigenvalues of R for gram (default 1e-12).
    #[arg(long, allow_hyphen_values = true)]
    rcond: Option<f64>,
    /// Fit on QMC pairs (KDE with RBFs) or on trajectory pairs (classic EDMD).
    #[arg(long, value_enum, default_value_t = FitOn::Qmc)]
    fit_data: FitOn,
    /// Validation initial states, CSV with a header of state names (replaces the seeded draw).
    #[arg(long)]
    val_states: Option<PathBuf>,
    /// Number of seeded validation trajectories (default: pendulum 259, cable3 191).
    #[arg(long, conflicts_with = "val_states")]
    n_val: Option<usize>,
    /// Seed of the validation initial states.
    #[arg(long, default_value_t = bkde::pipeline::DEFAULT_VALIDATION_SEED)]
    seed: u64,
    /// Steps per validation trajectory (default: pendulum 101, cable3 200).
    #[arg(long, value_parser = parse_steps)]
    steps: Option<usize>,
    /// Also evaluate A made stable: schur (the real-Schur projection onto rho(A) <=
    /// --rho-max), lstsq (the least-squares fit under that constraint) or norm (the
    /// least-squares fit under ||A||_2 <= --rho-max, a contraction).
    #[arg(long, value_enum, default_value_t = Stabilize::None)]
    stabilize: Stabilize,
    /// Largest eigenvalue modulus of the stable A.
    #[arg(long, default_value_t = 1.0)]
    rho_max: f64,
    /// Run directory to write (metrics.json, A.npy, CSVs).
    #[arg(long)]
    output_dir: PathBuf,
}

/// Draws the library's progress with indicatif; hidden when stderr is not a terminal,
/// where a status line is printed at most every [`LOG_EVERY`] instead (long runs in CI
/// logs or under nohup are not silent for minutes).
struct Bars {
    current: Mutex<Option<(ProgressBar, Instant)>>,
    /// `None` on a terminal; else when the last status line was printed.
    log: Option<Mutex<Instant>>,
}

/// Interval of the status lines when stderr is not a terminal.
const LOG_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

impl Bars {
    fn new() -> Self {
        use std::io::IsTerminal;
        Self {
            current: Mutex::new(None),
            log: (!std::io::stderr().is_terminal()).then(|| Mutex::new(Instant::now())),
        }
    }

    /// Prints the bar's state as a line when not on a terminal and it is time to.
    fn log_line(&self, bar: &ProgressBar) {
        let Some(last) = &self.log else { return };
        let Ok(mut last) = last.lock() else { return };
        if last.elapsed() >= LOG_EVERY {
            *last = Instant::now();
            match bar.length() {
                Some(len) => eprintln!("{} [{}/{len}]", bar.message(), bar.position()),
                None => eprintln!("{}", bar.message()),
            }
        }
    }
}

impl Progress for Bars {
    fn begin(&self, phase: &str, total: Option<u64>) {
        let bar = match total {
            Some(n) => ProgressBar::new(n).with_style(
                ProgressStyle::with_template(
                    "{msg:40} [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            ),
            None => ProgressBar::new_spinner().with_style(
                ProgressStyle::with_template("{spinner} {msg:40} ({elapsed})")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            ),
        };
        bar.set_message(phase.to_string());
        bar.enable_steady_tick(std::time::Duration::from_millis(120));
        if let Ok(mut cur) = self.current.lock() {
            *cur = Some((bar, Instant::now()));
        }
    }
    fn advance(&self, done: u64) {
        if let Ok(cur) = self.current.lock() {
            if let Some((bar, _)) = cur.as_ref() {
                bar.set_position(done);
                self.log_line(bar);
            }
        }
    }
    fn message(&self, msg: &str) {
        if let Ok(cur) = self.current.lock() {
            if let Some((bar, _)) = cur.as_ref() {
                let phase = bar.message();
                let phase = phase.split(" | ").next().unwrap_or_default().to_string();
                bar.set_message(format!("{phase} | {msg}"));
                self.log_line(bar);
            }
        }
    }
    fn finish(&self) {
        if let Ok(mut cur) = self.current.lock() {
            if let Some((bar, t)) = cur.take() {
                bar.finish_and_clear();
                log::info!(
                    "{} done in {:.2} s",
                    bar.message(),
                    t.elapsed().as_secs_f64()
                );
            }
        }
    }
}

fn main() -> ExitCode {
    private_runtime_dir();
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn"))
        .format_timestamp(None)
        .init();
    // Ctrl-C, SIGTERM and SIGHUP remove the outputs staged so far, then exit as
    // interrupted. (The cleanup waits for a commit in progress: no run is left half moved.)
    watch_interrupts();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// Blocks SIGINT, SIGTERM and SIGHUP in every thread (call it before any thread starts:
/// they inherit the mask) and waits for them in one thread of its own, which removes the
/// staged outputs and exits with 130. No work happens in a signal handler.
fn watch_interrupts() {
    #[cfg(unix)]
    // SAFETY: the sigset is initialised by sigemptyset before use; pthread_sigmask and
    // sigwait only read it.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, sig);
        }
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        let watched = SigSet(set);
        let spawned = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                let set = watched;
                let mut sig = 0;
                while libc::sigwait(&set.0, &mut sig) != 0 {}
                let n = bkde::report::output::remove_staged();
                if n > 0 {
                    eprintln!("interrupted: removed the unfinished outputs; nothing was written");
                } else {
                    eprintln!("interrupted");
                }
                std::process::exit(128 + sig);
            });
        if spawned.is_err() {
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

#[cfg(unix)]
struct SigSet(libc::sigset_t);
// SAFETY: a sigset_t is plain data.
#[cfg(unix)]
unsafe impl Send for SigSet {}

/// The error and its causes, `: `-separated, each message once (a cause whose text its
/// parent already shows is not repeated).
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let msg = cause.to_string();
        if out.contains(&msg) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&msg);
    }
    out
}

/// Mesa's software Vulkan driver complains on stderr (twice) when `XDG_RUNTIME_DIR` is not
/// set; give the process a private one (mode 0700 under the temporary directory) then.
fn private_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir()) {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt};
        // SAFETY: getuid has no preconditions.
        let uid = unsafe { libc::getuid() };
        let dir = std::env::temp_dir().join(format!("bkde-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        if std::fs::metadata(&dir).is_ok_and(|m| m.is_dir() && m.uid() == uid) {
            // Single-threaded still: nothing reads the environment concurrently.
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    if let Some(n) = cli.threads {
        anyhow::ensure!(n >= 1, "--threads must be at least 1");
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    match cli.command {
        Command::Sample(a) => cmd_sample(a),
        Command::Simulate(a) => cmd_simulate(a),
        Command::Edmd(a) => cmd_edmd(a),
        Command::Run(a) => cmd_run(a),
        Command::Predict(a) => cmd_predict(a),
        Command::FitInputs(a) => cmd_fit_inputs(a),
        Command::Control(a) => cmd_control(a),
        Command::Bench(a) => cmd_bench(a),
        Command::Adapters => {
            let names = GpuContext::list_adapters();
            if names.is_empty() {
                println!("no GPU adapter (on Debian: apt-get install mesa-vulkan-drivers)");
            }
            for n in names {
                println!("{n}");
            }
            Ok(())
        }
    }
}

fn cmd_sample(a: SampleArgs) -> Result<()> {
    let sys = a.system.system.build(a.system.options())?;
    let request = a
        .count
        .request()
        .context("give the number of points with --raw N or --accepted N")?;
    bkde::report::check_output_file(&a.output)?;
    let dev = a.device.select()?;
    let bars = Bars::new();
    let total = match request {
        SampleRequest::Raw(n) => Some(n),
        SampleRequest::Accepted(_) => None,
    };
    bars.begin("sampling", total);
    let set = sample(dev.compute.as_ref(), sys.as_ref(), request, a.start, &|d| {
        bars.advance(d)
    })?;
    bars.finish();
    write_states_csv(&a.output, sys.state_names(), &set.states)?;
    println!(
        "{} samples accepted of {} raw Halton points (indices {}..{}, {:.2} %) -> {}",
        set.len(),
        set.raw_count,
        set.start,
        set.start + set.raw_count,
        100.0 * set.acceptance(),
        a.output.display()
    );
    println!("device: {}", dev.compute.name());
    Ok(())
}

fn cmd_simulate(a: SimulateArgs) -> Result<()> {
    let setup = Setup::new(a.system.system, a.system.options(), a.system.substeps)?;
    let (sys, integ) = (&setup.sys, &setup.integrator);
    bkde::report::check_output_file(&a.output)?;
    let x0 = read_states_csv(&a.input, sys.state_names())?;
    let dev = a.device.select()?;
    let t = Instant::now();
    let stepper = bkde::compute::FlowStepper {
        compute: dev.compute.as_ref(),
        sys: sys.as_ref(),
        integrator: integ,
    };
    let n = x0.len() / sys.dim();
    let rows = stream_rows(
        &a.output,
        sys.state_names(),
        &stepper,
        &x0,
        a.steps,
        "simulating",
    )?;
    println!(
        "{n} trajectories x {} steps of {} (dt {}, {} RK4 substeps) in {:.3} s: {rows} rows -> {}",
        a.steps,
        sys.name(),
        sys.dt(),
        integ.substeps(),
        t.elapsed().as_secs_f64(),
        a.output.display()
    );
    println!("device: {}", dev.compute.name());
    Ok(())
}

/// Streams trajectories to a CSV file with a progress bar over its rows.
fn stream_rows<S: bkde::trajectory::Stepper>(
    path: &std::path::Path,
    names: &[&str],
    stepper: &S,
    x0: &[f64],
    steps: usize,
    phase: &str,
) -> Result<u64> {
    let n = (x0.len() / names.len().max(1)) as u64;
    let bars = Bars::new();
    bars.begin(phase, Some(n.saturating_mul(steps as u64 + 1)));
    let rows = bkde::report::csv::stream_trajectories_csv(path, names, stepper, x0, steps, &|r| {
        bars.advance(r)
    });
    bars.finish();
    Ok(rows?)
}

fn cmd_edmd(a: EdmdArgs) -> Result<()> {
    let kind = a.system.system;
    let mut config = EdmdConfig::new(kind);
    config.system_options = a.system.options();
    config.substeps = a.system.substeps;
    // Building the system also checks --dt and --damping before any file is read.
    let names = kind.build(config.system_options)?.state_names();
    if let Some(r) = a.count.request() {
        config.samples = r;
    }
    config.rbf_count = a.rbf;
    if let Some(path) = &a.rbf_centres {
        config.rbf_centres = Some(read_states_csv(path, names)?);
    }
    config.rbf_width = match a.rbf_width {
        Some(s) => RbfWidth::Absolute(s),
        None => RbfWidth::Spacing(a.rbf_width_factor),
    };
    config.kde = KdeOptions {
        solver: a.solver,
        rcond: a.rcond,
    }
    .validated()?;
    config.fit_data = a.fit_data;
    config.steps = a.steps;
    config.stabilize = StabilizeOptions {
        method: a.stabilize,
        rho_max: a.rho_max,
        ..StabilizeOptions::default()
    }
    .validated()?;
    // The destination is checked (and staged) before any work.
    let out = OutputDir::create(&a.output_dir, "edmd")?;
    config.validation = match &a.val_states {
        Some(path) => Validation::states(read_states_csv(path, names)?, names.len())?,
        None => Validation::Seeded {
            count: a.n_val.unwrap_or(kind.validation_shape().0),
            seed: a.seed,
        },
    };
    let dev = a.device.select()?;
    let bars = Bars::new();
    let t = Instant::now();
    let run = edmd::run(&config, dev.compute.as_ref(), &bars)?;
    let committed = bkde::report::write_edmd(&run, out)?;
    print_edmd_summary(&run, t.elapsed().as_secs_f64());
    print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    Ok(())
}

/// One line on how `A` was solved: the solver, the rank kept, the conditioning.
fn solve_line(d: &Diagnostics) -> String {
    let cond = if d.cond_z.is_finite() {
        format!("{:.2e}", d.cond_z)
    } else {
        "> 1e16 (rank deficient to f64)".into()
    };
    format!(
        "{} solve: rank {}/{} at rcond {:.1e} (sigma cut {:.2e}) | cond(Z) {cond}, sigma {:.2e}..{:.2e} | train state MSE {:.3e} | spectral radius {:.6}",
        d.solver,
        d.rank,
        d.n_observables + d.n_inputs,
        d.rcond,
        d.sigma_cut,
        d.sigma_max,
        d.sigma_min,
        d.train.state_mse,
        d.spectral_radius
    )
}

/// What a stabilisation did, for the summaries: `(method, rho_max): rho before -> after, ...`.
fn stable_line(r: &bkde::kde::Stabilized) -> String {
    format!(
        "({}, rho_max {}): rho {:.6} -> {:.6}, {} {} {}, train state MSE {:.3e} -> {:.3e}, Eq. 15 loss {:.3e} -> {:.3e}",
        r.method.key(),
        r.rho_max,
        r.rho_before,
        r.rho_after,
        r.moved,
        if r.method == Stabilize::Norm {
            "singular values"
        } else {
            "eigenvalues"
        },
        if r.method == Stabilize::Norm {
            "clipped"
        } else {
            "moved"
        },
        r.before.state_mse,
        r.after.state_mse,
        r.before.loss,
        r.after.loss
    )
}

fn print_edmd_summary(run: &edmd::EdmdRun, seconds: f64) {
    let d = &run.model.diagnostics;
    println!(
        "bkde edmd: {} | {} samples ({} raw) | {} observables ({} RBFs, sigma {:.4}) | {}",
        run.config.system,
        run.n_samples,
        run.raw_count,
        d.n_observables,
        run.dictionary.count(),
        run.dictionary.sigma(),
        run.device
    );
    println!("{}", solve_line(d));
    let steps = summary_steps(run.validation.n_states());
    print!("{:<10} {:>5}", "MAE", "step");
    for n in &run.state_names {
        print!(" {n:>11}");
    }
    println!();
    let stable = run.method.stable.iter().flat_map(|st| {
        st.mae
            .iter()
            .map(move |(r, s)| (format!("{}/{}", r.key(), st.report.method.key()), *r, s))
    });
    let rows: Vec<(String, Rollout, &bkde::eval::ErrorStats)> = run
        .method
        .mae
        .iter()
        .map(|(r, s)| (r.key().to_string(), *r, s))
        .chain(stable)
        .collect();
    if let Some(st) = &run.method.stable {
        println!("stabilised {}", stable_line(&st.report));
    }
    for (name, rollout, stats) in rows {
        let rollout = &rollout;
        for (j, &s) in steps.iter().enumerate() {
            let label = if j == 0 { name.as_str() } else { "" };
            print!("{label:<10} {s:>5}");
            for v in &stats.mean[s] {
                print!(" {v:>11.3e}");
            }
            println!();
        }
        if *rollout == Rollout::Linear && stats.mean.iter().flatten().any(|v| !v.is_finite()) {
            log::warn!(
                "the pure linear rollout diverged (spectral radius {:.4})",
                d.spectral_radius
            );
        }
    }
    let t = &run.timings;
    println!(
        "time: sample {:.2} s, flow {:.2} s, reduce {:.2} s, solve {:.2} s, validate {:.2} s, total {:.2} s",
        t.sample_s,
        t.flow_s,
        t.reduce_s,
        t.solve_s,
        t.validation_s + t.evaluate_s,
        seconds
    );
}

fn cmd_run(a: RunArgs) -> Result<()> {
    let text = match &a.config {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?)
        }
        None => None,
    };
    let mut sets = a.sets.clone();
    if let Some(solver) = a.solver {
        sets.push(format!("solver={solver}"));
    }
    let config = RunConfig::resolve(&a.preset, text.as_deref(), &sets)?;
    if a.print_config {
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    let out_path = a.output_dir.context("--output-dir is required")?;
    // The destination is checked (and staged) before any work: a bad --output-dir fails
    // now, not after hours of training.
    let out = OutputDir::create(&out_path, "run")?;
    let names = config.system.build(config.system_options())?.state_names();
    let val_states = match &a.val_states {
        Some(p) => Some(read_states_csv(p, names)?),
        None => None,
    };
    let init = match &a.init_model {
        Some(p) => {
            let loaded = bkde::report::model::load(p)?;
            anyhow::ensure!(
                loaded.info.system == config.system,
                "{} is a {} model, the configuration is for {}",
                p.display(),
                loaded.info.system,
                config.system
            );
            if let Some(f) = &loaded.info.failure {
                eprintln!("warning: starting from the model of a failed run ({f})");
            }
            Some(loaded.encoder)
        }
        None => None,
    };
    let dev = a.device.select()?;
    let train = bkde::encoder::burn_device(dev.gpu.as_deref())?;
    let bars = Bars::new();
    let t = Instant::now();
    let run = bkde::encoder::run_from(
        &config,
        dev.compute.as_ref(),
        &train,
        val_states,
        init.as_ref(),
        &bars,
    )?;
    let committed = bkde::report::bkde::write_run(&run, out)?;
    print_run_summary(&run, t.elapsed().as_secs_f64());
    print_warnings(&run.warnings());
    println!("wrote {}", committed.path.display());
    match &run.failure {
        Some(f) => match &committed.kept {
            Some(kept) => anyhow::bail!(
                "{f}; the complete run in {} was kept, this failed one is in {}",
                kept.display(),
                committed.path.display()
            ),
            None => anyhow::bail!(
                "{f} (what was measured so far is in {})",
                committed.path.display()
            ),
        },
        None => Ok(()),
    }
}

/// The run's warnings on stderr (they are in metrics.json too).
fn print_warnings(warnings: &[String]) {
    for w in warnings {
        eprintln!("warning: {w}");
    }
}

fn print_run_summary(run: &bkde::encoder::BkdeRun, seconds: f64) {
    let c = &run.config;
    println!(
        "bkde run --preset {}: {} | {} samples ({} raw) | hidden {:?}, z dim {} | batch {}",
        c.preset,
        c.system,
        run.n_samples,
        run.raw_count,
        c.hidden,
        run.model.dim(),
        c.batch_size
    );
    println!(
        "devices: compute {} | training {}",
        run.compute_device, run.train_device
    );
    if let Some(s) = &run.swap {
        println!(
            "KDE swap after epoch {}: state MSE {:.3e} -> {:.3e} (x{:.0} lower)",
            s.epoch,
            s.state_mse_before,
            s.state_mse_after,
            s.state_mse_before / s.state_mse_after,
        );
        println!("  {}", solve_line(&s.diagnostics));
    }
    if !run.rekdes.is_empty() {
        let last = run.rekdes.last().expect("non-empty");
        println!(
            "B-KDE: {} recomputes, last state MSE {:.3e}; kept the model of epoch {}",
            run.rekdes.len(),
            last.state_mse_after,
            run.bkde_epoch.unwrap_or(0)
        );
    }
    if let Some(v) = &run.varpro {
        println!(
            "B-KDE (variable projection, {:?}, {:?} objective): {} steps, stopped: {:?}; kept step {} (validation {:.3e} -> {:.3e}, x{:.2} lower)",
            v.optimizer,
            v.objective,
            v.steps,
            v.stop,
            v.best_step,
            v.start_validation,
            v.best_validation,
            v.start_validation / v.best_validation
        );
    }
    if let Some(d) = &run.edmd {
        println!("EDMD baseline: {}", solve_line(d));
    }
    for m in &run.methods {
        if let Some(st) = &m.stable {
            println!("stabilised {} {}", m.kind.key(), stable_line(&st.report));
        }
    }
    let steps = run.summary_steps();
    print!(
        "{:<9} {:>7} {:>10} {:>11}",
        "method", "rollout", "rho(A)", "train MSE"
    );
    for s in &steps {
        for n in &run.state_names {
            print!(" {:>10}", format!("{n}@{s}"));
        }
    }
    println!();
    for m in &run.methods {
        let stable = m.stable.iter().map(|st| {
            (
                format!("{}/{}", m.kind.key(), st.report.method.key()),
                st.report.rho_after,
                st.report.after.state_mse,
                &st.mae,
            )
        });
        let rows = std::iter::once((
            m.kind.key().to_string(),
            m.spectral_radius,
            m.train_state_mse,
            &m.mae,
        ))
        .chain(stable);
        for (label, rho, mse, mae) in rows {
            for (rollout, stats) in mae {
                print!(
                    "{:<9} {:>7} {:>10.6} {:>11.3e}",
                    label,
                    rollout.key(),
                    rho,
                    mse
                );
                for &s in &steps {
                    for v in &stats.mean[s] {
                        print!(" {v:>10.3e}");
                    }
                }
                println!();
            }
        }
    }
    if let Some((_, stats)) = &run.equilibrium {
        print!("{:<9} {:>7} {:>10} {:>11}", "equilib.", "-", "-", "-");
        for &s in &steps {
            for v in &stats.mean[s] {
                print!(" {v:>10.3e}");
            }
        }
        println!();
    }
    let t = &run.timings;
    println!(
        "time: sample {:.1} s, flow {:.1} s, pretrain {:.1} s ({:.3} s/epoch), B-KDE {:.1} s ({:.3} s/epoch), variable projection {:.1} s, KDE {:.2} s, EDMD {:.1} s, total {:.1} s",
        t.sample_s,
        t.flow_s,
        t.pretrain_s,
        t.pretrain_epoch_mean_s,
        t.bkde_s,
        t.bkde_epoch_mean_s,
        t.varpro_s,
        t.kde_s,
        t.edmd_s,
        seconds
    );
}

fn cmd_predict(a: PredictArgs) -> Result<()> {
    let loaded = bkde::report::model::load(&a.model)?;
    if let Some(f) = &loaded.info.failure {
        anyhow::ensure!(
            a.allow_failed,
            "{} comes from a failed run ({f}); pass --allow-failed to use it anyway",
            a.model.display()
        );
        eprintln!("warning: using the model of a failed run ({f})");
    }
    check_outside(&a.output, &a.model)?;
    bkde::report::check_output_file(&a.output)?;
    let names: Vec<&str> = loaded.info.state_names.iter().map(String::as_str).collect();
    let x0 = read_states_csv(&a.input, &names)?;
    let t = Instant::now();
    if let Some(seq) = &a.input_sequence {
        return predict_with_inputs(&a, &loaded, seq, &x0, t);
    }
    anyhow::ensure!(
        loaded.b.is_none(),
        "{} is a model with inputs ({}): pass --input-sequence FILE",
        a.model.display(),
        loaded
            .info
            .inputs
            .as_ref()
            .map(|i| i.names.join(", "))
            .unwrap_or_default()
    );
    let (matrix, which) = if a.stable {
        let st = loaded.info.stable.as_ref().zip(loaded.stable.as_ref());
        let Some((info, m)) = st else {
            anyhow::bail!(
                "{} has no stable A: run with --set stabilize.method=schur (or lstsq, norm) to save one",
                a.model.display()
            );
        };
        (
            m,
            format!(
                " (stable A, {}, rho {:.6})",
                info.method, info.spectral_radius
            ),
        )
    } else {
        (&loaded.encoder.a, String::new())
    };
    let stepper = bkde::eval::ModelStepper::new(matrix, &loaded.encoder, a.rollout)?;
    let rows = stream_rows(&a.output, &names, &stepper, &x0, a.steps, "predicting")?;
    println!(
        "{} trajectories x {} steps ({} rollout, {} model of {}{which}) in {:.3} s: {rows} rows -> {}",
        x0.len() / names.len(),
        a.steps,
        a.rollout.key(),
        loaded.info.method,
        loaded.info.system,
        t.elapsed().as_secs_f64(),
        a.output.display()
    );
    Ok(())
}

/// Default input weight of `bkde control` (README "Control inputs": the pendulum sweep).
const DEFAULT_R: f64 = 1e-2;

/// `bkde predict --input-sequence`: the model with inputs rolled out under one sequence.
fn predict_with_inputs(
    a: &PredictArgs,
    loaded: &bkde::report::model::LoadedModel,
    seq: &std::path::Path,
    x0: &[f64],
    t: Instant,
) -> Result<()> {
    let (Some(b), Some(inputs)) = (&loaded.b, &loaded.info.inputs) else {
        anyhow::bail!(
            "{} has no inputs: --input-sequence needs a model of `bkde fit-inputs`",
            a.model.display()
        );
    };
    anyhow::ensure!(!a.stable, "--stable is for autonomous models");
    let names: Vec<&str> = inputs.names.iter().map(String::as_str).collect();
    let u = read_states_csv(seq, &names)?;
    let rows = u.len() / names.len();
    anyhow::ensure!(
        rows == a.steps,
        "{} has {rows} input rows, --steps is {}: give one row per step",
        seq.display(),
        a.steps
    );
    let d = loaded.info.state_names.len();
    let n = x0.len() / d;
    let all: Vec<f64> = (0..n).flat_map(|_| u.iter().copied()).collect();
    let pred = bkde::control::predict(
        &loaded.encoder.a,
        b,
        &loaded.encoder,
        x0,
        &all,
        a.steps,
        a.rollout,
    )?;
    let state_names: Vec<&str> = loaded.info.state_names.iter().map(String::as_str).collect();
    bkde::report::csv::write_trajectories_csv(&a.output, &state_names, &pred)?;
    println!(
        "{n} trajectories x {} steps ({} rollout, {} model of {} with inputs {}) in {:.3} s -> {}",
        a.steps,
        a.rollout.key(),
        loaded.info.method,
        loaded.info.system,
        inputs.names.join(", "),
        t.elapsed().as_secs_f64(),
        a.output.display()
    );
    Ok(())
}

fn cmd_fit_inputs(a: FitInputsArgs) -> Result<()> {
    let loaded = bkde::report::model::load(&a.model)?;
    anyhow::ensure!(
        loaded.info.failure.is_none(),
        "{} comes from a failed run",
        a.model.display()
    );
    let kind = loaded.info.system;
    // The plant the model was made on (dt, damping), with this command's input box.
    let base = loaded.info.system_options()?;
    let sys = kind.build(SystemOptions {
        u_max: a.u_max.or(base.u_max),
        ..base
    })?;
    let integrator = match a.substeps {
        Some(n) => bkde::Integrator::new(n)?,
        None => bkde::Integrator::for_system(sys.as_ref()),
    };
    let (n_val, steps) = kind.validation_shape();
    let config = bkde::control::fit::FitConfig {
        samples: a
            .count
            .request()
            .unwrap_or(bkde::pipeline::paper_samples(kind)),
        halton_start: a.halton_start,
        kde: KdeOptions {
            solver: a.solver,
            rcond: a.rcond,
        }
        .validated()?,
        varpro: bkde::encoder::varpro::Settings {
            steps: a.varpro_steps,
            optimizer: bkde::encoder::varpro::Optimizer::Lbfgs,
            lr: a.varpro_lr,
            memory: 10,
            patience: a.varpro_patience,
            tolerance: 1e-3,
        },
        objective: bkde::encoder::varpro::Objective::State,
        edmd_centres: a.edmd_centres,
        edmd_width: a.edmd_width,
        stabilize: a.stabilize,
        n_val: a.n_val.unwrap_or(n_val),
        steps: a.steps.unwrap_or(steps),
        seed: a.seed,
    };
    let out = OutputDir::create(&a.output_dir, "fit-inputs")?;
    let dev = a.device.select()?;
    let bars = Bars::new();
    let t = Instant::now();
    let run = bkde::control::fit::run(
        dev.compute.as_ref(),
        sys.as_ref(),
        &integrator,
        &loaded.encoder,
        &config,
        &bars,
    )?;
    let committed = bkde::report::control::write_fit(&run, sys.as_ref(), kind, &config, out)?;
    let names = sys.state_names();
    println!(
        "{kind}: {} pairs over state x input ({} raw Halton points, inputs {} in {:?})",
        run.n_samples,
        run.raw_count,
        sys.input_names().join(", "),
        sys.input_bounds()
            .iter()
            .map(|b| [b.lo, b.hi])
            .collect::<Vec<_>>()
    );
    if let Some(v) = &run.varpro {
        println!(
            "B-KDE with inputs: J {:.3e} -> {:.3e} (kept step {} of {}, {:?}, {:.1} s)",
            v.start_value, v.best_value, v.best_step, v.steps, v.stop, v.seconds
        );
    }
    let marks: Vec<usize> = summary_steps(config.steps + 1);
    println!(
        "open-loop MAE under random inputs ({} trajectories), re-encoded | linear:",
        run.truth.n_traj()
    );
    for m in &run.methods {
        println!("  {:5} {}", m.key, solve_line(&m.diagnostics));
        if let Some(st) = &m.stable {
            println!(
                "        stable (rho <= {}): rho {:.6} -> {:.6} ({} moved), train state MSE {:.3e} -> {:.3e}",
                st.rho_max,
                st.rho_before,
                st.rho_after,
                st.moved,
                st.before.state_mse,
                st.after.state_mse
            );
        }
        for &step in &marks {
            let cell = |r: usize| {
                m.mae[r].1.mean[step]
                    .iter()
                    .map(|v| format!("{v:.2e}"))
                    .collect::<Vec<_>>()
                    .join(" / ")
            };
            println!("        step {step:4}: {} | {}", cell(0), cell(1));
        }
    }
    println!(
        "({} per step: {}) in {:.1} s; saved model: {}",
        if names.len() > 2 {
            "variables"
        } else {
            "state"
        },
        names.join(" / "),
        t.elapsed().as_secs_f64(),
        run.kept
    );
    println!("wrote {}", committed.path.display());
    Ok(())
}

fn cmd_control(a: ControlArgs) -> Result<()> {
    use bkde::control::mpc;
    let loaded = bkde::report::model::load(&a.model)?;
    let (Some(b), Some(inputs)) = (loaded.b.clone(), loaded.info.inputs.clone()) else {
        anyhow::bail!(
            "{} is a model without inputs: fit one with `bkde fit-inputs --model {}`",
            a.model.display(),
            a.model.display()
        );
    };
    let kind = loaded.info.system;
    let sys = kind.build(loaded.info.system_options()?)?;
    let names = loaded.info.state_names.clone();
    let (d, p) = (names.len(), inputs.names.len());
    anyhow::ensure!(
        a.x0.len() == d && a.target.len() == d,
        "--x0 and --target take {d} values ({}), got {} and {}",
        names.join(", "),
        a.x0.len(),
        a.target.len()
    );
    anyhow::ensure!(
        a.settle_tol.is_finite() && a.settle_tol > 0.0,
        "--settle-tol must be a finite number > 0"
    );
    let integrator = match a.substeps {
        Some(n) => bkde::Integrator::new(n)?,
        None => bkde::Integrator::for_system(sys.as_ref()),
    };
    let settings = mpc::MpcSettings {
        horizon: a.horizon,
        q: match &a.q {
            Some(q) if q.len() == 1 => vec![q[0]; d],
            Some(q) => q.clone(),
            None => (0..d)
                .map(|i| if i < d.div_ceil(2) { 1.0 } else { 0.1 })
                .collect(),
        },
        r: match &a.r {
            Some(r) if r.len() == 1 => vec![r[0]; p],
            Some(r) => r.clone(),
            None => vec![DEFAULT_R; p],
        },
        bounds: inputs.bounds.clone(),
        disturbance: a.disturbance,
    };
    let model = mpc::LinearModel::new(loaded.encoder.a.clone(), b, d)?;
    let controller = mpc::Mpc::new(model, settings.clone())?;
    let u_ref = match a.u_ref.as_str() {
        "model" => mpc::InputReference::Steady,
        "zero" => mpc::InputReference::Fixed(vec![0.0; p]),
        list => {
            let v: Vec<f64> = list
                .split(',')
                .map(|s| s.trim().parse::<f64>())
                .collect::<std::result::Result<_, _>>()
                .with_context(|| format!("--u-ref {list}: expected model, zero or {p} numbers"))?;
            anyhow::ensure!(v.len() == p, "--u-ref takes {p} values, got {}", v.len());
            mpc::InputReference::Fixed(v)
        }
    };
    bkde::report::check_output_file(&a.output)?;
    let plot = a
        .plot
        .clone()
        .unwrap_or_else(|| a.output.with_extension("png"));
    bkde::report::check_output_file(&plot)?;
    let baseline_csv = a.baseline.then(|| {
        let stem = a.output.file_stem().unwrap_or_default().to_string_lossy();
        a.output.with_file_name(format!("{stem}_linearised.csv"))
    });
    if let Some(path) = &baseline_csv {
        bkde::report::check_output_file(path)?;
    }
    let bars = Bars::new();
    let run_loop = |label: &str,
                    lift: &dyn Observables,
                    ctl: &mpc::Mpc,
                    u_ref: &mpc::InputReference|
     -> Result<mpc::ClosedLoop> {
        bars.begin(&format!("MPC ({label})"), Some(a.steps as u64));
        let run = mpc::closed_loop(
            sys.as_ref(),
            &integrator,
            lift,
            ctl,
            &a.x0,
            &a.target,
            u_ref,
            a.steps,
            &mut |t| bars.advance(t as u64),
        );
        bars.finish();
        Ok(run?)
    };
    let koopman = run_loop(&loaded.info.method, &loaded.encoder, &controller, &u_ref)?;
    let tracked: Vec<usize> = (0..d.div_ceil(2)).collect();
    let dt = sys.dt();
    let mut runs = vec![(format!("koopman ({})", loaded.info.method), koopman)];
    if a.baseline {
        let (u_hold, residual) = mpc::holding_input(sys.as_ref(), &integrator, &a.target)?;
        if residual > 1e-6 {
            eprintln!(
                "warning: no input holds the target at rest exactly (|F(x, u) - x| = {residual:.2e}): the linearisation point is not an equilibrium"
            );
        }
        let lin = mpc::linearised(sys.as_ref(), &integrator, &a.target, &u_hold)?;
        let lin_ctl = mpc::Mpc::new(lin, settings.clone())?;
        let run = run_loop("linearised", &mpc::AffineLift { d }, &lin_ctl, &u_ref)?;
        runs.push(("linearised at target".to_string(), run));
    }
    let input_names = inputs.names.clone();
    bkde::report::control::write_closed_loop_csv(
        &a.output,
        &runs[0].1,
        &names,
        &input_names,
        &a.target,
        dt,
    )?;
    if let (Some(path), Some((_, run))) = (&baseline_csv, runs.get(1)) {
        bkde::report::control::write_closed_loop_csv(
            path,
            run,
            &names,
            &input_names,
            &a.target,
            dt,
        )?;
    }
    let refs: Vec<(&str, &mpc::ClosedLoop)> = runs.iter().map(|(n, r)| (n.as_str(), r)).collect();
    bkde::report::control::closed_loop_figure(
        &plot,
        &refs,
        &names,
        &input_names,
        &a.target,
        &inputs.bounds,
        dt,
    )?;
    println!(
        "{kind}: MPC horizon {}, {} steps of {dt} s from {:?} to {:?}, |u| box {:?}, u_ref {}",
        a.horizon,
        a.steps,
        a.x0,
        a.target,
        inputs
            .bounds
            .iter()
            .map(|b| [b.lo, b.hi])
            .collect::<Vec<_>>(),
        match &u_ref {
            mpc::InputReference::Steady => "the model's holding input, every step".to_string(),
            mpc::InputReference::Fixed(v) => format!("{v:?}"),
        }
    );
    for (label, run) in &runs {
        let tr = mpc::tracking(run, &a.target, &tracked, a.settle_tol, dt);
        let settle = tr
            .settle_time
            .map_or("never".to_string(), |s| format!("{s:.2} s"));
        println!(
            "  {label:24} settles (±{:.0e}) in {settle}; steady-state error {:.2e}, final {:.2e}; max |u| {:.3}; QP {:.2} ms median, {:.2} ms max; model one-step error ≤ {:.2e}",
            tr.tolerance,
            tr.steady_error,
            tr.final_error,
            tr.max_input,
            tr.solve_ms_median,
            tr.solve_ms_max,
            tr.max_prediction_error
        );
    }
    println!("wrote {}, {}", a.output.display(), plot.display());
    if let Some(path) = &baseline_csv {
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// Refuses an output file inside `dir` (a model's or a run's directory): it could
/// overwrite the model, and would be lost when the run is replaced.
fn check_outside(output: &std::path::Path, dir: &std::path::Path) -> Result<()> {
    let parent = match output.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from("."),
    };
    let (Ok(parent), Ok(dir)) = (parent.canonicalize(), dir.canonicalize()) else {
        return Ok(());
    };
    anyhow::ensure!(
        !parent.starts_with(&dir),
        "--output {} is inside the model's directory {}: write predictions elsewhere",
        output.display(),
        dir.display()
    );
    Ok(())
}

fn cmd_bench(a: BenchArgs) -> Result<()> {
    let dev = a.device.select()?;
    let gpu = dev.gpu.as_ref().map(|ctx| bkde::gpu::Gpu::new(ctx.clone()));
    let mut config = bkde::bench::BenchConfig {
        min_seconds: a.min_seconds,
        ..Default::default()
    };
    if let Some(solver) = a.solver {
        config.solvers = vec![solver];
    }
    config.max_n_wide = a.max_n_wide;
    config.train = !a.no_train;
    config.only = a.only;
    match a.sizes {
        Some(sizes) => config.sizes = sizes,
        // A hardware GPU is what N = 1e7 is for.
        None if gpu
            .as_ref()
            .is_some_and(|g| !g.context().summary().software) =>
        {
            config.sizes.push(10_000_000)
        }
        None => {}
    }
    let bars = Bars::new();
    let report = bkde::bench::run(&config, gpu.is_none() || !a.no_cpu, gpu.as_ref(), &bars)?;
    println!(
        "bkde bench | CPU: {} ({} threads) | GPU: {}",
        report.cpu,
        report.cpu_threads,
        report
            .adapter
            .as_ref()
            .map_or("none".to_string(), |s| s.to_string())
    );
    let w = report
        .results
        .iter()
        .map(|r| r.device.len())
        .fold("device".len(), usize::max);
    println!(
        "{:<24} {:<w$} {:>10} {:>11} {:>12}  {:<16} of peak",
        "kernel", "device", "N", "seconds", "throughput", "unit"
    );
    for r in &report.results {
        let of_peak = r
            .of_peak
            .map_or(String::new(), |f| format!("{:.1} %", 100.0 * f));
        println!(
            "{:<24} {:<w$} {:>10} {:>11.5} {:>12.3e}  {:<16} {of_peak}",
            r.kernel, r.device, r.n, r.seconds, r.throughput, r.unit
        );
    }
    if let Some(path) = &a.output {
        bkde::report::write_json(path, &report)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

//! The `bkde` command line: one file per command under `commands/`, each its clap `Args`
//! and an `exec` that calls the library's experiment layer and prints its summary.

mod args;
mod commands;
mod progress;
mod signals;

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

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
    Sample(commands::sample::Args),
    /// Integrate the true dynamics from initial states read from CSV.
    Simulate(commands::simulate::Args),
    /// Fit a Koopman matrix with a Gaussian RBF dictionary (EDMD / KDE) and validate it.
    Edmd(commands::edmd::Args),
    /// Merge the factor files of a sharded `bkde edmd` run (--shard K/N --save-factor F)
    /// exactly, then solve and evaluate it as the one-process run.
    Merge(commands::merge::Args),
    /// Learn neural observables with B-KDE (pretraining, KDE swap, B-KDE) and evaluate them
    /// against EDMD: the paper's experiments, with figures.
    Run(commands::run::Args),
    /// Roll a saved model (`bkde run`'s run directory or its model/) out from initial states.
    Predict(commands::predict::Args),
    /// Fit a model with inputs, z' = A z + B u, from a saved encoder: QMC pairs over
    /// state x input, KDE with inputs (exact solve), optional B-KDE and EDMD with inputs,
    /// open-loop errors under random inputs.
    FitInputs(commands::fit_inputs::Args),
    /// Model predictive control with a saved model with inputs, closed on the true system.
    Control(commands::control::Args),
    /// Measure CPU and GPU throughput across sample counts (points/s, RK4 substeps/s, GFLOP/s).
    Bench(commands::bench::Args),
    /// The error against N of every sampler (Monte Carlo, Halton, scrambled Halton, Sobol):
    /// exact box integrals, means over energy regions, the Koopman matrix; fitted rates.
    QmcStudy(commands::qmc_study::Args),
    /// List the GPU adapters wgpu can see, best first.
    Adapters,
}

fn main() -> ExitCode {
    signals::private_runtime_dir();
    signals::default_sigpipe();
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn"))
        .format_timestamp(None)
        .init();
    // Ctrl-C, SIGTERM and SIGHUP remove the outputs staged so far, then exit as
    // interrupted. (The cleanup waits for a commit in progress: no run is left half moved.)
    signals::watch_interrupts();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// The most worker threads `--threads` may ask for, per available core.
const MAX_THREADS_PER_CORE: usize = 16;

fn run(cli: Cli) -> Result<()> {
    if let Some(n) = cli.threads {
        // Beyond 16 per core a pool only adds stacks (2 MiB each) and contention; 100,000
        // threads took minutes to start.
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        let most = MAX_THREADS_PER_CORE * cores;
        anyhow::ensure!(
            (1..=most).contains(&n),
            "--threads must be between 1 and {most} ({MAX_THREADS_PER_CORE} per core on this machine's {cores}), not {n}"
        );
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up the thread pool")?;
    }
    match cli.command {
        Command::Sample(a) => commands::sample::exec(a),
        Command::QmcStudy(a) => commands::qmc_study::exec(a),
        Command::Simulate(a) => commands::simulate::exec(a),
        Command::Edmd(a) => commands::edmd::exec(a),
        Command::Merge(a) => commands::merge::exec(a),
        Command::Run(a) => commands::run::exec(a),
        Command::Predict(a) => commands::predict::exec(a),
        Command::FitInputs(a) => commands::fit_inputs::exec(a),
        Command::Control(a) => commands::control::exec(a),
        Command::Bench(a) => commands::bench::exec(a),
        Command::Adapters => commands::adapters::exec(),
    }
}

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

//! # bkde — Bootstrapped Koopman Direct Encoding
//!
//! Linear Koopman models `z_{t+1} = A z_t` of nonlinear systems, with `A = Q R^+` from
//! Quasi-Monte Carlo inner products over Halton samples of an energy-bounded region
//! (Nozawa, Kamienski, O'Neill & Asada, *A Monte Carlo Approach to Koopman Direct
//! Encoding and Its Application to the Learning of Neural-Network Observables*).
//!
//! Three layers, edges pointing down, each a folder of `src/`:
//!
//! - **stages**, each testable alone: [`util`] (named choices, progress, timings, memory
//!   checks), [`system`], [`sampling`] (the Halton sequence, [`sampling::qmc`], and the
//!   energy-bounded sample sets), [`integrate`] (the flow map `F`, RK4 and RK8 with switch
//!   location, [`integrate::trajectory`]), [`observables`] (RBFs,
//!   [`observables::polynomial`], [`observables::switching`], the fixed kinds as one
//!   [`Dictionary`]), [`encoder`] (the MLP and its trainers), [`kde`] (`A` solved on the
//!   host), [`fit`] (the least-squares factor of lifted pairs on a device, and
//!   [`fit::eval`], the one rollout and its error statistics), [`data`], [`control`]
//!   (pairs with inputs, MPC), and the devices behind [`backend::Compute`]
//!   ([`backend`]): [`Cpu`] is the f64 reference, [`backend::gpu::Gpu`] the WGSL kernels;
//! - **experiments** ([`experiment`]), the one place stages are composed, with typed
//!   configurations ([`config`]): EDMD, B-KDE runs, fits with inputs, control;
//! - **outputs** ([`report`]: atomic run directories, typed `metrics.json`, figures,
//!   summaries) and the bench (`bench`, feature `bench`). The `bkde` command line is one front-end on top.
//!
//! ```
//! use bkde::backend::reduce;
//! use bkde::kde::{solve, KdeOptions, Solver};
//! use bkde::sampling::{sample, SampleRequest};
//! use bkde::system::{Pendulum, PendulumParams};
//! use bkde::{Compute, Cpu, Integrator, RbfDictionary, RbfWidth};
//!
//! let sys = Pendulum::new(PendulumParams::default())?;
//! // The paper's pendulum data set: Halton indices 0..80000 inside H <= H_max.
//! let set = sample(&Cpu, &sys, SampleRequest::Raw(80_000), 0, &|_| {})?;
//! assert_eq!(set.len(), 51_558);
//! let fx = Cpu.flow_map(&sys, &Integrator::new(20)?, &set.states)?;
//! let rbf = RbfDictionary::halton(&sys, 100, RbfWidth::default())?;
//! let factor = reduce(&Cpu, &rbf, Solver::Qr, &set.states, &fx)?;
//! let model = solve(&factor, KdeOptions::default())?;
//! assert_eq!(model.a.shape(), (102, 102));
//! // The exact solve keeps far more directions than the normal equations can.
//! let paper = solve(&factor, KdeOptions::new(Solver::Gram))?;
//! assert!(model.diagnostics.rank > paper.diagnostics.rank);
//! # Ok::<(), bkde::Error>(())
//! ```
//!
//! Every experiment is `run(&config, &env)`: a typed configuration holding all the run needs,
//! and an [`experiment::Env`] holding the devices and the progress:
//!
//! ```no_run
//! use bkde::config::Preset;
//! use bkde::experiment::Env;
//!
//! let mut config = Preset::PendulumQuick.config();
//! config.pretrain.epochs = 10;
//! let run = bkde::experiment::bkde::run(&config.into(), &Env::cpu())?;
//! println!("{}", bkde::report::summary::RunSummary { run: &run, seconds: 0.0 });
//! # Ok::<(), bkde::Error>(())
//! ```

// The foundations every layer uses.
pub mod error;
pub mod util;

// The stages, each testable alone (docs/architecture.md gives what each holds).
pub mod backend;
pub mod control;
pub mod data;
pub mod encoder;
pub mod fit;
pub mod integrate;
pub mod kde;
pub mod observables;
pub mod sampling;
pub mod system;

// The experiments, the one place stages are composed, and their configurations.
pub mod config;
pub mod experiment;

// Outputs, and the benchmark cases (feature `bench`, on with the command line).
#[cfg(feature = "bench")]
pub mod bench;
pub mod report;

pub use backend::cpu::Cpu;
pub use backend::Compute;
pub use error::{Error, Result};
pub use integrate::trajectory::Trajectories;
pub use integrate::Integrator;
pub use kde::{Factor, Gram, KdeOptions, Koopman, Solver};
pub use observables::dictionary::Dictionary;
pub use observables::{Observables, RbfDictionary, RbfWidth, StateObservables};
pub use system::{System, SystemKind, SystemOptions};

// The experiment layer's entry points and their configurations: what a program on the
// library calls (examples/ shows each).
pub use experiment::bkde::BkdeConfig;
pub use experiment::bkde::{run as run_bkde, BkdeRun};
pub use experiment::control::{run as run_control, ControlConfig, ControlRun};
pub use experiment::edmd::{fit_model as fit_edmd, run as run_edmd, EdmdConfig, EdmdFit, EdmdRun};
pub use experiment::inputs::{
    fit_fixed as fit_edmdc, run as run_inputs, FixedConfig, FixedFit, InputRun, InputsConfig,
};
pub use experiment::{DictionaryArgs, DictionarySpec, Env};

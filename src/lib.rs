//! # bkde — Bootstrapped Koopman Direct Encoding
//!
//! Linear Koopman models `z_{t+1} = A z_t` of nonlinear systems, with `A = Q R^+` from
//! Quasi-Monte Carlo inner products over Halton samples of an energy-bounded region
//! (Nozawa, Kamienski, O'Neill & Asada, *A Monte Carlo Approach to Koopman Direct
//! Encoding and Its Application to the Learning of Neural-Network Observables*).
//!
//! The pipeline ([`pipeline`]): [`sampling`] (Halton points, energy filter) →
//! [`integrate`] (the flow map `F`, RK4 with switch location) → [`kde`] (the least-squares
//! factor of the lifted pairs, `A` by QR or by the paper's `Q R^+`) → [`eval`] (rollouts,
//! error statistics). The heavy steps run behind [`compute::Compute`]; [`cpu::Cpu`] is the
//! f64 reference, [`gpu::Gpu`] the WGSL kernels. [`edmd`] and [`encoder`] (B-KDE) are the
//! two commands built on it; [`report`] writes what they produce.
//!
//! ```
//! use bkde::compute::reduce;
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

pub mod bench;
pub mod compute;
pub mod control;
pub mod cpu;
pub mod data;
pub mod device;
pub mod dictionary;
pub mod edmd;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod integrate;
pub mod kde;
pub mod observables;
pub mod pipeline;
pub mod progress;
pub mod qmc;
pub mod report;
pub mod sampling;
pub mod stream;
pub mod system;
pub mod trajectory;

pub use compute::Compute;
pub use cpu::Cpu;
pub use error::{Error, Result};
pub use integrate::Integrator;
pub use kde::{Factor, Gram, KdeOptions, Koopman, Solver};
pub use observables::{Observables, RbfDictionary, RbfWidth, StateObservables};
pub use system::{System, SystemKind, SystemOptions};
pub use trajectory::Trajectories;

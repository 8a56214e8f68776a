//! # bkde — Bootstrapped Koopman Direct Encoding
//!
//! Linear Koopman models `z_{t+1} = A z_t` of nonlinear systems, with `A = Q R^+` from
//! Quasi-Monte Carlo inner products over Halton samples of an energy-bounded region
//! (Nozawa, Kamienski, O'Neill & Asada, *A Monte Carlo Approach to Koopman Direct
//! Encoding and Its Application to the Learning of Neural-Network Observables*).
//!
//! The pipeline: [`sampling`] (Halton points, energy filter) → [`integrate`] (the flow
//! map `F`, RK4 with switch location) → [`kde`] (Gram matrices, the `R^+` solve) →
//! [`eval`] (rollouts, error statistics). The heavy steps run behind [`compute::Compute`];
//! [`compute::Cpu`] is the f64 reference.

pub mod compute;
pub mod data;
pub mod edmd;
pub mod error;
pub mod eval;
pub mod integrate;
pub mod kde;
pub mod observables;
pub mod progress;
pub mod qmc;
pub mod report;
pub mod sampling;
pub mod system;
pub mod trajectory;

pub use compute::{Compute, Cpu};
pub use error::{Error, Result};
pub use integrate::Integrator;
pub use kde::{Gram, KdeOptions, Koopman};
pub use observables::{Observables, RbfDictionary, RbfWidth, StateObservables};
pub use system::{System, SystemKind, SystemOptions};
pub use trajectory::Trajectories;

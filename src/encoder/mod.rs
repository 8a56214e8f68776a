//! Neural observables and B-KDE's training (paper §IV, Algorithm 1), in burn. The edges
//! point one way: [`options`] ← [`model`] ← {[`burn`], [`native`]} ← [`trainer`], which
//! holds either trainer through [`model::EpochTrainer`] (and still reads the run's
//! [`crate::config::RunConfig`]); [`varpro`] is variable projection on [`optimize`]'s
//! optimiser, [`adam`] the one Adam.
//!
//! - [`options`]: the training options a run configuration names (phases, recomputes,
//!   variable projection, which trainer), re-exported by [`crate::config`].
//!
//! - [`model`]: the MLP encoder with Mish activations, `z = [x, g(x)]`, and the linear
//!   Koopman layer; its f64 host copy implements [`crate::Observables`].
//! - [`burn`]: burn's autodiff trainer (the GPU's) and the training device.
//! - [`native`]: the CPU's trainer (a hand-written forward and backward pass).
//! - [`trainer`]: pretraining (Eq. 15), the KDE swap, B-KDE steps, recomputes and their
//!   schedule, variable projection from the kept pair.
//! - [`varpro`]: variable-projection B-KDE (the exact solve inside every gradient step) of
//!   any [`Trainable`] lifting ([`trainable`]: the encoder, and RBF dictionaries' centres
//!   and width); [`optimize`]: Adam or L-BFGS on any problem, early stopping on the
//!   validation error.
//!
//! The run itself (data, phases, evaluation) is the experiment [`crate::experiment::bkde`].

pub mod adam;
pub mod burn;
pub mod model;
pub mod native;
pub mod optimize;
pub mod options;
pub mod trainable;
pub mod trainer;
pub mod varpro;

pub use self::burn::{burn_device, TrainDevice};
pub use model::{HostEncoder, Network};
pub use trainable::Trainable;

//! Neural observables and B-KDE (paper §IV, Algorithm 1), in burn.
//!
//! - [`network`]: the MLP encoder with Mish activations, `z = [x, g(x)]`, and the linear
//!   Koopman layer; its f64 host copy implements [`crate::Observables`].
//! - [`config`]: presets (Tables I and II) and their TOML / `--set` overrides.
//! - [`train`]: pretraining (Eq. 15), the KDE swap, B-KDE with recomputes, evaluation.
//! - [`model`]: saving a trained model and loading it back for `bkde predict`.

pub mod config;
pub mod model;
pub mod network;
pub mod train;

pub use config::RunConfig;
pub use network::{HostEncoder, Network};
pub use train::{burn_device, run, BkdeRun};

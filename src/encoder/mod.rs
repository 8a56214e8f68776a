//! Neural observables and B-KDE (paper §IV, Algorithm 1), in burn.
//!
//! - [`network`]: the MLP encoder with Mish activations, `z = [x, g(x)]`, and the linear
//!   Koopman layer; its f64 host copy implements [`crate::Observables`].
//! - [`config`]: presets (Tables I and II) and their TOML / `--set` overrides.
//! - [`native`]: the CPU's trainer (a hand-written forward and backward pass, burn's Adam),
//!   the default on the CPU; burn trains on a GPU.
//! - [`train`]: the trainer: pretraining (Eq. 15), the KDE swap, B-KDE steps, recomputes,
//!   and their schedule.
//! - [`varpro`]: variable-projection B-KDE (the exact solve inside every gradient step),
//!   Adam or L-BFGS, early stopping on the validation error.
//! - [`run`]: `bkde run` end to end on the shared pipeline.

pub mod config;
pub mod native;
pub mod network;
pub mod run;
pub mod train;
pub mod varpro;

pub use config::RunConfig;
pub use network::{HostEncoder, Network};
pub use run::{burn_device, run, run_from, BkdeRun, TrainDevice};

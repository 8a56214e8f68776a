//! Where an experiment runs: the one argument besides its configuration that every entry
//! point takes (`run(&config, &env)`).

use crate::backend::cpu::Cpu;
use crate::backend::Compute;
use crate::encoder::TrainDevice;
use crate::util::progress::{Progress, Silent};

/// The devices an experiment runs on and where it reports progress; everything else it
/// needs is in its configuration.
#[derive(Clone)]
pub struct Env<'a> {
    /// The device of the parallel stages: sampling, the flow map, the reductions.
    pub compute: &'a dyn Compute,
    /// Where B-KDE trains its network (unused by the experiments without one).
    pub train: TrainDevice,
    /// Phases and their progress.
    pub progress: &'a dyn Progress,
}

impl<'a> Env<'a> {
    /// Everything on `compute`, training on burn's CPU backend, no progress shown.
    pub fn new(compute: &'a dyn Compute) -> Self {
        Self {
            compute,
            train: TrainDevice::cpu(),
            progress: &Silent,
        }
    }

    /// The same environment reporting progress to `progress`.
    pub fn with_progress(self, progress: &'a dyn Progress) -> Self {
        Self { progress, ..self }
    }

    /// The same environment training the network on `train`.
    pub fn with_train(self, train: TrainDevice) -> Self {
        Self { train, ..self }
    }
}

impl Env<'static> {
    /// The f64 reference: the CPU for everything, silent.
    pub fn cpu() -> Self {
        Self::new(&Cpu)
    }
}

impl std::fmt::Debug for Env<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Env")
            .field("compute", &self.compute.name())
            .field("train", &self.train.name)
            .finish_non_exhaustive()
    }
}

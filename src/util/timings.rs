//! Wall-clock seconds of every stage: the one record every experiment fills in and every
//! report writes (`metrics.json`'s `timings`).

use serde::Serialize;

/// Seconds of each stage (0 for a stage an experiment does not run).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Timings {
    /// Halton points and the energy filter.
    pub sample_s: f64,
    /// The flow map of the training samples (forced, for a fit with inputs).
    pub flow_s: f64,
    /// The validation trajectories.
    pub validation_s: f64,
    /// Reductions of lifted pairs into least-squares factors (every fit).
    pub reduce_s: f64,
    /// Solves from the factors (every fit).
    pub solve_s: f64,
    pub pretrain_s: f64,
    pub pretrain_epoch_mean_s: f64,
    pub bkde_s: f64,
    pub bkde_epoch_mean_s: f64,
    /// Variable-projection B-KDE, whole (its exact solves included).
    pub varpro_s: f64,
    /// The KDE fits, whole (lifting, reduction, solve, errors): the swap and the
    /// recomputes of a run, the fit with inputs.
    pub kde_s: f64,
    /// The EDMD-RBF baseline, whole.
    pub edmd_s: f64,
    /// Rollouts of every method and their errors.
    pub evaluate_s: f64,
}

impl Timings {
    /// Adds every stage of `other` (a replicate's, a second fit's) to these.
    pub fn add(&mut self, other: &Timings) {
        let pairs = [
            (&mut self.sample_s, other.sample_s),
            (&mut self.flow_s, other.flow_s),
            (&mut self.validation_s, other.validation_s),
            (&mut self.reduce_s, other.reduce_s),
            (&mut self.solve_s, other.solve_s),
            (&mut self.pretrain_s, other.pretrain_s),
            (&mut self.bkde_s, other.bkde_s),
            (&mut self.varpro_s, other.varpro_s),
            (&mut self.kde_s, other.kde_s),
            (&mut self.edmd_s, other.edmd_s),
            (&mut self.evaluate_s, other.evaluate_s),
        ];
        for (slot, v) in pairs {
            *slot += v;
        }
    }
}

/// Runs `f` and adds its seconds to `slot`.
pub fn timed<T>(slot: &mut f64, f: impl FnOnce() -> T) -> T {
    let t = std::time::Instant::now();
    let out = f();
    *slot += t.elapsed().as_secs_f64();
    out
}

//! Enough samples, chosen for the user (`bkde edmd --target-error E`): the replicates'
//! standard error is an estimate of the sampling error that needs no reference, so the run
//! doubles the raw index range of every replicate, appending the new samples to its
//! least-squares factor ([`crate::kde::Factor::merge`]; nothing is fitted again), until
//! that error is below `E`, and reports the `N` it chose.
//!
//! What is measured ([`TargetOn`]):
//! - `one-step` (the default): the relative standard error of the held-out one-step error,
//!   `max_j se(MAE_1,j) / MAE_1,j` over the state coordinates `j`, the MAE at step 1 of the
//!   validation rollouts (trajectories the fit never saw);
//! - `a`: the relative standard error of the mean Koopman matrix,
//!   `sqrt(Σ_r ‖A_r − Ā‖² / (R (R − 1))) / ‖Ā‖` (Frobenius norms).

use serde::Serialize;

use super::replicates::Replicates;
use crate::error::{Error, Result};
use crate::util::timings::Timings;

crate::choice! {
    /// Which standard error `--target-error` bounds.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum TargetOn: "target" {
        /// The held-out one-step MAE's relative standard error (largest over the states).
        #[default]
        OneStep = "one-step",
        /// The mean Koopman matrix's relative standard error (Frobenius norm).
        A = "a",
    }
}

/// The raw indices per replicate a target run stops at by default (2^24: about 1.7 × 10^7,
/// some 100 s per replicate of EDMD-RBF100 on the pendulum on two CPU cores).
pub const DEFAULT_MAX_RAW: u64 = 1 << 24;

/// `--target-error`: the bound, what it bounds and where the doubling stops.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TargetError {
    /// The relative standard error to reach.
    pub value: f64,
    pub on: TargetOn,
    /// Raw indices per replicate beyond which the run stops doubling (and says the target
    /// was not reached).
    pub max_raw: u64,
}

impl TargetError {
    /// A bound of `value` on the one-step error, doubling up to [`DEFAULT_MAX_RAW`].
    pub fn new(value: f64) -> Self {
        Self {
            value,
            on: TargetOn::OneStep,
            max_raw: DEFAULT_MAX_RAW,
        }
    }

    pub fn check(&self) -> Result<()> {
        if !(self.value.is_finite() && self.value > 0.0) {
            return Err(Error::invalid(
                "target error",
                self.value,
                "a positive relative standard error (0.01: 1 %)",
            ));
        }
        if self.max_raw == 0 {
            return Err(Error::invalid(
                "target's largest raw index count",
                0,
                "at least 1",
            ));
        }
        Ok(())
    }

    /// [`TargetError::check`], and at least two replicates (`replicates`), whose spread is
    /// the error it bounds.
    pub fn check_for(&self, replicates: usize) -> Result<()> {
        self.check()?;
        if replicates < 2 {
            return Err(Error::Conflict {
                given: "--target-error with one replicate".into(),
                expected: "at least two replicates, whose spread is the error it bounds \
                           (--replicates 4)"
                    .into(),
            });
        }
        Ok(())
    }

    /// The standard error this target bounds, of `stats`.
    pub fn measure(&self, stats: &Replicates) -> Result<f64> {
        match self.on {
            TargetOn::OneStep => {
                let one = stats.mae.iter().find(|m| m.step == 1).ok_or_else(|| {
                    Error::Internal("the replicates have no MAE at step 1".into())
                })?;
                Ok(one
                    .per_state
                    .iter()
                    .map(|s| s.se / s.mean.abs())
                    .fold(0.0, f64::max))
            }
            TargetOn::A => {
                let r = stats.rows.len() as f64;
                let sum: f64 = stats.rows.iter().map(|row| row.a_deviation.powi(2)).sum();
                Ok((sum / (r * (r - 1.0))).sqrt())
            }
        }
    }
}

/// The replicates of a fit, as a target error grows them ([`TargetError::grow`]).
pub trait Growing {
    /// Raw indices and accepted samples behind it.
    fn size(&self) -> (u64, usize);
}

impl TargetError {
    /// Doubles every replicate (`grow(r, replicate, timings)`, which appends the next raw
    /// indices of replicate `r`'s sampler) until the standard error of their statistics
    /// (`stats(replicates, timings)`, starting from `first`) is below the target, or a
    /// doubling would pass `max_raw`. Returns the last statistics and every size tried.
    /// The one loop of `bkde edmd --target-error` and `bkde fit-inputs --target-error`.
    pub fn grow<T: Growing>(
        &self,
        replicates: &mut [T],
        first: Replicates,
        grow: &mut dyn FnMut(usize, &mut T, &mut Timings) -> Result<()>,
        stats: &mut dyn FnMut(&[T], &mut Timings) -> Result<Replicates>,
        timings: &mut Timings,
    ) -> Result<(Replicates, TargetReport)> {
        let stage = |reps: &[T], value| {
            let (raw_count, n_samples) = reps[0].size();
            TargetStage {
                raw_count,
                n_samples,
                value,
            }
        };
        let mut current = first;
        let mut value = self.measure(&current)?;
        let mut stages = vec![stage(replicates, value)];
        while value > self.value
            && replicates
                .iter()
                .all(|r| r.size().0.saturating_mul(2) <= self.max_raw)
        {
            for (r, rep) in replicates.iter_mut().enumerate() {
                grow(r, rep, timings)?;
            }
            current = stats(replicates, timings)?;
            value = self.measure(&current)?;
            stages.push(stage(replicates, value));
        }
        let report = TargetReport {
            target: *self,
            reached: value <= self.value,
            stages,
        };
        Ok((current, report))
    }
}

/// One size the run tried.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TargetStage {
    /// Raw indices of replicate 0 (every replicate draws the same count, or doubles its own
    /// with an accepted-sample request).
    pub raw_count: u64,
    /// Accepted samples of replicate 0.
    pub n_samples: usize,
    /// The measured relative standard error.
    pub value: f64,
}

/// What `--target-error` did: every size tried and whether the last met the bound.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetReport {
    pub target: TargetError,
    pub reached: bool,
    pub stages: Vec<TargetStage>,
}

impl TargetReport {
    /// The size chosen: the last stage.
    pub fn chosen(&self) -> &TargetStage {
        self.stages
            .last()
            .expect("a target report holds the stage it started from")
    }

    /// The warning of a target not reached.
    pub fn warning(&self) -> Option<String> {
        (!self.reached).then(|| {
            let last = self.chosen();
            format!(
                "the target error {:.1e} ({}) was not reached: {:.2e} at {} raw indices per \
                 replicate, the limit (raise it with --max-raw)",
                self.target.value, self.target.on, last.value, last.raw_count
            )
        })
    }
}

impl std::fmt::Display for TargetReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let last = self.chosen();
        let what = match self.target.on {
            TargetOn::OneStep => "the held-out one-step MAE",
            TargetOn::A => "A",
        };
        writeln!(
            f,
            "target: relative standard error of {what} below {:.1e}: {} at N = {} samples ({} raw indices per replicate)",
            self.target.value,
            if self.reached { "reached" } else { "NOT reached" },
            last.n_samples,
            last.raw_count
        )?;
        let trail: Vec<String> = self
            .stages
            .iter()
            .map(|s| format!("{:.2e} (N = {})", s.value, s.n_samples))
            .collect();
        writeln!(f, "  by doubling: {}", trail.join(" -> "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::replicates::{MeanSe, ReplicateMae, ReplicateRow};
    use crate::sampling::{Sampler, SamplerKind};

    fn stats(per_state: Vec<MeanSe>, deviations: &[f64]) -> Replicates {
        Replicates {
            count: deviations.len(),
            sampler: Sampler::new(SamplerKind::Sobol, 0),
            one_step_state_mse: MeanSe { mean: 1.0, se: 0.0 },
            spectral_radius: MeanSe { mean: 1.0, se: 0.0 },
            leading_moduli: vec![],
            a_deviation: MeanSe { mean: 0.0, se: 0.0 },
            mae: vec![ReplicateMae {
                rollout: "reencode",
                step: 1,
                per_state,
            }],
            rows: deviations
                .iter()
                .map(|&a_deviation| ReplicateRow {
                    seed: 0,
                    n_samples: 10,
                    rank: 3,
                    one_step_state_mse: 1.0,
                    spectral_radius: 1.0,
                    a_deviation,
                })
                .collect(),
            curve: Default::default(),
        }
    }

    #[test]
    fn the_measures_are_the_documented_ones() {
        let s = stats(
            vec![MeanSe { mean: 2.0, se: 0.1 }, MeanSe { mean: 1.0, se: 0.2 }],
            &[0.3, 0.4],
        );
        let one = TargetError::new(0.1).measure(&s).unwrap();
        assert!((one - 0.2).abs() < 1e-15, "{one}");
        let a = TargetError {
            on: TargetOn::A,
            ..TargetError::new(0.1)
        };
        // sqrt((0.09 + 0.16) / (2 · 1)).
        assert!((a.measure(&s).unwrap() - 0.125f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn bad_targets_are_errors() {
        for v in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(TargetError::new(v).check().is_err(), "{v}");
        }
        let t = TargetError {
            max_raw: 0,
            ..TargetError::new(0.1)
        };
        assert!(t.check().is_err());
    }
}

//! Randomised replicates of one fit: the same model fitted on `R` independent
//! randomisations of the sampler ([`crate::sampling::Sampler::replicate`]), and the mean ±
//! standard error of its headline numbers. The spread of unbiased replicates is an estimate
//! of the sampling error of the QMC integrals behind `A` that needs no reference solution.

use nalgebra::DMatrix;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::fit::eval::{ErrorStats, Rollout};
use crate::kde::Diagnostics;
use crate::sampling::Sampler;

/// A mean over replicates and its standard error `s / √R` (`s` the sample standard
/// deviation; 0 for one replicate).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanSe {
    pub mean: f64,
    pub se: f64,
}

impl MeanSe {
    /// The mean and standard error of `values` (at least one).
    pub fn of(values: &[f64]) -> Self {
        let r = values.len() as f64;
        let mean = values.iter().sum::<f64>() / r;
        let se = if values.len() < 2 {
            0.0
        } else {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (r - 1.0);
            (var / r).sqrt()
        };
        Self { mean, se }
    }
}

impl std::fmt::Display for MeanSe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.3e} ± {:.1e}", self.mean, self.se)
    }
}

/// One replicate's fit, as [`Replicates::of`] takes it.
#[derive(Debug, Clone)]
pub struct ReplicateFit {
    /// The sampler's seed.
    pub seed: u64,
    pub n_samples: usize,
    pub a: DMatrix<f64>,
    pub diagnostics: Diagnostics,
    /// MAE statistics per rollout against the shared validation truth.
    pub mae: Vec<(Rollout, ErrorStats)>,
}

/// One replicate in the metrics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplicateRow {
    pub seed: u64,
    pub n_samples: usize,
    pub rank: usize,
    pub one_step_state_mse: f64,
    pub spectral_radius: f64,
    /// `‖A_r − Ā‖_F / ‖Ā‖_F`.
    pub a_deviation: f64,
}

/// The MAE of one rollout at one step over the replicates, per state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplicateMae {
    pub rollout: &'static str,
    pub step: usize,
    pub per_state: Vec<MeanSe>,
}

/// What the replicates say: every headline number as mean ± standard error.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Replicates {
    pub count: usize,
    /// The first replicate's sampler; replicate `r` has seed `seed + r`.
    pub sampler: Sampler,
    /// The one-step state MSE on each replicate's own training pairs.
    pub one_step_state_mse: MeanSe,
    pub spectral_radius: MeanSe,
    /// `|λ_k|` of the leading eigenvalues of `A`, largest first.
    pub leading_moduli: Vec<MeanSe>,
    /// `‖A_r − Ā‖_F / ‖Ā‖_F`, `Ā` the mean of the replicates' `A`: the relative sampling
    /// error of one replicate's `A`.
    pub a_deviation: MeanSe,
    /// The validation MAE at the summary steps, each rollout.
    pub mae: Vec<ReplicateMae>,
    pub rows: Vec<ReplicateRow>,
    /// The re-encoded rollout's MAE at every step, mean ± standard error per state (the
    /// figure's and `mae_replicates.csv`'s; the metrics hold the summary steps).
    #[serde(skip)]
    pub curve: MaeCurveSe,
}

/// The MAE of a rollout at every step over the replicates: `mean[t][j]`, `se[t][j]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MaeCurveSe {
    pub mean: Vec<Vec<f64>>,
    pub se: Vec<Vec<f64>>,
}

impl Replicates {
    /// The statistics of `fits` (at least two, with `A` of one shape), their MAE at
    /// `steps`.
    pub fn of(sampler: Sampler, fits: &[ReplicateFit], steps: &[usize]) -> Result<Self> {
        let Some(first) = fits.first() else {
            return Err(Error::EmptySampleSet("no replicates".into()));
        };
        if fits.iter().any(|f| f.a.shape() != first.a.shape()) {
            return Err(Error::Internal(
                "replicates of one dictionary with Koopman matrices of different shapes".into(),
            ));
        }
        let r = fits.len() as f64;
        let mean_a = fits.iter().fold(
            DMatrix::zeros(first.a.nrows(), first.a.ncols()),
            |acc, f| acc + &f.a,
        ) / r;
        let norm = mean_a.norm();
        let stat =
            |f: &dyn Fn(&ReplicateFit) -> f64| MeanSe::of(&fits.iter().map(f).collect::<Vec<_>>());
        let n_leading = fits
            .iter()
            .map(|f| f.diagnostics.leading_eigenvalues.len())
            .min()
            .unwrap_or(0);
        let leading_moduli = (0..n_leading)
            .map(|k| {
                stat(&|f| {
                    let [re, im] = f.diagnostics.leading_eigenvalues[k];
                    re.hypot(im)
                })
            })
            .collect();
        let mut mae = Vec::new();
        for (k, (rollout, stats)) in first.mae.iter().enumerate() {
            for &step in steps.iter().filter(|&&s| s < stats.n_states()) {
                let per_state = (0..stats.mean[step].len())
                    .map(|i| stat(&|f| f.mae[k].1.mean[step][i]))
                    .collect();
                mae.push(ReplicateMae {
                    rollout: rollout.key(),
                    step,
                    per_state,
                });
            }
        }
        let mut curve = MaeCurveSe::default();
        if let Some(k) = first.mae.iter().position(|(r, _)| *r == Rollout::Reencode) {
            for t in 0..first.mae[k].1.n_states() {
                let at: Vec<MeanSe> = (0..first.mae[k].1.mean[t].len())
                    .map(|i| stat(&|f| f.mae[k].1.mean[t][i]))
                    .collect();
                curve.mean.push(at.iter().map(|v| v.mean).collect());
                curve.se.push(at.iter().map(|v| v.se).collect());
            }
        }
        let deviation = |f: &ReplicateFit| (&f.a - &mean_a).norm() / norm;
        Ok(Self {
            count: fits.len(),
            sampler,
            one_step_state_mse: stat(&|f| f.diagnostics.train.state_mse),
            spectral_radius: stat(&|f| f.diagnostics.spectral_radius),
            leading_moduli,
            a_deviation: stat(&deviation),
            mae,
            rows: fits
                .iter()
                .map(|f| ReplicateRow {
                    seed: f.seed,
                    n_samples: f.n_samples,
                    rank: f.diagnostics.rank,
                    one_step_state_mse: f.diagnostics.train.state_mse,
                    spectral_radius: f.diagnostics.spectral_radius,
                    a_deviation: deviation(f),
                })
                .collect(),
            curve,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_standard_error_are_the_textbook_ones() {
        let s = MeanSe::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.mean, 2.5);
        // Sample variance 5/3, over R = 4.
        assert!((s.se - (5.0f64 / 3.0 / 4.0).sqrt()).abs() < 1e-15);
        assert_eq!(MeanSe::of(&[7.0]).se, 0.0);
    }
}

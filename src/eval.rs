//! Multi-step prediction with a Koopman model and its error statistics.

use nalgebra::{DMatrix, DMatrixView};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::observables::Observables;
use crate::trajectory::{collect, Stepper, Trajectories};
use rayon::prelude::*;

/// How a Koopman model is rolled out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Rollout {
    /// Re-lift every step: `x_{t+1} = [A z(x_t)]_{1..d}` (the paper's evaluation, §V-A).
    Reencode,
    /// Pure linear: `z_t = A^t z(x_0)`, `x_t = [z_t]_{1..d}`.
    Linear,
}

impl Rollout {
    /// Both rollouts, in report order.
    pub const ALL: [Rollout; 2] = [Rollout::Reencode, Rollout::Linear];

    /// Key used in reports.
    pub fn key(self) -> &'static str {
        match self {
            Self::Reencode => "reencode",
            Self::Linear => "linear",
        }
    }
}

/// Predicts `steps` steps from each initial state of `x0` (row-major) with `A`.
///
/// Trajectories advance in blocks of [`ROLLOUT_BLOCK`], blocks in parallel, so a learned
/// encoder lifts one batch per block and step. The linear rollout of an unstable `A` may
/// overflow; such values stay non-finite in the result (and in the error statistics)
/// rather than being hidden.
pub fn predict(
    a: &DMatrix<f64>,
    obs: &dyn Observables,
    x0: &[f64],
    steps: usize,
    rollout: Rollout,
) -> Result<Trajectories> {
    collect(&ModelStepper::new(a, obs, rollout)?, x0, steps)
}

/// Trajectories per block of a model rollout (one lift and one product per block and step).
pub const ROLLOUT_BLOCK: usize = 1024;

/// A Koopman model's rollout as a [`Stepper`], for [`predict`] and for predictions
/// streamed to a file (`bkde predict`).
pub struct ModelStepper<'a> {
    a: &'a DMatrix<f64>,
    /// The state rows of `A`: `x_{t+1} = A_x z_t` in the re-encoded rollout.
    a_state: DMatrix<f64>,
    obs: &'a dyn Observables,
    rollout: Rollout,
}

impl<'a> ModelStepper<'a> {
    /// Checks that `a` fits `obs`.
    pub fn new(a: &'a DMatrix<f64>, obs: &'a dyn Observables, rollout: Rollout) -> Result<Self> {
        let (d, m) = (obs.state_dim(), obs.dim());
        if a.shape() != (m, m) || d > m {
            return Err(Error::Dimension(format!(
                "A is {:?}, the observables have dimension {m}",
                a.shape()
            )));
        }
        Ok(Self {
            a,
            a_state: a.rows(0, d).into_owned(),
            obs,
            rollout,
        })
    }

    /// `Z^T` (m x n) of row-major states.
    fn lift(&self, x: &[f64]) -> Result<DMatrix<f64>> {
        let m = self.obs.dim();
        let n = x.len() / self.obs.state_dim();
        let mut buf = vec![0.0; n * m];
        self.obs.lift_batch(x, &mut buf)?;
        Ok(DMatrix::from_vec(m, n, buf))
    }

    /// `k` steps of one block; the states trajectory-major.
    fn run(&self, zt: &mut DMatrix<f64>, k: usize) -> Result<Vec<f64>> {
        let (d, m, n) = (self.obs.state_dim(), self.obs.dim(), zt.ncols());
        let mut out = vec![0.0; n * k * d];
        let mut buf = vec![0.0; n * m];
        for t in 0..k {
            match self.rollout {
                Rollout::Linear => *zt = self.a * &*zt,
                Rollout::Reencode => {
                    let xt = &self.a_state * &*zt;
                    self.obs.lift_batch(xt.as_slice(), &mut buf)?;
                    zt.copy_from(&DMatrixView::from_slice(&buf, m, n));
                }
            }
            for j in 0..n {
                let at = (j * k + t) * d;
                out[at..at + d].copy_from_slice(&zt.as_slice()[j * m..j * m + d]);
            }
        }
        Ok(out)
    }
}

impl Stepper for ModelStepper<'_> {
    /// `Z^T` of each block of [`ROLLOUT_BLOCK`] trajectories.
    type Carry = Vec<DMatrix<f64>>;

    fn state_dim(&self) -> usize {
        self.obs.state_dim()
    }

    fn carry_bytes(&self) -> usize {
        self.obs.dim() * 8
    }

    fn start(&self, x0: &[f64]) -> Result<Self::Carry> {
        let d = self.obs.state_dim();
        if x0.is_empty() || !x0.len().is_multiple_of(d) {
            return Err(Error::Dimension(format!(
                "{} initial values do not form states of dimension {d}",
                x0.len()
            )));
        }
        x0.par_chunks(ROLLOUT_BLOCK * d)
            .map(|x| self.lift(x))
            .collect()
    }

    fn advance(&self, carry: &mut Self::Carry, k: usize) -> Result<Vec<f64>> {
        let parts: Vec<Vec<f64>> = carry
            .par_iter_mut()
            .map(|zt| self.run(zt, k))
            .collect::<Result<_>>()?;
        Ok(parts.concat())
    }
}

/// Mean and (population) standard deviation over trajectories of the absolute error,
/// per step and state variable: `mean[t][i]`, `std[t][i]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ErrorStats {
    pub mean: Vec<Vec<f64>>,
    pub std: Vec<Vec<f64>>,
}

impl ErrorStats {
    /// Number of steps covered (including step 0).
    pub fn n_states(&self) -> usize {
        self.mean.len()
    }
}

/// Mean absolute error of `pred` against `truth`, per step and variable.
pub fn mae(pred: &Trajectories, truth: &Trajectories) -> Result<ErrorStats> {
    if (pred.n_traj(), pred.n_states(), pred.dim())
        != (truth.n_traj(), truth.n_states(), truth.dim())
    {
        return Err(Error::Dimension(format!(
            "prediction {}x{}x{} vs truth {}x{}x{}",
            pred.n_traj(),
            pred.n_states(),
            pred.dim(),
            truth.n_traj(),
            truth.n_states(),
            truth.dim()
        )));
    }
    let (n, d) = (pred.n_traj() as f64, pred.dim());
    let mut mean = vec![vec![0.0; d]; pred.n_states()];
    let mut std = vec![vec![0.0; d]; pred.n_states()];
    for t in 0..pred.n_states() {
        for i in 0..d {
            let errs =
                (0..pred.n_traj()).map(|k| (pred.state(k, t)[i] - truth.state(k, t)[i]).abs());
            let mu = errs.clone().sum::<f64>() / n;
            let var = errs.map(|e| (e - mu) * (e - mu)).sum::<f64>() / n;
            mean[t][i] = mu;
            std[t][i] = var.sqrt();
        }
    }
    Ok(ErrorStats { mean, std })
}

/// The MAE of the equilibrium predictor: `x̂_0 = x_0` and `x̂_t = x_eq` for `t ≥ 1` (the
/// mass is at rest), against `truth`. A model whose error exceeds it has stopped
/// predicting anything but the decay.
pub fn equilibrium_mae(x_eq: &[f64], truth: &Trajectories) -> Result<ErrorStats> {
    let d = truth.dim();
    if x_eq.len() != d {
        return Err(Error::Dimension(format!(
            "an equilibrium of {} values for states of dimension {d}",
            x_eq.len()
        )));
    }
    let mut data = Vec::with_capacity(truth.n_traj() * truth.n_states() * d);
    for k in 0..truth.n_traj() {
        data.extend_from_slice(truth.state(k, 0));
        for _ in 1..truth.n_states() {
            data.extend_from_slice(x_eq);
        }
    }
    let pred = Trajectories::from_vec(truth.n_traj(), truth.n_states(), d, data)?;
    mae(&pred, truth)
}

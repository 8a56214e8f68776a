//! Multi-step prediction with a Koopman model and its error statistics.

use nalgebra::{DMatrix, DMatrixView};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::observables::Observables;
use crate::trajectory::Trajectories;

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
/// All trajectories advance together, so a learned encoder lifts one batch per step.
/// The linear rollout of an unstable `A` may overflow; such values stay non-finite in
/// the result (and in the error statistics) rather than being hidden.
pub fn predict(
    a: &DMatrix<f64>,
    obs: &dyn Observables,
    x0: &[f64],
    steps: usize,
    rollout: Rollout,
) -> Result<Trajectories> {
    let (d, m) = (obs.state_dim(), obs.dim());
    if a.shape() != (m, m) {
        return Err(Error::Dimension(format!(
            "A is {:?}, the observables have dimension {m}",
            a.shape()
        )));
    }
    if x0.is_empty() || !x0.len().is_multiple_of(d) {
        return Err(Error::Dimension(format!(
            "{} initial values do not form states of dimension {d}",
            x0.len()
        )));
    }
    let n = x0.len() / d;
    let mut out = vec![0.0; n * (steps + 1) * d];
    let store = |out: &mut [f64], t: usize, zt: &DMatrix<f64>| {
        for k in 0..n {
            let at = (k * (steps + 1) + t) * d;
            for i in 0..d {
                out[at + i] = zt[(i, k)];
            }
        }
    };
    // Lifted states as columns: Z^T is m x n.
    let mut buf = vec![0.0; n * m];
    obs.lift_batch(x0, &mut buf)?;
    let mut zt = DMatrix::from_column_slice(m, n, &buf);
    store(&mut out, 0, &zt);
    let a_state = a.rows(0, d).into_owned();
    let mut x = vec![0.0; n * d];
    for t in 1..=steps {
        match rollout {
            Rollout::Linear => zt = a * &zt,
            Rollout::Reencode => {
                let xt = &a_state * &zt;
                x.copy_from_slice(xt.as_slice());
                obs.lift_batch(&x, &mut buf)?;
                zt.copy_from(&DMatrixView::from_slice(&buf, m, n));
            }
        }
        store(&mut out, t, &zt);
    }
    Trajectories::from_vec(n, steps + 1, d, out)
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

//! Multi-step prediction with a Koopman model and its error statistics.

use nalgebra::{DMatrix, DMatrixView};
use serde::Serialize;

use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::{collect, Stepper, Trajectories};
use crate::observables::Observables;
use rayon::prelude::*;

crate::choice! {
    /// How a Koopman model is rolled out.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Rollout: "rollout" {
        /// Re-lift every step: `x_{t+1} = [A z(x_t)]_{1..d}` (the paper's evaluation, §V-A).
        Reencode = "reencode",
        /// Pure linear: `z_t = A^t z(x_0)`, `x_t = [z_t]_{1..d}`.
        Linear = "linear",
    }
}

/// Predicts `steps` steps from each initial state of `x0` (row-major) with `A` (and `B`
/// under `inputs`, for a model with inputs).
///
/// Trajectories advance in blocks of [`ROLLOUT_BLOCK`], blocks in parallel, so a learned
/// encoder lifts one batch per block and step. The linear rollout of an unstable `A` may
/// overflow; such values stay non-finite in the result (and in the error statistics)
/// rather than being hidden.
pub fn predict(
    model: Model<'_>,
    obs: &dyn Observables,
    x0: &[f64],
    steps: usize,
    rollout: Rollout,
) -> Result<Trajectories> {
    collect(&ModelStepper::new(model, obs, rollout)?, x0, steps)
}

/// Trajectories per block of a model rollout (one lift and one product per block and step).
pub const ROLLOUT_BLOCK: usize = 1024;

/// The inputs `u_t` a rollout of a model with inputs applies, held over each step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Inputs<'a> {
    /// One sequence for every trajectory: `steps × p` values, row-major.
    Shared(&'a [f64]),
    /// A sequence per trajectory: `[trajectory][step][input]`, `steps` inputs each.
    PerTrajectory { values: &'a [f64], steps: usize },
}

/// A linear model in the lifted space: `z' = A z` or, with inputs, `z' = A z + B u`, or
/// the bilinear `z' = A z + Σ_i u_i B_i z + B u` ([`crate::control::ModelClass`]).
#[derive(Debug, Clone, Copy)]
pub struct Model<'a> {
    pub a: &'a DMatrix<f64>,
    /// The input matrix (`dim × p`, or `dim × p (dim + 1)` bilinear: `[B_0 … B_{p-1} B]`)
    /// and the inputs applied, for a model with inputs.
    pub b: Option<(&'a DMatrix<f64>, Inputs<'a>)>,
    pub class: crate::control::ModelClass,
}

impl<'a> Model<'a> {
    /// The autonomous model `z' = A z`.
    pub fn autonomous(a: &'a DMatrix<f64>) -> Self {
        Self {
            a,
            b: None,
            class: crate::control::ModelClass::Linear,
        }
    }

    /// The model `z' = A z + B u` under `inputs`.
    pub fn forced(a: &'a DMatrix<f64>, b: &'a DMatrix<f64>, inputs: Inputs<'a>) -> Self {
        Self {
            a,
            b: Some((b, inputs)),
            class: crate::control::ModelClass::Linear,
        }
    }

    /// The model of `class` under `inputs`: `b` is the input matrix of its regressors
    /// ([`crate::control::ModelClass::fill`]; for the bilinear class `[B_0 … B_{p-1} B]`).
    pub fn of_class(
        a: &'a DMatrix<f64>,
        b: &'a DMatrix<f64>,
        inputs: Inputs<'a>,
        class: crate::control::ModelClass,
    ) -> Self {
        Self {
            a,
            b: Some((b, inputs)),
            class,
        }
    }

    /// The bilinear model `z' = A z + Σ_i u_i B_i z + B u` under `inputs`; `b` is
    /// `[B_0 … B_{p-1} B]` (`dim × p (dim + 1)`).
    pub fn bilinear(a: &'a DMatrix<f64>, b: &'a DMatrix<f64>, inputs: Inputs<'a>) -> Self {
        Self::of_class(a, b, inputs, crate::control::ModelClass::Bilinear)
    }
}

/// The input part of a [`ModelStepper`]: `B`, its state rows, the inputs.
struct Forcing<'a> {
    b: &'a DMatrix<f64>,
    b_state: DMatrix<f64>,
    inputs: Inputs<'a>,
    class: crate::control::ModelClass,
    /// Inputs per step.
    p: usize,
}

impl Forcing<'_> {
    /// Inputs per step.
    fn p(&self) -> usize {
        self.p
    }

    /// The regressors `W` (a column per trajectory) that `B` multiplies, from the inputs
    /// `U` (`p × n`) and the lifted states `Z^T` (`m × n`): `U`, or `[u ⊗ z; u]`.
    fn regressors(&self, u: DMatrix<f64>, zt: &DMatrix<f64>) -> DMatrix<f64> {
        match self.class {
            crate::control::ModelClass::Linear => u,
            class => {
                let (m, n, p) = (zt.nrows(), zt.ncols(), self.p);
                let mut w = DMatrix::zeros(class.regressors(m, p), n);
                for j in 0..n {
                    let (z, uj) = (zt.column(j), u.column(j));
                    let mut col = w.column_mut(j);
                    self.class
                        .fill(z.as_slice(), uj.as_slice(), col.as_mut_slice());
                }
                w
            }
        }
    }

    /// Steps the inputs cover.
    fn steps(&self) -> usize {
        match self.inputs {
            Inputs::Shared(u) => u.len() / self.p(),
            Inputs::PerTrajectory { steps, .. } => steps,
        }
    }

    /// `U` (`p × n`, a column per trajectory) of step `t` for trajectories `first..first + n`.
    fn at(&self, first: usize, n: usize, t: usize) -> DMatrix<f64> {
        let p = self.p();
        match self.inputs {
            Inputs::Shared(u) => {
                let ut = &u[t * p..(t + 1) * p];
                DMatrix::from_fn(p, n, |i, _| ut[i])
            }
            Inputs::PerTrajectory { values, steps } => {
                DMatrix::from_fn(p, n, |i, j| values[((first + j) * steps + t) * p + i])
            }
        }
    }
}

/// A Koopman model's rollout as a [`Stepper`]: the one rollout of every model, with
/// inputs or without, for [`predict`] and for predictions streamed to a file (`bkde
/// predict`).
///
/// - re-encoded: `x_{t+1} = [A z(x_t) + B u_t]_{1..d}`, then `z_{t+1} = z(x_{t+1})`;
/// - linear: `z_{t+1} = A z_t + B u_t`, `x_t = [z_t]_{1..d}`.
pub struct ModelStepper<'a> {
    a: &'a DMatrix<f64>,
    /// The state rows of `A`: `x_{t+1} = A_x z_t` in the re-encoded rollout.
    a_state: DMatrix<f64>,
    forcing: Option<Forcing<'a>>,
    obs: &'a dyn Observables,
    rollout: Rollout,
}

/// One block of trajectories of a [`ModelStepper`] between pieces.
pub struct Block {
    /// `Z^T` (`m × n`): the lifted state of each trajectory.
    zt: DMatrix<f64>,
    /// Index of the block's first trajectory, and the step it is at.
    first: usize,
    t: usize,
}

impl<'a> ModelStepper<'a> {
    /// Checks that `model` fits `obs` (and that inputs come with `B`, in whole steps).
    pub fn new(model: Model<'a>, obs: &'a dyn Observables, rollout: Rollout) -> Result<Self> {
        let (d, m) = (obs.state_dim(), obs.dim());
        let a = model.a;
        if a.shape() != (m, m) || d > m {
            return Err(Error::Shape {
                what: "A",
                expected: format!("{m} x {m} for the observables' {m}"),
                found: format!("{} x {}", a.nrows(), a.ncols()),
            });
        }
        let forcing = match model.b {
            None => None,
            Some((b, inputs)) => {
                let p = model.class.inputs(m, b.ncols()).unwrap_or(0);
                if b.nrows() != m || p == 0 {
                    return Err(Error::Shape {
                        what: "B",
                        expected: format!(
                            "{m} rows and a whole multiple of {} columns (the {} class's \
                             regressors per input; bilinear: [B_0 … B_(p-1) B])",
                            model.class.regressors(m, 1),
                            model.class
                        ),
                        found: format!("{} x {}", b.nrows(), b.ncols()),
                    });
                }
                let values = match inputs {
                    Inputs::Shared(u) => u,
                    Inputs::PerTrajectory { values, .. } => values,
                };
                if !values.len().is_multiple_of(p) {
                    return Err(Error::Shape {
                        what: "input sequence",
                        expected: format!("whole steps of {p} inputs"),
                        found: format!("{} values", values.len()),
                    });
                }
                ensure_finite(values, || "inputs".into())?;
                Some(Forcing {
                    b,
                    b_state: b.rows(0, d).into_owned(),
                    inputs,
                    class: model.class,
                    p,
                })
            }
        };
        Ok(Self {
            a,
            a_state: a.rows(0, d).into_owned(),
            forcing,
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
    fn run(&self, block: &mut Block, k: usize) -> Result<Vec<f64>> {
        let (d, m, n) = (self.obs.state_dim(), self.obs.dim(), block.zt.ncols());
        if let Some(f) = &self.forcing {
            if block.t + k > f.steps() {
                return Err(Error::Shape {
                    what: "input sequence",
                    expected: format!("at least {} steps", block.t + k),
                    found: format!("{} steps", f.steps()),
                });
            }
        }
        let zt = &mut block.zt;
        let mut out = vec![0.0; n * k * d];
        let mut buf = vec![0.0; n * m];
        for s in 0..k {
            let u = self
                .forcing
                .as_ref()
                .map(|f| (f, f.at(block.first, n, block.t + s)));
            match (self.rollout, u) {
                (Rollout::Linear, None) => *zt = self.a * &*zt,
                (Rollout::Linear, Some((f, u))) => {
                    let w = f.regressors(u, zt);
                    *zt = self.a * &*zt + f.b * w
                }
                (Rollout::Reencode, u) => {
                    let xt = match u {
                        None => &self.a_state * &*zt,
                        Some((f, u)) => {
                            let w = f.regressors(u, zt);
                            &self.a_state * &*zt + &f.b_state * w
                        }
                    };
                    self.obs.lift_batch(xt.as_slice(), &mut buf)?;
                    zt.copy_from(&DMatrixView::from_slice(&buf, m, n));
                }
            }
            for j in 0..n {
                let at = (j * k + s) * d;
                out[at..at + d].copy_from_slice(&zt.as_slice()[j * m..j * m + d]);
            }
        }
        block.t += k;
        Ok(out)
    }
}

impl Stepper for ModelStepper<'_> {
    /// The blocks of [`ROLLOUT_BLOCK`] trajectories.
    type Carry = Vec<Block>;

    fn state_dim(&self) -> usize {
        self.obs.state_dim()
    }

    fn carry_bytes(&self) -> usize {
        self.obs.dim() * 8
    }

    fn start(&self, first: usize, x0: &[f64]) -> Result<Self::Carry> {
        let d = self.obs.state_dim();
        if x0.is_empty() || !x0.len().is_multiple_of(d) {
            return Err(Error::Shape {
                what: "initial states",
                expected: format!("whole states of dimension {d}"),
                found: format!("{} values", x0.len()),
            });
        }
        if let Some(
            f @ Forcing {
                inputs: Inputs::PerTrajectory { values, steps },
                ..
            },
        ) = &self.forcing
        {
            let need = (first + x0.len() / d) * steps * f.p();
            if values.len() < need {
                return Err(Error::Shape {
                    what: "input sequences",
                    expected: format!("{need} values, one sequence per trajectory"),
                    found: format!("{}", values.len()),
                });
            }
        }
        x0.par_chunks(ROLLOUT_BLOCK * d)
            .enumerate()
            .map(|(i, x)| {
                Ok(Block {
                    zt: self.lift(x)?,
                    first: first + i * ROLLOUT_BLOCK,
                    t: 0,
                })
            })
            .collect()
    }

    fn advance(&self, carry: &mut Self::Carry, k: usize) -> Result<Vec<f64>> {
        let parts: Vec<Vec<f64>> = carry
            .par_iter_mut()
            .map(|block| self.run(block, k))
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
        return Err(crate::error::shape(
            "prediction",
            format!(
                "{} x {} x {} (the truth)",
                truth.n_traj(),
                truth.n_states(),
                truth.dim()
            ),
            format!("{} x {} x {}", pred.n_traj(), pred.n_states(), pred.dim()),
        ));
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
        return Err(crate::error::shape(
            "equilibrium",
            format!("{d} values"),
            format!("{}", x_eq.len()),
        ));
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

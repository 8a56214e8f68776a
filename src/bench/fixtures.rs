//! The synthetic set-ups the benchmarks time (`bkde bench` and criterion alike): a
//! training epoch of the paper's shapes, one variable-projection evaluation, one MPC step.
//! They live here, not in the modules they exercise.

use burn::prelude::*;
use nalgebra::DMatrix;

use crate::config::Loss;
use crate::config::{paper, paper_batch};
use crate::control::mpc::{Disturbance, InputModel, Mpc, MpcSettings, Prediction, SqpSettings};
use crate::control::ModelClass;
use crate::encoder::burn::BurnTrainer;
use crate::encoder::model::{EpochTrainer, HostEncoder, Network};
use crate::encoder::native::NativeTrainer;
use crate::encoder::varpro::{EncoderProblem, Objective, Problem};
use crate::error::{Error, Result};
use crate::kde::KdeOptions;
use crate::observables::Observables;
use crate::system::{Interval, SystemKind};

/// A training shape of the paper: its name, state dimension, hidden widths, samples and
/// mini-batch rows (Table I: the pendulum; Table II: cable3).
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub name: &'static str,
    pub d: usize,
    pub hidden: &'static [usize],
    pub n: usize,
    pub batch: usize,
}

/// The shapes of Tables I and II, from the paper's table ([`crate::config::PAPER`]).
pub fn table_shapes() -> [Shape; 2] {
    let shape = |name, system: SystemKind, d| {
        let p = paper(system);
        Shape {
            name,
            d,
            hidden: p.hidden,
            n: p.n as usize,
            batch: paper_batch(system),
        }
    };
    [
        shape("table1", SystemKind::Pendulum, 2),
        shape("table2", SystemKind::Cable3, 6),
    ]
}

/// `n` synthetic pairs of dimension `d`: `x_i = sin(0.618 i)`, `F(x) = 0.99 x`.
fn synthetic_pairs(d: usize, n: usize) -> (Vec<f64>, Vec<f64>) {
    let x: Vec<f64> = (0..n * d)
        .map(|i| (i as f32 * 0.618_034).sin() as f64)
        .collect();
    let fx = x.iter().map(|v| (0.99 * *v as f32) as f64).collect();
    (x, fx)
}

/// One epoch of a freshly initialised network of `hidden` (burn's initialisation, seed 1)
/// on `n` synthetic pairs of dimension `d`, repeatable: what the benchmarks time.
pub struct BenchEpoch {
    trainer: NativeTrainer,
    x: Vec<f32>,
    fx: Vec<f32>,
    order: Vec<usize>,
    batch: usize,
}

impl BenchEpoch {
    /// The set-up of a shape of [`table_shapes`].
    pub fn new(d: usize, hidden: &[usize], n: usize, batch: usize) -> Result<Self> {
        let device = Device::flex();
        device.seed(1);
        let net = Network::new(d, hidden, &device)?;
        let x: Vec<f32> = (0..n * d).map(|i| (i as f32 * 0.618_034).sin()).collect();
        let fx = x.iter().map(|v| 0.99 * v).collect();
        Ok(Self {
            trainer: NativeTrainer::new(net.params_f32()?),
            x,
            fx,
            order: (0..n).collect(),
            batch,
        })
    }

    /// One epoch (Eq. 15, lr 1e-4).
    pub fn run(&mut self) -> Result<()> {
        self.trainer
            .epoch(&self.x, &self.fx, &self.order, self.batch, 1e-4, Loss::Eq15)
            .map(|_| ())
    }
}

/// One burn training epoch of a freshly initialised network on `n` synthetic pairs (the
/// burn trainer's own epoch, on any burn device): what `bkde bench` times for burn on a
/// GPU, at the paper's mini-batch and at larger ones, so that per-batch costs (launches,
/// synchronisation) show apart from the arithmetic. The data stay on the device; the epoch
/// reads its two means back once.
pub struct BenchBurnEpoch {
    net: Network,
    trainer: BurnTrainer,
    order: Vec<i64>,
    batch: usize,
}

impl BenchBurnEpoch {
    pub fn new(
        d: usize,
        hidden: &[usize],
        n: usize,
        batch: usize,
        device: &Device,
    ) -> Result<Self> {
        if n == 0 || batch == 0 {
            return Err(Error::invalid(
                "bench epoch",
                format!("n {n}, batch {batch}"),
                "at least 1",
            ));
        }
        let (x, fx) = synthetic_pairs(d, n);
        let trainer = BurnTrainer::new(device, d, (&x, &fx), (&x[..d], &fx[..d]))?;
        trainer.device().seed(1);
        Ok(Self {
            net: Network::new(d, hidden, trainer.device())?,
            trainer,
            order: (0..n as i64).collect(),
            batch,
        })
    }

    /// One epoch (Eq. 15, lr 1e-4), waiting for its result; returns its mean loss.
    pub fn run(&mut self) -> Result<f64> {
        let (net, loss, _) =
            self.trainer
                .epoch(&self.net, &self.order, self.batch, 1e-4, Loss::Eq15, false)?;
        if !loss.is_finite() {
            return Err(Error::NonFinite {
                context: format!("bench epoch loss {loss}"),
            });
        }
        self.net = net;
        Ok(loss)
    }
}

/// One evaluation of `J` and `∇J` (state objective, exact QR solve) for a freshly
/// initialised encoder of `hidden` (seed 1) on `n` synthetic pairs of dimension `d`:
/// what `bkde bench` (`varpro_eval_*`) and criterion time, one step of variable
/// projection when the line search takes its first trial.
pub struct BenchEval {
    host: HostEncoder,
    x: Vec<f64>,
    fx: Vec<f64>,
}

impl BenchEval {
    /// The set-up of a shape of [`table_shapes`].
    pub fn new(d: usize, hidden: &[usize], n: usize) -> Result<Self> {
        let device = Device::flex();
        device.seed(1);
        let host = Network::new(d, hidden, &device)?.to_host()?;
        let x: Vec<f64> = (0..n * d).map(|i| (i as f64 * 0.618_034).sin()).collect();
        let fx = x.iter().map(|v| 0.99 * v).collect();
        Ok(Self { host, x, fx })
    }

    /// One evaluation with its gradient.
    pub fn run(&self) -> Result<()> {
        let problem = EncoderProblem {
            template: &self.host,
            x: &self.x,
            fx: &self.fx,
            val_x: &self.x[..self.host.state_dim()],
            val_fx: &self.fx[..self.host.state_dim()],
            p: 0,
            u: &[],
            val_u: &[],
            class: ModelClass::Linear,
            objective: Objective::State,
            options: KdeOptions::default(),
            round_f32: true,
        };
        problem.eval(&self.host.params()).map(|_| ())
    }
}

/// One MPC step at a synthetic model of `m` observables and `p` inputs over horizon `h`
/// (the QP's set-up and solve, the free response included): what `bkde bench`
/// (`mpc_step_*`) and criterion time. `A = 0.98 I + noise / √m`, `B` and `z_0` seeded.
pub struct BenchMpc {
    mpc: Mpc,
    z0: Vec<f64>,
    target: Vec<f64>,
    u_ref: Vec<f64>,
    lift: Features,
}

/// A lifting `z = [x, tanh(W x + c)]` of `d` states to `m` observables (`W`, `c` seeded):
/// what the re-encoded prediction lifts with in the bench.
struct Features {
    d: usize,
    w: DMatrix<f64>,
    c: Vec<f64>,
}

impl crate::observables::Observables for Features {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn dim(&self) -> usize {
        self.d + self.c.len()
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z[..self.d].copy_from_slice(x);
        for (i, (zi, ci)) in z[self.d..].iter_mut().zip(&self.c).enumerate() {
            let s: f64 = (0..self.d).map(|j| self.w[(i, j)] * x[j]).sum();
            *zi = (s + ci).tanh();
        }
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "bench features", "dim": self.dim() })
    }
}

impl BenchMpc {
    pub fn new(m: usize, d: usize, p: usize, h: usize) -> Result<Self> {
        Self::of_class(m, d, p, h, ModelClass::Linear, Prediction::Lifted)
    }

    /// The same for a model of `class` and a prediction: its `B_{q,i}` seeded at a tenth
    /// of `A`'s noise, so the SQP (at most three QPs, from a cold start) has work to do;
    /// the state is lifted by random features ([`Features`]).
    pub fn of_class(
        m: usize,
        d: usize,
        p: usize,
        h: usize,
        class: ModelClass,
        prediction: Prediction,
    ) -> Result<Self> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut noise = |scale: f64| scale * (rng.random::<f64>() - 0.5);
        let a = DMatrix::from_fn(m, m, |i, j| {
            (if i == j { 0.98 } else { 0.0 }) + noise(0.1 / (m as f64).sqrt())
        });
        let cols = class.regressors(m, p);
        // The input columns `u` (and `u²`) come last: `k p` of the `k p (m + 1)`.
        let tail = match class {
            ModelClass::Linear => 0,
            _ => cols - cols / (m + 1),
        };
        let b = DMatrix::from_fn(m, cols, |_, j| {
            if j >= tail {
                noise(0.2)
            } else {
                noise(0.01 / (m as f64).sqrt())
            }
        });
        let lift = Features {
            d,
            w: DMatrix::from_fn(m - d, d, |_, _| noise(4.0)),
            c: (d..m).map(|_| noise(2.0)).collect(),
        };
        let x0: Vec<f64> = (0..d).map(|_| noise(1.0)).collect();
        let mut z0 = vec![0.0; m];
        crate::observables::Observables::lift(&lift, &x0, &mut z0);
        let mpc = Mpc::new(
            InputModel::of_class(a, b, d, class)?,
            MpcSettings {
                horizon: h,
                q: vec![1.0; d],
                r: vec![1e-2; p],
                bounds: vec![Interval::new(-1.0, 1.0); p],
                disturbance: Disturbance::Lifted,
                sqp: SqpSettings {
                    prediction,
                    ..SqpSettings::default()
                },
            },
        )?;
        Ok(Self {
            mpc,
            z0,
            target: vec![0.5; d],
            u_ref: vec![0.0; p],
            lift,
        })
    }

    /// One solve.
    pub fn run(&self) -> Result<()> {
        self.mpc
            .solve(
                &self.z0,
                &self.target,
                &self.u_ref,
                None,
                None,
                Some(&self.lift),
            )
            .map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bench epoch trains (its loss falls epoch after epoch on flex) and refuses an
    /// empty shape.
    #[test]
    fn bench_burn_epoch_trains_and_refuses_empty_shapes() {
        let device = Device::flex();
        let mut epoch = BenchBurnEpoch::new(2, &[8, 8], 256, 32, &device).unwrap();
        let losses: Vec<f64> = (0..5).map(|_| epoch.run().unwrap()).collect();
        assert!(losses.windows(2).all(|w| w[1] < w[0]), "{losses:?}");
        assert!(BenchBurnEpoch::new(2, &[8], 256, 0, &device).is_err());
        assert!(BenchBurnEpoch::new(2, &[8], 0, 32, &device).is_err());
    }

    /// The table shapes are the paper's.
    #[test]
    fn table_shapes_are_the_papers() {
        let [t1, t2] = table_shapes();
        assert_eq!(
            (t1.d, t1.hidden, t1.n, t1.batch),
            (2, &[100, 100, 100][..], 51_558, 1024)
        );
        assert_eq!(
            (t2.d, t2.hidden, t2.n, t2.batch),
            (6, &[100, 100, 100, 500][..], 36_074, 4096)
        );
    }
}

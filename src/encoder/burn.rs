//! The burn trainer: Eq. 15 (or the state rows) by burn's autodiff and Adam on the run's
//! device, wgpu on a GPU (flex on the CPU when asked for: `trainer = "burn"`).

use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;

use super::adam::burn_adam;
use super::model::EpochTrainer;
use super::model::{read_f32, Network};
use super::options::Loss;
use crate::error::{Error, Result};

/// Training pairs (autodiff device) and validation pairs (plain device) as f32 tensors.
struct Tensors {
    x: Tensor<2>,
    fx: Tensor<2>,
    n: usize,
    val_x: Tensor<2>,
    val_fx: Tensor<2>,
}

/// burn's autodiff training on one device.
pub struct BurnTrainer {
    device: Device,
    tensors: Tensors,
    optim: ModuleOptimizer,
}

impl BurnTrainer {
    /// The pairs `(x, fx)` and the validation pairs `(val_x, val_fx)` (row-major, `d` per
    /// state, rounded to f32) on `device`. Training runs on its autodiff decoration,
    /// validation on the plain one.
    pub fn new(
        device: &Device,
        d: usize,
        (x, fx): (&[f64], &[f64]),
        (val_x, val_fx): (&[f64], &[f64]),
    ) -> Result<Self> {
        let n = x.len() / d.max(1);
        if n == 0 || d == 0 || x.len() != fx.len() {
            return Err(Error::EmptySampleSet("no training pairs".into()));
        }
        let plain = device.clone().without_autodiff();
        let device = device.clone().autodiff();
        let to_tensor = |v: &[f64], dev: &Device| {
            let f: Vec<f32> = v.iter().map(|&a| a as f32).collect();
            Tensor::<2>::from_data(TensorData::new(f, [v.len() / d, d]), dev)
        };
        Ok(Self {
            tensors: Tensors {
                x: to_tensor(x, &device),
                fx: to_tensor(fx, &device),
                n,
                val_x: to_tensor(val_x, &plain),
                val_fx: to_tensor(val_fx, &plain),
            },
            device,
            optim: burn_adam().init(),
        })
    }

    /// The autodiff device the network trains on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

impl EpochTrainer for BurnTrainer {
    fn rows(&self) -> usize {
        self.tensors.n
    }

    fn epoch(
        &mut self,
        net: &Network,
        order: &[i64],
        batch: usize,
        lr: f64,
        loss: Loss,
        _koopman_frozen: bool,
    ) -> Result<(Network, f64, f64)> {
        train_epoch(
            net.clone(),
            &mut self.optim,
            lr,
            loss,
            &self.tensors,
            batch,
            order,
            &self.device,
        )
    }

    fn validation_errors(&self, net: &Network) -> Result<(f64, f64)> {
        let net = net.valid();
        let x = self.tensors.val_x.clone();
        let fx = self.tensors.val_fx.clone();
        let [rows, _] = x.dims();
        let d = net.state_dim();
        let sq = (net.advance(net.lift(x)) - net.lift(fx)).square();
        let loss = read_f32(sq.clone().mean())?[0] as f64;
        let state = read_f32(sq.slice([0..rows, 0..d]).mean())?[0] as f64;
        Ok((loss, state))
    }

    fn reload(&mut self, _net: &Network, _koopman_trained: bool) -> Result<()> {
        // The optimiser's state follows the network's parameters by their ids.
        Ok(())
    }

    fn reset_optimizer(&mut self) {
        self.optim = burn_adam().init();
    }
}

/// One training epoch over shuffled mini-batches. Returns the updated network and the
/// epoch means of the loss and of the state-row MSE (a non-finite mean is the caller's
/// to handle).
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    mut net: Network,
    optim: &mut ModuleOptimizer,
    lr: f64,
    objective: Loss,
    data: &Tensors,
    batch: usize,
    order: &[i64],
    device: &Device,
) -> Result<(Network, f64, f64)> {
    let d = net.state_dim();
    let n = data.n;
    let perm = Tensor::<1, Int>::from_data(TensorData::new(order.to_vec(), [n]), device);
    let mut loss_sum: Option<Tensor<1>> = None;
    let mut state_sum: Option<Tensor<1>> = None;
    let mut start = 0;
    while start < n {
        let end = (start + batch).min(n);
        let rows = end - start;
        let idx = perm.clone().slice(start..end);
        let xb = data.x.clone().select(0, idx.clone());
        let fxb = data.fx.clone().select(0, idx);
        let z = net.lift(xb);
        let zn = net.lift(fxb);
        let diff = net.advance(z) - zn;
        let sq = diff.square();
        let loss = sq.clone().mean();
        let state = sq.slice([0..rows, 0..d]).mean();
        let weighted = loss.clone().detach() * (rows as f64);
        let weighted_state = state.clone().detach() * (rows as f64);
        let objective = match objective {
            Loss::Eq15 => loss,
            Loss::State => state,
        };
        loss_sum = Some(match loss_sum {
            Some(s) => s + weighted,
            None => weighted,
        });
        state_sum = Some(match state_sum {
            Some(s) => s + weighted_state,
            None => weighted_state,
        });
        let grads = GradientsParams::from_grads(objective.backward(), &net);
        net = optim.step(lr, net, grads);
        start = end;
    }
    let read = |t: Option<Tensor<1>>| -> Result<f64> {
        let t = t.ok_or_else(|| Error::EmptySampleSet("an epoch over no samples".into()))?;
        Ok(read_f32(t)?[0] as f64 / n as f64)
    };
    Ok((net, read(loss_sum)?, read(state_sum)?))
}

/// Where a run trains: the burn device, its name for the reports, and whether it is a GPU.
#[derive(Debug, Clone)]
pub struct TrainDevice {
    pub device: Device,
    pub name: String,
    pub gpu: bool,
}

impl TrainDevice {
    /// burn's flex backend on the CPU.
    pub fn cpu() -> Self {
        Self {
            device: Device::flex(),
            name: format!("burn flex, f32 ({} threads)", rayon::current_num_threads()),
            gpu: false,
        }
    }
}

/// The burn device of a run: wgpu on the GPU context's own device when there is one,
/// else flex on the CPU.
pub fn burn_device(gpu: Option<&crate::backend::gpu::GpuContext>) -> Result<TrainDevice> {
    match gpu {
        Some(ctx) => {
            let (instance, adapter, device, queue, backend) = ctx.setup_parts();
            let dev = Device::wgpu_options()
                .setup(burn::backend::wgpu::WgpuSetup {
                    instance,
                    adapter,
                    device,
                    queue,
                    backend,
                })
                .init()
                .map_err(|e| Error::Gpu(format!("burn could not use the adapter: {e:?}")))?;
            Ok(TrainDevice {
                device: dev,
                name: format!("burn wgpu, f32 ({})", ctx.summary()),
                gpu: true,
            })
        }
        None => Ok(TrainDevice::cpu()),
    }
}

//! burn's wgpu backend on the GPU context's own device: one smoke test (on lavapipe the
//! first training step costs minutes of shader JIT, so everything else trains on flex).

mod common;

use bkde::backend::gpu::Gpu;
use bkde::config::Preset;
use bkde::encoder::model::{read_f32, Network};
use bkde::Observables;
use burn::prelude::*;

/// f32 forward pass against the f64 host copy (see tests/bkde.rs).
const F32_FORWARD_TOL: f64 = 2e-5;

#[test]
fn burn_trains_on_the_shared_wgpu_device_and_matches_the_host_copy() {
    let Some(ctx) = common::gpu() else { return };
    let train = bkde::encoder::burn_device(Some(ctx.as_ref())).unwrap();
    assert!(train.name.contains("wgpu") && train.gpu, "{}", train.name);
    let device = train.device.clone();

    // The wgpu forward pass against the f64 host copy of the same weights.
    device.seed(3);
    let net = Network::new(2, &[16, 16], &device).unwrap();
    let host = net.to_host().unwrap();
    let xs: Vec<f64> = (0..32)
        .flat_map(|k| [(k as f64 * 0.7).sin() * 3.0, (k as f64 * 0.3).cos() * 5.0])
        .collect();
    let xt = Tensor::<2>::from_data(
        TensorData::new(xs.iter().map(|&v| v as f32).collect::<Vec<f32>>(), [32, 2]),
        &device,
    );
    let z = read_f32(net.lift(xt)).unwrap();
    let mut zh = vec![0.0; 32 * host.dim()];
    host.lift_batch(&xs, &mut zh).unwrap();
    let scale = zh.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (a, b) in z.iter().zip(&zh) {
        assert!(
            (*a as f64 - b).abs() <= F32_FORWARD_TOL * scale,
            "{a} vs {b}"
        );
    }

    // A whole (tiny) run: training on wgpu, Gram reductions on the GPU kernels.
    let mut cfg = Preset::PendulumQuick.config();
    cfg.raw_samples = Some(2000);
    cfg.hidden = vec![16, 16];
    cfg.batch_size = 0;
    cfg.pretrain.epochs = 2;
    cfg.bkde.epochs = 1;
    cfg.edmd.rbf = 0;
    cfg.validation.count = 4;
    cfg.validation.steps = 5;
    cfg.validation.horizon = Some(5);
    cfg.varpro.steps = 2;
    cfg.check().unwrap();
    let compute = Gpu::new(ctx.clone());
    let env = bkde::experiment::Env::new(&compute).with_train(train.clone());
    let run = bkde::experiment::bkde::run(&cfg.clone().into(), &env).unwrap();
    assert!(run.failure.is_none(), "{:?}", run.failure);
    // Two pretraining epochs, one B-KDE epoch, and the variable-projection steps (on the
    // host in f64 whatever the device) that ran before any early stop.
    let varpro = run.varpro.as_ref().expect("variable projection ran");
    assert_eq!(run.history.len(), 3 + varpro.steps);
    assert!(run
        .history
        .iter()
        .all(|h| h.loss.is_finite() && h.val_loss.is_finite()));
    let swap = run.swap.unwrap();
    assert!(swap.loss_after <= swap.loss_before, "{swap:?}");
    assert!(swap.state_mse_after < swap.state_mse_before, "{swap:?}");
}

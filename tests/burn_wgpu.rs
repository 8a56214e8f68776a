//! burn's wgpu backend on the GPU context's own device: one smoke test (on lavapipe the
//! first training step costs minutes of shader JIT, so everything else trains on flex).

mod common;

use bkde::encoder::config::RunConfig;
use bkde::encoder::network::{read_f32, Network};
use bkde::gpu::Gpu;
use bkde::progress::Silent;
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
    let sets: Vec<String> = [
        "raw_samples=2000",
        "hidden=[16, 16]",
        "batch_size=0",
        "pretrain.epochs=2",
        "bkde.epochs=1",
        "edmd.rbf=0",
        "validation.count=4",
        "validation.steps=5",
        "validation.horizon=5",
        "varpro.steps=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let cfg = RunConfig::resolve("pendulum-quick", None, &sets).unwrap();
    let compute = Gpu::new(ctx.clone());
    let run = bkde::encoder::run(&cfg, &compute, &train, None, &Silent).unwrap();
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

//! B-KDE end to end on the CPU (burn's flex backend): the network's host copy, the KDE
//! swap, recomputes, guards, and save -> load -> predict.

mod common;

use bkde::config::{Loss, Preset, RunConfig, TrainerKind};
use bkde::encoder::model::Network;
use bkde::encoder::trainer::one_step_errors;
use bkde::experiment::bkde::BkdeRun;
use bkde::experiment::Env;
use bkde::experiment::{Failure, MethodKind};
use bkde::fit::eval::{predict, Model, Rollout};
use bkde::report::model;
use bkde::util::choice::Choice;
use bkde::util::progress::Silent;
use bkde::{Cpu, Observables};
use burn::prelude::*;
use nalgebra::DMatrix;

/// f32 forward pass against the f64 host copy: both see the same f32 weights, so they
/// differ by the f32 rounding of ~4 layers of O(1) values (a few 1e-7, relative).
const F32_FORWARD_TOL: f64 = 2e-5;

/// A small, fast configuration: ~5,000 pendulum samples, a 2x32 encoder.
fn tiny() -> RunConfig {
    let mut c = Preset::PendulumQuick.config();
    c.raw_samples = Some(8000);
    c.hidden = vec![32, 32];
    c.batch_size = 256;
    c.pretrain.epochs = 8;
    c.pretrain.lr = 2e-3;
    c.bkde.epochs = 3;
    c.bkde.lr = 1e-5;
    c.edmd.rbf = 30;
    c.validation.count = 12;
    c.validation.steps = 40;
    c.validation.horizon = Some(40);
    c.varpro.steps = 0;
    c
}

fn train(cfg: &RunConfig) -> BkdeRun {
    cfg.check().unwrap();
    bkde::experiment::bkde::run(&cfg.clone().into(), &Env::cpu()).unwrap()
}

#[test]
fn host_copy_lifts_and_advances_like_the_burn_network() {
    let device = Device::flex();
    device.seed(7);
    let net = Network::new(2, &[16, 24, 8], &device).unwrap();
    let host = net.to_host().unwrap();
    assert_eq!((host.state_dim(), host.dim()), (2, 10));
    let xs: Vec<f64> = (0..64)
        .flat_map(|k| [(k as f64 * 0.37).sin() * 3.0, (k as f64 * 0.11).cos() * 5.0])
        .collect();
    let xt = Tensor::<2>::from_data(
        TensorData::new(xs.iter().map(|&v| v as f32).collect::<Vec<f32>>(), [64, 2]),
        &device,
    );
    let z_burn = bkde::encoder::model::read_f32(net.lift(xt.clone())).unwrap();
    let mut z_host = vec![0.0; 64 * 10];
    host.lift_batch(&xs, &mut z_host).unwrap();
    let scale = z_host.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (a, b) in z_burn.iter().zip(&z_host) {
        assert!(
            (*a as f64 - b).abs() <= F32_FORWARD_TOL * scale,
            "lift: burn {a} vs host {b}"
        );
    }
    // A: burn stores weight = A^T; the host copy must be A itself.
    let a_next = bkde::encoder::model::read_f32(net.advance(net.lift(xt))).unwrap();
    let zt = DMatrix::from_column_slice(10, 64, &z_host);
    let pred = &host.a * zt;
    for k in 0..64 {
        for i in 0..10 {
            let (a, b) = (a_next[k * 10 + i] as f64, pred[(i, k)]);
            assert!((a - b).abs() <= F32_FORWARD_TOL * scale, "A z: {a} vs {b}");
        }
    }
    // Loading an f64 A into the layer and reading it back gives A rounded to f32.
    let a = DMatrix::from_fn(10, 10, |i, j| (i as f64 + 1.0) / (j as f64 + 3.0));
    let back = net.with_frozen_koopman(&a).unwrap().to_host().unwrap().a;
    for (x, y) in a.iter().zip(back.iter()) {
        assert_eq!(*x as f32 as f64, *y);
    }
}

/// The acceptance check, on the shipped `pendulum-quick` preset itself.
///
/// KDE's `A = Q R^+` is the least-squares minimiser of Eq. 15 over `A` on the very
/// samples the loss averages, so the swap can only lower the training loss; on the state
/// rows it lowers the MSE by orders of magnitude because gradient descent had not
/// converged `A` (paper Fig. 3; reference run: 2.0e-5 -> 2.3e-9, x8700). Here, with the
/// quick preset's 40 epochs, we see x1920 (README); we require x100.
#[test]
fn the_kde_swap_lowers_the_state_mse_by_a_large_factor_on_pendulum_quick() {
    let cfg = Preset::PendulumQuick.config();
    let run = train(&cfg);
    assert!(run.failure.is_none(), "{:?}", run.failure);
    let swap = run.swap.as_ref().expect("the swap ran");
    let factor = swap.state_mse_before / swap.state_mse_after;
    eprintln!(
        "pendulum-quick swap: state MSE {:.3e} -> {:.3e} (x{factor:.0}), loss {:.3e} -> {:.3e}",
        swap.state_mse_before, swap.state_mse_after, swap.loss_before, swap.loss_after
    );
    assert!(
        factor > 100.0,
        "swap only lowered the state MSE x{factor:.1}"
    );
    assert!(
        swap.loss_after <= swap.loss_before,
        "KDE is the least-squares A of Eq. 15"
    );
    assert_eq!(run.n_samples, 12_890);
    let varpro = run
        .varpro
        .as_ref()
        .expect("the quick preset bootstraps by variable projection");
    assert_eq!(run.history.len(), cfg.pretrain.epochs + varpro.steps);
    // KDE beats pretraining on validation too, re-encoded, at step 10.
    let mae10 = |kind| {
        let m = run.method(kind).unwrap();
        m.stats(Rollout::Reencode).mean[10].iter().sum::<f64>()
    };
    assert!(mae10(MethodKind::Kde) < mae10(MethodKind::Pretrain) / 5.0);
    // Variable-projection B-KDE (30 full-batch L-BFGS steps with the exact solve inside)
    // improves on the one-shot KDE of the same pretrained encoder: we see x98 on the
    // training state MSE and x13-15 on the validation MAE at step 101 (README); we
    // require x20 and x4 on each variable.
    let (kde, bkde) = (
        run.method(MethodKind::Kde).unwrap(),
        run.method(MethodKind::Bkde).unwrap(),
    );
    assert!(
        bkde.train_state_mse < kde.train_state_mse / 20.0,
        "B-KDE {:.3e} vs KDE {:.3e}",
        bkde.train_state_mse,
        kde.train_state_mse
    );
    let at101 = |m: &bkde::experiment::Method| m.stats(Rollout::Reencode).mean[101].clone();
    for (b, k) in at101(bkde).iter().zip(at101(kde)) {
        assert!(
            *b < k / 4.0,
            "MAE at step 101: B-KDE {b:.3e} vs KDE {k:.3e}"
        );
    }
    // The kept pair is the step of lowest validation error (the early stopping's
    // choice), and its epoch is that step's.
    let steps: Vec<&bkde::encoder::trainer::EpochRecord> = run
        .history
        .iter()
        .filter(|h| h.phase == bkde::encoder::trainer::Phase::Varpro)
        .collect();
    let best = steps
        .iter()
        .min_by(|a, b| a.val_state_mse.total_cmp(&b.val_state_mse))
        .unwrap();
    assert!(best.val_state_mse < varpro.start_validation);
    assert_eq!(run.bkde_epoch, Some(best.epoch));
    assert_eq!(best.epoch, cfg.pretrain.epochs + varpro.best_step);
    assert!((best.val_state_mse - varpro.best_validation).abs() <= 1e-12 * best.val_state_mse);
    // The evaluation runs to the 1,000-step horizon; the stable variants (Schur
    // projection) have rho <= 1 for the learned observables.
    assert_eq!(run.validation.n_states(), 1001);
    for kind in [MethodKind::Kde, MethodKind::Bkde] {
        let st = run
            .method(kind)
            .unwrap()
            .stable
            .as_ref()
            .expect("stabilised");
        assert!(
            st.report.rho_after <= 1.0 + 1e-9,
            "{kind:?}: {}",
            st.report.rho_after
        );
        assert!(st.report.after.loss >= st.report.before.loss);
    }
}

#[test]
fn recomputes_follow_the_schedule_and_saved_models_predict_identically() {
    let mut cfg = tiny();
    cfg.rekde.at = vec![1];
    cfg.rekde.every = 0;
    cfg.rekde.keep_best = false;
    let run = train(&cfg);
    assert!(run.failure.is_none(), "{:?}", run.failure);
    // After epoch 1 (scheduled) and at the end (always).
    let pre = cfg.pretrain.epochs;
    let epochs: Vec<usize> = run.rekdes.iter().map(|e| e.epoch).collect();
    assert_eq!(epochs, vec![pre + 1, pre + 3]);
    assert_eq!(
        run.bkde_epoch,
        Some(pre + 3),
        "without keep_best the last recompute is kept"
    );
    let names: Vec<&str> = run.methods.iter().map(|m| m.kind.key()).collect();
    assert_eq!(names, ["pretrain", "kde", "bkde", "edmd"]);
    // Each recompute's A is the least-squares one for its encoder.
    for e in &run.rekdes {
        assert!(e.loss_after <= e.loss_before * (1.0 + 1e-9), "{e:?}");
    }
    // The kept model's f64 training error is the reported one.
    let (_, mse) = one_step_errors(&run.model, &run.model.a, &run.samples, &flow(&run)).unwrap();
    let bkde = run.method(MethodKind::Bkde).unwrap();
    // The factor's training error is exact up to rounding: a direct f64 sum over the
    // lifted rows agrees (both lose ~|A| ε relative to |z'| in the cancellation A z - z',
    // here ~1e-13 against errors ~1e-4: 1e-6 relative is ample).
    assert!(
        (mse - bkde.train_state_mse).abs() <= 1e-6 * mse,
        "{mse:e} vs {:e}",
        bkde.train_state_mse
    );

    let dir = tempfile::tempdir().unwrap();
    let staged = bkde::report::OutputDir::create(&dir.path().join("run"), "run").unwrap();
    let out = bkde::report::bkde::write_run(&run, staged).unwrap().path;
    let loaded = model::load(&out).unwrap();
    assert_eq!(loaded.info.failure, None);
    assert_eq!(loaded.info.method, "bkde");
    assert_eq!(loaded.encoder(), Some(&run.model));
    assert_eq!(loaded.a, run.model.a);
    let x0 = run.validation.initial_states();
    for &rollout in Rollout::ALL {
        let before = predict(
            Model::autonomous(&run.model.a),
            &run.model,
            &x0,
            40,
            rollout,
        )
        .unwrap();
        let after = predict(
            Model::autonomous(&loaded.a),
            &loaded.observables,
            &x0,
            40,
            rollout,
        )
        .unwrap();
        assert_eq!(before.as_slice(), after.as_slice(), "{rollout:?}");
    }
    // And the re-encoded one is what the run evaluated.
    let again = predict(
        Model::autonomous(&loaded.a),
        &loaded.observables,
        &x0,
        40,
        Rollout::Reencode,
    )
    .unwrap();
    assert_eq!(again.as_slice(), bkde.prediction.as_slice());
    for f in [
        "metrics.json",
        "config.toml",
        "history.csv",
        "A_kde.npy",
        "A_bkde.npy",
        "mae_bkde_reencode.csv",
        "figures/fig1_samples_histogram.png",
        "figures/fig3_state_mse.png",
        "figures/fig4_trajectories.png",
        "figures/fig5_phase_planes.png",
        "figures/fig6_mae.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
}

/// The true flow map of the run's samples (recomputed: the run does not keep it).
fn flow(run: &BkdeRun) -> Vec<f64> {
    use bkde::Compute;
    let sys = run
        .config
        .system
        .build(run.config.system_options())
        .unwrap();
    let integ = bkde::Integrator::for_system(sys.as_ref());
    Cpu.flow_map(sys.as_ref(), &integ, &run.samples).unwrap()
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_last_good_network() {
    // Adam moves every weight by ~lr per step whatever the gradient: 1e30 overflows f32.
    // A non-default plant too: the saved model must say which one it was made on.
    let mut cfg = tiny();
    cfg.pretrain.lr = 1e30;
    cfg.pretrain.lr_decay = 1.0;
    cfg.dt = Some(0.05);
    cfg.damping = Some(0.2);
    let run = train(&cfg);
    let failure = run.failure.as_ref().expect("the guard stopped the run");
    assert!(
        matches!(failure, Failure::NonFiniteLoss { epoch: 1, .. }),
        "{failure:?}"
    );
    assert!(failure.to_string().contains("non-finite loss"), "{failure}");
    assert!(run.swap.is_none());
    // The network kept is the one before the bad epoch: finite, and so is what it predicts.
    assert!(run.model.a.iter().all(|v| v.is_finite()));
    let pre = &run.methods[0];
    assert_eq!(pre.kind, MethodKind::Pretrain);
    assert!(pre.prediction.as_slice().iter().all(|v| v.is_finite()));
    // The run directory is still written, marked as failed.
    let dir = tempfile::tempdir().unwrap();
    let staged = bkde::report::OutputDir::create(&dir.path().join("run"), "run").unwrap();
    let out = bkde::report::bkde::write_run(&run, staged).unwrap().path;
    let marker = bkde::report::RunMarker::read(&out).unwrap().unwrap();
    assert_eq!(marker.status, bkde::report::RunStatus::Failed);
    let loaded = model::load(&out).unwrap();
    let opts = loaded.info.system_options().unwrap();
    assert_eq!((opts.dt, opts.damping), (Some(0.05), Some(0.2)), "{opts:?}");
    assert!(loaded.info.failure.unwrap().contains("non-finite"));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["status"], "failed");
    assert!(m["failure"].as_str().unwrap().contains("non-finite"));
}

#[test]
fn a_diverging_koopman_matrix_stops_the_run() {
    // The damped pendulum's A has spectral radius ~1: a guard at 0.5 must trip at the swap.
    let mut cfg = tiny();
    cfg.guards.max_spectral_radius = 0.5;
    let run = train(&cfg);
    let failure = run.failure.as_ref().expect("the guard stopped the run");
    assert!(
        matches!(failure, Failure::SwapDiverging { limit, .. } if *limit == 0.5),
        "{failure:?}"
    );
    assert!(failure.to_string().contains("diverging"), "{failure}");
    assert!(
        run.swap.is_some(),
        "the swap was measured before it was refused"
    );
    assert!(run.rekdes.is_empty());
}

/// Relative difference, guarded at zero.
fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

/// The CPU's native trainer and burn's autodiff from the same initial weights follow the
/// same trajectory: every epoch's training and validation losses, through the swap, the
/// freeze and the B-KDE phase with its fresh optimiser and the state loss. Both compute
/// in f32 with sums in another order, so they drift apart by rounding only.
#[test]
fn the_native_trainer_follows_burns_loss_trajectory() {
    let with = |trainer| {
        let mut c = tiny();
        c.pretrain.epochs = 5;
        c.bkde.epochs = 3;
        c.bkde.loss = Loss::State;
        c.bkde.lr = 1e-4;
        c.trainer = trainer;
        c
    };
    let burn = train(&with(TrainerKind::Burn));
    let native = train(&with(TrainerKind::Native));
    assert!(
        native.train_device.contains("native"),
        "{}",
        native.train_device
    );
    assert!(burn.train_device.contains("flex"), "{}", burn.train_device);
    assert_eq!(burn.history.len(), 8);
    for (b, n) in burn.history.iter().zip(&native.history) {
        for (what, x, y) in [
            ("loss", b.loss, n.loss),
            ("train state MSE", b.train_state_mse, n.train_state_mse),
            ("val loss", b.val_loss, n.val_loss),
            ("val state MSE", b.val_state_mse, n.val_state_mse),
        ] {
            // Pretraining: the bound (measured <= 8e-7). After the swap the
            // one-step residuals are ~1e-3 of the lifted values, so the f32 rounding of
            // `A z` (1e-7 of O(1) values) is ~1e-4 of them and grows with each epoch
            // (measured <= 4e-4 at epoch 8).
            let tol = if b.epoch <= 5 { 1e-4 } else { 2e-3 };
            assert!(
                rel(x, y) <= tol,
                "epoch {} {what}: burn {x:e}, native {y:e}",
                b.epoch
            );
        }
    }
    let (sb, sn) = (burn.swap.as_ref().unwrap(), native.swap.as_ref().unwrap());
    assert!(rel(sb.state_mse_after, sn.state_mse_after) <= 1e-3);
}

/// Same seed → the same loss curve bit for bit, whatever the number of threads (a batch
/// is cut into chunks of fixed size whose gradients are added in order).
#[test]
fn the_native_trainer_is_deterministic_across_thread_counts() {
    let mut cfg = tiny();
    cfg.pretrain.epochs = 3;
    cfg.bkde.epochs = 1;
    cfg.trainer = TrainerKind::Native;
    let a = train(&cfg);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = one.install(|| train(&cfg));
    let curve = |r: &BkdeRun| -> Vec<(f64, f64, f64)> {
        r.history
            .iter()
            .map(|h| (h.loss, h.val_loss, h.train_state_mse))
            .collect()
    };
    assert_eq!(curve(&a), curve(&b));
    assert_eq!(a.model, b.model);
}

/// The run's phases are methods a program (or a test) calls one at a time: the data, the
/// pretraining, the swap, the evaluation, without B-KDE; the result is the one `run` would
/// give for the same configuration without B-KDE.
#[test]
fn the_phases_run_one_at_a_time_as_the_whole_run_does() {
    use bkde::experiment::bkde::{Bkde, BkdeData};
    use std::ops::ControlFlow;
    let mut cfg = tiny();
    cfg.bkde.epochs = 0;
    cfg.rekde.every = 0;
    cfg.edmd.rbf = 0;
    cfg.check().unwrap();
    let (job, env) = (cfg.clone().into(), Env::cpu());
    let data = BkdeData::prepare(&job, &env).unwrap();
    assert_eq!(data.validation.n_traj(), cfg.validation.count);
    let mut run = Bkde::new(&job, &data, &env).unwrap();
    assert_eq!(run.pretrain(&Silent).unwrap(), ControlFlow::Continue(()));
    assert_eq!(run.swap(&Silent).unwrap(), ControlFlow::Continue(()));
    run.evaluate(&Silent).unwrap();
    let phases = run.finish().unwrap();
    let kinds: Vec<MethodKind> = phases.methods.iter().map(|m| m.kind).collect();
    assert_eq!(kinds, [MethodKind::Pretrain, MethodKind::Kde]);
    let swap = phases.swap.as_ref().unwrap();
    assert!(swap.state_mse_after < swap.state_mse_before);
    // The whole run of the same configuration gives the same numbers bit for bit.
    let whole = train(&cfg);
    let curve = |r: &BkdeRun| -> Vec<(usize, f64, f64, f64, f64)> {
        r.history
            .iter()
            .map(|h| {
                (
                    h.epoch,
                    h.loss,
                    h.train_state_mse,
                    h.val_loss,
                    h.val_state_mse,
                )
            })
            .collect()
    };
    assert_eq!(curve(&whole), curve(&phases));
    let kde = |r: &BkdeRun| r.method(MethodKind::Kde).unwrap().a.clone();
    assert_eq!(kde(&whole), kde(&phases));
    // Phases out of order are an error, not a panic.
    let mut early = Bkde::new(&job, &data, &env).unwrap();
    assert!(early.swap(&Silent).is_err());
}

/// `replicates = 3` with a randomised sampler fits the KDE step again on three
/// randomisations (the pretrained encoder fixed): replicate 0 is the run's own swap (its
/// pairs, its one-step error), the others are other point sets; the unrandomised Halton
/// sequence is refused.
#[test]
fn replicates_of_the_kde_step_start_from_the_runs_own_swap() {
    let mut cfg = tiny();
    cfg.sampler = bkde::sampling::Sampler {
        kind: bkde::sampling::SamplerKind::Sobol,
        seed: 3,
        shift: false,
    };
    cfg.replicates = 3;
    cfg.bkde.epochs = 0;
    cfg.rekde.at = vec![];
    let run = train(&cfg);
    let swap = run.swap.as_ref().expect("the swap ran");
    let r = run
        .kde_replicates
        .as_ref()
        .expect("the KDE step's replicates");
    assert_eq!((r.count, r.rows.len(), r.sampler.seed), (3, 3, 3));
    assert_eq!(r.rows[0].n_samples, run.n_samples);
    let rel = (r.rows[0].one_step_state_mse - swap.state_mse_after).abs() / swap.state_mse_after;
    assert!(rel <= 1e-9, "replicate 0 is the swap: {rel:e}");
    assert!(
        r.rows[1].n_samples != r.rows[0].n_samples
            || r.rows[1].one_step_state_mse != r.rows[0].one_step_state_mse
    );
    assert!(r.a_deviation.mean > 0.0 && r.one_step_state_mse.se > 0.0);
    let mut plain = tiny();
    plain.replicates = 3;
    let err = plain.check().unwrap_err().to_string();
    assert!(err.contains("randomised sampler"), "{err}");
}

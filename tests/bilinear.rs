//! The bilinear model class `z' = A z + Σ_i u_i B_i z + B u`: exact recovery of a known
//! bilinear system by the same streamed QR, its rollout against the formula, and on the
//! pendulum the one-step floor of a constant `B` removed.

use bkde::control::{factor_of_class, InputPairs, ModelClass};
use bkde::eval::{predict, Inputs, Model, Rollout};
use bkde::kde::{solve, KdeOptions};
use bkde::{RbfDictionary, RbfWidth, StateObservables};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};

/// `x' = A x + u_0 B_0 x + u_1 B_1 x + B u`, `d = 3`, `p = 2`.
fn truth() -> (DMatrix<f64>, Vec<DMatrix<f64>>, DMatrix<f64>) {
    let a = DMatrix::from_row_slice(3, 3, &[0.9, 0.1, 0.0, -0.2, 0.8, 0.3, 0.05, 0.0, 0.7]);
    let b0 = DMatrix::from_row_slice(3, 3, &[0.1, 0.0, -0.3, 0.2, 0.05, 0.0, 0.0, 0.4, -0.1]);
    let b1 = DMatrix::from_row_slice(3, 3, &[0.0, 0.2, 0.0, -0.1, 0.0, 0.3, 0.25, 0.0, 0.0]);
    let b = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.5, -1.0, 0.0, 2.0]);
    (a, vec![b0, b1], b)
}

fn step(x: &[f64], u: &[f64]) -> Vec<f64> {
    let (a, bi, b) = truth();
    let xv = DVector::from_column_slice(x);
    let uv = DVector::from_column_slice(u);
    let mut y = &a * &xv + &b * &uv;
    for (i, bi) in bi.iter().enumerate() {
        y += bi * &xv * u[i];
    }
    y.as_slice().to_vec()
}

fn pairs(n: usize, seed: u64) -> InputPairs {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut x, mut u, mut fx) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let xi: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ui: Vec<f64> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        fx.extend(step(&xi, &ui));
        x.extend(xi);
        u.extend(ui);
    }
    InputPairs {
        d: 3,
        p: 2,
        x,
        u,
        fx,
        indices: Vec::new(),
        raw_count: 0,
    }
}

#[test]
fn a_known_bilinear_system_is_recovered_exactly() {
    let obs = StateObservables { dim: 3 };
    let data = pairs(2000, 7);
    let fit = solve(
        &factor_of_class(&obs, &data, ModelClass::Bilinear).unwrap(),
        KdeOptions::default(),
    )
    .unwrap();
    let (a, bi, b) = truth();
    assert_eq!(fit.b.shape(), (3, 2 * 3 + 2));
    // Exact data and exact solve: to the rounding of 2000-row least squares (1e-10 asked).
    let close = |x: &DMatrix<f64>, y: &DMatrix<f64>| (x - y).abs().max();
    assert!(close(&fit.a, &a) < 1e-12, "A off by {}", close(&fit.a, &a));
    for (i, bi) in bi.iter().enumerate() {
        let got = fit.b.columns(i * 3, 3).into_owned();
        assert!(close(&got, bi) < 1e-12, "B_{i} off by {}", close(&got, bi));
    }
    assert!(close(&fit.b.columns(6, 2).into_owned(), &b) < 1e-12);
    assert!(fit.diagnostics.train.state_mse < 1e-25);
    // The linear class cannot represent it: its floor is far above.
    let linear = solve(
        &factor_of_class(&obs, &data, ModelClass::Linear).unwrap(),
        KdeOptions::default(),
    )
    .unwrap();
    assert!(linear.diagnostics.train.state_mse > 1e-4);

    // The rollout is the bilinear recursion, step by step.
    let x0 = [0.3, -0.2, 0.5, -0.6, 0.1, 0.0];
    let u: Vec<f64> = (0..2 * 2 * 8).map(|k| ((k as f64) * 0.7).sin()).collect();
    let inputs = Inputs::PerTrajectory {
        values: &u,
        steps: 8,
    };
    for rollout in [Rollout::Linear, Rollout::Reencode] {
        let pred = predict(
            Model::bilinear(&fit.a, &fit.b, inputs),
            &obs,
            &x0,
            8,
            rollout,
        )
        .unwrap();
        for k in 0..2 {
            let mut x = x0[k * 3..(k + 1) * 3].to_vec();
            for t in 0..8 {
                x = step(&x, &u[(k * 8 + t) * 2..(k * 8 + t + 1) * 2]);
                let p = pred.state(k, t + 1);
                let err = x
                    .iter()
                    .zip(p)
                    .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    err < 1e-11,
                    "{rollout} trajectory {k} step {}: {err}",
                    t + 1
                );
            }
        }
    }
    // A B of the wrong shape for the class is a clear error.
    let e = predict(
        Model::bilinear(&fit.a, &linear.b, inputs),
        &obs,
        &x0,
        8,
        Rollout::Linear,
    )
    .unwrap_err();
    assert!(e.to_string().contains("[B_0"), "{e}");
}

#[test]
fn on_the_pendulum_the_bilinear_class_removes_the_constant_b_floor() {
    use bkde::system::{SystemKind, SystemOptions};
    let sys = SystemKind::Pendulum
        .build(SystemOptions::default())
        .unwrap();
    let integrator = bkde::Integrator::for_system(sys.as_ref());
    let data = bkde::control::pairs(
        &bkde::Cpu,
        sys.as_ref(),
        &integrator,
        bkde::sampling::SampleRequest::Raw(20_000),
        0,
        &mut Default::default(),
    )
    .unwrap();
    let rbf = RbfDictionary::halton(sys.as_ref(), 50, RbfWidth::default()).unwrap();
    let fit = |class| {
        solve(
            &factor_of_class(&rbf, &data, class).unwrap(),
            KdeOptions::default(),
        )
        .unwrap()
        .diagnostics
        .train
        .state_mse
    };
    let (linear, bilinear) = (fit(ModelClass::Linear), fit(ModelClass::Bilinear));
    // Measured (docs/results/control.md): 1.5e-5 against ~1e-9; at least x1000 here.
    assert!(linear > 1e-6, "linear {linear:e}");
    assert!(
        bilinear < linear * 1e-3,
        "bilinear {bilinear:e}, linear {linear:e}"
    );
}

fn bkde(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(args)
        .output()
        .expect("the bkde binary runs")
}

fn ok(args: &[&str]) {
    let o = bkde(args);
    assert!(
        o.status.success(),
        "bkde {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn fit_inputs_saves_a_bilinear_model_that_predict_reads_and_control_refuses() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    ok(&[
        "run",
        "--preset",
        "pendulum-quick",
        "--set",
        "raw_samples=4000",
        "--set",
        "hidden=[16,16]",
        "--set",
        "pretrain.epochs=3",
        "--set",
        "varpro.steps=2",
        "--set",
        "validation.count=8",
        "--set",
        "validation.steps=20",
        "--set",
        "validation.horizon=30",
        "--set",
        "edmd.rbf=20",
        "--output-dir",
        &p("run"),
    ]);
    ok(&[
        "fit-inputs",
        "--model",
        &p("run"),
        "--model-class",
        "bilinear",
        "--raw",
        "8000",
        "--edmd-centres",
        "20",
        "--n-val",
        "8",
        "--steps",
        "20",
        "--output-dir",
        &p("inputs"),
    ]);
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("inputs/model/model.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(info["inputs"]["class"], "bilinear");
    let (r, c, _) = bkde::report::read_npy(&dir.path().join("inputs/model/B.npy")).unwrap();
    assert_eq!((r, c), (18, 19), "[B_0 B]: m x (m + 1)");
    let loaded = bkde::report::model::load(&dir.path().join("inputs")).unwrap();
    std::fs::write(p("x0.csv"), "theta,theta_dot\n0.3,-0.2\n-1.0,0.5\n").unwrap();
    std::fs::write(p("u.csv"), "torque\n1.5\n-3.0\n4.0\n").unwrap();
    ok(&[
        "predict",
        "--model",
        &p("inputs"),
        "--input",
        &p("x0.csv"),
        "--steps",
        "3",
        "--input-sequence",
        &p("u.csv"),
        "--output",
        &p("pred.csv"),
    ]);
    // The CLI's rollout is the bilinear recursion of the saved matrices.
    let text = std::fs::read_to_string(p("pred.csv")).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
        .collect();
    let u = [1.5, -3.0, 4.0];
    let expected = predict(
        Model::bilinear(
            &loaded.encoder.a,
            loaded.b.as_ref().unwrap(),
            Inputs::Shared(&u),
        ),
        &loaded.encoder,
        &[0.3, -0.2, -1.0, 0.5],
        3,
        Rollout::Reencode,
    )
    .unwrap();
    for (i, row) in rows.iter().enumerate() {
        let (k, t) = (i / 4, i % 4);
        assert_eq!(
            row.as_slice(),
            expected.state(k, t),
            "trajectory {k} step {t}"
        );
    }
    let o = bkde(&[
        "control",
        "--model",
        &p("inputs"),
        "--x0",
        "0,0",
        "--target",
        "1,0",
        "--steps",
        "5",
        "--output",
        &p("loop.csv"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("bilinear model"));
    let o = bkde(&[
        "fit-inputs",
        "--model",
        &p("run"),
        "--model-class",
        "bilinear",
        "--solver",
        "gram",
        "--output-dir",
        &p("gram"),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("exact QR"));
}

#[test]
fn a_system_quadratic_in_its_input_is_recovered_exactly_by_the_quadratic_class() {
    // x' = A x + u B_0 x + u² C_0 x + b u + c u², d = 2, p = 1.
    let a = DMatrix::from_row_slice(2, 2, &[0.9, 0.2, -0.1, 0.8]);
    let b0 = DMatrix::from_row_slice(2, 2, &[0.1, 0.0, 0.3, -0.2]);
    let c0 = DMatrix::from_row_slice(2, 2, &[0.0, -0.05, 0.02, 0.04]);
    let (b, c) = ([1.0, 0.5], [-0.3, 0.2]);
    let f = |x: &[f64], u: f64| -> Vec<f64> {
        let xv = DVector::from_column_slice(x);
        let y = &a * &xv + &b0 * &xv * u + &c0 * &xv * (u * u);
        (0..2).map(|i| y[i] + b[i] * u + c[i] * u * u).collect()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut x, mut u, mut fx) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..1000 {
        let xi: Vec<f64> = (0..2).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ui: f64 = rng.random_range(-1.0..1.0);
        fx.extend(f(&xi, ui));
        x.extend(xi);
        u.push(ui);
    }
    let data = InputPairs {
        d: 2,
        p: 1,
        x,
        u,
        fx,
        indices: Vec::new(),
        raw_count: 0,
    };
    let obs = StateObservables { dim: 2 };
    let fit = |class| {
        solve(
            &factor_of_class(&obs, &data, class).unwrap(),
            KdeOptions::default(),
        )
        .unwrap()
    };
    let quad = fit(ModelClass::Quadratic);
    // Columns: u z (2), u² z (2), u, u².
    assert_eq!(quad.b.ncols(), 2 * (2 + 1));
    let close = |x: &DMatrix<f64>, y: &DMatrix<f64>| (x - y).abs().max();
    assert!(close(&quad.a, &a) < 1e-12);
    assert!(close(&quad.b.columns(0, 2).into_owned(), &b0) < 1e-12);
    assert!(close(&quad.b.columns(2, 2).into_owned(), &c0) < 1e-12);
    let tail = quad.b.columns(4, 2).into_owned();
    assert!(
        (0..2).all(|i| (tail[(i, 0)] - b[i]).abs() < 1e-12 && (tail[(i, 1)] - c[i]).abs() < 1e-12)
    );
    assert!(quad.diagnostics.train.state_mse < 1e-25);
    // The bilinear class stops at the u² terms it cannot carry.
    assert!(fit(ModelClass::Bilinear).diagnostics.train.state_mse > 1e-6);
    // The rollout of the quadratic class is the recursion.
    let seq = [0.4, -0.7, 0.9];
    let pred = predict(
        Model::of_class(
            &quad.a,
            &quad.b,
            Inputs::Shared(&seq),
            ModelClass::Quadratic,
        ),
        &obs,
        &[0.2, -0.5],
        3,
        Rollout::Linear,
    )
    .unwrap();
    let mut xs = vec![0.2, -0.5];
    for (t, &ut) in seq.iter().enumerate() {
        xs = f(&xs, ut);
        let p = pred.state(0, t + 1);
        assert!(
            (p[0] - xs[0]).abs() < 1e-12 && (p[1] - xs[1]).abs() < 1e-12,
            "step {}",
            t + 1
        );
    }
}

//! The bilinear model class `z' = A z + Σ_i u_i B_i z + B u`: exact recovery of a known
//! bilinear system by the same streamed QR, its rollout against the formula, and on the
//! pendulum the one-step floor of a constant `B` removed.

use bkde::control::{factor_of_class, InputPairs, ModelClass};
use bkde::fit::eval::{predict, Inputs, Model, Rollout};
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

/// The pendulum, its integrator, 20,000 raw QMC pairs over state x input and 50 RBFs.
fn pendulum_with_inputs() -> (
    Box<dyn bkde::system::System>,
    bkde::Integrator,
    InputPairs,
    RbfDictionary,
) {
    use bkde::system::{SystemKind, SystemOptions};
    let sys = SystemKind::Pendulum
        .build(SystemOptions::default())
        .unwrap();
    let integrator = bkde::Integrator::for_system(sys.as_ref());
    let data = bkde::control::pairs(
        &bkde::Cpu,
        sys.as_ref(),
        &integrator,
        &Default::default(),
        bkde::sampling::SampleRequest::Raw(20_000),
        0,
        &mut Default::default(),
    )
    .unwrap();
    let rbf = RbfDictionary::halton(sys.as_ref(), 50, RbfWidth::default()).unwrap();
    (sys, integrator, data, rbf)
}

#[test]
fn on_the_pendulum_the_bilinear_class_removes_the_constant_b_floor() {
    let (_, _, data, rbf) = pendulum_with_inputs();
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
fn fit_inputs_saves_a_bilinear_model_that_predict_reads_and_control_drives() {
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
        Model::bilinear(&loaded.a, loaded.b.as_ref().unwrap(), Inputs::Shared(&u)),
        &loaded.observables,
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
    // `bkde control` on the model from rest, five steps, with the given arguments.
    let control = |args: &[&str], output: &str| {
        let (model, out) = (p("inputs"), p(output));
        let mut all = vec!["control", "--model", &model, "--x0", "0,0", "--steps", "5"];
        all.extend_from_slice(args);
        all.extend(["--output", &out]);
        let o = bkde(&all);
        let text = std::fs::read_to_string(&out).unwrap_or_default();
        (o, text)
    };
    // A column of a control CSV, its empty cells (the final state's inputs) left out.
    let column = |text: &str, name: &str| -> Vec<f64> {
        let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
        let col = header.iter().position(|h| *h == name).unwrap();
        text.lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(col).and_then(|v| v.parse().ok()))
            .collect()
    };
    // `bkde control` drives it by SQP, inside the box.
    let (o, text) = control(&["--target", "1,0"], "loop.csv");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("bilinear"), "{out}");
    let applied = column(&text, "torque");
    assert_eq!(applied.len(), 5, "{text}");
    assert!(applied.iter().all(|u| u.abs() <= 10.0));
    // A reference to track: row t the state wanted at step t, the last held; the CSV's
    // target columns follow it.
    std::fs::write(p("ref.csv"), "theta,theta_dot\n0,0\n0.2,0.5\n0.4,0.5\n").unwrap();
    let reference = p("ref.csv");
    let (o, text) = control(&["--reference", &reference, "--baseline"], "track.csv");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        column(&text, "target_theta"),
        [0.0, 0.2, 0.4, 0.4, 0.4, 0.4]
    );
    let (o, _) = control(&["--target", "1,0", "--reference", &reference], "both.csv");
    assert!(!o.status.success(), "--target and --reference together");
    let (o, _) = control(&["--target", "1,0", "--sqp-iterations", "0"], "loop0.csv");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("sqp iterations"));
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

/// `n` pairs `(x, u, f(x, u))` of a 2-state, 1-input map, uniform in `[-1, 1]^3`.
fn random_pairs(n: usize, seed: u64, f: impl Fn(&[f64], f64) -> Vec<f64>) -> InputPairs {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut x, mut u, mut fx) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let xi = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let ui: f64 = rng.random_range(-1.0..1.0);
        fx.extend(f(&xi, ui));
        x.extend(xi);
        u.push(ui);
    }
    InputPairs {
        d: 2,
        p: 1,
        x,
        u,
        fx,
        indices: Vec::new(),
        raw_count: 0,
    }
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
    let data = random_pairs(1000, 11, |x, u| f(x, u));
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

// Koopman NMPC: the SQP of a bilinear or quadratic model.

use bkde::control::mpc::{Disturbance, InputModel, Mpc, MpcSettings, Prediction, SqpSettings};
use bkde::system::Interval;

/// The identity lifting of the 3-state bilinear truth: its lifted and re-encoded
/// predictions coincide.
const ID: StateObservables = StateObservables { dim: 3 };

fn settings(p: usize, h: usize, bound: f64, iterations: usize) -> MpcSettings {
    MpcSettings {
        horizon: h,
        q: vec![1.0, 0.5, 0.1],
        r: vec![1e-2; p],
        bounds: vec![Interval::new(-bound, bound); p],
        disturbance: Disturbance::Lifted,
        sqp: SqpSettings {
            iterations,
            tolerance: 0.0,
            prediction: Prediction::Auto,
        },
    }
}

/// `[B_0 B_1 B]` of the bilinear truth.
fn bilinear_b() -> DMatrix<f64> {
    let (_, bi, b) = truth();
    let mut all = DMatrix::zeros(3, 3 * 2 + 2);
    all.columns_mut(0, 3).copy_from(&bi[0]);
    all.columns_mut(3, 3).copy_from(&bi[1]);
    all.columns_mut(6, 2).copy_from(&b);
    all
}

#[test]
fn sqp_on_a_linear_model_is_the_linear_mpc_after_one_qp_from_any_start() {
    let (a, _, b) = truth();
    // The linear model written in the bilinear class: B_i = 0.
    let mut padded = DMatrix::zeros(3, 8);
    padded.columns_mut(6, 2).copy_from(&b);
    let linear = Mpc::new(
        InputModel::new(a.clone(), b.clone(), 3).unwrap(),
        settings(2, 12, 0.3, 1),
    )
    .unwrap();
    let z0 = [0.8, -0.5, 0.3];
    let target = [0.2, 0.1, 0.0];
    let dist = [1e-3, -2e-3, 5e-4];
    let want = linear
        .solve(&z0, &target, &[0.0, 0.0], Some(&dist), None, None)
        .unwrap();
    // The box is active somewhere, so the constraints take part.
    assert!(want.inputs.iter().any(|u| (u.abs() - 0.3).abs() < 1e-9));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for iterations in [1, 5] {
        let mut s = settings(2, 12, 0.3, iterations);
        s.sqp.tolerance = 1e-9;
        let sqp = Mpc::of(&a, &padded, s);
        let warm: Vec<f64> = (0..24).map(|_| rng.random_range(-0.3..0.3)).collect();
        let got = sqp
            .solve(
                &z0,
                &target,
                &[0.0, 0.0],
                Some(&dist),
                Some(&warm),
                Some(&ID),
            )
            .unwrap();
        // The same QP by two routes (impulse blocks and forward sensitivities): equal to
        // the interior point's accuracy (Clarabel's tolerance 1e-8).
        let off = got
            .inputs
            .iter()
            .zip(&want.inputs)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(off < 1e-7, "{iterations} iterations: off by {off:e}");
        let pred = got
            .predicted
            .iter()
            .zip(&want.predicted)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(pred < 1e-7, "predictions off by {pred:e}");
        // The second QP moves nothing beyond the interior point's accuracy and stops.
        assert!(got.qps <= iterations.min(2) as u32, "{} QPs", got.qps);
    }
}

#[test]
fn reencoded_sqp_on_an_exact_lifting_is_the_condensed_qp() {
    // z = [x, 1] with A_z = [[A, c], [0, 1]]: lifting the predicted state again gives the
    // lifted prediction back, so the re-encoded SQP (the lifting's Jacobian by central
    // differences, m = 4 > d = 3) solves the condensed QP.
    use bkde::control::baseline::AffineLift;
    let (a, _, b) = truth();
    let mut az = DMatrix::zeros(4, 4);
    az.view_mut((0, 0), (3, 3)).copy_from(&a);
    az.view_mut((0, 3), (3, 1))
        .copy_from(&DMatrix::from_column_slice(3, 1, &[0.05, -0.02, 0.01]));
    az[(3, 3)] = 1.0;
    let mut bz = DMatrix::zeros(4, 2);
    bz.view_mut((0, 0), (3, 2)).copy_from(&b);
    let lift = AffineLift { d: 3 };
    let (z0, target) = ([0.8, -0.5, 0.3, 1.0], [0.2, 0.1, 0.0]);
    let with = |prediction| {
        let mut s = settings(2, 12, 0.3, 1);
        s.sqp.prediction = prediction;
        let mpc = Mpc::new(InputModel::new(az.clone(), bz.clone(), 3).unwrap(), s).unwrap();
        assert_eq!(mpc.prediction(), prediction);
        mpc.solve(&z0, &target, &[0.0, 0.0], None, None, Some(&lift))
            .unwrap()
    };
    let (condensed, reencoded) = (with(Prediction::Lifted), with(Prediction::Reencoded));
    let off = condensed
        .inputs
        .iter()
        .zip(&reencoded.inputs)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    // Clarabel's tolerance (1e-8) and the difference Jacobian's error (~1e-10).
    assert!(off < 1e-7, "off by {off:e}");
    assert!(condensed
        .inputs
        .iter()
        .any(|u| (u.abs() - 0.3).abs() < 1e-9));
    // Without the lifting the re-encoded prediction cannot run.
    let mut s = settings(2, 12, 0.3, 1);
    s.sqp.prediction = Prediction::Reencoded;
    let mpc = Mpc::new(InputModel::new(az, bz, 3).unwrap(), s).unwrap();
    let e = mpc
        .solve(&z0, &target, &[0.0, 0.0], None, None, None)
        .unwrap_err();
    assert!(e.to_string().contains("lifting"), "{e}");
}

trait Of {
    fn of(a: &DMatrix<f64>, b: &DMatrix<f64>, s: MpcSettings) -> Mpc;
}
impl Of for Mpc {
    fn of(a: &DMatrix<f64>, b: &DMatrix<f64>, s: MpcSettings) -> Mpc {
        let model = InputModel::of_class(a.clone(), b.clone(), 3, ModelClass::Bilinear).unwrap();
        Mpc::new(model, s).unwrap()
    }
}

/// The MPC's cost of inputs `u` on the true bilinear system from `x0`.
fn true_cost(s: &MpcSettings, x0: &[f64], u: &[f64], target: &[f64]) -> f64 {
    let mut x = x0.to_vec();
    let mut c = 0.0;
    for uk in u.chunks(2) {
        x = step(&x, uk);
        c += (0..3)
            .map(|i| s.q[i] * (x[i] - target[i]).powi(2))
            .sum::<f64>();
        c += uk.iter().map(|v| s.r[0] * v * v).sum::<f64>();
    }
    c
}

#[test]
fn sqp_ends_at_a_stationary_point_of_the_nonlinear_cost_inside_the_box() {
    let (a, _, b) = truth();
    const U: f64 = 0.15;
    for prediction in [Prediction::Lifted, Prediction::Reencoded] {
        let mut s = settings(2, 10, U, 40);
        s.sqp.prediction = prediction;
        let sqp = Mpc::of(&a, &bilinear_b(), s.clone());
        let (x0, target) = ([0.9, -0.6, 0.4], [0.3, -0.2, 0.1]);
        let plan = sqp
            .solve(&x0, &target, &[0.0, 0.0], None, None, Some(&ID))
            .unwrap();
        assert!(plan.qps > 1, "a bilinear model needs more than one QP");
        assert!(plan.inputs.iter().all(|u| u.abs() <= U));
        // Projected gradient by central differences (h = 1e-6: truncation ~1e-12, rounding
        // ~1e-10): zero inside the box, pointing out of it at an active bound. The QP's own
        // accuracy (1e-8 on U, times a Hessian of O(1)) sets the tolerance, 1e-6. The interior
        // point stops ~1e-7 inside an active bound: within 1e-5 of it counts as on it.
        let h = 1e-6;
        let mut active = 0;
        for j in 0..plan.inputs.len() {
            let (mut up, mut um) = (plan.inputs.clone(), plan.inputs.clone());
            up[j] += h;
            um[j] -= h;
            let g =
                (true_cost(&s, &x0, &up, &target) - true_cost(&s, &x0, &um, &target)) / (2.0 * h);
            let u = plan.inputs[j];
            if u >= U - 1e-5 {
                active += 1;
                assert!(
                    g <= 1e-6,
                    "input {j} at the upper bound with gradient {g:e}"
                );
            } else if u <= -U + 1e-5 {
                active += 1;
                assert!(
                    g >= -1e-6,
                    "input {j} at the lower bound with gradient {g:e}"
                );
            } else {
                assert!(g.abs() <= 1e-6, "input {j} = {u} with gradient {g:e}");
            }
        }
        assert!(active > 0, "the box should bind in this task");
        // Its predictions are the model's rollout, which is the true system here.
        let mut x = x0.to_vec();
        for (k, uk) in plan.inputs.chunks(2).enumerate() {
            x = step(&x, uk);
            for i in 0..3 {
                assert!((plan.predicted[k * 3 + i] - x[i]).abs() < 1e-12);
            }
        }
        // The linear MPC on the same system without its bilinear terms does worse on it.
        let linear =
            Mpc::new(InputModel::new(a.clone(), b.clone(), 3).unwrap(), s.clone()).unwrap();
        let lin = linear
            .solve(&x0, &target, &[0.0, 0.0], None, None, Some(&ID))
            .unwrap();
        assert!(
            true_cost(&s, &x0, &plan.inputs, &target) < true_cost(&s, &x0, &lin.inputs, &target)
        );
    }
}

#[test]
fn the_reencoded_nmpc_swings_the_pendulum_up_where_the_lifted_prediction_fails() {
    use bkde::control::closed_loop::{closed_loop, tracking};
    use bkde::control::mpc::InputReference;
    let (sys, integrator, data, rbf) = pendulum_with_inputs();
    let target = [2.0, 0.0];
    let run = |class, prediction| {
        let fit = solve(
            &factor_of_class(&rbf, &data, class).unwrap(),
            KdeOptions::default(),
        )
        .unwrap();
        let settings = MpcSettings {
            horizon: 20,
            q: vec![1.0, 0.1],
            r: vec![1e-2],
            bounds: vec![Interval::new(-10.0, 10.0)],
            disturbance: Disturbance::Lifted,
            sqp: SqpSettings {
                prediction,
                ..SqpSettings::default()
            },
        };
        let model = InputModel::of_class(fit.a, fit.b, 2, class).unwrap();
        let mpc = Mpc::new(model, settings).unwrap();
        closed_loop(
            sys.as_ref(),
            &integrator,
            &rbf,
            &mpc,
            &[0.0, 0.0],
            &target,
            &InputReference::Steady,
            100,
            &mut |_| {},
        )
        .unwrap()
    };
    let tr =
        |run: &bkde::control::closed_loop::ClosedLoop| tracking(run, &target, &[0], 1e-2, sys.dt());
    // The bilinear model's default: the re-encoded prediction, by SQP.
    let bilinear = run(ModelClass::Bilinear, Prediction::Auto);
    assert!(
        bilinear.inputs.iter().all(|u| u.abs() <= 10.0),
        "box violated"
    );
    assert!(bilinear.qps.iter().all(|&q| (1..=3).contains(&q)));
    let tb = tr(&bilinear);
    // Measured on this 50-RBF model (docs/results/control.md): it settles in 1.7 s to
    // 4.6e-7 rad at H = 20.
    assert!(tb.settle_time.is_some_and(|t| t < 3.0), "{tb:?}");
    assert!(tb.steady_error < 1e-5, "{tb:?}");
    // The linear model on the same dictionary: its lifted prediction (the condensed QP)
    // does not settle at this horizon, its re-encoded one does.
    let lifted = run(ModelClass::Linear, Prediction::Lifted);
    assert!(lifted.qps.iter().all(|&q| q == 1));
    assert!(tr(&lifted).settle_time.is_none(), "{:?}", tr(&lifted));
    let reencoded = tr(&run(ModelClass::Linear, Prediction::Reencoded));
    assert!(
        reencoded.settle_time.is_some() && reencoded.steady_error < 1e-5,
        "{reencoded:?}"
    );
}

#[test]
fn bad_bilinear_models_and_sqp_settings_are_clear_errors() {
    let (a, _, b) = truth();
    // B with the linear class's columns given as bilinear.
    let e = InputModel::of_class(a.clone(), b.clone(), 3, ModelClass::Bilinear).unwrap_err();
    assert!(e.to_string().contains("bilinear"), "{e}");
    let e = InputModel::of_class(a.clone(), DMatrix::zeros(3, 9), 3, ModelClass::Quadratic)
        .unwrap_err();
    assert!(e.to_string().contains("quadratic"), "{e}");
    let model = InputModel::of_class(a, bilinear_b(), 3, ModelClass::Bilinear).unwrap();
    let e = Mpc::new(model.clone(), settings(2, 10, 0.5, 0)).unwrap_err();
    assert!(e.to_string().contains("sqp iterations"), "{e}");
    let mut s = settings(2, 10, 0.5, 3);
    s.sqp.tolerance = f64::NAN;
    assert!(Mpc::new(model.clone(), s).is_err());
    let mpc = Mpc::new(model, settings(2, 10, 0.5, 3)).unwrap();
    let e = mpc
        .solve(
            &[0.1; 3],
            &[0.0; 3],
            &[0.0; 2],
            None,
            Some(&[0.0; 7]),
            Some(&ID),
        )
        .unwrap_err();
    assert!(e.to_string().contains("warm start"), "{e}");
    assert!(mpc
        .solve(
            &[0.1; 3],
            &[0.0; 3],
            &[0.0; 2],
            None,
            Some(&[f64::NAN; 20]),
            Some(&ID)
        )
        .is_err());
}

#[test]
fn the_mpc_tracks_a_feasible_reference_with_either_prediction() {
    // The reference is a trajectory of the linear truth under inputs inside the box, so a
    // model that is the system can follow it; the rows are the states wanted at each step.
    let (a, _, b) = truth();
    let steps = 40;
    let mut reference = vec![0.3, -0.2, 0.1];
    let mut x = DVector::from_column_slice(&reference);
    for t in 0..steps + 20 {
        let u = DVector::from_column_slice(&[
            0.2 * (0.3 * t as f64).sin(),
            0.1 * (0.2 * t as f64).cos(),
        ]);
        x = &a * &x + &b * u;
        reference.extend(x.iter());
    }
    let sys_step = |x: &[f64], u: &[f64]| -> Vec<f64> {
        let y = &a * DVector::from_column_slice(x) + &b * DVector::from_column_slice(u);
        y.as_slice().to_vec()
    };
    for prediction in [Prediction::Lifted, Prediction::Reencoded] {
        let mut s = settings(2, 10, 0.5, 3);
        s.q = vec![1.0; 3];
        s.r = vec![1e-8; 2];
        s.sqp.prediction = prediction;
        let mpc = Mpc::new(InputModel::new(a.clone(), b.clone(), 3).unwrap(), s).unwrap();
        let mut ctl = bkde::control::controller::Controller::new(
            &mpc,
            &ID,
            &reference,
            bkde::control::mpc::InputReference::Fixed(vec![0.0; 2]),
        )
        .unwrap();
        assert_eq!(ctl.target().len(), reference.len());
        let mut x = reference[..3].to_vec();
        let mut worst = 0.0f64;
        for t in 0..steps {
            let plan = ctl.step(&mpc, &ID, &x, t).unwrap();
            assert!(plan.inputs.iter().all(|u| u.abs() <= 0.5));
            x = sys_step(&x, &plan.inputs[..2]);
            let want = &reference[(t + 1) * 3..(t + 2) * 3];
            worst = worst.max(
                x.iter()
                    .zip(want)
                    .fold(0.0f64, |m, (a, b)| m.max((a - b).abs())),
            );
        }
        // The exact model with R = 1e-8: the plan reproduces the reference up to the
        // inputs' weight and the interior point's tolerance.
        assert!(worst < 1e-4, "{prediction}: tracking error {worst:e}");
    }
    // A fixed target is the one-row reference: the same plan either way.
    let mpc = Mpc::new(InputModel::new(a, b, 3).unwrap(), settings(2, 10, 0.5, 3)).unwrap();
    let (z0, target) = ([0.5, 0.1, -0.3], [0.1, 0.0, 0.2]);
    let held: Vec<f64> = target.iter().copied().cycle().take(30).collect();
    let one = mpc
        .solve(&z0, &target, &[0.0; 2], None, None, None)
        .unwrap();
    let many = mpc.solve(&z0, &held, &[0.0; 2], None, None, None).unwrap();
    assert_eq!(one.inputs, many.inputs);
    assert!(mpc
        .solve(&z0, &held[..9], &[0.0; 2], None, None, None)
        .is_err());
}

/// `x1' = λ x1`, `x2' = μ x2 + c x1² + u x1`: control-affine and polynomial, with the exact
/// bilinear lift `z = [x1, x2, x1²]` (`z3' = λ² z3`, `z2' = μ z2 + c z3 + u z1`).
struct SquareLift;

impl bkde::observables::Observables for SquareLift {
    fn state_dim(&self) -> usize {
        2
    }
    fn dim(&self) -> usize {
        3
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z[..2].copy_from_slice(x);
        z[2] = x[0] * x[0];
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "x1 squared" })
    }
}

#[test]
fn a_control_affine_polynomial_system_has_an_exact_bilinear_lift() {
    let (lambda, mu, c) = (0.9, 0.7, 0.3);
    let f = |x: &[f64], u: f64| [lambda * x[0], mu * x[1] + c * x[0] * x[0] + u * x[0]];
    let data = random_pairs(500, 17, |x, u| f(x, u).to_vec());
    let fit = |class| {
        solve(
            &factor_of_class(&SquareLift, &data, class).unwrap(),
            KdeOptions::default(),
        )
        .unwrap()
    };
    let bilinear = fit(ModelClass::Bilinear);
    // The lifted one-step error vanishes (every observable, not only the state), and the
    // coefficients are the system's: A = [[λ,0,0],[0,μ,c],[0,0,λ²]], B_0 z puts z1 in z2.
    assert!(
        bilinear.diagnostics.train.loss < 1e-25,
        "{:?}",
        bilinear.diagnostics.train
    );
    let want_a = DMatrix::from_row_slice(
        3,
        3,
        &[lambda, 0.0, 0.0, 0.0, mu, c, 0.0, 0.0, lambda * lambda],
    );
    assert!(
        (&bilinear.a - &want_a).abs().max() < 1e-12,
        "{}",
        bilinear.a
    );
    let mut want_b0 = DMatrix::zeros(3, 3);
    want_b0[(1, 0)] = 1.0;
    assert!((bilinear.b.columns(0, 3) - &want_b0).abs().max() < 1e-12);
    assert!(bilinear.b.column(3).amax() < 1e-12, "no input alone");
    // The linear class cannot carry u x1.
    assert!(fit(ModelClass::Linear).diagnostics.train.state_mse > 1e-4);
}

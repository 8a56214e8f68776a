//! Data instead of a model: training pairs, trajectories and validation trajectories read
//! from files give the same fits as the pairs bkde samples and integrates itself, every
//! command after the data works unchanged, a system file without `[rhs]` describes data
//! only, and bad data is an error that names the file and the place.

use std::path::Path;
use std::process::{Command, Output};

use bkde::backend::cpu::Cpu;
use bkde::integrate::Integrator;
use bkde::report::{read_npy, write_npy};
use bkde::sampling::SampleRequest;
use bkde::system::{System, SystemKind};

fn bkde(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(args)
        .output()
        .expect("the bkde binary runs")
}

fn ok(args: &[&str]) -> String {
    let o = bkde(args);
    assert!(
        o.status.success(),
        "bkde {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Largest `|a - b|` over the largest `|b|`.
fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

/// The pendulum's QMC pairs of 3,000 raw Halton indices as `bkde sample` + `bkde simulate`
/// write them (a trajectories CSV of one step each), as a pairs CSV, and as a pairs
/// `.npy`: each fitted by `edmd` gives the `A` of `edmd` on its own QMC pairs (measured:
/// the same bits; the tolerance, 1e-12 of the largest entry, leaves room for a reduction
/// blocked differently). Validation trajectories written by `simulate` give the errors of
/// the validation truth `edmd` integrates itself.
#[test]
fn files_of_the_qmc_pairs_give_the_qmc_fit() {
    let dir = tempfile::tempdir().unwrap();
    let at = |f: &str| dir.path().join(f);
    let common = ["--system", "pendulum", "--device", "cpu", "--rbf", "20"];
    let val = ["--n-val", "6", "--steps", "12"];
    let mut args = vec!["edmd", "--raw", "3000"];
    args.extend(common.iter().chain(&val));
    let qmc = at("qmc");
    args.extend(["--output-dir", p(&qmc)]);
    ok(&args);
    let (_, _, a_qmc) = read_npy(&at("qmc/A.npy")).unwrap();

    ok(&[
        "sample",
        "--system",
        "pendulum",
        "--device",
        "cpu",
        "--raw",
        "3000",
        "-o",
        p(&at("s.csv")),
    ]);
    ok(&[
        "simulate",
        "--system",
        "pendulum",
        "--device",
        "cpu",
        "--steps",
        "1",
        "-i",
        p(&at("s.csv")),
        "-o",
        p(&at("t.csv")),
    ]);
    // The validation truth the QMC run integrated, written by simulate.
    ok(&[
        "simulate",
        "--system",
        "pendulum",
        "--device",
        "cpu",
        "--steps",
        "12",
        "-i",
        p(&at("qmc/validation_initial_states.csv")),
        "-o",
        p(&at("v.csv")),
    ]);
    // The same pairs as a pairs CSV and a pairs .npy.
    let sys = SystemKind::Pendulum.build(Default::default()).unwrap();
    let traj = bkde::data::read_trajectories(&at("t.csv"), sys.state_names()).unwrap();
    let (x, fx) = traj.pairs();
    let n = x.len() / 2;
    let mut csv = String::from("theta,theta_dot,theta_next,theta_dot_next\n");
    let mut rows = Vec::with_capacity(n * 4);
    for k in 0..n {
        let row = [x[2 * k], x[2 * k + 1], fx[2 * k], fx[2 * k + 1]];
        csv.push_str(&format!("{},{},{},{}\n", row[0], row[1], row[2], row[3]));
        rows.extend_from_slice(&row);
    }
    std::fs::write(at("pairs.csv"), csv).unwrap();
    write_npy(&at("pairs.npy"), n, 4, &rows).unwrap();

    for (flag, file, kind) in [
        ("--trajectories", "t.csv", "trajectories"),
        ("--pairs", "pairs.csv", "pairs"),
        ("--pairs", "pairs.npy", "pairs"),
    ] {
        let out = at(&format!("from-{file}"));
        let (data, v) = (at(file), at("v.csv"));
        let mut args = vec!["edmd", flag, p(&data)];
        args.extend(common.iter());
        args.extend(["--val-trajectories", p(&v)]);
        args.extend(["--output-dir", p(&out)]);
        let printed = ok(&args);
        assert!(printed.contains(&format!("{n} pairs from")), "{printed}");
        let (_, _, a) = read_npy(&out.join("A.npy")).unwrap();
        let err = rel_diff(&a, &a_qmc);
        eprintln!("{file}: A differs from the QMC fit's by {err:e} of its largest entry");
        assert!(err <= 1e-12, "{file}: {err:e}");
        let m = json(&out.join("metrics.json"));
        assert_eq!(m["data"]["kind"], kind);
        assert_eq!(m["data"]["pairs"], n);
        assert_eq!(m["raw_count"], 0);
        // The file's truth is the integrated one: the same errors.
        let q = json(&at("qmc/metrics.json"));
        assert_eq!(m["mae"], q["mae"], "{file}");
        assert_eq!(m["n_validation"], 6);
    }
    let m = json(&at("from-t.csv/metrics.json"));
    assert_eq!(m["data"]["trajectories"], n);
}

/// `run` trains B-KDE on a trajectories file and validates on another, and records both in
/// its config.toml; `fit-inputs --pairs` on the QMC pairs over state × input that bkde
/// would sample gives the `[A B]` of `fit-inputs` sampling them itself.
#[test]
fn run_and_fit_inputs_train_on_files() {
    let dir = tempfile::tempdir().unwrap();
    let at = |f: &str| dir.path().join(f);
    let sys = SystemKind::Pendulum.build(Default::default()).unwrap();
    let integ = Integrator::for_system(sys.as_ref());
    // 40 trajectories of 60 steps from seeded states, and 5 validation trajectories.
    let x0 = bkde::data::random_region_states(sys.as_ref(), 40, 3).unwrap();
    let train = integ.trajectories(sys.as_ref(), &x0, 60).unwrap();
    write_npy(&at("train.npy"), 40, 61 * 2, train.as_slice()).unwrap();
    // A 2-D array is not n x T x d: the error says the shape it expects.
    let o = bkde(&[
        "run",
        "--device",
        "cpu",
        "--trajectories",
        p(&at("train.npy")),
        "--output-dir",
        p(&at("bad")),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("expected (n, T, 2)"), "{e}");
    assert!(!at("bad").exists());
    // As a 3-D .npy (NumPy's header, written here by hand).
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (40, 61, 2), }";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{header:<117}\n");
    bytes.extend_from_slice(&(padded.len() as u16).to_le_bytes());
    bytes.extend_from_slice(padded.as_bytes());
    for v in train.as_slice() {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(at("train3.npy"), bytes).unwrap();
    let v0 = bkde::data::random_region_states(sys.as_ref(), 5, 4).unwrap();
    let val = integ.trajectories(sys.as_ref(), &v0, 30).unwrap();
    let mut csv = String::from("traj,step,theta,theta_dot\n");
    for k in 0..5 {
        for t in 0..=30 {
            let s = val.state(k, t);
            csv.push_str(&format!("{k},{t},{},{}\n", s[0], s[1]));
        }
    }
    std::fs::write(at("val.csv"), csv).unwrap();
    let run = at("run");
    ok(&[
        "run",
        "--device",
        "cpu",
        "--trajectories",
        p(&at("train3.npy")),
        "--val-trajectories",
        p(&at("val.csv")),
        "--set",
        "hidden=[16, 16]",
        "--set",
        "pretrain.epochs=3",
        "--set",
        "varpro.steps=2",
        "--set",
        "edmd.rbf=10",
        "--set",
        "validation.steps=20",
        "--set",
        "validation.horizon=40",
        "--output-dir",
        p(&run),
    ]);
    let m = json(&run.join("metrics.json"));
    assert_eq!(m["data"]["kind"], "trajectories");
    assert_eq!(m["data"]["pairs"], 40 * 60);
    assert_eq!(m["data"]["trajectories"], 40);
    assert_eq!(m["n_samples"], 40 * 60);
    assert_eq!(m["n_validation"], 5);
    // The file has 30 steps: the evaluation runs as far as it goes.
    assert_eq!(m["steps"], 30);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        config.contains("[data]") && config.contains("train3.npy"),
        "{config}"
    );
    assert!(config.contains("val.csv"), "{config}");
    // predict reads the model as any other.
    std::fs::write(at("x0.csv"), "theta,theta_dot\n0.3,-0.2\n").unwrap();
    ok(&[
        "predict",
        "--model",
        p(&run),
        "--input",
        p(&at("x0.csv")),
        "--steps",
        "3",
        "--output",
        p(&at("pred.csv")),
    ]);
    assert!(at("pred.csv").is_file());

    // Pairs over state x input, as fit-inputs samples them, in a CSV.
    let mut timings = bkde::util::timings::Timings::default();
    let pairs = bkde::control::pairs(
        &Cpu,
        sys.as_ref(),
        &integ,
        &Default::default(),
        SampleRequest::Raw(3000),
        0,
        &mut timings,
    )
    .unwrap();
    let mut csv = String::from("theta,theta_dot,torque,theta_next,theta_dot_next\n");
    for k in 0..pairs.x.len() / 2 {
        csv.push_str(&format!(
            "{},{},{},{},{}\n",
            pairs.x[2 * k],
            pairs.x[2 * k + 1],
            pairs.u[k],
            pairs.fx[2 * k],
            pairs.fx[2 * k + 1]
        ));
    }
    std::fs::write(at("pu.csv"), csv).unwrap();
    let fit = |out: &str, data: &[&str]| {
        let mut args = vec![
            "fit-inputs",
            "--model",
            p(&run),
            "--device",
            "cpu",
            "--edmd-centres",
            "0",
            "--n-val",
            "3",
            "--steps",
            "4",
            "--output-dir",
        ];
        let out = at(out);
        args.push(p(&out));
        args.extend_from_slice(data);
        ok(&args);
        out
    };
    let sampled = fit("fit-qmc", &["--raw", "3000"]);
    let from_file = fit("fit-file", &["--pairs", p(&at("pu.csv"))]);
    for m in ["A_kde.npy", "B_kde.npy"] {
        let (_, _, a) = read_npy(&sampled.join(m)).unwrap();
        let (_, _, b) = read_npy(&from_file.join(m)).unwrap();
        let err = rel_diff(&b, &a);
        assert!(err <= 1e-12, "{m}: {err:e}");
    }
    let m = json(&from_file.join("metrics.json"));
    assert_eq!(m["data"]["kind"], "pairs");
    assert_eq!(m["data"]["pairs"], pairs.x.len() / 2);
}

/// A system file without `[rhs]` is data only: fitted from files, never integrated.
#[test]
fn a_data_only_system_fits_files_and_refuses_integration() {
    let dir = tempfile::tempdir().unwrap();
    let at = |f: &str| dir.path().join(f);
    std::fs::write(
        at("measured.toml"),
        "name = \"measured\"\nstates = [\"q\", \"v\"]\ndt = 0.1\n[box]\nq = [-3, 3]\nv = [-6, 6]\n",
    )
    .unwrap();
    let sys = bkde::system::FileSystem::load(&at("measured.toml"), Default::default()).unwrap();
    assert!(!sys.has_dynamics());
    let e = Integrator::new(4)
        .unwrap()
        .flow_map(&sys, &[0.1, 0.2])
        .unwrap_err()
        .to_string();
    assert!(e.contains("has no dynamics"), "{e}");
    // Data of the pendulum, named as the file names its states.
    let pend = SystemKind::Pendulum.build(Default::default()).unwrap();
    let integ = Integrator::for_system(pend.as_ref());
    let x0 = bkde::data::random_region_states(pend.as_ref(), 30, 8).unwrap();
    let t = integ.trajectories(pend.as_ref(), &x0, 40).unwrap();
    let mut csv = String::from("traj,step,q,v\n");
    for k in 0..30 {
        for s in 0..=40 {
            let x = t.state(k, s);
            csv.push_str(&format!("{k},{s},{},{}\n", x[0], x[1]));
        }
    }
    std::fs::write(at("t.csv"), csv).unwrap();
    // Without validation trajectories the truth would be integrated: refused, clearly.
    let o = bkde(&[
        "edmd",
        "--system",
        p(&at("measured.toml")),
        "--device",
        "cpu",
        "--rbf",
        "10",
        "--trajectories",
        p(&at("t.csv")),
        "--output-dir",
        p(&at("e")),
    ]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("has no dynamics") && e.contains("--val-trajectories"),
        "{e}"
    );
    assert!(!at("e").exists());
    ok(&[
        "edmd",
        "--system",
        p(&at("measured.toml")),
        "--device",
        "cpu",
        "--rbf",
        "10",
        "--trajectories",
        p(&at("t.csv")),
        "--val-trajectories",
        p(&at("t.csv")),
        "--output-dir",
        p(&at("e")),
    ]);
    let m = json(&at("e/metrics.json"));
    assert_eq!(m["n_validation"], 30);
    assert_eq!(m["steps"], 40);
    let mae = m["mae"]["reencode"]["mean"][1][0].as_f64().unwrap();
    assert!(mae.is_finite() && mae < 1e-2, "{mae}");
}

/// Bad data files: each an error naming the file and the place, and no output written.
#[test]
fn bad_data_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let at = |f: &str| dir.path().join(f);
    let good_rows = (0..20)
        .map(|k| {
            format!(
                "{},{},{},{}\n",
                k as f64 * 0.01,
                0.5,
                k as f64 * 0.01 + 0.05,
                0.49
            )
        })
        .collect::<String>();
    let cases: Vec<(&str, &str, String, &str)> = vec![
        (
            "--pairs",
            "nan.csv",
            format!("theta,theta_dot,theta_next,theta_dot_next\n{good_rows}0.1,NaN,0.2,0.3\n"),
            "line 22: theta_dot = NaN is not finite",
        ),
        (
            "--pairs",
            "header.csv",
            format!("theta,omega,theta_next,omega_next\n{good_rows}"),
            "expected `theta,theta_dot,theta_next,theta_dot_next`",
        ),
        (
            "--pairs",
            "short.csv",
            format!("theta,theta_dot,theta_next,theta_dot_next\n{good_rows}0.1,0.2,0.3\n"),
            "found record with 3 fields",
        ),
        (
            "--pairs",
            "few.csv",
            "theta,theta_dot,theta_next,theta_dot_next\n0,0,0,0\n0.1,0,0.1,0\n".to_string(),
            "2 pairs in",
        ),
        (
            "--trajectories",
            "ragged.csv",
            "traj,step,theta,theta_dot\n0,0,0,0\n0,1,0,0\n0,2,0,0\n1,0,0,0\n1,1,0,0\n".into(),
            "trajectory 1 has 2 states, trajectory 0 3",
        ),
        (
            "--trajectories",
            "order.csv",
            "traj,step,theta,theta_dot\n0,0,0,0\n0,2,0,0\n".into(),
            "step 2, expected 1",
        ),
        (
            "--trajectories",
            "again.csv",
            "traj,step,theta,theta_dot\n0,0,0,0\n0,1,0,0\n1,0,0,0\n1,1,0,0\n0,0,0,0\n0,1,0,0\n"
                .into(),
            "trajectory 0 appears again",
        ),
        (
            "--trajectories",
            "single.csv",
            "traj,step,theta,theta_dot\n0,0,0,0\n1,0,0,0\n".into(),
            "at least 2 are needed",
        ),
        (
            "--trajectories",
            "empty.csv",
            "traj,step,theta,theta_dot\n".into(),
            "holds no trajectories",
        ),
        // A field of 5 MB is quoted by its first 40 characters and its length.
        (
            "--pairs",
            "huge-field.csv",
            format!(
                "theta,theta_dot,theta_next,theta_dot_next\n{good_rows}0.1,{},0.2,0.3\n",
                "9x".repeat(2_500_000)
            ),
            "line 22: `9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x9x... (5000000 bytes)` is not a number (theta_dot)",
        ),
    ];
    for (flag, name, text, message) in cases {
        std::fs::write(at(name), text).unwrap();
        let out = at(&format!("out-{name}"));
        let o = bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "cpu",
            "--rbf",
            "5",
            flag,
            p(&at(name)),
            "--output-dir",
            p(&out),
        ]);
        assert!(!o.status.success(), "{name} was accepted");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains(message) && e.contains(name),
            "{name}: {}",
            &e[..e.len().min(300)]
        );
        assert!(e.len() < 1000, "{name}: {} bytes of stderr", e.len());
        assert!(!out.exists(), "{name}: an output was left");
    }
    // A .npy with a NaN names its row and column; one of the wrong shape says the shape.
    let mut rows = vec![0.1; 20 * 4];
    rows[7 * 4 + 2] = f64::NAN;
    write_npy(&at("nan.npy"), 20, 4, &rows).unwrap();
    write_npy(&at("wide.npy"), 20, 5, &vec![0.0; 100]).unwrap();
    for (name, message) in [
        ("nan.npy", "row 7 column 2 (theta_next) = NaN"),
        ("wide.npy", "expected (n, 4)"),
    ] {
        let o = bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "cpu",
            "--pairs",
            p(&at(name)),
            "--output-dir",
            p(&at("out-npy")),
        ]);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(message), "{name}: {e}");
    }
    // Both a pairs and a trajectories file: clap refuses.
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--pairs",
        "a.csv",
        "--trajectories",
        "b.csv",
        "--output-dir",
        p(&at("x")),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot be used with"));
}

/// Degenerate data fits, with a warning that says what is wrong, on every path: 200 copies
/// of one pair (a rank-1 problem, whose QR once overflowed to "non-finite value in the
/// least-squares factor (inf)" in `run`), and pairs far outside the box (once fitted without
/// a word; one pair at 1e300 among 500 left a rank-1 fit in silence).
#[test]
fn degenerate_and_far_away_data_fit_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let at = |f: &str| dir.path().join(f);
    let pend = SystemKind::Pendulum.build(Default::default()).unwrap();
    let integ = Integrator::for_system(pend.as_ref());
    let pairs = |x: &[f64]| {
        let fx = integ.flow_map(pend.as_ref(), x).unwrap();
        let rows: Vec<f64> = x
            .chunks(2)
            .zip(fx.chunks(2))
            .flat_map(|(a, b)| [a[0], a[1], b[0], b[1]])
            .collect();
        (x.len() / 2, rows)
    };
    let (n, rows) = pairs(&[0.3, -0.2].repeat(200));
    write_npy(&at("same.npy"), n, 4, &rows).unwrap();
    let mut x = bkde::data::random_region_states(pend.as_ref(), 500, 4).unwrap();
    x[0] = 1e300;
    let (n, mut rows) = pairs(&x[2..]);
    rows.splice(0..0, [1e300, 0.0, 1e300, 0.0]);
    write_npy(&at("huge.npy"), n + 1, 4, &rows).unwrap();
    let x: Vec<f64> = x[2..].iter().map(|v| 1000.0 * v).collect();
    let (n, rows) = pairs(&x);
    write_npy(&at("far.npy"), n, 4, &rows).unwrap();

    let rank_deficient = "rank-deficient fit: the 200 samples span only 1 of the";
    let mut a_of_paths: Vec<Vec<f64>> = Vec::new();
    let mut runs = vec![
        ("same.npy", vec!["--device", "cpu"], rank_deficient),
        (
            "same.npy",
            vec!["--device", "cpu", "--solver", "gram"],
            rank_deficient,
        ),
        (
            "huge.npy",
            vec!["--device", "cpu"],
            "1 of the 500 pairs lies far outside the box",
        ),
        (
            "far.npy",
            vec!["--device", "cpu"],
            "499 of the 499 pairs lie far outside the box",
        ),
    ];
    if std::env::var_os("BKDE_REQUIRE_GPU").is_some()
        || bkde::backend::gpu::GpuContext::new(&Default::default()).is_ok()
    {
        runs.push(("same.npy", vec!["--device", "gpu"], rank_deficient));
        runs.push((
            "same.npy",
            vec!["--device", "gpu", "--solver", "gram"],
            rank_deficient,
        ));
    }
    for (k, (file, extra, warning)) in runs.into_iter().enumerate() {
        let (out, data) = (at(&format!("r{k}")), at(file));
        let mut args = vec![
            "edmd", "--system", "pendulum", "--rbf", "100", "--n-val", "5", "--pairs",
        ];
        args.push(p(&data));
        args.extend(extra.iter().copied());
        args.extend(["--output-dir", p(&out)]);
        let o = bkde(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?}: {err}");
        assert!(
            err.contains(&format!("warning: {warning}")),
            "{args:?}: {err}"
        );
        let m = json(&out.join("metrics.json"));
        let listed = m["warnings"].as_array().unwrap();
        assert!(
            listed.iter().any(|w| w.as_str().unwrap().contains(warning)),
            "{args:?}: {listed:?}"
        );
        if file != "same.npy" {
            assert!(
                m["data"]["warning"].as_str().unwrap().contains(warning),
                "{m}"
            );
        }
        if file == "same.npy" {
            assert_eq!(m["rank"], 1, "{args:?}");
            a_of_paths.push(read_npy(&out.join("A.npy")).unwrap().2);
        }
    }
    // A rank-1 problem has one minimum-norm solution: every path gives it (1e-8 of the
    // largest entry: the paths reduce the same rows in different orders, and at rank 1
    // the cut-off direction's rounding does not reach A).
    for a in &a_of_paths[1..] {
        let d = rel_diff(a, &a_of_paths[0]);
        assert!(d < 1e-8, "paths differ by {d:e}");
    }
}

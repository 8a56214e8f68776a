//! The `bkde` command line end to end: outputs, schemas, and clear errors on bad input.

mod common;

use std::path::Path;
use std::process::{Command, Output};

fn bkde(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(args)
        .output()
        .expect("the bkde binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn sample_writes_the_accepted_points_and_prints_their_count() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.csv");
    let o = bkde(&[
        "sample",
        "--system",
        "pendulum",
        "--raw",
        "80000",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).starts_with("51558 samples accepted"),
        "{}",
        stdout(&o)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("theta,theta_dot"));
    assert_eq!(lines.count(), 51_558);
}

#[test]
fn simulate_writes_every_step_of_every_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("x0.csv");
    std::fs::write(
        &input,
        "x,y,z,vx,vy,vz\n0,0,-0.5,0,0,0\n0.1,0.05,-0.9,0.3,0,-1\n",
    )
    .unwrap();
    let out = dir.path().join("traj.csv");
    let o = bkde(&[
        "simulate",
        "--system",
        "cable3",
        "--input",
        p(&input),
        "--steps",
        "7",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "traj,step,x,y,z,vx,vy,vz");
    assert_eq!(lines.len(), 1 + 2 * 8);
    assert_eq!(lines[1], "0,0,0.0,0.0,-0.5,0.0,0.0,0.0");
    assert!(lines[16].starts_with("1,7,"));
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn edmd_runs_end_to_end_and_writes_the_documented_schema() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "20000",
        "--rbf",
        "30",
        "--n-val",
        "12",
        "--steps",
        "20",
        "--output-dir",
        p(&run),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(
        s.contains("reencode") && s.contains("linear") && s.contains("spectral radius"),
        "{s}"
    );
    let m = read_json(&run.join("metrics.json"));
    assert_eq!(m["system"], "pendulum");
    assert_eq!(m["n_observables"], 32);
    assert!(m["n_samples"].as_u64().unwrap() > 12_000);
    for key in [
        "cond_r",
        "cond_z",
        "sigma_max",
        "sigma_min",
        "sigma_cut",
        "spectral_radius",
    ] {
        assert!(m[key].as_f64().unwrap() > 0.0, "{key}");
    }
    assert!(m["rank"].as_u64().unwrap() <= 32);
    assert_eq!(m["solver"], "qr");
    assert_eq!(m["singular_values"].as_array().unwrap().len(), 32);
    assert!(m["train_state_mse"].as_f64().unwrap() > 0.0);
    // The paper's solver on the same data keeps fewer directions (cond(R) = cond(Z)^2).
    let gram = dir.path().join("gram");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "20000",
        "--rbf",
        "30",
        "--n-val",
        "12",
        "--steps",
        "20",
        "--solver",
        "gram",
        "--output-dir",
        p(&gram),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let g = read_json(&gram.join("metrics.json"));
    assert_eq!(g["solver"], "gram");
    assert!(
        g["rank"].as_u64().unwrap() < m["rank"].as_u64().unwrap(),
        "{} vs {}",
        g["rank"],
        m["rank"]
    );
    std::fs::remove_dir_all(&gram).unwrap();
    for rollout in ["reencode", "linear"] {
        for stat in ["mean", "std"] {
            let arr = m["mae"][rollout][stat].as_array().unwrap();
            assert_eq!(arr.len(), 21, "{rollout}.{stat}: steps 0..=20");
            assert!(arr.iter().all(|row| row.as_array().unwrap().len() == 2));
            assert_eq!(arr[0][0], 0.0, "step 0 is the true initial state");
        }
    }
    // Re-encoded pendulum error stays far below the state range after 20 steps.
    assert!(m["mae"]["reencode"]["mean"][20][0].as_f64().unwrap() < 0.1);
    let (rows, cols, a) = bkde::report::read_npy(&run.join("A.npy")).unwrap();
    assert_eq!((rows, cols, a.len()), (32, 32, 32 * 32));
    assert!((m["spectral_radius"].as_f64().unwrap() - spectral_radius(rows, &a)).abs() < 1e-9);
    for f in [
        "config.json",
        "mae_reencode.csv",
        "mae_linear.csv",
        "validation_initial_states.csv",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    // Nothing staged is left beside the run directory.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("run")]);
}

fn spectral_radius(n: usize, row_major: &[f64]) -> f64 {
    let a = nalgebra::DMatrix::from_row_slice(n, n, row_major);
    bkde::kde::eigenvalues(&a).unwrap()[0]
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt()
}

#[test]
fn edmd_cable3_runs_with_given_validation_states() {
    let dir = tempfile::tempdir().unwrap();
    let val = dir.path().join("val.csv");
    std::fs::write(
        &val,
        "x,y,z,vx,vy,vz\n0,0,-0.5,0,0,0\n0.05,0.05,-0.8,0.5,0,-1\n",
    )
    .unwrap();
    let centres = dir.path().join("centres.csv");
    let o = bkde(&[
        "sample",
        "--system",
        "cable3",
        "--accepted",
        "25",
        "--start",
        "1000",
        "-o",
        p(&centres),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let run = dir.path().join("c");
    let o = bkde(&[
        "edmd",
        "--system",
        "cable3",
        "--accepted",
        "3000",
        "--rbf-centres",
        p(&centres),
        "--val-states",
        p(&val),
        "--steps",
        "10",
        "--output-dir",
        p(&run),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = read_json(&run.join("metrics.json"));
    assert_eq!(m["n_samples"], 3000);
    assert_eq!(m["n_validation"], 2);
    assert_eq!(m["n_observables"], 31, "25 given centres + 6 states");
    assert_eq!(
        m["mae"]["reencode"]["mean"][10].as_array().unwrap().len(),
        6
    );
}

/// Runs a failing command, checks its message and that `must_not_exist` was not created.
fn fails(args: &[&str], message: &str, must_not_exist: &Path) {
    let o = bkde(args);
    assert!(!o.status.success(), "{args:?} succeeded");
    assert!(
        stderr(&o).contains(message),
        "{args:?}: `{}` lacks `{message}`",
        stderr(&o)
    );
    assert!(
        !must_not_exist.exists(),
        "{} was left behind",
        must_not_exist.display()
    );
}

#[test]
fn bad_inputs_give_clear_errors_and_leave_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.csv");
    let run = dir.path().join("run");
    let o = p(&out);
    let r = p(&run);
    fails(
        &[
            "sample", "--system", "pendulum", "--dt", "0", "--raw", "10", "-o", o,
        ],
        "dt",
        &out,
    );
    fails(
        &[
            "sample", "--system", "pendulum", "--dt", "-1", "--raw", "10", "-o", o,
        ],
        "dt",
        &out,
    );
    fails(
        &["sample", "--system", "pendulum", "--raw", "0", "-o", o],
        "empty sample set",
        &out,
    );
    fails(
        &["sample", "--system", "pendulum", "-o", o],
        "--raw N or --accepted N",
        &out,
    );
    fails(
        &[
            "sample",
            "--system",
            "pendulum",
            "--raw",
            "5",
            "--accepted",
            "5",
            "-o",
            o,
        ],
        "cannot be used with",
        &out,
    );
    fails(
        &[
            "sample",
            "--system",
            "double-pendulum",
            "--raw",
            "5",
            "-o",
            o,
        ],
        "invalid value 'double-pendulum'",
        &out,
    );
    fails(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--rcond",
            "2",
            "--output-dir",
            r,
        ],
        "rcond",
        &run,
    );
    fails(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--rcond",
            "-1e-3",
            "--output-dir",
            r,
        ],
        "rcond",
        &run,
    );
    fails(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--rbf",
            "0",
            "--output-dir",
            r,
        ],
        "rbf",
        &run,
    );
    fails(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--raw",
            "0",
            "--output-dir",
            r,
        ],
        "empty sample set",
        &run,
    );
    fails(
        &[
            "edmd",
            "--system",
            "cable3",
            "--substeps",
            "0",
            "--output-dir",
            r,
        ],
        "substeps",
        &run,
    );

    let csv = dir.path().join("x0.csv");
    let cases = [
        (
            "theta,omega\n1,2\n",
            "header is `theta,omega`, expected `theta,theta_dot`",
        ),
        ("theta,theta_dot\n1,abc\n", "line 2: `abc` is not a number"),
        ("theta,theta_dot\n1,2\n3\n", "line 3"),
        ("theta,theta_dot\n1,NaN\n", "not finite"),
        ("theta,theta_dot\n1,inf\n", "not finite"),
        ("theta,theta_dot\n", "no states"),
    ];
    for (text, message) in cases {
        std::fs::write(&csv, text).unwrap();
        fails(
            &[
                "simulate",
                "--system",
                "pendulum",
                "--input",
                p(&csv),
                "--steps",
                "3",
                "--output",
                o,
            ],
            message,
            &out,
        );
        fails(
            &[
                "edmd",
                "--system",
                "pendulum",
                "--val-states",
                p(&csv),
                "--output-dir",
                r,
            ],
            message,
            &run,
        );
    }
    fails(
        &[
            "simulate",
            "--system",
            "pendulum",
            "--input",
            p(&dir.path().join("missing.csv")),
            "--steps",
            "3",
            "--output",
            o,
        ],
        "missing.csv",
        &out,
    );
    // Only the inputs written above remain: no staged partial files.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["x0.csv".to_string()]);
}

#[test]
fn an_output_directory_with_foreign_files_is_not_replaced() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("thesis.tex"), "precious").unwrap();
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "2000",
        "--rbf",
        "5",
        "--output-dir",
        p(dir.path()),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("holds other files"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(dir.path().join("thesis.tex")).unwrap(),
        "precious"
    );
}

#[test]
fn edmd_fits_on_trajectory_data_too() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("t");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "4000",
        "--rbf",
        "20",
        "--fit-data",
        "trajectories",
        "--n-val",
        "5",
        "--steps",
        "10",
        "--output-dir",
        p(&run),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = read_json(&run.join("metrics.json"));
    assert_eq!(m["fit_data"], "trajectories");
    // ceil(n_qmc / 10) trajectories of 10 pairs each: at least as many pairs as QMC samples.
    assert!(m["n_samples"].as_u64().unwrap() >= 2_500);
}

/// `--stabilize`: the stable variant is solved, evaluated and written beside the fit, and
/// its report is in metrics.json and the summary; a bad `--rho-max` is refused up front.
#[test]
fn edmd_writes_a_stable_variant_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("s");
    let args = |extra: &[&'static str], out: &Path| -> Vec<String> {
        let mut a: Vec<String> = [
            "edmd", "--system", "pendulum", "--raw", "4000", "--rbf", "30", "--n-val", "5",
            "--steps", "20",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        a.extend(["--output-dir".to_string(), p(out).to_string()]);
        a
    };
    let a = args(&["--stabilize", "lstsq", "--rho-max", "0.999"], &run);
    let o = bkde(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("stabilised (lstsq, rho_max 0.999)"),
        "{}",
        stdout(&o)
    );
    let m = read_json(&run.join("metrics.json"));
    let st = &m["stable"];
    assert_eq!(st["method"], "lstsq");
    let (before, after) = (
        st["rho_before"].as_f64().unwrap(),
        st["rho_after"].as_f64().unwrap(),
    );
    assert!(
        after <= 0.999 * (1.0 + 1e-3) && after <= before,
        "{before} -> {after}"
    );
    assert!(st["after"]["loss"].as_f64().unwrap() >= st["before"]["loss"].as_f64().unwrap());
    assert_eq!(st["mae"]["linear"]["mean"].as_array().unwrap().len(), 21);
    for f in ["A_stable.npy", "mae_stable_linear.csv", "A.npy"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let bad = dir.path().join("bad");
    let a = args(&["--stabilize", "schur", "--rho-max", "0"], &bad);
    fails(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        "stabilize.rho_max",
        &bad,
    );
}

/// Whether wgpu sees any adapter (GPU CLI tests skip without one, fail in CI).
fn have_gpu() -> bool {
    common::gpu().is_some()
}

#[test]
fn sample_on_the_gpu_writes_the_cpu_set() {
    if !have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (cpu, gpu) = (dir.path().join("c.csv"), dir.path().join("g.csv"));
    for (device, out) in [("cpu", &cpu), ("gpu", &gpu)] {
        let o = bkde(&[
            "sample",
            "--system",
            "pendulum",
            "--raw",
            "80000",
            "--device",
            device,
            "--output",
            p(out),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stdout(&o).starts_with("51558 samples accepted"),
            "{}",
            stdout(&o)
        );
        assert!(
            stdout(&o).contains(&format!("device: {device}")),
            "{}",
            stdout(&o)
        );
    }
    let read = |path: &Path| bkde::data::read_states_csv(path, &["theta", "theta_dot"]).unwrap();
    let (c, g) = (read(&cpu), read(&gpu));
    assert_eq!(c.len(), g.len());
    // The same points in the same order; the GPU's are f32.
    let worst = c
        .iter()
        .zip(&g)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 3e-6, "{worst}");
}

#[test]
fn edmd_on_the_gpu_matches_the_cpu_run() {
    if !have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut metrics = Vec::new();
    for device in ["cpu", "gpu"] {
        let run = dir.path().join(device);
        let o = bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--raw",
            "20000",
            "--rbf",
            "30",
            "--n-val",
            "12",
            "--steps",
            "20",
            "--device",
            device,
            "--output-dir",
            p(&run),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        metrics.push(read_json(&run.join("metrics.json")));
    }
    let (c, g) = (&metrics[0], &metrics[1]);
    assert_eq!(c["n_samples"], g["n_samples"]);
    assert!(
        g["device"].as_str().unwrap().starts_with("gpu"),
        "{}",
        g["device"]
    );
    // The GPU's f32 flow map (~4e-7 of the box) against f64: the models agree to well
    // within their own error. (Not compared: ρ(A), an eigenvalue that may live in
    // directions the samples barely see, where any perturbation of the targets moves A.)
    assert_eq!(c["rank"], g["rank"]);
    let train = |m: &serde_json::Value| m["train_state_mse"].as_f64().unwrap();
    assert!(
        (train(c) - train(g)).abs() <= 0.05 * train(c),
        "{} vs {}",
        train(c),
        train(g)
    );
    let mae =
        |m: &serde_json::Value, k: usize| m["mae"]["reencode"]["mean"][20][k].as_f64().unwrap();
    for k in 0..2 {
        let (a, b) = (mae(c, k), mae(g, k));
        assert!((a - b).abs() <= 0.05 * a + 1e-6, "MAE[{k}] cpu {a} gpu {b}");
    }
}

#[test]
fn gpu_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s.csv");
    let o = bkde(&[
        "sample",
        "--system",
        "pendulum",
        "--raw",
        "100",
        "--device",
        "gpu",
        "--adapter",
        "no-such-card",
        "--output",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no GPU adapter"), "{}", stderr(&o));
    assert!(!out.exists());
    if have_gpu() {
        // Across 2^32 the GPU's 64-bit indices sample; past the CPU's 2^53, on neither.
        let sample_from = |start: &str| {
            bkde(&[
                "sample",
                "--system",
                "pendulum",
                "--raw",
                "100",
                "--start",
                start,
                "--device",
                "gpu",
                "--output",
                p(&out),
            ])
        };
        let o = sample_from("4294967290");
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::remove_file(&out).unwrap();
        let o = sample_from("9007199254740990");
        assert_eq!(o.status.code(), Some(1));
        assert!(stderr(&o).contains("2^53"), "{}", stderr(&o));
        assert!(!out.exists());
    }
}

/// On a GPU each Gram row is read against the FMA peak of its own accumulator, measured in
/// the same run: `of_peak` is that ratio.
#[test]
fn gpu_bench_reads_the_gram_against_its_accumulators_peak() {
    if !have_gpu() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let o = bkde(&[
        "bench",
        "--device",
        "gpu",
        "--no-cpu",
        "--no-train",
        "--solver",
        "gram",
        "--sizes",
        "500",
        "--min-seconds",
        "0",
        "--only",
        "fma_peak,gram_stored_m106",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("of peak"), "{}", stdout(&o));
    let rows = read_json(&out)["results"].as_array().unwrap().clone();
    let peak = |k: &str| {
        rows.iter()
            .find(|r| r["kernel"] == k)
            .map(|r| r["throughput"].as_f64().unwrap())
    };
    let grams: Vec<_> = rows
        .iter()
        .filter(|r| r["kernel"] == "gram_stored_m106")
        .collect();
    assert!(!grams.is_empty(), "{rows:?}");
    for r in grams {
        let device = r["device"].as_str().unwrap();
        // The df64 rows sum in double-f32; the f64 and "f32 rows" ones in f64.
        let acc = if device.contains("df64") {
            "fma_peak_df64"
        } else {
            "fma_peak_f64"
        };
        let expected = r["throughput"].as_f64().unwrap() / peak(acc).unwrap();
        let got = r["of_peak"].as_f64().unwrap();
        assert!(
            (got - expected).abs() <= 1e-12 * expected && got > 0.0,
            "{r}"
        );
    }
}

#[test]
fn bench_prints_and_writes_the_throughput_table() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let o = bkde(&[
        "bench",
        "--device",
        "cpu",
        "--sizes",
        "1e3,2000",
        "--min-seconds",
        "0",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    assert!(s.contains("halton_6d") && s.contains("GFLOP/s"), "{s}");
    let report = read_json(&out);
    let rows = report["results"].as_array().unwrap();
    // 2 sizes x (Halton points and the three randomised samplers' points, sampling, four
    // flows — cable3 and the pendulum, built-in and as system files —, the streamed QMC Gram, per RBF width the Gram and QR reductions of
    // lifted and of stored rows, and the Gram sums of polynomials and of two switch unions) on
    // the CPU, the two solves and a merge of two shards' factors
    // per width once, and a
    // training epoch and a variable-projection evaluation of each of the paper's two
    // shapes, and an MPC step at the pendulum and cable3 shapes: a linear model's QP and a
    // bilinear model's SQP with each prediction.
    assert_eq!(
        rows.len(),
        2 * (10 + 2 * 4 + 3) + 2 * 3 + 2 * 2 + 2 * 3,
        "{rows:?}"
    );
    let kernels: Vec<&str> = rows.iter().map(|r| r["kernel"].as_str().unwrap()).collect();
    for k in [
        "sobol_6d",
        "scrambled_halton_6d",
        "random_6d",
        "qr_rbf_m106",
        "qr_stored_m506",
        "gram_stored_m106",
        "solve_qr_m506",
        "solve_gram_m106",
        "train_epoch_table1",
        "train_epoch_table2",
        "varpro_eval_table1",
        "varpro_eval_table2",
        "mpc_step_pendulum_h20",
        "nmpc_step_cable3_h20",
        "nmpc_lifted_step_pendulum_h20",
        "mpc_step_cable3_h20",
        "qmc_gram_pendulum_m102",
        "gram_poly_m84",
        "gram_switch_m133",
        "gram_switch_integrals_m196",
    ] {
        assert!(kernels.contains(&k), "{k} missing from {kernels:?}");
    }
    for r in rows {
        assert!(r["throughput"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["device"].as_str().unwrap().starts_with("cpu"), "{r}");
    }
    assert!(report["cpu_threads"].as_u64().unwrap() >= 1);
    let bad = bkde(&["bench", "--device", "cpu", "--sizes", "0"]);
    assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
    // --only keeps the kernels whose name contains one of its parts.
    let only = dir.path().join("only.json");
    let o = bkde(&[
        "bench",
        "--device",
        "cpu",
        "--sizes",
        "1e3",
        "--min-seconds",
        "0",
        "--only",
        "halton,sample",
        "--output",
        p(&only),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let kernels: Vec<String> = read_json(&only)["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["kernel"].as_str().unwrap().to_string())
        .collect();
    // `--only` matches parts of names: "halton" takes the scrambled sequence's row too.
    assert_eq!(
        kernels,
        ["halton_6d", "scrambled_halton_6d", "sample_pendulum"],
        "{kernels:?}"
    );
    let none = bkde(&[
        "bench", "--device", "cpu", "--sizes", "1e3", "--only", "nothing",
    ]);
    assert!(!none.status.success());
    assert!(stderr(&none).contains("--only"), "{}", stderr(&none));
}

/// `bkde run` arguments for a run of a few seconds.
const QUICK_RUN: [&str; 24] = [
    "--set",
    "varpro.steps=3",
    "--set",
    "validation.horizon=30",
    "--set",
    "raw_samples=6000",
    "--set",
    "hidden=[24, 24]",
    "--set",
    "pretrain.epochs=4",
    "--set",
    "bkde.epochs=2",
    "--set",
    "edmd.rbf=20",
    "--set",
    "validation.count=8",
    "--set",
    "validation.steps=30",
    "--set",
    "batch_size=256",
    "--device",
    "cpu",
    "--preset",
    "pendulum-quick",
];

#[test]
fn run_writes_the_documented_run_directory_and_predict_reads_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&["--output-dir", p(&run)]);
    let o = bkde(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("KDE swap after epoch 4"), "{out}");
    assert!(out.contains("bkde ") && out.contains("edmd "), "{out}");

    let m = read_json(&run.join("metrics.json"));
    assert_eq!(m["status"], "complete");
    // 4 pretraining epochs, 2 B-KDE epochs, 3 variable-projection steps.
    assert_eq!(m["history"].as_array().unwrap().len(), 9);
    assert_eq!(m["history"][0]["phase"], "pretrain");
    assert_eq!(m["history"][5]["phase"], "bkde");
    assert_eq!(m["history"][8]["phase"], "varpro");
    assert_eq!(m["varpro"]["optimizer"], "lbfgs");
    assert_eq!(m["varpro"]["records"].as_array().unwrap().len(), 3);
    // The quick preset's Schur projection: every fitted method has a stable variant.
    for method in ["kde", "bkde", "edmd"] {
        let st = &m["methods"][method]["stable"];
        assert_eq!(st["method"], "schur", "{method}");
        assert!(
            st["rho_after"].as_f64().unwrap() <= 1.0 + 1e-3,
            "{method}: {st}"
        );
        assert_eq!(st["mae"]["linear"]["mean"].as_array().unwrap().len(), 31);
    }
    assert_eq!(m["equilibrium"]["state"], serde_json::json!([0.0, 0.0]));
    assert!(out.contains("equilib."), "{out}");
    let before = m["swap"]["state_mse_before"].as_f64().unwrap();
    let after = m["swap"]["state_mse_after"].as_f64().unwrap();
    assert!(after < before, "{before} -> {after}");
    for method in ["pretrain", "kde", "bkde", "edmd"] {
        let x = &m["methods"][method];
        assert!(x["spectral_radius"].as_f64().is_some(), "{method}");
        assert_eq!(x["mae"]["reencode"]["mean"].as_array().unwrap().len(), 31);
        assert_eq!(x["mae"]["linear"]["std"][30].as_array().unwrap().len(), 2);
    }
    assert!(m["timings"]["pretrain_epoch_mean_s"].as_f64().unwrap() > 0.0);
    assert!(m["device"]["train"].as_str().unwrap().contains("native"));
    // The resolved configuration is a valid --config file that reproduces itself.
    let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(cfg.contains("raw_samples = 6000"), "{cfg}");
    let o2 = bkde(&[
        "run",
        "--config",
        p(&run.join("config.toml")),
        "--print-config",
    ]);
    assert!(o2.status.success(), "{}", stderr(&o2));
    assert_eq!(stdout(&o2), cfg);
    for f in [
        "model/encoder.bpk",
        "model/A.npy",
        "model/model.json",
        "A_pretrain.npy",
        "A_edmd.npy",
        "mae_kde_linear.csv",
        "A_kde_stable.npy",
        "mae_bkde_stable_linear.csv",
        "mae_equilibrium.csv",
        "validation_initial_states.csv",
        "figures/fig6_mae.png",
        "figures/fig7_linear_rollouts.png",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }

    // predict: from the run's own validation states, twice, identical.
    let pred = dir.path().join("pred.csv");
    let pred2 = dir.path().join("pred2.csv");
    for (model, file) in [(run.clone(), &pred), (run.join("model"), &pred2)] {
        let o = bkde(&[
            "predict",
            "--model",
            p(&model),
            "--input",
            p(&run.join("validation_initial_states.csv")),
            "--steps",
            "30",
            "--output",
            p(file),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let text = std::fs::read_to_string(&pred).unwrap();
    assert_eq!(text, std::fs::read_to_string(&pred2).unwrap());
    assert_eq!(text.lines().next(), Some("traj,step,theta,theta_dot"));
    assert_eq!(text.lines().count(), 1 + 8 * 31);

    // The quick preset's Schur projection of the kept A is saved beside it: --stable rolls
    // it out, and it is the run's own stable variant, bit for bit.
    let info = read_json(&run.join("model/model.json"));
    assert_eq!(info["stable"]["method"], "schur");
    let stable_out = dir.path().join("stable.csv");
    let o = bkde(&[
        "predict",
        "--model",
        p(&run),
        "--input",
        p(&run.join("validation_initial_states.csv")),
        "--steps",
        "30",
        "--rollout",
        "linear",
        "--stable",
        "--output",
        p(&stable_out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("(stable A, schur"), "{}", stdout(&o));
    assert_eq!(
        std::fs::read(run.join("model/A_stable.npy")).unwrap(),
        std::fs::read(run.join("A_bkde_stable.npy")).unwrap()
    );

    // --init-model: B-KDE again from the saved encoder, no pretraining. Its swap solves
    // the same least-squares problem on the same encoder: the kept model's A_KDE.
    let again = dir.path().join("again");
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&[
        "--set",
        "pretrain.epochs=0",
        "--set",
        "bkde.epochs=0",
        "--set",
        "rekde.at=[]",
        "--set",
        "stabilize.method=none",
        "--init-model",
        p(&run),
        "--output-dir",
        p(&again),
    ]);
    let o = bkde(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    // Without stabilize the model has no stable A, and --stable says so.
    assert!(!again.join("model/A_stable.npy").exists());
    let none = dir.path().join("none.csv");
    fails(
        &[
            "predict",
            "--model",
            p(&again),
            "--input",
            p(&run.join("validation_initial_states.csv")),
            "--steps",
            "3",
            "--stable",
            "--output",
            p(&none),
        ],
        "has no stable A",
        &none,
    );
    let m2 = read_json(&again.join("metrics.json"));
    let kept = m["methods"]["bkde"]["train_state_mse"].as_f64().unwrap();
    let swap = m2["swap"]["state_mse_after"].as_f64().unwrap();
    assert!((swap - kept).abs() <= 1e-6 * kept, "{swap:e} vs {kept:e}");
    assert_eq!(m2["history"].as_array().unwrap().len(), 3);
    // A fresh network needs pretraining; a starting model must fit the configuration.
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&["--set", "pretrain.epochs=0"]);
    let bad = dir.path().join("bad");
    args.extend_from_slice(&["--output-dir", p(&bad)]);
    fails(&args, "pretrain.epochs", &bad);
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&[
        "--set",
        "hidden=[8, 8]",
        "--init-model",
        p(&run),
        "--output-dir",
        p(&bad),
    ]);
    fails(&args, "the starting model is 2 -> [24, 24]", &bad);
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&[
        "--set",
        "system=\"cable3\"",
        "--init-model",
        p(&run),
        "--output-dir",
        p(&bad),
    ]);
    fails(&args, "is a pendulum model", &bad);
}

#[test]
fn run_and_predict_reject_bad_input_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let r = p(&run);
    fails(
        &["run", "--preset", "nope", "--output-dir", r],
        "preset",
        &run,
    );
    fails(
        &["run", "--set", "pretrain.lr=0", "--output-dir", r],
        "pretrain.lr",
        &run,
    );
    fails(
        &["run", "--set", "pretrain.epoch=3", "--output-dir", r],
        "unknown field",
        &run,
    );
    fails(
        &["run", "--set", "hidden=[0]", "--output-dir", r],
        "hidden layer width",
        &run,
    );
    // Halton index 0 is the box corner, outside the energy region: no sample at all.
    fails(
        &[
            "run",
            "--set",
            "raw_samples=1",
            "--device",
            "cpu",
            "--output-dir",
            r,
        ],
        "energy region",
        &run,
    );
    let bad_toml = dir.path().join("bad.toml");
    std::fs::write(&bad_toml, "pretrain = [").unwrap();
    fails(
        &["run", "--config", p(&bad_toml), "--output-dir", r],
        "config file",
        &run,
    );
    fails(
        &[
            "predict",
            "--model",
            p(dir.path()),
            "--input",
            "x.csv",
            "--steps",
            "3",
            "-o",
            "y.csv",
        ],
        "model.json",
        &dir.path().join("y.csv"),
    );
}

#[test]
fn a_run_stopped_by_a_guard_fails_but_keeps_what_it_measured() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&["--set", "pretrain.lr=1e30", "--output-dir", p(&run)]);
    let o = bkde(&args);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("non-finite loss"), "{}", stderr(&o));
    let m = read_json(&run.join("metrics.json"));
    assert_eq!(m["status"], "failed");
    assert!(run.join("model/encoder.bpk").is_file());
}

// ---- Reliability: every item of the issue, as a user meets it. ----

/// `bkde run` with [`QUICK_RUN`], `extra` arguments and `--output-dir dir`.
fn quick_run(dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--output-dir", p(dir)]);
    bkde(&args)
}

fn bkde_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_bkde"));
    cmd.args(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("the bkde binary runs")
}

/// The arguments of a small EDMD run directory at `dir` (a second or less).
fn tiny_edmd(dir: &Path, rbf: &str) -> Vec<String> {
    let args = [
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "3000",
        "--rbf",
        rbf,
        "--n-val",
        "4",
        "--steps",
        "5",
        "--output-dir",
        p(dir),
    ];
    args.iter().map(|s| s.to_string()).collect()
}

fn args_of(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn killed(o: &Output) -> bool {
    use std::os::unix::process::ExitStatusExt;
    o.status.signal() == Some(9)
}

/// Names in `dir` that start with `.` (staging and set-aside leftovers).
fn hidden_in(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

#[test]
fn replacing_a_run_survives_a_kill_at_every_step() {
    let dir = tempfile::tempdir().unwrap();
    let w1 = dir.path().join("w1");
    let first = tiny_edmd(&w1, "5");
    assert!(bkde(&args_of(&first)).status.success());
    let old = std::fs::read_to_string(w1.join("metrics.json")).unwrap();
    let second = tiny_edmd(&w1, "6");
    let fault = |point: &str| {
        let o = bkde_env(&args_of(&second), &[("BKDE_TEST_FAULT", point)]);
        assert!(killed(&o), "{point}: {:?} {}", o.status, stderr(&o));
    };

    // Killed with the new run complete but not committed: the old run is untouched.
    fault("kill-before-commit");
    assert_eq!(
        std::fs::read_to_string(w1.join("metrics.json")).unwrap(),
        old
    );
    assert_eq!(
        hidden_in(dir.path()).len(),
        1,
        "the dead run's staging directory"
    );

    // Killed right after the atomic exchange: w1 is the new run, whole.
    fault("kill-after-exchange");
    let new = std::fs::read_to_string(w1.join("metrics.json")).unwrap();
    assert_ne!(new, old);
    assert!(w1.join(".bkde-run").is_file() && w1.join("A.npy").is_file());

    // Where the file system cannot exchange: killed between setting the old run aside and
    // moving the new one in. The next run of the same destination puts it back first.
    fault("no-exchange,kill-after-aside");
    assert!(!w1.exists());
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--raw",
        "3000",
        "--rbf",
        "0",
        "--output-dir",
        p(&w1),
    ]);
    assert!(
        !o.status.success(),
        "--rbf 0 is refused after the destination is checked"
    );
    assert_eq!(
        std::fs::read_to_string(w1.join("metrics.json")).unwrap(),
        new
    );
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );

    // And the rename-aside path completes normally too.
    let o = bkde_env(&args_of(&second), &[("BKDE_TEST_FAULT", "no-exchange")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(hidden_in(dir.path()).is_empty());
}

#[test]
fn an_interrupted_run_removes_what_it_staged() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    // Far longer than the test waits.
    args.extend_from_slice(&["--set", "pretrain.epochs=100000", "--output-dir", p(&run)]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(&args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let staged = dir.path().join(format!(".r.partial-{}", child.id()));
    let t = std::time::Instant::now();
    while !staged.is_dir() {
        assert!(
            t.elapsed().as_secs() < 300,
            "the run never staged {}",
            staged.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    // SAFETY: kill only sends a signal to the child's PID.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let t = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed().as_secs() > 300 {
            let _ = child.kill();
            panic!("SIGINT did not stop the run");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(err.contains("removed the unfinished outputs"), "{err}");
    assert!(!run.exists());
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );
}

#[test]
fn a_dead_runs_staging_is_removed_and_a_live_ones_kept() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e");
    let mut child = Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let stale = dir.path().join(format!(".e.partial-{dead}"));
    let live = dir
        .path()
        .join(format!(".e.partial-{}", std::process::id()));
    std::fs::create_dir_all(stale.join("figures")).unwrap();
    std::fs::create_dir(&live).unwrap();
    let o = bkde(&args_of(&tiny_edmd(&out, "5")));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stale.exists());
    assert!(live.exists());
}

#[test]
fn a_failed_run_never_replaces_a_complete_one() {
    let dir = tempfile::tempdir().unwrap();
    let r1 = dir.path().join("r1");
    assert!(quick_run(&r1, &[]).status.success());
    let good = std::fs::read(r1.join("model/A.npy")).unwrap();
    let o = quick_run(&r1, &["--set", "pretrain.lr=1e30"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("was kept"), "{}", stderr(&o));
    assert_eq!(std::fs::read(r1.join("model/A.npy")).unwrap(), good);
    assert_eq!(read_json(&r1.join("metrics.json"))["status"], "complete");
    let failed = dir.path().join("r1.failed");
    assert_eq!(read_json(&failed.join("metrics.json"))["status"], "failed");

    // predict refuses the failed run's model unless asked.
    let pred = dir.path().join("pred.csv");
    let x0 = r1.join("validation_initial_states.csv");
    let predict = |model: &Path, extra: &[&str]| {
        let mut a = vec![
            "predict",
            "--model",
            p(model),
            "--input",
            p(&x0),
            "--steps",
            "3",
            "-o",
            p(&pred),
        ];
        a.extend_from_slice(extra);
        bkde(&a)
    };
    fails(
        &[
            "predict",
            "--model",
            p(&failed),
            "--input",
            p(&x0),
            "--steps",
            "3",
            "-o",
            p(&pred),
        ],
        "--allow-failed",
        &pred,
    );
    let o = predict(&failed, &["--allow-failed"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("failed run"), "{}", stderr(&o));
    assert!(predict(&r1, &[]).status.success());
}

#[test]
fn foreign_directories_and_bad_destinations_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("d");
    std::fs::create_dir(&d).unwrap();
    std::fs::write(d.join("metrics.json"), "{}").unwrap();
    std::fs::write(d.join("notes.txt"), "x").unwrap();
    let o = bkde(&args_of(&tiny_edmd(&d, "5")));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no .bkde-run marker"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(d.join("notes.txt")).unwrap(), "x");

    // The full cable3 experiment (hours) with a destination that is a file, or a foreign
    // directory: refused before any work, so the command ends at all (a refusal after the
    // work would run into the per-test limit), with the reason and no output.
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    for (dest, message) in [(&file, "not a file"), (&d, "no .bkde-run marker")] {
        let o = bkde(&[
            "run",
            "--preset",
            "cable3",
            "--device",
            "cpu",
            "--output-dir",
            p(dest),
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(message), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "x");
    assert!(hidden_in(dir.path()).is_empty());
}

#[test]
fn predict_refuses_outputs_inside_the_model_and_checks_model_json() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    assert!(quick_run(&base, &[]).status.success());
    let a_npy = base.join("model/A.npy");
    let good = std::fs::read(&a_npy).unwrap();
    let x0 = base.join("validation_initial_states.csv");
    for (model, out) in [
        (base.join("model"), a_npy.clone()),
        (base.clone(), base.join("model/pred.csv")),
        (base.clone(), base.join("pred.csv")),
    ] {
        let o = bkde(&[
            "predict",
            "--model",
            p(&model),
            "--input",
            p(&x0),
            "--steps",
            "2",
            "-o",
            p(&out),
        ]);
        assert!(!o.status.success(), "{}", out.display());
        assert!(
            stderr(&o).contains("inside the model's directory"),
            "{}",
            stderr(&o)
        );
    }
    assert_eq!(std::fs::read(&a_npy).unwrap(), good);

    // model.json: corrupt, or edited to another system; the encoder corrupt. Each error
    // names the file and none says "training".
    let info_path = base.join("model/model.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    let bpk = base.join("model/encoder.bpk");
    let record = std::fs::read(&bpk).unwrap();
    let out = dir.path().join("p.csv");
    let cable = info.replace("\"pendulum\"", "\"cable3\"");
    assert_ne!(cable, info);
    let theta = info.replace("\"theta\"", "\"phi\"");
    for (file, contents, message) in [
        (&info_path, b"{\"format\": ".to_vec(), "model.json"),
        (&info_path, cable.into_bytes(), "model.json: state names"),
        (&info_path, theta.into_bytes(), "model.json: state names"),
        (&bpk, b"garbage".to_vec(), "encoder.bpk"),
    ] {
        std::fs::write(file, &contents).unwrap();
        let o = bkde(&[
            "predict",
            "--model",
            p(&base),
            "--input",
            p(&x0),
            "--steps",
            "2",
            "-o",
            p(&out),
        ]);
        assert!(!o.status.success());
        let e = stderr(&o);
        assert!(
            e.contains(message) && !e.contains("training"),
            "{message}: {e}"
        );
        std::fs::write(&info_path, &info).unwrap();
        std::fs::write(&bpk, &record).unwrap();
    }
    assert!(!out.exists());
}

#[test]
fn under_determined_fits_warn_and_too_few_samples_fail() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    let o = quick_run(&run, &["--set", "raw_samples=10"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("under-determined fit"),
        "{}",
        stderr(&o)
    );
    let m = read_json(&run.join("metrics.json"));
    let w = m["warnings"].as_array().unwrap();
    assert!(
        w.iter()
            .any(|w| w.as_str().unwrap().contains("7 samples for 26")),
        "{w:?}"
    );
    assert!(m["swap"]["warnings"][0].as_str().is_some());
    // Two samples for a 2-state system: refused before training.
    let o = quick_run(&run, &["--set", "raw_samples=4"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("needs at the very least"),
        "{}",
        stderr(&o)
    );
    // The complete run above is still there.
    assert_eq!(read_json(&run.join("metrics.json"))["status"], "complete");
}

#[test]
fn steps_follow_one_rule_and_long_outputs_stream_or_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let x0 = dir.path().join("x0.csv");
    std::fs::write(&x0, "theta,theta_dot\n0.5,0\n-1,0.5\n").unwrap();
    let out = dir.path().join("t.csv");
    let x = p(&x0);
    let o = p(&out);
    for args in [
        vec![
            "simulate", "--system", "pendulum", "-i", x, "--steps", "0", "-o", o,
        ],
        vec!["predict", "--model", x, "-i", x, "--steps", "0", "-o", o],
        vec![
            "edmd",
            "--system",
            "pendulum",
            "--steps",
            "0",
            "--output-dir",
            o,
        ],
    ] {
        fails(&args, "at least 1", &out);
    }
    // A horizon whose CSV cannot fit on the disk: refused at once, nothing allocated.
    fails(
        &[
            "simulate",
            "--system",
            "pendulum",
            "-i",
            x,
            "--steps",
            "1000000000000",
            "-o",
            o,
        ],
        "the file system has",
        &out,
    );
    // Long horizons stream: 2 x 200001 rows, identical to the in-memory trajectories' rows.
    let s = bkde(&[
        "simulate", "--system", "pendulum", "-i", x, "--steps", "200000", "-o", o,
    ]);
    assert!(s.status.success(), "{}", stderr(&s));
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text.lines().count(), 1 + 2 * 200_001);
    assert!(text
        .lines()
        .nth(200_002)
        .unwrap()
        .starts_with("1,0,-1.0,0.5"));
}

#[test]
fn messages_are_worded_once_and_gpu_choices_are_said() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.csv");
    let o = bkde(&[
        "simulate",
        "--system",
        "pendulum",
        "-i",
        p(&missing),
        "--steps",
        "2",
        "-o",
        p(&dir.path().join("t.csv")),
    ]);
    let e = stderr(&o);
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");
    let help = stdout(&bkde(&["run", "--help"]));
    assert!(
        help.contains("pendulum-quick: A pendulum run of seconds on a CPU"),
        "{help}"
    );
    if have_gpu() {
        // Without a runtime directory Mesa's software adapter complained twice; with
        // --device gpu the chosen adapter is said, and a software one is called that.
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_bkde"));
        cmd.args([
            "sample", "--system", "pendulum", "--raw", "1000", "--device", "gpu", "-o",
        ])
        .arg(dir.path().join("s.csv"))
        .env_remove("XDG_RUNTIME_DIR");
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let e = stderr(&o);
        assert!(!e.contains("XDG_RUNTIME_DIR"), "{e}");
        assert!(e.contains("GPU adapter: ") && e.contains(" backend"), "{e}");
        if common::gpu().is_some_and(|g| g.summary().software) {
            assert!(e.contains("is a software adapter"), "{e}");
        }
    }
}

#[test]
fn a_validation_horizon_too_long_for_memory_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e");
    // 259 trajectories x 1e12 states: no allocation, no abort, a message.
    fails(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--raw",
            "3000",
            "--rbf",
            "5",
            "--steps",
            "1000000000000",
            "--output-dir",
            p(&out),
        ],
        "do not fit in memory",
        &out,
    );
}

#[test]
fn fit_inputs_control_and_predict_with_inputs_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    assert!(quick_run(&base, &[]).status.success());
    let fit = dir.path().join("fit");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&base),
        "--raw",
        "3000",
        "--edmd-centres",
        "10",
        "--varpro-steps",
        "2",
        "--n-val",
        "4",
        "--steps",
        "5",
        "--output-dir",
        p(&fit),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("pairs over state x input"),
        "{}",
        stdout(&o)
    );
    let m = read_json(&fit.join("metrics.json"));
    assert_eq!(m["input_names"], serde_json::json!(["torque"]));
    for method in ["kde", "bkde", "edmd"] {
        assert_eq!(m["methods"][method]["fit"]["n_inputs"], 1, "{method}");
        assert_eq!(
            m["methods"][method]["mae"]["reencode"]["mean"]
                .as_array()
                .unwrap()
                .len(),
            6
        );
        assert!(fit.join(format!("B_{method}.npy")).is_file());
    }
    for f in [
        "model/B.npy",
        "model/A.npy",
        "model/encoder.bpk",
        "fig_inputs_mae.png",
    ] {
        assert!(fit.join(f).is_file(), "{f} missing");
    }
    let info = read_json(&fit.join("model/model.json"));
    assert_eq!(info["inputs"]["names"], serde_json::json!(["torque"]));

    // Too few pairs over state x input: below d + p + 1 an error that leaves nothing;
    // fewer than the regressors (this model's 26 observables + 1 input) a warning, as for
    // edmd and run.
    let few = |extra: &[&str], out: &Path| {
        let mut a = vec![
            "fit-inputs",
            "--model",
            p(&base),
            "--varpro-steps",
            "0",
            "--edmd-centres",
            "0",
            "--n-val",
            "2",
            "--steps",
            "3",
            "--output-dir",
            p(out),
        ];
        a.extend_from_slice(extra);
        bkde(&a)
    };
    let one = dir.path().join("one");
    let o = few(&["--accepted", "1"], &one);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("needs at the very least"),
        "{}",
        stderr(&o)
    );
    assert!(!one.exists());
    let under = dir.path().join("under");
    let o = few(&["--raw", "40"], &under);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("under-determined fit")
            && stderr(&o).contains("27 regressors (26 observables and 1 input)"),
        "{}",
        stderr(&o)
    );

    // control: the CSV, its figure and the baseline's CSV; inputs inside the box.
    let out = dir.path().join("loop.csv");
    let o = bkde(&[
        "control",
        "--model",
        p(&fit),
        "--x0",
        "0,0",
        "--target",
        "0.5,0",
        "--steps",
        "6",
        "--horizon",
        "10",
        "--baseline",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("linearised at target"),
        "{}",
        stdout(&o)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "t,theta,theta_dot,torque,target_theta,target_theta_dot,solve_ms,prediction_error"
    );
    assert_eq!(lines.len(), 8);
    for l in &lines[1..7] {
        let u: f64 = l.split(',').nth(3).unwrap().parse().unwrap();
        assert!(u.abs() <= 10.0, "{l}");
    }
    assert!(out.with_extension("png").is_file());
    assert!(dir.path().join("loop_linearised.csv").is_file());
    // The figure was staged under a name keeping its extension and committed with the CSVs:
    // a whole PNG, and nothing staged left behind.
    let png = std::fs::read(out.with_extension("png")).unwrap();
    assert!(png.len() > 1000 && png.starts_with(b"\x89PNG\r\n\x1a\n"));
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );

    // control never writes into the model's run, nor two outputs into one file, nor a figure
    // that is not a PNG: refused before the run, nothing touched.
    let metrics_before = std::fs::read(fit.join("metrics.json")).unwrap();
    let model_before = std::fs::read(fit.join("model/model.json")).unwrap();
    let ctl = |extra: &[&str]| {
        let mut a = vec![
            "control",
            "--model",
            p(&fit),
            "--x0",
            "0,0",
            "--target",
            "0.5,0",
            "--steps",
            "3",
            "--horizon",
            "5",
            "--baseline",
        ];
        a.extend_from_slice(extra);
        bkde(&a)
    };
    let into_model = fit.join("model").join("model.json");
    let into_run = fit.join("metrics.json");
    let same = dir.path().join("same.png");
    let elsewhere = dir.path().join("c.csv");
    for (extra, says) in [
        (
            vec!["--output", p(&into_model)],
            "inside the model's directory",
        ),
        (
            vec!["--output", p(&into_run)],
            "inside the model's directory",
        ),
        (
            vec!["--output", p(&elsewhere), "--plot", p(&into_run)],
            "inside the model's directory",
        ),
        (
            vec!["--output", p(&same), "--plot", p(&same)],
            "the same file as --output",
        ),
        (
            vec!["--output", p(&elsewhere), "--plot", "x.csv"],
            "must be a .png file",
        ),
    ] {
        let o = ctl(&extra);
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
        assert!(
            !same.exists() && !elsewhere.exists(),
            "{extra:?} wrote an output"
        );
    }
    assert_eq!(
        std::fs::read(fit.join("metrics.json")).unwrap(),
        metrics_before
    );
    assert_eq!(
        std::fs::read(fit.join("model/model.json")).unwrap(),
        model_before
    );

    // A closed loop or a condensed horizon larger than the machine's memory is refused
    // before the work (it aborted on an 80 GB allocation, or grew past 18 GB).
    for (steps, horizon, says) in [
        ("10000000000", "5", "a closed loop of 10000000000 steps"),
        (
            "3",
            "10000000",
            "the condensed MPC problem of horizon 10000000",
        ),
    ] {
        let o = bkde(&[
            "control",
            "--model",
            p(&fit),
            "--x0",
            "0,0",
            "--target",
            "0.5,0",
            "--steps",
            steps,
            "--horizon",
            horizon,
            "--output",
            p(&elsewhere),
        ]);
        assert!(!o.status.success(), "{steps} x {horizon} succeeded");
        let e = stderr(&o);
        assert!(
            e.contains(says) && e.contains("do not fit in memory"),
            "{e}"
        );
        assert!(!e.contains("panicked"), "{e}");
        assert!(!elsewhere.exists());
    }

    // An input box no figure or fit can use (±1e308, finite) is refused when the model is
    // loaded, as is an input bound past 1e12 on the command line.
    let tampered = dir.path().join("tampered");
    std::fs::create_dir(&tampered).unwrap();
    for f in std::fs::read_dir(fit.join("model")).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, tampered.join(f.file_name().unwrap())).unwrap();
    }
    let mut info = read_json(&tampered.join("model.json"));
    info["inputs"]["bounds"][0] = serde_json::json!({ "lo": -1e308, "hi": 1e308 });
    std::fs::write(tampered.join("model.json"), info.to_string()).unwrap();
    let o = bkde(&[
        "control",
        "--model",
        p(&tampered),
        "--x0",
        "0,0",
        "--target",
        "0.5,0",
        "--steps",
        "3",
        "--output",
        p(&elsewhere),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("reaches past"), "{}", stderr(&o));
    assert!(!elsewhere.exists());
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--u-max",
        "1e300",
        "--output-dir",
        p(&dir.path().join("u")),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("u_max"), "{}", stderr(&o));

    // control's clear errors: a model without inputs, wrong state counts, bad weights.
    let o = bkde(&[
        "control",
        "--model",
        p(&base),
        "--x0",
        "0,0",
        "--target",
        "1,0",
        "--steps",
        "3",
        "--output",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("without inputs"), "{}", stderr(&o));
    let o = bkde(&[
        "control",
        "--model",
        p(&fit),
        "--x0",
        "0",
        "--target",
        "1,0",
        "--steps",
        "3",
        "--output",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("expected 2 values each"),
        "{}",
        stderr(&o)
    );
    let o = bkde(&[
        "control",
        "--model",
        p(&fit),
        "--x0",
        "0,0",
        "--target",
        "1,0",
        "--steps",
        "3",
        "--r",
        "0",
        "--output",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("r"), "{}", stderr(&o));

    // predict with an input sequence; wrong columns, wrong row counts, bad values.
    let x0 = fit.join("x0.csv");
    let x0 = dir.path().join(x0.file_name().unwrap());
    std::fs::write(&x0, "theta,theta_dot\n0.1,0\n-0.5,0.2\n").unwrap();
    let seq = dir.path().join("seq.csv");
    std::fs::write(&seq, "torque\n1\n-2\n3\n").unwrap();
    let pred = dir.path().join("pred.csv");
    let predict = |seq: &Path, steps: &str, model: &Path| {
        bkde(&[
            "predict",
            "--model",
            p(model),
            "--input",
            p(&x0),
            "--steps",
            steps,
            "--input-sequence",
            p(seq),
            "--output",
            p(&pred),
        ])
    };
    let o = predict(&seq, "3", &fit);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows = std::fs::read_to_string(&pred).unwrap();
    assert_eq!(rows.lines().count(), 1 + 2 * 4, "{rows}");
    let o = predict(&seq, "2", &fit);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("3 input rows"), "{}", stderr(&o));
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "force\n1\n2\n3\n").unwrap();
    let o = predict(&bad, "3", &fit);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("expected `torque`"), "{}", stderr(&o));
    std::fs::write(&bad, "torque\n1\nnope\n3\n").unwrap();
    let o = predict(&bad, "3", &fit);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not a number"), "{}", stderr(&o));
    let o = predict(&seq, "3", &base);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("has no inputs"), "{}", stderr(&o));
    let o = bkde(&[
        "predict",
        "--model",
        p(&fit),
        "--input",
        p(&x0),
        "--steps",
        "3",
        "--output",
        p(&pred),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--input-sequence"), "{}", stderr(&o));

    // A rollout under inputs that diverges is an error that writes nothing, as the
    // autonomous one (it wrote NaN and -inf lines with exit 0).
    let mut wild = String::from("torque\n");
    for k in 0..8000 {
        wild.push_str(&format!("{}\n", if k % 3 == 0 { 1e300 } else { -1e300 }));
    }
    let wild_path = dir.path().join("wild.csv");
    std::fs::write(&wild_path, wild).unwrap();
    std::fs::remove_file(&pred).unwrap();
    let o = predict(&wild_path, "8000", &fit);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("non-finite"), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("8000 of 8000 torque values lie outside the input box"),
        "{}",
        stderr(&o)
    );
    assert!(!pred.exists());
}

/// `edmd` with a polynomial dictionary and with `--select`: the dictionary and the
/// selection are in `metrics.json` and the summary; bad dictionary settings and RK8 on a
/// GPU are one-line errors that leave nothing behind.
#[test]
fn edmd_fits_polynomials_and_selects_on_held_out_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let base = |out: &Path| -> Vec<String> {
        [
            "edmd",
            "--system",
            "pendulum",
            "--raw",
            "3000",
            "--n-val",
            "4",
            "--steps",
            "5",
            "--device",
            "cpu",
            "--output-dir",
            p(out),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let poly = dir.path().join("poly");
    let mut a = base(&poly);
    a.extend(
        [
            "--dictionary",
            "legendre",
            "--degree",
            "6",
            "--integrator",
            "rk8",
        ]
        .map(String::from),
    );
    let o = bkde(&args_of(&a));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("28 observables (26 polynomials, total degree 6 (legendre))"));
    let m = read_json(&poly.join("metrics.json"));
    assert_eq!(m["dictionary"]["kind"], "polynomial");
    assert_eq!(m["dictionary"]["degree"], 6);
    assert_eq!(m["integrator"], "rk8");
    assert_eq!(m["truth_integrator"]["method"], "rk8");
    assert!(m.get("rbf").is_none() && m.get("selection").is_none());

    let sel = dir.path().join("sel");
    let mut a = base(&sel);
    a.extend(
        [
            "--select",
            "--select-degrees",
            "4,6",
            "--select-rbf",
            "20",
            "--select-rcond",
            "0",
        ]
        .map(String::from),
    );
    let o = bkde(&args_of(&a));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("selection: 3 candidates on held-out pairs"),
        "{}",
        stdout(&o)
    );
    let m = read_json(&sel.join("metrics.json"));
    let s = &m["selection"];
    assert_eq!(s["scores"].as_array().unwrap().len(), 3);
    let chosen = &s["scores"][s["chosen"].as_u64().unwrap() as usize];
    assert_eq!(chosen["dictionary"]["kind"], m["dictionary"]["kind"]);
    assert_eq!(m["rcond"], 0.0);

    // A switched system's grid holds Legendre 2 with the switch integrals 9 x 2 and 9 x 3;
    // --dictionary legendre+switch adds the union its flags describe.
    let switched = dir.path().join("switched");
    let o = bkde(&[
        "edmd",
        "--system",
        "cable3",
        "--raw",
        "40000",
        "--n-val",
        "2",
        "--steps",
        "3",
        "--device",
        "cpu",
        "--select",
        "--select-degrees",
        "2",
        "--select-rbf",
        "0",
        "--select-rcond",
        "0",
        "--dictionary",
        "legendre+switch",
        "--degree",
        "2",
        "--switch-form",
        "values",
        "--switch-times",
        "3",
        "--switch-degree",
        "0",
        "--output-dir",
        p(&switched),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("selection: 4 candidates"), "{out}");
    for label in [
        "switch integrals 9x2",
        "switch integrals 9x3",
        "switch values 3x0",
    ] {
        assert!(out.contains(label), "{label} missing: {out}");
    }

    for (extra, says) in [
        (
            &["--dictionary", "legendre", "--degree", "1"][..],
            "polynomial degree",
        ),
        (
            &["--dictionary", "chebyshev", "--degree", "65"][..],
            "polynomial degree",
        ),
        (&["--select", "--select-rcond", "2"][..], "rcond"),
        (
            &["--select", "--fit-data", "trajectories"][..],
            "--fit-data qmc",
        ),
        (&["--select", "--select-union", "11-24"][..], "DEGREE:RBFS"),
        (
            &["--dictionary", "legendre+switch", "--degree", "2"][..],
            "no switching functions",
        ),
        (
            &["--dictionary", "legendre", "--switch-degree", "2"][..],
            "only the legendre+switch dictionary has",
        ),
        (
            &["--dictionary", "legendre+switch", "--switch-form", "points"][..],
            "--switch-form",
        ),
        (
            &[
                "--dictionary",
                "legendre+rbf",
                "--degree",
                "3",
                "--rbf",
                "0",
            ][..],
            "rbf count",
        ),
    ] {
        let out = dir.path().join("bad");
        let mut a = base(&out);
        a.extend(extra.iter().map(|s| s.to_string()));
        let o = bkde(&args_of(&a));
        assert!(!o.status.success(), "{extra:?} succeeded");
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
        assert!(!out.exists(), "{extra:?} left {out:?}");
        assert!(
            hidden_in(dir.path()).is_empty(),
            "{:?}",
            hidden_in(dir.path())
        );
    }
}

/// Metrics without what varies between identical runs (times).
fn without_timings(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(m) => serde_json::Value::Object(
            m.iter()
                .filter(|(k, _)| *k != "timings" && *k != "seconds")
                .map(|(k, v)| (k.clone(), without_timings(v)))
                .collect(),
        ),
        serde_json::Value::Array(a) => {
            serde_json::Value::Array(a.iter().map(without_timings).collect())
        }
        v => v.clone(),
    }
}

/// A run's `config.toml` reproduces it: `run --config DIR/config.toml` starts from the
/// file's preset (not the default one, whose keys would fill the ones the file leaves out:
/// cable3 has no evaluation horizon beyond its validation steps, the pendulum presets
/// 1,000), and gives the same metrics apart from times and the same saved files byte for
/// byte (burn's random parameter ids are numbered before saving). Asking for another
/// preset than the file's is an error.
#[test]
fn a_runs_config_toml_reproduces_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let (first, again) = (dir.path().join("first"), dir.path().join("again"));
    let o = bkde(&[
        "run",
        "--preset",
        "cable3",
        "--device",
        "cpu",
        "--set",
        "accepted_samples=3000",
        "--set",
        "hidden=[24, 24]",
        "--set",
        "pretrain.epochs=4",
        "--set",
        "bkde.epochs=2",
        "--set",
        "rekde.at=[1]",
        "--set",
        "varpro.steps=2",
        "--set",
        "edmd.rbf=20",
        "--set",
        "validation.count=6",
        "--set",
        "validation.steps=25",
        "--set",
        "batch_size=256",
        "--output-dir",
        p(&first),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let config = first.join("config.toml");
    let o = bkde(&[
        "run",
        "--config",
        p(&config),
        "--device",
        "cpu",
        "--output-dir",
        p(&again),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (a, b) = (
        read_json(&first.join("metrics.json")),
        read_json(&again.join("metrics.json")),
    );
    assert_eq!(b["steps"], 25);
    assert_eq!(without_timings(&a), without_timings(&b));
    for f in [
        "config.toml",
        "model/encoder.bpk",
        "model/A.npy",
        "model/model.json",
    ] {
        assert_eq!(
            std::fs::read(first.join(f)).unwrap(),
            std::fs::read(again.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let other = dir.path().join("other");
    let o = bkde(&[
        "run",
        "--preset",
        "pendulum",
        "--config",
        p(&config),
        "--output-dir",
        p(&other),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("the configuration file is of preset cable3"),
        "{}",
        stderr(&o)
    );
    assert!(!other.exists());
}

/// A run directory is replaced only when it holds nothing but what bkde wrote there (its
/// marker lists every file): a user's notes, a prediction written into it, a hand-written
/// marker beside a user's files, or another run inside it stop the new run before any
/// work, naming them, and nothing is deleted. A command never writes its output over the
/// model run it reads.
#[test]
fn a_users_files_in_a_run_directory_are_never_deleted() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    let edmd = |out: &Path| bkde(&args_of(&tiny_edmd(out, "5")));
    assert!(edmd(&run).status.success());
    let marker = read_json(&run.join(".bkde-run"));
    let files: Vec<&str> = marker["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    assert!(
        files.contains(&"A.npy") && files.contains(&"metrics.json"),
        "{files:?}"
    );
    // Replacing a run of bkde's own files works.
    assert!(edmd(&run).status.success());

    let refused = |target: &Path, names: &str| {
        let o = edmd(target);
        assert!(!o.status.success(), "{} was replaced", target.display());
        let e = stderr(&o);
        assert!(e.contains(names) && e.contains("did not write"), "{e}");
    };
    std::fs::write(run.join("my_notes.txt"), "mine").unwrap();
    refused(&run, "my_notes.txt");
    assert_eq!(
        std::fs::read_to_string(run.join("my_notes.txt")).unwrap(),
        "mine"
    );
    std::fs::remove_file(run.join("my_notes.txt")).unwrap();

    // A nested run is not bkde's file of the outer run either.
    assert!(edmd(&run.join("sub")).status.success());
    refused(&run, "sub/.bkde-run");
    assert!(run.join("sub/A.npy").is_file());

    // A marker written by hand lists no file: nothing beside it is bkde's.
    let hand = dir.path().join("hand");
    std::fs::create_dir(&hand).unwrap();
    std::fs::write(
        hand.join(".bkde-run"),
        r#"{"format": "bkde-run-1", "command": "run", "status": "complete", "version": "0.1.0"}"#,
    )
    .unwrap();
    std::fs::write(hand.join("thesis.tex"), "precious").unwrap();
    refused(&hand, "thesis.tex");
    assert_eq!(
        std::fs::read_to_string(hand.join("thesis.tex")).unwrap(),
        "precious"
    );
}

/// `fit-inputs` (and `run --init-model`) never write their run over, into or around the
/// model run they read.
#[test]
fn an_output_directory_is_never_the_model_run_it_reads() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    assert!(quick_run(&base, &[]).status.success());
    let before = std::fs::read(base.join("metrics.json")).unwrap();
    for out in [base.clone(), base.join("inner"), dir.path().to_path_buf()] {
        let o = bkde(&[
            "fit-inputs",
            "--model",
            p(&base.join("model")),
            "--raw",
            "2000",
            "--n-val",
            "2",
            "--steps",
            "3",
            "--output-dir",
            p(&out),
        ]);
        assert!(!o.status.success(), "{} accepted", out.display());
        assert!(stderr(&o).contains("the model's run"), "{}", stderr(&o));
        let o = bkde(&[
            "run",
            "--init-model",
            p(&base),
            "--set",
            "pretrain.epochs=0",
            "--output-dir",
            p(&out),
        ]);
        assert!(!o.status.success(), "{} accepted", out.display());
        assert!(stderr(&o).contains("the model's run"), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(base.join("metrics.json")).unwrap(), before);
    assert!(!base.join("inner").exists());
}

/// Two runs into the same new directory at once both land (the last one wins), as when
/// the directory exists: the second used to fail after all its work with "Directory not
/// empty". Twelve pairs.
#[test]
fn concurrent_runs_into_a_new_directory_both_land() {
    let dir = tempfile::tempdir().unwrap();
    for k in 0..12 {
        let out = dir.path().join(format!("c{k}"));
        let args = tiny_edmd(&out, "5");
        let spawn = || {
            Command::new(env!("CARGO_BIN_EXE_bkde"))
                .args(&args)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        };
        let (a, b) = (spawn(), spawn());
        for child in [a, b] {
            let o = child.wait_with_output().unwrap();
            assert!(o.status.success(), "pair {k}: {}", stderr(&o));
        }
        assert!(out.join("A.npy").is_file());
    }
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );
}

/// Cheap reliability items: a 250-byte directory name stages like any other; a command
/// that fails leaves no folder it made for its output; `bench --output` is checked before
/// the benchmark; negative weights are values (`--q -1`), refused by the MPC's own check;
/// a target outside the model's box, an input reference outside the input box and a
/// target no input holds are said whether or not the baseline runs.
#[test]
fn names_folders_outputs_and_doubtful_control_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let long = dir.path().join("r".repeat(250));
    assert!(bkde(&args_of(&tiny_edmd(&long, "5"))).status.success());
    assert!(long.join("A.npy").is_file());
    assert!(bkde(&args_of(&tiny_edmd(&long, "5"))).status.success());
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );

    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        "theta,theta_dot,theta_next,theta_dot_next\n1,NaN,0,0\n",
    )
    .unwrap();
    let deep = dir.path().join("a/b/c/out");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--pairs",
        p(&bad),
        "--output-dir",
        p(&deep),
    ]);
    assert!(!o.status.success());
    assert!(
        !dir.path().join("a").exists(),
        "the folders made for the output stayed"
    );

    let o = bkde(&[
        "bench",
        "--device",
        "cpu",
        "--sizes",
        "1e3",
        "--output",
        p(&dir.path().join("missing/bench.json")),
    ]);
    assert!(!o.status.success());
    assert!(
        !stdout(&o).contains("kernel"),
        "the benchmark ran: {}",
        stdout(&o)
    );

    let base = dir.path().join("base");
    assert!(quick_run(&base, &[]).status.success());
    let fit = dir.path().join("fit");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&base),
        "--raw",
        "2000",
        "--edmd-centres",
        "0",
        "--n-val",
        "2",
        "--steps",
        "3",
        "--output-dir",
        p(&fit),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let control = |extra: &[&str]| {
        let out = dir.path().join("c.csv");
        let mut a = vec![
            "control",
            "--model",
            p(&fit),
            "--x0",
            "0,0",
            "--steps",
            "3",
            "--horizon",
            "5",
            "--output",
            p(&out),
        ];
        a.extend_from_slice(extra);
        bkde(&a)
    };
    let o = control(&["--target", "0.5,0", "--q", "-1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("finite weights >= 0"), "{}", stderr(&o));
    let o = control(&["--target", "0.5,30", "--u-ref", "50"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("the target lies outside the box"), "{e}");
    assert!(
        e.contains("the input reference lies outside the input box"),
        "{e}"
    );
    assert!(e.contains("no input holds the target at rest"), "{e}");
}

/// `control` commits its outputs together: an interrupt (SIGINT, as Ctrl-C) between two of
/// them waits for the commit, every output is the new run's, and no message claims that
/// nothing was written.
#[test]
fn an_interrupt_between_controls_outputs_lands_them_all() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    assert!(quick_run(&base, &[]).status.success());
    let fit = dir.path().join("fit");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&base),
        "--raw",
        "2000",
        "--edmd-centres",
        "0",
        "--n-val",
        "2",
        "--steps",
        "3",
        "--output-dir",
        p(&fit),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = dir.path().join("c.csv");
    let control = |target: &str, fault: &str| {
        bkde_env(
            &[
                "control",
                "--model",
                p(&fit),
                "--x0",
                "0,0",
                "--target",
                target,
                "--steps",
                "4",
                "--horizon",
                "5",
                "--baseline",
                "--output",
                p(&out),
            ],
            &[("BKDE_TEST_FAULT", fault)],
        )
    };
    assert!(control("0.3,0", "").status.success());
    let outputs = [
        out.clone(),
        dir.path().join("c_linearised.csv"),
        dir.path().join("c.png"),
    ];
    let before: Vec<Vec<u8>> = outputs.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let o = control("0.6,0", "interrupt-between-outputs");
    // The interrupt is taken once the commit is done: the process exits 130, or 0 when
    // the command finished first; either way it never says that nothing was written.
    assert!(
        matches!(o.status.code(), Some(130) | Some(0)),
        "{:?}: {}",
        o.status.code(),
        stderr(&o)
    );
    assert!(
        !stderr(&o).contains("nothing was written"),
        "{}",
        stderr(&o)
    );
    for (f, old) in outputs.iter().zip(&before) {
        assert_ne!(
            &std::fs::read(f).unwrap(),
            old,
            "{} is the old run's",
            f.display()
        );
    }
    assert!(
        hidden_in(dir.path()).is_empty(),
        "{:?}",
        hidden_in(dir.path())
    );
}

/// RK8 reaches every command that integrates: `run` (`integrator = "rk8"` in the
/// configuration, recorded in config.toml and metrics.json), `fit-inputs` and `control`
/// (`--integrator rk8`); the GPU refuses it with the way out.
#[test]
fn rk8_reaches_run_fit_inputs_and_control() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("base");
    let o = quick_run(&base, &["--set", "integrator=rk8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_json(&base.join("metrics.json"))["integrator"], "rk8");
    let config = std::fs::read_to_string(base.join("config.toml")).unwrap();
    assert!(config.contains("integrator = \"rk8\""), "{config}");
    let fit = dir.path().join("fit");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&base),
        "--device",
        "cpu",
        "--integrator",
        "rk8",
        "--raw",
        "2000",
        "--edmd-centres",
        "0",
        "--n-val",
        "2",
        "--steps",
        "3",
        "--output-dir",
        p(&fit),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_json(&fit.join("metrics.json"))["integrator"], "rk8");
    let o = bkde(&[
        "control",
        "--model",
        p(&fit),
        "--integrator",
        "rk8",
        "--x0",
        "0,0",
        "--target",
        "0.5,0",
        "--steps",
        "3",
        "--horizon",
        "5",
        "--output",
        p(&dir.path().join("c.csv")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    if have_gpu() {
        // The GPU's RK8 kernel (generated from the same tableau) takes the pairs there.
        let gpu = dir.path().join("gpu");
        let o = bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "gpu",
            "--integrator",
            "rk8",
            "--raw",
            "2000",
            "--rbf",
            "10",
            "--steps",
            "5",
            "--output-dir",
            p(&gpu),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let m = read_json(&gpu.join("metrics.json"));
        assert_eq!(m["integrator"], "rk8", "{m}");
        assert!(m["device"].as_str().unwrap().starts_with("gpu"), "{m}");
    }
}

/// `--gpu-precision`: the summary line and `metrics.json` say which precision ran; `auto`
/// is f64 on an adapter with `SHADER_F64`; an f64 request on one without it (llvmpipe's GL
/// backend, where this machine has it) fails with the alternatives named and no output.
#[test]
fn gpu_precision_is_chosen_said_and_recorded() {
    let Some(ctx) = common::gpu() else { return };
    let dir = tempfile::tempdir().unwrap();
    let run = |precision: &str| {
        let out = dir.path().join(precision);
        let o = bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "gpu",
            "--gpu-precision",
            precision,
            "--raw",
            "2000",
            "--rbf",
            "10",
            "--steps",
            "5",
            "--output-dir",
            p(&out),
        ]);
        assert!(o.status.success(), "{precision}: {}", stderr(&o));
        let m = read_json(&out.join("metrics.json"));
        (
            m["precision"].as_str().unwrap().to_string(),
            stdout(&o) + &stderr(&o),
        )
    };
    let auto = if ctx.summary().shader_f64 {
        "f64"
    } else {
        "df64"
    };
    let (got, text) = run("auto");
    assert_eq!(got, auto);
    assert!(
        text.contains(&format!("kernels in {}", &auto[auto.len() - 3..])),
        "{text}"
    );
    for precision in ["f32", "df64"] {
        let (got, text) = run(precision);
        assert_eq!(got, precision);
        assert!(text.contains("kernels in f32"), "{text}");
    }
    if ctx.summary().shader_f64 {
        assert_eq!(run("f64").0, "f64");
    }
    let out = dir.path().join("gl");
    let o = bkde_env(
        &[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "gpu",
            "--gpu-precision",
            "f64",
            "--raw",
            "2000",
            "--rbf",
            "10",
            "--output-dir",
            p(&out),
        ],
        &[("WGPU_BACKEND", "gl")],
    );
    let e = stderr(&o);
    if e.contains("no GPU adapter") || e.contains("No GPU adapter") {
        common::skip_message("skipping the f64 refusal: no GL adapter here");
        return;
    }
    assert!(!o.status.success(), "{e}");
    for part in ["SHADER_F64", "df64", "f32", "--device cpu"] {
        assert!(e.contains(part), "{part}: {e}");
    }
    assert!(!out.exists());
}

/// Output files inside any bkde run directory (one holding a `.bkde-run` marker), or below
/// one, are refused before any work, naming the run: `sample` and `simulate --output`
/// would otherwise replace `metrics.json` or `A.npy` of a run that still says `complete`.
#[test]
fn outputs_inside_another_run_are_refused_naming_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = bkde(&args_of(&tiny_edmd(&run, "5")));
    assert!(o.status.success(), "{}", stderr(&o));
    let metrics = std::fs::read(run.join("metrics.json")).unwrap();
    std::fs::create_dir(run.join("sub")).unwrap();
    for target in [run.join("metrics.json"), run.join("sub/points.csv")] {
        let o = bkde(&[
            "sample",
            "--system",
            "pendulum",
            "--raw",
            "10",
            "--output",
            p(&target),
        ]);
        assert!(!o.status.success());
        let err = stderr(&o);
        assert!(
            err.contains("inside the bkde run") && err.contains(p(&run)),
            "{err}"
        );
        let o = bkde(&[
            "simulate",
            "--system",
            "pendulum",
            "--input",
            p(&run.join("validation_initial_states.csv")),
            "--steps",
            "2",
            "--output",
            p(&target),
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("inside the bkde run"), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(run.join("metrics.json")).unwrap(), metrics);
    assert!(!run.join("sub/points.csv").exists());
    // Beside the run, not in it: written.
    let beside = dir.path().join("points.csv");
    let o = bkde(&[
        "sample",
        "--system",
        "pendulum",
        "--raw",
        "10",
        "--output",
        p(&beside),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// An interrupt after the new run landed (while the run it replaced is being removed)
/// says that the run landed and exits 0: the destination holds the complete new run and
/// nothing of the old one is left, whether the file system exchanged the two or the old
/// one was set aside first.
#[test]
fn an_interrupt_after_the_commit_says_the_run_landed() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    for point in [
        "interrupt-after-exchange",
        "no-exchange,interrupt-after-aside",
    ] {
        let first = tiny_edmd(&run, "5");
        assert!(bkde(&args_of(&first)).status.success());
        let old = std::fs::read(run.join("A.npy")).unwrap();
        let second = tiny_edmd(&run, "7");
        let o = bkde_env(&args_of(&second), &[("BKDE_TEST_FAULT", point)]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(0), "{point}: {err}");
        assert!(
            err.contains("landed") && !err.contains("nothing was written"),
            "{point}: {err}"
        );
        assert_ne!(std::fs::read(run.join("A.npy")).unwrap(), old, "{point}");
        assert!(run.join(".bkde-run").is_file(), "{point}");
        assert!(
            hidden_in(dir.path()).is_empty(),
            "{point}: {:?}",
            hidden_in(dir.path())
        );
    }
}

/// `--threads` is bounded: 0 and 100,000 (which took minutes to start a pool) are refused
/// before any work, naming the range; 1 runs.
#[test]
fn threads_out_of_range_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.csv");
    for n in ["0", "100000"] {
        let o = bkde(&[
            "--threads",
            n,
            "sample",
            "--system",
            "pendulum",
            "--raw",
            "10",
            "--output",
            p(&out),
        ]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("--threads must be between 1 and"),
            "{}",
            stderr(&o)
        );
        assert!(!out.exists());
    }
    let o = bkde(&[
        "--threads",
        "1",
        "sample",
        "--system",
        "pendulum",
        "--raw",
        "10",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// Sizes a user sets go through a memory check before their allocation: each is an error
/// that names what does not fit (rc 1, no output), where it aborted (rc 134) on the
/// allocation. The sizes are beyond any machine's memory (1e6 observables: a 128 TB
/// factor), so the test does not depend on this one's.
#[test]
fn sizes_beyond_memory_are_refused_before_the_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let edmd = |extra: &[&str]| {
        let mut args = vec!["edmd", "--system", "pendulum", "--accepted", "2000"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--output-dir", p(&out)]);
        args.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let factor = "the least-squares factor of 1000002 observables (2000004 columns)";
    for (args, message) in [
        (edmd(&["--rbf", "1000000"]), factor),
        (edmd(&["--rbf", "1000000", "--solver", "gram"]), factor),
        (edmd(&["--select", "--select-rbf", "1000000"]), factor),
        (
            edmd(&["--rbf", "30", "--n-val", "100000000000"]),
            "100000000000 validation trajectories of ",
        ),
    ] {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        fails(&args, message, &out);
        fails(&args, "do not fit in memory (", &out);
    }
    let o = quick_run(&out, &["--set", "validation.count=1000000000000"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("1000000000000 validation trajectories")
            && stderr(&o).contains("do not fit in memory"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

/// A model of a system file carries a copy of the file, which `model.json` names: the run
/// directory predicts after it is moved and the original file is gone (the path was read
/// against the working directory). `model.json` may name only a regular `.toml` file: an
/// edit to `/etc/passwd` or a FIFO (which blocked `predict`) is refused, naming it.
#[test]
fn a_model_of_a_system_file_carries_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let system = dir.path().join("duffing.toml");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("systems/duffing.toml"),
        &system,
    )
    .unwrap();
    let run = dir.path().join("run");
    let set = format!("system={}", p(&system));
    let o = quick_run(&run, &["--set", &set]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info = read_json(&run.join("model/model.json"));
    assert_eq!(info["system"], "duffing.toml");
    assert!(run.join("model/duffing.toml").is_file());
    std::fs::remove_file(&system).unwrap();
    let moved = dir.path().join("elsewhere/run");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    std::fs::rename(&run, &moved).unwrap();
    let x0 = dir.path().join("x0.csv");
    std::fs::write(&x0, "x,v\n0.1,0.2\n").unwrap();
    let out = dir.path().join("pred.csv");
    let predict = |model: &Path| {
        bkde(&[
            "predict",
            "--model",
            p(model),
            "--input",
            p(&x0),
            "--steps",
            "5",
            "--output",
            p(&out),
        ])
    };
    let o = predict(&moved);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 7);
    std::fs::remove_file(&out).unwrap();

    let info_path = moved.join("model/model.json");
    let original = std::fs::read_to_string(&info_path).unwrap();
    let fifo = dir.path().join("fifo.toml");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    let mut names = vec!["/etc/passwd".to_string()];
    if made.is_ok_and(|s| s.success()) {
        names.push(p(&fifo).to_string());
    }
    for named in names {
        let edited = original.replace("\"duffing.toml\"", &format!("\"{named}\""));
        std::fs::write(&info_path, edited).unwrap();
        let o = predict(&moved);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains(&format!(
                "names the system file {named}, which is not a regular .toml file"
            )),
            "{named}: {}",
            stderr(&o)
        );
        assert!(!out.exists());
    }
}

/// A run directory another command wrote is not replaced without `--replace` (an `edmd`
/// over a long `bkde run` replaced it with rc 0): the error names the run's command, and
/// the run stays. A command's own runs are replaced as before.
#[test]
fn replacing_another_commands_run_needs_replace() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = quick_run(&run, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let edmd = |extra: &[&str]| {
        let mut args = vec![
            "edmd",
            "--system",
            "pendulum",
            "--accepted",
            "2000",
            "--rbf",
            "10",
            "--n-val",
            "5",
            "--output-dir",
        ];
        args.push(p(&run));
        args.extend_from_slice(extra);
        bkde(&args)
    };
    let o = edmd(&[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains(
            "holds a complete run of `bkde run`, which `bkde edmd` would replace: pass --replace"
        ),
        "{}",
        stderr(&o)
    );
    assert!(
        run.join("model/encoder.bpk").is_file(),
        "the run was touched"
    );
    let o = edmd(&["--replace"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let marker = std::fs::read_to_string(run.join(".bkde-run")).unwrap();
    assert!(
        marker.contains("\"command\": \"edmd\"") || marker.contains("\"command\":\"edmd\""),
        "{marker}"
    );
    // Its own run: replaced without the flag.
    let o = edmd(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// `bkde edmd` saves its model: `predict` rolls it out from its own validation states,
/// `fit-inputs` fits a model with inputs on its dictionary (saved as a dictionary model
/// with B), `control` closes the loop with that, and the commands that need an encoder
/// (`fit-inputs --varpro-steps`, `run --init-model`) refuse it before writing anything.
#[test]
fn an_edmd_model_is_read_by_predict_fit_inputs_and_control() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("edmd");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--dictionary",
        "legendre",
        "--degree",
        "6",
        "--angles",
        "0",
        "--raw",
        "8000",
        "--n-val",
        "6",
        "--steps",
        "20",
        "--output-dir",
        p(&run),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info = read_json(&run.join("model/model.json"));
    assert_eq!(info["observables"], "dictionary");
    assert_eq!(info["method"], "edmd");
    let desc = read_json(&run.join("model/dictionary.json"));
    assert_eq!(desc["parts"][0]["kind"], "polynomial");
    assert_eq!(desc["parts"][0]["angles"], serde_json::json!([0]));
    // The saved A is the run's.
    assert_eq!(
        std::fs::read(run.join("model/A.npy")).unwrap(),
        std::fs::read(run.join("A.npy")).unwrap()
    );

    let pred = dir.path().join("pred.csv");
    let o = bkde(&[
        "predict",
        "--model",
        p(&run),
        "--input",
        p(&run.join("validation_initial_states.csv")),
        "--steps",
        "20",
        "--output",
        p(&pred),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("edmd model of pendulum"),
        "{}",
        stdout(&o)
    );
    assert_eq!(
        std::fs::read_to_string(&pred).unwrap().lines().count(),
        1 + 6 * 21
    );

    let refused = dir.path().join("refused");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&run),
        "--varpro-steps",
        "3",
        "--output-dir",
        p(&refused),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("trains an encoder") && stderr(&o).contains("fixed dictionary"),
        "{}",
        stderr(&o)
    );
    let mut args = vec!["run"];
    args.extend_from_slice(&QUICK_RUN);
    args.extend_from_slice(&["--init-model", p(&run), "--output-dir", p(&refused)]);
    let o = bkde(&args);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("learned observables"), "{}", stderr(&o));
    assert!(
        !refused.exists(),
        "a refused command wrote its output directory"
    );

    let fit = dir.path().join("fit");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&run),
        "--raw",
        "6000",
        "--n-val",
        "4",
        "--steps",
        "10",
        "--output-dir",
        p(&fit),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info = read_json(&fit.join("model/model.json"));
    assert_eq!(info["observables"], "dictionary");
    assert_eq!(info["inputs"]["names"], serde_json::json!(["torque"]));
    assert!(fit.join("model/B.npy").is_file() && fit.join("model/dictionary_0.npy").is_file());
    // Replicates of the KDE model with inputs: each row its own seed, a spread reported;
    // of the unrandomised sequence they are refused.
    let reps = dir.path().join("replicates");
    let fit_reps = |sampler: &str| {
        bkde(&[
            "fit-inputs",
            "--model",
            p(&run),
            "--raw",
            "6000",
            "--n-val",
            "4",
            "--steps",
            "10",
            "--sampler",
            sampler,
            "--sampler-seed",
            "5",
            "--replicates",
            "3",
            "--output-dir",
            p(&reps),
        ])
    };
    let o = fit_reps("sobol");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("replicates: 3 randomisations of sobol"),
        "{}",
        stdout(&o)
    );
    let m = read_json(&reps.join("metrics.json"));
    let seeds: Vec<u64> = m["replicates"]["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [5, 6, 7]);
    let spread = m["replicates"]["a_deviation"]["mean"].as_f64().unwrap();
    assert!(spread > 0.0 && spread < 0.5, "{spread}");
    std::fs::remove_dir_all(&reps).unwrap();
    let o = fit_reps("halton");
    assert!(!o.status.success());
    assert!(stderr(&o).contains("randomised sampler"), "{}", stderr(&o));
    assert!(!reps.exists());
    // --target-error: every replicate doubled (appended to its factor) until the bound or
    // the limit; the trail in metrics.json, the KDE model replicate 0's at the last size.
    let target = dir.path().join("target");
    let o = bkde(&[
        "fit-inputs",
        "--model",
        p(&run),
        "--raw",
        "6000",
        "--n-val",
        "4",
        "--steps",
        "10",
        "--sampler",
        "sobol",
        "--target-error",
        "1e-9",
        "--target-on",
        "a",
        "--max-raw",
        "24000",
        "--output-dir",
        p(&target),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = read_json(&target.join("metrics.json"));
    let stages: Vec<u64> = m["target_error"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["raw_count"].as_u64().unwrap())
        .collect();
    assert_eq!(stages, [6000, 12000, 24000]);
    assert_eq!(m["target_error"]["reached"], false);
    assert_eq!(m["replicates"]["count"], 4);
    let values: Vec<f64> = m["target_error"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["value"].as_f64().unwrap())
        .collect();
    assert!(
        values[2] < values[0],
        "the spread of A shrinks with N: {values:?}"
    );
    assert_eq!(
        m["replicates"]["rows"][0]["n_samples"], m["n_samples"],
        "the model is replicate 0's at the N chosen"
    );
    let out = dir.path().join("loop.csv");
    let o = bkde(&[
        "control",
        "--model",
        p(&fit),
        "--x0",
        "0,0",
        "--target",
        "0.5,0",
        "--steps",
        "4",
        "--horizon",
        "8",
        "--output",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 6);
}

/// `bkde edmd --target-error` with replicates: the summary's trail, `metrics.json`'s
/// `target_error` and `replicates`, the per-step `mae_replicates.csv` (a mean and a
/// standard error per state and step, the errors positive past step 0) and the figure; a
/// target that cannot be reached within `--max-raw` stops there with a warning.
#[test]
fn edmd_target_error_writes_the_trail_the_replicates_table_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &Path, target: &str| {
        bkde(&[
            "edmd",
            "--system",
            "pendulum",
            "--device",
            "cpu",
            "--raw",
            "6000",
            "--rbf",
            "20",
            "--n-val",
            "8",
            "--steps",
            "12",
            "--sampler",
            "sobol",
            "--target-error",
            target,
            "--replicates",
            "3",
            "--max-raw",
            "24000",
            "--output-dir",
            p(out),
        ])
    };
    let out = dir.path().join("reached");
    let o = run(&out, "0.5");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("target: relative standard error"),
        "{}",
        stdout(&o)
    );
    let m = read_json(&out.join("metrics.json"));
    assert_eq!(m["target_error"]["reached"], true);
    assert_eq!(m["target_error"]["stages"].as_array().unwrap().len(), 1);
    assert_eq!(m["replicates"]["count"], 3);
    let csv = std::fs::read_to_string(out.join("mae_replicates.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "step,theta_mean,theta_se,theta_dot_mean,theta_dot_se"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 13);
    assert!(
        rows[1..]
            .iter()
            .all(|r| r[1] > 0.0 && r[2] > 0.0 && r[2] < r[1]),
        "{csv}"
    );
    assert!(
        std::fs::metadata(out.join("fig_replicates_mae.png"))
            .unwrap()
            .len()
            > 1000
    );

    let out = dir.path().join("limit");
    let o = run(&out, "1e-9");
    assert!(o.status.success(), "{}", stderr(&o));
    let m = read_json(&out.join("metrics.json"));
    let raws: Vec<u64> = m["target_error"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["raw_count"].as_u64().unwrap())
        .collect();
    assert_eq!(raws, [6_000, 12_000, 24_000]);
    assert!(
        m["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("not reached")),
        "{}",
        m["warnings"]
    );
}

/// `bkde qmc-study` at a small N: every case of the two samplers asked for, a rate for each,
/// the CSV, the figure; Monte Carlo's smooth box integrals near the `1/√N` rate and Sobol's
/// faster. A largest N below 2^10 is refused before anything is written.
#[test]
fn qmc_study_writes_the_rates_the_points_and_the_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    let o = bkde(&[
        "qmc-study",
        "--device",
        "cpu",
        "--max-n",
        "65536",
        "--replicates",
        "4",
        "--samplers",
        "random,sobol",
        "--no-fit",
        "--output-dir",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("box 2-D poly"), "{}", stdout(&o));
    let m = read_json(&out.join("metrics.json"));
    let rates = m["rates"].as_array().unwrap();
    let rate = |case: &str, sampler: &str| {
        rates
            .iter()
            .find(|r| r["case"] == case && r["sampler"] == sampler)
            .unwrap_or_else(|| panic!("no rate of {case}, {sampler}"))["slope"]
            .as_f64()
            .unwrap()
    };
    // 8 box cases and the regions with enough accepted points, per sampler.
    assert!(rates.len() >= 2 * 10, "{}", rates.len());
    // Monte Carlo: -1/2 in expectation (5 sizes of 4 replicates: a wide band); scrambled
    // Sobol on a smooth 2-D integrand: -3/2 in theory, at least -1 here.
    let mc = rate("box 2-D poly", "random");
    assert!((-0.9..-0.2).contains(&mc), "Monte Carlo's rate {mc}");
    assert!(rate("box 2-D poly", "sobol") < -1.0);
    let csv = std::fs::read_to_string(out.join("study.csv")).unwrap();
    assert!(csv.starts_with("case,sampler,n,error,mean\n") && csv.lines().count() > 40);
    assert!(out.join("study.png").metadata().unwrap().len() > 10_000);

    let bad = dir.path().join("bad");
    fails(
        &["qmc-study", "--max-n", "100", "--output-dir", p(&bad)],
        "max_n",
        &bad,
    );
}

/// `bkde edmd --shard K/N --save-factor F` on each shard, then `bkde merge` (files in any
/// order) writes the run the one-process `bkde edmd` writes: the same samples and `A` to
/// 1e-12 relative (12 RBFs at 2x spacing: a well-conditioned solve), the shards in
/// metrics.json. A shard that cannot run leaves no file; a merge that misses a shard
/// leaves no run directory.
#[test]
fn edmd_shards_merge_into_the_one_process_run() {
    let dir = tempfile::tempdir().unwrap();
    let common = [
        "--system",
        "pendulum",
        "--device",
        "cpu",
        "--raw",
        "6000",
        "--rbf",
        "12",
        "--rbf-width-factor",
        "2",
        "--n-val",
        "5",
        "--steps",
        "10",
    ];
    let file = |k: usize| dir.path().join(format!("shard{k}.bkf"));
    for k in 1..=3 {
        let shard = format!("{k}/3");
        let path = file(k);
        let mut args = vec!["--threads", "2", "edmd"];
        args.extend(common);
        args.extend(["--shard", &shard, "--save-factor", p(&path)]);
        let o = bkde(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            stdout(&o).contains(&format!("shard {k}/3: indices")),
            "{}",
            stdout(&o)
        );
    }
    let merged = dir.path().join("merged");
    let o = bkde(&[
        "merge",
        p(&file(3)),
        p(&file(1)),
        p(&file(2)),
        "--output-dir",
        p(&merged),
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("shards: 3 merged"), "{}", stdout(&o));
    let one = dir.path().join("one");
    let mut args = vec!["edmd"];
    args.extend(common);
    args.extend(["--output-dir", p(&one)]);
    let o = bkde(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let (_, _, a1) = bkde::report::read_npy(&one.join("A.npy")).unwrap();
    let (_, _, a2) = bkde::report::read_npy(&merged.join("A.npy")).unwrap();
    let scale = a1.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let d = common::max_abs_diff(&a1, &a2) / scale;
    assert!(d <= 1e-12, "A differs by {d:e}");
    let metrics = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    };
    let (m1, m2) = (metrics(&one), metrics(&merged));
    assert_eq!(m1["n_samples"], m2["n_samples"]);
    assert_eq!(m1["raw_count"], m2["raw_count"]);
    assert_eq!(m2["shards"]["count"], 3);
    assert_eq!(m2["shards"]["pieces"].as_array().unwrap().len(), 3);
    // A shard of an accepted-sample count is refused before any work: no file.
    let bad = dir.path().join("bad.bkf");
    let o = bkde(&[
        "edmd",
        "--system",
        "pendulum",
        "--accepted",
        "1000",
        "--shard",
        "1/2",
        "--save-factor",
        p(&bad),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("raw index count"), "{}", stderr(&o));
    assert!(!bad.exists());
    // Two of three shards: no run (and nothing written), but a factor file of them.
    let part = dir.path().join("part.bkf");
    let nowhere = dir.path().join("nowhere");
    let o = bkde(&[
        "merge",
        p(&file(1)),
        p(&file(2)),
        "--save-factor",
        p(&part),
        "--output-dir",
        p(&nowhere),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("shard 3 missing"), "{}", stderr(&o));
    assert!(!part.exists() && !nowhere.exists());
    let o = bkde(&["merge", p(&file(1)), p(&file(2)), "--save-factor", p(&part)]);
    assert!(o.status.success(), "{}", stderr(&o));
    // ... which merges with the third into the same run.
    let again = dir.path().join("again");
    let o = bkde(&[
        "merge",
        p(&part),
        p(&file(3)),
        "--output-dir",
        p(&again),
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (_, _, a3) = bkde::report::read_npy(&again.join("A.npy")).unwrap();
    assert_eq!(a3, a2, "merging in steps is merging at once");
}

/// `bkde edmd --observables DIR` fits on a saved model's observables: on the pairs it was
/// fitted on they give its `A` bit for bit (here a union of RBFs and a trained encoder,
/// read back from `model/`), and the same run sharded and merged gives that `A` to 1e-11
/// relative (cond(Z) = 5e4).
#[test]
fn edmd_refits_a_saved_models_observables_whole_or_in_shards() {
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "edmd", "--system", "pendulum", "--device", "cpu", "--raw", "6000", "--n-val", "5",
            "--steps", "10",
        ];
        args.extend(extra);
        let o = bkde(&args);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    let a_of = |d: &Path| bkde::report::read_npy(&d.join("A.npy")).unwrap().2;
    let (first, again) = (dir.path().join("first"), dir.path().join("again"));
    run(&[
        "--rbf",
        "12",
        "--rbf-width-factor",
        "2",
        "--encoder",
        "6",
        "--train-steps",
        "2",
        "--output-dir",
        p(&first),
    ]);
    run(&["--observables", p(&first), "--output-dir", p(&again)]);
    assert_eq!(a_of(&first), a_of(&again));
    let model = first.join("model");
    let files: Vec<_> = (1..=2)
        .map(|k| dir.path().join(format!("e{k}.bkf")))
        .collect();
    for (k, f) in files.iter().enumerate() {
        let shard = format!("{}/2", k + 1);
        run(&[
            "--observables",
            p(&model),
            "--shard",
            &shard,
            "--save-factor",
            p(f),
        ]);
    }
    let merged = dir.path().join("merged");
    let o = bkde(&[
        "merge",
        p(&files[0]),
        p(&files[1]),
        "--output-dir",
        p(&merged),
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (a, b) = (a_of(&again), a_of(&merged));
    let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let d = common::max_abs_diff(&a, &b) / scale;
    assert!(d <= 1e-11, "A differs by {d:e}");
    // Observables of another system are refused, naming the model.
    let o = bkde(&[
        "edmd",
        "--system",
        "cable3",
        "--observables",
        p(&first),
        "--output-dir",
        p(&dir.path().join("x")),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("pendulum"), "{}", stderr(&o));
}

//! Numbers a change of the code's structure must not move: the runs of
//! `scripts/reference-runs.sh` (the quick B-KDE preset, EDMD on the pendulum, a fit with
//! inputs on the quick model, MPC with it), recorded in `tests/data/invariants.json`
//! (its `recorded_with` says by which build; a change meant to move them re-records them
//! with `BKDE_RECORD_INVARIANTS="<why>" cargo test --release --test invariants`), compared
//! with this build's.
//!
//! How close they must be depends on the machine. On the CPU they were recorded on (model
//! name and AVX-512 or not: faer picks its SIMD kernels at run time, and their summation
//! order decides the last bits) every number is bit for bit the recorded one, except the
//! open-loop errors of the fit with inputs, which now roll out through the batched
//! `ModelStepper` (1.8e-13 relative measured; [`ROLLOUT_TOL`]). On another CPU the checks are
//! coarse: an f64 fit's rank is decided by a cut among singular values at the rounding
//! floor (cond(Z) > 1e16), which other roundings can move by a direction ([`FIT_TOL`]), and
//! the trained numbers are what 40 epochs and 30 L-BFGS steps make of other roundings
//! ([`TRAINED_TOL`]). That still catches a change of what is computed (a phase reordered,
//! a seed or a default changed move these numbers by orders of magnitude). `scripts/compare-runs.py` compares two
//! builds' whole run directories on one machine.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// "Bit for bit" as read back from JSON: serde_json's float parsing is not correctly
/// rounded, so the same double written in two spellings may come back one ulp apart.
/// (`scripts/compare-runs.py` checks bit identity with a correctly rounded parser.)
const ULP: f64 = f64::EPSILON;
/// Relative tolerance of the open-loop MAE of a fit with inputs on the recording CPU.
const ROLLOUT_TOL: f64 = 1e-10;
/// Relative tolerance of f64 fits on another CPU (QR of rows rounded in another order).
const FIT_TOL: f64 = 0.05;
/// Relative tolerance of trained numbers on another CPU.
const TRAINED_TOL: f64 = 0.5;

fn bkde(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "bkde {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The value at a dotted path (`methods.kde.train_state_mse`, `mae.reencode.mean.100.0`).
fn at<'a>(doc: &'a Value, path: &str) -> &'a Value {
    path.split('.')
        .fold(doc, |v, part| match part.parse::<usize>() {
            Ok(i) if v.is_array() => &v[i],
            _ => &v[part],
        })
}

/// The CPU's model name and whether it has AVX-512.
fn cpu() -> (String, bool) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map_or(String::new(), |m| m.trim().to_string());
    let avx512 = info
        .lines()
        .any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "avx512f"));
    (model, avx512)
}

/// Theta of the closed loop's CSV at time `t` (seconds).
fn theta_at(csv: &str, t: f64) -> f64 {
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = head.iter().position(|h| *h == "theta").unwrap();
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .find(|r| (r[0].parse::<f64>().unwrap() - t).abs() < 1e-9)
        .map(|r| r[col].parse().unwrap())
        .unwrap()
}

#[test]
fn the_reference_runs_give_the_recorded_numbers() {
    let recorded = json(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/invariants.json"));
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let cpu_only = ["--device", "cpu"];
    bkde(
        &[
            &[
                "run",
                "--preset",
                "pendulum-quick",
                "--output-dir",
                &d("quick"),
            ],
            &cpu_only[..],
        ]
        .concat(),
    );
    bkde(
        &[
            &["edmd", "--system", "pendulum", "--output-dir", &d("edmd")],
            &cpu_only[..],
        ]
        .concat(),
    );
    bkde(
        &[
            &[
                "fit-inputs",
                "--model",
                &d("quick"),
                "--output-dir",
                &d("fit"),
            ],
            &cpu_only[..],
        ]
        .concat(),
    );
    bkde(&[
        "control",
        "--model",
        &d("fit"),
        "--x0",
        "0,0",
        "--target",
        "2,0",
        "--steps",
        "100",
        "--baseline",
        "--output",
        &d("control.csv"),
    ]);
    let docs = [
        ("quick", json(&dir.path().join("quick/metrics.json"))),
        ("edmd", json(&dir.path().join("edmd/metrics.json"))),
        ("fit", json(&dir.path().join("fit/metrics.json"))),
    ];
    let csv = std::fs::read_to_string(dir.path().join("control.csv")).unwrap();

    let (model, avx512) = cpu();
    let same_cpu = recorded["cpu"] == model.as_str() && recorded["avx512f"] == avx512;
    eprintln!(
        "CPU {model} (AVX-512 {avx512}): {}",
        if same_cpu {
            "the recording CPU, bit for bit"
        } else {
            "another CPU than the recording one, within tolerances"
        }
    );
    // `BKDE_RECORD_INVARIANTS="<what was recorded with>"` rewrites the recording with this
    // build's numbers on this CPU (after a change meant to move them), and checks nothing.
    let record = std::env::var("BKDE_RECORD_INVARIANTS").ok();
    let mut rerecorded = Vec::new();
    let mut failures = Vec::new();
    for v in recorded["values"].as_array().unwrap() {
        let (run, key, class) = (
            v["run"].as_str().unwrap(),
            v["key"].as_str().unwrap(),
            v["class"].as_str().unwrap(),
        );
        // Recorded as the run wrote it, parsed as this run's value is: a CSV field by
        // `str::parse`, a metrics.json number by serde_json (whose float parsing is not
        // correctly rounded: the same text gives the same number).
        let text = v["value"].as_str().unwrap();
        let (want, got) = match run {
            "control" => {
                let t = if key.contains("10 s") { 10.0 } else { 2.0 };
                (text.parse::<f64>().unwrap(), theta_at(&csv, t))
            }
            _ => {
                let doc = &docs.iter().find(|(r, _)| *r == run).unwrap().1;
                let got = at(doc, key)
                    .as_f64()
                    .unwrap_or_else(|| panic!("{run}: {key} is not a number"));
                (serde_json::from_str::<f64>(text).unwrap(), got)
            }
        };
        let tol = match (class, same_cpu) {
            ("exact", _) => 0.0,
            ("rollout", true) => ROLLOUT_TOL,
            (_, true) => ULP,
            ("fit", false) => FIT_TOL,
            (_, false) => TRAINED_TOL,
        };
        if record.is_some() {
            let mut entry = v.clone();
            entry["value"] = match run {
                "control" => format!("{got:?}"),
                _ => serde_json::to_string(&got).unwrap(),
            }
            .into();
            rerecorded.push(entry);
            continue;
        }
        let rel = (got - want).abs() / want.abs().max(f64::MIN_POSITIVE);
        if rel > tol {
            failures.push(format!(
                "{run} {key}: {got:e}, recorded {want:e} (relative {rel:.1e} > {tol:e})"
            ));
        }
    }
    if let Some(note) = record {
        let doc = serde_json::json!({
            "recorded_with": note,
            "cpu": model,
            "avx512f": avx512,
            "values": rerecorded,
        });
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/invariants.json");
        std::fs::write(path, serde_json::to_string_pretty(&doc).unwrap() + "\n").unwrap();
        return;
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

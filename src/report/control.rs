//! Outputs of the commands with inputs: `bkde fit-inputs`' run directory and `bkde
//! control`'s closed-loop CSV and figure.

use std::io::Write;
use std::path::Path;

use burn::prelude::Device;
use serde_json::json;

use super::model::{self, InputInfo, ModelInfo, MODEL_FORMAT};
use super::plots::{self, MaeCurve};
use super::{diagnostics_json, mae_json, write_json, write_mae_csvs, write_matrix_npy};
use super::{AtomicFile, Committed, OutputDir, RunStatus};
use crate::control::fit::{FitConfig, InputRun};
use crate::control::mpc::ClosedLoop;
use crate::encoder::network::Network;
use crate::error::{Error, Result};
use crate::eval::Rollout;
use crate::observables::Observables;
use crate::system::{Interval, System, SystemKind};

/// Writes a `bkde fit-inputs` run directory and commits it: `metrics.json`, per method
/// `A_<m>.npy`, `B_<m>.npy`, `mae_<m>_<rollout>.csv`, `fig_inputs_mae.png`, and `model/`
/// (the kept encoder with its `A` and `B`).
pub fn write_fit(
    run: &InputRun,
    sys: &dyn System,
    kind: SystemKind,
    config: &FitConfig,
    out: OutputDir,
) -> Result<Committed> {
    let names: Vec<String> = sys.state_names().iter().map(|s| s.to_string()).collect();
    let (input_names, bounds) = crate::control::input_box(sys);
    let methods: serde_json::Map<String, serde_json::Value> = run
        .methods
        .iter()
        .map(|m| {
            (
                m.key.to_string(),
                json!({
                    "fit": diagnostics_json(&m.diagnostics),
                    "b_norm": m.b.norm(),
                    "stable": m.stable,
                    "mae": mae_json(&m.mae),
                }),
            )
        })
        .collect();
    write_json(
        &out.file("metrics.json"),
        &json!({
            "system": kind,
            "system_params": sys.params(),
            "state_names": names,
            "input_names": input_names,
            "input_bounds": bounds,
            "n_samples": run.n_samples,
            "raw_count": run.raw_count,
            "n_validation": run.truth.n_traj(),
            "steps": run.truth.n_states() - 1,
            "kept": run.kept,
            "methods": methods,
            "varpro": run.varpro,
            "timings": run.timings,
            "config": config,
        }),
    )?;
    for m in &run.methods {
        write_matrix_npy(&out.file(&format!("A_{}.npy", m.key)), &m.a)?;
        write_matrix_npy(&out.file(&format!("B_{}.npy", m.key)), &m.b)?;
        write_mae_csvs(&out, &format!("mae_{}", m.key), &names, &m.mae)?;
    }
    let colors = |key: &str| match key {
        "kde" => plots::method_color(crate::pipeline::MethodKind::Kde),
        "bkde" => plots::method_color(crate::pipeline::MethodKind::Bkde),
        _ => plots::method_color(crate::pipeline::MethodKind::Edmd),
    };
    let curves: Vec<MaeCurve> = run
        .methods
        .iter()
        .flat_map(|m| {
            m.mae.iter().map(move |(r, s)| MaeCurve {
                label: format!("{} {}", m.key, r.key()),
                color: colors(m.key),
                dashed: *r == Rollout::Linear,
                stats: s,
            })
        })
        .collect();
    plots::mae_curves(
        &out.file("fig_inputs_mae.png"),
        "Open-loop MAE under random inputs (solid: re-encoded, dashed: linear)",
        &curves,
        &names,
        1e3,
    )?;
    let model_dir = out.file("model");
    std::fs::create_dir_all(&model_dir).map_err(|e| Error::io(&model_dir, e))?;
    let kept = run.kept_method();
    let mut host = run.encoder.clone();
    host.a = kept.a.clone();
    let network = Network::new(sys.dim(), &host.hidden(), &Device::flex())?
        .with_params_f32(&host.params_f32()?, true)?;
    model::save(
        &model_dir,
        &network,
        &host,
        None,
        Some(&kept.b),
        &ModelInfo {
            format: MODEL_FORMAT.into(),
            system: kind,
            system_params: sys.params(),
            state_names: names.clone(),
            hidden: host.hidden(),
            dim: host.dim(),
            method: kept.key.into(),
            failure: None,
            stable: None,
            inputs: Some(InputInfo {
                names: input_names,
                bounds,
            }),
        },
    )?;
    out.commit(RunStatus::Complete)
}

/// Writes a closed loop as CSV, atomically: `t,<states>,<inputs>,<target_states>,solve_ms,
/// prediction_error`; the last row (the final state) has no input.
pub fn write_closed_loop_csv(
    path: &Path,
    run: &ClosedLoop,
    names: &[String],
    input_names: &[String],
    target: &[f64],
    dt: f64,
) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    let res = (|| -> std::io::Result<()> {
        let w = f.writer();
        let head: Vec<String> = std::iter::once("t".to_string())
            .chain(names.iter().cloned())
            .chain(input_names.iter().cloned())
            .chain(names.iter().map(|n| format!("target_{n}")))
            .chain(["solve_ms".into(), "prediction_error".into()])
            .collect();
        writeln!(w, "{}", head.join(","))?;
        let steps = run.steps();
        for t in 0..=steps {
            let mut row = vec![format!("{}", t as f64 * dt)];
            row.extend(run.state(t).iter().map(|v| format!("{v:e}")));
            if t < steps {
                row.extend(
                    run.inputs[t * run.p..(t + 1) * run.p]
                        .iter()
                        .map(|v| format!("{v:e}")),
                );
            } else {
                row.extend(std::iter::repeat_n(String::new(), run.p));
            }
            row.extend(target.iter().map(|v| format!("{v:e}")));
            if t < steps {
                row.push(format!("{:.4}", run.solve_seconds[t] * 1e3));
                row.push(format!("{:e}", run.prediction_error[t]));
            } else {
                row.extend([String::new(), String::new()]);
            }
            writeln!(w, "{}", row.join(","))?;
        }
        Ok(())
    })();
    res.map_err(|e| Error::io(path, e))?;
    f.commit()
}

/// The closed-loop figure: one panel per state (target dashed) and one per input (box
/// dashed), one colour per controller.
pub fn closed_loop_figure(
    path: &Path,
    runs: &[(&str, &ClosedLoop)],
    names: &[String],
    input_names: &[String],
    target: &[f64],
    bounds: &[Interval],
    dt: f64,
) -> Result<()> {
    plots::closed_loop(path, runs, names, input_names, target, bounds, dt)
}

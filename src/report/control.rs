//! Outputs of the commands with inputs: `bkde fit-inputs`' run directory and `bkde
//! control`'s closed-loop CSV and figure.

use std::io::Write;
use std::path::Path;

use burn::prelude::Device;

use super::metrics::InputsMetrics;
use super::model::{InputInfo, Lift, ModelInfo, ObservablesKind, MODEL_FORMAT};
use super::plots::{self, MaeCurve};
use super::{write_json, write_mae_csvs, write_matrix_npy};
use super::{AtomicFile, Committed, OutputDir, RunStatus};
use crate::control::closed_loop::ClosedLoop;
use crate::encoder::model::Network;
use crate::error::{Error, Result};
use crate::experiment::control::ControlRun;
use crate::experiment::inputs::InputRun;
use crate::fit::eval::Rollout;
use crate::observables::dictionary::Dictionary;
use crate::observables::Observables;
use crate::system::{Interval, System};

/// Writes a `bkde fit-inputs` run directory and commits it: `metrics.json`, per method
/// `A_<m>.npy`, `B_<m>.npy`, `mae_<m>_<rollout>.csv`, `fig_inputs_mae.png`, and `model/`
/// (the kept observables, an encoder or a dictionary, with its `A` and `B`).
pub fn write_fit(run: &InputRun, sys: &dyn System, out: OutputDir) -> Result<Committed> {
    let names = &run.state_names;
    let (input_names, bounds) = crate::control::input_box(sys);
    write_json(
        &out.file("metrics.json"),
        &InputsMetrics::new(run, input_names, bounds),
    )?;
    for m in &run.methods {
        let key = m.kind().key();
        write_matrix_npy(&out.file(&format!("A_{key}.npy")), &m.method.a)?;
        write_matrix_npy(&out.file(&format!("B_{key}.npy")), m.b())?;
        write_mae_csvs(&out, &format!("mae_{key}"), names, &m.method.mae)?;
    }
    let curves: Vec<MaeCurve> = run
        .methods
        .iter()
        .flat_map(|m| {
            m.method.mae.iter().map(move |(r, s)| MaeCurve {
                label: format!("{} {}", m.kind().key(), r.key()),
                color: plots::method_color(m.kind()),
                dashed: *r == Rollout::Linear,
                stats: s,
            })
        })
        .collect();
    plots::mae_curves(
        &out.file("fig_inputs_mae.png"),
        "Open-loop MAE under random inputs (solid: re-encoded, dashed: linear)",
        &curves,
        names,
        1e3,
    )?;
    let model_dir = out.file("model");
    let (observables, info) = saved_model(run, sys);
    let a = &run.kept_method().method.a;
    let b = Some(run.kept_method().b());
    match &observables {
        Dictionary::Encoder(host) => {
            let network = Network::new(sys.dim(), &host.hidden(), &Device::flex())?
                .with_params_f32(&host.params_f32()?, true)?;
            super::save_model(&model_dir, Lift::Encoder(&network), a, None, b, &info)?;
        }
        dict => super::save_model(&model_dir, Lift::Dictionary(dict), a, None, b, &info)?,
    }
    out.commit(RunStatus::Complete)
}

/// What `model/` holds of a fit with inputs: the kept method's observables (an encoder,
/// with the kept `A`, or a dictionary), and `model.json` (its inputs named, boxed and
/// classed); `A` and `B` are the kept method's.
pub fn saved_model(run: &InputRun, sys: &dyn System) -> (Dictionary, ModelInfo) {
    let kept = run.kept_method();
    let mut observables = run.observables.clone();
    let (kind, hidden) = match &mut observables {
        Dictionary::Encoder(host) => {
            host.a = kept.method.a.clone();
            (ObservablesKind::Encoder, host.hidden())
        }
        _ => (ObservablesKind::Dictionary, Vec::new()),
    };
    let info = ModelInfo {
        format: MODEL_FORMAT.into(),
        system: run.system.clone(),
        system_params: run.system_params.clone(),
        state_names: run.state_names.clone(),
        observables: kind,
        hidden,
        dim: observables.dim(),
        method: kept.kind().key().into(),
        failure: None,
        stable: None,
        inputs: Some(InputInfo::of_system(sys, run.config.model_class)),
    };
    (observables, info)
}

/// A closed loop as CSV, staged (commit it, alone or with the other outputs):
/// `t,<states>,<inputs>,<target_states>,solve_ms,prediction_error`; the last row (the final
/// state) has no input.
fn stage_closed_loop_csv(
    path: &Path,
    run: &ClosedLoop,
    names: &[String],
    input_names: &[String],
    target: &[f64],
    dt: f64,
) -> Result<AtomicFile> {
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
            // A reference: row t at step t (the last held).
            let d = names.len();
            let r = t.min(target.len() / d.max(1) - 1);
            row.extend(target[r * d..(r + 1) * d].iter().map(|v| format!("{v:e}")));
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
    Ok(f)
}

/// Writes `bkde control`'s outputs: the Koopman loop's CSV at `csv`, the baseline's (when
/// it ran) at `baseline_csv`, and the figure of every loop at `figure`.
pub fn write_control(
    run: &ControlRun,
    state_names: &[String],
    input_names: &[String],
    csv: &Path,
    baseline_csv: Option<&Path>,
    figure: &Path,
) -> Result<()> {
    let target = &run.config.target;
    // Every output staged, then committed together: an interrupt or a failure leaves the
    // previous files, never a mix of new and old or a truncated figure.
    let mut staged = Vec::new();
    let mut loops = run.loops.iter();
    if let Some(first) = loops.next() {
        staged.push(stage_closed_loop_csv(
            csv,
            &first.run,
            state_names,
            input_names,
            target,
            run.dt,
        )?);
    }
    if let (Some(path), Some(baseline)) = (baseline_csv, loops.next()) {
        staged.push(stage_closed_loop_csv(
            path,
            &baseline.run,
            state_names,
            input_names,
            target,
            run.dt,
        )?);
    }
    let refs: Vec<(&str, &ClosedLoop)> = run
        .loops
        .iter()
        .map(|l| (l.label.as_str(), &l.run))
        .collect();
    let fig = AtomicFile::create_rendered(figure)?;
    closed_loop_figure(
        fig.staged_path(),
        &refs,
        state_names,
        input_names,
        target,
        &run.settings.bounds,
        run.dt,
    )?;
    staged.push(fig);
    super::output::commit_all(staged)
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

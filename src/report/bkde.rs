//! The run directory of `bkde run`.

use std::io::Write;
use std::path::Path;

use serde_json::Value;

use super::metrics::BkdeMetrics;
use super::model::{self, ModelInfo, MODEL_FORMAT};
use super::plots::{self, Curve};
use super::{
    write_atomic, write_initial_states, write_json, write_method_files, AtomicFile, Committed,
    OutputDir, RunStatus,
};
use crate::encoder::trainer::EpochRecord;
use crate::error::{Error, Result};
use crate::experiment::bkde::BkdeRun;
use crate::experiment::MethodKind;
use crate::fit::eval::Rollout;
use crate::observables::Observables;

fn write_history_csv(path: &Path, history: &[EpochRecord]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    let res = (|| -> std::io::Result<()> {
        let w = f.writer();
        writeln!(
            w,
            "epoch,phase,lr,loss,train_state_mse,val_loss,val_state_mse,seconds,rekde"
        )?;
        for h in history {
            writeln!(
                w,
                "{},{},{:e},{:e},{:e},{:e},{:e},{:.4},{}",
                h.epoch,
                h.phase.key(),
                h.lr,
                h.loss,
                h.train_state_mse,
                h.val_loss,
                h.val_state_mse,
                h.seconds,
                h.rekde
            )?;
        }
        Ok(())
    })();
    res.map_err(|e| Error::io(path, e))?;
    f.commit()
}

/// Draws the figures into `dir/figures`.
pub fn write_figures(run: &BkdeRun, dir: &Path) -> Result<()> {
    let figs = dir.join("figures");
    std::fs::create_dir_all(&figs).map_err(|e| Error::io(&figs, e))?;
    let d = run.state_names.len();
    plots::sample_histogram(
        &figs.join("fig1_samples_histogram.png"),
        &run.samples,
        d,
        &run.state_names,
    )?;
    let curve = |label, color, f: fn(&EpochRecord) -> f64| Curve {
        label,
        color,
        points: run.history.iter().map(|h| (h.epoch as f64, f(h))).collect(),
    };
    plots::mse_history(
        &figs.join("fig3_state_mse.png"),
        &[
            curve("training", plots::method_color(MethodKind::Edmd), |h| {
                h.train_state_mse
            }),
            curve("validation", plots::method_color(MethodKind::Bkde), |h| {
                h.val_state_mse
            }),
        ],
        run.swap.as_ref().map(|s| s.epoch as f64 + 0.5),
        &run.rekdes
            .iter()
            .map(|e| e.epoch as f64)
            .collect::<Vec<_>>(),
    )?;
    let preds: Vec<(MethodKind, &crate::integrate::trajectory::Trajectories)> = run
        .methods
        .iter()
        .map(|m| (m.kind, &m.prediction))
        .collect();
    let dt = run
        .system_params
        .get("dt")
        .and_then(Value::as_f64)
        .unwrap_or(1.0);
    plots::trajectories(
        &figs.join("fig4_trajectories.png"),
        &run.validation,
        &preds,
        typical_trajectory(run),
        &run.state_names,
        dt,
    )?;
    let pairs: Vec<(usize, usize)> = if d == 2 {
        vec![(0, 1)]
    } else {
        (0..d / 2).map(|i| (i, i + d / 2)).collect()
    };
    let best: Vec<(MethodKind, &crate::integrate::trajectory::Trajectories)> = preds
        .iter()
        .copied()
        .filter(|(k, _)| *k != MethodKind::Pretrain)
        .collect();
    plots::phase_planes(
        &figs.join("fig5_phase_planes.png"),
        &run.validation,
        &best,
        &pairs,
        if d == 2 { 40 } else { 6 },
        &run.state_names,
    )?;
    let stats: Vec<(MethodKind, &crate::fit::eval::ErrorStats)> = run
        .methods
        .iter()
        .map(|m| (m.kind, m.stats(Rollout::Reencode)))
        .collect();
    let truth = &run.validation;
    let ranges: Vec<f64> = (0..d)
        .map(|i| {
            let v = truth.as_slice().iter().skip(i).step_by(d);
            let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
            hi - lo
        })
        .collect();
    plots::mae_bands(
        &figs.join("fig6_mae.png"),
        &stats,
        &run.state_names,
        &ranges,
    )?;
    linear_rollout_figure(&figs.join("fig7_linear_rollouts.png"), run, &ranges)
}

/// `fig7_linear_rollouts.png`: MAE per step of the linear rollouts `A^t z(x_0)` of every
/// fitted method, and of its stable variant (dashed) when the run made one.
fn linear_rollout_figure(path: &Path, run: &BkdeRun, ranges: &[f64]) -> Result<()> {
    let mut curves = Vec::new();
    for m in run
        .methods
        .iter()
        .filter(|m| m.kind != MethodKind::Pretrain)
    {
        let color = plots::method_color(m.kind);
        curves.push(plots::MaeCurve {
            label: m.kind.key().to_string(),
            color,
            dashed: false,
            stats: m.stats(Rollout::Linear),
        });
        if let Some(st) = &m.stable {
            curves.push(plots::MaeCurve {
                label: format!("{} stabilised ({})", m.kind.key(), st.report.method.key()),
                color,
                dashed: true,
                stats: st.stats(Rollout::Linear),
            });
        }
    }
    let cap = 10.0 * ranges.iter().copied().fold(0.0, f64::max).max(1e-300);
    plots::mae_curves(
        path,
        "MAE per step of the linear rollout z_t = A^t z(x_0) (dashed: A made stable)",
        &curves,
        &run.state_names,
        cap,
    )
}

/// The validation trajectory whose B-KDE (else KDE) error is the median one.
fn typical_trajectory(run: &BkdeRun) -> usize {
    let m = run
        .method(MethodKind::Bkde)
        .or_else(|| run.method(MethodKind::Kde))
        .or(run.methods.first());
    let Some(m) = m else { return 0 };
    let truth = &run.validation;
    let mut errs: Vec<(f64, usize)> = (0..truth.n_traj())
        .map(|k| {
            let e: f64 = (0..truth.n_states())
                .map(|t| {
                    truth
                        .state(k, t)
                        .iter()
                        .zip(m.prediction.state(k, t))
                        .map(|(a, b)| (a - b).abs())
                        .sum::<f64>()
                })
                .sum();
            (if e.is_finite() { e } else { f64::MAX }, k)
        })
        .collect();
    errs.sort_by(|a, b| a.0.total_cmp(&b.0));
    errs[errs.len() / 2].1
}

/// What `model/` holds of a run besides the network: the stable variant of the kept `A`
/// (saved beside it for linear rollouts, `predict --stable`), when the run made one, and
/// `model.json`.
pub fn saved_model(run: &BkdeRun) -> (Option<&nalgebra::DMatrix<f64>>, ModelInfo) {
    let stable = run
        .method(run.saved_method())
        .and_then(|m| m.stable.as_ref())
        .filter(|_| run.saved_method() != MethodKind::Pretrain);
    let info = ModelInfo {
        format: MODEL_FORMAT.into(),
        system: run.config.system.clone(),
        system_params: run.system_params.clone(),
        state_names: run.state_names.clone(),
        observables: model::ObservablesKind::Encoder,
        hidden: run.config.hidden.clone(),
        dim: run.model.dim(),
        method: run.saved_method().key().into(),
        failure: run.failure.as_ref().map(ToString::to_string),
        stable: stable.map(|st| model::StableInfo::from(&st.report)),
        inputs: None,
    };
    (stable.map(|st| &st.report.a), info)
}

/// Writes a complete run directory into `out` (staged before the work with
/// [`OutputDir::create`]) and commits it; also for a run a guard stopped: `metrics.json`
/// then says `"status": "failed"` and why, and [`OutputDir::commit`] puts it beside a
/// complete run at the destination instead of over it.
pub fn write_run(run: &BkdeRun, out: OutputDir) -> Result<Committed> {
    write_atomic(&out.file("config.toml"), run.config.to_toml()?.as_bytes())?;
    write_json(&out.file("metrics.json"), &BkdeMetrics::from(run))?;
    write_history_csv(&out.file("history.csv"), &run.history)?;
    for m in &run.methods {
        write_method_files(&out, &format!("_{}", m.kind.key()), &run.state_names, m)?;
    }
    if let Some((_, stats)) = &run.equilibrium {
        super::write_mae_csv(&out.file("mae_equilibrium.csv"), &run.state_names, stats)?;
    }
    write_initial_states(&out, &run.state_names, &run.validation)?;
    let (stable, info) = saved_model(run);
    super::save_model(
        &out.file("model"),
        model::Lift::Encoder(&run.network),
        &run.model.a,
        stable,
        None,
        &info,
    )?;
    write_figures(run, &out.file(""))?;
    out.commit(if run.failure.is_some() {
        RunStatus::Failed
    } else {
        RunStatus::Complete
    })
}

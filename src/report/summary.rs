//! The summaries a front-end prints at the end of each experiment, as `Display` values:
//! `println!("{}", EdmdSummary { run: &run, seconds })`. The library never prints; a
//! front-end decides where the text goes.

use std::fmt::{self, Display, Formatter};

use crate::control::mpc::InputReference;
use crate::experiment::bkde::BkdeRun;
use crate::experiment::control::ControlRun;
use crate::experiment::edmd::EdmdRun;
use crate::experiment::inputs::InputRun;
use crate::experiment::replicates::Replicates;
use crate::experiment::select::Selection;
use crate::experiment::summary_steps;
use crate::fit::eval::{ErrorStats, Rollout};
use crate::kde::{Diagnostics, Stabilize, Stabilized};

/// One line on how `A` was solved: the solver, the rank kept, the conditioning.
pub struct SolveLine<'a>(pub &'a Diagnostics);

impl Display for SolveLine<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let d = self.0;
        let cond = if d.cond_z.is_finite() {
            format!("{:.2e}", d.cond_z)
        } else {
            "> 1e16 (rank deficient to f64)".into()
        };
        write!(
            f,
            "{} solve: rank {}/{} at rcond {:.1e} (sigma cut {:.2e}) | cond(Z) {cond}, sigma {:.2e}..{:.2e} | train state MSE {:.3e} | spectral radius {:.6}",
            d.solver,
            d.rank,
            d.n_observables + d.n_inputs,
            d.rcond,
            d.sigma_cut,
            d.sigma_max,
            d.sigma_min,
            d.train.state_mse,
            d.spectral_radius
        )
    }
}

/// What a stabilisation did: `(method, rho_max): rho before -> after, ...`.
pub struct StableLine<'a>(pub &'a Stabilized);

impl Display for StableLine<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let r = self.0;
        let (what, how) = if r.method == Stabilize::Norm {
            ("singular values", "clipped")
        } else {
            ("eigenvalues", "moved")
        };
        write!(
            f,
            "({}, rho_max {}): rho {:.6} -> {:.6}, {} {what} {how}, train state MSE {:.3e} -> {:.3e}, Eq. 15 loss {:.3e} -> {:.3e}",
            r.method.key(),
            r.rho_max,
            r.rho_before,
            r.rho_after,
            r.moved,
            r.before.state_mse,
            r.after.state_mse,
            r.before.loss,
            r.after.loss
        )
    }
}

/// `bkde edmd`'s summary: the fit, the MAE table, the timings of a run of `seconds`.
pub struct EdmdSummary<'a> {
    pub run: &'a EdmdRun,
    pub seconds: f64,
}

/// The selection's best candidates, best first, the chosen one starred.
struct SelectionTable<'a>(&'a Selection);

impl Display for SelectionTable<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let sel = self.0;
        writeln!(
            f,
            "selection: {} candidates on held-out pairs ({} fit, {} held out; rollouts of {} starts x {} steps) in {:.2} s; best first:",
            sel.scores.len(),
            sel.n_fit,
            sel.n_holdout,
            sel.rollout_starts,
            sel.rollout_steps,
            sel.seconds
        )?;
        let mut order: Vec<usize> = (0..sel.scores.len()).collect();
        order.sort_by(|&a, &b| {
            sel.scores[a]
                .holdout_rollout_error
                .total_cmp(&sel.scores[b].holdout_rollout_error)
        });
        writeln!(
            f,
            "  {:<30} {:>9} {:>5} {:>5} {:>12} {:>12}",
            "dictionary", "rcond", "m", "rank", "one-step", "rollout"
        )?;
        for &i in order.iter().take(SELECTION_ROWS) {
            let s = &sel.scores[i];
            writeln!(
                f,
                "{} {:<30} {:>9.1e} {:>5} {:>5} {:>12.3e} {:>12.3e}",
                if i == sel.chosen { "*" } else { " " },
                s.dictionary.label(),
                s.rcond_used,
                s.observables,
                s.rank,
                s.holdout_one_step_mse,
                s.holdout_rollout_error
            )?;
        }
        Ok(())
    }
}

/// The replicates' headline numbers, mean ± standard error.
struct ReplicatesTable<'a>(&'a Replicates, &'a [String]);

impl Display for ReplicatesTable<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let (r, names) = (self.0, self.1);
        writeln!(
            f,
            "replicates: {} randomisations of {} (seeds {}..{}), mean ± standard error:",
            r.count,
            r.sampler.kind,
            r.sampler.seed,
            r.sampler.seed + r.count as u64 - 1
        )?;
        writeln!(
            f,
            "  one-step state MSE {} | rho(A) {} | ||A_r - mean A|| / ||mean A|| {}",
            r.one_step_state_mse, r.spectral_radius, r.a_deviation
        )?;
        if let Some(top) = r.leading_moduli.first() {
            writeln!(f, "  |lambda_1| {top}")?;
        }
        // The re-encoded rollout's (the linear one's are in metrics.json).
        for m in r.mae.iter().filter(|m| m.rollout == "reencode") {
            write!(f, "  MAE {:<8} {:>5}", m.rollout, m.step)?;
            for (n, v) in names.iter().zip(&m.per_state) {
                write!(f, "  {n} {v}")?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

/// Candidates of a selection a summary lists (all are in `metrics.json`).
const SELECTION_ROWS: usize = 6;

impl Display for EdmdSummary<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let run = self.run;
        let d = &run.model.diagnostics;
        writeln!(
            f,
            "bkde edmd: {} | {} | {} observables ({}) | {}",
            run.config.system,
            run.data.label(run.raw_count),
            d.n_observables,
            run.dictionary.label(),
            run.device
        )?;
        if let Some(sel) = &run.selection {
            write!(f, "{}", SelectionTable(sel))?;
        }
        if let Some(t) = &run.training {
            writeln!(
                f,
                "dictionary trained: J {:.3e} -> {:.3e} (kept step {} of {}, {:?}) in {:.1} s",
                t.start_value, t.best_value, t.best_step, t.steps, t.stop, t.seconds
            )?;
        }
        writeln!(f, "{}", SolveLine(d))?;
        let steps = summary_steps(run.validation.n_states());
        write!(f, "{:<10} {:>5}", "MAE", "step")?;
        for n in &run.state_names {
            write!(f, " {n:>11}")?;
        }
        writeln!(f)?;
        let stable = run.method.stable.iter().flat_map(|st| {
            st.mae
                .iter()
                .map(move |(r, s)| (format!("{}/{}", r.key(), st.report.method.key()), s))
        });
        let rows: Vec<(String, &ErrorStats)> = run
            .method
            .mae
            .iter()
            .map(|(r, s)| (r.key().to_string(), s))
            .chain(stable)
            .collect();
        if let Some(st) = &run.method.stable {
            writeln!(f, "stabilised {}", StableLine(&st.report))?;
        }
        for (name, stats) in rows {
            for (j, &s) in steps.iter().enumerate() {
                let label = if j == 0 { name.as_str() } else { "" };
                write!(f, "{label:<10} {s:>5}")?;
                for v in &stats.mean[s] {
                    write!(f, " {v:>11.3e}")?;
                }
                writeln!(f)?;
            }
        }
        if let Some(r) = &run.replicates {
            write!(f, "{}", ReplicatesTable(r, &run.state_names))?;
        }
        if let Some(t) = &run.target {
            write!(f, "{t}")?;
        }
        if let Some(s) = &run.shards {
            write!(f, "{s}")?;
        }
        let t = &run.timings;
        write!(
            f,
            "time: sample {:.2} s, flow {:.2} s, reduce {:.2} s, solve {:.2} s, validate {:.2} s, total {:.2} s",
            t.sample_s,
            t.flow_s,
            t.reduce_s,
            t.solve_s,
            t.validation_s + t.evaluate_s,
            self.seconds
        )
    }
}

/// `bkde run`'s summary: the swap, B-KDE, the baseline, every method's errors at the
/// summary steps, the timings of a run of `seconds`.
pub struct RunSummary<'a> {
    pub run: &'a BkdeRun,
    pub seconds: f64,
}

impl Display for RunSummary<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let run = self.run;
        let c = &run.config;
        writeln!(
            f,
            "bkde run --preset {}: {} | {} | hidden {:?}, z dim {} | batch {}",
            c.preset,
            c.system,
            run.data.label(run.raw_count),
            c.hidden,
            crate::observables::Observables::dim(&run.model),
            c.batch_size
        )?;
        writeln!(
            f,
            "devices: compute {} | training {}",
            run.compute_device, run.train_device
        )?;
        if let Some(s) = &run.swap {
            writeln!(
                f,
                "KDE swap after epoch {}: state MSE {:.3e} -> {:.3e} (x{:.0} lower)",
                s.epoch,
                s.state_mse_before,
                s.state_mse_after,
                s.state_mse_before / s.state_mse_after,
            )?;
            writeln!(f, "  {}", SolveLine(&s.diagnostics))?;
        }
        if let Some(last) = run.rekdes.last() {
            writeln!(
                f,
                "B-KDE: {} recomputes, last state MSE {:.3e}; kept the model of epoch {}",
                run.rekdes.len(),
                last.state_mse_after,
                run.bkde_epoch.unwrap_or(0)
            )?;
        }
        if let Some(v) = &run.varpro {
            writeln!(
                f,
                "B-KDE (variable projection, {:?}, {:?} objective): {} steps, stopped: {:?}; kept step {} (validation {:.3e} -> {:.3e}, x{:.2} lower)",
                v.optimizer,
                v.objective,
                v.steps,
                v.stop,
                v.best_step,
                v.start_validation,
                v.best_validation,
                v.start_validation / v.best_validation
            )?;
        }
        if let Some(d) = &run.edmd {
            writeln!(f, "EDMD baseline: {}", SolveLine(d))?;
        }
        for m in &run.methods {
            if let Some(st) = &m.stable {
                writeln!(f, "stabilised {} {}", m.kind.key(), StableLine(&st.report))?;
            }
        }
        error_table(run, f)?;
        if let Some(r) = &run.kde_replicates {
            write!(f, "KDE step, {}", ReplicatesTable(r, &run.state_names))?;
        }
        let t = &run.timings;
        write!(
            f,
            "time: sample {:.1} s, flow {:.1} s, pretrain {:.1} s ({:.3} s/epoch), B-KDE {:.1} s ({:.3} s/epoch), variable projection {:.1} s, KDE {:.2} s, EDMD {:.1} s, total {:.1} s",
            t.sample_s,
            t.flow_s,
            t.pretrain_s,
            t.pretrain_epoch_mean_s,
            t.bkde_s,
            t.bkde_epoch_mean_s,
            t.varpro_s,
            t.kde_s,
            t.edmd_s,
            self.seconds
        )
    }
}

/// The table of every method (and its stable variant) per rollout: `ρ(A)`, the training
/// MSE and the mean error of each state at the summary steps; the equilibrium last.
fn error_table(run: &BkdeRun, f: &mut Formatter<'_>) -> fmt::Result {
    let steps = run.summary_steps();
    write!(
        f,
        "{:<9} {:>7} {:>10} {:>11}",
        "method", "rollout", "rho(A)", "train MSE"
    )?;
    for s in &steps {
        for n in &run.state_names {
            write!(f, " {:>10}", format!("{n}@{s}"))?;
        }
    }
    writeln!(f)?;
    for m in &run.methods {
        let stable = m.stable.iter().map(|st| {
            (
                format!("{}/{}", m.kind.key(), st.report.method.key()),
                st.report.rho_after,
                st.report.after.state_mse,
                &st.mae,
            )
        });
        let rows = std::iter::once((
            m.kind.key().to_string(),
            m.spectral_radius,
            m.train_state_mse,
            &m.mae,
        ))
        .chain(stable);
        for (label, rho, mse, mae) in rows {
            for (rollout, stats) in mae {
                write!(
                    f,
                    "{:<9} {:>7} {:>10.6} {:>11.3e}",
                    label,
                    rollout.key(),
                    rho,
                    mse
                )?;
                for &s in &steps {
                    for v in &stats.mean[s] {
                        write!(f, " {v:>10.3e}")?;
                    }
                }
                writeln!(f)?;
            }
        }
    }
    if let Some((_, stats)) = &run.equilibrium {
        write!(f, "{:<9} {:>7} {:>10} {:>11}", "equilib.", "-", "-", "-")?;
        for &s in &steps {
            for v in &stats.mean[s] {
                write!(f, " {v:>10.3e}")?;
            }
        }
        writeln!(f)?;
    }
    Ok(())
}

/// `bkde fit-inputs`' summary: the pairs, B-KDE with inputs, every method's fit and
/// open-loop errors, of a run of `seconds`.
pub struct InputsSummary<'a> {
    pub run: &'a InputRun,
    /// The system's input names and box, as the pairs were drawn.
    pub input_names: &'a [&'a str],
    pub input_bounds: &'a [crate::system::Interval],
    pub seconds: f64,
}

impl Display for InputsSummary<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let run = self.run;
        writeln!(
            f,
            "{}: {} pairs over state x input ({}, inputs {} in {:?})",
            run.system,
            run.n_samples,
            match &run.data.path {
                Some(p) => format!("from {}", p.display()),
                None => format!("{} raw Halton points", run.raw_count),
            },
            self.input_names.join(", "),
            self.input_bounds
                .iter()
                .map(|b| [b.lo, b.hi])
                .collect::<Vec<_>>()
        )?;
        if let Some(v) = &run.varpro {
            writeln!(
                f,
                "B-KDE with inputs: J {:.3e} -> {:.3e} (kept step {} of {}, {:?}, {:.1} s)",
                v.start_value, v.best_value, v.best_step, v.steps, v.stop, v.seconds
            )?;
        }
        let marks: Vec<usize> = summary_steps(run.config.steps + 1);
        writeln!(
            f,
            "open-loop MAE under random inputs ({} trajectories), re-encoded | linear:",
            run.truth.n_traj()
        )?;
        for m in &run.methods {
            writeln!(f, "  {:5} {}", m.kind().key(), SolveLine(&m.diagnostics))?;
            if let Some(st) = &m.stable {
                writeln!(
                    f,
                    "        stable (rho <= {}): rho {:.6} -> {:.6} ({} moved), train state MSE {:.3e} -> {:.3e}",
                    st.rho_max,
                    st.rho_before,
                    st.rho_after,
                    st.moved,
                    st.before.state_mse,
                    st.after.state_mse
                )?;
            }
            for &step in &marks {
                let cell = |r: Rollout| {
                    m.method.stats(r).mean[step]
                        .iter()
                        .map(|v| format!("{v:.2e}"))
                        .collect::<Vec<_>>()
                        .join(" / ")
                };
                writeln!(
                    f,
                    "        step {step:4}: {} | {}",
                    cell(Rollout::Reencode),
                    cell(Rollout::Linear)
                )?;
            }
        }
        if let Some(r) = &run.replicates {
            write!(f, "{}", ReplicatesTable(r, &run.state_names))?;
        }
        if let Some(t) = &run.target {
            write!(f, "{t}")?;
        }
        let names = &run.state_names;
        write!(
            f,
            "({} per step: {}) in {:.1} s; saved model: {}",
            if names.len() > 2 {
                "variables"
            } else {
                "state"
            },
            names.join(" / "),
            self.seconds,
            run.kept.key()
        )
    }
}

/// `bkde control`'s summary: the set-up and each loop's tracking.
pub struct ControlSummary<'a> {
    pub run: &'a ControlRun,
    /// The system's name.
    pub system: &'a str,
}

impl Display for ControlSummary<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let run = self.run;
        let c = &run.config;
        write!(
            f,
            "{}: MPC horizon {}, {} steps of {} s from {:?} to {}, |u| box {:?}, u_ref {}",
            self.system,
            c.horizon,
            c.steps,
            run.dt,
            c.x0,
            match c.reference_steps() {
                1 => format!("{:?}", c.target),
                n => format!("a reference of {n} steps"),
            },
            run.settings
                .bounds
                .iter()
                .map(|b| [b.lo, b.hi])
                .collect::<Vec<_>>(),
            match &run.u_ref {
                InputReference::Steady => "the model's holding input, every step".to_string(),
                InputReference::Fixed(v) => format!("{v:?}"),
            }
        )?;
        for l in &run.loops {
            let tr = &l.tracking;
            let settle = tr
                .settle_time
                .map_or("never".to_string(), |s| format!("{s:.2} s"));
            write!(
                f,
                "\n  {:24} settles (±{:.0e}) in {settle}; steady-state error {:.2e}, final {:.2e}; max |u| {:.3}; {} {:.2} ms median, {:.2} ms max; model one-step error ≤ {:.2e}",
                l.label,
                tr.tolerance,
                tr.steady_error,
                tr.final_error,
                tr.max_input,
                if tr.qps_max > 1 {
                    format!("SQP ({:.1} QPs a step, at most {})", tr.qps_mean, tr.qps_max)
                } else {
                    "QP".to_string()
                },
                tr.solve_ms_median,
                tr.solve_ms_max,
                tr.max_prediction_error
            )?;
        }
        Ok(())
    }
}

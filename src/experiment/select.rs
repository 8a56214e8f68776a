//! Model selection on held-out QMC pairs (`bkde edmd --select`): which dictionary and
//! cut-off to fit, decided without ever looking at the validation set.
//!
//! The QMC sample set is split by position: every [`HOLDOUT_EVERY`]-th sample is held
//! out, the rest fit each candidate (so both halves stay spread over the whole region).
//! Each candidate — a dictionary and a relative cut-off — is scored on the held-out part
//! by its one-step state error and by a short re-encoded rollout from held-out starts
//! (their truth integrated as the training pairs are). The candidate with the smallest
//! rollout error wins (ties: the smaller dictionary); the experiment then fits it on all
//! the samples. Every score is reported ([`Selection`]), so the choice can be checked.

use std::time::Instant;

use serde::Serialize;

use super::{DictionarySpec, RbfSpec, Setup};
use crate::backend::{reduce, Compute};
use crate::error::{Error, Result};
use crate::fit::eval::{mae, predict, Model, Rollout};
use crate::kde::{Decomposition, KdeOptions, Solver};
use crate::observables::polynomial::{IndexSet, PolyBasis, PolynomialSpec};
use crate::observables::Observables;
use crate::system::System;
use crate::util::progress::Progress;

/// One sample in this many is held out.
pub const HOLDOUT_EVERY: usize = 5;

/// Held-out starts of the selection rollouts (the first ones of the held-out part).
pub const ROLLOUT_STARTS: usize = 256;

/// Steps of the selection rollouts.
pub const ROLLOUT_STEPS: usize = 20;

/// Largest dictionary of the default grid.
pub const MAX_DEFAULT_OBSERVABLES: usize = 420;

/// What the selection compares.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SelectOptions {
    /// Dictionaries tried.
    pub dictionaries: Vec<DictionarySpec>,
    /// Relative cut-offs tried with each (`None`: the solver's default).
    pub rconds: Vec<Option<f64>>,
    /// Steps of the held-out rollouts.
    pub rollout_steps: usize,
}

impl SelectOptions {
    /// The default grid for `sys`: Legendre polynomials of total degree 8, 11, 14, … (up
    /// to 2 states) or 2, 3, 4, … (more states), as long as they have at most
    /// [`MAX_DEFAULT_OBSERVABLES`] observables, 100, 200 and 400 Gaussian RBFs (4x
    /// spacing), and for a switched system Legendre 2 with switch integrals (9 times ×
    /// degree 2 and 3, up to twice as many observables; [`crate::observables::switching`]), each with no
    /// cut-off, 1e-13, 1e-11 and the solver's default.
    pub fn default_for(sys: &dyn System) -> Self {
        let d = sys.dim();
        let size = |p: usize| (1..=d).fold(1.0f64, |acc, i| acc * (p + i) as f64 / i as f64);
        let degrees: Vec<usize> = if d <= 2 {
            (8..=60).step_by(3).collect()
        } else {
            (2..=20).collect()
        };
        let mut dictionaries: Vec<DictionarySpec> = degrees
            .into_iter()
            .filter(|&p| size(p) <= MAX_DEFAULT_OBSERVABLES as f64)
            .map(|p| DictionarySpec::Polynomial(PolynomialSpec::legendre(p)))
            .collect();
        dictionaries.extend(
            [100, 200, 400]
                .into_iter()
                .filter(|&c| c + d <= MAX_DEFAULT_OBSERVABLES)
                .map(|c| DictionarySpec::Rbf(RbfSpec::halton(c))),
        );
        // A switched system's kinks: Legendre 2 with switch integrals, allowed twice the
        // size (they are worth it: on cable3 the integrals of degree 3, 532 observables,
        // are x6.5 more accurate after one step than those of degree 2, 196).
        if crate::observables::switching::SwitchDictionary::check_system(sys).is_ok() {
            dictionaries.extend(
                [2, 3]
                    .into_iter()
                    .map(|degree| crate::observables::switching::SwitchSpec {
                        degree,
                        ..Default::default()
                    })
                    .filter(|spec| {
                        size(2) + spec.count(d, sys.n_switches()) as f64
                            <= 2.0 * MAX_DEFAULT_OBSERVABLES as f64
                    })
                    .map(|spec| {
                        DictionarySpec::Union(vec![
                            DictionarySpec::Polynomial(PolynomialSpec::legendre(2)),
                            DictionarySpec::Switch(spec),
                        ])
                    }),
            );
        }
        Self {
            dictionaries,
            rconds: vec![Some(0.0), Some(1e-13), Some(1e-11), None],
            rollout_steps: ROLLOUT_STEPS,
        }
    }

    /// A polynomial dictionary of each of `degrees` (one basis and index set for all).
    pub fn polynomials(
        degrees: &[usize],
        basis: PolyBasis,
        index_set: IndexSet,
    ) -> Vec<DictionarySpec> {
        degrees
            .iter()
            .map(|&degree| {
                DictionarySpec::Polynomial(PolynomialSpec {
                    degree,
                    basis,
                    index_set,
                    angles: 0,
                })
            })
            .collect()
    }

    /// The grid with `dictionary` among its candidates (once).
    pub fn with_candidate(mut self, dictionary: DictionarySpec) -> Self {
        if !self.dictionaries.contains(&dictionary) {
            self.dictionaries.push(dictionary);
        }
        self
    }

    /// The grid with the coordinates `angles` ([`PolynomialSpec::angles`]) in every
    /// polynomial dictionary, those inside unions included.
    pub fn with_angles(mut self, angles: u32) -> Self {
        for d in &mut self.dictionaries {
            d.set_angles(angles);
        }
        self
    }

    /// Checks the grid: at least one dictionary and one cut-off, each cut-off in `[0, 1)`.
    pub fn check(&self) -> Result<()> {
        if self.dictionaries.is_empty() || self.rconds.is_empty() {
            return Err(Error::invalid(
                "selection grid",
                format!(
                    "{} dictionaries x {} cut-offs",
                    self.dictionaries.len(),
                    self.rconds.len()
                ),
                "at least one dictionary and one cut-off",
            ));
        }
        if self.rollout_steps == 0 {
            return Err(Error::invalid("selection rollout steps", 0, "at least 1"));
        }
        for r in &self.rconds {
            KdeOptions {
                rcond: *r,
                ..KdeOptions::default()
            }
            .check()?;
        }
        Ok(())
    }
}

/// One candidate's scores on the held-out pairs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Score {
    pub dictionary: DictionarySpec,
    /// The cut-off asked for (`None`: the solver's default) and the one used.
    pub rcond: Option<f64>,
    pub rcond_used: f64,
    pub observables: usize,
    pub rank: usize,
    /// Mean squared one-step error of the state rows on the held-out pairs.
    pub holdout_one_step_mse: f64,
    /// Re-encoded rollout MAE at the last selection step, each state divided by its box
    /// width and averaged over the states.
    pub holdout_rollout_error: f64,
    /// Seconds to lift, reduce and solve (the decomposition shared by the cut-offs is
    /// counted once, with the first).
    pub seconds: f64,
}

/// What the selection saw and chose.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Selection {
    pub criterion: &'static str,
    pub holdout_every: usize,
    pub n_fit: usize,
    pub n_holdout: usize,
    pub rollout_starts: usize,
    pub rollout_steps: usize,
    pub scores: Vec<Score>,
    /// Index of the chosen candidate in `scores`.
    pub chosen: usize,
    pub seconds: f64,
}

impl Selection {
    /// The chosen candidate.
    pub fn choice(&self) -> &Score {
        &self.scores[self.chosen]
    }
}

/// Row-major pairs split by position: every [`HOLDOUT_EVERY`]-th held out (`xh`, `yh`), the
/// rest to fit (`xf`, `yf`); both halves stay spread over the region.
pub struct Holdout {
    pub xf: Vec<f64>,
    pub yf: Vec<f64>,
    pub xh: Vec<f64>,
    pub yh: Vec<f64>,
}

impl Holdout {
    /// The split of the pairs `(x, fx)` of `d`-D states; `what` names the user in the
    /// error when none is left to hold out.
    pub fn split(x: &[f64], fx: &[f64], d: usize, what: &str) -> Result<Self> {
        let n = x.len() / d;
        let mut h = Self {
            xf: Vec::new(),
            yf: Vec::new(),
            xh: Vec::new(),
            yh: Vec::new(),
        };
        for i in 0..n {
            let (a, b) = (&x[i * d..(i + 1) * d], &fx[i * d..(i + 1) * d]);
            if i % HOLDOUT_EVERY == HOLDOUT_EVERY - 1 {
                h.xh.extend_from_slice(a);
                h.yh.extend_from_slice(b);
            } else {
                h.xf.extend_from_slice(a);
                h.yf.extend_from_slice(b);
            }
        }
        if h.xh.is_empty() {
            return Err(Error::EmptySampleSet(format!(
                "{n} samples leave none to hold out for {what} (at least {HOLDOUT_EVERY} needed)"
            )));
        }
        Ok(h)
    }
}

/// Scores every candidate of `opts` on the pairs `(x, fx)` (row-major, in QMC order) split
/// into a fitting and a held-out part, each solved with `solver`, and chooses one.
pub fn select(
    compute: &dyn Compute,
    setup: &Setup,
    x: &[f64],
    fx: &[f64],
    opts: &SelectOptions,
    solver: Solver,
    progress: &dyn Progress,
) -> Result<Selection> {
    opts.check()?;
    let t0 = Instant::now();
    let sys = setup.sys.as_ref();
    let d = sys.dim();
    let Holdout { xf, yf, xh, yh } = Holdout::split(x, fx, d, "the selection")?;
    let (n_fit, n_holdout) = (xf.len() / d, xh.len() / d);
    let starts = n_holdout.min(ROLLOUT_STARTS);
    let x0 = &xh[..starts * d];
    let truth =
        crate::backend::cpu::Cpu.trajectories(sys, &setup.integrator, x0, opts.rollout_steps)?;
    let widths: Vec<f64> = sys.bounds().iter().map(|b| b.width()).collect();

    let total = (opts.dictionaries.len() * opts.rconds.len()) as u64;
    progress.begin("selection on held-out pairs", Some(total));
    let mut scores = Vec::new();
    for spec in &opts.dictionaries {
        let t = Instant::now();
        let dict = spec.build(sys)?;
        let m = dict.dim();
        let factor = reduce(compute, &dict, solver, &xf, &yf)?;
        let dec = Decomposition::new(&factor, solver)?;
        let mut zh = vec![0.0; n_holdout * m];
        dict.lift_batch(&xh, &mut zh)?;
        let mut first = true;
        for &rcond in &opts.rconds {
            let t_solve = Instant::now();
            let used = KdeOptions { solver, rcond }.cutoff(factor.n_samples(), factor.regressors());
            let k = dec.solve(used)?;
            // One step on the held-out pairs: the state rows of A z(x) against F(x).
            let mut sq = 0.0;
            for (z, y) in zh.chunks_exact(m).zip(yh.chunks_exact(d)) {
                for (i, yi) in y.iter().enumerate() {
                    let p: f64 = k.a.row(i).iter().zip(z).map(|(a, z)| a * z).sum();
                    sq += (p - yi) * (p - yi);
                }
            }
            let one_step = sq / (n_holdout * d) as f64;
            let rollout = match predict(
                Model::autonomous(&k.a),
                &dict,
                x0,
                opts.rollout_steps,
                Rollout::Reencode,
            )
            .and_then(|p| mae(&p, &truth))
            {
                Ok(stats) => {
                    let last = &stats.mean[opts.rollout_steps];
                    let e = last.iter().zip(&widths).map(|(e, w)| e / w).sum::<f64>() / d as f64;
                    if e.is_finite() {
                        e
                    } else {
                        f64::INFINITY
                    }
                }
                // A rollout that leaves the finite numbers scores as the worst.
                Err(Error::NonFinite { .. }) => f64::INFINITY,
                Err(e) => return Err(e),
            };
            let seconds = if first {
                t.elapsed().as_secs_f64()
            } else {
                t_solve.elapsed().as_secs_f64()
            };
            first = false;
            scores.push(Score {
                dictionary: spec.clone(),
                rcond,
                rcond_used: used,
                observables: m,
                rank: k.diagnostics.rank,
                holdout_one_step_mse: if one_step.is_finite() {
                    one_step
                } else {
                    f64::INFINITY
                },
                holdout_rollout_error: rollout,
                seconds,
            });
            progress.advance(scores.len() as u64);
        }
    }
    progress.finish();
    let chosen = (0..scores.len())
        .min_by(|&a, &b| {
            let (sa, sb) = (&scores[a], &scores[b]);
            sa.holdout_rollout_error
                .total_cmp(&sb.holdout_rollout_error)
                .then(sa.observables.cmp(&sb.observables))
        })
        .unwrap_or(0);
    if !scores[chosen].holdout_rollout_error.is_finite() {
        return Err(Error::NonFinite {
            context: "every candidate's held-out rollout (no model to choose)".into(),
        });
    }
    Ok(Selection {
        criterion: "held-out re-encoded rollout error at the last selection step (box-relative, mean over states); ties: fewer observables",
        holdout_every: HOLDOUT_EVERY,
        n_fit,
        n_holdout,
        rollout_starts: starts,
        rollout_steps: opts.rollout_steps,
        scores,
        chosen,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

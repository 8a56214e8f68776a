//! A gradient-based optimiser of any [`Problem`] with a held-out error: Adam or L-BFGS
//! (two-loop recursion, Armijo backtracking), keeping the step with the lowest validation
//! error and stopping on a plateau of it ([`EarlyStop`]). Variable projection
//! ([`super::varpro`]) is its main user.

use std::collections::VecDeque;
use std::time::Instant;

use serde::Serialize;

use super::adam::Adam;
use super::options::Optimizer;
use super::options::VarproConfig;
use crate::error::{Error, Result};

/// A function with its gradient, and a validation error of each point it evaluates.
pub trait Problem {
    /// What a kept step carries (for the encoder: the encoder and its `A*`).
    type Point;
    /// `J`, `∇J` and the point at parameters `theta`.
    fn eval(&self, theta: &[f64]) -> Result<Evaluated<Self::Point>>;
    /// The error that early stopping watches (lower is better).
    fn validate(&self, point: &Self::Point) -> Result<f64>;
}

/// One evaluation of a [`Problem`].
pub struct Evaluated<P> {
    pub value: f64,
    pub gradient: Vec<f64>,
    pub point: P,
}

/// One accepted optimiser step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// 1-based (0 is the start).
    pub step: usize,
    pub value: f64,
    pub validation: f64,
    /// Largest parameter change of the step.
    pub step_max: f64,
    /// Evaluations of `J` the step took (line search included).
    pub evaluations: usize,
    pub seconds: f64,
}

/// Why [`optimize`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    /// The configured number of steps.
    Steps,
    /// `patience` steps without a validation improvement.
    Plateau,
    /// No step along the search direction (or steepest descent) lowered `J`: a (local)
    /// minimum at the resolution of the parameters.
    NoDescent,
    /// A non-finite `J` at every trial step.
    NonFinite,
}

/// The best point seen by validation, and the run of steps.
pub struct Outcome<P> {
    /// Step of the kept point (0: the start).
    pub best_step: usize,
    pub best_validation: f64,
    pub best: P,
    pub best_theta: Vec<f64>,
    /// The validation error of the start (step 0).
    pub start_validation: f64,
    pub records: Vec<StepRecord>,
    pub stop: StopReason,
}

/// Keeps the item of lowest validation error and counts the steps since it improved by a
/// relative `tolerance`.
#[derive(Debug)]
pub struct EarlyStop<T> {
    patience: usize,
    tolerance: f64,
    best: Option<(usize, f64, T)>,
    /// Best value the patience counter compares with (improves by `tolerance` only).
    mark: f64,
    stale: usize,
}

impl<T> EarlyStop<T> {
    pub fn new(patience: usize, tolerance: f64) -> Self {
        Self {
            patience,
            tolerance,
            best: None,
            mark: f64::INFINITY,
            stale: 0,
        }
    }

    /// Offers step `step` with validation error `val`; `item` is built only when it is the
    /// best so far. Returns whether to go on (false: `patience` steps without an
    /// improvement). A non-finite `val` is never kept.
    pub fn offer(&mut self, step: usize, val: f64, item: impl FnOnce() -> T) -> bool {
        if val.is_finite() && self.best.as_ref().is_none_or(|b| val < b.1) {
            self.best = Some((step, val, item()));
        }
        if val.is_finite() && val < self.mark * (1.0 - self.tolerance) {
            self.mark = val;
            self.stale = 0;
        } else {
            self.stale += 1;
        }
        self.patience == 0 || self.stale < self.patience
    }

    /// The kept step, its error and item.
    pub fn into_best(self) -> Option<(usize, f64, T)> {
        self.best
    }
}

/// Armijo's sufficient-decrease constant and the most halvings of a line search.
const ARMIJO: f64 = 1e-4;
const MAX_HALVINGS: usize = 30;

/// Minimises `problem` from `theta` (whose evaluation is `start`), keeping the point of
/// lowest validation error (the start included); `on_step` sees each accepted step.
pub fn optimize<P: Problem>(
    problem: &P,
    theta: Vec<f64>,
    start: Evaluated<P::Point>,
    settings: &VarproConfig,
    on_step: &mut dyn FnMut(&StepRecord, &P::Point),
) -> Result<Outcome<P::Point>> {
    if !(settings.lr.is_finite() && settings.lr > 0.0) {
        return Err(Error::invalid(
            "varpro.lr",
            settings.lr,
            "a finite number > 0",
        ));
    }
    let mut keeper = EarlyStop::new(settings.patience, settings.tolerance);
    let val0 = problem.validate(&start.point)?;
    let mut theta = theta;
    let Evaluated {
        value: mut f,
        gradient: mut g,
        point,
    } = start;
    keeper.offer(0, val0, || (point, theta.clone()));
    let mut records = Vec::new();
    let mut stop = StopReason::Steps;
    // Adam's moments; L-BFGS's pairs.
    let mut adam = Adam::<f64>::default();
    let mut pairs: VecDeque<(Vec<f64>, Vec<f64>)> = VecDeque::new();
    for step in 1..=settings.steps {
        let t = Instant::now();
        let (next, evaluations) = match settings.optimizer {
            Optimizer::Adam => {
                let mut next = [theta.clone()];
                adam.step(&mut next, std::slice::from_ref(&g), &[true], settings.lr);
                let [next] = next;
                match finite(problem.eval(&next))? {
                    Some(e) => (Some((next, e)), 1),
                    None => {
                        stop = StopReason::NonFinite;
                        break;
                    }
                }
            }
            Optimizer::Lbfgs => {
                let mut dir = lbfgs_direction(&g, &pairs);
                let mut searched = line_search(problem, &theta, f, &g, &dir, settings.lr)?;
                if searched.0.is_none() && !pairs.is_empty() {
                    // The quasi-Newton direction failed: forget the curvature and try
                    // steepest descent once.
                    pairs.clear();
                    dir = lbfgs_direction(&g, &pairs);
                    let again = line_search(problem, &theta, f, &g, &dir, settings.lr)?;
                    searched = (again.0, searched.1 + again.1, again.2);
                }
                if searched.0.is_none() {
                    stop = if searched.2 {
                        StopReason::NonFinite
                    } else {
                        StopReason::NoDescent
                    };
                    break;
                }
                (searched.0, searched.1)
            }
        };
        let Some((next, e)) = next else { break };
        let step_max = next
            .iter()
            .zip(&theta)
            .fold(0.0f64, |a, (x, y)| a.max((x - y).abs()));
        if settings.optimizer == Optimizer::Lbfgs {
            let s: Vec<f64> = next.iter().zip(&theta).map(|(a, b)| a - b).collect();
            let y: Vec<f64> = e.gradient.iter().zip(&g).map(|(a, b)| a - b).collect();
            // Keep only pairs of positive curvature (the inverse Hessian stays positive
            // definite).
            if dot(&s, &y) > 1e-12 * norm(&s) * norm(&y) {
                pairs.push_back((s, y));
                if pairs.len() > settings.memory.max(1) {
                    pairs.pop_front();
                }
            }
        }
        let val = problem.validate(&e.point)?;
        let rec = StepRecord {
            step,
            value: e.value,
            validation: val,
            step_max,
            evaluations,
            seconds: t.elapsed().as_secs_f64(),
        };
        on_step(&rec, &e.point);
        records.push(rec);
        theta = next;
        f = e.value;
        g = e.gradient;
        let point = e.point;
        let go_on = keeper.offer(step, val, || (point, theta.clone()));
        if !go_on {
            stop = StopReason::Plateau;
            break;
        }
    }
    let (best_step, best_validation, (best, best_theta)) =
        keeper.into_best().ok_or_else(|| Error::NonFinite {
            context: "every validation error of B-KDE".into(),
        })?;
    Ok(Outcome {
        best_step,
        best_validation,
        best,
        best_theta,
        start_validation: val0,
        records,
        stop,
    })
}

/// An evaluation with a finite value, `None` for a non-finite one: a non-finite `J`, or
/// a point whose lifted rows or `A*` are not finite (the trial step is then too long);
/// other errors stay errors.
fn finite<P>(e: Result<Evaluated<P>>) -> Result<Option<Evaluated<P>>> {
    match e {
        Ok(e) if e.value.is_finite() && e.gradient.iter().all(|g| g.is_finite()) => Ok(Some(e)),
        Ok(_) | Err(Error::NonFinite { .. }) => Ok(None),
        Err(e) => Err(e),
    }
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// The L-BFGS direction `−H g` by the two-loop recursion, `H_0 = γ I` with `γ = sᵀy / yᵀy`
/// of the newest pair (steepest descent without pairs).
fn lbfgs_direction(g: &[f64], pairs: &VecDeque<(Vec<f64>, Vec<f64>)>) -> Vec<f64> {
    let mut q = g.to_vec();
    let mut alphas = Vec::with_capacity(pairs.len());
    for (s, y) in pairs.iter().rev() {
        let rho = 1.0 / dot(y, s);
        let a = rho * dot(s, &q);
        for (qi, yi) in q.iter_mut().zip(y) {
            *qi -= a * yi;
        }
        alphas.push((rho, a));
    }
    let gamma = pairs.back().map_or(1.0, |(s, y)| dot(s, y) / dot(y, y));
    for v in &mut q {
        *v *= gamma;
    }
    for ((s, y), (rho, a)) in pairs.iter().zip(alphas.into_iter().rev()) {
        let b = rho * dot(y, &q);
        for (qi, si) in q.iter_mut().zip(s) {
            *qi += (a - b) * si;
        }
    }
    q.iter().map(|v| -v).collect()
}

type Searched<P> = (Option<(Vec<f64>, Evaluated<P>)>, usize, bool);

/// Backtracking from `t = 1` (capped so that no parameter moves more than `max_step` on a
/// steepest-descent direction) until Armijo's condition holds. Returns the point, the
/// evaluations taken, and whether every trial was non-finite.
fn line_search<P: Problem>(
    problem: &P,
    theta: &[f64],
    f: f64,
    g: &[f64],
    dir: &[f64],
    max_step: f64,
) -> Result<Searched<P::Point>> {
    let slope = dot(g, dir);
    if !(slope < 0.0) {
        return Ok((None, 0, false));
    }
    let dmax = dir.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    // No parameter moves more than `max_step` in one step (a trust region in the
    // ∞-norm): the first, steepest-descent direction has no length of its own, and the
    // exact A* makes J steep in a few directions.
    let mut t = if dmax > max_step {
        max_step / dmax
    } else {
        1.0
    };
    let mut evaluations = 0;
    let mut all_nonfinite = true;
    for _ in 0..MAX_HALVINGS {
        let next: Vec<f64> = theta.iter().zip(dir).map(|(x, d)| x + t * d).collect();
        evaluations += 1;
        if let Some(e) = finite(problem.eval(&next))? {
            all_nonfinite = false;
            if e.value <= f + ARMIJO * t * slope {
                return Ok((Some((next, e)), evaluations, false));
            }
        }
        t *= 0.5;
    }
    Ok((None, evaluations, all_nonfinite))
}

#[cfg(test)]
mod tests {
    use super::super::options::Objective;
    use super::*;

    /// A quadratic whose validation error falls until step `k` and rises after it.
    struct Bowl {
        k: usize,
        calls: std::cell::Cell<usize>,
    }

    impl Problem for Bowl {
        type Point = usize;
        fn eval(&self, theta: &[f64]) -> Result<Evaluated<usize>> {
            let c = self.calls.get();
            self.calls.set(c + 1);
            Ok(Evaluated {
                value: theta.iter().map(|v| v * v).sum(),
                gradient: theta.iter().map(|v| 2.0 * v).collect(),
                point: c,
            })
        }
        fn validate(&self, p: &usize) -> Result<f64> {
            Ok((*p as f64 - self.k as f64).abs())
        }
    }

    #[test]
    fn early_stopping_keeps_the_best_step_and_stops_on_a_plateau() {
        let bowl = Bowl {
            k: 4,
            calls: std::cell::Cell::new(0),
        };
        let theta = vec![1.0, -2.0, 0.5];
        let start = bowl.eval(&theta).unwrap();
        let settings = VarproConfig {
            steps: 50,
            optimizer: Optimizer::Adam,
            lr: 1e-2,
            memory: 5,
            patience: 3,
            tolerance: 0.0,
            objective: Objective::State,
        };
        let mut seen = 0;
        let out = optimize(&bowl, theta, start, &settings, &mut |_, _| seen += 1).unwrap();
        // Adam evaluates once per step: point k is step k.
        assert_eq!(out.best_step, 4);
        assert_eq!(out.best, 4);
        assert_eq!(out.best_validation, 0.0);
        assert_eq!(out.stop, StopReason::Plateau);
        assert_eq!(seen, 7, "steps 5, 6, 7 did not improve: stop after 7");
        assert_eq!(out.records.len(), 7);
    }

    #[test]
    fn lbfgs_minimises_a_quadratic_and_adam_descends() {
        // An ill-conditioned quadratic: L-BFGS reaches its minimum in a few steps.
        struct Quad;
        impl Problem for Quad {
            type Point = f64;
            fn eval(&self, t: &[f64]) -> Result<Evaluated<f64>> {
                let w = [1.0, 10.0, 100.0, 1000.0];
                let v: f64 = t
                    .iter()
                    .zip(w)
                    .map(|(x, w)| w * (x - 1.0) * (x - 1.0))
                    .sum();
                Ok(Evaluated {
                    value: v,
                    gradient: t.iter().zip(w).map(|(x, w)| 2.0 * w * (x - 1.0)).collect(),
                    point: v,
                })
            }
            fn validate(&self, p: &f64) -> Result<f64> {
                Ok(*p)
            }
        }
        let theta = vec![0.0; 4];
        let mut settings = VarproConfig {
            steps: 60,
            optimizer: Optimizer::Lbfgs,
            lr: 0.5,
            memory: 8,
            patience: 0,
            tolerance: 0.0,
            objective: Objective::State,
        };
        let out = optimize(
            &Quad,
            theta.clone(),
            Quad.eval(&theta).unwrap(),
            &settings,
            &mut |_, _| {},
        )
        .unwrap();
        assert!(
            out.best_validation < 1e-12,
            "L-BFGS: {}",
            out.best_validation
        );
        assert!(out.best_theta.iter().all(|x| (x - 1.0).abs() < 1e-6));
        settings.optimizer = Optimizer::Adam;
        settings.lr = 1e-2;
        let out = optimize(
            &Quad,
            theta.clone(),
            Quad.eval(&theta).unwrap(),
            &settings,
            &mut |_, _| {},
        )
        .unwrap();
        assert!(
            out.best_validation < 1111.0 * 0.5,
            "Adam: {}",
            out.best_validation
        );
        assert_eq!(out.stop, StopReason::Steps);
    }

    /// A trial point whose evaluation is not finite (here: an error, as a lift that
    /// overflows gives) makes the line search step shorter instead of ending the run;
    /// Adam, which cannot shorten its step, stops with `non-finite` and keeps its best.
    #[test]
    fn non_finite_trial_points_shorten_the_step() {
        struct Cliff;
        impl Problem for Cliff {
            type Point = f64;
            fn eval(&self, t: &[f64]) -> Result<Evaluated<f64>> {
                if t.iter().any(|x| x.abs() > 2.0) {
                    return Err(Error::NonFinite {
                        context: "lifted states".into(),
                    });
                }
                let v: f64 = t.iter().map(|x| (x - 1.5) * (x - 1.5)).sum();
                Ok(Evaluated {
                    value: v,
                    gradient: t.iter().map(|x| 2.0 * (x - 1.5)).collect(),
                    point: v,
                })
            }
            fn validate(&self, p: &f64) -> Result<f64> {
                Ok(*p)
            }
        }
        let theta = vec![-1.0, 0.0];
        let mut settings = VarproConfig {
            steps: 40,
            optimizer: Optimizer::Lbfgs,
            lr: 100.0,
            memory: 5,
            patience: 0,
            tolerance: 0.0,
            objective: Objective::State,
        };
        let start = Cliff.eval(&theta).unwrap();
        let out = optimize(&Cliff, theta.clone(), start, &settings, &mut |_, _| {}).unwrap();
        assert!(out.best_validation < 1e-12, "{}", out.best_validation);
        settings.optimizer = Optimizer::Adam;
        settings.lr = 3.0;
        let start = Cliff.eval(&theta).unwrap();
        let out = optimize(&Cliff, theta, start, &settings, &mut |_, _| {}).unwrap();
        assert_eq!(out.stop, StopReason::NonFinite);
        assert_eq!(out.best_step, 0);
    }

    #[test]
    fn a_plateau_counts_only_improvements_beyond_the_tolerance() {
        let mut es = EarlyStop::new(2, 0.1);
        assert!(es.offer(0, 1.0, || 0));
        assert!(es.offer(1, 0.95, || 1)); // best, but not 10 % better: stale 1
        assert!(!es.offer(2, 0.94, || 2)); // stale 2: stop
        assert_eq!(es.into_best().map(|b| b.2), Some(2));
        let mut es = EarlyStop::new(0, 0.0);
        assert!(es.offer(0, f64::NAN, || 0));
        assert!(es.into_best().is_none());
    }
}

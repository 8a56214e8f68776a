//! Observables of a switched system that follow its switches: `z(x) = [x, g(x)]`, in one
//! of two forms ([`SwitchForm`]).
//!
//! **Integrals** (the default): `g_{m,i,k}(x) = q_k(x) · ∫_0^1 (1 − u)^m max(ŝ_i(u), 0) du`
//! for `m = 0, 1`, where `ŝ_i` is the piecewise-linear interpolant of the switching function
//! `s_i` (`System::switch_values`, a cable's stretch on cable3) through its values at the
//! states `x(τ_j)`, `τ_j = u_j dt`, `u_j = j / (n − 1)`, each drifted from `x` by one
//! classic RK4 step of the right-hand side `f` of size `τ_j` (each evaluation in the mode
//! of its own point). The integrals are exact for the interpolant.
//!
//! **Values**: `g_{j,i,k}(x) = max(s_i(x_j), 0) · q_k(x)`, `x_j = x + τ_j f(x + τ_j f(x) / 2)`
//! (a midpoint drift).
//!
//! In both, `q_k` are the constant and the Legendre polynomials of total degree up to `p`
//! on the box (`p = 0`: the constant alone).
//!
//! Why: the flow map of a switched system has kinks where a switch happens within the step
//! (a slack cable goes taut during `dt`), which no smooth dictionary follows (polynomials
//! and RBFs converge slowly across a kink). `max(s_i(x_j), 0)` puts a kink where the drifted
//! state crosses a switching surface, so the dictionary spans functions with kinks near
//! the flow map's own. The integrals are what a force that engages with the switch adds
//! over the step: `∫ max(s, 0)` to the velocity and `∫ (dt − τ) max(s, 0)` to the
//! position, so two of them stand for all the point values. On cable3 (measured,
//! docs/results/accuracy.md), Legendre 2 with the values at `n = 5`, `p = 1` (133 in all)
//! is ×70 more accurate than Legendre 3 (84) after one step and after ten; the integrals
//! at `n = 9`, `p = 3` (532 in all) are ×4.5 more accurate after one step than the values
//! at `n = 5`, `p = 3` (1,288), and ×2.9 after 100 steps.
//!
//! The drift is a cheap guess of where the step goes, not the flow: one step of `τ` where
//! the training pairs take `substeps` RK4 steps with the switches located. The integrals
//! need the path between the times and take RK4 (with the midpoint drift the same lift
//! was ×3.8 less accurate after one step on cable3, measured in NumPy); the values gain
//! nothing from it (the same within 5 %) and keep the midpoint.
//!
//! A system with a WGSL piece is lifted for the GPU's Gram kernel too: a drift pass
//! (`shaders/switch_pre.wgsl`) calls the piece's `rhs` and `switch_value` in f32 once per
//! row, and `shaders/z_switch.wgsl` multiplies what it wrote by the polynomials.

use std::sync::Arc;

use serde_json::json;

use crate::error::{Error, Result};
use crate::observables::polynomial::{PolynomialDictionary, PolynomialSpec};
use crate::observables::{Observables, ShaderLift, MAX_STATE_DIM};
use crate::system::System;

/// Largest number of drift times a [`SwitchDictionary`] takes.
pub const MAX_TIMES: usize = 64;

/// Largest number of observables a [`SwitchDictionary`] builds (as polynomials).
pub const MAX_OBSERVABLES: usize = crate::observables::polynomial::MAX_TERMS;

// The error messages spell these limits out.
const _: () = assert!(MAX_TIMES == 64 && MAX_STATE_DIM == 32 && MAX_OBSERVABLES == 20_000);

/// Which switch observables: `times` drift times over `[0, dt]` (`n`; the values take 1,
/// only `τ = 0`, the integrals at least 2), `form`, multiplied by the Legendre polynomials
/// of total degree up to `degree`. Each has `k × switches × C(d + degree, d)` observables,
/// `k = times` for the values and `2` for the integrals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SwitchSpec {
    pub times: usize,
    pub degree: usize,
    pub form: SwitchForm,
}

/// What a switch observable is made of (defined with the lifts' vocabulary,
/// [`crate::observables::ShaderLift`], which names it).
pub use crate::observables::SwitchForm;

impl SwitchForm {
    /// Observables per switch and multiplier for `times` drift times.
    pub fn per_switch(self, times: usize) -> usize {
        match self {
            Self::Integrals => 2,
            Self::Values => times,
        }
    }
}

impl Default for SwitchSpec {
    /// The integrals over `τ = 0, dt / 8, …, dt`, times the affine functions.
    fn default() -> Self {
        Self {
            times: 9,
            degree: 1,
            form: SwitchForm::Integrals,
        }
    }
}

impl SwitchSpec {
    /// Observables after the state for a system of `d` states and `switches` switching
    /// functions.
    pub fn count(&self, d: usize, switches: usize) -> usize {
        let multipliers = match self.degree {
            0 => 1,
            p => (1..=d).fold(1usize, |acc, i| acc.saturating_mul(p + i) / i),
        };
        self.form
            .per_switch(self.times)
            .saturating_mul(switches)
            .saturating_mul(multipliers)
    }
}

/// The switch observables of one system ([module docs](self)).
#[derive(Clone)]
pub struct SwitchDictionary {
    system: Arc<dyn System>,
    /// The system's WGSL piece, for the GPU's shader lift (`None`: lifted on the host).
    wgsl: Option<crate::system::Wgsl>,
    spec: SwitchSpec,
    /// The multipliers of degree 2 and more, with `x` and the constant (`None` below 2).
    poly: Option<PolynomialDictionary>,
    taus: Vec<f64>,
}

impl std::fmt::Debug for SwitchDictionary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SwitchDictionary")
            .field("system", &self.system.name())
            .field("spec", &self.spec)
            .finish()
    }
}

impl PartialEq for SwitchDictionary {
    /// The same observables: the same spec of a system of the same name and parameters.
    fn eq(&self, other: &Self) -> bool {
        self.spec == other.spec
            && self.system.name() == other.system.name()
            && self.system.params() == other.system.params()
    }
}

impl SwitchDictionary {
    /// Whether `sys` can have switch observables: switching functions, a right-hand side,
    /// at most [`MAX_STATE_DIM`] states and a copy bkde can keep (returned); the reason as
    /// an error otherwise.
    pub fn check_system(sys: &dyn System) -> Result<Arc<dyn System>> {
        let name = sys.name();
        if sys.n_switches() == 0 {
            return Err(Error::invalid(
                "switch observables",
                format!("{name}, which has no switching functions"),
                "a switched system (switching functions in its definition)",
            ));
        }
        if !sys.has_dynamics() {
            return Err(Error::invalid(
                "switch observables",
                format!("{name}, which has no right-hand side"),
                "a system with a right-hand side (the drift uses it)",
            ));
        }
        if sys.dim() > MAX_STATE_DIM {
            return Err(Error::invalid("state dimension", sys.dim(), "at most 32"));
        }
        sys.shared().ok_or_else(|| {
            Error::invalid(
                "switch observables",
                format!("{name}, which bkde cannot keep a copy of"),
                "a built-in system or one from a file",
            )
        })
    }

    /// The switch observables of `sys` (a system with switching functions and a
    /// right-hand side bkde can share).
    pub fn new(sys: &dyn System, spec: SwitchSpec) -> Result<Self> {
        let system = Self::check_system(sys)?;
        let (least, expected) = match spec.form {
            SwitchForm::Values => (1, "1 to 64 for the values"),
            SwitchForm::Integrals => (2, "2 to 64 for the integrals"),
        };
        if spec.times < least || spec.times > MAX_TIMES {
            return Err(Error::invalid("switch times", spec.times, expected));
        }
        let poly = match spec.degree {
            0 | 1 => None,
            p => Some(PolynomialDictionary::new(
                sys.bounds(),
                PolynomialSpec::legendre(p),
            )?),
        };
        let n = spec.times;
        let count = spec.count(sys.dim(), sys.n_switches());
        if count > MAX_OBSERVABLES {
            let per = spec.form.per_switch(n);
            let what = match spec.form {
                SwitchForm::Values => format!("{n} times"),
                SwitchForm::Integrals => "2 integrals".to_string(),
            };
            return Err(Error::invalid(
                "switch observables",
                format!(
                    "{count} ({what} x {} switches x {} polynomials)",
                    sys.n_switches(),
                    count / (per * sys.n_switches())
                ),
                "at most 20,000 (a lower degree, or fewer times)",
            ));
        }
        let taus = (0..n)
            .map(|j| match n {
                1 => 0.0,
                _ => sys.dt() * j as f64 / (n - 1) as f64,
            })
            .collect();
        Ok(Self {
            wgsl: sys.wgsl(),
            system,
            spec,
            poly,
            taus,
        })
    }

    pub fn spec(&self) -> SwitchSpec {
        self.spec
    }

    /// Multipliers per switch and time ([`multipliers`]).
    fn multipliers(&self) -> usize {
        multipliers(self.poly.as_ref(), self.spec.degree, self.system.dim())
    }

    /// Observables after the state.
    pub fn count(&self) -> usize {
        self.spec.form.per_switch(self.taus.len()) * self.system.n_switches() * self.multipliers()
    }

    /// `x` drifted by one step of `τ` into `out`: the midpoint step `x + τ f(x + τ f(x) / 2)`
    /// for the values, the classic RK4 step for the integrals; each `f` in its point's mode.
    /// `scratch` holds at least `3 d + switches`.
    fn drift(&self, x: &[f64], tau: f64, out: &mut [f64], scratch: &mut [f64]) {
        let d = x.len();
        let (k, rest) = scratch.split_at_mut(d);
        let (acc, rest) = rest.split_at_mut(d);
        let (at, switches) = rest.split_at_mut(d);
        let sys = self.system.as_ref();
        sys.rhs(x, sys.mode(x, switches), k);
        match self.spec.form {
            SwitchForm::Values => {
                for c in 0..d {
                    at[c] = x[c] + 0.5 * tau * k[c];
                }
                sys.rhs(at, sys.mode(at, switches), k);
                for c in 0..d {
                    out[c] = x[c] + tau * k[c];
                }
            }
            SwitchForm::Integrals => {
                // k1; then k2, k3 at the midpoints and k4 at the end, summed 1, 2, 2, 1.
                acc.copy_from_slice(k);
                for (h, w) in [(0.5, 2.0), (0.5, 2.0), (1.0, 1.0)] {
                    for c in 0..d {
                        at[c] = x[c] + h * tau * k[c];
                    }
                    sys.rhs(at, sys.mode(at, switches), k);
                    for c in 0..d {
                        acc[c] += w * k[c];
                    }
                }
                for c in 0..d {
                    out[c] = x[c] + tau / 6.0 * acc[c];
                }
            }
        }
    }
}

/// `∫ max(l, 0)` and `∫ (1 − u) max(l, 0)` over `[u0, u1]`, `l` linear from `a` at `u0` to
/// `b` at `u1` (exact: the positive part is one linear piece, the second integrand a
/// quadratic, which Simpson's rule integrates exactly).
pub fn hinge_moments(u0: f64, u1: f64, a: f64, b: f64) -> (f64, f64) {
    let (c0, l0, c1, l1) = if a >= 0.0 && b >= 0.0 {
        (u0, a, u1, b)
    } else if a <= 0.0 && b <= 0.0 {
        return (0.0, 0.0);
    } else {
        // One end strictly positive, the other strictly negative: `a − b` is not zero.
        let uc = u0 + (u1 - u0) * a / (a - b);
        if a > 0.0 {
            (u0, a, uc, 0.0)
        } else {
            (uc, 0.0, u1, b)
        }
    };
    let h = c1 - c0;
    let mid = 0.5 * (c0 + c1);
    let first = h * (l0 + l1) / 2.0;
    let second =
        h / 6.0 * ((1.0 - c0) * l0 + 4.0 * (1.0 - mid) * 0.5 * (l0 + l1) + (1.0 - c1) * l1);
    (first, second)
}

impl Observables for SwitchDictionary {
    fn state_dim(&self) -> usize {
        self.system.dim()
    }
    fn dim(&self) -> usize {
        self.system.dim() + self.count()
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        let d = x.len();
        let sys = self.system.as_ref();
        let ns = sys.n_switches();
        z[..d].copy_from_slice(x);
        let mut q = vec![1.0; self.multipliers()];
        match &self.poly {
            Some(p) => p.lift(x, &mut q),
            None if q.len() > 1 => q[..d].copy_from_slice(x),
            None => {}
        }
        let mut drifted = vec![0.0; d];
        let mut scratch = vec![0.0; 3 * d + ns];
        let mut s = vec![0.0; ns];
        let mut at = d;
        let mut put = |r: f64, at: &mut usize| {
            for (zj, &qk) in z[*at..*at + q.len()].iter_mut().zip(&q) {
                *zj = r * qk;
            }
            *at += q.len();
        };
        match self.spec.form {
            SwitchForm::Values => {
                for &tau in &self.taus {
                    self.drift(x, tau, &mut drifted, &mut scratch);
                    sys.switch_values(&drifted, &mut s);
                    for &si in &s {
                        put(si.max(0.0), &mut at);
                    }
                }
            }
            SwitchForm::Integrals => {
                let n = self.taus.len();
                let mut prev = vec![0.0; ns];
                let mut moments = vec![[0.0; 2]; ns];
                for (j, &tau) in self.taus.iter().enumerate() {
                    self.drift(x, tau, &mut drifted, &mut scratch);
                    sys.switch_values(&drifted, &mut s);
                    if j > 0 {
                        let (u0, u1) = ((j - 1) as f64 / (n - 1) as f64, j as f64 / (n - 1) as f64);
                        for i in 0..ns {
                            let (m0, m1) = hinge_moments(u0, u1, prev[i], s[i]);
                            moments[i][0] += m0;
                            moments[i][1] += m1;
                        }
                    }
                    prev.copy_from_slice(&s);
                }
                for m in 0..2 {
                    for moment in &moments {
                        put(moment[m], &mut at);
                    }
                }
            }
        }
    }
    fn shader_lift(&self) -> Option<ShaderLift<'_>> {
        let w = self.wgsl.as_ref()?;
        let poly = match &self.poly {
            None => None,
            Some(p) => match p.shader_lift()? {
                ShaderLift::Polynomial {
                    lo, scale, alphas, ..
                } => Some((lo, scale, alphas)),
                _ => return None,
            },
        };
        Some(ShaderLift::Switch {
            system: &w.source,
            params: &w.params,
            dim: self.system.dim(),
            switches: self.system.n_switches(),
            taus: &self.taus,
            form: self.spec.form,
            degree: self.spec.degree,
            multipliers: self.multipliers(),
            poly,
        })
    }
    fn describe(&self) -> serde_json::Value {
        json!({
            "kind": "switch",
            "times": self.spec.times,
            "form": self.spec.form.to_string(),
            "degree": self.spec.degree,
            "switches": self.system.n_switches(),
            "count": self.count(),
        })
    }
}

/// Multipliers per switch and time: the constant (degree 0), `[x, 1]` (degree 1: the
/// affine functions of `d` states), or the polynomials' lift `[x, 1, g_α]`.
fn multipliers(poly: Option<&PolynomialDictionary>, degree: usize, d: usize) -> usize {
    match (poly, degree) {
        (Some(p), _) => p.dim(),
        (None, 0) => 1,
        (None, _) => d + 1,
    }
}

//! Observables of a switched system that follow its switches: `z(x) = [x, g(x)]` with
//!
//! `g_{j,i,k}(x) = max(s_i(x_j), 0) · q_k(x)`,  `x_j = x + τ_j f(x + τ_j f(x) / 2)`,
//!
//! where `s_i` are the system's switching functions (`System::switch_values`, a cable's
//! stretch on cable3), `x_j` the state drifted by one midpoint step of its right-hand side
//! `f` (each evaluation in the mode of its own point) over `τ_j = j · dt / (n − 1)`,
//! `j = 0 … n − 1`, and `q_k` the constant and the Legendre polynomials of total degree up
//! to `p` on the box (`p = 0`: the constant alone).
//!
//! Why: the flow map of a switched system has kinks where a switch happens within the step
//! (a slack cable goes taut during `dt`), which no smooth dictionary follows (polynomials
//! and RBFs converge slowly across a kink). `max(s_i(x_j), 0)` puts a kink where the drifted
//! state crosses a switching surface, so the dictionary spans functions with kinks near
//! the flow map's own. On cable3 (measured, docs/results/accuracy.md), Legendre 2 with
//! these observables at `n = 5`, `p = 1` (133 in all) is ×70 more accurate than Legendre 3
//! (84) after one step and after ten.
//!
//! The drift is a cheap guess of where the step goes, not the flow: one midpoint step of
//! `dt` where the training pairs take `substeps` RK4 steps with the switches located.
//!
//! A system with a WGSL piece is lifted in the GPU's Gram kernel too
//! (`shaders/z_switch.wgsl`, calling the piece's `rhs` and `switch_value` in f32).

use std::sync::Arc;

use serde_json::json;

use crate::error::{Error, Result};
use crate::observables::{Observables, ShaderLift, MAX_STATE_DIM};
use crate::polynomial::{PolynomialDictionary, PolynomialSpec};
use crate::system::System;

/// Largest number of drift times a [`SwitchDictionary`] takes.
pub const MAX_TIMES: usize = 64;

/// Largest number of observables a [`SwitchDictionary`] builds (as polynomials).
pub const MAX_OBSERVABLES: usize = crate::polynomial::MAX_TERMS;

// The error messages spell these limits out.
const _: () = assert!(MAX_TIMES == 64 && MAX_STATE_DIM == 32 && MAX_OBSERVABLES == 20_000);

/// Which switch observables: `times` drift times over `[0, dt]` (`n`, at least 1; with 1
/// only `τ = 0`), multiplied by the Legendre polynomials of total degree up to `degree`.
/// Each has `times × switches × C(d + degree, d)` observables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SwitchSpec {
    pub times: usize,
    pub degree: usize,
}

impl Default for SwitchSpec {
    /// `τ = 0, dt / 4, …, dt`, times the affine functions.
    fn default() -> Self {
        Self {
            times: 5,
            degree: 1,
        }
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
        if spec.times == 0 || spec.times > MAX_TIMES {
            return Err(Error::invalid("switch times", spec.times, "1 to 64"));
        }
        let poly = match spec.degree {
            0 | 1 => None,
            p => Some(PolynomialDictionary::new(
                sys.bounds(),
                PolynomialSpec::legendre(p),
            )?),
        };
        let n = spec.times;
        let count = n * sys.n_switches() * multipliers(poly.as_ref(), spec.degree, sys.dim());
        if count > MAX_OBSERVABLES {
            return Err(Error::invalid(
                "switch observables",
                format!(
                    "{count} ({n} times x {} switches x {} polynomials)",
                    sys.n_switches(),
                    count / (n * sys.n_switches())
                ),
                "at most 20,000 (fewer times or a lower degree)",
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
        self.taus.len() * self.system.n_switches() * self.multipliers()
    }

    /// `x + τ f(x + τ f(x) / 2)` into `out`, each `f` in its point's mode.
    fn drift(&self, x: &[f64], tau: f64, out: &mut [f64], scratch: &mut [f64]) {
        let d = x.len();
        let (f, rest) = scratch.split_at_mut(d);
        let (mid, switches) = rest.split_at_mut(d);
        let sys = self.system.as_ref();
        sys.rhs(x, sys.mode(x, switches), f);
        for c in 0..d {
            mid[c] = x[c] + 0.5 * tau * f[c];
        }
        sys.rhs(mid, sys.mode(mid, switches), f);
        for c in 0..d {
            out[c] = x[c] + tau * f[c];
        }
    }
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
        let mut scratch = vec![0.0; 2 * d + ns];
        let mut s = vec![0.0; ns];
        let mut at = d;
        for &tau in &self.taus {
            self.drift(x, tau, &mut drifted, &mut scratch);
            sys.switch_values(&drifted, &mut s);
            for &si in &s {
                let r = si.max(0.0);
                for (zj, &qk) in z[at..at + q.len()].iter_mut().zip(&q) {
                    *zj = r * qk;
                }
                at += q.len();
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
            degree: self.spec.degree,
            multipliers: self.multipliers(),
            poly,
        })
    }
    fn describe(&self) -> serde_json::Value {
        json!({
            "kind": "switch",
            "times": self.spec.times,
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

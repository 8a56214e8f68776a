//! Systems whose dynamics live outside bkde: a simulator, or a function of the Python
//! package, called on blocks of states.
//!
//! An [`ExternalSystem`] is the box (and optionally an energy bound) bkde samples, plus one
//! of
//!
//! - a **flow map** `F(X) -> Y` (or `F(X, U) -> Y`): one `dt` of the user's simulator per
//!   state, bkde never integrates;
//! - a **right-hand side** `f(X) -> Ẋ` (or `f(X, U)`), which bkde integrates with its
//!   Runge–Kutta tableaux over whole blocks of states (each state's arithmetic is that of
//!   [`crate::integrate::Integrator`]'s one-state step; no switch location: a black box
//!   declares no switching surfaces);
//! - nothing: a data-only system (its box and names), fitted from data.
//!
//! bkde calls the functions ([`BlockFn`]) on at most [`ExternalSystem::block`] states at a
//! time, on the calling thread, and checks what they return: a failure or a non-finite value
//! is an [`Error::External`] naming the function and the block's rows. The experiments take
//! such a system like any other ([`super::SystemSpec::External`]); the integrator, the CPU
//! and the GPU compute route its work to the functions ([`System::external`]).

use std::sync::Arc;

use serde::Serialize;

use super::{check_dt, Interval, Mode, System};
use crate::error::{Error, Result};

/// A function bkde calls on a block of states: `out` (`n` rows) from the `n` states `x`
/// (row-major, `d` values each) and their inputs `u` (`p` values each; empty without
/// inputs). An implementation fills every value of `out` or returns an error.
pub trait BlockFn: Send + Sync {
    fn call(&self, x: &[f64], u: &[f64], out: &mut [f64]) -> Result<()>;
}

impl<F> BlockFn for F
where
    F: Fn(&[f64], &[f64], &mut [f64]) -> Result<()> + Send + Sync,
{
    fn call(&self, x: &[f64], u: &[f64], out: &mut [f64]) -> Result<()> {
        self(x, u, out)
    }
}

crate::choice! {
    /// What an external system's dynamics function returns.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum DynamicsKind: "dynamics" {
        /// The state one `dt` later (a simulator's step): bkde does not integrate.
        FlowMap = "flow-map",
        /// The time derivative `ẋ = f(x, u)`: bkde integrates it with RK4 or RK8.
        Rhs = "rhs",
    }
}

/// Most states per call of a user's function by default.
pub const DEFAULT_BLOCK: usize = 4096;

/// What an external system is, apart from its functions.
#[derive(Debug, Clone, PartialEq)]
pub struct ExternalSpec {
    /// Shown in messages and recorded in metrics (`external:<name>`).
    pub name: String,
    pub state_names: Vec<String>,
    pub input_names: Vec<String>,
    /// The sampling box, one interval per state.
    pub bounds: Vec<Interval>,
    /// The input box, one interval per input.
    pub input_bounds: Vec<Interval>,
    /// The time step of the discrete map.
    pub dt: f64,
    /// `H_max` when an energy function is given (the region is `H(x) <= H_max` in the box).
    pub h_max: Option<f64>,
    /// RK substeps per `dt` of a right-hand side (default 10).
    pub substeps: usize,
    /// Most states per call of a function.
    pub block: usize,
}

impl ExternalSpec {
    /// A spec with the given names and boxes, `dt`, no energy bound, 10 substeps and
    /// blocks of [`DEFAULT_BLOCK`].
    pub fn new(
        name: impl Into<String>,
        state_names: Vec<String>,
        bounds: Vec<Interval>,
        dt: f64,
    ) -> Self {
        Self {
            name: name.into(),
            state_names,
            input_names: Vec::new(),
            bounds,
            input_bounds: Vec::new(),
            dt,
            h_max: None,
            substeps: 10,
            block: DEFAULT_BLOCK,
        }
    }
}

/// A system of user functions ([module docs](self)). Cheap to clone (shared).
#[derive(Clone)]
pub struct ExternalSystem {
    inner: Arc<Inner>,
}

struct Inner {
    spec: ExternalSpec,
    name: &'static str,
    states: &'static [&'static str],
    inputs: &'static [&'static str],
    dynamics: Option<(DynamicsKind, Box<dyn BlockFn>)>,
    energy: Option<Box<dyn BlockFn>>,
}

impl std::fmt::Debug for ExternalSystem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExternalSystem")
            .field("spec", &self.inner.spec)
            .field("dynamics", &self.dynamics_kind())
            .field("energy", &self.inner.energy.is_some())
            .finish()
    }
}

impl PartialEq for ExternalSystem {
    /// The same system object (its functions cannot be compared).
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.inner, &other.inner)
    }
}

impl Eq for ExternalSystem {}

impl std::hash::Hash for ExternalSystem {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        (Arc::as_ptr(&self.inner) as usize).hash(state)
    }
}

/// Names leaked for the life of the process ([`System`] hands out `'static` names): a few
/// bytes per system made.
fn leak_names(names: &[String]) -> &'static [&'static str] {
    let v: Vec<&'static str> = names
        .iter()
        .map(|s| &*Box::leak(s.clone().into_boxed_str()))
        .collect();
    Box::leak(v.into_boxed_slice())
}

/// Names must be non-empty and distinct.
fn check_names(what: &'static str, names: &[String]) -> Result<()> {
    for (i, n) in names.iter().enumerate() {
        if n.trim().is_empty() {
            return Err(Error::invalid(what, format!("{n:?}"), "non-empty names"));
        }
        if names[..i].contains(n) {
            return Err(Error::invalid(what, n, "distinct names"));
        }
    }
    Ok(())
}

fn check_box(what: &'static str, bounds: &[Interval], names: &[String]) -> Result<()> {
    if bounds.len() != names.len() {
        return Err(crate::error::shape(
            what,
            format!("{} intervals (one per name)", names.len()),
            format!("{}", bounds.len()),
        ));
    }
    for (b, n) in bounds.iter().zip(names) {
        if !(b.lo.is_finite() && b.hi.is_finite() && b.lo < b.hi && b.width().is_finite()) {
            return Err(Error::invalid(
                what,
                format!("{n} in [{}, {}]", b.lo, b.hi),
                "finite intervals with lo < hi, whose width is finite",
            ));
        }
    }
    Ok(())
}

impl ExternalSystem {
    /// A system of `spec` with its `dynamics` (none: data only) and an optional `energy`
    /// (`H(x)`, one value per state, with `spec.h_max`). Checks the spec: names, boxes,
    /// `dt`, `H_max` given exactly with an energy, a block and substeps of at least 1.
    pub fn new(
        spec: ExternalSpec,
        dynamics: Option<(DynamicsKind, Box<dyn BlockFn>)>,
        energy: Option<Box<dyn BlockFn>>,
    ) -> Result<Self> {
        if spec.state_names.is_empty() {
            return Err(Error::invalid("state names", "none", "at least one state"));
        }
        check_names("state names", &spec.state_names)?;
        check_names("input names", &spec.input_names)?;
        if let Some(s) = spec
            .input_names
            .iter()
            .find(|s| spec.state_names.contains(s))
        {
            return Err(Error::invalid(
                "input names",
                s,
                "names that are not state names",
            ));
        }
        let states: Vec<&str> = spec.state_names.iter().map(String::as_str).collect();
        for n in spec.state_names.iter().chain(&spec.input_names) {
            if let Some(why) = super::column_clash(n, &states) {
                return Err(Error::Config(format!("{why}: rename it")));
            }
        }
        check_box("state box", &spec.bounds, &spec.state_names)?;
        check_box("input box", &spec.input_bounds, &spec.input_names)?;
        check_dt(spec.dt)?;
        match (spec.h_max, energy.is_some()) {
            (Some(h), true) if !h.is_finite() => {
                return Err(Error::invalid("h_max", h, "a finite number"))
            }
            (Some(_), false) => {
                return Err(Error::Config(
                    "h_max bounds an energy: give the energy function with it".into(),
                ))
            }
            (None, true) => {
                return Err(Error::Config(
                    "an energy function needs h_max (the region is H(x) <= h_max)".into(),
                ))
            }
            _ => {}
        }
        if spec.block == 0 {
            return Err(Error::invalid("block size", 0, "at least 1 state"));
        }
        if spec.substeps == 0 {
            return Err(Error::invalid("substeps", 0, "at least 1"));
        }
        let sys = Self {
            inner: Arc::new(Inner {
                name: Box::leak(spec.name.clone().into_boxed_str()),
                states: leak_names(&spec.state_names),
                inputs: leak_names(&spec.input_names),
                spec,
                dynamics,
                energy,
            }),
        };
        sys.probe_energy()?;
        Ok(sys)
    }

    /// The energy at the box's centre and at Halton points of the box
    /// ([`super::PROBE_POINTS`] in all), as a system file's expressions are checked
    /// on load: an energy that fails or is not finite there is an error when the system is
    /// made, not minutes into a run. The dynamics are not called here (a simulator's step
    /// may be costly or keep state); every block they compute is checked.
    fn probe_energy(&self) -> Result<()> {
        if self.inner.energy.is_none() {
            return Ok(());
        }
        let d = self.dim();
        let n = super::PROBE_POINTS as usize;
        let mut x = crate::sampling::qmc::Halton::new(d)?.points(0, n)?;
        for (k, row) in x.chunks_exact_mut(d).enumerate() {
            for (v, b) in row.iter_mut().zip(&self.inner.spec.bounds) {
                *v = if k == 0 {
                    0.5 * (b.lo + b.hi)
                } else {
                    b.lo + b.width() * *v
                };
            }
        }
        let mut h = vec![0.0; n];
        self.energies(&x, &mut h)
    }

    pub fn spec(&self) -> &ExternalSpec {
        &self.inner.spec
    }

    /// Most states per call of a function.
    pub fn block(&self) -> usize {
        self.inner.spec.block
    }

    /// What the dynamics function returns; `None` for a data-only system.
    pub fn dynamics_kind(&self) -> Option<DynamicsKind> {
        self.inner.dynamics.as_ref().map(|(k, _)| *k)
    }

    /// Calls `f` on `x` (and `u`) in blocks of [`ExternalSystem::block`] states, `per`
    /// output values per state, checking that every value is finite.
    fn call_blocks(
        &self,
        what: &str,
        f: &dyn BlockFn,
        x: &[f64],
        u: &[f64],
        per: usize,
        out: &mut [f64],
    ) -> Result<()> {
        let (d, p) = (self.dim(), self.input_dim());
        let n = x.len() / d;
        let block = self.block();
        for first in (0..n).step_by(block) {
            let last = (first + block).min(n);
            let xb = &x[first * d..last * d];
            let ub = if u.is_empty() {
                u
            } else {
                &u[first * p..last * p]
            };
            let ob = &mut out[first * per..last * per];
            let fail = |message: String| Error::External {
                system: self.name().to_string(),
                what: what.to_string(),
                first,
                last,
                message,
            };
            f.call(xb, ub, ob).map_err(|e| fail(e.to_string()))?;
            if let Some(i) = ob.iter().position(|v| !v.is_finite()) {
                let row = first + i / per;
                return Err(fail(format!(
                    "returned {} for state {row} {:?}",
                    ob[i],
                    &x[row * d..(row + 1) * d]
                )));
            }
        }
        Ok(())
    }

    /// The energies of the states `x` (row-major) into `out`; zero without an energy
    /// function (the region is then the box).
    pub fn energies(&self, x: &[f64], out: &mut [f64]) -> Result<()> {
        match &self.inner.energy {
            Some(f) => self.call_blocks("energy", f.as_ref(), x, &[], 1, out),
            None => {
                out.fill(0.0);
                Ok(())
            }
        }
    }

    /// The dynamics function on `x` (and `u`) into `out` (`d` values per state).
    pub fn dynamics(&self, x: &[f64], u: &[f64], out: &mut [f64]) -> Result<()> {
        let Some((kind, f)) = &self.inner.dynamics else {
            return Err(Error::NoDynamics {
                system: self.name().to_string(),
            });
        };
        let what = match kind {
            DynamicsKind::FlowMap => "flow map",
            DynamicsKind::Rhs => "right-hand side",
        };
        self.call_blocks(what, f.as_ref(), x, u, self.dim(), out)
    }
}

/// What `params()` records of an external system.
#[derive(Serialize)]
struct Params<'a> {
    kind: &'static str,
    dynamics: Option<DynamicsKind>,
    dt: f64,
    h_max: Option<f64>,
    substeps: usize,
    block: usize,
    input_names: &'a [String],
}

impl System for ExternalSystem {
    fn shared(&self) -> Option<std::sync::Arc<dyn System>> {
        Some(std::sync::Arc::new(self.clone()))
    }
    fn name(&self) -> &'static str {
        self.inner.name
    }

    fn state_names(&self) -> &'static [&'static str] {
        self.inner.states
    }

    fn dt(&self) -> f64 {
        self.inner.spec.dt
    }

    fn default_substeps(&self) -> usize {
        self.inner.spec.substeps
    }

    fn h_max(&self) -> f64 {
        self.inner.spec.h_max.unwrap_or(0.0)
    }

    fn bounds(&self) -> &[Interval] {
        &self.inner.spec.bounds
    }

    /// One state's energy through the block function; NaN (outside every region) if the
    /// function fails. bkde's sampling calls [`System::energies`], which reports failures.
    fn energy(&self, x: &[f64]) -> f64 {
        let mut h = [0.0];
        match self.energies(x, &mut h) {
            Ok(()) => h[0],
            Err(_) => f64::NAN,
        }
    }

    fn energies(&self, x: &[f64], out: &mut [f64]) -> Result<()> {
        ExternalSystem::energies(self, x, out)
    }

    /// One state's slope, for completeness: bkde's integrator calls the block function
    /// through [`System::external`] instead. NaN if the function fails.
    fn rhs(&self, x: &[f64], _mode: Mode, dx: &mut [f64]) {
        self.rhs_forced(x, &[], 0, dx)
    }

    fn rhs_forced(&self, x: &[f64], u: &[f64], _mode: Mode, dx: &mut [f64]) {
        let ok = self.dynamics_kind() == Some(DynamicsKind::Rhs) && self.dynamics(x, u, dx).is_ok();
        if !ok {
            dx.fill(f64::NAN);
        }
    }

    fn params(&self) -> serde_json::Value {
        let s = &self.inner.spec;
        serde_json::to_value(Params {
            kind: "external",
            dynamics: self.dynamics_kind(),
            dt: s.dt,
            h_max: s.h_max,
            substeps: s.substeps,
            block: s.block,
            input_names: &s.input_names,
        })
        .unwrap_or_default()
    }

    fn input_names(&self) -> &'static [&'static str] {
        self.inner.inputs
    }

    fn input_bounds(&self) -> &[Interval] {
        &self.inner.spec.input_bounds
    }

    fn has_dynamics(&self) -> bool {
        self.inner.dynamics.is_some()
    }

    fn external(&self) -> Option<&ExternalSystem> {
        Some(self)
    }
}

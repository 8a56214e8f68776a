//! Dynamical systems: data plus a right-hand side.
//!
//! A [`System`] is an autonomous ODE `ẋ = f(x)` with a state-space box, an energy `H`
//! and a bound `H_max` (the sampling region is `{x in box : H(x) <= H_max}`), and a time
//! step `dt` that defines the discrete map `x_{t+1} = F(x_t)`. Systems whose right-hand
//! side switches across surfaces `s_i(x) = 0` (cables going slack) expose those surfaces so
//! the integrator can locate the switch; the right-hand side is evaluated in a fixed *mode*
//! (one bit per surface: set when `s_i >= 0`), which keeps every integration step smooth.
//! Adding a system means implementing this trait; nothing in the pipeline changes.
//!
//! A system may take `p` inputs `u` in a box `U` ([`System::input_names`],
//! [`System::input_bounds`]), held constant over each `dt` (zero-order hold):
//! `x_{t+1} = F(x_t, u_t)`. [`Forced`] is the system with one input held, an autonomous
//! [`System`] itself, so the integrator and its switch location serve both; `F(x, 0)` is
//! the autonomous flow bit for bit.

mod cable3;
pub mod external;
pub mod file;
mod pendulum;

pub use cable3::{Cable3, Cable3Params};
pub use external::{BlockFn, DynamicsKind, ExternalSpec, ExternalSystem};
pub use file::FileSystem;
pub use pendulum::{Pendulum, PendulumParams};

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Standard gravity used by every model, m/s².
pub const GRAVITY: f64 = 9.81;

/// Switching mode: bit `i` is set when switching function `i` is non-negative.
pub type Mode = u32;

/// A closed interval `[lo, hi]` of one state coordinate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    pub const fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }

    /// `hi - lo`.
    pub fn width(&self) -> f64 {
        self.hi - self.lo
    }

    /// Whether `v` lies in the interval.
    pub fn contains(&self, v: f64) -> bool {
        (self.lo..=self.hi).contains(&v)
    }
}

/// An autonomous (possibly switched) dynamical system with an energy-bounded sampling region.
pub trait System: Send + Sync + std::fmt::Debug {
    /// Short identifier, as used on the command line (`pendulum`, `cable3`).
    fn name(&self) -> &'static str;
    /// Names of the state variables, in order; `dim()` is their number.
    fn state_names(&self) -> &'static [&'static str];
    /// State dimension `d`.
    fn dim(&self) -> usize {
        self.state_names().len()
    }
    /// Time step of the discrete map `F`.
    fn dt(&self) -> f64;
    /// Default number of RK4 substeps per `dt` (chosen from measured one-step errors).
    fn default_substeps(&self) -> usize;
    /// Energy bound of the sampling region.
    fn h_max(&self) -> f64;
    /// The state-space box, one interval per coordinate.
    fn bounds(&self) -> &[Interval];
    /// Energy `H(x)`.
    fn energy(&self, x: &[f64]) -> f64;
    /// Number of switching functions (0 for smooth systems).
    fn n_switches(&self) -> usize {
        0
    }
    /// Values of the switching functions `s_i(x)` into `out` (`out.len() == n_switches()`).
    fn switch_values(&self, _x: &[f64], _out: &mut [f64]) {}
    /// Right-hand side `f(x)` in the given switching `mode`, into `dx`.
    fn rhs(&self, x: &[f64], mode: Mode, dx: &mut [f64]);
    /// Model parameters, for reports.
    fn params(&self) -> serde_json::Value;
    /// A shared copy of the system, for what outlives the borrow it was given (the switch
    /// observables evaluate its right-hand side when they lift); `None` when it has none.
    fn shared(&self) -> Option<std::sync::Arc<dyn System>> {
        None
    }
    /// The rest state every trajectory of the damped system tends to (the equilibrium
    /// predictor `x̂_t = x_eq` is the baseline a model must beat at long horizons);
    /// `None` when the system does not know it.
    fn equilibrium(&self) -> Option<Vec<f64>> {
        None
    }

    /// Names of the inputs, in order (none: the system takes no input); `input_dim()` is
    /// their number `p`.
    fn input_names(&self) -> &'static [&'static str] {
        &[]
    }
    /// Input dimension `p`.
    fn input_dim(&self) -> usize {
        self.input_names().len()
    }
    /// The input box `U`, one interval per input.
    fn input_bounds(&self) -> &[Interval] {
        &[]
    }
    /// Right-hand side `f(x, u)` with the input `u` held (`u.len() == input_dim()`); for
    /// `u = 0` it must equal [`System::rhs`] bit for bit.
    fn rhs_forced(&self, x: &[f64], _u: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs(x, mode, dx)
    }
    /// Switching functions with the input `u` held (inputs may move the switching
    /// surfaces: the three-cable winches change the cables' rest lengths).
    fn switch_values_forced(&self, x: &[f64], _u: &[f64], out: &mut [f64]) {
        self.switch_values(x, out)
    }

    /// The system's WGSL piece for the GPU kernels (see `shaders/system.wgsl` for the
    /// interface) and the parameter values it reads; `None` keeps the system on the CPU.
    fn wgsl(&self) -> Option<Wgsl> {
        None
    }

    /// Whether it has a right-hand side at all: a system file without `[rhs]` describes
    /// data (states, box, `dt`) and is never integrated ([`crate::error::Error::NoDynamics`]).
    fn has_dynamics(&self) -> bool {
        true
    }

    /// The energies `H(x)` of the states `x` (row-major) into `out`, one per state: what
    /// sampling filters by. The default evaluates [`System::energy`] in parallel; an
    /// [`ExternalSystem`] calls its function on blocks and reports its failures.
    fn energies(&self, x: &[f64], out: &mut [f64]) -> Result<()> {
        use rayon::prelude::*;
        let d = self.dim();
        out.par_iter_mut()
            .zip(x.par_chunks_exact(d))
            .for_each(|(h, p)| *h = self.energy(p));
        Ok(())
    }

    /// The system as an [`ExternalSystem`] when its dynamics are user functions on blocks
    /// of states: the integrator and the devices then call those instead of integrating
    /// [`System::rhs`] state by state.
    fn external(&self) -> Option<&ExternalSystem> {
        None
    }

    /// Whether [`System::rhs_lanes`] and [`System::switch_values_lanes`] cost less than
    /// [`LANES`] single calls (an interpreted right-hand side: a system file's bytecode,
    /// whose dispatch is shared by the lanes). When true the CPU integrator steps [`LANES`]
    /// states in lockstep; it gives the same numbers bit for bit either way.
    fn prefers_lanes(&self) -> bool {
        false
    }

    /// `f(x, u)` of [`LANES`] states at once, coordinate-major: `x[c][l]` is coordinate `c`
    /// of lane `l` (`d` arrays), `u[j][l]` its held input `j` (`p` arrays, zeros for the
    /// autonomous flow), `modes[l]` its mode. Lane by lane it must equal
    /// [`System::rhs_forced`] (so [`System::rhs`] at `u = 0`) bit for bit. The default
    /// makes the single calls.
    fn rhs_lanes(&self, x: &[Lanes], u: &[Lanes], modes: &[Mode; LANES], dx: &mut [Lanes]) {
        let (d, p) = (self.dim(), self.input_dim());
        let (mut xl, mut ul, mut dl) = (vec![0.0; d], vec![0.0; p], vec![0.0; d]);
        for (l, &mode) in modes.iter().enumerate() {
            gather_lane(x, l, &mut xl);
            if p == 0 {
                self.rhs(&xl, mode, &mut dl);
            } else {
                gather_lane(u, l, &mut ul);
                self.rhs_forced(&xl, &ul, mode, &mut dl);
            }
            scatter_lane(&dl, l, dx);
        }
    }

    /// The switching functions of [`LANES`] states at once (layout as
    /// [`System::rhs_lanes`]; `out` has `n_switches()` arrays). Lane by lane it must equal
    /// [`System::switch_values_forced`] bit for bit. The default makes the single calls.
    fn switch_values_lanes(&self, x: &[Lanes], u: &[Lanes], out: &mut [Lanes]) {
        let (d, p, n) = (self.dim(), self.input_dim(), self.n_switches());
        let (mut xl, mut ul, mut sl) = (vec![0.0; d], vec![0.0; p], vec![0.0; n]);
        for l in 0..LANES {
            gather_lane(x, l, &mut xl);
            if p == 0 {
                self.switch_values(&xl, &mut sl);
            } else {
                gather_lane(u, l, &mut ul);
                self.switch_values_forced(&xl, &ul, &mut sl);
            }
            scatter_lane(&sl, l, out);
        }
    }

    /// Mode of state `x`: bit `i` set when `s_i(x) >= 0`. `scratch.len() >= n_switches()`.
    fn mode(&self, x: &[f64], scratch: &mut [f64]) -> Mode {
        let n = self.n_switches();
        if n == 0 {
            return 0;
        }
        self.switch_values(x, &mut scratch[..n]);
        mode_from_values(&scratch[..n])
    }

    /// Whether `x` lies in the sampling region `{x in box : H(x) <= H_max}`.
    fn in_region(&self, x: &[f64]) -> bool {
        self.bounds().iter().zip(x).all(|(b, &v)| b.contains(v)) && self.energy(x) <= self.h_max()
    }
}

/// The system with the input `u` held: an autonomous system whose right-hand side and
/// switching functions are the forced ones (everything else is the system's own, and it
/// has no GPU piece: the forced flow runs on the CPU).
#[derive(Debug, Clone, Copy)]
pub struct Forced<'a, S: System + ?Sized> {
    pub system: &'a S,
    pub input: &'a [f64],
}

impl<'a, S: System + ?Sized> Forced<'a, S> {
    /// `system` with `input` held; an error unless `input` has `p` finite values.
    pub fn new(system: &'a S, input: &'a [f64]) -> Result<Self> {
        if input.len() != system.input_dim() {
            return Err(crate::error::shape(
                "input",
                format!(
                    "{} values (the {} system's inputs)",
                    system.input_dim(),
                    system.name()
                ),
                format!("{}", input.len()),
            ));
        }
        if let Some(v) = input.iter().find(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                context: format!("{} input {v}", system.name()),
            });
        }
        Ok(Self { system, input })
    }
}

impl<S: System + ?Sized> System for Forced<'_, S> {
    fn name(&self) -> &'static str {
        self.system.name()
    }
    fn state_names(&self) -> &'static [&'static str] {
        self.system.state_names()
    }
    fn dt(&self) -> f64 {
        self.system.dt()
    }
    fn default_substeps(&self) -> usize {
        self.system.default_substeps()
    }
    fn h_max(&self) -> f64 {
        self.system.h_max()
    }
    fn bounds(&self) -> &[Interval] {
        self.system.bounds()
    }
    fn energy(&self, x: &[f64]) -> f64 {
        self.system.energy(x)
    }
    fn n_switches(&self) -> usize {
        self.system.n_switches()
    }
    fn switch_values(&self, x: &[f64], out: &mut [f64]) {
        self.system.switch_values_forced(x, self.input, out)
    }
    #[inline]
    fn rhs(&self, x: &[f64], mode: Mode, dx: &mut [f64]) {
        self.system.rhs_forced(x, self.input, mode, dx)
    }
    fn params(&self) -> serde_json::Value {
        self.system.params()
    }
}

/// A system's GPU description: its WGSL source and the values `param(i)` returns there.
#[derive(Debug, Clone, PartialEq)]
pub struct Wgsl {
    /// The piece's source: a shipped file or one generated from a system file.
    pub source: std::borrow::Cow<'static, str>,
    /// At most [`Wgsl::MAX_PARAMS`] values (uploaded in the kernels' precision).
    pub params: Vec<f64>,
    /// Half-width of the band around `H_max` in which the f32 energy cannot decide
    /// membership: points with `|H_f32 - H_max| <= energy_band` are re-decided in f64 on the
    /// host. It must exceed the f32 error of `energy` anywhere in the box (the f64 kernels
    /// use it scaled by 2^-26: `gpu::sample::energy_band`).
    pub energy_band: f64,
}

impl Wgsl {
    pub const MAX_PARAMS: usize = 16;
}

/// States stepped in lockstep by [`System::rhs_lanes`]: sixteen f64s per coordinate are
/// four AVX2 registers, and an interpreted instruction's dispatch is shared by all of them
/// (measured on cable3's file: 16 lanes a little faster than 8).
pub const LANES: usize = 16;

/// One coordinate of [`LANES`] states.
pub type Lanes = [f64; LANES];

/// Lane `l` of coordinate-major `lanes` into `out` (`out.len()` coordinates).
#[inline]
pub fn gather_lane(lanes: &[Lanes], l: usize, out: &mut [f64]) {
    for (o, c) in out.iter_mut().zip(lanes) {
        *o = c[l];
    }
}

/// `values` into lane `l` of coordinate-major `lanes`.
#[inline]
pub fn scatter_lane(values: &[f64], l: usize, lanes: &mut [Lanes]) {
    for (c, &v) in lanes.iter_mut().zip(values) {
        c[l] = v;
    }
}

/// The mode of lane `l` from coordinate-major switch values.
#[inline]
pub fn lane_mode(values: &[Lanes], l: usize) -> Mode {
    values
        .iter()
        .enumerate()
        .fold(0, |m, (i, s)| if s[l] >= 0.0 { m | (1 << i) } else { m })
}

/// The mode whose bit `i` is set exactly when `values[i] >= 0`.
#[inline]
pub fn mode_from_values(values: &[f64]) -> Mode {
    values
        .iter()
        .enumerate()
        .fold(0, |m, (i, &s)| if s >= 0.0 { m | (1 << i) } else { m })
}

crate::choice! {
    /// The systems bkde ships with.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum SystemKind: "system" {
        /// Damped pendulum (paper Eq. 16), state (theta, theta_dot).
        Pendulum = "pendulum",
        /// Three-cable suspended point mass (paper §V-B), state (x, y, z, vx, vy, vz).
        Cable3 = "cable3",
    }
}

/// Overrides of a system's adjustable parameters (those that leave the sampling region unchanged).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SystemOptions {
    /// Time step of the discrete map (default: the system's own).
    pub dt: Option<f64>,
    /// Viscous damping coefficient `b` (default 0.3).
    pub damping: Option<f64>,
    /// Half-width of the input box `U = [-u_max, u_max]^p` (default: pendulum 10 N m,
    /// three-cable 0.05 m of winch travel).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u_max: Option<f64>,
}

impl SystemKind {
    /// Builds the system with the given overrides, validating them.
    pub fn build(self, opts: SystemOptions) -> Result<Box<dyn System>> {
        Ok(match self {
            Self::Pendulum => {
                let d = PendulumParams::default();
                Box::new(Pendulum::new(PendulumParams {
                    dt: opts.dt.unwrap_or(d.dt),
                    damping: opts.damping.unwrap_or(d.damping),
                    u_max: opts.u_max.unwrap_or(d.u_max),
                })?)
            }
            Self::Cable3 => {
                let d = Cable3Params::default();
                Box::new(Cable3::new(Cable3Params {
                    dt: opts.dt.unwrap_or(d.dt),
                    damping: opts.damping.unwrap_or(d.damping),
                    u_max: opts.u_max.unwrap_or(d.u_max),
                })?)
            }
        })
    }
}

/// The most RK substeps per time step an integrator takes, and so the most a system (a
/// file's `substeps`) may ask for.
pub const MAX_SUBSTEPS: usize = 1_000_000;

/// Halton points of the box (its centre first) at which a system is checked on load: every
/// expression of a system file, the energy of a system of functions.
pub const PROBE_POINTS: u64 = 2048;

/// Why a state or input name would make the CSV files bkde writes and reads ambiguous, if
/// it would: `traj` and `step` are the trajectory files' first columns, and
/// `<state>_next` is a pairs file's column of that state's successor.
pub fn column_clash(name: &str, states: &[&str]) -> Option<String> {
    if name == "traj" || name == "step" {
        return Some(format!(
            "`{name}` is a column of trajectory files (traj,step,<states>)"
        ));
    }
    states
        .iter()
        .find(|s| name.strip_suffix("_next") == Some(**s))
        .map(|s| format!("`{name}` is a pairs file's column of state `{s}`'s successor"))
}

/// Which system: one bkde ships with, a system file (`systems/*.toml`, or a user's), or
/// user functions ([`ExternalSystem`], e.g. from the Python package).
///
/// Written as the built-in's name, the file's path, or `external:<name>`: `pendulum`,
/// `systems/duffing.toml`. A name that is not a built-in's is a path when it ends in
/// `.toml` or names a file that exists. An external system is recorded by name but cannot
/// be rebuilt from it: its functions are the caller's.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum SystemSpec {
    Builtin(SystemKind),
    File(PathBuf),
    External(ExternalSystem),
}

/// How an external system is written in configurations and metrics.
const EXTERNAL_PREFIX: &str = "external:";

impl SystemSpec {
    /// Builds the system with the given overrides, validating them (a file is read and
    /// compiled).
    pub fn build(&self, opts: SystemOptions) -> Result<Box<dyn System>> {
        match self {
            Self::Builtin(k) => k.build(opts),
            Self::File(p) => Ok(Box::new(FileSystem::load(p, opts)?)),
            Self::External(s) => {
                if opts != SystemOptions::default() {
                    return Err(Error::Config(format!(
                        "the {} system is given as functions: its dt and parameters are its \
                         own (no dt, damping or u_max overrides)",
                        s.name()
                    )));
                }
                Ok(Box::new(s.clone()))
            }
        }
    }

    /// The built-in system, if it is one.
    pub fn builtin(&self) -> Option<SystemKind> {
        match self {
            Self::Builtin(k) => Some(*k),
            Self::File(_) | Self::External(_) => None,
        }
    }

    /// The system file, if it is one.
    pub fn file(&self) -> Option<&Path> {
        match self {
            Self::File(p) => Some(p),
            Self::Builtin(_) | Self::External(_) => None,
        }
    }
}

impl Default for SystemSpec {
    fn default() -> Self {
        Self::Builtin(SystemKind::Pendulum)
    }
}

impl From<SystemKind> for SystemSpec {
    fn from(k: SystemKind) -> Self {
        Self::Builtin(k)
    }
}

impl std::fmt::Display for SystemSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Builtin(k) => write!(f, "{k}"),
            Self::File(p) => write!(f, "{}", p.display()),
            Self::External(s) => write!(f, "{EXTERNAL_PREFIX}{}", s.name()),
        }
    }
}

impl std::str::FromStr for SystemSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        if let Ok(k) = s.parse::<SystemKind>() {
            return Ok(Self::Builtin(k));
        }
        if let Some(name) = s.strip_prefix(EXTERNAL_PREFIX) {
            return Err(Error::Config(format!(
                "`{name}` was a system given as functions (the Python package's \
                 System.from_function): it cannot be rebuilt from its name; pass the system"
            )));
        }
        let path = Path::new(s);
        if s.ends_with(".toml") || path.is_file() {
            return Ok(Self::File(path.to_path_buf()));
        }
        Err(Error::UnknownName {
            what: "system",
            value: s.to_string(),
            expected: format!(
                "one of {}, or a system file (.toml)",
                <SystemKind as crate::util::choice::Choice>::KEYS.join(", ")
            ),
        })
    }
}

impl Serialize for SystemSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for SystemSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Checks a time step: finite and positive.
pub(crate) fn check_dt(dt: f64) -> Result<()> {
    if dt.is_finite() && dt > 0.0 {
        Ok(())
    } else {
        Err(Error::invalid("dt", dt, "a finite number > 0"))
    }
}

/// Largest input bound accepted, in the input's own units: beyond it the input columns of
/// the lifted rows dwarf the observables (every fit's cond(Z) past 1e16) and a figure's
/// axis range overflows.
pub const MAX_INPUT_BOUND: f64 = 1e12;

/// Checks an input bound: finite, positive, at most [`MAX_INPUT_BOUND`].
pub(crate) fn check_u_max(u_max: f64) -> Result<()> {
    if u_max.is_finite() && u_max > 0.0 && u_max <= MAX_INPUT_BOUND {
        Ok(())
    } else {
        Err(Error::invalid("u_max", u_max, "a number in (0, 1e12]"))
    }
}

/// Checks a damping coefficient: finite and non-negative.
pub(crate) fn check_damping(b: f64) -> Result<()> {
    if b.is_finite() && b >= 0.0 {
        Ok(())
    } else {
        Err(Error::invalid("damping", b, "a finite number >= 0"))
    }
}

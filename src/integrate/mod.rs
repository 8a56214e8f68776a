//! Fixed-step explicit Runge–Kutta integration with switch (event) location, the flow map
//! `F(x) = x(dt)` and trajectories, parallel over states (rayon), f64 throughout.
//!
//! # Switched right-hand sides
//!
//! The three-cable system's right-hand side changes form when a cable goes taut or slack
//! (`s_i(x) = dL_i = 0`). Its derivative jumps there, and a step that straddles the switch
//! loses RK4's order: the error per switch falls only like `h^2`. Every step here is
//! therefore taken in a *frozen* mode (the mode at the step's start, see
//! [`System::mode`]); when the mode at the end of a trial step differs, the earliest
//! switching time `τ` is found by Illinois regula falsi on `τ ↦ s_i(Φ_τ(x))` (`Φ_τ` one RK
//! step of size `τ` in the frozen mode), the state is advanced to just past `τ` and the
//! step restarts there in the new mode. The one-step error then stays at the order of the
//! smooth RK4 error. Grazing contacts that cross and recross within one substep are not
//! seen, as with any sign-based event detection.

//!
//! # Lanes
//!
//! A system whose right-hand side is interpreted (a system file's bytecode) says so with
//! [`System::prefers_lanes`]; its states are then stepped [`LANES`] at a time in lockstep
//! (one frozen-mode step for all, the bytecode's dispatch shared by the lanes), and a lane
//! whose mode changes over a substep is stepped again on its own, with switch location,
//! from the trial already taken. Every value equals the one-state-at-a-time integrator's
//! bit for bit (`tests/system_files.rs`).

pub mod trajectory;

use rayon::prelude::*;

use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::system::{
    gather_lane, lane_mode, mode_from_values, scatter_lane, DynamicsKind, ExternalSystem, Forced,
    Lanes, Mode, System, LANES,
};

/// An explicit Runge–Kutta method as a Butcher tableau `(c, A, b)`, `A` strictly lower triangular.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExplicitTableau<const S: usize> {
    pub a: [[f64; S]; S],
    pub b: [f64; S],
    pub c: [f64; S],
    /// Classical order of the method.
    pub order: usize,
}

/// The classical fourth-order Runge–Kutta method (Kutta 1901; Hairer, Nørsett & Wanner,
/// *Solving Ordinary Differential Equations I*, Table 1.2 of §II.1).
pub const RK4: ExplicitTableau<4> = ExplicitTableau {
    a: [
        [0.0, 0.0, 0.0, 0.0],
        [0.5, 0.0, 0.0, 0.0],
        [0.0, 0.5, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ],
    b: [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
    c: [0.0, 0.5, 0.5, 1.0],
    order: 4,
};

/// The eighth-order Runge–Kutta method of Prince and Dormand (1981): the 8th-order
/// solution of DOP853 without its error estimators (Hairer, Nørsett & Wanner, *Solving
/// Ordinary Differential Equations I*, §II.5 and `dop853.f`; the values as SciPy's
/// `dop853_coefficients.py` computes them, printed to round-trip). Twelve stages.
pub const RK8: ExplicitTableau<12> = ExplicitTableau {
    a: [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [
            0.05260015195876773,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.0197250569845379,
            0.0591751709536137,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.02958758547680685,
            0.0,
            0.08876275643042054,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.2413651341592667,
            0.0,
            -0.8845494793282861,
            0.924834003261792,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.037037037037037035,
            0.0,
            0.0,
            0.17082860872947386,
            0.12546768756682242,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.037109375,
            0.0,
            0.0,
            0.17025221101954405,
            0.06021653898045596,
            -0.017578125,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.03709200011850479,
            0.0,
            0.0,
            0.17038392571223998,
            0.10726203044637328,
            -0.015319437748624402,
            0.008273789163814023,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.6241109587160757,
            0.0,
            0.0,
            -3.3608926294469414,
            -0.868219346841726,
            27.59209969944671,
            20.154067550477894,
            -43.48988418106996,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        [
            0.47766253643826434,
            0.0,
            0.0,
            -2.4881146199716677,
            -0.590290826836843,
            21.230051448181193,
            15.279233632882423,
            -33.28821096898486,
            -0.020331201708508627,
            0.0,
            0.0,
            0.0,
        ],
        [
            -0.9371424300859873,
            0.0,
            0.0,
            5.186372428844064,
            1.0914373489967295,
            -8.149787010746927,
            -18.52006565999696,
            22.739487099350505,
            2.4936055526796523,
            -3.0467644718982196,
            0.0,
            0.0,
        ],
        [
            2.273310147516538,
            0.0,
            0.0,
            -10.53449546673725,
            -2.0008720582248625,
            -17.9589318631188,
            27.94888452941996,
            -2.8589982771350235,
            -8.87285693353063,
            12.360567175794303,
            0.6433927460157636,
            0.0,
        ],
    ],
    b: [
        0.054293734116568765,
        0.0,
        0.0,
        0.0,
        0.0,
        4.450312892752409,
        1.8915178993145003,
        -5.801203960010585,
        0.3111643669578199,
        -0.1521609496625161,
        0.20136540080403034,
        0.04471061572777259,
    ],
    c: [
        0.0,
        0.05260015195876773,
        0.0789002279381516,
        0.1183503419072274,
        0.2816496580927726,
        0.3333333333333333,
        0.25,
        0.3076923076923077,
        0.6512820512820513,
        0.6,
        0.8571428571428571,
        1.0,
    ],
    order: 8,
};

crate::choice! {
    /// The explicit Runge–Kutta method of an [`Integrator`].
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum RkMethod: "integration method" {
        /// The classical fourth-order method, four stages (the paper's).
        #[default]
        Rk4 = "rk4",
        /// The eighth-order method of DOP853, twelve stages: at the same
        /// substeps its error is many orders below RK4's for three times the work.
        Rk8 = "rk8",
    }
}

impl RkMethod {
    /// Classical order.
    pub fn order(self) -> usize {
        match self {
            Self::Rk4 => RK4.order,
            Self::Rk8 => RK8.order,
        }
    }

    /// Right-hand-side evaluations per step.
    pub fn stages(self) -> usize {
        match self {
            Self::Rk4 => 4,
            Self::Rk8 => 12,
        }
    }
}

/// Stages of the largest tableau (the workspace holds this many slopes).
const MAX_STAGES: usize = 12;
/// Most switches located within one substep before the rest is stepped without location.
pub(crate) const MAX_EVENTS_PER_SUBSTEP: usize = 16;
/// Most regula-falsi iterations per located switch.
pub(crate) const MAX_ROOT_ITERATIONS: usize = 64;
/// Switching times are located to this fraction of the substep: the state error this
/// leaves, `~ k |v| (δτ)^2`, is far below RK4's own one-step error.
pub(crate) const ROOT_TIME_TOL: f64 = 1e-10;

/// Scratch memory for one integrating thread.
#[derive(Debug, Clone)]
pub struct Workspace {
    k: Vec<f64>,
    stage: Vec<f64>,
    trial: Vec<f64>,
    probe: Vec<f64>,
    event: Vec<f64>,
    s_start: Vec<f64>,
    s_end: Vec<f64>,
    s_probe: Vec<f64>,
}

impl Workspace {
    /// Scratch for system `sys`.
    pub fn new<S: System + ?Sized>(sys: &S) -> Self {
        let (d, n) = (sys.dim(), sys.n_switches());
        Self {
            k: vec![0.0; MAX_STAGES * d],
            stage: vec![0.0; d],
            trial: vec![0.0; d],
            probe: vec![0.0; d],
            event: vec![0.0; d],
            s_start: vec![0.0; n],
            s_end: vec![0.0; n],
            s_probe: vec![0.0; n],
        }
    }
}

/// One step of `method` of size `h` from `x` in the frozen `mode`, into `out`; with
/// `first_known`, `k[..d]` already holds the first stage's slope `f(x)` in `mode` (it does
/// not depend on `h`: every trial of a switch location from `x` shares it).
#[inline]
#[allow(clippy::too_many_arguments)]
fn rk_step<S: System + ?Sized>(
    sys: &S,
    method: RkMethod,
    x: &[f64],
    mode: Mode,
    h: f64,
    out: &mut [f64],
    k: &mut [f64],
    stage: &mut [f64],
    first_known: bool,
) {
    match method {
        RkMethod::Rk4 => tableau_step(sys, &RK4, x, mode, h, out, k, stage, first_known),
        RkMethod::Rk8 => tableau_step(sys, &RK8, x, mode, h, out, k, stage, first_known),
    }
}

/// One step of the tableau `t` (the zero entries skipped); with `first_known`, `k[..d]`
/// holds the first stage's slope `f(x)` already.
#[inline]
#[allow(clippy::too_many_arguments)]
fn tableau_step<S: System + ?Sized, const N: usize>(
    sys: &S,
    t: &ExplicitTableau<N>,
    x: &[f64],
    mode: Mode,
    h: f64,
    out: &mut [f64],
    k: &mut [f64],
    stage: &mut [f64],
    first_known: bool,
) {
    let d = x.len();
    for i in usize::from(first_known)..N {
        stage.copy_from_slice(x);
        for j in 0..i {
            let a = t.a[i][j];
            if a != 0.0 {
                let kj = &k[j * d..(j + 1) * d];
                for (s, &kv) in stage.iter_mut().zip(kj) {
                    *s += h * a * kv;
                }
            }
        }
        sys.rhs(stage, mode, &mut k[i * d..(i + 1) * d]);
    }
    out.copy_from_slice(x);
    for (i, &b) in t.b.iter().enumerate() {
        if b == 0.0 {
            continue;
        }
        let ki = &k[i * d..(i + 1) * d];
        for (o, &kv) in out.iter_mut().zip(ki) {
            *o += h * b * kv;
        }
    }
}

/// Slopes and stage states of a whole batch of states stepped together by a right-hand
/// side of user functions ([`Integrator::drive_external`]).
#[derive(Debug, Default)]
struct BatchWorkspace {
    k: Vec<f64>,
    stage: Vec<f64>,
}

impl BatchWorkspace {
    /// One step of the tableau `t` from every state of `x` (row-major) into `out`, the
    /// slopes from `f` on the whole batch. Each value is computed with exactly the
    /// operations of [`tableau_step`] (the zero entries skipped), so a batch equals the
    /// one-state step bit for bit.
    fn step<const N: usize>(
        &mut self,
        t: &ExplicitTableau<N>,
        f: &mut dyn FnMut(&[f64], &mut [f64]) -> Result<()>,
        x: &[f64],
        h: f64,
        out: &mut [f64],
    ) -> Result<()> {
        let len = x.len();
        self.k.resize(N * len, 0.0);
        self.stage.resize(len, 0.0);
        for i in 0..N {
            self.stage.copy_from_slice(x);
            for j in 0..i {
                let a = t.a[i][j];
                if a != 0.0 {
                    let kj = &self.k[j * len..(j + 1) * len];
                    for (s, &kv) in self.stage.iter_mut().zip(kj) {
                        *s += h * a * kv;
                    }
                }
            }
            f(&self.stage, &mut self.k[i * len..(i + 1) * len])?;
        }
        out.copy_from_slice(x);
        for (i, &b) in t.b.iter().enumerate() {
            if b == 0.0 {
                continue;
            }
            let ki = &self.k[i * len..(i + 1) * len];
            for (o, &kv) in out.iter_mut().zip(ki) {
                *o += h * b * kv;
            }
        }
        Ok(())
    }
}

/// Scratch memory for [`LANES`] states stepped in lockstep (coordinate-major), with the
/// single-state workspace a lane falls back to when it crosses a switch.
#[derive(Debug, Clone)]
struct LaneWorkspace {
    x: Vec<Lanes>,
    u: Vec<Lanes>,
    k: Vec<Lanes>,
    stage: Vec<Lanes>,
    trial: Vec<Lanes>,
    s_start: Vec<Lanes>,
    s_end: Vec<Lanes>,
    modes: [Mode; LANES],
    /// Whether `s_start` holds the switch values at `x` (set by a located substep,
    /// cleared when the held inputs may change).
    s_known: bool,
    single: Workspace,
    xl: Vec<f64>,
    ul: Vec<f64>,
}

impl LaneWorkspace {
    fn new<S: System + ?Sized>(sys: &S) -> Self {
        let (d, p, n) = (sys.dim(), sys.input_dim(), sys.n_switches());
        let lanes = |len| vec![[0.0; LANES]; len];
        Self {
            x: lanes(d),
            u: lanes(p),
            k: lanes(MAX_STAGES * d),
            stage: lanes(d),
            trial: lanes(d),
            s_start: lanes(n),
            s_end: lanes(n),
            modes: [0; LANES],
            s_known: false,
            single: Workspace::new(sys),
            xl: vec![0.0; d],
            ul: vec![0.0; p],
        }
    }
}

/// [`rk_step`] of [`LANES`] states at once, lane `l` in `modes[l]`: the same operations in
/// the same order as the single step, so the same values bit for bit.
#[allow(clippy::too_many_arguments)]
fn rk_step_lanes<S: System + ?Sized>(
    sys: &S,
    method: RkMethod,
    x: &[Lanes],
    u: &[Lanes],
    modes: &[Mode; LANES],
    h: f64,
    out: &mut [Lanes],
    k: &mut [Lanes],
    stage: &mut [Lanes],
) {
    match method {
        RkMethod::Rk4 => tableau_step_lanes(sys, &RK4, x, u, modes, h, out, k, stage),
        RkMethod::Rk8 => tableau_step_lanes(sys, &RK8, x, u, modes, h, out, k, stage),
    }
}

#[inline]
#[allow(clippy::too_many_arguments)]
fn tableau_step_lanes<S: System + ?Sized, const N: usize>(
    sys: &S,
    t: &ExplicitTableau<N>,
    x: &[Lanes],
    u: &[Lanes],
    modes: &[Mode; LANES],
    h: f64,
    out: &mut [Lanes],
    k: &mut [Lanes],
    stage: &mut [Lanes],
) {
    let d = x.len();
    for i in 0..N {
        stage.copy_from_slice(x);
        for j in 0..i {
            let a = t.a[i][j];
            if a != 0.0 {
                // `h * a * kv` of the single step, `h * a` rounded first as there.
                let ha = h * a;
                for (s, kv) in stage.iter_mut().zip(&k[j * d..(j + 1) * d]) {
                    for l in 0..LANES {
                        s[l] += ha * kv[l];
                    }
                }
            }
        }
        sys.rhs_lanes(stage, u, modes, &mut k[i * d..(i + 1) * d]);
    }
    out.copy_from_slice(x);
    for (i, &b) in t.b.iter().enumerate() {
        if b == 0.0 {
            continue;
        }
        let hb = h * b;
        for (o, kv) in out.iter_mut().zip(&k[i * d..(i + 1) * d]) {
            for l in 0..LANES {
                o[l] += hb * kv[l];
            }
        }
    }
}

/// The most substeps per time step an integrator takes (defined with the systems, whose
/// files may ask for substeps).
pub use crate::system::MAX_SUBSTEPS;

/// A fixed-step Runge–Kutta integrator (RK4 unless told otherwise, [`RkMethod`]):
/// `substeps` equal steps per `dt`, with switch location.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Integrator {
    substeps: usize,
    locate_switches: bool,
    method: RkMethod,
}

impl Integrator {
    /// `substeps >= 1` RK4 steps per time step, switches located.
    pub fn new(substeps: usize) -> Result<Self> {
        if substeps == 0 || substeps > MAX_SUBSTEPS {
            return Err(Error::invalid("substeps", substeps, "1 to 1000000"));
        }
        Ok(Self {
            substeps,
            locate_switches: true,
            method: RkMethod::Rk4,
        })
    }

    /// `substeps` when given (checked as [`Integrator::new`] checks it), else the
    /// system's default: what `--substeps` and `substeps=` mean everywhere.
    pub fn for_system_or<S: System + ?Sized>(sys: &S, substeps: Option<usize>) -> Result<Self> {
        match substeps {
            Some(n) => Self::new(n),
            None => Ok(Self::for_system(sys)),
        }
    }

    /// The system's default number of substeps.
    pub fn for_system<S: System + ?Sized>(sys: &S) -> Self {
        Self {
            substeps: sys.default_substeps(),
            locate_switches: true,
            method: RkMethod::Rk4,
        }
    }

    /// The same integrator with switch location turned on or off (off: plain RK4 in the
    /// mode of each step's start, kept for comparison).
    pub fn with_switch_location(mut self, on: bool) -> Self {
        self.locate_switches = on;
        self
    }

    /// The same integrator with another Runge–Kutta method (RK4 by default).
    pub fn with_method(mut self, method: RkMethod) -> Self {
        self.method = method;
        self
    }

    /// Its Runge–Kutta method.
    pub fn method(&self) -> RkMethod {
        self.method
    }

    /// RK steps per time step.
    pub fn substeps(&self) -> usize {
        self.substeps
    }

    /// Whether switches are located.
    pub fn locates_switches(&self) -> bool {
        self.locate_switches
    }

    /// Advances `x` in place by time `t` in `substeps` steps.
    pub fn advance<S: System + ?Sized>(&self, sys: &S, x: &mut [f64], t: f64, ws: &mut Workspace) {
        let h = t / self.substeps as f64;
        for _ in 0..self.substeps {
            self.substep(sys, x, h, ws);
        }
    }

    fn substep<S: System + ?Sized>(&self, sys: &S, x: &mut [f64], h: f64, ws: &mut Workspace) {
        self.substep_known(sys, x, h, ws, false)
    }

    /// [`Integrator::substep`]; with `known`, `ws.s_start`, `ws.trial` and `ws.s_end`
    /// already hold its first trial from `x` (the switch values at `x`, the full step in
    /// their mode, the switch values there), which are then not computed again.
    fn substep_known<S: System + ?Sized>(
        &self,
        sys: &S,
        x: &mut [f64],
        h: f64,
        ws: &mut Workspace,
        mut known: bool,
    ) {
        let Workspace {
            k,
            stage,
            trial,
            probe,
            event,
            s_start,
            s_end,
            s_probe,
        } = ws;
        let mut left = h;
        let located = if sys.n_switches() == 0 || !self.locate_switches {
            0
        } else {
            MAX_EVENTS_PER_SUBSTEP
        };
        for _ in 0..located {
            let mode = if known {
                known = false;
                mode_from_values(s_start)
            } else {
                let mode = sys.mode(x, s_start);
                rk_step(sys, self.method, x, mode, left, trial, k, stage, false);
                sys.switch_values(trial, s_end);
                mode
            };
            let end_mode = mode_from_values(s_end);
            if end_mode == mode {
                x.copy_from_slice(trial);
                return;
            }
            // Earliest switch among those that changed; `event` holds the state there.
            let mut best_tau = left;
            let mut found = false;
            for i in 0..sys.n_switches() {
                let bit = 1 << i;
                if (end_mode ^ mode) & bit == 0 {
                    continue;
                }
                // Has switch i changed by the current best time?
                let (end_value, end_state): (f64, &[f64]) = if found {
                    sys.switch_values(event, s_probe);
                    (s_probe[i], event)
                } else {
                    (s_end[i], trial)
                };
                if (end_value >= 0.0) == (mode & bit != 0) {
                    continue;
                }
                probe.copy_from_slice(end_state);
                let tau = locate_switch(
                    sys,
                    self.method,
                    x,
                    mode,
                    i,
                    (s_start[i], end_value, best_tau),
                    probe,
                    (k, stage, trial, s_probe),
                );
                best_tau = tau;
                event.copy_from_slice(probe);
                found = true;
            }
            if !found {
                rk_step(sys, self.method, x, mode, left, trial, k, stage, false);
                x.copy_from_slice(trial);
                return;
            }
            x.copy_from_slice(event);
            left -= best_tau;
            if left <= ROOT_TIME_TOL * h {
                return;
            }
        }
        let mode = sys.mode(x, s_start);
        rk_step(sys, self.method, x, mode, left, trial, k, stage, false);
        x.copy_from_slice(trial);
    }

    /// [`Integrator::advance`] of the [`LANES`] states in `ws.x` (the first `active` of
    /// them real, the rest padding) with the inputs `ws.u` held (`held`: else the
    /// autonomous flow), in lockstep: every lane takes the frozen-mode step together, and a
    /// lane whose mode changed over it is stepped again on its own with switch location,
    /// exactly as [`Integrator::advance`] would. The same values bit for bit.
    fn advance_lanes<S: System + ?Sized>(
        &self,
        sys: &S,
        held: bool,
        t: f64,
        active: usize,
        ws: &mut LaneWorkspace,
    ) {
        let h = t / self.substeps as f64;
        for _ in 0..self.substeps {
            self.substep_lanes(sys, held, h, active, ws);
        }
        if held {
            // The next step may hold other inputs, which move the switches.
            ws.s_known = false;
        }
    }

    fn substep_lanes<S: System + ?Sized>(
        &self,
        sys: &S,
        held: bool,
        h: f64,
        active: usize,
        ws: &mut LaneWorkspace,
    ) {
        let LaneWorkspace {
            x,
            u,
            k,
            stage,
            trial,
            s_start,
            s_end,
            modes,
            s_known,
            single,
            xl,
            ul,
        } = ws;
        let n = sys.n_switches();
        if n > 0 {
            if !*s_known {
                sys.switch_values_lanes(x, u, s_start);
            }
            for (l, m) in modes.iter_mut().enumerate() {
                *m = lane_mode(s_start, l);
            }
        }
        rk_step_lanes(sys, self.method, x, u, modes, h, trial, k, stage);
        *s_known = false;
        if n > 0 && self.locate_switches {
            sys.switch_values_lanes(trial, u, s_end);
            for l in 0..active {
                if lane_mode(s_end, l) == modes[l] {
                    continue;
                }
                // The lane's first trial is the one just taken: hand it over.
                gather_lane(x, l, xl);
                gather_lane(s_start, l, &mut single.s_start);
                gather_lane(trial, l, &mut single.trial);
                gather_lane(s_end, l, &mut single.s_end);
                // The first slope f(x), which the switch location reuses.
                for (c, kc) in k[..xl.len()].iter().enumerate() {
                    single.k[c] = kc[l];
                }
                if held {
                    gather_lane(u, l, ul);
                    let forced = Forced {
                        system: sys,
                        input: ul,
                    };
                    self.substep_known(&forced, xl, h, single, true);
                    sys.switch_values_forced(xl, ul, &mut single.s_end);
                } else {
                    self.substep_known(sys, xl, h, single, true);
                    sys.switch_values(xl, &mut single.s_end);
                }
                scatter_lane(xl, l, trial);
                scatter_lane(&single.s_end, l, s_end);
            }
            // `s_end` holds the switch values at every lane's new state now: the next
            // substep's start (the values it would compute).
            std::mem::swap(s_start, s_end);
            *s_known = true;
        }
        x.copy_from_slice(trial);
    }

    /// The flow map `F(x) = x(dt)` of every state in `states` (row-major), in parallel.
    pub fn flow_map<S: System + ?Sized>(&self, sys: &S, states: &[f64]) -> Result<Vec<f64>> {
        let what = || format!("{} flow map output", sys.name());
        self.drive(sys, states, Held::None, 1, Keep::Last, &what)
    }

    /// The forced flow map `F(x_n, u_n)` (the input held over `dt`) of every state of
    /// `states` with its input of `inputs` (row-major, `p` values each), in parallel.
    pub fn forced_flow_map<S: System + ?Sized>(
        &self,
        sys: &S,
        states: &[f64],
        inputs: &[f64],
    ) -> Result<Vec<f64>> {
        let what = || format!("{} forced flow map output", sys.name());
        self.drive(sys, states, Held::PerState(inputs), 1, Keep::Last, &what)
    }

    /// Trajectories of `steps` time steps from each initial state in `x0` (row-major).
    pub fn trajectories<S: System + ?Sized>(
        &self,
        sys: &S,
        x0: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        let what = || format!("{} trajectories", sys.name());
        let data = self.drive(sys, x0, Held::None, steps, Keep::All, &what)?;
        Trajectories::from_vec(x0.len() / sys.dim(), steps + 1, sys.dim(), data)
    }

    /// True trajectories under input sequences: `x0` row-major (`n` states), `inputs`
    /// `[sequence][step][input]` with `steps` inputs per sequence.
    pub fn forced_trajectories<S: System + ?Sized>(
        &self,
        sys: &S,
        x0: &[f64],
        inputs: &[f64],
        steps: usize,
    ) -> Result<Trajectories> {
        let what = || format!("{} trajectories under inputs", sys.name());
        let data = self.drive(sys, x0, Held::Sequences(inputs), steps, Keep::All, &what)?;
        Trajectories::from_vec(x0.len() / sys.dim(), steps + 1, sys.dim(), data)
    }

    /// The one parallel driver of every batch of integrations: `steps` steps of `dt` from each
    /// state of `x0` (row-major), each trajectory on its own thread-local [`Workspace`],
    /// with the input `held` (if any) over each step. Returns every state of each
    /// trajectory (`[trajectory][step][coordinate]`, [`Keep::All`]) or only the last
    /// ([`Keep::Last`]); a non-finite result is an error that names `what`.
    fn drive<S: System + ?Sized>(
        &self,
        sys: &S,
        x0: &[f64],
        held: Held<'_>,
        steps: usize,
        keep: Keep,
        what: &dyn Fn() -> String,
    ) -> Result<Vec<f64>> {
        check_dynamics(sys)?;
        let d = sys.dim();
        check_states(x0, d)?;
        let n = x0.len() / d;
        let p = sys.input_dim();
        if let Held::PerState(u) | Held::Sequences(u) = held {
            if p == 0 {
                return Err(Error::NoInputs {
                    system: sys.name().to_string(),
                });
            }
            let per = if matches!(held, Held::Sequences(_)) {
                steps * p
            } else {
                p
            };
            if u.len() != n * per {
                return Err(Error::Shape {
                    what: "inputs",
                    expected: format!("{} values ({per} per state, {n} states)", n * per),
                    found: format!("{}", u.len()),
                });
            }
            ensure_finite(u, || "inputs".into())?;
        }
        let states = match keep {
            Keep::All => steps.saturating_add(1),
            Keep::Last => 1,
        };
        let len = states * d;
        let mut data = crate::integrate::trajectory::reserve(n, states, d)?;
        data.resize(n * len, 0.0);
        if let Some(ext) = sys.external() {
            self.drive_external(ext, x0, held, steps, keep, &mut data)?;
        } else if sys.prefers_lanes() {
            data.par_chunks_mut(len * LANES).enumerate().for_each_init(
                || LaneWorkspace::new(sys),
                |ws, (c, trajs)| self.drive_lanes(sys, x0, held, steps, keep, c * LANES, trajs, ws),
            );
        } else {
            self.drive_one_by_one(sys, x0, held, steps, keep, &mut data);
        }
        ensure_finite(&data, || format!("{} (the integration blew up)", what()))?;
        Ok(data)
    }

    /// [`Integrator::drive`]'s work for a system of user functions: every state steps
    /// together, one call of its flow map per step, or this integrator's tableau over all
    /// of them with its right-hand side (the system cuts each call into its blocks). On
    /// this thread: the functions hold whatever parallelism they have.
    fn drive_external(
        &self,
        ext: &ExternalSystem,
        x0: &[f64],
        held: Held<'_>,
        steps: usize,
        keep: Keep,
        data: &mut [f64],
    ) -> Result<()> {
        let (d, p) = (ext.dim(), ext.input_dim());
        let n = x0.len() / d;
        let len = data.len() / n;
        let store = |data: &mut [f64], x: &[f64], t: usize| {
            for (traj, row) in data.chunks_exact_mut(len).zip(x.chunks_exact(d)) {
                traj[t * d..(t + 1) * d].copy_from_slice(row);
            }
        };
        let mut x = x0.to_vec();
        let mut next = vec![0.0; x.len()];
        let mut u = Vec::new();
        let mut batch = BatchWorkspace::default();
        if matches!(keep, Keep::All) {
            store(data, &x, 0);
        }
        for t in 0..steps {
            let u: &[f64] = match held {
                Held::None => &[],
                Held::PerState(all) => all,
                Held::Sequences(all) => {
                    u.clear();
                    for k in 0..n {
                        u.extend_from_slice(&all[(k * steps + t) * p..(k * steps + t + 1) * p]);
                    }
                    &u
                }
            };
            match ext.dynamics_kind() {
                Some(DynamicsKind::FlowMap) => {
                    ext.dynamics(&x, u, &mut next)?;
                    std::mem::swap(&mut x, &mut next);
                }
                Some(DynamicsKind::Rhs) => {
                    let h = ext.dt() / self.substeps as f64;
                    for _ in 0..self.substeps {
                        let mut f = |stage: &[f64], k: &mut [f64]| ext.dynamics(stage, u, k);
                        match self.method {
                            RkMethod::Rk4 => batch.step(&RK4, &mut f, &x, h, &mut next)?,
                            RkMethod::Rk8 => batch.step(&RK8, &mut f, &x, h, &mut next)?,
                        }
                        std::mem::swap(&mut x, &mut next);
                    }
                }
                None => {
                    return Err(Error::NoDynamics {
                        system: ext.name().to_string(),
                    })
                }
            }
            if matches!(keep, Keep::All) {
                store(data, &x, t + 1);
            }
        }
        if matches!(keep, Keep::Last) {
            store(data, &x, 0);
        }
        Ok(())
    }

    /// [`Integrator::drive`]'s work one trajectory at a time, each on its own thread-local
    /// [`Workspace`], into `data` (one chunk of [`Keep`]'s length per trajectory).
    fn drive_one_by_one<S: System + ?Sized>(
        &self,
        sys: &S,
        x0: &[f64],
        held: Held<'_>,
        steps: usize,
        keep: Keep,
        data: &mut [f64],
    ) {
        let (d, p, dt) = (sys.dim(), sys.input_dim(), sys.dt());
        let len = data.len() / (x0.len() / d);
        data.par_chunks_mut(len).enumerate().for_each_init(
            || Workspace::new(sys),
            |ws, (k, traj)| {
                traj[..d].copy_from_slice(&x0[k * d..(k + 1) * d]);
                for t in 0..steps {
                    let next = match keep {
                        Keep::Last => &mut traj[..d],
                        Keep::All => {
                            let (done, rest) = traj.split_at_mut((t + 1) * d);
                            let next = &mut rest[..d];
                            next.copy_from_slice(&done[t * d..]);
                            next
                        }
                    };
                    let input = match held {
                        Held::None => None,
                        Held::PerState(u) => Some(&u[k * p..(k + 1) * p]),
                        Held::Sequences(u) => {
                            Some(&u[(k * steps + t) * p..(k * steps + t + 1) * p])
                        }
                    };
                    match input {
                        None => self.advance(sys, next, dt, ws),
                        Some(input) => self.advance(&Forced { system: sys, input }, next, dt, ws),
                    }
                }
            },
        );
    }

    /// [`Integrator::drive`]'s work for the trajectories `first..` whose output rows are
    /// `trajs` (at most [`LANES`] of them), in lockstep. Missing lanes repeat the first
    /// trajectory's state, so they compute finite values that are thrown away.
    #[allow(clippy::too_many_arguments)]
    fn drive_lanes<S: System + ?Sized>(
        &self,
        sys: &S,
        x0: &[f64],
        held: Held<'_>,
        steps: usize,
        keep: Keep,
        first: usize,
        trajs: &mut [f64],
        ws: &mut LaneWorkspace,
    ) {
        let (d, p) = (sys.dim(), sys.input_dim());
        let len = match keep {
            Keep::All => (steps + 1) * d,
            Keep::Last => d,
        };
        let active = trajs.len() / len;
        let traj = |l: usize| first + l.min(active - 1);
        ws.s_known = false;
        for l in 0..LANES {
            let k = traj(l);
            scatter_lane(&x0[k * d..(k + 1) * d], l, &mut ws.x);
        }
        for l in 0..active {
            trajs[l * len..l * len + d].copy_from_slice(&x0[(first + l) * d..(first + l + 1) * d]);
        }
        match held {
            Held::None => ws.u.iter_mut().for_each(|c| *c = [0.0; LANES]),
            Held::PerState(u) => {
                for l in 0..LANES {
                    let k = traj(l);
                    scatter_lane(&u[k * p..(k + 1) * p], l, &mut ws.u);
                }
            }
            Held::Sequences(_) => {}
        }
        let dt = sys.dt();
        for t in 0..steps {
            if let Held::Sequences(u) = held {
                for l in 0..LANES {
                    let at = traj(l) * steps + t;
                    scatter_lane(&u[at * p..(at + 1) * p], l, &mut ws.u);
                }
            }
            self.advance_lanes(sys, !matches!(held, Held::None), dt, active, ws);
            if let Keep::All = keep {
                for l in 0..active {
                    let at = l * len + (t + 1) * d;
                    gather_lane(&ws.x, l, &mut trajs[at..at + d]);
                }
            }
        }
        if let Keep::Last = keep {
            for l in 0..active {
                gather_lane(&ws.x, l, &mut trajs[l * len..(l + 1) * len]);
            }
        }
    }
}

/// The input a [`Integrator::drive`] holds over each step.
#[derive(Debug, Clone, Copy)]
enum Held<'a> {
    /// None: the autonomous flow.
    None,
    /// One input per state (`p` values each), the same at every step.
    PerState(&'a [f64]),
    /// A sequence per state: `[state][step][input]`.
    Sequences(&'a [f64]),
}

/// Which states a [`Integrator::drive`] returns.
#[derive(Debug, Clone, Copy)]
enum Keep {
    /// Every state of each trajectory, the initial one included.
    All,
    /// The state after the last step.
    Last,
}

/// Finds the time in `(0, t_hi]` at which switch `i` changes sign along one frozen-mode RK
/// step from `x`, by Illinois regula falsi. `values = (s_i(x), s_i at t_hi, t_hi)`;
/// `hi_state` enters as the state at `t_hi` and leaves as the state at the returned time,
/// which is on the new side of the switch (so the next step starts in the new mode).
/// `scratch.0` (the slopes) enters holding `f(x)` in `mode` from the trial step.
#[allow(clippy::too_many_arguments)]
fn locate_switch<S: System + ?Sized>(
    sys: &S,
    method: RkMethod,
    x: &[f64],
    mode: Mode,
    i: usize,
    values: (f64, f64, f64),
    hi_state: &mut [f64],
    scratch: (&mut [f64], &mut [f64], &mut [f64], &mut [f64]),
) -> f64 {
    let (k, stage, tmp, s) = scratch;
    let (fa0, fb0, t_hi) = values;
    let old_side = mode & (1 << i) != 0;
    let (mut a, mut fa, mut b, mut fb) = (0.0, fa0, t_hi, fb0);
    let mut retained = 0i8;
    let tol = ROOT_TIME_TOL * t_hi;
    for _ in 0..MAX_ROOT_ITERATIONS {
        if b - a <= tol {
            break;
        }
        let mut c = b - fb * (b - a) / (fb - fa);
        if !(c > a && c < b) {
            c = 0.5 * (a + b);
        }
        rk_step(sys, method, x, mode, c, tmp, k, stage, true);
        sys.switch_values(tmp, s);
        let fc = s[i];
        if (fc >= 0.0) == old_side {
            a = c;
            fa = fc;
            if retained == -1 {
                fb *= 0.5;
            }
            retained = -1;
        } else {
            b = c;
            fb = fc;
            hi_state.copy_from_slice(tmp);
            if retained == 1 {
                fa *= 0.5;
            }
            retained = 1;
        }
    }
    b
}

/// A system must have a right-hand side to be integrated (CPU and GPU flow maps alike).
pub(crate) fn check_dynamics<S: System + ?Sized>(sys: &S) -> Result<()> {
    if sys.has_dynamics() {
        Ok(())
    } else {
        Err(Error::NoDynamics {
            system: sys.name().to_string(),
        })
    }
}

/// Initial states must be non-empty, whole states of dimension `d`, and finite (CPU and
/// GPU flow maps alike).
pub(crate) fn check_states(states: &[f64], d: usize) -> Result<()> {
    if states.is_empty() {
        return Err(Error::EmptySampleSet("no states to integrate".into()));
    }
    if !states.len().is_multiple_of(d) {
        return Err(crate::error::shape(
            "states",
            format!("whole states of dimension {d}"),
            format!("{} values", states.len()),
        ));
    }
    ensure_finite(states, || "initial states".into())
}

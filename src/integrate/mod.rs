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

mod lanes;
mod step;
mod tableau;
pub mod trajectory;

use rayon::prelude::*;

use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::system::{
    gather_lane, lane_mode, mode_from_values, scatter_lane, DynamicsKind, ExternalSystem, Forced,
    System, LANES,
};

use lanes::*;
pub use step::Workspace;
use step::*;
pub(crate) use step::{MAX_EVENTS_PER_SUBSTEP, MAX_ROOT_ITERATIONS, ROOT_TIME_TOL};
pub use tableau::{ExplicitTableau, RkMethod, RK4, RK8};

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

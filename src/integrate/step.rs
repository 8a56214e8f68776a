//! One frozen-mode Runge–Kutta step of one state ([`rk_step`]) and the location of a
//! switch within it ([`locate_switch`], Illinois regula falsi), with their scratch memory.

use super::tableau::*;
use crate::system::{Mode, System};

/// Stages of the largest tableau (the workspace holds this many slopes).
pub(super) const MAX_STAGES: usize = 12;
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
    pub(super) k: Vec<f64>,
    pub(super) stage: Vec<f64>,
    pub(super) trial: Vec<f64>,
    pub(super) probe: Vec<f64>,
    pub(super) event: Vec<f64>,
    pub(super) s_start: Vec<f64>,
    pub(super) s_end: Vec<f64>,
    pub(super) s_probe: Vec<f64>,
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
pub(super) fn rk_step<S: System + ?Sized>(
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
pub(super) fn tableau_step<S: System + ?Sized, const N: usize>(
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

/// Finds the time in `(0, t_hi]` at which switch `i` changes sign along one frozen-mode RK
/// step from `x`, by Illinois regula falsi. `values = (s_i(x), s_i at t_hi, t_hi)`;
/// `hi_state` enters as the state at `t_hi` and leaves as the state at the returned time,
/// which is on the new side of the switch (so the next step starts in the new mode).
/// `scratch.0` (the slopes) enters holding `f(x)` in `mode` from the trial step.
#[allow(clippy::too_many_arguments)]
pub(super) fn locate_switch<S: System + ?Sized>(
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

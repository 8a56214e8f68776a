//! [`LANES`] states stepped in lockstep (a system file's bytecode dispatched once for all):
//! the lanes' scratch memory and their Runge–Kutta step.

use super::step::*;
use super::tableau::*;
use crate::error::Result;
use crate::system::{Lanes, Mode, System, LANES};

/// Slopes and stage states of a whole batch of states stepped together by a right-hand
/// side of user functions ([`Integrator::drive_external`]).
#[derive(Debug, Default)]
pub(super) struct BatchWorkspace {
    pub(super) k: Vec<f64>,
    pub(super) stage: Vec<f64>,
}

impl BatchWorkspace {
    /// One step of the tableau `t` from every state of `x` (row-major) into `out`, the
    /// slopes from `f` on the whole batch. Each value is computed with exactly the
    /// operations of [`tableau_step`] (the zero entries skipped), so a batch equals the
    /// one-state step bit for bit.
    pub(super) fn step<const N: usize>(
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
pub(super) struct LaneWorkspace {
    pub(super) x: Vec<Lanes>,
    pub(super) u: Vec<Lanes>,
    pub(super) k: Vec<Lanes>,
    pub(super) stage: Vec<Lanes>,
    pub(super) trial: Vec<Lanes>,
    pub(super) s_start: Vec<Lanes>,
    pub(super) s_end: Vec<Lanes>,
    pub(super) modes: [Mode; LANES],
    /// Whether `s_start` holds the switch values at `x` (set by a located substep,
    /// cleared when the held inputs may change).
    pub(super) s_known: bool,
    pub(super) single: Workspace,
    pub(super) xl: Vec<f64>,
    pub(super) ul: Vec<f64>,
}

impl LaneWorkspace {
    pub(super) fn new<S: System + ?Sized>(sys: &S) -> Self {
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
pub(super) fn rk_step_lanes<S: System + ?Sized>(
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
pub(super) fn tableau_step_lanes<S: System + ?Sized, const N: usize>(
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

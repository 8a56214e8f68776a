//! The classic baseline of Koopman MPC: the true system linearised at the target
//! ([`linearised`], lifted by [`AffineLift`]), about the input that holds it there
//! ([`holding_input`], Gauss–Newton).

use nalgebra::{DMatrix, DVector};

pub use super::problem::{Disturbance, InputModel, MpcSettings, Plan, Prediction, SqpSettings};
use crate::error::{ensure_finite, Error, Result};
use crate::integrate::Integrator;
use crate::observables::Observables;
use crate::system::{Interval, System};

/// One step `F(x, u)` of the true system, checked finite.
pub(super) fn forced_step(
    sys: &dyn System,
    integrator: &Integrator,
    x: &[f64],
    u: &[f64],
) -> Result<Vec<f64>> {
    let y = integrator.forced_flow_map(sys, x, u)?;
    ensure_finite(&y, || {
        format!("the {} flow map at {x:?}, {u:?}", sys.name())
    })?;
    Ok(y)
}

/// The true system linearised at an equilibrium `(x_ref, u_ref)` (`F(x_ref, u_ref) =
/// x_ref`) by central differences of the flow map, as an affine model in the absolute
/// state: `x' = x_ref + A (x − x_ref) + B (u − u_ref)`, written with a constant observable,
/// `z = [x, 1]`, `A_z = [[A, c], [0, 1]]`, `B_z = [B; 0]`, `c = x_ref − A x_ref − B u_ref`.
/// The classic baseline of Koopman MPC (lift: [`AffineLift`]).
pub fn linearised(
    sys: &dyn System,
    integrator: &Integrator,
    x_ref: &[f64],
    u_ref: &[f64],
) -> Result<InputModel> {
    let (d, p) = (sys.dim(), sys.input_dim());
    if x_ref.len() != d || u_ref.len() != p || p == 0 {
        return Err(crate::error::shape(
            "linearisation point",
            format!("{d} states and {p} inputs"),
            format!("{} and {}", x_ref.len(), u_ref.len()),
        ));
    }
    let flow = |x: &[f64], u: &[f64]| forced_step(sys, integrator, x, u);
    // Central differences: truncation O(h²), rounding O(ε/h); h = 1e-5 balances them for
    // O(1) states (error ~1e-10).
    const H: f64 = 1e-5;
    let mut a = DMatrix::zeros(d, d);
    for j in 0..d {
        let (mut xp, mut xm) = (x_ref.to_vec(), x_ref.to_vec());
        xp[j] += H;
        xm[j] -= H;
        let (fp, fm) = (flow(&xp, u_ref)?, flow(&xm, u_ref)?);
        for i in 0..d {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * H);
        }
    }
    let mut b = DMatrix::zeros(d, p);
    for j in 0..p {
        let (mut up, mut um) = (u_ref.to_vec(), u_ref.to_vec());
        up[j] += H;
        um[j] -= H;
        let (fp, fm) = (flow(x_ref, &up)?, flow(x_ref, &um)?);
        for i in 0..d {
            b[(i, j)] = (fp[i] - fm[i]) / (2.0 * H);
        }
    }
    let xr = DVector::from_column_slice(x_ref);
    let c = &xr - &a * &xr - &b * DVector::from_column_slice(u_ref);
    let mut az = DMatrix::zeros(d + 1, d + 1);
    az.view_mut((0, 0), (d, d)).copy_from(&a);
    az.view_mut((0, d), (d, 1)).copy_from(&c);
    az[(d, d)] = 1.0;
    let mut bz = DMatrix::zeros(d + 1, p);
    bz.view_mut((0, 0), (d, p)).copy_from(&b);
    InputModel::new(az, bz, d)
}

/// The input that holds `x_ref` at rest, `F(x_ref, u) = x_ref`, by Gauss–Newton on the
/// flow map from several starts (least squares when no input holds it exactly); with the
/// residual `|F(x_ref, u) − x_ref|∞` it leaves.
pub fn holding_input(
    sys: &dyn System,
    integrator: &Integrator,
    x_ref: &[f64],
) -> Result<(Vec<f64>, f64)> {
    let (d, p) = (sys.dim(), sys.input_dim());
    if x_ref.len() != d || p == 0 {
        return Err(crate::error::shape(
            "target state",
            format!("{d} values ({p} inputs)"),
            format!("{}", x_ref.len()),
        ));
    }
    ensure_finite(x_ref, || "the target state".into())?;
    let residual = |u: &[f64]| -> Result<DVector<f64>> {
        let y = forced_step(sys, integrator, x_ref, u)?;
        Ok(DVector::from_iterator(
            d,
            y.iter().zip(x_ref).map(|(a, b)| a - b),
        ))
    };
    // Gauss–Newton from several starts: u = 0 and the 3^p points {lo/2, 0, hi/2}^p (at most
    // 3^4): from a start where a cable is slack the flow map is flat in that winch, and
    // Newton cannot leave it. The best end point wins.
    let bounds = sys.input_bounds();
    let levels = |b: &Interval| [0.0, 0.5 * b.lo, 0.5 * b.hi];
    let starts = 3usize.pow(p.min(4) as u32);
    let mut best: Option<(Vec<f64>, DVector<f64>)> = None;
    for s in 0..starts {
        let mut code = s;
        let u0: Vec<f64> = (0..p)
            .map(|j| {
                let level = if j < 4 { code % 3 } else { 0 };
                code /= 3;
                levels(&bounds[j])[level]
            })
            .collect();
        let (u, r) = gauss_newton(&residual, u0, d, p)?;
        if best.as_ref().is_none_or(|(_, b)| r.norm() < b.norm()) {
            best = Some((u, r));
        }
    }
    let (u, r) = best.ok_or_else(|| Error::LinearAlgebra("holding input: no start".into()))?;
    Ok((u, r.amax()))
}

/// Gauss–Newton with backtracking on `residual(u)` from `u`, forward-difference Jacobian.
pub(super) fn gauss_newton(
    residual: &dyn Fn(&[f64]) -> Result<DVector<f64>>,
    mut u: Vec<f64>,
    d: usize,
    p: usize,
) -> Result<(Vec<f64>, DVector<f64>)> {
    const H: f64 = 1e-6;
    let mut r = residual(&u)?;
    for _ in 0..50 {
        let mut jac = DMatrix::zeros(d, p);
        for j in 0..p {
            let mut up = u.clone();
            up[j] += H;
            let rp = residual(&up)?;
            jac.set_column(j, &((rp - &r) / H));
        }
        let step = jac
            .svd(true, true)
            .solve(&r, 1e-12)
            .map_err(|e| Error::LinearAlgebra(format!("holding input: {e}")))?;
        // Backtracking: a full step can slacken a cable, where the flow map is flat in u.
        let mut scale = 1.0;
        let mut accepted = None;
        while scale > 1e-6 {
            let trial: Vec<f64> = u
                .iter()
                .zip(step.iter())
                .map(|(v, s)| v - scale * s)
                .collect();
            let next = residual(&trial)?;
            if next.norm() < r.norm() {
                accepted = Some((trial, next));
                break;
            }
            scale *= 0.5;
        }
        let Some((trial, next)) = accepted else { break };
        let done = r.norm() - next.norm() <= 1e-12 * r.norm();
        u = trial;
        r = next;
        if done || r.amax() < 1e-14 {
            break;
        }
    }
    Ok((u, r))
}

/// `z = [x, 1]`: the lifting of [`linearised`]'s affine model.
#[derive(Debug, Clone, Copy)]
pub struct AffineLift {
    pub d: usize,
}

impl Observables for AffineLift {
    fn state_dim(&self) -> usize {
        self.d
    }
    fn dim(&self) -> usize {
        self.d + 1
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        z[..self.d].copy_from_slice(x);
        z[self.d] = 1.0;
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "affine", "dim": self.d + 1 })
    }
}

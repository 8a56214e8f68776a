//! Systems with inputs: QMC pairs over state × input, the lifted model with inputs, its
//! open-loop evaluation, and model predictive control ([`mpc`]).
//!
//! The model is Korda & Mezić's (2018): the state is lifted, the input is not,
//!
//! ```text
//! z_{t+1} = A z_t + B u_t,      z = [x, g(x)],      x_{t+1} = F(x_t, u_t)
//! ```
//!
//! with `u` held over `dt`. `[A B]` is the least-squares fit on the rows `[z(x_n) | u_n]`
//! against `z(F(x_n, u_n))`, solved exactly by the same streamed QR and solver as the
//! autonomous KDE ([`crate::kde::Factor::with_inputs`]). The QMC points are Halton points in
//! `d + p` dimensions: the first `d` coordinates are the state (bases 2, 3, …, the same
//! points the autonomous sampling draws) kept where `H(x) ≤ H_max`, the last `p` are the
//! input, scaled to the box `U`.
//!
//! A constant `B` cannot represent an input that acts through the state (RK4's update
//! multiplies `u` by functions of `x`): its one-step error has a floor no dictionary moves.
//! The **bilinear** class ([`ModelClass::Bilinear`]) adds the products of each input with
//! the lifted state,
//!
//! ```text
//! z_{t+1} = A z_t + Σ_i u_i B_i z_t + B u_t
//! ```
//!
//! fitted the same way on the rows `[z | u ⊗ z | u]` (Bruder, Fu & Vasudevan 2021;
//! Folkestad & Burdick 2021): the factor's input columns are those `p (m + 1)` regressors,
//! `B_i` the columns `i m .. (i + 1) m` of the fitted input matrix and `B` its last `p`.

pub mod baseline;
pub mod closed_loop;
pub mod controller;
pub mod mpc;
pub mod problem;
pub mod sqp;

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::backend::Compute;
use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::Integrator;
use crate::kde::{default_block, solve, Factor, KdeOptions, Koopman, QrReducer, RowSource};
use crate::observables::Observables;
use crate::sampling::{SampleRequest, Sampler};
use crate::system::{Interval, System};
use crate::util::timings::{timed, Timings};

/// QMC pairs of a system with inputs: `fx[n] = F(x[n], u[n])`.
#[derive(Debug, Clone, PartialEq)]
pub struct InputPairs {
    pub d: usize,
    pub p: usize,
    /// States, row-major (`d` a row).
    pub x: Vec<f64>,
    /// Inputs, row-major (`p` a row).
    pub u: Vec<f64>,
    /// Successors, row-major.
    pub fx: Vec<f64>,
    /// Halton indices of the pairs (empty for pairs read from a file).
    pub indices: Vec<u64>,
    /// Raw Halton indices drawn.
    pub raw_count: u64,
}

impl InputPairs {
    /// The one-step pairs `(x_t, u_t, x_{t+1})` of trajectories driven by `inputs`
    /// (`[trajectory][step][input]`, `p` per step), in the order of [`Trajectories::pairs`].
    pub fn from_trajectories(truth: &Trajectories, inputs: &[f64], p: usize) -> Result<Self> {
        let (x, fx) = truth.pairs();
        let n = x.len() / truth.dim().max(1);
        if inputs.len() != n * p {
            return Err(Error::Shape {
                what: "inputs of the trajectories",
                expected: format!("{} values ({p} per step, {n} steps)", n * p),
                found: format!("{}", inputs.len()),
            });
        }
        Ok(Self {
            d: truth.dim(),
            p,
            x,
            u: inputs.to_vec(),
            fx,
            indices: (0..n as u64).collect(),
            raw_count: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.x.len() / self.d.max(1)
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// Scales a unit-cube coordinate into `b`.
#[inline]
fn scale(b: &Interval, v: f64) -> f64 {
    b.lo + b.width() * v
}

crate::choice! {
    /// How the inputs enter a lifted model.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum ModelClass: "model class" {
        /// `z' = A z + B u` (Korda & Mezić).
        #[default]
        Linear = "linear",
        /// `z' = A z + Σ_i u_i B_i z + B u`: the input acts through the state.
        Bilinear = "bilinear",
        /// `z' = A z + Σ_i (u_i B_i + u_i² C_i) z + B u + C u²` (each input squared, no
        /// cross products): RK4's held-input update is a polynomial in `u`, of which the
        /// bilinear class keeps the first power.
        Quadratic = "quadratic",
    }
}

impl ModelClass {
    /// Powers of the input in the regressors.
    fn degree(self) -> usize {
        match self {
            Self::Linear => 0,
            Self::Bilinear => 1,
            Self::Quadratic => 2,
        }
    }

    /// The input regressors of a row for `m` observables and `p` inputs: `p` (linear), or
    /// `k p (m + 1)` for the powers `k` = 1 (bilinear: `u ⊗ z`, then `u`) or 2
    /// (quadratic: `u ⊗ z, u² ⊗ z`, then `u, u²`).
    pub fn regressors(self, m: usize, p: usize) -> usize {
        match self.degree() {
            0 => p,
            k => k * p * (m + 1),
        }
    }

    /// The inputs `p` of an input matrix of `cols` columns for `m` observables, if whole.
    pub fn inputs(self, m: usize, cols: usize) -> Option<usize> {
        let per = self.regressors(m, 1);
        (cols > 0 && cols % per == 0).then_some(cols / per)
    }

    /// The input regressors of one row into `out` ([`ModelClass::regressors`] values): `u`,
    /// or `u_0 z, …, u_{p-1} z, u` (bilinear), or `u ⊗ z, u² ⊗ z, u, u²` (quadratic).
    pub fn fill(self, z: &[f64], u: &[f64], out: &mut [f64]) {
        let (m, p, k) = (z.len(), u.len(), self.degree());
        if k == 0 {
            out.copy_from_slice(u);
            return;
        }
        for power in 1..=k {
            let block = &mut out[(power - 1) * p * m..power * p * m];
            for (i, &ui) in u.iter().enumerate() {
                let w = ui.powi(power as i32);
                for (o, &zj) in block[i * m..(i + 1) * m].iter_mut().zip(z) {
                    *o = w * zj;
                }
            }
        }
        let tail = &mut out[k * p * m..];
        for power in 1..=k {
            for (o, &ui) in tail[(power - 1) * p..power * p].iter_mut().zip(u) {
                *o = ui.powi(power as i32);
            }
        }
    }
}

/// Checks that a system takes inputs; returns how many.
pub fn check_inputs(sys: &dyn System) -> Result<usize> {
    match sys.input_dim() {
        0 => Err(Error::NoInputs {
            system: sys.name().to_string(),
        }),
        p => Ok(p),
    }
}

/// QMC points over state × input: the accepted states of `request` (the autonomous
/// sampling's, on `compute`: Halton coordinates 1..d, kept where `H(x) ≤ H_max`) with the
/// input of each from the same Halton point's last `p` coordinates (bases after the
/// state's), scaled to `U` in f64 on the host. Returns the states, inputs, indices and the
/// raw count drawn.
pub fn sample(
    compute: &dyn Compute,
    sys: &dyn System,
    request: SampleRequest,
    start: u64,
) -> Result<(Vec<f64>, Vec<f64>, Vec<u64>, u64)> {
    sample_with(compute, sys, &Sampler::default(), request, start)
}

/// [`sample`] of the points of `sampler`: its `d`-dimensional points for the states, the
/// last `p` coordinates of its `(d + p)`-dimensional points for the inputs (the first `d`
/// of those are the states' own).
pub fn sample_with(
    compute: &dyn Compute,
    sys: &dyn System,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
) -> Result<(Vec<f64>, Vec<f64>, Vec<u64>, u64)> {
    let p = check_inputs(sys)?;
    let d = sys.dim();
    let set = crate::sampling::sample_with(compute, sys, sampler, request, start, &|_| {})?;
    if set.is_empty() {
        return Err(Error::EmptySampleSet(format!(
            "none of {} Halton points lies in the {} sampling region",
            set.raw_count,
            sys.name()
        )));
    }
    let points = sampler.prepare(d + p)?;
    let ubounds = sys.input_bounds();
    let mut u = vec![0.0; set.len() * p];
    u.par_chunks_mut(p)
        .zip(set.indices.par_iter())
        .try_for_each(|(us, &i)| -> Result<()> {
            let mut point = vec![0.0; d + p];
            points.point(i, &mut point)?;
            for ((v, q), b) in us.iter_mut().zip(&point[d..]).zip(ubounds) {
                *v = scale(b, *q);
            }
            Ok(())
        })?;
    Ok((set.states, u, set.indices, set.raw_count))
}

/// The QMC pairs of a request on `compute`: [`sample`], then [`Compute::forced_flow_map`],
/// each timed into `timings`.
pub fn pairs(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    sampler: &Sampler,
    request: SampleRequest,
    start: u64,
    timings: &mut Timings,
) -> Result<InputPairs> {
    let (x, u, indices, raw_count) = timed(&mut timings.sample_s, || {
        sample_with(compute, sys, sampler, request, start)
    })?;
    let fx = timed(&mut timings.flow_s, || {
        compute.forced_flow_map(sys, integrator, &x, &u)
    })?;
    Ok(InputPairs {
        d: sys.dim(),
        p: sys.input_dim(),
        x,
        u,
        fx,
        indices,
        raw_count,
    })
}

/// Pairs with inputs as QR rows `[z(x) | u]`, `z(F(x, u))`, lifted a leaf at a time.
struct InputRows<'a> {
    obs: &'a dyn Observables,
    pairs: &'a InputPairs,
    class: ModelClass,
}

impl RowSource for InputRows<'_> {
    fn len(&self) -> usize {
        self.pairs.len()
    }
    fn fill(&self, start: usize, z: &mut [f64], zf: &mut [f64]) -> Result<()> {
        let (d, p, m) = (self.pairs.d, self.pairs.p, self.obs.dim());
        let r = self.class.regressors(m, p);
        let rows = zf.len() / m;
        let mut lifted = vec![0.0; rows * m];
        self.obs
            .lift_batch(&self.pairs.x[start * d..(start + rows) * d], &mut lifted)?;
        for (i, row) in z.chunks_exact_mut(m + r).enumerate() {
            let zi = &lifted[i * m..(i + 1) * m];
            row[..m].copy_from_slice(zi);
            let u = &self.pairs.u[(start + i) * p..(start + i + 1) * p];
            self.class.fill(zi, u, &mut row[m..]);
        }
        self.obs
            .lift_batch(&self.pairs.fx[start * d..(start + rows) * d], zf)
    }
}

/// The exact least-squares factor of the pairs lifted by `obs` (inputs appended).
pub fn factor(obs: &dyn Observables, pairs: &InputPairs) -> Result<Factor> {
    factor_of_class(obs, pairs, ModelClass::Linear)
}

/// [`factor`] for a model class: its input regressors appended ([`ModelClass::fill`]).
pub fn factor_of_class(
    obs: &dyn Observables,
    pairs: &InputPairs,
    class: ModelClass,
) -> Result<Factor> {
    if obs.state_dim() != pairs.d {
        return Err(crate::error::shape(
            "observables",
            format!("states of dimension {} (the pairs')", pairs.d),
            format!("{}", obs.state_dim()),
        ));
    }
    if pairs.is_empty() {
        return Err(Error::EmptySampleSet("no pairs with inputs".into()));
    }
    let (m, r) = (obs.dim(), class.regressors(obs.dim(), pairs.p));
    let mut red = QrReducer::with_inputs(m, r, pairs.d, default_block(m + r))?;
    red.push_source(&InputRows { obs, pairs, class })?;
    red.finish()
}

/// Rows lifted per block of the Gram route.
const GRAM_BLOCK: usize = 8192;

/// The factor the solver of `options` solves from, reduced on `compute`: the exact
/// streamed QR on the host for [`crate::kde::Solver::Qr`] (as [`factor`]); for
/// [`crate::kde::Solver::Gram`] the augmented Gram means `G = [Z | U | Z']ᵀ[Z | U | Z'] / N`
/// from `compute`'s Gram of lifted rows (on a GPU: f32 rows, f64 or double-f32 sums),
/// factored by Cholesky ([`Factor::from_gram_with_inputs`]), as the autonomous GPU route.
pub fn factor_on(
    compute: &dyn Compute,
    obs: &dyn Observables,
    pairs: &InputPairs,
    options: KdeOptions,
) -> Result<Factor> {
    if options.solver == crate::kde::Solver::Qr {
        return factor(obs, pairs);
    }
    if obs.state_dim() != pairs.d || pairs.is_empty() {
        return Err(crate::error::shape(
            "observables and pairs",
            format!("states of dimension {} and at least one pair", pairs.d),
            format!("{} states, {} pairs", obs.state_dim(), pairs.len()),
        ));
    }
    let (m, p, n) = (obs.dim(), pairs.p, pairs.len());
    let w = 2 * m + p;
    let rows = InputRows {
        obs,
        pairs,
        class: ModelClass::Linear,
    };
    let mut sum = DMatrix::<f64>::zeros(w, w);
    for start in (0..n).step_by(GRAM_BLOCK) {
        let k = GRAM_BLOCK.min(n - start);
        let (mut z, mut zf) = (vec![0.0; k * (m + p)], vec![0.0; k * m]);
        rows.fill(start, &mut z, &mut zf)?;
        let mut joined = Vec::with_capacity(k * w);
        for (zr, fr) in z.chunks_exact(m + p).zip(zf.chunks_exact(m)) {
            joined.extend_from_slice(zr);
            joined.extend_from_slice(fr);
        }
        // R of the joined rows is the augmented Gram block (its Q is not used).
        let g = compute.gram_lifted(w, &joined, &joined)?;
        sum += g.r * k as f64;
    }
    Factor::from_gram_with_inputs(&(sum / n as f64), m, p, pairs.d, n)
}

/// `[A B]` fitted to the pairs lifted by `obs` (KDE with inputs for a learned encoder,
/// EDMD with inputs for a dictionary), with the exact QR on the host.
pub fn fit(obs: &dyn Observables, pairs: &InputPairs, options: KdeOptions) -> Result<Koopman> {
    solve(&factor(obs, pairs)?, options)
}

/// `n` random input sequences of `steps` inputs each, uniform in `U` and independent per
/// step (`[sequence][step][input]`), from `seed`.
pub fn random_inputs(sys: &dyn System, n: usize, steps: usize, seed: u64) -> Result<Vec<f64>> {
    let p = check_inputs(sys)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = sys.input_bounds();
    Ok((0..n * steps * p)
        .map(|k| scale(&b[k % p], rng.random::<f64>()))
        .collect())
}

/// The input names and box of a system, as saved with a model.
pub fn input_box(sys: &dyn System) -> (Vec<String>, Vec<Interval>) {
    (
        sys.input_names().iter().map(|s| s.to_string()).collect(),
        sys.input_bounds().to_vec(),
    )
}

/// A model with inputs made stable for prediction over a horizon: `A` projected onto
/// `ρ(A) ≤ ρ_max` by the real-Schur projection ([`crate::kde::stable::schur_project`]),
/// then `B` refitted to the same rows with that `A` held (`Bᵀ = T_u⁺ (C − T_z A_sᵀ)`, `T =
/// [T_z | T_u]` the factor's regressor columns). The errors before and after are exact,
/// from the factor.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StablePair {
    #[serde(skip)]
    pub a: DMatrix<f64>,
    #[serde(skip)]
    pub b: DMatrix<f64>,
    pub rho_max: f64,
    pub rho_before: f64,
    pub rho_after: f64,
    /// Eigenvalues moved onto the circle.
    pub moved: usize,
    pub before: crate::kde::OneStep,
    pub after: crate::kde::OneStep,
}

/// [`StablePair`] of `(a, b)` solved from `factor`.
pub fn stabilize_pair(
    factor: &Factor,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    rho_max: f64,
) -> Result<StablePair> {
    let (m, p) = (factor.dim(), factor.inputs());
    if a.shape() != (m, m) || b.shape() != (m, p) || p == 0 {
        return Err(crate::error::shape(
            "A and B",
            format!("{m} x {m} and {m} x {p}, at least one input"),
            format!("{:?} and {:?}", a.shape(), b.shape()),
        ));
    }
    if !(rho_max.is_finite() && rho_max > 0.0) {
        return Err(Error::invalid("rho_max", rho_max, "a finite number > 0"));
    }
    let joined = |a: &DMatrix<f64>, b: &DMatrix<f64>| {
        let mut ab = DMatrix::zeros(m, m + p);
        ab.columns_mut(0, m).copy_from(a);
        ab.columns_mut(m, p).copy_from(b);
        ab
    };
    let before = factor.one_step(&joined(a, b))?;
    let rho_before = crate::kde::spectral_radius(a)?;
    let (a_s, moved) = crate::kde::stable::schur_project(a, rho_max)?;
    let t = factor.t();
    let rhs = factor.c() - t.columns(0, m) * a_s.transpose();
    let tu = t.columns(m, p).into_owned();
    let bt = tu
        .svd(true, true)
        .solve(&rhs, 0.0)
        .map_err(|e| Error::LinearAlgebra(format!("refitting B: {e}")))?;
    let b_s = bt.transpose();
    ensure_finite(b_s.as_slice(), || "the refitted B".into())?;
    let after = factor.one_step(&joined(&a_s, &b_s))?;
    Ok(StablePair {
        rho_after: crate::kde::spectral_radius(&a_s)?,
        a: a_s,
        b: b_s,
        rho_max,
        rho_before,
        moved,
        before,
        after,
    })
}

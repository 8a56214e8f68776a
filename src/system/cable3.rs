//! The three-cable suspended point mass of paper §V-B.

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::{check_damping, check_dt, check_u_max, Interval, Mode, System, Wgsl, GRAVITY};
use crate::error::Result;

/// Cable stiffness `k`, N/m.
pub const STIFFNESS: f64 = 2000.0;
/// Unstretched cable length `L0`, m.
pub const REST_LENGTH: f64 = 1.0;
/// Radius of the pivot circle in the plane `z = 0`, m.
pub const PIVOT_RADIUS: f64 = 0.5;
/// Pivot angles of cables A, B, C, degrees.
pub const PIVOT_ANGLES_DEG: [f64; 3] = [90.0, 210.0, 330.0];
/// Speed bound of the box: `sqrt(2 g |z_min|)`, rounded outward.
const SPEED_MAX: f64 = 4.27;

/// Adjustable three-cable parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cable3Params {
    /// Viscous damping `b` (the paper gives none; we use 0.3).
    pub damping: f64,
    /// Time step of the discrete map (paper: 0.02).
    pub dt: f64,
    /// Winch bound: each cable's rest length is `L0 + u_i`, `u_i in [-u_max, u_max]` m.
    #[serde(default = "default_u_max")]
    pub u_max: f64,
}

fn default_u_max() -> f64 {
    0.05
}

impl Default for Cable3Params {
    fn default() -> Self {
        Self {
            damping: 0.3,
            dt: 0.02,
            u_max: default_u_max(),
        }
    }
}

/// Point mass `m = 1` on three Hooke cables that only pull (`k dL_i` when `dL_i >= 0`,
/// slack otherwise), gravity `-g e_z`, damping `-b v`.
///
/// `H = |v|^2/2 + g z + Σ_i (k/2) max(dL_i, 0)^2`, `H_max = 0` (rest at the origin, all
/// cables slack). Switching functions `s_i = dL_i = |P - P_i| - L0`.
///
/// Inputs: three winches, cable `i`'s rest length `L0 + u_i` (so `s_i = |P - P_i| - L0 -
/// u_i`: the switching surfaces move with the input, and the integrator locates them as
/// before).
#[derive(Debug, Clone)]
pub struct Cable3 {
    params: Cable3Params,
    pivots: [[f64; 2]; 3],
    bounds: [Interval; 6],
    input_bounds: [Interval; 3],
}

impl Cable3 {
    pub fn new(params: Cable3Params) -> Result<Self> {
        check_dt(params.dt)?;
        check_damping(params.damping)?;
        check_u_max(params.u_max)?;
        let pivots = PIVOT_ANGLES_DEG.map(|a: f64| {
            let r = a.to_radians();
            [PIVOT_RADIUS * r.cos(), PIVOT_RADIUS * r.sin()]
        });
        let v = Interval::new(-SPEED_MAX, SPEED_MAX);
        Ok(Self {
            params,
            pivots,
            bounds: [
                Interval::new(-0.595, 0.595),
                Interval::new(-0.528, 0.671),
                Interval::new(-0.93, 0.0),
                v,
                v,
                v,
            ],
            input_bounds: [Interval::new(-params.u_max, params.u_max); 3],
        })
    }

    /// Pivot positions `(x, y)` in the plane `z = 0`.
    pub fn pivots(&self) -> &[[f64; 2]; 3] {
        &self.pivots
    }

    /// Offset from pivot `i` to the mass and its length.
    #[inline]
    fn offset(&self, x: &[f64], i: usize) -> ([f64; 3], f64) {
        let d = [x[0] - self.pivots[i][0], x[1] - self.pivots[i][1], x[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        (d, len)
    }
}

impl System for Cable3 {
    fn shared(&self) -> Option<std::sync::Arc<dyn System>> {
        Some(std::sync::Arc::new(self.clone()))
    }
    fn name(&self) -> &'static str {
        "cable3"
    }
    /// At rest below the centre of the pivots (by symmetry `x = y = 0`), where the three
    /// taut cables carry the weight: the root of `dH/dz = g + 3 k (L − L0) z / L`, `L =
    /// √(r² + z²)`, found by bisection to the f64 resolution (z ≈ −0.8682 m).
    fn equilibrium(&self) -> Option<Vec<f64>> {
        let slope = |z: f64| {
            let l = (PIVOT_RADIUS * PIVOT_RADIUS + z * z).sqrt();
            GRAVITY + 3.0 * STIFFNESS * (l - REST_LENGTH).max(0.0) * z / l
        };
        // slope(0) = g > 0; at the box's floor the cables pull up far more than g.
        let (mut lo, mut hi) = (self.bounds[2].lo, 0.0);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            if slope(mid) < 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(vec![0.0, 0.0, 0.5 * (lo + hi), 0.0, 0.0, 0.0])
    }
    fn state_names(&self) -> &'static [&'static str] {
        &["x", "y", "z", "vx", "vy", "vz"]
    }
    fn dt(&self) -> f64 {
        self.params.dt
    }
    fn default_substeps(&self) -> usize {
        // Max one-step error ~1e-9 against a 2000-substep reference (docs/numerics.md, integrator).
        100
    }
    fn h_max(&self) -> f64 {
        0.0
    }
    fn bounds(&self) -> &[Interval] {
        &self.bounds
    }
    fn energy(&self, x: &[f64]) -> f64 {
        let kinetic = 0.5 * (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]);
        let elastic: f64 = (0..3)
            .map(|i| {
                let stretch = (self.offset(x, i).1 - REST_LENGTH).max(0.0);
                0.5 * STIFFNESS * stretch * stretch
            })
            .sum();
        kinetic + GRAVITY * x[2] + elastic
    }
    fn n_switches(&self) -> usize {
        3
    }
    fn switch_values(&self, x: &[f64], out: &mut [f64]) {
        self.switch_values_at(x, [REST_LENGTH; 3], out)
    }
    #[inline]
    fn rhs(&self, x: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs_at(x, [REST_LENGTH; 3], mode, dx)
    }
    fn input_names(&self) -> &'static [&'static str] {
        &["winch_a", "winch_b", "winch_c"]
    }
    fn input_bounds(&self) -> &[Interval] {
        &self.input_bounds
    }
    fn switch_values_forced(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        self.switch_values_at(x, rest_lengths(u), out)
    }
    #[inline]
    fn rhs_forced(&self, x: &[f64], u: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs_at(x, rest_lengths(u), mode, dx)
    }
    fn params(&self) -> serde_json::Value {
        json!({ "g": GRAVITY, "m": 1.0, "k": STIFFNESS, "L0": REST_LENGTH,
                "pivot_radius": PIVOT_RADIUS, "pivot_angles_deg": PIVOT_ANGLES_DEG,
                "b": self.params.damping, "dt": self.params.dt, "h_max": 0.0,
                "u_max": self.params.u_max })
    }
    fn wgsl(&self) -> Option<Wgsl> {
        let mut params = vec![GRAVITY, STIFFNESS, REST_LENGTH, self.params.damping];
        params.extend(self.pivots.iter().flatten().copied());
        Some(Wgsl {
            source: include_str!("../../shaders/cable3.wgsl").into(),
            params,
            // f32 sqrt is good to ~3 ulp: the stretch is off by ~4e-7 and the elastic term
            // k s ds by ~1e-3 at the box's largest stretch; 10x margin.
            energy_band: 0.01,
        })
    }
}

/// The cables' rest lengths `L0 + u_i` (`L0 + 0 = L0` exactly: the unforced flow).
#[inline]
fn rest_lengths(u: &[f64]) -> [f64; 3] {
    [REST_LENGTH + u[0], REST_LENGTH + u[1], REST_LENGTH + u[2]]
}

impl Cable3 {
    fn switch_values_at(&self, x: &[f64], rest: [f64; 3], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.offset(x, i).1 - rest[i];
        }
    }

    #[inline]
    fn rhs_at(&self, x: &[f64], rest: [f64; 3], mode: Mode, dx: &mut [f64]) {
        let b = self.params.damping;
        let mut acc = [-b * x[3], -b * x[4], -GRAVITY - b * x[5]];
        for i in 0..3 {
            if mode & (1 << i) != 0 {
                let (d, len) = self.offset(x, i);
                // Tension k dL along the unit vector towards the pivot.
                let f = -STIFFNESS * (len - rest[i]) / len;
                acc[0] += f * d[0];
                acc[1] += f * d[1];
                acc[2] += f * d[2];
            }
        }
        dx[..3].copy_from_slice(&x[3..6]);
        dx[3..6].copy_from_slice(&acc);
    }
}

//! The damped pendulum of paper Eq. (16), `m = L = 1`.

use serde::{Deserialize, Serialize};
use serde_json::json;

use super::{check_damping, check_dt, check_u_max, Interval, Mode, System, Wgsl, GRAVITY};
use crate::error::Result;

/// Largest angle of the sampling region: `H_max = H(3.1, 0)` (paper §III).
pub const THETA_MAX: f64 = 3.1;

/// Adjustable pendulum parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PendulumParams {
    /// Viscous damping `b` (paper: 0.3; 0 gives the conservative pendulum of Fig. 1).
    pub damping: f64,
    /// Time step of the discrete map (paper: 0.1).
    pub dt: f64,
    /// Torque bound: `u in [-u_max, u_max]` (default 10, above the `g sin θ` of any angle).
    #[serde(default = "default_u_max")]
    pub u_max: f64,
}

fn default_u_max() -> f64 {
    10.0
}

impl Default for PendulumParams {
    fn default() -> Self {
        Self {
            damping: 0.3,
            dt: 0.1,
            u_max: default_u_max(),
        }
    }
}

/// `θ'' = -g sin θ - b θ' + u` (torque `u`, zero for the autonomous system), `H = θ'^2/2 + g (1 - cos θ)`, `H_max = g (1 - cos 3.1)`,
/// box `θ in [-3.1, 3.1]`, `θ' in [-sqrt(2 H_max), sqrt(2 H_max)]`.
#[derive(Debug, Clone)]
pub struct Pendulum {
    params: PendulumParams,
    h_max: f64,
    bounds: [Interval; 2],
    input_bounds: [Interval; 1],
}

impl Pendulum {
    pub fn new(params: PendulumParams) -> Result<Self> {
        check_dt(params.dt)?;
        check_damping(params.damping)?;
        check_u_max(params.u_max)?;
        let h_max = GRAVITY * (1.0 - THETA_MAX.cos());
        let w = (2.0 * h_max).sqrt();
        Ok(Self {
            params,
            h_max,
            bounds: [Interval::new(-THETA_MAX, THETA_MAX), Interval::new(-w, w)],
            input_bounds: [Interval::new(-params.u_max, params.u_max)],
        })
    }
}

impl System for Pendulum {
    fn shared(&self) -> Option<std::sync::Arc<dyn System>> {
        Some(std::sync::Arc::new(self.clone()))
    }
    fn name(&self) -> &'static str {
        "pendulum"
    }
    /// Hanging at rest.
    fn equilibrium(&self) -> Option<Vec<f64>> {
        Some(vec![0.0, 0.0])
    }
    fn state_names(&self) -> &'static [&'static str] {
        &["theta", "theta_dot"]
    }
    fn dt(&self) -> f64 {
        self.params.dt
    }
    fn default_substeps(&self) -> usize {
        // Max one-step error ~1e-9 against a 2000-substep reference (docs/numerics.md, integrator).
        20
    }
    fn h_max(&self) -> f64 {
        self.h_max
    }
    fn bounds(&self) -> &[Interval] {
        &self.bounds
    }
    fn energy(&self, x: &[f64]) -> f64 {
        0.5 * x[1] * x[1] + GRAVITY * (1.0 - x[0].cos())
    }
    #[inline]
    fn rhs(&self, x: &[f64], _mode: Mode, dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = -GRAVITY * x[0].sin() - self.params.damping * x[1];
    }
    fn input_names(&self) -> &'static [&'static str] {
        &["torque"]
    }
    fn input_bounds(&self) -> &[Interval] {
        &self.input_bounds
    }
    #[inline]
    fn rhs_forced(&self, x: &[f64], u: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs(x, mode, dx);
        dx[1] += u[0];
    }
    fn params(&self) -> serde_json::Value {
        json!({ "g": GRAVITY, "m": 1.0, "L": 1.0, "b": self.params.damping, "dt": self.params.dt,
                "h_max": self.h_max, "theta_max": THETA_MAX, "u_max": self.params.u_max })
    }
    fn wgsl(&self) -> Option<Wgsl> {
        Some(Wgsl {
            source: include_str!("../../shaders/pendulum.wgsl").into(),
            params: vec![GRAVITY, self.params.damping],
            // WGSL guarantees cos only to an absolute 2^-11 on [-pi, pi]: the f32 energy
            // g (1 - cos theta) can be off by g 2^-11 = 0.005, plus f32 rounding.
            energy_band: 0.02,
        })
    }
}

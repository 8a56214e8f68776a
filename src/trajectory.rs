//! Sets of state trajectories.

use crate::error::{Error, Result};

/// `n_traj` trajectories of `n_states` states of dimension `dim`, stored
/// `[trajectory][step][coordinate]` in one buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectories {
    n_traj: usize,
    n_states: usize,
    dim: usize,
    data: Vec<f64>,
}

impl Trajectories {
    /// Wraps a buffer of `n_traj * n_states * dim` values.
    pub fn from_vec(n_traj: usize, n_states: usize, dim: usize, data: Vec<f64>) -> Result<Self> {
        if data.len() != n_traj * n_states * dim {
            return Err(Error::Dimension(format!(
                "trajectory buffer has {} values, expected {n_traj} x {n_states} x {dim}",
                data.len()
            )));
        }
        Ok(Self {
            n_traj,
            n_states,
            dim,
            data,
        })
    }

    /// Number of trajectories.
    pub fn n_traj(&self) -> usize {
        self.n_traj
    }
    /// States per trajectory (steps + 1).
    pub fn n_states(&self) -> usize {
        self.n_states
    }
    /// State dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }
    /// All values, `[trajectory][step][coordinate]`.
    pub fn as_slice(&self) -> &[f64] {
        &self.data
    }
    /// Trajectory `k` as `n_states * dim` values.
    pub fn trajectory(&self, k: usize) -> &[f64] {
        let len = self.n_states * self.dim;
        &self.data[k * len..(k + 1) * len]
    }
    /// State `t` of trajectory `k`.
    pub fn state(&self, k: usize, t: usize) -> &[f64] {
        let start = (k * self.n_states + t) * self.dim;
        &self.data[start..start + self.dim]
    }
    /// The initial states, `n_traj * dim` values.
    pub fn initial_states(&self) -> Vec<f64> {
        (0..self.n_traj)
            .flat_map(|k| self.state(k, 0).iter().copied())
            .collect()
    }
    /// Consecutive pairs `(x_t, x_{t+1})` of every trajectory, as two row-major buffers.
    pub fn pairs(&self) -> (Vec<f64>, Vec<f64>) {
        let per = self.n_states.saturating_sub(1) * self.dim;
        let (mut x, mut fx) = (
            Vec::with_capacity(self.n_traj * per),
            Vec::with_capacity(self.n_traj * per),
        );
        for k in 0..self.n_traj {
            let tr = self.trajectory(k);
            x.extend_from_slice(&tr[..per]);
            fx.extend_from_slice(&tr[self.dim..]);
        }
        (x, fx)
    }
}

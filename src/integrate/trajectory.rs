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
            return Err(crate::error::shape(
                "trajectory buffer",
                format!("{n_traj} x {n_states} x {dim} values"),
                format!("{}", data.len()),
            ));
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

    /// The values, `[trajectory][step][coordinate]`, without a copy.
    pub fn into_vec(self) -> Vec<f64> {
        self.data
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
    /// The first `n_states` states of every trajectory (all of them if there are fewer).
    pub fn head(&self, n_states: usize) -> Trajectories {
        let keep = n_states.min(self.n_states);
        let data = (0..self.n_traj)
            .flat_map(|k| self.trajectory(k)[..keep * self.dim].iter().copied())
            .collect();
        Trajectories {
            n_traj: self.n_traj,
            n_states: keep,
            dim: self.dim,
            data,
        }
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

/// Trajectories computed in pieces: the true flow ([`crate::backend::FlowStepper`]) or a
/// model's rollout ([`crate::fit::eval::ModelStepper`]). [`for_each_piece`] drives it so
/// that memory stays bounded whatever the number of trajectories or steps.
pub trait Stepper {
    /// What a block of trajectories carries from one piece to the next.
    type Carry;
    /// State dimension `d`.
    fn state_dim(&self) -> usize;
    /// Bytes of carry per trajectory (for sizing blocks).
    fn carry_bytes(&self) -> usize {
        self.state_dim() * 8
    }
    /// Starts the trajectories `first..` from their row-major initial states `x0`.
    fn start(&self, first: usize, x0: &[f64]) -> Result<Self::Carry>;
    /// Advances every trajectory of the block by `k` steps and returns the states of those
    /// steps, trajectory-major (`n × k × d`).
    fn advance(&self, carry: &mut Self::Carry, k: usize) -> Result<Vec<f64>>;
}

/// Bytes of states one piece of [`for_each_piece`] holds at most (plus the carry).
pub const PIECE_BYTES: usize = 64 << 20;

/// Most trajectories one piece advances together.
const PIECE_TRAJ: usize = 1 << 16;

/// A piece of trajectories: `n` trajectories from `traj0`, the states of steps
/// `step0 .. step0 + len`, trajectory-major (`n × len × d`). Pieces arrive in row order of
/// a `traj,step` table: by trajectory, then by step.
#[derive(Debug)]
pub struct Piece<'a> {
    pub traj0: usize,
    pub step0: usize,
    pub n: usize,
    pub len: usize,
    pub states: &'a [f64],
}

/// Runs `steps` steps from each state of `x0` (row-major) in pieces of at most
/// `piece_bytes` of states, handing each to `sink` in `traj,step` order: blocks of whole
/// trajectories when one fits, else one trajectory at a time in runs of steps.
pub fn for_each_piece<S: Stepper>(
    stepper: &S,
    x0: &[f64],
    steps: usize,
    piece_bytes: usize,
    mut sink: impl FnMut(Piece<'_>) -> Result<()>,
) -> Result<()> {
    let d = stepper.state_dim();
    if d == 0 || x0.is_empty() || !x0.len().is_multiple_of(d) {
        return Err(crate::error::shape(
            "initial states",
            format!("whole states of dimension {d}"),
            format!("{} values", x0.len()),
        ));
    }
    let per_traj = (steps.saturating_add(1))
        .saturating_mul(d * 8)
        .saturating_add(stepper.carry_bytes());
    if per_traj <= piece_bytes {
        let block = (piece_bytes / per_traj).clamp(1, PIECE_TRAJ);
        for (b, xb) in x0.chunks(block * d).enumerate() {
            let nb = xb.len() / d;
            let mut carry = stepper.start(b * block, xb)?;
            let states = if steps == 0 {
                xb.to_vec()
            } else {
                let later = stepper.advance(&mut carry, steps)?;
                let mut states = Vec::with_capacity(nb * (steps + 1) * d);
                for (x, rest) in xb.chunks_exact(d).zip(later.chunks_exact(steps * d)) {
                    states.extend_from_slice(x);
                    states.extend_from_slice(rest);
                }
                states
            };
            sink(Piece {
                traj0: b * block,
                step0: 0,
                n: nb,
                len: steps + 1,
                states: &states,
            })?;
        }
        return Ok(());
    }
    let run = (piece_bytes / (d * 8)).max(1);
    for (k, x) in x0.chunks_exact(d).enumerate() {
        let mut carry = stepper.start(k, x)?;
        sink(Piece {
            traj0: k,
            step0: 0,
            n: 1,
            len: 1,
            states: x,
        })?;
        let mut t = 0;
        while t < steps {
            let len = run.min(steps - t);
            let states = stepper.advance(&mut carry, len)?;
            sink(Piece {
                traj0: k,
                step0: t + 1,
                n: 1,
                len,
                states: &states,
            })?;
            t += len;
        }
    }
    Ok(())
}

/// Where a rollout diverged: the (trajectory, step) of the first value of `states` that is
/// not finite, for trajectories of `len` states of dimension `d` stored one after another.
pub fn first_non_finite(states: &[f64], d: usize, len: usize) -> Option<(usize, usize)> {
    let i = states.iter().position(|v| !v.is_finite())?;
    Some((i / d / len, i / d % len))
}

/// An empty buffer with room for `n` trajectories of `states` states of dimension `d`, or
/// a clear error when it cannot be had (an overflowing size, or more memory than the
/// system grants), never an abort.
pub fn reserve(n: usize, states: usize, d: usize) -> Result<Vec<f64>> {
    let total = n
        .checked_mul(states)
        .and_then(|v| v.checked_mul(d))
        .ok_or_else(|| Error::Memory {
            what: format!("{n} trajectories of {states} states"),
            size: "more values than an address space holds".into(),
            hint: "",
        })?;
    crate::util::memory::check_fits(
        || format!("{n} trajectories x {states} states x {d} values"),
        total as f64 * 8.0,
        " (bkde simulate and predict stream long outputs to a file)",
    )?;
    let mut data = Vec::new();
    data.try_reserve_exact(total).map_err(|_| Error::Memory {
        what: format!("{n} trajectories x {states} states x {d} values"),
        size: format!("{:.1} GB", total as f64 * 8e-9),
        hint: " (bkde simulate and predict stream long outputs to a file)",
    })?;
    Ok(data)
}

/// All `steps` steps from each state of `x0`, in memory.
pub fn collect<S: Stepper>(stepper: &S, x0: &[f64], steps: usize) -> Result<Trajectories> {
    let d = stepper.state_dim();
    let n = x0.len() / d.max(1);
    let mut data = reserve(n, steps.saturating_add(1), d)?;
    for_each_piece(stepper, x0, steps, usize::MAX, |p| {
        data.extend_from_slice(p.states);
        Ok(())
    })?;
    Trajectories::from_vec(n, steps + 1, d, data)
}

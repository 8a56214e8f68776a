//! CSV outputs: states and trajectories, written atomically.

use std::io::Write;

use rayon::prelude::*;
use std::path::Path;

use super::AtomicFile;
use crate::error::{ensure_finite, Error, Result};
use crate::integrate::trajectory::{for_each_piece, Stepper, Trajectories, PIECE_BYTES};

/// Writes row-major states under a header of state names, atomically.
pub fn write_states_csv(path: &Path, names: &[&str], states: &[f64]) -> Result<()> {
    ensure_finite(states, || "states to write".into())?;
    let mut file = AtomicFile::create(path)?;
    let res = (|| -> std::io::Result<()> {
        let w = file.writer();
        writeln!(w, "{}", names.join(","))?;
        for x in states.chunks_exact(names.len()) {
            write_row(w, x)?;
        }
        Ok(())
    })();
    res.map_err(|e| Error::io(path, e))?;
    file.commit()
}

/// Writes trajectories as `traj,step,<names>` rows, atomically.
pub fn write_trajectories_csv(path: &Path, names: &[&str], traj: &Trajectories) -> Result<()> {
    let mut file = AtomicFile::create(path)?;
    let res = (|| -> std::io::Result<()> {
        let w = file.writer();
        writeln!(w, "traj,step,{}", names.join(","))?;
        for k in 0..traj.n_traj() {
            for t in 0..traj.n_states() {
                write!(w, "{k},{t},")?;
                write_row(w, traj.state(k, t))?;
            }
        }
        Ok(())
    })();
    res.map_err(|e| Error::io(path, e))?;
    file.commit()
}

/// Rows formatted per parallel task of [`stream_trajectories_csv`].
const CSV_BLOCK_ROWS: usize = 8192;

/// A lower bound of the size of a `traj,step,<d values>` CSV of `rows` rows: every row
/// has at least one digit for each index, `0.0` for each value, and separators.
pub fn trajectories_csv_min_bytes(rows: u64, d: usize) -> u64 {
    rows.saturating_mul(4 + 4 * d as u64)
}

/// Streams `steps` steps from each state of `x0` to `path` as `traj,step,<names>` rows,
/// computed piece by piece ([`for_each_piece`]), so memory stays bounded whatever the
/// horizon. A non-finite state stops the write with an error naming its trajectory and
/// step; nothing is left under `path` then. Returns the number of rows.
pub fn stream_trajectories_csv<S: Stepper>(
    path: &Path,
    names: &[&str],
    stepper: &S,
    x0: &[f64],
    steps: usize,
    progress: &dyn Fn(u64),
) -> Result<u64> {
    let d = names.len();
    let n = (x0.len() / d.max(1)) as u64;
    let rows = n.saturating_mul(steps as u64 + 1);
    super::output::check_fits(
        path,
        &format!("{n} trajectories x {} states", steps as u64 + 1),
        trajectories_csv_min_bytes(rows, d),
    )?;
    let mut file = AtomicFile::create(path)?;
    writeln!(file.writer(), "traj,step,{}", names.join(",")).map_err(|e| Error::io(path, e))?;
    let mut rows = 0u64;
    for_each_piece(stepper, x0, steps, PIECE_BYTES, |piece| {
        if let Some((j, t)) =
            crate::integrate::trajectory::first_non_finite(piece.states, d, piece.len)
        {
            return Err(Error::NonFinite {
                context: format!(
                    "trajectory {} at step {} (the rollout diverged; nothing written)",
                    piece.traj0 + j,
                    piece.step0 + t
                ),
            });
        }
        // Rows are formatted in parallel, in blocks of rows, and written in order.
        let text: Vec<Vec<u8>> = piece
            .states
            .par_chunks(CSV_BLOCK_ROWS * d)
            .enumerate()
            .map(|(b, block)| {
                let mut buf = Vec::with_capacity(block.len() * 24);
                for (r, x) in block.chunks_exact(d).enumerate() {
                    let row = b * CSV_BLOCK_ROWS + r;
                    let (j, t) = (row / piece.len, row % piece.len);
                    // Writing into a Vec<u8> cannot fail.
                    let _ = write!(buf, "{},{},", piece.traj0 + j, piece.step0 + t)
                        .and_then(|()| write_row(&mut buf, x));
                }
                buf
            })
            .collect();
        let w = file.writer();
        for buf in &text {
            w.write_all(buf).map_err(|e| Error::io(path, e))?;
        }
        rows += (piece.n * piece.len) as u64;
        progress(rows);
        Ok(())
    })?;
    file.commit()?;
    Ok(rows)
}

/// One CSV row of shortest round-trip f64 representations.
fn write_row(w: &mut impl Write, x: &[f64]) -> std::io::Result<()> {
    for (i, v) in x.iter().enumerate() {
        if i > 0 {
            w.write_all(b",")?;
        }
        write!(w, "{v:?}")?;
    }
    w.write_all(b"\n")
}

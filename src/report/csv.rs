//! CSV outputs: states and trajectories, written atomically.

use std::io::Write;
use std::path::Path;

use super::AtomicFile;
use crate::error::{ensure_finite, Error, Result};
use crate::trajectory::Trajectories;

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

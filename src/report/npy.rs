//! Minimal NumPy `.npy` (format 1.0) writer for 2-D little-endian f64 arrays (the reader
//! is [`crate::data::npy`]'s).

use std::path::Path;

use super::write_atomic;
use crate::data::npy::MAGIC;
use crate::error::Result;

/// Writes a `rows x cols` C-order f64 array.
pub fn write_npy(path: &Path, rows: usize, cols: usize, row_major: &[f64]) -> Result<()> {
    if row_major.len() != rows * cols {
        return Err(crate::error::shape(
            "npy array",
            format!("{} values ({rows} x {cols})", rows * cols),
            format!("{}", row_major.len()),
        ));
    }
    let mut header =
        format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // Pad so that magic + version + length + header is a multiple of 64, ending in '\n'.
    let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(MAGIC.len() + 4 + header.len() + row_major.len() * 8);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&[1, 0]);
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in row_major {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    write_atomic(path, &bytes)
}

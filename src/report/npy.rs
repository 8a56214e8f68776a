//! Minimal NumPy `.npy` (format 1.0) reader and writer for 2-D little-endian f64 arrays.

use std::path::Path;

use super::write_atomic;
use crate::error::{Error, Result};

const MAGIC: &[u8] = b"\x93NUMPY";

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

/// Reads a 2-D C-order little-endian f64 array written by [`write_npy`] (or NumPy).
pub fn read_npy(path: &Path) -> Result<(usize, usize, Vec<f64>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |what: &'static str| Error::invalid("npy file", path.display(), what);
    if bytes.len() < 10 || &bytes[..6] != MAGIC || bytes[6] != 1 {
        return Err(bad("a version 1.0 .npy file"));
    }
    let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(
        bytes
            .get(10..10 + hlen)
            .ok_or_else(|| bad("a complete header"))?,
    )
    .map_err(|_| bad("an ASCII header"))?;
    if !header.contains("'<f8'") || !header.contains("'fortran_order': False") {
        return Err(bad("a C-order little-endian f64 array"));
    }
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("a shape"))?;
    let dims: Vec<usize> = shape
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| bad("an integer shape"))?;
    let (rows, cols) = match dims[..] {
        [r, c] => (r, c),
        [r] => (r, 1),
        _ => return Err(bad("a 1-D or 2-D array")),
    };
    let data = &bytes[10 + hlen..];
    if data.len() != rows * cols * 8 {
        return Err(bad("data matching its shape"));
    }
    let values = data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect();
    Ok((rows, cols, values))
}

//! Reading NumPy `.npy` files (format 1.0, C-order little-endian f64) of any rank: the
//! run directories' matrices and a user's training data.

use std::path::Path;

use crate::error::{Error, Result};

pub(crate) const MAGIC: &[u8] = b"\x93NUMPY";

/// An array read from a `.npy` file: its shape and its values in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub values: Vec<f64>,
}

/// Reads a C-order little-endian f64 array of any rank (what NumPy's `np.save` writes for
/// a float64 array).
pub fn read_npy_array(path: &Path) -> Result<NpyArray> {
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
        return Err(bad("a C-order little-endian f64 array (np.float64)"));
    }
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("a shape"))?;
    let shape: Vec<usize> = shape
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| bad("an integer shape"))?;
    let count = shape
        .iter()
        .try_fold(1usize, |n, &k| n.checked_mul(k))
        .ok_or_else(|| bad("a shape whose size fits in memory"))?;
    let data = &bytes[10 + hlen..];
    if Some(data.len()) != count.checked_mul(8) {
        return Err(bad("data matching its shape"));
    }
    let values = data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect();
    Ok(NpyArray { shape, values })
}

/// Reads a 1-D or 2-D array as `(rows, cols, values)` (a 1-D array is one column).
pub fn read_npy(path: &Path) -> Result<(usize, usize, Vec<f64>)> {
    let a = read_npy_array(path)?;
    let (rows, cols) = match a.shape[..] {
        [r, c] => (r, c),
        [r] => (r, 1),
        _ => {
            return Err(Error::invalid(
                "npy file",
                path.display(),
                "a 1-D or 2-D array",
            ))
        }
    };
    Ok((rows, cols, a.values))
}

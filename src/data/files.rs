//! Training data and validation trajectories read from a user's files instead of sampled
//! and integrated: measured pairs, a simulator's output, or `bkde simulate`'s CSV.
//!
//! Two layouts, each as a `.npy` (C-order float64, what `np.save` writes) or a CSV whose
//! header names the columns:
//!
//! - **pairs** `(x_n, y_n = F(x_n))`, with inputs `(x_n, u_n, y_n = F(x_n, u_n))`: a 2-D
//!   `.npy` with the columns `[x | u | y]`, or a CSV with the header
//!   `<states>,<inputs>,<states>_next` (`theta,theta_dot,theta_next,theta_dot_next`);
//! - **trajectories**, every consecutive pair of states a training pair: a 3-D `.npy` of
//!   shape `n x T x d`, or a CSV `traj,step,<states>` (what `bkde simulate` writes), each
//!   trajectory's steps `0..T-1` in order, every trajectory of the same length `T >= 2`.
//!
//! Every value must be finite; a bad file is an error naming the file, the line (or row)
//! and the column.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::npy::read_npy_array;
use super::Pairs;
use crate::error::{Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::system::Interval;
use crate::util::progress::Progress;
use crate::util::timings::Timings;

/// A file of training data (`data = { pairs = "..." }` or `{ trajectories = "..." }` in a
/// run configuration).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum DataFile {
    /// Pairs `[x | u | y]`.
    Pairs(PathBuf),
    /// Trajectories `n x T x d`.
    Trajectories(PathBuf),
    /// Pairs handed over in memory (the Python package's `fit(X, Y[, U])`), recorded by
    /// their count; a configuration cannot name them.
    #[serde(skip_deserializing)]
    Arrays(ArrayData),
}

/// Training pairs in memory, checked once when made ([`ArrayData::new`]). Shared, so a
/// configuration that holds them clones cheaply; equal only to itself.
#[derive(Debug, Clone)]
pub struct ArrayData(std::sync::Arc<FileData>);

impl ArrayData {
    /// Pairs `(x_n, u_n, y_n)` of a system with `d` states and `p` inputs (`u` empty when
    /// `p = 0`), row-major: whole rows, the same count of each, finite, at least `d + p + 1`.
    pub fn new(d: usize, p: usize, x: Vec<f64>, u: Vec<f64>, y: Vec<f64>) -> Result<Self> {
        let n = if d == 0 { 0 } else { x.len() / d };
        for (what, values, per) in [("states", &x, d), ("inputs", &u, p), ("next states", &y, d)] {
            if values.len() != n * per || (per > 0 && values.len() % per != 0) {
                return Err(crate::error::shape(
                    what,
                    format!("{n} rows of {per}"),
                    format!("{} values", values.len()),
                ));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite {
                    context: format!(
                        "{what}: {} at row {}, column {}",
                        values[i],
                        i / per,
                        i % per
                    ),
                });
            }
        }
        if n < d + p + 1 {
            return Err(Error::EmptySampleSet(format!(
                "{n} pairs, fewer than the {} that a model of {d} state variables{} needs at the very least",
                d + p + 1,
                if p > 0 { format!(" and {p} inputs") } else { String::new() }
            )));
        }
        Ok(Self(std::sync::Arc::new(FileData {
            pairs: Pairs { dim: d, x, fx: y },
            inputs: u,
            source: DataSource {
                kind: "arrays",
                path: None,
                pairs: n,
                trajectories: None,
                warning: None,
            },
        })))
    }

    /// The pairs.
    pub fn data(&self) -> &FileData {
        &self.0
    }
}

impl PartialEq for ArrayData {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl Eq for ArrayData {}

impl Serialize for ArrayData {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{} pairs in memory", self.0.source.pairs))
    }
}

/// How far outside the box a state may lie, in box widths beyond its edge, before the data
/// are said to lie far outside it (trajectories that leave the box a little are common).
pub const FAR_OUTSIDE_WIDTHS: f64 = 1.0;

/// A warning when states of `pairs` (either side) lie more than [`FAR_OUTSIDE_WIDTHS`] box
/// widths beyond the box: the dictionary is built for the box (its centres, its scaling),
/// and a few such pairs can dominate the least squares (one pair at 1e300 among 500 leaves
/// a fit of rank 1).
fn far_outside(pairs: &Pairs, states: &[&str], bounds: &[Interval]) -> Option<String> {
    let d = pairs.dim;
    if bounds.len() != d || d == 0 {
        return None;
    }
    let beyond = |j: usize, v: f64| {
        let b = bounds[j];
        (b.lo - v).max(v - b.hi) / b.width()
    };
    let (mut count, mut worst) = (0usize, (0.0f64, 0usize, 0usize));
    for (k, (x, y)) in pairs
        .x
        .chunks_exact(d)
        .zip(pairs.fx.chunks_exact(d))
        .enumerate()
    {
        let mut far = false;
        for (j, &v) in x.iter().chain(y).enumerate() {
            let e = beyond(j % d, v);
            if e > FAR_OUTSIDE_WIDTHS {
                far = true;
                if e > worst.0 {
                    worst = (e, k, j);
                }
            }
        }
        count += usize::from(far);
    }
    (count > 0).then(|| {
        let (e, k, j) = worst;
        let side = if j < d { "" } else { "_next" };
        let v = if j < d { pairs.x[k * d + j] } else { pairs.fx[k * d + j - d] };
        format!(
            "{count} of the {} pairs {} far outside the box (more than {FAR_OUTSIDE_WIDTHS} box width beyond it; farthest: {}{side} = {v:.4e} in pair {k}, {e:.1e} widths out): the dictionary is built for the box, and such pairs can dominate the fit",
            pairs.len(),
            if count == 1 { "lies" } else { "lie" },
            states[j % d],
        )
    })
}

/// Where a fit's training pairs came from (recorded in `metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DataSource {
    /// `qmc` (Halton samples of the region stepped through the system), `pairs` or
    /// `trajectories` (a file).
    pub kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Training pairs.
    pub pairs: usize,
    /// Trajectories they were cut from, for a trajectories file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectories: Option<usize>,
    /// What the user should know about the data (pairs far outside the box); also among
    /// the run's warnings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub warning: Option<String>,
}

impl DataSource {
    /// `pairs` QMC pairs of the system.
    pub fn qmc(pairs: usize) -> Self {
        Self {
            kind: "qmc",
            path: None,
            pairs,
            trajectories: None,
            warning: None,
        }
    }

    /// The run's warnings about the data.
    pub fn warnings(&self) -> Vec<String> {
        self.warning.iter().cloned().collect()
    }

    /// One line for a summary: `51558 samples (80000 raw)` for QMC pairs drawn from
    /// `raw_count` Halton indices, `51558 pairs from runs.csv (259 trajectories)` for a file.
    pub fn label(&self, raw_count: u64) -> String {
        let mut s = match (&self.path, self.kind) {
            (None, "qmc") => format!("{} samples ({raw_count} raw)", self.pairs),
            (None, kind) => format!("{} {kind} pairs", self.pairs),
            (Some(p), _) => format!("{} pairs from {}", self.pairs, p.display()),
        };
        if let Some(n) = self.trajectories {
            s.push_str(&format!(" ({n} trajectories)"));
        }
        s
    }
}

/// Training pairs read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct FileData {
    pub pairs: Pairs,
    /// The input of each pair, `p` values each (empty for autonomous data).
    pub inputs: Vec<f64>,
    pub source: DataSource,
}

impl DataFile {
    /// The file (none for pairs in memory).
    pub fn path(&self) -> Option<&Path> {
        match self {
            Self::Pairs(p) | Self::Trajectories(p) => Some(p),
            Self::Arrays(_) => None,
        }
    }

    /// `pairs`, `trajectories` or `arrays`.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Pairs(_) => "pairs",
            Self::Trajectories(_) => "trajectories",
            Self::Arrays(_) => "arrays",
        }
    }

    /// The training pairs of a system with these state and input names (`inputs` empty:
    /// autonomous pairs); fewer than `d + p + 1` of them are an error, as for sampled pairs.
    pub fn read(&self, states: &[&str], inputs: &[&str]) -> Result<FileData> {
        let data = self.read_unchecked(states, inputs)?;
        let (n, d, p) = (data.source.pairs, states.len(), inputs.len());
        if n < d + p + 1 {
            return Err(Error::EmptySampleSet(format!(
                "{n} pairs in {}, fewer than the {} that a model of {d} state variables{} needs at the very least",
                self.path().unwrap_or(Path::new("memory")).display(),
                d + p + 1,
                if p > 0 { format!(" and {p} inputs") } else { String::new() }
            )));
        }
        Ok(data)
    }

    /// [`DataFile::read`] as an experiment's stage: shown in `progress`, its seconds added to
    /// `timings.sample_s` (the reading stands where the sampling would).
    ///
    /// States far outside `bounds` (the system's box) are named in the source's warning.
    pub fn read_timed(
        &self,
        states: &[&str],
        inputs: &[&str],
        bounds: &[Interval],
        progress: &dyn Progress,
        timings: &mut Timings,
    ) -> Result<FileData> {
        let t = Instant::now();
        progress.begin("training data", None);
        let data = self.read(states, inputs).map(|mut data| {
            data.source.warning = far_outside(&data.pairs, states, bounds);
            data
        });
        progress.finish();
        timings.sample_s += t.elapsed().as_secs_f64();
        data
    }

    fn read_unchecked(&self, states: &[&str], inputs: &[&str]) -> Result<FileData> {
        let d = states.len();
        match self {
            Self::Arrays(a) => {
                let data = a.data();
                let p = data.inputs.len() / data.pairs.len().max(1);
                if data.pairs.dim != d || p != inputs.len() {
                    return Err(crate::error::shape(
                        "training pairs",
                        format!("{d} states and {} inputs per pair", inputs.len()),
                        format!("{} states and {p} inputs", data.pairs.dim),
                    ));
                }
                Ok(data.clone())
            }
            Self::Pairs(path) => {
                let (x, u, y) = read_pairs(path, states, inputs)?;
                let n = x.len() / d;
                Ok(FileData {
                    pairs: Pairs { dim: d, x, fx: y },
                    inputs: u,
                    source: DataSource {
                        kind: self.kind(),
                        path: Some(path.clone()),
                        pairs: n,
                        trajectories: None,
                        warning: None,
                    },
                })
            }
            Self::Trajectories(path) => {
                if !inputs.is_empty() {
                    return Err(Error::Config(format!(
                        "{}: trajectories carry no inputs; give pairs with inputs \
                         (--pairs, columns {}) instead",
                        path.display(),
                        pairs_header(states, inputs).join(",")
                    )));
                }
                let traj = read_trajectories(path, states)?;
                let (x, fx) = traj.pairs();
                let n = x.len() / d;
                Ok(FileData {
                    pairs: Pairs { dim: d, x, fx },
                    inputs: Vec::new(),
                    source: DataSource {
                        kind: self.kind(),
                        path: Some(path.clone()),
                        pairs: n,
                        trajectories: Some(traj.n_traj()),
                        warning: None,
                    },
                })
            }
        }
    }
}

/// The columns of a pairs file: states, inputs, then each state with `_next`.
pub fn pairs_header(states: &[&str], inputs: &[&str]) -> Vec<String> {
    states
        .iter()
        .chain(inputs)
        .map(|s| s.to_string())
        .chain(states.iter().map(|s| format!("{s}_next")))
        .collect()
}

fn is_npy(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
}

/// `(x, u, y)` row-major from a pairs file.
fn read_pairs(
    path: &Path,
    states: &[&str],
    inputs: &[&str],
) -> Result<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let header = pairs_header(states, inputs);
    let cols = header.len();
    let values = if is_npy(path) {
        let a = read_npy_array(path)?;
        if a.shape.len() != 2 || a.shape[1] != cols {
            return Err(Error::Config(format!(
                "{}: shape {:?}, expected (n, {cols}): the columns {}",
                path.display(),
                a.shape,
                header.join(",")
            )));
        }
        check_finite_rows(path, &a.values, &header)?;
        a.values
    } else {
        let (_, values) = read_csv(path, &header)?;
        values
    };
    if values.is_empty() {
        return Err(Error::EmptySampleSet(format!(
            "{} holds no pairs",
            path.display()
        )));
    }
    let (d, p) = (states.len(), inputs.len());
    let n = values.len() / cols;
    let (mut x, mut u, mut y) = (
        Vec::with_capacity(n * d),
        Vec::with_capacity(n * p),
        Vec::with_capacity(n * d),
    );
    for row in values.chunks_exact(cols) {
        x.extend_from_slice(&row[..d]);
        u.extend_from_slice(&row[d..d + p]);
        y.extend_from_slice(&row[d + p..]);
    }
    Ok((x, u, y))
}

/// Trajectories of the states `states` from a trajectories file.
pub fn read_trajectories(path: &Path, states: &[&str]) -> Result<Trajectories> {
    let d = states.len();
    let bad = |message: String| Error::Config(format!("{}: {message}", path.display()));
    let (n, t, values) = if is_npy(path) {
        let a = read_npy_array(path)?;
        match a.shape[..] {
            [n, t, k] if k == d => {
                check_finite_rows(path, &a.values, &states_owned(states))?;
                (n, t, a.values)
            }
            _ => {
                return Err(bad(format!(
                    "shape {:?}, expected (n, T, {d}): n trajectories of T states {}",
                    a.shape,
                    states.join(",")
                )))
            }
        }
    } else {
        let mut header = vec!["traj".to_string(), "step".to_string()];
        header.extend(states_owned(states));
        let (lines, rows) = read_csv(path, &header)?;
        let cols = header.len();
        let mut values = Vec::with_capacity(rows.len() / cols * d);
        // Trajectories are consecutive rows with the same `traj`, steps 0, 1, 2, ...
        let mut lengths: Vec<(f64, usize, u64)> = Vec::new();
        for (row, &line) in rows.chunks_exact(cols).zip(&lines) {
            let (id, step) = (row[0], row[1]);
            let new = lengths.last().is_none_or(|&(last, _, _)| last != id);
            if new {
                if lengths.iter().any(|&(seen, _, _)| seen == id) {
                    return Err(csv_error(
                        path,
                        line,
                        format!("trajectory {id} appears again after other trajectories"),
                    ));
                }
                lengths.push((id, 0, line));
            }
            let (_, len, _) = lengths.last_mut().expect("pushed above");
            if step != *len as f64 {
                return Err(csv_error(
                    path,
                    line,
                    format!("trajectory {id}: step {step}, expected {len} (steps count 0, 1, 2, ... in order)"),
                ));
            }
            *len += 1;
            values.extend_from_slice(&row[2..]);
        }
        let Some(&(first_id, t, _)) = lengths.first() else {
            return Err(Error::EmptySampleSet(format!(
                "{} holds no trajectories",
                path.display()
            )));
        };
        if let Some(&(id, len, line)) = lengths.iter().find(|&&(_, len, _)| len != t) {
            return Err(csv_error(
                path,
                line,
                format!(
                    "trajectory {id} has {len} states, trajectory {first_id} {t}: every \
                     trajectory must have the same length"
                ),
            ));
        }
        (lengths.len(), t, values)
    };
    if n == 0 {
        return Err(Error::EmptySampleSet(format!(
            "{} holds no trajectories",
            path.display()
        )));
    }
    if t < 2 {
        return Err(bad(format!(
            "trajectories of {t} state(s): at least 2 are needed (one step)"
        )));
    }
    Trajectories::from_vec(n, t, d, values)
}

fn states_owned(states: &[&str]) -> Vec<String> {
    states.iter().map(|s| s.to_string()).collect()
}

fn csv_error(path: &Path, line: u64, message: String) -> Error {
    Error::Csv {
        path: path.to_path_buf(),
        line,
        message,
    }
}

/// Every row of a `.npy`'s values finite, else an error naming the row and column.
fn check_finite_rows(path: &Path, values: &[f64], columns: &[String]) -> Result<()> {
    let cols = columns.len();
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(at) => Err(Error::NonFinite {
            context: format!(
                "{} row {} column {} ({}) = {}",
                path.display(),
                at / cols,
                at % cols,
                columns[at % cols],
                values[at]
            ),
        }),
    }
}

/// The numbers of a CSV whose header is exactly `header`, row-major, with the line of
/// each row.
pub(crate) fn read_csv(path: &Path, header: &[String]) -> Result<(Vec<u64>, Vec<f64>)> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .from_reader(file);
    let got = reader
        .headers()
        .map_err(|e| csv_error(path, 1, e.to_string()))?
        .clone();
    let got: Vec<&str> = got.iter().collect();
    if got != header {
        return Err(csv_error(
            path,
            1,
            format!(
                "header is `{}`, expected `{}`",
                crate::error::brief(&got.join(","), 200),
                header.join(",")
            ),
        ));
    }
    let (mut lines, mut out) = (Vec::new(), Vec::new());
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            csv_error(path, line, e.to_string())
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.len() != header.len() {
            return Err(csv_error(
                path,
                line,
                format!("{} fields, expected {}", record.len(), header.len()),
            ));
        }
        for (field, name) in record.iter().zip(header) {
            let v: f64 = field.parse().map_err(|_| {
                csv_error(
                    path,
                    line,
                    format!(
                        "`{}` is not a number ({name})",
                        crate::error::brief(field, 40)
                    ),
                )
            })?;
            if !v.is_finite() {
                return Err(csv_error(
                    path,
                    line,
                    format!("{name} = {} is not finite", crate::error::brief(field, 40)),
                ));
            }
            out.push(v);
        }
        lines.push(line);
    }
    Ok((lines, out))
}

//! Factor files: the [`Partial`] least-squares factor of one shard of a run (a range of the
//! sampler's indices), with what it takes to tell whether shards belong together, and their
//! exact merge ([`FactorFile::merge_all`]).
//!
//! A run's index range `[start, start + raw)` is cut into `N` shards
//! ([`ShardSpec::range`]); shard `k` is a pure function of its range and the run's
//! configuration, so it can be computed anywhere, again. Its file holds the shard's
//! unscaled factor (`(2m)²` values at most), the row count, the range, and the run's
//! *identity*: the system, its parameters, the observables (and a fingerprint of their
//! values), the sampler, the solver, the bkde version. Merging checks that every file has
//! the same identity and that their ranges are consecutive and do not overlap, then merges
//! along [`merge_plan`] over the shards in index order: the result does not depend on the
//! order the files are given or finished in.
//!
//! The bytes: `BKDEFAC1`, the header's length (u64, little-endian), the header (JSON), the
//! number of values (u64), the values (f64, little-endian: the upper trapezoid of a factor
//! of rows row by row, or the whole Gram sums), and the FNV-1a hash of the values' bytes
//! (u64): a truncated or damaged file is refused.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::factor::{merge_plan, Partial, Reduced, Sums};
use crate::error::{Error, Result};

/// The file's first eight bytes.
const MAGIC: &[u8; 8] = b"BKDEFAC1";
/// The layout of the header and values this version writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// One shard of `count`: `index` in `0..count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    pub index: u64,
    pub count: u64,
}

impl ShardSpec {
    /// Shard `index` (0-based) of `count`, checked.
    pub fn new(index: u64, count: u64) -> Result<Self> {
        if count == 0 || index >= count {
            return Err(Error::invalid(
                "shard",
                format!("{index} of {count}"),
                "an index in 0..count, count at least 1",
            ));
        }
        Ok(Self { index, count })
    }

    /// `K/N` as the command line writes it: shard `K` of `N`, `K` in `1..=N`.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = || {
            Error::invalid(
                "--shard",
                s,
                "K/N with 1 <= K <= N (e.g. 3/8: the third of eight shards)",
            )
        };
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (k, n): (u64, u64) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if k == 0 || k > n {
            return Err(bad());
        }
        Self::new(k - 1, n)
    }

    /// Its part of `whole`: `[a + ⌊k L / N⌋, a + ⌊(k + 1) L / N⌋)` for `whole = [a, a + L)`,
    /// so the shards cover the whole, in order, without overlap, sizes within one.
    pub fn range(&self, whole: Range<u64>) -> Range<u64> {
        let len = u128::from(whole.end - whole.start);
        let at = |k: u64| whole.start + (len * u128::from(k) / u128::from(self.count)) as u64;
        at(self.index)..at(self.index + 1)
    }

    /// `K/N`, 1-based.
    pub fn label(&self) -> String {
        format!("{}/{}", self.index + 1, self.count)
    }
}

/// What one original shard contributed (kept through merges, for the report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Piece {
    /// 0-based.
    pub shard: u64,
    /// The sampler's indices it drew.
    pub range: [u64; 2],
    /// Accepted samples (rows) among them.
    pub rows: u64,
    /// The device that computed it.
    pub device: String,
    /// Seconds it took (sampling, flow map, reduction).
    pub seconds: f64,
}

/// A factor file's header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FactorHeader {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The bkde version that computed it (shards of different versions are not merged).
    pub bkde_version: String,
    /// What the rows are: every key must be equal in files that merge (system, parameters,
    /// observables and their fingerprint, sampler, solver, ...).
    pub identity: BTreeMap<String, serde_json::Value>,
    /// The precision of the sampling, flow map and reduction (f64, or a GPU's f32/df64).
    pub precision: String,
    /// The run's whole index range `[start, end)`.
    pub whole: [u64; 2],
    /// Shards the whole is cut into.
    pub shards: u64,
    /// The shards this file holds: `first .. last` (0-based, end exclusive).
    pub first: u64,
    pub last: u64,
    /// Observables, inputs, states.
    pub m: usize,
    pub p: usize,
    pub d: usize,
    /// Rows (accepted samples).
    pub rows: u64,
    pub reduction: Reduced,
    /// `rows` (the unscaled triangular factor) or `gram` (the Gram sums).
    pub sums: String,
    /// Rows of the stored matrix.
    pub matrix_rows: usize,
    /// The original shards merged into it, in order.
    pub pieces: Vec<Piece>,
    /// The command line's `bkde edmd` arguments of the run (what `bkde merge` evaluates).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub args: Option<Vec<String>>,
}

impl FactorHeader {
    /// The index range its shards cover.
    pub fn range(&self) -> Range<u64> {
        let whole = self.whole[0]..self.whole[1];
        let spec = |k| ShardSpec {
            index: k,
            count: self.shards,
        };
        spec(self.first).range(whole.clone()).start..spec(self.last - 1).range(whole).end
    }

    /// `K/N` (one shard) or `K-L/N`, 1-based.
    pub fn label(&self) -> String {
        if self.last == self.first + 1 {
            format!("shard {}/{}", self.first + 1, self.shards)
        } else {
            format!("shards {}-{}/{}", self.first + 1, self.last, self.shards)
        }
    }

    /// An error unless `other` (named `other_name`) describes shards of the same run as
    /// this header (named `name`): every identity key, the precision, the whole range and
    /// the shard count equal; the error names the first key that differs.
    pub fn check_together(&self, name: &str, other: &FactorHeader, other_name: &str) -> Result<()> {
        match first_difference(self, other) {
            None => Ok(()),
            Some((key, a, b)) => Err(Error::Conflict {
                given: format!("{other_name} with {key} = {b}"),
                expected: format!(
                    "{key} = {a}, as in {name}: only shards of one run merge (the same \
                     configuration, bkde version and shard count)"
                ),
            }),
        }
    }

    /// Whether it holds every shard of the run.
    pub fn is_complete(&self) -> bool {
        self.first == 0 && self.last == self.shards
    }
}

/// A shard's partial factor with its header.
#[derive(Debug, Clone, PartialEq)]
pub struct FactorFile {
    pub header: FactorHeader,
    pub partial: Partial,
}

/// The identity key that differs first between two headers, with both values.
fn first_difference(a: &FactorHeader, b: &FactorHeader) -> Option<(String, String, String)> {
    let show = |v: &serde_json::Value| v.to_string();
    if a.format_version != b.format_version {
        return Some((
            "format_version".into(),
            a.format_version.to_string(),
            b.format_version.to_string(),
        ));
    }
    if a.bkde_version != b.bkde_version {
        return Some((
            "bkde_version".into(),
            a.bkde_version.clone(),
            b.bkde_version.clone(),
        ));
    }
    let keys: std::collections::BTreeSet<&String> =
        a.identity.keys().chain(b.identity.keys()).collect();
    for key in keys {
        let (va, vb) = (a.identity.get(key), b.identity.get(key));
        if va != vb {
            let none = || "(absent)".to_string();
            return Some((
                key.clone(),
                va.map(show).unwrap_or_else(none),
                vb.map(show).unwrap_or_else(none),
            ));
        }
    }
    let fields = [
        ("precision", a.precision.clone(), b.precision.clone()),
        ("whole", format!("{:?}", a.whole), format!("{:?}", b.whole)),
        ("shards", a.shards.to_string(), b.shards.to_string()),
        (
            "reduction",
            a.reduction.to_string(),
            b.reduction.to_string(),
        ),
        ("sums", a.sums.clone(), b.sums.clone()),
        (
            "observables",
            format!("{} (+{} inputs, {} states)", a.m, a.p, a.d),
            format!("{} (+{} inputs, {} states)", b.m, b.p, b.d),
        ),
    ];
    fields
        .into_iter()
        .find(|(_, x, y)| x != y)
        .map(|(k, x, y)| (k.to_string(), x, y))
}

/// 64-bit FNV-1a of `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl FactorFile {
    /// A shard's file: `partial` of the shard `shard` of `whole`, with `identity`.
    #[allow(clippy::too_many_arguments)]
    pub fn of_shard(
        partial: Partial,
        identity: BTreeMap<String, serde_json::Value>,
        precision: String,
        whole: Range<u64>,
        shard: ShardSpec,
        device: String,
        seconds: f64,
        args: Option<Vec<String>>,
    ) -> Self {
        let range = shard.range(whole.clone());
        let header = FactorHeader {
            format_version: FORMAT_VERSION,
            bkde_version: env!("CARGO_PKG_VERSION").to_string(),
            identity,
            precision,
            whole: [whole.start, whole.end],
            shards: shard.count,
            first: shard.index,
            last: shard.index + 1,
            m: partial.dim(),
            p: partial.inputs(),
            d: partial.state_dim(),
            rows: partial.rows(),
            reduction: partial.reduction(),
            sums: partial.sums().kind().to_string(),
            matrix_rows: partial.sums().matrix().nrows(),
            pieces: vec![Piece {
                shard: shard.index,
                range: [range.start, range.end],
                rows: partial.rows(),
                device,
                seconds,
            }],
            args,
        };
        Self { header, partial }
    }

    /// An error unless `other` (named `other_name`) belongs to the same run as this file
    /// (named `name`): [`FactorHeader::check_together`].
    pub fn check_together(&self, name: &str, other: &FactorFile, other_name: &str) -> Result<()> {
        self.header.check_together(name, &other.header, other_name)
    }

    /// The file of this file's shards followed by `later`'s: they must belong together and
    /// `later` must start where this one ends.
    pub fn merge(&self, name: &str, later: &FactorFile, later_name: &str) -> Result<FactorFile> {
        self.check_together(name, later, later_name)?;
        if later.header.first != self.header.last {
            return Err(Error::Conflict {
                given: format!(
                    "{later_name} ({}) after {name} ({})",
                    later.header.label(),
                    self.header.label()
                ),
                expected: format!(
                    "the shard after {} (shard {}): files merge in shard order",
                    self.header.label(),
                    self.header.last + 1
                ),
            });
        }
        let partial = self.partial.merge(&later.partial)?;
        let mut header = self.header.clone();
        header.last = later.header.last;
        header.rows = partial.rows();
        header.matrix_rows = partial.sums().matrix().nrows();
        header.pieces.extend(later.header.pieces.iter().cloned());
        Ok(FactorFile { header, partial })
    }

    /// Merges `files` (each with its name, any order) along [`merge_plan`] over their shard
    /// order: they must belong together, and their shards must follow each other without
    /// overlap (a run of consecutive shards; [`FactorFile::check_complete`] asks for all).
    pub fn merge_all(files: Vec<(String, FactorFile)>) -> Result<FactorFile> {
        let Some((first_name, first)) = files.first() else {
            return Err(Error::EmptySampleSet("no factor files to merge".into()));
        };
        for (name, f) in &files[1..] {
            first.check_together(first_name, f, name)?;
        }
        let mut files = files;
        files.sort_by_key(|(_, f)| (f.header.first, f.header.last));
        for pair in files.windows(2) {
            let ((a_name, a), (b_name, b)) = (&pair[0], &pair[1]);
            if b.header.first < a.header.last {
                return Err(Error::Conflict {
                    given: format!(
                        "{a_name} ({}) and {b_name} ({})",
                        a.header.label(),
                        b.header.label()
                    ),
                    expected: "files of disjoint shards (each shard in one file)".into(),
                });
            }
            if b.header.first > a.header.last {
                let (from, to) = (a.header.last + 1, b.header.first);
                let which = match from == to {
                    true => format!("shard {from}"),
                    false => format!("shards {from} to {to}"),
                };
                return Err(Error::Conflict {
                    given: format!(
                        "{which} of {} missing between {a_name} and {b_name}",
                        a.header.shards
                    ),
                    expected: "consecutive shards: every shard between the first and the last"
                        .into(),
                });
            }
        }
        let plan = merge_plan(files.len())?;
        plan.fold(&files, &|(a_name, a), (b_name, b)| {
            Ok((format!("{a_name} + {b_name}"), a.merge(a_name, b, b_name)?))
        })
        .map(|(_, f)| f)
    }

    /// An error unless it holds every shard of its run (naming the missing ones).
    pub fn check_complete(&self, name: &str) -> Result<()> {
        let h = &self.header;
        if h.is_complete() {
            return Ok(());
        }
        let missing: Vec<String> = (0..h.first)
            .chain(h.last..h.shards)
            .map(|k| (k + 1).to_string())
            .collect();
        let which = if missing.len() == 1 {
            "shard"
        } else {
            "shards"
        };
        Err(Error::Conflict {
            given: format!(
                "{name}: {} of a run of {} ({which} {} missing)",
                h.label(),
                h.shards,
                missing.join(", ")
            ),
            expected: "every shard of the run: merge the missing shards' files too".into(),
        })
    }

    /// The file's bytes (module docs).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let header = serde_json::to_vec(&self.header)
            .map_err(|e| Error::Internal(format!("a factor file's header: {e}")))?;
        let a = self.partial.sums().matrix();
        let mut values = Vec::new();
        match self.partial.sums() {
            Sums::Rows(_) => {
                for i in 0..a.nrows() {
                    for j in i..a.ncols() {
                        values.extend_from_slice(&a[(i, j)].to_le_bytes());
                    }
                }
            }
            Sums::Gram(_) => {
                for i in 0..a.nrows() {
                    for j in 0..a.ncols() {
                        values.extend_from_slice(&a[(i, j)].to_le_bytes());
                    }
                }
            }
        }
        let mut out = Vec::with_capacity(8 + 8 + header.len() + 8 + values.len() + 8);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&((values.len() / 8) as u64).to_le_bytes());
        out.extend_from_slice(&values);
        out.extend_from_slice(&fnv1a(&values).to_le_bytes());
        Ok(out)
    }

    /// A file from its bytes, checked: the magic, the lengths, the hash, the header's
    /// version, and the matrix against the header ([`Partial::new`]). `name` is what
    /// errors call it.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let bad = |why: &str| Error::File {
            path: name.into(),
            message: format!("not a bkde factor file ({why})"),
        };
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            return Err(bad("it does not start with BKDEFAC1"));
        }
        let mut at: usize = 8;
        let mut take = |len: usize| -> Result<&[u8]> {
            let end = at
                .checked_add(len)
                .filter(|&end| end <= bytes.len())
                .ok_or_else(|| bad("truncated"))?;
            let out = &bytes[at..end];
            at = end;
            Ok(out)
        };
        let word = |b: &[u8]| u64::from_le_bytes(b.try_into().expect("8 bytes"));
        let header_len = usize::try_from(word(take(8)?)).map_err(|_| bad("header length"))?;
        let header: FactorHeader = serde_json::from_slice(take(header_len)?)
            .map_err(|e| bad(&format!("its header: {e}")))?;
        let count = usize::try_from(word(take(8)?)).map_err(|_| bad("value count"))?;
        let values = take(count.checked_mul(8).ok_or_else(|| bad("value count"))?)?;
        let hash = word(take(8)?);
        if at != bytes.len() {
            return Err(bad("bytes after its end"));
        }
        if fnv1a(values) != hash {
            return Err(bad(
                "its values do not match their hash: the file is damaged",
            ));
        }
        if header.format_version != FORMAT_VERSION {
            return Err(Error::Unsupported {
                what: format!("{name}: factor file format {}", header.format_version),
                why: format!("this bkde reads format {FORMAT_VERSION}"),
                instead: "the bkde version that wrote it".into(),
            });
        }
        let h = &header;
        let w = 2 * h.m + h.p;
        let k = h.matrix_rows;
        let expected = match h.sums.as_str() {
            "rows" => (0..k.min(w)).map(|i| w - i).sum::<usize>(),
            "gram" => w * w,
            other => return Err(bad(&format!("sums {other:?}"))),
        };
        if count != expected || (h.sums == "rows" && k > w) {
            return Err(bad(&format!(
                "{count} values for a {k} x {w} matrix of {}",
                h.sums
            )));
        }
        let v = |i: usize| f64::from_le_bytes(values[8 * i..8 * i + 8].try_into().expect("8"));
        let sums = if h.sums == "rows" {
            let mut a = DMatrix::<f64>::zeros(k, w);
            let mut n = 0;
            for i in 0..k {
                for j in i..w {
                    a[(i, j)] = v(n);
                    n += 1;
                }
            }
            Sums::Rows(a)
        } else {
            Sums::Gram(DMatrix::from_fn(w, w, |i, j| v(i * w + j)))
        };
        if h.shards == 0 || h.first >= h.last || h.last > h.shards || h.whole[0] > h.whole[1] {
            return Err(bad("its shards"));
        }
        let partial =
            Partial::new(sums, h.m, h.p, h.d, h.rows, h.reduction).map_err(|e| Error::File {
                path: name.into(),
                message: e.to_string(),
            })?;
        Ok(Self { header, partial })
    }

    /// Reads and checks the file at `path`.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }
}

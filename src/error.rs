//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in bkde, with the offending value where there is one.
/// New kinds of failure may be added: a caller's `match` needs a wildcard arm.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A configuration value outside its valid range.
    #[error("invalid value for `{name}`: {value} (expected {expected})")]
    InvalidParameter {
        name: &'static str,
        value: String,
        expected: &'static str,
    },
    /// A name that is not one of a choice's values (a system, a solver, a preset).
    #[error("unknown {what} `{value}` (expected {expected})")]
    UnknownName {
        what: &'static str,
        value: String,
        expected: String,
    },
    /// A computation was asked to work on no data.
    #[error("empty sample set: {0}")]
    EmptySampleSet(String),
    /// A NaN or infinity appeared where only finite numbers make sense.
    #[error("non-finite value in {context}")]
    NonFinite { context: String },
    /// A malformed CSV file, with the line it went wrong on.
    #[error("{}: line {line}: {message}", path.display())]
    Csv {
        path: PathBuf,
        line: u64,
        message: String,
    },
    /// Shapes that do not fit together: what, the shape it needs, the shape it got.
    #[error("dimension mismatch: {what}: expected {expected}, found {found}")]
    Shape {
        what: &'static str,
        expected: String,
        found: String,
    },
    /// A buffer the problem needs that cannot be had: an overflowing size, or more memory
    /// than the system grants.
    #[error("{what}: {size} do not fit in memory{hint}")]
    Memory {
        what: String,
        size: String,
        /// What to do instead, with its leading separator (` (…)`), or empty.
        hint: &'static str,
    },
    /// Inputs were given to (or asked of) a system that takes none.
    #[error("the {system} system takes no inputs")]
    NoInputs { system: String },
    /// Integration asked of a system without a right-hand side (a data-only system file,
    /// or a system of functions given none).
    #[error(
        "the {system} system has no dynamics (a system file without [rhs], or functions \
         without a flow map or right-hand side): it is fitted from data (--pairs or \
         --trajectories, validated on --val-trajectories) and cannot be integrated"
    )]
    NoDynamics { system: String },
    /// What a user function reported, in its words (the message of an [`Error::External`]).
    #[error("{0}")]
    Function(String),
    /// A user function of an external system failed or returned non-finite values.
    #[error("the {what} of the {system} system failed on the block of states {first}..{last}: {message}")]
    External {
        system: String,
        what: String,
        first: usize,
        last: usize,
        message: String,
    },
    /// A decomposition that did not converge or a singular problem.
    #[error("linear algebra: {0}")]
    LinearAlgebra(String),
    /// A file-system failure, with the path it concerned. The OS error is part of the
    /// message and not also a `source()`, so error chains print it once.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// A file that exists but is not what it should be (a model, a run marker), named.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// A system file that cannot be read as a system, with the line and column (1-based;
    /// 0 when the fault has no place in the file, e.g. an override).
    #[error("{}:{line}:{column}: {message}", path.display())]
    SystemFile {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    /// `--device gpu` (or a GPU test) found no adapter, or none matched `--adapter`:
    /// `wanted` the name asked for, `available` the adapters wgpu saw.
    #[error("no GPU adapter: {}", no_adapter(.wanted.as_deref(), .available))]
    NoAdapter {
        wanted: Option<String>,
        available: Vec<String>,
    },
    /// The GPU reported an error: validation, out of memory, a lost device, a time-out.
    #[error("GPU: {0}")]
    Gpu(String),
    /// A buffer or dispatch the problem needs exceeds what the adapter allows.
    #[error("{what} needs {size} but the adapter's `{limit_name}` is {limit}")]
    OverLimit {
        what: String,
        size: u64,
        limit_name: &'static str,
        limit: u64,
    },
    /// Something the chosen device or observables cannot do (f64 kernels on an adapter
    /// without `SHADER_F64`, B-KDE on a fixed dictionary): what was asked, why not, and
    /// what to use instead, so a caller can fall back.
    #[error("{what}: {why}: use {instead}")]
    Unsupported {
        what: String,
        why: String,
        instead: String,
    },
    /// Two settings that exclude each other were both given (or neither of two that one
    /// is needed of): which, and what to give.
    #[error("{given}: {expected}")]
    Conflict { given: String, expected: String },
    /// A run configuration that cannot be read or resolved (TOML, `--set`).
    #[error("configuration: {0}")]
    Config(String),
    /// A broken invariant of bkde itself, not of the input: a bug to report.
    #[error("internal error (a bug in bkde; please report it): {0}")]
    Internal(String),
    /// Training stopped: a non-finite loss, a diverging Koopman matrix, a burn failure.
    #[error("training: {0}")]
    Training(String),
    /// A figure could not be drawn or written.
    #[error("plot: {0}")]
    Plot(String),
    /// A JSON (de)serialisation failure.
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// `Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

/// A value for a message: a number whose decimal form is long (an f64's `Display` writes
/// 1e300 with 301 digits) in scientific notation, anything else as it is.
fn short_number(text: String) -> String {
    match text.parse::<f64>() {
        Ok(v) if text.len() > 20 && v.is_finite() => format!("{v:e}"),
        _ => text,
    }
}

/// Text a message quotes from the user's input (a CSV field, a header, an expression):
/// its first `max` characters and how long it was, when it is longer (a 50 MB field once
/// went to stderr whole).
pub fn brief(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        Some((cut, _)) => format!("{}... ({} bytes)", &text[..cut], text.len()),
        None => text.to_string(),
    }
}

impl Error {
    /// Shorthand for [`Error::InvalidParameter`].
    pub fn invalid(
        name: &'static str,
        value: impl std::fmt::Display,
        expected: &'static str,
    ) -> Self {
        Error::InvalidParameter {
            name,
            value: short_number(value.to_string()),
            expected,
        }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            err: source,
        }
    }
}

/// The reason of an [`Error::NoAdapter`].
fn no_adapter(wanted: Option<&str>, available: &[String]) -> String {
    let seen = if available.is_empty() {
        "none".to_string()
    } else {
        available.join(", ")
    };
    match wanted {
        Some(name) => format!("none matches `{name}`; available: {seen}"),
        None if available.is_empty() => "wgpu found no adapter (on Debian, `apt-get install \
            mesa-vulkan-drivers` gives the software Vulkan adapter, lavapipe)"
            .into(),
        None => format!("only software adapters: {seen}"),
    }
}

/// A [`Error::Shape`]: `what` needs `expected` and got `found`.
pub fn shape(what: &'static str, expected: impl Into<String>, found: impl Into<String>) -> Error {
    Error::Shape {
        what,
        expected: expected.into(),
        found: found.into(),
    }
}

/// Fails with [`Error::NonFinite`] if any value of `values` is NaN or infinite.
pub fn ensure_finite(values: &[f64], context: impl FnOnce() -> String) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::NonFinite {
            context: format!("{} (element {i}: {})", context(), values[i]),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_numbers_in_messages_are_scientific() {
        let e = Error::invalid("dt", 1e300, "a positive number");
        assert_eq!(
            e.to_string(),
            "invalid value for `dt`: 1e300 (expected a positive number)"
        );
        let e = Error::invalid("dt", 1e-300, "x");
        assert!(e.to_string().contains("`dt`: 1e-300 "), "{e}");
        // Short values and names are left as they are.
        assert!(Error::invalid("dt", 0.5, "x")
            .to_string()
            .contains("`dt`: 0.5 "));
        assert!(Error::invalid("n", "abc", "x")
            .to_string()
            .contains("`n`: abc "));
        assert!(Error::invalid("n", 12345678901234567890u64, "x")
            .to_string()
            .contains("`n`: 12345678901234567890 "));
    }
}

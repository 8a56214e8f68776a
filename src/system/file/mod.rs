//! Systems written as TOML files: an ODE with its region, compiled once for the CPU (a
//! register bytecode, [`program`]) and for the GPU (generated WGSL, [`wgsl`]), from one
//! operator tree per expression ([`expr`]).
//!
//! ```toml
//! name = "duffing"
//! states = ["x", "v"]
//! dt = 0.05
//! substeps = 10
//! energy = "0.5 * v^2 - 0.5 * x^2 + 0.25 * x^4"   # optional: without it the region is the box
//! h_max = 0.25
//!
//! [parameters]          # constants: numbers, or expressions of other parameters
//! damping = 0.1
//!
//! [define]              # named intermediates of the state, inputs and parameters
//! force = "x - x^3"
//!
//! [rhs]                 # one right-hand side per state: d(state)/dt
//! x = "v"
//! v = "force - damping * v"
//!
//! [box]                 # one [lo, hi] per state: numbers or constant expressions
//! x = [-1.6, 1.6]
//! v = ["-sqrt(2 * h_max)", "sqrt(2 * h_max)"]
//! ```
//!
//! Without `[rhs]` the file describes data only (states, box, `dt`): such a system is
//! fitted from files (`--pairs`, `--trajectories`) and never integrated.
//!
//! Optional keys: `inputs = [...]` with `[input_box]`, `switches = [...]` (names of
//! `[define]` entries whose zero the integrator locates; `on(s)` in a right-hand side is 1
//! while switch `s` is on, `s >= 0`, in the step's frozen mode), `equilibrium = [...]`,
//! `energy_band` (the f32 energy's error bound on the GPU), `description`. The language
//! and every rule are in `docs/systems.md`.

pub mod expr;
pub mod func;
mod loader;
pub mod program;
pub mod scope;
pub mod wgsl;

pub use expr::{MAX_DEPTH, MAX_NODES};

use std::path::{Path, PathBuf};

use self::loader::Loader;
use self::program::Program;
use super::{Interval, Lanes, Mode, System, SystemOptions, Wgsl, LANES, PROBE_POINTS};
use crate::error::{Error, Result};

/// An ODE read from a file: the [`System`] with compiled programs and a generated WGSL
/// piece.
#[derive(Debug, Clone)]
pub struct FileSystem {
    path: PathBuf,
    name: &'static str,
    description: Option<String>,
    states: &'static [&'static str],
    inputs: &'static [&'static str],
    dt: f64,
    substeps: usize,
    bounds: Vec<Interval>,
    input_bounds: Vec<Interval>,
    h_max: f64,
    energy: Option<Program>,
    switches: Program,
    /// No outputs when the file has no `[rhs]` (it describes data only).
    rhs: Program,
    /// Zeros, the input of the autonomous flow.
    zero_input: Vec<f64>,
    equilibrium: Option<Vec<f64>>,
    parameters: Vec<(String, f64)>,
    wgsl: std::result::Result<String, String>,
    energy_band: f64,
}

impl FileSystem {
    /// Reads, checks and compiles the system file at `path`; `options` override `dt`, the
    /// parameter `damping` and the input box (`[-u_max, u_max]` for every input).
    pub fn load(path: &Path, options: SystemOptions) -> Result<Self> {
        use std::io::Read;
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // One byte past the limit is enough to refuse (a pipe or /dev/zero ends there too).
        let mut bytes = Vec::new();
        file.take(MAX_FILE_BYTES as u64 + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| Error::io(path, e))?;
        if bytes.len() > MAX_FILE_BYTES {
            return Err(too_large(path));
        }
        let text = String::from_utf8(bytes).map_err(|e| {
            Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            )
        })?;
        Self::parse(path, &text, options)
    }

    /// [`FileSystem::load`] of a file's text (`path` names it in errors).
    pub fn parse(path: &Path, text: &str, options: SystemOptions) -> Result<Self> {
        if text.len() > MAX_FILE_BYTES {
            return Err(too_large(path));
        }
        Loader::new(path, text).load(options)
    }

    /// The file it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's `description`, if any.
    pub fn description(&self) -> Option<&str> {
        self.description.as_deref()
    }

    /// Instructions of the right-hand side's program (a measure of its cost).
    pub fn rhs_instructions(&self) -> usize {
        self.rhs.instructions()
    }

    /// The generated WGSL piece, or why the system has none.
    pub fn wgsl_source(&self) -> std::result::Result<&str, &str> {
        match &self.wgsl {
            Ok(s) => Ok(s),
            Err(e) => Err(e),
        }
    }
}

/// The system files shipped in `systems/`, embedded (file name, text): the built-ins as
/// files and the examples.
pub const SHIPPED: [(&str, &str); 6] = [
    (
        "pendulum.toml",
        include_str!("../../../systems/pendulum.toml"),
    ),
    ("cable3.toml", include_str!("../../../systems/cable3.toml")),
    (
        "duffing.toml",
        include_str!("../../../systems/duffing.toml"),
    ),
    (
        "vanderpol.toml",
        include_str!("../../../systems/vanderpol.toml"),
    ),
    (
        "cartpole.toml",
        include_str!("../../../systems/cartpole.toml"),
    ),
    (
        "double_pendulum.toml",
        include_str!("../../../systems/double_pendulum.toml"),
    ),
];

/// A shipped system file by file name (`"cable3.toml"`), from its embedded text.
pub fn shipped(name: &str) -> Result<FileSystem> {
    let (file, text) =
        SHIPPED
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| Error::UnknownName {
                what: "shipped system file",
                value: name.to_string(),
                expected: SHIPPED.map(|(n, _)| n).join(", "),
            })?;
    FileSystem::parse(
        &Path::new("systems").join(file),
        text,
        SystemOptions::default(),
    )
}

/// The largest system file bkde reads (2 MiB): a file holds a few expressions of at most
/// [`expr::MAX_NODES`] nodes each, and its trees take some 100 times its size in memory.
pub const MAX_FILE_BYTES: usize = 2 << 20;

fn too_large(path: &Path) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: format!(
            "larger than {} MiB, the limit for a system file",
            MAX_FILE_BYTES >> 20
        ),
    }
}

/// RK4 substeps per `dt` when a file gives none.
pub const DEFAULT_SUBSTEPS: usize = 20;

/// A band that exceeds the f32 energy's error anywhere in the box when no `energy_band` is
/// given: 1e-3 of the largest |H| at the probe points (f32 arithmetic is good to ~1e-7
/// relative; WGSL's `sin` and `cos` only to an absolute 2^-11 ≈ 4.9e-4 on [-π, π], so a
/// term `c cos θ` with `|c| <= max |H|` is off by at most half the band), and at least 1e-6.
fn default_energy_band(sys: &FileSystem) -> f64 {
    let Some(_) = &sys.energy else {
        return 1e-6;
    };
    let d = sys.dim();
    let Ok(halton) = crate::sampling::qmc::Halton::new(d) else {
        return 1e-6;
    };
    let mut point = vec![0.0; d];
    let mut max = 0.0f64;
    for index in 0..PROBE_POINTS {
        if halton.point(index, &mut point).is_err() {
            break;
        }
        let x: Vec<f64> = (0..d)
            .map(|c| sys.bounds[c].lo + sys.bounds[c].width() * point[c])
            .collect();
        let h = sys.energy(&x);
        if h.is_finite() {
            max = max.max(h.abs());
        }
    }
    (1e-3 * max.max(sys.h_max.abs())).max(1e-6)
}

impl System for FileSystem {
    fn shared(&self) -> Option<std::sync::Arc<dyn System>> {
        Some(std::sync::Arc::new(self.clone()))
    }
    fn name(&self) -> &'static str {
        self.name
    }
    fn state_names(&self) -> &'static [&'static str] {
        self.states
    }
    fn dim(&self) -> usize {
        self.states.len()
    }
    fn dt(&self) -> f64 {
        self.dt
    }
    fn default_substeps(&self) -> usize {
        self.substeps
    }
    fn h_max(&self) -> f64 {
        self.h_max
    }
    fn bounds(&self) -> &[Interval] {
        &self.bounds
    }
    fn energy(&self, x: &[f64]) -> f64 {
        match &self.energy {
            Some(p) => {
                let mut h = [0.0];
                p.run(x, &self.zero_input, 0, &mut h);
                h[0]
            }
            None => 0.0,
        }
    }
    fn n_switches(&self) -> usize {
        self.switches.len()
    }
    fn switch_values(&self, x: &[f64], out: &mut [f64]) {
        self.switches.run(x, &self.zero_input, 0, out)
    }
    #[inline]
    fn rhs(&self, x: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs.run(x, &self.zero_input, mode, dx)
    }
    fn params(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("file".into(), self.path.display().to_string().into());
        for (k, v) in &self.parameters {
            m.insert(k.clone(), (*v).into());
        }
        m.insert("dt".into(), self.dt.into());
        m.insert("h_max".into(), self.h_max.into());
        serde_json::Value::Object(m)
    }
    fn equilibrium(&self) -> Option<Vec<f64>> {
        self.equilibrium.clone()
    }
    fn input_names(&self) -> &'static [&'static str] {
        self.inputs
    }
    fn input_dim(&self) -> usize {
        self.inputs.len()
    }
    fn input_bounds(&self) -> &[Interval] {
        &self.input_bounds
    }
    #[inline]
    fn rhs_forced(&self, x: &[f64], u: &[f64], mode: Mode, dx: &mut [f64]) {
        self.rhs.run(x, u, mode, dx)
    }
    fn switch_values_forced(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        self.switches.run(x, u, 0, out)
    }
    fn has_dynamics(&self) -> bool {
        !self.rhs.is_empty()
    }
    fn prefers_lanes(&self) -> bool {
        true
    }
    #[inline]
    fn rhs_lanes(&self, x: &[Lanes], u: &[Lanes], modes: &[Mode; LANES], dx: &mut [Lanes]) {
        self.rhs.run_lanes(x, u, modes, dx)
    }
    fn switch_values_lanes(&self, x: &[Lanes], u: &[Lanes], out: &mut [Lanes]) {
        self.switches.run_lanes(x, u, &[0; LANES], out)
    }
    fn wgsl(&self) -> Option<Wgsl> {
        let source = self.wgsl.as_ref().ok()?;
        Some(Wgsl {
            source: source.clone().into(),
            params: Vec::new(),
            energy_band: self.energy_band,
        })
    }
}

//! Training pairs, validation initial states, and reading state CSV files (writing them is
//! [`crate::report::csv`]'s).

use std::path::Path;

pub mod files;
pub mod npy;

pub use files::{read_trajectories, ArrayData, DataFile, DataSource, FileData};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use std::time::Instant;

use crate::backend::Compute;
use crate::error::{Error, Result};
use crate::integrate::trajectory::Trajectories;
use crate::integrate::Integrator;
use crate::sampling::{SampleRequest, SampleSet};
use crate::system::System;
use crate::util::progress::Progress;
use crate::util::timings::Timings;

/// Training pairs `(x_n, F(x_n))`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Pairs {
    pub dim: usize,
    pub x: Vec<f64>,
    pub fx: Vec<f64>,
}

impl Pairs {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.x.len() / self.dim
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// Steps every sample one `dt` through the true dynamics.
pub fn training_pairs(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    samples: &SampleSet,
) -> Result<Pairs> {
    let fx = compute.flow_map(sys, integrator, &samples.states)?;
    Ok(Pairs {
        dim: sys.dim(),
        x: samples.states.clone(),
        fx,
    })
}

/// The QMC sample set and its flow map, held in memory.
#[derive(Debug, Clone)]
pub struct QmcPairs {
    /// `(x_n, F(x_n))` of the accepted samples.
    pub pairs: Pairs,
    /// Raw Halton indices drawn (0 for pairs read from a file).
    pub raw_count: u64,
    /// Where the pairs came from.
    pub source: DataSource,
}

impl QmcPairs {
    /// The autonomous pairs of `file` (no sampling: `raw_count` 0), read as
    /// [`DataFile::read_timed`].
    pub fn from_file(
        file: &DataFile,
        sys: &dyn System,
        progress: &dyn Progress,
        timings: &mut Timings,
    ) -> Result<Self> {
        let data = file.read_timed(sys.state_names(), &[], sys.bounds(), progress, timings)?;
        Ok(Self {
            pairs: data.pairs,
            raw_count: 0,
            source: data.source,
        })
    }

    /// The pairs as [`crate::fit::FitData`].
    pub fn fit_data(&self) -> crate::fit::FitData<'_> {
        crate::fit::FitData::Pairs {
            x: &self.pairs.x,
            fx: &self.pairs.fx,
        }
    }
}

/// The QMC sample set of `request` (Halton indices from `start`) and its flow map, on
/// `compute`.
#[allow(clippy::too_many_arguments)]
pub fn qmc_pairs(
    compute: &dyn Compute,
    sys: &dyn System,
    integrator: &Integrator,
    sampler: &crate::sampling::Sampler,
    request: SampleRequest,
    start: u64,
    progress: &dyn Progress,
    timings: &mut Timings,
) -> Result<QmcPairs> {
    let t = Instant::now();
    progress.begin("QMC samples (Halton + energy filter)", request.raw_total());
    let set = crate::sampling::sample_with(compute, sys, sampler, request, start, &|k| {
        progress.advance(k)
    })?;
    progress.finish();
    timings.sample_s += t.elapsed().as_secs_f64();
    crate::fit::check_sample_count(set.len(), sys.dim())?;
    let t = Instant::now();
    progress.begin("flow map F(x)", None);
    let pairs = training_pairs(compute, sys, integrator, &set)?;
    progress.finish();
    timings.flow_s += t.elapsed().as_secs_f64();
    Ok(QmcPairs {
        source: DataSource::qmc(pairs.len()),
        pairs,
        raw_count: set.raw_count,
    })
}

/// Consecutive pairs of trajectories, as classic (trajectory-data) EDMD uses.
pub fn trajectory_pairs(traj: &Trajectories) -> Pairs {
    let (x, fx) = traj.pairs();
    Pairs {
        dim: traj.dim(),
        x,
        fx,
    }
}

/// Most box draws per requested state before giving up (the cable region is ~5.5 % of its box).
const MAX_DRAWS_PER_STATE: u64 = 100_000;

/// `n` states drawn uniformly in the energy region (box rejection sampling, ChaCha8 seeded).
pub fn random_region_states(sys: &dyn System, n: usize, seed: u64) -> Result<Vec<f64>> {
    if n == 0 {
        return Err(Error::invalid(
            "number of validation trajectories",
            n,
            "at least 1",
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = sys.dim();
    let mut out = Vec::with_capacity(n * d);
    let mut x = vec![0.0; d];
    let mut draws = 0u64;
    while out.len() < n * d {
        draws += 1;
        if draws > MAX_DRAWS_PER_STATE * n as u64 {
            return Err(Error::EmptySampleSet(format!(
                "{draws} uniform draws found only {} states in the {} region",
                out.len() / d,
                sys.name()
            )));
        }
        for (v, b) in x.iter_mut().zip(sys.bounds()) {
            *v = b.lo + b.width() * rng.random::<f64>();
        }
        let mut h = [0.0];
        sys.energies(&x, &mut h)?;
        if h[0] <= sys.h_max() {
            out.extend_from_slice(&x);
        }
    }
    Ok(out)
}

/// Reads states from a CSV file whose header is exactly the system's state names.
pub fn read_states_csv(path: &Path, names: &[&str]) -> Result<Vec<f64>> {
    let header: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let (_, out) = files::read_csv(path, &header)?;
    if out.is_empty() {
        return Err(Error::Csv {
            path: path.to_path_buf(),
            line: 1,
            message: "no states (only a header)".into(),
        });
    }
    Ok(out)
}

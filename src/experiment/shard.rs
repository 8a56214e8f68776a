//! A `bkde edmd` run cut into shards of the sampler's index range, computed anywhere
//! ([`edmd_shard`]: a [`FactorFile`]), merged exactly ([`FactorFile::merge_all`]) and then
//! solved and evaluated as the one-process run ([`merged`], then
//! [`super::edmd::run_with`]).
//!
//! A shard is a pure function of its range and the run's configuration, so a lost shard is
//! computed again and gives the same file. The merge is exact: shards whose rows are equal
//! power-of-two numbers of the QR's leaves merge to the one-process factor bit for bit, any
//! others to rounding (`FᵀF` to 1e-15 relative; `A` then moves as far as the solve's
//! conditioning lets rounding move it, docs/scale-out.md).

use std::collections::BTreeMap;
use std::ops::Range;
use std::time::Instant;

use serde_json::{json, Value};

use super::edmd::{EdmdConfig, FitOn};
pub use super::merged::{Merged, ShardReport};
use super::{Env, Setup};
use crate::error::{Error, Result};
use crate::kde::factor_file::{fnv1a, FactorFile, ShardSpec};
use crate::observables::dictionary::Dictionary;
use crate::observables::Observables;
use crate::sampling::SampleRequest;
use crate::system::{System, SystemSpec};

/// States the observables' fingerprint lifts.
const PROBES: usize = 8;

/// The index range a sharded run of `config` cuts, or why it cannot be sharded: shards are
/// ranges of the sampler's indices, so the run must draw QMC pairs from a fixed raw count,
/// one fit of one fixed dictionary.
pub fn shard_range(config: &EdmdConfig) -> Result<Range<u64>> {
    let refuse = |given: &str, expected: &str| {
        Err(Error::Conflict {
            given: format!("a sharded run {given}"),
            expected: expected.into(),
        })
    };
    if config.data.is_some() || config.fit_data == FitOn::Trajectories {
        return refuse(
            "of pairs that do not come from the sampler (a data file or trajectories)",
            "QMC pairs (--fit-data qmc, no --pairs): shards are ranges of the sampler's indices",
        );
    }
    if config.select.is_some() {
        return refuse(
            "with --select",
            "one fixed dictionary (the selection holds every pair in memory)",
        );
    }
    if config.train.steps > 0 {
        return refuse(
            "with --train-steps",
            "one fixed dictionary (--train-steps 0)",
        );
    }
    if config.replicates > 1 || config.target_error.is_some() {
        return refuse(
            "with replicates or --target-error",
            "one fit (--replicates 1, no --target-error)",
        );
    }
    match config.samples {
        SampleRequest::Raw(n) if n > 0 => {
            let end = config
                .halton_start
                .checked_add(n)
                .ok_or_else(|| Error::invalid("sample range", n, "an end below 2^64"))?;
            Ok(config.halton_start..end)
        }
        SampleRequest::Raw(_) => Err(Error::EmptySampleSet(
            "a sharded run of zero raw indices".into(),
        )),
        SampleRequest::Accepted(_) => refuse(
            "of a number of accepted samples (where shard k starts depends on every shard \
             before it)",
            "a raw index count (--raw N): shards are ranges of the sampler's indices",
        ),
    }
}

/// What the rows of `config`'s run are: every value that changes a pair or its lift
/// (system and parameters, a system file's contents, integrator, sampler and range,
/// dictionary and a fingerprint of its values, solver). Shards merge only when these are
/// equal.
pub fn identity(
    config: &EdmdConfig,
    setup: &Setup,
    dictionary: &Dictionary,
) -> Result<BTreeMap<String, Value>> {
    let sys = setup.sys.as_ref();
    let mut id = BTreeMap::new();
    let system = match &config.system {
        SystemSpec::File(path) => {
            let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
            id.insert(
                "system_file_fnv1a".into(),
                json!(format!("{:016x}", fnv1a(&bytes))),
            );
            format!("file {}", sys.name())
        }
        other => other.to_string(),
    };
    id.insert("system".into(), json!(system));
    id.insert("system_params".into(), sys.params());
    id.insert(
        "system_options".into(),
        serde_json::to_value(config.system_options)?,
    );
    id.insert(
        "integrator".into(),
        json!(format!("{:?}", setup.integrator)),
    );
    id.insert("sampler".into(), serde_json::to_value(config.sampler)?);
    id.insert("samples".into(), serde_json::to_value(config.samples)?);
    id.insert("halton_start".into(), json!(config.halton_start));
    let mut spec = serde_json::to_value(&config.dictionary)?;
    if let Some(saved) = spec.as_object_mut().filter(|s| s["kind"] == "saved") {
        // A saved model is the same wherever it is read from: its values are the
        // fingerprint's.
        saved.remove("path");
    }
    id.insert("dictionary".into(), spec);
    id.insert("observables".into(), json!(dictionary.dim()));
    id.insert(
        "observables_fnv1a".into(),
        json!(format!("{:016x}", fingerprint(sys, dictionary)?)),
    );
    id.insert("solver".into(), serde_json::to_value(config.kde.solver)?);
    Ok(id)
}

/// The FNV-1a hash of the observables' values at [`PROBES`] fixed states of the box (an
/// RBF's centres and width, a polynomial's scaling, an encoder's weights all show in them).
fn fingerprint(sys: &dyn System, dictionary: &Dictionary) -> Result<u64> {
    let d = sys.dim();
    let x: Vec<f64> = (0..PROBES)
        .flat_map(|k| {
            sys.bounds().iter().enumerate().map(move |(i, b)| {
                // Golden-ratio steps: distinct, inside the box, no two coordinates alike.
                let t = ((k + 1) as f64 * 0.618_033_988_749_895 + i as f64 * 0.414_213_562).fract();
                b.lo + t * (b.hi - b.lo)
            })
        })
        .collect();
    let mut z = vec![0.0; PROBES * dictionary.dim()];
    dictionary.lift_batch(&x[..PROBES * d], &mut z)?;
    let bytes: Vec<u8> = z.iter().flat_map(|v| v.to_le_bytes()).collect();
    Ok(fnv1a(&bytes))
}

/// The system, the dictionary and the identity of `config`'s run.
fn prepare(config: &EdmdConfig) -> Result<(Setup, Dictionary, BTreeMap<String, Value>)> {
    let setup = super::edmd::setup(config)?;
    let dictionary = config.dictionary.build(setup.sys.as_ref())?;
    let identity = identity(config, &setup, &dictionary)?;
    Ok((setup, dictionary, identity))
}

/// Computes shard `shard` of `config`'s run on `env`: its range of the sampler's indices
/// sampled, flowed and reduced into a partial factor. `args` are the command line's, kept
/// in the file for `bkde merge`.
pub fn edmd_shard(
    config: &EdmdConfig,
    shard: ShardSpec,
    env: &Env,
    args: Option<Vec<String>>,
) -> Result<FactorFile> {
    config.check()?;
    let whole = shard_range(config)?;
    let (setup, dictionary, identity) = prepare(config)?;
    let range = shard.range(whole.clone());
    let t = Instant::now();
    env.progress.begin(
        &format!(
            "shard {}: indices {}..{} -> flow map -> reduction",
            shard.label(),
            range.start,
            range.end
        ),
        Some(range.end - range.start),
    );
    let (partial, _) = crate::sampling::stream::qmc_partial(
        env.compute,
        setup.sys.as_ref(),
        &setup.integrator,
        &dictionary,
        config.kde.solver,
        &config.sampler,
        SampleRequest::Raw(range.end - range.start),
        range.start,
        &|done| env.progress.advance(done),
    )?;
    env.progress.finish();
    Ok(FactorFile::of_shard(
        partial,
        identity,
        env.compute.precision().to_string(),
        whole,
        shard,
        env.compute.name(),
        t.elapsed().as_secs_f64(),
        args,
    ))
}

/// The factor of `file` (all of a run's shards, merged) for `config`: an error unless it is
/// complete and of `config`'s run ([`identity`]).
pub fn merged(config: &EdmdConfig, file: &FactorFile, name: &str, merge_s: f64) -> Result<Merged> {
    config.check()?;
    let whole = shard_range(config)?;
    file.check_complete(name)?;
    let (setup, _, identity) = prepare(config)?;
    // This configuration's header: the file's, with what the configuration determines.
    let mut expected = file.header.clone();
    expected.identity = identity;
    expected.whole = [whole.start, whole.end];
    expected.bkde_version = env!("CARGO_PKG_VERSION").to_string();
    expected.check_together("this configuration", &file.header, name)?;
    let h = &file.header;
    crate::fit::check_sample_count(
        usize::try_from(h.rows).unwrap_or(usize::MAX),
        setup.sys.dim(),
    )?;
    Ok(Merged {
        factor: file.partial.clone().into_factor()?,
        raw_count: whole.end - whole.start,
        report: ShardReport {
            count: h.shards,
            precision: h.precision.clone(),
            pieces: h.pieces.clone(),
            merge_s,
        },
    })
}

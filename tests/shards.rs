//! Sharded runs: shards of a run's index range merged into the one-process fit, factor files
//! that round-trip and refuse damage, and shards of different runs refused field by field.

use bkde::experiment::edmd::{fit_model, fit_model_with, EdmdConfig, FitOn};
use bkde::experiment::shard::{edmd_shard, merged, shard_range};
use bkde::experiment::{DictionarySpec, Env, RbfSpec};
use bkde::kde::factor_file::{FactorFile, ShardSpec};
use bkde::kde::Solver;
use bkde::sampling::{SampleRequest, Sampler, SamplerKind};
use bkde::{Cpu, Error};

/// Pendulum, 6,000 raw Halton indices, 12 RBFs at 2x spacing (cond(Z) = 2.1e4: the solve
/// is well conditioned, so `A` follows the factor's rounding closely).
fn base() -> EdmdConfig {
    let mut c = EdmdConfig::new("pendulum".parse::<bkde::system::SystemSpec>().unwrap());
    c.samples = SampleRequest::Raw(6_000);
    let mut rbf = RbfSpec::halton(12);
    rbf.width = bkde::RbfWidth::Spacing(2.0);
    c.dictionary = DictionarySpec::Rbf(rbf);
    c
}

fn shards_of(config: &EdmdConfig, count: u64) -> Vec<(String, FactorFile)> {
    (0..count)
        .map(|k| {
            let spec = ShardSpec::new(k, count).unwrap();
            let file = edmd_shard(config, spec, &Env::new(&Cpu), None).unwrap();
            (format!("shard{k}"), file)
        })
        .collect()
}

#[test]
fn shards_cover_the_range_in_order_without_overlap() {
    for count in 1..=9u64 {
        let mut at = 100;
        for k in 0..count {
            let r = ShardSpec::new(k, count).unwrap().range(100..1_103);
            assert_eq!(r.start, at);
            assert!((r.end - r.start).abs_diff(1_003 / count) <= 1);
            at = r.end;
        }
        assert_eq!(at, 1_103);
    }
    assert_eq!(
        ShardSpec::parse("3/8").unwrap(),
        ShardSpec::new(2, 8).unwrap()
    );
    for bad in ["0/4", "5/4", "1", "a/b", "1/0"] {
        assert!(ShardSpec::parse(bad).is_err(), "{bad}");
    }
}

/// 1 to 5 shards, given in any order, merge into the one-process fit: the same rows, the
/// same raw count, `A` equal to 1e-12 relative (the merge's tree of QRs rounds otherwise
/// than the one-process tree; at cond(Z) = 2.1e4 that moves `A` by 1.7e-13 at 5 shards).
#[test]
fn shards_of_a_run_merge_into_its_one_process_fit() {
    let config = base();
    let env = Env::new(&Cpu);
    let one = fit_model(&config, &env).unwrap();
    for count in 1..=5 {
        let mut files = shards_of(&config, count);
        files.reverse();
        let file = FactorFile::merge_all(files).unwrap();
        assert_eq!(file.header.rows, one.n_samples as u64);
        let m = merged(&config, &file, "merged", 0.0).unwrap();
        assert_eq!(m.raw_count(), one.raw_count);
        let fit = fit_model_with(&config, &env, Some(&m)).unwrap();
        assert_eq!(fit.n_samples, one.n_samples);
        let d = (&fit.model.a - &one.model.a).abs().max() / one.model.a.abs().max();
        assert!(d <= 1e-12, "{count} shards: A differs by {d:e}");
        if count == 1 {
            assert_eq!(fit.model.a, one.model.a, "one shard is the one-process fit");
        }
    }
}

#[test]
fn factor_files_round_trip_and_refuse_damage() {
    let files = shards_of(&base(), 2);
    let file = &files[0].1;
    let bytes = file.to_bytes().unwrap();
    assert_eq!(&FactorFile::from_bytes(&bytes, "f").unwrap(), file);
    let refused = |b: &[u8]| match FactorFile::from_bytes(b, "f") {
        Err(Error::File { message, .. }) => message,
        other => panic!("not refused: {other:?}"),
    };
    for cut in [0, 7, 8, 20, bytes.len() / 2, bytes.len() - 1] {
        let msg = refused(&bytes[..cut]);
        assert!(msg.contains("not a bkde factor file"), "{cut}: {msg}");
    }
    let mut flipped = bytes.clone();
    let at = bytes.len() - 100;
    flipped[at] ^= 1;
    assert!(refused(&flipped).contains("damaged"));
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(refused(&longer).contains("after its end"));
    // A header that says other than the values: refused by the matrix's checks.
    let mut other = file.clone();
    other.header.m += 1;
    let msg = refused(&other.to_bytes().unwrap());
    assert!(msg.contains("values for a"), "{msg}");
}

/// Every value that changes the rows makes a shard of another run: merging it is refused,
/// naming the key.
#[test]
fn shards_of_another_run_are_refused_naming_what_differs() {
    let first = shards_of(&base(), 2).remove(0);
    let second_of = |f: &dyn Fn(&mut EdmdConfig)| {
        let mut c = base();
        f(&mut c);
        let spec = ShardSpec::new(1, 2).unwrap();
        edmd_shard(&c, spec, &Env::new(&Cpu), None).unwrap()
    };
    let cases: Vec<(&str, Box<dyn Fn(&mut EdmdConfig)>)> = vec![
        (
            "system_options",
            Box::new(|c| c.system_options.damping = Some(0.1)),
        ),
        (
            "system_options",
            Box::new(|c| c.system_options.dt = Some(0.05)),
        ),
        ("integrator", Box::new(|c| c.substeps = Some(7))),
        (
            "sampler",
            Box::new(|c| {
                c.sampler = Sampler {
                    kind: SamplerKind::Sobol,
                    seed: 1,
                    shift: false,
                }
            }),
        ),
        (
            "samples",
            Box::new(|c| c.samples = SampleRequest::Raw(6_002)),
        ),
        ("halton_start", Box::new(|c| c.halton_start = 1)),
        (
            "dictionary",
            Box::new(|c| c.dictionary = DictionarySpec::Rbf(RbfSpec::halton(12))),
        ),
        ("solver", Box::new(|c| c.kde.solver = Solver::Gram)),
    ];
    for (key, change) in cases {
        let second = second_of(change.as_ref());
        let err =
            FactorFile::merge_all(vec![first.clone(), ("other".into(), second)]).expect_err(key);
        let msg = err.to_string();
        assert!(
            matches!(err, Error::Conflict { .. }) && msg.contains(key),
            "{key}: {msg}"
        );
    }
    // Another shard count, another bkde version.
    let spec = ShardSpec::new(2, 3).unwrap();
    let third = edmd_shard(&base(), spec, &Env::new(&Cpu), None).unwrap();
    let msg = FactorFile::merge_all(vec![first.clone(), ("third".into(), third)])
        .unwrap_err()
        .to_string();
    assert!(msg.contains("shards"), "{msg}");
    let mut older = shards_of(&base(), 2).remove(1);
    older.1.header.bkde_version = "0.0.1".into();
    let msg = FactorFile::merge_all(vec![first, older])
        .unwrap_err()
        .to_string();
    assert!(msg.contains("bkde_version"), "{msg}");
}

#[test]
fn overlapping_missing_and_incomplete_shards_are_refused() {
    let config = base();
    let files = shards_of(&config, 4);
    let pick = |ks: &[usize]| ks.iter().map(|&k| files[k].clone()).collect::<Vec<_>>();
    let msg = |r: bkde::Result<FactorFile>| r.unwrap_err().to_string();
    assert!(msg(FactorFile::merge_all(pick(&[0, 1, 1, 2, 3]))).contains("disjoint"));
    assert!(msg(FactorFile::merge_all(pick(&[0, 2, 3]))).contains("shard 2 of 4 missing"));
    assert!(msg(FactorFile::merge_all(vec![])).contains("no factor files"));
    // Shards 1-3 of 4 merge (a step of a larger merge), but are no run.
    let part = FactorFile::merge_all(pick(&[0, 1, 2])).unwrap();
    let err = merged(&config, &part, "part", 0.0).unwrap_err().to_string();
    assert!(err.contains("shard 4 missing"), "{err}");
    // Merging in steps gives what merging at once gives.
    let steps = FactorFile::merge_all(vec![("a".into(), part), files[3].clone()]).unwrap();
    let at_once = FactorFile::merge_all(pick(&[3, 2, 1, 0])).unwrap();
    assert_eq!(steps.header.rows, at_once.header.rows);
    // A complete merge checked against another configuration.
    let mut other = base();
    other.sampler.shift = true;
    let err = merged(&other, &at_once, "merged", 0.0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("sampler"), "{err}");
}

#[test]
fn runs_that_are_not_ranges_of_the_sampler_are_not_sharded() {
    let refused = |f: &dyn Fn(&mut EdmdConfig)| {
        let mut c = base();
        f(&mut c);
        shard_range(&c).unwrap_err().to_string()
    };
    assert!(refused(&|c| c.samples = SampleRequest::Accepted(1_000)).contains("--raw"));
    assert!(refused(&|c| c.fit_data = FitOn::Trajectories).contains("sampler"));
    assert!(refused(&|c| c.train.steps = 3).contains("--train-steps"));
    assert!(refused(&|c| c.replicates = 3).contains("replicates"));
    assert!(refused(&|c| c.samples = SampleRequest::Raw(0)).contains("zero"));
    assert_eq!(shard_range(&base()).unwrap(), 0..6_000);
}

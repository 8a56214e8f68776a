//! The samplers against what theory says of them: the randomised ones keep the structure
//! that gives QMC its rate (the stratification of the scrambled Halton coordinates, the
//! (0, m, 2)-net of Sobol's first two coordinates, which Owen's scrambling preserves), make
//! every point uniform, and give replicates whose standard error covers the true error of a
//! known integral about as often as a t-interval should; and replicates of a fit through
//! `bkde edmd`'s experiment report their spread.

use bkde::experiment::edmd::{self, EdmdConfig};
use bkde::experiment::target::TargetError;
use bkde::experiment::Env;
use bkde::sampling::qmc::PRIMES;
use bkde::sampling::{SampleRequest, Sampler, SamplerKind};
use bkde::system::SystemKind;

fn prepared(kind: SamplerKind, seed: u64, dim: usize) -> bkde::sampling::sampler::PreparedSampler {
    Sampler::new(kind, seed).prepare(dim).unwrap()
}

/// Random digit permutations map the intervals `[i/b^m, (i+1)/b^m)` onto themselves, so the
/// first `b^m` points of each coordinate still fall one in each.
#[test]
fn scrambled_halton_coordinates_stay_stratified() {
    for seed in [0, 1, 99] {
        let s = prepared(SamplerKind::ScrambledHalton, seed, 4);
        for (j, &b) in PRIMES[..4].iter().enumerate() {
            let b = u64::from(b);
            let m = if b < 5 { 6 } else { 3 };
            let n = b.pow(m);
            let pts = s.points(0, n as usize).unwrap();
            let mut seen = vec![false; n as usize];
            for row in pts.chunks(4) {
                let cell = (row[j] * n as f64).floor() as usize;
                assert!(
                    !seen[cell],
                    "seed {seed}, base {b}: two points in cell {cell}"
                );
                seen[cell] = true;
            }
        }
    }
}

/// Sobol's first two coordinates are a (0, m, 2)-net in base 2 for every m: the first 2^m
/// points put one point in each elementary box `2^-a x 2^-(m-a)`. Owen's nested scrambling
/// keeps it (it permutes elementary intervals onto elementary intervals).
#[test]
fn scrambled_sobol_keeps_the_net_property() {
    for seed in [0, 5] {
        let s = prepared(SamplerKind::Sobol, seed, 2);
        let m = 10u32;
        let n = 1usize << m;
        let pts = s.points(0, n).unwrap();
        for a in 0..=m {
            let (nx, ny) = (1usize << a, 1usize << (m - a));
            let mut seen = vec![false; n];
            for p in pts.chunks(2) {
                let cell = (p[0] * nx as f64) as usize * ny + (p[1] * ny as f64) as usize;
                assert!(
                    !seen[cell],
                    "seed {seed}, a = {a}: two points in box {cell}"
                );
                seen[cell] = true;
            }
        }
    }
}

/// Each randomisation makes a point uniform: over 4,000 seeds, a point's coordinates have
/// mean 1/2 and variance 1/12 within 5 standard errors (the mean's `sqrt(1/12 / R)`; the
/// variance's, `sqrt(1/180 / R)`).
#[test]
fn every_randomised_point_is_uniform() {
    let r = 4_000u64;
    for (kind, shift) in [
        (SamplerKind::ScrambledHalton, false),
        (SamplerKind::Sobol, false),
        (SamplerKind::Random, false),
        (SamplerKind::Halton, true),
    ] {
        for index in [0u64, 1, 12_345] {
            let mut sums = [0.0f64; 3];
            let mut squares = [0.0f64; 3];
            let mut x = [0.0; 3];
            for seed in 0..r {
                let mut s = Sampler::new(kind, seed);
                s.shift = shift;
                s.prepare(3).unwrap().point(index, &mut x).unwrap();
                for j in 0..3 {
                    sums[j] += x[j];
                    squares[j] += x[j] * x[j];
                }
            }
            for j in 0..3 {
                let mean = sums[j] / r as f64;
                let var = squares[j] / r as f64 - mean * mean;
                let tol_mean = 5.0 * (1.0 / 12.0 / r as f64).sqrt();
                let tol_var = 5.0 * (1.0 / 180.0 / r as f64).sqrt();
                assert!(
                    (mean - 0.5).abs() < tol_mean,
                    "{kind} {shift} i={index} j={j}: mean {mean}"
                );
                assert!(
                    (var - 1.0 / 12.0).abs() < tol_var,
                    "{kind} {shift} i={index} j={j}: var {var}"
                );
            }
        }
    }
}

/// `∫ Π_j 3 x_j^2 dx = 1` over the unit cube, estimated by R = 10 replicates of N = 1024
/// points, 200 times: `|mean - 1| <= 2.262 se` (the 95 % t-interval of 9 degrees of
/// freedom) should hold in about 95 % of the trials; at least 85 % and at most 100 % is
/// required (binomial: 200 trials at 95 % fall below 85 % with probability < 1e-6). And
/// randomised QMC is far more accurate than Monte Carlo on this smooth integrand.
#[test]
fn replicate_standard_errors_cover_the_true_error() {
    let (n, reps, trials, dim) = (1024usize, 10u64, 200u64, 3usize);
    let estimate = |kind: SamplerKind, seed: u64| -> f64 {
        let pts = prepared(kind, seed, dim).points(0, n).unwrap();
        pts.chunks(dim)
            .map(|p| p.iter().map(|x| 3.0 * x * x).product::<f64>())
            .sum::<f64>()
            / n as f64
    };
    let mut mse = Vec::new();
    for kind in [
        SamplerKind::ScrambledHalton,
        SamplerKind::Sobol,
        SamplerKind::Random,
    ] {
        let (mut covered, mut sq) = (0, 0.0);
        for t in 0..trials {
            let values: Vec<f64> = (0..reps).map(|r| estimate(kind, t * reps + r)).collect();
            let s = bkde::experiment::replicates::MeanSe::of(&values);
            if (s.mean - 1.0).abs() <= 2.262 * s.se {
                covered += 1;
            }
            sq += values.iter().map(|v| (v - 1.0).powi(2)).sum::<f64>();
        }
        let rate = covered as f64 / trials as f64;
        eprintln!(
            "{kind}: coverage {rate}, mse {:.3e}",
            sq / (trials * reps) as f64
        );
        assert!(
            rate >= 0.85,
            "{kind}: the standard error covered {rate} of the trials"
        );
        mse.push(sq / (trials * reps) as f64);
    }
    // Mean squared error of one estimate: both scrambled sequences at least 30x below plain
    // Monte Carlo at N = 1024 (theory: O(N^-2+) against O(N^-1)).
    assert!(
        mse[0] * 30.0 < mse[2],
        "scrambled Halton {} vs random {}",
        mse[0],
        mse[2]
    );
    assert!(
        mse[1] * 30.0 < mse[2],
        "Sobol {} vs random {}",
        mse[1],
        mse[2]
    );
}

/// `bkde edmd`'s replicates: R fits of one dictionary on R seeds, each row its own seed
/// and sample count, the spread of A small, the run's own numbers replicate 0's; an
/// unrandomised sampler is refused.
#[test]
fn edmd_replicates_report_their_spread() {
    let mut config = EdmdConfig::new(SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(6_000);
    config.dictionary =
        bkde::experiment::DictionarySpec::Rbf(bkde::experiment::RbfSpec::halton(20));
    config.validation = bkde::experiment::Validation::Seeded { count: 8, seed: 1 };
    config.steps = Some(20);
    config.sampler = Sampler::new(SamplerKind::Sobol, 4);
    config.replicates = 3;
    let run = edmd::run(&config, &Env::cpu()).unwrap();
    let r = run.replicates.as_ref().unwrap();
    assert_eq!(r.count, 3);
    let seeds: Vec<u64> = r.rows.iter().map(|row| row.seed).collect();
    assert_eq!(seeds, [4, 5, 6]);
    assert_eq!(r.rows[0].n_samples, run.n_samples);
    assert!(
        r.a_deviation.mean > 0.0 && r.a_deviation.mean < 0.2,
        "{:?}",
        r.a_deviation
    );
    let step1 = r
        .mae
        .iter()
        .find(|m| m.rollout == "reencode" && m.step == 1)
        .unwrap();
    assert!(step1.per_state.iter().all(|v| v.se > 0.0 && v.se < v.mean));
    // Replicate 0 is the run itself: the same fit as one run of that sampler.
    let mut single = config.clone();
    single.replicates = 1;
    assert_eq!(
        edmd::run(&single, &Env::cpu()).unwrap().model.a,
        run.model.a
    );

    config.sampler = Sampler::default();
    let err = edmd::run(&config, &Env::cpu()).unwrap_err();
    assert!(matches!(err, bkde::Error::Conflict { .. }), "{err}");
}

/// `--target-error`: an unreachable bound doubles every replicate's raw indices up to the
/// limit (8,000 → 16,000 → 32,000), says it was not reached, and the grown replicate 0 is
/// the fit of all its samples at once (the appended factor is the whole factor: `A` within
/// 100 cond(Z) ε, the solve's rounding, and the same rank); a loose bound stops at the first size; one replicate, a
/// bound of 0 and an unrandomised sampler are errors.
#[test]
fn a_target_error_doubles_the_samples_until_it_is_met() {
    let mut config = EdmdConfig::new(SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(8_000);
    config.dictionary =
        bkde::experiment::DictionarySpec::Rbf(bkde::experiment::RbfSpec::halton(20));
    config.validation = bkde::experiment::Validation::Seeded { count: 8, seed: 1 };
    config.steps = Some(10);
    config.sampler = Sampler::new(SamplerKind::Sobol, 2);
    config.replicates = 3;
    let mut target = TargetError::new(1e-12);
    target.max_raw = 32_000;
    config.target_error = Some(target);
    let run = edmd::run(&config, &Env::cpu()).unwrap();
    let report = run.target.as_ref().unwrap();
    assert!(!report.reached);
    let raw: Vec<u64> = report.stages.iter().map(|s| s.raw_count).collect();
    assert_eq!(raw, [8_000, 16_000, 32_000]);
    assert!(report.stages.iter().all(|s| s.value > 0.0 && s.value < 0.1));
    assert_eq!(run.raw_count, 32_000);
    assert_eq!(run.n_samples, report.chosen().n_samples);
    assert!(run.warnings().iter().any(|w| w.contains("not reached")));
    let rows = &run.replicates.as_ref().unwrap().rows;
    assert!(rows.iter().all(|r| r.n_samples > 16_000), "{rows:?}");

    let mut whole = config.clone();
    whole.replicates = 1;
    whole.target_error = None;
    whole.samples = SampleRequest::Raw(32_000);
    whole.kde.rcond = run.config.kde.rcond;
    let fresh = edmd::run(&whole, &Env::cpu()).unwrap();
    assert_eq!(fresh.n_samples, run.n_samples);
    // The two factors differ by rounding (a few ε); the solve amplifies that by up to the
    // condition number of the kept directions, cond(Z).
    let d = (&fresh.model.a - &run.model.a).norm() / fresh.model.a.norm();
    let kappa = fresh.model.diagnostics.cond_z;
    eprintln!("grown against whole: {d:e} (cond(Z) {kappa:e})");
    assert!(
        d < 100.0 * kappa * f64::EPSILON,
        "grown against whole: {d:e}, cond(Z) {kappa:e}"
    );
    assert_eq!(fresh.model.diagnostics.rank, run.model.diagnostics.rank);

    let mut loose = config.clone();
    loose.target_error = Some(TargetError::new(0.5));
    let run = edmd::run(&loose, &Env::cpu()).unwrap();
    let report = run.target.as_ref().unwrap();
    assert!(report.reached);
    assert_eq!(report.stages.len(), 1);
    assert_eq!(run.raw_count, 8_000);

    let (mut one, mut zero, mut plain) = (loose.clone(), loose.clone(), loose);
    one.replicates = 1;
    zero.target_error = Some(TargetError::new(0.0));
    plain.sampler = Sampler::default();
    for bad in [one, zero, plain] {
        assert!(edmd::run(&bad, &Env::cpu()).is_err());
    }
}

/// The sampler reaches the run configurations (`--set sampler.kind=...`; a default
/// configuration writes no `sampler` key, so old ones read and write the same) and the
/// pairs over state × input: their states are the autonomous sampling's, their inputs the
/// further coordinates of the same points.
#[test]
fn run_configurations_and_input_pairs_take_the_sampler() {
    use bkde::config::{Preset, RunConfig};
    let sets = [
        "sampler.kind=sobol".to_string(),
        "sampler.seed=3".to_string(),
    ];
    let c = RunConfig::resolve(Preset::PendulumQuick, None, &sets).unwrap();
    assert_eq!(c.sampler, Sampler::new(SamplerKind::Sobol, 3));
    assert!(c.to_toml().unwrap().contains("[sampler]"));
    let plain = RunConfig::resolve(Preset::PendulumQuick, None, &[]).unwrap();
    assert!(!plain.to_toml().unwrap().contains("sampler"));
    let bad = ["sampler.kind=latin".to_string()];
    assert!(RunConfig::resolve(Preset::PendulumQuick, None, &bad).is_err());

    let sys = SystemKind::Pendulum.build(Default::default()).unwrap();
    let s = Sampler::new(SamplerKind::ScrambledHalton, 9);
    let request = SampleRequest::Raw(3_000);
    let (x, u, idx, _) =
        bkde::control::sample_with(&bkde::Cpu, sys.as_ref(), &s, request, 0).unwrap();
    let set =
        bkde::sampling::sample_with(&bkde::Cpu, sys.as_ref(), &s, request, 0, &|_| {}).unwrap();
    assert_eq!((x, idx), (set.states, set.indices));
    let b = sys.input_bounds()[0];
    assert!(u.iter().all(|v| b.contains(*v)));
    let (_, u_halton, _, _) = bkde::control::sample(&bkde::Cpu, sys.as_ref(), request, 0).unwrap();
    assert_ne!(u, u_halton);
}

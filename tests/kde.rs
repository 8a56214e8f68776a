//! KDE: Gram matrices, the relative-cut-off solve, exact recovery of a linear system,
//! QMC convergence.

mod common;

use bkde::data::training_pairs;
use bkde::kde::{gram_cpu, gram_lifted_cpu, solve, KdeOptions};
use bkde::qmc::Halton;
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Pendulum, PendulumParams, System};
use bkde::{Cpu, Error, Integrator, RbfDictionary, RbfWidth, StateObservables};
use common::{max_abs_diff, LinearOscillator};
use nalgebra::{DMatrix, SymmetricEigen};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn gram_of_two_pairs_matches_the_hand_computation() {
    let obs = StateObservables { dim: 2 };
    let x = [1.0, 2.0, 3.0, 4.0];
    let fx = [0.0, 1.0, 1.0, 0.0];
    let g = gram_cpu(&obs, &x, &fx).unwrap();
    // R = ([1 2; 2 4] + [9 12; 12 16]) / 2, Q = ([0 0; 1 2] + [3 4; 0 0]) / 2.
    assert_eq!(g.r, DMatrix::from_row_slice(2, 2, &[5.0, 7.0, 7.0, 10.0]));
    assert_eq!(g.q, DMatrix::from_row_slice(2, 2, &[1.5, 2.0, 0.5, 1.0]));
    assert_eq!(g.n, 2);
}

#[test]
fn kde_recovers_a_linear_map_exactly_with_linear_observables() {
    // F(x) = M x (RK4 of a linear ODE is linear), so Q = M R and A = Q R^+ = M.
    let sys = LinearOscillator::new();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(5_000), 1, &|_| {}).unwrap();
    let integ = Integrator::new(4).unwrap();
    let pairs = training_pairs(&Cpu, &sys, &integ, &set).unwrap();
    let g = gram_cpu(&StateObservables { dim: 2 }, &pairs.x, &pairs.fx).unwrap();
    let model = solve(&g, KdeOptions::default()).unwrap();
    let cols = integ.flow_map(&sys, &[1.0, 0.0, 0.0, 1.0]).unwrap();
    let m = DMatrix::from_column_slice(2, 2, &cols);
    // cond(R) ~ 4 here, so A carries only a few roundings of relative error.
    assert!(
        max_abs_diff(model.a.as_slice(), m.as_slice()) < 1e-13,
        "{} vs {m}",
        model.a
    );
    assert_eq!(model.diagnostics.rank, 2);
    let radius = model.diagnostics.spectral_radius;
    // The exact eigenvalues of exp(L dt) have modulus exp(-b dt / 2).
    assert!(
        (radius - (-sys.b * sys.dt / 2.0).exp()).abs() < 1e-6,
        "{radius}"
    );
}

#[test]
fn kde_with_rbfs_keeps_the_state_rows_of_a_linear_system_exact() {
    // The state is among the observables, so the state rows of A z reproduce F exactly
    // whatever the other observables; the one-step state prediction is exact.
    let sys = LinearOscillator::new();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(4_000), 1, &|_| {}).unwrap();
    let integ = Integrator::new(4).unwrap();
    let pairs = training_pairs(&Cpu, &sys, &integ, &set).unwrap();
    let dict = RbfDictionary::halton(&sys, 10, RbfWidth::Absolute(0.3)).unwrap();
    let g = gram_cpu(&dict, &pairs.x, &pairs.fx).unwrap();
    let model = solve(&g, KdeOptions { rcond: 0.0 }).unwrap();
    let x0 = [0.3, -0.4];
    let pred = bkde::eval::predict(&model.a, &dict, &x0, 1, bkde::eval::Rollout::Reencode).unwrap();
    let truth = integ.flow_map(&sys, &x0).unwrap();
    // cond(R) ~1e6 for these RBFs: relative accuracy ~1e-10 on the state rows.
    assert!(max_abs_diff(pred.state(0, 1), &truth) < 1e-8);
}

fn random_gram_is_symmetric_psd(seed: u64, n: usize, sigma: f64) {
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let dict = RbfDictionary::halton(&sys, 12, RbfWidth::Absolute(sigma)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-3.0..3.0)).collect();
    let fx: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-3.0..3.0)).collect();
    let g = gram_cpu(&dict, &x, &fx).unwrap();
    assert_eq!(g.r, g.r.transpose(), "R must be exactly symmetric");
    let eig = SymmetricEigen::new(g.r.clone());
    let lmax = eig.eigenvalues.max();
    // Eigenvalues of a PSD matrix computed in f64: >= -m eps lambda_max.
    assert!(
        eig.eigenvalues.min() >= -14.0 * f64::EPSILON * lmax,
        "{}",
        eig.eigenvalues
    );
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, cases: 32, ..ProptestConfig::default() })]
    #[test]
    fn gram_r_is_symmetric_positive_semidefinite(seed in any::<u64>(), n in 1usize..3000, sigma in 0.05f64..1.0) {
        random_gram_is_symmetric_psd(seed, n, sigma);
    }
}

#[test]
fn chunked_parallel_gram_equals_a_direct_sum() {
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let dict = RbfDictionary::halton(&sys, 7, RbfWidth::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(5_000), 0, &|_| {}).unwrap();
    let fx: Vec<f64> = set.states.iter().map(|v| 0.9 * v).collect();
    let g = gram_cpu(&dict, &set.states, &fx).unwrap();
    let m = 9;
    let (mut r, mut q) = (DMatrix::<f64>::zeros(m, m), DMatrix::<f64>::zeros(m, m));
    let (mut z, mut zf) = (vec![0.0; m], vec![0.0; m]);
    for (x, y) in set.states.chunks_exact(2).zip(fx.chunks_exact(2)) {
        bkde::Observables::lift(&dict, x, &mut z);
        bkde::Observables::lift(&dict, y, &mut zf);
        for i in 0..m {
            for j in 0..m {
                r[(i, j)] += z[i] * z[j];
                q[(i, j)] += zf[i] * z[j];
            }
        }
    }
    let n = set.len() as f64;
    // Different summation orders of N ~ 3e3 terms of size <= 10: ~1e-13 absolute.
    assert!(max_abs_diff((r / n).as_slice(), g.r.as_slice()) < 1e-12);
    assert!(max_abs_diff((q / n).as_slice(), g.q.as_slice()) < 1e-12);
}

#[test]
fn the_gram_of_lifted_rows_is_the_gram_of_the_states() {
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let dict = RbfDictionary::halton(&sys, 30, RbfWidth::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(8_000), 0, &|_| {}).unwrap();
    let fx: Vec<f64> = set.states.iter().map(|v| 0.9 * v).collect();
    let m = bkde::Observables::dim(&dict);
    let (mut z, mut zf) = (vec![0.0; set.len() * m], vec![0.0; set.len() * m]);
    bkde::Observables::lift_batch(&dict, &set.states, &mut z).unwrap();
    bkde::Observables::lift_batch(&dict, &fx, &mut zf).unwrap();
    let a = gram_cpu(&dict, &set.states, &fx).unwrap();
    let b = gram_lifted_cpu(m, &z, &zf).unwrap();
    assert_eq!(b.n, a.n);
    // Same products in the same chunks; only rayon's reduction order may differ.
    assert!(max_abs_diff(a.r.as_slice(), b.r.as_slice()) < 1e-13);
    assert!(max_abs_diff(a.q.as_slice(), b.q.as_slice()) < 1e-13);
    assert!(matches!(
        gram_lifted_cpu(m, &[], &[]),
        Err(Error::EmptySampleSet(_))
    ));
    assert!(matches!(
        gram_lifted_cpu(m, &z[..m], &zf[..m - 1]),
        Err(Error::Dimension(_))
    ));
    let mut bad = z[..m].to_vec();
    bad[3] = f64::NAN;
    assert!(matches!(
        gram_lifted_cpu(m, &bad, &zf[..m]),
        Err(Error::NonFinite { .. })
    ));
}

#[test]
fn rcond_cuts_directions_relative_to_the_largest_eigenvalue() {
    // R = diag(1, 1e-6, 1e-14): rcond 1e-12 keeps two directions, 1e-3 keeps one.
    let r = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1.0, 1e-6, 1e-14]));
    let q = r.clone() * 0.5;
    let g = bkde::Gram::from_sums(r * 10.0, q * 10.0, 10).unwrap();
    let m = solve(&g, KdeOptions { rcond: 1e-12 }).unwrap();
    assert_eq!(m.diagnostics.rank, 2);
    assert!((m.diagnostics.cond_r - 1e14).abs() < 1e2);
    assert_eq!(
        solve(&g, KdeOptions { rcond: 1e-3 })
            .unwrap()
            .diagnostics
            .rank,
        1
    );
    assert_eq!(
        solve(&g, KdeOptions { rcond: 0.0 })
            .unwrap()
            .diagnostics
            .rank,
        3
    );
    for bad in [-1e-3, 1.0, 2.0, f64::NAN] {
        let err = solve(&g, KdeOptions { rcond: bad }).unwrap_err();
        assert!(
            matches!(err, Error::InvalidParameter { name: "rcond", .. }),
            "{err}"
        );
    }
}

#[test]
fn empty_and_mismatched_gram_inputs_are_errors() {
    let obs = StateObservables { dim: 2 };
    assert!(matches!(
        gram_cpu(&obs, &[], &[]),
        Err(Error::EmptySampleSet(_))
    ));
    assert!(matches!(
        gram_cpu(&obs, &[1.0, 2.0], &[1.0]),
        Err(Error::Dimension(_))
    ));
    assert!(matches!(
        gram_cpu(&obs, &[1.0, f64::INFINITY], &[1.0, 2.0]),
        Err(Error::NonFinite { .. })
    ));
}

/// Box mean of `cos(θ) θ̇²` over the pendulum box: `(sin 3.1 / 3.1) (w² / 3)`, `w² = 2 H_max`.
fn qmc_integrand_exact() -> f64 {
    let h_max = 9.81 * (1.0 - 3.1f64.cos());
    (3.1f64.sin() / 3.1) * (2.0 * h_max / 3.0)
}

#[test]
fn qmc_error_falls_clearly_faster_than_monte_carlo() {
    let exact = qmc_integrand_exact();
    assert!((exact - 0.175_367_703_073_2).abs() < 1e-12, "{exact}");
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let b = sys.bounds().to_vec();
    let f = |u: &[f64]| {
        let th = b[0].lo + b[0].width() * u[0];
        let td = b[1].lo + b[1].width() * u[1];
        th.cos() * td * td
    };
    let halton = Halton::new(2).unwrap();
    // N = 6^k = 2^k 3^k: both radical inverses complete whole strata there.
    let sizes = [1_296usize, 7_776, 46_656, 279_936, 1_679_616];
    let qmc: Vec<f64> = sizes
        .iter()
        .map(|&n| {
            let pts = halton.points(0, n).unwrap();
            (pts.chunks_exact(2).map(f).sum::<f64>() / n as f64 - exact).abs()
        })
        .collect();
    // Monte Carlo: RMS error over 8 seeded repetitions.
    let mc: Vec<f64> = sizes
        .iter()
        .map(|&n| {
            let ms: f64 = (0..8u64)
                .map(|seed| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let mean = (0..n)
                        .map(|_| f(&[rng.random(), rng.random()]))
                        .sum::<f64>()
                        / n as f64;
                    (mean - exact).powi(2)
                })
                .sum::<f64>()
                / 8.0;
            ms.sqrt()
        })
        .collect();
    // Least-squares slope of log error against log N.
    let slope = |e: &[f64]| {
        let pts: Vec<(f64, f64)> = sizes
            .iter()
            .zip(e)
            .map(|(&n, &v)| ((n as f64).ln(), v.ln()))
            .collect();
        let k = pts.len() as f64;
        let (mx, my) = (
            pts.iter().map(|p| p.0).sum::<f64>() / k,
            pts.iter().map(|p| p.1).sum::<f64>() / k,
        );
        pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
            / pts.iter().map(|p| (p.0 - mx).powi(2)).sum::<f64>()
    };
    let (s_qmc, s_mc) = (slope(&qmc), slope(&mc));
    // Theory: QMC ~ N^-1 (up to log factors), MC ~ N^-1/2.
    eprintln!("QMC {qmc:?} slope {s_qmc}; MC {mc:?} slope {s_mc}");
    assert!(s_qmc < -0.8, "QMC slope {s_qmc} (errors {qmc:?})");
    assert!(
        (-0.7..-0.3).contains(&s_mc),
        "MC slope {s_mc} (errors {mc:?})"
    );
    assert!(qmc[4] * 20.0 < mc[4], "QMC {qmc:?} vs MC {mc:?}");
}

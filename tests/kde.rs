//! KDE: Gram matrices, the streamed QR factor, both solvers (exact recovery of linear
//! systems, the conditioning gap between them, cut-offs), QMC convergence.

mod common;

use bkde::backend::cpu::{gram as gram_cpu, gram_lifted as gram_lifted_cpu};
use bkde::backend::reduce;
use bkde::data::training_pairs;
use bkde::kde::{
    merge_plan, solve, Decomposition, Factor, KdeOptions, Partial, QrReducer, Reduced, Solver, Sums,
};
use bkde::sampling::qmc::Halton;
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Pendulum, PendulumParams, System};
use bkde::{Cpu, Error, Integrator, Observables, RbfDictionary, RbfWidth, StateObservables};
use common::{max_abs_diff, scaled_pairs, LinearOscillator, Monomials};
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
    let obs = StateObservables { dim: 2 };
    let factor = reduce(&Cpu, &obs, Solver::Qr, &pairs.x, &pairs.fx).unwrap();
    let cols = integ.flow_map(&sys, &[1.0, 0.0, 0.0, 1.0]).unwrap();
    let m = DMatrix::from_column_slice(2, 2, &cols);
    for solver in [Solver::Qr, Solver::Gram] {
        let model = solve(&factor, KdeOptions::new(solver)).unwrap();
        // cond(Z) ~ 2 here, so A carries only a few roundings of relative error.
        assert!(
            max_abs_diff(model.a.as_slice(), m.as_slice()) < 1e-13,
            "{solver}: {} vs {m}",
            model.a
        );
        assert_eq!(model.diagnostics.rank, 2);
        // The map is exact: the training error is rounding only.
        assert!(
            model.diagnostics.train.loss < 1e-28,
            "{:?}",
            model.diagnostics.train
        );
        let radius = model.diagnostics.spectral_radius;
        // The exact eigenvalues of exp(L dt) have modulus exp(-b dt / 2).
        assert!(
            (radius - (-sys.b * sys.dt / 2.0).exp()).abs() < 1e-6,
            "{radius}"
        );
    }
}

/// The Koopman matrix of `x -> 0.9 x` on monomials of degree 1..=10 is exactly
/// `diag(0.9^k)`. On `x in [0.2, 1.2]` their lifted data has cond(Z) ≈ 5e7 (measured;
/// NumPy's SVD agrees), so cond(R) ≈ 3e15: the normal equations lose all 16 digits and
/// the QR solve keeps about 8 (first-order bound cond(Z) ε ≈ 1e-8 for a consistent
/// system; measured 4e-10).
#[test]
fn qr_recovers_an_ill_conditioned_linear_map_where_the_normal_equations_cannot() {
    let obs = Monomials { degree: 10 };
    let (x, fx) = scaled_pairs(5_000, 0.2, 1.2, 0.9);
    let exact = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        10,
        (1..=10).map(|k| 0.9f64.powi(k)),
    ));
    let factor = reduce(&Cpu, &obs, Solver::Qr, &x, &fx).unwrap();
    let rel = |a: &DMatrix<f64>| (a - &exact).norm() / exact.norm();
    let qr = solve(&factor, KdeOptions::new(Solver::Qr)).unwrap();
    let d = &qr.diagnostics;
    assert!((1e7..3e8).contains(&d.cond_z), "cond(Z) {:e}", d.cond_z);
    assert_eq!(d.rank, 10, "the QR solve keeps every direction");
    assert!(rel(&qr.a) <= 1e-8, "qr: relative error {:e}", rel(&qr.a));
    for rcond in [None, Some(0.0)] {
        let gram = solve(
            &factor,
            KdeOptions {
                solver: Solver::Gram,
                rcond,
            },
        )
        .unwrap();
        // The gap is why the QR solver exists: here more than 1e5 times.
        assert!(
            rel(&gram.a) > 1e5 * rel(&qr.a).max(1e-15),
            "gram ({rcond:?}) {:e} vs qr {:e}",
            rel(&gram.a),
            rel(&qr.a)
        );
    }
}

/// `z = [x, x², x² + δ x³]`: the third column is the second plus a direction of relative
/// size ~1e-12, far below `N ε`, yet exactly what the map needs. Under `x -> 0.9 x`,
/// `z'_3 = 0.81 x² + 0.729 δ x³ = 0.081 z_2 + 0.729 z_3`, so `A` is known exactly.
struct NearlyDependent {
    delta: f64,
}

impl Observables for NearlyDependent {
    fn state_dim(&self) -> usize {
        1
    }
    fn dim(&self) -> usize {
        3
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        let x = x[0];
        z.copy_from_slice(&[x, x * x, x * x + self.delta * x * x * x]);
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "nearly dependent", "delta": self.delta })
    }
}

/// The streamed QR keeps a direction far below `N ε` of σ_max(Z) (here ~6e-13 of the
/// column it sits in, over 20,000 rows in five leaves and their merges), so the solve with
/// no cut-off finds it and recovers `A` to the first-order bound cond(Z) ε ≈ 1e-3
/// (cond(Z) ≈ 4e12; measured 1.9e-5, and 2.8e-4 with faer's QR in place of bkde's).
#[test]
fn the_streamed_qr_keeps_directions_far_below_n_eps() {
    let obs = NearlyDependent { delta: 1e-11 };
    let (x, fx) = scaled_pairs(20_000, 0.2, 1.2, 0.9);
    let (mut z, mut zf) = (vec![0.0; x.len() * 3], vec![0.0; x.len() * 3]);
    obs.lift_batch(&x, &mut z).unwrap();
    obs.lift_batch(&fx, &mut zf).unwrap();
    let factor = streamed(3, &z, &zf, 4096, 3_000, 2);
    let t = factor.t();
    assert!(t[(2, 2)].abs() > 1e-13, "T[2,2] = {:e}", t[(2, 2)]);
    let fit = solve(
        &factor,
        KdeOptions {
            solver: Solver::Qr,
            rcond: Some(0.0),
        },
    )
    .unwrap();
    let d = &fit.diagnostics;
    assert_eq!(
        d.rank, 3,
        "every direction of Z kept (cond(Z) {:e})",
        d.cond_z
    );
    let exact = DMatrix::from_row_slice(3, 3, &[0.9, 0.0, 0.0, 0.0, 0.81, 0.0, 0.0, 0.081, 0.729]);
    // First-order bound on the coefficients: cond(Z) ε ≈ 1e-4 (measured ~1e-5).
    let err = (&fit.a - &exact).amax();
    assert!(
        err < 1e-3,
        "A differs from the exact map by {err:e}:\n{}",
        fit.a
    );
}

/// The pendulum's Table I pairs (51,558) on 100 Gaussian RBFs at 4x spacing: cond(Z) ≈
/// 1.7e15, 29 singular values below the default cut `N ε`. The least-squares solution with
/// no cut-off keeps all 102 directions and fits its own data better than the truncated
/// one (measured: state MSE 4.5e-15 against 3.5e-12 at rank 73; NumPy's SVD of the same
/// rows: 4.6e-15). With faer's QR, whose panels drop columns with a remaining norm
/// below `16 · rows · ε` of their norm, `T` came out with four zeros on its diagonal,
/// rank 98 at no cut-off, and a state MSE of 3e-8, worse than the truncated solve.
#[test]
fn with_no_cut_off_the_solve_keeps_every_direction_of_an_rbf_dictionary() {
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let rbf = RbfDictionary::halton(&sys, 100, RbfWidth::Spacing(4.0)).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    let fx = Integrator::new(20)
        .unwrap()
        .flow_map(&sys, &set.states)
        .unwrap();
    let factor = reduce(&Cpu, &rbf, Solver::Qr, &set.states, &fx).unwrap();
    let dec = Decomposition::new(&factor, Solver::Qr).unwrap();
    let exact = dec.solve(0.0).unwrap();
    let cut = dec
        .solve(KdeOptions::new(Solver::Qr).cutoff(set.len(), rbf.dim()))
        .unwrap();
    let (e, c) = (&exact.diagnostics, &cut.diagnostics);
    assert!(
        e.sigma_min > 0.0,
        "T is singular: a direction of Z was lost"
    );
    assert_eq!(e.rank, rbf.dim());
    assert!(
        c.rank < e.rank,
        "the default cut keeps {} of {}",
        c.rank,
        e.rank
    );
    assert!(
        e.train.state_mse < 0.01 * c.train.state_mse,
        "no cut-off {:e} vs the default cut {:e}",
        e.train.state_mse,
        c.train.state_mse
    );
}

#[test]
fn on_a_well_conditioned_problem_both_solvers_agree() {
    // Monomials of degree 3 on [-1, 1]: cond(Z) ≈ 5, cond(R) ≈ 30.
    let obs = Monomials { degree: 3 };
    let (x, _) = scaled_pairs(4_000, -1.0, 1.0, 1.0);
    let fx: Vec<f64> = x.iter().map(|v| (1.3 * v).sin()).collect();
    let factor = reduce(&Cpu, &obs, Solver::Qr, &x, &fx).unwrap();
    let qr = solve(&factor, KdeOptions::new(Solver::Qr)).unwrap();
    let gram = solve(&factor, KdeOptions::new(Solver::Gram)).unwrap();
    let rel = (&qr.a - &gram.a).norm() / qr.a.norm();
    assert!(rel <= 1e-10, "solvers differ by {rel:e}");
    assert!(qr.diagnostics.cond_z < 20.0, "{:e}", qr.diagnostics.cond_z);
    assert_eq!(qr.diagnostics.rank, 3);
    assert_eq!(gram.diagnostics.rank, 3);
    // Both are the least-squares A: the same training error.
    let (a, b) = (qr.diagnostics.train.loss, gram.diagnostics.train.loss);
    assert!((a - b).abs() <= 1e-10 * a, "{a:e} vs {b:e}");
}

/// Lifted rows of 10 RBFs (σ = 1× spacing) on pendulum states (cond(Z) ≈ 1e3: well conditioned, so two QR
/// implementations agree to a few roundings).
fn rbf_rows(n: usize) -> (usize, Vec<f64>, Vec<f64>) {
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let rbf = RbfDictionary::halton(&sys, 10, RbfWidth::Spacing(1.0)).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(n as u64), 0, &|_| {}).unwrap();
    let fx = Integrator::new(20)
        .unwrap()
        .flow_map(&sys, &set.states)
        .unwrap();
    let m = rbf.dim();
    let (mut z, mut zf) = (vec![0.0; n * m], vec![0.0; n * m]);
    rbf.lift_batch(&set.states, &mut z).unwrap();
    rbf.lift_batch(&fx, &mut zf).unwrap();
    (m, z, zf)
}

/// The factor of rows pushed in chunks of `chunk` rows, on a pool of `threads`.
fn streamed(m: usize, z: &[f64], zf: &[f64], block: usize, chunk: usize, threads: usize) -> Factor {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut r = QrReducer::new(m, 2, block).unwrap();
        for (a, b) in z.chunks(chunk * m).zip(zf.chunks(chunk * m)) {
            r.push(a, b).unwrap();
        }
        r.finish().unwrap()
    })
}

#[test]
fn the_streamed_qr_is_bit_identical_for_any_thread_count_and_chunking() {
    let n = 20_000;
    let (m, z, zf) = rbf_rows(n);
    // A one-shot dense Householder QR of the same 20,000 x 24 rows (nalgebra's).
    let rows = DMatrix::from_fn(n, 2 * m, |i, j| {
        if j < m {
            z[i * m + j]
        } else {
            zf[i * m + j - m]
        }
    });
    let dense = rows.qr().r() / (n as f64).sqrt();
    for block in [256, 4096] {
        let reference = streamed(m, &z, &zf, block, n, 1);
        for (threads, chunk) in [(2, n), (8, n), (1, 777), (8, 5_000), (2, 1)] {
            let other = streamed(m, &z, &zf, block, chunk, threads);
            assert_eq!(
                other.matrix().as_slice(),
                reference.matrix().as_slice(),
                "block {block}, {threads} threads, chunks of {chunk}: not bit-identical"
            );
        }
        let a = solve(&reference, KdeOptions::default()).unwrap().a;
        assert_eq!(
            a,
            solve(&streamed(m, &z, &zf, block, 999, 8), KdeOptions::default())
                .unwrap()
                .a
        );
        // The same factor as the dense QR up to the signs of its rows: relative 1e-12
        // (backward-stable QRs of rows with cond ≈ 1e3 agree to ~cond ε).
        let f = reference.matrix();
        let scale = f.norm();
        for i in 0..2 * m {
            let sign = f[(i, i)].signum() * dense[(i, i)].signum();
            for j in 0..2 * m {
                let d = (f[(i, j)] - sign * dense[(i, j)]).abs();
                assert!(d <= 1e-12 * scale, "block {block} ({i}, {j}): {d:e}");
            }
        }
    }
}

#[test]
fn the_factor_gives_the_exact_training_error_of_any_matrix() {
    let n = 6_000;
    let (m, z, zf) = rbf_rows(n);
    let factor = streamed(m, &z, &zf, 512, n, 2);
    // Any A: the factor's per-row error against the direct sum over the rows.
    let a = DMatrix::from_fn(m, m, |i, j| ((i * 31 + j * 7) % 17) as f64 / 17.0 - 0.4);
    let res = factor.residuals(&a).unwrap();
    let zt = DMatrix::from_column_slice(m, n, &z);
    let zft = DMatrix::from_column_slice(m, n, &zf);
    let err = &a * zt - zft;
    for (j, r) in res.iter().enumerate() {
        let direct = err.row(j).norm_squared() / n as f64;
        assert!(
            (r - direct).abs() <= 1e-12 * direct.max(1e-300),
            "row {j}: {r:e} vs {direct:e}"
        );
    }
    // The Gram matrices from the factor are the summed ones.
    let g = factor.gram().unwrap();
    let sums = gram_lifted_cpu(m, &z, &zf).unwrap();
    assert!((&g.r - &sums.r).amax() < 1e-13 * sums.r.amax());
    assert!((&g.q - &sums.q).amax() < 1e-13 * sums.q.amax());
}

#[test]
fn bad_input_to_the_solve_is_a_clear_error() {
    let m = 3;
    let mut r = QrReducer::new(m, 1, 64).unwrap();
    let mut z = vec![1.0; 2 * m];
    z[4] = f64::NAN;
    assert!(matches!(
        r.push(&z, &[0.0; 6]),
        Err(Error::NonFinite { .. })
    ));
    assert!(matches!(
        r.push(&[1.0; 6], &[1.0; 5]),
        Err(Error::Shape { .. })
    ));
    // No rows at all.
    assert!(matches!(
        QrReducer::new(m, 1, 64).unwrap().finish(),
        Err(Error::EmptySampleSet(_))
    ));
    assert!(matches!(
        QrReducer::new(m, 1, 0),
        Err(Error::InvalidParameter { .. })
    ));
    // Rows that are all zero: nothing to fit.
    let mut r = QrReducer::new(m, 1, 64).unwrap();
    r.push(&[0.0; 30], &[0.0; 30]).unwrap();
    let zero = r.finish().unwrap();
    for solver in [Solver::Qr, Solver::Gram] {
        let err = solve(&zero, KdeOptions::new(solver)).unwrap_err();
        assert!(matches!(err, Error::LinearAlgebra(_)), "{err}");
        assert!(err.to_string().contains("zero"), "{err}");
    }
    // A cut-off outside [0, 1).
    let (x, fx) = scaled_pairs(100, -1.0, 1.0, 0.5);
    let factor = reduce(&Cpu, &Monomials { degree: 3 }, Solver::Qr, &x, &fx).unwrap();
    for bad in [-1e-3, 1.0, 2.0, f64::NAN, f64::INFINITY] {
        for solver in [Solver::Qr, Solver::Gram] {
            let err = solve(
                &factor,
                KdeOptions {
                    solver,
                    rcond: Some(bad),
                },
            )
            .unwrap_err();
            assert!(
                matches!(err, Error::InvalidParameter { name: "rcond", .. }),
                "{err}"
            );
        }
    }
    // A factor that is not triangular, or of the wrong shape, is refused.
    assert!(Factor::from_matrix(DMatrix::from_element(6, 6, 1.0), 3, 1, 10).is_err());
    assert!(Factor::from_matrix(DMatrix::zeros(5, 5), 3, 1, 10).is_err());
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
    let factor = reduce(&Cpu, &dict, Solver::Qr, &pairs.x, &pairs.fx).unwrap();
    let model = solve(&factor, KdeOptions::default()).unwrap();
    let x0 = [0.3, -0.4];
    let pred = bkde::fit::eval::predict(
        bkde::fit::eval::Model::autonomous(&model.a),
        &dict,
        &x0,
        1,
        bkde::fit::eval::Rollout::Reencode,
    )
    .unwrap();
    let truth = integ.flow_map(&sys, &x0).unwrap();
    // cond(Z) ~1e3 for these RBFs: relative accuracy ~1e-13 on the state rows.
    assert!(max_abs_diff(pred.state(0, 1), &truth) < 1e-11);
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
        Err(Error::Shape { .. })
    ));
    let mut bad = z[..m].to_vec();
    bad[3] = f64::NAN;
    assert!(matches!(
        gram_lifted_cpu(m, &bad, &zf[..m]),
        Err(Error::NonFinite { .. })
    ));
}

#[test]
fn rcond_cuts_singular_values_for_qr_and_eigenvalues_for_gram() {
    // T = diag(1, 1e-3, 1e-7), C = T / 2, S = I: σ(Z) = (1, 1e-3, 1e-7), λ(R) = σ².
    let mut f = DMatrix::<f64>::zeros(6, 6);
    for (i, s) in [1.0, 1e-3, 1e-7].into_iter().enumerate() {
        f[(i, i)] = s;
        f[(i, i + 3)] = 0.5 * s;
        f[(i + 3, i + 3)] = 1.0;
    }
    let factor = Factor::from_matrix(f, 3, 1, 10).unwrap();
    let rank = |solver, rcond: f64| {
        solve(
            &factor,
            KdeOptions {
                solver,
                rcond: Some(rcond),
            },
        )
        .unwrap()
        .diagnostics
        .rank
    };
    // QR: on σ (1e-7 < 1e-6 is cut, kept at 1e-8).
    assert_eq!(rank(Solver::Qr, 1e-6), 2);
    assert_eq!(rank(Solver::Qr, 1e-8), 3);
    assert_eq!(rank(Solver::Qr, 1e-2), 1);
    // Gram: on λ = σ² (1e-14 < 1e-12 is cut; 1e-6 > 1e-12 kept).
    assert_eq!(rank(Solver::Gram, 1e-12), 2);
    assert_eq!(rank(Solver::Gram, 1e-15), 3);
    assert_eq!(rank(Solver::Gram, 1e-3), 1);
    let k = solve(
        &factor,
        KdeOptions {
            solver: Solver::Qr,
            rcond: Some(0.0),
        },
    )
    .unwrap();
    assert!(
        (k.diagnostics.cond_z - 1e7).abs() < 1e-2,
        "{}",
        k.diagnostics.cond_z
    );
    assert_eq!(k.singular_values.len(), 3);
    // A = Cᵀ T⁻ᵀ = 0.5 I exactly: the error per row is |s_j|² = 1 (S = I).
    assert!(
        (k.a[(1, 1)] - 0.5).abs() < 1e-12 && k.a[(0, 1)].abs() < 1e-12,
        "{}",
        k.a
    );
    assert!((k.diagnostics.train.loss - 1.0).abs() < 1e-12);
    // A sweep over cut-offs reuses one decomposition and agrees with single solves.
    let dec = Decomposition::new(&factor, Solver::Qr).unwrap();
    assert_eq!(
        dec.solve(1e-6).unwrap().a,
        solve(
            &factor,
            KdeOptions {
                solver: Solver::Qr,
                rcond: Some(1e-6)
            }
        )
        .unwrap()
        .a
    );
    // The defaults: max(N, m) ε for QR, 1e-12 for Gram.
    assert_eq!(
        KdeOptions::new(Solver::Qr).cutoff(51_558, 102),
        51_558.0 * f64::EPSILON
    );
    assert_eq!(KdeOptions::new(Solver::Gram).cutoff(51_558, 102), 1e-12);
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
        Err(Error::Shape { .. })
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

/// Why the GPU path reduces the rows in f64 on the host: the exact least-squares `A` of
/// rows rounded to f32 (as a GPU lifts them) is far from the exact one at the condition
/// numbers of these dictionaries. Pendulum, 100 RBFs at σ = 3× spacing (cond(Z) ~1e12),
/// 12,890 QMC pairs: rounding only `z(x)` to f32 costs a factor of several in validation
/// MAE (measured ×12 here, ×9 in NumPy on the paper's 51,558 pairs), while rounding the
/// successors `z(F(x))` costs nothing measurable (a perturbation of the targets moves
/// the fitted predictions by at most its own size).
#[test]
fn f32_rounded_inputs_spoil_the_exact_solve_but_f32_targets_do_not() {
    use bkde::experiment::{evaluate, validation_truth, MethodKind, Setup, Truth, Validation};
    let setup = Setup::new(bkde::SystemKind::Pendulum, Default::default(), None).unwrap();
    let sys = setup.sys.as_ref();
    let set = sample(&Cpu, sys, SampleRequest::Raw(20_000), 0, &|_| {}).unwrap();
    let fx = setup.integrator.flow_map(sys, &set.states).unwrap();
    let rbf = RbfDictionary::halton(sys, 100, RbfWidth::Spacing(3.0)).unwrap();
    let m = rbf.dim();
    let n = set.len();
    let lift = |x: &[f64]| {
        let mut z = vec![0.0; n * m];
        rbf.lift_batch(x, &mut z).unwrap();
        z
    };
    let (z, zf) = (lift(&set.states), lift(&fx));
    let round = |v: &[f64]| v.iter().map(|&x| x as f32 as f64).collect::<Vec<_>>();
    let truth = validation_truth(&setup, &Validation::Seeded { count: 64, seed: 9 }, 100).unwrap();
    let mae100 = |z: &[f64], zf: &[f64]| {
        let mut r = QrReducer::new(m, 2, 4096).unwrap();
        r.push(z, zf).unwrap();
        let k = solve(&r.finish().unwrap(), KdeOptions::default()).unwrap();
        let e = evaluate(
            MethodKind::Edmd,
            &rbf,
            &k.a,
            None,
            0.0,
            Truth::autonomous(&truth),
        )
        .unwrap();
        e.stats(bkde::fit::eval::Rollout::Reencode).mean[100]
            .iter()
            .sum::<f64>()
    };
    let exact = mae100(&z, &zf);
    let f32_inputs = mae100(&round(&z), &zf);
    let f32_targets = mae100(&z, &round(&zf));
    eprintln!(
        "MAE at step 100: f64 rows {exact:e}, f32 z(x) {f32_inputs:e}, f32 z(F(x)) {f32_targets:e}"
    );
    assert!(f32_inputs > 3.0 * exact, "{f32_inputs:e} vs {exact:e}");
    assert!(
        (f32_targets - exact).abs() < 0.05 * exact,
        "{f32_targets:e} vs {exact:e}"
    );
}

/// The partial factor of rows `range` of `(z, zf)`, leaves of `block` rows.
fn partial_of(
    m: usize,
    z: &[f64],
    zf: &[f64],
    block: usize,
    range: std::ops::Range<usize>,
) -> Partial {
    let mut r = QrReducer::new(m, 2, block).unwrap();
    r.push(
        &z[range.start * m..range.end * m],
        &zf[range.start * m..range.end * m],
    )
    .unwrap();
    r.finish_partial().unwrap()
}

/// Shards of equal power-of-two numbers of whole leaves (the last one shorter or not)
/// merged along `merge_plan` are the one-process factor bit for bit, for 1 to 7 shards:
/// the plan is the reducer's own tree over those leaves.
#[test]
fn aligned_shards_merge_to_the_one_process_factor_bit_for_bit() {
    let (block, n) = (64, 7 * 4 * 64);
    let (m, z, zf) = rbf_rows(n);
    for shards in 1..=7usize {
        for leaves in [1usize, 2, 4] {
            let size = leaves * block;
            // The last shard: whole, or short by some rows.
            for short in [0usize, 17] {
                let total = shards * size - short;
                let parts: Vec<Partial> = (0..shards)
                    .map(|k| partial_of(m, &z, &zf, block, k * size..((k + 1) * size).min(total)))
                    .collect();
                let merged = merge_plan(shards).unwrap().merge(&parts).unwrap();
                let whole = partial_of(m, &z, &zf, block, 0..total);
                assert_eq!(merged.rows(), total as u64);
                assert_eq!(
                    merged.into_factor().unwrap().matrix().as_slice(),
                    whole.into_factor().unwrap().matrix().as_slice(),
                    "{shards} shards of {leaves} leaves, the last {short} rows short"
                );
            }
        }
    }
}

/// Shards cut anywhere merge to the factor of all the rows to rounding: compared through
/// `FᵀF` (free of the rows' signs), relative 1e-13 (a few roundings of a QR of rows with
/// cond ≈ 1e3), and `A` to 1e-12 relative.
#[test]
fn unaligned_shards_merge_to_the_one_process_factor_to_rounding() {
    let n = 9_000;
    let (m, z, zf) = rbf_rows(n);
    let whole = partial_of(m, &z, &zf, 256, 0..n).into_factor().unwrap();
    let gram = |f: &Factor| f.matrix().transpose() * f.matrix();
    let a_whole = solve(&whole, KdeOptions::default()).unwrap().a;
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    for shards in [2usize, 3, 5, 7] {
        let mut cuts: Vec<usize> = (1..shards).map(|_| rng.random_range(1..n)).collect();
        cuts.sort_unstable();
        cuts.dedup();
        let bounds: Vec<usize> = std::iter::once(0).chain(cuts).chain([n]).collect();
        let parts: Vec<Partial> = bounds
            .windows(2)
            .map(|w| partial_of(m, &z, &zf, 256, w[0]..w[1]))
            .collect();
        let merged = merge_plan(parts.len())
            .unwrap()
            .merge(&parts)
            .unwrap()
            .into_factor()
            .unwrap();
        let g = gram(&whole);
        let d = (gram(&merged) - &g).abs().max() / g.abs().max();
        assert!(
            d <= 1e-13,
            "{shards} shards at {bounds:?}: FᵀF differs by {d:e}"
        );
        let a = solve(&merged, KdeOptions::default()).unwrap().a;
        let da = (&a - &a_whole).abs().max() / a_whole.abs().max();
        assert!(da <= 1e-12, "{shards} shards: A differs by {da:e}");
    }
}

/// Gram sums (a GPU's reduction) merge by adding them.
#[test]
fn gram_partials_merge_by_adding_their_sums() {
    let g1 = DMatrix::from_fn(4, 4, |i, j| if i == j { 3.0 } else { 0.5 });
    let g2 = DMatrix::from_fn(4, 4, |i, j| if i == j { 2.0 } else { 0.25 });
    let r = Reduced::GpuGramF64;
    let a = Partial::gram(g1.clone(), 2, 1, 10, r).unwrap();
    let b = Partial::gram(g2.clone(), 2, 1, 5, r).unwrap();
    let merged = a.merge(&b).unwrap();
    assert_eq!(merged.rows(), 15);
    assert_eq!(merged.sums(), &Sums::Gram(&g1 + &g2));
    let direct = Factor::from_gram(&((&g1 + &g2) / 15.0), 2, 1, 15).unwrap();
    assert_eq!(merged.into_factor().unwrap().matrix(), direct.matrix());
    // Another reduction, or a factor of rows, does not merge with it.
    let other = Partial::gram(g2, 2, 1, 5, Reduced::GpuGram).unwrap();
    assert!(matches!(a.merge(&other), Err(Error::Conflict { .. })));
}

/// The merge plan covers every part once, in order, and is the reducer's tree shape.
#[test]
fn the_merge_plan_takes_every_part_once_in_order() {
    for count in 1..40 {
        let plan = merge_plan(count).unwrap();
        assert_eq!(plan.parts(), (0..count).collect::<Vec<_>>());
    }
    use bkde::kde::MergePlan::{Merge, Part};
    let p = |k| Box::new(Part(k));
    assert_eq!(
        merge_plan(3).unwrap(),
        Merge(Box::new(Merge(p(0), p(1))), p(2))
    );
    assert!(merge_plan(0).is_err());
}

//! Fixed dictionaries beyond the RBFs, and the selection among them: a polynomial map whose
//! Koopman lift is finite is recovered exactly; the selection never looks at the validation
//! set; high-degree Legendre polynomials fitted on RK8 pairs reach the exact flow.

use bkde::backend::reduce;
use bkde::experiment::edmd::{self, EdmdConfig};
use bkde::experiment::select::SelectOptions;
use bkde::experiment::Env;
use bkde::experiment::{DictionarySpec, RbfSpec, TruthIntegrator, Validation};
use bkde::integrate::RkMethod;
use bkde::kde::{solve, KdeOptions, Solver};
use bkde::observables::polynomial::{IndexSet, PolyBasis, PolynomialDictionary, PolynomialSpec};
use bkde::sampling::SampleRequest;
use bkde::system::{Interval, SystemKind};
use bkde::{Cpu, Observables};

/// `x' = λ x, y' = μ y + c x²` (a polynomial map with the finite invariant span
/// `{1, x, y, x²}`) on Legendre polynomials of total degree 2 over `[-1, 1]²`:
/// `z = [x, y, p_0, p_2(x), p_1(x) p_1(y), p_2(y)]`. The images of `x`, `y`, the constant
/// and `p_2(x)` lie in the span, so their rows of the least-squares `A` are exact (zero
/// residual to rounding) and equal the map's coefficients; the images of `xy` and `y²`
/// have cubic and quartic terms, so theirs cannot be.
#[test]
fn a_polynomial_map_with_a_finite_lift_is_recovered_exactly() {
    let (lambda, mu, c) = (0.9, 0.5, 0.3);
    let bounds = [Interval::new(-1.0, 1.0), Interval::new(-1.0, 1.0)];
    let dict = PolynomialDictionary::new(&bounds, PolynomialSpec::legendre(2)).unwrap();
    assert_eq!(dict.dim(), 6);
    let n = 2000;
    let mut x = Vec::with_capacity(2 * n);
    for i in 0..n as u64 {
        x.push(2.0 * bkde::sampling::qmc::radical_inverse(i, 2) - 1.0);
        x.push(2.0 * bkde::sampling::qmc::radical_inverse(i, 3) - 1.0);
    }
    let fx: Vec<f64> = x
        .chunks_exact(2)
        .flat_map(|s| [lambda * s[0], mu * s[1] + c * s[0] * s[0]])
        .collect();
    let factor = reduce(&Cpu, &dict, Solver::Qr, &x, &fx).unwrap();
    let fit = solve(&factor, KdeOptions::default()).unwrap();
    let residuals = factor.residuals(&fit.a).unwrap();
    let order: Vec<Vec<u8>> = dict.multi_indices().map(|a| a.to_vec()).collect();
    assert_eq!(order, vec![vec![0, 0], vec![2, 0], vec![1, 1], vec![0, 2]]);
    for (j, r) in residuals.iter().enumerate() {
        let exact = j < 4; // x, y, 1, p_2(x)
        if exact {
            assert!(*r < 1e-28, "row {j}: residual {r:e}");
        } else {
            assert!(
                *r > 1e-6,
                "row {j}: residual {r:e} (its image is not in the span)"
            );
        }
    }
    // The state rows are the map: x' = λ x; y' = μ y + c x², with
    // x² = (1 + 2 p_2(x) / √5) / 3 (p_2 = √5 (3x² − 1) / 2).
    let a = &fit.a;
    let want_x = [lambda, 0.0, 0.0, 0.0, 0.0, 0.0];
    let want_y = [0.0, mu, c / 3.0, 2.0 * c / (3.0 * 5f64.sqrt()), 0.0, 0.0];
    for k in 0..6 {
        assert!(
            (a[(0, k)] - want_x[k]).abs() < 1e-13,
            "A[0,{k}] = {}",
            a[(0, k)]
        );
        assert!(
            (a[(1, k)] - want_y[k]).abs() < 1e-13,
            "A[1,{k}] = {}",
            a[(1, k)]
        );
    }
}

/// A small selection grid on the pendulum (4,000 raw Halton points).
fn small_config(validation_seed: u64) -> EdmdConfig {
    let mut c = EdmdConfig::new(SystemKind::Pendulum);
    c.samples = SampleRequest::Raw(4_000);
    c.validation = Validation::Seeded {
        count: 16,
        seed: validation_seed,
    };
    c.steps = Some(20);
    c.select = Some(SelectOptions {
        dictionaries: vec![
            DictionarySpec::Polynomial(PolynomialSpec::legendre(4)),
            DictionarySpec::Polynomial(PolynomialSpec::legendre(8)),
            DictionarySpec::Polynomial(PolynomialSpec {
                basis: PolyBasis::Chebyshev,
                degree: 10,
                index_set: IndexSet::Hyperbolic,
                angles: 0,
            }),
            DictionarySpec::Rbf(RbfSpec::halton(30)),
        ],
        rconds: vec![Some(0.0), None],
        rollout_steps: 5,
    });
    c
}

/// The selection sees the training samples only: another validation set (seed) changes the
/// validation errors but not one score nor the choice; and the model fitted is the chosen
/// candidate refitted on every sample.
#[test]
fn the_selection_never_looks_at_the_validation_set() {
    let a = edmd::run(&small_config(1), &Env::cpu()).unwrap();
    let b = edmd::run(&small_config(99), &Env::cpu()).unwrap();
    let (sa, sb) = (a.selection.as_ref().unwrap(), b.selection.as_ref().unwrap());
    // Everything but the clock.
    let untimed = |s: &bkde::experiment::select::Selection| {
        let mut s = s.clone();
        s.seconds = 0.0;
        s.scores.iter_mut().for_each(|c| c.seconds = 0.0);
        s
    };
    assert_eq!(untimed(sa), untimed(sb), "the selections differ");
    assert_eq!(sa.scores.len(), 8);
    assert_ne!(
        a.method.stats(bkde::fit::eval::Rollout::Reencode).mean[20],
        b.method.stats(bkde::fit::eval::Rollout::Reencode).mean[20],
        "the two validation sets should differ"
    );
    let choice = sa.choice();
    assert_eq!(a.config.dictionary, choice.dictionary);
    assert_eq!(a.model.diagnostics.rcond, choice.rcond_used);
    assert_eq!(a.dictionary.dim(), choice.observables);
    // The choice is the smallest held-out rollout error, every score finite here.
    for s in &sa.scores {
        assert!(s.holdout_rollout_error.is_finite() && s.holdout_one_step_mse.is_finite());
        assert!(choice.holdout_rollout_error <= s.holdout_rollout_error);
    }
    assert_eq!(sa.n_fit + sa.n_holdout, a.n_samples);
}

/// Legendre polynomials of total degree 20 fitted on the paper's pendulum pairs with the
/// RK8 flow map, validated against RK8 trajectories (the exact flow to ~1e-14): the
/// re-encoded MAE at step 100 is below 1e-9 / 3e-9 (measured 3.0e-11 / 1.1e-10), where the
/// RK4 pairs at the same substeps are limited by RK4's own error (~3e-9 / 1e-8 there).
#[test]
fn legendre_polynomials_on_rk8_pairs_reach_the_exact_flow() {
    let run = |integrator: RkMethod| {
        let mut c = EdmdConfig::new(SystemKind::Pendulum);
        c.dictionary = DictionarySpec::Polynomial(PolynomialSpec::legendre(20));
        c.kde.rcond = Some(0.0);
        c.integrator = integrator;
        c.truth = TruthIntegrator {
            method: Some(RkMethod::Rk8),
            substeps: None,
        };
        c.validation = Validation::Seeded { count: 64, seed: 7 };
        edmd::run(&c, &Env::cpu()).unwrap()
    };
    let at100 =
        |r: &edmd::EdmdRun| r.method.stats(bkde::fit::eval::Rollout::Reencode).mean[100].clone();
    let rk8 = at100(&run(RkMethod::Rk8));
    let rk4 = at100(&run(RkMethod::Rk4));
    eprintln!("Legendre 20 at step 100: RK8 pairs {rk8:?}, RK4 pairs {rk4:?}");
    assert!(rk8[0] < 1e-9 && rk8[1] < 3e-9, "RK8 pairs: {rk8:?}");
    assert!(
        rk4[0] > 10.0 * rk8[0],
        "RK4 pairs {rk4:?} vs RK8 pairs {rk8:?}"
    );
}

/// A union is the state once and then each part's observables, in order: its lift equals
/// the parts' lifts put side by side, one state at a time or in a batch.
#[test]
fn a_union_lifts_the_state_once_and_then_each_part() {
    use bkde::observables::dictionary::Dictionary;
    use bkde::system::{Pendulum, PendulumParams};
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let poly = DictionarySpec::Polynomial(PolynomialSpec::legendre(5));
    let rbf = DictionarySpec::Rbf(RbfSpec::halton(7));
    let union = DictionarySpec::Union(vec![poly.clone(), rbf.clone()])
        .build(&sys)
        .unwrap();
    let (p, r) = (poly.build(&sys).unwrap(), rbf.build(&sys).unwrap());
    assert_eq!(union.dim(), 2 + (p.dim() - 2) + (r.dim() - 2));
    // Polynomials and RBFs lift in the shader, so their union does, part after part.
    let lift = union.shader_lift().expect("a union of shader lifts is one");
    assert_eq!(lift.parts().len(), 2);
    assert_eq!(lift.dim(), union.dim());
    assert_eq!(union.describe()["kind"], "union");
    let xs = [0.3, -1.2, -2.0, 0.7, 1.1, 2.5];
    let mut batch = vec![0.0; 3 * union.dim()];
    union.lift_batch(&xs, &mut batch).unwrap();
    for (i, x) in xs.chunks_exact(2).enumerate() {
        let (mut zu, mut zp, mut zr) = (
            vec![0.0; union.dim()],
            vec![0.0; p.dim()],
            vec![0.0; r.dim()],
        );
        union.lift(x, &mut zu);
        p.lift(x, &mut zp);
        r.lift(x, &mut zr);
        let want: Vec<f64> = x.iter().chain(&zp[2..]).chain(&zr[2..]).copied().collect();
        assert_eq!(zu, want);
        assert_eq!(&batch[i * union.dim()..(i + 1) * union.dim()], &want[..]);
    }
    // Fewer than two parts, or parts of different states, are errors.
    assert!(Dictionary::union(vec![p.clone()]).is_err());
    let other = PolynomialDictionary::new(&[Interval::new(-1.0, 1.0)], PolynomialSpec::legendre(3))
        .unwrap();
    assert!(Dictionary::union(vec![p, Dictionary::Polynomial(other)]).is_err());
}

/// Thin-plate splines: `g_j = r_j² ln r_j` of the box-normalised distance to centre `j`
/// (closed form at a hand-picked point, 0 at the centre itself, where the function's limit
/// is), and the width plays no part.
#[test]
fn thin_plate_splines_are_r_squared_log_r_of_the_normalised_distance() {
    use bkde::observables::RbfKernel;
    let bounds = [Interval::new(-2.0, 2.0), Interval::new(0.0, 1.0)];
    // Centres (normalised) at (0.5, 0.5) and (0, 1).
    let make = |sigma| {
        bkde::RbfDictionary::new(&bounds, vec![0.5, 0.5, 0.0, 1.0], sigma)
            .unwrap()
            .with_kernel(RbfKernel::ThinPlate)
    };
    let dict = make(0.3);
    let mut z = [0.0; 4];
    // x = (0, 0.5) is u = (0.5, 0.5): the first centre.
    dict.lift(&[0.0, 0.5], &mut z);
    assert_eq!(z[..3], [0.0, 0.5, 0.0]);
    let r2: f64 = 0.5 * 0.5 + 0.5 * 0.5;
    assert!((z[3] - 0.5 * r2 * r2.ln()).abs() < 1e-15, "{}", z[3]);
    // x = (1, 0.25) is u = (0.75, 0.25).
    dict.lift(&[1.0, 0.25], &mut z);
    let tps = |dx: f64, dy: f64| {
        let r = (dx * dx + dy * dy).sqrt();
        r * r * r.ln()
    };
    assert!((z[2] - tps(0.25, 0.25)).abs() < 1e-15);
    assert!((z[3] - tps(0.75, 0.75)).abs() < 1e-15);
    let mut w = [0.0; 4];
    make(2.0).lift(&[1.0, 0.25], &mut w);
    assert_eq!(z, w, "the width must not matter");
    assert_eq!(dict.describe()["kernel"], "thin-plate");
}

/// `--dictionary thin-plate` and `legendre+thin-plate` build thin-plate splines at the RBF
/// centres. Their interpolation error falls algebraically with the spacing `h` (at least
/// as `h²` for a smooth map, the spline's order in the plane), so four times the centres
/// (half the spacing) lower the one-step state MSE at least ×16; on the pendulum it falls
/// ×50, where Gaussians at 4× their spacing converge spectrally (docs/results/accuracy.md).
#[test]
fn thin_plate_splines_converge_at_their_algebraic_order() {
    use bkde::experiment::DictionaryKind;
    let rbf = RbfSpec::halton(100);
    let poly = PolynomialSpec::legendre(6);
    let spec = DictionarySpec::of_kind(DictionaryKind::ThinPlate, rbf.clone(), poly);
    assert_eq!(spec.label(), "thin-plate 100");
    let union = DictionarySpec::of_kind(DictionaryKind::LegendreThinPlate, rbf, poly);
    assert_eq!(union.label(), "legendre total 6 + thin-plate 100");
    let mse = |count| {
        let mut config = EdmdConfig::new(SystemKind::Pendulum);
        config.samples = SampleRequest::Raw(10_000);
        config.validation = Validation::Seeded { count: 8, seed: 4 };
        config.dictionary =
            DictionarySpec::of_kind(DictionaryKind::ThinPlate, RbfSpec::halton(count), poly);
        let run = edmd::run(&config, &Env::cpu()).unwrap();
        assert_eq!(
            run.dictionary.label(),
            format!("{count} thin-plate splines")
        );
        run.model.diagnostics.train.state_mse
    };
    let (coarse, fine) = (mse(100), mse(400));
    eprintln!("thin-plate one-step state MSE: 100 centres {coarse:e}, 400 {fine:e}");
    assert!(
        fine.is_finite() && fine * 16.0 < coarse,
        "{coarse:e} -> {fine:e}"
    );
}

/// `--train-steps`: variable projection moves the RBFs' centres and width. On narrow
/// Gaussians (1x their spacing, a well-conditioned solve) twenty steps lower the one-step
/// state MSE of the final fit at least ×10 (measured ×46 on these 10,000 pairs), the record
/// says where it stopped, and the width moved; a dictionary without parameters is a clear
/// error.
#[test]
fn training_the_rbf_centres_and_width_lowers_the_one_step_error() {
    use bkde::observables::RbfWidth;
    let mut config = EdmdConfig::new(SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(10_000);
    config.validation = Validation::Seeded { count: 8, seed: 4 };
    config.dictionary = DictionarySpec::Rbf(RbfSpec {
        width: RbfWidth::Spacing(1.0),
        ..RbfSpec::halton(40)
    });
    let fixed = edmd::run(&config, &Env::cpu()).unwrap();
    assert!(fixed.training.is_none());
    config.train.steps = 20;
    config.train.lr = 1e-2;
    let trained = edmd::run(&config, &Env::cpu()).unwrap();
    let t = trained.training.as_ref().expect("a training record");
    assert!(t.steps >= 1 && t.best_step >= 1, "{t:?}");
    assert!(t.best_value < t.start_value, "{t:?}");
    let (before, after) = (
        fixed.model.diagnostics.train.state_mse,
        trained.model.diagnostics.train.state_mse,
    );
    eprintln!("40 RBFs at 1x: one-step state MSE {before:e} -> {after:e} trained");
    assert!(after * 10.0 < before, "{before:e} -> {after:e}");
    let sigma = |r: &edmd::EdmdRun| r.dictionary.as_rbf().unwrap().sigma();
    assert!(sigma(&trained) != sigma(&fixed));
    config.dictionary = DictionarySpec::Polynomial(PolynomialSpec::legendre(4));
    let err = edmd::run(&config, &Env::cpu()).unwrap_err().to_string();
    assert!(err.contains("has none"), "{err}");
}

/// `--encoder`: an encoder added to a polynomial dictionary, its weights trained by
/// variable projection with the polynomials fixed, learns what they miss. On Legendre 4
/// (15 observables) eight random Mish features already lower the one-step state MSE ×95
/// (7.2e-4 → 7.7e-6); sixty steps of training lower it ×6.8 more (1.1e-6; asserted ×4).
#[test]
fn an_encoder_added_to_polynomials_learns_what_they_miss() {
    use bkde::experiment::EncoderSpec;
    let mut config = EdmdConfig::new(SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(10_000);
    config.validation = Validation::Seeded { count: 8, seed: 4 };
    config.dictionary = DictionarySpec::Polynomial(PolynomialSpec::legendre(4));
    let poly = edmd::run(&config, &Env::cpu()).unwrap();
    config.dictionary = config.dictionary.with_encoder(EncoderSpec {
        hidden: vec![8],
        seed: 1,
    });
    let untrained = edmd::run(&config, &Env::cpu()).unwrap();
    config.train.steps = 60;
    let trained = edmd::run(&config, &Env::cpu()).unwrap();
    assert_eq!(trained.dictionary.dim(), poly.dictionary.dim() + 8);
    let mse = |r: &edmd::EdmdRun| r.model.diagnostics.train.state_mse;
    eprintln!(
        "Legendre 4: {:e}; + encoder of 8: untrained {:e}, trained {:e}",
        mse(&poly),
        mse(&untrained),
        mse(&trained)
    );
    assert!(mse(&untrained) * 10.0 < mse(&poly));
    assert!(mse(&trained) * 4.0 < mse(&untrained));
    assert!(trained.dictionary.label().contains("encoder of 8"));
    // An encoder's outputs are lifted on the host, and so is a union holding one.
    assert!(trained.dictionary.shader_lift().is_none());
}

/// Switch observables follow the kinks of a switched flow map: on cable3 (a slack cable
/// goes taut within a step), Legendre 2 with `max(s_i(x_j), 0) · [x, 1]` at five drift
/// times (133 observables) fits the one-step map far better than Legendre 3 (84), which
/// only smooths across the kinks: state MSE on 5,400 QMC pairs 2.7e-2 → 1.3e-5 measured
/// (×2,000; asserted ×100). And so does the held-out rollout the selection scores: the
/// default grid holds the union for cable3, not for the smooth pendulum.
#[test]
fn switch_observables_follow_the_kinks_of_a_switched_flow_map() {
    use bkde::observables::switching::SwitchSpec;
    let mut config = EdmdConfig::new(SystemKind::Cable3);
    config.samples = SampleRequest::Raw(100_000);
    config.validation = Validation::Seeded { count: 8, seed: 4 };
    config.steps = Some(10);
    config.dictionary = DictionarySpec::Polynomial(PolynomialSpec::legendre(3));
    let poly = edmd::run(&config, &Env::cpu()).unwrap();
    config.dictionary = DictionarySpec::Union(vec![
        DictionarySpec::Polynomial(PolynomialSpec::legendre(2)),
        DictionarySpec::Switch(SwitchSpec::default()),
    ]);
    let switch = edmd::run(&config, &Env::cpu()).unwrap();
    // The state and Legendre 2 (28), then 2 integrals x 3 cables x [x, 1].
    assert_eq!(switch.dictionary.dim(), 28 + 2 * 3 * 7);
    // cable3 has a WGSL piece: the GPU's Gram kernel lifts the union in the shader.
    let lift = switch.dictionary.shader_lift().expect("a shader lift");
    assert_eq!(lift.dim(), switch.dictionary.dim());
    let mse = |r: &edmd::EdmdRun| r.model.diagnostics.train.state_mse;
    eprintln!(
        "cable3 one-step state MSE: Legendre 3 {:e}, Legendre 2 + switch {:e}",
        mse(&poly),
        mse(&switch)
    );
    assert!(mse(&switch) * 100.0 < mse(&poly));
    let mae = |r: &edmd::EdmdRun, t: usize| {
        r.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t][..3]
            .iter()
            .sum::<f64>()
    };
    assert!(mae(&switch, 10) * 10.0 < mae(&poly, 10));

    let has_switch = |o: &SelectOptions| {
        o.dictionaries
            .iter()
            .any(|d| serde_json::to_string(d).unwrap().contains("\"switch\""))
    };
    let cable3 = SystemKind::Cable3.build(Default::default()).unwrap();
    let pendulum = SystemKind::Pendulum.build(Default::default()).unwrap();
    assert!(has_switch(&SelectOptions::default_for(cable3.as_ref())));
    assert!(!has_switch(&SelectOptions::default_for(pendulum.as_ref())));
}

/// A system without switching functions, zero drift times or too many observables is a
/// clear error.
#[test]
fn switch_observables_need_a_switched_system_and_a_drift_time() {
    use bkde::observables::switching::{SwitchDictionary, SwitchForm, SwitchSpec};
    let pendulum = SystemKind::Pendulum.build(Default::default()).unwrap();
    let err = SwitchDictionary::new(pendulum.as_ref(), SwitchSpec::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("no switching functions"), "{err}");
    let cable3 = SystemKind::Cable3.build(Default::default()).unwrap();
    let err = SwitchDictionary::new(
        cable3.as_ref(),
        SwitchSpec {
            times: 0,
            degree: 1,
            form: SwitchForm::Values,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("switch times"), "{err}");
    // The integrals interpolate between times: one is not enough.
    let err = SwitchDictionary::new(
        cable3.as_ref(),
        SwitchSpec {
            times: 1,
            ..SwitchSpec::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("2 to 64 for the integrals"), "{err}");
    // 64 times x 3 cables x C(16, 6) polynomials of degree 10: far too many.
    let err = SwitchDictionary::new(
        cable3.as_ref(),
        SwitchSpec {
            times: 64,
            degree: 10,
            form: SwitchForm::Values,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("at most 20,000"), "{err}");
    // One drift time is τ = 0 alone: the switching functions at the state itself.
    let one = SwitchDictionary::new(
        cable3.as_ref(),
        SwitchSpec {
            times: 1,
            degree: 0,
            form: SwitchForm::Values,
        },
    )
    .unwrap();
    assert_eq!(one.dim(), 6 + 3);
    let x = [0.0, 0.0, -0.95, 0.1, 0.0, 0.0];
    let mut z = vec![0.0; one.dim()];
    one.lift(&x, &mut z);
    let mut s = [0.0; 3];
    cable3.switch_values(&x, &mut s);
    for (zi, si) in z[6..].iter().zip(s) {
        assert_eq!(*zi, si.max(0.0));
    }
    assert!(
        s.iter().any(|&v| v > 0.0),
        "a cable is taut at {x:?}: {s:?}"
    );
}

/// The exact moments of a hinge: `hinge_moments` against a fine midpoint rule on random
/// segments (either end taut or slack), and additive when a segment is split. The midpoint
/// rule of 20,000 cells errs by O(h²) on the smooth pieces and O(h²) at the kink: ~1e-9 of
/// the values here, so 1e-8 is a safe bound.
#[test]
fn hinge_moments_are_exact_for_a_linear_piece() {
    use bkde::observables::switching::hinge_moments;
    let fine = |u0: f64, u1: f64, a: f64, b: f64| {
        let cells = 20_000;
        let h = (u1 - u0) / cells as f64;
        (0..cells).fold((0.0, 0.0), |(m0, m1), c| {
            let u = u0 + (c as f64 + 0.5) * h;
            let l = (a + (b - a) * (u - u0) / (u1 - u0)).max(0.0);
            (m0 + h * l, m1 + h * (1.0 - u) * l)
        })
    };
    for i in 0..200u64 {
        let r = |b| bkde::sampling::qmc::radical_inverse(i + 1, b);
        let (u0, u1) = (0.5 * r(2), 0.5 + 0.5 * r(3));
        let (a, b) = (2.0 * r(5) - 1.0, 2.0 * r(7) - 1.0);
        let exact = hinge_moments(u0, u1, a, b);
        let reference = fine(u0, u1, a, b);
        assert!(
            (exact.0 - reference.0).abs() < 1e-8 && (exact.1 - reference.1).abs() < 1e-8,
            "[{u0}, {u1}], {a} -> {b}: {exact:?} against {reference:?}"
        );
        let um = 0.5 * (u0 + u1);
        let lm = 0.5 * (a + b);
        let (left, right) = (hinge_moments(u0, um, a, lm), hinge_moments(um, u1, lm, b));
        assert!((left.0 + right.0 - exact.0).abs() < 1e-14);
        assert!((left.1 + right.1 - exact.1).abs() < 1e-14);
    }
    assert_eq!(hinge_moments(0.0, 1.0, -1.0, 0.0), (0.0, 0.0));
    assert_eq!(hinge_moments(0.0, 1.0, 1.0, 1.0), (1.0, 0.5));
}

/// The switch integrals converge to the integrals along the path: at 64 drift times, the
/// interpolant's moments against a 2,001-point trapezoid of `max(s_i, 0)` at states
/// drifted by the same RK4 step (written out here), on cable3 states where a cable is taut
/// over part of the step. Linear interpolation errs by `h² |s''| / 8` per cell, with
/// `h = 1/63` and the stretch's curvature along the path in `u` up to
/// `|s''| ≲ dt² (|v|² / L0 + k s) ≈ 4e-4 (18 + 2000 · 0.05) ≈ 0.05`: ~1.6e-6 (measured
/// 1.1e-6), so 3e-6; the trapezoid adds ~1e-8.
#[test]
fn switch_integrals_follow_the_drifted_path() {
    use bkde::observables::switching::{SwitchDictionary, SwitchForm, SwitchSpec};
    let cable3 = SystemKind::Cable3.build(Default::default()).unwrap();
    let sys = cable3.as_ref();
    let dict = SwitchDictionary::new(
        sys,
        SwitchSpec {
            times: 64,
            degree: 0,
            form: SwitchForm::Integrals,
        },
    )
    .unwrap();
    assert_eq!(dict.dim(), 6 + 2 * 3);
    let rhs = |x: &[f64]| {
        let mut scratch = [0.0; 3];
        let mut dx = [0.0; 6];
        sys.rhs(x, sys.mode(x, &mut scratch), &mut dx);
        dx
    };
    let drift = |x: &[f64], tau: f64| {
        let step = |base: &[f64], k: &[f64; 6], h: f64| -> [f64; 6] {
            std::array::from_fn(|c| base[c] + h * k[c])
        };
        let k1 = rhs(x);
        let k2 = rhs(&step(x, &k1, tau / 2.0));
        let k3 = rhs(&step(x, &k2, tau / 2.0));
        let k4 = rhs(&step(x, &k3, tau));
        std::array::from_fn::<f64, 6, _>(|c| {
            x[c] + tau / 6.0 * (k1[c] + 2.0 * k2[c] + 2.0 * k3[c] + k4[c])
        })
    };
    let states = bkde::data::random_region_states(sys, 400, 7).unwrap();
    let (mut worst, mut partly) = (0.0f64, 0);
    for x in states.chunks_exact(6) {
        let points = 2001;
        let mut moments = [[0.0; 2]; 3];
        let mut signs = [[false; 2]; 3];
        for p in 0..points {
            let u = p as f64 / (points - 1) as f64;
            let w = if p == 0 || p == points - 1 { 0.5 } else { 1.0 } / (points - 1) as f64;
            let mut s = [0.0; 3];
            sys.switch_values(&drift(x, u * sys.dt()), &mut s);
            for i in 0..3 {
                moments[i][0] += w * s[i].max(0.0);
                moments[i][1] += w * (1.0 - u) * s[i].max(0.0);
                signs[i][usize::from(s[i] > 0.0)] = true;
            }
        }
        partly += signs.iter().filter(|s| s[0] && s[1]).count();
        let mut z = vec![0.0; dict.dim()];
        dict.lift(x, &mut z);
        for i in 0..3 {
            for m in 0..2 {
                let got = z[6 + 3 * m + i];
                worst = worst.max((got - moments[i][m]).abs());
            }
        }
    }
    eprintln!("switch integrals against the path: largest difference {worst:.2e}; {partly} cables taut over part of the step");
    assert!(worst < 3e-6, "{worst:e}");
    assert!(partly > 5, "only {partly} cables switch within the step");
}

/// The GPU's Gram kernel drifts one switch part per lift: a union of two has no shader lift
/// (it is lifted on the host), a union of one has.
#[test]
fn a_union_of_two_switch_parts_is_lifted_on_the_host() {
    use bkde::observables::dictionary::Dictionary;
    use bkde::observables::switching::{SwitchDictionary, SwitchForm, SwitchSpec};
    let cable3 = SystemKind::Cable3.build(Default::default()).unwrap();
    let part = |form| {
        Dictionary::Switch(
            SwitchDictionary::new(
                cable3.as_ref(),
                SwitchSpec {
                    form,
                    ..SwitchSpec::default()
                },
            )
            .unwrap(),
        )
    };
    let poly = || {
        Dictionary::Polynomial(
            PolynomialDictionary::new(cable3.bounds(), PolynomialSpec::legendre(2)).unwrap(),
        )
    };
    let one = Dictionary::union(vec![poly(), part(SwitchForm::Integrals)]).unwrap();
    assert!(one.shader_lift().is_some());
    let two = Dictionary::union(vec![
        poly(),
        part(SwitchForm::Integrals),
        part(SwitchForm::Values),
    ])
    .unwrap();
    assert_eq!(two.dim(), 28 + 2 * 3 * 7 + 9 * 3 * 7);
    assert!(two.shader_lift().is_none());
}

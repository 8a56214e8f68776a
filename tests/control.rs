//! Systems with inputs: sampling over state × input, the forced flow, `[A B]` by the exact
//! solve, and the MPC.

mod common;

use bkde::control;
use bkde::control::mpc::{Disturbance, InputModel, InputReference, Mpc, MpcSettings};
use bkde::control::{baseline, closed_loop};
use bkde::kde::{KdeOptions, QrReducer};
use bkde::observables::StateObservables;
use bkde::sampling::SampleRequest;
use bkde::system::{Cable3, Cable3Params, Forced, Interval, Pendulum, PendulumParams, System};
use bkde::{Cpu, Error, Integrator};
use nalgebra::{DMatrix, DVector};

fn pendulum() -> Pendulum {
    Pendulum::new(PendulumParams::default()).unwrap()
}

#[test]
fn input_box_sampling_keeps_the_region_and_scales_inputs_into_the_box() {
    let sys = pendulum();
    let (x, u, idx, raw) = control::sample(&Cpu, &sys, SampleRequest::Raw(20_000), 0).unwrap();
    assert_eq!(raw, 20_000);
    assert_eq!(x.len(), idx.len() * 2);
    assert_eq!(u.len(), idx.len());
    for (k, xs) in x.chunks(2).enumerate() {
        assert!(sys.in_region(xs), "{xs:?}");
        assert!((-10.0..=10.0).contains(&u[k]));
    }
    // The state part is the autonomous sampling's: the same first-two Halton coordinates,
    // so the same points are kept (bases 2 and 3; the input takes base 5).
    let auto = bkde::backend::cpu::sample_block(&sys, 0, 20_000).unwrap();
    assert_eq!(auto.indices, idx);
    assert_eq!(auto.states, x);
    // Input values are the base-5 radical inverse of the index, scaled to [-10, 10].
    for (k, &i) in idx.iter().enumerate().take(50) {
        let want = -10.0 + 20.0 * bkde::sampling::qmc::radical_inverse(i, 5);
        assert_eq!(u[k], want);
    }
    // Accepted(n): exactly n, the raw count up to the last one kept.
    let (x2, _, idx2, raw2) =
        control::sample(&Cpu, &sys, SampleRequest::Accepted(1000), 7).unwrap();
    assert_eq!(idx2.len(), 1000);
    assert_eq!(x2.len(), 2000);
    assert_eq!(raw2, idx2[999] + 1 - 7);
    assert!(matches!(
        control::sample(&Cpu, &sys, SampleRequest::Raw(0), 0),
        Err(Error::EmptySampleSet(_))
    ));
    // Cable3: three winch inputs in [-0.05, 0.05].
    let cab = Cable3::new(Cable3Params::default()).unwrap();
    let (xc, uc, ic, _) = control::sample(&Cpu, &cab, SampleRequest::Raw(5000), 0).unwrap();
    assert_eq!((xc.len(), uc.len()), (6 * ic.len(), 3 * ic.len()));
    assert!(uc.iter().all(|v| (-0.05..=0.05).contains(v)));
}

#[test]
fn the_forced_flow_at_zero_input_is_the_autonomous_flow_bit_for_bit() {
    let pend = pendulum();
    let cab = Cable3::new(Cable3Params::default()).unwrap();
    for sys in [&pend as &dyn System, &cab] {
        let integ = Integrator::for_system(sys);
        let (x, u, _, _) = control::sample(&Cpu, sys, SampleRequest::Raw(4000), 0).unwrap();
        let zero = vec![0.0; u.len()];
        let forced = integ.forced_flow_map(sys, &x, &zero).unwrap();
        let free = integ.flow_map(sys, &x).unwrap();
        assert_eq!(forced.len(), free.len());
        for (a, b) in forced.iter().zip(&free) {
            assert_eq!(a.to_bits(), b.to_bits(), "{}", sys.name());
        }
        // A non-zero input changes the flow.
        let moved = integ.forced_flow_map(sys, &x, &u).unwrap();
        assert!(moved.iter().zip(&free).any(|(a, b)| a != b));
    }
}

#[test]
fn pendulum_torque_enters_as_an_acceleration_and_winches_move_the_switching_surfaces() {
    let sys = pendulum();
    let (x, mut dx0, mut dx1) = ([0.3, -0.2], [0.0; 2], [0.0; 2]);
    sys.rhs(&x, 0, &mut dx0);
    sys.rhs_forced(&x, &[2.5], 0, &mut dx1);
    assert_eq!(dx1[0], dx0[0]);
    assert!((dx1[1] - dx0[1] - 2.5).abs() < 1e-15);
    // Cable3: the rest state hangs lower when every winch pays out 1 cm.
    let cab = Cable3::new(Cable3Params::default()).unwrap();
    let eq = cab.equilibrium().unwrap();
    let (mut s0, mut s1) = ([0.0; 3], [0.0; 3]);
    cab.switch_values(&eq, &mut s0);
    cab.switch_values_forced(&eq, &[0.01, 0.01, 0.01], &mut s1);
    for i in 0..3 {
        assert!((s0[i] - s1[i] - 0.01).abs() < 1e-15);
    }
    // Held input of the wrong length or non-finite: a clear error.
    assert!(matches!(
        Forced::new(&cab, &[0.0; 2]),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        Forced::new(&sys, &[f64::NAN]),
        Err(Error::NonFinite { .. })
    ));
}

/// A stable linear system with inputs: `x' = A x + B u` (d = 3, p = 2).
fn linear_system() -> (DMatrix<f64>, DMatrix<f64>) {
    let a = DMatrix::from_row_slice(3, 3, &[0.9, 0.2, 0.0, -0.1, 0.8, 0.1, 0.05, 0.0, 0.7]);
    let b = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.5, -0.3, 0.0, 0.2]);
    (a, b)
}

#[test]
fn a_linear_system_with_inputs_is_recovered_exactly() {
    let (a, b) = linear_system();
    let pairs = common::linear_input_pairs(&a, &b, 2000, 1.0);
    let k = control::fit(&StateObservables { dim: 3 }, &pairs, KdeOptions::default()).unwrap();
    // Least squares of exact data: the residual is rounding, cond ~10 here.
    assert!((&k.a - &a).amax() < 1e-10, "{}", (&k.a - &a).amax());
    assert!((&k.b - &b).amax() < 1e-10, "{}", (&k.b - &b).amax());
    assert_eq!(k.diagnostics.n_inputs, 2);
    assert_eq!(k.diagnostics.rank, 5);
    assert!(k.diagnostics.train.loss < 1e-25);
    // The Gram route gives the same [A B] (cond(R) ~ 100 here).
    let g = control::fit(
        &StateObservables { dim: 3 },
        &pairs,
        KdeOptions::new(bkde::kde::Solver::Gram),
    )
    .unwrap();
    assert!((&g.a - &a).amax() < 1e-9 && (&g.b - &b).amax() < 1e-9);
    // The Gram route through a Compute's Gram of lifted rows (Cholesky of the augmented
    // Gram): the normal equations again, cond(R) ~ 100.
    let gram = KdeOptions::new(bkde::kde::Solver::Gram);
    let f = control::factor_on(&Cpu, &StateObservables { dim: 3 }, &pairs, gram).unwrap();
    assert_eq!(f.reduction(), bkde::kde::Reduced::Gram);
    let k2 = bkde::kde::solve(&f, gram).unwrap();
    assert!((&k2.a - &a).amax() < 1e-9 && (&k2.b - &b).amax() < 1e-9);
    // A reducer with inputs refuses rows that do not fit.
    let mut red = QrReducer::with_inputs(3, 2, 3, 64).unwrap();
    assert!(matches!(
        red.push(&[0.0; 4], &[0.0; 3]),
        Err(Error::Shape { .. })
    ));
}

fn settings(p: usize, horizon: usize, lo: f64, hi: f64) -> MpcSettings {
    MpcSettings {
        horizon,
        q: vec![1.0, 1.0, 1.0],
        r: vec![1e-4; p],
        bounds: vec![Interval::new(lo, hi); p],
        disturbance: Disturbance::None,
        sqp: Default::default(),
    }
}

#[test]
fn mpc_on_a_known_linear_system_drives_it_to_the_target_within_the_box() {
    let (a, b) = linear_system();
    let model = InputModel::new(a.clone(), b.clone(), 3).unwrap();
    let ctl = Mpc::new(model, settings(2, 15, -0.4, 0.4)).unwrap();
    // Target: an equilibrium x* = A x* + B u* for u* = (0.1, -0.1).
    let u_star = DVector::from_column_slice(&[0.1, -0.1]);
    let eye = DMatrix::<f64>::identity(3, 3);
    let x_star = (eye - &a).lu().solve(&(&b * &u_star)).unwrap();
    let mut x = DVector::from_column_slice(&[1.0, -1.0, 0.5]);
    let mut max_u = 0.0f64;
    for _ in 0..80 {
        let plan = ctl
            .solve(
                x.as_slice(),
                x_star.as_slice(),
                u_star.as_slice(),
                None,
                None,
                None,
            )
            .unwrap();
        assert!(plan.inputs.iter().all(|u| (-0.4..=0.4).contains(u)));
        max_u = plan.inputs.iter().fold(max_u, |m, u| m.max(u.abs()));
        let u = DVector::from_column_slice(&plan.inputs[..2]);
        x = &a * &x + &b * u;
    }
    assert!((&x - &x_star).amax() < 1e-8, "{}", (&x - &x_star).amax());
    // The box was active at the start (the unconstrained optimum is larger).
    assert!((max_u - 0.4).abs() < 1e-6, "{max_u}");
}

#[test]
fn closed_loop_on_the_pendulum_with_its_linearisation_holds_the_target() {
    let sys = pendulum();
    let integ = Integrator::for_system(&sys);
    let target = [2.0, 0.0];
    let (u_hold, residual) = baseline::holding_input(&sys, &integ, &target).unwrap();
    // At rest at θ = 2 the torque balances gravity: g sin 2.
    assert!((u_hold[0] - 9.81 * 2f64.sin()).abs() < 1e-8, "{u_hold:?}");
    assert!(residual < 1e-12);
    let lin = baseline::linearised(&sys, &integ, &target, &u_hold).unwrap();
    let ctl = Mpc::new(
        lin,
        MpcSettings {
            horizon: 20,
            q: vec![1.0, 0.01],
            r: vec![1e-6],
            bounds: vec![Interval::new(-10.0, 10.0)],
            disturbance: Disturbance::Lifted,
            sqp: Default::default(),
        },
    )
    .unwrap();
    let run = closed_loop::closed_loop(
        &sys,
        &integ,
        &baseline::AffineLift { d: 2 },
        &ctl,
        &[0.0, 0.0],
        &target,
        &InputReference::Fixed(u_hold.clone()),
        60,
        &mut |_| {},
    )
    .unwrap();
    assert!(run.inputs.iter().all(|u| u.abs() <= 10.0));
    let tr = closed_loop::tracking(&run, &target, &[0], 1e-2, sys.dt());
    assert!(tr.final_error < 1e-3, "{tr:?}");
    assert!(tr.settle_time.is_some_and(|t| t <= 5.0), "{tr:?}");
}

#[test]
fn bad_mpc_problems_are_clear_errors() {
    let (a, b) = linear_system();
    let model = || InputModel::new(a.clone(), b.clone(), 3).unwrap();
    // An empty input box: no feasible input.
    let e = Mpc::new(model(), settings(2, 10, 0.5, -0.5)).unwrap_err();
    assert!(e.to_string().contains("no feasible input"), "{e}");
    assert!(Mpc::new(model(), settings(2, 0, -1.0, 1.0)).is_err());
    let mut s = settings(2, 10, -1.0, 1.0);
    s.r = vec![0.0, 1.0];
    assert!(Mpc::new(model(), s).is_err());
    let ctl = Mpc::new(model(), settings(2, 10, -1.0, 1.0)).unwrap();
    assert!(matches!(
        ctl.solve(
            &[f64::NAN, 0.0, 0.0],
            &[0.0; 3],
            &[0.0; 2],
            None,
            None,
            None
        ),
        Err(Error::NonFinite { .. })
    ));
    assert!(matches!(
        ctl.solve(&[0.0; 2], &[0.0; 3], &[0.0; 2], None, None, None),
        Err(Error::Shape { .. })
    ));
    // A model whose powers overflow over the horizon.
    let big = InputModel::new(DMatrix::from_element(3, 3, 1e30), b.clone(), 3).unwrap();
    assert!(matches!(
        Mpc::new(big, settings(2, 20, -1.0, 1.0)),
        Err(Error::NonFinite { .. })
    ));
    // A model that grows by 1.5 a step: over a horizon of 2000 its input response
    // C A^k B passes 1e154 near k = 870, where the Hessian's products would overflow after
    // minutes of work; refused at the step, naming the horizon that avoids it.
    let growing = InputModel::new(DMatrix::<f64>::identity(3, 3) * 1.5, b.clone(), 3).unwrap();
    let e = Mpc::new(growing.clone(), settings(2, 2000, -1.0, 1.0)).unwrap_err();
    assert!(matches!(e, Error::NonFinite { .. }), "{e}");
    let message = e.to_string();
    assert!(
        message.contains("the QP's Hessian of horizon 2000")
            && message.contains("a horizon of at most"),
        "{message}"
    );
    Mpc::new(growing, settings(2, 20, -1.0, 1.0)).unwrap();
    // A model with no input columns.
    assert!(InputModel::new(a.clone(), DMatrix::zeros(3, 0), 3).is_err());
}

#[test]
fn the_offset_free_loop_removes_a_wrong_models_steady_state_error() {
    // The model: the pendulum linearised at θ = 1.8 (a wrong operating point), asked to
    // hold θ = 2. As it is, the loop settles where the wrong model is at rest; with the
    // lifted disturbance and the steady input reference it settles on the target.
    let sys = pendulum();
    let integ = Integrator::for_system(&sys);
    let target = [2.0, 0.0];
    let wrong = [1.8, 0.0];
    let (u_wrong, _) = baseline::holding_input(&sys, &integ, &wrong).unwrap();
    let run = |disturbance, reference: &InputReference| {
        let lin = baseline::linearised(&sys, &integ, &wrong, &u_wrong).unwrap();
        let ctl = Mpc::new(
            lin,
            MpcSettings {
                horizon: 20,
                q: vec![1.0, 0.1],
                r: vec![1e-2],
                bounds: vec![Interval::new(-10.0, 10.0)],
                disturbance,
                sqp: Default::default(),
            },
        )
        .unwrap();
        let out = closed_loop::closed_loop(
            &sys,
            &integ,
            &baseline::AffineLift { d: 2 },
            &ctl,
            &[2.0, 0.0],
            &target,
            reference,
            80,
            &mut |_| {},
        )
        .unwrap();
        closed_loop::tracking(&out, &target, &[0], 1e-2, sys.dt())
    };
    let biased = run(Disturbance::None, &InputReference::Steady);
    let free = run(Disturbance::Lifted, &InputReference::Steady);
    assert!(biased.final_error > 1e-3, "{biased:?}");
    assert!(free.final_error < 1e-6, "{free:?}");
    // A fixed reference away from the plant's holding input leaves the R term's offset.
    let fixed = run(Disturbance::Lifted, &InputReference::Fixed(u_wrong.clone()));
    assert!(fixed.final_error > 10.0 * free.final_error, "{fixed:?}");
}

#[test]
fn a_stable_pair_has_its_spectral_radius_and_the_best_b_for_its_a() {
    // z' = A z + B u with ρ(A) = 1.05 (a growing mode), exact data.
    let a = DMatrix::from_row_slice(3, 3, &[1.05, 0.1, 0.0, 0.0, 0.6, 0.2, 0.0, -0.2, 0.6]);
    let b = DMatrix::from_row_slice(3, 1, &[0.3, -0.2, 1.0]);
    let pairs = common::linear_input_pairs(&a, &b, 500, 0.5);
    let obs = StateObservables { dim: 3 };
    let factor = control::factor(&obs, &pairs).unwrap();
    let st = control::stabilize_pair(&factor, &a, &b, 1.0).unwrap();
    assert!((st.rho_before - 1.05).abs() < 1e-12);
    assert!(st.rho_after <= 1.0 + 1e-9, "{}", st.rho_after);
    assert_eq!(st.moved, 1);
    assert!(st.before.loss < 1e-25 && st.after.loss > st.before.loss);
    // B is optimal for the stable A: a small change of B raises the error.
    let joined = |b: &DMatrix<f64>| {
        let mut ab = DMatrix::zeros(3, 4);
        ab.columns_mut(0, 3).copy_from(&st.a);
        ab.columns_mut(3, 1).copy_from(b);
        ab
    };
    let best = factor.one_step(&joined(&st.b)).unwrap().loss;
    for j in 0..3 {
        let mut bb = st.b.clone();
        bb[(j, 0)] += 1e-4;
        assert!(factor.one_step(&joined(&bb)).unwrap().loss > best);
    }
    // A stable pair comes back as it was.
    let again = control::stabilize_pair(&factor, &st.a, &st.b, 1.0).unwrap();
    assert_eq!(again.moved, 0);
    assert!((&again.a - &st.a).amax() == 0.0);
    assert!((&again.b - &st.b).amax() < 1e-12);
}

/// A loop has settled when it stays inside the band to the end for at least the last 10 %
/// of its steps (two states at the least); one that only ends inside has not.
#[test]
fn settling_needs_a_stay_inside_the_band_not_a_last_state() {
    let loop_of = |x: &[f64]| closed_loop::ClosedLoop {
        d: 1,
        p: 1,
        states: x.to_vec(),
        inputs: vec![0.0; x.len() - 1],
        solve_seconds: vec![0.0; x.len() - 1],
        iterations: vec![0; x.len() - 1],
        qps: vec![1; x.len() - 1],
        prediction_error: vec![0.0; x.len() - 1],
    };
    let tr = |x: &[f64]| closed_loop::tracking(&loop_of(x), &[0.0], &[0], 0.1, 0.5).settle_time;
    // Ten steps: outside until the last state, then until the last two.
    let mut x = vec![1.0; 11];
    x[10] = 0.0;
    assert_eq!(tr(&x), None);
    x[9] = 0.0;
    assert_eq!(tr(&x), Some(4.5));
    assert_eq!(tr(&[0.0; 11]), Some(0.0));
    // Forty steps: the last 10 % (4 states) must be inside.
    let mut x = vec![1.0; 41];
    for v in &mut x[38..] {
        *v = 0.05;
    }
    assert_eq!(tr(&x), None);
    x[37] = 0.0;
    assert_eq!(tr(&x), Some(18.5));
}

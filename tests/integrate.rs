//! RK4 (and RK8) with switch location: order, exactness on linear problems, and one-step accuracy
//! of the switched three-cable system against a much finer reference.

mod common;

use bkde::integrate::RkMethod;
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, Pendulum, PendulumParams, System};
use bkde::{Cpu, Error, Integrator};
use common::{max_abs_diff, LinearOscillator};

#[test]
fn one_rk4_step_of_a_linear_ode_is_the_degree_4_taylor_polynomial_of_exp() {
    // For ẋ = L x, one RK4 step of size h is exactly Σ_{k<=4} (hL)^k / k! applied to x.
    let sys = LinearOscillator::new();
    let h = sys.dt;
    let l = sys.matrix();
    let mul = |a: [[f64; 2]; 2], b: [[f64; 2]; 2]| {
        let mut c = [[0.0; 2]; 2];
        for i in 0..2 {
            for j in 0..2 {
                c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
            }
        }
        c
    };
    let mut term = [[1.0, 0.0], [0.0, 1.0]];
    let mut taylor = term;
    for k in 1..=4 {
        term = mul(term, l);
        let scale = h.powi(k) / (1..=k).product::<i32>() as f64;
        for i in 0..2 {
            for j in 0..2 {
                taylor[i][j] += scale * term[i][j];
            }
        }
    }
    let x0 = [0.7, -1.3];
    let got = Integrator::new(1).unwrap().flow_map(&sys, &x0).unwrap();
    let want = [
        taylor[0][0] * x0[0] + taylor[0][1] * x0[1],
        taylor[1][0] * x0[0] + taylor[1][1] * x0[1],
    ];
    // A handful of roundings of O(1) terms.
    assert!(max_abs_diff(&got, &want) < 1e-15, "{got:?} vs {want:?}");
}

#[test]
fn rk4_is_fourth_order_on_the_pendulum() {
    // Halving h cuts the one-dt error ~16x on a smooth system.
    let sys = Pendulum::new(PendulumParams {
        dt: 0.5,
        ..Default::default()
    })
    .unwrap();
    let x0 = [2.5, -1.0, 1.0, 3.0, -3.0, 0.5];
    let reference = Integrator::new(4096).unwrap().flow_map(&sys, &x0).unwrap();
    let err = |n: usize| {
        let out = Integrator::new(n).unwrap().flow_map(&sys, &x0).unwrap();
        max_abs_diff(&out, &reference)
    };
    let errors: Vec<f64> = [4usize, 8, 16, 32].iter().map(|&n| err(n)).collect();
    for w in errors.windows(2) {
        let ratio = w[0] / w[1];
        // 2^4 = 16; the asymptotic regime is reached within these step sizes.
        assert!(
            (13.0..19.0).contains(&ratio),
            "errors {errors:?}, ratio {ratio}"
        );
    }
}

/// The eighth-order tableau: its weights satisfy the quadrature conditions
/// `Σ b_i c_i^k = 1/(k + 1)` for `k < 8`, the rows of `A` sum to `c`, and the local error
/// of one step on the pendulum falls like `h^9` (against the same method at 64 substeps).
#[test]
fn rk8_is_eighth_order_on_the_pendulum() {
    let t = &bkde::integrate::RK8;
    assert_eq!(t.order, 8);
    for k in 0..8 {
        let q: f64 = t.b.iter().zip(&t.c).map(|(b, c)| b * c.powi(k)).sum();
        assert!((q - 1.0 / (k + 1) as f64).abs() < 1e-14, "k = {k}: {q}");
    }
    for (row, c) in t.a.iter().zip(&t.c) {
        assert!((row.iter().sum::<f64>() - c).abs() < 1e-14);
    }
    // The local error of one step of size h falls like h^9 (halving: ~512x).
    let x0 = [2.5, -1.0];
    let one_step_error = |h: f64| {
        let sys = Pendulum::new(PendulumParams {
            dt: h,
            ..Default::default()
        })
        .unwrap();
        let rk8 = |n: usize| {
            Integrator::new(n)
                .unwrap()
                .with_method(RkMethod::Rk8)
                .flow_map(&sys, &x0)
                .unwrap()
        };
        max_abs_diff(&rk8(1), &rk8(64))
    };
    // Step sizes 0.8 .. 0.1: the least-squares slope of log(error) on log(h).
    let hs = [0.8, 0.4, 0.2, 0.1];
    let errors: Vec<f64> = hs.iter().map(|&h| one_step_error(h)).collect();
    let (lx, ly): (Vec<f64>, Vec<f64>) = hs
        .iter()
        .zip(&errors)
        .map(|(h, e)| (h.ln(), e.ln()))
        .unzip();
    let (mx, my) = (lx.iter().sum::<f64>() / 4.0, ly.iter().sum::<f64>() / 4.0);
    let slope = lx
        .iter()
        .zip(&ly)
        .map(|(x, y)| (x - mx) * (y - my))
        .sum::<f64>()
        / lx.iter().map(|x| (x - mx) * (x - mx)).sum::<f64>();
    // Local order 9, reached from above at these steps (a 7th-order method gives 8).
    assert!(
        (8.6..10.5).contains(&slope),
        "errors {errors:?}, slope {slope}"
    );
    eprintln!("RK8 one-step errors {errors:?}, slope {slope}");
    // At the pendulum's own dt and substeps, RK8 is the exact flow to rounding where RK4
    // is not: a check of the two against each other (RK4's error ~1e-11 a step).
    let own = Pendulum::new(PendulumParams::default()).unwrap();
    let x0 = [2.5, -1.0, 1.0, 3.0, -3.0, 0.5];
    let exact = Integrator::new(20)
        .unwrap()
        .with_method(RkMethod::Rk8)
        .flow_map(&own, &x0)
        .unwrap();
    let fine = Integrator::new(640)
        .unwrap()
        .with_method(RkMethod::Rk8)
        .flow_map(&own, &x0)
        .unwrap();
    let rk4 = Integrator::new(20).unwrap().flow_map(&own, &x0).unwrap();
    // Rounding over 640 steps against 20: ~1e-14.
    assert!(
        max_abs_diff(&exact, &fine) < 1e-13,
        "{:e}",
        max_abs_diff(&exact, &fine)
    );
    assert!(
        max_abs_diff(&rk4, &fine) > 1e-12,
        "{:e}",
        max_abs_diff(&rk4, &fine)
    );
}

#[test]
fn damped_systems_lose_energy_over_one_step() {
    let systems: [Box<dyn System>; 2] = [
        Box::new(Pendulum::new(PendulumParams::default()).unwrap()),
        Box::new(Cable3::new(Cable3Params::default()).unwrap()),
    ];
    for sys in &systems {
        let set = sample(
            &Cpu,
            sys.as_ref(),
            SampleRequest::Accepted(2_000),
            0,
            &|_| {},
        )
        .unwrap();
        let fx = Integrator::for_system(sys.as_ref())
            .flow_map(sys.as_ref(), &set.states)
            .unwrap();
        for (x, y) in set
            .states
            .chunks_exact(sys.dim())
            .zip(fx.chunks_exact(sys.dim()))
        {
            // dH/dt = -b |v|^2 <= 0; allow the integrator's own error (~1e-9 per step).
            assert!(
                sys.energy(y) <= sys.energy(x) + 1e-7,
                "{}: H rose from {} to {}",
                sys.name(),
                sys.energy(x),
                sys.energy(y)
            );
        }
    }
}

/// One dt of the three-cable system at the default substeps, with switch location, against
/// the same integrator at 2000 substeps (its error there is ~1e-14, from the measured
/// fourth-order convergence), cross-checked against plain RK4 at 20000 substeps, which is
/// independent of the event logic and accurate to ~3e-9 (its switch error falls like h^2).
#[test]
fn cable3_one_step_error_is_about_1e_9_with_switch_location() {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(400), 0, &|_| {}).unwrap();
    let x = &set.states;
    let reference = Integrator::new(2000).unwrap().flow_map(&sys, x).unwrap();
    let independent = Integrator::new(20_000)
        .unwrap()
        .with_switch_location(false)
        .flow_map(&sys, x)
        .unwrap();
    assert!(max_abs_diff(&reference, &independent) < 1e-8);

    let mut s = [0.0; 3];
    let mut crossing = 0;
    let (mut err_cross, mut err_smooth, mut err_plain_cross) = (0.0f64, 0.0f64, 0.0f64);
    let located = Integrator::for_system(&sys).flow_map(&sys, x).unwrap();
    let plain = Integrator::new(10)
        .unwrap()
        .with_switch_location(false)
        .flow_map(&sys, x)
        .unwrap();
    for k in 0..set.len() {
        let r = &reference[6 * k..6 * k + 6];
        let crosses = sys.mode(&x[6 * k..6 * k + 6], &mut s) != sys.mode(r, &mut s.clone());
        let e = max_abs_diff(&located[6 * k..6 * k + 6], r);
        if crosses {
            crossing += 1;
            err_cross = err_cross.max(e);
            err_plain_cross = err_plain_cross.max(max_abs_diff(&plain[6 * k..6 * k + 6], r));
        } else {
            err_smooth = err_smooth.max(e);
        }
    }
    // About 15 % of sampled states change mode within one dt (the measurement).
    let frac = crossing as f64 / set.len() as f64;
    assert!((0.08..0.25).contains(&frac), "crossing fraction {frac}");
    // Measured: ~1.2e-9 at switches and ~1e-9 elsewhere at 100 substeps.
    assert!(err_cross < 5e-9, "max error at switches {err_cross:e}");
    assert!(
        err_smooth < 5e-9,
        "max error away from switches {err_smooth:e}"
    );
    // Plain RK4 at h = dt/10 is off by ~1e-3 at switches: location is what fixes it.
    assert!(
        err_plain_cross > 1e-4,
        "plain RK4 at switches {err_plain_cross:e}"
    );
}

#[test]
fn switch_location_converges_at_fourth_order() {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(200), 0, &|_| {}).unwrap();
    let reference = Integrator::new(2000)
        .unwrap()
        .flow_map(&sys, &set.states)
        .unwrap();
    let err = |n| {
        max_abs_diff(
            &Integrator::new(n)
                .unwrap()
                .flow_map(&sys, &set.states)
                .unwrap(),
            &reference,
        )
    };
    let (e20, e40) = (err(20), err(40));
    // Without location the per-switch error would only fall 4x; with it, ~16x.
    assert!(e20 / e40 > 10.0, "e20 {e20:e}, e40 {e40:e}");
}

#[test]
fn trajectories_repeat_the_flow_map() {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(20), 0, &|_| {}).unwrap();
    let integ = Integrator::for_system(&sys);
    let traj = integ.trajectories(&sys, &set.states, 3).unwrap();
    let mut x = set.states.clone();
    for t in 1..=3 {
        x = integ.flow_map(&sys, &x).unwrap();
        for k in 0..20 {
            assert_eq!(traj.state(k, t), &x[6 * k..6 * k + 6]);
        }
    }
}

/// The equilibria are rest states: the vector field vanishes there (to rounding of the
/// cable forces, ~k · 1e-16), and a trajectory started near one settles onto it
/// (damped, 5,000 steps = 100 s for cable3: the slowest mode decays as e^{-b t / 2} ≈ 3e-7).
#[test]
fn equilibria_are_rest_states_that_trajectories_settle_on() {
    let systems: Vec<Box<dyn System>> = vec![
        Box::new(Pendulum::new(PendulumParams::default()).unwrap()),
        Box::new(Cable3::new(Cable3Params::default()).unwrap()),
    ];
    for sys in systems {
        let eq = sys
            .equilibrium()
            .expect("both systems know their rest state");
        let d = sys.dim();
        let mut scratch = vec![0.0; sys.n_switches()];
        let mut dx = vec![0.0; d];
        sys.rhs(&eq, sys.mode(&eq, &mut scratch), &mut dx);
        assert!(
            dx.iter().all(|v| v.abs() < 1e-11),
            "{}: f(x_eq) = {dx:?}",
            sys.name()
        );
        let integ = Integrator::for_system(sys.as_ref());
        let mut x: Vec<f64> = eq
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i < d / 2 { 0.01 } else { 0.0 })
            .collect();
        for _ in 0..5000 {
            x = integ.flow_map(sys.as_ref(), &x).unwrap();
        }
        assert!(
            max_abs_diff(&x, &eq) < 1e-5,
            "{}: {x:?} vs {eq:?}",
            sys.name()
        );
    }
    let eq = Cable3::new(Cable3Params::default())
        .unwrap()
        .equilibrium()
        .unwrap();
    assert!((eq[2] + 0.8682).abs() < 1e-4, "{}", eq[2]);
}

#[test]
fn bad_integrator_inputs_are_errors() {
    assert!(Integrator::new(0).is_err());
    let sys = Pendulum::new(PendulumParams::default()).unwrap();
    let integ = Integrator::for_system(&sys);
    assert!(matches!(
        integ.flow_map(&sys, &[]),
        Err(Error::EmptySampleSet(_))
    ));
    assert!(matches!(
        integ.flow_map(&sys, &[1.0, 2.0, 3.0]),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        integ.flow_map(&sys, &[1.0, f64::NAN]),
        Err(Error::NonFinite { .. })
    ));
    assert!(Pendulum::new(PendulumParams {
        dt: 0.0,
        ..Default::default()
    })
    .is_err());
    assert!(Pendulum::new(PendulumParams {
        dt: f64::NAN,
        ..Default::default()
    })
    .is_err());
    assert!(Cable3::new(Cable3Params {
        dt: -0.02,
        ..Default::default()
    })
    .is_err());
    assert!(Cable3::new(Cable3Params {
        damping: -1.0,
        ..Default::default()
    })
    .is_err());
}

/// A backend that keeps the trait's default `trajectories` (as a GPU backend may).
struct FlowOnly;

impl bkde::Compute for FlowOnly {
    fn name(&self) -> String {
        "flow-only".into()
    }
    fn sample_block(
        &self,
        sys: &dyn System,
        start: u64,
        count: u64,
    ) -> bkde::Result<bkde::sampling::SampleBlock> {
        Cpu.sample_block(sys, start, count)
    }
    fn flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
    ) -> bkde::Result<Vec<f64>> {
        Cpu.flow_map(sys, integrator, states)
    }
    fn forced_flow_map(
        &self,
        sys: &dyn System,
        integrator: &Integrator,
        states: &[f64],
        inputs: &[f64],
    ) -> bkde::Result<Vec<f64>> {
        Cpu.forced_flow_map(sys, integrator, states, inputs)
    }
    fn gram(&self, obs: &dyn bkde::Observables, x: &[f64], fx: &[f64]) -> bkde::Result<bkde::Gram> {
        Cpu.gram(obs, x, fx)
    }
    fn gram_lifted(&self, m: usize, z: &[f64], zf: &[f64]) -> bkde::Result<bkde::Gram> {
        Cpu.gram_lifted(m, z, zf)
    }
    fn reduction<'a>(
        &'a self,
        obs: &'a dyn bkde::Observables,
        solver: bkde::Solver,
    ) -> bkde::Result<Box<dyn bkde::backend::Reduction + 'a>> {
        Cpu.reduction(obs, solver)
    }
}

#[test]
fn the_default_trajectories_of_a_backend_equal_the_cpu_ones() {
    use bkde::Compute;
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(30), 0, &|_| {}).unwrap();
    let integ = Integrator::for_system(&sys);
    let a = FlowOnly.trajectories(&sys, &integ, &set.states, 4).unwrap();
    let b = Cpu.trajectories(&sys, &integ, &set.states, 4).unwrap();
    assert_eq!(a, b);
    // Consecutive pairs for classic EDMD: 4 per trajectory.
    let (x, fx) = b.pairs();
    assert_eq!((x.len(), fx.len()), (30 * 4 * 6, 30 * 4 * 6));
    assert_eq!(&x[6..12], b.state(0, 1));
    assert_eq!(&fx[..6], b.state(0, 1));
}

/// A system that asks for lanes but keeps `System::rhs_lanes`' default (one call per lane)
/// is integrated in lockstep exactly as the system itself one state at a time: the
/// built-in cable3 (switches, inputs) wrapped so.
#[derive(Debug)]
struct InLanes(Cable3);

impl System for InLanes {
    fn name(&self) -> &'static str {
        "cable3-in-lanes"
    }
    fn state_names(&self) -> &'static [&'static str] {
        self.0.state_names()
    }
    fn dt(&self) -> f64 {
        self.0.dt()
    }
    fn default_substeps(&self) -> usize {
        self.0.default_substeps()
    }
    fn h_max(&self) -> f64 {
        self.0.h_max()
    }
    fn bounds(&self) -> &[bkde::system::Interval] {
        self.0.bounds()
    }
    fn energy(&self, x: &[f64]) -> f64 {
        self.0.energy(x)
    }
    fn n_switches(&self) -> usize {
        self.0.n_switches()
    }
    fn switch_values(&self, x: &[f64], out: &mut [f64]) {
        self.0.switch_values(x, out)
    }
    fn rhs(&self, x: &[f64], mode: bkde::system::Mode, dx: &mut [f64]) {
        self.0.rhs(x, mode, dx)
    }
    fn params(&self) -> serde_json::Value {
        self.0.params()
    }
    fn input_names(&self) -> &'static [&'static str] {
        self.0.input_names()
    }
    fn input_bounds(&self) -> &[bkde::system::Interval] {
        self.0.input_bounds()
    }
    fn rhs_forced(&self, x: &[f64], u: &[f64], mode: bkde::system::Mode, dx: &mut [f64]) {
        self.0.rhs_forced(x, u, mode, dx)
    }
    fn switch_values_forced(&self, x: &[f64], u: &[f64], out: &mut [f64]) {
        self.0.switch_values_forced(x, u, out)
    }
    fn prefers_lanes(&self) -> bool {
        true
    }
}

#[test]
fn the_default_lanes_integrate_as_the_system_does_one_state_at_a_time() {
    let cable = Cable3::new(Cable3Params::default()).unwrap();
    let lanes = InLanes(Cable3::new(Cable3Params::default()).unwrap());
    let set = sample(&Cpu, &cable, SampleRequest::Accepted(501), 0, &|_| {}).unwrap();
    let u: Vec<f64> = (0..501 * 3)
        .map(|k| 0.05 * ((k as f64 * 0.37).sin()))
        .collect();
    let integ = Integrator::new(10).unwrap();
    assert_eq!(
        integ.flow_map(&lanes, &set.states).unwrap(),
        integ.flow_map(&cable, &set.states).unwrap()
    );
    assert_eq!(
        integ.forced_flow_map(&lanes, &set.states, &u).unwrap(),
        integ.forced_flow_map(&cable, &set.states, &u).unwrap()
    );
    assert_eq!(
        integ.trajectories(&lanes, &set.states, 4).unwrap(),
        integ.trajectories(&cable, &set.states, 4).unwrap()
    );
}

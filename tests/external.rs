//! Systems of user functions ([`ExternalSystem`]): a black box that imitates a built-in
//! gives the built-in's samples, flow maps, trajectories and fitted `A` bit for bit, its
//! right-hand side integrated over whole blocks equals the one-state integrator, in-memory
//! pairs fit like sampled ones, and a failing or non-finite function is an error naming
//! the block of states.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use bkde::data::{ArrayData, DataFile};
use bkde::error::Error;
use bkde::experiment::edmd::{fit_model, EdmdConfig};
use bkde::experiment::Env;
use bkde::integrate::{Integrator, RkMethod};
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{
    BlockFn, DynamicsKind, ExternalSpec, ExternalSystem, Mode, System, SystemKind, SystemOptions,
    SystemSpec,
};
use bkde::{Compute, Cpu};

fn pendulum() -> Box<dyn System> {
    SystemKind::Pendulum
        .build(SystemOptions::default())
        .unwrap()
}

/// The spec of a black box with the built-in `sys`'s names, boxes, `dt` and `H_max`.
fn spec_of(sys: &dyn System, block: usize) -> ExternalSpec {
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    ExternalSpec {
        input_names: names(sys.input_names()),
        input_bounds: sys.input_bounds().to_vec(),
        h_max: Some(sys.h_max()),
        substeps: sys.default_substeps(),
        block,
        ..ExternalSpec::new(
            "imitation",
            names(sys.state_names()),
            sys.bounds().to_vec(),
            sys.dt(),
        )
    }
}

/// The built-in's energy, one value per state.
fn energy_of(sys: Arc<dyn System>) -> Box<dyn BlockFn> {
    Box::new(move |x: &[f64], _: &[f64], out: &mut [f64]| {
        for (h, p) in out.iter_mut().zip(x.chunks_exact(sys.dim())) {
            *h = sys.energy(p);
        }
        Ok(())
    })
}

/// A black box calling the built-in pendulum: its flow map (`FlowMap`) or its right-hand
/// side state by state (`Rhs`), counting the calls and the largest block seen.
fn imitation(
    kind: DynamicsKind,
    block: usize,
    calls: Arc<AtomicUsize>,
    widest: Arc<AtomicUsize>,
) -> ExternalSystem {
    let sys: Arc<dyn System> = Arc::from(pendulum());
    let integrator = Integrator::for_system(sys.as_ref());
    let s = sys.clone();
    let dynamics: Box<dyn BlockFn> = Box::new(move |x: &[f64], u: &[f64], out: &mut [f64]| {
        calls.fetch_add(1, Ordering::Relaxed);
        widest.fetch_max(x.len() / s.dim(), Ordering::Relaxed);
        match kind {
            DynamicsKind::FlowMap => {
                let y = if u.is_empty() {
                    integrator.flow_map(s.as_ref(), x)?
                } else {
                    integrator.forced_flow_map(s.as_ref(), x, u)?
                };
                out.copy_from_slice(&y);
            }
            DynamicsKind::Rhs => {
                let (d, p) = (s.dim(), s.input_dim());
                for (k, (row, dx)) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
                    if u.is_empty() {
                        s.rhs(row, 0 as Mode, dx);
                    } else {
                        s.rhs_forced(row, &u[k * p..(k + 1) * p], 0, dx);
                    }
                }
            }
        }
        Ok(())
    });
    ExternalSystem::new(
        spec_of(sys.as_ref(), block),
        Some((kind, dynamics)),
        Some(energy_of(sys)),
    )
    .unwrap()
}

fn counters() -> (Arc<AtomicUsize>, Arc<AtomicUsize>) {
    (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)))
}

#[test]
fn a_black_box_flow_map_gives_the_builtin_samples_pairs_and_fit_bit_for_bit() {
    let (calls, widest) = counters();
    let ext = imitation(DynamicsKind::FlowMap, 5000, calls.clone(), widest.clone());
    let builtin = pendulum();

    // The paper's pendulum set: the energy called on blocks gives the same 51,558 states.
    let ours = sample(&Cpu, &ext, SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    let theirs = sample(
        &Cpu,
        builtin.as_ref(),
        SampleRequest::Raw(80_000),
        0,
        &|_| {},
    )
    .unwrap();
    assert_eq!(ours.len(), 51_558);
    assert_eq!(ours, theirs);

    let integrator = Integrator::for_system(&ext);
    let fx = Cpu.flow_map(&ext, &integrator, &ours.states).unwrap();
    let reference = Cpu
        .flow_map(
            builtin.as_ref(),
            &Integrator::for_system(builtin.as_ref()),
            &theirs.states,
        )
        .unwrap();
    assert_eq!(fx, reference);
    // One call per block of at most 5000 states.
    assert_eq!(calls.load(Ordering::Relaxed), 51_558usize.div_ceil(5000));
    assert_eq!(widest.load(Ordering::Relaxed), 5000);

    // The experiment layer takes it like any system: the same A as the built-in's.
    let mut config = EdmdConfig::new(SystemSpec::External(ext.clone()));
    config.samples = SampleRequest::Raw(80_000);
    let a = fit_model(&config, &Env::cpu()).unwrap();
    let b = fit_model(&EdmdConfig::new(SystemKind::Pendulum), &Env::cpu()).unwrap();
    assert_eq!(a.n_samples, 51_558);
    assert_eq!(a.model.a, b.model.a);
    assert_eq!(a.config.system.to_string(), "external:imitation");
}

#[test]
fn a_black_box_right_hand_side_integrates_over_blocks_as_the_one_state_integrator_does() {
    let builtin = pendulum();
    assert_eq!(builtin.n_switches(), 0, "no switch location to differ by");
    let (calls, widest) = counters();
    let ext = imitation(DynamicsKind::Rhs, 300, calls, widest.clone());
    let x0 = sample(
        &Cpu,
        builtin.as_ref(),
        SampleRequest::Accepted(1000),
        7,
        &|_| {},
    )
    .unwrap()
    .states;
    for method in [RkMethod::Rk4, RkMethod::Rk8] {
        let ours = Integrator::new(7).unwrap().with_method(method);
        let theirs = Integrator::new(7).unwrap().with_method(method);
        assert_eq!(
            ours.flow_map(&ext, &x0).unwrap(),
            theirs.flow_map(builtin.as_ref(), &x0).unwrap(),
            "{method}"
        );
        let a = ours.trajectories(&ext, &x0, 12).unwrap();
        let b = theirs.trajectories(builtin.as_ref(), &x0, 12).unwrap();
        assert_eq!(a, b, "{method}");
    }
    // Forced: each state's input held, and input sequences.
    let u: Vec<f64> = (0..1000).map(|k| ((k as f64) * 0.37).sin() * 5.0).collect();
    let integrator = Integrator::for_system(builtin.as_ref());
    assert_eq!(
        integrator.forced_flow_map(&ext, &x0, &u).unwrap(),
        integrator
            .forced_flow_map(builtin.as_ref(), &x0, &u)
            .unwrap()
    );
    let seq: Vec<f64> = (0..1000 * 5)
        .map(|k| ((k as f64) * 0.11).cos() * 3.0)
        .collect();
    assert_eq!(
        integrator.forced_trajectories(&ext, &x0, &seq, 5).unwrap(),
        integrator
            .forced_trajectories(builtin.as_ref(), &x0, &seq, 5)
            .unwrap()
    );
    // The right-hand side saw whole blocks of the system's size, never more.
    assert_eq!(widest.load(Ordering::Relaxed), 300);
}

#[test]
fn pairs_in_memory_fit_the_a_of_the_same_pairs_sampled() {
    let sys = pendulum();
    let set = sample(&Cpu, sys.as_ref(), SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    let fx = Cpu
        .flow_map(
            sys.as_ref(),
            &Integrator::for_system(sys.as_ref()),
            &set.states,
        )
        .unwrap();
    let mut config = EdmdConfig::new(SystemKind::Pendulum);
    config.data = Some(DataFile::Arrays(
        ArrayData::new(2, 0, set.states.clone(), Vec::new(), fx).unwrap(),
    ));
    let a = fit_model(&config, &Env::cpu()).unwrap();
    let b = fit_model(&EdmdConfig::new(SystemKind::Pendulum), &Env::cpu()).unwrap();
    assert_eq!(a.model.a, b.model.a);
    assert_eq!(a.data.kind, "arrays");
    assert_eq!(a.data.pairs, 51_558);

    // Bad arrays are errors before any fit.
    let e = ArrayData::new(2, 0, vec![0.0; 10], Vec::new(), vec![0.0; 8]).unwrap_err();
    assert!(e.to_string().contains("next states"), "{e}");
    let mut y = vec![0.0; 10];
    y[7] = f64::NAN;
    let e = ArrayData::new(2, 0, vec![0.0; 10], Vec::new(), y).unwrap_err();
    assert!(e.to_string().contains("row 3, column 1"), "{e}");
    let e = ArrayData::new(2, 0, vec![0.0; 4], Vec::new(), vec![0.0; 4]).unwrap_err();
    assert!(e.to_string().contains("fewer than the 3"), "{e}");
}

fn bare(dynamics: Option<(DynamicsKind, Box<dyn BlockFn>)>, block: usize) -> ExternalSystem {
    let spec = ExternalSpec {
        block,
        ..ExternalSpec::new(
            "box",
            vec!["a".into(), "b".into()],
            vec![bkde::system::Interval::new(-1.0, 1.0); 2],
            0.1,
        )
    };
    ExternalSystem::new(spec, dynamics, None).unwrap()
}

#[test]
fn a_failing_or_non_finite_function_is_an_error_naming_the_block() {
    let failing: Box<dyn BlockFn> = Box::new(|x: &[f64], _: &[f64], out: &mut [f64]| {
        if x.iter().any(|&v| v > 0.9) {
            return Err(Error::Config("the simulator crashed".into()));
        }
        out.copy_from_slice(x);
        Ok(())
    });
    let sys = bare(Some((DynamicsKind::FlowMap, failing)), 100);
    let x0: Vec<f64> = (0..1000).map(|k| k as f64 / 1000.0 - 0.05).collect();
    let e = Integrator::new(1).unwrap().flow_map(&sys, &x0).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            Error::External {
                first: 400,
                last: 500,
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("flow map") && msg.contains("the simulator crashed"),
        "{msg}"
    );

    let nan: Box<dyn BlockFn> = Box::new(|x: &[f64], _: &[f64], out: &mut [f64]| {
        out.copy_from_slice(x);
        out[3] = f64::NAN;
        Ok(())
    });
    let sys = bare(Some((DynamicsKind::Rhs, nan)), 64);
    let e = Integrator::new(1)
        .unwrap()
        .flow_map(&sys, &x0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("right-hand side") && e.contains("returned NaN for state 1"),
        "{e}"
    );

    // A data-only system samples its box but is never integrated.
    let data = bare(None, 64);
    let set = sample(&Cpu, &data, SampleRequest::Raw(100), 0, &|_| {}).unwrap();
    assert_eq!(set.len(), 100, "no energy: the region is the box");
    let e = Integrator::new(1)
        .unwrap()
        .flow_map(&data, &x0)
        .unwrap_err();
    assert!(matches!(e, Error::NoDynamics { .. }), "{e}");
    // The energy's failures reach the sampler.
    let bad_energy: Box<dyn BlockFn> = Box::new(|_: &[f64], _: &[f64], out: &mut [f64]| {
        out.fill(f64::INFINITY);
        Ok(())
    });
    let spec = ExternalSpec {
        h_max: Some(1.0),
        ..ExternalSpec::new(
            "e",
            vec!["a".into()],
            vec![bkde::system::Interval::new(0.0, 1.0)],
            0.1,
        )
    };
    // Checked on load at Halton points of the box, as a system file's expressions are.
    let e = ExternalSystem::new(spec.clone(), None, Some(bad_energy))
        .unwrap_err()
        .to_string();
    assert!(e.contains("energy") && e.contains("inf"), "{e}");
    // An energy that fails only away from the probe points reaches the sampler.
    let late: Box<dyn BlockFn> = Box::new(|x: &[f64], _: &[f64], out: &mut [f64]| {
        for (o, v) in out.iter_mut().zip(x) {
            *o = if *v > 0.99999 { f64::INFINITY } else { 0.0 };
        }
        Ok(())
    });
    let sys = ExternalSystem::new(spec, None, Some(late)).unwrap();
    let e = sample(&Cpu, &sys, SampleRequest::Raw(200_000), 0, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("energy") && e.contains("inf"), "{e}");
}

#[test]
fn bad_specs_are_refused() {
    let interval = bkde::system::Interval::new(-1.0, 1.0);
    let base = ExternalSpec::new("s", vec!["a".into(), "b".into()], vec![interval; 2], 0.1);
    let check = |spec: ExternalSpec, energy: bool, want: &str| {
        let e: Option<Box<dyn BlockFn>> = energy.then(|| {
            Box::new(|_: &[f64], _: &[f64], o: &mut [f64]| {
                o.fill(0.0);
                Ok(())
            }) as Box<dyn BlockFn>
        });
        let msg = ExternalSystem::new(spec, None, e).unwrap_err().to_string();
        assert!(msg.contains(want), "{want}: {msg}");
    };
    check(
        ExternalSpec {
            state_names: vec!["a".into(), "a".into()],
            ..base.clone()
        },
        false,
        "distinct",
    );
    check(
        ExternalSpec {
            bounds: vec![interval],
            ..base.clone()
        },
        false,
        "2 intervals",
    );
    check(
        ExternalSpec {
            bounds: vec![interval, bkde::system::Interval::new(1.0, 1.0)],
            ..base.clone()
        },
        false,
        "lo < hi",
    );
    check(
        ExternalSpec {
            dt: 0.0,
            ..base.clone()
        },
        false,
        "dt",
    );
    check(
        ExternalSpec {
            h_max: Some(1.0),
            ..base.clone()
        },
        false,
        "energy function",
    );
    check(base.clone(), true, "needs h_max");
    check(
        ExternalSpec {
            block: 0,
            ..base.clone()
        },
        false,
        "block size",
    );
    check(
        ExternalSpec {
            input_names: vec!["u".into()],
            ..base.clone()
        },
        false,
        "input box",
    );
    // Its name cannot be read back into a system.
    let e = "external:s".parse::<SystemSpec>().unwrap_err().to_string();
    assert!(e.contains("cannot be rebuilt"), "{e}");
}

#[test]
fn a_gpu_compute_samples_and_steps_a_black_box_on_the_host() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let (calls, widest) = counters();
    let ext = imitation(DynamicsKind::FlowMap, 4096, calls, widest);
    let a = sample(&gpu, &ext, SampleRequest::Raw(20_000), 0, &|_| {}).unwrap();
    let b = sample(&Cpu, &ext, SampleRequest::Raw(20_000), 0, &|_| {}).unwrap();
    assert_eq!(a, b);
    let integrator = Integrator::for_system(&ext);
    assert_eq!(
        gpu.flow_map(&ext, &integrator, &a.states).unwrap(),
        Cpu.flow_map(&ext, &integrator, &a.states).unwrap()
    );
    assert_eq!(
        gpu.trajectories(&ext, &integrator, &a.states[..200], 3)
            .unwrap(),
        Cpu.trajectories(&ext, &integrator, &a.states[..200], 3)
            .unwrap()
    );
}

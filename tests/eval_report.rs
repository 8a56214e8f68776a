//! Rollouts, error statistics, and the output writers.

mod common;

use bkde::compute::reduce;
use bkde::eval::{mae, predict, Rollout};
use bkde::kde::{solve, KdeOptions, Solver};
use bkde::report::{read_npy, write_npy, OutputDir};
use bkde::sampling::{sample, SampleRequest};
use bkde::{Cpu, Integrator, StateObservables, Trajectories};
use common::{max_abs_diff, LinearOscillator};

#[test]
fn an_exact_model_predicts_a_linear_system_both_ways() {
    let sys = LinearOscillator::new();
    let integ = Integrator::new(4).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(3_000), 1, &|_| {}).unwrap();
    let fx = integ.flow_map(&sys, &set.states).unwrap();
    let obs = StateObservables { dim: 2 };
    let factor = reduce(&Cpu, &obs, Solver::Qr, &set.states, &fx).unwrap();
    let model = solve(&factor, KdeOptions::default()).unwrap();
    let x0 = [0.5, 0.0, -0.2, 1.0, 0.9, -1.5];
    let truth = integ.trajectories(&sys, &x0, 50).unwrap();
    for r in Rollout::ALL {
        let pred = predict(&model.a, &obs, &x0, 50, r).unwrap();
        // 50 products with a matrix exact to ~1e-15: error grows linearly, ~1e-13.
        assert!(
            max_abs_diff(pred.as_slice(), truth.as_slice()) < 1e-12,
            "{r:?}"
        );
        let stats = mae(&pred, &truth).unwrap();
        assert!(stats.mean.iter().flatten().all(|&v| v < 1e-12));
    }
}

#[test]
fn mae_is_the_mean_and_population_std_of_absolute_errors() {
    let truth = Trajectories::from_vec(2, 2, 1, vec![0.0, 1.0, 0.0, 1.0]).unwrap();
    let pred = Trajectories::from_vec(2, 2, 1, vec![0.0, 2.0, 0.0, -2.0]).unwrap();
    let s = mae(&pred, &truth).unwrap();
    // Step 1 errors: |2-1| = 1 and |-2-1| = 3: mean 2, std 1.
    assert_eq!(s.mean, vec![vec![0.0], vec![2.0]]);
    assert_eq!(s.std, vec![vec![0.0], vec![1.0]]);
    let short = Trajectories::from_vec(2, 1, 1, vec![0.0, 0.0]).unwrap();
    assert!(mae(&short, &truth).is_err());
}

#[test]
fn npy_round_trips_and_has_numpys_header_layout() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.npy");
    let data: Vec<f64> = (0..12).map(|i| i as f64 * 0.5 - 1.0).collect();
    write_npy(&path, 3, 4, &data).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    assert_eq!((10 + header_len) % 64, 0, "data must start 64-byte aligned");
    assert_eq!(read_npy(&path).unwrap(), (3, 4, data));
}

#[test]
fn an_uncommitted_run_directory_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    {
        let out = OutputDir::create(&target).unwrap();
        std::fs::write(out.file("metrics.json"), "{}").unwrap();
        // Dropped here, as when a run fails half way.
    }
    assert!(!target.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    let out = OutputDir::create(&target).unwrap();
    std::fs::write(out.file("metrics.json"), "{}").unwrap();
    out.commit().unwrap();
    assert!(target.join("metrics.json").is_file());
    // A previous run is replaced.
    let again = OutputDir::create(&target).unwrap();
    std::fs::write(again.file("metrics.json"), "{\"v\": 2}").unwrap();
    again.commit().unwrap();
    assert_eq!(
        std::fs::read_to_string(target.join("metrics.json")).unwrap(),
        "{\"v\": 2}"
    );
    // Nothing is left beside it: no staging directory, no previous run set aside.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["run"]);
}

#[test]
fn a_failed_commit_keeps_the_previous_run() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    let first = OutputDir::create(&target).unwrap();
    std::fs::write(first.file("metrics.json"), "{\"v\": 1}").unwrap();
    first.commit().unwrap();
    // The staged directory vanishes before the commit (as if the disk refused the
    // rename): the commit fails, and the previous run is still in place.
    let second = OutputDir::create(&target).unwrap();
    std::fs::remove_dir_all(second.file("")).unwrap();
    assert!(second.commit().is_err());
    assert_eq!(
        std::fs::read_to_string(target.join("metrics.json")).unwrap(),
        "{\"v\": 1}"
    );
}

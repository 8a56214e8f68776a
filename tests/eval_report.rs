//! Rollouts, error statistics, and the output writers.

mod common;

use bkde::backend::reduce;
use bkde::fit::eval::{mae, predict, Model, Rollout};
use bkde::kde::{solve, KdeOptions, Solver};
use bkde::report::{read_npy, write_npy, Committed, OutputDir, RunMarker, RunStatus};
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
    for &r in <Rollout as bkde::util::choice::Choice>::ALL {
        let pred = predict(Model::autonomous(&model.a), &obs, &x0, 50, r).unwrap();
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

fn names_in(dir: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// Stages a run at `target` with `metrics.json` = `body` and commits it as `status`.
fn commit_run(target: &std::path::Path, body: &str, status: RunStatus) -> Committed {
    let out = OutputDir::create(target, "test").unwrap();
    std::fs::write(out.file("metrics.json"), body).unwrap();
    out.commit(status).unwrap()
}

fn metrics(dir: &std::path::Path) -> String {
    std::fs::read_to_string(dir.join("metrics.json")).unwrap()
}

#[test]
fn an_uncommitted_run_directory_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    {
        let out = OutputDir::create(&target, "test").unwrap();
        std::fs::write(out.file("metrics.json"), "{}").unwrap();
        // Dropped here, as when a run fails half way.
    }
    assert!(!target.exists());
    assert!(names_in(dir.path()).is_empty());
    let c = commit_run(&target, "{}", RunStatus::Complete);
    assert_eq!(c.path, target);
    assert_eq!(c.kept, None);
    let marker = RunMarker::read(&target).unwrap().unwrap();
    assert_eq!(marker.status, RunStatus::Complete);
    assert_eq!(marker.command, "test");
    // A previous run is replaced.
    commit_run(&target, "{\"v\": 2}", RunStatus::Complete);
    assert_eq!(metrics(&target), "{\"v\": 2}");
    // Nothing is left beside it: no staging directory, no previous run set aside.
    assert_eq!(names_in(dir.path()), ["run"]);
    assert_eq!(names_in(&target), [".bkde-run", "metrics.json"]);
}

#[test]
fn a_failed_commit_keeps_the_previous_run() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    commit_run(&target, "{\"v\": 1}", RunStatus::Complete);
    // The staged directory vanishes before the commit (as if the disk refused the
    // rename): the commit fails, and the previous run is still in place.
    let second = OutputDir::create(&target, "test").unwrap();
    std::fs::remove_dir_all(second.file("")).unwrap();
    assert!(second.commit(RunStatus::Complete).is_err());
    assert_eq!(metrics(&target), "{\"v\": 1}");
}

#[test]
fn a_failed_run_goes_beside_a_complete_one_and_replaces_a_failed_one() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    commit_run(&target, "good", RunStatus::Complete);
    let c = commit_run(&target, "bad 1", RunStatus::Failed);
    assert_eq!(c.path, dir.path().join("run.failed"));
    assert_eq!(c.kept.as_deref(), Some(target.as_path()));
    assert_eq!(metrics(&target), "good");
    assert_eq!(metrics(&c.path), "bad 1");
    // Again: the failed one beside it is replaced, the complete one still kept.
    commit_run(&target, "bad 2", RunStatus::Failed);
    assert_eq!(metrics(&dir.path().join("run.failed")), "bad 2");
    assert_eq!(names_in(dir.path()), ["run", "run.failed"]);
    // A failed run over a failed run replaces it; a complete one replaces anything.
    let other = dir.path().join("other");
    commit_run(&other, "bad", RunStatus::Failed);
    let c = commit_run(&other, "bad again", RunStatus::Failed);
    assert_eq!((c.path.as_path(), c.kept), (other.as_path(), None));
    commit_run(&other, "good", RunStatus::Complete);
    assert_eq!(metrics(&other), "good");
}

#[test]
fn only_directories_bkde_wrote_are_replaced() {
    let dir = tempfile::tempdir().unwrap();
    // A previous run's files without bkde's marker: someone else's directory.
    let foreign = dir.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("metrics.json"), "{}").unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let e = OutputDir::create(&foreign, "test").unwrap_err().to_string();
    assert!(e.contains("no .bkde-run marker"), "{e}");
    assert_eq!(
        std::fs::read_to_string(foreign.join("notes.txt")).unwrap(),
        "mine"
    );
    // A file, and a corrupt marker, are refused too; an empty directory is taken.
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    assert!(OutputDir::create(&file, "test").is_err());
    let corrupt = dir.path().join("corrupt");
    std::fs::create_dir(&corrupt).unwrap();
    std::fs::write(corrupt.join(".bkde-run"), "{").unwrap();
    let e = OutputDir::create(&corrupt, "test").unwrap_err().to_string();
    assert!(
        e.contains(".bkde-run") && e.contains("not a bkde run marker"),
        "{e}"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    commit_run(&empty, "{}", RunStatus::Complete);
    assert_eq!(metrics(&empty), "{}");
}

#[test]
fn what_dead_processes_left_is_cleaned_and_a_run_set_aside_is_restored() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("run");
    // A process that has exited: its PID is not alive.
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let alive = std::os::unix::process::parent_id();
    // Killed between setting the previous run aside and moving the new one in.
    let aside = dir.path().join(format!(".run.old-{dead}"));
    std::fs::create_dir(&aside).unwrap();
    std::fs::write(aside.join("metrics.json"), "previous").unwrap();
    let stale = dir.path().join(format!(".run.partial-{dead}"));
    std::fs::create_dir(&stale).unwrap();
    let stale_file = dir.path().join(format!(".run.partial-{dead}.tmp"));
    std::fs::write(&stale_file, "not a staging name").unwrap();
    let live = dir.path().join(format!(".run.partial-{alive}"));
    std::fs::create_dir(&live).unwrap();

    let out = OutputDir::create(&target, "test").unwrap();
    assert_eq!(metrics(&target), "previous", "the run set aside is back");
    assert!(!aside.exists() && !stale.exists());
    assert!(
        live.exists(),
        "a live process's staging directory is left alone"
    );
    assert!(stale_file.exists(), "only exact staging names are touched");
    drop(out);

    // Files: a dead process's partial file is removed when the same file is written.
    let csv = dir.path().join("x.csv");
    let stale_csv = dir.path().join(format!(".x.csv.partial-{dead}"));
    std::fs::write(&stale_csv, "half").unwrap();
    bkde::report::write_atomic(&csv, b"whole").unwrap();
    assert!(!stale_csv.exists());
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "whole");
}

#[test]
fn trajectories_in_bounded_pieces_equal_those_in_memory() {
    use bkde::integrate::trajectory::{collect, for_each_piece};
    let sys = LinearOscillator::new();
    let integ = Integrator::new(4).unwrap();
    let stepper = bkde::backend::FlowStepper {
        compute: &Cpu,
        sys: &sys,
        integrator: &integ,
    };
    let x0 = [1.0, 0.0, 0.5, -0.5, -0.2, 0.3];
    let steps = 37;
    let whole = collect(&stepper, &x0, steps).unwrap();
    assert_eq!(whole, integ.trajectories(&sys, &x0, steps).unwrap());
    // Budgets: all at once; two whole trajectories per piece; less than one trajectory
    // (runs of 5 steps of one trajectory at a time).
    for budget in [usize::MAX, 2 * (steps + 1) * 16 + 32, 5 * 16] {
        let mut rows = Vec::new();
        let mut next = (0, 0);
        for_each_piece(&stepper, &x0, steps, budget, |p| {
            assert!(
                p.states.len() * 8 <= budget,
                "{} values over {budget} bytes",
                p.states.len()
            );
            assert_eq!(p.states.len(), p.n * p.len * 2);
            assert_eq!((p.traj0, p.step0), next, "pieces in traj,step order");
            next = if p.step0 + p.len == steps + 1 {
                (p.traj0 + p.n, 0)
            } else {
                (p.traj0, p.step0 + p.len)
            };
            rows.extend_from_slice(p.states);
            Ok(())
        })
        .unwrap();
        assert_eq!(next, (3, 0));
        assert_eq!(rows, whole.as_slice(), "budget {budget}");
    }
}

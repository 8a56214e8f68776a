"""The Python package: arrays in and out, systems of Python functions, the EDMD
estimator, exceptions, and the GIL released during bkde's work."""

import inspect
import threading
import time

import numpy as np
import pytest

import bkde

G, B = 9.81, 0.3


@pytest.fixture(scope="module")
def pendulum():
    return bkde.System.builtin("pendulum")


def pendulum_rhs(x, u=None):
    dx = np.empty_like(x)
    dx[:, 0] = x[:, 1]
    dx[:, 1] = -G * np.sin(x[:, 0]) - B * x[:, 1]
    if u is not None:
        dx[:, 1] += u[:, 0]
    return dx


def pendulum_energy(x):
    return 0.5 * x[:, 1] ** 2 + G * (1.0 - np.cos(x[:, 0]))


def imitation(pendulum, **kw):
    """The built-in pendulum written as numpy functions."""
    args = dict(
        states=["theta", "theta_dot"],
        bounds=pendulum.bounds,
        dt=pendulum.dt,
        energy=pendulum_energy,
        h_max=pendulum.h_max,
        substeps=pendulum.substeps,
        name="numpy-pendulum",
    )
    args.update(kw)
    return bkde.System.from_function(**args)


def test_paper_sample_set(pendulum):
    x = bkde.sample(pendulum, 80_000, raw=True)
    assert x.shape == (51_558, 2) and x.dtype == np.float64 and x.flags.c_contiguous
    # The Halton points (radical inverses in bases 2 and 3) of indices 0..80000 in the box,
    # filtered by H <= H_max here: the same states, to the rounding of the sums (values of
    # magnitude <= 16, a few ulps).
    def radical_inverse(i, base):
        i, f, scale = i.copy(), np.zeros(len(i)), 1.0 / base
        while np.any(i > 0):
            f += (i % base) * scale
            i //= base
            scale /= base
        return f

    idx = np.arange(80_000)
    lo, hi = np.array(pendulum.bounds).T
    pts = lo + (hi - lo) * np.stack([radical_inverse(idx, 2), radical_inverse(idx, 3)], axis=1)
    keep = pendulum_energy(pts) <= pendulum.h_max
    assert keep.sum() == 51_558
    np.testing.assert_allclose(x, pts[keep], rtol=0, atol=1e-14)
    np.testing.assert_allclose(pendulum.energy(x), pendulum_energy(x), rtol=0, atol=1e-13)
    assert bkde.sample(pendulum, 1000).shape == (1000, 2)


def test_array_round_trips(pendulum):
    x = bkde.sample(pendulum, 200)
    y = bkde.flow_map(pendulum, x)
    # Fortran order, a strided view, another dtype and a list give the same numbers.
    assert np.array_equal(bkde.flow_map(pendulum, np.asfortranarray(x)), y)
    wide = np.zeros((200, 4))
    wide[:, ::2] = x
    assert np.array_equal(bkde.flow_map(pendulum, wide[:, ::2]), y)
    assert np.array_equal(bkde.flow_map(pendulum, x.tolist()), y)
    ints = np.array([[1, 0], [0, 2]], dtype=np.int32)
    assert np.array_equal(bkde.flow_map(pendulum, ints), bkde.flow_map(pendulum, ints.astype(float)))
    # One state of shape (d,) is one row.
    assert bkde.flow_map(pendulum, x[0]).shape == (1, 2)
    traj = bkde.simulate(pendulum, x[:3], 10)
    assert traj.shape == (3, 11, 2) and np.array_equal(traj[:, 0], x[:3])
    assert np.array_equal(traj[:, 1], y[:3])


def test_inputs(pendulum):
    x = bkde.sample(pendulum, 50)
    u = np.linspace(-5, 5, 50)[:, None]
    forced = bkde.flow_map(pendulum, x, u)
    assert not np.array_equal(forced, bkde.flow_map(pendulum, x))
    assert np.array_equal(bkde.flow_map(pendulum, x, np.zeros((50, 1))), bkde.flow_map(pendulum, x))
    seq = np.tile(u[:, None, :], (1, 4, 1))
    traj = bkde.simulate(pendulum, x, 4, seq)
    assert np.array_equal(traj[:, 1], forced)
    shared = bkde.simulate(pendulum, x, 4, np.ones((4, 1)))
    assert np.array_equal(shared, bkde.simulate(pendulum, x, 4, np.ones((50, 4, 1))))


def test_a_numpy_pendulum_equals_the_builtin(pendulum):
    reference = bkde.EDMD().fit(system=pendulum)
    for kind in ["rhs", "flow_map"]:
        if kind == "rhs":
            sys = imitation(pendulum, rhs=pendulum_rhs, block_size=10_000)
        else:
            sys = imitation(pendulum, flow_map=lambda x: bkde.flow_map(pendulum, x))
        assert sys.kind == "function"
        model = bkde.EDMD().fit(system=sys, samples=80_000)
        assert model.n_samples_ == 51_558
        np.testing.assert_allclose(model.A, reference.A, rtol=0, atol=1e-12)
    # With an input, bkde integrates f(x, u) as it integrates the built-in.
    forced = imitation(pendulum, rhs=pendulum_rhs, inputs=["torque"], input_bounds=[(-10, 10)])
    x = bkde.sample(pendulum, 300)
    u = np.cos(np.arange(300.0))[:, None]
    np.testing.assert_allclose(
        bkde.flow_map(forced, x, u), bkde.flow_map(pendulum, x, u), rtol=0, atol=1e-13
    )


def test_edmd_estimator(pendulum):
    model = bkde.EDMD("legendre", degree=12).fit(system=pendulum)
    assert model.A.shape == (model.n_observables_, model.n_observables_)
    assert model.dictionary_.startswith("legendre")
    assert model.eigenvalues_.dtype == np.complex128
    assert model.diagnostics_["rank"] <= model.n_observables_
    x0 = bkde.sample(pendulum, 20, start=10_000)
    truth = bkde.simulate(pendulum, x0, 50)
    err = model.error(truth)
    assert err.shape == (51, 2) and err[0].max() == 0.0 and err[-1].max() < 1e-3
    z = model.lift(x0)
    assert z.shape == (20, model.n_observables_) and np.array_equal(z[:, :2], x0)
    assert model.score(truth[:, 0], truth[:, 1]) > 0.999999
    # Pairs in memory: the same pairs give the same A as the QMC fit.
    x = bkde.sample(pendulum, 80_000, raw=True)
    from_pairs = bkde.EDMD("legendre", degree=12).fit(x, bkde.flow_map(pendulum, x), system=pendulum)
    assert np.array_equal(from_pairs.A, model.A)
    # Trajectories without a system: the box comes from the data.
    data_only = bkde.EDMD(n_rbf=30).fit(trajectories=truth)
    assert data_only.system_.kind == "function" and data_only.system_.has_dynamics is False
    assert data_only.predict(x0, 3).shape == (20, 4, 2)


def test_selection_reports_its_table(pendulum):
    model = bkde.EDMD(select=True, select_degrees=[8, 11], select_rbf=[0], select_rcond=[0.0]).fit(
        system=pendulum, samples=20_000
    )
    sel = model.selection_
    assert sel is not None and len(sel["scores"]) == 2
    assert model.dictionary_.startswith("legendre")


def test_untrusted_system_files_are_errors_not_crashes(tmp_path):
    # These shapes overflowed the stack of a later pass and killed the interpreter
    # (SIGSEGV, no message); each is now a ValueError naming the place and the limit.
    head = 'states = ["x"]\ndt = 0.01\n\n[rhs]\nx = "'
    tail = '"\n\n[box]\nx = [-1, 1]\n'
    for rhs, limit in [
        ("x" + " + x" * 29_999, "nests more than 1000 operations deep"),
        ("(" * 10_000 + "x" + ")" * 10_000, "parentheses and calls nest more than 1000 deep"),
        ("-" * 100_000 + "x", "nests more than 1000 operations deep"),
    ]:
        path = tmp_path / "deep.toml"
        path.write_text(head + rhs + tail)
        with pytest.raises(ValueError, match=r"deep\.toml:5:\d+: rhs\.x: .*" + limit):
            bkde.System.from_toml(path)
    path.write_text(head + "x" + tail + "#" * (2 << 20))
    with pytest.raises(ValueError, match="larger than 2 MiB, the limit for a system file"):
        bkde.System.from_toml(path)


def test_sizes_beyond_memory_raise_memory_error(pendulum):
    # 10^7 centres: a factor of 2e7 columns (3.2e15 bytes), refused before the allocation
    # that aborted the interpreter.
    with pytest.raises(MemoryError, match="do not fit in memory"):
        bkde.EDMD(n_rbf=10**7).fit(system=pendulum, samples=2_000)


def test_bad_input_raises(pendulum, tmp_path):
    with pytest.raises(ValueError, match="system"):
        bkde.System.builtin("pendulumm")
    with pytest.raises(FileNotFoundError):
        bkde.System.from_toml(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="dt"):
        bkde.System.builtin("pendulum", dt=-1.0)
    with pytest.raises(ValueError, match="sample count"):
        bkde.sample(pendulum, 0)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        bkde.flow_map(pendulum, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="not finite"):
        bkde.flow_map(pendulum, [[np.nan, 0.0]])
    with pytest.raises(ValueError, match="integration method"):
        bkde.flow_map(pendulum, [[0.0, 0.0]], integrator="euler")
    with pytest.raises(ValueError, match="not fitted"):
        bkde.EDMD().predict([[0.0, 0.0]])
    with pytest.raises(ValueError, match="dictionary"):
        bkde.EDMD("splines").fit(system=pendulum)
    with pytest.raises(ValueError, match="both"):
        bkde.System.from_function(states=["a"], bounds=[(0, 1)], dt=0.1, rhs=abs, flow_map=abs)
    with pytest.raises(TypeError, match="callable"):
        bkde.System.from_function(states=["a"], bounds=[(0, 1)], dt=0.1, rhs=3)
    with pytest.raises(ValueError, match="h_max"):
        bkde.System.from_function(states=["a"], bounds=[(0, 1)], dt=0.1, energy=lambda x: x[:, 0])
    with pytest.raises(ValueError, match="lo < hi"):
        bkde.System.from_function(states=["a"], bounds=[(1, 0)], dt=0.1)
    with pytest.raises(ValueError, match="width is finite"):
        bkde.System.from_function(states=["a"], bounds=[(-1e308, 1e308)], dt=0.1)
    with pytest.raises(ValueError, match=r"`a_next` is a pairs file's column of state `a`'s successor"):
        bkde.System.from_function(states=["a", "a_next"], bounds=[(0, 1), (0, 1)], dt=0.1)
    data_only = bkde.System.from_function(states=["a"], bounds=[(0, 1)], dt=0.1)
    with pytest.raises(ValueError, match="no dynamics"):
        bkde.simulate(data_only, [[0.5]], 3)


def box(**kw):
    return bkde.System.from_function(states=["a", "b"], bounds=[(-1, 1), (-1, 1)], dt=0.1, block_size=64, **kw)


def test_a_failing_user_function_names_the_block():
    def crashes(x):
        if np.any(x[:, 0] > 0.5):
            raise ValueError("the simulator crashed")
        return x

    x = np.linspace(-1, 1, 400).reshape(200, 2)
    with pytest.raises(RuntimeError, match=r"flow map .* block of states 128\.\.192.*simulator crashed") as e:
        bkde.flow_map(box(flow_map=crashes), x)
    assert isinstance(e.value.__cause__, ValueError)

    cases = [
        (lambda x: x[:5], r"shape \[5, 2\] for 64 states"),
        (lambda x: x.astype(np.float32), "dtype float32"),
        (lambda x: x.tolist(), "a list"),
        (lambda x: np.where(x > 0.9, np.nan, x), "returned NaN for state"),
    ]
    for f, want in cases:
        with pytest.raises(RuntimeError, match=want):
            bkde.flow_map(box(flow_map=f), x)
    with pytest.raises(RuntimeError, match="energy"):
        bkde.sample(
            bkde.System.from_function(
                states=["a"], bounds=[(0, 1)], dt=0.1, energy=lambda x: x, h_max=1.0
            ),
            10,
        )
    # The energy is checked when the system is made, at Halton points of the box (as a
    # system file's expressions are), not minutes into a run.
    with pytest.raises(RuntimeError, match="energy.*returned NaN for state"):
        bkde.System.from_function(
            states=["a", "b"],
            bounds=[(-1, 1), (-1, 1)],
            dt=0.1,
            energy=lambda x: np.where(x[:, 0] > 0.5, np.nan, 0.0),
            h_max=1.0,
        )


def test_keyboard_interrupt_in_a_user_function_stops_the_work():
    calls = []

    def interrupted(x):
        calls.append(len(x))
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        bkde.simulate(box(flow_map=interrupted), np.zeros((1000, 2)), 50)
    assert calls == [64], "the first failing block stops the run"


def test_the_gil_is_released_during_a_fit(pendulum):
    ticks = []
    calls = []
    done = threading.Event()

    def count():
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=count)
    t.start()
    try:
        bkde.EDMD(n_rbf=400, progress=lambda *_: calls.append(time.perf_counter())).fit(system=pendulum)
    finally:
        done.set()
        t.join()
    assert len(calls) >= 3
    during = [s for s in ticks if calls[0] < s < calls[-1]]
    # With the GIL held by the fit, the counting thread could run only while a progress
    # callback runs Python: a tick or two per call. Released, it ticks between the calls
    # (at most 0.1 s apart within a phase) however slow the machine: counted against the
    # calls, not the clock.
    assert len(during) > 2 * len(calls)


def test_progress_callback(pendulum):
    seen = []
    bkde.EDMD(progress=lambda phase, done, total: seen.append((phase, done, total))).fit(system=pendulum, samples=5000)
    assert seen and all(isinstance(p, str) and p for p, _, _ in seen)
    assert any(total is not None and done == total for _, done, total in seen)

    def broken(phase, done, total):
        raise RuntimeError("callback broke")

    with pytest.raises(RuntimeError, match="callback broke"):
        bkde.EDMD(progress=broken).fit(system=pendulum, samples=5000)


def test_the_gpu_path_samples_as_the_cpu_and_steps_at_each_precision(pendulum):
    import os

    try:
        x = bkde.sample(pendulum, 20_000, raw=True, device="gpu")
    except RuntimeError as e:
        if os.environ.get("BKDE_REQUIRE_GPU"):
            raise
        pytest.skip(f"no GPU adapter: {e}")
    assert np.array_equal(x, bkde.sample(pendulum, 20_000, raw=True))
    width = np.array([hi - lo for lo, hi in pendulum.bounds])
    cpu = bkde.flow_map(pendulum, x)
    # The f32 kernels: 3e-7 to 4e-7 of the box width per step for the pendulum
    # (docs/gpu.md); 1e-5 of the width leaves room.
    diff = np.abs(bkde.flow_map(pendulum, x, device="gpu:f32") - cpu) / width
    assert 1e-9 < diff.max() < 1e-5
    # The f64 kernels, where the adapter has them (plain "gpu" is f64 there): the CPU's
    # flow to the last bits of m_sin (tests/gpu.rs bounds it by 1e-13 of the box).
    try:
        f64 = bkde.flow_map(pendulum, x, device="gpu:f64")
    except ValueError as e:
        assert "SHADER_F64" in str(e) and "df64" in str(e)
    else:
        assert (np.abs(f64 - cpu) / width).max() < 1e-13
        assert np.array_equal(f64, bkde.flow_map(pendulum, x, device="gpu"))
    with pytest.raises(ValueError, match="f64"):
        bkde.flow_map(pendulum, x[:10], device="gpu:f128")
    # A system of Python functions runs where its functions run, whatever the device.
    sys = imitation(pendulum, rhs=pendulum_rhs)
    assert np.array_equal(bkde.flow_map(sys, x[:500], device="gpu"), bkde.flow_map(sys, x[:500]))


QUICK = {
    "raw_samples": 4000,
    "hidden": [16, 16],
    "pretrain.epochs": 3,
    "varpro.steps": 3,
    "validation.count": 8,
    "validation.steps": 20,
    "validation.horizon": 30,
    "edmd.rbf": 20,
}


def bkde_binary():
    """The command line the Rust build made (CI passes BKDE_BIN), else the one on PATH."""
    import os
    import shutil

    path = os.environ.get("BKDE_BIN") or shutil.which("bkde")
    if path is None:
        if os.environ.get("BKDE_BIN_REQUIRED"):
            raise RuntimeError("BKDE_BIN_REQUIRED is set but no bkde binary was found")
        pytest.skip("no bkde binary (set BKDE_BIN)")
    return path


def test_bkde_fits_saves_and_predicts_as_the_cli(pendulum, tmp_path):
    import subprocess

    est = bkde.BKDE("pendulum-quick", set=QUICK).fit()
    m = est.n_observables_
    assert est.A.shape == (m, m) and m == 2 + 16
    metrics = est.metrics_
    assert metrics["status"] == "complete"
    assert "raw_samples = 4000" in est.config_
    x0 = bkde.sample(pendulum, 7, start=30_000)
    pred = est.predict(x0, 25)
    assert pred.shape == (7, 26, 2) and np.array_equal(pred[:, 0], x0)
    # The run directory is the CLI's: `bkde predict` reads it and gives the same numbers.
    run = tmp_path / "run"
    assert est.save(run) == str(run)
    assert (run / "model" / "model.json").is_file() and (run / "metrics.json").is_file()
    loaded = bkde.load(run)
    assert np.array_equal(loaded.A, est.A)
    assert np.array_equal(loaded.predict(x0, 25), pred)
    exe = bkde_binary()
    states = tmp_path / "x0.csv"
    np.savetxt(states, x0, delimiter=",", header="theta,theta_dot", comments="", fmt="%.17g")
    out = tmp_path / "pred.csv"
    subprocess.run(
        [exe, "predict", "--model", str(run), "--input", str(states), "--steps", "25", "--output", str(out)],
        check=True,
        capture_output=True,
    )
    cli = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.array_equal(cli[:, 2:].reshape(7, 26, 2), pred), "bit for bit"

    # And back: a model the CLI trains loads here and predicts what the CLI predicts.
    config = tmp_path / "quick.toml"
    config.write_text(est.config_)
    cli_run = tmp_path / "cli-run"
    subprocess.run(
        [exe, "run", "--config", str(config), "--output-dir", str(cli_run)],
        check=True,
        capture_output=True,
    )
    out2 = tmp_path / "pred2.csv"
    subprocess.run(
        [exe, "predict", "--model", str(cli_run), "--input", str(states), "--steps", "25", "--output", str(out2)],
        check=True,
        capture_output=True,
    )
    from_cli = bkde.load(cli_run)
    assert np.array_equal(
        np.loadtxt(out2, delimiter=",", skiprows=1)[:, 2:].reshape(7, 26, 2), from_cli.predict(x0, 25)
    )
    # The same configuration trains the same model in both front-ends (deterministic
    # training on the CPU).
    assert np.array_equal(from_cli.A, est.A)
    # A tampered model (A scaled by 1e200) diverges: refused in both front-ends, where
    # Python returned NaN in silence.
    a_path = cli_run / "model" / "A.npy"
    np.save(a_path, np.load(a_path) * 1e200)
    with pytest.raises(ValueError, match=r"trajectory 0 at step \d+ \(the rollout diverged\)"):
        bkde.load(cli_run).predict(x0, 25)
    refused = subprocess.run(
        [exe, "predict", "--model", str(cli_run), "--input", str(states), "--steps", "25", "--output", str(out2)],
        capture_output=True,
        text=True,
    )
    assert refused.returncode == 1 and "the rollout diverged" in refused.stderr


def test_bkde_bad_configuration_raises():
    with pytest.raises(ValueError, match="preset"):
        bkde.BKDE("pendulum-slow").fit()
    with pytest.raises(ValueError, match="pretrain.epochs"):
        bkde.BKDE("pendulum-quick", set={"pretrain.epochs": "many"}).fit()
    with pytest.raises(ValueError, match="not fitted"):
        bkde.BKDE().A
    with pytest.raises(FileNotFoundError):
        bkde.load("/nonexistent/run")


def test_angle_coordinates_take_the_periodic_trigonometric_family(pendulum):
    plain = bkde.EDMD("legendre", degree=13, rcond=0.0).fit(system=pendulum)
    trig = bkde.EDMD("legendre", degree=13, angles=[0], rcond=0.0).fit(system=pendulum)
    assert trig.n_observables_ == plain.n_observables_ + 1  # cos(theta) is kept
    # theta is an angle: its Fourier modes are what the pendulum's observables want
    # (measured: 5.6e-16 -> 1.1e-21).
    assert trig.diagnostics_["train"]["state_mse"] < 1e-4 * plain.diagnostics_["train"]["state_mse"]
    x = np.array([[1.2, 0.4], [-2.9, -1.0]])
    wrapped = x + [2 * np.pi, 0.0]
    np.testing.assert_allclose(trig.lift(x)[:, 2:], trig.lift(wrapped)[:, 2:], rtol=0, atol=1e-12)
    assert trig.get_params()["angles"] == [0]  # as given (scikit-learn's protocol)
    with pytest.raises(ValueError, match="angle coordinates"):
        bkde.EDMD("legendre", degree=5, angles=[2]).fit(system=pendulum)


def test_switch_observables_on_a_switched_system(pendulum):
    cable3 = bkde.System.builtin("cable3")
    poly = bkde.EDMD("legendre", degree=3).fit(system=cable3, samples=100_000)
    switch = bkde.EDMD("legendre+switch", degree=2).fit(system=cable3, samples=100_000)
    # The state and Legendre 2 (28), then 2 integrals x 3 cables x [x, 1].
    assert switch.n_observables_ == 28 + 2 * 3 * 7
    # Unset switch settings are the defaults (integrals, 9 times, degree 1: counted above).
    assert switch.get_params()["switch_times"] is None
    assert switch.get_params()["switch_form"] is None
    # The kinks of slack cables: x2,000 on the one-step state MSE (the Rust test).
    mse = lambda m: m.diagnostics_["train"]["state_mse"]
    assert mse(switch) < 0.01 * mse(poly)
    values = bkde.EDMD(
        "legendre+switch", degree=2, switch_form="values", switch_times=3, switch_degree=0
    ).fit(system=cable3, samples=100_000)
    assert values.n_observables_ == 28 + 3 * 3
    with pytest.raises(ValueError, match="switch form"):
        bkde.EDMD("legendre+switch", degree=2, switch_form="points").fit(
            system=cable3, samples=2_000
        )
    # select: the grid for a switched system, plus the union the keywords describe.
    chosen = bkde.EDMD(
        "legendre+switch", degree=2, switch_form="values", switch_times=3, switch_degree=0,
        select=True, select_degrees=[2], select_rbf=[0], select_rcond=[0.0],
    ).fit(system=cable3, samples=40_000)
    switch_parts = [
        part
        for score in chosen.selection_["scores"]
        for part in score["dictionary"].get("parts", [])
        if part["kind"] == "switch"
    ]
    assert {(p["form"], p["times"], p["degree"]) for p in switch_parts} == {
        ("integrals", 9, 2), ("integrals", 9, 3), ("values", 3, 0)
    }, switch_parts
    # With inputs (cable3's winches) the same switch observables, the spec given.
    forced = bkde.EDMDc(
        "legendre+switch", degree=2, switch_form="values", switch_times=3, switch_degree=0
    ).fit(system=cable3, samples=20_000)
    assert forced.n_observables_ == 28 + 3 * 3
    assert np.isfinite(forced.diagnostics_["train"]["state_mse"])
    with pytest.raises(ValueError, match="no switching functions"):
        bkde.EDMD("legendre+switch", degree=2).fit(system=pendulum, samples=2_000)


def test_thin_plate_splines_trained_rbfs_and_an_added_encoder(pendulum):
    tps = bkde.EDMD("thin-plate", n_rbf=60).fit(system=pendulum, samples=10_000)
    assert tps.n_observables_ == 62
    assert tps.dictionary_ == "thin-plate 60"
    assert np.isfinite(tps.diagnostics_["train"]["state_mse"])
    fixed = bkde.EDMD(n_rbf=40, width_factor=1.0).fit(system=pendulum, samples=10_000)
    trained = bkde.EDMD(n_rbf=40, width_factor=1.0, train_steps=20).fit(
        system=pendulum, samples=10_000
    )
    assert fixed.training_ is None
    t = trained.training_
    assert t["steps"] >= 1 and t["best_value"] < t["start_value"]
    # Narrow RBFs (a well-conditioned solve) train far: x46 on these pairs (the Rust test).
    assert (
        trained.diagnostics_["train"]["state_mse"]
        < 0.1 * fixed.diagnostics_["train"]["state_mse"]
    )
    assert trained.get_params()["train_steps"] == 20
    with pytest.raises(ValueError, match="has none"):
        bkde.EDMD("legendre", degree=4, train_steps=3).fit(system=pendulum, samples=2_000)
    # An encoder added to low-degree polynomials learns what they miss.
    poly = bkde.EDMD("legendre", degree=4).fit(system=pendulum, samples=10_000)
    random = bkde.EDMD("legendre", degree=4, encoder=[8], encoder_seed=1).fit(
        system=pendulum, samples=10_000
    )
    both = bkde.EDMD("legendre", degree=4, encoder=[8], encoder_seed=1, train_steps=60).fit(
        system=pendulum, samples=10_000
    )
    assert both.n_observables_ == poly.n_observables_ + 8
    # x6.8 below the same encoder untrained (the Rust test).
    mse = lambda m: m.diagnostics_["train"]["state_mse"]
    assert mse(both) < 0.25 * mse(random) and mse(random) < 0.1 * mse(poly)
    with pytest.raises(ValueError, match="select"):
        bkde.EDMD("legendre", encoder=[8], select=True).fit(system=pendulum, samples=2_000)


def test_edmd_with_inputs_and_mpc(pendulum):
    model = bkde.EDMDc(n_rbf=50).fit(system=pendulum, samples=20_000)
    m = model.n_observables_
    assert model.A.shape == (m, m) and model.B.shape == (m, 1)
    # The linear-B floor of the pendulum: one-step state MSE about 1.5e-5 (docs).
    assert 1e-7 < model.diagnostics_["train"]["state_mse"] < 1e-3
    x0 = bkde.sample(pendulum, 10, start=40_000)
    u = np.random.default_rng(1).uniform(-10, 10, (10, 5, 1))
    pred = model.predict(x0, u)
    truth = bkde.simulate(pendulum, x0, 5, u)
    assert pred.shape == truth.shape == (10, 6, 2)
    assert np.max(np.abs(pred[:, 1] - truth[:, 1])) < 0.05
    # One sequence for every trajectory broadcasts.
    assert np.array_equal(model.predict(x0, u[0]), model.predict(x0, np.broadcast_to(u[0], u.shape)))

    mpc = bkde.MPC(model, [1.0, 0.0], horizon=15, r=[1e-2])
    loop = mpc.closed_loop([0.0, 0.0], 40)
    assert loop["states"].shape == (41, 2) and loop["inputs"].shape == (40, 1)
    assert np.all(np.abs(loop["inputs"]) <= 10.0)
    # Stepping by hand gives the closed loop bit for bit.
    mpc.reset()
    x = np.zeros(2)
    for t in range(40):
        u_t, plan = mpc.step(x)
        assert plan["inputs"].shape == (15, 1) and plan["predicted"].shape == (15, 2)
        assert np.array_equal(u_t, loop["inputs"][t])
        x = bkde.flow_map(pendulum, x, u_t[None, :])[0]
        assert np.array_equal(x, loop["states"][t + 1])
    with pytest.raises(ValueError, match="u_ref"):
        bkde.MPC(model, [1.0, 0.0], u_ref="steady")
    with pytest.raises(ValueError, match="controller|target"):
        bkde.MPC(model, [1.0, 0.0, 3.0])
    with pytest.raises(ValueError, match="no inputs"):
        data_only = bkde.System.from_function(states=["a"], bounds=[(0, 1)], dt=0.1)
        bkde.EDMDc().fit(system=data_only)


@pytest.mark.parametrize("fit", ["bkde", "edmd"])
def test_ctrl_c_interrupts_a_long_fit(pendulum, fit):
    import os
    import signal

    # Both fits run far longer than the test waits (a million epochs; 2^24 raw Halton
    # indices, 64 streamed blocks), so the fit ending with the `KeyboardInterrupt` and no
    # model is the interrupt's doing. How fast it stops is the machine's business, not the
    # test's (an interrupt that is lost hangs here, and the per-test timeout names it).
    if fit == "bkde":
        est = bkde.BKDE("pendulum-quick", set={"pretrain.epochs": 1_000_000})
        run = est.fit
    else:
        est = bkde.EDMD()
        run = lambda: est.fit(system=pendulum, samples=1 << 24)
    timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            run()
    finally:
        timer.cancel()
    assert est.model_ is None
    # Nothing is left broken: the next fit runs.
    assert bkde.EDMD(n_rbf=20).fit(system=pendulum, samples=3000).n_observables_ == 22


def cli_predict(tmp_path, run, x0, u):
    """`bkde predict --input-sequence` of the pendulum model in `run` from the states `x0`
    under the one sequence `u` (steps x 1), as an array (n, steps + 1, 2)."""
    import subprocess

    states, seq, out = tmp_path / "x0.csv", tmp_path / "u.csv", tmp_path / "pred.csv"
    np.savetxt(states, x0, delimiter=",", header="theta,theta_dot", comments="", fmt="%.17g")
    np.savetxt(seq, u, delimiter=",", header="torque", comments="", fmt="%.17g")
    subprocess.run(
        [bkde_binary(), "predict", "--model", str(run), "--input", str(states), "--steps",
         str(len(u)), "--input-sequence", str(seq), "--output", str(out)],
        check=True, capture_output=True,
    )
    return np.loadtxt(out, delimiter=",", skiprows=1)[:, 2:].reshape(len(x0), len(u) + 1, 2)


def test_bkde_with_inputs_round_trips_with_the_cli_and_controls(pendulum, tmp_path):
    base = bkde.BKDE("pendulum-quick", set=QUICK).fit()
    assert base.B is None
    with pytest.raises(ValueError, match="no inputs"):
        bkde.MPC(base, [1.0, 0.0])
    forced = base.fit_inputs(samples=8000, n_val=8, steps=20)
    m = forced.n_observables_
    assert forced.B.shape == (m, 1) and forced.inputs_[0]["method"] == "kde"
    x0 = bkde.sample(pendulum, 4, start=50_000)
    u = np.random.default_rng(2).uniform(-10, 10, (4, 12, 1))
    pred = forced.predict(x0, u=u)
    assert pred.shape == (4, 13, 2)
    with pytest.raises(ValueError, match="give u"):
        forced.predict(x0, 3)
    # Saved as `bkde fit-inputs` saves it; `bkde predict --input-sequence` agrees bit for bit.
    run = tmp_path / "inputs"
    forced.save(run)
    loaded = bkde.load(run)
    assert np.array_equal(loaded.B, forced.B) and np.array_equal(loaded.predict(x0, u=u), pred)
    assert np.array_equal(cli_predict(tmp_path, run, x0, u[0]), loaded.predict(x0, u=u[0]))
    # The loaded model controls the pendulum it was made on.
    loop = bkde.MPC(loaded, [1.0, 0.0], horizon=15).closed_loop([0.0, 0.0], 30)
    assert loop["states"].shape == (31, 2) and np.all(np.abs(loop["inputs"]) <= 10.0)


def test_bkde_on_a_numpy_pendulum_trains_the_builtins_model(pendulum, tmp_path):
    theirs = bkde.BKDE("pendulum-quick", set=QUICK).fit()
    mine = imitation(pendulum, rhs=pendulum_rhs)
    ours = bkde.BKDE("pendulum-quick", set=QUICK).fit(system=mine)
    # Samples, flow map, validation truth and training all see the same numbers.
    assert np.array_equal(ours.A, theirs.A)
    assert ours.metrics_["methods"] == theirs.metrics_["methods"]
    # Its run directory records the system by name; it cannot be rebuilt from there.
    run = tmp_path / "run"
    ours.save(run)
    assert 'system = "external:numpy-pendulum"' in (run / "config.toml").read_text()
    with pytest.raises(ValueError, match="cannot be rebuilt"):
        bkde.load(run)
    # Given the system again, it loads and predicts what was saved.
    loaded = bkde.load(run, system=mine)
    x0 = bkde.sample(pendulum, 5, start=70_000)
    assert np.array_equal(loaded.predict(x0, 30), ours.predict(x0, 30))
    with pytest.raises(ValueError, match="not of pendulum"):
        bkde.load(run, system=pendulum)


def test_bilinear_edmd_with_inputs(pendulum):
    linear = bkde.EDMDc(n_rbf=50).fit(system=pendulum, samples=20_000)
    bilinear = bkde.EDMDc(n_rbf=50, model_class="bilinear").fit(system=pendulum, samples=20_000)
    m = bilinear.n_observables_
    assert bilinear.B.shape == (m, m + 1) and bilinear.model_.model_class == "bilinear"
    # The input acting through the state: the one-step floor of a constant B goes.
    assert bilinear.diagnostics_["train"]["state_mse"] < 1e-3 * linear.diagnostics_["train"]["state_mse"]
    # The rollout is the bilinear recursion z' = A z + u B_0 z + B u, re-encoded.
    x0 = bkde.sample(pendulum, 3, start=60_000)
    u = np.random.default_rng(3).uniform(-10, 10, (3, 4, 1))
    pred = bilinear.predict(x0, u)
    a, b = bilinear.A, bilinear.B
    x = x0.copy()
    for t in range(4):
        z = bilinear.lift(x)
        zn = z @ a.T + (u[:, t, :1] * z) @ b[:, :m].T + u[:, t, :] @ b[:, m:].T
        x = zn[:, :2]
        # The same products summed in another order: rounding of the sums of |A||z| and
        # |B||w| terms (the fitted coefficients reach ~1e3), a few ulps of each.
        scale = (np.abs(z) @ np.abs(a).T + np.abs(u[:, t, :1] * z) @ np.abs(b[:, :m]).T)[:, :2]
        np.testing.assert_allclose(pred[:, t + 1], x, rtol=0, atol=float(64 * np.finfo(float).eps * scale.max()))
    # Its MPC is the SQP: at most three QPs a step, inside the box, to the target.
    loop = bkde.MPC(bilinear, [2.0, 0.0], horizon=5).closed_loop([0.0, 0.0], 100)
    assert np.all(np.abs(loop["inputs"]) <= 10.0)
    assert all(1 <= q <= 3 for q in loop["qps"]) and max(loop["qps"]) > 1
    assert abs(loop["states"][-1, 0] - 2.0) < 1e-2
    quadratic = bkde.EDMDc(n_rbf=50, model_class="quadratic").fit(system=pendulum, samples=20_000)
    assert quadratic.B.shape == (m, 2 * (m + 1))
    assert quadratic.diagnostics_["train"]["state_mse"] < bilinear.diagnostics_["train"]["state_mse"]
    # The lifted prediction at the default horizon is what the re-encoded one fixes.
    lifted = bkde.MPC(bilinear, [2.0, 0.0], prediction="lifted").closed_loop([0.0, 0.0], 100)
    reencoded = bkde.MPC(bilinear, [2.0, 0.0]).closed_loop([0.0, 0.0], 100)
    assert abs(reencoded["states"][-1, 0] - 2.0) < 1e-5 < abs(lifted["states"][-1, 0] - 2.0)
    with pytest.raises(ValueError, match="prediction"):
        bkde.MPC(bilinear, [2.0, 0.0], prediction="exact")
    # A reference, one state a step: the plan's targets move with it.
    k = np.arange(60)
    ref = np.stack([np.minimum(0.05 * k, 1.5), np.where(0.05 * k < 1.5, 0.5, 0.0)], 1)
    track = bkde.MPC(bilinear, ref, horizon=10, r=[1e-4]).closed_loop([0.0, 0.0], 50)
    err = np.abs(track["states"][:, 0] - ref[:51, 0])
    # Measured: 2.3e-2 at the start, 1.2e-2 at the ramp's corner, 6e-5 at rest.
    assert err[10:].max() < 2e-2 and err[-5:].max() < 1e-3, err
    u0, plan = bkde.MPC(quadratic, [1.0, 0.0], horizon=5, sqp_iterations=2).step([0.0, 0.0])
    assert abs(u0[0]) <= 10.0 and 1 <= plan["qps"] <= 2
    with pytest.raises(ValueError, match="sqp iterations"):
        bkde.MPC(quadratic, [1.0, 0.0], sqp_iterations=0)
    with pytest.raises(ValueError, match="model class"):
        bkde.EDMDc(model_class="cubic").fit(system=pendulum, samples=5000)


def test_bilinear_fit_inputs_round_trips_with_the_cli(pendulum, tmp_path):
    base = bkde.BKDE("pendulum-quick", set=QUICK).fit()
    forced = base.fit_inputs(model_class="bilinear", samples=8000, n_val=8, steps=20)
    m = forced.n_observables_
    assert forced.B.shape == (m, m + 1)
    x0 = bkde.sample(pendulum, 3, start=80_000)
    u = np.random.default_rng(4).uniform(-10, 10, (3, 6, 1))
    run = tmp_path / "bilinear"
    forced.save(run)
    loaded = bkde.load(run)
    assert np.array_equal(loaded.predict(x0, u=u), forced.predict(x0, u=u))
    assert np.array_equal(cli_predict(tmp_path, run, x0, u[0]), loaded.predict(x0, u=u[0]))
    _, plan = bkde.MPC(loaded, [1.0, 0.0], horizon=5).step([0.0, 0.0])
    assert plan["inputs"].shape == (5, 1) and plan["qps"] >= 1
    with pytest.raises(ValueError, match="exact QR"):
        base.fit_inputs(model_class="bilinear", solver="gram", samples=4000)


def test_bounds_take_any_array_like_and_no_states_predict_nothing(pendulum):
    rhs = lambda x, u=None: -x
    for bounds in ([(0, 1), (0, 2)], [[0, 1], [0, 2]], np.array([[0.0, 1.0], [0.0, 2.0]])):
        s = bkde.System.from_function(states=["a", "b"], bounds=bounds, dt=0.1, rhs=rhs)
        assert s.bounds == [(0.0, 1.0), (0.0, 2.0)]
    for bad in ([0, 1], [[0, 1, 2]], "ab"):
        with pytest.raises(ValueError, match="bounds"):
            bkde.System.from_function(states=["a"], bounds=bad, dt=0.1, rhs=rhs)
    model = bkde.EDMD(n_rbf=10).fit(system=pendulum, samples=2000)
    out = model.predict(np.zeros((0, 2)), 3)
    assert out.shape == (0, 4, 2) and out.dtype == np.float64


def test_edmd_and_edmdc_save_models_both_front_ends_read(pendulum, tmp_path):
    import json
    import subprocess

    est = bkde.EDMD(dictionary="legendre", degree=6, angles=[0]).fit(system=pendulum, samples=8000)
    x0 = bkde.sample(pendulum, 5, start=30_000)
    pred = est.predict(x0, 20)
    run = tmp_path / "edmd"
    assert est.save(run) == str(run)
    assert (run / "model" / "dictionary.json").is_file() and (run / "config.json").is_file()
    loaded = bkde.load(run)
    assert loaded.info_["observables"] == "dictionary"
    assert np.array_equal(loaded.A, est.A)
    assert np.array_equal(loaded.lift(x0), est.lift(x0))
    assert np.array_equal(loaded.predict(x0, 20), pred), "bit for bit"
    # `bkde predict` reads the model Python saved and gives the same numbers.
    states = tmp_path / "x0.csv"
    np.savetxt(states, x0, delimiter=",", header="theta,theta_dot", comments="", fmt="%.17g")
    out = tmp_path / "pred.csv"
    subprocess.run(
        [bkde_binary(), "predict", "--model", str(run), "--input", str(states), "--steps", "20", "--output", str(out)],
        check=True,
        capture_output=True,
    )
    cli = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.array_equal(cli[:, 2:].reshape(5, 21, 2), pred), "bit for bit"
    # And back: a model `bkde edmd` saves loads here and predicts what `bkde predict` does.
    cli_run = tmp_path / "cli-edmd"
    subprocess.run(
        [bkde_binary(), "edmd", "--system", "pendulum", "--dictionary", "legendre+rbf",
         "--degree", "4", "--rbf", "12", "--raw", "6000", "--n-val", "2", "--steps", "2",
         "--output-dir", str(cli_run)],
        check=True,
        capture_output=True,
    )
    out2 = tmp_path / "pred2.csv"
    subprocess.run(
        [bkde_binary(), "predict", "--model", str(cli_run), "--input", str(states), "--steps", "20",
         "--output", str(out2)],
        check=True,
        capture_output=True,
    )
    from_cli = bkde.load(cli_run).predict(x0, 20)
    assert np.array_equal(np.loadtxt(out2, delimiter=",", skiprows=1)[:, 2:].reshape(5, 21, 2), from_cli)

    # A fit with inputs on the loaded dictionary; B-KDE with inputs needs an encoder.
    forced_here = loaded.fit_inputs(samples=6000, n_val=4, steps=10)
    assert forced_here.B.shape == (est.n_observables_, 1)
    assert forced_here.info_["observables"] == "dictionary"
    with pytest.raises(ValueError, match="trains an encoder"):
        loaded.fit_inputs(samples=6000, varpro_steps=2)

    # EDMDc: saved with B and its inputs, loaded, the same rollouts and the same MPC.
    forced = bkde.EDMDc(n_rbf=30).fit(system=pendulum, samples=8000)
    frun = tmp_path / "edmdc"
    forced.save(frun)
    back = bkde.load(frun)
    assert back.info_["inputs"]["names"] == ["torque"]
    assert np.array_equal(back.B, forced.B) and np.array_equal(back.A, forced.A)
    u = np.random.default_rng(2).uniform(-10, 10, (5, 10, 1))
    assert np.array_equal(back.predict(x0, u=u), forced.predict(x0, u))
    a = bkde.MPC(forced, [1.0, 0.0], horizon=10).closed_loop([0.0, 0.0], 5)
    b = bkde.MPC(back, [1.0, 0.0], horizon=10).closed_loop([0.0, 0.0], 5)
    assert np.array_equal(a["inputs"], b["inputs"]) and np.array_equal(a["states"], b["states"])
    # MPC.save: its model (with the box it controls in) and its settings.
    mpc = bkde.MPC(back, [1.0, 0.0], horizon=10, bounds=[(-5.0, 5.0)])
    mrun = tmp_path / "mpc"
    assert mpc.save(mrun) == str(mrun)
    saved = json.loads((mrun / "config.json").read_text())
    assert saved["mpc"]["horizon"] == 10 and saved["target"] == [1.0, 0.0]
    again = bkde.load(mrun)
    assert again.info_["inputs"]["bounds"] == [{"lo": -5.0, "hi": 5.0}]
    c = bkde.MPC(again, [1.0, 0.0], horizon=10).closed_loop([0.0, 0.0], 5)
    d = bkde.MPC(back, [1.0, 0.0], horizon=10, bounds=[(-5.0, 5.0)]).closed_loop([0.0, 0.0], 5)
    assert np.array_equal(c["inputs"], d["inputs"])


# Every `bkde edmd` flag of the dictionary beside its Python keyword: both front-ends map
# them onto the experiment layer's DictionaryArgs, so they build the same dictionary, the
# same selection grid and the same A, bit for bit.
CLI_AND_PYTHON = [
    ([], {}),
    (["--dictionary", "thin-plate", "--rbf", "20"], dict(dictionary="thin-plate", n_rbf=20)),
    (["--rbf", "30", "--rbf-width", "0.2"], dict(n_rbf=30, width=0.2)),
    (["--rbf", "30", "--rbf-width-factor", "2"], dict(n_rbf=30, width_factor=2.0)),
    (["--dictionary", "chebyshev", "--degree", "6", "--index-set", "hyperbolic"],
     dict(dictionary="chebyshev", degree=6, index_set="hyperbolic")),
    (["--dictionary", "legendre", "--degree", "5", "--angles", "0"],
     dict(dictionary="legendre", degree=5, angles=[0])),
    (["--dictionary", "legendre+rbf", "--degree", "3", "--rbf", "10"],
     dict(dictionary="legendre+rbf", degree=3, n_rbf=10)),
    (["--dictionary", "chebyshev", "--select", "--select-degrees", "3,5", "--select-rbf", "0",
      "--select-rcond", "0"],
     dict(dictionary="chebyshev", select=True, select_degrees=[3, 5], select_rbf=[0],
          select_rcond=[0.0])),
    (["--select", "--select-degrees", "0", "--select-rbf", "10", "--select-union", "3:10",
      "--select-rcond", "0,1e-12"],
     dict(select=True, select_degrees=[0], select_rbf=[10], select_union=[(3, 10)],
          select_rcond=[0.0, 1e-12])),
    (["--dictionary", "legendre", "--degree", "3", "--encoder", "4", "--encoder-seed", "2"],
     dict(dictionary="legendre", degree=3, encoder=[4], encoder_seed=2)),
    (["--solver", "gram", "--rcond", "1e-10", "--rbf", "20"],
     dict(solver="gram", rcond=1e-10, n_rbf=20)),
    (["--sampler", "sobol", "--sampler-seed", "3", "--rbf", "20"],
     dict(sampler="sobol", sampler_seed=3, n_rbf=20)),
    (["--sampler", "scrambled-halton", "--shift", "--rbf", "20"],
     dict(sampler="scrambled-halton", shift=True, n_rbf=20)),
]


def test_edmdc_takes_the_sampler_of_its_state_input_pairs(pendulum):
    fit = lambda **k: bkde.EDMDc(n_rbf=10, **k).fit(system=pendulum, samples=3000).B
    a = fit(sampler="scrambled-halton", sampler_seed=2)
    assert np.array_equal(a, fit(sampler="scrambled-halton", sampler_seed=2))
    assert not np.array_equal(a, fit())


def test_a_randomised_sampler_gives_a_replicate_per_seed(pendulum):
    fit = lambda **k: bkde.EDMD(n_rbf=20, **k).fit(system=pendulum, samples=3000).A
    plain = fit()
    assert np.array_equal(fit(sampler="halton"), plain)
    a, b = fit(sampler="sobol", sampler_seed=1), fit(sampler="sobol", sampler_seed=2)
    assert np.array_equal(a, fit(sampler="sobol", sampler_seed=1))
    assert not np.array_equal(a, b) and not np.array_equal(a, plain)
    # Replicates of one model: close, as the QMC error of 3,000 points says.
    assert np.linalg.norm(a[:2] - b[:2]) < 0.1 * np.linalg.norm(a[:2])
    with pytest.raises(ValueError, match="sampler"):
        fit(sampler="latin-hypercube")


def test_replicates_and_a_target_error_report_as_the_cli(pendulum):
    est = bkde.EDMD(n_rbf=20, sampler="sobol", replicates=3).fit(system=pendulum, samples=3000)
    r = est.replicates_
    assert r["count"] == 3 and len(r["rows"]) == 3 and r["sampler"]["kind"] == "sobol"
    # The model is replicate 0's: the fit of seed 0 alone.
    alone = bkde.EDMD(n_rbf=20, sampler="sobol").fit(system=pendulum, samples=3000)
    np.testing.assert_array_equal(est.A, alone.A)
    assert alone.replicates_ is None and alone.target_ is None
    assert r["a_deviation"]["mean"] > 0 and r["mae"][0]["per_state"][0]["se"] > 0
    t = bkde.EDMD(n_rbf=20, sampler="sobol", target_error=0.5, target_on="a",
                  max_raw=12_000).fit(system=pendulum, samples=3000)
    trail = t.target_
    assert trail["target"]["on"] == "a" and trail["stages"][0]["raw_count"] == 3000
    assert t.replicates_["count"] == 4
    with pytest.raises(ValueError, match="randomised sampler"):
        bkde.EDMD(n_rbf=20, replicates=2).fit(system=pendulum, samples=3000)


@pytest.mark.parametrize("flags,keywords", CLI_AND_PYTHON)
def test_every_dictionary_flag_builds_what_its_keyword_builds(pendulum, tmp_path, flags, keywords):
    import json
    import subprocess

    out = tmp_path / "cli"
    subprocess.run(
        [bkde_binary(), "edmd", "--system", "pendulum", "--raw", "3000", "--n-val", "2",
         "--steps", "2", *flags, "--output-dir", str(out)],
        check=True,
        capture_output=True,
    )
    cli = json.loads((out / "config.json").read_text())
    est = bkde.EDMD(**keywords).fit(system=pendulum, samples=3000)
    assert est.config_["dictionary"] == cli["dictionary"], flags
    assert est.config_["select"] == cli["select"], flags
    assert np.array_equal(np.load(out / "A.npy"), est.A), flags


def test_the_switch_flags_build_what_their_keywords_build(tmp_path):
    import json
    import subprocess

    cable3 = bkde.System.builtin("cable3")
    out = tmp_path / "cli"
    subprocess.run(
        [bkde_binary(), "edmd", "--system", "cable3", "--raw", "20000", "--n-val", "2",
         "--steps", "2", "--dictionary", "legendre+switch", "--degree", "2",
         "--switch-form", "values", "--switch-times", "3", "--switch-degree", "0",
         "--output-dir", str(out)],
        check=True,
        capture_output=True,
    )
    cli = json.loads((out / "config.json").read_text())
    est = bkde.EDMD("legendre+switch", degree=2, switch_form="values", switch_times=3,
                    switch_degree=0).fit(system=cable3, samples=20000)
    assert est.config_["dictionary"] == cli["dictionary"]
    assert np.array_equal(np.load(out / "A.npy"), est.A)


def test_settings_a_dictionary_does_not_have_are_refused_as_on_the_cli(pendulum):
    with pytest.raises(ValueError, match="only the legendre\\+switch dictionary has"):
        bkde.EDMD("legendre", switch_degree=2).fit(system=pendulum, samples=2000)
    with pytest.raises(ValueError, match="only the legendre\\+switch dictionary has"):
        bkde.EDMDc("rbf", switch_form="values").fit(system=pendulum, samples=2000)
    with pytest.raises(ValueError, match="has no RBFs"):
        bkde.EDMD("legendre", centres=[[0.0, 0.0]]).fit(system=pendulum, samples=2000)
    with pytest.raises(ValueError, match="use one of them"):
        bkde.EDMD(select=True, encoder=[4]).fit(system=pendulum, samples=2000)


def test_every_estimator_follows_the_scikit_learn_parameter_protocol(pendulum):
    from sklearn.base import clone

    for est in [
        bkde.EDMD("legendre", degree=4, angles=(0,), select_union=[(3, 10)]),
        bkde.EDMDc(n_rbf=20, angles=[0]),
        bkde.BKDE("pendulum-quick", set={"pretrain.epochs": 2}),
    ]:
        twin = clone(est)
        assert type(twin) is type(est) and twin.get_params() == est.get_params()
        assert set(est.get_params()) == set(
            inspect.signature(type(est).__init__).parameters
        ) - {"self"}
        with pytest.raises(ValueError, match="no parameter"):
            est.set_params(not_a_parameter=1)
    edmd = bkde.EDMD().set_params(n_rbf=20)
    assert edmd.n_rbf == 20 and clone(edmd).n_rbf == 20
    assert clone(edmd).fit(system=pendulum, samples=2000).n_observables_ == 22


def test_the_type_stubs_name_what_the_extension_has():
    import ast
    import pathlib

    from bkde import _bkde

    tree = ast.parse(pathlib.Path(bkde.__file__).with_name("_bkde.pyi").read_text())
    checked = 0
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            real = getattr(_bkde, node.name)
            stub = [a.arg for a in node.args.args + node.args.kwonlyargs]
            assert stub == list(inspect.signature(real).parameters), node.name
            checked += 1
        elif isinstance(node, ast.ClassDef):
            cls = getattr(_bkde, node.name)
            stubbed = {i.name for i in node.body if isinstance(i, ast.FunctionDef)}
            for name in stubbed - {"__init__"}:
                assert hasattr(cls, name), f"{node.name}.{name} is in the stubs only"
                checked += 1
            public = {n for n in dir(cls) if not n.startswith("_")}
            assert public <= stubbed, f"{node.name}: {sorted(public - stubbed)} have no stub"
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            assert hasattr(_bkde, node.target.id), node.target.id
    assert checked > 20

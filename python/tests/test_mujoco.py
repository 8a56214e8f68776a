"""MuJoCo end to end, the small version of examples/mujoco_cartpole.py: the cart-pole of
gymnasium's InvertedPendulum as a black-box system of batched MuJoCo rollouts, a Koopman
model with inputs from its QMC pairs, bkde's MPC balancing it against an LQR."""

import os
import sys

import numpy as np
import pytest

if os.environ.get("BKDE_REQUIRE_MUJOCO"):
    import mujoco  # noqa: F401  (CI installs it: a missing MuJoCo fails there)
else:
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium")

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
import mujoco_cartpole as cartpole  # noqa: E402

import bkde  # noqa: E402


def test_the_black_box_is_mujoco():
    system, model = cartpole.cartpole(block_size=100)
    assert system.kind == "function" and system.dim == 4 and system.n_inputs == 1
    x = bkde.sample(system, 250)
    u = np.linspace(-3, 3, 250)[:, None]
    y = bkde.flow_map(system, x, u)
    # One state stepped by MuJoCo directly gives the same next state.
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = x[7, :2], x[7, 2:]
    data.ctrl[:] = u[7]
    for _ in range(cartpole.FRAME_SKIP):
        mujoco.mj_step(model, data)
    np.testing.assert_allclose(y[7], np.concatenate([data.qpos, data.qvel]), rtol=0, atol=1e-12)


def test_koopman_mpc_balances_the_pole():
    out = cartpole.study(quick=True)
    assert out["samples"] == 4000
    for row in out["rows"]:
        assert row["koopman_mpc_settle_s"] is not None, row
        assert row["lqr_settle_s"] is not None, row
    # The MPC keeps the actuator's box on every step.
    system, _ = cartpole.cartpole()
    model = bkde.EDMDc("legendre", degree=2).fit(system=system, samples=4000, raw=False)
    loop = bkde.MPC(model, [0, 0, 0, 0], horizon=20).closed_loop([0, 0.2, 0, 0], 50)
    lo, hi = system.input_bounds[0]
    assert np.all(loop["inputs"] >= lo) and np.all(loop["inputs"] <= hi)

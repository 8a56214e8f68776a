"""MuJoCo end to end: the cart-pole of gymnasium's InvertedPendulum as a black-box system
with a force input, a Koopman model with inputs from QMC samples of state x input, and
bkde's MPC balancing the pole in MuJoCo, against an LQR on a finite-difference
linearisation at the upright.

    pip install ./python mujoco gymnasium imageio packaging
    python python/examples/mujoco_cartpole.py            # the full study (about a minute)
    python python/examples/mujoco_cartpole.py --quick    # what the test runs

The system is MuJoCo itself: ``flow_map(X, U)`` steps every state of a block
``FRAME_SKIP`` MuJoCo steps (gymnasium's env step, dt = 0.04 s) with its input held, all
in one batched ``mujoco.rollout`` call. Nothing of the physics is written here.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import bkde

FRAME_SKIP = 2  # gymnasium's InvertedPendulum: two 0.02 s RK4 steps per env step
STATES = ["x", "theta", "x_dot", "theta_dot"]
# The sampling box around the upright: cart on the rail, pole within 0.4 rad.
BOUNDS = [(-0.9, 0.9), (-0.4, 0.4), (-2.0, 2.0), (-4.0, 4.0)]
SETTLE_THETA = 0.01  # rad: settled when |theta| stays below this...
SETTLE_X = 0.05  # m: ...and |x| below this


def model_xml() -> str:
    import gymnasium.envs.mujoco as gm

    return os.path.join(os.path.dirname(gm.__file__), "assets", "inverted_pendulum.xml")


def cartpole(block_size: int = 4096) -> tuple[bkde.System, object]:
    """The cart-pole as a bkde system of MuJoCo rollouts, and its MuJoCo model."""
    import mujoco
    from mujoco import rollout

    model = mujoco.MjModel.from_xml_path(model_xml())
    data = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(model, spec)
    nq, nv = model.nq, model.nv
    lo, hi = model.actuator_ctrlrange[0]

    def flow_map(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        n = x.shape[0]
        s0 = np.zeros((n, nstate))
        # The full physics state starts with time, then qpos, then qvel.
        s0[:, 1 : 1 + nq] = x[:, :nq]
        s0[:, 1 + nq : 1 + nq + nv] = x[:, nq:]
        ctrl = np.repeat(u[:, None, :], FRAME_SKIP, axis=1)
        state, _ = rollout.rollout(model, data, s0, ctrl, nstep=FRAME_SKIP)
        last = state[:, -1, :]
        return np.ascontiguousarray(last[:, 1 : 1 + nq + nv])

    system = bkde.System.from_function(
        states=STATES,
        bounds=BOUNDS,
        dt=FRAME_SKIP * model.opt.timestep,
        flow_map=flow_map,
        inputs=["force"],
        input_bounds=[(float(lo), float(hi))],
        block_size=block_size,
        name="mujoco-cartpole",
    )
    return system, model


def lqr_gain(system: bkde.System, q, r, eps: float = 1e-5) -> np.ndarray:
    """The discrete LQR gain of the flow map linearised at the upright by central
    differences of one step (mjd_transitionFD refuses this model's RK4 integrator)."""
    d, p = system.dim, system.n_inputs
    x0, u0 = np.zeros((1, d)), np.zeros((1, p))
    a = np.zeros((d, d))
    b = np.zeros((d, p))
    for j in range(d):
        e = np.zeros((1, d))
        e[0, j] = eps
        a[:, j] = (bkde.flow_map(system, x0 + e, u0) - bkde.flow_map(system, x0 - e, u0))[0] / (2 * eps)
    for j in range(p):
        e = np.zeros((1, p))
        e[0, j] = eps
        b[:, j] = (bkde.flow_map(system, x0, u0 + e) - bkde.flow_map(system, x0, u0 - e))[0] / (2 * eps)
    qm, rm = np.diag(q), np.diag(r)
    pm = qm.copy()
    for _ in range(10_000):
        k = np.linalg.solve(rm + b.T @ pm @ b, b.T @ pm @ a)
        nxt = qm + a.T @ pm @ (a - b @ k)
        if np.max(np.abs(nxt - pm)) <= 1e-12 * np.max(np.abs(nxt)):
            pm = nxt
            break
        pm = nxt
    return np.linalg.solve(rm + b.T @ pm @ b, b.T @ pm @ a)


def lqr_loop(system: bkde.System, k: np.ndarray, x0, steps: int) -> np.ndarray:
    lo, hi = system.input_bounds[0]
    x = np.array(x0, dtype=float)[None, :]
    states = [x[0]]
    for _ in range(steps):
        u = np.clip(-k @ x[0], lo, hi)[None, :]
        x = bkde.flow_map(system, x, u)
        states.append(x[0])
    return np.array(states)


def settling_time(states: np.ndarray, dt: float) -> float | None:
    """The first time after which |theta| < SETTLE_THETA and |x| < SETTLE_X hold to the
    end; None when the run ends outside, or the pole fell (|theta| >= 1.5 rad)."""
    if not np.all(np.isfinite(states)) or np.max(np.abs(states[:, 1])) >= 1.5:
        return None
    inside = (np.abs(states[:, 1]) < SETTLE_THETA) & (np.abs(states[:, 0]) < SETTLE_X)
    if not inside[-1]:
        return None
    outside = np.nonzero(~inside)[0]
    return 0.0 if len(outside) == 0 else float((outside[-1] + 1) * dt)


def study(quick: bool = False, model_class: str = "linear", prediction: str = "auto",
          degree: int = 2) -> dict:
    t0 = time.perf_counter()
    system, _ = cartpole()
    samples = 4000 if quick else 20_000
    edmdc = bkde.EDMDc("legendre", degree=degree, model_class=model_class).fit(
        system=system, samples=samples, raw=False)
    fit_s = time.perf_counter() - t0
    q = [1.0, 10.0, 0.1, 0.1]
    r = [1e-2]
    horizon = 20
    steps = 100 if quick else 250  # 4 s, 10 s
    k = lqr_gain(system, q, r)
    angles = [0.1, 0.2] if quick else [round(0.05 * i, 2) for i in range(1, 31)]
    rows = []
    for theta0 in angles:
        x0 = [0.0, theta0, 0.0, 0.0]
        mpc = bkde.MPC(edmdc, [0.0, 0.0, 0.0, 0.0], horizon=horizon, q=q, r=r,
                       prediction=prediction)
        try:
            loop = mpc.closed_loop(x0, steps)
            settle, step_ms = settling_time(loop["states"], system.dt), 1e3 * float(np.mean(loop["solve_seconds"]))
        except (RuntimeError, ValueError):  # the predictions blew up (far outside the box)
            settle, step_ms = None, float("nan")
        lqr = lqr_loop(system, k, x0, steps)
        rows.append(
            {
                "theta0": theta0,
                "koopman_mpc_settle_s": settle,
                "lqr_settle_s": settling_time(lqr, system.dt),
                "mpc_step_ms": step_ms,
            }
        )

    def largest(key):
        ok = [r["theta0"] for r in rows if r[key] is not None]
        return max(ok) if ok else None

    return {
        "samples": edmdc.model_.n_samples,
        "observables": edmdc.n_observables_,
        "fit_s": fit_s,
        "one_step_state_mse": edmdc.diagnostics_["train"]["state_mse"],
        "rows": rows,
        "largest_recovered": {
            "koopman_mpc": largest("koopman_mpc_settle_s"),
            "lqr": largest("lqr_settle_s"),
        },
        "seconds": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small version the test runs")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--model-class", default="linear", choices=["linear", "bilinear", "quadratic"])
    ap.add_argument("--prediction", default="auto", choices=["auto", "lifted", "reencoded"])
    ap.add_argument("--degree", type=int, default=2, help="Legendre total degree")
    args = ap.parse_args()
    out = study(args.quick, args.model_class, args.prediction, args.degree)
    print(f"{out['samples']} QMC pairs, {out['observables']} observables, fit {out['fit_s']:.1f} s, "
          f"one-step state MSE {out['one_step_state_mse']:.2e}")
    print(f"{'theta0':>7} {'Koopman MPC settles':>20} {'LQR settles':>12} {'MPC step':>9}")
    for r in out["rows"]:
        fmt = lambda s: "no" if s is None else f"{s:.2f} s"
        print(f"{r['theta0']:7.2f} {fmt(r['koopman_mpc_settle_s']):>20} {fmt(r['lqr_settle_s']):>12} "
              f"{r['mpc_step_ms']:7.2f} ms")
    print(f"largest angle recovered: Koopman MPC {out['largest_recovered']['koopman_mpc']} rad, "
          f"LQR {out['largest_recovered']['lqr']} rad ({out['seconds']:.1f} s in all)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()

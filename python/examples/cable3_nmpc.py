"""Koopman NMPC of the three-cable robot: a 5 cm move in x, settled to ±1 mm.

A winch acts only on a taut cable, so a model fitted over the whole box (where most
state-input pairs have a slack cable) cannot predict the response to the winches near the
operating point. Here the pairs are drawn in a box around the move and kept where all three
cables are taut at both ends of the step (mode-aware data); EDMD with inputs fits linear,
bilinear and quadratic models on Legendre polynomials over that box, and the MPC controls
the true system with each, predicting with the lifted recursion or the re-encoded state.

    python python/examples/cable3_nmpc.py            # the 5 cm move table of docs/results/control.md
    python python/examples/cable3_nmpc.py --circle   # the circle-tracking table; also writes
                                                     # circle_<f>Hz.csv for bkde control --reference

The linearised baseline of the same tasks: ``bkde control --baseline`` (see the docs).
"""

import argparse

import time

import numpy as np

import bkde

cable = bkde.System.builtin("cable3")
Z0 = -0.868203  # the rest height below the pivots' centre
START = np.array([0.0, 0.0, Z0, 0.0, 0.0, 0.0])
TARGET = np.array([0.05, 0.0, Z0, 0.0, 0.0, 0.0])
ANGLES = np.deg2rad([90.0, 210.0, 330.0])
PIVOTS = 0.5 * np.stack([np.cos(ANGLES), np.sin(ANGLES)], 1)  # radius 0.5 m in z = 0
REST = 1.0  # L0, m


def slack(x, u):
    """s_i = |P - P_i| - L0 - u_i, one column per cable: taut where > 0."""
    dist = np.stack([np.sqrt((x[:, 0] - px) ** 2 + (x[:, 1] - py) ** 2 + x[:, 2] ** 2)
                     for px, py in PIVOTS], 1)
    return dist - REST - u


# The box of the move: positions 3 cm around it, velocities ±0.3 m/s, winches ±3 cm.
BOX = [(-0.03, 0.08), (-0.03, 0.03), (Z0 - 0.03, Z0 + 0.03), (-0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3)]
local = bkde.System.from_function(
    states=["x", "y", "z", "vx", "vy", "vz"], bounds=BOX, dt=0.02,
    inputs=["winch_a", "winch_b", "winch_c"], input_bounds=[(-0.05, 0.05)] * 3,
    name="cable3-local")


def pairs(n_raw, taut_only, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(BOX).T
    x = lo + (hi - lo) * rng.random((n_raw, 6))
    u = -0.03 + 0.06 * rng.random((n_raw, 3))
    y = bkde.flow_map(cable, x, u)
    keep = ((slack(x, u) > 0).all(1) & (slack(y, u) > 0).all(1)) if taut_only else slice(None)
    return x[keep], u[keep], y[keep]


def closed_loop(model, prediction, q, r, steps=250):
    mpc = bkde.MPC(model, TARGET, horizon=20, bounds=[(-0.05, 0.05)] * 3, q=q, r=[r] * 3,
                   prediction=prediction)
    loop = mpc.closed_loop(START, steps, system=cable)
    err = np.abs(loop["states"][:, :3] - TARGET[:3]).max(axis=1)
    out = np.nonzero(err > 1e-3)[0]
    settle = "never" if len(out) and out[-1] >= steps - steps // 10 else f"{0.02 * (out[-1] + 1 if len(out) else 0):.2f} s"
    return (settle, err[-steps // 10:].max(), np.abs(loop["inputs"]).max(), np.mean(loop["qps"]),
            1e3 * np.median(loop["solve_seconds"]))


def main():
    taut = pairs(120_000, True)
    mixed = pairs(len(taut[0]), False, seed=1)
    print(f"{len(taut[0])} taut pairs (of 120,000 drawn), {len(mixed[0])} pairs of every mode")
    print("| data | model | m | train state MSE | prediction | weights q_pos/q_vel, r | settles (±1 mm) "
          "| steady-state error (m) | max |u| (m) | QPs a step | solve (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = [("taut", taut, 2, "linear"), ("taut", taut, 2, "bilinear"), ("taut", taut, 3, "quadratic"),
            ("every mode", mixed, 2, "bilinear")]
    for data, (x, u, y), degree, cls in rows:
        t = time.time()
        model = bkde.EDMDc("legendre", degree=degree, model_class=cls).fit(x, u, y, system=local)
        fit = time.time() - t
        mse = model.diagnostics_["train"]["state_mse"]
        for prediction in ["lifted", "reencoded"]:
            for qp, qv, r in [(1.0, 0.1, 1e-2), (10.0, 0.1, 1e-3)]:
                try:
                    s, e, umax, qps, ms = closed_loop(model, prediction, [qp] * 3 + [qv] * 3, r)
                    res = f"{s} | {e:.1e} | {umax:.3f} | {qps:.2f} | {ms:.1f}"
                except (RuntimeError, ValueError) as err:
                    res = f"fails: {err} | | | |"
                print(f"| {data} | {cls}, Legendre {degree} | {model.n_observables_} | {mse:.1e} "
                      f"| {prediction} | {qp:g}/{qv:g}, {r:g} | {res} |", flush=True)
        del fit


def circle(radius=0.03, centre=(0.025, 0.0), steps=250):
    """Tracks a horizontal circle with its velocity at 0.5, 1 and 1.5 Hz: the largest position
    error over the last 2 s, for the linear and bilinear models on the taut pairs."""
    x, u, y = pairs(120_000, True)
    models = {cls: bkde.EDMDc("legendre", degree=2, model_class=cls).fit(x, u, y, system=local)
              for cls in ["linear", "bilinear"]}
    t = 0.02 * np.arange(steps + 40)
    for hz in [0.5, 1.0, 1.5]:
        w = 2 * np.pi * hz
        ref = np.zeros((len(t), 6))
        ref[:, 0] = centre[0] + radius * np.cos(w * t)
        ref[:, 1] = centre[1] + radius * np.sin(w * t)
        ref[:, 2] = Z0
        ref[:, 3] = -radius * w * np.sin(w * t)
        ref[:, 4] = radius * w * np.cos(w * t)
        path = f"circle_{hz:g}Hz.csv"
        np.savetxt(path, ref, delimiter=",", header="x,y,z,vx,vy,vz", comments="")
        print(f"{hz:g} Hz (reference in {path}, x0 = {','.join(str(v) for v in ref[0])}):")
        for cls, model in models.items():
            for prediction in ["lifted", "reencoded"]:
                mpc = bkde.MPC(model, ref, horizon=20, bounds=[(-0.05, 0.05)] * 3,
                               q=[10.0] * 3 + [0.1] * 3, r=[1e-3] * 3, prediction=prediction)
                try:
                    loop = mpc.closed_loop(ref[0], steps, system=cable)
                except (RuntimeError, ValueError) as err:
                    print(f"  {cls:9s} {prediction:9s} fails: {err}")
                    continue
                err = np.abs(loop["states"][:, :3] - ref[:steps + 1, :3]).max(axis=1)
                print(f"  {cls:9s} {prediction:9s} largest error over the last 2 s "
                      f"{err[-100:].max():.1e} m", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--circle", action="store_true", help="the circle-tracking study")
    if ap.parse_args().circle:
        circle()
    else:
        main()

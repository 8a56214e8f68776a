#!/usr/bin/env python3
"""The kernel peer on a system's QMC pairs: kernel ridge regression of the flow map.

A full-rank kernel Koopman model with the state as its observable (kooplearn's
`KernelRidge(reduced_rank=False)`) predicts `E[x_{t+1} | x_t]` by kernel ridge regression
of the pairs; kooplearn 2.0.3 takes trajectories, not pairs, so this fits the same
regression with scikit-learn on `N` of bkde's QMC pairs (of `x_{t+1} - x_t`, on
box-normalised states, an RBF kernel), chooses `gamma` and `alpha` on 3,000 held-out
pairs, and rolls the model out re-encoded (clamped to the box) from the validation starts
of a bkde run directory, against bkde's flow. It prints the MAE of the positions at the
report steps and the last step at which it beats the equilibrium predictor.

    python scripts/kernel-ridge-peer.py RUN_DIR --system cable3 --n 10000

Needs the bkde package, NumPy and scikit-learn.
"""
import argparse
import pathlib
import time

import numpy as np
from sklearn.kernel_ridge import KernelRidge

import bkde


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--system", default="cable3")
    ap.add_argument("--samples", type=int, default=36_074, help="accepted QMC samples (cable3's Table II count)")
    ap.add_argument("--n", type=int, default=10_000, help="of them, the training pairs")
    ap.add_argument("--gammas", default="1,2,4,8,32")
    ap.add_argument("--alphas", default="1e-4,1e-6,1e-8")
    ap.add_argument("--equilibrium", default="0,0,-0.8682")
    ap.add_argument("--positions", type=int, default=3)
    ap.add_argument("--report", default="1,10,50,100,200")
    args = ap.parse_args()

    system = bkde.System.builtin(args.system)
    starts = np.loadtxt(args.run_dir / "validation_initial_states.csv", delimiter=",", skiprows=1)
    steps = max(map(int, args.report.split(",")))
    truth = bkde.simulate(system, starts, steps)
    lo = np.array([b[0] for b in system.bounds])
    hi = np.array([b[1] for b in system.bounds])
    box = lambda a: (a - lo) / (hi - lo)
    x = bkde.sample(system, args.samples)
    y = bkde.flow_map(system, x)
    order = np.random.default_rng(0).permutation(len(x))
    fit, held = order[: args.n], order[args.n : args.n + 3000]
    p = args.positions
    best = None
    for gamma in map(float, args.gammas.split(",")):
        for alpha in map(float, args.alphas.split(",")):
            t = time.time()
            m = KernelRidge(kernel="rbf", gamma=gamma, alpha=alpha)
            m.fit(box(x[fit]), y[fit] - x[fit])
            e = np.abs(m.predict(box(x[held])) + x[held] - y[held])[:, :p].mean()
            print(f"gamma {gamma:g}, alpha {alpha:g}: held-out one-step MAE {e:.2e} ({time.time() - t:.1f} s)")
            if best is None or e < best[0]:
                best = (e, gamma, alpha, m)
    _, gamma, alpha, m = best
    state, traj = starts.copy(), [starts]
    for _ in range(steps):
        state = np.clip(m.predict(box(state)) + state, lo, hi)
        traj.append(state)
    err = np.abs(np.stack(traj, axis=1) - truth)[:, :, :p].mean(axis=0)
    eq = np.array([float(v) for v in args.equilibrium.split(",")])
    base = np.abs(truth[:, :, :p] - eq).mean(axis=0)
    worse = np.where((err[1:] >= base[1:]).any(axis=1))[0]
    print(f"chosen gamma {gamma:g}, alpha {alpha:g}, N = {args.n}")
    for k in map(int, args.report.split(",")):
        print(f"step {k}: " + " ".join(f"{v:.1e}" for v in err[k]))
    print("beats the equilibrium predictor to step", worse[0] if len(worse) else steps)


if __name__ == "__main__":
    main()

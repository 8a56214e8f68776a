#!/usr/bin/env python3
"""How far ahead can any model of a system predict its trajectories?

The true flow map itself, run from perturbed states, is the best model there can be: its
only error is the perturbation. This study integrates the validation starts of a bkde run
(its `validation_initial_states.csv`) with bkde's own flow map, then again

  * from starts moved by `delta` in position (a random direction): an exact model given
    an inexact initial state;
  * with noise of size `eps` added after every step (positions `eps`, velocities
    `eps / dt`, random normal directions): an otherwise exact model whose one-step error
    is `eps`,

and prints the MAE of the perturbed against the unperturbed trajectories (positions) at
the given steps, beside the equilibrium predictor's, and the last step up to which each
perturbed flow beats the equilibrium predictor in every position coordinate.

    python scripts/predictability-study.py RUN_DIR --system cable3 \
        --equilibrium 0,0,-0.8682 --steps 200

Needs the bkde package (pip install ./python) and NumPy.
"""
import argparse
import csv
import pathlib

import numpy as np

import bkde


def read_starts(path: pathlib.Path) -> np.ndarray:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return np.array(rows[1:], dtype=float)


def first_loss(err: np.ndarray, base: np.ndarray) -> int:
    """The last step (1-based) before which `err` is below `base` in every coordinate."""
    worse = np.where((err[1:] >= base[1:]).any(axis=1))[0]
    return int(worse[0]) if len(worse) else len(err) - 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--system", default="cable3")
    ap.add_argument("--equilibrium", default="0,0,-0.8682", help="the rest state's positions")
    ap.add_argument("--positions", type=int, default=3, help="how many leading coordinates are positions")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--report", default="1,10,50,100,150,200")
    ap.add_argument("--deltas", default="1e-8,1e-6,1e-5,1e-4,1e-3")
    ap.add_argument("--eps", default="1e-8,1e-7,1e-6,1e-5,1e-4")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    system = bkde.System.builtin(args.system)
    x0 = read_starts(args.run_dir / "validation_initial_states.csv")
    p = args.positions
    steps = args.steps
    report = [k for k in map(int, args.report.split(",")) if k <= steps]
    rng = np.random.default_rng(args.seed)
    truth = bkde.simulate(system, x0, steps)
    eq = np.array([float(v) for v in args.equilibrium.split(",")])
    base = np.abs(truth[:, :, :p] - eq).mean(axis=0)

    def row(label: str, traj: np.ndarray) -> None:
        err = np.abs(traj[:, :, :p] - truth[:, :, :p]).mean(axis=0)
        cells = " | ".join(" ".join(f"{v:.1e}" for v in err[k]) for k in report)
        print(f"| {label} | {cells} | {first_loss(err, base)} |")

    print(f"{len(x0)} starts, {steps} steps of {system.dt} s; MAE of the positions at steps {report}")
    print("| flow | " + " | ".join(f"step {k}" for k in report) + " | beats the equilibrium to step |")
    print("|---|" + "---|" * (len(report) + 1))
    cells = " | ".join(" ".join(f"{v:.1e}" for v in base[k]) for k in report)
    print(f"| equilibrium predictor | {cells} | |")
    for delta in map(float, args.deltas.split(",")):
        d = rng.standard_normal(x0.shape)
        d[:, p:] = 0.0
        d *= delta / np.linalg.norm(d, axis=1, keepdims=True)
        row(f"start moved by {delta:g}", bkde.simulate(system, x0 + d, steps))
    scale = np.r_[np.ones(p), np.full(x0.shape[1] - p, 1.0 / system.dt)]
    for eps in map(float, args.eps.split(",")):
        x = x0.copy()
        traj = [x]
        for _ in range(steps):
            x = bkde.flow_map(system, x) + eps * scale * rng.standard_normal(x.shape) / np.sqrt(3)
            traj.append(x)
        row(f"one-step error {eps:g}", np.stack(traj, axis=1))


if __name__ == "__main__":
    main()

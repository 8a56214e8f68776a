#!/usr/bin/env python3
"""Markdown table of a `bkde run` (or `bkde fit-inputs`) directory's MAE: every method, its
stable variant and the equilibrium predictor, both rollouts, at the given steps (README
tables).

    python3 scripts/mae-table.py RUN_DIR [STEPS] [VARIABLES]
    python3 scripts/mae-table.py out/tuned 1,10,101,1000 0,1

VARIABLES are state indices (default: all). Standard library only.
"""
import json
import sys


def fmt(v):
    if v != v:
        return "nan"
    if abs(v) >= 1e3 or abs(v) < 0.1:
        mant, exp = f"{v:.1e}".split("e")
        return f"{mant}e{int(exp)}"
    return f"{v:.2g}"


def cells(mean, steps, idx):
    return ["" if s >= len(mean) else " / ".join(fmt(mean[s][i]) for i in idx) for s in steps]


def main():
    run = sys.argv[1]
    m = json.load(open(f"{run}/metrics.json"))
    steps = [int(s) for s in (sys.argv[2] if len(sys.argv) > 2 else "1,10,101,1000").split(",")]
    d = len(m["state_names"])
    idx = [int(i) for i in sys.argv[3].split(",")] if len(sys.argv) > 3 else list(range(d))
    names = "/".join(m["state_names"][i] for i in idx)
    print(f"| method | solver | rollout | ρ(A) | train state MSE | " + " | ".join(f"step {s} {names}" for s in steps) + " |")
    print("|---" * (5 + len(steps)) + "|")
    order = ["pretrain", "kde", "bkde", "edmd"]
    for key in sorted(m["methods"], key=lambda k: order.index(k) if k in order else len(order)):
        meth = m["methods"][key]
        # fit-inputs nests the solve's diagnostics under "fit".
        fit = meth.get("fit", meth)
        solver = m.get("solver", fit.get("solver", "–"))
        for rollout in ("reencode", "linear"):
            row = [key, solver, rollout, f"{fit['spectral_radius']:.6f}", fmt(fit["train_state_mse"])]
            print("| " + " | ".join(row + cells(meth["mae"][rollout]["mean"], steps, idx)) + " |")
        st = meth.get("stable")
        if st and "mae" in st:
            for rollout in ("reencode", "linear"):
                row = [f"{key} + {st['method']}", solver, rollout, f"{st['rho_after']:.6f}", fmt(st["after"]["state_mse"])]
                print("| " + " | ".join(row + cells(st["mae"][rollout]["mean"], steps, idx)) + " |")
    eq = m.get("equilibrium")
    if eq:
        row = ["equilibrium", "–", "–", "–", "–"]
        print("| " + " | ".join(row + cells(eq["mae"]["mean"], steps, idx)) + " |")


if __name__ == "__main__":
    main()

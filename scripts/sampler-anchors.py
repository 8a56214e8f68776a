#!/usr/bin/env python3
"""The samplers' points/s beside scipy's in one run: `bkde bench --only _6d` (the CPU's
samplers, and a GPU's where one is asked for) and `scipy.stats.qmc.Sobol(scramble=True)` /
`qmc.Halton(scramble=True)` / numpy's `random` at the same N and dimension, best of a few
timed calls each, in one table.

    python3 scripts/sampler-anchors.py [--bkde BIN] [--n 1e6] [--device cpu] [--repeats 5]

Needs numpy and scipy (in the package's virtual environment: `pip install scipy`). scipy's
generators are single-threaded; bkde's CPU rows use every core (`--threads` of `bkde
bench` sets them).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def best_seconds(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bkde", default=os.environ.get("BKDE_BIN", "bkde"))
    ap.add_argument("--n", type=float, default=1e6, help="points per call")
    ap.add_argument("--dim", type=int, default=6, help="scipy's dimension (bkde's rows are 6-D)")
    ap.add_argument("--device", default="cpu", help="bkde bench --device")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    try:
        import numpy as np
        from scipy.stats import qmc
    except ImportError as e:
        sys.exit(f"sampler-anchors.py needs numpy and scipy: {e}")
    n = int(args.n)
    # Sobol's balance wants a power of two; the rate is per point either way.
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.json")
        cmd = [args.bkde, "bench", "--device", args.device, "--no-train", "--sizes", str(n),
               "--only", "_6d", "--min-seconds", "1", "--output", out]
        if args.device != "cpu":
            cmd.append("--no-cpu")
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr}")
        bench = json.load(open(out))
        for r in bench["results"]:
            rows.append((r["kernel"], f"bkde {r['device']}", r["throughput"]))
    d = args.dim
    sobol = qmc.Sobol(d, scramble=True, seed=1)
    halton = qmc.Halton(d, scramble=True, seed=1)
    rng = np.random.default_rng(1)

    def sobol_call():
        sobol.reset()
        sobol.random(n)

    def halton_call():
        halton.reset()
        halton.random(n)

    for name, fn in [
        (f"sobol_{d}d", sobol_call),
        (f"scrambled_halton_{d}d", halton_call),
        (f"random_{d}d", lambda: rng.random((n, d))),
    ]:
        rows.append((name, f"scipy {__import__('scipy').__version__} (1 thread)",
                     n / best_seconds(fn, args.repeats)))
    print(f"points/s at N = {n}, {bench['cpu']} ({bench['cpu_threads']} threads)")
    print(f"{'sampler':<22} {'by':<52} {'points/s':>10}")
    for name, by, rate in sorted(rows, key=lambda r: (r[0], r[1])):
        print(f"{name:<22} {by:<52} {rate:>10.3e}")


if __name__ == "__main__":
    main()

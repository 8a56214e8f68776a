#!/usr/bin/env python3
"""What sharding costs at small scale: one process against a Dask LocalCluster of W worker
processes on the same N (cable3, 500 RBFs by default), and the parts of a sharded run.

    python3 scripts/shard-overhead.py [--raw 2000000] [--rbf 500] [--workers 2] [--shards 2 8]
        [--worker-threads T]

Prints one row per setting: wall seconds, the shards' own seconds (sum and slowest), the
merged factor's bytes, and max |A - A_one| / max |A_one| against the one-process fit.
Needs the package with its dask extra (pip install "./python[dask]").
"""

import argparse
import os
import time

import numpy as np
from distributed import Client, LocalCluster

import bkde
import bkde.dask
from bkde import _bkde


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="cable3")
    ap.add_argument("--raw", type=int, default=2_000_000)
    ap.add_argument("--rbf", type=int, default=500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shards", type=int, nargs="+", default=[2, 8])
    ap.add_argument("--worker-threads", type=int, default=None,
                    help="RAYON_NUM_THREADS of each worker (default: all cores, as bkde)")
    a = ap.parse_args()
    system = bkde.System.builtin(a.system)
    est = lambda: bkde.EDMD(n_rbf=a.rbf, device="cpu")  # noqa: E731
    t = time.perf_counter()
    one = est().fit(system=system, samples=a.raw)
    one_s = time.perf_counter() - t
    print(f"{a.system}, {a.rbf} RBFs, {a.raw} raw indices -> {one.n_samples_} rows; "
          f"{os.cpu_count()} cores")
    print(f"{'setting':<28} {'wall s':>8} {'shards sum s':>13} {'slowest s':>10} "
          f"{'factor MB':>10} {'A rel diff':>11}")
    print(f"{'one process':<28} {one_s:>8.2f} {'':>13} {'':>10} {'':>10} {0.0:>11.1e}")
    env = {} if a.worker_threads is None else {"RAYON_NUM_THREADS": str(a.worker_threads)}
    with LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True, env=env,
                      dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        for shards in a.shards:
            t = time.perf_counter()
            root, _ = bkde.dask.submit_edmd(client, system, est(), shards=shards, samples=a.raw)
            merged = root.result()
            model = _bkde.fit_edmd(system, None, None, samples=a.raw, raw=True, factors=[merged],
                                   **est()._native_params(system))
            wall = time.perf_counter() - t
            secs = [p["seconds"] for p in _bkde.factor_info(merged)["pieces"]]
            d = np.abs(model.A - one.A).max() / np.abs(one.A).max()
            label = f"dask {a.workers} workers, {shards} shards"
            if a.worker_threads is not None:
                label += f", {a.worker_threads} thr"
            print(f"{label:<28} {wall:>8.2f} {sum(secs):>13.2f} {max(secs):>10.2f} "
                  f"{len(merged) / 1e6:>10.2f} {d:>11.1e}")


if __name__ == "__main__":
    main()

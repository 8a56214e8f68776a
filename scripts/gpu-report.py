#!/usr/bin/env python3
"""The README's GPU tables from what `scripts/gpu-check.sh device` returned.

    python3 scripts/gpu-report.py DIR [--bandwidth-gbs B]

DIR holds summary.json, adapters.txt, bench.json, bench-large.json, bench-train.json and
metrics.json (any of them may be missing: a step that failed or timed out). Prints
markdown: the card, the steps, every GPU kernel row with its figure as a fraction of the
card's limit (memory bandwidth for point generation, the measured FMA peak of the same
accumulator for the Gram), and the runs against the goals.

The memory bandwidth is the card's specification, looked up by name (`--bandwidth-gbs`
overrides it); the FMA peaks are the bench's own `fma_peak_*` rows.
"""

import argparse
import json
import os
import sys

# Peak DRAM bandwidth in GB/s by a part of the adapter name (vendor specifications).
BANDWIDTH_GBS = [
    ("H200", 4800.0),
    ("H100 PCIe", 2000.0),
    ("H100 NVL", 3900.0),
    ("H100", 3350.0),
    ("A100-SXM4-80GB", 2039.0),
    ("A100", 1555.0),
]

# Bytes each kernel's work unit writes to device memory (the f32 points: 6-D for
# halton_6d); the sampling rows write no points, and are read as the rate of 2-D pendulum
# points generated and filtered against the bandwidth of writing them.
BYTES_PER_UNIT = {"halton_6d": 24, "sample_pendulum": 8, "sample_kernel_pendulum": 8}

GOALS = {
    "points": 0.5,  # of the write bandwidth
    "flow": 1e10,  # RK4 substeps/s
    "gram": 0.3,  # of the FMA peak of its accumulator
    "pendulum_s": 60.0,  # --preset pendulum end to end
}


def load(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def fmt(v):
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--bandwidth-gbs", type=float, default=None)
    a = ap.parse_args()
    d = a.dir
    summary = load(os.path.join(d, "summary.json")) or {}
    benches = [load(os.path.join(d, f)) for f in ("bench.json", "bench-large.json", "bench-train.json")]
    benches = [b for b in benches if b]
    metrics = load(os.path.join(d, "metrics.json")) or {}
    try:
        with open(os.path.join(d, "adapters.txt")) as f:
            adapters = f.read().strip()
    except OSError:
        adapters = ""
    if not benches:
        sys.exit(f"no bench JSON in {d}")

    adapter = next((b["adapter"] for b in benches if b.get("adapter")), None) or {}
    name = adapter.get("name", "unknown adapter")
    bandwidth = a.bandwidth_gbs
    if bandwidth is None:
        bandwidth = next((bw for key, bw in BANDWIDTH_GBS if key in name), None)
    print(f"**{name}** ({adapter.get('backend', '?')}, driver {adapter.get('driver', '?')}, "
          f"kernels in {adapter.get('precision', '?')}, f64 Gram: {adapter.get('gram_f64', '?')}); host CPU {benches[0].get('cpu')} "
          f"({benches[0].get('cpu_threads')} threads)")
    # nvidia-smi's CSV: a header line "name, driver_version, memory.total [MiB]", then one
    # line per card.
    lines = adapters.splitlines()
    head = next((i for i, l in enumerate(lines) if l.startswith("name, driver_version")), None)
    if head is not None and head + 1 < len(lines):
        print(f"nvidia-smi: {lines[head + 1]}")
    print(f"memory bandwidth used for the fractions: "
          f"{fmt(bandwidth) + ' GB/s' if bandwidth else 'unknown (give --bandwidth-gbs)'}")
    print()

    steps = summary.get("steps", [])
    if steps:
        print("| step | exit | seconds | timed out |")
        print("|---|---|---|---|")
        for s in steps:
            print(f"| {s['step']} | {s['exit']} | {s['seconds']} | {s['timed_out']} |")
        print()

    # Each bench file measured its own peaks: a row is read against its own file's.
    rows = []
    for b in benches:
        # GPU rows, and the CPU's training epochs (bench-train's comparison).
        gpu_rows = [
            r
            for r in b["results"]
            if r["device"].startswith("gpu") or r["kernel"].startswith("train_epoch")
        ]
        peaks = {r["kernel"]: r["throughput"] for r in gpu_rows if r["kernel"].startswith("fma_peak")}
        rows += [(r, peaks) for r in gpu_rows]
    # The card's multiply-add peaks per accumulator, and what f64 costs against f32 there.
    for b in benches:
        peak = {r["kernel"][len("fma_peak_"):]: r["throughput"] for r in b["results"]
                if r["kernel"].startswith("fma_peak") and r["device"].startswith("gpu")}
        if peak:
            ratio = f"; f64 / f32 = {peak['f64'] / peak['f32']:.2f}" if peak.get("f64") and peak.get("f32") else ""
            print("FMA peaks: " + ", ".join(f"{k} {v:.4g} GFLOP/s" for k, v in sorted(peak.items())) + ratio)
            print()
    print("| kernel | device | N | throughput | of the limit |")
    print("|---|---|---|---|---|")
    for r, peaks in rows:
        k, t = r["kernel"], r["throughput"]
        frac = ""
        if k in BYTES_PER_UNIT and bandwidth:
            gbs = t * BYTES_PER_UNIT[k] / 1e9
            frac = f"{gbs:.3g} GB/s written, {gbs / bandwidth:.1%} of {bandwidth:.0f} GB/s (goal {GOALS['points']:.0%})"
        elif k.startswith("flow_"):
            frac = f"{t / GOALS['flow']:.2f} × the goal of 1e10 substeps/s"
        elif k.startswith(("gram_", "qr_")) and r["unit"] == "GFLOP/s":
            # The bench's own fraction (`of_peak`), else from this file's peak rows.
            acc = "fma_peak_df64" if ("df64" in r["device"] or "emulated" in r["device"]) else "fma_peak_f64"
            of_peak = r.get("of_peak") or (t / peaks[acc] if peaks.get(acc) else None)
            if of_peak is not None:
                frac = f"{of_peak:.0%} of {acc} ({peaks.get(acc, float('nan')):.0f} GFLOP/s; goal {GOALS['gram']:.0%})"
        elif k.startswith("train_epoch"):
            frac = f"{r['seconds']:.3f} s per epoch"
        if r["device"].startswith("cpu"):
            device = r["device"]
        else:
            device = r["device"].split(") ", 1)[-1] if ") " in r["device"] else ""
        print(f"| {k} | {device} | {r['n']:.0e} | {t:.3g} {r['unit']} | {frac} |")
    print()

    if metrics:
        print("| run | status | step seconds | samples | pretrain s / epoch | B-KDE s / epoch | sample / flow / reduce s |")
        print("|---|---|---|---|---|---|---|")
        secs = {s["step"]: s["seconds"] for s in steps}
        for run, m in metrics.items():
            t = m.get("timings", {})
            total = secs.get(f"run_{run}", "?")
            goal = ""
            if run == "pendulum" and isinstance(total, (int, float)):
                goal = f" ({'meets' if total < GOALS['pendulum_s'] else 'misses'} < {GOALS['pendulum_s']:.0f} s)"
            print(f"| {run} | {m.get('status')} | {total}{goal} | {m.get('n_samples')} | "
                  f"{fmt(t.get('pretrain_epoch_mean_s', float('nan')))} | "
                  f"{fmt(t.get('bkde_epoch_mean_s', float('nan')))} | "
                  f"{fmt(t.get('sample_s', float('nan')))} / {fmt(t.get('flow_s', float('nan')))} / "
                  f"{fmt(t.get('reduce_s', float('nan')))} |")


if __name__ == "__main__":
    main()

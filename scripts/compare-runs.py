#!/usr/bin/env python3
"""Compares the runs of scripts/reference-runs.sh from two builds, number for number.

    scripts/compare-runs.py OLD_DIR NEW_DIR [--rtol R]

Every metrics.json (every number, at every key, except the timings and the device and
thread descriptions), every .npy matrix, every MAE CSV and the closed-loop CSVs (but their
solve_ms column) must be equal: bit for bit by default, within a relative R with --rtol.
Prints each difference and exits 1 if there is one. Needs only the standard library.
"""
import json
import math
import struct
import sys
from pathlib import Path

SKIP_KEYS = {"timings", "device", "seconds", "train_device", "compute_device"}


def walk(a, b, path, out, rtol):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in SKIP_KEYS or k.endswith("_s"):
                continue
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'new' if k in b else 'old'}")
                continue
            walk(a[k], b[k], f"{path}.{k}", out, rtol)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: {len(a)} vs {len(b)} entries")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            walk(x, y, f"{path}[{i}]", out, rtol)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if not close(float(a), float(b), rtol):
            out.append(f"{path}: {a!r} vs {b!r}")
    elif a != b:
        out.append(f"{path}: {a!r} vs {b!r}")


def close(x, y, rtol):
    if x == y or (math.isnan(x) and math.isnan(y)):
        return True
    return rtol > 0 and abs(x - y) <= rtol * max(abs(x), abs(y))


def npy(path):
    data = path.read_bytes()
    hlen = struct.unpack("<H", data[8:10])[0]
    body = data[10 + hlen:]
    return struct.unpack(f"<{len(body) // 8}d", body)


DROP_COLUMNS = ("solve_ms", "seconds")


def field_close(p, q, rtol):
    if p == q:
        return True
    try:
        return close(float(p), float(q), rtol)
    except ValueError:
        return False


def csv_rows(path, drop=()):
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    keep = [i for i, h in enumerate(head) if h not in drop]
    return [[row.split(",")[i] for i in keep] for row in lines]


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    rtol = float(sys.argv[sys.argv.index("--rtol") + 1]) if "--rtol" in sys.argv else 0.0
    if "--rtol" in sys.argv:
        args.remove(sys.argv[sys.argv.index("--rtol") + 1])
    old, new = Path(args[0]), Path(args[1])
    diffs, files = [], 0
    for f in sorted(old.rglob("*")):
        rel = f.relative_to(old)
        g = new / rel
        if f.is_dir() or f.suffix in (".png", ".bpk", ".log") or f.name.startswith("."):
            continue
        if not g.exists():
            diffs.append(f"{rel}: missing in {new}")
            continue
        files += 1
        found = []
        if f.suffix == ".json":
            walk(json.loads(f.read_text()), json.loads(g.read_text()), str(rel), found, rtol)
        elif f.suffix == ".npy":
            a, b = npy(f), npy(g)
            if len(a) != len(b):
                found.append(f"{rel}: {len(a)} vs {len(b)} values")
            else:
                bad = [i for i, (x, y) in enumerate(zip(a, b)) if not close(x, y, rtol)]
                if bad:
                    i = bad[0]
                    found.append(f"{rel}: {len(bad)} of {len(a)} differ (first [{i}]: {a[i]!r} vs {b[i]!r})")
        elif f.suffix == ".csv":
            ra, rb = csv_rows(f, DROP_COLUMNS), csv_rows(g, DROP_COLUMNS)
            if len(ra) != len(rb):
                found.append(f"{rel}: {len(ra)} vs {len(rb)} lines")
            for i, (x, y) in enumerate(zip(ra, rb)):
                if x != y and not all(field_close(p, q, rtol) for p, q in zip(x, y)):
                    found.append(f"{rel}: line {i + 1}: {','.join(x)} vs {','.join(y)}")
                    break
        elif f.suffix == ".toml" and f.read_text() != g.read_text():
            found.append(f"{rel}: differs")
        diffs.extend(found[:20])
        if len(found) > 20:
            diffs.append(f"{rel}: ... {len(found) - 20} more")
    for d in diffs:
        print(d)
    what = "bit for bit" if rtol == 0 else f"within {rtol:g}"
    print(f"{files} files compared {what}: {'equal' if not diffs else f'{len(diffs)} differences'}")
    sys.exit(1 if diffs else 0)


if __name__ == "__main__":
    main()

#!/usr/bin/env bash
# The runs whose numbers a change of the code's structure must not move: the quick B-KDE
# preset, EDMD on the pendulum, a fit with inputs on the quick model and MPC with it, all on
# the CPU (the f64 reference path).
#
#   scripts/reference-runs.sh OUT_DIR [BKDE_BINARY]
#
# Then `scripts/compare-runs.py OLD_DIR NEW_DIR` compares two builds' runs number for number
# (bit for bit; timings and device names aside). Four runs, about 15 s on 2 cores.
set -euo pipefail
out=${1:?usage: scripts/reference-runs.sh OUT_DIR [BKDE_BINARY]}
bin=${2:-${CARGO_TARGET_DIR:-target}/release/bkde}
mkdir -p "$out"
run() { echo "+ bkde $*" >&2; "$bin" "$@" > "$out/$1.log" 2>&1 || { cat "$out/$1.log" >&2; exit 1; }; }
run run --preset pendulum-quick --device cpu --output-dir "$out/quick"
run edmd --system pendulum --device cpu --output-dir "$out/edmd"
run fit-inputs --model "$out/quick" --device cpu --output-dir "$out/fit"
run control --model "$out/fit" --x0 0,0 --target 2,0 --steps 100 --baseline --output "$out/control.csv"
echo "wrote $out" >&2

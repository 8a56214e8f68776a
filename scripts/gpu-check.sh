#!/usr/bin/env bash
# One prepared GPU check for a machine with a GPU, in three verbs: run `prepare` on a build
# machine, copy .gpu/ and .gl/ beside the checkout on the GPU machine, run `device` there.
#
#   bash scripts/gpu-check.sh prepare     # build machine: build, strip + compress the
#                                         # binaries into .gpu/, fetch the Vulkan loader
#                                         # into .gl/
#   bash scripts/gpu-check.sh device      # GPU machine: unpack, then every step with its
#                                         # own time-out; one summary.json + logs under
#                                         # $OUT (default /tmp/gpu-check)
#   bash scripts/gpu-check.sh dry-run     # build machine: the device verb on its own
#                                         # adapter (lavapipe), small sizes
#
# The steps' time-outs add up to about 8.5 minutes, so one run measures everything and a
# hang loses one step, not the rest. Seven files result: summary.json, log.txt,
# adapters.txt, bench.json, bench-large.json, bench-train.json and metrics.json (each run's
# metrics.json under its name). `python3 scripts/gpu-report.py DIR` makes the tables of
# docs/gpu.md from them.
set -uo pipefail
cd "$(dirname "$0")/.."
verb=${1:-}
# The project's build cache (.ci/run's) when there is one: a cold build is ~15 minutes here.
if [ -z "${CARGO_TARGET_DIR:-}" ] && [ -d /var/cache/bkde/target/release ]; then
  CARGO_TARGET_DIR=/var/cache/bkde/target
fi
target=${CARGO_TARGET_DIR:-target}

# Test binaries that need a GPU (they fail rather than skip with BKDE_REQUIRE_GPU=1).
GPU_TESTS=(gpu shaders burn_wgpu)

prepare() {
  set -e
  export CARGO_TARGET_DIR=$target
  cargo build --release
  # Test and bench executables, by name, from cargo's own report.
  local json
  json=$(cargo test --release --no-run --benches --tests --message-format=json 2>/dev/null)
  mkdir -p .gpu
  rm -f .gpu/*.xz
  for name in "${GPU_TESTS[@]}" throughput; do
    local exe
    exe=$(printf '%s\n' "$json" | python3 -c '
import json, sys
name = sys.argv[1]
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == name:
        print(m["executable"])
' "$name" | tail -n 1)
    [ -n "$exe" ] || { echo "no executable for $name" >&2; exit 1; }
    strip -o ".gpu/$name" "$exe"
  done
  strip -o .gpu/bkde "$target/release/bkde"
  # xz: the stripped binaries are ~25-65 MB each, ~6x smaller compressed (the copy to the
  # GPU machine stays under 64 MiB).
  xz -T0 -6 -f .gpu/bkde .gpu/throughput "${GPU_TESTS[@]/#/.gpu/}"
  grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >>.git/info/exclude
  if ! ls .gl/*.deb >/dev/null 2>&1; then
    grep -qx '/.gl/' .git/info/exclude 2>/dev/null || echo '/.gl/' >>.git/info/exclude
    mkdir -p .gl /tmp/amd64/partial
    local o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
    # shellcheck disable=SC2086
    apt-get $o update -qq
    # shellcheck disable=SC2086
    (cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
  fi
  du -ch .gpu .gl | tail -n 1
  echo 'next: copy .gpu/ and .gl/ to the GPU machine and run: bash scripts/gpu-check.sh device'
}

# step NAME SECONDS COMMAND...: runs COMMAND with a timeout (SECONDS × $scale), its output
# appended to $out/log.txt, and its outcome recorded for summary.json.
step() {
  local name=$1 limit=$(($2 * scale))
  shift 2
  local t0 rc
  t0=$(date +%s.%N)
  echo "=== $name (limit ${limit}s): $*" >>"$out/log.txt"
  timeout --signal=INT --kill-after=10 "$limit" "$@" >>"$out/log.txt" 2>&1
  rc=$?
  local secs
  secs=$(python3 -c "import sys; print(round($(date +%s.%N) - $t0, 2))" 2>/dev/null || echo 0)
  echo "=== $name: exit $rc after ${secs}s" >>"$out/log.txt"
  steps+=("{\"step\": \"$name\", \"exit\": $rc, \"seconds\": $secs, \"timed_out\": $([ $rc -eq 124 ] || [ $rc -eq 137 ] && echo true || echo false)}")
}

device() {
  local dry=${1:-0}
  out=${OUT:-/tmp/gpu-check}
  mkdir -p "$out"
  : >"$out/log.txt"
  steps=()
  local bin
  if [ "$dry" = 1 ]; then
    bin=/tmp/gpu-check-bin
    mkdir -p "$bin"
    for f in .gpu/*.xz; do xz -dc "$f" >"$bin/$(basename "$f" .xz)"; done
  else
    for f in .gl/*.deb; do dpkg -x "$f" /; done
    ldconfig
    if [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
      export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
      export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
    fi
    bin=/tmp/gpu-check-bin
    mkdir -p "$bin"
    for f in .gpu/*.xz; do xz -T0 -dc "$f" >"$bin/$(basename "$f" .xz)"; done
  fi
  chmod +x "$bin"/*
  export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp} BKDE_REQUIRE_GPU=1
  local sizes large runs
  if [ "$dry" = 1 ]; then
    # lavapipe runs on this machine's 2 cores: small sizes, three times the time.
    scale=3 sizes=1e3 large=5e3
  else
    scale=1 sizes=1e4,1e5,1e6 large=1e7,1e8
  fi
  step adapters 30 sh -c "'$bin/bkde' adapters >'$out/adapters.txt' 2>&1"
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv >>"$out/adapters.txt" 2>&1 || true
  # Budget (caps, not estimates): 30 + 90 + 100 + 60 + 40 + 40 + 100 + 50 s = 8.5 min.
  step test_gpu 45 "$bin/gpu"
  step test_shaders 15 "$bin/shaders"
  step test_burn_wgpu 30 "$bin/burn_wgpu"
  # Every kernel on CPU and GPU to 1e6; the Gram-only kernels further (the QR of 506 RBF
  # columns grows past a step's budget on the CPU beyond 1e6).
  # RUST_LOG: each kernel's line goes to the log as it is measured, so a step cut at its
  # limit still reports what it had done (the JSON is written at the end).
  step bench 100 env RUST_LOG=bkde=info "$bin/bkde" bench --device gpu --sizes "$sizes" --no-train --output "$out/bench.json"
  step bench_large 60 env RUST_LOG=bkde=info "$bin/bkde" bench --device gpu --solver gram --sizes "$large" --no-train --output "$out/bench-large.json"
  # burn's training epoch on the card, Table I and II shapes, at the paper's mini-batch and
  # at 4x it (per-batch costs against arithmetic), beside the native trainer on the
  # machine's cores; sizes only set the bench's input set.
  # On lavapipe burn's first steps cost minutes of shader compilation: not in the dry run.
  if [ "$dry" = 1 ]; then
    echo "=== bench_train: skipped in the dry run" >>"$out/log.txt"
  else
    step bench_train 40 env RUST_LOG=bkde=info "$bin/bkde" bench --device gpu --sizes 1e3 --min-seconds 1 --only train_epoch --output "$out/bench-train.json"
  fi
  if [ "$dry" = 1 ]; then
    runs=(
      "pendulum-quick|--preset pendulum-quick --set pretrain.epochs=3 --set varpro.steps=2 --set validation.horizon=101|20"
      "cable3|--preset cable3 --set accepted_samples=2000 --set pretrain.epochs=2 --set bkde.epochs=0 --set rekde.at=[] --set edmd.rbf=20 --set validation.count=8|20"
    )
  else
    runs=(
      "pendulum-quick|--preset pendulum-quick|40"
      "pendulum|--preset pendulum|100"
      "cable3|--preset cable3 --set pretrain.epochs=100 --set bkde.epochs=0 --set rekde.at=[]|50"
    )
  fi
  rm -rf /tmp/gpu-check-runs
  for r in "${runs[@]}"; do
    IFS='|' read -r name args limit <<<"$r"
    # shellcheck disable=SC2086
    step "run_$name" "$limit" "$bin/bkde" run $args --device gpu --output-dir "/tmp/gpu-check-runs/$name"
  done
  # One file of every run's metrics, keyed by run name.
  {
    echo "{"
    local first=1 r name
    for r in "${runs[@]}"; do
      name=${r%%|*}
      [ -f "/tmp/gpu-check-runs/$name/metrics.json" ] || continue
      [ "$first" = 1 ] || echo ","
      first=0
      printf '"%s": ' "$name"
      cat "/tmp/gpu-check-runs/$name/metrics.json"
    done
    echo "}"
  } >"$out/metrics.json"
  {
    echo "{"
    echo "  \"dry_run\": $([ "$dry" = 1 ] && echo true || echo false),"
    echo "  \"host\": \"$(uname -n)\","
    echo "  \"steps\": ["
    local i
    for i in "${!steps[@]}"; do
      [ "$i" -gt 0 ] && echo ","
      printf '    %s' "${steps[$i]}"
    done
    echo
    echo "  ]"
    echo "}"
  } >"$out/summary.json"
  cat "$out/summary.json"
}

case $verb in
  prepare) prepare ;;
  device) device 0 ;;
  dry-run) device 1 ;;
  *)
    echo "usage: bash scripts/gpu-check.sh prepare | device | dry-run" >&2
    exit 2
    ;;
esac

#!/usr/bin/env bash
# The measurements behind docs/results/varpro.md, reproducible:
# one Table I pretraining, then every B-KDE variant from the same pretrained encoder
# (--init-model), and the EDMD-RBF100 width sweep. CPU, about an hour on 2 cores.
#   bash scripts/varpro-study.sh OUT_DIR
set -euo pipefail
out=${1:?usage: varpro-study.sh OUT_DIR}
bkde=${BKDE:-target/release/bkde}
mkdir -p "$out"
run() { # name, then bkde run arguments
  local name=$1; shift
  "$bkde" run --device cpu "$@" --output-dir "$out/$name" > "$out/$name.log" 2>&1
  grep -E "^(KDE swap|B-KDE|stabilised|method|kde|bkde|edmd|time)" "$out/$name.log" || true
}
# Pretraining only (400 epochs); its saved model is the pretrained encoder with A_KDE.
run pretrained --preset pendulum --set bkde.epochs=0 --set 'rekde.at=[]'
from=(--preset pendulum-tuned --init-model "$out/pretrained" --set pretrain.epochs=0)
run lbfgs-state "${from[@]}"
run adam-state-1e-4 "${from[@]}" --set varpro.optimizer=adam --set varpro.lr=1e-4 --set varpro.steps=100
run adam-state-1e-5 "${from[@]}" --set varpro.optimizer=adam --set varpro.lr=1e-5 --set varpro.steps=100
run lbfgs-lifted "${from[@]}" --set varpro.objective=lifted --set varpro.steps=200
for w in 2 3 3.5 4 4.5 5 6 8; do
  "$bkde" edmd --system pendulum --rbf 100 --rbf-width-factor "$w" --device cpu \
    --output-dir "$out/edmd-$w" | grep -E "^ +101 " | head -1 | sed "s/^/width $w: /"
done

#!/usr/bin/env bash
# Issue 12's recipe choice on the VALIDATION split (plant seed 1, episode seed 1): one `eval study` per variant,
# each changing one or two recipe fields from the base (the README's earlier recipe: tiny fixed-target, hindsight
# s_next, 600 steps at lr 1e-3, DDIM-10, one sample), then README block `recipe_validation_<family>`.
#
#   bash scripts/recipe_sweep.sh gain          # independent gain, N = 8: 17 variants (about 35 CPU-minutes)
#   bash scripts/recipe_sweep.sh first-order   # independent first-order, N = 8: 11 variants (about 30 CPU-minutes)
#   WORK=runs/pred_work bash scripts/recipe_sweep.sh gain    # the cache of data and models (default runs/recipe_sweep)
#
# Writes data/results/recipe_validation/<family>8_<variant>_validation.json; models are cached by recipe in $WORK,
# so a rerun only evaluates. Sizes: 4 held-out plants x 8 episodes, T = 50, one training seed (0): enough to rank
# recipes, not a published cell (the test split of the chosen recipe is in README "Results").
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
WORK=${WORK:-runs/recipe_sweep}
FAMILY=${1:?usage: recipe_sweep.sh gain|first-order}
OUT=data/results/recipe_validation
mkdir -p "$OUT"
run() {  # NAME, then eval study options of the variant
  local name=$1; shift
  nice -n 5 "$PY" -m eval study --split validation --work "$WORK" --seeds 0 --plants 4 --episodes 8 --T 50 \
    --scenarios zero,constant,per-cell,fast --baselines zero,pid --family "$FAMILY" --name "$name" \
    --out "$OUT/${FAMILY}8_${name}_validation.json" "$@"
}
if [[ "$FAMILY" == gain ]]; then
  run epsilon
  run x0 --prediction sample
  run v --prediction v_prediction
  run x0-1500 --prediction sample --train-steps 1500
  run x0-k5 --prediction sample --samples 5
  run v-datafast --prediction v_prediction --data-scenario fast
  run v-datapercell --prediction v_prediction --data-scenario per-cell
  run v-mix --prediction v_prediction --target mix
  run v-gov --prediction v_prediction --governor
  run v-gov-h2 --prediction v_prediction --governor --history 2
  for k in 1 2 5; do run v-gov-ddim$k --prediction v_prediction --governor --sampler-steps $k; done
  run v-gov-cell --prediction v_prediction --governor --preset cell
  run v-cell --prediction v_prediction --preset cell
  run v-gov-cell-2000 --prediction v_prediction --governor --preset cell --train-steps 2000
  run v-cell-2000 --prediction v_prediction --preset cell --train-steps 2000
elif [[ "$FAMILY" == first-order ]]; then
  run epsilon-h2 --history 2
  run v-h0 --prediction v_prediction
  run v-h2 --prediction v_prediction --history 2
  run v-h2-gov --prediction v_prediction --history 2 --governor
  run v-h2-gov-2000 --prediction v_prediction --history 2 --governor --train-steps 2000
  run v-h4-gov --prediction v_prediction --history 4 --governor
  for k in 1 2 5; do run v-h2-gov-2000-ddim$k --prediction v_prediction --history 2 --governor --train-steps 2000 --sampler-steps $k; done
  run v-h2-gov-2000-cell --prediction v_prediction --history 2 --governor --train-steps 2000 --preset cell
  run v-h2-2000-cell --prediction v_prediction --history 2 --train-steps 2000 --preset cell
else
  echo "unknown family $FAMILY (gain or first-order)" >&2; exit 2
fi
[[ -n "${ONLY:-}" ]] || "$PY" -m eval render

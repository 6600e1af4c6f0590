#!/usr/bin/env bash
# Regenerate every committed bench JSON of issues 19 and 15 with provenance, on a QUIET machine, then render README.
#
#   bash scripts/bench_quiet.sh            # writes data/bench/{bench_build,bench_quick,bench_full,datagen_scale}.json
#   bash scripts/bench_quiet.sh --small    # smoke test of this script: quick sizes, into a temporary folder, no render
#
# What it runs, with no thread environment variable set (as a user runs the toolkit):
#   1. python -m eval bench --only build                        -> bench_build.json  (make_plant x 12, newcomer command x 3)
#   2. python -m eval bench --quick                              -> bench_quick.json  (the <= 2 min promise, all stages)
#   3. python -m eval bench --only datagen,closedloop --merge    -> bench_full.json   (train/control stages kept as they are)
#   4. python -m datagen.bench --from-eval-bench bench_full.json -> datagen_scale.json (the same datagen run, not a second one)
#   5. python -m eval render
# Expected wall time on a quiet 2-core machine: about 8 minutes (1: ~0.5, 2: ~2, 3: ~5). Every JSON records its git
# commit, package versions, thread settings and load average; the README blocks state met / not met from them.
# Commit the JSONs and README.md afterwards (git add data/bench README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
unset OMP_NUM_THREADS MKL_NUM_THREADS OPENBLAS_NUM_THREADS
small=0
[[ "${1:-}" == "--small" ]] && small=1
if (( small )); then
  OUT=$(mktemp -d /tmp/bench_quiet.XXXXXX)
  QUICK=(--quick)
  QUICK_STAGES=(--only build,closedloop)
else
  OUT=data/bench
  QUICK=()
  QUICK_STAGES=()
fi
t0=$(date +%s)
step() { echo; echo "== [$(( $(date +%s) - t0 )) s] $*"; uptime; }

step "1/5 build -> $OUT/bench_build.json"
"$PY" -m eval bench --only build "${QUICK[@]}" --out "$OUT/bench_build.json"

step "2/5 eval bench --quick -> $OUT/bench_quick.json"
"$PY" -m eval bench --quick "${QUICK_STAGES[@]}" --out "$OUT/bench_quick.json"

step "3/5 datagen + closedloop (full) -> $OUT/bench_full.json"
if (( small )); then
  "$PY" -m eval bench --quick --only datagen,closedloop --out "$OUT/bench_full.json"
else
  "$PY" -m eval bench --only datagen,closedloop --merge --out "$OUT/bench_full.json"
fi

step "4/5 datagen_scale.json from the same run"
"$PY" -m datagen.bench --from-eval-bench "$OUT/bench_full.json" --out "$OUT/datagen_scale.json"

if (( small )); then
  step "5/5 render check of the fresh JSONs (README untouched)"
  "$PY" - "$OUT" <<'PYEOF'
import json, sys
from pathlib import Path
from datagen.bench_render import render_datagen_scale
from datagen.bench_build import render_bench_build
from eval.bench import render_bench_quick, render_performance
out = Path(sys.argv[1])
load = lambda n: json.loads((out / n).read_text())
for name, fn in (("bench_build.json", render_bench_build), ("bench_quick.json", render_bench_quick),
                 ("bench_full.json", render_performance), ("datagen_scale.json", render_datagen_scale)):
    data = load(name)
    md = fn(data)
    assert "commit not recorded" not in md or name == "bench_full.json", name
    print(f"--- {name} (commit {str(data.get('git_commit'))[:10]}) ---\n{md}\n")
PYEOF
else
  step "5/5 python -m eval render"
  "$PY" -m eval render
fi
step "done: $OUT ($(( $(date +%s) - t0 )) s in all)"

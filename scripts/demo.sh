#!/usr/bin/env bash
# Install, then run the whole toolkit on the small embedded default:
# generate -> train (tiny preset, CPU) -> evaluate -> report. Prints the report path.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
# one torch thread: on shared cores more threads made training an order of magnitude slower
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m eval demo "$@"

#!/usr/bin/env bash
# Install, then run the whole toolkit on the small embedded default:
# generate -> train (tiny preset, CPU) -> evaluate -> report. Prints the report path.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
exec .venv/bin/python -m eval demo "$@"

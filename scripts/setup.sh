#!/usr/bin/env bash
# Create .venv (if missing) and install the toolkit with the given extras, torch pinned first.
# Usage: bash scripts/setup.sh [extras]     e.g. bash scripts/setup.sh dev
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
extras="${1:-}"
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
if [ -n "$extras" ]; then
    .venv/bin/python -m pip install -q -c constraints.txt -e ".[${extras}]"
else
    .venv/bin/python -m pip install -q -c constraints.txt -e .
fi

#!/usr/bin/env bash
# Install what the tests need, then run them. Extra arguments go to pytest (e.g. -m slow).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh dev
if ! command -v chromium >/dev/null 2>&1; then
    # headless Chromium renders the HTML report in tests/test_report.py
    (apt-get update -qq && apt-get install -y -qq chromium >/dev/null) || echo "chromium not installed; report render test will skip"
fi
# tests/conftest.py runs every test with one torch/BLAS thread and prints the CPU time of the run at the end.
# -v prints each test's name when it starts, so a test that runs for minutes (demo, sample quality) is seen to be
# alive; -rfE repeats failures and errors at the end; --durations=10 names the slowest tests.
exec .venv/bin/python -m pytest -v -rfE --durations=10 "$@"

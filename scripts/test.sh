#!/usr/bin/env bash
# Set up and run the test suite. Heavy studies and replicate loops are marked slow and excluded: they are
# the second stage, `bash scripts/test.sh -m slow` (weekly, or before recording a study's results).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two pytest-xdist workers, one test file each at a time (a file's module fixtures are built once): 240 s
# instead of 310 s on the 2-core machine. `-n 0` runs in one process.
exec .venv/bin/python -m pytest -m "not slow" -n 2 --dist loadfile "$@"

#!/usr/bin/env bash
# Set up and run the test suite. Heavy studies and replicate loops are marked slow and excluded: they are
# the second stage, `bash scripts/test.sh -m slow` (weekly, or before recording a study's results).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -m "not slow" "$@"

#!/usr/bin/env bash
# Set up and run the test suite (heavy studies are marked slow and excluded; run them with -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -m "not slow" "$@"

#!/usr/bin/env bash
# The main job end to end: set up, synthesise the paper's turntable test, fit it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p demo
.venv/bin/gyroid synth turntable --preset paper --seed 1 --out demo/paper_turntable.csv --overwrite
.venv/bin/gyroid fit demo/paper_turntable.csv --out demo/fit --latitude-deg 50.45 --fix k=0.6 --overwrite
echo "outputs: demo/fit/ (fit.json, plateaus.csv, fig3_scale_factors.png, fig4_biases.png, residuals.png)"

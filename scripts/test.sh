#!/usr/bin/env bash
# Set up and run the test suite. Heavy studies and replicate loops are marked slow and excluded: they are
# the second stage, `bash scripts/test.sh -m slow` (weekly, or before recording a study's results).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two pytest-xdist workers, one test file each at a time (a file's module fixtures are built once): 240 s
# instead of 310 s on the 2-core machine. `-n 0` runs in one process.
# Each worker computes on one thread (XLA's Eigen pool and OpenBLAS): two workers with a thread pool each on two
# cores spin-wait for each other. Measured on tests/test_lut.py + test_reliability.py: 97 s -> 43 s.
export XLA_FLAGS="${XLA_FLAGS:---xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1}"
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest -m "not slow" -n 2 --dist loadfile "$@"

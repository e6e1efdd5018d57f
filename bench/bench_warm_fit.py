"""Benchmark: the warm honest fit (`fit_turntable` with the drift noise model) of the 246 000-row paper log, in the
source tree given, so that two commits can be compared side by side in one run.

Run:  .venv/bin/python bench/bench_warm_fit.py [--tree DIR] [--fits 60] [--log paper|walk]

`--tree`: a checkout of gyroid (default: this one), e.g. `git worktree add /tmp/base <commit>`; run it
alternately with this tree's and quote both medians. Prints the median, 10 % quantile and minimum over `--fits`
fits after 5 warm-up fits.

`--log walk`: instead of the paper log (white noise: the noise model's terms all at their bounds), a
`data_synth.realistic` log with a random walk of 3e-6 /√s in both channels (100 Hz, seed 1), whose fit averages
its errors over the walk's posterior (`gyroid.drift.marginal_covariance`, about 200 likelihood evaluations).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", default=str(Path(__file__).resolve().parents[1]))
    ap.add_argument("--fits", type=int, default=60)
    ap.add_argument("--log", choices=("paper", "walk"), default="paper")
    a = ap.parse_args()
    sys.path.insert(0, a.tree)
    from data_synth import load_device, turntable_log
    from gyroid import fitting as F
    from gyroid.io import csv_text, read_log
    from gyroid.reduction import plateaus

    path = Path(tempfile.mkdtemp()) / f"{a.log}.csv"
    if a.log == "paper":
        path.write_text(csv_text(turntable_log(load_device("paper"), seed=0)))
    else:
        from data_synth.realistic import Noise
        from data_synth.realistic import turntable_log as realistic_log

        path.write_text(csv_text(realistic_log(seed=1, sample_rate_hz=100.0, noise=Noise(rw_x=3e-6, rw_y=3e-6))))
    pl = plateaus(read_log(path))
    for _ in range(5):
        F.fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45)
    ts = []
    for _ in range(a.fits):
        t = time.perf_counter()
        F.fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45)
        ts.append(time.perf_counter() - t)
    ts = 1e3 * np.array(ts)
    print(f"{a.tree} ({F.__file__}), {a.log} log: warm honest fit median {np.median(ts):.2f} ms, q10 {np.quantile(ts, 0.1):.2f}, "
          f"min {ts.min():.2f} ({a.fits} fits)")


if __name__ == "__main__":
    main()

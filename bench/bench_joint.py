"""Benchmark of the joint turntable + ring-down fit (`gyroid fit --ringdown`, issue 14), against the turntable fit
alone on the same log, measured in the same run.

Run:  .venv/bin/python bench/bench_joint.py [--repeats 3] [--sample-rate-hz 100]

1. Cold CLI, compile cache off (import, CSV read, compile and plots included): `gyroid fit tt.csv --ringdown rd.csv`
   against `gyroid fit tt.csv` (the baseline). The issue asks ≤ 5 s for the joint fit.
2. Warm, in one process: `gyroid.joint.fit_joint` on the turntable fit's products and the ring-down records,
   against the warm turntable fit itself (`gyroid.fit`) on the same plateaus.
Logs: `gyroid synth turntable --preset paper` at `--sample-rate-hz`, `gyroid synth ringdown --preset paper`.
Medians over the repeats are printed, with ratios (joint / baseline).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sample-rate-hz", type=float, default=100.0)
    a = ap.parse_args()
    gyroid = str(Path(sys.executable).with_name("gyroid"))
    tmp = Path(tempfile.mkdtemp())
    tt, rd = tmp / "tt.csv", tmp / "rd.csv"
    subprocess.run([gyroid, "synth", "turntable", "--preset", "paper", "--sample-rate-hz", str(a.sample_rate_hz),
                    "--out", str(tt), "--quiet"], check=True)
    subprocess.run([gyroid, "synth", "ringdown", "--preset", "paper", "--out", str(rd), "--quiet"], check=True)
    env = dict(os.environ, GYROID_JAX_CACHE="off")

    def cold(extra, i, env=env):
        t = time.perf_counter()
        subprocess.run([gyroid, "fit", str(tt), *extra, "--latitude-deg", "50.45", "--out", str(tmp / f"fit{i}"),
                        "--quiet", "--overwrite"], check=True, env=env, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t

    cold_joint = statistics.median(cold(["--ringdown", str(rd)], i) for i in range(a.repeats))
    cold_tt = statistics.median(cold([], i) for i in range(a.repeats))
    env_cache = dict(os.environ, GYROID_JAX_CACHE=str(tmp / "jax-cache"))     # filled by the first run
    cold(["--ringdown", str(rd)], 0, env_cache)
    cached_joint = statistics.median(cold(["--ringdown", str(rd)], i, env_cache) for i in range(a.repeats))

    import numpy as np

    from gyroid import fit, joint
    from gyroid.io import read_log
    from gyroid.log import RINGDOWN_COLUMNS
    from gyroid.reduction import plateaus

    pl = plateaus(read_log(tt))
    records = joint.records_from_log(read_log(rd, required=RINGDOWN_COLUMNS))
    res = fit(pl, latitude_deg=50.45)
    run_joint = lambda: joint.fit_joint(np.array(res.products), res.cov_products, records, None,  # noqa: E731
                                        res.earth_rate_dps)
    run_joint()
    warm_joint = median_time(run_joint, a.repeats * 2)
    warm_tt = median_time(lambda: fit(pl, latitude_deg=50.45), a.repeats * 2)
    n_rows = sum(1 for _ in open(tt)) - 1
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"logs: turntable {n_rows} rows at {a.sample_rate_hz:g} Hz, {len(records)} ring-down records")
    print("| what | joint fit | baseline | ratio (joint / baseline) |")
    print("| --- | --- | --- | --- |")
    print(f"| cold CLI, cache off, plots included | {cold_joint:.2f} s (issue asks ≤ 5 s) | `gyroid fit` without "
          f"--ringdown {cold_tt:.2f} s | {cold_joint / cold_tt:.2f} |")
    print(f"| fresh process, compile cache filled by one earlier run | {cached_joint:.2f} s (issue asks ≤ 5 s) | the same "
          f"command, cache off {cold_joint:.2f} s | {cached_joint / cold_joint:.2f} |")
    print(f"| warm, in process | `joint.fit_joint` {warm_joint:.3f} s | the turntable fit `gyroid.fit` "
          f"{warm_tt:.3f} s | {warm_joint / warm_tt:.2f} |")


if __name__ == "__main__":
    main()

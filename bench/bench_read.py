"""Benchmark of reading and reducing logs (`gyroid.open_log` + `gyroid.reduction.plateaus`) against the raw
parsers on the same files, measured in the same run.

Run:  .venv/bin/python bench/bench_read.py [--repeats 3] [--sizes 0.25,2.5,25] [--dir /tmp/gyroid-bench] [--tree DIR]

`--tree`: the gyroid checkout to measure (default this one), e.g. `git worktree add /tmp/base <commit>`, to set an
earlier reader beside this one in the same session; `--sizes none` skips the growth table.

1. Warm, in one process, on the 2.46 M-row log of the issue (41 angles × ±60 °/s × 60 s at 500 Hz):
   - CSV: `pandas.read_csv(path)` alone (the parse limit; pandas >= 3.1 parses a path in two threads) and
     `pandas.read_csv(open(path, "rb"))` (one thread) against gyroid's read + validate + reduce;
   - Parquet (`gyroid convert`): `pyarrow.parquet.read_table` alone against gyroid's read + reduce.
2. Growth with the log's length (`data_synth.daq.write_long_log`, 1 kHz, 30 s plateaus): for each size, a
   fresh process runs read + reduce, and another the whole `gyroid fit --no-plots`; wall time and peak RSS
   (that process's own VmHWM).
Medians over the repeats are printed, with ratios (baseline rate / gyroid rate, and gyroid's share of it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


CPU = {}
"""The median CPU time (all threads, `time.process_time`) of the last `median_time` of each function name."""


def median_time(fn, repeats):
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    CPU[getattr(fn, "__name__", "?")] = statistics.median(cs)
    return statistics.median(ts)


CHILD = """
import resource, sys, time
t = time.perf_counter()
if sys.argv[1] == "reduce":
    from gyroid.io import open_log
    from gyroid.reduction import plateaus
    pl = plateaus(open_log(sys.argv[2]))
else:
    from gyroid.cli import main
    assert main(["fit", sys.argv[2], "--out", sys.argv[3], "--latitude-deg", "50.45", "--no-plots", "--quiet",
                 "--overwrite"]) == 0
hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]
print(time.perf_counter() - t, int(hwm) / 1024.0)   # this process's own peak (not its parent's)
"""


def child(what, path, out, tree=ROOT):
    """(wall s, peak RSS MB) of one fresh process doing `what` on `path` (its own VmHWM)."""
    r = subprocess.run([sys.executable, "-c", CHILD, what, str(path), str(out)], capture_output=True, text=True,
                       env=dict(os.environ, GYROID_JAX_CACHE="off", PYTHONPATH=str(tree)), check=True)
    t, rss = r.stdout.strip().splitlines()[-1].split()
    return float(t), float(rss)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="0.25,2.5,25", help="log lengths [M rows] for the growth table")
    ap.add_argument("--dir", default="/tmp/gyroid-bench")
    ap.add_argument("--tree", default=str(ROOT))
    a = ap.parse_args()
    sys.path.insert(0, a.tree)
    import numpy as np
    import pandas as pd
    import pyarrow.parquet as pq

    from data_synth import realistic as R
    from data_synth.daq import write_long_log
    from gyroid.cli import main as gyroid
    from gyroid.io import csv_text, open_log
    from gyroid.reduction import plateaus

    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    csv, parquet = d / "issue.csv", d / "issue.parquet"
    if not csv.exists():
        cols = R.turntable_log(seed=1, sample_rate_hz=500.0, dwell_s=60.0, thetas_deg=np.arange(41) * 4.5)
        csv.write_text(csv_text({c: cols[c] for c in ("time_s", "theta_deg", "table_rate_dps", "temperature_c",
                                                      "z_x", "z_y")}))
    if not parquet.exists():
        assert gyroid(["convert", str(csv), str(parquet), "--quiet"]) == 0
    rows = len(pd.read_csv(csv, usecols=["time_s"]))
    plateaus(open_log(csv))                                   # warm: imports, the matched filter's threshold
    def pandas_parse():
        pd.read_csv(csv)

    def gyroid_csv():
        plateaus(open_log(csv))

    t_pd = median_time(pandas_parse, a.repeats)

    def serial():
        with open(csv, "rb") as fh:
            pd.read_csv(fh)

    t_pd1 = median_time(serial, a.repeats)
    t_csv = median_time(gyroid_csv, a.repeats)
    t_pq = median_time(lambda: pq.read_table(parquet), a.repeats)
    t_gpq = median_time(lambda: plateaus(open_log(parquet)), a.repeats)
    import gyroid

    print(f"gyroid from {Path(gyroid.__file__).parent}")
    print(f"log: {rows} rows, CSV {csv.stat().st_size / 1e6:.0f} MB, Parquet {parquet.stat().st_size / 1e6:.0f} MB")
    print("| what | gyroid read + validate + reduce | baseline (parse only) | gyroid's share of the baseline rate |")
    print("| --- | --- | --- | --- |")
    print(f"| CSV | {t_csv:.3f} s ({rows / t_csv / 1e6:.2f} M rows/s) | pandas.read_csv {t_pd:.3f} s "
          f"({rows / t_pd / 1e6:.2f} M rows/s) | {t_pd / t_csv:.2f} |")
    print(f"| CSV | (same) | pandas.read_csv on a file handle (one thread) {t_pd1:.3f} s "
          f"({rows / t_pd1 / 1e6:.2f} M rows/s) | {t_pd1 / t_csv:.2f} |")
    print(f"| CSV, CPU time (both cores) | {CPU['gyroid_csv']:.3f} s | pandas.read_csv {CPU['pandas_parse']:.3f} s | |")
    print(f"| Parquet | {t_gpq:.3f} s ({rows / t_gpq / 1e6:.2f} M rows/s) | pyarrow read_table {t_pq:.3f} s "
          f"({rows / t_pq / 1e6:.2f} M rows/s) | {t_pq / t_gpq:.2f} |")
    if a.sizes == "none":
        return
    print()
    print("| rows | plateaus | read + reduce (fresh process) | peak RSS | gyroid fit --no-plots | peak RSS |")
    print("| --- | --- | --- | --- | --- | --- |")
    for size in (float(s) for s in a.sizes.split(",")):
        n = int(round(size * 1e6))
        path = d / f"long_{n}.csv"
        if not path.exists():
            facts = write_long_log(path, n, fmt="csv")
        else:
            facts = {"plateaus": int(np.ceil(n / 30_000))}
        tr, rr = child("reduce", path, d / "out", a.tree)
        tf, rf = child("fit", path, d / f"fit_{n}", a.tree)
        print(f"| {n / 1e6:g} M | {facts['plateaus']} | {tr:.2f} s | {rr:.0f} MB | {tf:.2f} s | {rf:.0f} MB |")


if __name__ == "__main__":
    main()

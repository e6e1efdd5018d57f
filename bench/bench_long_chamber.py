"""Benchmark: `gyroid lut` on long chamber logs of thousands of plateaus (the plateau covariance's memory and
time), in the source tree given, so that two commits can be compared side by side in one run.

Run:  .venv/bin/python bench/bench_long_chamber.py --tree /tmp/base --tree . [--case "poly, lag 12 min"]
          [--seed 1] [--repeats 1] [--dir /tmp/gyroid-bench-long] [--log LOG.csv] [--lut-args "--fix k=0.6"]

The logs come from the independent generator `data_synth/chamber3.py` (its cases: the ramps "poly, lag 12 min"
have 1 715 plateaus, the 17 h staircase "knee 2 deg w 2.5, steps, lag 5 min" 5 142). Each tree runs
`gyroid lut LOG --out DIR --latitude-deg 50.45 --no-plots` (every default) in a fresh process, compile cache off;
the wall time and the process's peak RSS (`resource.getrusage(RUSAGE_CHILDREN)`, one child per run) are
printed per tree, medians over the repeats, and the ratio of each tree to the first. The lut.json columns of the
trees are compared (largest relative difference). `--log` runs an existing log instead of a chamber3 case, and
`--lut-args` adds options to every run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

CHILD = """
import resource, sys
sys.path.insert(0, sys.argv[1])
from gyroid.cli import main
code = main(["lut", sys.argv[2], "--out", sys.argv[3], "--latitude-deg", "50.45", "--no-plots", "--overwrite", "--quiet",
             *sys.argv[4:]])
print("PEAK_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
sys.exit(code)
"""


def run(tree: str, log: Path, out: Path, extra: list[str]) -> tuple[float, float]:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", CHILD, tree, str(log), str(out), *extra], capture_output=True, text=True,
                       env=dict(os.environ, GYROID_JAX_CACHE="off"))
    wall = time.perf_counter() - t
    if r.returncode not in (0, 3):
        raise SystemExit(r.stderr[-2000:])
    peak = next(float(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("PEAK_KB"))
    return wall, peak / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", required=True, help="a gyroid checkout (repeat: the first is the baseline)")
    ap.add_argument("--case", default="poly, lag 12 min")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--dir", default="/tmp/gyroid-bench-long")
    ap.add_argument("--log", help="an existing log to run instead of a chamber3 case")
    ap.add_argument("--lut-args", default="", help="options added to every `gyroid lut` run")
    a = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from data_synth import chamber3

    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    log = Path(a.log) if a.log else d / f"{a.case.replace(' ', '_').replace(',', '')}_{a.seed}.csv"
    if not log.exists():
        cols, *_ = chamber3.case_log(a.case, a.seed)
        chamber3.write_csv(str(log), cols)
    results = {}
    for k in range(a.repeats):
        for i, tree in enumerate(a.tree):
            results.setdefault(i, []).append(run(str(Path(tree).resolve()), log, d / f"out{i}", a.lut_args.split()))
    base_wall = statistics.median(w for w, _ in results[0])
    base_peak = statistics.median(p for _, p in results[0])
    cols0 = json.loads((d / "out0" / "lut.json").read_text())["columns"]
    print(f"{'log ' + str(log) if a.log else f'case {a.case!r}, seed {a.seed}'}, {a.repeats} repeat(s), compile cache off"
          + (f", lut options {a.lut_args}" if a.lut_args else ""))
    for i, tree in enumerate(a.tree):
        wall = statistics.median(w for w, _ in results[i])
        peak = statistics.median(p for _, p in results[i])
        cols = json.loads((d / f"out{i}" / "lut.json").read_text())["columns"]
        worst = 0.0
        for name, v in cols0.items():
            try:
                x, y = (list(map(float, c)) for c in (cols[name], v))
            except (TypeError, ValueError):
                continue
            worst = max([worst] + [abs(p - q) / max(abs(q), 1e-300) for p, q in zip(x, y)])
        print(f"{tree}: wall {wall:.1f} s ({wall / base_wall:.2f} x baseline), peak RSS {peak:.2f} GB "
              f"({peak / base_peak:.2f} x baseline); lut.json columns vs baseline: largest relative difference {worst:.2g}")


if __name__ == "__main__":
    main()

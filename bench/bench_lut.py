"""Benchmark of `gyroid lut` with model selection: the padded temperature basis (one compilation for every
candidate model, `gyroid.fitting.BASIS_WIDTHS`) against the unpadded one (a compilation per candidate),
cold processes with the compile cache off, in the same run; then the default command in fresh processes with
the persistent compile cache filled by one earlier run.

Run:  .venv/bin/python bench/bench_lut.py [--repeats 3] [--dir /tmp/gyroid-bench-lut]

The log is `gyroid synth thermal --preset paper` (its default plan at 10 Hz) and the command the README's:
`gyroid lut thermal.csv --latitude-deg 50.45 --fix k=0.6 --t-min -40 --t-max 85 --t-step 1`, once with the
thermal-lag profile (the default) and once with `--thermal-lag-s none`. Medians over the repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CHILD = """
import sys
import gyroid.fitting as F
if sys.argv[1] == "unpadded":
    F.BASIS_WIDTHS = ()
from gyroid.cli import main
sys.exit(main(["lut", sys.argv[2], "--out", sys.argv[3], "--latitude-deg", "50.45", "--fix", "k=0.6", "--t-min", "-40",
               "--t-max", "85", "--t-step", "1", "--quiet", "--overwrite", *sys.argv[4:]]))
"""


def run(kind, log, out, extra, cache="off"):
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", CHILD, kind, str(log), str(out), *extra], capture_output=True, text=True,
                       env=dict(os.environ, GYROID_JAX_CACHE=str(cache)))
    if r.returncode not in (0, 3):
        raise SystemExit(r.stderr[-2000:])
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dir", default="/tmp/gyroid-bench-lut")
    a = ap.parse_args()
    from gyroid.cli import main as gyroid

    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    log = d / "thermal.csv"
    if not log.exists():
        assert gyroid(["synth", "thermal", "--preset", "paper", "--out", str(log), "--quiet"]) == 0
    rows = sum(1 for _ in open(log)) - 1
    print(f"log: {rows} rows ({log})")
    print("| command | padded basis (gyroid) | unpadded (one compilation per candidate) | ratio |")
    print("| --- | --- | --- | --- |")
    for label, extra in (("lut, thermal lag profiled (default)", []), ("lut --thermal-lag-s none", ["--thermal-lag-s", "none"])):
        t_p = statistics.median(run("padded", log, d / "p", extra) for _ in range(a.repeats))
        if not extra:
            t_p_default = t_p
        t_u = statistics.median(run("unpadded", log, d / "u", extra) for _ in range(a.repeats))
        print(f"| {label} | {t_p:.2f} s | {t_u:.2f} s | {t_u / t_p:.2f} |")
    # fresh processes with the persistent compile cache filled by one earlier run (issue 14 asks <= 5 s)
    cache = d / "jax-cache"
    run("padded", log, d / "c", [], cache)
    t_c = statistics.median(run("padded", log, d / "c", [], cache) for _ in range(a.repeats))
    print(f"lut (default), fresh process, compile cache filled: {t_c:.2f} s against {t_p_default:.2f} s with it off "
          f"(ratio {t_p_default / t_c:.2f}; issue 14 asks <= 5 s)")


if __name__ == "__main__":
    main()

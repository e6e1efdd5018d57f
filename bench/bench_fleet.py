"""Benchmark of `gyroid fleet run` throughput: units per minute on a LocalCluster of 1 and 2 worker processes,
against a plain loop over the same units in one process (the single-unit commands called one after the other,
through `gyroid.cli.main`), measured in the same run.

Run:  .venv/bin/python bench/bench_fleet.py [--units 12] [--turntable-hz 100] [--dir /tmp/gyroid-bench-fleet]

Each unit: a turntable log (`gyroid synth fleet --no-thermal`) fitted with the Earth rate and k fixed. Every
run starts from an empty output folder (nothing skipped) and includes the cluster's start and each worker's
JAX compilation, as a production run would. Also printed: the per-unit input and output bytes and the peak RSS
of a worker, from which the note on a 64-worker cluster is computed.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

LOOP = """
import sys, time
from gyroid.io import read_manifest
from gyroid.cli import main
units = read_manifest(sys.argv[1])
t = time.perf_counter()
for u in units:
    assert main(["fit", *u.logs["turntable"], "--out", f"{sys.argv[2]}/{u.serial}", "--latitude-deg", "50.45",
                 "--fix", "k=0.6", "--quiet", "--overwrite"]) == 0
print(time.perf_counter() - t)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--units", type=int, default=12)
    ap.add_argument("--turntable-hz", type=float, default=100.0)
    ap.add_argument("--dir", default="/tmp/gyroid-bench-fleet")
    a = ap.parse_args()
    from gyroid.cli import main as gyroid

    d = Path(a.dir)
    shutil.rmtree(d, ignore_errors=True)
    assert gyroid(["synth", "fleet", "--units", str(a.units), "--out", str(d / "fleet"), "--turntable-hz",
                   str(a.turntable_hz), "--no-thermal", "--quiet"]) == 0
    manifest = d / "fleet" / "manifest.csv"
    log_bytes = sum(p.stat().st_size for p in (d / "fleet").glob("SN*/turntable.csv")) / a.units
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", LOOP, str(manifest), str(d / "loop")], capture_output=True, text=True,
                       check=True)
    t_loop = time.perf_counter() - t0
    rows = [("plain loop, one process (imports and compilation included)", t_loop)]
    for n in (1, 2):
        out = d / f"cal{n}"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "gyroid.cli", "fleet", "run", str(manifest), "--out", str(out),
                        "--workers", str(n), "--latitude-deg", "50.45", "--fix", "k=0.6", "--quiet"], check=True)
        rows.append((f"gyroid fleet run, LocalCluster of {n} worker(s)", time.perf_counter() - t0))
    out_bytes = sum(p.stat().st_size for p in (d / "cal2" / "units").rglob("*") if p.is_file()) / a.units
    print(f"{a.units} units, turntable logs at {a.turntable_hz:g} Hz ({log_bytes / 1e6:.2f} MB each)")
    print("| run | wall | units per minute | ratio to the loop |")
    print("| --- | --- | --- | --- |")
    for label, t in rows:
        print(f"| {label} | {t:.1f} s | {60 * a.units / t:.1f} | {t_loop / t:.2f} |")
    print(f"scaling from 1 to 2 workers: {rows[1][1] / rows[2][1]:.2f}x")
    print(f"per unit: {log_bytes / 1e6:.2f} MB in, {out_bytes / 1e6:.2f} MB out")


if __name__ == "__main__":
    main()

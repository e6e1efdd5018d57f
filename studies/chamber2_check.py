"""Study: `gyroid lut` with its defaults on the second independent chamber generator (issue 12).

Run:  .venv/bin/python studies/chamber2_check.py --out studies/results/chamber2 [--seeds 3] [--case NAME ...]

`data_synth/chamber2.py` was written by a helper that never read gyroid's code: 20 Hz, 15 s plateaus, θ = 0 …
75° every 15° × (+90, −90, +30 °/s), white noise 2.5e−4 / 2.8e−4 with ρ = 0.5, the chamber sensor logged with
0.02 °C noise, the resonator an RK4 first-order lag of the air; k has its own cubic tempco; laws ``poly``,
``arrhenius`` (here 0.10 / 0.14 / 0.12 eV, a θ_B swing of 10°) or ``knee`` (a cold-side tanh 4 °C wide at 0 °C
*times* the cubic laws of d_xx and d_xy); plans ``ramps`` (−40 → 85 → −40 °C at 1 °C/min with soaks at the
ends, 366 000 rows) or ``soaks``. Each log is written as CSV and run through ``gyroid lut LOG --out DIR
--latitude-deg 50.45 --no-plots`` (the CLI in-process, every default). Scored on the table's tested rows
against the generator's own laws at each row's temperature (`chamber2.truth_theta_b`, `truth_theta_mk`):
the largest |error|/1σ and error of θ_B and θ_MK, the failed checks, the exit code, whether the table was
refused and why, and τ_th with its z. One JSON line per run in DIR/runs.jsonl, the table in DIR/summary.md.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CASES = {
    "poly, no lag": dict(laws="poly", lag_s=0.0, plan="ramps"),
    "poly, lag 10 min": dict(laws="poly", lag_s=600.0, plan="ramps"),
    "poly, lag 20 min": dict(laws="poly", lag_s=1200.0, plan="ramps"),
    "Arrhenius, lag 5 min": dict(laws="arrhenius", lag_s=300.0, plan="ramps"),
    "Arrhenius, lag 10 min": dict(laws="arrhenius", lag_s=600.0, plan="ramps"),
    "knee 1 deg, lag 5 min": dict(laws="knee", knee_step_deg=1.0, lag_s=300.0, plan="ramps"),
    "knee 1 deg, lag 20 min": dict(laws="knee", knee_step_deg=1.0, lag_s=1200.0, plan="ramps"),
    "knee 2 deg, lag 10 min": dict(laws="knee", knee_step_deg=2.0, lag_s=600.0, plan="ramps"),
    "knee 2 deg, lag 20 min": dict(laws="knee", knee_step_deg=2.0, lag_s=1200.0, plan="ramps"),
    "poly, soaks, lag 10 min": dict(laws="poly", lag_s=600.0, plan="soaks"),
    "knee 2 deg, soaks, lag 10 min": dict(laws="knee", knee_step_deg=2.0, lag_s=600.0, plan="soaks"),
    "Arrhenius, soaks, lag 5 min": dict(laws="arrhenius", lag_s=300.0, plan="soaks"),
}
ARRHENIUS_EV = (0.10, 0.14, 0.12)
"""Activation energies of d_xx, d_yy, d_xy [eV]; the generator's default (0.10, 0.20, 0.15) swings θ_B by 24°."""


def run_one(case: str, seed: int) -> dict:
    from data_synth import chamber2 as c2
    from gyroid.cli import main

    kw = dict(CASES[case])
    law = c2.Laws(kw.pop("laws"), knee_step_deg=kw.pop("knee_step_deg", 2.0), arrhenius_ev=ARRHENIUS_EV)
    with tempfile.TemporaryDirectory() as tmp:
        cols, truth = c2.make_log(law, seed=seed, **kw)
        c2.write_log(tmp, cols, truth)
        out = Path(tmp) / "lut"
        t0 = time.perf_counter()
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = main(["lut", str(Path(tmp) / "log.csv"), "--out", str(out), "--latitude-deg", "50.45", "--no-plots"])
        run_s = time.perf_counter() - t0
        row = {"case": case, "seed": seed, "exit": code, "run_s": run_s,
               "warnings": [line[9:160] for line in err.getvalue().splitlines() if line.startswith("WARNING:")]}
        if not (out / "lut.json").exists():
            row["error"] = err.getvalue().strip().splitlines()[-1:]
            return row
        doc = json.loads((out / "lut.json").read_text())
    m, c = doc["metadata"], doc["columns"]
    T = np.asarray(c["temperature_c"], float)
    inside = np.asarray(c["extrapolated"]) == 0
    lag = m.get("thermal_lag") or {}
    row.update(refused=m.get("refused"), failed=m.get("adequacy_failed"), tested_range_c=m.get("tested_range_c"),
               tau_s=lag.get("tau_s"), tau_s_stderr=lag.get("tau_s_stderr"), nodes=lag.get("nodes"))
    if lag.get("tau_s_stderr"):
        row["tau_z"] = (lag["tau_s"] - kw["lag_s"]) / lag["tau_s_stderr"]
    for k, f in (("theta_b_deg", c2.truth_theta_b), ("theta_mk_deg", c2.truth_theta_mk)):
        e = (np.asarray(c[k], float) - f(T, law))[inside]
        s = np.asarray(c[k.replace("_deg", "_sigma_deg")], float)[inside]          # the table's stated (band) 1σ
        sp = np.asarray(c.get(k.replace("_deg", "_pointwise_sigma_deg"), s), float)[inside]
        row[k] = {"max_abs_z": float(np.max(np.abs(e / s))), "max_abs_z_pointwise": float(np.max(np.abs(e / sp))),
                  "max_abs_error_deg": float(np.max(np.abs(e)))}
    row["band_factor"] = (m.get("band") or {}).get("factor")
    return row


def summary(rows: list[dict]) -> str:
    out = ["# `gyroid lut` on the second independent chamber generator (issue 12)", "",
           "Generator, plans and scoring as in the docstring of `studies/chamber2_check.py`. *Honest*: θ_B and θ_MK "
           "within 3 stated σ at every tested row (the stated σ is the table's `theta_*_sigma_deg`: since the simultaneous band, the pointwise 1σ times the band factor c/3; the pointwise figures in brackets); *refused*: exit 3 with `metadata.refused` naming the reason.", "",
           "| case | runs | honest | refused | neither | exit codes | worst \\|z\\| θ_B / θ_MK (not refused) | "
           "max error θ_B [°] | τ_th z | refusals | run s (median) |", "| --- | " * 1 + "--- | " * 10]
    for case in CASES:
        rs = [r for r in rows if r["case"] == case]
        if not rs:
            continue
        ok = [r for r in rs if "theta_b_deg" in r]
        honest = [r for r in ok if max(r["theta_b_deg"]["max_abs_z"], r["theta_mk_deg"]["max_abs_z"]) <= 3.0]
        refused = [r for r in ok if r.get("refused")]
        kept = [r for r in ok if not r.get("refused")]
        worst = (f"{max(r['theta_b_deg']['max_abs_z'] for r in kept):.2f} / "
                 f"{max(r['theta_mk_deg']['max_abs_z'] for r in kept):.2f}") if kept else "-"
        pw = [r for r in kept if "max_abs_z_pointwise" in r["theta_b_deg"]]
        if pw:
            worst += (f" (pointwise {max(r['theta_b_deg']['max_abs_z_pointwise'] for r in pw):.2f} / "
                      f"{max(r['theta_mk_deg']['max_abs_z_pointwise'] for r in pw):.2f}; band factor "
                      f"{min(r['band_factor'] for r in pw):.2f} .. {max(r['band_factor'] for r in pw):.2f})")
        err = f"{max(r['theta_b_deg']['max_abs_error_deg'] for r in ok):.2g}" if ok else "-"
        tz = [r["tau_z"] for r in ok if "tau_z" in r]
        why = sorted({(r["refused"] or "").split(" (")[0] for r in refused})
        out.append(f"| {case} | {len(rs)} | {len(honest)} | {len(refused)} | "
                   f"{len([r for r in rs if r not in honest and r not in refused])} | "
                   f"{','.join(str(r['exit']) for r in rs)} | {worst} | {err} | "
                   f"{f'{min(tz):.2g} .. {max(tz):.2g}' if tz else '-'} | {'; '.join(why) or '-'} | "
                   f"{np.median([r['run_s'] for r in rs]):.0f} |")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--case", action="append", choices=list(CASES))
    ap.add_argument("--replot", action="store_true", help="only rewrite summary.md from runs.jsonl")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs.jsonl"
    if not a.replot:
        for case in a.case or list(CASES):
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                r = run_one(case, seed)
                with runs.open("a") as f:
                    f.write(json.dumps(r) + "\n")
                z = (f"z {r['theta_b_deg']['max_abs_z']:.2f}/{r['theta_mk_deg']['max_abs_z']:.2f}"
                     if "theta_b_deg" in r else r.get("error"))
                print(f"{case} seed {seed}: exit {r['exit']} {z} refused {bool(r.get('refused'))} "
                      f"({r['run_s']:.0f} s)", flush=True)
                rows = [json.loads(line) for line in runs.open()]
                (out / "summary.md").write_text(summary(rows))
    rows = [json.loads(line) for line in runs.open()] if runs.exists() else []
    (out / "summary.md").write_text(summary(rows))


if __name__ == "__main__":
    main()

"""Study: `gyroid lut` with its defaults on the independent chamber generators written apart from gyroid (issue 12).

Run:  .venv/bin/python studies/chamber_check.py --generator chamber2 --out studies/results/chamber2 [--seeds 3] [--case NAME ...]
      .venv/bin/python studies/chamber_check.py --generator chamber3 --out studies/results/chamber3 [--seeds 3]

Both generators were written by helpers that never read gyroid's code (their docstrings state every choice).

`data_synth/chamber2.py`: 20 Hz, 15 s plateaus, θ = 0 … 75° every 15° × (+90, −90, +30 °/s), white noise 2.5e−4 /
2.8e−4 with ρ = 0.5, the chamber sensor logged with 0.02 °C noise, the resonator an RK4 first-order lag of the air;
k has its own cubic tempco; laws ``poly``, ``arrhenius`` (here 0.10 / 0.14 / 0.12 eV, a θ_B swing of 10°) or
``knee`` (a cold-side tanh 4 °C wide at 0 °C *times* the cubic laws of d_xx and d_xy); plans ``ramps`` (−40 → 85 →
−40 °C at 1 °C/min with soaks at the ends, 366 000 rows) or ``soaks``.

`data_synth/chamber3.py`: 25 Hz, 12 s plateaus, θ = 0 … 157.5° every 22.5° × (±50, ±150 °/s), white noise 3e−4 /
2.5e−4 with ρ = 0.3, the sensor logged with 0.015 °C noise, the resonator lag integrated in closed form; laws
polynomial (k with a tempco), Arrhenius, or an *additive* tanh knee at 0 °C in d_xx and d_xy (0.5–2° steps in θ_B,
2.5 or 5 °C wide); plans ``ramps`` (heating at 1.5 °C/min, cooling at 0.75 °C/min), ``steps`` (soaks every
12.5 °C up and down) and ``cycles`` (two cycles at 2 °C/min).

Each log is written as CSV and run through ``gyroid lut LOG --out DIR --latitude-deg 50.45 --no-plots`` (the CLI
in-process, every default). Scored on the table's tested rows against the generator's own laws at each row's
temperature: the largest |error| over the stated 1σ (the table's `theta_*_sigma_deg`, the simultaneous band's)
and over the pointwise 1σ, the error of θ_B and θ_MK, the failed checks, the exit code, whether the table was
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

CHAMBER2_CASES = {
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
    # 1/f noise of ADEV floor 1.48e-5 (std 4.4e-5 over the 366 000 samples): 1 220 plateaus, more than are weighed
    # by a REML of the plateau means, so the floor comes from the Haar statistics inside them
    "poly, lag 10 min, flicker": dict(laws="poly", lag_s=600.0, plan="ramps", flicker_sigma=4.4e-5),
    "knee 2 deg, lag 10 min, flicker": dict(laws="knee", knee_step_deg=2.0, lag_s=600.0, plan="ramps",
                                            flicker_sigma=4.4e-5),
    "Arrhenius, lag 10 min, flicker": dict(laws="arrhenius", lag_s=600.0, plan="ramps", flicker_sigma=4.4e-5),
}
ARRHENIUS_EV = (0.10, 0.14, 0.12)
"""Activation energies of d_xx, d_yy, d_xy [eV]; the generator's default (0.10, 0.20, 0.15) swings θ_B by 24°."""


def chamber2_case(case: str, seed: int, tmp: str):
    """Write chamber2's log of `case` as tmp/log.csv; return (θ_B(T), θ_MK(T), τ_th [s]) of its truth."""
    from data_synth import chamber2 as c2

    kw = dict(CHAMBER2_CASES[case])
    law = c2.Laws(kw.pop("laws"), knee_step_deg=kw.pop("knee_step_deg", 2.0), arrhenius_ev=ARRHENIUS_EV)
    cols, truth = c2.make_log(law, seed=seed, **kw)
    c2.write_log(tmp, cols, truth)
    return (lambda T: c2.truth_theta_b(T, law)), (lambda T: c2.truth_theta_mk(T, law)), kw["lag_s"]


def chamber3_case(case: str, seed: int, tmp: str):
    """The same for chamber3 (`case_log`, `write_csv`)."""
    from data_synth import chamber3 as c3

    cols, theta_b, theta_mk, lag_s = c3.case_log(case, seed)
    c3.write_csv(Path(tmp) / "log.csv", cols)
    return theta_b, theta_mk, lag_s


def generator_cases(name: str) -> dict:
    if name == "chamber2":
        return CHAMBER2_CASES
    from data_synth import chamber3

    return chamber3.CASES


def run_one(generator: str, case: str, seed: int) -> dict:
    from gyroid.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        theta_b, theta_mk, lag_s = (chamber2_case if generator == "chamber2" else chamber3_case)(case, seed, tmp)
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
        row["tau_z"] = (lag["tau_s"] - lag_s) / lag["tau_s_stderr"]
    for k, f in (("theta_b_deg", theta_b), ("theta_mk_deg", theta_mk)):
        e = (np.asarray(c[k], float) - f(T))[inside]
        s = np.asarray(c[k.replace("_deg", "_sigma_deg")], float)[inside]          # the table's stated (band) 1σ
        sp = np.asarray(c.get(k.replace("_deg", "_pointwise_sigma_deg"), s), float)[inside]
        row[k] = {"max_abs_z": float(np.max(np.abs(e / s))), "max_abs_z_pointwise": float(np.max(np.abs(e / sp))),
                  "max_abs_error_deg": float(np.max(np.abs(e)))}
    row["band_factor"] = (m.get("band") or {}).get("factor")
    return row


def summary(rows: list[dict], generator: str, cases) -> str:
    out = [f"# `gyroid lut` on the independent chamber generator `data_synth/{generator}.py` (issue 12)", "",
           "Generator, plans and scoring as in the docstring of `studies/chamber_check.py`. *Honest*: θ_B and θ_MK "
           "within 3 stated σ at every tested row (the stated σ is the table's `theta_*_sigma_deg`: since the simultaneous band, the pointwise 1σ times the band factor c/3; the pointwise figures in brackets); *refused*: exit 3 with `metadata.refused` naming the reason.", "",
           "| case | runs | honest | refused | neither | exit codes | worst \\|z\\| θ_B / θ_MK (not refused) | "
           "max error θ_B [°] | τ_th z | refusals | run s (median) |", "| --- | " * 1 + "--- | " * 10]
    for case in cases:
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
    ap.add_argument("--generator", choices=("chamber2", "chamber3"), default="chamber2")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--case", action="append")
    ap.add_argument("--replot", action="store_true", help="only rewrite summary.md from runs.jsonl")
    a = ap.parse_args(argv)
    cases = generator_cases(a.generator)
    unknown = [c for c in a.case or () if c not in cases]
    if unknown:
        ap.error(f"unknown case(s) {unknown} of {a.generator}: {list(cases)}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs.jsonl"
    if not a.replot:
        for case in a.case or list(cases):
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                r = run_one(a.generator, case, seed)
                with runs.open("a") as f:
                    f.write(json.dumps(r) + "\n")
                z = (f"z {r['theta_b_deg']['max_abs_z']:.2f}/{r['theta_mk_deg']['max_abs_z']:.2f}"
                     if "theta_b_deg" in r else r.get("error"))
                print(f"{case} seed {seed}: exit {r['exit']} {z} refused {bool(r.get('refused'))} "
                      f"({r['run_s']:.0f} s)", flush=True)
                rows = [json.loads(line) for line in runs.open()]
                (out / "summary.md").write_text(summary(rows, a.generator, cases))
    rows = [json.loads(line) for line in runs.open()] if runs.exists() else []
    (out / "summary.md").write_text(summary(rows, a.generator, cases))


if __name__ == "__main__":
    main()

"""Study: are the thermal tables honest on chamber logs with lag, Arrhenius laws and knees? (issue 12)

Run:  .venv/bin/python studies/thermal_coverage.py --out studies/results/thermal_coverage --seeds 10
      [--case NAME ...] [--first-seed 2000]

Logs come from the independent generator `data_synth/chamber.py` (numpy, apart from the fit code): two legs
−40 → 85 → −40 °C at 2 °C/min with 10 min soaks at the ends, the turntable cycling θ = 0, 11.25, 22.5,
33.75, 45° × (+60, −60, 0 °/s), 10 s each, 10 Hz; white noise σ = 3e−4/3.2e−4 per sample, ρ = 0.64; the
chamber sensor logged with 0.01 °C noise; the resonator lagging it by τ_th. The soak case steps every 10 °C
from −40 to 80 with 30 min soaks instead. Every log is fitted with the defaults of `gyroid lut`
(`temperature_model="auto"`, `thermal_lag="auto"`, k fixed at 0.6, latitude 50.45°), and the table is
built on −40 … 85 °C at 1 °C. Per seed, on the tested rows: the largest |error|/1σ of θ_B and θ_MK, the
largest error, the share of rows within 0.005°, τ_th and its z, the failed checks, and whether the table
is refused (1σ above 0.01° somewhere: `gyroid.lut.refusal`). A seed is *honest* when neither angle has
|z| > 3 anywhere, *flagged* when a check failed or the table was refused. One JSON line per seed is
appended to DIR/runs.jsonl as it finishes; DIR/summary.md is rewritten after every seed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

CASES = {
    "poly, no lag": ("poly", 0.0, "ramps"),
    "poly, lag 10 min": ("poly", 600.0, "ramps"),
    "Arrhenius 0.15 eV, lag 5 min": ("arrhenius", 300.0, "ramps"),
    "knee 1 deg, no lag": ("knee1", 0.0, "ramps"),
    "knee 2 deg, lag 20 min": ("knee2", 1200.0, "ramps"),
    "knee 2 deg, soaks every 10 C, lag 10 min": ("knee2", 600.0, "soaks"),
}


def laws_of(name):
    from data_synth import chamber as ch

    return {"poly": ch.polynomial_laws, "arrhenius": lambda: ch.arrhenius_laws(0.15, poly=True),
            "knee1": lambda: ch.knee_laws(1.0), "knee2": lambda: ch.knee_laws(2.0)}[name]()


def run_one(case: str, seed: int) -> dict:
    from data_synth import chamber as ch
    from gyroid.fitting import fit
    from gyroid.io import Log
    from gyroid.lut import build_table, refusal

    law_name, lag, plan = CASES[case]
    laws = laws_of(law_name)
    prog = (ch.ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0) if plan == "ramps"
            else ch.soak_programme(list(range(-40, 81, 10)), 1800.0, ramp_c_per_min=2.0))
    cols = ch.chamber_log(laws, prog, ch.Plan(dwell_s=10.0), lag_s=lag, seed=seed)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, f"{case}-{seed}")
    t0 = time.perf_counter()
    res = fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45)
    fit_s = time.perf_counter() - t0
    tab = build_table(res, res.plateaus, -40.0, 85.0, 1.0)
    inside = tab["extrapolated"] == 0
    tr = ch.truth_angles(laws, tab["temperature_c"])
    out = {"case": case, "seed": seed, "fit_s": fit_s, "model": res.temperature_model.describe(),
           "failed": [c.name for c in res.adequacy if c.result == "fail"], "refused": refusal(tab, 0.01, res.adequacy)}
    for k in ("theta_b_deg", "theta_mk_deg"):
        e = (tab[k] - tr[k])[inside]
        s = tab[k.replace("_deg", "_sigma_deg")][inside]
        out[k] = {"max_abs_z": float(np.max(np.abs(e / s))), "max_abs_error_deg": float(np.max(np.abs(e))),
                  "within_0.005": float(np.mean(np.abs(e) < 0.005)), "max_sigma_deg": float(np.max(s))}
    lagd = res.thermal_lag or {}
    out["tau_s"], out["tau_stderr_s"] = lagd.get("tau_s", 0.0), lagd.get("tau_s_stderr", 0.0)
    out["tau_z"] = ((out["tau_s"] - lag) / out["tau_stderr_s"]) if out["tau_stderr_s"] else None
    out["lag_kept"] = bool(lagd.get("kept"))
    return out


def is_refused(r: dict) -> bool:
    """Whether `gyroid lut` refuses the seed's table: recorded, or (runs before the rule) from its failed checks."""
    from gyroid.lut import REFUSING_CHECKS

    return bool(r["refused"]) or any(c in REFUSING_CHECKS for c in r["failed"])


def summary(rows: list[dict]) -> str:
    lines = ["# Thermal tables on independent chamber logs (issue 12)", "",
             "Generator, plan and fit as in the docstring of `studies/thermal_coverage.py`. A seed is *honest* "
             "when θ_B and θ_MK are within 3 stated σ at every tested degree; *flagged* when a check failed or "
             "the table was refused (1σ > 0.01°).", "",
             "A table is *refused* (`gyroid.lut.refusal`) when a check of `gyroid.lut.REFUSING_CHECKS` failed or its "
             "1σ exceeds 0.01°; runs recorded before that rule (their `refused` is null) are scored from their recorded "
             "checks by the same rule. The acceptance asks every seed to be honest or refused.", "",
             "| case | seeds | honest | refused | neither (acceptance unmet) | flagged | silently wrong | worst \\|z\\| "
             "θ_B / θ_MK (unflagged) | max error θ_B [°] | rows within 0.005° (median) | τ_th found (z range) | "
             "fit s (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for case in CASES:
        rs = [r for r in rows if r["case"] == case]
        if not rs:
            continue
        honest = [max(r["theta_b_deg"]["max_abs_z"], r["theta_mk_deg"]["max_abs_z"]) <= 3.0 for r in rs]
        refused = [is_refused(r) for r in rs]
        flagged = [bool(r["failed"] or f) for r, f in zip(rs, refused)]
        silent = sum(1 for h, f in zip(honest, flagged) if not h and not f)
        unmet = sum(1 for h, f in zip(honest, refused) if not h and not f)
        unfl = [r for r, f in zip(rs, flagged) if not f]
        worst = (f"{max(r['theta_b_deg']['max_abs_z'] for r in unfl):.2g} / "
                 f"{max(r['theta_mk_deg']['max_abs_z'] for r in unfl):.2g}") if unfl else "-"
        taus = [r["tau_z"] for r in rs if r["tau_z"] is not None]
        lag_txt = (f"{sum(r['lag_kept'] for r in rs)}/{len(rs)}" + (f" ({min(taus):.2g} .. {max(taus):.2g})" if taus else ""))
        lines.append(f"| {case} | {len(rs)} | {sum(honest)} | {sum(refused)} | {unmet} | {sum(flagged)} | {silent} | "
                     f"{worst} | "
                     f"{max(r['theta_b_deg']['max_abs_error_deg'] for r in rs):.2g} | "
                     f"{np.median([r['theta_b_deg']['within_0.005'] for r in rs]):.2f} | {lag_txt} | "
                     f"{np.median([r['fit_s'] for r in rs]):.0f} |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict]):
    """Per case and seed: the largest |error|/1σ of θ_B and θ_MK over the tested rows (the acceptance's 3σ line),
    refused tables hollow; and τ_th's z where a lag was fitted."""
    from gyroid.plots import _figure

    cases = [c for c in CASES if any(r["case"] == c for r in rows)]
    fig, (ax, axt) = _figure(1, 2, figsize=(12, 4.8), width_ratios=[2, 1])
    for i, case in enumerate(cases):
        rs = [r for r in rows if r["case"] == case]
        for j, (key, col) in enumerate((("theta_b_deg", "C0"), ("theta_mk_deg", "C1"))):
            z = np.array([r[key]["max_abs_z"] for r in rs])
            ref = np.array([is_refused(r) for r in rs])
            x = i + (j - 0.5) * 0.25 + np.linspace(-0.06, 0.06, len(rs))
            lab = ("θ_B" if j == 0 else "θ_MK") if i == 0 else None
            ax.scatter(x[~ref], z[~ref], color=col, s=16, label=lab)
            ax.scatter(x[ref], z[ref], facecolors="none", edgecolors=col, s=16,
                       label=(lab + ", table refused") if lab else None)
        tz = [r["tau_z"] for r in rs if r["tau_z"] is not None]
        if tz:
            axt.scatter(np.full(len(tz), i) + np.linspace(-0.1, 0.1, len(tz)), tz, color="C2", s=16)
    ax.axhline(3.0, color="0.4", ls="--", lw=0.9, label="3σ")
    ax.set_yscale("log")
    ax.set_xticks(range(len(cases)), [c.replace(", ", ",\n") for c in cases], fontsize=7)
    ax.set_ylabel("max |error| / stated 1σ over the tested rows")
    ax.legend(fontsize=7)
    axt.axhspan(-3, 3, color="0.9", zorder=0, label="±3σ")
    axt.set_xticks(range(len(cases)), [c.replace(", ", ",\n") for c in cases], fontsize=6)
    axt.set_ylabel("τ_th: (estimate − truth) / stated 1σ")
    fig.suptitle("Thermal tables on independent chamber logs (studies/thermal_coverage.py)", fontsize=10)
    return fig


def write_outputs(out: Path, rows: list[dict]) -> None:
    """summary.md and coverage.png in `out`."""
    from gyroid.io import figure_png

    (out / "summary.md").write_text(summary(rows))
    (out / "coverage.png").write_bytes(figure_png(figure(rows)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/results/thermal_coverage")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--case", action="append", choices=list(CASES))
    ap.add_argument("--replot", action="store_true", help="only rewrite summary.md and coverage.png from runs.jsonl")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = out / "runs.jsonl"
    rows = [json.loads(x) for x in runs.read_text().splitlines()] if runs.exists() else []
    done = {(r["case"], r["seed"]) for r in rows}
    if a.replot:
        write_outputs(out, rows)
        print(summary(rows))
        return
    for case in a.case or list(CASES):
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            if (case, seed) in done:
                continue
            r = run_one(case, seed)
            rows.append(r)
            with runs.open("a") as f:
                f.write(json.dumps(r) + "\n")
            write_outputs(out, rows)
            print(f"{case} seed {seed}: z {r['theta_b_deg']['max_abs_z']:.3g}/{r['theta_mk_deg']['max_abs_z']:.3g} "
                  f"failed {r['failed']} refused {bool(r['refused'])} tau {r['tau_s']:.5g} ({r['fit_s']:.0f} s)",
                  flush=True)
    print(summary(rows))


if __name__ == "__main__":
    main()

"""Study: are the thermal tables honest on chamber logs with lag, Arrhenius laws and knees? (issue 12)

Run:  .venv/bin/python studies/thermal_coverage.py --out studies/results/thermal_coverage --seeds 10
      [--case NAME ...] [--first-seed 2000]

Logs come from the independent generator `data_synth/chamber.py` (numpy, apart from the fit code): two legs
−40 → 85 → −40 °C at 2 °C/min with 10 min soaks at the ends, the turntable cycling θ = 0, 11.25, 22.5,
33.75, 45° × (+60, −60, 0 °/s), 10 s each, 10 Hz; white noise σ = 3e−4/3.2e−4 per sample, ρ = 0.64; the
chamber sensor logged with 0.01 °C noise (in the "held" cases read once a second and repeated in between, as a
DAQ fills a slow channel into a fast log, once on the second and once with 50 ms of jitter; and read every 10 s,
one reading per plateau); the resonator lagging it by τ_th. The soak case steps every 10 °C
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
    "poly, soaks every 10 C, lag 10 min": ("poly", 600.0, "soaks"),
    "poly, two-node lag 10 + 5 min": ("poly", 600.0, "ramps", 300.0),
    "poly, lag 10 min, 1 Hz temperature held": ("poly", 600.0, "ramps"),
    "poly, lag 10 min, 1 Hz temperature held, 50 ms jitter": ("poly", 600.0, "ramps"),
    "poly, lag 10 min, temperature read every 10 s": ("poly", 600.0, "ramps"),
}
"""case: (laws, lag τ1 [s], plan[, τ2 [s] of a second node: chamber → case (τ1) → resonator (τ2)])."""

HELD = {"poly, lag 10 min, 1 Hz temperature held": (10, 0.0),
        "poly, lag 10 min, 1 Hz temperature held, 50 ms jitter": (10, 0.05),
        "poly, lag 10 min, temperature read every 10 s": (100, 0.0)}
"""case: the logged temperature read every m samples only and held in between (a slow DAQ channel), and the
std of the readings' times about that grid [s] (a DAQ polling the sensor on its own clock)."""


def laws_of(name):
    from data_synth import chamber as ch

    return {"poly": ch.polynomial_laws, "arrhenius": lambda: ch.arrhenius_laws(0.15, poly=True),
            "knee1": lambda: ch.knee_laws(1.0), "knee2": lambda: ch.knee_laws(2.0)}[name]()


def run_one(case: str, seed: int) -> dict:
    from data_synth import chamber as ch
    from gyroid.fitting import fit
    from gyroid.io import Log
    from gyroid.lut import build, refusal

    law_name, lag, plan, *node2 = CASES[case]
    lag2 = node2[0] if node2 else 0.0
    laws = laws_of(law_name)
    prog = (ch.ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0) if plan == "ramps"
            else ch.soak_programme(list(range(-40, 81, 10)), 1800.0, ramp_c_per_min=2.0))
    cols = ch.chamber_log(laws, prog, ch.Plan(dwell_s=10.0), lag_s=lag, lag2_s=lag2, seed=seed,
                          temperature_every=HELD.get(case, (1, 0.0))[0], temperature_jitter_s=HELD.get(case, (1, 0.0))[1])
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, f"{case}-{seed}")
    t0 = time.perf_counter()
    res = fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45)
    fit_s = time.perf_counter() - t0
    lut = build(res, -40.0, 85.0)          # as `gyroid lut`: the step its default chooses, and its checks
    tab = lut.columns
    step = float(tab["temperature_c"][1] - tab["temperature_c"][0])
    checks = (*res.adequacy, *lut.checks)
    inside = tab["extrapolated"] == 0
    tr = ch.truth_angles(laws, tab["temperature_c"])
    out = {"case": case, "seed": seed, "fit_s": fit_s, "model": res.temperature_model.describe(),
           "failed": [c.name for c in checks if c.result == "fail"], "refused": refusal(tab, 0.01, checks),
           "interpolation_ratio": checks[-1].statistic, "t_step_c": step}
    for k in ("theta_b_deg", "theta_mk_deg"):
        e = (tab[k] - tr[k])[inside]
        s = tab[k.replace("_deg", "_sigma_deg")][inside]               # the stated 1σ: the simultaneous band's
        sp = tab.get(k.replace("_deg", "_pointwise_sigma_deg"), s)[inside]
        out[k] = {"max_abs_z": float(np.max(np.abs(e / s))), "max_abs_z_pointwise": float(np.max(np.abs(e / sp))),
                  "max_abs_error_deg": float(np.max(np.abs(e))),
                  "within_0.005": float(np.mean(np.abs(e) < 0.005)), "max_sigma_deg": float(np.max(s)),
                  "z": (e / sp).tolist()}          # pointwise, at every tested degree (`band_z_text`)
    out["band_factor"] = (lut.extra_metadata.get("band") or {}).get("factor")
    out["temperature_c"] = tab["temperature_c"][inside].tolist()
    out["held_out"] = held_out(res, laws, lag, seed, lag2, step)
    lagd = res.thermal_lag or {}
    out["tau_s"], out["tau_stderr_s"] = lagd.get("tau_s", 0.0), lagd.get("tau_s_stderr", 0.0)
    # two nodes: a steady ramp sees τ1 + τ2, the lag a first-order fit should find
    out["tau_z"] = ((out["tau_s"] - lag - lag2) / out["tau_stderr_s"]) if out["tau_stderr_s"] else None
    out["lag_kept"] = bool(lagd.get("kept"))
    out["lag_nodes"] = int(lagd.get("nodes", 1)) if out["lag_kept"] else 0
    if lagd.get("nodes") == 2:          # the nodes against the generator's (τ1 case, τ2 resonator; they commute)
        fit_nodes = sorted((lagd["tau1_s"], lagd["tau2_s"]), reverse=True)
        true_nodes = sorted((lag, lag2), reverse=True)
        out["tau_nodes_s"], out["tau_nodes_z"] = fit_nodes, [
            (f - t) / s for f, t, s in zip(fit_nodes, true_nodes,
                                           sorted((lagd["tau1_s_stderr"], lagd["tau2_s_stderr"]), reverse=True))]
    return out


HELD_OUT_RAMP_C_PER_MIN = 1.0
"""The held-out log's ramp rate: half the calibration's, so that a wrong τ_th shows (it shifts the
temperature by rate × error)."""


def firmware_temperature(time_s: np.ndarray, temp_c: np.ndarray, tau_s: float, start_s: float = 10.0,
                         q: float = 0.0) -> np.ndarray:
    """What firmware looks the table up with (lut.h's recipe): the sensor reading through the discrete
    first-order filter y_k = y_{k−1} + (1 − e^{−Δt/τ})(x_k − y_{k−1}), started as the running mean of the
    readings of the first `start_s` seconds (τ = 0: the reading); two nodes (shape q = τ₁τ₂/τ²): the same
    recursion with τ₁, then with τ₂ on its output, from the same start."""
    if tau_s <= 0:
        return temp_c
    root = np.sqrt(max(1.0 - 4.0 * q, 0.0))
    n0 = int(np.sum(time_s < time_s[0] + start_s))
    y = temp_c
    for tau in (0.5 * tau_s * (1.0 + root), 0.5 * tau_s * (1.0 - root)):
        if tau <= 0:
            continue
        a = 1.0 - np.exp(-np.diff(time_s, prepend=time_s[0]) / tau)
        x, y = y, np.empty_like(temp_c)
        acc = 0.0
        for k, (xk, ak) in enumerate(zip(x, a)):
            acc += (temp_c[k] - acc) / (k + 1) if k < n0 else ak * (xk - acc)
            y[k] = acc
    return y


def held_out(res, laws, lag_s: float, seed: int, lag2_s: float = 0.0, t_step_c: float = 1.0) -> dict:
    """The acceptance's held-out ramp: a fresh log of the same device (two legs −40 → 85 → −40 °C at
    `HELD_OUT_RAMP_C_PER_MIN`, at rest, its own noise seed) recorded while θ followed the table (linear
    interpolation in the table's θ_B column, looked up with the filtered sensor temperature when the table
    has a lag), then `gyroid.lut.apply_table`: the residual differential bias per 1 °C bin against its
    noise floor (the bin's standard error). Per log: the largest |bias|/floor over the tested bins, how
    many exceed 3, the chance p of a largest value at least that big from noise alone over that many
    bins (uniform for a right table), and the extrapolated bins (flagged by `apply_table`); and the same for the
    log recorded again with the same noise while θ follows the true θ_B(T) through the true lag (``truth_…``):
    the metric's own noise (with the true table, 2 of 10 polynomial-case logs had a bin beyond 3.3 floors). θ is set exactly:
    at a soak the bins hold thousands of samples, and a 0.001° angle step alone leaves up to 4e−4 °/s, 4 noise
    floors (the angle resolution is firmware's own budget item: 0.79 °/s per degree of θ error here)."""
    from scipy.special import ndtr

    from data_synth import chamber as ch
    from gyroid.io import Log
    from gyroid.lut import apply_table

    from gyroid.lut import build_table

    from gyroid.reports import CALIBRATION_LIMITED

    tau = float((res.thermal_lag or {}).get("tau_s") or 0.0)
    q_fit = float((res.thermal_lag or {}).get("q") or 0.0)
    q_true = lag_s * lag2_s / (lag_s + lag2_s) ** 2 if lag2_s > 0 else 0.0
    # the table a little wider than the log: at a soak on the table's last row, interpolation clamps the sensor
    # noise's one side only (θ's mean off by θ_B'·E|n|/2, 2–3 noise floors at 85 °C); rows outside the tested
    # range are marked extrapolated and their bins with them
    tab = build_table(res, res.plateaus, -45.0, 90.0, t_step_c)

    lo, hi = float(res.plateaus.temperature_c.min()), float(res.plateaus.temperature_c.max())
    prog = ch.ramp_programme(-40.0, 85.0, rate_c_per_min=HELD_OUT_RAMP_C_PER_MIN, legs=2, soak_ends_s=600.0)

    def bins(theta_b_deg, tau_s, q):
        """apply-lut's bins on the held-out log recorded with θ following `theta_b_deg` on the table's grid,
        looked up with the sensor reading filtered by `tau_s` (the same noise seed for every table)."""
        def theta_of(t, temp):
            return np.interp(firmware_temperature(t, temp, tau_s, q=q), tab["temperature_c"], theta_b_deg)

        cols = ch.chamber_log(laws, prog, None, theta_of=theta_of, fixed_rate_dps=0.0, lag_s=lag_s, lag2_s=lag2_s,
                              seed=seed + 50_000, theta_step_deg=None)
        log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, f"held-out-{seed}")
        table = {**tab, "theta_b_deg": theta_b_deg,
                 "metadata": {"tested_range_c": (lo, hi), "thermal_lag": {**dict(res.thermal_lag or {}), "tau_s": tau_s, "q": q}}}
        return apply_table(log, table, latitude_deg=50.45)["bins"]

    b = bins(tab["theta_b_deg"], tau, q_fit)
    # the same log's noise with the true θ_B(T) and τ_th: what the metric gives for a perfect table
    bt = bins(ch.truth_angles(laws, tab["temperature_c"])["theta_b_deg"], lag_s + lag2_s, q_true)
    zt = np.abs(bt["residual_bias_dps"] / bt["residual_bias_stderr_dps"])[bt["extrapolated"] == 0]
    inside = b["extrapolated"] == 0
    z = np.abs(b["residual_bias_dps"] / b["residual_bias_stderr_dps"])
    zc = np.abs(b["residual_bias_dps"] / np.hypot(b["residual_bias_stderr_dps"], b["table_sigma_dps"]))[inside]
    zi = z[inside]
    m = float(zi.max()) if len(zi) else 0.0
    mc = float(zc.max()) if len(zc) else 0.0
    return {"bins": int(inside.sum()), "max_abs_z": m, "bins_over_3": int(np.sum(zi > 3.0)),
            "p_max": float(1.0 - (1.0 - 2.0 * ndtr(-m)) ** len(zi)) if len(zi) else None,
            "worst_bin_c": float(b["temperature_c"][inside][np.argmax(zi)]) if len(zi) else None,
            "max_abs_z_with_table_sigma": mc, "bins_over_3_with_table_sigma": int(np.sum(zc > 3.0)),
            "p_max_with_table_sigma": float(1.0 - (1.0 - 2.0 * ndtr(-mc)) ** len(zc)) if len(zc) else None,
            "max_abs_bias_dps": float(np.max(np.abs(b["residual_bias_dps"][inside]))) if len(zi) else None,
            "noise_floor_median_dps": float(np.median(b["residual_bias_stderr_dps"][inside])) if len(zi) else None,
            "extrapolated_bins": int((~inside).sum()),
            # per bin, for rules decided after the run: temperature, |bias|/floor, table σ/floor, extrapolated
            "bin_temperature_c": b["temperature_c"].tolist(), "bin_z": z.tolist(),
            "bin_table_over_floor": (b["table_sigma_dps"] / b["residual_bias_stderr_dps"]).tolist(),
            "bin_extrapolated": b["extrapolated"].tolist(),
            "calibration_limited_bins": int(np.sum((b["table_sigma_dps"] > CALIBRATION_LIMITED
                                                    * b["residual_bias_stderr_dps"])[inside])),
            "calibration_limited_over_3": int(np.sum(((b["table_sigma_dps"] > CALIBRATION_LIMITED
                                                      * b["residual_bias_stderr_dps"]) & (z > 3.0))[inside])),
            "extrapolated_max_abs_z": float(z[~inside].max()) if (~inside).any() else None,
            "truth_max_abs_z": float(zt.max()) if len(zt) else None, "truth_bins_over_3": int(np.sum(zt > 3.0)),
            "truth_p_max": float(1.0 - (1.0 - 2.0 * ndtr(-zt.max())) ** len(zt)) if len(zt) else None}


def is_refused(r: dict) -> bool:
    """Whether `gyroid lut` refuses the seed's table: recorded, or (runs before the rule) from its failed checks."""
    from gyroid.lut import REFUSING_CHECKS

    return bool(r["refused"]) or any(c in REFUSING_CHECKS for c in r["failed"])


def summary(rows: list[dict]) -> str:
    lines = ["# Thermal tables on independent chamber logs (issue 12)", "",
             "Generator, plan and fit as in the docstring of `studies/thermal_coverage.py`. A seed is *honest* "
             "when θ_B and θ_MK are within 3 stated σ at every tested degree (the table's `theta_*_sigma_deg`: "
             "for runs with a band factor, the simultaneous band's 1σ, the pointwise 1σ times c/3, "
             "`gyroid.lut.simultaneous_band`; the pointwise figures in brackets); *flagged* when a check failed or "
             "the table was refused (1σ > 0.01°).", "",
             "A table is *refused* (`gyroid.lut.refusal`) when a check of `gyroid.lut.REFUSING_CHECKS` failed or its "
             "1σ exceeds 0.01°; runs recorded before that rule (their `refused` is null) are scored from their recorded "
             "checks by the same rule. The acceptance asks every seed to be honest or refused.", "",
             "Held-out ramp (`held_out`): a fresh log of the same device at "
             f"{HELD_OUT_RAMP_C_PER_MIN:g} °C/min, θ following the table as firmware does (lag filter included), "
             "through `gyroid.lut.apply_table`: the residual differential bias per 1 °C bin over its noise floor "
             "(the bin's standard error). p: the chance that noise alone gives a largest value at least as big over "
             "that many bins (uniform on [0, 1] for a right table; about 30 % of right tables have one bin beyond 3 "
             "floors among ~120). \"With the table's σ\": the same against the floor and the table's own stated 1σ "
             "of the residual bias together (at the end soaks the held-out bins average 10× longer than the "
             "calibration did there, and the table's σ equals the floor). \"The same logs with the true table\": "
             "each held-out log recorded again with the same noise while θ follows the true θ_B(T) through the true "
             "lag: what the metric gives for a perfect table (its bins beyond 3 floors are the noise's).", "",
             "| case | seeds | honest | refused | neither (acceptance unmet) | flagged | silently wrong | worst \\|z\\| "
             "θ_B / θ_MK (unflagged) | max error θ_B [°] | rows within 0.005° (median) | τ_th found (z range) | "
             "held-out ramp: worst max \|bias\|/floor, seeds with a bin > 3 floors, median p | fit s (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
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
        pw = [r for r in unfl if r.get("band_factor")]
        if pw:
            worst += (f" (pointwise {max(r['theta_b_deg']['max_abs_z_pointwise'] for r in pw):.2g} / "
                      f"{max(r['theta_mk_deg']['max_abs_z_pointwise'] for r in pw):.2g}; band factor "
                      f"{min(r['band_factor'] for r in pw):.2f} .. {max(r['band_factor'] for r in pw):.2f})")
        taus = [r["tau_z"] for r in rs if r["tau_z"] is not None]
        lag_txt = (f"{sum(r['lag_kept'] for r in rs)}/{len(rs)}" + (f" ({min(taus):.2g} .. {max(taus):.2g})" if taus else ""))
        lines.append(f"| {case} | {len(rs)} | {sum(honest)} | {sum(refused)} | {unmet} | {sum(flagged)} | {silent} | "
                     f"{worst} | "
                     f"{max(r['theta_b_deg']['max_abs_error_deg'] for r in rs):.2g} | "
                     f"{np.median([r['theta_b_deg']['within_0.005'] for r in rs]):.2f} | {lag_txt} | "
                     f"{held_out_text(rs)} | "
                     f"{np.median([r['fit_s'] for r in rs]):.0f} |")
    bands = [band_z_text(case, [r for r in rows if r["case"] == case]) for case in CASES]
    bands = [b for b in bands if b]
    if bands:
        lines += ["", "## The bands at fixed temperatures", "",
                  "z = (table − truth)/pointwise σ at each tested degree, over the seeds of a case (seeds with a table "
                  "refused left out): an honest band has a z spread of 1 at every temperature, and 0.27 % of "
                  "(degree, seed) pairs beyond 3. The spread's own sampling error is about 1/√(2n) for n seeds.", "",
                  "| case | seeds | quantity | z sd: median over T (min .. max) | z sd at the coldest / hottest degree | "
                  "mean z: range over T | pairs beyond 3 (expected 0.27 %) |",
                  "| --- | --- | --- | --- | --- | --- | --- |", *bands]
    return "\n".join(lines) + "\n"


def band_z_text(case: str, rs: list[dict]) -> str:
    """Table rows of the z spread at fixed temperatures for one case (runs that recorded z at every degree, on
    one grid, their table not refused)."""
    rs = [r for r in rs if "temperature_c" in r and not is_refused(r)]
    if len(rs) < 10:
        return ""
    grid = rs[0]["temperature_c"]
    rs = [r for r in rs if r["temperature_c"] == grid]
    out = []
    for k in ("theta_b_deg", "theta_mk_deg"):
        z = np.array([r[k]["z"] for r in rs])                     # (seeds, degrees)
        sd, mean = z.std(axis=0, ddof=1), z.mean(axis=0)
        out.append(f"| {case} | {len(rs)} | {k} | {np.median(sd):.2f} ({sd.min():.2f} .. {sd.max():.2f}) | "
                   f"{sd[0]:.2f} / {sd[-1]:.2f} at {grid[0]:g} / {grid[-1]:g} °C | {mean.min():.2f} .. {mean.max():.2f} | "
                   f"{100 * np.mean(np.abs(z) > 3):.2f} % |")
    return "\n".join(out)


def held_out_text(rs: list[dict]) -> str:
    h = [r["held_out"] for r in rs if r.get("held_out")]
    if not h:
        return "-"
    txt = (f"{max(x['max_abs_z'] for x in h):.2g}, {sum(x['bins_over_3'] > 0 for x in h)}/{len(h)}, "
           f"{np.median([x['p_max'] for x in h]):.2f}")
    hc = [x for x in h if "max_abs_z_with_table_sigma" in x]
    if hc:
        txt += (f"; with the table's σ: {max(x['max_abs_z_with_table_sigma'] for x in hc):.2g}, "
                f"{sum(x['bins_over_3_with_table_sigma'] > 0 for x in hc)}/{len(hc)}, "
                f"{np.median([x['p_max_with_table_sigma'] for x in hc]):.2f}")
    ht = [x for x in h if x.get("truth_max_abs_z") is not None]
    if ht:
        txt += (f"; the same logs with the true table: {max(x['truth_max_abs_z'] for x in ht):.2g}, "
                f"{sum(x['truth_bins_over_3'] > 0 for x in ht)}/{len(ht)}, {np.median([x['truth_p_max'] for x in ht]):.2f}")
    hb = [x for x in h if "bin_z" in x]
    if hb:          # the acceptance's count: a bin beyond 3 floors that apply-lut flagged neither way
        from gyroid.reports import CALIBRATION_LIMITED

        def unflagged(x):
            z, r, e = (np.asarray(x[k], float) for k in ("bin_z", "bin_table_over_floor", "bin_extrapolated"))
            return int(np.sum((z > 3.0) & (e == 0) & ~(r > CALIBRATION_LIMITED)))

        txt += (f"; calibration-limited (flagged) bins in {sum(x['calibration_limited_bins'] > 0 for x in hb)}/{len(hb)}, "
                f"seeds with an unflagged bin > 3 floors: {sum(unflagged(x) > 0 for x in hb)}/{len(hb)}")
    return txt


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

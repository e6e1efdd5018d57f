"""Study: Y-channel zero-bias angle search (seed Fig. 7) — the paper's procedure against faster root finders.

Run:  .venv/bin/python studies/zero_search.py --out studies/out/zero_search [--quick] [--replicates N]

The virtual gyro is the paper preset itself (true products from the generator's temperature laws at
−40, 25 and 70 °C; per-sample noise σ_x, σ_y, ρ of seed Fig. 5 at 500 Hz; 0.08 s settling; Earth
rate at 50.45°). The procedures know only a *fitted* model:
- a turntable fit at 25 °C (the paper's Fig. 3–4 test, `gyroid fit`), which gives MK_y(θ) for
  reading V_y, the paper's A_an, and the model θ₀ and slope for ``newton``;
- ``newton (thermal)``: the same procedure with a thermal-chamber calibration (polynomial temperature
  model, BIC degree), so that θ₀(T) is known at the test temperature.
Each measurement waits 1 s and averages 10 s; a procedure stops when the measured |V_y| < 0.002 °/s.
Reported per procedure and temperature over replicates (seeds): measurements and test time (median,
max), the true |V_y| reached (median, max) and the share below the paper's 0.005 °/s level.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

TEMPERATURES = (-40.0, 25.0, 70.0)


def fitted_models(dev, quick: bool, seed: int):
    from data_synth import turntable_log
    from data_synth.thermal import plateau_plan, thermal_log
    from gyroid.fitting import fit_temperature
    from gyroid.reports import fit_document
    from gyroid.fitted import from_fit_document
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    lat = dev.site["latitude_deg"]
    pl = plateaus(Log.from_columns(turntable_log(dev, seed=seed, sample_rate_hz=100.0 if quick else 500.0), "tt"))
    res, _ = fit_temperature(pl, "fixed", 0, latitude_deg=lat)
    room = from_fit_document(fit_document(res), "turntable fit at 25 degC")
    pl = plateaus(Log.from_columns(thermal_log(dev, plateau_plan(dwell_s=10.0 if quick else 30.0), seed=seed + 1), "th"))
    res, _ = fit_temperature(pl, "bic", None, latitude_deg=lat)
    thermal = from_fit_document(fit_document(res), "thermal-chamber fit")
    return room, thermal


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/zero_search")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--replicates", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=80000)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    from data_synth import load_device
    from data_synth.thermal import params_at
    from data_synth.turntable import EARTH_RATE_DPS, noise_output_units
    from gyroid import zerosearch as Z
    from gyroid.fitted import constant_device
    from gyroid.io import figure_png, to_json, write_atomic
    from gyroid.plots import zero_search_figure

    dev = load_device("paper")
    reps = 5 if a.quick else a.replicates
    room, thermal = fitted_models(dev, a.quick, a.first_seed - 2)
    sx, sy = noise_output_units(dev)
    rho = dev.noise["rho"]
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    we = EARTH_RATE_DPS * math.sin(math.radians(dev.site["latitude_deg"]))
    q_room = room.products(25.0)
    rows, examples = [], {}
    for T in TEMPERATURES:
        q_true = constant_device({k: float(v) for k, v in params_at(dev, T).items()}).products(T)
        q_th = thermal.products(T)
        for name, proc, model in [("paper", "paper", q_room), ("secant", "secant", q_room), ("brent", "brent", q_room),
                                  ("newton (25 °C fit)", "newton", q_room), ("newton (thermal)", "newton", q_th)]:
            res = []
            for i in range(reps):
                gyro = Z.VirtualGyro(q_true, 500.0, cov, we, float(dev.noise["settle_tau_s"]), seed=a.first_seed + i)
                res.append(Z.search(proc, gyro, model, we))
            if T == 70.0:
                examples[name] = res[0]
            n = np.array([r.n_measurements for r in res])
            v = np.abs([r.final_v_true_dps for r in res])
            rows.append({"procedure": name, "temperature_c": T, "theta0_true_deg": Z.model_zero_deg(q_true),
                         "n_median": float(np.median(n)), "n_max": int(n.max()),
                         "time_median_s": float(np.median([r.test_time_s for r in res])),
                         "v_median_dps": float(np.median(v)), "v_max_dps": float(v.max()),
                         "below_0.005": float(np.mean(v < 0.005)), "converged": float(np.mean([r.converged for r in res]))})
            r = rows[-1]
            print(f"{T:6.1f} degC {name:20s} n {r['n_median']:.0f} (max {r['n_max']}), |V| {r['v_median_dps']:.2e} "
                  f"(max {r['v_max_dps']:.2e}), <0.005: {r['below_0.005']:.0%}", flush=True)
    write_atomic(out / "zero_search.png", figure_png(zero_search_figure(examples, 0.002)))
    write_atomic(out / "results.json", to_json({"replicates": reps, "first_seed": a.first_seed, "rows": rows,
                                                "models": {"room": room.source, "thermal": thermal.temperature_model.describe()}}))
    lines = ["# Zero-bias angle search of the Y channel (paper preset, virtual gyro)", "",
             f"Command: `python studies/zero_search.py --out {a.out}{' --quick' if a.quick else f' --replicates {reps}'} "
             f"--first-seed {a.first_seed}`", "",
             f"{reps} searches per row (seeds {a.first_seed}…). Each measurement: 1 s settling + 10 s average; stop at "
             "measured |V_y| < 0.002 °/s. The procedures read V_y with the 25 °C turntable fit's MK_y; `newton (thermal)` "
             f"takes θ₀ and the slope from a thermal calibration ({thermal.temperature_model.describe()}).", "",
             "| T [°C] | true θ₀ [°] | procedure | measurements (median / max) | test time [s] | true |V_y| median [°/s] |"
             " max [°/s] | below 0.005 °/s |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['temperature_c']:g} | {r['theta0_true_deg']:.3f} | {r['procedure']} | {r['n_median']:.0f} / "
                     f"{r['n_max']} | {r['time_median_s']:.0f} | {r['v_median_dps']:.2e} | {r['v_max_dps']:.2e} | "
                     f"{r['below_0.005']:.0%} |")
    write_atomic(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Study: does the designed test plan deliver the θ_B variance the Fisher information predicts?

Run:  .venv/bin/python studies/design_check.py --out studies/out/design_check [--quick] [--replicates N]

1. `gyroid.design` chooses the dwell per (θ, rate) for the θ_B target (paper preset, 3600 s budget,
   1 s settling per plateau, candidates θ = 0…90° in 4.5° steps at +60, −60 and 0 °/s; 50 Hz sampling
   so that each replicate is quick to simulate).
2. The designed plan, the paper's uniform 4.5° plan (0…180°, ±60 °/s) and the two-angle 0°/45° plan,
   all of 3600 s, are each simulated N times by the independent generator (`data_synth`: settling,
   correlated white noise, Earth rate) and fitted by `gyroid.fitting` (white-noise errors, 1 s settling
   dropped).
3. The empirical variance of the fitted θ_B over the replicates is compared with the prediction
   (target: within 15 %; the sampling s.e. of a variance from N replicates is √(2/(N−1))), and the
   designed plan's advantage at equal time is reported, predicted and observed.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/design_check")
    ap.add_argument("--quick", action="store_true", help="30 replicates, 600 s budget (smoke test)")
    ap.add_argument("--replicates", type=int, default=400)
    ap.add_argument("--first-seed", type=int, default=90000)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    from data_synth import load_device, turntable_log
    from data_synth.turntable import EARTH_RATE_DPS, noise_output_units
    from gyroid import design as D
    from gyroid.noisemodel import ChannelNoise
    from gyroid.fitting import fit_turntable
    from gyroid.fitted import constant_device
    from gyroid.io import Log, figure_png, to_json, write_atomic
    from gyroid.reduction import plateaus

    dev = load_device("paper")
    fs, budget, settle = 50.0, 600.0 if a.quick else 3600.0, 1.0
    reps = 30 if a.quick else a.replicates
    lat = dev.site["latitude_deg"]
    we = EARTH_RATE_DPS * math.sin(math.radians(lat))
    sx, sy = noise_output_units(dev)
    noise = ChannelNoise(sx, sy, dev.noise["rho"], fs)
    p = D.independent_products(constant_device(dev.params).products(25.0))
    TH, W = (v.ravel() for v in np.meshgrid(np.arange(0, 90.01, 4.5), [60.0, -60.0, 0.0], indexing="ij"))
    M = D.plateau_information(p, TH, W, noise, we)
    c = D.angle_gradients(p)[1][:1]
    r = D.optimise(M, "theta_b", budget, settle, c=c, p=p)
    used = np.flatnonzero(r["tau_s"] > 0)
    plans = {"designed": [(float(TH[i]), float(W[i]), float(r["tau_s"][i] + settle)) for i in used],
             "uniform 4.5°": D.uniform_plan(budget), "two-angle 0°/45°": D.two_angle_plan(budget)}
    Mof = lambda t, w: D.plateau_information(p, t, w, noise, we)  # noqa: E731
    rows = {}
    for name, plan in plans.items():
        pred = D.criterion(D.plan_information(Mof, plan, settle), "theta_b", c, p)
        est = []
        for i in range(reps):
            cols = turntable_log(dev, seed=a.first_seed + i, plan=plan, sample_rate_hz=fs)
            res = fit_turntable(plateaus(Log.from_columns(cols, name), settle_s=settle), latitude_deg=lat,
                                excess_noise=False)
            est.append(res.derived["theta_b_deg"])
        est = np.array(est)
        var = float(np.var(est, ddof=1))
        rows[name] = {"plateaus": len(plan), "total_s": float(sum(x[2] for x in plan)), "predicted_var": pred,
                      "empirical_var": var, "ratio": var / pred, "mean_theta_b": float(est.mean()),
                      "estimates": est}
        print(f"{name:18s} predicted sd {math.sqrt(pred):.4g} deg, empirical {math.sqrt(var):.4g} deg, "
              f"variance ratio {var / pred:.3f}", flush=True)
    se = math.sqrt(2.0 / (reps - 1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, rr in rows.items():
        ax.hist((rr["estimates"] - 28.075) * 1e6, bins=30, histtype="step", label=f"{name}: sd {math.sqrt(rr['empirical_var']) * 1e6:.2f} µ°")
    ax.set_xlabel("θ_B estimate − 28.075° [µ°]")
    ax.set_ylabel("replicates")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_atomic(out / "design_check.png", figure_png(fig))
    d, u, t = rows["designed"], rows["uniform 4.5°"], rows["two-angle 0°/45°"]
    doc = {"budget_s": budget, "sample_rate_hz": fs, "replicates": reps, "first_seed": a.first_seed,
           "designed_plan": plans["designed"], "variance_se": se,
           "rows": {k: {kk: vv for kk, vv in v.items() if kk != "estimates"} for k, v in rows.items()},
           "advantage": {"uniform_predicted": u["predicted_var"] / d["predicted_var"],
                         "uniform_observed": u["empirical_var"] / d["empirical_var"],
                         "two_angle_predicted": t["predicted_var"] / d["predicted_var"],
                         "two_angle_observed": t["empirical_var"] / d["empirical_var"]}}
    write_atomic(out / "results.json", to_json(doc))
    lines = ["# Designed test plan for θ_B: prediction against simulation (paper preset)", "",
             f"Command: `python studies/design_check.py --out {a.out}{' --quick' if a.quick else f' --replicates {reps}'} "
             f"--first-seed {a.first_seed}`", "",
             f"Budget {budget:g} s per plan, settling {settle:g} s per plateau, {fs:g} Hz, {reps} replicates per plan "
             f"(seeds {a.first_seed}…); sampling s.e. of each empirical variance ≈ {100 * se:.1f} %.", "",
             "Designed plan (θ°, rate °/s, dwell s): " + "; ".join(f"{x[0]:g}, {x[1]:+g}, {x[2]:.1f}" for x in plans["designed"]),
             "", "| plan | plateaus | predicted sd(θ_B) [°] | empirical sd [°] | empirical / predicted variance |",
             "|---|---|---|---|---|"]
    for name, rr in rows.items():
        lines.append(f"| {name} | {rr['plateaus']} | {math.sqrt(rr['predicted_var']):.4g} | {math.sqrt(rr['empirical_var']):.4g} | "
                     f"{rr['ratio']:.3f} |")
    adv = doc["advantage"]
    lines += ["", f"Variance of θ_B, uniform 4.5° plan / designed plan at equal time: predicted {adv['uniform_predicted']:.2f}×, "
              f"observed {adv['uniform_observed']:.2f}×; two-angle / designed: predicted {adv['two_angle_predicted']:.2f}×, "
              f"observed {adv['two_angle_observed']:.2f}×.", "",
              "The prediction is the Fisher information of the white-noise model; with drift the REML noise model of "
              "`gyroid fit` adds to it, and a design for a drifting gyro should budget for that."]
    write_atomic(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

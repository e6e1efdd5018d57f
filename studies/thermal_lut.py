"""Study: residual differential bias over −40…+85 °C with the wave angle fixed, following the LUT, or the two-angle method.

Run:  .venv/bin/python studies/thermal_lut.py --out studies/out/thermal_lut [--quick]

1. A thermal-chamber log of the paper preset (plateaus every 10 °C from −40 to +70 °C; θ = 0, 11.25,
   22.5, 33.75, 45° at ±60 °/s and at rest; 30 s plateaus at 10 Hz; --quick: 10 s) is fitted with
   the BIC-chosen temperature model (k fixed to 0.6) and tabulated from −40 to +85 °C.
2. The paper's two-angle procedure (eq. 20) is computed from the same log.
3. The *true* device (the generator's temperature laws, noise-free) is evaluated with the wave angle
   (a) fixed at the 20 °C θ_B, (b) following the LUT (linear interpolation, as firmware does),
   (c) following the two-angle θ_B(T); and at θ = 0 (the force-rebalance position), for the reduction.
   The differential bias is (B_y − B_x)/(MK_x + MK_y) in °/s; the Earth rate does not enter.

The chamber cases of issue 12 (resonator lag, Arrhenius damping, tanh knees, heating and cooling ramps, soaks):
``.venv/bin/python studies/thermal_lut.py --coverage [--seeds 10] [--case NAME ...]`` runs them
(`studies/thermal_coverage.py`); their table and figure are in studies/results/thermal_coverage/ (summary.md,
coverage.png).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def differential_bias_dps(device, T, theta_deg):
    from data_synth.thermal import params_at
    from data_synth.turntable import steady_outputs

    p = params_at(device, T)
    zx, zy = steady_outputs(p, theta_deg, 0.0)
    zx1, zy1 = steady_outputs(p, theta_deg, 1.0)
    return (zy - zx) / ((zy1 - zx1) - (zy - zx))


def main():
    import sys

    if "--coverage" in sys.argv[1:]:             # issue 12's chamber cases
        sys.path.insert(0, str(Path(__file__).parent))
        from thermal_coverage import main as coverage

        return coverage([v for v in sys.argv[1:] if v != "--coverage"])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/thermal_lut")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from data_synth import load_device
    from data_synth.thermal import params_at, plateau_plan, thermal_log
    from data_synth.turntable import steady_outputs
    from gyroid.fitting import fit_temperature
    from gyroid.io import Log
    from gyroid.lut import build_table, two_angle
    from gyroid.reduction import plateaus

    dev = load_device("paper")
    cols = thermal_log(dev, plateau_plan(dwell_s=10.0 if a.quick else 30.0), seed=a.seed)
    pl = plateaus(Log.from_columns(cols, "thermal"))
    res, scores = fit_temperature(pl, "bic", None, fixed={"k": 0.6}, latitude_deg=dev.site["latitude_deg"])
    table = build_table(res, pl, -40.0, 85.0, 1.0)
    T = np.linspace(-40.0, 85.0, 1251)
    two = two_angle(pl, res.earth_rate_dps, 2 * res.temperature_model.degree, T)["theta_b_deg"]
    lut_theta = np.interp(T, table["temperature_c"], table["theta_b_deg"])
    theta_20 = float(np.interp(20.0, table["temperature_c"], table["theta_b_deg"]))
    cases = {"θ fixed at θ_B(20 °C)": np.full_like(T, theta_20), "θ following the LUT": lut_theta,
             "θ following the two-angle method": two, "θ = 0 (force-rebalance position)": np.zeros_like(T)}
    bias = {k: differential_bias_dps(dev, T, th) for k, th in cases.items()}
    p = params_at(dev, T)
    _, by0 = steady_outputs(p, 0.0, 0.0)
    _, by1 = steady_outputs(p, 0.0, 1.0)
    v_y0 = by0 / (by1 - by0)  # the paper's V_y(0): Y channel alone at θ = 0
    tested = (T >= -40) & (T <= 70)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, v in bias.items():
        ax.semilogy(T, np.abs(v), label=k)
    ax.semilogy(T, np.abs(v_y0), ":", label="V_y(0), Y channel alone (paper's 11.33 °/s at 25 °C)")
    ax.axvspan(70, 85, color="0.9", label="extrapolated (not tested)")
    ax.set_xlabel("temperature [°C]")
    ax.set_ylabel("|differential bias| [°/s]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "residual_bias.png", dpi=110)

    def row(k, v):
        return (f"| {k} | {np.abs(v[tested]).max():.3g} | {np.abs(v).max():.3g} | "
                f"{np.median(np.abs(v_y0) / np.maximum(np.abs(v), 1e-300)):.3g} | "
                f"{np.min(np.abs(v_y0) / np.maximum(np.abs(v), 1e-300)):.3g} |")

    lines = ["# Residual differential bias over temperature: fixed angle, LUT, two-angle method", "",
             f"Paper preset with the [thermal] laws of `data_synth/presets/paper.toml`; thermal log "
             f"{'(quick: 10 s plateaus)' if a.quick else '(30 s plateaus)'} at −40…+70 °C; temperature model "
             f"{res.temperature_model.describe()} (BIC scores: "
             + ", ".join(f"{d}: {s:.0f}" for d, s in scores.items()) + "). True device evaluated noise-free.", "",
             "| wave angle | max abs bias −40…70 °C [°/s] | max abs bias −40…85 °C [°/s] | median reduction vs V_y(0) "
             "| min reduction vs V_y(0) |", "| --- | --- | --- | --- | --- |"]
    lines += [row(k, v) for k, v in bias.items()]
    lines += ["", f"V_y(0) at 25 °C = {np.interp(25.0, T, v_y0):.3f} °/s (paper: 11.33 after subtracting the Earth rate). "
              "The reductions are noise-free model statements: on a real log the residual is bounded below by "
              "the noise averaged over the evaluation time (see `gyroid apply-lut` and tests/test_lut.py).",
              "", "Figure: residual_bias.png."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Study: real-time bias correction of the differential channel from the sum channel (seed eq. 16).

Run:  .venv/bin/python studies/kalman_bias.py --out studies/out/kalman_bias [--quick] [--replicates N]

The paper proposes, untested, to estimate the bias components from X + Y with a Kalman filter and to
correct Y − X with them. Here:

1. The paper preset is calibrated in a thermal chamber (plateau log, 10 Hz, polynomial temperature
   model of BIC-chosen degree), giving the fitted model the filter uses.
2. Records at θ_MK, table at rest, 10 Hz, are simulated (`data_synth.thermal.drifting_log`) with the
   device's true temperature laws and drift on top, in four scenarios:
   - ``common``: all damping terms drift together, ε random walk of 2e-5 /√s, T constant 25 °C;
   - ``common+ramp``: the same while T ramps 10 → 40 °C (the calibrated model carries T);
   - ``independent``: the products D_x d_xx, D_y d_yy, D_x d_xy drift independently, 5e-5 output/√s;
   - ``mixed``: both (common 2e-5 /√s, independent 2e-5 output/√s).
3. The filter (online) and the RTS smoother (offline) run with the true drift densities, 1 s blocks.
   For ``common`` it also runs with the tuning read off a `gyroid noise` Allan analysis of an
   independent static record of the same device (ARW and RRW of X + Y), to show that the Allan route
   works without knowing the truth.
4. Residual bias = the error of the differential-channel rate with the white noise removed (the
   generator's noise-free outputs give it exactly), RMS over the record. Reduction factor =
   RMS uncorrected / RMS corrected, per replicate (median and 16–84 % range) and pooled over replicates
   (√(Σ MSE_uncorrected / Σ MSE_corrected)). The z-score of the residual against the correction's own
   σ (RMS after a 10 % warm-up) checks that the filter's uncertainty is honest.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

SCENARIOS = {
    "common": dict(q_common=2e-5, q_independent=0.0, ramp=False),
    "common+ramp": dict(q_common=2e-5, q_independent=0.0, ramp=True),
    "independent": dict(q_common=0.0, q_independent=5e-5, ramp=False),
    "mixed": dict(q_common=2e-5, q_independent=2e-5, ramp=False),
}


def calibrated_device(dev, quick: bool, seed: int):
    from data_synth.thermal import plateau_plan, thermal_log
    from gyroid.fitting import fit_temperature
    from gyroid.reports import fit_document
    from gyroid.fitted import from_fit_document
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    cols = thermal_log(dev, plateau_plan(dwell_s=10.0 if quick else 30.0), seed=seed)
    pl = plateaus(Log.from_columns(cols, "thermal"))
    res, _ = fit_temperature(pl, "bic", None, latitude_deg=dev.site["latitude_deg"])
    return from_fit_document(fit_document(res), "thermal-chamber fit"), res


def run_one(dev, fitted, scen: dict, duration_s: float, seed: int, tuning=None, block_s: float = 1.0) -> dict:
    from data_synth.thermal import drifting_log
    from data_synth.turntable import EARTH_RATE_DPS, noise_output_units, theta_mk_deg
    from gyroid import kalman as K
    from gyroid.model import scale_factors

    th = round(theta_mk_deg(dev.params), 3)
    temp = (lambda t: 10.0 + 30.0 * t / duration_s) if scen["ramp"] else None
    c = drifting_log(dev, th, duration_s, 10.0, temperature_of=temp, q_common=scen["q_common"],
                     q_independent=scen["q_independent"], seed=seed)
    if tuning is None:
        sx, sy = noise_output_units(dev)
        rho = dev.noise["rho"]
        tuning = K.Tuning(sx * sx + sy * sy + 2 * rho * sx * sy, scen["q_common"], scen["q_independent"])
    r = K.estimate(fitted, c["time_s"], c["theta_deg"], c["temperature_c"], c["z_x"], c["z_y"], tuning, block_s)
    blk, _ = K.block_means(c["time_s"], {"nx": c["z_x"] - c["clean_z_x"], "ny": c["z_y"] - c["clean_z_y"]}, block_s)
    mk_x, mk_y = (np.asarray(v) for v in scale_factors(fitted.products(r["temperature_c"]), r["theta_deg"]))
    white = (blk["ny"] - blk["nx"]) / (mk_x + mk_y)
    truth = EARTH_RATE_DPS * math.sin(math.radians(dev.site["latitude_deg"]))
    bias_u = r["rate_uncorrected_dps"] - truth - white
    out = {"tuning": tuning._asdict(), "rho_sum_diff": r["rho_sum_diff"]}
    rms_u = float(np.sqrt(np.mean(bias_u**2)))
    out["rms_uncorrected_dps"] = rms_u
    for k in ("filter", "smoother"):
        resid = bias_u - r[f"correction_{k}_dps"]
        sd = r[f"correction_{k}_sd_dps"][len(resid) // 10:]                  # after a 10 % warm-up
        out[f"rms_{k}_dps"] = float(np.sqrt(np.mean(resid**2)))
        out[f"reduction_{k}"] = rms_u / out[f"rms_{k}_dps"]
        out[f"z_rms_{k}"] = float(np.sqrt(np.mean((resid[len(resid) // 10:] / sd) ** 2))) if np.all(sd > 0) else math.nan
    out["series"] = {"time_s": r["time_s"], "bias_uncorrected": bias_u,
                     "bias_filter": bias_u - r["correction_filter_dps"], "bias_smoother": bias_u - r["correction_smoother_dps"]}
    return out


def summarize(runs: list[dict]) -> dict:
    """Medians over replicates, the pooled reduction √(ΣMSE_u/ΣMSE_c) and the 16–84 % range of the filter's."""
    row = {k: float(np.median([r[k] for r in runs])) for k in runs[0] if k not in ("series", "tuning")}
    for k in ("filter", "smoother"):
        row[f"pooled_reduction_{k}"] = float(np.sqrt(sum(r["rms_uncorrected_dps"] ** 2 for r in runs)
                                                     / sum(r[f"rms_{k}_dps"] ** 2 for r in runs)))
    row["reduction_filter_p16"], row["reduction_filter_p84"] = (
        float(v) for v in np.percentile([r["reduction_filter"] for r in runs], [16, 84]))
    row["n"] = len(runs)
    return row


def allan_tuning(dev, fitted, scen, duration_s, seed):
    """Tuning from a `gyroid noise` analysis of an independent static record with the same drift."""
    from data_synth.thermal import drifting_log
    from data_synth.turntable import theta_mk_deg
    from gyroid import kalman as K
    from gyroid import noise as N
    from gyroid.model import scale_factors

    th = round(theta_mk_deg(dev.params), 3)
    c = drifting_log(dev, th, duration_s, 10.0, q_common=scen["q_common"], q_independent=scen["q_independent"],
                     seed=seed)
    q = fitted.products(25.0)
    mk_x, mk_y = (float(v) for v in scale_factors(q, th))
    ch = N.rate_channels(c["z_x"], c["z_y"], mk_x, mk_y)
    a = N.analyse(ch, 10.0)
    doc = {"record": {"sample_rate_hz": 10.0},
           "channels": {k: {"sigma_dps": a["statistics"]["sigma_dps"][k], **v["coefficients"]}
                        for k, v in a["channels"].items()}}
    h_s, _ = K.sensitivities(q, th)
    b0 = np.array([q.D_x_d_xx, q.D_y_d_yy, q.D_x_d_xy])
    r, q_c, q_i = K.tuning_from_noise(doc, mk_x + mk_y, 1.0, b0, h_s)
    return K.Tuning(r, q_c, q_i), doc["channels"]["X+Y"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/kalman_bias")
    ap.add_argument("--quick", action="store_true", help="short records, 2 replicates (smoke test)")
    ap.add_argument("--replicates", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=70000)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    from data_synth import load_device
    from gyroid.io import figure_png, to_json, write_atomic

    dev = load_device("paper")
    duration = 600.0 if a.quick else 7200.0
    reps = 2 if a.quick else a.replicates
    fitted, fit = calibrated_device(dev, a.quick, a.first_seed - 1)
    print(f"calibration: {fit.temperature_model.describe()}", flush=True)
    rows, example = {}, {}
    for name, scen in SCENARIOS.items():
        runs = [run_one(dev, fitted, scen, duration, a.first_seed + i) for i in range(reps)]
        example[name] = runs[0]["series"]
        rows[name] = summarize(runs)
        print(f"{name:12s} median reduction filter {rows[name]['reduction_filter']:.2f}x, smoother "
              f"{rows[name]['reduction_smoother']:.2f}x, rho_sd {rows[name]['rho_sum_diff']:+.3f}", flush=True)
    tun, xy = allan_tuning(dev, fitted, SCENARIOS["common"], duration, a.first_seed + 999)
    runs = [run_one(dev, fitted, SCENARIOS["common"], duration, a.first_seed + i, tuning=tun) for i in range(reps)]
    rows["common (Allan tuning)"] = summarize(runs)
    truth_q = SCENARIOS["common"]["q_common"]
    rrw = xy["rrw_dps_per_sqrt_s"]
    allan_note = (f"Allan tuning from a static record of {duration:g} s: X+Y ARW {xy['arw_dps_per_sqrt_hz']:.4g} "
                  f"deg/s/rtHz, RRW {'(no +1/2 region) ' if rrw is None else format(rrw, '.4g')} "
                  f"(power-law fit {xy['power_law_fit']['rrw_dps_per_sqrt_s']:.4g}) deg/s/rts "
                  f"-> q_common {tun.q_common:.3g} /rts (truth {truth_q:g})")
    print(allan_note, flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(example), 1, figsize=(8, 2.3 * len(example)), sharex=True)
    for ax, (name, s) in zip(axes, example.items()):
        for key, col in (("bias_uncorrected", "0.5"), ("bias_filter", "tab:blue"), ("bias_smoother", "tab:green")):
            ax.plot(s["time_s"], s[key], lw=0.8, color=col, label=key.replace("bias_", ""))
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("bias [°/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    write_atomic(out / "kalman_bias.png", figure_png(fig))
    doc = {"scenarios": {k: {kk: vv for kk, vv in v.items() if kk != "ramp"} for k, v in SCENARIOS.items()},
           "duration_s": duration, "replicates": reps, "first_seed": a.first_seed,
           "calibration": fit.temperature_model.describe(), "results_median": rows, "allan_tuning": allan_note}
    write_atomic(out / "results.json", to_json(doc))
    lines = ["# Kalman-filter bias correction from the sum channel (paper preset, θ_MK, 10 Hz, 1 s blocks)", "",
             f"Command: `python studies/kalman_bias.py --out {a.out}{' --quick' if a.quick else ''}"
             f"{'' if a.quick else f' --replicates {reps}'} --first-seed {a.first_seed}`", "",
             f"{reps} replicates of {duration:g} s per scenario (seeds {a.first_seed}…); medians. Residual bias = "
             "differential-channel rate error without its white noise. Calibration: " + fit.temperature_model.describe()
             + ".", "",
             "| scenario | ρ_sd | RMS uncorrected [°/s] | RMS filter [°/s] | RMS smoother [°/s] | reduction filter "
             "(16–84 %) | pooled filter | reduction smoother | pooled smoother | z RMS filter |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['rho_sum_diff']:+.3f} | {r['rms_uncorrected_dps']:.3g} | {r['rms_filter_dps']:.3g} | "
                     f"{r['rms_smoother_dps']:.3g} | {r['reduction_filter']:.2f}× ({r['reduction_filter_p16']:.2f}–"
                     f"{r['reduction_filter_p84']:.2f}) | {r['pooled_reduction_filter']:.2f}× | "
                     f"{r['reduction_smoother']:.2f}× | {r['pooled_reduction_smoother']:.2f}× | {r['z_rms_filter']:.2f} |")
    lines += ["", allan_note, "",
              "ρ_sd is the correlation the drift model implies between sum and differential bias drift; ρ_sd² bounds the "
              "removable share of the differential drift variance (gyroid/kalman.py). The sum channel measures one "
              "combination of d_xx, d_yy, d_xy: it corrects the differential channel fully when the damping drifts in "
              "common, and not at all when the terms drift independently."]
    write_atomic(out / "summary.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Figures (matplotlib, Agg backend): a turntable fit (seed Figs. 3–4, residuals), posteriors, lookup
tables, and the noise analysis (seed Figs. 5–6, Allan deviation, PSD).

Per-angle estimates: at each wave angle with two or more table rates, z = a + bΩ is fitted by
least squares to the plateau means, giving MK_x = −b_x, MK_y = b_y and B = a (Ω is the total
rate, Earth rate included), with their standard errors from the fit's plateau covariance.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .model import biases, scale_factors

if TYPE_CHECKING:
    from .fit import FitResult
    from .plateaus import Plateaus


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def per_angle_estimates(pl: Plateaus, res: FitResult) -> dict:
    """MK and B estimates per wave angle from the plateau means (see module docstring)."""
    rate = pl.table_rate_dps + res.earth_rate_dps
    sig = res.plateau_stderr
    out = {k: [] for k in ("theta_deg", "mk_x", "mk_y", "b_x", "b_y", "mk_x_err", "mk_y_err", "b_x_err", "b_y_err")}
    for th in np.unique(pl.theta_deg):
        sel = pl.theta_deg == th
        if len(np.unique(rate[sel])) < 2:
            continue
        A = np.stack([np.ones(sel.sum()), rate[sel]], axis=1)
        out["theta_deg"].append(th)
        for c, ch in ((0, "x"), (1, "y")):
            w = 1.0 / sig[sel, c]
            coef, *_ = np.linalg.lstsq(A * w[:, None], pl.mean[sel, c] * w, rcond=None)
            cov = np.linalg.inv((A * w[:, None]).T @ (A * w[:, None]))
            sign = -1.0 if ch == "x" else 1.0
            out[f"mk_{ch}"].append(sign * coef[1])
            out[f"b_{ch}"].append(coef[0])
            out[f"mk_{ch}_err"].append(np.sqrt(cov[1, 1]))
            out[f"b_{ch}_err"].append(np.sqrt(cov[0, 0]))
    return {k: np.array(v) for k, v in out.items()}


def _angle_figure(est, res, key, label, curve_fn, mark):
    plt = _plt()
    th = np.linspace(0.0, 180.0, 721)
    cx, cy = curve_fn(res.products, th)
    fig, (ax, axr) = plt.subplots(2, 1, figsize=(7.5, 6.0), sharex=True, height_ratios=[3, 1])
    for ch, c, col in (("x", cx, "C0"), ("y", cy, "C1")):
        ax.plot(th, c, color=col, lw=1.2, label=f"{label}_{ch} fit")
        ax.errorbar(est["theta_deg"], est[f"{key}_{ch}"], yerr=est[f"{key}_{ch}_err"], fmt="o", ms=3,
                    color=col, label=f"{label}_{ch} per-angle estimate")
        fx, fy = curve_fn(res.products, est["theta_deg"])
        axr.errorbar(est["theta_deg"], est[f"{key}_{ch}"] - (fx if ch == "x" else fy),
                     yerr=est[f"{key}_{ch}_err"], fmt="o", ms=3, color=col)
    for name, val in mark.items():
        ax.axvline(val % 90.0, color="0.4", ls="--", lw=0.8)
        ax.annotate(name, (val % 90.0, ax.get_ylim()[1]), xytext=(3, -12), textcoords="offset points", fontsize=8)
    ax.axhline(0, color="0.7", lw=0.6)
    axr.axhline(0, color="0.7", lw=0.6)
    ax.set_ylabel(f"{label} [{'output/(°/s)' if key == 'mk' else 'output'}]")
    axr.set_ylabel("estimate − fit")
    axr.set_xlabel("wave angle θ [° from X_in]")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    return fig


def scale_factor_figure(est, res):
    """Seed Fig. 3: MK_x and MK_y against θ, per-angle estimates and fitted curves."""
    return _angle_figure(est, res, "mk", "MK", scale_factors,
                         {f"θ_MK = {res.derived['theta_mk_deg']:.3f}°": res.derived["theta_mk_deg"]})


def bias_figure(est, res):
    """Seed Fig. 4: B_x and B_y against θ, per-angle estimates and fitted curves."""
    return _angle_figure(est, res, "b", "B", biases,
                         {f"θ_B = {res.derived['theta_b_deg']:.3f}°": res.derived["theta_b_deg"],
                          f"θ₀ = {res.derived['theta0_y_deg']:.3f}°": res.derived["theta0_y_deg"]})


def residual_figure(pl: Plateaus, res: FitResult):
    """Plateau-mean residuals against θ, per channel and table-rate sign, in output units."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.0), sharex=True)
    sig = res.plateau_stderr
    for c, ax in enumerate(axes):
        for sgn, mk, lab in ((1, "o", "Ω > 0"), (-1, "s", "Ω < 0"), (0, "^", "Ω = 0")):
            sel = np.sign(pl.table_rate_dps) == sgn
            if sel.any():
                ax.errorbar(pl.theta_deg[sel], res.residuals[sel, c], yerr=sig[sel, c], fmt=mk, ms=3, label=lab)
        ax.axhline(0, color="0.6", lw=0.6)
        ax.set_ylabel(f"z_{'xy'[c]} residual [output]")
        ax.legend(fontsize=8)
    axes[0].set_title(f"plateau-mean residuals (χ²/dof = {res.chi2 / max(res.dof, 1):.2f}; "
                      f"rms_x = {res.rms[0]:.3g}, rms_y = {res.rms[1]:.3g} per sample)", fontsize=9)
    axes[1].set_xlabel("wave angle θ [° from X_in]")
    fig.tight_layout()
    return fig


def corner_figure(samples: dict, keys, labels=None, truths=None):
    """Corner plot (the `corner` package) of the named posterior samples."""
    _plt()
    import corner

    data = np.column_stack([samples[k] for k in keys])
    return corner.corner(data, labels=list(labels or keys), truths=truths, quantiles=[0.16, 0.5, 0.84],
                         show_titles=True, title_fmt=".4g", title_kwargs={"fontsize": 8},
                         label_kwargs={"fontsize": 8})


def trace_figure(post):
    """Trace of every sampled parameter, all walkers, with the discarded burn-in shaded."""
    plt = _plt()
    nd = len(post.names)
    fig, axes = plt.subplots(nd + 1, 1, figsize=(8, 1.6 * (nd + 1)), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, post.names)):
        ax.plot(post.chain[:, :, i], color="k", alpha=0.15, lw=0.5)
        ax.set_ylabel(name, fontsize=8)
        ax.axvspan(0, post.burn, color="C3", alpha=0.15)
    axes[-1].plot(post.log_prob, color="k", alpha=0.15, lw=0.5)
    axes[-1].set_ylabel("log posterior", fontsize=8)
    axes[-1].axvspan(0, post.burn, color="C3", alpha=0.15, label=f"burn-in ({post.burn} steps)")
    axes[-1].legend(fontsize=8)
    axes[-1].set_xlabel("step")
    axes[0].set_title(f"{post.chain.shape[1]} walkers; acceptance {post.acceptance_fraction.mean():.2f}; "
                      f"thin {post.thin}", fontsize=9)
    fig.tight_layout()
    return fig


def lut_figure(table: dict, estimates: dict | None = None, two_angle: np.ndarray | None = None):
    """θ_B(T) and θ_MK(T) (left), and on the right the per-temperature estimates and the two-angle
    θ_B minus the model, against the model's ±1σ and ±3σ bands (too narrow to see on the left)."""
    plt = _plt()
    T = table["temperature_c"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    ext = table["extrapolated"].astype(bool)
    for row, (key, label) in enumerate((("theta_b", "θ_B"), ("theta_mk", "θ_MK"))):
        ax, axd = axes[row]
        v, s = table[f"{key}_deg"], table[f"{key}_sigma_deg"]
        ax.plot(T, v, color="C0", label=f"{label}(T), model")
        axd.fill_between(T, -3 * s, 3 * s, color="C0", alpha=0.15, label="model ±3σ")
        axd.fill_between(T, -s, s, color="C0", alpha=0.3, label="model ±1σ")
        if estimates is not None and len(estimates["temperature_c"]):
            te = estimates["temperature_c"]
            ax.errorbar(te, estimates[f"{key}_deg"], yerr=estimates[f"{key}_sigma_deg"], fmt="o", ms=4, color="C1",
                        label="per-temperature fit")
            axd.errorbar(te, estimates[f"{key}_deg"] - np.interp(te, T, v), yerr=estimates[f"{key}_sigma_deg"],
                         fmt="o", ms=4, color="C1", label="per-temperature fit − model")
        if key == "theta_b" and two_angle is not None:
            ax.plot(T, two_angle, "--", color="C2", label="two-angle method (eq. 20)")
            axd.plot(T, two_angle - v, "--", color="C2", label="two-angle − model")
        for a_ in (ax, axd):
            if ext.any():
                a_.fill_between(T, 0, 1, where=ext, transform=a_.get_xaxis_transform(), color="0.85", alpha=0.5,
                                label="extrapolated")
            a_.legend(fontsize=7)
        ax.set_ylabel(f"{label} [°]")
        axd.set_ylabel(f"Δ{label} [°]")
        axd.axhline(0, color="0.5", lw=0.6)
    for ax in axes[1]:
        ax.set_xlabel("temperature [°C]")
    fig.tight_layout()
    return fig


def apply_figure(result: dict):
    """Residual differential bias along a log that followed the table, against the raw θ = 0 bias."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    ax.semilogy(result["temperature_c"], np.abs(result["raw_bias_theta0_dps"]), label="|V_y| at θ = 0 (raw)")
    ax.errorbar(result["temperature_c"], np.abs(result["residual_bias_dps"]), yerr=result["residual_bias_stderr_dps"],
                fmt=".", label="|residual differential bias| with the table")
    ax.set_xlabel("temperature [°C]")
    ax.set_ylabel("bias [°/s]")
    ax.set_title(f"median reduction {np.median(result['reduction']):.0f}×", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


CHANNEL_COLOURS = {"X": "tab:blue", "Y": "tab:orange", "Y-X": "tab:green", "X+Y": "tab:purple"}


def channels_figure(t_s, ch: dict, max_points: int = 4000):
    """Seed Fig. 5: the four channels against time (block means when the record is long)."""
    plt = _plt()
    n = len(t_s)
    b = max(1, n // max_points)
    m = (n // b) * b
    fig, axes = plt.subplots(len(ch), 1, figsize=(8, 1.8 * len(ch)), sharex=True)
    for ax, (name, v) in zip(axes, ch.items()):
        ax.plot(t_s[:m].reshape(-1, b).mean(1), v[:m].reshape(-1, b).mean(1), lw=0.6, color=CHANNEL_COLOURS.get(name))
        ax.set_ylabel(f"{name} [°/s]")
        ax.grid(alpha=0.3)
    axes[0].set_title("channel outputs in rate units" + (f" ({b}-sample means)" if b > 1 else ""))
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def allan_figure(results: dict):
    """Overlapping Allan deviation of each channel with its χ² interval and the IEEE 952 lines."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5))
    for name, r in results.items():
        ad, c = r["allan"], r["coefficients"]
        col = CHANNEL_COLOURS.get(name)
        ax.fill_between(ad["tau_s"], ad["lo_dps"], ad["hi_dps"], color=col, alpha=0.2, lw=0)
        ax.loglog(ad["tau_s"], ad["adev_dps"], "o-", ms=3, color=col, label=name)
        if c["arw_dps_per_sqrt_hz"] is not None:
            ax.loglog(ad["tau_s"], c["arw_dps_per_sqrt_hz"] / np.sqrt(ad["tau_s"]), ":", color=col, lw=0.8)
        if c["rrw_dps_per_sqrt_s"] is not None:
            ax.loglog(ad["tau_s"], c["rrw_dps_per_sqrt_s"] * np.sqrt(ad["tau_s"] / 3), "--", color=col, lw=0.8)
    ax.set_xlabel("averaging time τ [s]")
    ax.set_ylabel("Allan deviation [°/s]")
    ax.set_title("overlapping ADEV, 68 % intervals; dotted: ARW line, dashed: RRW line")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return fig


def psd_figure(results: dict):
    """One-sided Welch PSD of each channel."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, r in results.items():
        ax.loglog(r["psd"]["f_hz"], r["psd"]["psd"], lw=0.7, color=CHANNEL_COLOURS.get(name), label=name)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [(°/s)²/Hz]")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return fig


def vibration_figure(rows: list[dict]):
    """Seed Fig. 6: σ of X, Y and Y − X per vibration condition, with the reduction factor."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4.5))
    x = np.arange(len(rows))
    for j, name in enumerate(("X", "Y", "Y-X")):
        ax.bar(x + (j - 1) * 0.27, [r["sigma_dps"][name] for r in rows], 0.27, label=name, color=CHANNEL_COLOURS[name])
    for xi, r in zip(x, rows):
        ax.annotate(f"{r['reduction']:.2f}×", (xi, r["sigma_dps"]["Y-X"]), textcoords="offset points", xytext=(0, 4),
                    ha="center", fontsize=8)
    ax.set_xticks(x, [("no vibration" if r["vibration_g"] == 0 else f"{r['vibration_g']:g} g\n{r['vibration_hz']:g} Hz")
                      for r in rows])
    ax.set_ylabel("σ [°/s]")
    ax.set_title("noise under vibration; label: min(σ_X, σ_Y) / σ_{Y−X}")
    ax.legend()
    fig.tight_layout()
    return fig


def kalman_figure(res: dict, truth_dps):
    """Rate error of the differential channel, uncorrected and corrected, with the correction's 2σ band."""
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t = res["time_s"]
    w = max(1, len(t) // 100)
    run = lambda v: np.convolve(v, np.ones(w) / w, mode="same")  # noqa: E731
    for key, col, label in (("uncorrected", "0.5", "uncorrected"), ("filter", "tab:blue", "Kalman filter (online)"),
                            ("smoother", "tab:green", "RTS smoother (offline)")):
        e = res[f"rate_{key}_dps"] - truth_dps
        ax1.plot(t, e, lw=0.3, color=col, alpha=0.25)
        ax1.plot(t, run(e), lw=1.2, color=col, label=f"{label}, {w}-block mean")
    ax1.set_ylabel("rate error [°/s]")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    c, sd = res["correction_filter_dps"], res["correction_filter_sd_dps"]
    ax2.fill_between(t, c - 2 * sd, c + 2 * sd, color="tab:blue", alpha=0.2, lw=0)
    ax2.plot(t, c, lw=0.8, color="tab:blue", label="filter correction ± 2σ")
    ax2.plot(t, res["correction_smoother_dps"], lw=0.8, color="tab:green", label="smoother correction")
    ax2.set_ylabel("differential bias correction [°/s]")
    ax2.set_xlabel("time [s]")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def zero_search_figure(searches: dict, tol_dps: float):
    """|V_y| measured (and true) against the measurement count, one line per procedure (seed Fig. 7's search)."""
    plt = _plt()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for name, r in searches.items():
        n = np.arange(1, r.n_measurements + 1)
        line, = ax1.semilogy(n, np.abs(r.v_measured_dps), "o-", ms=4, label=name)
        ax1.semilogy(n, np.abs(r.v_true_dps), "x:", color=line.get_color(), ms=4)
        ax2.plot(n, r.thetas_deg, "o-", ms=4, color=line.get_color(), label=name)
    ax1.axhline(tol_dps, color="k", lw=0.8, ls="--", label=f"tolerance {tol_dps:g} °/s")
    ax1.set_xlabel("measurement")
    ax1.set_ylabel("|V_y| [°/s]  (o measured, x true)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3, which="both")
    ax2.set_xlabel("measurement")
    ax2.set_ylabel("wave angle θ [°]")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def schedule_figure(cols: dict):
    """The schedule θ(t) against the pointwise θ_B(T(t)) and θ_MK(T(t)), with T(t) and the predicted terms."""
    plt = _plt()
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    t = cols["time_s"]
    ax1.plot(t, cols["theta_deg"], color="k", lw=2, label="schedule θ(t)")
    ax1.plot(t, cols["theta_b_deg"], "--", color="tab:red", lw=1, label="θ_B(T) (zero differential bias)")
    ax1.plot(t, cols["theta_mk_deg"], "--", color="tab:blue", lw=1, label="θ_MK(T) (equal scale factors)")
    ax1.set_ylabel("wave angle [°]")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(t, cols["temperature_c"], color="tab:orange")
    ax2.set_ylabel("T [°C]")
    ax2.grid(alpha=0.3)
    for k, lab in (("differential_bias_dps", "|differential bias| [°/s]"), ("disturbance_leakage_dps", "leakage [°/s]"),
                   ("noise_arw_dps_per_sqrt_hz", "ARW of Y−X [°/s/√Hz]")):
        ax3.semilogy(t, np.maximum(np.abs(cols[k]), 1e-12), lw=1, label=lab)
    ax3.set_ylabel("predicted terms")
    ax3.set_xlabel("time [s]")
    ax3.legend(fontsize=8)
    ax3.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def design_figure(plan: dict, target: str):
    """Dwell time per wave angle and table rate of a designed plan (one panel per temperature for lut)."""
    plt = _plt()
    temps = sorted(set(plan.get("temperature_c", [None])))
    fig, axes = plt.subplots(len(temps), 1, figsize=(8, 2.2 + 1.6 * len(temps)), squeeze=False, sharex=True)
    for ax, T in zip(axes[:, 0], temps):
        sel = [i for i in range(len(plan["theta_deg"])) if T is None or plan["temperature_c"][i] == T]
        rates = sorted({plan["table_rate_dps"][i] for i in sel})
        for j, r in enumerate(rates):
            idx = [i for i in sel if plan["table_rate_dps"][i] == r]
            ax.bar(np.array([plan["theta_deg"][i] for i in idx]) + (j - (len(rates) - 1) / 2) * 0.8,
                   [plan["dwell_s"][i] for i in idx], 0.8, label=f"{r:g} °/s")
        ax.set_ylabel("dwell [s]")
        ax.set_title(f"designed plan, target {target}" + ("" if T is None else f", {T:g} °C"), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("wave angle θ [°]")
    fig.tight_layout()
    return fig

"""Figures (matplotlib, Agg backend): a turntable fit (seed Figs. 3–4, residuals), posteriors, lookup
tables, and the noise analysis (seed Figs. 5–6, Allan deviation, PSD).

Every figure is meant to go into a report as it is: a title, units in brackets on every axis (an
axis with no unit of its own reads ``[1]``), no overlapping text. Axes whose values would need a
matplotlib offset or multiplier text show the power of ten in the axis label instead
(``[10⁻⁵ output]``); posterior samples are shown relative to their median, with the median in the
label.

Per-angle estimates: at each wave angle with two or more table rates, z = a + bΩ is fitted by
least squares to the plateau means, giving MK_x = −b_x, MK_y = b_y and B = a (Ω is the total
rate, Earth rate included), with their standard errors from the fit's plateau covariance. When the
plateaus span several temperatures (clusters more than 2 °C apart), only the cluster nearest the
model's reference temperature is used, and Figs. 3–4 draw the model at that cluster's mean
temperature (their titles say so): plateaus from other temperatures belong to other curves.

Marked angles (Figs. 3–4): the scale factors and biases are sinusoids of 2θ (period 180°), so θ_MK
(MK_x = MK_y), θ_B (zero differential bias) and θ₀ (zero B_y) repeat every 90°. Each is drawn at
every image θ + n·90° inside the plotted range and labelled with its reported value and the shift,
e.g. ``θ₀ = −4.182° (+90°)`` for the line at 85.818°.
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING

import numpy as np

from .model import biases, scale_factors
from .temperature import temperature_clusters

if TYPE_CHECKING:
    from .fitting import FitResult
    from .reduction import Plateaus

MARK_PERIOD_DEG = 90.0
"""Period of the marked angles θ_MK, θ_B, θ₀ in θ (the curves themselves have period 180°)."""

PRODUCT_UNITS = {"k_D_x": "output/(°/s)", "k_D_y": "output/(°/s)", "D_x_d_xx": "output", "D_y_d_yy": "output",
                 "D_x_d_xy": "output", "D_y_d_xy": "output"}
PARAMETER_UNITS = {"k": "1", "D_x": "output/(rad/s)", "D_y": "output/(rad/s)", "d_xx": "1/s", "d_yy": "1/s",
                   "d_xy": "1/s"}
DERIVED_UNITS = {"theta_mk_deg": "°", "theta_b_deg": "°", "theta0_y_deg": "°", "theta0_x_deg": "°",
                 "mk_d": "output/(°/s)", "mk_at_theta_mk": "output/(°/s)", "diff_bias_at_mk": "output",
                 "diff_bias_at_mk_dps": "°/s", "sum_at_mk": "output", "mk_y_0": "output/(°/s)", "b_x_0": "output",
                 "b_y_0": "output", "v_y_0_dps": "°/s"}
SAMPLER_UNITS = {"k": "1", "k*D_x": "output/(rad/s)", "k*D_y": "output/(rad/s)", "D_x*d_xx": "output",
                 "D_y*d_yy": "output", "D_x*d_xy": "output"}
UNITS = {**PRODUCT_UNITS, **PARAMETER_UNITS, **DERIVED_UNITS, **SAMPLER_UNITS}
"""Unit of every quantity a figure may be asked to show by name (products, SI parameters, derived)."""

DISPLAY_NAMES = {"k_D_x": "k·D_x", "k_D_y": "k·D_y", "D_x_d_xx": "D_x·d_xx", "D_y_d_yy": "D_y·d_yy",
                 "D_x_d_xy": "D_x·d_xy", "D_y_d_xy": "D_y·d_xy", "theta_mk_deg": "θ_MK", "theta_b_deg": "θ_B",
                 "theta0_y_deg": "θ₀", "theta0_x_deg": "θ₀ₓ", "mk_d": "MK_d", "mk_at_theta_mk": "MK(θ_MK)",
                 "diff_bias_at_mk": "B_d", "diff_bias_at_mk_dps": "B_d", "sum_at_mk": "S(θ_MK)", "mk_y_0": "MK_y(0)",
                 "b_x_0": "B_x(0)", "b_y_0": "B_y(0)", "v_y_0_dps": "V_y(0)", "k*D_x": "k·D_x", "k*D_y": "k·D_y",
                 "D_x*d_xx": "D_x·d_xx", "D_y*d_yy": "D_y·d_yy", "D_x*d_xy": "D_x·d_xy"}

_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure(nrows=1, ncols=1, figsize=None, **kw):
    """A figure with the constrained layout (it places suptitles and outside legends, and never warns like
    tight_layout) and its axes, as plt.subplots gives them. Built without pyplot, whose import costs a cold
    CLI run about 0.3 s."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kw)


def _minus(s: str) -> str:
    return s.replace("-", "−")


def _pow10(e: int) -> str:
    return "10" + str(int(e)).translate(_SUPERSCRIPT)


def _fmt(v: float, digits: int = 4) -> str:
    """A number for a label: `digits` significant digits, unicode minus, no exponent for ordinary sizes."""
    if v == 0 or not np.isfinite(v):
        return _minus(f"{v:g}")
    e = int(math.floor(math.log10(abs(v))))
    if -4 <= e < 6:
        return _minus(f"{v:.{max(digits - 1 - e, 0)}f}")
    return _minus(f"{v:.{digits - 1}e}")


def _scale_exponent(values) -> int:
    """The power of ten to take out of an axis so that its tick labels need no offset text (0: none)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    m = float(np.max(np.abs(v))) if v.size else 0.0
    if m == 0.0:
        return 0
    e = int(math.floor(math.log10(m)))
    return e if (e < -2 or e > 3) else 0


def _label_scaled(ax, which: str, values, name: str, unit: str, two_lines: bool = False) -> None:
    """Axis label ``name [unit]``; values of extreme size are shown in units of 10^e (no offset text)."""
    from matplotlib.ticker import FuncFormatter

    e = _scale_exponent(values)
    axis = ax.xaxis if which == "x" else ax.yaxis
    if e:
        f = 10.0**e
        axis.set_major_formatter(FuncFormatter(lambda v, _: _minus(f"{v / f:.6g}")))
        unit = f"{_pow10(e)} {unit}" if unit != "1" else _pow10(e)
    (ax.set_xlabel if which == "x" else ax.set_ylabel)(f"{name}{chr(10) if two_lines else ' '}[{unit}]")


def _no_offset(ax) -> None:
    """Plain tick labels (no offset or multiplier text) on linear axes."""
    for axis in (ax.xaxis, ax.yaxis):
        fmt = axis.get_major_formatter()
        if hasattr(fmt, "set_useOffset"):
            fmt.set_useOffset(False)


def _overlap(a, b, pad_x: float = 0.0, pad_y: float = 0.0) -> bool:
    """Whether two display boxes overlap, or come closer than the pads [px]."""
    return not (a.x1 + pad_x <= b.x0 or b.x1 + pad_x <= a.x0 or a.y1 + pad_y <= b.y0 or b.y1 + pad_y <= a.y0)


def _has_temperature_model(res) -> bool:
    tm = getattr(res, "temperature_model", None)
    return tm is not None and tm.n_basis > 1 and getattr(res, "coef", None) is not None


def _products_at(res, temperature_c: float):
    """Products of a fit at one temperature (its temperature model), as floats."""
    from .model import Products, products
    from .params import Params

    if not _has_temperature_model(res):
        return res.products
    p = np.asarray(res.coef) @ res.temperature_model.basis(np.array([float(temperature_c)]))[0]
    return Products(*(float(v) for v in products(Params(*p.tolist()))))


def per_angle_estimates(pl: Plateaus, res: FitResult, temperature_c: float | None = None) -> dict:
    """MK and B estimates per wave angle from the plateau means (see module docstring).

    With plateaus at several temperatures, only the cluster nearest `temperature_c` (default: the
    model's reference temperature) is used. Besides the per-angle arrays, the result holds
    ``temperature_c`` (mean temperature of the plateaus used), ``temperature_span_c`` (their range),
    ``n_temperatures`` (clusters in `pl`) and ``tested_range_c`` (range of all plateaus) [°C].
    """
    T_all = np.asarray(pl.temperature_c, dtype=np.float64)
    labels = temperature_clusters(T_all)
    tm = getattr(res, "temperature_model", None)
    target = temperature_c if temperature_c is not None else (tm.t_ref_c if tm is not None else float(np.mean(T_all)))
    means = {c: float(T_all[labels == c].mean()) for c in np.unique(labels)}
    chosen = min(means, key=lambda c: abs(means[c] - target))
    use = labels == chosen
    rate = pl.table_rate_dps + res.earth_rate_dps
    sig = res.plateau_stderr
    steady = res.steady_means if hasattr(res, "steady_means") and res.plateaus is pl else pl.mean
    out = {k: [] for k in ("theta_deg", "mk_x", "mk_y", "b_x", "b_y", "mk_x_err", "mk_y_err", "b_x_err", "b_y_err")}
    for th in np.unique(pl.theta_deg[use]):
        sel = use & (pl.theta_deg == th)
        if len(np.unique(rate[sel])) < 2:
            continue
        A = np.stack([np.ones(sel.sum()), rate[sel]], axis=1)
        out["theta_deg"].append(th)
        for c, ch in ((0, "x"), (1, "y")):
            w = 1.0 / sig[sel, c]
            coef, *_ = np.linalg.lstsq(A * w[:, None], steady[sel, c] * w, rcond=None)
            cov = np.linalg.inv((A * w[:, None]).T @ (A * w[:, None]))
            sign = -1.0 if ch == "x" else 1.0
            out[f"mk_{ch}"].append(sign * coef[1])
            out[f"b_{ch}"].append(coef[0])
            out[f"mk_{ch}_err"].append(np.sqrt(cov[1, 1]))
            out[f"b_{ch}_err"].append(np.sqrt(cov[0, 0]))
    est = {k: np.array(v, dtype=np.float64) for k, v in out.items()}
    est["temperature_c"] = means[chosen]
    est["temperature_span_c"] = (float(T_all[use].min()), float(T_all[use].max()))
    est["n_temperatures"] = len(means)
    est["tested_range_c"] = (float(T_all.min()), float(T_all.max()))
    return est


def _temperature_note(est: dict, res) -> str:
    """What temperature the curves and points of Figs. 3–4 are for (one line)."""
    if "temperature_c" not in est:
        return ""
    T = est["temperature_c"]
    lo, hi = est["tested_range_c"]
    n = est["n_temperatures"]
    if n <= 1:
        return f"plateaus and fit at T = {_minus(f'{T:.1f}')} °C"
    a, b = (_minus(f"{v:.1f}") for v in est["temperature_span_c"])
    pts = f"{a} °C" if a == b else f"{a}…{b} °C"
    rng = _minus(f"{lo:.0f}…{hi:.0f} °C")
    if _has_temperature_model(res):
        return (f"curves: temperature model at T = {_minus(f'{T:.1f}')} °C (fitted to {n} temperatures, {rng}); "
                f"points: plateaus at {pts}")
    return f"curves: constant-temperature fit to {n} temperatures ({rng}); points: plateaus at {pts} only"


def _mark_lines(ax, marks, lo: float, hi: float, fontsize: float = 8.0):
    """Vertical lines at every image v + n·90° in [lo, hi] of each marked angle, labelled at the top of
    the axes in rows so that no two labels overlap. `marks`: [(name, value_deg, line style dict)].
    Returns the annotations and the fraction of the axes height their rows take."""
    fig = ax.figure
    items = []
    for name, val, style in marks:
        if not np.isfinite(val):
            continue
        for n in range(int(math.ceil((lo - val) / MARK_PERIOD_DEG)), int(math.floor((hi - val) / MARK_PERIOD_DEG)) + 1):
            x = val + n * MARK_PERIOD_DEG
            shift = "" if n == 0 else f" ({_minus(f'{n * MARK_PERIOD_DEG:+g}')}°)"
            items.append((x, f"{name} = {_minus(f'{val:.3f}')}°{shift}", style))
    items.sort(key=lambda it: it[0])
    fig.draw_without_rendering()  # the final layout, so that text sizes in pixels are right
    r = fig.canvas.get_renderer()
    box = ax.get_window_extent(r)
    row_pt = fontsize * 1.45
    placed, texts = [], []
    for x, text, style in items:
        ax.axvline(x, **style)
        t = bb = None
        for row in range(len(items) + 1):
            for side in (1, -1):
                t = ax.annotate(text, (x, 1.0), xycoords=("data", "axes fraction"),
                                xytext=(3 * side, -3 - row * row_pt), textcoords="offset points",
                                ha="left" if side > 0 else "right", va="top", fontsize=fontsize,
                                color=style.get("color", "0.3"), annotation_clip=False,
                                bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.85})
                bb = t.get_window_extent(r)
                if bb.x0 >= box.x0 + 2 and bb.x1 <= box.x1 - 2 and not any(_overlap(bb, p, 8, 1) for p in placed):
                    break
                t.remove()
                t = None
            if t is not None:
                break
        if t is None:  # no free slot (cannot happen with len(items) + 1 rows); keep the last try
            t = ax.annotate(text, (x, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3 - len(items) * row_pt),
                            textcoords="offset points", va="top", fontsize=fontsize, annotation_clip=False)
            bb = t.get_window_extent(r)
        placed.append(bb)
        texts.append(t)
    used = (box.y1 - min(b.y0 for b in placed)) / box.height if placed else 0.0
    return texts, used


def _angle_figure(est, res, key, label, curve_fn, mark, title=""):
    """Shared body of Figs. 3 and 4. `mark`: [(name, derived key, primary?)]."""
    from .model import derived

    unit = "output/(°/s)" if key == "mk" else "output"
    T = est.get("temperature_c")
    if _has_temperature_model(res) and T is not None:
        q = _products_at(res, T)
        der = {k: float(v) for k, v in derived(q).items()}
    else:
        q, der = res.products, res.derived
    th_est = np.asarray(est["theta_deg"], dtype=np.float64)
    lo = min(0.0, float(th_est.min())) if th_est.size else 0.0
    hi = max(180.0, float(th_est.max())) if th_est.size else 180.0
    th = np.linspace(lo, hi, 4 * int(hi - lo) + 1)
    cx, cy = (np.asarray(v) for v in curve_fn(q, th))
    fig, (ax, axr) = _figure(2, 1, figsize=(8.0, 6.8), sharex=True, height_ratios=[3, 1.2])
    resid_all = [np.zeros(1)]
    shown = [cx, cy]
    for ch, c, col in (("x", cx, "C0"), ("y", cy, "C1")):
        ax.plot(th, c, color=col, lw=1.2, label=f"{label}_{ch}, fit")
        if th_est.size:
            v, e = est[f"{key}_{ch}"], est[f"{key}_{ch}_err"]
            ax.errorbar(th_est, v, yerr=e, fmt="o", ms=3, color=col, label=f"{label}_{ch}, per-angle estimate ±1σ")
            f = np.asarray(curve_fn(q, th_est)[0 if ch == "x" else 1])
            axr.errorbar(th_est, v - f, yerr=e, fmt="o", ms=3, color=col)
            resid_all += [v - f - e, v - f + e]
            shown += [v - e, v + e]
    ax.axhline(0, color="0.7", lw=0.6)
    axr.axhline(0, color="0.7", lw=0.6)
    ax.set_xlim(lo - 0.03 * (hi - lo), hi + 0.03 * (hi - lo))
    from matplotlib.ticker import MultipleLocator

    ax.xaxis.set_major_locator(MultipleLocator(15.0 if hi - lo <= 200 else 30.0))
    _label_scaled(ax, "y", np.concatenate(shown), label, unit)
    _label_scaled(axr, "y", np.concatenate(resid_all), "estimate − fit", unit, two_lines=True)
    axr.set_xlabel("wave angle θ [° from X_in]")
    ax.grid(alpha=0.25)
    axr.grid(alpha=0.25)
    note = _temperature_note(est, res)
    fig.suptitle(title + (f"\n{note}" if note else ""), fontsize=10)
    from matplotlib.lines import Line2D

    handles, names = ax.get_legend_handles_labels()
    for primary, ls, col in ((True, "--", "0.25"), (False, ":", "0.45")):
        which = [name for name, _, p in mark if p == primary]
        if which:
            handles.append(Line2D([], [], color=col, ls=ls, lw=0.9))
            names.append(f"{', '.join(which)}" + (" (each repeats every 90°)" if primary else ", for reference"))
    fig.legend(handles, names, loc="outside lower center", ncols=3, fontsize=8, frameon=False)
    ymin, ymax = (float(np.nanmin(np.concatenate(shown))), float(np.nanmax(np.concatenate(shown))))
    span = ymax - ymin if ymax > ymin else 1.0
    ax.set_ylim(ymin - 0.05 * span, ymax + 0.05 * span)
    marks = [(name, der[k], {"color": "0.25" if primary else "0.45", "ls": "--" if primary else ":", "lw": 0.9})
             for name, k, primary in mark]
    _, used = _mark_lines(ax, marks, lo, hi)
    # headroom: the label rows sit above the data
    y0 = ymin - 0.05 * span
    ax.set_ylim(y0, y0 + (ymax + 0.03 * span - y0) / max(1.0 - used - 0.02, 0.3))
    return fig


def scale_factor_figure(est, res):
    """Seed Fig. 3: MK_x and MK_y against θ, per-angle estimates and fitted curves; θ_MK (and θ_B) marked."""
    return _angle_figure(est, res, "mk", "MK", scale_factors,
                         [("θ_MK", "theta_mk_deg", True), ("θ_B", "theta_b_deg", False)],
                         "Scale factors MK_x, MK_y against the wave angle (seed Fig. 3)")


def bias_figure(est, res):
    """Seed Fig. 4: B_x and B_y against θ, per-angle estimates and fitted curves; θ_B, θ₀ (and θ_MK) marked."""
    return _angle_figure(est, res, "b", "B", biases,
                         [("θ_B", "theta_b_deg", True), ("θ₀", "theta0_y_deg", True),
                          ("θ_MK", "theta_mk_deg", False)],
                         "Biases B_x, B_y against the wave angle (seed Fig. 4)")


def residual_figure(pl: Plateaus, res: FitResult):
    """Plateau-mean residuals against θ, per channel and table-rate sign, in output units (±1σ of the
    plateau mean under the fitted noise model). With several temperatures, each has its colour and its
    points are set side by side about their angle (the title says by how much)."""
    from matplotlib.lines import Line2D

    fig, axes = _figure(2, 1, figsize=(8.0, 6.0), sharex=True)
    sig = res.plateau_stderr
    T = np.asarray(pl.temperature_c, dtype=np.float64)
    labels = temperature_clusters(T)
    clusters = np.unique(labels)
    n_T = len(clusters)
    th_u = np.unique(pl.theta_deg)
    step = float(np.min(np.diff(th_u))) if len(th_u) > 1 else 1.0
    dodge = 0.6 * step / n_T if n_T > 1 else 0.0
    import matplotlib

    cmap = matplotlib.colormaps["coolwarm"]
    colour = {c: (cmap(i / (n_T - 1)) if n_T > 1 else None) for i, c in enumerate(clusters)}
    markers = ((1, "o", "Ω > 0"), (-1, "s", "Ω < 0"), (0, "^", "Ω = 0"))
    for c, ax in enumerate(axes):
        for i, cl in enumerate(clusters):
            for j, (sgn, mk, lab) in enumerate(markers):
                sel = (np.sign(pl.table_rate_dps) == sgn) & (labels == cl)
                if sel.any():
                    kw = {"color": colour[cl]} if n_T > 1 else {"color": f"C{j}"}
                    ax.errorbar(pl.theta_deg[sel] + (i - (n_T - 1) / 2) * dodge, res.residuals[sel, c],
                                yerr=sig[sel, c], fmt=mk, ms=3, lw=1, **kw)
        ax.axhline(0, color="0.6", lw=0.6)
        _label_scaled(ax, "y", np.r_[res.residuals[:, c] - sig[:, c], res.residuals[:, c] + sig[:, c]],
                      f"z_{'xy'[c]} residual", "output")
        ax.grid(alpha=0.25)
    present = [m for m in markers if np.any(np.sign(pl.table_rate_dps) == m[0])]
    handles = [Line2D([], [], ls="none", marker=mk, ms=4, color="0.3" if n_T > 1 else f"C{j}")
               for j, (_, mk, _) in enumerate(markers) if any(mk == p[1] for p in present)]
    names = [f"{lab}, ±1σ" for _, _, lab in present]
    if n_T > 1:
        for cl in clusters:
            handles.append(Line2D([], [], ls="none", marker="o", ms=5, color=colour[cl]))
            names.append(f"{_minus(f'{T[labels == cl].mean():.0f}')} °C")
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 8), fontsize=8, frameon=False)
    temps = (f"; {n_T} temperatures {_minus(f'{T.min():.0f}')}…{_minus(f'{T.max():.0f}')} °C against the temperature "
             f"model (set {_fmt(dodge, 2)}° apart)" if n_T > 1 else "")
    fig.suptitle(f"Plateau-mean residuals (data − fit){temps}\nχ²/dof = {res.chi2 / max(res.dof, 1):.2f}; "
                 f"per-sample rms: x {_fmt(res.rms[0], 3)}, y {_fmt(res.rms[1], 3)} output", fontsize=10)
    axes[1].set_xlabel("wave angle θ [° from X_in]")
    return fig


def _split_label(label: str, key: str):
    """(name, unit) from a label "name [unit]", or from the units table for a bare name/key."""
    m = re.match(r"^(.*?)\s*\[(.*)\]\s*$", label)
    if m:
        return m.group(1), m.group(2)
    return DISPLAY_NAMES.get(label, label), UNITS.get(key, UNITS.get(label, "1"))


def _relative_axis(x, name: str, unit: str):
    """How to show samples x: (base, exponent, axis label, title). Samples are drawn as (x − base)/10^e,
    base the median (rounded to the digits shown) when the spread is small against it, so that no tick
    label needs an offset text."""
    x = np.asarray(x, dtype=np.float64)
    med = float(np.median(x))
    lo, q16, q84, hi = (float(v) for v in np.percentile(x, [2.5, 16, 84, 97.5]))
    spread = hi - lo
    base = 0.0
    if spread > 0 and abs(med) > 20 * spread:
        base = float(f"{med:.{int(math.ceil(math.log10(abs(med) / spread))) + 2}g}")
    m = max(abs(lo - base), abs(hi - base))
    e = int(math.floor(math.log10(m))) if m > 0 else 0
    e = e if (e < -1 or e > 2) else 0
    scale = _pow10(e) if e else ""
    u = " ".join(s for s in (scale, "" if (unit == "1" and scale) else unit) if s)
    label = (f"{name} {'−' if base > 0 else '+'} {repr(abs(base))}" if base else name) + f"\n[{u}]"
    f = 10.0**e
    digits = max(3, int(math.ceil(math.log10(abs(med) / (q84 - q16)))) + 2) if med and q84 > q16 else 3
    title = (f"{name} = {_minus(f'{med:.{digits}g}')}" + ("" if unit == "1" else unit if unit == "°" else f" {unit}")
             + f"\n+{_fmt((q84 - med) / f, 2)} / −{_fmt((med - q16) / f, 2)} [{u}]")
    return base, e, label, title


def corner_figure(samples: dict, keys, labels=None, truths=None, title: str | None = None):
    """Corner plot (the `corner` package) of the named posterior samples.

    `labels`: "name [unit]" per key (default: the names and units of `UNITS`). Each axis shows
    (sample − median)/10^e when the spread is small against the median (median and 10^e in the
    label), so that no tick label needs an offset; the diagonal titles give the median and the
    16–84 % interval. `title`: the figure title (default: what the samples are).
    """
    _plt()
    import corner

    keys = list(keys)
    labels = list(labels) if labels is not None else [None] * len(keys)
    cols, axis_labels, titles, shifts = [], [], [], []
    for k, lab in zip(keys, labels):
        name, unit = _split_label(lab if lab is not None else k, k)
        if lab is None:
            name = DISPLAY_NAMES.get(k, k)
        x = np.asarray(samples[k], dtype=np.float64)
        base, e, axis_label, t = _relative_axis(x, name, unit)
        cols.append((x - base) / 10.0**e)
        shifts.append((base, e))
        axis_labels.append(axis_label)
        titles.append(t)
    data = np.column_stack(cols)
    tr = None
    if truths is not None:
        tr = [None if v is None else (v - b) / 10.0**e for v, (b, e) in zip(truths, shifts)]
    K = len(keys)
    fig = corner.corner(data, labels=axis_labels, truths=tr, quantiles=[0.16, 0.5, 0.84], show_titles=False,
                        label_kwargs={"fontsize": 8}, max_n_ticks=4, labelpad=0.03, smooth=1.0)
    axes = np.array(fig.axes).reshape(K, K)
    for i in range(K):
        axes[i, i].set_title(titles[i], fontsize=8)
        for j in range(i + 1):
            ax = axes[i, j]
            _no_offset(ax)
            ax.tick_params(labelsize=7)
    # make room for the two-line diagonal titles and the figure title (corner's margins are fixed)
    w, h = fig.get_size_inches()
    top_in, bottom_in, left_in, right_in = 1.1, 1.1, 1.1, 0.3
    plot = w - 1.0 - 0.4  # corner: 0.5·factor left/bottom margin, 0.2·factor top/right, factor = 2 in
    W, H = left_in + plot + right_in, bottom_in + plot + top_in
    fig.set_size_inches(W, H)
    fig.subplots_adjust(left=left_in / W, right=1 - right_in / W, bottom=bottom_in / H, top=1 - top_in / H)
    n = len(data)
    fig.suptitle(title or f"Posterior of {', '.join(DISPLAY_NAMES.get(k, k) for k in keys)}\n"
                          f"{n} thinned samples; dashed: 16, 50, 84 % quantiles", fontsize=10, y=1 - 0.12 / H,
                 va="top")
    return fig


def trace_figure(post):
    """Trace of every sampled parameter, all walkers, with the discarded burn-in shaded. Each trace is
    shown relative to its median (in the label), in its SI unit."""
    nd = len(post.names)
    fig, axes = _figure(nd + 1, 1, figsize=(8.5, 1.55 * (nd + 1) + 0.9), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, post.names)):
        base_name = name.partition("[")[0]
        unit = SAMPLER_UNITS.get(base_name, UNITS.get(base_name, "1"))
        shown = DISPLAY_NAMES.get(base_name, base_name) + name[len(base_name):]
        x = post.chain[:, :, i]
        base, e, label, _ = _relative_axis(x.ravel(), shown, unit)
        ax.plot((x - base) / 10.0**e, color="k", alpha=0.15, lw=0.5)
        ax.set_ylabel(label, fontsize=8)
        ax.axvspan(0, post.burn, color="C3", alpha=0.15)
        _no_offset(ax)
    axes[-1].plot(post.log_prob, color="k", alpha=0.15, lw=0.5)
    axes[-1].set_ylabel("log posterior\n[nat]", fontsize=8)
    axes[-1].axvspan(0, post.burn, color="C3", alpha=0.15, label=f"burn-in ({post.burn} steps)")
    axes[-1].legend(fontsize=8, loc="lower right")
    axes[-1].set_xlabel("ensemble step [1]")
    from matplotlib.ticker import MaxNLocator

    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(f"emcee traces: {post.chain.shape[1]} walkers, {len(post.chain)} steps, acceptance "
                 f"{post.acceptance_fraction.mean():.2f}, thinning {post.thin}", fontsize=10)
    return fig


def lut_figure(table: dict, estimates: dict | None = None, two_angle: np.ndarray | None = None):
    """θ_B(T) and θ_MK(T) (left), and on the right the per-temperature estimates and the two-angle
    θ_B minus the model, against the model's ±1σ and ±3σ bands (too narrow to see on the left)."""
    T = table["temperature_c"]
    ext = table["extrapolated"].astype(bool)
    at_rest = "bias_x_0" in table  # a table of the two-angle method alone (logs at rest)
    model_name = "two-angle method (eq. 20)" if at_rest else "model"
    rows = [(k, lab) for k, lab in (("theta_b", "θ_B"), ("theta_mk", "θ_MK"))
            if np.isfinite(np.asarray(table[f"{k}_deg"], float)).any()] or [("theta_b", "θ_B")]  # θ_MK: NaN at rest
    fig, axes = _figure(len(rows), 2, figsize=(11.5, 1.0 + 3.1 * len(rows)), sharex=True, squeeze=False)
    for row, (key, label) in enumerate(rows):
        ax, axd = axes[row]
        v, s = np.asarray(table[f"{key}_deg"], float), np.asarray(table[f"{key}_sigma_deg"], float)
        ax.plot(T, v, color="C0", label=f"{label}(T), {model_name}")
        sp = np.asarray(table.get(f"{key}_pointwise_sigma_deg", s), float)
        band = f"{model_name} ±3σ, simultaneous" if f"{key}_pointwise_sigma_deg" in table else f"{model_name} ±3σ"
        axd.fill_between(T, -3 * s, 3 * s, color="C0", alpha=0.15, label=band)
        axd.fill_between(T, -sp, sp, color="C0", alpha=0.3, label=f"{model_name} ±1σ (pointwise)")
        if estimates is not None and len(estimates["temperature_c"]):
            te = estimates["temperature_c"]
            ax.errorbar(te, estimates[f"{key}_deg"], yerr=estimates[f"{key}_sigma_deg"], fmt="o", ms=4,
                        color="C1", label="per-temperature fit ±1σ")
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
        vals = [3 * s, -3 * s]
        if estimates is not None and len(estimates["temperature_c"]):
            d = estimates[f"{key}_deg"] - np.interp(estimates["temperature_c"], T, v)
            vals += [d + estimates[f"{key}_sigma_deg"], d - estimates[f"{key}_sigma_deg"]]
        if key == "theta_b" and two_angle is not None:
            vals.append(two_angle - v)
        _label_scaled(axd, "y", np.concatenate(vals), f"{label} − {'model' if not at_rest else 'method'}", "°")
        axd.axhline(0, color="0.5", lw=0.6)
        for a_ in (ax, axd):
            a_.grid(alpha=0.25)
            _no_offset(a_)
    axes[0, 0].set_title("wave angles against temperature", fontsize=9)
    axes[0, 1].set_title(f"difference from the {model_name}, with its ±1σ and ±3σ bands", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("temperature [°C]")
    if len(rows) == 2:
        what = "zero-differential-bias angle θ_B(T) and equal-scale-factor angle θ_MK(T)"
    else:
        what = "zero-differential-bias angle θ_B(T)" + (" by the two-angle method (logs at rest: θ_MK and the scale "
                                                        "factors are not identifiable)" if at_rest else "")
    fig.suptitle(f"Lookup table: {what}", fontsize=10)
    return fig


def apply_figure(result: dict):
    """Residual differential bias along a log that followed the table, against the raw θ = 0 bias.

    `result`: the per-bin columns of `gyroid.lut.apply_table` (temperature_c, residual_bias_dps,
    residual_bias_stderr_dps, raw_bias_theta0_dps, reduction; optionally extrapolated). On the log axis
    a lower error bar |V| − σ ≤ 0 cannot be drawn: such bars are clipped at a floor a
    decade below the smallest |V| + σ and marked with a downward triangle (the legend says so)."""
    fig, ax = _figure(figsize=(8.0, 4.6))
    T = np.asarray(result["temperature_c"], dtype=np.float64)
    raw = np.abs(np.asarray(result["raw_bias_theta0_dps"], dtype=np.float64))
    v = np.abs(np.asarray(result["residual_bias_dps"], dtype=np.float64))
    se = np.asarray(result["residual_bias_stderr_dps"], dtype=np.float64)
    upper = v + se
    pos = upper[upper > 0]
    floor = 0.1 * float(pos.min()) if pos.size else 1e-12
    lower = np.maximum(v - se, floor)
    shown = np.maximum(v, floor)
    clipped = v - se <= floor
    ax.semilogy(T, raw, color="C0", label="|V_y| at θ = 0 (raw bias, from the table)")
    ax.errorbar(T, shown, yerr=np.vstack([shown - lower, upper - shown]), fmt="o", ms=3, color="C1", lw=1,
                label="|residual differential bias| with the table, ±1σ")
    if clipped.any():
        ax.plot(T[clipped], lower[clipped], "v", ms=4, color="C1", ls="none",
                label=f"lower bar clipped at {_fmt(floor, 2)} °/s (|V| − σ ≤ 0)")
    ax.set_ylim(floor / 2, 3 * max(float(np.max(raw)) if raw.size else 1.0, float(np.max(upper)) if upper.size else 1.0))
    ext = np.asarray(result.get("extrapolated", np.zeros(len(T))), dtype=bool)
    if ext.any():
        ax.fill_between(T, 0, 1, where=ext, transform=ax.get_xaxis_transform(), color="0.85", alpha=0.6, lw=0,
                        label="outside the calibrated temperatures")
    ax.set_xlabel("temperature [°C]")
    ax.set_ylabel("|bias| [°/s]")
    ax.grid(alpha=0.25, which="both")
    red = np.asarray(result.get("reduction", []), dtype=np.float64)
    ax.set_title("Residual differential bias along a log that followed the lookup table"
                 + (f"\nmedian reduction against θ = 0: {np.median(red):.0f}×" if red.size else ""), fontsize=10)
    ax.legend(fontsize=8, loc="center right")
    return fig


CHANNEL_COLOURS = {"X": "tab:blue", "Y": "tab:orange", "Y-X": "tab:green", "X+Y": "tab:purple"}
CHANNEL_NAMES = {"X": "X", "Y": "Y", "Y-X": "Y−X", "X+Y": "X+Y"}


def channels_figure(t_s, ch: dict, max_points: int = 4000):
    """Seed Fig. 5: the four channels against time (block means when the record is long)."""
    n = len(t_s)
    b = max(1, n // max_points)
    m = (n // b) * b
    fig, axes = _figure(len(ch), 1, figsize=(8.5, 1.9 * len(ch) + 0.6), sharex=True)
    axes = np.atleast_1d(axes)
    t = np.asarray(t_s)[:m].reshape(-1, b).mean(1)
    for ax, (name, v) in zip(axes, ch.items()):
        y = np.asarray(v)[:m].reshape(-1, b).mean(1)
        ax.plot(t, y, lw=0.6, color=CHANNEL_COLOURS.get(name))
        _label_scaled(ax, "y", y, CHANNEL_NAMES.get(name, name), "°/s")
        _no_offset(ax)
        ax.grid(alpha=0.3)
    fig.suptitle("Channel outputs in rate units (seed Fig. 5)" + (f", {b}-sample means" if b > 1 else ""), fontsize=10)
    axes[-1].set_xlabel("time [s]")
    return fig


def allan_figure(results: dict):
    """Overlapping Allan deviation of each channel with its χ² interval and the IEEE 952 lines, in °/h."""
    from matplotlib.lines import Line2D

    fig, ax = _figure(figsize=(7.5, 5.4))
    h = 3600.0
    for name, r in results.items():
        ad, c = r["allan"], r["coefficients"]
        col = CHANNEL_COLOURS.get(name)
        tau = np.asarray(ad["tau_s"])
        ax.fill_between(tau, h * np.asarray(ad["lo_dps"]), h * np.asarray(ad["hi_dps"]), color=col, alpha=0.2, lw=0)
        ax.loglog(tau, h * np.asarray(ad["adev_dps"]), "o-", ms=3, color=col, label=CHANNEL_NAMES.get(name, name))
        if c["arw_dps_per_sqrt_hz"] is not None:
            ax.loglog(tau, h * c["arw_dps_per_sqrt_hz"] / np.sqrt(tau), ":", color=col, lw=0.9)
        if c["rrw_dps_per_sqrt_s"] is not None:
            ax.loglog(tau, h * c["rrw_dps_per_sqrt_s"] * np.sqrt(tau / 3), "--", color=col, lw=0.9)
    handles, labels = ax.get_legend_handles_labels()
    if any(r["coefficients"]["arw_dps_per_sqrt_hz"] is not None for r in results.values()):
        handles.append(Line2D([], [], color="0.3", ls=":", lw=0.9))
        labels.append("ARW line N/√τ (slope −½)")
    if any(r["coefficients"]["rrw_dps_per_sqrt_s"] is not None for r in results.values()):
        handles.append(Line2D([], [], color="0.3", ls="--", lw=0.9))
        labels.append("RRW line K√(τ/3) (slope +½)")
    ax.set_xlabel("averaging time τ [s]")
    ax.set_ylabel("Allan deviation σ(τ) [°/h]")
    ax.set_title("Overlapping Allan deviation with 68 % χ² intervals (bands)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(handles, labels, fontsize=8)
    return fig


def psd_figure(results: dict):
    """One-sided Welch PSD of each channel."""
    fig, ax = _figure(figsize=(7.5, 4.8))
    for name, r in results.items():
        ax.loglog(r["psd"]["f_hz"], r["psd"]["psd"], lw=0.7, color=CHANNEL_COLOURS.get(name),
                  label=CHANNEL_NAMES.get(name, name))
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [(°/s)²/Hz]")
    ax.set_title("One-sided power spectral density of the rate channels (Welch)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return fig


def vibration_figure(rows: list[dict]):
    """Seed Fig. 6: σ of X, Y and Y − X per vibration condition, with the reduction factor."""
    fig, ax = _figure(figsize=(max(6.5, 1.3 * len(rows) + 2.5), 4.8))
    x = np.arange(len(rows))
    w = 0.27
    for j, name in enumerate(("X", "Y", "Y-X")):
        ax.bar(x + (j - 1) * w, [r["sigma_dps"][name] for r in rows], w, label=f"σ of {CHANNEL_NAMES[name]}",
               color=CHANNEL_COLOURS[name])
    for xi, r in zip(x, rows):
        ax.annotate(f"{r['reduction']:.2f}×", (xi + w, r["sigma_dps"]["Y-X"]), textcoords="offset points",
                    xytext=(0, 3), ha="center", va="bottom", fontsize=8)
    top = max(max(r["sigma_dps"][n] for n in ("X", "Y", "Y-X")) for r in rows) if rows else 1.0
    ax.set_ylim(0, 1.18 * top)
    ax.set_xticks(x, [("no vibration" if r["vibration_g"] == 0 else f"{r['vibration_g']:g} g, {r['vibration_hz']:g} Hz")
                      for r in rows])
    ax.set_xlabel("vibration condition [g, Hz]")
    ax.set_ylabel("σ [°/s]")
    ax.set_title("Noise under vibration (seed Fig. 6); above Y−X: reduction min(σ_X, σ_Y) / σ_Y−X", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    return fig


def kalman_figure(res: dict, truth_dps):
    """What the sum-channel Kalman filter changes: the rate error of the differential channel without and
    with the online correction; the correction against the observed error; and where the offline
    smoother differs from the filter, with both 2σ bands."""
    fig, (ax1, ax2, ax3) = _figure(3, 1, figsize=(8.5, 8.4), sharex=True)
    t = np.asarray(res["time_s"])
    truth = np.asarray(truth_dps) * np.ones_like(t)
    w = max(1, len(t) // 100)
    run = lambda v: np.convolve(v, np.ones(w) / w, mode="valid")  # noqa: E731
    tr = run(t)
    rms = {k: float(np.sqrt(np.mean((res[f"rate_{k}_dps"] - truth) ** 2)))
           for k in ("uncorrected", "filter", "smoother")}
    e_raw = res["rate_uncorrected_dps"] - truth
    e_f = res["rate_filter_dps"] - truth
    vals = []
    for e, col, label in ((e_raw, "0.45", f"uncorrected (RMS {_fmt(rms['uncorrected'], 3)} °/s)"),
                          (e_f, "tab:blue", f"Kalman filter, online (RMS {_fmt(rms['filter'], 3)} °/s)")):
        ax1.plot(t, e, lw=0.3, color=col, alpha=0.3)
        ax1.plot(tr, run(e), lw=1.4, color=col, label=f"{label}")
        vals.append(e)
    ax1.axhline(0, color="k", lw=0.6)
    _label_scaled(ax1, "y", np.concatenate(vals), "rate − truth", "°/s")
    ax1.set_title(f"Rate error of the differential channel (faint: per block; bold: {w}-block running mean)",
                  fontsize=9)
    ax1.legend(fontsize=8, loc="best")
    c, sd = np.asarray(res["correction_filter_dps"]), np.asarray(res["correction_filter_sd_dps"])
    ax2.plot(tr, run(e_raw), lw=1.0, color="0.45", label=f"uncorrected rate error, {w}-block mean")
    ax2.fill_between(t, c - 2 * sd, c + 2 * sd, color="tab:blue", alpha=0.2, lw=0)
    ax2.plot(t, c, lw=1.2, color="tab:blue", label="filter correction ± 2σ")
    _label_scaled(ax2, "y", np.r_[run(e_raw), c - 2 * sd, c + 2 * sd], "bias correction", "°/s")
    ax2.set_title("Estimated differential bias (the correction) against the observed error", fontsize=9)
    ax2.legend(fontsize=8, loc="best")
    cs = np.asarray(res["correction_smoother_dps"])
    sds = np.asarray(res.get("correction_smoother_sd_dps", np.zeros_like(cs)))
    ax3.fill_between(t, -2 * sd, 2 * sd, color="tab:blue", alpha=0.15, lw=0, label="filter ± 2σ")
    ax3.fill_between(t, -2 * sds, 2 * sds, color="tab:green", alpha=0.3, lw=0, label="smoother ± 2σ")
    ax3.plot(t, cs - c, lw=1.0, color="tab:green",
             label=f"smoother − filter (smoother rate RMS {_fmt(rms['smoother'], 3)} °/s)")
    ax3.axhline(0, color="k", lw=0.6)
    _label_scaled(ax3, "y", np.r_[cs - c, 2 * sd, -2 * sd], "smoother − filter", "°/s")
    m3 = float(np.nanmax(np.abs(np.r_[cs - c, 2 * sd, 2 * sds]))) or 1.0
    ax3.set_ylim(-1.1 * m3, 1.9 * m3)  # room for the legend above the bands
    ax3.set_title("RTS smoother (offline) against the filter (online)", fontsize=9)
    ax3.legend(fontsize=8, loc="upper center", ncols=3)
    ax3.set_xlabel("time [s]")
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    fig.suptitle("Sum-channel Kalman filter: differential-bias correction", fontsize=10)
    return fig


def zero_search_figure(searches: dict, tol_dps: float):
    """|V_y| measured (and true) against the measurement count, one line per procedure (seed Fig. 7's search)."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    fig, (ax1, ax2) = _figure(1, 2, figsize=(11, 4.6))
    for name, r in searches.items():
        n = np.arange(1, r.n_measurements + 1)
        line, = ax1.semilogy(n, np.abs(r.v_measured_dps), "o-", ms=4, label=f"{name} ({r.n_measurements})")
        ax1.semilogy(n, np.abs(r.v_true_dps), "x:", color=line.get_color(), ms=5)
        ax2.plot(n, r.thetas_deg, "o-", ms=4, color=line.get_color(), label=name)
    ax1.axhline(tol_dps, color="k", lw=0.8, ls="--", label=f"tolerance {tol_dps:g} °/s")
    handles, labels = ax1.get_legend_handles_labels()
    handles += [Line2D([], [], color="0.3", marker="o", ls="-", ms=4),
                Line2D([], [], color="0.3", marker="x", ls=":", ms=5)]
    labels += ["measured", "true (virtual gyro)"]
    for ax in (ax1, ax2):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("measurement number [1]")
        ax.grid(alpha=0.3, which="both")
    ax1.set_ylabel("|V_y| [°/s]")
    ax1.legend(handles, labels, fontsize=8, loc="upper right")
    ax1.set_title("Y bias at each measurement (legend: measurements used)", fontsize=9)
    ax2.set_ylabel("wave angle θ [°]")
    ax2.set_title("wave angle tried at each measurement", fontsize=9)
    ax2.legend(fontsize=8)
    _no_offset(ax2)
    fig.suptitle("Zero-bias angle search (θ₀, where V_y = 0), one run per procedure", fontsize=10)
    return fig


def schedule_figure(cols: dict):
    """The schedule θ(t) against the pointwise θ_B(T(t)) and θ_MK(T(t)), its distance from θ_B, with T(t)
    and the predicted terms (rate terms and the noise density on separate axes)."""
    fig, axes = _figure(5, 1, figsize=(8.5, 10.5), sharex=True, height_ratios=[1.4, 1, 1, 1, 1])
    ax1, ax2, ax3, ax4, ax5 = axes
    t = np.asarray(cols["time_s"])
    th, tb, tmk = (np.asarray(cols[k]) for k in ("theta_deg", "theta_b_deg", "theta_mk_deg"))
    ax1.plot(t, th, color="k", lw=2, label="schedule θ(t)")
    ax1.plot(t, tb, "--", color="tab:red", lw=1, label="θ_B(T) (zero differential bias)")
    ax1.plot(t, tmk, "--", color="tab:blue", lw=1, label="θ_MK(T) (equal scale factors)")
    ax1.set_ylabel("wave angle [°]")
    ax1.legend(fontsize=8, loc="best")
    ax2.plot(t, th - tb, color="tab:red", lw=1)
    ax2.axhline(0, color="0.5", lw=0.6)
    _label_scaled(ax2, "y", th - tb, "θ − θ_B(T)", "°")
    ax3.plot(t, cols["temperature_c"], color="tab:orange")
    ax3.set_ylabel("T [°C]")
    for k, lab in (("differential_bias_dps", "|differential bias|"),
                   ("disturbance_leakage_dps", "disturbance leakage")):
        ax4.semilogy(t, np.maximum(np.abs(cols[k]), 1e-12), lw=1, label=lab)
    ax4.set_ylabel("predicted [°/s]")
    ax4.legend(fontsize=8, loc="best")
    ax5.plot(t, cols["noise_arw_dps_per_sqrt_hz"], lw=1, color="tab:green")
    _label_scaled(ax5, "y", cols["noise_arw_dps_per_sqrt_hz"], "ARW of Y−X", "°/s/√Hz")
    ax5.set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        _no_offset(ax)
    fig.suptitle("Wave-angle schedule over the temperature profile, with the predicted error terms", fontsize=10)
    return fig


def design_figure(plan: dict, target: str):
    """Dwell time per wave angle and table rate of a designed plan (one panel per temperature for lut)."""
    temps = sorted(set(plan.get("temperature_c", [None])))
    fig, axes = _figure(len(temps), 1, figsize=(8.5, 2.4 + 1.7 * len(temps)), squeeze=False, sharex=True)
    all_th = np.unique(np.asarray(plan["theta_deg"], dtype=np.float64))
    step = float(np.min(np.diff(all_th))) if len(all_th) > 1 else 4.5
    span = max(float(np.ptp(all_th)) if len(all_th) else 0.0, 45.0)
    rates_all = sorted(set(plan["table_rate_dps"]))
    width = 0.8 * min(step, span / 20) / max(len(rates_all), 1)  # a group of bars per angle, at most 1/20 of the axis
    colours = {r: f"C{i}" for i, r in enumerate(rates_all)}
    for ax, T in zip(axes[:, 0], temps):
        sel = [i for i in range(len(plan["theta_deg"])) if T is None or plan["temperature_c"][i] == T]
        for j, r in enumerate(rates_all):
            idx = [i for i in sel if plan["table_rate_dps"][i] == r]
            if not idx:
                continue
            ax.bar(np.array([plan["theta_deg"][i] for i in idx]) + (j - (len(rates_all) - 1) / 2) * width,
                   [plan["dwell_s"][i] for i in idx], width, color=colours[r], label=f"{_minus(f'{r:g}')} °/s")
        ax.set_ylabel("dwell [s]")
        if T is not None:
            ax.set_title(f"{_minus(f'{T:g}')} °C: {sum(plan['dwell_s'][i] for i in sel):.0f} s", fontsize=9)
        ax.grid(alpha=0.3)
    handles = [_plt().Rectangle((0, 0), 1, 1, color=colours[r]) for r in rates_all]
    fig.legend(handles, [f"{_minus(f'{r:g}')} °/s" for r in rates_all], title="table rate", title_fontsize=8,
               fontsize=8, loc="outside lower center", ncols=max(len(rates_all), 1), frameon=False)
    axes[-1, 0].set_xlabel("wave angle θ [°]")
    if len(all_th):
        lo, hi = float(all_th.min()), float(all_th.max())
        pad = max(0.05 * (hi - lo), 3.0)
        axes[-1, 0].set_xlim(lo - pad, max(hi, lo + 45.0) + pad)
    fig.suptitle(f"Designed test plan, target {target}: {len(plan['theta_deg'])} plateaus, "
                 f"{sum(plan['dwell_s']):.0f} s in total (settling included)", fontsize=10)
    return fig


def fleet_figures(rows: list[dict], flags: list, fans: dict, population: dict | None = None,
                  estimates: dict | None = None) -> dict:
    """The fleet report's figures: histograms of the key figures (outliers marked), the θ_B(T) fan of every
    unit's table (``fans``: serial → (T, θ_B, σ)), outliers in colour, with the population model's mean and the
    ±2σ band of a new unit (`gyroid.population.CurveModel.prior`), and ``population.png``: each quantity's
    per-temperature estimates of the units (`estimates`) about the population mean, against that band.
    Returns {file name: Figure}."""
    figs = {}
    keys = [k for k in ("theta_b_deg", "theta_mk_deg", "k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy")
            if any(isinstance(r.get(k), (int, float)) for r in rows)]
    if keys:
        fig, axes = _figure(2, 3, figsize=(11, 6), squeeze=False)
        for ax, k in zip(axes.ravel(), keys):
            v = np.array([r[k] for r in rows if isinstance(r.get(k), (int, float))])
            bad = np.array([r[k] for r, f in zip(rows, flags) if f and f["outlier"] and isinstance(r.get(k), (int, float))])
            ax.hist(v, bins=max(5, min(30, len(v) // 3)), color="0.6", edgecolor="white")
            for b in bad:
                ax.axvline(b, color="tab:red", lw=1.2)
            ax.set_xlabel(k)
            ax.set_ylabel("units")
        for ax in axes.ravel()[len(keys):]:
            ax.set_visible(False)
        fig.suptitle(f"{len(rows)} units; outliers (red): {sum(bool(f and f['outlier']) for f in flags)}")
        figs["histograms.png"] = fig
    if fans:
        fig, ax = _figure(figsize=(7, 4.5))
        out = {f["serial"] for f in flags if f and f["outlier"]}
        for serial, (T, th, sd) in fans.items():
            red = serial in out
            ax.plot(T, th, color="tab:red" if red else "0.5", lw=1.4 if red else 0.7, alpha=1.0 if red else 0.6,
                    label=serial if red else None)
        if population is not None:
            m = population["models"]["theta_b_deg"]
            T = np.linspace(*m.tested_range_c, 200)
            mu, sd = m.prior(T)
            ax.plot(T, mu, color="C0", lw=2.0, label="population mean")
            ax.fill_between(T, mu - 2 * sd, mu + 2 * sd, color="C0", alpha=0.15, label="new unit, ±2σ (prior)")
        ax.set_xlabel("temperature [°C]")
        ax.set_ylabel("θ_B [°]")
        ax.set_title(f"θ_B(T) of {len(fans)} units")
        if out or population is not None:
            ax.legend(fontsize=7)
        figs["theta_b_fan.png"] = fig
    if population is not None and estimates:
        models = population["models"]
        fig, axes = _figure(2, 2, figsize=(11, 7), squeeze=False)
        for ax, (q, m) in zip(axes.ravel(), models.items()):
            T = np.linspace(*m.tested_range_c, 200)
            mu, sd = m.prior(T)
            ax.fill_between(T, -2 * sd, 2 * sd, color="C0", alpha=0.15, label="±2σ of a new unit (prior)")
            for e in estimates.values():
                Te = np.asarray(e["temperature_c"])
                ax.plot(Te, m.branch(Te, e[q]) - m.prior(Te)[0], ".-", color="0.5", lw=0.5, ms=3, alpha=0.7)
            ax.set_title(f"{q}: Legendre degree {m.degree}, {m.n_units} units", fontsize=9)
            ax.set_xlabel("temperature [°C]")
            ax.set_ylabel("unit − population mean")
            ax.legend(fontsize=7)
        fig.suptitle("population model: the units' per-temperature fits about the population mean")
        figs["population.png"] = fig
    return figs

"""Every figure of `gyroid.plots`, rendered from realistic inputs built with the library at small sizes.

Checked through matplotlib's API: a title; a label with a unit in brackets on every axis that shows
tick labels (an axis whose tick labels are hidden must have a labelled twin in its column or row);
no offset/multiplier texts; no two texts (titles, axis and tick labels, annotations, legends) that
overlap. And the defects fixed: marked angles drawn where their labels say (images every 90°);
integer measurement ticks; positive lower error bars on log axes; Kalman curves that differ by more
than a line width; the thermal Figs. 3–4 drawn for one temperature.

Set GYROID_PLOTS_DIR=DIR to also write every figure as DIR/NAME.png for a look.
"""

import math
import os
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.container import ErrorbarContainer  # noqa: E402

from data_synth import turntable_log  # noqa: E402
from data_synth.thermal import drifting_log, plateau_plan, ramp_log, thermal_log  # noqa: E402
from data_synth.turntable import EARTH_RATE_DPS, noise_output_units, static_log  # noqa: E402
from data_synth.turntable import theta_mk_deg as device_theta_mk  # noqa: E402
from gyroid import plots as P  # noqa: E402

LAT = 50.45
WE = EARTH_RATE_DPS * math.sin(math.radians(LAT))
UNIT = re.compile(r"\[[^\[\]]+\]")


from gyroid.fitting import fit_temperature  # noqa: E402
from gyroid.log import Log  # noqa: E402
from gyroid.noisemodel import ChannelNoise  # noqa: E402
from gyroid.reduction import plateaus  # noqa: E402


# ---------------------------------------------------------------------------------------------------
# inputs, as the commands build them (gyroid/cli: cmd_fit, cmd_mcmc, cmd_lut, cmd_apply_lut, cmd_noise,
# cmd_kalman, cmd_zero_search, cmd_schedule, cmd_design), at small sizes


@pytest.fixture(scope="module")
def turntable(paper_device):
    """`gyroid fit --fix k=0.6 --white-noise-errors` of a 20 Hz paper-preset turntable log (the drift REML
    is left out for speed: the figures do not depend on it), and the per-angle estimates."""
    pl = plateaus(Log.from_columns(turntable_log(paper_device, seed=1, sample_rate_hz=20.0), "tt.csv"), settle_s=1.0)
    res, _ = fit_temperature(pl, "fixed", 0, fixed={"k": 0.6}, latitude_deg=LAT, excess_noise=False)
    return {"pl": pl, "res": res, "est": P.per_angle_estimates(pl, res)}


@pytest.fixture(scope="module")
def thermal(paper_device):
    """A thermal log at −40, 15 and 70 °C fitted with poly:2, its table (as `gyroid lut`) and a log that
    followed the table (as `gyroid apply-lut`)."""
    from gyroid import lut as L

    cols = thermal_log(paper_device, plateau_plan(temperatures_c=(-40, 15, 70), dwell_s=10.0), seed=2)
    pl = plateaus(Log.from_columns(cols, "thermal.csv"), settle_s=1.0)
    res, _ = fit_temperature(pl, "fixed", 2, fixed={"k": 0.6}, latitude_deg=LAT, excess_noise=False)
    table = L.build_table(res, pl, -40.0, 85.0, 1.0)
    est_T = L.temperature_estimates(pl, {"k": 0.6}, LAT)
    two = L.two_angle(pl, res.earth_rate_dps, 2, table["temperature_c"])["theta_b_deg"]
    follow = ramp_log(paper_device, L.angle_of(table), -39.0, 69.0, rate_c_per_min=5.0, sample_rate_hz=2.0, seed=3,
                      latitude_deg=LAT)
    applied = L.apply_table(Log.from_columns(follow, "follow.csv"), table, LAT, 2.0)["bins"]
    return {"pl": pl, "res": res, "est": P.per_angle_estimates(pl, res), "table": table, "est_T": est_T, "two": two,
            "applied": applied}


@pytest.fixture(scope="module")
def at_rest(paper_device):
    """`gyroid lut` on a two-angle ramp at rest: the two-angle table, θ_MK not identifiable."""
    from gyroid import lut as L

    cols = ramp_log(paper_device, None, -40.0, 70.0, rate_c_per_min=5.0, sample_rate_hz=2.0, seed=4, latitude_deg=LAT)
    pl = plateaus(Log.from_columns(cols, "ramp.csv"), settle_s=5.0)
    return {"table": L.two_angle_table(pl, WE, 3, -40.0, 85.0, 1.0)}


@pytest.fixture(scope="module")
def posterior(turntable):
    """A short `gyroid mcmc --fix k=0.6` chain."""
    from gyroid import mcmc
    from gyroid.priors import prior_tree

    post = mcmc.sample(turntable["pl"], turntable["res"], prior_tree({}, {"k": 0.6}), n_walkers=16, n_steps=200, seed=0)
    return {"post": mcmc.summarize(post), "products": list(mcmc.PRODUCT_NAMES)}


@pytest.fixture(scope="module")
def noise_inputs(paper_device):
    """`gyroid noise` of a 100 Hz static record at θ_MK with two vibration conditions."""
    from gyroid import noise as N

    p = paper_device.params
    th = math.radians(device_theta_mk(p))
    mk = (2 * p["k"] * p["D_y"] * math.sin(2 * th) * math.pi / 180, 2 * p["k"] * p["D_x"] * math.cos(2 * th) * math.pi / 180)
    cols = static_log(paper_device, duration_s=60.0, sample_rate_hz=100.0, vibration=[(2.0, 100.0), (5.0, 300.0)], seed=8)
    ch = N.rate_channels(cols["z_x"], cols["z_y"], *mk)
    quiet = cols["vibration_g"] == 0
    return {"t": cols["time_s"], "ch": ch, "rows": N.vibration_table(ch, cols["vibration_g"], cols["vibration_hz"]),
            "res": N.analyse({c: v[quiet] for c, v in ch.items()}, 100.0)}


@pytest.fixture(scope="module")
def kalman_inputs(paper_device):
    """`gyroid kalman` with the true device on a 600 s record whose damping drifts (common mode)."""
    from gyroid import kalman as K
    from gyroid.fitted import constant_device

    c = drifting_log(paper_device, round(device_theta_mk(paper_device.params), 3), 600.0, 10.0, seed=5, q_common=2e-5)
    sx, sy = noise_output_units(paper_device)
    r_sum = sx * sx + sy * sy + 2 * paper_device.noise["rho"] * sx * sy
    res = K.estimate(constant_device(paper_device.params), c["time_s"], c["theta_deg"], c["temperature_c"], c["z_x"],
                     c["z_y"], K.Tuning(r_sum, 2e-5, 0.0), block_s=1.0)
    blk, _ = K.block_means(c["time_s"], {"r": c["table_rate_dps"]}, 1.0)
    return {"res": res, "truth": blk["r"] + WE}


@pytest.fixture(scope="module")
def searches(paper_device):
    """`gyroid zero-search`: one search per procedure on the virtual gyro."""
    from gyroid import zerosearch as Z
    from gyroid.fitted import constant_device

    q = constant_device(paper_device.params).products(25.0)
    sx, sy = noise_output_units(paper_device)
    r = paper_device.noise["rho"]
    cov = np.array([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])
    return {"searches": {p: Z.search(p, Z.VirtualGyro(q, 500.0, cov, WE, 0.08, seed=1), q, WE) for p in Z.PROCEDURES}}


def _products_of_T(device, T):
    from data_synth.thermal import params_at

    d = math.pi / 180
    p = params_at(device, np.asarray(T, float))
    return np.array([p["k"] * p["D_x"] * d, p["k"] * p["D_y"] * d, p["D_x"] * p["d_xx"], p["D_y"] * p["d_yy"],
                     p["D_x"] * p["d_xy"], p["D_y"] * p["d_xy"]])


@pytest.fixture(scope="module")
def schedule_cols(paper_device):
    """`gyroid schedule`: a slew-limited θ(t) over an hour's temperature cycle, with the budget columns."""
    from gyroid import schedule as S
    from gyroid.model import Products, theta_b_deg, theta_mk_deg

    t = np.linspace(0.0, 3600.0, 25)
    T = 25.0 + 40.0 * np.sin(2 * np.pi * t / 3600.0)
    qs = _products_of_T(paper_device, T)
    sx, sy = noise_output_units(paper_device)
    noise = ChannelNoise(sx, sy, paper_device.noise["rho"], 500.0)
    r = S.solve(t, qs, S.Weights(), noise, 1.0, 0.01, (10.0, 40.0))
    q = Products(*qs)
    return {"cols": {"time_s": t, "temperature_c": T, "theta_deg": r["theta_deg"],
                     "theta_b_deg": np.asarray(theta_b_deg(q)), "theta_mk_deg": np.asarray(theta_mk_deg(q)),
                     **S.budget_columns(qs[None], r["theta_deg"], noise, 1.0)}}


@pytest.fixture(scope="module")
def design_plans(paper_device):
    """`gyroid design`: a D-optimal turntable plan and a lut plan over three temperatures."""
    from gyroid import design as D

    sx, sy = noise_output_units(paper_device)
    noise = ChannelNoise(sx, sy, paper_device.noise["rho"], 25.0)
    p_of_T = lambda T: D.independent_products(_products_of_T(paper_device, T))  # noqa: E731

    def plan_of(r, cand, lut):
        used = np.flatnonzero(r["tau_s"] > 0)
        plan = {"theta_deg": [cand[i][1] for i in used], "table_rate_dps": [cand[i][2] for i in used],
                "dwell_s": [float(r["tau_s"][i] + 1.0) for i in used]}
        if lut:
            plan["temperature_c"] = [cand[i][0] for i in used]
        return plan

    TH, W = (v.ravel() for v in np.meshgrid(np.arange(0, 90.01, 4.5), [60.0, -60.0, 0.0], indexing="ij"))
    p0 = p_of_T(25.0)
    M = D.plateau_information(p0, TH, W, noise, WE)
    turntable = plan_of(D.optimise(M, "D", 3600.0, 1.0, p=p0), [(None, float(t), float(w)) for t, w in zip(TH, W)], False)
    temps = [-40.0, 15.0, 70.0]
    TH, W = (v.ravel() for v in np.meshgrid(np.arange(0, 45.01, 9.0), [60.0, -60.0, 0.0], indexing="ij"))
    M, groups, cand = D.lut_information(p_of_T, temps, TH, W, noise, WE, 1, 15.0, 55.0)
    c = D.lut_gradients(p_of_T, [-40.0, 0.0, 40.0, 70.0], 1, 15.0, 55.0)
    lut = plan_of(D.optimise(M, "lut", 20000.0, 1.0, c=c, groups=groups, soak_s=1800.0), cand, True)
    return {"turntable": turntable, "lut": lut}


# ---------------------------------------------------------------------------------------------------
# the figures

CASES = {
    "fig3_scale_factors": ("turntable", lambda d: P.scale_factor_figure(d["est"], d["res"])),
    "fig4_biases": ("turntable", lambda d: P.bias_figure(d["est"], d["res"])),
    "residuals": ("turntable", lambda d: P.residual_figure(d["pl"], d["res"])),
    "thermal_fig3_scale_factors": ("thermal", lambda d: P.scale_factor_figure(d["est"], d["res"])),
    "thermal_fig4_biases": ("thermal", lambda d: P.bias_figure(d["est"], d["res"])),
    "thermal_residuals": ("thermal", lambda d: P.residual_figure(d["pl"], d["res"])),
    "corner_parameters": ("posterior", lambda d: P.corner_figure(d["post"].samples, d["post"].sampled_parameters)),
    "corner_products": ("posterior", lambda d: P.corner_figure(d["post"].samples, d["products"])),
    "corner_derived": ("posterior", lambda d: P.corner_figure(
        d["post"].samples, ["theta_mk_deg", "theta_b_deg", "theta0_y_deg", "diff_bias_at_mk_dps"],
        ["θ_MK [°]", "θ_B [°]", "θ₀ [°]", "B_d [°/s]"])),
    "corner_derived_default_labels": ("posterior", lambda d: P.corner_figure(
        d["post"].samples, ["theta_mk_deg", "mk_d", "diff_bias_at_mk_dps"])),
    "trace": ("posterior", lambda d: P.trace_figure(d["post"])),
    "lut": ("thermal", lambda d: P.lut_figure(d["table"], d["est_T"], d["two"])),
    "lut_model_only": ("thermal", lambda d: P.lut_figure(d["table"], None, None)),
    "lut_two_angle_at_rest": ("at_rest", lambda d: P.lut_figure(d["table"], None, None)),
    "apply": ("thermal", lambda d: P.apply_figure(d["applied"])),
    "fig5_channels": ("noise_inputs", lambda d: P.channels_figure(d["t"], d["ch"])),
    "allan": ("noise_inputs", lambda d: P.allan_figure(d["res"]["channels"])),
    "psd": ("noise_inputs", lambda d: P.psd_figure(d["res"]["channels"])),
    "fig6_vibration": ("noise_inputs", lambda d: P.vibration_figure(d["rows"])),
    "kalman": ("kalman_inputs", lambda d: P.kalman_figure(d["res"], d["truth"])),
    "zero_search": ("searches", lambda d: P.zero_search_figure(d["searches"], 0.002)),
    "schedule": ("schedule_cols", lambda d: P.schedule_figure(d["cols"])),
    "design_turntable": ("design_plans", lambda d: P.design_figure(d["turntable"], "D")),
    "design_lut": ("design_plans", lambda d: P.design_figure(d["lut"], "lut")),
}


def render(request, case):
    fixture, make = CASES[case]
    fig = make(request.getfixturevalue(fixture))
    fig.canvas.draw()
    out = os.environ.get("GYROID_PLOTS_DIR")
    if out:
        os.makedirs(out, exist_ok=True)
        fig.savefig(os.path.join(out, f"{case}.png"), dpi=110)
        fig.canvas.draw()
    return fig


@pytest.fixture(scope="module")
def figure(request):
    """figure(case): the rendered figure of a case, drawn once per module (the checks only read it)."""
    cache = {}

    def make(case):
        if case not in cache:
            cache[case] = render(request, case)
        return cache[case]

    with matplotlib.rc_context({"figure.max_open_warning": 0}):   # they stay open for the module
        yield make
    for f in cache.values():
        plt.close(f)


# ---------------------------------------------------------------------------------------------------
# checks through matplotlib's API (after fig.canvas.draw())


def _in_view(axis, loc) -> bool:
    lo, hi = sorted(axis.get_view_interval())
    tol = 1e-9 * max(abs(lo), abs(hi), 1e-300)
    return lo - tol <= loc <= hi + tol


def tick_labels(axis):
    """The tick-label texts drawn on `axis` (visible, non-empty, inside the view)."""
    out = []
    for tick in axis.get_major_ticks() + axis.get_minor_ticks():
        if not _in_view(axis, tick.get_loc()):
            continue
        for lab in (tick.label1, tick.label2):
            if lab.get_visible() and lab.get_text().strip():
                out.append(lab)
    return out


def _axes_of(fig):
    return [ax for ax in fig.axes if ax.get_visible() and ax.axison]


def title_of(fig) -> str:
    sup = fig._suptitle.get_text() if fig._suptitle is not None else ""
    return "\n".join([sup] + [t.get_text() for ax in fig.axes for t in (ax.title, ax._left_title, ax._right_title)]).strip()


def check_title(fig):
    assert title_of(fig), "figure has no title"


def check_units(fig):
    """Every axis with tick labels has a label with a unit in brackets; an axis with ticks but hidden labels
    (shared axes, corner plots) has a labelled axis in the same column (x) or row (y)."""
    every = _axes_of(fig)
    axes = [ax for ax in every if ax.has_data()]
    assert axes, "no axes with data"
    for ax in axes:
        box = ax.get_position()
        for which, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            label = axis.label.get_text() if axis.label.get_visible() else ""
            if tick_labels(axis):
                assert UNIT.search(label), f"{which} axis label {label!r} has no [unit] ({title_of(fig)[:60]!r})"
            elif len([t for t in axis.get_majorticklocs() if _in_view(axis, t)]):
                def same_line(o):
                    p = o.get_position()
                    return (abs(p.x0 - box.x0) < 1e-6 and abs(p.x1 - box.x1) < 1e-6) if which == "x" else \
                        (abs(p.y0 - box.y0) < 1e-6 and abs(p.y1 - box.y1) < 1e-6)
                others = [getattr(o, f"{which}axis") for o in every if o is not ax and same_line(o)]
                assert any(UNIT.search(a.label.get_text()) and tick_labels(a) for a in others), \
                    f"{which} axis with hidden tick labels has no labelled sibling ({title_of(fig)[:60]!r})"


def text_boxes(fig):
    """(description, window extent) of every text drawn: suptitle, titles, axis and tick labels, offset texts,
    annotations and texts, and each legend as one box."""
    r = fig.canvas.get_renderer()
    out = []

    def add(what, artist):
        if artist is not None and artist.get_visible() and (not hasattr(artist, "get_text") or artist.get_text().strip()):
            out.append((what, artist.get_window_extent(r)))

    add("suptitle", fig._suptitle)
    for i, leg in enumerate(fig.legends):
        add(f"figure legend {i}", leg)
    for i, ax in enumerate(_axes_of(fig)):
        for t in (ax.title, ax._left_title, ax._right_title):
            add(f"axes {i} title {t.get_text()!r}", t)
        for which, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
            add(f"axes {i} {which}label {axis.label.get_text()!r}", axis.label)
            add(f"axes {i} {which} offset {axis.get_offset_text().get_text()!r}", axis.get_offset_text())
            for t in tick_labels(axis):
                add(f"axes {i} {which} tick {t.get_text()!r}", t)
        for t in ax.texts:
            add(f"axes {i} text {t.get_text()!r}", t)
        add(f"axes {i} legend", ax.get_legend())
    return out


def overlaps(fig, pad_px: float = 0.5):
    boxes = text_boxes(fig)
    bad = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            (na, a), (nb, b) = boxes[i], boxes[j]
            if a.x0 < b.x1 - pad_px and b.x0 < a.x1 - pad_px and a.y0 < b.y1 - pad_px and b.y0 < a.y1 - pad_px:
                bad.append((na, nb))
    return bad


def check_no_offset_text(fig):
    for ax in _axes_of(fig):
        for axis in (ax.xaxis, ax.yaxis):
            assert not axis.get_offset_text().get_text().strip(), f"offset text {axis.get_offset_text().get_text()!r}"


def check_inside_figure(fig):
    """Titles, labels and legends lie on the canvas (nothing cut off at the edges)."""
    W, H = fig.canvas.get_width_height()
    for what, b in text_boxes(fig):
        assert b.x0 >= -1 and b.y0 >= -1 and b.x1 <= W + 1 and b.y1 <= H + 1, f"{what} is cut off: {b}"


@pytest.mark.parametrize("case", list(CASES))
def test_figure_is_fit_for_a_report(figure, case):
    fig = figure(case)
    check_title(fig)
    check_units(fig)
    check_no_offset_text(fig)
    check_inside_figure(fig)
    assert not overlaps(fig), overlaps(fig)


# ---------------------------------------------------------------------------------------------------
# the specific defects

MARK = re.compile(r"^(θ_MK|θ_B|θ₀) = ([−-]?\d+\.\d+)°(?: \(([+−-]\d+)°\))?$")


def _marks(ax):
    """{name: [(label value, shift, line x)]} of the marked-angle annotations of an axes."""
    out = {}
    for t in ax.texts:
        m = MARK.match(t.get_text())
        if m:
            val = float(m.group(2).replace("−", "-"))
            shift = float(m.group(3).replace("−", "-")) if m.group(3) else 0.0
            out.setdefault(m.group(1), []).append((val, shift, float(t.xy[0])))
    return out


def _vlines(ax):
    return sorted(float(ln.get_xdata()[0]) for ln in ax.lines
                  if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1] and ln.get_linestyle() in ("--", ":"))


@pytest.mark.parametrize("case,names", [("fig4_biases", ("θ_B", "θ₀", "θ_MK")), ("fig3_scale_factors", ("θ_MK", "θ_B"))])
def test_marked_angles_are_drawn_where_their_labels_say(figure, turntable, case, names):
    fig = figure(case)
    ax = fig.axes[0]
    marks = _marks(ax)
    assert set(marks) == set(names)
    keys = {"θ_B": "theta_b_deg", "θ₀": "theta0_y_deg", "θ_MK": "theta_mk_deg"}
    lines = _vlines(ax)
    lo, hi = 0.0, 180.0
    for name, items in marks.items():
        v = turntable["res"].derived[keys[name]]
        want = [v + n * P.MARK_PERIOD_DEG for n in range(-3, 4) if lo <= v + n * P.MARK_PERIOD_DEG <= hi]
        assert sorted(x for _, _, x in items) == pytest.approx(want)              # every image in range, once
        for val, shift, x in items:
            assert val == pytest.approx(v, abs=5e-4)                              # the label gives the value
            assert x == pytest.approx(val + shift, abs=5e-4)                       # … and the shift to the line
            assert (x - val) % P.MARK_PERIOD_DEG == pytest.approx(0.0, abs=1e-3) or \
                (x - val) % P.MARK_PERIOD_DEG == pytest.approx(P.MARK_PERIOD_DEG, abs=1e-3)
            assert any(abs(lx - x) < 1e-9 for lx in lines)                         # a line is drawn there
    assert len(lines) == sum(len(v) for v in marks.values())                       # and nowhere else
    if "θ₀" in marks:   # the paper's θ₀ = −4.182°: images at 85.818° and 175.818°, none at its own value
        assert sorted(x for _, _, x in marks["θ₀"]) == pytest.approx([-4.182 + 90, -4.182 + 180], abs=2e-3)


def test_marked_angle_labels_do_not_overlap_each_other_or_the_data(figure):
    """The labels sit in rows above the data: no label box meets another, and every plotted point lies
    below the lowest label."""
    fig = figure("fig4_biases")
    ax = fig.axes[0]
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in ax.texts if MARK.match(t.get_text())]
    assert len(boxes) >= 5
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            assert not (a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1)
    lowest = min(b.y0 for b in boxes)
    for ln in ax.lines:
        if len(ln.get_xdata()) > 2:
            y_px = ax.transData.transform(np.column_stack([ln.get_xdata(), ln.get_ydata()]))[:, 1]
            assert y_px.max() < lowest


def test_thermal_figures_use_one_temperature(figure, thermal):
    est = thermal["est"]
    assert est["n_temperatures"] == 3
    assert est["temperature_c"] == pytest.approx(15.0, abs=0.1)          # the cluster at the model's T_ref
    assert est["temperature_span_c"][1] - est["temperature_span_c"][0] < 1.0
    assert len(est["theta_deg"]) == 5                                     # 5 angles of that cluster only
    for case in ("thermal_fig3_scale_factors", "thermal_fig4_biases"):
        fig = figure(case)
        title = title_of(fig)
        assert "T = 15.0 °C" in title and "points: plateaus at 15.0 °C" in title
        # the curve is the model at the points' temperature: residuals within a few σ
        axr = fig.axes[1]
        for cont in axr.containers:
            if isinstance(cont, ErrorbarContainer):
                y = cont.lines[0].get_ydata()
                seg = cont.lines[2][0].get_segments()
                sig = np.array([abs(s[1, 1] - s[0, 1]) / 2 for s in seg])
                assert np.all(np.abs(y) < 5 * sig), (case, y / sig)


def test_per_angle_estimates_of_one_temperature_are_unchanged(turntable):
    est = turntable["est"]
    assert est["n_temperatures"] == 1 and len(est["theta_deg"]) == 41
    assert est["mk_x_err"].shape == est["theta_deg"].shape


def test_corner_axes_have_units_and_no_offset_text(figure):
    fig = figure("corner_products")
    check_no_offset_text(fig)
    labels = [ax.xaxis.label.get_text() for ax in fig.axes if ax.xaxis.label.get_text()]
    assert any("output/(°/s)" in s for s in labels) and any("[10" in s and "output]" in s for s in labels)
    fig = figure("corner_parameters")
    labels = " ".join(ax.xaxis.label.get_text() + ax.yaxis.label.get_text() for ax in fig.axes)
    assert "output/(rad/s)" in labels and "1/s" in labels


def test_zero_search_measurement_axis_has_integer_ticks(figure):
    fig = figure("zero_search")
    for ax in fig.axes:
        ticks = [t for t in ax.get_xticks() if _in_view(ax.xaxis, t)]
        assert ticks and all(float(t).is_integer() for t in ticks), ticks
        assert all(float(lab.get_text().replace("−", "-")).is_integer() for lab in tick_labels(ax.xaxis))


def test_apply_figure_lower_error_bars_stay_positive_on_the_log_axis(figure, thermal):
    res = thermal["applied"]
    assert np.any(np.abs(res["residual_bias_dps"]) < res["residual_bias_stderr_dps"])   # the case that went to −∞
    fig = figure("apply")
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert bars
    for c in bars:
        for coll in c.lines[2]:
            assert isinstance(coll, LineCollection)
            lows = np.array([min(s[0, 1], s[1, 1]) for s in coll.get_segments()])
            assert np.all(lows > 0) and np.all(lows >= ax.get_ylim()[0])
    legend = " ".join(t.get_text() for t in ax.get_legend().get_texts())
    assert "clipped" in legend


def test_kalman_curves_are_distinguishable(figure):
    """In every panel, the curves differ by more than their line width (in data units), RMS over time."""
    fig = figure("kalman")
    r = fig.canvas.get_renderer()
    n_pairs = 0
    for ax in fig.axes:
        curves = [ln for ln in ax.lines if len(ln.get_xdata()) > 2 and ln.get_linewidth() >= 0.9]
        h_px = ax.get_window_extent(r).height
        per_px = np.diff(ax.get_ylim())[0] / h_px
        for i in range(len(curves)):
            for j in range(i + 1, len(curves)):
                a, b = curves[i], curves[j]
                xa, ya = np.asarray(a.get_xdata(), float), np.asarray(a.get_ydata(), float)
                yb = np.interp(xa, np.asarray(b.get_xdata(), float), np.asarray(b.get_ydata(), float))
                width = max(a.get_linewidth(), b.get_linewidth()) * fig.dpi / 72 * per_px
                assert np.sqrt(np.mean((ya - yb) ** 2)) > width, (ax.get_title(), a.get_label(), b.get_label())
                n_pairs += 1
    assert n_pairs >= 2
    assert len(fig.axes) == 3

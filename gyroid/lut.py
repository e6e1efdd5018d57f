"""Temperature → wave-angle lookup tables for firmware, the two-angle method, and applying a table.

Table columns (one row per temperature T [°C]):

- ``theta_b_deg``, ``theta_b_sigma_deg``: zero-differential-bias angle θ_B(T) (seed eq. 14) and
  its 1σ (delta method through the temperature model);
- ``theta_mk_deg``, ``theta_mk_sigma_deg``: equal-scale-factor angle θ_MK(T);
- ``residual_bias_dps``, ``residual_bias_sigma_dps``: predicted differential bias (B_y − B_x)/(MK_x + MK_y)
  at the tabulated θ_B [°/s]: zero by construction, with the 1σ that the model's uncertainty leaves;
- ``scale_factor_per_dps``: MK_x + MK_y at the tabulated angle, the scale factor of z_y − z_x [output/(°/s)];
- ``raw_bias_theta0_dps``: V_y(0) = B_y(0)/MK_y(0), the bias of the force-rebalance position θ = 0, for comparison;
- ``extrapolated``: 1 where T lies outside the tested temperatures.

The paper's **two-angle procedure** (seed §4, eq. 20): the biases B_x, B_y at θ = 0 and 45° are each
modelled over temperature (polynomials of twice the model's degree, since each bias is a product of
two parameters), and θ_B(T) follows from eq. 20.
"""

from __future__ import annotations

import numpy as np

from ._jax import jnp
from .fit import FitResult, delta_on_grid, on_temperature_grid
from .model import biases, scale_factors, theta_b_from_biases_deg
from .plateaus import Plateaus


def _bias_at_angle(q, theta):
    """Differential bias (B_y − B_x)/(MK_x + MK_y) [°/s] and the differential scale factor at θ [°]."""
    bx, by = biases(q, theta[0])
    mx, my = scale_factors(q, theta[0])
    return jnp.stack([(by - bx) / (mx + my), mx + my])


def build_table(res: FitResult, pl: Plateaus, t_min: float, t_max: float, t_step: float) -> dict:
    """The lookup table as columns (see module docstring)."""
    n = int(round((t_max - t_min) / t_step)) + 1
    T = t_min + t_step * np.arange(n)
    g = on_temperature_grid(res, T)
    th_b, th_b_se = g["theta_b_deg"]
    th_mk, th_mk_se = g["theta_mk_deg"]
    rb, rb_se = delta_on_grid(res, T, _bias_at_angle, th_b[:, None])
    lo, hi = float(pl.temperature_c.min()), float(pl.temperature_c.max())
    return {
        "temperature_c": T, "theta_b_deg": th_b, "theta_b_sigma_deg": th_b_se,
        "theta_mk_deg": th_mk, "theta_mk_sigma_deg": th_mk_se,
        "residual_bias_dps": rb[:, 0], "residual_bias_sigma_dps": rb_se[:, 0],
        "scale_factor_per_dps": rb[:, 1], "raw_bias_theta0_dps": g["v_y_0_dps"][0],
        "extrapolated": ((T < lo - 1e-9) | (T > hi + 1e-9)).astype(int),
    }


def read_posterior_coefficients(path, model, sources) -> np.ndarray:
    """Coefficient samples (K, 6, n_basis) stored by `gyroid mcmc` with a temperature model; checked against
    the table's own model and source logs."""
    import json

    from .errors import InputError
    from .temperature import TemperatureModel

    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise InputError(path, None, f"cannot read the chain store ({err})") from None
    if "coef_samples" not in z:
        raise InputError(path, None, "no temperature-model posterior here: run gyroid mcmc with --temperature-model")
    stored = TemperatureModel(**json.loads(str(z["temperature_model"])))
    if stored != model:
        raise InputError(path, None, f"the posterior's temperature model ({stored.describe()}) is not the table's "
                         f"({model.describe()})")
    if list(z["sources"]) != list(sources):
        raise InputError(path, None, "the posterior was sampled from other logs")
    return z["coef_samples"]


def _angles(c, rows):
    from .model import derived, products
    from .params import Params

    d = derived(products(Params(*(c @ rows.T))))
    return jnp.stack([d["theta_b_deg"], d["theta_mk_deg"]])


def posterior_sigmas(model, coef_samples: np.ndarray, T) -> tuple[np.ndarray, np.ndarray]:
    """1σ of θ_B(T) and θ_MK(T): half the 16–84 % interval of the posterior coefficient samples."""
    from ._jax import jax

    rows = jnp.asarray(model.basis(np.asarray(T, dtype=np.float64)))
    a = np.asarray(jax.jit(jax.vmap(lambda c: _angles(c, rows)))(jnp.asarray(coef_samples)))
    q16, q84 = np.percentile(a, [16, 84], axis=0)
    return 0.5 * (q84[0] - q16[0]), 0.5 * (q84[1] - q16[1])


def interpolation_error(table: dict, curve, per_interval: int = 16) -> dict:
    """Maximum |linear interpolation of the table − the curve it tabulates| between grid points [°].

    `curve(T)` returns {column: values} for the angle columns; evaluated on `per_interval` points
    inside every interval, so the bound is computed, not estimated.
    """
    T = table["temperature_c"]
    fine = np.linspace(T[0], T[-1], (len(T) - 1) * per_interval + 1)
    ref = curve(fine)
    return {c: float(np.max(np.abs(np.interp(fine, T, table[c]) - v))) for c, v in ref.items()}


def model_curve(res: FitResult):
    """θ_B(T), θ_MK(T) of a fitted temperature model, for `interpolation_error`."""
    def curve(T):
        g = on_temperature_grid(res, T)
        return {"theta_b_deg": g["theta_b_deg"][0], "theta_mk_deg": g["theta_mk_deg"][0]}

    return curve


def two_angle(pl: Plateaus, earth_rate_dps: float, degree: int, T) -> dict:
    """The paper's two-angle procedure: θ_B(T) from temperature models of B_x, B_y at θ = 0 and 45° (eq. 20).

    At each of θ = 0, 45° both channels are regressed on a polynomial in T (the bias) plus, when the
    plateaus include table rates, a polynomial in T times Ω (the scale factor, Earth rate included).
    At rest only, the Earth-rate term stays in the bias (as in the paper's static procedure).
    The 1σ of θ_B(T) is the delta method through eq. 20, with the coefficient covariance scaled by the
    2×2 residual covariance of the plateau means (so drift and the channel correlation are included).
    Returns {"theta_b_deg": (T,), "theta_b_sigma_deg": (T,), "biases": {...}}.
    """
    from .temperature import for_temperatures

    tm = for_temperatures(pl.temperature_c, degree)
    rows = tm.basis(np.asarray(T, dtype=np.float64))
    out, var = {}, {}
    for th in (0.0, 45.0):
        sel = np.isclose(np.mod(pl.theta_deg, 180.0), th)
        with_rate = np.ptp(pl.table_rate_dps[sel]) > 0 if sel.any() else False
        n_coef = tm.n_basis * (2 if with_rate else 1)
        if sel.sum() < n_coef + 1:
            raise ValueError(f"the two-angle method needs {n_coef + 1} or more plateaus at θ = {th:g}°")
        Bt = tm.basis(pl.temperature_c[sel])
        rate = pl.table_rate_dps[sel] + earth_rate_dps
        A = np.hstack([Bt, Bt * rate[:, None]]) if with_rate else Bt
        w = np.sqrt(pl.n[sel] / pl.n[sel].mean())
        Aw = A * w[:, None]
        coef = np.linalg.lstsq(Aw, pl.mean[sel] * w[:, None], rcond=None)[0]         # (n_coef, 2)
        res = pl.mean[sel] * w[:, None] - Aw @ coef
        S = res.T @ res / (sel.sum() - n_coef)                                       # residual covariance (2, 2)
        G = rows @ np.linalg.inv(Aw.T @ Aw)[: tm.n_basis, : tm.n_basis] @ rows.T      # (T, T)
        g = np.diag(G)
        for c, ch in ((0, "x"), (1, "y")):
            out[f"b_{ch}_{int(th)}"] = rows @ coef[: tm.n_basis, c]
        var[int(th)] = (S, g)
    theta = np.asarray(theta_b_from_biases_deg(out["b_x_0"], out["b_x_45"], out["b_y_0"], out["b_y_45"]))
    # eq. 20: θ = ½ atan(N/D), N = B_x(0) − B_y(0), D = B_y(45) − B_x(45)
    N, D = out["b_x_0"] - out["b_y_0"], out["b_y_45"] - out["b_x_45"]
    S0, g0 = var[0]
    S45, g45 = var[45]
    var_n = g0 * (S0[0, 0] + S0[1, 1] - 2 * S0[0, 1])
    var_d = g45 * (S45[0, 0] + S45[1, 1] - 2 * S45[0, 1])
    sigma = 0.5 * np.sqrt(D**2 * var_n + N**2 * var_d) / (N**2 + D**2) * 180.0 / np.pi
    return {"theta_b_deg": theta, "theta_b_sigma_deg": sigma, "biases": out}


def two_angle_table(pl: Plateaus, earth_rate_dps: float, degree: int, t_min: float, t_max: float,
                    t_step: float) -> dict:
    """A table from the two-angle method alone (logs at rest: the scale factors and θ_MK are not identifiable,
    so those columns are NaN; firmware gets θ_B only)."""
    n = int(round((t_max - t_min) / t_step)) + 1
    T = t_min + t_step * np.arange(n)
    r = two_angle(pl, earth_rate_dps, degree, T)
    nan = np.full(n, np.nan)
    lo, hi = float(pl.temperature_c.min()), float(pl.temperature_c.max())
    b = r["biases"]
    return {"temperature_c": T, "theta_b_deg": r["theta_b_deg"], "theta_b_sigma_deg": r["theta_b_sigma_deg"],
            "theta_mk_deg": nan, "theta_mk_sigma_deg": nan, "residual_bias_dps": nan, "residual_bias_sigma_dps": nan,
            "scale_factor_per_dps": nan, "raw_bias_theta0_dps": nan, "bias_x_0": b["b_x_0"], "bias_y_0": b["b_y_0"],
            "bias_x_45": b["b_x_45"], "bias_y_45": b["b_y_45"],
            "extrapolated": ((T < lo - 1e-9) | (T > hi + 1e-9)).astype(int)}


def metadata(log, device: str | None, model: dict, pl: Plateaus, grid: dict, uncertainty: str,
             interp_err: dict, version: str, **extra) -> dict:
    """The ``metadata`` of lut.json: device, source logs and hashes, model, creation time, gyroid version."""
    import datetime
    from pathlib import Path

    return {"device": device or Path(log.files[0]).stem,
            "sources": [{"file": f, "sha256": h} for f, h in zip(log.files, log.sha256)],
            "model": model,
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "gyroid_version": version,
            "tested_range_c": (float(pl.temperature_c.min()), float(pl.temperature_c.max())),
            "uncertainty": uncertainty, "grid": grid, "max_linear_interpolation_error_deg": interp_err, **extra}


def table_files(table: dict, meta: dict, interp_err: dict, formats, figure_png_bytes: bytes) -> dict:
    """The output files of `gyroid lut` for the requested formats (csv, json, c) plus the figure."""
    from .io import csv_text, to_json

    files = {}
    if "csv" in formats:
        files["lut.csv"] = csv_text(table)
    if "json" in formats:
        files["lut.json"] = to_json({"metadata": meta, "columns": table})
    if "c" in formats:
        files["lut.h"] = c_header(table, meta, interp_err)
    files["lut.png"] = figure_png_bytes
    return files


def _cf(v: float) -> str:
    """A C float literal (always with a decimal point or an exponent)."""
    t = f"{float(v):.7g}"
    return (t if any(c in t for c in ".e") else t + ".0") + "f"


def c_header(table: dict, meta: dict, interp_err: dict, name: str = "gyroid_lut") -> str:
    """C header: static const tables, grid metadata and a linear-interpolation helper (C99, ASCII)."""
    T = table["temperature_c"]
    n = len(T)
    step = float(T[1] - T[0]) if n > 1 else 1.0
    up = name.upper()

    def arr(col):
        vals = ", ".join(_cf(v) for v in table[col])
        return f"static const float {name}_{col}[{up}_N] {up}_UNUSED = {{\n    {vals}\n}};\n"

    lines = [
        f"/* {name}.h: temperature -> wave-angle lookup table, generated by gyroid {meta['gyroid_version']}",
        f" * on {meta['created_utc']} from {', '.join(s['file'] for s in meta['sources'])}.",
        f" * Model: {meta['model']['temperature_model']}. Angles in mechanical degrees from X_in.",
        f" * Tested temperatures: {meta['tested_range_c'][0]:g} .. {meta['tested_range_c'][1]:g} degC; rows outside",
        " * are extrapolated (see the _extrapolated table).",
        " * Maximum linear-interpolation error on this grid (computed against the model at 16 points per",
        " * interval): " + ", ".join(f"{c.replace('_deg', '')} {v:.3g} deg" for c, v in interp_err.items()) + ".",
        " */",
        f"#ifndef {up}_H",
        f"#define {up}_H",
        "",
        "#if defined(__GNUC__)",
        f"#define {up}_UNUSED __attribute__((unused))",
        "#else",
        f"#define {up}_UNUSED",
        "#endif",
        "",
        f"#define {up}_N {n}",
        f"#define {up}_T_MIN_C ({_cf(T[0])})",
        f"#define {up}_T_STEP_C ({_cf(step)})",
        *(f"#define {up}_INTERP_ERR_{c.upper()} ({_cf(v)})" for c, v in interp_err.items()),
        "",
        *(arr(c) for c in ("theta_b_deg", "theta_mk_deg", "scale_factor_per_dps") if np.all(np.isfinite(table[c]))),
        f"static const unsigned char {name}_extrapolated[{up}_N] {up}_UNUSED = {{\n    "
        + ", ".join(str(int(v)) for v in table["extrapolated"]) + "\n};\n",
        "/* Linear interpolation in a table of this grid; clamps outside [T_MIN, T_MAX]. */",
        f"static inline float {name}_interp(const float *table, float t_c)",
        "{",
        f"    float x = (t_c - {up}_T_MIN_C) / {up}_T_STEP_C;",
        "    int i;",
        "    if (x <= 0.0f) return table[0];",
        f"    if (x >= (float)({up}_N - 1)) return table[{up}_N - 1];",
        "    i = (int)x;",
        "    return table[i] + (x - (float)i) * (table[i + 1] - table[i]);",
        "}",
        "",
        f"#endif /* {up}_H */",
        "",
    ]
    return "\n".join(lines).replace("°", "deg ").encode("ascii", "replace").decode()


def temperature_estimates(pl: Plateaus, fixed: dict, latitude_deg, source: str = "<log>") -> dict:
    """θ_B and θ_MK fitted separately at each tested temperature (constant model per cluster), with 1σ.

    Clusters are plateau temperatures more than 2 °C apart; clusters that cannot identify the model
    (too few angles or rates) are skipped.
    """
    from .errors import InputError
    from .fit import _temperature_clusters, fit_turntable
    from .plateaus import subset

    labels = _temperature_clusters(pl.temperature_c)
    out = {k: [] for k in ("temperature_c", "theta_b_deg", "theta_b_sigma_deg", "theta_mk_deg", "theta_mk_sigma_deg")}
    for c in np.unique(labels):
        sub = subset(pl, labels == c)
        try:
            r = fit_turntable(sub, fixed, latitude_deg=latitude_deg, excess_noise=False, source=source)
        except InputError:
            continue
        out["temperature_c"].append(float(sub.temperature_c.mean()))
        for k in ("theta_b_deg", "theta_mk_deg"):
            out[k].append(r.derived[k])
            out[k.replace("_deg", "_sigma_deg")].append(r.derived_stderr[k])
    return {k: np.asarray(v) for k, v in out.items()}


def apply_table(log_cols: dict, table: dict, earth_rate_dps: float, bin_c: float = 1.0) -> dict:
    """Residual differential bias of a log recorded while θ followed the table, in temperature bins.

    Per sample V = (z_y − z_x)/SF(T) − Ω, with SF the table's differential scale factor and Ω the
    table rate plus the Earth rate [°/s]. Returns per-bin columns and the reduction against the
    table's raw θ = 0 bias: the point value |V_0|/|V| and the bound |V_0|/(|V| + 2σ), which stays
    meaningful when the residual is below the noise.
    """
    T = log_cols["temperature_c"]
    sf = np.interp(T, table["temperature_c"], table["scale_factor_per_dps"])
    v = (log_cols["z_y"] - log_cols["z_x"]) / sf - (log_cols["table_rate_dps"] + earth_rate_dps)
    edges = np.arange(np.floor(T.min() / bin_c) * bin_c, T.max() + bin_c, bin_c)
    idx = np.digitize(T, edges) - 1
    rows = {"temperature_c": [], "n": [], "residual_bias_dps": [], "residual_bias_stderr_dps": [],
            "raw_bias_theta0_dps": [], "reduction": [], "reduction_lower_95": []}
    counts = np.bincount(idx)
    for b in np.unique(idx):
        sel = idx == b
        if sel.sum() < max(10, 0.25 * np.median(counts[counts > 0])):  # partial bins at the ends
            continue
        tc = float(T[sel].mean())
        raw = float(np.interp(tc, table["temperature_c"], table["raw_bias_theta0_dps"])) - earth_rate_dps
        m = float(v[sel].mean())
        rows["temperature_c"].append(tc)
        rows["n"].append(int(sel.sum()))
        rows["residual_bias_dps"].append(m)
        se = float(v[sel].std(ddof=1) / np.sqrt(sel.sum()))
        rows["residual_bias_stderr_dps"].append(se)
        rows["raw_bias_theta0_dps"].append(raw)
        rows["reduction"].append(abs(raw) / max(abs(m), 1e-300))
        rows["reduction_lower_95"].append(abs(raw) / (abs(m) + 2 * se))
    return {k: np.asarray(x) for k, x in rows.items()}


def angle_of(table: dict):
    """θ_B(T) by linear interpolation in the table, as firmware would do it."""
    return lambda t: np.interp(t, table["temperature_c"], table["theta_b_deg"])

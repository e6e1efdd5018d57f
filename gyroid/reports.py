"""Every document gyroid writes (JSON sections, CSV tables, console text), assembled in one place.

Each JSON document carries the same ``provenance`` block (`provenance`): the gyroid version, the UTC
time, the command line, the inputs with their SHA-256, and the options. Every number is given with
its unit, either in a ``unit`` key beside it or in its name (``_deg``, ``_dps``, ``_s``, ``_c``, ``_hz``).
The documents are plain dicts of numbers, strings and numpy arrays; `gyroid.io.to_json` writes them.
"""

from __future__ import annotations

import datetime
import math

import numpy as np

from .model import DERIVED_UNITS, PRODUCT_NAMES, PRODUCT_UNITS
from .params import PARAM_NAMES, PARAM_UNITS

CONVENTIONS = {
    "theta": "mechanical degrees from X_in (scale factors and biases have period 180 deg)",
    "rate": "deg/s, right-handed about the sensitive axis; X reads -Omega, Y reads +Omega (seed eq. 12)",
    "k": "Coriolis coupling of x'' - 2k Omega y' (seed eq. 3); the mechanical wave precesses at -(k/2) Omega",
    "earth_rate": "Omega_E sin(latitude), Omega_E = 15.041067 deg/h, added to the table rate",
}
"""The sign and unit conventions every fit document states (docs/physics.md, 'Conventions used by gyroid')."""

NOT_IDENTIFIABLE = (
    "not identifiable from turntable data: (D_x, D_y, k, d_*) -> (c D_x, c D_y, k/c, d_*/c) leaves "
    "every output unchanged (docs/physics.md §5). Fix one parameter (e.g. k=0.6 from geometry or FEM), "
    "or add ring-down / whole-angle records."
)


def _json_safe(v):
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items() if not str(k).startswith("_")}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if hasattr(v, "tolist"):
        return v.tolist()
    return str(v)


def provenance(inputs=(), options: dict | None = None, command_line: list[str] | None = None) -> dict:
    """The provenance block of every document.

    inputs : (path, sha256) pairs of every file read; options : the settings that shaped the result
    (for the CLI, every parsed option); command_line : argv as typed (None: called from Python).
    """
    import shlex

    from . import __version__

    return {
        "gyroid_version": __version__,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command_line": None if command_line is None else " ".join(shlex.quote(str(a)) for a in command_line),
        "inputs": [{"path": str(p), "sha256": h} for p, h in inputs],
        "options": _json_safe(dict(options or {})),
    }


def value(v, stderr=None, unit: str = "1") -> dict:
    """One reported number: ``{"value", "stderr", "unit"}`` (stderr omitted when None)."""
    d = {"value": v, "unit": unit}
    if stderr is not None:
        d["stderr"] = stderr
    return d


# --- turntable fit ------------------------------------------------------------------------------

def thermal_lag_section(res) -> dict | None:
    """fit.json ``thermal_lag``: the lag's document (`gyroid.fitting.fit`, docs/thermal.md) without the coefficients'
    added covariance (it is in ``covariance``); None for a log without a temperature model."""
    lag = getattr(res, "thermal_lag", None)
    if not lag:
        return None
    return {**_json_safe({k: v for k, v in lag.items() if k != "covariance_added"}), "unit": "s (tau_*), 1 (q)"}


def temperature_model_section(res) -> dict:
    """The ``temperature_model`` section of fit.json: the model, and the basis coefficients `gyroid.fitted` reads."""
    tm = res.temperature_model
    doc = {"kind": tm.kind, "degree": tm.degree, "t_ref_c": tm.t_ref_c, "t_scale_c": tm.t_scale_c,
           "t_lo_c": tm.t_lo_c, "t_hi_c": tm.t_hi_c, "smoothing": tm.smoothing,
           "knee_c": tm.knee_c, "knee_width_c": tm.knee_width_c,
           "description": tm.describe(),
           "note": "products and derived quantities above are at t_ref_c; `gyroid lut` tabulates them over T",
           # What `gyroid.fitted` reads back: SI parameters p_i(T) = sum_j c_ij b_j(T) in the model's own
           # basis. Without a pinned gauge they sit at the internal gauge k = 1; products are unaffected.
           "basis_coefficients": {"names": list(PARAM_NAMES), "matrix": res.coef,
                                  "unit": [f"{u} per basis function" for u in PARAM_UNITS],
                                  "gauge": "user" if res.identifiable else "internal k=1 (not physical)"}}
    if tm.degree and res.identifiable:
        se = np.zeros_like(res.coef)
        for n, v in zip(res.free_names, np.sqrt(np.diag(res.cov_free))):
            name, _, j = n.partition("[")
            se[PARAM_NAMES.index(name), int(j[:-1])] = v
        if tm.is_spline:
            doc["coefficients"] = {n: {"value": res.coef[i], "stderr": se[i],
                                       "unit": f"{PARAM_UNITS[i]} (B-spline coefficients)"}
                                   for i, n in enumerate(PARAM_NAMES)}
        else:
            knee = (", then per knee function (s, (T - knee_c)/t_scale_c s, 1 - s^2, u (1 - s^2); s = tanh u, "
                    "u = (T - knee_c)/knee_width_c)" if tm.has_knee else "")
            doc["coefficients"] = {n: {"value": tm.physical(res.coef[i]), "stderr": tm.physical(se[i]),
                                       "unit": f"{PARAM_UNITS[i]} per degC^j, j = 0..{tm.degree}{knee}"}
                                   for i, n in enumerate(PARAM_NAMES)}
        doc["edf"] = res.edf
        doc["coefficient_covariance"] = {"names": list(res.free_names), "matrix": res.cov_free,
                                         "basis": "tau^j, tau = (T - t_ref_c)/t_scale_c"}
    return doc


def fit_document(res, provenance: dict | None = None) -> dict:
    """The ``fit.json`` document of a `gyroid.fitting.FitResult` (schema in docs/cli.md)."""
    pl = res.plateaus
    perr = res.param_stderr
    if res.identifiable:
        params = {n: {"value": v, "stderr": e, "fixed": res.spec.fixed[i] is not None, "unit": u}
                  for i, (n, v, e, u) in enumerate(zip(PARAM_NAMES, res.params, perr, PARAM_UNITS))}
    else:
        params = dict.fromkeys(PARAM_NAMES)
    noise = dict(res.noise)
    noise["unit"] = {"sigma_x": "output", "sigma_y": "output", "rho": "1",
                     "drift": "flicker_* (Allan floor) in output, rw_* (random-walk density) in output/sqrt(s)"}
    return {
        "provenance": provenance or {},
        "products": {n: value(v, e, u) for n, v, e, u in zip(PRODUCT_NAMES, res.products, res.product_stderr,
                                                            PRODUCT_UNITS)},
        "parameters": params,
        "parameters_note": ("absolute parameters in SI units, gauge pinned by the fixed value(s): "
                            + ", ".join(f"{n}={v:g}" for n, v in zip(PARAM_NAMES, res.spec.fixed) if v is not None))
        if res.identifiable else NOT_IDENTIFIABLE,
        "derived": {n: value(res.derived[n], res.derived_stderr[n], DERIVED_UNITS[n]) for n in res.derived},
        "covariance": {"products": {"names": list(PRODUCT_NAMES), "matrix": res.cov_products,
                                    "unit": "product of the two products' units"},
                       "parameters": {"names": list(res.free_names), "matrix": res.cov_free,
                                      "unit": "product of the two parameters' SI units",
                                      "gauge": "user" if res.identifiable else "internal k=1 (not physical)"}},
        "noise": noise,
        "fit": {
            "converged": res.converged, "message": res.message, "solver": "optimistix.Dogleg",
            "solver_steps": res.solver_steps, "noise_iterations": res.n_iterations,
            "n_samples": res.n_samples, "n_rows": pl.n_rows,
            "sample_rate_hz": float(np.median(pl.n / np.maximum(pl.kept_s, 1e-300))), "n_plateaus": len(pl),
            "n_plateaus_dropped": pl.n_dropped_plateaus, "settle_s": pl.settle_s,
            # a held (slow, forward-filled) temperature channel's reading period, its readings re-timed; 0: fresh
            "temperature_held_s": pl.temperature_held_s,
            # those readings' timing jitter, std [s], from the rows where they first show (0: on their grid; null:
            # they jitter about a row's time by less than the rows resolve)
            "temperature_held_jitter_s": (pl.temperature_held_jitter_s if np.isfinite(pl.temperature_held_jitter_s)
                                          else None),
            "rms_x": res.rms[0], "rms_y": res.rms[1], "rms_unit": "output", "chi2": res.chi2, "dof": res.dof,
            "reduced_chi2": res.chi2 / res.dof if res.dof > 0 else None,
            "jacobian_condition_number": res.condition_number, "timings_s": res.timings_s,
        },
        "settling": settling_section(pl, res.transient),
        "site": {"latitude_deg": res.latitude_deg, "earth_rate_dps": res.earth_rate_dps},
        "temperature_model": temperature_model_section(res),
        "temperature_c": {"min": float(pl.temperature_c.min()), "max": float(pl.temperature_c.max())},
        "thermal_lag": thermal_lag_section(res),
        "scale_factor": scale_factor_section(res),
        "uncertainty_budget": uncertainty_budget(res),
        "adequacy": {"checks": [c.as_dict() for c in res.adequacy],
                     "failed": [c.name for c in res.adequacy if c.result == "fail"],
                     "note": "score tests at p < 0.001 (gyroid.adequacy; docs/adequacy.md has the false-alarm rates)"},
        "conventions": CONVENTIONS,
    }


def settling_section(pl, fitted: dict | None = None) -> dict:
    """fit.json ``settling``: the transient measured from the log and what was done about it (`fitted`: the
    fit's modelled transient, `gyroid.fitting.FitResult.transient`)."""
    tr = pl.transient
    modelled = bool(getattr(pl, "transient_modelled", False))
    return {"settle_s": pl.settle_s, "auto": pl.settle_auto,
            "transient_detected": bool(tr is not None and tr.detected),
            "tau_s": None if tr is None else {"x": tr.tau_s[0], "y": tr.tau_s[1]},
            "amplitude": None if tr is None else {"x": tr.amplitude[0], "y": tr.amplitude[1]},
            "order": None if tr is None else {"x": tr.order[0], "y": tr.order[1]},
            "needed_s": pl.settle_needed_s,
            "leftover_sigma": pl.transient_leftover_sigma,
            "modelled": modelled, "model": fitted or None,
            "method": ("the transient is longer than half a plateau can clear: nothing is dropped and it is part of "
                       "the fitted model (its shape from the samples by variable projection, its size fitted with the "
                       "products, the state where each chain of plateaus starts free, the shape's uncertainty "
                       "propagated; gyroid.settling.refine, gyroid.fitting.transient_means)" if modelled else
                       "the transient is no decay (neither one nor two fit the samples: a rate table's finite "
                       "acceleration, a dead time): dropped where the pooled step response goes quiet, and a quarter "
                       "more (gyroid.settling.quiet_from)" if getattr(pl, "transient_finite", False) else
                       "pooled step response g_k from the log (gyroid.settling); drop until the transient left in "
                       "every plateau mean is below 0.1/sqrt(N) of its white stderr (N plateaus) (auto)")}


BUDGET_SOURCES = {"table_rate": ("table_rate_accuracy_ppm", "table_rate_per_ppm", "ppm"),
                  "latitude": ("latitude_accuracy_deg", "latitude_per_deg", "deg"),
                  "temperature": ("temperature_accuracy_c", "temperature_per_c", "degC")}


def uncertainty_budget(res) -> dict:
    """fit.json ``uncertainty_budget`` in the GUM's terms, per product and derived quantity: Type A (the
    statistical standard error), Type B per source (|sensitivity| × standard uncertainty, each source a
    rectangular ± half-width a, u = a/√3; sensitivities from `gyroid.fitting._type_b_sensitivity`), the
    combined standard uncertainty u_c = √(u_A² + Σ u_B²) and the expanded uncertainty U = 2 u_c (k = 2,
    ≈ 95 % for a normal distribution)."""
    given = res.type_b_inputs or {}
    sens = res.type_b_sensitivity or {}
    u = {src: given.get(opt, 0.0) / math.sqrt(3.0) for src, (opt, _, _) in BUDGET_SOURCES.items()}
    se = {**dict(zip(PRODUCT_NAMES, res.product_stderr)), **res.derived_stderr}
    rows = {}
    for q, a in se.items():
        b = {src: abs(sens.get(key, {}).get(q, 0.0)) * u[src] for src, (_, key, _) in BUDGET_SOURCES.items()}
        uc = math.sqrt(a**2 + sum(v**2 for v in b.values()))
        rows[q] = {"type_a": float(a), "type_b": b, "combined": uc, "expanded_k2": 2.0 * uc}
    return {
        "sources": {src: {"half_width": given.get(opt), "unit": unit, "standard_uncertainty": u[src],
                          "distribution": "rectangular"} for src, (opt, _, unit) in BUDGET_SOURCES.items()},
        "quantities": rows,
        "sensitivities": sens,
        "note": ("no Type B source given: combined = Type A. The data cannot reveal a table-rate scale error "
                 "(a 0.1 % error moves k·D by 0.1 %): give the table's accuracy (--table-rate-accuracy)")
        if not given else "coverage factor k = 2",
    }


def scale_factor_section(res) -> dict:
    """fit.json ``scale_factor``: the scale-factor model (linear, or the IEEE Std 1431 polynomial with its
    figures in ppm), and how the data chose it."""
    from .fitting import ieee1431_figures

    sel = dict(res.scale_factor_selection or {})
    one = len(sel.get("rate_magnitudes_dps", [])) < 2
    return {"model": sel.get("model", "linear"), "selection": sel, "ieee1431": ieee1431_figures(res),
            "note": ("one rate magnitude: a quadratic scale-factor term cannot be told from d_xy (both even in the "
                     "rate, with the same angle pattern); a plan with two or more magnitudes, e.g. "
                     "--rates-dps 10,-10,30,-30,60,-60,100,-100, separates them") if one else ""}


def fit_text(doc: dict) -> str:
    """The console summary of a fit document: products, derived angles and parameters with errors and units."""
    out = ["products:"]
    for n, v in doc["products"].items():
        out.append(f"  {n:<10} {v['value']: .9g} ± {v['stderr']:.3g}  [{v['unit']}]")
    sf = doc.get("scale_factor") or {}
    if sf.get("ieee1431"):
        f = sf["ieee1431"]
        out.append(f"scale factor (IEEE 1431, over ±{f['full_scale_dps']:g} deg/s): nonlinearity "
                   f"{f['nonlinearity_ppm']['value']:.4g} ± {f['nonlinearity_ppm']['stderr']:.2g} ppm, asymmetry "
                   f"{f['asymmetry_ppm']['value']:.4g} ± {f['asymmetry_ppm']['stderr']:.2g} ppm")
    out.append("derived:")
    for n in ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "theta0_x_deg", "mk_d", "diff_bias_at_mk_dps"):
        v = doc["derived"][n]
        out.append(f"  {n:<20} {v['value']: .6f} ± {v['stderr']:.2g}  [{v['unit']}]")
    if doc["parameters"]["k"] is None:
        out.append("parameters: not identifiable (fix one, e.g. --fix k=0.6)")
    else:
        out.append("parameters:")
        for n, v in doc["parameters"].items():
            tag = " (fixed)" if v["fixed"] else ""
            out.append(f"  {n:<5} {v['value']: .9g} ± {v['stderr']:.3g}  [{v['unit']}]{tag}")
    return "\n".join(out)


def joint_sections(out: dict, inputs) -> dict:
    """fit.json sections that the joint turntable + ring-down (+ whole-angle) fit replaces or adds."""
    params = {n: {**v, "fixed": False, "unit": u} for (n, v), u in zip(out["parameters"].items(), PARAM_UNITS)}
    return {"parameters": params,
            "parameters_note": "absolute parameters from the joint fit of the turntable products with the ring-down "
                               "records (gyroid.joint)" + (" and the whole-angle record" if len(inputs) > 1 else ""),
            "joint": {**{k: v for k, v in out.items() if k not in ("parameters", "inputs")}, "inputs": list(inputs)}}


def plateau_table(res) -> dict:
    """plateaus.csv: one row per plateau, its statistics, the model's residual and the fitted stderr."""
    pl = res.plateaus
    se = res.plateau_stderr
    files = np.array([f for f, _ in res.inputs] or ["<memory>"])
    return {
        "file": files[pl.file], "first_line": pl.first_line, "theta_deg": pl.theta_deg,
        "table_rate_dps": pl.table_rate_dps, "temperature_c": pl.temperature_c, "n": pl.n,
        "t_start_s": pl.t_start_s, "z_x_mean": pl.mean[:, 0], "z_y_mean": pl.mean[:, 1],
        "z_x_stderr": se[:, 0], "z_y_stderr": se[:, 1],
        "z_x_residual": res.residuals[:, 0], "z_y_residual": res.residuals[:, 1],
    }


# --- posterior (gyroid mcmc) --------------------------------------------------------------------

def posterior_document(post, fit, provenance: dict | None = None) -> dict:
    """The ``posterior.json`` document of a `gyroid.mcmc.Posterior` sampled around `fit`."""
    from .mcmc import REPORTED_DERIVED, stats

    def entry(k, unit):
        d = stats(post.samples[k])
        d.update(tau_steps=post.tau[k], ess=post.ess[k], unit=unit)
        return d

    params = {n: (entry(n, u) | {"prior": str(post.priors[PARAM_NAMES.index(n)])}) if post.gauge_pinned else None
              for n, u in zip(PARAM_NAMES, PARAM_UNITS)}
    lsq = {k: value(fit.derived[k], fit.derived_stderr[k], DERIVED_UNITS[k]) for k in REPORTED_DERIVED}
    lsq.update({k: value(v, e, u) for k, v, e, u in zip(PRODUCT_NAMES, fit.products, fit.product_stderr,
                                                       PRODUCT_UNITS)})
    return {
        "provenance": provenance or {},
        "parameters": params,
        "parameters_note": "sampled in SI units with the priors listed" if post.gauge_pinned else NOT_IDENTIFIABLE
        + " Or give one a proper prior, e.g. --prior k=normal(0.6,0.03).",
        "products": {k: entry(k, u) for k, u in zip(PRODUCT_NAMES, PRODUCT_UNITS)},
        "derived": {k: entry(k, DERIVED_UNITS[k]) for k in REPORTED_DERIVED},
        "statistics_note": "mean, sd, median and quantiles q2.5..q97.5 in the entry's unit; tau_steps is the "
                           "integrated autocorrelation time in sampler steps, ess the effective sample size",
        "sampler": {
            "package": "emcee", "walkers": int(post.chain.shape[1]), "steps": int(len(post.chain)),
            "sampled": list(post.names), "burn_in_steps": post.burn, "thin_steps": post.thin,
            "n_samples_kept": int(len(post.samples[PRODUCT_NAMES[0]])),
            "acceptance_fraction": float(post.acceptance_fraction.mean()),
            "acceptance_fraction_min": float(post.acceptance_fraction.min()),
            "tau_max_steps": max(t for t in post.tau.values() if t is not None),
            "ess_min": min(e for e in post.ess.values() if e is not None),
            "warnings": post.warnings, "timings_s": post.timings_s,
        },
        "noise": "profiled: plateau-mean covariance fixed at the least-squares estimate ("
                 + fit.noise["estimator"] + ")",
        "priors": {n: f"{p} [{u}]" for n, p, u in zip(PARAM_NAMES, post.priors, PARAM_UNITS)},
        "least_squares": lsq,
    }


# --- lookup tables (gyroid lut, apply-lut) ------------------------------------------------------

LUT_UNITS = {
    "temperature_c": "degC", "theta_b_deg": "deg", "theta_b_sigma_deg": "deg", "theta_b_pointwise_sigma_deg": "deg",
    "theta_mk_deg": "deg", "theta_mk_sigma_deg": "deg", "theta_mk_pointwise_sigma_deg": "deg", "residual_bias_dps": "deg/s", "residual_bias_sigma_dps": "deg/s",
    "scale_factor_per_dps": "output/(deg/s)", "raw_bias_theta0_dps": "deg/s", "extrapolated": "1 = outside the tested range",
    "bias_x_0": "output", "bias_y_0": "output", "bias_x_45": "output", "bias_y_45": "output",
}


def lut_metadata(device: str, model: dict, temperature_c, grid: dict, uncertainty: str, interp_err: dict,
                 provenance: dict, **extra) -> dict:
    """The ``metadata`` of lut.json: device, model, tested range, grid, uncertainty, interpolation error."""
    T = np.asarray(temperature_c)
    return {"device": device, "model": model, "provenance": provenance,
            "tested_range_c": (float(T.min()), float(T.max())), "uncertainty": uncertainty, "grid": grid,
            "max_linear_interpolation_error_deg": interp_err, "units": LUT_UNITS, **extra}


def lut_document(table: dict, meta: dict) -> dict:
    """lut.json: the metadata and the columns."""
    return {"provenance": meta["provenance"], "metadata": meta, "columns": table}


def apply_document(res: dict, provenance: dict) -> dict:
    """apply.json: the residual differential bias of a log that followed a table, headline the 95 % bound."""
    b = res["bins"]
    inside = b["extrapolated"] == 0
    warnings = []
    if (~inside).any():
        t = b["temperature_c"][~inside]
        lo, hi = res["tested_range_c"]
        warnings.append(f"{int((~inside).sum())} bin(s) at {t.min():.1f} .. {t.max():.1f} degC lie outside the "
                        f"table's tested range {lo:g} .. {hi:g} degC: extrapolated, not calibrated")

    def figures(sel):
        if not sel.any():
            return None
        v, se = b["residual_bias_dps"][sel], b["residual_bias_stderr_dps"][sel]
        ts = b.get("table_sigma_dps")
        ts = np.zeros_like(se) if ts is None else np.nan_to_num(np.asarray(ts, np.float64)[sel], nan=0.0)
        z = float(np.max(np.abs(v) / np.hypot(se, ts)))
        return {"max_abs_residual_bias_dps": float(np.max(np.abs(v))),
                "max_abs_z_noise": float(np.max(np.abs(v) / se)),
                "max_abs_z_noise_and_table": z, "p_max_noise_and_table": _p_of_largest(z, int(sel.sum())),
                "min_reduction_lower_95": float(np.min(b["reduction_lower_95"][sel])),
                "median_reduction_lower_95": float(np.median(b["reduction_lower_95"][sel])),
                "median_reduction_point": float(np.median(b["reduction"][sel]))}

    cal = figures(inside)
    ts = b.get("table_sigma_dps")
    limited = inside & (np.nan_to_num(np.asarray(ts, np.float64), nan=0.0) > CALIBRATION_LIMITED
                        * b["residual_bias_stderr_dps"]) if ts is not None else np.zeros_like(inside)
    if limited.any():
        t = b["temperature_c"][limited]
        ratio = float(np.max(np.asarray(ts, np.float64)[limited] / b["residual_bias_stderr_dps"][limited]))
        warnings.append(f"{int(limited.sum())} bin(s) at {t.min():.1f} .. {t.max():.1f} degC: the table's own 1 sigma of the "
                        f"residual bias is up to {ratio:.2g} times this log's noise floor there, so the residual is "
                        "limited by the calibration, not the noise (more chamber time near these temperatures "
                        "narrows it)")
    if cal is not None and cal["p_max_noise_and_table"] < APPLY_P_WARN:
        warnings.append(f"the residual bias reaches {cal['max_abs_z_noise_and_table']:.2f} times what the log's noise and "
                        f"the table's stated 1 sigma allow together (p = {cal['p_max_noise_and_table']:.2g} over "
                        f"{int(inside.sum())} bins): the table, or its lag filter, does not describe this unit here")

    return {"provenance": provenance,
            "tested_range_c": list(res["tested_range_c"]),
            "temperature_range_c": [float(b["temperature_c"].min()), float(b["temperature_c"].max())],
            "calibrated_bins": cal, "extrapolated_bins": figures(~inside),
            "calibration_limited_bins": int(limited.sum()),
            "n_bins": int(len(inside)), "n_extrapolated_bins": int((~inside).sum()),
            "earth_rate_dps": res["earth_rate_dps"],
            "definitions": {"reduction_lower_95": "|V_0| / (|V| + 2 stderr): the 95 % lower bound of the bias "
                                                  "reduction against the raw theta = 0 bias V_0",
                            "max_abs_z_noise_and_table": "max over bins of |V| / sqrt(stderr^2 + table_sigma^2), "
                                                         "table_sigma the table's own 1 sigma of the residual bias",
                            "p_max_noise_and_table": "the chance of a largest value at least that big over that "
                                                     "many independent bins; below 0.001: a WARNING",
                            "reduction_point": "|V_0| / |V|: unbounded when V is below the noise"},
            "units": {"residual_bias_dps": "deg/s", "reduction": "1", "temperature_c": "degC"},
            "warnings": warnings}


CALIBRATION_LIMITED = 2.0
"""`apply_document` warns about the calibrated bins where the table's own 1σ of the residual bias exceeds this
many times the log's noise floor: there a residual beyond 3 floors is the table's stated uncertainty, not a
fault (a 2° knee between soaks 10 °C apart: 1σ of θ_B up to 0.005°, residuals up to 6.6 floors, 2.8 with the
table's σ)."""

APPLY_P_WARN = 1e-3
"""`apply_document` warns when the largest bin's residual, against the noise and the table's σ together, has a
smaller chance than this (a nominal false-alarm rate of 0.1 % per log)."""


def _p_of_largest(z: float, n: int) -> float:
    """P(max of n independent |N(0, 1)| ≥ z) = 1 − (1 − 2Φ(−z))ⁿ."""
    from scipy.special import ndtr

    return float(-np.expm1(n * np.log1p(-2.0 * ndtr(-z)))) if n else 1.0


def apply_text(doc: dict) -> str:
    c = doc["calibrated_bins"]
    lo, hi = doc["temperature_range_c"]
    if c is None:
        return f"no bin of {lo:.1f} .. {hi:.1f} degC lies in the table's tested range: nothing calibrated to report"
    return (f"in the tested range: max |residual differential bias| {c['max_abs_residual_bias_dps']:.3g} deg/s; "
            f"bias reduction against theta = 0 at least {c['min_reduction_lower_95']:.0f}x in the worst bin and "
            f"{c['median_reduction_lower_95']:.0f}x in the median bin (95 % lower bounds)"
            + (f"; {doc['n_extrapolated_bins']} extrapolated bin(s) reported apart" if doc["n_extrapolated_bins"] else ""))


# --- noise ---------------------------------------------------------------------------------------

def noise_document(res: dict, provenance: dict) -> dict:
    """noise.json of `gyroid.noise.analyse_record`."""
    st = res["statistics"]
    return {
        "provenance": provenance,
        "record": res["record"],
        "statistics": st,
        "eq17_note": ("at theta_MK (MK_x = MK_y) Y-X is exactly (Y - X)/2, so eq. 17 with the sample sigma and rho "
                      "is an identity; its relative error measures how far the record is from theta_MK"),
        "channels": {c: {"sigma_dps": st["sigma_dps"][c], **r["coefficients"],
                         "arw_from_psd_dps_per_sqrt_hz": r["psd"]["arw_from_psd_dps_per_sqrt_hz"]}
                     for c, r in res["channels"].items()},
        "vibration": res["vibration"],
        "conventions": {"channels": "X = z_x/MK_x (reads -Omega), Y = z_y/MK_y, Y-X = (z_y - z_x)/(MK_x + MK_y), "
                                    "X+Y = (z_x + z_y)/(MK_x + MK_y)",
                        "ieee952": "sigma^2 = N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3; N read at tau = 1 s, K at 3 s",
                        "reduction": "min(sigma_x, sigma_y) / sigma_{y-x}"},
    }


def allan_table(res: dict) -> dict:
    """allan.csv: every channel's overlapping ADEV with its 68 % interval, in °/s and °/h."""
    cols = {k: [] for k in ("channel", "tau_s", "adev_dps", "lo_dps", "hi_dps", "adev_dph", "edf", "alpha")}
    for c, r in res["channels"].items():
        ad = r["allan"]
        cols["channel"] += [c] * len(ad["tau_s"])
        cols["adev_dph"] += list(3600.0 * ad["adev_dps"])
        for k in ("tau_s", "adev_dps", "lo_dps", "hi_dps", "edf", "alpha"):
            cols[k] += list(ad[k])
    return cols


def psd_table(res: dict) -> dict:
    """psd.csv: the Welch PSD of every channel [(°/s)²/Hz]."""
    first = next(iter(res["channels"].values()))["psd"]
    return {"f_hz": first["f_hz"], **{f"psd_{c}_dps2_per_hz": r["psd"]["psd"] for c, r in res["channels"].items()}}


def noise_text(doc: dict) -> str:
    st = doc["statistics"]
    f = (lambda v: f"{v:.4g}" if v is not None else "-")  # noqa: E731
    lines = [f"rho = {st['rho']:.4f}; sigma_y-x = {st['sigma_dps']['Y-X']:.6g} deg/s, eq. 17: "
             f"{st['sigma_y_minus_x_eq17_dps']:.6g}; reduction min(sx, sy)/s_y-x = {st['reduction']:.3f}",
             f"{'channel':8s} {'sigma [deg/s]':>14s} {'ARW [deg/rt-h]':>15s} {'BI [deg/h]':>13s} {'RRW [deg/h/rt-h]':>17s}"]
    upper = False
    for c, d in doc["channels"].items():
        is_upper = d["bias_instability_note"].startswith("upper")
        upper |= is_upper
        bi = ("< " if is_upper else "") + f"{d['bias_instability_dph']:.4g}"
        lines.append(f"{c:8s} {d['sigma_dps']:14.6g} {f(d['arw_deg_per_sqrt_h']):>15s} {bi:>13s} "
                     f"{f(d['rrw_deg_per_h_per_sqrt_h']):>17s}")
    if upper:
        lines.append("< : an upper bound, not a value: the ADEV still falls at the longest tau, so the record is "
                     "too short to reach the bias-instability floor")
    for r in doc["vibration"]:
        lines.append(f"vibration {r['vibration_g']:g} g @ {r['vibration_hz']:g} Hz: sigma X {r['sigma_dps']['X']:.4g}, "
                     f"Y {r['sigma_dps']['Y']:.4g}, Y-X {r['sigma_dps']['Y-X']:.4g} deg/s, rho {r['rho']:.3f}, "
                     f"reduction {r['reduction']:.2f}x")
    return "\n".join(lines)


# --- kalman --------------------------------------------------------------------------------------

def kalman_document(res: dict, provenance: dict) -> dict:
    """kalman.json of `gyroid.kalman.replay`."""
    claim = res["checks"]["removable_fraction"]
    return {
        "provenance": provenance,
        "record": {"file": res["log"], "n_samples": res["n_samples"], "blocks": len(res["time_s"]),
                   "block_s": res["block_s"], "theta_deg": res["theta_record_deg"], "theta_mk_deg": res["theta_mk_deg"],
                   "temperature_c_mean": res["temperature_c_mean"]},
        "model": res["model"],
        "tuning": {**res["tuning"]._asdict(), "source": res["tuned_by"], "state": res["state_names"],
                   "units": {"r_sum": "output^2 per sample", "q_common": "1/sqrt(s)", "q_independent": "output/sqrt(s)",
                             "beta_sd": "output/degC", "p0_sd": "output"}},
        "observability": {
            "rho_sum_diff": res["rho_sum_diff"],
            "removable_fraction": claim["claimed"] if claim["supported_by_rate_error"] else None,
            "removable_fraction_claimed": claim["claimed"],
            "note": "the sum channel measures one combination of the bias products; the differential bias is corrected "
                    "only through the drift correlation rho_sum_diff the model assumes. The claim is checked against "
                    "the record's known rate: null when the correction did not reduce the rate error",
        },
        "checks": res["checks"],
        "rate_error_rms_dps": res["rate_error_rms_dps"],
        "rate_error_note": "RMS of the rate estimate minus (table rate + Earth rate), noise included",
        "final_state": dict(zip(res["state_names"], res["x_filt"][-1])),
        "final_state_sd": dict(zip(res["state_names"], res["x_filt_sd"][-1])),
        "state_unit": "output (beta_*: output/degC)",
        "log_likelihood": res["log_likelihood"],
        "warnings": res["warnings"],
        "notes": res["notes"],
    }


def kalman_table(res: dict) -> dict:
    """kalman.csv: one row per block, states with σ, the three rate estimates and the corrections [°/s]."""
    names = res["state_names"]
    return {"time_s": res["time_s"], "theta_deg": res["theta_deg"], "temperature_c": res["temperature_c"],
            "sum_residual": res["sum_residual"], "normalized_innovation": res["normalized_innovation"],
            **{f"x_{n}": res["x_filt"][:, i] for i, n in enumerate(names)},
            **{f"sd_{n}": res["x_filt_sd"][:, i] for i, n in enumerate(names)},
            **{k: res[k] for k in ("rate_uncorrected_dps", "rate_filter_dps", "rate_smoother_dps", "correction_filter_dps",
                                   "correction_filter_sd_dps", "correction_smoother_dps", "correction_smoother_sd_dps")},
            "table_rate_dps": res["table_rate_dps"]}


def kalman_text(doc: dict) -> str:
    o, e = doc["observability"], doc["rate_error_rms_dps"]
    frac = (f"removable fraction of the differential drift {o['removable_fraction']:.3f}" if o["removable_fraction"]
            is not None else f"removable fraction NOT SUPPORTED (claimed {o['removable_fraction_claimed']:.3f})")
    return (f"rho_sum_diff = {o['rho_sum_diff']:+.3f} ({frac}); rate error RMS [deg/s]: uncorrected "
            f"{e['uncorrected']:.4g}, filter {e['filter']:.4g}, smoother {e['smoother']:.4g}; innovations: "
            f"{doc['checks']['innovations']['result']}")


# --- zero search ---------------------------------------------------------------------------------

def zero_search_document(reh: dict, provenance: dict) -> dict:
    """zero_search.json of `gyroid.zerosearch.rehearse`."""
    return {"provenance": provenance, **{k: v for k, v in reh.items() if k != "runs"},
            "searches": {p: [r.as_dict() for r in rs] for p, rs in reh["runs"].items()},
            "units": {"theta*": "deg", "v_*": "deg/s", "a_an_dps_per_rad": "deg/s per rad", "temperature_c": "degC",
                      "test_time_s": "s"}}


def zero_search_table(reh: dict) -> dict:
    """zero_search.csv: every measurement of every search."""
    rows = {k: [] for k in ("procedure", "replicate", "step", "theta_deg", "v_measured_dps", "v_true_dps")}
    for p, rs in reh["runs"].items():
        for i, r in enumerate(rs):
            for j, (t, m, v) in enumerate(zip(r.thetas_deg, r.v_measured_dps, r.v_true_dps)):
                for k, x in zip(rows, (p, i, j + 1, t, m, v)):
                    rows[k].append(x)
    return rows


def zero_search_text(doc: dict) -> str:
    lines = [f"theta_0: model {doc['theta0_model_deg']:.4f} deg, virtual device {doc['theta0_device_deg']:.4f} deg; "
             f"V_y(0) = {doc['v_y_at_0_dps']:.4g} deg/s",
             f"{'procedure':10s} {'measurements':>12s} {'max':>4s} {'test time [s]':>13s} {'|V_y| true [deg/s]':>19s} "
             f"{'reached':>8s}"]
    for p, s in doc["summary"].items():
        lines.append(f"{p:10s} {s['n_measurements_median']:12.1f} {s['n_measurements_max']:4d} "
                     f"{s['test_time_s_median']:13.1f} {s['abs_v_true_median_dps']:19.3g} {s['converged_fraction']:8.0%}")
    return "\n".join(lines)


# --- schedule, design ----------------------------------------------------------------------------

def schedule_document(r: dict, provenance: dict) -> dict:
    """schedule.json of `gyroid.schedule.schedule`."""
    doc = {"provenance": provenance,
           "solver": {"name": "casadi Opti + IPOPT (MUMPS)", "status": r["status"], "success": r["success"],
                      "iterations": r["iterations"], "wall_s": r["wall_s"], "warm_start_s": r["warm_start_s"]},
           "objective_dps2": r["objective"], "n_points": r["n"], "settings": r["settings"], "warnings": r["warnings"]}
    if r["success"]:
        doc.update(predicted_rms=r["predicted_rms"], max_slew_dps=r["max_slew_dps"],
                   theta_range_deg=[float(r["theta_deg"].min()), float(r["theta_deg"].max())])
    return doc


def schedule_text(doc: dict) -> str:
    s = doc["solver"]
    lo, hi = doc["theta_range_deg"]
    return (f"{s['status']} in {s['iterations']} IPOPT iterations, {s['wall_s']:.2f} s ({doc['n_points']} points, "
            f"{doc['settings']['scenarios']} scenario(s)); objective {doc['objective_dps2']:.4g} (deg/s)^2; "
            f"theta {lo:.4f}..{hi:.4f} deg; max slew {doc['max_slew_dps']:.3g} deg/s\n"
            "predicted RMS: " + ", ".join(f"{k} {v:.3g}" for k, v in doc["predicted_rms"].items()))


def static_schedule_document(r: dict, provenance: dict) -> dict:
    """static.json of `gyroid.schedule.static_schedule`."""
    return {"provenance": provenance, "per_temperature": r["rows"] if r["success"] else None,
            "solver": {"per_temperature": r["per_temperature_solver"], "overall": r["overall"]},
            "overall_theta_deg": r["overall"]["theta_deg"] if r["success"] else None, "settings": r["settings"],
            "units": {"theta*": "deg", "cost*": "(deg/s)^2", "temperature_c": "degC"}, "warnings": r["warnings"]}


def static_schedule_text(doc: dict) -> str:
    rows = doc["per_temperature"]
    grid = rows["temperature_c"]
    lines = [f"{'T [degC]':>9s} {'theta*':>9s} {'-theta_B':>9s} {'-theta_MK':>9s} {'cost':>10s} {'at theta_B':>11s} "
             f"{'at theta_MK':>11s}  [(deg/s)^2]"]
    step = max(1, len(grid) // 12)
    for j in list(range(0, len(grid), step)) + ([len(grid) - 1] if (len(grid) - 1) % step else []):
        lines.append(f"{grid[j]:9.2f} {rows['theta_deg'][j]:9.4f} {rows['from_theta_b_deg'][j]:+9.4f} "
                     f"{rows['from_theta_mk_deg'][j]:+9.4f} {rows['cost_dps2'][j]:10.4g} "
                     f"{rows['cost_at_theta_b_dps2'][j]:11.4g} {rows['cost_at_theta_mk_dps2'][j]:11.4g}")
    lines.append(f"one angle for the whole profile (time-weighted): {doc['overall_theta_deg']:.4f} deg")
    return "\n".join(lines)


def design_document(r: dict, provenance: dict) -> dict:
    """design.json of `gyroid.design.design`."""
    doc = {"provenance": provenance, "target": r["target"], "criterion": r["criterion_name"], "budget_s": r["budget_s"],
           "settle_s": r["settle_s"], "nominal": r["nominal"], "noise": r["noise"], "earth_rate_dps": r["earth_rate_dps"],
           "solver": {k: r[k] for k in ("success", "status", "rounds", "wall_s")},
           "noise_note": "'predicted' is the optimiser's white-noise criterion; 'predicted_with_fitted_noise' is the "
                         "designed plan's error under the nominal's full noise model (flicker and random walk "
                         "included), what gyroid fit reports on it"}
    if r["success"]:
        doc.update(predicted=r["predicted"], improvement=r["improvement"], plan=r["plan"], total_s=r["total_s"],
                   improvement_note="ratio of the predicted variance (theta_b, lut, A) or of the generalised variance "
                                    "(D: det ratio) of the comparison plan to the designed plan, at equal total time",
                   units={"predicted": "deg^2 (theta_b, lut) or product units^2", "dwell_s": "s", "theta_deg": "deg",
                          "table_rate_dps": "deg/s"})
        if "predicted_sd_theta_b_deg" in r:
            doc["predicted_sd_theta_b_deg"] = r["predicted_sd_theta_b_deg"]
        if "predicted_with_fitted_noise" in r:
            doc["predicted_with_fitted_noise"] = r["predicted_with_fitted_noise"]
        if "thermal_lag" in r:
            doc["thermal_lag"] = r["thermal_lag"]
    return doc


def design_text(doc: dict) -> str:
    s = doc["solver"]
    lines = [f"{s['status']} ({', '.join(str(x['candidates']) + ' candidates' for x in s['rounds'])}); "
             f"{len(doc['plan']['dwell_s'])} plateaus, {doc['total_s']:.1f} s of {doc['budget_s']:g} s"]
    imp = doc["improvement"]
    if doc["target"] == "theta_b":
        sd = doc["predicted_sd_theta_b_deg"]
        lines.append(f"predicted sd(theta_B): designed {sd['designed']:.3g} deg, uniform 4.5 deg plan "
                     f"{sd['uniform_4.5deg']:.3g}, two-angle plan {sd['two_angle_0_45']:.3g} (variance ratios "
                     f"{imp['uniform_4.5deg']:.2f}x, {imp['two_angle_0_45']:.2f}x)")
        fn = doc.get("predicted_with_fitted_noise")
        if fn:
            lines.append(f"with the fitted noise model (drift included) the designed plan gives sd(theta_B) "
                         f"{fn['theta_b_sd_deg']:.3g} deg ({fn['theta_b_sd_deg'] / fn['theta_b_sd_white_only_deg']:.2f}x "
                         f"the white-noise figure)")
    elif doc["target"] == "products":
        lines.append(f"improvement over the uniform plan {imp['uniform_4.5deg']:.3g}x, over the two-angle plan "
                     f"{imp['two_angle_0_45']:.3g}x")
    else:
        lines.append(f"predicted mean variance of theta_B(T) + theta_MK(T) over the table: "
                     f"{doc['predicted']['designed']:.3g} deg^2"
                     + (f"; {imp['thermal_plateaus_default']:.2f}x below synth thermal's default plateaus at equal time"
                        if imp else ""))
        lag = doc.get("thermal_lag")
        if lag:
            ra = lag["ramp_alternative"]
            lines.append(f"thermal lag {lag['tau_s']:g} s: each soak needs {lag['soak_needed_s']:.0f} s for the resonator to "
                         f"come within {lag['epsilon_c']:.2g} degC of the chamber after a {lag['largest_step_c']:g} degC step"
                         + (f" (raised from {lag['soak_given_s']:g} s)" if "soak_given_s" in lag else "")
                         + f"; or, for the same predicted error, two ramps at {ra['rate_c_per_min']:.2g} degC/min with the lag fitted "
                           f"({ra['duration_s'] / 3600:.1f} h, the resonator {ra['lag_offset_c']:.2g} degC behind, "
                           f"predicted {ra['criterion_deg2']:.3g} deg^2, tau_th to {ra['tau_th_stderr_s']:.2g} s"
                           + ("" if ra["meets_soak_plan"] else "; even the slowest ramp does not reach the soak plan's figure")
                           + ")")
    return "\n".join(lines)

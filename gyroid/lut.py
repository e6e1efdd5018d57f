"""Temperature → wave-angle lookup tables for firmware, the two-angle method, and applying a table.

Table columns (one row per temperature T [°C]):

- ``theta_b_deg``, ``theta_b_sigma_deg``: zero-differential-bias angle θ_B(T) (seed eq. 14) and
  its 1σ as a simultaneous band: the table lies within 3 of it at every tested row, θ_B and θ_MK together, with
  99.73 % probability (`simultaneous_band`); ``theta_b_pointwise_sigma_deg``: the pointwise 1σ (delta method
  through the temperature model), for an error budget at one temperature;
- ``theta_mk_deg``, ``theta_mk_sigma_deg``, ``theta_mk_pointwise_sigma_deg``: equal-scale-factor angle θ_MK(T);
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

from dataclasses import dataclass, field

import math

import numpy as np

from ._jax import jnp
from .fitting import FitResult, delta_on_grid, on_temperature_grid
from .model import biases, scale_factors, theta_b_from_biases_deg
from .errors import InputError, OptionError
from .params import PARAM_NAMES
from .reduction import Plateaus


MAX_TABLE_ROWS = 100_000


def check_grid(t_min: float, t_max: float, t_step: float) -> int:
    """The number of table rows of the grid t_min, t_min + t_step, …, t_max [°C]; `OptionError` if unusable."""
    for name, v in (("t_min", t_min), ("t_max", t_max), ("t_step", t_step)):
        if not np.isfinite(v):
            raise OptionError(name, f"must be a finite temperature, got {v}")
    if not t_max > t_min:
        raise OptionError("t_max", f"must be above t_min ({t_max:g} <= {t_min:g})")
    if not t_step > 0:
        raise OptionError("t_step", "must be > 0")
    n = int(round((t_max - t_min) / t_step)) + 1
    if n > MAX_TABLE_ROWS:
        raise OptionError("t_step", f"{t_step:g} degC makes {n} rows; the limit is {MAX_TABLE_ROWS}")
    return n


@dataclass(frozen=True)
class LookupTable:
    """A firmware table and what stands behind it (`build`, `build_two_angle`).

    ``columns``: the table (module docstring), one row per grid temperature; ``interpolation_error_deg``:
    the largest linear-interpolation error of the angle columns against the model; ``estimates``:
    per-temperature fits for the figure; ``two_angle_deg``: θ_B(T) of the paper's method on the same data.
    """

    columns: dict
    interpolation_error_deg: dict
    uncertainty: str
    model_description: str
    tested_range_c: tuple[float, float]
    extra_metadata: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    estimates: dict | None = None
    two_angle_deg: np.ndarray | None = None
    checks: tuple = ()          # the table's own adequacy checks (`interpolation_check`)

    def summary(self) -> str:
        c = self.columns
        inside = c["extrapolated"] == 0
        lo, hi = self.tested_range_c
        if not inside.any():
            return (f"no row of the table lies in the tested {lo:.1f} .. {hi:.1f} degC: every row is extrapolated "
                    "(use a finer --t-step)")
        th = c["theta_b_deg"][inside]
        lines = [f"theta_B(T): {np.nanmin(th):.4f} .. {np.nanmax(th):.4f} deg over the tested {lo:.1f} .. {hi:.1f} degC "
                 f"(max 1 sigma {np.nanmax(c['theta_b_sigma_deg'][inside]):.2g} deg"
                 + (f", a simultaneous band: the pointwise 1 sigma times {band['factor']:.3g}"
                    if (band := self.extra_metadata.get("band")) else "") + ")"]
        err = self.interpolation_error_deg
        lines.append("max linear-interpolation error: " + ", ".join(f"{k} {v:.2g} deg" for k, v in err.items()))
        d = self.extra_metadata.get("two_angle") or {}
        if d.get("max_abs_difference_from_model_deg_in_tested_range") is not None:
            lines.append(f"two-angle method (eq. 20) differs from the full model by up to "
                         f"{d['max_abs_difference_from_model_deg_in_tested_range']:.3g} deg")
        return "\n".join(lines)

    def plot(self):
        """θ_B(T), θ_MK(T) with their bands, the per-temperature estimates and the two-angle method."""
        from .plots import lut_figure

        return lut_figure(self.columns, self.estimates, self.two_angle_deg)


AUTO_STEPS_C = (1.0, 0.5, 0.25, 0.2, 0.1, 0.05)
"""The table steps [°C] that ``t_step=None`` (the default of `build` and ``gyroid lut``) tries, coarsest first."""


def build(res: FitResult, t_min: float = -40.0, t_max: float = 85.0, t_step: float | None = None,
          posterior_coefficients: np.ndarray | None = None, max_sigma_deg: float = 0.01) -> LookupTable:
    """The lookup table of a temperature-model fit: ``gyroid.build_lut(gyroid.fit(log, …))``.

    Grid t_min … t_max step t_step [°C]; by default (None) the coarsest of `AUTO_STEPS_C` at which firmware's
    linear interpolation between rows stays within the table's own 1σ everywhere in the tested range
    (`interpolation_check`): 1 °C on smooth laws, finer where a knee bends the angles (a 1° step in θ_B over
    3 °C is off by 0.01° between whole degrees, 30 noise floors of residual bias on a held-out ramp). The 1σ
    columns come from the delta method through the temperature model, or from `posterior_coefficients`
    (K, 6, n_basis) of a `gyroid mcmc` run. `max_sigma_deg`: the largest error a row may have
    (`interpolation_check`, `refusal`).
    """
    check_grid(t_min, t_max, t_step or AUTO_STEPS_C[0])
    pl = res.plateaus
    lo, hi = float(pl.temperature_c.min()), float(pl.temperature_c.max())
    if t_max < lo - 1e-9 or t_min > hi + 1e-9:
        raise OptionError("t_min", f"the table grid {t_min:g} .. {t_max:g} degC misses the tested temperatures "
                                   f"{lo:g} .. {hi:g} degC")
    curve = model_curve(res)
    steps = [t_step] if t_step else [v for v in AUTO_STEPS_C
                                     if v == AUTO_STEPS_C[0] or int(round((t_max - t_min) / v)) + 1 <= MAX_TABLE_ROWS]
    while steps:
        step = steps.pop(0)
        table = build_table(res, pl, t_min, t_max, step)
        uncertainty = "delta method through the temperature model"
        if posterior_coefficients is not None:
            table["theta_b_sigma_deg"], table["theta_mk_sigma_deg"] = posterior_sigmas(
                res.temperature_model, posterior_coefficients, table["temperature_c"])
            uncertainty = f"posterior: half the 16-84 % interval of {len(posterior_coefficients)} samples"
        errors = interpolation_errors(table, curve, per_interval=16 if step >= 0.5 else 4)
        ratio = interpolation_check(table, errors, max_sigma_deg).statistic
        if ratio is None or ratio <= 1.0:
            break
        # the error falls as the step squared: go straight to the coarsest step that should do, then one by one
        need = step / math.sqrt(ratio) / 1.1
        steps = [v for v in steps if v <= need] or steps[-1:]
    err = {c: float(e.max()) for c, e in errors.items()}
    checks = (interpolation_check(table, errors, max_sigma_deg),)
    band = simultaneous_band(res, table)
    fixed = {n: v for n, v in zip(PARAM_NAMES, res.spec.fixed) if v is not None}
    source = res.inputs[0][0] if res.inputs else "<log>"
    est = temperature_estimates(pl, fixed, res.latitude_deg, source)
    tm = res.temperature_model
    deg2 = 4 if tm.is_spline else min(2 * max(tm.degree, 1), 8)  # each bias is a product of two parameters
    inside = table["extrapolated"] == 0
    notes, two, two_doc = [], None, None
    try:
        two = two_angle(pl, res.earth_rate_dps, deg2, table["temperature_c"])["theta_b_deg"]
        two_doc = {"degree": deg2, "max_abs_difference_from_model_deg_in_tested_range":
                   float(np.max(np.abs(two - table["theta_b_deg"])[inside])) if inside.any() else None}
    except ValueError as e:
        notes.append(f"two-angle method skipped: {e}")
    return LookupTable(table, err, uncertainty, tm.describe(),
                       (float(pl.temperature_c.min()), float(pl.temperature_c.max())),
                       {"two_angle": two_doc, "thermal_lag": dict(res.thermal_lag or {}), "band": band}, tuple(notes),
                       est, two, checks)


BAND_COLUMNS = ("theta_b", "theta_mk")
"""The angle columns whose 1σ `simultaneous_band` states for the whole tested range at once."""


def simultaneous_band(res: FitResult, table: dict) -> dict:
    """Widen the angle columns' 1σ so that ±3σ holds θ_B(T) and θ_MK(T) together at every tested row with 99.73 %
    probability (`gyroid.fitting.BAND_LEVEL`), as ±3σ holds one value: each 1σ times c/3, c the simultaneous
    critical value of the two curves over the tested rows under the fit's covariance (`band_on_grid`; about 3.8 for
    a cubic, where the rows hold 20 coefficients). A pointwise 1σ leaves some row of a right table beyond 3σ on
    2–5 % of logs (measured: 2 of 100 ideal chamber logs, up to 4.1σ). The pointwise 1σ stays in the
    ``*_pointwise_sigma_deg`` columns (for an error budget at one temperature); ``residual_bias_sigma_dps`` stays
    pointwise (`apply_table` takes the largest bin itself). Changes `table` in place; returns lut.json's ``band``."""
    from .fitting import BAND_LEVEL, band_on_grid

    inside = table["extrapolated"] == 0
    c = band_on_grid(res, table["temperature_c"][inside]) if inside.any() else math.nan
    factor = max(c / 3.0, 1.0) if math.isfinite(c) else 1.0
    cols = list(table.items())
    table.clear()
    for k, v in cols:                                  # each pointwise column beside its band's
        if k in {f"{q}_sigma_deg" for q in BAND_COLUMNS}:
            table[k] = np.asarray(v, dtype=np.float64) * factor
            table[k.replace("_sigma_deg", "_pointwise_sigma_deg")] = np.asarray(v, dtype=np.float64)
        else:
            table[k] = v
    return {"level": BAND_LEVEL, "critical_value": c, "factor": factor, "rows": int(inside.sum()),
            "meaning": "theta_b_sigma_deg and theta_mk_sigma_deg are the pointwise 1 sigma times factor = c/3: "
                       "the table lies within 3 of them at every tested row, both angles together, with probability "
                       "level; *_pointwise_sigma_deg hold the pointwise 1 sigma"}


def build_two_angle(pl: Plateaus, latitude_deg: float | None, temperature_model: str = "poly:4",
                    t_min: float = -40.0, t_max: float = 85.0, t_step: float = 1.0,
                    source: str = "<log>") -> LookupTable:
    """θ_B(T) by the two-angle method alone (seed eq. 20), for logs at rest (no table rates).

    θ_MK and the scale factors are not identifiable at rest: those columns are NaN.
    """
    from .constants import earth_rate_dps
    from .temperature import SPLINE_KINDS, parse_temperature_model

    check_grid(t_min, t_max, t_step)
    sel, degree, *_ = parse_temperature_model(temperature_model)
    if sel in SPLINE_KINDS:
        raise OptionError("temperature_model", "logs at rest use the two-angle method: give poly:DEGREE")
    degree = 4 if degree is None else degree
    omega_e = 0.0 if latitude_deg is None else earth_rate_dps(latitude_deg)
    try:
        table = two_angle_table(pl, omega_e, degree, t_min, t_max, t_step)
    except ValueError as err:
        raise InputError(source, None, str(err)) from None
    err = interpolation_error(table, lambda T: {"theta_b_deg": two_angle(pl, omega_e, degree, T)["theta_b_deg"]})
    extra = {"systematic": "at rest, B_y(0) and B_x(45) include the Earth-rate term MK * Omega_E sin(phi), which "
                           "static data cannot separate (about 1e-3 deg of theta_B for the paper preset at 50.45 deg); "
                           "it is not in the 1-sigma"}
    return LookupTable(table, err, "delta method through eq. 20 (residual-scaled bias covariance)",
                       f"two-angle method (eq. 20), bias polynomials of degree {degree}",
                       (float(pl.temperature_c.min()), float(pl.temperature_c.max())), extra)


def build_with_population(est: dict, population: dict, t_min: float = -40.0, t_max: float = 85.0,
                          t_step: float = 1.0, source: str = "<log>") -> tuple[LookupTable, list]:
    """The table of a unit from its per-temperature estimates `est` (`temperature_estimates`, e.g. of a short
    chamber plan) with the fleet's population model (`gyroid.population.fit_population`, population.json) as
    prior: each column of `ESTIMATE_COLUMNS` is the population curve conditioned on the unit's estimates
    (`gyroid.population.CurveModel.condition`), its 1σ the posterior's (prior plus data, the nugget included).
    ``residual_bias_sigma_dps`` is |∂B_diff/∂θ|·σ(θ_B), the slope interpolated between the unit's temperatures.
    ``extrapolated`` marks rows outside the population's tested range. Estimates that are not finite (a
    temperature whose fit failed) are left out; a grid that misses the population's range is an `OptionError`.

    Returns the table and the adequacy checks: ``population_conflict``, whether the unit's estimates are a
    plausible draw from the population (χ² of each quantity, Bonferroni over the quantities, refused below
    `gyroid.population.CONFLICT_ALPHA`)."""
    from .adequacy import Check
    from .population import CONFLICT_ALPHA

    check_grid(t_min, t_max, t_step)
    models = population["models"]
    lo, hi = models["theta_b_deg"].tested_range_c
    if t_max < lo - 1e-9 or t_min > hi + 1e-9:
        raise OptionError("t_min", f"the table grid {t_min:g} .. {t_max:g} degC misses the population's tested "
                                   f"temperatures {lo:g} .. {hi:g} degC")
    T = t_min + t_step * np.arange(int(round((t_max - t_min) / t_step)) + 1)
    Te_all = np.asarray(est["temperature_c"], dtype=np.float64)
    cols, worst, used = {"temperature_c": T}, (None, 1.0, None), {}
    for q in ESTIMATE_COLUMNS:
        y, s = np.asarray(est[q], dtype=np.float64), np.asarray(est[sigma_column(q)], dtype=np.float64)
        ok = np.isfinite(Te_all) & np.isfinite(y) & np.isfinite(s) & (s > 0)    # a cluster whose fit failed: out
        if not ok.any():
            raise InputError(source, None, f"no temperature of the log gives a finite {q} estimate: nothing to "
                                           "condition the population prior on")
        used[q] = (Te_all[ok], y[ok], s[ok])
        c = models[q].condition(*used[q], T)
        cols[q], cols[sigma_column(q)] = c["value"], c["sigma"]
        if c["p_value"] is not None and c["p_value"] < worst[1]:
            worst = (q, c["p_value"], c["chi2"])
    Te = used["theta_b_deg"][0]
    sl = np.asarray(est["bias_slope_dps_per_deg"], dtype=np.float64)
    ok = np.isfinite(Te_all) & np.isfinite(sl)
    slope = np.interp(T, Te_all[ok], sl[ok]) if ok.any() else np.full(len(T), np.inf)
    cols["residual_bias_dps"] = np.zeros(len(T))
    cols["residual_bias_sigma_dps"] = np.abs(slope) * cols["theta_b_sigma_deg"]
    cols["extrapolated"] = ((T < lo - 1e-9) | (T > hi + 1e-9)).astype(int)
    order = ["temperature_c", "theta_b_deg", "theta_b_sigma_deg", "theta_mk_deg", "theta_mk_sigma_deg",
             "residual_bias_dps", "residual_bias_sigma_dps", "scale_factor_per_dps", "scale_factor_sigma_per_dps",
             "raw_bias_theta0_dps", "raw_bias_theta0_sigma_dps", "extrapolated"]
    cols = {k: cols[k] for k in order}
    nq = len(ESTIMATE_COLUMNS)
    q, p, chi2 = worst
    p_all = min(1.0, p * nq)
    check = Check("population_conflict", "fail" if p_all < CONFLICT_ALPHA else "pass", chi2, p_all,
                  f"{len(Te)} temperature(s); least plausible: {q} (chi2 = {chi2:.3g}, p = {p:.2g} before the "
                  f"Bonferroni factor {nq})" if q else f"{len(Te)} temperature(s)",
                  "this unit is not like the fleet the population model was built from: calibrate it without the "
                  "prior (a full chamber plan), and check it for a fault")
    def curve(Tg):
        return {k: models[k].condition(*used[k], Tg)["value"] for k in ("theta_b_deg", "theta_mk_deg")}

    err = interpolation_error(cols, curve)
    desc = "; ".join(f"{k}: Legendre degree {models[k].degree}, nugget {models[k].nugget:.3g}" for k in ESTIMATE_COLUMNS)
    n_units = models["theta_b_deg"].n_units
    tab = LookupTable(cols, err, f"population prior ({n_units} units, random-effects REML) conditioned on this unit's "
                                 f"{len(Te)} per-temperature fits", f"population model: {desc}", (lo, hi),
                      {"population_prior": {"path": population.get("_path"), "units": n_units,
                                            "unit_temperatures_c": Te.tolist(), "temperatures_used_c": {k: u[0].tolist() for k, u in used.items()},
                                            "conflict": check.as_dict()}}, (), est, None)
    return tab, [check]


REFUSING_CHECKS = ("temperature_structure", "heating_cooling", "temperature_coverage", "population_conflict",
                   "interpolation", "thermal_lag_identifiable")
"""Adequacy checks whose failure refuses the table: the temperature model (or the lag) does not follow the
data, so the table's 1σ understates its error where the structure lies. (Checks on the noise model, like
``time_order``, mark the table but do not refuse it.)"""


def refusal(table: dict, max_sigma_deg: float, adequacy=()) -> str | None:
    """Why a table must not reach firmware, or None: a failed check of `REFUSING_CHECKS` (among the
    `gyroid.adequacy.Check`s `adequacy`), a 1σ of θ_B or θ_MK that is not a positive number (an indefinite
    covariance: `gyroid.fitting.delta_on_grid`), or above `max_sigma_deg` [°], anywhere in the tested range
    (rows not extrapolated)."""
    for c in adequacy:
        if c.name in REFUSING_CHECKS and c.result == "fail":
            if c.name in ("temperature_coverage", "population_conflict", "interpolation", "thermal_lag_identifiable"):
                return f"adequacy check {c.name} failed ({c.detail}): {c.advice}"
            return (f"adequacy check {c.name} failed ({c.detail}): the temperature model does not follow the data, so "
                    "the 1 sigma understates the table's error there; log more temperatures (or slower ramps) where "
                    "the structure lies, or soak longer if heating and cooling disagree")
    inside = table["extrapolated"] == 0
    for col in ("theta_b_sigma_deg", "theta_mk_sigma_deg"):
        s = np.asarray(table[col])[inside]
        if s.size and np.all(np.isnan(s)):
            continue
        bad = ~(s > 0.0)
        if bad.any():
            T = np.asarray(table["temperature_c"])[inside][bad]
            return (f"{col.replace('_sigma_deg', '')} has no positive 1 sigma at {T.min():g} .. {T.max():g} degC "
                    f"({int(bad.sum())} rows): the fit's covariance is not positive definite there (columns of the "
                    f"temperature model all but collinear), so no band can be stated; try --temperature-model with a "
                    f"smaller model")
        bad = ~(s <= max_sigma_deg)
        if bad.any():
            T = np.asarray(table["temperature_c"])[inside][bad]
            return (f"{col.replace('_sigma_deg', '')} has 1 sigma up to {np.nanmax(s):.3g} deg at {T.min():g} .. "
                    f"{T.max():g} degC, above --max-sigma-deg {max_sigma_deg:g}: log more data there (longer soaks, "
                    f"slower ramps, more legs) or a model the data can support")
    return None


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


def _angles(c, rows):
    from .model import derived, products
    from .params import Params

    d = derived(products(Params(*(c @ rows.T))))
    return jnp.stack([d["theta_b_deg"], d["theta_mk_deg"]])


def posterior_sigmas(model, coef_samples: np.ndarray, T) -> tuple[np.ndarray, np.ndarray]:
    """1σ of θ_B(T) and θ_MK(T): half the 16–84 % interval of the posterior coefficient samples."""
    from ._jax import jax, on_device

    rows = on_device(model.basis(np.asarray(T, dtype=np.float64)))
    a = np.asarray(jax.jit(jax.vmap(lambda c: _angles(c, rows)))(on_device(coef_samples)))
    q16, q84 = np.percentile(a, [16, 84], axis=0)
    return 0.5 * (q84[0] - q16[0]), 0.5 * (q84[1] - q16[1])


def interpolation_errors(table: dict, curve, per_interval: int = 16) -> dict:
    """Per grid interval, the largest |linear interpolation of the table − the curve it tabulates| [°],
    {column: (len(T) − 1,)}. `curve(T)` returns {column: values} for the angle columns; evaluated on
    `per_interval` points inside every interval, so the bound is computed, not estimated."""
    T = table["temperature_c"]
    if len(T) < 2:
        return {}
    fine = np.linspace(T[0], T[-1], (len(T) - 1) * per_interval + 1)
    ref = curve(fine)
    out = {}
    for c, v in ref.items():
        e = np.abs(np.interp(fine, T, table[c]) - v)
        out[c] = np.maximum(e[:-1].reshape(len(T) - 1, per_interval).max(axis=1), e[per_interval::per_interval])
    return out


def interpolation_error(table: dict, curve, per_interval: int = 16) -> dict:
    """Maximum |linear interpolation of the table − the curve it tabulates| between grid points [°]."""
    return {c: float(e.max()) for c, e in interpolation_errors(table, curve, per_interval).items()}


def interpolation_check(table: dict, errors: dict, max_sigma_deg: float = 0.01):
    """Is the table's grid fine enough? Firmware interpolates linearly between rows. The check fails (and
    refuses the table) when in some interval of the tested range that interpolation is off by more than
    `max_sigma_deg`, the error the table may have at all (a knee of 2° in θ_B over 3 °C left 0.04° between
    whole degrees: 61 noise floors of residual bias on a held-out ramp). Below that it passes and says by how
    much the error exceeds the table's own 1σ at the interval's ends, and which step would bring it within
    (the error falls as the step squared); the error itself is stated in lut.json and lut.h. On 100 ideal
    chamber logs it is 2σ (about 3e−5°) at 1 °C steps, on 2 700-plateau soak logs 3σ (1e−4°): harmless, the
    held-out ramps stayed within their floors. Returns a `gyroid.adequacy.Check` (``interpolation``, its
    statistic the largest error over the 1σ; untested for a grid of one row)."""
    from .adequacy import Check

    T = np.asarray(table["temperature_c"], dtype=np.float64)
    inside = np.asarray(table["extrapolated"]) == 0
    both = inside[:-1] & inside[1:]
    worst = (0.0, None, None, None)
    for col, e in errors.items():
        s = np.asarray(table[col.replace("_deg", "_sigma_deg")], dtype=np.float64)
        sig = np.minimum(s[:-1], s[1:])
        ok = both & np.isfinite(sig) & (sig > 0)
        if ok.any():
            r = np.where(ok, e / np.where(ok, sig, 1.0), 0.0)
            i = int(np.argmax(r))
            if r[i] > worst[0]:
                worst = (float(r[i]), col, float(T[i]), float(e[i]))
    if worst[1] is None:
        return Check("interpolation", "untested", None, None, "no interval of the grid lies in the tested range")
    ratio, col, t0, err = worst
    largest = max(float(np.max(np.where(both, e, 0.0))) for e in errors.values())
    step = float(T[1] - T[0])
    detail = (f"linear interpolation between rows is off by up to {err:.2g} deg in {col.replace('_deg', '')} "
              f"({t0:g} .. {t0 + step:g} degC), {ratio:.2g} x the table's 1 sigma there")
    if ratio <= 1.0:
        return Check("interpolation", "pass", ratio, None, detail)
    shrink = max(ratio if largest <= max_sigma_deg else largest / max_sigma_deg, 1.0)
    need = step / math.sqrt(shrink) / 1.1
    nice = max((v for v in (1.0, 0.5, 0.25, 0.2, 0.1, 0.05, 0.025, 0.01) if v <= need), default=0.01)
    if largest <= max_sigma_deg:        # stated (lut.json, lut.h) and within what a row may be off: a note
        return Check("interpolation", "pass", ratio, None,
                     detail + f"; --t-step {nice:g} would bring it within the 1 sigma")
    return Check("interpolation", "fail", ratio, None,
                 detail + f"; up to {largest:.2g} deg, above --max-sigma-deg {max_sigma_deg:g}",
                 f"the grid is too coarse for this table: use --t-step {nice:g} (the error falls as the step squared)")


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


def _cf(v: float) -> str:
    """A C float literal (always with a decimal point or an exponent)."""
    t = f"{float(v):.7g}"
    return (t if any(c in t for c in ".e") else t + ".0") + "f"


def _lag_lines(meta: dict, name: str, up: str) -> list[str]:
    """The thermal-lag filter firmware applies before the lookup (`gyroid.thermal.firmware_filter`), if any."""
    f = (meta.get("thermal_lag") or {}).get("filter")
    if not f:
        return [f"/* No thermal lag: look the table up with the sensor temperature itself. */", ""]
    if f.get("alpha2") is not None:
        return [
            f"/* Thermal lag: the table is indexed by the RESONATOR temperature, two first-order lags (tau1 =",
            f" * {f['tau1_s']:.6g} s, tau2 = {f['tau2_s']:.6g} s) of the sensor reading. Filter every reading at "
            f"{f['sample_rate_hz']:g} Hz",
            " * before the lookup: u[k] = y[k] = mean(x[0..k]) for the first START_READINGS readings (a soaked",
            " * start), then u[k] = u[k-1] + ALPHA * (x[k] - u[k-1]) and y[k] = y[k-1] + ALPHA2 * (u[k] - y[k-1]).",
            " * Start with state[0] = state[1] = 0 and *count = 0. The states are doubles: in float the tiny steps",
            " * are lost against the states' rounding. */",
            f"#define {up}_LAG_TAU_S ({float(f['tau_s']):.9g})",
            f"#define {up}_LAG_TAU1_S ({float(f['tau1_s']):.9g})",
            f"#define {up}_LAG_TAU2_S ({float(f['tau2_s']):.9g})",
            f"#define {up}_LAG_RATE_HZ ({float(f['sample_rate_hz']):.9g})",
            f"#define {up}_LAG_ALPHA ({float(f['alpha']):.12g})",
            f"#define {up}_LAG_ALPHA2 ({float(f['alpha2']):.12g})",
            f"#define {up}_LAG_START_READINGS ({int(f.get('start_readings', 1))}u)",
            f"static inline float {name}_filter(double state[2], unsigned *count, float t_c)",
            "{",
            f"    if (*count < {up}_LAG_START_READINGS) {{",
            "        *count += 1u;",
            "        state[0] += ((double)t_c - state[0]) / (double)*count;",
            "        state[1] = state[0];",
            "    } else {",
            f"        state[0] += {up}_LAG_ALPHA * ((double)t_c - state[0]);",
            f"        state[1] += {up}_LAG_ALPHA2 * (state[0] - state[1]);",
            "    }",
            "    return (float)state[1];",
            "}",
            "",
        ]
    return [
        f"/* Thermal lag: the table is indexed by the RESONATOR temperature, a first-order lag (tau_th =",
        f" * {f['tau_s']:.6g} s) of the sensor reading. Filter every reading at {f['sample_rate_hz']:g} Hz before the",
        " * lookup: y[k] = mean(x[0..k]) for the first START_READINGS readings (a soaked start: one reading's",
        " * noise would stay in y for about tau_th), then y[k] = y[k-1] + ALPHA * (x[k] - y[k-1]). Start with",
        " * *count = 0. The state is a double: in float the tiny steps ALPHA * (x - y) are lost against the",
        " * state's rounding. */",
        f"#define {up}_LAG_TAU_S ({float(f['tau_s']):.9g})",
        f"#define {up}_LAG_RATE_HZ ({float(f['sample_rate_hz']):.9g})",
        f"#define {up}_LAG_ALPHA ({float(f['alpha']):.12g})",
        f"#define {up}_LAG_START_READINGS ({int(f.get('start_readings', 1))}u)",
        f"static inline float {name}_filter(double *state, unsigned *count, float t_c)",
        "{",
        f"    if (*count < {up}_LAG_START_READINGS) {{",
        "        *count += 1u;",
        "        *state += ((double)t_c - *state) / (double)*count;",
        "    } else {",
        f"        *state += {up}_LAG_ALPHA * ((double)t_c - *state);",
        "    }",
        "    return (float)*state;",
        "}",
        "",
    ]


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
        f"/* {name}.h: temperature -> wave-angle lookup table, generated by gyroid {meta['provenance']['gyroid_version']}",
        f" * on {meta['provenance']['created_utc']} from "
        f"{', '.join(s['path'] for s in meta['provenance']['inputs'])}.",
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
        *_lag_lines(meta, name, up),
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


ESTIMATE_COLUMNS = ("theta_b_deg", "theta_mk_deg", "scale_factor_per_dps", "raw_bias_theta0_dps")
"""The quantities of `temperature_estimates`, each with a ``_sigma`` column: the table's firmware columns."""


def temperature_estimates(pl: Plateaus, fixed: dict, latitude_deg, source: str = "<log>") -> dict:
    """θ_B, θ_MK, the scale factor at θ_B and the raw θ = 0 bias, fitted separately at each tested temperature
    (constant model per cluster of plateau temperatures, `gyroid.temperature.temperature_clusters`), with 1σ
    (columns ``theta_b_deg``, ``theta_b_sigma_deg``, …, `ESTIMATE_COLUMNS`). Also per cluster: ``kept_s``, the
    averaging time of its plateaus [s], and ``bias_slope_dps_per_deg``, ∂/∂θ of the differential bias at θ_B.
    These are what a population model is built from (`gyroid.population.fit_curve_model`).

    Clusters that cannot identify the model (too few angles or rates) are skipped.
    """
    from .errors import InputError
    from .fitting import fit_turntable
    from .temperature import temperature_clusters
    from .reduction import subset

    labels = temperature_clusters(pl.temperature_c)
    keys = ("temperature_c", "kept_s", "bias_slope_dps_per_deg",
            *(k for c in ESTIMATE_COLUMNS for k in (c, sigma_column(c))))
    out = {k: [] for k in keys}
    for c in np.unique(labels):
        sub = subset(pl, labels == c)
        try:
            r = fit_turntable(sub, fixed, latitude_deg=latitude_deg, excess_noise=False, source=source)
        except InputError:
            continue
        T = float(sub.temperature_c.mean())
        tb = r.derived["theta_b_deg"]
        h = 0.5
        (v, se) = delta_on_grid(r, [T, T, T], _bias_at_angle, np.array([tb, tb - h, tb + h])[:, None])
        out["temperature_c"].append(T)
        out["kept_s"].append(float(np.sum(sub.kept_s)))
        out["bias_slope_dps_per_deg"].append(float((v[2, 0] - v[1, 0]) / (2 * h)))
        vals = {"theta_b_deg": (tb, r.derived_stderr["theta_b_deg"]),
                "theta_mk_deg": (r.derived["theta_mk_deg"], r.derived_stderr["theta_mk_deg"]),
                "scale_factor_per_dps": (float(v[0, 1]), float(se[0, 1])),
                "raw_bias_theta0_dps": (r.derived["v_y_0_dps"], r.derived_stderr["v_y_0_dps"])}
        for k, (val, err) in vals.items():
            out[k].append(float(val))
            out[sigma_column(k)].append(float(err))
    return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


def sigma_column(column: str) -> str:
    """The 1σ column of a table column: ``theta_b_deg`` → ``theta_b_sigma_deg``, ``scale_factor_per_dps`` →
    ``scale_factor_sigma_per_dps``."""
    for unit in ("_per_dps", "_dps", "_deg"):
        if column.endswith(unit):
            return column[: -len(unit)] + "_sigma" + unit
    return column + "_sigma"


def apply_table(log, table, latitude_deg: float | None = None, bin_c: float = 1.0, earth_rate: bool = True) -> dict:
    """Residual differential bias of a log recorded while θ followed the table, in temperature bins.

    Per sample V = (z_y − z_x)/SF(T) − Ω, with SF the table's differential scale factor and Ω the
    table rate plus the Earth rate Ω_E sin φ [°/s]. Per bin: the mean V and its standard error, the
    table's raw θ = 0 bias, the table's own 1σ of the residual bias (``table_sigma_dps``: what its θ_B and
    scale-factor errors may leave, NaN for a table without that column), the reduction |V_0|/|V| and its 95 %
    lower bound |V_0|/(|V| + 2σ) (which
    stays meaningful when the residual is below the noise), and whether the bin lies outside the
    temperatures the table was calibrated on (``extrapolated``). A log outside the table's grid is
    refused (`InputError`): the table says nothing there. A table with a thermal lag (metadata
    ``thermal_lag.tau_s``) is looked up with the log's temperature filtered by that lag, file by file
    (`gyroid.thermal.lag_response`), as firmware does; the bins are of the filtered temperature, smoothed
    by a centred moving mean of `BIN_SMOOTHING_S` (binned by the noisy reading that also set θ, a bin
    would select its samples' sensor noise, and with it a residual bias).
    """
    from .constants import earth_rate_dps
    from .errors import InputError
    from .fitting import check_earth_rate

    check_earth_rate(latitude_deg, earth_rate)
    if isinstance(table, LookupTable):
        table = {**table.columns, "metadata": {"tested_range_c": table.tested_range_c, **table.extra_metadata}}
    if not 0 < bin_c < 1e4:
        raise OptionError("bin_c", f"{bin_c:g} degC is not a usable temperature bin")
    earth = 0.0 if latitude_deg is None else earth_rate_dps(latitude_deg)
    T = log["temperature_c"]
    Tt = table["temperature_c"]
    for name in ("scale_factor_per_dps", "raw_bias_theta0_dps", "theta_b_deg"):
        col = table.get(name)
        if col is None or len(col) != len(Tt) or not np.all(np.isfinite(col)):
            raise InputError(table.get("_path", "lut.json"), None, f"column {name!r} must hold {len(Tt)} finite "
                             "numbers (a two-angle table has no scale factors: it cannot be applied to a rate log)")
    step = float(np.min(np.diff(Tt)))
    out = (T < Tt[0] - step) | (T > Tt[-1] + step)        # up to one grid step beyond: held at the end row
    if out.any():
        i = int(np.argmax(out))
        raise InputError(*log.where(i), f"temperature {T[i]:g} degC is outside the table "
                                        f"({Tt[0]:g} .. {Tt[-1]:g} degC)")
    lo, hi = table.get("metadata", {}).get("tested_range_c", (Tt[0], Tt[-1]))
    lag = table.get("metadata", {}).get("thermal_lag") or {}
    lag_s, lag_q = float(lag.get("tau_s") or 0.0), float(lag.get("q") or 0.0)
    if lag_s > 0:       # the table is indexed by the resonator temperature: filter the log's as firmware does
        from .thermal import lag_response

        T = np.concatenate([lag_response(log["time_s"][log.file_index == f], T[log.file_index == f], lag_s, q=lag_q)
                            for f in np.unique(log.file_index)])
    sf = np.interp(T, Tt, table["scale_factor_per_dps"])
    v = (log["z_y"] - log["z_x"]) / sf - (log["table_rate_dps"] + earth)
    # the bins sort the samples by a smoothed temperature: sorted by the reading itself, whose noise also moved
    # θ (firmware looks it up), a soak's lower bin got the samples whose noise was negative, and so a residual
    # θ_B'(T)·E[noise | bin] (4 noise floors at an 85 °C soak with 0.01 °C of sensor noise)
    T = np.concatenate([_moving_mean(log["time_s"][log.file_index == f], T[log.file_index == f], BIN_SMOOTHING_S)
                        for f in np.unique(log.file_index)])
    # bins centred on multiples of bin_c (the table's rows, a chamber's set points): a soak sits inside one
    edges = np.arange(np.floor(T.min() / bin_c + 0.5) * bin_c - 0.5 * bin_c, T.max() + bin_c, bin_c)
    idx = np.digitize(T, edges) - 1
    rows = {"temperature_c": [], "n": [], "residual_bias_dps": [], "residual_bias_stderr_dps": [],
            "table_sigma_dps": [], "raw_bias_theta0_dps": [], "reduction": [], "reduction_lower_95": [],
            "extrapolated": []}
    tab_sigma = table.get("residual_bias_sigma_dps")
    tab_sigma = None if tab_sigma is None or len(tab_sigma) != len(Tt) else np.asarray(tab_sigma, np.float64)
    counts = np.bincount(idx)
    for b in np.unique(idx):
        sel = idx == b
        if sel.sum() < max(10, 0.25 * np.median(counts[counts > 0])):  # partial bins at the ends
            continue
        tc = float(T[sel].mean())
        raw = float(np.interp(tc, Tt, table["raw_bias_theta0_dps"])) - earth
        m = float(v[sel].mean())
        se = float(v[sel].std(ddof=1) / np.sqrt(sel.sum()))
        ts = float(np.interp(tc, Tt, tab_sigma)) if tab_sigma is not None else float("nan")
        for k, x in zip(rows, (tc, int(sel.sum()), m, se, ts, raw, abs(raw) / max(abs(m), 1e-300),
                               abs(raw) / (abs(m) + 2 * se), int(tc < lo - 1e-9 or tc > hi + 1e-9))):
            rows[k].append(x)
    if not rows["n"]:
        raise InputError(log.files[0], None, "too few samples per temperature bin: make the bin (bin_c) larger")
    return {"bins": {k: np.asarray(x) for k, x in rows.items()}, "tested_range_c": (float(lo), float(hi)),
            "earth_rate_dps": earth, "lut": table.get("_path"), "log": log.files[0]}


BIN_SMOOTHING_S = 10.0
"""Width [s] of the centred moving mean of the temperature by which `apply_table` bins the samples."""


def _moving_mean(t_s: np.ndarray, x: np.ndarray, width_s: float) -> np.ndarray:
    """Centred moving mean of x over about `width_s` seconds of samples (the window shrinks at the ends)."""
    if len(x) < 3:
        return np.asarray(x, dtype=np.float64)
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1.0
    h = int(round(0.5 * width_s / dt)) if dt > 0 else 0
    if h < 1:
        return np.asarray(x, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(x, dtype=np.float64)])
    i = np.arange(len(x))
    lo, hi = np.maximum(i - h, 0), np.minimum(i + h + 1, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


def angle_of(table: dict):
    """θ_B(T) by linear interpolation in the table, as firmware would do it."""
    return lambda t: np.interp(t, table["temperature_c"], table["theta_b_deg"])

"""Wave-angle schedules θ(t) over a temperature profile, and the static compromise angle (casadi + IPOPT).

Error budget per instant, in (°/s)² (θ mechanical degrees; products of the fitted model at T(t);
`gyroid.casadi_model` holds the equations):

    f(θ, T) = w_b V_d(θ, T)²                   V_d = (B_y − B_x)/(MK_x + MK_y), the differential bias
            + w_d L(θ, T)²                     L = δ(MK_y − MK_x)/(MK_x + MK_y), leakage of a common-mode
                                               disturbance δ [°/s] (zero at θ_MK)
            + w_n N_d(θ, T)²                   N_d² = [(σ_x² + σ_y² − 2ρσ_xσ_y)/f_s + F_x² + F_y²
                                               + (q_x² + q_y²)/3]/(MK_x + MK_y)², the differential channel's
                                               Allan variance at 1 s: ARW² (eq. 17) plus the fit's flicker
                                               and random walk (the fit's one noise model)

and the schedule minimises the time average over the profile's grid t_0 … t_{N−1},

    J = (1/t_span) [ Σ_k Δ_k f(θ_k, T_k) + w_s Σ_k (θ_{k+1} − θ_k)²/(t_{k+1} − t_k) ],

(Δ_k the trapezoid weights; the last sum penalises the slew rate, w_s in (°/s)²·s²/°² per unit) subject to
|θ_{k+1} − θ_k| ≤ r (t_{k+1} − t_k) (the slew limit r [°/s]), θ_lo ≤ θ_k ≤ θ_hi (away from the
electrodes θ = m·45°), and optional fixed θ_0 and θ_{N−1}. With several posterior scenarios the
pointwise term is their mean (a scenario program).

IPOPT (bundled with casadi; MUMPS) solves it with exact derivatives; it is warm-started from the
pointwise optimum, clamped onto the slew limit (a grid search per instant), which is what makes
N = 10 000 solve in about a second (a cold start took 10–14 s: docs/numerics.md).
A solve that does not report ``Solve_Succeeded`` is returned as failed, never as a schedule.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from .noisemodel import ChannelNoise

from . import casadi_model as C

SUCCESS = "Solve_Succeeded"


class Weights(NamedTuple):
    bias: float = 1.0
    disturbance: float = 1.0
    noise: float = 1.0
    slew: float = 1e-6


class Infeasible(ValueError):
    """A request no schedule can meet (slew limit, bounds, endpoints, empty profile); ``option`` names it."""

    def __init__(self, message: str, option: str = "temperature_profile"):
        super().__init__(message)
        self.option = option


def terms(q, theta_deg, noise: ChannelNoise, disturbance_dps: float) -> dict:
    """The three budget terms at θ for products `q` (6 rows, numeric or casadi), each in (°/s)²."""
    return {"bias": C.differential_bias_dps(q, theta_deg) ** 2,
            "disturbance": C.leakage_dps(q, theta_deg, disturbance_dps) ** 2,
            "noise": C.differential_arw2(q, theta_deg, noise)}


def pointwise(q, theta_deg, weights: Weights, noise: ChannelNoise, disturbance_dps: float):
    """f(θ, T) of the module docstring (numpy or casadi), `q` of shape (6, …) broadcasting against θ."""
    t = terms(q, theta_deg, noise, disturbance_dps)
    return weights.bias * t["bias"] + weights.disturbance * t["disturbance"] + weights.noise * t["noise"]


def scenario_mean(qs: np.ndarray, theta, weights, noise, dist) -> np.ndarray:
    """Mean of f over scenarios: `qs` (S, 6, N), θ (N,) → (N,)."""
    return np.mean([pointwise(q, theta, weights, noise, dist) for q in qs], axis=0)


def pointwise_optimum(qs: np.ndarray, bounds, weights, noise, dist, grid: int = 601) -> np.ndarray:
    """argmin_θ of the (scenario-mean) pointwise budget at each instant, on a grid of θ in the bounds."""
    g = np.linspace(bounds[0], bounds[1], grid)
    n = qs.shape[2]
    best = np.empty(n)
    for a in range(0, n, 512):
        sl = slice(a, min(a + 512, n))
        f = np.mean([pointwise(q[:, sl, None], g[None, :], weights, noise, dist) for q in qs], axis=0)
        best[sl] = g[np.argmin(f, axis=1)]
    return best


def clamp_to_slew(theta: np.ndarray, t_s: np.ndarray, slew_dps: float, start=None, end=None) -> np.ndarray:
    """The nearest-in-spirit feasible path: forward then backward passes limiting each step to r Δt."""
    th = theta.copy()
    if start is not None:
        th[0] = start
    if end is not None:
        th[-1] = end
    if not math.isfinite(slew_dps):
        return th
    lim = slew_dps * np.diff(t_s)
    for k in range(1, len(th)):
        th[k] = np.clip(th[k], th[k - 1] - lim[k - 1], th[k - 1] + lim[k - 1])
    if end is not None:
        for k in range(len(th) - 2, -1, -1):
            th[k] = np.clip(th[k], th[k + 1] - lim[k], th[k + 1] + lim[k])
    return th


def check_feasible(t_s, bounds, slew_dps, start=None, end=None) -> None:
    """Raise `Infeasible` with the reason, before any solve."""
    if len(t_s) < 2:
        raise Infeasible("the temperature profile needs at least two time points")
    lo, hi = bounds
    if not lo < hi:
        raise Infeasible(f"theta bounds {lo:g}..{hi:g} deg are empty", "theta_bounds")
    if math.floor(lo / 45.0) != math.floor(hi / 45.0) or lo % 45.0 == 0 or hi % 45.0 == 0:
        raise Infeasible(f"theta bounds {lo:g}..{hi:g} deg touch or cross an electrode (a multiple of 45 deg)", "theta_bounds")
    for name, v in (("start", start), ("end", end)):
        if v is not None and not lo <= v <= hi:
            raise Infeasible(f"theta {name} {v:g} deg lies outside the bounds {lo:g}..{hi:g} deg", f"theta_{name}")
    if slew_dps <= 0:
        raise Infeasible("the slew limit must be positive", "max_slew_dps")
    if start is not None and end is not None and abs(end - start) > slew_dps * (t_s[-1] - t_s[0]) + 1e-12:
        raise Infeasible(f"going from {start:g} to {end:g} deg needs {abs(end - start) / slew_dps:.4g} s at "
                         f"{slew_dps:g} deg/s, the profile lasts {t_s[-1] - t_s[0]:.4g} s", "max_slew_dps")


def trapezoid(t_s: np.ndarray) -> np.ndarray:
    dt = np.diff(t_s)
    w = np.zeros(len(t_s))
    w[:-1] += dt / 2
    w[1:] += dt / 2
    return w


def objective_value(theta, t_s, qs, weights, noise, dist) -> float:
    """J of the module docstring, in numpy (for checks against other solvers)."""
    f = scenario_mean(qs, theta, weights, noise, dist)
    span = t_s[-1] - t_s[0]
    return float((trapezoid(t_s) @ f + weights.slew * np.sum(np.diff(theta) ** 2 / np.diff(t_s))) / span)


def solve(t_s, qs, weights: Weights, noise: ChannelNoise, disturbance_dps: float = 0.0, slew_dps: float = math.inf,
          bounds=(2.0, 43.0), theta_start=None, theta_end=None, tol: float = 1e-10, max_iter: int = 500,
          warm_start: bool = True) -> dict:
    """Solve for θ(t) (module docstring). `qs`: products (6, N) or scenarios (S, 6, N) at the profile's times.

    Returns theta_deg, the objective, the per-instant budget terms (scenario mean), IPOPT's status and
    statistics (iterations, wall time), and ``success``.
    """
    import casadi as ca

    t_s = np.asarray(t_s, np.float64)
    qs = np.asarray(qs, np.float64)
    qs = qs[None] if qs.ndim == 2 else qs
    check_feasible(t_s, bounds, slew_dps, theta_start, theta_end)
    n, S = len(t_s), qs.shape[0]
    t0 = time.perf_counter()
    init = pointwise_optimum(qs, bounds, weights, noise, disturbance_dps)
    init = clamp_to_slew(init, t_s, slew_dps, theta_start, theta_end)
    t_init = time.perf_counter() - t0

    opti = ca.Opti()
    th = opti.variable(n)
    thr = ca.repmat(th, S, 1)
    qv = [ca.DM(qs[:, i, :].reshape(-1)) for i in range(6)]
    f = pointwise(qv, thr, weights, noise, disturbance_dps)
    span = float(t_s[-1] - t_s[0])
    w = ca.DM(np.tile(trapezoid(t_s), S) / (S * span))
    dth = th[1:] - th[:-1]
    dt = ca.DM(np.diff(t_s))
    opti.minimize(ca.dot(w, f) + weights.slew / span * ca.sum1(dth**2 / dt))
    opti.subject_to(opti.bounded(bounds[0], th, bounds[1]))
    if math.isfinite(slew_dps):
        opti.subject_to(opti.bounded(-slew_dps * dt, dth, slew_dps * dt))
    if theta_start is not None:
        opti.subject_to(th[0] == theta_start)
    if theta_end is not None:
        opti.subject_to(th[-1] == theta_end)
    opti.set_initial(th, init if warm_start else np.full(n, 0.5 * (bounds[0] + bounds[1])))
    # IPOPT relaxes every bound by 1e-8 (relative) unless told not to: constraints must hold to 1e-9.
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
            "ipopt.max_iter": max_iter, "ipopt.bound_relax_factor": 0.0, "ipopt.constr_viol_tol": 1e-10}
    if warm_start:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                     "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9})
    opti.solver("ipopt", opts)
    sol = opti.solve_limited()
    stats = opti.stats()
    theta = np.asarray(sol.value(th), np.float64).ravel()
    status = stats.get("return_status", "unknown")
    out = {
        "success": status == SUCCESS and bool(stats.get("success", False)),
        "status": status, "iterations": int(stats.get("iter_count", -1)),
        "wall_s": time.perf_counter() - t0, "warm_start_s": t_init,
        "objective": objective_value(theta, t_s, qs, weights, noise, disturbance_dps),
        "theta_deg": theta, "theta_init_deg": init, "n": n, "scenarios": S,
    }
    per = [terms(q, theta, noise, disturbance_dps) for q in qs]
    out["terms"] = {k: np.mean([p[k] for p in per], axis=0) for k in per[0]}
    if math.isfinite(slew_dps):
        out["max_slew_dps"] = float(np.max(np.abs(np.diff(theta)) / np.diff(t_s)))
    return out


def budget_columns(qs, theta, noise: ChannelNoise, dist: float) -> dict:
    """Predicted budget terms at θ in rate units: the root of the scenario mean of each squared term."""
    per = [terms(q, theta, noise, dist) for q in qs]
    return {"differential_bias_dps": np.sqrt(np.mean([p["bias"] for p in per], axis=0)),
            "disturbance_leakage_dps": np.sqrt(np.mean([p["disturbance"] for p in per], axis=0)),
            "noise_arw_dps_per_sqrt_hz": np.sqrt(np.mean([p["noise"] for p in per], axis=0))}


def static_angle(qs, weights, noise, dist, bounds=(2.0, 43.0), w_time=None, tol: float = 1e-12) -> dict:
    """The single θ minimising Σ_k w_k f(θ, T_k) (all instants, or one temperature): IPOPT on one variable."""
    import casadi as ca

    qs = np.asarray(qs, np.float64)
    qs = qs[None] if qs.ndim == 2 else qs
    S, n = qs.shape[0], qs.shape[2]
    w_time = np.ones(n) / n if w_time is None else np.asarray(w_time) / np.sum(w_time)
    g = np.linspace(bounds[0], bounds[1], 4001)
    f_grid = np.array([w_time @ scenario_mean(qs, np.full(n, x), weights, noise, dist) for x in g[::20]])
    start = g[::20][int(np.argmin(f_grid))]
    opti = ca.Opti()
    th = opti.variable()
    f = 0
    for q in qs:
        f = f + ca.dot(ca.DM(w_time), pointwise([ca.DM(q[i]) for i in range(6)], th, weights, noise, dist)) / S
    opti.minimize(f)
    opti.subject_to(opti.bounded(bounds[0], th, bounds[1]))
    opti.set_initial(th, start)
    opti.solver("ipopt", {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
                          "ipopt.bound_relax_factor": 0.0})
    try:
        theta = float(opti.solve_limited().value(th))
    except RuntimeError:            # casadi raises on statuses it does not count as "limited"
        theta = float(opti.debug.value(th))
    st = opti.stats()
    status = st.get("return_status")
    # one variable: a search direction below machine precision is convergence, not failure
    ok = status in (SUCCESS, "Search_Direction_Becomes_Too_Small") and bounds[0] <= theta <= bounds[1]
    return {"theta_deg": theta, "status": status, "success": ok, "iterations": int(st.get("iter_count", -1))}


TEMPERATURE_SLACK_C = 1.0
"""How far [°C] a profile may leave the temperatures a model was fitted on before it is refused."""


def _scenarios(device, temperature_c, devices, source: str):
    """Products (S, 6, N) of the scenarios over the profile, after checking that every model covers it."""
    from .errors import OptionError

    T = np.asarray(temperature_c, np.float64)
    if not np.all(np.isfinite(T)) or T.min() < -273.15 or T.max() > 500.0:
        raise OptionError("temperature_profile", f"{source}: temperatures must lie in -273.15 .. 500 degC")
    for d, what in [(device, "the model")] + [(d, "the robust posterior") for d in (devices or [])[:1]]:
        lo, hi = d.t_range_c
        if T.min() < lo - TEMPERATURE_SLACK_C or T.max() > hi + TEMPERATURE_SLACK_C:
            raise OptionError("robust" if d is not device else "temperature_profile",
                              f"{source}: the profile spans {T.min():g} .. {T.max():g} degC but {what} was fitted on "
                              f"{lo:g} .. {hi:g} degC: it says nothing outside (fit a temperature model over the "
                              "profile's range)")
    devs = devices or [device]
    return np.stack([np.stack([np.asarray(v, np.float64) for v in d.products(T)]) for d in devs])


def _settings(device, weights, disturbance_dps, max_slew_dps, theta_bounds_deg):
    from .errors import OptionError

    w = Weights(**(weights or {}))
    if not any(w[:3]):
        raise OptionError("weights", "all budget weights are zero: every schedule would be optimal")
    if len(theta_bounds_deg) != 2:
        raise OptionError("theta_bounds", "give two angles, LO,HI")
    return w, device.channel_noise(), tuple(float(b) for b in theta_bounds_deg)


def schedule(device, time_s, temperature_c, devices=None, weights=None, disturbance_dps: float = 0.0,
             max_slew_dps: float = math.inf, theta_bounds_deg=(2.0, 43.0), theta_start_deg=None, theta_end_deg=None,
             tol: float = 1e-10, max_iter: int = 500, source: str = "<profile>") -> dict:
    """The optimal θ(t) over a temperature profile for a fitted device (`gyroid.fitted.FittedDevice`).

    `devices`: posterior scenarios (`gyroid.io.read_posterior_devices`) for the robust schedule. The budget
    and the constraints are those of `solve` (module docstring). A failed solve has ``success`` False.
    """
    from .errors import OptionError
    from .fitted import as_device
    from .model import theta_b_deg, theta_mk_deg

    device = as_device(device)
    qs = _scenarios(device, temperature_c, devices, source)
    w, noise, bounds = _settings(device, weights, disturbance_dps, max_slew_dps, theta_bounds_deg)
    t = np.asarray(time_s, np.float64)
    try:
        r = solve(t, qs, w, noise, disturbance_dps, max_slew_dps, bounds, theta_start_deg, theta_end_deg, tol, max_iter)
    except Infeasible as err:
        where = f"{source}: " if err.option == "temperature_profile" else ""
        raise OptionError(err.option, f"{where}infeasible request: {err}") from None
    r.update(warnings=[], time_s=t, temperature_c=np.asarray(temperature_c), noise=noise, weights=w,
             settings={"weights": w._asdict(), "disturbance_dps": disturbance_dps, "max_slew_dps": max_slew_dps,
                       "theta_bounds_deg": bounds, "theta_start_deg": theta_start_deg, "theta_end_deg": theta_end_deg,
                       "scenarios": len(qs), "noise": noise._asdict(), "model": device.source})
    if r["success"]:
        q0 = device.products(np.asarray(temperature_c))
        cols = {"time_s": t, "temperature_c": np.asarray(temperature_c), "theta_deg": r["theta_deg"],
                "theta_b_deg": np.asarray(theta_b_deg(q0)), "theta_mk_deg": np.asarray(theta_mk_deg(q0)),
                **budget_columns(qs, r["theta_deg"], noise, disturbance_dps)}
        r["columns"] = cols
        r["predicted_rms"] = {k: float(np.sqrt(np.mean(v**2))) for k, v in cols.items() if k.endswith(("dps", "hz"))}
        r["max_slew_dps"] = float(np.max(np.abs(np.diff(r["theta_deg"])) / np.diff(t))) if len(t) > 1 else 0.0
    return r


def static_schedule(device, time_s, temperature_c, devices=None, weights=None, disturbance_dps: float = 0.0,
                    theta_bounds_deg=(2.0, 43.0), t_step_c: float = 1.0, tol: float = 1e-10, max_iter: int = 500,
                    source: str = "<profile>") -> dict:
    """The best single angle per temperature (grid step `t_step_c` over the profile's range) and the best
    single angle for the whole profile (time-weighted), each against θ_B and θ_MK."""
    from .fitted import as_device
    from .model import theta_b_deg, theta_mk_deg

    device = as_device(device)
    T = np.asarray(temperature_c, np.float64)
    t = np.asarray(time_s, np.float64)
    qs = _scenarios(device, T, devices, source)
    w, noise, bounds = _settings(device, weights, disturbance_dps, math.inf, theta_bounds_deg)
    n_grid = (T.max() - T.min()) / t_step_c
    if not n_grid < 100_000:
        from .errors import OptionError

        raise OptionError("t_step", f"{t_step_c:g} degC makes {n_grid:.3g} grid temperatures; the limit is 100000")
    grid = np.unique(np.clip(np.arange(math.floor(T.min() / t_step_c) * t_step_c, T.max() + t_step_c, t_step_c),
                             T.min(), T.max()))
    devs = devices or [device]
    qg = np.stack([np.stack([np.asarray(v, np.float64) for v in d.products(grid)]) for d in devs])
    dist = disturbance_dps
    r = solve(np.arange(len(grid), dtype=np.float64), qg, w._replace(slew=0.0), noise, dist, math.inf, bounds,
              tol=tol, max_iter=max_iter) if len(grid) > 1 else None
    overall = static_angle(qs, w, noise, dist, bounds, trapezoid(t) if len(t) > 1 else None)
    ok = overall["success"] and (r is None or r["success"])
    th = r["theta_deg"] if r is not None else np.array([static_angle(qg, w, noise, dist, bounds)["theta_deg"]])
    q0 = device.products(grid)
    th_b, th_mk = np.asarray(theta_b_deg(q0)), np.asarray(theta_mk_deg(q0))
    cost = lambda x: scenario_mean(qg, x, w, noise, dist)  # noqa: E731
    rows = {"temperature_c": grid, "theta_deg": th, "theta_b_deg": th_b, "theta_mk_deg": th_mk,
            "from_theta_b_deg": th - th_b, "from_theta_mk_deg": th - th_mk, "cost_dps2": cost(th),
            "cost_at_theta_b_dps2": cost(th_b), "cost_at_theta_mk_dps2": cost(th_mk),
            **budget_columns(qg, th, noise, dist)}
    status = overall["status"] if not overall["success"] or r is None else r["status"]
    return {"success": ok, "status": status, "rows": rows, "overall": overall, "warnings": [],
            "per_temperature_solver": None if r is None else {k: r[k] for k in ("status", "iterations", "wall_s")},
            "settings": {"weights": w._asdict(), "disturbance_dps": dist, "theta_bounds_deg": bounds,
                         "t_step_c": t_step_c, "scenarios": len(qs), "noise": noise._asdict(), "model": device.source}}


def figure(r: dict):
    """θ(t) against θ_B(T(t)) and θ_MK(T(t)), and the predicted budget terms."""
    from .plots import schedule_figure

    return schedule_figure(r["columns"])

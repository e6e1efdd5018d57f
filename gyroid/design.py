"""Optimal calibration test plans from the Fisher information of the measurement model (casadi + IPOPT).

Parameters: the five independent products p = (k_D_x, k_D_y, D_x d_xx, D_y d_yy, D_x d_xy), with
D_y d_xy = D_x d_xy · k_D_y/k_D_x (docs/physics.md §5); with a temperature target each is a polynomial of
degree d in τ = (T − T_ref)/T_scale, p_i(T) = Σ_j a_ij τ^j. A plateau at (θ, Ω, T) averaged for τ_i
seconds at f_s with per-sample noise covariance Σ (σ_x, σ_y, ρ of the fit) contributes

    I_i = τ_i f_s J_iᵀ Σ⁻¹ J_i,        J_i = ∂(z_x, z_y)/∂p at (θ, Ω + Ω_E sin φ)  (seed eq. 12)

(white noise: the information of the plateau mean), and I = Σ_i I_i. Targets:
- ``theta_b``: the variance of θ_B (eq. 14), c_θᵀ I⁻¹ c_θ (c-optimality), c_θ = ∂θ_B/∂p;
- ``products``: A-optimality on relative errors, Σ_i (I⁻¹)_ii / p_i², or D-optimality, −log det I;
- ``lut``: the mean over a temperature grid of var θ_B(T) + var θ_MK(T) (a sum of c-criteria).
The plan minimises the target over τ_i ≥ 0 subject to the total test time

    Σ_i τ_i + s·(plateaus used) [+ soak·(temperatures used)] ≤ budget,

s the settling charged per plateau. The count of plateaus used is not smooth: the problem is solved
with all candidates, candidates whose share falls below 0.2 % are dropped, and it is solved again with
the settling charged on the ones kept, until the set stops changing (at most 8 rounds).
With white noise the criterion is additive over plateaus. When the nominal (a fit) has drift, each
candidate's information is τ f_s Jᵀ(Σ + τ f_s D(τ))⁻¹J instead (`drifting_information`), D(τ) the variance
the flicker floor and the random walk add to a mean of τ seconds (`gyroid.drift.plateau_drift_variance`):
the optimiser then knows that averaging stops paying at the drift's floor. The correlation the drift
carries from plateau to plateau is left out of the criterion (it depends on the order, which the
optimiser does not choose); the result holds ``predicted_with_fitted_noise``: the θ_B and θ_MK errors of
the chosen plan, run in its order, under the nominal's full noise model (white, flicker, random walk,
correlations included: `gyroid.drift.plan_covariance`), which is what `gyroid fit` reports on that plan.
"""

from __future__ import annotations

import math
import time
from functools import lru_cache

from typing import Callable, NamedTuple

import numpy as np

from . import casadi_model as C
from .constants import DEG
from .noisemodel import ChannelNoise


def _q_of_p(p):
    return [p[0], p[1], p[2], p[3], p[4], p[4] * p[1] / p[0]]


@lru_cache(maxsize=None)
def _jacobian_fn():
    """casadi Function (p[5], θ, Ω) → ∂(z_x, z_y)/∂p (2 × 5)."""
    import casadi as ca

    p, th, w = ca.SX.sym("p", 5), ca.SX.sym("th"), ca.SX.sym("w")
    z = ca.vertcat(*C.outputs(_q_of_p(p), th, w))
    return ca.Function("J", [p, th, w], [ca.jacobian(z, p)])


@lru_cache(maxsize=None)
def _angles_fn():
    """casadi Function p[5] → (θ_B, θ_MK) [°] and their gradients (2 × 5)."""
    import casadi as ca

    p = ca.SX.sym("p", 5)
    q = _q_of_p(p)
    a = ca.vertcat(C.theta_b_deg(q), C.theta_mk_deg(q))
    return ca.Function("A", [p], [a, ca.jacobian(a, p)])


def independent_products(q) -> np.ndarray:
    """(…, 5) array of p from `Products` (or a (6, …) sequence)."""
    return np.stack([np.asarray(q[i], np.float64) for i in range(5)], axis=-1)


def plateau_information(p: np.ndarray, theta_deg, rate_dps, noise, earth_rate_dps: float) -> np.ndarray:
    """(n, 5, 5) information per second of averaging, f_s JᵀΣ⁻¹J, for candidates at (θ, Ω); `p` (n, 5) or (5,)."""
    A = plateau_jacobians(p, theta_deg, rate_dps, earth_rate_dps)
    return noise.sample_rate_hz * np.einsum("...ai,ab,...bj->...ij", A, np.linalg.inv(noise.covariance()), A)


def plateau_jacobians(p: np.ndarray, theta_deg, rate_dps, earth_rate_dps: float) -> np.ndarray:
    """(n, 2, 5) ∂(z_x, z_y)/∂p for candidates at (θ, Ω) (seed eq. 12); `p` (n, 5) or (5,)."""
    J = _jacobian_fn()
    theta, rate = np.broadcast_arrays(np.asarray(theta_deg, np.float64), np.asarray(rate_dps, np.float64))
    p = np.broadcast_to(p, theta.shape + (5,))
    out = np.empty(theta.shape + (2, 5))
    for i in np.ndindex(theta.shape):
        out[i] = np.asarray(J(p[i], theta[i], rate[i] + earth_rate_dps))
    return out


class DriftModel(NamedTuple):
    """What the criterion needs to see the drift (`drifting_information`): the candidates' Jacobians A (n, 2, P),
    the per-sample covariance Σ (2, 2), f_s [Hz], the flicker floors and random walks (2,) each, and the
    flicker mixture's correlation times [s]."""

    A: np.ndarray
    cov: np.ndarray
    fs: float
    floor: np.ndarray
    rw: np.ndarray
    taus: np.ndarray

    @classmethod
    def of(cls, A, noise: ChannelNoise, budget_s: float):
        from .drift import flicker_taus

        return cls(np.asarray(A), noise.covariance(), noise.sample_rate_hz, np.array([noise.flicker_x, noise.flicker_y]),
                   np.array([noise.rw_x, noise.rw_y]), flicker_taus(1.0, budget_s))


def drifting_information(dm: DriftModel, tau, i: int, ca=None):
    """Information of candidate i averaged τ seconds, the drift included: τ f_s Aᵢᵀ (Σ + τ f_s D(τ))⁻¹ Aᵢ,
    D(τ) = diag of `gyroid.drift.plateau_drift_variance` per channel (white noise alone: τ f_s AᵀΣ⁻¹A, the
    additive criterion). Averaging stops paying once the drift's floor dominates. `ca`: the casadi module,
    for τ symbolic (numpy otherwise)."""
    from .drift import plateau_drift_variance

    t = tau + 1e-9
    exp = ca.exp if ca is not None else np.exp
    d = [plateau_drift_variance(dm.floor[c], dm.rw[c], t, dm.taus, exp=exp) for c in (0, 1)]
    a, b, e = dm.cov[0, 0] + t * dm.fs * d[0], dm.cov[0, 1], dm.cov[1, 1] + t * dm.fs * d[1]
    det = a * e - b * b
    A = dm.A[i]
    if ca is None:
        Vi = np.array([[e, -b], [-b, a]]) / det
        return t * dm.fs * A.T @ Vi @ A
    Vi = ca.vertcat(ca.horzcat(e, -b), ca.horzcat(-b, a)) / det
    return t * dm.fs * ca.mtimes([ca.DM(A.T), Vi, ca.DM(A)])


def angle_gradients(p: np.ndarray):
    """(θ_B, θ_MK) [°] and their gradients (2, 5) at p."""
    v, g = _angles_fn()(p)
    return np.asarray(v).ravel(), np.asarray(g)


def criterion(I: np.ndarray, target: str, c: np.ndarray | None = None, p: np.ndarray | None = None) -> float:
    """The design criterion in numpy: c-variance (theta_b, lut: c is (k, n) rows, their mean), A or D."""
    if target in ("theta_b", "lut"):
        return float(np.mean(np.einsum("kn,kn->k", c, np.linalg.solve(I, c.T).T)))
    if target == "A":
        return float(np.sum(np.diag(np.linalg.inv(I)) / p**2))
    return float(-np.linalg.slogdet(I)[1])


def optimise(M: np.ndarray, target: str, budget_s: float, settle_s: float, c=None, p=None, groups=None,
             soak_s: float = 0.0, drop: float = 2e-3, max_rounds: int = 8, tol: float = 1e-10,
             drift: DriftModel | None = None) -> dict:
    """Averaging times τ_i ≥ 0 minimising the criterion of I = Σ τ_i M_i within the budget (module docstring).

    `M` (n, P, P): information per second per candidate; `groups` (n,) temperature index per candidate
    (a soak of `soak_s` is charged per group used); `drift`: the nominal's drift, which makes each
    candidate's information `drifting_information` (no longer linear in τ_i). Returns tau_s, the
    criterion, IPOPT status per round.
    """
    import casadi as ca

    n = len(M)
    groups = np.zeros(n, int) if groups is None else np.asarray(groups)
    keep = np.arange(n)
    rounds, t0 = [], time.perf_counter()
    tau = np.zeros(n)
    charge = False
    for _ in range(max_rounds):
        m = len(keep)
        used_groups = len(np.unique(groups[keep]))
        avail = budget_s - (settle_s * m + soak_s * used_groups if charge else 0.0)
        if avail <= 0:
            raise ValueError(f"the budget of {budget_s:g} s cannot pay the settling of {m} plateaus")
        opti = ca.Opti()
        w = opti.variable(m)                      # share of the available time
        Mk = M[keep] * avail
        scale = np.mean([np.trace(x) for x in Mk]) / M.shape[1]
        if drift is None:
            I = sum(w[i] * ca.DM(Mk[i] / scale) for i in range(m))
        else:
            I = sum(drifting_information(drift, w[i] * avail, int(k), ca) / scale for i, k in enumerate(keep))
        if target in ("theta_b", "lut"):
            f = sum(ca.dot(ca.DM(ci), ca.solve(I, ca.DM(ci))) for ci in c) / len(c)
        elif target == "A":
            f = ca.sum1(ca.diag(ca.inv(I)) / ca.DM(p**2))
        else:
            f = -ca.log(ca.det(I))
        opti.minimize(f)
        opti.subject_to(w >= 0)
        opti.subject_to(ca.sum1(w) <= 1)
        opti.set_initial(w, np.full(m, 1.0 / m))
        opti.solver("ipopt", {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
                              "ipopt.max_iter": 3000, "ipopt.bound_relax_factor": 0.0})
        sol = opti.solve_limited()
        st = opti.stats()
        wv = np.maximum(np.asarray(sol.value(w)).ravel(), 0.0)
        rounds.append({"candidates": int(m), "status": st.get("return_status"), "iterations": int(st.get("iter_count", -1))})
        if st.get("return_status") != "Solve_Succeeded":
            return {"success": False, "status": st.get("return_status"), "rounds": rounds,
                    "wall_s": time.perf_counter() - t0}
        new_keep = keep[wv > drop * wv.max()]
        tau = np.zeros(n)
        tau[keep] = wv * avail
        if charge and len(new_keep) == len(keep):
            break
        keep, charge = new_keep, True
    tau[np.setdiff1d(np.arange(n), keep)] = 0.0
    I = np.einsum("i,ijk->jk", tau, M) if drift is None else \
        sum(drifting_information(drift, tau[i], int(i)) for i in np.flatnonzero(tau > 0))
    total = tau.sum() + settle_s * np.count_nonzero(tau) + soak_s * len(np.unique(groups[tau > 0]))
    return {"success": True, "status": "Solve_Succeeded", "tau_s": tau, "information": I,
            "criterion": criterion(I, target, c, p), "total_s": float(total), "rounds": rounds,
            "wall_s": time.perf_counter() - t0}


def plan_information(M_of, plan, settle_s: float) -> np.ndarray:
    """Total information of an explicit plan [(θ, Ω, dwell_s), …] (dwell includes the settling)."""
    th = np.array([x[0] for x in plan])
    w = np.array([x[1] for x in plan])
    tau = np.maximum(np.array([x[2] for x in plan]) - settle_s, 0.0)
    return np.einsum("i,ijk->jk", tau, M_of(th, w))


def uniform_plan(budget_s: float, step_deg: float = 4.5, rates=(60.0, -60.0), stop_deg: float = 180.0):
    """The paper's plan: θ from 0 to `stop_deg` in `step_deg` steps, each at every rate, equal dwell."""
    thetas = np.round(np.arange(0.0, stop_deg + 1e-9, step_deg), 9)
    n = len(thetas) * len(rates)
    return [(float(t), float(r), budget_s / n) for t in thetas for r in rates]


def two_angle_plan(budget_s: float, rates=(60.0, -60.0)):
    """θ = 0° and 45° at every rate, equal dwell (the paper's two-angle procedure on a turntable)."""
    n = 2 * len(rates)
    return [(t, float(r), budget_s / n) for t in (0.0, 45.0) for r in rates]


def lut_information(p_of_T, temperatures, theta_deg, rate_dps, noise, earth_rate_dps, degree: int, t_ref: float,
                    t_scale: float):
    """Candidates (T × θ × Ω) for the ``lut`` target: information per second (n, 5(d+1), 5(d+1)) and the
    temperature index of each. `p_of_T(T)` gives the nominal p (5,) at T; coefficient order i·(d+1) + j."""
    Ms, groups, cand = [], [], []
    for g, T in enumerate(temperatures):
        b = ((T - t_ref) / t_scale) ** np.arange(degree + 1)
        K = np.kron(np.eye(5), b[None, :])                       # ∂p/∂a (5 × 5(d+1))
        M = plateau_information(p_of_T(T), theta_deg, rate_dps, noise, earth_rate_dps)
        Ms.append(np.einsum("ai,nab,bj->nij", K, M, K))
        groups += [g] * len(M)
        cand += [(float(T), float(t), float(w)) for t, w in zip(np.ravel(theta_deg), np.ravel(rate_dps))]
    return np.concatenate(Ms), np.array(groups), cand


def lut_gradients(p_of_T, table_temperatures, degree: int, t_ref: float, t_scale: float) -> np.ndarray:
    """Rows c = ∂θ_B(T)/∂a and ∂θ_MK(T)/∂a for every table temperature (2·len, 5(d+1))."""
    rows = []
    for T in table_temperatures:
        b = ((T - t_ref) / t_scale) ** np.arange(degree + 1)
        _, g = angle_gradients(p_of_T(T))
        rows += [np.kron(g[0], b), np.kron(g[1], b)]
    return np.array(rows)


def turntable_comparisons(p, noise, earth_rate_dps, budget_s: float, settle_s: float, target: str, c=None) -> dict:
    """The criterion of the paper's uniform 4.5° plan and of the two-angle 0°/45° plan at the same total time
    (the drift included as in the optimisation when the nominal has some)."""
    M_of = lambda t, w: plateau_information(p, t, w, noise, earth_rate_dps)  # noqa: E731
    out = {}
    for name, plan in (("uniform_4.5deg", uniform_plan(budget_s)), ("two_angle_0_45", two_angle_plan(budget_s))):
        if noise.has_drift:
            th, w, dwell = (np.array([x[k] for x in plan]) for k in range(3))
            dm = DriftModel.of(plateau_jacobians(p, th, w, earth_rate_dps), noise, budget_s)
            I = sum(drifting_information(dm, max(d - settle_s, 0.0), i) for i, d in enumerate(dwell))
        else:
            I = plan_information(M_of, plan, settle_s)
        out[name] = criterion(I, target, c, p)
    return out


def lut_baseline(p_of_T, temperatures, noise, earth_rate_dps, degree, t_ref, t_scale, c, budget_s, soak_s, settle_s):
    """The lut criterion of `synth thermal`'s default plateaus (each temperature: θ = 0, 11.25, 22.5, 33.75, 45° at
    +60, −60 and 0 °/s, equal dwell) at the same total time, soaks included; None when the budget cannot pay them."""
    thetas, rates = np.array([0.0, 11.25, 22.5, 33.75, 45.0]).repeat(3), np.tile([60.0, -60.0, 0.0], 5)
    dwell = (budget_s - soak_s * len(temperatures)) / (len(temperatures) * len(thetas))
    if dwell <= settle_s:
        return None
    M, _, _ = lut_information(p_of_T, temperatures, thetas, rates, noise, earth_rate_dps, degree, t_ref, t_scale)
    if not noise.has_drift:
        return criterion(np.einsum("i,ijk->jk", np.full(len(M), dwell - settle_s), M), "lut", c)
    dm = DriftModel.of(lut_jacobians(p_of_T, temperatures, thetas, rates, earth_rate_dps, degree, t_ref, t_scale),
                       noise, budget_s)
    return criterion(sum(drifting_information(dm, dwell - settle_s, i) for i in range(len(M))), "lut", c)


def lut_jacobians(p_of_T, temperatures, theta_deg, rate_dps, earth_rate_dps, degree, t_ref, t_scale) -> np.ndarray:
    """(n, 2, 5(d+1)) ∂(z_x, z_y)/∂a of the ``lut`` candidates, in `lut_information`'s order."""
    return np.concatenate([np.einsum("nab,bj->naj", plateau_jacobians(p_of_T(T), theta_deg, rate_dps, earth_rate_dps),
                                     np.kron(np.eye(5), (((T - t_ref) / t_scale) ** np.arange(degree + 1))[None, :]))
                           for T in temperatures])


def improvements(predicted: dict, target: str) -> dict:
    """Comparison plan / designed plan: variance ratios, or for D-optimality the ratio of determinants."""
    d = predicted["designed"]
    return {k: (math.exp(v - d) if target == "D" else v / d) for k, v in predicted.items() if k != "designed"}


class Nominal(NamedTuple):
    """The nominal device a plan is designed for: p(T) (the five independent products at T [°C]), the
    per-sample noise, the Earth rate [°/s] and where it came from."""

    p_of_T: Callable[[float], np.ndarray]
    noise: ChannelNoise
    earth_rate_dps: float
    source: str


def nominal_from_fit(device, sample_rate_hz: float | None = None, latitude_deg: float | None = None) -> Nominal:
    """A fitted device (`gyroid.fitted.FittedDevice`) as the nominal: its products, noise and site."""
    from .constants import earth_rate_dps

    noise = device.channel_noise(sample_rate_hz)
    we = device.earth_rate_dps if latitude_deg is None else earth_rate_dps(latitude_deg)
    return Nominal(lambda T: independent_products(device.products(float(T))), noise, we, device.source)


def nominal_from_device(device, sample_rate_hz: float | None = None, latitude_deg: float | None = None) -> Nominal:
    """A `data_synth` device (preset or TOML) as the nominal: its parameter laws p(T), noise and site."""
    from data_synth.thermal import params_at
    from data_synth.turntable import noise_output_units

    from .constants import earth_rate_dps
    from .model import products
    from .params import Params

    sx, sy = noise_output_units(device)
    fs = sample_rate_hz or float(device.plan.get("sample_rate_hz", 500.0))
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    p_of_T = lambda T: independent_products(products(Params(**params_at(device, float(T)))))  # noqa: E731
    qx, qy = (float(device.noise.get(k, 0.0)) for k in ("drift_x_per_sqrt_s", "drift_y_per_sqrt_s"))
    return Nominal(p_of_T, ChannelNoise(sx, sy, float(device.noise.get("rho", 0.0)), fs, rw_x=qx, rw_y=qy),
                   earth_rate_dps(lat),
                   f"preset {device.name}")


MAX_CANDIDATES = 20_000


def design(nominal: Nominal, target: str, budget_s: float, settle_s: float = 1.0, criterion: str = "A",
           rates=(60.0, -60.0, 0.0), angles=tuple(np.arange(0.0, 90.0 + 1e-9, 4.5)), temperatures=tuple(range(-40, 71, 10)),
           degree: int = 2, soak_s: float = 1800.0, table=tuple(range(-40, 71, 5)), progress=None,
           thermal_lag_s: float = 0.0) -> dict:
    """The optimal test plan (module docstring) for `target` ("theta_b", "products" or "lut") within
    `budget_s` seconds, compared with the uniform and two-angle plans at equal time.

    thermal_lag_s : τ_th of the resonator behind the chamber sensor [s] (``lut``): the soak per temperature
        must let the resonator settle to ε of the chamber after the largest step ΔT, soak ≥ τ_th ln(ΔT/ε), with ε
        the temperature error that moves θ_B or θ_MK by a tenth of the plan's predicted σ (`lag_soak`). A
        shorter `soak_s` is raised to that and the plan designed again; ``thermal_lag`` of the result says what
        was needed, and what a two-leg ramp plan (the lag fitted instead of waited out) would take.

    Returns the solver's result with the plan (columns theta_deg, table_rate_dps, dwell_s[, temperature_c]),
    the predicted criteria and the improvements; ``success`` False when IPOPT failed (no plan).
    """
    from .errors import OptionError

    if not isinstance(nominal, Nominal):          # a fit (FitResult or FittedDevice) as the nominal device
        from .fitted import as_device

        nominal = nominal_from_fit(as_device(nominal))
    angles, rates, temperatures = (np.asarray(v, np.float64) for v in (angles, rates, temperatures))
    for name, v in (("angles_grid", angles), ("rates", rates), ("temperatures", temperatures), ("table", table)):
        if len(v) == 0 or not np.all(np.isfinite(v)):
            raise OptionError(name, "give one or more finite values")
    if not (np.isfinite(budget_s) and 0 < budget_s <= 1e8):
        raise OptionError("budget_s", f"{budget_s:g} s is not a test time (0 < budget <= 1e8 s)")
    if not np.any(rates != 0):
        raise OptionError("rates", "the scale factors need at least one non-zero table rate")
    if len(np.unique(np.mod(angles, 180.0))) < 2:
        raise OptionError("angles_grid", "the model needs two or more wave angles")
    n_cand = len(angles) * len(rates) * (len(temperatures) if target == "lut" else 1)
    if n_cand > MAX_CANDIDATES:
        raise OptionError("angles_grid", f"{n_cand} candidate plateaus; the limit is {MAX_CANDIDATES}")
    one = min(settle_s + 1.0 / nominal.noise.sample_rate_hz, budget_s)
    if budget_s <= settle_s + (soak_s if target == "lut" else 0.0) or budget_s < one:
        raise OptionError("budget_s", f"a budget of {budget_s:g} s is shorter than one plateau (settling {settle_s:g} s"
                          + (f" + soak {soak_s:g} s" if target == "lut" else "") + ")")
    TH, W = (v.ravel() for v in np.meshgrid(angles, rates, indexing="ij"))
    p_of_T, noise, we = nominal.p_of_T, nominal.noise, nominal.earth_rate_dps
    if target == "lut":
        if not 0 <= degree <= 6:
            raise OptionError("degree", f"must be 0..6, got {degree}")
        if len(temperatures) < degree + 1:
            raise OptionError("temperatures", f"a degree-{degree} model needs {degree + 1} or more temperatures")
        t_ref = 0.5 * (temperatures.min() + temperatures.max())
        t_scale = max(0.5 * (temperatures.max() - temperatures.min()), 1.0)
        M, groups, cand = lut_information(p_of_T, temperatures, TH, W, noise, we, degree, t_ref, t_scale)
        c = lut_gradients(p_of_T, table, degree, t_ref, t_scale)
        crit, p = "lut", None
        A = lut_jacobians(p_of_T, temperatures, TH, W, we, degree, t_ref, t_scale) if noise.has_drift else None
        baseline = lut_baseline(p_of_T, temperatures, noise, we, degree, t_ref, t_scale, c, budget_s, soak_s, settle_s)
    else:
        p = p_of_T(25.0)
        M = plateau_information(p, TH, W, noise, we)
        A = plateau_jacobians(p, TH, W, we) if noise.has_drift else None
        groups, cand = None, [(None, float(t), float(w)) for t, w in zip(TH, W)]
        crit = "theta_b" if target == "theta_b" else criterion
        c = angle_gradients(p)[1][:1] if target == "theta_b" else None
    if progress:
        progress(f"{len(M)} candidate plateaus, {M.shape[1]} parameters, target {target}"
                 + (f" ({criterion}-optimal)" if target == "products" else ""))
    try:
        r = optimise(M, crit, budget_s, settle_s, c=c, p=p, groups=groups, soak_s=soak_s if target == "lut" else 0.0,
                     drift=DriftModel.of(A, noise, budget_s) if noise.has_drift else None)
    except ValueError as err:
        raise OptionError("budget_s", str(err)) from None
    r.update(target=target, criterion_name=crit, budget_s=budget_s, settle_s=settle_s, nominal=nominal.source,
             noise=noise._asdict(), earth_rate_dps=we)
    if not r["success"]:
        return r
    used = np.flatnonzero(r["tau_s"] > 0)
    plan = {"theta_deg": [cand[i][1] for i in used], "table_rate_dps": [cand[i][2] for i in used],
            "dwell_s": [float(r["tau_s"][i] + settle_s) for i in used]}
    if target == "lut":
        plan["temperature_c"] = [cand[i][0] for i in used]
        order = np.lexsort((plan["theta_deg"], plan["temperature_c"]))
        plan = {k: [v[i] for i in order] for k, v in plan.items()}
        others = {} if baseline is None else {"thermal_plateaus_default": baseline}
    else:
        others = turntable_comparisons(p, noise, we, budget_s, settle_s, crit, c)
    r["plan"] = plan
    if target == "lut" and thermal_lag_s > 0:
        lag = lag_soak(p_of_T, temperatures, table, thermal_lag_s, math.sqrt(r["criterion"]), plan, settle_s)
        lag["left_after_given_soak_c"] = lag["largest_step_c"] * math.exp(-soak_s / thermal_lag_s)
        # the plan's (θ, Ω) mix, pooled over its temperatures, cycling along the ramps
        mix = {}
        for t, w, d in zip(plan["theta_deg"], plan["table_rate_dps"], plan["dwell_s"]):
            mix[(t, w)] = mix.get((t, w), 0.0) + d - settle_s
        n_cycle = max(len(mix), 1)
        total = sum(mix.values())
        cyc = {"theta_deg": [k[0] for k in mix], "table_rate_dps": [k[1] for k in mix],
               "dwell_s": [settle_s + v / total * n_cycle * 10.0 for v in mix.values()]}    # 10 s per plateau on average
        lag["ramp_alternative"] = ramp_plans(p_of_T, cyc, float(temperatures.min()), float(temperatures.max()),
                                             thermal_lag_s, noise, we, degree, t_ref, t_scale, c, settle_s, r["criterion"])
        if soak_s < lag["soak_needed_s"]:
            if progress:
                progress(f"thermal lag {thermal_lag_s:g} s: a soak of {soak_s:g} s leaves the resonator "
                         f"{lag['left_after_given_soak_c']:.3g} degC off; designing again with {lag['soak_needed_s']:.0f} s")
            again = design(nominal, target, budget_s, settle_s, criterion, rates, angles, temperatures, degree,
                           lag["soak_needed_s"], table, progress, thermal_lag_s)
            again["thermal_lag"] = {**again.get("thermal_lag", {}), "soak_given_s": soak_s}
            return again
        r["thermal_lag"] = lag
    r["predicted"] = {"designed": r["criterion"], **others}
    r["improvement"] = improvements(r["predicted"], crit) if others else {}
    if target == "theta_b":
        r["predicted_sd_theta_b_deg"] = {k: math.sqrt(v) for k, v in r["predicted"].items()}
    if target != "lut":
        r["predicted_with_fitted_noise"] = fitted_noise_prediction(p, plan, noise, we, settle_s)
    return r


RAMP_RATES_C_PER_MIN = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""The chamber ramp rates `ramp_plans` compares."""


def ramp_information(p_of_T, plan: dict, t_lo: float, t_hi: float, rate_c_per_min: float, noise, earth_rate_dps: float,
                     degree: int, t_ref: float, t_scale: float, settle_s: float, legs: int = 2,
                     step_c: float = 0.5) -> np.ndarray:
    """White-noise information (P + 1, P + 1) about the lut coefficients a (`lut_information`'s order) and the
    thermal lag τ_th [s] of `legs` ramps between t_lo and t_hi [°C] at R = `rate_c_per_min`, alternately heating
    and cooling, while the turntable cycles through the plan's (θ, Ω) with its dwell shares (settling dropped).
    On a ramp the resonator lags the sensor by τ dT/dt (`gyroid.thermal`), so a plateau's outputs at sensor
    temperature T are m(p(T − τ s R/60)), s = ±1 the leg's direction, and

        ∂m/∂a = J_p K(T),   ∂m/∂τ = −s (R/60) J_p p'(T),   I = Σ_legs Σ_T (60 ΔT/R) Σ_j w_j f_s J_jᵀ Σ⁻¹ J_j,

    J_p = ∂m/∂p (`plateau_jacobians`), K the basis, w_j the share of averaging time at (θ_j, Ω_j), the ramp
    cut into steps of `step_c` °C. Heating and cooling legs see τ with opposite signs, which is what
    separates it from the laws."""
    th = np.asarray(plan["theta_deg"], np.float64)
    w = np.asarray(plan["table_rate_dps"], np.float64)
    dwell = np.asarray(plan["dwell_s"], np.float64)
    share = np.maximum(dwell - settle_s, 0.0) / dwell.sum()
    Si = noise.sample_rate_hz * np.linalg.inv(noise.covariance())
    P = 5 * (degree + 1)
    info = np.zeros((P + 1, P + 1))
    secs = 60.0 * step_c / rate_c_per_min
    h = 0.25
    for T in np.arange(t_lo + 0.5 * step_c, t_hi, step_c):
        Jp = plateau_jacobians(p_of_T(T), th, w, earth_rate_dps)                       # (n, 2, 5)
        Ja = np.einsum("nab,bj->naj", Jp, np.kron(np.eye(5), (((T - t_ref) / t_scale) ** np.arange(degree + 1))[None, :]))
        Jt = np.einsum("nab,b->na", Jp, (p_of_T(T + h) - p_of_T(T - h)) / (2 * h))
        for leg in range(legs):
            s = 1.0 if leg % 2 == 0 else -1.0
            J = np.concatenate([Ja, (-s * rate_c_per_min / 60.0 * Jt)[..., None]], axis=2)
            info += secs * np.einsum("n,nai,ab,nbj->ij", share, J, Si, J)
    return info


def ramp_plans(p_of_T, plan: dict, t_lo: float, t_hi: float, tau_s: float, noise, earth_rate_dps: float, degree: int,
               t_ref: float, t_scale: float, c: np.ndarray, settle_s: float, target: float,
               rates=RAMP_RATES_C_PER_MIN) -> dict:
    """Two-leg ramp plans (`ramp_information`): the lut criterion (mean var θ_B + var θ_MK over the table rows c,
    with τ_th fitted: the coefficients' block of I⁻¹) and the duration (a soak of 3τ at the start, so that the
    resonator starts at the chamber's temperature, then the legs) at each rate of `rates` (``compared``), and
    the rate that meets `target` (the soak plan's criterion): the laws' information is time per degree, so the
    criterion is nearly ∝ R, and R ← R·target/criterion(R) converges in a few steps (clamped to 0.01–50 °C/min;
    ``meets_soak_plan`` False when the clamp stops it)."""
    span = float(t_hi - t_lo)

    def row(R):
        I = ramp_information(p_of_T, plan, t_lo, t_hi, R, noise, earth_rate_dps, degree, t_ref, t_scale, settle_s)
        cov = np.linalg.pinv(I)
        P = I.shape[0] - 1
        return {"rate_c_per_min": float(R), "criterion_deg2": float(np.mean(np.einsum("kn,nm,km->k", c, cov[:P, :P], c))),
                "tau_th_stderr_s": float(np.sqrt(max(cov[P, P], 0.0))),
                "duration_s": 3.0 * tau_s + 2.0 * span / R * 60.0, "lag_offset_c": tau_s * R / 60.0}

    rows = [row(R) for R in rates]
    best = rows[int(np.argmin([abs(math.log(r["criterion_deg2"] / target)) for r in rows]))]
    for _ in range(4):
        R = float(np.clip(best["rate_c_per_min"] * target / best["criterion_deg2"], 0.01, 50.0))
        best = row(R)
    return {"legs": 2, **best, "soak_start_s": 3.0 * tau_s,
            "meets_soak_plan": bool(best["criterion_deg2"] <= 1.01 * target), "compared": rows,
            "how": "a chamber programme of two legs (heating, cooling) at that rate, the plan's plateaus cycling; "
                   "gyroid synth thermal --plan ramps writes one; gyroid lut --thermal-lag-s auto fits tau_th"}


def lag_soak(p_of_T, temperatures, table, tau_s: float, sigma_deg: float, plan: dict, settle_s: float) -> dict:
    """What a thermal lag τ_th [s] asks of a soak plan (`design`): after the largest temperature step ΔT the
    resonator approaches as ΔT e^{−t/τ}; it must come within ε = 0.1 σ / max |dθ/dT| (θ_B and θ_MK over the
    table, σ the plan's predicted rms error of the angles), so soak ≥ τ ln(ΔT/ε). `design` adds the
    alternative, two ramps with the lag fitted (`ramp_plans`)."""
    T = np.asarray(table, dtype=np.float64)
    h = 0.5

    def angles(t):
        return angle_gradients(p_of_T(float(t)))[0][:2]

    slope = max(float(np.max(np.abs(angles(t + h) - angles(t - h)))) / (2 * h) for t in T)
    eps = 0.1 * sigma_deg / max(slope, 1e-12)
    steps = np.diff(np.sort(np.unique(temperatures)))
    dT = float(steps.max()) if len(steps) else 0.0
    need = tau_s * math.log(max(dT / eps, 1.0))
    return {"tau_s": float(tau_s), "largest_step_c": dT, "epsilon_c": float(eps), "max_angle_slope_deg_per_c": slope,
            "soak_needed_s": float(need), "left_after_given_soak_c": None}


def fitted_noise_prediction(p: np.ndarray, plan: dict, noise: ChannelNoise, earth_rate_dps: float,
                            settle_s: float) -> dict:
    """Standard errors of θ_B and θ_MK [°] that `gyroid fit` will report on `plan` run in its order, under
    the full noise model (white, flicker and random walk of the nominal's `ChannelNoise`;
    `gyroid.drift.plan_covariance`): GLS, Cov(p) = (JᵀC⁻¹J)⁻¹. The optimiser's criterion is the white-noise
    one (additive over plateaus); drift correlates the plateaus, and this is what it costs."""
    from .drift import plan_covariance

    J = _jacobian_fn()
    Jp = np.vstack([np.asarray(J(p, t, w + earth_rate_dps)) for t, w in zip(plan["theta_deg"], plan["table_rate_dps"])])
    C = plan_covariance(noise, np.asarray(plan["dwell_s"]), settle_s)
    cov = np.linalg.inv(Jp.T @ np.linalg.solve(C, Jp))
    (_, _), g = angle_gradients(p)
    var = np.einsum("kn,nm,km->k", g, cov, g)
    white = np.linalg.inv(Jp.T @ np.linalg.solve(plan_covariance(noise._replace(flicker_x=0.0, rw_x=0.0, flicker_y=0.0,
                                                                                   rw_y=0.0), np.asarray(plan["dwell_s"]),
                                                                 settle_s), Jp))
    var_w = np.einsum("kn,nm,km->k", g, white, g)
    return {"theta_b_sd_deg": float(math.sqrt(var[0])), "theta_mk_sd_deg": float(math.sqrt(var[1])),
            "theta_b_sd_white_only_deg": float(math.sqrt(var_w[0])),
            "noise_model": {k: float(v) for k, v in noise._asdict().items()},
            "note": "GLS on the plan's plateau means in the plan's order, with the fit's flicker and random walk"
                    if noise.has_drift else "the nominal has no drift: white noise only"}


def population_plan(population: dict, target_sigma_deg: float, temperatures=tuple(range(-40, 71, 10)),
                    soak_s: float = 1800.0, table=tuple(range(-40, 71, 5)), quantity: str = "theta_b_deg",
                    max_subsets: int = 5000) -> dict:
    """The shortest chamber plan that reaches `target_sigma_deg` on the 1σ of `quantity` everywhere on `table`,
    for a unit calibrated with the population model as prior (`gyroid lut --population-prior`).

    A plan is a set of n chamber temperatures from `temperatures`, each soaked `soak_s` and then run through the
    fleet's plan (the θ and rate settings of the units the population was built from) for an averaging time t, so
    that the unit's estimate at each has 1σ s = σ₁(T)/√t (σ₁: the model's ``sigma_one_second_at``). Its predicted 1σ
    on the table is the posterior's, `gyroid.population.CurveModel.condition`, which does not depend on the data.
    For each n the set is the best at the fleet's own averaging time (``dwell_s``) of all C(N, n) (the best of the
    previous n plus one temperature when there are more than `max_subsets`), and t the shortest (bisection) that meets the target; the plan is the n of least
    total time n·(soak_s + t). Below the floor the population leaves (the nugget, t → ∞), no plan exists.
    """
    from itertools import combinations

    from .errors import OptionError

    m = population["models"][quantity]
    s1 = m.sigma_one_second
    if not s1:
        raise OptionError("population_prior", f"the population model of {quantity} has no sigma_one_second")
    cand = np.unique(np.asarray(temperatures, dtype=np.float64))
    grid = np.asarray(table, dtype=np.float64)
    s1_c = m.sigma_one_second_at(cand)

    def max_sigma(idx, t):
        idx = list(idx)
        return float(m.condition(cand[idx], None, s1_c[idx] / math.sqrt(t), grid)["sigma"].max())

    t_lo, t_hi = 1.0, 1e7
    t_ref = m.dwell_s or t_hi
    floor = max_sigma(np.arange(len(cand)), t_hi)        # every temperature, the longest averaging searched
    if target_sigma_deg <= floor:
        raise OptionError("target_sigma_deg", f"{target_sigma_deg:g} deg is below what the population model allows "
                                              f"with every candidate temperature ({floor:.4g} deg, its nugget "
                                              f"{m.nugget:.3g} deg included)")
    rows, best_prev = [], None
    from math import comb

    for n in range(1, len(cand) + 1):
        if comb(len(cand), n) <= max_subsets:
            sets = [list(c) for c in combinations(range(len(cand)), n)]
        else:
            sets = [sorted(best_prev + [j]) for j in range(len(cand)) if j not in best_prev]
        scores = [max_sigma(s, t_ref) for s in sets]
        best = sets[int(np.argmin(scores))]
        best_prev = best
        if max_sigma(best, t_hi) > target_sigma_deg:
            rows.append({"temperatures": int(n), "temperatures_c": cand[best].tolist(), "dwell_s": None,
                         "total_s": None, "max_sigma_deg": max_sigma(best, t_hi)})
            continue
        lo, hi = math.log(t_lo), math.log(t_hi)
        if max_sigma(best, t_lo) <= target_sigma_deg:
            hi = lo
        for _ in range(60):
            if hi - lo < 1e-4:
                break
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if max_sigma(best, math.exp(mid)) <= target_sigma_deg else (mid, hi)
        t = math.exp(hi)
        rows.append({"temperatures": int(n), "temperatures_c": cand[best].tolist(), "dwell_s": t,
                     "total_s": n * (soak_s + t), "max_sigma_deg": max_sigma(best, t)})
    feasible = [r for r in rows if r["total_s"] is not None]
    if not feasible:
        raise OptionError("target_sigma_deg", f"{target_sigma_deg:g} deg is not reached by any plan within "
                                              f"{t_hi:g} s of averaging per temperature (best {floor:.4g} deg)")
    choice = min(feasible, key=lambda r: r["total_s"])
    return {"target": "lut", "quantity": quantity, "target_sigma_deg": float(target_sigma_deg), "soak_s": float(soak_s),
            "plan": choice, "by_count": rows, "floor_deg": floor, "sigma_one_second": s1,
            "population_units": m.n_units, "table_c": grid.tolist()}

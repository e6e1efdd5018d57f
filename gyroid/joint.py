"""Absolute parameters: the turntable products joined with ring-down (and whole-angle) records.

Turntable data fix five independent products, q = (k_D_x, k_D_y, D_x d_xx, D_y d_yy, D_x d_xy)
(docs/physics.md §5). The turntable model is linear in the products and the fit's noise model is
Gaussian, so its likelihood in q is the Gaussian N(q̂, Σ_q) of `gyroid fit` (to first order in the
constraint). That Gaussian is the turntable term here.

Ring-down records (`gyroid.resonator`, module docstring). A record r decays freely from the
pickoff amplitudes o_r, which are two nuisance parameters per record:

    (x_out, y_out)(t) = P expm(−C t/2) P⁻¹ o_r,    P = diag(P_x, P_y) = diag(D_y, D_x),
    C = [[d_xx, d_xy], [d_xy, d_yy]]  [1/s].

The exponential is evaluated through the eigen-decomposition of C. Assumed: no frequency split during the
decay (docs/physics.md §5): a residual split turns in-phase amplitude into quadrature, which the in-phase
records cannot tell from damping (a 0.01 Hz split moved every parameter by 10σ in a blind review, unflagged). A ring-down gives d_xx, d_yy
and d_xy absolutely. Through the asymmetry of P C P⁻¹ it also gives P_x/P_y = D_y/D_x, which must
agree with the turntable's k_D_y/k_D_x: `ratio_check` reports that agreement. Then
D_x = (D_x d_xx)/d_xx, and the gauge is pinned.

A whole-angle record adds k: the mechanical angle ½ atan2(y_out/P_y, x_out/P_x) precesses at
−(k/2)(Ω_table + Ω_E sin φ). The slope is a least-squares fit; its error comes from the residual
scatter, with an allowance for damping-induced drift when the damping is anisotropic (one rate only).

All parameters are solved jointly by optimistix (Levenberg–Marquardt) on the whitened residuals. The
ring-down noise σ per channel is the RMS of a first ring-down-only fit. Covariance: (JᵀJ)⁻¹ at the
solution. τ₁, τ₂, θ_τ follow from C, and Q = π f τ when the resonant frequency f is given.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from ._jax import jax, jnp, on_device, solver_status, status_code, traced_once
from ._threads import on_one_blas_thread
from .constants import DEG
from .model import products
from .params import PARAM_NAMES, Params


def _decay(C, ratio, t, o):
    """(n, 2) pickoff signals of a free decay: P expm(−Ct/2) P⁻¹ o with P ∝ diag(ratio, 1)."""
    lam, V = jnp.linalg.eigh(C)
    E = jnp.einsum("ij,nj,kj->nik", V, jnp.exp(-0.5 * t[:, None] * lam[None, :]), V)
    Pm = jnp.array([ratio, 1.0])
    return jnp.einsum("i,nik,k->ni", Pm, E, o / Pm)


def _stacked(records, scale=None):
    """The records as padded arrays: t (R, n), y (R, n, 2) (divided by `scale` per channel), and a mask (R, n) of
    the real samples, so that the residuals of all records are one vectorised computation (one compiled body,
    whatever the number of records; padded rows are zero and add nothing to χ² or the Jacobian)."""
    n = max(len(r["t"]) for r in records)
    T = np.zeros((len(records), n))
    Y = np.zeros((len(records), n, 2))
    mask = np.zeros((len(records), n))
    for i, r in enumerate(records):
        m = len(r["t"])
        T[i, :m], mask[i, :m] = r["t"], 1.0
        T[i, m:] = r["t"][-1]
        Y[i, :m] = np.stack([r["x"], r["y"]], axis=1) / (1.0 if scale is None else scale)
    return on_device(T), on_device(Y), on_device(mask)


def _records_residual(C, ratio, o, T, Y, mask, rms=1.0):
    """(decay − y) of every record, padded rows zero, flattened: o (R, 2) the initial states."""
    d = jax.vmap(lambda t, oi: _decay(C, ratio, t, oi))(T, o) / rms
    return ((d - Y) * mask[:, :, None]).ravel()


def _products5(p):
    """The five independent products of the parameters p (Params order): `gyroid.model.products`, less D_y d_xy."""
    return jnp.stack(products(Params(*(p[i] for i in range(6))))[:5])


def _damping(p):
    return jnp.array([[p[3], p[5]], [p[5], p[4]]])


def _linear_start(records, lag: int = 5):
    """Start values from the one-step map y(t + Δ) = M y(t), M = expm(−A Δ/2), A = P C P⁻¹, fitted by linear
    least squares over all records: d_xx = A₀₀, d_yy = A₁₁, d_xy = ±√(A₀₁A₁₀), P_x/P_y = √(A₀₁/A₁₀)."""
    from scipy.linalg import logm

    Y0, Y1, dts = [], [], []
    for r in records:
        y = np.stack([r["x"], r["y"]], axis=1)
        Y0.append(y[:-lag])
        Y1.append(y[lag:])
        dts.append(np.median(np.diff(r["t"])) * lag)
    Y0, Y1 = np.concatenate(Y0), np.concatenate(Y1)
    M = np.linalg.lstsq(Y0, Y1, rcond=None)[0].T
    A = np.real(-2.0 * logm(M) / float(np.median(dts)))
    prod = A[0, 1] * A[1, 0]
    ratio = math.sqrt(A[0, 1] / A[1, 0]) if prod > 0 else 1.0
    d_xy = math.copysign(math.sqrt(prod), A[0, 1]) if prod > 0 else 0.5 * (A[0, 1] + A[1, 0])
    o0 = [np.array([r["x"][0], r["y"][0]]) for r in records]
    return np.concatenate([[A[0, 0], A[1, 1], d_xy, ratio], *o0])


def _ringdown_residual(v, T, Y, mask):
    C = jnp.array([[v[0], v[2]], [v[2], v[1]]])
    return _records_residual(C, v[3], v[4:].reshape(-1, 2), T, Y, mask)


@traced_once
@partial(jax.jit, static_argnames=("max_steps",))
def _ringdown_solve(x0, T, Y, mask, max_steps: int):
    """Levenberg–Marquardt on `_ringdown_residual`, compiled once per set of record shapes (the persistent
    compile cache then serves a second run); returns the solution, status (`status_code`) and the residual there."""
    import optimistix as optx

    sol = optx.least_squares(lambda v, _: _ringdown_residual(v, T, Y, mask),
                             optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12), x0, max_steps=max_steps, throw=False)
    return sol.value, status_code(sol.result), _ringdown_residual(sol.value, T, Y, mask)


@on_one_blas_thread
def ringdown_only(records, x0=None, max_steps: int = 200):
    """Least squares of the ring-down records alone: (d_xx, d_yy, d_xy, P_x/P_y, o_r…), the per-channel RMS
    of the residuals and the solver's status (an `optimistix.RESULTS`)."""
    T, Y, mask = _stacked(records)
    if x0 is None:
        x0 = _linear_start(records)
    value, code, resid = _ringdown_solve(on_device(np.asarray(x0, np.float64)), T, Y, mask, max_steps=max_steps)
    result = solver_status(code)
    keep = np.asarray(mask).ravel() > 0
    r = np.asarray(resid).reshape(-1, 2)[keep]
    return np.asarray(value), np.sqrt(np.mean(r**2, axis=0)), result


def whole_angle_k(wa: dict, ratio: float, earth_rate_dps: float) -> dict:
    """k from a whole-angle record: θ_m = ½ atan2(y/P_y, x/P_x) and θ̇ = −(k/2)Ω + b (module docstring).

    Each segment of constant table rate gives a slope θ̇_i. With two or more distinct rates, θ̇_i = −(k/2)Ω_i + b
    is fitted, and the intercept b takes the damping-induced drift, which does not depend on the sign of Ω.
    With one rate b cannot be separated: it is set to 0 and the result is flagged.
    """
    t, x, y, rate = (np.asarray(wa[k], np.float64) for k in ("t", "x", "y", "rate"))
    th = np.degrees(0.5 * np.unwrap(np.arctan2(y, x / ratio)))     # P_x/P_y = ratio
    seg = np.r_[0, np.flatnonzero(np.diff(rate) != 0) + 1, len(t)]
    slopes, oms, ses = [], [], []
    for a0, b0 in zip(seg[:-1], seg[1:]):
        if b0 - a0 < 10:
            continue
        cut = a0 + (b0 - a0) // 10                                  # drop the first 10 % (loop transient)
        A = np.stack([np.ones(b0 - cut), t[cut:b0]], axis=1)
        coef = np.linalg.lstsq(A, th[cut:b0], rcond=None)[0]
        res = th[cut:b0] - A @ coef
        cov = np.sum(res**2) / max(b0 - cut - 2, 1) * np.linalg.inv(A.T @ A)
        slopes.append(coef[1]); ses.append(math.sqrt(cov[1, 1])); oms.append(rate[a0] + earth_rate_dps)
    slopes, oms, ses = np.array(slopes), np.array(oms), np.array(ses)
    if len(np.unique(np.round(oms, 9))) >= 2:
        A = np.stack([np.ones_like(oms), oms], axis=1) / ses[:, None]
        coef = np.linalg.lstsq(A, slopes / ses, rcond=None)[0]
        cov = np.linalg.inv(A.T @ A)
        resid = (slopes - np.stack([np.ones_like(oms), oms], axis=1) @ coef) / ses
        infl = max(1.0, float(np.sum(resid**2) / max(len(oms) - 2, 1))) if len(oms) > 2 else 1.0
        return {"k": float(-2 * coef[1]), "stderr": float(2 * math.sqrt(cov[1, 1] * infl)), "drift_dps": float(coef[0]),
                "segments": int(len(oms)), "drift_separated": True}
    k = -2 * slopes / oms
    return {"k": float(np.mean(k)), "stderr": float(2 * np.sqrt(np.mean((ses / oms) ** 2) / len(k))),
            "segments": int(len(oms)), "drift_separated": False,
            "warning": "one table rate only: the damping-induced drift is not separated from -(k/2) Omega"}


def anisotropy_bias(wa_rates_dps, k: float, h_per_s: float) -> float:
    """Relative bias of k from whole-angle slopes under damping anisotropy h = 1/τ₁ − 1/τ₂: the angle-dependent
    drift A sin 4θ (A ≈ h/4) slows the mean precession to √((kΩ/2)² − A²), a relative −A²/(2(kΩ/2)²) at the
    slowest |Ω| (second order; it does not cancel between ±Ω)."""
    om = np.min(np.abs(np.asarray(wa_rates_dps, np.float64))) * DEG
    return float((h_per_s / 4) ** 2 / (2 * (0.5 * k * om) ** 2)) if om > 0 else math.inf


def records_from_log(rd) -> list[dict]:
    """Ring-down records of a `gyroid.log.Log` (RINGDOWN_COLUMNS): per record, time from its first sample."""
    from .errors import InputError

    records = []
    for rec in np.unique(rd["record"]):
        sel = rd["record"] == rec
        if np.count_nonzero(np.diff(sel.astype(np.int8)) == 1) + int(sel[0]) > 1:
            again = int(np.flatnonzero(np.diff(sel.astype(np.int8)) == 1)[-1]) + 1
            raise InputError(*rd.where(again), f"record {rec:g} appears again after other records: each record "
                                               "must be one block of rows")
        if sel.sum() < 5:
            raise InputError(*rd.where(int(np.argmax(sel))), f"record {rec:g} has fewer than 5 samples")
        t = rd["time_s"][sel]
        records.append({"t": t - t[0], "x": rd["x_out"][sel], "y": rd["y_out"][sel]})
    return records


def whole_angle_from_log(w) -> dict:
    """The whole-angle record of a `gyroid.log.Log` (WHOLE_ANGLE_COLUMNS) as `fit_joint` takes it."""
    return {"t": w["time_s"], "x": w["x_out"], "y": w["y_out"], "rate": w["table_rate_dps"]}


def _joint_residual(v, T, Y, mask, rms_j, L5, q5, wa_k, wa_se, with_wa: bool):
    """The joint fit's rows (`fit_joint`): the five products against the turntable's (whitened), every ring-down
    record against its decay (in units of the records' rms; `_stacked`), and k against the whole-angle value."""
    p = v[:6]
    parts = [L5 @ (_products5(p) - q5), _records_residual(_damping(p), p[2] / p[1], v[6:].reshape(-1, 2), T, Y, mask,
                                                          rms_j)]
    if with_wa:
        parts.append(jnp.atleast_1d((p[0] - wa_k) / wa_se))
    return jnp.concatenate(parts)


@traced_once
@partial(jax.jit, static_argnames=("with_wa", "max_steps"))
def _joint_solve(x0, scale, T, Y, mask, rms_j, L5, q5, wa_k, wa_se, with_wa: bool, max_steps: int):
    """Levenberg–Marquardt on `_joint_residual` in units of `scale`, compiled once per set of record shapes;
    returns the solution, status (`status_code`), steps, the Jacobian and the residual there."""
    import optimistix as optx

    def f(u, _):
        return _joint_residual(u * scale, T, Y, mask, rms_j, L5, q5, wa_k, wa_se, with_wa)

    # 1e-9 relative is far below the statistical precision (~1e-4); tighter, LM can stall at round-off (optimistix #195)
    sol = optx.least_squares(f, optx.LevenbergMarquardt(rtol=1e-9, atol=1e-9), jnp.ones_like(x0), max_steps=max_steps,
                             throw=False)
    v = sol.value * scale
    res = lambda w: _joint_residual(w, T, Y, mask, rms_j, L5, q5, wa_k, wa_se, with_wa)  # noqa: E731
    return v, status_code(sol.result), sol.stats["num_steps"], jax.jacfwd(res)(v), res(v)


@on_one_blas_thread
def fit_joint(products_hat, cov_products, records, whole_angle=None, earth_rate_dps: float = 0.0,
              resonant_frequency_hz: float | None = None, max_steps: int = 300) -> dict:
    """Joint least squares (module docstring). `products_hat`, `cov_products`: the six products of a turntable
    fit and their covariance (report units); `records`: dicts t, x, y per ring-down record."""
    import optimistix as optx

    q6 = np.asarray(products_hat, np.float64)
    idx = [0, 1, 2, 3, 4]
    S5 = np.asarray(cov_products, np.float64)[np.ix_(idx, idx)]
    L5 = np.linalg.cholesky(np.linalg.inv(S5)).T
    rd, rms, _ = ringdown_only(records)
    d_xx, d_yy, d_xy, ratio = rd[:4]
    D_x = q6[2] / d_xx
    D_y = D_x * q6[1] / q6[0]
    k = q6[0] / (D_x * DEG)
    o = rd[4:]
    x0 = np.concatenate([[k, D_x, D_y, d_xx, d_yy, d_xy], o])
    T, Y, mask = _stacked(records, rms)
    rms_j = on_device(rms)
    wa = None
    if whole_angle is not None:
        wa = whole_angle_k(whole_angle, D_y / D_x, earth_rate_dps)
        h = math.hypot(0.5 * (d_xx - d_yy), d_xy)                   # 1/τ₁ − 1/τ₂ (half the eigenvalue gap of C)
        wa["anisotropy_bias_rel"] = anisotropy_bias(whole_angle["rate"], wa["k"], h)
        wa["stderr_incl_bias"] = math.hypot(wa["stderr"], wa["anisotropy_bias_rel"] * wa["k"])
        wa["stderr"] = wa["stderr_incl_bias"]

    wa_k, wa_se = (float(wa["k"]), float(wa["stderr"])) if wa is not None else (0.0, 0.0)
    v, code, steps, J, r = _joint_solve(on_device(x0), on_device(np.abs(x0) + 1e-12), T, Y, mask, rms_j,
                                        on_device(L5), on_device(q6[:5]), wa_k, wa_se, with_wa=wa is not None,
                                        max_steps=max_steps)
    sol_ok, n_steps = bool(solver_status(code) == optx.RESULTS.successful), int(steps)
    v, J, r = np.asarray(v), np.asarray(J), np.asarray(r)
    real = np.r_[np.ones(5, bool), np.repeat(np.asarray(mask).ravel() > 0, 2), np.ones(len(r) - 5 - mask.size * 2, bool)]
    J, r = J[real], r[real]                     # the padded rows are zero: out of the row count
    dof = max(len(r) - len(v), 1)
    cov = np.linalg.inv(J.T @ J)
    p, cp = v[:6], cov[:6, :6]
    se = np.sqrt(np.diag(cp))
    h = math.hypot(0.5 * (p[3] - p[4]), p[5])
    mean = 0.5 * (p[3] + p[4])
    tau1, tau2 = 2.0 / (mean + h), 2.0 / (mean - h)
    out = {
        "converged": sol_ok, "solver_steps": n_steps,
        "parameters": {n: {"value": float(x), "stderr": float(e)} for n, x, e in zip(PARAM_NAMES, p, se)},
        "covariance": {"names": list(PARAM_NAMES), "matrix": cp},
        "chi2": float(r @ r), "dof": int(dof), "ringdown_rms": {"x": float(rms[0]), "y": float(rms[1])},
        "ratio_check": {"P_x/P_y from ring-down alone": float(ratio), "D_y/D_x from the turntable": float(q6[1] / q6[0]),
                        "note": "the ring-down pickoff ratio P_x/P_y must equal the turntable's D_y/D_x "
                                "(gyroid/resonator.py): the paper's D_x is the Y pickoff gain"},
        "tau1_s": tau1, "tau2_s": tau2, "theta_tau_deg": 0.5 * math.degrees(math.atan2(p[5], 0.5 * (p[3] - p[4]))),
        "whole_angle": wa,
    }
    if resonant_frequency_hz:
        out["Q1"], out["Q2"] = math.pi * resonant_frequency_hz * tau1, math.pi * resonant_frequency_hz * tau2
    return out

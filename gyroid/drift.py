"""Covariance of plateau means under white noise plus Gauss–Markov bias drift, and its REML estimate.

Noise model of each channel c (output units): white noise, whose pooled within-plateau covariance
S (2×2, with the channel correlation) gives Var(plateau mean) = S/n_i, plus a stationary
first-order Gauss–Markov drift m_c(t) with variance s_c² and correlation time τ_c,
Cov(m_c(t), m_c(t')) = s_c² exp(−|t − t'|/τ_c), independent between channels and between files.
Averaging m_c over the kept intervals [a_i, a_i + L_i] of plateaus i and j (a_j ≥ a_i + L_i) gives

    Cov_ij = s² τ² (1 − e^{−L_i/τ})(1 − e^{−L_j/τ}) e^{−(a_j − a_i − L_i)/τ} / (L_i L_j)
    Var_i  = 2 s² τ² (L_i/τ − 1 + e^{−L_i/τ}) / L_i²

Short τ makes it an independent plateau-level excess (≈ 2s²τ/L); long τ covers random-walk-like
drift over the whole run, whose errors are correlated from plateau to plateau and do not average
down. (s_c, τ_c) are estimated by restricted maximum likelihood (REML) from the plateau
residuals, which accounts for the degrees of freedom the fitted parameters absorb.
"""

from __future__ import annotations

import math

import numpy as np

from .reduction import Plateaus


def _x_minus_1_plus_exp_minus_x(x):
    """x − 1 + e^{−x}, accurate for small x."""
    x = np.asarray(x, dtype=np.float64)
    small = x < 1e-4
    xs = np.where(small, x, 0.0)
    series = xs**2 / 2 - xs**3 / 6 + xs**4 / 24
    return np.where(small, series, x + np.expm1(-np.where(small, 1.0, x)))


def drift_covariance(start_s, length_s, group, sigma, tau_s) -> np.ndarray:
    """Covariance (N, N) of interval means of a Gauss–Markov process (formulas in the module docstring).

    `group` labels independent clocks (files); plateaus in different groups are uncorrelated.
    """
    a, L = np.asarray(start_s, float), np.asarray(length_s, float)
    x = L / tau_s
    shrink = -np.expm1(-x) / x                              # (1 − e^{−L/τ}) τ / L
    ends = a + L
    earlier_end = np.where(a[:, None] <= a[None, :], ends[:, None], ends[None, :])
    gap = np.maximum(np.maximum.outer(a, a) - earlier_end, 0.0)
    cov = np.outer(shrink, shrink) * np.exp(-gap / tau_s)
    cov[cov < 1e-30] = 0.0  # negligible, and denormal floats would make the Cholesky 20x slower
    np.fill_diagonal(cov, 2.0 * _x_minus_1_plus_exp_minus_x(x) / x**2)
    return sigma**2 * np.where(np.equal.outer(group, group), cov, 0.0)


FLICKER_TERMS_PER_DECADE = 2


def flicker_taus(pl: Plateaus) -> np.ndarray:
    """Correlation times [s] of the Gauss–Markov terms whose sum stands for flicker noise: log-spaced,
    `FLICKER_TERMS_PER_DECADE` per decade, from a tenth of the shortest plateau to ten times the run."""
    span = max(float(np.ptp(pl.t_kept_s + pl.kept_s)), float(pl.kept_s.max()))
    lo, hi = math.log10(0.1 * pl.kept_s.min()), math.log10(10.0 * span)
    return 10.0 ** np.linspace(lo, hi, max(int(round((hi - lo) * FLICKER_TERMS_PER_DECADE)) + 1, 2))


def flicker_weight(floor: float) -> float:
    """Variance s² of each term of the flicker mixture for an Allan-deviation floor `floor` [output].

    A Gauss–Markov term (variance s², time τ) has the one-sided PSD 4s²τ/(1 + (2πfτ)²); m terms per decade
    of τ sum to h/f with h = s² m / ln 10 between the extreme 1/(2πτ); flicker h/f has the ADEV floor
    σ_A² = 2 ln 2 · h. Hence s² = σ_A² ln 10 / (2 ln 2 · m).
    """
    return floor**2 * math.log(10.0) / (2.0 * math.log(2.0) * FLICKER_TERMS_PER_DECADE)


def flicker_basis(pl: Plateaus) -> np.ndarray:
    """Σ_j of the unit-variance Gauss–Markov interval-mean covariances over `flicker_taus` (N, N): the
    flicker term of one channel is `flicker_weight`(floor) times this matrix."""
    return sum(drift_covariance(pl.t_kept_s, pl.kept_s, pl.file, 1.0, tau) for tau in flicker_taus(pl))


def plateau_covariance(pl: Plateaus, S: np.ndarray, drift: dict | None, basis: np.ndarray | None = None) -> np.ndarray:
    """Covariance (2N, 2N) of the plateau means, ordered [x_0, y_0, x_1, y_1, …].

    `drift` holds per channel a Gauss–Markov term (``sigma_x``, ``tau_x_s``, …) and optionally a flicker
    floor (``flicker_x``, ``flicker_y`` [output]: the Allan-deviation floor of 1/f bias noise, modelled by
    the log-spaced Gauss–Markov mixture of `flicker_taus` and `flicker_weight`). `basis`: a precomputed
    `flicker_basis(pl)`, for repeated calls.
    """
    n = len(pl)
    C = np.zeros((2 * n, 2 * n))
    idx = np.arange(n)
    for c in (0, 1):
        for d in (0, 1):
            C[2 * idx + c, 2 * idx + d] = S[c, d] / pl.n
    if drift:
        for c, ch in ((0, "x"), (1, "y")):
            s, tau = drift[f"sigma_{ch}"], drift[f"tau_{ch}_s"]
            if s > 0:
                C[c::2, c::2] += drift_covariance(pl.t_kept_s, pl.kept_s, pl.file, s, tau)
            fl = drift.get(f"flicker_{ch}", 0.0)
            if fl > 0:
                if basis is None:
                    basis = flicker_basis(pl)
                C[c::2, c::2] += flicker_weight(fl) * basis
    return C


def neg_reml(C: np.ndarray, e: np.ndarray, J: np.ndarray) -> float:
    """−log REML likelihood (up to a constant) of residuals e (2N,) with model Jacobian J (2N, p)."""
    from scipy.linalg import solve_triangular

    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return 1e300
    Ab = solve_triangular(L, np.column_stack([J, e]), lower=True, check_finite=False)
    A, b = Ab[:, :-1], Ab[:, -1]
    M = A.T @ A
    sign, logdet_m = np.linalg.slogdet(M)
    if sign <= 0:
        return 1e300
    Atb = A.T @ b
    quad = b @ b - Atb @ np.linalg.solve(M, Atb)
    return 0.5 * (2 * np.log(np.diag(L)).sum() + logdet_m + quad)


def estimate_drift(pl: Plateaus, S: np.ndarray, e: np.ndarray, J: np.ndarray, start: dict | None = None) -> dict:
    """REML estimate of the drift per channel: a Gauss–Markov term (σ, τ) and a flicker floor, from the plateau
    residuals e (N, 2) and the Jacobian J (2N, p).

    Search box: τ from a tenth of the shortest plateau to ten times the run; σ and the flicker floor from
    10⁻³ to 10³ times the white-noise standard error of a plateau mean. A value at its lower bound means
    that term is not seen.
    """
    from scipy.optimize import minimize
    from threadpoolctl import threadpool_limits

    se = np.sqrt(np.diag(S) / pl.n.mean())
    span = max(float(np.ptp(pl.t_kept_s + pl.kept_s)), float(pl.kept_s.max()))
    lo_tau, hi_tau = math.log(0.1 * pl.kept_s.min()), math.log(10.0 * span)
    amp = lambda c: (math.log(1e-3 * se[c]), math.log(1e3 * se[c]))  # noqa: E731
    bounds = [amp(0), (lo_tau, hi_tau), amp(0), amp(1), (lo_tau, hi_tau), amp(1)]
    ev = e.ravel()
    keys = ("sigma_x", "tau_x_s", "flicker_x", "sigma_y", "tau_y_s", "flicker_y")

    def as_dict(h):
        return dict(zip(keys, np.exp(h).tolist()))

    basis = flicker_basis(pl)

    def f(h):
        return neg_reml(plateau_covariance(pl, S, as_dict(h), basis), ev, J)

    lower = np.array([b[0] for b in bounds])
    upper = np.array([b[1] for b in bounds])
    if start:
        h0 = np.log([max(start.get(k, 0.0), 1e-300) for k in keys])
        candidates = [np.clip(h0, lower, upper)]
    else:
        candidates = [np.array([math.log(se[0]), t, math.log(1e-2 * se[0]), math.log(se[1]), t, math.log(1e-2 * se[1])])
                      for t in (math.log(pl.kept_s.mean()), math.log(0.3 * span))]
        candidates.append(np.array([lower[0], lo_tau, math.log(se[0]), lower[3], lo_tau, math.log(se[1])]))
    # The matrices are small: multi-threaded BLAS only contends with JAX's threads (10x slower on 2 cores).
    with np.errstate(all="ignore"), threadpool_limits(1, user_api="blas"):
        best = min((minimize(f, c, method="L-BFGS-B", bounds=bounds) for c in candidates), key=lambda r: r.fun)
    h = best.x
    white = f(np.where([k.startswith(("sigma", "flicker")) for k in keys], lower, h))
    return {**as_dict(h), "neg_reml": float(best.fun), "neg_reml_no_drift": float(white),
            "optimizer": "scipy L-BFGS-B", "optimizer_success": bool(best.success)}

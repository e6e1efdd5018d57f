"""The control-loop transient after each set-point change, measured from the log itself (pure numpy).

After a change of (θ, Ω) the outputs move from the previous plateau's level to the new one. Averaging
a plateau that still holds part of that transient biases its mean by a multiple of the step, the
same sign for every plateau after a step of the same sign: not noise, a misfit that no error bar
covers. This module estimates the transient without any model of the gyro:

- every plateau's level is the mean of its second half; the step into plateau i is
  Δ_i = level_{i−1} − level_i (0 where plateau i − 1 is in another file or not adjacent in time);
- the pooled transient profile, per channel and sample k after the change, is
  g_k = Σ_i Δ_i (z_{i,k} − level_i) / Σ_i Δ_i², with standard error √(S/ΣΔ_i²) (S: the white
  per-sample variance, pooled over the second halves);
- a transient is *detected* when Σ_k (g_k/se_k)² over the first half of the shortest plateau exceeds
  its χ² 0.1 % point, or when the matched filter max_τ (b_τ·g)²/(b_τ·b_τ se²), b_τ,k = e^{−kΔt/τ}, exceeds
  its own 0.1 % point (`matched_filter_threshold`; it sees a short, small transient that the χ² over the
  whole half-plateau dilutes, such as what a DAQ that drops the first 10τ leaves); then g_k = a e^{−k Δt/τ} is fitted by weighted least squares (a grid in τ from
  a quarter sample to that half-plateau, a linear in each);
- the settling time is the least number of leading samples s whose removal leaves, in every
  plateau mean, a transient below `LEFTOVER_SIGMA`/√N = 0.1/√N of that mean's white-noise standard
  error (N plateaus): |Δ_i a| Σ_{k≥s} e^{−kΔt/τ}/(n_i − s) < 0.1 √(S/(n_i − s)) / √N.
  The √N matters: the leftover has the same sign pattern in every plateau (it follows the steps), so
  it adds up coherently in the products, where 0.1σ per plateau became a bias of 0.1√N ≈ 1σ on an
  80-plateau plan in our coverage study; 0.1/√N per plateau keeps it below 0.1σ of the products.

What is left after dropping s samples is not subtracted (the profile's (a, τ) come from the same
samples along the steps, the pattern of k·D, and a subtraction cancelled part of the noise it should
leave). When half of the shortest plateau is not enough (a long τ, short plateaus), nothing is dropped
and the fit models the transient: its shape from the samples (`refine`, `mode_shapes`), its size with
the products (`gyroid.fitting.transient_means`). The adequacy checks ``settling`` and ``settling_model``
test what remains.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

LEFTOVER_SIGMA = 0.1
"""Largest transient left in a plateau mean, in units of that mean's white-noise standard error."""
SHAPE_P = 1e-6
"""`estimate` rejects the first-order shape of a detected transient when its profile's misfit has p below this
under the white and the heads' own null (`Transient.first_order_rejected`)."""


class Transient(NamedTuple):
    """What `estimate` found, per channel (x, y): time constant τ [s] (0: none detected), amplitude a
    (fraction of the step; ≈ 1 for a first-order loop), and the detection statistic (χ², its dof)."""

    tau_s: tuple[float, float]
    amplitude: tuple[float, float]
    chi2: tuple[float, float]
    dof: int
    sample_s: float
    profile: np.ndarray          # (K, 2) pooled g_k
    profile_se: np.ndarray       # (K, 2)
    tau_log_se: tuple[float, float] = (0.0, 0.0)   # standard error of log τ from the profile fit
    order: tuple[int, int] = (1, 1)                  # 1: e^{−t/τ}; 2: e^{−t/τ}(α cos wt + β sin(wt)/w) (`mode_shapes`)
    omega2: tuple[float, float] = (0.0, 0.0)         # w² [rad²/s²] of an order-2 transient (< 0: two real decays)
    amplitude2: tuple[float, float] = (0.0, 0.0)     # β of an order-2 transient
    mode_cov: tuple = ()                             # per channel, Cov(log τ, w², β/α) (3, 3) from `refine`
    shape_p: tuple[float, float] = (1.0, 1.0)        # p of the profile's misfit to a e^{−kΔt/τ} (`estimate`)
    shape_var: tuple[float, float] = (0.0, 0.0)      # what `refine`'s shape leaves in the samples, per sample

    @property
    def detected(self) -> bool:
        return any(t > 0 for t in self.tau_s)

    @property
    def first_order_rejected(self) -> bool:
        """The pooled profile is not one decay a e^{−kΔt/τ} (`SHAPE_P`, both nulls): a ringing or two-pole loop,
        whose drop a first-order fit of the profile cannot size."""
        return any(t > 0 and p < SHAPE_P for t, p in zip(self.tau_s, self.shape_p))

    def envelope(self) -> "Transient":
        """A first-order transient A e^{−x/τ_e} at least as large as this one's |α C(x) + β S(x)| at every lag, per
        channel (itself for order 1), to size a drop with `settle_samples`: the mean of a damped oscillation over
        the rest of a plateau is not monotonic in what is dropped, its envelope is. With λ± = −1/τ ± iw the shapes
        are α C + β S = c₊e^{λ₊x} + c₋e^{λ₋x}, c± = (α ∓ iβ/w)/2, so |·| ≤ (|c₊| + |c₋|) e^{max Re λ · x}; near
        w = 0 (|w|τ < 0.05), (|α| + |β|x) e^{−x/τ} ≤ (|α| + 2|β|τ/e) e^{−x/(2τ)}."""
        if all(o == 1 for o in self.order):
            return self
        amp, tau = list(self.amplitude), list(self.tau_s)
        for c in (0, 1):
            if self.order[c] != 2 or self.tau_s[c] <= 0:
                continue
            t, a, b = self.tau_s[c], self.amplitude[c], self.amplitude2[c]
            w = np.sqrt(complex(self.omega2[c]))
            if abs(w) * t < 0.05:
                amp[c], tau[c] = abs(a) + 2.0 * abs(b) * t / math.e, 2.0 * t
                continue
            cp, cm = (a - 1j * b / w) / 2, (a + 1j * b / w) / 2
            rate = -1.0 / t + abs(w.imag)                # the slower decay of two real ones (w² < 0)
            amp[c] = float(abs(cp) + abs(cm))
            tau[c] = 1e300 if rate >= 0 else -1.0 / rate          # no decay: never cleared by a drop
        return self._replace(amplitude=tuple(amp), tau_s=tuple(tau), order=(1, 1), omega2=(0.0, 0.0),
                             amplitude2=(0.0, 0.0))

    def mean_shift(self, steps: np.ndarray, n: np.ndarray, drop: int) -> np.ndarray:
        """The transient's contribution to each plateau mean after dropping `drop` samples [output], (N, 2):
        Δ_i a Σ_{k≥drop}^{n_i−1} r^k / (n_i − drop), r = e^{−Δt/τ}; order 2: Δ_i (α, β) times the shapes' mean over
        the kept samples; `steps` (N, 2) the Δ_i, `n` (N,) the samples."""
        out = np.zeros_like(steps, dtype=np.float64)
        m = np.maximum(n - drop, 1).astype(np.float64)
        for c in (0, 1):
            if self.tau_s[c] <= 0:
                continue
            if self.order[c] == 2:      # Δ_i (α, β)·(the shapes' mean over the kept samples), `mode_window_means`
                u = mode_window_means(np.full(len(m), drop * self.sample_s), m, self.sample_s, self.tau_s[c],
                                      self.omega2[c], 2)
                out[:, c] = steps[:, c] * (u @ self.coefficients(c))
                continue
            x = self.sample_s / self.tau_s[c]               # Σ_{k<m} r^k = (1 − r^m)/(1 − r), exact as r → 1
            out[:, c] = steps[:, c] * self.amplitude[c] * np.exp(-x * np.asarray(drop, dtype=np.float64)) * np.expm1(-x * m) / math.expm1(-x) / m
        return out

    def shapes(self, lag_s: np.ndarray, c: int) -> np.ndarray:
        """Channel c's transient shapes at lags [s] after a change, (n, 2) (`mode_shapes`; order 1: second column 0)."""
        return mode_shapes(lag_s, self.tau_s[c], self.omega2[c], self.order[c])

    def coefficients(self, c: int) -> np.ndarray:
        """(α, β) of channel c: the shapes' coefficients per unit step (β = 0 for order 1)."""
        return np.array([self.amplitude[c], self.amplitude2[c] if self.order[c] == 2 else 0.0])

    def leftover(self, steps: np.ndarray, n: np.ndarray, drop: int, sigma: np.ndarray) -> np.ndarray:
        """|`mean_shift`| in units of each mean's white standard error σ/√(n_i − drop), (N, 2)."""
        m = np.maximum(n - drop, 1).astype(np.float64)
        return np.abs(self.mean_shift(steps, n, drop)) / (np.asarray(sigma)[None, :] / np.sqrt(m)[:, None])


def joined(file: np.ndarray, t_start: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """(N,) True where plateau i follows plateau i − 1 in the same file without a gap in time (a gap longer
    than twice the median plateau: the loop has settled, or the log misses what happened)."""
    out = np.zeros(len(t_start), dtype=bool)
    gap = t_start[1:] - t_end[:-1]
    out[1:] = (file[1:] == file[:-1]) & (gap <= 2.0 * np.median(np.maximum(t_end - t_start, 0)) + 1e-9)
    return out


def change_in_hole(first_s, last_s, spacing_s, jn) -> np.ndarray:
    """(N,) True where the time from the previous plateau's last sample to this one's first exceeds the log's usual
    (the median over joined plateaus: one spacing, or what a logger trims after every change, which the step
    coefficients take up) by more than half a spacing: rows missing at the change."""
    gap = np.zeros(len(first_s))
    gap[1:] = first_s[1:] - last_s[:-1]
    usual = float(np.median(gap[jn])) if np.any(jn) else 0.0
    out = np.zeros(len(first_s), dtype=bool)
    out[1:] = gap[1:] - usual > 0.5 * np.asarray(spacing_s)[:-1]
    return out


def steps_between(level: np.ndarray, file: np.ndarray, t_start: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """Δ_i = level_{i−1} − level_i, (N, 2); 0 for the first plateau of a file or after a gap in time."""
    d = np.zeros_like(level)
    d[1:] = level[:-1] - level[1:]
    d[~joined(file, t_start, t_end)] = 0.0
    return d


def estimate(z_head: np.ndarray, level: np.ndarray, steps: np.ndarray, sigma: np.ndarray, sample_s: float,
             p_detect: float = 1e-3, level_samples: int = 0, trend=None) -> Transient:
    """The pooled transient (module docstring) from the first K samples of every plateau.

    z_head : (N, K, 2) the first K samples of each plateau; level : (N, 2) second-half means;
    steps : (N, 2) Δ_i; sigma : (2,) white per-sample standard deviation; sample_s : Δt [s];
    level_samples : the samples behind each level (the typical second half; 0: many).
    trend : (c, v) when each head had a line through its plateau's second half taken out (a temperature
        ramp): c_i the time from the head's first sample to the second half's mean time [s], v_i = 1/Σ(t − t̄)²
        the slope's variance per σ². Its error adds to sample k of the head ε_i (k Δt − c_i), so the profile's
        covariance is σ²/ΣΔ² (I + W Q Wᵀ), W = [kΔt, 1] and Q = Σ_i w_i [[1, −c_i], [−c_i, c_i²]],
        w_i = Δ_i² v_i/ΣΔ²; the χ² and the matched filter are taken under it (Woodbury), else that common
        line reads as a transient on about half of the ramp logs (a detected τ of ~15 s, amplitude 10⁻⁶).
    """
    from scipy.special import chdtrc

    K = z_head.shape[1]
    den = np.sum(steps**2, axis=0)                                    # (2,)
    B = _decays(K, sample_s)                                          # (n_tau, K)
    bb = np.sum(B**2, axis=1)
    taus, amps, stats, log_se, shape_p = [], [], [], [], []
    g = np.zeros((K, 2))
    se = np.full((K, 2), np.inf)
    for c in (0, 1):
        if den[c] <= 0 or K < 3:
            taus.append(0.0), amps.append(0.0), stats.append(0.0), log_se.append(0.0), shape_p.append(1.0)
            continue
        g[:, c] = np.einsum("i,ik->k", steps[:, c], z_head[:, :, c] - level[:, c][:, None]) / den[c]
        se[:, c] = sigma[c] / math.sqrt(den[c])
        x2 = float(np.sum((g[:, c] / se[:, c]) ** 2))
        bb_c, trend_c = bb, None
        if trend is not None:           # the extrapolated slopes' error (docstring): χ² and filter under it
            lead, v = trend
            w = steps[:, c] ** 2 * v / den[c]
            Q = np.array([[w.sum(), -(w * lead).sum()], [-(w * lead).sum(), (w * lead**2).sum()]])
            W = np.column_stack([np.arange(K) * sample_s, np.ones(K)])
            e_val, e_vec = np.linalg.eigh(Q)
            Wr = W @ (e_vec * np.sqrt(np.maximum(e_val, 0.0)))                  # W Q^½: Q is rank 1 when the
            u = g[:, c] / se[:, c]                                               # plateaus are alike
            Wu = Wr.T @ u
            x2 = float(u @ u - Wu @ np.linalg.solve(np.eye(2) + Wr.T @ Wr, Wu))
            trend_c = Wr
            WB = B @ W                                                           # (n_tau, 2)
            bb_c = bb + np.einsum("ti,ij,tj->t", WB, Q, WB)
        # the same two tests with the heads' own scatter about the profile as the null (`_sandwich_null`): noise
        # that is slow inside a plateau (flicker, a random walk) is shared by a head's samples, and read against a
        # white null it looked like a transient on 41 of 60 logs of 1.5e-5 flicker beside 3e-5 white noise
        rho = z_head[:, :, c] - level[:, c][:, None] - steps[:, c][:, None] * g[:, c][None, :]
        p_robust, v_tau = _sandwich_null(rho, steps[:, c], g[:, c], B)
        mf = float(np.max((B @ g[:, c]) ** 2 / np.maximum(bb_c * se[0, c] ** 2, v_tau)))   # the best τ, in se²
        stats.append(x2)
        by_chi2 = chdtrc(K, x2) < p_detect and p_robust < p_detect
        if not by_chi2 and mf < matched_filter_threshold(K, sample_s, MATCHED_FILTER_P, level_samples or 10**9):
            taus.append(0.0), amps.append(0.0), log_se.append(0.0), shape_p.append(1.0)
            continue
        from .brent import minimize_bounded

        k = np.arange(K)

        def cost(log_tau, gc=g[:, c]):
            b = np.exp(-k * sample_s / math.exp(log_tau))
            a = float(b @ gc / (b @ b))
            return float(np.sum((gc - a * b) ** 2)), a

        # seen by the matched filter only: a short transient, fitted on the filter's own τ range
        longest = K * sample_s if by_chi2 else max(K / 5.0, 4.0) * sample_s
        grid = np.log(np.geomspace(sample_s / 4, longest, 120))
        j = int(np.argmin([cost(v)[0] for v in grid]))
        lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
        lt = minimize_bounded(lambda v: cost(v)[0], lo, hi, xatol=1e-7).x if hi > lo else grid[j]
        taus.append(float(math.exp(lt)))
        amps.append(cost(lt)[1])
        log_se.append(_log_tau_se(g[:, c], se[0, c], taus[-1], amps[-1], sample_s))
        # is the profile one decay? Its misfit to a e^{−kΔt/τ} under the same two nulls (a ringing loop fitted as
        # first order had τ 0.19 s for 1 s, and a drop sized by it left 5 % of every step in the means)
        miss = g[:, c] - amps[-1] * np.exp(-k * sample_s / taus[-1])
        u = miss / se[:, c]
        x2m = float(u @ u)
        if trend_c is not None:
            Wu = trend_c.T @ u
            x2m -= float(Wu @ np.linalg.solve(np.eye(2) + trend_c.T @ trend_c, Wu))
        shape_p.append(max(float(chdtrc(max(K - 2, 1), x2m)), _sandwich_null(rho, steps[:, c], miss, B)[0]))
    return Transient(tuple(taus), tuple(amps), tuple(stats), K, float(sample_s), g, se, tuple(log_se),
                     shape_p=tuple(shape_p))


SANDWICH_PAIRS_PLATEAUS = 400
"""`_sandwich_null` estimates tr(V²) from the pairs of at most this many plateaus (evenly spread): O(N²K) work."""


def _sandwich_null(rho: np.ndarray, steps: np.ndarray, g: np.ndarray, B: np.ndarray) -> tuple[float, np.ndarray]:
    """The χ² test's p and the matched filter's variances under the heads' own scatter, for one channel.

    The profile g = Σ_i Δ_i e_i/ΣΔ² (e_i the head's deviations from its level) has, whatever the noise inside a
    plateau, the covariance V = Σ_i Δ_i² Cov(e_i)/(ΣΔ²)² when heads are independent of each other; it is estimated
    from the residuals ρ_i = e_i − Δ_i g (the regression's own sandwich, so a real transient does not enter it).
    With white noise V = σ²/ΣΔ² I, the white null's; flicker or a walk inside the plateaus add a part shared by a
    head's samples, which the white null reads as a transient. For the χ² statistic |g|²: Satterthwaite's
    |g|² ≈ (tr V²/tr V) χ²_ν, ν = (tr V)²/tr V², with tr V = Σ Δ_i² |ρ_i|²/(ΣΔ²)² and tr V² = tr(Σ²)/(ΣΔ²)², tr Σ²
    from the pairs i ≠ j (for one Cov(e_i) = Σ, E(ρ_i·ρ_j)² = tr Σ²). For each decay b_τ of the matched filter:
    Var(b_τ·g) ≈ Σ Δ_i² (b_τ·ρ_i)²/(ΣΔ²)². Returns (p, (n_τ,) variances).

    Measured (`turntable_log` of `data_synth.realistic`, 10 Hz, 30 s plateaus, white 3e−5, 80 plateaus): with
    flicker of 1.5e−5 or 3e−5 a transient was detected on 5 and 4 of 60 logs, with a random walk of 1e−5/√s on 0
    of 60 (41, 49 and 55 of 60 with the white null alone); a 0.3 s loop transient on all. The p is still optimistic under flicker: p < 10⁻³ on 2–3 % of
    channels, not 0.1 % (heads of neighbouring plateaus are not independent, and ν is estimated)."""
    from scipy.special import chdtrc

    w2 = steps**2
    W = float(w2.sum())
    use = np.flatnonzero(w2 > 0)
    if len(use) < 3 or W <= 0:
        return 0.0, np.zeros(B.shape[0])
    a = steps[use, None] * rho[use]                                      # (M, K): each head's part of W g
    tr_v = float(np.einsum("ik,ik->", a, a)) / W**2
    pick = np.arange(len(use)) if len(use) <= SANDWICH_PAIRS_PLATEAUS else \
        np.linspace(0, len(use) - 1, SANDWICH_PAIRS_PLATEAUS).round().astype(int)
    G = (a[pick] @ a[pick].T) ** 2                     # (Δ_i Δ_j ρ_i·ρ_j)², of mean Δ_i² Δ_j² tr Σ² for i ≠ j
    np.fill_diagonal(G, 0.0)
    ws = w2[use][pick]
    pairs = ws.sum() ** 2 - (ws**2).sum()
    tr_v2 = float(G.sum()) / pairs / W**2 if pairs > 0 else tr_v**2
    v_tau = np.sum((a @ B.T) ** 2, axis=0) / W**2
    if tr_v <= 0 or tr_v2 <= 0:
        return 0.0, v_tau
    return float(chdtrc(tr_v**2 / tr_v2, float(g @ g) * tr_v / tr_v2)), v_tau


def _log_tau_se(g: np.ndarray, se: float, tau: float, amp: float, sample_s: float) -> float:
    """Standard error of log τ from the weighted least-squares fit g_k ≈ a e^{−kΔt/τ} (Fisher information of
    (a, log τ) with ∂/∂a = e^{−kΔt/τ}, ∂/∂log τ = a e^{−kΔt/τ} kΔt/τ), scaled up by the fit's reduced χ²
    when that exceeds 1 (the profile also holds slow bias noise and any shape the exponential misses)."""
    k = np.arange(len(g)) * sample_s / tau
    b = np.exp(-k)
    J = np.stack([b, amp * b * k], axis=1)
    resid = g - amp * b
    scale = max(1.0, float(np.sum((resid / se) ** 2)) / max(len(g) - 2, 1))
    try:
        cov = np.linalg.inv(J.T @ J) * se**2 * scale
    except np.linalg.LinAlgError:
        return math.inf
    return float(math.sqrt(max(cov[1, 1], 0.0)))


MATCHED_FILTER_P = 1e-2
"""False-detection rate of the matched filter. Higher than the χ² test's 0.1 %: a transient just below
detection still biases k·D (0.7σ measured on a log trimmed 10τ after each change), and a false detection
only subtracts a fitted transient of the noise's size."""


def _decays(K: int, sample_s: float) -> np.ndarray:
    """e^{−kΔt/τ} (n_τ, K) on the matched filter's grid: τ from a quarter sample to K/20 samples (at least
    4), 8 per e-fold. Longer τ are left to the χ² test: there the filter would sum hundreds of samples, and
    slow bias noise (flicker, random walk) inside the plateaus would look like a transient to it."""
    top = max(K / 20.0, 4.0)
    taus = np.geomspace(sample_s / 4, top * sample_s, max(int(8 * math.log(4 * top)), 2))
    return np.exp(-np.arange(K)[None, :] * sample_s / taus[:, None])


@lru_cache(maxsize=64)
def matched_filter_threshold(K: int, sample_s: float, p: float, level_samples: int) -> float:
    """The (1 − p) point of max_τ (b_τ·g)²/(b_τ·b_τ σ²), the matched filter's statistic over the τ grid,
    with no transient: by simulation (4000 draws, fixed seed), so that the search over τ keeps the
    false-detection rate at p. Without a transient g_k = w_k + c: white noise of variance σ² per sample
    plus the error c of the levels it is taken against (variance σ²/m, m = `level_samples`, the samples
    of a second half), which a long τ picks up. A single τ and no c would give a χ²₁; the grid's look
    elsewhere raises the point from 6.6 to about 10 (p = 0.01)."""
    B = _decays(K, sample_s)
    bb = np.sum(B**2, axis=1)
    rng = np.random.default_rng(20261215)
    stat = np.empty(4000)
    for i in range(0, 4000, 500):
        g = rng.standard_normal((500, K)) + rng.standard_normal((500, 1)) / math.sqrt(max(level_samples, 1))
        stat[i:i + 500] = np.max((g @ B.T) ** 2 / bb, axis=1)
    return float(np.quantile(stat, 1.0 - p))


def quiet_from(z_head: np.ndarray, level: np.ndarray, steps: np.ndarray, sigma: np.ndarray, sample_s: float,
               level_samples: int = 0, trend=None) -> int | None:
    """Where a transient that no decay describes (a rate table's finite acceleration, a dead time) is over: the
    first of about 40 lags k (growing geometrically) from which on the pooled profile, and at every later lag of
    that grid, `estimate` detects nothing (both nulls, both tests); None when no lag in the first two thirds of
    the heads is quiet. The same arguments as `estimate`."""
    K = z_head.shape[1]
    grid = np.unique(np.round(np.geomspace(1, max(2 * K // 3, 1), 40)).astype(int))
    quiet = []
    for k in grid:
        tail_trend = None if trend is None else (trend[0] - k * sample_s, trend[1])
        quiet.append(not estimate(z_head[:, k:], level, steps, sigma, sample_s, level_samples=level_samples,
                                  trend=tail_trend).detected)
    quiet = np.array(quiet)
    later = np.logical_and.accumulate(quiet[::-1])[::-1]        # quiet here and at every later lag of the grid
    return int(grid[np.argmax(later)]) if later.any() else None


def tolerance(n_plateaus: int) -> float:
    """The largest leftover per plateau mean, in its σ: `LEFTOVER_SIGMA`/√N (module docstring)."""
    return LEFTOVER_SIGMA / math.sqrt(max(n_plateaus, 1))


def settle_samples(tr: Transient, steps: np.ndarray, n: np.ndarray, sigma: np.ndarray, most: int) -> int:
    """The least number of leading samples to drop for a leftover below `tolerance` (at most `most`)."""
    if not tr.detected:
        return 0
    tol = tolerance(len(n))
    lo, hi = 0, most
    if np.max(tr.leftover(steps, n, hi, sigma)) >= tol:
        return most
    while lo < hi:                               # the leftover falls monotonically with the samples dropped
        mid = (lo + hi) // 2
        if np.max(tr.leftover(steps, n, mid, sigma)) < tol:
            hi = mid
        else:
            lo = mid + 1
    return lo


def sample_spacing(t: np.ndarray) -> float:
    """A plateau's sample period [s] from its times t: the mean of the spacings below 1.5 times their median. Rows
    missing leave longer spacings, which are left out; time stamps rounded coarser than the period average to it (at
    300 Hz, 1 ms stamps step 3 or 4 ms, and 1 µs stamps 3.333 or 3.334 ms: a median of 3.333 ms, 1e−4 short, had put
    a modelled 1 s loop's plateau means off by the lags it accumulates, and k·D 23σ off in a blind review)."""
    d = np.diff(np.asarray(t, dtype=np.float64))
    if len(d) == 0:
        return math.nan
    m = float(np.median(d))
    sel = d < 1.5 * m
    return float(np.mean(d[sel])) if sel.any() else m


def grid_lags(t: np.ndarray) -> np.ndarray:
    """Each sample's lag [s] after a plateau's first on the plateau's own sample grid: k Δt, k = round((t − t₀)/Δt),
    Δt = `sample_spacing`. The transient's shapes are taken at these: rows missing keep their place on the grid, and
    time stamps rounded or jittered about an even clock do not move the shapes (a 250 Hz log with a 50 ppm clock
    stamped to 1 ms failed three checks under a modelled loop at the stamps' own lags)."""
    t = np.asarray(t, dtype=np.float64)
    if len(t) < 2:
        return np.zeros(len(t))
    dt = sample_spacing(t)
    return np.round((t - t[0]) / dt) * dt


def refine_blocks(z: np.ndarray, t: np.ndarray, edges: np.ndarray):
    """One plateau's block statistics for `refine`: its kept samples z (n, 2) at times t (n,) in the blocks
    [edges[j], edges[j + 1]) of `refine_block_edges` (the last ones shorter or empty where n is short). Returns
    the samples per block (J,), the block means (J, 2) and each block's first lag after the plateau's first
    sample [s] (J,); zeros for empty blocks; the rows missing inside the blocks, (block index, lag [s]) of each
    point of the plateau's own sample grid (`sample_spacing`) that a block spans but lacks: the shapes' block
    means are taken over the block's span less those (`refine`), not as if its samples were even; and that spacing
    [s] (files of different sample rates: each plateau its own)."""
    n = len(z)
    first, last = np.minimum(edges[:-1], n), np.minimum(edges[1:], n)
    cnt = (last - first).astype(np.float64)
    csum = np.concatenate([np.zeros((1, 2)), np.cumsum(z, axis=0)])
    full = cnt > 0
    blk = np.where(full[:, None], (csum[last] - csum[first]) / np.maximum(cnt, 1)[:, None], 0.0)
    lag = grid_lags(t)
    lag0 = np.where(full, lag[np.minimum(first, n - 1)], 0.0)
    holes = (np.zeros(0, dtype=np.int64), np.zeros(0))
    if n > 2:
        dt = sample_spacing(t)
        k = np.round(lag / dt).astype(np.int64)
        if dt > 0 and k[-1] + 1 > n:                      # rows missing: grid points the samples lack
            lost = np.setdiff1d(np.arange(k[-1] + 1), k)
            j = np.searchsorted(k[np.minimum(first, n - 1)], lost, side="right") - 1     # the block that starts before
            inside = (j >= 0) & full[np.maximum(j, 0)] & (lost < k[np.maximum(last[np.maximum(j, 0)] - 1, 0)])
            holes = (j[inside], lost[inside] * dt)
    return cnt, blk, lag0, holes, sample_spacing(t) if n > 1 else math.nan


def refine_block_edges(n: np.ndarray) -> np.ndarray:
    """The blocks of `refine` for plateaus of n samples, as edges (J + 1,) from 0 to the longest plateau: at most
    `REFINE_BLOCKS` blocks growing geometrically, single samples first. The transient lives at the start of a
    plateau, where a block of b samples gives up O((bΔt/τ)²) of its information: with 64 equal blocks of 6 s
    plateaus at 100 Hz (0.1 s each), a 5 Hz loop (ζ 0.3, τ 0.1 s) was averaged away inside the blocks, and its
    shape's search ended in a flat valley, taken for a first order of 0.006 s."""
    longest = int(np.max(n))
    return np.unique(np.round(np.geomspace(1.0, longest + 1.0, REFINE_BLOCKS + 1)).astype(np.int64)) - 1


def refine(blocks, t_start: np.ndarray, t_end: np.ndarray, file: np.ndarray, tr: Transient) -> Transient:
    """The shape of a transient that the plateau means keep (longer than half a plateau can clear), from
    the kept samples themselves by variable projection. For trial mode parameters (τ; or τ and w² for
    order 2, `mode_shapes`) every plateau's kept samples are fitted by z_k = L_i + Σ_m c_im u_m(t_k − t_i)
    (t_i: its first sample) and the parameters minimise the summed residual, per channel,

        RSS = Σ_i [Σ(z − z̄)² − bᵢᵀ Gᵢ⁻¹ bᵢ],   b = Σ(z − z̄)(u − ū),  G = Σ(u − ū)(u − ū)ᵀ.

    This needs neither the levels nor the steps, so neither the tails of earlier changes nor the transient
    left in the second halves enter (they bias the pooled profile of `estimate` by 0.03–0.7 % in τ,
    measured on noise-free logs). Order 2 is kept when it lowers RSS by more than the 0.1 % point of a
    χ² with one degree of freedom per plateau plus one (in units of σ̂² = RSS/dof). The coefficients are
    then (α, β) = argmin Σ_i (c_i − V_i (α, β))ᵀ G_i (c_i − V_i (α, β)), V_i the chain of unit steps
    between the fitted levels L_i (`mode_propagator`), and Cov(log τ, w²) = 2σ̂² H⁻¹ (H: the Hessian of RSS);
    Var(β/α) from that least squares by the delta method (its correlation with (τ, w²) neglected).
    blocks : every plateau's `refine_blocks` (None for one of fewer than 4 samples), all of one
        `refine_block_edges`; t_start, t_end, file: each plateau's first and last sample time [s] and file.
    Returns the refined `Transient` and every plateau's shape coefficients V_i (α, β), (N, 2, 2)."""
    from .brent import minimize_bounded
    from scipy.special import chdtri

    use = np.array([b is not None for b in blocks], dtype=bool)
    plateau_coef = np.zeros((len(blocks), 2, 2))
    if not use.any():
        return tr, plateau_coef
    # block means of at most REFINE_BLOCKS blocks per plateau (growing from single samples): the
    # shapes' block means are exact in closed form (`mode_window_means`), so the estimator stays exact;
    # it gives up only the information in the shapes' variation inside a block, O((bΔt/τ)²)
    cnt = np.stack([b[0] for b in blocks if b is not None])                # (M, J) samples in each block
    blk = np.stack([b[1] for b in blocks if b is not None])                # (M, J, 2)
    lag0 = np.stack([b[2] for b in blocks if b is not None])               # (M, J)
    # rows missing inside the blocks (`refine_blocks`): plateau, block and lag of each, and each block's span
    kept = [b for b in blocks if b is not None]
    hole_m = np.concatenate([np.full(len(b[3][0]), m, dtype=np.int64) for m, b in enumerate(kept)] or [np.zeros(0, np.int64)])
    hole_j = np.concatenate([b[3][0] for b in kept] or [np.zeros(0, np.int64)])
    hole_x = np.concatenate([b[3][1] for b in kept] or [np.zeros(0)])
    span = cnt.copy()
    np.add.at(span, (hole_m, hole_j), 1.0)
    own_dt = np.array([b[4] if np.isfinite(b[4]) else tr.sample_s for b in kept])[:, None]      # (M, 1)
    n = cnt.sum(axis=1)
    M = len(n)
    zbar = np.sum(cnt[..., None] * blk, axis=1) / n[:, None]
    dz = np.where(cnt[..., None] > 0, blk - zbar[:, None, :], 0.0)
    szz = np.sum(cnt[..., None] * dz**2, axis=1)                           # (M, 2)
    dt = float(tr.sample_s)

    def parts(tau, w2, order, c):
        total = mode_window_means(lag0, np.maximum(span, 1), own_dt, tau, w2, order)[..., :order] * span[..., None]
        if len(hole_x):
            np.add.at(total, (hole_m, hole_j), -mode_shapes(hole_x, tau, w2, order)[:, :order])
        u = np.where(cnt[..., None] > 0, total / np.maximum(cnt, 1)[..., None], 0.0)
        ubar = np.sum(cnt[..., None] * u, axis=1) / n[:, None]
        du = np.where(cnt[..., None] > 0, u - ubar[:, None, :], 0.0)
        bb = np.einsum("mj,mj,mjk->mk", cnt, dz[..., c], du)
        G = np.einsum("mj,mjk,mjl->mkl", cnt, du, du)
        return bb, G, ubar

    def solve(G, bb):
        """G⁻¹b per plateau, G regularised by 10⁻¹² of its trace (shapes that nearly coincide)."""
        m = G.shape[-1]
        ridge = 1e-12 * np.trace(G, axis1=-2, axis2=-1)[:, None, None] + 1e-300
        return np.linalg.solve(G + ridge * np.eye(m), bb[..., None])[..., 0]

    def rss(v, order, c):
        tau, w2 = math.exp(v[0]), (v[1] / math.exp(2 * v[0]) if order == 2 else 0.0)
        if not (math.isfinite(tau) and tau > 0):
            return math.inf
        bb, G, _ = parts(tau, w2, order, c)
        return float(np.sum(szz[:, c]) - np.sum(bb * solve(G, bb)))

    dof1 = float(np.sum(cnt > 0)) - 2 * M - 1
    out = {k: list(getattr(tr, k)) for k in ("tau_s", "amplitude", "amplitude2", "order", "omega2", "tau_log_se",
                                             "shape_var")}
    mode_cov = [np.zeros((3, 3)), np.zeros((3, 3))]
    jn = joined(file, t_start, t_end)
    jn &= ~change_in_hole(t_start, t_end, np.full(len(t_start), tr.sample_s), jn)   # rows missing at a change
    for c in (0, 1):
        if tr.tau_s[c] <= 0:
            continue
        lt0 = math.log(tr.tau_s[c])
        lt1 = minimize_bounded(lambda v: rss([v, 0.0], 1, c), lt0 - 1.5, lt0 + 1.5, xatol=1e-8).x
        r1 = rss([lt1, 0.0], 1, c)
        # order 2 in (log τ, v = w²τ²), v > −0.95 (at −1 one decay becomes a constant, the level itself); starts
        # about the first order's τ and the pooled profile's own best second order (`_profile_order2`): a lightly
        # damped fast loop (ζ 0.3, τ 0.1 s, 5 Hz) lies far from the first order's τ (0.006 s) and v (10)
        lt_p, v_p = _profile_order2(tr.profile[:, c], dt)
        starts2 = [np.array([lt1 + dl, v]) for dl in (0.0, 0.5) for v in (-0.8, -0.3, 0.3, 1.0, 3.0)]
        starts2.append(np.array([lt_p, v_p]))
        best = min(starts2, key=lambda x: rss(x, 2, c))
        from scipy.optimize import minimize

        with np.errstate(all="ignore"):
            res2 = minimize(lambda x: rss(x, 2, c) / r1, best, method="L-BFGS-B",
                            bounds=[(min(lt1, lt_p) - 3.0, max(lt1, lt_p) + 3.0), (-0.95, max(50.0, 4.0 * v_p))],
                            options={"ftol": 1e-13, "gtol": 1e-10, "eps": 1e-7, "maxiter": 200})
        res2.fun = res2.fun * r1
        r2 = float(res2.fun)
        dof2 = dof1 - M - 1
        order = 2 if (r1 - r2) / (r2 / dof2) > chdtri(M + 1, 1e-3) else 1
        if order == 2:      # a second order the curvature does not pin down (not a minimum): keep the first
            H = _hessian(lambda v: rss(v, 2, c), res2.x, 2)
            order = 2 if np.all(np.linalg.eigvalsh(H) > 0) else 1
        x = res2.x if order == 2 else np.array([lt1, 0.0])
        sigma2 = (r2 / dof2) if order == 2 else (r1 / dof1)
        out["shape_var"][c] = float(sigma2)
        H = _hessian(lambda v: rss(v, order, c), x, order)
        e_val, e_vec = np.linalg.eigh(H)
        cov = 2 * sigma2 * (e_vec / np.maximum(e_val, 1e-300)) @ e_vec.T
        tau = math.exp(x[0])
        w2 = x[1] / tau**2 if order == 2 else 0.0
        if order == 2:           # to (log τ, w²): w² = v e^{−2 log τ}
            T = np.array([[1.0, 0.0], [-2.0 * w2, 1.0 / tau**2]])
            cov = T @ cov @ T.T
        def shape_fit(tau, w2):
            """(α, β) of the chain of unit steps between the plateaus' fitted levels, by least squares:
            coefficients, their covariance, the chain V and the plateaus' own coefficients."""
            bb, G, ubar = parts(tau, w2, order, c)
            ci = solve(G, bb)                                                 # (M, m)
            level = zbar[:, c] - np.sum(ci * ubar, axis=1)
            # the chain of unit steps between the fitted levels: V_i (m, m) with c_i ≈ V_i (α, β)
            full_level = np.full(len(blocks), np.nan)
            full_level[use] = level
            P = mode_propagator(np.where(jn, np.diff(t_start, prepend=t_start[0]), 0.0), tau, w2, order)[:, :order, :order]
            V = np.zeros((len(blocks), order, order))
            for i in range(1, len(blocks)):
                if jn[i] and use[i] and use[i - 1]:
                    V[i] = (full_level[i - 1] - full_level[i]) * np.eye(order) + P[i] @ V[i - 1]
            Vu = V[use]
            A = np.einsum("mki,mkl,mlj->ij", Vu, G, Vu)
            rhs = np.einsum("mki,mkl,ml->i", Vu, G, ci)
            coef = np.linalg.lstsq(A, rhs, rcond=None)[0]
            resid = ci - np.einsum("mkl,l->mk", Vu, coef)
            # a chain's first plateau holds whatever the loop did before the log: no measure of (α, β) (a loop
            # started from rest put a whole level's transient there, and its misfit in the scatter)
            chained = jn[use]
            s2c = float(np.einsum("mk,mkl,ml->", resid[chained], G[chained], resid[chained])) / max(
                int(chained.sum()) * order - order, 1)
            return coef, s2c * np.linalg.pinv(A), V, ci

        coef, cov_ab, V, ci_own = shape_fit(tau, w2)
        if order == 2:
            g = np.array([-coef[1] / coef[0] ** 2, 1.0 / coef[0]])
            var_ratio = float(g @ cov_ab @ g)
            # β/α is fitted at the estimated (τ, w²), so it moves with them: dr/d(log τ, w²) by central
            # differences, and the joint covariance of (log τ, w², β/α) by the delta method
            grad_r = np.zeros(2)
            for k, hk in ((0, 1e-4), (1, 1e-4 * max(abs(w2), 1.0 / tau**2))):
                r_pm = []
                for sgn in (1.0, -1.0):
                    lt_k, w2_k = math.log(tau) + (sgn * hk if k == 0 else 0.0), w2 + (sgn * hk if k == 1 else 0.0)
                    cf = shape_fit(math.exp(lt_k), w2_k)[0]
                    r_pm.append(cf[1] / cf[0])
                grad_r[k] = (r_pm[0] - r_pm[1]) / (2 * hk)
        # every plateau's coefficients along the chain, a chain's first plateau its own (`gyroid.fitting.chain_starts`)
        own = np.zeros((len(blocks), order))
        own[use] = ci_own
        P = mode_propagator(np.where(jn, np.diff(t_start, prepend=t_start[0]), 0.0), tau, w2, order)[:, :order, :order]
        for i in range(len(blocks)):
            if i and jn[i] and use[i] and use[i - 1]:
                plateau_coef[i, c, :order] = (V[i] - P[i] @ V[i - 1]) @ coef + P[i] @ plateau_coef[i - 1, c, :order]
            else:
                plateau_coef[i, c, :order] = own[i] if use[i] else np.einsum("kl,l->k", V[i], coef)
        out["tau_s"][c], out["order"][c], out["omega2"][c] = tau, order, w2
        out["amplitude"][c] = float(coef[0])
        out["amplitude2"][c] = float(coef[1]) if order == 2 else 0.0
        out["tau_log_se"][c] = float(math.sqrt(max(cov[0, 0], 0.0)))
        full = np.zeros((3, 3))
        full[:order, :order] = cov[:order, :order]
        if order == 2:
            cross = cov[:2, :2] @ grad_r
            full[:2, 2] = full[2, :2] = cross
            full[2, 2] = var_ratio + float(grad_r @ cross)
        mode_cov[c] = full
    return tr._replace(**{k: tuple(v) for k, v in out.items()}, mode_cov=tuple(mode_cov)), plateau_coef


REFINE_BLOCKS = 64
"""Blocks per plateau in `refine`'s search for the transient's shape."""


def _profile_order2(g: np.ndarray, sample_s: float) -> tuple[float, float]:
    """The second-order shape α C + β S (`mode_shapes`) closest to a pooled profile g_k (k = 0 … K − 1, per unit
    step) over a grid: τ from half a sample to K samples, and v = w²τ² overdamped (−0.9 … 0) or oscillating with
    wτ up to the sampling's Nyquist limit πτ/Δt; (α, β) by least squares at every point. Returns the best
    (log τ, v), a start for `refine`'s search on the samples themselves."""
    K = len(g)
    x = np.arange(K) * sample_s
    best, arg = math.inf, (math.log(sample_s), 0.0)
    for tau in np.geomspace(sample_s / 2, K * sample_s, 48):
        top = max(math.pi * tau / sample_s, 0.2)
        vs = np.concatenate([[-0.9, -0.6, -0.3, -0.1, 0.0], np.geomspace(0.1, top, 40) ** 2])
        U = np.stack([mode_shapes(x, tau, v / tau**2, 2) for v in vs])        # (V, K, 2)
        G = np.einsum("vki,vkj->vij", U, U)
        b = np.einsum("vki,k->vi", U, g)
        with np.errstate(all="ignore"):
            rss = float(g @ g) - np.einsum("vi,vij,vj->v", b, np.linalg.pinv(G, rcond=1e-12, hermitian=True), b)
        j = int(np.nanargmin(rss))
        if rss[j] < best:
            best, arg = float(rss[j]), (math.log(tau), float(vs[j]))
    return arg


def _hessian(f, x, order: int, h: float = 1e-3) -> np.ndarray:
    """Central-difference Hessian of f at x over its first `order` coordinates, (2, 2) (zeros beyond)."""
    H = np.zeros((2, 2))
    f0 = f(x)
    for i in range(order):
        for j in range(i, order):
            ei, ej = np.eye(2)[i] * h, np.eye(2)[j] * h
            if i == j:
                H[i, i] = (f(x + ei) - 2 * f0 + f(x - ei)) / h**2
            else:
                H[i, j] = H[j, i] = (f(x + ei + ej) - f(x + ei - ej) - f(x - ei + ej) + f(x - ei - ej)) / (4 * h * h)
    if order == 1:
        H[1, 1] = 1.0
    return H


def mode_shapes(lag_s, tau_s: float, omega2: float, order: int) -> np.ndarray:
    """The shapes of a unit-step transient at lags x ≥ 0 [s], (…, 2):

    - order 1 (a first-order loop): (e^{−x/τ}, 0);
    - order 2: (e^{−x/τ} cos wx, e^{−x/τ} sin(wx)/w), w = √(w²): a damped oscillation for w² > 0, two real
      decays e^{−x(1/τ ∓ κ)} for w² = −κ² < 0 (cosh κx, sinh(κx)/κ), x e^{−x/τ} at w² = 0. Every second-order
      loop, with or without a zero, has a step response α C + β S in these two shapes.
    """
    x = np.asarray(lag_s, dtype=np.float64)
    e = np.exp(-x / tau_s)
    if order == 1:
        return np.stack([e, np.zeros_like(e)], axis=-1)
    if abs(omega2) * max(float(np.max(x, initial=0.0)), 1e-300) ** 2 < 1e-18:
        return np.stack([e, e * x], axis=-1)
    if omega2 > 0:
        w = math.sqrt(omega2)
        return np.stack([e * np.cos(w * x), e * np.sin(w * x) / w], axis=-1)
    # two real decays, each formed whole (cosh κx alone overflowed past κx = 710, and inf·0 was NaN)
    k = math.sqrt(-omega2)
    slow, fast = np.exp(-x * (1.0 / tau_s - k)), np.exp(-x * (1.0 / tau_s + k))
    return np.stack([0.5 * (slow + fast), 0.5 * (slow - fast) / k], axis=-1)


def mode_propagator(gap_s, tau_s: float, omega2: float, order: int) -> np.ndarray:
    """P (…, 2, 2): the shape coefficients v = (p, q) of a transient at lag x + g from those at lag x,
    v' = P(g) v: e^{−g/τ} [[C(g), S(g)], [−w² S(g), C(g)]] (from C(x + g) = C(g)C(x) − w²S(g)S(x),
    S(x + g) = S(g)C(x) + C(g)S(x)); order 1: e^{−g/τ} on p alone."""
    g = np.asarray(gap_s, dtype=np.float64)
    e = np.exp(-g / tau_s)
    P = np.zeros(g.shape + (2, 2))
    if order == 1:
        P[..., 0, 0] = e
        return P
    sh = mode_shapes(g, tau_s, omega2, 2) / np.maximum(e, 1e-300)[..., None]      # C(g), S(g)
    C, S = sh[..., 0], sh[..., 1]
    P[..., 0, 0], P[..., 0, 1], P[..., 1, 0], P[..., 1, 1] = e * C, e * S, -omega2 * e * S, e * C
    return P


def mode_ramp_map(tau_s: float, omega2: float, order: int) -> np.ndarray:
    """−A⁻ᵀ (2, 2) [s] for the shapes' ODE u′ = A u (`mode_shapes`: A = [[−1/τ, −w²], [1, −1/τ]]; order 1: −1/τ on
    the first shape alone). A loop whose unit step response is 1 − a·u(x) has the unit ramp response

        r(x) = ∫₀ˣ (1 − a·u) = x + q₁ − q·u(x),   q = A⁻ᵀ a = −(this) a,

    so the output lags a ramp by the delay −q₁ (τ for a first order, 2ζ/ω_n for ω_n²/(s² + 2ζω_n s + ω_n²)), and a
    slope change Δb at lag 0 adds −Δb q to the shape coefficients (`gyroid.fitting.ramp_terms`)."""
    out = np.zeros((2, 2))
    if order == 1:
        out[0, 0] = tau_s
        return out
    A = np.array([[-1.0 / tau_s, -omega2], [1.0, -1.0 / tau_s]])
    return -np.linalg.inv(A).T


def mode_window_means(offset_s, n, sample_s: float, tau_s: float, omega2: float, order: int) -> np.ndarray:
    """The mean of `mode_shapes` over n samples at lags o, o + Δt, …, o + (n − 1)Δt, (…, 2): geometric sums
    of e^{λx}, λ = −1/τ ± iw (closed form, exact for uniformly sampled plateaus)."""
    o = np.asarray(offset_s, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)

    def mean_exp(lam):
        r = np.exp(lam * sample_s)
        return np.exp(lam * o) * (1 - r**n) / (n * (1 - r))

    if order == 1:
        return np.stack([mean_exp(-1.0 / tau_s).real, np.zeros_like(o)], axis=-1)
    w = np.sqrt(complex(omega2))
    if abs(w) < 1e-9:
        w = 1e-9 + 0j
    gp, gm = mean_exp(-1.0 / tau_s + 1j * w), mean_exp(-1.0 / tau_s - 1j * w)
    return np.stack([((gp + gm) / 2).real, ((gp - gm) / (2j * w)).real], axis=-1)


def shape_coefficients(z: np.ndarray, lag_s: np.ndarray, tr: Transient, h: float = 1e-4):
    """One plateau's own measurement of its transient: the least-squares coefficients ĉ of the shapes in
    z_k = L + ĉ·u(t_k − t_i) per channel, (2, 2), their information Gram G = Σ(u − ū)(u − ū)ᵀ (Var ĉ = σ²G⁻¹
    for white noise of variance σ², independent of the plateau mean), (2, 2, 2), and ∂ĉ/∂(log τ, w²) by
    central differences, (2, 2, 2) [channel, coefficient, parameter], and the coefficients of a unit trend
    z_k = t_k [1/s], G⁻¹ Σ(u − ū)(t − t̄), (2, 2): a plateau whose outputs also follow a ramp of the temperature at b
    [output/s] has ĉ + b·that, which `gyroid.reduction.detrended` takes out. Channels without a transient and the
    second coefficient of an order-1 transient are 0."""
    coef, gram, grad, trend = np.zeros((2, 2)), np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), np.zeros((2, 2))
    dz = z - z.mean(axis=0)
    dt = lag_s - lag_s.mean()

    def fit_c(c, tau, w2, y=None):
        o = tr.order[c]
        u = mode_shapes(lag_s, tau, w2, o)[:, :o]
        du = u - u.mean(axis=0)
        G = du.T @ du
        return np.linalg.solve(G + 1e-300 * np.eye(o), du.T @ (dz[:, c] if y is None else y)), G

    for c in (0, 1):
        if tr.tau_s[c] <= 0 or len(lag_s) < 4:
            continue
        o = tr.order[c]
        tau, w2 = tr.tau_s[c], tr.omega2[c]
        coef[c, :o], gram[c, :o, :o] = fit_c(c, tau, w2)
        trend[c, :o] = fit_c(c, tau, w2, dt)[0]
        for j in range(o):
            up = fit_c(c, tau * math.exp(h), w2)[0] if j == 0 else fit_c(c, tau, w2 + h)[0]
            dn = fit_c(c, tau * math.exp(-h), w2)[0] if j == 0 else fit_c(c, tau, w2 - h)[0]
            grad[c, :o, j] = (up - dn) / (2 * h)
    return coef, gram, grad, trend

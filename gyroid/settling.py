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

Whatever is left after dropping s samples is then subtracted from each mean with the fitted (a, τ) and
the data-measured Δ_i (``corrected``); when half of the shortest plateau is not enough (a long τ,
short plateaus) that correction does the work. The adequacy check ``settling`` of the fit tests what
remains.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

LEFTOVER_SIGMA = 0.1
"""Largest transient left in a plateau mean, in units of that mean's white-noise standard error."""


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

    @property
    def detected(self) -> bool:
        return any(t > 0 for t in self.tau_s)

    def mean_shift(self, steps: np.ndarray, n: np.ndarray, drop: int) -> np.ndarray:
        """The transient's contribution to each plateau mean after dropping `drop` samples [output], (N, 2):
        Δ_i a Σ_{k≥drop}^{n_i−1} r^k / (n_i − drop), r = e^{−Δt/τ}; `steps` (N, 2) the Δ_i, `n` (N,) the samples."""
        out = np.zeros_like(steps, dtype=np.float64)
        m = np.maximum(n - drop, 1).astype(np.float64)
        for c in (0, 1):
            if self.tau_s[c] <= 0:
                continue
            r = math.exp(-self.sample_s / self.tau_s[c])
            out[:, c] = steps[:, c] * self.amplitude[c] * r**drop * (1 - r ** m) / (1 - r) / m
        return out

    def samples(self, step: np.ndarray, first: int, stop: int) -> np.ndarray:
        """The transient itself in samples `first` … `stop` − 1 after a change of step Δ (2,) [output], (n, 2):
        Δ a r^k per channel (`mean_shift` is its mean)."""
        k = np.arange(first, stop, dtype=np.float64)
        out = np.zeros((len(k), 2))
        for c in (0, 1):
            if self.tau_s[c] > 0:
                out[:, c] = step[c] * self.amplitude[c] * np.exp(-k * self.sample_s / self.tau_s[c])
        return out

    def leftover(self, steps: np.ndarray, n: np.ndarray, drop: int, sigma: np.ndarray) -> np.ndarray:
        """|`mean_shift`| in units of each mean's white standard error σ/√(n_i − drop), (N, 2)."""
        m = np.maximum(n - drop, 1).astype(np.float64)
        return np.abs(self.mean_shift(steps, n, drop)) / (np.asarray(sigma)[None, :] / np.sqrt(m)[:, None])


def steps_between(level: np.ndarray, file: np.ndarray, t_start: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """Δ_i = level_{i−1} − level_i, (N, 2); 0 for the first plateau of a file or after a gap in time."""
    d = np.zeros_like(level)
    d[1:] = level[:-1] - level[1:]
    gap = t_start[1:] - t_end[:-1]
    joined = (file[1:] == file[:-1]) & (gap <= 2.0 * np.median(np.maximum(t_end - t_start, 0)) + 1e-9)
    d[1:][~joined] = 0.0
    return d


def estimate(z_head: np.ndarray, level: np.ndarray, steps: np.ndarray, sigma: np.ndarray, sample_s: float,
             p_detect: float = 1e-3, level_samples: int = 0) -> Transient:
    """The pooled transient (module docstring) from the first K samples of every plateau.

    z_head : (N, K, 2) the first K samples of each plateau; level : (N, 2) second-half means;
    steps : (N, 2) Δ_i; sigma : (2,) white per-sample standard deviation; sample_s : Δt [s];
    level_samples : the samples behind each level (the typical second half; 0: many).
    """
    from scipy.stats import chi2 as chi2_dist

    K = z_head.shape[1]
    den = np.sum(steps**2, axis=0)                                    # (2,)
    B = _decays(K, sample_s)                                          # (n_tau, K)
    bb = np.sum(B**2, axis=1)
    taus, amps, stats = [], [], []
    g = np.zeros((K, 2))
    se = np.full((K, 2), np.inf)
    for c in (0, 1):
        if den[c] <= 0 or K < 3:
            taus.append(0.0), amps.append(0.0), stats.append(0.0)
            continue
        g[:, c] = np.einsum("i,ik->k", steps[:, c], z_head[:, :, c] - level[:, c][:, None]) / den[c]
        se[:, c] = sigma[c] / math.sqrt(den[c])
        x2 = float(np.sum((g[:, c] / se[:, c]) ** 2))
        mf = float(np.max((B @ g[:, c]) ** 2 / bb)) / se[0, c] ** 2          # the matched filter's best τ
        stats.append(x2)
        by_chi2 = chi2_dist.sf(x2, K) < p_detect
        if not by_chi2 and mf < matched_filter_threshold(K, sample_s, MATCHED_FILTER_P, level_samples or 10**9):
            taus.append(0.0), amps.append(0.0)
            continue
        from scipy.optimize import minimize_scalar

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
        lt = minimize_scalar(lambda v: cost(v)[0], bounds=(lo, hi), method="bounded",
                             options={"xatol": 1e-7}).x if hi > lo else grid[j]
        taus.append(float(math.exp(lt)))
        amps.append(cost(lt)[1])
    return Transient(tuple(taus), tuple(amps), tuple(stats), K, float(sample_s), g, se)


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

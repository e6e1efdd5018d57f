"""The noise model of the plateau means — white, flicker and random-walk bias noise — and its estimate.

Noise model of each channel c (output units), the power law of the Allan variance
σ_A²(τ) = h₀/(2τ) + 2 ln 2 · h₋₁ + (2π²/3) h₋₂ τ:

- **white** noise: the pooled within-plateau sample covariance S (2×2, so the channel correlation is
  kept) gives Var(plateau mean i) = S/n_i;
- **flicker** (1/f) bias noise of Allan-deviation floor F_c = √(2 ln 2 · h₋₁): a sum of independent
  first-order Gauss–Markov terms with log-spaced correlation times (`flicker_taus`, `flicker_weight`),
  each averaged over the plateaus' kept intervals by `drift_covariance`;
- **random walk** of density q_c [output/√s] (Var b(t) = q² t, so h₋₂ = q²/(4π²)), starting at the
  first sample of each file: the fitted biases are those at the start of the file's record
  (`random_walk_covariance`).

Channels drift independently of each other; files have independent clocks and noise.

Estimator: the Haar statistics of the kept samples (`Plateaus.haar_ss`: squared differences of
adjacent block means of 2^k samples, per plateau) measure the noise *within* plateaus, and the plateau
means measure it *between* them. (F_x, q_x, F_y, q_y) maximise the sum of the two log-likelihoods:

    −log L = REML(plateau residuals | C(F, q))  +  Σ_c Σ_{i,k} [ ss_ikc / (2 E_ikc) + n_ik/2 · log E_ikc ],
    E_ikc = E[(block-mean difference)²] = 2 σ_c²/m_k + 2 F_c² + (2/3) q_c² B_ik,  B_ik = m_k Δt_i,
    σ_c² = S_cc − a F_c² − b q_c²,

(white, ideal flicker and random walk; a Haar coefficient of white noise has variance 2σ²/m, of
flicker 2σ_A² at every scale, of a random walk 2q²B/3; the pooled scatter S holds the drift inside the
plateaus too, a and b times (`_drift_in_scatter`), so the white variance is what is left of it). REML (restricted maximum likelihood)
accounts for the degrees of freedom the fitted model absorbs. The within-plateau term alone
(`within_estimate`) is what the adequacy check ``within_plateau_chi2`` compares the plateau means with.
Within a plateau the flicker floor is well measured (hundreds of Haar coefficients per level); a random
walk often is not (it shows only over the run), which is why the plateau means take part.

One run holds a slow random walk only a few times over, so (F, q) are uncertain, and the plug-in GLS
covariance at their estimate is too small exactly when they come out low. `marginal_covariance` averages
the GLS covariance and estimate over their posterior instead, for the terms the data see
(`uncertain_terms`); unseen terms stay at ≈ 0 so that an ideal log keeps its white-noise precision.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .reduction import Plateaus

NOISE_KEYS = ("flicker_x", "rw_x", "flicker_y", "rw_y")
"""The drift parameters: flicker floor F [output] and random-walk density q [output/√s] per channel."""

ESTIMATOR = ("GLS on plateau means; Cov = S/n_i (white, S the pooled within-plateau covariance) + flicker "
             "(Allan floor F, a Gauss-Markov mixture) + random walk (q, from each file's start); (F, q) per "
             "channel by maximum likelihood of the within-plateau Haar statistics plus the REML of the plateau means")


def _x_minus_1_plus_exp_minus_x(x):
    """x − 1 + e^{−x}, accurate for small x."""
    x = np.asarray(x, dtype=np.float64)
    small = x < 1e-4
    xs = np.where(small, x, 0.0)
    series = xs**2 / 2 - xs**3 / 6 + xs**4 / 24
    return np.where(small, series, x + np.expm1(-np.where(small, 1.0, x)))


def drift_covariance(start_s, length_s, group, sigma, tau_s) -> np.ndarray:
    """Covariance (N, N) of the interval means of a stationary Gauss–Markov process, variance s² = sigma²,
    Cov(m(t), m(t')) = s² e^{−|t−t'|/τ}. For intervals [a_i, a_i + L_i] and [a_j, a_j + L_j], a_j ≥ a_i + L_i:

        Cov_ij = s² τ² (1 − e^{−L_i/τ})(1 − e^{−L_j/τ}) e^{−(a_j − a_i − L_i)/τ} / (L_i L_j)
        Var_i  = 2 s² τ² (L_i/τ − 1 + e^{−L_i/τ}) / L_i²

    `group` labels independent clocks (files); intervals in different groups are uncorrelated.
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


def random_walk_covariance(start_s, length_s, group, origin_s) -> np.ndarray:
    """Covariance (N, N) of the interval means of a unit random walk W (Var W(t) = t − t₀, W(t₀) = 0) that
    starts at `origin_s` [s] of each interval's group. With u = a − t₀ and disjoint intervals, i first:

        Cov_ij = u_i + L_i/2   (the earlier interval's mid-time),     Var_i = u_i + L_i/3.
    """
    a, L, g = (np.asarray(v, float) for v in (start_s, length_s, group))
    u = a - np.asarray(origin_s, float)
    first = a[:, None] <= a[None, :]
    cov = np.where(first, (u + L / 2)[:, None], (u + L / 2)[None, :])
    np.fill_diagonal(cov, u + L / 3)
    return np.where(np.equal.outer(g, g), cov, 0.0)


def _by_file_in_time_order(start_s, group):
    """Per independent clock (file), the indices of its intervals in time order."""
    a, g = np.asarray(start_s, float), np.asarray(group)
    for f in np.unique(g):
        idx = np.flatnonzero(g == f)
        yield idx[np.argsort(a[idx], kind="stable")]


DRIFT_TIMES_COLUMNS = 64
"""`drift_covariance_times` works on this many columns at a time (its work arrays are terms × N × columns)."""


def drift_covariance_times(start_s, length_s, group, tau_s, u: np.ndarray) -> np.ndarray:
    """K u, K the *off-diagonal* part of `drift_covariance` (sigma = 1) summed over the correlation times `tau_s`
    (one or an array), for u (N,) or (N, k), in O(N k) per time and without forming K: it is semiseparable. In
    each file, intervals in time order, s = (1 − e^{−L/τ}) τ/L, b = a + L:

        (K u)_j = s_j (f_j + g_j),   f_j = Σ_{i<j} s_i e^{−(a_j − b_i)/τ} u_i,   g_j = Σ_{i>j} s_i e^{−(a_i − b_j)/τ} u_i,

    two recursions with factors e^{−(a_j − b_{j−1})/τ}, e^{−(b_j − b_{j−1})/τ} and e^{−(a_{j+1} − a_j)/τ}, all ≤ 1
    for disjoint intervals (an overlap is taken as a zero gap, as the dense form does)."""
    a_all, L_all = np.asarray(start_s, float), np.asarray(length_s, float)
    taus = np.atleast_1d(np.asarray(tau_s, dtype=np.float64))[:, None]                 # (T, 1)
    u = np.asarray(u, dtype=np.float64)
    flat = u.reshape(len(u), -1)                                                         # (N, k)
    if flat.shape[1] > DRIFT_TIMES_COLUMNS:        # the (T, N, k) work arrays bounded: columns in chunks
        return np.concatenate([drift_covariance_times(a_all, L_all, group, tau_s, flat[:, i:i + DRIFT_TIMES_COLUMNS])
                               for i in range(0, flat.shape[1], DRIFT_TIMES_COLUMNS)], axis=1).reshape(u.shape)
    out = np.zeros_like(flat)
    for idx in _by_file_in_time_order(a_all, group):
        if len(idx) < 2:
            continue
        a, L = a_all[idx], L_all[idx]
        b = a + L
        s = -np.expm1(-L[None, :] / taus) * taus / L[None, :]                           # (T, n)
        su = s[:, :, None] * flat[idx][None, :, :]                                       # (T, n, k)
        gap = np.exp(-np.maximum(a[1:] - b[:-1], 0.0)[None, :] / taus)[:, :, None]       # e^{−(a_j − b_{j−1})/τ}
        step_b = np.exp(-np.maximum(b[1:] - b[:-1], 0.0)[None, :] / taus)[:, :, None]
        step_a = np.exp(-np.maximum(a[1:] - a[:-1], 0.0)[None, :] / taus)[:, :, None]
        fg = np.zeros_like(su)
        acc = su[:, 0].copy()               # F_j = Σ_{i≤j} s_i e^{−(b_j − b_i)/τ} u_i
        for j in range(1, len(idx)):
            fg[:, j] = gap[:, j - 1] * acc
            acc = su[:, j] + step_b[:, j - 1] * acc
        acc = su[:, -1].copy()              # H_j = Σ_{i≥j} s_i e^{−(a_i − a_j)/τ} u_i
        for j in range(len(idx) - 2, -1, -1):
            fg[:, j] += gap[:, j] * acc      # g_j = e^{−(a_{j+1} − b_j)/τ} H_{j+1}
            acc = su[:, j] + step_a[:, j] * acc
        out[idx] = np.einsum("tn,tnk->nk", s, fg)
    return out.reshape(u.shape)


def random_walk_covariance_times(start_s, length_s, group, origin_s, u: np.ndarray) -> np.ndarray:
    """K u, K the off-diagonal part of `random_walk_covariance`, in O(N k): in each file, in time order,
    (K u)_j = Σ_{i<j} m_i u_i + m_j Σ_{i>j} u_i with m = a − t₀ + L/2 (the earlier interval's mid-time)."""
    a_all, L_all = np.asarray(start_s, float), np.asarray(length_s, float)
    m_all = a_all - np.asarray(origin_s, float) + L_all / 2
    u = np.asarray(u, dtype=np.float64)
    out = np.zeros_like(u)
    for idx in _by_file_in_time_order(a_all, group):
        m = m_all[idx].reshape((-1,) + (1,) * (u.ndim - 1))
        uu = u[idx]
        before = np.cumsum(m * uu, axis=0) - m * uu              # Σ_{i<j} m_i u_i
        after = uu.sum(axis=0) - np.cumsum(uu, axis=0)          # Σ_{i>j} u_i
        out[idx] = before + m * after
    return out


def run_drift_gram(start_s, length_s, file, origin_s, floor: float, rw: float, taus, U: np.ndarray) -> np.ndarray:
    """Uᵀ K U for the drift's covariance K of interval means, the intervals cut from disjoint runs (plateaus):
    start_s, length_s (N, B) the intervals of each run in time order, file (N,) and origin_s (N,) each run's
    file and the file's start; U (N, B, m) the weights of each run's intervals in its m columns. Returns
    (N, m, N, m). K: flicker of Allan floor `floor` as the mixture of `taus` (`flicker_taus`, terms of variance
    `flicker_weight`, each as in `drift_covariance`), a random walk of density `rw` from each file's origin (as in
    `random_walk_covariance`: the earlier interval's mid-time, a − t₀ + L/3 on the diagonal), files independent.

    Between runs p before q (first start A_q, last end E_p), a Gauss–Markov term of time τ factorises,
    e^{−(a_b′ − e_b)/τ} = e^{−(E_p − e_b)/τ} e^{−(A_q − E_p)/τ} e^{−(a_b′ − A_q)/τ}, and the walk's is m_b (the
    earlier interval's mid-time from the origin), so every block (p, q) of Uᵀ K U is a sum of rank-one terms:

        flicker: s² Σ_τ l_p^τ e^{−(A_q − E_p)/τ} r_q^τᵀ,  l_p^τ = Σ_b U_b s_b e^{−(E_p − e_b)/τ},  r_q^τ = Σ_b U_b s_b e^{−(a_b − A_q)/τ}
        walk:    q² (Σ_b m_b U_b)(Σ_b U_b)ᵀ,

    s_b = (1 − e^{−L_b/τ}) τ/L_b; within a run K is formed (B × B). O(N² m² T), and no (N B)-row array: the same
    product as a dense U (N B, N m) through the semiseparable recursions took 3 s a call at 300 plateaus of a chamber
    ramp, 28 s at 930 (0.35 s and about 3 s this way)."""
    a, L = np.asarray(start_s, np.float64), np.asarray(length_s, np.float64)
    e_end = a + L
    N, B, m = U.shape
    A, E = a[:, 0], e_end[:, -1]
    same = np.equal.outer(file, file)
    later = same & (A[None, :] >= A[:, None]) & ~np.eye(N, dtype=bool)          # q (column) after p (row)
    gap = np.where(later, np.maximum(A[None, :] - E[:, None], 0.0), np.inf)
    within = np.zeros((N, B, B))
    cross = np.zeros((N, m, N, m))
    iu = np.triu(np.ones((B, B), dtype=bool), 1)
    if floor > 0:
        s2 = flicker_weight(1.0) * floor**2
        for tau in np.asarray(taus, dtype=np.float64):
            x = L / tau
            s = -np.expm1(-x) / x                                                     # (N, B)
            k = s[:, :, None] * s[:, None, :] * np.exp(-np.maximum(a[:, None, :] - e_end[:, :, None], 0.0) / tau)
            k = np.where(iu, k, 0.0)
            within += s2 * (k + np.swapaxes(k, 1, 2))
            within[:, np.arange(B), np.arange(B)] += s2 * 2.0 * _x_minus_1_plus_exp_minus_x(x) / x**2
            left = np.einsum("nbk,nb->nk", U, s * np.exp(-(E[:, None] - e_end) / tau))
            right = np.einsum("nbk,nb->nk", U, s * np.exp(-(a - A[:, None]) / tau))
            cross += (s2 * left)[:, :, None, None] * (np.exp(-gap / tau)[:, None, :, None] * right[None, None])
    if rw > 0:
        mid = a - np.asarray(origin_s, np.float64)[:, None] + L / 2.0
        k = np.where(iu, np.broadcast_to(mid[:, :, None], (N, B, B)), 0.0)           # row b earlier than column b′
        within += rw**2 * (k + np.swapaxes(k, 1, 2))
        within[:, np.arange(B), np.arange(B)] += rw**2 * (mid - L / 6.0)                # a − t₀ + L/3
        cross += (rw**2 * np.einsum("nbk,nb->nk", U, mid))[:, :, None, None] * (later[:, None, :, None] * U.sum(axis=1)[None, None])
    cross += np.transpose(cross, (2, 3, 0, 1))
    cross[np.arange(N), :, np.arange(N), :] += np.einsum("nbi,nbc,ncj->nij", U, within, U)
    return cross


FLICKER_TERMS_PER_DECADE = 2

FLICKER_SHORTEST = 0.01
"""The shortest correlation time of the flicker mixture, as a fraction of the shortest plateau. The Allan variance
of adjacent 15 s means of flicker h/f is 2F² (F the floor; the PSD integral to 5 Hz); the mixture's from a tenth
of the plateau was 1.859 F², 7 % low, because the frequencies above 1/(2π · 1.5 s) that the mean of 15 s still
passes were left out (plateau means 100 apart: 8.62 against 8.81 F²). From a hundredth: 1.991 F² and 8.75 F².
Three or four terms per decade instead of two change these by under 1 %."""


def _span_s(pl: Plateaus) -> float:
    return max(float(np.ptp(pl.t_kept_s + pl.kept_s)), float(pl.kept_s.max()))


def flicker_taus(shortest_s: float, span_s: float) -> np.ndarray:
    """Correlation times [s] of the Gauss–Markov terms whose sum stands for flicker noise in the plateau
    means: log-spaced, `FLICKER_TERMS_PER_DECADE` per decade, from `FLICKER_SHORTEST` of the shortest plateau to
    the length of the run (a record cannot tell slower flicker from a constant bias)."""
    lo, hi = math.log10(FLICKER_SHORTEST * shortest_s), math.log10(max(span_s, shortest_s))
    return 10.0 ** np.linspace(lo, hi, max(int(round((hi - lo) * FLICKER_TERMS_PER_DECADE)) + 1, 2))


def flicker_weight(floor: float) -> float:
    """Variance s² of each term of the flicker mixture for an Allan-deviation floor `floor` [output].

    A Gauss–Markov term (variance s², time τ) has the one-sided PSD 4s²τ/(1 + (2πfτ)²); m terms per decade
    of τ sum to h/f with h = s² m / ln 10 between the extreme 1/(2πτ); flicker h/f has the ADEV floor
    σ_A² = 2 ln 2 · h. Hence s² = σ_A² ln 10 / (2 ln 2 · m).
    """
    return floor**2 * math.log(10.0) / (2.0 * math.log(2.0) * FLICKER_TERMS_PER_DECADE)


def plateau_drift_variance(floor, rw, length_s, taus, exp=np.exp):
    """The variance [output²] the drift adds to one plateau's mean when it averages `length_s` seconds:
    flicker of Allan floor F as the mixture of `flicker_taus` (terms of variance `flicker_weight`(F)),
    Σ_j 2 s² τ_j² (L/τ_j − 1 + e^{−L/τ_j})/L² (the interval-mean variance of `drift_covariance`), and a
    random walk q from the plateau's start, q² L/3. What the plateaus share (the slow terms' correlation
    from one plateau to the next, the walk's offset) is left out: this is the part a design can trade
    against averaging time. `exp` lets casadi expressions use it (L symbolic, L > 0)."""
    s2 = flicker_weight(1.0) * floor**2
    out = rw**2 * length_s / 3.0
    for tau in np.asarray(taus, dtype=np.float64):
        x = length_s / tau
        out = out + s2 * 2.0 * (x - 1.0 + exp(-x)) / (x * x)
    return out


def _variance_scoring(E, f, v, cnt, ss) -> tuple[float, np.ndarray, np.ndarray]:
    """−log likelihood of sums of squares ss, each of cnt independent N(0, E) values with E = E₀ + F²·f + q²·v, its
    gradient in (F², q²) and its expected information: ∂/∂E = −ss/(2E²) + cnt/(2E), E[∂²/∂E²] = cnt/(2E²)."""
    r = 1.0 / E
    dE = 0.5 * r * (cnt - ss * r)
    h = 0.5 * cnt * r * r
    hf, hv = h * f, h * v
    return (float(0.5 * (ss @ r) + 0.5 * (cnt @ np.log(E))), np.array([dE @ f, dE @ v]),
            np.array([[hf @ f, hf @ v], [hf @ v, hv @ v]]))


def _drift_in_scatter(pl: Plateaus) -> tuple[float, float]:
    """(a, b): the pooled within-plateau variance S = Σ scatter / Σ(n − 1) holds a unit flicker floor a times
    and a unit random walk b times, besides the white noise. With D(l) = E(z_{j+l} − z_j)², the scatter of n
    samples about their mean has E Σ(z_j − z̄)² = Σ_{l<n} (1 − l/n) D(l). For flicker h/f up to the Nyquist
    frequency (ADEV floor F, h = F²/(2 ln 2)) D(l) = 2h Cin(πl), Cin(x) = γ + ln x − Ci(x); for a walk of
    density q, E scatter = q² Δt (n² − 1)/6. For 300 samples a = 4.29 (4.28 over 400 000 samples of the
    FFT generator of `data_synth`): on 30 s plateaus at 10 Hz under flicker 1.5e−5 the white noise read from S,
    2S/m at Haar level m, took half of the flicker's 2F² at m = 8, and F came out 7–13 % low."""
    from scipy.special import sici

    n = pl.n.astype(np.int64)
    lag = np.arange(1, max(int(n.max()), 2), dtype=np.float64)
    x = math.pi * lag
    D = (np.euler_gamma + np.log(x) - sici(x)[1]) / math.log(2.0)         # 2h Cin(πl) per unit F²
    cd, cld = np.concatenate(([0.0], np.cumsum(D))), np.concatenate(([0.0], np.cumsum(lag * D)))
    scatter = cd[n - 1] - cld[n - 1] / n
    dof = float((n - 1).sum())
    dt = pl.kept_s / pl.n
    return float(scatter.sum()) / dof, float((dt * (n.astype(np.float64) ** 2 - 1.0)).sum()) / (6.0 * dof)


def file_origins(pl: Plateaus) -> np.ndarray:
    """The start time [s] of each plateau's file (its first plateau's first row), per plateau."""
    origin = np.empty(len(pl))
    for f in np.unique(pl.file):
        sel = pl.file == f
        origin[sel] = pl.t_start_s[sel].min()
    return origin


class NoiseBasis:
    """The unit covariance matrices of one log's plateau means, computed once per fit: ``flicker`` (N, N,
    the mixture for F = 1) and ``walk`` (N, N, for q = 1), and the within-plateau Haar design
    (``white``, ``walk_haar`` per (plateau, level), the counts and sums of squares)."""

    def __init__(self, pl: Plateaus, S: np.ndarray, inputs: np.ndarray | None = None):
        self.S = S
        self.n = pl.n
        # (N, 2, 2) the measured inputs' share of each plateau mean's covariance (by default the plateaus' own)
        self.inputs = inputs if inputs is not None else getattr(pl, "input_cov", None)
        self._pl = pl
        K = pl.haar_n.shape[1] if pl.haar_n is not None else 0
        m = 2.0 ** np.arange(K)
        dt = pl.kept_s / pl.n
        use = (pl.haar_n > 0) & (m[None, :] >= 8) if K else np.zeros((len(pl), 0), bool)
        self.count = np.where(use, pl.haar_n, 0).astype(float)                      # (N, K)
        self._use = use
        self.ss = np.where(use[..., None], pl.haar_ss, 0.0) if K else np.zeros((len(pl), 0, 2))
        self.white_haar = np.broadcast_to(2.0 / m, self.count.shape)                # × S_cc
        # S is the scatter about each plateau's mean, which holds the drift inside the plateau besides the white
        # noise: E S_cc = σ_w² + aF² + bq² (`_drift_in_scatter`); the white noise at level m is σ_w²·2/m
        self.drift_in_S = _drift_in_scatter(pl) if K else (0.0, 0.0)
        a, b = self.drift_in_S
        self.flicker_haar = 2.0 - a * self.white_haar                                # × F²
        self.walk_haar = (2.0 / 3.0) * m[None, :] * dt[:, None] - b * self.white_haar  # × q²
        # a transient that the fit models (longer than half a plateau) leaves, through the uncertainty of its
        # shape, more in the long Haar blocks than the noise does (a 0.2 % error of w² at τ = 1 s: 2.5e-4 of a
        # unit step against 5e-5 of noise at 64 samples, seen as flicker): the noise is then measured from
        # the plateau means alone
        self.has_within = bool(self.count.sum() > 0) and not getattr(pl, "transient_modelled", False)
        self.within = None          # `within_estimate`, once computed

    @functools.cached_property
    def flicker(self) -> np.ndarray:
        """(N, N) covariance of the plateau means for F = 1 (built on first use: O(N²) memory)."""
        pl = self._pl
        return flicker_weight(1.0) * sum(drift_covariance(pl.t_kept_s, pl.kept_s, pl.file, 1.0, tau)
                                         for tau in flicker_taus(float(pl.kept_s.min()), _span_s(pl)))

    @functools.cached_property
    def walk(self) -> np.ndarray:
        """(N, N) covariance of the plateau means for q = 1 (built on first use)."""
        pl = self._pl
        return random_walk_covariance(pl.t_kept_s, pl.kept_s, pl.file, file_origins(pl))

    def set_haar(self, haar_ss: np.ndarray) -> None:
        """Replace the Haar sums of squares (N, K, 2) (a fit that models the transient corrects them to its own)."""
        if self._use.size:
            self.ss = np.where(self._use[..., None], haar_ss, 0.0)
            self.within = None
            self.__dict__.pop("_haar_used", None)

    @functools.cached_property
    def _fixed_blocks(self) -> np.ndarray:
        """The white noise's and the measured inputs' share of the covariance as (N, 2, 2) blocks."""
        C = np.asarray(self.S, dtype=np.float64)[None, :, :] / np.asarray(self.n, dtype=np.float64)[:, None, None]
        return C + self.inputs if getattr(self, "inputs", None) is not None else C

    @functools.cached_property
    def _fixed(self) -> np.ndarray:
        """The white noise's and the measured inputs' share of the covariance, dense (built once)."""
        if as_blocks(len(self.n)):
            return dense(self._fixed_blocks)
        C = white_covariance(self.n, self.S)
        if getattr(self, "inputs", None) is not None:
            idx = np.arange(len(self.n))
            for c in (0, 1):
                for d in (0, 1):
                    C[2 * idx + c, 2 * idx + d] += self.inputs[:, c, d]
        return C

    @functools.cached_property
    def order(self) -> np.ndarray:
        """(2N,) the permutation from the plateau means' order [x_0, y_0, x_1, …] to channels first
        [x_0 … x_{N−1}, y_0 … y_{N−1}], in which each drift term fills one contiguous block."""
        N = len(self.n)
        return np.concatenate([np.arange(0, 2 * N, 2), np.arange(1, 2 * N, 2)])

    @functools.cached_property
    def _fixed_by_channel(self) -> np.ndarray:
        return np.ascontiguousarray(self._fixed[np.ix_(self.order, self.order)])

    def covariance_by_channel(self, sig: np.ndarray) -> np.ndarray:
        """`covariance` at the variance components σ = (F_x², q_x², F_y², q_y²), channels first (`order`):
        C = W + blockdiag(σ₀ K_F + σ₁ K_q, σ₂ K_F + σ₃ K_q), K_F = ``flicker``, K_q = ``walk``."""
        N = len(self.n)
        C = self._fixed_by_channel.copy()
        for c in (0, 1):
            blk = C[c * N:(c + 1) * N, c * N:(c + 1) * N]
            if sig[2 * c] > 0:
                blk += sig[2 * c] * self.flicker
            if sig[2 * c + 1] > 0:
                blk += sig[2 * c + 1] * self.walk
        return C

    @functools.cached_property
    def _drift_diagonals(self) -> tuple[np.ndarray, np.ndarray]:
        """Each plateau mean's own variance under unit flicker (F = 1) and unit walk (q = 1): the diagonals of
        ``flicker`` and ``walk``, without forming them."""
        pl = self._pl
        x = [pl.kept_s / tau for tau in flicker_taus(float(pl.kept_s.min()), _span_s(pl))]
        flick = flicker_weight(1.0) * sum(2.0 * _x_minus_1_plus_exp_minus_x(v) / v**2 for v in x)
        walk = pl.t_kept_s - file_origins(pl) + pl.kept_s / 3.0
        return flick, walk

    def drift_between(self, drift: dict, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(M, 2) the drift's covariance of plateaus p and q (index arrays, p before q in one file) per channel:
        the entries of the drift's covariance between plateaus for those pairs, from `drift_covariance`'s and `random_walk_covariance`'s
        closed forms."""
        pl = self._pl
        a, L = pl.t_kept_s, pl.kept_s
        gap = np.maximum(a[q] - (a[p] + L[p]), 0.0)
        flick = np.zeros(len(p))
        for tau in flicker_taus(float(L.min()), _span_s(pl)):
            sp, sq = (-np.expm1(-L[i] / tau) * tau / L[i] for i in (p, q))
            flick += sp * sq * np.exp(-gap / tau)
        flick *= flicker_weight(1.0)
        walk = a[p] - file_origins(pl)[p] + L[p] / 2.0
        return np.stack([drift.get(f"flicker_{ch}", 0.0) ** 2 * flick + drift.get(f"rw_{ch}", 0.0) ** 2 * walk
                         for ch in "xy"], axis=1)

    def semiseparable(self, drift: dict) -> "DriftCovariance":
        """`covariance` held by its generators and factorised in O(N) (`gyroid.semiseparable.DriftCovariance`): the
        diagonal blocks (white noise, the inputs' share, each mean's own drift variance) and the drift's terms."""
        from .semiseparable import DriftCovariance

        pl = self._pl
        C = self._fixed_blocks.copy()
        flick, walk = self._drift_diagonals
        for c, ch in ((0, "x"), (1, "y")):
            C[:, c, c] += drift.get(f"flicker_{ch}", 0.0) ** 2 * flick + drift.get(f"rw_{ch}", 0.0) ** 2 * walk
        return DriftCovariance(C, pl.t_kept_s, pl.kept_s, pl.file, file_origins(pl),
                               flicker_taus(float(pl.kept_s.min()), _span_s(pl)), flicker_weight(1.0), drift)

    def covariance(self, drift: dict | None) -> np.ndarray:
        """Covariance (2N, 2N) of the plateau means, ordered [x_0, y_0, x_1, y_1, …]; (N, 2, 2) blocks where no
        flicker or walk term is positive on more than `DENSE_WHITENING_MAX` plateaus (`as_blocks`), and where one is
        the O(N) `semiseparable` form (the same matrix, never formed)."""
        positive = any((drift or {}).get(k, 0.0) > 0 for k in NOISE_KEYS)
        if as_blocks(len(self.n)):
            return self.semiseparable(drift) if positive else self._fixed_blocks.copy()
        C = self._fixed.copy()
        if drift:
            for c, ch in ((0, "x"), (1, "y")):
                f, q = drift.get(f"flicker_{ch}", 0.0), drift.get(f"rw_{ch}", 0.0)
                if f > 0:
                    C[c::2, c::2] += f**2 * self.flicker
                if q > 0:
                    C[c::2, c::2] += q**2 * self.walk
        return C

    @functools.cached_property
    def _haar_used(self) -> list:
        """Per channel, the used Haar levels' (white, flicker and walk designs, counts, sums of squares)."""
        use = self.count > 0
        return [(self.white_haar[use], self.flicker_haar[use], self.walk_haar[use], self.count[use],
                 self.ss[..., c][use]) for c in (0, 1)]

    def _haar_expected(self, c: int, floor_sq: float, rw_sq: float) -> tuple:
        w, f, v, cnt, ss = self._haar_used[c]
        # the white share σ_w² = S_cc − aF² − bq² stays positive (a drift beyond all of the scatter: at most 1e-6 S)
        E = np.maximum(self.S[c, c] * w + floor_sq * f + rw_sq * v, 1e-6 * self.S[c, c] * w)
        return E, f, v, cnt, ss

    def within_scoring(self, c: int, floor_sq: float, rw_sq: float) -> tuple[float, np.ndarray, np.ndarray]:
        """`within_nll` of channel c at (F², q²), its gradient in (F², q²) and its expected information: with
        E = S_cc·w + F²·f + q²·v (``flicker_haar`` f = 2 − a·w and ``walk_haar`` v: the drift's own share less
        its share of S), ∂/∂E = −ss/(2E²) + count/(2E), E[∂²/∂E²] = count/(2E²), ∂E/∂F² = f, ∂E/∂q² = v (each ss
        is E·χ²_count)."""
        if not self.has_within:
            return 0.0, np.zeros(2), np.zeros((2, 2))
        return _variance_scoring(*self._haar_expected(c, floor_sq, rw_sq))

    def within_nll(self, c: int, floor: float, rw: float) -> float:
        """−log likelihood of channel c's within-plateau Haar statistics under (F, q) (module docstring)."""
        if not self.has_within:
            return 0.0
        E, _, _, cnt, ss = self._haar_expected(c, floor**2, rw**2)
        return float(0.5 * (ss @ (1.0 / E)) + 0.5 * (cnt @ np.log(E)))


def input_covariance(pl: Plateaus, dm_drate: np.ndarray, dm_dtheta: np.ndarray) -> np.ndarray | None:
    """The share of each plateau mean's covariance that its measured inputs bring, (N, 2, 2): a plateau's rate
    and angle are the means of the measured ones, known to Var = s²/n (``pl.rate_var``, ``pl.theta_var``), so
    the model at them is off by g δ with g = ∂m/∂Ω or ∂m/∂θ (N, 2) per unit: g gᵀ Var, summed. None for
    constant (commanded) inputs."""
    if pl.rate_var is None and pl.theta_var is None:
        return None
    out = np.zeros((len(pl), 2, 2))
    for g, v in ((dm_drate, pl.rate_var), (dm_dtheta, pl.theta_var)):
        if v is not None:
            out += g[:, :, None] * g[:, None, :] * v[:, None, None]
    return out


DENSE_WHITENING_MAX = 600
"""Up to this many plateaus a plateau-mean covariance is always dense (2N, 2N), white noise or not, so that the
fits of one log share one compilation and one code path; above, a block-diagonal covariance (white noise and
the inputs' share, no flicker or walk) is held as (N, 2, 2) blocks: O(N) memory and work where the dense form
took (2N)² · 8 B (0.85 GB on a 17 h staircase of 5 142 plateaus, copied once per candidate of a selection)."""


def as_blocks(n_plateaus: int) -> bool:
    """Whether a block-diagonal covariance of `n_plateaus` plateau means is held as (N, 2, 2) blocks."""
    return n_plateaus > DENSE_WHITENING_MAX


def dense(C: np.ndarray) -> np.ndarray:
    """A plateau-mean covariance as the dense (2N, 2N) matrix, ordered [x_0, y_0, x_1, …], from any form."""
    if hasattr(C, "factor"):        # `gyroid.semiseparable.DriftCovariance`
        return C.dense()
    if C.ndim == 2:
        return C
    k = len(C)
    out = np.zeros((2 * k, 2 * k))
    idx = np.arange(k)
    for c in (0, 1):
        for d in (0, 1):
            out[2 * idx + c, 2 * idx + d] = C[:, c, d]
    return out


def diagonal_blocks(C) -> np.ndarray:
    """The (N, 2, 2) diagonal blocks of a plateau-mean covariance in any form (dense, blocks, semiseparable)."""
    if hasattr(C, "factor"):
        return C.diagonal()
    if C.ndim == 3:
        return C
    n = C.shape[0] // 2
    i = np.arange(n)
    return C.reshape(n, 2, n, 2)[i, :, i, :]


def white_covariance(n: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Covariance of the plateau means under white noise alone: block-diagonal S/n_i, (2N, 2N), or (N, 2, 2)
    blocks above `DENSE_WHITENING_MAX` plateaus."""
    k = len(n)
    if as_blocks(k):
        return np.asarray(S, dtype=np.float64)[None, :, :] / np.asarray(n, dtype=np.float64)[:, None, None]
    C = np.zeros((2 * k, 2 * k))
    idx = np.arange(k)
    for c in (0, 1):
        for d in (0, 1):
            C[2 * idx + c, 2 * idx + d] = S[c, d] / n
    return C


def plateau_covariance(pl: Plateaus, S: np.ndarray, drift: dict | None, basis: NoiseBasis | None = None) -> np.ndarray:
    """Covariance (2N, 2N) of the plateau means under the noise model (module docstring), ordered
    [x_0, y_0, x_1, y_1, …] ((N, 2, 2) blocks where it is block-diagonal on more than `DENSE_WHITENING_MAX`
    plateaus). `drift`: ``flicker_x``, ``rw_x``, ``flicker_y``, ``rw_y`` (None: white only);
    `basis`: a `NoiseBasis` of `pl`, for repeated calls. The measured inputs' share ``pl.input_cov`` is included."""
    if not drift and getattr(pl, "input_cov", None) is None:
        return white_covariance(pl.n, S)
    if basis is None:
        basis = NoiseBasis(pl, S)
    return basis.covariance(drift)


def neg_reml(C: np.ndarray, e: np.ndarray, J: np.ndarray, with_quad: bool = False):
    """−log REML likelihood (up to a constant) of residuals e (2N,) with model Jacobian J (2N, p).

    with_quad: also return the GLS χ² of e after projecting out J, eᵀC⁻¹e − (AᵀB)ᵀ(AᵀA)⁻¹AᵀB."""
    from scipy.linalg import lapack

    bad = (1e300, math.inf) if with_quad else 1e300
    if hasattr(C, "factor"):    # `gyroid.semiseparable.DriftCovariance`: O(N)
        from .semiseparable import whiten

        try:
            f = C.factor
        except np.linalg.LinAlgError:
            return bad
        Ab = whiten(f, np.column_stack([J, e]))
        logdet_half = float(f.half_logdet)
    elif C.ndim == 3:           # (N, 2, 2) blocks: O(N)
        try:
            L = np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            return bad
        Ab = np.linalg.solve(L, np.column_stack([J, e]).reshape(len(C), 2, -1)).reshape(2 * len(C), -1)
        logdet_half = float(np.log(L[:, [0, 1], [0, 1]]).sum())
    else:
        L, info = lapack.dpotrf(C, lower=1)
        if info != 0:
            return bad
        Ab, info = lapack.dtrtrs(L, np.column_stack([J, e]), lower=1)
        logdet_half = float(np.log(np.diag(L)).sum())
    A, b = Ab[:, :-1], Ab[:, -1]
    try:
        cM = np.linalg.cholesky(A.T @ A)
    except np.linalg.LinAlgError:
        return bad
    z = np.linalg.solve(cM, A.T @ b)
    quad = float(b @ b - z @ z)
    value = float(logdet_half + np.log(np.diag(cM)).sum() + 0.5 * quad)
    return (value, quad) if with_quad else value


def reml_scoring(basis: "NoiseBasis", sig: np.ndarray, e: np.ndarray, J: np.ndarray):
    """`neg_reml` under ``basis.covariance`` at the variance components σ = (F_x², q_x², F_y², q_y²), its gradient
    in σ and the average information (Gilmour, Thompson & Cullis 1995): C = W + Σ_k σ_k B_k is linear in σ, so
    with P = C⁻¹ − C⁻¹J(JᵀC⁻¹J)⁻¹JᵀC⁻¹,

        ∂/∂σ_k = ½ [tr(P B_k) − eᵀP B_k P e],    AI_kl = ½ u_kᵀ P u_l,  u_k = B_k P e,

    (AI is the mean of the observed and expected information, to O(1)), B_k the flicker or walk basis on channel
    c's entries. Computed channels first (`NoiseBasis.order`: each B_k one contiguous block), C⁻¹ from the
    Cholesky factor by LAPACK ``potri``. Returns (value, gradient (4,), AI (4, 4)), or (inf, None, None) where C
    or JᵀC⁻¹J is not positive definite (J is first reduced to its span where its columns are not independent,
    `column_span`). (The observed information, 2 AI − ½ tr(P B_k P B_l), costs 40 % more
    per evaluation and took more evaluations, 221 against 189 over 16 logs of white, flicker and random-walk
    noise, in modified Newton steps.)"""
    o = basis.order
    return _reml_scoring(basis, sig, e[o], column_span(J[o]))


REML_SPAN_RTOL = 1e-8
"""`column_span` keeps the directions of the unit-norm columns whose singular value exceeds this share of the largest."""


def column_span(J: np.ndarray) -> np.ndarray:
    """J itself when its columns are independent, else a basis of their span (the REML depends on the design
    only through its span, up to a constant): the left singular vectors of J's unit-norm columns with singular
    values above `REML_SPAN_RTOL` of the largest. Decided from J alone, so the same for every σ of one estimate.
    Block means of a plan of ±Ω pairs average the rate columns nearly away: at 640 plateaus JᵀC⁻¹J was singular
    to 1e−16, its Cholesky factor failed or not with the tenth digit of σ, and the REML stopped at its start
    (a flicker of 1.5e−5 taken for 2e−6)."""
    J = np.asarray(J, dtype=np.float64)
    norms = np.linalg.norm(J, axis=0)
    use = norms > 0
    if not use.any():
        return J
    U, s, _ = np.linalg.svd(J[:, use] / norms[use], full_matrices=False)
    keep = s > REML_SPAN_RTOL * s[0]
    return J if keep.all() and use.all() else U[:, keep] * s[keep]


def _reml_scoring(basis: "NoiseBasis", sig: np.ndarray, e: np.ndarray, J: np.ndarray):
    """`reml_scoring` with e and J already channels first (`NoiseBasis.order`). P is not formed: P x = C⁻¹x − HᵀH x
    with H = cM⁻¹ JᵀC⁻¹, cM the Cholesky factor of JᵀC⁻¹J."""
    from scipy.linalg import lapack

    N = len(basis.n)
    bad = math.inf, None, None
    Lc, info = lapack.dpotrf(basis.covariance_by_channel(sig), lower=1, clean=1, overwrite_a=1)
    if info != 0:
        return bad
    Ci, info = lapack.dpotri(Lc, lower=1)       # C⁻¹ from the factor: a third of the flops of solving for I
    if info != 0:
        return bad
    Ci += Ci.T                                  # potri fills the lower triangle; the upper is the zeroed factor's
    Ci.flat[::2 * N + 1] *= 0.5
    G = Ci @ J
    try:
        cM = np.linalg.cholesky(J.T @ G)
    except np.linalg.LinAlgError:
        return bad
    H = np.linalg.solve(cM, G.T)
    Pe = Ci @ e - H.T @ (H @ e)
    value = float(np.log(np.diag(Lc)).sum() + np.log(np.diag(cM)).sum() + 0.5 * (e @ Pe))
    grad, U = np.zeros(4), np.zeros((2 * N, 4))
    for c in (0, 1):
        s = slice(c * N, (c + 1) * N)
        pe, Cicc, Hc = Pe[s], Ci[s, s], H[:, s]
        for j, B in enumerate((basis.flicker, basis.walk)):
            u = B @ pe
            U[s, 2 * c + j] = u
            tr_PB = float(np.einsum("ij,ij->", Cicc, B)) - float(np.einsum("ij,ij->", Hc @ B, Hc))
            grad[2 * c + j] = 0.5 * (tr_PB - float(pe @ u))
    return value, grad, 0.5 * (U.T @ (Ci @ U - H.T @ (H @ U)))


SCORING_TOLERANCE = 1e-4
"""`scoring` stops when the predicted decrease of −log L, −gᵀΔ, is below this [nats]."""
SCORING_SAME_OPTIMUM = 0.25
"""A run of `scoring` that comes within this squared distance (σ − σ*)ᵀ I (σ − σ*), I the information at its point
(half a standard error), of an optimum σ* an earlier run reached, at no lower −log L, takes that run's result: it
is climbing to the same optimum, and the later start is there to find another one. Over 19 logs of white,
flicker and random-walk noise: 282 → 247 REML evaluations (the paper log 22 → 17), every product within 0.001
of its standard error and every error within 0.03 % of the runs to the end."""
SCORING_MAX_STEPS = 60


def _solve_psd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A⁻¹b for a small positive semi-definite A (its pseudo-inverse where it is singular)."""
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A, rcond=1e-10, hermitian=True) @ b


def _held_sets(n: int) -> np.ndarray:
    """(2ⁿ, n): every set of components held at their lower bounds, the empty set first."""
    return np.array([[(m >> i) & 1 == 1 for i in range(n)] for m in range(1 << n)])


_HELD = {n: _held_sets(n) for n in (2, 4)}


def _box_step(g: np.ndarray, info: np.ndarray, down: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The step Δ that minimises the quadratic model gᵀΔ + ½ΔᵀIΔ over down ≤ Δ ≤ up: for every set of
    components held at their lower bound (2ⁿ sets, the empty one the Newton step), the minimum over the
    others, solved together as one batch; the best of those inside the box. Exact for a positive definite I
    when no upper bound binds (the box's upper ends are 10³ noise levels away): the constrained minimum is
    the free minimum of its own active set; a term whose optimum is 0 goes there in one step. Falls back to
    the clipped Newton step."""
    n = len(g)
    try:
        newton = np.linalg.solve(info, -g)
        if np.all(newton >= down) and np.all(newton <= up):
            return newton
    except np.linalg.LinAlgError:
        pass
    held = _HELD.get(n)
    if held is None:
        held = _HELD[n] = _held_sets(n)
    free = ~held
    both = free[:, :, None] & free[:, None, :]
    A = np.where(both, info, np.eye(n))                             # held rows and columns: the identity
    at = np.where(held, down, 0.0)                                  # (sets, n) held components' steps
    b = np.where(free, -g - at @ info, at)                          # info symmetric: (info @ at_s) per set
    try:
        steps = np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        steps = np.stack([np.where(h, down, 0.0) if h.all() else _held_step(g, info, down, h) for h in held])
    ok = np.all(steps >= down - 1e-12 * np.abs(down), axis=1) & np.all(steps <= up, axis=1)
    if not ok.any():
        return np.clip(steps[0], down, up)
    q = steps @ g + 0.5 * np.einsum("si,ij,sj->s", steps, info, steps)
    q[~ok] = np.inf
    return np.maximum(steps[int(np.argmin(q))], down)


def _held_step(g, info, down, held):
    """`_box_step`'s minimum with the components `held` at their lower bound, for a singular I."""
    step = np.where(held, down, 0.0)
    f = ~held
    step[f] = -_solve_psd(info[f][:, f], g[f] + info[f] @ step)
    return step


def scoring(parts, sig0: np.ndarray, lo: np.ndarray, hi: np.ndarray, trail: dict | None = None,
            found: list | None = None) -> tuple[np.ndarray, float, dict]:
    """Minimise a −log likelihood over variance components σ in the box [lo, hi] by projected scoring:
    `parts`(σ) gives (value, gradient, information); each step minimises the quadratic model over the box
    (`_box_step`: a component held at its lower bound is a term the data do not see), halved until the value
    falls (Armijo).
    Variance components, not their logs: at σ → 0 a log parametrisation has a vanishing gradient, and a
    quasi-Newton search stalled there (three L-BFGS-B starts on log σ ended at three optima 1 nat apart on the
    paper log; this reaches the best of them from one start). Stops when the predicted decrease is below
    `SCORING_TOLERANCE`. Returns (σ, value, report: steps, evaluations, converged).

    `trail`: a dict that runs from several starts share: a run that reaches a point an earlier run passed
    through returns that run's result (the path on from a point is the same). `found`: earlier runs' results; a
    run that comes within `SCORING_SAME_OPTIMUM` of one of their optima returns it."""
    sig = np.clip(np.asarray(sig0, dtype=np.float64), lo, hi)
    passed = [sig.tobytes()]
    if trail is not None and passed[0] in trail:
        return trail[passed[0]]
    val, g, info = parts(sig)
    evals, converged, step_n = 1, False, 0
    if not math.isfinite(val):
        return sig, val, {"steps": 0, "evaluations": 1, "converged": False}
    for step_n in range(SCORING_MAX_STEPS):
        step = _box_step(g, info, lo - sig, hi - sig)
        if -float(g @ step) < SCORING_TOLERANCE:
            converged = True
            break
        t = 1.0
        # a component the step holds at a bound is put exactly there (σ + (lo − σ) can miss lo by a rounding)
        to_lo, to_hi = step <= lo - sig, step >= hi - sig
        while True:
            new = np.clip(sig + t * step, lo, hi)
            if t == 1.0:
                new[to_lo], new[to_hi] = lo[to_lo], hi[to_hi]
            v2, g2, i2 = parts(new)
            evals += 1
            if v2 <= val + 1e-4 * float(g @ (new - sig)) or t < 1e-3:
                break
            t *= 0.5
        if not v2 <= val:                # no descent along the step: at the optimum to round-off
            converged = abs(v2 - val) < 1e-6 * max(1.0, abs(val))
            break
        sig, val, g, info = new, v2, g2, i2
        passed.append(sig.tobytes())
        if trail is not None and passed[-1] in trail:
            return trail[passed[-1]]
        for run in found or ():
            d = sig - run[0]
            if val >= run[1] and float(d @ info @ d) < SCORING_SAME_OPTIMUM:
                return run
    out = sig, val, {"steps": step_n, "evaluations": evals, "converged": converged}
    if trail is not None:
        trail.update(dict.fromkeys(passed, out))
    return out


def _bounds(pl: Plateaus, S: np.ndarray):
    """Search box of log(F), log(q) per channel: F from 10⁻³ to 10³ times the white standard error of a
    plateau mean, q from 10⁻³ to 10³ times that error per √(run length). A value at its lower bound means
    that term is not seen."""
    se = np.sqrt(np.diag(S) / pl.n.mean())
    span = _span_s(pl)
    out = []
    for c in (0, 1):
        out += [(math.log(1e-3 * se[c]), math.log(1e3 * se[c])),
                (math.log(1e-3 * se[c] / math.sqrt(span)), math.log(1e3 * se[c] / math.sqrt(span)))]
    return out


def _as_dict(h) -> dict:
    return dict(zip(NOISE_KEYS, np.exp(h).tolist()))


REML_BLOCKS = 400
"""`BlockMeans` averages consecutive plateaus into at most about this many blocks per channel: a REML evaluation
of 800 means costs what one of 400 plateaus does."""


class BlockMeans:
    """The plateau means' side of the drift's likelihood on a long log, in O(N) memory: the REML of the means of
    blocks of consecutive plateaus of one file (at most about `REML_BLOCKS` of them, ⌈N/REML_BLOCKS⌉ plateaus each),
    with the within-plateau Haar statistics of every plateau (`estimate_drift` with this as its basis). The block
    means ē = A e of the residuals have the model A J and the covariance A C Aᵀ, linear in (F², q²) like C; the
    drift's parts A K Aᵀ are applied by the semiseparable recursions (`drift_covariance_times`,
    `random_walk_covariance_times`) without forming K. A restricted likelihood of a linear transform of the data is
    exact for that transform: what it leaves out is the drift between plateaus of one block.

    Above `gyroid.fitting.REML_MAX_PLATEAUS` the drift came from inside the plateaus alone, whose long Haar blocks
    hold few differences: on 1 400 plateaus of 15 s at 10 Hz it put a flicker of 1.5e−5 at 1.3e−5 (the REML of all
    plateau means: 1.52e−5), the fit's reduced χ² was 1.136 (1.026), and `within_plateau_chi2` failed on 4 of 12 such
    logs."""

    def __init__(self, basis: NoiseBasis, e: np.ndarray, blocks: int | None = None):
        pl = basis._pl
        N = len(pl.n)
        size = 2 * max(1, math.ceil(N / (2 * (blocks or REML_BLOCKS))))        # even: pairs stay inside blocks
        group, nb, first = np.empty(N, dtype=np.int64), 0, []
        for idx in _by_file_in_time_order(pl.t_kept_s, pl.file):
            k = np.arange(len(idx)) // size
            group[idx] = nb + k
            nb += int(k[-1]) + 1
            first.append(idx[0:len(idx) - 1:2])
        self._pairs(basis, np.concatenate(first), np.reshape(e, (-1, 2)))
        self.group, self.size = group, size
        count = np.bincount(group, minlength=nb).astype(np.float64)
        self.n = count                              # the number of blocks is len(n), as for NoiseBasis
        self._fine = basis
        self._pl, self.S = pl, basis.S
        flick, walk = basis._drift_diagonals
        taus = flicker_taus(float(pl.kept_s.min()), _span_s(pl))
        origins = file_origins(pl)
        self.flicker, self.walk = np.empty((nb, nb)), np.empty((nb, nb))
        rows = np.arange(N)
        for lo in range(0, nb, DRIFT_TIMES_COLUMNS):       # A K Aᵀ a few columns of Aᵀ at a time: O(N) memory
            w = min(DRIFT_TIMES_COLUMNS, nb - lo)
            At = np.zeros((N, w))
            inside = (group >= lo) & (group < lo + w)
            At[rows[inside], group[inside] - lo] = 1.0 / count[group[inside]]
            KF = flicker_weight(1.0) * drift_covariance_times(pl.t_kept_s, pl.kept_s, pl.file, taus, At) + flick[:, None] * At
            Kq = random_walk_covariance_times(pl.t_kept_s, pl.kept_s, pl.file, origins, At) + walk[:, None] * At
            self.flicker[:, lo:lo + w], self.walk[:, lo:lo + w] = self.means(KF), self.means(Kq)
        fixed = self.means(basis._fixed_blocks.reshape(N, 4)).reshape(nb, 2, 2) / count[:, None, None]
        C = np.zeros((2 * nb, 2 * nb))
        i = np.arange(nb)
        for c in (0, 1):
            for d in (0, 1):
                C[c * nb + i, d * nb + i] = fixed[:, c, d]
        self._fixed_by_channel = C

    def means(self, X: np.ndarray) -> np.ndarray:
        """The block means A X of per-plateau rows X (N, …)."""
        X = np.asarray(X, dtype=np.float64)
        out = np.zeros((len(self.n),) + X.shape[1:])
        np.add.at(out, self.group, X)
        return out / self.n.reshape((-1,) + (1,) * (X.ndim - 1))

    def residuals(self, e: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The block means of residuals e (N, 2) and of the Jacobian J (2N, p), rows [x_0, y_0, …]."""
        nb = len(self.n)
        return self.means(np.reshape(e, (-1, 2))), self.means(np.reshape(J, (-1, 2, J.shape[1]))).reshape(2 * nb, -1)

    @functools.cached_property
    def order(self) -> np.ndarray:
        nb = len(self.n)
        return np.concatenate([np.arange(0, 2 * nb, 2), np.arange(1, 2 * nb, 2)])

    def covariance_by_channel(self, sig: np.ndarray) -> np.ndarray:
        """A C Aᵀ at σ = (F_x², q_x², F_y², q_y²), channels first (as `NoiseBasis.covariance_by_channel`)."""
        nb = len(self.n)
        C = self._fixed_by_channel.copy()
        for c in (0, 1):
            blk = C[c * nb:(c + 1) * nb, c * nb:(c + 1) * nb]
            if sig[2 * c] > 0:
                blk += sig[2 * c] * self.flicker
            if sig[2 * c + 1] > 0:
                blk += sig[2 * c + 1] * self.walk
        return C

    def _pairs(self, basis: NoiseBasis, i: np.ndarray, e: np.ndarray) -> None:
        """The differences d = e_j − e_i of disjoint pairs of adjacent plateaus (i, j = its successor in time, same
        file) and their variance E₀ + F² f + q² v: white S_cc(1/n_i + 1/n_j) and the inputs' share in E₀, and
        f, v = K_ii + K_jj − 2K_ij of the unit flicker mixture and walk (`NoiseBasis.drift_between`,
        ``_drift_diagonals``): the drift on the scale of one plateau, which the block means average out."""
        pl = basis._pl
        order = np.concatenate(list(_by_file_in_time_order(pl.t_kept_s, pl.file)))
        nxt = np.empty(len(order), dtype=np.int64)
        nxt[order[:-1]] = order[1:]
        i = i[np.isin(i, order[:-1])]
        j = nxt[i]
        flick, walk = basis._drift_diagonals
        unit = {k: 0.0 for k in NOISE_KEYS}
        f = flick[i] + flick[j] - 2.0 * basis.drift_between({**unit, "flicker_x": 1.0}, i, j)[:, 0]
        v = walk[i] + walk[j] - 2.0 * basis.drift_between({**unit, "rw_x": 1.0}, i, j)[:, 0]
        inputs = basis.inputs
        e0 = [basis.S[c, c] * (1.0 / pl.n[i] + 1.0 / pl.n[j])
              + (0.0 if inputs is None else inputs[i, c, c] + inputs[j, c, c]) for c in (0, 1)]
        d = e[j] - e[i]
        self.pairs = (i, j)
        self._pair_terms = [(e0[c], f, v, np.ones(len(i)), d[:, c] ** 2) for c in (0, 1)]

    def _pair_expected(self, c, floor_sq, rw_sq):
        e0, f, v, cnt, ss = self._pair_terms[c]
        return np.maximum(e0 + floor_sq * f + rw_sq * v, 1e-6 * e0), f, v, cnt, ss

    @property
    def within(self):
        return self._fine.within

    @property
    def has_within(self) -> bool:
        return self._fine.has_within

    def within_nll(self, c, floor, rw):
        """The samples' Haar statistics and the adjacent pairs' differences, −log likelihood."""
        return self._fine.within_nll(c, floor, rw) + _variance_scoring(*self._pair_expected(c, floor**2, rw**2))[0]

    def within_scoring(self, c, floor_sq, rw_sq):
        a, b = self._fine.within_scoring(c, floor_sq, rw_sq), _variance_scoring(*self._pair_expected(c, floor_sq, rw_sq))
        return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def block_estimate(basis: NoiseBasis, seen: dict, e: np.ndarray, J: np.ndarray) -> dict:
    """The drift terms that `within_seen` keeps, estimated again from the within-plateau Haar statistics and the
    REML of block means of the plateau residuals e (N, 2) with Jacobian J (2N, p) together (`BlockMeans`); the
    terms it drops stay 0. Returns `estimate_drift`'s dict with ``blocks`` and ``plateaus_per_block``."""
    blocks = BlockMeans(basis, e)
    e_b, J_b = blocks.residuals(e, J)
    out = estimate_drift(basis._pl, basis.S, e_b, J_b, basis=blocks, tests=False,
                         hold=[not seen.get(k, 0.0) > 0 for k in NOISE_KEYS])
    return {**out, "blocks": len(blocks.n), "plateaus_per_block": blocks.size}


def within_estimate(pl: Plateaus, S: np.ndarray, basis: NoiseBasis | None = None) -> dict:
    """(F, q) per channel from the within-plateau Haar statistics alone (no plateau means): the noise the
    samples show, against which the plateau means' scatter is judged. `scoring` per channel from the lower
    bounds, with and without the random walk; the walk is kept only where it raises the log-likelihood by
    more than `SEEN_LOG_LR` over flicker alone. Inside plateaus of seconds the two trade off (both grow with
    the Haar scale): on logs of flicker alone (1.5e−5) the unconstrained optimum put half of it into a walk of
    1–2e−5/√s, 0.01–1 nats better, and the plateau means then looked like drift beyond the noise the samples
    show (``slow_drift_*``), which averaged the errors over a walk the data never had (50 % too wide). All zero
    when no plateau has enough samples for a Haar level of at least 8 samples."""
    basis = basis or NoiseBasis(pl, S)
    if not basis.has_within:
        return dict.fromkeys(NOISE_KEYS, 0.0)
    lo, hi = (np.exp(2.0 * np.array(b)) for b in zip(*_bounds(pl, S)))
    sig = np.zeros(4)
    for c in (0, 1):
        blk = slice(2 * c, 2 * c + 2)

        parts = _haar_parts(basis, c)
        both, v_both, _ = scoring(parts, lo[blk], lo[blk], hi[blk])
        if both[1] <= lo[2 * c + 1]:        # no walk: the flicker-alone estimate is this one
            sig[blk] = both
            continue
        alone, v_alone, _ = scoring(parts, lo[blk], lo[blk], np.array([hi[2 * c], lo[2 * c + 1]]))
        sig[blk] = both if v_alone - v_both > SEEN_LOG_LR else alone
    return dict(zip(NOISE_KEYS, np.sqrt(sig).tolist()))


def within_seen(basis: NoiseBasis, within: dict, pl: Plateaus | None = None, e: np.ndarray | None = None) -> dict:
    """`within_estimate` with each term the samples do not see set to zero: a term is kept when dropping it
    raises the −log likelihood by more than `SEEN_LOG_LR`. Used where the plateau means do not take part in
    a REML (more than REML_MAX_PLATEAUS): a random walk barely constrained by 10 s plateaus (0.35 nats)
    would otherwise be extrapolated over a run of hours and dominate the covariance.

    With the plateau-mean residuals e (N, 2) of the fit, a walk the samples see must also survive the
    differences of adjacent plateau means (`adjacent_differences`), the next time scale up, at O(N): it is
    kept when the samples and those differences together favour it by more than `SEEN_LOG_LR`, at the
    samples' estimate. Inside the plateaus alone the test kept a walk on 2 of 100 white-noise chamber logs
    (the largest Haar level 3σ high by chance), which then spread a random walk of 2–4e−5/√s over a run of
    2.4 h (time_order failed); the adjacent means refute it. A flicker floor must pass the same test: the
    exact optimum of the Haar statistics kept a floor of 1.5–2.6e−5 on 3 of 100 white-noise chamber logs
    (long Haar blocks high by chance), and time_order failed on each. (The differences do not *estimate* the walk:
    the white-weighted fit's residuals carry the parameters' error from a strong walk, which differs
    between adjacent plateaus of other (θ, Ω), and gave q 3–6× too large.)"""
    out = dict(within)
    diffs = adjacent_differences(pl, e) if pl is not None and e is not None else None
    for c, ch in ((0, "x"), (1, "y")):
        f, q = within[f"flicker_{ch}"], within[f"rw_{ch}"]

        def between(f, q, c=c):
            if diffs is None:
                return 0.0
            d, white, walk, inputs = diffs
            var = basis.S[c, c] * white + inputs[:, c] + 2.0 * f**2 + q**2 * walk
            return float(np.sum(d[:, c] ** 2 / (2.0 * var) + 0.5 * np.log(var)))

        def nll(f, q, c=c):
            return basis.within_nll(c, f, q) + between(f, q)

        # without the walk, the flicker the samples show alone (a walk and a flicker trade off inside
        # plateaus: the null is the flicker refitted, not the joint estimate's with its walk removed)
        f0 = _flicker_alone(basis, c) if q > 0 else f
        keep = q > 0 and nll(f0, 0.0) - nll(f, q) > SEEN_LOG_LR
        f, q = (f, q) if keep else (f0, 0.0)
        out[f"rw_{ch}"] = q
        # a floor the adjacent means do not favour is the samples' alone: on a steep law (a knee) the trend
        # inside the plateaus, taken out at the fit's slope, leaves long Haar blocks a little high
        out[f"flicker_{ch}"] = f if nll(0.0, q) - nll(f, q) > SEEN_LOG_LR and between(0.0, q) > between(f, q) else 0.0
    return out


def _haar_parts(basis: NoiseBasis, c: int):
    """`scoring`'s parts for channel c's within-plateau Haar statistics alone, σ = (F², q²)."""
    def parts(v):
        return basis.within_scoring(c, v[0], v[1])
    return parts


def _flicker_alone(basis: NoiseBasis, c: int) -> float:
    """Channel c's flicker floor F from the within-plateau Haar statistics with no random walk (`scoring`)."""
    if not basis.has_within:
        return 0.0
    lo, hi = (np.exp(2.0 * np.array(b)) for b in zip(*_bounds(basis._pl, basis.S)))
    blk = slice(2 * c, 2 * c + 2)
    sig, _, _ = scoring(_haar_parts(basis, c), lo[blk], lo[blk], np.array([hi[2 * c], lo[2 * c + 1]]))
    return float(np.sqrt(sig[0]))


def adjacent_differences(pl: Plateaus, e: np.ndarray):
    """Differences of the plateau-mean residuals e (N, 2) over disjoint pairs of adjacent plateaus (same
    file, consecutive in time; pairs (0, 1), (2, 3), … of each run of them, so that they are independent
    under white noise and a random walk), with their variance per unit white S_cc and per unit q²:

        d = e_{i+1} − e_i,   Var d = S_cc (1/n_i + 1/n_{i+1}) + 2F² + q² (g_i + (L_i + L_{i+1})/3),

    g_i the gap between the two kept intervals, L their lengths (`random_walk_covariance`: Var m = u + L/3,
    Cov = u_i + L_i/2), 2F² a flicker floor's (the Allan variance of adjacent means), plus the measured inputs'
    share (``pl.input_cov``: the logged temperature's noise through ∂m/∂T, large on a steep law; their covariance
    across the pair, under a thermal lag, is left out, which only overstates it). Returns (d (M, 2),
    white (M,), walk (M,), inputs (M, 2))."""
    i, j = adjacent_pairs(pl)
    a, L, n = pl.t_kept_s, pl.kept_s, pl.n.astype(float)
    ee = np.asarray(e, dtype=np.float64).reshape(-1, 2)
    gap = np.maximum(a[j] - (a[i] + L[i]), 0.0)
    inp = getattr(pl, "input_cov", None)
    var_in = (np.zeros((len(i), 2)) if inp is None else
              np.diagonal(np.asarray(inp)[i], axis1=1, axis2=2) + np.diagonal(np.asarray(inp)[j], axis1=1, axis2=2))
    return ee[j] - ee[i], 1.0 / n[i] + 1.0 / n[j], gap + (L[i] + L[j]) / 3.0, var_in


def adjacent_pairs(pl: Plateaus) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) plateau indices of disjoint pairs of adjacent plateaus: consecutive in time within one file, pairs
    (0, 1), (2, 3), … of each run of them (i before j)."""
    o = np.lexsort((pl.t_kept_s, pl.file))
    f = pl.file[o]
    pairs, k = [], 0
    while k + 1 < len(o):
        if f[k] == f[k + 1]:
            pairs.append(k)
            k += 2
        else:
            k += 1
    k = np.asarray(pairs, dtype=int)
    return o[k], o[k + 1]


def estimate_drift(pl: Plateaus, S: np.ndarray, e: np.ndarray, J: np.ndarray, start: dict | None = None,
                   basis: NoiseBasis | None = None, tests: bool = True, hold=None) -> dict:
    """Maximum-likelihood (F, q) per channel from the within-plateau Haar statistics and the REML of the
    plateau residuals e (N, 2) with Jacobian J (2N, p) together (module docstring). `tests`: also the
    likelihood-ratio tests of each term (``flicker_seen_x``, …) and the likelihood without drift; an estimate
    that only starts the next noise iteration needs neither (eight REML evaluations fewer). `basis`: a
    `BlockMeans` makes it the REML of block means (e and J then those of the blocks). `hold`: (4,) booleans in
    `NOISE_KEYS` order, terms held at their lower bound (reported as 0)."""
    from ._threads import one_blas_thread

    basis = basis or NoiseBasis(pl, S)
    bounds = _bounds(pl, S)
    lower = np.array([b[0] for b in bounds])
    upper = np.array([b[1] for b in bounds])
    held = np.zeros(4, bool) if hold is None else np.asarray(hold, bool)
    upper = np.where(held, lower, upper)
    ev, Jo = e.ravel()[basis.order], column_span(J[basis.order])     # channels first: each drift term one block

    def within(h):
        d = np.exp(h)
        return basis.within_nll(0, d[0], d[1]) + basis.within_nll(1, d[2], d[3])

    def f(h):
        return neg_reml(basis.covariance_by_channel(np.exp(2.0 * h)), ev, Jo) + within(h)

    memo = {}

    def parts(sig):
        """−log L, its gradient in σ = (F², q²) and the information: the REML's average information
        (`reml_scoring`) and the Haar statistics' expected information (`NoiseBasis.within_scoring`). Remembered by
        σ: the two starts of a first estimate often meet (both at the box's lower corner after one step)."""
        key = sig.tobytes()
        if key in memo:
            return memo[key]
        value, grad, info = _reml_scoring(basis, sig, ev, Jo)
        if grad is None:
            return value, None, None
        for c in (0, 1):
            blk = slice(2 * c, 2 * c + 2)
            w, g_w, i_w = basis.within_scoring(c, sig[2 * c], sig[2 * c + 1])
            value += w
            grad[blk] += g_w
            info[blk, blk] += i_w
        memo[key] = out = value, grad, info
        return out

    if basis.within is None:
        basis.within = within_estimate(pl, S, basis)
    within_only = basis.within
    lo, hi = np.exp(2.0 * lower), np.exp(2.0 * upper)
    # a first estimate from two starts, the middle of the (log) box and the noise the samples show: the
    # likelihood can have two optima (a misspecified model's, 5 nats apart on a log fitted without its Earth
    # rate; only the middle start reached the better one); a later iteration from the last estimate
    starts = [np.array([(start or within_only).get(k, 0.0) ** 2 for k in NOISE_KEYS])] if start else [
        np.sqrt(lo * hi), np.array([within_only.get(k, 0.0) ** 2 for k in NOISE_KEYS])]
    # The matrices are small: multi-threaded BLAS only contends with JAX's threads (10x slower on 2 cores).
    with np.errstate(all="ignore"), one_blas_thread():
        trail = {}
        runs = []
        for s0 in starts:
            runs.append(scoring(parts, s0, lo, hi, trail, runs))
    sig, value, report = min(runs, key=lambda r: r[1])
    report = {**report, "evaluations": len(memo), "starts": len(runs)}      # distinct σ evaluated
    h = 0.5 * np.log(sig)
    solver = {"optimizer": "projected average-information scoring on the variance components (F^2, q^2)",
              "optimizer_success": bool(report["converged"]), "optimizer_steps": int(report["steps"]),
              "optimizer_evaluations": int(report["evaluations"]), "optimizer_starts": int(report["starts"])}
    if held.any():
        h = np.where(held, -np.inf, h)
    if not tests:
        return {**_as_dict(h), "within_plateau": within_only, "neg_log_likelihood": float(value), **solver}
    h_within = np.clip(np.log([max(within_only[k], 1e-300) for k in NOISE_KEYS]), lower, upper)
    def at(hv):     # a test point that is the estimate itself (a term already at its bound) costs nothing
        return value if np.allclose(hv, h, rtol=0.0, atol=1e-9) else f(hv)

    tests = {}
    for c, ch in ((0, "x"), (1, "y")):
        blk = slice(2 * c, 2 * c + 2)
        off, alone, inside = h.copy(), h.copy(), h.copy()
        off[2 * c] = lower[2 * c]
        inside[2 * c] = min(h_within[2 * c], h[2 * c])    # the flicker the samples show, no random walk
        inside[2 * c + 1] = lower[2 * c + 1]
        # flicker seen: the likelihood falls without it; drift beyond the within-plateau noise: the plateau
        # means are much less likely under the flicker the samples show (at most the joint estimate) alone
        tests[f"flicker_seen_{ch}"] = bool(at(off) - value > SEEN_LOG_LR)
        tests[f"slow_drift_{ch}"] = bool(at(inside) - value > SEEN_LOG_LR)
        alone[2 * c + 1] = lower[2 * c + 1]
        tests[f"rw_seen_{ch}"] = bool(at(alone) - value > SEEN_LOG_LR)
        other = h.copy()                   # the other channel's walk in this one: not excluded?
        other[2 * c + 1] = max(h[2 * (1 - c) + 1], h[2 * c + 1])
        tests[f"rw_as_other_{ch}"] = bool(at(other) - value < OTHER_WALK_LOG_LR)
    return {**_as_dict(h), **tests, "within_plateau": within_only, "neg_log_likelihood": float(value),
            "neg_log_likelihood_no_drift": float(at(lower)), **solver}


def uncertain_terms(drift: dict) -> list[bool]:
    """Which of s = (F_x, q_x, F_y, q_y) `marginal_covariance` averages over: a flicker floor the likelihood
    sees, and a channel's random walk when it shows one (seen, or needed by the plateau means beyond the
    noise seen within the plateaus: a slow drift that one run cannot pin down), or when the other channel
    shows one and this channel's data do not exclude a walk of the other's size (``rw_as_other_*``,
    `OTHER_WALK_LOG_LR`). Terms the data do not see stay at their estimate ≈ 0, so that an ideal log
    keeps its white-noise precision.

    The second rule is there because one channel can hide its walk: when the angles are swept in order, a
    walk's slow part lies along the model's angle pattern and the REML sees only the rest. With a walk of
    10⁻⁶/√s in both channels, one channel's residuals on 2 of 100 logs put its true walk at Δ log L ≈ 1.5
    below the optimum, its estimate at 0, and its d_xy errors 4× too small (z of 6–7); averaged like the
    other channel's, the d_xy z spread went from 1.40 to 1.13. Its test keeps a quiet channel beside a
    walking one out: averaging it regardless made D_y_d_yy's errors 1.7× too large (z spread 0.60 over 300
    logs with a walk of 3·10⁻⁶/√s in x alone; 0.93 with the test)."""
    shows = [drift.get(f"rw_seen_{ch}", False) or drift.get(f"slow_drift_{ch}", False) for ch in "xy"]
    walk = [shows[c] or (shows[1 - c] and drift.get(f"rw_as_other_{'xy'[c]}", True)) for c in (0, 1)]
    return [drift.get("flicker_seen_x", False), walk[0], drift.get("flicker_seen_y", False), walk[1]]


OTHER_WALK_LOG_LR = 6.0
"""A channel's data exclude the other channel's walk when it lowers their log-likelihood by more than this
(2ΔlogL > 12, p ≈ 5·10⁻⁴ on 1 dof); see `uncertain_terms`."""

SEEN_LOG_LR = 3.0
"""A noise term is *seen* when it raises the log-likelihood by more than this (a likelihood-ratio
statistic 2ΔlogL > 6: p ≈ 0.014 on 1 dof); see `uncertain_terms`."""


MARGINAL_DRAWS = 128
"""Quasi-random draws of the noise parameters in `marginal_covariance`."""

SOBOL_SEED = 20261215


@functools.lru_cache(maxsize=None)
def marginal_draws(d: int) -> np.ndarray:
    """(`MARGINAL_DRAWS`, d) uniform draws for `marginal_covariance`: scipy's scrambled Sobol points
    ``qmc.Sobol(d, scramble=True, seed=SOBOL_SEED).random(MARGINAL_DRAWS)``, kept in ``data/marginal_sobol.npz``
    for d = 1…4 (importing `scipy.stats` costs a fresh process 0.24 s; a test checks the table against scipy)."""
    from pathlib import Path

    with np.load(Path(__file__).parent / "data" / "marginal_sobol.npz") as z:
        u = np.array(z[f"d{d}"])
    u.setflags(write=False)
    return u

PROFILE_LOG_LR = 2.0
"""`marginal_covariance` sizes its proposal by where each noise term's conditional −log likelihood has
risen this much above its optimum (about 2σ)."""


PROFILE_STEPS = 10
"""Bisection steps for each profile bound in `marginal_covariance` (a width to 0.1 %: it only shapes the
proposal, whose errors the importance weights correct)."""


def _profile_upper(evaluate, s0: np.ndarray, i: int, nll_hat: float, basis: NoiseBasis) -> float:
    """The largest s_i (others as in s0) at which −log L is within `PROFILE_LOG_LR` of nll_hat, found by
    doubling from a scale and bisecting; s0[i] itself when no such point lies above it."""
    def inside(v):
        s = s0.copy()
        s[i] = v
        out = evaluate(s, full=False)
        return out is not None and out - nll_hat < PROFILE_LOG_LR

    lo = s0[i] if inside(s0[i]) else 0.0
    hi = max(2.0 * s0[i], math.sqrt(basis.S[i // 2, i // 2]) * 1e-3)
    steps = 0
    while inside(hi) and steps < 40:     # bracket the crossing
        lo, hi = hi, 2.0 * hi
        steps += 1
    if lo == 0.0 and not inside(0.0):
        return s0[i]
    for _ in range(PROFILE_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside(mid) else (lo, mid)
    return lo


def marginal_covariance(basis: NoiseBasis, drift: dict, X: np.ndarray, e: np.ndarray,
                        vary=(True, True, True, True), prior=None, G=None) -> tuple[np.ndarray, dict]:
    """Covariance of the fitted parameters with the noise parameters' own uncertainty included: the
    average over their posterior (likelihood as in `estimate_drift`, a flat prior on the standard
    deviations s = (F_x, q_x, F_y, q_y) ≥ 0) of the GLS covariance plus the spread of the GLS estimate,

        Cov = E_s[(XᵀV_s⁻¹X)⁻¹] + E_s[δ(s) δ(s)ᵀ],   δ(s) = (XᵀV_s⁻¹X)⁻¹XᵀV_s⁻¹e  (the linearised GLS shift
        from the reported estimate, which is the one at ŝ),

    by importance sampling: `MARGINAL_DRAWS` scrambled-Sobol draws (fixed seed) over the terms in `vary`,
    each from a Gaussian folded onto s ≥ 0, centred at ŝ and as wide as the profile of the likelihood: the
    points where the term's conditional −log likelihood has risen by `PROFILE_LOG_LR` lie 1.6 proposal σ
    out. A plug-in covariance at ŝ is too small where ŝ is uncertain (a random walk seen over one run: z
    spreads of 1.3–1.5 measured), and a second-order correction (Kenward–Roger) is too large where s sits
    at its bound 0 (ideal logs: errors 1.9× too large). The flat prior is on the standard deviations, not
    the variances (the usual weak prior for variance components that the data bound only from above): a flat
    prior on the variances put so much weight on large walks that θ_B's errors came out 1.25× too large
    (z spread 0.79 over 100 logs with a walk of 10⁻⁶/√s). The proposal is sized by the profile because the
    likelihood is far from quadratic in the variances near 0: the Fisher information there is largest, and
    a Gaussian proposal from it reached walks of 5·10⁻⁷/√s on a log whose likelihood had fallen by only 1.7
    at 10⁻⁶/√s, so the average missed exactly the walks that make the errors of d_xy 2–3× larger.

    X (2N, p): the model Jacobian in plateau-mean space; e (2N,): the residuals. Returns the covariance
    and a summary (the effective sample size of the draws, the terms averaged and their profile bounds,
    s's posterior means and standard deviations). `prior` = (P, g): information P (p, p) and gradient
    g = J_eᵀr_e of residual rows whose weights do not depend on s (spline penalties, the plateaus' own
    transient coefficients), added to every XᵀV⁻¹X and XᵀV⁻¹e.

    `G` (k, p): the gradients of reported quantities. For each, the summary's ``effective_dof`` is
    ν = 2V²/Var_s(g Φ_s gᵀ), V its averaged variance: how well the data pin the variance down (a
    Welch–Satterthwaite count from the posterior spread of the conditional variance; large where the
    noise parameters are well measured; reported, not applied: scaling the errors by the t-distribution's
    √(ν/(ν − 2)) over-corrected, random-walk z spreads 0.81 over 100 logs)."""
    from scipy.linalg import lapack
    from scipy.special import ndtri
    from ._threads import one_blas_thread

    s_hat = np.array([max(drift.get(k, 0.0), 0.0) for k in NOISE_KEYS])
    keep = np.asarray(vary, bool)
    P, g = prior if prior is not None else (np.zeros((X.shape[1],) * 2), np.zeros(X.shape[1]))
    if not keep.any():
        return np.linalg.inv(X.T @ np.linalg.solve(dense(basis.covariance(drift)), X) + P), {"draws": 0}
    Xe = np.asfortranarray(np.column_stack([X, e])[basis.order])      # channels first, as `covariance_by_channel`

    def evaluate(s, full=True):
        """−log posterior density (up to a constant) at s, with the GLS covariance and shift when `full`."""
        # dense: at most `REML_MAX_PLATEAUS`; LAPACK directly (scipy's checking wrappers cost as much as the
        # 164 × 164 factorisation itself, and this runs 200 times a fit)
        Lc, info = lapack.dpotrf(basis.covariance_by_channel(s * s), lower=1, overwrite_a=1)
        if info != 0:
            return None
        Ab, info = lapack.dtrtrs(Lc, Xe, lower=1)
        if info != 0:
            return None
        A, b = Ab[:, :-1], Ab[:, -1]
        M = A.T @ A + P
        cM, info = lapack.dpotrf(M, lower=1, clean=1)
        if info != 0:
            return None
        rhs = A.T @ b + g
        delta, _ = lapack.dpotrs(cM, rhs, lower=1)
        nll = (np.log(np.diag(Lc)).sum() + np.log(np.diag(cM)).sum() + 0.5 * (b @ b - rhs @ delta)
               + basis.within_nll(0, s[0], s[1]) + basis.within_nll(1, s[2], s[3]))
        if not full:
            return nll
        return nll, lapack.dpotrs(cM, np.eye(len(M)), lower=1)[0], delta

    with one_blas_thread():
        first = evaluate(s_hat)
        if first is None:
            raise np.linalg.LinAlgError("the noise model's covariance at its estimate is not positive definite")
        nll_hat, plug_in, delta_hat = first
        idx = np.flatnonzero(keep)
        width, bounds = np.zeros(len(idx)), {}
        for j, i in enumerate(idx):
            upper = max(_profile_upper(evaluate, s_hat, i, nll_hat, basis), s_hat[i])
            partner = i ^ 1                      # the channel's other term: flicker and walk trade off
            if keep[partner] and s_hat[partner] > 0:
                s_off = s_hat.copy()
                s_off[partner] = 0.0
                upper = max(upper, _profile_upper(evaluate, s_off, i, nll_hat, basis))
            lower = 0.0
            if s_hat[i] > 0:
                s_lo = s_hat.copy()
                s_lo[i] = 0.0
                if (evaluate(s_lo, full=False) or math.inf) - nll_hat > PROFILE_LOG_LR:
                    a_, b_ = 0.0, s_hat[i]
                    for _ in range(PROFILE_STEPS):
                        mid = 0.5 * (a_ + b_)
                        s_lo[i] = mid
                        a_, b_ = (a_, mid) if (evaluate(s_lo, full=False) or math.inf) - nll_hat < PROFILE_LOG_LR \
                            else (mid, b_)
                    lower = b_
            width[j] = max(upper - s_hat[i], s_hat[i] - lower, 1e-300) / 1.6
            bounds[NOISE_KEYS[i]] = [lower, upper]
        u = marginal_draws(len(idx))
        zq = ndtri(np.clip(u, 1e-12, 1 - 1e-12))
        rows = []
        for zrow in zq:
            s = s_hat.copy()
            s[idx] = np.abs(s_hat[idx] + width * zrow)
            out = evaluate(s)
            if out is None:
                continue
            t = (s[idx] - s_hat[idx]) / width
            t2 = (s[idx] + s_hat[idx]) / width
            log_q = float(np.sum(np.log(np.exp(-0.5 * t * t) + np.exp(-0.5 * t2 * t2)) - np.log(width)))
            rows.append((out[0] - nll_hat + log_q, out[1], out[2] - delta_hat, s))
    if not rows:
        return plug_in, {"draws": 0, "effective_draws": 0.0}
    logw = -np.array([r[0] for r in rows])
    w = np.exp(logw - logw.max())
    w /= w.sum()
    deltas = np.array([r[2] for r in rows])
    cov = sum(wi * r[1] for wi, r in zip(w, rows)) + (deltas * w[:, None]).T @ deltas
    ss = np.array([r[3] for r in rows])
    s_mean = w @ ss
    summary = {"draws": len(rows), "effective_draws": float(1.0 / np.sum(w**2)),
               "averaged": [NOISE_KEYS[i] for i in idx], "profile_bounds": bounds,
               "posterior_mean": dict(zip(NOISE_KEYS, s_mean.tolist())),
               "posterior_mean_square": dict(zip(NOISE_KEYS, (w @ ss**2).tolist())),
               "posterior_sd": dict(zip(NOISE_KEYS, np.sqrt(np.maximum(w @ (ss - s_mean) ** 2, 0.0)).tolist())),
               "inflation_vs_plug_in": float(np.max(np.diag(cov) / np.diag(plug_in)))}
    if G is not None:
        uu = np.array([np.einsum("kp,pq,kq->k", G, r[1], G) for r in rows])      # (draws, k) conditional variances
        V = np.einsum("kp,pq,kq->k", G, cov, G)
        var_u = w @ (uu - w @ uu) ** 2
        summary["effective_dof"] = [float(2 * v * v / vu) if vu > 0 else math.inf for v, vu in zip(V, var_u)]
    return 0.5 * (cov + cov.T), summary


def posterior_mean_drift(drift: dict, marginal: dict) -> dict:
    """The noise parameters whose covariance is the posterior mean of the plateau-mean covariance:
    s_k = √E[s_k²] for the terms `marginal_covariance` averaged (the covariance is linear in s²), the
    estimate for the others. The fit's estimate is the GLS under it. Its weights hedge over the noise
    models the data allow (a walk taken for flicker, a walk one channel hides), and its covariance under
    the posterior is exactly (XᵀV̄⁻¹X)⁻¹. The GLS at the estimate's covariance scattered 12 % more than
    under the true covariance (d_xy z spread 1.25 against 1.10 over 300 logs with a random walk and
    0.1 s settling); under V̄ the same logs give 1.21."""
    out = {k: drift[k] for k in NOISE_KEYS}
    for k in marginal.get("averaged", []):
        out[k] = math.sqrt(max(marginal["posterior_mean_square"][k], 0.0))
    return out


def plan_covariance(noise, dwell_s: np.ndarray, settle_s: float = 0.0) -> np.ndarray:
    """Covariance (2N, 2N) of the plateau means of a test plan run in the order given, under a fitted noise
    model `noise` (`gyroid.noisemodel.ChannelNoise`: white σ, ρ at f_s, flicker floors, random walks):
    plateau i lasts `dwell_s`[i] seconds of which the first `settle_s` are dropped. What a design predicts
    with it is what `gyroid fit` will report on that plan (one noise model, drift included)."""
    dwell = np.asarray(dwell_s, dtype=np.float64)
    start = np.concatenate([[0.0], np.cumsum(dwell)[:-1]])
    kept = np.maximum(dwell - settle_s, 1.0 / noise.sample_rate_hz)
    n = np.maximum(np.round(kept * noise.sample_rate_hz), 1.0)
    t, group = start + settle_s, np.zeros(len(dwell), int)
    C = dense(white_covariance(n, noise.covariance()))     # dense at any length: a design's plans are short
    if noise.has_drift:
        K_f = flicker_weight(1.0) * sum(drift_covariance(t, kept, group, 1.0, tau)
                                        for tau in flicker_taus(float(kept.min()), float(dwell.sum())))
        K_q = random_walk_covariance(t, kept, group, np.zeros(len(dwell)))
        for c, (f, q) in enumerate(((noise.flicker_x, noise.rw_x), (noise.flicker_y, noise.rw_y))):
            C[c::2, c::2] += f**2 * K_f + q**2 * K_q
    return C

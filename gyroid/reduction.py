"""Reduction of a sample log to plateau statistics (pure numpy, no file access).

A plateau is a run of consecutive rows of one file with constant (theta_deg, table_rate_dps).
Its first ``settle_s`` seconds are dropped as control-loop settling. Inside a plateau the inputs
are constant, so for a Gaussian model the sample likelihood reduces exactly to the plateau
means, the within-plateau covariance and the counts (numerics.md): the fit works on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError, OptionError
from .log import Log


@dataclass(frozen=True)
class Plateaus:
    """Per-plateau statistics of a log. Arrays have one entry per plateau (``mean``: (N, 2) for x, y).

    ``scatter`` is the within-plateau sum of squared deviations, (N, 2, 2); ``first_line`` and
    ``file`` locate each plateau in its source file; ``t_kept_s`` and ``kept_s`` are the start time
    and length [s] of the samples kept after settling (one sample spacing per sample). ``haar_ss`` and
    ``haar_n`` are the within-plateau Haar statistics of the kept samples (`haar_statistics`), which
    `gyroid.drift` uses to measure the noise inside the plateaus.
    """

    theta_deg: np.ndarray
    table_rate_dps: np.ndarray
    temperature_c: np.ndarray
    n: np.ndarray
    mean: np.ndarray
    scatter: np.ndarray
    t_start_s: np.ndarray
    t_kept_s: np.ndarray
    kept_s: np.ndarray
    file: np.ndarray
    first_line: np.ndarray
    n_rows: int
    n_dropped_plateaus: int
    settle_s: float = 0.0
    transient: object = None           # `gyroid.settling.Transient` measured from the log
    settle_auto: bool = False          # settle_s chosen from the measured transient
    transient_leftover_sigma: float = 0.0   # largest transient left in a plateau mean / its white stderr
    transient_modelled: bool = False   # the means keep the transient; the fit models it (`transient_chain`)
    settle_needed_s: float = 0.0       # what the measured transient needs (None: more than half a plateau)
    haar_ss: np.ndarray | None = None  # (N, K, 2) Σ of squared differences of adjacent 2^k-sample block means
    haar_n: np.ndarray | None = None   # (N, K) how many such differences (`haar_statistics`)
    haar_sum: np.ndarray | None = None  # (N, K, 2) Σ of the signed differences (earlier block − later), so that a
    # known linear trend inside the plateaus (the temperature's, on a ramp) can be taken out (`detrended`), with
    trend_t2: np.ndarray | None = None  # (N,) Σ(t − t̄)² [s²] and (N, 2) Σ(t − t̄)(z − z̄) of the kept samples
    trend_tz: np.ndarray | None = None
    trend_removed: np.ndarray | None = None  # (N, 2) the trend [output/s] already taken out of scatter and Haar
    # transient_modelled: the Haar and scatter Gram matrices of (z_x, z_y, the transient shapes of x (2), of
    # y (2)), (N, K, 6, 6) and (N, 6, 6), and the shape coefficients subtracted from the samples before
    # `haar_ss` and `scatter`, (N, 2, 2), so that the fit can put its own transient there (`haar_corrected`)
    haar_gram: np.ndarray | None = None
    haar_subtracted: np.ndarray | None = None
    scatter_gram: np.ndarray | None = None
    # ... and each plateau's own measurement of its transient (`gyroid.settling.shape_coefficients`): the shape
    # coefficients (N, 2, 2), their Gram (N, 2, 2, 2) and their derivative in (log τ, w²) (N, 2, 2, 2)
    transient_obs: np.ndarray | None = None
    transient_obs_gram: np.ndarray | None = None
    transient_obs_grad: np.ndarray | None = None
    # the logged temperature inside every plateau, for the thermal lag (`gyroid.thermal`): the kept samples in
    # up to TRACE_BLOCKS consecutive blocks, each block's mean time [s] and mean temperature [°C], (N, B), NaN-padded
    trace_t_s: np.ndarray | None = None
    trace_temperature_c: np.ndarray | None = None
    trace_n: np.ndarray | None = None  # (N, B) samples per block (the blocks' weights)
    lag_s: float = 0.0                 # `temperature_c` is the resonator's under this thermal lag τ_th [s]

    def __len__(self) -> int:
        return len(self.n)

    @property
    def n_samples(self) -> int:
        return int(self.n.sum())

    def pooled_covariance(self) -> np.ndarray:
        """The white per-sample covariance S of (z_x, z_y) [output²]: the pooled within-plateau sample
        covariance, Σ scatter / Σ(n − 1); where the means keep a modelled transient (``transient_modelled``),
        half the mean square of adjacent-sample differences (Haar level 0), which a transient decaying over
        many samples does not reach (the uncertainty of its shape would otherwise enter S)."""
        if self.transient_modelled and self.haar_gram is not None:
            return self.haar_gram[:, 0, :2, :2].sum(axis=0) / (2.0 * float(self.haar_n[:, 0].sum()))
        return self.scatter.sum(axis=0) / float((self.n - 1).sum())


def plateaus(log: Log, settle_s: float | str = "auto", min_samples: int = 2) -> Plateaus:
    """Split `log` into plateaus, drop each one's settling, and reduce to statistics.

    settle_s : seconds dropped at the start of every plateau, or ``"auto"``: the control-loop transient
        is measured from the log (`gyroid.settling`), just enough is dropped to leave less than 0.1/√N σ
        of it in every plateau mean (N plateaus), and the modelled rest is subtracted from the means. Either way the measured transient and what it leaves are recorded.
    """
    from . import settling

    auto = isinstance(settle_s, str)
    if auto and settle_s != "auto":
        raise OptionError("settle_s", f"expected seconds or 'auto', got {settle_s!r}")
    if not auto and not (settle_s >= 0 and math.isfinite(settle_s)):
        raise OptionError("settle_s", f"must be >= 0 seconds or 'auto', got {settle_s}")
    t, th, rate = log["time_s"], log["theta_deg"], log["table_rate_dps"]
    z = np.stack([log["z_x"], log["z_y"]], axis=1)
    change = np.ones(len(t), dtype=bool)
    change[1:] = (th[1:] != th[:-1]) | (rate[1:] != rate[:-1]) | (log.file_index[1:] != log.file_index[:-1])
    starts = np.flatnonzero(change)
    ends = np.append(starts[1:], len(t))
    n_all = ends - starts
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    tr, steps, sigma = _transient(z, t, starts, ends, log.file_index, dt, log["temperature_c"])
    K = tr.profile.shape[0] if tr is not None else 0
    # the drop is sized for twice the estimated τ: a transient seen near the noise has τ uncertain by tens of
    # per cent, and a drop sized for an underestimate leaves a bias (measured: k·D 0.6σ off at τ = 0.2 s)
    safe = tr._replace(tau_s=tuple(SETTLE_SAFETY * v for v in tr.tau_s)) if tr is not None else None
    needed = settling.settle_samples(safe, steps, n_all, sigma, K) if tr is not None else 0
    needed_s = None if tr is not None and tr.detected and needed >= K and \
        np.max(tr.leftover(steps, n_all, K, sigma)) >= settling.tolerance(len(n_all)) else needed * dt
    if auto:
        settle_s = needed * dt
    leftover, modelled = 0.0, False
    if tr is not None and tr.detected:
        user_drop = int(round(settle_s / dt))
        left = tr.leftover(steps, n_all, user_drop, sigma)
        leftover = float(left.max())
        # longer than half a plateau can clear: the fit models it over whole plateaus (shape from the samples,
        # size fitted with the products from the means and each plateau's own transient, shape uncertainty
        # propagated). A subtraction with the profile's estimate left a bias of e^{-W/τ} of itself (14σ at
        # τ = 1 s on 6 s plateaus); modelling only the undropped half cost k·D a factor 10 in precision (the
        # steps follow the table rate, so the means alone barely tell the transient's size from k·D)
        modelled = auto and needed_s is None
        if modelled:
            settle_s = 0.0
            tr, chain_coef = settling.refine(z, t, starts, ends, 0, tr, log.file_index)
    rows = []
    dropped = 0
    for i, (a, b) in enumerate(zip(starts, ends)):
        keep = a + int(np.searchsorted(t[a:b], t[a] + settle_s - 1e-9 * dt, side="left"))
        if b - keep < min_samples:
            dropped += 1
            continue
        zz = z[keep:b]
        if modelled:        # its chain over the plateaus (`settling.refine`), out of the within-plateau statistics
            lag = t[keep:b] - t[a]
            zz = zz - np.column_stack([tr.shapes(lag, c) @ chain_coef[i, c] if tr.tau_s[c] > 0 else 0 * lag
                                       for c in (0, 1)])
        m = z[keep:b].mean(axis=0)     # modelled: the mean keeps the transient, the fit models it
        d = zz - zz.mean(axis=0)
        dt_i = (t[b - 1] - t[keep]) / (b - keep - 1)
        if modelled:        # the shapes' statistics beside the samples', for `haar_corrected`/`scatter_corrected`
            lag = t[keep:b] - t[a]
            cols = np.column_stack([zz] + [tr.shapes(lag, c) if tr.tau_s[c] > 0 else np.zeros((len(lag), 2))
                                          for c in (0, 1)])                       # z_x, z_y, u_x1, u_x2, u_y1, u_y2
            haar = haar_statistics(cols, gram=True)
            dc = cols - cols.mean(axis=0)
            coef = (chain_coef[i], dc.T @ dc) + settling.shape_coefficients(z[keep:b], lag, tr)
        else:
            haar = haar_statistics(zz)
            coef = None
        sums = haar_statistics(zz[:, :2], signed=True)[0]
        tc = t[keep:b] - t[keep:b].mean()
        trend = (float(tc @ tc), tc @ d)          # Σ(t − t̄)², Σ(t − t̄)(z − z̄): for `detrended`
        blocks = np.array_split(np.arange(keep, b), min(TRACE_BLOCKS, b - keep))
        trace = np.full((3, TRACE_BLOCKS), np.nan)
        trace[:, :len(blocks)] = [[t[j].mean() for j in blocks], [log["temperature_c"][j].mean() for j in blocks],
                                  [len(j) for j in blocks]]
        rows.append((th[a], rate[a], log["temperature_c"][keep:b].mean(), b - keep, m, d.T @ d,
                     t[a], t[keep], (b - keep) * dt_i, log.file_index[a], log.line[a], haar, coef, trace, sums, trend))
    if not rows:
        raise InputError(log.files[0], None,
                         f"no plateau is longer than the settling time {settle_s:g} s (settle_s) plus {min_samples} samples")
    cols = list(zip(*rows))
    K = max(len(h[1]) for h in cols[11])
    shape = (6, 6) if modelled else (2,)
    haar_all, haar_n = np.zeros((len(rows), K) + shape), np.zeros((len(rows), K), dtype=np.int64)
    haar_sum = np.zeros((len(rows), K, 2))
    for i, ((ss, cnt), sums) in enumerate(zip(cols[11], cols[14])):
        haar_all[i, :len(cnt)], haar_n[i, :len(cnt)], haar_sum[i, :len(cnt)] = ss, cnt, sums
    cross = {}
    if modelled:
        haar_ss = np.stack([haar_all[..., 0, 0], haar_all[..., 1, 1]], axis=-1)
        cross = dict(haar_gram=haar_all, haar_subtracted=np.array([c[0] for c in cols[12]]),
                     scatter_gram=np.array([c[1] for c in cols[12]]),
                     **{k: np.array([c[j] for c in cols[12]]) for j, k in enumerate(
                         ("transient_obs", "transient_obs_gram", "transient_obs_grad"), start=2)})
    else:
        haar_ss = haar_all
    return Plateaus(
        theta_deg=np.array(cols[0]), table_rate_dps=np.array(cols[1]), temperature_c=np.array(cols[2]),
        n=np.array(cols[3], dtype=np.int64), mean=np.array(cols[4]), scatter=np.array(cols[5]),
        t_start_s=np.array(cols[6]), t_kept_s=np.array(cols[7]), kept_s=np.array(cols[8]),
        file=np.array(cols[9]), first_line=np.array(cols[10]), n_rows=len(t), n_dropped_plateaus=dropped,
        settle_s=float(settle_s), transient=tr, settle_auto=auto, transient_leftover_sigma=leftover,
        transient_modelled=modelled, settle_needed_s=needed_s, haar_ss=haar_ss, haar_n=haar_n,
        haar_sum=haar_sum, trend_t2=np.array([c[0] for c in cols[15]]), trend_tz=np.array([c[1] for c in cols[15]]),
        trace_t_s=np.array([c[0] for c in cols[13]]), trace_temperature_c=np.array([c[1] for c in cols[13]]),
        trace_n=np.nan_to_num(np.array([c[2] for c in cols[13]])), **cross,
    )


def haar_statistics(z: np.ndarray, gram: bool = False, signed: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Haar statistics of one plateau's samples z (n, C): for block sizes m = 2^k (k = 0, 1, …, while two
    blocks fit), the sum over disjoint pairs of adjacent blocks of the squared difference of their means,
    (K, C), and the number of pairs, (K,); `gram`: the sums of products of every pair of columns, (K, C, C);
    `signed`: the plain sums of the differences (earlier block − later), (K, C). The plateau's constant level cancels in every difference; for
    white noise of variance σ² each squared difference has mean 2σ²/m (its Allan variance at τ = mΔt is
    half that). O(n) work: each level averages the previous level's blocks in pairs."""
    level = np.asarray(z, dtype=np.float64)
    ss, cnt = [], []
    while len(level) >= 2:
        pairs = len(level) // 2
        a, b = level[0:2 * pairs:2], level[1:2 * pairs:2]
        d = a - b
        ss.append(d.sum(axis=0) if signed else d.T @ d if gram else (d * d).sum(axis=0))
        cnt.append(pairs)
        level = 0.5 * (a + b)
    C = np.shape(z)[1]
    return np.array(ss).reshape((len(cnt),) + ((C, C) if gram and not signed else (C,))), np.array(cnt, dtype=np.int64)


TRACE_BLOCKS = 8
"""Blocks per plateau in the temperature trace (`Plateaus.trace_t_s`): O(plateaus) memory, and for a thermal lag
of minutes a plateau's temperature is a straight line well inside eight blocks."""

SETTLE_SAFETY = 2.0
"""`auto` drops what a transient of this many times the estimated τ would need (`plateaus`)."""

MAX_PROFILE_SAMPLES = 2_000
"""The transient profile uses at most this many leading samples per plateau (its memory is N × K × 2 floats)."""


RAMP_C = 0.05
"""A log whose temperature changes by more than this inside the median plateau [°C] is on a ramp (`_transient`)."""


def _ramping(temperature, starts, ends) -> bool:
    change = [abs(temperature[b - 1] - temperature[a]) for a, b in zip(starts, ends) if b - a > 1]
    return bool(change) and float(np.median(change)) > RAMP_C


def _transient(z, t, starts, ends, file_index, dt, temperature=None):
    """The measured transient (`gyroid.settling.estimate`), the steps Δ_i and the white σ per channel."""
    from . import settling

    n_all = ends - starts
    half = n_all // 2
    level = np.array([z[a + h:b].mean(axis=0) for a, b, h in zip(starts, ends, half)])
    dev2 = sum(((z[a + h:b] - lv) ** 2).sum(axis=0) for a, b, h, lv in zip(starts, ends, half, level))
    nd = float(np.sum(np.maximum(n_all - half - 1, 0)))
    sigma = np.sqrt(dev2 / max(nd, 1.0))
    steps = settling.steps_between(level, file_index[starts], t[starts], t[ends - 1])
    # plateaus much shorter than the typical one (a row or two while the table accelerates) stay out of the
    # profile, so that they do not cut it short
    use = np.any(steps != 0, axis=1) & (n_all >= 0.5 * np.median(n_all))
    if not use.any() or np.any(sigma <= 0):
        return None, steps, sigma
    K = int(min(half[use].min(), MAX_PROFILE_SAMPLES))
    if K < 3:
        return None, steps, sigma
    head = z[starts[use][:, None] + np.arange(K)[None, :]]          # (N_use, K, 2)
    if temperature is not None and _ramping(temperature, starts, ends):
        # on a temperature ramp the outputs follow the temperature inside every plateau: a straight line through
        # each plateau's second half, extended back over its head, keeps that trend out of the transient
        for j, (a, b, h) in enumerate(zip(starts[use], ends[use], half[use])):
            tt = t[a + h:b] - t[a + h:b].mean()
            if len(tt) > 2 and tt @ tt > 0:
                slope = tt @ (z[a + h:b] - z[a + h:b].mean(axis=0)) / (tt @ tt)
                head[j] -= (t[a:a + K] - t[a + h:b].mean())[:, None] * slope[None, :]
    measured = level
    m = int(np.median(n_all[use] - half[use]))
    tr = settling.estimate(head, level[use], steps[use], sigma, dt, level_samples=m)
    for _ in range(3):      # a long transient still moves the second-half levels: correct them, re-estimate
        if not tr.detected:
            break
        level = measured - tr.mean_shift(steps, n_all, half)
        steps = settling.steps_between(level, file_index[starts], t[starts], t[ends - 1])
        again = settling.estimate(head, level[use], steps[use], sigma, dt, level_samples=m)
        if not again.detected:    # keep the estimate that saw the transient
            break
        tr = again
    return tr, steps, sigma


def detrended(pl: Plateaus, slope: np.ndarray) -> Plateaus:
    """`pl` with a known linear trend inside every plateau, `slope` (N, 2) [output/s], taken out of the
    within-plateau statistics (scatter, Haar), not the means: on a ramp the outputs follow the temperature.
    With τ = t − t̄ and b the slope beyond what is already removed (``trend_removed``):
    scatter − b·Στz − Στz·b + b b Στ²; a difference of adjacent m-sample blocks has mean μ = −b m Δt, so
    Σ(d − μ)² = Σd² − 2μ Σd + n_pairs μ² (`haar_sum` holds Σd). Composes: a second call removes the rest."""
    import dataclasses

    prev = pl.trend_removed if pl.trend_removed is not None else np.zeros((len(pl), 2))
    b = np.asarray(slope, dtype=np.float64) - prev
    tz = pl.trend_tz
    scatter = pl.scatter - b[:, :, None] * tz[:, None, :] - tz[:, :, None] * b[:, None, :] \
        + b[:, :, None] * b[:, None, :] * pl.trend_t2[:, None, None]
    m = 2.0 ** np.arange(pl.haar_ss.shape[1])
    mu = -b[:, None, :] * (m[None, :, None] * (pl.kept_s / pl.n)[:, None, None])
    cnt = pl.haar_n[..., None]
    return dataclasses.replace(
        pl, scatter=scatter, trend_tz=tz - b * pl.trend_t2[:, None], trend_removed=prev + b,
        haar_ss=np.maximum(pl.haar_ss - 2 * mu * pl.haar_sum + cnt * mu**2, 0.0), haar_sum=pl.haar_sum - cnt * mu)


def subset(pl: Plateaus, mask: np.ndarray) -> Plateaus:
    """The plateaus selected by a boolean mask."""
    import dataclasses

    arrays = {f.name: getattr(pl, f.name)[mask] for f in dataclasses.fields(pl)
              if isinstance(getattr(pl, f.name), np.ndarray)}
    return dataclasses.replace(pl, **arrays)


def _remove(coef: np.ndarray, subtracted: np.ndarray) -> np.ndarray:
    """V (N, 6, 2): z_c − δ_c·u_c as combinations of the Gram columns (z_x, z_y, u_x1, u_x2, u_y1, u_y2),
    δ = coef − subtracted (N, 2, 2) per channel."""
    d = np.asarray(coef) - subtracted
    V = np.zeros((len(d), 6, 2))
    V[:, 0, 0] = V[:, 1, 1] = 1.0
    V[:, 2:4, 0], V[:, 4:6, 1] = -d[:, 0], -d[:, 1]
    return V


def scatter_corrected(pl: Plateaus, coef: np.ndarray) -> np.ndarray:
    """`Plateaus.scatter` with the fit's transient (shape coefficients `coef`, (N, 2, 2)) in place of the one
    the reduction subtracted, Vᵀ G V (`_remove`), (N, 2, 2)."""
    V = _remove(coef, pl.haar_subtracted)
    return np.einsum("nia,nij,njb->nab", V, pl.scatter_gram, V)


def haar_corrected(pl: Plateaus, coef: np.ndarray) -> np.ndarray:
    """`Plateaus.haar_ss` with the fit's transient in place of the subtracted one (as `scatter_corrected`),
    (N, K, 2): the Haar sums of squares of z_c − δ_c·u_c from the Haar Gram matrices."""
    V = _remove(coef, pl.haar_subtracted)
    return np.maximum(np.einsum("nia,nkij,nja->nka", V, pl.haar_gram, V), 0.0)

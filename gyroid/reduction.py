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
    transient_corrected: bool = False  # that leftover (modelled) was subtracted from the means (auto)
    settle_needed_s: float = 0.0       # what the measured transient needs (None: more than half a plateau)
    haar_ss: np.ndarray | None = None  # (N, K, 2) Σ of squared differences of adjacent 2^k-sample block means
    haar_n: np.ndarray | None = None   # (N, K) how many such differences (`haar_statistics`)

    def __len__(self) -> int:
        return len(self.n)

    @property
    def n_samples(self) -> int:
        return int(self.n.sum())

    def pooled_covariance(self) -> np.ndarray:
        """Pooled within-plateau sample covariance of (z_x, z_y), Σ scatter / Σ(n − 1) [output²]."""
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
    tr, steps, sigma = _transient(z, t, starts, ends, log.file_index, dt)
    K = tr.profile.shape[0] if tr is not None else 0
    # the drop is sized for twice the estimated τ: a transient seen near the noise has τ uncertain by tens of
    # per cent, and a drop sized for an underestimate leaves a bias (measured: k·D 0.6σ off at τ = 0.2 s)
    safe = tr._replace(tau_s=tuple(SETTLE_SAFETY * v for v in tr.tau_s)) if tr is not None else None
    needed = settling.settle_samples(safe, steps, n_all, sigma, K) if tr is not None else 0
    needed_s = None if tr is not None and tr.detected and needed >= K and \
        np.max(tr.leftover(steps, n_all, K, sigma)) >= settling.tolerance(len(n_all)) else needed * dt
    if auto:
        settle_s = needed * dt
    leftover, corrected = 0.0, False
    if tr is not None and tr.detected:
        user_drop = int(round(settle_s / dt))
        left = tr.leftover(steps, n_all, user_drop, sigma)
        leftover = float(left.max())
        corrected = auto
    rows = []
    dropped = 0
    for i, (a, b) in enumerate(zip(starts, ends)):
        keep = a + int(np.searchsorted(t[a:b], t[a] + settle_s - 1e-9 * dt, side="left"))
        if b - keep < min_samples:
            dropped += 1
            continue
        zz = z[keep:b]
        if corrected:       # the modelled transient, out of the samples (mean and within-plateau statistics)
            zz = zz - tr.samples(steps[i], keep - a, b - a)
        m = zz.mean(axis=0)
        d = zz - m
        dt_i = (t[b - 1] - t[keep]) / (b - keep - 1)
        rows.append((th[a], rate[a], log["temperature_c"][keep:b].mean(), b - keep, m, d.T @ d,
                     t[a], t[keep], (b - keep) * dt_i, log.file_index[a], log.line[a], haar_statistics(zz)))
    if not rows:
        raise InputError(log.files[0], None,
                         f"no plateau is longer than the settling time {settle_s:g} s (settle_s) plus {min_samples} samples")
    cols = list(zip(*rows))
    K = max(len(h[1]) for h in cols[11])
    haar_ss, haar_n = np.zeros((len(rows), K, 2)), np.zeros((len(rows), K), dtype=np.int64)
    for i, (ss, cnt) in enumerate(cols[11]):
        haar_ss[i, :len(cnt)], haar_n[i, :len(cnt)] = ss, cnt
    return Plateaus(
        theta_deg=np.array(cols[0]), table_rate_dps=np.array(cols[1]), temperature_c=np.array(cols[2]),
        n=np.array(cols[3], dtype=np.int64), mean=np.array(cols[4]), scatter=np.array(cols[5]),
        t_start_s=np.array(cols[6]), t_kept_s=np.array(cols[7]), kept_s=np.array(cols[8]),
        file=np.array(cols[9]), first_line=np.array(cols[10]), n_rows=len(t), n_dropped_plateaus=dropped,
        settle_s=float(settle_s), transient=tr, settle_auto=auto, transient_leftover_sigma=leftover,
        transient_corrected=corrected, settle_needed_s=needed_s, haar_ss=haar_ss, haar_n=haar_n,
    )


def haar_statistics(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Haar statistics of one plateau's samples z (n, 2): for block sizes m = 2^k (k = 0, 1, …, while two
    blocks fit), the sum over disjoint pairs of adjacent blocks of the squared difference of their means,
    (K, 2), and the number of pairs, (K,). The plateau's constant level cancels in every difference; for
    white noise of variance σ² each squared difference has mean 2σ²/m (its Allan variance at τ = mΔt is
    half that). O(n) work: each level averages the previous level's blocks in pairs."""
    level = np.asarray(z, dtype=np.float64)
    ss, cnt = [], []
    while len(level) >= 2:
        pairs = len(level) // 2
        a, b = level[0:2 * pairs:2], level[1:2 * pairs:2]
        d = a - b
        ss.append((d * d).sum(axis=0))
        cnt.append(pairs)
        level = 0.5 * (a + b)
    return np.array(ss).reshape(-1, 2), np.array(cnt, dtype=np.int64)


SETTLE_SAFETY = 2.0
"""`auto` drops what a transient of this many times the estimated τ would need (`plateaus`)."""

MAX_PROFILE_SAMPLES = 2_000
"""The transient profile uses at most this many leading samples per plateau (its memory is N × K × 2 floats)."""


def _transient(z, t, starts, ends, file_index, dt):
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


def subset(pl: Plateaus, mask: np.ndarray) -> Plateaus:
    """The plateaus selected by a boolean mask."""
    import dataclasses

    arrays = {f.name: getattr(pl, f.name)[mask] for f in dataclasses.fields(pl)
              if isinstance(getattr(pl, f.name), np.ndarray)}
    return dataclasses.replace(pl, **arrays)

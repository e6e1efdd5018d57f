"""Reduction of a sample log to plateau statistics (pure numpy, no file access).

A plateau is a run of consecutive rows of one file with constant (theta_deg, table_rate_dps).
Its first ``settle_s`` seconds are dropped as control-loop settling. Inside a plateau the inputs
are constant, so for a Gaussian model the sample likelihood reduces exactly to the plateau
means, the within-plateau covariance and the counts (numerics.md): the fit works on these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .log import Log


@dataclass(frozen=True)
class Plateaus:
    """Per-plateau statistics of a log. Arrays have one entry per plateau (``mean``: (N, 2) for x, y).

    ``scatter`` is the within-plateau sum of squared deviations, (N, 2, 2); ``first_line`` and
    ``file`` locate each plateau in its source file; ``t_kept_s`` and ``kept_s`` are the start time
    and length [s] of the samples kept after settling (one sample spacing per sample).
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

    def __len__(self) -> int:
        return len(self.n)

    @property
    def n_samples(self) -> int:
        return int(self.n.sum())

    def pooled_covariance(self) -> np.ndarray:
        """Pooled within-plateau sample covariance of (z_x, z_y), Σ scatter / Σ(n − 1) [output²]."""
        return self.scatter.sum(axis=0) / float((self.n - 1).sum())


def plateaus(log: Log, settle_s: float = 1.0, min_samples: int = 2) -> Plateaus:
    """Split `log` into plateaus, drop each one's first `settle_s` seconds, and reduce to statistics."""
    if settle_s < 0:
        raise ValueError("settle_s must be >= 0")
    t, th, rate = log["time_s"], log["theta_deg"], log["table_rate_dps"]
    z = np.stack([log["z_x"], log["z_y"]], axis=1)
    change = np.ones(len(t), dtype=bool)
    change[1:] = (th[1:] != th[:-1]) | (rate[1:] != rate[:-1]) | (log.file_index[1:] != log.file_index[:-1])
    starts = np.flatnonzero(change)
    ends = np.append(starts[1:], len(t))
    rows = []
    dropped = 0
    for a, b in zip(starts, ends):
        keep = a + int(np.searchsorted(t[a:b], t[a] + settle_s, side="left"))
        if b - keep < min_samples:
            dropped += 1
            continue
        zz = z[keep:b]
        m = zz.mean(axis=0)
        d = zz - m
        dt = (t[b - 1] - t[keep]) / (b - keep - 1)
        rows.append((th[a], rate[a], log["temperature_c"][keep:b].mean(), b - keep, m, d.T @ d,
                     t[a], t[keep], (b - keep) * dt, log.file_index[a], log.line[a]))
    if not rows:
        raise InputError(log.files[0], None,
                         f"no plateau is longer than the settling time {settle_s:g} s (settle_s) plus {min_samples} samples")
    cols = list(zip(*rows))
    return Plateaus(
        theta_deg=np.array(cols[0]), table_rate_dps=np.array(cols[1]), temperature_c=np.array(cols[2]),
        n=np.array(cols[3], dtype=np.int64), mean=np.array(cols[4]), scatter=np.array(cols[5]),
        t_start_s=np.array(cols[6]), t_kept_s=np.array(cols[7]), kept_s=np.array(cols[8]),
        file=np.array(cols[9]), first_line=np.array(cols[10]), n_rows=len(t), n_dropped_plateaus=dropped,
        settle_s=float(settle_s),
    )


def subset(pl: Plateaus, mask: np.ndarray) -> Plateaus:
    """The plateaus selected by a boolean mask."""
    import dataclasses

    arrays = {f.name: getattr(pl, f.name)[mask] for f in dataclasses.fields(pl)
              if isinstance(getattr(pl, f.name), np.ndarray)}
    return dataclasses.replace(pl, **arrays)

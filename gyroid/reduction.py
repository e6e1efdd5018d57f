"""Reduction of a sample log to plateau statistics (pure numpy, no file access).

A plateau is a run of consecutive rows of one file with constant (theta_deg, table_rate_dps).
Its first ``settle_s`` seconds are dropped as control-loop settling. Inside a plateau the inputs
are constant, so for a Gaussian model the sample likelihood reduces exactly to the plateau
means, the within-plateau covariance and the counts (numerics.md): the fit works on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterator, NamedTuple

import numpy as np

from ._threads import on_one_blas_thread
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
    sample_s: float | None = None      # the sample spacing [s] (each plateau's own, `settling.sample_spacing`, then their median)
    transient: object = None           # `gyroid.settling.Transient` measured from the log
    settle_auto: bool = False          # settle_s chosen from the measured transient
    transient_leftover_sigma: float = 0.0   # largest transient left in a plateau mean / its white stderr
    transient_modelled: bool = False   # the means keep the transient; the fit models it (`transient_chain`)
    transient_finite: bool = False     # no decay describes it: dropped where the pooled profile is quiet
    settle_needed_s: float = 0.0       # what the measured transient needs (None: more than half a plateau)
    haar_ss: np.ndarray | None = None  # (N, K, 2) Σ of squared differences of adjacent 2^k-sample block means
    haar_n: np.ndarray | None = None   # (N, K) how many such differences (`haar_statistics`)
    haar_sum: np.ndarray | None = None  # (N, K, 2) Σ of the signed differences (earlier block − later), so that a
    # known linear trend inside the plateaus (the temperature's, on a ramp) can be taken out (`detrended`), with
    trend_t2: np.ndarray | None = None  # (N,) Σ(t − t̄)² [s²] and (N, 2) Σ(t − t̄)(z − z̄) of the kept samples
    trend_tz: np.ndarray | None = None
    trend_removed: np.ndarray | None = None  # (N, 2) the trend [output/s] already taken out of scatter and Haar
    # transient_modelled: the Haar and scatter Gram matrices of (z_x, z_y, the transient shapes of x (2), of
    # y (2), the time), (N, K, 7, 7) and (N, 7, 7), and the shape coefficients subtracted from the samples before
    # `haar_ss` and `scatter`, (N, 2, 2), so that the fit can put its own transient there (`haar_corrected`)
    haar_gram: np.ndarray | None = None
    haar_subtracted: np.ndarray | None = None
    scatter_gram: np.ndarray | None = None
    # ... and each plateau's own measurement of its transient (`gyroid.settling.shape_coefficients`): the shape
    # coefficients (N, 2, 2), their Gram (N, 2, 2, 2), their derivative in (log τ, w²) (N, 2, 2, 2) and the
    # coefficients of a unit trend inside the plateau (N, 2, 2) (`detrended`)
    transient_obs: np.ndarray | None = None
    transient_obs_gram: np.ndarray | None = None
    transient_obs_grad: np.ndarray | None = None
    transient_obs_trend: np.ndarray | None = None
    # the shapes' mean over each plateau's kept samples at their own times (N, 2, 2): rows missing from a log make the
    # samples uneven, where `gyroid.settling.mode_window_means` takes them even (`gyroid.fitting.transient_chain`)
    transient_window: np.ndarray | None = None
    # the logged temperature inside every plateau, for the thermal lag (`gyroid.thermal`): the kept samples in
    # up to TRACE_BLOCKS consecutive blocks, each block's mean time [s] and mean temperature [°C], (N, B), NaN-padded
    trace_t_s: np.ndarray | None = None
    trace_temperature_c: np.ndarray | None = None
    trace_n: np.ndarray | None = None  # (N, B) samples per block (the blocks' weights)
    # a held temperature channel's reading period [s] (0: fresh), the mean age of each trace block's reading [s]
    # (N, B) (`_reading_ages`; `temperature_c` is moved to the samples' times, the trace is as logged), and per
    # plateau what its trace's noise statistic expects of the held readings, as a share of a fresh channel's, and
    # its degrees of freedom (N, 2) (`_held_noise_factor`); None for a fresh channel
    temperature_held_s: float = 0.0
    temperature_held_jitter_s: float = 0.0   # the held readings' timing jitter, std [s] (0: on their grid; NaN: under
    # what the rows resolve, readings jittering about a row's time)
    trace_age_s: np.ndarray | None = None
    trace_noise_factor: np.ndarray | None = None
    # the sensor's noise level [°C²] (per row, as a fresh channel's) from the held readings' second differences
    # (`_reading_noise`), for logs whose plateaus hold too few readings to show it; None: not seen
    temperature_held_noise_c2: float | None = None
    lag_s: float = 0.0                 # `temperature_c` is the resonator's under this thermal lag τ_th [s]
    lag_q: float = 0.0                 # ... of this two-node shape q = τ₁τ₂/τ_th² (0: one node; `gyroid.thermal`)
    rate_var: np.ndarray | None = None   # (N,) variance of each plateau's mean measured table rate [(°/s)²], and
    theta_var: np.ndarray | None = None  # of its mean measured wave angle [°²] (None: the inputs are constant)
    segmentation: object = None        # the `Segmentation` that grouped the rows
    input_cov: np.ndarray | None = None  # (N, 2, 2) the share of each mean's covariance that the noise of its
    # measured inputs (rate, angle, temperature) brings at the fitted model's slopes; set by the fit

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


class _Run(NamedTuple):
    """The rows of one plateau: times [s], temperatures [°C], outputs (n, 2), its inputs as segmented (their
    first row's), and the measured table rate [°/s] and wave angle [°] per row (None: the logged inputs are
    constant over the plateau, e.g. commanded)."""
    t: np.ndarray
    temperature: np.ndarray
    z: np.ndarray
    theta_deg: float
    rate_dps: float
    file: int
    line: int
    rate_values: np.ndarray | None = None
    theta_values: np.ndarray | None = None


MEASURED = {"table_rate_dps": "table_rate_measured_dps", "theta_deg": "theta_measured_deg"}
"""Optional log columns with the measured table rate and wave angle beside the commanded ones: the commanded
ones segment the plateaus, the measured ones give their values (`plateaus`)."""


class Segmentation(NamedTuple):
    """How rows are grouped into plateaus: a new one starts where the table rate leaves the plateau's first
    row's by more than ``rate_tolerance_dps`` or the wave angle by more than ``angle_tolerance_deg`` (0: any
    change; for logs of the measured rate or angle, which jitter), or at a new file."""
    rate_tolerance_dps: float = 0.0
    angle_tolerance_deg: float = 0.0

    @property
    def exact(self) -> bool:
        return self.rate_tolerance_dps == 0 and self.angle_tolerance_deg == 0


def _piece(log: Log, a: int, b: int, values: tuple) -> tuple:
    return (log["time_s"][a:b], log["temperature_c"][a:b], log["z_x"][a:b], log["z_y"][a:b],
            *(v[a:b] if v is not None else None for v in values),
            log["theta_deg"][a], log["table_rate_dps"][a], int(log.file_index[a]), int(log.line[a]))


def _close(parts: list) -> _Run:
    cat = (lambda k: parts[0][k]) if len(parts) == 1 else \
        (lambda k: None if parts[0][k] is None else np.concatenate([p[k] for p in parts]))
    th, rate, f, line = parts[0][6:]
    # z is a Fortran-ordered (n, 2) view of a (2, n) array: every reduction over the samples then runs over a
    # contiguous column (numpy sums axis 0 of a C-ordered (n, 2) array twenty times slower)
    return _Run(cat(0), cat(1), np.stack([cat(2), cat(3)]).T, float(th), float(rate), f, line, cat(4), cat(5))


def _starts(th, rate, f, seg: Segmentation, ref) -> tuple[list[int], tuple]:
    """The rows of a chunk where a new plateau starts under a tolerance `seg`, given the open plateau's first row
    (θ, rate, file) `ref` (None: none open), and the last plateau's first row. Each search looks at a window
    that grows fourfold until it finds the next start, so the work is O(rows)."""
    n, i, out = len(th), 0, []
    if ref is None:
        out.append(0)
        ref = (th[0], rate[0], f[0])
    while i < n:
        w, j = 1024, n
        while True:
            k = min(i + w, n)
            off = (np.abs(th[i:k] - ref[0]) > seg.angle_tolerance_deg) | \
                (np.abs(rate[i:k] - ref[1]) > seg.rate_tolerance_dps) | (f[i:k] != ref[2])
            if off.any():
                j = i + int(np.argmax(off))
                break
            if k == n:
                break
            i, w = k, 4 * w
        if j == n:
            break
        out.append(j)
        ref = (th[j], rate[j], f[j])
        i = j + 1
    return out, ref


def runs(chunks, seg: Segmentation = Segmentation()) -> Iterator[_Run]:
    """Every plateau of a log given as consecutive `Log` chunks (one log, or `gyroid.io.LogSource.chunks`),
    in order, whatever the chunking: a plateau is a run of rows of one file with constant (theta_deg,
    table_rate_dps), or constant within the tolerances of `seg`; one open at the end of a chunk goes on into
    the next. Memory: the longest plateau. With a tolerance, or measured columns beside the commanded ones
    (`MEASURED`), each run carries the per-row values."""
    parts, key = [], None
    for ch in chunks:
        n = len(ch)
        if n == 0:
            continue
        th, rate, f = ch["theta_deg"], ch["table_rate_dps"], ch.file_index
        values = tuple(ch.columns.get(MEASURED[c], None if seg.exact else ch[c]) for c in ("table_rate_dps", "theta_deg"))
        if seg.exact:
            change = np.ones(n, dtype=bool)
            change[1:] = (th[1:] != th[:-1]) | (rate[1:] != rate[:-1]) | (f[1:] != f[:-1])
            if parts:
                change[0] = (th[0], rate[0], f[0]) != key
            cut = np.append(np.flatnonzero(change), n)
            key = (th[-1], rate[-1], f[-1])
        else:
            starts, key = _starts(th, rate, f, seg, key if parts else None)
            cut = np.array(starts + [n], dtype=np.int64)
        if cut[0] > 0:
            parts.append(_piece(ch, 0, int(cut[0]), values))
        for a, b in zip(cut[:-1], cut[1:]):
            if parts:
                yield _close(parts)
            parts = [_piece(ch, int(a), int(b), values)]
    if parts:
        yield _close(parts)


def _chunks_of(log) -> Callable:
    """A callable giving the log's chunks afresh for every pass: a `Log` is one chunk."""
    if isinstance(log, Log):
        return lambda: iter((log,))
    return log.chunks


class _Summary(NamedTuple):
    """What the transient's measurement needs of one plateau (`_transient`): O(MAX_PROFILE_SAMPLES) numbers."""
    n: int
    level: np.ndarray        # (2,) mean of the second half
    dev2: np.ndarray         # (2,) Σ squared deviations of the second half from it
    t0: float
    t1: float
    temperature0: float
    temperature1: float
    head_z: np.ndarray       # the first min(n // 2, MAX_PROFILE_SAMPLES) samples (k, 2) and their times (k,)
    head_t: np.ndarray
    slope: np.ndarray        # (2,) least-squares slope of the second half [output/s] (0 if under 3 samples)
    t_mid: float             # mean time of the second half [s]
    sxx: float               # Σ (t − t_mid)² over the second half [s²]: the slope's variance is σ²/sxx
    spacing_s: float         # median sample spacing over the first MAX_PROFILE_SAMPLES samples [s] (nan for one)
    file: int


def _summary(r: _Run) -> _Summary:
    from . import settling

    n = len(r.t)
    h = n // 2
    zh, th = r.z[h:], r.t[h:]
    level = zh.mean(axis=0)
    k = min(h, MAX_PROFILE_SAMPLES)
    tt = th - th.mean()
    slope = tt @ (zh - level) / (tt @ tt) if len(tt) > 2 and tt @ tt > 0 else np.zeros(2)
    return _Summary(n, level, ((zh - level) ** 2).sum(axis=0), float(r.t[0]), float(r.t[-1]),
                    float(r.temperature[0]), float(r.temperature[-1]), r.z[:k].copy(), r.t[:k].copy(),
                    slope, float(th.mean()), float(tt @ tt) if len(tt) > 2 else 0.0,
                    settling.sample_spacing(r.t[:MAX_PROFILE_SAMPLES + 1]) if n > 1 else math.nan, r.file)


def _statistics(r: _Run, settle_s: float, min_samples: int, tr=None, chain_coef=None):
    """One plateau's statistics after dropping its first `settle_s` seconds (None: too short); `chain_coef`
    (2, 2): its modelled transient (`settling.refine`), taken out of the within-plateau statistics."""
    from . import settling

    t, n = r.t, len(r.t)
    tol = 1e-9 * (t[-1] - t[0]) / max(n - 1, 1)
    keep = int(np.searchsorted(t, t[0] + settle_s - tol, side="left"))
    if n - keep < min_samples:
        return None
    modelled = chain_coef is not None
    zk, tk = r.z[keep:], t[keep:]
    zz = zk
    if modelled:        # its chain over the plateaus (`settling.refine`), out of the within-plateau statistics
        lag = settling.grid_lags(t)[keep:]          # on the plateau's own sample grid
        zz = zk - np.column_stack([tr.shapes(lag, c) @ chain_coef[c] if tr.tau_s[c] > 0 else 0 * lag
                                   for c in (0, 1)])
    m = zk.mean(axis=0)     # modelled: the mean keeps the transient, the fit models it
    d = zz - zz.mean(axis=0)
    nk = n - keep
    dt_i = (tk[-1] - tk[0]) / (nk - 1)
    if modelled:        # the shapes' statistics beside the samples', for `haar_corrected`/`scatter_corrected`
        cols = np.column_stack([zz] + [tr.shapes(lag, c) if tr.tau_s[c] > 0 else np.zeros((len(lag), 2))
                                      for c in (0, 1)] + [lag])          # z_x, z_y, u_x1, u_x2, u_y1, u_y2, t
        haar = haar_statistics(cols, gram=True, with_sums=True)
        dc = cols - cols.mean(axis=0)
        coef = (chain_coef, dc.T @ dc) + settling.shape_coefficients(zk, lag, tr) + (
            np.stack([tr.shapes(lag, c).mean(axis=0) if tr.tau_s[c] > 0 else np.zeros(2) for c in (0, 1)]),)
    else:
        haar = haar_statistics(zz, with_sums=True)
        coef = None
    *haar, sums = haar
    tc = tk - tk.mean()
    trend = (float(tc @ tc), tc @ d)          # Σ(t − t̄)², Σ(t − t̄)(z − z̄): for `detrended`
    nb = min(TRACE_BLOCKS, nk)       # consecutive blocks, the first nk % nb one sample longer (np.array_split's)
    size = np.full(nb, nk // nb)
    size[:nk % nb] += 1
    first = np.concatenate([[0], np.cumsum(size)[:-1]])
    trace = np.full((4, TRACE_BLOCKS), np.nan)
    Tk, Ta = r.temperature[keep:], r.temperature           # kept rows; all rows, the settling's too, for the probe
    changed = np.flatnonzero(Ta[1:] != Ta[:-1])[:HELD_PROBE] + 1
    # when, by how much, to what; and the plateau's first and last times with their values (`_held_period`): times,
    # not file rows, so that rows a DAQ dropped do not move the readings' grid
    gaps = (r.file, t[changed], Ta[changed] - Ta[changed - 1], Ta[changed],
            (t[0], float(Ta[0]), t[-1], float(Ta[-1]), r.line, r.line + n - 1))
    trace[:, :nb] = [np.add.reduceat(tk, first) / size, np.add.reduceat(Tk, first) / size, size, tk[first]]
    measured = [(float(v[keep:].mean()), float(v[keep:].var(ddof=1)) / nk) if v is not None else (x, 0.0)
                for v, x in ((r.rate_values, r.rate_dps), (r.theta_values, r.theta_deg))]
    return (measured[1][0], measured[0][0], r.temperature[keep:].mean(), nk, m, d.T @ d, t[0], tk[0], nk * dt_i,
            r.file, r.line, haar, coef, trace, sums, trend, (measured[0][1], measured[1][1]), gaps)


HELD_PROBE = 32
"""`_held_period` looks at the first this many changes of the temperature in each plateau: O(plateaus) memory."""

HELD_SHARE = 0.95
"""`_held_period`: the share of the gaps between changes that must be multiples of the period, and of the changes
that must share one phase modulo it (file by file), for the channel to count as held."""


HELD_CROSSING_VARY = 0.2
"""`_held_period`: a quantised channel that changes by one step at a time is held only where in at least this share
of the plateaus (of two gaps or more) the gaps span different numbers of periods: a fresh one crossing its steps
keeps one spacing while the rate holds, and the rate holds through a plateau."""

HELD_CROSSING_PLATEAUS = 10
"""... and in at least this many plateaus (one plateau of dithered gaps 38, 1, 1 took a fresh 0.1 °C channel for held)."""

HELD_ROW_TOL = 0.02
"""A grid point within this many rows past a row is taken as on it (a fitted grid of readings taken on rows is
exact only to its fit: ⌈φ + kP⌉ would move a reading one row late where the fit is a hair high)."""

HELD_MIN_PERIOD = 4.0
"""`_held_period`'s shortest reading period [rows]: at 3 every integer gap is within a row of a multiple of it."""


def _a_resolution(q: float) -> bool:
    """Whether a step q [°C] is one a sensor or DAQ resolves to: 1, 2, 2.5 or 5 times a power of ten, or a power
    of two (an ADC's 1/16 °C). A noise-free held reading on a ramp moves by rate × period between readings
    (1/30 °C at 2 °C/min and 1 Hz), which is none of these."""
    if not q > 0 or not math.isfinite(q):
        return False
    m = q / 10.0 ** math.floor(math.log10(q))
    b = math.log2(q)
    return any(abs(m - v) < 1e-6 * v for v in (1.0, 2.0, 2.5, 5.0, 10.0)) or abs(b - round(b)) < 1e-9


def _held_period(changes: list[tuple]) -> tuple[float, dict]:
    """The reading grid of a held temperature channel (a slow DAQ channel forward-filled into the gyro's rows):
    the period P [rows] and per file its phase φ and the readings' jitter σ [rows], reading k taken at row
    position φ + kP (+ a jitter of std σ, 0 where the readings keep to their grid) and first seen on the next row
    at or after it; (0, {}) for a fresh channel. `changes`: per plateau its file, the rows where the
    temperature changed (its first `HELD_PROBE`) and the steps there, and its edge rows (`_with_boundary_changes`);
    the gaps are those inside the plateaus and from each plateau's last change to the next one's first. A
    candidate P is the mean of the gaps about the commonest gap (its row either side, and further while the rows
    are filled: a jittered gap's spread), or 1/2 … 1/6 of it (a quantised reading may repeat: gaps of 3 and 4
    periods), at least `HELD_MIN_PERIOD`; held when at least `HELD_SHARE` of the gaps are within a row (or
    `HELD_JITTER_GAP` P, for readings that jitter) of a multiple of P and, file by file (files with fewer than
    three changes say nothing), a straight line through the changes against their reading numbers
    (`_reading_grid`) leaves them within one row of it, as the first rows after a grid of readings are, or
    scattered about it as readings jittering by at most `HELD_JITTER_MAX` P are. A 1 Hz channel at 10 Hz:
    P = 10; read every 4/3 s: P = 13.33; a DAQ that polls the sensor 1 Hz ± 80 ms: P = 10, σ ≈ 0.8 (± 30 ms about
    a row's time: σ is not resolved, `JITTER_RESOLVED`).

    A fresh channel changes on nearly every row, or, quantised, where the temperature crosses a step. A quiet
    quantised one (a controller's filtered value) crosses its steps at a spacing that a steady ramp makes regular:
    its changes are all one step q, in the ramp's direction, to multiples of q, with no reading dithering back, and
    equally spaced. Those change rows alone cannot tell it from a held channel, so where the changes are all one
    step q to multiples of it, q a resolution (`_a_resolution`), however many reverse (a ramp's corners), the gaps
    must also differ in their number of periods inside the plateaus, in at least `HELD_CROSSING_VARY` of them and of at least
    `HELD_CROSSING_PLATEAUS` (a held channel
    with sensor noise crosses a step at varying readings; a noise-free held one quantised coarser than it moves
    between readings by a whole number of readings is missed). Counted over the whole log, a fresh channel's
    spacing differs between ramps of different rates (0.05 °C steps at 2 °C/min up and 1 °C/min down: 15 and
    30 rows), and a little sensor noise makes its crossings jitter about a steady ramp's grid just as jittered
    readings do (0.01 °C steps at 1.5 °C/min with 0.001 °C of noise: every 4 rows ± 0.4)."""
    changes = _with_boundary_changes(changes)
    gaps = [np.diff(c[1]) for c in changes if len(c[1]) >= 2]
    files = {}
    for c in changes:
        if len(c[1]):
            files.setdefault(int(c[0]), []).append(np.asarray(c[1], dtype=np.float64))
    # and from each plateau's last change to the next one's first: a period as long as the plateaus leaves them
    # one change each, or none (a chamber sensor logged every 10 s on 10 s plateaus)
    across = []
    for f, rows in files.items():
        files[f] = rows = sorted(rows, key=lambda r: r[0])
        across.append(np.array([b[0] - a[-1] for a, b in zip(rows, rows[1:])], dtype=np.int64))
    g = np.concatenate(gaps + across).astype(np.int64) if gaps or across else np.zeros(0, np.int64)
    if len(g) < 10:
        return 0.0, {}
    size = np.abs(np.concatenate([np.asarray(c[2], np.float64) for c in changes if len(c[2])]))
    value = np.concatenate([np.asarray(c[3], np.float64) for c in changes if len(c[3])])
    q = size.max()
    crossings = bool(np.allclose(size, q, rtol=1e-6, atol=0.0) and _a_resolution(q)
                     and np.allclose(value / q, np.round(value / q), rtol=0.0, atol=1e-6))
    count = np.bincount(g)
    mode = int(np.argmax(count))
    # the gaps about the commonest one: its row and the next, and further while the rows about it are filled (one
    # empty row allowed) up to `HELD_JITTER_GAP` of it: jittered gaps spread by rows about the period, and their
    # mode is then anywhere in it, while a quantised channel's 2, 3 and 4 periods (20, 30, 40 rows) stay apart
    lo = hi = mode
    reach = max(1, int(HELD_JITTER_GAP * mode))
    while lo > max(mode - reach, 1) and (count[lo - 1] or lo > mode - 1 or lo >= 2 and count[lo - 2]):
        lo -= 1
    while hi < min(mode + reach, len(count) - 1) and (count[hi + 1] or hi < mode + 1
                                                       or hi + 2 < len(count) and count[hi + 2]):
        hi += 1
    near = float(g[(g >= lo) & (g <= hi)].mean())
    for d in range(1, 7):                   # the largest period the gaps are multiples of
        P = near / d
        if P < HELD_MIN_PERIOD - 0.1:       # (jittered readings every 4 rows leave gaps of 3 … 5, their mean 3.99)
            break
        k = np.maximum(np.round(g / P), 1.0)
        if np.mean(np.abs(g - k * P) <= max(1.0, HELD_JITTER_GAP * P) + 1e-9) < HELD_SHARE or _gaps_off_grid(g, k) \
                or np.mean(g < 0.5 * P) > HELD_SHORT_SHARE:
            continue
        if crossings:       # the share of plateaus whose gaps span different numbers of periods
            vary = [np.ptp(np.maximum(np.round(x / P), 1.0)) > 0 for x in gaps if len(x) >= 2]
            if len(vary) < HELD_CROSSING_PLATEAUS or np.mean(vary) < HELD_CROSSING_VARY:
                continue
        grid = {f: _reading_grid(cs, P) for f, cs in files.items() if sum(map(len, cs)) >= 3}
        if grid and all(v is not None for v in grid.values()):
            P_all = float(np.median([v[0] for v in grid.values()]))
            phase = {f: (v[1], v[2]) for f, v in grid.items()}
            jitter = float(np.median([v[2] for v in grid.values()]))
            for f, cs in files.items():         # a file of too few changes: its first change a reading
                phase.setdefault(f, (float(min(c[0] for c in cs)), jitter))
            return P_all, phase
    return 0.0, {}


def _reading_noise(changes: list[tuple], period: float, least: int = 20) -> float | None:
    """A held channel's noise level [°C²] per row (P ν_r, as a fresh channel of the same low-frequency level:
    `gyroid.thermal.sensor_noise_level`) from its readings themselves: over runs of three consecutive readings,
    each a period after the one before (the probe's changes in row order, across plateau edges), the second
    difference of their values is e₃ − 2e₂ + e₁ plus the ramp's curvature, so ν_r = mean(dd²)/6 over those within 5
    robust σ (a ramp's corner is an outlier; the median alone read a 0.01 °C-quantised reading 35 % high). None from
    fewer than `least`. A sensor logged every 10 s
    on 10 s plateaus fills all of a plateau's blocks with one reading, which then say nothing of its noise, and τ̂'s
    stated error had left the sensor's share out (its z over ten seeds −4.4 … 3.2)."""
    dd = []
    for f in {int(c[0]) for c in changes}:
        mine = [c for c in _with_boundary_changes(changes) if int(c[0]) == f and len(c[1])]
        if not mine:
            continue
        rows = np.concatenate([np.asarray(c[1], np.float64) for c in mine])
        val = np.concatenate([np.asarray(c[3], np.float64) for c in mine])
        o = np.argsort(rows, kind="stable")
        rows, val = rows[o], val[o]
        step = np.diff(rows)
        one = np.abs(step - period) <= max(1.0, HELD_JITTER_GAP * period)
        d = np.diff(val)
        both = one[1:] & one[:-1]
        dd.append((d[1:] - d[:-1])[both])
    dd = np.concatenate(dd) if dd else np.zeros(0)
    if len(dd) < least:
        return None
    scale = np.median(dd**2) / 0.4549                   # for the cut only: a quantised reading's dd is not normal
    return float(period * np.mean(dd[dd**2 <= 25.0 * scale] ** 2) / 6.0)


def _on_rows(changes: list[tuple], trace_first_s: np.ndarray, file: np.ndarray, dt: float) -> tuple:
    """The held-channel probe's times [s] (`_statistics`: per plateau its changes' times and its edges' times) and
    the trace blocks' first times (N, B) as rows of a regular grid from each file's first sample, round((t − t₀)/Δt),
    Δt the file's own spacing over its plateaus that lost no row (`dt`, the log's median spacing, where none), and
    those spacings {file: Δt}.
    Where a DAQ dropped rows the file's row numbers skip the readings' grid (one dropped row in
    each 1 000 left a 1 Hz channel's period at 0.999 s and its correction 0.014 °C off; three drops of 1 to 37 rows
    and it was not found), the times do not."""
    t0, step = {}, {}
    for f in {int(c[0]) for c in changes}:
        mine = [c[4] for c in changes if int(c[0]) == f]
        t0[f] = min(e[0] for e in mine)
        # the file's own spacing: its plateaus' spans over their rows, those that lost no row (within half a row of
        # the median spacing; a global median spacing 7e−5 low put ±1 ms of timestamp jitter 1.7 rows off the grid
        # over 25 800 rows)
        span = np.array([e[2] - e[0] for e in mine])
        rows = np.array([e[5] - e[4] for e in mine], dtype=np.float64)
        good = (rows > 0) & (np.abs(span - dt * rows) <= 0.5 * dt)
        step[f] = float(span[good].sum() / rows[good].sum()) if good.any() else dt
    out = []
    for c in changes:
        o, d = t0[int(c[0])], step[int(c[0])]
        row = lambda t: np.rint((np.asarray(t, dtype=np.float64) - o) / d)  # noqa: E731
        e = c[4]
        out.append((c[0], row(c[1]).astype(np.int64), c[2], c[3], (int(row(e[0])), e[1], int(row(e[2])), e[3])))
    origin = np.array([t0.get(int(f), 0.0) for f in file])
    spacing = np.array([step.get(int(f), dt) for f in file])
    return out, np.rint((trace_first_s - origin[:, None]) / spacing[:, None]), step


def _with_boundary_changes(changes: list[tuple]) -> list[tuple]:
    """`changes` (per plateau: file, change rows, steps, values, and its edges (first row, its value, last row, its
    value)) with a change on a plateau's first row where the previous plateau of its file ends on the row before
    with another value: a reading that lands on a plateau's first row (readings every 5 s on 10 s plateaus, one
    on each boundary) is otherwise seen in neither. The probe's length `HELD_PROBE` holds."""
    out = [list(c[:4]) for c in changes]
    order = sorted(range(len(changes)), key=lambda i: (int(changes[i][0]), changes[i][4][0]))
    for a, b in zip(order, order[1:]):
        (fa, ea), (fb, eb) = (changes[a][0], changes[a][4]), (changes[b][0], changes[b][4])
        if fa == fb and eb[0] == ea[2] + 1 and eb[1] != ea[3]:
            c = out[b]
            c[1] = np.concatenate([[eb[0]], c[1]])[:HELD_PROBE]
            c[2] = np.concatenate([[eb[1] - ea[3]], c[2]])[:HELD_PROBE]
            c[3] = np.concatenate([[eb[1]], c[3]])[:HELD_PROBE]
    return [tuple(c) for c in out]


def _gaps_off_grid(g: np.ndarray, k: np.ndarray) -> bool:
    """Whether the gaps g [rows] between changes, numbered k periods each, are not k P on average for one P (fitted
    through the origin): each number with ten gaps or more must have its mean within a row plus four standard
    errors of k P. The gaps between first rows ⌈φ + jP⌉ of an exact grid are each within a row of k P, and jittered
    readings scatter them about it; a quantised fresh channel's crossings at 3.53 readings per step are 30 and 40
    rows apart, which the jitter's tolerance would take for 2 and 3 periods of 13.3 (means 2.1 and 1.85 rows off
    the best P)."""
    ks, inv, n = np.unique(k, return_inverse=True, return_counts=True)
    mean = np.bincount(inv, weights=g) / n
    sd = np.sqrt(np.maximum(np.bincount(inv, weights=g * g) / n - mean**2, 0.0))
    use = n >= 10
    if not use.any():
        return False
    P = np.sum((n * ks * mean)[use]) / np.sum((n * ks * ks)[use])
    return bool(np.any(np.abs(mean - ks * P)[use] > 1.0 + 4.0 * sd[use] / np.sqrt(n[use])))


def _reading_grid(changes: list[np.ndarray], P0: float) -> tuple[float, float, float] | None:
    """One file's reading grid (P, φ) [rows] from its plateaus' change rows (in file order) and a first period P0:
    each change gets its reading number from the grid fitted so far (least squares of the rows on the numbers,
    plateau by plateau, so that a period known to a fraction of a row carries across the gaps between
    plateaus), and the grid holds when every change lies within one row after it (the 1st to 99th percentile
    of the residuals span at most 1.05 rows). φ is then the latest phase that no change precedes (the residuals'
    1st percentile: a glitch of one row moved the minimum by 4 rows), so that each change is the first row at or
    after its grid point, ⌈φ + kP⌉, and σ = 0. Where the changes keep to that span but not to those rows (readings
    jittering about a row's time fall on either side of it at random), or scatter wider, and there are at least
    `HELD_JITTER_MIN_CHANGES`, the readings jitter: φ and σ by the moments of their rows (`_jittered_phase`),
    held when σ is at most `HELD_JITTER_MAX` P and the 1st to 99th percentile span at most 1.5 + 5.5σ (a normal
    jitter's span is 4.65σ, plus a row). None otherwise."""
    changes = sorted(changes, key=lambda c: c[0])
    c0 = changes[0][0]
    P, phi = P0, c0
    sums = np.zeros(5)                      # n, Σk, Σk², Σc, Σkc
    rows, nums = [], []
    for c in changes:
        k = np.round((c - phi) / P)
        rows.append(c)
        nums.append(k)
        sums += [len(c), k.sum(), (k * k).sum(), c.sum(), (k * c).sum()]
        n, sk, skk, sc, skc = sums
        den = n * skk - sk * sk
        if den > 0:
            P = (n * skc - sk * sc) / den
            phi = (sc - P * sk) / n
    c, k = np.concatenate(rows), np.concatenate(nums)
    res = c - (phi + P * k)
    if len(c) < 3 or P < HELD_MIN_PERIOD - 0.1:
        return None
    span = np.quantile(res, 0.99) - np.quantile(res, 0.01)
    first = phi + np.quantile(res, 0.01)
    # without jitter every change is on the row the grid puts it (⌈φ + kP⌉); readings that jitter about a row's
    # time fall on either side of it, at random, within a span of one row all the same
    if span <= 1.05 and np.mean(np.ceil(first + P * k - HELD_ROW_TOL) == c) >= 0.99:
        return float(P), float(first), 0.0
    if len(c) < HELD_JITTER_MIN_CHANGES:
        return None
    phi_j, sigma = _jittered_phase(c, k, P, phi)
    if not sigma <= HELD_JITTER_MAX * P or span > 1.5 + 5.5 * sigma:
        return None
    return float(P), phi_j, sigma


HELD_JITTER_GAP = 0.3
"""`_held_period`: with readings that jitter, the gaps between changes must lie within this share of the period
(or a row) of a multiple of it."""

HELD_SHORT_SHARE = 0.01
"""`_held_period`: the largest share of gaps under half the period (a held channel's readings are a period apart, to
within their jitter; a quantised fresh one dithers back a row after crossing a step: 5 % of its gaps at 0.002 °C of
noise on 0.1 °C steps)."""

HELD_JITTER_MAX = 0.1
"""`_reading_grid`: the largest jitter of the readings' times it accepts, as a share of the period: the readings
are then numbered without doubt (a reading 5σ early is still half a period from its neighbour)."""

HELD_JITTER_MIN_CHANGES = 20
"""`_reading_grid`: a file's grid with jitter is estimated from at least this many changes."""


def _ceil_moments(g: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """E⌈y⌉ and E⌈y⌉² for y ~ N(g, σ²) [rows], elementwise: the row where a reading taken at y first shows."""
    from scipy.special import ndtr

    w = int(np.ceil(7.0 * sigma)) + 2
    m = np.floor(g)[:, None] + np.arange(-w, w + 2)[None, :]
    p = ndtr((m - g[:, None]) / sigma) - ndtr((m - 1.0 - g[:, None]) / sigma)      # P(m − 1 < y ≤ m)
    return (p * m).sum(axis=1), (p * m * m).sum(axis=1)


JITTER_FLOOR = 0.02
"""`_jittered_phase`'s least jitter [rows]."""

JITTER_RESOLVED = 0.5
"""The least jitter [rows] that `Plateaus.temperature_held_jitter_s` reports; NaN (fit.json null) below. Readings
jittering about a row's time fall on either side of it half the time whatever their jitter under a row, so the
rows barely measure it (a review found 0.002 s reported for 30 ms); the phase, which the ages need, is measured."""


def _jittered_phase(c: np.ndarray, k: np.ndarray, P: float, phi: float, most: int = 1000) -> tuple[float, float]:
    """The phase φ and jitter σ [rows] of readings taken at φ + kP + ε, ε ~ N(0, σ²), each first shown on the row
    ⌈φ + kP + ε⌉ = c: by the moments, mean_k E⌈φ + kP + ε⌉ = mean c and mean_k E(⌈φ + kP + ε⌉ − φ − kP)² =
    mean (c − φ − kP)², solved in turn (`_ceil_moments`; both sides rise with φ, the second with σ), from the
    least-squares line's φ − ½ (a reading shows on average half a row after it is taken). `most` changes, evenly
    chosen, are enough. Where the first moment is flat in φ (σ well under a row, readings on rows) φ is the latest
    that meets it, as `_reading_grid` takes the latest phase of a grid without jitter."""
    if len(c) > most:
        pick = np.linspace(0, len(c) - 1, most).astype(np.int64)
        c, k = c[pick], k[pick]
    base = P * k
    target1 = float(c.mean())

    def bisect(f, lo, hi, n=32):
        """The largest x in [lo, hi] with f(x) <= 0, f non-decreasing."""
        for _ in range(n):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) <= 0 else (lo, mid)
        return lo

    res = c - (phi + base)
    sigma = float(np.sqrt(max(res.var() - 1.0 / 12.0, (2 * JITTER_FLOOR)**2)))
    phi = phi - 0.5
    for _ in range(3):
        phi = bisect(lambda x: _ceil_moments(x + base, sigma)[0].mean() - target1, phi - 2.0, phi + 2.0)
        g = phi + base
        target2 = float(np.mean((c - g) ** 2))

        def second(s, g=g):
            m1, m2 = _ceil_moments(g, s)
            return np.mean(m2 - 2 * g * m1 + g * g) - target2

        sigma = bisect(second, JITTER_FLOOR, max(P / 4.0, 0.05))
    phi = bisect(lambda x: _ceil_moments(x + base, sigma)[0].mean() - target1, phi - 2.0, phi + 2.0)
    return float(phi), float(sigma)


def block_slopes(t: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Each plateau's slope dy/dt (N,) through its trace blocks (N, B): the straight line weighted by w (NaN-padded
    blocks have weight 0); 0 where the blocks span no time."""
    ok = w > 0
    sw = np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    t, y = np.where(ok, t, 0.0), np.where(ok, y, 0.0)
    tc = t - (w * t).sum(axis=1, keepdims=True) / sw
    yc = y - (w * y).sum(axis=1, keepdims=True) / sw
    den = (w * tc**2).sum(axis=1)
    return np.where(den > 0, (w * tc * yc).sum(axis=1) / np.where(den > 0, den, 1.0), 0.0)


def _reading_ages(trace_t, trace_T, trace_n, trace_row, file, period, phase, dt):
    """A held channel's reading ages (`_held_period`): row r holds reading k = ⌊(r − φ)/P⌋ (P the period, φ its
    file's phase), taken on the row where it first shows, ⌈φ + kP⌉ (as a fresh channel's reading is taken on its
    own row), so r − ⌈φ + kP⌉ rows old; each trace block's mean age [s] (N, B), and each plateau mean's shift to its
    samples' times [°C] (N,), through the blocks at their samples' times (`held_at_samples`). The lag filter takes
    the blocks at their readings' times (`gyroid.thermal._resonator_trace`). Left uncorrected, a 1 Hz channel
    forward-filled at 10 Hz is 0.45 s late: on a 2 °C/min ramp 0.015 °C, opposite on heating and cooling legs,
    which a 10 min thermal lag almost absorbs but not at the ramps' corners (θ_B 4σ off at 70 °C with no check
    failing, τ̂ 0.52 s short). Readings that jitter (σ > 0 in `phase`): the mean of `_jittered_ages`, the age from
    the instant each was taken."""
    w = np.nan_to_num(trace_n)
    ok = w > 0
    n = w.astype(np.int64)
    first = np.nan_to_num(trace_row).astype(np.int64)
    age = np.full(w.shape, np.nan)
    for i in range(len(w)):
        phi, sigma = phase.get(int(file[i]), (0.0, 0.0))
        for b in np.flatnonzero(ok[i]):
            r = first[i, b] + np.arange(n[i, b])
            if sigma > 0:
                age[i, b] = np.mean(_jittered_ages(r.astype(np.float64), period, phi, sigma)) * dt
            else:
                age[i, b] = np.mean(r - np.ceil(phi + np.floor((r - phi + HELD_ROW_TOL) / period) * period
                                                - HELD_ROW_TOL)) * dt
    moved = held_at_samples(trace_t, trace_T, age, file)
    shift = (w * np.nan_to_num(moved - trace_T)).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300)
    return age, shift


def held_at_samples(trace_t, trace_T, age, file) -> np.ndarray:
    """A held channel's trace blocks (N, B) [°C] at their samples' times: file by file, the blocks taken at their
    readings' times t − a (`_reading_ages`) are the knots of a piecewise-linear temperature, the input the lag
    filter assumes (`gyroid.thermal.lag_response`), read at each block's mean sample time t; past a file's last
    knot along the line through its last two distinct knots. Between readings a block's own plateau need not
    hold a second one: a sensor logged every 10 s on 10 s plateaus fills every block of a plateau with one
    reading, whose slope through its blocks is then nothing, and the next reading is in the next plateau (the
    plateau's line had left such logs 5 s stale, refused at 5–23σ). Blocks without samples stay NaN."""
    y = np.full(np.shape(trace_T), np.nan)
    a = np.nan_to_num(age)
    for f in np.unique(file):
        idx = np.flatnonzero(file == f)
        t, T = trace_t[idx].ravel(), trace_T[idx].ravel()
        ok = np.flatnonzero(np.isfinite(t) & np.isfinite(T))
        if not len(ok):
            continue
        knot = t[ok] - a[idx].ravel()[ok]
        order = np.argsort(knot, kind="stable")
        kt, kv = knot[order], T[ok][order]
        out = np.interp(t[ok], kt, kv)
        late = t[ok] > kt[-1]
        distinct = np.flatnonzero(kt < kt[-1])
        if late.any() and len(distinct):
            j = distinct[-1]
            out[late] = kv[-1] + (t[ok][late] - kt[-1]) * (kv[-1] - kv[j]) / (kt[-1] - kt[j])
        flat = np.full(t.shape, np.nan)
        flat[ok] = out
        y[idx] = flat.reshape(len(idx), -1)
    return y


def _jitter_s(phase: dict, dt: float) -> float:
    """The held readings' jitter [s] over the files (`_held_period`'s σ, median): 0 on an exact grid, NaN where the
    rows do not resolve it (`JITTER_FLOOR`)."""
    sigma = float(np.median([v[1] for v in phase.values()]))
    return math.nan if 0 < sigma < JITTER_RESOLVED else sigma * dt


def _jittered_ages(r: np.ndarray, period: float, phi: float, sigma: float) -> np.ndarray:
    """E[r − t*] [rows] for rows r of a held channel whose reading j is taken at t_j = φ + jP + ε_j, ε_j ~ N(0, σ²)
    (`_jittered_phase`), t* the latest reading at or before r: over the three nearest readings j, each the latest
    with probability Φ_j (1 − Φ_{j+1}) (Φ_j = Φ((r − φ − jP)/σ)), and then E[r − t_j | t_j ≤ r] =
    r − φ − jP + σ ϕ(a)/Φ(a), a = (r − φ − jP)/σ (a truncated normal). Here a reading's age runs from the instant
    it was taken, which the jitter makes known on average; without jitter it runs from the row where the reading
    first shows, as a fresh channel's (`_reading_ages`)."""
    from scipy.special import log_ndtr, ndtr

    j = np.floor((r - phi) / period)[:, None] + np.arange(-1, 3)[None, :]       # j0 − 1 … j0 + 2
    a = (r[:, None] - phi - j * period) / sigma
    F = ndtr(a)
    p = F[:, :3] * (1.0 - F[:, 1:])
    mills = np.exp(-0.5 * a[:, :3] ** 2 - 0.5 * np.log(2 * np.pi) - log_ndtr(a[:, :3]))
    ages = sigma * (a[:, :3] + mills)
    return (p * ages).sum(axis=1) / np.maximum(p.sum(axis=1), 1e-300)


def _held_noise_factor(trace_t, trace_n, trace_row, file, period, phase) -> np.ndarray:
    """Per plateau (N, 2): E[s²]/ν and the effective degrees of freedom of s² (Satterthwaite, (tr MG)²/tr(MG)²,
    G = D F Fᵀ D) for a held channel, s² = Σ n_b r_b²/(B − 2) the trace's noise statistic
    (`gyroid.thermal.sensor_noise_level`: block means about a weighted line in time) and ν = P ν_r the noise per
    row of the fresh channel with the same low-frequency level (ν_r the variance of one reading, P the period in
    rows): 1 for a fresh channel. A block mean of held readings is Σ_j f_bj T_j, f_bj the share of block b's
    rows that reading j fills (reading j: rows ⌈φ + jP⌉ … ⌈φ + (j + 1)P⌉ − 1), so with D = diag(√n_b) and M the
    projection off the weighted line, E[s²] = ν_r tr(M D F Fᵀ D)/(B − 2). A block of 11 rows holds one or two
    10-row readings: the statistic alone read 0.63 of ν (0.31 at 20 rows per reading), and the sensor's share of
    τ̂'s error was short with it."""
    out = np.ones((len(trace_t), 2))
    out[:, 1] = np.nan
    w = np.nan_to_num(trace_n).astype(np.int64)
    for i in range(len(trace_t)):
        ok = w[i] > 0
        B = int(ok.sum())
        if B < 3:
            continue
        phi, sigma = phase.get(int(file[i]), (0.0, 0.0))
        n, start = w[i][ok], np.nan_to_num(trace_row[i][ok]).astype(np.int64)
        j = np.arange(np.floor((start[0] - phi) / period) - 1, np.floor((start[-1] + n[-1] - phi) / period) + 3)
        end = start + n
        if sigma > 0:
            # with jitter each reading's first row e_j = ⌈t_j⌉ is random, independent across readings. Reading j
            # fills g_b(e_{j+1}) − g_b(e_j) rows of block b, g_b(x) = clip(x − start_b, 0, n_b), so E[F_j F_jᵀ] =
            # E[g g ᵀ(e_{j+1})] + E[g gᵀ(e_j)] − E g(e_{j+1}) E gᵀ(e_j) − E g(e_j) E gᵀ(e_{j+1}): each edge's own
            # moments over its values m, P(m − 1 < t_j ≤ m)
            from scipy.special import ndtr

            g = phi + j * period
            m = np.floor(g - 7.0 * sigma)[:, None] + np.arange(int(np.ceil(14.0 * sigma)) + 3)[None, :]
            pm = ndtr((m - g[:, None]) / sigma) - ndtr((m - 1.0 - g[:, None]) / sigma)       # (J + 1, S)
            G = np.clip(m[:, :, None] - start[None, None, :], 0, n[None, None, :]) / np.sqrt(n)  # (J + 1, S, B)
            mu = np.einsum("es,esb->eb", pm, G)
            MG = np.einsum("es,esb,esc->bc", pm, G, G) * 2.0 - np.einsum("es,esb,esc->bc", pm[[0, -1]], G[[0, -1]],
                                                                            G[[0, -1]])
            MG -= mu[1:].T @ mu[:-1] + mu[:-1].T @ mu[1:]
        else:
            edge = np.ceil(phi + j * period - HELD_ROW_TOL)
            lo, hi = edge[:-1], edge[1:]                  # each reading's first row, and the next one's
            over = np.clip(np.minimum(end[:, None], hi[None, :]) - np.maximum(start[:, None], lo[None, :]), 0, None)
            DF = over / np.sqrt(n)[:, None]                       # √n_b f_bj
            MG = DF @ DF.T
        t = trace_t[i][ok]
        X = np.sqrt(n)[:, None] * np.column_stack([np.ones(B), t - t.mean()])
        Q = np.linalg.qr(X)[0]
        MG -= Q @ (Q.T @ MG)
        tr = np.trace(MG)
        out[i] = tr / (B - 2) / period, tr**2 / max(np.sum(MG * MG.T), 1e-300)
    return out


@on_one_blas_thread
def plateaus(log, settle_s: float | str = "auto", min_samples: int = 2, seg: Segmentation = Segmentation()) -> Plateaus:
    """Split `log` into plateaus, drop each one's settling, and reduce to statistics.

    log : a `Log`, or a source of chunks (`gyroid.io.LogSource`), read once per pass: memory is the chunk,
        the longest plateau and O(plateaus), whatever the log's length, and the result is the same for any
        chunking (every statistic is computed from one plateau's rows, or from per-plateau summaries).
        Passes: one with ``settle_s`` given or no transient found, two with a droppable transient, three
        with a modelled one or one whose pooled profile is not a single decay (its shape is then refined from
        the samples before the drop is sized, `settling.Transient.first_order_rejected`).
    settle_s : seconds dropped at the start of every plateau, or ``"auto"``: the control-loop transient
        is measured from the log (`gyroid.settling`), just enough is dropped to leave less than 0.1/√N σ
        of it in every plateau mean (N plateaus), and the modelled rest is subtracted from the means. Either
        way the measured transient and what it leaves are recorded.
    seg : how rows group into plateaus (`Segmentation`): tolerances for a logged (measured) rate or angle.
        Where the inputs vary inside a plateau (a tolerance, or `MEASURED` columns), its rate and angle are
        the means over its kept rows, and the variances of those means (``rate_var``, ``theta_var``: sample
        variance / n) enter the fit's plateau covariance (`gyroid.drift.NoiseBasis`).
    """
    from . import settling

    auto = isinstance(settle_s, str)
    if auto and settle_s != "auto":
        raise OptionError("settle_s", f"expected seconds or 'auto', got {settle_s!r}")
    if not auto and not (settle_s >= 0 and math.isfinite(settle_s)):
        raise OptionError("settle_s", f"must be >= 0 seconds or 'auto', got {settle_s}")
    chunks = _chunks_of(log)
    files = log.files
    first = 0.0 if auto else float(settle_s)       # the drop of the first pass's statistics
    summaries, rows = [], []
    if seg.rate_tolerance_dps < 0 or seg.angle_tolerance_deg < 0 or not all(map(math.isfinite, seg)):
        raise OptionError("rate_tolerance_dps", f"tolerances must be finite and >= 0, got {tuple(seg)}")
    for r in runs(chunks(), seg):
        summaries.append(_summary(r))
        rows.append(_statistics(r, first, min_samples))
    if not summaries:
        raise InputError(files[0], None, "no data rows")
    S = summaries
    n_all = np.array([s.n for s in S])
    spacing = [s.spacing_s for s in S if s.n > 1]
    dt = float(np.median(spacing)) if spacing else 1.0
    tr, steps, sigma, profile_args = _transient(S, dt)
    K = tr.profile.shape[0] if tr is not None else 0
    chain_coef, finite = None, False
    if tr is not None and tr.detected and tr.first_order_rejected:
        # the profile is not one decay (a ringing or two-pole loop): its shape from whole plateaus, orders 1 and 2
        # (`settling.refine`), before the drop is sized. Sized by the profile's first-order fit, a 0.5 Hz ringing
        # loop (τ 1 s, taken for 0.19 s) had 3 s of 6 s plateaus dropped, 5 % of every step left in the means,
        # and the noise model took it up: errors 70x, no check failing
        profile_tr = tr
        tr, chain_coef = _refined(chunks, seg, S, n_all, tr)
    # the drop is sized for twice the estimated τ: a transient seen near the noise has τ uncertain by tens of
    # per cent, and a drop sized for an underestimate leaves a bias (measured: k·D 0.6σ off at τ = 0.2 s);
    # an oscillation by its envelope, over which the leftover falls monotonically (`Transient.envelope`); a
    # refined shape never drops less than the profile's own decay would (at 1 Hz a 0.25 s profile was refined to
    # 0.056 s, at its search's bound, and the drop of 2 s for 7 s left structure that temperature_structure saw)
    needed, env = 0, None
    for t in ((tr,) if chain_coef is None else (tr, profile_tr)) if tr is not None else ():
        e = t.envelope()
        safe = e._replace(tau_s=tuple(SETTLE_SAFETY * v for v in e.tau_s))
        needed = max(needed, settling.settle_samples(safe, steps, n_all, sigma, K))
        env = e if env is None else env
    needed_s = None if tr is not None and tr.detected and needed >= K and \
        np.max(env.leftover(steps, n_all, K, sigma)) >= settling.tolerance(len(n_all)) else needed * dt
    if needed_s is None and chain_coef is not None and \
            any(v > SHAPE_MISFIT * s**2 for v, s, t in zip(tr.shape_var, sigma, tr.tau_s) if t > 0):
        # neither one decay nor two describe it (a rate table's finite acceleration: the output ramps for a second,
        # then holds; a dead time), so no decay can say how long it lasts, and modelled by one the fit was 145σ off
        # with `settling_model` failing: dropped instead where the profile shows it over in the heads' first two
        # thirds, with a quarter more for margin (`settling.quiet_from`)
        end = settling.quiet_from(*profile_args[:5], level_samples=profile_args[5], trend=profile_args[6])
        if end is not None:
            needed, finite = min(K, int(math.ceil(1.25 * end)) + 1), True
            needed_s = needed * dt
    if auto:
        settle_s = needed * dt
    leftover, modelled = 0.0, False
    if tr is not None and tr.detected:
        user_drop = int(round(settle_s / dt))
        left = tr.leftover(steps, n_all, user_drop, sigma)
        # a shape that misfits says nothing of what is left: none past the quiet lag, what it says short of it
        leftover = 0.0 if finite and user_drop >= needed else float(left.max())
        # longer than half a plateau can clear: the fit models it over whole plateaus (shape from the samples,
        # size fitted with the products from the means and each plateau's own transient, shape uncertainty
        # propagated). A subtraction with the profile's estimate left a bias of e^{-W/τ} of itself (14σ at
        # τ = 1 s on 6 s plateaus); modelling only the undropped half cost k·D a factor 10 in precision (the
        # steps follow the table rate, so the means alone barely tell the transient's size from k·D)
        modelled = auto and needed_s is None
        if modelled:
            settle_s = 0.0
            if chain_coef is None:
                tr, chain_coef = _refined(chunks, seg, S, n_all, tr)
    if modelled:
        rows = [_statistics(r, 0.0, min_samples, tr, chain_coef[i]) for i, r in enumerate(runs(chunks(), seg))]
    elif float(settle_s) != first:
        rows = [_statistics(r, float(settle_s), min_samples) for r in runs(chunks(), seg)]
    dropped = sum(r is None for r in rows)
    rows = [r for r in rows if r is not None]
    if not rows:
        hint = ""
        if np.median(n_all) <= 2:
            hint = ("; the table rate or wave angle changes on almost every row: a measured, jittering input? Give "
                    "tolerances (rate_tolerance_dps, angle_tolerance_deg) or log the commanded values")
        raise InputError(files[0], None, f"no plateau is longer than the settling time {settle_s:g} s (settle_s) plus "
                                         f"{min_samples} samples" + hint)
    cols = list(zip(*rows))
    K = max(len(h[1]) for h in cols[11])
    shape = (7, 7) if modelled else (2,)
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
                         ("transient_obs", "transient_obs_gram", "transient_obs_grad", "transient_obs_trend",
                          "transient_window"), start=2)})
    else:
        haar_ss = haar_all
    trace = np.array(cols[13])                              # (N, 4, B): times, temperatures, sizes, first times
    trace_T, temperature_c = trace[:, 1], np.array(cols[2])
    changes, trace[:, 3], spacing = _on_rows(cols[17], trace[:, 3], np.array(cols[9]), dt)
    held, phase = _held_period(changes)
    noise_factor = age = None
    if held > 0:
        age, shift = _reading_ages(trace[:, 0], trace_T, trace[:, 2], trace[:, 3], np.array(cols[9]), held, phase, dt)
        temperature_c = temperature_c + shift
        noise_factor = _held_noise_factor(trace[:, 0], trace[:, 2], trace[:, 3], np.array(cols[9]), held, phase)
    return Plateaus(
        theta_deg=np.array(cols[0]), table_rate_dps=np.array(cols[1]), temperature_c=temperature_c,
        n=np.array(cols[3], dtype=np.int64), mean=np.array(cols[4]), scatter=np.array(cols[5]),
        t_start_s=np.array(cols[6]), t_kept_s=np.array(cols[7]), kept_s=np.array(cols[8]),
        file=np.array(cols[9]), first_line=np.array(cols[10]), n_rows=int(n_all.sum()), n_dropped_plateaus=dropped,
        settle_s=float(settle_s), sample_s=dt, transient=tr, settle_auto=auto, transient_leftover_sigma=leftover,
        transient_modelled=modelled, transient_finite=finite and auto, settle_needed_s=needed_s, haar_ss=haar_ss, haar_n=haar_n,
        haar_sum=haar_sum, trend_t2=np.array([c[0] for c in cols[15]]), trend_tz=np.array([c[1] for c in cols[15]]),
        trace_t_s=trace[:, 0], trace_temperature_c=trace_T, trace_n=np.nan_to_num(trace[:, 2]),
        temperature_held_s=held * float(np.median(list(spacing.values()))) if held > 0 else 0.0, trace_age_s=age,
        temperature_held_jitter_s=_jitter_s(phase, dt) if held > 0 else 0.0,
        trace_noise_factor=noise_factor, temperature_held_noise_c2=_reading_noise(changes, held) if held > 0 else None,
        **cross,
        **({"rate_var": np.array([c[0] for c in cols[16]]), "theta_var": np.array([c[1] for c in cols[16]])}
           if any(c != (0.0, 0.0) for c in cols[16]) else {}), segmentation=seg,
    )


def haar_statistics(z: np.ndarray, gram: bool = False, signed: bool = False, with_sums: bool = False) -> tuple:
    """Haar statistics of one plateau's samples z (n, C): for block sizes m = 2^k (k = 0, 1, …, while two
    blocks fit), the sum over disjoint pairs of adjacent blocks of the squared difference of their means,
    (K, C), and the number of pairs, (K,); `gram`: the sums of products of every pair of columns, (K, C, C);
    `signed`: the plain sums of the differences (earlier block − later), (K, C), in place of the squares;
    `with_sums`: those plain sums of the first two columns as a third item, from the same pass. The plateau's
    constant level cancels in every difference; for white noise of variance σ² each squared difference has
    mean 2σ²/m (its Allan variance at τ = mΔt is half that). O(n) work: each level averages the previous
    level's blocks in pairs."""
    level = np.asarray(z, dtype=np.float64)
    ss, cnt, sums = [], [], []
    while len(level) >= 2:
        pairs = len(level) // 2
        a, b = level[0:2 * pairs:2], level[1:2 * pairs:2]
        d = a - b
        if with_sums:
            sums.append(d[:, :2].sum(axis=0))
        ss.append(d.sum(axis=0) if signed else d.T @ d if gram else np.einsum("ij,ij->j", d, d))
        cnt.append(pairs)
        level = 0.5 * (a + b)
    C = np.shape(z)[1]
    out = (np.array(ss).reshape((len(cnt),) + ((C, C) if gram and not signed else (C,))), np.array(cnt, dtype=np.int64))
    return out + (np.array(sums).reshape(len(cnt), 2),) if with_sums else out


TRACE_BLOCKS = 8
"""Blocks per plateau in the temperature trace (`Plateaus.trace_t_s`): O(plateaus) memory, and for a thermal lag
of minutes a plateau's temperature is a straight line well inside eight blocks."""

SHAPE_MISFIT = 1.2
"""A refined transient shape leaving more than this times the white variance in the samples is no decay at all
(`plateaus` then drops it where the profile shows it over, `gyroid.settling.quiet_from`)."""
SETTLE_SAFETY = 2.0
"""`auto` drops what a transient of this many times the estimated τ would need (`plateaus`)."""

MAX_PROFILE_SAMPLES = 2_000
"""The transient profile uses at most this many leading samples per plateau (its memory is N × K × 2 floats)."""


RAMP_C = 0.05
"""A log whose temperature changes by more than this inside the median plateau [°C] is on a ramp (`_transient`)."""

CHAMBER_SPAN_C = 2.0
"""A log whose plateaus' temperatures span more than this [°C] is a chamber log (`_transient`): there the
resonator can lag the sensor, so its outputs drift inside a plateau even where the sensor holds still."""


def _ramping(S: list) -> bool:
    """Whether the outputs may follow the temperature inside the plateaus: the logged temperature changes by
    more than `RAMP_C` inside the median plateau (a ramp), or spans more than `CHAMBER_SPAN_C` over the log (a
    chamber log, soaks included: during a soak the resonator still approaches the chamber, e^{−t/τ_th}; read
    as a transient, that approach was modelled with per-plateau coefficients on a 2 700-plateau soak log,
    τ = 22 and 251 s, and the fit did not finish in 12 min)."""
    change = [abs(s.temperature1 - s.temperature0) for s in S if s.n > 1]
    if not change:
        return False
    means = [0.5 * (s.temperature0 + s.temperature1) for s in S if s.n > 1]
    return float(np.median(change)) > RAMP_C or float(np.ptp(means)) > CHAMBER_SPAN_C


def _refined(chunks, seg, S: list, n_all: np.ndarray, tr):
    """`settling.refine` of the transient `tr` over every plateau's samples (one more pass over the log): the
    refined `Transient` and each plateau's shape coefficients."""
    from . import settling

    edges = settling.refine_block_edges(n_all)
    blocks = [settling.refine_blocks(r.z, r.t, edges) if len(r.t) >= 4 else None for r in runs(chunks(), seg)]
    return settling.refine(blocks, np.array([s.t0 for s in S]), np.array([s.t1 for s in S]),
                           np.array([s.file for s in S]), tr)


def _transient(S: list, dt: float):
    """The measured transient (`gyroid.settling.estimate`), the steps Δ_i and the white σ per channel, from
    every plateau's `_Summary`, and the arguments of its first estimate, against the measured levels (for
    `gyroid.settling.quiet_from`: a transient that ends leaves the second halves alone)."""
    from . import settling

    n_all = np.array([s.n for s in S])
    half = n_all // 2
    file, t0, t1 = np.array([s.file for s in S]), np.array([s.t0 for s in S]), np.array([s.t1 for s in S])
    level = np.array([s.level for s in S])
    dev2 = np.sum([s.dev2 for s in S], axis=0)
    nd = float(np.sum(np.maximum(n_all - half - 1, 0)))
    sigma = np.sqrt(dev2 / max(nd, 1.0))
    steps = settling.steps_between(level, file, t0, t1)
    # plateaus much shorter than the typical one (a row or two while the table accelerates) stay out of the
    # profile, so that they do not cut it short
    use = np.any(steps != 0, axis=1) & (n_all >= 0.5 * np.median(n_all))
    if not use.any() or np.any(sigma <= 0):
        return None, steps, sigma, None
    K = int(min(half[use].min(), MAX_PROFILE_SAMPLES))
    if K < 3:
        return None, steps, sigma, None
    head = np.stack([S[i].head_z[:K] for i in np.flatnonzero(use)])        # (N_use, K, 2)
    trend = None
    if _ramping(S):
        # on a temperature ramp the outputs follow the temperature inside every plateau: a straight line through
        # each plateau's second half, extended back over its head, keeps that trend out of the transient. The
        # line's slope is itself estimated (variance σ²/sxx), and its error, extrapolated over the head, is
        # noise that is linear in the lag and common to the whole head: `settling.estimate` counts it
        idx = np.flatnonzero(use)
        for j, i in enumerate(idx):
            head[j] -= (S[i].head_t[:K] - S[i].t_mid)[:, None] * S[i].slope[None, :]
        lead = np.array([S[i].t_mid - S[i].head_t[0] for i in idx])          # from the head's start to t_mid
        sxx = np.array([S[i].sxx for i in idx])
        trend = (lead, np.where(sxx > 0, 1.0 / np.maximum(sxx, 1e-300), 0.0))
    measured = level
    m = int(np.median(n_all[use] - half[use]))
    tr = settling.estimate(head, level[use], steps[use], sigma, dt, level_samples=m, trend=trend)
    args = (head, level[use], steps[use], sigma, dt, m, trend)
    for _ in range(3):      # a long transient still moves the second-half levels: correct them, re-estimate
        if not tr.detected:
            break
        level = measured - tr.mean_shift(steps, n_all, half)
        steps = settling.steps_between(level, file, t0, t1)
        again = settling.estimate(head, level[use], steps[use], sigma, dt, level_samples=m, trend=trend)
        if not again.detected:    # keep the estimate that saw the transient
            break
        tr = again
    return tr, steps, sigma, args


MAGNITUDE_RTOL = 1e-3
"""Table-rate magnitudes closer than this (relative), or than twice the segmentation's rate tolerance, are one
magnitude of the plan (`rate_magnitudes`): measured rates jitter about the commanded one."""


def rate_magnitudes(pl: Plateaus) -> np.ndarray:
    """The distinct non-zero table-rate magnitudes of a plan [°/s]: sorted |rates| cut where the gap to the next
    exceeds `MAGNITUDE_RTOL` of it or twice the rate tolerance of ``pl.segmentation``, each group's mean."""
    r = np.sort(np.abs(pl.table_rate_dps[pl.table_rate_dps != 0]))
    if not len(r):
        return r
    tol = getattr(pl.segmentation, "rate_tolerance_dps", 0.0) or 0.0
    cut = np.flatnonzero(np.diff(r) > np.maximum(MAGNITUDE_RTOL * r[1:], 2 * tol)) + 1
    return np.array([g.mean() if g.max() > g.min() else g[0] for g in np.split(r, cut)])


def detrended(pl: Plateaus, slope: np.ndarray) -> Plateaus:
    """`pl` with a known linear trend inside every plateau, `slope` (N, 2) [output/s], taken out of the
    within-plateau statistics (scatter, Haar), not the means: on a ramp the outputs follow the temperature.
    With τ = t − t̄ and b the slope beyond what is already removed (``trend_removed``):
    scatter − b·Στz − Στz·b + b b Στ²; a difference of adjacent m-sample blocks has mean μ = −b m Δt, so
    Σ(d − μ)² = Σd² − 2μ Σd + n_pairs μ² (`haar_sum` holds Σd). Where a transient is modelled, its Gram matrices
    hold the time, so `haar_corrected` and `scatter_corrected` take the whole ``trend_removed`` out of z, and each
    plateau's own shape coefficients lose b times those of a unit trend (``transient_obs_trend``; the loop's own
    response to the ramp is in the fit's model, `gyroid.fitting.TransientChain`). Composes: a second call removes
    the rest."""
    import dataclasses

    prev = pl.trend_removed if pl.trend_removed is not None else np.zeros((len(pl), 2))
    b = np.asarray(slope, dtype=np.float64) - prev
    tz = pl.trend_tz
    scatter = pl.scatter - b[:, :, None] * tz[:, None, :] - tz[:, :, None] * b[:, None, :] \
        + b[:, :, None] * b[:, None, :] * pl.trend_t2[:, None, None]
    m = 2.0 ** np.arange(pl.haar_ss.shape[1])
    mu = -b[:, None, :] * (m[None, :, None] * (pl.kept_s / pl.n)[:, None, None])
    cnt = pl.haar_n[..., None]
    obs = {}
    if pl.transient_obs is not None and pl.transient_obs_trend is not None:
        obs = dict(transient_obs=pl.transient_obs - pl.transient_obs_trend * b[:, :, None])
    return dataclasses.replace(
        pl, **obs, scatter=scatter, trend_tz=tz - b * pl.trend_t2[:, None], trend_removed=prev + b,
        haar_ss=np.maximum(pl.haar_ss - 2 * mu * pl.haar_sum + cnt * mu**2, 0.0), haar_sum=pl.haar_sum - cnt * mu)


def subset(pl: Plateaus, mask: np.ndarray) -> Plateaus:
    """The plateaus selected by a boolean mask."""
    import dataclasses

    arrays = {f.name: getattr(pl, f.name)[mask] for f in dataclasses.fields(pl)
              if isinstance(getattr(pl, f.name), np.ndarray)}
    return dataclasses.replace(pl, **arrays)


def _remove(coef: np.ndarray, subtracted: np.ndarray, trend: np.ndarray | None = None) -> np.ndarray:
    """V (N, 7, 2): z_c − δ_c·u_c − b_c t as combinations of the Gram columns (z_x, z_y, u_x1, u_x2, u_y1, u_y2,
    t), δ = coef − subtracted (N, 2, 2) per channel, b = `trend` (N, 2) [output/s] (``trend_removed``; None: 0)."""
    d = np.asarray(coef) - subtracted
    V = np.zeros((len(d), 7, 2))
    V[:, 0, 0] = V[:, 1, 1] = 1.0
    V[:, 2:4, 0], V[:, 4:6, 1] = -d[:, 0], -d[:, 1]
    if trend is not None:
        V[:, 6] = -np.asarray(trend)
    return V


def scatter_corrected(pl: Plateaus, coef: np.ndarray) -> np.ndarray:
    """`Plateaus.scatter` with the fit's transient (shape coefficients `coef`, (N, 2, 2)) in place of the one
    the reduction subtracted, Vᵀ G V (`_remove`), (N, 2, 2)."""
    V = _remove(coef, pl.haar_subtracted, pl.trend_removed)
    return np.einsum("nia,nij,njb->nab", V, pl.scatter_gram, V)


def haar_corrected(pl: Plateaus, coef: np.ndarray) -> np.ndarray:
    """`Plateaus.haar_ss` with the fit's transient in place of the subtracted one (as `scatter_corrected`),
    (N, K, 2): the Haar sums of squares of z_c − δ_c·u_c from the Haar Gram matrices."""
    V = _remove(coef, pl.haar_subtracted, pl.trend_removed)
    return np.maximum(np.einsum("nia,nkij,nja->nka", V, pl.haar_gram, V), 0.0)

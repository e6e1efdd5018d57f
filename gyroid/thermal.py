"""Thermal lag: the resonator's temperature as a first-order (or two-node) lag of the logged temperature.

A chamber sensor reads the air (or the case); the resonator follows it with a time constant τ_th [s]:

    τ_th dT_r/dt = T_log(t) − T_r(t),      T_r = T_log at the first sample of every file (a soaked start).

Between samples the logged temperature is taken as a straight line, for which the lag has a closed form:
over [t_a, t_b] with slope s = (T_b − T_a)/(t_b − t_a),

    T_r(t_b) = T_b − τ_th s + (T_r(t_a) − T_a + τ_th s) e^{−(t_b − t_a)/τ_th}.

On a steady ramp of s °C/s the resonator trails the sensor by τ_th·s °C, so that heating and cooling legs
disagree by 2 τ_th s in logged temperature: the hysteresis a lag makes. τ_th = 0 is no lag.

**Two nodes.** Where the sensor reads the air and the heat reaches the resonator through a case, the
resonator is two first-order lags behind it (chamber → case, τ₁; case → resonator, τ₂):
T_r = H T_log, H(s) = 1/((1 + sτ₁)(1 + sτ₂)) = 1/(1 + sτ_th + s²qτ_th²), with

    τ_th = τ₁ + τ₂  (the ramp lag, as for one node),    q = τ₁τ₂/τ_th² ∈ [0, ¼]  (0: one node; ¼: τ₁ = τ₂),
    τ₁,₂ = τ_th (1 ± √(1 − 4q))/2  (`lag_nodes`).

A ramp cannot tell the two apart (both trail by τ_th s); the corners and soaks can: the step response of two
nodes starts flat, 1 − (τ₁e^{−t/τ₁} − τ₂e^{−t/τ₂})/(τ₁ − τ₂). The two nodes commute, and each is applied as
the one-node closed form above to the previous node's output, taken as straight between the trace's points
(their spacing, about a second, against τ₂ of minutes: errors below 1e−4 °C).

With a lag, the fitted temperature laws and the table are functions of T_r, and firmware must filter its
sensor reading the same way before the lookup (`firmware_filter`):

    y_k = mean(x_0 … x_k)  for k < N,      y_k = y_{k−1} + α (x_k − y_{k−1}),   α = 1 − e^{−Δt/τ_th},

whose lag on a steady ramp is Δt/(e^{Δt/τ_th} − 1) ≈ τ_th − Δt/2 (two nodes: the same recursion twice, α₁ and
α₂, the second on the first's output). The start (N readings, `FILTER_START_S`) assumes a soaked start,
T_r = T_log at power-on: one reading's own noise would stay in y for about τ_th. `lag_response` starts the
same way.

τ_th (and q) are estimated by profiling the fit's χ² over them (`profile_lag`, called by
`gyroid.fitting.fit`) and kept when likelihood-ratio tests ask for them; their uncertainty enters every
reported error.
"""

from __future__ import annotations

import math

import numpy as np


FILTER_START_S = 10.0
"""The lag filter's start [s]: over the readings of its first 10 s it is their running mean (a soaked start),
then the recursion. Started at one reading, that reading's noise stays in the filtered temperature for about
τ_th: 0.016 °C for 20 min on a held-out log with 0.01 °C of sensor noise, where at −40 °C θ_B' = 0.009°/°C and
the differential bias moves by 13 °/s per degree of θ: 11 noise floors of residual bias. Averaging 100
readings leaves σ/10."""


def start_readings(t_s, start_s: float = FILTER_START_S) -> int:
    """How many of the first readings (times t_s [s]) the filter's start averages: those within `start_s` of the
    first, at least one."""
    t = np.asarray(t_s, dtype=np.float64)
    return max(1, int(np.searchsorted(t, t[0] + start_s, side="left"))) if len(t) else 0


def lag_nodes(tau_s: float, q: float = 0.0) -> tuple[float, float]:
    """(τ₁, τ₂) [s], τ₁ ≥ τ₂, of the two-node lag of ramp lag τ_th = `tau_s` [s] and shape q = τ₁τ₂/τ_th² ∈ [0, ¼]
    (module docstring): τ_th (1 ± √(1 − 4q))/2; (τ_th, 0) for one node."""
    if not 0.0 <= q <= 0.25 + 1e-12:
        raise ValueError(f"the two-node shape q must lie in [0, 1/4], got {q!r}")
    r = math.sqrt(max(1.0 - 4.0 * q, 0.0))
    return 0.5 * tau_s * (1.0 + r), 0.5 * tau_s * (1.0 - r)


def lag_response(t_s, temperature_c, tau_s: float, start_s: float = FILTER_START_S, q: float = 0.0) -> np.ndarray:
    """T_r at the times t_s [s] of a logged temperature [°C] (one file, t increasing): the exact first-order
    lag of the piecewise-linear input (module docstring), from a soaked start: over the readings of the first
    `start_s` their running mean (`FILTER_START_S`). With a two-node shape `q` > 0, the second node
    (`lag_nodes`) follows the first's output the same way, from the same start."""
    t = np.asarray(t_s, dtype=np.float64)
    u = np.asarray(temperature_c, dtype=np.float64)
    if tau_s <= 0 or len(u) < 2:
        return u.copy()
    n0 = start_readings(t, start_s)
    start = np.cumsum(u[:n0]) / np.arange(1, n0 + 1)
    dt = np.diff(t)
    y = u
    for tau in lag_nodes(tau_s, q):
        if tau > 0:
            y = _first_order(dt, y, tau, start)
    return y


def _first_order(dt, u, tau: float, start) -> np.ndarray:
    """The first-order lag τ [s] of `u` (straight between its samples, spaced `dt`), held at `start` over the
    first len(start) samples."""
    slope = np.diff(u) / np.where(dt > 0, dt, 1.0)
    a = np.exp(-dt / tau)
    y = np.empty_like(u)
    n0 = len(start)
    y[:n0] = start
    c = u[1:] - tau * slope                         # y_b = c + (y_a − u_a + τ s) a
    off = -u[:-1] + tau * slope
    for k in range(n0 - 1, len(dt)):                # a first-order recursion; O(samples of the trace)
        y[k + 1] = c[k] + (y[k] + off[k]) * a[k]
    return y


def _resonator_trace(pl, tau_s: float, q: float = 0.0):
    """The trace's block temperatures (N, B) [°C] under a lag τ_th = `tau_s` [s] (two-node shape `q`) and their
    weights (N, B)."""
    y = np.array(pl.trace_temperature_c, dtype=np.float64)
    w = pl.trace_n / pl.trace_n.sum(axis=1, keepdims=True)              # block weights: their sample counts
    age = getattr(pl, "trace_age_s", None)
    if age is not None:
        # a held channel (`reduction._reading_ages`): the blocks at their readings' times are the knots of the
        # piecewise-linear input, which the filter runs through together with the same input read at the blocks'
        # samples' times (`reduction.held_at_samples`), where the output is taken
        from .reduction import held_at_samples

        at = held_at_samples(pl.trace_t_s, y, age, pl.file)
        if tau_s <= 0:
            return at, w
        for f in np.unique(pl.file):
            idx = np.flatnonzero(pl.file == f)
            t, T, u = pl.trace_t_s[idx].ravel(), y[idx].ravel(), at[idx].ravel()
            ok = np.flatnonzero(np.isfinite(t) & np.isfinite(u))
            knot = t[ok] - np.nan_to_num(age[idx].ravel()[ok])
            times, values = np.concatenate([knot, t[ok]]), np.concatenate([T[ok], u[ok]])
            order = np.argsort(times, kind="stable")
            out = np.empty(len(times))
            out[order] = lag_response(times[order], values[order], tau_s, q=q)
            flat = np.full(t.shape, np.nan)
            flat[ok] = out[len(ok):]
            y[idx] = flat.reshape(len(idx), -1)
        return y, w
    if tau_s > 0:
        for f in np.unique(pl.file):
            idx = np.flatnonzero(pl.file == f)
            t, T = pl.trace_t_s[idx].ravel(), pl.trace_temperature_c[idx].ravel()
            ok = np.flatnonzero(np.isfinite(t))
            order = ok[np.argsort(t[ok], kind="stable")]
            flat = np.full(t.shape, np.nan)
            flat[order] = lag_response(t[order], T[order], tau_s, q=q)
            y[idx] = flat.reshape(len(idx), -1)
    return y, w


def plateau_temperatures(pl, tau_s: float, slopes: bool = False, q: float = 0.0):
    """Each plateau's mean resonator temperature [°C] under a lag τ_th = `tau_s` [s], from the reduction's
    temperature trace (`Plateaus.trace_t_s`), file by file in time order (at τ_th = 0 the logged means, whatever
    `pl.temperature_c` holds); `pl.temperature_c` without a trace. `q`: the lag's two-node shape (`lag_nodes`). `slopes`: also its rate of change inside each plateau [°C/s] and that rate's standard error [°C/s] under
    the sensor's noise (`_smoothed_slopes`; zero without a trace or for a noise-free one)."""
    if pl.trace_t_s is None:
        T = np.asarray(pl.temperature_c, dtype=np.float64).copy()
        return (T, np.zeros(len(pl)), np.zeros(len(pl))) if slopes else T
    y, w = _resonator_trace(pl, tau_s, q)
    mean = np.nansum(w * y, axis=1)
    if not slopes:
        return mean
    t = pl.trace_t_s
    dt = t - np.nansum(w * t, axis=1, keepdims=True)
    den = np.nansum(w * dt**2, axis=1)
    num = np.nansum(w * dt * (y - mean[:, None]), axis=1)
    own = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return (mean, *_smoothed_slopes(pl, mean, own, y, w))


SLOPE_WINDOWS = ((-6, 6), (-3, 3), ((-6, 0), (0, 6)), ((-3, 0), (0, 3)))
"""Neighbouring plateaus (first, last, relative to the plateau) of the local quadratics in time that give a
plateau's temperature rate (`_smoothed_slopes`), in the order tried; a pair is two one-sided windows (straight
lines), of which the better fitting is taken."""


def _smoothed_slopes(pl, mean, own, y, w) -> tuple[np.ndarray, np.ndarray]:
    """dT/dt [°C/s] inside each plateau from a quadratic in time through the mean temperatures of it and its
    neighbours in the same file (`SLOPE_WINDOWS`; ±6 plateaus: 2 min on 10 s plateaus; a quadratic's slope at
    the centre is as precise as a line's and follows a lag's curve). One plateau's own trace
    gives its rate to ±σ_T √12 /(√f_s L^{3/2}) (3.6e-4 °C/s for a 0.01 °C sensor at 10 Hz on 10 s), and the
    outputs' trend inside it, ∂m/∂T · dT/dt, is taken out of the within-plateau noise statistics
    (`gyroid.fitting._detrend`): where ∂m/∂T is 0.2 °/s per °C (an Arrhenius cold end) that error reads as flicker
    or a random walk. The temperature is smooth over minutes except at a programme's corners (a ramp meeting a
    soak): a window whose quadratic misses its means (χ² beyond the 0.1 % point under the sensor noise,
    `temperature_noise_variance`) is narrowed, then made one-sided (the corner outside it), and only the plateau
    that holds the corner keeps its own slope.

    Also each slope's standard error under the sensor noise: √(A⁻¹)₁₁ of the window's weighted least squares
    (weights 1/Var T̄, `temperature_noise_variance`), and for a plateau's own slope √(12 ν/(n L²)), ν the noise
    level per sample, n the samples, L the kept seconds (a line through white noise; the lag's smoothing only
    lowers it). Zeros for a noise-free trace."""
    var = temperature_noise_variance(pl)
    if var is None:
        return own, np.zeros(len(own))
    from scipy.special import chdtri      # scipy.stats: 0.24 s of imports in a fresh process

    tc = np.nansum(w * pl.trace_t_s, axis=1)
    out = own.copy()
    se = np.sqrt(12.0 * sensor_noise_level(pl) / (pl.n * np.maximum(pl.kept_s, 1e-9) ** 2))
    for f in np.unique(pl.file):
        idx = np.flatnonzero(pl.file == f)
        idx = idx[np.argsort(tc[idx], kind="stable")]
        n = len(idx)
        done = np.zeros(n, bool)

        def fit(lo, hi):
            """(slope, χ²/dof, good, its standard error) of the quadratic (a straight line when one-sided: its
            end slope is four times noisier) over plateaus pos+lo … pos+hi."""
            off = np.arange(lo, hi + 1)
            pos = np.arange(n)[:, None] + off[None, :]
            valid = (pos >= 0) & (pos < n)
            j = idx[np.clip(pos, 0, n - 1)]
            x = np.where(valid, tc[j] - tc[idx][:, None], 0.0)
            v = np.where(valid, mean[j] - mean[idx][:, None], 0.0)
            wt = np.where(valid, 1.0 / var[j], 0.0)
            X = np.stack([np.ones_like(x), x, x * x][: 3 if lo < 0 < hi else 2], axis=-1)
            A = np.einsum("nm,nmi,nmj->nij", wt, X, X)
            b = np.einsum("nm,nmi,nm->ni", wt, X, v)
            dof = valid.sum(axis=1) - X.shape[-1]
            ok = (dof > 0) & (np.abs(np.linalg.det(A)) > 0)
            coef = np.zeros((n, X.shape[-1]))
            coef[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
            sd = np.full(n, np.inf)
            sd[ok] = np.sqrt(np.linalg.inv(A[ok])[:, 1, 1])
            q = np.sum(wt * (v - np.einsum("nmi,ni->nm", X, coef)) ** 2, axis=1)
            return coef[:, 1], q / np.maximum(dof, 1), ok & (q < chdtri(np.maximum(dof, 1), 1e-3)), sd

        for win in SLOPE_WINDOWS:
            if isinstance(win[0], int):
                slope, _, good, sd = fit(*win)
            else:
                (s1, q1, g1, d1), (s2, q2, g2, d2) = fit(*win[0]), fit(*win[1])
                first = g1 & (~g2 | (q1 <= q2))
                slope, good, sd = np.where(first, s1, s2), g1 | g2, np.where(first, d1, d2)
            take = good & ~done
            out[idx[take]] = slope[take]
            se[idx[take]] = sd[take]
            done |= take
    return out, se


def plateau_temperature_variance(pl) -> np.ndarray:
    """The variance [°C²] of the resonator temperature inside each plateau (under the plateaus' own lag
    `pl.lag_s`), over the trace's blocks: (dT/dt · L)²/12 on a ramp of a plateau L long. Zeros without a trace.
    A law that curves inside a plateau moves its mean by ½ p''(T) Var T (`TemperatureModel.averaged_basis`)."""
    if pl.trace_t_s is None:
        return np.zeros(len(pl))
    y, w = _resonator_trace(pl, pl.lag_s, pl.lag_q)
    mean = np.nansum(w * y, axis=1, keepdims=True)
    return np.nansum(w * (y - mean) ** 2, axis=1)


def temperature_noise_variance(pl) -> np.ndarray | None:
    """The variance [°C²] of each plateau's mean (resonator) temperature that the sensor's noise brings, or None
    without a temperature trace or noise in it. The noise level ν = n_b Var(block mean) is pooled over the
    plateaus from the trace's block means about a straight line in time per plateau (median of Σ n_b r_b²/(B − 2),
    over the median of χ²_k/k, k = B − 2: robust to the plateaus where the temperature bends, a ramp's corner); a
    plateau of n samples then has Var T̄ = ν/n, and under a lag τ_th the resonator averages the sensor over about
    2τ_th: Var = ν/n · min(1, L/(2τ_th)), L the plateau's kept seconds (the filtered error is then correlated
    across plateaus over τ_th: `temperature_error_cross_times`; its variance is ν Δt/(2τ_th), 10⁻⁸ °C² for a
    0.01 °C sensor at 10 Hz and τ_th = 10 min). The model at T̄ is then off by (∂m/∂T) δT̄
    (`gyroid.fitting.temperature_input_covariance`): errors in the variable T.

    Under a lag the filter's start adds its own error (`lag_response`: the mean of the n₀ readings of the first
    `FILTER_START_S`, variance ν/n₀), which decays as e^{−t/τ_th} while the steady part builds up as
    1 − e^{−2t/τ_th}, t from the file's first reading: Var = ν/n · min(1, L/(2τ_th)) (1 − e^{−2t_c/τ_th}) +
    ν/n₀ · ē², ē = τ_th/L (e^{−t_a/τ_th} − e^{−t_b/τ_th}) the decay's mean over the plateau [t_a, t_b], t_c its
    centre. At the start the error is 2τ_th/10 s times the steady one (60× for τ_th = 5 min): left out, the
    first plateaus of a log starting at −40 °C, where ∂m/∂T is 0.2 °/s per °C (an Arrhenius law), scattered 6.7×
    their variance, and ``within_plateau_chi2`` failed."""
    nu = sensor_noise_level(pl)
    if nu is None:
        return None
    if pl.lag_s <= 0:
        return nu / pl.n
    tau = float(pl.lag_s)
    var = nu / pl.n * np.minimum(1.0, pl.kept_s / (2.0 * tau))
    for sel, a_, L, n0, mean_decay in _filter_start(pl, tau):
        var[sel] = var[sel] * -np.expm1(-2.0 * np.maximum(a_ + 0.5 * L, 0.0) / tau) + nu / max(n0, 1.0) * mean_decay**2
    return var


def sensor_noise_level(pl) -> float | None:
    """ν [°C²]: the temperature sensor's noise variance per sample, pooled over the plateaus
    (`temperature_noise_variance`); None without a trace, or for a noise-free one."""
    if pl.trace_t_s is None or len(pl) < 3:
        return None
    t, y, nb = pl.trace_t_s, pl.trace_temperature_c, pl.trace_n
    age = getattr(pl, "trace_age_s", None)
    if age is not None:     # a held channel's blocks at their samples' times: its staircase is no noise on a ramp
        from .reduction import block_slopes

        y = y + np.nan_to_num(age) * block_slopes(t - np.nan_to_num(age), y, np.nan_to_num(nb))[:, None]
    ok = (nb > 0) & np.isfinite(t) & np.isfinite(y)
    w = np.where(ok, nb, 0.0)
    B = ok.sum(axis=1)
    use = B >= 4
    from_readings = getattr(pl, "temperature_held_noise_c2", None)   # a held channel's, from its readings
    if from_readings is not None and not from_readings > 1e-18:        # round-off of a noise-free one
        from_readings = None
    if not use.any():
        return from_readings
    sw = w.sum(axis=1, keepdims=True)
    t0 = np.where(ok, t, 0.0) - (w * np.where(ok, t, 0.0)).sum(axis=1, keepdims=True) / sw
    y0 = np.where(ok, y, 0.0) - (w * np.where(ok, y, 0.0)).sum(axis=1, keepdims=True) / sw
    den = (w * t0**2).sum(axis=1, keepdims=True)
    slope = np.where(den > 0, (w * t0 * y0).sum(axis=1, keepdims=True) / np.where(den > 0, den, 1.0), 0.0)
    s2 = (w * (y0 - slope * t0) ** 2).sum(axis=1)[use] / (B[use] - 2)
    k = float(np.median(B[use] - 2))
    held = getattr(pl, "trace_noise_factor", None)
    if held is not None:            # a held channel: what the statistic expects of its readings (`reduction`)
        # a plateau of under three reading periods says nothing of its noise about their line (two re-timed
        # readings lie on it): the readings' own level then (`reduction._reading_noise`)
        inform = (held[use, 0] > 1e-9) & (pl.kept_s[use] >= 3.0 * pl.temperature_held_s)
        if inform.sum() < 3:
            return from_readings
        s2, k = s2[inform] / held[use, 0][inform], float(np.nanmedian(held[use, 1][inform]))
    nu = float(np.median(s2)) / (1.0 - 2.0 / (9.0 * k)) ** 3
    return nu if nu > 1e-18 else from_readings if held is not None else None   # below 1e-9 °C: round-off


def _filter_start(pl, tau: float):
    """Per file: (its plateaus' mask, their kept start from the file's first reading [s], kept lengths [s], n₀
    the readings the filter's start averages, ē the mean of e^{−t/τ_th} over each plateau)."""
    t, nb = pl.trace_t_s, pl.trace_n
    ok = (nb > 0) & np.isfinite(t)
    for f in np.unique(pl.file):
        sel = pl.file == f
        tf, nf = t[sel][ok[sel]], nb[sel][ok[sel]]
        if not len(tf):
            continue
        t0 = float(tf.min())
        first = tf < t0 + FILTER_START_S
        n0 = float(nf[first].sum()) if first.any() else float(nf[np.argmin(tf)])
        a_, L = pl.t_kept_s[sel] - t0, pl.kept_s[sel]
        mean_decay = np.where(L > 0, tau / np.maximum(L, 1e-300) * (np.exp(-np.maximum(a_, 0.0) / tau)
                                                                  - np.exp(-np.maximum(a_ + L, 0.0) / tau)),
                              np.exp(-np.maximum(a_, 0.0) / tau))
        yield sel, a_, L, n0, mean_decay


def temperature_error_cross_times(pl, u: np.ndarray) -> np.ndarray | None:
    """K u for u (N,) or (N, k), K the covariance [°C²] between *different* plateaus' mean resonator temperature
    errors that the sensor's noise brings through the lag filter (zero diagonal; None without a lag, a trace or
    noise in it). The filter's error is an Ornstein–Uhlenbeck process of variance V = ν Δt/(2τ_th) (ν and Δt the
    sensor's noise variance and sample spacing) and correlation e^{−|s|/τ_th}, started with the start's error of
    variance V₀ = ν/n₀ (`temperature_noise_variance`). For plateaus i before j in one file, kept over
    [a, a + L]:

        K_ij = V c_i c_j e^{−(a_j − a_i − L_i)/τ_th} + (V₀ − V) ē_i ē_j,     c = τ_th (1 − e^{−L/τ_th}) / L,

    ē the mean of e^{−t/τ_th} over the plateau. Over τ_th the error is common to every plateau: its share of
    τ_th's error and of the table's is what it brings to many plateaus at once, which a per-plateau variance
    misses (a 5 min lag's τ̂ on Arrhenius logs: errors 3–5× the stated σ, none without sensor noise). Semi-
    separable: two recursions, O(N k).

    Under a two-node lag (q > 0) this is the kernel of one node of τ_th = τ₁ + τ₂: the two-node error has the same
    variance (∫h² = 1/(2(τ₁ + τ₂))) and the same correlation time (∫ρ = τ₁ + τ₂), so sums over plateaus spread over
    more than τ_th are as exact; its correlation is flatter at lags below τ₂, which it does not follow."""
    nu = sensor_noise_level(pl)
    if nu is None or pl.lag_s <= 0:
        return None
    tau = float(pl.lag_s)
    u = np.asarray(u, dtype=np.float64)
    out = np.zeros_like(u)
    for sel, a_, L, n0, ebar in _filter_start(pl, tau):
        idx = np.flatnonzero(sel)
        order = np.argsort(a_, kind="stable")
        idx, a, L, ebar = idx[order], a_[order], L[order], ebar[order]
        if len(idx) < 2:
            continue
        dt = float(np.median(L / np.maximum(pl.n[idx], 1)))
        V, V0 = nu * dt / (2.0 * tau), nu / max(n0, 1.0)
        c = np.where(L > 0, -np.expm1(-L / tau) * tau / np.maximum(L, 1e-300), 1.0)
        b = a + L
        uu = u[idx]
        res = np.zeros_like(uu)
        acc = np.zeros_like(uu[0])
        for j in range(1, len(idx)):                # Σ_{i<j} c_i e^{−(a_j − b_i)/τ} u_i
            acc = acc * math.exp(-(a[j] - a[j - 1]) / tau) + c[j - 1] * math.exp(-(a[j] - b[j - 1]) / tau) * uu[j - 1]
            res[j] += acc
        acc = np.zeros_like(uu[0])
        for j in range(len(idx) - 2, -1, -1):       # Σ_{i>j} c_i e^{−(a_i − b_j)/τ} u_i
            acc = acc * math.exp(-(b[j + 1] - b[j]) / tau) + c[j + 1] * math.exp(-(a[j + 1] - b[j]) / tau) * uu[j + 1]
            res[j] += acc
        eb = ebar.reshape((-1,) + (1,) * (uu.ndim - 1))
        res = V * c.reshape(eb.shape) * res + (V0 - V) * eb * (np.sum(eb * uu, axis=0) - eb * uu)
        out[idx] = res
    return out


def has_time_span(pl) -> bool:
    """Whether the log's temperature trace can show a lag: it exists and the temperature changes in time."""
    return pl.trace_t_s is not None and len(pl) > 2 and float(np.ptp(pl.temperature_c)) > 1.0


def firmware_filter(tau_s: float, sample_rate_hz: float, q: float = 0.0) -> dict:
    """The discrete filter firmware applies to its sensor reading before the table lookup (module docstring); with
    a two-node shape `q` > 0, two recursions (``alpha``, then ``alpha2`` on the first's output)."""
    dt = 1.0 / sample_rate_hz
    tau1, tau2 = lag_nodes(tau_s, q) if tau_s > 0 else (0.0, 0.0)
    alpha, alpha2 = (-math.expm1(-dt / tau) if tau > 0 else 1.0 for tau in (tau1, tau2))
    n0 = max(1, int(math.ceil(FILTER_START_S * sample_rate_hz - 1e-9)))
    ramp = sum(dt / math.expm1(dt / tau) for tau in (tau1, tau2) if tau > 0)
    out = {"form": "y[k] = mean(x[0..k]) for k < start_readings, then y[k] = y[k-1] + alpha * (x[k] - y[k-1])",
           "tau_s": float(tau_s), "sample_rate_hz": float(sample_rate_hz), "alpha": float(alpha),
           "start_readings": n0, "ramp_lag_s": float(ramp)}
    if tau2 > 0:
        out.update(form="two nodes: u[k] = y[k] = mean(x[0..k]) for k < start_readings, then "
                        "u[k] = u[k-1] + alpha * (x[k] - u[k-1]) and y[k] = y[k-1] + alpha2 * (u[k] - y[k-1])",
                   q=float(q), tau1_s=float(tau1), tau2_s=float(tau2), alpha2=float(alpha2))
    return out


LAG_TEST_P = 1e-3
"""Significance of the likelihood-ratio test that keeps a thermal lag (Δχ² against no lag, one parameter)."""

LAG_GRID_S = (0.0,) + tuple(float(v) for v in np.geomspace(1.0, 7200.0, 18))
"""The τ_th [s] grid over which the χ² is profiled before a bounded refinement (none, then 1 s … 2 h)."""


def profile_lag(chi2_at, grid=LAG_GRID_S, screen: float | None = None) -> dict:
    """The τ_th [s] that minimises ``chi2_at(τ)``: the grid, then a bounded refinement in log τ between the
    grid neighbours of the best point. Returns {"tau_s", "chi2", "grid": {τ: χ²}, "edge", "screened"}; a best
    point on the grid's edge is reported as ``edge``. With `screen`, a grid whose best χ² is less than `screen`
    below χ²(0) ends there with τ = 0 (``screened``): no lag worth refining."""
    from .brent import minimize_bounded

    scores = {float(tau): float(chi2_at(tau)) for tau in grid}
    taus = np.array(list(scores))
    best = int(np.argmin(list(scores.values())))
    edge = best == len(taus) - 1
    screened = screen is not None and 0.0 in scores and scores[0.0] - scores[taus[best]] < screen
    if taus[best] == 0 or screened:
        return {"tau_s": 0.0, "chi2": scores[0.0], "grid": scores, "edge": False, "screened": bool(screened)}
    lo = np.log(taus[best - 1]) if taus[best - 1] > 0 else np.log(taus[best]) - 1.0
    hi = np.log(taus[min(best + 1, len(taus) - 1)])
    r = minimize_bounded(lambda x: chi2_at(math.exp(x)), lo, hi, xatol=1e-7, maxiter=40)
    tau, chi2 = (math.exp(r.x), float(r.fun)) if r.fun <= scores[taus[best]] else (taus[best], scores[taus[best]])
    return {"tau_s": float(tau), "chi2": chi2, "grid": scores, "edge": bool(edge), "screened": False}

"""Noise of the four channels of the differential mode: X, Y, Y − X and X + Y, in rate units.

Channels (rate units, °/s; MK_x, MK_y the scale factors at the record's θ, seed eq. 13):

    X = z_x / MK_x            reads −Ω + V_x  (the X channel measures the rate with a minus sign)
    Y = z_y / MK_y            reads +Ω + V_y
    Y − X = (z_y − z_x) / (MK_x + MK_y)      the differential channel, MK_{y−x} = MK_x + MK_y
    X + Y = (z_x + z_y) / (MK_x + MK_y)      the sum channel, rate-free at θ_MK (seed eq. 16)

At θ_MK (MK_x = MK_y) Y − X = ½(Y − X) sample by sample, so its σ is seed eq. (17):
σ_{y−x} = ½ √(σ_x² + σ_y² − 2ρσ_xσ_y), ρ = corrcoef(X, Y) = corrcoef(z_x, z_y).

Allan deviation: overlapping ADEV (allantools ``oadev`` with ``data_type="freq"``: rate samples are
frequency-type data) at octave-spaced τ. Confidence intervals: χ² with Greenhall's equivalent
degrees of freedom (allantools ``edf_greenhall``); the power-law noise type α at each τ is read off the
local log-log slope μ of the ADEV curve, α = −2μ − 1 rounded to an integer in [−2, 1]
(μ = −½ white rate noise, 0 flicker, +½ rate random walk).

Coefficients by the IEEE Std 952-1997 (Annex C) conventions, σ²(τ) = N²/τ + (2 ln 2/π) B² + K²τ/3:
- angle random walk N [°/√s, reported also in °/√h = 60 °/√s]: the −½-slope line read at τ = 1 s,
  fitted to the τ whose local slope is within ±0.15 of −½;
- bias instability B [°/s, °/h]: the minimum of the ADEV curve divided by √(2 ln 2/π) = 0.664,
  flagged as a bound when the minimum lies at the last τ (the flat region was not reached);
- rate random walk K [°/s/√s, °/h/√h]: the +½-slope line read at τ = 3 s (τ of 8 samples or more).
Each line is a weighted fit of log σ (weights: the EDF) over the τ with that slope; a coefficient
whose slope region is absent is reported as null with the reason. Beside these readings,
`power_law_fit` fits σ²(τ) = N²/τ + (2 ln 2/π) B² + K²τ/3 to the whole curve by non-negative weighted
least squares (weights EDF/(2σ⁴), the variance of an AVAR estimate); it needs no clean slope region,
so short records still give a K (the filter tuning of `gyroid kalman` falls back on it).
PSD: one-sided Welch estimate in (°/s)²/Hz (scipy.signal.welch, Hann windows); for white noise its
level is 2N².
"""

from __future__ import annotations

import math

import numpy as np

from .model import sigma_differential

CHANNELS = ("X", "Y", "Y-X", "X+Y")
MIN_M = 8   # the RRW line uses τ ≥ 8 samples: at shorter τ the sampled RRW deviates (σ² ∝ 1 + 1/(2m²))
BI_FACTOR = math.sqrt(2 * math.log(2) / math.pi)   # 0.6643: σ_min = BI_FACTOR · B (IEEE 952 flicker floor)


def rate_channels(z_x, z_y, mk_x, mk_y) -> dict[str, np.ndarray]:
    """The four channels in °/s from outputs and scale factors [output/(°/s)] (module docstring)."""
    z_x, z_y = np.asarray(z_x, np.float64), np.asarray(z_y, np.float64)
    s = mk_x + mk_y
    return {"X": z_x / mk_x, "Y": z_y / mk_y, "Y-X": (z_y - z_x) / s, "X+Y": (z_x + z_y) / s}


def statistics(ch: dict[str, np.ndarray]) -> dict:
    """σ of each channel, ρ = corrcoef(X, Y), eq. (17) and the reduction min(σ_x, σ_y)/σ_{y−x}."""
    sig = {c: float(np.std(v, ddof=1)) for c, v in ch.items()}
    rho = float(np.corrcoef(ch["X"], ch["Y"])[0, 1])
    pred = float(np.real(sigma_differential(sig["X"], sig["Y"], rho)))
    return {"sigma_dps": sig, "rho": rho, "sigma_y_minus_x_eq17_dps": pred,
            "eq17_relative_error": sig["Y-X"] / pred - 1.0 if pred > 0 else math.nan,
            "reduction": min(sig["X"], sig["Y"]) / sig["Y-X"] if sig["Y-X"] > 0 else math.inf}


def allan(y: np.ndarray, fs: float, ci: float = 0.6826894921370859, taus="octave") -> dict:
    """Overlapping Allan deviation of rate samples `y` [°/s] at `fs` [Hz] with χ² intervals.

    `taus`: "octave" (τ = 2^j/fs) or an array of τ [s]; `ci`: the interval's probability (default 1σ).
    """
    import allantools as at

    y = np.asarray(y, np.float64)
    taus, dev, _, ns = at.oadev(y, rate=fs, data_type="freq", taus=taus)
    keep = (ns > 0) & (dev > 0)
    taus, dev = taus[keep], dev[keep]
    m = np.rint(taus * fs).astype(int)
    slope = _local_slope(taus, dev)
    alpha = np.clip(np.rint(-2 * slope - 1), -2, 1).astype(int)
    edf = np.array([_edf(at, int(a), int(mi), len(y)) for a, mi in zip(alpha, m)])
    lo, hi = np.array([at.confidence_interval(d, e, ci) for d, e in zip(dev, edf)]).T
    return {"tau_s": taus, "fs_hz": fs, "adev_dps": dev, "lo_dps": lo, "hi_dps": hi, "edf": edf, "alpha": alpha,
            "slope": slope, "ci": ci}


def _edf(at, alpha: int, m: int, n: int) -> float:
    try:
        return float(at.edf_greenhall(alpha, 2, m, n, overlapping=True))
    except NotImplementedError:     # Greenhall's tables miss a few (α, m, N) corners: Howe's simple EDF there
        return float(at.edf_simple(n, m, alpha))


def _local_slope(taus, dev):
    lt, ld = np.log(taus), np.log(dev)
    if len(taus) < 2:
        return np.full(len(taus), -0.5)
    return np.gradient(ld, lt)


def _line(ad: dict, slope: float, tau_read: float, tol: float = 0.15):
    """Coefficient c of σ = c·(τ/τ_read)^slope fitted where the local slope is within `tol` of `slope`."""
    sel = np.abs(ad["slope"] - slope) <= tol
    if slope > 0:
        sel &= ad["tau_s"] * ad["fs_hz"] >= MIN_M
    if not sel.any():
        return None, f"no part of the ADEV curve has slope {slope:+.1f} (±{tol})"
    t, d, w = ad["tau_s"][sel], ad["adev_dps"][sel], ad["edf"][sel]
    logc = np.sum(w * (np.log(d) - slope * np.log(t / tau_read))) / np.sum(w)
    return float(np.exp(logc)), f"fitted on {int(sel.sum())} tau from {t.min():.3g} to {t.max():.3g} s"


def ieee952(ad: dict) -> dict:
    """ARW, bias instability and RRW from an `allan` result (module docstring), in both unit sets."""
    n, n_note = _line(ad, -0.5, 1.0)
    k3, k_note = _line(ad, +0.5, 3.0)
    k = k3                                                       # σ(3 s) = K √(3/3) = K
    i = int(np.argmin(ad["adev_dps"]))
    b = float(ad["adev_dps"][i] / BI_FACTOR)
    at_end = i == len(ad["adev_dps"]) - 1
    return {
        "arw_dps_per_sqrt_hz": n, "arw_deg_per_sqrt_h": None if n is None else 60.0 * n, "arw_note": n_note,
        "bias_instability_dps": b, "bias_instability_dph": 3600.0 * b, "bias_instability_tau_s": float(ad["tau_s"][i]),
        "bias_instability_note": ("upper bound: the ADEV still falls at the longest tau; record longer to reach the floor"
                                  if at_end else "minimum of the ADEV / 0.664"),
        "rrw_dps_per_sqrt_s": k, "rrw_deg_per_h_per_sqrt_h": None if k is None else k * 3600.0 * 60.0,
        "rrw_note": k_note,
        "power_law_fit": power_law_fit(ad),
    }


def power_law_fit(ad: dict) -> dict:
    """N, B, K of σ²(τ) = N²/τ + (2 ln 2/π)B² + K²τ/3 over all τ by weighted NNLS (module docstring)."""
    from scipy.optimize import nnls

    tau, var = ad["tau_s"], ad["adev_dps"] ** 2
    w = np.sqrt(ad["edf"] / 2.0) / var
    A = np.stack([1.0 / tau, np.full_like(tau, BI_FACTOR**2), tau / 3.0], axis=1) * w[:, None]
    coef, _ = nnls(A, var * w)
    n, b, k = np.sqrt(coef)
    return {"arw_dps_per_sqrt_hz": float(n), "bias_instability_dps": float(b), "rrw_dps_per_sqrt_s": float(k)}


def psd(y: np.ndarray, fs: float, nperseg: int = 16384) -> dict:
    """One-sided Welch PSD [(°/s)²/Hz] and the ARW its white level implies, √(median S / 2)."""
    from scipy.signal import welch

    y = np.asarray(y, np.float64)
    f, s = welch(y - y.mean(), fs=fs, nperseg=min(nperseg, len(y)), detrend="constant")
    upper = s[len(s) // 4:]
    return {"f_hz": f[1:], "psd": s[1:], "arw_from_psd_dps_per_sqrt_hz": float(np.sqrt(np.median(upper) / 2))}


def analyse(ch: dict[str, np.ndarray], fs: float) -> dict:
    """Statistics, ADEV, IEEE 952 coefficients and PSD of every channel."""
    out = {"statistics": statistics(ch), "channels": {}}
    for c in CHANNELS:
        ad = allan(ch[c], fs)
        out["channels"][c] = {"allan": ad, "coefficients": ieee952(ad), "psd": psd(ch[c], fs)}
    return out


def vibration_table(ch: dict[str, np.ndarray], g: np.ndarray, hz: np.ndarray) -> list[dict]:
    """Per vibration condition (g, Hz): σ of each channel, ρ, eq. (17) and the reduction factor."""
    rows = []
    for gi, fi in sorted(set(zip(np.round(g, 6).tolist(), np.round(hz, 6).tolist()))):
        sel = (np.round(g, 6) == gi) & (np.round(hz, 6) == fi)
        st = statistics({c: v[sel] for c, v in ch.items()})
        rows.append({"vibration_g": gi, "vibration_hz": fi, "n": int(sel.sum()), **st})
    return rows


def check_static(log) -> float:
    """Check that a `gyroid.log.Log` is one static record with uniform sampling; its sampling rate [Hz]."""
    from .errors import InputError

    for col, what in (("theta_deg", "wave angle"), ("table_rate_dps", "table rate")):
        v = log[col]
        bad = np.flatnonzero(np.abs(v - v[0]) > 1e-9)
        if bad.size:
            raise InputError(*log.where(bad[0]),
                             f"the {what} changes ({v[bad[0]]:g} after {v[0]:g}): noise analysis needs a static record")
    if len(log) < 64:
        raise InputError(log.files[0], None, f"only {len(log)} samples: noise analysis needs at least 64")
    for c in ("z_x", "z_y"):
        if np.ptp(log[c]) == 0:
            raise InputError(log.files[0], None, f"column {c!r} is constant: a live gyro output always has noise")
    t = log["time_s"]
    dt = np.diff(t)
    med = float((t[-1] - t[0]) / (len(t) - 1))
    bad = np.flatnonzero(np.abs(dt - med) > 0.01 * med)
    if bad.size:
        i = bad[0] + 1
        raise InputError(*log.where(i),
                         f"sampling is not uniform (step {dt[i - 1]:g} s, median {med:g} s): Allan deviation needs it")
    return 1.0 / med


def analyse_record(log, model=None, scale_factors=None) -> dict:
    """The noise analysis of a static record: ``gyroid.analyse_noise(log, model=gyroid.read_fit("fit/"))``.

    The scale factors MK_x, MK_y [output/(°/s)] come from a fitted `model` (a `gyroid.fitted.FittedDevice`,
    at the record's θ and mean temperature) or are given as `scale_factors` = (MK_x, MK_y). With
    vibration columns, the statistics per vibration condition are added and the Allan analysis uses
    the quiet part (0 g) when it has 64 samples or more.
    """
    from .errors import InputError, OptionError
    from .model import scale_factors as model_scale_factors

    from .fitted import as_device

    fs = check_static(log)
    if model is not None:
        model = as_device(model)
    theta, temp = float(log["theta_deg"][0]), float(np.mean(log["temperature_c"]))
    if model is not None:
        mk_x, mk_y = (float(v) for v in model_scale_factors(model.products(temp), theta))
        sf_source = f"{model.source} at theta {theta:g} deg, {temp:.2f} degC"
    else:
        if scale_factors is None or len(scale_factors) != 2 or not all(math.isfinite(v) for v in scale_factors):
            raise OptionError("scale_factors", "give two finite values, MK_x,MK_y [output/(deg/s)], or a fitted model")
        mk_x, mk_y = (float(v) for v in scale_factors)
        sf_source = "given scale factors"
    if min(mk_x, mk_y) <= 1e-12 * max(abs(mk_x), abs(mk_y), 1e-300):
        raise InputError(log.files[0], None, f"at theta = {theta:g} deg the scale factors are MK_x = {mk_x:.3g}, "
                         f"MK_y = {mk_y:.3g}: a channel without positive rate sensitivity has no rate-unit noise "
                         "(keep theta between the electrodes, 0 < theta < 45 deg)")
    ch = rate_channels(log["z_x"], log["z_y"], mk_x, mk_y)
    vib = "vibration_g" in log.columns and "vibration_hz" in log.columns
    rows = vibration_table(ch, log["vibration_g"], log["vibration_hz"]) if vib else []
    sel = np.ones(len(log), bool)
    if vib and (log["vibration_g"] == 0).sum() >= 64:
        sel = log["vibration_g"] == 0
    res = analyse({c: v[sel] for c, v in ch.items()}, fs)
    res["record"] = {"file": log.files[0], "n_samples": len(log), "n_analysed": int(sel.sum()),
                     "sample_rate_hz": fs, "duration_s": len(log) / fs, "theta_deg": theta, "temperature_c": temp,
                     "scale_factors_per_dps": {"x": mk_x, "y": mk_y}, "scale_factor_source": sf_source}
    res["vibration"] = rows
    res["series"] = ch
    return res


def figures(res: dict, time_s) -> dict:
    """The figures of an `analyse_record` result: name → matplotlib Figure."""
    from .plots import allan_figure, channels_figure, psd_figure, vibration_figure

    figs = {"fig5_channels.png": channels_figure(time_s, res["series"]), "allan.png": allan_figure(res["channels"]),
            "psd.png": psd_figure(res["channels"])}
    if res["vibration"]:
        figs["fig6_vibration.png"] = vibration_figure(res["vibration"])
    return figs

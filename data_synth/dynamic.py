"""Logs through the closed-loop resonator simulator (`gyroid.resonator`, its averaged model).

The device's SI parameters are realised as a resonator: pickoff gains P_x = D_y and P_y = D_x, and
τ₁, τ₂, θ_τ from the damping matrix (`gyroid.resonator.from_model_parameters`). The resonant
frequency and split come from the device file's ``[resonator]`` table (default 4 kHz, split trimmed).
White channel noise is added as in `data_synth.turntable`, and the Earth rate as well.

- `turntable_log_dynamic`: the turntable plan run through the differential-mode loops. The settling
  after each change of θ or rate comes from the loops here, not from a formula.
- `ringdown_log`: free decays; each record starts when the drive is switched off with the wave at
  θ (the electrical angle: pickoff amplitudes a·(cos 2θ, sin 2θ)). The columns are record, time_s,
  theta_deg, temperature_c, x_out, y_out. x_out = P_x·(in-phase amplitude of x) and y_out likewise,
  demodulated at the resonant frequency. Note that P_x is D_y of eq. (12).
- `whole_angle_log`: the wave left free (energy loop on) on a turntable rate profile; x_out, y_out
  as above. The mechanical angle is ½ atan2(y_out/P_y, x_out/P_x), and it precesses at −(k/2)Ω.
"""

from __future__ import annotations

import math

import numpy as np

from .presets import DEG, Device
from .turntable import EARTH_RATE_DPS, noise_output_units


def resonator_of(device: Device):
    from gyroid.resonator import from_model_parameters

    res = dict(device.resonator or {})
    return from_model_parameters(device.params, float(res.get("f_hz", 4000.0)), float(res.get("df_hz", 0.0)),
                                 float(res.get("theta_omega_deg", 0.0)))


def _noise(device, n, rng):
    sx, sy = noise_output_units(device)
    rho = float(device.noise.get("rho", 0.0))
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    return rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky") if sx > 0 or sy > 0 else np.zeros((n, 2))


def turntable_log_dynamic(device: Device, plan, seed: int = 0, sample_rate_hz: float = 500.0,
                          latitude_deg: float | None = None, bandwidth_hz: float = 5.0, dt_s: float = 1e-3) -> dict:
    """A turntable log (schema of `gyroid.io`) from the closed-loop averaged model; `plan` as in `turntable_log`."""
    from gyroid import resonator as R

    rng = np.random.default_rng(seed)
    r = resonator_of(device)
    loops = R.default_loops(r, bandwidth_hz=bandwidth_hz)
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    steps = [max(int(round(d / dt_s)), 1) for _, _, d in plan]
    th = np.repeat([p[0] for p in plan], steps)
    w = np.repeat([p[1] for p in plan], steps)
    t_end = len(th) * dt_s
    _, S = R.simulate_averaged(r, loops, "differential", th, w + omega_e, t_end, dt_s)
    z = np.asarray(R.differential_outputs(r, loops, th, S))
    t_step = dt_s * (1 + np.arange(len(th)))
    n = int(math.floor(t_end * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    idx = np.minimum(np.searchsorted(t_step, t, side="left"), len(th) - 1)
    z = z[idx] + _noise(device, n, rng)
    return {"time_s": t, "theta_deg": th[idx], "table_rate_dps": w[idx],
            "temperature_c": np.full(n, float(device.site.get("temperature_c", 25.0))), "z_x": z[:, 0], "z_y": z[:, 1]}


def ringdown_log(device: Device, thetas_deg=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0), duration_s: float = 5.0,
                 sample_rate_hz: float = 100.0, amplitude: float = 1.0, seed: int = 0, gap_s: float = 1.0,
                 noise_scale: float = 1.0) -> dict:
    """Free-decay records (module docstring); the averaged free decay is exact: Q(t) = expm(−Ct/2) Q₀."""
    from scipy.linalg import expm

    from gyroid import resonator as R

    rng = np.random.default_rng(seed)
    r = resonator_of(device)
    C = np.asarray(R.damping_matrix(r))
    n = int(round(duration_s * sample_rate_hz))
    tt = np.arange(n) / sample_rate_hz
    cols = {k: [] for k in ("record", "time_s", "theta_deg", "temperature_c", "x_out", "y_out")}
    start = 0.0
    for i, th in enumerate(thetas_deg):
        q0 = amplitude * np.array([math.cos(2 * th * DEG) / r.p_x, math.sin(2 * th * DEG) / r.p_y])
        q = np.array([expm(-C * t / 2) @ q0 for t in tt])
        out = q * [r.p_x, r.p_y] + noise_scale * _noise(device, n, rng)
        cols["record"] += [i] * n
        cols["time_s"] += list(start + tt)
        cols["theta_deg"] += [float(th)] * n
        cols["temperature_c"] += [float(device.site.get("temperature_c", 25.0))] * n
        cols["x_out"] += list(out[:, 0])
        cols["y_out"] += list(out[:, 1])
        start += duration_s + gap_s
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


def whole_angle_log(device: Device, rate_dps=(100.0, -100.0), duration_s: float = 20.0, sample_rate_hz: float = 100.0,
                    theta0_deg: float = 0.0, seed: int = 0, latitude_deg: float | None = None,
                    isotropic: bool = False, dt_s: float = 1e-3) -> dict:
    """Whole-angle record (module docstring): the table turns at each rate of `rate_dps` for an equal share of
    the record. With `isotropic`, the damping is made isotropic (its mean kept), so the wave precesses at exactly
    −(k/2)Ω with no drift; otherwise the damping anisotropy adds an angle-dependent drift, which a second
    rate lets the fit separate."""
    from gyroid import resonator as R

    rng = np.random.default_rng(seed)
    r = resonator_of(device)
    if isotropic:
        tau = 2.0 / (1.0 / r.tau1_s + 1.0 / r.tau2_s)
        r = r._replace(tau1_s=tau, tau2_s=tau)
    loops = R.default_loops(r, bandwidth_hz=5.0)
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    rates = np.atleast_1d(np.asarray(rate_dps, np.float64))
    n_steps = int(round(duration_s / dt_s))
    w = rates[np.minimum((np.arange(n_steps) * len(rates)) // n_steps, len(rates) - 1)]
    _, S = R.simulate_averaged(r, loops, "whole_angle", theta0_deg, w + omega_e, duration_s, dt_s)
    S = np.asarray(S)
    n = int(math.floor(duration_s * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    idx = np.minimum(np.round(t / dt_s).astype(int), len(S) - 1)
    out = S[idx][:, [0, 2]] * [r.p_x, r.p_y] + _noise(device, n, rng)
    return {"time_s": t, "table_rate_dps": w[idx],
            "temperature_c": np.full(n, float(device.site.get("temperature_c", 25.0))),
            "x_out": out[:, 0], "y_out": out[:, 1]}

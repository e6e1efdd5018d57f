"""Thermal-chamber logs: the turntable generator with every parameter a smooth function of T.

    p(T) = p(T0) (1 + a1 ΔT + a2 ΔT²) exp(b ΔT),   ΔT = T − T0     (``[thermal]`` table of a device file)

Plans:
- ``plateaus``: temperature plateaus (default every 10 °C from −40 to +70), at each θ in a set
  (default 0, 11.25, 22.5, 33.75, 45°) at each table rate (default ±60 °/s and at rest);
- ``two-angle``: a temperature ramp with the table at rest, θ alternating 0 and 45°;
- ``lut``: a temperature ramp with the table at rest, θ following a lookup table θ(T);
- ``ramps``: heating and cooling legs between two temperatures (soaked at each end), the turntable cycling
  through the plateau plan's θ and rates all along (`legs_log`).
With ``lag_s`` > 0 the resonator follows the chamber (whose temperature is logged) as a first-order lag,
τ dT_r/dt = T_ch − T_r from a soaked start, exact for the sampled, piecewise-linear chamber temperature (`lagged`).
Independent of `gyroid.model` (see the package docstring).
"""

from __future__ import annotations

import math

import numpy as np

from .presets import Device
from .turntable import EARTH_RATE_DPS, DEG, noise_output_units, steady_outputs


def params_at(device: Device, temperature_c) -> dict:
    """Parameters (SI) at temperature(s) T [°C] from the device's ``[thermal]`` laws."""
    th = device.thermal or {}
    t0 = float(th.get("t0_c", 25.0))
    dt = np.asarray(temperature_c, dtype=np.float64) - t0
    out = {}
    for name, v in device.params.items():
        law = th.get(name, {})
        out[name] = v * (1 + law.get("a1", 0.0) * dt + law.get("a2", 0.0) * dt**2) * np.exp(law.get("b", 0.0) * dt)
    return out


def plateau_plan(temperatures_c=tuple(range(-40, 71, 10)), thetas_deg=(0.0, 11.25, 22.5, 33.75, 45.0),
                 rates_dps=(60.0, -60.0, 0.0), dwell_s=30.0):
    """(theta_deg, rate_dps, dwell_s, temperature_c) plateaus."""
    return [(th, r, dwell_s, float(t)) for t in temperatures_c for th in thetas_deg for r in rates_dps]


def lagged(temperature_c: np.ndarray, sample_rate_hz: float, lag_s: float) -> np.ndarray:
    """The resonator temperature: the first-order lag τ = `lag_s` of a sampled chamber temperature, exact for a
    straight line between samples. With a = e^{−Δ/τ} and c = τ(1 − a)/Δ,
    y_k = a y_{k−1} + (1 − c) u_k + (c − a) u_{k−1}, y_0 = u_0."""
    u = np.asarray(temperature_c, dtype=np.float64)
    if lag_s <= 0 or len(u) < 2:
        return u.copy()
    from scipy.signal import lfilter

    dt = 1.0 / sample_rate_hz
    a = math.exp(-dt / lag_s)
    c = lag_s * (1.0 - a) / dt
    y, _ = lfilter([1.0 - c, c - a], [1.0, -a], u, zi=[u[0] * (1.0 - (1.0 - c))])
    return y


def thermal_log(device: Device, plan=None, seed: int = 0, sample_rate_hz: float = 10.0,
                latitude_deg: float | None = None, sensor_noise_c: float = 0.01, lag_s: float = 0.0) -> dict:
    """Columns of a thermal log with temperature plateaus (schema of `gyroid.io`)."""
    plan = plan if plan is not None else plateau_plan()
    counts = [max(int(round(d * sample_rate_hz)), 1) for _, _, d, _ in plan]
    theta = np.repeat([p[0] for p in plan], counts)
    rate = np.repeat([p[1] for p in plan], counts)
    temp = np.repeat([p[3] for p in plan], counts)
    return _log(device, theta, rate, temp, seed, sample_rate_hz, latitude_deg, sensor_noise_c, counts, lag_s)


def legs_log(device: Device, t_start_c=-40.0, t_stop_c=85.0, rate_c_per_min=1.0, legs: int = 2,
             soak_s: float = 600.0, thetas_deg=(0.0, 11.25, 22.5, 33.75, 45.0), rates_dps=(60.0, -60.0, 0.0),
             dwell_s: float = 10.0, sample_rate_hz: float = 10.0, seed: int = 0, latitude_deg=None,
             sensor_noise_c: float = 0.01, lag_s: float = 0.0) -> dict:
    """Heating and cooling legs: soak `soak_s` at `t_start_c`, ramp to `t_stop_c` at `rate_c_per_min`, soak,
    ramp back, … (`legs` ramps), the turntable cycling through every (θ, rate) for `dwell_s` each throughout."""
    fs = float(sample_rate_hz)
    ramp_s = abs(t_stop_c - t_start_c) / rate_c_per_min * 60.0
    knots_t, knots_T = [0.0, soak_s], [t_start_c, t_start_c]
    for k in range(legs):
        end = t_stop_c if k % 2 == 0 else t_start_c
        knots_t += [knots_t[-1] + ramp_s, knots_t[-1] + ramp_s + soak_s]
        knots_T += [end, end]
    n = int(round(knots_t[-1] * fs))
    t = np.arange(n) / fs
    temp = np.interp(t, knots_t, knots_T)
    cycle = [(th, r) for th in thetas_deg for r in rates_dps]
    per = max(int(round(dwell_s * fs)), 1)
    k = (np.arange(n) // per) % len(cycle)
    theta = np.array([c[0] for c in cycle])[k]
    rate = np.array([c[1] for c in cycle])[k]
    counts = np.diff(np.r_[np.flatnonzero(np.r_[True, np.diff(np.arange(n) // per) != 0]), n]).tolist()
    return _log(device, theta, rate, temp, seed, fs, latitude_deg, sensor_noise_c, counts, lag_s)


def ramp_log(device: Device, theta_of=None, t_start_c=-40.0, t_stop_c=85.0, rate_c_per_min=1.0,
             sample_rate_hz: float = 10.0, switch_s: float = 60.0, seed: int = 0, latitude_deg=None,
             sensor_noise_c: float = 0.01, lag_s: float = 0.0) -> dict:
    """A linear temperature ramp with the table at rest.

    `theta_of(T)` gives the wave angle (rounded to 0.001°); None alternates θ = 0 and 45° every
    `switch_s` seconds (the paper's two-angle procedure).
    """
    duration = abs(t_stop_c - t_start_c) / rate_c_per_min * 60.0
    n = int(round(duration * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    temp = t_start_c + np.sign(t_stop_c - t_start_c) * rate_c_per_min * t / 60.0
    if theta_of is None:
        theta = np.where((t // switch_s) % 2 == 0, 0.0, 45.0)
    else:
        theta = np.round(np.asarray(theta_of(temp), dtype=np.float64), 3)
    change = np.flatnonzero(np.r_[True, theta[1:] != theta[:-1]])
    counts = np.diff(np.r_[change, n]).tolist()
    return _log(device, theta, np.zeros(n), temp, seed, sample_rate_hz, latitude_deg, sensor_noise_c, counts, lag_s)


def _log(device, theta, rate, temp, seed, fs, latitude_deg, sensor_noise_c, counts, lag_s=0.0):
    rng = np.random.default_rng(seed)
    n = len(theta)
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    p = params_at(device, lagged(temp, fs, lag_s))
    zx, zy = steady_outputs(p, theta, rate + omega_e)
    z = np.stack([zx, zy], axis=1)
    tau = float(device.noise.get("settle_tau_s", 0.0))
    t = np.arange(n) / fs
    if tau > 0 and len(counts) > 1:
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        prev = np.vstack([z[start[0]], z[start[1:] - 1]])
        t_in = t - np.repeat(t[start], counts)
        z = z + np.repeat(prev - z[start], counts, axis=0) * np.exp(-t_in / tau)[:, None]
    sx, sy = noise_output_units(device)
    rho = float(device.noise.get("rho", 0.0))
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    z = z + rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky")
    measured_t = temp + sensor_noise_c * rng.standard_normal(n)
    return {"time_s": t, "theta_deg": theta, "table_rate_dps": rate, "temperature_c": measured_t,
            "z_x": z[:, 0], "z_y": z[:, 1]}


def drifting_log(device: Device, theta_deg: float, duration_s: float, sample_rate_hz: float = 10.0,
                 temperature_of=None, rate_of=None, q_common: float = 0.0, q_independent: float = 0.0,
                 seed: int = 0, latitude_deg=None, sensor_noise_c: float = 0.01) -> dict:
    """A record at a fixed θ whose damping drifts: the Kalman-filter study's truth.

    Parameters follow the ``[thermal]`` laws at T(t) = `temperature_of(t)` (default: the site
    temperature). On top, every damping term is scaled by 1 + ε(t), ε a random walk of density
    `q_common` [1/√s], and the bias products D_x d_xx, D_y d_yy, D_x d_xy get independent random walks of
    density `q_independent` [output/√s] (D_y d_xy follows D_x d_xy in the ratio D_y/D_x). Table rate
    `rate_of(t)` [°/s] (default at rest). Also returns (``true_*``, ``clean_*``) the drifts, the true
    temperature and the noise-free outputs; these columns are not part of the log schema.
    """
    rng = np.random.default_rng(seed)
    fs = float(sample_rate_hz)
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    temp = np.full(n, float(device.site.get("temperature_c", 25.0))) if temperature_of is None else temperature_of(t)
    rate = np.zeros(n) if rate_of is None else rate_of(t)
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    p = params_at(device, temp)
    eps = np.cumsum(rng.standard_normal(n)) * q_common / math.sqrt(fs)
    p = {**p, **{k: p[k] * (1 + eps) for k in ("d_xx", "d_yy", "d_xy")}}
    zx, zy = steady_outputs(p, theta_deg, rate + omega_e)
    walk = np.cumsum(rng.standard_normal((n, 3)), axis=0) * q_independent / math.sqrt(fs)
    s2, c2 = math.sin(2 * theta_deg * DEG), math.cos(2 * theta_deg * DEG)
    r = p["D_y"] / p["D_x"]
    zx = zx + c2 * walk[:, 0] + r * s2 * walk[:, 2]
    zy = zy + s2 * walk[:, 1] + c2 * walk[:, 2]
    sx, sy = noise_output_units(device)
    rho = float(device.noise.get("rho", 0.0))
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    z = np.stack([zx, zy], axis=1)
    if sx > 0 or sy > 0:
        z = z + rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky")
    return {"time_s": t, "theta_deg": np.full(n, float(theta_deg)), "table_rate_dps": rate,
            "temperature_c": temp + sensor_noise_c * rng.standard_normal(n), "z_x": z[:, 0], "z_y": z[:, 1],
            "true_eps": eps, "true_walk": walk, "true_temperature_c": temp, "clean_z_x": zx, "clean_z_y": zy}

"""Turntable logs from the steady-state measurement equations, with settling, noise and drift.

Independent of `gyroid.model` on purpose (see the package docstring). Per sample:

    z_x = −2kD_y sin 2θ · Ω + D_x d_xx cos 2θ + D_y d_xy sin 2θ       (seed eq. 12, Ω in rad/s)
    z_y = +2kD_x cos 2θ · Ω + D_y d_yy sin 2θ + D_x d_xy cos 2θ

with Ω = table rate + Ω_E sin φ. After each change of (θ, rate) the outputs approach the new
steady state as a first-order lag (time constant ``settle_tau_s``). Noise: white Gaussian with
per-channel σ and correlation ρ (output units: the rate-unit σ times the scale factor at θ_MK),
plus optional random-walk bias drift.
"""

from __future__ import annotations

import math

import numpy as np

from .presets import DEG, Device

EARTH_RATE_DPS = 15.041067 / 3600.0


def paper_plan(plan: dict) -> list[tuple[float, float, float]]:
    """(theta_deg, table_rate_dps, dwell_s) plateaus: θ from start to stop in steps, each at every rate."""
    n = int(round((plan["theta_stop_deg"] - plan["theta_start_deg"]) / plan["theta_step_deg"])) + 1
    thetas = [round(plan["theta_start_deg"] + i * plan["theta_step_deg"], 9) for i in range(n)]
    return [(th, float(r), float(plan["dwell_s"])) for th in thetas for r in plan["rates_dps"]]


def steady_outputs(p: dict, theta_deg, rate_dps):
    """Noise-free steady outputs (z_x, z_y) of seed eq. (12); Ω converted to rad/s."""
    s2, c2 = np.sin(2 * np.asarray(theta_deg) * DEG), np.cos(2 * np.asarray(theta_deg) * DEG)
    w = np.asarray(rate_dps) * DEG
    z_x = -2 * p["k"] * p["D_y"] * s2 * w + p["D_x"] * p["d_xx"] * c2 + p["D_y"] * p["d_xy"] * s2
    z_y = 2 * p["k"] * p["D_x"] * c2 * w + p["D_y"] * p["d_yy"] * s2 + p["D_x"] * p["d_xy"] * c2
    return z_x, z_y


def noise_output_units(device: Device) -> tuple[float, float]:
    """Per-sample σ in output units: σ [°/s] × MK(θ_MK), MK(θ_MK) = 2kD_xD_y/√(D_x² + D_y²) per °/s."""
    p = device.params
    mk = 2 * p["k"] * p["D_x"] * p["D_y"] / math.hypot(p["D_x"], p["D_y"]) * DEG
    return device.noise.get("sigma_x_dps", 0.0) * mk, device.noise.get("sigma_y_dps", 0.0) * mk


def turntable_log(device: Device, seed: int = 0, plan=None, latitude_deg: float | None = None,
                  sample_rate_hz: float | None = None, temperature_c: float | None = None) -> dict:
    """Columns of a turntable log (schema of `gyroid.io`) for `device`, deterministic in `seed`."""
    rng = np.random.default_rng(seed)
    plan = plan if plan is not None else paper_plan(device.plan)
    fs = float(sample_rate_hz or device.plan.get("sample_rate_hz", 500.0))
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    temp = device.site.get("temperature_c", 25.0) if temperature_c is None else temperature_c
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    tau = float(device.noise.get("settle_tau_s", 0.0))

    counts = [max(int(round(dwell * fs)), 1) for _, _, dwell in plan]
    theta = np.repeat([th for th, _, _ in plan], counts)
    rate = np.repeat([r for _, r, _ in plan], counts)
    n = len(theta)
    t = np.arange(n) / fs
    zx_ss, zy_ss = steady_outputs(device.params, theta, rate + omega_e)
    z = np.stack([zx_ss, zy_ss], axis=1)
    if tau > 0:
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        prev = np.vstack([z[start[0]], z[start[1:] - 1]])   # value when the plateau begins
        t_in = t - np.repeat(t[start], counts)
        step = np.repeat(prev - z[start], counts, axis=0)
        z = z + step * np.exp(-t_in / tau)[:, None]
    sx, sy = noise_output_units(device)
    rho = float(device.noise.get("rho", 0.0))
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    if sx > 0 or sy > 0:
        z = z + rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky")
    q = np.array([device.noise.get("drift_x_per_sqrt_s", 0.0), device.noise.get("drift_y_per_sqrt_s", 0.0)])
    if np.any(q > 0):
        z = z + np.cumsum(rng.standard_normal((n, 2)) * q * math.sqrt(1.0 / fs), axis=0)
    return {"time_s": t, "theta_deg": theta, "table_rate_dps": rate, "temperature_c": np.full(n, float(temp)),
            "z_x": z[:, 0], "z_y": z[:, 1]}


def theta_mk_deg(p: dict) -> float:
    """θ_MK of the device: tan 2θ_MK = D_x/D_y (seed eq. 14), in (0°, 45°) for positive gains."""
    return 0.5 * math.atan2(p["D_x"], p["D_y"]) / DEG


def static_log(device: Device, theta_deg: float | None = None, duration_s: float = 600.0,
               sample_rate_hz: float = 600.0, vibration=(), seed: int = 0, latitude_deg: float | None = None) -> dict:
    """A static noise record (table at rest, θ fixed; default θ_MK), optionally with vibration segments.

    `vibration`: (g, Hz) conditions, each given an equal share of the record after a quiet first
    share. The vibration model (``[vibration]`` of the device file) is phenomenological: a common-mode
    white disturbance of σ = ``sigma_dps_per_g``·g per sample in rate units, entering Y with weight
    1 + imbalance/2 and X with 1 − imbalance/2 (same sign in output units, so Y − X rejects all but the
    imbalance), scaled by ``(f/100 Hz)^freq_exponent``.
    """
    rng = np.random.default_rng(seed)
    p = device.params
    theta = theta_mk_deg(p) if theta_deg is None else float(theta_deg)
    fs = float(sample_rate_hz)
    n = int(round(duration_s * fs))
    lat = device.site.get("latitude_deg", 0.0) if latitude_deg is None else latitude_deg
    omega_e = EARTH_RATE_DPS * math.sin(lat * DEG)
    zx, zy = steady_outputs(p, theta, omega_e)
    sx, sy = noise_output_units(device)
    rho = float(device.noise.get("rho", 0.0))
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    z = np.array([zx, zy]) + rng.multivariate_normal(np.zeros(2), cov, size=n, method="cholesky")
    q = np.array([device.noise.get("drift_x_per_sqrt_s", 0.0), device.noise.get("drift_y_per_sqrt_s", 0.0)])
    if np.any(q > 0):
        z = z + np.cumsum(rng.standard_normal((n, 2)) * q * math.sqrt(1.0 / fs), axis=0)
    cols = {"time_s": np.arange(n) / fs, "theta_deg": np.full(n, theta), "table_rate_dps": np.zeros(n),
            "temperature_c": np.full(n, float(device.site.get("temperature_c", 25.0)))}
    if vibration:
        vib = device.vibration or {}
        s_g, imb = float(vib.get("sigma_dps_per_g", 0.0)), float(vib.get("imbalance", 0.0))
        expo = float(vib.get("freq_exponent", 0.0))
        mk = 2 * p["k"] * p["D_x"] * p["D_y"] / math.hypot(p["D_x"], p["D_y"]) * DEG
        edges = np.linspace(0, n, len(vibration) + 2).round().astype(int)
        g_col, hz_col = np.zeros(n), np.zeros(n)
        for (g, hz), a, b in zip(vibration, edges[1:-1], edges[2:]):
            v = rng.standard_normal(b - a) * s_g * g * (hz / 100.0) ** expo * mk
            z[a:b, 0] += (1 - imb / 2) * v
            z[a:b, 1] += (1 + imb / 2) * v
            g_col[a:b], hz_col[a:b] = g, hz
        cols["vibration_g"], cols["vibration_hz"] = g_col, hz_col
    cols["z_x"], cols["z_y"] = z[:, 0], z[:, 1]
    return cols

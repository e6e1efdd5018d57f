"""Independent thermal-chamber log generator for a differential-mode Coriolis vibratory gyroscope.

This module is written from ``docs/physics.md`` alone (sections cited as §n) and shares no code and no
numerical choices with gyroid's fitting code or with ``data_synth/chamber.py``. It imports numpy and
scipy only. Its purpose is to make logs on which ``gyroid lut`` was never tuned.

Conventions
-----------
* **Wave angle** ``theta_deg`` (the log's column): the commanded wave angle in mechanical degrees from
  the X_in electrode (X_in = 0°, Y_in = 45°), i.e. the *electrical* angle the loops hold (§1, §3,
  §11). Every formula uses 2θ; scale factors and biases have period 180°.
* **Rate**: Ω is right-handed about the sensitive axis, °/s in the log, rad/s inside the formulas
  (§6). The channel X reads −Ω, Y reads +Ω (§1, §3).
* **Earth rate**: Ω_E = 15.041067 °/h (sidereal, §6, §11); its vertical component Ω_E·sin(latitude)
  is ADDED to the table rate: Ω = table_rate_dps + Ω_E sin φ (§6, last item; §11). The log's
  ``table_rate_dps`` column holds the table rate only. Default latitude 50.45° (Kyiv, §6).
* **Measurement model** (§3, eqs. 12–13, with Ω in rad/s)::

      z_x = −MK_x Ω + B_x,   MK_x = 2 k D_y sin 2θ,   B_x = D_x d_xx cos 2θ + D_y d_xy sin 2θ
      z_y = +MK_y Ω + B_y,   MK_y = 2 k D_x cos 2θ,   B_y = D_y d_yy sin 2θ + D_x d_xy cos 2θ

  evaluated with the six parameters at the RESONATOR temperature T_r.
* **Units of the parameters** (§11): k dimensionless (2 × Bryan factor), D_x, D_y in output/(rad/s),
  d_xx, d_yy, d_xy in 1/s.
* **Products** (§5, §11), as written to truth.json: ``k_D_x = k D_x π/180`` and ``k_D_y = k D_y π/180``
  in output/(°/s) (so MK_y(0) = 2·k_D_x per °/s), and ``D_x_d_xx``, ``D_y_d_yy``, ``D_x_d_xy``,
  ``D_y_d_xy`` in output units. They obey D_y_d_xy/D_x_d_xy = k_D_y/k_D_x.
* **Gauge** (§5, §7): the data cannot tell k from the D's; k = 0.6 at 25 °C is the gauge choice.
* **Nominal device at 25 °C** (§7): the five targets θ_MK = 24.078°, θ_B = 28.075°, θ₀ = −4.182°,
  MK_y(0) = 0.0164 output/(°/s) and B_y(0) = 0.186 output fix the five invariants exactly; with
  k = 0.6 they give D_x, D_y, d_xx, d_yy, d_xy (computed in ``nominal_parameters``).
* **Truth angles** (§4, §11):
  θ_B = ½ atan[D_x(d_xx − d_xy) / (D_y(d_yy − d_xy))], principal value in (−45°, 45°);
  θ_MK = ½ atan2(k D_x, k D_y). Both are gauge invariant.
* **Thermal lag**: τ dT_r/dt = T_air − T_r, τ = ``lag_s`` in [0, 1200] s (τ = 0: T_r = T_air).
  Integrated by classical RK4 on a grid at least 10× finer than the 20 Hz sample grid (finer still
  when τ is short) with T_air evaluated at the RK4 stage times; the linear RK4 update is applied as a
  recurrence with ``scipy.signal.lfilter`` in chunks, and T_r is then sampled at the log times.
  No closed form of the lag for piecewise-linear input is used by the generator.
  **Initial condition**: T_r(0) = T_air(0) (the chamber soaked before the log starts).
* **Logged temperature**: ``temperature_c`` is the chamber AIR temperature plus white sensor noise of
  0.02 °C per sample. The resonator temperature is not logged (it is in the returned truth).
* **Noise**: white Gaussian on z_x and z_y, σ_x = 2.5e-4, σ_y = 2.8e-4 output units per sample,
  correlation ρ = 0.5 between the channels; optional 1/f (flicker) noise of a given standard
  deviation per channel, independent between channels, off by default. All draws come from
  ``numpy.random.default_rng(seed)`` in a fixed order: channel white noise, temperature noise, then
  flicker (only when enabled, so enabling it leaves the white draws unchanged).
* **Turntable**: plateaus of 15 s (300 samples at 20 Hz) cycling through θ ∈ {0, 15, 30, 45, 60, 75}°
  (outer) × table rate ∈ {+90, −90, +30} °/s (inner), 270 s per cycle, for the whole run; changes are
  instantaneous (no settling transient). time_s = i/20 s from 0.

Temperature laws (selectable by name; u = T_r − 25 °C, T in °C, T_K = T + 273.15)
----------------------------------------------------------------------------------
* ``"poly"``: every parameter p(T) = p25·(1 + c1 u + c2 u² + c3 u³), coefficients in ``POLY_COEFFS``.
  Over −40…85 °C θ_B moves by ≈0.46° (not monotonic: minimum near 50 °C) and θ_MK by ≈0.15° (exact numbers in truth.json / self-check).
* ``"arrhenius"``: d_ij(T) = d_ij,25 · exp(E_ij/k_B · (1/T_K − 1/298.15 K)) with E_xx, E_yy, E_xy =
  0.10, 0.20, 0.15 eV by default (``ARRHENIUS_EV``); D_x, D_y follow the "poly" cubics; k constant.
  The different energies make θ_B swing strongly (≈12° at −40 °C to ≈36° at 85 °C).
* ``"knee"``: "poly" times a cold-side tanh knee at T_k = 0 °C of width w (default 4 °C):
  s(T) = ½(1 − tanh((T − T_k)/w)) (1 far below the knee, 0 far above, so 25 °C keeps the nominal
  device), d_xx → d_xx,poly·(1 + a s), d_xy → d_xy,poly·(1 − ½ a s). The amplitude a is solved
  numerically (brentq) so that [θ_B,knee − θ_B,poly](T_k − 5w) − [θ_B,knee − θ_B,poly](T_k + 5w)
  equals the requested step (``knee_step_deg``, 0.2 ≤ |step| ≤ 2°, default 2°).

Usage
-----
``python -m data_synth.chamber2 --laws knee --lag-s 600 --plan ramps --seed 3 --out DIR`` writes
DIR/log.csv and DIR/truth.json; ``python -m data_synth.chamber2 --self-check`` runs the self-checks.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
from scipy import optimize, signal

# ----------------------------------------------------------------------------- constants

EARTH_RATE_DPH = 15.041067          # °/h, sidereal (§6)
EARTH_RATE_DPS = EARTH_RATE_DPH / 3600.0
K_BOLTZMANN_EV = 8.617333262e-5     # eV/K
T0_C = 25.0                         # reference temperature of the laws
T0_K = T0_C + 273.15

FS_HZ = 20.0                        # sampling
DT_S = 1.0 / FS_HZ
PLATEAU_S = 15.0
THETAS_DEG = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
RATES_DPS = (90.0, -90.0, 30.0)

SIGMA_X = 2.5e-4
SIGMA_Y = 2.8e-4
RHO_XY = 0.5
SIGMA_T_SENSOR_C = 0.02

GAUGE_K = 0.6

# seed §7 targets
TARGET_THETA_MK_DEG = 24.078
TARGET_THETA_B_DEG = 28.075
TARGET_THETA0_DEG = -4.182
TARGET_MKY0_PER_DPS = 0.0164
TARGET_BY0 = 0.186

PARAM_NAMES = ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy")

# "poly": relative cubic coefficients (c1 [1/°C], c2 [1/°C²], c3 [1/°C³]) about 25 °C.
POLY_COEFFS = {
    "k":    (-1.5e-5, -2.0e-8, 1.0e-10),
    "D_x":  (6.0e-5, -3.0e-7, 2.0e-9),
    "D_y":  (-1.0e-5, 1.5e-7, -1.0e-9),
    "d_xx": (-2.0e-3, 6.0e-6, -1.5e-8),
    "d_yy": (-1.7e-3, 1.0e-6, -3.0e-8),
    "d_xy": (-2.6e-3, 9.0e-6, 2.0e-8),
}

# "arrhenius": activation energies in eV for d_xx, d_yy, d_xy.
ARRHENIUS_EV = (0.10, 0.20, 0.15)

KNEE_T_C = 0.0
KNEE_WIDTH_C = 4.0
KNEE_XY_RATIO = -0.5   # d_xy gets this fraction of d_xx's relative knee amplitude
KNEE_PROBE_WIDTHS = 5.0

LAG_MAX_S = 1200.0


# ----------------------------------------------------------------------------- device


def nominal_parameters(k=GAUGE_K):
    """The six parameters at 25 °C from the five §7 targets, in the gauge k (§5, §7)."""
    kdx = TARGET_MKY0_PER_DPS / 2.0 * 180.0 / math.pi      # k·D_x in output/(rad/s)
    d_x = kdx / k
    d_y = d_x / math.tan(math.radians(2.0 * TARGET_THETA_MK_DEG))
    d_xy = TARGET_BY0 / d_x                                  # B_y(0) = D_x d_xy
    d_yy = -d_x * d_xy / (d_y * math.tan(math.radians(2.0 * TARGET_THETA0_DEG)))
    d_xx = d_xy + math.tan(math.radians(2.0 * TARGET_THETA_B_DEG)) * d_y * (d_yy - d_xy) / d_x
    return {"k": k, "D_x": d_x, "D_y": d_y, "d_xx": d_xx, "d_yy": d_yy, "d_xy": d_xy}


NOMINAL = nominal_parameters()


def _cubic(p25, c, t_c):
    u = np.asarray(t_c, dtype=float) - T0_C
    return p25 * (1.0 + c[0] * u + c[1] * u ** 2 + c[2] * u ** 3)


class Laws:
    """Temperature laws of the six parameters: ``params(T_c)`` gives a dict of arrays."""

    def __init__(self, name="poly", knee_step_deg=2.0, knee_width_c=KNEE_WIDTH_C,
                 arrhenius_ev=ARRHENIUS_EV):
        if name not in ("poly", "arrhenius", "knee"):
            raise ValueError(f"unknown laws {name!r}: use poly, arrhenius or knee")
        self.name = name
        self.arrhenius_ev = tuple(float(e) for e in arrhenius_ev)
        self.knee_width_c = float(knee_width_c)
        self.knee_step_deg = float(knee_step_deg)
        self.knee_amplitude = 0.0
        if name == "knee":
            if not 0.2 <= abs(self.knee_step_deg) <= 2.0:
                raise ValueError("knee_step_deg must lie between 0.2 and 2 degrees (in magnitude)")
            if self.knee_width_c <= 0:
                raise ValueError("knee width must be positive")
            self.knee_amplitude = self._solve_knee()

    # --- laws
    def _poly(self, t_c):
        return {n: _cubic(NOMINAL[n], POLY_COEFFS[n], t_c) for n in PARAM_NAMES}

    def knee_shape(self, t_c):
        return 0.5 * (1.0 - np.tanh((np.asarray(t_c, dtype=float) - KNEE_T_C) / self.knee_width_c))

    def _knee(self, t_c, a):
        p = self._poly(t_c)
        s = self.knee_shape(t_c)
        p["d_xx"] = p["d_xx"] * (1.0 + a * s)
        p["d_xy"] = p["d_xy"] * (1.0 + KNEE_XY_RATIO * a * s)
        return p

    def params(self, t_c):
        t_c = np.asarray(t_c, dtype=float)
        if self.name == "poly":
            return self._poly(t_c)
        if self.name == "knee":
            return self._knee(t_c, self.knee_amplitude)
        p = {n: _cubic(NOMINAL[n], POLY_COEFFS[n], t_c) for n in ("D_x", "D_y")}
        p["k"] = np.full_like(t_c, NOMINAL["k"])
        inv = 1.0 / (t_c + 273.15) - 1.0 / T0_K
        for n, e in zip(("d_xx", "d_yy", "d_xy"), self.arrhenius_ev):
            p[n] = NOMINAL[n] * np.exp(e / K_BOLTZMANN_EV * inv)
        return p

    # --- knee amplitude
    def knee_step_of(self, a):
        """θ_B step across the knee relative to "poly" for relative amplitude a."""
        probes = np.array([KNEE_T_C - KNEE_PROBE_WIDTHS * self.knee_width_c,
                           KNEE_T_C + KNEE_PROBE_WIDTHS * self.knee_width_c])
        dev = theta_b_deg(self._knee(probes, a)) - theta_b_deg(self._poly(probes))
        return float(dev[0] - dev[1])

    def _solve_knee(self):
        target = self.knee_step_deg
        f = lambda a: self.knee_step_of(a) - target
        lo, hi = -0.6, 1.5
        if f(lo) * f(hi) > 0:
            raise ValueError("knee step not reachable within the amplitude bracket")
        return float(optimize.brentq(f, lo, hi, xtol=1e-15, rtol=1e-14, maxiter=200))

    def describe(self):
        d = {"name": self.name, "reference_c": T0_C, "nominal_25c": dict(NOMINAL),
             "gauge": f"k = {GAUGE_K} at 25 C (data cannot tell k from D, physics.md section 5)"}
        if self.name in ("poly", "knee"):
            d["form"] = "p(T) = p25*(1 + c1*u + c2*u^2 + c3*u^3), u = T_r - 25 C"
            d["poly_coeffs"] = {n: list(POLY_COEFFS[n]) for n in PARAM_NAMES}
        if self.name == "arrhenius":
            d["form"] = ("d_ij(T) = d_ij25*exp(E_ij/k_B*(1/T_K - 1/298.15)); D_x, D_y cubic as poly; "
                         "k constant")
            d["activation_energy_ev"] = dict(zip(("d_xx", "d_yy", "d_xy"), self.arrhenius_ev))
            d["k_boltzmann_ev_per_k"] = K_BOLTZMANN_EV
            d["poly_coeffs"] = {n: list(POLY_COEFFS[n]) for n in ("D_x", "D_y")}
        if self.name == "knee":
            d["knee"] = {
                "shape": "s(T) = 0.5*(1 - tanh((T_r - T_k)/w))",
                "d_xx": "d_xx_poly*(1 + a*s)", "d_xy": f"d_xy_poly*(1 + ({KNEE_XY_RATIO})*a*s)",
                "T_k_c": KNEE_T_C, "width_c": self.knee_width_c, "amplitude_a": self.knee_amplitude,
                "requested_step_deg": self.knee_step_deg,
                "step_definition": (f"[theta_B_knee - theta_B_poly](T_k - {KNEE_PROBE_WIDTHS:g} w) - "
                                    f"[theta_B_knee - theta_B_poly](T_k + {KNEE_PROBE_WIDTHS:g} w)"),
                "achieved_step_deg": self.knee_step_of(self.knee_amplitude),
            }
        return d


def products(p):
    """The six identifiable products (§5, §11): k_D_* in output/(°/s), D_*_d_** in output."""
    c = math.pi / 180.0
    return {"k_D_x": p["k"] * p["D_x"] * c, "k_D_y": p["k"] * p["D_y"] * c,
            "D_x_d_xx": p["D_x"] * p["d_xx"], "D_y_d_yy": p["D_y"] * p["d_yy"],
            "D_x_d_xy": p["D_x"] * p["d_xy"], "D_y_d_xy": p["D_y"] * p["d_xy"]}


def outputs(p, theta_deg, omega_dps):
    """Noise-free z_x, z_y (§3 eqs. 12–13). omega_dps is the TOTAL rate (table + Earth), °/s."""
    th2 = 2.0 * np.radians(theta_deg)
    c2, s2 = np.cos(th2), np.sin(th2)
    om = np.radians(omega_dps)
    z_x = -2.0 * p["k"] * p["D_y"] * s2 * om + p["D_x"] * p["d_xx"] * c2 + p["D_y"] * p["d_xy"] * s2
    z_y = 2.0 * p["k"] * p["D_x"] * c2 * om + p["D_y"] * p["d_yy"] * s2 + p["D_x"] * p["d_xy"] * c2
    return z_x, z_y


def biases(p, theta_deg):
    return outputs(p, theta_deg, 0.0)


def scale_factors(p, theta_deg):
    """MK_x, MK_y per rad/s (§3)."""
    th2 = 2.0 * np.radians(theta_deg)
    return 2.0 * p["k"] * p["D_y"] * np.sin(th2), 2.0 * p["k"] * p["D_x"] * np.cos(th2)


def theta_b_deg(p):
    """θ_B (§4 eq. 14), principal value of ½ atan in (−45°, 45°) (§11)."""
    ratio = p["D_x"] * (p["d_xx"] - p["d_xy"]) / (p["D_y"] * (p["d_yy"] - p["d_xy"]))
    return 0.5 * np.degrees(np.arctan(ratio))


def theta_mk_deg(p):
    """θ_MK = ½ atan2(k D_x, k D_y) (§4, §11)."""
    return 0.5 * np.degrees(np.arctan2(p["k"] * p["D_x"], p["k"] * p["D_y"]))


def truth_theta_b(t_c, laws):
    return theta_b_deg(laws.params(t_c))


def truth_theta_mk(t_c, laws):
    return theta_mk_deg(laws.params(t_c))


# ----------------------------------------------------------------------------- chamber


def plan_knots(plan="ramps", ramp_c_per_min=1.0):
    """Knot times (s) and air temperatures (°C) of a piecewise-linear chamber programme."""
    if plan == "ramps":
        if not ramp_c_per_min > 0:
            raise ValueError("ramp rate must be positive")
        r = ramp_c_per_min / 60.0
        legs = [(15 * 60.0, 25.0), (65.0 / r, -40.0), (20 * 60.0, -40.0),
                (125.0 / r, 85.0), (20 * 60.0, 85.0), (60.0 / r, 25.0)]
        times, temps = [0.0], [25.0]
        for dur, t_end in legs:
            times.append(times[-1] + dur)
            temps.append(t_end)
    elif plan == "soaks":
        levels = list(np.arange(-40.0, 85.0, 15.0)) + [85.0]     # −40, −25, …, 80, 85
        r = 2.0 / 60.0
        times, temps = [0.0], [levels[0]]
        for i, lev in enumerate(levels):
            if i > 0:
                times.append(times[-1] + abs(lev - levels[i - 1]) / r)
                temps.append(lev)
            times.append(times[-1] + 40 * 60.0)
            temps.append(lev)
    else:
        raise ValueError(f"unknown plan {plan!r}: use ramps or soaks")
    return np.array(times), np.array(temps, dtype=float)


def _rk4_coefficients(z):
    """Linear RK4 step for y' = (f − y)/τ with z = h/τ: y+ = R y + c0 f(t) + cm f(t+h/2) + c1 f(t+h).

    Obtained by running one literal RK4 step on unit inputs (the step is linear in y and f)."""
    def step(y, f0, fm, f1):
        k1 = (f0 - y)
        k2 = (fm - (y + 0.5 * z * k1))
        k3 = (fm - (y + 0.5 * z * k2))
        k4 = (f1 - (y + z * k3))
        return y + z / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return step(1, 0, 0, 0), step(0, 1, 0, 0), step(0, 0, 1, 0), step(0, 0, 0, 1)


def lagged_temperature(t_s, air, lag_s, min_substeps=10, chunk=50_000):
    """Resonator temperature at the sample times t_s (uniform, step t_s[1]−t_s[0]).

    ``air(t)`` returns the air temperature at any times. RK4 with at least ``min_substeps`` steps per
    sample (and h ≤ τ/20); T_r(0) = air(0)."""
    t_s = np.asarray(t_s, dtype=float)
    if lag_s < 0 or lag_s > LAG_MAX_S:
        raise ValueError(f"lag must lie in [0, {LAG_MAX_S:g}] s")
    if lag_s == 0:
        return air(t_s)
    dt = t_s[1] - t_s[0]
    m = max(min_substeps, int(math.ceil(20.0 * dt / lag_s)))
    h = dt / m
    r, c0, cm, c1 = _rk4_coefficients(h / lag_s)
    out = np.empty_like(t_s)
    y = float(air(t_s[:1])[0])
    out[0] = y
    n = len(t_s)
    i = 0
    while i < n - 1:
        j = min(n - 1, i + chunk)
        # half-step grid from sample i to sample j
        k = np.arange(2 * m * (j - i) + 1)
        g = air(t_s[i] + 0.5 * h * k)
        u = c0 * g[0:-1:2] + cm * g[1::2] + c1 * g[2::2]
        w, _ = signal.lfilter([1.0], [1.0, -r], u, zi=[r * y])
        out[i + 1:j + 1] = w[m - 1::m]
        y = float(w[-1])
        i = j
    return out


def turntable(n):
    """theta_deg and table_rate_dps for n samples (plateaus of 15 s, θ outer, rate inner)."""
    per = int(round(PLATEAU_S * FS_HZ))
    idx = np.arange(n) // per
    n_combo = len(THETAS_DEG) * len(RATES_DPS)
    combo = idx % n_combo
    theta = np.asarray(THETAS_DEG)[combo // len(RATES_DPS)]
    rate = np.asarray(RATES_DPS)[combo % len(RATES_DPS)]
    return theta, rate


def _flicker(rng, n, sigma):
    spec = rng.standard_normal(n // 2 + 1) + 1j * rng.standard_normal(n // 2 + 1)
    f = np.fft.rfftfreq(n, DT_S)
    spec[0] = 0.0
    spec[1:] /= np.sqrt(f[1:])
    x = np.fft.irfft(spec, n)
    return x * (sigma / x.std())


# ----------------------------------------------------------------------------- log


def make_log(laws="poly", lag_s=0.0, plan="ramps", ramp_c_per_min=1.0, knee_step_deg=2.0, seed=0,
             latitude_deg=50.45, *, knee_width_c=KNEE_WIDTH_C, arrhenius_ev=ARRHENIUS_EV,
             noise_scale=1.0, flicker_sigma=0.0):
    """Synthesize one thermal-chamber log.

    Returns (columns, truth): columns holds numpy arrays time_s, theta_deg, table_rate_dps,
    temperature_c, z_x, z_y; truth holds the laws, θ_B(T) and θ_MK(T) on −40…85 °C every 0.5 °C,
    the resonator temperature range, the settings, and (arrays, not written to truth.json) the
    resonator and air temperatures at every sample under "resonator_temperature_c" and
    "air_temperature_c"."""
    law = laws if isinstance(laws, Laws) else Laws(laws, knee_step_deg, knee_width_c, arrhenius_ev)
    knots_t, knots_temp = plan_knots(plan, ramp_c_per_min)
    air = lambda t: np.interp(t, knots_t, knots_temp)
    n = int(math.floor(knots_t[-1] / DT_S + 1e-9))   # samples on [0, end): whole plateaus
    t = np.arange(n) * DT_S
    t_air = air(t)
    t_res = lagged_temperature(t, air, float(lag_s))
    theta, rate = turntable(n)
    omega_e = EARTH_RATE_DPS * math.sin(math.radians(latitude_deg))
    p = law.params(t_res)
    z_x, z_y = outputs(p, theta, rate + omega_e)

    rng = np.random.default_rng(seed)
    e = rng.standard_normal((2, n))
    e_t = rng.standard_normal(n)
    s = float(noise_scale)
    z_x = z_x + s * SIGMA_X * e[0]
    z_y = z_y + s * SIGMA_Y * (RHO_XY * e[0] + math.sqrt(1.0 - RHO_XY ** 2) * e[1])
    temp_log = t_air + s * SIGMA_T_SENSOR_C * e_t
    if flicker_sigma > 0:
        z_x = z_x + s * _flicker(rng, n, flicker_sigma)
        z_y = z_y + s * _flicker(rng, n, flicker_sigma)

    grid = np.round(np.arange(-40.0, 85.0 + 1e-9, 0.5), 1)
    pg = law.params(grid)
    truth = {
        "generator": "data_synth.chamber2",
        "laws": law.describe(),
        "temperature_grid_c": grid.tolist(),
        "theta_b_deg": theta_b_deg(pg).tolist(),
        "theta_mk_deg": theta_mk_deg(pg).tolist(),
        "parameters_on_grid": {k: np.asarray(v, float).tolist() for k, v in pg.items()},
        "products_on_grid": {k: np.asarray(v, float).tolist() for k, v in products(pg).items()},
        "resonator_temperature_range_c": [float(t_res.min()), float(t_res.max())],
        "air_temperature_range_c": [float(t_air.min()), float(t_air.max())],
        "lag_s": float(lag_s),
        "lag_equation": "tau dT_r/dt = T_air - T_r, T_r(0) = T_air(0); RK4 on a grid >= 10x finer than 20 Hz",
        "plan": plan,
        "ramp_c_per_min": float(ramp_c_per_min) if plan == "ramps" else 2.0,
        "plan_knots_s": knots_t.tolist(),
        "plan_knots_c": knots_temp.tolist(),
        "seed": int(seed),
        "latitude_deg": float(latitude_deg),
        "earth_rate_dph": EARTH_RATE_DPH,
        "earth_rate_vertical_dps": omega_e,
        "rate_convention": "Omega = table_rate_dps + Omega_E*sin(latitude); X reads -Omega, Y reads +Omega",
        "theta_convention": "theta_deg: electrical wave angle, mechanical degrees from X_in (Y_in = 45)",
        "sample_rate_hz": FS_HZ,
        "plateau_s": PLATEAU_S,
        "thetas_deg": list(THETAS_DEG),
        "table_rates_dps": list(RATES_DPS),
        "noise": {"sigma_x": SIGMA_X * s, "sigma_y": SIGMA_Y * s, "rho_xy": RHO_XY,
                  "temperature_sensor_sigma_c": SIGMA_T_SENSOR_C * s,
                  "flicker_sigma": float(flicker_sigma) * s},
        "logged_temperature": "chamber air temperature + white sensor noise (resonator not logged)",
        "rows": int(n),
        "resonator_temperature_c": t_res,
        "air_temperature_c": t_air,
    }
    cols = {"time_s": t, "theta_deg": theta, "table_rate_dps": rate, "temperature_c": temp_log,
            "z_x": z_x, "z_y": z_y}
    return cols, truth


HEADER = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")


def write_log(out_dir, columns, truth):
    os.makedirs(out_dir, exist_ok=True)
    data = np.column_stack([columns[c] for c in HEADER])
    with open(os.path.join(out_dir, "log.csv"), "w", encoding="utf-8", newline="\n") as fh:
        fh.write(",".join(HEADER) + "\n")
        np.savetxt(fh, data, fmt=["%.3f", "%.10g", "%.10g", "%.6f", "%.15g", "%.15g"], delimiter=",")
    doc = {k: v for k, v in truth.items() if not isinstance(v, np.ndarray)}
    with open(os.path.join(out_dir, "truth.json"), "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")


# ----------------------------------------------------------------------------- self-check


def _ls_products(cols, truth, sel, latitude_deg):
    """Per-plateau means then least squares of the §5 regressors: returns fitted products."""
    th, rt = cols["theta_deg"][sel], cols["table_rate_dps"][sel]
    zx, zy = cols["z_x"][sel], cols["z_y"][sel]
    key = th * 1000.0 + rt
    edges = np.flatnonzero(np.diff(key) != 0) + 1
    starts = np.r_[0, edges]
    counts = np.diff(np.r_[starts, len(key)])
    mth, mrt = th[starts], rt[starts]
    mzx = np.add.reduceat(zx, starts) / counts
    mzy = np.add.reduceat(zy, starts) / counts
    om = mrt + EARTH_RATE_DPS * math.sin(math.radians(latitude_deg))
    c2, s2 = np.cos(2 * np.radians(mth)), np.sin(2 * np.radians(mth))
    ax = np.column_stack([-2 * om * s2, c2, s2])
    ay = np.column_stack([2 * om * c2, s2, c2])
    bx = np.linalg.lstsq(ax, mzx, rcond=None)[0]
    by = np.linalg.lstsq(ay, mzy, rcond=None)[0]
    return {"k_D_y": bx[0], "D_x_d_xx": bx[1], "D_y_d_xy": bx[2],
            "k_D_x": by[0], "D_y_d_yy": by[1], "D_x_d_xy": by[2]}, len(starts)


def _self_check(verbose=True):
    """Run the self-checks; returns a dict of results and raises AssertionError on failure."""
    res = {}
    say = print if verbose else (lambda *a, **k: None)

    # 0. nominal device reproduces the §7 targets
    p0 = {k: np.float64(v) for k, v in NOMINAL.items()}
    mk_x, mk_y = scale_factors(p0, 0.0)
    th0 = 0.5 * math.degrees(math.atan(-p0["D_x"] * p0["d_xy"] / (p0["D_y"] * p0["d_yy"])))
    got = (float(theta_mk_deg(p0)), float(theta_b_deg(p0)), th0, float(mk_y) * math.pi / 180,
           float(biases(p0, 0.0)[1]))
    want = (TARGET_THETA_MK_DEG, TARGET_THETA_B_DEG, TARGET_THETA0_DEG, TARGET_MKY0_PER_DPS, TARGET_BY0)
    err = max(abs(g - w) / abs(w) for g, w in zip(got, want))
    assert err < 1e-12, (got, want)
    res["nominal_targets_rel_err"] = err
    say(f"[ok] nominal 25 C device reproduces the 5 section-7 targets (max rel err {err:.1e}); "
        + ", ".join(f"{k}={v:.6g}" for k, v in NOMINAL.items()))

    # 1a. RK4 integrator vs analytic response to a long steady ramp (check only)
    tau, rate = 300.0, -1.0 / 60.0
    t = np.arange(0, 12 * tau + DT_S / 2, DT_S)
    tr = lagged_temperature(t, lambda x: 25.0 + rate * x, tau)
    exact = 25.0 + rate * t - rate * tau * (1 - np.exp(-t / tau))
    e1 = float(np.max(np.abs(tr - exact)))
    lag_end = float((25.0 + rate * t[-1]) - tr[-1])
    assert e1 < 1e-9 and abs(lag_end - rate * tau) < 1e-4 * abs(rate * tau), (e1, lag_end)
    res["rk4_max_abs_err_c"] = e1
    say(f"[ok] lag: steady ramp {rate*60:+.1f} C/min, tau={tau:g} s: T_air - T_r after 12 tau = "
        f"{lag_end:+.6f} C vs tau*rate = {rate*tau:+.6f} C; RK4 max |err| {e1:.1e} C")

    # 1b. the same through make_log: first cooling ramp of "ramps", tau = 600 s, 1 C/min
    cols, tru = make_log("poly", lag_s=600.0, plan="ramps", noise_scale=0.0)
    kt, _ = plan_knots("ramps", 1.0)
    i_end = int(round(kt[2] / DT_S))
    lag_gen = float(tru["air_temperature_c"][i_end] - tru["resonator_temperature_c"][i_end])
    want = -1.0 / 60.0 * 600.0 * (1 - math.exp(-(kt[2] - kt[1]) / 600.0))
    assert abs(lag_gen - want) < 1e-6, (lag_gen, want)
    assert tru["resonator_temperature_c"][0] == tru["air_temperature_c"][0]
    res["ramps_lag_at_end_of_cooling_c"] = lag_gen
    say(f"[ok] lag in make_log (ramps, tau=600 s): T_air - T_r at end of first cooling ramp (6.5 tau) = "
        f"{lag_gen:+.6f} C (tau*rate = -10 C); T_r(0) = T_air(0); T_r range "
        f"{tru['resonator_temperature_range_c'][0]:.3f}..{tru['resonator_temperature_range_c'][1]:.3f} C")

    # 2. zero noise, no lag: per-plateau least squares at soak temperatures recovers the products
    worst = 0.0
    for lawname in ("poly", "arrhenius", "knee"):
        law = Laws(lawname)
        cols, tru = make_log(law, lag_s=0.0, plan="soaks", noise_scale=0.0)
        kt, ktemp = plan_knots("soaks")
        for lev_i in (0, 4, 9):               # −40, 20, 85 °C soaks
            a, b = kt[2 * lev_i], kt[2 * lev_i + 1]
            sel = (cols["time_s"] >= a) & (cols["time_s"] < b - 1e-9)
            tlev = ktemp[2 * lev_i]
            fit, nplat = _ls_products(cols, tru, sel, 50.45)
            true = products({k: np.float64(v) for k, v in law.params(np.array(tlev)).items()})
            rel = max(abs(fit[k] - true[k]) / abs(true[k]) for k in true)
            worst = max(worst, rel)
            assert rel < 1e-9, (lawname, tlev, fit, true)
    res["ls_products_max_rel_err"] = worst
    say(f"[ok] zero-noise per-plateau LS at the -40/20/85 C soaks (18 theta x rate groups, Earth rate in "
        f"the regressor) recovers the six products, all three laws: max rel err {worst:.1e}")

    # 3. θ_B nulls the differential bias, θ_MK equalises the scale factors
    tg = np.arange(-40.0, 85.01, 0.5)
    worst_b = worst_mk = 0.0
    for lawname in ("poly", "arrhenius", "knee"):
        law = Laws(lawname)
        pg = law.params(tg)
        thb = theta_b_deg(pg)
        bx, by = biases(pg, thb)
        mx, my = scale_factors(pg, thb)
        diffb = np.abs((by - bx) / (mx + my))
        # eq. 20 from four biases agrees
        bx0, by0 = biases(pg, 0.0)
        bx45, by45 = biases(pg, 45.0)
        thb20 = 0.5 * np.degrees(np.arctan((bx0 - by0) / (by45 - bx45)))
        assert np.max(np.abs(thb20 - thb)) < 1e-10
        thm = theta_mk_deg(pg)
        mx2, my2 = scale_factors(pg, thm)
        worst_b = max(worst_b, float(np.max(diffb)))
        worst_mk = max(worst_mk, float(np.max(np.abs(mx2 - my2) / np.abs(mx2))))
        res[f"{lawname}_theta_b_range_deg"] = (float(thb.min()), float(thb.max()))
        res[f"{lawname}_theta_mk_range_deg"] = (float(thm.min()), float(thm.max()))
    assert worst_b < 1e-12 and worst_mk < 1e-12, (worst_b, worst_mk)
    res["diff_bias_at_theta_b_max_rad_s"] = worst_b
    say(f"[ok] at theta_B(T) (-40..85 C, 3 laws) |(B_y - B_x)/(MK_x + MK_y)| <= {worst_b:.1e} rad/s; "
        f"eq. 20 gives the same theta_B; at theta_MK |MK_x - MK_y|/MK <= {worst_mk:.1e}")
    for lawname in ("poly", "arrhenius", "knee"):
        lo, hi = res[f"{lawname}_theta_b_range_deg"]
        lo2, hi2 = res[f"{lawname}_theta_mk_range_deg"]
        say(f"     {lawname:9s}: theta_B {lo:.4f}..{hi:.4f} deg (span {hi-lo:.4f}), "
            f"theta_MK {lo2:.4f}..{hi2:.4f} deg (span {hi2-lo2:.4f})")

    # 4. knee step equals the requested step
    worst_k = 0.0
    for step in (0.2, 1.0, 2.0, -0.5):
        for w in (2.0, 4.0, 8.0):
            law = Laws("knee", knee_step_deg=step, knee_width_c=w)
            pr = np.array([KNEE_T_C - 5 * w, KNEE_T_C + 5 * w])
            dev = truth_theta_b(pr, law) - truth_theta_b(pr, Laws("poly"))
            worst_k = max(worst_k, abs((dev[0] - dev[1]) - step))
    assert worst_k < 1e-10, worst_k
    law = Laws("knee")
    far = np.array([-40.0, KNEE_T_C - 3 * KNEE_WIDTH_C, KNEE_T_C - 5 * KNEE_WIDTH_C, 25.0, 85.0])
    dev = truth_theta_b(far, law) - truth_theta_b(far, Laws("poly"))
    res["knee_step_max_abs_err_deg"] = worst_k
    res["knee_default_amplitude"] = law.knee_amplitude
    say(f"[ok] knee: theta_B step across the knee (T_k -/+ 5w) vs poly equals the request for steps "
        f"0.2/1/2/-0.5 deg, widths 2/4/8 C: max |err| {worst_k:.1e} deg; default a = {law.knee_amplitude:.6f}; "
        f"deviation from poly at -40, -12, -20, 25, 85 C: " + ", ".join(f"{d:.4f}" for d in dev))
    return res


# ----------------------------------------------------------------------------- CLI


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m data_synth.chamber2",
                                 description="Independent thermal-chamber log generator (see module doc).")
    ap.add_argument("--laws", default="poly", choices=("poly", "arrhenius", "knee"))
    ap.add_argument("--lag-s", type=float, default=0.0, help="resonator thermal lag tau, 0..1200 s")
    ap.add_argument("--plan", default="ramps", choices=("ramps", "soaks"))
    ap.add_argument("--ramp-c-per-min", type=float, default=1.0, help="ramp rate of the ramps plan")
    ap.add_argument("--knee-step-deg", type=float, default=2.0, help="theta_B step across the knee")
    ap.add_argument("--knee-width-c", type=float, default=KNEE_WIDTH_C)
    ap.add_argument("--arrhenius-ev", type=float, nargs=3, default=list(ARRHENIUS_EV),
                    metavar=("E_XX", "E_YY", "E_XY"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--latitude-deg", type=float, default=50.45)
    ap.add_argument("--noise-scale", type=float, default=1.0, help="0 switches all noise off")
    ap.add_argument("--flicker-sigma", type=float, default=0.0, help="1/f noise std per channel (output)")
    ap.add_argument("--out", help="output folder for log.csv and truth.json")
    ap.add_argument("--self-check", action="store_true", help="run the self-checks and exit")
    a = ap.parse_args(argv)
    if a.self_check:
        _self_check()
        print("self-check passed")
        return 0
    if not a.out:
        ap.error("--out is required")
    cols, truth = make_log(a.laws, a.lag_s, a.plan, a.ramp_c_per_min, a.knee_step_deg, a.seed,
                           a.latitude_deg, knee_width_c=a.knee_width_c, arrhenius_ev=a.arrhenius_ev,
                           noise_scale=a.noise_scale, flicker_sigma=a.flicker_sigma)
    write_log(a.out, cols, truth)
    size = os.path.getsize(os.path.join(a.out, "log.csv"))
    print(f"wrote {a.out}/log.csv ({truth['rows']} rows, {size/1e6:.1f} MB) and truth.json; "
          f"T_r {truth['resonator_temperature_range_c'][0]:.2f}..{truth['resonator_temperature_range_c'][1]:.2f} C")
    return 0


if __name__ == "__main__":
    sys.exit(main())

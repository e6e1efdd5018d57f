"""Independent thermal-chamber log generator (third generator, "chamber3").

Written only from ``docs/physics.md`` and the "Log schemas" section of
``docs/cli.md``; it shares no code and no numerical choices with the fitting
code of ``gyroid``.  numpy and scipy only.

Device, units, signs (docs/physics.md §3, §5, §6, §11)
-------------------------------------------------------
* Wave angle ``theta_deg``: mechanical (circumferential) degrees from X_in, the
  electrical angle the loops hold; every formula uses the phase 2*theta.
* Parameters in SI: k dimensionless (gyroid's k = 2 x Bryan factor), D_x, D_y in
  output/(rad/s), d_xx, d_yy, d_xy in 1/s.
* Measurement model, seed eqs. (12)-(13) as physics.md §3 states them
  (Omega in rad/s, right-handed about the sensitive axis; X reads -Omega, Y reads
  +Omega)::

      z_x = -2 k D_y sin(2 theta) Omega + D_x d_xx cos(2 theta) + D_y d_xy sin(2 theta)
      z_y = +2 k D_x cos(2 theta) Omega + D_y d_yy sin(2 theta) + D_x d_xy cos(2 theta)

* Rate: Omega = table_rate_dps + Omega_E sin(phi), in deg/s, then converted to
  rad/s (pi/180).  Omega_E = 15.041067 deg/h (sidereal, §6), phi = 50.45 deg (the
  seed's lab in Kyiv), so the vertical Earth component 0.0032229 deg/s is ADDED
  to the table rate (the §6/§11 convention: "Ω = table rate + Ω_E sin φ").  The
  logged ``table_rate_dps`` is the table rate alone (cli.md: "without the Earth
  rate").
* Derived angles (§4, §11), all gauge invariant (computed from the products):
  theta_MK = 1/2 atan2(kD_x, kD_y) [deg];
  theta_B  = 1/2 arctan( D_x(d_xx - d_xy) / (D_y(d_yy - d_xy)) ) [deg], the
  principal value in (-45, 45) deg (seed eq. 14 as corrected in §10 item 10).

Nominal device at 25 C (§7 "paper preset": five targets + gauge k = 0.6)
------------------------------------------------------------------------
Targets: theta_MK = 24.078 deg, theta_B = 28.075 deg, theta_0 = -4.182 deg,
MK_y(0) = 0.0164 output/(deg/s), B_y(0) = 0.186 output; gauge k = 0.6.
Derivation (closed form, in this order):

1. MK_y(0) = 2 k D_x (pi/180) per deg/s  =>  D_x = 0.0164 / (2 k pi/180).
2. tan 2theta_MK = D_x/D_y (eq. 14)      =>  D_y = D_x / tan(2 theta_MK).
3. B_y(0) = D_x d_xy (eq. 13)            =>  d_xy = 0.186 / D_x.
4. tan 2theta_0 = -D_x d_xy/(D_y d_yy)   =>  d_yy = -D_x d_xy / (D_y tan 2theta_0).
5. tan 2theta_B = D_x(d_xx-d_xy)/(D_y(d_yy-d_xy))
                                         =>  d_xx = d_xy + tan(2theta_B) D_y (d_yy-d_xy)/D_x.

Result (see NOMINAL_25C): k = 0.6, D_x = 0.783042, D_y = 0.701203 output/(rad/s),
d_xx = 2.32921, d_yy = 1.80417, d_xy = 0.237535 1/s; as a check
B_x(0) = D_x d_xx = 1.8239, the value §7 quotes (1.824).

Temperature laws (all six parameters evaluated at the RESONATOR temperature)
---------------------------------------------------------------------------
Let dT = T - 25 C.

* "poly": p(T) = p_25 * (1 + c1 dT + c2 dT^2 + c3 dT^3), coefficients POLY_COEFFS:

      k    : c1 = -4.0e-5,  c2 = -2.0e-7,  c3 = 0       (temperature coefficient of k)
      D_x  : c1 = -3.0e-4,  c2 = +1.0e-6,  c3 = 0
      D_y  : c1 = -2.2e-4,  c2 = -5.0e-7,  c3 = 0
      d_xx : c1 = +4.0e-3,  c2 = +2.0e-5,  c3 = +1.0e-7
      d_yy : c1 = +3.0e-3,  c2 = +1.5e-5,  c3 = 0
      d_xy : c1 = +6.0e-3,  c2 = -1.0e-5,  c3 = 0

* "arrhenius": k, D_x, D_y follow the "poly" laws above; the damping terms follow
  d(T) = d_25 exp(E/k_B (1/T_K - 1/298.15)), T_K = T + 273.15,
  k_B = 8.617333262e-5 eV/K, with ARRHENIUS_EV = {d_xx: 0.030, d_yy: 0.045,
  d_xy: 0.060} eV (damping rises on cooling).  theta_B(T) swings by 3.66 deg
  (25.77 .. 29.43 deg) over -40..85 C; the self-check asserts 2..6 deg.  Only the
  differences of the E's move theta_B (a common E cancels in the ratio).
* "knee": the "poly" laws, plus an ADDITIVE tanh knee in d_xx and d_xy:
  d(T) = d_poly(T) + delta * 0.5 (1 + tanh((T - T_k)/w)), T_k = 0 C,
  w in {2.5, 5} C, delta_xy = KNEE_XY_RATIO * delta_xx with KNEE_XY_RATIO = 0.5.
  The theta_B step is DEFINED as the jump between the two asymptotic branches at
  the knee centre:  step = theta_B(T_k; d_poly + delta) - theta_B(T_k; d_poly)
  (independent of w).  delta_xx is solved with scipy.optimize.brentq so that the
  step equals the asked value (0.5, 1 or 2 deg, theta_B rising on warming):
  delta_xx = 0.062820, 0.126216, 0.254921 1/s.  Because the branches are not
  parallel, the knee's own effect far above T_k is slightly smaller (e.g. 1.91 deg
  at T_k + 6w for 2 deg, w 2.5).  Above the knee the device differs from the
  nominal one (theta_B(25 C) = 29.93 deg for a 2 deg knee); below it, it is "poly".
  theta_B ranges over -40..85 C: poly 26.82..29.25 deg; theta_MK (D_x/D_y only,
  identical for every law) 24.063..24.239 deg.

The returned truth callables theta_b(T_c), theta_mk(T_c) evaluate exactly these
laws (resonator temperature in C -> degrees).

Chamber programmes (air temperature, piecewise linear, minutes)
---------------------------------------------------------------
* "ramps":  hold -40 C 30 min; heat to 85 C at 1.5 C/min (83.33 min); hold 30 min;
  cool to -40 C at 0.75 C/min (166.67 min); hold 30 min.  340 min, 510 000 rows.
* "steps":  soaks at -40, -27.5, ..., 85 and back down to -40 (21 soaks, the 85 C
  soak once), 45 min each, 3 C/min between soaks (4.167 min per 12.5 C).
  1028.3 min, 1 542 500 rows.
* "cycles": two full cycles -40 -> 85 -> -40 at 2 C/min (62.5 min per leg), with
  a 20 min hold at every end of the range (-40, 85, -40, 85, -40: 5 holds).
  350 min, 525 000 rows.
* ("hold", T_c, duration_s): isothermal, used by the self-check.

Thermal lag (resonator temperature)
-----------------------------------
tau dT_r/dt = T_air - T_r, T_r(0) = T_air(0), tau in {0, 5, 12, 20} min (tau = 0:
T_r = T_air).  Integrated EXACTLY: on a segment T_air = a + b s (s = t - t_0),

    T_r(t) = a + b (s - tau) + (T_r(t_0) - a + b tau) exp(-s/tau),

chained segment by segment (values at breakpoints by recursion, samples
vectorised).  The self-check compares with scipy solve_ivp (DOP853, rtol 1e-10).

Turntable, sampling, noise
--------------------------
* 25 Hz, time_s = i/25 from 0; plateaus of 12 s (300 samples), instantaneous
  changes.  Plateau j has theta = THETAS[(j // 4) % 8], rate = RATES[j % 4],
  THETAS = 0, 22.5, ..., 157.5 deg (outer loop), RATES = +50, -50, +150, -150 deg/s
  (inner loop), repeated for the whole run (a 384 s cycle; the last plateau may be
  cut by the end of the programme).
* z noise: white Gaussian, sigma_x = 3e-4, sigma_y = 2.5e-4 output units per sample,
  correlation 0.3 (Cholesky of the 2x2 covariance applied to standard normals).
* Logged temperature_c = chamber AIR temperature + white N(0, 0.015 C) per sample
  (the resonator temperature is not logged; cli.md calls the column "device
  temperature", here it is the chamber sensor by design).
* All randomness from numpy.random.default_rng(seed): first an (n, 2) standard
  normal array for z, then n standard normals for the temperature sensor.

Interface
---------
CASES: name -> keyword arguments of ``chamber_log`` (plan, law, lag_min,
knee_step_deg, knee_width_c).  ``case_log(name, seed)`` returns
(columns, theta_b, theta_mk, lag_s); columns keys: time_s, theta_deg,
table_rate_dps, temperature_c, z_x, z_y (float64).  ``write_csv(path, columns)``.
``self_check()`` / ``python -m data_synth.chamber3``.
"""
from __future__ import annotations

import functools
import math
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

# --------------------------------------------------------------------------- constants
FS_HZ = 25.0
PLATEAU_S = 12.0
THETAS_DEG = np.array([0.0, 22.5, 45.0, 67.5, 90.0, 112.5, 135.0, 157.5])
RATES_DPS = np.array([50.0, -50.0, 150.0, -150.0])
EARTH_RATE_DPH = 15.041067
LATITUDE_DEG = 50.45
EARTH_VERTICAL_DPS = EARTH_RATE_DPH / 3600.0 * math.sin(math.radians(LATITUDE_DEG))
SIGMA_ZX = 3e-4
SIGMA_ZY = 2.5e-4
RHO_Z = 0.3
SIGMA_T_C = 0.015
K_B_EV = 8.617333262e-5
T_REF_K = 298.15
T_REF_C = 25.0
COLUMNS = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")
PARAMS = ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy")

# --------------------------------------------------------------------------- nominal device
TARGETS = dict(theta_mk_deg=24.078, theta_b_deg=28.075, theta0_deg=-4.182,
               mk_y0_per_dps=0.0164, b_y0=0.186, k=0.6)


def _nominal_from_targets(t=TARGETS):
    """The five paper-preset targets + gauge k -> the six SI parameters (docstring)."""
    k = t["k"]
    d_x = t["mk_y0_per_dps"] / (2.0 * k * math.pi / 180.0)
    d_y = d_x / math.tan(math.radians(2.0 * t["theta_mk_deg"]))
    dxy = t["b_y0"] / d_x
    dyy = -d_x * dxy / (d_y * math.tan(math.radians(2.0 * t["theta0_deg"])))
    dxx = dxy + math.tan(math.radians(2.0 * t["theta_b_deg"])) * d_y * (dyy - dxy) / d_x
    return dict(k=k, D_x=d_x, D_y=d_y, d_xx=dxx, d_yy=dyy, d_xy=dxy)


NOMINAL_25C = _nominal_from_targets()

# --------------------------------------------------------------------------- laws
POLY_COEFFS = {  # relative coefficients (c1, c2, c3) in dT = T - 25 C
    "k": (-4.0e-5, -2.0e-7, 0.0),
    "D_x": (-3.0e-4, 1.0e-6, 0.0),
    "D_y": (-2.2e-4, -5.0e-7, 0.0),
    "d_xx": (4.0e-3, 2.0e-5, 1.0e-7),
    "d_yy": (3.0e-3, 1.5e-5, 0.0),
    "d_xy": (6.0e-3, -1.0e-5, 0.0),
}
ARRHENIUS_EV = {"d_xx": 0.030, "d_yy": 0.045, "d_xy": 0.060}
KNEE_T_C = 0.0
KNEE_XY_RATIO = 0.5


def _poly(name, t_c):
    c1, c2, c3 = POLY_COEFFS[name]
    dt = np.asarray(t_c, dtype=float) - T_REF_C
    return NOMINAL_25C[name] * (1.0 + dt * (c1 + dt * (c2 + dt * c3)))


def _arrhenius(name, t_c):
    tk = np.asarray(t_c, dtype=float) + 273.15
    return NOMINAL_25C[name] * np.exp(ARRHENIUS_EV[name] / K_B_EV * (1.0 / tk - 1.0 / T_REF_K))


def _theta_b_from(p):
    num = p["D_x"] * (p["d_xx"] - p["d_xy"])
    den = p["D_y"] * (p["d_yy"] - p["d_xy"])
    return np.degrees(0.5 * np.arctan(num / den))


def _theta_mk_from(p):
    return np.degrees(0.5 * np.arctan2(p["k"] * p["D_x"], p["k"] * p["D_y"]))


@functools.lru_cache(maxsize=None)
def knee_delta(step_deg):
    """delta_xx (1/s) such that theta_B(T_k; d_poly+delta) - theta_B(T_k; d_poly) = step."""
    base = {n: float(_poly(n, KNEE_T_C)) for n in PARAMS}
    tb0 = float(_theta_b_from(base))

    def f(dxx):
        p = dict(base)
        p["d_xx"] = base["d_xx"] + dxx
        p["d_xy"] = base["d_xy"] + KNEE_XY_RATIO * dxx
        return float(_theta_b_from(p)) - tb0 - step_deg

    if step_deg == 0:
        return 0.0
    sign = 1.0 if step_deg > 0 else -1.0   # f(0) = -step; widen the bracket until f changes sign
    edge = 0.05 * sign
    while f(edge) * f(0.0) > 0:
        edge *= 2.0
        if abs(edge) > 0.5 * base["d_xx"]:
            raise ValueError(f"knee step {step_deg} deg not reachable")
    lo, hi = sorted((0.0, edge))
    return brentq(f, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)


def params_at(t_c, law="poly", knee_step_deg=None, knee_width_c=None):
    """The six SI parameters at resonator temperature t_c (C), as arrays."""
    t_c = np.asarray(t_c, dtype=float)
    p = {n: _poly(n, t_c) for n in PARAMS}
    if law == "poly":
        pass
    elif law == "arrhenius":
        for n in ("d_xx", "d_yy", "d_xy"):
            p[n] = _arrhenius(n, t_c)
    elif law == "knee":
        delta = knee_delta(float(knee_step_deg))
        s = 0.5 * (1.0 + np.tanh((t_c - KNEE_T_C) / float(knee_width_c)))
        p["d_xx"] = p["d_xx"] + delta * s
        p["d_xy"] = p["d_xy"] + KNEE_XY_RATIO * delta * s
    else:
        raise ValueError(f"unknown law {law!r}")
    return p


def truth_callables(law="poly", knee_step_deg=None, knee_width_c=None):
    def theta_b(t_c):
        return _theta_b_from(params_at(t_c, law, knee_step_deg, knee_width_c))

    def theta_mk(t_c):
        return _theta_mk_from(params_at(t_c, law, knee_step_deg, knee_width_c))

    return theta_b, theta_mk


# --------------------------------------------------------------------------- plans and lag
def plan_breakpoints(plan):
    """Air programme as breakpoint arrays (t_s, T_c), piecewise linear between them."""
    def build(t0c, segs):  # segs: (duration_s, T_end)
        t, T = [0.0], [t0c]
        for dur, te in segs:
            t.append(t[-1] + dur)
            T.append(te)
        return np.array(t), np.array(T)

    if isinstance(plan, tuple) and plan[0] == "hold":
        return build(float(plan[1]), [(float(plan[2]), float(plan[1]))])
    if plan == "ramps":
        return build(-40.0, [(1800.0, -40.0), (125.0 / 1.5 * 60.0, 85.0), (1800.0, 85.0),
                             (125.0 / 0.75 * 60.0, -40.0), (1800.0, -40.0)])
    if plan == "steps":
        up = [-40.0 + 12.5 * j for j in range(11)]
        levels = up + up[-2::-1]
        segs = [(2700.0, levels[0])]
        for a, b in zip(levels[:-1], levels[1:]):
            segs += [(abs(b - a) / 3.0 * 60.0, b), (2700.0, b)]
        return build(levels[0], segs)
    if plan == "cycles":
        leg = 125.0 / 2.0 * 60.0
        segs = [(1200.0, -40.0)]
        for _ in range(2):
            segs += [(leg, 85.0), (1200.0, 85.0), (leg, -40.0), (1200.0, -40.0)]
        return build(-40.0, segs)
    raise ValueError(f"unknown plan {plan!r}")


def air_temperature(t, bp_t, bp_T):
    return np.interp(t, bp_t, bp_T)


def lagged_temperature(t, bp_t, bp_T, tau_s):
    """Exact first-order lag of the piecewise-linear air programme at times t."""
    t = np.asarray(t, dtype=float)
    if tau_s <= 0:
        return air_temperature(t, bp_t, bp_T)
    slopes = np.diff(bp_T) / np.diff(bp_t)
    n_seg = len(slopes)
    tr0 = np.empty(n_seg)  # resonator temperature at each segment start
    tr0[0] = bp_T[0]
    for j in range(n_seg - 1):
        s = bp_t[j + 1] - bp_t[j]
        a, b = bp_T[j], slopes[j]
        tr0[j + 1] = a + b * (s - tau_s) + (tr0[j] - a + b * tau_s) * math.exp(-s / tau_s)
    j = np.clip(np.searchsorted(bp_t, t, side="right") - 1, 0, n_seg - 1)
    s = t - bp_t[j]
    a, b = bp_T[j], slopes[j]
    return a + b * (s - tau_s) + (tr0[j] - a + b * tau_s) * np.exp(-s / tau_s)


# --------------------------------------------------------------------------- log
def turntable_columns(n):
    i = np.arange(n)
    j = i // int(round(PLATEAU_S * FS_HZ))
    theta = THETAS_DEG[(j // len(RATES_DPS)) % len(THETAS_DEG)]
    rate = RATES_DPS[j % len(RATES_DPS)]
    return i / FS_HZ, theta.astype(float), rate.astype(float)


def measurement(theta_deg, rate_dps, p):
    """Seed eqs. (12)-(13); Omega = table rate + Earth vertical, in rad/s."""
    th2 = np.radians(2.0 * theta_deg)
    c, s = np.cos(th2), np.sin(th2)
    om = np.radians(rate_dps + EARTH_VERTICAL_DPS)
    z_x = -2.0 * p["k"] * p["D_y"] * s * om + p["D_x"] * p["d_xx"] * c + p["D_y"] * p["d_xy"] * s
    z_y = 2.0 * p["k"] * p["D_x"] * c * om + p["D_y"] * p["d_yy"] * s + p["D_x"] * p["d_xy"] * c
    return z_x, z_y


def chamber_log(plan="ramps", law="poly", lag_min=0.0, knee_step_deg=None, knee_width_c=None,
                seed=0, noise=True):
    """Generate one log. Returns (columns, theta_b, theta_mk, lag_s)."""
    bp_t, bp_T = plan_breakpoints(plan)
    n = int(round(bp_t[-1] * FS_HZ))
    t, theta, rate = turntable_columns(n)
    lag_s = 60.0 * float(lag_min)
    t_air = air_temperature(t, bp_t, bp_T)
    t_res = lagged_temperature(t, bp_t, bp_T, lag_s)
    p = params_at(t_res, law, knee_step_deg, knee_width_c)
    z_x, z_y = measurement(theta, rate, p)
    t_log = t_air.copy()
    if noise:
        rng = np.random.default_rng(seed)
        e = rng.standard_normal((n, 2))
        z_x = z_x + SIGMA_ZX * e[:, 0]
        z_y = z_y + SIGMA_ZY * (RHO_Z * e[:, 0] + math.sqrt(1.0 - RHO_Z ** 2) * e[:, 1])
        t_log = t_log + SIGMA_T_C * rng.standard_normal(n)
    cols = dict(time_s=t, theta_deg=theta, table_rate_dps=rate, temperature_c=t_log,
                z_x=np.asarray(z_x, float), z_y=np.asarray(z_y, float))
    tb, tmk = truth_callables(law, knee_step_deg, knee_width_c)
    return cols, tb, tmk, lag_s


def _c(plan, law, lag, step=None, w=None):
    return dict(plan=plan, law=law, lag_min=float(lag), knee_step_deg=step, knee_width_c=w)


CASES = {
    "poly, no lag": _c("ramps", "poly", 0),
    "poly, lag 12 min": _c("ramps", "poly", 12),
    "poly, lag 20 min": _c("ramps", "poly", 20),
    "poly, steps, lag 5 min": _c("steps", "poly", 5),
    "poly, cycles, lag 12 min": _c("cycles", "poly", 12),
    "Arrhenius, lag 5 min": _c("ramps", "arrhenius", 5),
    "Arrhenius, lag 20 min": _c("ramps", "arrhenius", 20),
    "Arrhenius, steps, lag 12 min": _c("steps", "arrhenius", 12),
    "knee 0.5 deg w 2.5, lag 5 min": _c("ramps", "knee", 5, 0.5, 2.5),
    "knee 1 deg w 5, lag 12 min": _c("ramps", "knee", 12, 1.0, 5.0),
    "knee 2 deg w 2.5, lag 12 min": _c("ramps", "knee", 12, 2.0, 2.5),
    "knee 2 deg w 5, lag 20 min": _c("ramps", "knee", 20, 2.0, 5.0),
    "knee 2 deg w 2.5, steps, lag 5 min": _c("steps", "knee", 5, 2.0, 2.5),
    "knee 1 deg w 2.5, cycles, no lag": _c("cycles", "knee", 0, 1.0, 2.5),
}


def case_log(name, seed, **overrides):
    """(columns, theta_b, theta_mk, lag_s) for CASES[name]; overrides go to chamber_log."""
    kw = dict(CASES[name])
    kw.update(overrides)
    return chamber_log(seed=seed, **kw)


def write_csv(path, columns):
    fmts = dict(time_s="%.4f", theta_deg="%.4f", table_rate_dps="%.4f", temperature_c="%.6f",
                z_x="%.15g", z_y="%.15g")
    names = [c for c in COLUMNS if c in columns] + [c for c in columns if c not in COLUMNS]
    data = np.column_stack([np.asarray(columns[c], float) for c in names])
    np.savetxt(path, data, fmt=[fmts.get(c, "%.15g") for c in names], delimiter=",",
               header=",".join(names), comments="")


# --------------------------------------------------------------------------- self-check
def _products(p):
    return np.array([p["k"] * p["D_x"], p["k"] * p["D_y"], p["D_x"] * p["d_xx"],
                     p["D_y"] * p["d_yy"], p["D_x"] * p["d_xy"], p["D_y"] * p["d_xy"]])


def _fit_products(cols):
    """Plain LS of the 6 products (kD_x, kD_y, D_x d_xx, D_y d_yy, D_x d_xy, D_y d_xy)."""
    th, om = cols["theta_deg"], cols["table_rate_dps"]
    change = np.flatnonzero((np.diff(th) != 0) | (np.diff(om) != 0)) + 1
    starts = np.r_[0, change]
    counts = np.diff(np.r_[starts, th.size])
    mx = np.add.reduceat(cols["z_x"], starts) / counts
    my = np.add.reduceat(cols["z_y"], starts) / counts
    th2 = np.radians(2.0 * th[starts])
    w = np.radians(om[starts] + EARTH_VERTICAL_DPS)
    c, s = np.cos(th2), np.sin(th2)
    ax = np.column_stack([-2.0 * w * s, c, s])  # kD_y, D_x d_xx, D_y d_xy
    ay = np.column_stack([2.0 * w * c, s, c])   # kD_x, D_y d_yy, D_x d_xy
    bx, rx, *_ = np.linalg.lstsq(ax, mx, rcond=None)
    by, ry, *_ = np.linalg.lstsq(ay, my, rcond=None)
    est = np.array([by[0], bx[0], bx[1], by[1], by[2], bx[2]])

    def se(a, r, m):
        dof = m.size - a.shape[1]
        s2 = float(r[0]) / dof if r.size else 0.0
        return np.sqrt(np.diag(np.linalg.inv(a.T @ a)) * s2)

    sx, sy = se(ax, rx, mx), se(ay, ry, my)
    err = np.array([sy[0], sx[0], sx[1], sy[1], sy[2], sx[2]])
    return est, err


def self_check(verbose=True):
    out = print if verbose else (lambda *a, **k: None)
    ok = True
    t_start = time.process_time()
    grid = np.linspace(-40.0, 85.0, 2501)

    # nominal device reproduces its targets
    p0 = NOMINAL_25C
    tgt = dict(theta_mk_deg=float(_theta_mk_from(p0)), theta_b_deg=float(_theta_b_from(p0)),
               theta0_deg=math.degrees(0.5 * math.atan(-p0["D_x"] * p0["d_xy"] / (p0["D_y"] * p0["d_yy"]))),
               mk_y0_per_dps=2 * p0["k"] * p0["D_x"] * math.pi / 180, b_y0=p0["D_x"] * p0["d_xy"], k=p0["k"])
    good = all(abs(tgt[key] - TARGETS[key]) < 1e-12 for key in TARGETS)
    ok &= good
    out("nominal 25 C:", ", ".join(f"{n}={p0[n]:.6g}" for n in PARAMS),
        f"| B_x(0)=D_x d_xx={p0['D_x'] * p0['d_xx']:.5f} | targets reproduced: {good}")

    # (i) isothermal 25 C fit of the six products
    for law, kw in (("poly", {}), ("arrhenius", {}), ("knee", dict(knee_step_deg=2.0, knee_width_c=2.5))):
        truth = _products({n: float(v) for n, v in params_at(25.0, law, **kw).items()})
        cols0, *_ = chamber_log(("hold", 25.0, 768.0), law, 0.0, noise=False, **kw)
        est0, _ = _fit_products(cols0)
        rel0 = np.max(np.abs(est0 / truth - 1))
        cols1, *_ = chamber_log(("hold", 25.0, 1536.0), law, 0.0, seed=11, **kw)
        est1, err1 = _fit_products(cols1)
        zmax = np.max(np.abs(est1 - truth) / err1)
        good = rel0 < 1e-10 and zmax < 5.0
        ok &= good
        tb_fit = math.degrees(0.5 * math.atan((est1[2] - est1[4]) / (est1[3] - est1[5])))
        tmk_fit = math.degrees(0.5 * math.atan2(est1[0], est1[1]))
        out(f"(i) isothermal 25 C, law {law:9s}: noiseless max rel err {rel0:.2e}; "
            f"noisy (seed 11) max |err|/se {zmax:.2f}; fitted theta_B {tb_fit:.4f}, theta_MK {tmk_fit:.4f} "
            f"-> {'OK' if good else 'FAIL'}")

    # (ii) closed-form lag vs solve_ivp
    bp_t, bp_T = plan_breakpoints("ramps")
    tau = 12 * 60.0
    t_eval = np.linspace(0.0, bp_t[-1], 4081)
    sol = solve_ivp(lambda t, y: (np.interp(t, bp_t, bp_T) - y) / tau, (0.0, bp_t[-1]), [bp_T[0]],
                    method="DOP853", rtol=1e-10, atol=1e-10, t_eval=t_eval, max_step=20.0)
    d = np.max(np.abs(sol.y[0] - lagged_temperature(t_eval, bp_t, bp_T, tau)))
    good = sol.success and d < 1e-6
    ok &= good
    out(f"(ii) lag closed form vs solve_ivp (ramps, tau 12 min, DOP853 rtol 1e-10): "
        f"max |diff| {d:.2e} C -> {'OK' if good else 'FAIL'}")

    # (iii) knee steps
    for name, kw in CASES.items():
        if kw["law"] != "knee":
            continue
        step, w = kw["knee_step_deg"], kw["knee_width_c"]
        pb = {n: float(v) for n, v in params_at(KNEE_T_C, "poly").items()}
        pu = dict(pb)
        dl = knee_delta(step)
        pu["d_xx"] += dl
        pu["d_xy"] += KNEE_XY_RATIO * dl
        got = float(_theta_b_from(pu) - _theta_b_from(pb))
        tb, _ = truth_callables("knee", step, w)
        far = float(tb(KNEE_T_C + 6 * w) - _theta_b_from(params_at(KNEE_T_C + 6 * w, "poly")))
        good = abs(got - step) < 1e-3
        ok &= good
        out(f"(iii) {name:38s} delta_xx={dl:.6f} delta_xy={KNEE_XY_RATIO * dl:.6f} 1/s  step at T_k "
            f"{got:.6f} deg (asked {step}); knee effect at T_k+6w {far:.4f} deg -> {'OK' if good else 'FAIL'}")

    # cases
    out(f"{'case':38s} {'rows':>8s} {'theta_B range [deg]':>22s} {'swing':>6s} {'theta_MK range [deg]':>22s} lag_s")
    for name in CASES:
        cols, tb, tmk, lag_s = case_log(name, seed=0)
        n = cols["time_s"].size
        assert tuple(cols) == COLUMNS and all(v.dtype == np.float64 and v.size == n for v in cols.values())
        assert np.all(np.diff(cols["time_s"]) > 0)
        b, m = tb(grid), tmk(grid)
        sw = b.max() - b.min()
        if CASES[name]["law"] == "arrhenius" and not (2.0 <= sw <= 6.0):
            ok = False
        out(f"{name:38s} {n:8d} {b.min():10.4f} .. {b.max():8.4f} {sw:6.3f} {m.min():10.4f} .. {m.max():8.4f} {lag_s:6.0f}")
    out(f"self-check CPU {time.process_time() - t_start:.1f} s: {'PASS' if ok else 'FAIL'}")
    return ok


if __name__ == "__main__":
    sys.exit(0 if self_check() else 1)

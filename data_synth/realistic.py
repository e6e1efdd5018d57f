"""An independent, realistic turntable-log generator for scoring gyroid's fitter.

This module is deliberately independent of gyroid's code: it imports nothing from ``gyroid``
and nothing from the other ``data_synth`` modules. Everything is derived from
``docs/physics.md`` (§3 measurement equations, §4 special angles, §5 products, §6 units and
Earth rate, §11 conventions) so that a fit of its logs tests gyroid against a second
implementation of the physics, not against itself. Pure numpy, plus ``scipy.signal`` for the
exact discretisation of the settling filters and ``scipy.fft`` for the flicker noise.

Conventions
-----------
* **Wave angle** θ (``theta_deg``) in degrees, the circumferential (electrical) angle of the
  antinode from X_in; X_in = 0°, Y_in = 45°. Every formula uses the phase 2θ, so scale factors
  and biases have period 180° and flip sign under a 90° shift.
* **Rate** Ω in °/s, positive right-handed about the sensitive axis. In the differential mode
  **X reads −Ω and Y reads +Ω**: with positive products z_y rises and z_x falls with Ω.
* **Earth rate**: Ω_E = 15.041067 °/h (sidereal); its vertical component Ω_E·sin φ (positive in
  the northern hemisphere) is **added** to the table rate. The outputs see
  Ω = table rate + Ω_E sin φ; the log's ``table_rate_dps`` column is the commanded table rate
  only, without the Earth rate.
* **Products** (report units): ``k_D_x``, ``k_D_y`` in output per °/s; ``D_x_d_xx``, ``D_y_d_yy``,
  ``D_x_d_xy``, ``D_y_d_xy`` in output units. The model's constraint is
  ``D_y_d_xy = D_x_d_xy · k_D_y / k_D_x``.
* **Measurement equations** (physics.md §3, seed eqs. 12–13)::

      z_x = −MK_x Ω + B_x,  MK_x = 2 k_D_y sin 2θ,  B_x = D_x_d_xx cos 2θ + D_y_d_xy sin 2θ
      z_y = +MK_y Ω + B_y,  MK_y = 2 k_D_x cos 2θ,  B_y = D_y_d_yy sin 2θ + D_x_d_xy cos 2θ

* **Derived angles** (physics.md §4, §11), in degrees: θ_MK = ½ atan2(k_D_x, k_D_y);
  θ_B = ½ atan((D_x_d_xx − D_x_d_xy)/(D_y_d_yy − D_y_d_xy)); θ₀_y = ½ atan(−D_x_d_xy/D_y_d_yy);
  θ₀_x = ½ atan(−D_x_d_xx/D_y_d_xy). The last three are principal values in (−45°, 45°) and
  repeat every 90°. MK_d = 4 k_D_x k_D_y / √(k_D_x² + k_D_y²) (§4, eq. 15: MK_x + MK_y at θ_MK).
* **Time**: ``time_s`` = n / sample_rate_hz, continuous over the whole log. Temperature is only
  logged (a constant); no output depends on it here.

Plan and departures from the ideal model
----------------------------------------
Plateaus are the consecutive (θ, rate) pairs: for each θ of ``thetas_deg``, each rate of
``rates_dps``, each lasting ``round(dwell_s · sample_rate_hz)`` samples. Off by default:

* ``settling``: the noise-free outputs pass through a unit-DC-gain linear filter, first order
  1/(τs + 1) or second order ω_n²/(s² + 2ζω_n s + ω_n²) with ω_n = 1/(ζτ) (envelope e^(−t/τ)).
  The input is the staircase of steady values, switching at the first sample of each plateau,
  and the filter is discretised exactly (zero-order hold). After a step from a settled plateau
  the output therefore moves from the previous steady value to the new one exactly as the
  continuous step response, e.g. 1 − e^(−t/τ) at first order. If the previous transient had
  not died out it starts from where the output actually was (superposition, no jump). The log
  starts settled at the first plateau's steady value, or, with ``from_rest``, from zero output.
* ``trim_s``: the logger drops the rows with t − t_plateau_start < trim_s (the first
  ``round(trim_s · fs)`` samples) of every plateau; kept rows keep their time stamps and their
  noise (noise is generated over the full, untrimmed record).
* ``noise``: white noise per sample (std ``sigma_x``, ``sigma_y`` at the log's sample rate,
  correlation ``rho``); flicker (1/f) bias noise, one-sided PSD S(f) = h/f, given by its Allan
  deviation floor σ_A = √(2 ln 2 · h); random-walk bias b(t) with b(0) = 0 and
  Var b(t) = rw² t (increments rw·√dt per sample). Flicker and random walk are independent per
  channel. ``noise=None`` means noise-free.
* ``sf``: rate nonlinearity and asymmetry acting on the total rate Ω (table + Earth):
  Ω_eff = Ω + q Ω²/(100 °/s) + c Ω³/(100 °/s)², then × (1 + a/2) for Ω > 0, × (1 − a/2) for
  Ω < 0. Ω_eff replaces Ω in both channels.
* ``accel_dps2``: the table's finite acceleration: at each plateau the rate moves from the previous
  set point to the new one at this rate of change [°/s²] (linearly), then holds; the logged
  ``table_rate_dps`` is the commanded rate throughout. The wave angle switches at once.
* ``sign=-1``: the logged ``table_rate_dps`` is the negative of the rate the gyro saw.
* ``swap_channels=True``: the logged ``z_x`` and ``z_y`` columns are swapped.

Randomness: ``SeedSequence(seed).spawn(5)`` gives five child streams, always in this order:
white (both channels, correlated), flicker X, flicker Y, random walk X, random walk Y. Turning
one component on or off does not change the others, and a fixed seed gives bit-identical logs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.signal

__all__ = [
    "EARTH_RATE_DPS",
    "NAMES",
    "TRUTH_PAPER",
    "Noise",
    "ScaleFactor",
    "Settling",
    "derived",
    "earth_rate_dps",
    "products",
    "steady_outputs",
    "turntable_log",
]

#: Sidereal Earth rate, 15.041067 °/h, in °/s (physics.md §6).
EARTH_RATE_DPS = 15.041067 / 3600.0

#: The six products, in report order.
NAMES = ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy")


def earth_rate_dps(latitude_deg: float | None) -> float:
    """Vertical Earth-rate component Ω_E sin φ in °/s; 0 when ``latitude_deg`` is None."""
    if latitude_deg is None:
        return 0.0
    return EARTH_RATE_DPS * math.sin(math.radians(latitude_deg))


def _paper_truth() -> dict[str, float]:
    """Solve the paper's targets (physics.md §7) for the six products.

    Targets: θ_MK = 24.078°, MK_y(0) = 2 k_D_x = 0.0164 per °/s, D_x d_xx = B_x(0) = 1.824,
    θ_B = 28.075°, θ₀_y = −4.182°.

    * k_D_x = 0.0082; tan 2θ_MK = k_D_x/k_D_y gives k_D_y = k_D_x / tan 48.156°.
    * With r = k_D_y/k_D_x, a = D_x d_xy, b = D_y d_yy: tan 2θ₀_y = −a/b gives a = t₀ b with
      t₀ = −tan(2θ₀_y) = tan 8.364°; tan 2θ_B = T_B = (1.824 − a)/(b − r a) gives
      b = 1.824 / (t₀ + T_B (1 − r t₀)). Then D_y d_xy = r a (the constraint).
    """
    k_d_x = 0.0164 / 2.0
    k_d_y = k_d_x / math.tan(math.radians(2 * 24.078))
    r = k_d_y / k_d_x
    dx_dxx = 1.824
    t0 = -math.tan(math.radians(2 * -4.182))
    tb = math.tan(math.radians(2 * 28.075))
    dy_dyy = dx_dxx / (t0 + tb * (1.0 - r * t0))
    dx_dxy = t0 * dy_dyy
    return {
        "k_D_x": k_d_x,
        "k_D_y": k_d_y,
        "D_x_d_xx": dx_dxx,
        "D_y_d_yy": dy_dyy,
        "D_x_d_xy": dx_dxy,
        "D_y_d_xy": r * dx_dxy,
    }


#: Products close to the paper's device (physics.md §7), solved from its targets:
#: k_D_x = 0.0082, k_D_y ≈ 0.0073430 per °/s (D_x/D_y = tan 48.156° ≈ 1.11671);
#: D_x d_xx = 1.824, D_y d_yy ≈ 1.265180, D_x d_xy ≈ 0.186013 (so B_y(0) ≈ 0.186, as the
#: paper prints), D_y d_xy ≈ 0.166572 output. They give θ_MK = 24.078°, θ_B = 28.075°,
#: θ₀_y = −4.182°, θ₀_x ≈ −42.391°, MK_d ≈ 0.021881 per °/s, and B_x = B_y ≈ 1.1543 at θ_B
#: (physics.md §7: "1.154 from the other numbers", not the printed 1.826).
TRUTH_PAPER: dict[str, float] = _paper_truth()


@dataclass(frozen=True)
class Noise:
    """Output noise, in output units.

    sigma_x, sigma_y: white-noise std per sample at the log's sample rate; rho: their
    correlation. The defaults are close to the paper's noise record (physics.md §7:
    σ_x = 0.02579, σ_y = 0.030276 °/s, ρ = 0.6391, times MK ≈ 0.011 per °/s).
    flicker_x, flicker_y: Allan-deviation floor σ_A of a 1/f bias noise, S(f) = h/f with
    h = σ_A²/(2 ln 2). rw_x, rw_y: random-walk bias density in output/√s.
    """

    sigma_x: float = 3.0e-4
    sigma_y: float = 3.2e-4
    rho: float = 0.64
    flicker_x: float = 0.0
    flicker_y: float = 0.0
    rw_x: float = 0.0
    rw_y: float = 0.0

    def __post_init__(self):
        if not -1.0 <= self.rho <= 1.0:
            raise ValueError(f"rho must lie in [-1, 1], got {self.rho}")
        for name in ("sigma_x", "sigma_y", "flicker_x", "flicker_y", "rw_x", "rw_y"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")


@dataclass(frozen=True)
class Settling:
    """Output transient after every set-point change.

    order 1: 1/(τs + 1). order 2: ω_n²/(s² + 2ζω_n s + ω_n²) with ω_n = 1/(ζτ), so that the
    envelope of the (underdamped) step response decays as e^(−t/τ). ``from_rest``: the filter starts
    from zero state (output 0, a loop switched on with the logger) instead of settled at the first
    plateau's steady value.
    """

    tau_s: float
    order: int = 1
    zeta: float = 0.7
    from_rest: bool = False

    def __post_init__(self):
        if not self.tau_s > 0:
            raise ValueError("tau_s must be > 0")
        if self.order not in (1, 2):
            raise ValueError("order must be 1 or 2")
        if not self.zeta > 0:
            raise ValueError("zeta must be > 0")


@dataclass(frozen=True)
class ScaleFactor:
    """Rate nonlinearity/asymmetry on the total rate Ω (°/s).

    Ω_eff = Ω + quadratic·Ω²/(100 °/s) + cubic·Ω³/(100 °/s)², then × (1 + asymmetry/2) for
    Ω > 0 and × (1 − asymmetry/2) for Ω < 0. So ``quadratic`` and ``cubic`` are the fractional
    deviations at 100 °/s, and ``asymmetry`` the (positive − negative) slope difference over
    their mean.
    """

    quadratic: float = 0.0
    cubic: float = 0.0
    asymmetry: float = 0.0

    def apply(self, omega_dps):
        w = np.asarray(omega_dps, dtype=float)
        eff = w + self.quadratic * w**2 / 100.0 + self.cubic * w**3 / 100.0**2
        return eff * np.where(w > 0, 1.0 + self.asymmetry / 2, np.where(w < 0, 1.0 - self.asymmetry / 2, 1.0))


def products(truth) -> dict[str, float]:
    """The six products as floats, in the order ``NAMES``.

    A missing ``D_y_d_xy`` is filled from the constraint D_y d_xy = D_x d_xy · k_D_y/k_D_x. A
    given one is used as is (not checked), so a truth may break the constraint on purpose.
    """
    t = dict(truth)
    unknown = set(t) - set(NAMES)
    if unknown:
        raise KeyError(f"unknown product names: {sorted(unknown)}")
    if "D_y_d_xy" not in t:
        t["D_y_d_xy"] = t["D_x_d_xy"] * t["k_D_y"] / t["k_D_x"]
    missing = [n for n in NAMES if n not in t]
    if missing:
        raise KeyError(f"missing products: {missing}")
    return {n: float(t[n]) for n in NAMES}


def _half_atan_deg(num, den) -> float:
    """½·atan(num/den) in degrees, principal value in (−45°, 45°]; ±45° when den = 0."""
    if den == 0:
        return 45.0 if num >= 0 else -45.0
    return 0.5 * math.degrees(math.atan(num / den))


def derived(truth) -> dict[str, float]:
    """θ_MK, θ_B, θ₀_y, θ₀_x (degrees) and MK_d (per °/s) from the products (physics.md §4)."""
    p = products(truth)
    kx, ky = p["k_D_x"], p["k_D_y"]
    return {
        "theta_mk_deg": 0.5 * math.degrees(math.atan2(kx, ky)),
        "theta_b_deg": _half_atan_deg(p["D_x_d_xx"] - p["D_x_d_xy"], p["D_y_d_yy"] - p["D_y_d_xy"]),
        "theta0_y_deg": _half_atan_deg(-p["D_x_d_xy"], p["D_y_d_yy"]),
        "theta0_x_deg": _half_atan_deg(-p["D_x_d_xx"], p["D_y_d_xy"]),
        "mk_d": 4.0 * kx * ky / math.hypot(kx, ky),
    }


def steady_outputs(truth, theta_deg, omega_dps):
    """Noise-free steady (z_x, z_y) at wave angle θ (°) and total rate Ω (°/s, Earth included)."""
    p = products(truth)
    two = np.radians(2.0 * np.asarray(theta_deg, dtype=float))
    c, s = np.cos(two), np.sin(two)
    w = np.asarray(omega_dps, dtype=float)
    z_x = -2.0 * p["k_D_y"] * s * w + p["D_x_d_xx"] * c + p["D_y_d_xy"] * s
    z_y = 2.0 * p["k_D_x"] * c * w + p["D_y_d_yy"] * s + p["D_x_d_xy"] * c
    return z_x, z_y


def _settle(u: np.ndarray, settling: Settling, dt: float) -> np.ndarray:
    """Filter the staircase u (N, 2) through the settling filter, exact ZOH, starting settled (or from zero
    state: ``settling.from_rest``)."""
    if settling.order == 1:
        num, den = [1.0], [settling.tau_s, 1.0]
    else:
        wn = 1.0 / (settling.zeta * settling.tau_s)
        num, den = [wn**2], [1.0, 2.0 * settling.zeta * wn, wn**2]
    bd, ad, _ = scipy.signal.cont2discrete((num, den), dt, method="zoh")
    bd = np.atleast_1d(np.squeeze(bd)).astype(float)
    bd[0] = 0.0  # strictly proper: the output at a switch sample has not yet seen the new input
    u0 = 0.0 * u[0] if settling.from_rest else u[0]
    return scipy.signal.lfilter(bd, ad, u - u0, axis=0) + u0


def _flicker(n: int, fs: float, floor: float, rng: np.random.Generator) -> np.ndarray:
    """1/f noise with ADEV floor ``floor``: one-sided PSD h/f, h = floor²/(2 ln 2).

    FFT shaping over M ≥ 2n samples (padding removes the circular wrap of a periodic
    realisation); the PSD is h/f from fs/M to fs/2, zero at DC; the first n samples are kept.
    """
    h = floor**2 / (2.0 * math.log(2.0))
    m = scipy.fft.next_fast_len(2 * n, real=True)
    k = np.arange(1, m // 2 + 1)
    f = k * fs / m
    # E|X_k|² = m·fs·S(f_k)/2 for 0 < k < m/2 (numpy's unnormalised forward DFT).
    amp = np.sqrt(m * fs * (h / f) / 4.0)
    spec = np.zeros(m // 2 + 1, dtype=complex)
    spec[1:] = amp * (rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size))
    if m % 2 == 0:  # Nyquist bin is real, E X² = m·fs·S/2
        spec[-1] = math.sqrt(m * fs * (h / f[-1]) / 2.0) * rng.standard_normal()
    return scipy.fft.irfft(spec, n=m)[:n]


def _random_walk(n: int, dt: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """b[0] = 0, b[j] = density·√dt·Σ_{i<j} w_i: Var b(t) = density²·t."""
    steps = density * math.sqrt(dt) * rng.standard_normal(n - 1)
    return np.concatenate(([0.0], np.cumsum(steps)))


def turntable_log(
    truth=TRUTH_PAPER,
    *,
    seed,
    sample_rate_hz: float = 100.0,
    thetas_deg=None,
    rates_dps=(60.0, -60.0),
    dwell_s: float = 6.0,
    latitude_deg: float | None = 50.45,
    temperature_c: float = 25.0,
    noise: Noise | None = Noise(),
    settling: Settling | None = None,
    sf: ScaleFactor | None = None,
    sign: int = +1,
    swap_channels: bool = False,
    trim_s: float = 0.0,
    accel_dps2: float | None = None,
) -> dict[str, np.ndarray]:
    """A turntable log: columns time_s, theta_deg, table_rate_dps, temperature_c, z_x, z_y.

    See the module docstring for every convention and departure. ``thetas_deg`` defaults to
    0, 4.5, …, 175.5 (40 angles). ``latitude_deg=None`` adds no Earth rate.
    """
    if not sample_rate_hz > 0:
        raise ValueError("sample_rate_hz must be > 0")
    if sign not in (1, -1):
        raise ValueError("sign must be +1 or -1")
    thetas = np.arange(40) * 4.5 if thetas_deg is None else np.asarray(thetas_deg, dtype=float).ravel()
    rates = np.asarray(rates_dps, dtype=float).ravel()
    if thetas.size == 0 or rates.size == 0:
        raise ValueError("need at least one angle and one rate")
    fs = float(sample_rate_hz)
    dt = 1.0 / fs
    n_dwell = int(round(dwell_s * fs))
    if n_dwell < 1:
        raise ValueError("dwell_s is shorter than one sample")
    n_trim = int(round(trim_s * fs))
    if not 0 <= n_trim < n_dwell:
        raise ValueError("trim_s must lie in [0, dwell_s)")

    # Plateau set points, in plan order: for each θ, each rate.
    plat_theta = np.repeat(thetas, rates.size)
    plat_rate = np.tile(rates, thetas.size)
    omega = plat_rate + earth_rate_dps(latitude_deg)
    if sf is not None:
        omega = sf.apply(omega)
    zx_p, zy_p = steady_outputs(truth, plat_theta, omega)

    n_plat = plat_theta.size
    n = n_plat * n_dwell
    time_s = np.arange(n, dtype=float) / fs
    theta_col = np.repeat(plat_theta, n_dwell)
    rate_col = np.repeat(plat_rate, n_dwell)
    z = np.column_stack([np.repeat(zx_p, n_dwell), np.repeat(zy_p, n_dwell)])
    if accel_dps2 is not None:
        # the table's rate moves from the previous set point to the new one at accel_dps2, then holds; the logged
        # rate stays the commanded one
        lag = np.tile(np.arange(n_dwell) * dt, n_plat)
        prev = np.repeat(np.concatenate([plat_rate[:1], plat_rate[:-1]]), n_dwell)
        actual = prev + np.clip(rate_col - prev, -accel_dps2 * lag, accel_dps2 * lag)
        om = actual + earth_rate_dps(latitude_deg)
        zx_s, zy_s = steady_outputs(truth, theta_col, sf.apply(om) if sf is not None else om)
        z = np.column_stack([zx_s, zy_s])

    if settling is not None:
        z = _settle(z, settling, dt)

    if noise is not None:
        s_white, s_fx, s_fy, s_rx, s_ry = np.random.SeedSequence(seed).spawn(5)
        if noise.sigma_x > 0 or noise.sigma_y > 0:
            e = np.random.default_rng(s_white).standard_normal((n, 2))
            rho = noise.rho
            z[:, 0] += noise.sigma_x * e[:, 0]
            z[:, 1] += noise.sigma_y * (rho * e[:, 0] + math.sqrt(1.0 - rho * rho) * e[:, 1])
        for col, floor, ss in ((0, noise.flicker_x, s_fx), (1, noise.flicker_y, s_fy)):
            if floor > 0:
                z[:, col] += _flicker(n, fs, floor, np.random.default_rng(ss))
        for col, dens, ss in ((0, noise.rw_x, s_rx), (1, noise.rw_y, s_ry)):
            if dens > 0:
                z[:, col] += _random_walk(n, dt, dens, np.random.default_rng(ss))

    z_x, z_y = (z[:, 1], z[:, 0]) if swap_channels else (z[:, 0], z[:, 1])
    cols = {
        "time_s": time_s,
        "theta_deg": theta_col,
        "table_rate_dps": sign * rate_col,
        "temperature_c": np.full(n, float(temperature_c)),
        "z_x": z_x,
        "z_y": z_y,
    }
    if n_trim:
        keep = np.tile(np.arange(n_dwell) >= n_trim, n_plat)
        cols = {k: v[keep] for k, v in cols.items()}
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in cols.items()}

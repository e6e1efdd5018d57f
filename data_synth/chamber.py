"""An independent thermal-chamber log generator: temperature laws, thermal lag, cycling turntable.

Like ``data_synth.realistic`` (whose conventions it shares and whose helpers it reuses), this
module imports nothing from ``gyroid`` and, apart from ``data_synth.realistic``, nothing from the
other ``data_synth`` modules. Everything is written from ``docs/physics.md``. Pure numpy, plus
``scipy.signal.lfilter`` for the exact lag recursion and ``scipy.optimize.brentq`` for the knee.

Conventions
-----------
* **Units.** Temperatures in °C, times in s, ramp rates in °C/min, rates in °/s, angles in
  degrees. The *parameters* are in SI: k dimensionless, D_x, D_y in output/(rad/s), d_xx, d_yy,
  d_xy in 1/s. The six *products* are in report units (physics.md §11)::

      k_D_x = k D_x π/180,  k_D_y = k D_y π/180           [output per °/s]
      D_x_d_xx = D_x d_xx,  D_y_d_yy = D_y d_yy,
      D_x_d_xy = D_x d_xy,  D_y_d_xy = D_y d_xy           [output]

  so the constraint D_y_d_xy = D_x_d_xy · k_D_y/k_D_x holds by construction, at every T.
* **Wave angle, rate, channels, Earth rate**: exactly as ``data_synth.realistic`` (θ the
  electrical angle from X_in; X reads −Ω, Y reads +Ω; Ω = table rate + Ω_E sin φ, Ω_E =
  15.041067 °/h, φ = ``latitude_deg``, default 50.45°, None adds nothing; the
  ``table_rate_dps`` column is the commanded table rate only)::

      z_x = −MK_x Ω + B_x,  MK_x = 2 k_D_y sin 2θ,  B_x = D_x_d_xx cos 2θ + D_y_d_xy sin 2θ
      z_y = +MK_y Ω + B_y,  MK_y = 2 k_D_x cos 2θ,  B_y = D_y_d_yy sin 2θ + D_x_d_xy cos 2θ

  with every product evaluated at the *resonator* temperature T_r of that sample.
* **Derived angles** (physics.md §4, §11), per temperature: θ_MK = ½ atan2(k_D_x, k_D_y);
  θ_B = ½ atan((D_x_d_xx − D_x_d_xy)/(D_y_d_yy − D_y_d_xy)), θ₀_y, θ₀_x principal values in
  (−45°, 45°) (±45° on a zero denominator), exactly as ``realistic.derived``.
  ``differential_bias_dps`` = (B_y − B_x)/(MK_x + MK_y) in °/s, zero at θ_B.

Temperature laws
----------------
Each of the six parameters has a ``Law``; ``Laws`` holds the six and the reference T0 (default
25 °C). With ΔT = T − T0 and T_K = T + 273.15::

    p(T) = p0 · (1 + a1 ΔT + a2 ΔT² + a3 ΔT³)                            "poly"
              · exp(E_a/k_B · (1/T_K − 1/T0_K))                        "arrhenius", E_a in eV
              · (1 + s tanh((T − T_knee)/w)) / (1 + s tanh((T0 − T_knee)/w))   "knee"

k_B = 8.617333e-5 eV/K. Each factor is 1 at T0, so **p(T0) = p0 exactly**, whatever the law
(the knee is divided by its value at T0; it changes the d's below the knee by the factor
(1 − s)/(1 + s) relative to above it, T_knee default 0 °C, w default 3 °C, |s| < 1). By default
p0 is the paper device of ``realistic.TRUTH_PAPER`` in the gauge k = 0.6 (physics.md §7):
D = (k_D·180/π)/k, d = (D d)/D. A positive E_a makes a damping term grow as T falls. A common
factor on d_xx, d_yy, d_xy (for instance one E_a on all three) leaves θ_B, θ₀_y, θ₀_x unchanged;
θ_MK depends only on D_x/D_y.

``knee_for_theta_b_step`` returns the s (on d_xx; d_xy gets ``xy_ratio``·s, default the same s)
for which θ_B(T_knee + 5w) − θ_B(T_knee − 5w), minus the same difference of the laws without the
knee, equals the requested step (differences of θ_B taken mod 90° into (−45°, 45°]).

Chamber programme and thermal lag
---------------------------------
``Programme``: the chamber air temperature T_ch(t), piecewise linear through its knots (soaks =
constant segments, ramps = linear at ±rate °C/min), from t = 0 to ``duration_s``. The log holds
N = round(duration_s·fs) samples at t_n = n/fs (``time_s``, continuous).

* ``temperature_c`` (the logged column) is the chamber sensor: T_ch(t_n) + e_n, e_n white, std
  ``sensor_noise_c`` (default 0.01 °C). A DAQ's slow channel: ``temperature_every`` = m > 1 reads the
  sensor only on the samples n = ⌈k·m⌉ (k = 0, 1, …; m need not be an integer: a sensor read every 4/3 s
  into a 10 Hz log) and holds that reading until the next one (the usual forward fill of a slow channel
  into a fast log), and ``temperature_resolution_c`` rounds each reading to that step.
  ``temperature_jitter_s`` > 0 (with m > 1) reads at t_k = k·m/fs + j_k instead, j_k white with that std
  (a DAQ polling a sensor on its own clock): each reading is T_ch(t_k) + e_k, between rows, and is shown
  from the first row at or after t_k.
* The resonator follows a first-order lag, τ dT_r/dt = T_ch − T_r, τ = ``lag_s`` (0: T_r = T_ch),
  starting at equilibrium, T_r(0) = T_ch(0). It is integrated exactly: between samples where T_ch
  is linear with slope σ = (u_k − u_{k−1})/Δ (u = T_ch at the samples, Δ = 1/fs)::

      y_k = u_k − τσ + (y_{k−1} − u_{k−1} + τσ) e^{−Δ/τ}

  (the exact solution of the ODE for a linear input). An interval that contains a programme knot
  is split at the knot(s) and the same formula is chained over the pieces, so the result is
  exact for any knot times. It is run on the lag g = T_r − T_ch, g_k = a g_{k−1} − τσ(1 − a),
  a = e^{−Δ/τ} (the same formula rearranged; through ``scipy.signal.lfilter``), so T_r = T_ch
  to the bit during a soak that started settled.
* Two-node model (``lag2_s`` > 0): chamber → case with τ1 = ``lag_s``, case → resonator with
  τ2 = ``lag2_s``: τ1 dT_c/dt = T_ch − T_c, τ2 dT_r/dt = T_c − T_r, both starting at T_ch(0).
  T_r is evaluated in closed form as the superposition of the exact responses to the slope
  changes c_j of T_ch at its knots t_j: T_r(t) = T_ch(0) + Σ_j c_j r(t − t_j), with
  r(s) = s − (τ1 + τ2) + (τ1² e^{−s/τ1} − τ2² e^{−s/τ2})/(τ1 − τ2) for s > 0 (τ1 = τ2 = τ:
  r(s) = s − 2τ + (2τ + s) e^{−s/τ}), 0 for s ≤ 0. Under a ramp at rate r the steady lag is
  (τ1 + τ2)·r. The case temperature is returned too.

Extra (truth) columns, not part of the log schema: ``true_chamber_temperature_c``,
``true_resonator_temperature_c`` and, for the two-node model, ``true_case_temperature_c``.

Turntable
---------
* ``Plan`` (default): the table cycles continuously through, for each θ of ``thetas_deg``
  (default 0, 11.25, 22.5, 33.75, 45°), each rate of ``rates_dps`` (default 60, −60, 0 °/s), each
  held ``round(dwell_s·fs)`` samples (default 10 s), repeated until the programme ends (the last
  plateau is cut short). Plateaus are the runs of constant (θ, rate).
* ``theta_of(time_s, temperature_c) -> θ``: a held-out log with the table at a fixed rate
  (``fixed_rate_dps``, default 0) and θ from the caller's function of the time and the *logged*
  (noisy) temperature, called once on the whole arrays (so it may filter), set to a multiple of
  ``theta_step_deg`` (default 0.001°; None: exact). Plateaus are the runs of constant θ.

Noise and settling: ``noise`` is a ``realistic.Noise`` (default ``Noise()``, on: white
σ_x = 3.0e-4, σ_y = 3.2e-4 output units **per sample at the log's rate** (10 Hz by default),
ρ = 0.64, the same per-sample numbers as realistic.py; flicker and random walk, off by default,
by realistic's helpers with the same definitions). The paper's 600 Hz record at equal noise
density would be about √(10/600) ≈ 0.13 of these per sample at 10 Hz; pass a ``Noise`` to get
that. ``noise=None``: noise-free outputs (the sensor noise is separate, ``sensor_noise_c``).
``settling`` (default None): a ``realistic.Settling`` applied, as in realistic.py, to the
noise-free outputs, exact ZOH, starting settled: exact for the plan's staircase, a staircase
approximation (a lag of about half a sample on top of τ) for the slow thermal drift.

Randomness: ``SeedSequence(seed).spawn(6)`` gives six child streams, always in this order: white
output noise (both channels, correlated), flicker X, flicker Y, random walk X, random walk Y,
temperature-sensor noise. The first five are used exactly as realistic.py uses them. Turning one
component on or off leaves the others unchanged; a fixed seed gives bit-identical logs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.optimize
import scipy.signal

from data_synth.realistic import (
    NAMES,
    TRUTH_PAPER,
    Noise,
    Settling,
    _flicker,
    _random_walk,
    _settle,
    earth_rate_dps,
)

__all__ = [
    "K_B_EV",
    "NAMES",
    "PARAMS",
    "Law",
    "Laws",
    "Plan",
    "Programme",
    "arrhenius_laws",
    "chamber_log",
    "differential_bias_dps",
    "knee_for_theta_b_step",
    "knee_laws",
    "polynomial_laws",
    "products_at",
    "ramp_programme",
    "resonator_temperature",
    "soak_programme",
    "truth_angles",
]

#: Boltzmann constant in eV/K.
K_B_EV = 8.617333e-5
#: Kelvin offset.
ZERO_C_K = 273.15
#: The six parameters, in order.
PARAMS = ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy")
#: Gauge of the default laws (physics.md §5, §7: the paper preset uses k = 0.6).
K_GAUGE = 0.6
_DEG = math.pi / 180.0


# --------------------------------------------------------------------------------------------
# Temperature laws
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Law:
    """One parameter's temperature law: p0 · poly · Arrhenius · knee (module docstring).

    p0: value at T0 (SI). poly: (a1, a2, a3) in 1/°C, 1/°C², 1/°C³. e_a_ev: activation energy
    (eV), 0 = none. knee: amplitude s, |s| < 1, 0 = none; t_knee_c, knee_width_c: its centre and
    width w (°C).
    """

    p0: float
    poly: tuple[float, float, float] = (0.0, 0.0, 0.0)
    e_a_ev: float = 0.0
    knee: float = 0.0
    t_knee_c: float = 0.0
    knee_width_c: float = 3.0

    def __post_init__(self):
        object.__setattr__(self, "poly", tuple(float(a) for a in self.poly))
        if len(self.poly) != 3:
            raise ValueError("poly must be (a1, a2, a3)")
        if not -1.0 < self.knee < 1.0:
            raise ValueError(f"knee amplitude must lie in (-1, 1), got {self.knee}")
        if not self.knee_width_c > 0:
            raise ValueError("knee_width_c must be > 0")

    def __call__(self, temperature_c, t0_c: float = 25.0):
        t = np.asarray(temperature_c, dtype=float)
        dt = t - t0_c
        a1, a2, a3 = self.poly
        v = self.p0 * (1.0 + dt * (a1 + dt * (a2 + dt * a3)))
        if self.e_a_ev != 0.0:
            if np.any(t <= -ZERO_C_K):
                raise ValueError("temperature below absolute zero")
            v = v * np.exp(self.e_a_ev / K_B_EV * (1.0 / (t + ZERO_C_K) - 1.0 / (t0_c + ZERO_C_K)))
        if self.knee != 0.0:
            w, tk = self.knee_width_c, self.t_knee_c
            v = v * (1.0 + self.knee * np.tanh((t - tk) / w)) / (1.0 + self.knee * math.tanh((t0_c - tk) / w))
        return v


def _paper_params(k: float = K_GAUGE) -> dict[str, float]:
    p = TRUTH_PAPER
    d_x = p["k_D_x"] / (k * _DEG)
    d_y = p["k_D_y"] / (k * _DEG)
    return {
        "k": k,
        "D_x": d_x,
        "D_y": d_y,
        "d_xx": p["D_x_d_xx"] / d_x,
        "d_yy": p["D_y_d_yy"] / d_y,
        "d_xy": p["D_x_d_xy"] / d_x,
    }


def _law_factory(name):
    return field(default_factory=lambda: Law(_paper_params()[name]))


@dataclass(frozen=True)
class Laws:
    """Six temperature laws (k, D_x, D_y, d_xx, d_yy, d_xy) and the reference T0 (°C).

    The default is the paper device (``realistic.TRUTH_PAPER``, gauge k = 0.6), constant in T.
    """

    k: Law = _law_factory("k")
    D_x: Law = _law_factory("D_x")
    D_y: Law = _law_factory("D_y")
    d_xx: Law = _law_factory("d_xx")
    d_yy: Law = _law_factory("d_yy")
    d_xy: Law = _law_factory("d_xy")
    t0_c: float = 25.0

    @classmethod
    def from_products(cls, products, *, k: float = K_GAUGE, t0_c: float = 25.0) -> "Laws":
        """Constant laws for six products (report units) in the gauge ``k``.

        ``D_y_d_xy`` is ignored (it follows from the constraint), as in the parameters.
        """
        d_x = products["k_D_x"] / (k * _DEG)
        d_y = products["k_D_y"] / (k * _DEG)
        return cls(
            k=Law(k), D_x=Law(d_x), D_y=Law(d_y), d_xx=Law(products["D_x_d_xx"] / d_x),
            d_yy=Law(products["D_y_d_yy"] / d_y), d_xy=Law(products["D_x_d_xy"] / d_x), t0_c=t0_c,
        )

    def params(self, temperature_c) -> dict[str, np.ndarray]:
        """The six parameters (SI) at T (°C), arrays shaped like T."""
        return {n: getattr(self, n)(temperature_c, self.t0_c) for n in PARAMS}

    def products(self, temperature_c) -> dict[str, np.ndarray]:
        """The six products (report units) at T (°C), in the order ``NAMES``."""
        return _products_from_params(self.params(temperature_c))

    def with_knee(self, s: float, *, xy_ratio: float = 1.0, t_knee_c: float = 0.0, width_c: float = 3.0) -> "Laws":
        """These laws with a knee of amplitude s on d_xx and xy_ratio·s on d_xy (replacing any knee)."""
        kw = dict(t_knee_c=t_knee_c, knee_width_c=width_c)
        return replace(self, d_xx=replace(self.d_xx, knee=s, **kw), d_xy=replace(self.d_xy, knee=xy_ratio * s, **kw))


def _products_from_params(p) -> dict[str, np.ndarray]:
    return {
        "k_D_x": p["k"] * p["D_x"] * _DEG,
        "k_D_y": p["k"] * p["D_y"] * _DEG,
        "D_x_d_xx": p["D_x"] * p["d_xx"],
        "D_y_d_yy": p["D_y"] * p["d_yy"],
        "D_x_d_xy": p["D_x"] * p["d_xy"],
        "D_y_d_xy": p["D_y"] * p["d_xy"],
    }


def products_at(laws: Laws, temperature_c) -> dict[str, np.ndarray]:
    """The six products (report units) at T (°C)."""
    return laws.products(temperature_c)


#: Temperature coefficients of ``polynomial_laws`` (a1, a2, a3) per parameter.
POLY_COEFFS: dict[str, tuple[float, float, float]] = {
    "k": (-1.0e-5, 0.0, 0.0),
    "D_x": (3.0e-4, -5.0e-7, 0.0),
    "D_y": (1.0e-4, 2.0e-7, 0.0),
    "d_xx": (3.0e-3, 1.0e-5, -5.0e-8),
    "d_yy": (1.5e-3, 5.0e-6, 0.0),
    "d_xy": (-2.0e-3, 2.0e-5, 0.0),
}


def polynomial_laws(*, t0_c: float = 25.0) -> Laws:
    """The paper device with the polynomial tempcos ``POLY_COEFFS`` on all six parameters.

    Over −40…85 °C every parameter stays within about −15 %…+25 % of its 25 °C value; θ_B moves
    by a few degrees and θ_MK by about 0.2°.
    """
    base = Laws(t0_c=t0_c)
    return replace(base, **{n: replace(getattr(base, n), poly=POLY_COEFFS[n]) for n in PARAMS})


def arrhenius_laws(
    e_a_ev: float = 0.15, *, e_a_yy_ev: float | None = None, e_a_xy_ev: float | None = None,
    poly: bool = False, t0_c: float = 25.0,
) -> Laws:
    """The paper device with Arrhenius damping: E_a = ``e_a_ev`` on d_xx (and, unless given, on
    d_yy and d_xy). ``poly=True`` multiplies in ``polynomial_laws``' tempcos on all six.

    With one E_a on all three d's, the angles θ_B, θ₀ (and, without poly, θ_MK) do not move;
    the biases scale by exp(E_a/k_B (1/T_K − 1/T0_K)) (≈ 5.1 at −40 °C for 0.15 eV).
    """
    base = polynomial_laws(t0_c=t0_c) if poly else Laws(t0_c=t0_c)
    e = {"d_xx": e_a_ev, "d_yy": e_a_ev if e_a_yy_ev is None else e_a_yy_ev,
         "d_xy": e_a_ev if e_a_xy_ev is None else e_a_xy_ev}
    return replace(base, **{n: replace(getattr(base, n), e_a_ev=float(v)) for n, v in e.items()})


def knee_laws(
    theta_b_step_deg: float = 1.0, width_c: float = 3.0, *, e_a_ev: float = 0.15, t_knee_c: float = 0.0,
    xy_ratio: float = 1.0, t0_c: float = 25.0,
) -> Laws:
    """``arrhenius_laws(e_a_ev, poly=True)`` plus a knee on d_xx and d_xy (amplitudes s and
    xy_ratio·s at T_knee, width w) sized by ``knee_for_theta_b_step`` to step θ_B by
    ``theta_b_step_deg`` across the knee."""
    base = arrhenius_laws(e_a_ev, poly=True, t0_c=t0_c)
    s = knee_for_theta_b_step(theta_b_step_deg, width_c, laws=base, t_knee_c=t_knee_c, xy_ratio=xy_ratio)
    return base.with_knee(s, xy_ratio=xy_ratio, t_knee_c=t_knee_c, width_c=width_c)


# --------------------------------------------------------------------------------------------
# Truth at a temperature
# --------------------------------------------------------------------------------------------


def _half_atan_deg(num, den):
    """½·atan(num/den) in degrees, principal value; ±45° when den = 0 (as realistic.py)."""
    num, den = np.broadcast_arrays(np.asarray(num, dtype=float), np.asarray(den, dtype=float))
    safe = np.where(den == 0, 1.0, den)
    out = 0.5 * np.degrees(np.arctan(num / safe))
    return np.where(den == 0, np.where(num >= 0, 45.0, -45.0), out)


def _angles(p) -> dict[str, np.ndarray]:
    kx, ky = p["k_D_x"], p["k_D_y"]
    return {
        "theta_mk_deg": 0.5 * np.degrees(np.arctan2(kx, ky)),
        "theta_b_deg": _half_atan_deg(p["D_x_d_xx"] - p["D_x_d_xy"], p["D_y_d_yy"] - p["D_y_d_xy"]),
        "theta0_y_deg": _half_atan_deg(-p["D_x_d_xy"], p["D_y_d_yy"]),
        "theta0_x_deg": _half_atan_deg(-p["D_x_d_xx"], p["D_y_d_xy"]),
        "mk_d": 4.0 * kx * ky / np.hypot(kx, ky),
    }


def truth_angles(laws: Laws, temperature_c) -> dict[str, np.ndarray]:
    """Truth at T (°C): theta_b_deg, theta_mk_deg, theta0_y_deg, theta0_x_deg (°), mk_d
    (per °/s) and the six products (report units), each an array shaped like T."""
    p = laws.products(temperature_c)
    return {**_angles(p), **p}


def _bias_sf(p, theta_deg):
    two = np.radians(2.0 * np.asarray(theta_deg, dtype=float))
    c, s = np.cos(two), np.sin(two)
    b_x = p["D_x_d_xx"] * c + p["D_y_d_xy"] * s
    b_y = p["D_y_d_yy"] * s + p["D_x_d_xy"] * c
    return b_x, b_y, 2.0 * p["k_D_y"] * s, 2.0 * p["k_D_x"] * c


def differential_bias_dps(laws: Laws, temperature_c, theta_deg):
    """(B_y − B_x)/(MK_x + MK_y) in °/s at T (°C) and θ (°), broadcast together."""
    b_x, b_y, mk_x, mk_y = _bias_sf(laws.products(temperature_c), theta_deg)
    return (b_y - b_x) / (mk_x + mk_y)


def _wrap90(d):
    """An angle difference mod 90° into (−45°, 45°]."""
    return -((-np.asarray(d, dtype=float) + 45.0) % 90.0 - 45.0)


def knee_for_theta_b_step(
    step_deg: float, width_c: float = 3.0, *, laws: Laws | None = None, t_knee_c: float = 0.0,
    xy_ratio: float = 1.0, s_max: float = 0.95,
) -> float:
    """Knee amplitude s (d_xx gets s, d_xy gets xy_ratio·s) that steps θ_B by ``step_deg``.

    The step is [θ_B(T_knee + 5w) − θ_B(T_knee − 5w)] with the knee minus the same difference
    without it, for ``laws`` (default ``arrhenius_laws(0.15, poly=True)``, the base of
    ``knee_laws``; any knee they carry is replaced). Solved with brentq over |s| ≤ ``s_max``;
    ValueError if the step is not reachable there. Positive step: θ_B rises with T.
    """
    base = arrhenius_laws(0.15, poly=True) if laws is None else laws
    base = base.with_knee(0.0, xy_ratio=xy_ratio, t_knee_c=t_knee_c, width_c=width_c)
    ends = np.array([t_knee_c - 5.0 * width_c, t_knee_c + 5.0 * width_c])

    def jump(laws_):
        th = truth_angles(laws_, ends)["theta_b_deg"]
        return float(_wrap90(th[1] - th[0]))

    ref = jump(base)
    if step_deg == 0:
        return 0.0

    def f(s):
        kneed = base.with_knee(s, xy_ratio=xy_ratio, t_knee_c=t_knee_c, width_c=width_c)
        return float(_wrap90(jump(kneed) - ref)) - step_deg

    lim = min(s_max, 0.999 / max(1.0, abs(xy_ratio)))
    # The step is monotonic in s near 0; bracket on the side where f changes sign.
    for lo, hi in ((0.0, lim), (-lim, 0.0)):
        flo, fhi = f(lo), f(hi)
        if flo == 0:
            return lo
        if flo * fhi < 0:
            return float(scipy.optimize.brentq(f, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200))
    raise ValueError(f"a θ_B step of {step_deg}° is not reachable with |s| <= {lim}")


# --------------------------------------------------------------------------------------------
# Chamber programme and lag
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Programme:
    """Chamber air temperature, piecewise linear through knots (times_s strictly increasing from 0).

    Build with ``Programme.start(T0).soak(seconds).ramp(target_c, rate_c_per_min)…``, or with
    ``soak_programme`` / ``ramp_programme``.
    """

    times_s: tuple[float, ...]
    temps_c: tuple[float, ...]

    def __post_init__(self):
        t = tuple(float(x) for x in self.times_s)
        v = tuple(float(x) for x in self.temps_c)
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "temps_c", v)
        if len(t) != len(v) or not t:
            raise ValueError("need as many knot times as temperatures, at least one")
        if t[0] != 0.0:
            raise ValueError("the first knot must be at t = 0")
        if any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError("knot times must increase strictly (no instantaneous steps)")

    @classmethod
    def start(cls, temp_c: float) -> "Programme":
        return cls((0.0,), (float(temp_c),))

    def soak(self, seconds: float) -> "Programme":
        """Hold the last temperature for ``seconds``."""
        if seconds < 0:
            raise ValueError("soak time must be >= 0")
        if seconds == 0:
            return self
        return Programme(self.times_s + (self.times_s[-1] + seconds,), self.temps_c + (self.temps_c[-1],))

    def ramp(self, target_c: float, rate_c_per_min: float) -> "Programme":
        """Ramp linearly to ``target_c`` at |rate_c_per_min| °C/min."""
        if rate_c_per_min == 0 or not math.isfinite(rate_c_per_min):
            raise ValueError("ramp rate must be finite and non-zero")
        d = abs(target_c - self.temps_c[-1]) / abs(rate_c_per_min) * 60.0
        if d == 0:
            return self
        return Programme(self.times_s + (self.times_s[-1] + d,), self.temps_c + (float(target_c),))

    @property
    def duration_s(self) -> float:
        return self.times_s[-1]

    def __call__(self, time_s):
        """T_ch(t) in °C (held at the end values outside [0, duration])."""
        return np.interp(np.asarray(time_s, dtype=float), self.times_s, self.temps_c)


def soak_programme(temps_c, soak_s, ramp_c_per_min: float = 1.0) -> Programme:
    """Start at temps_c[0]; soak there, then ramp to each next temperature and soak there.

    ``soak_s``: one duration for all, or one per temperature.
    """
    temps = [float(x) for x in np.atleast_1d(temps_c)]
    soaks = np.broadcast_to(np.asarray(soak_s, dtype=float), (len(temps),))
    prog = Programme.start(temps[0]).soak(soaks[0])
    for t, s in zip(temps[1:], soaks[1:]):
        prog = prog.ramp(t, ramp_c_per_min).soak(s)
    return prog


def ramp_programme(
    t_lo: float = -40.0, t_hi: float = 85.0, rate_c_per_min: float = 1.0, legs: int = 2, soak_ends_s=600.0,
) -> Programme:
    """Start at t_lo; soak, heat to t_hi, soak, cool to t_lo, soak, … (``legs`` ramps).

    ``soak_ends_s``: one duration for every end soak, or legs + 1 of them (first at the start).
    The default (−40…85 °C at 1 °C/min, 2 legs, 600 s soaks) lasts 16 800 s (4 h 40 min).
    """
    if legs < 1:
        raise ValueError("legs must be >= 1")
    soaks = np.broadcast_to(np.asarray(soak_ends_s, dtype=float), (legs + 1,))
    prog = Programme.start(t_lo).soak(soaks[0])
    for i in range(legs):
        prog = prog.ramp(t_hi if i % 2 == 0 else t_lo, rate_c_per_min).soak(soaks[i + 1])
    return prog


def _lag1(prog: Programme, time_s: np.ndarray, tau: float) -> np.ndarray:
    """First-order lag of the programme at the sample times, exact (module docstring).

    Run on the lag g = y − u: the sample formula is g_k = a g_{k−1} − τσ_k (1 − a), so a soak
    keeps g exactly 0 (T_r = T_ch to the bit) and g decays exactly after a ramp.
    """
    u = prog(time_s)
    if tau < 0:
        raise ValueError("lag must be >= 0")
    if tau == 0 or time_s.size < 2:
        return u
    dt = np.diff(time_s)
    a_k = np.exp(-dt / tau)
    sig = np.diff(u) / dt
    c = np.empty_like(u)
    c[0] = 0.0  # T_r(0) = T_ch(0)
    c[1:] = tau * sig * np.expm1(-dt / tau)
    # Intervals with a knot strictly inside: chain the exact formula over the pieces, from y = 0
    # (the zero-state response b_k), then g's forcing is b_k + a u_{k−1} − u_k.
    knots = np.asarray(prog.times_s)
    inside = knots[(knots > time_s[0]) & (knots < time_s[-1])]
    ks = np.searchsorted(time_s, inside, side="left")
    for k in np.unique(ks[time_s[ks] != inside]):
        pts = np.concatenate(([time_s[k - 1]], knots[(knots > time_s[k - 1]) & (knots < time_s[k])], [time_s[k]]))
        vals = prog(pts)
        y = 0.0
        for p, q, up, uq in zip(pts[:-1], pts[1:], vals[:-1], vals[1:]):
            s = (uq - up) / (q - p)
            y = uq - tau * s + (y - up + tau * s) * math.exp(-(q - p) / tau)
        c[k] = y + a_k[k - 1] * u[k - 1] - u[k]
    # g_k = a g_{k−1} + c_k; a constant a when the grid is uniform to rounding.
    a = float(np.exp(-np.mean(dt) / tau))
    if np.allclose(a_k, a, rtol=0, atol=1e-12):
        g = scipy.signal.lfilter([1.0], [1.0, -a], c)
    else:
        g = np.empty_like(u)
        g[0] = c[0]
        for k in range(1, u.size):
            g[k] = a_k[k - 1] * g[k - 1] + c[k]
    return u + g


def _lag_superposition(prog: Programme, time_s: np.ndarray, tau1: float, tau2: float = 0.0) -> np.ndarray:
    """Closed-form lag (one node: tau2 = 0; two nodes: tau1, tau2) as a sum of ramp responses."""
    t = np.asarray(time_s, dtype=float)
    kt, kv = np.asarray(prog.times_s), np.asarray(prog.temps_c)
    slopes = np.diff(kv) / np.diff(kt) if kt.size > 1 else np.zeros(0)
    changes = np.diff(np.concatenate(([0.0], slopes, [0.0])))  # slope change at each knot
    out = np.full(t.shape, kv[0])
    big, small = max(tau1, tau2), min(tau1, tau2)
    for tj, cj in zip(kt, changes):
        if cj == 0:
            continue
        i = np.searchsorted(t, tj, side="right")
        s = t[i:] - tj
        if big == 0:
            r = s
        elif small == 0:
            r = s - big * (-np.expm1(-s / big))
        elif math.isclose(tau1, tau2, rel_tol=1e-9):
            tau = 0.5 * (tau1 + tau2)
            r = s - 2 * tau + (2 * tau + s) * np.exp(-s / tau)
        else:
            r = s - (tau1 + tau2) + (tau1**2 * np.exp(-s / tau1) - tau2**2 * np.exp(-s / tau2)) / (tau1 - tau2)
        out[i:] += cj * r
    return out


def resonator_temperature(prog: Programme, time_s, lag_s: float = 0.0, lag2_s: float = 0.0) -> np.ndarray:
    """True resonator temperature T_r at the (uniform, increasing) sample times.

    One node (lag2_s = 0): the exact first-order recursion, τ = lag_s. Two nodes: chamber → case
    (τ1 = lag_s) → resonator (τ2 = lag2_s), closed form. Both start at equilibrium.
    """
    t = np.asarray(time_s, dtype=float)
    if lag_s < 0 or lag2_s < 0:
        raise ValueError("lags must be >= 0")
    if lag2_s == 0:
        return _lag1(prog, t, lag_s)
    return _lag_superposition(prog, t, lag_s, lag2_s)


# --------------------------------------------------------------------------------------------
# The log
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """Cycling turntable plan: for each θ, each rate, ``dwell_s`` each, repeated."""

    thetas_deg: tuple[float, ...] = (0.0, 11.25, 22.5, 33.75, 45.0)
    rates_dps: tuple[float, ...] = (60.0, -60.0, 0.0)
    dwell_s: float = 10.0

    def __post_init__(self):
        object.__setattr__(self, "thetas_deg", tuple(float(x) for x in np.atleast_1d(self.thetas_deg)))
        object.__setattr__(self, "rates_dps", tuple(float(x) for x in np.atleast_1d(self.rates_dps)))
        if not self.thetas_deg or not self.rates_dps:
            raise ValueError("need at least one angle and one rate")

    def columns(self, n: int, fs: float) -> tuple[np.ndarray, np.ndarray]:
        """(theta_deg, table_rate_dps) for n samples at fs."""
        n_dwell = int(round(self.dwell_s * fs))
        if n_dwell < 1:
            raise ValueError("dwell_s is shorter than one sample")
        th, r = np.asarray(self.thetas_deg), np.asarray(self.rates_dps)
        pos = (np.arange(n) // n_dwell) % (th.size * r.size)
        return th[pos // r.size], r[pos % r.size]


_CHUNK = 1 << 15


def chamber_log(
    laws: Laws,
    programme: Programme,
    plan: Plan | None = None,
    *,
    theta_of=None,
    fixed_rate_dps: float = 0.0,
    lag_s: float = 0.0,
    lag2_s: float = 0.0,
    seed=0,
    sample_rate_hz: float = 10.0,
    noise: Noise | None = Noise(),
    settling: Settling | None = None,
    latitude_deg: float | None = 50.45,
    sensor_noise_c: float = 0.01,
    temperature_every: float = 1,
    temperature_resolution_c: float = 0.0,
    temperature_jitter_s: float = 0.0,
    theta_step_deg: float | None = 1e-3,
) -> dict[str, np.ndarray]:
    """A thermal-chamber log.

    Columns time_s, theta_deg, table_rate_dps, temperature_c (chamber sensor), z_x, z_y, then
    the truth extras true_chamber_temperature_c, true_resonator_temperature_c (and
    true_case_temperature_c with ``lag2_s`` > 0). ``plan`` (default ``Plan()``) or ``theta_of``
    (θ from the time and the logged temperature, table at ``fixed_rate_dps``, set to a multiple of
    ``theta_step_deg``; None: exact), not both. See the module docstring for every convention.
    """
    if not sample_rate_hz > 0:
        raise ValueError("sample_rate_hz must be > 0")
    if sensor_noise_c < 0:
        raise ValueError("sensor_noise_c must be >= 0")
    if theta_of is not None and plan is not None:
        raise ValueError("give a plan or theta_of, not both")
    fs = float(sample_rate_hz)
    n = int(round(programme.duration_s * fs))
    if n < 1:
        raise ValueError("the programme is shorter than one sample")
    time_s = np.arange(n, dtype=float) / fs
    streams = np.random.SeedSequence(seed).spawn(7)

    t_ch = programme(time_s)
    if temperature_jitter_s < 0:
        raise ValueError("temperature_jitter_s must be >= 0")
    if temperature_jitter_s > 0:
        if temperature_every <= 1:
            raise ValueError("temperature_jitter_s needs temperature_every > 1")
        # readings at k·m/fs + jitter, between rows: each the chamber at its own instant, shown from the first
        # row at or after it (rows before the first reading show the first)
        t_read = np.arange(0.0, n, float(temperature_every)) / fs
        t_read = np.sort(t_read + temperature_jitter_s * np.random.default_rng(streams[6]).standard_normal(
            len(t_read)))
        value = programme(np.clip(t_read, 0.0, programme.duration_s))
        if sensor_noise_c > 0:
            value += sensor_noise_c * np.random.default_rng(streams[5]).standard_normal(len(value))
        if temperature_resolution_c > 0:
            value = np.round(value / temperature_resolution_c) * temperature_resolution_c
        temp_log = value[np.maximum(np.searchsorted(t_read, time_s, side="right") - 1, 0)]
        temperature_every = 1           # done
    else:
        temp_log = t_ch.copy()
        if sensor_noise_c > 0:
            temp_log += sensor_noise_c * np.random.default_rng(streams[5]).standard_normal(n)
        if temperature_resolution_c > 0:
            temp_log = np.round(temp_log / temperature_resolution_c) * temperature_resolution_c
    if temperature_every > 1:       # readings on rows ⌈k·m⌉, each held until the next
        read = np.unique(np.ceil(np.arange(0.0, n, float(temperature_every)) - 1e-9).astype(np.int64))
        read = read[read < n]
        temp_log = temp_log[read[np.searchsorted(read, np.arange(n), side="right") - 1]]
    t_r = resonator_temperature(programme, time_s, lag_s, lag2_s)

    if theta_of is None:
        theta, rate = (Plan() if plan is None else plan).columns(n, fs)
    else:
        theta = np.broadcast_to(np.asarray(theta_of(time_s, temp_log), dtype=float), (n,))
        if theta_step_deg:      # the angle as a controller sets it, to its resolution
            theta = np.round(theta / theta_step_deg) * theta_step_deg
        rate = np.full(n, float(fixed_rate_dps))

    earth = earth_rate_dps(latitude_deg)
    z = np.empty((n, 2))
    for i in range(0, n, _CHUNK):
        sl = slice(i, min(i + _CHUNK, n))
        b_x, b_y, mk_x, mk_y = _bias_sf(laws.products(t_r[sl]), theta[sl])
        w = rate[sl] + earth
        z[sl, 0] = -mk_x * w + b_x
        z[sl, 1] = mk_y * w + b_y

    if settling is not None:
        z = _settle(z, settling, 1.0 / fs)

    if noise is not None:
        s_white, s_fx, s_fy, s_rx, s_ry = streams[:5]
        if noise.sigma_x > 0 or noise.sigma_y > 0:
            e = np.random.default_rng(s_white).standard_normal((n, 2))
            rho = noise.rho
            z[:, 0] += noise.sigma_x * e[:, 0]
            z[:, 1] += noise.sigma_y * (rho * e[:, 0] + math.sqrt(1.0 - rho * rho) * e[:, 1])
            del e
        for col, floor, ss in ((0, noise.flicker_x, s_fx), (1, noise.flicker_y, s_fy)):
            if floor > 0:
                z[:, col] += _flicker(n, fs, floor, np.random.default_rng(ss))
        for col, dens, ss in ((0, noise.rw_x, s_rx), (1, noise.rw_y, s_ry)):
            if dens > 0:
                z[:, col] += _random_walk(n, 1.0 / fs, dens, np.random.default_rng(ss))

    cols = {
        "time_s": time_s,
        "theta_deg": theta,
        "table_rate_dps": rate,
        "temperature_c": temp_log,
        "z_x": z[:, 0],
        "z_y": z[:, 1],
        "true_chamber_temperature_c": t_ch,
        "true_resonator_temperature_c": t_r,
    }
    if lag2_s > 0:
        cols["true_case_temperature_c"] = _lag1(programme, time_s, lag_s)
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in cols.items()}

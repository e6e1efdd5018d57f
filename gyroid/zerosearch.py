"""Zero-bias angle search for the Y channel against a virtual gyro (seed §"bias auto-compensation", Fig. 7).

The Y channel's bias in rate units (docs/physics.md §3, §6; Earth rate subtracted as the paper does):

    V_y(θ) = B_y(θ)/MK_y(θ),   B_y = D_y d_yy sin 2θ + D_x d_xy cos 2θ,   MK_y = 2kD_x cos 2θ,

measured at rest as V_y = z̄_y / MK_y(θ) − Ω_E sin φ (z̄_y holds MK_y·Ω_E sin φ + B_y). Its zero θ₀ (tan 2θ₀ = −D_x d_xy/(D_y d_yy);
the seed's gyro: −4.18°) nulls the Y bias; the seed reports V_y(θ₀) = 0.0033 °/s.

`VirtualGyro` answers "set θ, wait, average for t seconds, read the outputs": steady outputs of the
device (seed eq. 12) at rest with the Earth rate, the first-order settling transient left from the
previous angle (time constant τ_s) averaged exactly over the window, white channel noise of the
device's per-sample covariance (mean of n samples: covariance/n) and optional random-walk drift.

Procedures (each stops when the measured |V_y| < `tol_dps`, or after `max_measurements`):
- ``paper``: the seed's — linear extrapolation of V_y through θ = 0 and θ = h to its zero, then
  bisection of the step: from there step by Δθ = |V|/A_an towards the zero, reverse and halve the
  step whenever V changes sign. A_an [°/s per rad] is "the antinode signal amplitude, a known constant
  set at tuning"; here it is the slope amplitude of the harmonic bias model (seed eqs. 18–19),
  A_an = 2B/MK_y(0) with B = √(B_y(0)² + B_y(45°)²) from the fitted model, unless given.
- ``secant``: the secant iteration from θ = 0 and θ = h.
- ``brent``: Brent's method (scipy.optimize.brentq) on a bracket found by stepping out from
  [θ = 0, θ = −h], stopped early at |V| < tol.
- ``newton``: start at the fitted model's θ₀(T), then Newton steps with the model's slope dV_y/dθ
  (measured V, model derivative).
optimistix's root finders do not fit here: they trace the function under `jax.jit`, and a
measurement on a (virtual or real) gyro is a side-effecting, noisy call that must happen once per
iterate, in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .constants import DEG

PROCEDURES = ("paper", "secant", "brent", "newton")


def _y_bias(q, theta_deg):
    s2, c2 = math.sin(2 * theta_deg * DEG), math.cos(2 * theta_deg * DEG)
    b_y = q.D_y_d_yy * s2 + q.D_x_d_xy * c2
    mk_y = 2 * q.k_D_x * c2
    return float(b_y), float(mk_y)


@dataclass
class VirtualGyro:
    """A device to search on (module docstring). `products`: a `Products` (report units) at the test
    temperature; `cov`: per-sample 2×2 covariance of (z_x, z_y) [output²]; `drift`: random-walk
    densities [output/√s]; `flicker`: flicker (1/f) Allan floors F [output], simulated as the fit's noise
    model has it (`gyroid.drift.flicker_taus`, `flicker_weight`: a sum of Gauss–Markov terms with
    log-spaced correlation times from 0.1 × the averaging time to `flicker_span_s`), every term
    advanced exactly sample by sample (x_{k+1} = r x_k + √(1 − r²) s w_k, r = e^{−Δt/τ})."""

    products: object
    sample_rate_hz: float
    cov: np.ndarray
    earth_rate_dps: float = 0.0
    settle_tau_s: float = 0.08
    drift: tuple[float, float] = (0.0, 0.0)
    flicker: tuple[float, float] = (0.0, 0.0)
    flicker_span_s: float = 3600.0
    seed: int = 0
    clock_s: float = 0.0
    theta_deg: float = 0.0
    _rng: np.random.Generator = field(default=None, repr=False)
    _walk: np.ndarray = field(default_factory=lambda: np.zeros(2), repr=False)
    _gm: np.ndarray | None = field(default=None, repr=False)     # flicker terms' states (n_terms, 2), unit variance
    _gm_tau: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)

    def _flicker_mean(self, settle_s: float, n: int) -> np.ndarray:
        """Advance the flicker terms over `settle_s` and n samples; their mean over those n samples (2,)."""
        from .drift import flicker_taus, flicker_weight

        F = np.asarray(self.flicker, np.float64)
        dt = 1.0 / self.sample_rate_hz
        if self._gm is None:
            self._gm_tau = flicker_taus(max(n * dt, dt), max(self.flicker_span_s, n * dt))
            self._gm = self._rng.standard_normal((len(self._gm_tau), 2))          # stationary start
        tau = self._gm_tau[:, None]
        r = np.exp(-settle_s / tau)
        self._gm = r * self._gm + np.sqrt(-np.expm1(-2 * settle_s / tau)) * self._rng.standard_normal(self._gm.shape)
        r = np.exp(-dt / tau)
        total = np.zeros_like(self._gm)
        for _ in range(n):
            total += self._gm
            self._gm = r * self._gm + np.sqrt(1 - r * r) * self._rng.standard_normal(self._gm.shape)
        s = np.sqrt([flicker_weight(f) for f in F])
        return (total / n).sum(axis=0) * s

    def steady(self, theta_deg: float) -> np.ndarray:
        q = self.products
        s2, c2 = math.sin(2 * theta_deg * DEG), math.cos(2 * theta_deg * DEG)
        w = self.earth_rate_dps
        return np.array([-2 * q.k_D_y * s2 * w + q.D_x_d_xx * c2 + q.D_y_d_xy * s2,
                         2 * q.k_D_x * c2 * w + q.D_y_d_yy * s2 + q.D_x_d_xy * c2])

    def measure(self, theta_deg: float, settle_s: float, average_s: float) -> np.ndarray:
        """Move the wave to θ, wait `settle_s`, return the mean outputs (z̄_x, z̄_y) over `average_s`."""
        old, new = self.steady(self.theta_deg), self.steady(theta_deg)
        n = max(int(round(average_s * self.sample_rate_hz)), 1)
        dt = 1.0 / self.sample_rate_hz
        tau = self.settle_tau_s
        # mean over samples k = 0..n−1 at t = settle + k dt of (old − new) e^{−t/τ}
        frac = 0.0 if tau <= 0 else math.exp(-settle_s / tau) * np.mean(np.exp(-np.arange(n) * dt / tau))
        mean = new + (old - new) * frac
        mean = mean + self._rng.multivariate_normal(np.zeros(2), self.cov / n, method="cholesky")
        if np.any(np.asarray(self.flicker) > 0):
            mean = mean + self._flicker_mean(settle_s, n)
        q = np.asarray(self.drift, np.float64)
        if np.any(q > 0):                    # random walk: value at the window's middle, exact enough here
            self._walk = self._walk + self._rng.standard_normal(2) * q * math.sqrt(settle_s + average_s)
            mean = mean + self._walk
        self.theta_deg = theta_deg
        self.clock_s += settle_s + average_s
        return mean


@dataclass
class Search:
    """One procedure's record: every measurement (θ, measured V_y, true V_y) and the end result."""

    procedure: str
    thetas_deg: list = field(default_factory=list)
    v_measured_dps: list = field(default_factory=list)
    v_true_dps: list = field(default_factory=list)
    converged: bool = False
    message: str = ""
    test_time_s: float = 0.0

    @property
    def n_measurements(self) -> int:
        return len(self.thetas_deg)

    @property
    def final_theta_deg(self) -> float:
        return self.thetas_deg[-1]

    @property
    def final_v_true_dps(self) -> float:
        return self.v_true_dps[-1]

    def as_dict(self) -> dict:
        return {"procedure": self.procedure, "converged": self.converged, "message": self.message,
                "n_measurements": self.n_measurements, "test_time_s": self.test_time_s,
                "final_theta_deg": self.final_theta_deg, "final_v_measured_dps": self.v_measured_dps[-1],
                "final_v_true_dps": self.final_v_true_dps,
                "steps": [{"theta_deg": t, "v_measured_dps": m, "v_true_dps": v}
                          for t, m, v in zip(self.thetas_deg, self.v_measured_dps, self.v_true_dps)]}


class _Done(Exception):
    pass


class _Bench:
    """The procedures' view of the gyro: V_y from a measurement, with the model's MK_y and the Earth rate."""

    def __init__(self, gyro: VirtualGyro, model_products, earth_rate_dps, settle_s, average_s, tol_dps, max_n, name):
        self.gyro, self.q, self.we = gyro, model_products, earth_rate_dps
        self.settle_s, self.average_s, self.tol, self.max_n = settle_s, average_s, tol_dps, max_n
        self.rec = Search(name)
        self.t0 = gyro.clock_s

    def v(self, theta_deg: float) -> float:
        if self.rec.n_measurements >= self.max_n:
            self.rec.message = f"stopped after {self.max_n} measurements without reaching |V| < {self.tol:g} deg/s"
            raise _Done
        z = self.gyro.measure(theta_deg, self.settle_s, self.average_s)
        _, mk_y = _y_bias(self.q, theta_deg)
        v = float(z[1] / mk_y - self.we)
        b_true, mk_true = _y_bias(self.gyro.products, theta_deg)
        self.rec.thetas_deg.append(float(theta_deg))
        self.rec.v_measured_dps.append(v)
        self.rec.v_true_dps.append(b_true / mk_true)
        self.rec.test_time_s = self.gyro.clock_s - self.t0
        if abs(v) < self.tol:
            self.rec.converged = True
            self.rec.message = f"|V| < {self.tol:g} deg/s"
            raise _Done
        return v


def v_y_dps(q, theta_deg: float) -> float:
    """The Y-channel bias in rate units, V_y = B_y/MK_y [°/s] (module docstring)."""
    b, mk = _y_bias(q, theta_deg)
    return b / mk


def summarize(searches: list[Search]) -> dict:
    """Medians and worst cases over repeated searches of one procedure."""
    return {"n_measurements_median": float(np.median([r.n_measurements for r in searches])),
            "n_measurements_max": int(max(r.n_measurements for r in searches)),
            "test_time_s_median": float(np.median([r.test_time_s for r in searches])),
            "abs_v_true_median_dps": float(np.median([abs(r.final_v_true_dps) for r in searches])),
            "abs_v_true_max_dps": float(max(abs(r.final_v_true_dps) for r in searches)),
            "converged_fraction": float(np.mean([r.converged for r in searches]))}


def antinode_slope(q) -> float:
    """A_an = 2B/MK_y(0) [°/s per rad]: slope amplitude of the harmonic Y-bias model (seed eqs. 18–19)."""
    b0, mk0 = _y_bias(q, 0.0)
    b45, _ = _y_bias(q, 45.0)
    return 2.0 * math.hypot(b0, b45) / mk0


def model_zero_deg(q) -> float:
    """θ₀ of the model, tan 2θ₀ = −D_x d_xy/(D_y d_yy) (docs/physics.md §4), principal value."""
    return 0.5 * math.atan(-q.D_x_d_xy / q.D_y_d_yy) / DEG


def _model_slope(q, theta_deg: float, h: float = 1e-4) -> float:
    f = lambda t: _y_bias(q, t)[0] / _y_bias(q, t)[1]  # noqa: E731
    return (f(theta_deg + h) - f(theta_deg - h)) / (2 * h)      # [°/s per °]


def _paper(b: _Bench, h: float, a_an: float):
    v0, vh = b.v(0.0), b.v(h)
    slope = (vh - v0) / h
    theta = -v0 / slope
    v = b.v(theta)
    step = abs(v) / a_an / DEG                  # Δθ = V/A_an [rad] → degrees
    direction = -math.copysign(1.0, v * slope)
    while True:
        theta += direction * step
        v_new = b.v(theta)
        if math.copysign(1.0, v_new) != math.copysign(1.0, v):
            direction, step = -direction, step / 2
        v = v_new


def _secant(b: _Bench, h: float):
    t0, t1 = 0.0, h
    v0, v1 = b.v(t0), b.v(t1)
    while True:
        if v1 == v0:
            b.rec.message = "secant: equal readings at two angles"
            raise _Done
        t0, t1, v0 = t1, t1 - v1 * (t1 - t0) / (v1 - v0), v1
        v1 = b.v(t1)


def _brent(b: _Bench, h: float):
    from scipy.optimize import brentq

    lo, hi = -h, 0.0
    v_lo, v_hi = b.v(lo), b.v(hi)
    while math.copysign(1.0, v_lo) == math.copysign(1.0, v_hi):
        width = hi - lo
        if abs(v_lo) < abs(v_hi):
            lo, v_lo = lo - width, b.v(lo - width)
        else:
            hi, v_hi = hi + width, b.v(hi + width)
    cache = {lo: v_lo, hi: v_hi}
    brentq(lambda t: cache.pop(t) if t in cache else b.v(t), lo, hi, xtol=1e-6, maxiter=b.max_n)
    b.rec.message = "brent: bracket closed below xtol without |V| < tol"


def _newton(b: _Bench):
    theta = model_zero_deg(b.q)
    while True:
        v = b.v(theta)
        theta -= v / _model_slope(b.q, theta)


def search(procedure: str, gyro: VirtualGyro, model_products, earth_rate_dps: float, settle_s: float = 1.0,
           average_s: float = 10.0, tol_dps: float = 0.002, max_measurements: int = 40, h_deg: float = 4.5,
           a_an: float | None = None) -> Search:
    """Run one procedure (module docstring) on `gyro`, using `model_products` for MK_y, A_an and Newton."""
    if procedure not in PROCEDURES:
        raise ValueError(f"unknown procedure {procedure!r} (known: {', '.join(PROCEDURES)})")
    b = _Bench(gyro, model_products, earth_rate_dps, settle_s, average_s, tol_dps, max_measurements, procedure)
    try:
        if procedure == "paper":
            _paper(b, h_deg, a_an or antinode_slope(model_products))
        elif procedure == "secant":
            _secant(b, h_deg)
        elif procedure == "brent":
            _brent(b, h_deg)
        else:
            _newton(b)
    except _Done:
        pass
    return b.rec


def mismatched(q, factors: dict):
    """Products `q` with some scaled by `factors` (name → factor); D_y_d_xy follows the constraint
    D_y d_xy = D_x d_xy · k_D_y / k_D_x (docs/physics.md §5), so it cannot be scaled by itself."""
    from .errors import OptionError

    if "D_y_d_xy" in factors:
        raise OptionError("mismatch", "D_y_d_xy follows from the constraint D_y d_xy = D_x d_xy k_D_y/k_D_x "
                                      "(docs/physics.md §5): scale D_x_d_xy or the k_D_* instead")
    q = q._replace(**{n: getattr(q, n) * f for n, f in factors.items()})
    return q._replace(D_y_d_xy=q.D_x_d_xy * q.k_D_y / q.k_D_x)


def rehearse(device, procedures=PROCEDURES, temperature_c: float | None = None, mismatch: dict | None = None,
             latitude_deg: float | None = None, replicates: int = 1, seed: int = 0, settle_s: float = 1.0,
             settle_tau_s: float = 0.08, average_s: float = 10.0, tol_dps: float = 0.002,
             max_measurements: int = 40, h_deg: float = 4.5, a_an: float | None = None, progress=None) -> dict:
    """Rehearse the θ₀ search on a virtual gyro built from a fit (`gyroid.fitted.FittedDevice`).

    The virtual device has the fit's products at `temperature_c` [°C] (default: the model's T_ref),
    scaled by `mismatch`, and the fit's per-sample noise and random walk (its flicker is not simulated); each procedure runs `replicates` times with
    seeds seed, seed + 1, …. A temperature outside the fitted range is refused (`OptionError`).
    """
    from .constants import earth_rate_dps
    from .errors import OptionError
    from .fitted import as_device

    device = as_device(device)
    T = device.temperature_model.t_ref_c if temperature_c is None else float(temperature_c)
    lo, hi = device.t_range_c
    if not (math.isfinite(T) and -273.15 <= T <= 500.0):
        raise OptionError("temperature_c", f"{T:g} degC is not a device temperature")
    warnings = []
    if not device.covers(T):
        if device.temperature_model.n_basis > 1:
            raise OptionError("temperature_c", f"{T:g} degC is outside the fitted range {lo:g} .. {hi:g} degC: "
                                               "the temperature model would be extrapolated")
        warnings.append(f"{T:g} degC is outside the fitted range {lo:g} .. {hi:g} degC: the constant-temperature "
                        "model is used there as it is")
    q_model = device.products(T)
    q_dev = mismatched(q_model, dict(mismatch or {}))
    noise = device.channel_noise()
    we = device.earth_rate_dps if latitude_deg is None else earth_rate_dps(latitude_deg)
    runs = {p: [] for p in procedures}
    for p in procedures:
        for i in range(replicates):
            gyro = VirtualGyro(q_dev, noise.sample_rate_hz, noise.covariance(), we, settle_tau_s,
                               drift=(noise.rw_x, noise.rw_y), flicker=(noise.flicker_x, noise.flicker_y),
                               seed=seed + i)   # the fit's random walk and flicker
            runs[p].append(search(p, gyro, q_model, we, settle_s, average_s, tol_dps, max_measurements, h_deg, a_an))
        if progress:
            progress(f"{p}: {len(runs[p])} search(es)")
    return {"model": device.source, "temperature_c": T, "theta0_model_deg": model_zero_deg(q_model),
            "theta0_device_deg": model_zero_deg(q_dev), "a_an_dps_per_rad": a_an or antinode_slope(q_model),
            "v_y_at_0_dps": v_y_dps(q_dev, 0.0), "mismatch": dict(mismatch or {}), "runs": runs,
            "summary": {p: summarize(rs) for p, rs in runs.items()}, "warnings": warnings,
            "settings": {"average_s": average_s, "settle_s": settle_s, "settle_tau_s": settle_tau_s, "tol_dps": tol_dps,
                         "max_measurements": max_measurements, "h_deg": h_deg, "seed": seed, "replicates": replicates}}

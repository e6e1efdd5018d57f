"""The steady-state measurement model of the differential mode (docs/physics.md §3–§5, seed §3).

Conventions, used by every function here:

- ``theta_deg``: wave angle from X_in, mechanical degrees (docs/physics.md §1). Every scale factor and
  bias is a sinusoid of 2θ, with period 180°.
- ``rate_dps``: total angular rate about the sensitive axis in °/s, turntable plus the vertical
  Earth rate Ω_E sin φ. Positive Ω is counter-clockwise seen from the tip of the sensitive axis
  (right-handed); with positive products, z_y rises and z_x falls with Ω (seed eq. 12).
- ``k``: the Coriolis coupling of seed eq. (3), ``ẍ − 2kΩẏ``; the mechanical wave precesses at
  −(k/2)Ω relative to the case (docs/physics.md §5).
- Outputs z_x, z_y are demodulated pickoff signals in the gyro's own "output units".

The model is written in the six identifiable products (docs/physics.md §5), in the units the paper
reports them: ``k_D_x`` and ``k_D_y`` in output/(°/s), the four ``D_*_d_*`` in output units. They
are linked by one constraint, ``D_y_d_xy / D_x_d_xy = k_D_y / k_D_x``. `products` maps the SI
`Params` onto them; every function below is therefore gauge invariant by construction.
"""

from __future__ import annotations

from typing import NamedTuple

from ._jax import jax, jnp
from .constants import DEG
from .params import Params


class Products(NamedTuple):
    """The six identifiable products (docs/physics.md §5), in report units.

    ``k_D_x``, ``k_D_y`` [output/(°/s)] = k·D·π/180; ``D_x_d_xx``, ``D_y_d_yy``, ``D_x_d_xy``,
    ``D_y_d_xy`` [output].
    """

    k_D_x: float
    k_D_y: float
    D_x_d_xx: float
    D_y_d_yy: float
    D_x_d_xy: float
    D_y_d_xy: float


PRODUCT_NAMES: tuple[str, ...] = Products._fields
PRODUCT_UNITS = Products("output/(deg/s)", "output/(deg/s)", "output", "output", "output", "output")


def products(p: Params) -> Products:
    """The identifiable products of `p` (docs/physics.md §5); k_D_* converted to output per °/s."""
    return Products(
        k_D_x=p.k * p.D_x * DEG,
        k_D_y=p.k * p.D_y * DEG,
        D_x_d_xx=p.D_x * p.d_xx,
        D_y_d_yy=p.D_y * p.d_yy,
        D_x_d_xy=p.D_x * p.d_xy,
        D_y_d_xy=p.D_y * p.d_xy,
    )


def _s2c2(theta_deg):
    two = 2.0 * jnp.asarray(theta_deg) * DEG
    return jnp.sin(two), jnp.cos(two)


@jax.jit     # one compiled program: op by op, numpy callers (checks, plots) compiled each operation on a cold run
def scale_factors(q: Products, theta_deg):
    """MK_x = 2kD_y sin 2θ, MK_y = 2kD_x cos 2θ [output/(°/s)] (seed eq. 13)."""
    s2, c2 = _s2c2(theta_deg)
    return 2.0 * q.k_D_y * s2, 2.0 * q.k_D_x * c2


@jax.jit
def biases(q: Products, theta_deg):
    """B_x = D_x d_xx cos 2θ + D_y d_xy sin 2θ, B_y = D_y d_yy sin 2θ + D_x d_xy cos 2θ [output] (eq. 13)."""
    s2, c2 = _s2c2(theta_deg)
    return q.D_x_d_xx * c2 + q.D_y_d_xy * s2, q.D_y_d_yy * s2 + q.D_x_d_xy * c2


def outputs(q: Products, theta_deg, rate_dps):
    """Channel outputs z_x = −MK_x Ω + B_x and z_y = +MK_y Ω + B_y [output] (seed eq. 12)."""
    mk_x, mk_y = scale_factors(q, theta_deg)
    b_x, b_y = biases(q, theta_deg)
    rate = jnp.asarray(rate_dps)
    return -mk_x * rate + b_x, mk_y * rate + b_y


def differential(q: Products, theta_deg, rate_dps):
    """Differential channel z_y − z_x [output] (docs/physics.md §4; at θ_MK it is seed eq. 15)."""
    z_x, z_y = outputs(q, theta_deg, rate_dps)
    return z_y - z_x


def sum_channel(q: Products, theta_deg, rate_dps):
    """Sum channel z_y + z_x [output]; rate-free at θ_MK (corrected seed eq. 16)."""
    z_x, z_y = outputs(q, theta_deg, rate_dps)
    return z_y + z_x


def _half_atan_deg(num, den):
    """½·atan(num/den) in degrees, principal value in (−45°, 45°); zeros repeat every 90°."""
    return 0.5 * jnp.arctan(num / den) / DEG


def theta_mk_deg(q: Products):
    """θ_MK, where MK_x = MK_y: tan 2θ_MK = D_x/D_y (seed eq. 14) [°].

    Uses atan2, so that at θ_MK both scale factors have the sign of k_D_x·k_D_y.
    """
    return 0.5 * jnp.arctan2(q.k_D_x, q.k_D_y) / DEG


def theta_b_deg(q: Products):
    """θ_B, zero differential bias: tan 2θ_B = D_x(d_xx − d_xy) / (D_y(d_yy − d_xy)) (eq. 14) [°]."""
    return _half_atan_deg(q.D_x_d_xx - q.D_x_d_xy, q.D_y_d_yy - q.D_y_d_xy)


def theta0_y_deg(q: Products):
    """θ₀, zero bias of Y alone: tan 2θ₀ = −D_x d_xy / (D_y d_yy) (docs/physics.md §4) [°]."""
    return _half_atan_deg(-q.D_x_d_xy, q.D_y_d_yy)


def theta0_x_deg(q: Products):
    """Zero bias of X alone: tan 2θ = −D_x d_xx / (D_y d_xy) (docs/physics.md §4) [°]."""
    return _half_atan_deg(-q.D_x_d_xx, q.D_y_d_xy)


def _ks(q: Products):
    """k·√(D_x² + D_y²) in output/(°/s), = √(k_D_x² + k_D_y²); dividing by it makes k cancel."""
    return jnp.sqrt(q.k_D_x**2 + q.k_D_y**2)


def mk_d(q: Products):
    """Differential scale factor at θ_MK, MK_d = 4kD_xD_y/s, s = √(D_x² + D_y²) [output/(°/s)] (eq. 15)."""
    return 4.0 * q.k_D_x * q.k_D_y / _ks(q)


def differential_bias_at_mk(q: Products):
    """Bias of z_y − z_x at θ_MK, (d_yy − d_xx)·D_xD_y/s [output] (seed eq. 15)."""
    return (q.D_y_d_yy * q.k_D_x - q.D_x_d_xx * q.k_D_y) / _ks(q)


def sum_at_mk(q: Products):
    """z_y + z_x at θ_MK, (D_xD_y/s)(d_xx + d_yy + 2d_xy) [output] (seed eq. 16, misprint 3 fixed)."""
    return (
        q.D_x_d_xx * q.k_D_y + q.D_y_d_yy * q.k_D_x + q.D_x_d_xy * q.k_D_y + q.D_y_d_xy * q.k_D_x
    ) / _ks(q)


def rate_bias_dps(bias, scale_factor_per_dps, earth_rate_dps=0.0):
    """Bias in rate units, V = B/MK − Ω_E sin φ [°/s] (docs/physics.md §6; the paper subtracts Ω_E sin φ)."""
    return bias / scale_factor_per_dps - earth_rate_dps


class HarmonicBias(NamedTuple):
    """Harmonic bias model B_x = A cos(2θ + θ_x⁰), B_y = B sin(2θ + θ_y⁰) (seed eqs. 18–19).

    ``A``, ``B`` in output units; ``theta_x0_rad``, ``theta_y0_rad`` are phases of 2θ [rad].
    """

    A: float
    theta_x0_rad: float
    B: float
    theta_y0_rad: float


def harmonic_bias(b_x0, b_x45, b_y0, b_y45) -> HarmonicBias:
    """Coefficients of eqs. 18–19 from the biases measured at θ = 0 and θ = 45° (eq. 19).

    θ_x⁰ = −atan(B_x(π/4)/B_x(0)), θ_y⁰ = atan(B_y(0)/B_y(π/4)), A = B_x(0)/cos θ_x⁰, B = B_y(0)/sin θ_y⁰.
    """
    tx = -jnp.arctan(b_x45 / b_x0)
    ty = jnp.arctan(b_y0 / b_y45)
    return HarmonicBias(A=b_x0 / jnp.cos(tx), theta_x0_rad=tx, B=b_y0 / jnp.sin(ty), theta_y0_rad=ty)


def harmonic_biases(h: HarmonicBias, theta_deg):
    """B_x(θ), B_y(θ) from the harmonic model (seed eq. 18) [output]."""
    two = 2.0 * jnp.asarray(theta_deg) * DEG
    return h.A * jnp.cos(two + h.theta_x0_rad), h.B * jnp.sin(two + h.theta_y0_rad)


def theta_b_from_biases_deg(b_x0, b_x45, b_y0, b_y45):
    """θ_B from four measured biases: tan 2θ_B = (B_x(0) − B_y(0)) / (B_y(π/4) − B_x(π/4)) (eq. 20) [°]."""
    return _half_atan_deg(b_x0 - b_y0, b_y45 - b_x45)


def sigma_differential(sigma_x, sigma_y, rho):
    """Noise of the differential channel in rate units, σ_{y−x} = ½√(σ_x² + σ_y² − 2ρσ_xσ_y) (eq. 17).

    σ_x, σ_y are the channel noises in rate units; the ½ is MK_{y−x} ≈ 2MK. Below min(σ_x, σ_y)
    when ρ > 0.
    """
    return 0.5 * (sigma_x**2 + sigma_y**2 - 2.0 * rho * sigma_x * sigma_y) ** 0.5


def derived(q: Products) -> dict:
    """Gauge-invariant quantities reported by `gyroid fit`: name → value (units in `DERIVED_UNITS`)."""
    mkd = mk_d(q)
    bd = differential_bias_at_mk(q)
    mk_x0, mk_y0 = scale_factors(q, 0.0)
    b_x0, b_y0 = biases(q, 0.0)
    return {
        "theta_mk_deg": theta_mk_deg(q),
        "theta_b_deg": theta_b_deg(q),
        "theta0_y_deg": theta0_y_deg(q),
        "theta0_x_deg": theta0_x_deg(q),
        "mk_d": mkd,
        "mk_at_theta_mk": 0.5 * mkd,
        "diff_bias_at_mk": bd,
        "diff_bias_at_mk_dps": bd / mkd,
        "sum_at_mk": sum_at_mk(q),
        "mk_y_0": mk_y0,
        "b_x_0": b_x0,
        "b_y_0": b_y0,
        "v_y_0_dps": b_y0 / mk_y0,
    }


DERIVED_UNITS = {
    "theta_mk_deg": "deg",
    "theta_b_deg": "deg (mod 90)",
    "theta0_y_deg": "deg (mod 90)",
    "theta0_x_deg": "deg (mod 90)",
    "mk_d": "output/(deg/s)",
    "mk_at_theta_mk": "output/(deg/s)",
    "diff_bias_at_mk": "output",
    "diff_bias_at_mk_dps": "deg/s",
    "sum_at_mk": "output",
    "mk_y_0": "output/(deg/s)",
    "b_x_0": "output",
    "b_y_0": "output",
    "v_y_0_dps": "deg/s (B_y(0)/MK_y(0), Earth rate not subtracted)",
}

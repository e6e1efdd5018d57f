"""The measurement model and the polynomial temperature model in casadi symbolics.

The same equations as `gyroid.model` (seed eqs. 12–15; conventions there: θ in mechanical degrees,
Ω in °/s, products in report units), written with casadi operations so that `gyroid schedule` and
`gyroid design` get exact derivatives and sparse Hessians from casadi instead of calling JAX through
a callback (measured 20× slower: docs/numerics.md). Every function accepts casadi
SX/MX/DM or plain floats / numpy arrays (evaluated with numpy then; casadi's ``*`` and ``/`` are
element-wise), and
tests/test_casadi_model.py checks outputs and gradients against the JAX model at random points.

``q`` is the sequence of the six products (k_D_x, k_D_y, D_x_d_xx, D_y_d_yy, D_x_d_xy, D_y_d_xy).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .constants import DEG


def _s2c2(theta_deg):
    """sin 2θ, cos 2θ: numpy for numbers and arrays (fast, keeps shapes), casadi for symbols."""
    x = 2 * DEG * theta_deg
    if isinstance(x, (int, float, np.ndarray, np.generic)):
        return np.sin(x), np.cos(x)
    return ca.sin(x), ca.cos(x)


def scale_factors(q, theta_deg):
    """MK_x = 2kD_y sin 2θ, MK_y = 2kD_x cos 2θ [output/(°/s)] (seed eq. 13)."""
    s2, c2 = _s2c2(theta_deg)
    return 2 * q[1] * s2, 2 * q[0] * c2


def biases(q, theta_deg):
    """B_x = D_x d_xx cos 2θ + D_y d_xy sin 2θ, B_y = D_y d_yy sin 2θ + D_x d_xy cos 2θ [output] (eq. 13)."""
    s2, c2 = _s2c2(theta_deg)
    return q[2] * c2 + q[5] * s2, q[3] * s2 + q[4] * c2


def outputs(q, theta_deg, rate_dps):
    """z_x = −MK_x Ω + B_x, z_y = +MK_y Ω + B_y [output] (seed eq. 12)."""
    mk_x, mk_y = scale_factors(q, theta_deg)
    b_x, b_y = biases(q, theta_deg)
    return -mk_x * rate_dps + b_x, mk_y * rate_dps + b_y


def differential_bias_dps(q, theta_deg):
    """Bias of the differential channel in rate units, (B_y − B_x)/(MK_x + MK_y) [°/s]."""
    mk_x, mk_y = scale_factors(q, theta_deg)
    b_x, b_y = biases(q, theta_deg)
    return (b_y - b_x) / (mk_x + mk_y)


def leakage_dps(q, theta_deg, disturbance_dps):
    """Common-mode disturbance δ leaking into Y − X: δ(MK_y − MK_x)/(MK_x + MK_y) [°/s].

    A disturbance that acts on both channels like a rate δ through their own scale factors, with the
    same sign in output units, cancels in z_y − z_x only where MK_x = MK_y (θ_MK).
    """
    mk_x, mk_y = scale_factors(q, theta_deg)
    return disturbance_dps * (mk_y - mk_x) / (mk_x + mk_y)


def differential_arw2(q, theta_deg, noise):
    """Allan variance at τ = 1 s of (Y − X)/(MK_x + MK_y) [(°/s)²], for a `gyroid.noisemodel.ChannelNoise`:
    the white part is eq. 17 with σ in output units, (σ_x² + σ_y² − 2ρσ_xσ_y)/f_s (the squared angle random
    walk), and the fit's bias drift adds F_x² + F_y² (flicker floors) and (q_x² + q_y²)·τ/3 (random walks;
    independent channels) [output²]; all over (MK_x + MK_y)²."""
    mk_x, mk_y = scale_factors(q, theta_deg)
    drift = noise.flicker_x**2 + noise.flicker_y**2 + (noise.rw_x**2 + noise.rw_y**2) / 3.0
    return (noise.difference_variance() / noise.sample_rate_hz + drift) / (mk_x + mk_y) ** 2


def theta_b_deg(q):
    """Zero-differential-bias angle, tan 2θ_B = (D_x d_xx − D_x d_xy)/(D_y d_yy − D_y d_xy) (seed eq. 14) [°]."""
    return 0.5 * ca.atan((q[2] - q[4]) / (q[3] - q[5])) / DEG


def theta_mk_deg(q):
    """Equal-scale-factor angle, tan 2θ_MK = kD_x / kD_y (seed eq. 14) [°]."""
    return 0.5 * ca.atan2(q[0], q[1]) / DEG


def products_poly(coef, temperature_c, t_ref_c: float, t_scale_c: float):
    """Products at T from SI parameters p_i(T) = Σ_j c_ij τ^j, τ = (T − T_ref)/T_scale (`gyroid.temperature`).

    `coef`: a 6 × m casadi matrix or numpy array in `Params` order (k, D_x, D_y, d_xx, d_yy, d_xy).
    """
    tau = (temperature_c - t_ref_c) / t_scale_c
    p = [sum(coef[i, j] * tau**j for j in range(coef.shape[1])) for i in range(6)]
    k, d_x, d_y, d_xx, d_yy, d_xy = p
    return [k * d_x * DEG, k * d_y * DEG, d_x * d_xx, d_y * d_yy, d_x * d_xy, d_y * d_xy]

"""The casadi model equals the JAX model: outputs and gradients at random points."""

import casadi as ca
import numpy as np
import pytest

from gyroid import casadi_model as C
from gyroid.noisemodel import ChannelNoise
from gyroid import model
from gyroid._jax import jax, jnp
from gyroid.model import Products
from gyroid.params import Params


def _random_products(rng):
    kdx, kdy = rng.uniform(0.002, 0.02, 2)
    dxy = rng.uniform(-0.5, 0.5)
    return np.array([kdx, kdy, rng.uniform(-3, 3), rng.uniform(-3, 3), dxy, dxy * kdy / kdx])


def _jax_terms(q, th, w, dist, sx, sy, rho, fs):
    P = Products(*q)
    z_x, z_y = model.outputs(P, th, w)
    mk_x, mk_y = model.scale_factors(P, th)
    b_x, b_y = model.biases(P, th)
    s = mk_x + mk_y
    return jnp.stack([z_x, z_y, (b_y - b_x) / s, dist * (mk_y - mk_x) / s,
                      (sx**2 + sy**2 - 2 * rho * sx * sy) / (s**2 * fs)])


def test_measurement_model_and_gradients_match_jax():
    rng = np.random.default_rng(0)
    q, th, w = ca.SX.sym("q", 6), ca.SX.sym("th"), ca.SX.sym("w")
    dist, sx, sy, rho, fs = 0.7, 0.3, 0.4, 0.6, 500.0
    z_x, z_y = C.outputs(q, th, w)
    e = ca.vertcat(z_x, z_y, C.differential_bias_dps(q, th), C.leakage_dps(q, th, dist),
                   C.differential_arw2(q, th, ChannelNoise(sx, sy, rho, fs)))
    x = ca.vertcat(q, th, w)
    f = ca.Function("f", [x], [e, ca.jacobian(e, x)])
    jf = jax.jit(lambda v: _jax_terms(v[:6], v[6], v[7], dist, sx, sy, rho, fs))
    jj = jax.jit(jax.jacfwd(lambda v: _jax_terms(v[:6], v[6], v[7], dist, sx, sy, rho, fs)))
    for _ in range(50):
        v = np.r_[_random_products(rng), rng.uniform(2, 43), rng.uniform(-100, 100)]
        val, jac = (np.asarray(a) for a in f(v))
        np.testing.assert_allclose(val.ravel(), np.asarray(jf(jnp.asarray(v))), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(jac, np.asarray(jj(jnp.asarray(v))), rtol=1e-10, atol=1e-12)


def test_polynomial_temperature_model_and_gradients_match_jax():
    from gyroid.temperature import TemperatureModel

    rng = np.random.default_rng(1)
    m, t_ref, t_scale = 3, 15.0, 55.0
    tm = TemperatureModel("poly", m - 1, t_ref, t_scale)
    c, T = ca.SX.sym("c", 6, m), ca.SX.sym("T")
    e = ca.vertcat(*C.products_poly(c, T, t_ref, t_scale))
    x = ca.vertcat(ca.vec(c), T)
    f = ca.Function("f", [x], [e, ca.jacobian(e, x)])

    def jax_products(v):
        coef = v[:-1].reshape(m, 6).T            # casadi's vec is column-major
        b = jnp.stack([((v[-1] - t_ref) / t_scale) ** j for j in range(m)])
        return jnp.stack(model.products(Params(*(coef @ b))))

    for _ in range(30):
        coef = np.array([0.6, 1.0, 0.9, 2.0, 1.5, 0.2])[:, None] * (1 + 0.05 * rng.standard_normal((6, m)))
        v = np.r_[coef.T.ravel(), rng.uniform(-40, 85)]
        val, jac = (np.asarray(a) for a in f(v))
        np.testing.assert_allclose(val.ravel(), np.asarray(jax_products(jnp.asarray(v))), rtol=1e-12)
        np.testing.assert_allclose(jac, np.asarray(jax.jacfwd(jax_products)(jnp.asarray(v))), rtol=1e-10, atol=1e-14)
        # and the numpy basis the fitter uses gives the same products
        p_np = coef @ tm.basis(np.array([v[-1]]))[0]
        np.testing.assert_allclose(val.ravel(), np.asarray(model.products(Params(*p_np))), rtol=1e-12)


def test_differential_noise_term_is_the_allan_variance_at_one_second():
    """With the fit's drift, the schedule's noise term is the Allan variance at τ = 1 s of the differential
    channel: checked on white + flicker + random-walk records of the independent generator (2000 s at
    50 Hz: ~1000 one-second pairs, the Allan variance to ~5 %)."""
    from data_synth.realistic import Noise
    from tests.test_realistic_generator import noise_record

    fs, sx, sy, rho, fl, q = 50.0, 0.02, 0.025, 0.5, 5e-3, 3e-3
    x, y = noise_record(Noise(sx, sy, rho, flicker_x=fl, flicker_y=fl, rw_x=q, rw_y=q), seed=31, fs=fs,
                        seconds=2000.0)
    prod = np.array([0.01, 0.012, 0.1, 0.2, 0.05, 0.06])
    th = 20.0
    mk_x, mk_y = (float(v) for v in model.scale_factors(Products(*prod), th))
    d = (y - x) / (mk_x + mk_y)
    m = d[: len(d) // 50 * 50].reshape(-1, 50).mean(axis=1)
    avar = 0.5 * np.mean(np.diff(m) ** 2)
    noise = ChannelNoise(sx, sy, rho, fs, flicker_x=fl, rw_x=q, flicker_y=fl, rw_y=q)
    want = float(C.differential_arw2(prod, th, noise))
    assert avar == pytest.approx(want, rel=0.15)
    assert want > 1.5 * float(C.differential_arw2(prod, th, ChannelNoise(sx, sy, rho, fs)))

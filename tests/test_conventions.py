"""Each stated convention, tested: angle units and period, sign of Ω, Earth rate, k and product units."""

import math

import numpy as np
import pytest

from data_synth import turntable_log
from gyroid import model as M
from gyroid.constants import EARTH_RATE_DPS, earth_rate_dps
from gyroid.fitting import fit_turntable
from gyroid.io import Log
from gyroid.params import Params
from gyroid.reduction import plateaus

P = Params(k=0.6, D_x=0.8, D_y=0.7, d_xx=2.3, d_yy=1.8, d_xy=0.24)


def test_theta_in_degrees_with_period_180():
    q = M.products(P)
    th = np.linspace(-30, 200, 47)
    for f in (M.scale_factors, M.biases):
        a, b = f(q, th), f(q, th + 180.0)
        np.testing.assert_allclose(a, b, atol=1e-12)
        c = f(q, th + 90.0)  # a quarter period flips the sign of every sinusoid of 2θ
        np.testing.assert_allclose(np.array(c), -np.array(a), atol=1e-12)
    # θ = 45° is the Y_in electrode: only X sees the rate, MK_x = 2kD_y
    mk_x, mk_y = M.scale_factors(q, 45.0)
    assert float(mk_x) == pytest.approx(2 * 0.6 * 0.7 * math.pi / 180) and abs(float(mk_y)) < 1e-15


def test_sign_of_rate():
    """Positive Ω: z_y rises and z_x falls (X gives −Ω, Y gives +Ω, docs/physics.md §1)."""
    q = M.products(P)
    zx0, zy0 = M.outputs(q, 20.0, 0.0)
    zx1, zy1 = M.outputs(q, 20.0, 1.0)
    assert zy1 > zy0 and zx1 < zx0
    assert float(M.differential(q, 20.0, 1.0) - M.differential(q, 20.0, 0.0)) > 0
    # the sum channel at θ_MK has no rate term
    th = M.theta_mk_deg(q)
    assert float(M.sum_channel(q, th, 60.0)) == pytest.approx(float(M.sum_channel(q, th, -60.0)), rel=1e-12)


def test_product_units():
    q = M.products(P)
    assert q.k_D_x == pytest.approx(0.6 * 0.8 * math.pi / 180)  # output per °/s
    assert q.D_x_d_xx == pytest.approx(0.8 * 2.3)


def test_earth_rate_values():
    assert EARTH_RATE_DPS * 3600 == pytest.approx(15.041, abs=1e-3)
    assert earth_rate_dps(90.0) == pytest.approx(0.0041781, rel=1e-4)
    assert earth_rate_dps(-50.45) == pytest.approx(-earth_rate_dps(50.45))
    assert earth_rate_dps(0.0) == 0.0
    with pytest.raises(ValueError):
        earth_rate_dps(91)


def test_fit_adds_the_earth_rate(paper_device):
    """A log made at φ = 90° (Ω = table + Ω_E): the fit recovers truth only when it adds Ω_E sin φ.

    Omitting the Earth rate biases d_xy-like terms (it looks like +d_xy in Y and −d_xy in X, which
    the model's constraint cannot absorb); subtracting it (φ = −90°) doubles that error.
    """
    cols = turntable_log(paper_device, seed=5, latitude_deg=90.0, sample_rate_hz=50.0)
    pl = plateaus(Log.from_columns(cols))
    fits = {lat: fit_turntable(pl, {"k": 0.6}, latitude_deg=lat) for lat in (90.0, None, -90.0)}
    b_true = 0.186
    err = {lat: f.derived["b_y_0"] - b_true for lat, f in fits.items()}
    se = fits[90.0].derived_stderr["b_y_0"]
    assert abs(err[90.0]) < 4 * se
    assert abs(err[None]) > 8 * se
    assert err[-90.0] == pytest.approx(2 * err[None], abs=4 * se)

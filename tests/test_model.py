"""Closed forms of docs/physics.md §3–§4 against the paper's numbers and against brute-force roots.

The brute-force side uses `data_synth.turntable.steady_outputs`, a separate numpy implementation
of seed eq. (12), and scipy's brentq: nothing here compares gyroid.model with itself.
"""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from data_synth.turntable import steady_outputs
from gyroid import model as M
from gyroid.constants import earth_rate_dps
from gyroid.params import Params


def random_devices(n=20, seed=3):
    g = np.random.default_rng(seed)
    for _ in range(n):
        yield {"k": g.uniform(0.3, 0.9), "D_x": g.uniform(0.5, 2.0), "D_y": g.uniform(0.5, 2.0),
               "d_xx": g.uniform(0.5, 3.0), "d_yy": g.uniform(0.5, 3.0), "d_xy": g.uniform(-0.8, 0.8)}


def q_of(p):
    return M.products(Params(**p))


def numeric_root(f, centre_deg):
    """Root of f(θ) in the 90°-wide window (mod 90°) where the closed form's principal value lies."""
    grid = np.linspace(centre_deg - 44.9, centre_deg + 44.9, 2001)
    v = np.array([f(t) for t in grid])
    i = np.flatnonzero(np.sign(v[:-1]) != np.sign(v[1:]))
    roots = [brentq(f, grid[j], grid[j + 1], xtol=1e-13) for j in i]
    return min(roots, key=lambda r: abs(r - centre_deg))


def sf(p, th):
    """Scale factors per rad/s from the independent outputs: MK_x = −∂z_x/∂Ω, MK_y = ∂z_y/∂Ω."""
    zx1, zy1 = steady_outputs(p, th, 1.0 / M.DEG)
    zx0, zy0 = steady_outputs(p, th, 0.0)
    return -(zx1 - zx0), zy1 - zy0


@pytest.mark.parametrize("p", list(random_devices()))
def test_special_angles_are_roots_of_independent_model(p):
    q = q_of(p)
    th_mk = float(M.theta_mk_deg(q))
    assert abs(numeric_root(lambda t: np.subtract(*sf(p, t)), th_mk) - th_mk) < 1e-9
    bias = lambda t: steady_outputs(p, t, 0.0)  # noqa: E731
    th_b = float(M.theta_b_deg(q))
    assert abs(numeric_root(lambda t: bias(t)[0] - bias(t)[1], th_b) - th_b) < 1e-9
    th0 = float(M.theta0_y_deg(q))
    assert abs(numeric_root(lambda t: bias(t)[1], th0) - th0) < 1e-9
    thx = float(M.theta0_x_deg(q))
    assert abs(numeric_root(lambda t: bias(t)[0], thx) - thx) < 1e-9
    # At θ_MK both scale factors are equal and have the sign of k_D_x·k_D_y (atan2 branch).
    mx, my = sf(p, th_mk)
    assert mx > 0 and my > 0


@pytest.mark.parametrize("p", list(random_devices(8, seed=5)))
def test_eq20_from_four_biases_equals_eq14(p):
    bx0, by0 = steady_outputs(p, 0.0, 0.0)
    bx45, by45 = steady_outputs(p, 45.0, 0.0)
    assert float(M.theta_b_from_biases_deg(bx0, bx45, by0, by45)) == pytest.approx(float(M.theta_b_deg(q_of(p))), abs=1e-10)


@pytest.mark.parametrize("p", list(random_devices(8, seed=6)))
def test_harmonic_bias_model_eqs_18_19(p):
    bx0, by0 = steady_outputs(p, 0.0, 0.0)
    bx45, by45 = steady_outputs(p, 45.0, 0.0)
    h = M.harmonic_bias(bx0, bx45, by0, by45)
    th = np.linspace(-90, 180, 37)
    hx, hy = M.harmonic_biases(h, th)
    bx, by = steady_outputs(p, th, 0.0)
    np.testing.assert_allclose(hx, bx, atol=1e-12)
    np.testing.assert_allclose(hy, by, atol=1e-12)


@pytest.mark.parametrize("p", list(random_devices(8, seed=7)))
def test_eq15_differential_channel_at_theta_mk(p):
    q = q_of(p)
    th = float(M.theta_mk_deg(q))
    s = math.hypot(p["D_x"], p["D_y"])
    mk_d_closed = 4 * p["k"] * p["D_x"] * p["D_y"] / s * M.DEG          # per °/s
    bias_closed = (p["d_yy"] - p["d_xx"]) * p["D_x"] * p["D_y"] / s
    for rate in (-60.0, 0.0, 13.0, 60.0):
        zx, zy = steady_outputs(p, th, rate)
        assert zy - zx == pytest.approx(mk_d_closed * rate + bias_closed, rel=1e-12, abs=1e-12)
    assert float(M.mk_d(q)) == pytest.approx(mk_d_closed, rel=1e-12)
    assert float(M.differential_bias_at_mk(q)) == pytest.approx(bias_closed, rel=1e-12, abs=1e-14)


@pytest.mark.parametrize("p", list(random_devices(8, seed=8)))
def test_corrected_eq16_sum_channel(p):
    q = q_of(p)
    th = float(M.theta_mk_deg(q))
    s = math.hypot(p["D_x"], p["D_y"])
    corrected = p["D_x"] * p["D_y"] / s * (p["d_xx"] + p["d_yy"] + 2 * p["d_xy"])
    printed = p["D_x"] * p["D_y"] / s * (p["d_xx"] + p["d_yy"]) + p["D_y"] * (p["D_x"] + p["D_y"]) / s * p["d_xy"]
    for rate in (-60.0, 0.0, 60.0):  # no rate term
        zx, zy = steady_outputs(p, th, rate)
        assert zy + zx == pytest.approx(corrected, rel=1e-12)
    assert float(M.sum_at_mk(q)) == pytest.approx(corrected, rel=1e-12)
    if abs(p["d_xy"]) > 0.05 and abs(p["D_x"] - p["D_y"]) > 0.1:
        assert abs(printed - corrected) > 1e-3 * abs(corrected)  # misprint 3 is a real error


def test_eq17_paper_numbers():
    """Seed Fig. 5: σ_x = 0.02579, σ_y = 0.030276, ρ = 0.6391 → eq. 17 gives 0.01208 (paper prints 0.0127)."""
    s = float(M.sigma_differential(0.02579, 0.030276, 0.6391))
    assert s == pytest.approx(0.01208, abs=5e-6)
    assert abs(s - 0.0127) > 5e-4
    assert s == pytest.approx(0.012016, rel=0.01)  # the measured σ_{y−x}
    assert s < min(0.02579, 0.030276)


def test_eq17_sampling_statistics():
    g = np.random.default_rng(0)
    sx, sy, rho = 0.02579, 0.030276, 0.6391
    cov = [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]
    xy = g.multivariate_normal([0, 0], cov, size=400_000)
    # rate units: X measures −Ω and Y +Ω with equal scale factor, so (y − x)/2 estimates Ω
    sample = np.std((xy[:, 1] - xy[:, 0]) / 2)
    assert sample == pytest.approx(float(M.sigma_differential(sx, sy, rho)), rel=0.005)


def test_paper_preset_reproduces_seed_targets(paper_device, true_products):
    q = M.products(Params(**paper_device.params))
    d = M.derived(q)
    assert float(d["theta_mk_deg"]) == pytest.approx(24.078, abs=1e-9)
    assert float(d["theta_b_deg"]) == pytest.approx(28.075, abs=1e-9)
    assert float(d["theta0_y_deg"]) == pytest.approx(-4.182, abs=1e-9)
    assert float(d["mk_y_0"]) == pytest.approx(0.0164, rel=1e-12)
    assert float(d["b_y_0"]) == pytest.approx(0.186, rel=1e-12)
    # docs/physics.md §7: the ideal model gives MK(θ_MK) = 0.01094 and B_x(0) = D_x d_xx ≈ 1.824
    assert float(d["mk_at_theta_mk"]) == pytest.approx(0.01094, abs=5e-6)
    assert float(d["b_x_0"]) == pytest.approx(1.824, abs=5e-4)
    np.testing.assert_allclose(np.array(q), np.array([true_products[n] for n in M.PRODUCT_NAMES]), rtol=1e-12)


def test_v_y0_and_3000x_reduction():
    """V_y(0) = 0.186/0.0164 − 0.0032 ≈ 11.33 °/s; V_y(θ₀) = 0.0001064/0.01631 − 0.0032 ≈ 0.0033 °/s."""
    v0 = M.rate_bias_dps(0.186, 0.0164, 0.0032)
    v_theta0 = M.rate_bias_dps(0.0001064, 0.01631, 0.0032)
    assert v0 == pytest.approx(11.33, abs=0.01)
    assert v_theta0 == pytest.approx(0.0033, abs=0.0001)
    assert v0 / v_theta0 > 3000
    # and the Kyiv Earth rate is the paper's 0.0032 °/s
    assert earth_rate_dps(50.45) == pytest.approx(0.0032, abs=3e-5)


def test_theta0_by_linear_interpolation_like_the_paper(paper_device):
    """The paper finds θ₀ ≈ −4.18° by linear interpolation of B_y between measured angles (−4.5° and 0 here)."""
    p = paper_device.params
    _, b0 = steady_outputs(p, 0.0, 0.0)
    _, bm = steady_outputs(p, -4.5, 0.0)
    interpolated = -4.5 * b0 / (b0 - bm)
    assert interpolated == pytest.approx(-4.18, abs=0.01)
    assert float(M.theta0_y_deg(M.products(Params(**p)))) == pytest.approx(-4.182, abs=1e-6)

"""The resonator simulator against analytic results (docs/physics.md §2–§5)."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from gyroid import resonator as R
from gyroid._jax import jax, jnp

DEG = math.pi / 180
RES = R.Resonator(f_hz=100.0, tau1_s=0.5, tau2_s=0.8, theta_tau_deg=20.0, k=0.6, p_x=1.3, p_y=0.9)


def _eq12(g, th, rate):
    s2, c2, w = math.sin(2 * th * DEG), math.cos(2 * th * DEG), rate * DEG
    return np.array([-2 * g["k"] * g["D_y"] * s2 * w + g["D_x"] * g["d_xx"] * c2 + g["D_y"] * g["d_xy"] * s2,
                     2 * g["k"] * g["D_x"] * c2 * w + g["D_y"] * g["d_yy"] * s2 + g["D_x"] * g["d_xy"] * c2])


@pytest.mark.parametrize("th,rate", [(24.0, 0.0), (24.0, 60.0), (10.0, -30.0), (37.0, 100.0)])
def test_closed_loop_steady_state_is_eq12(th, rate):
    """D_x ≠ D_y (P_x = 1.3, P_y = 0.9), d_xy ≠ 0, frequency split trimmed by the quadrature loops."""
    r = RES._replace(df_hz=0.05, theta_omega_deg=-15.0)
    loops = R.default_loops(r)
    g = R.model_gains(r)
    assert g["D_x"] != g["D_y"] and abs(g["d_xy"]) > 0.1
    _, S = R.simulate(r, loops, "differential", th, rate, 5.0, record_every=64)
    z = np.asarray(R.differential_outputs(r, loops, th, S))[-50:].mean(axis=0)
    np.testing.assert_allclose(z, _eq12(g, th, rate), rtol=1e-4)


def test_whole_angle_precession_is_minus_half_k_omega():
    """Isotropic damping, no split: the mechanical wave angle precesses at θ̇ = −(k/2)Ω (docs/physics.md §5)."""
    r = RES._replace(tau1_s=0.6, tau2_s=0.6)
    loops = R.default_loops(r)
    rate = 90.0
    t, S = R.simulate(r, loops, "whole_angle", 10.0, rate, 1.0, record_every=4)
    S, t = np.asarray(S), np.asarray(t)
    # the line of motion in the (x, y) plane at the displacement peaks; x ∝ cos 2θ, so θ is half its angle
    amp = np.hypot(S[:, 0], S[:, 1])
    peaks = np.flatnonzero((amp[1:-1] > amp[:-2]) & (amp[1:-1] >= amp[2:])) + 1
    pattern = np.unwrap(2 * np.arctan(S[peaks, 1] / S[peaks, 0])) / 2       # in (x, y): rotates at −kΩ
    theta_mech = np.degrees(pattern) / 2
    # the loops' angle is electrical: mechanically tan 2θ_m = (P_x/P_y) tan 2θ_e (module docstring)
    start = 0.5 * math.degrees(math.atan(r.p_x / r.p_y * math.tan(20.0 * DEG)))
    assert theta_mech[0] == pytest.approx(start, abs=0.1)
    slope = np.polyfit(t[peaks], theta_mech, 1)[0]
    assert slope == pytest.approx(-0.5 * r.k * rate, rel=2e-3)


def test_ringdown_envelope_follows_expm():
    """Drive off, Ω = 0, no split: in-phase amplitudes follow expm(−C t/2) a₀ (seed eq. 3)."""
    r = RES
    loops = R.default_loops(r)
    a0 = np.array([0.8, -0.5])
    w = 2 * math.pi * r.f_hz
    s0 = jnp.concatenate([jnp.zeros(2), jnp.asarray(w * a0), jnp.zeros(12)])
    t, S = R.simulate(r, loops, "ringdown", 0.0, 0.0, 1.5, s0=s0)
    S = np.asarray(S)
    C = np.asarray(R.damping_matrix(r))
    for ax in (0, 1):
        tm, xs, _ = R.in_phase_components(np.asarray(t), S[:, ax], r.f_hz)
        want = np.array([expm(-C * tt / 2) @ a0 for tt in tm])[:, ax]
        # from the second period on (the first lacks the t = 0 sample): exact to O((d/ω)²)
        np.testing.assert_allclose(xs[1:], want[1:], atol=1e-4 * np.abs(a0).max())


def test_frequency_split_with_quadrature_loop_off_grows_quadrature():
    """Averaging: Ẋ_c = [(K − ω²) Q_s]_x / (2ω) − [(C + Γ)Q_c]_x/2; its sign follows the split (x stiffer: X_c falls)."""
    r = RES._replace(df_hz=0.2, theta_omega_deg=0.0)          # θ_ω = 0: x is the f₁ (stiffer) axis
    loops = R.default_loops(r, quadrature_on=False)
    t, S = R.simulate(r, loops, "differential", 20.0, 0.0, 0.3)
    S, t = np.asarray(S), np.asarray(t)
    w = 2 * math.pi * r.f_hz
    K, C = np.asarray(R.stiffness_matrix(r)), np.asarray(R.damping_matrix(r))
    comps = [R.in_phase_components(t, S[:, ax], r.f_hz) for ax in (0, 1)]
    tm = comps[0][0]
    Qs = np.stack([comps[0][1], comps[1][1]])
    Qc = np.stack([comps[0][2], comps[1][2]])
    want = ((K - w**2 * np.eye(2)) @ Qs)[0] / (2 * w) - (C @ Qc)[0] / 2
    got = np.gradient(Qc[0], tm)
    sel = slice(2, len(tm) - 2)                               # interior periods (the first lacks t = 0)
    assert np.all(want[sel] < 0) and np.all(Qc[0][sel] < 0)
    np.testing.assert_allclose(got[sel], want[sel], rtol=0.03)


def test_averaged_model_agrees_with_the_full_simulator():
    r = RES._replace(df_hz=0.05, theta_omega_deg=30.0)
    loops = R.default_loops(r)
    th, rate = 24.0, 60.0
    t, S = R.simulate(r, loops, "differential", th, rate, 3.0, record_every=64)
    ta, Sa = R.simulate_averaged(r, loops, "differential", th, rate, 3.0)
    z, za = (np.asarray(R.differential_outputs(r, loops, th, x)) for x in (S, Sa))
    za_at = np.stack([np.interp(np.asarray(t), np.asarray(ta), za[:, i]) for i in (0, 1)], axis=1)
    scale = np.abs(z[-1]).max()
    err = np.abs(z - za_at).max(axis=1) / scale
    assert err.max() < 1.5e-2 and err[np.asarray(t) > 0.5].max() < 1e-3     # transients: O(bandwidth/ω)
    np.testing.assert_allclose(za[-1], z[-50:].mean(axis=0), rtol=1e-4)
    _, Sl = R.simulate_averaged(r, loops, "differential", th, rate, 20.0, dt_s=5e-3)   # long: the slow integrator mode
    zl = np.asarray(R.differential_outputs(r, loops, th, Sl))[-1]
    np.testing.assert_allclose(zl, _eq12(R.model_gains(r), th, rate), rtol=1e-8)     # averaging is exact here


def test_grad_through_a_simulation_matches_finite_differences():
    loops = R.default_loops(RES)

    def z_y(tau1):
        r = RES._replace(tau1_s=tau1)
        _, S = R.simulate(r, loops, "differential", 24.0, 30.0, 0.4, steps_per_period=32, record_every=32)
        return R.differential_outputs(r, loops, 24.0, S)[-1, 1]

    g = float(jax.grad(z_y)(0.5))
    h = 1e-5
    fd = (float(z_y(0.5 + h)) - float(z_y(0.5 - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-6)


def test_forcer_gains_scale_each_channel():
    """G_x ≠ G_y: the drives, hence z_x and z_y, carry 1/G_x and 1/G_y on top of eq. (12) with G = 1."""
    base = RES
    r = RES._replace(g_x=1.25, g_y=0.8)
    loops = R.default_loops(r)
    th, rate = 24.0, 40.0
    _, S = R.simulate_averaged(r, loops, "differential", th, rate, 20.0, dt_s=5e-3)
    z = np.asarray(R.differential_outputs(r, loops, th, S))[-1]
    np.testing.assert_allclose(z, _eq12(R.model_gains(base), th, rate) / [1.25, 0.8], rtol=1e-8)
    with pytest.raises(ValueError, match="forcer gains differ"):
        R.model_gains(r)


def test_temperature_profile_is_followed_quasi_statically():
    """A slow ramp (−20 → +60 °C over 200 s) with temperature coefficients on τ₁, τ₂, k and P_y: the outputs track
    eq. (12) of the instantaneous parameters. The output normalisation P_xP_y/(ωa) is the electronics' fixed
    constant at T₀, so D_x = P_x0 P_y0/P_x(T) and D_y = P_x0 P_y0/P_y(T)."""
    tempco = {"tau1_s": -3e-3, "tau2_s": -2e-3, "k": -1e-4, "p_y": 2e-4}
    loops = R.default_loops(RES)
    th, rate, dt = 24.0, 60.0, 1e-2
    n = int(200.0 / dt)
    T = np.linspace(-20.0, 60.0, n)
    _, S = R.simulate_averaged(RES, loops, "differential", th, rate, 200.0, dt, temperature_c=T, tempco=tempco)
    z = np.asarray(R.differential_outputs(RES, loops, th, S))
    for i in (n // 2, n - 1):
        rT = R.at_temperature(RES, tempco, T[i])
        g = R.model_gains(rT)
        g["D_x"], g["D_y"] = RES.p_x * RES.p_y / rT.p_x, RES.p_x * RES.p_y / rT.p_y
        np.testing.assert_allclose(z[i], _eq12(g, th, rate), rtol=2e-4)
    assert abs(z[-1, 0] - z[n // 2, 0]) > 0.01 * abs(z[-1, 0])        # the ramp did move the outputs


def test_whole_angle_quadrature_loop_holds_the_wave_straight():
    """A 0.05 Hz split makes the free wave elliptic (quadrature); the whole-angle quadrature loop nulls it,
    in the averaged and in the full model, and the wave still precesses at ≈ −(k/2)Ω."""
    r = RES._replace(tau1_s=0.6, tau2_s=0.6, df_hz=0.05, theta_omega_deg=10.0)

    def quadrature(S):
        S = np.asarray(S)
        Qr, Qi = S[:, [8, 10]] / [r.p_x, r.p_y], S[:, [9, 11]] / [r.p_x, r.p_y]     # demodulated, mechanical
        phi = np.arctan2(Qr[:, 1], Qr[:, 0])
        return np.abs(np.sum(Qi * np.stack([-np.sin(phi), np.cos(phi)], axis=1), axis=1)), phi

    peak = {}
    for on in (True, False):
        loops = R.default_loops(r, quadrature_on=on)
        t, S = R.simulate_averaged(r, loops, "whole_angle", 10.0, 90.0, 4.0)
        q, phi = quadrature(S)
        peak[on] = q[len(q) // 4:].max()
        slope = np.polyfit(np.asarray(t), np.degrees(np.unwrap(2 * phi) / 2) / 2, 1)[0]
        assert slope == pytest.approx(-0.5 * r.k * 90.0, rel=0.02)
    assert peak[True] < 0.1 * peak[False]
    loops = R.default_loops(r)
    _, S = R.simulate(r, loops, "whole_angle", 10.0, 90.0, 1.0, record_every=16)
    q, _ = quadrature(S)
    assert q[len(q) // 2:].max() < 0.1 * peak[False]


def test_full_and_averaged_models_follow_the_same_temperature_and_rate_profiles():
    tempco = {"tau1_s": -3e-3, "tau2_s": -2e-3, "k": -1e-4, "p_y": 2e-4}
    loops = R.default_loops(RES)
    th = 24.0
    temp = lambda t: 25.0 + 20.0 * t          # noqa: E731  (+40 °C over 2 s: fast, to exercise it)
    rate = lambda t: 30.0 * jnp.sin(2 * jnp.pi * 0.5 * t)  # noqa: E731
    t, S = R.simulate(RES, loops, "differential", th, 0.0, 2.0, record_every=64, rate_of=rate, temperature_of=temp,
                      tempco=tempco)
    dt = 1e-3
    ta = dt * (1 + np.arange(2000))
    _, Sa = R.simulate_averaged(RES, loops, "differential", th, np.asarray(rate(ta - dt)), 2.0, dt,
                                temperature_c=np.asarray(temp(ta - dt)), tempco=tempco)
    z, za = (np.asarray(R.differential_outputs(RES, loops, th, x)) for x in (S, Sa))
    za_at = np.stack([np.interp(np.asarray(t), ta, za[:, i]) for i in (0, 1)], axis=1)
    sel = np.asarray(t) > 0.5
    assert np.max(np.abs(z - za_at)[sel]) < 2e-3 * np.abs(z).max()
    assert np.ptp(z[sel, 1]) > 0.1                                # the rate profile shows in z_y

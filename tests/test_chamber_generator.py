"""The independent chamber generator (data_synth/chamber.py) against closed forms.

Expected values are written out here from docs/physics.md §3–§6 and the module's stated laws;
the lag is checked against the analytic solutions of τ dT_r/dt = T_ch − T_r. Nothing here
imports gyroid.
"""

import math

import numpy as np
import pytest

from data_synth import realistic
from data_synth.chamber import (
    K_B_EV,
    Law,
    Laws,
    Plan,
    Programme,
    arrhenius_laws,
    chamber_log,
    differential_bias_dps,
    knee_for_theta_b_step,
    knee_laws,
    polynomial_laws,
    ramp_programme,
    resonator_temperature,
    soak_programme,
    truth_angles,
)
from data_synth.chamber import _lag_superposition
from data_synth.realistic import TRUTH_PAPER, Noise

EARTH_DPS = 15.041067 / 3600.0
SCHEMA = ["time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y"]


def closed_form(p, theta_deg, omega_dps):
    """physics.md §3, eqs. 12–13, written out."""
    c, s = np.cos(np.radians(2 * theta_deg)), np.sin(np.radians(2 * theta_deg))
    z_x = -2 * p["k_D_y"] * s * omega_dps + p["D_x_d_xx"] * c + p["D_y_d_xy"] * s
    z_y = 2 * p["k_D_x"] * c * omega_dps + p["D_y_d_yy"] * s + p["D_x_d_xy"] * c
    return z_x, z_y


def written_out_products(laws, t):
    """Products from the parameters, physics.md §11: k·D·π/180 and D·d."""
    q = {n: float(getattr(laws, n)(t, laws.t0_c)) for n in ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy")}
    return {
        "k_D_x": q["k"] * q["D_x"] * math.pi / 180, "k_D_y": q["k"] * q["D_y"] * math.pi / 180,
        "D_x_d_xx": q["D_x"] * q["d_xx"], "D_y_d_yy": q["D_y"] * q["d_yy"],
        "D_x_d_xy": q["D_x"] * q["d_xy"], "D_y_d_xy": q["D_y"] * q["d_xy"],
    }, q


# ---------------------------------------------------------------------------- laws and truth


def test_default_laws_are_the_paper_device_at_t0():
    for laws in (Laws(), polynomial_laws(), arrhenius_laws(0.2), knee_laws(1.0)):
        p = truth_angles(laws, 25.0)
        for n in realistic.NAMES:
            assert float(p[n]) == pytest.approx(TRUTH_PAPER[n], rel=1e-12)
        assert float(p["theta_b_deg"]) == pytest.approx(28.075, abs=1e-9)
        assert float(p["theta_mk_deg"]) == pytest.approx(24.078, abs=1e-9)
    assert Laws().k.p0 == 0.6  # the gauge of the paper preset


def test_law_forms_poly_arrhenius_knee():
    poly = Law(2.0, poly=(1e-3, -2e-5, 3e-7))
    for t in (-40.0, 0.0, 25.0, 85.0):
        d = t - 25.0
        assert float(poly(t)) == pytest.approx(2.0 * (1 + 1e-3 * d - 2e-5 * d**2 + 3e-7 * d**3), rel=1e-14)
    e_a = 0.17
    arr = Law(3.0, e_a_ev=e_a)
    for t1, t2 in ((-40.0, 85.0), (0.0, 25.0), (10.0, 60.0)):
        expected = math.exp(e_a / 8.617333e-5 * (1 / (t1 + 273.15) - 1 / (t2 + 273.15)))
        assert float(arr(t1) / arr(t2)) == pytest.approx(expected, rel=1e-13)
    assert K_B_EV == 8.617333e-5
    assert float(arr(25.0)) == 3.0
    knee = Law(1.5, knee=0.2, t_knee_c=0.0, knee_width_c=3.0)
    for t1, t2 in ((-5.0, 7.0), (-30.0, 30.0)):
        expected = (1 + 0.2 * math.tanh(t1 / 3)) / (1 + 0.2 * math.tanh(t2 / 3))
        assert float(knee(t1) / knee(t2)) == pytest.approx(expected, rel=1e-13)
    assert float(knee(25.0)) == pytest.approx(1.5, rel=1e-15)  # normalised at T0
    both = Law(1.0, poly=(1e-3, 0, 0), e_a_ev=e_a)  # the factors multiply
    assert float(both(-10.0)) == pytest.approx(float(Law(1.0, poly=(1e-3, 0, 0))(-10.0) * arr(-10.0) / 3.0), rel=1e-14)
    with pytest.raises(ValueError):
        Law(1.0, knee=1.0)


def test_truth_agrees_with_realistic_at_scalar_temperatures():
    t_grid = np.array([-40.0, -3.0, 0.0, 2.5, 40.0, 85.0])
    for laws in (polynomial_laws(), arrhenius_laws(0.1, e_a_xy_ev=0.25, poly=True), knee_laws(1.5)):
        vec = truth_angles(laws, t_grid)
        for i, t in enumerate(t_grid):
            p, q = written_out_products(laws, t)
            assert p["D_y_d_xy"] == pytest.approx(p["D_x_d_xy"] * p["k_D_y"] / p["k_D_x"], rel=1e-12)
            for n in realistic.NAMES:
                assert vec[n][i] == pytest.approx(p[n], rel=1e-13)
            d = realistic.derived(p)
            for key in ("theta_b_deg", "theta_mk_deg", "theta0_y_deg", "theta0_x_deg", "mk_d"):
                assert vec[key][i] == pytest.approx(d[key], rel=1e-12, abs=1e-12)
            # θ_B and θ_MK mean what physics.md §4 says.
            bx, by = closed_form(p, vec["theta_b_deg"][i], 0.0)
            assert bx == pytest.approx(by, rel=1e-11)
            assert float(differential_bias_dps(laws, t, vec["theta_b_deg"][i])) == pytest.approx(0.0, abs=1e-10)
            # At θ_MK the differential bias is (d_yy − d_xx)/(4k) rad/s (§4, eq. 15).
            v = float(differential_bias_dps(laws, t, vec["theta_mk_deg"][i]))
            assert v == pytest.approx((q["d_yy"] - q["d_xx"]) / (4 * q["k"]) * 180 / math.pi, rel=1e-10)
    # Broadcasting: T and θ arrays together.
    out = differential_bias_dps(polynomial_laws(), t_grid[:, None], np.array([0.0, 10.0, 45.0])[None, :])
    assert out.shape == (t_grid.size, 3)


@pytest.mark.parametrize("step", [0.5, 2.0, -1.0])
def test_knee_for_theta_b_step_hits_the_step(step):
    w = 3.0
    s = knee_for_theta_b_step(step, w)
    base = arrhenius_laws(0.15, poly=True)
    ends = np.array([-5 * w, 5 * w])
    with_knee = truth_angles(base.with_knee(s, width_c=w), ends)["theta_b_deg"]
    without = truth_angles(base, ends)["theta_b_deg"]
    assert (with_knee[1] - with_knee[0]) - (without[1] - without[0]) == pytest.approx(step, abs=1e-6)
    assert np.sign(s) == np.sign(step)
    # knee_laws is the same construction.
    kl = knee_laws(step, w)
    assert kl.d_xx.knee == pytest.approx(s, rel=1e-12) and kl.d_xy.knee == pytest.approx(s, rel=1e-12)
    assert kl.d_yy.knee == 0.0 and kl.d_xx.t_knee_c == 0.0 and kl.d_xx.knee_width_c == w


def test_knee_with_other_width_ratio_and_laws():
    laws = polynomial_laws()
    s = knee_for_theta_b_step(2.0, 5.0, laws=laws, t_knee_c=10.0, xy_ratio=0.5)
    k = laws.with_knee(s, xy_ratio=0.5, t_knee_c=10.0, width_c=5.0)
    assert k.d_xy.knee == pytest.approx(0.5 * s, rel=1e-15)
    th = truth_angles(k, np.array([-15.0, 35.0]))["theta_b_deg"]
    th0 = truth_angles(laws, np.array([-15.0, 35.0]))["theta_b_deg"]
    assert (th[1] - th[0]) - (th0[1] - th0[0]) == pytest.approx(2.0, abs=1e-6)
    assert knee_for_theta_b_step(0.0) == 0.0
    with pytest.raises(ValueError):
        knee_for_theta_b_step(40.0)


# ---------------------------------------------------------------------------- programme and lag


def test_programme_helpers():
    p = soak_programme([25.0, -40.0, 85.0], soak_s=[100.0, 200.0, 300.0], ramp_c_per_min=2.0)
    assert p.times_s == (0.0, 100.0, 100.0 + 65 * 30, 300.0 + 65 * 30, 300.0 + 65 * 30 + 125 * 30,
                         600.0 + 65 * 30 + 125 * 30)
    assert p.temps_c == (25.0, 25.0, -40.0, -40.0, 85.0, 85.0)
    r = ramp_programme()
    assert r.duration_s == 16800.0  # 3 × 600 s soaks + 2 × 7500 s legs
    assert r.temps_c == (-40.0, -40.0, 85.0, 85.0, -40.0, -40.0)
    np.testing.assert_allclose(r(np.array([600.0, 600.0 + 3750.0, 8100.0 + 600.0 + 60.0])), [-40.0, 22.5, 84.0])
    r3 = ramp_programme(0.0, 10.0, 0.5, legs=3, soak_ends_s=(0.0, 10.0, 20.0, 30.0))
    assert r3.temps_c == (0.0, 10.0, 10.0, 0.0, 0.0, 10.0, 10.0)
    assert r3.duration_s == 3 * 1200.0 + 60.0
    with pytest.raises(ValueError):
        Programme((0.0, 5.0, 5.0), (0.0, 0.0, 10.0))  # no instantaneous steps


def test_first_order_lag_of_a_ramp_and_of_the_soak_after_it():
    tau, r, fs = 120.0, 1.7 / 60.0, 10.0  # 1.7 °C/min
    prog = Programme.start(-20.0).ramp(30.0, 1.7).soak(1500.0)  # ramp end at 1764.705… s, off the grid
    t = np.arange(int(prog.duration_s * fs)) / fs
    y = resonator_temperature(prog, t, tau)
    u = prog(t)
    t_e = prog.times_s[1]
    on = t <= t_e
    np.testing.assert_allclose(y[on], u[on] - tau * r * (1 - np.exp(-t[on] / tau)), rtol=0, atol=1e-9)
    assert u[on][-1] - y[on][-1] == pytest.approx(tau * r, rel=1e-6)  # steady lag τ·r
    assert y[0] == u[0] == -20.0
    y_e = 30.0 - tau * r * (1 - math.exp(-t_e / tau))
    after = t > t_e
    np.testing.assert_allclose(y[after], 30.0 - (30.0 - y_e) * np.exp(-(t[after] - t_e) / tau), rtol=0, atol=1e-9)
    # No lag: T_r = T_ch exactly.
    np.testing.assert_array_equal(resonator_temperature(prog, t, 0.0), u)


def test_lag_of_a_soak_step_approaches_as_one_minus_exp():
    # From a settled soak at 0 °C, a 60 °C/min ramp to 10 °C; afterwards the remaining gap decays as e^(−t/τ).
    tau, fs = 45.0, 10.0
    prog = Programme.start(0.0).soak(300.0).ramp(10.0, 60.0).soak(600.0)
    t = np.arange(int(prog.duration_s * fs)) / fs
    y = resonator_temperature(prog, t, tau)
    assert np.all(y[t <= 300.0] == 0.0)
    t_e = prog.times_s[2]
    gap_e = tau * 1.0 * (1 - math.exp(-10.0 / tau))  # after 10 s of a 1 °C/s ramp: gap τ·r·(1 − e^(−10/τ))
    sel = t >= t_e
    frac = (y[sel] - 0.0) / 10.0
    np.testing.assert_allclose(frac, 1 - gap_e / 10.0 * np.exp(-(t[sel] - t_e) / tau), rtol=0, atol=1e-11)


def test_recursion_matches_the_closed_form_and_the_two_node_model():
    prog = soak_programme([25.0, -33.3, 71.9, 0.0], soak_s=[17.3, 401.7, 250.05, 99.99], ramp_c_per_min=3.7)
    t = np.arange(int(prog.duration_s * 10.0)) / 10.0
    for tau in (0.05, 7.0, 300.0):
        y = resonator_temperature(prog, t, tau)
        np.testing.assert_allclose(y, _lag_superposition(prog, t, tau), rtol=0, atol=1e-9)
    # Two nodes: steady lag (τ1 + τ2)·r under a ramp; τ1 = τ2 is handled; T_r(0) = T_ch(0), no kink at 0.
    r, t1, t2 = 2.0 / 60.0, 80.0, 30.0
    ramp = Programme.start(0.0).ramp(200.0, 2.0)
    tt = np.arange(int(ramp.duration_s * 2.0)) / 2.0
    for a, b in ((t1, t2), (t2, t1), (50.0, 50.0)):
        y = resonator_temperature(ramp, tt, a, b)
        assert ramp(tt[-1]) - y[-1] == pytest.approx((a + b) * r, rel=1e-9)
        assert y[0] == 0.0 and y[1] < 1e-6
    # The analytic two-node ramp response with distinct τ's, written out.
    y = resonator_temperature(ramp, tt, t1, t2)
    expect = r * (tt - (t1 + t2) + (t1**2 * np.exp(-tt / t1) - t2**2 * np.exp(-tt / t2)) / (t1 - t2))
    np.testing.assert_allclose(y, expect, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------- the log


def test_noise_free_log_at_constant_temperature_is_realistic_steady_outputs():
    laws = polynomial_laws()
    log = chamber_log(laws, soak_programme([-10.0], 150.0), lag_s=60.0, noise=None, sensor_noise_c=0.0)
    assert list(log)[:6] == SCHEMA
    assert np.all(log["temperature_c"] == -10.0) and np.all(log["true_resonator_temperature_c"] == -10.0)
    p, _ = written_out_products(laws, -10.0)
    earth = EARTH_DPS * math.sin(math.radians(50.45))
    zx, zy = realistic.steady_outputs(p, log["theta_deg"], log["table_rate_dps"] + earth)
    np.testing.assert_allclose(log["z_x"], zx, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(log["z_y"], zy, rtol=1e-12, atol=1e-14)
    zx2, zy2 = closed_form(p, log["theta_deg"], log["table_rate_dps"] + earth)
    np.testing.assert_allclose(log["z_x"], zx2, rtol=1e-12, atol=1e-14)
    # No latitude: no Earth rate.
    q = chamber_log(Laws(), soak_programme([25.0], 10.0), noise=None, latitude_deg=None, sensor_noise_c=0.0)
    assert q["z_y"][0] == pytest.approx(closed_form(TRUTH_PAPER, 0.0, 60.0)[1], rel=1e-12)


def test_outputs_follow_the_resonator_temperature_not_the_sensor():
    laws = knee_laws(1.0)
    prog = Programme.start(-20.0).ramp(20.0, 4.0).soak(60.0)
    log = chamber_log(laws, prog, lag_s=90.0, noise=None, seed=1)
    t_r = log["true_resonator_temperature_c"]
    assert np.all(log["true_chamber_temperature_c"] - t_r >= -1e-12)  # heating: the resonator lags behind
    earth = EARTH_DPS * math.sin(math.radians(50.45))
    for i in (0, 777, 3001, log["time_s"].size - 1):
        p, _ = written_out_products(laws, t_r[i])
        zx, zy = closed_form(p, log["theta_deg"][i], log["table_rate_dps"][i] + earth)
        assert log["z_x"][i] == pytest.approx(zx, rel=1e-12)
        assert log["z_y"][i] == pytest.approx(zy, rel=1e-12)
    # The sensor: chamber temperature plus white noise of 0.01 °C.
    e = log["temperature_c"] - log["true_chamber_temperature_c"]
    assert e.std() == pytest.approx(0.01, rel=0.05) and abs(e.mean()) < 5 * 0.01 / math.sqrt(e.size)


def test_cycling_plan_plateaus():
    fs, dwell = 10.0, 10.0
    prog = soak_programme([25.0], 1234.5)  # 12 345 samples: 123 full plateaus and one of 45
    log = chamber_log(Laws(), prog, noise=None, sensor_noise_c=0.0)
    n = log["time_s"].size
    assert n == 12345
    np.testing.assert_array_equal(log["time_s"], np.arange(n) / fs)
    pair = np.stack([log["theta_deg"], log["table_rate_dps"]], axis=1)
    starts = np.flatnonzero(np.any(np.diff(pair, axis=0) != 0, axis=1)) + 1
    lengths = np.diff(np.concatenate(([0], starts, [n])))
    assert lengths.size == 124
    assert np.all(lengths[:-1] == int(dwell * fs)) and lengths[-1] == 45
    firsts = pair[np.concatenate(([0], starts))]
    expect = [(th, r) for th in (0.0, 11.25, 22.5, 33.75, 45.0) for r in (60.0, -60.0, 0.0)]
    np.testing.assert_array_equal(firsts[:15], expect)
    np.testing.assert_array_equal(firsts[15:30], expect)  # the cycle repeats
    # A custom plan.
    log = chamber_log(Laws(), soak_programme([25.0], 12.0), Plan((5.0, 50.0), (30.0,), 1.5), noise=None,
                      sample_rate_hz=20.0)
    np.testing.assert_array_equal(log["theta_deg"][::30], [5.0, 50.0, 5.0, 50.0, 5.0, 50.0, 5.0, 50.0])
    assert np.all(log["table_rate_dps"] == 30.0)


def test_theta_of_gives_a_held_out_log_at_a_fixed_rate():
    seen = {}

    def theta_of(time_s, temperature_c):
        seen["t"] = temperature_c
        return 20.0 + 0.1234567 * np.floor(temperature_c)

    prog = Programme.start(-5.0).ramp(5.0, 2.0).soak(30.0)
    log = chamber_log(Laws(), prog, theta_of=theta_of, seed=3, noise=None)
    np.testing.assert_array_equal(seen["t"], log["temperature_c"])  # the logged (noisy) temperature
    np.testing.assert_array_equal(log["theta_deg"], np.round(20.0 + 0.1234567 * np.floor(log["temperature_c"]), 3))
    assert np.all(log["table_rate_dps"] == 0.0)
    assert 10 <= np.unique(log["theta_deg"]).size <= 12
    log = chamber_log(Laws(), prog, theta_of=lambda t, T: 30.0, fixed_rate_dps=-5.0, noise=None)
    assert np.all(log["theta_deg"] == 30.0) and np.all(log["table_rate_dps"] == -5.0)
    with pytest.raises(ValueError):
        chamber_log(Laws(), prog, Plan(), theta_of=theta_of)


def test_seeds_streams_and_white_noise():
    prog = soak_programme([25.0, 30.0], 60.0, ramp_c_per_min=5.0)
    kw = dict(lag_s=20.0, noise=Noise(flicker_x=1e-4, rw_y=1e-5))
    a, b = chamber_log(knee_laws(), prog, seed=7, **kw), chamber_log(knee_laws(), prog, seed=7, **kw)
    assert list(a) == list(b)
    for k in a:
        assert a[k].tobytes() == b[k].tobytes()
    c = chamber_log(knee_laws(), prog, seed=8, **kw)
    for k in ("z_x", "z_y", "temperature_c"):
        assert not np.array_equal(a[k], c[k])
    # Streams are separate: the sensor noise does not depend on the output noise and vice versa.
    quiet = chamber_log(knee_laws(), prog, seed=7, lag_s=20.0, noise=None)
    assert quiet["temperature_c"].tobytes() == a["temperature_c"].tobytes()
    y1 = chamber_log(knee_laws(), prog, seed=7, lag_s=20.0, noise=Noise(rw_y=1e-5))["z_y"]
    assert y1.tobytes() == a["z_y"].tobytes()  # X's flicker on or off leaves Y bit-identical
    no_sensor = chamber_log(knee_laws(), prog, seed=7, sensor_noise_c=0.0, **kw)
    assert no_sensor["z_x"].tobytes() == a["z_x"].tobytes()
    # White noise: std per sample and correlation, on a device with zero outputs at rest.
    null = Laws.from_products({"k_D_x": 1.0, "k_D_y": 1.0, "D_x_d_xx": 0.0, "D_y_d_yy": 0.0, "D_x_d_xy": 0.0})
    log = chamber_log(null, soak_programme([25.0], 4000.0), Plan((10.0,), (0.0,)), seed=4, latitude_deg=None)
    x, y = log["z_x"], log["z_y"]
    assert x.std() == pytest.approx(3.0e-4, rel=0.03) and y.std() == pytest.approx(3.2e-4, rel=0.03)
    assert np.corrcoef(x, y)[0, 1] == pytest.approx(0.64, abs=0.02)


def test_long_log_and_two_node_columns():
    log = chamber_log(knee_laws(), ramp_programme(), lag_s=300.0, lag2_s=60.0, seed=0)
    n = log["time_s"].size
    assert n == 168000
    extras = ["true_chamber_temperature_c", "true_resonator_temperature_c", "true_case_temperature_c"]
    assert list(log) == SCHEMA + extras
    t_ch, t_r, t_case = (log[k] for k in extras)
    np.testing.assert_array_equal(t_case, resonator_temperature(ramp_programme(), log["time_s"], 300.0))
    # During the heating leg the resonator trails the case, which trails the chamber, by (τ1 + τ2)·r.
    i = 5000 * 10
    assert t_ch[i] > t_case[i] > t_r[i]
    assert t_ch[i] - t_r[i] == pytest.approx(360.0 / 60.0, rel=1e-6)


def test_settling_starts_settled_and_bad_arguments_are_refused():
    prog = soak_programme([25.0], 60.0)
    kw = dict(noise=None, sensor_noise_c=0.0)
    steady = chamber_log(Laws(), prog, **kw)
    settled = chamber_log(Laws(), prog, settling=realistic.Settling(0.5), **kw)
    assert settled["z_y"][0] == steady["z_y"][0]
    assert settled["z_y"][99] == pytest.approx(steady["z_y"][99], rel=1e-12)  # plateau 1, settled
    assert settled["z_y"][100] == pytest.approx(steady["z_y"][99], rel=1e-12)  # the switch sample
    assert settled["z_y"][199] == pytest.approx(steady["z_y"][199], abs=1e-6)
    with pytest.raises(ValueError):
        chamber_log(Laws(), prog, sample_rate_hz=0.0)
    with pytest.raises(ValueError):
        chamber_log(Laws(), prog, lag_s=-1.0)
    with pytest.raises(ValueError):
        Plan(dwell_s=0.01).columns(10, 10.0)

"""The independent turntable generator (data_synth/realistic.py) against closed forms.

The expected values here are written out from docs/physics.md §3–§6 in the test itself; they do
not call the generator's own helpers, and nothing here imports gyroid.
"""

import math

import numpy as np
import pytest
import scipy.signal

from data_synth.realistic import (
    NAMES,
    TRUTH_PAPER,
    Noise,
    ScaleFactor,
    Settling,
    derived,
    products,
    turntable_log,
)

EARTH_DPS = 15.041067 / 3600.0
LAT = 50.45
QUIET = Noise(0.0, 0.0, 0.0)
#: A device whose outputs are zero at zero rate: pure noise records.
NULL = {"k_D_x": 1.0, "k_D_y": 1.0, "D_x_d_xx": 0.0, "D_y_d_yy": 0.0, "D_x_d_xy": 0.0, "D_y_d_xy": 0.0}


def closed_form(p, theta_deg, omega_dps):
    """physics.md §3, eqs. 12–13, written out."""
    c, s = math.cos(math.radians(2 * theta_deg)), math.sin(math.radians(2 * theta_deg))
    z_x = -2 * p["k_D_y"] * s * omega_dps + p["D_x_d_xx"] * c + p["D_y_d_xy"] * s
    z_y = 2 * p["k_D_x"] * c * omega_dps + p["D_y_d_yy"] * s + p["D_x_d_xy"] * c
    return z_x, z_y


def noise_record(noise, *, seed, fs, seconds):
    log = turntable_log(
        NULL, seed=seed, sample_rate_hz=fs, thetas_deg=(0.0,), rates_dps=(0.0,), dwell_s=seconds,
        latitude_deg=None, noise=noise,
    )
    return log["z_x"], log["z_y"]


def overlapping_adev(x, fs, m):
    c = np.concatenate(([0.0], np.cumsum(x))) / fs
    d = c[2 * m :] - 2 * c[m:-m] + c[: -2 * m]
    tau = m / fs
    return math.sqrt(np.mean(d**2) / (2 * tau**2))


def test_truth_paper_hits_the_papers_targets():
    p = TRUTH_PAPER
    assert list(products(p)) == list(NAMES)
    assert 2 * p["k_D_x"] == pytest.approx(0.0164, rel=1e-12)
    assert p["D_x_d_xx"] == 1.824
    assert p["D_y_d_xy"] == pytest.approx(p["D_x_d_xy"] * p["k_D_y"] / p["k_D_x"], rel=1e-12)
    d = derived(p)
    assert d["theta_mk_deg"] == pytest.approx(24.078, abs=1e-9)
    assert d["theta_b_deg"] == pytest.approx(28.075, abs=1e-9)
    assert d["theta0_y_deg"] == pytest.approx(-4.182, abs=1e-9)
    # The angles mean what physics.md §4 says they mean, checked with the written-out equations.
    zx, zy = closed_form(p, d["theta_mk_deg"], 1.0)
    zx0, zy0 = closed_form(p, d["theta_mk_deg"], 0.0)
    assert zx0 - zx == pytest.approx(zy - zy0, rel=1e-12)  # MK_x = MK_y
    assert (zy - zy0) - (zx - zx0) == pytest.approx(d["mk_d"], rel=1e-12)  # eq. 15
    bx, by = closed_form(p, d["theta_b_deg"], 0.0)
    assert bx == pytest.approx(by, rel=1e-12)
    assert bx == pytest.approx(1.154, abs=1e-3)  # physics.md §7
    assert closed_form(p, d["theta0_y_deg"], 0.0)[1] == pytest.approx(0.0, abs=1e-12)
    assert closed_form(p, d["theta0_x_deg"], 0.0)[0] == pytest.approx(0.0, abs=1e-12)
    assert p["D_x_d_xy"] == pytest.approx(0.186, abs=5e-4)  # B_y(0), printed 0.186
    assert -45 < d["theta0_x_deg"] < 45


def test_products_fills_the_constraint_and_rejects_unknown_names():
    p = {k: v for k, v in TRUTH_PAPER.items() if k != "D_y_d_xy"}
    assert products(p)["D_y_d_xy"] == pytest.approx(TRUTH_PAPER["D_y_d_xy"], rel=1e-12)
    with pytest.raises(KeyError):
        products({**TRUTH_PAPER, "k": 0.6})


def test_noise_free_plateau_means_are_the_measurement_equations():
    thetas, rates = (0.0, 22.5, 37.0, 100.0, 171.0), (60.0, -60.0, 10.0)
    fs, dwell = 50.0, 2.0
    log = turntable_log(seed=0, sample_rate_hz=fs, thetas_deg=thetas, rates_dps=rates, dwell_s=dwell, noise=None)
    n = int(fs * dwell)
    assert len(log["time_s"]) == len(thetas) * len(rates) * n
    assert list(log) == ["time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y"]
    assert all(v.dtype == np.float64 for v in log.values())
    np.testing.assert_array_equal(log["time_s"], np.arange(log["time_s"].size) / fs)
    assert np.all(log["temperature_c"] == 25.0)
    earth = EARTH_DPS * math.sin(math.radians(LAT))
    assert earth == pytest.approx(0.00322, abs=5e-6)
    k = 0
    for th in thetas:
        for r in rates:
            sl = slice(k * n, (k + 1) * n)
            assert np.all(log["theta_deg"][sl] == th)
            assert np.all(log["table_rate_dps"][sl] == r)  # commanded, no Earth rate
            zx, zy = closed_form(TRUTH_PAPER, th, r + earth)
            np.testing.assert_allclose(log["z_x"][sl], zx, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(log["z_y"][sl], zy, rtol=1e-12, atol=1e-14)
            k += 1
    # No latitude, no Earth rate.
    log = turntable_log(seed=0, thetas_deg=(10.0,), rates_dps=(5.0,), dwell_s=0.1, latitude_deg=None, noise=None)
    assert log["z_y"][0] == pytest.approx(closed_form(TRUTH_PAPER, 10.0, 5.0)[1], rel=1e-12)


def test_default_plan():
    log = turntable_log(seed=0, noise=None)
    thetas = np.unique(log["theta_deg"])
    np.testing.assert_allclose(thetas, np.arange(40) * 4.5)
    assert log["time_s"].size == 40 * 2 * 600
    np.testing.assert_array_equal(log["table_rate_dps"][[0, 600, 1200]], [60.0, -60.0, 60.0])


def test_white_noise_std_and_correlation():
    nz = Noise(sigma_x=3e-4, sigma_y=5e-4, rho=0.64)
    x, y = noise_record(nz, seed=3, fs=100.0, seconds=1000.0)
    assert x.std() == pytest.approx(3e-4, rel=0.02)
    assert y.std() == pytest.approx(5e-4, rel=0.02)
    assert np.corrcoef(x, y)[0, 1] == pytest.approx(0.64, abs=0.01)
    assert abs(x.mean()) < 5 * 3e-4 / math.sqrt(x.size)
    # Default noise: the paper-like numbers.
    x, y = noise_record(Noise(), seed=4, fs=100.0, seconds=500.0)
    assert x.std() == pytest.approx(3.0e-4, rel=0.02)
    assert y.std() == pytest.approx(3.2e-4, rel=0.02)
    assert np.corrcoef(x, y)[0, 1] == pytest.approx(0.64, abs=0.015)


def test_flicker_psd_slope_and_allan_floor():
    fs, floor_x, floor_y = 50.0, 1e-3, 2.5e-3
    x, y = noise_record(Noise(0, 0, 0, flicker_x=floor_x, flicker_y=floor_y), seed=5, fs=fs, seconds=4000.0)
    for z, floor in ((x, floor_x), (y, floor_y)):
        f, pxx = scipy.signal.welch(z, fs=fs, nperseg=2**14)
        sel = (f >= 0.05) & (f <= 0.5)
        slope, _ = np.polyfit(np.log10(f[sel]), np.log10(pxx[sel]), 1)
        assert slope == pytest.approx(-1.0, abs=0.15)
        h = floor**2 / (2 * math.log(2))  # S(f) = h/f
        assert np.median(pxx[sel] * f[sel]) == pytest.approx(h, rel=0.15)
        for tau in (0.2, 1.0, 3.0, 10.0):
            assert overlapping_adev(z, fs, int(round(tau * fs))) == pytest.approx(floor, rel=0.15)
    assert abs(np.corrcoef(np.diff(x), np.diff(y))[0, 1]) < 0.05  # independent channels


def test_random_walk_variance_grows_linearly():
    fs, rw = 10.0, 2e-4
    ends = []
    for seed in range(300):
        x, y = noise_record(Noise(0, 0, 0, rw_x=rw, rw_y=rw), seed=seed, fs=fs, seconds=100.0)
        ends.append((x[[0, 100, 500, 999]], y[999]))
    bx = np.array([e[0] for e in ends])
    by = np.array([e[1] for e in ends])
    assert np.all(bx[:, 0] == 0.0)  # b(0) = 0
    for j, t in ((1, 10.0), (2, 50.0), (3, 99.9)):
        assert np.mean(bx[:, j] ** 2) == pytest.approx(rw**2 * t, rel=0.2)
    assert np.mean(by**2) == pytest.approx(rw**2 * 99.9, rel=0.2)
    assert abs(np.corrcoef(bx[:, 3], by)[0, 1]) < 0.2


def test_first_order_settling_covers_one_minus_one_over_e_at_tau():
    tau, fs, dwell = 0.5, 100.0, 10.0  # e^(-20): each plateau has settled before the next step
    thetas, rates = (10.0, 30.0), (60.0, -60.0)  # both channels step at every change
    kw = dict(seed=0, sample_rate_hz=fs, thetas_deg=thetas, rates_dps=rates, dwell_s=dwell, noise=None)
    log = turntable_log(**kw, settling=Settling(tau))
    steady = turntable_log(**kw)
    n, m = int(fs * dwell), int(fs * tau)
    for key in ("z_x", "z_y"):
        z, s = log[key], steady[key]
        assert z[0] == s[0] and z[m] == pytest.approx(s[0], rel=1e-12)  # first plateau: no transient
        for k in range(1, 4):
            prev, new = s[k * n - 1], s[k * n]
            assert z[k * n] == pytest.approx(prev, abs=1e-7 * abs(new - prev))
            covered = (z[k * n + m] - prev) / (new - prev)
            assert covered == pytest.approx(1 - math.exp(-1), abs=1e-6)
            assert z[(k + 1) * n - 1] == pytest.approx(new, abs=1e-4 * abs(new - prev))


def test_second_order_settling_is_the_damped_step_response():
    tau, zeta, fs, dwell = 0.4, 0.5, 200.0, 5.0
    kw = dict(seed=0, sample_rate_hz=fs, thetas_deg=(0.0,), rates_dps=(60.0, -60.0), dwell_s=dwell, noise=None)
    z = turntable_log(**kw, settling=Settling(tau, order=2, zeta=zeta))["z_y"]
    s = turntable_log(**kw)["z_y"]
    n = int(fs * dwell)
    prev, new = s[0], s[n]
    wn = 1 / (zeta * tau)
    wd = wn * math.sqrt(1 - zeta**2)
    for t in (0.0, 0.1, 0.4, 0.8, 1.5):
        g = 1 - math.exp(-t / tau) * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * math.sin(wd * t))
        assert z[n + int(round(t * fs))] == pytest.approx(prev + (new - prev) * g, abs=1e-9 * abs(new - prev) + 1e-12)
    assert np.min(z[n : 2 * n]) < new  # it overshoots (rate step is negative for Y at θ=0)


def test_trim_drops_the_first_seconds_of_every_plateau():
    fs, dwell, trim = 100.0, 3.0, 1.25
    kw = dict(seed=9, sample_rate_hz=fs, thetas_deg=(0.0, 45.0, 90.0), rates_dps=(60.0, -60.0), dwell_s=dwell,
              noise=Noise(flicker_x=1e-4, rw_y=1e-5), settling=Settling(0.3))
    full = turntable_log(**kw)
    cut = turntable_log(**kw, trim_s=trim)
    n_plat = 6
    assert cut["time_s"].size == n_plat * (int(fs * dwell) - int(fs * trim))
    phase = np.round(full["time_s"] * fs).astype(int) % int(fs * dwell)
    keep = phase >= int(fs * trim)
    for k in full:
        np.testing.assert_array_equal(cut[k], full[k][keep])
    since_start = np.round(cut["time_s"] * fs).astype(int) % int(fs * dwell)
    assert since_start.min() == int(fs * trim)
    with pytest.raises(ValueError):
        turntable_log(**kw, trim_s=dwell)


def test_sign_flips_only_the_logged_rate():
    kw = dict(seed=2, thetas_deg=(10.0, 60.0), rates_dps=(60.0, -30.0), dwell_s=1.0)
    good = turntable_log(**kw)
    bad = turntable_log(**kw, sign=-1)
    np.testing.assert_array_equal(bad["table_rate_dps"], -good["table_rate_dps"])
    for k in ("time_s", "theta_deg", "z_x", "z_y"):
        np.testing.assert_array_equal(bad[k], good[k])
    # The outputs see +rate: Y at θ = 10° rises with the true (+60) rate although the log says −60.
    q = turntable_log(**kw, sign=-1, noise=None)
    earth = EARTH_DPS * math.sin(math.radians(LAT))
    assert q["table_rate_dps"][0] == -60.0
    assert q["z_y"][0] == pytest.approx(closed_form(TRUTH_PAPER, 10.0, 60.0 + earth)[1], rel=1e-12)


def test_swap_channels_swaps_the_columns():
    kw = dict(seed=2, thetas_deg=(10.0, 60.0), rates_dps=(60.0, -30.0), dwell_s=1.0)
    good = turntable_log(**kw)
    swapped = turntable_log(**kw, swap_channels=True)
    np.testing.assert_array_equal(swapped["z_x"], good["z_y"])
    np.testing.assert_array_equal(swapped["z_y"], good["z_x"])
    np.testing.assert_array_equal(swapped["table_rate_dps"], good["table_rate_dps"])


def test_scale_factor_nonlinearity_acts_on_the_total_rate():
    sf = ScaleFactor(quadratic=2e-3, cubic=-1e-3, asymmetry=4e-3)
    rates = (100.0, -100.0, 37.0, -5.0)
    log = turntable_log(seed=0, thetas_deg=(15.0,), rates_dps=rates, dwell_s=0.1, noise=None, sf=sf)
    earth = EARTH_DPS * math.sin(math.radians(LAT))
    for k, r in enumerate(rates):
        w = r + earth
        eff = (w + 2e-3 * w**2 / 100 - 1e-3 * w**3 / 100**2) * (1 + (2e-3 if w > 0 else -2e-3))
        zx, zy = closed_form(TRUTH_PAPER, 15.0, eff)
        assert log["z_x"][k * 10] == pytest.approx(zx, rel=1e-12)
        assert log["z_y"][k * 10] == pytest.approx(zy, rel=1e-12)


def test_fixed_seed_is_bit_identical_and_streams_are_separate():
    nz = Noise(flicker_x=1e-4, flicker_y=1e-4, rw_x=1e-5, rw_y=1e-5)
    kw = dict(thetas_deg=(0.0, 45.0), rates_dps=(60.0, -60.0), dwell_s=2.0, noise=nz, settling=Settling(0.2, 2))
    a, b = turntable_log(seed=42, **kw), turntable_log(seed=42, **kw)
    for k in a:
        assert a[k].tobytes() == b[k].tobytes()
    c = turntable_log(seed=43, **kw)
    assert not np.array_equal(a["z_x"], c["z_x"])
    # Turning on X's random walk leaves Y bit-identical (separate child streams).
    base = Noise()
    y0 = turntable_log(seed=42, **{**kw, "noise": base})["z_y"]
    y1 = turntable_log(seed=42, **{**kw, "noise": Noise(rw_x=1e-5, flicker_x=1e-4)})["z_y"]
    assert y0.tobytes() == y1.tobytes()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError):
        turntable_log(seed=0, sign=2)
    with pytest.raises(ValueError):
        Noise(rho=1.5)
    with pytest.raises(ValueError):
        Settling(1.0, order=3)
    with pytest.raises(TypeError):
        turntable_log()  # seed is required

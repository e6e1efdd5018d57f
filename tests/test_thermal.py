"""Thermal lag (gyroid/thermal.py) and the temperature trend inside plateaus, against closed forms and the
independent chamber generator (data_synth/chamber.py)."""

import dataclasses
import math
import shutil
import subprocess

import numpy as np
import pytest


def test_lag_response_closed_forms_and_the_independent_generator():
    from data_synth.chamber import ramp_programme, resonator_temperature
    from gyroid.thermal import firmware_filter, lag_response

    tau, fs = 300.0, 10.0
    prog = ramp_programme(-20.0, 60.0, rate_c_per_min=2.0, legs=2, soak_ends_s=900.0)
    t = np.arange(int(prog.duration_s * fs)) / fs
    logged = prog(t)
    mine = lag_response(t, logged, tau)
    theirs = resonator_temperature(prog, t, lag_s=tau)
    assert np.max(np.abs(mine - theirs)) < 1e-9
    # on the heating ramp (900 … 3300 s), seven time constants in: the steady lag τ·s (s = 2 °C/min), e^{-7} left
    k = np.searchsorted(t, 900.0 + 7 * tau)
    assert mine[k] == pytest.approx(logged[k] - tau * 2.0 / 60.0 * (1 - math.exp(-7.0)), abs=0.02)
    # a step of 10 °C approaches as 1 − e^{−t/τ}
    step = np.where(t >= 100.0, 10.0, 0.0)
    y = lag_response(t, step, tau)
    j = np.searchsorted(t, 100.0 + tau)
    assert y[j] == pytest.approx(10.0 * (1 - math.exp(-(t[j] - 100.0) / tau)), abs=0.02)   # one sample's ramp
    # the firmware filter's ramp lag is Δt/(e^{Δt/τ} − 1)
    f = firmware_filter(tau, fs)
    x = 2.0 / 60.0 * t[:40000]
    yk = np.empty_like(x)
    yk[0] = x[0]
    for i in range(1, len(x)):
        yk[i] = yk[i - 1] + f["alpha"] * (x[i] - yk[i - 1])
    assert (x[-1] - yk[-1]) / (2.0 / 60.0) == pytest.approx(f["ramp_lag_s"], rel=1e-4)
    assert f["ramp_lag_s"] == pytest.approx(tau - 0.5 / fs, rel=1e-6)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_the_c_filter_starts_from_the_mean_of_its_first_readings_and_lags_a_ramp_by_its_ramp_lag(tmp_path):
    """lut.h's filter, compiled: over the first 10 s of readings it is their running mean (one reading's 0.01 °C
    of noise would stay in the filtered temperature for τ_th), then the recursion whose lag on a steady ramp is
    Δt/(e^{Δt/τ} − 1); and `lag_response` starts the same way."""
    from gyroid.lut import _lag_lines
    from gyroid.thermal import firmware_filter, lag_response

    tau, fs = 1200.0, 10.0
    f = firmware_filter(tau, fs)
    assert f["start_readings"] == 100
    rng = np.random.default_rng(5)
    t = np.arange(60000) / fs
    clean = -40.0 + np.where(t > 600.0, (t - 600.0) / 60.0, 0.0)       # a 600 s soak, then 1 °C/min
    x = clean + 0.01 * rng.standard_normal(t.size)
    data = tmp_path / "x.txt"
    np.savetxt(data, x, fmt="%.9g")
    prog = tmp_path / "f.c"
    prog.write_text("#include <stdio.h>\n" + "\n".join(_lag_lines({"thermal_lag": {"filter": f}}, "g", "G"))
                    + '\nint main(void){ double s = 0.0; unsigned n = 0u; float v;\n'
                    '  while (scanf("%f", &v) == 1) { printf("%.9g\\n", g_filter(&s, &n, v)); }\n  return 0;\n}\n')
    subprocess.run(["gcc", "-Wall", "-Werror", "-std=c99", str(prog), "-o", str(tmp_path / "f")], check=True)
    with data.open() as fh:
        y = np.array(subprocess.run([str(tmp_path / "f")], stdin=fh, capture_output=True, text=True,
                                    check=True).stdout.split(), float)
    xf = x.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(y[:100], np.cumsum(xf[:100]) / np.arange(1, 101), atol=2e-6)
    assert abs(y[599] + 40.0) < 3 * 0.01 / 10.0          # σ/√100 at the end of the soak, not one reading's 0.01
    # 4.5 τ into the ramp: r·L·(1 − e^{−s/τ}), L the ramp lag (the noise filtered to σ·√(α/2), 6e-5 °C)
    s_ramp = t[-1] - 600.0
    assert clean[-1] - y[-1] == pytest.approx(f["ramp_lag_s"] / 60.0 * -math.expm1(-s_ramp / tau), abs=1e-3)
    r = lag_response(t, x, tau)
    np.testing.assert_allclose(r[:100], np.cumsum(x[:100]) / np.arange(1, 101), rtol=0, atol=1e-12)
    assert np.max(np.abs(r[100:] - y[100:])) < 2e-3      # exact against discrete: Δt/2 of ramp, and float32


def test_detrended_statistics_are_those_of_the_noise_alone():
    """A known linear trend added to white noise: `detrended` returns the scatter and Haar sums of the noise."""
    import dataclasses

    from gyroid.io import Log
    from gyroid.reduction import plateaus, detrended

    rng = np.random.default_rng(3)
    n, fs = 2000, 10.0
    t = np.arange(n) / fs
    th = np.repeat([0.0, 22.5, 45.0, 11.25], n // 4)
    noise = rng.standard_normal((n, 2)) * [1e-3, 2e-3]
    slope = np.repeat([[1e-3, -2e-3], [0.0, 5e-4], [-1e-3, 0.0], [2e-3, 2e-3]], n // 4, axis=0)
    cols = {"time_s": t, "theta_deg": th, "table_rate_dps": np.zeros(n), "temperature_c": np.full(n, 25.0)}
    clean = Log.from_columns({**cols, "z_x": noise[:, 0], "z_y": noise[:, 1]}, "clean")
    trended = Log.from_columns({**cols, "z_x": noise[:, 0] + slope[:, 0] * t, "z_y": noise[:, 1] + slope[:, 1] * t},
                               "trend")
    a, b = plateaus(clean, settle_s=0.0), plateaus(trended, settle_s=0.0)
    per_plateau = slope[:: n // 4]
    half = detrended(b, 0.5 * per_plateau)
    c = detrended(half, per_plateau)          # composes: the second call removes the rest
    np.testing.assert_allclose(c.scatter, a.scatter, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(c.haar_ss, a.haar_ss, rtol=1e-8, atol=1e-15)
    assert not np.allclose(b.haar_ss, a.haar_ss, rtol=1e-2)
    assert dataclasses.replace(c).pooled_covariance()[0, 0] == pytest.approx(a.pooled_covariance()[0, 0])


@pytest.fixture(scope="module")
def lagged_fit():
    """A chamber log of the independent generator: polynomial laws, two legs at 2 °C/min, τ_th = 300 s."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme, truth_angles
    from gyroid.fitting import fit
    from gyroid.io import Log

    laws = polynomial_laws()
    cols = chamber_log(laws, ramp_programme(-20.0, 60.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0),
                       Plan(dwell_s=10.0), lag_s=300.0, seed=11)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "chamber")
    res = fit(log, temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45)
    return res, laws, truth_angles


def test_thermal_lag_is_found_and_the_table_is_honest(lagged_fit):
    from gyroid.lut import build_table

    res, laws, truth_angles = lagged_fit
    lag = res.thermal_lag
    assert lag["kept"] and lag["delta_chi2"] > lag["threshold"]
    assert abs(lag["tau_s"] - 300.0) < 3 * lag["tau_s_stderr"], lag
    # the sensor's noise, filtered and shared by the plateaus within τ_th, is part of τ_th's error
    assert lag["tau_s_stderr_sensor"] > 0
    # a polynomial model: τ_th's error is whole; on a spline given without coarser knots it is marked a lower bound
    assert res.temperature_model.kind == "poly" and "tau_s_stderr_scope" not in lag
    tab = build_table(res, res.plateaus, -15.0, 55.0, 1.0)
    tr = truth_angles(laws, tab["temperature_c"])
    for k in ("theta_b_deg", "theta_mk_deg"):
        z = (tab[k] - tr[k]) / tab[k.replace("_deg", "_sigma_deg")]
        assert np.max(np.abs(z)) < 4.0, (k, np.max(np.abs(z)))
    passed = {c.name for c in res.adequacy if c.result == "pass"}
    assert {"temperature_structure", "heating_cooling", "within_plateau_chi2"} <= passed


@pytest.mark.slow       # 15 s
def test_a_given_spline_marks_the_lags_1_sigma_a_lower_bound():
    """With a spline given by ``--temperature-model spline:K`` there is no fit with coarser knots to estimate the
    spline's share of τ_th's error from: fit.json says its 1σ is a lower bound (and the CLI prints a WARNING)."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.fitting import fit
    from gyroid.io import Log

    cols = chamber_log(polynomial_laws(), ramp_programme(-20.0, 60.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0),
                       Plan(dwell_s=10.0), lag_s=300.0, seed=11)
    steps = []
    res = fit(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "chamber"),
              temperature_model="spline:12", fix={"k": 0.6}, latitude_deg=50.45, progress=steps.append)
    assert res.thermal_lag["kept"] and "lower bound" in res.thermal_lag["tau_s_stderr_scope"]
    # the lag profile's steps reach a progress callback: the grid's points, then the refinement near 300 s
    taus = [float(m.split("=")[1].split()[0]) for m in steps if m.startswith("thermal lag: tau_th")]
    assert min(abs(t - 300.0) for t in taus) < 5.0, steps      # the grid's nearest points are 186 and 313 s


def test_no_false_alarm_on_the_ideal_lagged_log(lagged_fit):
    """A random walk the 10 s plateaus barely constrain (0.35 nats) was once extrapolated over the 1.5 h run
    (`gyroid.drift.within_seen` now drops unseen terms): the whitened residuals then failed time_order."""
    res = lagged_fit[0]
    assert all(c.result != "fail" for c in res.adequacy), [c.line() for c in res.adequacy if c.result == "fail"]


def test_a_heating_only_soak_plan_has_no_cooling_legs_to_test():
    """Soaks held still read dT/dt ≈ 0 ± sensor noise: about a third of them were read as cooling (161 of 540
    plateaus below −1e-6 °C/s here), and ``heating_cooling`` then compared soak ends against heating ramps. A sign
    needs the rate beyond its noise: the plan only heats, so the check is untested."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, soak_programme
    from gyroid.fitting import fit
    from gyroid.io import Log
    from gyroid.thermal import plateau_temperatures

    cols = chamber_log(polynomial_laws(), soak_programme([-20, 0, 20, 40], 900.0, ramp_c_per_min=2.0),
                       Plan(dwell_s=10.0), seed=31)
    res = fit(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "soaks"),
              temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=None)
    _, rate, _ = plateau_temperatures(res.plateaus, 0.0, slopes=True)
    assert np.sum(rate < -1e-6) > 50 and np.sum(rate > 1e-3) > 50      # noise either way on the soaks; the ramps
    hc = next(c for c in res.adequacy if c.name == "heating_cooling")
    assert hc.result == "untested", hc.line()
    assert all(c.result != "fail" for c in res.adequacy), [c.line() for c in res.adequacy if c.result == "fail"]


def test_a_lag_left_out_is_flagged_by_heating_against_cooling(lagged_fit):
    from gyroid.adequacy import check_fit
    from gyroid.fitting import fit

    res = lagged_fit[0]
    import dataclasses

    from gyroid.thermal import plateau_temperatures

    pl = dataclasses.replace(res.plateaus, temperature_c=plateau_temperatures(res.plateaus, 0.0), lag_s=0.0)
    no_lag = fit(pl, temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=None)
    failed = {c.name for c in check_fit(no_lag) if c.result == "fail"}
    assert "heating_cooling" in failed


def test_the_applied_table_leaves_only_noise_on_a_held_out_ramp(lagged_fit):
    """A held-out ramp (table at rest, new seed) with θ following the table as firmware would: the sensor
    reading filtered by the fitted lag, then linear interpolation. The residual differential bias per 1 °C bin
    is noise: χ² of the bins' z below its 0.1 % point."""
    from scipy.special import chdtri

    from data_synth.chamber import chamber_log, ramp_programme
    from gyroid.io import Log
    from gyroid.lut import apply_table, build
    from gyroid.thermal import lag_response

    res, laws, _ = lagged_fit
    tab = build(res, -20.0, 60.0, 1.0)
    tau = res.thermal_lag["tau_s"]
    T_tab, th_tab = tab.columns["temperature_c"], tab.columns["theta_b_deg"]
    cols = chamber_log(laws, ramp_programme(-20.0, 60.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0),
                       theta_of=lambda t, T: np.interp(lag_response(t, T, tau), T_tab, th_tab), lag_s=300.0, seed=99)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "held-out")
    out = apply_table(log, tab, latitude_deg=50.45)
    b = out["bins"]
    inside = b["extrapolated"] == 0
    z = b["residual_bias_dps"][inside] / b["residual_bias_stderr_dps"][inside]
    assert inside.sum() > 50
    assert float(z @ z) < chdtri(int(inside.sum()), 1e-3), (float(z @ z), int(inside.sum()))
    # without the filter (the sensor temperature looked up directly) the lag shows: ±10 °C between the legs
    cols = chamber_log(laws, ramp_programme(-20.0, 60.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0),
                       theta_of=lambda t, T: np.interp(T, T_tab, th_tab), lag_s=300.0, seed=99)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "held-out, unfiltered")
    b = apply_table(log, {**tab.columns, "metadata": {"tested_range_c": tab.tested_range_c}}, latitude_deg=50.45)["bins"]
    z = b["residual_bias_dps"] / b["residual_bias_stderr_dps"]
    assert float(z @ z) > chdtri(len(z), 1e-3)


def test_the_robust_lag_variance_is_the_sandwich_of_a_linear_profile():
    """`lag_robust_variance` on a linear profile with known score variance: whitened residuals r, profile
    direction a (C = I, so r is the residual itself). Independent residuals: the robust variance averages
    B/(B−1) times the model's 1/aᵀa. Residuals that share a shock within each time block (a misfit along a leg):
    it averages the estimator's true variance Σ_b (Σ_{j∈b} a_j)² σ_u²/(aᵀa)², which the model's misses."""
    from types import SimpleNamespace

    from gyroid.fitting import LAG_ROBUST_BLOCKS, lag_robust_variance

    rng = np.random.default_rng(7)
    n = 200                                   # plateaus, two rows each
    pl = SimpleNamespace(t_start_s=np.arange(n) * 10.0)
    C = np.eye(2 * n)
    a = 1.0 + 0.5 * np.sin(np.arange(2 * n) / 30.0)
    B = LAG_ROBUST_BLOCKS                     # a = ∂r/∂log τ, the residuals' derivative along the profile
    blocks = np.array_split(np.arange(2 * n), B)
    iid, shock = [], []
    for _ in range(400):
        r = rng.standard_normal(2 * n)
        iid.append(lag_robust_variance(pl, C, r, a[:, None])[0][0, 0])
        u = np.zeros(2 * n)
        for b in blocks:
            u[b] = rng.standard_normal()
        shock.append(lag_robust_variance(pl, C, r + 0.5 * u, a[:, None])[0][0, 0])
    info = a @ a
    assert np.mean(iid) * info == pytest.approx(B / (B - 1), rel=0.1)
    truth = (info + 0.25 * sum(a[b].sum() ** 2 for b in blocks)) / info**2
    assert np.mean(shock) == pytest.approx(B / (B - 1) * truth, rel=0.15)
    assert np.mean(shock) > 10 / info          # the model-based 1/aᵀa is ten times too small here


def test_the_lag_is_moved_to_the_least_chi2_under_the_fits_own_covariance():
    """`_lag_under`: from the white-weighted τ̂ to the least χ² under the fit's plateau covariance. Under flicker the
    two differ by more than the lag's error (a 10 min lag, flicker 1.5e−5, 2 060 plateaus: 599.3 s against 600.0 s,
    its error 0.08 s, and the heating/cooling test failed with χ² 133 on 16 dof at 599.3 s). On a χ² that is
    quadratic in log τ with a cubic term (a lag's error of 0.07 s at 600 s), from 10 errors away, it ends within
    0.05 errors of the least point in at most 13 fits, and a start at the least point stays."""
    from types import SimpleNamespace

    from gyroid.fitting import _lag_under

    sd = 0.07 / 600.0                                    # the error in log τ
    calls = []

    def fixed_fit(t, v=0.0):
        calls.append(t)
        u = (np.log(t) - np.log(600.0)) / sd
        return SimpleNamespace(chi2=1000.0 + u * u + 0.02 * u**3)

    start = 600.0 * np.exp(-10 * sd)
    tau, q, chi2 = _lag_under(fixed_fit, start, 0.0, fixed_fit(start).chi2)
    assert q == 0.0 and abs(np.log(tau / 600.0)) < 0.05 * sd, tau
    assert chi2 == pytest.approx(fixed_fit(tau).chi2) and len(calls) <= 14, len(calls)
    calls.clear()
    assert _lag_under(fixed_fit, 600.0, 0.0, 1000.0)[0] == 600.0


def test_the_sensor_noise_of_the_plateau_temperatures_and_the_rates_inside_them():
    """`temperature_noise_variance` against the generator's sensor noise (Var T̄ = σ²/n; under a lag τ the
    resonator averages ~2τ of it: σ²/n · L/(2τ)), and the smoothed rates against the programme's slope, corners
    included (a plateau's own 10 s gives ±3.6e-4 °C/s)."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.io import Log
    from gyroid.reduction import plateaus
    from gyroid.thermal import plateau_temperatures, temperature_noise_variance

    prog = ramp_programme(-20.0, 20.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0)
    sigma = 0.02
    cols = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=5, sensor_noise_c=sigma)
    pl = plateaus(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "sensor"))
    var = temperature_noise_variance(pl)
    assert np.median(var * pl.n) == pytest.approx(sigma**2, rel=0.1)
    import dataclasses

    # under a lag, against the filter itself: the variance of the lagged plateau temperatures over replicates of
    # the sensor noise in the trace's block means (N(0, σ²/n_b) each), the filter's start (the mean of its first
    # 10 s, 60× the steady variance at τ = 300 s) included
    lagged = dataclasses.replace(pl, lag_s=300.0)
    model = temperature_noise_variance(lagged)
    clean_trace = np.array(pl.trace_temperature_c)
    base = plateau_temperatures(lagged, 300.0)
    rng = np.random.default_rng(11)
    draws, rates, rate_ses = [], [], []
    for i in range(300):
        noisy = clean_trace + rng.standard_normal(clean_trace.shape) * sigma / np.sqrt(np.maximum(pl.trace_n, 1))
        T_i, r_i, se_i = plateau_temperatures(dataclasses.replace(lagged, trace_temperature_c=noisy), 300.0, slopes=True)
        draws.append(T_i - base)
        rates.append(r_i)
        rate_ses.append(se_i)
    # the rates' standard error under a lag: never short of their scatter over the replicates where the local
    # quadratic takes them (the smoothing correlates the errors across plateaus, which the error ignores: it is
    # about 2× long there), and the same for every replicate to the noise level's own scatter
    sd_rate, se_rate = np.std(rates, axis=0), np.median(rate_ses, axis=0)
    ratio = sd_rate / se_rate
    assert np.quantile(ratio, 0.9) < 1.0 and np.median(ratio) > 0.25, np.quantile(ratio, [0.1, 0.5, 0.9])
    empirical = np.var(draws, axis=0)
    order = np.argsort(pl.t_kept_s)
    start, steady = order[:3], order[60:]
    assert np.median(empirical[start]) > 10 * np.median(empirical[steady])       # the start term matters
    assert np.median(empirical[start] / model[start]) == pytest.approx(1.0, rel=0.25)
    assert np.median(empirical[steady] / model[steady]) == pytest.approx(1.0, rel=0.15)
    # across plateaus: the filtered error is common to the plateaus within τ_th of each other, the start's to the
    # first ones (`temperature_error_cross_times`); the variance of sums of the plateau temperatures against
    # uᵀ(diag + K)u, where the diagonal alone is about 50× short for the plain sum
    from gyroid.thermal import temperature_error_cross_times

    D = np.asarray(draws)
    rank = np.argsort(order)
    for u in (np.ones(len(pl)), (rank < 60).astype(float), np.cos(rank / 7.0) * (rank >= 60)):
        full = u @ (model * u) + u @ temperature_error_cross_times(lagged, u)
        assert np.var(D @ u) == pytest.approx(full, rel=0.25)
    assert np.var(D @ np.ones(len(pl))) > 20 * np.sum(model)
    cov = np.cov(D.T)
    K = temperature_error_cross_times(lagged, np.eye(len(pl)))
    for lag in (1, 5, 20):          # plateau pairs 10, 50 and 200 s apart, after the start
        i, j = order[100:200], order[100 + lag:200 + lag]
        assert np.mean(cov[i, j]) == pytest.approx(np.mean(K[i, j]), rel=0.2)
    assert temperature_error_cross_times(pl, np.ones(len(pl))) is None         # no lag: independent plateaus
    # two files are two runs of the filter: no error is shared between them, and the second starts anew
    two = dataclasses.replace(lagged, file=(rank >= len(pl) // 2).astype(lagged.file.dtype))
    K2 = temperature_error_cross_times(two, np.eye(len(pl)))
    f0, f1 = np.flatnonzero(two.file == 0), np.flatnonzero(two.file == 1)
    assert np.all(K2[np.ix_(f0, f1)] == 0) and np.all(K2[np.ix_(f1, f0)] == 0)
    np.testing.assert_allclose(K2[np.ix_(f0, f0)], K[np.ix_(f0, f0)], rtol=1e-12)
    first1 = f1[np.argsort(rank[f1])[:2]]                        # the second file's first two plateaus
    assert K2[first1[0], first1[1]] > 10 * K[first1[0], first1[1]]   # its filter's start error, ν/n₀ again
    T, rate, rate_se = plateau_temperatures(pl, 0.0, slopes=True)
    w = pl.trace_n / pl.trace_n.sum(axis=1, keepdims=True)
    tc = np.nansum(w * pl.trace_t_s, axis=1)
    true = (prog(tc + 1.0) - prog(tc - 1.0)) / 2.0
    err = np.abs(rate - true)
    assert np.median(err) < 2e-5 and np.quantile(err, 0.99) < 1.5e-4     # own slopes: median 2.4e-4
    # without a lag the rate's standard error is about its error's (never short; measured 1.26× long): the sign
    # of dT/dt that ``heating_cooling`` reads needs |rate| beyond z × this error
    z = (rate - true) / rate_se
    assert 0.5 < 1.4826 * np.median(np.abs(z)) < 1.1, np.median(np.abs(z))
    clean = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=5, sensor_noise_c=0.0)
    pl0 = plateaus(Log.from_columns({k: v for k, v in clean.items() if not k.startswith("true")}, "clean"))
    assert temperature_noise_variance(pl0) is None


@pytest.mark.slow
def test_the_coefficients_and_tau_move_together_with_the_temperature_error_as_stated():
    """The sensor's error e_T of the plateau temperatures (cross-plateau covariance K) moves the coefficients at
    fixed τ and τ̂ together: Cov(δy, log τ̂) (`fitting.lag_cross_covariance`) and Var(log τ̂)'s share
    (`lag_temperature_error_variance`) against refits over 300 replicates of e_T drawn from K, each added to the
    plateau temperatures of a lagged Arrhenius ramp (fixed model and plateau covariance; τ̂ the vertex of χ² at
    τ e^{−d}, τ, τ e^{d}). The projection of δy on the stated covariance's direction agrees within 4 standard
    errors of the replicates' covariance (and keeps its sign), the variance within 30 %. (2 min)"""
    from data_synth.chamber import Plan, arrhenius_laws, chamber_log, ramp_programme
    from gyroid.fitting import fit, fit_turntable, lag_cross_covariance, lag_temperature_error_variance
    from gyroid.io import Log
    from gyroid.reduction import plateaus
    from gyroid.thermal import plateau_temperatures, temperature_error_cross_times

    cols = chamber_log(arrhenius_laws(0.15, poly=True), ramp_programme(-40.0, 0.0, rate_c_per_min=2.0, legs=2,
                                                                       soak_ends_s=300.0),
                       Plan(dwell_s=10.0), lag_s=300.0, seed=31)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "arrhenius")
    tau = 300.0
    res = fit(log, temperature_model="poly:4", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=tau)
    tm, C = res.temperature_model, res.plateau_cov
    pl0 = plateaus(log)
    at = lambda t, e=0.0: dataclasses.replace(pl0, temperature_c=plateau_temperatures(pl0, t) + e, lag_s=t)  # noqa: E731
    fixed = lambda p: fit_turntable(p, temperature_model=tm, noise_cov=C, excess_noise=False, fixed={"k": 0.6},  # noqa: E731
                                    latitude_deg=50.45)
    d = 0.02
    r_lo, r_hat, r_hi = (fixed(at(tau * math.exp(s * d))) for s in (-1, 0, 1))
    a_raw = (np.ravel(r_hi.residuals) - np.ravel(r_lo.residuals))[:, None] / (2 * d)
    var_sensor, cov_t_tau = lag_temperature_error_variance(r_hat, C, a_raw)
    var_sensor, cov_t_tau = float(var_sensor[0, 0]), cov_t_tau[:, 0]
    c = lag_cross_covariance(fixed, at(tau), r_hat, cov_t_tau)
    K = temperature_error_cross_times(at(tau), np.eye(len(pl0)))
    lam, V = np.linalg.eigh(0.5 * (K + K.T))
    L = V * np.sqrt(np.clip(lam, 0.0, None))               # draws e_T = L z with covariance K
    rng = np.random.default_rng(7)

    def vertex(e):
        f = [fixed(at(tau * math.exp(s * d), e)) for s in (-1, 0, 1)]
        lo, mid, hi = (r.chi2 for r in f)
        return d * (lo - hi) / (2 * (lo - 2 * mid + hi)), np.asarray(f[1].solution.y)

    x0, y0 = vertex(0.0)
    v = c / np.linalg.norm(c)
    q, lt = [], []
    for _ in range(300):
        x, y = vertex(L @ rng.standard_normal(len(pl0)))
        q.append(v @ (y - y0))
        lt.append(x - x0)
    q, lt = np.array(q), np.array(lt)
    emp = float(np.mean(q * lt))                              # the true means are 0
    se = float(np.std(q * lt) / math.sqrt(len(q)))
    assert abs(emp - np.linalg.norm(c)) < 4 * se and emp > 0, (emp, float(np.linalg.norm(c)), se)
    assert abs(np.mean(lt**2) / var_sensor - 1.0) < 0.3, (float(np.mean(lt**2)), var_sensor)


def test_two_node_lag_response_is_the_independent_generators_closed_form():
    """Two nodes (chamber → case τ₁ → resonator τ₂): `lag_response` with q = τ₁τ₂/(τ₁ + τ₂)² against the
    generator's closed-form superposition; the nodes commute; the firmware filter's ramp lag is the sum of the
    nodes' Δt/(e^{Δt/τ} − 1)."""
    from data_synth.chamber import ramp_programme, resonator_temperature
    from gyroid.thermal import firmware_filter, lag_nodes, lag_response

    t1, t2, fs = 600.0, 300.0, 10.0
    tau, q = t1 + t2, t1 * t2 / (t1 + t2) ** 2
    assert lag_nodes(tau, q) == pytest.approx((t1, t2), rel=1e-12)
    assert lag_nodes(tau, 0.0) == (tau, 0.0)
    prog = ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0)
    t = np.arange(int(prog.duration_s * fs)) / fs
    mine = lag_response(t, prog(t), tau, q=q)
    theirs = resonator_temperature(prog, t, lag_s=t1, lag2_s=t2)
    assert np.max(np.abs(mine - theirs)[t > 10.0]) < 1e-6
    assert np.max(np.abs(lag_response(t, prog(t), tau) - theirs)) > 1.0      # one node of τ₁ + τ₂ is degrees off
    f = firmware_filter(tau, fs, q)
    x = 2.0 / 60.0 * t[:60000]
    u, y = x.copy(), x.copy()
    for i in range(1, len(x)):
        u[i] = u[i - 1] + f["alpha"] * (x[i] - u[i - 1])
        y[i] = y[i - 1] + f["alpha2"] * (u[i] - y[i - 1])
    assert (x[-1] - y[-1]) / (2.0 / 60.0) == pytest.approx(f["ramp_lag_s"], rel=1e-3)
    assert f["ramp_lag_s"] == pytest.approx(tau - 1.0 / fs, rel=1e-6)
    with pytest.raises(ValueError):
        lag_nodes(tau, 0.3)


@pytest.fixture(scope="module")
def two_node_fit():
    """The independent generator's two-node log: polynomial laws, −40 … 85 °C at 2 °C/min with 10 min soaks,
    τ₁ = 10 min (chamber → case), τ₂ = 5 min (case → resonator)."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme, truth_angles
    from gyroid.fitting import fit
    from gyroid.io import Log

    laws = polynomial_laws()
    prog = ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0)
    cols = chamber_log(laws, prog, Plan(dwell_s=10.0), lag_s=600.0, lag2_s=300.0, seed=2000)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "two-node")
    return fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45), laws, truth_angles, prog


@pytest.mark.slow       # the two-node fit, 34 s (its closed form stays in the suite)
def test_a_two_node_lag_is_found_and_its_table_is_honest(two_node_fit):
    """Before the second node, this log's table was refused by five checks (θ_B off by 0.1°, 46σ): one node
    of the best τ put the resonator up to 5 °C off at the corners."""
    from gyroid.lut import build_table

    res, laws, truth_angles, _ = two_node_fit
    lag = res.thermal_lag
    assert lag["kept"] and lag["nodes"] == 2
    assert lag["delta_chi2_second_node"] > lag["threshold_second_node"]
    for key, true in (("tau1_s", 600.0), ("tau2_s", 300.0), ("tau_s", 900.0)):
        assert abs(lag[key] - true) < 3 * lag[key + "_stderr"], (key, lag[key], lag[key + "_stderr"])
    assert res.temperature_model.kind == "poly"
    failed = {c.name for c in res.adequacy if c.result == "fail"}
    assert not failed & {"temperature_structure", "heating_cooling", "within_plateau_chi2", "time_order"}, failed
    lo, hi = float(res.plateaus.temperature_c.min()), float(res.plateaus.temperature_c.max())
    tab = build_table(res, res.plateaus, np.ceil(lo), np.floor(hi), 1.0)
    tr = truth_angles(laws, tab["temperature_c"])
    for k in ("theta_b_deg", "theta_mk_deg"):
        z = (tab[k] - tr[k]) / tab[k.replace("_deg", "_sigma_deg")]
        assert np.max(np.abs(z)) < 4.0, (k, np.max(np.abs(z)))


def test_a_one_node_lag_keeps_one_node(lagged_fit):
    """The second node's test on a one-node log: not kept (its false-alarm rate is the study's)."""
    lag = lagged_fit[0].thermal_lag
    assert lag["nodes"] == 1 and "q" not in lag


@pytest.mark.slow       # the two-node fit, 34 s (its closed form stays in the suite)
def test_the_two_node_table_applied_through_both_filters_leaves_noise(two_node_fit):
    """A held-out two-node ramp with θ following the table through the two-node filter (lut.json's `q`):
    the residual bias per bin is noise; with one node of the same τ_th it is not."""
    from scipy.special import chdtri

    from data_synth.chamber import chamber_log
    from gyroid.io import Log
    from gyroid.lut import apply_table, build_table
    from gyroid.thermal import lag_response

    res, laws, _, prog = two_node_fit
    lo, hi = float(res.plateaus.temperature_c.min()), float(res.plateaus.temperature_c.max())
    tab = build_table(res, res.plateaus, -45.0, 90.0, 1.0)        # wider than the log; rows outside are flagged
    tau, q = res.thermal_lag["tau_s"], res.thermal_lag["q"]
    T_tab, th_tab = tab["temperature_c"], tab["theta_b_deg"]
    zz = []
    for qq in (q, 0.0):
        cols = chamber_log(laws, prog, theta_of=lambda t, T: np.interp(lag_response(t, T, tau, q=qq), T_tab, th_tab),
                           lag_s=600.0, lag2_s=300.0, seed=99)
        log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "held-out")
        table = {**tab, "metadata": {"tested_range_c": (lo, hi), "thermal_lag": {"tau_s": tau, "q": qq}}}
        b = apply_table(log, table, latitude_deg=50.45)["bins"]
        inside = b["extrapolated"] == 0
        z = b["residual_bias_dps"][inside] / b["residual_bias_stderr_dps"][inside]
        zz.append((float(z @ z), float(chdtri(int(inside.sum()), 1e-3)), int(inside.sum())))
    assert zz[0][2] > 80 and zz[0][0] < zz[0][1], zz
    assert zz[1][0] > zz[1][1], zz


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_the_two_node_c_filter_follows_the_two_node_lag(tmp_path):
    """lut.h's two-node filter, compiled: the running mean of the first 10 s in both states, then the two
    recursions; against `lag_response` with the same q within Δt of ramp lag and float32."""
    from gyroid.lut import _lag_lines
    from gyroid.thermal import firmware_filter, lag_response

    tau, q, fs = 900.0, 2.0 / 9.0, 10.0
    f = firmware_filter(tau, fs, q)
    rng = np.random.default_rng(5)
    t = np.arange(40000) / fs
    x = -40.0 + np.where(t > 600.0, (t - 600.0) / 60.0, 0.0) + 0.01 * rng.standard_normal(t.size)
    data = tmp_path / "x.txt"
    np.savetxt(data, x, fmt="%.9g")
    prog = tmp_path / "f.c"
    prog.write_text("#include <stdio.h>\n" + "\n".join(_lag_lines({"thermal_lag": {"filter": f}}, "g", "G"))
                    + '\nint main(void){ double s[2] = {0.0, 0.0}; unsigned n = 0u; float v;\n'
                    '  while (scanf("%f", &v) == 1) { printf("%.9g\\n", g_filter(s, &n, v)); }\n  return 0;\n}\n')
    subprocess.run(["gcc", "-Wall", "-Werror", "-std=c99", str(prog), "-o", str(tmp_path / "f")], check=True)
    with data.open() as fh:
        y = np.array(subprocess.run([str(tmp_path / "f")], stdin=fh, capture_output=True, text=True,
                                    check=True).stdout.split(), float)
    xf = x.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(y[:100], np.cumsum(xf[:100]) / np.arange(1, 101), atol=2e-6)
    r = lag_response(t, x, tau, q=q)
    assert np.max(np.abs(r[100:] - y[100:])) < 2e-3
    assert np.max(np.abs(lag_response(t, x, tau) - y)) > 0.1      # one node is not this filter


@pytest.mark.parametrize("every, resolution, noise, jitter, held", [
    (10, 0.0, 0.01, 0.0, 1.0),       # a 1 Hz channel forward-filled at 10 Hz
    (10, 0.1, 0.01, 0.0, 1.0),       # ... quantised to 0.1 °C: readings repeat, gaps of 2 and 3 periods
    (4, 0.01, 0.01, 0.0, 0.4),
    (40 / 3, 0.0, 0.01, 0.0, 4 / 3),  # read every 4/3 s: readings 13 and 14 rows apart, on a grid of 13.33
    (7.3, 0.01, 0.01, 0.0, 0.73),
    (10, 0.0, 0.01, 0.03, 1.0),      # polled 1 Hz ± 30 ms: on either side of a row at random
    (10, 0.0, 0.01, 0.08, 1.0),      # ± 80 ms: gaps of 8 … 12 rows
    (10, 0.1, 0.01, 0.05, 1.0),      # quantised coarser than it moves per reading: one step every 2 to 4 readings
    (4, 0.01, 0.01, 0.03, 0.4),      # gaps of 3 … 5 rows
    (40 / 3, 0.0, 0.01, 0.08, 4 / 3),
    (50, 0.01, 0.01, 0.0, 5.0),      # a chamber sensor logged every 5 s on 10 s plateaus: one reading on each boundary
    (100, 0.0, 0.01, 0.0, 10.0),     # every 10 s: one reading fills each plateau, changing on its first row
    (100, 0.0, 0.01, 0.5, 10.0),
    (1, 0.0, 0.01, 0.0, 0.0),        # fresh channels: never taken for held
    (1, 0.01, 0.01, 0.0, 0.0),
    (1, 0.01, 0.001, 0.0, 0.0),      # quantised and quiet: on the ramps a step every 3 samples, at phases of its own
    (1, 0.1, 0.0, 0.0, 0.0),         # quantised and noise-free: one 0.1 °C step every 30 rows, on both legs
    (1, 0.05, 0.001, 0.0, 0.0),      # ... 0.05 °C steps and a little noise: crossings every 15 rows ± 0.3
    (10, 0.0, 0.0, 0.0, 1.0),        # held and noise-free: one 1/30 °C step every 10 rows
])
def test_a_held_temperature_channel_is_found_and_its_readings_moved_to_the_samples_times(every, resolution, noise,
                                                                                        jitter, held):
    """A slow temperature channel forward-filled into a fast log reads late: a 1 Hz reading held over ten 10 Hz
    samples is on average 0.45 s old, 0.015 °C on a 2 °C/min ramp, opposite on heating and cooling (with a 10 min
    lag it put θ_B 4σ off, exit 0; polled with 30 ms of jitter it was not found, and θ_B was 4.3σ off, exit 0).
    `plateaus` finds the hold from where the temperature changes (a period m, and per file a phase and the
    readings' jitter) and moves each plateau's temperature to its samples' times. Against the generator's
    true chamber temperature averaged over each plateau's kept samples: no difference between the legs beyond
    the sensor noise (4 standard errors), where uncorrected it would be 0.03 °C; the jitter, where it exceeds
    half a row; and the sensor's noise level, which the trace's blocks of held readings read at 0.63 of it without
    their model (`_held_noise_factor`). With jitter on a ramp, which reading fills a block's edge rows is itself
    random, a real share of the trace's noise, so there the level is only bounded below."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    prog = ramp_programme(-20.0, 20.0, rate_c_per_min=2.0, legs=2, soak_ends_s=300.0)
    cols = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=3, sensor_noise_c=noise,
                       temperature_every=every, temperature_resolution_c=resolution, temperature_jitter_s=jitter)
    pl = plateaus(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "held"))
    assert pl.temperature_held_s == pytest.approx(held, rel=1e-4, abs=1e-9)
    if jitter >= 0.08:
        assert pl.temperature_held_jitter_s == pytest.approx(jitter, rel=0.25)
    elif jitter == 0:
        assert pl.temperature_held_jitter_s == 0.0
    elif jitter < 0.05:         # about a row's time, under a row: the rows cannot tell how much, and say so
        assert np.isnan(pl.temperature_held_jitter_s)
    _no_leg_difference(cols, pl)
    # the sensor's noise per sample, as a fresh channel of the same low-frequency level: m times a reading's
    # variance (σ² + q²/12 where the step q is finer than the noise)
    from gyroid.thermal import sensor_noise_level

    if resolution < noise:
        level, expected = sensor_noise_level(pl), every * (noise**2 + resolution**2 / 12)
        if every >= 100 and not jitter:     # no plateau holds two readings: the level from the readings themselves
            assert level == pytest.approx(expected, rel=0.15)
        elif jitter:
            assert level > 0.9 * expected
        else:
            assert level == pytest.approx(expected, rel=0.1)


def _no_leg_difference(cols, pl):
    """Each plateau's temperature against the generator's true chamber temperature over its kept samples: no
    difference between the heating and the cooling legs beyond 4 standard errors (or 2e−4 °C)."""
    t, truth = cols["time_s"], cols["true_chamber_temperature_c"]
    err = pl.temperature_c - np.array([truth[(t >= a - 1e-9) & (t < a + L - 1e-9)].mean()
                                       for a, L in zip(pl.t_kept_s, pl.kept_s)])
    rate = np.gradient(truth, t)
    start, end = (np.interp(pl.t_kept_s + f * pl.kept_s, t, rate) for f in (0.0, 1.0))
    up = (start > 0.02) & (end > 0.02)              # plateaus wholly on a ramp, at ±0.033 °C/s (a corner's plateau
    down = (start < -0.02) & (end < -0.02)          # bends inside: the lag's test below covers it)
    diff = err[up].mean() - err[down].mean()
    se = np.hypot(err[up].std() / np.sqrt(up.sum()), err[down].std() / np.sqrt(down.sum()))
    assert abs(diff) < max(4 * se, 2e-4), (diff, se)


def test_a_held_channel_keeps_its_readings_grid_where_rows_were_dropped():
    """A DAQ that drops rows (here 1, 3 and 37 of them, and one row in every 997) leaves the file's row numbers off
    the readings' grid, which runs on in time: found by rows, a 1 Hz channel held at 10 Hz was missed (three
    drops: 0.45 s stale) or given a period of 0.999 s. The grid is kept in time (`reduction._on_rows`)."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    prog = ramp_programme(-20.0, 20.0, rate_c_per_min=2.0, legs=2, soak_ends_s=300.0)
    cols = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=3, temperature_every=10)
    keep = np.ones(len(cols["time_s"]), bool)
    for a, n in [(5003, 37), (20011, 3), (31000, 1)] + [(i, 1) for i in range(1000, 40000, 997)]:
        keep[a:a + n] = False
    cols = {k: v[keep] for k, v in cols.items()}
    pl = plateaus(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "dropped"))
    assert pl.temperature_held_s == pytest.approx(1.0, rel=1e-6)
    _no_leg_difference(cols, pl)


def test_a_held_channel_is_found_through_timestamp_jitter():
    """Timestamps jittering ± 1 ms (a DAQ's clock): the log's median spacing came out 7e−5 low, which over 25 800
    rows put the readings' grid 1.7 rows off and the heating/cooling legs 5σ apart. Each file's own spacing is
    taken over its plateaus."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    prog = ramp_programme(-20.0, 20.0, rate_c_per_min=2.0, legs=2, soak_ends_s=300.0)
    cols = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=3, temperature_every=10)
    cols["time_s"] = cols["time_s"] + np.random.default_rng(7).uniform(-1e-3, 1e-3, len(cols["time_s"]))
    pl = plateaus(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "clock"))
    assert pl.temperature_held_s == pytest.approx(1.0, rel=1e-5)
    assert pl.temperature_held_jitter_s == 0.0
    _no_leg_difference(cols, pl)


@pytest.mark.parametrize("programme", ["legs", "steps"])
def test_a_quantised_fresh_channel_on_short_legs_is_not_taken_for_held(programme):
    """A noise-free 0.1 °C channel on legs of a few steps: its crossings keep one spacing along each leg and whole
    minutes keep them on one grid across the soaks, while the corners make a tenth of its changes reverse. A review
    found both logs taken for held (60 s and 12 s), the temperatures then 2–8 × further off."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme, soak_programme
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    prog = (ramp_programme(20.0, 21.0, rate_c_per_min=0.1, legs=6, soak_ends_s=120.0) if programme == "legs"
            else soak_programme([20.0, 20.5] * 8, 300.0, ramp_c_per_min=0.5))
    cols = chamber_log(polynomial_laws(), prog, Plan(dwell_s=10.0), seed=1, sensor_noise_c=0.0,
                       temperature_resolution_c=0.1)
    pl = plateaus(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "fresh"))
    assert pl.temperature_held_s == 0.0


@pytest.mark.slow
def test_a_lag_fitted_through_a_held_temperature_channel_is_the_true_one():
    """End to end, a 1 Hz temperature channel forward-filled at 10 Hz on a lagged ramp (τ_th = 600 s, −20 … 30 °C):
    τ̂ within 3 of its stated σ of the truth and the table within its band. Before the re-timing τ̂ was 599.32 ±
    0.06 s (11σ short) and θ_B 3.2 band σ off, no check failing. (30 s, most of it compiling)"""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme, truth_angles
    from gyroid.fitting import fit
    from gyroid.io import Log
    from gyroid.lut import build

    laws = polynomial_laws()
    cols = chamber_log(laws, ramp_programme(-20.0, 30.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0),
                       Plan(dwell_s=10.0), lag_s=600.0, seed=2, temperature_every=10)
    res = fit(Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "held"),
              temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45)
    assert res.plateaus.temperature_held_s == pytest.approx(1.0)
    lag = res.thermal_lag
    assert abs(lag["tau_s"] - 600.0) < 3 * lag["tau_s_stderr"], lag
    tab = build(res, -20.0, 30.0).columns
    truth = truth_angles(laws, tab["temperature_c"])
    inside = tab["extrapolated"] == 0
    for k in ("theta_b_deg", "theta_mk_deg"):
        z = (tab[k] - truth[k]) / tab[k.replace("_deg", "_sigma_deg")]
        assert np.max(np.abs(z[inside])) < 3.0, k

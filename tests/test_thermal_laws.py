"""Temperature laws that are not polynomials (gyroid/temperature.py, the model selection in gyroid/fitting.py):
knees, Arrhenius factors and the degree the data demand, against the independent chamber generator
(data_synth/chamber.py). The thermal lag's tests are in test_thermal.py."""

import math

import numpy as np
import pytest


@pytest.fixture(scope="module")
def knee_fit():
    """A chamber log of the independent generator with a tanh knee 3 °C wide at 0 °C (1° in θ_B) on Arrhenius
    and polynomial laws, two legs −20 → 25 → −20 °C at 2 °C/min, the sensor noisy to 0.01 °C, no lag."""
    from data_synth.chamber import Plan, chamber_log, knee_laws, ramp_programme
    from gyroid.fitting import fit
    from gyroid.io import Log

    laws = knee_laws(1.0)
    cols = chamber_log(laws, ramp_programme(-20.0, 25.0, rate_c_per_min=2.0, legs=2, soak_ends_s=300.0),
                       Plan(dwell_s=10.0), seed=21)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "knee")
    return fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=None), laws


def test_a_knee_is_found_and_its_table_is_honest(knee_fit):
    """The default selection finds the knee (where and how wide), every check passes (the sensor's noise times
    the steep slope is in the plateau covariance: without it the reduced χ² was 2.1 and four checks failed),
    and the table is within 3σ of the truth at every row; its step is refined until interpolation stays
    within the 1σ (1 °C rows were off by 0.01° at the knee: 30 floors of residual bias on a held-out ramp)."""
    from data_synth.chamber import truth_angles
    from gyroid import lut as L

    res, laws = knee_fit
    tm = res.temperature_model
    assert tm.has_knee and abs(tm.knee_c) < 1.0 and 2.0 < tm.knee_width_c < 4.5, tm.describe()
    assert [c.name for c in res.adequacy if c.result == "fail"] == []
    assert 0.8 < res.chi2 / res.dof < 1.2
    tab = L.build(res, -20.0, 25.0)
    assert [c.result for c in tab.checks] == ["pass"]
    T = tab.columns["temperature_c"]
    assert T[1] - T[0] < 1.0
    truth = truth_angles(laws, T)
    for k in ("theta_b_deg", "theta_mk_deg"):
        z = (tab.columns[k] - truth[k]) / tab.columns[k.replace("_deg", "_pointwise_sigma_deg")]
        assert np.max(np.abs(z)) < 3.5, (k, float(np.max(np.abs(z))))
        band = tab.columns[k.replace("_deg", "_sigma_deg")]      # the simultaneous band: 3σ holds every row
        assert np.max(np.abs(tab.columns[k] - truth[k]) / band) < 3.0, k
    assert np.max(np.abs(tab.columns["theta_b_deg"] - truth["theta_b_deg"])) < 0.005


def test_knee_refinement_reaches_the_true_knee_from_a_grid_point_beside_it(knee_fit):
    """`knee_refined` from 1.5 °C beside the generator's knee (0 °C) and 1.5× too narrow, on the chosen smooth
    base, ends within 0.4 °C and 15 % of its width (w = 3 °C), at a χ² no worse than at the truth itself."""
    from gyroid.drift import plateau_covariance
    from gyroid.fitting import fit_turntable, knee_refined

    res, _ = knee_fit
    pl, tm = res.plateaus, res.temperature_model
    white = plateau_covariance(pl, pl.pooled_covariance(), None)
    kw = dict(fixed={"k": 0.6}, latitude_deg=50.45, excess_noise=False)
    r = knee_refined(pl, tm.with_knee(1.5, 2.0), white, white, **kw)
    got = r.temperature_model
    assert abs(got.knee_c) < 0.4 and abs(got.knee_width_c / 3.0 - 1.0) < 0.15, got.describe()
    at_truth = fit_turntable(pl, temperature_model=tm.with_knee(0.0, 3.0), noise_cov=white, **kw)
    assert r.chi2 <= at_truth.chi2 + 1.0


@pytest.mark.slow
def test_a_knee_times_a_cubic_law_is_followed():
    """(`slow`: 60–76 s, the suite's longest test; `test_a_knee_is_found_and_its_table_is_honest` keeps a knee in the
    fast suite.) The second independent generator's knee (`data_synth.chamber2`): d_xx → d_xx,poly(T)·(1 + a s(T)), a cold-side
    tanh 4 °C wide at 0 °C times a cubic law, 1° in θ_B, on 2 °C/min ramps (no lag: that is tested elsewhere, and
    it doubles the time). It needs the knee's curvature columns (v² s, v³ s): with level and slope alone
    ``temperature_structure`` failed (χ² 318 on 212 dof on a 1 °C/min log with a 5 min lag) and the table was
    refused, 3.8σ off. Here the knee is found, no check fails, and θ_B, θ_MK are within 3.5σ of the generator's
    own laws at every row."""
    from data_synth import chamber2
    from gyroid import lut as L
    from gyroid.fitting import fit
    from gyroid.io import Log

    cols, truth = chamber2.make_log("knee", lag_s=0.0, plan="ramps", ramp_c_per_min=2.0, knee_step_deg=1.0, seed=7)
    res = fit(Log.from_columns(cols, "knee2"), temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45,
              thermal_lag=None)
    tm = res.temperature_model
    assert tm.has_knee and abs(tm.knee_c) < 0.5 and abs(tm.knee_width_c / 4.0 - 1.0) < 0.1, tm.describe()
    assert [c.name for c in res.adequacy if c.result == "fail"] == []
    lo, hi = (float(v) for v in np.percentile(res.plateaus.temperature_c, [0, 100]))
    tab = L.build(res, math.ceil(lo), math.floor(hi))
    T = tab.columns["temperature_c"]
    laws = chamber2.Laws("knee", knee_step_deg=1.0)
    for k, f in (("theta_b_deg", chamber2.truth_theta_b), ("theta_mk_deg", chamber2.truth_theta_mk)):
        z = (tab.columns[k] - f(T, laws)) / tab.columns[k.replace("_deg", "_pointwise_sigma_deg")]
        assert np.max(np.abs(z)) < 3.5, (k, float(np.max(np.abs(z))))


@pytest.mark.slow       # 45 s; the refusal of an indefinite band it led to is tests/test_lut.py's
def test_an_arrhenius_law_is_not_taken_for_a_knee_at_the_cold_end():
    """`chamber2`'s Arrhenius damping (0.10 / 0.14 / 0.12 eV, θ_B 21 … 32°) on 2 °C/min ramps, no lag (with a 5 min
    lag the same happens, in twice the time). Its best knee went to the cold end (−40 °C, 16 °C wide: the
    search's bounds), where its columns all but repeat the base's, and BIC took it; with the lag the
    coefficients' covariance was then indefinite (θ_B's 1σ 0 on 23 rows, written with exit 0 before the variance
    was checked: `test_lut.py::test_a_table_whose_band_is_not_a_positive_number_is_refused`). A knee less than a
    width inside the tested range is dropped: every 1σ is positive, no check fails and θ_B, θ_MK are within 3.5σ
    at every row."""
    from data_synth import chamber2
    from gyroid import lut as L
    from gyroid.fitting import fit
    from gyroid.io import Log

    laws = chamber2.Laws("arrhenius", arrhenius_ev=(0.10, 0.14, 0.12))
    cols, _ = chamber2.make_log(laws, lag_s=0.0, plan="ramps", ramp_c_per_min=2.0, seed=1)
    res = fit(Log.from_columns(cols, "arrhenius2"), temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45,
              thermal_lag=None)
    tm = res.temperature_model
    lo, hi = (float(v) for v in np.percentile(res.plateaus.temperature_c, [0, 100]))
    assert not tm.has_knee or lo + tm.knee_width_c <= tm.knee_c <= hi - tm.knee_width_c, tm.describe()
    tab = L.build(res, math.ceil(lo), math.floor(hi))
    checks = (*res.adequacy, *tab.checks)
    assert L.refusal(tab.columns, 0.01, checks) is None and [c.name for c in checks if c.result == "fail"] == []
    T = tab.columns["temperature_c"]
    for k, f in (("theta_b_deg", chamber2.truth_theta_b), ("theta_mk_deg", chamber2.truth_theta_mk)):
        s = tab.columns[k.replace("_deg", "_pointwise_sigma_deg")]
        assert np.all(s > 0)
        z = (tab.columns[k] - f(T, laws)) / s
        assert np.max(np.abs(z)) < 3.5, (k, float(np.max(np.abs(z))))
        assert np.max(np.abs(tab.columns[k] - f(T, laws)) / tab.columns[k.replace("_deg", "_sigma_deg")]) < 3.0, k


def test_no_knee_is_chosen_for_smooth_laws():
    """A knee on a polynomial costs 32 parameters in BIC (six columns on five free parameters, T_k, w): smooth
    laws keep their polynomial."""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.fitting import fit
    from gyroid.io import Log

    cols = chamber_log(polynomial_laws(), ramp_programme(-15.0, 15.0, rate_c_per_min=2.0, legs=2, soak_ends_s=300.0),
                       Plan(dwell_s=10.0), seed=22)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "smooth")
    res = fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=None)
    assert not res.temperature_model.has_knee and res.temperature_model.kind == "poly"


def test_a_spline_in_inverse_temperature_follows_an_arrhenius_factor_with_fewer_functions():
    """``invspline:K``: B-splines in x = −1000 K / T_K are a partition of unity and continue linearly in x beyond
    the range, and least squares with them follows exp(E_a/k_B (1/T_K − 1/T0_K)) (0.15 eV, −40 … 85 °C) more than
    ten times more closely than the same number of B-splines in T (closed form: the factor itself)."""
    from gyroid.fitted import from_fit_document
    from gyroid.temperature import for_temperatures, parse_temperature_model

    T = np.linspace(-40.0, 85.0, 600)
    arrhenius = np.exp(0.15 / 8.617333e-5 * (1.0 / (T + 273.15) - 1.0 / 298.15))
    err = {}
    for kind in ("spline", "invspline"):
        B = for_temperatures(T, 9, kind).basis(T)
        np.testing.assert_allclose(B.sum(axis=1), 1.0, atol=1e-12)
        err[kind] = np.abs(B @ np.linalg.lstsq(B, arrhenius, rcond=None)[0] - arrhenius).max()
    assert err["invspline"] * 10 < err["spline"] and err["invspline"] < 2e-4, err
    tm = for_temperatures(T, 9, "invspline")
    x = -1000.0 / (np.array([-70.0, -60.0, -50.0]) + 273.15)
    b = tm.basis(np.array([-70.0, -60.0, -50.0]))
    np.testing.assert_allclose((b[2] - b[1]) / (x[2] - x[1]), (b[1] - b[0]) / (x[1] - x[0]), rtol=1e-6, atol=1e-9)
    assert parse_temperature_model("invspline:12") == ("invspline", 12, None)
    with pytest.raises(ValueError, match="invspline:K"):
        parse_temperature_model("invspline:x")
    with pytest.raises(ValueError, match="'poly', 'spline' or 'invspline'"):
        from_fit_document({"temperature_model": {"kind": "cubic"}}, "fit.json")


@pytest.mark.parametrize("lag_s, rate_c_per_min", [(0.0, 4.0), pytest.param(300.0, 2.0, marks=pytest.mark.slow)])
def test_an_arrhenius_cold_end_is_followed_by_a_spline_in_inverse_temperature(lag_s, rate_c_per_min):
    """Arrhenius damping (0.15 eV: the biases 5× larger at −40 °C than at 25 °C) logged on two legs −40 → 10 →
    −40 °C: every check passes and the table is within 3.5σ and 0.005° of the truth at every row. At 4 °C/min
    without a lag (10 s), and (slow: 2 min) at 2 °C/min with a 5 min lag, where ``auto`` takes a spline with knots
    uniform in 1/T_K (ΔBIC 93 against the best spline in T, which spends its knots everywhere; at 4 °C/min the
    margin is 10, too close to assert) and the lag filter's start error, 60× its steady variance, is in the
    plateau covariance (without it ``within_plateau_chi2`` failed at p = 4e−4 on such a log); τ_th is within 3
    of its stated σ."""
    from data_synth.chamber import Plan, arrhenius_laws, chamber_log, ramp_programme, truth_angles
    from gyroid import lut as L
    from gyroid.fitting import fit
    from gyroid.io import Log

    laws = arrhenius_laws(0.15, poly=True)
    cols = chamber_log(laws, ramp_programme(-40.0, 10.0, rate_c_per_min=rate_c_per_min, legs=2, soak_ends_s=600.0),
                       Plan(dwell_s=10.0), lag_s=lag_s, seed=23)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "arrhenius")
    steps = []
    res = fit(log, temperature_model="auto", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag="auto" if lag_s else None,
              progress=steps.append)
    # every candidate scored is reported to the progress callback as it is tried
    tried = {m.split(": ")[1].split(" (")[0] for m in steps if m.startswith("temperature model: ") and "knee" not in m}
    assert set(res.selection_scores) - tried <= {k for k in res.selection_scores if k.startswith("knee")}, steps
    if lag_s:
        assert res.temperature_model.kind == "invspline", res.temperature_model.describe()
        lag = res.thermal_lag           # its 1σ holds the sensor's correlated share and the spline's approximation
        assert "tau_s_stderr_scope" not in lag and lag["tau_s_stderr_approximation"] > 0, lag
        assert abs(lag["tau_s"] - lag_s) < 3 * lag["tau_s_stderr"], lag
    assert [c.name for c in res.adequacy if c.result == "fail"] == []
    tab = L.build(res, -40.0, 10.0)
    truth = truth_angles(laws, tab.columns["temperature_c"])
    inside = tab.columns["extrapolated"] == 0
    for k in ("theta_b_deg", "theta_mk_deg"):
        err = (tab.columns[k] - truth[k])[inside]
        z = err / tab.columns[k.replace("_deg", "_pointwise_sigma_deg")][inside]
        assert np.max(np.abs(z)) < 3.5, (k, float(np.max(np.abs(z))))
        assert np.max(np.abs(err)) < 0.005


def test_a_degree_the_data_demand_is_taken_over_bics_choice():
    """`_degree_the_data_demand`: BIC's polynomial winner goes up one degree while the next degree's likelihood-ratio
    test rejects it at p < 1e-3 (χ²_Δedf; scipy.stats as the reference), and stays where it is not (a χ² drop of
    29.2 on 5 coefficients, the chamber3 soak log's, is p = 2e-5; a drop of 16 on 6 is p = 0.014), or where no higher
    degree was fitted. Splines and knees are left alone."""
    from types import SimpleNamespace

    from scipy.stats import chi2

    from gyroid.fitting import DEGREE_STEP_P, _degree_the_data_demand

    def fits(chi2s, per_degree=6):
        return {f"poly:{d}": (("poly", d), SimpleNamespace(chi2=c, edf=per_degree * (d + 1))) for d, c in enumerate(chi2s)}

    assert chi2.sf(29.2, 5) < DEGREE_STEP_P < chi2.sf(16.0, 6)
    assert _degree_the_data_demand("poly:4", fits([1e9, 1e6, 5e4, 1e4, 2000.0, 1957.0])) == "poly:5"
    assert _degree_the_data_demand("poly:4", fits([1e9, 1e6, 5e4, 1e4, 2000.0, 1970.8], per_degree=5)) == "poly:5"
    assert _degree_the_data_demand("poly:3", fits([1e9, 1e6, 5e4, 2000.0, 1984.0, 1980.0])) == "poly:3"
    assert _degree_the_data_demand("poly:2", fits([1e9, 1e6, 2100.0, 2050.0, 2000.0, 1999.0])) == "poly:4"
    assert _degree_the_data_demand("poly:5", fits([1e9, 1e6, 5e4, 1e4, 2000.0, 1957.0])) == "poly:5"
    assert _degree_the_data_demand("spline:15", fits([1e9, 1e6])) == "spline:15"


def _chamber4(tmp_path, *args):
    """A log and its truth from `data_synth.chamber4` (a reviewer's independent generator)."""
    import json

    from data_synth import chamber4
    from gyroid.io import read_log

    out = tmp_path / "c4.csv"
    chamber4.main(["--out", str(out), *args])
    return read_log(out), json.loads((tmp_path / "c4.csv.truth.json").read_text())


def test_a_lag_on_a_one_way_ramp_is_not_taken_for_absent(tmp_path):
    """One heating ramp, nothing soaked: a resonator 10 min behind the sensor reads as the same laws 20 °C off
    (θ_B 0.165° at z 1 667 with "thermal lag not needed" and every check passing, in a review). The log cannot
    tell: ``thermal_lag_identifiable`` fails, and refuses the table; with soaks shorter than 3 τ_th too (600 s
    soaks under a 600 s lag had τ_th 369 s and θ_B 48σ off). Both legs, or a given lag, pass."""
    from types import SimpleNamespace

    from gyroid import lut as L
    from gyroid.adequacy import _lag_identifiable
    from gyroid.reduction import plateaus

    sought = SimpleNamespace(thermal_lag={"selected": "likelihood-ratio test", "tau_s": 0.0})
    common = ["--seed", "1", "--plan", "ramps", "--dwell-s", "10", "--ramp", "3", "--tau-s", "600", "--t-start", "0",
              "--t-stop", "30", "--fs", "5"]
    one_way = plateaus(_chamber4(tmp_path, *common, "--soak-s", "0", "--legs", "1")[0])
    assert _lag_identifiable(one_way, sought).result == "fail"
    assert _lag_identifiable(one_way, SimpleNamespace(thermal_lag={"selected": "given", "tau_s": 600.0})).result == "untested"
    soaked = plateaus(_chamber4(tmp_path, *common, "--soak-s", "600", "--legs", "1")[0])
    short = SimpleNamespace(thermal_lag={"selected": "likelihood-ratio test", "tau_s": 369.0})
    assert _lag_identifiable(soaked, short).result == "fail"
    assert _lag_identifiable(soaked, SimpleNamespace(thermal_lag={"selected": "likelihood-ratio test", "tau_s": 100.0})
                             ).result == "pass"
    both = plateaus(_chamber4(tmp_path, *common, "--soak-s", "0", "--legs", "2")[0])
    assert _lag_identifiable(both, sought).result == "pass"
    assert "thermal_lag_identifiable" in L.REFUSING_CHECKS


def test_a_slow_loop_on_a_chamber_ramp_filters_the_ramp_too(tmp_path):
    """A 2 s first-order loop on an 8 °C/min ramp, both legs (a reviewer's generator, `data_synth.chamber4`, which
    filters the whole output): the loop lags the ramp inside every plateau, not only the steps between them.
    Modelled as steps of the levels alone, the heating and cooling trends went into the plateaus' own shape
    coefficients: ``heating_cooling`` failed (p 1e−20) and ``settling_model`` too (1.15 > 1.059), a refused table on an honest log. With the loop's ramp response (`gyroid.fitting.ramp_terms`) both pass,
    and θ_B, θ_MK are within the table's simultaneous 3σ (the band's critical value c times the pointwise 1σ,
    `gyroid.lut.simultaneous_band`) at every degree."""
    from gyroid.fitting import band_on_grid, fit, on_temperature_grid

    log, truth = _chamber4(tmp_path, "--seed", "1", "--plan", "ramps", "--ramp", "8", "--settle-tau", "2")
    res = fit(log, temperature_model="poly:3", latitude_deg=50.45, fix={"k": 0.6}, thermal_lag=None)
    assert res.plateaus.transient_modelled
    checks = {c.name: c for c in res.adequacy}
    assert checks["heating_cooling"].result == "pass", checks["heating_cooling"]
    assert checks["settling_model"].result == "pass", checks["settling_model"]
    T = np.arange(-40.0, 85.5, 1.0)
    grid, c = on_temperature_grid(res, T), band_on_grid(res, T)
    for k in ("theta_b_deg", "theta_mk_deg"):
        value, se = grid[k]
        z = (value - np.interp(T, np.asarray(truth["T"]), np.asarray(truth[k]))) / se
        assert np.max(np.abs(z)) < c, (k, float(np.max(np.abs(z))), c)


@pytest.mark.slow
def test_a_knee_between_soaks_widens_the_table_by_the_places_the_data_allow(tmp_path):
    """Soaks every 10 °C and a knee 5 °C wide at 0 °C (a reviewer's generator, `data_synth.chamber4`): the fit went
    through every soak with its knee 9.95 °C wide at 3.34 °C, and between the soaks the table missed the truth by
    0.1° at a 1σ of 2e−4° (z 607, exit 0, every check passing). The knee places the data allow
    (`gyroid.fitting.knee_alternatives`) now widen the 1σ: within 3σ of the truth at every degree, and refused at
    the default --max-sigma-deg."""
    from gyroid import lut as L
    from gyroid.fitting import fit

    log, truth = _chamber4(tmp_path, "--seed", "1", "--plan", "plateaus", "--dwell-s", "20", "--soak-s", "300",
                           "--drop-transitions", "--knee", "add", "--knee-w", "5", "--knee-t0", "0",
                           "--knee-bxx", "0.06", "--knee-bxy", "0.4")
    res = fit(log, temperature_model="auto", latitude_deg=50.45, thermal_lag="auto")
    assert res.temperature_model.has_knee and res.knee_alternatives
    tab = L.build(res, -40.0, 85.0)
    assert L.refusal(tab.columns, 0.01, tuple(res.adequacy) + tuple(tab.checks))
    T = np.asarray(tab.columns["temperature_c"])
    whole = (np.abs(T - np.round(T)) < 1e-9) & (np.asarray(tab.columns["extrapolated"]) == 0)
    Tt = np.asarray(truth["T"])
    for k in ("theta_b_deg", "theta_mk_deg"):
        true = np.interp(T[whole], Tt, np.asarray(truth[k]))
        err = (np.asarray(tab.columns[k])[whole] - true + 45.0) % 90.0 - 45.0
        z = err / np.asarray(tab.columns[k.replace("_deg", "_sigma_deg")])[whole]
        assert np.max(np.abs(z)) < 3.0, (k, float(np.max(np.abs(z))))

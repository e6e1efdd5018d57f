"""Model adequacy, settling and sign conventions, on logs of the independent generator `data_synth.realistic`.

Truth comes from the generator (its own implementation of seed eq. 12); the checks' false-alarm rates
over many ideal logs are measured by studies/fit_coverage.py (docs/adequacy.md), not here.
"""

import dataclasses
import json

import numpy as np
import pytest

from data_synth.realistic import TRUTH_PAPER, Noise, ScaleFactor, Settling, derived, turntable_log
from gyroid import fit
from gyroid.cli import main
from gyroid.errors import InputError
from gyroid.io import csv_text
from gyroid.log import Log
from gyroid.reduction import plateaus


def log_of(seed=1, fs=50.0, **kw):
    return Log.from_columns(turntable_log(seed=seed, sample_rate_hz=fs, **kw), f"seed{seed}.csv")


def results(res):
    return {c.name: c.result for c in res.adequacy}


def test_ideal_log_passes_every_check():
    res = fit(log_of(seed=3), latitude_deg=50.45)
    got = results(res)
    assert set(got) >= {"settling", "angle_harmonics", "rate_sign", "scale_factor_linearity", "time_order",
                        "within_plateau_chi2", "covariance"}
    assert "fail" not in got.values(), got
    # one rate magnitude: the scale-factor linearity is tested only against a rate offset, and says so
    assert any("rate magnitude" in c.detail for c in res.adequacy if c.name == "scale_factor_linearity")
    # a wrong latitude is such a rate offset: the same log fitted at the equator fails that check
    wrong = fit(log_of(seed=3), latitude_deg=0.0)
    assert results(wrong)["scale_factor_linearity"] == "fail"


@pytest.mark.parametrize("tau", [0.01, 0.05, 0.2, 1.0])
def test_settling_is_measured_from_the_log(tau):
    pl = plateaus(log_of(seed=2, fs=100.0, settling=Settling(tau)), "auto")
    tr = pl.transient
    assert tr.detected and tr.tau_s[0] == pytest.approx(tau, rel=0.02) and tr.amplitude[0] == pytest.approx(1, abs=0.03)
    assert pl.settle_auto
    if tau < 1.0:    # cleared by the drop
        assert not pl.transient_modelled and pl.settle_s > 0
    else:            # longer than half a plateau clears: the fit models it, shape from the samples
        assert pl.transient_modelled and pl.settle_s == 0 and tr.order[0] == 1
    if tau <= 0.05:  # short transients are dropped: ln(step/tolerance) ≈ 14 time constants of 2τ (the safety)
        assert 20 * tau < pl.settle_s < 40 * tau
    # no transient: nothing dropped
    assert plateaus(log_of(seed=2, fs=100.0), "auto").settle_s == 0.0


def test_a_given_settle_time_that_leaves_a_transient_fails_and_names_the_time(tmp_path, capsys):
    path = tmp_path / "tt.csv"
    path.write_text(csv_text(turntable_log(seed=4, sample_rate_hz=100.0, settling=Settling(0.05))))
    out = tmp_path / "fit"
    code = main(["fit", str(path), "--out", str(out), "--latitude-deg", "50.45", "--settle-s", "0.1", "--strict",
                 "--no-plots", "--quiet"])
    err = capsys.readouterr().err
    assert code == 3, err
    assert "WARNING: adequacy check settling_time failed" in err and "the data need" in err
    doc = json.loads((out / "fit.json").read_text())            # written and marked
    assert "settling_time" in doc["adequacy"]["failed"] and doc["settling"]["transient_detected"]
    # the default (auto) fits the same log with honest angles and no failed check
    assert main(["fit", str(path), "--out", str(tmp_path / "auto"), "--latitude-deg", "50.45", "--strict",
                 "--no-plots", "--quiet"]) == 0
    doc = json.loads((tmp_path / "auto" / "fit.json").read_text())
    truth = derived(TRUTH_PAPER)
    for k in ("theta_mk_deg", "theta_b_deg"):
        d = doc["derived"][k]
        assert abs(d["value"] - truth[k]) < 4 * d["stderr"], (k, d, truth[k])


def test_scale_factor_nonlinearity_is_modelled_with_several_rate_magnitudes():
    """Four rate magnitudes: the linear model's score test asks for the IEEE 1431 terms, the refit recovers
    the generator's quadratic term (its own formula: Ω + qΩ²/100) and leaves the products unbiased."""
    from gyroid.fitting import ieee1431_figures

    rates = (10.0, -10.0, 30.0, -30.0, 60.0, -60.0, 100.0, -100.0)
    plan = dict(fs=10.0, rates_dps=rates, thetas_deg=np.arange(0, 180, 18.0))
    res = fit(log_of(seed=5, sf=ScaleFactor(quadratic=1e-3), **plan), latitude_deg=50.45)
    assert res.scale_factor_selection["model"] == "IEEE 1431 polynomial"
    q, se = res.scale_factor["quadratic"]
    assert abs(q - 1e-3) < 4 * se and se < 1e-4
    for name in ("cubic", "asymmetry"):
        v, e = res.scale_factor[name]
        assert abs(v) < 4 * e
    truth = derived(TRUTH_PAPER)
    for k in ("theta_mk_deg", "theta_b_deg"):
        assert abs(res.derived[k] - truth[k]) < 4 * res.derived_stderr[k], k
    # IEEE 1431 nonlinearity of Ω + 1e-3 Ω²/100 over ±100 °/s against its line through the origin: the
    # largest deviation is at ±100 °/s, about 1e-3 × 100 = 0.1 °/s, i.e. ~1000 ppm of full scale
    fig = ieee1431_figures(res)
    assert fig["nonlinearity_ppm"]["value"] == pytest.approx(1000, rel=0.1)
    assert results(res)["scale_factor_linearity"] == "pass" and "fail" not in results(res).values()
    clean = fit(log_of(seed=5, **plan), latitude_deg=50.45)
    assert clean.scale_factor_selection["model"] == "linear" and not clean.scale_factor
    assert results(clean)["scale_factor_linearity"] == "pass"


def test_a_plan_of_three_rates_fits_the_one_term_it_separates():
    """+90, −90, +30 °/s: three rates carry the bias, the scale factor and one more even-or-odd term. With a
    quadratic nonlinearity the score test asks for the terms, and the refit takes the quadratic alone (it
    stopped with exit 2, "cannot identify the model", when it took all three)."""
    from gyroid.fitting import identifiable_scale_factor_terms

    plan = dict(fs=10.0, rates_dps=(90.0, -90.0, 30.0), thetas_deg=np.arange(0, 180, 18.0))
    res = fit(log_of(seed=8, sf=ScaleFactor(quadratic=1e-3), **plan), latitude_deg=50.45)
    assert res.scale_factor_selection["model"] == "IEEE 1431 polynomial"
    assert res.scale_factor_selection["terms"] == ["quadratic"] and list(res.scale_factor) == ["quadratic"]
    q, se = res.scale_factor["quadratic"]
    assert abs(q - 1e-3) < 4 * se and se < 1e-4
    truth = derived(TRUTH_PAPER)
    for k in ("theta_mk_deg", "theta_b_deg"):
        assert abs(res.derived[k] - truth[k]) < 4 * res.derived_stderr[k], k
    # n distinct rates (rest counted) carry at most n − 2 terms
    pl = res.plateaus
    for rates, want in (((90.0, -90.0, 30.0), ("quadratic",)), ((90.0, -90.0), ()), ((30.0, -30.0, 90.0, -90.0),
                        ("quadratic", "cubic")), ((0.0, 30.0, -30.0, 90.0, -90.0), ("quadratic", "cubic", "asymmetry")),
                        ((60.0, 60.0, 0.0), ())):
        r = np.resize(np.asarray(rates), len(pl))
        assert identifiable_scale_factor_terms(dataclasses.replace(pl, table_rate_dps=r), 0.0032) == want, rates


@pytest.mark.parametrize("kw,cause", [
    ({"sign": -1}, "table-rate sign is reversed"),
    ({"swap_channels": True}, "z_x and z_y look swapped"),
])
def test_sign_traps_are_refused_with_the_cause(kw, cause, tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text(csv_text(turntable_log(seed=6, sample_rate_hz=25.0, **kw)))
    code = main(["fit", str(path), "--out", str(tmp_path / "o"), "--latitude-deg", "50.45", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and cause in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_theta_reversed_or_in_radians_is_refused():
    cols = turntable_log(seed=7, sample_rate_hz=25.0)
    for change, cause in ((lambda th: -th, "measured the other way"), (np.radians, "radians")):
        c = dict(cols, theta_deg=change(cols["theta_deg"]))
        with pytest.raises(InputError, match=cause):
            fit(Log.from_columns(c, "x.csv"), latitude_deg=50.45)


def test_flicker_is_measured_within_the_plateaus():
    """A flicker floor of 2e-5 (above the 1.2e-5 white error of a plateau mean): the within-plateau Haar
    statistics alone recover it, so the plateau means hold no drift beyond it and the check passes."""
    res = fit(log_of(seed=8, fs=100.0, noise=Noise(flicker_x=2e-5, flicker_y=2e-5)), latitude_deg=50.45)
    d = res.noise["drift"]
    for c in "xy":
        assert d["within_plateau"][f"flicker_{c}"] == pytest.approx(2e-5, rel=0.25)
        assert d[f"flicker_{c}"] == pytest.approx(2e-5, rel=0.25)
        assert d[f"rw_{c}"] < 1e-6
    assert results(res)["within_plateau_chi2"] == "pass"


@pytest.mark.parametrize("seed", [2, 8])
def test_a_rate_offset_that_the_drift_took_up_is_found(seed):
    """A log at 50.45° fitted with a latitude of 30° holds a rate offset of Ω_E (sin 50.45° − sin 30°) = 1.13e−3 °/s.
    Over the angle sweep, in time order, its pattern is a slow sinusoid in x, and the fit takes it for a random walk
    in x (seen: the log's noise is white), whose weights leave the plug-in score test p = 0.005 and 0.013 on these
    seeds, and D_x_d_xy 4.7σ and 9.5σ off (blind review, 2026-12-25). Under the noise re-estimated with the
    offset among the fixed effects (`gyroid.adequacy.rate_offset_test`) the walk goes and the check fails; the
    offset it reports is the true one within 4 of its σ."""
    import re

    from gyroid.adequacy import rate_offset_test
    from gyroid.constants import EARTH_RATE_DPS

    res = fit(log_of(seed=seed, fs=100.0), latitude_deg=30.0)
    check = next(c for c in res.adequacy if c.name == "scale_factor_linearity")
    assert res.noise["drift"]["rw_seen_x"] and check.result == "fail", check.detail
    plug_chi2 = float(re.search(r"chi2 = ([0-9.]+) on 1 dof", check.detail).group(1))
    assert plug_chi2 < 10.83           # below χ²₁'s 0.1 % point: the plug-in test alone passes it
    off, se = (float(v) for v in re.search(r"an extra rate of ([-+0-9.e]+) \+- ([0-9.e-]+) deg/s", check.detail).groups())
    truth = EARTH_RATE_DPS * (np.sin(np.radians(50.45)) - np.sin(np.radians(30.0)))
    assert abs(off - truth) < 4 * se, (off, se, truth)
    # the same log at its own latitude sees no drift, and the check passes
    right = fit(log_of(seed=seed, fs=100.0), latitude_deg=50.45)
    assert results(right)["scale_factor_linearity"] == "pass"
    assert rate_offset_test(right, np.zeros((2 * len(right.plateaus), 1))) is None


def test_a_rate_offset_is_tested_on_a_plan_of_several_magnitudes():
    """Four rate magnitudes separate a constant rate offset from the scale-factor terms, which have no constant
    column: a wrong latitude (30° given for a 50.45° log) failed no check on 20 of 20 seeds of a review's plan, with
    D_x_d_xy 12σ off. The ``rate_offset`` check tests that column; at the right latitude it passes."""
    four = (10.0, -10.0, 30.0, -30.0, 60.0, -60.0, 100.0, -100.0)
    cols = turntable_log(seed=6, sample_rate_hz=100.0, rates_dps=four, thetas_deg=np.arange(20) * 9.0)
    wrong = fit(Log.from_columns(cols, "x.csv"), latitude_deg=30.0)
    assert results(wrong)["rate_offset"] == "fail"
    assert results(wrong)["scale_factor_linearity"] == "pass"      # the nonlinearity columns do not see it
    right = fit(Log.from_columns(cols, "x.csv"), latitude_deg=50.45)
    assert "fail" not in results(right).values(), results(right)


def test_a_rate_error_set_anew_at_every_plateau_is_found():
    """The table turns 0.005 °/s (83 ppm) off its logged rate, by a fresh random amount on every plateau. The noise
    model takes the excess scatter of the means for flicker, whose correlation between neighbours makes the
    scale factors look precise (a blind review: their errors 3.5× too small, exit 0). ``plateau_pairs`` compares
    adjacent plateaus' differences with what the noise model gives: it fails on that log and passes on the same
    log without the error."""
    cols = turntable_log(seed=4, sample_rate_hz=100.0)
    clean = fit(Log.from_columns(cols, "clean.csv"), latitude_deg=50.45)
    assert results(clean)["plateau_pairs"] == "pass"
    rate = np.asarray(cols["table_rate_dps"], dtype=float)
    theta = np.asarray(cols["theta_deg"], dtype=float)
    run = np.cumsum(np.r_[True, (np.diff(rate) != 0) | (np.diff(theta) != 0)]) - 1
    logged = rate + np.random.default_rng(11).normal(0.0, 0.005, run.max() + 1)[run]     # the truth is `rate`
    bad = fit(Log.from_columns({**cols, "table_rate_dps": logged}, "jitter.csv"), latitude_deg=50.45)
    check = next(c for c in bad.adequacy if c.name == "plateau_pairs")
    assert check.result == "fail" and check.statistic > 1.5, check
    # the advice: with the table's measured rate logged beside the commanded one, the plateaus sit at their true rates
    measured = fit(Log.from_columns({**cols, "table_rate_dps": logged, "table_rate_measured_dps": rate}, "m.csv"),
                   latitude_deg=50.45)
    assert results(measured)["plateau_pairs"] == "pass"


@pytest.mark.parametrize("q, seen_within", [(3e-5, True), (3e-6, False)])
def test_random_walk_is_estimated_and_named(q, seen_within):
    """A random walk of q = 3e-5/sqrt(s) shows inside 6 s plateaus (the Haar statistics at 2.6 s see it: 6 and
    19 nats over flicker alone, x and y) and between them: the check passes. One of 3e-6 moves the means by
    ~7e-5 over the run but is invisible inside a plateau: the within-plateau noise cannot explain the means (a
    warning, not a failure). Either way the joint estimate recovers q within the sampling error of one run.
    (Inside a plateau a walk trades off against flicker: on this seed one of 1e-5 gains 0.0 and 0.5 nats over
    flicker alone, one of 2e-5 1.3 and 6.7; `within_estimate` keeps a walk beyond 3 nats.)"""
    res = fit(log_of(seed=8, fs=100.0, noise=Noise(rw_x=q, rw_y=q)), latitude_deg=50.45)
    d = res.noise["drift"]
    for c in "xy":
        assert d[f"rw_{c}"] == pytest.approx(q, rel=0.5)
        assert d[f"slow_drift_{c}"]
        assert (d["within_plateau"][f"rw_{c}"] > 0.3 * q) == seen_within
    assert results(res)["within_plateau_chi2"] == ("pass" if seen_within else "warn")
    assert "fail" not in results(res).values()


def test_uncertainty_budget_type_b(tmp_path):
    """GUM budget: a table-rate scale error ε makes the fitted scale factors (1 + ε)× the true ones (the
    closed form: z = MK·Ω with Ω = (1 + ε)·logged), so k·D moves by k·D·10⁻⁶ per ppm and the angles and
    biases do not; a ±100 ppm rectangular accuracy is u = 100/√3 ppm; U = 2 u_c."""
    path = tmp_path / "tt.csv"
    path.write_text(csv_text(turntable_log(seed=6, sample_rate_hz=50.0)))
    out = tmp_path / "fit"
    assert main(["fit", str(path), "--out", str(out), "--latitude-deg", "50.45", "--table-rate-accuracy", "100",
                 "--latitude-accuracy-deg", "0.5", "--no-plots", "--quiet"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    b = doc["uncertainty_budget"]
    sens = b["sensitivities"]["table_rate_per_ppm"]
    for k in ("k_D_x", "k_D_y"):
        assert sens[k] == pytest.approx(doc["products"][k]["value"] * 1e-6, rel=1e-3)
        row = b["quantities"][k]
        assert row["type_b"]["table_rate"] == pytest.approx(abs(sens[k]) * 100 / np.sqrt(3), rel=1e-9)
        assert row["expanded_k2"] == pytest.approx(2 * np.sqrt(row["type_a"] ** 2 + sum(v**2 for v in row["type_b"].values())))
    assert abs(sens["theta_mk_deg"]) < 1e-9 and abs(sens["D_x_d_xx"]) < 1e-3 * doc["products"]["D_x_d_xx"]["stderr"]
    # 1° of latitude moves the Earth rate Ω_E sin φ by δΩ = Ω_E cos φ π/180, a rate offset: it adds
    # ∓MK δΩ to the channels, which the d_xy biases would carry as +2k_D_x δΩ and −2k_D_y δΩ; the model's
    # constraint D_y_d_xy = D_x_d_xy k_D_y/k_D_x forbids opposite signs, so the fit takes a small compromise
    d_omega = 15.041067 / 3600 * np.cos(np.radians(50.45)) * np.pi / 180
    lat = b["sensitivities"]["latitude_per_deg"]
    assert 1e-3 < abs(lat["D_x_d_xy"]) / (2 * doc["products"]["k_D_x"]["value"] * d_omega) < 1.01
    assert abs(lat["k_D_x"]) < 1e-6 * doc["products"]["k_D_x"]["value"]
    assert b["quantities"]["D_x_d_xy"]["type_b"]["latitude"] == pytest.approx(abs(lat["D_x_d_xy"]) * 0.5 / np.sqrt(3))
    assert main(["fit", str(path), "--out", str(tmp_path / "bad"), "--latitude-deg", "50.45",
                 "--table-rate-accuracy", "-1", "--no-plots", "--quiet"]) == 2


def test_matched_filter_sees_a_small_transient_and_rarely_a_false_one():
    """A DAQ that drops the first 0.5 s = 10τ of every plateau leaves e^{-10} of each step: too little for the
    χ² over the half-plateau profile, enough to bias k·D by 0.7σ over 80 plateaus. The matched filter
    (best τ, look-elsewhere threshold by simulation) finds it; on ideal logs it fires at its nominal 1 % per
    channel (100 logs: expected 2, at most 5 allowed)."""
    from scipy.stats import chi2

    found, chi2_alone = 0, 0
    for seed in range(10):
        tr = plateaus(log_of(seed=seed, fs=100.0, settling=Settling(0.05), trim_s=0.5)).transient
        found += tr.detected
        chi2_alone += any(chi2.sf(x, tr.dof) < 1e-3 for x in tr.chi2)
    assert found >= 8 and chi2_alone <= 2
    false = sum(plateaus(log_of(seed=100 + s, fs=100.0)).transient.detected for s in range(100))
    assert false <= 5


def test_ideal_log_keeps_the_white_noise_precision():
    """On an ideal log (white noise, no transient) the default errors stay at the Cramér–Rao bound: the
    sample-level white-noise errors with nothing dropped (the Gaussian model's CRLB at the estimated S),
    within 10 %, for every product and both angles."""
    log = log_of(seed=12, fs=100.0)
    res = fit(log, latitude_deg=50.45)
    crlb = fit(log, latitude_deg=50.45, settle_s=0.0, white_noise_errors=True)
    ratio = np.array(res.product_stderr) / np.array(crlb.product_stderr)
    assert np.all(ratio <= 1.1), ratio
    for k in ("theta_mk_deg", "theta_b_deg"):
        assert res.derived_stderr[k] <= 1.1 * crlb.derived_stderr[k], k


def test_the_time_order_statistic_is_standard_normal_after_a_smooth_fit():
    """The lag-1 autocorrelation of fit residuals r = (I − QQᵀ)u, u white, is biased by the projection when
    the model's columns are smooth in time (a temperature model on a ramp): the plain ρ̂√n sits near −0.7
    at n = 1 700, k = 30 (a false-alarm rate of 0.5 % at the 0.1 % level), near −1 at n = 400, k = 20.
    `lag1_statistic`'s z, standardised by the projection's exact mean and variance, is N(0, 1) over 600
    replicates."""
    from gyroid.adequacy import lag1_statistic

    rng = np.random.default_rng(5)
    n, k, reps = 400, 20, 600
    t = np.linspace(-1.0, 1.0, n)
    J = np.polynomial.legendre.legvander(t, k - 1)
    Q = np.linalg.qr(J)[0]
    U = rng.standard_normal((reps, n))
    R = U - (U @ Q) @ Q.T
    z = np.array([lag1_statistic(r, J)[1] for r in R])
    plain = np.sum(R[:, 1:] * R[:, :-1], axis=1) / np.sum(R**2, axis=1) * np.sqrt(n)
    assert abs(z.mean()) < 0.15 and 0.91 < z.std() < 1.09, (z.mean(), z.std())
    assert plain.mean() < -0.7                      # what the plain statistic did


def test_a_covariance_that_is_not_positive_definite_gives_no_stderr_and_fails_the_check():
    """A variance gᵀΣg < 0 has no square root: it was clipped to a stderr of 0, written with exit 0. Now the
    stderr is NaN (null in fit.json) and the ``covariance`` check fails, naming the quantities; rounding (a
    variance a hair below 0 along a direction the data fix exactly) still reads 0."""
    from gyroid.adequacy import check_fit
    from gyroid.fitting import _with_cov_y, definite_variance
    from gyroid.io import to_json
    from gyroid.reports import fit_document

    assert definite_variance(-1e-12, 1.0) == 0.0 and np.isnan(definite_variance(-1e-8, 1.0))
    res = fit(log_of(seed=4), latitude_deg=50.45)
    assert results(res)["covariance"] == "pass"
    bad = _with_cov_y(res, -res.solution.cov_y)          # negative definite: every free direction
    assert np.isnan(bad.derived_stderr["theta_b_deg"]) and np.isnan(bad.product_stderr.D_x_d_xx)
    check = next(c for c in check_fit(bad) if c.name == "covariance")
    assert check.result == "fail" and "theta_b_deg" in check.detail and "D_x_d_xx" in check.detail
    doc = json.loads(to_json(fit_document(bad)))
    assert doc["derived"]["theta_b_deg"]["stderr"] is None


def test_the_score_tests_null_holds_the_lag_filters_temperature_error_across_plateaus():
    """A lagged Arrhenius ramp with a 0.01 °C sensor: the lag filter's error is common to the plateaus within τ_th
    of each other, and moves the means by G e_T where the laws are steep. Plateau means drawn from the model's
    full covariance C + G K Gᵀ (built densely here: K from `temperature_error_cross_times` on the identity), and
    the ``heating_cooling`` columns scored as `check_fit` scores them: the corrected statistic
    bᵀ(I + HᵀKH)⁻¹b has the χ²_k mean and a 1 % tail of 1 %; without the correction the mean is about 1.5 k and
    a fifth of right logs fall below p = 0.01 (on seed 2002's full run the check failed at p = 5e−4 with the
    sensor, 0.56 without one)."""
    from scipy.special import chdtrc

    from data_synth.chamber import Plan, arrhenius_laws, chamber_log, ramp_programme
    from gyroid import adequacy as A
    from gyroid.thermal import plateau_temperatures, temperature_error_cross_times

    cols = chamber_log(arrhenius_laws(0.15, poly=True), ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2,
                                                                       soak_ends_s=600.0),
                       Plan(dwell_s=10.0), lag_s=300.0, seed=2002, sensor_noise_c=0.01)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "arrhenius")
    res = fit(log, temperature_model="invspline:15", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=300.0)
    pl, g = res.plateaus, res.temperature_slopes
    assert g is not None and g.shape == (len(pl), 2)
    n = len(pl)
    C = res.plateau_cov
    if C.ndim == 3:
        C = np.einsum("nij,nm->nimj", C, np.eye(n)).reshape(2 * n, 2 * n)
    G = np.zeros((2 * n, n))
    G[0::2], G[1::2] = np.diag(g[:, 0]), np.diag(g[:, 1])
    K = temperature_error_cross_times(pl, np.eye(n))
    draw = np.linalg.cholesky(C + G @ K @ G.T)
    W = np.linalg.inv(np.linalg.cholesky(C))
    J = W @ res.solution.jacobian       # τ_th given, not fitted: no lag direction to project out
    Q = np.linalg.qr(J)[0]
    _, slope, slope_se = plateau_temperatures(pl, pl.lag_s, slopes=True, q=pl.lag_q)
    sgn = np.sign(np.where(np.abs(slope) > 4.0 * slope_se, slope, 0.0))
    th, rate = np.radians(2.0 * pl.theta_deg), pl.table_rate_dps + res.earth_rate_dps
    T = pl.temperature_c
    legs = [sgn * p * f for p in (np.cos(th), np.sin(th), rate * np.cos(th), rate * np.sin(th))
            for f in (1.0, (T - T.mean()) / np.ptp(T))]
    WX = W @ A._per_channel(legs, legs)
    full = A._temperature_cross(res, W)
    once = {}

    def cross(u):       # u depends on the columns alone: the same in every draw
        if "E" not in once:
            once["E"] = full(u)
        return once["E"]

    rng = np.random.default_rng(9)
    fixed, plain = [], []
    for _ in range(200):
        r = W @ (draw @ rng.standard_normal(2 * n))
        r -= Q @ (Q.T @ r)
        fixed.append(A._score_test(r, J, WX, Q, cross))
        plain.append(A._score_test(r, J, WX, Q))
    k = fixed[0][1]
    assert k == 16
    lm, lm_plain = np.array([f[0] for f in fixed]), np.array([f[0] for f in plain])
    se = np.sqrt(2.0 * k / len(lm))
    assert abs(lm.mean() - k) < 4 * se, (lm.mean(), k)
    assert lm_plain.mean() > k + 10 * se, lm_plain.mean()
    assert np.mean(chdtrc(k, lm) < 0.01) < 0.035
    assert np.mean(chdtrc(k, lm_plain) < 0.01) > 0.1

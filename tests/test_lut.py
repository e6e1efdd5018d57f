"""Temperature models and lookup tables against the thermal generator's truth (data_synth.thermal)."""

import dataclasses
import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from data_synth.thermal import params_at, plateau_plan, ramp_log, thermal_log
from data_synth.turntable import steady_outputs
from gyroid.cli import main
from gyroid.fitting import fit_temperature, on_temperature_grid
from gyroid.io import Log
from gyroid.lut import build_table, two_angle
from gyroid.model import derived, products
from gyroid.params import Params
from gyroid.reduction import plateaus


def as_plateaus(cols):
    return plateaus(Log.from_columns(cols, "thermal.csv"))


def truth_angles(device, T):
    d = derived(products(Params(**params_at(device, T))))
    return np.asarray(d["theta_b_deg"]), np.asarray(d["theta_mk_deg"])


@pytest.fixture(scope="module")
def thermal_csv(tmp_path_factory, paper_device):
    """The acceptance log: 10 Hz, plateaus every 10 °C from −40 to +70, 5 angles × (±60 °/s, rest), 30 s."""
    from tests.conftest import write_log

    return write_log(tmp_path_factory.mktemp("thermal") / "thermal.csv", thermal_log(paper_device, seed=21))


@pytest.fixture(scope="module")
def lut_dir(tmp_path_factory, thermal_csv):
    out = tmp_path_factory.mktemp("lut") / "lut"
    assert main(["lut", str(thermal_csv), "--out", str(out), "--latitude-deg", "50.45", "--fix", "k=0.6",
                 "--t-min", "-40", "--t-max", "85", "--t-step", "1", "--quiet"]) == 0
    return out


def test_lut_acceptance_against_truth(lut_dir, paper_device):
    doc = json.loads((lut_dir / "lut.json").read_text())
    c = {k: np.asarray(v) for k, v in doc["columns"].items()}
    inside = (c["temperature_c"] >= -40) & (c["temperature_c"] <= 70)
    T = c["temperature_c"][inside]
    tb, tmk = truth_angles(paper_device, T)
    eb = c["theta_b_deg"][inside] - tb
    em = c["theta_mk_deg"][inside] - tmk
    assert np.abs(eb).max() < 0.05 and np.abs(em).max() < 0.02
    # the 1σ are consistent with the errors (z-scores of a smooth, correlated curve: max below 4), and the band's
    # 1σ (pointwise times c/3, c the simultaneous critical value of the two curves) holds every row within 3
    assert np.abs(eb / c["theta_b_pointwise_sigma_deg"][inside]).max() < 4
    assert np.abs(em / c["theta_mk_pointwise_sigma_deg"][inside]).max() < 4
    band = doc["metadata"]["band"]
    assert 3.0 < band["critical_value"] < 5.0 and band["factor"] == pytest.approx(band["critical_value"] / 3)
    np.testing.assert_allclose(c["theta_b_sigma_deg"], band["factor"] * c["theta_b_pointwise_sigma_deg"], rtol=1e-12)
    assert np.abs(eb / c["theta_b_sigma_deg"][inside]).max() < 3 and np.abs(em / c["theta_mk_sigma_deg"][inside]).max() < 3
    assert list(c["extrapolated"][c["temperature_c"] > 70.5]) == [1] * 15
    assert c["extrapolated"][inside].sum() == 0
    meta = doc["metadata"]
    prov = meta["provenance"]
    assert prov["inputs"][0]["sha256"] and prov["gyroid_version"] and prov["created_utc"] and prov["command_line"]
    assert meta["max_linear_interpolation_error_deg"]["theta_b_deg"] < 1e-4
    # the residual differential bias at the tabulated angle is zero by construction, with its 1σ
    assert np.abs(c["residual_bias_dps"]).max() < 1e-9 and np.all(c["residual_bias_sigma_dps"] > 0)
    for name in ("lut.csv", "lut.h", "lut.png", "fit.json"):
        assert (lut_dir / name).stat().st_size > 0


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_header_compiles_and_interpolates_like_the_json(lut_dir, tmp_path):
    header = lut_dir / "lut.h"
    subprocess.run(["gcc", "-Wall", "-Werror", "-c", "-x", "c", str(header), "-o", str(tmp_path / "h.o")], check=True)
    prog = tmp_path / "t.c"
    temps = [float(t) for t in np.linspace(-45.0, 90.0, 41)]
    prog.write_text('#include <stdio.h>\n#include "%s"\nint main(void){\n' % header
                    + "".join(f'printf("%.9g %.9g\\n", gyroid_lut_interp(gyroid_lut_theta_b_deg, {t!r}f), '
                              f"gyroid_lut_interp(gyroid_lut_theta_mk_deg, {t!r}f));\n" for t in temps)
                    + "return 0;}\n")
    subprocess.run(["gcc", "-Wall", "-Werror", "-std=c99", str(prog), "-o", str(tmp_path / "t")], check=True)
    out = np.array([line.split() for line in subprocess.run([str(tmp_path / "t")], capture_output=True,
                                                            text=True, check=True).stdout.splitlines()], float)
    c = json.loads((lut_dir / "lut.json").read_text())["columns"]
    for j, col in enumerate(("theta_b_deg", "theta_mk_deg")):
        ref = np.interp(temps, c["temperature_c"], c[col])  # clamps at the ends, like the helper
        np.testing.assert_allclose(out[:, j], ref, atol=5e-5)


def polynomial_device(device, noise_scale=1e-4):
    """Every parameter linear in T (so the poly:1 model is exact), with little noise."""
    thermal = {"t0_c": 25.0, "k": {}, "D_x": {"a1": -3e-4}, "D_y": {"a1": 2e-4}, "d_xx": {"a1": 2e-3},
               "d_yy": {"a1": -1.5e-3}, "d_xy": {"a1": 8e-3}}
    noise = {**device.noise, "sigma_x_dps": device.noise["sigma_x_dps"] * noise_scale,
             "sigma_y_dps": device.noise["sigma_y_dps"] * noise_scale, "settle_tau_s": 0.0}
    return dataclasses.replace(device, thermal=thermal, noise=noise)


def test_smoothing_spline_recovers_the_angles(thermal_csv, paper_device):
    from gyroid.io import read_log

    pl = plateaus(read_log(thermal_csv))
    res, scores = fit_temperature(pl, "spline", 8, fixed={"k": 0.6}, latitude_deg=50.45)
    assert res.temperature_model.kind == "spline" and len(scores) == 9
    assert 0 < res.edf < len(res.free_names)  # the penalty takes effective degrees of freedom away
    T = np.arange(-40.0, 71.0)
    g = on_temperature_grid(res, T)
    tb, tmk = truth_angles(paper_device, T)
    assert np.abs(g["theta_b_deg"][0] - tb).max() < 0.05
    assert np.abs(g["theta_mk_deg"][0] - tmk).max() < 0.02
    assert np.abs((g["theta_b_deg"][0] - tb) / g["theta_b_deg"][1]).max() < 4


def test_exact_polynomial_dependence_is_recovered(paper_device):
    dev = polynomial_device(paper_device)
    pl = as_plateaus(thermal_log(dev, plateau_plan(dwell_s=10.0), seed=2, sensor_noise_c=0.0))
    res, _ = fit_temperature(pl, "fixed", 1, fixed={"k": 0.6}, latitude_deg=50.45)
    tm = res.temperature_model
    coef = np.array([tm.physical(c) for c in res.coef])  # per (T − T_ref)^j
    for i, name in enumerate(Params._fields):
        p_ref = params_at(dev, tm.t_ref_c)[name]
        slope = (params_at(dev, tm.t_ref_c + 1.0)[name] - params_at(dev, tm.t_ref_c - 1.0)[name]) / 2.0
        assert coef[i, 0] == pytest.approx(float(p_ref), rel=1e-6)
        assert coef[i, 1] == pytest.approx(float(slope), rel=1e-4, abs=1e-12)


def test_two_angle_equals_full_model_on_noise_free_data(paper_device):
    dev = polynomial_device(paper_device, noise_scale=1e-7)
    pl = as_plateaus(thermal_log(dev, plateau_plan(dwell_s=10.0), seed=3, sensor_noise_c=0.0))
    res, _ = fit_temperature(pl, "fixed", 1, fixed={"k": 0.6}, latitude_deg=50.45)
    T = np.arange(-40.0, 71.0, 5.0)
    full = on_temperature_grid(res, T)["theta_b_deg"][0]
    two = two_angle(pl, res.earth_rate_dps, 2, T)["theta_b_deg"]
    truth, _ = truth_angles(dev, T)
    np.testing.assert_allclose(full, truth, atol=1e-7)
    np.testing.assert_allclose(two, full, atol=1e-7)


def test_degree_selection(paper_device):
    pl = as_plateaus(thermal_log(paper_device, plateau_plan(dwell_s=10.0), seed=4))
    res, scores = fit_temperature(pl, "bic", None, fixed={"k": 0.6}, latitude_deg=50.45, max_degree=4)
    assert res.temperature_model.degree >= 3 and set(scores) == {0, 1, 2, 3, 4}
    dev = polynomial_device(paper_device, noise_scale=0.3)
    pl = as_plateaus(thermal_log(dev, plateau_plan(dwell_s=10.0), seed=5))
    res, scores = fit_temperature(pl, "cv", None, fixed={"k": 0.6}, latitude_deg=50.45, max_degree=3)
    assert res.temperature_model.degree == 1, scores


def test_table_flags_extrapolation(paper_device):
    pl = as_plateaus(thermal_log(paper_device, plateau_plan(temperatures_c=(0, 20, 40), dwell_s=10.0), seed=6))
    res, _ = fit_temperature(pl, "fixed", 2, fixed={"k": 0.6}, latitude_deg=50.45)
    table = build_table(res, pl, -10.0, 50.0, 5.0)
    expected = (table["temperature_c"] < pl.temperature_c.min()) | (table["temperature_c"] > pl.temperature_c.max())
    np.testing.assert_array_equal(table["extrapolated"], expected.astype(int))
    assert table["extrapolated"][0] == 1 and table["extrapolated"][-1] == 1 and table["extrapolated"][4] == 0


def test_apply_lut_reduces_the_bias_over_temperature(tmp_path, lut_dir, paper_device):
    """A ramp from −40 to +85 °C with θ following the table: the differential bias falls > 3000× below θ = 0's."""
    from gyroid.io import read_lut
    from gyroid.lut import angle_of
    from tests.conftest import write_log

    table = read_lut(lut_dir / "lut.json")
    log = write_log(tmp_path / "follow.csv", ramp_log(paper_device, angle_of(table), rate_c_per_min=2.0, seed=8))
    out = tmp_path / "applied"
    assert main(["apply-lut", str(log), "--lut", str(lut_dir / "lut.json"), "--out", str(out),
                 "--latitude-deg", "50.45", "--quiet"]) == 0
    s = json.loads((out / "apply.json").read_text())
    assert s["calibrated_bins"]["median_reduction_lower_95"] > 3000
    assert s["calibration_limited_bins"] == 0      # the table's 1σ is not what limits the residual here
    # the bins above the tested 70 degC are flagged as extrapolated, apart from the headline
    assert s["n_extrapolated_bins"] > 0 and s["extrapolated_bins"] is not None
    assert s["temperature_range_c"][0] < -38 and s["temperature_range_c"][1] > 83
    # and the residual agrees with the truth at the tabulated angle (noise-free device evaluation)
    rows = np.genfromtxt(out / "apply.csv", delimiter=",", names=True)
    T = rows["temperature_c"]
    p = params_at(paper_device, T)
    th = angle_of(table)(T)
    zx, zy = steady_outputs(p, th, 0.0)
    zx1, zy1 = steady_outputs(p, th, 1.0)
    truth = (zy - zx) / ((zy1 - zx1) - (zy - zx))
    z = (rows["residual_bias_dps"] - truth) / rows["residual_bias_stderr_dps"]
    assert np.sqrt(np.mean(z**2)) < 1.5


def test_lut_bad_options(tmp_path, thermal_csv, capsys):
    assert main(["lut", str(thermal_csv), "--out", str(tmp_path / "o"), "--format", "xml", "--quiet"]) == 2
    assert "--format" in capsys.readouterr().err
    assert main(["apply-lut", str(thermal_csv), "--lut", str(thermal_csv), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # an MCMC run on a thermal log: the second test stage
def test_lut_sigmas_from_a_posterior(tmp_path, paper_device):
    """`gyroid lut --posterior`: the posterior 1σ of θ_B(T) agree with the delta method (near-linear model)."""
    from tests.conftest import write_log

    log = write_log(tmp_path / "t.csv", thermal_log(paper_device, plateau_plan(dwell_s=10.0), seed=9))
    common = [str(log), "--latitude-deg", "50.45", "--fix", "k=0.6", "--temperature-model", "poly:3", "--quiet"]
    assert main(["mcmc", *common, "--out", str(tmp_path / "post"), "--walkers", "48", "--steps", "2500",
                 "--no-plots"]) == 0
    assert main(["lut", *common, "--out", str(tmp_path / "lutP"), "--posterior", str(tmp_path / "post")]) == 0
    assert main(["lut", *common, "--out", str(tmp_path / "lutD")]) == 0
    p = json.loads((tmp_path / "lutP" / "lut.json").read_text())
    d = json.loads((tmp_path / "lutD" / "lut.json").read_text())
    assert p["metadata"]["uncertainty"].startswith("posterior")
    ratio = np.array(p["columns"]["theta_b_sigma_deg"]) / np.array(d["columns"]["theta_b_sigma_deg"])
    assert 0.75 < ratio.min() and ratio.max() < 1.3, ratio
    np.testing.assert_allclose(p["columns"]["theta_b_deg"], d["columns"]["theta_b_deg"])
    # a posterior of another temperature model is refused
    bad = [str(log), "--latitude-deg", "50.45", "--fix", "k=0.6", "--temperature-model", "poly:2", "--quiet"]
    assert main(["lut", *bad, "--out", str(tmp_path / "lutX"), "--posterior", str(tmp_path / "post")]) == 2
    assert not (tmp_path / "lutX").exists()


def test_lut_on_a_two_angle_ramp_at_rest(tmp_path, paper_device):
    """Logs at rest (θ alternating 0/45° on a ramp): the table comes from the two-angle method alone."""
    from tests.conftest import write_log

    log = write_log(tmp_path / "ramp.csv", ramp_log(paper_device, None, rate_c_per_min=2.0, seed=12))
    out = tmp_path / "lut"
    assert main(["lut", str(log), "--out", str(out), "--latitude-deg", "50.45", "--quiet"]) == 0
    doc = json.loads((out / "lut.json").read_text())
    c = doc["columns"]
    T = np.array(c["temperature_c"])
    tb, _ = truth_angles(paper_device, T)
    inside = np.array(c["extrapolated"]) == 0
    assert np.abs(np.array(c["theta_b_deg"])[inside] - tb[inside]).max() < 0.005
    assert all(v is None for v in c["theta_mk_deg"])  # not identifiable at rest
    assert "Earth-rate" in doc["metadata"]["systematic"]
    if shutil.which("gcc"):
        subprocess.run(["gcc", "-Wall", "-Werror", "-c", "-x", "c", str(out / "lut.h"), "-o", str(tmp_path / "h.o")],
                       check=True)


def test_a_table_whose_band_is_not_a_positive_number_is_refused():
    """A 1σ of 0 or NaN on a tested row (an indefinite covariance: `fitting.delta_on_grid` gives NaN) is refused by
    name; before, the variance was clipped at 0 and such a table went out with exit 0 and σ = 0 on 110 rows."""
    from gyroid.lut import refusal

    T = np.arange(-40.0, 86.0, 1.0)
    good = {"temperature_c": T, "extrapolated": np.zeros(len(T), int),
            "theta_b_sigma_deg": np.full(len(T), 1e-4), "theta_mk_sigma_deg": np.full(len(T), 1e-4)}
    assert refusal(good, 0.01) is None
    for bad_value in (0.0, np.nan):
        tab = {**good, "theta_b_sigma_deg": good["theta_b_sigma_deg"].copy()}
        tab["theta_b_sigma_deg"][3:7] = bad_value
        why = refusal(tab, 0.01)
        assert why is not None and "no positive 1 sigma at -37 .. -34 degC (4 rows)" in why, why
    tab = {**good, "extrapolated": (T > 80).astype(int), "theta_b_sigma_deg": np.where(T > 80, 0.0, 1e-4)}
    assert refusal(tab, 0.01) is None                   # extrapolated rows are not the tested range


def test_a_table_from_too_few_temperatures_is_refused(tmp_path):
    """A quadratic through 3 chamber temperatures passes through their means with nothing left to test it: its
    1σ then covers the noise but not the model's error between them (24σ off in θ_B for the paper device's
    laws, measured). The ``temperature_coverage`` check fails and the table is refused (exit 3, no lut.h)."""
    from data_synth import load_device
    from data_synth.thermal import plateau_plan, thermal_log
    from gyroid.cli import main
    from gyroid.io import csv_text

    dev = load_device("paper")
    cols = thermal_log(dev, plan=plateau_plan((-40.0, 15.0, 70.0)), seed=3, sample_rate_hz=1.0, latitude_deg=50.45)
    (tmp_path / "t3.csv").write_text(csv_text({c: cols[c] for c in ("time_s", "theta_deg", "table_rate_dps",
                                                                     "temperature_c", "z_x", "z_y")}))
    out = tmp_path / "lut"
    assert main(["lut", str(tmp_path / "t3.csv"), "--out", str(out), "--latitude-deg", "50.45", "--fix", "k=0.6",
                 "--temperature-model", "poly:2", "--thermal-lag-s", "none", "--quiet"]) == 3
    assert not (out / "lut.h").exists()
    doc = json.loads((out / "lut.json").read_text())
    assert "temperature_coverage" in json.dumps(doc["metadata"])


def test_a_grid_too_coarse_for_the_tables_precision_is_refused_with_the_step_that_does():
    """Firmware interpolates linearly between rows. For θ(T) = a T² the error in every interval peaks at its
    middle at exactly a h²/4 (closed form). Above the table's 1σ the check says so and passes; above the error
    a row may have at all (--max-sigma-deg) it fails and the table is refused. Both name a step at which the
    error is within the 1σ."""
    from gyroid.lut import interpolation_check, interpolation_errors, refusal

    a, sigma = 1e-3, 1e-4

    def table(h):
        T = np.arange(-40.0, 85.0 + h / 2, h)
        return {"temperature_c": T, "theta_b_deg": a * T**2, "theta_mk_deg": 0.0 * T, "extrapolated": 0 * T.astype(int),
                "theta_b_sigma_deg": np.full(len(T), sigma), "theta_mk_sigma_deg": np.full(len(T), sigma)}

    def curve(T):
        return {"theta_b_deg": a * T**2, "theta_mk_deg": 0.0 * T}

    tab = table(1.0)
    err = interpolation_errors(tab, curve)
    assert np.allclose(err["theta_b_deg"], a * 1.0**2 / 4, rtol=1e-12)       # 2.5e-4 deg: 2.5 sigma
    warn = interpolation_check(tab, err, max_sigma_deg=0.01)
    assert warn.result == "pass" and warn.statistic == pytest.approx(2.5)
    assert refusal(tab, 0.01, [warn]) is None
    chk = interpolation_check(tab, err, max_sigma_deg=1e-4)
    assert chk.result == "fail" and "interpolation" in refusal(tab, 1e-4, [chk])
    for c in (warn, chk):
        step = float((c.advice or c.detail).split("--t-step ")[1].split()[0])
        assert step < 1.0 / math.sqrt(2.5)
        fine = table(step)
        assert interpolation_check(fine, interpolation_errors(fine, curve), 1e-4).result == "pass"


def test_bins_where_the_tables_own_sigma_dominates_are_flagged():
    """apply.json names the bins where the table's 1σ exceeds twice the log's noise floor: a residual beyond 3
    floors there is within the table's stated uncertainty (a WARNING, not a verdict of fault)."""
    from gyroid.reports import apply_document

    T = np.arange(-40.0, 86.0)
    se = np.full(T.size, 1e-4)
    ts = np.where(np.abs(T) < 4, 5e-4, 5e-5)
    rng = np.random.default_rng(3)
    bias = rng.standard_normal(T.size) * np.hypot(se, ts)
    bins = {"temperature_c": T, "n": np.full(T.size, 600), "residual_bias_dps": bias, "residual_bias_stderr_dps": se,
            "table_sigma_dps": ts, "raw_bias_theta0_dps": np.full(T.size, 1.0), "reduction": 1.0 / np.abs(bias),
            "reduction_lower_95": 1.0 / (np.abs(bias) + 2 * se), "extrapolated": np.zeros(T.size, int)}
    doc = apply_document({"bins": bins, "tested_range_c": (-40.0, 85.0), "earth_rate_dps": 0.0}, {})
    assert doc["calibration_limited_bins"] == 7
    assert any("-3.0 .. 3.0 degC" in w and "calibration" in w for w in doc["warnings"]), doc["warnings"]
    assert doc["calibrated_bins"]["p_max_noise_and_table"] > 1e-3    # within the noise and the table's σ together
    # the same residuals against a table that claims 5e-5 everywhere: not calibration-limited but wrong there
    doc = apply_document({"bins": {**bins, "table_sigma_dps": np.full(T.size, 5e-5)}, "tested_range_c": (-40.0, 85.0),
                          "earth_rate_dps": 0.0}, {})
    assert doc["calibration_limited_bins"] == 0 and len(doc["warnings"]) == 1 and "does not describe" in doc["warnings"][0]


def test_a_selection_won_by_its_most_flexible_candidate_is_on_the_edge_even_after_knees():
    from gyroid.fitting import selection_edge

    sc = {"poly:0": 9.0, "poly:3": 5.0, "spline:48": 3.0, "spline:99": 1.0, "knee:poly:3:0:3": 2.0}
    assert selection_edge(sc) == "spline:99"            # the knees tried after it do not hide the edge
    assert selection_edge({**sc, "knee:poly:3:0:3": 0.5}) is None
    assert selection_edge({**sc, "spline:99": 4.0}) is None
    assert selection_edge({0.01: 1.0, 0.1: 2.0, 1.0: 3.0}, both_ends=True) == 0.01
    assert selection_edge({0.01: 1.0, 0.1: 2.0, 1.0: 3.0}) is None
    # two spline families (``auto``: in 1/T_K, then in T): the finest of either winning is an edge, a polynomial not
    two = {"poly:3": 5.0, "invspline:9": 4.0, "invspline:16": 0.5, "spline:9": 4.5, "spline:16": 3.0}
    assert selection_edge(two) == "invspline:16"
    assert selection_edge({**two, "invspline:9": 0.2}) is None            # invspline:9 wins: not its family's finest
    assert selection_edge({**two, "spline:16": 0.1}) == "spline:16"
    assert selection_edge({**two, "poly:3": 0.0}) is None
    from gyroid.adequacy import _selection_edge       # the adequacy entry (lut.json, WARNING, exit 3 under --strict)

    assert _selection_edge(two).result == "fail" and "invspline:16" in _selection_edge(two).detail
    assert _selection_edge({**two, "poly:3": 0.0}).result == "pass"


def test_the_band_critical_value_matches_its_closed_forms():
    """`max_abs_z_quantile`, the simultaneous critical value behind the table's band: 3 for rows along one
    direction (one Gaussian value), the c of (2Φ(c) − 1)^r = 0.9973 for r orthogonal rows, and for a cubic's rows
    over a range (the law of a table) the value of a direct simulation of δ ~ N(0, Σ), below Scheffé's √χ²_4."""
    from scipy.optimize import brentq
    from scipy.stats import chi2, norm

    from gyroid.fitting import BAND_LEVEL, max_abs_z_quantile

    rng = np.random.default_rng(7)
    A = rng.standard_normal((6, 6))
    cov = A @ A.T + np.eye(6)
    one = np.outer(rng.uniform(0.1, 3.0, 40), rng.standard_normal(6))
    assert max_abs_z_quantile(one, cov) == pytest.approx(3.0, abs=0.08)
    for r in (2, 5, 20):
        c = brentq(lambda c: (2 * norm.cdf(c) - 1) ** r - BAND_LEVEL, 1.0, 10.0)
        assert max_abs_z_quantile(np.diag(rng.uniform(0.5, 2.0, r)), np.eye(r)) == pytest.approx(c, rel=0.02)
    t = np.linspace(-1.0, 1.0, 126)
    G = np.vander(t, 4)
    cov = np.diag([0.3, 1.0, 2.0, 0.5])
    got = max_abs_z_quantile(G, cov)
    assert got == max_abs_z_quantile(G, cov)                      # a fixed seed: the same table, the same band
    # and the same band in other coordinates of the coefficients (G Q, Qᵀ Σ Q: the same law, other SVD signs)
    for seed in range(4):
        Q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((4, 4)))
        assert max_abs_z_quantile(G @ Q, Q.T @ cov @ Q) == pytest.approx(got, rel=1e-9)
    d = np.random.default_rng(8).multivariate_normal(np.zeros(4), cov, size=100_000)
    direct = np.quantile(np.max(np.abs(d @ G.T) / np.sqrt(np.einsum("ij,jk,ik->i", G, cov, G)), axis=1), BAND_LEVEL)
    assert got == pytest.approx(direct, rel=0.03) and 3.0 < got < math.sqrt(chi2.ppf(BAND_LEVEL, 4))


def test_a_ramp_covers_a_temperature_per_two_degrees_and_a_soak_one():
    """``temperature_coverage`` counts a ramp's plateaus by the span they cover (one per 2 °C), a soak as one
    temperature however its plateaus scatter or drift: an 8 °C ramp (21 → 29 °C, plateaus at 82 temperatures) is
    enough for a straight line, which the 5 °C groups of the model selection had refused ("2 chamber temperatures
    for a polynomial of 2 coefficients"); three soaks are three temperatures, too few for a quadratic, whether
    their plateaus scatter by 0.2 or 0.5 °C or drift by 1.5 °C (1 °C groups, tried in between, counted the
    scattered ones as 5 or 6 and passed the quadratic: a review)."""
    from gyroid.adequacy import _temperature_coverage
    from gyroid.temperature import TemperatureModel

    class Pl:
        temperature_c = np.linspace(21.0, 29.0, 82)

    line = TemperatureModel("poly", 1, 25.0, 4.0)
    assert _temperature_coverage(Pl, line).result == "pass"
    quad = TemperatureModel("poly", 2, 15.0, 55.0)
    rng = np.random.default_rng(0)
    for soak in (rng.normal(0.0, 0.2, 90), rng.normal(0.0, 0.5, 90), np.tile(np.linspace(0.0, 1.5, 30), 3)):
        Pl.temperature_c = np.repeat([-40.0, 15.0, 70.0], 30) + soak
        check = _temperature_coverage(Pl, quad)
        assert check.result == "fail" and check.statistic == 3, check

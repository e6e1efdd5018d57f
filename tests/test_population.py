"""The population model of the temperature curves (issue 15): REML recovers a known random-effects population and
its predictions for a new unit cover at the nominal rate; `gyroid lut --population-prior` calibrates a unit from a
short chamber plan within its stated bands, refuses a unit unlike the population; `gyroid design --target lut
--population-prior` proposes a plan that meets its target. (The chamber-time study is
studies/fleet_population_prior.py.)"""

import json
from pathlib import Path

import numpy as np
import pytest

from gyroid.cli import main
from gyroid.population import fit_curve_model, legendre_basis

GRID = np.arange(-40.0, 70.0 + 1e-9, 5.0)


def _known_population(rng, n_units, T, s=7e-5, nugget=3e-5):
    """Units of an exact random-effects model: cubic Legendre coefficients ~ N(μ, Σ), white noise s, nugget."""
    mu = np.array([25.0, 0.3, 0.02, 0.002])
    sd = np.array([2.0, 0.5, 0.04, 0.002])
    corr = np.array([[1, 0.3, 0, 0], [0.3, 1, 0.2, 0], [0, 0.2, 1, -0.4], [0, 0, -0.4, 1]])
    S = np.outer(sd, sd) * corr

    def unit(Tobs):
        b = rng.multivariate_normal(mu, S)
        curve = lambda t: legendre_basis(t, 15.0, 55.0, 3) @ b          # noqa: E731
        y = curve(Tobs) + s * rng.standard_normal(len(Tobs)) + nugget * rng.standard_normal(len(Tobs))
        return curve, y

    return unit, mu, sd


def test_reml_recovers_a_known_population_and_a_new_unit_is_covered_at_the_nominal_rate():
    rng = np.random.default_rng(5)
    T = np.arange(-40.0, 71.0, 10.0)
    unit, mu, sd = _known_population(rng, 40, T)
    curves = [(T, unit(T)[1], np.full(len(T), 7e-5)) for _ in range(40)]
    m = fit_curve_model(curves, "x")
    assert m.degree == 3                                    # BIC finds the cubic
    assert m.selection["converged"]
    # 40 units: the spread of each coefficient within 35 % (its sampling error is about 11 %)
    assert np.all(np.abs(np.sqrt(np.diag(m.covariance)) / sd - 1) < 0.35), np.sqrt(np.diag(m.covariance))
    assert 1.5e-5 < m.nugget < 4.5e-5
    hits, alarms = [], 0
    Tobs = np.array([-40.0, 0.0, 30.0, 70.0])
    for _ in range(3000):
        curve, y = unit(Tobs)
        c = m.condition(Tobs, y, np.full(4, 7e-5), GRID)
        hits.append(np.abs(c["value"] - curve(GRID)) <= c["sigma"])
        alarms += c["p_value"] < 1e-3
    assert 0.62 <= np.mean(hits) <= 0.75, np.mean(hits)
    assert alarms <= 10, alarms                  # 1e-3 nominal: 3 expected of 3000 (a 1e-2 rate would give 30)
    # a unit whose cubic coefficient is 10 population sigma off conflicts with the prior
    curve, y = unit(Tobs)
    y = y + 10 * sd[3] * legendre_basis(Tobs, 15.0, 55.0, 3)[:, 3]
    assert m.condition(Tobs, y, np.full(4, 7e-5), GRID)["p_value"] < 1e-3


@pytest.fixture(scope="module")
def population(tmp_path_factory):
    """A population model of 40 synthetic units (data_synth.fleet.draw_unit), each with a 12-temperature chamber
    log at 2 Hz, built as `gyroid fleet report` builds it (the settling fixed, to save the suite's time)."""
    from data_synth.fleet import draw_unit
    from data_synth.presets import load_device
    from data_synth.thermal import thermal_log
    from gyroid.io import to_json
    from gyroid.log import Log
    from gyroid.lut import temperature_estimates
    from gyroid.population import fit_population, population_document
    from gyroid.reduction import plateaus

    d = tmp_path_factory.mktemp("population")
    pop = load_device("paper")
    rng = np.random.default_rng(11)
    est = {}
    for i in range(40):
        dev = draw_unit(pop, rng, f"P{i:02d}")
        cols = thermal_log(dev, seed=100 + i, sample_rate_hz=2.0, latitude_deg=50.45)
        est[dev.name] = temperature_estimates(plateaus(Log.from_columns(cols), settle_s=2.0), {}, 50.45)
    (d / "population.json").write_text(to_json(population_document(fit_population(est))))
    return d, pop, rng, est


def _write_unit(path, dev, temps, seed):
    from data_synth.thermal import plateau_plan, thermal_log

    cols = thermal_log(dev, plan=plateau_plan(tuple(temps)), seed=seed, sample_rate_hz=2.0, latitude_deg=50.45)
    names = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")
    np.savetxt(path, np.column_stack([cols[k] for k in names]), delimiter=",", header=",".join(names), comments="",
               fmt="%.10g")


def _truth_theta_b(dev, T):
    from data_synth.thermal import params_at

    p = params_at(dev, T)
    return 0.5 * np.degrees(np.arctan2(p["D_x"] * (p["d_xx"] - p["d_xy"]), p["D_y"] * (p["d_yy"] - p["d_xy"])))


def test_lut_with_the_population_prior_from_four_temperatures_and_a_unit_unlike_the_fleet(population, tmp_path):
    from dataclasses import replace

    from data_synth.fleet import draw_unit
    from gyroid.io import read_lut

    d, pop, rng, _ = population
    dev = draw_unit(pop, rng, "NEW")
    _write_unit(tmp_path / "short.csv", dev, (-40, 0, 30, 70), seed=7)
    args = ["--population-prior", str(d), "--latitude-deg", "50.45", "--t-min", "-40", "--t-max", "70",
            "--no-plots", "--quiet"]
    assert main(["lut", str(tmp_path / "short.csv"), "--out", str(tmp_path / "lut"), *args]) == 0
    t = read_lut(tmp_path / "lut" / "lut.json")
    err = (t["theta_b_deg"] - _truth_theta_b(dev, t["temperature_c"]) + 45.0) % 90.0 - 45.0
    assert np.all(np.abs(err) <= 4.0 * t["theta_b_sigma_deg"]), np.max(np.abs(err) / t["theta_b_sigma_deg"])
    assert np.max(t["theta_b_sigma_deg"]) < 5e-4
    meta = json.loads((tmp_path / "lut" / "lut.json").read_text())["metadata"]
    assert meta["adequacy"][0]["name"] == "population_conflict" and meta["adequacy"][0]["result"] == "pass"
    assert meta["population_prior"]["unit_temperatures_c"] == pytest.approx([-40, 0, 30, 70], abs=0.1)
    assert (tmp_path / "lut" / "lut.h").exists()
    # a unit whose d_xx law curves ten times as much as the fleet's: refused, no firmware header
    th = dict(dev.thermal)
    th["d_xx"] = {"a1": 0.001, "b": 0.03}
    odd = replace(dev, thermal=th)
    _write_unit(tmp_path / "odd.csv", odd, (-40, 0, 30, 70), seed=8)
    assert main(["lut", str(tmp_path / "odd.csv"), "--out", str(tmp_path / "odd"), *args]) == 3
    assert not (tmp_path / "odd" / "lut.h").exists()
    meta = json.loads((tmp_path / "odd" / "lut.json").read_text())["metadata"]
    assert meta["adequacy_failed"] == ["population_conflict"] and "conflict" in meta["refused"]


def test_design_proposes_the_shortest_plan_that_meets_its_target(population, tmp_path, capsys):
    d, _, _, _ = population
    assert main(["design", "--target", "lut", "--population-prior", str(d / "population.json"), "--target-sigma-deg",
                 "3e-4", "--out", str(tmp_path / "plan"), "--quiet"]) == 0
    doc = json.loads((tmp_path / "plan" / "design.json").read_text())
    p = doc["plan"]
    assert 2 <= len(p["temperatures_c"]) < 12 and p["max_sigma_deg"] <= 3e-4
    feasible = [r["total_s"] for r in doc["by_count"] if r["total_s"] is not None]
    assert p["total_s"] == min(feasible)
    assert (tmp_path / "plan" / "plan.csv").read_text().startswith("temperature_c,dwell_s,soak_s")
    # the prediction against a unit logged on that plan (15 plateaus per temperature, 2 s of settling each)
    from data_synth.fleet import draw_unit
    from data_synth.thermal import plateau_plan, thermal_log
    from gyroid.io import read_population
    from gyroid.log import Log
    from gyroid.lut import build_with_population, temperature_estimates
    from gyroid.reduction import plateaus

    _, pop_dev, rng, _ = population
    cols = thermal_log(draw_unit(pop_dev, rng, "D"), plan=plateau_plan(tuple(p["temperatures_c"]),
                                                                       dwell_s=p["dwell_s"] / 15 + 2.0),
                       seed=31, sample_rate_hz=2.0, latitude_deg=50.45)
    est = temperature_estimates(plateaus(Log.from_columns(cols), settle_s=2.0), {}, 50.45)
    tab, _ = build_with_population(est, read_population(d), -40.0, 70.0, 5.0)
    got = float(np.max(tab.columns["theta_b_sigma_deg"]))
    assert abs(got / p["max_sigma_deg"] - 1) < 0.15, (got, p["max_sigma_deg"])
    # below the population's floor: refused, nothing written
    assert main(["design", "--target", "lut", "--population-prior", str(d), "--target-sigma-deg", "1e-9",
                 "--out", str(tmp_path / "none"), "--quiet"]) == 2
    assert "below what the population model allows" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_the_fleet_report_builds_the_population_from_the_units_tables(population, tmp_path):
    """`gyroid fleet report` reads each unit's lut.json (its per-temperature fits: the fixture's 40 units), leaves
    out a failed unit and an outlier (one unit's d_xy 6 population σ high in the fleet table), and writes
    report/population.json: the same model `fit_population` gives on the other 38 units, at BIC's degree."""
    import math

    from data_synth.fleet import PARAMETER_SPREAD, draw_unit
    from data_synth.presets import DEG
    from gyroid.io import read_population, to_json, write_table_parquet
    from gyroid.population import fit_population

    _, pop, _, est = population
    rng = np.random.default_rng(11)                   # the fixture's devices, drawn again in the same order
    rows = []
    for i in range(40):
        dev = draw_unit(pop, rng, f"P{i:02d}")
        p = dict(dev.params)
        if i == 5:
            p["d_xy"] *= math.exp(6 * PARAMETER_SPREAD["d_xy"])
        e = est[dev.name]
        lut = tmp_path / "units" / dev.name / "lut"
        lut.mkdir(parents=True)
        cols = {k: e[k].tolist() for k in ("temperature_c", "theta_b_deg", "theta_b_sigma_deg",
                                           "scale_factor_per_dps", "raw_bias_theta0_dps")}
        (lut / "lut.json").write_text(to_json({"provenance": {}, "columns": cols, "metadata": {
            "temperature_estimates": {k: v.tolist() for k, v in e.items()}, "model": {"latitude_deg": 50.45}}}))
        rows.append({"serial": dev.name, "verdict": "fail" if i == 39 else "pass", "reason": None,
                     "k_D_x": p["k"] * p["D_x"] * DEG, "k_D_y": p["k"] * p["D_y"] * DEG, "D_x_d_xx": p["D_x"] * p["d_xx"],
                     "D_y_d_yy": p["D_y"] * p["d_yy"], "D_x_d_xy": p["D_x"] * p["d_xy"], "D_y_d_xy": p["D_y"] * p["d_xy"]})
    write_table_parquet(rows, tmp_path / "fleet.parquet")
    assert main(["fleet", "report", str(tmp_path), "--quiet"]) == 0
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert "P05" in report["outliers"]
    left = sorted(k for k in est if k not in report["outliers"] and k != "P39")
    got = read_population(tmp_path / "report")
    assert got["units"] == left and got["settings"]["latitude_deg"] == [50.45]
    want = fit_population({k: est[k] for k in left})["models"]
    assert want["theta_b_deg"].degree >= 3                  # not the degree 1 of a small fleet
    for q, m in want.items():
        assert got["models"][q].degree == m.degree
        np.testing.assert_allclose(got["models"][q].mean, m.mean, rtol=1e-12)
        np.testing.assert_allclose(got["models"][q].covariance, m.covariance, rtol=1e-9, atol=1e-30)
    assert (tmp_path / "report" / "population.png").exists()


@pytest.mark.slow
def test_a_fleet_calibrated_on_dask_gives_the_prior_of_a_unit_calibrated_at_four_temperatures(tmp_path):
    """The whole workflow on the command line: `synth fleet` (40 units, 12 chamber temperatures) → `fleet run` →
    `fleet report` (population.json) → `design --target lut --population-prior` → a new unit logged at the
    designed temperatures only → `lut --population-prior`: its θ_B(T) within 4σ of the truth on −40 … +70 °C."""
    site = ["--latitude-deg", "50.45", "--fix", "k=0.6"]
    assert main(["synth", "fleet", "--units", "40", "--out", str(tmp_path / "fleet"), "--seed", "5",
                 "--turntable-hz", "40", "--thermal-hz", "4", "--quiet"]) == 0
    assert main(["fleet", "run", str(tmp_path / "fleet" / "manifest.csv"), "--out", str(tmp_path / "cal"),
                 "--workers", "2", "--temperature-model", "poly:4", *site, "--quiet"]) == 0
    assert main(["fleet", "report", str(tmp_path / "cal"), "--quiet"]) == 0
    prior = tmp_path / "cal" / "report" / "population.json"
    assert main(["design", "--target", "lut", "--population-prior", str(prior), "--target-sigma-deg", "5e-4",
                 "--soak-s", "1800", "--out", str(tmp_path / "plan"), "--quiet"]) == 0
    temps = json.loads((tmp_path / "plan" / "design.json").read_text())["plan"]["temperatures_c"]
    assert len(temps) < 12
    assert main(["synth", "fleet", "--units", "1", "--out", str(tmp_path / "new"), "--seed", "77", "--thermal-hz", "4",
                 "--turntable-hz", "40", "--temperatures=" + ",".join(f"{t:g}" for t in temps), "--quiet"]) == 0
    assert main(["lut", str(tmp_path / "new" / "SN0001" / "thermal.csv"), "--population-prior", str(prior),
                 "--out", str(tmp_path / "lut"), "--t-min", "-40", "--t-max", "70", *site, "--quiet"]) == 0
    from data_synth.presets import load_device
    from gyroid.io import read_lut
    from dataclasses import replace

    truth = json.loads((tmp_path / "new" / "truth" / "units.json").read_text())["units"]["SN0001"]
    dev = replace(load_device("paper"), params=truth["params"], thermal=truth["thermal"])
    t = read_lut(tmp_path / "lut" / "lut.json")
    err = (t["theta_b_deg"] - _truth_theta_b(dev, t["temperature_c"]) + 45.0) % 90.0 - 45.0
    assert np.all(np.abs(err) <= 4.0 * t["theta_b_sigma_deg"]), np.max(np.abs(err) / t["theta_b_sigma_deg"])


def test_a_damaged_population_model_is_refused_naming_the_key(population, tmp_path, capsys):
    """Bad input: a population.json that is not one, lacks a quantity, or has a covariance that does not match its
    degree is refused before any work (exit 2, the file and key named, nothing written)."""
    d, pop, rng, _ = population
    from data_synth.fleet import draw_unit

    _write_unit(tmp_path / "short.csv", draw_unit(pop, rng, "X"), (-40, 0, 30, 70), seed=9)
    good = json.loads((d / "population.json").read_text())
    cases = {"schema": {**good, "schema": "other"},
             "missing": {**good, "models": {k: v for k, v in good["models"].items() if k != "theta_mk_deg"}},
             "shape": {**good, "models": {**good["models"], "theta_b_deg": {**good["models"]["theta_b_deg"],
                                                                            "covariance": [[1.0]]}}}}
    m_b = good["models"]["theta_b_deg"]
    cases.update({"list": {**good, "models": []},
                  "range": {**good, "models": {**good["models"], "theta_b_deg": {**m_b, "tested_range_c": [1.0]}}},
                  "scale": {**good, "models": {**good["models"], "theta_b_deg": {**m_b, "t_scale_c": 0}}},
                  "quantity": {**good, "models": {**good["models"], "theta_b_deg": {**m_b, "quantity": "theta_mk_deg"}}}})
    expect = {"schema": "gyroid.population/1", "missing": "theta_mk_deg", "shape": "models.theta_b_deg",
              "list": "models", "range": "models.theta_b_deg.tested_range_c", "scale": "models.theta_b_deg.t_scale_c",
              "quantity": "models.theta_b_deg.quantity"}
    for name, doc in cases.items():
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(doc))
        out = tmp_path / f"out_{name}"
        assert main(["lut", str(tmp_path / "short.csv"), "--population-prior", str(p), "--latitude-deg", "50.45",
                     "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert str(p) in err and expect[name] in err, err
        assert not out.exists()


def test_a_short_unit_is_left_out_named_and_a_failed_temperature_is_dropped(population, tmp_path):
    """A fleet unit with 3 of its 12 temperatures is left out (named), so it neither caps the degree nor widens
    the nugget; a new unit's temperature whose fit failed (NaN) is left out of its table, which stays finite; a
    table grid outside the population's range is refused (exit 2)."""
    from data_synth.fleet import draw_unit
    from gyroid.io import read_population
    from gyroid.lut import build_with_population, temperature_estimates
    from gyroid.population import fit_population

    d, pop, rng, est = population
    others = fit_population({k: v for k, v in est.items() if k != "P00"})
    cut = dict(est)
    cut["P00"] = {k: v[:3] for k, v in est["P00"].items()}
    short = fit_population(cut)
    assert "P00" in short["excluded"] and "P00" not in short["units"]
    for q, m in others["models"].items():             # the same model as the fleet without that unit
        assert short["models"][q].degree == m.degree
        np.testing.assert_allclose(short["models"][q].mean, m.mean, rtol=1e-12)
        assert short["models"][q].nugget == pytest.approx(m.nugget, rel=1e-9)
    _write_unit(tmp_path / "new.csv", draw_unit(pop, rng, "N"), (-40, 0, 30, 70), seed=12)
    from gyroid.io import read_log
    from gyroid.reduction import plateaus

    e = temperature_estimates(plateaus(read_log(tmp_path / "new.csv"), settle_s=2.0), {}, 50.45)
    e["theta_b_deg"][1] = np.nan
    tab, checks = build_with_population(e, read_population(d), -40.0, 70.0, 1.0)
    assert all(np.all(np.isfinite(v)) for v in tab.columns.values())
    assert tab.extra_metadata["population_prior"]["temperatures_used_c"]["theta_b_deg"] == \
        pytest.approx([-40, 30, 70], abs=0.1)
    assert main(["lut", str(tmp_path / "new.csv"), "--population-prior", str(d), "--latitude-deg", "50.45",
                 "--t-min", "100", "--t-max", "150", "--out", str(tmp_path / "hot"), "--quiet"]) == 2
    assert not (tmp_path / "hot").exists()

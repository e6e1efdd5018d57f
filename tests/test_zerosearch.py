"""Zero-bias angle search: the virtual gyro against the independent generator, the procedures on the paper preset."""

import json
import math

import numpy as np
import pytest

from data_synth.thermal import params_at
from data_synth.turntable import EARTH_RATE_DPS, noise_output_units, steady_outputs
from gyroid import zerosearch as Z
from gyroid.cli import main
from gyroid.fitted import constant_device

WE = EARTH_RATE_DPS * math.sin(math.radians(50.45))


def _products(params):
    return constant_device(params).products(25.0)


def _cov(dev):
    sx, sy = noise_output_units(dev)
    r = dev.noise["rho"]
    return np.array([[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]])


def test_model_zero_is_the_papers_theta0(paper_device):
    assert Z.model_zero_deg(_products(paper_device.params)) == pytest.approx(-4.182, abs=1e-9)


def test_virtual_gyro_matches_generator_and_settling_closed_form(paper_device):
    q = _products(paper_device.params)
    g = Z.VirtualGyro(q, 500.0, np.zeros((2, 2)) + 1e-300 * np.eye(2), WE, settle_tau_s=0.0)
    for th in (-4.0, 0.0, 17.0, 33.0):
        zx, zy = steady_outputs(paper_device.params, th, WE)
        np.testing.assert_allclose(g.measure(th, 0.0, 1.0), [zx, zy], rtol=1e-12)
    # settling: the mean of (old − new) e^{−t/τ} over samples t = settle + k/fs
    tau, fs, settle, avg = 0.3, 100.0, 0.2, 0.5
    g = Z.VirtualGyro(q, fs, np.zeros((2, 2)) + 1e-300 * np.eye(2), WE, settle_tau_s=tau)
    g.measure(0.0, 5.0, 1.0)
    got = g.measure(20.0, settle, avg)
    old, new = np.array(steady_outputs(paper_device.params, 0.0, WE)), np.array(steady_outputs(paper_device.params, 20.0, WE))
    t = settle + np.arange(50) / fs
    want = new + np.outer(np.exp(-t / tau), old - new).mean(axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert g.clock_s == pytest.approx(6.0 + settle + avg)


def test_virtual_gyro_averages_have_covariance_over_n(paper_device):
    q = _products(paper_device.params)
    cov = _cov(paper_device)
    g = Z.VirtualGyro(q, 500.0, cov, WE, settle_tau_s=0.0, seed=3)
    z = np.array([g.measure(10.0, 0.0, 0.1) for _ in range(4000)])      # 50 samples each
    emp = np.cov(z.T)
    # sample covariance of 4000 draws: relative s.e. of a variance ≈ √(2/4000) = 2.2 %
    np.testing.assert_allclose(np.diag(emp), np.diag(cov) / 50, rtol=0.08)
    assert emp[0, 1] / math.sqrt(emp[0, 0] * emp[1, 1]) == pytest.approx(paper_device.noise["rho"], abs=0.04)


def test_virtual_gyro_flicker_has_its_allan_floor(paper_device):
    """Flicker with Allan floor F: adjacent 1 s window means differ by σ_A²(1 s) ≈ F² (the definition of the
    floor), here with white noise negligible. The closed form of the fit's own mixture (interval-mean
    covariances, `gyroid.drift.drift_covariance`) gives 0.926 F² at 1 s, a decade above its shortest term;
    3 × 600 pairs give a relative s.e. of ≈ 3.3 % on that."""
    from gyroid.drift import drift_covariance, flicker_taus, flicker_weight

    q = _products(paper_device.params)
    F = 1e-3
    C = sum(drift_covariance(np.array([0.0, 1.0]), np.ones(2), np.zeros(2), math.sqrt(flicker_weight(F)), t)
            for t in flicker_taus(1.0, 1e4))
    expected = C[0, 0] - C[0, 1]
    assert expected == pytest.approx(F**2, rel=0.1)
    avar = []
    for seed in (4, 5, 6):
        g = Z.VirtualGyro(q, 100.0, np.eye(2) * 1e-16, WE, settle_tau_s=0.0, flicker=(F, F), flicker_span_s=1e4,
                          seed=seed)
        z = np.array([g.measure(10.0, 0.0, 1.0) for _ in range(1201)])
        avar.append(0.5 * np.mean(np.diff(z, axis=0)[::2] ** 2, axis=0))
    np.testing.assert_allclose(np.mean(avar, axis=0), expected, rtol=0.12)


@pytest.mark.parametrize("procedure", Z.PROCEDURES)
def test_procedures_reach_the_papers_bias_level(paper_device, procedure):
    q = _products(paper_device.params)
    cov = _cov(paper_device)
    for seed in range(10):
        g = Z.VirtualGyro(q, 500.0, cov, WE, 0.08, seed=seed)
        r = Z.search(procedure, g, q, WE)
        assert r.converged, r.message
        assert abs(r.final_v_true_dps) < 0.005                   # the paper: 0.0033 °/s
        assert abs(r.final_theta_deg - (-4.182)) < 0.005 / Z.antinode_slope(q) / Z.DEG * 2
        assert r.test_time_s == pytest.approx(11.0 * r.n_measurements)


def test_faster_root_finders_need_fewer_measurements_away_from_calibration(paper_device):
    """At 70 °C with a 25 °C model: secant and a thermal-model Newton beat the paper's step bisection."""
    q_room = _products(paper_device.params)
    q_hot = _products({k: float(v) for k, v in params_at(paper_device, 70.0).items()})
    cov = _cov(paper_device)
    counts = {}
    for name, proc, model in (("paper", "paper", q_room), ("secant", "secant", q_room), ("newton", "newton", q_hot)):
        n = []
        for seed in range(10):
            r = Z.search(proc, Z.VirtualGyro(q_hot, 500.0, cov, WE, 0.08, seed=seed), model, WE)
            assert r.converged and abs(r.final_v_true_dps) < 0.005
            n.append(r.n_measurements)
        counts[name] = np.median(n)
    assert counts["secant"] < counts["paper"] and counts["newton"] < counts["secant"]


def test_noise_free_newton_with_exact_model_stops_at_once(paper_device):
    q = _products(paper_device.params)
    g = Z.VirtualGyro(q, 500.0, np.eye(2) * 1e-30, WE, 0.0)
    r = Z.search("newton", g, q, WE, tol_dps=1e-9)
    assert r.n_measurements == 1 and abs(r.final_v_true_dps) < 1e-9


def test_unknown_procedure_is_an_error(paper_device):
    with pytest.raises(ValueError, match="unknown procedure"):
        Z.search("golden", None, None, 0.0)


def test_zero_search_cli(tmp_path, paper_fit_dir, capsys):
    out = tmp_path / "zs"
    assert main(["zero-search", "--model", str(paper_fit_dir), "--out", str(out), "--replicates", "3", "--quiet"]) == 0
    doc = json.loads((out / "zero_search.json").read_text())
    assert doc["theta0_model_deg"] == pytest.approx(-4.182, abs=0.01)
    assert set(doc["summary"]) == set(Z.PROCEDURES)
    assert all(s["abs_v_true_max_dps"] < 0.005 for s in doc["summary"].values())
    assert (out / "zero_search.png").exists() and "procedure" in capsys.readouterr().out
    again = tmp_path / "zs2"
    assert main(["zero-search", "--model", str(paper_fit_dir), "--out", str(again), "--replicates", "3", "--quiet",
                 "--no-plots"]) == 0
    assert (again / "zero_search.csv").read_bytes() == (out / "zero_search.csv").read_bytes()   # same seed, same result
    code = main(["zero-search", "--model", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "missing.json" in err and "Traceback" not in err

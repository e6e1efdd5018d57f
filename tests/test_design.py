"""Experiment design: Fisher information against the fitter's covariance, optimality, simulation, CLI."""

import json
import math

import numpy as np
import pytest

from data_synth import turntable_log
from data_synth.turntable import EARTH_RATE_DPS, noise_output_units
from gyroid import design as D
from gyroid.noisemodel import ChannelNoise
from gyroid.cli import main
from gyroid.fitting import fit_turntable
from gyroid.fitted import constant_device
from gyroid.io import Log
from gyroid.reduction import plateaus

WE = EARTH_RATE_DPS * math.sin(math.radians(50.45))
FS = 25.0


@pytest.fixture(scope="module")
def setup(paper_device):
    sx, sy = noise_output_units(paper_device)
    noise = ChannelNoise(sx, sy, paper_device.noise["rho"], FS)
    p = D.independent_products(constant_device(paper_device.params).products(25.0))
    TH, W = (v.ravel() for v in np.meshgrid(np.arange(0, 90.01, 9.0), [60.0, -60.0, 0.0], indexing="ij"))
    M = D.plateau_information(p, TH, W, noise, WE)
    c = D.angle_gradients(p)[1][:1]
    Mof = lambda t, w: D.plateau_information(p, t, w, noise, WE)  # noqa: E731
    return dict(noise=noise, p=p, TH=TH, W=W, M=M, c=c, Mof=Mof)


def test_angle_gradients_are_the_papers_angles(setup):
    ang, _ = D.angle_gradients(setup["p"])
    np.testing.assert_allclose(ang, [28.075, 24.078], atol=1e-9)


def test_fisher_variance_equals_the_fitters_covariance(paper_device, setup):
    """The white-noise stderr of θ_B from `gyroid fit` (JAX Jacobian, estimated S) matches cᵀI⁻¹c."""
    plan = D.uniform_plan(1200.0, step_deg=9.0)
    pred = D.criterion(D.plan_information(setup["Mof"], plan, 1.0), "theta_b", setup["c"], setup["p"])
    cols = turntable_log(paper_device, seed=3, plan=plan, sample_rate_hz=FS)
    res = fit_turntable(plateaus(Log.from_columns(cols), settle_s=1.0), latitude_deg=50.45, excess_noise=False)
    # S is estimated from ~29 000 samples: its scale is good to ~1 %
    assert res.derived_stderr["theta_b_deg"] ** 2 == pytest.approx(pred, rel=0.04)


def test_design_beats_every_random_plan_and_keeps_the_budget(setup):
    M, c, p = setup["M"], setup["c"], setup["p"]
    budget, settle = 900.0, 1.0
    rng = np.random.default_rng(0)
    for target, cc in (("theta_b", c), ("A", None), ("D", None)):
        r = D.optimise(M, target, budget, settle, c=cc, p=p)
        assert r["success"] and r["total_s"] <= budget + 1e-6
        for _ in range(200):
            k = rng.choice(len(M), size=rng.integers(6, len(M)), replace=False)
            tau = np.zeros(len(M))
            tau[k] = rng.dirichlet(np.ones(len(k))) * (budget - settle * len(k))
            other = D.criterion(np.einsum("i,ijk->jk", tau, M), target, cc, p)
            assert r["criterion"] <= other + 1e-9 * abs(other)


def test_designed_plan_variance_by_simulation(paper_device, setup):
    """Empirical var(θ_B) over 40 simulated replicates of the designed plan against the prediction
    (χ² with 39 dof: the ratio lies in [0.49, 1.76] with 99.9 % probability)."""
    r = D.optimise(setup["M"], "theta_b", 600.0, 1.0, c=setup["c"], p=setup["p"])
    used = np.flatnonzero(r["tau_s"] > 0)
    plan = [(float(setup["TH"][i]), float(setup["W"][i]), float(r["tau_s"][i] + 1.0)) for i in used]
    est = []
    for seed in range(40):
        cols = turntable_log(paper_device, seed=1000 + seed, plan=plan, sample_rate_hz=FS)
        res = fit_turntable(plateaus(Log.from_columns(cols), settle_s=1.0), latitude_deg=50.45, excess_noise=False)
        est.append(res.derived["theta_b_deg"])
    ratio = np.var(est, ddof=1) / r["criterion"]
    assert 0.49 < ratio < 1.76
    assert abs(np.mean(est) - 28.075) < 4 * math.sqrt(r["criterion"] / 40)


def test_design_cli_and_synth_plan(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["design", "--budget-s", "600", "--out", str(out), "--sample-rate-hz", "25", "--quiet"]) == 0
    doc = json.loads((out / "design.json").read_text())
    assert doc["solver"]["success"] and doc["total_s"] <= 600 + 1e-6
    assert doc["improvement"]["uniform_4.5deg"] > 1.0 and doc["improvement"]["two_angle_0_45"] > 1.0
    assert "predicted sd(theta_B)" in capsys.readouterr().out
    log = tmp_path / "plan.csv"
    assert main(["synth", "turntable", "--plan", str(out / "plan.csv"), "--out", str(log), "--sample-rate-hz", "25",
                 "--quiet"]) == 0
    fit = tmp_path / "fit"
    assert main(["fit", str(log), "--out", str(fit), "--latitude-deg", "50.45", "--no-plots", "--quiet",
                 "--white-noise-errors"]) == 0
    se = json.loads((fit / "fit.json").read_text())["derived"]["theta_b_deg"]["stderr"]
    assert se == pytest.approx(doc["predicted_sd_theta_b_deg"]["designed"], rel=0.05)
    code = main(["design", "--budget-s", "0.5", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "shorter than one plateau" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow      # a 30-replicate loop (about 9 s): outside CI, with the other replicate studies
def test_design_predicts_the_error_the_fit_reports_under_drift(paper_device):
    """One noise model: a nominal with a random walk (the simulator's drift, q per √s in output units). The
    designed plan's θ_B error under that model (`predicted_with_fitted_noise`) is what the default fit
    reports on replicates of the plan, and what their scatter shows (30 replicates: the variance ratio
    lies in [0.42, 1.9] with 99.9 % probability); the white-noise criterion is well below it."""
    import dataclasses

    sx, _ = noise_output_units(paper_device)
    dev = dataclasses.replace(paper_device, noise={**paper_device.noise, "drift_x_per_sqrt_s": sx / 60,
                                                   "drift_y_per_sqrt_s": sx / 60})
    nominal = D.nominal_from_device(dev, sample_rate_hz=FS, latitude_deg=50.45)
    r = D.design(nominal, "theta_b", 600.0, settle_s=1.0, angles=tuple(np.arange(0.0, 90.01, 9.0)))
    pred = r["predicted_with_fitted_noise"]
    assert pred["theta_b_sd_deg"] > 1.5 * pred["theta_b_sd_white_only_deg"]
    plan = list(zip(r["plan"]["theta_deg"], r["plan"]["table_rate_dps"], r["plan"]["dwell_s"]))
    est, se = [], []
    for seed in range(30):
        cols = turntable_log(dev, seed=2000 + seed, plan=plan, sample_rate_hz=FS, latitude_deg=50.45)
        res = fit_turntable(plateaus(Log.from_columns(cols), settle_s=1.0), latitude_deg=50.45)
        est.append(res.derived["theta_b_deg"])
        se.append(res.derived_stderr["theta_b_deg"])
    assert 0.42 < np.var(est, ddof=1) / pred["theta_b_sd_deg"] ** 2 < 1.9
    assert np.median(se) == pytest.approx(pred["theta_b_sd_deg"], rel=0.35)


def test_design_under_drift_beats_the_white_noise_design_under_drift(paper_device):
    """A nominal with flicker (Allan floor 5 % of the per-sample σ): the white-noise criterion puts the budget
    on six long plateaus, where averaging stops paying at the floor. The drift-aware criterion spreads it
    over many; judged by the full noise model of the plan in its order (`plan_covariance`, correlations
    included, an independent computation), its θ_B error is lower (measured: 24 % lower on this 15° grid)."""
    sx, sy = noise_output_units(paper_device)
    p = D.independent_products(constant_device(paper_device.params).products(25.0))
    white = ChannelNoise(sx, sy, paper_device.noise["rho"], FS)
    drift = white._replace(flicker_x=0.05 * sx, flicker_y=0.05 * sy)
    sd = {}
    for name, nz in (("white", white), ("drift", drift)):
        r = D.design(D.Nominal(lambda T: p, nz, WE, name), "theta_b", 1200.0, settle_s=1.0,
                     angles=tuple(np.arange(0.0, 90.01, 15.0)))
        sd[name] = D.fitted_noise_prediction(p, r["plan"], drift, WE, 1.0)["theta_b_sd_deg"]
        if name == "drift":
            assert r["predicted_with_fitted_noise"]["theta_b_sd_deg"] == pytest.approx(sd["drift"])
    assert sd["drift"] < 0.9 * sd["white"], sd


def test_the_plan_covariance_of_a_long_plan_is_dense_with_the_drift_of_each_plateau():
    """`plan_covariance` of a plan longer than `DENSE_WHITENING_MAX` plateaus with flicker (it raised on such plans,
    which the fit holds in other forms): the dense (2N, 2N) matrix, each plateau's 2 × 2 block Σ/n plus its own
    flicker variance (`plateau_drift_variance`, the closed form a design trades against averaging time), no
    correlation between channels of different plateaus, neighbours of one channel positively correlated."""
    from gyroid.drift import DENSE_WHITENING_MAX, flicker_taus, plan_covariance, plateau_drift_variance

    N = DENSE_WHITENING_MAX + 50
    dwell = np.where(np.arange(N) % 2 == 0, 6.0, 10.0)
    nz = ChannelNoise(2e-4, 3e-4, 0.3, FS, flicker_x=2e-5, flicker_y=1e-5)
    C = plan_covariance(nz, dwell, settle_s=1.0)
    assert C.shape == (2 * N, 2 * N)
    np.testing.assert_allclose(C, C.T, rtol=0, atol=0)
    kept = dwell - 1.0
    n = np.round(kept * FS)
    taus = flicker_taus(float(kept.min()), float(dwell.sum()))
    i = np.arange(N)
    for c, F in ((0, 2e-5), (1, 1e-5)):
        own = nz.covariance()[c, c] / n + plateau_drift_variance(F, 0.0, kept, taus)
        np.testing.assert_allclose(C[2 * i + c, 2 * i + c], own, rtol=1e-9)    # x − 1 + e^{−x} by two routes
        assert np.all(C[2 * i[:-1] + c, 2 * i[1:] + c] > 0)
    np.testing.assert_allclose(C[2 * i, 2 * i + 1], nz.covariance()[0, 1] / n, rtol=1e-12)
    assert np.all(C[2 * i[:-1], 2 * i[1:] + 1] == 0)


def test_lag_soak_is_the_first_order_settling_time():
    """soak = τ ln(ΔT/ε) with ε = 0.1 σ / max|dθ/dT| (closed form of the first-order approach ΔT e^{−t/τ} = ε)."""
    import math

    import numpy as np

    from data_synth import load_device
    from gyroid.design import angle_gradients, lag_soak, nominal_from_device

    nom = nominal_from_device(load_device("paper"), 10.0, 50.45)
    temps, table = np.arange(-40.0, 71.0, 10.0), np.arange(-40.0, 71.0, 5.0)
    plan = {"temperature_c": [0.0, 0.0, 10.0], "dwell_s": [100.0, 200.0, 300.0]}
    r = lag_soak(nom.p_of_T, temps, table, 600.0, 1e-3, plan, 1.0)
    slope = max(np.max(np.abs(angle_gradients(nom.p_of_T(t + 0.5))[0][:2] - angle_gradients(nom.p_of_T(t - 0.5))[0][:2]))
                for t in table)
    eps = 0.1 * 1e-3 / slope
    assert r["epsilon_c"] == pytest.approx(eps, rel=1e-9)
    assert r["soak_needed_s"] == pytest.approx(600.0 * math.log(10.0 / eps), rel=1e-9)
    assert 10.0 * math.exp(-r["soak_needed_s"] / 600.0) == pytest.approx(eps, rel=1e-9)
    assert "ramp_alternative" not in r                  # `design` adds it (`ramp_plans`)


def test_a_ramp_plan_needs_both_legs_to_tell_the_lag_from_the_laws():
    """`ramp_information`: on one leg the lag's column −(R/60) J_p p'(T) lies in the span of the polynomial
    laws' columns (p' of a degree-d polynomial is one of degree d − 1), so τ_th is not identified; heating and
    cooling give it opposite signs and identify it. The laws' information is time per degree, ∝ 1/R; the
    lag's is (R/60)² of that, ∝ R."""
    import numpy as np

    from data_synth import load_device
    from gyroid.design import nominal_from_device, ramp_information

    nom = nominal_from_device(load_device("paper"), 10.0, 50.45)
    plan = {"theta_deg": [0.0, 22.5, 45.0, 0.0, 22.5, 45.0], "table_rate_dps": [60.0, 60.0, 60.0, -60.0, -60.0, -60.0],
            "dwell_s": [10.0] * 6}
    kw = dict(noise=nom.noise, earth_rate_dps=nom.earth_rate_dps, degree=2, t_ref=15.0, t_scale=55.0, settle_s=1.0)
    one = ramp_information(nom.p_of_T, plan, -40.0, 70.0, 1.0, legs=1, **kw)
    two = ramp_information(nom.p_of_T, plan, -40.0, 70.0, 1.0, legs=2, **kw)
    fast = ramp_information(nom.p_of_T, plan, -40.0, 70.0, 2.0, legs=2, **kw)
    P = one.shape[0] - 1

    def lag_given_laws(I):          # the lag's information once the laws are fitted (Schur complement)
        return I[P, P] - I[P, :P] @ np.linalg.solve(I[:P, :P], I[:P, P])

    assert lag_given_laws(one) < 1e-6 * one[P, P]
    assert lag_given_laws(two) > 0.5 * two[P, P]
    assert np.allclose(fast[:P, :P], 0.5 * two[:P, :P], rtol=1e-12, atol=0)
    assert fast[P, P] == pytest.approx(2.0 * two[P, P], rel=1e-12)

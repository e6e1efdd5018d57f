"""Wave-angle schedules: IPOPT against a dynamic programme + local refinement, θ_B tracking, infeasibility."""

import math

import numpy as np
import pytest

from gyroid import schedule as S
from gyroid.noisemodel import ChannelNoise

DEG = math.pi / 180


def _products(device, T):
    from data_synth.thermal import params_at

    p = params_at(device, np.asarray(T, float))
    k, dx, dy, dxx, dyy, dxy = (p[n] for n in ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy"))
    return np.array([k * dx * DEG, k * dy * DEG, dx * dxx, dy * dyy, dx * dxy, dy * dxy])


NOISE = ChannelNoise(3e-4, 3.2e-4, 0.64, 500.0)


def _global_optimum(t, qs, w, dist, slew, bounds, step=0.02):
    """Dynamic programme on a θ grid (exact slew feasibility), then SLSQP from its path."""
    from scipy.optimize import minimize

    g = np.arange(bounds[0], bounds[1] + 1e-12, step)
    span = t[-1] - t[0]
    tw = S.trapezoid(t) / span
    stage = [tw[k] * S.pointwise(qs[:, k:k + 1], g, w, NOISE, dist) for k in range(len(t))]
    cost, back = stage[0], []
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        trans = w.slew / span * (g[None, :] - g[:, None]) ** 2 / dt
        trans[np.abs(g[None, :] - g[:, None]) > slew * dt + 1e-12] = np.inf
        tot = cost[:, None] + trans
        back.append(np.argmin(tot, axis=0))
        cost = tot[back[-1], np.arange(len(g))] + stage[k]
    idx = [int(np.argmin(cost))]
    for b in reversed(back):
        idx.append(int(b[idx[-1]]))
    path = g[idx[::-1]]
    dt = np.diff(t)
    cons = [{"type": "ineq", "fun": lambda x: slew * dt - np.diff(x)},
            {"type": "ineq", "fun": lambda x: slew * dt + np.diff(x)}] if math.isfinite(slew) else []
    res = minimize(lambda x: S.objective_value(x, t, qs[None], w, NOISE, dist), path, method="SLSQP",
                   bounds=[bounds] * len(t), constraints=cons, options={"ftol": 1e-15, "maxiter": 500})
    return res.x, S.objective_value(res.x, t, qs[None], w, NOISE, dist)


@pytest.mark.parametrize("slew,weights,dist", [
    (0.0005, S.Weights(1.0, 1.0, 1.0, 1e-3), 2.0),       # slew limit active, all terms
    (math.inf, S.Weights(1.0, 3.0, 1.0, 1e-2), 5.0),     # no limit, slew penalty and leakage pull off θ_B
    (0.0003, S.Weights(1.0, 0.0, 0.0, 0.0), 0.0),        # pure bias, slew-limited
])
def test_schedule_matches_a_dynamic_programme(paper_device, slew, weights, dist):
    t = np.array([0.0, 300.0, 600.0, 900.0, 1200.0, 1500.0])
    T = np.array([-30.0, 0.0, 40.0, 70.0, 20.0, -10.0])     # fast swings: θ_B moves faster than the limit
    qs = _products(paper_device, T)
    bounds = (10.0, 40.0)
    r = S.solve(t, qs, weights, NOISE, dist, slew, bounds)
    assert r["success"], r["status"]
    x, best = _global_optimum(t, qs, weights, dist, slew, bounds)
    assert r["objective"] == pytest.approx(best, rel=1e-6)
    th = r["theta_deg"]
    assert np.all(th >= bounds[0] - 1e-9) and np.all(th <= bounds[1] + 1e-9)
    if math.isfinite(slew):
        assert np.all(np.abs(np.diff(th)) <= slew * np.diff(t) + 1e-9)
        assert np.max(np.abs(np.diff(th)) / np.diff(t)) == pytest.approx(slew, rel=1e-6)   # the limit binds


@pytest.mark.parametrize("weights", [S.Weights(1.0, 0.0, 0.0, 0.0), S.Weights(disturbance=0.0)])
def test_no_slew_limit_no_disturbance_schedule_is_the_pointwise_theta_b(paper_device, weights):
    """Bias only, and the default weights with the disturbance off (the noise term's pull is ~1e-10°)."""
    from data_synth.turntable import noise_output_units

    t = np.linspace(0.0, 7200.0, 2000)
    T = 25 + 45 * np.sin(2 * np.pi * t / 7200)
    qs = _products(paper_device, T)
    sx, sy = noise_output_units(paper_device)
    r = S.solve(t, qs, weights, ChannelNoise(sx, sy, paper_device.noise["rho"], 500.0))
    assert r["success"]
    theta_b = 0.5 * np.arctan((qs[2] - qs[4]) / (qs[3] - qs[5])) / DEG      # eq. 14, from the products
    np.testing.assert_allclose(r["theta_deg"], theta_b, atol=1e-6)


def test_static_angle_matches_a_grid_search(paper_device):
    T = np.array([-20.0, 10.0, 45.0])
    qs = _products(paper_device, T)
    w = S.Weights(1.0, 2.0, 1.0, 0.0)
    r = S.static_angle(qs, w, NOISE, 3.0, (5.0, 40.0))
    g = np.linspace(5.0, 40.0, 350001)
    f = np.mean([S.pointwise(qs[:, k:k + 1], g, w, NOISE, 3.0) for k in range(3)], axis=0)
    assert r["success"] and r["theta_deg"] == pytest.approx(g[np.argmin(f)], abs=2e-4)
    assert np.mean([S.pointwise(qs[:, k], r["theta_deg"], w, NOISE, 3.0) for k in range(3)]) <= f.min() * (1 + 1e-9)


@pytest.mark.parametrize("kw,needle", [
    (dict(theta_start=12.0, theta_end=38.0, slew_dps=0.001), "needs"),
    (dict(theta_start=44.0), "outside the bounds"),
    (dict(bounds=(30.0, 50.0)), "electrode"),
    (dict(bounds=(20.0, 20.0)), "empty"),
])
def test_infeasible_requests_are_refused(kw, needle):
    t = np.array([0.0, 100.0, 200.0])
    args = dict(bounds=(5.0, 40.0), slew_dps=math.inf, theta_start=None, theta_end=None) | kw
    with pytest.raises(S.Infeasible, match=needle):
        S.check_feasible(t, args["bounds"], args["slew_dps"], args["theta_start"], args["theta_end"])
    with pytest.raises(S.Infeasible, match="two time points"):
        S.check_feasible(np.array([0.0]), (5.0, 40.0), 1.0)


def test_robust_scenarios_average_the_budget(paper_device):
    """With scenarios, the static optimum minimises the scenario mean, not the mean scenario's budget."""
    rng = np.random.default_rng(0)
    T = np.array([25.0])
    q0 = _products(paper_device, T)
    qs = q0[None] * (1 + 0.02 * rng.standard_normal((40, 6, 1)))
    w = S.Weights(1.0, 0.0, 0.0, 0.0)
    r = S.static_angle(qs, w, NOISE, 0.0, (5.0, 40.0))
    g = np.linspace(20.0, 35.0, 150001)
    f = np.mean([S.pointwise(q, g, w, NOISE, 0.0) for q in qs], axis=0)
    assert r["theta_deg"] == pytest.approx(g[np.argmin(f)], abs=2e-4)


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    from gyroid.io import csv_text

    d = tmp_path_factory.mktemp("profile")
    t = np.linspace(0.0, 3600.0, 600)
    (d / "T.csv").write_text(csv_text({"time_s": t, "temperature_c": 25.0 + 0.5 * np.sin(t / 600.0)}))
    (d / "empty.csv").write_text("time_s,temperature_c\n")
    return d


def test_schedule_cli(tmp_path, paper_fit_dir, profile, capsys):
    import json

    from gyroid.cli import main

    out = tmp_path / "s"
    assert main(["schedule", "--model", str(paper_fit_dir), "--temperature-profile", str(profile / "T.csv"),
                 "--out", str(out), "--max-slew-dps", "0.01", "--disturbance-dps", "2", "--quiet"]) == 0
    doc = json.loads((out / "schedule.json").read_text())
    assert doc["solver"]["success"] and doc["solver"]["status"] == "Solve_Succeeded"
    assert {f.name for f in out.iterdir()} == {"schedule.csv", "schedule.json", "schedule.png"}
    head = (out / "schedule.csv").read_text().splitlines()[0]
    assert head.startswith("time_s,temperature_c,theta_deg,theta_b_deg,theta_mk_deg")
    assert "Solve_Succeeded" in capsys.readouterr().out
    # --static: between θ_MK and θ_B, with each term's cost
    st = tmp_path / "st"
    assert main(["schedule", "--model", str(paper_fit_dir), "--temperature-profile", str(profile / "T.csv"),
                 "--out", str(st), "--static", "--disturbance-dps", "200", "--quiet"]) == 0
    sdoc = json.loads((st / "static.json").read_text())
    row = sdoc["per_temperature"]
    assert all(mk < th < b for mk, th, b in zip(row["theta_mk_deg"], row["theta_deg"], row["theta_b_deg"]))
    assert all(c <= min(cb, cm) for c, cb, cm in zip(row["cost_dps2"], row["cost_at_theta_b_dps2"], row["cost_at_theta_mk_dps2"]))


def test_schedule_cli_refuses_and_reports(tmp_path, paper_fit_dir, profile, capsys):
    from gyroid.cli import main

    base = ["schedule", "--model", str(paper_fit_dir), "--out", str(tmp_path / "o"), "--quiet"]
    for extra, needle in (([ "--temperature-profile", str(profile / "empty.csv")], "no data rows"),
                          (["--temperature-profile", str(profile / "T.csv"), "--theta-start", "10", "--theta-end", "40",
                            "--max-slew-dps", "1e-4"], "infeasible"),
                          (["--temperature-profile", str(profile / "T.csv"), "--theta-bounds", "40,50"], "electrode")):
        code = main(base + extra)
        err = capsys.readouterr().err
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "o").exists()
    # a solver stopped early is reported, and no schedule is written
    code = main(base + ["--temperature-profile", str(profile / "T.csv"), "--max-iter", "1", "--max-slew-dps", "1e-4"])
    assert code == 1 and "no schedule written" in capsys.readouterr().err
    assert not (tmp_path / "o" / "schedule.csv").exists() and (tmp_path / "o" / "schedule.json").exists()

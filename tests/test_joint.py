"""Absolute parameters: turntable + ring-down (+ whole-angle) logs from the closed-loop simulator, jointly fitted."""

import json
import math

import numpy as np
import pytest

from data_synth.dynamic import resonator_of, ringdown_log, whole_angle_log
from data_synth.turntable import EARTH_RATE_DPS
from gyroid import joint as J
from gyroid.cli import main

from .conftest import write_log


@pytest.fixture(scope="module")
def logs(tmp_path_factory, paper_device):
    d = tmp_path_factory.mktemp("joint")
    tt = d / "tt.csv"
    assert main(["synth", "turntable", "--engine", "dynamic", "--sample-rate-hz", "50", "--theta-step-deg", "9",
                 "--seed", "4", "--out", str(tt), "--quiet"]) == 0
    rd = write_log(d / "rd.csv", ringdown_log(paper_device, seed=5))
    wa = write_log(d / "wa.csv", whole_angle_log(paper_device, (200.0, -200.0), 10.0, seed=6, isotropic=True))
    return d, tt, rd, wa


def test_turntable_plus_ringdown_gives_all_six_parameters(logs, paper_device, capsys):
    d, tt, rd, _ = logs
    out = d / "fit"
    assert main(["fit", str(tt), "--ringdown", str(rd), "--resonant-frequency-hz", "4000", "--out", str(out),
                 "--latitude-deg", "50.45", "--no-plots", "--quiet"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    truth = paper_device.params
    for name, v in doc["parameters"].items():
        assert v["value"] == pytest.approx(truth[name], rel=0.01), name
        assert abs(v["value"] - truth[name]) < 3 * v["stderr"], (name, v, truth[name])
    r = resonator_of(paper_device)
    jd = doc["joint"]
    assert jd["converged"] and 0.8 < jd["chi2"] / jd["dof"] < 1.2
    assert jd["tau1_s"] == pytest.approx(r.tau1_s, rel=1e-3) and jd["tau2_s"] == pytest.approx(r.tau2_s, rel=1e-3)
    assert jd["theta_tau_deg"] == pytest.approx(r.theta_tau_deg, abs=0.05)
    assert jd["Q1"] == pytest.approx(math.pi * 4000 * r.tau1_s, rel=1e-3)
    rc = jd["ratio_check"]
    assert rc["P_x/P_y from ring-down alone"] == pytest.approx(rc["D_y/D_x from the turntable"], rel=2e-3)
    assert "d_xy" in capsys.readouterr().out          # the absolute parameters are printed


def test_whole_angle_gives_k(logs, paper_device):
    d, tt, rd, wa = logs
    from gyroid.io import read_log

    w = read_log(wa, required=("time_s", "table_rate_dps", "temperature_c", "x_out", "y_out"))
    r = resonator_of(paper_device)
    est = J.whole_angle_k({"t": w["time_s"], "x": w["x_out"], "y": w["y_out"], "rate": w["table_rate_dps"]},
                          r.p_x / r.p_y, EARTH_RATE_DPS * math.sin(math.radians(50.45)))
    assert est["drift_separated"] and est["k"] == pytest.approx(paper_device.params["k"], rel=1e-4)
    assert abs(est["k"] - paper_device.params["k"]) < 4 * est["stderr"]


def test_whole_angle_needs_the_ringdown(logs, capsys):
    d, tt, _, wa = logs
    code = main(["fit", str(tt), "--whole-angle", str(wa), "--out", str(d / "x"), "--quiet", "--no-plots"])
    err = capsys.readouterr().err
    assert code == 2 and "needs --ringdown" in err and not (d / "x").exists()


def test_linear_start_recovers_the_decay_matrix(paper_device):
    rd = ringdown_log(paper_device, noise_scale=0.0)
    recs = [{"t": rd["time_s"][rd["record"] == i] - rd["time_s"][rd["record"] == i][0],
             "x": rd["x_out"][rd["record"] == i], "y": rd["y_out"][rd["record"] == i]} for i in np.unique(rd["record"])]
    v = J._linear_start(recs)
    p = paper_device.params
    np.testing.assert_allclose(v[:4], [p["d_xx"], p["d_yy"], p["d_xy"], p["D_y"] / p["D_x"]], rtol=1e-6)


def test_a_ringdown_log_whose_clock_restarts_in_every_record_reads_the_same(tmp_path):
    """Ring-down loggers restart time_s at 0 in each record (issue 14): the records are the same as with one clock,
    and a record split in two blocks is refused, naming its line."""
    from gyroid.cli import main
    from gyroid.errors import InputError
    from gyroid.io import read_log
    from gyroid.joint import records_from_log
    from gyroid.log import RINGDOWN_COLUMNS

    rd = tmp_path / "rd.csv"
    assert main(["synth", "ringdown", "--out", str(rd), "--duration-s", "1", "--sample-rate-hz", "50", "--quiet"]) == 0
    lines = rd.read_text().splitlines()
    head = lines[0].split(",")
    ir, it = head.index("record"), head.index("time_s")
    rows = [ln.split(",") for ln in lines[1:]]
    first = {}
    for f in rows:
        first.setdefault(f[ir], float(f[it]))
        f[it] = repr(float(f[it]) - first[f[ir]])
    restarted = tmp_path / "restarted.csv"
    restarted.write_text("\n".join([lines[0], *(",".join(f) for f in rows)]) + "\n")
    assert len(set(first.values())) > 1            # the original log has one clock
    a = records_from_log(read_log(rd, required=RINGDOWN_COLUMNS))
    b = records_from_log(read_log(restarted, required=RINGDOWN_COLUMNS))
    assert len(a) == len(b) > 1
    for ra, rb in zip(a, b):
        for k in ("t", "x", "y"):
            np.testing.assert_allclose(ra[k], rb[k], rtol=0, atol=1e-9)
    # the first record again at the end: refused
    again = tmp_path / "again.csv"
    again.write_text("\n".join([lines[0], *(",".join(f) for f in rows), *(",".join(f) for f in rows[:6])]) + "\n")
    with pytest.raises(InputError, match="appears again"):
        records_from_log(read_log(again, required=RINGDOWN_COLUMNS))

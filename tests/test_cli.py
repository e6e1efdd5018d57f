"""The command line end to end, in-process: synth → fit, outputs, determinism, fast --help."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gyroid.cli import main


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "small.csv"
    assert main(["synth", "turntable", "--preset", "paper", "--out", str(path), "--seed", "3",
                 "--sample-rate-hz", "50", "--theta-step-deg", "9", "--quiet"]) == 0
    return path


def test_synth_is_deterministic(tmp_path, small_log):
    again = tmp_path / "again.csv"
    other = tmp_path / "other.csv"
    args = ["synth", "turntable", "--sample-rate-hz", "50", "--theta-step-deg", "9", "--quiet"]
    assert main([*args, "--out", str(again), "--seed", "3"]) == 0
    assert main([*args, "--out", str(other), "--seed", "4"]) == 0
    assert again.read_bytes() == small_log.read_bytes()
    assert other.read_bytes() != small_log.read_bytes()
    head = small_log.read_text().splitlines()[0]
    assert head == "time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y"


def test_fit_end_to_end(tmp_path, small_log, capsys):
    out = tmp_path / "fit"
    code = main(["fit", str(small_log), "--out", str(out), "--latitude-deg", "50.45", "--fix", "k=0.6"])
    assert code == 0
    stdout, stderr = capsys.readouterr()
    assert "converged" in stderr and "compile" in stderr and "theta_mk_deg" in stdout
    doc = json.loads((out / "fit.json").read_text())
    assert set(doc["products"]) == {"k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy"}
    assert set(doc["parameters"]) == {"k", "D_x", "D_y", "d_xx", "d_yy", "d_xy"}
    for key in ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "mk_d"):
        assert set(doc["derived"][key]) >= {"value", "stderr"}
    fit = doc["fit"]
    assert fit["converged"] is True and fit["solver_steps"] > 0 and fit["n_samples"] > 0
    assert fit["rms_x"] > 0 and fit["rms_y"] > 0
    assert abs(doc["derived"]["theta_mk_deg"]["value"] - 24.078) < 0.05
    assert doc["parameters"]["k"]["value"] == 0.6 and doc["parameters"]["k"]["fixed"] is True
    assert doc["products"]["k_D_x"]["value"] == pytest.approx(0.6 * doc["parameters"]["D_x"]["value"] * np.pi / 180)
    for png in ("fig3_scale_factors.png", "fig4_biases.png", "residuals.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = (out / "plateaus.csv").read_text().splitlines()
    assert len(rows) == 1 + fit["n_plateaus"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_fit_without_gauge_reports_null_parameters(tmp_path, small_log, capsys):
    out = tmp_path / "fit"
    assert main(["fit", str(small_log), "--out", str(out), "--no-plots", "--quiet", "--latitude-deg", "50.45"]) == 0
    doc = json.loads((out / "fit.json").read_text())
    assert all(v is None for v in doc["parameters"].values())
    assert "not identifiable" in doc["parameters_note"]
    assert "not identifiable" in capsys.readouterr().out


def test_help_is_fast_and_does_not_import_jax():
    code = ("import sys, contextlib, io; from gyroid import cli; p = cli.build_parser()\n"
            "for c in ('fit', 'lut', 'mcmc'):\n"
            "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
            "        p.parse_args([c, '--help'])\n"
            "print('jax' in sys.modules, 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False False"
    for args in (["--help"], ["fit", "--help"], ["mcmc", "--help"], ["lut", "--help"], ["apply-lut", "--help"],
                 ["synth", "turntable", "--help"], ["synth", "thermal", "--help"]):
        res = subprocess.run([sys.executable, "-m", "gyroid.cli", *args], capture_output=True, text=True)
        assert res.returncode == 0 and "usage" in res.stdout
    assert "°/s" in subprocess.run([sys.executable, "-m", "gyroid.cli", "fit", "--help"],
                                   capture_output=True, text=True).stdout


def test_new_commands_reject_bad_input_with_one_line(tmp_path, small_log, capsys):
    """kalman, schedule, design, fit --ringdown: bad files and requests give file:line errors, exit 2, no outputs."""
    fit = tmp_path / "fit"
    assert main(["fit", str(small_log), "--out", str(fit), "--latitude-deg", "50.45", "--no-plots", "--quiet"]) == 0
    capsys.readouterr()
    static = tmp_path / "static.csv"
    assert main(["synth", "static", "--out", str(static), "--duration-s", "20", "--sample-rate-hz", "50", "--quiet"]) == 0
    (tmp_path / "notnoise.json").write_text('{"hello": 1}')
    (tmp_path / "prof.csv").write_text("time_s,temperature_c\n0,25\n2,26\n1,27\n")
    (tmp_path / "rd.csv").write_text("record,time_s,theta_deg,temperature_c,x_out\n0,0,0,25,1\n")
    cases = [
        (["kalman", str(static), "--model", str(fit), "--noise", str(tmp_path / "notnoise.json")], "notnoise.json"),
        (["schedule", "--model", str(fit), "--temperature-profile", str(tmp_path / "prof.csv")], "prof.csv:4"),
        (["design", "--budget-s", "40000", "--target", "lut", "--temperatures", "10,20", "--degree", "2"], "--temperatures"),
        (["fit", str(small_log), "--ringdown", str(tmp_path / "rd.csv"), "--latitude-deg", "50.45"], "missing column 'y_out'"),
        (["zero-search", "--model", str(fit), "--mismatch", "D_y_d_xy=1.1"], "D_y_d_xy follows"),
    ]
    for args, needle in cases:
        out = tmp_path / "o"
        code = main(args + ["--out", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (args, err)
        assert not out.exists()

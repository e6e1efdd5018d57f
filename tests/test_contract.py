"""The output contract and the refusals: exit status 2 with one line naming the flag or file, nothing written;
whole result sets; provenance in every document; the Earth-rate rule; meaningless requests refused."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gyroid.cli import main


@pytest.fixture(scope="module")
def tt(tmp_path_factory):
    d = tmp_path_factory.mktemp("contract")
    path = d / "tt.csv"
    assert main(["synth", "turntable", "--out", str(path), "--seed", "5", "--sample-rate-hz", "40",
                 "--theta-step-deg", "9", "--quiet"]) == 0
    return path


@pytest.fixture(scope="module")
def fit_dir(tt, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit") / "fit"
    assert main(["fit", str(tt), "--out", str(out), "--latitude-deg", "50.45", "--quiet", "--no-plots"]) == 0
    return out


def refused(capsys, args, needle, out=None):
    code = main(args + ["--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2, (args, err)
    assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1, (args, err)
    if out is not None:
        assert not out.exists() or not any(out.iterdir())
    return err


def test_existing_output_is_refused_unless_overwrite(tmp_path, tt, capsys):
    out = tmp_path / "fit"
    base = ["fit", str(tt), "--out", str(out), "--latitude-deg", "50.45", "--quiet"]
    assert main(base) == 0
    pngs = {p.name for p in out.glob("*.png")}
    assert pngs == {"fig3_scale_factors.png", "fig4_biases.png", "residuals.png"}
    before = (out / "fit.json").read_bytes()
    refused(capsys, base, "--out: ")
    assert (out / "fit.json").read_bytes() == before            # untouched
    # --overwrite swaps in the whole new set: no stale figures beside a --no-plots fit
    assert main(base + ["--overwrite", "--no-plots"]) == 0
    assert {p.name for p in out.iterdir()} == {"fit.json", "plateaus.csv"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_output_that_is_a_file_or_an_input_is_refused_before_any_work(tmp_path, tt, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    refused(capsys, ["fit", str(tt), "--out", str(f), "--latitude-deg", "50.45", "--overwrite"], "is a file")
    refused(capsys, ["fit", str(tt), "--out", str(tt.parent), "--latitude-deg", "50.45", "--overwrite"],
            "would overwrite the input")
    refused(capsys, ["synth", "turntable", "--out", str(tt)], "exists")
    # a killed run's staging folder is cleaned up by the next run on the same --out
    stale = tmp_path / ".fit2.gyroid-stage-999999999.stage"
    stale.mkdir()
    assert main(["fit", str(tt), "--out", str(tmp_path / "fit2"), "--latitude-deg", "50.45", "--quiet",
                 "--no-plots"]) == 0
    assert not stale.exists()


def test_latitude_is_required_unless_no_earth_rate(tmp_path, tt, capsys):
    for cmd in (["fit", str(tt)], ["mcmc", str(tt), "--steps", "10"], ["lut", str(tt)]):
        out = tmp_path / cmd[0]
        refused(capsys, cmd + ["--out", str(out)], "--latitude-deg: required", out)
    refused(capsys, ["fit", str(tt), "--out", str(tmp_path / "x"), "--latitude-deg", "50", "--no-earth-rate"],
            "contradict")
    # the rule is real: the Earth rate shifts θ₀ by many σ on this log
    docs = {}
    for tag, extra in (("with", ["--latitude-deg", "50.45"]), ("without", ["--no-earth-rate"])):
        out = tmp_path / tag
        assert main(["fit", str(tt), "--out", str(out), "--quiet", "--no-plots", *extra]) == 0
        docs[tag] = json.loads((out / "fit.json").read_text())["derived"]["theta0_y_deg"]
    assert abs(docs["with"]["value"] - docs["without"]["value"]) > 10 * docs["with"]["stderr"]


def test_every_document_has_the_provenance_block(tmp_path, tt, fit_dir):
    doc = json.loads((fit_dir / "fit.json").read_text())
    p = doc["provenance"]
    assert set(p) == {"gyroid_version", "created_utc", "command_line", "inputs", "options"}
    assert p["command_line"].startswith("gyroid fit ") and p["options"]["latitude_deg"] == 50.45
    import hashlib

    assert p["inputs"] == [{"path": str(tt), "sha256": hashlib.sha256(tt.read_bytes()).hexdigest()}]
    for v in list(doc["products"].values()) + list(doc["derived"].values()):
        assert v["unit"]


def test_help_has_examples_and_readable_defaults():
    from gyroid.cli.parser import EXAMPLES, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    names = [n for n in sub if n != "synth"] + [f"synth {k}" for k in
                                                 next(a for a in sub["synth"]._actions if a.dest == "kind").choices]
    for name in names:
        assert EXAMPLES.get(name), f"{name} has no example"
        res = subprocess.run([sys.executable, "-m", "gyroid.cli", *name.split(), "--help"], capture_output=True,
                             text=True)
        assert res.returncode == 0 and "examples:" in res.stdout, name
        assert "('" not in res.stdout and "[0." not in res.stdout, f"{name}: a default prints as a Python object"


def test_kalman_refuses_a_no_op_tuning(tmp_path, fit_dir, capsys):
    rec = tmp_path / "static.csv"
    assert main(["synth", "static", "--out", str(rec), "--duration-s", "60", "--sample-rate-hz", "50", "--quiet"]) == 0
    refused(capsys, ["kalman", str(rec), "--model", str(fit_dir), "--q-common", "0", "--out", str(tmp_path / "k")],
            "--q-common: zero drift")
    assert main(["noise", str(rec), "--model", str(fit_dir), "--out", str(tmp_path / "nz"), "--quiet",
                 "--no-plots"]) == 0
    nz = json.loads((tmp_path / "nz" / "noise.json").read_text())
    # a white-noise record: no rate random walk in X+Y, so a filter tuned from it would track nothing
    assert not nz["channels"]["X+Y"]["rrw_dps_per_sqrt_s"]
    assert not nz["channels"]["X+Y"]["power_law_fit"]["rrw_dps_per_sqrt_s"]
    refused(capsys, ["kalman", str(rec), "--model", str(fit_dir), "--noise", str(tmp_path / "nz"), "--out",
                     str(tmp_path / "k2")], "no rate random walk")
    refused(capsys, ["kalman", str(rec), "--model", str(fit_dir), "--q-common", "1e300", "--out",
                     str(tmp_path / "k3")], "--q-common")


def test_kalman_checks_its_removable_fraction_against_the_data(tmp_path, fit_dir, capsys):
    """Independent drift of each channel (no common mode), filtered as if it were common-mode: the claimed
    removable fraction rho_sd^2 = 1 is contradicted by the rate error, and said so."""
    rec = tmp_path / "drift.csv"
    assert main(["synth", "static", "--out", str(rec), "--duration-s", "900", "--sample-rate-hz", "20",
                 "--drift", "3e-4,-3e-4", "--seed", "2", "--quiet"]) == 0
    out = tmp_path / "kf"
    code = main(["kalman", str(rec), "--model", str(fit_dir), "--q-common", "2e-4", "--out", str(out), "--quiet",
                 "--no-plots"])
    err = capsys.readouterr().err
    assert code == 0
    doc = json.loads((out / "kalman.json").read_text())
    assert doc["observability"]["removable_fraction_claimed"] > 0.99
    e = doc["rate_error_rms_dps"]
    assert e["filter"] >= e["uncorrected"]                     # the correction made it worse, and says so
    assert doc["observability"]["removable_fraction"] is None
    assert doc["checks"]["removable_fraction"]["result"] == "fail"
    assert "WARNING: the common-mode assumption is rejected" in err


def test_robust_posterior_must_cover_the_profile(tmp_path, tt, fit_dir, capsys):
    from gyroid.io import csv_text

    post = tmp_path / "post"
    assert main(["mcmc", str(tt), "--out", str(post), "--latitude-deg", "50.45", "--steps", "60", "--walkers", "16",
                 "--quiet", "--no-plots"]) == 0
    capsys.readouterr()
    prof = tmp_path / "T.csv"
    prof.write_text(csv_text({"time_s": np.linspace(0, 3600, 50), "temperature_c": np.linspace(-40, 70, 50)}))
    refused(capsys, ["schedule", "--model", str(fit_dir), "--temperature-profile", str(prof), "--robust", str(post),
                     "--out", str(tmp_path / "s")], "fitted on")


def test_bias_instability_of_a_short_record_is_an_upper_bound(tmp_path, fit_dir, capsys):
    rec = tmp_path / "white.csv"
    assert main(["synth", "static", "--out", str(rec), "--duration-s", "60", "--sample-rate-hz", "100",
                 "--quiet"]) == 0
    assert main(["noise", str(rec), "--model", str(fit_dir), "--out", str(tmp_path / "nz"), "--quiet",
                 "--no-plots"]) == 0
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "nz" / "noise.json").read_text())
    # white noise: the ADEV falls as tau^-1/2 to the end of the record, so no floor is reached
    assert all(c["bias_instability_note"].startswith("upper bound") for c in doc["channels"].values())
    assert "< " in out and "upper bound, not a value" in out

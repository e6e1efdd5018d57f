"""The reliability contract on the audit's cases (issue 16): every bad input exits 2 with one line naming the file,
line, key or flag and the problem, and writes nothing; a solver failure never exits 0; no output replaces an input.

Each case is a row of the audit's table: a traceback it used to give, nonsense it used to write with exit 0, or a
misleading message. The message each case must contain is the likely mistake, not just "bad input".
"""

import json
import zipfile

import numpy as np
import pytest

from gyroid.cli import main


@pytest.fixture(scope="module")
def w(tmp_path_factory):
    """A workspace with one of each input: turntable log, fit, static record, thermal log and table, chain."""
    d = tmp_path_factory.mktemp("reliability")
    q = ["--quiet"]
    assert main(["synth", "turntable", "--out", str(d / "tt.csv"), "--seed", "5", "--sample-rate-hz", "40",
                 "--theta-step-deg", "9", *q]) == 0
    assert main(["fit", str(d / "tt.csv"), "--out", str(d / "fit"), "--latitude-deg", "50.45", "--no-plots", *q]) == 0
    assert main(["synth", "static", "--out", str(d / "st.csv"), "--duration-s", "60", "--sample-rate-hz", "100", *q]) == 0
    assert main(["synth", "thermal", "--out", str(d / "th.csv"), "--sample-rate-hz", "10", *q]) == 0
    assert main(["lut", str(d / "th.csv"), "--out", str(d / "lut"), "--latitude-deg", "50.45", "--temperature-model",
                 "poly:2", "--thermal-lag-s", "none", *q]) == 3      # refused: poly:2 misfits these laws
    assert main(["mcmc", str(d / "tt.csv"), "--out", str(d / "mc"), "--latitude-deg", "50.45", "--walkers", "16",
                 "--steps", "10", "--no-plots", *q]) == 0
    return d


def run(capsys, args):
    code = main([*args, "--quiet"])
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    return code, err


def refused(capsys, args, *needles, out=None):
    """Exit 2, one line on stderr holding every needle (case-insensitive), nothing at `out`."""
    code, err = run(capsys, args)
    assert code == 2, (args, code, err)
    lines = [ln for ln in err.splitlines() if not ln.startswith("WARNING:")]
    assert len(lines) == 1, (args, err)
    for n in needles:
        assert n.lower() in err.lower(), (args, n, err)
    if out is not None:
        assert not out.exists(), out
    return err


# --- tracebacks the audit found --------------------------------------------------------------------------------


def test_cr_only_line_endings(w, tmp_path, capsys):
    log = tmp_path / "cr.csv"
    log.write_bytes((w / "tt.csv").read_bytes().replace(b"\n", b"\r"))
    refused(capsys, ["fit", str(log), "--out", str(tmp_path / "o"), "--latitude-deg", "50"], "cr.csv", "line ending",
            out=tmp_path / "o")


def test_priors_toml_that_is_a_list(w, tmp_path, capsys):
    toml = tmp_path / "p.toml"
    toml.write_text("priors = [1, 2]\n")
    refused(capsys, ["mcmc", str(w / "tt.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50", "--priors",
                     str(toml)], "p.toml", "table", out=tmp_path / "o")


@pytest.mark.parametrize("damage", ["truncated", "keyless", "random"])
def test_damaged_chain_store_on_resume(w, tmp_path, capsys, damage):
    import shutil

    out = tmp_path / "mc"
    shutil.copytree(w / "mc", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    chain = out / "chain.npz"
    raw = chain.read_bytes()
    if damage == "truncated":
        chain.write_bytes(raw[: len(raw) // 2])
    elif damage == "keyless":
        with zipfile.ZipFile(chain, "w") as z:
            z.writestr("other.npy", raw[:0])
    else:
        chain.write_bytes(np.random.default_rng(1).bytes(4000))
    damaged = chain.read_bytes()
    refused(capsys, ["mcmc", str(w / "tt.csv"), "--out", str(out), "--latitude-deg", "50.45", "--walkers", "16",
                     "--steps", "10", "--resume", "--no-plots"], "chain.npz")
    assert chain.read_bytes() == damaged and {p.name for p in out.iterdir()} == set(before)


def test_damaged_chain_store_for_robust_schedule(w, tmp_path, capsys):
    import shutil

    post = tmp_path / "mc"
    shutil.copytree(w / "mc", post)
    with zipfile.ZipFile(post / "chain.npz", "w") as z:
        z.writestr("other.npy", b"")
    prof = tmp_path / "T.csv"
    prof.write_text("time_s,temperature_c\n0,20\n600,25\n1200,30\n")
    refused(capsys, ["schedule", "--model", str(w / "fit"), "--temperature-profile", str(prof), "--out",
                     str(tmp_path / "o"), "--robust", str(post)], "chain.npz", out=tmp_path / "o")


@pytest.mark.parametrize("opts,needle", [
    (["--t-max", "inf"], "--t-max"),
    (["--t-min", "nan"], "--t-min"),
    (["--t-step", "1e-9"], "--t-step"),
    (["--t-step", "-1"], "--t-step"),
    (["--max-sigma-deg", "nan"], "--max-sigma-deg"),
])
def test_lut_grid_options(w, tmp_path, capsys, opts, needle):
    refused(capsys, ["lut", str(w / "th.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50", *opts], needle,
            out=tmp_path / "o")


@pytest.mark.parametrize("sf,needle", [("nan,nan", "--scale-factors"), ("0,0", "scale factors are MK_x = 0"),
                                       ("1e300,1", "--scale-factors"), ("1", "--scale-factors"),
                                       ("inf,1", "--scale-factors")])
def test_noise_scale_factors(w, tmp_path, capsys, sf, needle):
    refused(capsys, ["noise", str(w / "st.csv"), "--scale-factors", sf, "--out", str(tmp_path / "o")], needle,
            out=tmp_path / "o")


def test_all_zero_static_record(w, tmp_path, capsys):
    log = tmp_path / "zero.csv"
    lines = (w / "st.csv").read_text().splitlines()
    head = lines[0].split(",")
    ix, iy = head.index("z_x"), head.index("z_y")
    rows = []
    for ln in lines[1:]:
        f = ln.split(",")
        f[ix] = f[iy] = "0"
        rows.append(",".join(f))
    log.write_text("\n".join([lines[0], *rows]) + "\n")
    refused(capsys, ["noise", str(log), "--model", str(w / "fit"), "--out", str(tmp_path / "o")], "zero.csv",
            "constant", out=tmp_path / "o")


@pytest.mark.parametrize("opts,needle", [
    (["--q-common", "1e300"], "--q-common"),
    (["--q-common", "nan"], "--q-common"),
    (["--q-independent", "-1"], "--q-independent"),
    (["--block-s", "0"], "--block-s"),
])
def test_kalman_tuning(w, tmp_path, capsys, opts, needle):
    refused(capsys, ["kalman", str(w / "st.csv"), "--model", str(w / "fit"), "--out", str(tmp_path / "o"), *opts],
            needle, out=tmp_path / "o")


@pytest.mark.parametrize("opts,needle", [
    (["--budget-s", "1e300"], "--budget-s"),
    (["--budget-s", "nan"], "--budget-s"),
    (["--rates", ""], "--rates"),
    (["--rates", "0"], "--rates"),
    (["--angles-grid", "10"], "--angles-grid"),
    (["--angles-grid", "0:90:1e-9"], "--angles-grid"),
    (["--target", "lut", "--degree", "-1"], "--degree"),
])
def test_design_options(w, tmp_path, capsys, opts, needle):
    args = opts if "--budget-s" in opts else ["--budget-s", "3600", *opts]
    refused(capsys, ["design", *args, "--out", str(tmp_path / "o")], needle, out=tmp_path / "o")


def test_synth_plan_too_long(w, tmp_path, capsys):
    plan = tmp_path / "plan.csv"
    plan.write_text("theta_deg,table_rate_dps,dwell_s\n0,60,1e7\n45,-60,6\n")
    refused(capsys, ["synth", "turntable", "--plan", str(plan), "--out", str(tmp_path / "o.csv")], "plan.csv",
            "samples", out=tmp_path / "o.csv")


def test_synth_sizes_are_bounded_before_allocating(tmp_path, capsys):
    refused(capsys, ["synth", "static", "--duration-s", "1e9", "--out", str(tmp_path / "o.csv")], "--duration-s",
            out=tmp_path / "o.csv")
    refused(capsys, ["synth", "turntable", "--sample-rate-hz", "1e5", "--dwell-s", "1e5", "--out",
                     str(tmp_path / "o.csv")], "samples", out=tmp_path / "o.csv")


# --- fuzzed CSV classes the audit found ------------------------------------------------------------------------


@pytest.mark.parametrize("text,needle", [
    (b"\rp", "line ending"),
    (b"time_s,theta_deg\t,table_rate_dps,temperature_c,z_x,z_y\n0,0,60,25,1,1\n", None),
    (b"time_s ,theta_deg,table_rate_dps,temperature_c,z_x,z_y\n0,0,60,25,1,1\n", None),
    (b"time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y\n" + b"9" * 401 + b",0,60,25,1,1\n", "time_s"),
])
def test_fuzzed_csv_classes(tmp_path, capsys, text, needle):
    log = tmp_path / "f.csv"
    log.write_bytes(text)
    code, err = run(capsys, ["fit", str(log), "--out", str(tmp_path / "o"), "--latitude-deg", "50"])
    assert code == 2 and len(err.splitlines()) == 1 and "f.csv" in err, err
    if needle:
        assert needle in err, err
    assert not (tmp_path / "o").exists()


# --- nonsense written with exit 0 ------------------------------------------------------------------------------


def test_theta_in_radians_is_named(w, tmp_path, capsys):
    lines = (w / "tt.csv").read_text().splitlines()
    head = lines[0].split(",")
    it = head.index("theta_deg")
    rows = []
    for ln in lines[1:]:
        f = ln.split(",")
        f[it] = repr(np.deg2rad(float(f[it])))
        rows.append(",".join(f))
    log = tmp_path / "rad.csv"
    log.write_text("\n".join([lines[0], *rows]) + "\n")
    refused(capsys, ["fit", str(log), "--out", str(tmp_path / "o"), "--latitude-deg", "50.45"], "rad.csv", "radians",
            out=tmp_path / "o")


@pytest.mark.parametrize("fix,needle", [("k=1e300", "k"), ("k=0", "gauge"), ("k=-1e-300", "k"),
                                        ("D_x=1e300", "D_x")])
def test_fixed_parameter_outside_physics(w, tmp_path, capsys, fix, needle):
    refused(capsys, ["fit", str(w / "tt.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50", "--fix", fix],
            "--fix", needle, out=tmp_path / "o")


@pytest.mark.parametrize("opt", [["--max-steps", "-5"], ["--max-steps", "0"], ["--table-rate-accuracy", "nan"],
                                 ["--temperature-accuracy-c", "-1"]])
def test_fit_options_out_of_range(w, tmp_path, capsys, opt):
    refused(capsys, ["fit", str(w / "tt.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50", *opt], opt[0],
            out=tmp_path / "o")


def test_solver_that_stops_early_never_exits_0(w, tmp_path, capsys):
    code, err = run(capsys, ["fit", str(w / "tt.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50.45",
                             "--max-steps", "1", "--no-plots"])
    assert code == 1, err
    doc = json.loads((tmp_path / "o" / "fit.json").read_text())
    assert doc["fit"]["converged"] is False


def _edit_lut(w, tmp_path, edit):
    doc = json.loads((w / "lut" / "lut.json").read_text())
    edit(doc)
    p = tmp_path / "edited.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("edit,needle", [
    (lambda d: d["columns"]["theta_b_deg"].pop(), "theta_b_deg"),
    (lambda d: d["columns"]["scale_factor_per_dps"].__setitem__(3, None), "scale_factor_per_dps"),
    (lambda d: d["columns"].__setitem__("theta_b_deg", "x"), "theta_b_deg"),
    (lambda d: d["columns"]["theta_mk_deg"].__setitem__(0, 1e400), "theta_mk_deg"),
    (lambda d: d.__setitem__("columns", []), "columns"),
])
def test_apply_lut_with_a_broken_table(w, tmp_path, capsys, edit, needle):
    lut = _edit_lut(w, tmp_path, edit)
    refused(capsys, ["apply-lut", str(w / "th.csv"), "--lut", str(lut), "--out", str(tmp_path / "o"),
                     "--latitude-deg", "50.45"], "edited.json", needle, out=tmp_path / "o")


def test_apply_lut_on_a_log_outside_the_table(w, tmp_path, capsys):
    lines = (w / "th.csv").read_text().splitlines()
    head = lines[0].split(",")
    it = head.index("temperature_c")
    rows = []
    for ln in lines[1:]:
        f = ln.split(",")
        f[it] = str(float(f[it]) + 200)
        rows.append(",".join(f))
    log = tmp_path / "hot.csv"
    log.write_text("\n".join([lines[0], *rows]) + "\n")
    refused(capsys, ["apply-lut", str(log), "--lut", str(w / "lut" / "lut.json"), "--out", str(tmp_path / "o"),
                     "--latitude-deg", "50.45"], "hot.csv", "temperature", out=tmp_path / "o")


@pytest.mark.parametrize("t", ["1e6", "nan", "-300"])
def test_zero_search_temperature(w, tmp_path, capsys, t):
    refused(capsys, ["zero-search", "--model", str(w / "fit"), "--temperature-c", t, "--out", str(tmp_path / "o")],
            "--temperature-c", out=tmp_path / "o")


def test_schedule_profile_outside_the_model(w, tmp_path, capsys):
    prof = tmp_path / "T.csv"
    prof.write_text("time_s,temperature_c\n0,20\n600,400\n1200,30\n")
    refused(capsys, ["schedule", "--model", str(w / "lut"), "--temperature-profile", str(prof), "--out",
                     str(tmp_path / "o")], "T.csv", "400", out=tmp_path / "o")


def test_schedule_all_zero_weights(w, tmp_path, capsys):
    prof = tmp_path / "T.csv"
    prof.write_text("time_s,temperature_c\n0,20\n600,25\n1200,30\n")
    refused(capsys, ["schedule", "--model", str(w / "lut"), "--temperature-profile", str(prof), "--out",
                     str(tmp_path / "o"), "--weights", "bias=0,disturbance=0,noise=0,slew=0"], "--weights",
            out=tmp_path / "o")


# --- misleading messages ---------------------------------------------------------------------------------------


def test_one_huge_sample_is_named(w, tmp_path, capsys):
    lines = (w / "tt.csv").read_text().splitlines()
    head = lines[0].split(",")
    f = lines[100].split(",")
    f[head.index("z_x")] = "1e300"
    lines[100] = ",".join(f)
    log = tmp_path / "spike.csv"
    log.write_text("\n".join(lines) + "\n")
    refused(capsys, ["fit", str(log), "--out", str(tmp_path / "o"), "--latitude-deg", "50"], "spike.csv:101", "z_x",
            out=tmp_path / "o")


def test_json_given_as_a_log(w, tmp_path, capsys):
    refused(capsys, ["fit", str(w / "fit" / "fit.json"), "--out", str(tmp_path / "o"), "--latitude-deg", "50"],
            "fit.json", "JSON", out=tmp_path / "o")


def test_random_bytes_as_a_chain_store(w, tmp_path, capsys):
    import shutil

    post = tmp_path / "mc"
    shutil.copytree(w / "mc", post)
    (post / "chain.npz").write_bytes(np.random.default_rng(2).bytes(3000))
    err = refused(capsys, ["lut", str(w / "th.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50",
                           "--posterior", str(post)], "chain.npz", out=tmp_path / "o")
    assert "pickle" not in err


@pytest.mark.parametrize("text,needle", [
    ("name = 'x'\n", "targets"),
    ("[targets]\ntheta_mk_deg = 'a'\n", "theta_mk_deg"),
    ("[targets\n", "line 1"),
])
def test_device_toml_errors(tmp_path, capsys, text, needle):
    dev = tmp_path / "dev.toml"
    dev.write_text(text)
    refused(capsys, ["synth", "turntable", "--device", str(dev), "--out", str(tmp_path / "o.csv")], "dev.toml", needle,
            out=tmp_path / "o.csv")


@pytest.mark.parametrize("edit,needle", [
    (lambda d: d.__setitem__("products", [1, 2]), "products"),
    (lambda d: d["products"].__setitem__("k_D_x", "abc"), "k_D_x"),
    (lambda d: d.__setitem__("temperature_model", 5), "temperature_model"),
])
def test_malformed_fit_document(w, tmp_path, capsys, edit, needle):
    doc = json.loads((w / "fit" / "fit.json").read_text())
    edit(doc)
    p = tmp_path / "fit.json"
    p.write_text(json.dumps(doc))
    refused(capsys, ["zero-search", "--model", str(p), "--out", str(tmp_path / "o")], "fit.json", needle,
            out=tmp_path / "o")


# --- inputs overwritten ----------------------------------------------------------------------------------------


def test_outputs_never_replace_inputs(w, tmp_path, capsys):
    import shutil

    d = tmp_path / "d"
    d.mkdir()
    shutil.copy(w / "tt.csv", d / "tt.csv")
    shutil.copy(w / "lut" / "lut.json", d / "lut.json")
    plan = d / "plan.csv"
    plan.write_text("theta_deg,table_rate_dps,dwell_s\n0,60,2\n45,-60,2\n")
    snapshot = {p.name: p.read_bytes() for p in d.iterdir()}
    for args in (["fit", str(d / "tt.csv"), "--out", str(d), "--latitude-deg", "50", "--overwrite"],
                 ["fit", str(d / "tt.csv"), "--out", str(d / "tt.csv"), "--latitude-deg", "50"],
                 ["noise", str(d / "tt.csv"), "--scale-factors", "0.01,0.01", "--out", str(d), "--overwrite"],
                 ["lut", str(d / "tt.csv"), "--out", str(d / "tt.csv"), "--latitude-deg", "50"],
                 ["synth", "turntable", "--plan", str(plan), "--out", str(plan), "--overwrite"],
                 ["synth", "thermal", "--plan", "lut", "--lut", str(d / "lut.json"), "--out", str(d / "lut.json"),
                  "--overwrite"],
                 ["synth", "turntable", "--out", str(d / "tt.csv")]):
        refused(capsys, args, "")
    assert {p.name: p.read_bytes() for p in d.iterdir()} == snapshot


def test_resume_says_that_it_ignores_the_seed(w, tmp_path, capsys):
    import shutil

    out = tmp_path / "mc"
    shutil.copytree(w / "mc", out)
    args = ["mcmc", str(w / "tt.csv"), "--out", str(out), "--latitude-deg", "50.45", "--walkers", "16", "--steps", "5",
            "--resume", "--no-plots"]
    code, err = run(capsys, [*args, "--seed", "7"])
    assert code == 0 and "WARNING: --seed 7 is ignored by --resume" in err, err
    code, err = run(capsys, args)
    assert code == 0 and "--seed" not in err, err


def test_a_joint_fit_that_does_not_converge_exits_1(w, tmp_path, capsys, monkeypatch):
    """The audit's joint ring-down fit printed DID NOT CONVERGE and exited 0: it must exit 1, results marked."""
    from gyroid import joint

    real = joint.fit_joint

    def stuck(*args, **kw):
        out = real(*args, **kw)
        return {**out, "converged": False}

    monkeypatch.setattr(joint, "fit_joint", stuck)
    rd = tmp_path / "rd.csv"
    assert main(["synth", "ringdown", "--out", str(rd), "--duration-s", "2", "--sample-rate-hz", "50", "--quiet"]) == 0
    code, err = run(capsys, ["fit", str(w / "tt.csv"), "--ringdown", str(rd), "--out", str(tmp_path / "o"),
                             "--latitude-deg", "50.45", "--no-plots"])
    assert code == 1 and "WARNING" in err, err
    doc = json.loads((tmp_path / "o" / "fit.json").read_text())
    assert doc["joint"]["converged"] is False


def test_a_chain_too_large_for_memory_is_refused_before_the_fit(w, tmp_path, capsys):
    refused(capsys, ["mcmc", str(w / "tt.csv"), "--out", str(tmp_path / "o"), "--latitude-deg", "50.45", "--walkers",
                     "10000", "--steps", "10000000"], "--steps", "states", out=tmp_path / "o")


def test_a_temperature_model_that_misfits_is_refused(w):
    """poly:2 on the generator's non-polynomial laws (issue 12): temperature_structure fails, so the table is
    refused (exit 3 in the fixture, no lut.h) with the check and the temperatures where the misfit lies."""
    meta = json.loads((w / "lut" / "lut.json").read_text())["metadata"]
    assert "temperature_structure" in meta["adequacy_failed"]
    assert meta["refused"].startswith("adequacy check temperature_structure failed") and "degC" in meta["refused"]
    assert not (w / "lut" / "lut.h").exists()

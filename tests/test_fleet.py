"""Fleet calibration on Dask (issue 15): per-unit results equal the single-unit commands', a re-run skips what has
not changed, a failing unit never stops the others, the registry stays consistent under crashes and concurrent
writers. The 40-unit runs, with a real `dask scheduler` and a worker killed mid-run, are marked slow."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gyroid.cli import main
from gyroid.errors import InputError
from gyroid.io import read_manifest
from gyroid.registry import Registry

Q = ["--quiet"]
SITE = ["--latitude-deg", "50.45", "--fix", "k=0.6"]


def _products(path):
    return json.loads(Path(path).read_text())["products"]


def _same_numbers(a, b, rtol=1e-12):
    """Two fit documents' products equal to `rtol` (a Dask worker runs BLAS on one thread, the command line on
    several: the last bit of a sum may differ)."""
    for k, v in a.items():
        for key in ("value", "stderr"):
            if v.get(key) is not None:
                assert abs(v[key] - b[k][key]) <= rtol * abs(v[key]), (k, key, v[key], b[k][key])


@pytest.fixture(scope="module")
def small_fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    assert main(["synth", "fleet", "--units", "3", "--out", str(d / "fleet"), "--seed", "4", "--turntable-hz", "40",
                 "--no-thermal", *Q]) == 0
    return d


def test_a_fleet_run_equals_the_single_unit_commands_and_resumes(small_fleet, monkeypatch):
    d = small_fleet
    # the workers keep their compilations in a cache of this test's own (a production fleet's default), so that
    # the second run does not compile again
    monkeypatch.setenv("GYROID_JAX_CACHE", str(d / "jax-cache"))
    manifest = d / "fleet" / "manifest.csv"
    # a fourth unit whose log is bad: recorded as failed, the others go on
    bad = d / "fleet" / "SN9999"
    bad.mkdir()
    (bad / "turntable.csv").write_text("time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y\n0,0,60,25,1,nan\n")
    with open(manifest, "a") as fh:
        fh.write("SN9999,SN9999/turntable.csv,\n")
    out = d / "cal"
    assert main(["fleet", "run", str(manifest), "--out", str(out), "--workers", "2", *SITE, *Q]) == 0
    units = read_manifest(manifest)
    for u in units[:1]:
        single = d / f"single_{u.serial}"
        assert main(["fit", *u.logs["turntable"], "--out", str(single), *SITE, *Q]) == 0
        _same_numbers(_products(single / "fit.json"), _products(out / "units" / u.serial / "fit" / "fit.json"))
    doc = json.loads((out / "units" / "SN9999" / "unit.json").read_text())
    assert doc["verdict"] == "fail" and doc["failed_step"] == "fit" and "bad input" in doc["reason"]
    import pyarrow.parquet as pq

    table = pq.read_table(out / "fleet.parquet").to_pylist()
    assert [r["serial"] for r in table] == ["SN0001", "SN0002", "SN0003", "SN9999"]
    assert [r["verdict"] for r in table] == ["pass", "pass", "pass", "fail"]
    assert all(r["theta_b_deg_stderr"] > 0 for r in table[:3])
    with Registry(out / "registry.sqlite") as reg:
        assert reg.count() == 4 and reg.latest("SN0002")["verdict"] == "pass"
        first = {r["serial"]: r["calibration_id"] for r in reg.list()}
    # a re-run skips every unchanged unit (nothing recalibrated, nothing rewritten) and refits the unit whose log
    # changed, alone; --strict: the failed unit makes it exit 3
    stamp = (out / "units" / "SN0001" / "fit" / "fit.json").stat().st_mtime_ns
    log = d / "fleet" / "SN0002" / "turntable.csv"
    lines = log.read_text().splitlines()
    lines[5] = lines[5][:-1] + ("1" if lines[5][-1] != "1" else "2")
    log.write_text("\n".join(lines) + "\n")
    assert main(["fleet", "run", str(manifest), "--out", str(out), "--workers", "1", "--strict", *SITE, *Q]) == 3
    assert (out / "units" / "SN0001" / "fit" / "fit.json").stat().st_mtime_ns == stamp
    with Registry(out / "registry.sqlite") as reg:
        rows = reg.list()
        assert reg.count() == 5 and reg.latest("SN0002")["calibration_id"] != first["SN0002"]
        assert sum(r["serial"] == "SN0001" for r in rows) == 1
        assert sum(r["serial"] == "SN9999" for r in rows) == 1       # the failed unit is not retried either


def test_the_manifest_is_checked_before_any_work(tmp_path):
    (tmp_path / "a.csv").write_text("x\n")
    m = tmp_path / "m.csv"
    m.write_text("serial,turntable\nSN1,a.csv\nSN1,a.csv\n")
    with pytest.raises(InputError, match=r"m.csv:3: serial 'SN1' listed twice"):
        read_manifest(m)
    m.write_text("serial,turntable,colour\nSN1,a.csv,red\n")
    with pytest.raises(InputError, match=r"unknown column 'colour'"):
        read_manifest(m)
    m.write_text("serial,turntable\nSN1,missing.csv\n")
    with pytest.raises(InputError, match=r"m.csv:2: SN1: turntable log 'missing.csv' does not exist"):
        read_manifest(m)
    m.write_text("serial,turntable\n../up,a.csv\n")
    with pytest.raises(InputError, match="names a folder"):
        read_manifest(m)
    # the glob form: a unit per serial found
    for s in ("U1", "U2"):
        (tmp_path / s).mkdir()
        (tmp_path / s / "turntable_run1.csv").write_text("x\n")
    t = tmp_path / "m.toml"
    t.write_text('[defaults]\nlatitude_deg = 50.45\nfix = { k = 0.6 }\n[glob]\nturntable = "{serial}/turntable*.csv"\n')
    units = read_manifest(t)
    assert [u.serial for u in units] == ["U1", "U2"] and units[0].options["fix"] == {"k": 0.6}
    assert units[1].logs["turntable"][0].endswith("U2/turntable_run1.csv")


WRITER = """
import sys, time
from gyroid.registry import Registry
with Registry(sys.argv[1]) as reg:
    for i in range(int(sys.argv[3])):
        reg.record(f"{sys.argv[2]}-{i}", f"S{i % 7}", "0.1.0", "pass", None, "/fleet", {"fit": f"/fleet/{i}"})
        if len(sys.argv) > 4:
            print(i, flush=True)
"""


def test_the_registry_survives_concurrent_writers_and_a_killed_one(tmp_path):
    db = tmp_path / "registry.sqlite"
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(db), name, "150"]) for name in ("a", "b")]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    with Registry(db) as reg:
        assert reg.count() == 300
        assert len({r["calibration_id"] for r in reg.list()}) == 300
    # a writer killed mid-stream: every committed row is whole, the database is intact and still writable
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(db), "c", "100000", "talk"], stdout=subprocess.PIPE, text=True)
    for _ in range(50):
        p.stdout.readline()
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    p.stdout.close()
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n_c = con.execute("SELECT COUNT(*) FROM calibrations WHERE calibration_id LIKE 'c-%'").fetchone()[0]
    assert n_c >= 50 and con.execute("SELECT COUNT(*) FROM calibrations WHERE paths IS NULL OR verdict = ''").fetchone()[0] == 0
    con.close()
    with Registry(db) as reg:
        reg.record("after", "S0", "0.1.0", "fail", "x", "/fleet", {})
        assert reg.count() == 300 + n_c + 1
    # the command line reads it
    assert main(["registry", "list", "--verdict", "fail", "--registry", str(db)]) == 0
    assert main(["registry", "export", "--out", str(tmp_path / "reg.parquet"), "--registry", str(db)]) == 0
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "reg.parquet").num_rows == 300 + n_c + 1
    assert main(["registry", "latest", "S0", "--registry", str(tmp_path / "none.sqlite")]) == 2


def _scheduler(tmp_path):
    """A real `dask scheduler` on 127.0.0.1 and two `dask worker` processes (one thread each, no nanny: the
    process killed is the one computing)."""
    dask = Path(sys.executable).parent / "dask"
    sched = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                              "--scheduler-file", str(tmp_path / "sched.json")], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    for _ in range(300):
        if (tmp_path / "sched.json").exists():
            break
        time.sleep(0.1)
    address = json.loads((tmp_path / "sched.json").read_text())["address"]
    workers = [subprocess.Popen([str(dask), "worker", address, "--nthreads", "1", "--no-dashboard", "--no-nanny"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
    return address, sched, workers


@pytest.mark.slow
def test_forty_units_on_a_real_scheduler_with_a_worker_killed_mid_run(tmp_path):
    """Issue 15's acceptance: 40 units on `dask scheduler` + 2 `dask worker` processes on 127.0.0.1, one worker
    killed (SIGKILL) while it calibrates: the run completes, every unit has exactly one result, the registry is
    consistent, and the results equal the single-unit commands' (and the LocalCluster run's)."""
    assert main(["synth", "fleet", "--units", "40", "--out", str(tmp_path / "fleet"), "--seed", "9", "--turntable-hz",
                 "40", "--no-thermal", *Q]) == 0
    manifest = tmp_path / "fleet" / "manifest.csv"
    address, sched, workers = _scheduler(tmp_path)
    try:
        run = subprocess.Popen([sys.executable, "-m", "gyroid.cli", "fleet", "run", str(manifest), "--out",
                                str(tmp_path / "cal"), "--scheduler", address, *SITE])
        units = tmp_path / "cal" / "units"
        for _ in range(600):                  # kill a worker once some units are done and others are running
            if units.exists() and len(list(units.glob("*/unit.json"))) >= 5:
                break
            time.sleep(0.2)
        workers[0].send_signal(signal.SIGKILL)
        assert run.wait(timeout=900) == 0
    finally:
        for p in [*workers, sched]:
            p.kill()
            p.wait()
    docs = sorted(units.glob("*/unit.json"))
    assert len(docs) == 40 and all(json.loads(p.read_text())["verdict"] == "pass" for p in docs)
    with Registry(tmp_path / "cal" / "registry.sqlite") as reg:
        rows = reg.list()
    assert len(rows) == 40 and len({r["serial"] for r in rows}) == 40
    assert main(["fleet", "run", str(manifest), "--out", str(tmp_path / "local"), "--workers", "2", *SITE, *Q]) == 0
    for u in read_manifest(manifest)[::7]:
        single = tmp_path / f"single_{u.serial}"
        assert main(["fit", *u.logs["turntable"], "--out", str(single), *SITE, *Q]) == 0
        for where in ("cal", "local"):
            _same_numbers(_products(single / "fit.json"),
                          _products(tmp_path / where / "units" / u.serial / "fit" / "fit.json"))


def test_the_report_names_a_displaced_unit_its_parameter_and_the_yield(tmp_path):
    """A fleet table of 40 units drawn around the paper device (truth products, `data_synth.fleet`), one with d_xy
    raised by 6 of its population σ: the report flags that unit alone (at most one false alarm is allowed for
    the rest, at α = 0.5 % each), names d_xy, and the spec's yield counts the unit failing a limit."""
    import math

    from data_synth.fleet import PARAMETER_SPREAD, draw_unit
    from data_synth.presets import DEG, load_device
    from gyroid.io import write_table_parquet

    pop = load_device("paper")
    rng = np.random.default_rng(3)
    rows = []
    for i in range(40):
        p = dict(draw_unit(pop, rng, "x").params)
        if i == 17:
            p["d_xy"] = pop.params["d_xy"] * math.exp(6 * PARAMETER_SPREAD["d_xy"])
        rows.append({"serial": f"SN{i:04d}", "verdict": "pass", "reason": None, "k_D_x": p["k"] * p["D_x"] * DEG,
                     "k_D_y": p["k"] * p["D_y"] * DEG, "D_x_d_xx": p["D_x"] * p["d_xx"], "D_y_d_yy": p["D_y"] * p["d_yy"],
                     "D_x_d_xy": p["D_x"] * p["d_xy"], "D_y_d_xy": p["D_y"] * p["d_xy"], "theta_b_deg": 28.0 + 0.01 * i})
    write_table_parquet(rows, tmp_path / "fleet.parquet")
    (tmp_path / "spec.toml").write_text("[limits]\ntheta_b_deg = { max = 28.3 }\n")
    assert main(["fleet", "report", str(tmp_path), "--spec", str(tmp_path / "spec.toml"), "--no-plots", *Q]) == 0
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    assert "SN0017" in doc["outliers"] and len(doc["outliers"]) <= 2
    u = {v["serial"]: v for v in doc["unit_verdicts"]}
    assert u["SN0017"]["outlier_driver"] == "d_xy" and u["SN0017"]["outlier_score_sigma"] > 4
    assert doc["yield"] == 31 / 40 and u["SN0035"]["failed_limit"].startswith("theta_b_deg = 28.35 > 28.3")
    assert main(["fleet", "report", str(tmp_path), "--strict", "--overwrite", "--no-plots", *Q]) == 3
    (tmp_path / "bad.toml").write_text("[limits]\nnot_a_column = { max = 1 }\n")
    assert main(["fleet", "report", str(tmp_path), "--spec", str(tmp_path / "bad.toml"), "--overwrite", *Q]) == 2

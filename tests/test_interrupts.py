"""Interrupts and kills (issue 16): the ``gyroid`` command as a user runs it, in a subprocess.

- SIGINT (and SIGTERM) at any moment: exit 130 within 2 s, nothing half-written, the old result set intact.
- SIGKILL at any moment: ``--out`` holds the old set or the whole new one, never a mix, and the next run
  removes the staging folder the killed one left.

The full runs (5 SIGINT moments per command; 10 kills per command, 30 in all) are marked slow; CI runs one
SIGINT on `gyroid fit`.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

GYROID = [sys.executable, "-m", "gyroid.cli"]
ENV = {**os.environ, "GYROID_JAX_CACHE": "off"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from gyroid.cli import main

    d = tmp_path_factory.mktemp("interrupts")
    assert main(["synth", "turntable", "--out", str(d / "tt.csv"), "--seed", "5", "--sample-rate-hz", "40",
                 "--theta-step-deg", "9", "--quiet"]) == 0
    assert main(["synth", "thermal", "--out", str(d / "th.csv"), "--sample-rate-hz", "10", "--quiet"]) == 0
    return d


def command(logs, which, out):
    base = {"fit": ["fit", str(logs / "tt.csv"), "--latitude-deg", "50.45"],
            "lut": ["lut", str(logs / "th.csv"), "--latitude-deg", "50.45", "--temperature-model", "poly:3"],
            "mcmc": ["mcmc", str(logs / "tt.csv"), "--latitude-deg", "50.45", "--walkers", "16", "--steps", "3000"]}
    return [*GYROID, *base[which], "--out", str(out), "--overwrite", "--quiet"]


def snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.exists() else {}


def stages(folder: Path) -> list:
    return [p.name for p in folder.parent.iterdir() if p.name.startswith("." + folder.name)
            and ".gyroid-stage-" in p.name]


def old_set(logs, which, tmp_path):
    """An earlier result set in ``out`` (from a completed run), and the seconds that run took."""
    out = tmp_path / which
    t0 = time.perf_counter()
    done = subprocess.run(command(logs, which, out), env=ENV, capture_output=True, text=True)
    assert done.returncode in (0, 3), done.stderr
    return out, time.perf_counter() - t0


def is_whole_new_set(which, files: dict) -> bool:
    need = {"fit": {"fit.json", "plateaus.csv"}, "lut": {"lut.json", "lut.csv", "fit.json"},
            "mcmc": {"posterior.json", "chain.npz"}}[which]
    if not need <= set(files):
        return False
    for name, data in files.items():
        if name.endswith(".json"):
            json.loads(data)            # complete, parseable
    return True


def interrupt_once(logs, which, out, before, delay_s, sig=signal.SIGINT):
    with subprocess.Popen(command(logs, which, out), env=ENV, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE) as proc:
        time.sleep(delay_s)
        if proc.poll() is not None:
            proc.communicate()
            return None                                 # finished before the moment: not a test of it
        t0 = time.perf_counter()
        proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=10)
        finally:
            proc.kill()
        took = time.perf_counter() - t0
    assert proc.returncode == 130, (which, delay_s, proc.returncode, err)
    assert took < 2.0, (which, delay_s, took)
    assert snapshot(out) == before and not stages(out), (which, delay_s, stages(out))
    return took


def kill_once(logs, which, out, before, delay_s):
    proc = subprocess.Popen(command(logs, which, out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay_s)
    proc.kill()
    proc.wait()
    now = snapshot(out)
    state = "old" if now == before else "new" if is_whole_new_set(which, now) else "torn"
    assert state != "torn", (which, delay_s, sorted(now))
    # the next run (refused for want of a latitude, after its output check) removes what the killed one left
    nxt = subprocess.run([*GYROID, "fit", str(logs / "tt.csv"), "--out", str(out), "--overwrite", "--quiet"],
                         env=ENV, capture_output=True, text=True)
    assert nxt.returncode == 2 and not stages(out), (which, delay_s, stages(out), nxt.stderr)
    return state


def test_sigint_stops_fit_at_once(logs, tmp_path):
    """CI's share: one SIGINT mid-run (exit 130 in < 2 s, the old set intact, no staging folder). The slow tests
    below spread SIGINTs over fit, lut and mcmc and add the SIGKILLs."""
    from gyroid.cli import main

    out = tmp_path / "fit"
    assert main(["fit", str(logs / "tt.csv"), "--out", str(out), "--latitude-deg", "50.45", "--quiet"]) == 0
    assert interrupt_once(logs, "fit", out, snapshot(out), 2.5) is not None


@pytest.mark.slow
@pytest.mark.parametrize("which", ["fit", "lut", "mcmc"])
def test_sigint_at_five_moments(logs, tmp_path, which):
    out, t_run = old_set(logs, which, tmp_path)
    before = snapshot(out)
    times = []
    for f in (0.1, 0.25, 0.4, 0.55, 0.75):
        took = None
        for shrink in (1.0, 0.8, 0.6):          # a run faster than the first one: the same moment, earlier
            took = interrupt_once(logs, which, out, before, f * shrink * t_run)
            if took is not None:
                break
        times.append(took)
    print(which, "run", round(t_run, 2), "s; exit 130 after", [None if t is None else round(t, 3) for t in times])
    assert sum(t is not None for t in times) == 5


@pytest.mark.slow
@pytest.mark.parametrize("which", ["fit", "lut", "mcmc"])
def test_ten_kills_at_random_moments(logs, tmp_path, which):
    out, t_run = old_set(logs, which, tmp_path)
    before = snapshot(out)
    rng = np.random.default_rng({"fit": 1, "lut": 2, "mcmc": 3}[which])
    states = []
    for f in rng.uniform(0.2, 1.05, 10):
        states.append(kill_once(logs, which, out, before, f * t_run))
        if states[-1] == "new":                 # the new set is the old one for the next kill
            before = snapshot(out)
    print(which, "run", round(t_run, 2), "s; kill outcomes", states)
    assert len(states) == 10

"""Every shell block of README.md runs, in order, in one scratch folder, as a newcomer would paste it.

Blocks preceded by a ``<!-- readme-test: skip ... -->`` line are the machine set-up commands. Commands get
short-duration flags appended (argparse keeps the last occurrence of an option), so that the walk
through the README costs seconds, not minutes; the flags are listed in `FAST`. `gyroid` lines run
in-process (one JAX start-up for all of them), other lines in bash. The Python block of the README
runs afterwards, in a fresh interpreter, in the same folder.
"""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FAST = [  # (a command containing this, the flags appended to it)
    ("synth turntable --preset paper", "--sample-rate-hz 50 --theta-step-deg 9"),
    ("synth turntable --engine dynamic", "--sample-rate-hz 50 --theta-step-deg 9"),
    ("synth thermal --preset paper --out thermal.csv", "--sample-rate-hz 1"),
    ("synth static --preset paper --out static.csv", "--duration-s 120 --sample-rate-hz 100"),
    ("--out drift.csv", "--duration-s 600 --sample-rate-hz 20"),
    ("mcmc paper.csv --out post/ --latitude-deg 50.45 --prior \"k=normal(0.6,0.03)\" --steps 3000", "--steps 150"),
    ("--resume", "--steps 50"),
    ("mcmc thermal.csv", "--steps 100 --thermal-lag-s none"),
    # the thermal-lag profile (about 20 fits per command) is tested in tests/test_thermal.py; the walk skips it
    # and its model selection (about 20 candidate fits) is tested in tests/test_lut.py; the walk fits one model
    ("lut thermal.csv", "--thermal-lag-s none --temperature-model poly:3"),
    ("fit thermal.csv", "--thermal-lag-s none --temperature-model poly:2"),
    ("zero-search", "--replicates 1"),
    ("synth turntable --plan plan/plan.csv", "--sample-rate-hz 50"),
]


def blocks(kind: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    out = []
    for m in re.finditer(rf"(<!-- readme-test: skip[^\n]*-->\n)?```{kind}\n(.*?)```", text, re.S):
        if not m.group(1):
            out.append(m.group(2))
    return out


def fast(line: str) -> str:
    code, sep, comment = line.partition("  #")
    for needle, flags in FAST:
        if code.lstrip().startswith("gyroid ") and needle in code:
            code = code.rstrip() + " " + flags
    return code


def test_readme_has_the_examples_it_promises():
    shell = blocks("bash")
    assert len(shell) >= 6 and len(blocks("python")) >= 1
    used = {line.split()[1] for b in shell for line in b.splitlines() if line.startswith("gyroid ")}
    assert used >= {"synth", "fit", "mcmc", "lut", "apply-lut", "noise", "kalman", "zero-search", "schedule", "design"}


@pytest.fixture(scope="module")
def walked(tmp_path_factory):
    """Run the blocks: `gyroid ...` lines in-process through `gyroid.cli.main` (as the shell would call it,
    argv split by shlex, comments dropped), other lines (awk) through bash, all in one scratch folder."""
    from gyroid.cli import main

    d = tmp_path_factory.mktemp("readme")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", MPLBACKEND="Agg")
    results = []
    cwd = os.getcwd()
    os.chdir(d)
    try:
        for b in blocks("bash"):
            for line in b.replace("\\\n", " ").splitlines():
                if not line.strip():
                    continue
                if line.startswith("gyroid "):
                    argv = shlex.split(fast(line), comments=True)[1:]
                    try:
                        code = main(argv)
                    except SystemExit as e:          # --help
                        code = e.code
                    results.append((line, code, ""))
                else:
                    r = subprocess.run(["bash", "-c", line], env=env, capture_output=True, text=True, timeout=60)
                    results.append((line, r.returncode, r.stderr))
                if results[-1][1] != 0:
                    return d, env, results
    finally:
        os.chdir(cwd)
    return d, env, results


def test_every_shell_block_runs_in_order(walked):
    d, _, results = walked
    for line, code, err in results:
        assert code == 0, f"README line failed (exit {code}):\n{line}\n{err}"
    for made in ("fit/fit.json", "fitk/fit.json", "post/posterior.json", "lut/lut.json", "lut/lut.h",
                 "applied/apply.json", "fitT/fit.json", "fitA/fit.json", "noise/noise.json", "kf/kalman.json",
                 "zs/zero_search.json", "sched/schedule.json", "static/static.json", "rob/static.json",
                 "plan/plan.csv", "planned.csv"):
        assert (d / made).is_file(), made
    assert not list(d.glob(".*gyroid-stage*")), "staging folders left behind"
    # every JSON document of every command carries the same provenance block
    docs = list(d.glob("*/*.json"))
    assert len(docs) >= 15
    for p in docs:
        prov = json.loads(p.read_text())["provenance"]
        assert set(prov) == {"gyroid_version", "created_utc", "command_line", "inputs", "options"}, p
        assert prov["command_line"].startswith("gyroid ") and all(i["sha256"] for i in prov["inputs"]), p


def test_python_block_runs(walked, capsys):
    """The README's Python block, run in the scratch folder (in-process: one JAX start-up for the suite)."""
    d, env, results = walked
    assert all(code == 0 for _, code, _ in results)
    code = blocks("python")[0].replace("n_steps=1500", "n_steps=200")
    cwd = os.getcwd()
    os.chdir(d)
    try:
        exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "theta_mk_deg" in out and "theta_B(T)" in out

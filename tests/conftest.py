import os
import shutil
import tempfile

# One compile cache per test run, shared by the xdist workers (they inherit the controller's environment) and the
# CLI subprocesses: a run starts empty, so nothing of an earlier run or of the user's own cache is used, and every
# program is still compiled once in the run. The suite on the 2-core machine: 289 s against 336 s with the cache
# off, one after the other (2026-12-25). Tests of the
# cache itself set their own folder.
_RUN_CACHE = None
if "GYROID_JAX_CACHE" not in os.environ:
    _RUN_CACHE = os.environ["GYROID_JAX_CACHE"] = tempfile.mkdtemp(prefix="gyroid-test-jax-")

HEAVY_FIRST = ("test_thermal_laws.py", "test_thermal.py", "test_readme.py", "test_reliability.py", "test_fleet.py",
               "test_plots.py")
"""Files scheduled first under ``--dist loadfile`` (each goes whole to one worker, in collection order): the
longest file started last was the suite's critical path."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))   # stable: the rest keep their order


def pytest_unconfigure(config):
    if _RUN_CACHE is not None and not hasattr(config, "workerinput"):     # the controller, after the workers
        shutil.rmtree(_RUN_CACHE, ignore_errors=True)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

from data_synth import load_device, turntable_log  # noqa: E402
from gyroid.io import csv_text  # noqa: E402


@pytest.fixture(scope="session")
def paper_device():
    return load_device("paper")


def write_log(path, cols):
    path.write_text(csv_text(cols))
    return path


@pytest.fixture(scope="session")
def paper_log(tmp_path_factory, paper_device):
    """The acceptance log: 500 Hz, 41 angles × ±60 °/s, 6 s plateaus, paper noise, Earth rate, settling."""
    path = tmp_path_factory.mktemp("paper") / "paper.csv"
    return write_log(path, turntable_log(paper_device, seed=11))


@pytest.fixture(scope="session")
def paper_plateaus(paper_log):
    from gyroid.io import read_log
    from gyroid.reduction import plateaus

    return plateaus(read_log(paper_log), settle_s=1.0)


@pytest.fixture(scope="session")
def true_products(paper_device):
    from data_synth import products_from_targets
    import tomllib
    from data_synth.presets import PRESET_DIR

    with open(PRESET_DIR / "paper.toml", "rb") as fh:
        return products_from_targets(tomllib.load(fh)["targets"])


def rng(seed=0):
    return np.random.default_rng(seed)


@pytest.fixture(scope="session")
def paper_fit_dir(tmp_path_factory, paper_device):
    """A `gyroid fit` of a 100 Hz paper-preset turntable log (Earth rate at 50.45°), for the commands reading fit.json."""
    from gyroid.cli import main

    d = tmp_path_factory.mktemp("paperfit")
    log = write_log(d / "tt.csv", turntable_log(paper_device, seed=21, sample_rate_hz=100.0))
    assert main(["fit", str(log), "--out", str(d / "fit"), "--latitude-deg", "50.45", "--no-plots", "--quiet"]) == 0
    return d / "fit"

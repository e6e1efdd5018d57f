"""The studies' quick modes run end to end and produce their summaries.

They are heavy (minutes on 2 cores), so they are marked ``slow`` and run outside the CI suite, as the
second stage: ``bash scripts/test.sh -m slow`` (weekly, or before recording a study's results).
"""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def run_study(name, out, *args):
    res = subprocess.run([sys.executable, str(ROOT / "studies" / name), "--out", str(out), *args],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return (out / "summary.md").read_text()


def test_paper_turntable_quick(tmp_path):
    text = run_study("paper_turntable.py", tmp_path, "--quick")
    assert "θ_MK" in text and (tmp_path / "fit" / "fig4_biases.png").exists()


def test_mcmc_calibration_quick(tmp_path):
    text = run_study("mcmc_calibration.py", tmp_path, "--quick", "--replicates", "4", "--steps", "600")
    assert "68 % coverage" in text and "Gauge ridge" in text and "0/45° plan" in text
    assert (tmp_path / "coverage.png").exists() and (tmp_path / "gauge_ridge.png").exists()


def test_thermal_lut_quick(tmp_path):
    text = run_study("thermal_lut.py", tmp_path, "--quick")
    assert "θ following the LUT" in text and (tmp_path / "residual_bias.png").exists()


def test_kalman_bias_quick(tmp_path):
    text = run_study("kalman_bias.py", tmp_path, "--quick")
    assert "| common |" in text and "| independent |" in text and (tmp_path / "kalman_bias.png").exists()


def test_zero_search_quick(tmp_path):
    text = run_study("zero_search.py", tmp_path, "--quick")
    assert "| paper |" in text and "newton (thermal)" in text and (tmp_path / "zero_search.png").exists()


def test_design_check_quick(tmp_path):
    text = run_study("design_check.py", tmp_path, "--quick")
    assert "| designed |" in text and "| uniform 4.5° |" in text and (tmp_path / "design_check.png").exists()

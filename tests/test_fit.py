"""`gyroid.fitting` on logs of the independent numpy generator (`data_synth`): truth, gauge, honesty."""

import dataclasses
import math

import numpy as np
import pytest

from data_synth import turntable_log
from gyroid.fitting import fit_turntable
from gyroid.io import Log
from gyroid.model import PRODUCT_NAMES
from gyroid.reduction import plateaus


def as_log(cols):
    return Log.from_columns(cols, "synthetic.csv")


@pytest.fixture(scope="module")
def fit_k06(paper_plateaus):
    return fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45)


def test_acceptance_paper_log_recovers_truth(fit_k06, true_products):
    """Issue 2 acceptance, on our own 500 Hz, 41 × ±60 °/s, 6 s plateau log with k fixed."""
    r = fit_k06
    assert r.converged
    assert len(r.residuals) == 82 and r.n_samples == 82 * 2500
    assert abs(r.derived["theta_mk_deg"] - 24.078) < 0.01
    assert abs(r.derived["theta_b_deg"] - 28.075) < 0.01
    for name, v, e in zip(PRODUCT_NAMES, r.products, r.product_stderr):
        t = true_products[name]
        assert abs(v - t) < 3 * e, f"{name}: {(v - t) / e:.2f} σ"
        assert abs(v - t) < 1e-3 * abs(t), name
    # the derived angles' errors are also consistent with truth (delta method)
    for name, t in (("theta_mk_deg", 24.078), ("theta_b_deg", 28.075), ("theta0_y_deg", -4.182)):
        assert abs(r.derived[name] - t) < 4 * r.derived_stderr[name], name


def test_noise_levels_match_generator(fit_k06, paper_device):
    from data_synth.turntable import noise_output_units

    sx, sy = noise_output_units(paper_device)
    assert fit_k06.noise["sigma_x"] == pytest.approx(sx, rel=0.01)
    assert fit_k06.noise["sigma_y"] == pytest.approx(sy, rel=0.01)
    assert fit_k06.noise["rho"] == pytest.approx(0.6391, abs=0.01)


def test_parameters_with_k_fixed_are_truth(fit_k06, paper_device):
    for name, v, e in zip(fit_k06.params._fields, fit_k06.params, fit_k06.param_stderr):
        t = paper_device.params[name]
        if name == "k":
            assert v == 0.6 and e == 0.0
        else:
            assert abs(v - t) < 4 * e and abs(v - t) < 1e-3 * abs(t), name


def test_gauge_symmetry(paper_plateaus, fit_k06):
    """Fits with k fixed to 0.3 and 0.6 give the same products and derived angles; D ∝ 1/k, d ∝ k."""
    r3 = fit_turntable(paper_plateaus, {"k": 0.3}, latitude_deg=50.45)
    np.testing.assert_allclose(r3.products, fit_k06.products, rtol=1e-8)
    np.testing.assert_allclose(r3.product_stderr, fit_k06.product_stderr, rtol=1e-4)
    for k in fit_k06.derived:
        assert r3.derived[k] == pytest.approx(fit_k06.derived[k], rel=1e-8, abs=1e-10)
    p3, p6 = r3.params, fit_k06.params
    assert p3.D_x == pytest.approx(2 * p6.D_x, rel=1e-8) and p3.D_y == pytest.approx(2 * p6.D_y, rel=1e-8)
    for n in ("d_xx", "d_yy", "d_xy"):
        assert getattr(p3, n) == pytest.approx(getattr(p6, n) / 2, rel=1e-8)


def test_without_gauge_parameters_are_not_identifiable(paper_plateaus, fit_k06):
    from gyroid.reports import fit_document

    r = fit_turntable(paper_plateaus, None, latitude_deg=50.45)
    assert not r.identifiable
    np.testing.assert_allclose(r.products, fit_k06.products, rtol=1e-8)
    doc = fit_document(r)
    assert all(v is None for v in doc["parameters"].values())
    assert "not identifiable" in doc["parameters_note"] and "Fix one parameter" in doc["parameters_note"]
    # a zero-valued fix does not pin the gauge
    assert not fit_turntable(paper_plateaus, {"d_xy": 0.0}, latitude_deg=50.45).identifiable


def test_other_gauge_parameter_pins_k(paper_plateaus, paper_device):
    r = fit_turntable(paper_plateaus, {"D_x": paper_device.params["D_x"]}, latitude_deg=50.45)
    assert r.identifiable
    assert abs(r.params.k - 0.6) < 4 * r.param_stderr.k and abs(r.params.k - 0.6) < 1e-3


def test_unidentifiable_plan_is_an_input_error(paper_device):
    from gyroid.errors import InputError

    cols = turntable_log(paper_device, plan=[(0.0, 60.0, 3.0), (0.0, -60.0, 3.0)], sample_rate_hz=100)
    with pytest.raises(InputError, match="cannot identify"):
        fit_turntable(plateaus(as_log(cols)), {"k": 0.6})


def test_the_condition_number_is_that_of_the_singular_values_at_every_conditioning(paper_plateaus):
    """`_check_identifiable` takes the condition number from JᵀJ where that is safe and from the SVD beyond: on
    tall matrices of known singular values 1 … κ (κ = 10, 1e5 below the switch, 1e8 above it, 1e12 beyond the 1e10
    limit) it gives κ, and refuses the last with the plan's own error."""
    from gyroid.errors import InputError
    from gyroid.fitting import GRAM_COND_MAX, _check_identifiable

    rng = np.random.default_rng(5)
    U, _ = np.linalg.qr(rng.normal(size=(3000, 12)))
    V, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    for kappa in (10.0, 1e5, 1e8):
        J = (U * np.geomspace(kappa, 1.0, 12)) @ V.T
        assert (kappa < GRAM_COND_MAX) == (kappa == 1e5 or kappa == 10.0)
        assert _check_identifiable(J, paper_plateaus, "log.csv") == pytest.approx(kappa, rel=1e-6)
    with pytest.raises(InputError, match="cannot identify"):
        _check_identifiable((U * np.geomspace(1e12, 1.0, 12)) @ V.T, paper_plateaus, "log.csv")


@pytest.mark.slow  # a replicate loop: the second test stage (studies/fit_coverage.py covers it too)
@pytest.mark.parametrize("drift", [0.0, 2e-5])
def test_errors_are_honest_over_replicates(paper_device, true_products, drift):
    """z-scores of the products over replicates have unit spread, with white noise and with random-walk drift.

    With drift the white-noise errors are shown to be overconfident by a large factor, so the test
    can tell the honest estimator from the naive one.
    """
    dev = dataclasses.replace(paper_device, noise={**paper_device.noise, "drift_x_per_sqrt_s": drift,
                                                   "drift_y_per_sqrt_s": drift})
    truth = np.array([true_products[n] for n in PRODUCT_NAMES])
    z, zw = [], []
    for s in range(24):
        pl = plateaus(as_log(turntable_log(dev, seed=1000 + s, sample_rate_hz=25.0)))
        r = fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45)
        z.append((np.array(r.products) - truth) / np.array(r.product_stderr))
        if drift:
            rw = fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45, excess_noise=False)
            zw.append((np.array(rw.products) - truth) / np.array(rw.product_stderr))
    z = np.array(z)
    rms = math.sqrt((z**2).mean())
    assert 0.75 < rms < 1.45, rms
    assert 0.55 < (np.abs(z) < 1).mean() < 0.8
    if drift:
        assert math.sqrt((np.array(zw) ** 2).mean()) > 5 * rms


def test_the_fit_through_traced_programs_on_disk_is_the_same_fit(paper_plateaus, fit_k06, tmp_path, monkeypatch):
    """`gyroid._jax.traced_once`: the solver and report programs exported to a folder (a first process) and
    loaded back from it (a later process: nothing traced) give the plain fit bit for bit; a folder that
    cannot be written falls back to the plain call, with the same numbers."""
    from gyroid import _jax
    from gyroid.fitting import _grid_eval_jit, _solve_jit

    def fresh(folder):
        monkeypatch.setattr(_jax, "TRACED_DIR", str(folder))
        _solve_jit.forget()
        _grid_eval_jit.forget()
        return fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45)

    want = (fit_k06.solution.y, fit_k06.cov_free, np.array(fit_k06.products), fit_k06.cov_products)
    for r in (fresh(tmp_path / "traced"), fresh(tmp_path / "traced")):
        for a, b in zip(want, (r.solution.y, r.cov_free, np.array(r.products), r.cov_products)):
            assert np.array_equal(a, b)
    written = sorted(p.name.split("-")[0] for p in (tmp_path / "traced").iterdir())
    assert written == ["gyroid.fitting._grid_eval_jit", "gyroid.fitting._solve_jit"]
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    r = fresh(blocked / "traced")
    assert np.array_equal(r.cov_free, fit_k06.cov_free)


def test_traced_programs_unused_for_a_month_are_deleted_when_one_is_written(paper_plateaus, tmp_path, monkeypatch):
    """`gyroid._jax._prune`: writing a new traced program deletes those not loaded or written for
    `TRACED_UNUSED_DAYS` days (an older gyroid's); a program loaded since is kept, whatever its age."""
    import os
    import time

    from gyroid import _jax
    from gyroid.fitting import _grid_eval_jit, _solve_jit

    def fit():
        _solve_jit.forget()
        _grid_eval_jit.forget()
        fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45)

    folder = tmp_path / "traced"
    monkeypatch.setattr(_jax, "TRACED_DIR", str(folder))
    fit()
    programs = sorted(folder.iterdir())
    stale = folder / "gyroid.fitting._old-0123.jaxexport"
    stale.write_bytes(b"")
    month = time.time() - 40 * 86400.0
    for p in [stale, *programs]:
        os.utime(p, (month, month))
    fit()                           # both programs loaded, none written: nothing deleted, the two marked used
    assert set(folder.iterdir()) == {*programs, stale}
    assert all(p.stat().st_mtime > month + 86400.0 for p in programs)
    for p in programs:
        os.utime(p, (month, month))
    grid = next(p for p in programs if p.name.startswith("gyroid.fitting._grid_eval_jit"))
    grid.unlink()
    fit()                           # the solver's loaded (used), the report's written anew: the stale one goes
    assert sorted(p.name.split("-")[0] for p in folder.iterdir()) == ["gyroid.fitting._grid_eval_jit",
                                                                      "gyroid.fitting._solve_jit"]

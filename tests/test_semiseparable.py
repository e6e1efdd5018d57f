"""The O(N) factorisation of the plateau means' covariance under drift (gyroid.semiseparable), against the dense
closed forms of gyroid.drift and a dense GLS of the same log."""

import numpy as np
import pytest


def _intervals(rng, n=240):
    """Two files with their own clocks (both from t = 0, so they overlap in time), plateaus of unequal length and
    gaps, listed shuffled: the factor must sort them by (file, time) itself."""
    L = rng.uniform(5.0, 40.0, n)
    grp = (np.arange(n) >= 150).astype(int)
    a = np.empty(n)
    for g in (0, 1):
        sel = grp == g
        gaps = rng.uniform(0.0, 6.0, sel.sum())
        a[sel] = np.cumsum(L[sel] + gaps) - L[sel]
    origin = np.where(grp == 0, a[grp == 0].min(), a[grp == 1].min())
    p = rng.permutation(n)
    return a[p], L[p], grp[p], origin[p]


def test_the_factor_is_that_of_the_dense_closed_forms():
    """C = blocks + Σ_c (F_c² w Σ_τ K_τ + q_c² K_q) on channel c, K_τ and K_q the dense interval-mean kernels
    (`drift_covariance`, `random_walk_covariance`), the blocks full 2 × 2 (white S/n with a channel correlation,
    and an inputs' share): the factor gives this matrix, vᵀC⁻¹v, C⁻¹v, log det C and G G⁻¹ = I to rounding."""
    from gyroid import drift as D
    from gyroid.semiseparable import DriftCovariance, lower_times, whiten, whiten_transpose

    rng = np.random.default_rng(7)
    a, L, grp, origin = _intervals(rng)
    n = len(a)
    taus = D.flicker_taus(float(L.min()), float(np.ptp(a + L)))
    S = np.array([[4e-10, 1.2e-10], [1.2e-10, 3e-10]])
    g = rng.normal(size=(n, 2, 2)) * 3e-6
    blocks = S[None] / rng.integers(50, 400, n)[:, None, None] + g @ np.swapaxes(g, 1, 2)
    drift = {"flicker_x": 2e-5, "rw_x": 3e-7, "flicker_y": 1.5e-5, "rw_y": 0.0}
    w = D.flicker_weight(1.0)
    K_f = w * sum(D.drift_covariance(a, L, grp, 1.0, t) for t in taus)
    K_q = D.random_walk_covariance(a, L, grp, origin)
    dense = np.zeros((2 * n, 2 * n))
    idx = np.arange(n)
    for c in (0, 1):
        for d in (0, 1):
            dense[2 * idx + c, 2 * idx + d] = blocks[:, c, d]
    for c, ch in enumerate("xy"):
        dense[c::2, c::2] += drift[f"flicker_{ch}"] ** 2 * K_f + drift[f"rw_{ch}"] ** 2 * K_q
    own = blocks.copy()
    for c in (0, 1):
        own[:, c, c] = dense[2 * idx + c, 2 * idx + c]
    C = DriftCovariance(own, a, L, grp, origin, taus, w, drift)
    scale = np.abs(dense).max()
    np.testing.assert_allclose(C.dense(), dense, rtol=0, atol=1e-12 * scale)
    f = C.factor
    v = rng.normal(size=(2 * n, 3))
    z = whiten(f, v)
    ref = np.linalg.solve(dense, v)
    np.testing.assert_allclose(z.T @ z, v.T @ ref, rtol=1e-9)
    np.testing.assert_allclose(whiten_transpose(f, z), ref, rtol=1e-8, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(lower_times(f, z), v, rtol=0, atol=1e-12)
    assert 2 * float(f.half_logdet) == pytest.approx(np.linalg.slogdet(dense)[1], rel=1e-12)
    # the whitened rows are in (file, time) order: the first row of each file is its earliest plateau's own mean
    perm = np.asarray(f.perm)
    assert np.all(np.diff(grp[perm]) >= 0)
    assert np.all(np.diff(a[perm])[np.diff(grp[perm]) == 0] > 0)


def test_a_drifting_log_of_many_plateaus_is_fitted_by_the_exact_gls(monkeypatch):
    """Above `DENSE_WHITENING_MAX` plateaus a covariance with flicker is held by its generators and factorised in
    O(N) memory. The fit (760 plateaus of flicker 2e−5 / 1.5e−5) is the GLS under the dense matrix of the same
    noise model: the same products and errors to 1e−7 of their σ, the same checks, with the dense path forced by
    raising the limit. (Above 6 000 plateaus such a log was weighted by blocks before, with sandwich errors up
    to 10× the GLS ones.)"""
    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from data_synth.realistic import Noise
    from gyroid import drift as D
    from gyroid import fitting as F
    from gyroid.adequacy import P_FAIL
    from gyroid.io import Log
    from gyroid.semiseparable import DriftCovariance

    cols = chamber_log(polynomial_laws(), ramp_programme(-20.0, 60.0, rate_c_per_min=1.0, legs=2, soak_ends_s=600.0),
                       Plan(dwell_s=15.0), seed=21, noise=Noise(flicker_x=2e-5, flicker_y=1.5e-5))
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "chamber")

    def run():
        return F.fit(log, temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=0.0)

    res = run()
    assert len(res.plateaus) > D.DENSE_WHITENING_MAX and isinstance(res.plateau_cov, DriftCovariance)
    assert res.noise["drift"]["flicker_x"] > 1e-5
    for mod in (D, F):
        monkeypatch.setattr(mod, "DENSE_WHITENING_MAX", 10**9)
    ref = run()
    assert isinstance(ref.plateau_cov, np.ndarray) and ref.plateau_cov.ndim == 2
    se = np.array(ref.product_stderr)
    np.testing.assert_allclose(np.array(res.products), np.array(ref.products), rtol=0, atol=1e-7 * se.min())
    np.testing.assert_allclose(np.array(res.product_stderr), se, rtol=1e-7)
    np.testing.assert_allclose(res.plateau_stderr, ref.plateau_stderr, rtol=1e-9)   # F itself agrees to 1e-12
    mine, theirs = ({c.name: c for c in r.adequacy} for r in (res, ref))
    assert mine.keys() == theirs.keys()
    for name, c in mine.items():
        assert c.result == theirs[name].result
        if c.p_value is not None:
            assert c.p_value == pytest.approx(theirs[name].p_value, rel=1e-6, abs=1e-9)
    assert mine["time_order"].p_value > P_FAIL and mine["within_plateau_chi2"].p_value > P_FAIL

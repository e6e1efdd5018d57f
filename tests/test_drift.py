"""The closed-form covariance of interval means of a Gauss–Markov drift (`gyroid.drift`) against brute force, and
the forms the plateau covariance takes at thousands of plateaus (blocks, one dense factor, the sandwich).

Two independent computations of the same quantity:
- quadrature: the mean over a fine grid of both intervals of the kernel s² exp(−|t − t'|/τ);
- simulation: an exact AR(1) discretisation of the process, averaged over each interval, with the
  sample covariance over many realisations (checked within its sampling error).
"""

import math

import numpy as np
import pytest

from gyroid.drift import drift_covariance

# three intervals, one overlapping in time with none, different lengths, one in another file (clock)
START = np.array([0.0, 7.0, 7.5, 30.0])
LENGTH = np.array([5.0, 0.4, 12.0, 3.0])
GROUP = np.array([0, 0, 0, 1])


def _quadrature(sigma, tau, m):
    grids = [a + (np.arange(m) + 0.5) * L / m for a, L in zip(START, LENGTH)]
    out = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            if GROUP[i] == GROUP[j]:
                out[i, j] = sigma**2 * np.mean(np.exp(-np.abs(grids[i][:, None] - grids[j][None, :]) / tau))
    return out


@pytest.mark.parametrize("tau", [0.05, 2.0, 40.0, 5e4])
def test_closed_form_equals_quadrature(tau):
    """Midpoint quadrature: the kernel's cusp at t = t' leaves an O(h²) error (h coth(h/2τ) = 2τ + h²/6τ + …),
    which one Richardson step removes."""
    sigma = 0.7
    want = (4 * _quadrature(sigma, tau, 2000) - _quadrature(sigma, tau, 1000)) / 3
    got = drift_covariance(START, LENGTH, GROUP, sigma, tau)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-12 * sigma**2)


def test_closed_form_equals_simulated_covariance():
    rng = np.random.default_rng(7)
    sigma, tau, dt, reps = 1.3, 3.0, 0.01, 4000
    a, L = START[:3], LENGTH[:3]
    t = np.arange(0.0, 20.0, dt) + dt / 2
    phi = np.exp(-dt / tau)
    x = np.empty((reps, len(t)))
    x[:, 0] = sigma * rng.standard_normal(reps)
    w = sigma * np.sqrt(1 - phi**2) * rng.standard_normal((reps, len(t)))
    for k in range(1, len(t)):
        x[:, k] = phi * x[:, k - 1] + w[:, k]
    means = np.stack([x[:, (t >= ai) & (t < ai + Li)].mean(axis=1) for ai, Li in zip(a, L)], axis=1)
    emp = np.cov(means, rowvar=False)
    want = drift_covariance(a, L, np.zeros(3), sigma, tau)
    # sampling sd of a covariance estimate: sqrt((C_ii C_jj + C_ij^2) / reps)
    sd = np.sqrt((np.outer(np.diag(want), np.diag(want)) + want**2) / reps)
    assert np.all(np.abs(emp - want) < 4.5 * sd), (emp - want) / sd


def test_random_walk_covariance_equals_simulation():
    """Interval means of a random walk that starts at t0 = -1 s (the file's first row), against the sample
    covariance of simulated walks (Euler sums of white increments are exact for a Wiener process)."""
    from gyroid.drift import random_walk_covariance

    rng = np.random.default_rng(11)
    dt, reps = 0.01, 4000
    a, L = START[:3], LENGTH[:3]
    t = -1.0 + dt * np.arange(1, int(21.0 / dt) + 1)
    w = np.cumsum(np.sqrt(dt) * rng.standard_normal((reps, len(t))), axis=1)
    means = np.stack([w[:, (t > ai) & (t <= ai + Li)].mean(axis=1) for ai, Li in zip(a, L)], axis=1)
    emp = np.cov(means, rowvar=False)
    want = random_walk_covariance(a, L, np.zeros(3), np.full(3, -1.0))
    sd = np.sqrt((np.outer(np.diag(want), np.diag(want)) + want**2) / reps)
    assert np.all(np.abs(emp - want) < 4.5 * sd), (emp - want) / sd
    # another file: uncorrelated
    assert random_walk_covariance(START, LENGTH, GROUP, np.zeros(4))[0, 3] == 0.0


def test_the_gram_of_runs_of_intervals_equals_the_dense_covariance():
    """`run_drift_gram` (rank-one factors between runs) against Uᵀ K U with K the dense interval-mean covariance
    (`drift_covariance` per flicker term, `random_walk_covariance`, both checked above against quadrature and
    simulation): 60 runs of 16 uneven intervals with gaps, two files whose clocks both start near 0, m = 3."""
    from gyroid.drift import flicker_taus, flicker_weight, random_walk_covariance, run_drift_gram

    rng = np.random.default_rng(5)
    N, B, m = 60, 16, 3
    run_s, gap_s = rng.uniform(3, 30, N), rng.uniform(0.5, 20, N)
    file = (np.arange(N) >= 35).astype(int)
    first = np.cumsum(run_s + gap_s) - run_s
    first[file == 1] -= first[35] - 4.0
    cnt = rng.integers(1, 40, (N, B)).astype(float)
    L = cnt / cnt.sum(axis=1, keepdims=True) * run_s[:, None]
    a = first[:, None] + np.concatenate([np.zeros((N, 1)), np.cumsum(L, axis=1)[:, :-1]], axis=1)
    origin = np.where(file == 0, first[0] - 1.0, 2.0)
    U = rng.standard_normal((N, B, m))
    Ud = np.zeros((N * B, N * m))
    for p in range(N):
        Ud[p * B:(p + 1) * B, p * m:(p + 1) * m] = U[p]
    taus = flicker_taus(3.0, 2000.0)
    g, t0 = np.repeat(file, B), np.repeat(origin, B)
    K_f = sum(flicker_weight(1.0) * drift_covariance(a.ravel(), L.ravel(), g, 1.0, t) for t in taus)
    K_q = random_walk_covariance(a.ravel(), L.ravel(), g, t0)
    for floor, rw in ((1e-3, 0.0), (0.0, 2e-4), (1e-3, 2e-4)):
        want = Ud.T @ (floor**2 * K_f + rw**2 * K_q) @ Ud
        got = run_drift_gram(a, L, file, origin, floor, rw, taus, U).reshape(N * m, N * m)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_haar_statistics_of_independent_noise_records():
    """The within-plateau Haar statistic's expectation, E d² = 2σ²/m + 2F² + (2/3)q²B (gyroid.drift), on
    white + flicker + random-walk records of the independent generator: per level within 5 of its
    standard errors (squared differences of a Gaussian: sd = √2 E per coefficient)."""
    from data_synth.realistic import Noise
    from gyroid.reduction import haar_statistics
    from tests.test_realistic_generator import noise_record

    fs, sigma, floor, q = 100.0, 3e-4, 2e-5, 2e-5
    x, _ = noise_record(Noise(sigma, sigma, 0.0, flicker_x=floor, rw_x=q), seed=21, fs=fs, seconds=3000.0)
    plateau = 1000                                    # 10 s plateaus, like a turntable log's
    ss, cnt = np.zeros(10), np.zeros(10)
    for k in range(len(x) // plateau):
        s_k, n_k = haar_statistics(np.column_stack([x[k * plateau:(k + 1) * plateau]] * 2))
        ss[:len(n_k)] += s_k[:, 0]
        cnt[:len(n_k)] += n_k
    for lev in range(3, 9):
        m = 2**lev
        want = 2 * sigma**2 / m + 2 * floor**2 + (2 / 3) * q**2 * m / fs
        got = ss[lev] / cnt[lev]
        assert abs(got - want) < 5 * np.sqrt(2.0 / cnt[lev]) * want, (lev, got / want)


def test_adjacent_plateau_differences_have_the_stated_variance():
    """`adjacent_differences`: disjoint pairs of adjacent interval means of white noise plus a random walk
    (simulated, Euler sums exact for a Wiener process) have Var d = σ²(1/n_i + 1/n_j) + q²(g + (L_i + L_j)/3),
    and a change of file breaks the pairing."""
    from types import SimpleNamespace

    from gyroid.drift import adjacent_differences

    rng = np.random.default_rng(12)
    dt, sigma, q, reps = 0.1, 1.0, 0.8, 4000
    n = np.array([20, 30, 20, 25, 20, 20, 40])
    gap = np.array([0, 5, 0, 12, 0, 3, 0])                     # samples dropped before each plateau
    start = np.cumsum(np.r_[0, (n + gap)[:-1]]) + gap          # first kept sample of each plateau
    total = int(start[-1] + n[-1])
    walk = np.cumsum(q * np.sqrt(dt) * rng.standard_normal((reps, total)), axis=1)
    z = walk + sigma * rng.standard_normal((reps, total))
    means = np.stack([z[:, s:s + m].mean(axis=1) for s, m in zip(start, n)], axis=1)
    pl = SimpleNamespace(t_kept_s=start * dt, kept_s=n * dt, n=n, file=np.array([0, 0, 0, 0, 1, 1, 1]))
    d, white, walk_w, inputs = adjacent_differences(pl, np.stack([means[0], means[0]], axis=1))
    assert np.all(inputs == 0)                                 # no measured inputs' share on these
    assert len(d) == 3                                          # (0, 1), (2, 3), (4, 5): plateau 3 ends file 0
    d_all = np.stack([adjacent_differences(pl, np.stack([m, m], axis=1))[0][:, 0] for m in means])
    want = sigma**2 * white + q**2 * walk_w
    assert np.all(np.abs(d_all.var(axis=0) / want - 1.0) < 5 * np.sqrt(2.0 / reps)), d_all.var(axis=0) / want


def _posterior_by_quadrature(basis, X, e, base, keys, grids):
    """E_s[Φ_s] + E_s[(δ_s − δ_ŝ)(δ_s − δ_ŝ)ᵀ] under a flat prior on s over a grid (the product of `grids`
    over `keys`), likelihood exp(−REML − within-plateau), by brute force: what `marginal_covariance`
    estimates by importance sampling."""
    from itertools import product

    from gyroid._threads import one_blas_thread
    from gyroid.drift import neg_reml

    def parts(d):
        V = basis.covariance(d)
        ViX = np.linalg.solve(V, X)
        Phi = np.linalg.inv(X.T @ ViX)
        nll = (neg_reml(V, e, X) + basis.within_nll(0, d["flicker_x"], d["rw_x"])
               + basis.within_nll(1, d["flicker_y"], d["rw_y"]))
        return nll, Phi, Phi @ (ViX.T @ e)

    nlls, covs = [], []
    with one_blas_thread():           # small matrices: BLAS threads only contend (see docs/numerics.md)
        _, _, d_hat = parts(base)
        for point in product(*grids):
            nll, Phi, delta = parts({**base, **dict(zip(keys, point))})
            nlls.append(nll)
            covs.append(Phi + np.outer(delta - d_hat, delta - d_hat))
    w = np.exp(-(np.array(nlls) - min(nlls)))
    return np.einsum("k,kij->ij", w / w.sum(), np.array(covs))


@pytest.fixture(scope="module")
def weak_walk_problem():
    """80 plateau means of a log with a weak random walk (1e−6/√s per channel, near what one run can
    detect), a linear model that spans seed eq. (12) at one rate magnitude (1, cos 2θ, sin 2θ, each alone
    and times Ω, per channel), and its OLS residuals."""
    from data_synth.realistic import Noise, turntable_log
    from gyroid.drift import NoiseBasis, estimate_drift
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    pl = plateaus(Log.from_columns(turntable_log(seed=1037, noise=Noise(rw_x=1e-6, rw_y=1e-6)), "w.csv"),
                  settle_s=0.0)
    th = np.radians(pl.theta_deg)
    harmonics = np.column_stack([np.ones_like(th), np.cos(2 * th), np.sin(2 * th)])
    cols = np.column_stack([harmonics, harmonics * (pl.table_rate_dps / 60.0)[:, None]])
    X = np.zeros((2 * len(pl), 12))
    X[0::2, :6], X[1::2, 6:] = cols, cols
    y = pl.mean.ravel()
    e = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
    S = pl.pooled_covariance()
    basis = NoiseBasis(pl, S)
    drift = estimate_drift(pl, S, e, X, basis=basis)
    return basis, X, e, {k: drift[k] for k in ("flicker_x", "rw_x", "flicker_y", "rw_y")}


def test_the_noise_posterior_average_equals_quadrature(weak_walk_problem):
    """`marginal_covariance` over one noise term (x's walk) and over two that trade off (x's flicker and
    walk) against brute-force quadrature of the same posterior. The log is one whose x walk comes out
    near 0 while the likelihood still allows walks several times the estimate: a Gaussian proposal from
    the Fisher information at the estimate reached only a third of that range, and its average missed
    the walks that make the errors 2–3× larger. The averaged variances must agree within 6 % (128 draws:
about 4 % here; 1024 draws: 0.6 %)."""
    from gyroid.drift import marginal_covariance, neg_reml

    basis, X, e, base = weak_walk_problem
    plug_in = np.linalg.inv(X.T @ np.linalg.solve(basis.covariance(base), X))

    def rise(q):
        d = {**base, "rw_x": q}
        return (neg_reml(basis.covariance(d), e, X) + basis.within_nll(0, d["flicker_x"], q)
                - neg_reml(basis.covariance(base), e, X) - basis.within_nll(0, d["flicker_x"], base["rw_x"]))

    assert base["rw_x"] < 3e-7 and rise(1e-6) < 3.0       # the hard case: estimate ≈ 0, 1e−6 allowed
    got, summary = marginal_covariance(basis, base, X, e, vary=(False, True, False, False))
    want = _posterior_by_quadrature(basis, X, e, base, ["rw_x"], [np.linspace(0.0, 6e-6, 601)])
    np.testing.assert_allclose(np.diag(got), np.diag(want), rtol=0.06)
    assert np.max(np.diag(want) / np.diag(plug_in)) > 2.0     # the average matters here
    got2, _ = marginal_covariance(basis, base, X, e, vary=(True, True, False, False))
    want2 = _posterior_by_quadrature(basis, X, e, base, ["flicker_x", "rw_x"],
                                     [np.linspace(0.0, 1.5e-5, 41), np.linspace(0.0, 6e-6, 121)])
    np.testing.assert_allclose(np.diag(got2), np.diag(want2), rtol=0.06)


def test_the_reml_gradient_is_exact_and_the_estimate_is_the_likelihoods_best(weak_walk_problem):
    """`reml_scoring`'s gradient in σ = (F², q²) against central differences of `neg_reml`, the Haar term's
    (`NoiseBasis.within_scoring`) against `within_nll`; and `estimate_drift`'s optimum against a brute force:
    L-BFGS-B on log(F, q) from 81 starts over the search box (a 3⁴ grid), whose best it must match or beat. (The
    estimator was three such starts: on the paper log they ended at three optima 1 nat apart.)"""
    from itertools import product

    from scipy.optimize import minimize

    from gyroid.drift import NOISE_KEYS, _bounds, estimate_drift, neg_reml, reml_scoring

    basis, X, e, drift = weak_walk_problem
    sig = np.array([max(drift[k], 1e-6) ** 2 for k in NOISE_KEYS])

    def nll(s):
        return neg_reml(basis.covariance(dict(zip(NOISE_KEYS, np.sqrt(s)))), e, X)

    v, g, ai = reml_scoring(basis, sig, e, X)
    assert v == pytest.approx(nll(sig), rel=1e-12)
    for k in range(4):
        h = 1e-4 * sig[k]
        up, dn = sig.copy(), sig.copy()
        up[k] += h
        dn[k] -= h
        assert g[k] == pytest.approx((nll(up) - nll(dn)) / (2 * h), rel=1e-4, abs=1e-6 * np.abs(g).max())
    assert np.all(np.linalg.eigvalsh(ai) > 0)
    for c in (0, 1):
        s2 = sig[2 * c:2 * c + 2]
        w, gw, iw = basis.within_scoring(c, *s2)
        assert w == pytest.approx(basis.within_nll(c, *np.sqrt(s2)), rel=1e-12)
        for j in range(2):
            h = 1e-4 * s2[j]
            up, dn = s2.copy(), s2.copy()
            up[j] += h
            dn[j] -= h
            fd = (basis.within_nll(c, *np.sqrt(up)) - basis.within_nll(c, *np.sqrt(dn))) / (2 * h)
            assert gw[j] == pytest.approx(fd, rel=1e-4, abs=1e-6 * np.abs(gw).max())

    pl, S = basis._pl, basis.S
    est = estimate_drift(pl, S, e, X, basis=basis)
    bounds = _bounds(pl, S)

    def f(hv):
        d = dict(zip(NOISE_KEYS, np.exp(hv)))
        return (neg_reml(basis.covariance(d), e, X) + basis.within_nll(0, d["flicker_x"], d["rw_x"])
                + basis.within_nll(1, d["flicker_y"], d["rw_y"]))

    best = min(minimize(f, np.array([lo + u * (hi - lo) for (lo, hi), u in zip(bounds, us)]), method="L-BFGS-B",
                        bounds=bounds).fun for us in product((0.1, 0.5, 0.9), repeat=4))
    assert est["neg_log_likelihood"] <= best + 1e-3, (est["neg_log_likelihood"], best)
    assert est["optimizer_success"] and est["optimizer_evaluations"] < 40


def test_the_reml_of_a_design_with_a_repeated_column_is_that_of_its_span(weak_walk_problem):
    """A design whose columns are not all independent (a column repeated; block means of ±Ω pairs come close:
    the rate columns nearly cancel): JᵀC⁻¹J has no usable Cholesky factor, and `reml_scoring` takes the REML over
    the columns' span, which is the REML of the design without the repeated column: the same gradient and
    information, and the same value up to a constant (½ log det of the span's own metric, which no σ moves),
    checked as the change of value between two σ. (It returned inf before, and the estimate stopped at its
    start.)"""
    from gyroid.drift import NOISE_KEYS, reml_scoring

    basis, X, e, drift = weak_walk_problem
    sig = np.array([max(drift[k], 1e-6) ** 2 for k in NOISE_KEYS])
    X2 = np.column_stack([X, X[:, 3]])
    want, want_b = reml_scoring(basis, sig, e, X), reml_scoring(basis, 4.0 * sig, e, X)
    got, got_b = reml_scoring(basis, sig, e, X2), reml_scoring(basis, 4.0 * sig, e, X2)
    assert np.isfinite(got[0]) and np.isfinite(got_b[0])
    assert got_b[0] - got[0] == pytest.approx(want_b[0] - want[0], rel=1e-8)
    for a, b in ((got, want), (got_b, want_b)):
        np.testing.assert_allclose(a[1], b[1], rtol=1e-7, atol=1e-9 * np.abs(b[1]).max())
        np.testing.assert_allclose(a[2], b[2], rtol=1e-7, atol=1e-9 * np.abs(b[2]).max())


def test_the_box_step_solves_the_bounded_quadratic():
    """`_box_step` against a brute-force minimum of gᵀΔ + ½ΔᵀIΔ over a box (a fine grid search refined by
    scipy's bounded L-BFGS-B from every grid point's best), on random positive definite problems where the
    bounds bind."""
    from scipy.optimize import minimize

    from gyroid.drift import _box_step

    rng = np.random.default_rng(4)
    for _ in range(30):
        A = rng.standard_normal((4, 4))
        info = A @ A.T + 0.1 * np.eye(4)
        g = rng.standard_normal(4) * 3
        down, up = -rng.uniform(0, 1, 4), np.full(4, 1e3)
        step = _box_step(g, info, down, up)
        assert np.all(step >= down - 1e-12) and np.all(step <= up)

        def q(d):
            return g @ d + 0.5 * d @ info @ d

        ref = min((minimize(q, np.clip(x0, down, 5.0), jac=lambda d: g + info @ d, method="L-BFGS-B",
                            bounds=list(zip(down, np.full(4, 50.0))), options={"ftol": 1e-14, "gtol": 1e-12})
                   for x0 in rng.uniform(-1, 5, (8, 4))), key=lambda r: r.fun)
        assert q(step) <= ref.fun + 1e-9 * max(1.0, abs(ref.fun)), (q(step), ref.fun)


def test_the_within_plateau_estimate_gives_flicker_to_flicker():
    """On logs of flicker alone (Allan floor 1.5e−5, the independent generator) the Haar statistics inside 6 s
    plateaus put the floor at its true value and no random walk: inside seconds the two trade off, and the
    unconstrained optimum gave half the flicker to a walk of 1–2e−5/√s on 7 of 10 such logs (0.01–1 nats
    better), which the plateau means then read as drift beyond the noise the samples show."""
    from data_synth.realistic import Noise, turntable_log
    from gyroid.drift import within_estimate
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    floors = []
    for seed in range(1000, 1008):
        pl = plateaus(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0,
                                                     noise=Noise(flicker_x=1.5e-5, flicker_y=1.5e-5)), "f.csv"))
        w = within_estimate(pl, pl.pooled_covariance())
        for ch in "xy":
            assert w[f"rw_{ch}"] < 1e-8, (seed, w)
            floors.append(w[f"flicker_{ch}"])
    # one floor's spread is about 15 % (1.1–2.1e−5 over 20 such estimates): their mean within 3 of its errors
    assert np.mean(floors) == pytest.approx(1.5e-5, rel=0.12), floors
    assert max(abs(np.log(np.array(floors) / 1.5e-5))) < np.log(1.6), floors


def test_the_pooled_scatter_holds_the_drift_inside_the_plateaus():
    """`_drift_in_scatter`: the pooled within-plateau variance S = Σ scatter / Σ(n − 1) holds a unit flicker floor
    a times (E Σ(z − z̄)² = Σ_{l<n} (1 − l/n) D(l), D(l) = 2h Cin(πl)) and a unit random walk b times
    (q² Δt (n² − 1)/6): both against records of the independent FFT flicker generator and of a simulated walk,
    for plateaus of 100, 300 and 1 000 samples, within 3 % (the simulation's own error is below 1 %)."""
    from types import SimpleNamespace

    from data_synth.realistic import _flicker
    from gyroid.drift import _drift_in_scatter

    fs, total = 10.0, 400_000
    records = [_flicker(total, fs, 1.0, np.random.default_rng(s)) for s in range(4)]
    walks = [np.cumsum(np.sqrt(1.0 / fs) * np.random.default_rng(10 + s).standard_normal(total)) for s in range(4)]
    for n in (100, 300, 1000):
        k = total // n
        pl = SimpleNamespace(n=np.full(k, n), kept_s=np.full(k, n / fs))
        a, b = _drift_in_scatter(pl)
        for recs, want in ((records, a), (walks, b)):
            got = np.mean([np.var(r[:k * n].reshape(k, n), axis=1, ddof=1).mean() for r in recs])
            assert got == pytest.approx(want, rel=0.03), (n, got, want)


def test_the_within_plateau_floor_is_not_taken_by_the_white_noise_read_from_the_scatter():
    """On 30 s plateaus at 10 Hz with white noise of 3e−5 (twice the flicker floor of 1.5e−5, the independent
    generator) the floor comes out at its value: the white noise is the scatter less the drift inside the plateaus
    (`_drift_in_scatter`). Read as all of the scatter, the white share 2S/m of each Haar level took the flicker's
    2F² · a/m (a = 4.3) and the floor came out 23 % low (0.67–0.89 of its value on these logs). A log whose
    plateaus the reduction gives a modelled transient measures its noise from the plateau means alone and is
    skipped."""
    from data_synth.realistic import Noise, turntable_log
    from gyroid.drift import NoiseBasis, within_estimate
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    floors = []
    for seed in range(1000, 1004):
        pl = plateaus(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=10.0, dwell_s=30.0, noise=Noise(
            sigma_x=3e-5, sigma_y=3e-5, flicker_x=1.5e-5, flicker_y=1.5e-5)), "f.csv"))
        if not NoiseBasis(pl, pl.pooled_covariance()).has_within:
            continue
        w = within_estimate(pl, pl.pooled_covariance())
        floors += [w["flicker_x"] / 1.5e-5, w["flicker_y"] / 1.5e-5]
    assert len(floors) >= 4, floors
    # one floor's spread is 3 % here: the mean within 6 % (four of its standard errors), each within 15 %
    assert np.mean(floors) == pytest.approx(1.0, abs=0.06), floors
    assert np.all(np.abs(np.array(floors) - 1.0) < 0.15), floors


def test_the_flicker_mixture_has_flickers_allan_variance_at_the_plateau_scale():
    """The Gauss–Markov mixture that stands for flicker in the plateau means (`flicker_taus`, `flicker_weight`):
    the variance of the difference of two interval means of length L, adjacent and 10 L apart, against the same for
    flicker h/f up to 10 Hz's Nyquist frequency by quadrature of its PSD, Var = 2∫ S(f) sinc²(fL)(1 − cos 2πfd) df.
    Adjacent means of flicker differ by exactly the Allan variance 2F². Within 2.5 % for L = 6, 15 and 60 s in a 4 h
    run: two terms a decade ripple by ±2 % (−0.4 … +1.9 % here). From a tenth of the plateau the mixture was 7 %
    low at L = 15 s."""
    from gyroid.drift import drift_covariance, flicker_taus, flicker_weight

    span, h = 4 * 3600.0, 1.0 / (2.0 * np.log(2.0))
    f = np.logspace(-7, np.log10(5.0), 400_000)
    for L in (6.0, 15.0, 60.0):
        t = np.array([0.0, L, 10 * L])
        K = flicker_weight(1.0) * sum(drift_covariance(t, np.full(3, L), np.zeros(3, int), 1.0, tau)
                                      for tau in flicker_taus(L, span))
        for j, d in ((1, L), (2, 10 * L)):
            want = 2.0 * np.trapezoid(h / f * np.sinc(f * L) ** 2 * (1.0 - np.cos(2 * np.pi * f * d)), f)
            got = 2.0 * (K[0, 0] - K[0, j])
            assert got == pytest.approx(want, rel=0.025), (L, d, got, want)
        assert 2.0 * (K[0, 0] - K[0, 1]) == pytest.approx(2.0, rel=0.025)


def test_the_block_means_covariance_is_that_of_the_averaged_plateau_means():
    """`BlockMeans`: the REML side of a long log's drift on means of blocks of consecutive plateaus. Its covariance
    at (F², q²) equals Ā C Āᵀ with the dense plateau covariance C of the same noise model and Ā the averaging
    matrix (both channels; the recursions for the drift, the 2×2 blocks for the white noise), to 1e−10; its
    block residuals are Ā e and Ā J; blocks never straddle a file and hold an even number of plateaus, and its
    adjacent pairs' variance E₀ + F² f + q² v is that of the difference of the two dense means."""
    from data_synth.realistic import Noise, turntable_log
    from gyroid.drift import BlockMeans, NoiseBasis
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    pl = plateaus(Log.from_columns(turntable_log(seed=5, noise=Noise(flicker_x=2e-5, rw_y=1e-5)), "f.csv"))
    N = len(pl)
    basis = NoiseBasis(pl, pl.pooled_covariance())
    rng = np.random.default_rng(2)
    e, J = rng.normal(size=(N, 2)), rng.normal(size=(2 * N, 3))
    blocks = BlockMeans(basis, e, blocks=N // 6)
    nb = len(blocks.n)
    assert blocks.size % 2 == 0 and nb < N and np.all(blocks.n <= blocks.size)
    A = np.zeros((nb, N))
    A[blocks.group, np.arange(N)] = 1.0
    A /= A.sum(axis=1, keepdims=True)
    o = basis.order
    sig = np.array([4e-10, 1e-11, 1e-10, 1e-10])               # (F_x², q_x², F_y², q_y²)
    C = basis.covariance_by_channel(sig)                       # channels first, dense
    Abig = np.kron(np.eye(2), A)
    np.testing.assert_allclose(blocks.covariance_by_channel(sig), Abig @ C @ Abig.T, rtol=1e-10, atol=1e-22)
    e_b, J_b = blocks.residuals(e, J)
    np.testing.assert_allclose(e_b, A @ e, rtol=1e-12)
    np.testing.assert_allclose(J_b[blocks.order], Abig @ J[o], rtol=1e-12)
    i, j = blocks.pairs
    t_order = np.lexsort((pl.t_kept_s, pl.file))
    nxt = dict(zip(t_order[:-1], t_order[1:]))
    assert len(i) >= N // 2 - 1 and len(set(i) | set(j)) == 2 * len(i)            # disjoint pairs
    assert all(nxt[a] == b and pl.file[a] == pl.file[b] for a, b in zip(i, j))
    assert np.all(blocks.group[i] == blocks.group[j])                             # inside the blocks
    e0, f, v, cnt, ss = blocks._pair_terms[0]
    K = basis.covariance_by_channel(np.array([1.0, 0.0, 0.0, 0.0]))[:N, :N] - basis._fixed_by_channel[:N, :N]
    W = basis.covariance_by_channel(np.array([0.0, 1.0, 0.0, 0.0]))[:N, :N] - basis._fixed_by_channel[:N, :N]
    np.testing.assert_allclose(f, K[i, i] + K[j, j] - 2 * K[i, j], rtol=1e-9)
    np.testing.assert_allclose(v, W[i, i] + W[j, j] - 2 * W[i, j], rtol=1e-9)
    np.testing.assert_allclose(ss, (e[j, 0] - e[i, 0]) ** 2)


def test_the_stored_sobol_draws_are_scipys():
    """`marginal_draws` reads a table so that a fit need not import scipy.stats (0.24 s): it must be exactly the
    scrambled Sobol points the docstring names, for every number of averaged terms."""
    from scipy.stats import qmc

    from gyroid.drift import MARGINAL_DRAWS, SOBOL_SEED, marginal_draws

    for d in (1, 2, 3, 4):
        np.testing.assert_array_equal(marginal_draws(d), qmc.Sobol(d, scramble=True, seed=SOBOL_SEED).random(MARGINAL_DRAWS))


def test_a_long_white_noise_log_keeps_its_plateau_covariance_as_blocks():
    """Above `DENSE_WHITENING_MAX` plateaus a block-diagonal plateau covariance (white noise and the inputs' share) is
    held as (N, 2, 2) blocks: memory O(N), where the dense (2N)² form took 0.85 GB on a 17 h staircase of 5 142
    plateaus and the fit of a 1 650-plateau ramp traced 283 MB (42 MB now). The fit's traced peak stays below one dense copy;
    the white share of the blocks is S/n_i; the estimate under the blocks is the one under the same matrix dense,
    and the REML value on both forms is the same number."""
    import tracemalloc

    from data_synth.chamber import Plan, chamber_log, polynomial_laws, ramp_programme
    from gyroid.drift import DENSE_WHITENING_MAX, dense, neg_reml
    from gyroid.fitting import fit, fit_turntable, times, whitener
    from gyroid.io import Log

    cols = chamber_log(polynomial_laws(), ramp_programme(-20.0, 60.0, rate_c_per_min=4.0, legs=2, soak_ends_s=300.0),
                       Plan(dwell_s=2.0), seed=12)
    log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "chamber")
    tracemalloc.start()
    try:
        res = fit(log, temperature_model="poly:3", fix={"k": 0.6}, latitude_deg=50.45, thermal_lag=0.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    pl, C = res.plateaus, res.plateau_cov
    N = len(pl)
    assert N > 2 * DENSE_WHITENING_MAX and C.shape == (N, 2, 2)
    assert peak < (2 * N) ** 2 * 8
    white = pl.pooled_covariance()[None] / pl.n[:, None, None]
    assert np.all(C[:, [0, 1], [0, 1]] >= white[:, [0, 1], [0, 1]] * (1 - 1e-12))
    np.testing.assert_allclose(C[:, 0, 1] - (pl.input_cov[:, 0, 1] if pl.input_cov is not None else 0.0),
                               white[:, 0, 1], rtol=1e-9, atol=1e-30)
    again = fit_turntable(pl, temperature_model=res.temperature_model, noise_cov=dense(C), fixed={"k": 0.6},
                          latitude_deg=50.45)
    blocks = fit_turntable(pl, temperature_model=res.temperature_model, noise_cov=C, fixed={"k": 0.6}, latitude_deg=50.45)
    np.testing.assert_allclose(blocks.coef, again.coef, rtol=1e-10, atol=1e-30)
    np.testing.assert_allclose(blocks.cov_free, again.cov_free, rtol=1e-8, atol=1e-300)
    e, J = np.ravel(res.residuals), res.solution.jacobian
    sub = slice(0, 2 * DENSE_WHITENING_MAX)          # the dense whitener of a part, against the blocks'
    np.testing.assert_allclose(times(whitener(C[:DENSE_WHITENING_MAX])[1], J[sub]),
                               whitener(dense(C)[sub, sub], dense=True)[1] @ J[sub], rtol=1e-9, atol=1e-9)
    assert neg_reml(C, e, J, with_quad=True) == pytest.approx(neg_reml(dense(C), e, J, with_quad=True), rel=1e-10)


def test_a_noise_estimate_that_does_not_converge_marks_the_fit(paper_plateaus, monkeypatch):
    """The REML scoring's own report is read: where it did not converge (here forced), the fit is not
    ``converged`` and says why, so the CLI exits 1 with the results marked (it was a field of fit.json that
    nothing read)."""
    from gyroid import drift as D
    from gyroid.fitting import fit_turntable

    assert fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45).converged
    real = D.scoring

    def stalled(*args, **kwargs):
        sig, value, report = real(*args, **kwargs)
        return sig, value, {**report, "converged": False}

    monkeypatch.setattr(D, "scoring", stalled)
    res = fit_turntable(paper_plateaus, {"k": 0.6}, latitude_deg=50.45)
    assert not res.converged and "noise model" in res.message

"""The closed-form covariance of interval means of a Gauss–Markov drift (`gyroid.drift`) against brute force.

Two independent computations of the same quantity:
- quadrature: the mean over a fine grid of both intervals of the kernel s² exp(−|t − t'|/τ);
- simulation: an exact AR(1) discretisation of the process, averaged over each interval, with the
  sample covariance over many realisations (checked within its sampling error).
"""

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

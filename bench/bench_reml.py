"""Benchmark: one evaluation of −log REML and its gradient, gyroid's numpy/LAPACK code (`drift.reml_scoring`,
which also gives the average information) against the same
function jitted in JAX with autodiff, on the paper log's noise model (issue 14 asks for a jitted REML step).

Run:  .venv/bin/python bench/bench_reml.py [--repeats 300]

The inputs are those of the first noise iteration of a real fit (`gyroid.drift.estimate_drift` is wrapped to
record its arguments): the 246 000-row paper log, 82 plateaus, a (164, 164) plateau covariance
C(h) = C₀ + Σ_k e^{2h_k} B_k over the four noise terms (flicker and walk on x and y). Both compute the value
and the gradient in h at the same point and must agree to 1e−8; medians over the repeats, one process, one
BLAS thread, with the ratio (numpy time / JAX time: above 1 means JAX is faster).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=300)
    a = ap.parse_args()

    from data_synth import load_device, turntable_log
    from gyroid import drift as D
    from gyroid import fitting as F
    from gyroid._jax import jax, jnp
    from gyroid._threads import one_blas_thread
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    pl = plateaus(Log.from_columns(turntable_log(load_device("paper"), seed=0), "paper"))
    seen = {}
    original = D.estimate_drift

    def record(pl_, S, e, J, start=None, basis=None, tests=True):
        seen.setdefault("args", (S, e, J, basis))
        return original(pl_, S, e, J, start=start, basis=basis, tests=tests)

    F.estimate_drift = record
    try:
        F.fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45)
    finally:
        F.estimate_drift = original
    S, e, J, basis = seen["args"]
    ev = e.ravel()
    drift = {k: v for k, v in zip(D.NOISE_KEYS, (1e-7, 1e-9, 1e-6, 1e-9))}
    h0 = np.log([drift[k] for k in D.NOISE_KEYS])

    N2 = len(ev)
    C0 = basis.covariance(None)
    Bs = []
    for c in (0, 1):
        for name in ("flicker", "walk"):
            B = np.zeros((N2, N2))
            B[c::2, c::2] = getattr(basis, name)
            Bs.append(B)
    Bs = np.stack(Bs)

    def nll(h, C0, Bs, J, e):
        C = C0 + jnp.tensordot(jnp.exp(2.0 * h), Bs, axes=1)
        L = jnp.linalg.cholesky(C)
        Ab = jax.scipy.linalg.solve_triangular(L, jnp.column_stack([J, e]), lower=True)
        A, b = Ab[:, :-1], Ab[:, -1]
        Lm = jnp.linalg.cholesky(A.T @ A)
        c = jax.scipy.linalg.solve_triangular(Lm, A.T @ b, lower=True)
        return jnp.sum(jnp.log(jnp.diag(L))) + jnp.sum(jnp.log(jnp.diag(Lm))) + 0.5 * (b @ b - c @ c)

    vg = jax.jit(jax.value_and_grad(nll))
    dev = [jax.device_put(x) for x in (C0, Bs, J, ev)]
    t = time.perf_counter()
    v_j, g_j = vg(jax.device_put(h0), *dev)
    g_j = np.asarray(g_j)
    compile_s = time.perf_counter() - t
    with one_blas_thread():
        sig = np.exp(2.0 * h0)
        v_n, g_s, _ = D.reml_scoring(basis, sig, ev, J)
        g_n = 2.0 * sig * g_s                  # the gradient in σ = e^{2h}, taken to h
        assert np.allclose(g_n, g_j, rtol=1e-8, atol=1e-8 * np.abs(g_n).max()), (g_n, g_j)
        assert abs(float(v_j) - v_n) < 1e-8 * abs(v_n)
        ts_n = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            D.reml_scoring(basis, sig, ev, J)
            ts_n.append(time.perf_counter() - t)
    ts_j = []
    for _ in range(a.repeats):
        t = time.perf_counter()
        np.asarray(vg(jax.device_put(h0), *dev)[1])
        ts_j.append(time.perf_counter() - t)
    n_ms, j_ms = 1e3 * statistics.median(ts_n), 1e3 * statistics.median(ts_j)
    print(f"plateau covariance {N2} x {N2}, {J.shape[1]} model columns; value and gradient agree")
    print(f"gyroid numpy/LAPACK reml_scoring (value, gradient, average information): {n_ms:.3f} ms (median of {a.repeats})")
    print(f"JAX jit(value_and_grad): {j_ms:.3f} ms (compile {compile_s:.2f} s)")
    print(f"ratio numpy / JAX: {n_ms / j_ms:.2f}")


if __name__ == "__main__":
    main()

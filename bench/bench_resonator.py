"""Benchmark of the resonator simulators: simulated seconds per wall-clock second, and the ratio to scipy.

Run:  .venv/bin/python bench/bench_resonator.py [--f-hz 4000] [--repeats 3]

The closed-loop differential mode (θ = 24°, Ω = 60 °/s) of a resonator at --f-hz (default 4 kHz, a
fused-silica cylinder), τ₁ = 0.5 s, τ₂ = 0.8 s, a 0.05 Hz split trimmed by the quadrature loops.
1. Full model (`gyroid.resonator.simulate`): RK4 in `lax.scan`, 64 steps per carrier period, jitted
   (compile time reported apart), over 0.2 s of simulated time (800 carrier periods).
2. Averaged model (`simulate_averaged`): RK4 at 1 ms over 100 s.
3. Baseline: `scipy.integrate.solve_ivp` (RK45, rtol 1e-8, atol 1e-10) on the same full right-hand
   side (the same JAX function, jitted, called from scipy), over the same span.
Medians over the repeats; the accuracy of each is its steady-state z against seed eq. (12) at the end
of a longer run of the averaged model.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--f-hz", type=float, default=4000.0)
    ap.add_argument("--span-s", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    from scipy.integrate import solve_ivp

    from gyroid import resonator as R
    from gyroid._jax import jax, jnp

    r = R.Resonator(f_hz=a.f_hz, df_hz=0.05, theta_omega_deg=-15.0, tau1_s=0.5, tau2_s=0.8, theta_tau_deg=20.0,
                    k=0.6, p_x=1.3, p_y=0.9)
    loops = R.default_loops(r)
    th, rate = 24.0, 60.0
    print(f"machine: {platform.machine()}, Python {platform.python_version()}, f = {a.f_hz:g} Hz")

    full = jax.jit(lambda: R.simulate(r, loops, "differential", th, rate, a.span_s, record_every=64)[1][-1])
    t0 = time.perf_counter()
    full().block_until_ready()
    compile_full = time.perf_counter() - t0
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        s_full = full().block_until_ready()
        times.append(time.perf_counter() - t0)
    t_full = statistics.median(times)

    span_avg = 100.0
    avg = jax.jit(lambda: R.simulate_averaged(r, loops, "differential", th, rate, span_avg)[1][-1])
    t0 = time.perf_counter()
    avg().block_until_ready()
    compile_avg = time.perf_counter() - t0
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        s_avg = avg().block_until_ready()
        times.append(time.perf_counter() - t0)
    t_avg = statistics.median(times)

    rhs = jax.jit(lambda t, s: R._rhs("differential", r, loops, th, rate, t, s))
    w = 2 * np.pi * a.f_hz
    c2, s2 = np.cos(2 * th * np.pi / 180), np.sin(2 * th * np.pi / 180)
    m0 = [loops.a * c2, 0.0, loops.a * s2, 0.0]
    s0 = np.r_[0.0, 0.0, w * loops.a * c2 / r.p_x, w * loops.a * s2 / r.p_y, m0, m0, np.zeros(4)]
    rhs(0.0, jnp.asarray(s0)).block_until_ready()
    f = lambda t, s: np.asarray(rhs(t, jnp.asarray(s)))  # noqa: E731
    times, nfev = [], 0
    for _ in range(max(1, a.repeats - 1)):
        t0 = time.perf_counter()
        sol = solve_ivp(f, (0.0, a.span_s), s0, method="RK45", rtol=1e-8, atol=1e-10)
        times.append(time.perf_counter() - t0)
        nfev = sol.nfev
    t_ivp = statistics.median(times)

    ref = np.asarray(R.differential_outputs(r, loops, th, s_avg))
    z_full = np.asarray(R.differential_outputs(r, loops, th, s_full))
    z_ivp = np.asarray(R.differential_outputs(r, loops, th, jnp.asarray(sol.y[:, -1])))
    print(f"full model (JAX RK4, 64 steps/period): {a.span_s:g} s simulated in {t_full:.3f} s -> "
          f"{a.span_s / t_full:.3g} sim-s per wall-s (compile {compile_full:.2f} s)")
    print(f"averaged model (JAX RK4, 1 ms): {span_avg:g} s simulated in {t_avg:.3f} s -> "
          f"{span_avg / t_avg:.3g} sim-s per wall-s (compile {compile_avg:.2f} s)")
    print(f"scipy solve_ivp RK45 on the same full RHS: {a.span_s:g} s in {t_ivp:.3f} s ({nfev} evaluations) -> "
          f"{a.span_s / t_ivp:.3g} sim-s per wall-s")
    print(f"ratio full JAX / solve_ivp (sim-s per wall-s): {t_ivp / t_full:.1f}; averaged / full: "
          f"{(span_avg / t_avg) / (a.span_s / t_full):.3g}")
    print(f"z after {a.span_s:g} s: full {z_full}, solve_ivp {z_ivp}; averaged after {span_avg:g} s (steady) {ref}")


if __name__ == "__main__":
    main()

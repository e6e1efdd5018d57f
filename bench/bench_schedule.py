"""Benchmark of `gyroid schedule`'s solver against scipy's SLSQP on the same problem, measured in the same run.

Run:  .venv/bin/python bench/bench_schedule.py [--repeats 5]

Problem: the paper preset's true temperature laws over a 4 h sinusoidal profile (25 ± 40 °C), all four
budget terms on (disturbance 1 °/s), slew limit 5e-4 °/s (binding), θ in [2°, 43°].
1. gyroid (casadi Opti + IPOPT, exact derivatives, warm-started from the pointwise optimum, the
   warm start included in the time) at N = 10 000 points: the issue asks for ≤ 5 s.
2. Same problem at N = 100, 300, 1000: gyroid against `scipy.optimize.minimize(method="SLSQP")` given the exact
   objective gradient (from casadi) and the linear slew constraints with their Jacobian, from the same
   warm start. SLSQP is dense (O(N³) per iteration); at N = 10 000 it does not finish in useful time.
Medians over the repeats, with ratios (SLSQP time / gyroid time) and both objectives.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time

import numpy as np


def problem(n):
    from data_synth import load_device
    from data_synth.thermal import params_at
    from data_synth.turntable import noise_output_units
    from gyroid import schedule as S
    from gyroid.noisemodel import ChannelNoise

    dev = load_device("paper")
    t = np.linspace(0.0, 4 * 3600.0, n)
    T = 25.0 + 40.0 * np.sin(2 * np.pi * t / t[-1])
    p = params_at(dev, T)
    d = math.pi / 180
    qs = np.array([p["k"] * p["D_x"] * d, p["k"] * p["D_y"] * d, p["D_x"] * p["d_xx"], p["D_y"] * p["d_yy"],
                   p["D_x"] * p["d_xy"], p["D_y"] * p["d_xy"]])
    sx, sy = noise_output_units(dev)
    return t, qs, S.Weights(1.0, 1.0, 1.0, 1e-6), ChannelNoise(sx, sy, dev.noise["rho"], 500.0)


def slsqp(t, qs, w, nz, dist, slew, bounds):
    import casadi as ca
    from scipy.optimize import minimize

    from gyroid import schedule as S
    from gyroid.noisemodel import ChannelNoise

    n = len(t)
    x = ca.MX.sym("x", n)
    span = t[-1] - t[0]
    f = ca.dot(ca.DM(S.trapezoid(t) / span), S.pointwise([ca.DM(q) for q in qs], x, w, nz, dist))
    f = f + w.slew / span * ca.sum1((x[1:] - x[:-1]) ** 2 / ca.DM(np.diff(t)))
    fg = ca.Function("fg", [x], [f, ca.gradient(f, x)])
    D = np.diff(np.eye(n), axis=0)
    lim = slew * np.diff(t)
    cons = [{"type": "ineq", "fun": lambda v: lim - D @ v, "jac": lambda v: -D},
            {"type": "ineq", "fun": lambda v: lim + D @ v, "jac": lambda v: D}]
    x0 = S.clamp_to_slew(S.pointwise_optimum(qs[None], bounds, w, nz, dist), t, slew)

    def fun(v):
        a, g = fg(v)
        return float(a), np.asarray(g).ravel()

    r = minimize(fun, x0, jac=True, method="SLSQP", bounds=[bounds] * n, constraints=cons,
                 options={"ftol": 1e-14, "maxiter": 1000})
    return r, S.objective_value(r.x, t, qs[None], w, nz, dist)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    from gyroid import schedule as S
    from gyroid.noisemodel import ChannelNoise

    dist, slew, bounds = 1.0, 5e-4, (2.0, 43.0)
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    rows = []
    for n in (10_000, 100, 300, 1000):
        t, qs, w, nz = problem(n)
        times, res = [], None
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            res = S.solve(t, qs, w, nz, dist, slew, bounds)
            times.append(time.perf_counter() - t0)
        g_t = statistics.median(times)
        line = (f"N = {n:6d}: gyroid {g_t:.3f} s ({res['status']}, {res['iterations']} it, objective "
                f"{res['objective']:.10g})")
        if n <= 1000:
            st = []
            for _ in range(max(1, a.repeats // 2)):
                t0 = time.perf_counter()
                r, obj = slsqp(t, qs, w, nz, dist, slew, bounds)
                st.append(time.perf_counter() - t0)
            s_t = statistics.median(st)
            line += f"; SLSQP {s_t:.3f} s ({r.message}, {r.nit} it, objective {obj:.10g}); ratio {s_t / g_t:.1f}"
        print(line, flush=True)
        rows.append(line)


if __name__ == "__main__":
    main()

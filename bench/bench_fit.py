"""Benchmark of `gyroid fit` against scipy.optimize.least_squares, measured in the same run.

Run:  .venv/bin/python bench/bench_fit.py [--repeats 5]

1. Cold CLI: `gyroid fit` on the 246k-row paper log in a fresh process with the JAX compile cache
   off (import, CSV read, compile and plots included). Issue 2 asks for <= 15 s. Then the same with the
   persistent compile cache filled by one earlier run (issue 14 asks <= 5 s).
2. Same residuals: the whitened plateau-mean residuals that gyroid minimises, solved warm by
   optimistix Dogleg (jitted, the solver gyroid uses) and by scipy `least_squares(method="lm")` on a numpy version of the same
   residual function, from the same start.
3. Same model, naive data: scipy `least_squares` on the 205k sample-level residuals (what one would
   write without sufficient statistics) against gyroid's whole warm in-process fit.
Medians over the repeats are printed, with ratios (baseline time / gyroid time).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    from scipy.optimize import least_squares

    from data_synth import load_device, turntable_log
    from gyroid import fitting as F
    from gyroid.drift import plateau_covariance
    from gyroid.io import csv_text, read_log
    from gyroid.reduction import plateaus

    tmp = Path(tempfile.mkdtemp())
    log_path = tmp / "paper.csv"
    log_path.write_text(csv_text(turntable_log(load_device("paper"), seed=0)))
    gyroid_exe = str(Path(sys.executable).with_name("gyroid"))

    env = dict(os.environ, GYROID_JAX_CACHE="off")
    cold = []
    for i in range(a.repeats):
        t = time.perf_counter()
        subprocess.run([gyroid_exe, "fit", str(log_path), "--out", str(tmp / f"fit{i}"), "--latitude-deg", "50.45",
                        "--fix", "k=0.6", "--quiet"], check=True, env=env, stdout=subprocess.DEVNULL)
        cold.append(time.perf_counter() - t)
    cold_med = statistics.median(cold)
    # the same fresh processes with the persistent compile cache filled by one earlier run (what a user's
    # second `gyroid fit` on any log of the same plan size pays)
    env_cache = dict(os.environ, GYROID_JAX_CACHE=str(tmp / "jax-cache"))
    cached = []
    for i in range(a.repeats + 1):
        t = time.perf_counter()
        subprocess.run([gyroid_exe, "fit", str(log_path), "--out", str(tmp / f"fitc{i}"), "--latitude-deg", "50.45",
                        "--fix", "k=0.6", "--quiet"], check=True, env=env_cache, stdout=subprocess.DEVNULL)
        cached.append(time.perf_counter() - t)
    cached_med = statistics.median(cached[1:])

    log = read_log(log_path)
    pl = plateaus(log)
    omega_e = 0.0041780741 * np.sin(np.radians(50.45))
    rate = pl.table_rate_dps + omega_e
    spec = F.Spec.from_dict({"k": 0.6})
    fi = spec.free_index
    p0 = F.params_from_products(F.linear_products(pl, rate), spec)
    scale = F._scales(p0, fi)
    fixed = np.asarray(p0, dtype=float)
    y0 = fixed[list(fi)] / scale
    w = np.linalg.inv(np.linalg.cholesky(plateau_covariance(pl, pl.pooled_covariance(), None)))
    import jax.numpy as jnp

    # the constant temperature model: one basis function, no penalty rows
    args = (jnp.asarray(scale), jnp.asarray(fixed), jnp.ones((len(pl), 1)), jnp.asarray(pl.theta_deg),
            jnp.asarray(rate), jnp.asarray(pl.mean), jnp.asarray(w), jnp.zeros((0, len(fi))),
            jnp.zeros((len(pl), 0)))      # no scale-factor terms

    def optx_run():
        F._solve(jnp.asarray(y0), *args, free_index=fi, max_steps=200)[0].block_until_ready()

    optx_run()

    s2, c2 = np.sin(np.radians(2 * pl.theta_deg)), np.cos(np.radians(2 * pl.theta_deg))
    deg = np.pi / 180

    def np_means(y, s2, c2, rate):
        p = fixed.copy()
        p[list(fi)] = y * scale
        k, dx, dy, dxx, dyy, dxy = p
        zx = -2 * k * dy * deg * s2 * rate + dx * dxx * c2 + dy * dxy * s2
        zy = 2 * k * dx * deg * c2 * rate + dy * dyy * s2 + dx * dxy * c2
        return zx, zy

    def np_resid(y):
        zx, zy = np_means(y, s2, c2, rate)
        return w @ (pl.mean - np.stack([zx, zy], axis=1)).ravel()

    def scipy_run():
        least_squares(np_resid, y0, method="lm", xtol=1e-12, ftol=1e-12)

    t_optx = median_time(optx_run, 20)
    t_scipy = median_time(scipy_run, 20)

    keep = np.zeros(len(log), dtype=bool)
    t = log["time_s"]
    change = np.r_[True, (np.diff(log["theta_deg"]) != 0) | (np.diff(log["table_rate_dps"]) != 0)]
    start_t = np.maximum.accumulate(np.where(change, t, -np.inf))
    keep = t >= start_t + 1.0
    ss2, sc2 = np.sin(np.radians(2 * log["theta_deg"][keep])), np.cos(np.radians(2 * log["theta_deg"][keep]))
    srate = log["table_rate_dps"][keep] + omega_e
    zx_obs, zy_obs = log["z_x"][keep], log["z_y"][keep]
    sx, sy = np.sqrt(np.diag(pl.pooled_covariance()))

    def sample_resid(y):
        zx, zy = np_means(y, ss2, sc2, srate)
        return np.concatenate([(zx_obs - zx) / sx, (zy_obs - zy) / sy])

    def scipy_samples():
        least_squares(sample_resid, y0, method="lm", xtol=1e-12, ftol=1e-12)

    def gyroid_warm():
        F.fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45)

    gyroid_warm()
    t_samples = median_time(scipy_samples, a.repeats)
    t_gyroid = median_time(gyroid_warm, a.repeats)
    t_gyroid_white = median_time(lambda: F.fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45, excess_noise=False),
                                 a.repeats)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"log: {len(log)} rows, {len(pl)} plateaus, {int(keep.sum())} samples after settling")
    print(f"1. cold `gyroid fit` (compile cache off), median of {a.repeats}: {cold_med:.2f} s  (limit 15 s); "
          f"fresh process with the compile cache filled: {cached_med:.2f} s (issue 14 asks <= 5 s)")
    print(f"2. same plateau residuals, warm: optimistix Dogleg {t_optx * 1e3:.2f} ms, scipy least_squares(lm) "
          f"{t_scipy * 1e3:.2f} ms -> ratio scipy/optimistix = {t_scipy / t_optx:.2f}")
    print(f"3. scipy least_squares on {2 * int(keep.sum())} sample residuals: {t_samples:.3f} s; gyroid warm fit "
          f"(white noise model) {t_gyroid_white:.3f} s -> ratio {t_samples / t_gyroid_white:.1f}; "
          f"gyroid warm fit with REML drift model {t_gyroid:.3f} s -> ratio {t_samples / t_gyroid:.1f}")


if __name__ == "__main__":
    main()

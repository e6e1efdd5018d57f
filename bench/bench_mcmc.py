"""Benchmark: wall time to an ESS of 1000 for every sampled parameter, `gyroid mcmc` against plain emcee.

Run:  .venv/bin/python bench/bench_mcmc.py [--baseline-steps 300] [--full-baseline]

gyroid: the `gyroid mcmc` CLI in a fresh process with the JAX compile cache off (import, CSV read,
least-squares fit, compile, sampling, summaries; plots off) on the 246k-row paper-preset log,
with a 5 % prior on k so that all six parameters are sampled. The step count is raised until the
smallest ESS of the six parameters in posterior.json is >= 1000.

Baseline, "the way most users run emcee": a numpy log-posterior over the raw 205k samples
(white noise, per-channel σ), called once per walker (vectorize=False), same coordinates, priors,
walkers and start. Its time per step is measured over --baseline-steps steps; its time to
ESS 1000 is that times the steps gyroid needed (the same sampler on the same posterior shape has
the same autocorrelation time). --full-baseline runs it all the way instead.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline-steps", type=int, default=300)
    ap.add_argument("--full-baseline", action="store_true")
    a = ap.parse_args()
    import emcee

    from data_synth import load_device, turntable_log
    from gyroid import mcmc
    from gyroid.constants import earth_rate_dps
    from gyroid.fitting import fit_turntable
    from gyroid.io import csv_text, read_log
    from gyroid.reduction import plateaus
    from gyroid.priors import Prior, prior_tree

    tmp = Path(tempfile.mkdtemp())
    log_path = tmp / "paper.csv"
    log_path.write_text(csv_text(turntable_log(load_device("paper"), seed=0)))
    exe = str(Path(sys.executable).with_name("gyroid"))
    env = dict(os.environ, GYROID_JAX_CACHE="off")
    for steps in (3000, 4500, 6000, 9000):
        t = time.perf_counter()
        subprocess.run([exe, "mcmc", str(log_path), "--out", str(tmp / "post"), "--latitude-deg", "50.45",
                        "--prior", "k=normal(0.6,0.03)", "--steps", str(steps), "--no-plots", "--quiet"],
                       check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t
        doc = json.loads((tmp / "post" / "posterior.json").read_text())
        ess = {k: v["ess"] for k, v in doc["parameters"].items()}
        if min(ess.values()) >= 1000:
            break
    tau_max = max(v["tau"] for v in doc["parameters"].values())

    # baseline: per-walker numpy log posterior over the raw samples
    log = read_log(log_path)
    pl = plateaus(log)
    t_ = log["time_s"]
    change = np.r_[True, (np.diff(log["theta_deg"]) != 0) | (np.diff(log["table_rate_dps"]) != 0)]
    keep = t_ >= np.maximum.accumulate(np.where(change, t_, -np.inf)) + 1.0
    s2 = np.sin(np.radians(2 * log["theta_deg"][keep]))
    c2 = np.cos(np.radians(2 * log["theta_deg"][keep]))
    w = np.radians(log["table_rate_dps"][keep] + earth_rate_dps(50.45))
    zx, zy = log["z_x"][keep], log["z_y"][keep]
    sx, sy = np.sqrt(np.diag(pl.pooled_covariance()))

    def numpy_logp(u):
        k, a, b, p, q, r = u
        if k <= 0:
            return -np.inf
        # u = (k, kD_x, kD_y, D_x d_xx, D_y d_yy, D_x d_xy) in SI; D_y d_xy = u5 u2 / u1
        mx = -2 * b * s2 * w + p * c2 + (r * b / a) * s2
        my = 2 * a * c2 * w + q * s2 + r * c2
        lp = -0.5 * (((zx - mx) / sx) ** 2).sum() - 0.5 * (((zy - my) / sy) ** 2).sum()
        return lp - 0.5 * ((k - 0.6) / 0.03) ** 2 + np.log(k / (a * a * b))  # prior and Jacobian

    fit = fit_turntable(pl, None, latitude_deg=50.45)
    tree = prior_tree({"k": Prior("normal", 0.6, 0.03)})
    _, names, tree_, sampled = mcmc.make_log_posterior(pl, fit, tree)
    x0 = mcmc.initial_walkers(fit, tree_, sampled, 32, np.random.default_rng(0))
    sampler = emcee.EnsembleSampler(32, 6, numpy_logp)
    n_base = doc["sampler"]["steps"] if a.full_baseline else a.baseline_steps
    t = time.perf_counter()
    sampler.run_mcmc(x0, n_base, progress=False)
    per_step = (time.perf_counter() - t) / n_base
    base_to_ess = per_step * doc["sampler"]["steps"]

    print(f"machine: {os.cpu_count()} cores; log {len(log)} rows, {len(pl)} plateaus")
    print(f"gyroid mcmc (cold CLI, compile cache off): {doc['sampler']['steps']} steps x 32 walkers, wall {wall:.1f} s, "
          f"min ESS over the six parameters {min(ess.values()):.0f}, max tau {tau_max:.1f} (limit 60 s)")
    print(f"  of which sampling {doc['sampler']['timings_s']['sampling']:.2f} s, "
          f"setup incl. compile {doc['sampler']['timings_s']['setup_incl_compile']:.2f} s")
    print(f"baseline numpy per-walker logp on {2 * int(keep.sum())} sample residuals: {per_step * 1e3:.1f} ms/step "
          f"(measured over {n_base} steps) -> {base_to_ess:.0f} s for the same {doc['sampler']['steps']} steps")
    print(f"ratio baseline / gyroid (time to ESS 1000, gyroid wall incl. start-up) = {base_to_ess / wall:.1f}")


if __name__ == "__main__":
    main()

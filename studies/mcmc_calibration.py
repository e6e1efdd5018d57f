"""Study: are gyroid's posteriors calibrated, and how wide are they against the Cramér–Rao bound?

Run:
    .venv/bin/python studies/mcmc_calibration.py --out studies/out/mcmc_calibration            # full (≥ 200 replicates)
    .venv/bin/python studies/mcmc_calibration.py --quick --out /tmp/mcmc_quick                 # CI-sized

Parts (issue 4):
1. Coverage. Replicate logs of the paper preset (θ from 0 to 180° in 4.5° steps, ±60 °/s, 6 s plateaus;
   100 Hz instead of 500 Hz to save time, white correlated noise of seed Fig. 5, Earth rate, settling).
   Each is fitted by least squares (k fixed to 0.6, the gauge) and sampled by `gyroid.mcmc`;
   the 68 % (16–84 %) and 95 % (2.5–97.5 %) credible intervals of θ_B, θ_MK and the six products
   are checked against the truth.
2. Width. Posterior σ against the least-squares standard error and against the Cramér–Rao bound,
   from the Fisher information of the same model at the truth (JAX Hessian of the negative log
   likelihood, white noise with the generator's σ and ρ).
3. The gauge ridge when k has a 5 % prior: k's posterior is its prior, D_x spreads with it.
4. Plans: the paper's 41-angle 4.5° plan against a 0/45° plan with the same total table time
   (4 plateaus of 123 s) and against a short 0/45° plan (4 plateaus of 6 s).
Writes summary.md and PNG figures in --out.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

QUANTITIES = ("theta_b_deg", "theta_mk_deg", "k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy")


def as_plateaus(cols):
    from gyroid.io import Log
    from gyroid.reduction import plateaus

    return plateaus(Log.from_columns(cols, "synthetic"))


def truth_values(device):
    from gyroid.model import derived, products
    from gyroid.params import Params

    q = products(Params(**device.params))
    d = derived(q)
    out = {k: float(v) for k, v in zip(q._fields, q)}
    out.update({k: float(d[k]) for k in ("theta_b_deg", "theta_mk_deg")})
    return out


def cramer_rao(pl, device, latitude_deg):
    """CRB standard deviations of QUANTITIES at the truth (k fixed), from the JAX Hessian of −log L."""
    import jax
    import jax.numpy as jnp

    from data_synth.turntable import noise_output_units
    from gyroid.constants import earth_rate_dps
    from gyroid.drift import plateau_covariance
    from gyroid.fitting import whitened_residuals
    from gyroid.model import derived, products
    from gyroid.params import Params

    sx, sy = noise_output_units(device)
    rho = device.noise["rho"]
    S = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    w = jnp.asarray(np.linalg.inv(np.linalg.cholesky(plateau_covariance(pl, S, None))))
    p_true = jnp.asarray([device.params[n] for n in Params._fields])
    rate = jnp.asarray(pl.table_rate_dps + earth_rate_dps(latitude_deg))
    theta = jnp.asarray(pl.theta_deg)
    from gyroid.fitting import _means

    expected = _means(p_true, theta, rate)  # noise-free plateau means: Fisher information at the truth

    def full(y):
        return p_true.at[1:].set(y)

    def nll(y):
        r = whitened_residuals(full(y), theta, rate, expected, w)
        return 0.5 * r @ r

    def quantities(y):
        q = products(Params(*full(y)))
        d = derived(q)
        vals = dict(zip(q._fields, q)) | {k: d[k] for k in ("theta_b_deg", "theta_mk_deg")}
        return jnp.stack([vals[k] for k in QUANTITIES])

    y0 = p_true[1:]
    cov = np.linalg.inv(np.asarray(jax.hessian(nll)(y0)))
    g = np.asarray(jax.jacfwd(quantities)(y0))
    return dict(zip(QUANTITIES, np.sqrt(np.diag(g @ cov @ g.T))))


def replicate(device, seed, steps, walkers, sample_rate_hz, latitude_deg):
    from data_synth import turntable_log
    from gyroid import mcmc
    from gyroid.fitting import fit_turntable
    from gyroid.priors import prior_tree

    pl = as_plateaus(turntable_log(device, seed=seed, sample_rate_hz=sample_rate_hz))
    fit = fit_turntable(pl, {"k": 0.6}, latitude_deg=latitude_deg)
    post = mcmc.summarize(mcmc.sample(pl, fit, prior_tree({}, {"k": 0.6}), n_walkers=walkers, n_steps=steps,
                                      seed=seed))
    lsq = dict(zip(fit.products._fields, fit.product_stderr)) | {k: fit.derived_stderr[k]
                                                                    for k in ("theta_b_deg", "theta_mk_deg")}
    out = {}
    for k in QUANTITIES:
        s = post.samples[k]
        q = np.percentile(s, [2.5, 16, 84, 97.5])
        out[k] = {"q": q, "sd": s.std(ddof=1), "lsq": lsq[k], "median": np.median(s), "ess": post.ess[k]}
    return pl, out, post


def plan_widths(device, plan, seed, sample_rate_hz, latitude_deg, steps, walkers):
    from data_synth import turntable_log
    from gyroid import mcmc
    from gyroid.fitting import fit_turntable
    from gyroid.priors import prior_tree

    pl = as_plateaus(turntable_log(device, seed=seed, plan=plan, sample_rate_hz=sample_rate_hz))
    fit = fit_turntable(pl, {"k": 0.6}, latitude_deg=latitude_deg)
    post = mcmc.summarize(mcmc.sample(pl, fit, prior_tree({}, {"k": 0.6}), n_walkers=walkers, n_steps=steps,
                                      seed=seed))
    return {k: float(post.samples[k].std(ddof=1)) for k in QUANTITIES}, sum(d for _, _, d in plan)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/mcmc_calibration")
    ap.add_argument("--quick", action="store_true", help="8 replicates, short chains (CI)")
    ap.add_argument("--replicates", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--walkers", type=int, default=32)
    ap.add_argument("--sample-rate-hz", type=float, default=100.0)
    ap.add_argument("--first-seed", type=int, default=10_000, help="seed of the first replicate (then +1 each)")
    a = ap.parse_args()
    n_rep = a.replicates or (8 if a.quick else 200)
    steps = a.steps or (800 if a.quick else 3000)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from data_synth import load_device, paper_plan
    from gyroid import mcmc
    from gyroid.fitting import fit_turntable
    from gyroid.priors import Prior, prior_tree

    device = load_device("paper")
    lat = device.site["latitude_deg"]
    truth = truth_values(device)
    t0 = time.perf_counter()
    cover68 = {k: [] for k in QUANTITIES}
    cover95 = {k: [] for k in QUANTITIES}
    sd_over_lsq = {k: [] for k in QUANTITIES}
    sd_over_crb = {k: [] for k in QUANTITIES}
    crb = None
    for i in range(n_rep):
        pl, rep, _ = replicate(device, a.first_seed + i, steps, a.walkers, a.sample_rate_hz, lat)
        if crb is None:
            crb = cramer_rao(pl, device, lat)
        for k in QUANTITIES:
            q, t = rep[k]["q"], truth[k]
            cover68[k].append(q[1] <= t <= q[2])
            cover95[k].append(q[0] <= t <= q[3])
            sd_over_lsq[k].append(rep[k]["sd"] / rep[k]["lsq"])
            sd_over_crb[k].append(rep[k]["sd"] / crb[k])
        if (i + 1) % 10 == 0 or i + 1 == n_rep:
            print(f"  replicate {i + 1}/{n_rep} ({time.perf_counter() - t0:.0f} s)", flush=True)

    # 3. gauge ridge with a 5 % prior on k
    pl = as_plateaus(__import__("data_synth").turntable_log(device, seed=1, sample_rate_hz=a.sample_rate_hz))
    fit = fit_turntable(pl, None, latitude_deg=lat)
    ridge = mcmc.summarize(mcmc.sample(pl, fit, prior_tree({"k": Prior("normal", 0.6, 0.03)}), n_walkers=a.walkers,
                                       n_steps=steps, seed=1))
    k_s, dx_s = ridge.samples["k"], ridge.samples["D_x"]

    # 4. plans at equal and at short table time
    full_plan = paper_plan(device.plan)
    total = sum(d for _, _, d in full_plan)
    two_equal = [(th, r, total / 4) for th in (0.0, 45.0) for r in (60.0, -60.0)]
    two_short = [(th, r, 6.0) for th in (0.0, 45.0) for r in (60.0, -60.0)]
    widths = {name: plan_widths(device, plan, 77, a.sample_rate_hz, lat, steps, a.walkers)
              for name, plan in (("paper 4.5° plan (41 angles × ±60 °/s × 6 s)", full_plan),
                                 ("0/45° plan, same table time", two_equal), ("0/45° plan, 4 × 6 s", two_short))}

    # figures
    fig, ax = plt.subplots(figsize=(8, 3.5))
    x = np.arange(len(QUANTITIES))
    ax.bar(x - 0.2, [np.mean(cover68[k]) for k in QUANTITIES], 0.4, label="68 % interval")
    ax.bar(x + 0.2, [np.mean(cover95[k]) for k in QUANTITIES], 0.4, label="95 % interval")
    for lvl in (0.68, 0.95):
        ax.axhline(lvl, color="0.3", ls="--", lw=0.8)
    ax.set_xticks(x, QUANTITIES, rotation=30, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("coverage")
    ax.set_title(f"credible-interval coverage over {n_rep} replicates")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "coverage.png", dpi=110)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(k_s, dx_s, ".", ms=1, alpha=0.3)
    ax.set_xlabel("k")
    ax.set_ylabel("D_x [output/(rad/s)]")
    ax.set_title("gauge ridge: k ~ N(0.6, 0.03)")
    fig.tight_layout()
    fig.savefig(out / "gauge_ridge.png", dpi=110)

    def pct(v):
        return f"{100 * np.mean(v):.1f} %"

    lines = ["# MCMC calibration study", "",
             f"{n_rep} replicates of the paper preset at {a.sample_rate_hz:g} Hz (seeds {a.first_seed}.."
             f"{a.first_seed + n_rep - 1}); emcee {a.walkers} walkers × "
             f"{steps} steps each, k fixed to 0.6 (gauge); {time.perf_counter() - t0:.0f} s in all."
             + (" **Quick mode**: too few replicates for the coverage targets." if a.quick else ""), "",
             "| quantity | 68 % coverage | 95 % coverage | σ_post / σ_LSQ (median) | σ_post / CRB (median) |",
             "| --- | --- | --- | --- | --- |"]
    for k in QUANTITIES:
        lines.append(f"| {k} | {pct(cover68[k])} | {pct(cover95[k])} | {np.median(sd_over_lsq[k]):.3f} | "
                     f"{np.median(sd_over_crb[k]):.3f} |")
    all68 = np.concatenate([cover68[k] for k in QUANTITIES])
    all95 = np.concatenate([cover95[k] for k in QUANTITIES])
    lines += ["", f"Pooled over the quantities: 68 % intervals cover {pct(all68)}, 95 % intervals cover {pct(all95)}; "
              f"max median σ_post/CRB = {max(np.median(v) for v in sd_over_crb.values()):.3f}.",
              "(Targets: 63–73 %, 92–98 %, ≤ 1.1. With n replicates a coverage fraction has a binomial "
              f"standard error of about {100 * math.sqrt(0.95 * 0.05 / n_rep):.1f} % at 95 %.)", "",
              "## Gauge ridge (k ~ N(0.6, 0.03))", "",
              f"Posterior k: mean {k_s.mean():.4f}, sd {k_s.std():.4f} (the prior: 0.6, 0.03). "
              f"D_x: relative sd {dx_s.std() / dx_s.mean():.4f}; corr(k, D_x) = {np.corrcoef(k_s, dx_s)[0, 1]:.4f}; "
              f"relative sd of k·D_x {np.std(k_s * dx_s) / np.mean(k_s * dx_s):.2e}. The data fix the products; the "
              "absolute parameters are only as good as the prior on k. See gauge_ridge.png.", "",
              "## Test plans (posterior σ)", "",
              "| plan | table time [s] | " + " | ".join(QUANTITIES) + " |",
              "| --- | --- | " + " | ".join("---" for _ in QUANTITIES) + " |"]
    for name, (w, tt) in widths.items():
        lines.append(f"| {name} | {tt:.0f} | " + " | ".join(f"{w[k]:.3g}" for k in QUANTITIES) + " |")
    lines += ["", "Figures: coverage.png, gauge_ridge.png."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Coverage of `gyroid.fit` on logs with realistic departures, from the independent generator.

For every case, `--seeds` logs of `data_synth.realistic` (an implementation of the physics apart from
gyroid's code) are fitted with the defaults of ``gyroid fit`` (latitude given, nothing else), and
for each product and derived angle z = (estimate − truth)/stderr is collected. A case is honest when
the spread of z is 0.85–1.2 and |mean z| < 0.3 for every quantity; otherwise it must be flagged by a
failed adequacy check. The table reports, per case: the worst z spread and mean, the fraction of
logs with a failed check (and which), and the verdict.

    python studies/fit_coverage.py --out studies/results/fit_coverage --seeds 50
    python studies/fit_coverage.py --out /tmp/cov --quick            # 6 seeds, for the tests
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

QUANTITIES = ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy", "theta_mk_deg", "theta_b_deg")


def cases():
    from data_synth.realistic import Noise, ScaleFactor, Settling

    four = (10.0, -10.0, 30.0, -30.0, 60.0, -60.0, 100.0, -100.0)
    return {
        "ideal": {},
        "settling 0.05 s": {"settling": Settling(0.05)},
        "settling 0.5 s": {"settling": Settling(0.5)},
        "settling 0.05 s, trimmed 0.5 s": {"settling": Settling(0.05), "trim_s": 0.5},
        "random walk": {"noise": Noise(rw_x=3e-6, rw_y=3e-6)},
        "flicker": {"noise": Noise(flicker_x=1.5e-5, flicker_y=1.5e-5)},
        "flicker + random walk": {"noise": Noise(flicker_x=1e-5, flicker_y=1e-5, rw_x=2e-6, rw_y=2e-6)},
        "SF nonlinearity, 1 magnitude": {"sf": ScaleFactor(quadratic=1e-3)},
        "SF nonlinearity, 4 magnitudes": {"sf": ScaleFactor(quadratic=1e-3), "rates_dps": four},
        "settling 0.01 s": {"settling": Settling(0.01)},
        "settling 1 s": {"settling": Settling(1.0)},
        "settling 1 s, second order": {"settling": Settling(1.0, order=2)},
        "settling 1 s, trimmed 2 s": {"settling": Settling(1.0), "trim_s": 2.0},
        "settling 0.5 s, second order": {"settling": Settling(0.5, order=2)},
        "settling 0.2 s, second order": {"settling": Settling(0.2, order=2)},
        "settling 0.2 s, trimmed 2 s": {"settling": Settling(0.2), "trim_s": 2.0},
        "settling 1 s, loop started from rest": {"settling": Settling(1.0, from_rest=True)},
        "5 Hz ringing loop (zeta 0.3, 0.1 s)": {"settling": Settling(0.1, order=2, zeta=0.3)},
        "0.5 Hz ringing loop (zeta 0.3, 1 s)": {"settling": Settling(1.0, order=2, zeta=1 / math.sqrt(1 + math.pi**2))},
        "SF cubic + asymmetry, 4 magnitudes": {"sf": ScaleFactor(cubic=5e-4, asymmetry=2e-4), "rates_dps": four},
        "random walk + settling 0.1 s": {"noise": Noise(rw_x=3e-6, rw_y=3e-6), "settling": Settling(0.1)},
        "weak random walk (1e-6)": {"noise": Noise(rw_x=1e-6, rw_y=1e-6)},
        "random walk in x only": {"noise": Noise(rw_x=3e-6)},
        "table rate sign reversed": {"sign": -1},
        "channels swapped": {"swap_channels": True},
    }


def true_covariance(kw: dict, pl):
    """The plateau means' covariance under the generator's true noise parameters (white S, flicker floors,
    random walks), in gyroid's noise model: the yardstick for how far the seeds alone move a z spread."""
    from data_synth.realistic import Noise
    from gyroid.drift import NoiseBasis

    nz = kw.get("noise", Noise())
    sxy = nz.rho * nz.sigma_x * nz.sigma_y
    S = np.array([[nz.sigma_x**2, sxy], [sxy, nz.sigma_y**2]])
    return NoiseBasis(pl, S).covariance({"flicker_x": nz.flicker_x, "flicker_y": nz.flicker_y,
                                         "rw_x": nz.rw_x, "rw_y": nz.rw_y})


def _z(res, truth) -> list[float]:
    est = dict(zip(res.products._fields, res.products))
    se = dict(zip(res.products._fields, res.product_stderr))
    est.update(res.derived)
    se.update(res.derived_stderr)
    return [(est[q] - truth[q]) / se[q] for q in QUANTITIES]


def _stats(z: dict) -> dict:
    return {q: {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1))} for q, v in z.items() if len(v) > 1}


def run_case(kw: dict, seeds, fs: float, reference: bool = True) -> dict:
    """Fit every seed's log with the defaults; z per quantity. With `reference`, the same plateaus are
    fitted again under `true_covariance` (the noise model's parameters known, everything else as the
    default fit chose): the z spread a perfect noise estimate would give on these seeds."""
    from data_synth.realistic import TRUTH_PAPER, derived, products, turntable_log
    from gyroid import fit
    from gyroid.errors import GyroidError
    from gyroid.fitting import SCALE_FACTOR_TERMS, fit_turntable
    from gyroid.log import Log

    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    z = {q: [] for q in QUANTITIES}
    z_ref = {q: [] for q in QUANTITIES}
    flagged, which, refused = 0, Counter(), []
    for seed in seeds:
        cols = turntable_log(seed=seed, sample_rate_hz=fs, **kw)
        try:
            res = fit(Log.from_columns(cols, f"seed{seed}.csv"), latitude_deg=50.45)
        except GyroidError as err:
            refused.append(str(err))
            continue
        for q, v in zip(QUANTITIES, _z(res, truth)):
            z[q].append(v)
        if reference:
            sf = tuple(SCALE_FACTOR_TERMS) if res.scale_factor_selection.get("model") != "linear" else ()
            ref = fit_turntable(res.plateaus, {}, latitude_deg=50.45, noise_cov=true_covariance(kw, res.plateaus),
                                scale_factor_terms=sf, check_signs=False)
            for q, v in zip(QUANTITIES, _z(ref, truth)):
                z_ref[q].append(v)
        bad = [c.name for c in res.adequacy if c.result == "fail"]
        flagged += bool(bad)
        which.update(bad)
    n = len(z[QUANTITIES[0]])
    stats = _stats(z)
    ref_stats = _stats(z_ref)
    worst_sd = max((s["sd"] for s in stats.values()), key=lambda v: abs(np.log(v)), default=None)
    worst_mean = max((abs(s["mean"]) for s in stats.values()), default=None)
    honest = bool(stats) and all(0.85 <= s["sd"] <= 1.2 and abs(s["mean"]) < 0.3 for s in stats.values())
    frac = flagged / n if n else 0.0
    # errors too large somewhere, never too small: safe, but precision is lost
    conservative = bool(stats) and not honest and all(s["sd"] <= 1.2 and abs(s["mean"]) < 0.3 for s in stats.values())
    verdict = ("refused" if refused and not n else "honest" if honest and frac <= 0.05
               else "conservative" if conservative and frac <= 0.05
               else "flagged" if frac >= 0.95 else "honest, flagged" if honest else "NOT OK")
    worst_q = max(stats, key=lambda q: abs(np.log(stats[q]["sd"])), default=None)
    ref_sd = ref_stats[worst_q]["sd"] if worst_q in ref_stats else None
    return {"n": n, "refused": len(refused), "stats": stats, "worst_sd": worst_sd, "worst_abs_mean": worst_mean,
            "worst_quantity": worst_q, "reference_stats": ref_stats, "reference_sd_of_worst": ref_sd,
            "honest": honest, "flagged_fraction": frac, "failed_checks": dict(which), "verdict": verdict}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--sample-rate-hz", type=float, default=100.0)
    ap.add_argument("--quick", action="store_true", help="6 seeds, for the tests")
    ap.add_argument("--case", action="append", help="run only these cases (repeatable)")
    ap.add_argument("--merge", action="store_true", help="add the cases run to OUT/results.json and its table")
    ap.add_argument("--replot", action="store_true", help="only rewrite OUT/summary.md from OUT/results.json")
    a = ap.parse_args(argv)
    n = 6 if a.quick else a.seeds
    seeds = range(a.first_seed, a.first_seed + n)
    results = {}
    t0 = time.perf_counter()
    if a.replot:
        a.merge, a.case = True, []
    for name, kw in cases().items():
        if a.replot or a.case and name not in a.case:
            continue
        results[name] = run_case(kw, seeds, a.sample_rate_hz)
        r = results[name]
        r["seeds"] = f"{a.first_seed}–{a.first_seed + n - 1}"
        r["command"] = (f"python studies/fit_coverage.py --out {a.out} --seeds {n} --first-seed {a.first_seed}"
                        + "".join(f" --case '{c}'" for c in a.case or []) + (" --merge" if a.merge else ""))
        print(f"[{time.perf_counter() - t0:7.1f} s] {name}: {r['verdict']} (worst z sd {r['worst_sd']}, flagged "
              f"{r['flagged_fraction']:.0%}, {dict(r['failed_checks'])})", file=sys.stderr, flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.merge and (a.out / "results.json").exists():      # add these cases to an earlier run's table
        results = {**json.loads((a.out / "results.json").read_text()), **results}
    (a.out / "results.json").write_text(json.dumps(results, indent=2))
    order = list(cases())
    results = dict(sorted(results.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    commands = list(dict.fromkeys(r.get("command") for r in results.values() if r.get("command")))
    lines = ["# Coverage of gyroid fit on realistic logs", "",
             "Commands (each row comes from one of them; `seeds` gives its count):", "",
             *[f"- `{c}`" for c in commands], "",
             f"Logs from `data_synth/realistic.py` at {a.sample_rate_hz:g} Hz, 40 angles × ±60 °/s (unless stated), "
             "6 s plateaus, fitted with the defaults (`--latitude-deg 50.45` only).", "",
             "z = (estimate − truth)/stderr over the products and θ_MK, θ_B. Honest: every z sd in 0.85–1.2 and "
             "|mean z| < 0.3. Conservative: every z sd ≤ 1.2 and |mean z| < 0.3, some below 0.85 (errors "
             "overstated, never understated). Flagged: a failed adequacy check on the log.", "",
             "True covariance: the z sd of the same quantity when the same plateaus are fitted under the "
             "generator's true noise parameters (`true_covariance`): what the seeds alone give. A z sd of n seeds "
             "has a standard error of about 1/√(2n) (0.07 at 100 seeds, 0.04 at 300).", "",
             "| case | seeds | verdict | worst z sd (quantity) | true covariance | worst |mean z| | flagged | failed checks |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in results.items():
        sd = "-" if r["worst_sd"] is None else f"{r['worst_sd']:.2f}"
        mean = "-" if r["worst_abs_mean"] is None else f"{r['worst_abs_mean']:.2f}"
        checks = ", ".join(f"{k} {v}/{r['n']}" for k, v in r["failed_checks"].items()) or "-"
        ref = "-" if r.get("reference_sd_of_worst") is None else f"{r['reference_sd_of_worst']:.2f}"
        sd += f" ({r['worst_quantity']})" if r.get("worst_quantity") else ""
        lines.append(f"| {name} | {r['n']} | {r['verdict']} | {sd} | {ref} | {mean} | {r['flagged_fraction']:.0%} | {checks} |")
    (a.out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

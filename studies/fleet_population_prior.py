"""Study: the population prior shortens the chamber plan (issue 15), on synthetic fleets.

Run:  .venv/bin/python studies/fleet_population_prior.py [--population 40] [--test 30] [--seed 20261217]

1. A population fleet of `--population` units (`data_synth.fleet.draw_unit` around the paper device: SI
   parameters and every temperature-law coefficient drawn per unit), each with a 12-temperature chamber log
   (−40 … +70 °C every 10 °C, the generator's full θ × rate plan at each). Each unit's per-temperature fits
   (`gyroid.lut.temperature_estimates`, what `gyroid lut` writes into lut.json) → the population model
   (`gyroid.population.fit_population`: per quantity, random-effects REML over Legendre coefficients).
2. `--test` new units from the same population, each with the same 12-temperature log. For each:
   - the baseline, a 12-temperature calibration without the prior: `gyroid.fit` with the lut's default
     temperature model (auto) and `gyroid.build_lut`, as `gyroid lut` does;
   - with the prior, from n of the 12 temperatures (n = 2 … 6, and 12), the set that `gyroid design --target lut
     --population-prior` picks (`gyroid.design.population_plan`), the unit's per-temperature fits at those
     temperatures only (each temperature's fit uses only its own plateaus, so this is the unit calibrated at n
     temperatures): `gyroid.lut.build_with_population`.
   Scored against the truth (θ_B(T) = ½ atan2(D_x(d_xx − d_xy), D_y(d_yy − d_xy)) from the generator's laws, seed
   eq. 14, computed here): the max |error| over −40 … +70 °C per unit, and the coverage of the stated 1σ over
   units × the 1 °C grid.

Writes studies/results/fleet_population_prior.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from data_synth.fleet import draw_unit
from data_synth.presets import load_device
from data_synth.thermal import params_at, thermal_log

GRID = np.arange(-40.0, 70.0 + 1e-9, 1.0)
CHAMBER = tuple(range(-40, 71, 10))


def truth_theta_b(dev, T):
    p = params_at(dev, T)
    return 0.5 * np.degrees(np.arctan2(p["D_x"] * (p["d_xx"] - p["d_xy"]), p["D_y"] * (p["d_yy"] - p["d_xy"])))


def wrap90(d):
    return (np.asarray(d) + 45.0) % 90.0 - 45.0


def unit_log(dev, seed):
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    cols = thermal_log(dev, seed=seed, sample_rate_hz=10.0, latitude_deg=dev.site.get("latitude_deg"))
    log = Log.from_columns(cols, name=f"{dev.name}.csv")
    return log, plateaus(log)


def subset(est, temps):
    keep = np.isin(np.round(est["temperature_c"]), np.asarray(temps, dtype=float))
    return {k: v[keep] for k, v in est.items()}


def main():
    from dataclasses import replace

    import gyroid
    from gyroid.design import population_plan
    from gyroid.lut import build_with_population, temperature_estimates
    from gyroid.population import CONFLICT_ALPHA, fit_population

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--population", type=int, default=40)
    ap.add_argument("--test", type=int, default=30, help="new units scored against the 12-temperature baseline")
    ap.add_argument("--extra", type=int, default=170, help="further new units, scored with the prior only (coverage "
                    "and false alarms)")
    ap.add_argument("--seed", type=int, default=20261217)
    ap.add_argument("--counts", default="2,3,4,5,6,12")
    ap.add_argument("--out", default="fleet_population_prior.md", help="file name in studies/results/")
    ap.add_argument("--target-sigma-deg", type=float, default=9.1e-5, help="the designed plan's target")
    ap.add_argument("--soak-s", type=float, default=1800.0, help="chamber soak per temperature")
    a = ap.parse_args()
    counts = [int(c) for c in a.counts.split(",")]
    pop_dev = load_device("paper")
    lat = pop_dev.site.get("latitude_deg")
    rng = np.random.default_rng(a.seed)
    t0 = time.perf_counter()
    estimates = {}
    for i in range(a.population):
        dev = draw_unit(pop_dev, rng, f"P{i:03d}")
        estimates[dev.name] = temperature_estimates(unit_log(dev, a.seed + i)[1], {}, lat)
    pop = fit_population(estimates)
    m = pop["models"]["theta_b_deg"]
    print(f"population of {a.population} units ({time.perf_counter() - t0:.0f} s): theta_b degree {m.degree}, nugget "
          f"{m.nugget:.3g} deg, sigma_1s {m.sigma_one_second:.3g}", flush=True)
    r = population_plan(pop, 1.0, temperatures=CHAMBER, soak_s=0.0, table=GRID)   # the best set for each n at the
    plans = {n: next(x for x in r["by_count"] if x["temperatures"] == n)["temperatures_c"] for n in counts}  # fleet's dwell
    new = lambda: {"max": [], "hit": [], "sig": [], "conflict": 0, "odd_flagged": 0, "odd": 0}   # noqa: E731
    base, prior, extra, designed = new(), {n: new() for n in counts}, {n: new() for n in counts}, new()
    # the plan of equal accuracy: `gyroid design` asked for the 1σ that the 12-temperature calibration states
    # (its median largest 1σ over the first test units, here taken from a pilot of the study: 9.1e-5°)
    plan = population_plan(pop, a.target_sigma_deg, temperatures=CHAMBER, soak_s=a.soak_s, table=GRID)["plan"]
    n_settings = 15                               # the generator's plan per temperature: 5 angles x 3 rates
    kept = m.dwell_s
    settle = (30.0 * n_settings - kept) / n_settings
    dwell = plan["dwell_s"] / n_settings + settle
    print(f"designed plan for {a.target_sigma_deg:g} deg: {plan['temperatures_c']} degC, {dwell:.1f} s per plateau",
          flush=True)

    def score(r, table, truth, check=None):
        e = wrap90(table["theta_b_deg"] - truth)
        r["max"].append(float(np.max(np.abs(e))))
        r["hit"].append(np.abs(e) <= table["theta_b_sigma_deg"])
        r["sig"].append(float(np.max(table["theta_b_sigma_deg"])))
        r["conflict"] += check is not None and check.result == "fail"

    for i in range(a.test + a.extra):
        dev = draw_unit(pop_dev, rng, f"T{i:03d}")
        log, pl = unit_log(dev, a.seed + 10_000 + i)
        truth = truth_theta_b(dev, GRID)
        est = temperature_estimates(pl, {}, lat)
        if i < a.test:
            fit = gyroid.fit(pl, temperature_model="auto", latitude_deg=lat, inputs=tuple(zip(log.files, log.sha256)))
            score(base, gyroid.build_lut(fit, GRID[0], GRID[-1], 1.0).columns, truth)
            th = dict(dev.thermal)       # the same unit with a d_xx law that curves ten times the fleet's
            th["d_xx"] = {**th["d_xx"], "b": 10 * pop_dev.thermal["d_xx"]["b"]}
            odd = temperature_estimates(unit_log(replace(dev, thermal=th), a.seed + 20_000 + i)[1], {}, lat)
        if i < a.test:
            from data_synth.thermal import plateau_plan

            cols = thermal_log(dev, plan=plateau_plan(tuple(plan["temperatures_c"]), dwell_s=dwell),
                               seed=a.seed + 30_000 + i, sample_rate_hz=10.0, latitude_deg=lat)
            from gyroid.log import Log
            from gyroid.reduction import plateaus

            short = temperature_estimates(plateaus(Log.from_columns(cols)), {}, lat)
            tab, checks = build_with_population(short, pop, GRID[0], GRID[-1], 1.0)
            score(designed, tab.columns, truth, checks[0])
        for n in counts:
            tab, checks = build_with_population(subset(est, plans[n]), pop, GRID[0], GRID[-1], 1.0)
            score(prior[n] if i < a.test else extra[n], tab.columns, truth, checks[0])
            if i < a.test:
                _, c = build_with_population(subset(odd, plans[n]), pop, GRID[0], GRID[-1], 1.0)
                prior[n]["odd"] += 1
                prior[n]["odd_flagged"] += c[0].result == "fail"
        if i < a.test:
            print(f"unit {i + 1}/{a.test}: baseline max err {base['max'][-1]:.3g} deg ({fit.temperature_model.describe()}); "
                  + ", ".join(f"n={n} {prior[n]['max'][-1]:.3g}" for n in counts), flush=True)
    base_med = float(np.median(base["max"]))
    lines = ["# The population prior and chamber time (issue 15)", "",
             f"Command: `.venv/bin/python studies/fleet_population_prior.py --population {a.population} --test {a.test} "
             f"--extra {a.extra} --seed {a.seed}` ({time.perf_counter() - t0:.0f} s on this machine)", "",
             f"Population: {a.population} units around the paper device (every SI parameter and temperature-law "
             f"coefficient drawn per unit, `data_synth.fleet`), 12 chamber temperatures each. Per-temperature 1σ of "
             f"θ_B {m.sigma_one_second / np.sqrt(kept):.2g}° ({kept:.0f} s of averaging per temperature). θ_B model: "
             f"Legendre degree {m.degree} (BIC), nugget {m.nugget:.3g}°.", "",
             f"{a.test} new units, each calibrated at 12 temperatures without the prior (`gyroid lut`'s auto model) and, "
             f"with the prior, at the n temperatures `gyroid design --target lut --population-prior` picks. Max |θ_B "
             f"error| over −40 … +70 °C per unit (median and 90th percentile over units), the largest stated 1σ, and "
             f"the coverage of the stated 1σ over units × the 1 °C grid (nominal 68.3 %). Prior-conflict alarms: units "
             f"of the population refused by the `population_conflict` check (α = {CONFLICT_ALPHA:g}); detected: the same "
             f"units with a d_xx law that curves ten times the fleet's (b = {10 * pop_dev.thermal['d_xx']['b']:g}/°C).", "",
             "| calibration | chamber temperatures | median max error [°] | 90 % max error [°] | median max 1σ [°] | "
             "coverage of 1σ | false conflict alarms | odd unit detected |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def row(name, temps, r, prior_row=True):
        hit = np.concatenate(r["hit"])
        tail = (f" {r['conflict']}/{len(r['max'])} | {r['odd_flagged']}/{r['odd']} |" if prior_row else " | |")
        return (f"| {name} | {temps} | {np.median(r['max']):.3g} | {np.percentile(r['max'], 90):.3g} | "
                f"{np.median(r['sig']):.3g} | {hit.mean():.1%} |" + tail)

    lines.append(row("12 temperatures, no prior (`gyroid lut`, auto model)", "12", base, False))
    for n in counts:
        lines.append(row(f"{n} temperatures with the prior", ", ".join(f"{t:g}" for t in plans[n]), prior[n]))
    if a.extra:
        lines += ["", f"{a.extra} further new units, with the prior only:", "",
                  "| calibration | median max error [°] | 90 % max error [°] | median max 1σ [°] | coverage of 1σ | "
                  "false conflict alarms |", "| --- | --- | --- | --- | --- | --- |"]
        for n in counts:
            r = extra[n]
            lines.append(f"| {n} temperatures with the prior | {np.median(r['max']):.3g} | "
                         f"{np.percentile(r['max'], 90):.3g} | {np.median(r['sig']):.3g} | "
                         f"{np.concatenate(r['hit']).mean():.1%} | {r['conflict']}/{len(r['max'])} |")
    base_s = 12 * (a.soak_s + 30.0 * n_settings)
    plan_s = len(plan["temperatures_c"]) * (a.soak_s + dwell * n_settings)
    lines += ["", f"**The plan of equal stated accuracy.** `gyroid design --target lut --population-prior ... "
              f"--target-sigma-deg {a.target_sigma_deg:g} --soak-s {a.soak_s:g}` (the largest 1σ the 12-temperature "
              f"calibration states, median over units): {len(plan['temperatures_c'])} temperatures "
              f"({', '.join(f'{t:g}' for t in plan['temperatures_c'])} °C), {dwell:.0f} s per plateau instead of 30 s. "
              f"Chamber time with {a.soak_s:g} s soaks: {plan_s / 3600:.1f} h against {base_s / 3600:.1f} h for 12 "
              f"temperatures ({base_s / plan_s:.2f}× shorter). The same {a.test} units, logged on that plan:", "",
              "| calibration | median max error [°] | 90 % max error [°] | median max 1σ [°] | coverage of 1σ | "
              "false conflict alarms |", "| --- | --- | --- | --- | --- | --- |",
              f"| 12 temperatures, no prior | {np.median(base['max']):.3g} | {np.percentile(base['max'], 90):.3g} | "
              f"{np.median(base['sig']):.3g} | {np.concatenate(base['hit']).mean():.1%} | |",
              f"| designed plan with the prior | {np.median(designed['max']):.3g} | "
              f"{np.percentile(designed['max'], 90):.3g} | {np.median(designed['sig']):.3g} | "
              f"{np.concatenate(designed['hit']).mean():.1%} | {designed['conflict']}/{a.test} |",
              "", f"Median over units of the max-error ratio (designed plan / 12 temperatures): "
              f"{np.median(np.array(designed['max']) / np.array(base['max'])):.2f}."]
    reach = [n for n in counts if n < 12 and np.median(prior[n]["max"]) <= base_med]
    ratio = {n: np.median(np.array(prior[n]["max"]) / np.array(base["max"])) for n in counts}
    lines += ["", "Median over units of (max error with the prior at n temperatures) / (max error at 12 without): "
              + ", ".join(f"n = {n}: {ratio[n]:.2f}" for n in counts) + ".", "",
              (f"Fewest temperatures with the prior whose median max error is at most the 12-temperature calibration's "
               f"({base_med:.3g}°): **{min(reach)}**, {12 / min(reach):.1f}× fewer chamber temperatures (soaks dominate "
               f"a chamber plan)." if reach else
               f"No count below 12 reaches the 12-temperature calibration's median max error ({base_med:.3g}°) "
               f"exactly. The best reduction achieved is the designed plan's above: "
               f"{base_s / plan_s:.1f}× less chamber time at {np.median(np.array(designed['max']) / np.array(base['max'])):.2f}× "
               f"the max error and the same stated 1σ.")]
    out = Path(__file__).parent / "results" / a.out
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

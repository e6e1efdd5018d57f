"""Study: outlier detection over a fleet (issue 15), on synthetic fleets.

Run:  .venv/bin/python studies/fleet_population.py [--replicates 400] [--units 40]

Each replicate draws a fleet of `--units` units around the paper device (`data_synth.fleet.draw_unit`: SI
parameters log-normal with their unit-to-unit spreads), displaces one unit's parameter p by ±5 of its
population σ (log-normal: × e^{±5σ_p}), and runs `gyroid.population.outliers` on the fleet table's key figures
(five of the six products: the sixth follows from them). It counts how often the displaced unit is flagged (per parameter) and how often an
undisplaced one is (false alarms). The products are computed from the truth: the fits' own errors on these
figures are 10⁻⁶ of the population spread (`tests/test_fleet.py` checks the fitted table against the truth),
so fitting every replicate would change nothing but the run time.

Writes studies/results/fleet_population.md.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from data_synth.fleet import PARAMETER_SPREAD, draw_unit
from data_synth.presets import DEG, NAMES, load_device
from gyroid.population import OUTLIER_ALPHA, outliers


def products(p: dict) -> dict:
    """gyroid's products from SI parameters (data_synth.presets.params_from_products inverted)."""
    return {"k_D_x": p["k"] * p["D_x"] * DEG, "k_D_y": p["k"] * p["D_y"] * DEG, "D_x_d_xx": p["D_x"] * p["d_xx"],
            "D_y_d_yy": p["D_y"] * p["d_yy"], "D_x_d_xy": p["D_x"] * p["d_xy"], "D_y_d_xy": p["D_y"] * p["d_xy"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--replicates", type=int, default=400)
    ap.add_argument("--units", type=int, default=40)
    ap.add_argument("--shift", type=float, default=5.0, help="displacement in population σ")
    a = ap.parse_args()
    pop = load_device("paper")
    rng = np.random.default_rng(20261217)
    found = {n: [0, 0] for n in NAMES}
    false_alarms, clean = 0, 0
    drivers = {n: {} for n in NAMES}
    for r in range(a.replicates):
        units = [draw_unit(pop, rng, f"U{i:03d}") for i in range(a.units)]
        name = NAMES[r % len(NAMES)]
        sign = 1.0 if rng.random() < 0.5 else -1.0
        bad = units[0]
        params = dict(bad.params)
        params[name] = pop.params[name] * math.exp(sign * a.shift * PARAMETER_SPREAD[name])
        rows = [{"serial": u.name, **products(params if i == 0 else u.params)} for i, u in enumerate(units)]
        res = outliers(rows)
        found[name][1] += 1
        if res[0]["outlier"]:
            found[name][0] += res[0]["driver"] == name
            drivers[name][res[0]["driver"]] = drivers[name].get(res[0]["driver"], 0) + 1
        false_alarms += sum(x["outlier"] for x in res[1:])
        clean += len(res) - 1
    lines = ["# Fleet outlier detection (issue 15)", "",
             f"Command: `.venv/bin/python studies/fleet_population.py --replicates {a.replicates} --units {a.units}`",
             "", f"{a.replicates} synthetic fleets of {a.units} units around the paper device; in each, one unit's "
             f"parameter displaced by ±{a.shift:g} population σ; test: `gyroid.population.outliers` (each unit's "
             f"shift along every SI parameter's direction in the log products, in population σ from the other units, "
             f"Bonferroni over the six parameters, α = {OUTLIER_ALPHA}, two passes).",
             "", "| displaced parameter | its spread (1σ) | detected, and named as the driver | drivers named when flagged (counts) |",
             "| --- | --- | --- | --- |"]
    for n in NAMES:
        k, m = found[n]
        named = ", ".join(f"{c} {v}" for c, v in sorted(drivers[n].items(), key=lambda kv: -kv[1]))
        lines.append(f"| {n} | {100 * PARAMETER_SPREAD[n]:g} % | {k}/{m} = {k / max(m, 1):.1%} | {named} |")
    lines += ["", f"False alarms among undisplaced units: {false_alarms}/{clean} = {false_alarms / clean:.2%}."]
    total = sum(found[n][0] for n in NAMES if n != "k"), sum(found[n][1] for n in NAMES if n != "k")
    lines += [f"Detection (with the right driver) over D_x, D_y, d_xx, d_yy, d_xy: {total[0]}/{total[1]} = "
              f"{total[0] / total[1]:.1%}.", "",
              "Notes", "- k is not identifiable from turntable data (the gauge, docs/physics.md): only k·D_x and "
              "k·D_y are, so a k displaced by 5 of its 1 % spread moves both by 5 %, which the 3 % spreads of "
              "D_x and D_y cover; such a unit is a unit with both D's high, and the test sees it as such (or not).",
              "- The test looks for one parameter off: each unit's shift along each parameter's direction in the "
              "log products (D_x moves k·D_x, D_x d_xx and D_x d_xy together), against the other units' spread. "
              "An omnibus Mahalanobis distance (χ²₅) found 86 % at 0.7 % false alarms; a minimum-covariance-"
              "determinant estimate of the population gave 20 % false alarms at 40 units."]
    out = Path(__file__).parent / "results" / "fleet_population.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

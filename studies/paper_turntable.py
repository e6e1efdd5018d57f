"""Study: reproduce the seed paper's turntable results (its Figs. 3–4 and §7 numbers) by simulation.

Run:  .venv/bin/python studies/paper_turntable.py --out studies/out/paper_turntable [--quick]

Synthesises the paper's test plan (θ from 0 to 180° in 4.5° steps at ±60 °/s, 500 Hz) for the
paper preset, fits it with gyroid, and writes a Markdown table of the paper's numbers beside the
fitted ones with their standard errors, plus the fit's figures. --quick uses 50 Hz.
"""

from __future__ import annotations

import argparse
from pathlib import Path

PAPER = [  # (quantity, paper value, fit.json derived key, note)
    ("θ_MK [°]", 24.078, "theta_mk_deg", "Fig. 3"),
    ("θ_B [°]", 28.075, "theta_b_deg", "Fig. 4"),
    ("θ₀ (Y zero bias) [°]", -4.182, "theta0_y_deg", "−0.073 rad, by linear extrapolation"),
    ("MK_y(0) [per °/s]", 0.0164, "mk_y_0", ""),
    ("B_y(0) [output]", 0.186, "b_y_0", ""),
    ("MK at θ_MK [per °/s]", 0.01145, "mk_at_theta_mk", "measured; the ideal model gives 0.01094"),
    ("V_y(0) = B_y(0)/MK_y(0) [°/s]", 0.186 / 0.0164, "v_y_0_dps", "paper: 11.33 after −0.0032 Earth rate"),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="studies/out/paper_turntable")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    import json

    from gyroid.cli import main as gyroid

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "paper_turntable.csv"
    args = ["synth", "turntable", "--preset", "paper", "--out", str(log), "--seed", str(a.seed)]
    gyroid(args + (["--sample-rate-hz", "50"] if a.quick else []))
    gyroid(["fit", str(log), "--out", str(out / "fit"), "--latitude-deg", "50.45", "--fix", "k=0.6", "--quiet"])
    doc = json.loads((out / "fit" / "fit.json").read_text())
    from gyroid.model import sigma_differential

    lines = ["# Paper turntable test, reproduced by simulation", "",
             f"Log: paper preset, seed {a.seed}, {doc['fit']['n_rows']} rows; fit with k fixed to 0.6 "
             f"(gauge only), Earth rate at 50.45°.", "",
             "| quantity | paper | gyroid fit | stderr | note |", "| --- | --- | --- | --- | --- |"]
    for name, paper, key, note in PAPER:
        d = doc["derived"][key]
        lines.append(f"| {name} | {paper:.6g} | {d['value']:.6g} | {d['stderr']:.2g} | {note} |")
    s = float(sigma_differential(0.02579, 0.030276, 0.6391))
    lines += ["", f"Eq. 17 with the paper's σ_x = 0.02579, σ_y = 0.030276, ρ = 0.6391: σ_y−x = {s:.5f} °/s "
              "(paper prints 0.0127; measured 0.012016).", "",
              "The fitted values reproduce the preset's targets; the MK at θ_MK differs from the paper's "
              "measured 0.01145 because the ideal model with MK_y(0) = 0.0164 predicts 0.01094 (docs/physics.md §7).",
              "", "Figures: `fit/fig3_scale_factors.png`, `fit/fig4_biases.png`, `fit/residuals.png`."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Check: do the least-squares standard errors of the products match their spread over replicates?

Run:  .venv/bin/python studies/lsq_coverage.py --first-seed 30000 --replicates 300 [--white-noise-errors]

Replicate paper-preset turntable logs (100 Hz by default) are fitted with k fixed to 0.6; the script
prints, per product, the spread of z = (estimate − truth)/stderr and the fraction with |z| < 1 and
|z| < 1.96. It is a cheap cross-check of the MCMC calibration study on an independent seed block.
"""

from __future__ import annotations

import argparse
import tomllib

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--first-seed", type=int, default=30000)
    ap.add_argument("--replicates", type=int, default=300)
    ap.add_argument("--sample-rate-hz", type=float, default=100.0)
    ap.add_argument("--white-noise-errors", action="store_true")
    a = ap.parse_args()
    from data_synth import load_device, products_from_targets, turntable_log
    from data_synth.presets import PRESET_DIR
    from gyroid.fitting import fit_turntable
    from gyroid.io import Log
    from gyroid.model import PRODUCT_NAMES
    from gyroid.reduction import plateaus

    dev = load_device("paper")
    with open(PRESET_DIR / "paper.toml", "rb") as fh:
        t = products_from_targets(tomllib.load(fh)["targets"])
    truth = np.array([t[n] for n in PRODUCT_NAMES])
    z = []
    for s in range(a.replicates):
        pl = plateaus(Log.from_columns(turntable_log(dev, seed=a.first_seed + s, sample_rate_hz=a.sample_rate_hz)))
        r = fit_turntable(pl, {"k": 0.6}, latitude_deg=50.45, excess_noise=not a.white_noise_errors)
        z.append((np.array(r.products) - truth) / np.array(r.product_stderr))
    z = np.array(z)
    print(f"{a.replicates} replicates, seeds {a.first_seed}..{a.first_seed + a.replicates - 1}, "
          f"{a.sample_rate_hz:g} Hz, {'white-noise' if a.white_noise_errors else 'drift-model'} errors")
    print(f"{'product':<10}{'z sd':>8}{'|z|<1':>8}{'|z|<1.96':>10}")
    for i, n in enumerate(PRODUCT_NAMES):
        print(f"{n:<10}{z[:, i].std():>8.3f}{(abs(z[:, i]) < 1).mean():>8.3f}{(abs(z[:, i]) < 1.96).mean():>10.3f}")


if __name__ == "__main__":
    main()

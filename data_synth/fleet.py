"""Synthetic fleets: units drawn around a population device, their logs, a manifest, and the truth apart.

Every unit is the population device (a preset, `presets.load_device`) with each SI parameter multiplied by
exp(σ_p ε), ε ~ N(0, 1) (`PARAMETER_SPREAD`, relative), and each temperature-law coefficient of
``[thermal]`` (a1 [1/°C], a2 [1/°C²], b [1/°C]) shifted by ``THERMAL_SPREAD`` times its magnitude times a
standard normal. A unit's logs: a turntable log at the site temperature (`turntable.turntable_log`), and a
thermal-chamber log over the preset's plateau plan (`thermal.thermal_log`). The truth (parameters, laws)
goes to ``truth/units.json``, beside, not inside, what gyroid reads: the manifest lists only the logs.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from .presets import NAMES, load_device
from .thermal import thermal_log
from .turntable import turntable_log

PARAMETER_SPREAD = {"k": 0.01, "D_x": 0.03, "D_y": 0.03, "d_xx": 0.10, "d_yy": 0.10, "d_xy": 0.10}
"""Unit-to-unit relative spread (1σ, log-normal) of each SI parameter."""

THERMAL_SPREAD = 0.2
"""Unit-to-unit spread (1σ) of each temperature-law coefficient, as a fraction of its population value."""


def draw_unit(population, rng: np.random.Generator, serial: str):
    """One unit around `population` (a `presets.Device`): its parameters and thermal laws drawn as above."""
    params = {n: population.params[n] * math.exp(PARAMETER_SPREAD[n] * rng.standard_normal()) for n in NAMES}
    thermal = None
    if population.thermal:
        thermal = {"t0_c": population.thermal.get("t0_c", 25.0)}
        for n in NAMES:
            law = population.thermal.get(n) or {}
            thermal[n] = {c: float(v) + THERMAL_SPREAD * abs(float(v)) * rng.standard_normal() for c, v in law.items()}
    return replace(population, name=serial, params=params, thermal=thermal)


def write_fleet(out, units: int, *, preset: str = "paper", seed: int = 0, turntable_hz: float | None = None,
                thermal_hz: float = 10.0, thermal: bool = True, temperatures_c=None) -> dict:
    """Write a fleet of `units` units to folder `out`: ``SERIAL/turntable.csv`` (and ``SERIAL/thermal.csv``),
    ``manifest.csv`` (serial, turntable, thermal, relative to `out`) and ``truth/units.json``. Deterministic
    in `seed`. Returns the manifest's path and the serials."""
    from .thermal import plateau_plan

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    population = load_device(preset)
    rng = np.random.default_rng(seed)
    rows, truth = [], {}
    plan = plateau_plan(tuple(temperatures_c)) if temperatures_c is not None else None
    for i in range(units):
        serial = f"SN{i + 1:04d}"
        dev = draw_unit(population, rng, serial)
        d = out / serial
        d.mkdir(exist_ok=True)
        tt = turntable_log(dev, seed=seed * 100_003 + 2 * i, sample_rate_hz=turntable_hz)
        _write_csv(d / "turntable.csv", tt)
        row = {"serial": serial, "turntable": f"{serial}/turntable.csv", "thermal": ""}
        if thermal:
            th = thermal_log(dev, plan=plan, seed=seed * 100_003 + 2 * i + 1, sample_rate_hz=thermal_hz,
                             latitude_deg=dev.site.get("latitude_deg"))
            _write_csv(d / "thermal.csv", th)
            row["thermal"] = f"{serial}/thermal.csv"
        rows.append(row)
        truth[serial] = {"params": dev.params, "thermal": dev.thermal, "site": dev.site}
    with open(out / "manifest.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["serial", "turntable", "thermal"])
        w.writeheader()
        w.writerows(rows)
    (out / "truth").mkdir(exist_ok=True)
    (out / "truth" / "units.json").write_text(json.dumps({"population": preset, "seed": seed,
                                                          "parameter_spread": PARAMETER_SPREAD,
                                                          "thermal_spread": THERMAL_SPREAD, "units": truth}, indent=1))
    return {"manifest": str(out / "manifest.csv"), "serials": [r["serial"] for r in rows]}


SCHEMA = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")


def _write_csv(path: Path, cols: dict) -> None:
    data = np.column_stack([np.asarray(cols[c], dtype=np.float64) for c in SCHEMA])
    with open(path, "w") as fh:
        fh.write(",".join(SCHEMA) + "\n")
        np.savetxt(fh, data, fmt="%.10g", delimiter=",")

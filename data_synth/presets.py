"""Synthetic devices: presets shipped as TOML (``presets/*.toml``) or a user's TOML file.

A device file has either ``[parameters]`` (SI: k, D_x, D_y [output/(rad/s)], d_xx, d_yy, d_xy
[1/s]) or ``[targets]`` plus ``[gauge] k``, from which the parameters are solved (below), and
``[noise]``, ``[site]``, ``[plan]`` tables (see ``presets/paper.toml``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

PRESET_DIR = Path(__file__).parent / "presets"
DEG = math.pi / 180.0
NAMES = ("k", "D_x", "D_y", "d_xx", "d_yy", "d_xy")


@dataclass(frozen=True)
class Device:
    name: str
    params: dict          # SI parameters
    noise: dict
    site: dict
    plan: dict
    thermal: dict | None = None
    vibration: dict | None = None
    resonator: dict | None = None


def products_from_targets(t: dict) -> dict:
    """Solve the products from θ_MK, θ_B, θ₀, MK_y(0), B_y(0) (inverting docs/physics.md §3–§4).

    kD_x = MK_y(0)/2;  kD_y = kD_x / tan 2θ_MK;  D_x d_xy = B_y(0);  D_y d_xy = D_x d_xy · kD_y/kD_x;
    D_y d_yy = −D_x d_xy / tan 2θ₀;  D_x d_xx = D_x d_xy + tan 2θ_B · (D_y d_yy − D_y d_xy).
    """
    kdx = t["mk_y_0_per_dps"] / 2.0
    kdy = kdx / math.tan(2 * t["theta_mk_deg"] * DEG)
    dx_dxy = t["b_y_0"]
    dy_dxy = dx_dxy * kdy / kdx
    dy_dyy = -dx_dxy / math.tan(2 * t["theta0_y_deg"] * DEG)
    dx_dxx = dx_dxy + math.tan(2 * t["theta_b_deg"] * DEG) * (dy_dyy - dy_dxy)
    return {"k_D_x": kdx, "k_D_y": kdy, "D_x_d_xx": dx_dxx, "D_y_d_yy": dy_dyy, "D_x_d_xy": dx_dxy,
            "D_y_d_xy": dy_dxy}


def params_from_products(q: dict, k: float) -> dict:
    """SI parameters on the symmetry ridge of the products q at the gauge k."""
    d_x = q["k_D_x"] / DEG / k
    d_y = q["k_D_y"] / DEG / k
    return {"k": k, "D_x": d_x, "D_y": d_y, "d_xx": q["D_x_d_xx"] / d_x, "d_yy": q["D_y_d_yy"] / d_y,
            "d_xy": q["D_x_d_xy"] / d_x}


TARGETS = ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "mk_y_0_per_dps", "b_y_0")


def _table(doc: dict, name: str, required: bool = False) -> dict:
    t = doc.get(name)
    if t is None:
        if required:
            raise ValueError(f"missing table [{name}]")
        return {}
    if not isinstance(t, dict):
        raise ValueError(f"[{name}] must be a table, got {type(t).__name__}")
    return t


def _numbers(table: dict, name: str, keys=None) -> dict:
    """The table's entries (or `keys`, all required) checked to be finite numbers (lists of them allowed)."""
    out = {}
    for key in keys if keys is not None else table:
        if key not in table:
            raise ValueError(f"[{name}] lacks {key}")
        v = table[key]
        vals = v if isinstance(v, list) else [v]
        if not vals or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in vals):
            raise ValueError(f"[{name}] {key} = {v!r}: expected a finite number" + (" or a list of them"
                                                                                   if isinstance(v, list) else ""))
        out[key] = v
    return out


def load_device(name_or_path: str) -> Device:
    """Load a preset by name (``paper``) or a device TOML file by path; `ValueError` names the table and key."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PRESET_DIR / f"{name_or_path}.toml"
        if not path.exists():
            known = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))
            raise ValueError(f"unknown preset {name_or_path!r} (known: {known})")
    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except UnicodeDecodeError:
            raise ValueError("not UTF-8 text") from None
    if "parameters" in doc:
        params = {n: float(v) for n, v in _numbers(_table(doc, "parameters"), "parameters", NAMES).items()}
    elif "targets" in doc:
        targets = _numbers(_table(doc, "targets"), "targets", TARGETS)
        k = _numbers(_table(doc, "gauge", required=True), "gauge", ("k",))["k"]
        try:
            params = params_from_products(products_from_targets(targets), float(k))
        except ZeroDivisionError:
            raise ValueError("[targets] give a zero scale factor or a 0°/45° angle: no device has them") from None
    else:
        raise ValueError("missing table [targets] (with [gauge] k) or [parameters]")
    if not all(math.isfinite(v) for v in params.values()):
        raise ValueError("[targets] give no finite device (an angle at a multiple of 45°?)")
    noise, site, plan = (_numbers(_table(doc, t), t) for t in ("noise", "site", "plan"))
    name = doc.get("name", path.stem)
    return Device(str(name), params, dict(noise), dict(site), dict(plan), _table(doc, "thermal") or None,
                  _table(doc, "vibration") or None, _table(doc, "resonator") or None)

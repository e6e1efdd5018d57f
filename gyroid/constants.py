"""Physical constants and unit conversions used across gyroid.

Conventions (docs/physics.md §6):
- angles in logs and reports are in degrees; the numerical core works in radians;
- rates in logs and reports are in °/s;
- the Earth's rotation rate is Ω_E = 15.041 °/h (sidereal), its vertical component at latitude φ is
  Ω_E sin φ, positive in the northern hemisphere along an upward sensitive axis.
"""

import math

EARTH_RATE_DPS = 15.041067 / 3600.0
"""Sidereal rotation rate of the Earth, Ω_E [°/s] (15.041 °/h = 7.2921e-5 rad/s)."""

DEG = math.pi / 180.0
"""One degree in radians."""

def earth_rate_dps(latitude_deg: float) -> float:
    """Vertical component of the Earth rate, Ω_E sin φ [°/s], at latitude φ [°] (docs/physics.md §6)."""
    if not -90.0 <= latitude_deg <= 90.0:
        raise ValueError(f"latitude {latitude_deg}° is outside [-90, 90]")
    return EARTH_RATE_DPS * math.sin(latitude_deg * DEG)

"""Device parameters and their fit specification, as pytrees of one shape.

`Params` holds the six physical parameters of the 2-D pendulum model (docs/physics.md §2–§3, seed
eqs. 2–3 and 12–13), in SI units:

=========  ======================  ==================================================
name       unit                    meaning
=========  ======================  ==================================================
``k``      1                       Coriolis coupling in ``ẍ − 2kΩẏ …`` (seed eq. 3, with the
                                   sign of misprint 1 fixed). The pattern in the (x, y) plane
                                   precesses at −kΩ, the mechanical wave angle at −(k/2)Ω.
``D_x``    output / (rad/s)        pickoff gain of X_out (demodulated output per unit of
                                   velocity-like amplitude, scaled so that z = D·…·Ω with Ω
                                   in rad/s)
``D_y``    output / (rad/s)        pickoff gain of Y_out
``d_xx``   1/s                     damping along x, 2/τ + h cos 2θ_τ
``d_yy``   1/s                     damping along y, 2/τ − h cos 2θ_τ
``d_xy``   1/s                     cross-damping, h sin 2θ_τ
=========  ======================  ==================================================

A `Spec` says for each leaf whether it is free or fixed (and later carries priors and
transforms). Turntable data determine only products of these parameters: the map
(D, k, d) → (cD, k/c, d/c) leaves every output unchanged (docs/physics.md §5). `Spec.breaks_gauge`
tells whether the fixed values pin that symmetry.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Params(NamedTuple):
    """The six model parameters, SI units (see module docstring)."""

    k: float
    D_x: float
    D_y: float
    d_xx: float
    d_yy: float
    d_xy: float


PARAM_NAMES: tuple[str, ...] = Params._fields

PARAM_UNITS = Params(
    k="1", D_x="output/(rad/s)", D_y="output/(rad/s)", d_xx="1/s", d_yy="1/s", d_xy="1/s"
)

GAUGE_POWER = Params(k=-1, D_x=1, D_y=1, d_xx=-1, d_yy=-1, d_xy=-1)
"""Exponent of c under the exact symmetry (D, k, d) → (c D, k / c, d / c)."""


def regauge(p: Params, c: float) -> Params:
    """Move `p` along the symmetry ridge by the factor c (docs/physics.md §5); outputs are unchanged."""
    return Params(*(v * c**e for v, e in zip(p, GAUGE_POWER)))


FIX_LIMITS = Params(k=(0.0, 2.0), D_x=(1e-12, 1e12), D_y=(1e-12, 1e12), d_xx=(0.0, 1e9), d_yy=(0.0, 1e9),
                    d_xy=(0.0, 1e9))
"""Magnitudes a fixed parameter may take (``lo < |v| <= hi``; d_* may also be 0).

k/2 is the Bryan factor of the wave (seed eq. 3: the wave precesses at −(k/2)Ω), between 0 and 1 for every
axisymmetric resonator, so 0 < k <= 2. k, D_x and D_y multiply every scale factor, so none of them can be
0 (a zero would also leave the gauge open). The bounds on D and d only keep the fit's numbers finite."""


def check_fixed(name: str, value: float) -> None:
    """Refuse a fixed value outside `FIX_LIMITS` (`OptionError` on ``fix``), naming the likely mistake."""
    from .errors import OptionError

    lo, hi = getattr(FIX_LIMITS, name)
    v = float(value)
    if not np.isfinite(v):
        raise OptionError("fix", f"{name}={value}: not finite")
    if name == "k" and not 0.0 < v <= hi:
        raise OptionError("fix", f"k={v:g}: k/2 is the Bryan factor, so 0 < k <= 2 (k = 0 would mean no Coriolis "
                                 "coupling, and no gauge: to fit the products only, fix nothing)")
    if name in ("D_x", "D_y") and not lo <= abs(v) <= hi:
        raise OptionError("fix", f"{name}={v:g}: a pickoff gain must be non-zero and |{name}| within [{lo:g}, {hi:g}] "
                                 "output/(rad/s) (a zero fixes no gauge)")
    if name.startswith("d_") and abs(v) > hi:
        raise OptionError("fix", f"{name}={v:g}: |{name}| above {hi:g} 1/s is no resonator's damping")


class Spec(NamedTuple):
    """Which parameters are fixed, and at what value.

    ``fixed`` is a `Params` of ``float | None``: a number fixes that leaf, None leaves it free.
    """

    fixed: Params

    @classmethod
    def from_dict(cls, fixed: dict[str, float] | None = None) -> "Spec":
        fixed = dict(fixed or {})
        unknown = sorted(set(fixed) - set(PARAM_NAMES))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r}; choose from {', '.join(PARAM_NAMES)}")
        for n, v in fixed.items():
            if v is not None:
                check_fixed(n, v)
        return cls(Params(**{n: (None if fixed.get(n) is None else float(fixed[n])) for n in PARAM_NAMES}))

    @property
    def free_index(self) -> tuple[int, ...]:
        return tuple(i for i, v in enumerate(self.fixed) if v is None)

    @property
    def free_names(self) -> tuple[str, ...]:
        return tuple(PARAM_NAMES[i] for i in self.free_index)

    @property
    def breaks_gauge(self) -> bool:
        """True when a fixed, non-zero value pins the scale symmetry (a zero is gauge invariant)."""
        return any(v is not None and v != 0.0 for v in self.fixed)

    def with_gauge(self, name: str = "k", value: float = 1.0) -> "Spec":
        """This spec with `name` fixed to `value` if the gauge is still open; else unchanged."""
        if self.breaks_gauge:
            return self
        return Spec(self.fixed._replace(**{name: value}))

    def fixed_vector(self) -> np.ndarray:
        return np.array([0.0 if v is None else v for v in self.fixed], dtype=np.float64)

"""Priors on the SI parameters, one per leaf of `Params` (the same pytree shape as `Spec`).

Syntax, on the command line (``--prior k=normal(0.6,0.03)``) or in a TOML file::

    [priors]
    k = "normal(0.6, 0.03)"     # Gaussian, mean and σ
    D_x = "lognormal(0, 1)"     # log x ~ N(mu, sigma), x > 0
    d_xy = "uniform(-1, 1)"     # flat on [lo, hi]
    d_xx = "halfnormal(10)"     # x ≥ 0, Gaussian of scale σ folded at 0
    d_yy = "flat"               # improper flat prior (the default for a free parameter)
    k = "fixed(0.6)"            # not sampled

Values are in the SI units of `Params` (D in output/(rad/s), d in 1/s). A parameter pins the gauge
(docs/physics.md §5) when it is fixed to a non-zero value or has a proper prior (normal, log-normal,
uniform, half-normal).
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

from .errors import InputError
from .params import PARAM_NAMES, Params

KINDS = {"normal": 2, "lognormal": 2, "uniform": 2, "halfnormal": 1, "flat": 0, "fixed": 1}


class Prior(NamedTuple):
    """One prior: ``kind`` in `KINDS`, with up to two numbers ``a``, ``b``."""

    kind: str
    a: float = 0.0
    b: float = 0.0

    def __str__(self) -> str:
        n = KINDS[self.kind]
        return self.kind if n == 0 else f"{self.kind}({', '.join(f'{v:g}' for v in (self.a, self.b)[:n])})"

    @property
    def proper(self) -> bool:
        return self.kind in ("normal", "lognormal", "uniform", "halfnormal")

    def logpdf(self, x):
        """log density at x (JAX or numpy), −inf outside the support; constants kept for proper priors."""
        from ._jax import jnp

        if self.kind == "normal":
            return -0.5 * ((x - self.a) / self.b) ** 2 - math.log(self.b * math.sqrt(2 * math.pi))
        if self.kind == "lognormal":
            lx = jnp.log(jnp.where(x > 0, x, 1.0))
            v = -0.5 * ((lx - self.a) / self.b) ** 2 - lx - math.log(self.b * math.sqrt(2 * math.pi))
            return jnp.where(x > 0, v, -jnp.inf)
        if self.kind == "uniform":
            return jnp.where((x >= self.a) & (x <= self.b), -math.log(self.b - self.a), -jnp.inf)
        if self.kind == "halfnormal":
            return jnp.where(x >= 0, -0.5 * (x / self.a) ** 2 + math.log(math.sqrt(2 / math.pi) / self.a), -jnp.inf)
        return jnp.zeros_like(x)

    def sample(self, rng, n: int):
        """n draws (numpy), for starting walkers; a flat prior has none (returns None)."""
        if self.kind == "normal":
            return rng.normal(self.a, self.b, n)
        if self.kind == "lognormal":
            return rng.lognormal(self.a, self.b, n)
        if self.kind == "uniform":
            return rng.uniform(self.a, self.b, n)
        if self.kind == "halfnormal":
            return abs(rng.normal(0.0, self.a, n))
        if self.kind == "fixed":
            return [self.a] * n
        return None


_RE = re.compile(r"^\s*([a-z]+)\s*(?:\(([^()]*)\))?\s*$")


def parse_prior(text: str) -> Prior:
    """``normal(0.6, 0.03)`` → Prior; raises ValueError with a readable message."""
    m = _RE.match(text.lower())
    if not m or m.group(1) not in KINDS:
        raise ValueError(f"{text!r}: expected one of {', '.join(f'{k}(…)' for k in KINDS)}")
    kind, inner = m.group(1), m.group(2)
    try:
        nums = [float(v) for v in inner.split(",")] if inner and inner.strip() else []
    except ValueError:
        raise ValueError(f"{text!r}: the arguments must be numbers") from None
    if len(nums) != KINDS[kind]:
        raise ValueError(f"{text!r}: {kind} takes {KINDS[kind]} number(s), got {len(nums)}")
    if any(not math.isfinite(v) for v in nums):
        raise ValueError(f"{text!r}: the arguments must be finite")
    if kind in ("normal", "lognormal") and nums[1] <= 0:
        raise ValueError(f"{text!r}: sigma must be > 0")
    if kind == "halfnormal" and nums[0] <= 0:
        raise ValueError(f"{text!r}: sigma must be > 0")
    if kind == "uniform" and not nums[0] < nums[1]:
        raise ValueError(f"{text!r}: uniform needs lo < hi")
    return Prior(kind, *nums)


def parse_assignment(text: str) -> tuple[str, Prior]:
    """``k=normal(0.6,0.03)`` → (name, Prior)."""
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep:
        raise ValueError(f"expected NAME=DIST, got {text!r}")
    if name not in PARAM_NAMES:
        raise ValueError(f"unknown parameter {name!r}; choose from {', '.join(PARAM_NAMES)}")
    return name, parse_prior(rest)


def prior_tree(priors: dict[str, Prior] | None, fixed: dict[str, float] | None = None) -> Params:
    """A `Params` of `Prior`: the given priors, ``fixed(v)`` for `fixed`, flat elsewhere."""
    priors = dict(priors or {})
    for n, v in (fixed or {}).items():
        priors[n] = Prior("fixed", float(v))
    return Params(**{n: priors.get(n, Prior("flat")) for n in PARAM_NAMES})


def pins_gauge(tree: Params) -> bool:
    """True when some prior breaks the scale symmetry: a proper prior, or a non-zero fixed value."""
    return any(p.proper or (p.kind == "fixed" and p.a != 0.0) for p in tree)

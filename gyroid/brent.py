"""Brent's bounded minimiser of a function of one variable (Brent 1973, ch. 5; the "fmin" of Forsythe, Malcolm
and Moler 1977): golden-section steps, and parabolic interpolation through the three best points where it stays
inside the bracket and shrinks the step. What `scipy.optimize.minimize_scalar(method="bounded")` computes, here
because importing `scipy.optimize` costs a fresh process 0.2–0.3 s (the settling estimate and the thermal-lag
profile each need one 1-D minimum)."""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

_GOLDEN = 0.5 * (3.0 - math.sqrt(5.0))
_SQRT_EPS = math.sqrt(2.2e-16)


class Minimum(NamedTuple):
    x: float
    fun: float
    nfev: int


def minimize_bounded(f: Callable[[float], float], lo: float, hi: float, xatol: float = 1e-5,
                     maxiter: int = 500) -> Minimum:
    """The x in [lo, hi] that minimises f, to within about `xatol` (each step's tolerance is
    √ε·|x| + xatol/3), after at most `maxiter` evaluations of f. A unimodal f gives its minimum; otherwise a
    local one."""
    a, b = float(lo), float(hi)
    x = w = v = a + _GOLDEN * (b - a)
    fx = fw = fv = float(f(x))
    n, d, e = 1, 0.0, 0.0
    while n < maxiter:
        m = 0.5 * (a + b)
        tol1 = _SQRT_EPS * abs(x) + xatol / 3.0
        tol2 = 2.0 * tol1
        if abs(x - m) <= tol2 - 0.5 * (b - a):
            break
        parabolic = False
        if abs(e) > tol1:                   # the parabola through (x, w, v): its vertex, if it is a good step
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            p, q = (-p, q) if q > 0 else (p, -q)
            e_prev, e = e, d
            if abs(p) < abs(0.5 * q * e_prev) and q * (a - x) < p < q * (b - x):
                d = p / q
                if (x + d - a) < tol2 or (b - x - d) < tol2:
                    d = tol1 if x < m else -tol1
                parabolic = True
        if not parabolic:                   # golden section into the larger part of the bracket
            e = (b - x) if x < m else (a - x)
            d = _GOLDEN * e
        u = x + (d if abs(d) >= tol1 else math.copysign(tol1, d))
        fu = float(f(u))
        n += 1
        if fu <= fx:
            if u < x:
                b = x
            else:
                a = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return Minimum(x, fx, n)

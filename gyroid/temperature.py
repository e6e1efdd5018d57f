"""Temperature models: every free parameter as a linear combination of basis functions of T.

    p_i(T) = Σ_j c_ij b_j(T)

``poly:D`` — polynomial of degree D in τ = (T − T_ref)/T_scale, b_j = τ^j (coefficients are reported
in physical units of (T − T_ref)^j as well). ``poly:auto`` picks D by BIC, ``poly:cv`` by
leave-one-temperature-out cross-validation (see `gyroid.fit.select_temperature_model`).
``const`` (the default) is degree 0: no temperature dependence.

Fixed parameters (``--fix k=0.6``) are constant over temperature. Because the gauge symmetry acts
at each temperature separately, fixing k to a constant is a gauge choice at every T: a real k(T)
is carried by the D(T) and d(T) of that gauge, and every identifiable product is unaffected.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class TemperatureModel(NamedTuple):
    """A linear basis in T [°C]. ``degree`` 0 is the constant model."""

    kind: str = "poly"
    degree: int = 0
    t_ref_c: float = 25.0
    t_scale_c: float = 1.0

    @property
    def n_basis(self) -> int:
        return self.degree + 1

    def basis(self, temperature_c):
        """(N, n_basis) matrix of b_j(T) (numpy or JAX input)."""
        tau = (temperature_c - self.t_ref_c) / self.t_scale_c
        powers = [tau**j for j in range(self.n_basis)]
        if isinstance(tau, np.ndarray) or np.isscalar(tau):
            return np.stack(powers, axis=-1)
        from ._jax import jnp

        return jnp.stack(powers, axis=-1)

    def physical(self, coef: np.ndarray) -> np.ndarray:
        """Coefficients per (T − T_ref)^j [unit/°C^j] from those per τ^j (last axis j)."""
        return coef / self.t_scale_c ** np.arange(self.n_basis)

    def describe(self) -> str:
        if self.degree == 0:
            return "constant in temperature"
        return (f"polynomial of degree {self.degree} in (T - {self.t_ref_c:g} °C), "
                f"fitted in tau = (T - {self.t_ref_c:g})/{self.t_scale_c:g}")


def parse_temperature_model(text: str) -> tuple[str, int | None]:
    """``const``, ``poly:2``, ``poly:auto``, ``poly:cv`` → (selection, degree or None)."""
    t = text.strip().lower()
    if t in ("const", "constant", "poly:0"):
        return "fixed", 0
    kind, _, arg = t.partition(":")
    if kind != "poly":
        raise ValueError(f"{text!r}: expected const, poly:DEGREE, poly:auto or poly:cv")
    if arg in ("auto", "bic"):
        return "bic", None
    if arg == "cv":
        return "cv", None
    try:
        d = int(arg)
    except ValueError:
        raise ValueError(f"{text!r}: the degree must be an integer, auto or cv") from None
    if not 0 <= d <= 8:
        raise ValueError(f"{text!r}: the degree must be between 0 and 8")
    return "fixed", d


def for_temperatures(temperature_c: np.ndarray, degree: int) -> TemperatureModel:
    """A model centred on the data: T_ref at the middle of the tested range, T_scale its half-width."""
    lo, hi = float(np.min(temperature_c)), float(np.max(temperature_c))
    ref = round(0.5 * (lo + hi), 1)
    return TemperatureModel("poly", degree, ref, max(round(0.5 * (hi - lo), 1), 1.0))

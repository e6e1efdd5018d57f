"""A fitted device read back from ``fit.json``: the identifiable products at any temperature, its noise.

`gyroid fit` stores the temperature model and its basis coefficients (``temperature_model``
section): the SI parameters are p_i(T) = Σ_j c_ij b_j(T), and the products (docs/physics.md §5) follow
from them. Without a pinned gauge the coefficients sit at the internal gauge k = 1; every product,
and so everything here, is gauge invariant. Used by `gyroid noise`, `gyroid kalman` and
`gyroid zero-search` (`gyroid.io.read_fit` builds it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .model import Products, products
from .noisemodel import ChannelNoise
from .params import Params
from .temperature import TemperatureModel


@dataclass(frozen=True)
class FittedDevice:
    """Products of a fit as functions of temperature, and the noise the fit estimated.

    ``coef``: (6, m) SI coefficients in the basis of ``temperature_model`` (order of `Params`);
    ``noise``: the fit.json noise section (per-sample σ_x, σ_y [output], ρ, drift);
    ``sample_rate_hz``: sampling rate of the fitted log; ``t_range_c``: temperatures it covered.
    """

    source: str
    temperature_model: TemperatureModel
    coef: np.ndarray
    noise: dict
    latitude_deg: float | None
    earth_rate_dps: float
    sample_rate_hz: float | None
    t_range_c: tuple[float, float]

    def params(self, temperature_c) -> np.ndarray:
        """(6, …) SI parameters at T [°C] (in the stored gauge)."""
        T = np.asarray(temperature_c, dtype=np.float64)
        B = self.temperature_model.basis(np.atleast_1d(T))          # (N, m)
        p = self.coef @ B.T                                          # (6, N)
        return p.reshape((6,) + T.shape)

    def products(self, temperature_c) -> Products:
        """The six products at T [°C], in report units (k_D_* per °/s), numpy arrays of T's shape."""
        return products(Params(*self.params(temperature_c)))

    def channel_noise(self, sample_rate_hz: float | None = None) -> ChannelNoise:
        """The fit's per-sample noise (and drift) as a `ChannelNoise`; `InputError` when fit.json lacks it."""
        fs = sample_rate_hz or self.sample_rate_hz
        try:
            return ChannelNoise.from_fit_section(self.noise, fs)
        except (KeyError, TypeError, ValueError):
            raise InputError(self.source, None, "fit.json has no per-sample noise and sample rate; "
                                                "refit with this version of gyroid") from None

    def covers(self, temperature_c) -> bool:
        """True when every temperature [°C] lies inside the fitted range (1e-9 °C slack)."""
        T = np.asarray(temperature_c, dtype=np.float64)
        lo, hi = self.t_range_c
        return bool(np.all((T >= lo - 1e-9) & (T <= hi + 1e-9)))


def constant_device(params_si, noise: dict | None = None, earth_rate_dps: float = 0.0,
                    sample_rate_hz: float | None = None, t_ref_c: float = 25.0, source: str = "<params>") -> FittedDevice:
    """A device with parameters constant in temperature (SI, in `Params` order or a dict of its names)."""
    from .params import PARAM_NAMES

    if isinstance(params_si, dict):
        params_si = [params_si[n] for n in PARAM_NAMES]
    tm = TemperatureModel("poly", 0, t_ref_c, 1.0, t_ref_c, t_ref_c + 1.0, 0.0)
    return FittedDevice(source, tm, np.asarray(params_si, np.float64).reshape(6, 1), dict(noise or {}), None,
                        float(earth_rate_dps), sample_rate_hz, (t_ref_c, t_ref_c))


def from_fit_document(doc: dict, source: str) -> FittedDevice:
    """Build a `FittedDevice` from a parsed fit.json; KeyError/ValueError name what is missing."""
    tm_doc = doc["temperature_model"]
    tm = TemperatureModel(tm_doc["kind"], int(tm_doc["degree"]), float(tm_doc["t_ref_c"]), float(tm_doc["t_scale_c"]),
                          float(tm_doc.get("t_lo_c", 0.0)), float(tm_doc.get("t_hi_c", 1.0)),
                          float(tm_doc.get("smoothing", 0.0)))
    coef = np.asarray(tm_doc["basis_coefficients"]["matrix"], dtype=np.float64)
    if coef.shape != (6, tm.n_basis) or not np.all(np.isfinite(coef)):
        raise ValueError(f"basis_coefficients must be a finite 6 x {tm.n_basis} matrix")
    site = doc.get("site", {})
    t = doc.get("temperature_c", {})
    return FittedDevice(source, tm, coef, dict(doc.get("noise", {})), site.get("latitude_deg"),
                        float(site.get("earth_rate_dps") or 0.0), doc.get("fit", {}).get("sample_rate_hz"),
                        (float(t.get("min", tm.t_ref_c)), float(t.get("max", tm.t_ref_c))))


def as_device(model) -> FittedDevice:
    """A `FittedDevice` from a `FittedDevice` or a `gyroid.fitting.FitResult` (its ``device()``)."""
    return model.device() if hasattr(model, "device") and callable(model.device) else model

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
from .temperature import SPLINE_KINDS, TemperatureModel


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


def doc_value(doc: dict, dotted: str, kind: str = "number", default=KeyError):
    """The value at a dotted key of a fit document, checked: ``number`` (finite), ``positive``, ``str``, ``dict``,
    ``int``, ``list`` (a list, or an array of a document built in memory, `FitResult.to_document`); `ValueError`
    names the key and what is wrong. `default` is returned for a missing key where given."""
    v = doc
    for part in dotted.split("."):
        if not isinstance(v, dict):
            raise ValueError(f"key {dotted!r}: {part!r} sits under something that is not an object")
        if part not in v:
            if default is KeyError:
                raise ValueError(f"key {dotted!r} is missing")
            return default
        v = v[part]
    if v is None and default is not KeyError:           # JSON null where a default exists: not given
        return default
    ok = {"dict": isinstance(v, dict), "str": isinstance(v, str), "list": isinstance(v, (list, tuple, np.ndarray)),
          "int": isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0,
          "number": isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v),
          "positive": isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0}[kind]
    if not ok:
        what = {"dict": "an object", "str": "a string", "list": "a list", "int": "a non-negative integer", "number": "a finite number",
                "positive": "a positive number"}[kind]
        raise ValueError(f"key {dotted!r} = {json_repr(v)}: expected {what}")
    return v


def json_repr(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


PRODUCT_CHECK_RTOL = 1e-6
"""The stored products must equal those of the stored coefficients at t_ref_c to this relative tolerance (the
document was written with 17 digits): a larger difference means an edited or mismatched fit.json."""


def from_fit_document(doc: dict, source: str) -> FittedDevice:
    """Build a `FittedDevice` from a parsed fit.json; `ValueError` names the key that is missing or malformed.

    The schema read here: ``temperature_model`` {kind, degree, t_ref_c, t_scale_c, t_lo_c, t_hi_c, smoothing,
    basis_coefficients.matrix (6 × n_basis, finite)}, ``products`` (the six, each with a finite ``value``, equal
    to the coefficients' products at t_ref_c), optional ``site`` {latitude_deg, earth_rate_dps},
    ``fit.sample_rate_hz``, ``temperature_c`` {min, max} and ``noise``.
    """
    from .model import PRODUCT_NAMES

    if not isinstance(doc, dict):
        raise ValueError("the document is not a JSON object")
    kind = doc_value(doc, "temperature_model.kind", "str")
    if kind not in ("poly", *SPLINE_KINDS):
        raise ValueError(f"key 'temperature_model.kind' = {kind!r}: expected 'poly', 'spline' or 'invspline'")
    tm = TemperatureModel(kind, int(doc_value(doc, "temperature_model.degree", "int")),
                          float(doc_value(doc, "temperature_model.t_ref_c")),
                          float(doc_value(doc, "temperature_model.t_scale_c", "positive")),
                          float(doc_value(doc, "temperature_model.t_lo_c", default=0.0)),
                          float(doc_value(doc, "temperature_model.t_hi_c", default=1.0)),
                          float(doc_value(doc, "temperature_model.smoothing", default=0.0)),
                          float(doc_value(doc, "temperature_model.knee_c", default=0.0)),
                          float(doc_value(doc, "temperature_model.knee_width_c", default=0.0)))
    if tm.knee_width_c < 0:
        raise ValueError(f"key 'temperature_model.knee_width_c' = {tm.knee_width_c}: expected >= 0 (0: no knee)")
    doc_value(doc, "temperature_model.basis_coefficients", "dict")
    matrix = doc_value(doc, "temperature_model.basis_coefficients.matrix", "list")
    try:
        coef = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("key 'temperature_model.basis_coefficients.matrix': expected a matrix of numbers") from None
    if tm.kind == "poly" and tm.has_knee and coef.shape == (6, tm.n_basis - 2):
        raise ValueError("key 'temperature_model.basis_coefficients.matrix': a knee of four columns on a polynomial, "
                         "written by gyroid before 2026-12-24 (it has six now: gyroid.temperature.KNEE_COLUMNS); "
                         "fit the logs again")
    if coef.shape != (6, tm.n_basis) or not np.all(np.isfinite(coef)):
        raise ValueError(f"key 'temperature_model.basis_coefficients.matrix': expected a finite 6 x {tm.n_basis} "
                         f"matrix, got shape {coef.shape}")
    doc_value(doc, "products", "dict")
    stored = np.array([doc_value(doc, f"products.{n}.value") for n in PRODUCT_NAMES])
    site = doc_value(doc, "site", "dict", default={})
    lat = site.get("latitude_deg")
    if lat is not None:
        doc_value(doc, "site.latitude_deg")
    sample_rate = doc_value(doc, "fit.sample_rate_hz", "positive", default=None)
    t_lo = float(doc_value(doc, "temperature_c.min", default=tm.t_ref_c))
    t_hi = float(doc_value(doc, "temperature_c.max", default=tm.t_ref_c))
    dev = FittedDevice(source, tm, coef, dict(doc_value(doc, "noise", "dict", default={})), lat,
                       float(doc_value(doc, "site.earth_rate_dps", default=0.0) or 0.0), sample_rate,
                       (min(t_lo, t_hi), max(t_lo, t_hi)))
    ours = np.array([float(v) for v in dev.products(tm.t_ref_c)])
    bad = np.abs(ours - stored) > PRODUCT_CHECK_RTOL * np.maximum(np.abs(ours), 1e-300)
    if bad.any():
        n = PRODUCT_NAMES[int(np.argmax(bad))]
        raise ValueError(f"key 'products.{n}.value' = {stored[int(np.argmax(bad))]:.6g} is not the product of the "
                         f"stored coefficients ({ours[int(np.argmax(bad))]:.6g}): the document was edited or mixed up")
    return dev


def as_device(model) -> FittedDevice:
    """A `FittedDevice` from a `FittedDevice` or a `gyroid.fitting.FitResult` (its ``device()``)."""
    return model.device() if hasattr(model, "device") and callable(model.device) else model

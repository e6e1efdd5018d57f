"""Least-squares identification of the differential-mode model from turntable plateaus.

Estimator
---------
The data are the plateau means m_i = (z̄_x, z̄_y) of `Plateaus` (settling dropped). Their model is
seed eq. (12) at the plateau's wave angle and total rate Ω_i = table rate + Ω_E sin φ. The fit is
generalised least squares over all plateaus at once,

    χ²(p) = eᵀ C⁻¹ e,      e = m − z(p; θ, Ω)  (2N values, ordered x_0, y_0, x_1, …),

solved by optimistix Dogleg (trust-region Gauss–Newton least squares) on the Cholesky-whitened residuals L⁻¹e (C = LLᵀ).
The noise model C (`gyroid.drift`) is

- white noise: S/n_i per plateau, S the pooled within-plateau sample covariance of (z_x, z_y)
  (so the channel correlation ρ is kept). Alone, this is the sample-level maximum-likelihood
  fit, and its errors are what `--white-noise-errors` reports;
- bias drift per channel: flicker (1/f, Allan floor F) and a random walk (density q) from the start
  of each file. They make the plateau means scatter about the model more than S/n_i says, and
  correlate the plateaus. (F, q) are estimated by maximum likelihood from the within-plateau Haar
  statistics and the REML of the plateau residuals together; fit and noise model are iterated to a
  fixed point.
With white noise F, q → 0 and the errors are the sample-level ones; with drift they grow to match
the real scatter of the plateau means, so they stay honest. Where the data see drift, its parameters
are themselves uncertain (one run shows a random walk only a few times over). Their posterior is then
sampled (`gyroid.drift.marginal_covariance`), and the fit is solved once more under the posterior-mean
plateau covariance V̄ = E[V_s] (`gyroid.drift.posterior_mean_drift`): its estimate's weights hedge over
the noise models the data allow, and (JᵀJ)⁻¹ under V̄ is that estimate's covariance averaged over the
posterior. ``plateau_cov`` and the adequacy checks are then under V̄.

Covariance and identifiability
------------------------------
Cov(free parameters) = (JᵀJ)⁻¹ with J the Jacobian of the whitened residuals at the optimum
(forward-mode JAX). Products and derived angles get their covariance by the delta method,
G Cov Gᵀ with G from JAX derivatives. Turntable data fix the five independent numbers in the six
products only (docs/physics.md §5). If the user fixes no non-zero parameter, the fit runs in the
internal gauge k = 1 and reports the products and derived quantities; the absolute parameters
are reported as not identifiable. Any one fixed non-zero parameter (``k=0.3``) pins the gauge.
"""

from __future__ import annotations

import contextvars
import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import numpy as np

from ._jax import jax, jnp, on_device, solver_status, status_code, traced_once
from ._threads import on_one_blas_thread
from .constants import DEG, earth_rate_dps
from .errors import InputError, OptionError
from .model import DERIVED_UNITS, PRODUCT_NAMES, PRODUCT_UNITS, Products, derived, outputs, products
from .params import GAUGE_POWER, PARAM_NAMES, PARAM_UNITS, Params, Spec, regauge
from .drift import (DENSE_WHITENING_MAX, ESTIMATOR, NOISE_KEYS, NoiseBasis, column_span, dense, estimate_drift,
                    marginal_covariance, plateau_covariance, posterior_mean_drift, white_covariance, uncertain_terms,
                    within_estimate, within_seen)
from .reduction import Plateaus
from .temperature import TemperatureModel, temperature_clusters

_PROGRESS = contextvars.ContextVar("gyroid_fit_progress", default=None)
"""The ``progress`` callback of the `fit` under way (None: silent); `_say` calls it."""


def _say(msg: str) -> None:
    """Report a step of a long fit (a candidate temperature model, a point of the lag profile) to `fit`'s
    ``progress`` callback, if any."""
    cb = _PROGRESS.get()
    if cb is not None:
        cb(msg)



class Solution(NamedTuple):
    """The optimum in the solver's own coordinates, for delta-method and posterior code.

    The free basis coefficients are ``y * scale`` at positions ``free_index`` of the flattened
    (6, n_basis) coefficient matrix ``fixed_flat`` (which holds the fixed values elsewhere);
    ``cov_y`` is the covariance of y.
    """

    y: np.ndarray
    scale: np.ndarray
    fixed_flat: np.ndarray
    free_index: tuple[int, ...]
    cov_y: np.ndarray
    jacobian: np.ndarray | None = None   # ∂(plateau means, ordered x_0, y_0, x_1, …)/∂y at the optimum [output],
    # reduced to a basis of its span where its columns are not independent (`gyroid.drift.column_span`: a modelled
    # transient's free chain-start states move a plateau's mean along one direction, two of them for order 2); the
    # checks that use it only project onto that span


@dataclass(frozen=True)
class FitResult:
    """Everything `fit_turntable` found (immutable). Arrays are numpy; covariances are over the listed names.

    ``products`` and ``derived`` are at the temperature model's T_ref; ``plateaus`` are the data it
    was fitted to and ``inputs`` the (file, sha256) pairs they came from.
    """

    params: Params
    spec: Spec
    gauge_spec: Spec
    identifiable: bool
    free_names: tuple[str, ...]
    cov_free: np.ndarray
    products: Products
    cov_products: np.ndarray
    derived: dict
    derived_stderr: dict
    noise: dict
    converged: bool
    message: str
    solver_steps: int
    n_iterations: int
    predicted: np.ndarray
    residuals: np.ndarray
    plateau_cov: np.ndarray
    earth_rate_dps: float
    latitude_deg: float | None
    n_samples: int
    rms: tuple[float, float]
    chi2: float
    dof: int
    condition_number: float
    timings_s: dict = field(default_factory=dict)
    temperature_model: TemperatureModel | None = None
    coef: np.ndarray | None = None
    param_stderr_ref: Params | None = None
    edf: float = 0.0
    solution: Solution | None = None
    plateaus: Plateaus | None = None
    inputs: tuple[tuple[str, str], ...] = ()
    selection_scores: dict = field(default_factory=dict)
    adequacy: tuple = ()
    scale_factor: dict = field(default_factory=dict)    # fitted SCALE_FACTOR_TERMS: name → (value, stderr) [1]
    scale_factor_cov: np.ndarray | None = None
    scale_factor_selection: dict = field(default_factory=dict)
    type_b_fn: object = field(default=None, repr=False, compare=False)   # computes `type_b_sensitivity` on demand
    type_b_cache: dict = field(default_factory=dict, repr=False, compare=False)
    type_b_inputs: dict = field(default_factory=dict)        # the Type B standard uncertainties given to `fit`
    transient: dict = field(default_factory=dict)   # modelled transient per channel: amplitude, tau_s (+ stderr)
    transient_coef: np.ndarray | None = None        # its shape coefficients in every plateau (N, 2, 2)
    thermal_lag: dict = field(default_factory=dict)  # `gyroid.thermal`: τ_th, its stderr and the test behind it
    coarser: "FitResult | None" = None   # a spline's fit with the next coarser knots (`spline_model_error`)
    knee_alternatives: tuple = ()        # fits at other knee places the data allow (`knee_place_error`)
    product_stderr: Products | None = None   # √diag(cov_products); NaN where it is indefinite (`stderr_along`)

    @property
    def type_b_sensitivity(self) -> dict:
        """Sensitivities of the products and derived quantities to the Type B inputs (`_type_b_sensitivity`),
        computed on first use."""
        if "value" not in self.type_b_cache:
            self.type_b_cache["value"] = self.type_b_fn() if self.type_b_fn is not None else {}
        return self.type_b_cache["value"]

    @property
    def steady_means(self) -> np.ndarray:
        """The plateau means with the fitted transient taken out, (N, 2) [output]: what the steady-state
        model (seed eq. 12) describes; the plateau means themselves when no transient is modelled."""
        if self.transient_coef is None:
            return self.plateaus.mean
        return self.plateaus.mean - (self.predicted - self.steady_predicted)

    steady_predicted: np.ndarray | None = None      # the model's steady outputs per plateau (N, 2)
    # ∂m/∂T (N, 2) of the model means where the lag filter's temperature error is correlated across plateaus
    # (`temperature_error_sandwich`; the adequacy checks' null covariance holds it too); None otherwise
    temperature_slopes: np.ndarray | None = None

    @property
    def param_stderr(self) -> Params:
        """Standard errors of the parameters at T_ref in this gauge (0 for fixed ones)."""
        return self.param_stderr_ref

    @property
    def plateau_stderr(self) -> np.ndarray:
        """Standard error of each plateau mean under the fitted noise model, (N, 2) [output].

        ``plateau_cov`` is the full (2N, 2N) covariance, ordered [x_0, y_0, x_1, …], or its (N, 2, 2) blocks where
        it is block-diagonal on more than `gyroid.drift.DENSE_WHITENING_MAX` plateaus (`gyroid.drift.dense`).
        """
        from .drift import diagonal_blocks

        return np.sqrt(diagonal_blocks(self.plateau_cov)[:, [0, 1], [0, 1]])

    def to_document(self, provenance: dict | None = None) -> dict:
        """The ``fit.json`` document (`gyroid.reports.fit_document`); by default with the provenance of a
        call from Python (inputs and their SHA-256, no command line)."""
        from .reports import fit_document
        from .reports import provenance as make_provenance

        return fit_document(self, provenance or make_provenance(self.inputs))

    def device(self):
        """This fit as a `gyroid.fitted.FittedDevice` (what noise, kalman, zero-search, schedule and design take)."""
        from .fitted import from_fit_document

        return from_fit_document(self.to_document(), self.inputs[0][0] if self.inputs else "<fit>")

    def summary(self) -> str:
        """A plain-text table of products, derived angles and parameters, with errors and units."""
        from .reports import fit_text

        return fit_text(self.to_document())

    def plot(self) -> dict:
        """The fit's figures (seed Figs. 3–4 and the residuals): name → matplotlib Figure."""
        from . import plots

        est = plots.per_angle_estimates(self.plateaus, self)
        return {"fig3_scale_factors": plots.scale_factor_figure(est, self),
                "fig4_biases": plots.bias_figure(est, self),
                "residuals": plots.residual_figure(self.plateaus, self)}


def _means(p, theta_deg, rate_dps):
    """Model plateau means (N, 2) for parameters p: (6,) or per plateau (6, N), `Params` order."""
    z_x, z_y = outputs(products(Params(*p)), theta_deg, rate_dps)
    return jnp.stack([z_x, z_y], axis=-1)


def whitened_residuals(p, theta_deg, rate_dps, mean, w):
    """W (m − z(p)) for parameters p ((6,) or (6, N)), plateau means m (N, 2), whitening W (`whiten_traced`)."""
    return whiten_traced(w, mean - _means(p, theta_deg, rate_dps))


def whiten_traced(w, e):
    """W e for plateau-mean residuals e (N, 2) in traced code: W dense (2N, 2N), (N, 2, 2) blocks, or a
    `gyroid.semiseparable.Whitener` (the result then in its plateau order)."""
    from .semiseparable import Whitener, whiten_traced as semiseparable

    if isinstance(w, Whitener):
        return semiseparable(w, e.ravel())
    return jnp.einsum("nij,nj->ni", w, e).ravel() if w.ndim == 3 else w @ e.ravel()


def whitener(C: np.ndarray, dense: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(L, W) with C = L Lᵀ and W = L⁻¹ for a plateau-mean covariance C (2N, 2N): as (N, 2, 2) blocks when C is
    block-diagonal (white noise: O(N) work, which a chamber log of thousands of plateaus needs), else dense.

    A `gyroid.semiseparable.DriftCovariance` (drift on more than `DENSE_WHITENING_MAX` plateaus) gives its O(N)
    factor, computed once per matrix (every candidate of a model selection is fitted under one reference
    covariance): (`Lower`, `Whitener`)."""
    from .semiseparable import DriftCovariance, Lower, Whitener

    if isinstance(C, DriftCovariance):
        return Lower(C.factor), Whitener(C.factor)
    if C.ndim == 3:                 # already (N, 2, 2) blocks
        L = np.linalg.cholesky(C)
        return L, np.linalg.inv(L)
    n = C.shape[0] // 2
    i = np.arange(n)
    blocks = C.reshape(n, 2, n, 2)[i, :, i, :]
    if not dense and np.count_nonzero(C) <= np.count_nonzero(blocks):
        L = np.linalg.cholesky(blocks)
        return L, np.linalg.inv(L)
    from scipy.linalg import lapack

    from ._threads import one_blas_thread

    with one_blas_thread():
        L = np.linalg.cholesky(C)
        W, info = lapack.dtrtri(L, lower=1)     # L⁻¹ in place of a solve against I: 3.7× faster at 4 000², no I
    if info != 0:
        raise np.linalg.LinAlgError(f"the plateau covariance's Cholesky factor is singular (dtrtri info {info})")
    return L, W


def times(M: np.ndarray, v: np.ndarray, transpose: bool = False) -> np.ndarray:
    """M v (or Mᵀ v) for M dense (2N, 2N), (N, 2, 2) blocks or the semiseparable `Lower` and `Whitener`
    (`whitener`); v (2N,) or (2N, k)."""
    from . import semiseparable as ss

    if isinstance(M, ss.Whitener):
        return (ss.whiten_transpose if transpose else ss.whiten)(M.factor, v)
    if isinstance(M, ss.Lower):
        if transpose:
            raise NotImplementedError("Gᵀ v of a semiseparable factor")
        return ss.lower_times(M.factor, v)
    if M.ndim == 2:
        return (M.T if transpose else M) @ v
    vv = np.asarray(v).reshape(M.shape[0], 2, -1)
    out = np.einsum("nji,njk->nik" if transpose else "nij,njk->nik", M, vv)
    return out.reshape(np.shape(v))


def _coef(y, scale, fixed_flat, free_index, n_basis):
    """Coefficient matrix (6, n_basis) from the free, scaled vector y (fixed rows hold [value, 0, …]); in numpy
    when nothing is traced (a jitted version compiled once per model shape: 8 programs in one `gyroid lut`)."""
    if any(isinstance(a, jax.core.Tracer) for a in (y, scale, fixed_flat)):
        return jnp.asarray(fixed_flat).at[jnp.asarray(free_index)].set(y * scale).reshape(6, n_basis)
    c = np.array(fixed_flat, dtype=np.float64)
    c[list(free_index)] = np.asarray(y) * np.asarray(scale)
    return c.reshape(6, n_basis)


def sensed_rate(rate_dps, rate_basis, sf_coef):
    """The rate the gyro senses, Ω + Σ_j s_j φ_j(Ω) [°/s] (`SCALE_FACTOR_TERMS`); Ω itself without terms."""
    return rate_dps + rate_basis @ sf_coef


SCALE_FACTOR_TERMS = {
    "quadratic": ("Omega^2/(100 deg/s)", lambda r: r**2 / 100.0),
    "cubic": ("Omega^3/(100 deg/s)^2", lambda r: r**3 / 1e4),
    "asymmetry": ("|Omega|/2", lambda r: np.abs(r) / 2.0),
}
"""Scale-factor nonlinearity and asymmetry (IEEE Std 1431): the sensed rate is Ω + s₂Ω²/(100 °/s) +
s₃Ω³/(100 °/s)² + (a/2)|Ω| in both channels, so the scale factor is (1 ± a/2) higher for Ω ≷ 0 and
curves with |Ω|; s₂, s₃, a are dimensionless (first order in the small coefficients)."""
SF_SCALE = 1e-3
"""Solver scale of the scale-factor coefficients."""


def identifiable_scale_factor_terms(pl: Plateaus, earth_rate_dps: float) -> tuple[str, ...]:
    """The `SCALE_FACTOR_TERMS` a plan can separate, in their order: a term is kept when its values at the
    plan's distinct rates Ω (table rate + Earth rate, rest included) are independent of the bias, the linear
    scale factor and the terms kept before it. n distinct rates identify at most n − 2 terms: +90, −90 and
    +30 °/s identify one (the quadratic; |Ω| is the same even function there), ±30 and ±90 °/s two (quadratic
    and cubic), the same with rest plateaus all three."""
    from .reduction import rate_magnitudes

    rates = [0.0] if np.any(pl.table_rate_dps == 0) else []
    for sign in (1.0, -1.0):
        rates += [sign * m for m in rate_magnitudes(dataclasses.replace(
            pl, table_rate_dps=np.where(sign * pl.table_rate_dps > 0, pl.table_rate_dps, 0.0)))]
    omega = np.asarray(rates) + earth_rate_dps
    cols = [np.ones_like(omega), omega]
    kept = []
    for name, (_, phi) in SCALE_FACTOR_TERMS.items():
        trial = np.column_stack(cols + [phi(omega)])
        trial = trial / np.maximum(np.linalg.norm(trial, axis=0), 1e-300)
        sv = np.linalg.svd(trial, compute_uv=False)
        if len(omega) >= trial.shape[1] and sv[-1] > 1e-6 * sv[0]:
            cols.append(phi(omega))
            kept.append(name)
    return tuple(kept)


class TransientChain(NamedTuple):
    """What `transient_means` needs of the plateaus: 1 where plateau i follows i − 1 without a break
    (`gyroid.settling.joined`), (N,); the propagators P_i of the transient's shape coefficients over the
    time from the previous set-point change to this one (`gyroid.settling.mode_propagator`), (N, 2, 2, 2)
    (plateau, channel, 2 × 2); the mean of each shape over the kept samples
    (`gyroid.settling.mode_window_means`), (N, 2, 2)."""

    joined: jnp.ndarray
    prop: jnp.ndarray
    window: jnp.ndarray
    shape: jnp.ndarray      # (α₀, β₀) per channel (2, 2): the step response's coefficients (`_transient_of`)
    obs: jnp.ndarray        # (N, 2, 2) each plateau's own shape coefficients ĉ_i (`gyroid.settling.shape_coefficients`)
    obs_weight: jnp.ndarray  # (N, 2, 2, 2) their whitening Rᵀ/σ, G_i = R Rᵀ (`transient_rows`)
    row_mix: jnp.ndarray | None = None    # (R, 2N) and (R, R): the rows whitened jointly with the means under the
    row_white: jnp.ndarray | None = None  # drift (`transient_joint`); None: the rows as they are (white noise)
    start_map: jnp.ndarray | None = None  # (N, 2, 2, S): the free shape coefficients where a chain starts (`_initial_of`)
    # a ramp inside the plateaus (`ramp_terms`): the slope b (N, 2) [output/s] of each plateau's steady output, what
    # the step into each plateau gains from it (N, 2) [output], and −A⁻ᵀ per channel (2, 2, 2) [s] (the shapes' ODE)
    slope: jnp.ndarray | None = None
    step_offset: jnp.ndarray | None = None
    ramp_map: jnp.ndarray | None = None


jax.export.register_namedtuple_serialization(TransientChain, serialized_name="gyroid.fitting.TransientChain")


def transient_chain(pl: Plateaus, sigma, modes=None, shift=None) -> TransientChain:
    """The `TransientChain` of plateaus whose means keep the transient (``pl.transient_modelled``); `sigma`
    (2,): the white per-sample noise; `modes` ((τ, w², β/α) per channel) replaces the log's measured ones and
    `shift` (2, 2) moves (log τ, w²) of the plateaus' own coefficients (the propagation of their uncertainty)."""
    from .settling import joined, mode_propagator, mode_window_means

    tr = pl.transient
    jn = chain_joined(pl)
    # across a break the gap means nothing (a second file's clock may restart at 0: e^{+|g|/τ} overflowed, and
    # inf·0 made the chain NaN, a traceback on two files of full sweeps in a review)
    gap = np.where(jn, np.diff(pl.t_start_s, prepend=pl.t_start_s[0]), 0.0)
    prop, window, shape = np.zeros((len(pl), 2, 2, 2)), np.zeros((len(pl), 2, 2)), np.zeros((2, 2))
    for c in (0, 1):
        if tr.tau_s[c] <= 0:
            continue
        a0, b0 = tr.coefficients(c)
        tau, w2, ratio = modes[c] if modes is not None else (tr.tau_s[c], tr.omega2[c], b0 / a0 if a0 else 0.0)
        prop[:, c] = mode_propagator(gap, tau, w2, tr.order[c]) * jn[:, None, None]
        window[:, c] = mode_window_means(pl.t_kept_s - pl.t_start_s, pl.n, tr.sample_s, tau, w2, tr.order[c])
        if pl.transient_window is not None:     # at the samples' own times (rows missing: uneven), to first order
            window[:, c] += pl.transient_window[:, c] - mode_window_means(
                pl.t_kept_s - pl.t_start_s, pl.n, tr.sample_s, tr.tau_s[c], tr.omega2[c], tr.order[c])
        shape[c] = (a0, a0 * ratio) if tr.order[c] == 2 else (a0, 0.0)
    obs = pl.transient_obs + (np.einsum("ncij,cj->nci", pl.transient_obs_grad, shift) if shift is not None else 0.0)
    weight = np.zeros((len(pl), 2, 2, 2))
    for c in (0, 1):
        o = tr.order[c]
        if tr.tau_s[c] <= 0:
            continue
        G = pl.transient_obs_gram[:, c, :o, :o]
        ok = np.linalg.det(G) > 0
        R = np.linalg.cholesky(np.where(ok[:, None, None], G, np.eye(o)))
        weight[:, c, :o, :o] = np.swapaxes(R, 1, 2) * ok[:, None, None] / sigma[c]
    slope, step_offset, ramp_map = ramp_terms(pl, jn, modes)
    return TransientChain(on_device(np.asarray(jn, dtype=np.float64)), on_device(prop), on_device(window),
                          on_device(shape), on_device(obs), on_device(weight), start_map=on_device(chain_starts(pl, jn)),
                          slope=on_device(slope), step_offset=on_device(step_offset), ramp_map=on_device(ramp_map))


def ramp_terms(pl: Plateaus, jn: np.ndarray, modes=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The loop's response to a ramp of the steady output inside the plateaus (a chamber ramp: b = ∂m/∂T · dT/dt,
    ``pl.trend_removed``, `_detrend`), for `transient_state` and `transient_means`.

    The loop filters the whole steady output, L_i + b_i (t − t̄_i) on plateau i (t̄_i its kept samples' mean time,
    where the level L_i is taken), not the levels alone. With the shapes' ODE u′ = A u (`gyroid.settling.mode_shapes`:
    A = [[−1/τ, −w²], [1, −1/τ]]; order 1, −1/τ) the unit step response is 1 − a·u, the unit ramp response its
    integral t + q₁ − q·u with q = A⁻ᵀ a (`gyroid.settling.mode_ramp_map`): a slope change Δb at a set-point change adds −Δb q to the shape
    coefficients, the jump there is between the ramp's values at the change, E_{i−1} − S_i = L_{i−1} − L_i +
    b_{i−1}(t_i − t̄_{i−1}) − b_i (t_i − t̄_i), and every plateau mean holds b_i q₁ (−b_i times the loop's delay,
    a τ for a first order). The plateaus' own coefficients lose the trend itself (`gyroid.reduction.detrended`).
    Left out (a step model of the levels alone), a 2 s loop on a 2 °C/min ramp failed ``heating_cooling`` at p
    3e−5 to 6e−5 on two of three logs (the heating and cooling trends in the plateaus' own coefficients), and at
    8 °C/min ``settling_model`` too. Returns (slope (N, 2), step offset (N, 2), −A⁻ᵀ (2, 2, 2)); zeros without a
    trend."""
    from .settling import mode_ramp_map

    tr = pl.transient
    N = len(pl)
    ramp_map = np.zeros((2, 2, 2))
    for c in (0, 1):
        if tr.tau_s[c] > 0:
            tau, w2 = (modes[c][0], modes[c][1]) if modes is not None else (tr.tau_s[c], tr.omega2[c])
            ramp_map[c] = mode_ramp_map(tau, w2, tr.order[c])
    b = pl.trend_removed
    if b is None or not np.any(b):
        return np.zeros((N, 2)), np.zeros((N, 2)), ramp_map
    b = np.asarray(b, dtype=np.float64)
    t_mean = pl.t_kept_s + 0.5 * pl.kept_s * (pl.n - 1) / np.maximum(pl.n, 1)
    off = np.zeros((N, 2))
    off[1:] = b[:-1] * (pl.t_start_s[1:] - t_mean[:-1])[:, None] - b[1:] * (pl.t_start_s[1:] - t_mean[1:])[:, None]
    return b, off * np.asarray(jn, dtype=np.float64)[:, None], ramp_map


def chain_joined(pl: Plateaus) -> np.ndarray:
    """(N,) True where the transient's chain runs on from the previous plateau (`gyroid.settling.joined`) and the
    set-point change is known to a sample: where the rows at the change are missing (`gyroid.settling.change_in_hole`:
    a gap beyond the log's usual one, which a logger's trim after every change may set), the change lies somewhere in
    the hole, and the chain starts afresh there (`chain_starts`: its state free, pinned by the plateau's own
    coefficients). A ringing loop whose first row was lost on one plateau of 82 had that mean 99σ off."""
    from .settling import change_in_hole, joined

    jn = joined(pl.file, pl.t_start_s, pl.t_kept_s + pl.kept_s)
    return jn & ~change_in_hole(pl.t_start_s, pl.t_kept_s + pl.kept_s - pl.kept_s / np.maximum(pl.n, 1),
                                 pl.kept_s / np.maximum(pl.n, 1), jn)


def chain_starts(pl: Plateaus, jn: np.ndarray) -> np.ndarray:
    """(N, 2, 2, S): where the transient's chain starts (the first plateau of a file, or one after a gap:
    ``joined`` false), its shape coefficients are free, one per shape and modelled channel (S in all): the state
    the loop was in when the log began is not in the log. Taken as settled there, a log whose loop started from
    rest (a filter from zero state, as a simulator or a logger started with the table) left its first plateau's
    transient in the fit: D_x·d_xx 4.5–5.4σ off on a 1 s loop, `rate_sign` and `settling_model` failing. The
    plateau's own coefficients ĉ (its samples) pin these states, so a settled start costs little."""
    tr = pl.transient
    cols = [(i, c, k) for i in np.flatnonzero(~np.asarray(jn, dtype=bool)) for c in (0, 1) if tr.tau_s[c] > 0
            for k in range(tr.order[c])]
    out = np.zeros((len(pl), 2, 2, len(cols)))
    for j, (i, c, k) in enumerate(cols):
        out[i, c, k, j] = 1.0
    return out


def _initial_of(y_tr, chain, n_channels: int):
    """The free chain-start states (N, 2, 2) from the solver's transient coordinates after the `n_channels` scales."""
    return jnp.einsum("nckj,j->nck", chain.start_map, y_tr[n_channels:])


TRANSIENT_JOINT_MAX = 1000
"""`transient_joint` up to this many plateaus: its matrices are (2N·channels)², 128 MB each at 1 000 plateaus with
two channels; beyond, the rows are only scaled by their own scatter (`transient_rows_sigma`). On 640 plateaus of
30 s with flicker and a 6 s loop (four logs): every |z| ≤ 2.4, no check failed."""

TRANSIENT_JOINT_BLOCKS = 16
"""Blocks per plateau in which `transient_joint` takes the drift's covariance (the shapes' block means exact)."""


def transient_joint(pl: Plateaus, drift: dict, w: np.ndarray, sigma: np.ndarray, channels) -> tuple[np.ndarray, np.ndarray]:
    """The plateaus' own transient coefficients whitened jointly with the means, under the drift (F, q).

    Slow noise d(t) inside plateau i moves its shape coefficients ĉ_i = G_i⁻¹ Σ_k (u_k − ū) z_k by
    G_i⁻¹ h_i, h_i = Σ_k (u_k − ū) d_k: a contrast of the drift early against late in the plateau, which the
    white σ² G_i⁻¹ leaves out (flicker of half the white noise on 30 s plateaus: 5.8 times the white spread),
    and which is correlated with the means of the plateau and its neighbours (−0.16 with the next one's, +0.20
    with the previous one's, −0.16 with the next contrast: 400 replicates of `data_synth` flicker). In the rows'
    coordinates ρ_i = R_iᵀ(ĉ_i − v_i)/σ (G_i = R_i R_iᵀ) the drift part is R_i⁻¹ h_i/σ. Each plateau is cut into
    `TRANSIENT_JOINT_BLOCKS` blocks of samples; h_i ≈ Σ_b n_b (ū_b − ū) d̄_b (the shapes' block means exact,
    `gyroid.settling.mode_window_means`; what is lost is the drift's correlation with the shapes inside a
    block), and the block means' covariance K is the drift's (`gyroid.drift.run_drift_gram`). With T the
    map from block means to (means, rows) of a channel, T K Tᵀ gives the rows' covariance I + D and their
    covariance X with the means. For [e; ρ] of covariance [[C, X], [Xᵀ, I + D]] and W = L⁻¹ the means'
    whitener (C = L Lᵀ): the whitened rows are B (ρ − A W e), A = (W X)ᵀ, B = chol(I + D − A Aᵀ)⁻¹, and the
    means' rows stay W e. Returns (A (R, 2N), B (R, R)), R = 2N per modelled channel (`transient_rows`)."""
    from .drift import _span_s, file_origins, flicker_taus, run_drift_gram
    from .settling import mode_window_means

    tr = pl.transient
    N, nb = len(pl), TRANSIENT_JOINT_BLOCKS
    n = pl.n.astype(np.int64)
    cnt = (n[:, None] // nb + (np.arange(nb)[None, :] < (n % nb)[:, None])).astype(np.float64)     # (N, B)
    first = np.concatenate([np.zeros((N, 1)), np.cumsum(cnt, axis=1)[:, :-1]], axis=1)
    dt = pl.kept_s / pl.n
    start = pl.t_kept_s[:, None] + first * dt[:, None]
    length = np.maximum(cnt * dt[:, None], 1e-12)
    origin = file_origins(pl)
    taus = flicker_taus(float(pl.kept_s.min()), _span_s(pl))
    R_all = 2 * N * len(channels)
    X, D = np.zeros((2 * N, R_all)), np.zeros((R_all, R_all))
    idx = np.arange(N)
    for k, (c, order) in enumerate(channels):
        ch = "xy"[c]
        f, q = float(drift.get(f"flicker_{ch}", 0.0)), float(drift.get(f"rw_{ch}", 0.0))
        if f <= 0 and q <= 0:
            continue
        u = mode_window_means((pl.t_kept_s - pl.t_start_s)[:, None] + first * dt[:, None], np.maximum(cnt, 1.0),
                              tr.sample_s, tr.tau_s[c], tr.omega2[c], tr.order[c])[..., :order]       # (N, B, o)
        ubar = np.einsum("nb,nbo->no", cnt, u) / n[:, None]
        H = cnt[..., None] * (u - ubar[:, None, :])                                                   # (N, B, o)
        G = pl.transient_obs_gram[:, c, :order, :order]
        ok = np.linalg.det(G) > 0
        Rl = np.linalg.cholesky(np.where(ok[:, None, None], G, np.eye(order)))
        rows = np.linalg.solve(Rl, np.swapaxes(H, 1, 2)) * ok[:, None, None] / sigma[c]               # (N, o, B)
        # each plateau's blocks weighted into its mean (first column) and its rows
        U = np.concatenate([(cnt / n[:, None])[..., None], np.swapaxes(rows, 1, 2)], axis=2)         # (N, B, 1 + o)
        T = run_drift_gram(start, length, pl.file, origin, f, q, taus, U)                            # (N, 1+o, N, 1+o)
        slots = 2 * N * k + (2 * idx[:, None] + np.arange(order)[None, :]).ravel()    # the rows of `transient_rows`
        X[np.ix_(2 * idx + c, slots)] = T[:, 0, :, 1:].reshape(N, N * order)
        D[np.ix_(slots, slots)] = T[:, 1:, :, 1:].reshape(N * order, N * order)
    A = times(w, X).T
    # B = chol(I + D − A Aᵀ)⁻¹ from its lower triangles (`syrk`, `potrf`, `trtri`): a general inverse of the
    # (R, R) factor had taken 3.7 of 7 s a call at 930 plateaus
    from scipy.linalg import blas, lapack

    S22 = np.eye(R_all) + D - blas.dsyrk(1.0, A, lower=1)
    Lb, info = lapack.dpotrf(S22, lower=1, clean=1)
    if info == 0:
        Lb, info = lapack.dtrtri(Lb, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"transient_joint: the rows' covariance is not positive definite (LAPACK info {info})")
    return A, Lb


def transient_rows_sigma(r: np.ndarray, first: int, n: int, channels, sigma: np.ndarray, white: np.ndarray) -> np.ndarray:
    """The per-channel σ that whitens the plateaus' own transient coefficients (`transient_rows`), from their
    residual rows r[first:] at a fit made with `sigma` (ρ = their rows): σ √(Σρ²/(n_rows − 1)) where that
    exceeds the white σ beyond chance (`TRANSIENT_ROWS_P`), else the white σ. Under white noise Cov(ĉ_i) = σ² G_i⁻¹
    and the rows have unit variance; flicker or a walk inside the plateaus moves ĉ_i too (the shapes are slow), by
    more than the white noise on long plateaus: weighted as white, those rows set the transient's size, and with it
    k·D, by their noise (z of 5–11 over five flicker logs with a 6 s loop on 30 s plateaus; their rows' scatter
    there is 4.5–6 σ)."""
    from scipy.special import chdtrc

    out = np.array(white, dtype=np.float64)
    k = first
    for c, order in channels:
        rows = r[k:k + 2 * n].reshape(n, 2)[:, :order]
        k += 2 * n
        used = np.count_nonzero(rows)
        chi2 = float(np.sum(rows**2)) * (sigma[c] / white[c]) ** 2        # the rows' χ² at the white σ
        if used > 1 and chdtrc(used - 1, chi2) < TRANSIENT_ROWS_P:
            out[c] = white[c] * math.sqrt(chi2 / (used - 1))
    return out


TRANSIENT_ROWS_P = 1e-3
"""`transient_rows_sigma` leaves the white σ unless the rows' χ² at it passes this tail probability: on white-noise
logs their scatter is 1.0–1.2 σ (the shape's own estimate moves them), which the fit's shape covariance covers."""


def _chain_step(v, x):
    d, amplitudes, P, start, ramp = x
    v = d[:, None] * amplitudes + jnp.einsum("ckl,cl->ck", P, v) + start + ramp
    return v, v


def _ramp_q(amplitudes, chain: TransientChain):
    """q = A⁻ᵀ a per channel (2, 2) [output·s per output/s] (`ramp_terms`)."""
    return -jnp.einsum("ckl,cl->ck", chain.ramp_map, amplitudes)


@jax.jit
def transient_state(levels, amplitudes, chain: TransientChain, initial=None):
    """The shape coefficients v_i (N, 2, 2) of the transient in every plateau (`transient_means`); `initial`
    (N, 2, 2): the free states where a chain starts (`_initial_of`), zero elsewhere (None: all zero)."""
    steps = jnp.concatenate([jnp.zeros((1, 2)), levels[:-1] - levels[1:]]) * chain.joined[:, None] + chain.step_offset
    amps = jnp.broadcast_to(amplitudes, (len(steps), 2, 2))
    start = jnp.zeros((len(steps), 2, 2)) if initial is None else initial
    # a slope change Δb at a set-point change: −Δb q (the loop's ramp response, `ramp_terms`)
    dslope = jnp.concatenate([jnp.zeros((1, 2)), chain.slope[1:] - chain.slope[:-1]]) * chain.joined[:, None]
    ramp = -dslope[:, :, None] * _ramp_q(amplitudes, chain)[None]
    return jax.lax.scan(_chain_step, jnp.zeros((2, 2)), (steps, amps, chain.prop, start, ramp))[1]


def transient_rows(levels, amplitudes, chain: TransientChain, initial=None):
    """The plateaus' own measurement of their transient, as whitened residual rows: Rᵢᵀ(ĉ_i − v_i)/σ per
    channel and plateau, (N, 2, 2), v_i the model's shape coefficients (`transient_state`). ĉ_i (the shape
    coefficients fitted to plateau i's kept samples) is independent of that plateau's mean under white
    noise, with Cov = σ² G_i⁻¹; without these rows the means alone would have to tell the transient's size
    from the rate term (the steps follow the table rate), and k·D would lose a factor 10 in precision."""
    v = transient_state(levels, amplitudes, chain, initial)
    return jnp.einsum("nckl,ncl->nck", chain.obs_weight, chain.obs - v)


@jax.jit
def transient_means(levels, amplitudes, chain: TransientChain, initial=None):
    """The control-loop transient's part of every plateau mean, (N, 2) [output].

    After each set-point change t_j the output moves from the previous level to the new one along the
    loop's step response: z(t) = L_i + Σ_{j ≤ i} Δ_j (α, β)·u(t − t_j), Δ_j = L_{j−1} − L_j (0 across a
    break), per channel, with u the shapes of `gyroid.settling.mode_shapes` (first order: e^{−x/τ} alone,
    α the fraction of each step still there at t_j: 1 for a loop logged from the change, e^{−T/τ} when the
    logger drops T s; second order: a damped oscillation or two real decays). The tail of every earlier
    change is kept: the shape coefficients at each change are v_i = Δ_i (α, β) + P_i v_{i−1} (P_i:
    `mode_propagator` over t_i − t_{i−1}), and plateau i's mean holds v_i · ū_i, ū_i the shapes' mean over
    its kept samples. `levels` (N, 2): the model's steady outputs; amplitudes (2, 2): (α, β) per channel. A ramp
    inside the plateaus adds its own terms (`ramp_terms`): b_i q₁ to every mean."""
    return (jnp.einsum("nck,nck->nc", chain.window, transient_state(levels, amplitudes, chain, initial))
            + chain.slope * _ramp_q(amplitudes, chain)[None, :, 0])


def _transient_of(y_tr, shape, channels):
    """(α, β) per channel (2, 2) from the solver's transient coordinates: one scale γ per modelled channel
    of `channels`, (α, β) = γ (α₀, β₀) with `shape` (2, 2) the log's (α₀, β₀). The shape itself (τ, w², β/α)
    is the log's (`gyroid.settling.refine`): the plateau means alone hardly see it (every plateau averages
    the same window of the response, so they fix one combination of α and β; τ shows only through the tail
    one plateau leaves in the next), while the kept samples fix it to parts in 10⁴–10³; its uncertainty
    is propagated by `_mode_covariance`."""
    amp = jnp.zeros((2, 2))
    for k, c in enumerate(channels):
        amp = amp.at[c].set(y_tr[k] * shape[c])
    return amp


def model_means(p, theta_deg, rate_dps, y_tr=None, chain=None, channels=()):
    """Model plateau means (N, 2): seed eq. (12) (`_means`) plus, when `channels` are modelled, the transient
    each plateau mean keeps (`transient_means`)."""
    m = _means(p, theta_deg, rate_dps)
    if channels:
        m = m + transient_means(m, _transient_of(y_tr, chain.shape, tuple(c for c, _ in channels)), chain,
                                _initial_of(y_tr, chain, len(channels)))
    return m


_model_means = partial(jax.jit, static_argnames=("channels",))(model_means)
"""`model_means` compiled once per plan shape: evaluated op by op outside a jit it compiled some forty
one-operation programs on a cold fit (about 2 s)."""


def _mode_covariance(pl, y, solve_args, sigma, J, *, free_index, channels, joint=None) -> np.ndarray:
    """What the uncertainty of the transient's shape adds to Cov(y): Σ_c D_c Σ_c D_cᵀ, Σ_c = Cov(log τ, w², β/α)
    of channel c (`gyroid.settling.refine`), D_c the linear response of the estimate to each shape
    parameter, δ = −(JᵀJ)⁻¹ Jᵀ ∂r/∂ψ (r: every residual row at the optimum, the plateaus' own transient
    coefficients moved with ψ too; J its Jacobian)."""
    tr = pl.transient
    gain = np.linalg.solve(J.T @ J, J.T)
    out = np.zeros((J.shape[1],) * 2)
    h = 1e-4
    base = [(tr.tau_s[k], tr.omega2[k], tr.coefficients(k)[1] / tr.amplitude[k] if tr.amplitude[k] else 0.0)
            for k in (0, 1)]
    for c, order in channels:
        D = []
        for j in ((0,) if order == 1 else (0, 1, 2)):
            moved = []
            for sgn in (1.0, -1.0):
                modes = list(base)
                tau, w2, ratio = modes[c]
                modes[c] = ((tau * math.exp(sgn * h), w2, ratio), (tau, w2 + sgn * h, ratio),
                            (tau, w2, ratio + sgn * h))[j]
                shift = np.zeros((2, 2))
                if j < 2:
                    shift[c, j] = sgn * h
                chain = transient_chain(pl, sigma, modes, shift)
                if joint is not None:
                    chain = chain._replace(row_mix=joint[0], row_white=joint[1])
                moved.append(np.asarray(_residual(y, *solve_args, chain, free_index=free_index, channels=channels)))
            D.append(-gain @ ((moved[0] - moved[1]) / (2 * h)))
        D = np.stack(D, axis=1)
        sel = [0] if order == 1 else [0, 1, 2]
        out += D @ np.asarray(tr.mode_cov[c])[np.ix_(sel, sel)] @ D.T
    return out


@partial(jax.jit, static_argnames=("free_index", "channels"))
def _residual(y, scale, fixed_flat, basis, theta_deg, rate_dps, mean, w, pen, rate_basis, chain=None, *, free_index,
              channels=()):
    """The whitened residual rows of the fit: W (m − z(y)) (2N), the penalty rows ``pen @ y`` of smoothing
    splines, and, when a transient is modelled, the plateaus' own transient coefficients (`transient_rows`,
    2N per modelled channel). y holds the free coefficients, then the scale-factor terms of `rate_basis`
    (N, n_sf), then one transient scale per channel in `channels` (`_transient_of`), then the free states where
    the transient's chain starts (`chain_starts`)."""
    nf = len(free_index)
    ns = nf + rate_basis.shape[1]
    p = _coef(y[:nf], scale, fixed_flat, free_index, basis.shape[1]) @ basis.T
    rate = sensed_rate(rate_dps, rate_basis, y[nf:ns] * SF_SCALE)
    steady = _means(p, theta_deg, rate)
    m, rows = steady, [pen @ y[:nf]]
    if channels:
        amps = _transient_of(y[ns:], chain.shape, tuple(c for c, _ in channels))
        start = _initial_of(y[ns:], chain, len(channels))
        m = steady + transient_means(steady, amps, chain, start)
        own = transient_rows(steady, amps, chain, start)
        own_rows = jnp.concatenate([own[:, c].ravel() for c, _ in channels])
    e = mean - m
    we = whiten_traced(w, e)
    if channels:
        if chain.row_mix is not None:          # whitened with the means under the drift (`transient_joint`)
            own_rows = chain.row_white @ (own_rows - chain.row_mix @ we)
        rows.append(own_rows)
    return jnp.concatenate([we] + rows)


BASIS_WIDTHS = (1, 16, 32, 64)
"""Temperature-basis widths that the solver and the grid evaluation are compiled for (`_padded`): a basis of m
functions is padded with zero columns to the next width and its extra coefficients are pinned at 0 by penalty
rows, so that a model selection over a dozen candidates compiles two shapes instead of one per candidate
(XLA compilation was 19 s of the 28 s of `gyroid lut` on the README's chamber log, about 1 s per shape
whatever its size; the padded solve costs microseconds more)."""



def _padded(free_index: tuple, m: int):
    """(M, padded free_index, positions of the real coefficients among the padded free ones) for a basis of m
    functions padded to M = the next of `BASIS_WIDTHS`; free_index holds whole rows i·m + j, j < m."""
    M = next((w for w in BASIS_WIDTHS if w >= m), m)
    params = sorted({i // m for i in free_index})
    real = np.array([k * M + j for k in range(len(params)) for j in range(m)], dtype=np.int64)
    return M, tuple(i * M + j for i in params for j in range(M)), real


def _pad_coefficients(y, scale, fixed_flat, m: int, M: int, real: np.ndarray, n_padded: int):
    """The free coefficients y, their scales and the flat (6·m) fixed vector in the padded layout (numpy: no
    eager JAX operation, each of which would compile for its shape)."""
    yp, sp = np.zeros(n_padded), np.ones(n_padded)
    yp[real], sp[real] = np.asarray(y), np.asarray(scale)
    fp = np.pad(np.asarray(fixed_flat).reshape(6, m), ((0, 0), (0, M - m))).ravel()
    return yp, sp, fp


def _solve(y0, scale, fixed_flat, basis, theta_deg, rate_dps, mean, w, pen, rate_basis, chain=None, *, free_index,
           max_steps, channels=()):
    """`_solve_jit` on the basis padded to a `BASIS_WIDTHS` width (the padded coefficients pinned at 0 by rows of
    their own, decoupled from the data: the solution is the unpadded one), the penalty rows padded to a
    square (so that polynomials and splines of one width share a compilation); returns what `_solve_jit`
    returns, in the unpadded layout. (Padding the plateaus to powers of two as well was measured: no gain
    over the test suite, 280 s against 284 s.)"""
    m = basis.shape[1]
    M, fi, real = _padded(free_index, m)        # also at M = m: the penalty is always (nfp, nfp), zero rows added
    nf, nfp = len(free_index), len(fi)
    yp, sp, fp = _pad_coefficients(np.asarray(y0)[:nf], scale, fixed_flat, m, M, real, nfp)
    y0p = np.concatenate([yp, np.asarray(y0)[nf:]])
    P = pen.shape[0]
    pad = np.setdiff1d(np.arange(nfp), real)
    penp = np.zeros((nfp, nfp))
    penp[:P, real] = np.asarray(pen)
    penp[P + np.arange(len(pad)), pad] = 1.0                      # pins: y_pad = 0, nothing else in their rows
    basisp = np.pad(np.asarray(basis), ((0, 0), (0, M - m)))
    args = (y0p, sp, fp, basisp, theta_deg, rate_dps, mean, w, penp, rate_basis, chain)
    normal = (2 * mean.shape[0] + nfp) * len(y0p) ** 2 > NORMAL_EQUATIONS_MIN
    yv, code, steps, jac, r = _solve_jit(*args, free_index=fi, max_steps=max_steps, channels=channels, normal=normal)
    result = solver_status(code)
    import optimistix as optx

    if normal and not bool(result == optx.RESULTS.successful):  # the normal equations square the condition number
        yv, code, steps, jac, r = _solve_jit(*args, free_index=fi, max_steps=max_steps, channels=channels)
        result = solver_status(code)
    yv, jac, r = np.asarray(yv), np.asarray(jac), np.asarray(r)
    n_data = 2 * mean.shape[0]
    rows = np.concatenate([np.arange(n_data + P), np.arange(n_data + nfp, r.shape[0])])
    cols = np.concatenate([real, np.arange(nfp, yv.shape[0])])
    return on_device(yv[cols]), result, steps, jac[rows][:, cols], r[rows]


NORMAL_EQUATIONS_MIN = 1e8
"""Above this many rows × columns² a Dogleg step solves the normal equations (Cholesky of JᵀJ) instead of a
QR of J: half the work and XLA's matrix product instead of its QR (a 5 400 × 600 spline fit of a soak log,
9 steps: 1.1 s against 1.9 s); a solve that does not succeed so is redone with QR."""


@traced_once
@partial(jax.jit, static_argnames=("free_index", "max_steps", "channels", "normal"))
def _solve_jit(y0, scale, fixed_flat, basis, theta_deg, rate_dps, mean, w, pen, rate_basis, chain=None, *, free_index,
               max_steps, channels=(), normal=False):
    """Dogleg least squares on the rows of `_residual` (the steps by QR of J, or by the normal equations).
    Returns the solution, the status (an `optimistix.RESULTS` code: `solver_status`), steps, J and residuals."""
    import lineax as lx
    import optimistix as optx

    def resid(y, args):
        return _residual(y, scale, fixed_flat, basis, theta_deg, rate_dps, mean, w, pen, rate_basis, chain,
                         free_index=free_index, channels=channels)

    solver = optx.Dogleg(rtol=1e-10, atol=1e-10, linear_solver=lx.Normal(lx.Cholesky()) if normal else lx.QR())
    sol = optx.least_squares(resid, solver, y0, max_steps=max_steps, throw=False)
    jac = jax.jacfwd(resid)(sol.value, None)
    return sol.value, status_code(sol.result), sol.stats["num_steps"], jac, resid(sol.value, None)


def linear_products(pl: Plateaus, rate_dps: np.ndarray) -> Products:
    """Unconstrained linear least-squares estimate of the six products (start point of the fit).

    z_x is linear in (k_D_y, D_x_d_xx, D_y_d_xy), z_y in (k_D_x, D_y_d_yy, D_x_d_xy) (seed eq. 12).
    """
    return _linear_chi2(pl, pl.theta_deg, rate_dps, pl.mean)[0]


def _linear_chi2(pl: Plateaus, theta_deg, rate_dps, mean, with_se: bool = False, swapped: bool = False):
    """`linear_products` of (θ, Ω, means), its white-noise χ² (per-channel variance from the pooled S) and,
    `with_se`, the white-noise standard errors of (k_D_x, k_D_y)."""
    S = pl.pooled_covariance()
    if swapped:
        S = S[::-1, ::-1]
    s2, c2 = np.sin(2 * theta_deg * DEG), np.cos(2 * theta_deg * DEG)
    ax = np.stack([-2 * s2 * rate_dps, c2, s2], axis=1)
    ay = np.stack([2 * c2 * rate_dps, s2, c2], axis=1)
    chi2, coef, se = 0.0, [], []
    if with_se and min(np.linalg.matrix_rank(ax), np.linalg.matrix_rank(ay)) < 3:
        return None, math.inf, (math.inf, math.inf)        # the plan cannot identify even the linear model
    for c, A in ((0, ax), (1, ay)):
        w = np.sqrt(pl.n / S[c, c])
        b = np.linalg.lstsq(A * w[:, None], mean[:, c] * w, rcond=None)[0]
        chi2 += float(np.sum(((A @ b - mean[:, c]) * w) ** 2))
        coef.append(b)
        se.append(np.sqrt(np.diag(np.linalg.pinv((A * w[:, None]).T @ (A * w[:, None])))))
    bx, by = coef
    q = Products(k_D_x=by[0], k_D_y=bx[0], D_x_d_xx=bx[1], D_y_d_yy=by[1], D_x_d_xy=by[2], D_y_d_xy=bx[2])
    return (q, chi2, (se[1][0], se[0][0])) if with_se else (q, chi2)


def check_conventions(pl: Plateaus, rate_dps: np.ndarray, source: str = "<log>") -> None:
    """Refuse a log whose conventions are not gyroid's (`InputError` naming the likely cause).

    Physically k > 0 and D_x, D_y > 0 (docs/physics.md §11), so both scale-factor products are positive
    and θ_MK lies in (0°, 45°). The linear least-squares products (each channel is linear in three of
    them, seed eq. 12) tell the classic mistakes apart, because each maps the data exactly onto the
    model with some signs flipped, or fits far better under its own hypothesis:
    - both k·D negative: the table-rate sign is reversed (or both outputs are inverted);
    - k_D_y alone negative: θ is measured the other way round (or z_x is inverted);
    - k_D_x alone negative: z_y is inverted;
    - the fit with z_x and z_y exchanged is far better: the channels are swapped;
    - the fit with θ read as radians is far better: the angles were logged in radians.
    """
    dof = max(2 * len(pl) - 6, 1)
    q, chi2, (se_x, se_y) = _linear_chi2(pl, pl.theta_deg, rate_dps, pl.mean, with_se=True)
    if q is None:
        return                                            # `_check_identifiable` names the problem
    if chi2 / dof > 25.0:
        alternatives = {"z_x and z_y look swapped (the fit with the two columns exchanged is far better)":
                        (pl.theta_deg, pl.mean[:, ::-1], True),
                        "theta_deg looks logged in radians (the fit with theta read as radians is far better)":
                        (pl.theta_deg / DEG, pl.mean, False)}
        for cause, (th, m, sw) in alternatives.items():
            _, alt = _linear_chi2(pl, th, rate_dps, m, swapped=sw)
            if alt < chi2 / 25.0:
                raise InputError(source, None, f"{cause}: chi2/dof {chi2 / dof:.3g} as logged, {alt / dof:.3g} "
                                               "so; fix the log (or its column map) and refit")
    kx, ky = q.k_D_x, q.k_D_y
    neg_x, neg_y = kx < -5 * se_x, ky < -5 * se_y          # clearly negative, not zero within the noise
    if not (neg_x or neg_y):
        return
    if neg_x and neg_y:
        cause = "the table-rate sign is reversed (or both outputs are inverted)"
    elif neg_y:
        cause = "theta is measured the other way round (or z_x is inverted)"
    else:
        cause = "z_y is inverted (its rate term has the wrong sign)"
    raise InputError(source, None, f"the scale-factor products come out negative (k_D_x = {kx:.4g}, k_D_y = {ky:.4g} "
                                   f"output/(deg/s); physically k > 0, D_x, D_y > 0 and theta_MK lies in 0..45 deg): "
                                   f"likely cause: {cause}")


def params_from_products(q: Products, spec: Spec) -> Params:
    """A point on the symmetry ridge of `q` that honours the first non-zero fixed value of `spec`."""
    big = max(abs(q.k_D_x), abs(q.k_D_y))
    dx = q.k_D_x / DEG if abs(q.k_D_x) > 1e-9 * big else big / DEG
    dy = q.k_D_y / DEG if abs(q.k_D_y) > 1e-9 * big else big / DEG
    p = Params(k=1.0, D_x=dx, D_y=dy, d_xx=q.D_x_d_xx / dx, d_yy=q.D_y_d_yy / dy,
               d_xy=0.5 * (q.D_x_d_xy / dx + q.D_y_d_xy / dy))
    for name, value in zip(PARAM_NAMES, spec.fixed):
        cur = getattr(p, name)
        if value is not None and value != 0.0 and cur != 0.0:
            p = regauge(p, (value / cur) ** getattr(GAUGE_POWER, name))
            break
    return Params(*(v if f is None else f for v, f in zip(p, spec.fixed)))


def _scales(p: Params, free_index) -> np.ndarray:
    v = np.abs(np.asarray(p, dtype=np.float64))
    groups = {0: [0], 1: [1, 2], 2: [1, 2], 3: [3, 4, 5], 4: [3, 4, 5], 5: [3, 4, 5]}
    s = np.array([max(v[i], 1e-3 * max(v[groups[i]].max(), 1e-300), 1e-300) for i in range(6)])
    return s[list(free_index)]


GRAM_COND_MAX = 1e6
"""`_check_identifiable` takes the condition number from JᵀJ up to this value (its eigenvalues resolve ratios
to about 1e−16 of the largest), and from the SVD of J beyond, where the 1e10 limit is tested."""


def _check_identifiable(J: np.ndarray, pl: Plateaus, source: str, temperature_columns: bool = False) -> float:
    """Condition number of the whitened Jacobian; an `InputError` when the plan cannot identify the model. From the
    eigenvalues of JᵀJ where that is well conditioned (√(λ_max/λ_min) ≤ `GRAM_COND_MAX`: exact to about 1e−10 there,
    and 3–6× cheaper than the SVD of a tall J, which took a quarter of a 5 142-plateau knee search), else from J's
    singular values."""
    if J.shape[0] >= J.shape[1] > 0:
        ev = np.linalg.eigvalsh(J.T @ J)
        if ev[0] > 0 and ev[-1] <= GRAM_COND_MAX**2 * ev[0]:
            return float(math.sqrt(ev[-1] / ev[0]))
    sv = np.linalg.svd(J, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 and J.shape[0] >= J.shape[1] else math.inf
    if cond > 1e10:
        raise _unidentifiable(pl, source, f"Jacobian condition number {cond:.2g}", temperature_columns)
    return cond


def _unidentifiable(pl: Plateaus, source: str, why: str, temperature_columns: bool) -> InputError:
    """The `InputError` of a plan that cannot identify the model (`_check_identifiable`), `why` in brackets."""
    thetas = ", ".join(f"{v:g}" for v in np.unique(pl.theta_deg)[:8])
    return InputError(source, None,
                      f"the log cannot identify the model ({why}): it needs two or more table rates at two or more wave "
                      f"angles off the electrodes (θ = {thetas} °)"
                      + ("; with a temperature model, each (angle, rate) setting at several temperatures (a plan swept "
                         "once through its angles during one ramp ties temperature to angle: cycle the settings "
                         "through the ramp, or use a lower degree)" if temperature_columns else ""))


@on_one_blas_thread
def plateau_basis(tm: TemperatureModel, pl: Plateaus) -> np.ndarray:
    """(N, n_basis): the temperature basis averaged over each plateau's (resonator) temperature
    (`TemperatureModel.averaged_basis`, `gyroid.thermal.plateau_temperature_variance`): on a ramp the plateau
    mean is the law's average over the plateau, which a law that bends inside it (a knee) moves."""
    from .thermal import plateau_temperature_variance

    if tm.n_basis == 1:
        return tm.basis(pl.temperature_c)
    return tm.averaged_basis(pl.temperature_c, plateau_temperature_variance(pl))


@on_one_blas_thread
def fit_turntable(
    pl: Plateaus,
    fixed: dict[str, float] | None = None,
    latitude_deg: float | None = None,
    max_steps: int = 200,
    max_noise_iterations: int = 8,
    excess_noise: bool = True,
    source: str = "<log>",
    temperature_model: TemperatureModel | None = None,
    noise_cov: np.ndarray | None = None,
    inputs=(),
    check_signs: bool = True,
    scale_factor_terms: tuple[str, ...] = (),
    drift_start: dict | None = None,
    start_coef: np.ndarray | None = None,
) -> FitResult:
    """Fit seed eq. (12) to plateau means; see the module docstring for the estimator.

    Parameters
    ----------
    pl : plateau statistics of the log(s).
    fixed : parameter name → value [SI units of `Params`]; one non-zero value pins the gauge.
        Fixed parameters are constant over temperature.
    latitude_deg : site latitude φ [°]; Ω_E sin φ is added to the table rate. None: no Earth rate.
    excess_noise : estimate the drift part of the noise model (honest errors under drift).
        False gives the white-noise (sample-level) errors, which are overconfident on real logs.
    temperature_model : each free parameter as a linear basis in T (`gyroid.temperature`);
        None is constant. Products and derived quantities are then reported at its T_ref.
    noise_cov : use this plateau-mean covariance ((2N, 2N), or (N, 2, 2) blocks: ``FitResult.plateau_cov``) instead
        of estimating one.
    check_signs : refuse logs whose sign conventions are not gyroid's (`check_conventions`).
    scale_factor_terms : names of `SCALE_FACTOR_TERMS` fitted beside the model (IEEE Std 1431).
    drift_start : a noise estimate (``noise["drift"]`` of an earlier fit of the same plateaus) to start from.
    start_coef : the coefficients (6, n_basis) [SI] of an earlier fit with the same temperature model and
        fixed parameters (``FitResult.coef``) to start the solver from (a profile over a nearby input: fewer
        steps); by default the linear products' estimate.
    """
    t0 = time.perf_counter()
    tm = temperature_model or TemperatureModel("poly", 0, float(np.mean(pl.temperature_c)), 1.0)
    m = tm.n_basis
    spec = Spec.from_dict(fixed)
    gspec = spec.with_gauge("k", 1.0)
    free_params = gspec.free_index
    free_index = tuple(i * m + j for i in free_params for j in range(m))
    omega_e = 0.0 if latitude_deg is None else earth_rate_dps(latitude_deg)
    rate = pl.table_rate_dps + omega_e
    basis = plateau_basis(tm, pl)

    if check_signs:
        check_conventions(pl, rate, source)
    p0 = params_from_products(linear_products(pl, rate), gspec)
    scale = np.repeat(_scales(p0, free_params), m)
    coef0 = np.array([tm.constant(v) for v in np.where([v is None for v in gspec.fixed], np.asarray(p0),
                                                       gspec.fixed_vector())])
    if start_coef is not None and np.shape(start_coef) == coef0.shape and np.all(np.isfinite(start_coef)):
        coef0 = np.where(np.array([v is None for v in gspec.fixed])[:, None], start_coef, coef0)
    D2 = tm.penalty()
    pen = math.sqrt(tm.smoothing) * np.kron(np.eye(len(free_params)), D2) if len(D2) else np.zeros((0, len(free_index)))
    fixed_flat = on_device(coef0.ravel())
    y = coef0.ravel()[list(free_index)] / scale
    sf_terms = tuple(scale_factor_terms)
    rate_basis = np.column_stack([SCALE_FACTOR_TERMS[t][1](rate) for t in sf_terms]) if sf_terms \
        else np.zeros((len(pl), 0))
    y = np.concatenate([y, np.zeros(len(sf_terms))])
    nf = len(free_index)
    ns = nf + len(sf_terms)
    channels, chain = (), None
    if pl.transient_modelled and pl.transient is not None:       # the means keep the transient: model it
        tr = pl.transient
        channels = tuple((c, tr.order[c]) for c in (0, 1) if tr.tau_s[c] > 0)
        obs_sigma = obs_white = np.sqrt(np.diag(pl.pooled_covariance()))
        chain = transient_chain(pl, obs_sigma)
        y = np.concatenate([y, np.ones(len(channels)), np.zeros(chain.start_map.shape[-1])])
    S = pl.pooled_covariance()
    if np.any(np.linalg.eigvalsh(S) <= 0):
        raise InputError(source, None, "the outputs do not vary within plateaus: cannot estimate the noise")
    jitter = None
    if pl.rate_var is not None or pl.theta_var is not None:     # measured inputs: their means' uncertainty
        from .drift import input_covariance

        p_0, h = on_device(coef0 @ basis.T), 1e-3
        d_rate, d_theta = ((np.asarray(_model_means(p_0, th + dth, r + dr)) - np.asarray(_model_means(p_0, th - dth, r - dr)))
                           / (2 * h) for th, r, dth, dr in ((pl.theta_deg, rate, 0.0, h), (pl.theta_deg, rate, h, 0.0)))
        jitter = input_covariance(pl, d_rate, d_theta)
    pl = dataclasses.replace(pl, input_cov=jitter)      # this fit's own (an earlier fit's plateaus carry theirs)
    noise_basis = NoiseBasis(pl, S, jitter)
    C = noise_basis.covariance(None) if noise_cov is None else noise_cov
    drift = None
    if drift_start and noise_cov is None and excess_noise:
        drift = {k: drift_start[k] for k in NOISE_KEYS}
        if drift_start.get("estimator") in LONG_LOG_ESTIMATORS:     # no marginal over its posterior
            drift.update(estimator=drift_start["estimator"], within_plateau=drift_start.get("within_plateau"))
        C = noise_basis.covariance(drift)
    scale_j = on_device(scale)
    args = (scale_j, fixed_flat, on_device(basis), on_device(pl.theta_deg), on_device(rate),
            on_device(pl.mean))
    steps_total, compile_s = 0, None
    joint = None
    for it in range(1, max_noise_iterations + 1):
        L, w = whitener(C, dense=len(pl) <= DENSE_WHITENING_MAX)
        if channels and drift and len(pl) <= TRANSIENT_JOINT_MAX and any(drift.get(k, 0.0) > 0 for k in NOISE_KEYS):
            joint = tuple(on_device(a) for a in transient_joint(pl, drift, w, obs_white, channels))
            obs_sigma = obs_white
            chain = transient_chain(pl, obs_sigma)._replace(row_mix=joint[0], row_white=joint[1])
        ts = time.perf_counter()
        y, result, steps, jac, r = _solve(y, *args, on_device(w), on_device(pen), on_device(rate_basis),
                                          chain, free_index=free_index, max_steps=max_steps, channels=channels)
        y.block_until_ready()
        n_data = 2 * len(pl)
        jac_d, r_d = np.asarray(jac)[:n_data], np.asarray(r)[:n_data]
        if compile_s is None:
            compile_s = time.perf_counter() - ts
        steps_total += int(steps)
        if it == 1:
            cond = _check_identifiable(np.asarray(jac), pl, source, m > 1)
            refit = False
            if m > 1 and noise_cov is None:
                coef_1 = _coef(np.asarray(y)[:nf], scale_j, fixed_flat, free_index, m)
                sensed_1 = sensed_rate(rate, rate_basis, np.asarray(y)[nf:ns] * SF_SCALE)
            if m > 1 and excess_noise and noise_cov is None and pl.trend_t2 is not None:
                pl = _detrend(pl, tm, coef_1, args[3], sensed_1)
                S = pl.pooled_covariance()
                # refit with the noise of the detrended samples before estimating the drift; a modelled transient
                # with the loop's response to the ramp (`ramp_terms`)
                refit = drift is None and len(pl) <= REML_MAX_PLATEAUS
                if channels and pl.trend_removed is not None and np.any(pl.trend_removed):
                    chain = transient_chain(pl, obs_sigma)
                    refit = True
            eiv = temperature_input_covariance(pl, tm, coef_1, args[3], sensed_1) if m > 1 and noise_cov is None \
                else None
            if eiv is not None:        # the logged temperature's noise, at the first fit's slopes ∂m/∂T
                jitter = eiv if jitter is None else jitter + eiv
                refit = True
            if refit or pl is not noise_basis._pl:
                pl = dataclasses.replace(pl, input_cov=jitter)
                noise_basis = NoiseBasis(pl, S, jitter)
                C = noise_basis.covariance(drift)
            if refit:
                continue
        rescaled = False
        if channels and excess_noise and joint is None:
            # the plateaus' own transient coefficients carry the noise that is slow inside a plateau too (flicker,
            # a walk), which σ²G⁻¹ leaves out: their rows' scale from their own residuals (`transient_rows_sigma`)
            obs_new = transient_rows_sigma(np.asarray(r), n_data + pen.shape[0], len(pl), channels, obs_sigma,
                                           obs_white)
            if np.any(np.abs(obs_new / obs_sigma - 1.0) > 0.02):
                obs_sigma, rescaled = obs_new, True
                chain = transient_chain(pl, obs_sigma)
        if not excess_noise or noise_cov is not None:
            if rescaled and it < max_noise_iterations:
                continue
            break
        if len(pl) > REML_MAX_PLATEAUS:     # each REML evaluation is O(N³): the noise seen inside the plateaus
            if drift is not None:
                break
            noise_basis.within = noise_basis.within or within_estimate(pl, S, noise_basis)
            seen = within_seen(noise_basis, noise_basis.within, pl, times(L, r_d).reshape(-1, 2))
            drift = {**seen, "within_plateau": seen, "estimator": ESTIMATOR_WITHIN_NAME}
            # a modelled transient keeps the within-plateau statistics out (`NoiseBasis.has_within`): every term is
            # then free in the block means' REML, the plateau means alone, as at fewer plateaus (at 640 plateaus
            # of flicker with a 6 s loop the fit had no drift at all: z up to 155, seven checks failing)
            free = seen if noise_basis.has_within else {k: 1.0 for k in NOISE_KEYS}
            if any(free[k] > 0 for k in NOISE_KEYS):     # their level from the plateau means too, at O(N) memory
                from .drift import block_estimate

                est = block_estimate(noise_basis, free, times(L, r_d).reshape(-1, 2), times(L, jac_d))
                drift = {**{k: est[k] for k in NOISE_KEYS}, "within_plateau": seen, "estimator": ESTIMATOR_BLOCKS_NAME,
                         **{k: est[k] for k in est if k.startswith("optimizer") or k in ("blocks", "plateaus_per_block")}}
            C = noise_basis.covariance(drift)
            continue
        if channels:        # the within-plateau statistics, with this fit's transient taken out
            from .reduction import haar_corrected

            lev = _model_means(_coef(np.asarray(y)[:nf], scale_j, fixed_flat, free_index, m) @ np.asarray(basis).T, args[3],
                               sensed_rate(rate, rate_basis, np.asarray(y)[nf:ns] * SF_SCALE))
            v_i = np.asarray(transient_state(lev, _transient_of(y[ns:], chain.shape, tuple(c for c, _ in channels)),
                                             chain, _initial_of(y[ns:], chain, len(channels))))
            noise_basis.set_haar(haar_corrected(pl, v_i))
        e = times(L, r_d).reshape(-1, 2)  # the REML needs raw residuals and Jacobian
        # the tests only for an estimate that may be the last (the first one always starts another iteration)
        new = estimate_drift(pl, S, e, times(L, jac_d), drift, noise_basis,
                             tests=drift is not None or it == max_noise_iterations)
        C = noise_basis.covariance(new)
        done = drift is not None and all(
            abs(math.log(max(new[k], 1e-300) / max(drift[k], 1e-300))) < 1e-2 for k in NOISE_KEYS)
        drift = new
        if done and not rescaled:
            break
    import optimistix as optx

    converged = bool(result == optx.RESULTS.successful)
    message = "converged" if converged else optx.RESULTS[result]
    J = np.asarray(jac)
    cov_y = np.linalg.inv(J.T @ J)
    cov_gls = cov_y             # the hat matrix's: the effective degrees of freedom below
    ts = time.perf_counter()
    b_ref = tm.basis(np.array([tm.t_ref_c]))
    v_ref, g_ref = (np.asarray(a)[0] for a in _grid_eval(on_device(np.asarray(y)[:nf]), *args[:2],
                                                         on_device(b_ref), np.zeros((1, 1)),
                                                         free_index=free_index, fn=_products_and_derived))
    report_s = time.perf_counter() - ts
    if drift is not None and drift.get("estimator") not in LONG_LOG_ESTIMATORS:   # the noise parameters are estimates
        # too: average over their posterior
        X = times(L, jac_d)
        extra, r_extra = J[n_data:], np.asarray(r)[n_data:]      # penalty and transient rows: fixed information
        G = np.zeros((len(v_ref), len(y)))
        G[:, :nf] = g_ref
        try:
            cov_y, marg = marginal_covariance(noise_basis, drift, X, times(L, r_d), vary=uncertain_terms(drift),
                                              prior=(extra.T @ extra, extra.T @ r_extra) if len(extra) else None, G=G)
        except np.linalg.LinAlgError:   # the GLS information is singular to rounding: a plan at the edge of the test
            raise _unidentifiable(pl, source, "the information matrix is singular at the noise estimate", m > 1) from None
        drift = {**drift, "marginal": marg}
        if marg.get("draws"):
            # the estimate is the GLS under the posterior-mean covariance V̄ = E[V_s] = V(E[s²]) (V is linear in
            # s²), and its covariance under the posterior is A E[V_s] Aᵀ = (XᵀV̄⁻¹X)⁻¹ (`posterior_mean_covariance`)
            C = noise_basis.covariance(posterior_mean_drift(drift, marg))
            L, w = whitener(C, dense=len(pl) <= DENSE_WHITENING_MAX)
            y, result, steps, jac, r = _solve(y, *args, on_device(w), on_device(pen), on_device(rate_basis), chain,
                                              free_index=free_index, max_steps=max_steps, channels=channels)
            steps_total += int(steps)
            jac_d, r_d = np.asarray(jac)[:n_data], np.asarray(r)[:n_data]
            J = np.asarray(jac)
            cov_y = cov_gls = np.linalg.inv(J.T @ J)
            converged = bool(result == optx.RESULTS.successful)
            message = "converged" if converged else optx.RESULTS[result]
            v_ref, g_ref = (np.asarray(a)[0] for a in _grid_eval(on_device(np.asarray(y)[:nf]), *args[:2],
                                                                 on_device(b_ref), np.zeros((1, 1)),
                                                                 free_index=free_index, fn=_products_and_derived))
    if channels:
        cov_y = cov_y + _mode_covariance(pl, y, (*args, on_device(w), on_device(pen), on_device(rate_basis)),
                                         np.sqrt(np.diag(S)) * obs_sigma / obs_white, J, free_index=free_index,
                                         channels=channels, joint=joint)
    slopes_T = None
    if m > 1 and noise_cov is None and pl.lag_s > 0:
        coef_now = _coef(np.asarray(y)[:nf], scale_j, fixed_flat, free_index, m)
        slopes_T = _dm_dT(tm, coef_now, pl.temperature_c, args[3],
                          sensed_rate(rate, rate_basis, np.asarray(y)[nf:ns] * SF_SCALE))
        extra_T = temperature_error_sandwich(pl, slopes_T, times(w, jac_d, transpose=True), cov_gls)
        if extra_T is None:
            slopes_T = None
        else:
            cov_y = cov_y + extra_T
    edf = float(np.sum((jac_d @ cov_gls) * jac_d)) if len(pen) else float(len(y))   # tr(J Σ Jᵀ), O(n p²)
    y_all, cov_all = np.asarray(y), cov_y
    sf_coef = y_all[nf:ns] * SF_SCALE
    scale_factor = {t: (float(v), float(math.sqrt(max(cov_all[nf + i, nf + i], 0.0))) * SF_SCALE)
                    for i, (t, v) in enumerate(zip(sf_terms, sf_coef))}
    scale_factor_cov = cov_all[nf:ns, nf:ns] * SF_SCALE**2
    transient = {}
    for k, (c, order) in enumerate(channels):
        tr, i = pl.transient, ns + k
        g, g_se = float(y_all[i]), float(math.sqrt(max(cov_all[i, i], 0.0)))
        a0, b0 = (float(v) for v in chain.shape[c])
        transient["xy"[c]] = {
            "order": order, "tau_s": tr.tau_s[c], "tau_s_stderr": tr.tau_s[c] * tr.tau_log_se[c],
            "omega2_rad2_per_s2": float(tr.omega2[c]) if order == 2 else None,
            "omega2_stderr": math.sqrt(max(tr.mode_cov[c][1][1], 0.0)) if order == 2 else None,
            "alpha": g * a0, "alpha_stderr": g_se * abs(a0),
            "beta_per_s": g * b0 if order == 2 else None, "beta_over_alpha": b0 / a0 if order == 2 and a0 else None,
            "beta_over_alpha_stderr": math.sqrt(max(tr.mode_cov[c][2][2], 0.0)) if order == 2 else None,
            # how the plateaus' own transient coefficients were weighted (`transient_joint`, `transient_rows_sigma`)
            "own_coefficients": "joint" if joint is not None else "scaled" if obs_sigma[c] > obs_white[c] else "white",
            "own_coefficients_sigma_scale": float(obs_sigma[c] / obs_white[c])}
    y, cov_y = on_device(y_all[:nf]), cov_all[:nf, :nf]
    cov_free = cov_y * np.outer(scale, scale)

    v, g = v_ref, g_ref
    prod, g_prod, der, g_der = v[:6], g[:6], v[6:], g[6:]
    names = sorted(DERIVED_UNITS)
    coef = np.asarray(_coef(y, args[0], args[1], free_index, m))
    p_fit = Params(*(coef @ b_ref[0]).tolist())
    se_ref = dict.fromkeys(PARAM_NAMES, 0.0)
    for k, i in enumerate(free_params):
        blk = slice(k * m, (k + 1) * m)
        se_ref[PARAM_NAMES[i]] = float(stderr_along(b_ref[:1], cov_free[blk, blk])[0])
    at_fit = (on_device(y_all[ns:]), chain, channels)
    shape_coef = None
    if channels:        # the fitted transient's shape coefficients in every plateau (for the settling_model check)
        shape_coef = np.asarray(transient_state(
            _model_means(on_device(coef @ basis.T), args[3], sensed_rate(rate, rate_basis, sf_coef)),
            _transient_of(at_fit[0], chain.shape, tuple(c for c, _ in channels)), chain,
            _initial_of(at_fit[0], chain, len(channels))))
    pred = np.asarray(_model_means(on_device(coef @ basis.T), args[3], sensed_rate(rate, rate_basis, sf_coef), *at_fit))
    # The Type B sensitivities need derivatives with respect to the inputs (their own compilation): computed on
    # first use, so that the many candidate fits of a model selection or a lag profile do not pay for them.
    type_b = functools.partial(_type_b_sensitivity, tm, y, args, free_index, coef @ basis.T, rate, rate_basis, sf_coef,
                               at_fit, pl.table_rate_dps, latitude_deg, times(L, jac_d), C, np.vstack([g_prod, g_der]),
                               names, prior=J[n_data:].T @ J[n_data:] if len(J) > n_data else None)
    resid = pl.mean - pred
    n_tot = pl.n.sum()
    rms = tuple(float(np.sqrt((pl.scatter[:, c, c].sum() + (pl.n * resid[:, c] ** 2).sum()) / n_tot)) for c in (0, 1))
    r = r_d
    white = times(whitener(S[None, :, :] / pl.n[:, None, None])[1], resid.ravel())
    dof = int(round(2 * len(pl) - edf))
    noise = {
        "estimator": ("GLS on plateau means, Cov = S/n_i (white noise only)" if not excess_noise else
                      LONG_LOG_ESTIMATORS.get((drift or {}).get("estimator"), ESTIMATOR)),
        "sigma_x": float(np.sqrt(S[0, 0])),
        "sigma_y": float(np.sqrt(S[1, 1])),
        "rho": float(S[0, 1] / np.sqrt(S[0, 0] * S[1, 1])),
        "drift": drift,
        "white_noise_reduced_chi2": float((white**2).sum() / dof) if dof > 0 else math.nan,
        "excess_estimated": bool(excess_noise),
    }
    free_names = tuple(PARAM_NAMES[i] if m == 1 else f"{PARAM_NAMES[i]}[{j}]" for i in free_params for j in range(m))
    noise_converged = drift is None or drift.get("optimizer_success", True) is not False   # its solver's report
    return FitResult(
        params=p_fit, spec=spec, gauge_spec=gspec, identifiable=spec.breaks_gauge,
        free_names=free_names, cov_free=cov_free,
        products=Products(*prod.tolist()), cov_products=g_prod @ cov_y @ g_prod.T,
        product_stderr=Products(*stderr_along(g_prod, cov_y).tolist()),
        derived={n: float(v) for n, v in zip(names, der)},
        derived_stderr=dict(zip(names, stderr_along(g_der, cov_y).tolist())),
        noise=noise, converged=converged and noise_converged, message=message if not converged or noise_converged else
        (f"the noise model's variance components did not converge ({drift.get('optimizer')}, "
         f"{drift.get('optimizer_steps')} steps): its errors are not trustworthy"), solver_steps=int(steps), n_iterations=it,
        predicted=pred, residuals=resid, plateau_cov=C, earth_rate_dps=omega_e, latitude_deg=latitude_deg,
        n_samples=int(n_tot), rms=rms, chi2=float((r**2).sum()), dof=dof, condition_number=cond,
        timings_s={"first_solve_incl_compile": compile_s, "report_incl_compile": report_s,
                   "total": time.perf_counter() - t0, "solver_steps_all_iterations": steps_total},
        temperature_model=tm, coef=coef, param_stderr_ref=Params(**se_ref), edf=edf,
        solution=Solution(np.asarray(y), scale, np.asarray(fixed_flat), free_index, cov_y, column_span(times(L, jac_d))),
        plateaus=pl,
        inputs=tuple(inputs), scale_factor=scale_factor, scale_factor_cov=scale_factor_cov,
        type_b_fn=type_b, transient=transient, transient_coef=shape_coef,
        steady_predicted=np.asarray(_model_means(on_device(coef @ basis.T), args[3], sensed_rate(rate, rate_basis, sf_coef))),
        temperature_slopes=slopes_T,
    )


def _type_b_sensitivity(tm, y, args, free_index, p_plateau, rate, rate_basis, sf_coef, at_fit, table_rate_dps,
                        latitude_deg, X, C, G, derived_names, prior=None) -> dict:
    """How the reported products and derived quantities move per unit of each Type B source (GUM): the
    linear response of the GLS estimate, Δy = (XᵀC⁻¹X)⁻¹XᵀC⁻¹Δm, to the plateau-mean change Δm that the
    source makes, and then G Δy (G: the delta-method gradients of the reported quantities):

    - ``table_rate_per_ppm``: the table turns at (1 + 10⁻⁶)× its logged rate: Δm = ∂m/∂Ω · Ω_table · 10⁻⁶;
    - ``latitude_per_deg``: the site is 1° off: Δm = ∂m/∂Ω · Ω_E cos φ · π/180 (zero without Earth rate);
    - ``temperature_per_c``: every logged temperature reads 1 °C low, so the reported T_ref is really
      T_ref + 1 °C: the slope of each quantity in T at T_ref (zero for a constant temperature model).

    `C` is the fit's plateau covariance, whitened here (W = L⁻¹): a dense W of (2N)² kept by every candidate fit of
    a model selection until first use held 92 MB a candidate on 1 700 plateaus, and a 5 142-plateau knee search
    was killed for memory at 21 GB.
    """
    from .constants import EARTH_RATE_DPS

    W = whitener(C, dense=len(C) // 2 <= DENSE_WHITENING_MAX)[1]

    names = list(PRODUCT_NAMES) + list(derived_names)
    h = 1e-3
    p = on_device(p_plateau)
    up = np.asarray(_model_means(p, args[3], sensed_rate(rate + h, rate_basis, sf_coef), *at_fit))
    dn = np.asarray(_model_means(p, args[3], sensed_rate(rate - h, rate_basis, sf_coef), *at_fit))
    dm_domega = ((up - dn) / (2 * h))                                      # (N, 2) per °/s
    CiX = times(W, times(W, X), transpose=True)
    Phi = np.linalg.inv(X.T @ CiX + (0.0 if prior is None else prior))   # prior: the penalty rows' information
    nf = len(free_index)

    def response(dm):
        dy = -Phi @ (CiX.T @ dm.ravel())       # X is the Jacobian of the residuals, −∂m/∂y
        return dict(zip(names, (G @ dy[:nf]).tolist()))

    out = {"table_rate_per_ppm": response(dm_domega * table_rate_dps[:, None] * 1e-6)}
    if latitude_deg is not None:
        out["latitude_per_deg"] = response(dm_domega * EARTH_RATE_DPS * math.cos(math.radians(latitude_deg))
                                           * math.pi / 180)
    else:
        out["latitude_per_deg"] = dict.fromkeys(names, 0.0)
    if tm.n_basis > 1:
        rows = on_device(tm.basis(np.array([tm.t_ref_c - 0.5, tm.t_ref_c + 0.5])))
        v, _ = _grid_eval(y, *args[:2], rows, np.zeros((2, 1)), free_index=free_index, fn=_products_and_derived)
        v = np.asarray(v)
        out["temperature_per_c"] = dict(zip(names, (v[1] - v[0]).tolist()))
    else:
        out["temperature_per_c"] = dict.fromkeys(names, 0.0)
    return out


def _grid_eval(y, scale, fixed_flat, rows, extra, *, free_index, fn):
    """`_grid_eval_jit` on the basis rows padded to a `BASIS_WIDTHS` width (`_solve`); the gradients of the
    padded coefficients are dropped."""
    k, m = rows.shape
    M, fi, real = _padded(free_index, m)
    K = 1 << max(0, (k - 1).bit_length())          # rows padded to a power of two (their results dropped)
    yp, sp, fp = _pad_coefficients(y, scale, fixed_flat, m, M, real, len(fi))
    rows_p = np.pad(np.asarray(rows, dtype=np.float64), ((0, K - k), (0, M - m)))
    extra_p = np.pad(np.asarray(extra, dtype=np.float64), ((0, K - k), (0, 0)))
    v, g = _grid_eval_jit(yp, sp, fp, rows_p, extra_p, free_index=fi, fn=fn)
    return np.asarray(v)[:k], np.asarray(g)[:k][..., real]


@traced_once
@partial(jax.jit, static_argnames=("free_index", "fn"))
def _grid_eval_jit(y, scale, fixed_flat, rows, extra, *, free_index, fn):
    def at(b, e):
        def f(y):
            return fn(products(Params(*(_coef(y, scale, fixed_flat, free_index, b.shape[0]) @ b))), e)

        return f(y), jax.jacfwd(f)(y)

    return jax.vmap(at)(rows, extra)


INDEFINITE_RTOL = 1e-10
"""A variance gᵀΣg below −this × |g|ᵀ|Σ||g| is NaN (Σ indefinite along g), above it clipped at 0 (`definite_variance`)."""


def definite_variance(var, bound):
    """gᵀΣg with its rounding clipped at 0, NaN where it is negative by more than rounding explains.

    `bound` = |g|ᵀ|Σ||g| (the rounding of gᵀΣg is about ε times it). A Σ that is not positive definite along g
    (columns of a basis all but collinear, or a lag's cross-covariance c gᵀ + g cᵀ added to it) gives no standard
    error: NaN, which the fit's ``covariance`` adequacy check and `gyroid.lut.refusal` report."""
    var = np.asarray(var, dtype=np.float64)
    return np.where(var < -INDEFINITE_RTOL * np.asarray(bound), np.nan, np.clip(var, 0.0, None))


def stderr_along(G: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Standard errors of G·x for x of covariance `cov`: √diag(G Σ Gᵀ), NaN where Σ is indefinite along a row of G
    (`definite_variance`)."""
    var = np.einsum("ij,jk,ik->i", G, cov, G)
    bound = np.einsum("ij,jk,ik->i", np.abs(G), np.abs(cov), np.abs(G))
    return np.sqrt(definite_variance(var, bound))


def _grid_gradients(res: FitResult, temperature_c, fn, extra=None):
    """(T, values (T, k), gradients (T, k, n)) of ``fn(products, extra_t)`` at each temperature, the gradients with
    respect to the fit's n free (scaled) coefficients, whose covariance is ``res.solution.cov_y``."""
    y, scale, fixed_flat, free_index = res.solution[:4]
    T = np.atleast_1d(np.asarray(temperature_c, dtype=np.float64))
    rows = res.temperature_model.basis(T)
    extra = np.zeros((len(T), 1)) if extra is None else np.asarray(extra, dtype=np.float64).reshape(len(T), -1)
    v, g = _grid_eval(on_device(y), on_device(scale), on_device(fixed_flat), on_device(rows),
                      on_device(extra), free_index=free_index, fn=fn)
    return T, np.asarray(v), np.asarray(g)


BAND_LEVEL = 0.9973
"""The simultaneous confidence of a table's band (`band_critical_value`): the chance that the whole tabulated curve
lies within 3 of its stated σ at every row, as a single Gaussian value does within 3σ."""
BAND_DRAWS = 20_000
BAND_SEED = 1431


def max_abs_z_quantile(G: np.ndarray, cov: np.ndarray, level: float = BAND_LEVEL, draws: int = BAND_DRAWS,
                       seed: int = BAND_SEED) -> float:
    """The `level` quantile of max_i |g_iᵀδ| / √(g_iᵀΣg_i) over the rows g_i of G, δ ~ N(0, Σ).

    Monte Carlo in the space the normalised rows span: with Σ = AAᵀ (its eigenvalues clipped at 0), the rows of
    GA scaled to unit length, and their SVD U S Vᵀ truncated at 1e-9 of the largest singular value, z = U S ξ with
    ξ ~ N(0, I_r): `draws` draws from a fixed `seed` and U's signs fixed (the same table gives the same band, under
    any equivalent covariance). Rows with no variance are
    dropped. One row (or rows all along one direction): the |N(0, 1)| quantile, 3.0 at 0.9973; r orthogonal rows:
    the c with (2Φ(c) − 1)^r = level; never above √χ²_r(level) (Scheffé)."""
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    A = V * np.sqrt(np.clip(lam, 0.0, None))
    GA = np.asarray(G, dtype=np.float64) @ A
    sd = np.linalg.norm(GA, axis=1)
    keep = np.isfinite(sd) & (sd > 0)
    if not keep.any():
        return math.nan
    U, S, _ = np.linalg.svd(GA[keep] / sd[keep, None], full_matrices=False)
    r = int(np.sum(S > 1e-9 * S[0]))
    # each singular vector's sign fixed (its first entry of at least half its largest magnitude positive: the
    # largest alone ties between rows symmetric in T): the SVD's own choice flips with rounding, and the same
    # draws then give another quantile of the same law (0.8 % on a knee table, its Monte Carlo error), so one
    # table could get two bands from two equivalent covariances or BLAS builds
    first = np.argmax(np.abs(U) >= 0.5 * np.abs(U).max(axis=0), axis=0)
    U = U * np.where(U[first, np.arange(U.shape[1])] < 0, -1.0, 1.0)
    M = (U[:, :r] * S[:r]).T                                       # (r, rows)
    rng = np.random.default_rng(seed)
    peak = np.concatenate([np.abs(rng.standard_normal((min(4096, draws - s), r)) @ M).max(axis=1)
                           for s in range(0, draws, 4096)])
    return float(np.quantile(peak, level))


def band_critical_value(res: FitResult, temperature_c, fn, outputs, extra=None, level: float = BAND_LEVEL) -> float:
    """c such that, under the fit's covariance, the outputs `outputs` of ``fn`` at every temperature lie within c of
    their delta-method standard errors together with probability `level` (`max_abs_z_quantile`): the simultaneous
    band c·σ(T) holds the whole curve as ±3σ holds one value when c is used in place of 3."""
    _, _, g = _grid_gradients(res, temperature_c, fn, extra)
    G = g[:, list(outputs), :].reshape(-1, g.shape[-1])
    return max_abs_z_quantile(G, res.solution.cov_y, level)


def delta_on_grid(res: FitResult, temperature_c, fn, extra=None, with_model_error: bool = True):
    """Values and delta-method standard errors of ``fn(products, extra_t) -> vector`` at each temperature.

    `fn` must be a module-level function (it is a static jit argument); `extra` holds one row per
    temperature (e.g. a tabulated wave angle). Returns (values (T, k), stderr (T, k)); the stderr includes a
    spline's approximation error (`spline_model_error`) unless `with_model_error` is False, and is NaN where the
    coefficients' covariance is not positive definite along g (`INDEFINITE_RTOL`).
    """
    T, v, g = _grid_gradients(res, temperature_c, fn, extra)
    cov_y = res.solution.cov_y
    # gᵀ Σ g per temperature and output, as a BLAS product in blocks of temperatures: the three-operand einsum ran
    # as a naive loop, 17× slower (minutes for a knee table's interpolation check: 10⁴ points × 600 coefficients)
    var, bound = np.empty(g.shape[:2]), np.empty(g.shape[:2])
    cov_abs = np.abs(cov_y)
    for s in range(0, len(g), 1024):
        gs = g[s:s + 1024]
        var[s:s + 1024] = np.einsum("tij,tij->ti", gs @ cov_y, gs)
        bound[s:s + 1024] = np.einsum("tij,tij->ti", np.abs(gs) @ cov_abs, np.abs(gs))
    # gᵀΣg below zero by more than its rounding (about ε·|g|ᵀ|Σ||g|) is a covariance that is not positive definite
    # in that direction (columns of the basis all but collinear): not a number, which `gyroid.lut.refusal` refuses
    var = definite_variance(var, bound)
    if with_model_error and res.coarser is not None:
        var = var + spline_model_error(res, v, T, fn, extra) ** 2
    if with_model_error and res.knee_alternatives:
        var = var + knee_place_error(res, v, T, fn, extra) ** 2
    return v, np.sqrt(var)


KNEE_PLACE_CHI2 = 11.83
"""Knee places (T_k, w) whose fit's χ² is within this of the chosen one's (χ²₂'s 99.73 % point: the ±3σ region of two
parameters) are ones the data allow (`knee_alternatives`)."""


def knee_place_error(res: FitResult, v: np.ndarray, temperature_c, fn=None, extra=None) -> np.ndarray:
    """A third of the largest difference |v' − v| over the fits at the knee places the data allow
    (`FitResult.knee_alternatives`): the ±3σ envelope of the knee's place as a 1σ. Between soaks the fit's own
    error, linear in the knee's place and width, misses how far the law can bend there. Same shape as `v`."""
    ref, *alts = res.knee_alternatives
    v_ref, _ = delta_on_grid(ref, temperature_c, fn or _products_and_derived, extra, with_model_error=False)
    spread = np.zeros_like(v)
    for alt in alts:
        v_alt, _ = delta_on_grid(alt, temperature_c, fn or _products_and_derived, extra, with_model_error=False)
        spread = np.maximum(spread, np.abs(v_alt - v_ref))
    return spread / 3.0


def knee_alternatives(pl: Plateaus, res: FitResult, **kwargs) -> tuple:
    """On a plan of soaks only (`gyroid.temperature.soak_means`), the fits at the knee places (T_k, w) the data
    allow beside `res`'s own: T_k every half soak spacing from the soak below T_k − w to the soak above T_k + w,
    w in `KNEE_WIDTHS_C`, res's own, half and twice it. Each is fitted under white weights (O(N): a soak log of
    thousands of plateaus), as is res's knee itself (the first of the result: the others' reference), and kept where
    its χ² is within `KNEE_PLACE_CHI2` of that one's, the difference divided by the reference's reduced χ² where
    that exceeds 1 (slow noise the white weights leave out). With soaks every 10 °C a knee 5 °C wide at 0 °C was fitted 9.95 °C wide at
    3.34 °C: through every soak, and between them 0.1–0.4° from the truth at 1σ of 2e−4–3e−3° (a blind review;
    z up to 607, every check passing). () elsewhere: where ramps cover the temperatures the data pin the knee."""
    from .temperature import soak_means

    tm = res.temperature_model
    soaks = soak_means(pl.temperature_c)
    if tm is None or not tm.has_knee or soaks is None:
        return ()
    tk0, w0 = tm.knee_c, tm.knee_width_c
    spacing = float(np.min(np.diff(soaks)))
    below = soaks[soaks <= tk0 - w0]
    above = soaks[soaks >= tk0 + w0]
    lo = float(below[-1]) if len(below) else float(soaks[0])
    hi = float(above[0]) if len(above) else float(soaks[-1])
    places = np.arange(lo, hi + 1e-9, spacing / 2.0)
    widths = sorted(set(KNEE_WIDTHS_C) | {w0, min(2.0 * w0, 16.0), max(0.5 * w0, 0.5)})
    white = plateau_covariance(res.plateaus, res.plateaus.pooled_covariance(), None)
    try:
        ref = fit_turntable(pl, temperature_model=tm, noise_cov=white, start_coef=res.coef, **kwargs)
    except InputError:
        return ()
    scale = max(1.0, ref.chi2 / max(ref.dof, 1))
    out = [ref]
    for tk in places:
        for w in widths:
            if abs(tk - tk0) < 1e-9 and abs(w - w0) < 1e-9:
                continue
            try:
                r = fit_turntable(pl, temperature_model=tm.with_knee(float(tk), float(w)), noise_cov=white,
                                  start_coef=ref.coef, **kwargs)
            except InputError:
                continue
            if (r.chi2 - ref.chi2) / scale <= KNEE_PLACE_CHI2:
                out.append(r)
    return tuple(out) if len(out) > 1 else ()


def _products_and_derived(q, _):
    d = derived(q)
    return jnp.concatenate([jnp.stack(q), jnp.stack([d[k] for k in sorted(d)])])


def spline_model_error(res: FitResult, v: np.ndarray, temperature_c, fn=None, extra=None) -> np.ndarray:
    """The spline's own approximation error at each temperature, from its fit with the next coarser knots
    (`FitResult.coarser`): with knot spacings h < h' and an error falling as h^p, the finer fit's error is about
    |v − v'| / ((h'/h)^p − 1) (Richardson). A cubic spline reaches p = 4 only once h is well below the width of
    the law's features; p = `SPLINE_ERROR_ORDER` = 2 is the conservative choice (measured on a tanh knee 3 °C
    wide: p = 4 left |z| up to 4.4 at the knee). Zero without a coarser fit. Same shape as `v`."""
    c = res.coarser
    if c is None:
        return np.zeros_like(v)
    v_c, _ = delta_on_grid(c, temperature_c, fn or _products_and_derived, extra, with_model_error=False)
    return np.abs(v - v_c) / richardson_divisor(res.temperature_model, c.temperature_model)


def richardson_divisor(tm: TemperatureModel, tm_coarser: TemperatureModel) -> float:
    """(h'/h)^p − 1, at least 1: what the difference between a spline's fit and its fit with the next coarser
    knots (spacings h < h', uniform on the same range in T or in 1/T) is divided by to estimate the finer
    one's approximation error, for an error falling as h^p, p = `SPLINE_ERROR_ORDER` (`spline_model_error`,
    and τ_th's share in `_fit_lag`)."""
    h = (tm.t_hi_c - tm.t_lo_c) / (tm.degree - 3)
    h_c = (tm_coarser.t_hi_c - tm_coarser.t_lo_c) / (tm_coarser.degree - 3)
    return max((h_c / h) ** SPLINE_ERROR_ORDER - 1.0, 1.0)


SPLINE_ERROR_ORDER = 2
"""The convergence order assumed by `spline_model_error`."""


def on_temperature_grid(res: FitResult, temperature_c) -> dict:
    """Products and derived quantities at each temperature, with delta-method standard errors (and, for a spline
    chosen by ``auto``, its approximation error in quadrature: `spline_model_error`).

    Returns name → (values, stderr), arrays over `temperature_c` [°C].
    """
    v, se = delta_on_grid(res, temperature_c, _products_and_derived)
    return {n: (v[:, i], se[:, i]) for i, n in enumerate(GRID_NAMES)}


GRID_NAMES = (*PRODUCT_NAMES, *sorted(DERIVED_UNITS))
"""The outputs of `on_temperature_grid` (and `band_on_grid`), in order: the six products, then the derived."""


def band_on_grid(res: FitResult, temperature_c, names=("theta_b_deg", "theta_mk_deg")) -> float:
    """The simultaneous critical value c of the quantities `names` of `on_temperature_grid` over the temperatures
    (`band_critical_value`): all of them within c·σ(T) at every T with probability `BAND_LEVEL`."""
    return band_critical_value(res, temperature_c, _products_and_derived, [GRID_NAMES.index(n) for n in names])


def check_earth_rate(latitude_deg: float | None, earth_rate: bool = True) -> None:
    """`OptionError` unless exactly one of a latitude φ [°] in [−90, 90] and ``earth_rate=False`` is given."""
    if latitude_deg is None and earth_rate:
        raise OptionError("latitude_deg", "required: the Earth rate Ω_E sin φ is part of the measured rate "
                                          "(leaving it out moves θ₀ by many σ); give the site latitude, or "
                                          "no Earth rate explicitly (earth_rate=False; on the command line --no-earth-rate)")
    if latitude_deg is not None and not earth_rate:
        raise OptionError("latitude_deg", "a latitude and no Earth rate contradict each other")
    if latitude_deg is not None and not -90.0 <= latitude_deg <= 90.0:
        raise OptionError("latitude_deg", f"{latitude_deg:g}° is outside [-90, 90]")


@on_one_blas_thread
def fit(data, *, latitude_deg: float | None = None, earth_rate: bool = True, fix: dict | None = None,
        temperature_model: str = "const", settle_s: float | str = "auto", max_steps: int = 200,
        white_noise_errors: bool = False, inputs=(), table_rate_accuracy_ppm: float | None = None,
        temperature_accuracy_c: float | None = None, latitude_accuracy_deg: float | None = None,
        thermal_lag: float | str | None = "auto", segmentation=None, progress=None) -> FitResult:
    """Fit seed eq. (12) to a turntable (or thermal-chamber) log: ``gyroid.fit(log, latitude_deg=50.45)``.

    data : a `gyroid.log.Log` (from `gyroid.read_log`), a streamed `gyroid.io.LogSource` (from
        `gyroid.open_log`, for logs longer than memory) or their `gyroid.reduction.Plateaus`.
    latitude_deg : site latitude φ [°]; Ω_E sin φ (Ω_E = 15.041 °/h) is added to the table rate.
        Required unless ``earth_rate=False``: leaving it out moves θ₀ by tens of σ on a real log.
    fix : parameter name → value [SI units of `gyroid.params.Params`]; one non-zero value pins the
        gauge (D, k, d) → (cD, k/c, d/c), so that the six parameters are reported; without one only the
        products and the derived angles are (docs/physics.md §5).
    temperature_model : ``const``, ``poly:D``, ``poly:auto`` (BIC), ``poly:cv``, ``spline:K[:λ]`` (knots uniform
        in T), ``invspline:K[:λ]`` (uniform in 1/T_K), or ``auto`` (BIC over polynomials, both spline families
        and a knee; docs/thermal.md).
    settle_s : seconds dropped at the start of every plateau [s] (when `data` is a log), or ``"auto"``: the
        control-loop transient measured from the log decides (`gyroid.reduction.plateaus`).
    segmentation : tolerances that group a measured (jittering) rate or angle into plateaus
        (`gyroid.reduction.Segmentation`; when `data` is a log).
    inputs : (file, sha256) of the logs behind `data` when it is `Plateaus` (for provenance and messages).
    table_rate_accuracy_ppm, temperature_accuracy_c, latitude_accuracy_deg : Type B sources of the GUM
        uncertainty budget, each the half-width ±a of a rectangular distribution (standard uncertainty
        a/√3): the rate table's scale [ppm], the logged temperature [°C], the site latitude [°]. The data
        cannot reveal them; fit.json's ``uncertainty_budget`` combines them with the statistical errors.
    thermal_lag : τ_th [s] of the resonator's first-order lag behind the logged temperature (`gyroid.thermal`),
        ``"auto"`` (profiled and kept when the likelihood-ratio test asks for it; temperature models only) or
        None (no lag). With a lag the temperature laws, the products and the table are functions of the
        resonator temperature, and the plateaus of the result carry it.
    The IEEE Std 1431 scale-factor terms are added when the plan has two or more rate magnitudes and the
    linear model's score test asks for them (`SF_SELECT_P`).
    progress : a callable given one line (str) per step of a long fit: each candidate of the temperature
        model's selection, each point of the lag profile (``gyroid lut`` shows them on a terminal).
    Returns an immutable `FitResult`; ``.summary()`` prints it, ``.plot()`` draws seed Figs. 3–4.
    """
    token = _PROGRESS.set(progress)
    try:
        return _fit(data, latitude_deg, earth_rate, fix, temperature_model, settle_s, max_steps, white_noise_errors,
                    inputs, table_rate_accuracy_ppm, temperature_accuracy_c, latitude_accuracy_deg, thermal_lag,
                    segmentation)
    finally:
        _PROGRESS.reset(token)


def _fit(data, latitude_deg, earth_rate, fix, temperature_model, settle_s, max_steps, white_noise_errors, inputs,
         table_rate_accuracy_ppm, temperature_accuracy_c, latitude_accuracy_deg, thermal_lag, segmentation):
    """`fit`'s body (its arguments in order)."""
    from .log import Log
    from .reduction import plateaus
    from .temperature import parse_temperature_model

    check_earth_rate(latitude_deg, earth_rate)
    type_b = {}
    for key, v in (("table_rate_accuracy_ppm", table_rate_accuracy_ppm), ("temperature_accuracy_c", temperature_accuracy_c),
                   ("latitude_accuracy_deg", latitude_accuracy_deg)):
        if v is None:
            continue
        if not (math.isfinite(v) and v >= 0):
            raise OptionError(key, f"must be a finite half-width >= 0, got {v}")
        if key == "latitude_accuracy_deg" and latitude_deg is None:
            raise OptionError(key, "needs a latitude (the Earth rate it moves)")
        type_b[key] = float(v)
    try:
        selection, degree, *lam = parse_temperature_model(temperature_model)
    except ValueError as err:
        raise OptionError("temperature_model", str(err)) from None
    try:
        Spec.from_dict(fix)
    except (ValueError, TypeError) as err:
        raise OptionError("fix", str(err)) from None
    if isinstance(data, Log) or hasattr(data, "chunks"):      # in memory, or streamed (`gyroid.io.open_log`)
        from .reduction import Segmentation

        pl = plateaus(data, settle_s=settle_s, seg=segmentation or Segmentation())
        inputs = tuple(zip(data.files, data.sha256))
    else:
        pl = data
    source = inputs[0][0] if inputs else "<plateaus>"
    if thermal_lag is not None and thermal_lag != "auto" and not (isinstance(thermal_lag, (int, float)) and
                                                                  math.isfinite(thermal_lag) and thermal_lag >= 0):
        raise OptionError("thermal_lag", f"expected seconds >= 0, 'auto' or None, got {thermal_lag!r}")
    kw = dict(fixed=dict(fix or {}), latitude_deg=latitude_deg, max_steps=max_steps,
              excess_noise=not white_noise_errors, source=source, smoothing=lam[0] if lam else None, inputs=inputs)
    lag = {}
    if isinstance(thermal_lag, (int, float)) and thermal_lag > 0:
        from .thermal import plateau_temperatures

        pl = dataclasses.replace(pl, temperature_c=plateau_temperatures(pl, float(thermal_lag)), lag_s=float(thermal_lag))
        lag = {"tau_s": float(thermal_lag), "tau_s_stderr": 0.0, "selected": "given"}
    if thermal_lag == "auto" and (selection != "fixed" or degree):
        # the lag first, then the noise: a lagging resonator keeps drifting inside the plateaus of a soak, which
        # a noise model estimated at τ = 0 reads as flicker (seen at 10⁴ nats on a soak log, a dense (2N, 2N)
        # covariance over thousands of plateaus, minutes per fit). The profile's model is chosen with white
        # weights; the full fit at τ = 0 is made only if the lag is not kept.
        at_zero = functools.cache(lambda: fit_temperature(pl, selection, degree, **kw))
        quick, _ = fit_temperature(pl, selection, degree, max_basis=PROFILE_MAX_BASIS, **{**kw, "excess_noise": False})
        if quick.temperature_model.n_basis > 1:
            res, scores, lag = _fit_lag(pl, quick.temperature_model, at_zero, selection, degree, kw)
        else:
            res, scores = at_zero()
        pl = res.plateaus
    else:
        res, scores = fit_temperature(pl, selection, degree, **kw)
    lag_cov = lag.pop("covariance_added", None)
    res = dataclasses.replace(res, thermal_lag=lag)
    from .adequacy import check_fit

    res = dataclasses.replace(res, selection_scores=scores, type_b_inputs=type_b)
    checks = check_fit(res)
    from .reduction import rate_magnitudes

    mags = rate_magnitudes(pl)
    sf = next((c for c in checks if c.name == "scale_factor_linearity"), None)
    choice = {"model": "linear", "rate_magnitudes_dps": mags.tolist(), "score_test_p": None if sf is None else sf.p_value,
              "rule": f"the IEEE 1431 terms the plan's rates separate (`identifiable_scale_factor_terms`) are fitted "
                      f"when their score test on the linear fit gives p < {SF_SELECT_P:g}"}
    sf_terms = identifiable_scale_factor_terms(pl, res.earth_rate_dps)
    if sf_terms and sf is not None and sf.p_value is not None and sf.p_value < SF_SELECT_P:
        choice["terms"] = list(sf_terms)
        res, scores = fit_temperature(pl, selection, degree, **kw, scale_factor_terms=sf_terms,
                                      drift_start=(res.noise or {}).get("drift"))
        if lag_cov is not None:
            res = _with_cov_y(res, res.solution.cov_y + lag_cov)
        choice["model"] = "IEEE 1431 polynomial"
        res = dataclasses.replace(res, selection_scores=scores, scale_factor_selection=choice, type_b_inputs=type_b,
                                  thermal_lag=lag)
        return dataclasses.replace(res, adequacy=check_fit(res))
    res = dataclasses.replace(res, scale_factor_selection=choice)
    return dataclasses.replace(res, adequacy=checks)


def _detrend(pl: Plateaus, tm: TemperatureModel, coef, theta, rate) -> Plateaus:
    """The plateaus with the temperature's trend inside each one taken out of the within-plateau statistics
    (`gyroid.reduction.detrended`): on a ramp the outputs follow the temperature by ∂m/∂T · dT/dt, which the
    white-noise and Haar estimates would read as noise. ∂m/∂T from the fitted model (central difference),
    dT/dt of the (lagged) resonator temperature from the trace."""
    from .reduction import detrended
    from .thermal import plateau_temperatures

    T, dT_dt, _ = plateau_temperatures(pl, pl.lag_s, slopes=True, q=pl.lag_q)
    if not np.any(dT_dt):
        return pl
    return detrended(pl, _dm_dT(tm, coef, T, theta, rate) * dT_dt[:, None])


def _dm_dT(tm: TemperatureModel, coef, T, theta, rate) -> np.ndarray:
    """∂m/∂T (N, 2) [output/°C] of the model plateau means at temperatures T (central difference, ±0.5 °C)."""
    h = 0.5
    m_hi, m_lo = (np.asarray(_model_means(on_device(np.asarray(coef) @ tm.basis(T + d).T), theta, rate))
                  for d in (h, -h))
    return (m_hi - m_lo) / (2 * h)


def temperature_input_covariance(pl: Plateaus, tm: TemperatureModel, coef, theta, rate) -> np.ndarray | None:
    """The share of each plateau mean's covariance (N, 2, 2) that the noise of its logged temperature brings:
    g gᵀ Var T̄ with g = ∂m/∂T at the fitted model and Var T̄ from `gyroid.thermal.temperature_noise_variance`
    (errors in the variable T). Where the laws are steep (an Arrhenius cold end, a knee) a 0.01 °C sensor
    noise moves plateau means by more than the gyro's own noise: left out, the fit reads it as flicker and
    as heating-cooling and structure misfits (measured: reduced χ² 2.1 against 1.0 without the sensor
    noise, on a 1° knee). None without a trace or noise in it."""
    from .thermal import temperature_noise_variance

    var = temperature_noise_variance(pl)
    if var is None:
        return None
    g = _dm_dT(tm, coef, pl.temperature_c, theta, rate)
    return g[:, :, None] * g[:, None, :] * var[:, None, None]


def temperature_error_sandwich(pl: Plateaus, slopes: np.ndarray, Cinv_J: np.ndarray, cov: np.ndarray
                               ) -> np.ndarray | None:
    """What the lag filter's error of the plateau temperatures, correlated across plateaus over τ_th, adds to
    the covariance of a GLS estimate whose weights hold only its per-plateau share
    (`temperature_input_covariance`): with ΔC = G K Gᵀ, K the cross-plateau covariance of the temperature errors
    (`gyroid.thermal.temperature_error_cross_times`) and G the (2N, N) slopes ∂m/∂T,

        Cov ŷ = Σ + Σ (C⁻¹J)ᵀ ΔC (C⁻¹J) Σ,       Σ = (Jᵀ C⁻¹ J)⁻¹ = `cov`, `Cinv_J` = C⁻¹ J (2N, p)

    (a sandwich; the weights stay block-diagonal, O(N) for thousands of plateaus). None without a lag or sensor
    noise."""
    from .thermal import temperature_error_cross_times

    H = np.einsum("nc,ncp->np", slopes, Cinv_J.reshape(len(pl), 2, -1))     # Gᵀ C⁻¹ J, `slopes` = `_dm_dT` (N, 2)
    KH = temperature_error_cross_times(pl, H)
    if KH is None:
        return None
    M = H.T @ KH
    return cov @ (0.5 * (M + M.T)) @ cov


WARM_START_LOG_TAU = 0.05
"""A lag profile's fit starts from the solution at the last τ only within this distance in log τ; farther, from
the linear products. A solution from a τ that shifts the plateau temperatures by degrees is a far worse start
than the linear products (χ² 1e13 against the optimum's 1e6: Dogleg ran out of its 200 steps on 23 of the 67
fits of a 660-plateau ramp, and took 25 s)."""

LAG_SCREEN = 0.5
"""A lag whose white-weight profile lowers χ² by less than this fraction of the test's threshold is not
refined or tested further (τ = 0, ``screened``): the full noise model only adds variance, so the test under
it is not expected to find the lag significant. This spares the refinement and the re-selection (about half
the fits of a lut run) on logs without a lag."""


def _fit_lag(pl: Plateaus, tm0, at_zero, selection, degree, kw, two_node: bool = True, second: dict | None = None) -> tuple:
    """A thermal lag profiled over τ_th (and a second node's shape q), kept when likelihood-ratio tests ask for
    it (`gyroid.thermal`). `tm0`: the temperature model chosen at τ = 0 with white weights; `at_zero()`: the full
    fit at τ = 0 and its selection scores, what is returned when no lag is kept.

    1. χ²(τ_th) of `tm0` (a spline of `PROFILE_MAX_BASIS` if that one is
       larger), with white-noise weights, over `LAG_GRID_S` and a bounded refinement; then (`two_node`) a second
       node, q = τ₁τ₂/τ_th² ∈ [0, ¼], by coordinate descent in (q, log τ) (`_best_lag`), carried on only when it
       lowers that χ² by more than `LAG_SCREEN` times the test's threshold; 2. the model re-chosen at that
       (τ, q), its own best (τ̂, q̂) near it (white weights), the model chosen again there when that move is
       significant (`LAG_RESELECT_CHI2`, at most `LAG_RESELECTIONS` times), refitted there with the full noise
       model; 3. with that fit's plateau covariance held fixed, Δχ² = χ²(0) − χ²(τ̂) against the χ²₁ quantile of
       `LAG_TEST_P`, and for a second node Δχ² = min_τ χ²(τ, q = 0) − χ²(τ̂, q̂) against the χ²₁ quantile of
       2·`LAG_TEST_P` (q = 0 lies on the boundary: the statistic is ½χ²₀ + ½χ²₁ there); a second node that fails
       it is dropped and the one-node lag fitted again from the start; 4. the covariance of (log τ̂, q̂): the
       model's (the curvature of χ² in log τ for one node, 2/χ''; the Gauss–Newton information (AᵀA)⁻¹ of the
       whitened residuals' derivatives A for two), the sensor's share and the cluster-robust one
       (`lag_robust_variance`, `lag_temperature_error_variance`; the larger of the two, `_envelope`), and the
       spline's approximation share; 5. the coefficients' response to (log τ, q) enters their covariance,
       Cov y + G Cov(log τ̂, q̂) Gᵀ, so that every error reported includes it.
    Returns (fit, scores, lag document); the fit's plateaus carry the resonator temperatures.
    """
    from scipy.special import chdtri

    from .drift import plateau_covariance
    from .thermal import LAG_TEST_P, lag_nodes, profile_lag, plateau_temperatures

    from .brent import minimize_bounded

    from .temperature import SPLINE_PENALTY, for_temperatures

    tm_given = tm0
    if tm0.n_smooth > PROFILE_MAX_BASIS:     # the profile's model: flexible enough, cheap enough for 20 fits
        smooth = for_temperatures(pl.temperature_c, PROFILE_MAX_BASIS, "spline", SPLINE_PENALTY)
        tm0 = smooth.with_knee(tm0.knee_c, tm0.knee_width_c) if tm0.has_knee else smooth
    fit_kw = {k: v for k, v in kw.items() if k not in ("excess_noise", "smoothing")}
    at = lambda tau, q=0.0: dataclasses.replace(pl, temperature_c=plateau_temperatures(pl, tau, q=q), lag_s=tau,  # noqa: E731
                                                lag_q=q if tau > 0 else 0.0)
    white = plateau_covariance(pl, pl.pooled_covariance(), None)
    last = {}                   # each model's latest (τ, q, solution): a (τ, q) near it starts from it
    kw_tau = {k: v for k, v in kw.items() if k != "smoothing"}

    def full_fit(res, tau, q, start=None):
        """The chosen model refitted at (τ, q) with the full noise model, and its coarser knots under that
        fit's covariance (their difference holds τ's step too). `start`: a fit of that model near (τ, q), whose
        coefficients and noise estimate it starts from."""
        coarser = res.coarser
        warm = {} if start is None else {"start_coef": start.coef, "drift_start": (start.noise or {}).get("drift")}
        res = fit_turntable(at(tau, q), temperature_model=res.temperature_model, **warm, **kw_tau)
        if coarser is not None:
            try:
                coarser = fit_turntable(at(tau, q), temperature_model=coarser.temperature_model,
                                        noise_cov=res.plateau_cov, **kw_tau)
            except InputError:
                pass
        return dataclasses.replace(res, coarser=coarser)
    dof_of = {}

    def white_fit(tau, tm, q=0.0):
        _say(f"thermal lag: tau_th = {tau:.5g} s" + (f", second node q = {q:.4g}" if q else ""))
        tau_last, q_last, coef = last.get(tm, (None, None, None))
        near = (tau_last is not None and abs(math.log((tau + 1.0) / (tau_last + 1.0))) < WARM_START_LOG_TAU
                and abs(q - q_last) < WARM_START_Q)
        try:
            r = fit_turntable(at(tau, q), temperature_model=tm, noise_cov=white, excess_noise=False,
                              start_coef=coef if near else None, **fit_kw)
            if near and not r.converged:        # the warm start was a worse one: from the linear products
                r = fit_turntable(at(tau, q), temperature_model=tm, noise_cov=white, excess_noise=False, **fit_kw)
        except InputError:      # a lag that squeezes the temperatures off some of the model's knots
            return None
        last[tm] = (tau, q, r.coef)
        dof_of[tm] = r.dof
        return r

    def chi2_white(tau, tm, q=0.0):
        r = white_fit(tau, tm, q)
        return math.inf if r is None else r.chi2

    threshold = float(chdtri(1, LAG_TEST_P))
    prof = profile_lag(lambda tau: chi2_white(tau, tm0), screen=LAG_SCREEN * threshold)
    tau, q = prof["tau_s"], 0.0
    doc0 = {"model": LAG_ONE_NODE, "nodes": 1,
            "selected": "likelihood-ratio test", "test_p": LAG_TEST_P, "tau_best_s": tau,
            "profile_chi2_white": prof["grid"], "edge": prof["edge"], "screened": prof["screened"], **(second or {})}
    if tau == 0:
        return *at_zero(), {**doc0, "tau_s": 0.0, "tau_s_stderr": 0.0, "kept": False, "delta_chi2": 0.0}
    if two_node:        # a second node: screened along q at τ̂ first, in the white fit's own units (its reduced χ²)
        r = minimize_bounded(lambda v: chi2_white(tau, tm0, v), 0.0, 0.25, xatol=1e-3, maxiter=20)
        unit = max(r.fun / max(dof_of.get(tm0, 1), 1), 1.0)
        doc0["second_node_profile"] = {"q": float(r.x), "delta_chi2_white": float(prof["chi2"] - r.fun),
                                       "reduced_chi2_white": float(unit)}
        if (prof["chi2"] - r.fun) / unit > LAG_SCREEN * threshold:
            tau, q, _ = _lm_lag(lambda t, v: white_fit(t, tm0, v), tau, float(r.x))
    pl_tau = at(tau, q)
    res1, scores1 = fit_temperature(pl_tau, selection, degree, **kw)
    tm1 = res1.temperature_model
    reselect = LAG_RESELECTIONS
    while tm1 != tm0:          # the chosen model's own best (τ, q), near the profile's
        f_here = chi2_white(tau, tm1, q)
        if q > 0:
            tau_n, q_n, f_n = _lm_lag(lambda t, v: white_fit(t, tm1, v), tau, q)
        else:
            tau_n, q_n, f_n = _best_lag(lambda t, v: chi2_white(t, tm1, v), tau, q, f_here, q_half=None)
        if abs(math.log(tau_n / tau)) <= 1e-6 and abs(q_n - q) <= 1e-5:
            break
        # the move's worth in the white fit's own units (its reduced χ²): a significant one re-chooses the model
        # there, as the profile's model (no knee, at most PROFILE_MAX_BASIS functions) can put τ̂ where a knee
        # does not fit at all (`LAG_RESELECT_CHI2`)
        gain = (f_here - f_n) / max(f_n / max(res1.dof, 1), 1e-300)
        tau, q = tau_n, q_n
        if reselect and gain > LAG_RESELECT_CHI2:
            reselect -= 1
            _say(f"thermal lag: the temperature model chosen again at tau_th {tau:.5g} s")
            res_n, scores_n = fit_temperature(at(tau, q), selection, degree, **kw)
            changed = res_n.temperature_model != tm1
            res1, scores1, tm1 = res_n, scores_n, res_n.temperature_model
            if changed:
                continue        # that model's own τ̂
            break
        res1 = full_fit(res1, tau, q)
        break
    C = res1.plateau_cov
    fixed_fit = lambda t, v=q: fit_turntable(at(t, v), temperature_model=tm1, noise_cov=C, excess_noise=False, **fit_kw)  # noqa: E731
    r_hat = fixed_fit(tau)
    # (τ̂, q̂) under the fit's own covariance: the profile's are white-weighted, and where the plateau means share
    # a drift (flicker) the GLS puts τ̂ elsewhere, by more than its own error (a 10 min lag under flicker 1.5e-5:
    # 599.3 s white-weighted against 599.95 s under C, the C-error 0.07 s; the heating/cooling test, at C, then
    # saw the difference: chi2 133 on 16 dof, 17.7 at the true 600 s)
    tau_c, q_c, f_c = _lag_under(fixed_fit, tau, q, r_hat.chi2)
    doc0.update(tau_white_s=tau, delta_chi2_refined=float(r_hat.chi2 - f_c), refined=bool(r_hat.chi2 - f_c > LAG_REFINE_CHI2))
    if doc0["refined"]:
        _say(f"thermal lag: tau_th {tau:.6g} -> {tau_c:.6g} s under the fit's own plateau covariance")
        tau, q = tau_c, q_c
        res1 = full_fit(res1, tau, q, start=res1)
        C = res1.plateau_cov
        fixed_fit = lambda t, v=q: fit_turntable(at(t, v), temperature_model=tm1, noise_cov=C, excess_noise=False, **fit_kw)  # noqa: E731
        r_hat = fixed_fit(tau)
    try:
        delta, source = fixed_fit(0.0).chi2 - r_hat.chi2, "the chosen model, its plateau covariance held fixed"
    except InputError:
        # the model chosen at τ̂ is not identified at τ = 0 (a spline whose knots only the lagged temperatures
        # reach, between the soaks of a soak plan): the test is the profile's, of the τ = 0 model
        delta, source = chi2_white(0.0, tm0) - chi2_white(tau, tm0), "the profile's model, white weights"
    doc = {**doc0, "delta_chi2": float(delta), "delta_chi2_of": source, "threshold": threshold}
    if q > 0:       # the second node's own test: the best one node under the same covariance
        r1 = minimize_bounded(lambda x: fixed_fit(math.exp(x), 0.0).chi2, math.log(tau) - 0.1, math.log(tau) + 0.1,
                              xatol=1e-6, maxiter=30)
        test = {"delta_chi2_second_node": float(r1.fun - r_hat.chi2),
                "threshold_second_node": float(chdtri(1, 2 * LAG_TEST_P)), "tau_one_node_s": float(math.exp(r1.x))}
        if not test["delta_chi2_second_node"] > test["threshold_second_node"]:
            _say("thermal lag: the second node is not significant; one node again")
            return _fit_lag(pl, tm_given, at_zero, selection, degree, kw, two_node=False,
                            second={"second_node_rejected": test})
        doc.update(test)
    d = 0.1
    r_lo, r_hi = fixed_fit(tau * math.exp(-d)), fixed_fit(tau * math.exp(d))
    curv = (r_lo.chi2 - 2 * r_hat.chi2 + r_hi.chi2) / d**2
    if delta <= threshold or not curv > 0:
        return *at_zero(), {**doc, "tau_s": 0.0, "tau_s_stderr": 0.0, "kept": False}
    pairs = [(r_lo, r_hi, 2 * d)]
    if q > 0:               # the shape's step: ±0.01 in q, inside [0, ¼]
        q_lo, q_hi = max(q - LAG_Q_STEP, 0.0), min(q + LAG_Q_STEP, 0.25)
        pairs.append((fixed_fit(tau, q_lo), fixed_fit(tau, q_hi), q_hi - q_lo))
    a_raw = np.stack([(np.ravel(hi.residuals) - np.ravel(lo.residuals)) / h for lo, hi, h in pairs], axis=1)
    G = np.stack([(np.asarray(hi.solution.y) - np.asarray(lo.solution.y)) / h for lo, hi, h in pairs], axis=1)
    cov_robust, blocks = lag_robust_variance(pl, C, r_hat.residuals, a_raw)
    cov_sensor, cov_t_lag = lag_temperature_error_variance(r_hat, C, a_raw)
    cov_model = np.array([[2.0 / curv]]) if q == 0 else np.linalg.inv(_whitened_information(C, a_raw))
    cov_lag = _envelope(cov_model + cov_sensor, cov_robust)
    approx = {}
    cov_approx = np.zeros_like(cov_lag)
    if res1.coarser is not None:
        # the spline's approximation error moves τ̂ (and q̂) too: those of the next coarser knots, and Richardson's
        # divisor, as `spline_model_error` does for the table
        tm_c = res1.coarser.temperature_model
        for half in (0.05, 0.5):        # ±5 % in τ, widened once when its τ̂ ends on a bound
            if q > 0:
                tau_c, q_c, f_c = _lm_lag(lambda t, v: white_fit(t, tm_c, v), tau, q)
            else:
                tau_c, q_c, f_c = _best_lag(lambda t, v: chi2_white(t, tm_c, v), tau, q, math.inf, half=half,
                                            q_half=None, xatol=1e-7, maxiter=40)
            if abs(math.log(tau_c / tau)) < 0.98 * half:
                break
        if math.isfinite(f_c) and abs(math.log(tau_c / tau)) < 0.98 * half:
            div = richardson_divisor(tm1, tm_c)
            shares = np.array([math.log(tau_c / tau), q_c - q][: len(pairs)]) / div
            cov_approx = np.diag(shares**2)
            approx = {"tau_coarser_s": float(tau_c), "tau_coarser_model": tm_c.describe(),
                      "tau_s_stderr_approximation": float(tau * abs(shares[0]))}
            if q > 0:
                approx.update(q_coarser=float(q_c), q_stderr_approximation=float(abs(shares[1])))
    if not approx and (tm1.is_spline or tm1.has_knee):
        doc["tau_s_stderr_scope"] = LAG_SPLINE_STDERR_NOTE
    cov_total = cov_lag + cov_approx
    # every coefficient's response to (log τ, q), with their whole covariance (the approximation share too)
    added = G @ cov_total @ G.T
    if cov_t_lag is not None:            # the sensor's error moves the coefficients and the lag together
        for k in range(len(pairs)):
            c = lag_cross_covariance(lambda p: fit_turntable(p, temperature_model=tm1, noise_cov=C, excess_noise=False,
                                                             start_coef=r_hat.coef, **fit_kw), at(tau, q), r_hat,
                                     cov_t_lag[:, k])
            added = added + np.outer(c, G[:, k]) + np.outer(G[:, k], c)
    res = _with_cov_y(res1, res1.solution.cov_y + added)
    out = {**doc, "tau_s": tau, "tau_s_stderr": float(tau * math.sqrt(cov_total[0, 0])), "kept": True,
           "_residual_derivative": a_raw,
           "tau_s_stderr_model": float(tau * math.sqrt(cov_model[0, 0])),
           "tau_s_stderr_robust": float(tau * math.sqrt(cov_robust[0, 0])), "robust_blocks": blocks,
           "tau_s_stderr_sensor": float(tau * math.sqrt(max(cov_sensor[0, 0], 0.0))), **approx,
           "covariance_added": added}
    if q > 0:
        tau1, tau2 = lag_nodes(tau, q)
        root = math.sqrt(max(1.0 - 4.0 * q, 1e-300))
        J = np.array([[tau1, -tau / root], [tau2, tau / root]])      # ∂(τ₁, τ₂)/∂(log τ, q)
        cov_nodes = J @ cov_total @ J.T
        out.update(model=LAG_TWO_NODES, nodes=2, q=float(q), q_stderr=float(math.sqrt(cov_total[1, 1])),
                   tau1_s=float(tau1), tau2_s=float(tau2), tau1_s_stderr=float(math.sqrt(cov_nodes[0, 0])),
                   tau2_s_stderr=float(math.sqrt(cov_nodes[1, 1])),
                   correlation_log_tau_q=float(cov_total[0, 1] / math.sqrt(cov_total[0, 0] * cov_total[1, 1])))
    return res, scores1, out


LAG_ONE_NODE = "first-order lag of the logged temperature, tau_th dT_r/dt = T_log - T_r"
LAG_TWO_NODES = ("two-node lag of the logged temperature: T_r = H T_log, H(s) = 1/((1 + s tau1)(1 + s tau2)), "
                 "tau_s = tau1 + tau2, q = tau1 tau2 / tau_s^2")
"""fit.json ``thermal_lag.model`` of one node and of two (`gyroid.thermal`)."""

LAG_Q_STEP = 0.01
"""The step in the two-node shape q of the central differences in `_fit_lag` (one-sided within [0, ¼])."""

WARM_START_Q = 0.02
"""A profile fit starts from the last solution of its model only when that q was within this (and τ within
`WARM_START_LOG_TAU`)."""


def _best_lag(chi2_at, tau: float, q: float, f: float, half: float = 0.05, q_half: float | None = None,
              xatol: float = 1e-6, maxiter: int = 30) -> tuple[float, float, float]:
    """The τ [s] that minimises ``chi2_at(τ, q)`` within ±`half` in log τ of `tau` (bounded Brent), kept only where
    it lowers the value `f` (``inf``: not known). Returns (τ, q, value)."""
    from .brent import minimize_bounded

    x0 = math.log(tau)
    r = minimize_bounded(lambda x: chi2_at(math.exp(x), q), x0 - half, x0 + half, xatol=xatol, maxiter=maxiter)
    return (math.exp(r.x), q, r.fun) if r.fun < f else (tau, q, f)


LAG_REFINE_CHI2 = 1.0
"""`_fit_lag` moves τ̂ (and q̂) to the optimum under the chosen fit's own plateau covariance, and refits there,
when that lowers the fit's χ² by more than this (a 1σ move of the lag)."""


def _lag_under(fixed_fit, tau: float, q: float, f: float) -> tuple[float, float, float]:
    """(τ, q, χ²) at the least χ² of ``fixed_fit(τ, q)`` (a fit under one plateau covariance) near (τ, q). One node:
    Newton steps in log τ on the parabola through ±h, h = `LAG_NEWTON_STEP` and then the last step's length (the χ²
    of a lag is close to quadratic in log τ over its error: three fits a step, where a bounded Brent search took
    15–25), at most four, each to the lowest of the three points and the vertex; two nodes: `_lm_lag`. (τ, q, f) where nothing lower than `f` is found."""
    def chi2(t, v=0.0):
        try:
            return fixed_fit(t, v).chi2
        except InputError:
            return math.inf

    if q > 0:
        def fit_at(t, v):
            try:
                return fixed_fit(t, v)
            except InputError:
                return None
        t, v, g = _lm_lag(fit_at, tau, q)
        return (t, v, g) if g < f else (tau, q, f)
    x, h = math.log(tau), LAG_NEWTON_STEP
    for _ in range(4):
        lo, hi = chi2(math.exp(x - h)), chi2(math.exp(x + h))
        curv = lo - 2.0 * f + hi
        if not (math.isfinite(lo) and math.isfinite(hi)):
            break
        step = -0.5 * h * (hi - lo) / curv if curv > 0 else math.copysign(4.0 * h, lo - hi)
        step = max(min(step, 0.5), -0.5)          # at most a factor e^½ in τ a step
        x_new = x + step
        g = chi2(math.exp(x_new))
        best = min((g, x_new), (lo, x - h), (hi, x + h))
        if not best[0] < f:
            break
        gain, (f, x) = f - best[0], best
        if gain < 0.01:
            break
        # the next parabola over the last step's length (its central difference is biased by the cubic term,
        # ∝ h²), not below a tenth of the first (the fits' own rounding)
        h = max(min(h, abs(step)), 0.1 * LAG_NEWTON_STEP)
    return math.exp(x), 0.0, f


LAG_NEWTON_STEP = 1e-3
"""`_lag_under`'s step in log τ for the parabola (0.6 s at τ = 600 s, where a lag's error under flicker is 0.04–0.08 s
and χ² rises by about (0.6/0.06)² = 100: well above the fits' rounding, inside the parabola's range)."""


def _lm_profile(fit_at, x0, lo, hi, steps, max_iter: int = 25):
    """The point x of a box [lo, hi] (a few nonlinear parameters) where the χ² of ``fit_at(x)`` is least, ``fit_at``
    a fit with the linear coefficients refitted at x (variable projection), or None where it cannot be made:
    Levenberg–Marquardt on its whitened residuals, the Jacobian by forward differences of ``steps`` (taken
    backwards at an upper bound); a step that leaves the box is cut at its faces, and a coordinate on a face the
    gradient presses against is held there. Returns (x, χ², the fit at x)."""
    def at(x):
        r = fit_at(x)
        if r is None:
            return None, math.inf, None
        _, W = whitener(r.plateau_cov, dense=len(r.plateaus) <= DENSE_WHITENING_MAX)
        v = times(W, np.ravel(r.residuals))
        return v, float(v @ v), r

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    x = np.clip(np.asarray(x0, dtype=np.float64), lo, hi)
    n = len(x)
    v, f, r = at(x)
    if v is None:
        return x, math.inf, None
    mu = 1e-3
    for _ in range(max_iter):
        J = np.empty((len(v), n))
        for k, h in enumerate(steps):
            e = np.zeros(n)
            e[k] = h if x[k] + h <= hi[k] else -h
            vk, _, _ = at(x + e)
            if vk is None:
                return x, f, r
            J[:, k] = (vk - v) / e[k]
        g, A = J.T @ v, J.T @ J
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
        if not free.any():
            break
        for _ in range(8):
            step = np.zeros(n)
            Af = A[np.ix_(free, free)]
            step[free] = np.linalg.solve(Af + mu * np.diag(np.diag(Af)), -g[free])
            x_new = np.clip(x + step, lo, hi)
            v_new, f_new, r_new = at(x_new)
            if f_new < f:
                break
            mu *= 4.0
        else:
            break
        done = np.all(np.abs(x_new - x) < 1e-6) or f - f_new < 1e-10 * f
        x, v, f, r, mu = x_new, v_new, f_new, r_new, max(mu / 3.0, 1e-9)
        if done:
            break
    return x, f, r


def _lm_lag(fit_at, tau: float, q: float, max_iter: int = 25) -> tuple[float, float, float]:
    """The two-node lag (τ [s], q ∈ [0, ¼]) that minimises the χ² of ``fit_at(τ, q)``: `_lm_profile` in (log τ, q).
    A ramp and a corner do not measure τ and q apart: on a 10 + 5 min lag with 10 min soaks χ² falls along a
    valley across both, which alternating one-dimensional searches climbed in steps of 0.01 in q. Returns
    (τ, q, χ²)."""
    x, f, _ = _lm_profile(lambda x: fit_at(math.exp(x[0]), float(x[1])), (math.log(tau), q), (-math.inf, 0.0),
                          (math.inf, 0.25), (LM_STEP_LOG_TAU, LM_STEP_Q), max_iter)
    return math.exp(x[0]), float(x[1]), f


LM_STEP_LOG_TAU = 1e-3
LM_STEP_Q = 1e-3
"""Forward-difference steps of `_lm_lag` in log τ and in q."""


def _whitened_information(C, a_raw: np.ndarray) -> np.ndarray:
    """AᵀA, A = L⁻¹ a_raw (C = LLᵀ, `whitener`): the Gauss–Newton information of the lag's parameters."""
    _, W = whitener(C, dense=len(a_raw) // 2 <= DENSE_WHITENING_MAX)
    A = times(W, a_raw)
    return A.T @ A


def _envelope(S: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The smallest covariance that is at least S and at least R along every direction of S's eigenbasis after
    whitening by S (S^{½} max(I, S^{−½} R S^{−½}) S^{½}): for one parameter max(S, R)."""
    if not np.all(np.isfinite(R)) or not np.any(R):
        return S
    L = np.linalg.cholesky(S)
    Li = np.linalg.inv(L)
    lam, V = np.linalg.eigh(Li @ R @ Li.T)
    return L @ (V * np.maximum(lam, 1.0)) @ V.T @ L.T


LAG_RESELECT_CHI2 = 9.0
"""`_fit_lag` chooses the temperature model again at the chosen model's own τ̂ when moving there from the
profile's τ̂ lowers the white-weighted χ² by more than this many times its reduced χ² (a 3σ move). On a 2° knee
(0 °C, 3 °C wide) with soaks every 10 °C and a 10 min lag, the profile's spline without a knee put τ̂ at 593 s
(truth 600 s, stated 1σ 0.26 s); at 593 s a knee fits to χ² 17 000–19 000, at 600 s to 724–734 (white weights,
2 700 plateaus), so the selection made at 593 s took its finest spline."""

LAG_RESELECTIONS = 2
"""Times `_fit_lag` chooses the temperature model again at most (`LAG_RESELECT_CHI2`)."""


LAG_SPLINE_STDERR_NOTE = ("a lower bound: without the temperature model's approximation error, which moves tau_th too "
                          "and is estimated from a fit with coarser knots, which this model has none of (a spline "
                          "given by --temperature-model, a knee on a polynomial) or whose tau_th left +-50 %; "
                          "docs/thermal.md")
"""Why τ_th's stated error is not the whole error when the temperature model is a spline or a knee without a
usable coarser fit (a spline given, not chosen by ``auto``; a knee on a polynomial; a coarser τ̂ beyond ±50 %:
`_fit_lag`): fit.json's and lut.json's ``thermal_lag.tau_s_stderr_scope``, and a ``WARNING:`` line of
`gyroid fit` and `gyroid lut`."""

LAG_ROBUST_BLOCKS = 10
"""Time blocks of the cluster-robust variance of log τ_th (`lag_robust_variance`)."""


def lag_robust_variance(pl: Plateaus, C, resid, a_raw) -> tuple[np.ndarray, int]:
    """Cluster-robust (sandwich) covariance of the lag's parameters θ (log τ̂_th, and q̂ for two nodes) over
    `LAG_ROBUST_BLOCKS` contiguous time blocks of plateaus. With r the whitened residuals (innovations in time
    order, C = LLᵀ, r = L⁻¹(m − ẑ)) at θ̂ and A = L⁻¹ a_raw, a_raw (2N, k) the residuals' derivatives along θ (the
    coefficients refitted; central differences), the score of block b is s_b = Σ_{j∈b} r_j A_j and

        Cov(θ̂) = B/(B − 1) · I⁻¹ (Σ_b s_b s_bᵀ) I⁻¹,   I = AᵀA,

    against the model's I⁻¹ (one parameter: B/(B − 1) Σ_b s_b² / (aᵀa)²). A temperature law that misfits (an
    Arrhenius or a knee shape the basis only approximates) puts its derivative's error into the heating/cooling
    difference that measures τ_th, in residuals correlated along each leg, which the model-based variance takes
    for independent noise (τ_th z up to 7 on Arrhenius logs); the robust one sees their pattern. The larger of
    the two is reported (`_envelope`). Returns (covariance (k, k), number of blocks used)."""
    L, W = whitener(C, dense=False)
    from scipy.linalg import solve_triangular

    n = len(pl.t_start_s)
    # the plateau of each pair of whitened rows: a semiseparable factor's rows are in its own order (file, time)
    at_row = np.asarray(W.factor.perm) if hasattr(W, "factor") else np.arange(n)

    def white(v):
        v = np.asarray(v, dtype=np.float64).reshape(2 * n, -1)
        if hasattr(W, "factor"):
            return times(W, v)
        if L.ndim == 3:
            return np.linalg.solve(L, v.reshape(-1, 2, v.shape[1])).reshape(v.shape)
        return solve_triangular(L, v, lower=True, check_finite=False)

    A = white(a_raw)
    k = A.shape[1]
    r = white(resid)[:, 0]
    info = A.T @ A
    order = np.argsort(pl.t_start_s, kind="stable")
    B = min(LAG_ROBUST_BLOCKS, len(order) // 2)
    if B < 2 or not np.linalg.det(info) > 0:
        return np.zeros((k, k)), 0
    row_of = np.empty(n, dtype=np.int64)
    row_of[at_row] = np.arange(n)
    rows = (2 * row_of[order][:, None] + np.arange(2)[None, :])  # plateau i's two rows, in time order
    score = (r[:, None] * A)[rows].sum(axis=1)                   # per plateau, (N, k)
    s_b = np.array([blk.sum(axis=0) for blk in np.array_split(score, B)])
    inv = np.linalg.inv(info)
    return B / (B - 1) * inv @ (s_b.T @ s_b) @ inv, int(B)


def lag_temperature_error_variance(res: FitResult, C, a_raw) -> tuple[np.ndarray, np.ndarray | None]:
    """The share of Cov(θ̂) (θ = log τ̂_th, and q̂ for two nodes) that the lag filter's error e_T of the plateau
    temperatures brings through its correlation across plateaus (`gyroid.thermal.temperature_error_cross_times`,
    K), which the plateau covariance C holds only on its diagonal, and the covariance of e_T with θ̂ (N, k): with
    a_raw (2N, k) the residuals' (data − model) derivatives along θ (central differences), A = W a_raw whitened
    and G the slopes ∂m/∂T of `res` (the fit at θ̂), the data move by −G e_T, so δθ̂ = I⁻¹ Hᵀ e_T, I = AᵀA, and

        ΔCov(θ̂) = I⁻¹ Hᵀ K H I⁻¹,   Cov(e_T, θ̂) = K H I⁻¹,   H = Gᵀ C⁻¹ a_raw (per plateau, (N, k)).

    Arrhenius logs with a 5 min lag: without it τ̂'s errors were 3–5× the stated σ (and 1× without sensor noise).
    (zeros, None) without a lag, a trace or sensor noise."""
    from .thermal import temperature_error_cross_times

    pl = res.plateaus
    a_raw = np.asarray(a_raw, dtype=np.float64).reshape(2 * len(pl), -1)
    k = a_raw.shape[1]
    _, W = whitener(C, dense=len(pl) <= DENSE_WHITENING_MAX)
    A = times(W, a_raw)
    info = A.T @ A
    if not np.linalg.det(info) > 0:
        return np.zeros((k, k)), None
    g = _dm_dT(res.temperature_model, res.coef, pl.temperature_c, on_device(pl.theta_deg),
               on_device(pl.table_rate_dps + res.earth_rate_dps))
    H = np.einsum("nc,nck->nk", g, times(W, A, transpose=True).reshape(-1, 2, k))
    KH = temperature_error_cross_times(pl, H)
    if KH is None:
        return np.zeros((k, k)), None
    inv = np.linalg.inv(info)
    cov = inv @ (H.T @ KH) @ inv
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    return (V * np.maximum(lam, 0.0)) @ V.T, KH @ inv


def lag_cross_covariance(fit_at, pl: Plateaus, res: FitResult, cov_t_tau: np.ndarray) -> np.ndarray:
    """Cov(δy, log τ̂) (free coefficients y): δy the coefficients' error at fixed τ that the temperature errors
    e_T bring (`temperature_error_sandwich`'s), log τ̂'s their share (`lag_temperature_error_variance`); both
    come from the same e_T, so the coefficients' covariance holds c gᵀ + g cᵀ besides the two, g = ∂y/∂log τ.
    With the data moved by −G e_T and R the fit's linear response to a change of the plateau means,
    c = −R G Cov(e_T, log τ̂), R taken by refitting (`fit_at(plateaus)`: the fit at τ̂ with its plateau covariance
    held) with the means moved by ±ε G Cov(e_T, log τ̂), ε sized to a tenth of the smallest plateau σ."""
    g = _dm_dT(res.temperature_model, res.coef, pl.temperature_c, on_device(pl.theta_deg),
               on_device(pl.table_rate_dps + res.earth_rate_dps))
    dm = g * cov_t_tau[:, None]                                                 # (N, 2)
    sigma = np.sqrt(np.diag(pl.pooled_covariance()))[None, :] / np.sqrt(pl.n)[:, None]
    peak = float(np.max(np.abs(dm) / sigma))
    if not peak > 0:
        return np.zeros(len(np.asarray(res.solution.y)))
    eps = 0.1 / peak
    y_up, y_dn = (np.asarray(fit_at(dataclasses.replace(pl, mean=pl.mean + s * eps * dm)).solution.y)
                  for s in (1.0, -1.0))
    return -(y_up - y_dn) / (2 * eps)


def _with_cov_y(res: FitResult, cov_y: np.ndarray) -> FitResult:
    """`res` with the covariance of its free coefficients replaced, and every error at T_ref recomputed."""
    sol = res.solution._replace(cov_y=cov_y)
    tm = res.temperature_model
    b_ref = tm.basis(np.array([tm.t_ref_c]))
    _, g = (np.asarray(a)[0] for a in _grid_eval(on_device(sol.y), on_device(sol.scale), on_device(sol.fixed_flat),
                                                on_device(b_ref), np.zeros((1, 1)), free_index=sol.free_index,
                                                fn=_products_and_derived))
    names = sorted(DERIVED_UNITS)
    cov_free = cov_y * np.outer(sol.scale, sol.scale)
    m = tm.n_basis
    se_ref = dict.fromkeys(PARAM_NAMES, 0.0)
    for k, i in enumerate(res.gauge_spec.free_index):
        blk = slice(k * m, (k + 1) * m)
        se_ref[PARAM_NAMES[i]] = float(stderr_along(b_ref[:1], cov_free[blk, blk])[0])
    return dataclasses.replace(res, solution=sol, cov_free=cov_free, cov_products=g[:6] @ cov_y @ g[:6].T,
                               product_stderr=Products(*stderr_along(g[:6], cov_y).tolist()),
                               derived_stderr=dict(zip(names, stderr_along(g[6:], cov_y).tolist())),
                               param_stderr_ref=Params(**se_ref))


ESTIMATOR_WITHIN = ("GLS on plateau means; Cov = S/n_i + flicker + random walk, (F, q) per channel by maximum "
                    "likelihood of the within-plateau Haar statistics alone (more than REML_MAX_PLATEAUS plateaus)")
ESTIMATOR_BLOCKS = ("GLS on plateau means; Cov = S/n_i + flicker + random walk; which terms by the within-plateau Haar "
                    "statistics, their (F, q) per channel by maximum likelihood of those and of the REML of the means "
                    "of blocks of consecutive plateaus together (more than REML_MAX_PLATEAUS plateaus; "
                    "gyroid.drift.BlockMeans)")
ESTIMATOR_WITHIN_NAME, ESTIMATOR_BLOCKS_NAME = "within-plateau", "within-plateau and block-mean REML"
LONG_LOG_ESTIMATORS = {ESTIMATOR_WITHIN_NAME: ESTIMATOR_WITHIN, ESTIMATOR_BLOCKS_NAME: ESTIMATOR_BLOCKS}
"""``noise.drift.estimator`` above `REML_MAX_PLATEAUS` plateaus: no posterior average over the noise parameters
(`marginal_covariance` is O(N³))."""

PROFILE_MAX_BASIS = 27
"""The thermal-lag profile fits a temperature model of at most this many basis functions (`_fit_lag`)."""

REML_MAX_PLATEAUS = 600
"""Above this many plateaus (a chamber log of hours) no REML of every plateau mean is made (each evaluation is
O(N³)): the terms are the ones seen inside the plateaus (`gyroid.drift.within_seen`), and their levels come from
the Haar statistics, the REML of block means and adjacent pairs together (`gyroid.drift.block_estimate`)."""

SF_SELECT_P = 0.01
"""p-value of the scale-factor score test below which `fit` adds the IEEE 1431 terms (plans with two or
more rate magnitudes)."""


def ieee1431_figures(res: "FitResult") -> dict | None:
    """IEEE Std 1431 scale-factor figures over the plan's rates, from the fitted terms (None when the model
    is linear), with delta-method standard errors:

    - nonlinearity: the largest deviation of the sensed rate Ω' from its least-squares straight line
      through the origin over the plan's rates, in ppm of the full scale (the largest |Ω|);
    - asymmetry: (K₊ − K₋)/K̄ in ppm, K± the least-squares slopes of Ω' against Ω over the positive and
      the negative rates, K̄ their mean;
    - the coefficients s₂, s₃, a themselves (`SCALE_FACTOR_TERMS`), in ppm.
    """
    if not res.scale_factor:
        return None
    terms = tuple(res.scale_factor)
    rates = np.unique(res.plateaus.table_rate_dps + res.earth_rate_dps)
    rates = rates[np.abs(rates) > 1e-9]
    Phi = np.column_stack([SCALE_FACTOR_TERMS[t][1](rates) for t in terms])
    full = float(np.max(np.abs(rates)))

    def figures(c):
        sensed = rates + Phi @ c
        slope = (rates @ sensed) / (rates @ rates)
        dev = sensed - slope * rates
        k = np.argmax(np.abs(dev))
        pos, neg = rates > 0, rates < 0
        kp = (rates[pos] @ sensed[pos]) / (rates[pos] @ rates[pos]) if pos.any() else math.nan
        kn = (rates[neg] @ sensed[neg]) / (rates[neg] @ rates[neg]) if neg.any() else math.nan
        return np.array([abs(dev[k]) / full * 1e6, (kp - kn) / (0.5 * (kp + kn)) * 1e6])

    c0 = np.array([res.scale_factor[t][0] for t in terms])
    f0 = figures(c0)
    G = np.column_stack([(figures(c0 + h) - figures(c0 - h)) / (2e-7) for h in np.eye(len(c0)) * 1e-7])
    cov = G @ res.scale_factor_cov @ G.T
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = {"nonlinearity_ppm": {"value": float(f0[0]), "stderr": float(se[0])},
           "asymmetry_ppm": {"value": float(f0[1]), "stderr": float(se[1])},
           "full_scale_dps": full, "rates_dps": rates.tolist()}
    out["coefficients_ppm"] = {t: {"value": res.scale_factor[t][0] * 1e6, "stderr": res.scale_factor[t][1] * 1e6,
                                   "term": SCALE_FACTOR_TERMS[t][0]} for t in terms}
    out["definitions"] = IEEE1431_DEFINITIONS
    return out


IEEE1431_DEFINITIONS = (
    "sensed rate = Omega + s2 Omega^2/(100 deg/s) + s3 Omega^3/(100 deg/s)^2 + (a/2)|Omega| in both channels; "
    "nonlinearity: largest deviation of the sensed rate from its least-squares line through the origin over the "
    "plan's rates, ppm of full scale; asymmetry: (K+ - K-)/mean(K+, K-), ppm, K+/- the least-squares slopes over "
    "the positive/negative rates")


KNEE_WIDTHS_C = (1.0, 2.0, 4.0, 8.0)
"""Widths w [°C] of the knees ``auto`` looks for (`knee_scan`)."""

KNEE_FITS = 1
"""Knees fitted per smooth base in ``auto``: the best-scoring widths of `knee_scan`."""


def knee_scan(res: FitResult, input_cov: np.ndarray | None = None, widths=KNEE_WIDTHS_C) -> list[tuple[float, float, float]]:
    """Where a knee (`gyroid.temperature.KNEE_COLUMNS`) would lower the χ² of a fit with a smooth temperature
    model most: [(score, T_k [°C], w [°C])], the best T_k for each width, best first.

    The score is the Lagrange-multiplier statistic of adding the knee's columns to every free parameter,
    sᵀ(GᵀG)⁻¹s with s = Gᵀr, r the residuals and G = W ∂m/∂p_i b_k(T) whitened by the white-noise blocks
    (S/n_i and the inputs' share `input_cov`); G is not projected on the fit's own columns, which makes the
    score a lower bound that favours narrow knees. It only ranks: the caller fits the best ones. O(N) per grid
    point (T_k every min(w/2, 1 °C) over the tested range): a whole scan costs less than one fit."""
    from .temperature import KNEE_COLUMNS, knee_columns

    pl, tm = res.plateaus, res.temperature_model
    T = pl.temperature_c
    free = list(res.gauge_spec.free_index)
    p = np.asarray(res.coef) @ tm.basis(T).T                                   # (6, N)
    rate = pl.table_rate_dps + res.earth_rate_dps
    D = []
    for i in free:
        h = 1e-6 * max(float(np.max(np.abs(p[i]))), 1e-30)
        dp = np.zeros_like(p)
        dp[i] = h
        D.append((np.asarray(_model_means(on_device(p + dp), pl.theta_deg, rate))
                  - np.asarray(_model_means(on_device(p - dp), pl.theta_deg, rate))) / (2 * h))
    D = np.stack(D, axis=-1)                                                   # (N, 2, nf)
    D /= np.sqrt(np.mean(D**2, axis=(0, 1)))
    blocks = pl.pooled_covariance()[None] / pl.n[:, None, None]
    if input_cov is not None:
        blocks = blocks + input_cov
    W = np.linalg.inv(np.linalg.cholesky(blocks))
    M = np.einsum("nij,njk->nik", W, D)                                        # (N, 2, nf)
    r = np.einsum("nij,nj->ni", W, np.asarray(res.residuals))
    u = np.einsum("nik,ni->nk", M, r)                                          # (N, nf)
    P = np.einsum("nik,nil->nkl", M, M).reshape(len(T), -1)                   # (N, nf²)
    nf, nk = len(free), KNEE_COLUMNS[tm.kind]
    lo, hi = float(T.min()), float(T.max())
    best = []
    for w in widths:
        step = min(w / 2.0, 1.0)
        top = (-math.inf, math.nan)
        for tk in np.arange(lo + step / 2, hi, step):
            b = knee_columns(T, tk, w, tm.t_scale_c, nk)                         # (N, nk)
            sv = (u.T @ b).ravel()                                              # (nf·4,)
            bb = (b[:, :, None] * b[:, None, :]).reshape(len(T), -1)
            H = (P.T @ bb).reshape(nf, nf, nk, nk).transpose(0, 2, 1, 3).reshape(nf * nk, nf * nk)
            stat = float(sv @ np.linalg.lstsq(H, sv, rcond=1e-10)[0])
            if stat > top[0]:
                top = (stat, float(tk))
        best.append((top[0], top[1], float(w)))
    return sorted(best, reverse=True)


DEGREE_STEP_P = 1e-3
"""`_degree_the_data_demand`: a polynomial winner of BIC is raised one degree while the likelihood-ratio test of the
next degree against it has p below this (the adequacy checks' level, `gyroid.adequacy.P_FAIL`)."""


def _degree_the_data_demand(best: str, fits: dict) -> str:
    """BIC's polynomial winner, raised one degree at a time while the next degree's likelihood-ratio test rejects
    it: Δχ² = χ²_d − χ²_{d+1} against χ²_{Δedf}, p < `DEGREE_STEP_P` (the candidates were scored under one plateau
    covariance, so Δχ² is the test's statistic). BIC's price, ln(2N) per coefficient (9.2 for 5 142 plateaus), can
    leave a degree the data resolve at many σ: a polynomial per *parameter* under the constant-k pin follows
    d·0.6/k(T), which is no polynomial when k has a tempco, and on a 5 142-plateau soak log (`chamber3`, k's
    tempco −4e−5/°C) BIC kept poly:4 over poly:5 by 17 while poly:5 lowered χ² by 29.2 on 5 coefficients
    (p = 2e−5): θ_B was 4.0 pointwise σ off, an error of 2.8e−5°. On a log whose laws are of degree d the test
    raises it on 0.1 % of logs, at a small cost in precision. Splines and knees are left as BIC chose them (a
    spline's approximation error is in its band, `spline_model_error`)."""
    from .adequacy import _chi2_sf

    while best.startswith("poly:") and f"poly:{int(best[5:]) + 1}" in fits:
        up = f"poly:{int(best[5:]) + 1}"
        r0, r1 = fits[best][1], fits[up][1]
        dof = int(round(r1.edf - r0.edf))
        if dof < 1 or not _chi2_sf(max(r0.chi2 - r1.chi2, 0.0), dof) < DEGREE_STEP_P:
            break
        _say(f"temperature model: {up} over BIC's {best}: chi2 lower by {r0.chi2 - r1.chi2:.3g} on {dof} "
             f"coefficients (likelihood-ratio p = {_chi2_sf(r0.chi2 - r1.chi2, dof):.2g} < {DEGREE_STEP_P:g})")
        best = up
    return best


KNEE_MAX_REDUCED_CHI2 = 100.0
"""``auto`` looks for a knee only when its best smooth candidate's reduced χ² is below this: a knee is a
refinement of a model that nearly fits, not the cure of a misfit of orders of magnitude (a thermal lag left
out gave 10⁶)."""

KNEE_SEARCH_FITS = 24
"""Fits `knee_refined` makes at most to place a knee."""

KNEE_SEARCH_TOLERANCE = 0.1
"""`knee_refined` stops when its steps are below this: T_k to this fraction of the width, log w to this."""

KNEE_SEARCH_CHI2 = 0.1
"""`knee_refined` also stops, once its steps were halved, when a round lowers χ² by less than this (times the
reduced χ² when that exceeds 1)."""


def knee_refined(pl: Plateaus, tm: TemperatureModel, noise_cov, white_cov=None, search: bool = True,
                 polish: bool = True, **kwargs) -> FitResult:
    """The fit with the knee's place T_k and width w where χ² is least: a compass search on (T_k, log w) from
    the grid point `knee_scan` chose, steps of w/2 and log √2 along each coordinate, a parabola's vertex
    through the three χ² of a coordinate tried too, both steps halved when no move lowers χ² (until
    `KNEE_SEARCH_TOLERANCE`, or a round gains less than `KNEE_SEARCH_CHI2`; `KNEE_SEARCH_FITS` fits at most), w kept in [0.5, 16] °C and T_k in the
    tested range; then Levenberg–Marquardt on (T_k, log w) from its best point (`_lm_profile`,
    `KNEE_LM_ITERATIONS`). A large knee is sharp in both: on a 2° step (w = 4 °C, a cold-side knee times a cubic
    law, 20 min lag) χ² was 2 756 at w = 4, 34 550 at w = 4.63 and 3 606 at T_k 0.79 °C away, and the compass
    search spent its 24 fits 0.3 °C from the truth, where ``temperature_structure`` failed (χ² 364 on 198 dof
    against 205 at the truth). ``search`` / ``polish`` False skip the compass search / the polish (``auto``
    polishes only its best knee: polishing every candidate doubled the suite's CPU time). The fits are made
    under `white_cov` (white noise: cheap) when given, and the fit at the last knee under `noise_cov`.

    Why not Newton steps from the derivative columns' coefficients (δT_k = −w c/a): the bump 1 − s² of
    width w is nearly a combination of B-splines a few °C apart, so the spline takes part of it and c is
    not the step's shift. On a 2° knee (w = 3 °C at 0 °C) with soaks every 10 °C those steps went from
    0.5 °C to 1.5–1.7 °C, 3.2–3.3 °C wide, or stayed at 0.5 °C, 2 °C wide: χ² 850–930 against 713 at the
    truth (white weights, 2 700 plateaus), which BIC then lost to the finest spline."""
    lo, hi = float(pl.temperature_c.min()), float(pl.temperature_c.max())
    step_cov = noise_cov if white_cov is None else white_cov
    w0 = tm.knee_width_c
    lw_lo, lw_hi = math.log(0.5), math.log(16.0)
    fits: dict = {}
    best = {"x": None, "r": None}

    def chi2_at(x) -> float:
        x = (float(np.clip(x[0], lo, hi)), float(np.clip(x[1], lw_lo, lw_hi)))
        key = (round(x[0], 9), round(x[1], 9))
        if key not in fits:
            if len(fits) >= KNEE_SEARCH_FITS:
                return math.inf
            r0 = best["r"]
            try:
                r = fit_turntable(pl, temperature_model=tm.with_knee(x[0], math.exp(x[1])), noise_cov=step_cov,
                                  start_coef=None if r0 is None else r0.coef, **kwargs)
            except InputError:
                r = None
            fits[key] = r
            if r is not None and (r0 is None or r.chi2 < r0.chi2):
                best["x"], best["r"] = x, r
        r = fits[key]
        return math.inf if r is None else r.chi2

    x = [tm.knee_c, math.log(w0)]
    if not math.isfinite(chi2_at(x)):
        raise InputError(kwargs.get("source", "<log>"), None, "the log cannot identify a knee there")
    h = [0.5 * w0, 0.5 * math.log(2.0)]
    halved = False
    while search and len(fits) < KNEE_SEARCH_FITS and (h[0] > KNEE_SEARCH_TOLERANCE * math.exp(x[1])
                                            or h[1] > KNEE_SEARCH_TOLERANCE):
        f_round = best["r"].chi2
        for i in (0, 1):
            centre, f0 = list(best["x"]), best["r"].chi2
            f = {}
            for sgn in (-1.0, 1.0):
                xt = list(centre)
                xt[i] += sgn * h[i]
                f[sgn] = chi2_at(xt)
            curv = f[-1.0] + f[1.0] - 2.0 * f0
            if math.isfinite(curv) and curv > 0:
                t = 0.5 * (f[-1.0] - f[1.0]) / curv          # the parabola's vertex, in steps from the centre
                if 0.05 < abs(t) <= 2.0:
                    xt = list(centre)
                    xt[i] += t * h[i]
                    chi2_at(xt)
        x = list(best["x"])
        gain = f_round - best["r"].chi2
        if halved and gain < KNEE_SEARCH_CHI2 * max(1.0, best["r"].chi2 / max(best["r"].dof, 1)):
            break                       # a finer place changes χ² by less than BIC could notice
        if gain <= 0.0:
            h, halved = [0.5 * h[0], 0.5 * h[1]], True
    def fit_at(x):
        try:
            return fit_turntable(pl, temperature_model=tm.with_knee(float(x[0]), math.exp(x[1])), noise_cov=step_cov,
                                 start_coef=best["r"].coef, **kwargs)
        except InputError:
            return None
    r = best["r"]
    if polish:
        w_best = math.exp(best["x"][1])
        _, f_lm, r_lm = _lm_profile(fit_at, best["x"], (lo, lw_lo), (hi, lw_hi), (KNEE_LM_STEP * w_best, KNEE_LM_STEP),
                                    KNEE_LM_ITERATIONS)
        r = r_lm if r_lm is not None and f_lm < best["r"].chi2 else best["r"]
    if step_cov is noise_cov:
        return r
    return fit_turntable(pl, temperature_model=r.temperature_model, noise_cov=noise_cov, start_coef=r.coef, **kwargs)


KNEE_LM_STEP = 1e-3
"""Forward-difference steps of `knee_refined`'s Levenberg–Marquardt polish: T_k in units of the width, log w."""

KNEE_LM_ITERATIONS = 8
"""Levenberg–Marquardt iterations `knee_refined` makes at most after its compass search."""


def selection_edge(scores: dict, both_ends: bool = False):
    """The winner of a model selection's `scores` (candidate → score, the smaller the better, in the order
    tried) when it is the most flexible of its family (or, `both_ends`, the first: λ grids), else None. The
    families of ``auto`` are the keys' prefixes (``poly:``, ``invspline:``, ``spline:``): the polynomials go on
    into the splines, so only the finest spline of either kind is an edge. Knees (keys ``knee:…``, tried after
    the smooth candidates) are not part of that grid: a spline of the finest knots winning over them still ends
    the search on its edge."""
    from .temperature import SPLINE_KINDS

    keys = [k for k in scores if not str(k).startswith("knee:")]
    best = min(scores, key=scores.get)
    if len(keys) < 2:
        return None
    family = str(best).partition(":")[0]
    if isinstance(best, str) and family in SPLINE_KINDS:
        return best if best == [k for k in keys if str(k).partition(":")[0] == family][-1] else None
    return best if best == keys[-1] or (both_ends and best == keys[0]) else None


@on_one_blas_thread
def fit_temperature(pl: Plateaus, selection: str = "fixed", degree: int | None = 0, max_degree: int = 5,
                    smoothing: float | None = None, max_basis: int | None = None, **kwargs) -> tuple[FitResult, dict]:
    """`fit_turntable` with a polynomial temperature model; the degree fixed, or chosen by BIC or CV.

    - ``bic``: every degree 0…`max_degree` is fitted with the noise model of the highest degree held
      fixed, and BIC = χ² + n_free·ln(2N) picks the degree, which is then refitted with its own noise model;
    - ``cv``: leave-one-temperature-out cross-validation (clusters of plateau temperatures more than
      2 °C apart): each cluster is predicted from the others (white-noise weights; a held-out
      plateau's variance is inflated 10¹² times, which keeps the compiled shapes) and the degree
      with the smallest held-out χ² wins.
    - ``spline``: a cubic smoothing spline with `degree` B-splines; its penalty λ is `smoothing`, or
      chosen by generalised cross-validation, GCV = n χ² / (n − edf)², over λ = 10⁻²…10⁶ (white-noise
      weights), widened by three decades at a time (up to 10⁻¹²…10¹⁸) while the best λ is on an edge, then
      refitted with the full noise model; a best λ still on an edge is reported by the caller;
    - ``auto``: polynomials of degree 0…`max_degree` and cubic splines with knots every 40, 20, …, 0.625 °C
      (`gyroid.temperature.spline_sizes`, penalty `SPLINE_PENALTY` only), uniform in T and in 1/T_K (these from
      the coarsest up to the first one that scores worse than the family's best so far), each with the plateau
      covariance of the most flexible spline in T held fixed; BIC = χ² + edf·ln(2N) picks, and the winner is
      refitted with its own noise model. The most flexible candidate winning is reported by the caller (the laws may hold
      structure finer than its knots). `max_basis`: splines of more B-splines are replaced by one of that many
      (the thermal-lag profile's model, which needs no finer one).
    Returns the fit and a table {degree or λ: score}.
    """
    from .temperature import SPLINE_KINDS, for_temperatures

    T = pl.temperature_c
    if selection in SPLINE_KINDS:
        if np.ptp(T) < 1.0:
            raise InputError(kwargs.get("source", "<log>"), None, "a spline temperature model needs logs spanning temperatures")
        scores = {}
        if smoothing is None:
            white = plateau_covariance(pl, pl.pooled_covariance(), None)
            kw = {k: v for k, v in kwargs.items() if k != "excess_noise"}
            n = 2 * len(pl)
            grid = list(10.0 ** np.arange(-2, 7))
            for _ in range(4):          # a best λ on an edge of the grid widens it by three decades that way
                for lam in grid:
                    if float(lam) not in scores:
                        r = fit_turntable(pl, temperature_model=for_temperatures(T, degree, selection, float(lam)),
                                          noise_cov=white, excess_noise=False, **kw)
                        scores[float(lam)] = n * r.chi2 / (n - r.edf) ** 2
                smoothing = min(scores, key=scores.get)
                lams = sorted(scores)
                if smoothing == lams[0] and lams[0] > 1e-12:
                    grid = [lams[0] * 10.0 ** -k for k in (1, 2, 3)]
                elif smoothing == lams[-1] and lams[-1] < 1e18:
                    grid = [lams[-1] * 10.0 ** k for k in (1, 2, 3)]
                else:
                    break
            scores = dict(sorted(scores.items()))
        return fit_turntable(pl, temperature_model=for_temperatures(T, degree, selection, smoothing), **kwargs), scores
    if selection == "fixed":
        if degree and np.ptp(T) < 1.0:
            raise InputError(kwargs.get("source", "<log>"), None,
                             f"a temperature model of degree {degree} needs logs spanning temperatures; "
                             f"these span {np.ptp(T):.2g} °C")
        return fit_turntable(pl, temperature_model=for_temperatures(T, degree), **kwargs), {}
    clusters = temperature_clusters(T)
    n_clusters = len(np.unique(clusters))
    top = min(max_degree, n_clusters - 1)
    if top < 1:
        raise InputError(kwargs.get("source", "<log>"), None,
                         "choosing a temperature model needs plateaus at two or more temperatures")
    scores = {}
    if selection == "auto":
        from .temperature import SPLINE_PENALTY, spline_sizes

        settings = len({(round(a, 6), round(b, 6)) for a, b in zip(pl.theta_deg, pl.table_rate_dps)})
        sizes = [k for k in spline_sizes(T, settings) if k > top + 1]
        if max_basis is not None and any(k > max_basis for k in sizes):
            sizes = [k for k in sizes if k < max_basis] + [max_basis]
        # the splines in 1/T_K before those in T, so that the reference below is the finest spline in T
        cands = [("poly", d) for d in range(top + 1)] + [(kind, k) for kind in SPLINE_KINDS[::-1] for k in sizes]

        def model(c):
            if c[0] == "knee":          # ("knee", smooth base, T_k, w)
                return model(c[1]).with_knee(c[2], c[3])
            return for_temperatures(T, c[1]) if c[0] == "poly" else for_temperatures(T, c[1], c[0], SPLINE_PENALTY)
        # the noise model of the most flexible candidate the plan identifies: the least a misfit can inflate it
        while True:
            try:
                ref = fit_turntable(pl, temperature_model=model(cands[-1]), **kwargs)
                break
            except InputError:
                if len(cands) == 1:
                    raise
                cands = cands[:-1]
        fits = {}
        inverse = []          # the scores of the splines in 1/T_K so far
        for c in cands:       # BIC = χ² + edf ln(2N), all under the reference's plateau covariance
            if c[0] == "invspline" and len(inverse) >= 2 and inverse[-1] > min(inverse):
                continue      # past the family's best: the finer ones are skipped (half the family's fits)
            _say(f"temperature model: {c[0]}:{c[1]} ({cands.index(c) + 1} of {len(cands)} candidates)")
            try:
                r = ref if c == cands[-1] else fit_turntable(pl, temperature_model=model(c),
                                                             noise_cov=ref.plateau_cov, **kwargs)
            except InputError:
                continue
            scores[f"{c[0]}:{c[1]}"] = r.chi2 + r.edf * math.log(2 * len(pl))
            fits[f"{c[0]}:{c[1]}"] = (c, r)
            if c[0] == "invspline":
                inverse.append(scores[f"{c[0]}:{c[1]}"])
        best = min(scores, key=scores.get)
        r_best = fits[best][1]
        if fits[best][0][0] in SPLINE_KINDS and max_basis is None and r_best.chi2 < KNEE_MAX_REDUCED_CHI2 * r_best.dof:
            # structure that a polynomial does not follow: is it a knee? Each smooth base (the best polynomial, the
            # best spline of each family of at most PROFILE_MAX_BASIS functions: a knee on the best spline of either
            # family alone, an invspline's, landed 4 °C off a 1° knee at 0 °C, refused) with a knee where
            # `knee_scan` scores best; BIC
            # counts T_k and w as two more parameters. Not for the lag profile's model (`max_basis`), nor where
            # the best fit is far off (a lag not yet modelled: knees there patch the misfit, in fits of
            # hundreds of steps)
            bases = [min((k for k in fits if fits[k][0][0] in kinds and (kinds == ("poly",) or fits[k][0][1] <= PROFILE_MAX_BASIS)),
                         key=scores.get, default=None) for kinds in (("poly",), ("spline",), ("invspline",))]
            white = plateau_covariance(ref.plateaus, ref.plateaus.pooled_covariance(), None)     # with the inputs'
            bases = [b for b in bases if b is not None]
            found = {}

            knee_base = {}

            def knee(b, tk, w, polish=False):
                _say(f"temperature model: a knee at {tk:.3g} °C, {w:.3g} °C wide, on {b}" + (", polished" if polish else ""))
                try:
                    r = knee_refined(pl, model(("knee", fits[b][0], tk, w)), ref.plateau_cov, white,
                                     search=not polish, polish=polish, **kwargs)
                except InputError:
                    return
                tk, w = r.temperature_model.knee_c, r.temperature_model.knee_width_c
                t_lo, t_hi = float(np.min(T)), float(np.max(T))
                if not t_lo + w <= tk <= t_hi - w:
                    _say(f"temperature model: the knee went to {tk:.3g} °C, {w:.3g} °C wide, less than a width "
                         f"inside the tested range: not a knee, dropped")
                    return          # extra curvature at an end, whose columns all but repeat the base's there
                key = f"knee:{b}:{tk:.3g}:{w:.3g}"
                scores[key] = r.chi2 + (r.edf + 2) * math.log(2 * len(pl))
                fits[key] = (("knee", fits[b][0], tk, w), r)
                knee_base[key] = b
                found.setdefault(b, []).append((tk, w))

            for b in bases:
                for _, tk, w in knee_scan(fits[b][1], ref.plateaus.input_cov)[:KNEE_FITS]:
                    knee(b, tk, w)
            # the best knee's place tried on the other spline bases too: a base's own scan can land beside the
            # knee (an invspline's 4 °C off a 1° knee at 0 °C, whose Arrhenius part it follows better than the
            # spline in T whose own knee was right)
            knees = [k for k in scores if k.startswith("knee:")]
            if knees:
                _, _, tk, w = fits[min(knees, key=scores.get)][0]
                for b in bases:
                    if fits[b][0][0] in SPLINE_KINDS and all(abs(t - tk) > 0.5 * w for t, _ in found.get(b, [])):
                        knee(b, tk, w)
                # the best knee polished (`knee_refined`'s Levenberg–Marquardt), scored as one more candidate
                kb = min((k for k in scores if k.startswith("knee:")), key=scores.get)
                knee(knee_base[kb], *fits[kb][0][2:], polish=True)
            best = min(scores, key=scores.get)
        best = _degree_the_data_demand(best, fits)
        out = ref if best == f"{cands[-1][0]}:{cands[-1][1]}" else fit_turntable(
            pl, temperature_model=model(fits[best][0]), **kwargs)
        # the spline's approximation error (`spline_model_error`, τ_th's share in `_fit_lag`) from its fit with the
        # next coarser knots of `spline_sizes`: a candidate's, or (below the smallest candidate, which has more
        # functions than the polynomials have terms) a fit of its own; with the chosen knee, if any
        c = fits[best][0]
        base, knee_of = (c[1], c[2:]) if c[0] == "knee" else (c, None)
        below = ([k for k in spline_sizes(T, settings) if 4 <= k < base[1]]
                 if base[0] in SPLINE_KINDS and max_basis is None else [])     # (not for the lag profile's model)
        if below:
            cc = (base[0], max(below))
            try:
                coarser = (fits[f"{cc[0]}:{cc[1]}"][1] if knee_of is None and f"{cc[0]}:{cc[1]}" in fits else
                           fit_turntable(pl, temperature_model=model(cc if knee_of is None else ("knee", cc, *knee_of)),
                                         noise_cov=ref.plateau_cov, **kwargs))
                out = dataclasses.replace(out, coarser=coarser)
            except InputError:
                pass
        if knee_of is not None:
            out = dataclasses.replace(out, knee_alternatives=knee_alternatives(pl, out, **kwargs))
        return out, scores
    if selection == "bic":
        ref = fit_turntable(pl, temperature_model=for_temperatures(T, top), **kwargs)
        for d in range(top + 1):
            r = fit_turntable(pl, temperature_model=for_temperatures(T, d), noise_cov=ref.plateau_cov, **kwargs)
            scores[d] = r.chi2 + len(r.free_names) * math.log(2 * len(pl))
    elif selection == "cv":
        if n_clusters < 3:
            raise InputError(kwargs.get("source", "<log>"), None, "cross-validation needs three or more temperatures")
        white = dense(plateau_covariance(pl, pl.pooled_covariance(), None))
        kw = {k: v for k, v in kwargs.items() if k != "excess_noise"}
        for d in range(top + 1):
            score = 0.0
            for c in np.unique(clusters):
                held = np.repeat(clusters == c, 2)
                C = white.copy()
                C[np.ix_(held, held)] *= 1e12
                r = fit_turntable(pl, temperature_model=for_temperatures(T, d), noise_cov=C, excess_noise=False, **kw)
                e = r.residuals.ravel()[held]
                score += float(e @ np.linalg.solve(white[np.ix_(held, held)], e))
            scores[d] = score
    else:
        raise ValueError(f"unknown selection {selection!r}")
    best = min(scores, key=scores.get)
    return fit_turntable(pl, temperature_model=for_temperatures(T, best), **kwargs), scores



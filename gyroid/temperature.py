"""Temperature models: every free parameter as a linear combination of basis functions of T.

    p_i(T) = Σ_j c_ij b_j(T)

``poly:D`` — polynomial of degree D in τ = (T − T_ref)/T_scale, b_j = τ^j (coefficients are reported
in physical units of (T − T_ref)^j as well). ``poly:auto`` picks D by BIC, ``poly:cv`` by
leave-one-temperature-out cross-validation (see `gyroid.fitting.fit_temperature`).
``const`` (the default) is degree 0: no temperature dependence. ``auto`` (the default of ``gyroid lut``)
chooses by BIC among polynomials of degree 0…5 and cubic splines of ever finer knots (`spline_sizes`), so that
an Arrhenius law is followed where the data resolve it, and, when a spline wins, among the best smooth bases
with a knee (`KNEE_COLUMNS`, at the T_k and width `gyroid.fitting.knee_scan` and `knee_refined` find).
``spline:K`` — a cubic B-spline with K basis functions on uniform knots over the tested range, with
a roughness penalty λ Σ (Δ²c)² on each parameter's (scaled) coefficients: a smoothing spline.
λ is chosen by generalised cross-validation, or fixed with ``spline:K:λ``. Outside the tested range
the spline continues as a straight line (its end slope).
``invspline:K[:λ]`` — the same spline in x = −1000 K / T_K (T_K = T + 273.15 K) instead of T: knots uniform in
inverse absolute temperature, closer together at the cold end. An Arrhenius factor exp(E_a/k_B · (1/T_K −
1/T0_K)) is exp(−(E_a/1000 k_B) x), as smooth in x everywhere, while in T its curvature grows towards the cold
end (E_a = 0.15 eV: 7× larger at −40 °C than at 85 °C); ``auto`` tries both spline families.

Fixed parameters (``--fix k=0.6``) are constant over temperature. Because the gauge symmetry acts
at each temperature separately, fixing k to a constant is a gauge choice at every T: a real k(T)
is carried by the D(T) and d(T) of that gauge, and every identifiable product is unaffected.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


KNEE_COLUMNS = {"poly": 6, "spline": 4, "invspline": 4}
"""A knee adds these many functions of u = (T − T_k)/w to every free parameter, by the kind of its smooth base:
s = tanh u, v s, v² s and v³ s with v = (T − T_k)/T_scale, 1 − s² and u (1 − s²); on a spline base the same
without v² s and v³ s. The first ones switch the law, over a width w about T_k, between two branches that differ
in level (the step), slope (the kink) and, on a polynomial, curvature up to a cubic: a knee in a parameter that
itself follows a cubic law, p(T) = p_poly(T)·(1 + a s), is p_poly + a p_poly s, which needs all four (with the
first two only, a 1° knee of that form on an independent generator's ramps left ``temperature_structure`` at
χ² 318 on 212 dof at the true T_k and w; 220 with four). A cubic spline follows the branches' curvature itself
(|v|³ is a cubic spline with a knot at T_k, and v|v| nearly one): there v² s and v³ s would be all but
collinear with it, and the coefficients' covariance lost its precision (a negative variance). The last two
are the step's derivatives in T_k and in log w, so that the linear fit moves and widens each parameter's step
to first order about the place the search found (`gyroid.fitting.knee_refined`), and the table's 1σ carries
the uncertainty of where the knee lies."""


SPLINE_KINDS = ("spline", "invspline")
"""The spline families: in T, and in x = −1000 K / T_K (`TemperatureModel.spline_axis`)."""


class TemperatureModel(NamedTuple):
    """A linear basis in T [°C]. ``poly``: ``degree`` 0 is the constant model; ``spline``: ``degree``
    is the number K of cubic B-spline functions on [t_lo_c, t_hi_c], ``smoothing`` the penalty λ;
    ``invspline``: the same with knots uniform in x = −1000 K / T_K over the same range."""

    kind: str = "poly"
    degree: int = 0
    t_ref_c: float = 25.0
    t_scale_c: float = 1.0
    t_lo_c: float = 0.0
    t_hi_c: float = 1.0
    smoothing: float = 0.0
    knee_c: float = 0.0
    knee_width_c: float = 0.0

    @property
    def n_knee(self) -> int:
        """The knee's columns in the basis: `KNEE_COLUMNS` of the base's kind, 0 without a knee."""
        return KNEE_COLUMNS[self.kind] if self.knee_width_c > 0 else 0

    @property
    def has_knee(self) -> bool:
        """Whether the basis ends with a knee (`KNEE_COLUMNS`): a change of mechanism at knee_c."""
        return self.knee_width_c > 0

    @property
    def is_spline(self) -> bool:
        """A spline of either family (`SPLINE_KINDS`): penalised, judged by ``temperature_structure``."""
        return self.kind in SPLINE_KINDS

    def spline_axis(self, temperature_c):
        """The variable a spline is uniform in: T [°C] for ``spline``, x = −1000 K / (T + 273.15 K) for
        ``invspline`` (increasing with T)."""
        T = np.asarray(temperature_c, dtype=np.float64)
        return -1000.0 / (T + 273.15) if self.kind == "invspline" else T

    @property
    def n_smooth(self) -> int:
        """Basis functions of the smooth part (polynomial or spline), before the knee's step."""
        return self.degree if self.is_spline else self.degree + 1

    @property
    def n_basis(self) -> int:
        return self.n_smooth + self.n_knee

    def constant(self, value: float) -> np.ndarray:
        """Coefficients of the constant function `value` (B-splines sum to one)."""
        c = np.full(self.n_smooth, value) if self.is_spline else np.r_[value, np.zeros(self.degree)]
        return np.r_[c, np.zeros(self.n_knee)]

    def penalty(self) -> np.ndarray:
        """Second-difference matrix D₂ (rows × n_basis) of the roughness penalty on a spline's coefficients;
        no rows for polynomials; the knee's step is not penalised."""
        if not self.is_spline:
            return np.zeros((0, self.n_basis))
        D2 = np.diff(np.eye(self.n_smooth), n=2, axis=0)
        return np.hstack([D2, np.zeros((len(D2), self.n_knee))])

    def basis(self, temperature_c):
        """(N, n_basis) numpy matrix of b_j(T); callers pass it to the jitted code as data."""
        T = np.asarray(temperature_c, dtype=np.float64)
        if self.is_spline:
            x = self.spline_axis
            B = _bspline_basis(x(T), float(x(self.t_lo_c)), float(x(self.t_hi_c)), self.degree)
        else:
            tau = (T - self.t_ref_c) / self.t_scale_c
            B = np.stack([tau**j for j in range(self.n_smooth)], axis=-1)
        if self.has_knee:
            B = np.concatenate([B, knee_columns(T, self.knee_c, self.knee_width_c, self.t_scale_c, self.n_knee)], axis=-1)
        return B

    def averaged_basis(self, temperature_c, variance_c2) -> np.ndarray:
        """(N, n_basis): each basis function averaged over a plateau whose temperature has mean T and variance
        `variance_c2` [°C²] inside it, so that c·b̄ is the plateau's mean of p(T(t)), not p at its mean T. The
        average is the three-point Gauss–Legendre rule over a uniform spread T ± √(3 Var) (a steady ramp): exact
        for quintics, and for a knee w wide off by O(Var²/w⁴)."""
        T = np.asarray(temperature_c, dtype=np.float64)
        v = np.asarray(variance_c2, dtype=np.float64)
        if not np.any(v > 0):
            return self.basis(T)
        a = np.sqrt(3.0 * np.maximum(v, 0.0)) * math.sqrt(0.6)
        return (8.0 * self.basis(T) + 5.0 * (self.basis(T - a) + self.basis(T + a))) / 18.0

    def physical(self, coef: np.ndarray) -> np.ndarray:
        """Coefficients per (T − T_ref)^j [unit/°C^j] from those per τ^j (last axis j); the knee's
        (`KNEE_COLUMNS`) as they are."""
        return coef / np.r_[self.t_scale_c ** np.arange(self.n_smooth), np.ones(self.n_knee)]

    def describe(self) -> str:
        knee = (f", plus a knee tanh((T - {self.knee_c:.3g} °C)/{self.knee_width_c:.3g} °C)" if self.has_knee else "")
        if self.is_spline:
            inv = self.kind == "invspline"
            return (f"cubic smoothing spline, {self.degree} B-splines on {self.t_lo_c:g}..{self.t_hi_c:g} °C"
                    f"{', knots uniform in 1/T_K' if inv else ''}, penalty lambda = {self.smoothing:.3g}, "
                    f"linear{' in 1/T_K' if inv else ''} beyond" + knee)
        if self.degree == 0:
            return "constant in temperature" + knee
        return (f"polynomial of degree {self.degree} in (T - {self.t_ref_c:g} °C), "
                f"fitted in tau = (T - {self.t_ref_c:g})/{self.t_scale_c:g}" + knee)

    def with_knee(self, knee_c: float, width_c: float) -> "TemperatureModel":
        """The same smooth part with the step tanh((T − knee_c)/width_c) added to every free parameter."""
        return self._replace(knee_c=float(knee_c), knee_width_c=float(width_c))


def knee_columns(temperature_c, knee_c: float, width_c: float, t_scale_c: float, n: int = 6) -> np.ndarray:
    """(…, n) the knee's functions (`KNEE_COLUMNS`): s, v s, v² s, v³ s, 1 − s², u (1 − s²) for n = 6, the same
    without v² s, v³ s for n = 4; s = tanh u, u = (T − T_k)/w, v = (T − T_k)/T_scale."""
    T = np.asarray(temperature_c, dtype=np.float64)
    u = (T - knee_c) / width_c
    v = (T - knee_c) / t_scale_c
    s = np.tanh(u)
    branches = [s, v * s, v * v * s, v ** 3 * s][:n - 2]
    return np.stack([*branches, 1.0 - s * s, u * (1.0 - s * s)], axis=-1)


def _bspline_basis(T: np.ndarray, lo: float, hi: float, k: int) -> np.ndarray:
    """Cubic B-splines (Cox–de Boor) with k functions on clamped uniform knots; linear beyond [lo, hi]."""
    inner = np.linspace(lo, hi, k - 2)
    knots = np.r_[[lo] * 3, inner, [hi] * 3]

    def inside(x):
        x = np.clip(x, lo, hi)
        B = np.zeros((len(x), len(knots) - 1))
        for i in range(len(knots) - 1):
            B[:, i] = (knots[i] <= x) & (x < knots[i + 1])
        last = np.flatnonzero(knots[:-1] < knots[1:])[-1]
        B[x >= hi, last] = 1.0
        for d in range(1, 4):
            Bn = np.zeros((len(x), len(knots) - 1 - d))
            for i in range(len(knots) - 1 - d):
                a = knots[i + d] - knots[i]
                b = knots[i + d + 1] - knots[i + 1]
                left = (x - knots[i]) / a * B[:, i] if a > 0 else 0.0
                right = (knots[i + d + 1] - x) / b * B[:, i + 1] if b > 0 else 0.0
                Bn[:, i] = left + right
            B = Bn
        return B

    out = inside(T)
    h = 1e-4 * (hi - lo)
    for edge, sel, sign in ((lo, T < lo, 1.0), (hi, T > hi, -1.0)):
        if sel.any():
            e = np.array([edge])
            slope = (inside(e + sign * h) - inside(e)) / (sign * h)
            out[sel] = inside(e) + (T[sel] - edge)[:, None] * slope
    return out


def parse_temperature_model(text: str) -> tuple[str, int | None] | tuple[str, int, float | None]:
    """``const``, ``poly:2``, ``poly:auto``, ``poly:cv``, ``spline:8``, ``spline:8:10``, ``invspline:8[:λ]`` →
    (selection, degree[, λ])."""
    t = text.strip().lower()
    if t in ("const", "constant", "poly:0"):
        return "fixed", 0
    if t == "auto":
        return "auto", None
    kind, _, arg = t.partition(":")
    if kind in SPLINE_KINDS:
        k_text, _, lam_text = arg.partition(":")
        try:
            k = int(k_text)
            lam = float(lam_text) if lam_text else None
        except ValueError:
            raise ValueError(f"{text!r}: expected {kind}:K or {kind}:K:LAMBDA") from None
        if not 4 <= k <= 200 or (lam is not None and not lam >= 0):
            raise ValueError(f"{text!r}: K must be 4..200 and LAMBDA >= 0")
        return kind, k, lam
    if kind != "poly":
        raise ValueError(f"{text!r}: expected const, auto, poly:DEGREE, poly:auto, poly:cv, spline:K or invspline:K")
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


def for_temperatures(temperature_c: np.ndarray, degree: int, kind: str = "poly", smoothing: float = 0.0) -> TemperatureModel:
    """A model centred on the data: T_ref at the middle of the tested range, T_scale its half-width."""
    lo, hi = float(np.min(temperature_c)), float(np.max(temperature_c))
    ref = round(0.5 * (lo + hi), 1)
    return TemperatureModel(kind, degree, ref, max(round(0.5 * (hi - lo), 1), 1.0), lo, hi, smoothing)


SPLINE_SPACINGS_C = (40.0, 20.0, 10.0, 5.0, 2.5, 1.25, 0.625)
"""Knot spacings [°C] of the spline candidates of ``auto`` (`spline_sizes`)."""

SPLINE_PENALTY = 1e-6
"""The roughness penalty λ of the ``auto`` spline candidates: only enough to keep knots without data determined."""


def spline_sizes(temperature_c, settings: int = 1) -> list[int]:
    """The numbers K of B-splines that ``auto`` tries: the tested range over each of `SPLINE_SPACINGS_C`, plus 3,
    at most 200; at most two more than the distinct temperatures (0.5 °C apart) the plateaus hold (knots between
    soaks are not resolved by the data); and at most the plateaus per distinct (θ, rate) setting of the plan
    (`settings`): every basis function needs a whole plan's worth of plateaus under it, or the six parameters
    are not identified there."""
    T = np.asarray(temperature_c, dtype=np.float64)
    distinct = len(np.unique(np.round(T / 0.5)))
    out = []
    for h in SPLINE_SPACINGS_C:
        k = int(min(200, distinct + 2, len(T) // max(settings, 1), max(4, round(float(np.ptp(T)) / h) + 3)))
        if k not in out:
            out.append(k)
    return out


SOAK_SPAN_C = 2.0
"""A plan is one of soaks only (`soak_means`) when every group of plateau temperatures (split at 2 °C gaps) spans
less than this [°C] from its 5 % to its 95 % point."""


def soak_means(T: np.ndarray) -> np.ndarray | None:
    """The soaks' mean temperatures [°C], sorted, when the plateau temperatures T are soaks only (`SOAK_SPAN_C`;
    at least three), else None: between soaks a temperature model's shape rests on its form alone."""
    T = np.asarray(T, dtype=np.float64)
    labels = temperature_clusters(T, gap_c=2.0, width_c=math.inf)
    groups = [T[labels == g] for g in np.unique(labels)]
    if len(groups) < 3 or max(float(np.ptp(np.quantile(g, [0.05, 0.95]))) for g in groups) >= SOAK_SPAN_C:
        return None
    return np.sort([float(g.mean()) for g in groups])


def temperature_clusters(T: np.ndarray, gap_c: float = 2.0, width_c: float = 5.0) -> np.ndarray:
    """Labels 0, 1, … of groups of plateau temperatures [°C]: a new group starts after a gap of more than
    `gap_c` or when the group would span more than `width_c` (so that a soak is one group and a ramp is
    cut into `width_c` pieces). Labels increase with temperature."""
    T = np.asarray(T, dtype=np.float64)
    order = np.argsort(T, kind="stable")
    labels = np.empty(len(T), dtype=np.int64)
    label, start, prev = 0, None, None
    for i in order:
        if start is not None and (T[i] - prev > gap_c or T[i] - start > width_c):
            label += 1
            start = None
        if start is None:
            start = T[i]
        labels[i], prev = label, T[i]
    return labels

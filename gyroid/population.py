"""The fleet as a population: robust outlier detection over units, specification limits, and the population
model of the table's temperature curves that serves as the prior of a short chamber plan (pure numpy/scipy).

Population model (`fit_curve_model`, `fit_population`, `CurveModel`). Per table quantity (θ_B, θ_MK, the scale
factor at θ_B, the raw θ = 0 bias: `CURVES`), a random-effects model over units of their per-temperature fits,
estimated by REML; a new unit's curve is the population conditioned on its own estimates (`CurveModel.condition`),
with a Student-t band and a prior-data conflict test. Details in the class and function docstrings, measurements
in studies/results/fleet_population_prior.md.

Outliers. Each unit is a point x_i of the fleet table's key figures; by default the logarithms of five of the
products, |k·D_x|, |k·D_y|, |D_x d_xx|, |D_y d_yy|, |D_x d_xy| (identifiable whatever the gauge, and a relative
spread of a few per cent becomes a spread of a few hundredths, whatever the units). The sixth, D_y d_xy, is
(k·D_y)(D_x d_xy)/(k·D_x) for every device (the six products have five degrees of freedom: the gauge), so it
would make the population covariance singular. Each unit
is judged against the others: with μ and Σ their mean and sample covariance, and a_j how a relative change of
SI parameter j moves the log products (`PARAMETER_DIRECTIONS`), the unit's shift along each a_j in population
σ is z_j = a_jᵀΣ⁻¹(x − μ)/√(a_jᵀΣ⁻¹a_j · (m + 1)/m) (the generalised least-squares estimate of that parameter's
offset over its standard error; m others), close to a Student t with m − p degrees of freedom for a Gaussian
population. The unit is an outlier when max_j |z_j| exceeds the t point of `OUTLIER_ALPHA`/(2J) (Bonferroni
over the J parameters), and the driving parameter is that j. A second pass recomputes every score with the
first pass's outliers left out of μ and Σ, so that they do not inflate it. This directed test is more
powerful against one displaced parameter than the omnibus Mahalanobis distance (at 5σ and 40 units:
detection 86 % at 0.7 % false alarms for the χ² test, whose threshold must cover every direction); a
minimum-covariance-determinant estimate was tried first and gave 20 % false alarms at 40 units (its
small-sample bias). The parameter that drives it is the coordinate j whose removal lowers d² the
most (d² minus the distance over the other coordinates). Each unit's own estimation error is part of the
spread the table shows; for these key figures it is 10⁻⁶ of the population's and is not modelled.

Specification limits. A spec (``spec.toml``, `gyroid.io.read_spec`) gives ``{min, max}`` limits on columns of
the fleet table (``theta_b_range_deg`` is the lut's θ_B(T) range); a unit passes when its calibration passed
and every limit holds, and the first failed limit is named. The fleet's yield is the fraction that passes.
"""

from __future__ import annotations

import math

import numpy as np

PRODUCT_COLUMNS = ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy")

OUTLIER_ALPHA = 0.005
"""False-alarm probability per unit of the outlier test for a Gaussian population; the measured rate on
synthetic fleets is in studies/results/fleet_population.md (the acceptance allows 2 %)."""


PARAMETER_DIRECTIONS = {           # d log(product) / d log(parameter), products in `PRODUCT_COLUMNS` order
    "k": (1, 1, 0, 0, 0), "D_x": (1, 0, 1, 0, 1), "D_y": (0, 1, 0, 1, 0),
    "d_xx": (0, 0, 1, 0, 0), "d_yy": (0, 0, 0, 1, 0), "d_xy": (0, 0, 0, 0, 1),
}
"""How a relative change of each SI parameter moves the log products (k·D_x = k D_x, D_x d_xx = D_x d_xx, …,
`gyroid.model.products`): a unit with one parameter off moves along its direction."""


def outliers(rows: list[dict], columns=PRODUCT_COLUMNS, alpha: float = OUTLIER_ALPHA) -> list[dict]:
    """Per unit (rows of the fleet table): whether it is an outlier, the SI parameter that drives it and by how
    many population σ (module docstring). Units lacking a figure (a failed fit) get None."""
    from scipy.stats import t as tdist

    ok = [i for i, r in enumerate(rows) if all(isinstance(r.get(c), (int, float)) and math.isfinite(r[c])
                                               and r[c] != 0 for c in columns)]
    out = [None] * len(rows)
    p = len(columns)
    if len(ok) < p + 3:
        return out
    X = np.array([[math.log(abs(rows[i][c])) for c in columns] for i in ok])
    A = np.array([PARAMETER_DIRECTIONS[n] for n in PARAMETER_DIRECTIONS], dtype=np.float64)   # (J, p)
    J = len(A)

    def scores(use):
        z, limit = np.full((len(ok), J), np.nan), np.full(len(ok), np.nan)
        for k in range(len(ok)):
            others = use.copy()
            others[k] = False
            m = int(others.sum())
            mu, S = X[others].mean(axis=0), np.cov(X[others], rowvar=False)
            g = np.linalg.solve(S, A.T)                                 # Σ⁻¹ a_j, (p, J)
            z[k] = (X[k] - mu) @ g / np.sqrt(np.einsum("jp,pj->j", A, g) * (m + 1) / m)
            limit[k] = float(tdist.ppf(1.0 - alpha / (2 * J), m - p))      # Bonferroni over the J directions
        return z, limit

    use = np.ones(len(ok), dtype=bool)
    z, limit = scores(use)
    use = ~(np.nanmax(np.abs(z), axis=1) > limit)       # the population without the first pass's outliers
    if use.sum() > p + 2:
        z, limit = scores(use)
    names = list(PARAMETER_DIRECTIONS)
    for k, i in enumerate(ok):
        j = int(np.nanargmax(np.abs(z[k])))
        out[i] = {"serial": rows[i]["serial"], "score": float(abs(z[k, j])), "threshold": float(limit[k]),
                  "outlier": bool(abs(z[k, j]) > limit[k]), "driver": names[j], "driver_sigma": float(z[k, j])}
    return out


def derived_columns(row: dict) -> dict:
    """Columns a spec may limit beyond the table's own: ``theta_b_range_deg`` (lut θ_B(T) max − min)."""
    out = dict(row)
    if isinstance(row.get("lut_theta_b_max_deg"), (int, float)) and isinstance(row.get("lut_theta_b_min_deg"), (int, float)):
        out["theta_b_range_deg"] = row["lut_theta_b_max_deg"] - row["lut_theta_b_min_deg"]
    return out


def judge(rows: list[dict], limits: dict) -> list[dict]:
    """Each unit against the spec `limits` (column → {"min": v, "max": v}): pass/fail and the first failed limit
    (a failed calibration fails first)."""
    out = []
    for r in rows:
        r = derived_columns(r)
        failed = None
        if r.get("verdict") != "pass":
            failed = f"calibration: {r.get('reason') or r.get('verdict')}"
        else:
            for col, lim in limits.items():
                v = r.get(col)
                if not isinstance(v, (int, float)) or not math.isfinite(v):
                    failed = f"{col}: not measured"
                elif "min" in lim and v < lim["min"]:
                    failed = f"{col} = {v:.6g} < {lim['min']:g}"
                elif "max" in lim and v > lim["max"]:
                    failed = f"{col} = {v:.6g} > {lim['max']:g}"
                if failed:
                    break
        out.append({"serial": r["serial"], "pass": failed is None, "failed_limit": failed})
    return out


# --- the population model of the temperature curves ---------------------------------------------------------

CURVES = ("theta_b_deg", "theta_mk_deg", "scale_factor_per_dps", "raw_bias_theta0_dps")
"""The per-temperature quantities the population model describes: every column of a lookup table that firmware
or `gyroid apply-lut` reads. Each is identifiable whatever the gauge (a ratio of products, or a product)."""

PERIOD = {"theta_b_deg": 90.0, "theta_mk_deg": 90.0}
"""Quantities defined modulo a period: a unit's values are moved to the branch of the population mean."""

CONFLICT_ALPHA = 1e-3
"""p-value below which a unit's data conflict with the population prior (the ``population_conflict`` check);
its false-alarm rate on units of the population is measured in studies/results/fleet_population_prior.md."""

MAX_DEGREE = 6

UNITS_PER_COEFFICIENT = 8
"""The degree chosen by BIC is capped so that the fleet has at least this many units per coefficient: the smallest
eigenvalues of a covariance estimated from n units in q dimensions fall short of the truth by about
(1 − √(q/n))², and a new unit measured at fewer temperatures than coefficients takes exactly those directions
from the prior. Measured: with 5 coefficients, a 12-unit fleet told a new unit's θ_B(T) 6σ off, and a 24-unit
fleet refused a typical unit (χ² = 73 on 4 estimates; 13.5 against a 40-unit fleet of the same population);
at 40 units the coverage and false-alarm rates of studies/results/fleet_population_prior.md hold."""

MIN_UNITS = 2 * UNITS_PER_COEFFICIENT


def legendre_basis(temperature_c, t_ref_c: float, t_scale_c: float, degree: int) -> np.ndarray:
    """(N, degree + 1) Legendre polynomials P_j(τ), τ = (T − t_ref_c)/t_scale_c: orthogonal on the population's
    tested range (τ ∈ [−1, 1]), so that the coefficients of a curve are nearly uncorrelated."""
    tau = (np.asarray(temperature_c, dtype=np.float64) - t_ref_c) / t_scale_c
    return np.polynomial.legendre.legvander(tau, degree)


class CurveModel:
    """The population of one quantity's temperature curve over units (random-effects model):

        y_ik = f_i(T_ik) + e_ik,   f_i(T) = Σ_j β_ij P_j(τ) + r_i(T),   β_i ~ N(μ, Σ),
        e_ik ~ N(0, s_ik²),   r_i(T_ik) ~ N(0, σ_r²) independent,

    with y_ik the unit's per-temperature estimate and s_ik its standard error (`gyroid.lut.temperature_estimates`),
    and σ_r ("nugget") the part of a unit's curve the polynomial does not hold. μ, Σ, σ_r are estimated by REML
    (`fit_curve_model`); ``mean_covariance`` is the covariance of μ̂ (generalised least squares at the REML Σ).
    """

    def __init__(self, quantity, degree, t_ref_c, t_scale_c, mean, covariance, mean_covariance, nugget,
                 n_units, tested_range_c, sigma_one_second=None, log_likelihood=None, selection=None,
                 dwell_s=None):
        self.quantity, self.degree = quantity, int(degree)
        self.t_ref_c, self.t_scale_c = float(t_ref_c), float(t_scale_c)
        self.mean = np.asarray(mean, dtype=np.float64)
        self.covariance = np.asarray(covariance, dtype=np.float64)
        self.mean_covariance = np.asarray(mean_covariance, dtype=np.float64)
        self.nugget, self.n_units = float(nugget), int(n_units)
        self.tested_range_c = (float(tested_range_c[0]), float(tested_range_c[1]))
        self.sigma_one_second = None if sigma_one_second is None else float(sigma_one_second)
        self.log_likelihood, self.selection = log_likelihood, selection or {}
        self.dwell_s = None if dwell_s is None else float(dwell_s)
        self.sigma_one_second_c, self.sigma_one_second_by_t = [], []

    def sigma_one_second_at(self, temperature_c) -> np.ndarray:
        """The 1σ of one temperature's estimate from one second of the fleet's plan, at T [°C]: the fleet's
        median at each of its temperatures, interpolated (constant beyond); ``sigma_one_second`` without them."""
        T = np.asarray(temperature_c, dtype=np.float64)
        if not self.sigma_one_second_c:
            return np.full(T.shape, self.sigma_one_second)
        return np.interp(T, self.sigma_one_second_c, self.sigma_one_second_by_t)

    def basis(self, temperature_c) -> np.ndarray:
        return legendre_basis(temperature_c, self.t_ref_c, self.t_scale_c, self.degree)

    @property
    def prior_covariance(self) -> np.ndarray:
        """Σ + Cov(μ̂): the coefficients of a new unit, before its data."""
        return self.covariance + self.mean_covariance

    def prior(self, temperature_c) -> tuple[np.ndarray, np.ndarray]:
        """Population mean curve and the 1σ of a new unit about it, at T [°C] (`condition` without data)."""
        c = self.condition([], None, [], temperature_c)
        return c["value"], c["sigma"]

    def branch(self, temperature_c, values) -> np.ndarray:
        """`values` moved by whole periods (`PERIOD`) to the branch of the population mean."""
        v = np.asarray(values, dtype=np.float64)
        p = PERIOD.get(self.quantity)
        if p is None:
            return v
        m = self.basis(temperature_c) @ self.mean
        return v + p * np.round((m - v) / p)

    def condition(self, temperature_c, values, stderr, grid_c) -> dict:
        """A new unit's curve on `grid_c` from its per-temperature estimates (`values` ± `stderr` at
        `temperature_c`) and the population as prior (Gaussian conditioning):

            P = (A⁻¹ + XᵀR⁻¹X)⁻¹,  β̂ = P(A⁻¹μ + XᵀR⁻¹y),  A = Σ + Cov(μ̂),  R = diag(s² + σ_r²),
            f(T) = P(τ)ᵀβ̂,  σ_f(T)² = P(τ)ᵀ P P(τ) (ν + χ²)/(ν + m − 2) + σ_r²,

        the last factor that of a Student-t prior with ν = n − q degrees of freedom (n units, q coefficients: Σ is
        estimated), conditioned on m estimates: the band widens when the data sit far from the prior (χ² below)
        and, with no data, is the t's variance ν/(ν − 2).

        With ``values=None`` (a plan, before its data) only ``sigma`` is meaningful, χ² taken at its expectation m.
        Returns ``value``, ``sigma`` on the grid, and the prior-data conflict test: χ² = dᵀC⁻¹d, d = y − Xμ,
        C = XAXᵀ + R, m = as many degrees of freedom as there are estimates. Σ is itself estimated from n units,
        so χ²/m is referred to F(m, n − q) (the Hotelling-type small-sample law; χ²_m/m as n → ∞): with χ²_m
        and 40 units, a fleet's own units conflicted at 20 times the nominal rate."""
        from scipy.special import fdtrc

        T = np.atleast_1d(np.asarray(temperature_c, dtype=np.float64))
        s = np.atleast_1d(np.asarray(stderr, dtype=np.float64))
        X, G = self.basis(T), self.basis(grid_c)
        A = self.prior_covariance
        R = s**2 + self.nugget**2
        nu = max(self.n_units - self.degree - 1, 1)
        P, b, chi2, p = A, self.mean, None, None
        if len(T):
            Ai = np.linalg.inv(A)
            P = np.linalg.inv(Ai + X.T @ (X / R[:, None]))
            P = 0.5 * (P + P.T)
        if len(T) and values is not None:
            y = self.branch(T, values)
            b = P @ (Ai @ self.mean + X.T @ (y / R))
            d = y - X @ self.mean
            C = X @ A @ X.T + np.diag(R)
            chi2 = float(d @ np.linalg.solve(C, d))
            p = float(fdtrc(len(T), nu, chi2 / len(T)))
        # the Student-t conditional's variance factor; a plan (no `values`) takes χ² at its expectation m
        scale = (nu + (len(T) if values is None else chi2 or 0.0)) / max(nu + len(T) - 2, 0.5)
        sigma = np.sqrt(scale * np.einsum("ti,ij,tj->t", G, P, G) + self.nugget**2)
        return {"value": G @ b, "sigma": sigma, "chi2": chi2, "dof": int(len(T)), "p_value": p,
                "coefficients": b, "coefficient_covariance": P}

    def as_dict(self) -> dict:
        return {"quantity": self.quantity, "basis": "legendre", "degree": self.degree, "t_ref_c": self.t_ref_c,
                "t_scale_c": self.t_scale_c, "mean": self.mean.tolist(), "covariance": self.covariance.tolist(),
                "mean_covariance": self.mean_covariance.tolist(), "nugget": self.nugget, "n_units": self.n_units,
                "tested_range_c": list(self.tested_range_c), "sigma_one_second": self.sigma_one_second,
                "sigma_one_second_c": list(self.sigma_one_second_c),
                "sigma_one_second_by_t": list(self.sigma_one_second_by_t),
                "dwell_s": self.dwell_s, "log_likelihood": self.log_likelihood, "selection": self.selection}

    @classmethod
    def from_dict(cls, d: dict) -> "CurveModel":
        keys = ("quantity", "degree", "t_ref_c", "t_scale_c", "mean", "covariance", "mean_covariance", "nugget",
                "n_units", "tested_range_c")
        m = cls(*(d[k] for k in keys), d.get("sigma_one_second"), d.get("log_likelihood"), d.get("selection"),
                d.get("dwell_s"))
        c, v = d.get("sigma_one_second_c") or [], d.get("sigma_one_second_by_t") or []
        if len(c) != len(v) or any(not (isinstance(x, (int, float)) and math.isfinite(x)) for x in [*c, *v]):
            raise ValueError("sigma_one_second_c and sigma_one_second_by_t must be lists of numbers of one length")
        m.sigma_one_second_c, m.sigma_one_second_by_t = [float(x) for x in c], [float(x) for x in v]
        return m


def _groups(curves, basis):
    """Units grouped by their number of estimates, as stacked arrays (X (n, m, q), y (n, m), s² (n, m))."""
    by = {}
    for T, y, s in curves:
        by.setdefault(len(T), []).append((basis(T), y, s**2))
    return [tuple(np.stack([u[i] for u in g]) for i in range(3)) for g in by.values()]


def _neg_log_likelihood(theta, groups, q, reml: bool):
    """−log L (ML) or −log L_R (REML) of the random-effects model, up to a constant, at θ = (the lower triangle
    of the Cholesky factor of Σ, its diagonal as logarithms; log σ_r²); also μ̂, Cov(μ̂), Σ and σ_r².

    With R_i = diag(s_i² + σ_r²), H_i = X_iᵀR_i⁻¹X_i, β̂_i = H_i⁻¹X_iᵀR_i⁻¹y_i (the unit's own coefficients) and
    e_i = y_i − X_iβ̂_i, the likelihood factors exactly (every unit has more estimates than coefficients):

        −2 log L = Σ_i [log|R_i| + log|H_i| + log|Σ + H_i⁻¹| + e_iᵀR_i⁻¹e_i + (β̂_i − μ)ᵀ(Σ + H_i⁻¹)⁻¹(β̂_i − μ)],

    which keeps the small noise (10⁻⁴ °) and the large spread between units (degrees) apart; REML adds
    log|Σ_i (Σ + H_i⁻¹)⁻¹| and μ̂ is the generalised least-squares mean."""
    L = np.zeros((q, q))
    L[np.tril_indices(q)] = theta[:-1]
    L[np.diag_indices(q)] = np.exp(np.diag(L))
    S = L @ L.T
    nug = float(np.exp(theta[-1]))
    A, b, total, parts = np.zeros((q, q)), np.zeros(q), 0.0, []
    for X, y, s2 in groups:
        w = 1.0 / (s2 + nug)
        H = np.einsum("nmi,nm,nmj->nij", X, w, X)
        bh = np.linalg.solve(H, np.einsum("nmi,nm,nm->ni", X, w, y)[:, :, None])[:, :, 0]
        e = y - np.einsum("nmi,ni->nm", X, bh)
        C = S + np.linalg.inv(H)
        Ci = np.linalg.inv(C)
        total += float(-np.log(w).sum() + np.linalg.slogdet(H)[1].sum() + 2.0 * np.log(
            np.diagonal(np.linalg.cholesky(C), axis1=1, axis2=2)).sum() + np.einsum("nm,nm,nm->", e, w, e))
        A += Ci.sum(axis=0)
        b += np.einsum("nij,nj->i", Ci, bh)
        parts.append((Ci, bh))
    Ai = np.linalg.inv(A)
    mu = Ai @ b
    for Ci, bh in parts:
        d = bh - mu
        total += float(np.einsum("ni,nij,nj->", d, Ci, d))
    if reml:
        total += np.linalg.slogdet(A)[1]
    return 0.5 * total, mu, Ai, S, nug


def _fit_degree(curves, quantity, degree, t_ref, t_scale, reml=True):
    from scipy.optimize import minimize

    q = degree + 1
    basis = lambda T: legendre_basis(T, t_ref, t_scale, degree)        # noqa: E731
    # whitening: the spread of the units' own least-squares coefficients makes Σ ≈ I in the optimiser's frame
    if min(len(T) for T, _, _ in curves) <= q:
        raise ValueError(f"{quantity}: the population model of degree {degree} needs more than {q} temperatures "
                         f"per unit; the fewest a unit has is {min(len(T) for T, _, _ in curves)}")
    own = [np.linalg.lstsq(basis(T) / s[:, None], y / s, rcond=None)[0] for T, y, s in curves]
    if len(own) < q + 2:
        raise ValueError(f"{quantity}: the population model of degree {degree} needs at least {q + 2} units, "
                         f"there are {len(own)}")
    own = np.array(own)
    med_s2 = float(np.median(np.concatenate([s for _, _, s in curves]))) ** 2
    S0 = np.cov(own, rowvar=False) + 1e-12 * np.eye(q) * np.trace(np.cov(own, rowvar=False))
    G = np.linalg.cholesky(S0)
    groups = _groups(curves, lambda T: basis(T) @ G)                    # β = G β̃
    theta0 = np.zeros(q * (q + 1) // 2 + 1)
    theta0[-1] = np.log(med_s2)

    def fun(th):
        try:
            return _neg_log_likelihood(th, groups, q, reml)[0]
        except np.linalg.LinAlgError:           # a trial step far outside: refuse it
            return 1e30
    r = minimize(fun, theta0, method="L-BFGS-B")
    val, mu, cov_mu, S, nug = _neg_log_likelihood(r.x, groups, q, reml)
    k = q + q * (q + 1) // 2 + 1
    return {"mean": G @ mu, "covariance": G @ S @ G.T, "mean_covariance": G @ cov_mu @ G.T, "nugget": float(np.sqrt(nug)),
            "neg_log_likelihood": float(val), "n_parameters": k, "converged": bool(r.success),
            "message": str(r.message), "iterations": int(r.nit)}


def fit_curve_model(curves, quantity: str, degree: int | None = None, tested_range_c=None) -> CurveModel:
    """The population model (`CurveModel`) of one quantity from the units' per-temperature estimates.

    curves : one (temperature_c, value, stderr) triple of arrays per unit.
    degree : of the Legendre basis; None chooses it by BIC of the maximum likelihood over 1 … `MAX_DEGREE` (at most
        the most temperatures a unit has minus two, and at most units/`UNITS_PER_COEFFICIENT` coefficients); μ, Σ
        and σ_r are then estimated by REML at that degree. At least `MIN_UNITS` units.
    Periodic quantities (`PERIOD`) are first moved to one branch (that of the first unit's median).
    """
    curves = [(np.asarray(T, float), np.asarray(y, float), np.asarray(s, float)) for T, y, s in curves]
    curves = [c for c in curves if len(c[0]) and np.all(np.isfinite(c[1])) and np.all(c[2] > 0)]
    if not curves:
        raise ValueError(f"{quantity}: no unit has per-temperature estimates")
    p = PERIOD.get(quantity)
    if p is not None:
        ref = float(np.median(curves[0][1]))
        curves = [(T, y + p * np.round((ref - y) / p), s) for T, y, s in curves]
    allT = np.concatenate([c[0] for c in curves])
    lo, hi = (float(allT.min()), float(allT.max())) if tested_range_c is None else map(float, tested_range_c)
    t_ref, t_scale = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1.0)
    n_obs = len(allT)
    min_m = min(len(c[0]) for c in curves)          # every unit needs more estimates than coefficients
    if len(curves) < MIN_UNITS:
        raise ValueError(f"{quantity}: a population model needs at least {MIN_UNITS} units with estimates, there are "
                         f"{len(curves)}")
    scores = {}
    by_units = len(curves) // UNITS_PER_COEFFICIENT - 1
    if degree is None:
        best = None
        for d in range(1, min(MAX_DEGREE, min_m - 2, by_units) + 1):
            try:
                f = _fit_degree(curves, quantity, d, t_ref, t_scale, reml=False)
            except (ValueError, np.linalg.LinAlgError):
                break
            scores[d] = 2 * f["neg_log_likelihood"] + f["n_parameters"] * math.log(n_obs)
            if best is None or scores[d] < scores[best]:
                best = d
        if best is None:
            raise ValueError(f"{quantity}: too few units or temperatures for a population model")
        degree = best
    f = _fit_degree(curves, quantity, degree, t_ref, t_scale, reml=True)
    one_s = None
    return CurveModel(quantity, degree, t_ref, t_scale, f["mean"], f["covariance"], f["mean_covariance"], f["nugget"],
                      len(curves), (lo, hi), one_s, -f["neg_log_likelihood"],
                      {"method": "REML", "bic_by_degree": {str(k): v for k, v in scores.items()},
                       "max_degree_by_units": by_units,
                       "converged": f["converged"], "message": f["message"], "iterations": f["iterations"]})


MIN_UNIT_TEMPERATURES = 4
"""A unit enters a quantity's model with at least this many usable per-temperature estimates, and at least half
as many as the fleet's fullest unit: a unit with fewer estimates than coefficients has no coefficients of its
own (its H is singular) and would cap every quantity's degree (measured: one unit cut to 3 of 12 temperatures
took θ_MK from degree 3 to 2 and its nugget up 137×)."""


def fit_population(estimates: dict, degree: int | None = None, quantities=CURVES) -> dict:
    """The population model of every quantity in `quantities` from the units' per-temperature estimates.

    estimates : serial → the unit's `gyroid.lut.temperature_estimates` (columns as arrays; lut.json keeps them
        as ``metadata.temperature_estimates``). Estimates that are not finite, or whose stderr is not positive,
        are dropped; a unit left with fewer than `MIN_UNIT_TEMPERATURES` of them, or fewer than half the fleet's
        fullest unit, is left out of that quantity's model (named in ``excluded``: serial → reason).
    Returns ``{"models": {quantity: CurveModel}, "units": [serials in every model], "excluded": {...}}``; each
    model's ``sigma_one_second`` is the median over the units' temperatures of stderr·√(averaging time): the 1σ of
    one temperature's estimate from one second of the fleet's plan (`gyroid.design.population_plan` scales it; per
    fleet temperature in ``sigma_one_second_by_t``, for the noise changes with T), and ``dwell_s`` the fleet's
    median averaging time per temperature. ValueError when a quantity has too few units.
    """
    from .lut import sigma_column

    models, excluded = {}, {}
    serials = sorted(estimates)
    in_all = set(serials)
    for qn in quantities:
        sc = sigma_column(qn)
        usable = {}
        for sn in serials:
            e = estimates[sn]
            if not all(k in e for k in ("temperature_c", qn, sc)):
                excluded.setdefault(sn, f"no {qn} estimates")
                continue
            T, y, s = (np.asarray(e[k], dtype=np.float64) for k in ("temperature_c", qn, sc))
            kept = np.asarray(e["kept_s"], dtype=np.float64) if "kept_s" in e else np.full(len(T), np.nan)
            ok = np.isfinite(T) & np.isfinite(y) & np.isfinite(s) & (s > 0)
            usable[sn] = (T[ok], y[ok], s[ok], kept[ok])
        most = max((len(u[0]) for u in usable.values()), default=0)
        need = max(MIN_UNIT_TEMPERATURES, math.ceil(most / 2))
        for sn, u in list(usable.items()):
            if len(u[0]) < need:
                excluded.setdefault(sn, f"{len(u[0])} usable {qn} estimate(s), fewer than {need}")
                del usable[sn]
        used = sorted(usable)
        in_all &= set(used)
        m = fit_curve_model([usable[sn][:3] for sn in used], qn, degree)
        T1 = np.concatenate([usable[sn][0] for sn in used])
        s1 = np.concatenate([usable[sn][2] * np.sqrt(usable[sn][3]) for sn in used])
        good = np.isfinite(s1) & (s1 > 0)
        if good.any():
            T1, s1 = T1[good], s1[good]
            m.sigma_one_second = float(np.median(s1))
            bins = np.round(T1 / 2.0) * 2.0             # the fleet's chamber temperatures, 2 °C apart or more
            m.sigma_one_second_c = [float(t) for t in np.unique(bins)]
            m.sigma_one_second_by_t = [float(np.median(s1[bins == t])) for t in np.unique(bins)]
            dwell = [float(np.median(usable[sn][3][np.isfinite(usable[sn][3])])) for sn in used
                     if np.isfinite(usable[sn][3]).any()]
            m.dwell_s = float(np.median(dwell)) if dwell else None
        models[qn] = m
    return {"models": models, "units": sorted(in_all), "excluded": excluded}


def estimates_from_document(est) -> dict:
    """A unit's per-temperature estimates as lut.json keeps them (column → list of numbers, null for a failed
    cluster) as arrays; ValueError saying what is wrong."""
    if not isinstance(est, dict) or "temperature_c" not in est:
        raise ValueError("is not a table of columns with temperature_c")
    out = {}
    for k, v in est.items():
        if not isinstance(v, list) or any(x is not None and (isinstance(x, bool) or not isinstance(x, (int, float)))
                                          for x in v):
            raise ValueError(f"column {k!r} is not a list of numbers")
        out[k] = np.array([np.nan if x is None else float(x) for x in v], dtype=np.float64)
    n = len(out["temperature_c"])
    bad = [k for k, v in out.items() if len(v) != n]
    if bad:
        raise ValueError(f"column {bad[0]!r} has {len(out[bad[0]])} values, temperature_c has {n}")
    return out


def population_document(pop: dict, provenance: dict | None = None, settings: dict | None = None) -> dict:
    """population.json: every quantity's `CurveModel`, the units, the fleet's calibration settings (``settings``:
    its units' latitudes, None for no Earth rate), and how the model was estimated."""
    return {"provenance": provenance or {}, "schema": "gyroid.population/1", "settings": settings or {},
            "method": "random-effects model per quantity: Legendre coefficients of each unit's curve ~ N(mean, "
                      "covariance), per-temperature estimates with their own stderr plus a nugget; mean, covariance "
                      "and nugget by REML, the degree by BIC of the maximum likelihood",
            "units": pop["units"], "excluded": pop["excluded"],
            "models": {k: m.as_dict() for k, m in pop["models"].items()}}


def population_from_document(doc: dict) -> dict:
    """The models of a population.json document (`population_document`); ValueError naming the bad key."""
    if not isinstance(doc, dict) or doc.get("schema") != "gyroid.population/1":
        raise ValueError("not a gyroid population model (schema gyroid.population/1): write one with gyroid fleet report")
    if not isinstance(doc.get("models"), dict):
        raise ValueError("models: expected a table of quantity -> model")
    models = {}

    def finite(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    for k, d in doc["models"].items():
        where = f"models.{k}"
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected a table")
        if d.get("quantity") != k:
            raise ValueError(f"{where}.quantity: {d.get('quantity')!r} is not {k!r}")
        for key in ("degree", "n_units"):
            if not (isinstance(d.get(key), int) and not isinstance(d.get(key), bool) and d[key] >= (0 if key == "degree" else 2)):
                raise ValueError(f"{where}.{key}: expected a whole number, got {d.get(key)!r}")
        for key in ("t_ref_c", "t_scale_c", "nugget"):
            if not finite(d.get(key)) or (key == "t_scale_c" and d[key] <= 0) or (key == "nugget" and d[key] < 0):
                raise ValueError(f"{where}.{key}: {d.get(key)!r} is not a {'positive ' if key == 't_scale_c' else ''}"
                                 "finite number")
        r = d.get("tested_range_c")
        if not (isinstance(r, list) and len(r) == 2 and all(map(finite, r)) and r[0] < r[1]):
            raise ValueError(f"{where}.tested_range_c: expected [lo, hi] with lo < hi, got {r!r}")
        q = d["degree"] + 1
        for key, shape in (("mean", (q,)), ("covariance", (q, q)), ("mean_covariance", (q, q))):
            try:
                v = np.asarray(d.get(key), dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{where}.{key}: expected numbers") from None
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise ValueError(f"{where}.{key}: expected {shape} finite numbers for degree {d['degree']}")
        try:
            m = CurveModel.from_dict(d)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}") from None
        if not (m.sigma_one_second is None or (finite(m.sigma_one_second) and m.sigma_one_second > 0)):
            raise ValueError(f"{where}.sigma_one_second: {m.sigma_one_second!r} is not a positive number")
        A = 0.5 * (m.prior_covariance + m.prior_covariance.T)
        if not np.allclose(m.covariance, m.covariance.T, rtol=1e-9, atol=0) or np.linalg.eigvalsh(A).min() <= 0:
            raise ValueError(f"{where}.covariance: not symmetric positive definite")
        models[k] = m
    missing = [k for k in CURVES if k not in models]
    if missing:
        raise ValueError(f"models: no model of {', '.join(missing)}")
    settings = doc.get("settings") if isinstance(doc.get("settings"), dict) else {}
    return {"models": models, "units": doc.get("units", []), "provenance": doc.get("provenance", {}),
            "settings": settings}

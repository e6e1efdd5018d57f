"""The fleet as a population: robust outlier detection over units, and specification limits (pure numpy).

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

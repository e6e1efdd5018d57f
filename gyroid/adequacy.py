"""Model adequacy of a turntable fit: is the model (seed eq. 12 with the fitted noise model) what the data say?

A fit can reach reduced χ² ≈ 1 and still be wrong by many σ when the noise model absorbs a systematic
misfit, or when the misfit has exactly the shape of a model term. Every fit therefore runs these
checks, and `gyroid fit` prints one line per check (pass, warn, fail or untested, with the number
behind it), a ``WARNING:`` line for each failure, and exits 3 under ``--strict``.

Score (Lagrange-multiplier) tests
---------------------------------
For a misfit direction X (extra columns of the model, in plateau-mean space, ordered x_0, y_0, x_1, …),
whiten with the fitted plateau-mean covariance C = LLᵀ, project out the fitted model's Jacobian J and
take LM = rᵀX̃(X̃ᵀX̃)⁺X̃ᵀr with r = L⁻¹e the whitened residuals and X̃ = (I − J(JᵀJ)⁻¹Jᵀ)L⁻¹X. Under
the model LM ~ χ²_k, k = rank X̃ (columns the model already spans drop out). A check fails at
p < `P_FAIL` = 0.001, so its nominal false-alarm rate is 0.1 % per check; the measured rates on ideal
logs are in docs/adequacy.md. The directions:

- ``settling``: per channel, the step Δ_i of the model output from the previous plateau to this one. A
  control-loop transient left in the kept samples moves each plateau mean by a multiple of Δ_i (for a
  first-order loop of time constant τ, by Δ_i τ (e^{−s/τ} − e^{−L/τ})/(L − s) after dropping s of L
  seconds). Steps alternate in sign with the table rate, so slow drift cannot mimic this term.
- ``angle_harmonics``: cos 4θ, sin 4θ, cos 6θ, sin 6θ per channel. Seed eq. (12) has only 2θ terms.
- ``rate_sign``: sign(Ω) times the 2θ harmonic that the channel's rate term lacks (x: cos 2θ,
  y: sin 2θ): structure between the rate directions that no model term carries.
- ``scale_factor_linearity`` (IEEE Std 1431 terms): a common quadratic Ω²/(100 °/s), cubic
  Ω³/(100 °/s)² and asymmetric |Ω| term in the sensed rate, each times the fitted scale factors
  (−MK_x for x, +MK_y for y). With one rate magnitude the quadratic and asymmetric terms are one
  column, a constant rate offset (what a wrong latitude or a table-rate offset also give), and the
  cubic is absorbed by the scale factor: the check then tests the offset only, says so, and names the
  plan that would separate them. When the fit's noise model saw drift, the offset is also tested under a
  noise model re-estimated with the offset in the model (`rate_offset_test`): over an angle sweep in time
  order the offset's pattern is a slow sinusoid that a random walk absorbs (a latitude of 30° given for a
  50.45° log: a walk seen in x, p = 0.008 under it, θ₀ 7σ off), and the re-estimated test, calibrated by a
  parametric bootstrap, has the power the plug-in one lost.
- ``rate_offset`` (two or more rate magnitudes): the constant rate-offset column (x: −MK_x, y: +MK_y), which the
  scale-factor terms do not span; tested as the one-magnitude offset is (`_offset_check`). A wrong latitude on a
  plan of four magnitudes had failed no check, D_x_d_xy 12σ off.

Other checks
------------
- ``settling_model`` (a transient longer than half a plateau, modelled in the fit): the variance left inside
  the plateaus by the fitted transient against the white variance of adjacent-sample differences; a shape
  the model lacks fails it and names the plateau length that dropping would need.
- ``time_order``: lag-1 autocorrelation ρ₁ of the whitened residuals in time order; |ρ₁|√n > 3.29
  (p < 0.001) fails: the noise model misses correlated noise or a slow misfit.
- ``selection_edge`` (temperature-model selections): fails when the selection ended on its most flexible candidate
  or a GCV λ on an edge of its grid (`_selection_edge`); a printed line alone had left a 3.66σ table unmarked.
- ``covariance``: every reported standard error is a number; where the covariance is not positive definite along
  a quantity its stderr is NaN (null in fit.json) and the check fails, naming it.
- ``plateau_pairs``: the scatter of adjacent plateaus' residual differences against the noise model's
  (`_plateau_pairs`): an error set anew at every plateau (an unlogged table-rate error) that the noise model
  took for flicker.
- ``within_plateau_chi2``: the GLS χ² of the plateau means (model projected out) under the noise model
  estimated from the *within-plateau* samples alone (`gyroid.drift.within_estimate`: white, flicker
  floor, random walk), per degree of freedom, beside the drift the fit needed. The drift cannot absorb a
  misfit here. Above its 0.1 % point it is a ``warn``, not a failure: a random walk shows only over the
  whole run, so a log with real slow drift exceeds it too (and its errors include that drift); the
  score tests above tell a misfit from drift.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

P_FAIL = 1e-3
"""p-value below which a check fails (its nominal false-alarm rate)."""


class Check(NamedTuple):
    """One adequacy check: its name, result (pass / warn / fail / untested), the statistic and its meaning."""

    name: str
    result: str
    statistic: float | None
    p_value: float | None
    detail: str
    advice: str = ""

    def line(self) -> str:
        num = "" if self.statistic is None else f"{self.statistic:.4g}"
        p = "" if self.p_value is None else f", p = {self.p_value:.2g}"
        return f"adequacy {self.name:<24} {self.result.upper():<8} {num}{p}  {self.detail}"

    def as_dict(self) -> dict:
        return self._asdict()


def _chi2_sf(x: float, k: int) -> float:
    """P(χ²_k > x) (scipy.special: scipy.stats costs a cold run about 0.8 s of imports)."""
    from scipy.special import chdtrc

    return float(chdtrc(k, x))


def _score_test(r: np.ndarray, J: np.ndarray, X: np.ndarray, Q: np.ndarray | None = None, cross=None
                ) -> tuple[float, int]:
    """LM statistic and rank of the whitened extra columns X after projecting out the whitened Jacobian J (`Q`:
    an orthonormal basis of J's columns, when the caller has it). With u an orthonormal basis of the projected
    columns and b = uᵀr, LM = bᵀb: χ²_rank under the model, where the whitened residuals are r = M W e with
    Cov(W e) = I. `cross`(u): uᵀ W ΔC Wᵀ u for a part ΔC of the means' covariance that the weights leave out
    (`_temperature_cross`); then Cov b = I + cross(u) and LM = bᵀ(I + cross(u))⁻¹b."""
    if Q is None:
        Q, _ = np.linalg.qr(J)
    Xt = X - Q @ (Q.T @ X)
    if Xt.size == 0:
        return 0.0, 0
    U, s, _ = np.linalg.svd(Xt, full_matrices=False)
    keep = s > 1e-8 * max(np.linalg.norm(X, axis=0).max(), 1e-300)
    if not keep.any():
        return 0.0, 0
    u = U[:, keep]
    b = u.T @ r
    extra = cross(u) if cross is not None else None
    if extra is None:
        return float(np.sum(b**2)), int(keep.sum())
    lam, V = np.linalg.eigh(np.eye(len(b)) + extra)     # positive definite: uᵀW(C + G K Gᵀ)Wᵀu
    return float(np.sum((V.T @ b) ** 2 / np.maximum(lam, 1e-9))), int(keep.sum())


def _temperature_cross(res, W):
    """`_score_test`'s ``cross`` for a fit whose plateau temperatures come through a lag filter from a noisy
    sensor: the filter's error e_T is correlated across plateaus over τ_th (covariance K,
    `gyroid.thermal.temperature_error_cross_times`), and moves the means by G e_T, G the (2N, N) slopes ∂m/∂T
    (`FitResult.temperature_slopes`). The fit's weights hold only each plateau's own share; the cross share
    ΔC = G K Gᵀ enters the parameters' covariance as a sandwich (`gyroid.fitting.temperature_error_sandwich`)
    and the tests' null here:

        uᵀ W ΔC Wᵀ u = Hᵀ K H,      H = Gᵀ Wᵀ u   (N, k).

    Left out, a smooth test in T (``temperature_structure``, ``heating_cooling``) reads e_T as misfit where the
    laws are steep: an Arrhenius log's ``heating_cooling`` p was 5e−4 with a 0.01 °C sensor, 0.56 with none.
    None without such a share."""
    from .fitting import times
    from .thermal import temperature_error_cross_times

    g, pl = res.temperature_slopes, res.plateaus
    if g is None or temperature_error_cross_times(pl, np.zeros(len(pl))) is None:
        return None

    def cross(u):
        v = np.asarray(times(W, u, transpose=True)).reshape(len(pl), 2, -1)
        H = np.einsum("nc,nck->nk", g, v)
        KH = temperature_error_cross_times(pl, H)
        M = H.T @ KH
        return 0.5 * (M + M.T)

    return cross


def lag1_statistic(r: np.ndarray, J: np.ndarray) -> tuple[float, float]:
    """The lag-1 autocorrelation ρ̂ = rᵀAr / rᵀr of whitened residuals r (n,) in time order, A the symmetric
    lag-1 matrix (½ on the first off-diagonals), and its z under the model: r = Mu, u ~ N(0, I), M = I − QQᵀ
    the projection off the whitened Jacobian J (n, k) (Q an orthonormal basis of its columns). The residuals
    of a fit are correlated by the fit itself, the more so the smoother J's columns are in time (a
    temperature model on a ramp); with F = QᵀAQ,

        E ρ̂ ≈ c = tr(MA)/tr(M) = −tr F/(n − k),
        Var ρ̂ ≈ 2 tr((M(A − cI)M)²)/(n − k)²
              = 2[(n − 1)/2 − 2‖AQ‖² + ‖F‖² + 2c tr F + c²(n − k)]/(n − k)²,

    the mean and variance of the quadratic form rᵀ(A − cI)r. z = (ρ̂ − c)/√Var ρ̂. The plain ρ̂√n (mean 0
    assumed) sat near −0.7 on 2-leg chamber logs (k ≈ 30 of n ≈ 1 700): 2 false alarms in 100."""
    n = len(r)
    Q = np.linalg.qr(J)[0] if J.size else np.zeros((n, 0))
    k = Q.shape[1]
    AQ = np.zeros_like(Q)
    AQ[1:] += 0.5 * Q[:-1]
    AQ[:-1] += 0.5 * Q[1:]
    F = Q.T @ AQ
    m = max(n - k, 1)
    c = -float(np.trace(F)) / m
    var = 2.0 * ((n - 1) / 2.0 - 2.0 * float(np.sum(AQ**2)) + float(np.sum(F**2)) + 2.0 * c * float(np.trace(F))
                 + c * c * m) / m**2
    rho = float(np.sum(r[1:] * r[:-1]) / np.sum(r**2))
    return rho, (rho - c) / math.sqrt(max(var, 1e-300))


def _per_channel(cols_x: list[np.ndarray], cols_y: list[np.ndarray]) -> np.ndarray:
    """Columns in plateau-mean space (x rows get cols_x, y rows cols_y), shape (2N, len)."""
    n = len(cols_x[0]) if cols_x else len(cols_y[0])
    out = []
    for c in cols_x:
        v = np.zeros(2 * n)
        v[0::2] = c
        out.append(v)
    for c in cols_y:
        v = np.zeros(2 * n)
        v[1::2] = c
        out.append(v)
    return np.stack(out, axis=1)


def _scorer(checks: list, W, r, J, cross=None):
    """``score(name, X, detail, advice)``: the score test of the columns X (plateau-mean space) against the whitened
    residuals r of a fit with Jacobian J, appended to `checks` as a `Check`; ``score.lm(X)`` is the bare (LM, rank).
    J's orthonormal basis is computed once for all of them (`check_fit` runs about 35 tests, the temperature
    checks' one per B-spline among them; a QR of each took seconds on a soak log: 5 400 rows, 900 columns)."""
    from .fitting import times

    Q, _ = np.linalg.qr(J)

    def lm_of(X):
        return _score_test(r, J, times(W, X), Q, cross)

    def score(name, X, detail, advice):
        if X is None:
            checks.append(Check(name, "untested", None, None, "the plan has nothing to test it with", ""))
            return
        lm, k = lm_of(X)
        if k == 0:
            checks.append(Check(name, "untested", None, None, "the plan cannot test it", advice))
            return
        p = _chi2_sf(lm, k)
        checks.append(Check(name, "fail" if p < P_FAIL else "pass", lm, p, f"chi2 = {lm:.3g} on {k} dof; {detail}",
                            advice if p < P_FAIL else ""))

    score.lm = lm_of
    return score


def check_fit(res) -> tuple[Check, ...]:
    """Run every check on a `gyroid.fitting.FitResult` (module docstring)."""
    from .constants import DEG
    from .drift import neg_reml, plateau_covariance
    from .model import scale_factors
    from .settling import steps_between

    pl = res.plateaus
    if pl is None or res.solution is None or res.solution.jacobian is None:
        return ()
    from .fitting import times, whitener

    e = res.residuals.ravel()
    W = whitener(res.plateau_cov)[1]        # L⁻¹ with C = L Lᵀ: (N, 2, 2) blocks for white noise, O(N)
    r = times(W, e)
    J = times(W, res.solution.jacobian)
    lag_derivative = (res.thermal_lag or {}).get("_residual_derivative")
    if lag_derivative is not None and np.shape(lag_derivative)[0] == len(r):
        # the lag is fitted too: its direction (the residuals' derivative along log τ and q) is projected out with
        # the model's (the heating/cooling patterns, which a lag moves, see its error otherwise)
        J = np.column_stack([J, times(W, np.asarray(lag_derivative))])
    dof = max(res.dof, 1)
    th = 2 * DEG * pl.theta_deg
    rate = pl.table_rate_dps + res.earth_rate_dps
    checks = []
    score = _scorer(checks, W, r, J, _temperature_cross(res, W))

    tr = pl.transient
    if tr is not None and tr.detected and not pl.settle_auto:
        from .settling import tolerance

        bad = pl.transient_leftover_sigma >= tolerance(len(pl))
        need = ("more than half a plateau: use --settle-s auto, which models the transient in the fit" if pl.settle_needed_s is None
                else f"{pl.settle_needed_s:.3g} s")
        checks.append(Check("settling_time", "fail" if bad else "pass", pl.transient_leftover_sigma, None,
                            f"transient left in the plateau means, in their sigma (tau = {max(tr.tau_s):.3g} s, "
                            f"settle_s = {pl.settle_s:g} s)",
                            f"--settle-s {pl.settle_s:g} leaves a transient in the means; the data need {need}"
                            if bad else ""))
    steps = steps_between(res.predicted, pl.file, pl.t_start_s, pl.t_kept_s + pl.kept_s)
    score("settling", _per_channel([steps[:, 0]], [steps[:, 1]]) if np.any(steps) else None,
          "plateau means against the step from the previous plateau",
          "a control-loop transient is left in the plateau means: drop more of each plateau (--settle-s) or log "
          "longer plateaus")
    harm = [np.cos(2 * th), np.sin(2 * th), np.cos(3 * th), np.sin(3 * th)]
    score("angle_harmonics", _per_channel(harm, harm), "4θ and 6θ harmonics of the residuals",
          "the residuals vary with the wave angle in a way seed eq. (12) cannot: check the angle command and "
          "its calibration (theta_deg), or pickoff nonlinearity")
    sgn = np.sign(pl.table_rate_dps)
    score("rate_sign", _per_channel([sgn * np.cos(th)], [sgn * np.sin(th)]) if sgn.min() < 0 < sgn.max() else None,
          "residual structure between the rate directions",
          "the two rate directions disagree beyond the model: check the table-rate sign and timing, or the "
          "demodulation phase")
    mk_x, mk_y = (np.asarray(v) for v in scale_factors(res.products, pl.theta_deg))
    terms = [rate**2 / 100.0, rate**3 / 1e4, np.abs(rate)]
    X = np.stack([np.ravel(np.column_stack([-mk_x * t, mk_y * t])) for t in terms], axis=1)
    from .reduction import rate_magnitudes

    mags = rate_magnitudes(pl)
    if res.scale_factor:
        sel = res.scale_factor_selection or {}
        checks.append(Check("scale_factor_linearity", "pass", None, sel.get("score_test_p"),
                            f"modelled: the {', '.join(res.scale_factor)} term(s) (IEEE Std 1431) are fitted "
                            f"({len(mags)} rate magnitudes; p is the linear model's score test)"))
    elif len(mags) >= 2:
        score("scale_factor_linearity", X, "quadratic, cubic and asymmetric scale-factor terms (IEEE Std 1431)",
              "the scale factor is not linear in the rate: model it, or keep to the linear range")
    else:
        _offset_check(checks, score, res, X[:, :1], float(np.mean(terms[0])) if len(rate) else 1.0,
                      "scale_factor_linearity",
                      f"one rate magnitude ({', '.join(f'{m:g}' for m in mags) or 'none'} deg/s): only a rate offset is "
                      "testable (a quadratic or asymmetric scale-factor term, a wrong latitude or a table-rate offset "
                      "look alike; a cubic one is absorbed by the scale factor)",
                      "the data hold a rate offset: check --latitude-deg and the table's rate; two or more rate "
                      "magnitudes (e.g. --rates-dps 10,-10,30,-30,60,-60,100,-100) separate a nonlinear scale factor "
                      "from it")
    if len(mags) >= 2:
        # several magnitudes separate a constant rate offset from the scale-factor terms (a wrong latitude left
        # D_x_d_xy 12 sigma off with every check passing on a plan of four magnitudes, before this column)
        _offset_check(checks, score, res, np.ravel(np.column_stack([-mk_x, mk_y]))[:, None], 1.0, "rate_offset",
                      "a constant rate offset in both channels (x: -MK_x, y: +MK_y)",
                      "the data hold a rate offset: check --latitude-deg (the Earth rate added) and the table's rate")
    if res.transient_coef is not None:
        # the drift's share of the scatter is counted only where the fit weighted the transient under that drift
        joint = all(m.get("own_coefficients") == "joint" for m in (res.transient or {}).values())
        checks.append(_settling_model(pl, res.transient_coef, (res.noise.get("drift") or {}) if joint else None))
    tm = res.temperature_model
    if tm is not None and tm.n_basis > 1:
        _thermal_checks(score, pl, th, rate, score.lm)
        checks.append(_temperature_coverage(pl, tm))
        checks.append(_lag_identifiable(pl, res))
    order = np.lexsort((np.repeat(pl.t_kept_s, 2), np.repeat(pl.file, 2)))     # time order within each file
    if hasattr(W, "factor"):        # a semiseparable factor's whitened rows are in that order already
        order = np.arange(len(r))
    rho1, z = lag1_statistic(r[order], J[order])
    p = math.erfc(abs(z) / math.sqrt(2))
    checks.append(Check("time_order", "fail" if p < P_FAIL else "pass", z, p,
                        f"lag-1 autocorrelation of the whitened residuals {rho1:+.3f}",
                        "the residuals are correlated in time beyond the noise model: slow drift or a slow misfit"
                        if p < P_FAIL else ""))
    drift = (res.noise or {}).get("drift") or {}
    inside = drift.get("within_plateau") or {}
    C_w = plateau_covariance(pl, pl.pooled_covariance(), inside or None)
    _, chi2_w = neg_reml(C_w, e, res.solution.jacobian, with_quad=True)
    p = _chi2_sf(chi2_w, dof)

    def fq(d, ch):
        return f"F_{ch} = {d.get(f'flicker_{ch}', 0.0):.2g}, q_{ch} = {d.get(f'rw_{ch}', 0.0):.2g}"

    shown = "; ".join(fq(inside, ch) for ch in "xy") if inside else "white noise"
    needed = ("; the fit's noise model needed " + "; ".join(fq(drift, ch) for ch in "xy")) if drift else ""
    alone = drift.get("estimator") == "within-plateau"   # the fit's own noise model: nothing absorbs a misfit
    checks.append(Check("within_plateau_chi2", ("fail" if alone else "warn") if p < P_FAIL else "pass", chi2_w / dof, p,
                        f"reduced chi2 of the plateau means under the noise seen within the plateaus ({shown}){needed}",
                        "the plateau means scatter more than the noise inside the plateaus explains: slow bias drift "
                        "(a random walk shows only over the run; the errors include it) or a misfit the drift model "
                        "absorbed; the score tests above tell which" if p < P_FAIL else ""))
    checks.append(_plateau_pairs(res))
    if res.selection_scores:
        checks.append(_selection_edge(res.selection_scores))
    checks.append(_covariance(res))
    return tuple(checks)


OFFSET_DRAWS = 64
"""Parametric-bootstrap draws that calibrate `rate_offset_test`."""
OFFSET_SEED = 20261225
"""Their random seed (the check is deterministic)."""
OFFSET_BOOTSTRAP_MIN = 15.0
"""`rate_offset_test` runs its bootstrap only when the re-estimated statistic reaches this: below it its χ²₁ p (a lower
bound on the calibrated one) is above 1e−4 and cannot fail the check. The bootstrap's REML evaluations cost O(N³): on a
plan of 320 plateaus all 64 draws took about 10 s a fit; there it takes 64 (200/N)² of them, at least 16."""
OFFSET_WEIGHT = 0.1
"""The re-estimated offset test fails below ``OFFSET_WEIGHT × P_FAIL`` (1e−4) and the plug-in one below `P_FAIL`
(a weighted Bonferroni: the check reports p = min(p_plug-in, p_re-estimated / OFFSET_WEIGHT)). The bootstrap's scaled
χ² is honest in the bulk but light in the far tail, where the re-estimated statistic behaves like a t² with an
estimated walk in its denominator: over 969 logs of real drift its smallest p were 1.2e−4, 5.6e−4 and 9.6e−4."""


def _offset_check(checks: list, score, res, X: np.ndarray, scale: float, name: str, detail: str, advice: str) -> None:
    """The score test of a rate-offset column X (`_scorer`'s ``score``), and where the fit's noise model saw drift
    also `rate_offset_test`: the plug-in test fails below `P_FAIL`, the re-estimated one below
    ``OFFSET_WEIGHT × P_FAIL`` (a weighted Bonferroni); the check reports p = min(p_plug-in, p_re-estimated /
    OFFSET_WEIGHT) and the offset the data imply, its coefficient × `scale` [°/s]."""
    score(name, X, detail, advice)
    refit = rate_offset_test(res, X)
    if refit is None or not math.isfinite(refit["p"]):
        return
    plug = checks.pop()
    off, off_se = refit["offset"] * scale, refit["offset_stderr"] * scale
    p = min(plug.p_value if plug.p_value is not None else 1.0, refit["p"] / OFFSET_WEIGHT)
    bad = p < P_FAIL
    head = plug.detail if plug.p_value is not None else f"{detail}; the plug-in test: {plug.detail}"
    checks.append(Check(
        name, "fail" if bad else "pass", plug.statistic if plug.p_value is not None else refit["lm"], p,
        f"{head}; under the noise re-estimated with the offset in the model (the fit's drift could take it up): "
        f"chi2 = {refit['lm']:.3g}, p = {refit['p']:.2g}, an extra rate of {off:+.3g} +- {off_se:.2g} deg/s; "
        f"p = min(plug-in p, {1 / OFFSET_WEIGHT:g} x re-estimated p)",
        advice + f" (the data imply {off:+.3g} +- {off_se:.2g} deg/s more rate than the table's plus the Earth rate "
        "given)" if bad else ""))


def rate_offset_test(res, X: np.ndarray) -> dict | None:
    """The rate-offset column X (plateau-mean space) tested under a noise model re-estimated with X among the
    fixed effects: the REML of the drift (`gyroid.drift.estimate_drift`) from the residual contrasts orthogonal
    to [J, X], then the score test of X under that covariance (LM). A misfit along X that the fit's drift
    absorbed (a random walk seen where the residuals hold an offset's slow sinusoid) leaves the re-estimated
    drift, and LM has its power back. The price is a null that is not χ²₁: with X among the fixed effects the
    REML also takes the part of a real walk that lies along X, so LM runs large on logs with real drift (mean
    1.5–1.9, variance 4–9 on random-walk and flicker logs, against 1 and 2). LM is therefore calibrated by a
    parametric bootstrap under the fit's own noise model: `OFFSET_DRAWS` residual vectors drawn from its
    plateau covariance and projected off the model, each put through the same re-estimation (scoring from the
    fit's own estimate), and p from the scaled χ² (a χ²_ν/a) with their mean and variance. Measured on 396 logs
    of flicker and random-walk noise (`data_synth.realistic`, right latitude): p below 0.01 on 0.8 %, below 0.05
    on 5.8 %, below 0.2 on 22 %, median 0.47 (see `OFFSET_WEIGHT` for its far tail). Returns {"lm", "p", "offset", "offset_stderr"} (the
    offset's coefficient on X and its standard error under the re-estimated covariance), or None where it does
    not apply: no drift term seen, a long-log noise estimator, a modelled transient, or a thermal lag's
    temperature errors (their cross share is not in the REML)."""
    from .drift import NoiseBasis, dense, estimate_drift
    from .fitting import REML_MAX_PLATEAUS, times, whitener

    pl = res.plateaus
    drift = (res.noise or {}).get("drift") or {}
    seen = any(drift.get(f"{t}_{ch}") for t in ("flicker_seen", "rw_seen", "slow_drift") for ch in "xy")
    if (not seen or drift.get("estimator") or len(pl) > REML_MAX_PLATEAUS or getattr(pl, "transient_modelled", False)
            or res.temperature_slopes is not None or res.solution is None):
        return None
    e = res.residuals.ravel()
    J = np.asarray(res.solution.jacobian)
    S = pl.pooled_covariance()
    basis = NoiseBasis(pl, S, pl.input_cov)
    JX = np.column_stack([J, X])

    def lm(ev, coefficient=False):
        new = estimate_drift(pl, S, ev.reshape(-1, 2), JX, drift, basis, tests=False)
        W = whitener(basis.covariance(new))[1]
        r, Jw, Xw = times(W, ev), times(W, J), times(W, X)
        stat, _ = _score_test(r, Jw, Xw)
        if not coefficient:
            return stat
        Q, _ = np.linalg.qr(Jw)
        Xt = (Xw - Q @ (Q.T @ Xw))[:, 0]
        info = float(Xt @ Xt)
        return stat, float(Xt @ r) / info, 1.0 / math.sqrt(info)

    with np.errstate(all="ignore"):
        obs, coef, se = lm(e, coefficient=True)
        if not obs >= OFFSET_BOOTSTRAP_MIN:
            # the re-estimated statistic's null lies above χ²₁ (mean 1.5, variance 6): its χ²₁ p is a lower bound,
            # and below this statistic it cannot fail the check; the bootstrap is not run
            return {"lm": obs, "p": _chi2_sf(obs, 1), "offset": coef, "offset_stderr": se, "draws": 0}
        C = dense(res.plateau_cov)
        L = np.linalg.cholesky(C)
        CiJ = np.linalg.solve(C, J)
        H = np.linalg.solve(J.T @ CiJ, CiJ.T)            # the GLS fit's coefficients of a residual vector
        rng = np.random.default_rng(OFFSET_SEED)
        draws = []
        for _ in range(max(16, min(OFFSET_DRAWS, int(OFFSET_DRAWS * (200 / len(pl)) ** 2)))):
            z = L @ rng.standard_normal(len(e))
            draws.append(lm(z - J @ (H @ z)))
    m, v = float(np.mean(draws)), float(np.var(draws, ddof=1))
    a, nu = v / (2.0 * m), 2.0 * m * m / v
    return {"lm": obs, "p": _chi2_sf(obs / a, nu), "offset": coef, "offset_stderr": se, "draws": len(draws)}


def _plateau_pairs(res) -> Check:
    """``plateau_pairs``: do adjacent plateaus differ as the noise model says? Over disjoint pairs of adjacent
    plateaus (`gyroid.drift.adjacent_pairs`), d_i = e_j − e_i of the residuals, with V_i its 2 × 2 covariance under
    the fit's model (the residuals' covariance C − J(JᵀC⁻¹J)⁻¹Jᵀ), T = Σ d_iᵀV_i⁻¹d_i; T's mean and variance under
    the model are tr(A) and 2 tr(A²), A = blockdiag(V_i)⁻¹ D C_r Dᵀ, and p is from the scaled χ² with those
    moments. Fails at p < `P_FAIL` (one-sided: more scatter between neighbours than the model allows).

    What it sees: an error set anew at every plateau, such as the table's rate off by a random amount on each
    (the review's 0.005 °/s per plateau, 83 ppm at 60 °/s, unlogged) or the wave angle set with a random error.
    The noise model has no such term and takes the excess scatter for flicker, whose correlation between a
    plateau and the next makes their difference, and with it a scale factor (the difference of the ±Ω plateaus
    at one angle), look precise: the scale factors' errors came out 3.5× too small, the biases' 6× too large,
    with exit 0. Drift, a walk or flicker, is smooth across a pair and does not fail it. Dense covariances only
    (at most `gyroid.fitting.REML_MAX_PLATEAUS` plateaus); untested with a temperature model of more than one
    coefficient (a thermal lag's temperature errors are not in C). Where a settling transient is modelled, the
    plateaus' own transient coefficients take up most of such an error and the check has little power (a review:
    2 of 20 logs at 0.005 °/s with `Settling(0.5)`, against 20 of 20 without)."""
    from .drift import adjacent_pairs, dense
    from .fitting import REML_MAX_PLATEAUS

    pl = res.plateaus
    tm = res.temperature_model
    if len(pl) > REML_MAX_PLATEAUS or res.solution is None or (tm is not None and tm.n_basis > 1):
        return Check("plateau_pairs", "untested", None, None,
                     "a temperature model's fit or a long log" if len(pl) <= REML_MAX_PLATEAUS else "a long log", "")
    i, j = adjacent_pairs(pl)
    if getattr(pl, "transient_modelled", False):
        # a chain start's transient state is free (`gyroid.fitting.chain_starts`) and pinned by the plateau's own
        # coefficients, which C − J(JᵀC⁻¹J)⁻¹Jᵀ of the means leaves out: its pair would read as scattering 40–200×
        from .fitting import chain_joined

        start = ~chain_joined(pl)
        keep = ~(start[i] | start[j])
        i, j = i[keep], j[keep]
    if len(i) < 2:
        return Check("plateau_pairs", "untested", None, None, "fewer than two pairs of adjacent plateaus", "")
    M = len(i)
    k = np.arange(M)
    a, b = np.ravel(np.stack([2 * i, 2 * i + 1], 1)), np.ravel(np.stack([2 * j, 2 * j + 1], 1))   # rows of x_i, y_i
    C = dense(res.plateau_cov)
    J = np.asarray(res.solution.jacobian)
    CiJ = np.linalg.solve(C, J)
    DJ = J[b] - J[a]                                    # D J, D the pairs' difference operator (2M, 2N)
    K = (C[np.ix_(b, b)] - C[np.ix_(b, a)] - C[np.ix_(a, b)] + C[np.ix_(a, a)]
         - DJ @ np.linalg.solve(J.T @ CiJ, DJ.T))        # D C Dᵀ − D J (JᵀC⁻¹J)⁻¹ Jᵀ Dᵀ
    blocks = K.reshape(M, 2, M, 2)[k, :, k, :]                    # (M, 2, 2) each pair's own V_i
    e = res.residuals.ravel()
    d = (e[b] - e[a]).reshape(M, 2)
    Vi = np.linalg.inv(blocks)
    each = np.einsum("mi,mij,mj->m", d, Vi, d)
    T = float(each.sum())
    A = np.einsum("mij,mjnk->mink", Vi, K.reshape(M, 2, M, 2)).reshape(2 * M, 2 * M)
    mean, var = float(np.trace(A)), 2.0 * float(np.sum(A * A.T))
    p = _chi2_sf(T * 2.0 * mean / var, 2.0 * mean * mean / var)
    bad = p < P_FAIL
    w = int(np.argmax(each))
    worst = (f"; the largest pair, at {pl.t_start_s[i[w]]:.6g} s of file {int(pl.file[i[w]])}, holds {each[w] / T:.0%} of it "
             f"(chi2 {each[w]:.3g} on 2)")
    return Check("plateau_pairs", "fail" if bad else "pass", T / mean, p,
                 f"{M} pairs of adjacent plateaus scatter {T / mean:.3g} times what the noise model gives" + worst,
                 "adjacent plateaus differ more than the noise model allows: an error set anew at each plateau (the "
                 "table's rate or the wave angle: log the measured rate, table_rate_dps from the table's encoder, or "
                 "the angle read back), or one plateau that started unsettled (a file's first: the fit takes it as "
                 "settled; if the largest pair holds most of the excess, drop that plateau's rows); the scale "
                 "factors' errors are then too small" if bad else "")


def _covariance(res) -> Check:
    """``covariance``: every reported standard error is a number. Where the coefficients' covariance is not
    positive definite along a reported quantity (`gyroid.fitting.definite_variance`: columns all but collinear, or a
    thermal lag's cross-covariance added to it) its stderr is NaN (null in fit.json) and the check fails, naming
    them. Deterministic: a covariance from a Gauss-Newton inverse alone never fails it."""
    from .model import PRODUCT_NAMES

    se = {**dict(zip(PRODUCT_NAMES, res.product_stderr)), **res.derived_stderr,
          **(res.param_stderr_ref._asdict() if res.param_stderr_ref is not None else {})}
    bad = sorted(n for n, v in se.items() if not math.isfinite(v))
    if not bad:
        return Check("covariance", "pass", None, None, f"the {len(se)} reported standard errors are numbers")
    return Check("covariance", "fail", float(len(bad)), None,
                 f"the covariance is not positive definite along {', '.join(bad)}: no standard error (null in fit.json)",
                 "the model has columns the data all but confound: give a simpler --temperature-model, fix the "
                 "thermal lag (--thermal-lag-s), or log more temperatures")


def _selection_edge(scores: dict) -> Check:
    """``selection_edge``: the temperature-model selection ended on its most flexible candidate (or a GCV λ on an
    edge of its widened grid, `gyroid.fitting.selection_edge`): the laws may hold structure finer than any
    candidate follows, and the bands may understate the error there (a 2° knee on soaks, `invspline:180`, the
    finest: θ_MK 3.66σ off with every other check passing). Deterministic: a polynomial winner never fails it."""
    from .fitting import selection_edge

    lam = not isinstance(next(iter(scores)), str)
    edge = selection_edge(scores, both_ends=lam)
    if edge is None:
        return Check("selection_edge", "pass", None, None, f"the temperature-model selection ended inside its "
                     f"{len(scores)} candidates")
    return Check("selection_edge", "fail", None, None,
                 f"the temperature-model selection ended on {'an edge of its lambda grid' if lam else 'its most flexible candidate'}"
                 f" ({edge})", "the laws may have structure finer than the candidates follow, and the 1 sigma may "
                 "understate the error there: log more temperatures (or slower ramps), or give --temperature-model")


STRUCTURE_STEP_C = 5.0
"""Knot spacing [°C] of the ``temperature_structure`` check's B-splines (at most `STRUCTURE_MAX_BASIS` of them)."""
STRUCTURE_MAX_BASIS = 30


def leg_signs(pl) -> np.ndarray:
    """Each plateau's sign of dT/dt (the resonator temperature's, from the log's trace): ±1 where its rate is beyond
    the sensor noise's, Bonferroni over the plateaus, and beyond 1e-6 °C/s; 0 where it holds still (a soak's end:
    its rate's sign is noise, and one such plateau read as cooling made a heating-only plan testable by a handful
    of plateaus; measured 4 of 2700 beyond 1e-6 °C/s on a soak plan)."""
    from scipy.special import ndtri

    from .thermal import plateau_temperatures

    _, slope, slope_se = plateau_temperatures(pl, pl.lag_s, slopes=True, q=pl.lag_q)
    z_sign = float(-ndtri(P_FAIL / max(len(pl), 1)))
    return np.sign(np.where(np.abs(slope) > np.maximum(1e-6, z_sign * slope_se), slope, 0.0))


ONE_WAY_STILL_SHARE = 0.1
"""``thermal_lag_identifiable`` fails on a plan whose temperature moves one way only where fewer than this share of
its plateaus hold still (soaks)."""
ONE_WAY_SOAK_TAUS = 3.0
"""… or where its longest soak is shorter than this many fitted τ_th: one heating ramp with 600 s soaks under a 600 s
lag gave τ_th 369 s and θ_B 0.064° off (z 48), warned only that the lag's 1σ was a lower bound (a blind review)."""


def _lag_identifiable(pl, res) -> Check:
    """``thermal_lag_identifiable``: can the log tell a thermal lag at all? Where the temperature only rises (or
    only falls) and nothing soaks, a resonator lagging the sensor by τ_th reads as the same laws at temperatures
    shifted by the ramp rate × τ_th: one heating ramp at 2 °C/min with τ_th = 10 min gave a table 20 °C off (θ_B
    0.165° at z 1 667, "thermal lag not needed", every check passing; a blind review). Heating and cooling legs, or
    soaks the resonator settles in (`ONE_WAY_SOAK_TAUS`), tell them apart. Fails on such a plan where the lag was sought from the log
    (``--thermal-lag-s auto``); untested where it was given or not sought (the user vouches for it)."""
    lag = res.thermal_lag or {}
    if lag.get("selected") in (None, "given"):
        return Check("thermal_lag_identifiable", "untested", None, None, "the thermal lag was given, or not sought", "")
    sgn = leg_signs(pl)
    moving = sgn != 0
    if not moving.any() or (sgn.min() < 0 < sgn.max()):
        return Check("thermal_lag_identifiable", "pass", None, None,
                     "heating and cooling legs" if moving.any() else "no plateau ramps", "")
    still = float(np.mean(~moving))
    # the longest soak: consecutive plateaus (in time, within a file) that hold still
    order = np.lexsort((pl.t_start_s, pl.file))
    longest, start = 0.0, None
    for a, b in zip(order, list(order[1:]) + [None]):
        if moving[a]:
            start = None
            continue
        start = a if start is None else start
        if b is None or moving[b] or pl.file[b] != pl.file[a]:
            longest = max(longest, float(pl.t_kept_s[a] + pl.kept_s[a] - pl.t_start_s[start]))
            start = None
    tau = float(lag.get("tau_s") or 0.0)
    short = tau > 0 and longest < ONE_WAY_SOAK_TAUS * tau
    bad = still < ONE_WAY_STILL_SHARE or short
    way = "rises" if sgn.max() > 0 else "falls"
    detail = f"the temperature only {way}; {still:.0%} of the plateaus hold still, the longest soak {longest:.4g} s"
    advice = ("a thermal lag would shift the whole table by the ramp rate times tau_th and nothing in this log shows "
              "it: log a leg the other way or soaks, or give --thermal-lag-s (0 if the resonator follows the sensor)"
              if still < ONE_WAY_STILL_SHARE else
              f"the soaks are shorter than {ONE_WAY_SOAK_TAUS:g} tau_th ({tau:.4g} s fitted): the resonator never settles "
              "in them, so they do not pin the lag; soak longer or log a leg the other way")
    return Check("thermal_lag_identifiable", "fail" if bad else "pass", still, None, detail, advice if bad else "")


def _thermal_checks(score, pl, th, rate, lm_of) -> None:
    """The checks of a temperature model (chamber logs):

    - ``temperature_structure``: cubic B-splines in T with knots every `STRUCTURE_STEP_C` over the tested range,
      each times the bias and rate patterns of both channels (cos 2θ, sin 2θ, Ω cos 2θ, Ω sin 2θ): structure
      in T that the temperature model lacks (a knee, an Arrhenius law a low degree cannot follow).
    - ``heating_cooling``: the same patterns, and their slope in T, times the sign of dT/dt (the resonator
      temperature's, from the log's trace): heating and cooling legs that disagree (hysteresis, or a thermal
      lag the model lacks or has wrong). A plateau's sign is 0 unless |dT/dt| exceeds both 1e-6 °C/s and
      z · its standard error under the sensor noise (`gyroid.thermal.plateau_temperatures`), z the one-sided
      normal quantile of `P_FAIL`/N over the N plateaus (4.5 for 2 700): a soak's end has no sign. Untested
      without both signs (a heating-only plan).
    """
    from .temperature import for_temperatures
    from .thermal import plateau_temperatures

    T = pl.temperature_c
    pats = [np.cos(th), np.sin(th), rate * np.cos(th), rate * np.sin(th)]
    k = int(min(STRUCTURE_MAX_BASIS, max(4, round(float(np.ptp(T)) / STRUCTURE_STEP_C) + 3)))
    B = for_temperatures(T, k, "spline").basis(T)
    cols = [B[:, j] * p for j in range(k) for p in pats]
    # where the structure lies: the score of each B-spline alone, reported as the span its support covers
    each = [lm_of(_per_channel(cols[4 * j: 4 * j + 4], cols[4 * j: 4 * j + 4])) for j in range(k)]
    z = np.array([(lm - q) / math.sqrt(2 * q) if q else 0.0 for lm, q in each])
    j = int(np.argmax(z))
    w = B[:, j] > 0.05 * B[:, j].max()
    where = (f"; most of it at {T[w].min():.0f} .. {T[w].max():.0f} degC (chi2 {each[j][0]:.3g} on {each[j][1]} dof "
             "there)")
    score("temperature_structure", _per_channel(cols, cols),
          f"residual structure in temperature ({k} cubic B-splines over {T.min():.1f} .. {T.max():.1f} degC, "
          f"times the bias and rate patterns){where}",
          "the temperature laws have structure the temperature model lacks (a knee, a non-polynomial law): use "
          "a spline model (--temperature-model spline:K) or a higher degree")
    sgn = leg_signs(pl)
    tau = (T - T.mean()) / max(float(np.ptp(T)), 1e-9)
    legs = [sgn * p * f for p in pats for f in (1.0, tau)] if sgn.min() < 0 < sgn.max() else None
    score("heating_cooling", _per_channel(legs, legs) if legs else None,
          "residuals of the heating legs against the cooling legs (bias and scale factor, and their slope in T)",
          "heating and cooling disagree: a thermal lag the model does not have (--thermal-lag-s auto), a second "
          "thermal time constant, or hysteresis; soak at each temperature or ramp more slowly")


SPARE_TEMPERATURES = 2
"""``temperature_coverage`` asks for this many chamber temperatures beyond a polynomial model's coefficients."""
COVERAGE_STEP_C = 2.0
"""``temperature_coverage`` counts the plateau temperatures as groups split where they leave a gap of more than 2 °C,
each counting 1 + ⌊(its 5–95 % span) / COVERAGE_STEP_C⌋ temperatures: a soak, however its plateaus scatter or drift
by a degree or so, is one; a ramp one per 2 °C it covers. (The model selection's groups, at most 5 °C wide, cut a
21 → 29 °C ramp in two, and a straight line through its 82 plateaus was refused for "2 chamber temperatures"; groups at
most 1 °C wide, tried next, counted three soaks whose plateaus scatter by 0.3 °C as six, and passed a quadratic
through them.)"""


def coverage_temperatures(T: np.ndarray) -> int:
    """How many chamber temperatures the plateau temperatures T [°C] hold for ``temperature_coverage``
    (`COVERAGE_STEP_C`)."""
    from .temperature import temperature_clusters

    T = np.asarray(T, dtype=np.float64)
    labels = temperature_clusters(T, gap_c=2.0, width_c=math.inf)
    k = 0
    for g in np.unique(labels):
        lo, hi = np.quantile(T[labels == g], [0.05, 0.95])
        k += 1 + int((hi - lo) // COVERAGE_STEP_C)
    return k


def _temperature_coverage(pl, tm) -> Check:
    """``temperature_coverage``: are there temperatures left to test a polynomial temperature model? With K
    temperatures (`coverage_temperatures`) and a polynomial of n = degree + 1 coefficients per parameter, the fit passes through the K temperatures' means with K − n to
    spare; with fewer than `SPARE_TEMPERATURES` spare, ``temperature_structure`` has nothing to test the model with, and the
    table's 1σ covers the noise but not the model's error between the temperatures (measured: a quadratic
    through 3 temperatures of the paper device's laws, 24σ off in θ_B). Fails then; deterministic, so it
    never fires on a plan with enough temperatures. Splines (penalised) are judged by ``temperature_structure``."""
    if tm.kind != "poly":
        return Check("temperature_coverage", "untested", None, None, "a spline's penalty sets its freedom", "")
    k = coverage_temperatures(pl.temperature_c)
    n = tm.n_smooth     # a knee's columns are local: its fit is judged by ``temperature_structure`` and its 1σ
    ok = k - n >= SPARE_TEMPERATURES
    what = f"a polynomial of {n} coefficients" + (" (and a knee, judged by temperature_structure)" if tm.has_knee else "")
    return Check("temperature_coverage", "pass" if ok else "fail", float(k), None,
                 f"{k} chamber temperatures for {what} per parameter",
                 "" if ok else f"too few temperatures to test the temperature model: the 1 sigma covers the noise, not "
                               f"the model's error between them; log at least {n + SPARE_TEMPERATURES} "
                               "temperatures, or a lower degree")


def _settling_model(pl, coef: np.ndarray, drift: dict | None = None) -> Check:
    """``settling_model``: does the fitted transient describe the samples? Per channel, the variance left
    inside the plateaus once each plateau's level and the fitted transient are taken out, s²_model, against
    the white variance from adjacent-sample differences (Haar level 0), which the transient cannot reach, plus
    what the fitted slow noise (`drift`: flicker F, walk q) leaves in a plateau's scatter, a F² + b q²
    (`gyroid.drift._drift_in_scatter`). A shape the model lacks (a third-order loop, a nonlinear or delayed
    response) leaves s²_model/(S + a F² + b q²) > 1. Slow noise adds well under 1 % on 6 s plateaus, but 0.8 on
    30 s plateaus at 10 Hz with a flicker of half the white noise, where the check failed on every log without
    it. `drift` is given only where the fit whitened the transient's own coefficients under that drift
    (``own_coefficients`` "joint", `gyroid.fitting.transient_joint`): where they were only scaled (more than
    `gyroid.fitting.TRANSIENT_JOINT_MAX` plateaus) k·D was 1.8σ RMS off under flicker, and the check still fails there. It fails above 1 + 3.29 (√(2/n) + √(4/n)), n the samples (the two estimators' standard errors added,
    p < 0.001 at most)."""
    from .drift import _drift_in_scatter
    from .reduction import scatter_corrected

    S = pl.pooled_covariance()
    left = scatter_corrected(pl, coef).sum(axis=0) / float((pl.n - 1).sum())
    n = float(pl.n.sum())
    limit = 1.0 + 3.29 * (math.sqrt(2.0 / n) + math.sqrt(4.0 / n))
    tr = pl.transient
    a, b = _drift_in_scatter(pl) if drift else (0.0, 0.0)
    slow = [a * float(drift.get(f"flicker_{x}", 0.0)) ** 2 + b * float(drift.get(f"rw_{x}", 0.0)) ** 2 if drift else 0.0
            for x in "xy"]
    ratios = [float(left[c, c] / (S[c, c] + slow[c])) for c in (0, 1) if tr.tau_s[c] > 0]
    worst = max(ratios)
    bad = worst > limit
    shape = "/".join(f"order {o}" for o in tr.order)
    return Check("settling_model", "fail" if bad else "pass", worst, None,
                 f"variance left inside the plateaus by the modelled transient ({shape}, tau = "
                 f"{'/'.join(f'{v:.3g}' for v in tr.tau_s)} s) over the white variance; limit {limit:.4f}",
                 "the control-loop transient has a shape the first- and second-order models lack; the plateau "
                 f"means cannot be trusted to its precision: log plateaus of at least "
                 f"{20 * max(tr.tau_s) + float(np.median(pl.kept_s)):.3g} s, so that dropping clears it"
                 if bad else "")


def failed(checks) -> list[Check]:
    return [c for c in checks if c.result == "fail"]

"""Real-time bias estimation from the sum channel: a Kalman filter and an RTS smoother (JAX, `lax.scan`).

Linear-Gaussian state space, k = 0 … T−1 (the generic core, `kalman_filter` / `rts_smoother`):

    x_0 ~ N(m_0, P_0),    x_k = F x_{k−1} + w_k,  w_k ~ N(0, Q),    y_k = H_k x_k + v_k,  v_k ~ N(0, R_k).

The filter gives p(x_k | y_0…y_k) (covariance update in Joseph form); the Rauch–Tung–Striebel
smoother gives p(x_k | y_0…y_{T−1}). Both equal the batch least-squares solution of the stacked
problem (tests/test_kalman.py checks this to 1e-8).

The gyro model (`BiasModel`, seed eqs. 12–16). The state holds deviations of the bias products from
the fitted model, b = (δ(D_x d_xx), δ(D_y d_yy), δ(D_x d_xy)) [output], with δ(D_y d_xy) =
r·δ(D_x d_xy), r = k_D_y/k_D_x (the constraint of docs/physics.md §5), optionally followed by three
unknown linear temperature coefficients β [output/°C] of the same products. At wave angle θ
(s₂ = sin 2θ, c₂ = cos 2θ):

    sum bias   B_x + B_y = [c₂, s₂, c₂ + r s₂] · b         (at θ_MK: (D_xD_y/s)(δd_xx + δd_yy + 2δd_xy), eq. 16)
    diff bias  B_y − B_x = [−c₂, s₂, c₂ − r s₂] · b        (at θ_MK: (D_xD_y/s)(δd_yy − δd_xx), eq. 15)

The measurement is the block-averaged sum channel minus the fitted model's sum bias at (θ, T),
minus the rate leakage (MK_y − MK_x)·Ω̂ (zero at θ_MK; Ω̂ from the uncorrected differential channel,
so the filter never uses the table rate). b is a random walk with

    Q = Δt (q_c² b₀ b₀ᵀ + q_i² I),

b₀ the fitted bias products at the record's mean temperature: q_c [1/√s] is a common fractional drift of all damping terms (e.g. the
Q factor drifting with pressure or temperature), q_i [output/√s] independent drift of each product.

Observability, plainly: the sum channel is one number per instant. It measures the single
combination H_s·b and nothing else; it cannot separate d_xx, d_yy and d_xy. The differential bias
H_d·b is corrected only through the correlation the drift model assumes between H_s·b and H_d·b,

    ρ_sd = H_s Q H_dᵀ / √((H_s Q H_sᵀ)(H_d Q H_dᵀ)),

and at best a fraction ρ_sd² of the differential drift variance is removed. Common-mode drift
(q_i = 0) gives |ρ_sd| = 1 and a full correction; independent drift with D_x ≈ D_y gives ρ_sd ≈ 0
and no correction at all. The temperature coefficients are seen only through T(t) varying, and
again only in the combination H_s·β.
"""

from __future__ import annotations

from typing import NamedTuple

import math

import numpy as np

from ._jax import jax, jnp
from .constants import DEG


PINV_RTOL = 1e-10   # relative eigenvalue cut-off of the smoother's pseudo-inverse


class Filtered(NamedTuple):
    x_filt: jnp.ndarray    # (T, n) E[x_k | y_0..y_k]
    P_filt: jnp.ndarray    # (T, n, n)
    x_pred: jnp.ndarray    # (T, n) E[x_k | y_0..y_{k−1}] (k = 0: the prior m_0)
    P_pred: jnp.ndarray    # (T, n, n)
    log_likelihood: jnp.ndarray


@jax.jit
def kalman_filter(y, H, R, F, Q, m0, P0) -> Filtered:
    """Kalman filter over y (T, m) with H (T, m, n), R (T, m, m), F (n, n), Q (n, n); prior N(m0, P0) on x_0."""
    n = m0.shape[0]
    eye = jnp.eye(n)

    def update(x, P, yk, Hk, Rk):
        S = Hk @ P @ Hk.T + Rk
        K = jnp.linalg.solve(S, Hk @ P).T
        e = yk - Hk @ x
        A = eye - K @ Hk
        P_new = A @ P @ A.T + K @ Rk @ K.T           # Joseph form
        ll = -0.5 * (e @ jnp.linalg.solve(S, e) + jnp.linalg.slogdet(2 * jnp.pi * S)[1])
        return x + K @ e, 0.5 * (P_new + P_new.T), ll

    def step(carry, inp):
        x, P, ll = carry
        yk, Hk, Rk = inp
        xp, Pp = F @ x, F @ P @ F.T + Q
        xf, Pf, lk = update(xp, Pp, yk, Hk, Rk)
        return (xf, Pf, ll + lk), (xf, Pf, xp, Pp)

    x0, P0f, ll0 = update(m0, P0, y[0], H[0], R[0])
    (_, _, ll), (xf, Pf, xp, Pp) = jax.lax.scan(step, (x0, P0f, ll0), (y[1:], H[1:], R[1:]))
    cat = lambda a, b: jnp.concatenate([a[None], b])  # noqa: E731
    return Filtered(cat(x0, xf), cat(P0f, Pf), cat(m0, xp), cat(P0, Pp), ll)


@jax.jit
def rts_smoother(f: Filtered, F):
    """Rauch–Tung–Striebel smoother: (x_smooth (T, n), P_smooth (T, n, n)) from a `kalman_filter` result."""

    def step(carry, inp):
        xs, Ps = carry
        xf, Pf, xp_next, Pp_next = inp
        # G = P_f Fᵀ P_pred⁺. P_pred is singular when Q is (common-mode drift only, zero prior): the
        # pseudo-inverse must drop the round-off eigenvalues, hence the explicit relative cut-off.
        G = Pf @ F.T @ jnp.linalg.pinv(Pp_next, rtol=PINV_RTOL, hermitian=True)
        x = xf + G @ (xs - xp_next)
        P = Pf + G @ (Ps - Pp_next) @ G.T
        P = 0.5 * (P + P.T)
        return (x, P), (x, P)

    last = (f.x_filt[-1], f.P_filt[-1])
    inp = (f.x_filt[:-1], f.P_filt[:-1], f.x_pred[1:], f.P_pred[1:])
    _, (xs, Ps) = jax.lax.scan(step, last, inp, reverse=True)
    return jnp.concatenate([xs, last[0][None]]), jnp.concatenate([Ps, last[1][None]])


# ---------------------------------------------------------------------------------------------
# The gyro's bias model


def sensitivities(q, theta_deg):
    """(H_s, H_d): rows (…, 3) mapping b to the sum and the differential bias at θ (module docstring)."""
    s2, c2 = np.sin(2 * np.asarray(theta_deg) * DEG), np.cos(2 * np.asarray(theta_deg) * DEG)
    r = np.asarray(q.k_D_y) / np.asarray(q.k_D_x)
    h_s = np.stack(np.broadcast_arrays(c2, s2, c2 + r * s2), axis=-1)
    h_d = np.stack(np.broadcast_arrays(-c2, s2, c2 - r * s2), axis=-1)
    return h_s, h_d


def process_noise(b0: np.ndarray, q_common: float, q_independent: float, dt: float) -> np.ndarray:
    """Q = Δt (q_c² b₀ b₀ᵀ + q_i² I) for the three bias products (module docstring)."""
    b0 = np.asarray(b0, np.float64)
    return dt * (q_common**2 * np.outer(b0, b0) + q_independent**2 * np.eye(3))


def sum_diff_correlation(h_s, h_d, Q) -> float:
    """ρ_sd: the correlation of sum and differential bias drift under Q; ρ_sd² is the removable fraction."""
    a, b, c = h_s @ Q @ h_d, h_s @ Q @ h_s, h_d @ Q @ h_d
    return float(a / np.sqrt(b * c)) if b > 0 and c > 0 else 0.0


def block_means(t, cols: dict, block_s: float):
    """Means of each column over consecutive blocks of `block_s` seconds (the last partial block dropped)."""
    t = np.asarray(t, np.float64)
    idx = np.floor((t - t[0]) / block_s + 1e-9).astype(np.int64)
    nb = int(idx[-1])                  # blocks 0 … nb−1 are complete
    keep = idx < nb
    if nb < 2:
        raise ValueError(f"the record is shorter than two {block_s:g} s blocks")
    counts = np.bincount(idx[keep], minlength=nb).astype(np.float64)
    out = {k: np.bincount(idx[keep], weights=np.asarray(v, np.float64)[keep], minlength=nb) / counts
           for k, v in cols.items()}
    return out, counts


class Tuning(NamedTuple):
    """Filter tuning. ``r_sum``: per-sample variance of z_x + z_y [output²]; ``q_common`` [1/√s],
    ``q_independent`` [output/√s]: drift densities; ``beta_sd`` [output/°C]: prior σ of the linear
    temperature coefficients (0: not estimated); ``p0_sd`` [output]: prior σ of b at the start."""

    r_sum: float
    q_common: float
    q_independent: float
    beta_sd: float = 0.0
    p0_sd: float = 0.0


def estimate(device, time_s, theta_deg, temperature_c, z_x, z_y, tuning: Tuning, block_s: float = 1.0) -> dict:
    """Replay a record through the filter and the smoother; the corrected differential channel.

    `device`: a `gyroid.fitted.FittedDevice`. Returns per-block arrays (time, inputs, states and σ,
    rates [°/s]: uncorrected, filter-corrected (online), smoother-corrected (offline)) and the
    observability figures.
    """
    from .model import biases, scale_factors

    blk, counts = block_means(time_s, {"time_s": time_s, "theta_deg": theta_deg, "temperature_c": temperature_c,
                                       "z_x": z_x, "z_y": z_y}, block_s)
    T, th = blk["temperature_c"], blk["theta_deg"]
    q = device.products(T)
    mk_x, mk_y = (np.asarray(v) for v in scale_factors(q, th))
    b_x, b_y = (np.asarray(v) for v in biases(q, th))
    mk_sum = mk_x + mk_y
    rate_raw = (blk["z_y"] - blk["z_x"] - (b_y - b_x)) / mk_sum           # model-compensated, uncorrected
    y_sum = blk["z_x"] + blk["z_y"] - (b_x + b_y) - (mk_y - mk_x) * rate_raw

    h_s, h_d = sensitivities(q, th)
    t_ref = device.temperature_model.t_ref_c
    n = 6 if tuning.beta_sd > 0 else 3
    H = h_s if n == 3 else np.concatenate([h_s, h_s * (T - t_ref)[:, None]], axis=1)
    Hd = h_d if n == 3 else np.concatenate([h_d, h_d * (T - t_ref)[:, None]], axis=1)
    q_ref = device.products(float(np.mean(T)))
    b0 = np.array([q_ref.D_x_d_xx, q_ref.D_y_d_yy, q_ref.D_x_d_xy], dtype=np.float64)
    Q3 = process_noise(b0, tuning.q_common, tuning.q_independent, block_s)
    Q = np.zeros((n, n))
    Q[:3, :3] = Q3
    P0 = np.zeros((n, n))
    P0[:3, :3] = tuning.p0_sd**2 * np.eye(3)
    if n == 6:
        P0[3:, 3:] = tuning.beta_sd**2 * np.eye(3)
    R = (tuning.r_sum / counts)[:, None, None]
    f = kalman_filter(jnp.asarray(y_sum[:, None]), jnp.asarray(H[:, None, :]), jnp.asarray(R), jnp.eye(n),
                      jnp.asarray(Q), jnp.zeros(n), jnp.asarray(P0))
    xs, Ps = rts_smoother(f, jnp.eye(n))
    xf, Pf, xs, Ps = (np.asarray(v) for v in (f.x_filt, f.P_filt, xs, Ps))
    xp, Pp = np.asarray(f.x_pred), np.asarray(f.P_pred)
    innovation = (y_sum - np.einsum("kn,kn->k", H, xp)) / np.sqrt(np.einsum("kn,knm,km->k", H, Pp, H) + R[:, 0, 0])
    corr_f = np.einsum("kn,kn->k", Hd, xf)
    corr_s = np.einsum("kn,kn->k", Hd, xs)
    sd_f = np.sqrt(np.maximum(np.einsum("kn,knm,km->k", Hd, Pf, Hd), 0))
    sd_s = np.sqrt(np.maximum(np.einsum("kn,knm,km->k", Hd, Ps, Hd), 0))
    k_mid = len(T) // 2
    return {
        "time_s": blk["time_s"], "theta_deg": th, "temperature_c": T, "samples": counts,
        "sum_residual": y_sum, "x_filt": xf, "x_smooth": xs, "normalized_innovation": innovation,
        "x_filt_sd": np.sqrt(np.maximum(np.diagonal(Pf, axis1=1, axis2=2), 0)),
        "rate_uncorrected_dps": rate_raw,
        "rate_filter_dps": rate_raw - corr_f / mk_sum, "rate_smoother_dps": rate_raw - corr_s / mk_sum,
        "correction_filter_dps": corr_f / mk_sum, "correction_filter_sd_dps": sd_f / mk_sum,
        "correction_smoother_dps": corr_s / mk_sum, "correction_smoother_sd_dps": sd_s / mk_sum,
        "log_likelihood": float(f.log_likelihood),
        "rho_sum_diff": sum_diff_correlation(h_s[k_mid], h_d[k_mid], Q3),
        "state_names": ["dDx_dxx", "dDy_dyy", "dDx_dxy"] + (["beta_Dx_dxx", "beta_Dy_dyy", "beta_Dx_dxy"] if n == 6 else []),
    }


def tuning_from_noise(noise_doc: dict, mk_sum: float, common_fraction: float, b0, h_s) -> tuple[float, float, float]:
    """(r_sum, q_common, q_independent) from a `gyroid noise` result (noise.json) of the sum channel.

    The X + Y channel in rate units is (z_x + z_y)/(MK_x + MK_y): its ARW N gives the per-sample
    variance r = (N·(MK_x + MK_y))²·fs, its RRW K (the +½ line, else the power-law fit) the drift rate
    of the sum bias, K²(MK_x + MK_y)² [output²/s], split into a common-mode share `common_fraction` and
    an independent share.
    """
    ch = noise_doc["channels"]["X+Y"]
    fs = float(noise_doc["record"]["sample_rate_hz"])
    n = ch.get("arw_dps_per_sqrt_hz")
    if n is None:
        n = ch["sigma_dps"] / np.sqrt(fs)
    r = (n * mk_sum) ** 2 * fs
    k = ch.get("rrw_dps_per_sqrt_s")
    if k is None:                    # no clean +1/2 slope region: the power-law fit of the whole curve
        k = (ch.get("power_law_fit") or {}).get("rrw_dps_per_sqrt_s") or 0.0
    rate = (k * mk_sum) ** 2
    hb = float(h_s @ np.asarray(b0))
    q_c = np.sqrt(common_fraction * rate) / abs(hb) if hb else 0.0
    q_i = np.sqrt((1 - common_fraction) * rate / float(h_s @ h_s))
    return r, float(q_c), float(q_i)


def replay(device, log, q_common=None, q_independent=None, noise_doc=None, common_fraction: float = 1.0,
           beta_sd: float = 0.0, p0_sd: float = 0.0, block_s: float = 1.0, latitude_deg=None,
           source: str = "<log>", noise_source: str = "noise.json") -> dict:
    """Replay a record (`gyroid.log.Log`) through filter and smoother, and check the filter's claims.

    Tuning: the measurement noise from the fit's `ChannelNoise` (or the X+Y ARW of `noise_doc`, a
    `gyroid noise` result), the drift from `q_common` [1/√s] and `q_independent` [output/√s] or from the
    X+Y rate random walk of `noise_doc`. A tuning with no drift and no prior uncertainty makes the filter
    a no-op and is refused (`OptionError`).

    Checks, reported under ``checks`` (and as ``warnings``):
    - the normalized innovations ν_k (the sum-channel residual over its predicted σ) must have mean
      square 1 within 4√(2/n): otherwise the drift model is rejected by the data;
    - the record's table rate plus the Earth rate is the truth, so the claimed removable fraction ρ_sd²
      is checked against what the correction did: when the filter does not reduce the rate error, the
      common-mode assumption behind ρ_sd is rejected and the removable fraction is reported as unsupported.
    """
    from .constants import earth_rate_dps
    from .errors import InputError, OptionError
    from .fitted import as_device
    from .model import scale_factors, theta_mk_deg

    device = as_device(device)
    T_mean, th0 = float(np.mean(log["temperature_c"])), float(log["theta_deg"][0])
    q_mean = device.products(T_mean)
    mk_x, mk_y = (float(v) for v in scale_factors(q_mean, th0))
    if min(mk_x, mk_y) <= 0:
        raise InputError(*log.where(0), f"theta = {th0:g} deg leaves a channel without rate sensitivity; "
                                        "the differential mode needs 0 < theta < 45 deg")
    h_s, _ = sensitivities(q_mean, th0)
    b0 = np.array([q_mean.D_x_d_xx, q_mean.D_y_d_yy, q_mean.D_x_d_xy])
    r_sum = device.channel_noise().sum_variance()
    q_c, q_i, tuned_by = q_common, q_independent, "given drift densities"
    if noise_doc is not None:
        try:
            r_sum, qc_n, qi_n = tuning_from_noise(noise_doc, mk_x + mk_y, common_fraction, b0, h_s)
        except (ValueError, KeyError, TypeError) as err:
            raise InputError(noise_source, None, f"incomplete gyroid noise.json ({err})") from None
        if q_c is None and q_i is None and qc_n == 0 and qi_n == 0:
            raise InputError(noise_source, None, "its X+Y channel shows no rate random walk (white noise only): "
                             "a filter tuned to zero drift would do nothing; give the drift densities q_common / q_independent")
        q_c = qc_n if q_c is None else q_c
        q_i = qi_n if q_i is None else q_i
        tuned_by = f"{noise_source} (X+Y ARW and RRW, common fraction {common_fraction:g})"
    if q_c is None and q_i is None:
        raise OptionError("q_common", "no drift model: give q_common and/or q_independent, or a noise.json with a "
                                      "rate random walk of X+Y")
    for name, v in (("q_common", q_c), ("q_independent", q_i), ("beta_sd", beta_sd), ("p0_sd", p0_sd)):
        if v is not None and not (np.isfinite(v) and 0 <= v < 1e6):
            raise OptionError(name, f"{v:g} is not a usable drift density (finite, 0 <= q < 1e6)")
    if not (q_c or q_i or beta_sd or p0_sd):
        raise OptionError("q_common", "zero drift and zero prior uncertainty make the filter a no-op: "
                                      "it would return the fitted model unchanged")
    tun = Tuning(r_sum, q_c or 0.0, q_i or 0.0, beta_sd, p0_sd)
    try:
        res = estimate(device, log["time_s"], log["theta_deg"], log["temperature_c"], log["z_x"], log["z_y"], tun,
                       block_s)
    except ValueError as err:
        raise InputError(source, None, str(err)) from None
    omega_e = device.earth_rate_dps if latitude_deg is None else earth_rate_dps(latitude_deg)
    blk, _ = block_means(log["time_s"], {"r": log["table_rate_dps"]}, block_s)
    truth = blk["r"] + omega_e
    errs = {k: float(np.sqrt(np.mean((res[f"rate_{k}_dps"] - truth) ** 2))) for k in ("uncorrected", "filter", "smoother")}
    nu = res["normalized_innovation"]
    n = len(nu)
    ms, band = float(np.mean(nu**2)), 4.0 * math.sqrt(2.0 / n)
    th_mk = float(theta_mk_deg(q_mean))
    warnings, notes = [], []
    if abs(th0 - th_mk) > 0.5:
        notes.append(f"theta = {th0:g} deg is {th0 - th_mk:+.2f} deg from theta_MK = {th_mk:.3f} deg: the sum "
                        "channel carries rate leakage (MK_y - MK_x) Omega, removed with the differential estimate")
    innov_ok = abs(ms - 1.0) <= band
    if not innov_ok:
        warnings.append(f"the drift model is rejected by the innovations: mean square of the normalized "
                        f"innovations {ms:.3g}, expected 1 +- {band:.2g}; retune the drift densities q_common, q_independent")
    claim = res["rho_sum_diff"] ** 2
    supported = errs["filter"] < errs["uncorrected"]
    if not supported:
        warnings.append(f"the common-mode assumption is rejected by the data: the correction did not reduce the "
                        f"rate error (RMS {errs['uncorrected']:.4g} -> {errs['filter']:.4g} deg/s), so the claimed "
                        f"removable fraction {claim:.3f} is not supported")
    res.update(
        tuning=tun, tuned_by=tuned_by, truth_dps=truth, table_rate_dps=blk["r"], rate_error_rms_dps=errs,
        warnings=warnings, notes=notes, theta_mk_deg=th_mk, theta_record_deg=th0, temperature_c_mean=T_mean, block_s=block_s,
        n_samples=len(log), model=device.source, log=source,
        checks={"innovations": {"mean_square": ms, "expected": 1.0, "tolerance": band, "n": n,
                                "result": "pass" if innov_ok else "fail"},
                "removable_fraction": {"claimed": claim, "supported_by_rate_error": bool(supported),
                                       "result": "pass" if supported else "fail"}})
    return res

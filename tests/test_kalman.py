"""Kalman filter / RTS smoother against batch least squares; the gyro bias model against the model."""

import math

import numpy as np
import pytest

from gyroid import kalman as K
from gyroid import model


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.fixture(scope="module")
def system():
    rng = np.random.default_rng(42)
    T, n, m = 30, 3, 2
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    Q, P0 = _spd(rng, n, 0.05), _spd(rng, n, 0.5)
    m0 = rng.standard_normal(n)
    H = rng.standard_normal((T, m, n))
    R = np.stack([_spd(rng, m, 0.2) for _ in range(T)])
    x = m0 + np.linalg.cholesky(P0) @ rng.standard_normal(n)
    ys = []
    for k in range(T):
        if k:
            x = F @ x + np.linalg.cholesky(Q) @ rng.standard_normal(n)
        ys.append(H[k] @ x + np.linalg.cholesky(R[k]) @ rng.standard_normal(m))
    return dict(y=np.array(ys), H=H, R=R, F=F, Q=Q, m0=m0, P0=P0)


def _batch(s, upto):
    """Posterior of the stacked states x_0..x_{upto−1} by weighted least squares (information form)."""
    n = len(s["m0"])
    N = upto * n
    info, rhs = np.zeros((N, N)), np.zeros(N)

    def add(rows, target, cov):      # residual rows @ X − target with covariance cov
        W = np.linalg.inv(cov)
        info[:] += rows.T @ W @ rows
        rhs[:] += rows.T @ W @ target

    A = np.zeros((n, N)); A[:, :n] = np.eye(n)
    add(A, s["m0"], s["P0"])
    for k in range(1, upto):
        A = np.zeros((n, N)); A[:, k * n:(k + 1) * n] = np.eye(n); A[:, (k - 1) * n:k * n] = -s["F"]
        add(A, np.zeros(n), s["Q"])
    for k in range(upto):
        A = np.zeros((s["H"].shape[1], N)); A[:, k * n:(k + 1) * n] = s["H"][k]
        add(A, s["y"][k], s["R"][k])
    cov = np.linalg.inv(info)
    return (cov @ rhs).reshape(upto, n), cov


def test_filter_and_smoother_equal_batch_least_squares(system):
    s = system
    f = K.kalman_filter(s["y"], s["H"], s["R"], s["F"], s["Q"], s["m0"], s["P0"])
    xs, Ps = (np.asarray(v) for v in K.rts_smoother(f, s["F"]))
    T, n = s["y"].shape[0], len(s["m0"])
    mean, cov = _batch(s, T)
    np.testing.assert_allclose(xs, mean, rtol=1e-8, atol=1e-10)
    for k in range(T):
        np.testing.assert_allclose(Ps[k], cov[k * n:(k + 1) * n, k * n:(k + 1) * n], rtol=1e-8, atol=1e-12)
    for upto in (1, 2, 7, 19, T):            # filtered state at k = batch posterior with data 0..k, last block
        mean, cov = _batch(s, upto)
        np.testing.assert_allclose(np.asarray(f.x_filt[upto - 1]), mean[-1], rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(np.asarray(f.P_filt[upto - 1]), cov[-n:, -n:], rtol=1e-8, atol=1e-12)


def test_log_likelihood_equals_the_marginal_gaussian(system):
    from scipy.stats import multivariate_normal

    s = system
    T, m = s["y"].shape
    n = len(s["m0"])
    # x_k = F^k x_0 + Σ_{j≤k} F^{k−j} w_j: stacked y = G [x_0; w_1..] + v
    G = np.zeros((T * m, T * n))
    Fp = [np.linalg.matrix_power(s["F"], p) for p in range(T)]
    for k in range(T):
        for j in range(k + 1):
            G[k * m:(k + 1) * m, j * n:(j + 1) * n] = s["H"][k] @ Fp[k - j]
    Sig = np.zeros((T * n, T * n)); Sig[:n, :n] = s["P0"]
    for j in range(1, T):
        Sig[j * n:(j + 1) * n, j * n:(j + 1) * n] = s["Q"]
    Rb = np.zeros((T * m, T * m))
    for k in range(T):
        Rb[k * m:(k + 1) * m, k * m:(k + 1) * m] = s["R"][k]
    mean = np.concatenate([s["H"][k] @ Fp[k] @ s["m0"] for k in range(T)])
    ll = multivariate_normal(mean, G @ Sig @ G.T + Rb).logpdf(s["y"].ravel())
    f = K.kalman_filter(s["y"], s["H"], s["R"], s["F"], s["Q"], s["m0"], s["P0"])
    assert float(f.log_likelihood) == pytest.approx(ll, rel=1e-10)


def test_sensitivities_reproduce_the_bias_equations(true_products):
    """H_s·b and H_d·b with b = the bias products are B_x + B_y and B_y − B_x (seed eqs. 13, 15, 16)."""
    q = model.Products(**true_products)
    b = np.array([q.D_x_d_xx, q.D_y_d_yy, q.D_x_d_xy])
    for th in (-10.0, 0.0, 12.5, 30.0, 44.0, 100.0):
        h_s, h_d = K.sensitivities(q, th)
        b_x, b_y = (float(v) for v in model.biases(q, th))
        assert h_s @ b == pytest.approx(b_x + b_y, rel=1e-12)
        assert h_d @ b == pytest.approx(b_y - b_x, rel=1e-12)
    h_s, h_d = K.sensitivities(q, float(model.theta_mk_deg(q)))
    assert h_s @ b == pytest.approx(float(model.sum_at_mk(q)), rel=1e-12)
    assert h_d @ b == pytest.approx(float(model.differential_bias_at_mk(q)), rel=1e-12)
    assert h_d[2] == pytest.approx(0.0, abs=1e-15)      # eq. 15: no d_xy in the differential bias at θ_MK


def test_observability_correlation_closed_forms(true_products):
    q = model.Products(**true_products)
    h_s, h_d = K.sensitivities(q, float(model.theta_mk_deg(q)))
    b0 = np.array([q.D_x_d_xx, q.D_y_d_yy, q.D_x_d_xy])
    assert abs(K.sum_diff_correlation(h_s, h_d, K.process_noise(b0, 1e-4, 0.0, 1.0))) == pytest.approx(1.0, abs=1e-12)
    # independent, equal drift of the products: ρ = (D_x² − D_y²) / (s √(D_x² + 5 D_y²)), D ∝ k_D
    dx, dy = q.k_D_x, q.k_D_y
    want = (dx**2 - dy**2) / (math.hypot(dx, dy) * math.sqrt(dx**2 + 5 * dy**2))
    assert K.sum_diff_correlation(h_s, h_d, K.process_noise(b0, 0.0, 1e-3, 1.0)) == pytest.approx(want, rel=1e-12)


def _drift_record(dev, seed, duration=1800.0, **kw):
    from data_synth.thermal import drifting_log
    from data_synth.turntable import theta_mk_deg

    return drifting_log(dev, round(theta_mk_deg(dev.params), 3), duration, 10.0, seed=seed, **kw)


def test_common_drift_is_removed_and_the_uncertainty_is_honest(paper_device):
    """With the true device and tuning: the correction removes the common-mode drift, z-scores ≈ 1."""
    from data_synth.turntable import EARTH_RATE_DPS, noise_output_units
    from gyroid.fitted import constant_device

    dev = paper_device
    fd = constant_device(dev.params)
    sx, sy = noise_output_units(dev)
    r_sum = sx * sx + sy * sy + 2 * dev.noise["rho"] * sx * sy
    z2, red = [], []
    for seed in range(6):
        c = _drift_record(dev, seed, q_common=2e-5)
        out = K.estimate(fd, c["time_s"], c["theta_deg"], c["temperature_c"], c["z_x"], c["z_y"],
                         K.Tuning(r_sum, 2e-5, 0.0), block_s=1.0)
        blk, _ = K.block_means(c["time_s"], {"nx": c["z_x"] - c["clean_z_x"], "ny": c["z_y"] - c["clean_z_y"]}, 1.0)
        mk_sum = float(model.mk_d(fd.products(25.0)))     # MK_x + MK_y = MK_d at θ_MK (eq. 15)
        white = (blk["ny"] - blk["nx"]) / mk_sum
        bias = out["rate_uncorrected_dps"] - EARTH_RATE_DPS * math.sin(math.radians(50.45)) - white
        resid = bias - out["correction_filter_dps"]
        z2.append(np.mean((resid[100:] / out["correction_filter_sd_dps"][100:]) ** 2))
        red.append(np.sqrt(np.mean(bias**2) / np.mean(resid**2)))
    assert np.median(red) > 5.0
    assert 0.6 < math.sqrt(np.mean(z2)) < 1.5


def test_kalman_cli(tmp_path, paper_device, paper_fit_dir, capsys):
    import json

    from gyroid.cli import main

    from .conftest import write_log

    c = _drift_record(paper_device, 5, duration=600.0, q_common=2e-5)
    log = write_log(tmp_path / "drift.csv", {k: v for k, v in c.items() if not k.startswith(("true", "clean"))})
    out = tmp_path / "kf"
    assert main(["kalman", str(log), "--model", str(paper_fit_dir), "--out", str(out), "--q-common", "2e-5",
                 "--quiet"]) == 0
    doc = json.loads((out / "kalman.json").read_text())
    assert doc["observability"]["rho_sum_diff"] == pytest.approx(-1.0, abs=1e-9)
    e = doc["rate_error_rms_dps"]
    assert e["smoother"] < e["uncorrected"] and e["filter"] < e["uncorrected"]
    assert {f.name for f in out.iterdir()} == {"kalman.csv", "kalman.json", "kalman.png"}
    assert "rho_sum_diff" in capsys.readouterr().out
    # tuning from a noise analysis of a static record of the same device
    static = write_log(tmp_path / "static.csv", {k: v for k, v in _drift_record(paper_device, 6, duration=3600.0,
                       q_common=2e-5).items() if not k.startswith(("true", "clean"))})
    assert main(["noise", str(static), "--model", str(paper_fit_dir), "--out", str(tmp_path / "nz"), "--quiet",
                 "--no-plots"]) == 0
    nz = json.loads((tmp_path / "nz" / "noise.json").read_text())
    mk = nz["record"]["scale_factors_per_dps"]
    assert mk["x"] == pytest.approx(mk["y"], rel=1e-3)        # at θ_MK from the fitted model
    assert main(["kalman", str(log), "--model", str(paper_fit_dir), "--out", str(tmp_path / "kf2"), "--noise",
                 str(tmp_path / "nz" / "noise.json"), "--quiet", "--no-plots"]) == 0
    tuned = json.loads((tmp_path / "kf2" / "kalman.json").read_text())["tuning"]
    assert tuned["q_common"] == pytest.approx(2e-5, rel=0.3)
    # no drift model at all: a one-line error, exit 2
    code = main(["kalman", str(log), "--model", str(paper_fit_dir), "--out", str(tmp_path / "kf3")])
    err = capsys.readouterr().err
    assert code == 2 and "no drift model" in err and len(err.strip().splitlines()) == 1


def test_rank_deficient_drift_equals_the_scalar_problem(true_products):
    """Common-mode drift only (Q = q² b₀b₀ᵀ, zero prior): the 3-state filter/smoother equal the 1-state ε model."""
    q = model.Products(**true_products)
    b0 = np.array([q.D_x_d_xx, q.D_y_d_yy, q.D_x_d_xy])
    h_s, h_d = K.sensitivities(q, float(model.theta_mk_deg(q)))
    rng = np.random.default_rng(7)
    T, qc, r = 3000, 2e-5, 1e-6
    eps = np.cumsum(rng.standard_normal(T)) * qc
    y = (h_s @ b0) * eps + np.sqrt(r) * rng.standard_normal(T)
    R = np.full((T, 1, 1), r)
    f3 = K.kalman_filter(y[:, None], np.tile(h_s, (T, 1, 1)), R, np.eye(3), K.process_noise(b0, qc, 0.0, 1.0),
                         np.zeros(3), np.zeros((3, 3)))
    s3, _ = K.rts_smoother(f3, np.eye(3))
    # scalar: ε_0 = 0 (zero prior, as b_0 = 0 above), ε_k = ε_{k−1} + w, w ~ N(0, qc²); y = (H_s b0) ε + v
    f1 = K.kalman_filter(y[:, None], np.full((T, 1, 1), h_s @ b0), R, np.eye(1), np.eye(1) * qc**2,
                         np.zeros(1), np.zeros((1, 1)))
    s1, _ = K.rts_smoother(f1, np.eye(1))
    np.testing.assert_allclose(np.asarray(f3.x_filt) @ h_d, np.asarray(f1.x_filt[:, 0]) * (h_d @ b0), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(np.asarray(s3) @ h_d, np.asarray(s1[:, 0]) * (h_d @ b0), rtol=1e-6, atol=1e-12)

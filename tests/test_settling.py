"""The control-loop transient: its shapes in closed form, its measurement from the samples, and fits that
model it (transients longer than half a plateau can clear). Truth: brute-force sums, the second-order
step response in closed form, and the independent generator of `data_synth.realistic`."""

import math

import numpy as np
import pytest

from data_synth.realistic import TRUTH_PAPER, Noise, Settling, derived, products, turntable_log
from gyroid import fit
from gyroid.log import Log
from gyroid.reduction import plateaus
from gyroid.settling import mode_propagator, mode_ramp_map, mode_shapes, mode_window_means


@pytest.mark.parametrize("w2", [2.0, -0.3, 0.0])
def test_mode_closed_forms_match_brute_force_sums(w2):
    """Window means are geometric sums; the propagator shifts a transient by g exactly (cos/cosh addition)."""
    tau, dt, o, n, g = 0.8, 0.01, 0.5, 300, 0.7
    x = o + np.arange(n) * dt
    if w2 > 0:
        w = math.sqrt(w2)
        brute = np.stack([np.exp(-x / tau) * np.cos(w * x), np.exp(-x / tau) * np.sin(w * x) / w], axis=1)
    elif w2 < 0:
        k = math.sqrt(-w2)
        brute = np.stack([np.exp(-x / tau) * np.cosh(k * x), np.exp(-x / tau) * np.sinh(k * x) / k], axis=1)
    else:
        brute = np.stack([np.exp(-x / tau), x * np.exp(-x / tau)], axis=1)
    assert np.allclose(mode_shapes(x, tau, w2, 2), brute, rtol=1e-12, atol=1e-15)
    assert np.allclose(mode_window_means(o, n, dt, tau, w2, 2), brute.mean(axis=0), rtol=1e-10)
    v = np.array([0.3, -1.2])
    assert np.allclose(mode_shapes(x + g, tau, w2, 2) @ v, mode_shapes(x, tau, w2, 2) @ (mode_propagator(g, tau, w2, 2) @ v),
                       atol=1e-14)
    assert mode_window_means(o, n, dt, tau, 0.0, 1)[0] == pytest.approx(np.exp(-x / tau).mean(), rel=1e-12)


@pytest.mark.parametrize("order, zeta, tau", [(1, 1.0, 0.7), (2, 0.3, 0.5), (2, 0.7, 0.2), (2, 1.6, 0.4)])
def test_the_ramp_response_is_the_step_responses_integral(order, zeta, tau):
    """A loop's response to a unit ramp, simulated by `scipy.signal.lsim` (first order 1/(τs + 1); second order
    ω_n²/(s² + 2ζω_n s + ω_n²), ω_n = 1/(ζτ): ringing, damped, overdamped), is x + q₁ − q·u(x) with q =
    −`mode_ramp_map` a, a the step response's shape coefficients (1 − a·u): the output lags by τ, or by 2ζ/ω_n."""
    from scipy import signal

    x = np.linspace(0.0, 12.0, 24001)
    if order == 1:
        loop, w2, delay = signal.lti([1.0], [tau, 1.0]), 0.0, tau
    else:
        wn = 1.0 / (zeta * tau)
        loop, w2, delay = signal.lti([wn**2], [1.0, 2 * zeta * wn, wn**2]), wn**2 * (1 - zeta**2), 2 * zeta / wn
    u = mode_shapes(x, tau, w2, order)[:, :order]
    a = np.linalg.lstsq(u, 1.0 - signal.step(loop, T=x)[1], rcond=None)[0]
    q = -mode_ramp_map(tau, w2, order)[:order, :order] @ a
    ramp = signal.lsim(loop, x, x)[1]
    assert np.max(np.abs(ramp - (x + q[0] - u @ q))) < 1e-9
    assert -q[0] == pytest.approx(delay, rel=1e-9)


def test_second_order_transient_is_measured_from_the_kept_samples():
    """A second-order loop 1/(s²/ω_n² + 2ζs/ω_n + 1) leaves 1 − h(t) = e^{−ζω_n t}(cos ω_d t + ζω_n sin(ω_d t)/ω_d)
    of each step: τ = 1/(ζω_n), w² = ω_d², α = 1, β = ζω_n. Noise-free, the variable projection recovers them."""
    zeta, tau = 0.7, 1.0
    wn = 1 / (zeta * tau)
    log = Log.from_columns(turntable_log(seed=3, sample_rate_hz=100.0, settling=Settling(tau, order=2, zeta=zeta),
                                         noise=Noise(sigma_x=1e-8, sigma_y=1e-8)), "o2.csv")
    pl = plateaus(log)
    tr = pl.transient
    assert pl.transient_modelled and tr.order == (2, 2)
    for c in (0, 1):
        assert tr.tau_s[c] == pytest.approx(tau, rel=1e-4)
        assert tr.omega2[c] == pytest.approx(wn**2 * (1 - zeta**2), rel=1e-4)
        assert tr.amplitude[c] == pytest.approx(1.0, rel=1e-3)
        assert tr.amplitude2[c] == pytest.approx(zeta * wn, rel=1e-3)


@pytest.mark.parametrize("kw", [{"settling": Settling(1.0, order=2)},
                                pytest.param({"settling": Settling(1.0), "trim_s": 2.0}, marks=pytest.mark.slow)],
                         ids=["second order", "first order, trimmed 2 s"])
def test_a_transient_longer_than_half_a_plateau_is_fitted_honestly(kw):
    """τ = 1 s against 6 s plateaus: dropping cannot clear it, subtracting the profile's estimate left k·D 14σ
    off. Modelled in the fit over whole plateaus, every product and angle is within 3.5σ on two seeds.
    The transient costs precision, mostly in k·D, whose pattern the steps share (measured against a fit of
    the same plan without the transient: k·D 1.9–3.7×, the other products 1.0–1.3×, more than half of it
    the propagated uncertainty of the shape); the bounds here are 5× and 1.5×."""
    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    for seed in (21, 22):
        res = fit(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0, **kw), "s.csv"), latitude_deg=50.45)
        assert res.plateaus.transient_modelled and set(res.transient) == {"x", "y"}
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        est = {**dict(zip(res.products._fields, res.products)), **res.derived}
        se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
        z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
        assert {"k_D_x", "theta_mk_deg", "theta_b_deg"} <= set(z)
        assert max(abs(v) for v in z.values()) < 3.5, z
    ideal = fit(Log.from_columns(turntable_log(seed=22, sample_rate_hz=100.0), "s.csv"), latitude_deg=50.45)
    ratio = np.array(res.product_stderr) / np.array(ideal.product_stderr)
    assert np.all(ratio[:2] < 5.0) and np.all(ratio[2:] < 1.5), ratio
    doc = res.to_document()
    assert doc["settling"]["modelled"] and doc["settling"]["model"]["x"]["order"] in (1, 2)


@pytest.mark.parametrize("tau, ring_hz, modelled", [(0.1, 5.06, False), (1.0, 0.5, True)],
                         ids=["5 Hz loop, zeta 0.3, dropped", "0.5 Hz ringing, tau 1 s, modelled"])
def test_a_ringing_loop_is_sized_by_its_own_shape(tau, ring_hz, modelled):
    """A lightly damped loop's pooled profile is no single decay: fitted as one, a ζ = 0.3, 5 Hz loop was taken for
    τ = 0.026 s and too little dropped (mk_d 5.8–6.3σ off, no check failing), and a 0.5 Hz ringing (τ 1 s) for
    τ = 0.19–0.24 s, 3 s of 6 s plateaus dropped with 5 % of every step left in, which the noise model took up
    (errors 5 000x, no check failing). The first-order shape is now tested (`Transient.first_order_rejected`),
    the shape refined from the samples (order 2: τ and w² = ω_d² come back), and the drop sized by its
    envelope, or, where half a plateau cannot clear it, the transient modelled. Truth: the generator's
    second-order filter ω_n²/(s² + 2ζω_n s + ω_n²), τ = 1/(ζω_n), ω_d = 2π·ring_hz."""
    wd = 2 * math.pi * ring_hz
    zeta = 1.0 / math.sqrt(1.0 + (wd * tau) ** 2)
    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    ideal = fit(Log.from_columns(turntable_log(seed=22, sample_rate_hz=100.0), "s.csv"), latitude_deg=50.45)
    for seed in (21, 22):
        res = fit(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0,
                                                 settling=Settling(tau, order=2, zeta=zeta)), "s.csv"), latitude_deg=50.45)
        tr = res.plateaus.transient
        assert res.plateaus.transient_modelled == modelled
        assert tr.order == (2, 2) and np.allclose(tr.tau_s, tau, rtol=0.02), tr
        assert np.allclose(tr.omega2, wd**2, rtol=0.02), tr.omega2
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        est = {**dict(zip(res.products._fields, res.products)), **res.derived}
        se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
        z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
        assert max(abs(v) for v in z.values()) < 3.5, z
        ratio = np.array(res.product_stderr) / np.array(ideal.product_stderr)
        assert np.all(ratio < 5.0), ratio


@pytest.mark.slow       # 13 s
def test_two_files_whose_clocks_both_start_at_zero_chain_their_transients_apart(tmp_path):
    """Two logs of full sweeps with a 0.5 s loop (modelled), the second file's clock restarting at 0: the gap between
    the files is negative, and e^{+|g|/τ} times the break's 0 made the chain NaN (a traceback, exit 1, in a blind
    review). Each file's chain now starts free; the fit is honest."""
    from gyroid.io import csv_text, read_log

    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    paths = []
    for seed in (1, 2):
        cols = turntable_log(seed=seed, sample_rate_hz=50.0, settling=Settling(0.5))        # 480 s each
        paths.append(tmp_path / f"s{seed}.csv")
        paths[-1].write_text(csv_text(cols, "%.17g"))
    res = fit(read_log(paths), latitude_deg=50.45)
    assert res.plateaus.transient_modelled
    est = {**dict(zip(res.products._fields, res.products)), **res.derived}
    se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
    z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
    assert max(abs(v) for v in z.values()) < 3.5, z


@pytest.mark.parametrize("case", ["rows missing", "stamps rounded"])
def test_uneven_time_stamps_under_a_modelled_transient_are_fitted_honestly(case):
    """A modelled loop under the time stamps a DAQ writes. Rows missing: a 0.5 s ringing loop (ζ 0.3) at 50 Hz with 1 %
    of its rows dropped at random, the rest keeping their stamps. Stamps rounded: a 1 s first-order loop at 300 Hz
    stamped to 1 ms (3 and 4 ms steps). Taken as even at the median spacing, the samples put the shapes' window and
    block means off, and a plateau whose first row was lost had its set-point change a sample late: a review found
    such fits 4.5–14σ off with no check failing (rows missing; 6–67σ with µs stamps at 300 and 600 Hz), and 1 ms
    stamps read as 10 % of the rows missing (z 12 897). Now the shapes are taken on each plateau's own sample grid
    (`gyroid.settling.grid_lags`, `sample_spacing`), with the grid points a block lacks left out (`refine_blocks`) and
    the window means stored by the reduction (``Plateaus.transient_window``), and a change inside a hole starts the
    chain afresh (`gyroid.fitting.chain_joined`): honest, no check failing."""
    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    if case == "rows missing":
        cols = turntable_log(seed=5, sample_rate_hz=50.0, settling=Settling(0.5, order=2, zeta=0.3))
        keep = np.random.default_rng(6).random(len(cols["time_s"])) > 0.01
        cols = {k: v[keep] for k, v in cols.items()}
    else:
        cols = turntable_log(seed=5, sample_rate_hz=300.0, thetas_deg=np.arange(12) * 15.0, settling=Settling(1.0))
        cols["time_s"] = np.round(cols["time_s"], 3)
    res = fit(Log.from_columns(cols, "m.csv"), latitude_deg=50.45)
    assert res.plateaus.transient_modelled
    assert not [c.name for c in res.adequacy if c.result == "fail"]
    est = {**dict(zip(res.products._fields, res.products)), **res.derived}
    se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
    z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
    assert max(abs(v) for v in z.values()) < 3.5, z


@pytest.mark.slow       # 14 s
def test_a_loop_that_starts_from_rest_is_fitted_honestly():
    """The state the loop was in when the log began is not in the log: taken as settled, a 1 s loop started from
    zero output (`Settling(from_rest=True)`: a filter from zero state, as a simulator or a logger switched on with
    the gyro) left its first plateau's transient in the fit, D_x·d_xx 4.5–5.4σ off, `rate_sign` and
    `settling_model` failing. The chain's first state is now free (`gyroid.fitting.chain_starts`), pinned by the
    plateau's own coefficients; a settled start loses under 3 % of k·D's precision for it."""
    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    for seed in (21, 22):
        res = fit(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0,
                                                 settling=Settling(1.0, from_rest=True)), "s.csv"), latitude_deg=50.45)
        assert res.plateaus.transient_modelled
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        est = {**dict(zip(res.products._fields, res.products)), **res.derived}
        se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
        z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
        assert max(abs(v) for v in z.values()) < 3.5, z


def test_a_rate_table_that_accelerates_is_dropped_where_the_profile_is_quiet():
    """A rate table reversing 120 °/s at 100 °/s² (1.2 s, the logged rate the commanded one): the outputs ramp, then
    hold. No decay describes that; modelled by one, the fit was 219σ off (D_y·d_xy) with `settling_model` failing.
    Where neither one decay nor two fit the samples, the drop is where the pooled profile goes quiet
    (`settling.quiet_from`), with a quarter more: here 1.68 s."""
    truth = {**products(TRUTH_PAPER), **derived(TRUTH_PAPER)}
    for seed in (21, 22):
        res = fit(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0, accel_dps2=100.0), "s.csv"),
                  latitude_deg=50.45)
        assert not res.plateaus.transient_modelled and 1.2 < res.plateaus.settle_s < 3.0
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        est = {**dict(zip(res.products._fields, res.products)), **res.derived}
        se = {**dict(zip(res.products._fields, res.product_stderr)), **res.derived_stderr}
        z = {k: (est[k] - truth[k]) / se[k] for k in se if k in truth}
        assert max(abs(v) for v in z.values()) < 3.5, z


def test_a_long_transient_under_flicker_is_fitted_honestly():
    """A 6 s loop on 30 s plateaus at 10 Hz (modelled: half a plateau cannot clear it), 3e−5 white noise and a
    1/f flicker of 1.5e−5. The flicker inside a plateau moves the plateau's own transient coefficients 5.8× more
    than the white noise, and those moves are correlated with the neighbouring means (`gyroid.fitting.transient_joint`).
    Weighted as white they set the transient's size and k·D by their noise: z of 5–11 on five logs, and
    ``settling_model`` (which took the flicker's share of the scatter for a misfit) failed on all of them. Whitened
    jointly with the means, on 64 logs: z RMS 0.85–1.16 per product, 1 log beyond 3σ (3.9), no check failed.
    Here 4 logs: no check fails and every |z| < 3.5."""
    names = ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy")
    truth = np.array([products(TRUTH_PAPER)[k] for k in names])
    Z = []
    for seed in range(3100, 3104):
        cols = turntable_log(seed=seed, sample_rate_hz=10.0, dwell_s=30.0, settling=Settling(6.0),
                             noise=Noise(sigma_x=3e-5, sigma_y=3.2e-5, flicker_x=1.5e-5, flicker_y=1.5e-5))
        res = fit(Log.from_columns(cols, "flicker.csv"), latitude_deg=50.45)
        assert res.plateaus.transient_modelled
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        Z.append((np.array(res.products) - truth) / np.array(res.product_stderr))
    assert np.abs(np.array(Z)).max() < 3.5, Z


@pytest.mark.slow
def test_a_long_transient_under_flicker_on_many_plateaus_is_fitted_honestly():
    """The same loop and noise on 640 plateaus (320 angles × ±60 °/s), beyond the REML of every plateau mean: the
    within-plateau statistics stay out (a modelled transient), so every drift term is free in the block means'
    REML, on the design's span (`gyroid.drift.column_span`: the block means of ±Ω pairs nearly cancel the rate
    columns). Before, no drift was estimated (z up to 155, seven checks failing), and then the REML stopped at
    its start (a flicker of 2e−6 for 1.5e−5; z up to 10, five checks failing). Two logs, 20 s each: the flicker
    within 10 %, no check fails, every |z| < 3.5."""
    names = ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy", "D_x_d_xy", "D_y_d_xy")
    truth = np.array([products(TRUTH_PAPER)[k] for k in names])
    for seed in (5, 6):
        cols = turntable_log(seed=seed, sample_rate_hz=10.0, dwell_s=30.0, settling=Settling(6.0),
                             thetas_deg=np.linspace(0.0, 179.5, 320),
                             noise=Noise(sigma_x=3e-5, sigma_y=3.2e-5, flicker_x=1.5e-5, flicker_y=1.5e-5))
        res = fit(Log.from_columns(cols, "many.csv"), latitude_deg=50.45)
        assert len(res.plateaus) == 640 and res.plateaus.transient_modelled
        drift = res.noise["drift"]
        assert all(abs(drift[f"flicker_{c}"] / 1.5e-5 - 1.0) < 0.1 for c in "xy"), drift
        assert not [c.name for c in res.adequacy if c.result == "fail"]
        z = (np.array(res.products) - truth) / np.array(res.product_stderr)
        assert np.abs(z).max() < 3.5, z


def test_a_transient_shape_the_model_lacks_fails_settling_model():
    """A loop that answers each set-point change only after a dead time of 0.3 s, then as a first-order lag
    (τ = 1 s): no first- or second-order response has that shape. Built here with numpy from the noise-free
    staircase of the independent generator, then white noise added; the fit must fail settling_model."""
    cols = turntable_log(seed=5, sample_rate_hz=100.0, noise=Noise(sigma_x=0.0, sigma_y=0.0))
    rng = np.random.default_rng(5)
    r, delay = math.exp(-0.01 / 1.0), 30
    from scipy.signal import lfilter

    for key, sigma in (("z_x", 3e-4), ("z_y", 3.2e-4)):
        u = np.concatenate([np.full(delay + 1, cols[key][0]), cols[key][:-delay - 1]])     # dead time, ZOH
        y = lfilter([1 - r], [1, -r], u - u[0]) + u[0]        # y_k = r y_{k−1} + (1 − r) u_{k−1}, settled start
        cols[key] = y + sigma * rng.standard_normal(len(y))
    res = fit(Log.from_columns(cols, "delay.csv"), latitude_deg=50.45)
    check = {c.name: c for c in res.adequacy}["settling_model"]
    assert check.result == "fail" and "plateaus of at least" in check.advice


def test_a_second_order_shape_covariance_matches_its_scatter_over_noise_replicates():
    """`refine`'s Cov(log τ, w², β/α) against 12 independent logs of a ζ = 0.7, τ = 0.5 s loop: β/α is fitted at
    the estimated (τ, w²) and moves with them, so its correlations with them are strong (about −0.9 and
    +0.9 here). Treated as independent, they were reported as 0, and k·D_x's errors came out 1.4× too large."""
    from data_synth.realistic import Settling, turntable_log
    from gyroid.log import Log
    from gyroid.reduction import plateaus

    est, cov = [], []
    for seed in range(12):
        tr = plateaus(Log.from_columns(turntable_log(seed=seed, sample_rate_hz=100.0, settling=Settling(0.5, order=2)),
                                       "s.csv"), settle_s="auto").transient
        assert tr.order[0] == 2
        est.append([math.log(tr.tau_s[0]), tr.omega2[0], tr.coefficients(0)[1] / tr.amplitude[0]])
        cov.append(np.asarray(tr.mode_cov[0]))
    est, cov = np.array(est), np.mean(cov, axis=0)
    scatter = np.corrcoef(est.T)
    stated = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    n = len(est)
    for i, j in ((0, 2), (1, 2), (0, 1)):        # Fisher's z: atanh of a correlation of n draws has sd 1/√(n − 3)
        assert abs(stated[i, j]) > 0.5, (i, j)
        assert abs(np.arctanh(stated[i, j]) - np.arctanh(scatter[i, j])) < 3 / math.sqrt(n - 3), (i, j)
    ratio = est.var(axis=0, ddof=1) / np.diag(cov)
    assert np.all((ratio > 0.45) & (ratio < 2.3)), ratio


def test_a_temperature_ramp_alone_is_not_a_transient_and_a_real_one_on_it_still_is():
    """Chamber logs of the independent generator (two legs −40 … 85 °C at 2 °C/min, 10 s plateaus at 10 Hz,
    polynomial laws). Without a transient the detector must stay quiet: the line through each plateau's
    second half, extrapolated over its head, carries its slope's estimation error, which read as a transient
    on 3 of these 6 logs (τ ≈ 15 s, amplitude 10⁻⁶) before that error entered the profile's covariance.
    With a 0.3 s first-order loop it must still be found, at its τ."""
    from data_synth import chamber as ch
    from gyroid.io import Log

    laws = ch.polynomial_laws()
    prog = ch.ramp_programme(-40.0, 85.0, rate_c_per_min=2.0, legs=2, soak_ends_s=600.0)

    def transient(seed, settling=None):
        cols = ch.chamber_log(laws, prog, ch.Plan(dwell_s=10.0), lag_s=0.0, seed=seed, settling=settling)
        log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "ramp.csv")
        return plateaus(log, settle_s="auto").transient

    assert sum(transient(seed).detected for seed in range(3000, 3006)) == 0
    tr = transient(3000, Settling(0.3))
    assert tr.detected and tr.tau_s[0] == pytest.approx(0.3, rel=0.1) and tr.tau_s[1] == pytest.approx(0.3, rel=0.1)


def test_a_resonator_approaching_a_soak_is_not_a_transient():
    """A chamber log of soaks (−40, 0, 40 °C, 30 min each, 2 °C/min between) with the resonator 10 min behind
    the sensor: during a soak the sensor holds still while the outputs keep drifting as e^{−t/τ_th}. The
    detector took that for a transient (τ = 22 and 251 s on a 13-soak log, modelled with coefficients for
    each of its 2 700 plateaus); on a chamber log the line through each plateau's second half now takes it
    out, as on a ramp. A 0.3 s loop on the same log is still found."""
    from data_synth import chamber as ch
    from gyroid.io import Log

    laws = ch.knee_laws(2.0)
    prog = ch.soak_programme([-40.0, 0.0, 40.0], 1800.0, ramp_c_per_min=2.0)

    def transient(settling=None):
        cols = ch.chamber_log(laws, prog, ch.Plan(dwell_s=10.0), lag_s=600.0, seed=2000, settling=settling)
        log = Log.from_columns({k: v for k, v in cols.items() if not k.startswith("true")}, "soak.csv")
        return plateaus(log, settle_s="auto").transient

    assert not transient().detected
    tr = transient(Settling(0.3))
    assert tr.detected and tr.tau_s[0] == pytest.approx(0.3, rel=0.1) and tr.tau_s[1] == pytest.approx(0.3, rel=0.1)


def test_slow_noise_inside_the_plateaus_is_not_a_transient_and_a_real_one_still_is():
    """Turntable logs of the independent generator at 10 Hz, 30 s plateaus, 3e−5 white noise beside a slower
    noise that is shared by a head's samples: 1/f flicker of 3e−5, or a random walk of 1e−5/√s. Against the white
    null a transient was detected on 49 and 55 of 60 such logs (a false ``transient_modelled`` fit); under the
    heads' own scatter (`gyroid.settling._sandwich_null`) on 4 and 0 of 60. Here 40 logs: at most 4 (about 34
    before). A 0.3 s first-order loop on the same noise is found on every log, at its τ."""
    cases = (Noise(sigma_x=3e-5, sigma_y=3.2e-5, flicker_x=3e-5, flicker_y=3e-5),
             Noise(sigma_x=3e-5, sigma_y=3.2e-5, rw_x=1e-5, rw_y=1e-5))

    def transient(seed, noise, settling=None):
        cols = turntable_log(seed=seed, sample_rate_hz=10.0, dwell_s=30.0, noise=noise, settling=settling)
        return plateaus(Log.from_columns(cols, "slow.csv")).transient

    assert sum(transient(7000 + s, noise).detected for noise in cases for s in range(20)) <= 4
    for s in range(3):
        tr = transient(7100 + s, cases[0], Settling(0.3))
        assert tr.detected and all(t == pytest.approx(0.3, rel=0.15) for t in tr.tau_s), tr.tau_s


def test_brents_bounded_minimum_is_scipys():
    """`gyroid.brent.minimize_bounded` (the settling estimate's and the lag profile's 1-D minimum, kept off
    scipy.optimize's 0.2–0.3 s import) against closed-form minima and scipy's bounded method: the same
    point to the tolerance and the same number of evaluations (the same algorithm), the bracket's end where
    the minimum lies outside it, and the evaluation limit kept."""
    import math

    from scipy.optimize import minimize_scalar

    from gyroid.brent import minimize_bounded

    cases = [(lambda x: (x - 0.3) ** 2, -1.0, 2.0, 0.3), (math.cos, 2.0, 5.0, math.pi),
             (lambda x: math.exp(x) - 2 * x, -2.0, 3.0, math.log(2.0)), (lambda x: abs(x - 1.234567), 0.0, 3.0, 1.234567),
             (lambda x: x, 1.0, 4.0, 1.0)]
    for f, lo, hi, truth in cases:
        m = minimize_bounded(f, lo, hi, xatol=1e-7)
        ref = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-7})
        assert abs(m.x - truth) < 1e-6 and lo <= m.x <= hi
        assert m.x == pytest.approx(ref.x, abs=1e-9) and m.nfev == ref.nfev
        assert m.fun == f(m.x)
    assert minimize_bounded(lambda x: (x - 0.3) ** 2, -1.0, 2.0, xatol=1e-12, maxiter=5).nfev == 5

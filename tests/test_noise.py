"""`gyroid noise`: Allan deviation against NIST SP 1065 and closed forms, eq. 17, vibration, CLI."""

import json
import math

import numpy as np
import pytest

from data_synth.turntable import static_log, theta_mk_deg
from gyroid import noise
from gyroid.model import sigma_differential
from gyroid.cli import main

from .conftest import write_log


def _nist_1000():
    """NIST SP 1065 §12.1 1000-point test data: n_{i+1} = 16807 n_i mod 2147483647, n_0 = 1234567890."""
    n, x = 1234567890, []
    for _ in range(1000):
        x.append(n / 2147483647)
        n = (16807 * n) % 2147483647
    return np.array(x)


def test_overlapping_adev_matches_nist_sp1065_reference():
    ad = noise.allan(_nist_1000(), 1.0, taus=np.array([1.0, 10.0, 100.0]))
    # NIST SP 1065 Table 31, overlapping Allan deviation of the 1000-point set
    np.testing.assert_allclose(ad["adev_dps"], [2.922319e-01, 9.159953e-02, 3.241343e-02], rtol=2e-6)


def test_arw_of_white_noise_within_5_percent_and_intervals_cover():
    fs, n_true = 100.0, 0.01   # N [°/√s]: per-sample σ = N √fs
    ratios, inside, total = [], 0, 0
    for seed in range(12):
        y = np.random.default_rng(seed).standard_normal(200_000) * n_true * math.sqrt(fs)
        ad = noise.allan(y, fs)
        c = noise.ieee952(ad)
        ratios.append(c["arw_dps_per_sqrt_hz"] / n_true)
        assert c["arw_deg_per_sqrt_h"] == pytest.approx(60 * c["arw_dps_per_sqrt_hz"])
        assert c["rrw_dps_per_sqrt_s"] is None                      # no +1/2 slope in white noise
        assert c["bias_instability_note"].startswith("upper bound")  # ADEV still falling at the end
        truth = n_true / np.sqrt(ad["tau_s"])
        inside += int(np.sum((ad["lo_dps"] <= truth) & (truth <= ad["hi_dps"])))
        total += len(truth)
        assert noise.psd(y, fs)["arw_from_psd_dps_per_sqrt_hz"] == pytest.approx(n_true, rel=0.05)
    assert np.all(np.abs(np.array(ratios) - 1) < 0.05)
    # 68 % χ² intervals (Greenhall EDF): coverage over 12 records × ~15 τ (binomial s.e. ≈ 3.5 %)
    assert 0.58 < inside / total < 0.78


def test_rrw_of_random_walk_within_10_percent():
    fs, k_true = 50.0, 2e-4    # K [°/s/√s]: increments of σ K/√fs per sample
    for seed in range(5):
        w = np.cumsum(np.random.default_rng(100 + seed).standard_normal(200_000)) * k_true / math.sqrt(fs)
        c = noise.ieee952(noise.allan(w, fs))
        assert c["rrw_dps_per_sqrt_s"] == pytest.approx(k_true, rel=0.10)
        assert c["arw_dps_per_sqrt_hz"] is None


def test_eq17_closed_form_and_paper_numbers():
    # docs/physics.md §7: eq. 17 with the seed's σ_x, σ_y, ρ gives 0.01208 (the paper prints 0.0127)
    assert sigma_differential(0.02579, 0.030276, 0.6391) == pytest.approx(0.01208, abs=5e-6)
    assert sigma_differential(1.0, 1.0, 1.0) == 0.0
    assert sigma_differential(1.0, 1.0, 0.0) == pytest.approx(math.sqrt(2) / 2)


def _mk(p, theta):
    s2, c2 = math.sin(2 * math.radians(theta)), math.cos(2 * math.radians(theta))
    return 2 * p["k"] * p["D_y"] * s2 * math.pi / 180, 2 * p["k"] * p["D_x"] * c2 * math.pi / 180


def test_paper_noise_record_gives_sigma_eq17(paper_device):
    p = paper_device.params
    cols = static_log(paper_device, duration_s=120, sample_rate_hz=600.0, seed=5)
    ch = noise.rate_channels(cols["z_x"], cols["z_y"], *_mk(p, theta_mk_deg(p)))
    st = noise.statistics(ch)
    n = paper_device.noise
    pred = sigma_differential(n["sigma_x_dps"], n["sigma_y_dps"], n["rho"])
    assert st["sigma_dps"]["Y-X"] == pytest.approx(pred, rel=0.03)
    assert st["sigma_dps"]["Y-X"] == pytest.approx(0.012016, rel=0.03)     # the seed's measured value
    assert st["rho"] == pytest.approx(n["rho"], abs=0.01)
    assert abs(st["eq17_relative_error"]) < 1e-12     # identity at θ_MK, where Y−X = (Y − X)/2
    assert st["reduction"] == pytest.approx(0.02579 / pred, rel=0.03)


def test_eq17_is_no_identity_off_theta_mk(paper_device):
    p = paper_device.params
    cols = static_log(paper_device, theta_deg=10.0, duration_s=20, seed=6)
    st = noise.statistics(noise.rate_channels(cols["z_x"], cols["z_y"], *_mk(p, 10.0)))
    assert abs(st["eq17_relative_error"]) > 0.01


def test_vibration_reduction_matches_its_closed_form(paper_device):
    """Common-mode disturbance v: X gets (1 − ε/2)v, Y gets (1 + ε/2)v (rate units, same sign)."""
    p, n, vib = paper_device.params, paper_device.noise, paper_device.vibration
    conds = [(1.0, 100.0), (3.0, 300.0)]
    cols = static_log(paper_device, duration_s=180, vibration=conds, seed=7)
    ch = noise.rate_channels(cols["z_x"], cols["z_y"], *_mk(p, theta_mk_deg(p)))
    rows = noise.vibration_table(ch, cols["vibration_g"], cols["vibration_hz"])
    assert [(r["vibration_g"], r["vibration_hz"]) for r in rows] == [(0.0, 0.0), *conds]
    sx, sy, rho, eps = n["sigma_x_dps"], n["sigma_y_dps"], n["rho"], vib["imbalance"]
    for r in rows[1:]:
        sv = vib["sigma_dps_per_g"] * r["vibration_g"] * (r["vibration_hz"] / 100) ** vib["freq_exponent"]
        vx = math.sqrt(sx**2 + ((1 - eps / 2) * sv) ** 2)
        vy = math.sqrt(sy**2 + ((1 + eps / 2) * sv) ** 2)
        vd = math.sqrt(sigma_differential(sx, sy, rho) ** 2 + (eps * sv / 2) ** 2)
        assert r["sigma_dps"]["Y-X"] == pytest.approx(vd, rel=0.03)
        assert r["reduction"] == pytest.approx(min(vx, vy) / vd, rel=0.04)


@pytest.fixture(scope="module")
def static_file(tmp_path_factory, paper_device):
    path = tmp_path_factory.mktemp("noise") / "static.csv"
    return write_log(path, static_log(paper_device, duration_s=40, vibration=[(2.0, 100.0)], seed=8))


def test_noise_cli_end_to_end(tmp_path, static_file, paper_device, capsys):
    p = paper_device.params
    mkx, mky = _mk(p, theta_mk_deg(p))
    out = tmp_path / "n"
    assert main(["noise", str(static_file), "--out", str(out), "--scale-factors", f"{mkx!r},{mky!r}", "--quiet"]) == 0
    doc = json.loads((out / "noise.json").read_text())
    assert {f.name for f in out.iterdir()} == {"noise.json", "allan.csv", "psd.csv", "fig5_channels.png", "allan.png",
                                               "psd.png", "fig6_vibration.png"}
    assert doc["record"]["sample_rate_hz"] == pytest.approx(600.0, rel=1e-9)
    assert doc["record"]["n_analysed"] == 12000                      # the quiet first half
    assert set(doc["channels"]) == {"X", "Y", "Y-X", "X+Y"}
    assert len(doc["vibration"]) == 2
    assert "reduction" in capsys.readouterr().out
    # the white-noise ARW of Y−X: σ_{y−x}/√fs
    n = paper_device.noise
    arw = sigma_differential(n["sigma_x_dps"], n["sigma_y_dps"], n["rho"]) / math.sqrt(600.0)
    assert doc["channels"]["Y-X"]["arw_dps_per_sqrt_hz"] == pytest.approx(arw, rel=0.05)


@pytest.mark.parametrize("edit,needle", [
    (lambda c: c["theta_deg"].__setitem__(slice(500, None), 30.0), "wave angle changes"),
    (lambda c: c["time_s"].__setitem__(slice(700, None), c["time_s"][700:] + 1.0), "sampling is not uniform"),
    (lambda c: [c["theta_deg"].__setitem__(slice(None), 0.0)], "scale factors"),
])
def test_noise_cli_rejects_unusable_records(tmp_path, paper_device, capsys, edit, needle):
    cols = static_log(paper_device, duration_s=2, seed=9)
    edit(cols)
    path = write_log(tmp_path / "bad.csv", cols)
    p = paper_device.params
    theta = cols["theta_deg"][0]
    sf = _mk(p, theta)
    code = main(["noise", str(path), "--out", str(tmp_path / "o"), "--scale-factors", f"{sf[0]!r},{sf[1]!r}", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and str(path) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_noise_cli_needs_scale_factors(tmp_path, static_file, capsys):
    assert main(["noise", str(static_file), "--out", str(tmp_path / "o")]) == 2


def test_rate_unit_channels_follow_the_sign_convention(paper_device):
    """X = z_x/MK_x reads −Ω, Y reads +Ω; Y−X reads Ω and X+Y none of it at θ_MK (seed eqs. 12, 15, 16)."""
    from data_synth.turntable import steady_outputs

    p = paper_device.params
    th = theta_mk_deg(p)
    mk = _mk(p, th)
    at = lambda w: noise.rate_channels(*steady_outputs(p, th, w), *mk)  # noqa: E731
    c0, c1 = at(0.0), at(10.0)
    assert float(c1["X"] - c0["X"]) == pytest.approx(-10.0, rel=1e-12)
    assert float(c1["Y"] - c0["Y"]) == pytest.approx(10.0, rel=1e-12)
    assert float(c1["Y-X"] - c0["Y-X"]) == pytest.approx(10.0, rel=1e-12)
    assert float(c1["X+Y"] - c0["X+Y"]) == pytest.approx(0.0, abs=1e-12)

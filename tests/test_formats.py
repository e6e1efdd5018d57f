"""Logs as other programs write them: a column map (names, units, ISO time, counts, decimal comma, Latin-1),
units in the header, and measured (jittering) table rates. The DAQ-style files come from `data_synth.daq`,
written apart from gyroid's reader."""

import json

import numpy as np
import pytest

from data_synth import daq
from data_synth import realistic as R
from gyroid.cli import main
from gyroid.io import csv_text, read_column_map, read_log
from gyroid.reduction import Segmentation, plateaus

SCHEMA = daq.SCHEMA
FIT = ["--latitude-deg", "50.45", "--no-plots", "--quiet"]


def _fit(tmp_path, name, *args):
    out = tmp_path / name
    assert main(["fit", *map(str, args), "--out", str(out), *FIT]) == 0
    return json.loads((out / "fit.json").read_text())


def _close(a, b, values=1e-9, errors=1e-9):
    """Every product and derived value of two fit documents within `values` (relative) and every stderr
    within `errors`, returning the worst of each."""
    worst = [0.0, 0.0]
    for block in ("products", "derived"):
        for k, v in a[block].items():
            w = b[block][k]
            for key, tol, j in (("value", values, 0), ("stderr", errors, 1)):
                if isinstance(v, dict) and v.get(key) is not None:
                    rel = abs(v[key] - w[key]) / max(abs(v[key]), 1e-300)
                    assert rel <= tol, (block, k, key, v[key], w[key])
                    worst[j] = max(worst[j], rel)
    return worst


def test_a_daq_log_through_a_column_map_fits_as_the_schema_log(tmp_path):
    cols = R.turntable_log(seed=9, sample_rate_hz=100.0, dwell_s=4.0)
    (tmp_path / "tt.csv").write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    mapping = daq.write_daq_csv(cols, tmp_path / "daq.csv")
    (tmp_path / "map.toml").write_text(mapping)
    raw = (tmp_path / "daq.csv").read_bytes()
    assert b";" in raw.splitlines()[0] and raw.decode("latin-1").count(",") > 1000
    with pytest.raises(UnicodeDecodeError):
        raw.decode("utf-8")
    a = _fit(tmp_path, "schema", tmp_path / "tt.csv")
    b = _fit(tmp_path, "mapped", tmp_path / "daq.csv", "--columns", tmp_path / "map.toml")
    # values and errors agree to the round-off of the unit conversions (the REML noise step converges to 1e-11
    # with its exact gradient; with finite differences a 1e-15 change in the data moved the errors by 1e-4)
    _close(a, b)
    # the map is an input of the result
    assert any(i["path"].endswith("map.toml") for i in b["provenance"]["inputs"])


def test_a_map_problem_is_named_in_one_line(tmp_path):
    cols = R.turntable_log(seed=9, sample_rate_hz=50.0, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    mapping = daq.write_daq_csv(cols, tmp_path / "daq.csv")
    bad = tmp_path / "bad.toml"
    bad.write_text(mapping.replace('unit = "K"', 'unit = "furlong"'))
    with pytest.raises(Exception, match=r"bad.toml:\d+: temperature_c: unknown unit 'furlong'"):
        read_column_map(bad)
    bad.write_text(mapping + 'thta_deg = "x"\n')
    with pytest.raises(Exception, match=r"unknown schema column 'thta_deg' \(did you mean 'theta_deg'\?\)"):
        read_column_map(bad)
    # two unknown units and an unknown name: all three in one message (a review found only the first named)
    assert 'unit = "rad/s"' in mapping
    bad.write_text(mapping.replace('unit = "K"', 'unit = "furlong"').replace('unit = "rad/s"', 'unit = "knots"')
                   + 'thta_deg = "x"\n')
    with pytest.raises(Exception) as err:
        read_column_map(bad)
    assert all(s in str(err.value) for s in ("'furlong'", "'knots'", "'thta_deg'")), str(err.value)
    # two names the header lacks and a column the map does not cover: all in one message
    gone = mapping.replace('name = "Zeit"', 'name = "Time"').replace('name = "Drehrate"', 'name = "Rate"')
    gone = "\n".join(line for line in gone.splitlines() if not line.startswith("z_y"))
    (tmp_path / "gone.toml").write_text(gone)
    fmt = read_column_map(tmp_path / "gone.toml")
    with pytest.raises(Exception) as err:
        read_log(tmp_path / "daq.csv", fmt=fmt)
    msg = str(err.value)
    assert "'Time' is not in the header" in msg and "'Rate' is not in the header" in msg and "'z_y'" in msg
    assert msg.startswith(str(tmp_path / "daq.csv") + ":1:")
    # the same log without the map: the decimal comma and the delimiter are named
    assert main(["fit", str(tmp_path / "daq.csv"), "--out", str(tmp_path / "o"), *FIT]) == 2


def test_units_in_the_header_need_no_map(tmp_path):
    cols = R.turntable_log(seed=4, sample_rate_hz=50.0, dwell_s=2.0, thetas_deg=np.arange(6) * 15.0)
    plain = tmp_path / "plain.csv"
    plain.write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    units = {"time [ms]": cols["time_s"] * 1e3, "theta (rad)": np.radians(cols["theta_deg"]),
             "table_rate [rad/s]": np.radians(cols["table_rate_dps"]), "temperature [K]": cols["temperature_c"] + 273.15,
             "z_x [V]": cols["z_x"], "z_y [V]": cols["z_y"]}
    (tmp_path / "units.csv").write_text(csv_text(units, "%.17g"))
    a, b = read_log(plain), read_log(tmp_path / "units.csv")
    for c in SCHEMA:
        assert np.allclose(a[c], b[c], rtol=1e-13, atol=1e-12), c
    units["time [fortnight]"] = units.pop("time [ms]")
    (tmp_path / "bad.csv").write_text(csv_text(units, "%.17g"))
    with pytest.raises(Exception, match=r"bad.csv:1: column 'time \[fortnight\]': unknown unit 'fortnight'"):
        read_log(tmp_path / "bad.csv")
    # two unknown units and a missing column, all named in one message
    units["theta [grad]"] = units.pop("theta (rad)")
    del units["z_y [V]"]
    (tmp_path / "bad2.csv").write_text(csv_text(units, "%.17g"))
    with pytest.raises(Exception) as err:
        read_log(tmp_path / "bad2.csv")
    assert all(s in str(err.value) for s in ("'fortnight'", "'grad'", "'z_y'")), str(err.value)


def test_iso_times_with_a_decimal_comma_are_read(tmp_path):
    """ISO 8601 allows a comma before the fraction of a second (12:00:00,25), as a decimal-comma export writes it."""
    import datetime as dt

    cols = R.turntable_log(seed=4, sample_rate_hz=20.0, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    t0 = dt.datetime(2026, 3, 1, 12, tzinfo=dt.timezone.utc)
    iso = [(t0 + dt.timedelta(seconds=float(t))).isoformat(timespec="microseconds").replace("+00:00", "").replace(".", ",")
           for t in cols["time_s"]]
    lines = ["time;theta_deg;table_rate_dps;temperature_c;z_x;z_y"] + [
        ";".join([iso[i]] + [repr(float(cols[c][i])).replace(".", ",") for c in SCHEMA[1:]]) for i in range(len(iso))]
    (tmp_path / "iso.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "map.toml").write_text('decimal = ","\n[columns]\ntime_s = { name = "time", unit = "iso" }\n')
    log = read_log(tmp_path / "iso.csv", fmt=read_column_map(tmp_path / "map.toml"))
    assert np.allclose(log["time_s"], cols["time_s"] - cols["time_s"][0], atol=1e-6)


@pytest.mark.parametrize("mode", ["encoder", "wobble"])
def test_a_measured_rate_with_jitter_fits_and_its_errors_include_the_jitter(tmp_path, mode):
    """0.01 deg/s of jitter on the logged rate: segmented with a tolerance, every plateau at its mean measured
    rate, the truth inside the errors, and the plateau covariance carrying SF(θ)² Var(mean rate) on top of
    the white S/n (closed form, with SF from the generator's products)."""
    jit = 0.01
    cols = daq.jittered_rate_log(seed=3, jitter_dps=jit, mode=mode, sample_rate_hz=100.0, dwell_s=4.0)
    path = tmp_path / "jit.csv"
    path.write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    assert main(["fit", str(path), "--out", str(tmp_path / "no"), *FIT]) == 2       # exact segmentation: refused
    doc = _fit(tmp_path, "fit", path, "--rate-tolerance-dps", "0.1")
    truth = R.products(R.TRUTH_PAPER)
    for k in ("k_D_x", "k_D_y", "D_x_d_xx", "D_y_d_yy"):
        v = doc["products"][k]
        assert abs(v["value"] - truth[k]) < 4 * v["stderr"], (k, v, truth[k])
    from gyroid.fitting import fit

    pl = plateaus(read_log(path), seg=Segmentation(rate_tolerance_dps=0.1))
    assert len(pl) == 80 and np.allclose(pl.rate_var * pl.n, jit**2, rtol=0.3)
    res = fit(pl, latitude_deg=50.45, white_noise_errors=True)
    S = pl.pooled_covariance()
    two = np.radians(2 * pl.theta_deg)
    sf = np.column_stack([-2 * truth["k_D_y"] * np.sin(two), 2 * truth["k_D_x"] * np.cos(two)])  # ∂z/∂Ω
    C = res.plateau_cov
    for c in (0, 1):
        extra = np.diag(C)[c::2] - S[c, c] / pl.n
        assert np.allclose(extra, sf[:, c] ** 2 * pl.rate_var, rtol=1e-3, atol=1e-20)


def test_commanded_and_measured_rates_segment_by_one_and_value_by_the_other(tmp_path):
    cols = daq.jittered_rate_log(seed=5, jitter_dps=0.02, mode="wobble", keep_commanded=True, sample_rate_hz=100.0,
                                 dwell_s=3.0, thetas_deg=np.arange(10) * 18.0)
    path = tmp_path / "both.csv"
    path.write_text(csv_text({c: cols[c] for c in (*SCHEMA, "table_rate_measured_dps")}, "%.17g"))
    log = read_log(path, optional=("table_rate_measured_dps",))
    pl = plateaus(log)                                  # no tolerance needed: the commanded column segments
    assert len(pl) == 20
    kept = [np.mean(log["table_rate_measured_dps"][(log["time_s"] >= t0) & (log["time_s"] <= t0 + k - 1e-9)])
            for t0, k in zip(pl.t_kept_s, pl.kept_s)]
    assert np.allclose(pl.table_rate_dps, kept, rtol=0, atol=1e-12)
    assert not np.allclose(pl.table_rate_dps, np.round(pl.table_rate_dps), atol=1e-4)

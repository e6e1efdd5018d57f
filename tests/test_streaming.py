"""Logs at production size: the streamed reduction equals the reduction in one piece for any chunking, and
Parquet and Feather logs (`gyroid convert`) fit exactly as their CSV does."""

import dataclasses
import json
import math

import numpy as np
import pytest

from data_synth import realistic as R
from gyroid.cli import main
from gyroid.io import csv_text, open_log, read_log
from gyroid.reduction import Segmentation, plateaus

SCHEMA = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")


def _log(path, **kw):
    cols = R.turntable_log(**kw)
    path.write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    return path


def _same(a, b):
    """Field names where two `Plateaus` differ (arrays bit for bit, scalars exactly)."""
    out = []
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (x.shape == y.shape and np.array_equal(x, y, equal_nan=True)):
                out.append(f.name)
        elif f.name == "transient":
            if (x is None) != (y is None) or (x is not None and x.tau_s != y.tau_s):
                out.append(f.name)
        elif x != y and not (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)):
            out.append(f.name)
    return out


CASES = {
    # a transient that a drop clears, one that the fit must model (longer than half a plateau), none at all
    "dropped transient": dict(seed=3, dwell_s=3.0, thetas_deg=np.arange(12) * 15.0, settling=R.Settling(0.05)),
    "modelled transient": dict(seed=4, dwell_s=3.0, thetas_deg=np.arange(12) * 15.0, settling=R.Settling(0.8)),
    "given settling": dict(seed=5, dwell_s=3.0, thetas_deg=np.arange(12) * 15.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_streamed_reduction_equals_the_reduction_in_one_piece(tmp_path, case):
    """Chunks of 3 kB (a plateau spans many), 50 kB and the whole file give bit-identical plateau statistics,
    transient estimate and settling choice, and the SHA-256 the in-memory reader computes."""
    path = _log(tmp_path / "log.csv", **CASES[case])
    settle = 0.4 if case == "given settling" else "auto"
    whole = plateaus(read_log(path), settle_s=settle)
    if case == "modelled transient":
        assert whole.transient_modelled
    elif case == "dropped transient":
        assert whole.transient.detected and whole.settle_s > 0 and not whole.transient_modelled
    for chunk in (3_000, 50_000):
        src = open_log(path, chunk_bytes=chunk)
        streamed = plateaus(src, settle_s=settle)
        assert _same(whole, streamed) == []
        assert src.n_rows == whole.n_rows and src.sha256 == read_log(path).sha256


def test_several_files_with_a_gap_stream_as_they_read(tmp_path):
    """Two files, the second starting an hour after the first ends: plateaus never span the files, and the
    streamed statistics equal the in-memory ones."""
    kw = dict(dwell_s=2.0, thetas_deg=np.arange(6) * 30.0, settling=R.Settling(0.05))
    a = R.turntable_log(seed=1, **kw)
    b = R.turntable_log(seed=2, **kw)
    b["time_s"] = b["time_s"] + a["time_s"][-1] + 3600.0
    pa, pb = tmp_path / "a.csv", tmp_path / "b.csv"
    pa.write_text(csv_text({c: a[c] for c in SCHEMA}, "%.17g"))
    pb.write_text(csv_text({c: b[c] for c in SCHEMA}, "%.17g"))
    whole = plateaus(read_log([pa, pb]))
    streamed = plateaus(open_log([pa, pb], chunk_bytes=4_000))
    assert _same(whole, streamed) == []
    assert set(whole.file) == {0, 1} and len(whole) == 24


def test_pyarrow_reads_the_doubles_pandas_reads(tmp_path):
    """The fast CSV reader (pyarrow, `gyroid.io._parse_arrow`) and pandas' (`_parse`) read the same text to the
    same doubles, bit for bit: 150 000 random values of magnitudes 1e-30 to 1e30, in seven formats (round trip,
    10 digits, fixed (with negative zeros: ``-0.000000``), exponent, 20 and 25 digits)."""
    from pathlib import Path

    from gyroid import io as gio

    rng = np.random.default_rng(7)
    n = 50_000
    x = np.concatenate([rng.standard_normal(n) * 10.0 ** rng.integers(-30, 30, n), rng.uniform(-1, 1, n),
                        rng.integers(-10 ** 6, 10 ** 6, n).astype(float)])
    names = ["a", "b"]
    cols = gio._Columns(Path("v.csv"), names, ("a", "b"), (), gio.PLAIN, {})
    for fmt in ("%r", "%.17g", "%.10g", "%.6f", "%.3e", "%.20g", "%.25f"):
        rows = [(repr(float(v)) if fmt == "%r" else fmt % v) for v in x]
        raw = ("a,b\n" + "\n".join(f"{r},{r}" for r in rows) + "\n").encode()
        fast = gio._parse_arrow(Path("v.csv"), np.frombuffer(raw, np.uint8), cols, ("a", "b"), 2)
        slow, lines = gio._parse(Path("v.csv"), raw, cols, ("a", "b"), 2)
        assert fast is not None and fast[1] == lines == len(x)
        for c in names:
            assert np.array_equal(fast[0][c].view(np.int64), slow[c].view(np.int64)), fmt


def test_what_the_fast_reader_cannot_vouch_for_is_read_by_pandas(tmp_path):
    """A negative zero in an integer column (pandas reads ``-0`` as 0, pyarrow as -0.0), an empty field, a
    quoted number: the fast reader declines or agrees, and the log reads as pandas reads it, for every chunking,
    from a file (memory-mapped) and from a stream (read into blocks), with a line longer than a block."""
    import pandas as pd

    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    theta = head.index("theta_deg")
    for i in range(1, len(lines)):
        f = lines[i].split(",")
        if f[theta] == "0":
            f[theta] = "-0"         # every zero angle as -0: the column stays one of integers
            lines[i] = ",".join(f)
    lines[7] = '"' + lines[7].replace(",", '","') + '"'
    lines[9] = lines[9] + " " * 300             # a line longer than the smallest block below
    (tmp_path / "odd.csv").write_text("\n".join(lines) + "\n")
    ref = pd.read_csv(tmp_path / "odd.csv")
    assert (ref["theta_deg"] == 0).any() and not np.signbit(ref["theta_deg"].to_numpy(float)).any()
    for chunk in (None, 200, 3_000):
        got = read_log(tmp_path / "odd.csv") if chunk is None else \
            {k: np.concatenate([c[k] for c in open_log(tmp_path / "odd.csv", chunk_bytes=chunk).chunks()])
             for k in SCHEMA}
        for k in SCHEMA:
            assert np.array_equal(np.asarray(got[k]).view(np.int64), ref[k].to_numpy(float).view(np.int64)), (chunk, k)
    import io

    from gyroid import io as gio

    stream = gio._csv_chunks(tmp_path / "odd.csv", io.BytesIO((tmp_path / "odd.csv").read_bytes()), SCHEMA, (), 200)
    assert next(stream) == SCHEMA                   # not a file: blocks are read into arrays of their own
    piped = [c for c, _ in stream]
    for k in SCHEMA:
        assert np.array_equal(np.concatenate([c[k] for c in piped]), ref[k].to_numpy(float))


def test_crlf_line_endings_read_as_lf(tmp_path):
    """A log saved with Windows line endings reads to the same columns (and a lone carriage return is refused:
    `test_a_bad_byte_or_line_ending_in_a_later_block_is_named_at_its_line`)."""
    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    (tmp_path / "crlf.csv").write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    want = read_log(path)
    for chunk in (None, 3_000):
        got = read_log(tmp_path / "crlf.csv") if chunk is None else \
            {k: np.concatenate([c[k] for c in open_log(tmp_path / "crlf.csv", chunk_bytes=chunk).chunks()])
             for k in SCHEMA}
        for k in SCHEMA:
            assert np.array_equal(got[k], want[k])


def test_a_chunk_boundary_inside_a_bad_row_still_names_its_line(tmp_path):
    """Validation runs per chunk with the file's own line numbers: a NaN on line 501 and time going backwards
    across a chunk boundary are both named at their lines."""
    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    lines = path.read_text().splitlines()
    bad = lines.copy()
    bad[500] = ",".join(bad[500].split(",")[:4] + ["nan"] + bad[500].split(",")[5:])
    (tmp_path / "nan.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(Exception, match=r"nan.csv:501: column 'z_x' is empty or NaN"):
        plateaus(open_log(tmp_path / "nan.csv", chunk_bytes=5_000))
    back = lines.copy()
    back[300] = "0.5," + back[300].split(",", 1)[1]
    (tmp_path / "back.csv").write_text("\n".join(back) + "\n")
    at = len("\n".join(back[:300])) + 1          # a chunk that ends just before line 301
    for chunk in (None, 2_000, 7_919, at):
        with pytest.raises(Exception, match=r"back.csv:301: time_s goes backwards"):
            list(open_log(tmp_path / "back.csv", chunk_bytes=chunk).chunks())


def test_a_bad_byte_or_line_ending_in_a_later_block_is_named_at_its_line(tmp_path):
    """Blocks are checked and parsed in threads, ahead of the count of the lines before them: a byte that is
    not UTF-8 on line 650 and a lone carriage return on line 700 are still named at their lines, for every
    chunking, as the whole-file reader names them."""
    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    lines = path.read_bytes().split(b"\n")
    cases = {"latin.csv": (650, lines[649] + b"\xe9", r"latin.csv:650: not UTF-8 text"),
             "cr.csv": (700, lines[699].replace(b",", b"\r", 1), r"cr.csv:700: a carriage return")}
    for name, (line, row, message) in cases.items():
        bad = lines.copy()
        bad[line - 1] = row
        (tmp_path / name).write_bytes(b"\n".join(bad))
        for chunk in (None, 3_000, 5_000, 20_000):
            with pytest.raises(Exception, match=message):
                list(open_log(tmp_path / name, chunk_bytes=chunk).chunks())


def _numbers(doc):
    """The numbers of a fit.json without provenance and timings."""
    return {k: doc[k] for k in ("products", "derived", "parameters", "noise", "adequacy") if k in doc}


def test_csv_parquet_and_feather_give_identical_fits(tmp_path):
    path = _log(tmp_path / "tt.csv", seed=7, sample_rate_hz=100.0, dwell_s=4.0)
    assert main(["convert", str(path), str(tmp_path / "tt.parquet"), "--quiet"]) == 0
    assert main(["convert", str(path), str(tmp_path / "tt.feather"), "--quiet"]) == 0
    docs = []
    for name in ("tt.csv", "tt.parquet", "tt.feather"):
        out = tmp_path / ("fit_" + name.replace(".", "_"))
        assert main(["fit", str(tmp_path / name), "--out", str(out), "--latitude-deg", "50.45", "--no-plots",
                     "--quiet"]) == 0
        docs.append(_numbers(json.loads((out / "fit.json").read_text())))
    assert docs[0] == docs[1] == docs[2]


def test_a_converted_log_keeps_its_measured_rate_and_angle(tmp_path):
    """`gyroid convert` of a log with the measured table rate and wave angle beside the commanded ones (a rate error
    set anew on every plateau, plus jitter): both columns go into the Parquet file, and its fit is the CSV's. Dropped
    (a blind review), the converted log's fit took the commanded rate, 273σ from the CSV's."""
    import pyarrow.parquet as pq

    cols = R.turntable_log(seed=3, sample_rate_hz=50.0, dwell_s=3.0, thetas_deg=np.arange(12) * 15.0)
    rng = np.random.default_rng(4)
    change = np.flatnonzero(np.diff(cols["table_rate_dps"]) != 0) + 1
    error = np.repeat(rng.normal(0.0, 0.01, len(change) + 1), np.diff(np.r_[0, change, len(cols["time_s"])]))
    cols["table_rate_measured_dps"] = cols["table_rate_dps"] + error + rng.normal(0.0, 0.001, len(error))
    cols["theta_measured_deg"] = cols["theta_deg"] + rng.normal(0.0, 0.001, len(error))
    path = tmp_path / "m.csv"
    path.write_text(csv_text({c: cols[c] for c in (*SCHEMA, "table_rate_measured_dps", "theta_measured_deg")}, "%.17g"))
    assert main(["convert", str(path), str(tmp_path / "m.parquet"), "--quiet"]) == 0
    names = pq.read_schema(tmp_path / "m.parquet").names
    assert "table_rate_measured_dps" in names and "theta_measured_deg" in names
    docs = []
    for name in ("m.csv", "m.parquet"):
        out = tmp_path / ("fit_" + name.replace(".", "_"))
        assert main(["fit", str(tmp_path / name), "--out", str(out), "--latitude-deg", "50.45", "--no-plots",
                     "--quiet"]) == 0
        docs.append(_numbers(json.loads((out / "fit.json").read_text())))
    assert docs[0] == docs[1]


def test_converted_parquet_carries_schema_and_units_and_is_checked(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = _log(tmp_path / "tt.csv", seed=7, sample_rate_hz=50.0, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    out = tmp_path / "tt.parquet"
    assert main(["convert", str(path), str(out), "--quiet"]) == 0
    meta = pq.read_schema(out).metadata
    assert meta[b"gyroid.schema"] == b"1"
    assert json.loads(meta[b"gyroid.units"])["table_rate_dps"] == "deg/s"
    assert all(f.type == pa.float64() for f in pq.read_schema(out))
    assert main(["convert", str(path), str(out), "--quiet"]) == 2        # never overwritten without --overwrite
    # a file written for another schema version is refused, naming it
    t = pq.read_table(out)
    pq.write_table(t.replace_schema_metadata({**meta, b"gyroid.schema": b"9"}), tmp_path / "v9.parquet")
    with pytest.raises(Exception, match="schema '9'"):
        read_log(tmp_path / "v9.parquet")
    # a bad value in a Parquet log is named at its line (row + 2, as in the CSV form)
    z = t.column("z_y").to_numpy().copy()
    z[10] = np.nan
    pq.write_table(t.set_column(t.schema.get_field_index("z_y"), "z_y", pa.array(z)), tmp_path / "nan.parquet")
    with pytest.raises(Exception, match=r"nan.parquet:12: column 'z_y' is empty or NaN"):
        read_log(tmp_path / "nan.parquet")


def test_a_jittering_measured_rate_is_refused_with_a_hint_and_fits_with_a_tolerance(tmp_path):
    """A logged (measured) table rate with 0.01 deg/s jitter: exact segmentation finds one-row plateaus and
    the message names the tolerance; with --rate-tolerance-dps the plateaus are found again."""
    cols = R.turntable_log(seed=2, sample_rate_hz=100.0, dwell_s=3.0, thetas_deg=np.arange(8) * 22.5)
    rng = np.random.default_rng(5)
    cols["table_rate_dps"] = cols["table_rate_dps"] + rng.normal(0.0, 0.01, len(cols["time_s"]))
    path = tmp_path / "jit.csv"
    path.write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    with pytest.raises(Exception, match="rate_tolerance_dps"):
        plateaus(read_log(path))
    pl = plateaus(read_log(path), seg=Segmentation(rate_tolerance_dps=0.2))
    assert len(pl) == 16
    assert np.allclose(np.abs(pl.table_rate_dps), 60.0, atol=0.01)
    # each plateau's rate is its measured mean: its variance is the jitter's over the kept samples
    assert np.allclose(pl.rate_var * pl.n, 0.01**2, rtol=0.25)


FIFTY_M = """
import resource, sys
from gyroid.cli import main
code = main(["fit", sys.argv[1], "--out", sys.argv[2], "--latitude-deg", "50.45", "--quiet"])
hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]
print(code, int(hwm) / 1024.0)   # this process's own peak (VmHWM starts afresh at exec)
"""


@pytest.mark.slow
def test_a_50_million_row_log_fits_in_1_gb_and_as_in_one_piece(tmp_path):
    """Issue 14's acceptance: 50 M rows (2.3 GB of CSV, 1667 plateaus of 30 s at 1 kHz), written in chunks by
    `data_synth.daq.write_long_log`; `gyroid fit` (plots included) peaks at <= 1 GB, and the numbers equal a fit
    of the same log read whole into memory (about 12 GB) to 1e-10, compile cache off (832 MB measured on
    2026-12-17; 1028 MB before the parse threads' heap was trimmed). Takes about 2 minutes."""
    import subprocess
    import sys

    from data_synth.daq import write_long_log
    from gyroid.fitting import fit

    path = tmp_path / "long.csv"
    write_long_log(path, 50_000_000, fmt="csv")
    out = tmp_path / "fit"
    import os

    # compile cache off: the peak with XLA's compilation on top of what the reading left (the worst case)
    r = subprocess.run([sys.executable, "-c", FIFTY_M, str(path), str(out)], capture_output=True, text=True,
                       env=dict(os.environ, GYROID_JAX_CACHE="off"))
    code, rss = r.stdout.split()[-2:]
    assert int(code) == 0 and float(rss) <= 1024.0, (code, rss, r.stderr[-2000:])
    doc = json.loads((out / "fit.json").read_text())
    whole = fit(plateaus(read_log(path)), latitude_deg=50.45)
    for k, v in whole.products._asdict().items():
        assert abs(doc["products"][k]["value"] - v) <= 1e-10 * abs(v), k
    for k in ("theta_b_deg", "theta_mk_deg", "mk_d"):
        assert abs(doc["derived"][k]["value"] - whole.derived[k]) <= 1e-10 * abs(whole.derived[k]), k


def test_hdf5_logs_of_either_layout_fit_as_their_csv_and_name_a_bad_row(tmp_path):
    """An HDF5 log, one 1-D dataset per column (in a group, time in ms by its ``units`` attribute) or one
    compound table, gives the CSV's fit to the last digit; a NaN at row 700 is named at line 702 (rows count
    as in the CSV form), and a file with no log in it is refused in one line."""
    import h5py

    cols = R.turntable_log(seed=7, sample_rate_hz=100.0, dwell_s=4.0)
    csv = tmp_path / "tt.csv"
    csv.write_text(csv_text({c: cols[c] for c in SCHEMA}, "%.17g"))
    data = read_log(csv).columns                   # the values as the CSV reader parses them
    with h5py.File(tmp_path / "columns.h5", "w") as f:
        g = f.create_group("run1")
        for c in SCHEMA:
            ds = g.create_dataset(c, data=data[c] * (1e3 if c == "time_s" else 1.0), chunks=True)
            if c == "time_s":
                ds.attrs["units"] = "ms"
    table = np.zeros(len(data["time_s"]), dtype=[(c, "f8") for c in SCHEMA])
    for c in SCHEMA:
        table[c] = data[c]
    with h5py.File(tmp_path / "table.h5", "w") as f:
        f.create_dataset("log", data=table)
    docs = []
    for name in ("tt.csv", "columns.h5", "table.h5"):
        out = tmp_path / ("fit_" + name.replace(".", "_"))
        assert main(["fit", str(tmp_path / name), "--out", str(out), "--latitude-deg", "50.45", "--no-plots",
                     "--quiet"]) == 0
        docs.append(_numbers(json.loads((out / "fit.json").read_text())))
    whole, cols_h5, table_h5 = docs
    h5 = read_log(tmp_path / "columns.h5")          # its times read in seconds, by the units attribute
    assert np.allclose(h5["time_s"], data["time_s"], rtol=1e-14, atol=0) and h5.line[0] == 2
    assert table_h5 == whole                       # the same float64 values
    for k, v in whole["products"].items():         # ms -> s: one rounding of the times
        assert abs(cols_h5["products"][k]["value"] - v["value"]) <= 1e-9 * abs(v["value"]), k
    table["z_y"][700] = np.nan
    with h5py.File(tmp_path / "nan.h5", "w") as f:
        f.create_dataset("log", data=table)
    with pytest.raises(Exception, match=r"nan.h5:702: column 'z_y' is empty or NaN"):
        plateaus(open_log(tmp_path / "nan.h5"))
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f.create_group("a")
        f.create_group("b")
    out = tmp_path / "refused"
    assert main(["fit", str(tmp_path / "empty.h5"), "--out", str(out), "--latitude-deg", "50.45", "--quiet"]) == 2
    assert not out.exists()


def test_iso_times_count_from_the_first_row_however_the_blocks_finish(tmp_path, monkeypatch):
    """Blocks are parsed in threads, and ISO times count from the file's first one: a first block that parses
    slowest must still set that origin (it is parsed before the others start), so that the streamed times
    equal the whole file's bit for bit."""
    import time as _time

    import gyroid.io as gio
    from data_synth import daq
    from gyroid.io import read_column_map

    cols = R.turntable_log(seed=9, sample_rate_hz=50.0, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    (tmp_path / "map.toml").write_text(daq.write_daq_csv(cols, tmp_path / "daq.csv"))
    fmt = read_column_map(tmp_path / "map.toml")
    whole = read_log(tmp_path / "daq.csv", fmt=fmt)
    real = gio._parse

    def slow_first(path, raw, columns, required, line0=2, *args, **kwargs):
        if line0 == 2:
            _time.sleep(0.5)
        return real(path, raw, columns, required, line0, *args, **kwargs)

    monkeypatch.setattr(gio, "_parse", slow_first)
    parts = list(open_log(tmp_path / "daq.csv", chunk_bytes=4_000, fmt=fmt).chunks())
    t = np.concatenate([p["time_s"] for p in parts])
    assert len(parts) > 3 and t[0] == 0.0 and np.array_equal(t, whole["time_s"])


def test_a_log_that_changes_between_passes_is_refused(tmp_path):
    """The reduction reads a log up to three times. A later pass reuses the first pass's SHA-256 when the file's
    size and modification time are unchanged (the hash is not recomputed: it equals the file's), and refuses a
    file that a logger went on writing, whose passes would reduce different rows."""
    import hashlib
    import os

    from gyroid.errors import InputError

    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    src = open_log(path, chunk_bytes=3_000)
    for _ in range(2):
        assert sum(len(c) for c in src.chunks()) == 800
    assert src.sha256 == (hashlib.sha256(path.read_bytes()).hexdigest(),)
    with open(path, "a") as f:
        f.write(path.read_text().splitlines()[-1] + "\n")
    os.utime(path, ns=(0, 10 ** 18))
    with pytest.raises(InputError, match="changed between two passes"):
        list(src.chunks())


def test_a_file_system_that_cannot_map_files_is_read_into_blocks(tmp_path, monkeypatch):
    """Where mmap fails (some network or FUSE file systems), the log is read with `readinto`, to the same
    columns."""
    import mmap

    path = _log(tmp_path / "log.csv", seed=1, dwell_s=2.0, thetas_deg=[0.0, 45.0])
    want = read_log(path)

    def refuse(*args, **kwargs):
        raise OSError(19, "No such device")

    monkeypatch.setattr(mmap, "mmap", refuse)
    got = list(open_log(path, chunk_bytes=3_000).chunks())
    for k in SCHEMA:
        assert np.array_equal(np.concatenate([c[k] for c in got]), want[k])

"""Test data shaped like real laboratory files: a German DAQ export, measured table rates, long logs.

Independent of gyroid's code on purpose: this module imports nothing from ``gyroid``. The physics
(measurement equations, paper truth, Earth rate, white-noise model) is reused from
`data_synth.realistic` (``steady_outputs``, ``TRUTH_PAPER``, ``products``, ``earth_rate_dps``,
``Noise``, ``turntable_log``), whose docstring states every convention; this module only adds the
file formats and the rate-measurement models. Pure numpy, plus pyarrow for Parquet.

Schema (gyroid's turntable log, one row per sample)
---------------------------------------------------
``time_s`` [s], ``theta_deg`` [deg, commanded wave angle from X_in], ``table_rate_dps`` [deg/s,
turntable rate without the Earth rate, positive right-handed about the sensitive axis],
``temperature_c`` [degC], ``z_x``, ``z_y`` [output units; X reads −Ω, Y reads +Ω]. Optional:
``table_rate_measured_dps`` [deg/s], ``theta_measured_deg`` [deg].

Public functions
----------------
* `write_daq_csv` — write a schema log as a German DAQ program would (``;``, decimal comma,
  Latin-1, ISO 8601 time stamps, SI units, counts, a text column, shuffled columns) and return
  the matching column-map TOML text.
* `jittered_rate_log` — a `data_synth.realistic.turntable_log` whose logged table rate is a
  *measured* one (encoder noise, or a real wobble of the table that the outputs follow).
* `write_long_log` — a turntable log of any number of rows (e.g. 5·10⁷), CSV or Parquet, written
  chunk by chunk in bounded memory, deterministic for a seed and independent of ``chunk_rows``.
"""

from __future__ import annotations

import datetime as _dt
import inspect
import json
import math
import os

import numpy as np

from .realistic import TRUTH_PAPER, Noise, earth_rate_dps, products, steady_outputs, turntable_log

__all__ = [
    "COUNT_SCALE",
    "DAQ_COLUMNS",
    "LONG_LATITUDE_DEG",
    "NOISE_BLOCK_ROWS",
    "jittered_rate_log",
    "write_daq_csv",
    "write_long_log",
]

SCHEMA = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")

#: Output units per DAQ count: the DAQ logs counts = z / COUNT_SCALE, and the column map's
#: ``scale`` (= COUNT_SCALE) multiplies a count back into output units.
COUNT_SCALE = 2.5e-4

#: Schema column → (DAQ header, map unit or None for an output column). Every header is plain
#: Latin-1 text without ``;`` or quotes; ``Temp. Gehäuse [K]`` holds a non-ASCII character (ä,
#: byte 0xE4 in Latin-1, invalid as UTF-8).
DAQ_COLUMNS = {
    "time_s": ("Zeit", "iso"),
    "theta_deg": ("Winkel [rad]", "rad"),
    "table_rate_dps": ("Drehrate", "rad/s"),
    "temperature_c": ("Temp. Gehäuse [K]", "K"),
    "z_x": ("Kanal X", None),
    "z_y": ("Kanal Y", None),
    "table_rate_measured_dps": ("Drehrate gemessen", "rad/s"),
    "theta_measured_deg": ("Winkel gemessen [rad]", "rad"),
}

#: The remark column the reader must ignore (text; empty in most rows).
REMARK_COLUMN = "Bemerkung"

#: The order of the DAQ file's columns (shuffled relative to the schema); the optional measured
#: columns, when present, sit where they are listed.
DAQ_ORDER = ("time_s", "z_y", "REMARK", "temperature_c", "z_x", "table_rate_dps",
             "table_rate_measured_dps", "theta_deg", "theta_measured_deg")

#: Rows of white noise per random-number block in `write_long_log` (fixed, whatever chunk_rows).
NOISE_BLOCK_ROWS = 1_000_000

#: Latitude (deg) whose Earth rate `write_long_log` adds, as `realistic.turntable_log`'s default.
LONG_LATITUDE_DEG = 50.45

# Spawn keys of this module's random streams: SeedSequence(seed, spawn_key=(key, ...)). The
# realistic generator uses the children (0,)..(4,) of SeedSequence(seed); these keys differ.
_JITTER_KEY = 7_000_001
_LONG_KEY = 7_000_002


# ---------------------------------------------------------------------------------------------
# 1. German DAQ CSV
# ---------------------------------------------------------------------------------------------

def _num_strings(values: np.ndarray) -> list[str]:
    """Shortest round-trip (repr) decimal text of each float, positional, with a decimal comma.

    repr gives the shortest string that parses back to the same double (≤ 17 significant
    digits, so the round trip is exact). Values repr would write with an exponent (|x| < 1e-4 or
    ≥ 1e16) are rewritten positionally (numpy's ``format_float_positional(unique=True)``, also
    exact), so the file never holds ``e`` notation. ``60.0`` is written ``60,0``.
    """
    out = []
    for v in values.tolist():
        s = repr(v)
        if "e" in s or "E" in s:
            s = np.format_float_positional(v, unique=True, trim="0")
        out.append(s.replace(".", ","))
    return out


def _utc_offset_text(start: _dt.datetime) -> str:
    off = start.utcoffset()
    if off is None:
        raise ValueError("start_iso needs a UTC offset (e.g. +00:00)")
    total = int(off.total_seconds())
    if total % 60:
        raise ValueError("start_iso's UTC offset must be whole minutes")
    sign = "+" if total >= 0 else "-"
    hh, mm = divmod(abs(total) // 60, 60)
    return f"{sign}{hh:02d}:{mm:02d}"


def _toml_str(s: str) -> str:
    """A TOML basic string (JSON escapes are a subset of TOML's; non-ASCII kept as is)."""
    return json.dumps(s, ensure_ascii=False)


def _remarks(cols: dict[str, np.ndarray], n: int) -> list[str]:
    """Operator remarks: one at the first row and at every change of (θ, rate); empty elsewhere.

    Latin-1 text with commas, degree signs and umlauts, but never a ``;``.
    """
    out = [""] * n
    if n == 0:
        return out
    th, rate = cols["theta_deg"], cols["table_rate_dps"]
    change = np.flatnonzero((th[1:] != th[:-1]) | (rate[1:] != rate[:-1])) + 1
    out[0] = "Messbeginn, Prüfstand 2"
    for k, i in enumerate(change.tolist(), start=2):
        out[i] = f"Plateau {k}: Winkel {th[i]:g}° Drehrate {rate[i]:+g} °/s".replace(".", ",")
    return out


def write_daq_csv(cols: dict[str, np.ndarray], path, *, start_iso: str = "2026-03-01T08:00:00+00:00",
                  newline: str = "\r\n") -> str:
    """Write a schema log as a German lab's DAQ program would, and return its column-map TOML.

    ``cols``: the schema columns (``time_s`` s, ``theta_deg`` deg, ``table_rate_dps`` deg/s,
    ``temperature_c`` degC, ``z_x``, ``z_y`` output units), e.g. `realistic.turntable_log`'s dict;
    the optional ``table_rate_measured_dps`` (deg/s) and ``theta_measured_deg`` (deg) are written
    too when present. Any other column is an error.

    The file (``path``):

    * Latin-1 (ISO-8859-1) encoding, ``;`` delimiter, decimal comma, ``newline`` line ends (CRLF
      by default, as a Windows DAQ PC writes), one header line, no quoting (no field holds a ``;``).
    * Columns (order shuffled relative to the schema: see ``DAQ_ORDER``):

      ==================  ==========================  ============================================
      schema column       DAQ header                  logged value
      ==================  ==========================  ============================================
      time_s              ``Zeit``                    ISO 8601 time stamp with microseconds and
                                                      the UTC offset of ``start_iso``:
                                                      start_iso + time_s, rounded to the nearest
                                                      µs, e.g. ``2026-03-01T08:00:00.010000+00:00``
      theta_deg           ``Winkel [rad]``            θ in radians (``math.radians``)
      table_rate_dps      ``Drehrate`` (no unit)      rate in rad/s
      temperature_c       ``Temp. Gehäuse [K]``       temperature in kelvin (degC + 273.15)
      z_x, z_y            ``Kanal X``, ``Kanal Y``    counts = z / COUNT_SCALE (2.5e-4), written
                                                      as floats at full precision (not rounded)
      (measured)          ``Drehrate gemessen``,      rad/s, rad
                          ``Winkel gemessen [rad]``
      —                   ``Bemerkung``               free text to be ignored (mostly empty)
      ==================  ==========================  ============================================

    * Numbers at repr precision (shortest round-trip text, ≤ 17 significant digits, never in
      exponent notation), so converting back loses only the unit conversion's rounding
      (< 1e-12 relative; the kelvin offset costs ~6e-14 °C absolute).

    Returns the column map, TOML text in the reader's documented format::

        delimiter = ";"
        decimal = ","
        encoding = "latin-1"
        [columns]
        time_s = { name = "Zeit", unit = "iso" }
        ...
        z_x = { name = "Kanal X", scale = 0.00025 }

    (schema column → header name and unit of the logged values; ``scale`` multiplies an output
    column). The TOML text itself is Unicode (write it as UTF-8, as TOML requires).
    """
    missing = [c for c in SCHEMA if c not in cols]
    if missing:
        raise KeyError(f"missing schema columns: {missing}")
    unknown = [c for c in cols if c not in DAQ_COLUMNS]
    if unknown:
        raise KeyError(f"columns this DAQ cannot write: {unknown}")
    data = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in cols.items()}
    n = data["time_s"].size
    for k, v in data.items():
        if v.size != n:
            raise ValueError(f"column {k} has {v.size} rows, time_s has {n}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"column {k} holds a non-finite value")

    start = _dt.datetime.fromisoformat(start_iso)
    offset = _utc_offset_text(start)
    base = np.datetime64(start.replace(tzinfo=None), "us")
    us = np.rint(data["time_s"] * 1e6).astype(np.int64)
    stamps = np.datetime_as_string(base + us.astype("timedelta64[us]"), unit="us")
    text: dict[str, list[str]] = {"time_s": [s + offset for s in stamps.tolist()]}

    conv = {
        "theta_deg": np.radians,
        "theta_measured_deg": np.radians,
        "table_rate_dps": np.radians,
        "table_rate_measured_dps": np.radians,
        "temperature_c": lambda c: c + 273.15,
        "z_x": lambda z: z / COUNT_SCALE,
        "z_y": lambda z: z / COUNT_SCALE,
    }
    for k, v in data.items():
        if k != "time_s":
            text[k] = _num_strings(conv[k](v))
    text["REMARK"] = _remarks(data, n)

    order = [k for k in DAQ_ORDER if k in text]
    header = [REMARK_COLUMN if k == "REMARK" else DAQ_COLUMNS[k][0] for k in order]
    with open(path, "w", encoding="latin-1", newline="") as f:
        f.write(";".join(header) + newline)
        rows = zip(*(text[k] for k in order))
        f.writelines(";".join(r) + newline for r in rows)

    lines = ['delimiter = ";"', 'decimal = ","', 'encoding = "latin-1"', "[columns]"]
    for k in (*SCHEMA, "table_rate_measured_dps", "theta_measured_deg"):
        if k not in data:
            continue
        name, unit = DAQ_COLUMNS[k]
        if unit is None:
            lines.append(f"{k} = {{ name = {_toml_str(name)}, scale = {COUNT_SCALE!r} }}")
        else:
            lines.append(f"{k} = {{ name = {_toml_str(name)}, unit = {_toml_str(unit)} }}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# 2. Measured table rate
# ---------------------------------------------------------------------------------------------

def _turntable_defaults() -> dict:
    return {k: p.default for k, p in inspect.signature(turntable_log).parameters.items()
            if p.default is not inspect.Parameter.empty}


def jittered_rate_log(*, seed, jitter_dps: float = 0.01, mode: str = "encoder", keep_commanded: bool = False,
                      **turntable_kwargs) -> dict[str, np.ndarray]:
    """A `realistic.turntable_log` whose logged table rate is a measured one.

    ``turntable_log(seed=seed, **turntable_kwargs)`` gives the commanded log (all its options:
    truth, sample_rate_hz, dwell_s, latitude_deg, noise, settling, sf, sign, swap_channels,
    trim_s). Then, with e_i independent standard normal per (kept) row, drawn from this module's
    own stream ``default_rng(SeedSequence(seed, spawn_key=(7000001,)))`` (independent of the five
    streams turntable_log draws from ``SeedSequence(seed)``; ``seed`` an int or ints, as there):

    * ``mode="encoder"``: the table turns exactly at the commanded rate, the outputs are
      turntable_log's unchanged, and the logged rate [deg/s] is commanded + ``jitter_dps``·e_i
      (white encoder / rate-measurement noise).
    * ``mode="wobble"``: the table really turns at commanded + w_i, w_i = ``jitter_dps``·e_i
      (zero-mean white wobble, deg/s, in the logged rate's frame); the logged rate is that true
      rate exactly, and the outputs follow it instantaneously (no settling on the wobble):
      z_c += w_i · SF_c,i for each channel, where SF_c,i [output per deg/s] is the local scale
      factor, the central finite difference (step 1e-3 deg/s) of
      ``realistic.steady_outputs(truth, θ_i, Ω_eff(Ω_i))`` with respect to Ω at the commanded
      total rate Ω_i = sign·commanded_i + Ω_E sin φ (``realistic.earth_rate_dps(latitude_deg)``,
      added as turntable_log does), Ω_eff = ``sf.apply`` when a rate nonlinearity ``sf`` is given
      (identity otherwise). For the linear model SF_x = −2 k_D_y sin 2θ, SF_y = +2 k_D_x cos 2θ
      (X reads −Ω, Y reads +Ω). With ``sign=-1`` the gyro sees −w_i; with ``swap_channels`` the
      scale factors are swapped with the columns. The wobble is linearised (exact for the linear
      model, O(w²) otherwise).

    ``keep_commanded``: False → ``table_rate_dps`` holds the measured rate; True →
    ``table_rate_dps`` keeps the commanded rate and ``table_rate_measured_dps`` holds the measured
    one. Returns the dict of float64 columns (schema order, the measured column last).
    """
    if not (jitter_dps >= 0 and math.isfinite(jitter_dps)):
        raise ValueError("jitter_dps must be finite and >= 0")
    if mode not in ("encoder", "wobble"):
        raise ValueError(f"mode must be 'encoder' or 'wobble', got {mode!r}")
    cols = turntable_log(seed=seed, **turntable_kwargs)
    commanded = cols["table_rate_dps"].copy()
    n = commanded.size
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_JITTER_KEY,)))
    delta = float(jitter_dps) * rng.standard_normal(n)
    measured = commanded + delta

    if mode == "wobble":
        kw = {**_turntable_defaults(), **turntable_kwargs}
        truth, sign, sf = kw["truth"], int(kw["sign"]), kw["sf"]
        omega = sign * commanded + earth_rate_dps(kw["latitude_deg"])
        theta = cols["theta_deg"]

        def out(w):
            return steady_outputs(truth, theta, w if sf is None else sf.apply(w))

        h = 1e-3
        (xp, yp), (xm, ym) = out(omega + h), out(omega - h)
        sf_x, sf_y = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
        if kw["swap_channels"]:
            sf_x, sf_y = sf_y, sf_x
        cols["z_x"] = cols["z_x"] + sign * delta * sf_x
        cols["z_y"] = cols["z_y"] + sign * delta * sf_y

    if keep_commanded:
        cols["table_rate_dps"] = commanded
        cols["table_rate_measured_dps"] = measured
    else:
        cols["table_rate_dps"] = measured
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in cols.items()}


# ---------------------------------------------------------------------------------------------
# 3. Long logs, chunked
# ---------------------------------------------------------------------------------------------

_LONG_THETAS = np.arange(40) * 4.5          # deg: 0, 4.5, ..., 175.5 (realistic's default)
_LONG_RATES = np.array([60.0, -60.0])       # deg/s: each angle at +60, then −60
_CSV_BATCH = 250_000                         # rows formatted per string (bounds the text in memory)


class _NoiseBlocks:
    """Standard normals (rows, 2) in fixed blocks of NOISE_BLOCK_ROWS rows.

    Block b comes from ``default_rng(SeedSequence(seed, spawn_key=(7000002, b)))``; the last block
    of a log draws only the rows it needs (the first rows of a full draw: the same numbers). Rows
    [a, b) are therefore the same whatever chunks ask for them. Caches the last block.
    """

    def __init__(self, seed, n_rows: int):
        self.seed, self.n_rows = seed, n_rows
        self._b, self._e = None, None

    def _block(self, b: int) -> np.ndarray:
        if b != self._b:
            rows = min(NOISE_BLOCK_ROWS, self.n_rows - b * NOISE_BLOCK_ROWS)
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(_LONG_KEY, b)))
            self._b, self._e = b, rng.standard_normal((rows, 2))
        return self._e

    def rows(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b) of the log's standard normals, shape (b - a, 2) (a view when in one block)."""
        blk = a // NOISE_BLOCK_ROWS
        if (b - 1) // NOISE_BLOCK_ROWS == blk:
            lo = a - blk * NOISE_BLOCK_ROWS
            return self._block(blk)[lo:lo + b - a]
        out = np.empty((b - a, 2))
        i = a
        while i < b:
            blk = i // NOISE_BLOCK_ROWS
            lo = i - blk * NOISE_BLOCK_ROWS
            hi = min(b - blk * NOISE_BLOCK_ROWS, NOISE_BLOCK_ROWS)
            out[i - a:i - a + hi - lo] = self._block(blk)[lo:hi]
            i += hi - lo
        return out


def write_long_log(path, n_rows: int, *, fmt: str = "csv", chunk_rows: int = 1_000_000, seed=0,
                   sample_rate_hz: float = 1000.0, dwell_s: float = 30.0) -> dict:
    """Write a turntable log of exactly ``n_rows`` rows, chunk by chunk, in bounded memory.

    Plan: plateaus of m = round(dwell_s · sample_rate_hz) samples, cycling over the 80 set points
    (θ, rate) = (0°, +60), (0°, −60), (4.5°, +60), …, (175.5°, −60) deg, deg/s (each of the 40
    angles 0, 4.5, …, 175.5 once at +60 °/s then at −60 °/s: realistic.turntable_log's order),
    repeated as often as n_rows needs; the last plateau may be cut short. Row i (0-based):
    plateau p = i // m, set point p mod 80, ``time_s`` = i / sample_rate_hz [s] (continuous),
    ``temperature_c`` = 25 degC.

    Outputs: ``realistic.steady_outputs(TRUTH_PAPER, θ, rate + earth_rate_dps(50.45))`` (the
    paper truth, sidereal Earth rate's vertical component at 50.45° N added to the table rate, as
    turntable_log does by default; the logged ``table_rate_dps`` is the table rate alone), plus
    white Gaussian noise of realistic's default size ``Noise()``: σ_x = 3.0e-4, σ_y = 3.2e-4
    output units per sample, correlation ρ = 0.64, built as turntable_log builds it
    (z_x += σ_x e₀, z_y += σ_y (ρ e₀ + √(1−ρ²) e₁)). Noise-free, the first 80·m rows equal
    ``turntable_log(seed=…, sample_rate_hz=…, dwell_s=…, noise=None)``; the noise draw differs.

    Randomness: the standard normals come in fixed blocks of NOISE_BLOCK_ROWS (10⁶) rows, block b
    from ``default_rng(SeedSequence(seed, spawn_key=(7000002, b)))``, whatever ``chunk_rows``: the
    values are deterministic for ``seed`` and independent of ``chunk_rows`` (the CSV is
    byte-identical; the Parquet row groups follow the chunks).

    ``fmt="csv"``: ASCII, ``,`` delimiter, ``\\n`` line ends, header
    ``time_s,theta_deg,table_rate_dps,temperature_c,z_x,z_y``, every number ``"%.10g"`` (10
    significant digits; time stays exact to 1e-10 relative). ``fmt="parquet"``: a
    ``pyarrow.parquet.ParquetWriter`` file (default compression), the six float64 columns, one
    row group per chunk, no extra metadata.

    Memory does not grow with n_rows. CSV: the text is formatted in batches of 250 000 rows
    whatever chunk_rows (which only sets how often the file is appended to): ≈ 100 MB above the
    ≈ 120 MB of Python + numpy + scipy (measured peak RSS 221 MB for 3·10⁶ and 10⁷ rows).
    Parquet: a row group is built whole, ≈ 135 bytes per chunk row above the ≈ 180 MB of the
    libraries with pyarrow (peak RSS 313 MB at chunk_rows = 10⁶, 282 MB at 4.5·10⁵); lower
    chunk_rows for a tighter bound. Dictionary encoding is on only for the set-point columns.

    Returns facts: path, fmt, rows, plateaus (started, the last may be partial),
    complete_plateaus, samples_per_plateau, plan_plateaus (80), chunks, chunk_rows,
    noise_block_rows, seed, sample_rate_hz, dwell_s, duration_s (n_rows / fs), temperature_c,
    latitude_deg, earth_rate_dps, noise (sigma_x, sigma_y, rho), truth (the six products) and
    bytes (file size).
    """
    n_rows = int(n_rows)
    chunk_rows = int(chunk_rows)
    if n_rows < 0:
        raise ValueError("n_rows must be >= 0")
    if chunk_rows < 1:
        raise ValueError("chunk_rows must be >= 1")
    if fmt not in ("csv", "parquet"):
        raise ValueError(f"fmt must be 'csv' or 'parquet', got {fmt!r}")
    fs = float(sample_rate_hz)
    if not (fs > 0 and math.isfinite(fs)):
        raise ValueError("sample_rate_hz must be finite and > 0")
    m = int(round(dwell_s * fs))
    if m < 1:
        raise ValueError("dwell_s is shorter than one sample")

    truth = products(TRUTH_PAPER)
    earth = earth_rate_dps(LONG_LATITUDE_DEG)
    noise = Noise()
    sx, sy, rho = noise.sigma_x, noise.sigma_y, noise.rho
    temp_c = 25.0
    plan_theta = np.repeat(_LONG_THETAS, _LONG_RATES.size)
    plan_rate = np.tile(_LONG_RATES, _LONG_THETAS.size)
    n_plan = plan_theta.size
    plan_zx, plan_zy = steady_outputs(truth, plan_theta, plan_rate + earth)
    plan_mid = np.array([("%.10g,%.10g,%.10g," % (th, r, temp_c)) for th, r in zip(plan_theta, plan_rate)],
                        dtype=object)
    blocks = _NoiseBlocks(seed, n_rows)
    names = list(SCHEMA)

    def chunk(a: int, b: int):
        """Rows [a, b): time_s, set-point index (int16), z_x, z_y; built in place to bound memory."""
        t = np.arange(a, b, dtype=np.float64)  # exact integers a, ..., b-1
        t /= fs
        p0, p1 = a // m, (b - 1) // m
        counts = np.full(p1 - p0 + 1, m, dtype=np.int64)
        counts[0] -= a - p0 * m
        counts[-1] -= (p1 + 1) * m - b
        k = np.repeat((np.arange(p0, p1 + 1) % n_plan).astype(np.int16), counts)
        e = blocks.rows(a, b)
        zx = plan_zx[k]
        zx += sx * e[:, 0]
        zy = plan_zy[k]
        zy += sy * (rho * e[:, 0] + math.sqrt(1.0 - rho * rho) * e[:, 1])
        return t, k, zx, zy

    n_chunks = 0
    if fmt == "csv":
        with open(path, "w", encoding="ascii", newline="\n") as f:
            f.write(",".join(names) + "\n")
            for a in range(0, n_rows, chunk_rows):
                b = min(a + chunk_rows, n_rows)
                for s in range(a, b, _CSV_BATCH):  # the text is built per batch; bytes do not depend on it
                    t, k, zx, zy = chunk(s, min(s + _CSV_BATCH, b))
                    f.write("".join(map("%.10g,%s%.10g,%.10g\n".__mod__,
                                        zip(t.tolist(), plan_mid[k].tolist(), zx.tolist(), zy.tolist()))))
                    del t, k, zx, zy
                n_chunks += 1
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        schema = pa.schema([(c, pa.float64()) for c in names])
        # Dictionary encoding only for the few-valued set-point columns: on the noisy columns it
        # costs memory (and file size) for nothing.
        with pq.ParquetWriter(path, schema, use_dictionary=["theta_deg", "table_rate_dps", "temperature_c"]) as w:
            for a in range(0, n_rows, chunk_rows):
                b = min(a + chunk_rows, n_rows)
                t, k, zx, zy = chunk(a, b)
                arrays = [t, plan_theta[k], plan_rate[k], np.full(b - a, temp_c), zx, zy]
                del t, zx, zy
                table = pa.Table.from_arrays([pa.array(x) for x in arrays], schema=schema)
                del arrays
                w.write_table(table, row_group_size=b - a)
                del table
                n_chunks += 1

    return {
        "path": os.fspath(path),
        "fmt": fmt,
        "rows": n_rows,
        "plateaus": -(-n_rows // m),
        "complete_plateaus": n_rows // m,
        "samples_per_plateau": m,
        "plan_plateaus": n_plan,
        "chunks": n_chunks,
        "chunk_rows": chunk_rows,
        "noise_block_rows": NOISE_BLOCK_ROWS,
        "seed": seed,
        "sample_rate_hz": fs,
        "dwell_s": float(dwell_s),
        "duration_s": n_rows / fs,
        "temperature_c": temp_c,
        "latitude_deg": LONG_LATITUDE_DEG,
        "earth_rate_dps": earth,
        "noise": {"sigma_x": sx, "sigma_y": sy, "rho": rho},
        "truth": truth,
        "bytes": os.path.getsize(path),
    }

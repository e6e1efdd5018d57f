"""All file access of gyroid: reading and validating CSV logs, writing outputs atomically.

Turntable / thermal log schema (one row per sample, header on line 1, comma separated):

================  =======  ======================================================================
column            unit     meaning
================  =======  ======================================================================
``time_s``        s        sample time; strictly increasing within a file
``theta_deg``     °        commanded wave angle from X_in (mechanical)
``table_rate_dps`` °/s     turntable rate, without the Earth rate (positive: right-handed about
                           the sensitive axis)
``temperature_c`` °C       device temperature
``z_x``, ``z_y``  output   demodulated channel outputs
================  =======  ======================================================================

Ring-down logs (`gyroid fit --ringdown`): ``record, time_s, theta_deg, temperature_c, x_out, y_out``, one
record per free decay, x_out/y_out the demodulated in-phase pickoff amplitudes. Whole-angle logs
(``--whole-angle``): ``time_s, table_rate_dps, temperature_c, x_out, y_out``.

Static noise records (`gyroid noise`) have the same columns, θ and table rate constant, and may add
``vibration_g`` [g] and ``vibration_hz`` [Hz] (0 g: no vibration) to label vibration conditions.

Extra columns are allowed and ignored. Every problem found is raised as `InputError` naming the
file and the 1-based line of the file (the header is line 1).
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import io
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError

TURNTABLE_COLUMNS = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")

# Physical plausibility limits: values outside are rejected as impossible, not clipped.
LIMITS = {
    "theta_deg": (-720.0, 720.0, "a wave angle beyond ±720°"),
    "table_rate_dps": (-20000.0, 20000.0, "a table rate beyond ±20000 °/s"),
    "temperature_c": (-273.15, 500.0, "a temperature below absolute zero or above 500 °C"),
    "vibration_g": (0.0, 1000.0, "a vibration amplitude below 0 or above 1000 g"),
    "vibration_hz": (0.0, 1e6, "a vibration frequency below 0 or above 1 MHz"),
    "dwell_s": (1e-6, 1e7, "a plateau dwell that is not positive or longer than 10^7 s"),
}


@dataclass(frozen=True)
class Log:
    """Columns of one or more concatenated logs, as float64 arrays, with their provenance.

    ``file_index[i]`` indexes ``files`` for row i; ``line[i]`` is its 1-based line in that file.
    """

    files: tuple[str, ...]
    sha256: tuple[str, ...]
    columns: dict[str, np.ndarray]
    file_index: np.ndarray
    line: np.ndarray

    def __len__(self) -> int:
        return len(self.file_index)

    @classmethod
    def from_columns(cls, columns: dict, name: str = "<memory>") -> "Log":
        """A log held in memory (e.g. from `data_synth`), as if read from one file named `name`."""
        n = len(columns["time_s"])
        cols = {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()}
        return cls((name,), ("-",), cols, np.zeros(n, dtype=np.int64), np.arange(2, n + 2))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]


def _decode(path: Path, raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise InputError(path, line, "not UTF-8 text (is this a binary file?)") from None


def _header(path: Path, text: str, required: tuple[str, ...]) -> list[str]:
    first = text.split("\n", 1)[0].rstrip("\r")
    names = [c.strip() for c in next(csv.reader([first]))]
    if len(names) == 1:
        for delim, label in ((";", "';'"), ("\t", "a tab"), ("|", "'|'"), (" ", "spaces")):
            if delim in first.strip():
                raise InputError(path, 1, f"wrong delimiter: the header is split by {label}, expected ','")
    seen = set()
    for n in names:
        if n in seen:
            raise InputError(path, 1, f"duplicate column {n!r}")
        seen.add(n)
    for n in required:
        if n not in names:
            close = difflib.get_close_matches(n, names, n=1, cutoff=0.6)
            hint = f" (found {close[0]!r}: misnamed?)" if close else f" (columns: {', '.join(names)})"
            raise InputError(path, 1, f"missing column {n!r}{hint}")
    return names


def _parse(path: Path, text: str, required: tuple[str, ...]):
    import pandas as pd

    try:
        df = pd.read_csv(
            io.StringIO(text), skip_blank_lines=False, skipinitialspace=True, engine="c", low_memory=False,
        )
    except pd.errors.ParserError as err:
        msg = str(err)
        m = re.search(r"line (\d+), saw (\d+)", msg)
        if m:
            raise InputError(path, int(m.group(1)), f"row has {m.group(2)} fields, the header has fewer") from None
        raise InputError(path, None, f"cannot parse CSV: {msg}") from None
    df = df[list(required)]
    # Trailing blank lines are harmless; interior ones are reported below.
    blank = df.isna().all(axis=1).to_numpy()
    n = len(blank)
    while n and blank[n - 1]:
        n -= 1
    df = df.iloc[:n]
    if n == 0:
        raise InputError(path, 2, "no data rows after the header")
    cols = {}
    for name in required:
        col = df[name]
        if col.dtype == object or str(col.dtype).startswith(("str", "string")):
            num = pd.to_numeric(col, errors="coerce")
            bad = num.isna() & col.notna() & (col.astype(str).str.strip() != "")
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise InputError(path, i + 2, f"column {name!r}: {str(col.iloc[i])!r} is not a number")
            col = num
        values = col.to_numpy(dtype=np.float64, na_value=np.nan)
        nan = np.isnan(values)
        if nan.any():
            i = int(np.argmax(nan))
            what = "empty line" if blank[i] else f"column {name!r} is empty or NaN"
            raise InputError(path, i + 2, what)
        inf = ~np.isfinite(values)
        if inf.any():
            i = int(np.argmax(inf))
            raise InputError(path, i + 2, f"column {name!r} is not finite ({values[i]})")
        if name in LIMITS:
            lo, hi, what = LIMITS[name]
            out = (values < lo) | (values > hi)
            if out.any():
                i = int(np.argmax(out))
                raise InputError(path, i + 2, f"column {name!r} = {values[i]:g} is impossible ({what})")
        cols[name] = values
    if "time_s" in cols:
        dt = np.diff(cols["time_s"])
        bad = dt <= 0
        if bad.any():
            i = int(np.argmax(bad)) + 1
            how = "repeats" if dt[i - 1] == 0 else "goes backwards"
            raise InputError(path, i + 2, f"time_s {how} ({cols['time_s'][i]:g} after {cols['time_s'][i - 1]:g})")
    return cols


def read_log(paths, required: tuple[str, ...] = TURNTABLE_COLUMNS, optional: tuple[str, ...] = ()) -> Log:
    """Read, validate and concatenate CSV logs; raise `InputError` on the first problem found.

    Columns in `optional` are read (and validated) where the first file has them; every further
    file must then have them too.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("<command line>", None, "no log file given")
    files, hashes, parts, idx, lines = [], [], [], [], []
    for j, path in enumerate(paths):
        try:
            raw = path.read_bytes()
        except IsADirectoryError:
            raise InputError(path, None, "is a directory, not a CSV file") from None
        except OSError as err:
            raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None
        text = _decode(path, raw)
        if not text.strip():
            raise InputError(path, 1, "empty file")
        names = _header(path, text, required)
        if j == 0:
            required = tuple(required) + tuple(c for c in optional if c in names)
        else:
            _header(path, text, required)
        cols = _parse(path, text, required)
        n = len(next(iter(cols.values())))
        files.append(str(path))
        hashes.append(hashlib.sha256(raw).hexdigest())
        parts.append(cols)
        idx.append(np.full(n, j, dtype=np.int64))
        lines.append(np.arange(2, n + 2, dtype=np.int64))
    columns = {c: np.concatenate([p[c] for p in parts]) for c in required}
    return Log(tuple(files), tuple(hashes), columns, np.concatenate(idx), np.concatenate(lines))


# ---------------------------------------------------------------------------------------------
# Writing: everything goes to a temporary sibling first and is moved into place at the end.


def write_atomic(path, data: bytes | str) -> None:
    """Write one file atomically: a temporary file in the same folder, then `os.replace`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_outputs(out_dir, files: dict[str, bytes | str]) -> list[Path]:
    """Write a set of output files into `out_dir` so that none is left half-written.

    All files are first written to a hidden staging folder beside `out_dir`; only when every
    one is complete are they moved into place.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        for name, data in files.items():
            (stage / name).write_bytes(data.encode() if isinstance(data, str) else data)
        out_dir.mkdir(exist_ok=True)
        written = []
        for name in files:
            os.replace(stage / name, out_dir / name)
            written.append(out_dir / name)
        return written
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def to_json(obj) -> str:
    """JSON text with numpy / JAX scalars and arrays converted, NaN written as null."""

    def conv(o):
        if isinstance(o, dict):
            return {str(k): conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if hasattr(o, "tolist") and not isinstance(o, (str, bytes)):
            return conv(o.tolist())
        if isinstance(o, float) and not np.isfinite(o):
            return None
        return o

    return json.dumps(conv(obj), indent=2, allow_nan=False) + "\n"


def csv_text(columns: dict[str, np.ndarray], float_format: str = "%.10g") -> str:
    """CSV text from equal-length columns (pandas writer)."""
    import pandas as pd

    return pd.DataFrame(columns).to_csv(index=False, float_format=float_format, lineterminator="\n")


def figure_png(fig) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _read_json(path, default_name: str | None, what: str):
    """(path, parsed JSON) of a gyroid output file, or of `default_name` inside a folder; `InputError` otherwise."""
    path = Path(path)
    if default_name and path.is_dir():
        path = path / default_name
    try:
        return path, json.loads(path.read_text())
    except OSError as err:
        raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(path, getattr(err, "lineno", None), f"not a JSON {what} ({err})") from None


def read_lut(path) -> dict:
    """A table written by `gyroid lut` (lut.json): columns as numpy arrays, plus ``metadata``."""
    path, doc = _read_json(path, None, "lookup table")
    cols = doc.get("columns") if isinstance(doc, dict) else None
    need = ("temperature_c", "theta_b_deg", "scale_factor_per_dps", "raw_bias_theta0_dps")
    if not isinstance(cols, dict) or any(k not in cols for k in need):
        raise InputError(path, None, f"not a gyroid lookup table: needs columns {', '.join(need)}")
    table = {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}
    if len(table["temperature_c"]) < 2 or np.any(np.diff(table["temperature_c"]) <= 0):
        raise InputError(path, None, "temperature_c must increase, with two or more rows")
    table["metadata"] = doc.get("metadata", {})
    return table


def read_fit(path):
    """A fit written by `gyroid fit` (fit.json, or the folder holding it) as a `gyroid.fitted.FittedDevice`."""
    from .fitted import from_fit_document

    path, doc = _read_json(path, "fit.json", "fit document")
    if not isinstance(doc, dict) or "products" not in doc:
        raise InputError(path, None, "not a gyroid fit.json (no 'products' section)")
    try:
        return from_fit_document(doc, str(path))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(path, None, f"fit.json lacks the temperature model gyroid needs ({err}); "
                                     "refit with this version of `gyroid fit`") from None


def read_noise(path) -> dict:
    """A result written by `gyroid noise` (noise.json, or its folder), as a dict."""
    path, doc = _read_json(path, "noise.json", "noise document")
    if not isinstance(doc, dict) or "X+Y" not in doc.get("channels", {}) or "record" not in doc:
        raise InputError(path, None, "not a gyroid noise.json (needs channels.X+Y and record)")
    return doc


def read_posterior_devices(path, max_samples: int | None = None, seed: int = 0) -> list:
    """Posterior samples of a `gyroid mcmc` run (its folder or chain.npz) as `gyroid.fitted.FittedDevice`s.

    With `max_samples`, a random subset of that size (seeded) is returned.
    """
    from .fitted import FittedDevice
    from .temperature import TemperatureModel

    path = Path(path)
    if path.is_dir():
        path = path / "chain.npz"
    try:
        z = np.load(path, allow_pickle=False)
        coef = np.asarray(z["coef_samples"], np.float64)
        tm = TemperatureModel(**json.loads(str(z["temperature_model"])))
    except (OSError, ValueError) as err:
        raise InputError(path, None, f"cannot read the chain store ({err})") from None
    except KeyError:
        raise InputError(path, None, "no posterior samples stored here: rerun gyroid mcmc with this version") from None
    if coef.ndim != 3 or coef.shape[1:] != (6, tm.n_basis) or len(coef) == 0:
        raise InputError(path, None, f"coefficient samples of shape {coef.shape} do not match the temperature model")
    if max_samples is not None and len(coef) > max_samples:
        coef = coef[np.sort(np.random.default_rng(seed).choice(len(coef), max_samples, replace=False))]
    return [FittedDevice(str(path), tm, c, {}, None, 0.0, None, (tm.t_lo_c, tm.t_hi_c)) for c in coef]

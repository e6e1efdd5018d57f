"""All file access of gyroid: reading and validating logs and documents, writing result sets atomically.

The schemas of the logs are in `gyroid.log`. Every problem found is raised as `InputError` naming the
file and the 1-based line of the file (the header is line 1) or the key.
"""

from __future__ import annotations

import csv
import ctypes
import difflib
import glob
import hashlib
import io
import json
import os
import re
import shutil
import tomllib
import threading
from pathlib import Path

import numpy as np

from .errors import InputError, OptionError
from .log import LIMITS, TURNTABLE_COLUMNS, Log

def _decode(path: Path, raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise InputError(path, line, "not UTF-8 text (is this a binary file?)") from None


OUTPUT_COLUMNS = ("z_x", "z_y", "x_out", "y_out")
GLITCH_FACTOR = 1e6
"""An output sample this many times the column's spread (median absolute deviation) from its median is a
logging glitch, not a measurement (a real excursion is never 10⁶ MADs)."""


def _line_endings(path: Path, text: str) -> None:
    """Refuse a lone carriage return (classic-Mac line endings, or a stray \\r): lines would run together."""
    i = text.find("\r")
    while i >= 0 and text[i + 1: i + 2] == "\n":
        i = text.find("\r", i + 2)
    if i >= 0:
        line = text.count("\n", 0, i) + 1
        raise InputError(path, line, "a carriage return (\\r) not followed by a newline: unsupported line ending "
                                     "(save the file with LF or CRLF line endings)")


def _header(path: Path, text: str, required: tuple[str, ...]) -> list[str]:
    if text.lstrip()[:1] in ("{", "["):
        raise InputError(path, 1, "this is a JSON document, not a CSV log (give the log the result was made from)")
    first = text.split("\n", 1)[0].rstrip("\r")
    try:
        names = [c.strip() for c in next(csv.reader([first]))]
    except (csv.Error, StopIteration) as err:
        raise InputError(path, 1, f"cannot read the header ({err})") from None
    if len(names) == 1:
        for delim, label in ((";", "';'"), ("\t", "a tab"), ("|", "'|'"), (" ", "spaces")):
            if delim in first.strip():
                raise InputError(path, 1, f"wrong delimiter: the header is split by {label}, expected ','")
    seen = set()
    for n in names:
        if n in seen:
            raise InputError(path, 1, f"duplicate column {n!r}")
        seen.add(n)
    missing = [n for n in required if n not in names]
    if missing:
        hints = []
        for n in missing:
            close = difflib.get_close_matches(n, [c for c in names if c not in required], n=1, cutoff=0.6)
            hints.append(f"{n!r}" + (f" (found {close[0]!r}: misnamed?)" if close else ""))
        what = "missing column" if len(missing) == 1 else f"{len(missing)} missing columns:"
        raise InputError(path, 1, f"{what} {', '.join(hints)} (columns: {', '.join(names)})")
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
    df.columns = [str(c).strip() for c in df.columns]      # pandas keeps a trailing space or tab in a name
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
            try:
                num = pd.to_numeric(col, errors="coerce")
            except (OverflowError, TypeError, ValueError):          # an integer of hundreds of digits
                num = pd.Series([_as_float(v) if str(v).strip() else np.nan for v in col], index=col.index)
            bad = num.isna() & col.notna() & (col.astype(str).str.strip() != "")
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise InputError(path, i + 2, f"column {name!r}: {str(col.iloc[i])!r} is not a number")
            col = num
        try:
            values = col.to_numpy(dtype=np.float64, na_value=np.nan)
        except (OverflowError, TypeError, ValueError):        # an integer of hundreds of digits
            values = np.array([_as_float(v) for v in col], dtype=np.float64)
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
        if name in OUTPUT_COLUMNS and n > 1:
            _glitches(path, name, values)
        cols[name] = values
    if "time_s" in cols:
        dt = np.diff(cols["time_s"])
        bad = dt <= 0
        if "record" in cols:            # ring-down loggers restart the clock in every record
            bad &= np.diff(cols["record"]) == 0
        if bad.any():
            i = int(np.argmax(bad)) + 1
            how = "repeats" if dt[i - 1] == 0 else "goes backwards"
            raise InputError(path, i + 2, f"time_s {how} ({cols['time_s'][i]:g} after {cols['time_s'][i - 1]:g})")
    return cols


def _as_float(v) -> float:
    try:
        return float(v)
    except (OverflowError, TypeError, ValueError):
        return float("inf")


def _glitches(path: Path, name: str, values: np.ndarray) -> None:
    """A constant output column, or one sample `GLITCH_FACTOR` spreads from the rest: `InputError` on its line."""
    if np.all(values == values[0]):
        raise InputError(path, 2, f"column {name!r} is constant (every value {values[0]:g}): the channel was not "
                                  "recorded")
    med = np.median(values)
    mad = np.median(np.abs(values - med))
    if mad > 0:
        far = np.abs(values - med) > GLITCH_FACTOR * mad
        if far.any():
            i = int(np.argmax(far))
            raise InputError(path, i + 2, f"column {name!r} = {values[i]:g} is {abs(values[i] - med) / mad:.2g} times "
                                          "the column's spread from its median: a logging glitch (remove the line)")


def parse_log(raw: bytes, path, required: tuple[str, ...] = TURNTABLE_COLUMNS, optional: tuple[str, ...] = ()) -> dict:
    """The validated columns (name → finite float64 array) of one CSV log's bytes; `InputError` naming `path`
    and the line on the first problem. Columns of `optional` are included where the header has them."""
    path = Path(path)
    text = _decode(path, raw)
    if not text.strip():
        raise InputError(path, 1, "empty file")
    _line_endings(path, text)
    names = _header(path, text, required)
    required = tuple(required) + tuple(c for c in optional if c in names)
    return _parse(path, text, required)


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
        cols = parse_log(raw, path, required, optional if j == 0 else ())
        if j == 0:
            required = tuple(cols)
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


STAGE_TAG = ".gyroid-stage-"

PENDING: set[Path] = set()
"""Staging folders and temporary files this process is writing: what an interrupt must remove."""
COMMIT = threading.Lock()
"""Held while a staged result replaces the old one (the renames): an interrupt waits for it, so that it
never lands between two renames."""


def discard_pending() -> None:
    """Remove every staging folder and temporary file of this process (the interrupt handler's cleanup)."""
    with COMMIT:
        for p in list(PENDING):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        PENDING.clear()


def write_atomic(path, data: bytes | str) -> None:
    """Write one file atomically: a temporary file in the same folder, then `os.replace`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}{STAGE_TAG}{os.getpid()}.tmp"
    PENDING.add(tmp)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.chmod(tmp, 0o666 & ~_umask())
        with COMMIT:
            os.replace(tmp, path)
            PENDING.discard(tmp)
    finally:
        if tmp in PENDING:
            tmp.unlink(missing_ok=True)
            PENDING.discard(tmp)


def _stage_name(out: Path, what: str) -> Path:
    return out.parent / f".{out.name}{STAGE_TAG}{os.getpid()}.{what}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_stages(out) -> None:
    """Remove staging folders of earlier gyroid runs on `out` that died (their process is gone).

    A run killed between the two renames of the fallback swap left its old set as ``….old``
    and no `out`: that old set is put back.
    """
    out = Path(out)
    if not out.parent.is_dir():
        return
    for p in out.parent.glob(f".{glob.escape(out.name)}{STAGE_TAG}*"):
        try:
            pid = int(p.name[len(out.name) + 1 + len(STAGE_TAG):].split(".")[0])
        except ValueError:
            continue
        if pid == os.getpid() or _alive(pid):
            continue
        if p.name.endswith(".old") and not out.exists():
            os.rename(p, out)
        else:
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _is_result_set(folder: Path) -> bool:
    """True when `folder` holds an earlier gyroid result set (a JSON document with a provenance block, or a
    chain store), the only kind of folder ``--overwrite`` may replace whole."""
    for p in folder.iterdir():
        if p.name == "chain.npz":
            return True
        if p.suffix == ".json":
            try:
                if '"provenance"' in p.read_text(errors="replace")[:2000]:
                    return True
            except OSError:
                continue
    return False


def check_output(out, inputs=(), overwrite: bool = False, folder: bool = True) -> Path:
    """Refuse an output path before any work is done (`OptionError` on ``out``).

    - a folder `out` that exists and is not empty, or a file `out` that exists, unless `overwrite`;
    - a folder `out` that is a file, or a file `out` that is a folder;
    - an `out` that is one of the `inputs`, or (folder) holds one of them: writing it would replace an input.
    """
    out = Path(os.path.abspath(out))
    clean_stale_stages(out)
    target = out.resolve()
    for i in inputs:
        if i is None:
            continue
        src = Path(i).resolve()
        if src == target or (folder and target in src.parents):
            raise OptionError("out", f"{out} would overwrite the input {i}: choose another output")
    if folder:
        if out.exists() and not out.is_dir():
            raise OptionError("out", f"{out} is a file; the results need a folder")
        if out.is_dir() and any(out.iterdir()):
            if not overwrite:
                raise OptionError("out", f"{out} exists and is not empty: choose a new folder or allow overwriting "
                                         "(--overwrite)")
            if not _is_result_set(out):
                raise OptionError("out", f"{out} holds files that are not a gyroid result set; overwriting would delete "
                                         "them: choose a new folder")
    else:
        if out.is_dir():
            raise OptionError("out", f"{out} is a folder; give a file name")
        if out.exists() and not overwrite:
            raise OptionError("out", f"{out} exists: choose a new file name or allow overwriting (--overwrite)")
    return out


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange) == 0


def write_result_set(out_dir, files: dict[str, bytes | str], overwrite: bool = False) -> list[Path]:
    """Write a result set so that `out_dir` holds either the old set or the whole new one, never a mix.

    Every file goes into a staging folder beside `out_dir`; the finished folder then takes the place
    of `out_dir` in one rename (an atomic exchange where `out_dir` exists), and the old set is removed.
    `out_dir` must not exist or must be empty unless `overwrite` (see `check_output`).
    """
    out_dir = Path(os.path.abspath(out_dir))            # `--out .` names its staging folder beside it too
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise OptionError("out", f"{out_dir} exists and is not empty: choose a new folder or allow overwriting (--overwrite)")
    stage = _stage_name(out_dir, "stage")
    PENDING.add(stage)
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        for name, data in files.items():
            with open(stage / name, "wb") as fh:
                fh.write(data.encode() if isinstance(data, str) else data)
                fh.flush()
                os.fsync(fh.fileno())
        os.chmod(stage, 0o777 & ~_umask())
        with COMMIT:
            if not out_dir.exists():
                os.rename(stage, out_dir)
            elif not _exchange(stage, out_dir):               # after an exchange the old set has the staging name
                old = _stage_name(out_dir, "old")
                os.rename(out_dir, old)
                os.rename(stage, out_dir)
                os.rename(old, stage)
        return [out_dir / name for name in files]
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        PENDING.discard(stage)


def write_file(path, data: bytes | str, overwrite: bool = False) -> Path:
    """One output file (a synthetic log), written atomically; an existing file is kept unless `overwrite`."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OptionError("out", f"{path} exists: choose a new file name or allow overwriting (--overwrite)")
    write_atomic(path, data)
    return path


def checkpoint_path(out_dir) -> Path:
    """Where `gyroid mcmc` keeps its resumable chain while a run is under way (beside `out_dir`)."""
    out_dir = Path(out_dir)
    return out_dir.parent / f".{out_dir.name}.chain-checkpoint.npz"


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


def render(files: dict) -> dict[str, bytes | str]:
    """Serialise a result set: name → JSON text (``.json``: a dict), CSV text (``.csv``: a column dict),
    PNG bytes (``.png``: a matplotlib Figure); str and bytes pass through."""
    out = {}
    for name, doc in files.items():
        if isinstance(doc, (str, bytes)):
            out[name] = doc
        elif name.endswith(".json"):
            out[name] = to_json(doc)
        elif name.endswith(".csv"):
            out[name] = csv_text(doc)
        elif name.endswith(".png"):
            out[name] = figure_png(doc)
        else:
            raise ValueError(f"cannot serialise {name}")
    return out


def input_record(path, default_name: str | None = None) -> tuple[str, str]:
    """(path, SHA-256) of an input file, or of `default_name` inside the folder `path`."""
    p = Path(path)
    if default_name and p.is_dir():
        p = p / default_name
    try:
        return str(p), hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError as err:
        raise InputError(p, None, f"cannot read file ({err.strerror or err})") from None


def posterior_store(post, fingerprint: str, fit, sources) -> bytes:
    """chain.npz of a finished `gyroid mcmc` run, with the coefficient samples that `gyroid lut --posterior`
    and `gyroid schedule --robust` read, the temperature model and the SHA-256 of the source logs."""
    from .mcmc import coefficient_samples

    return chain_bytes(post, fingerprint, coef_samples=coefficient_samples(post),
                       temperature_model=json.dumps(fit.temperature_model._asdict()), sources=np.array(sources))


def csv_text(columns: dict[str, np.ndarray], float_format: str = "%.10g") -> str:
    """CSV text from equal-length columns (pandas writer)."""
    import pandas as pd

    return pd.DataFrame(columns).to_csv(index=False, float_format=float_format, lineterminator="\n")


def figure_png(fig) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it."""
    import sys

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    if "matplotlib.pyplot" in sys.modules:      # figures made without pyplot are not registered there
        sys.modules["matplotlib.pyplot"].close(fig)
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


LUT_FINITE = ("temperature_c", "theta_b_deg", "theta_mk_deg", "scale_factor_per_dps", "raw_bias_theta0_dps")
"""Columns of lut.json that firmware and `apply-lut` use, which must be finite on every row."""


def read_lut(path) -> dict:
    """A table written by `gyroid lut` (lut.json): columns as numpy arrays, plus ``metadata``."""
    path, doc = _read_json(path, None, "lookup table")
    cols = doc.get("columns") if isinstance(doc, dict) else None
    need = ("temperature_c", "theta_b_deg", "scale_factor_per_dps", "raw_bias_theta0_dps")
    if not isinstance(cols, dict) or any(k not in cols for k in need):
        raise InputError(path, None, f"not a gyroid lookup table: needs columns {', '.join(need)}")
    table = {}
    for k, v in cols.items():
        try:
            if not isinstance(v, list):
                raise TypeError
            table[k] = np.asarray([np.nan if x is None else x for x in v], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            if k in need or k in LUT_FINITE:
                raise InputError(path, None, f"column {k!r} must be a list of numbers") from None
            continue                    # a column gyroid does not read (flags, notes)
    n = len(table["temperature_c"])
    for k, v in table.items():
        if v.ndim != 1 or len(v) != n:
            raise InputError(path, None, f"column {k!r} has {v.size} values, temperature_c has {n}")
    if n < 2 or not np.all(np.isfinite(table["temperature_c"])) or np.any(np.diff(table["temperature_c"]) <= 0):
        raise InputError(path, None, "temperature_c must increase, with two or more rows")
    for k in LUT_FINITE:
        if k in table and not np.all(np.isfinite(table[k])):
            i = int(np.argmax(~np.isfinite(table[k])))
            raise InputError(path, None, f"column {k!r} row {i}: {table[k][i]} is not a finite number (at "
                                         f"{table['temperature_c'][i]:g} degC)")
    table["metadata"] = doc.get("metadata", {}) if isinstance(doc.get("metadata"), dict) else {}
    table["_path"] = str(path)
    return table


def read_fit(path):
    """A fit written by `gyroid fit` (fit.json, or the folder holding it) as a `gyroid.fitted.FittedDevice`."""
    from .fitted import from_fit_document

    path, doc = _read_json(path, "fit.json", "fit document")
    if not isinstance(doc, dict) or "products" not in doc:
        raise InputError(path, None, "not a gyroid fit.json (no 'products' section)")
    try:
        return from_fit_document(doc, str(path))
    except ValueError as err:
        raise InputError(path, None, f"{err} (a fit.json written by this version of `gyroid fit` has it)") from None


def read_noise(path) -> dict:
    """A result written by `gyroid noise` (noise.json, or its folder), as a dict."""
    from .fitted import doc_value

    path, doc = _read_json(path, "noise.json", "noise document")
    if not isinstance(doc, dict) or not isinstance(doc.get("channels"), dict) or "record" not in doc:
        raise InputError(path, None, "not a gyroid noise.json (needs channels.X+Y and record)")
    try:
        doc_value(doc, "record.sample_rate_hz", "positive")
        doc_value(doc, "channels.X+Y", "dict")
        if doc_value(doc, "channels.X+Y.arw_dps_per_sqrt_hz", "positive", default=None) is None:
            doc_value(doc, "channels.X+Y.sigma_dps", "positive")
        if doc_value(doc, "channels.X+Y.rrw_dps_per_sqrt_s", "number", default=None) is None:
            if doc_value(doc, "channels.X+Y.power_law_fit", "dict", default=None) is not None:
                doc_value(doc, "channels.X+Y.power_law_fit.rrw_dps_per_sqrt_s", "number", default=None)
    except ValueError as err:
        raise InputError(path, None, str(err)) from None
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
    z = read_npz(path)
    try:
        coef = np.asarray(z["coef_samples"], np.float64)
        tm = TemperatureModel(**json.loads(str(z["temperature_model"])))
    except KeyError:
        raise InputError(path, None, "no posterior samples stored here: rerun gyroid mcmc with this version") from None
    except (ValueError, TypeError) as err:
        raise InputError(path, None, f"unreadable posterior samples in the chain store ({err})") from None
    if coef.ndim != 3 or coef.shape[1:] != (6, tm.n_basis) or len(coef) == 0:
        raise InputError(path, None, f"coefficient samples of shape {coef.shape} do not match the temperature model")
    if max_samples is not None and len(coef) > max_samples:
        coef = coef[np.sort(np.random.default_rng(seed).choice(len(coef), max_samples, replace=False))]
    return [FittedDevice(str(path), tm, c, {}, None, 0.0, None, (tm.t_lo_c, tm.t_hi_c)) for c in coef]


# ---------------------------------------------------------------------------------------------
# Stores and configuration files of other commands: chain.npz (gyroid mcmc), priors TOML.


def read_npz(path, need: tuple[str, ...] = ()) -> dict:
    """Every array of an .npz store, read eagerly (a damaged member fails here, not later): `InputError` for a
    file that is missing, not an .npz archive, truncated, or holds pickled objects."""
    import zipfile

    path = Path(path)
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(path, None, "no such file") from None
    except OSError as err:
        raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None
    except (zipfile.BadZipFile, EOFError, ValueError, KeyError, zipfile.LargeZipFile, RuntimeError) as err:
        kind = "holds Python objects, not arrays" if "pickle" in str(err) else "is not a .npz archive, or is damaged"
        raise InputError(path, None, f"not a gyroid chain store: the file {kind}") from None
    missing = [k for k in need if k not in out]
    if missing:
        raise InputError(path, None, f"not the chain store this needs (no {', '.join(missing)}): rerun gyroid mcmc "
                                     "with this version (and a temperature model, for gyroid lut --posterior)")
    return out


def chain_bytes(post, fingerprint: str, **extra) -> bytes:
    """The chain store; `extra` arrays (e.g. coefficient samples for `gyroid lut`) are stored beside it."""
    rs = post.random_state
    buf = io.BytesIO()
    np.savez(buf, names=np.array(post.names), chain=post.chain, log_prob=post.log_prob, accepted=post.accepted,
             rs_key=rs[1], rs_pos=rs[2], rs_has_gauss=rs[3], rs_cached=rs[4], fingerprint=fingerprint,
             priors=np.array([str(p) for p in post.priors]), gauge_pinned=post.gauge_pinned, kind=post.kind, **extra)
    return buf.getvalue()


def read_chain(path, fingerprint: str):
    from .mcmc import Posterior
    from .params import Params
    from .priors import parse_prior

    z = read_npz(path)
    need = ("fingerprint", "chain", "names", "log_prob", "accepted", "rs_key", "rs_pos", "rs_has_gauss", "rs_cached",
            "priors", "gauge_pinned", "kind")
    missing = [k for k in need if k not in z]
    if missing:
        raise InputError(path, None, f"not a gyroid chain store (no {', '.join(missing)})")
    if str(z["fingerprint"]) != fingerprint:
        raise InputError(path, None, "cannot resume: the chain was sampled from other data, priors or settings")
    try:
        rs = ("MT19937", z["rs_key"], int(z["rs_pos"]), int(z["rs_has_gauss"]), float(z["rs_cached"]))
        priors = Params(*(parse_prior(s) for s in z["priors"]))
        chain, lp = np.asarray(z["chain"], np.float64), np.asarray(z["log_prob"], np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(path, None, f"damaged chain store ({err})") from None
    names = tuple(str(n) for n in z["names"])
    if chain.ndim != 3 or chain.shape[2] != len(names) or lp.shape != chain.shape[:2] or rs[1].shape != (624,):
        raise InputError(path, None, f"damaged chain store: chain of shape {chain.shape} for {len(names)} parameters")
    return Posterior(names, chain, lp, z["accepted"], rs, bool(z["gauge_pinned"]), priors, kind=str(z["kind"]))


def read_posterior_coefficients(path, model, sources) -> np.ndarray:
    """Coefficient samples (K, 6, n_basis) stored by `gyroid mcmc` with a temperature model; checked against
    the table's own model and source logs."""
    from .temperature import TemperatureModel

    z = read_npz(path)
    if "coef_samples" not in z or "temperature_model" not in z or "sources" not in z:
        raise InputError(path, None, "no temperature-model posterior here: sample one with a temperature model "
                                     "(gyroid mcmc --temperature-model)")
    try:
        stored = TemperatureModel(**json.loads(str(z["temperature_model"])))
    except (ValueError, TypeError) as err:
        raise InputError(path, None, f"unreadable temperature model in the chain store ({err})") from None
    if stored != model:
        raise InputError(path, None, f"the posterior's temperature model ({stored.describe()}) is not the table's "
                         f"({model.describe()})")
    if list(z["sources"]) != list(sources):
        raise InputError(path, None, "the posterior was sampled from other logs")
    return z["coef_samples"]


def read_priors_toml(path) -> dict:
    """Priors from a TOML file (``[priors]`` table, or top-level keys); errors name the file and line."""
    from .params import PARAM_NAMES
    from .priors import parse_prior

    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as err:
        raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(path, 1, "not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        m = re.search(r"line (\d+)", str(err))
        raise InputError(path, int(m.group(1)) if m else None, f"malformed TOML: {err}") from None
    table = doc.get("priors", doc)
    if not isinstance(table, dict):
        raise InputError(path, None, "[priors] must be a table of NAME = \"DIST\" entries")
    text = raw.decode("utf-8").splitlines()
    out = {}
    for name, value in table.items():
        line = next((i + 1 for i, t in enumerate(text) if re.match(rf"\s*{re.escape(name)}\s*=", t)), None)
        if name not in PARAM_NAMES:
            raise InputError(path, line, f"unknown parameter {name!r}; choose from {', '.join(PARAM_NAMES)}")
        if not isinstance(value, str):
            raise InputError(path, line, f"{name}: expected a string like \"normal(0.6, 0.03)\"")
        try:
            out[name] = parse_prior(value)
        except ValueError as err:
            raise InputError(path, line, f"{name}: {err}") from None
    return out

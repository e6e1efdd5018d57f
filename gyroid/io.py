"""All file access of gyroid: reading and validating logs and documents, writing result sets atomically.

The schemas of the logs are in `gyroid.log`. Every problem found is raised as `InputError` naming the
file and the 1-based line of the file (the header is line 1) or the key.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import difflib
import glob
import hashlib
import io
import json
import math
import os
import re
import shutil
import stat
import tomllib
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, OptionError
from .log import BASES, LIMITS, SCHEMA_UNITS, TURNTABLE_COLUMNS, UNITS, Log

@dataclass(frozen=True)
class LogFormat:
    """How a data-acquisition program writes its logs: the field delimiter, the decimal mark, the text encoding,
    and a column map, schema name → (logged name, unit or None, scale) (`read_column_map`). Headers with a unit
    in brackets (``time [ms]``, ``temperature (K)``) are understood without a map (`gyroid.log.UNITS`)."""

    delimiter: str = ","
    decimal: str = "."
    encoding: str = "utf-8-sig"
    columns: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.delimiter) != 1 or self.delimiter in "\r\n\"":
            raise OptionError("delimiter", f"expected one character (',', ';', a tab), got {self.delimiter!r}")
        if self.decimal not in (".", ","):
            raise OptionError("decimal", f"expected '.' or ',', got {self.decimal!r}")
        if self.decimal == self.delimiter:
            raise OptionError("decimal", f"the decimal mark {self.decimal!r} is also the delimiter (give "
                                         "--delimiter ';' with --decimal ',')")
        try:
            "".encode(self.encoding)
        except LookupError:
            raise OptionError("encoding", f"unknown text encoding {self.encoding!r}") from None


PLAIN = LogFormat()


def _unit_conversion(column: str, unit: str | None, scale: float = 1.0):
    """(factor, offset) to the schema unit of `column` for a logged `unit` (`gyroid.log.UNITS`), "iso" for ISO
    8601 times, None when nothing is to be done; ValueError naming the known units."""
    if unit is None or column not in UNITS:
        return None if scale == 1.0 else (float(scale), 0.0)
    u = unit.strip().lower().replace(" ", "")
    if column == "time_s" and u == "iso":
        return "iso"
    known = UNITS[column]
    if u not in known:
        raise ValueError(f"unknown unit {unit!r} for {column} (known: {', '.join(known)}"
                         + (", iso" if column == "time_s" else "") + ")")
    f = known[u]
    factor, offset = f if isinstance(f, tuple) else (f, 0.0)
    return None if (factor, offset) == (1.0, 0.0) and scale == 1.0 else (factor * scale, offset)


_BRACKETED = re.compile(r"^(.*?)\s*[\[(]\s*([^\])]*?)\s*[\])]$")


class _Columns:
    """A file's header resolved against the schema: header name → schema name, and each schema column's
    conversion ((factor, offset) or "iso"); ``origin`` holds the first ISO time of the source [ns]."""

    def __init__(self, path: Path, names: list[str], required: tuple[str, ...], optional: tuple[str, ...],
                 fmt: LogFormat, origin: dict):
        self.rename, self.convert, self.origin = {}, {}, origin
        problems = []
        mapped_names = set()
        for schema, (logged, unit, scale) in fmt.columns.items():
            if logged in names:
                self.rename[logged] = schema
                mapped_names.add(logged)
                self.convert[schema] = _unit_conversion(schema, unit, scale)
            elif schema in required:
                problems.append(f"{schema!r} (the column map's {logged!r} is not in the header)")
        units_bad = []
        for n in names:
            if n in mapped_names:
                continue
            m = _BRACKETED.match(n)
            if not m:
                continue
            base = re.sub(r"[\s\-]+", "_", m.group(1).strip().lower())
            schema = base if base in UNITS or base in required or base in optional else BASES.get(base)
            if schema is None or schema in self.rename.values() or schema in names:
                continue
            try:
                self.convert[schema] = _unit_conversion(schema, m.group(2))
            except ValueError as err:
                units_bad.append(f"column {n!r}: {err}")
            self.rename[n] = schema
        if units_bad:           # every unknown unit in one message, and what else is missing
            lost = [f"missing column {c!r}" for c in required if c not in {self.rename.get(n, n) for n in names}]
            raise InputError(path, 1, "; ".join(units_bad + lost))
        _check_names(path, names, ())                     # the same name twice in the header
        self.logged = list(names)
        self.names = [self.rename.get(n, n) for n in names]
        dup = sorted({n for n in self.names if self.names.count(n) > 1})
        if dup:
            raise InputError(path, 1, f"two columns give {dup[0]!r} (after the column map and the units in the "
                                      "header)")
        if problems:
            missing = [f"missing column {c!r}" for c in required if c not in self.names and
                       not any(p.startswith(repr(c)) for p in problems)]
            raise InputError(path, 1, "; ".join(problems + missing) + f" (columns: {', '.join(names)})")
        _check_names(path, self.names, required, names)
        self.convert = {k: v for k, v in self.convert.items() if v is not None}

    def values(self, path: Path, name: str, col, line0: int) -> np.ndarray:
        """Column `name` of a chunk (a pandas Series or numpy array) in schema units."""
        conv = self.convert.get(name)
        if conv == "iso":
            return self._seconds(path, name, col, line0)
        values = col
        if conv is not None:
            values = values * conv[0] + conv[1]
        return values

    def _seconds(self, path: Path, name: str, col, line0: int) -> np.ndarray:
        import pandas as pd

        if isinstance(col, np.ndarray) and np.issubdtype(col.dtype, np.datetime64):
            ns = col.astype("datetime64[ns]")
        else:
            col = pd.Series(col)
            if len(col) and isinstance(col.iloc[0], str) and "," in col.iloc[0]:     # ISO 8601 allows 12:00:00,25
                col = col.str.replace(r"(?<=\d\d:\d\d:\d\d),(?=\d)", ".", regex=True)
            ts = pd.to_datetime(col, format="ISO8601", utc=True, errors="coerce")
            bad = ts.isna().to_numpy() & pd.Series(col).notna().to_numpy()
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(path, i + line0, f"column {name!r}: {str(pd.Series(col).iloc[i])!r} is not an ISO "
                                                  "8601 time")
            ns = ts.to_numpy(dtype="datetime64[ns]")
        nat = np.isnat(ns) if np.issubdtype(ns.dtype, np.datetime64) else np.zeros(len(ns), dtype=bool)
        ns = ns.astype(np.int64) if np.issubdtype(ns.dtype, np.datetime64) else ns
        if len(ns) and not nat[0]:
            self.origin.setdefault("ns", int(ns[0]))
        return np.where(nat, np.nan, (ns - self.origin.get("ns", 0)).astype(np.float64) * 1e-9)


def _decode(path: Path, raw: bytes, line0: int = 1, encoding: str = "utf-8-sig") -> str:
    try:
        return raw.decode(encoding)
    except UnicodeDecodeError as err:
        line = line0 + raw[: err.start].count(b"\n")
        what = "UTF-8" if encoding.lower().replace("_", "-") in ("utf-8-sig", "utf-8", "utf8") else encoding
        raise InputError(path, line, f"not {what} text (is this a binary file? give --encoding for another "
                                     "text encoding)") from None
    except LookupError:
        raise OptionError("encoding", f"unknown text encoding {encoding!r}") from None


OUTPUT_COLUMNS = ("z_x", "z_y", "x_out", "y_out")
GLITCH_FACTOR = 1e6
"""An output sample this many times the column's spread (median absolute deviation) from its median is a
logging glitch, not a measurement (a real excursion is never 10⁶ MADs). Measured over each chunk of a
streamed log (`CHUNK_BYTES`), over the whole file otherwise."""

CHUNK_BYTES = 1 << 24
"""CSV bytes read and parsed at a time by `open_log` (16 MiB, about 360 000 rows; `PARSE_THREADS` blocks are parsed
at once): with the parsed columns and the open plateau, the memory a streamed reduction needs whatever the log's
length. Measured on the 2.46 M-row log (2 cores, medians of 7, one run, `_parse_arrow`): read + reduce in 0.29 s
with 4 MiB blocks, 0.28 s with 8 MiB, 0.26 s with 16 MiB, 0.29 s with 32 MiB."""

CHUNK_ROWS = 1 << 18
"""Rows read at a time from a Parquet or Feather log by `open_log` (smaller batches let the reduction of one
overlap the decoding of the next: 2.46 M rows in 0.18 s against 0.20 s in batches of 2^20)."""

ROW_GROUP_ROWS = 1 << 20
"""Rows per Parquet row group written by `convert_log` (at least; whole read chunks are grouped): 2.46 M rows in
groups of 2^20 read and reduce in 0.17 s, in groups of 2 × 10^5 (one per CSV chunk) in 0.19 s."""


_LONE_CR = re.compile(r"\r(?!\n)")
_LONE_CR_BYTES = re.compile(rb"\r(?!\n)")


def _line_endings(path: Path, text, line0: int = 1) -> None:
    """Refuse a lone carriage return (classic-Mac line endings, or a stray \\r): lines would run together.
    `text`: a str, or the bytes of ASCII text as a uint8 array (its carriage returns are looked for without the
    GIL first: a block without one costs a compare)."""
    if isinstance(text, np.ndarray):
        if not (text == 13).any():
            return
        m = _LONE_CR_BYTES.search(memoryview(text))
        newlines = (lambda i: int(np.count_nonzero(text[:i] == 10)))
    else:
        m = _LONE_CR.search(text)
        newlines = (lambda i: text.count("\n", 0, i))
    if m:
        raise InputError(path, line0 + newlines(m.start()), "a carriage return (\\r) not followed by a newline: "
                                                             "unsupported line ending (save the file with LF or "
                                                             "CRLF line endings)")


def _header(path: Path, text: str, fmt: LogFormat = PLAIN) -> list[str]:
    """The column names on the first line of CSV text (stripped)."""
    m = re.match(r"\s*", text)
    if text[m.end():m.end() + 1] in ("{", "["):
        raise InputError(path, 1, "this is a JSON document, not a CSV log (give the log the result was made from)")
    end = text.find("\n")
    first = (text if end < 0 else text[:end]).rstrip("\r")
    try:
        names = [c.strip() for c in next(csv.reader([first], delimiter=fmt.delimiter))]
    except (csv.Error, StopIteration) as err:
        raise InputError(path, 1, f"cannot read the header ({err})") from None
    if len(names) == 1:
        for delim, label in ((";", "';'"), (",", "','"), ("\t", "a tab"), ("|", "'|'"), (" ", "spaces")):
            if delim != fmt.delimiter and delim in first.strip():
                flag = "'\\t'" if delim == "\t" else repr(delim)
                raise InputError(path, 1, f"wrong delimiter: the header is split by {label}, expected "
                                          f"{fmt.delimiter!r} (give --delimiter {flag}, or save the log with "
                                          f"{fmt.delimiter!r})")
    return names


def _check_names(path: Path, names: list[str], required: tuple[str, ...], header: list[str] | None = None) -> list[str]:
    """The column names of a log, checked: no duplicates, every required one present (all missing ones named
    in one message, with a close match where there is one, and the file's own `header` names)."""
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
        raise InputError(path, 1, f"{what} {', '.join(hints)} (columns: {', '.join(header or names)})")
    return names


_LONG_ROWS = "Length of header or names does not match length of data"
"""The start of pandas' ParserWarning for a first row with more fields than the header (`_parse`)."""


def _first_row_checked(path: Path, raw: bytes, line0: int, n_header: int, fmt: LogFormat, encoding: str) -> None:
    """Refuse CSV bytes (a header line, then rows from file line `line0` on) whose first row has more fields than
    the header. pandas decides by that row alone: it would take the extra fields as an index (and read the named
    columns shifted onto the wrong data) or, with ``index_col=False``, drop them; any later row that is too long
    it refuses itself, at its line."""
    start = raw.find(b"\n") + 1
    if start == 0:
        return

    def lines():        # as many as the first record takes (a quoted field may hold a line end)
        i = start
        while i < len(raw):
            j = raw.find(b"\n", i)
            j = len(raw) if j < 0 else j + 1
            yield bytes(raw[i:j]).decode(encoding, errors="replace")
            i = j

    try:
        fields = len(next(csv.reader(lines(), delimiter=fmt.delimiter), []))
    except csv.Error:
        return
    if fields > n_header:
        raise InputError(path, line0, f"row has {fields} fields, the header has {n_header} (a delimiter at the end "
                                      "of the line? a column without a name?)")


def _parse(path: Path, raw: bytes, columns: _Columns, required: tuple[str, ...], line0: int = 2,
           final: bool = True, fmt: LogFormat = PLAIN, encoding: str = "utf-8") -> tuple[dict, int]:
    """The validated columns of CSV bytes (a header line, then the rows from file line `line0` on) in schema
    names and units (`columns`), and the number of lines parsed; `final`: the text ends the file (trailing
    blank lines are then harmless; elsewhere a blank line is an error)."""
    import pandas as pd

    # mixed types in a column (pandas' DtypeWarning): its text is checked below. The filter names this module,
    # so it silences only these calls. It is added, not scoped: `warnings.catch_warnings` is not thread-safe
    # (the blocks are parsed in threads), and restoring saved filters out of order leaks them. It is added again
    # if a caller's own catch_warnings removed it
    # if a caller's own catch_warnings removed it
    quiet = re.escape(__name__)
    if not any(f[0] == "ignore" and f[2] is pd.errors.DtypeWarning and getattr(f[3], "pattern", f[3]) == quiet
               for f in warnings.filters):
        warnings.filterwarnings("ignore", category=pd.errors.DtypeWarning, module=quiet)
    # a first row longer than the header that the check below does not see as pandas does (pandas' ParserWarning
    # under index_col=False: it would drop the extra fields) is an error too
    if not any(f[0] == "error" and f[2] is pd.errors.ParserWarning and getattr(f[3], "pattern", f[3]) == quiet
               for f in warnings.filters):
        warnings.filterwarnings("error", message=_LONG_ROWS, category=pd.errors.ParserWarning, module=quiet)
    _first_row_checked(path, raw, line0, len(columns.logged), fmt, encoding)
    try:
        df = pd.read_csv(    # low_memory and no skipinitialspace: 40 % faster (numbers may still have spaces)
            io.BytesIO(raw), skip_blank_lines=False, engine="c", sep=fmt.delimiter, decimal=fmt.decimal,
            encoding=encoding, index_col=False,
            dtype={n: str for n, c in columns.rename.items() if columns.convert.get(c) == "iso"} or None,
        )
    except pd.errors.ParserWarning:
        raise InputError(path, line0, f"the first row has more fields than the header's {len(columns.logged)}") \
            from None
    except pd.errors.ParserError as err:
        msg = str(err)
        m = re.search(r"line (\d+), saw (\d+)", msg)
        if m:
            raise InputError(path, line0 - 2 + int(m.group(1)),
                             f"row has {m.group(2)} fields, the header has {len(columns.logged)}") from None
        raise InputError(path, None, f"cannot parse CSV: {msg}") from None
    except pd.errors.EmptyDataError:
        df = pd.DataFrame(columns=list(required))
    df.columns = [columns.rename.get(n, n) for n in (str(c).strip() for c in df.columns)]  # pandas keeps a
    df = df[list(required)]                                                 # trailing space or tab in a name
    lines = n = len(df)
    if final:           # trailing blank lines are harmless; interior ones are reported below
        while n and df.iloc[n - 1].isna().all():
            n -= 1
        if n < lines:
            df = df.iloc[:n]
    if n == 0:
        if line0 == 2:
            raise InputError(path, 2, "no data rows after the header")
        return {name: np.zeros(0) for name in required}, lines
    blank = lambda: df.isna().all(axis=1).to_numpy()        # noqa: E731  (only to word an error)
    cols = {}
    for name in required:
        col = df[name]
        if columns.convert.get(name) == "iso":
            cols[name] = _checked_values(path, name, columns.values(path, name, col, line0), line0, blank)
            continue
        if col.dtype == bool or str(col.dtype) == "boolean":     # pandas reads a column of True/False as 1/0
            raise InputError(path, line0, f"column {name!r} holds true/false values, not numbers")
        if col.dtype == object or str(col.dtype).startswith(("str", "string")):
            try:
                num = pd.to_numeric(col, errors="coerce")
            except (OverflowError, TypeError, ValueError):          # an integer of hundreds of digits
                num = pd.Series([_as_float(v) if str(v).strip() else np.nan for v in col], index=col.index)
            bad = num.isna() & col.notna() & (col.astype(str).str.strip() != "")
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise InputError(path, i + line0, f"column {name!r}: {str(col.iloc[i])!r} is not a number")
            col = num
        try:
            values = col.to_numpy(dtype=np.float64, na_value=np.nan)
        except (OverflowError, TypeError, ValueError):        # an integer of hundreds of digits
            values = np.array([_as_float(v) for v in col], dtype=np.float64)
        cols[name] = _checked_values(path, name, columns.values(path, name, values, line0), line0, blank)
    _check_time(path, cols, line0)
    return cols, lines


def _parse_arrow(path: Path, raw: bytes, columns: _Columns, required: tuple[str, ...], line0: int = 2,
                 fmt: LogFormat = PLAIN, headed: bool = True) -> tuple[dict, int] | None:
    """What `_parse` gives for CSV bytes of ASCII text (a uint8 array: rows from file line `line0` on, after a
    header line if `headed`), parsed by pyarrow's CSV reader, or None where it cannot vouch that `_parse` would
    give the same: a parse error, an empty field or line, a non-finite value, a negative zero in a column of
    integers (pandas may read it as an int64 column, and ``-0`` as 0), a failed check. Those blocks are parsed
    again by `_parse`, which names the line: pyarrow only ever reads clean numeric rows, and those it reads to
    the same doubles as pandas (both round correctly; tests/test_streaming.py, 150 000 random values in seven
    formats). Why pyarrow: it does about the work of pandas' tokenizer (a 16 MiB block on one thread: 38 ms
    against 34 ms), but none of it under the GIL, and it reads the block where it lies (no copy into a BytesIO),
    so the reduction and the checks run beside it unhindered: read + validate + reduce of the 2.46 M-row log
    0.26 s, against 0.285 s with pandas parsing the same blocks and 0.34 s for the reader before
    (bench/RESULTS.md)."""
    import pyarrow as pa
    import pyarrow.csv as pc

    want = {columns.rename.get(n, n): n for n in columns.logged}
    if any(columns.convert.get(c) == "iso" for c in required) or len(raw) >= 1 << 30:
        return None
    try:
        table = pc.read_csv(
            pa.py_buffer(raw),
            read_options=pc.ReadOptions(use_threads=False, column_names=columns.logged, skip_rows=int(headed),
                                        block_size=max(len(raw), 1 << 20)),   # one block: zero-copy columns
            parse_options=pc.ParseOptions(delimiter=fmt.delimiter, ignore_empty_lines=False),
            convert_options=pc.ConvertOptions(column_types={want[c]: pa.float64() for c in required},
                                              include_columns=[want[c] for c in required],
                                              decimal_point=fmt.decimal),
            memory_pool=pa.system_memory_pool())        # given back by `_trim_heap`
    except (pa.ArrowException, ValueError, TypeError):
        return None
    n = table.num_rows
    if n == 0:
        return None
    cols = {}
    try:
        for name in required:
            col = table.column(want[name])
            if col.null_count:
                return None
            v = col.to_numpy()
            zero = v == 0.0
            if zero.any() and np.signbit(v[zero]).any() and np.array_equal(np.floor(v), v):
                return None         # integers only: pandas may have read the column as int64, -0 as 0
            cols[name] = _checked_values(path, name, columns.values(path, name, v, line0), line0)
        _check_time(path, cols, line0)
    except InputError:
        return None
    return cols, n


def _checked_values(path: Path, name: str, values: np.ndarray, line0: int, blank=None) -> np.ndarray:
    """`values` of column `name` (rows from file line `line0` on), checked: finite, physically possible,
    no logging glitch (`InputError` on the first bad line). A clean column costs two passes (its min and
    max, which NaN and ±inf reach); the masks that name the bad line are built only when one is bad."""
    if not len(values):
        return values
    lo_v, hi_v = float(values.min()), float(values.max())
    if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
        nan = np.isnan(values)
        if nan.any():
            i = int(np.argmax(nan))
            what = "empty line" if blank is not None and blank()[i] else f"column {name!r} is empty or NaN"
            raise InputError(path, i + line0, what)
        i = int(np.argmax(~np.isfinite(values)))
        raise InputError(path, i + line0, f"column {name!r} is not finite ({values[i]})")
    if name in LIMITS:
        lo, hi, what = LIMITS[name]
        if lo_v < lo or hi_v > hi:
            i = int(np.argmax((values < lo) | (values > hi)))
            raise InputError(path, i + line0, f"column {name!r} = {values[i]:g} is impossible ({what})")
    if name in OUTPUT_COLUMNS and len(values) > 1:
        _glitches(path, name, values, line0, (lo_v, hi_v))
    return values


def _check_time(path: Path, cols: dict, line0: int, prev: dict | None = None) -> None:
    """time_s strictly increases (within a record, where there is a ``record`` column: ring-down loggers restart
    the clock in every record); `prev`: the last row of the file's previous chunk."""
    if "time_s" not in cols or not len(cols["time_s"]):
        return
    t = cols["time_s"]
    rec = cols.get("record")
    if prev is not None:
        t = np.concatenate([[prev["time_s"]], t])
        rec = np.concatenate([[prev["record"]], rec]) if rec is not None else None
        line0 -= 1
    dt = np.diff(t)
    bad = dt <= 0
    if rec is not None:
        bad &= np.diff(rec) == 0
    if bad.any():
        i = int(np.argmax(bad)) + 1
        how = "repeats" if dt[i - 1] == 0 else "goes backwards"
        raise InputError(path, i + line0, f"time_s {how} ({t[i]:g} after {t[i - 1]:g})")


def _as_float(v) -> float:
    try:
        return float(v)
    except (OverflowError, TypeError, ValueError):
        return float("inf")


GLITCH_SUBSAMPLE = 20_000
"""The median and MAD of `_glitches` are taken over at most this many evenly spaced samples of a chunk (a
threshold of 10⁶ MADs does not need them exact: the median of 20 000 samples has a standard error of about 1 %
of the chunk's spread; 100 000 took 40 ms of partitioning on a 2.46 M-row log)."""


def _glitches(path: Path, name: str, values: np.ndarray, line0: int = 2, extremes=None) -> None:
    """One sample `GLITCH_FACTOR` spreads from the rest: `InputError` on its line; `extremes`: the column's
    (min, max) if known (a clean column is then not scanned again)."""
    sub = values[::max(1, len(values) // GLITCH_SUBSAMPLE)]
    med = np.median(sub)
    mad = np.median(np.abs(sub - med))
    if mad > 0:
        lo_v, hi_v = extremes if extremes is not None else (values.min(), values.max())
        if max(hi_v - med, med - lo_v) <= GLITCH_FACTOR * mad:
            return
        far = np.abs(values - med) > GLITCH_FACTOR * mad
        if far.any():
            i = int(np.argmax(far))
            raise InputError(path, i + line0, f"column {name!r} = {values[i]:g} is {abs(values[i] - med) / mad:.2g} "
                                              "times the column's spread from its median: a logging glitch (remove "
                                              "the line)")


class _Constant:
    """Tracks, over a file's chunks, whether an output channel ever changes: a constant one was not recorded."""

    def __init__(self):
        self.first: dict[str, float] = {}
        self.varies: set[str] = set()
        self.rows = 0

    def add(self, cols: dict) -> None:
        for name, v in cols.items():
            if name in OUTPUT_COLUMNS and len(v) and name not in self.varies:
                f = self.first.setdefault(name, float(v[0]))
                if np.any(v != f):
                    self.varies.add(name)
        self.rows += len(next(iter(cols.values()))) if cols else 0

    def check(self, path: Path) -> None:
        if self.rows > 1:
            for name, f in self.first.items():
                if name not in self.varies:
                    raise InputError(path, 2, f"column {name!r} is constant (every value {f:g}): the channel was "
                                              "not recorded")


ASCII_COMPATIBLE = {"utf-8", "utf-8-sig", "utf8", "latin-1", "latin1", "iso-8859-1", "cp1252", "ascii",
                    "iso-8859-15", "windows-1252"}
"""Encodings in which pure ASCII bytes are already valid text that means what it says: a block of such
bytes is not decoded to be checked (`_block_checked`)."""

PARSE_THREADS = 2
"""CSV blocks parsed at once (pyarrow's reader, and pandas' C tokenizer, run without the GIL), while the caller
reduces the blocks parsed before them."""


def _is_ascii(block: np.ndarray, enc: str) -> bool:
    """The bytes (uint8) are pure ASCII in an ASCII-compatible encoding (numpy's max runs without the GIL)."""
    return enc.lower().replace("_", "-") in ASCII_COMPATIBLE and (not len(block) or int(block.max()) < 128)


def _block_checked(path: Path, block: np.ndarray, line0: int, enc: str) -> bool:
    """Refuse a block of CSV bytes (uint8, from file line `line0` on) that is not text in `enc`, or that has a
    lone carriage return; pure ASCII in an ASCII-compatible encoding needs no decoding (a quarter of the cost). True
    for such a block."""
    if _is_ascii(block, enc):
        _line_endings(path, block, line0)
        return True
    _line_endings(path, _decode(path, block.tobytes(), line0, enc), line0)
    return False


def _find(block: np.ndarray, byte: int, last: bool = False) -> int:
    """The index of the first (`last`: the last) `byte` in the uint8 `block`, -1 if none: a window from that end
    that grows sixteenfold until it finds one (lines are short, blocks long)."""
    n, w = len(block), 1 << 12
    while True:
        lo, hi = (max(0, n - w), n) if last else (0, min(n, w))
        hit = np.flatnonzero(block[lo:hi] == byte)
        if len(hit):
            return lo + int(hit[-1] if last else hit[0])
        if hi - lo == n:
            return -1
        w *= 16


def _mapped_blocks(fh, size: int):
    """The (block, final) pairs of `_blocks` for a regular file, each block a read-only uint8 view of a memory map
    of its own (its pages are read where they are parsed, and unmapped when the last view of them goes: the
    memory stays that of the blocks in flight, whatever the file's length); None for a stream that is not a
    regular file, or an empty one. The length is taken when reading starts: rows a logger appends later are not
    read, and a file truncated while it is read ends the process with SIGBUS, as with any memory-mapped reader
    (pandas' own two-thread reader maps the file too)."""
    import mmap

    try:
        fd = fh.fileno()
        st = os.fstat(fd)
        pos = fh.tell()
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_size <= pos:
        return None
    n, grain = st.st_size, mmap.ALLOCATIONGRANULARITY

    def window(a: int, b: int) -> np.ndarray:
        lo = a - a % grain
        return np.frombuffer(mmap.mmap(fd, b - lo, access=mmap.ACCESS_READ, offset=lo), np.uint8)[a - lo:]

    try:
        window(pos, min(n, pos + 1))    # a file system that cannot map files: read it into blocks instead
    except (OSError, ValueError):
        return None

    def gen():
        i = pos
        while i < n:
            j = min(n, i + size)
            w = window(i, j)
            cut = len(w) if j == n else _find(w, 10, last=True) + 1
            while cut == 0:                 # a line longer than a block: widen the window
                j = min(n, i + 2 * (j - i))
                w = window(i, j)
                cut = len(w) if j == n else _find(w, 10, last=True) + 1
            yield w[:cut], i + cut == n
            i += cut

    return gen()


def _blocks(fh, size: int | None, hashing=None):
    """(block, final) pairs of a binary handle's bytes as uint8 arrays: blocks of whole lines of about `size`
    bytes (None: all at once), the last one (``final``) possibly without a line end. A regular file's blocks are
    views of memory maps (`_mapped_blocks`); other streams' are arrays of their own, uninitialised and filled by
    ``readinto`` (the bytes copied once, by the read, with the GIL released). The blocks are the file's bytes in
    order, each once: `hashing` (`_Hashing`) is handed each before it is yielded."""
    def out(block, final):
        if hashing is not None:
            hashing.add(block)
        return block, final

    if size is None:
        yield out(np.frombuffer(fh.read(), np.uint8), True)
        return
    mapped = _mapped_blocks(fh, size)
    if mapped is not None:              # a regular file: blocks are views of its pages, nothing is copied
        for block, final in mapped:
            yield out(block, final)
        return
    pending, carry = None, b""
    while True:
        arr = np.empty(len(carry) + size, np.uint8)
        arr[:len(carry)] = np.frombuffer(carry, np.uint8)
        got = fh.readinto(memoryview(arr)[len(carry):])
        end = len(carry) + got
        if got == 0:
            if pending is not None:
                yield out(pending, not end)
            if end or pending is None:
                yield out(arr[:end], True)
            return
        cut = _find(arr[:end], 10, last=True) + 1
        if cut == 0:                    # not one whole line yet: read on
            carry = arr[:end].tobytes()
            continue
        carry = arr[cut:end].tobytes()
        if pending is not None:
            yield out(pending, False)
        pending = arr[:cut]


def _csv_chunks(path: Path, fh, required: tuple[str, ...], optional: tuple[str, ...], chunk_bytes: int | None,
                fmt: LogFormat = PLAIN, origin: dict | None = None, hashing=None):
    """Validated column chunks (name → float64 array, first line) of one CSV file read from the binary handle
    `fh`, `chunk_bytes` at a time (None: all at once), cut at line ends (`_blocks`). The first item is the tuple
    of column names read (required, then the optional ones the header has). Up to `PARSE_THREADS` blocks are
    checked and parsed at once in threads (`_parse_arrow`, else `_parse`); they are yielded in order, and the
    first error in file order is raised."""
    import collections
    from concurrent.futures import ThreadPoolExecutor

    first, line0, prev, header, submitted = True, 2, None, b"", False
    const = _Constant()
    jobs: collections.deque = collections.deque()
    pool = ThreadPoolExecutor(PARSE_THREADS, thread_name_prefix="gyroid-parse") if chunk_bytes else None

    def job(block, start, final, enc, ascii_, headed):
        # `headed`: the block's first line is the header (the file's first block); `ascii_` None: not checked yet
        if ascii_ is None:
            ascii_ = _block_checked(path, block, start, enc)
        fast = _parse_arrow(path, block, columns, required, start, fmt, headed) if ascii_ else None
        if fast is not None:
            return fast
        blob = block.tobytes() if headed else b"".join((header, b"\n", block))
        return _parse(path, blob, columns, required, start, final, fmt, enc)

    def done(depth):
        # a block is parsed before the lines ahead of it are counted: its errors name lines from a provisional
        # first line (2 for the file's first rows, 3 for later ones), moved here to the block's true place
        nonlocal prev, line0
        while len(jobs) > depth:
            fut, provisional = jobs.popleft()
            try:
                cols, lines = fut.result()
            except InputError as err:
                if err.line is None:
                    raise
                raise InputError(err.path, err.line + line0 - provisional, err.problem) from None
            start, line0 = line0, line0 + lines
            if len(next(iter(cols.values()))):
                _check_time(path, {k: cols[k][:1] for k in cols}, start, prev)
                prev = {k: cols[k][-1] for k in ("time_s", "record") if k in cols}
                const.add(cols)
                yield cols, start

    try:
        for block, final in _blocks(fh, chunk_bytes, hashing):
            enc = fmt.encoding if first or fmt.encoding.lower().replace("_", "-") != "utf-8-sig" else "utf-8"
            headed, ascii_ = first, None
            if first:
                sig = enc.lower().replace("_", "-") == "utf-8-sig"
                if sig and block[:3].tobytes() == b"\xef\xbb\xbf":
                    block = block[3:]
                    enc = "utf-8"
                end = _find(block, 10)
                ascii_ = _is_ascii(block, enc)
                if ascii_:                          # only the header needs decoding
                    head = block[:4096].tobytes()
                    if not head or head.isspace() and block.tobytes().isspace():
                        raise InputError(path, 1, "empty file")
                    _line_endings(path, block)
                    text = block[:end if end >= 0 else len(block)].tobytes().decode("ascii")
                else:
                    text = _decode(path, block.tobytes(), 1, enc)   # names a bad line
                    if not text or text.isspace():
                        raise InputError(path, 1, "empty file")
                    _line_endings(path, text)
                columns = _Columns(path, _header(path, text, fmt), required, optional, fmt,
                                   {} if origin is None else origin)
                del text
                required = tuple(required) + tuple(c for c in optional if c in columns.names)
                yield required
                header = (block[:end] if end >= 0 else block).tobytes()
                has_rows = end >= 0 and end + 1 < len(block)
                first = False
                enc = "utf-8" if sig else enc
            else:
                has_rows = len(block) > 0
            if has_rows or (final and not submitted):   # a first block of the header alone: read on
                if headed and not has_rows:
                    headed, block = False, block[:0]
                args = (block, 3 if submitted else 2, final, enc, ascii_, headed)
                # ISO times count from the file's first one (`_Columns.origin`): its block is parsed first, alone
                alone = pool is None or (not submitted and "iso" in columns.convert.values())
                jobs.append((_Done(job(*args)) if alone else pool.submit(job, *args), args[1]))
                submitted = True
                yield from done(PARSE_THREADS)
        yield from done(0)
    finally:
        if pool is not None:
            for fut, _ in jobs:
                fut.cancel()
            pool.shutdown(wait=True)
            _trim_heap()
    const.check(path)


def _trim_heap() -> None:
    """Return the heap's free pages to the system (glibc's `malloc_trim`; nothing where there is no glibc). The
    parse threads' malloc arenas keep what pandas freed in them: on a 50 M-row log, compile cache off, `gyroid fit`
    peaked at 1028 MB with its compilation on top, 832 MB with the trim (889 MB read by one thread in 8 MiB blocks).
    `_parse_arrow` allocates through malloc for the same reason: pyarrow's own pool (mimalloc) kept what the parse
    threads freed (`gyroid fit` of a 2.5 M-row log, compile cache off: 626–645 MB peak, against 496–524 MB)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


class _Done:
    """A finished result in the shape of a `concurrent.futures.Future`."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value

    def cancel(self):
        return False


def parse_log(raw: bytes, path, required: tuple[str, ...] = TURNTABLE_COLUMNS, optional: tuple[str, ...] = ()) -> dict:
    """The validated columns (name → finite float64 array) of one CSV log's bytes; `InputError` naming `path`
    and the line on the first problem. Columns of `optional` are included where the header has them."""
    it = _csv_chunks(Path(path), io.BytesIO(raw), required, optional, None)
    required = next(it)
    parts = [c for c, _ in it]
    return {k: np.concatenate([p[k] for p in parts]) for k in required}


class LogSource:
    """CSV, Parquet, Feather or HDF5 logs read chunk by chunk as they are needed, validated as they are read
    (`open_log`); `gyroid.reduction.plateaus` reduces one without holding it. ``chunks()`` starts a fresh
    pass over every file and yields `Log` chunks (rows of one file, ``file_index`` into ``files``,
    ``line`` the file's lines); ``sha256`` and ``n_rows`` are known after a whole pass (``sha256``
    hashes the files if asked before). A file is hashed once: a later pass over a file whose size and
    modification time are those of the hashed pass reuses its SHA-256; one whose size or time changed (a
    logger still writing it) is refused, since the passes would reduce different rows."""

    def __init__(self, paths, required, optional=(), chunk_bytes: int | None = CHUNK_BYTES,
                 chunk_rows: int = CHUNK_ROWS, progress=None, fmt: LogFormat = PLAIN):
        self.fmt = fmt
        self.paths = [Path(p) for p in paths]
        self.files = tuple(str(p) for p in self.paths)
        self.required, self.optional = tuple(required), tuple(optional)
        self.chunk_bytes, self.chunk_rows, self.progress = chunk_bytes, chunk_rows, progress
        self.columns: tuple[str, ...] | None = None       # what the first file gave, set by the first pass
        self.n_rows: int | None = None
        self._sha256: tuple[str, ...] | None = None
        self._stamps: list | None = None                  # (size, mtime) of each file when it was hashed

    def __repr__(self) -> str:
        return f"LogSource({list(self.files)!r})"

    @property
    def sha256(self) -> tuple[str, ...]:
        if self._sha256 is None:
            stamps = [_stamp(p) for p in self.paths]
            self._sha256 = tuple(_file_sha256(p) for p in self.paths)
            self._stamps = stamps
        return self._sha256

    def _unchanged(self) -> bool:
        """The files are as they were hashed (True), not hashed yet (False); `InputError` naming a file that
        changed since."""
        if self._stamps is None or self._sha256 is None:
            return False
        for path, was in zip(self.paths, self._stamps):
            if _stamp(path) != was:
                raise InputError(path, None, "the file changed between two passes of the reduction (a logger still "
                                             "writing it?): read a copy made after the logger closed it")
        return True

    def chunks(self):
        """A fresh pass: the `Log` chunks of every file in order. Streamed sources read and validate the next
        chunk in a thread while the caller works on this one (pandas' parser and numpy release the GIL)."""
        return _prefetch(self._read()) if self.chunk_bytes else self._read()

    def _read(self):
        total = sum(_size(p) for p in self.paths)
        done, rows, hashes, origin = 0, 0, [], {}
        known = self._unchanged()
        stamps = [_stamp(p) for p in self.paths]
        for j, path in enumerate(self.paths):
            want, opt = (self.required, self.optional) if j == 0 else (self.columns, ())
            fh = _open(path)
            with fh:
                reader = _Hashing(None if known else hashlib.sha256())
                magic = fh.peek(8)[:8]
                hdf5 = magic == HDF5_MAGIC
                arrow = magic[:4] == b"PAR1" or magic[:6] == b"ARROW1"
                beside = (arrow or hdf5) and not known
                if beside:      # pyarrow (h5py) reads the file itself: hash it beside (hashlib releases the GIL)
                    digest: list = []
                    hasher = threading.Thread(target=lambda: digest.append(_file_sha256(path)), daemon=True)
                    hasher.start()
                it = _hdf5_chunks(path, want, opt, self.chunk_rows, self.fmt, origin) if hdf5 else \
                    _arrow_chunks(path, magic, want, opt, self.chunk_rows, self.fmt, origin) if arrow else \
                    _csv_chunks(path, fh, want, opt, self.chunk_bytes, self.fmt, origin, reader)
                got = next(it)
                if j == 0:
                    self.columns = got
                for cols, line0 in it:
                    n = len(cols["time_s"]) if "time_s" in cols else len(next(iter(cols.values())))
                    rows += n
                    yield Log(self.files, ("-",) * len(self.files), {k: cols[k] for k in self.columns},
                              np.full(n, j, dtype=np.int64), np.arange(line0, line0 + n, dtype=np.int64))
                    if self.progress is not None:
                        self.progress(done + reader.tell(), total)
            if beside:
                hasher.join()
            hashes.append(self._sha256[j] if known else
                          (digest[0] if digest else _file_sha256(path)) if beside else reader.hexdigest())
            done += _size(path)
        self.n_rows = rows
        self._sha256, self._stamps = tuple(hashes), stamps


def _prefetch(gen, depth: int = 2):
    """The items of generator `gen`, produced in a thread of their own up to `depth` ahead; an exception
    there is raised here, in order; closing this generator stops the thread."""
    import queue

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def produce():
        try:
            for item in gen:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((True, done))
        except BaseException as err:        # noqa: BLE001  (handed to the consumer)
            q.put((False, err))

    worker = threading.Thread(target=produce, daemon=True, name="gyroid-read")
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        worker.join(timeout=5.0)


class _Hashing:
    """Feeds a file's blocks, in order, to a hash (the file's SHA-256 comes with the first pass), each in a
    thread of its own that runs while the block is parsed (hashlib releases the GIL); `h` None: only counts
    the bytes (for the progress bar), the file's hash being known."""

    def __init__(self, h):
        self.h, self.n, self._job = h, 0, None

    def add(self, block) -> None:
        self.n += len(block)
        if self.h is None:
            return
        self._wait()
        self._job = threading.Thread(target=self.h.update, args=(block,), daemon=True)
        self._job.start()

    def _wait(self) -> None:
        if self._job is not None:
            self._job.join()
            self._job = None

    def hexdigest(self) -> str:
        self._wait()
        return self.h.hexdigest()

    def tell(self) -> int:
        return self.n


def _stamp(path: Path) -> tuple:
    """(size, modification time [ns]) of a file, or () if it cannot be read: what tells that it changed."""
    try:
        st = path.stat()
    except OSError:
        return ()
    return st.st_size, st.st_mtime_ns


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _open(path: Path):
    try:
        return open(path, "rb")
    except IsADirectoryError:
        raise InputError(path, None, "is a directory, not a log file") from None
    except OSError as err:
        raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with _open(path) as fh:
        for block in iter(lambda: fh.read(1 << 24), b""):
            h.update(block)
    return h.hexdigest()


def _arrow_chunks(path: Path, magic: bytes, required, optional, chunk_rows: int, fmt: LogFormat = PLAIN,
                  origin: dict | None = None):
    """Validated column chunks of a Parquet or Feather (Arrow IPC) log, `chunk_rows` rows at a time; lines are
    counted as in the CSV form of the log (row r of the table, from 0, is line r + 2). First item: the names."""
    import pyarrow as pa

    parquet = magic[:4] == b"PAR1"
    try:
        if parquet:
            import pyarrow.parquet as pq

            pf = pq.ParquetFile(path)
            names, meta = list(pf.schema_arrow.names), pf.schema_arrow.metadata or {}
        else:
            import pyarrow.ipc as ipc

            reader = ipc.open_file(pa.memory_map(str(path), "r"))
            names, meta = list(reader.schema.names), reader.schema.metadata or {}
    except (pa.ArrowException, OSError) as err:
        raise InputError(path, None, f"cannot read this {'Parquet' if parquet else 'Feather'} file ({err})") from None
    version = meta.get(b"gyroid.schema")
    if version is not None and version.decode(errors="replace") != SCHEMA_VERSION:
        raise InputError(path, None, f"written for log schema {version.decode(errors='replace')!r}; this gyroid "
                                     f"reads schema {SCHEMA_VERSION!r} (convert the log again)")
    names = [n.strip() for n in names]
    columns = _Columns(path, names, tuple(required), tuple(optional), fmt, {} if origin is None else origin)
    required = tuple(required) + tuple(c for c in optional if c in columns.names)
    yield required
    raw = {c: names[columns.names.index(c)] for c in required}      # schema name → the file's own name
    if parquet:
        batches = pf.iter_batches(batch_size=chunk_rows, columns=[raw[c] for c in required])
    else:
        batches = (reader.get_batch(i) for i in range(reader.num_record_batches))
    line0, prev, const = 2, None, _Constant()
    try:
        for batch in batches:
            for a in range(0, batch.num_rows, chunk_rows):
                part = batch.slice(a, chunk_rows)
                cols = {}
                for name in required:
                    col = part.column(part.schema.get_field_index(raw[name]))
                    if columns.convert.get(name) == "iso" or pa.types.is_timestamp(col.type):
                        columns.convert[name] = "iso"
                        values = col.to_numpy(zero_copy_only=False)
                        if not pa.types.is_timestamp(col.type):
                            values = values.astype(str)
                    elif pa.types.is_floating(col.type) or pa.types.is_integer(col.type):
                        values = col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
                    else:
                        raise InputError(path, line0, f"column {name!r} holds {col.type}, not numbers")
                    cols[name] = _checked_values(path, name, columns.values(path, name, values, line0), line0)
                _check_time(path, cols, line0, prev)
                n = part.num_rows
                if n:
                    prev = {k: cols[k][-1] for k in ("time_s", "record") if k in cols}
                    const.add(cols)
                    yield cols, line0
                line0 += n
    except pa.ArrowException as err:
        raise InputError(path, None, f"cannot read this {'Parquet' if parquet else 'Feather'} file ({err})") from None
    if line0 == 2:
        raise InputError(path, 2, "no data rows")
    const.check(path)


HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _hdf5_table(path: Path):
    """The columns of an HDF5 log: {logged name: dataset or (compound dataset, field)}, and the number of rows.
    Two layouts are read: one 1-D dataset per column (at the root, or in the one group the root holds), or
    one compound dataset (a table) whose fields are the columns; scalar datasets are metadata and skipped. A
    dataset's ``units`` (or ``unit``) attribute counts as a unit in brackets in a CSV header (``time_s`` with
    units ``ms``: ``time_s [ms]``); a table's ``units`` attribute holds one unit per field."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise InputError(path, None, f"cannot read this HDF5 file ({err})") from None
    try:
        return (f, *_hdf5_columns(path, f))
    except BaseException:
        f.close()
        raise


def _hdf5_columns(path: Path, f):
    """`_hdf5_table`'s columns and row count of the open file `f`."""
    import h5py

    node = f
    while not any(isinstance(v, h5py.Dataset) and v.ndim > 0 for v in node.values()):
        groups = [v for v in node.values() if isinstance(v, h5py.Group)]
        if len(groups) != 1:
            raise InputError(path, None, "no log in this HDF5 file: expected one 1-D dataset per column, or one "
                                         "table (a compound dataset), at the root or in its one group")
        node = groups[0]
    sets = {k: v for k, v in node.items() if isinstance(v, h5py.Dataset) and v.ndim > 0}   # scalars: metadata
    tables = [v for v in sets.values() if v.dtype.names]

    def unit(obj):
        u = obj.attrs.get("units", obj.attrs.get("unit"))
        return u.decode(errors="replace") if isinstance(u, bytes) else (str(u) if u is not None else None)

    cols = {}
    if len(tables) == 1 and len(sets) == 1:
        t = tables[0]
        units = t.attrs.get("units")
        for i, name in enumerate(t.dtype.names):
            u = None if units is None or i >= len(units) else units[i]
            u = u.decode(errors="replace") if isinstance(u, bytes) else u
            cols[name if not u else f"{name} [{u}]"] = (t, name)
        rows = t.shape[0]
    else:
        bad = [k for k, v in sets.items() if v.ndim != 1 or v.dtype.names]
        if bad:
            raise InputError(path, None, f"HDF5 dataset {bad[0]!r} is not one column (shape {sets[bad[0]].shape}): a "
                                         "log is one 1-D dataset per column, or one table")
        lengths = {k: v.shape[0] for k, v in sets.items()}
        if len(set(lengths.values())) > 1:
            raise InputError(path, None, "the HDF5 columns differ in length ("
                                         + ", ".join(f"{k}: {n}" for k, n in lengths.items()) + ")")
        cols = {(k if not unit(v) else f"{k} [{unit(v)}]"): v for k, v in sets.items()}
        rows = next(iter(lengths.values()))
    return cols, rows


def _hdf5_chunks(path: Path, required, optional, chunk_rows: int, fmt: LogFormat = PLAIN,
                 origin: dict | None = None):
    """Validated column chunks of an HDF5 log (`_hdf5_table`), `chunk_rows` rows at a time, lines counted as in
    the log's CSV form (row r, from 0, is line r + 2). First item: the names."""
    f, table, rows = _hdf5_table(path)
    with f:
        names = [n.strip() for n in table]
        columns = _Columns(path, names, tuple(required), tuple(optional), fmt, {} if origin is None else origin)
        required = tuple(required) + tuple(c for c in optional if c in columns.names)
        yield required
        raw = {c: list(table)[columns.names.index(c)] for c in required}
        line0, prev, const = 2, None, _Constant()
        for a in range(0, rows, chunk_rows):
            b = min(a + chunk_rows, rows)
            cols, rows_of = {}, {}      # a table's rows are read once per chunk, all fields together
            for name in required:
                src = table[raw[name]]
                if isinstance(src, tuple):
                    if id(src[0]) not in rows_of:
                        rows_of[id(src[0])] = src[0][a:b]
                    values = rows_of[id(src[0])][src[1]]
                else:
                    values = src[a:b]
                if values.dtype.kind in "SUO" and columns.convert.get(name) == "iso":     # ISO time stamps
                    values = values.astype(str)
                elif values.dtype.kind not in "fiu":
                    what = "text" if values.dtype.kind in "SUO" else str(values.dtype)
                    raise InputError(path, line0, f"column {name!r} holds {what}, not numbers")
                else:
                    values = values.astype(np.float64, copy=False)
                cols[name] = _checked_values(path, name, columns.values(path, name, values, line0), line0)
            _check_time(path, cols, line0, prev)
            prev = {k: cols[k][-1] for k in ("time_s", "record") if k in cols}
            const.add(cols)
            yield cols, line0
            line0 += b - a
    if rows == 0:
        raise InputError(path, 2, "no data rows")
    const.check(path)


SCHEMA_VERSION = "1"
"""The log schema (`gyroid.log`) version that `gyroid convert` writes into a Parquet file's metadata."""


def open_log(paths, required: tuple[str, ...] = TURNTABLE_COLUMNS, optional: tuple[str, ...] = (),
             chunk_bytes: int | None = CHUNK_BYTES, progress=None, fmt: LogFormat = PLAIN) -> LogSource:
    """The logs at `paths` (CSV, Parquet, Feather or HDF5, told apart by their first bytes) as a `LogSource`, read
    chunk by chunk when a pass asks for them. Columns in `optional` are read (and validated) where the first
    file has them; every further file must then have them too. Nothing is read here but the files' presence."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("<command line>", None, "no log file given")
    for p in paths:
        _open(p).close()
    return LogSource(paths, required, optional, chunk_bytes, progress=progress, fmt=fmt)


def read_log(paths, required: tuple[str, ...] = TURNTABLE_COLUMNS, optional: tuple[str, ...] = (),
             fmt: LogFormat = PLAIN) -> Log:
    """Read, validate and concatenate logs (CSV, Parquet, Feather or HDF5) into memory; raise `InputError` on the
    first problem found. Columns in `optional` are read (and validated) where the first file has them; every
    further file must then have them too. For logs too long for memory, `open_log`."""
    src = open_log(paths, required, optional, chunk_bytes=None, fmt=fmt)
    parts = list(src.chunks())
    if not parts:
        raise InputError(src.files[0], 2, "no data rows after the header")
    cat = lambda xs: np.concatenate(xs) if len(xs) > 1 else xs[0]
    return Log(src.files, src.sha256, {c: cat([p.columns[c] for p in parts]) for c in src.columns},
               cat([p.file_index for p in parts]), cat([p.line for p in parts]))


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


@contextlib.contextmanager
def staged_file(path):
    """A temporary sibling of `path` to write (registered in `PENDING`), moved onto `path` when the block ends
    without an error, removed otherwise: a file is there whole or not at all."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}{STAGE_TAG}{os.getpid()}.tmp"
    PENDING.add(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        with COMMIT:
            os.replace(tmp, path)
            PENDING.discard(tmp)
    finally:
        if tmp in PENDING:
            tmp.unlink(missing_ok=True)
            PENDING.discard(tmp)


def write_atomic(path, data: bytes | str) -> None:
    """Write one file atomically: a temporary file in the same folder, then `os.replace`."""
    with staged_file(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)


def convert_log(src: LogSource, out) -> int:
    """Write the log `src` (one file, validated as it is read) to `out` as a typed Parquet file (Feather for
    a .feather / .arrow suffix) in schema names and units, float64 columns, with the schema version, the units
    and the source file's SHA-256 in its metadata; atomically, chunk by chunk. Returns the rows written."""
    import pyarrow as pa

    out = Path(out)
    feather = out.suffix.lower() in (".feather", ".arrow", ".ipc")
    writer, rows, held = None, 0, []

    def flush():        # row groups of ROW_GROUP_ROWS rows: a reader then decodes a few large column chunks
        if held:
            table = pa.concat_tables(held) if len(held) > 1 else held[0]
            writer.write_table(table, **({} if feather else {"row_group_size": table.num_rows}))
            held.clear()

    with staged_file(out) as tmp:
        try:
            for ch in src.chunks():
                if writer is None:
                    meta = {b"gyroid.schema": SCHEMA_VERSION.encode(),
                            b"gyroid.units": json.dumps({c: SCHEMA_UNITS.get(c, "") for c in src.columns}).encode(),
                            b"gyroid.source": json.dumps({"files": list(src.files)}).encode()}
                    schema = pa.schema([pa.field(c, pa.float64()) for c in src.columns], metadata=meta)
                    if feather:
                        import pyarrow.ipc as ipc

                        sink = pa.OSFile(str(tmp), "wb")
                        writer = ipc.new_file(sink, schema)
                    else:
                        import pyarrow.parquet as pq

                        writer = pq.ParquetWriter(str(tmp), schema, compression="zstd")
                held.append(pa.table({c: ch.columns[c] for c in src.columns}, schema=schema))
                rows += len(ch)
                if sum(t.num_rows for t in held) >= ROW_GROUP_ROWS:
                    flush()
            if writer is not None:
                flush()
        finally:
            if writer is not None:
                writer.close()
                if feather:
                    sink.close()
    return rows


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

    doc, text = _read_toml(path)
    table = doc.get("priors", doc)
    if not isinstance(table, dict):
        raise InputError(path, None, "[priors] must be a table of NAME = \"DIST\" entries")
    out = {}
    for name, value in table.items():
        line = _toml_line(text, name)
        if name not in PARAM_NAMES:
            raise InputError(path, line, f"unknown parameter {name!r}; choose from {', '.join(PARAM_NAMES)}")
        if not isinstance(value, str):
            raise InputError(path, line, f"{name}: expected a string like \"normal(0.6, 0.03)\"")
        try:
            out[name] = parse_prior(value)
        except ValueError as err:
            raise InputError(path, line, f"{name}: {err}") from None
    return out


def _read_toml(path) -> tuple[dict, list[str]]:
    """A TOML document and its lines; `InputError` naming the file and line on a problem."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as err:
        raise InputError(path, None, f"cannot read file ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
        return tomllib.loads(text), text.splitlines()
    except UnicodeDecodeError:
        raise InputError(path, 1, "not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        m = re.search(r"line (\d+)", str(err))
        raise InputError(path, int(m.group(1)) if m else None, f"malformed TOML: {err}") from None


def _toml_line(text: list[str], key: str) -> int | None:
    return next((i + 1 for i, t in enumerate(text) if re.match(rf"\s*\"?{re.escape(key)}\"?\s*=", t)), None)


MAP_COLUMNS = TURNTABLE_COLUMNS + ("record", "x_out", "y_out", "vibration_g", "vibration_hz", "dwell_s")
"""Schema columns a column map may name."""


def read_column_map(path, delimiter: str | None = None, decimal: str | None = None,
                    encoding: str | None = None) -> LogFormat:
    """A `LogFormat` from a column-map TOML file (None: no file), the options overriding the file's keys::

        delimiter = ";"          # default ",", or ";" with decimal = ","
        decimal = ","            # default "."
        encoding = "latin-1"     # default UTF-8
        [columns]                # schema name = logged name, or {name, unit, scale}
        time_s = { name = "Zeit", unit = "iso" }          # units: gyroid.log.UNITS (s, ms, min, h, iso)
        theta_deg = { name = "Winkel", unit = "rad" }
        table_rate_dps = { name = "Drehrate", unit = "rad/s" }
        temperature_c = { name = "T_res", unit = "K" }
        z_x = { name = "Kanal X", scale = 2.5e-4 }         # counts × scale
        z_y = "Kanal Y"
    """
    doc, text = ({}, []) if path is None else _read_toml(path)
    where = "<command line>" if path is None else path
    unknown = [k for k in doc if k not in ("delimiter", "decimal", "encoding", "columns")]
    if unknown:
        raise InputError(where, _toml_line(text, unknown[0]), f"unknown key {unknown[0]!r} (keys: delimiter, decimal, "
                                                              "encoding, [columns])")
    for k in ("delimiter", "decimal", "encoding"):
        if k in doc and not isinstance(doc[k], str):
            raise InputError(where, _toml_line(text, k), f"{k} must be a string")
    table = doc.get("columns", {})
    if not isinstance(table, dict):
        raise InputError(where, _toml_line(text, "columns"), "[columns] must be a table of SCHEMA = \"logged name\" "
                                                            "or {name, unit, scale} entries")
    columns, bad = {}, []            # every unknown schema column and unit is named, in one message
    for schema, entry in table.items():
        line = _toml_line(text, schema)
        if schema not in MAP_COLUMNS:
            close = difflib.get_close_matches(schema, MAP_COLUMNS, n=1)
            bad.append((line, f"unknown schema column {schema!r}" + (f" (did you mean {close[0]!r}?)" if close else "")))
            continue
        if isinstance(entry, str):
            entry = {"name": entry}
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str) or \
                set(entry) - {"name", "unit", "scale"}:
            raise InputError(where, line, f"{schema}: expected \"logged name\" or {{ name = \"...\", unit = \"...\", "
                                          "scale = NUMBER }")
        unit, scale = entry.get("unit"), entry.get("scale", 1.0)
        if unit is not None and not isinstance(unit, str):
            raise InputError(where, line, f"{schema}: unit must be a string")
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (np.isfinite(scale) and scale != 0):
            raise InputError(where, line, f"{schema}: scale must be a finite non-zero number, got {scale!r}")
        try:
            _unit_conversion(schema, unit, float(scale))
        except ValueError as err:
            bad.append((line, f"{schema}: {err}"))
            continue
        columns[schema] = (entry["name"].strip(), unit, float(scale))
    if bad:
        names = "; ".join(m for _, m in bad)
        raise InputError(where, bad[0][0], names + (f"; schema columns: {', '.join(MAP_COLUMNS)}"
                                                    if any(m.startswith("unknown schema") for _, m in bad) else ""))
    dec = decimal or doc.get("decimal", ".")
    delim = delimiter or doc.get("delimiter", ";" if dec == "," else ",")
    try:
        return LogFormat(delimiter="\t" if delim in ("\\t", "tab") else delim, decimal=dec,
                         encoding=encoding or doc.get("encoding", "utf-8-sig"), columns=columns)
    except OptionError as err:
        if path is None or err.option in {"delimiter": delimiter, "decimal": decimal, "encoding": encoding}.keys() \
                and {"delimiter": delimiter, "decimal": decimal, "encoding": encoding}[err.option] is not None:
            raise
        raise InputError(path, _toml_line(text, err.option), err.problem) from None


# ---------------------------------------------------------------------------------------------
# Fleet manifests (`gyroid fleet run`)

_SERIAL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def _fix_text(where, line, text: str) -> dict:
    """``k=0.6;D_x=1.2`` → {"k": 0.6, "D_x": 1.2} (a manifest cell)."""
    out = {}
    for part in filter(None, (p.strip() for p in str(text).split(";"))):
        name, sep, value = part.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise InputError(where, line, f"fix: expected NAME=VALUE;..., got {part!r}")
    return out


def read_manifest(path, defaults: dict | None = None) -> list:
    """The units of a fleet manifest (CSV or TOML) as `gyroid.fleet.Unit`s, paths resolved against the manifest's
    folder and checked to exist. CSV: one row per unit, columns ``serial, turntable`` and optionally ``thermal,
    ringdown, static`` (several logs of a kind separated by ';'), ``latitude_deg``, ``fix`` (``k=0.6;...``),
    ``temperature_model``. TOML: ``[defaults]`` (options for every unit), ``[[unit]]`` tables with the same
    keys, or a ``[glob]`` table of patterns with ``{serial}`` (``turntable = "{serial}/turntable*.csv"``): a
    unit per serial found. `defaults` (the command line's) are overridden by the manifest's."""
    from .fleet import KINDS, Unit

    path = Path(path)
    base = path.parent
    opts0 = dict(defaults or {})
    entries = []                                    # (line, dict of raw values)
    if path.suffix.lower() == ".toml":
        doc, text = _read_toml(path)
        unknown = [k for k in doc if k not in ("defaults", "unit", "glob")]
        if unknown:
            raise InputError(path, _toml_line(text, unknown[0]), f"unknown table {unknown[0]!r} (use [defaults], "
                                                                 "[[unit]] or [glob])")
        opts0.update(doc.get("defaults", {}))
        for u in doc.get("unit", []):
            entries.append((_toml_line(text, "serial"), dict(u)))
        pattern = doc.get("glob")
        if pattern:
            if "turntable" not in pattern or "{serial}" not in str(pattern["turntable"]):
                raise InputError(path, _toml_line(text, "glob"), "[glob] needs turntable = \"...{serial}...\"")
            rx = re.compile("^" + re.escape(str(pattern["turntable"])).replace(re.escape("{serial}"), "(?P<s>[^/]+)")
                            .replace(r"\*", "[^/]*") + "$")
            found = {}
            for p in sorted(glob.glob(str(pattern["turntable"]).replace("{serial}", "*"), root_dir=base)):
                m = rx.match(p)
                if m:
                    found.setdefault(m.group("s"), []).append(p)
            for serial, tts in sorted(found.items()):
                e = {"serial": serial, "turntable": tts}
                for kind in KINDS[1:]:
                    if kind in pattern:
                        e[kind] = sorted(glob.glob(str(pattern[kind]).replace("{serial}", serial), root_dir=base))
                entries.append((None, e))
    else:
        with _open(path) as fh:
            raw = fh.read()
        text = _decode(path, raw)
        rows = list(csv.reader(io.StringIO(text)))
        if not rows:
            raise InputError(path, 1, "empty manifest")
        head = [h.strip() for h in rows[0]]
        for need in ("serial", "turntable"):
            if need not in head:
                raise InputError(path, 1, f"missing column {need!r} (columns: {', '.join(head)})")
        allowed = {"serial", *KINDS, "latitude_deg", "fix", "temperature_model"}
        extra = [h for h in head if h not in allowed]
        if extra:
            raise InputError(path, 1, f"unknown column {extra[0]!r} (columns: {', '.join(sorted(allowed))})")
        for i, r in enumerate(rows[1:], start=2):
            if not any(c.strip() for c in r):
                continue
            if len(r) != len(head):
                raise InputError(path, i, f"row has {len(r)} fields, the header {len(head)}")
            entries.append((i, {h: c.strip() for h, c in zip(head, r) if c.strip()}))
    if not entries:
        raise InputError(path, None, "the manifest lists no unit")
    units, seen = [], set()
    for line, e in entries:
        serial = str(e.get("serial", ""))
        if not _SERIAL.match(serial):
            raise InputError(path, line, f"serial {serial!r}: letters, digits, '.', '_', '-' (it names a folder)")
        if serial in seen:
            raise InputError(path, line, f"serial {serial!r} listed twice")
        seen.add(serial)
        logs = {}
        for kind in KINDS:
            v = e.get(kind)
            if not v:
                continue
            items = v if isinstance(v, list) else [p for p in str(v).split(";") if p.strip()]
            resolved = []
            for p in items:
                q = Path(p.strip())
                q = q if q.is_absolute() else base / q
                if not q.is_file():
                    raise InputError(path, line, f"{serial}: {kind} log {p!r} does not exist")
                resolved.append(str(q))
            logs[kind] = tuple(resolved)
        if "turntable" not in logs:
            raise InputError(path, line, f"{serial}: no turntable log")
        opts = dict(opts0)
        for k in ("latitude_deg", "temperature_model"):
            if k in e:
                opts[k] = e[k]
        if "fix" in e:
            opts["fix"] = e["fix"] if isinstance(e["fix"], dict) else _fix_text(path, line, e["fix"])
        if opts.get("latitude_deg") is not None:
            try:
                opts["latitude_deg"] = float(opts["latitude_deg"])
            except (TypeError, ValueError):
                raise InputError(path, line, f"{serial}: latitude_deg {opts['latitude_deg']!r} is not a number") from None
            if not -90.0 <= opts["latitude_deg"] <= 90.0:
                raise InputError(path, line, f"{serial}: latitude_deg {opts['latitude_deg']} is outside ±90°")
        units.append(Unit(serial, logs, opts))
    return units


def write_table_parquet(rows: list[dict], path, metadata: dict | None = None) -> None:
    """Rows of scalars as one Parquet table (missing entries null), written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = list(dict.fromkeys(k for r in rows for k in r))
    table = pa.table({k: [r.get(k) for r in rows] for k in names})
    if metadata:
        table = table.replace_schema_metadata({k.encode(): json.dumps(v).encode() for k, v in metadata.items()})
    with staged_file(path) as tmp:
        pq.write_table(table, str(tmp))


def file_sha256(path) -> str:
    """The SHA-256 of a file's bytes (read in 16 MiB blocks)."""
    return _file_sha256(Path(path))


def read_unit_document(unit_dir) -> dict | None:
    """A fleet unit's ``unit.json`` (None when it is missing or unreadable: the unit is then calibrated again)."""
    try:
        return json.loads((Path(unit_dir) / "unit.json").read_text())
    except (OSError, ValueError):
        return None


def read_spec(path) -> dict:
    """Specification limits (TOML): ``[limits]`` COLUMN = { min = ..., max = ... } on fleet-table columns
    (`gyroid.population.judge`); errors name the file and line."""
    doc, text = _read_toml(path)
    limits = doc.get("limits")
    if not isinstance(limits, dict) or not limits:
        raise InputError(path, None, "expected a [limits] table: COLUMN = { min = ..., max = ... }")
    out = {}
    for col, lim in limits.items():
        line = _toml_line(text, col)
        if not isinstance(lim, dict) or not lim or set(lim) - {"min", "max"}:
            raise InputError(path, line, f"{col}: expected {{ min = NUMBER, max = NUMBER }} (either or both)")
        for k, v in lim.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise InputError(path, line, f"{col}.{k}: {v!r} is not a finite number")
        if "min" in lim and "max" in lim and lim["min"] > lim["max"]:
            raise InputError(path, line, f"{col}: min {lim['min']} > max {lim['max']}")
        out[col] = {k: float(v) for k, v in lim.items()}
    return out


def read_population(path) -> dict:
    """A population model written by `gyroid fleet report` (population.json), checked
    (`gyroid.population.population_from_document`); errors name the file and the key."""
    from .population import population_from_document

    path, doc = _read_json(path, "population.json", "population model")
    try:
        pop = population_from_document(doc)
    except ValueError as err:
        raise InputError(path, None, str(err)) from None
    pop["_path"] = str(path)
    return pop


def read_table_parquet(path) -> list[dict]:
    """A Parquet table (the fleet table) as a list of row dicts."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(str(path)).to_pylist()
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, None, f"cannot read the table ({err})") from None

"""The `Log` type and the log schemas. Pure data: reading files is `gyroid.io`'s job.

Turntable / thermal log schema (one row per sample, header on line 1, comma separated):

==================  =======  ====================================================================
column              unit     meaning
==================  =======  ====================================================================
``time_s``          s        sample time; strictly increasing within a file
``theta_deg``       °        commanded wave angle from X_in (mechanical degrees)
``table_rate_dps``  °/s      turntable rate, without the Earth rate (positive: right-handed about
                             the sensitive axis)
``temperature_c``   °C       device temperature
``z_x``, ``z_y``    output   demodulated channel outputs (X reads −Ω, Y reads +Ω: seed eq. 12)
==================  =======  ====================================================================

Ring-down logs (`gyroid fit --ringdown`): ``record, time_s, theta_deg, temperature_c, x_out, y_out``, one
record per free decay, x_out/y_out the demodulated in-phase pickoff amplitudes. Whole-angle logs
(``--whole-angle``): ``time_s, table_rate_dps, temperature_c, x_out, y_out``.

Optional ``table_rate_measured_dps`` and ``theta_measured_deg``: the rate table's measured rate and the
measured wave angle beside the commanded ones; the commanded columns segment the plateaus, the measured ones
give each plateau's values (their means) and, through their jitter, part of its uncertainty. A log of the
measured values alone is segmented with tolerances (`gyroid.reduction.Segmentation`).

Static noise records (`gyroid noise`) have the same columns as turntable logs, θ and table rate
constant, and may add ``vibration_g`` [g] and ``vibration_hz`` [Hz] (0 g: no vibration).
Extra columns are allowed and ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TURNTABLE_COLUMNS = ("time_s", "theta_deg", "table_rate_dps", "temperature_c", "z_x", "z_y")
RINGDOWN_COLUMNS = ("record", "time_s", "theta_deg", "temperature_c", "x_out", "y_out")
WHOLE_ANGLE_COLUMNS = ("time_s", "table_rate_dps", "temperature_c", "x_out", "y_out")
MEASURED_COLUMNS = ("table_rate_measured_dps", "theta_measured_deg")
PLAN_COLUMNS = ("theta_deg", "table_rate_dps", "dwell_s")
PROFILE_COLUMNS = ("time_s", "temperature_c")

SCHEMA_UNITS = {"time_s": "s", "theta_deg": "deg", "table_rate_dps": "deg/s", "temperature_c": "degC",
                "z_x": "output", "z_y": "output", "x_out": "output", "y_out": "output", "record": "",
                "vibration_g": "g", "vibration_hz": "Hz", "dwell_s": "s", "table_rate_measured_dps": "deg/s",
                "theta_measured_deg": "deg"}
"""The unit of every schema column (what `gyroid convert` writes into a Parquet file's metadata)."""

UNITS = {
    "time_s": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "min": 60.0, "h": 3600.0},
    "theta_deg": {"deg": 1.0, "°": 1.0, "rad": 180.0 / math.pi, "mrad": 0.18 / math.pi},
    "table_rate_dps": {"deg/s": 1.0, "dps": 1.0, "°/s": 1.0, "rad/s": 180.0 / math.pi, "mrad/s": 0.18 / math.pi,
                       "deg/h": 1.0 / 3600.0, "°/h": 1.0 / 3600.0, "rpm": 6.0},
    "temperature_c": {"degc": 1.0, "°c": 1.0, "c": 1.0, "k": (1.0, -273.15), "degf": (5.0 / 9.0, -160.0 / 9.0),
                      "°f": (5.0 / 9.0, -160.0 / 9.0), "f": (5.0 / 9.0, -160.0 / 9.0)},
}
"""Units a column map or a header (``time [ms]``) may give for a schema column, lower case: unit → factor,
or (factor, offset), with schema value = factor · logged + offset. ``time_s`` may also be ``iso`` (ISO 8601
timestamps: seconds after the first one of the first file). Output columns have no unit (a map may give a
``scale``)."""

BASES = {"time": "time_s", "theta": "theta_deg", "wave_angle": "theta_deg", "table_rate": "table_rate_dps",
         "rate": "table_rate_dps", "temperature": "temperature_c", "temp": "temperature_c"}
"""Header names that, with a unit in brackets (``temperature [K]``), stand for a schema column."""

LIMITS = {
    "theta_deg": (-720.0, 720.0, "a wave angle beyond ±720°"),
    "table_rate_dps": (-20000.0, 20000.0, "a table rate beyond ±20000 °/s"),
    "table_rate_measured_dps": (-20000.0, 20000.0, "a table rate beyond ±20000 °/s"),
    "theta_measured_deg": (-720.0, 720.0, "a wave angle beyond ±720°"),
    "temperature_c": (-273.15, 500.0, "a temperature below absolute zero or above 500 °C"),
    "vibration_g": (0.0, 1000.0, "a vibration amplitude below 0 or above 1000 g"),
    "vibration_hz": (0.0, 1e6, "a vibration frequency below 0 or above 1 MHz"),
    "dwell_s": (1e-6, 1e7, "a plateau dwell that is not positive or longer than 10^7 s"),
}
"""Physical plausibility limits (lo, hi, what): values outside are rejected as impossible, not clipped."""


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

    def where(self, row: int) -> tuple[str, int]:
        """(file, 1-based line) of row `row`, for error messages."""
        return self.files[int(self.file_index[row])], int(self.line[row])

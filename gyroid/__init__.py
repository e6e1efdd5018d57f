"""gyroid: system identification for differential-mode Coriolis vibratory gyroscopes.

Modules (each holds what its name says):

- `gyroid.params`   — `Params` (k, D_x, D_y, d_xx, d_yy, d_xy) and their fit `Spec`
- `gyroid.model`    — the measurement model of seed eqs. (12)–(20) in the identifiable `Products`
- `gyroid.plateaus` — reduction of a log to plateau statistics
- `gyroid.fit`      — optimistix least squares with honest errors and explicit identifiability
- `gyroid.io`       — all file access: CSV reading/validation, atomic writers
- `gyroid.plots`    — figures
- `gyroid.cli`      — the ``gyroid`` command

This package imports nothing heavy at import time; the numerical modules enable float64 JAX.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gyroid")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

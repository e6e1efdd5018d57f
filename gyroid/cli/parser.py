"""The argument parser of the ``gyroid`` command: argparse only, no numerics.

Every option is parsed and checked for its type and range here; what the values mean is the library's
business (`gyroid.cli.commands` calls it). Nothing heavy is imported, so ``gyroid --help`` answers at once.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

EPILOG_CONVENTIONS = """\
conventions:
  theta_deg       wave angle from X_in, mechanical degrees (scale factors and biases have period 180°)
  rates           °/s, positive right-handed about the sensitive axis; the Earth rate Ω_E sin φ
                  (Ω_E = 15.041 °/h) is added to the table rate when --latitude-deg is given
  k               Coriolis coupling of seed eq. (3): the mechanical wave precesses at −(k/2)Ω
  products        k_D_x, k_D_y in output/(°/s); D_x_d_xx, D_y_d_yy, D_x_d_xy, D_y_d_xy in output
  parameters      SI: D_x, D_y in output/(rad/s), d_* in 1/s, k dimensionless
"""


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions as written; a default shown only where it says something (not None, False or empty)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text or action.required or d is None or d is False or d == () or d == [] \
                or d is argparse.SUPPRESS:
            return text
        return text + " (default: %(default)s)"


def _fix_pair(text: str) -> tuple[str, float]:
    from ..params import PARAM_NAMES

    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    if name not in PARAM_NAMES:
        raise argparse.ArgumentTypeError(f"unknown parameter {name!r}; choose from {', '.join(PARAM_NAMES)}")
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{name}: value must be finite")
    return name, v


class Parser(argparse.ArgumentParser):
    """argparse with the contract's error: one line, ``gyroid CMD: argument --flag: problem``, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def number(lo=None, hi=None, *, integer=False, open_lo=False, what=None):
    """An argparse type: a finite number (an integer with `integer`) in [lo, hi] ((lo, hi] with `open_lo`).

    Every numeric option goes through here, so NaN, ±inf and values beyond any instrument never reach the
    library; `what` names the bound in the message (e.g. "the table's rate limit")."""

    def parse(text: str):
        try:
            v = int(text) if integer else float(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text} is not finite")
        if lo is not None and (v < lo or (open_lo and v == lo)):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if open_lo else '>='} {lo:g}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text} must be <= {hi:g}" + (f" ({what})" if what else ""))
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


def numbers(lo=None, hi=None, *, count=None, nonzero=False, max_count=10_000):
    """A comma-separated list of `number(lo, hi)`: exactly `count` of them, or 1 … `max_count`; `nonzero`
    refuses a zero entry."""
    one = number(lo, hi)

    def parse(text: str):
        parts = [x for x in text.split(",") if x.strip()]
        if not parts:
            raise argparse.ArgumentTypeError("expected a comma-separated list of numbers, got nothing")
        if count is not None and len(parts) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers, got {text!r}")
        if len(parts) > max_count:
            raise argparse.ArgumentTypeError(f"more than {max_count} values")
        out = [one(x.strip()) for x in parts]
        if nonzero and any(v == 0 for v in out):
            raise argparse.ArgumentTypeError(f"values must be non-zero, got {text!r}")
        return out

    parse.__name__ = "list"
    return parse


TEMPERATURE_C = dict(lo=-273.15, hi=1000.0, what="no chamber reaches it")
"""The range of every temperature option [°C]: above absolute zero and below 1000 °C."""
SEED = number(0, 2**32 - 1, integer=True)
_latitude = number(-90.0, 90.0)
_nonneg = number(0.0, 1e12)
_positive = number(0.0, 1e12, open_lo=True)
RATE_HZ = number(0, 1e6, open_lo=True)
DURATION_S = number(0, 1e8, open_lo=True)
ANGLE_DEG = number(-360, 360)
RATES = numbers(-1e4, 1e4)
"""Table rates [°/s]: no rate table turns faster than 10⁴ °/s."""
DRIFT = numbers(-1e3, 1e3, max_count=2)
SCALE_FACTORS = numbers(-1e30, 1e30, count=2)


def _settle(text: str):
    return "auto" if text.strip().lower() == "auto" else number(0.0, 1e6)(text)


def _lag(text: str):
    t = text.strip().lower()
    return "auto" if t == "auto" else None if t in ("none", "0") else number(0.0, 1e6)(text)


def _vibrations(text: str) -> tuple[tuple[float, float], ...]:
    out = []
    for part in text.split(","):
        g, sep, hz = part.partition("@")
        try:
            out.append((float(g), float(hz)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected G@HZ pairs like 1@100,3@300, got {part!r}") from None
        if not sep or out[-1][0] <= 0 or out[-1][1] <= 0:
            raise argparse.ArgumentTypeError(f"expected positive G@HZ pairs like 1@100, got {part!r}")
    return tuple(out)


def _fix_product(text: str) -> tuple[str, float]:
    from ..model import PRODUCT_NAMES

    name, sep, value = text.partition("=")
    if not sep or name.strip() not in PRODUCT_NAMES:
        raise argparse.ArgumentTypeError(f"expected PRODUCT=FACTOR with PRODUCT one of {', '.join(PRODUCT_NAMES)}")
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"factor {value!r} is not a number") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"factor must be positive and finite, got {value}")
    return name.strip(), v


def _weights(text: str) -> dict:
    from ..schedule import Weights

    out = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in Weights._fields:
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(Weights._fields)}, got {part!r}")
        try:
            out[name] = _nonneg(value)
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"{name}: {err}") from None
    return out


MAX_GRID = 100_000
"""The most points a START:STOP:STEP grid option may give (checked before anything is allocated)."""


def _grid(text: str) -> list[float]:
    """START:STOP:STEP (inclusive) or a comma-separated list of finite numbers; at most `MAX_GRID` points."""
    if ":" in text:
        try:
            a, b, c = (float(v) for v in text.split(":"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected START:STOP:STEP or a comma-separated list, got {text!r}") from None
        if not all(map(math.isfinite, (a, b, c))) or c <= 0 or b < a:
            raise argparse.ArgumentTypeError(f"START:STOP:STEP needs finite numbers, STOP >= START and STEP > 0, got {text!r}")
        n = math.floor((b - a) / c + 1e-9) + 1
        if n > MAX_GRID:
            raise argparse.ArgumentTypeError(f"{text} gives {n:.3g} points (at most {MAX_GRID}): use a coarser STEP")
        return [round(a + i * c, 9) for i in range(n)]
    return numbers(-1e6, 1e6, max_count=MAX_GRID)(text)


_fraction = number(0.0, 1.0)


def _tmodel(text: str):
    from ..temperature import parse_temperature_model

    try:
        parse_temperature_model(text)
        return text
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _data_options(p: argparse.ArgumentParser, temperature_default="const") -> None:
    """Options shared by every command that reads turntable logs and fits them."""
    p.add_argument("logs", nargs="+", metavar="LOG.csv", help="turntable log(s); several are concatenated")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must not exist or be empty, "
                   "unless --overwrite; written whole or not at all)")
    p.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ",
                   help="site latitude [°]; adds Ω_E sin φ to the table rate. Required unless --no-earth-rate")
    p.add_argument("--no-earth-rate", action="store_true",
                   help="fit without the Earth rate (only for logs that do not contain it, e.g. synthetic ones)")
    p.add_argument("--fix", type=_fix_pair, action="append", default=[], metavar="NAME=VALUE",
                   help="fix a parameter in SI units (e.g. k=0.6); one non-zero value pins the gauge "
                        "so that all six parameters are reported. Repeatable")
    p.add_argument("--settle-s", type=_settle, default="auto", metavar="S|auto",
                   help="seconds dropped at the start of each plateau, or auto: measure the control-loop transient "
                        "in the log and drop just enough to leave < 0.1 sigma of it in every plateau mean")
    p.add_argument("--temperature-model", type=_tmodel, default=temperature_default, metavar="MODEL",
                   help="every free parameter as a function of T: const, auto (BIC over polynomials and splines of "
                        "ever finer knots, in T and in 1/T, and a knee where a spline wins; lut's default), poly:DEGREE "
                        "(in T - T_ref), poly:auto (degree by BIC), poly:cv (leave-one-temperature-out cross-validation), "
                        "spline:K (cubic smoothing spline with K B-splines, penalty by GCV), spline:K:LAMBDA, or "
                        "invspline:K[:LAMBDA] (the same with knots uniform in 1/T_K: an Arrhenius law's variable)")
    p.add_argument("--thermal-lag-s", type=_lag, default="auto", metavar="S|auto|none",
                   help="the resonator's first-order lag behind the logged temperature [s]: auto (profiled, kept when "
                        "a likelihood-ratio test asks for it; temperature models only), a value, or none")
    p.add_argument("--rate-tolerance-dps", type=number(0, 1e4), default=0.0, metavar="DPS",
                   help="a new plateau starts where the logged table rate leaves the plateau's first value by more "
                        "than this (for a measured, jittering rate; default 0: any change). The plateau's rate is "
                        "then its mean, and the jitter enters the errors")
    p.add_argument("--angle-tolerance-deg", type=number(0, 90), default=0.0, metavar="DEG",
                   help="the same for a measured wave angle [deg]")
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    _format_options(p)


def _format_options(p: argparse.ArgumentParser) -> None:
    """How the logs are written, for logs from other programs (the column map and its overrides)."""
    g = p.add_argument_group("log format (logs written by other data-acquisition programs)")
    g.add_argument("--columns", metavar="MAP.toml", help="column map: the logger's names and units for the schema's "
                   "columns, e.g. [columns] time_s = {name = \"Zeit\", unit = \"iso\"}, temperature_c = "
                   "{name = \"T\", unit = \"K\"} (docs/cli.md). Headers like 'time [ms]' need no map")
    g.add_argument("--delimiter", metavar="CHAR", default=None, help="field delimiter (default ',', or ';' with "
                   "--decimal ,); 'tab' for tabs")
    g.add_argument("--decimal", choices=(".", ","), default=None, help="decimal mark of the numbers (default .)")
    g.add_argument("--encoding", metavar="NAME", default=None, help="text encoding of CSV logs (default UTF-8; e.g. "
                   "latin-1, cp1252)")


def _synth_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every synth subcommand: the device, the output file, the seed, --quiet."""
    p.add_argument("--preset", default="paper", help="device preset name (data_synth/presets/NAME.toml)")
    p.add_argument("--device", metavar="FILE.toml", help="device TOML file (overrides --preset)")
    p.add_argument("--out", required=True, metavar="LOG.csv",
                   help="output CSV (written atomically; an existing file needs --overwrite)")
    p.add_argument("--seed", type=SEED, default=0, help="random seed: the same seed gives the same file")
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def _prior_arg(text: str):
    from ..priors import parse_assignment

    try:
        return parse_assignment(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="gyroid",
        description="System identification for differential-mode Coriolis vibratory gyroscopes "
                    "(axisymmetric resonators: ring, hemisphere, cylinder, MEMS disk).",
        epilog=EPILOG_CONVENTIONS + "\nexamples:\n  gyroid synth turntable --preset paper --out paper.csv\n"
               "  gyroid fit paper.csv --out fit/ --latitude-deg 50.45 --fix k=0.6\n"
               "  gyroid synth static --out static.csv && gyroid noise static.csv --model fit/ --out noise/\n"
               "  gyroid zero-search --model fit/ --out zs/ --replicates 20\n"
               "  gyroid design --budget-s 3600 --out plan/ && gyroid synth turntable --plan plan/plan.csv --out p.csv\n"
               "  gyroid synth ringdown --out rd.csv && gyroid fit paper.csv --ringdown rd.csv --latitude-deg 50.45 --out fitA/\n",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"gyroid {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    fit = sub.add_parser(
        "fit", help="fit the measurement model to turntable CSV logs",
        description="Fit seed eq. (12) to turntable logs (schema: time_s, theta_deg, table_rate_dps, "
                    "temperature_c, z_x, z_y; extra columns ignored). Plateaus are runs of constant "
                    "(theta_deg, table_rate_dps); their first --settle-s seconds are dropped. The fit is "
                    "optimistix Dogleg (trust-region least squares) on the plateau means, with errors from the scatter of "
                    "the plateau means about the model (honest under drift). Without a fixed parameter "
                    "only the six products and the derived angles are identifiable, and the absolute "
                    "parameters are reported as null (docs/physics.md §5).",
        epilog=EPILOG_CONVENTIONS + "\noutputs in DIR: fit.json, plateaus.csv, fig3_scale_factors.png, "
               "fig4_biases.png, residuals.png\n",
        formatter_class=_Formatter,
    )
    _data_options(fit)
    fit.add_argument("--white-noise-errors", action="store_true",
                     help="report sample-level white-noise errors instead of the plateau-scatter ones "
                          "(overconfident on real logs with drift; for comparison only)")
    fit.add_argument("--max-steps", type=number(1, 100_000, integer=True), default=200, help="least-squares solver step limit")
    budget = fit.add_argument_group("uncertainty budget (GUM Type B; each a ± half-width, taken as rectangular)")
    budget.add_argument("--table-rate-accuracy", metavar="PPM", type=number(0, 1e5), default=None,
                        help="rate-table scale accuracy [ppm]; the data cannot reveal it (k·D moves with it)")
    budget.add_argument("--temperature-accuracy-c", metavar="C", type=number(0, 100), default=None,
                        help="accuracy of the logged temperature [°C] (moves the temperature-model results)")
    budget.add_argument("--latitude-accuracy-deg", metavar="DEG", type=number(0, 90), default=None,
                        help="accuracy of --latitude-deg [°] (moves the Earth rate Ω_E sin φ, hence θ₀)")
    fit.add_argument("--ringdown", metavar="RD.csv", help="ring-down log (record, time_s, theta_deg, temperature_c, "
                     "x_out, y_out): makes d_xx, d_yy, d_xy absolute and, with the turntable, all six parameters")
    fit.add_argument("--whole-angle", metavar="WA.csv", help="whole-angle log (time_s, table_rate_dps, temperature_c, "
                     "x_out, y_out): k from the precession rate (needs --ringdown for the pickoff ratio)")
    fit.add_argument("--resonant-frequency-hz", type=number(0, 1e9, open_lo=True), help="report Q = pi f tau (with --ringdown)")
    fit.add_argument("--no-plots", action="store_true", help="skip the PNG figures (saves ~2 s)")
    fit.set_defaults(func="fit")

    mc = sub.add_parser(
        "mcmc", help="posterior of the turntable model with emcee", formatter_class=_Formatter,
        description="Sample the posterior of the turntable model with emcee's ensemble sampler, started from "
                    "the least-squares fit. The likelihood is the fit's (plateau means, white noise plus REML "
                    "drift); the noise is profiled, i.e. fixed at its least-squares estimate. Priors per "
                    "parameter (SI units): normal(mu,sigma), lognormal(mu,sigma) (of log x), uniform(lo,hi), "
                    "halfnormal(sigma), flat (default), fixed(value). Without a prior or fixed value that pins "
                    "the gauge (docs/physics.md §5) only products and derived quantities are reported.",
        epilog="outputs in DIR: posterior.json, chain.npz (resumable with --resume), corner_parameters.png "
               "(or corner_products.png), corner_derived.png, trace.png\n",
    )
    _data_options(mc)
    mc.add_argument("--prior", type=_prior_arg, action="append", default=[], metavar="NAME=DIST",
                    help="prior on a parameter, e.g. k=normal(0.6,0.03). Repeatable; overrides --priors")
    mc.add_argument("--priors", metavar="FILE.toml", help="priors from a TOML file ([priors] NAME = \"DIST\")")
    mc.add_argument("--walkers", type=number(2, 100_000, integer=True), default=32, help="ensemble size (>= 2 x sampled parameters)")
    mc.add_argument("--steps", type=number(1, 10_000_000, integer=True), default=3000, help="steps per walker (added to the stored chain with --resume)")
    mc.add_argument("--seed", type=SEED, default=None, help="random seed of the walker start and the sampler "
                    "(default 0); --resume continues the stored random state instead, and says so if --seed is given")
    mc.add_argument("--resume", action="store_true", help="continue the chain stored in DIR/chain.npz")
    mc.add_argument("--no-plots", action="store_true", help="skip the corner and trace plots")
    mc.set_defaults(func="mcmc")

    lut = sub.add_parser(
        "lut", help="temperature -> wave-angle lookup tables for firmware", formatter_class=_Formatter,
        description="Fit the temperature model to thermal-chamber logs (temperature plateaus with rotation, "
                    "or ramps) and tabulate θ_B(T) and θ_MK(T) with 1σ, the predicted residual differential "
                    "bias and the scale factor at the tabulated angle, and an extrapolation flag. The paper's "
                    "two-angle procedure (eq. 20) is computed on the same data for comparison.",
        epilog="outputs in DIR: lut.csv, lut.json, lut.h (per --format), lut.png, fit.json\n",
    )
    _data_options(lut, temperature_default="auto")
    lut.add_argument("--t-min", type=number(**TEMPERATURE_C), default=-40.0, help="first table temperature [°C]")
    lut.add_argument("--t-max", type=number(**TEMPERATURE_C), default=85.0, help="last table temperature [°C]")
    lut.add_argument("--t-step", type=number(0, 1000, open_lo=True), default=None,
                     help="table step [°C]; default: the coarsest of 1, 0.5, 0.25, 0.2, 0.1, 0.05 at which linear "
                          "interpolation between rows stays within the table's 1σ (finer only where a knee bends "
                          "the angles)")
    lut.add_argument("--format", default="csv,json,c", help="comma-separated subset of csv, json, c")
    lut.add_argument("--max-sigma-deg", type=number(0, 90, open_lo=True), default=0.01, metavar="DEG",
                     help="refuse the table (exit 3, no lut.h) when the 1σ of θ_B or θ_MK exceeds this anywhere in "
                          "the tested range [°]")
    lut.add_argument("--firmware-rate-hz", type=number(0, 1e7, open_lo=True), default=None, metavar="HZ",
                     help="rate at which firmware filters its temperature reading when the fit found a thermal lag "
                          "(the filter's coefficient in lut.json and lut.h); default: the log's sample rate")
    lut.add_argument("--device", default=None, help="device name for the metadata (default: first log's name)")
    lut.add_argument("--posterior", metavar="DIR", help="take the 1σ of θ_B(T), θ_MK(T) from a `gyroid mcmc` run "
                     "on the same logs with the same --temperature-model and --fix (DIR/chain.npz)")
    lut.add_argument("--no-plots", action="store_true", help="skip lut.png")
    lut.add_argument("--population-prior", metavar="FILE", help="calibrate from a short chamber plan with a fleet's "
                     "population model as prior (population.json of `gyroid fleet report`, or its folder): each table "
                     "column is the population curve conditioned on this log's per-temperature fits, with the "
                     "posterior's 1σ; refused (exit 3) when the unit's data conflict with the population")
    lut.set_defaults(func="lut")

    ap = sub.add_parser(
        "apply-lut", help="residual bias of a log recorded while θ followed a table", formatter_class=_Formatter,
        description="Evaluate a log recorded while the wave angle followed a gyroid table: the residual "
                    "differential bias per temperature bin, V = (z_y − z_x)/SF(T) − Ω [°/s], against the raw "
                    "θ = 0 bias of the table's model (the paper's 3000× claim, over temperature).",
    )
    ap.add_argument("log", metavar="LOG.csv")
    ap.add_argument("--lut", required=True, metavar="lut.json", help="table written by gyroid lut")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ",
                    help="site latitude [°]: the Earth rate is subtracted. Required unless --no-earth-rate")
    ap.add_argument("--no-earth-rate", action="store_true", help="the log has no Earth rate in it")
    ap.add_argument("--bin-c", type=number(0, 1000, open_lo=True), default=1.0, help="temperature bin [°C]")
    ap.add_argument("--quiet", action="store_true")
    ap.set_defaults(func="apply_lut")

    fl = sub.add_parser("fleet", help="calibrate many units on Dask", formatter_class=_Formatter,
                        description="Fleet calibration on dask.distributed (docs/cli.md, gyroid fleet).")
    flsub = fl.add_subparsers(dest="fleet_command", metavar="SUBCOMMAND")
    flsub.required = True
    fr = flsub.add_parser(
        "run", help="calibrate every unit of a manifest", formatter_class=_Formatter,
        description="Calibrate every unit of a manifest (CSV or TOML: serial, turntable, thermal, ringdown, static "
                    "logs and options) with the single-unit commands, as a Dask task graph per unit (fit -> lut -> "
                    "noise -> verdict). Results: DIR/units/SERIAL/{fit,lut,noise}/ and unit.json, DIR/fleet.parquet "
                    "(one row per unit), and the calibration registry (DIR/registry.sqlite). A unit whose inputs, "
                    "options and gyroid version have not changed is skipped; a failing unit is recorded and the "
                    "others go on; tasks of a worker that dies are retried.")
    fr.add_argument("manifest", metavar="MANIFEST", help="manifest.csv or manifest.toml")
    fr.add_argument("--out", required=True, metavar="DIR", help="fleet folder (kept between runs: a re-run resumes)")
    fr.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                    help="an existing Dask scheduler (start one with `dask scheduler` and `dask worker ADDRESS`); "
                         "default: a LocalCluster of processes, one per core")
    fr.add_argument("--workers", type=number(1, 1024, integer=True), default=None,
                    help="LocalCluster worker processes (default: the number of cores)")
    fr.add_argument("--registry", metavar="PATH", default=None, help="calibration registry (default DIR/registry.sqlite)")
    fr.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ",
                    help="site latitude for units whose manifest row gives none")
    fr.add_argument("--fix", type=_fix_pair, action="append", default=[], metavar="NAME=VALUE",
                    help="fix a parameter for units whose manifest row gives no fix (e.g. k=0.6)")
    fr.add_argument("--temperature-model", type=_tmodel, default=None, metavar="MODEL",
                    help="the lut's temperature model for units whose manifest row gives none (default: lut's auto)")
    fr.add_argument("--quiet", action="store_true")
    fr.add_argument("--strict", action="store_true", help="exit 3 when any unit fails (results are still written)")
    fr.set_defaults(func="fleet_run")
    fp = flsub.add_parser(
        "report", help="outliers, spec verdicts, yield and plots of a calibrated fleet", formatter_class=_Formatter,
        description="Read DIR/fleet.parquet and the units' tables; flag outliers (each unit's shift along every SI "
                    "parameter's direction in the log products, in population sigma from the other units, "
                    "Bonferroni over the parameters: gyroid/population.py) naming the driving parameter; judge every "
                    "unit against --spec limits (the first failed limit named) and give the yield. From the "
                    "per-temperature fits in the units' lut.json (outliers and failed units left out), estimate the "
                    "population model of the table's temperature curves (random-effects REML), the prior of "
                    "`gyroid lut --population-prior` and `gyroid design --target lut --population-prior`. Writes "
                    "DIR/report/: report.json, units.csv, population.json, histograms.png, theta_b_fan.png, "
                    "population.png.")
    fp.add_argument("fleet_dir", metavar="DIR", help="a `gyroid fleet run` folder")
    fp.add_argument("--spec", metavar="spec.toml", help="[limits] COLUMN = {min = ..., max = ...} on fleet-table columns "
                    "(also theta_b_range_deg: the lut's θ_B(T) range)")
    fp.add_argument("--no-plots", action="store_true")
    fp.add_argument("--quiet", action="store_true")
    fp.add_argument("--overwrite", action="store_true", help="replace an earlier report")
    fp.add_argument("--strict", action="store_true", help="exit 3 when a unit is an outlier or fails the spec")
    fp.set_defaults(func="fleet_report")

    rg = sub.add_parser("registry", help="read the calibration registry", formatter_class=_Formatter,
                        description="Read the SQLite calibration registry that `gyroid fleet run` writes.")
    rgsub = rg.add_subparsers(dest="registry_command", metavar="SUBCOMMAND")
    rgsub.required = True
    rl = rgsub.add_parser("latest", help="the latest calibration of a serial")
    rl.add_argument("serial")
    rs = rgsub.add_parser("list", help="every calibration (optionally of one version or verdict)")
    rs.add_argument("--version", dest="gyroid_version", default=None, metavar="V", help="only this gyroid version")
    rs.add_argument("--verdict", choices=("pass", "fail"), default=None)
    rx = rgsub.add_parser("export", help="the registry as a Parquet table")
    rx.add_argument("--format", choices=("parquet",), default="parquet")
    rx.add_argument("--out", required=True, metavar="FILE.parquet")
    rx.add_argument("--overwrite", action="store_true")
    for r, name in ((rl, "latest"), (rs, "list"), (rx, "export")):
        r.add_argument("--registry", required=True, metavar="PATH", help="the registry (a fleet's DIR/registry.sqlite)")
        r.set_defaults(func="registry_" + name)

    cv = sub.add_parser(
        "convert", help="validate a log once and write it as typed Parquet or Feather", formatter_class=_Formatter,
        description="Read a log (CSV, Parquet, Feather or HDF5; any column map), validate it as fit does, and write it "
                    "in the schema's names and units as float64 Parquet (zstd) or, for a .feather / .arrow output, "
                    "Feather, with the schema version, the units and the source in the file's metadata. Every "
                    "command reads and reduces the result about 2.5x faster than the CSV (2.46 M rows: 0.18 s "
                    "against 0.43 s on 2 cores), with a third of the disk. Streams: memory does not grow with the "
                    "log's length.")
    cv.add_argument("log", metavar="LOG.csv", help="the log to convert")
    cv.add_argument("out", metavar="LOG.parquet", help="the file to write (.parquet, or .feather / .arrow)")
    cv.add_argument("--kind", choices=tuple(KINDS), default="turntable",
                    help="the log's schema: turntable (also thermal), ringdown, whole-angle, static, plan")
    cv.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    cv.add_argument("--quiet", action="store_true")
    _format_options(cv)
    cv.set_defaults(func="convert")

    synth = sub.add_parser("synth", help="generate synthetic logs", formatter_class=_Formatter,
                           description="Generate synthetic logs of a simulated device.")
    ssub = synth.add_subparsers(dest="kind", metavar="KIND")
    ssub.required = True
    tt = ssub.add_parser(
        "turntable", help="a turntable log (41 angles × ±60 °/s by default)", formatter_class=_Formatter,
        description="Turntable log from the steady-state equations (seed eq. 12) with first-order "
                    "settling after each plateau change, correlated channel noise (σ_x, σ_y, ρ of seed "
                    "Fig. 5) and the Earth rate at the preset's latitude. The same seed gives the same file.",
    )
    _synth_options(tt)
    tt.add_argument("--sample-rate-hz", type=RATE_HZ, help="sampling rate [Hz] (preset: 500)")
    tt.add_argument("--dwell-s", type=number(0, 1e7, open_lo=True), help="plateau length [s] (preset: 6)")
    tt.add_argument("--theta-step-deg", type=number(0, 180, open_lo=True), help="wave-angle step [°] (preset: 4.5, from 0 to 180)")
    tt.add_argument("--rates-dps", type=RATES, help="table rates per angle [°/s], comma separated (preset: 60,-60)")
    tt.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    tt.add_argument("--drift", type=DRIFT, metavar="QX,QY",
                    help="random-walk bias density per channel [output/√s] (preset: 0,0)")
    tt.add_argument("--engine", choices=("static", "dynamic"), default="static",
                    help="static: the steady-state equations with first-order settling; dynamic: the closed-loop "
                         "resonator simulator (averaged model), settling from the loops")
    tt.add_argument("--plan", metavar="plan.csv", help="plateaus from a CSV (theta_deg, table_rate_dps, dwell_s"
                    "[, temperature_c]), e.g. written by gyroid design; replaces the preset's plan")
    tt.set_defaults(func="synth_turntable")
    th = ssub.add_parser(
        "thermal", help="a thermal-chamber log", formatter_class=_Formatter,
        description="Thermal-chamber log of a device whose parameters follow its [thermal] laws (smooth, not "
                    "polynomial). Plans: plateaus (every 10 °C from −40 to +70, θ = 0/11.25/22.5/33.75/45° at "
                    "±60 °/s and at rest, 30 s each), two-angle (a ramp at rest, θ alternating 0/45° every 60 s), "
                    "lut (a ramp at rest, θ following --lut), ramps (heating and cooling legs between --t-start and "
                    "--t-stop, soaked at each end, the turntable cycling through the plateau plan's θ and rates, 10 s "
                    "each). --lag-s makes the resonator lag the logged chamber temperature.",
    )
    _synth_options(th)
    th.add_argument("--plan", choices=("plateaus", "two-angle", "lut", "ramps"), default="plateaus")
    th.add_argument("--lut", metavar="lut.json", help="table for --plan lut")
    th.add_argument("--sample-rate-hz", type=RATE_HZ, default=10.0)
    th.add_argument("--t-start", type=number(**TEMPERATURE_C), default=-40.0, help="ramp start [°C]")
    th.add_argument("--t-stop", type=number(**TEMPERATURE_C), default=85.0, help="ramp end [°C]")
    th.add_argument("--ramp-c-per-min", type=number(0, 1000, open_lo=True), default=1.0, help="ramp rate [°C/min]")
    th.add_argument("--legs", type=number(1, 1000, integer=True), default=2, help="--plan ramps: number of ramps (heating, cooling, …)")
    th.add_argument("--soak-s", type=number(0, 1e7), default=600.0, help="--plan ramps: soak at each end [s]")
    th.add_argument("--lag-s", type=number(0, 1e6), default=0.0,
                    help="thermal lag τ_th of the resonator behind the logged chamber temperature [s]")
    th.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    th.set_defaults(func="synth_thermal")
    st = ssub.add_parser(
        "static", help="a static noise record (seed Figs. 5-6)", formatter_class=_Formatter,
        description="Static record at one wave angle (default θ_MK), table at rest, with the preset's correlated "
                    "channel noise (σ_x, σ_y, ρ of seed Fig. 5), optional random-walk drift and vibration segments "
                    "(a common-mode disturbance: the device file's [vibration] table). Columns vibration_g and "
                    "vibration_hz are added when --vibration is given.",
    )
    _synth_options(st)
    st.add_argument("--duration-s", type=DURATION_S, default=600.0, help="record length [s]")
    st.add_argument("--sample-rate-hz", type=RATE_HZ, default=600.0, help="sampling rate [Hz] (seed Fig. 5: 600)")
    st.add_argument("--theta-deg", type=ANGLE_DEG, default=None, help="wave angle [°] (default: the device's θ_MK)")
    st.add_argument("--vibration", type=_vibrations, default=(), metavar="G@HZ,...",
                    help="vibration conditions, e.g. 1@100,3@100,1@300,3@300: each gets an equal share of the "
                         "record after a quiet first share")
    st.add_argument("--drift", type=DRIFT, metavar="QX,QY", help="random-walk bias density [output/√s]")
    st.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    st.set_defaults(func="synth_static")

    rd = ssub.add_parser(
        "ringdown", help="free-decay (ring-down) records through the resonator model", formatter_class=_Formatter,
        description="Free decays of the device's resonator (gyroid/resonator.py): one record per wave angle, starting "
                    "when the drive is switched off with the wave at theta_deg. The averaged free decay is exact: "
                    "Q(t) = expm(-C t/2) Q0. Columns: record, time_s, theta_deg, temperature_c, x_out, y_out, where "
                    "x_out = P_x (in-phase amplitude of x) and P_x is the x pickoff gain (= D_y of eq. 12).",
    )
    _synth_options(rd)
    rd.add_argument("--thetas", type=numbers(-360, 360, max_count=1000), default="0,15,30,45,60,75", metavar="DEG,...",
                    help="wave angles of the free decays [°]")
    rd.add_argument("--duration-s", type=DURATION_S, default=5.0, help="length of each record [s]")
    rd.add_argument("--sample-rate-hz", type=RATE_HZ, default=100.0)
    rd.add_argument("--noise-scale", type=number(0, 1e6), default=1.0, help="multiplies the preset's channel noise")
    rd.set_defaults(func="synth_ringdown")
    wa = ssub.add_parser(
        "whole-angle", help="a whole-angle (rate-integrating) record", formatter_class=_Formatter,
        description="The wave left free (energy loop on) on a constant table rate. Columns: time_s, table_rate_dps, "
                    "temperature_c, x_out, y_out (in-phase pickoff amplitudes); the mechanical angle is "
                    "1/2 atan2(y_out/P_y, x_out/P_x) and precesses at -(k/2) Omega.",
    )
    _synth_options(wa)
    wa.add_argument("--rate-dps", type=number(-1e5, 1e5), default=100.0)
    wa.add_argument("--duration-s", type=DURATION_S, default=20.0)
    wa.add_argument("--sample-rate-hz", type=RATE_HZ, default=100.0)
    wa.add_argument("--theta-deg", type=ANGLE_DEG, default=0.0, help="initial (electrical) wave angle")
    wa.add_argument("--isotropic", action="store_true", help="make the damping isotropic (no angle-dependent drift)")
    wa.add_argument("--latitude-deg", type=_latitude)
    wa.set_defaults(func="synth_whole_angle")
    sf = ssub.add_parser(
        "fleet", help="units drawn around a population device: their logs, a manifest, the truth apart",
        formatter_class=_Formatter,
        description="Draw units around a preset (each SI parameter log-normal with a spread of 1-10 %, each "
                    "temperature-law coefficient with 20 % of its size: data_synth/fleet.py) and write, per unit, "
                    "DIR/SERIAL/turntable.csv and DIR/SERIAL/thermal.csv, then DIR/manifest.csv for `gyroid fleet "
                    "run` and the truth in DIR/truth/units.json (never read by gyroid).")
    sf.add_argument("--units", type=number(1, 100_000, integer=True), required=True, help="how many units")
    sf.add_argument("--out", required=True, metavar="DIR", help="folder for the fleet (created)")
    sf.add_argument("--preset", default="paper", help="the population device (data_synth/presets/NAME.toml)")
    sf.add_argument("--seed", type=SEED, default=0, help="random seed: the same seed gives the same fleet")
    sf.add_argument("--turntable-hz", type=RATE_HZ, default=None, help="turntable sample rate (default the preset's)")
    sf.add_argument("--thermal-hz", type=RATE_HZ, default=10.0, help="thermal-chamber sample rate")
    sf.add_argument("--no-thermal", action="store_true", help="turntable logs only")
    sf.add_argument("--temperatures", type=_grid, default="-40:70:10", metavar="START:STOP:STEP",
                    help="chamber temperatures of the thermal logs [degC] (or a comma-separated list: a short plan, "
                         "e.g. --temperatures=-40,-10,40,70, for a unit calibrated with a population prior)")
    sf.add_argument("--quiet", action="store_true")
    sf.set_defaults(func="synth_fleet")

    nz = sub.add_parser(
        "noise", help="Allan deviation, IEEE 952 coefficients, PSD and eq. 17 of a static record",
        formatter_class=_Formatter,
        description="Noise analysis of a static record (θ and table rate constant) in the four channels X, Y, "
                    "Y−X and X+Y, in rate units: X = z_x/MK_x, Y = z_y/MK_y, Y−X = (z_y−z_x)/(MK_x+MK_y), "
                    "X+Y = (z_x+z_y)/(MK_x+MK_y) (X reads −Ω). Overlapping Allan deviation (allantools) with "
                    "χ² intervals (Greenhall EDF); angle random walk, bias instability and rate random walk by the "
                    "IEEE Std 952 conventions; inter-channel correlation ρ and σ_{y−x} against seed eq. (17); a "
                    "Welch PSD. With vibration_g / vibration_hz columns, the σ reduction min(σ_x,σ_y)/σ_{y−x} per "
                    "vibration condition (seed Fig. 6).",
        epilog="scale factors (one is needed):\n  --model DIR/fit.json   MK_x, MK_y of the fitted model at the record's θ "
               "and mean temperature\n  --scale-factors MX,MY  given directly [output/(°/s)]\n\n"
               "outputs in DIR: noise.json, allan.csv, psd.csv, fig5_channels.png, allan.png, psd.png "
               "(+ fig6_vibration.png)\n",
    )
    nz.add_argument("log", metavar="LOG.csv")
    nz.add_argument("--out", required=True, metavar="DIR")
    src = nz.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", metavar="fit.json", help="fit written by gyroid fit (file or its folder)")
    src.add_argument("--scale-factors", type=SCALE_FACTORS, metavar="MX,MY", help="MK_x, MK_y [output/(°/s)]")
    nz.add_argument("--no-plots", action="store_true")
    nz.add_argument("--quiet", action="store_true")
    nz.set_defaults(func="noise")

    kf = sub.add_parser(
        "kalman", help="replay a log through the sum-channel Kalman filter (real-time bias correction)",
        formatter_class=_Formatter,
        description="Estimate the drift of the bias components (seed eq. 16) from the sum channel X+Y with a Kalman "
                    "filter (online) and an RTS smoother (offline), and correct the differential channel with them. "
                    "The state is the deviation of (D_x d_xx, D_y d_yy, D_x d_xy) from the fitted model (a random "
                    "walk: common fractional damping drift --q-common plus independent drift --q-independent), "
                    "optionally with linear temperature coefficients (--beta-sd). The sum channel measures one "
                    "combination of the three; the differential bias is corrected only as far as the drift model "
                    "correlates the two (rho_sum_diff in the report; see gyroid/kalman.py).",
        epilog="tuning: --noise DIR/noise.json (from gyroid noise on a static record) sets the measurement noise from "
               "the X+Y angle random walk and the drift from its rate random walk, split by --common-fraction; "
               "--q-common / --q-independent override. Without --noise the measurement noise comes from fit.json.\n\n"
               "outputs in DIR: kalman.csv (per block), kalman.json, kalman.png\n",
    )
    kf.add_argument("log", metavar="LOG.csv", help="a record at a fixed wave angle, ideally theta_MK")
    kf.add_argument("--model", required=True, metavar="fit.json", help="fit written by gyroid fit (file or folder)")
    kf.add_argument("--out", required=True, metavar="DIR")
    kf.add_argument("--noise", metavar="noise.json", help="gyroid noise result for the tuning")
    kf.add_argument("--q-common", type=number(0, 1e3), metavar="Q", help="common fractional damping drift [1/sqrt(s)]")
    kf.add_argument("--q-independent", type=number(0, 1e3), metavar="Q", help="independent product drift [output/sqrt(s)]")
    kf.add_argument("--common-fraction", type=_fraction, default=1.0,
                    help="share of the sum-channel RRW attributed to common-mode drift (with --noise)")
    kf.add_argument("--beta-sd", type=number(0, 1e3), default=0.0, help="prior sd of linear temperature coefficients "
                    "[output/degC] (0: not estimated)")
    kf.add_argument("--p0-sd", type=number(0, 1e6), default=0.0, help="prior sd of the bias products at the start [output]")
    kf.add_argument("--block-s", type=number(0, 1e6, open_lo=True), default=1.0, help="filter step: samples are averaged in blocks [s]")
    kf.add_argument("--latitude-deg", type=_latitude, default=None, help="site latitude for the rate error against "
                    "the table (default: the fit's)")
    kf.add_argument("--no-plots", action="store_true")
    kf.add_argument("--quiet", action="store_true")
    kf.set_defaults(func="kalman")

    zs = sub.add_parser(
        "zero-search", help="rehearse the Y-channel zero-bias angle search on a virtual gyro",
        formatter_class=_Formatter,
        description="Search the wave angle theta_0 where the Y-channel bias V_y = B_y/MK_y vanishes (seed Fig. 7) on a "
                    "virtual gyro built from a fit: each measurement sets theta, waits --settle-s (first-order settling, "
                    "--settle-tau-s), averages --average-s of samples with the fit's channel noise, and reads "
                    "V_y = mean(z_y)/MK_y - Omega_E sin(phi). Procedures: paper (linear extrapolation through 0 and "
                    "--h-deg, then bisection of the step from dtheta = V/A_an), secant, brent, newton (from the model's "
                    "theta_0 with the model's slope). Each stops at measured |V_y| < --tol-dps.",
        epilog="The virtual device equals the fitted model unless --mismatch scales its products (e.g. "
               "--mismatch D_x_d_xy=1.02), which rehearses a model that is slightly wrong.\n\n"
               "outputs in DIR: zero_search.json, zero_search.csv (every measurement), zero_search.png\n",
    )
    zs.add_argument("--model", required=True, metavar="fit.json", help="fit written by gyroid fit (file or folder)")
    zs.add_argument("--out", required=True, metavar="DIR")
    zs.add_argument("--procedure", default="all", choices=("all", "paper", "secant", "brent", "newton"))
    zs.add_argument("--temperature-c", type=number(**TEMPERATURE_C), default=None, help="device temperature (default: the fit's reference)")
    zs.add_argument("--average-s", type=number(0, 1e6, open_lo=True), default=10.0, help="averaging time per measurement [s]")
    zs.add_argument("--settle-s", type=number(0, 1e6), default=1.0, help="wait after each change of theta [s]")
    zs.add_argument("--settle-tau-s", type=number(0, 1e4), default=0.08, help="settling time constant of the virtual gyro [s]")
    zs.add_argument("--tol-dps", type=number(0, 1e3, open_lo=True), default=0.002, help="stop at measured |V_y| below this [deg/s]")
    zs.add_argument("--max-measurements", type=number(1, 100_000, integer=True), default=40)
    zs.add_argument("--h-deg", type=number(0, 90, open_lo=True), default=4.5, help="second angle of the paper/secant start, bracket width")
    zs.add_argument("--a-an", type=number(0, 1e9, open_lo=True), default=None, help="A_an of the paper's step [deg/s per rad] "
                    "(default 2B/MK_y(0) from the model's harmonic bias, seed eqs. 18-19)")
    zs.add_argument("--mismatch", type=_fix_product, action="append", default=[], metavar="PRODUCT=FACTOR",
                    help="scale a product of the virtual device (repeatable; D_y_d_xy follows the constraint)")
    zs.add_argument("--replicates", type=number(1, 100_000, integer=True), default=1, help="repeat each procedure with seeds seed..seed+N-1")
    zs.add_argument("--seed", type=SEED, default=0)
    zs.add_argument("--latitude-deg", type=_latitude, default=None, help="site latitude (default: the fit's)")
    zs.add_argument("--no-plots", action="store_true")
    zs.add_argument("--quiet", action="store_true")
    zs.set_defaults(func="zero_search")

    sc = sub.add_parser(
        "schedule", help="optimal wave-angle schedule theta(t) over a temperature profile (casadi/IPOPT)",
        formatter_class=_Formatter,
        description="Solve for the wave angle theta(t) on the profile's time grid that minimises the time-averaged "
                    "error budget: w_bias V_d^2 (differential bias, deg/s) + w_disturbance L^2 (leakage of a "
                    "common-mode disturbance --disturbance-dps through MK_y - MK_x) + w_noise N_d^2 (ARW^2 of Y-X, "
                    "eq. 17) + w_slew (dtheta/dt)^2, subject to |dtheta/dt| <= --max-slew-dps and --theta-bounds. "
                    "IPOPT (casadi), warm-started from the pointwise optimum. --static gives the single best angle "
                    "per temperature and over the whole profile instead. --robust DIR minimises the mean budget over "
                    "posterior samples of a gyroid mcmc run.",
        epilog="temperature profile CSV: columns time_s, temperature_c (time increasing).\n"
               "A solve that fails or stops early is reported (schedule.json, exit 1) and no schedule is written.\n\n"
               "outputs in DIR: schedule.csv, schedule.json, schedule.png (--static: static.csv, static.json)\n",
    )
    sc.add_argument("--model", required=True, metavar="fit.json", help="fit written by gyroid fit (file or folder)")
    sc.add_argument("--temperature-profile", required=True, metavar="T.csv")
    sc.add_argument("--out", required=True, metavar="DIR")
    sc.add_argument("--weights", type=_weights, default=None, metavar="bias=1,disturbance=1,noise=1,slew=1e-6",
                    help="weights of the budget terms (any subset; others keep their defaults)")
    sc.add_argument("--disturbance-dps", type=number(0, 1e6), default=0.0, help="common-mode disturbance level delta [deg/s]")
    sc.add_argument("--max-slew-dps", type=number(0, 1e6, open_lo=True), default=None, help="slew limit |dtheta/dt| [deg/s]")
    sc.add_argument("--theta-bounds", type=numbers(-360, 360, count=2), default="2,43", metavar="LO,HI",
                    help="bounds on theta [deg], between two electrodes")
    sc.add_argument("--theta-start", type=ANGLE_DEG, default=None, help="fixed theta at the first time [deg]")
    sc.add_argument("--theta-end", type=ANGLE_DEG, default=None, help="fixed theta at the last time [deg]")
    sc.add_argument("--robust", metavar="DIR", help="gyroid mcmc output: minimise the mean budget over its samples")
    sc.add_argument("--scenarios", type=number(1, 100_000, integer=True), default=64, help="posterior samples used by --robust")
    sc.add_argument("--static", action="store_true", help="best single angle per temperature and over the profile")
    sc.add_argument("--t-step", type=number(0, 1000, open_lo=True), default=1.0, help="temperature grid step of --static [degC]")
    sc.add_argument("--tol", type=number(0, 1, open_lo=True), default=1e-10, help="IPOPT tolerance")
    sc.add_argument("--max-iter", type=number(1, 1_000_000, integer=True), default=500, help="IPOPT iteration limit")
    sc.add_argument("--no-plots", action="store_true")
    sc.add_argument("--quiet", action="store_true")
    sc.set_defaults(func="schedule")

    de = sub.add_parser(
        "design", help="optimal calibration test plan (dwell per angle and rate) from the Fisher information",
        formatter_class=_Formatter,
        description="Choose the averaging time of every candidate plateau (theta, table rate[, temperature]) that "
                    "minimises the predicted variance of the target, within --budget-s of total test time with "
                    "--settle-s charged per plateau (and --soak-s per temperature for --target lut). Fisher "
                    "information of the measurement model under white noise (the fit's sigma_x, sigma_y, rho); "
                    "c-optimal for theta_b, A- or D-optimal for the products, the mean variance of theta_B(T) and "
                    "theta_MK(T) over the table for lut. Solved with casadi/IPOPT. The design is compared with the "
                    "paper's uniform 4.5 deg plan and the two-angle 0/45 deg plan at equal time.",
        epilog="The plan CSV (theta_deg, table_rate_dps, dwell_s[, temperature_c]) runs with\n"
               "  gyroid synth turntable --plan DIR/plan.csv   (plans with temperature_c give a chamber log)\n"
               "so that the prediction can be checked by simulation (studies/design_check.py does).\n\n"
               "outputs in DIR: plan.csv, design.json, design.png\n",
    )
    de.add_argument("--budget-s", type=number(0, 1e8, open_lo=True, what="three years"), default=None,
                    help="total test time [s], settling included (required, except with --population-prior)")
    de.add_argument("--out", required=True, metavar="DIR")
    src = de.add_mutually_exclusive_group()
    src.add_argument("--model", metavar="fit.json", help="nominal device: a fit (file or folder)")
    src.add_argument("--preset", default="paper", help="nominal device: a data_synth preset (default)")
    src.add_argument("--device", metavar="FILE.toml", help="nominal device: a device TOML file")
    de.add_argument("--target", choices=("theta_b", "products", "lut"), default="theta_b")
    de.add_argument("--criterion", choices=("A", "D"), default="A", help="for --target products")
    de.add_argument("--rates", type=RATES, default="60,-60,0", metavar="R,...", help="candidate table rates [deg/s]")
    de.add_argument("--angles-grid", type=_grid, default="0:90:4.5", metavar="START:STOP:STEP",
                    help="candidate wave angles [deg] (or a comma-separated list)")
    de.add_argument("--settle-s", type=number(0, 1e5), default=1.0, help="settling charged per plateau (dropped by the fit)")
    de.add_argument("--temperatures", type=_grid, default="-40:70:10", metavar="START:STOP:STEP",
                    help="candidate chamber temperatures [degC] (--target lut)")
    de.add_argument("--degree", type=number(0, 6, integer=True), default=2, help="polynomial temperature model degree (--target lut)")
    de.add_argument("--soak-s", type=number(0, 1e6), default=1800.0, help="chamber soak charged per temperature (--target lut)")
    de.add_argument("--thermal-lag-s", type=number(0, 1e6), default=0.0, metavar="S",
                    help="--target lut: the resonator's lag behind the chamber sensor [s] (from a fit.json's "
                         "thermal_lag): the soak is raised to what the lag needs, and a two-leg ramp plan is quoted")
    de.add_argument("--population-prior", metavar="FILE", help="--target lut: the shortest chamber plan (fewest "
                    "temperatures, least averaging) that reaches --target-sigma-deg on theta_B(T) over --table for a unit "
                    "calibrated with this population model as prior (population.json of `gyroid fleet report`)")
    de.add_argument("--target-sigma-deg", type=number(0, 90, open_lo=True), default=1e-4, metavar="DEG",
                    help="--population-prior: the 1σ of theta_B to reach everywhere on --table [°]")
    de.add_argument("--table", type=_grid, default="-40:70:5", metavar="START:STOP:STEP",
                    help="temperatures where the lut target's variance is averaged [degC]")
    de.add_argument("--sample-rate-hz", type=RATE_HZ, help="sampling rate (default: the model's)")
    de.add_argument("--latitude-deg", type=_latitude, help="site latitude (default: the model's)")
    de.add_argument("--no-plots", action="store_true")
    de.add_argument("--quiet", action="store_true")
    de.set_defaults(func="design")
    for name, p in [*sub.choices.items(), *(("synth " + k, v) for k, v in ssub.choices.items()),
                    *(("fleet " + k, v) for k, v in flsub.choices.items())]:
        _finish(name, p)
    return parser


KINDS = {"turntable": ("TURNTABLE_COLUMNS", ("table_rate_measured_dps", "theta_measured_deg")),
         "ringdown": ("RINGDOWN_COLUMNS", ()), "whole-angle": ("WHOLE_ANGLE_COLUMNS", ()),
         "static": ("TURNTABLE_COLUMNS", ("vibration_g", "vibration_hz")), "plan": ("PLAN_COLUMNS", ("temperature_c",))}
"""`gyroid convert --kind`: the `gyroid.log` schema (required columns, optional ones) of each kind of log. A turntable
log's measured rate and angle (`gyroid.log.MEASURED_COLUMNS`) go with it: dropped, the converted log's fit took the
commanded values, 273σ from the CSV's on a table with a rate error per plateau (a blind review)."""

EXAMPLES = {
    "fit": ["gyroid synth turntable --out tt.csv --seed 1",
            "gyroid fit tt.csv --out fit/ --latitude-deg 50.45              # products and angles; parameters null",
            "gyroid fit tt.csv --out fitk/ --latitude-deg 50.45 --fix k=0.6  # one gauge fixed: all six parameters",
            "gyroid fit tt.csv --out fitb/ --latitude-deg 50.45 --table-rate-accuracy 50 --latitude-accuracy-deg 0.01"
            "  # + GUM budget"],
    "mcmc": ["gyroid mcmc tt.csv --out post/ --latitude-deg 50.45 --prior 'k=normal(0.6,0.03)' --steps 3000",
             "gyroid mcmc tt.csv --out post/ --latitude-deg 50.45 --prior 'k=normal(0.6,0.03)' --steps 1000 --resume"],
    "lut": ["gyroid synth thermal --out thermal.csv",
            "gyroid lut thermal.csv --out lut/ --latitude-deg 50.45 --fix k=0.6 --t-min -40 --t-max 85",
            "gyroid lut short.csv --population-prior fleet/report/population.json --out lut/ --latitude-deg 50.45"],
    "apply-lut": ["gyroid synth thermal --plan lut --lut lut/lut.json --out follow.csv",
                  "gyroid apply-lut follow.csv --lut lut/lut.json --out applied/ --latitude-deg 50.45"],
    "convert": ["gyroid convert tt.csv tt.parquet",
                "gyroid convert daq.csv daq.parquet --columns map.toml --decimal , --encoding latin-1",
                "gyroid convert rd.csv rd.feather --kind ringdown"],
    "synth": ["gyroid synth turntable --out tt.csv --seed 1", "gyroid synth thermal --out thermal.csv"],
    "synth fleet": ["gyroid synth fleet --units 40 --out fleet/ --seed 1",
                    "gyroid synth fleet --units 5 --out new/ --seed 2 --temperatures=-40,-10,40,70"],
    "fleet": ["gyroid synth fleet --units 40 --out fleet/ && gyroid fleet run fleet/manifest.csv --out cal/ --latitude-deg 50.45 --fix k=0.6"],
    "fleet run": ["gyroid fleet run fleet/manifest.csv --out cal/ --latitude-deg 50.45 --fix k=0.6",
                  "gyroid fleet run fleet/manifest.csv --out cal/ --scheduler tcp://127.0.0.1:8786"],
    "fleet report": ["gyroid fleet report cal/ --spec spec.toml",
                     "gyroid lut new/SN0001/thermal.csv --population-prior cal/report/population.json --latitude-deg 50.45 "
                     "--out new-lut/"],
    "registry": ["gyroid registry latest SN0001 --registry cal/registry.sqlite",
                 "gyroid registry list --verdict fail --registry cal/registry.sqlite",
                 "gyroid registry export --out registry.parquet --registry cal/registry.sqlite"],
    "synth turntable": ["gyroid synth turntable --out tt.csv --seed 1",
                        "gyroid synth turntable --out fast.csv --sample-rate-hz 50 --theta-step-deg 9",
                        "gyroid synth turntable --engine dynamic --out dyn.csv"],
    "synth thermal": ["gyroid synth thermal --out thermal.csv",
                      "gyroid synth thermal --plan two-angle --out ramp.csv --ramp-c-per-min 2",
                      "gyroid synth thermal --plan ramps --legs 2 --lag-s 600 --out legs.csv"],
    "synth static": ["gyroid synth static --out static.csv --vibration 1@100,3@300"],
    "synth ringdown": ["gyroid synth ringdown --out rd.csv --thetas 0,22.5,45,67.5"],
    "synth whole-angle": ["gyroid synth whole-angle --out wa.csv --isotropic --rate-dps 100"],
    "noise": ["gyroid synth static --out static.csv --duration-s 120",
              "gyroid noise static.csv --model fit/ --out noise/",
              "gyroid noise static.csv --scale-factors 0.0114,0.0114 --out noise2/"],
    "kalman": ["gyroid synth static --out static.csv --drift 2e-4,2e-4",
               "gyroid kalman static.csv --model fit/ --q-common 2e-5 --out kf/"],
    "zero-search": ["gyroid zero-search --model fit/ --out zs/ --replicates 20",
                    "gyroid zero-search --model fit/ --out zs2/ --procedure secant --mismatch D_x_d_xy=1.02"],
    "schedule": ["gyroid schedule --model fitT/ --temperature-profile T.csv --out sched/ --max-slew-dps 0.01",
                 "gyroid schedule --model fitT/ --temperature-profile T.csv --out best/ --static"],
    "design": ["gyroid design --budget-s 3600 --out plan/",
               "gyroid design --target lut --population-prior fleet/report/population.json --target-sigma-deg 2e-4 "
               "--out chamber/",
               "gyroid synth turntable --plan plan/plan.csv --out planned.csv"],
}
"""One or more example command lines per subcommand, printed at the end of its --help."""


STRICT = {
    "fit": "any failed adequacy check: settling, settling_time, settling_model, angle_harmonics, rate_sign, "
           "scale_factor_linearity, rate_offset, plateau_pairs, time_order, covariance, and for a temperature model "
           "temperature_structure, "
           "heating_cooling, temperature_coverage, thermal_lag_identifiable, selection_edge (docs/adequacy.md; "
           "within_plateau_chi2 only warns "
           "where the fit's drift model can explain it)",
    "lut": "any adequacy check of the temperature-model fit (also residual structure in T, heating against cooling)",
    "mcmc": "a chain shorter than 50 autocorrelation times",
    "apply-lut": "bins outside the table's tested temperatures",
    "kalman": "innovations inconsistent with the drift model, or a removable fraction the rate error contradicts",
}
"""Commands whose results carry checks, and what `--strict` turns into exit 3."""


def _finish(name: str, p: argparse.ArgumentParser) -> None:
    """Common options and the examples of one subcommand's parser."""
    if any("--out" in a.option_strings for a in p._actions) and name != "fleet run":   # a fleet folder is reused
        p.add_argument("--overwrite", action="store_true",
                       help="replace an existing --out (a result folder is swapped in whole, in one rename)")
    if name in STRICT:
        p.add_argument("--strict", action="store_true",
                       help="exit 3 when a check of the result fails (" + STRICT[name] + "); results are still "
                            "written and marked")
    if name in EXAMPLES:
        p.epilog = (p.epilog.rstrip() + "\n\n" if p.epilog else "") + "examples:\n" + "".join(
            f"  {line}\n" for line in EXAMPLES[name])
        p.formatter_class = _Formatter


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gyroid")
    except PackageNotFoundError:
        return "unknown"



"""The ``gyroid`` command line: argument parsing and calls into the library, nothing else.

Heavy modules (jax, pandas, matplotlib) are imported only inside the commands, so that
``gyroid --help`` answers at once.
"""

from __future__ import annotations

import argparse
import sys
import time

EPILOG_CONVENTIONS = """\
conventions:
  theta_deg       wave angle from X_in, mechanical degrees (scale factors and biases have period 180°)
  rates           °/s, positive right-handed about the sensitive axis; the Earth rate Ω_E sin φ
                  (Ω_E = 15.041 °/h) is added to the table rate when --latitude-deg is given
  k               Coriolis coupling of seed eq. (2): the mechanical wave precesses at −(k/2)Ω
  products        k_D_x, k_D_y in output/(°/s); D_x_d_xx, D_y_d_yy, D_x_d_xy, D_y_d_xy in output
  parameters      SI: D_x, D_y in output/(rad/s), d_* in 1/s, k dimensionless
"""


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def _fix_pair(text: str) -> tuple[str, float]:
    from .params import PARAM_NAMES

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


def _latitude(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not -90.0 <= v <= 90.0:
        raise argparse.ArgumentTypeError(f"latitude {v:g}° is outside [-90, 90]")
    return v


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{v:g} must be >= 0")
    return v


def _positive(text: str) -> float:
    v = _nonneg(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return v


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyroid",
        description="System identification for differential-mode Coriolis vibratory gyroscopes "
                    "(axisymmetric resonators: ring, hemisphere, cylinder, MEMS disk).",
        epilog=EPILOG_CONVENTIONS + "\nexample:\n  gyroid synth turntable --preset paper --out paper.csv\n"
               "  gyroid fit paper.csv --out fit/ --latitude-deg 50.45 --fix k=0.6\n",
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
                    "parameters are reported as null (physics.md §5).",
        epilog=EPILOG_CONVENTIONS + "\noutputs in DIR: fit.json, plateaus.csv, fig3_scale_factors.png, "
               "fig4_biases.png, residuals.png\n",
        formatter_class=_Formatter,
    )
    fit.add_argument("logs", nargs="+", metavar="LOG.csv", help="turntable log(s); several are concatenated")
    fit.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files replaced atomically)")
    fit.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ",
                     help="site latitude [°]; adds Ω_E sin φ to the table rate. Omitted: no Earth rate")
    fit.add_argument("--fix", type=_fix_pair, action="append", default=[], metavar="NAME=VALUE",
                     help="fix a parameter in SI units (e.g. k=0.6); one non-zero value pins the gauge "
                          "so that all six parameters are reported. Repeatable")
    fit.add_argument("--settle-s", type=_nonneg, default=1.0, metavar="S",
                     help="seconds dropped at the start of each plateau (control-loop settling)")
    fit.add_argument("--white-noise-errors", action="store_true",
                     help="report sample-level white-noise errors instead of the plateau-scatter ones "
                          "(overconfident on real logs with drift; for comparison only)")
    fit.add_argument("--max-steps", type=int, default=200, help="least-squares solver step limit")
    fit.add_argument("--no-plots", action="store_true", help="skip the PNG figures (saves ~2 s)")
    fit.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    fit.set_defaults(func=cmd_fit)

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
    tt.add_argument("--preset", default="paper", help="device preset name (data_synth/presets/NAME.toml)")
    tt.add_argument("--device", metavar="FILE.toml", help="device TOML file (overrides --preset)")
    tt.add_argument("--out", required=True, metavar="LOG.csv", help="output CSV (written atomically)")
    tt.add_argument("--seed", type=int, default=0, help="random seed")
    tt.add_argument("--sample-rate-hz", type=_positive, help="sampling rate [Hz] (preset: 500)")
    tt.add_argument("--dwell-s", type=_positive, help="plateau length [s] (preset: 6)")
    tt.add_argument("--theta-step-deg", type=_positive, help="wave-angle step [°] (preset: 4.5, from 0 to 180)")
    tt.add_argument("--rates-dps", type=_floats, help="table rates per angle [°/s], comma separated (preset: 60,-60)")
    tt.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    tt.add_argument("--drift", type=_floats, metavar="QX,QY",
                    help="random-walk bias density per channel [output/√s] (preset: 0,0)")
    tt.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    tt.set_defaults(func=cmd_synth_turntable)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gyroid")
    except PackageNotFoundError:
        return "unknown"


class _Progress:
    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:6.2f} s] {msg}", file=sys.stderr, flush=True)


def cmd_fit(a) -> int:
    say = _Progress(a.quiet)
    from .io import figure_png, read_log, to_json, write_outputs

    log = read_log(a.logs)
    say(f"read {len(log)} rows from {len(log.files)} file(s)")
    from .fit import fit_summary, fit_turntable
    from .plateaus import plateaus

    pl = plateaus(log, settle_s=a.settle_s)
    say(f"{len(pl)} plateaus, {pl.n_samples} samples after dropping {a.settle_s:g} s of settling each"
        + (f" ({pl.n_dropped_plateaus} plateaus too short, dropped)" if pl.n_dropped_plateaus else ""))
    fixed = dict(a.fix)
    res = fit_turntable(pl, fixed=fixed, latitude_deg=a.latitude_deg, max_steps=a.max_steps,
                        excess_noise=not a.white_noise_errors, source=log.files[0])
    say(f"fit {'converged' if res.converged else 'DID NOT CONVERGE: ' + res.message} in {res.solver_steps} "
        f"solver steps, {res.n_iterations} noise iteration(s) (first solve incl. compile "
        f"{res.timings_s['first_solve_incl_compile']:.2f} s, report {res.timings_s['report_incl_compile']:.2f} s)")
    if a.latitude_deg is None:
        say("note: no --latitude-deg given, the Earth rate is not included in the rate")
    doc = fit_summary(res, pl, log.files, log.sha256, a.settle_s)
    files = {"fit.json": to_json(doc), "plateaus.csv": _plateau_csv(pl, res, log.files)}
    if not a.no_plots:
        from .plots import bias_figure, per_angle_estimates, residual_figure, scale_factor_figure

        est = per_angle_estimates(pl, res)
        files["fig3_scale_factors.png"] = figure_png(scale_factor_figure(est, res))
        files["fig4_biases.png"] = figure_png(bias_figure(est, res))
        files["residuals.png"] = figure_png(residual_figure(pl, res))
        say("plotted")
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    _print_fit(doc)
    return 0 if res.converged else 1


def _plateau_csv(pl, res, files) -> str:
    import numpy as np

    from .io import csv_text

    se = res.plateau_stderr
    return csv_text({
        "file": np.array(files)[pl.file], "first_line": pl.first_line, "theta_deg": pl.theta_deg,
        "table_rate_dps": pl.table_rate_dps, "temperature_c": pl.temperature_c, "n": pl.n,
        "t_start_s": pl.t_start_s, "z_x_mean": pl.mean[:, 0], "z_y_mean": pl.mean[:, 1],
        "z_x_stderr": se[:, 0], "z_y_stderr": se[:, 1],
        "z_x_residual": res.residuals[:, 0], "z_y_residual": res.residuals[:, 1],
    })


def _print_fit(doc: dict) -> None:
    out = ["products:"]
    for n, v in doc["products"].items():
        out.append(f"  {n:<10} {v['value']: .9g} ± {v['stderr']:.3g}  [{v['unit']}]")
    out.append("derived:")
    for n in ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "theta0_x_deg", "mk_d", "diff_bias_at_mk_dps"):
        v = doc["derived"][n]
        out.append(f"  {n:<20} {v['value']: .6f} ± {v['stderr']:.2g}  [{v['unit']}]")
    if doc["parameters"]["k"] is None:
        out.append("parameters: not identifiable (fix one, e.g. --fix k=0.6)")
    else:
        out.append("parameters:")
        for n, v in doc["parameters"].items():
            tag = " (fixed)" if v["fixed"] else ""
            out.append(f"  {n:<5} {v['value']: .9g} ± {v['stderr']:.3g}  [{v['unit']}]{tag}")
    print("\n".join(out))


def cmd_synth_turntable(a) -> int:
    say = _Progress(a.quiet)
    from data_synth import load_device, paper_plan, turntable_log

    from .io import csv_text, write_atomic

    try:
        dev = load_device(a.device or a.preset)
    except (ValueError, OSError, KeyError) as err:
        from .errors import InputError

        raise InputError(a.device or a.preset, None, f"cannot load device: {err}") from None
    plan = dict(dev.plan)
    if a.dwell_s:
        plan["dwell_s"] = a.dwell_s
    if a.theta_step_deg:
        plan["theta_step_deg"] = a.theta_step_deg
    if a.rates_dps:
        plan["rates_dps"] = a.rates_dps
    noise = dict(dev.noise)
    if a.drift:
        qx, qy = (a.drift * 2)[:2]
        noise["drift_x_per_sqrt_s"], noise["drift_y_per_sqrt_s"] = qx, qy
    dev = dev.__class__(dev.name, dev.params, noise, dev.site, plan)
    cols = turntable_log(dev, seed=a.seed, plan=paper_plan(plan), latitude_deg=a.latitude_deg,
                         sample_rate_hz=a.sample_rate_hz)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(cols['time_s'])} rows ({dev.name} device, seed {a.seed}) to {a.out}")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .errors import InputError

    try:
        return args.func(args)
    except InputError as err:
        print(str(err), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""The ``gyroid`` command line: argument parsing and calls into the library, nothing else.

Heavy modules (jax, pandas, matplotlib) are imported only inside the commands, so that
``gyroid --help`` answers at once.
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
    from .model import PRODUCT_NAMES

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
    from .schedule import Weights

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


def _grid(text: str) -> list[float]:
    """START:STOP:STEP (inclusive) or a comma-separated list of numbers."""
    try:
        if ":" in text:
            a, b, c = (float(v) for v in text.split(":"))
            if c <= 0 or b < a:
                raise ValueError
            return [round(a + i * c, 9) for i in range(int(math.floor((b - a) / c + 1e-9)) + 1)]
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP:STEP or a comma-separated list, got {text!r}") from None


def _fraction(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text}")
    return v


def _tmodel(text: str):
    from .temperature import parse_temperature_model

    try:
        return parse_temperature_model(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _data_options(p: argparse.ArgumentParser, temperature_default=("fixed", 0)) -> None:
    """Options shared by every command that reads turntable logs and fits them."""
    p.add_argument("logs", nargs="+", metavar="LOG.csv", help="turntable log(s); several are concatenated")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files replaced atomically)")
    p.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ",
                   help="site latitude [°]; adds Ω_E sin φ to the table rate. Omitted: no Earth rate")
    p.add_argument("--fix", type=_fix_pair, action="append", default=[], metavar="NAME=VALUE",
                   help="fix a parameter in SI units (e.g. k=0.6); one non-zero value pins the gauge "
                        "so that all six parameters are reported. Repeatable")
    p.add_argument("--settle-s", type=_nonneg, default=1.0, metavar="S",
                   help="seconds dropped at the start of each plateau (control-loop settling)")
    p.add_argument("--temperature-model", type=_tmodel, default=temperature_default, metavar="MODEL",
                   help="every free parameter as a function of T: const, poly:DEGREE (in T - T_ref), poly:auto "
                        "(degree by BIC), poly:cv (leave-one-temperature-out cross-validation), spline:K (cubic "
                        "smoothing spline with K B-splines, penalty by GCV) or spline:K:LAMBDA")
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")


def _prior_arg(text: str):
    from .priors import parse_assignment

    try:
        return parse_assignment(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
                    "parameters are reported as null (physics.md §5).",
        epilog=EPILOG_CONVENTIONS + "\noutputs in DIR: fit.json, plateaus.csv, fig3_scale_factors.png, "
               "fig4_biases.png, residuals.png\n",
        formatter_class=_Formatter,
    )
    _data_options(fit)
    fit.add_argument("--white-noise-errors", action="store_true",
                     help="report sample-level white-noise errors instead of the plateau-scatter ones "
                          "(overconfident on real logs with drift; for comparison only)")
    fit.add_argument("--max-steps", type=int, default=200, help="least-squares solver step limit")
    fit.add_argument("--ringdown", metavar="RD.csv", help="ring-down log (record, time_s, theta_deg, temperature_c, "
                     "x_out, y_out): makes d_xx, d_yy, d_xy absolute and, with the turntable, all six parameters")
    fit.add_argument("--whole-angle", metavar="WA.csv", help="whole-angle log (time_s, table_rate_dps, temperature_c, "
                     "x_out, y_out): k from the precession rate (needs --ringdown for the pickoff ratio)")
    fit.add_argument("--resonant-frequency-hz", type=_positive, help="report Q = pi f tau (with --ringdown)")
    fit.add_argument("--no-plots", action="store_true", help="skip the PNG figures (saves ~2 s)")
    fit.set_defaults(func=cmd_fit)

    mc = sub.add_parser(
        "mcmc", help="posterior of the turntable model with emcee", formatter_class=_Formatter,
        description="Sample the posterior of the turntable model with emcee's ensemble sampler, started from "
                    "the least-squares fit. The likelihood is the fit's (plateau means, white noise plus REML "
                    "drift); the noise is profiled, i.e. fixed at its least-squares estimate. Priors per "
                    "parameter (SI units): normal(mu,sigma), lognormal(mu,sigma) (of log x), uniform(lo,hi), "
                    "halfnormal(sigma), flat (default), fixed(value). Without a prior or fixed value that pins "
                    "the gauge (physics.md §5) only products and derived quantities are reported.",
        epilog="example:\n  gyroid mcmc paper.csv --out post/ --latitude-deg 50.45 --prior k=normal(0.6,0.03)\n\n"
               "outputs in DIR: posterior.json, chain.npz (resumable with --resume), corner_parameters.png "
               "(or corner_products.png), corner_derived.png, trace.png\n",
    )
    _data_options(mc)
    mc.add_argument("--prior", type=_prior_arg, action="append", default=[], metavar="NAME=DIST",
                    help="prior on a parameter, e.g. k=normal(0.6,0.03). Repeatable; overrides --priors")
    mc.add_argument("--priors", metavar="FILE.toml", help="priors from a TOML file ([priors] NAME = \"DIST\")")
    mc.add_argument("--walkers", type=int, default=32, help="ensemble size (>= 2 x sampled parameters)")
    mc.add_argument("--steps", type=int, default=3000, help="steps per walker (added to the stored chain with --resume)")
    mc.add_argument("--seed", type=int, default=0, help="random seed (walker start and sampler)")
    mc.add_argument("--resume", action="store_true", help="continue the chain stored in DIR/chain.npz")
    mc.add_argument("--no-plots", action="store_true", help="skip the corner and trace plots")
    mc.set_defaults(func=cmd_mcmc)

    lut = sub.add_parser(
        "lut", help="temperature -> wave-angle lookup tables for firmware", formatter_class=_Formatter,
        description="Fit the temperature model to thermal-chamber logs (temperature plateaus with rotation, "
                    "or ramps) and tabulate θ_B(T) and θ_MK(T) with 1σ, the predicted residual differential "
                    "bias and the scale factor at the tabulated angle, and an extrapolation flag. The paper's "
                    "two-angle procedure (eq. 20) is computed on the same data for comparison.",
        epilog="example:\n  gyroid lut thermal.csv --out lut/ --latitude-deg 50.45 --fix k=0.6 --t-min -40 --t-max 85\n\n"
               "outputs in DIR: lut.csv, lut.json, lut.h (per --format), lut.png, fit.json\n",
    )
    _data_options(lut, temperature_default=("bic", None))
    lut.add_argument("--t-min", type=float, default=-40.0, help="first table temperature [°C]")
    lut.add_argument("--t-max", type=float, default=85.0, help="last table temperature [°C]")
    lut.add_argument("--t-step", type=_positive, default=1.0, help="table step [°C]")
    lut.add_argument("--format", default="csv,json,c", help="comma-separated subset of csv, json, c")
    lut.add_argument("--device", default=None, help="device name for the metadata (default: first log's name)")
    lut.add_argument("--posterior", metavar="DIR", help="take the 1σ of θ_B(T), θ_MK(T) from a `gyroid mcmc` run "
                     "on the same logs with the same --temperature-model and --fix (DIR/chain.npz)")
    lut.set_defaults(func=cmd_lut)

    ap = sub.add_parser(
        "apply-lut", help="residual bias of a log recorded while θ followed a table", formatter_class=_Formatter,
        description="Evaluate a log recorded while the wave angle followed a gyroid table: the residual "
                    "differential bias per temperature bin, V = (z_y − z_x)/SF(T) − Ω [°/s], against the raw "
                    "θ = 0 bias of the table's model (the paper's 3000× claim, over temperature).",
    )
    ap.add_argument("log", metavar="LOG.csv")
    ap.add_argument("--lut", required=True, metavar="lut.json", help="table written by gyroid lut")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--latitude-deg", type=_latitude, default=None, metavar="φ", help="site latitude [°]")
    ap.add_argument("--bin-c", type=_positive, default=1.0, help="temperature bin [°C]")
    ap.add_argument("--quiet", action="store_true")
    ap.set_defaults(func=cmd_apply_lut)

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
    tt.add_argument("--engine", choices=("static", "dynamic"), default="static",
                    help="static: the steady-state equations with first-order settling; dynamic: the closed-loop "
                         "resonator simulator (averaged model), settling from the loops")
    tt.add_argument("--plan", metavar="plan.csv", help="plateaus from a CSV (theta_deg, table_rate_dps, dwell_s"
                    "[, temperature_c]), e.g. written by gyroid design; replaces the preset's plan")
    tt.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    tt.set_defaults(func=cmd_synth_turntable)
    th = ssub.add_parser(
        "thermal", help="a thermal-chamber log", formatter_class=_Formatter,
        description="Thermal-chamber log of a device whose parameters follow its [thermal] laws (smooth, not "
                    "polynomial). Plans: plateaus (every 10 °C from −40 to +70, θ = 0/11.25/22.5/33.75/45° at "
                    "±60 °/s and at rest, 30 s each), two-angle (a ramp at rest, θ alternating 0/45° every 60 s), "
                    "lut (a ramp at rest, θ following --lut).",
    )
    th.add_argument("--preset", default="paper")
    th.add_argument("--device", metavar="FILE.toml")
    th.add_argument("--out", required=True, metavar="LOG.csv")
    th.add_argument("--plan", choices=("plateaus", "two-angle", "lut"), default="plateaus")
    th.add_argument("--lut", metavar="lut.json", help="table for --plan lut")
    th.add_argument("--seed", type=int, default=0)
    th.add_argument("--sample-rate-hz", type=_positive, default=10.0)
    th.add_argument("--t-start", type=float, default=-40.0, help="ramp start [°C]")
    th.add_argument("--t-stop", type=float, default=85.0, help="ramp end [°C]")
    th.add_argument("--ramp-c-per-min", type=_positive, default=1.0, help="ramp rate [°C/min]")
    th.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    th.add_argument("--quiet", action="store_true")
    th.set_defaults(func=cmd_synth_thermal)
    st = ssub.add_parser(
        "static", help="a static noise record (seed Figs. 5-6)", formatter_class=_Formatter,
        description="Static record at one wave angle (default θ_MK), table at rest, with the preset's correlated "
                    "channel noise (σ_x, σ_y, ρ of seed Fig. 5), optional random-walk drift and vibration segments "
                    "(a common-mode disturbance: the device file's [vibration] table). Columns vibration_g and "
                    "vibration_hz are added when --vibration is given.",
    )
    st.add_argument("--preset", default="paper")
    st.add_argument("--device", metavar="FILE.toml")
    st.add_argument("--out", required=True, metavar="LOG.csv")
    st.add_argument("--seed", type=int, default=0)
    st.add_argument("--duration-s", type=_positive, default=600.0, help="record length [s]")
    st.add_argument("--sample-rate-hz", type=_positive, default=600.0, help="sampling rate [Hz] (seed Fig. 5: 600)")
    st.add_argument("--theta-deg", type=float, default=None, help="wave angle [°] (default: the device's θ_MK)")
    st.add_argument("--vibration", type=_vibrations, default=(), metavar="G@HZ,...",
                    help="vibration conditions, e.g. 1@100,3@100,1@300,3@300: each gets an equal share of the "
                         "record after a quiet first share")
    st.add_argument("--drift", type=_floats, metavar="QX,QY", help="random-walk bias density [output/√s]")
    st.add_argument("--latitude-deg", type=_latitude, help="site latitude [°] (preset: 50.45)")
    st.add_argument("--quiet", action="store_true")
    st.set_defaults(func=cmd_synth_static)

    rd = ssub.add_parser(
        "ringdown", help="free-decay (ring-down) records through the resonator model", formatter_class=_Formatter,
        description="Free decays of the device's resonator (gyroid/resonator.py): one record per wave angle, starting "
                    "when the drive is switched off with the wave at theta_deg. The averaged free decay is exact: "
                    "Q(t) = expm(-C t/2) Q0. Columns: record, time_s, theta_deg, temperature_c, x_out, y_out, where "
                    "x_out = P_x (in-phase amplitude of x) and P_x is the x pickoff gain (= D_y of eq. 12).",
    )
    rd.add_argument("--preset", default="paper")
    rd.add_argument("--device", metavar="FILE.toml")
    rd.add_argument("--out", required=True, metavar="LOG.csv")
    rd.add_argument("--thetas", type=_floats, default=[0.0, 15.0, 30.0, 45.0, 60.0, 75.0], metavar="DEG,...")
    rd.add_argument("--duration-s", type=_positive, default=5.0, help="length of each record [s]")
    rd.add_argument("--sample-rate-hz", type=_positive, default=100.0)
    rd.add_argument("--noise-scale", type=_nonneg, default=1.0, help="multiplies the preset's channel noise")
    rd.add_argument("--seed", type=int, default=0)
    rd.add_argument("--quiet", action="store_true")
    rd.set_defaults(func=cmd_synth_ringdown)
    wa = ssub.add_parser(
        "whole-angle", help="a whole-angle (rate-integrating) record", formatter_class=_Formatter,
        description="The wave left free (energy loop on) on a constant table rate. Columns: time_s, table_rate_dps, "
                    "temperature_c, x_out, y_out (in-phase pickoff amplitudes); the mechanical angle is "
                    "1/2 atan2(y_out/P_y, x_out/P_x) and precesses at -(k/2) Omega.",
    )
    wa.add_argument("--preset", default="paper")
    wa.add_argument("--device", metavar="FILE.toml")
    wa.add_argument("--out", required=True, metavar="LOG.csv")
    wa.add_argument("--rate-dps", type=float, default=100.0)
    wa.add_argument("--duration-s", type=_positive, default=20.0)
    wa.add_argument("--sample-rate-hz", type=_positive, default=100.0)
    wa.add_argument("--theta-deg", type=float, default=0.0, help="initial (electrical) wave angle")
    wa.add_argument("--isotropic", action="store_true", help="make the damping isotropic (no angle-dependent drift)")
    wa.add_argument("--latitude-deg", type=_latitude)
    wa.add_argument("--seed", type=int, default=0)
    wa.add_argument("--quiet", action="store_true")
    wa.set_defaults(func=cmd_synth_whole_angle)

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
    src.add_argument("--scale-factors", type=_floats, metavar="MX,MY", help="MK_x, MK_y [output/(°/s)]")
    nz.add_argument("--no-plots", action="store_true")
    nz.add_argument("--quiet", action="store_true")
    nz.set_defaults(func=cmd_noise)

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
    kf.add_argument("--q-common", type=_nonneg, metavar="Q", help="common fractional damping drift [1/sqrt(s)]")
    kf.add_argument("--q-independent", type=_nonneg, metavar="Q", help="independent product drift [output/sqrt(s)]")
    kf.add_argument("--common-fraction", type=_fraction, default=1.0,
                    help="share of the sum-channel RRW attributed to common-mode drift (with --noise)")
    kf.add_argument("--beta-sd", type=_nonneg, default=0.0, help="prior sd of linear temperature coefficients "
                    "[output/degC] (0: not estimated)")
    kf.add_argument("--p0-sd", type=_nonneg, default=0.0, help="prior sd of the bias products at the start [output]")
    kf.add_argument("--block-s", type=_positive, default=1.0, help="filter step: samples are averaged in blocks [s]")
    kf.add_argument("--latitude-deg", type=_latitude, default=None, help="site latitude for the rate error against "
                    "the table (default: the fit's)")
    kf.add_argument("--no-plots", action="store_true")
    kf.add_argument("--quiet", action="store_true")
    kf.set_defaults(func=cmd_kalman)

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
    zs.add_argument("--temperature-c", type=float, default=None, help="device temperature (default: the fit's reference)")
    zs.add_argument("--average-s", type=_positive, default=10.0, help="averaging time per measurement [s]")
    zs.add_argument("--settle-s", type=_nonneg, default=1.0, help="wait after each change of theta [s]")
    zs.add_argument("--settle-tau-s", type=_nonneg, default=0.08, help="settling time constant of the virtual gyro [s]")
    zs.add_argument("--tol-dps", type=_positive, default=0.002, help="stop at measured |V_y| below this [deg/s]")
    zs.add_argument("--max-measurements", type=int, default=40)
    zs.add_argument("--h-deg", type=_positive, default=4.5, help="second angle of the paper/secant start, bracket width")
    zs.add_argument("--a-an", type=_positive, default=None, help="A_an of the paper's step [deg/s per rad] "
                    "(default 2B/MK_y(0) from the model's harmonic bias, seed eqs. 18-19)")
    zs.add_argument("--mismatch", type=_fix_product, action="append", default=[], metavar="PRODUCT=FACTOR",
                    help="scale a product of the virtual device (repeatable; D_y_d_xy follows the constraint)")
    zs.add_argument("--replicates", type=int, default=1, help="repeat each procedure with seeds seed..seed+N-1")
    zs.add_argument("--seed", type=int, default=0)
    zs.add_argument("--latitude-deg", type=_latitude, default=None, help="site latitude (default: the fit's)")
    zs.add_argument("--no-plots", action="store_true")
    zs.add_argument("--quiet", action="store_true")
    zs.set_defaults(func=cmd_zero_search)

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
    sc.add_argument("--disturbance-dps", type=_nonneg, default=0.0, help="common-mode disturbance level delta [deg/s]")
    sc.add_argument("--max-slew-dps", type=_positive, default=float("inf"), help="slew limit |dtheta/dt| [deg/s]")
    sc.add_argument("--theta-bounds", type=_floats, default=[2.0, 43.0], metavar="LO,HI",
                    help="bounds on theta [deg], between two electrodes")
    sc.add_argument("--theta-start", type=float, default=None, help="fixed theta at the first time [deg]")
    sc.add_argument("--theta-end", type=float, default=None, help="fixed theta at the last time [deg]")
    sc.add_argument("--robust", metavar="DIR", help="gyroid mcmc output: minimise the mean budget over its samples")
    sc.add_argument("--scenarios", type=int, default=64, help="posterior samples used by --robust")
    sc.add_argument("--static", action="store_true", help="best single angle per temperature and over the profile")
    sc.add_argument("--t-step", type=_positive, default=1.0, help="temperature grid step of --static [degC]")
    sc.add_argument("--tol", type=_positive, default=1e-10, help="IPOPT tolerance")
    sc.add_argument("--max-iter", type=int, default=500, help="IPOPT iteration limit")
    sc.add_argument("--no-plots", action="store_true")
    sc.add_argument("--quiet", action="store_true")
    sc.set_defaults(func=cmd_schedule)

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
               "  gyroid synth turntable --plan DIR/plan.csv   (or synth thermal --plan-file for lut)\n"
               "so that the prediction can be checked by simulation (studies/design_check.py does).\n\n"
               "outputs in DIR: plan.csv, design.json, design.png\n",
    )
    de.add_argument("--budget-s", type=_positive, required=True, help="total test time [s], settling included")
    de.add_argument("--out", required=True, metavar="DIR")
    src = de.add_mutually_exclusive_group()
    src.add_argument("--model", metavar="fit.json", help="nominal device: a fit (file or folder)")
    src.add_argument("--preset", default="paper", help="nominal device: a data_synth preset (default)")
    src.add_argument("--device", metavar="FILE.toml", help="nominal device: a device TOML file")
    de.add_argument("--target", choices=("theta_b", "products", "lut"), default="theta_b")
    de.add_argument("--criterion", choices=("A", "D"), default="A", help="for --target products")
    de.add_argument("--rates", type=_floats, default=[60.0, -60.0, 0.0], metavar="R,...", help="candidate table rates [deg/s]")
    de.add_argument("--angles-grid", type=_grid, default=_grid("0:90:4.5"), metavar="START:STOP:STEP",
                    help="candidate wave angles [deg] (or a comma-separated list)")
    de.add_argument("--settle-s", type=_nonneg, default=1.0, help="settling charged per plateau (dropped by the fit)")
    de.add_argument("--temperatures", type=_grid, default=_grid("-40:70:10"), metavar="START:STOP:STEP",
                    help="candidate chamber temperatures [degC] (--target lut)")
    de.add_argument("--degree", type=int, default=2, help="polynomial temperature model degree (--target lut)")
    de.add_argument("--soak-s", type=_nonneg, default=1800.0, help="chamber soak charged per temperature (--target lut)")
    de.add_argument("--table", type=_grid, default=_grid("-40:70:5"), metavar="START:STOP:STEP",
                    help="temperatures where the lut target's variance is averaged [degC]")
    de.add_argument("--sample-rate-hz", type=_positive, help="sampling rate (default: the model's)")
    de.add_argument("--latitude-deg", type=_latitude, help="site latitude (default: the model's)")
    de.add_argument("--no-plots", action="store_true")
    de.add_argument("--quiet", action="store_true")
    de.set_defaults(func=cmd_design)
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


def _load(a, say):
    """Read the logs and reduce them to plateaus (shared by fit, mcmc, lut)."""
    from .io import read_log
    from .plateaus import plateaus

    log = read_log(a.logs)
    say(f"read {len(log)} rows from {len(log.files)} file(s)")
    pl = plateaus(log, settle_s=a.settle_s)
    say(f"{len(pl)} plateaus, {pl.n_samples} samples after dropping {a.settle_s:g} s of settling each"
        + (f" ({pl.n_dropped_plateaus} plateaus too short, dropped)" if pl.n_dropped_plateaus else ""))
    return log, pl


def _fit(a, say, log, pl, fixed: dict, excess_noise: bool = True, max_steps: int = 200):
    """The least-squares fit with the chosen temperature model (shared by fit, mcmc, lut)."""
    from .fit import fit_temperature

    selection, degree, *lam = a.temperature_model
    res, scores = fit_temperature(pl, selection, degree, fixed=fixed, latitude_deg=a.latitude_deg,
                                  max_steps=max_steps, excess_noise=excess_noise, source=log.files[0],
                                  smoothing=lam[0] if lam else None)
    if scores:
        what = "lambda" if selection == "spline" else "degree"
        say(f"temperature model by {'GCV' if selection == 'spline' else selection}: "
            + ", ".join(f"{what} {d:g}: {v:.4g}" for d, v in scores.items()) + f" -> {res.temperature_model.describe()}")
    say(f"fit {'converged' if res.converged else 'DID NOT CONVERGE: ' + res.message} in {res.solver_steps} "
        f"solver steps, {res.n_iterations} noise iteration(s) (first solve incl. compile "
        f"{res.timings_s['first_solve_incl_compile']:.2f} s, report {res.timings_s['report_incl_compile']:.2f} s)")
    if a.latitude_deg is None:
        say("note: no --latitude-deg given, the Earth rate is not included in the rate")
    a._scores = scores
    return res


def _load_and_fit(a, say, fixed: dict, excess_noise: bool = True, max_steps: int = 200):
    log, pl = _load(a, say)
    return log, pl, _fit(a, say, log, pl, fixed, excess_noise, max_steps)


def cmd_fit(a) -> int:
    say = _Progress(a.quiet)
    from .fit import fit_summary
    from .io import figure_png, to_json, write_outputs

    log, pl, res = _load_and_fit(a, say, dict(a.fix), excess_noise=not a.white_noise_errors, max_steps=a.max_steps)
    doc = fit_summary(res, pl, log.files, log.sha256, a.settle_s)
    if a.whole_angle and not a.ringdown:
        from .errors import InputError

        raise InputError("--whole-angle", None, "needs --ringdown too (the pickoff ratio P_x/P_y comes from it)")
    if a.ringdown:
        _joint(a, say, res, doc)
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


def _joint(a, say, res, doc) -> None:
    """--ringdown / --whole-angle: the joint fit of gyroid.joint; its parameters replace the gauge-free ones."""
    import numpy as np

    from . import joint
    from .errors import InputError
    from .io import read_log

    if res.temperature_model.n_basis > 1 or a.fix:
        raise InputError("--ringdown", None, "the joint fit takes a constant-temperature turntable fit without --fix")
    rd = read_log(a.ringdown, required=("record", "time_s", "theta_deg", "temperature_c", "x_out", "y_out"))
    records = []
    for rec in np.unique(rd["record"]):
        sel = rd["record"] == rec
        if sel.sum() < 5:
            raise InputError(a.ringdown, int(rd.line[np.argmax(sel)]), f"record {rec:g} has fewer than 5 samples")
        t = rd["time_s"][sel]
        records.append({"t": t - t[0], "x": rd["x_out"][sel], "y": rd["y_out"][sel]})
    wa = None
    if a.whole_angle:
        w = read_log(a.whole_angle, required=("time_s", "table_rate_dps", "temperature_c", "x_out", "y_out"))
        wa = {"t": w["time_s"], "x": w["x_out"], "y": w["y_out"], "rate": w["table_rate_dps"]}
    out = joint.fit_joint(np.array(res.products), res.cov_products, records, wa, res.earth_rate_dps,
                          a.resonant_frequency_hz)
    say(f"joint fit with {len(records)} ring-down record(s){' and a whole-angle record' if wa else ''}: "
        f"{'converged' if out['converged'] else 'DID NOT CONVERGE'} in {out['solver_steps']} steps, "
        f"chi2/dof {out['chi2'] / out['dof']:.3f}")
    units = {"k": "1", "D_x": "output/(rad/s)", "D_y": "output/(rad/s)", "d_xx": "1/s", "d_yy": "1/s", "d_xy": "1/s"}
    doc["parameters"] = {n: {**v, "fixed": False, "unit": units[n]} for n, v in out["parameters"].items()}
    doc["parameters_note"] = ("absolute parameters from the joint fit of the turntable products with the ring-down "
                              "records (gyroid/joint.py)" + (" and the whole-angle record" if wa else ""))
    doc["joint"] = {**{k: v for k, v in out.items() if k != "parameters"},
                    "inputs": [a.ringdown] + ([a.whole_angle] if wa else [])}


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


def cmd_mcmc(a) -> int:
    say = _Progress(a.quiet)
    import hashlib
    from pathlib import Path

    from .errors import InputError
    from .priors import pins_gauge, prior_tree, read_priors_toml

    priors = read_priors_toml(a.priors) if a.priors else {}
    priors.update(dict(a.prior))
    for n, v in a.fix:
        if n in dict(a.prior):
            raise InputError("<command line>", None, f"{n} has both --fix and --prior")
    tree = prior_tree(priors, dict(a.fix))
    fixed = {n: p.a for n, p in zip(tree._fields, tree) if p.kind == "fixed"}
    if a.walkers < 2 or a.steps < 1:
        raise InputError("<command line>", None, "--walkers and --steps must be positive")
    log, pl, res = _load_and_fit(a, say, fixed)
    import numpy as np

    from . import mcmc
    from .io import figure_png, to_json, write_atomic, write_outputs

    out = Path(a.out)
    store = out / "chain.npz"
    fingerprint = hashlib.sha256(repr((log.sha256, a.settle_s, a.latitude_deg, [str(p) for p in tree],
                                       a.walkers, a.temperature_model)).encode()).hexdigest()
    previous = None
    if a.resume:
        if not store.exists():
            raise InputError(store, None, "--resume: no stored chain here")
        previous = mcmc.from_npz(store, fingerprint)
        say(f"resuming a chain of {len(previous.chain)} steps")
    shown = ", ".join(f"{n}={p}" for n, p in zip(tree._fields, tree) if p.kind != "flat")
    say(f"sampling {a.steps} steps × {a.walkers} walkers with emcee (priors: {shown or 'flat'}"
        + ("" if pins_gauge(tree) else "; gauge not pinned: products only, internal k = 1") + ")")
    post = mcmc.sample(pl, res, tree, n_walkers=a.walkers, n_steps=a.steps, seed=a.seed, previous=previous,
                       progress=not a.quiet and sys.stderr.isatty(),
                       checkpoint=lambda p: write_atomic(store, mcmc.to_npz_bytes(p, fingerprint)))
    mcmc.summarize(post)
    # keep the coefficient samples for `gyroid lut --posterior` and `gyroid schedule --robust`
    import json

    tm = res.temperature_model
    write_atomic(store, mcmc.to_npz_bytes(post, fingerprint, coef_samples=mcmc.coefficient_samples(post),
                                          temperature_model=json.dumps(tm._asdict()),
                                          sources=np.array(log.sha256)))
    say(f"sampled in {post.timings_s['sampling']:.2f} s (setup incl. compile {post.timings_s['setup_incl_compile']:.2f} s); "
        f"max τ = {max(t for t in post.tau.values() if t):.1f} steps, burn-in {post.burn}, thin {post.thin}, "
        f"acceptance {post.acceptance_fraction.mean():.2f}")
    for w in post.warnings:
        print(f"warning: {w}", file=sys.stderr)
    doc = mcmc.posterior_summary(post, res, log.files, log.sha256)
    files = {"posterior.json": to_json(doc)}
    if not a.no_plots:
        from .plots import corner_figure, trace_figure

        if post.gauge_pinned:
            files["corner_parameters.png"] = figure_png(corner_figure(post.samples, post.sampled_parameters))
        else:
            files["corner_products.png"] = figure_png(corner_figure(post.samples, list(mcmc.PRODUCT_NAMES)))
        files["corner_derived.png"] = figure_png(corner_figure(
            post.samples, ["theta_mk_deg", "theta_b_deg", "theta0_y_deg", "diff_bias_at_mk_dps"],
            ["θ_MK [°]", "θ_B [°]", "θ₀ [°]", "B_d [°/s]"]))
        files["trace.png"] = figure_png(trace_figure(post))
    write_outputs(out, files)
    say(f"wrote {', '.join(files)} and chain.npz to {out}")
    lines = [f"{'quantity':<22}{'median':>14}{'sd':>11}{'ESS':>9}"]
    for k in ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "mk_d", "diff_bias_at_mk_dps"):
        d = doc["derived"][k]
        lines.append(f"{k:<22}{d['median']:>14.6g}{d['sd']:>11.3g}{d['ess']:>9.0f}")
    print("\n".join(lines))
    return 0


def cmd_lut(a) -> int:
    say = _Progress(a.quiet)
    from pathlib import Path

    from .errors import InputError

    formats = {f.strip() for f in a.format.split(",") if f.strip()}
    if not formats or formats - {"csv", "json", "c"}:
        raise InputError("--format", None, f"{a.format!r}: choose from csv, json, c")
    if not a.t_max > a.t_min:
        raise InputError("--t-max", None, "--t-max must be above --t-min")
    import numpy as np

    from . import lut as L
    from .fit import fit_summary
    from .io import figure_png, to_json, write_outputs
    from .plots import lut_figure

    log, pl = _load(a, say)
    grid = {"t_min_c": a.t_min, "t_max_c": a.t_max, "t_step_c": a.t_step}
    if np.all(pl.table_rate_dps == 0):  # logs at rest: the paper's two-angle procedure is all there is
        return _lut_two_angle(a, say, log, pl, formats, grid)
    res = _fit(a, say, log, pl, dict(a.fix))
    table = L.build_table(res, pl, a.t_min, a.t_max, a.t_step)
    uncertainty = "delta method through the temperature model"
    if a.posterior:
        coef = L.read_posterior_coefficients(Path(a.posterior) / "chain.npz", res.temperature_model, log.sha256)
        table["theta_b_sigma_deg"], table["theta_mk_sigma_deg"] = L.posterior_sigmas(
            res.temperature_model, coef, table["temperature_c"])
        uncertainty = f"posterior: half the 16-84 % interval of {len(coef)} samples from {a.posterior}"
        say(f"1σ from the posterior in {a.posterior} ({len(coef)} samples)")
    err = L.interpolation_error(table, L.model_curve(res))
    est = L.temperature_estimates(pl, dict(a.fix), a.latitude_deg, log.files[0])
    tm = res.temperature_model
    deg2 = 4 if tm.kind == "spline" else min(2 * max(tm.degree, 1), 8)  # each bias is a product of two parameters
    inside = table["extrapolated"] == 0
    try:
        two = L.two_angle(pl, res.earth_rate_dps, deg2, table["temperature_c"])["theta_b_deg"]
        two_doc = {"degree": deg2, "max_abs_difference_from_model_deg_in_tested_range":
                   float(np.max(np.abs(two - table["theta_b_deg"])[inside])) if inside.any() else None}
    except ValueError as e:
        two, two_doc = None, None
        say(f"two-angle method skipped: {e}")
    model = {"temperature_model": tm.describe(), "fixed": dict(a.fix), "latitude_deg": a.latitude_deg,
             "settle_s": a.settle_s, "selection_scores": a._scores}
    meta = L.metadata(log, a.device, model, pl, grid, uncertainty, err, _version(), two_angle=two_doc)
    files = L.table_files(table, meta, err, formats, figure_png(lut_figure(table, est, two)))
    files["fit.json"] = to_json(fit_summary(res, pl, log.files, log.sha256, a.settle_s))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    lo, hi = meta["tested_range_c"]
    print(f"theta_B(T): {table['theta_b_deg'][inside].min():.4f} .. {table['theta_b_deg'][inside].max():.4f} deg over "
          f"the tested {lo:.1f} .. {hi:.1f} degC (max 1 sigma {table['theta_b_sigma_deg'][inside].max():.2g} deg)")
    print(f"max linear-interpolation error: theta_b {err['theta_b_deg']:.2g} deg, theta_mk {err['theta_mk_deg']:.2g} deg")
    if two_doc and two_doc["max_abs_difference_from_model_deg_in_tested_range"] is not None:
        print(f"two-angle method (eq. 20) differs from the full model by up to "
              f"{two_doc['max_abs_difference_from_model_deg_in_tested_range']:.3g} deg")
    return 0 if res.converged else 1


def _lut_two_angle(a, say, log, pl, formats, grid) -> int:
    """`gyroid lut` on logs without table rates: θ_B(T) by the two-angle method (eq. 20) alone."""
    import numpy as np

    from . import lut as L
    from .constants import earth_rate_dps
    from .errors import InputError
    from .io import figure_png, write_outputs
    from .plots import lut_figure

    sel, degree, *_ = a.temperature_model
    if sel == "spline":
        raise InputError("--temperature-model", None, "logs at rest use the two-angle method: give poly:DEGREE")
    degree = degree or 4
    omega_e = 0.0 if a.latitude_deg is None else earth_rate_dps(a.latitude_deg)
    say(f"no table rates in the logs: two-angle method (eq. 20) with degree-{degree} bias models; "
        "θ_MK and the scale factors are not identifiable at rest")
    try:
        table = L.two_angle_table(pl, omega_e, degree, a.t_min, a.t_max, a.t_step)
    except ValueError as err:
        raise InputError(log.files[0], None, str(err)) from None
    err = L.interpolation_error(table, lambda T: {"theta_b_deg": L.two_angle(pl, omega_e, degree, T)["theta_b_deg"]})
    model = {"temperature_model": f"two-angle method (eq. 20), bias polynomials of degree {degree}",
             "latitude_deg": a.latitude_deg, "settle_s": a.settle_s}
    meta = L.metadata(log, a.device, model, pl, grid, "delta method through eq. 20 (residual-scaled bias covariance)",
                      err, _version(),
                      systematic="at rest, B_y(0) and B_x(45) include the Earth-rate term MK * Omega_E sin(phi), "
                                 "which static data cannot separate (about 1e-3 deg of theta_B for the paper preset "
                                 "at 50.45 deg); it is not in the 1-sigma")
    files = L.table_files(table, meta, err, formats, figure_png(lut_figure(table, None, None)))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    inside = table["extrapolated"] == 0
    lo, hi = meta["tested_range_c"]
    print(f"theta_B(T) (two-angle): {np.nanmin(table['theta_b_deg'][inside]):.4f} .. "
          f"{np.nanmax(table['theta_b_deg'][inside]):.4f} deg over the tested {lo:.1f} .. {hi:.1f} degC")
    return 0


def cmd_apply_lut(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from .constants import earth_rate_dps
    from .io import csv_text, figure_png, read_log, read_lut, to_json, write_outputs
    from .lut import apply_table
    from .plots import apply_figure

    table = read_lut(a.lut)
    log = read_log(a.log)
    say(f"read {len(log)} rows; table of {len(table['temperature_c'])} temperatures")
    omega_e = 0.0 if a.latitude_deg is None else earth_rate_dps(a.latitude_deg)
    res = apply_table(log.columns, table, omega_e, a.bin_c)
    summary = {"lut": str(a.lut), "log": log.files[0], "sha256": log.sha256[0],
               "max_abs_residual_bias_dps": float(np.max(np.abs(res["residual_bias_dps"]))),
               "median_reduction": float(np.median(res["reduction"])),
               "min_reduction": float(np.min(res["reduction"])),
               "min_reduction_lower_95": float(np.min(res["reduction_lower_95"])),
               "median_reduction_lower_95": float(np.median(res["reduction_lower_95"])),
               "temperature_range_c": [float(res["temperature_c"].min()), float(res["temperature_c"].max())]}
    write_outputs(a.out, {"apply.csv": csv_text(res), "apply.json": to_json(summary),
                          "apply.png": figure_png(apply_figure(res))})
    say(f"wrote apply.csv, apply.json, apply.png to {a.out}")
    print(f"residual differential bias: max |V| = {summary['max_abs_residual_bias_dps']:.3g} deg/s over "
          f"{summary['temperature_range_c'][0]:.1f} .. {summary['temperature_range_c'][1]:.1f} degC; reduction against "
          f"theta = 0: median {summary['median_reduction']:.0f}x; at least {summary['median_reduction_lower_95']:.0f}x "
          f"(median of the 95 % lower bounds), {summary['min_reduction_lower_95']:.0f}x in the worst bin")
    return 0


def _device(a):
    from data_synth import load_device

    from .errors import InputError

    try:
        return load_device(a.device or a.preset)
    except (ValueError, OSError, KeyError) as err:
        raise InputError(a.device or a.preset, None, f"cannot load device: {err}") from None


def cmd_synth_thermal(a) -> int:
    say = _Progress(a.quiet)
    from data_synth.thermal import ramp_log, thermal_log

    from .errors import InputError
    from .io import csv_text, read_lut, write_atomic

    dev = _device(a)
    if not dev.thermal:
        raise InputError(a.device or a.preset, None, "the device has no [thermal] table")
    kw = dict(seed=a.seed, sample_rate_hz=a.sample_rate_hz, latitude_deg=a.latitude_deg)
    if a.plan == "plateaus":
        cols = thermal_log(dev, **kw)
    else:
        theta_of = None
        if a.plan == "lut":
            if not a.lut:
                raise InputError("--lut", None, "--plan lut needs --lut lut.json")
            from .lut import angle_of

            theta_of = angle_of(read_lut(a.lut))
        cols = ramp_log(dev, theta_of, a.t_start, a.t_stop, a.ramp_c_per_min, **kw)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(cols['time_s'])} rows ({dev.name} device, {a.plan} plan, seed {a.seed}) to {a.out}")
    return 0


def cmd_synth_turntable(a) -> int:
    say = _Progress(a.quiet)
    import dataclasses

    from data_synth import paper_plan, turntable_log

    from .io import csv_text, write_atomic

    dev = _device(a)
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
    dev = dataclasses.replace(dev, noise=noise, plan=plan)
    if a.plan:
        from data_synth.thermal import thermal_log

        from .io import read_log

        pf = read_log(a.plan, required=("theta_deg", "table_rate_dps", "dwell_s"), optional=("temperature_c",))
        rows = list(zip(pf["theta_deg"], pf["table_rate_dps"], pf["dwell_s"]))
        if "temperature_c" in pf.columns:
            cols = thermal_log(dev, [(*r, T) for r, T in zip(rows, pf["temperature_c"])], seed=a.seed,
                               sample_rate_hz=a.sample_rate_hz or 10.0, latitude_deg=a.latitude_deg)
        elif a.engine == "dynamic":
            cols = _dynamic_turntable(a, dev, rows)
        else:
            cols = turntable_log(dev, seed=a.seed, plan=rows, latitude_deg=a.latitude_deg,
                                 sample_rate_hz=a.sample_rate_hz)
    elif a.engine == "dynamic":
        cols = _dynamic_turntable(a, dev, paper_plan(plan))
    else:
        cols = turntable_log(dev, seed=a.seed, plan=paper_plan(plan), latitude_deg=a.latitude_deg,
                             sample_rate_hz=a.sample_rate_hz)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(cols['time_s'])} rows ({dev.name} device, seed {a.seed}) to {a.out}")
    return 0


def _dynamic_turntable(a, dev, plan):
    from data_synth.dynamic import turntable_log_dynamic

    from .errors import InputError

    if dev.noise.get("drift_x_per_sqrt_s") or dev.noise.get("drift_y_per_sqrt_s"):
        raise InputError("--drift", None, "the dynamic engine has no drift model yet; use --engine static")
    try:
        return turntable_log_dynamic(dev, plan, seed=a.seed, sample_rate_hz=a.sample_rate_hz or
                                     float(dev.plan.get("sample_rate_hz", 500.0)), latitude_deg=a.latitude_deg)
    except ValueError as err:
        raise InputError(a.device or a.preset, None, str(err)) from None


def cmd_synth_ringdown(a) -> int:
    say = _Progress(a.quiet)
    from data_synth.dynamic import resonator_of, ringdown_log

    from .errors import InputError
    from .io import csv_text, write_atomic

    dev = _device(a)
    try:
        r = resonator_of(dev)
    except ValueError as err:
        raise InputError(a.device or a.preset, None, str(err)) from None
    cols = ringdown_log(dev, a.thetas, a.duration_s, a.sample_rate_hz, seed=a.seed, noise_scale=a.noise_scale)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(a.thetas)} free decays ({len(cols['time_s'])} rows; tau1 {r.tau1_s:.4g} s, tau2 {r.tau2_s:.4g} s, "
        f"theta_tau {r.theta_tau_deg:.3f} deg) to {a.out}")
    return 0


def cmd_synth_whole_angle(a) -> int:
    say = _Progress(a.quiet)
    from data_synth.dynamic import whole_angle_log

    from .io import csv_text, write_atomic

    dev = _device(a)
    cols = whole_angle_log(dev, a.rate_dps, a.duration_s, a.sample_rate_hz, a.theta_deg, a.seed, a.latitude_deg,
                           isotropic=a.isotropic)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(cols['time_s'])} rows (whole-angle, {a.rate_dps:g} deg/s) to {a.out}")
    return 0


def cmd_synth_static(a) -> int:
    say = _Progress(a.quiet)
    import dataclasses

    from data_synth.turntable import static_log

    from .io import csv_text, write_atomic

    dev = _device(a)
    if a.drift:
        qx, qy = (a.drift * 2)[:2]
        dev = dataclasses.replace(dev, noise={**dev.noise, "drift_x_per_sqrt_s": qx, "drift_y_per_sqrt_s": qy})
    cols = static_log(dev, a.theta_deg, a.duration_s, a.sample_rate_hz, a.vibration, a.seed, a.latitude_deg)
    write_atomic(a.out, csv_text(cols))
    say(f"wrote {len(cols['time_s'])} rows ({dev.name} device, theta {cols['theta_deg'][0]:.3f} deg, seed {a.seed}) "
        f"to {a.out}")
    return 0


def _static_record(log, source):
    """Check a log is one static record with uniform sampling; its sampling rate [Hz]."""
    import numpy as np

    from .errors import InputError

    for col, what in (("theta_deg", "wave angle"), ("table_rate_dps", "table rate")):
        v = log[col]
        bad = np.flatnonzero(np.abs(v - v[0]) > 1e-9)
        if bad.size:
            raise InputError(log.files[log.file_index[bad[0]]], int(log.line[bad[0]]),
                             f"the {what} changes ({v[bad[0]]:g} after {v[0]:g}): noise analysis needs a static record")
    if len(log) < 64:
        raise InputError(source, None, f"only {len(log)} samples: noise analysis needs at least 64")
    t = log["time_s"]
    dt = np.diff(t)
    med = float((t[-1] - t[0]) / (len(t) - 1))
    bad = np.flatnonzero(np.abs(dt - med) > 0.01 * med)
    if bad.size:
        i = bad[0] + 1
        raise InputError(log.files[log.file_index[i]], int(log.line[i]),
                         f"sampling is not uniform (step {dt[i - 1]:g} s, median {med:g} s): Allan deviation needs it")
    return 1.0 / med


def cmd_noise(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from . import noise as N
    from .errors import InputError
    from .io import csv_text, figure_png, read_log, to_json, write_outputs

    log = read_log(a.log, optional=("vibration_g", "vibration_hz"))
    fs = _static_record(log, a.log)
    theta, temp = float(log["theta_deg"][0]), float(np.mean(log["temperature_c"]))
    if a.model:
        from .io import read_fit
        from .model import scale_factors

        dev = read_fit(a.model)
        mk_x, mk_y = (float(v) for v in scale_factors(dev.products(temp), theta))
        sf_source = f"{dev.source} at theta {theta:g} deg, {temp:.2f} degC"
    else:
        if len(a.scale_factors) != 2:
            raise InputError("--scale-factors", None, "give two values, MK_x,MK_y")
        mk_x, mk_y = a.scale_factors
        sf_source = "--scale-factors"
    if min(mk_x, mk_y) <= 1e-12 * max(abs(mk_x), abs(mk_y), 1e-300):
        raise InputError(a.log, None, f"at theta = {theta:g} deg the scale factors are MK_x = {mk_x:.3g}, MK_y = {mk_y:.3g}: "
                                      "a channel without positive rate sensitivity has no rate-unit noise "
                                      "(keep theta between the electrodes, 0 < theta < 45 deg)")
    say(f"read {len(log)} samples at {fs:g} Hz; theta {theta:g} deg; MK_x = {mk_x:.6g}, MK_y = {mk_y:.6g} per deg/s")
    ch = N.rate_channels(log["z_x"], log["z_y"], mk_x, mk_y)
    vib = "vibration_g" in log.columns and "vibration_hz" in log.columns
    rows = N.vibration_table(ch, log["vibration_g"], log["vibration_hz"]) if vib else []
    sel = np.ones(len(log), bool)
    if vib and (log["vibration_g"] == 0).sum() >= 64:
        sel = log["vibration_g"] == 0
    res = N.analyse({c: v[sel] for c, v in ch.items()}, fs)
    say(f"Allan deviation and PSD of {int(sel.sum())} samples ({'quiet part' if not sel.all() else 'whole record'})")
    st = res["statistics"]
    doc = {
        "record": {"file": log.files[0], "sha256": log.sha256[0], "n_samples": len(log), "n_analysed": int(sel.sum()),
                   "sample_rate_hz": fs, "duration_s": len(log) / fs, "theta_deg": theta, "temperature_c": temp,
                   "scale_factors_per_dps": {"x": mk_x, "y": mk_y}, "scale_factor_source": sf_source},
        "statistics": st,
        "eq17_note": ("at theta_MK (MK_x = MK_y) Y-X is exactly (Y - X)/2, so eq. 17 with the sample sigma and rho "
                      "is an identity; its relative error measures how far the record is from theta_MK"),
        "channels": {c: {"sigma_dps": st["sigma_dps"][c], **r["coefficients"],
                         "arw_from_psd_dps_per_sqrt_hz": r["psd"]["arw_from_psd_dps_per_sqrt_hz"]}
                     for c, r in res["channels"].items()},
        "vibration": rows,
        "conventions": {"channels": "X = z_x/MK_x (reads -Omega), Y = z_y/MK_y, Y-X = (z_y - z_x)/(MK_x + MK_y), "
                                    "X+Y = (z_x + z_y)/(MK_x + MK_y)",
                        "ieee952": "sigma^2 = N^2/tau + (2 ln2/pi) B^2 + K^2 tau/3; N read at tau = 1 s, K at 3 s",
                        "reduction": "min(sigma_x, sigma_y) / sigma_{y-x}"},
    }
    allan_cols = {k: [] for k in ("channel", "tau_s", "adev_dps", "lo_dps", "hi_dps", "adev_dph", "edf", "alpha")}
    for c, r in res["channels"].items():
        ad = r["allan"]
        allan_cols["channel"] += [c] * len(ad["tau_s"])
        allan_cols["adev_dph"] += list(3600.0 * ad["adev_dps"])
        for k in ("tau_s", "adev_dps", "lo_dps", "hi_dps", "edf", "alpha"):
            allan_cols[k] += list(ad[k])
    first = next(iter(res["channels"].values()))["psd"]
    psd_cols = {"f_hz": first["f_hz"], **{f"psd_{c}": r["psd"]["psd"] for c, r in res["channels"].items()}}
    files = {"noise.json": to_json(doc), "allan.csv": csv_text(allan_cols), "psd.csv": csv_text(psd_cols)}
    if not a.no_plots:
        from .plots import allan_figure, channels_figure, psd_figure, vibration_figure

        files["fig5_channels.png"] = figure_png(channels_figure(log["time_s"], ch))
        files["allan.png"] = figure_png(allan_figure(res["channels"]))
        files["psd.png"] = figure_png(psd_figure(res["channels"]))
        if rows:
            files["fig6_vibration.png"] = figure_png(vibration_figure(rows))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    print(f"rho = {st['rho']:.4f}; sigma_y-x = {st['sigma_dps']['Y-X']:.6g} deg/s, eq. 17: "
          f"{st['sigma_y_minus_x_eq17_dps']:.6g}; reduction min(sx, sy)/s_y-x = {st['reduction']:.3f}")
    print(f"{'channel':8s} {'sigma [deg/s]':>14s} {'ARW [deg/rt-h]':>15s} {'BI [deg/h]':>11s} {'RRW [deg/h/rt-h]':>17s}")
    for c, d in doc["channels"].items():
        f = (lambda v: f"{v:.4g}" if v is not None else "-")
        bi = f"{d['bias_instability_dph']:.4g}" + ("<" if d["bias_instability_note"].startswith("upper") else " ")
        print(f"{c:8s} {d['sigma_dps']:14.6g} {f(d['arw_deg_per_sqrt_h']):>15s} {bi:>11s} "
              f"{f(d['rrw_deg_per_h_per_sqrt_h']):>17s}")
    if any(d["bias_instability_note"].startswith("upper") for d in doc["channels"].values()):
        print("<: upper bound, the ADEV still falls at the longest tau (record longer to reach the flicker floor)")
    for r in rows:
        print(f"vibration {r['vibration_g']:g} g @ {r['vibration_hz']:g} Hz: sigma X {r['sigma_dps']['X']:.4g}, "
              f"Y {r['sigma_dps']['Y']:.4g}, Y-X {r['sigma_dps']['Y-X']:.4g} deg/s, rho {r['rho']:.3f}, "
              f"reduction {r['reduction']:.2f}x")
    return 0


def cmd_kalman(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from . import kalman as K
    from .constants import earth_rate_dps
    from .errors import InputError
    from .io import csv_text, figure_png, read_fit, read_log, read_noise, to_json, write_outputs
    from .model import scale_factors, theta_mk_deg

    log = read_log(a.log)
    dev = read_fit(a.model)
    T_mean, th0 = float(np.mean(log["temperature_c"])), float(log["theta_deg"][0])
    q_mean = dev.products(T_mean)
    mk_x, mk_y = (float(v) for v in scale_factors(q_mean, th0))
    if min(mk_x, mk_y) <= 0:
        raise InputError(a.log, 2, f"theta = {th0:g} deg leaves a channel without rate sensitivity; "
                                   "the differential mode needs 0 < theta < 45 deg")
    h_s, _ = K.sensitivities(q_mean, th0)
    b0 = np.array([q_mean.D_x_d_xx, q_mean.D_y_d_yy, q_mean.D_x_d_xy])
    nz = dev.noise
    r_sum = nz["sigma_x"] ** 2 + nz["sigma_y"] ** 2 + 2 * nz["rho"] * nz["sigma_x"] * nz["sigma_y"]
    q_c, q_i, source = a.q_common, a.q_independent, "command line"
    if a.noise:
        doc = read_noise(a.noise)
        try:
            r_sum, qc_n, qi_n = K.tuning_from_noise(doc, mk_x + mk_y, a.common_fraction, b0, h_s)
        except (ValueError, KeyError, TypeError) as err:
            raise InputError(a.noise, None, f"incomplete gyroid noise.json ({err})") from None
        q_c = qc_n if q_c is None else q_c
        q_i = qi_n if q_i is None else q_i
        source = f"{a.noise} (X+Y ARW and RRW, common fraction {a.common_fraction:g})"
    if q_c is None and q_i is None:
        raise InputError("<command line>", None, "no drift model: give --q-common and/or --q-independent, "
                                                 "or --noise noise.json with a rate random walk of X+Y")
    tun = K.Tuning(r_sum, q_c or 0.0, q_i or 0.0, a.beta_sd, a.p0_sd)
    try:
        res = K.estimate(dev, log["time_s"], log["theta_deg"], log["temperature_c"], log["z_x"], log["z_y"], tun, a.block_s)
    except ValueError as err:
        raise InputError(a.log, None, str(err)) from None
    say(f"filtered and smoothed {len(res['time_s'])} blocks of {a.block_s:g} s")
    omega_e = dev.earth_rate_dps if a.latitude_deg is None else earth_rate_dps(a.latitude_deg)
    blk, _ = K.block_means(log["time_s"], {"r": log["table_rate_dps"]}, a.block_s)
    truth = blk["r"] + omega_e
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    errs = {k: rms(res[f"rate_{k}_dps"] - truth) for k in ("uncorrected", "filter", "smoother")}
    th_mk = float(theta_mk_deg(q_mean))
    summary = {
        "record": {"file": log.files[0], "sha256": log.sha256[0], "n_samples": len(log), "blocks": len(res["time_s"]),
                   "block_s": a.block_s, "theta_deg": th0, "theta_mk_deg": th_mk, "temperature_c_mean": T_mean},
        "model": dev.source,
        "tuning": {**tun._asdict(), "source": source, "state": res["state_names"]},
        "observability": {
            "rho_sum_diff": res["rho_sum_diff"], "removable_fraction": res["rho_sum_diff"] ** 2,
            "note": "the sum channel measures one combination of the bias products; the differential bias is corrected "
                    "only through the drift correlation rho_sum_diff the model assumes",
        },
        "rate_error_rms_dps": errs,
        "rate_error_note": "RMS of the rate estimate minus (table rate + Earth rate), noise included",
        "final_state": dict(zip(res["state_names"], res["x_filt"][-1])),
        "final_state_sd": dict(zip(res["state_names"], res["x_filt_sd"][-1])),
        "log_likelihood": res["log_likelihood"],
    }
    if abs(th0 - th_mk) > 0.5:
        summary["warning"] = (f"theta = {th0:g} deg is {th0 - th_mk:+.2f} deg from theta_MK = {th_mk:.3f} deg: the sum "
                              "channel carries rate leakage (MK_y - MK_x) Omega, removed with the differential estimate")
        say("warning: " + summary["warning"])
    cols = {"time_s": res["time_s"], "theta_deg": res["theta_deg"], "temperature_c": res["temperature_c"],
            "sum_residual": res["sum_residual"],
            **{f"x_{n}": res["x_filt"][:, i] for i, n in enumerate(res["state_names"])},
            **{f"sd_{n}": res["x_filt_sd"][:, i] for i, n in enumerate(res["state_names"])},
            **{k: res[k] for k in ("rate_uncorrected_dps", "rate_filter_dps", "rate_smoother_dps", "correction_filter_dps",
                                   "correction_filter_sd_dps", "correction_smoother_dps", "correction_smoother_sd_dps")},
            "table_rate_dps": blk["r"]}
    files = {"kalman.csv": csv_text(cols), "kalman.json": to_json(summary)}
    if not a.no_plots:
        from .plots import kalman_figure

        files["kalman.png"] = figure_png(kalman_figure(res, truth))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    print(f"rho_sum_diff = {res['rho_sum_diff']:+.3f} (removable fraction of the differential drift "
          f"{res['rho_sum_diff'] ** 2:.3f}); rate error RMS [deg/s]: uncorrected {errs['uncorrected']:.4g}, "
          f"filter {errs['filter']:.4g}, smoother {errs['smoother']:.4g}")
    return 0


def cmd_zero_search(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from . import zerosearch as Z
    from .constants import earth_rate_dps
    from .errors import InputError
    from .io import csv_text, figure_png, read_fit, to_json, write_outputs

    dev = read_fit(a.model)
    if a.max_measurements < 3 or a.replicates < 1:
        raise InputError("<command line>", None, "--max-measurements must be >= 3 and --replicates >= 1")
    T = dev.temperature_model.t_ref_c if a.temperature_c is None else a.temperature_c
    q_model = dev.products(T)
    factors = dict(a.mismatch)
    if "D_y_d_xy" in factors:
        raise InputError("--mismatch", None, "D_y_d_xy follows from the constraint D_y d_xy = D_x d_xy k_D_y/k_D_x "
                                             "(physics.md §5): scale D_x_d_xy or the k_D_* instead")
    q_dev = q_model._replace(**{n: getattr(q_model, n) * f for n, f in factors.items()})
    q_dev = q_dev._replace(D_y_d_xy=q_dev.D_x_d_xy * q_dev.k_D_y / q_dev.k_D_x)
    nz = dev.noise
    if not all(k in nz for k in ("sigma_x", "sigma_y", "rho")) or not dev.sample_rate_hz:
        raise InputError(dev.source, None, "fit.json has no per-sample noise and sample rate; refit with this gyroid")
    sx, sy, rho = nz["sigma_x"], nz["sigma_y"], nz["rho"]
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    we = dev.earth_rate_dps if a.latitude_deg is None else earth_rate_dps(a.latitude_deg)
    if not (dev.t_range_c[0] - 1e-9 <= T <= dev.t_range_c[1] + 1e-9):
        say(f"warning: {T:g} degC is outside the fitted range {dev.t_range_c[0]:g}..{dev.t_range_c[1]:g} degC")
    procs = Z.PROCEDURES if a.procedure == "all" else (a.procedure,)
    runs = {p: [] for p in procs}
    for p in procs:
        for i in range(a.replicates):
            gyro = Z.VirtualGyro(q_dev, dev.sample_rate_hz, cov, we, a.settle_tau_s, seed=a.seed + i)
            runs[p].append(Z.search(p, gyro, q_model, we, a.settle_s, a.average_s, a.tol_dps, a.max_measurements,
                                    a.h_deg, a.a_an))
        say(f"{p}: {len(runs[p])} search(es)")
    summary = {p: Z.summarize(rs) for p, rs in runs.items()}
    doc = {"model": dev.source, "temperature_c": T, "theta0_model_deg": Z.model_zero_deg(q_model),
           "theta0_device_deg": Z.model_zero_deg(q_dev), "a_an_dps_per_rad": a.a_an or Z.antinode_slope(q_model),
           "v_y_at_0_dps": Z.v_y_dps(q_dev, 0.0),
           "settings": {k: getattr(a, k) for k in ("average_s", "settle_s", "settle_tau_s", "tol_dps", "max_measurements",
                                                   "h_deg", "seed", "replicates")},
           "mismatch": dict(a.mismatch), "summary": summary,
           "searches": {p: [r.as_dict() for r in rs] for p, rs in runs.items()}}
    rows = {k: [] for k in ("procedure", "replicate", "step", "theta_deg", "v_measured_dps", "v_true_dps")}
    for p, rs in runs.items():
        for i, r in enumerate(rs):
            for j, (t, m, v) in enumerate(zip(r.thetas_deg, r.v_measured_dps, r.v_true_dps)):
                for k, x in zip(rows, (p, i, j + 1, t, m, v)):
                    rows[k].append(x)
    files = {"zero_search.json": to_json(doc), "zero_search.csv": csv_text(rows)}
    if not a.no_plots:
        from .plots import zero_search_figure

        files["zero_search.png"] = figure_png(zero_search_figure({p: rs[0] for p, rs in runs.items()}, a.tol_dps))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    print(f"theta_0: model {doc['theta0_model_deg']:.4f} deg, virtual device {doc['theta0_device_deg']:.4f} deg; "
          f"V_y(0) = {doc['v_y_at_0_dps']:.4g} deg/s")
    print(f"{'procedure':10s} {'measurements':>12s} {'max':>4s} {'test time [s]':>13s} {'|V_y| true [deg/s]':>19s} {'reached':>8s}")
    for p, s_ in summary.items():
        print(f"{p:10s} {s_['n_measurements_median']:12.1f} {s_['n_measurements_max']:4d} {s_['test_time_s_median']:13.1f} "
              f"{s_['abs_v_true_median_dps']:19.3g} {s_['converged_fraction']:8.0%}")
    return 0 if all(s_["converged_fraction"] == 1.0 for s_ in summary.values()) else 1


def cmd_schedule(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from . import schedule as S
    from .errors import InputError
    from .io import csv_text, figure_png, read_fit, read_log, read_posterior_devices, to_json, write_outputs
    from .model import theta_b_deg, theta_mk_deg

    dev = read_fit(a.model)
    prof = read_log(a.temperature_profile, required=("time_s", "temperature_c"))
    t, T = prof["time_s"], prof["temperature_c"]
    if len(a.theta_bounds) != 2:
        raise InputError("--theta-bounds", None, "give two angles, LO,HI")
    weights = S.Weights(**(a.weights or {}))
    nz = dev.noise
    if not all(k in nz for k in ("sigma_x", "sigma_y", "rho")) or not dev.sample_rate_hz:
        raise InputError(dev.source, None, "fit.json has no per-sample noise and sample rate; refit with this gyroid")
    noise = S.Noise(nz["sigma_x"], nz["sigma_y"], nz["rho"], dev.sample_rate_hz)
    devices = [dev]
    if a.robust:
        devices = read_posterior_devices(a.robust, a.scenarios)
        say(f"robust: {len(devices)} posterior scenarios from {a.robust}")
    qs = np.stack([np.stack([np.asarray(v, np.float64) for v in d.products(T)]) for d in devices])   # (S, 6, N)
    lo, hi = dev.t_range_c
    if T.min() < lo - 1e-9 or T.max() > hi + 1e-9:
        say(f"warning: the profile spans {T.min():g}..{T.max():g} degC, the model was fitted on {lo:g}..{hi:g} degC")
    th_b = np.asarray(theta_b_deg(dev.products(T)))
    th_mk = np.asarray(theta_mk_deg(dev.products(T)))
    bounds = tuple(a.theta_bounds)
    settings = {"weights": weights._asdict(), "disturbance_dps": a.disturbance_dps, "max_slew_dps": a.max_slew_dps,
                "theta_bounds_deg": bounds, "theta_start_deg": a.theta_start, "theta_end_deg": a.theta_end,
                "robust": a.robust, "scenarios": len(devices), "noise": noise._asdict(), "model": dev.source,
                "profile": prof.files[0], "profile_sha256": prof.sha256[0]}
    if a.static:
        return _schedule_static(a, say, S, devices, t, T, qs, weights, noise, bounds, settings)
    try:
        r = S.solve(t, qs, weights, noise, a.disturbance_dps, a.max_slew_dps, bounds, a.theta_start, a.theta_end,
                    a.tol, a.max_iter)
    except S.Infeasible as err:
        raise InputError(a.temperature_profile, None, f"infeasible request: {err}") from None
    report = {"solver": {"name": "casadi Opti + IPOPT (MUMPS)", "status": r["status"], "success": r["success"],
                         "iterations": r["iterations"], "wall_s": r["wall_s"], "warm_start_s": r["warm_start_s"]},
              "objective_dps2": r["objective"], "n_points": r["n"], "settings": settings}
    if not r["success"]:
        write_outputs(a.out, {"schedule.json": to_json(report)})
        print(f"solver did not succeed ({r['status']} after {r['iterations']} iterations): no schedule written; "
              f"see {a.out}/schedule.json", file=sys.stderr)
        return 1
    theta = r["theta_deg"]
    cols = {"time_s": t, "temperature_c": T, "theta_deg": theta, "theta_b_deg": th_b, "theta_mk_deg": th_mk,
            **S.budget_columns(qs, theta, noise, a.disturbance_dps)}
    report["predicted_rms"] = {k: float(np.sqrt(np.mean(v**2))) for k, v in cols.items() if k.endswith(("dps", "hz"))}
    report["max_slew_dps"] = float(np.max(np.abs(np.diff(theta)) / np.diff(t)))
    report["theta_range_deg"] = [float(theta.min()), float(theta.max())]
    files = {"schedule.csv": csv_text(cols), "schedule.json": to_json(report)}
    if not a.no_plots:
        from .plots import schedule_figure

        files["schedule.png"] = figure_png(schedule_figure(cols))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    print(f"{r['status']} in {r['iterations']} IPOPT iterations, {r['wall_s']:.2f} s ({r['n']} points, "
          f"{len(devices)} scenario(s)); objective {r['objective']:.4g} (deg/s)^2; theta {theta.min():.4f}..{theta.max():.4f} "
          f"deg; max slew {report['max_slew_dps']:.3g} deg/s")
    print("predicted RMS: " + ", ".join(f"{k} {v:.3g}" for k, v in report["predicted_rms"].items()))
    return 0


def _schedule_static(a, say, S, devices, t, T, qs, weights, noise, bounds, settings) -> int:
    """--static: the best angle on a temperature grid over the profile's range (one separable IPOPT solve)
    and the single best angle for the whole profile (time-weighted)."""
    import numpy as np

    from .io import csv_text, to_json, write_outputs
    from .model import theta_b_deg, theta_mk_deg

    grid = np.arange(math.floor(T.min() / a.t_step) * a.t_step, T.max() + a.t_step, a.t_step)
    grid = np.clip(grid, T.min(), T.max())
    grid = np.unique(grid)
    qg = np.stack([np.stack([np.asarray(v, np.float64) for v in d.products(grid)]) for d in devices])
    dist = a.disturbance_dps
    r = S.solve(np.arange(len(grid), dtype=np.float64), qg, weights._replace(slew=0.0), noise, dist, math.inf,
                bounds, tol=a.tol, max_iter=a.max_iter) if len(grid) > 1 else None
    overall = S.static_angle(qs, weights, noise, dist, bounds, S.trapezoid(t))
    ok = overall["success"] and (r is None or r["success"])
    th = r["theta_deg"] if r is not None else np.array([S.static_angle(qg, weights, noise, dist, bounds)["theta_deg"]])
    q0 = devices[0].products(grid)
    th_b, th_mk = np.asarray(theta_b_deg(q0)), np.asarray(theta_mk_deg(q0))
    cost = lambda x: S.scenario_mean(qg, x, weights, noise, dist)  # noqa: E731
    rows = {"temperature_c": grid, "theta_deg": th, "theta_b_deg": th_b, "theta_mk_deg": th_mk,
            "from_theta_b_deg": th - th_b, "from_theta_mk_deg": th - th_mk, "cost_dps2": cost(th),
            "cost_at_theta_b_dps2": cost(th_b), "cost_at_theta_mk_dps2": cost(th_mk),
            **S.budget_columns(qg, th, noise, dist)}
    doc = {"per_temperature": rows,
           "solver": {"per_temperature": None if r is None else {k: r[k] for k in ("status", "iterations", "wall_s")},
                      "overall": overall},
           "overall_theta_deg": overall["theta_deg"], "settings": settings}
    if not ok:
        write_outputs(a.out, {"static.json": to_json(doc)})
        print("solver did not succeed: " + (r["status"] if r is not None and not r["success"] else overall["status"])
              + f"; no angles written (see {a.out}/static.json)", file=sys.stderr)
        return 1
    write_outputs(a.out, {"static.csv": csv_text(rows), "static.json": to_json(doc)})
    say(f"wrote static.csv, static.json to {a.out}")
    print(f"{'T [degC]':>9s} {'theta*':>9s} {'-theta_B':>9s} {'-theta_MK':>9s} {'cost':>10s} {'at theta_B':>11s} "
          f"{'at theta_MK':>11s}  [(deg/s)^2]")
    step = max(1, len(grid) // 12)
    for j in list(range(0, len(grid), step)) + ([len(grid) - 1] if (len(grid) - 1) % step else []):
        print(f"{grid[j]:9.2f} {th[j]:9.4f} {th[j] - th_b[j]:+9.4f} {th[j] - th_mk[j]:+9.4f} {rows['cost_dps2'][j]:10.4g} "
              f"{rows['cost_at_theta_b_dps2'][j]:11.4g} {rows['cost_at_theta_mk_dps2'][j]:11.4g}")
    print(f"one angle for the whole profile (time-weighted): {overall['theta_deg']:.4f} deg")
    return 0


def _nominal(a):
    """Nominal device for gyroid design: p(T) (5 independent products), noise, sample rate, Earth rate."""
    import numpy as np

    from . import design as D
    from .constants import DEG, earth_rate_dps
    from .errors import InputError

    if a.model:
        from .io import read_fit

        dev = read_fit(a.model)
        nz = dev.noise
        if not all(k in nz for k in ("sigma_x", "sigma_y", "rho")):
            raise InputError(dev.source, None, "fit.json has no per-sample noise; refit with this gyroid")
        fs = a.sample_rate_hz or dev.sample_rate_hz
        noise = (nz["sigma_x"], nz["sigma_y"], nz["rho"], fs)
        p_of_T = lambda T: D.independent_products(dev.products(float(T)))  # noqa: E731
        we = dev.earth_rate_dps if a.latitude_deg is None else earth_rate_dps(a.latitude_deg)
        return p_of_T, noise, we, dev.source
    from data_synth.thermal import params_at
    from data_synth.turntable import noise_output_units

    dev = _device(a)
    sx, sy = noise_output_units(dev)
    fs = a.sample_rate_hz or float(dev.plan.get("sample_rate_hz", 500.0))
    noise = (sx, sy, float(dev.noise.get("rho", 0.0)), fs)

    def p_of_T(T):
        p = {k: float(v) for k, v in params_at(dev, float(T)).items()}
        return np.array([p["k"] * p["D_x"] * DEG, p["k"] * p["D_y"] * DEG, p["D_x"] * p["d_xx"], p["D_y"] * p["d_yy"],
                         p["D_x"] * p["d_xy"]])

    lat = dev.site.get("latitude_deg", 0.0) if a.latitude_deg is None else a.latitude_deg
    return p_of_T, noise, earth_rate_dps(lat), f"preset {dev.name}"



def cmd_design(a) -> int:
    say = _Progress(a.quiet)
    import numpy as np

    from . import design as D
    from .errors import InputError
    from .io import csv_text, figure_png, to_json, write_outputs

    p_of_T, noise, we, source = _nominal(a)
    one = min(a.settle_s + 1.0 / noise[3], a.budget_s)
    if a.budget_s <= a.settle_s + (a.soak_s if a.target == "lut" else 0.0) or a.budget_s < one:
        raise InputError("--budget-s", None, f"a budget of {a.budget_s:g} s is shorter than one plateau "
                         f"(settling {a.settle_s:g} s" + (f" + soak {a.soak_s:g} s" if a.target == "lut" else "") + ")")
    TH, W = (v.ravel() for v in np.meshgrid(np.asarray(a.angles_grid), np.asarray(a.rates), indexing="ij"))
    if a.target == "lut":
        t_ref = 0.5 * (min(a.temperatures) + max(a.temperatures))
        t_scale = max(0.5 * (max(a.temperatures) - min(a.temperatures)), 1.0)
        if len(a.temperatures) < a.degree + 1:
            raise InputError("--temperatures", None, f"a degree-{a.degree} model needs {a.degree + 1} or more temperatures")
        M, groups, cand = D.lut_information(p_of_T, a.temperatures, TH, W, noise, we, a.degree, t_ref, t_scale)
        c = D.lut_gradients(p_of_T, a.table, a.degree, t_ref, t_scale)
        target, p = "lut", None
        baseline = D.lut_baseline(p_of_T, a.temperatures, noise, we, a.degree, t_ref, t_scale, c, a.budget_s,
                                  a.soak_s, a.settle_s)
    else:
        p0 = p_of_T(25.0)
        M = D.plateau_information(p0, TH, W, noise, we)
        groups, cand = None, [(None, float(t), float(w)) for t, w in zip(TH, W)]
        target = "theta_b" if a.target == "theta_b" else a.criterion
        c = D.angle_gradients(p0)[1][:1] if a.target == "theta_b" else None
        p = p0
    say(f"{len(M)} candidate plateaus, {M.shape[1]} parameters, target {a.target}"
        + (f" ({a.criterion}-optimal)" if a.target == "products" else ""))
    try:
        r = D.optimise(M, target, a.budget_s, a.settle_s, c=c, p=p, groups=groups,
                       soak_s=a.soak_s if a.target == "lut" else 0.0)
    except ValueError as err:
        raise InputError("--budget-s", None, str(err)) from None
    report = {"target": a.target, "criterion": target, "budget_s": a.budget_s, "settle_s": a.settle_s,
              "nominal": source, "noise": dict(zip(("sigma_x", "sigma_y", "rho", "sample_rate_hz"), noise)),
              "earth_rate_dps": we, "solver": {k: r[k] for k in ("success", "status", "rounds", "wall_s")}}
    if not r["success"]:
        write_outputs(a.out, {"design.json": to_json(report)})
        print(f"solver did not succeed ({r['status']}): no plan written; see {a.out}/design.json", file=sys.stderr)
        return 1
    used = np.flatnonzero(r["tau_s"] > 0)
    plan = {"theta_deg": [cand[i][1] for i in used], "table_rate_dps": [cand[i][2] for i in used],
            "dwell_s": [float(r["tau_s"][i] + a.settle_s) for i in used]}
    if a.target == "lut":
        plan["temperature_c"] = [cand[i][0] for i in used]
        order = np.lexsort((plan["theta_deg"], plan["temperature_c"]))
        plan = {k: [v[i] for i in order] for k, v in plan.items()}
    if a.target == "lut":
        others = {} if baseline is None else {"thermal_plateaus_default": baseline}
    else:
        others = D.turntable_comparisons(p, noise, we, a.budget_s, a.settle_s, target, c)
    report["predicted"] = {"designed": r["criterion"], **others}
    if others:
        report["improvement"] = D.improvements(report["predicted"], target)
    if a.target == "theta_b":
        report["predicted_sd_theta_b_deg"] = {k: math.sqrt(v) for k, v in report["predicted"].items()}
    report["improvement_note"] = ("ratio of the predicted variance (theta_b, lut, A) or of the generalised variance "
                                  "(D: det ratio) of the comparison plan to the designed plan, at equal total time")
    report["plan"] = plan
    report["total_s"] = r["total_s"]
    files = {"plan.csv": csv_text(plan), "design.json": to_json(report)}
    if not a.no_plots:
        from .plots import design_figure

        files["design.png"] = figure_png(design_figure(plan, a.target))
    write_outputs(a.out, files)
    say(f"wrote {', '.join(files)} to {a.out}")
    print(f"{r['status']} ({', '.join(str(x['candidates']) + ' candidates' for x in r['rounds'])}); {len(used)} plateaus, "
          f"{r['total_s']:.1f} s of {a.budget_s:g} s")
    if a.target == "theta_b":
        sd = report["predicted_sd_theta_b_deg"]
        print(f"predicted sd(theta_B): designed {sd['designed']:.3g} deg, uniform 4.5 deg plan {sd['uniform_4.5deg']:.3g}, "
              f"two-angle plan {sd['two_angle_0_45']:.3g} (variance ratios {report['improvement']['uniform_4.5deg']:.2f}x, "
              f"{report['improvement']['two_angle_0_45']:.2f}x)")
    elif a.target == "products":
        print("improvement over the uniform plan {:.3g}x, over the two-angle plan {:.3g}x".format(
            report["improvement"]["uniform_4.5deg"], report["improvement"]["two_angle_0_45"]))
    else:
        print(f"predicted mean variance of theta_B(T) + theta_MK(T) over the table: {r['criterion']:.3g} deg^2"
              + (f"; {report['improvement']['thermal_plateaus_default']:.2f}x below synth thermal's default plateaus "
                 "at equal time" if "improvement" in report else ""))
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
    except BrokenPipeError:      # `gyroid … | head`: the reader left; outputs were already written
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())

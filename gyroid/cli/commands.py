"""The subcommands of ``gyroid``: each one reads its inputs, calls the library, assembles its
documents through `gyroid.reports`, writes them as one result set and prints a short summary.

No formula and no document layout lives here. Heavy modules (jax, pandas, matplotlib) are imported
inside the commands, so that ``gyroid --help`` answers at once.
"""

from __future__ import annotations

import sys
import time

import numpy as np


class Run:
    """One command run: progress on stderr, the inputs it read, and the result set it writes.

    The output path is checked before any work (`gyroid.io.check_output`): an existing, non-empty
    folder needs ``--overwrite``, and no output may replace an input.
    """

    def __init__(self, a, inputs=(), folder: bool = True, overwrite: bool = False):
        from ..io import check_output

        self.a = a
        self.t0 = time.perf_counter()
        self.inputs: list[tuple[str, str]] = []
        check_output(a.out, [p for p in inputs if p], overwrite or getattr(a, "overwrite", False), folder=folder)

    def say(self, msg: str) -> None:
        if not getattr(self.a, "quiet", False):
            print(f"[{time.perf_counter() - self.t0:6.2f} s] {msg}", file=sys.stderr, flush=True)

    def read(self, log):
        """Record a `Log`'s files as inputs; returns the log."""
        self.inputs += list(zip(log.files, log.sha256))
        return log

    def read_document(self, path, default_name=None):
        """Record a JSON/NPZ/TOML input file (or `default_name` in a folder) by its SHA-256."""
        from ..io import input_record

        self.inputs.append(input_record(path, default_name))

    def provenance(self) -> dict:
        from ..reports import provenance

        options = {k: v for k, v in vars(self.a).items() if k not in ("func",)}
        return provenance(self.inputs, options, getattr(self.a, "_argv", None))

    def write(self, files: dict) -> None:
        """Render and write the result set (name → document dict, column dict, Figure, text or bytes)."""
        from ..io import render, write_result_set

        write_result_set(self.a.out, render(files), overwrite=getattr(self.a, "overwrite", False)
                         or getattr(self.a, "resume", False))
        self.say(f"wrote {', '.join(files)} to {self.a.out}")


def _progress(run: Run, what: str):
    """A progress line on a terminal's stderr for a long read (None elsewhere): ``reading 42 % of 1.4 GB``."""
    if getattr(run.a, "quiet", False) or not sys.stderr.isatty():
        return None
    last = [0.0]

    def show(done: int, total: int) -> None:
        now = time.perf_counter()
        if total > (64 << 20) and (now - last[0] > 0.5 or done >= total):
            last[0] = now
            print(f"\r{what} {100 * done / total:3.0f} % of {total / 1e9:.2f} GB", end="\n" if done >= total else "",
                  file=sys.stderr, flush=True)
    return show


def _steps(run: Run):
    """A long fit's steps on one overwritten line of a terminal's stderr (None elsewhere):
    ``[  12.31 s] temperature model: spline:24 (9 of 14 candidates)``."""
    if getattr(run.a, "quiet", False) or not sys.stderr.isatty():
        return None

    import shutil

    width = shutil.get_terminal_size().columns - 1      # one row, or the next line's clearing leaves the rest

    def show(msg: str) -> None:
        print(f"\r\033[K{f'[{time.perf_counter() - run.t0:6.2f} s] {msg}'[:width]}", end="", file=sys.stderr,
              flush=True)
    return show


def _format(run: Run, a):
    """The `gyroid.io.LogFormat` of --columns, --delimiter, --decimal, --encoding (the map recorded as an input)."""
    from ..io import read_column_map

    if a.columns:
        run.read_document(a.columns)
    return read_column_map(a.columns, a.delimiter, a.decimal, a.encoding)


def cmd_convert(a) -> int:
    from .. import log as schema
    from ..io import convert_log, open_log
    from .parser import KINDS

    run = Run(a, [a.log], folder=False)
    need, optional = KINDS[a.kind]
    src = open_log(a.log, getattr(schema, need), optional, progress=_progress(run, "converting"), fmt=_format(run, a))
    rows = convert_log(src, a.out)
    run.say(f"wrote {rows} rows ({', '.join(src.columns)}) to {a.out}")
    return 0


def _earth_rate(a) -> dict:
    return {"latitude_deg": a.latitude_deg, "earth_rate": not a.no_earth_rate}


def _load(run: Run, a):
    """Read the logs and reduce them to plateaus (fit, mcmc, lut)."""
    from ..fitting import check_earth_rate
    from ..io import open_log
    from ..log import MEASURED_COLUMNS, TURNTABLE_COLUMNS
    from ..reduction import Segmentation, plateaus

    check_earth_rate(**_earth_rate(a))
    log = open_log(a.logs, TURNTABLE_COLUMNS, MEASURED_COLUMNS, progress=_progress(run, "reading"), fmt=_format(run, a))
    seg = Segmentation(a.rate_tolerance_dps, a.angle_tolerance_deg)
    pl = plateaus(log, settle_s=a.settle_s, seg=seg)       # streamed: memory O(plateaus) whatever the logs' length
    run.read(log)
    run.say(f"read {log.n_rows} rows from {len(log.files)} file(s)")
    tr = pl.transient
    how = "auto" if pl.settle_auto else "given"
    run.say(f"{len(pl)} plateaus, {pl.n_samples} samples after dropping {pl.settle_s:g} s of settling each ({how}"
            + ("; a transient that no decay describes (a table's acceleration?), dropped where it is over"
               if getattr(pl, "transient_finite", False) else
               f"; transient tau {max(tr.tau_s):.3g} s measured" if tr is not None and tr.detected else
               "; no transient detected")
            + (f", the rest modelled in the fit (order {'/'.join(map(str, tr.order))})" if pl.transient_modelled else "")
            + ")"
            + (f" ({pl.n_dropped_plateaus} plateaus too short, dropped)" if pl.n_dropped_plateaus else ""))
    if pl.temperature_held_s:
        run.say(f"temperature channel held between readings every {pl.temperature_held_s:.3g} s (a slow channel "
                "filled forward"
                + (f"; the readings' times jitter by {pl.temperature_held_jitter_s:.2g} s rms"
                   if pl.temperature_held_jitter_s > 0 else "; the readings' times jitter, under a row"
                   if pl.temperature_held_jitter_s != 0 else "")
                + "): each plateau's temperature moved to its samples' times")
    if pl.rate_var is not None or pl.theta_var is not None:
        jit = [f"{what} {np.sqrt(np.median(v * pl.n)):.3g} {unit} rms" for what, v, unit in
               (("table rate", pl.rate_var, "deg/s"), ("wave angle", pl.theta_var, "deg")) if v is not None and v.any()]
        run.say("measured inputs: each plateau at its mean" + (f"; jitter {', '.join(jit)} (in the errors)" if jit else ""))
    return log, pl


def _fit(run: Run, a, log, pl, fixed: dict, max_steps: int = 200, white: bool = False):
    """The least-squares fit with the chosen temperature model (fit, mcmc, lut)."""
    from ..fitting import fit

    budget = {k: getattr(a, k, None) for k in ("table_rate_accuracy_ppm", "temperature_accuracy_c",
                                               "latitude_accuracy_deg")}
    budget["table_rate_accuracy_ppm"] = getattr(a, "table_rate_accuracy", None)
    steps = _steps(run)
    try:
        res = fit(pl, fix=fixed, temperature_model=a.temperature_model, max_steps=max_steps,
                  thermal_lag=getattr(a, "thermal_lag_s", "auto"), progress=steps,
                  white_noise_errors=white, inputs=tuple(zip(log.files, log.sha256)), **_earth_rate(a),
                  **{k: v for k, v in budget.items() if v is not None})
    finally:
        if steps is not None:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
    if res.selection_scores:
        tm = res.temperature_model
        sc = res.selection_scores
        what = "" if isinstance(next(iter(sc)), str) else "lambda " if tm.is_spline else "degree "
        run.say(f"temperature model by score: " + ", ".join(f"{what}{d:g}: {v:.4g}" if not isinstance(d, str) else
                                                              f"{d}: {v:.4g}" for d, v in sc.items())
                + f" -> {tm.describe()}")
    lag = res.thermal_lag or {}
    if lag.get("kept") or lag.get("selected") == "given":
        if lag.get("nodes") == 2:
            run.say(f"thermal lag: two nodes, tau1 = {lag['tau1_s']:.4g} +- {lag['tau1_s_stderr']:.2g} s, "
                    f"tau2 = {lag['tau2_s']:.4g} +- {lag['tau2_s_stderr']:.2g} s (second node: delta chi2 "
                    f"{lag['delta_chi2_second_node']:.4g} > {lag['threshold_second_node']:.3g})")
        run.say(f"thermal lag tau_th = {lag['tau_s']:.4g} +- {lag['tau_s_stderr']:.2g} s ({lag['selected']}"
                + (f", delta chi2 {lag['delta_chi2']:.4g} > {lag['threshold']:.3g}" if lag.get("kept") else "")
                + "): the temperature laws are functions of the resonator temperature")
        if lag.get("tau_s_stderr_scope"):
            print(f"WARNING: the thermal lag's 1 sigma is {lag['tau_s_stderr_scope']}", file=sys.stderr)
    elif lag:
        run.say(f"thermal lag not needed (delta chi2 {lag.get('delta_chi2', 0.0):.3g})")
    run.say(f"fit {'converged' if res.converged else 'DID NOT CONVERGE: ' + res.message} in {res.solver_steps} "
            f"solver steps, {res.n_iterations} noise iteration(s) (first solve incl. compile "
            f"{res.timings_s['first_solve_incl_compile']:.2f} s, report {res.timings_s['report_incl_compile']:.2f} s)")
    return res


def _figures(a, make) -> dict:
    """``make()`` → {file name: Figure}, unless --no-plots."""
    return {} if getattr(a, "no_plots", False) else make()


def _checked(a, warnings) -> int:
    """Print every failed check as a WARNING line; exit 3 under --strict when there is one, else 0."""
    for w in warnings:
        print(f"WARNING: {w}", file=sys.stderr)
    if warnings and getattr(a, "strict", False):
        print(f"WARNING: {len(warnings)} check(s) failed under --strict (exit 3); the results are written and marked",
              file=sys.stderr)
        return 3
    return 0


def _solver_failed(what: str) -> int:
    print(f"WARNING: {what}; the results are written and marked (exit 1)", file=sys.stderr)
    return 1


# --- fit ----------------------------------------------------------------------------------------

def cmd_fit(a) -> int:
    from ..errors import OptionError
    from ..reports import fit_document, fit_text, plateau_table

    run = Run(a, [*a.logs, a.ringdown, a.whole_angle])
    if a.whole_angle and not a.ringdown:
        raise OptionError("whole_angle", "needs --ringdown too (the pickoff ratio P_x/P_y comes from it)")
    if a.max_steps < 1:
        raise OptionError("max_steps", f"must be a positive number of steps, got {a.max_steps}")
    log, pl = _load(run, a)
    res = _fit(run, a, log, pl, dict(a.fix), a.max_steps, a.white_noise_errors)
    joint = _joint(run, a, res) if a.ringdown else None
    doc = fit_document(res, run.provenance())
    if joint is not None:
        from ..reports import joint_sections

        doc.update(joint_sections(joint, joint["inputs"]))
    files = {"fit.json": doc, "plateaus.csv": plateau_table(res)}
    files.update(_figures(a, lambda: {f"{k}.png": v for k, v in res.plot().items()}))
    run.write(files)
    print(fit_text(doc))
    ok = res.converged and (joint is None or joint["converged"])
    if not ok:
        return _solver_failed("the least-squares solver did not converge")
    return _adequacy(a, res)


def _adequacy(a, res) -> int:
    """One console line per adequacy check; failures as WARNING lines with the advice; exit 3 under --strict."""
    for c in res.adequacy:
        print(c.line())
    from ..adequacy import failed

    return _checked(a, [f"adequacy check {c.name} failed ({c.detail}): {c.advice}" for c in failed(res.adequacy)])


def _joint(run: Run, a, res) -> dict:
    """--ringdown / --whole-angle: the joint fit of `gyroid.joint` (absolute parameters)."""
    import numpy as np

    from .. import joint
    from ..errors import OptionError
    from ..io import read_log
    from ..log import RINGDOWN_COLUMNS, WHOLE_ANGLE_COLUMNS

    if res.temperature_model.n_basis > 1 or a.fix:
        raise OptionError("ringdown", "the joint fit takes a constant-temperature turntable fit without --fix")
    rd = run.read(read_log(a.ringdown, required=RINGDOWN_COLUMNS))
    records = joint.records_from_log(rd)
    wa = None
    if a.whole_angle:
        wa = joint.whole_angle_from_log(run.read(read_log(a.whole_angle, required=WHOLE_ANGLE_COLUMNS)))
    out = joint.fit_joint(np.array(res.products), res.cov_products, records, wa, res.earth_rate_dps,
                          a.resonant_frequency_hz)
    run.say(f"joint fit with {len(records)} ring-down record(s){' and a whole-angle record' if wa else ''}: "
            f"{'converged' if out['converged'] else 'DID NOT CONVERGE'} in {out['solver_steps']} steps, "
            f"chi2/dof {out['chi2'] / out['dof']:.3f}")
    out["inputs"] = [a.ringdown] + ([a.whole_angle] if wa else [])
    return out


# --- mcmc ---------------------------------------------------------------------------------------

MAX_CHAIN_STATES = 20_000_000
"""The most walker states (walkers × steps) one chain may hold: about 1 GiB with the log-probabilities."""


def cmd_mcmc(a) -> int:
    import hashlib
    from pathlib import Path

    from .. import mcmc
    from ..errors import InputError, OptionError
    from ..io import checkpoint_path, chain_bytes, posterior_store, read_chain, read_priors_toml, write_atomic
    from ..reports import posterior_document

    run = Run(a, [*a.logs, a.priors], overwrite=a.resume)
    priors = {}
    if a.priors:
        run.read_document(a.priors)
        priors = read_priors_toml(a.priors)
    priors.update(dict(a.prior))
    log, pl = _load(run, a)
    fixed = dict(a.fix) | {n: p.a for n, p in priors.items() if p.kind == "fixed"}
    out = Path(a.out)
    store = checkpoint_path(out)
    fingerprint = hashlib.sha256(repr((log.sha256, a.settle_s, a.latitude_deg, sorted(map(str, priors.items())),
                                       sorted(fixed.items()), a.walkers, a.temperature_model)).encode()).hexdigest()
    previous = None
    if a.resume:
        src = store if store.exists() else out / "chain.npz"
        if not src.exists():
            raise InputError(out / "chain.npz", None, "--resume: no stored chain here")
        previous = read_chain(src, fingerprint)
        run.say(f"resuming a chain of {len(previous.chain)} steps from {src} with its stored random state")
        if a.seed is not None:
            print(f"WARNING: --seed {a.seed} is ignored by --resume: the chain continues from its stored random "
                  "state, so that the resumed chain equals one run without the interruption", file=sys.stderr)
    seed = 0 if a.seed is None else a.seed
    states = a.walkers * (a.steps + (len(previous.chain) if previous is not None else 0))
    if states > MAX_CHAIN_STATES:
        raise OptionError("n_steps", f"{a.walkers} walkers x {a.steps} steps keep {states:.3g} states, more than "
                                     f"{MAX_CHAIN_STATES:.0e} (a chain of gigabytes): fewer steps, or resume in parts")
    res = _fit(run, a, log, pl, fixed)
    shown = ", ".join(f"{n}={p}" for n, p in priors.items() if p.kind != "flat")
    run.say(f"sampling {a.steps} steps × {a.walkers} walkers with emcee (priors: {shown or 'flat'})")
    post = mcmc.sample_posterior(res, {n: p for n, p in priors.items() if p.kind != "fixed"}, a.walkers, a.steps,
                                 seed, previous, progress=not a.quiet and sys.stderr.isatty(),
                                 checkpoint=lambda p: write_atomic(store, chain_bytes(p, fingerprint)))
    if not post.gauge_pinned:
        run.say("gauge not pinned: products and derived quantities only (internal k = 1)")
    run.say(f"sampled in {post.timings_s['sampling']:.2f} s (setup incl. compile {post.timings_s['setup_incl_compile']:.2f} s); "
            f"max τ = {max(t for t in post.tau.values() if t):.1f} steps, burn-in {post.burn}, thin {post.thin}, "
            f"acceptance {post.acceptance_fraction.mean():.2f}")
    doc = posterior_document(post, res, run.provenance())
    files = {"posterior.json": doc, "chain.npz": posterior_store(post, fingerprint, res, log.sha256)}
    files.update(_figures(a, lambda: {f"{k}.png": v for k, v in post.plot().items()}))
    run.write(files)
    store.unlink(missing_ok=True)
    print(post.summary())
    return _checked(a, post.warnings)


# --- lut, apply-lut -----------------------------------------------------------------------------

def cmd_lut(a) -> int:
    from pathlib import Path

    import numpy as np

    from .. import lut as L
    from ..errors import InputError, OptionError
    from ..io import read_posterior_coefficients
    from ..reports import fit_document, lut_document, lut_metadata

    run = Run(a, [*a.logs, a.posterior, a.population_prior])
    population = None
    if a.population_prior:              # a damaged model is refused before the work, not after it
        from ..io import read_population

        if a.posterior:
            raise OptionError("population_prior", "give --population-prior or --posterior, not both")
        population = read_population(a.population_prior)
        run.read_document(population["_path"])
    if a.posterior:                     # a damaged store is refused before the fit, not after it
        from ..io import read_npz

        read_npz(Path(a.posterior) / "chain.npz", need=("coef_samples", "temperature_model", "sources"))
    formats = {f.strip() for f in a.format.split(",") if f.strip()}
    if not formats or formats - {"csv", "json", "c"}:
        raise OptionError("format", f"{a.format!r}: choose from csv, json, c")
    L.check_grid(a.t_min, a.t_max, a.t_step or L.AUTO_STEPS_C[0])
    log, pl = _load(run, a)
    device = a.device or Path(log.files[0]).stem
    if np.all(pl.table_rate_dps == 0) and population is not None:
        raise OptionError("population_prior", "the logs hold no table rates: the population prior needs each "
                                              "temperature's full plan (angles and rates), as the fleet's units had")
    if np.all(pl.table_rate_dps == 0):          # logs at rest: the paper's two-angle procedure is all there is
        run.say("no table rates in the logs: two-angle method (eq. 20); θ_MK and the scale factors are not "
                "identifiable at rest")
        tab = L.build_two_angle(pl, a.latitude_deg if not a.no_earth_rate else None, a.temperature_model,
                                a.t_min, a.t_max, a.t_step or L.AUTO_STEPS_C[0], source=log.files[0])
        res = None
    elif population is not None:        # a short chamber plan with the fleet's population as prior
        res = None
        est = L.temperature_estimates(pl, dict(a.fix), None if a.no_earth_rate else a.latitude_deg, log.files[0])
        if not len(est["temperature_c"]):
            raise InputError(log.files[0], None, "no temperature of the log identifies the model (each needs the "
                                                 "plan's angles and rates): nothing to condition the prior on")
        tab, prior_checks = L.build_with_population(est, population, a.t_min, a.t_max, a.t_step or L.AUTO_STEPS_C[0],
                                                    log.files[0])
        fleet = population.get("settings") or {}
        mine = None if a.no_earth_rate else a.latitude_deg
        if fleet.get("latitude_deg") and mine not in fleet["latitude_deg"]:
            print(f"WARNING: the fleet's units were calibrated with latitude {fleet['latitude_deg']} (None: no Earth "
                  f"rate), this log with {mine}: a wrong Earth-rate setting biases every estimate, which the prior's "
                  "intercept absorbs unseen", file=sys.stderr)
        n_pop = population["models"]["theta_b_deg"].n_units
        run.say(f"population prior of {n_pop} units ({a.population_prior}) conditioned on {len(est['temperature_c'])} "
                f"temperature(s): " + ", ".join(f"{t:.1f}" for t in est["temperature_c"]) + " degC")
    else:
        res = _fit(run, a, log, pl, dict(a.fix))
        coef = None
        if a.posterior:
            chain = Path(a.posterior) / "chain.npz"
            run.read_document(chain)
            coef = read_posterior_coefficients(chain, res.temperature_model, log.sha256)
            run.say(f"1σ from the posterior in {a.posterior} ({len(coef)} samples)")
        tab = L.build(res, a.t_min, a.t_max, a.t_step, posterior_coefficients=coef, max_sigma_deg=a.max_sigma_deg)
        for msg in tab.notes:
            run.say(msg)
    model = {"temperature_model": tab.model_description, "fixed": dict(a.fix), "latitude_deg": a.latitude_deg,
             "settle_s": pl.settle_s, "selection_scores": res.selection_scores if res else {}}
    extra = dict(tab.extra_metadata)
    lag = (res.thermal_lag or {}) if res is not None else {}
    if lag.get("tau_s"):
        from ..thermal import firmware_filter

        # the log's own sample rate from the median spacing: kept time over samples read a log that dropped 1 % of
        # its rows as 9.865 Hz for 10 Hz, and the filter's α came out 1.4 % off (a blind review)
        rate_hz = a.firmware_rate_hz or 1.0 / float(pl.sample_s or np.median(pl.kept_s / pl.n))
        extra["thermal_lag"] = {**{k: lag[k] for k in ("tau_s", "tau_s_stderr", "selected", "nodes", "q", "q_stderr",
                                                       "tau1_s", "tau1_s_stderr", "tau2_s", "tau2_s_stderr") if k in lag},
                                **({"tau_s_stderr_scope": lag["tau_s_stderr_scope"]} if "tau_s_stderr_scope" in lag else {}),
                                "index": "the table is indexed by the resonator temperature: filter the sensor reading "
                                         "with `filter` before the lookup",
                                "filter": firmware_filter(lag["tau_s"], rate_hz, float(lag.get("q") or 0.0))}
    else:
        extra["thermal_lag"] = {"tau_s": 0.0, "index": "the table is indexed by the logged (sensor) temperature"}
    checks = (*(res.adequacy if res is not None else prior_checks if population is not None else ()), *tab.checks)
    refused = L.refusal(tab.columns, a.max_sigma_deg, checks)
    if checks:
        from ..adequacy import failed

        extra["adequacy"] = [c.as_dict() for c in checks]
        extra["adequacy_failed"] = [c.name for c in failed(checks)]
    if tab.estimates is not None:
        extra["temperature_estimates"] = {k: np.asarray(v).tolist() for k, v in tab.estimates.items()}
    extra["refused"] = refused
    T_rows = np.asarray(tab.columns["temperature_c"])
    grid = {"t_min_c": a.t_min, "t_max_c": a.t_max,
            "t_step_c": float(T_rows[1] - T_rows[0]) if len(T_rows) > 1 else (a.t_step or L.AUTO_STEPS_C[0]),
            "t_step_chosen": "given (--t-step)" if a.t_step else "auto: the coarsest step interpolating within the 1 sigma"}
    # the table's own tested range: the resonator's temperatures where a lag is modelled (the log's readings ran
    # ahead of them to 85 degC where the resonator reached 75.7), as its `extrapolated` rows have it
    meta = lut_metadata(device, model, np.asarray(tab.tested_range_c), grid, tab.uncertainty,
                        tab.interpolation_error_deg, run.provenance(), **extra)
    files = {}
    if "csv" in formats:
        files["lut.csv"] = tab.columns
    if "json" in formats:
        files["lut.json"] = lut_document(tab.columns, meta)
    if "c" in formats and not refused:
        files["lut.h"] = L.c_header(tab.columns, meta, tab.interpolation_error_deg)
    files.update(_figures(a, lambda: {"lut.png": tab.plot()}))
    if res is not None:
        files["fit.json"] = fit_document(res, meta["provenance"])
    run.write(files)
    print(tab.summary())
    if res is not None and not res.converged:
        return _solver_failed("the least-squares solver did not converge")
    code = _adequacy(a, res) if res is not None else 0
    for c in tab.checks:
        print(c.line())
    if refused:
        print(f"WARNING: table refused (exit 3, no lut.h): {refused}", file=sys.stderr)
        return 3
    return code


def cmd_apply_lut(a) -> int:
    from ..fitting import check_earth_rate
    from ..io import read_log, read_lut
    from ..lut import apply_table
    from ..reports import apply_document, apply_text

    run = Run(a, [a.log, a.lut])
    check_earth_rate(**_earth_rate(a))
    run.read_document(a.lut)
    table = read_lut(a.lut)
    log = run.read(read_log(a.log))
    run.say(f"read {len(log)} rows; table of {len(table['temperature_c'])} temperatures")
    res = apply_table(log, table, a.latitude_deg, a.bin_c, earth_rate=not a.no_earth_rate)
    doc = apply_document(res, run.provenance())
    from ..plots import apply_figure

    run.write({"apply.csv": res["bins"], "apply.json": doc, **_figures(a, lambda: {"apply.png": apply_figure(res["bins"])})})
    print(apply_text(doc))
    return _checked(a, doc["warnings"])


# --- synth --------------------------------------------------------------------------------------

def _device(a):
    from data_synth import load_device

    from ..errors import InputError

    try:
        return load_device(a.device or a.preset)
    except (ValueError, OSError, KeyError, TypeError) as err:
        raise InputError(a.device or a.preset, None, f"cannot load device: {err}") from None


MAX_SAMPLES = 20_000_000
"""The most samples one synthetic log may have (about 1.5 GB of CSV): checked before anything is allocated."""


def _check_samples(n: float, option: str, what: str = "") -> None:
    """Refuse a synthetic log of more than `MAX_SAMPLES` samples (`OptionError` on `option`)."""
    from ..errors import OptionError

    if not n <= MAX_SAMPLES:
        raise OptionError(option, f"{what}{n:.3g} samples to generate, more than the {MAX_SAMPLES:.0e} one log may "
                                  "have: shorten the record or lower --sample-rate-hz")


def _write_log(run: Run, a, cols, what: str) -> int:
    from ..io import csv_text, write_file

    write_file(a.out, csv_text(cols), overwrite=a.overwrite)
    run.say(f"wrote {len(cols['time_s'])} rows ({what}) to {a.out}")
    return 0


def cmd_synth_thermal(a) -> int:
    from data_synth.thermal import legs_log, ramp_log, thermal_log

    from ..errors import InputError, OptionError
    from ..io import read_lut

    run = Run(a, [a.lut, a.device], folder=False)
    dev = _device(a)
    if not dev.thermal:
        raise InputError(a.device or a.preset, None, "the device has no [thermal] table")
    kw = dict(seed=a.seed, sample_rate_hz=a.sample_rate_hz, latitude_deg=a.latitude_deg, lag_s=a.lag_s)
    if a.legs < 1:
        raise OptionError("legs", "must be 1 or more")
    if a.plan in ("ramps", "two-angle", "lut"):
        legs = a.legs if a.plan == "ramps" else 1
        span_s = abs(a.t_stop - a.t_start) / a.ramp_c_per_min * 60.0 * legs + (legs + 1) * a.soak_s
        _check_samples(span_s * a.sample_rate_hz, "ramp_c_per_min", f"{span_s:.3g} s of ramps at {a.sample_rate_hz:g} Hz: ")
    if a.plan == "plateaus":
        cols = thermal_log(dev, **kw)
    elif a.plan == "ramps":
        cols = legs_log(dev, a.t_start, a.t_stop, a.ramp_c_per_min, a.legs, a.soak_s, **kw)
    else:
        theta_of = None
        if a.plan == "lut":
            if not a.lut:
                raise OptionError("lut", "--plan lut needs --lut lut.json")
            from ..lut import angle_of

            theta_of = angle_of(read_lut(a.lut))
        cols = ramp_log(dev, theta_of, a.t_start, a.t_stop, a.ramp_c_per_min, **kw)
    return _write_log(run, a, cols, f"{dev.name} device, {a.plan} plan, seed {a.seed}")


def cmd_synth_turntable(a) -> int:
    import dataclasses

    from data_synth import paper_plan, turntable_log

    from ..io import read_log
    from ..log import PLAN_COLUMNS

    run = Run(a, [a.plan, a.device], folder=False)
    dev = _device(a)
    plan = dict(dev.plan)
    for key, v in (("dwell_s", a.dwell_s), ("theta_step_deg", a.theta_step_deg), ("rates_dps", a.rates_dps)):
        if v:
            plan[key] = v
    noise = dict(dev.noise)
    if a.drift:
        noise["drift_x_per_sqrt_s"], noise["drift_y_per_sqrt_s"] = (a.drift * 2)[:2]
    dev = dataclasses.replace(dev, noise=noise, plan=plan)
    if a.plan:
        from data_synth.thermal import thermal_log

        pf = read_log(a.plan, required=PLAN_COLUMNS, optional=("temperature_c",))
        rows = list(zip(pf["theta_deg"], pf["table_rate_dps"], pf["dwell_s"]))
        rate = a.sample_rate_hz or (10.0 if "temperature_c" in pf.columns else float(plan.get("sample_rate_hz", 500)))
        _check_samples(float(np.sum(pf["dwell_s"])) * rate, "plan", f"{a.plan}: {np.sum(pf['dwell_s']):.3g} s at "
                       f"{rate:g} Hz: ")
        if "temperature_c" in pf.columns:
            cols = thermal_log(dev, [(*r, T) for r, T in zip(rows, pf["temperature_c"])], seed=a.seed,
                               sample_rate_hz=a.sample_rate_hz or 10.0, latitude_deg=a.latitude_deg)
            return _write_log(run, a, cols, f"{dev.name} device, plan {a.plan}, seed {a.seed}")
    else:
        rows = paper_plan(plan)
    rate = a.sample_rate_hz or float(plan.get("sample_rate_hz", 500.0))
    _check_samples(sum(r[2] for r in rows) * rate, "sample_rate_hz", f"{sum(r[2] for r in rows):.3g} s at {rate:g} Hz: ")
    if a.engine == "dynamic":
        cols = _dynamic_turntable(a, dev, rows)
    else:
        cols = turntable_log(dev, seed=a.seed, plan=rows, latitude_deg=a.latitude_deg, sample_rate_hz=a.sample_rate_hz)
    return _write_log(run, a, cols, f"{dev.name} device, seed {a.seed}")


def _dynamic_turntable(a, dev, plan):
    from data_synth.dynamic import turntable_log_dynamic

    from ..errors import InputError, OptionError

    if dev.noise.get("drift_x_per_sqrt_s") or dev.noise.get("drift_y_per_sqrt_s"):
        raise OptionError("drift", "the dynamic engine has no drift model yet; use --engine static")
    try:
        return turntable_log_dynamic(dev, plan, seed=a.seed, sample_rate_hz=a.sample_rate_hz or
                                     float(dev.plan.get("sample_rate_hz", 500.0)), latitude_deg=a.latitude_deg)
    except ValueError as err:
        raise InputError(a.device or a.preset, None, str(err)) from None


def cmd_synth_ringdown(a) -> int:
    from data_synth.dynamic import resonator_of, ringdown_log

    from ..errors import InputError

    run = Run(a, [a.device], folder=False)
    dev = _device(a)
    try:
        r = resonator_of(dev)
    except ValueError as err:
        raise InputError(a.device or a.preset, None, str(err)) from None
    _check_samples(len(a.thetas) * a.duration_s * a.sample_rate_hz, "duration_s")
    cols = ringdown_log(dev, a.thetas, a.duration_s, a.sample_rate_hz, seed=a.seed, noise_scale=a.noise_scale)
    return _write_log(run, a, cols, f"{len(a.thetas)} free decays; tau1 {r.tau1_s:.4g} s, tau2 {r.tau2_s:.4g} s, "
                                    f"theta_tau {r.theta_tau_deg:.3f} deg")


def cmd_synth_whole_angle(a) -> int:
    from data_synth.dynamic import whole_angle_log

    run = Run(a, [a.device], folder=False)
    dev = _device(a)
    _check_samples(a.duration_s * a.sample_rate_hz, "duration_s")
    cols = whole_angle_log(dev, a.rate_dps, a.duration_s, a.sample_rate_hz, a.theta_deg, a.seed, a.latitude_deg,
                           isotropic=a.isotropic)
    return _write_log(run, a, cols, f"whole-angle, {a.rate_dps:g} deg/s")


def cmd_synth_static(a) -> int:
    import dataclasses

    from data_synth.turntable import static_log

    run = Run(a, [a.device], folder=False)
    dev = _device(a)
    if a.drift:
        qx, qy = (a.drift * 2)[:2]
        dev = dataclasses.replace(dev, noise={**dev.noise, "drift_x_per_sqrt_s": qx, "drift_y_per_sqrt_s": qy})
    _check_samples(a.duration_s * a.sample_rate_hz, "duration_s")
    cols = static_log(dev, a.theta_deg, a.duration_s, a.sample_rate_hz, a.vibration, a.seed, a.latitude_deg)
    return _write_log(run, a, cols, f"{dev.name} device, theta {cols['theta_deg'][0]:.3f} deg, seed {a.seed}")


# --- noise, kalman, zero-search -----------------------------------------------------------------

def cmd_noise(a) -> int:
    from .. import noise as N
    from ..io import read_fit, read_log
    from ..reports import allan_table, noise_document, noise_text, psd_table

    run = Run(a, [a.log, a.model])
    log = run.read(read_log(a.log, optional=("vibration_g", "vibration_hz")))
    model = None
    if a.model:
        run.read_document(a.model, "fit.json")
        model = read_fit(a.model)
    res = N.analyse_record(log, model=model, scale_factors=a.scale_factors)
    run.say(f"read {len(log)} samples at {res['record']['sample_rate_hz']:g} Hz; theta {res['record']['theta_deg']:g} "
            f"deg; MK_x = {res['record']['scale_factors_per_dps']['x']:.6g}, "
            f"MK_y = {res['record']['scale_factors_per_dps']['y']:.6g} per deg/s")
    doc = noise_document(res, run.provenance())
    files = {"noise.json": doc, "allan.csv": allan_table(res), "psd.csv": psd_table(res)}
    files.update(_figures(a, lambda: N.figures(res, log["time_s"])))
    run.write(files)
    print(noise_text(doc))
    return 0


def cmd_kalman(a) -> int:
    from .. import kalman as K
    from ..io import read_fit, read_log, read_noise
    from ..reports import kalman_document, kalman_table, kalman_text

    run = Run(a, [a.log, a.model, a.noise])
    log = run.read(read_log(a.log))
    run.read_document(a.model, "fit.json")
    dev = read_fit(a.model)
    noise_doc = None
    if a.noise:
        run.read_document(a.noise, "noise.json")
        noise_doc = read_noise(a.noise)
    res = K.replay(dev, log, q_common=a.q_common, q_independent=a.q_independent, noise_doc=noise_doc,
                   common_fraction=a.common_fraction, beta_sd=a.beta_sd, p0_sd=a.p0_sd, block_s=a.block_s,
                   latitude_deg=a.latitude_deg, source=a.log, noise_source=a.noise)
    run.say(f"filtered and smoothed {len(res['time_s'])} blocks of {a.block_s:g} s")
    doc = kalman_document(res, run.provenance())
    files = {"kalman.csv": kalman_table(res), "kalman.json": doc}
    if not a.no_plots:
        from ..plots import kalman_figure

        files["kalman.png"] = kalman_figure(res, res["truth_dps"])
    run.write(files)
    print(kalman_text(doc))
    for n in doc["notes"]:
        run.say(f"note: {n}")
    return _checked(a, doc["warnings"])


def cmd_zero_search(a) -> int:
    from .. import zerosearch as Z
    from ..errors import OptionError
    from ..io import read_fit
    from ..reports import zero_search_document, zero_search_table, zero_search_text

    run = Run(a, [a.model])
    if a.max_measurements < 3 or a.replicates < 1:
        raise OptionError("max_measurements" if a.max_measurements < 3 else "replicates",
                          "--max-measurements must be >= 3 and --replicates >= 1")
    run.read_document(a.model, "fit.json")
    dev = read_fit(a.model)
    reh = Z.rehearse(dev, procedures=Z.PROCEDURES if a.procedure == "all" else (a.procedure,),
                     temperature_c=a.temperature_c, mismatch=dict(a.mismatch), latitude_deg=a.latitude_deg,
                     replicates=a.replicates, seed=a.seed, settle_s=a.settle_s, settle_tau_s=a.settle_tau_s,
                     average_s=a.average_s, tol_dps=a.tol_dps, max_measurements=a.max_measurements, h_deg=a.h_deg,
                     a_an=a.a_an, progress=run.say)
    for w in reh["warnings"]:
        print(f"WARNING: {w}", file=sys.stderr)
    doc = zero_search_document(reh, run.provenance())
    files = {"zero_search.json": doc, "zero_search.csv": zero_search_table(reh)}
    if not a.no_plots:
        from ..plots import zero_search_figure

        files["zero_search.png"] = zero_search_figure({p: rs[0] for p, rs in reh["runs"].items()}, a.tol_dps)
    run.write(files)
    print(zero_search_text(doc))
    ok = all(s["converged_fraction"] == 1.0 for s in doc["summary"].values())
    return 0 if ok else _solver_failed("some searches did not reach --tol-dps")


# --- schedule, design ---------------------------------------------------------------------------

def cmd_schedule(a) -> int:
    from .. import schedule as S
    from ..io import read_fit, read_log, read_posterior_devices
    from ..log import PROFILE_COLUMNS
    from ..reports import schedule_document, schedule_text, static_schedule_document, static_schedule_text

    run = Run(a, [a.model, a.temperature_profile, a.robust])
    run.read_document(a.model, "fit.json")
    dev = read_fit(a.model)
    prof = run.read(read_log(a.temperature_profile, required=PROFILE_COLUMNS))
    devices = None
    if a.robust:
        run.read_document(a.robust, "chain.npz")
        devices = read_posterior_devices(a.robust, a.scenarios)
        run.say(f"robust: {len(devices)} posterior scenarios from {a.robust}")
    settings = {"weights": a.weights or {}, "disturbance_dps": a.disturbance_dps,
                "theta_bounds_deg": tuple(a.theta_bounds), "tol": a.tol, "max_iter": a.max_iter}
    if a.static:
        r = S.static_schedule(dev, prof["time_s"], prof["temperature_c"], devices=devices, t_step_c=a.t_step,
                              source=a.temperature_profile, **settings)
        doc = static_schedule_document(r, run.provenance())
        files = {"static.json": doc} | ({"static.csv": r["rows"]} if r["success"] else {})
        text = static_schedule_text
    else:
        r = S.schedule(dev, prof["time_s"], prof["temperature_c"], devices=devices, source=a.temperature_profile,
                       max_slew_dps=float("inf") if a.max_slew_dps is None else a.max_slew_dps, theta_start_deg=a.theta_start, theta_end_deg=a.theta_end,
                       **settings)
        doc = schedule_document(r, run.provenance())
        files = {"schedule.json": doc}
        if r["success"]:
            files["schedule.csv"] = r["columns"]
            files.update(_figures(a, lambda: {"schedule.png": S.figure(r)}))
        text = schedule_text
    for w in r["warnings"]:
        print(f"WARNING: {w}", file=sys.stderr)
    run.write(files)
    if not r["success"]:
        return _solver_failed(f"IPOPT did not succeed ({r['status']}): no schedule written, see {a.out}/"
                                   + ("static.json" if a.static else "schedule.json"))
    print(text(doc))
    return 0


def cmd_design(a) -> int:
    from .. import design as D
    from ..reports import design_document, design_text

    run = Run(a, [a.model, a.device, a.population_prior])
    if a.population_prior:
        return _design_with_population(run, a)
    if a.budget_s is None:
        from ..errors import OptionError

        raise OptionError("budget_s", "give the total test time, e.g. --budget-s 3600")
    if a.model:
        from ..io import read_fit

        run.read_document(a.model, "fit.json")
        nominal = D.nominal_from_fit(read_fit(a.model), a.sample_rate_hz, a.latitude_deg)
    else:
        nominal = D.nominal_from_device(_device(a), a.sample_rate_hz, a.latitude_deg)
    r = D.design(nominal, a.target, a.budget_s, a.settle_s, criterion=a.criterion, rates=a.rates,
                 angles=a.angles_grid, temperatures=a.temperatures, degree=a.degree, soak_s=a.soak_s, table=a.table,
                 progress=run.say, thermal_lag_s=a.thermal_lag_s)
    doc = design_document(r, run.provenance())
    files = {"design.json": doc}
    if r["success"]:
        files["plan.csv"] = r["plan"]
        if not a.no_plots:
            from ..plots import design_figure

            files["design.png"] = design_figure(r["plan"], a.target)
    run.write(files)
    if not r["success"]:
        return _solver_failed(f"IPOPT did not succeed ({r['status']}): no plan written, see {a.out}/design.json")
    print(design_text(doc))
    return 0


def _design_with_population(run, a) -> int:
    """``gyroid design --target lut --population-prior``: `gyroid.design.population_plan`."""
    from .. import design as D
    from ..errors import OptionError
    from ..io import read_population

    if a.target != "lut":
        raise OptionError("population_prior", "applies to --target lut")
    pop = read_population(a.population_prior)
    run.read_document(pop["_path"])
    r = D.population_plan(pop, a.target_sigma_deg, a.temperatures, a.soak_s, a.table)
    p = r["plan"]
    doc = {"provenance": run.provenance(), **r, "population": pop["_path"],
           "note": "each temperature: soak soak_s, then the fleet's own plan (the theta and rate settings of the units "
                   "the population was built from) averaged for dwell_s in all; settling per plateau is extra",
           "units": {"dwell_s": "s", "total_s": "s", "max_sigma_deg": "deg", "temperatures_c": "degC"}}
    plan = {"temperature_c": np.asarray(p["temperatures_c"]), "dwell_s": np.full(len(p["temperatures_c"]), p["dwell_s"]),
            "soak_s": np.full(len(p["temperatures_c"]), a.soak_s)}
    files = {"design.json": doc, "plan.csv": plan}
    run.write(files)
    lines = [f"{len(p['temperatures_c'])} temperatures ({', '.join(f'{t:g}' for t in p['temperatures_c'])} degC), "
             f"{p['dwell_s']:.0f} s of averaging each: {p['total_s'] / 3600:.2f} h of chamber time for max 1 sigma "
             f"{p['max_sigma_deg']:.3g} deg of theta_B (target {a.target_sigma_deg:g})"]
    for row in r["by_count"]:
        lines.append(f"  {row['temperatures']:2d} temperatures: " + (
            f"{row['total_s'] / 3600:7.2f} h" if row["total_s"] is not None
            else f"cannot reach the target (best {row['max_sigma_deg']:.3g} deg)"))
    print("\n".join(lines))
    return 0


def cmd_synth_fleet(a) -> int:
    from data_synth.fleet import write_fleet

    from ..io import check_output

    check_output(a.out, [], False, folder=True)
    _check_samples(a.units * 250_000.0, "units", "about ")
    t0 = time.perf_counter()
    info = write_fleet(a.out, a.units, preset=a.preset, seed=a.seed, turntable_hz=a.turntable_hz,
                       thermal_hz=a.thermal_hz, thermal=not a.no_thermal, temperatures_c=a.temperatures)
    if not a.quiet:
        print(f"[{time.perf_counter() - t0:6.2f} s] wrote {len(info['serials'])} units and {info['manifest']} "
              f"(truth apart in {a.out}/truth/)", file=sys.stderr)
    return 0


def cmd_fleet_run(a) -> int:
    import os
    from pathlib import Path

    from .. import fleet
    from ..errors import OptionError
    from ..io import read_manifest
    from ..registry import Registry
    from .parser import _version

    t0 = time.perf_counter()
    say = (lambda m: None) if a.quiet else (lambda m: print(f"[{time.perf_counter() - t0:6.2f} s] {m}",
                                                             file=sys.stderr, flush=True))
    defaults = {"latitude_deg": a.latitude_deg, "fix": dict(a.fix)}
    if a.temperature_model:
        defaults["temperature_model"] = a.temperature_model
    units = read_manifest(a.manifest, defaults)
    out = Path(os.path.abspath(a.out))
    if out.exists() and not out.is_dir():
        raise OptionError("out", f"{out} is a file; the fleet needs a folder")
    if any(Path(p).resolve() == out or out in Path(p).resolve().parents for u in units for v in u.logs.values()
           for p in v):
        raise OptionError("out", f"{out} holds the fleet's input logs: choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    say(f"{len(units)} unit(s) in {a.manifest}")
    from distributed import Client, LocalCluster

    cluster = None
    if a.scheduler:
        client = Client(a.scheduler, timeout="30s")
        say(f"connected to {a.scheduler} ({len(client.scheduler_info()['workers'])} workers)")
    else:
        n = a.workers or os.cpu_count() or 1
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=40)
        client = Client(cluster)
        say(f"LocalCluster of {n} worker process(es)")
    try:
        if client.dashboard_link:
            say(f"dashboard: {client.dashboard_link}")
        with Registry(a.registry or out / "registry.sqlite") as reg:
            summary = fleet.run_fleet(units, out, client, reg, _version(), say=say,
                                      progress=sys.stderr.isatty() and not a.quiet)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    say(f"{summary['passed']}/{summary['units']} unit(s) passed ({summary['calibrated']} calibrated, "
        f"{len(summary['skipped'])} skipped); table {summary['table']}")
    for serial in summary["failed"]:
        print(f"WARNING: unit {serial} failed (see {out}/units/{serial}/unit.json)", file=sys.stderr)
    return 3 if summary["failed"] and a.strict else 0


def _registry(a):
    from ..registry import Registry

    return Registry(a.registry, create=False)


def cmd_registry_latest(a) -> int:
    import json

    with _registry(a) as reg:
        row = reg.latest(a.serial)
    if row is None:
        print(f"{a.serial}: no calibration in {a.registry}", file=sys.stderr)
        return 2
    print(json.dumps(row, indent=1))
    return 0


def cmd_registry_list(a) -> int:
    with _registry(a) as reg:
        rows = reg.list(version=a.gyroid_version, verdict=a.verdict)
    print("serial\tverdict\ttime_utc\tversion\tcalibration_id")
    for r in rows:
        print(f"{r['serial']}\t{r['verdict']}\t{r['time_utc']}\t{r['version']}\t{r['calibration_id'][:16]}")
    return 0


def cmd_registry_export(a) -> int:
    from ..io import check_output
    from ..registry import export_parquet

    check_output(a.out, [a.registry], a.overwrite, folder=False)
    with _registry(a) as reg:
        rows = reg.list()
    export_parquet(rows, a.out)
    print(f"wrote {len(rows)} calibration(s) to {a.out}", file=sys.stderr)
    return 0


def cmd_fleet_report(a) -> int:
    from pathlib import Path

    from ..io import read_spec, read_table_parquet, read_lut
    from ..population import judge, outliers

    d = Path(a.fleet_dir)
    a.out = str(d / "report")
    run = Run(a, [d / "fleet.parquet"])
    rows = read_table_parquet(d / "fleet.parquet")
    run.read_document(d / "fleet.parquet")
    flags = outliers(rows)
    limits = {}
    if a.spec:
        limits = read_spec(a.spec)
        run.read_document(a.spec)
        known = set().union(*(r.keys() for r in rows)) | {"theta_b_range_deg"}
        unknown = [c for c in limits if c not in known]
        if unknown:
            from ..errors import InputError

            raise InputError(a.spec, None, f"limit on {unknown[0]!r}, which the fleet table does not have (columns: "
                                           f"{', '.join(sorted(known))})")
    verdicts = judge(rows, limits)
    units = []
    for r, f, v in zip(rows, flags, verdicts):
        units.append({"serial": r["serial"], "calibration": r.get("verdict"), "spec_pass": v["pass"],
                      "failed_limit": v["failed_limit"], "outlier": bool(f and f["outlier"]),
                      "outlier_driver": f["driver"] if f and f["outlier"] else None,
                      "outlier_score_sigma": f["driver_sigma"] if f else None,
                      "outlier_threshold": f["threshold"] if f else None})
    passed = sum(u["spec_pass"] for u in units)
    if not any(flags):
        print(f"WARNING: no outlier test: it needs at least 8 calibrated units, the fleet has "
              f"{sum(r.get('verdict') == 'pass' for r in rows)}", file=sys.stderr)
    doc = {"provenance": run.provenance(), "units": len(units), "outlier_test": "done" if any(flags) else "not done: fewer than 8 calibrated units", "yield": passed / len(units) if units else None, "spec": limits,
           "outliers": [u["serial"] for u in units if u["outlier"]], "unit_verdicts": units,
           "method": "outliers: gyroid.population.outliers (alpha per unit %g)" % __import__(
               "gyroid.population", fromlist=["OUTLIER_ALPHA"]).OUTLIER_ALPHA}
    from ..population import estimates_from_document

    fans, estimates, latitudes = {}, {}, set()
    for r, u in zip(rows, units):
        lut = d / "units" / r["serial"] / "lut" / "lut.json"
        if lut.exists():
            t = read_lut(lut)
            fans[r["serial"]] = (t["temperature_c"], t["theta_b_deg"], t["theta_b_sigma_deg"])
            est = t["metadata"].get("temperature_estimates")
            if est is not None and r.get("verdict") == "pass" and not u["outlier"]:
                try:
                    estimates[r["serial"]] = estimates_from_document(est)
                except ValueError as err:
                    print(f"WARNING: {lut}: metadata.temperature_estimates {err}: unit left out of the population "
                          "model", file=sys.stderr)
                    continue
                latitudes.add((t["metadata"].get("model") or {}).get("latitude_deg"))
    files = {"report.json": doc, "units.csv": {k: [u[k] if u[k] is not None else "" for u in units] for k in units[0]}}
    population = None
    if fans and not estimates:
        print("WARNING: no population model: no passing, non-outlier unit's lut.json holds per-temperature fits "
              "(metadata.temperature_estimates, written by gyroid lut since the population model)", file=sys.stderr)
    if estimates:
        from ..population import fit_population, population_document

        try:
            population = fit_population(estimates)
        except ValueError as err:
            print(f"WARNING: no population model: {err}", file=sys.stderr)
        else:
            settings = {"latitude_deg": sorted(latitudes, key=lambda v: (v is None, v or 0.0))}
            files["population.json"] = population_document(population, run.provenance(), settings)
            for q, mq in population["models"].items():
                if not mq.selection.get("converged", True):
                    print(f"WARNING: the population model of {q}: REML did not converge ({mq.selection.get('message')})",
                          file=sys.stderr)
            m = population["models"]["theta_b_deg"]
            doc["population_model"] = {"file": "population.json", "units": len(population["units"]),
                                       "excluded": population["excluded"],
                                       "theta_b_degree": m.degree, "theta_b_nugget_deg": m.nugget,
                                       "left_out": "units that failed calibration, and outliers"}
            run.say(f"population model of {len(estimates)} units (outliers and failed units left out): theta_B "
                    f"Legendre degree {m.degree}, nugget {m.nugget:.3g} deg -> {d / 'report' / 'population.json'}")
    if not a.no_plots:
        from ..plots import fleet_figures

        files.update(fleet_figures(rows, flags, fans, population, estimates))
    run.write(files)
    for u in units:
        if u["outlier"]:
            print(f"WARNING: {u['serial']} is an outlier: {u['outlier_driver']} off by {u['outlier_score_sigma']:+.1f} "
                  f"population sigma (threshold {u['outlier_threshold']:.2f})", file=sys.stderr)
        if not u["spec_pass"]:
            print(f"WARNING: {u['serial']} fails the spec: {u['failed_limit']}", file=sys.stderr)
    print(f"{len(units)} units, yield {passed}/{len(units)}" + (f" against {a.spec}" if a.spec else "")
          + f", {len(doc['outliers'])} outlier(s)")
    bad = doc["outliers"] or passed < len(units)
    return 3 if bad and a.strict else 0

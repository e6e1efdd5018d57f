"""Fleet calibration on Dask: every unit of a manifest calibrated by the single-unit commands, as a task graph.

A unit (`Unit`) is a serial, its logs by kind (turntable, thermal, ring-down, static) and its options
(latitude, fixed parameters, temperature model). Its work is a graph of tasks, each one the `gyroid`
command a test engineer would type for that unit (`unit_commands`), run in a Dask worker through
`gyroid.cli.main`, so that a fleet's per-unit documents are those of the single-unit commands:

    fit (turntable [+ ring-down]) ─┬─ noise (static, with the fit as model) ─┐
    lut (thermal)   ───────────────┴─────────────────────────────────────────┴─ verdict

Results go to ``OUT/units/SERIAL/{fit,lut,noise}/`` and ``OUT/units/SERIAL/unit.json`` (the verdict, every
step's exit status and last message, the calibration id). The calibration id (`calibration_id`) hashes
the gyroid version, the unit's options and the SHA-256 of each input file: a unit whose id is already in the
registry with its results on disk is skipped, so a re-run resumes and a changed log refits its unit alone.
A failing step is recorded with its exit status and message and never stops the other units. Tasks are
idempotent (a result set is written whole or not at all, `gyroid.io.write_result_set`), so a task that Dask
retries after its worker died writes the same result once. Only the driver writes the registry and the
fleet table, so a unit is recorded once.
"""

from __future__ import annotations

import contextlib
import hashlib
import io as _io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

KINDS = ("turntable", "thermal", "ringdown", "static")
"""Log kinds a unit may have; the turntable log is required."""

VERDICT_STATUS = {0: "pass", 1: "solver failure", 2: "bad input", 3: "adequacy failure", 130: "interrupted"}


@dataclass(frozen=True)
class Unit:
    """One unit of a fleet: ``logs`` kind → tuple of paths, ``options``: ``latitude_deg`` (None: no Earth rate
    in the logs), ``fix`` (name → SI value), ``temperature_model`` (for the thermal log's lut)."""

    serial: str
    logs: dict
    options: dict = field(default_factory=dict)


def calibration_id(unit: Unit, sha256: dict, version: str) -> str:
    """SHA-256 of the gyroid version, the unit's serial and options, and every input's content hash."""
    doc = {"version": version, "serial": unit.serial, "options": unit.options,
           "inputs": {k: [sha256[p] for p in unit.logs.get(k, ())] for k in KINDS}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def unit_commands(unit: Unit, out: Path) -> dict:
    """The single-unit `gyroid` command lines (argv lists) of a unit's steps, by step name."""
    o = unit.options
    site = ["--latitude-deg", str(o["latitude_deg"])] if o.get("latitude_deg") is not None else ["--no-earth-rate"]
    fix = [a for k, v in sorted((o.get("fix") or {}).items()) for a in ("--fix", f"{k}={v!r}")]
    common = [*site, *fix, "--quiet", "--overwrite"]
    steps = {"fit": ["fit", *unit.logs["turntable"], "--out", str(out / "fit"), *common]
             + (["--ringdown", unit.logs["ringdown"][0]] if unit.logs.get("ringdown") else [])}
    if unit.logs.get("thermal"):
        steps["lut"] = ["lut", *unit.logs["thermal"], "--out", str(out / "lut"), *common, "--format", "csv,json,c"] \
            + (["--temperature-model", o["temperature_model"]] if o.get("temperature_model") else [])
    if unit.logs.get("static"):
        steps["noise"] = ["noise", unit.logs["static"][0], "--model", str(out / "fit"), "--out", str(out / "noise"),
                          "--quiet", "--overwrite"]
    return steps


def run_step(argv: list, *_after) -> dict:
    """One step in a worker: ``gyroid.cli.main(argv)``; its exit status and the last lines it printed (the
    arguments after `argv` are the steps it waits for)."""
    from .cli import main

    err = _io.StringIO()
    with contextlib.redirect_stdout(_io.StringIO()), contextlib.redirect_stderr(err):
        try:
            status = main(list(argv))
        except Exception as exc:        # noqa: BLE001  (recorded for the unit; the fleet goes on)
            status, err = 1, _io.StringIO(f"{type(exc).__name__}: {exc}")
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    return {"step": argv[0], "status": int(status), "message": lines[-1] if lines else ""}


def verdict(unit_dir: str, serial: str, cal_id: str, *steps) -> dict:
    """The unit's verdict from its steps (pass only when every step exits 0), written to ``unit.json``."""
    from .io import to_json, write_atomic

    failed = [s for s in steps if s["status"] != 0]
    doc = {"serial": serial, "calibration_id": cal_id,
           "verdict": "pass" if not failed else "fail",
           "failed_step": failed[0]["step"] if failed else None,
           "reason": (f"{failed[0]['step']}: {VERDICT_STATUS.get(failed[0]['status'], 'exit ' + str(failed[0]['status']))}"
                      f" ({failed[0]['message']})") if failed else None,
           "steps": list(steps)}
    write_atomic(Path(unit_dir) / "unit.json", to_json(doc))
    return doc


def submit_unit(client, unit: Unit, out: Path, cal_id: str):
    """The unit's task graph on `client`; returns the verdict's future. Task keys carry the calibration id, so
    the same work is never submitted twice."""
    udir = out / "units" / unit.serial
    steps = unit_commands(unit, udir)
    tag = f"{unit.serial}-{cal_id[:16]}"
    fut = {"fit": client.submit(run_step, steps["fit"], key=f"fit-{tag}", retries=2)}
    if "lut" in steps:
        fut["lut"] = client.submit(run_step, steps["lut"], key=f"lut-{tag}", retries=2)
    if "noise" in steps:
        fut["noise"] = client.submit(run_step, steps["noise"], fut["fit"], key=f"noise-{tag}", retries=2)
    return client.submit(verdict, str(udir), unit.serial, cal_id, *fut.values(), key=f"verdict-{tag}", retries=2)


def key_figures(unit_dir: Path) -> dict:
    """A unit's row of the fleet table: key figures with their uncertainties from its documents."""
    row = {}
    fit = unit_dir / "fit" / "fit.json"
    if fit.exists():
        doc = json.loads(fit.read_text())
        for block in ("products", "derived"):
            for k, v in (doc.get(block) or {}).items():
                if isinstance(v, dict) and isinstance(v.get("value"), (int, float)):
                    row[k] = float(v["value"])
                    row[k + "_stderr"] = float(v["stderr"]) if isinstance(v.get("stderr"), (int, float)) else math.nan
        failed = (doc.get("adequacy") or {}).get("failed") or []
        row["fit_adequacy_failed"] = ",".join(map(str, failed))
    lut = unit_dir / "lut" / "lut.json"
    if lut.exists():
        cols = json.loads(lut.read_text()).get("columns", {})
        tb = [v for v in cols.get("theta_b_deg", []) if v is not None]
        sb = [v for v in cols.get("theta_b_sigma_deg", []) if v is not None]
        if tb:
            row["lut_theta_b_min_deg"], row["lut_theta_b_max_deg"] = min(tb), max(tb)
        if sb:
            row["lut_theta_b_max_sigma_deg"] = max(sb)
    return row


def unit_row(unit: Unit, unit_dir: Path, doc: dict, cal_id: str, version: str) -> dict:
    """The fleet table's row of a unit: identity, verdict, key figures and provenance."""
    return {"serial": unit.serial, "calibration_id": cal_id, "verdict": doc.get("verdict"),
            "failed_step": doc.get("failed_step"), "reason": doc.get("reason"), **key_figures(unit_dir),
            "gyroid_version": version, "inputs": json.dumps({k: list(v) for k, v in unit.logs.items()})}


def run_fleet(units: list, out, client, registry, version: str, say=None, progress: bool = False) -> dict:
    """Calibrate `units` on the Dask `client` into folder `out` (module docstring), recording each finished unit
    in `registry` (`gyroid.registry.Registry`) and the fleet table ``out/fleet.parquet``. Units whose calibration
    id is already recorded for this folder, with their ``unit.json`` on disk, are skipped. Returns a summary."""
    from distributed import as_completed

    from .io import file_sha256, read_unit_document, write_table_parquet

    out = Path(out)
    (out / "units").mkdir(parents=True, exist_ok=True)
    rows, futures, skipped = {}, {}, []
    hashes: dict = {}
    for u in units:
        for p in (p for k in KINDS for p in u.logs.get(k, ())):
            if p not in hashes:
                hashes[p] = file_sha256(p)
        cid = calibration_id(u, hashes, version)
        udir = out / "units" / u.serial
        prev = registry.get(cid)
        doc = read_unit_document(udir) if prev is not None else None
        if doc is not None and doc.get("calibration_id") == cid and prev["fleet_dir"] == str(out):
            skipped.append(u.serial)
            rows[u.serial] = unit_row(u, udir, doc, cid, version)
            continue
        futures[submit_unit(client, u, out, cid)] = (u, cid)
    if say and skipped:
        say(f"{len(skipped)} unit(s) unchanged since their last calibration: skipped")
    if say and futures:
        say(f"{len(futures)} unit(s) to calibrate")
    if progress and futures:
        from distributed import progress as bar

        bar(list(futures))
    for fut in as_completed(list(futures)):
        u, cid = futures[fut]
        udir = out / "units" / u.serial
        try:
            doc = fut.result()
        except Exception as exc:        # noqa: BLE001  (a task that failed past its retries: recorded)
            doc = {"serial": u.serial, "calibration_id": cid, "verdict": "fail", "failed_step": "task",
                   "reason": f"task failed: {type(exc).__name__}: {exc}", "steps": []}
        paths = {name: str(udir / name) for name in ("fit", "lut", "noise") if (udir / name).exists()}
        paths["unit"] = str(udir / "unit.json")
        registry.record(cid, u.serial, version, doc["verdict"], doc.get("reason"), out, paths)
        rows[u.serial] = unit_row(u, udir, doc, cid, version)
        if say:
            say(f"{u.serial}: {doc['verdict']}" + (f" ({doc['reason']})" if doc.get("reason") else ""))
    table = [rows[u.serial] for u in units]
    write_table_parquet(table, out / "fleet.parquet", metadata={"gyroid_version": version,
                                                                  "manifest_units": len(units)})
    failed = [r["serial"] for r in table if r["verdict"] != "pass"]
    return {"units": len(units), "calibrated": len(futures), "skipped": skipped, "failed": failed,
            "passed": len(units) - len(failed), "table": str(out / "fleet.parquet")}
